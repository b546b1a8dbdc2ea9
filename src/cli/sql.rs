//! `fleetgeom sql`: SQL over a Fleet dataset on Apache DataFusion,
//! in-process or on a cluster of `fleetgeom cluster` processes.

use super::cluster::ExecutorWaitArg;
use super::{usage, Globals};
use anyhow::Result;
use clap::Args;
use fleetgeom::engine::{run_sql, EngineError, OutFormat, SqlJob, SqlResult};
use std::path::PathBuf;

#[derive(Args)]
pub struct SqlArgs {
    /// Fleet dataset folder (line=/date=/vehicle= folders): the table `fleet`, with the columns line, date, vehicle.
    #[arg(long)]
    fleet: PathBuf,
    /// Run on a Ballista cluster of `fleetgeom cluster` processes (default: in this process).
    #[arg(long, value_name = "df://HOST:PORT")]
    cluster: Option<String>,
    #[command(flatten)]
    executor_wait: ExecutorWaitArg,
    /// Write the result to FILE.parquet or FILE.csv instead of printing it.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    /// The query, e.g. "SELECT vehicle, count(*) FROM fleet GROUP BY vehicle"; the table function
    /// estimates('BANK') gives the nightly job's estimates of every recording. Only queries run
    /// (SELECT, WITH, EXPLAIN, SHOW, DESCRIBE): COPY, INSERT, CREATE, SET and the like are refused (exit 2).
    query: String,
}

pub fn run(a: SqlArgs, g: &Globals) -> Result<()> {
    if let Some(out) = &a.out {
        if OutFormat::of(out).is_none() {
            usage!("--out {}: the file must end in .parquet or .csv", out.display());
        }
    }
    let cluster = match &a.cluster {
        Some(c) => Some(a.executor_wait.addr(c)?),
        None => None,
    };
    let job = SqlJob {
        fleet: a.fleet,
        cluster,
        sql: a.query,
        out: a.out,
        memory_limit: g.memory_limit,
    };
    let result = match run_sql(&job) {
        Err(EngineError::NotAQuery(e)) => usage!("{e}"),
        other => other?,
    };
    match result {
        SqlResult::Table { text, .. } => println!("{text}"),
        SqlResult::Written { path, rows } => eprintln!("wrote {rows} rows to {}", path.display()),
    }
    Ok(())
}
