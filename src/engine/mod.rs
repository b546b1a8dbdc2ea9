//! SQL over a Fleet dataset on Apache DataFusion, in-process (the default)
//! or through a Ballista cluster whose scheduler and executors are this
//! crate's own processes (stock Ballista binaries cannot load our plans).
//!
//! The session sees the table `fleet`, every recording of the dataset as
//! one listing table with the hive columns `line`, `date` and `vehicle`
//! ([`fleet_table`]); the table function `estimates('BANK')`, the nightly
//! job's map (read, mask, estimate, blend) applied to every recording, one
//! partition per file ([`estimates`]); and the refit's Gram pass,
//! `gram_states('BANK')` with the aggregate `merge_grams` ([`grams`]). The
//! banks travel inside the plans ([`codec`]), so executors need the
//! recordings but not the bank folders. [`cluster`] starts the scheduler
//! and the executors and connects a client to them; [`nightly`] and
//! [`grams`] run the nightly job's and the refit's maps on a cluster.
//!
//! Layer: workflows. May import the nightly job (its map, its bank) and the
//! layers below; nothing above.

pub mod cluster;
pub mod codec;
pub mod estimates;
pub mod fleet_table;
pub mod grams;
pub mod nightly;
pub mod read_only;

use crate::data::outputs::{Inputs, OutputError};
use crate::data::table::atomic_write;
use crate::data::DataError;
use cluster::{guarded, ClusterAddr, Remote};
use datafusion::arrow::array::RecordBatch;
use datafusion::error::DataFusionError;
use datafusion::execution::runtime_env::RuntimeEnvBuilder;
use datafusion::prelude::{SessionConfig, SessionContext};
use futures::StreamExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Output(#[from] OutputError),
    /// The recordings' columns do not fit one table.
    #[error("{path}: {what}")]
    Schema { path: PathBuf, what: String },
    /// DataFusion refused the query or failed running it (bad SQL, an
    /// unknown column, a file it could not read).
    #[error("{0}")]
    Query(String),
    #[error("bank {path}: {what}")]
    Bank { path: PathBuf, what: String },
    #[error(transparent)]
    Nightly(#[from] crate::nightly::NightlyError),
    /// The cluster could not be reached or refused to start, or had no
    /// executor to run a job.
    #[error("{0}")]
    Cluster(String),
    /// `sql` was given something other than one query.
    #[error(transparent)]
    NotAQuery(#[from] read_only::NotAQuery),
}

impl From<DataFusionError> for EngineError {
    fn from(e: DataFusionError) -> Self {
        EngineError::Query(e.to_string())
    }
}

/// What a query writes with `--out`, told by the file's extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutFormat {
    Parquet,
    Csv,
}

impl OutFormat {
    /// `.parquet` or `.csv`; None for anything else.
    pub fn of(path: &Path) -> Option<OutFormat> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("parquet") => Some(OutFormat::Parquet),
            Some("csv") => Some(OutFormat::Csv),
            _ => None,
        }
    }
}

/// One query over a Fleet dataset.
#[derive(Debug, Clone)]
pub struct SqlJob {
    pub fleet: PathBuf,
    /// A Ballista cluster; None runs in-process.
    pub cluster: Option<ClusterAddr>,
    pub sql: String,
    /// Where the result goes; None returns it as a text table.
    pub out: Option<PathBuf>,
    /// Memory the in-process engine may hold before it spills or fails, bytes.
    pub memory_limit: u64,
}

/// What a query gave.
#[derive(Debug, Clone, PartialEq)]
pub enum SqlResult {
    /// The rows as a text table (no `--out`).
    Table { text: String, rows: usize },
    /// Rows written to the `--out` file.
    Written { path: PathBuf, rows: usize },
}

/// Runs one query, blocking: refuses anything but one query before the
/// fleet is read or a cluster asked ([`read_only`]), plans it (the table
/// function reads its bank here, on the client), checks the output against
/// every input before any row is computed, then runs it and prints or
/// writes the result. On a cluster the query waits for an executor, and is
/// given up when none is left ([`Remote::guard`]): no partial output.
pub fn run_sql(job: &SqlJob) -> Result<SqlResult, EngineError> {
    let statement = read_only::parse_query(&job.sql)?;
    let rt = runtime()?;
    let remote = match &job.cluster {
        Some(addr) => Some(rt.block_on(Remote::connect(addr))?),
        None => None,
    };
    let (ctx, fleet) = rt.block_on(context(&job.fleet, remote.as_ref(), job.memory_limit))?;
    let df = rt.block_on(read_only::plan(&ctx, statement))?;
    let out = match &job.out {
        Some(path) => Some((path, check_out(path, &job.fleet, &fleet)?)),
        None => None,
    };
    let remote = remote.as_ref();
    if let Some(r) = remote {
        rt.block_on(r.ready())?;
    }
    let Some((out, format)) = out else {
        let batches = rt.block_on(guarded(remote, async { Ok(df.collect().await?) }))?;
        let rows = batches.iter().map(RecordBatch::num_rows).sum();
        let text = datafusion::arrow::util::pretty::pretty_format_batches(&batches)
            .map_err(DataFusionError::from)?
            .to_string();
        return Ok(SqlResult::Table { text, rows });
    };
    let stream = rt.block_on(guarded(remote, async { Ok(df.execute_stream().await?) }))?;
    let rows = write_stream(&rt, remote, stream, out, format)?;
    Ok(SqlResult::Written {
        path: out.clone(),
        rows,
    })
}

/// The format of the `--out` file, once it is checked against the query's
/// inputs (the recordings, the banks its table functions read): never one
/// of them, never a non-regular file, never inside the fleet folder.
fn check_out(out: &Path, fleet_dir: &Path, fleet: &fleet_table::Registered) -> Result<OutFormat, EngineError> {
    let format = OutFormat::of(out)
        .ok_or_else(|| EngineError::Query(format!("{}: the output must end in .parquet or .csv", out.display())))?;
    // the fleet folder itself: nothing is written inside it (it would become part of the dataset)
    let mut inputs = Inputs::new(std::iter::once(fleet_dir).chain(fleet.inputs.iter().map(PathBuf::as_path)));
    for bank in fleet.estimates.banks_used().into_iter().chain(fleet.grams.banks_used()) {
        inputs.add(&bank);
    }
    inputs.check_file(out)?;
    Ok(format)
}

/// The runtime the engine's futures run on (DataFusion and Ballista are async).
pub fn runtime() -> Result<tokio::runtime::Runtime, EngineError> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| EngineError::Cluster(format!("cannot start the async runtime: {e}")))
}

/// A session over the fleet, in-process or on a cluster, with `fleet` and
/// `estimates` registered.
pub async fn context(
    fleet: &Path,
    cluster: Option<&Remote>,
    memory_limit: u64,
) -> Result<(SessionContext, fleet_table::Registered), EngineError> {
    let ctx = match cluster {
        None => {
            let runtime = RuntimeEnvBuilder::new()
                .with_memory_limit(usize::try_from(memory_limit).unwrap_or(usize::MAX), 1.0)
                .build_arc()?;
            SessionContext::new_with_config_rt(SessionConfig::new().with_information_schema(true), runtime)
        }
        Some(remote) => cluster::client(remote).await?,
    };
    // Ballista's upgrade replaces a session's function lists, so ours are
    // registered on the finished context.
    let registered = fleet_table::register(&ctx, fleet).await?;
    Ok((ctx, registered))
}

/// Streams a result into `path` through a temporary file renamed into
/// place once every row is written: a failed query leaves nothing behind.
fn write_stream(
    rt: &tokio::runtime::Runtime,
    remote: Option<&Remote>,
    mut stream: datafusion::physical_plan::SendableRecordBatchStream,
    path: &Path,
    format: OutFormat,
) -> Result<usize, EngineError> {
    use datafusion::arrow::csv::WriterBuilder;
    use parquet::arrow::ArrowWriter;
    let schema = stream.schema();
    let mut failed: Option<EngineError> = None;
    let mut rows = 0usize;
    let written = atomic_write(path, |file| {
        let bad = |e: &dyn std::fmt::Display| DataError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        };
        enum Sink {
            Parquet(ArrowWriter<std::fs::File>),
            Csv(datafusion::arrow::csv::Writer<std::fs::File>),
        }
        let mut sink = match format {
            OutFormat::Parquet => {
                Sink::Parquet(ArrowWriter::try_new(file, Arc::clone(&schema), None).map_err(|e| bad(&e))?)
            }
            OutFormat::Csv => Sink::Csv(WriterBuilder::new().with_header(true).build(file)),
        };
        loop {
            let batch = match rt.block_on(guarded(remote, async { Ok(stream.next().await.transpose()?) })) {
                Ok(Some(b)) => b,
                Ok(None) => break,
                Err(e) => {
                    let line = e.to_string();
                    failed = Some(e);
                    return Err(bad(&line));
                }
            };
            rows += batch.num_rows();
            match &mut sink {
                Sink::Parquet(w) => w.write(&batch).map_err(|e| bad(&e))?,
                Sink::Csv(w) => w.write(&batch).map_err(|e| bad(&e))?,
            }
        }
        match sink {
            Sink::Parquet(w) => {
                w.close().map_err(|e| bad(&e))?;
            }
            Sink::Csv(w) => {
                w.into_inner().sync_all().map_err(|e| bad(&e))?;
            }
        }
        Ok(())
    });
    if let Some(e) = failed {
        return Err(e);
    }
    written?;
    Ok(rows)
}
