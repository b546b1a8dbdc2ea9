//! The Fleet dataset as DataFusion's table `fleet`: a listing table over the
//! dataset's root with the hive columns `line`, `date` and `vehicle`
//! (strings), and the table function `estimates` bound to the same root.
//!
//! The table's columns are the union of the recordings' columns, read from
//! each file's footer: recordings come from several writers (DESIGN.md), so
//! one may lack `x_reported` or store accelerations as f32 where another
//! has f64. A column that is f32 in some files and f64 in others is f64;
//! DataFusion widens the f32 files as it reads them. Any other disagreement
//! is refused, naming both files.

use super::estimates::EstimatesFunction;
use super::EngineError;
use crate::data::{scan_fleet, DataError, FleetFilter};
use datafusion::arrow::datatypes::{DataType, Field, Schema};
use datafusion::datasource::file_format::parquet::ParquetFormat;
use datafusion::datasource::listing::{ListingOptions, ListingTable, ListingTableConfig, ListingTableUrl};
use datafusion::prelude::SessionContext;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The hive partition columns of a Fleet dataset, outermost first.
pub const PARTITION_COLUMNS: [&str; 3] = ["line", "date", "vehicle"];

/// What `register` put in the session.
#[derive(Debug, Clone)]
pub struct Registered {
    /// The fleet folder and every recording in it (what outputs must not replace).
    pub inputs: Vec<PathBuf>,
    /// The `estimates` function, which remembers the banks queries name.
    pub estimates: Arc<EstimatesFunction>,
    /// The `gram_states` function, likewise.
    pub grams: Arc<EstimatesFunction>,
}

/// Registers `fleet` and `estimates` on a session.
pub async fn register(ctx: &SessionContext, root: &Path) -> Result<Registered, EngineError> {
    let root = root.canonicalize().map_err(|e| {
        EngineError::Data(DataError::Io {
            path: root.to_path_buf(),
            source: e,
        })
    })?;
    let scan = scan_fleet(&root, &FleetFilter::default())?;
    if scan.entries.is_empty() {
        return Err(EngineError::Schema {
            path: root.clone(),
            what: "no recordings (line=<id>/date=<YYYY-MM-DD>/vehicle=<id>/<run>.parquet)".into(),
        });
    }
    let paths: Vec<PathBuf> = scan.entries.iter().map(|e| e.path.clone()).collect();
    let schema = union_schema(&paths)?;
    let mut url = root.display().to_string();
    if !url.ends_with('/') {
        url.push('/');
    }
    let url = ListingTableUrl::parse(&url)?;
    let options = ListingOptions::new(Arc::new(ParquetFormat::default()))
        .with_file_extension(".parquet")
        .with_table_partition_cols(
            PARTITION_COLUMNS
                .iter()
                .map(|c| (c.to_string(), DataType::Utf8))
                .collect(),
        );
    let config = ListingTableConfig::new(url)
        .with_listing_options(options)
        .with_schema(Arc::new(schema));
    ctx.register_table("fleet", Arc::new(ListingTable::try_new(config)?))?;
    let estimates = Arc::new(EstimatesFunction::new(root.clone(), &scan.entries));
    ctx.register_udtf("estimates", estimates.clone());
    let grams = Arc::new(EstimatesFunction::grams(root.clone(), &scan.entries));
    ctx.register_udtf("gram_states", grams.clone());
    ctx.register_udaf(datafusion::logical_expr::AggregateUDF::from(
        super::grams::MergeGrams::new(),
    ));
    let mut inputs = vec![root];
    inputs.extend(paths);
    Ok(Registered {
        inputs,
        estimates,
        grams,
    })
}

/// The union of the files' columns (first seen first), without metadata; a
/// column some files lack is nullable (it reads as null in them).
fn union_schema(paths: &[PathBuf]) -> Result<Schema, EngineError> {
    // each column with the first file that has it and how many files do
    let mut fields: Vec<(Field, PathBuf, usize)> = Vec::new();
    for p in paths {
        for f in file_schema(p)?.fields() {
            match fields.iter_mut().find(|(g, _, _)| g.name() == f.name()) {
                None => fields.push((
                    Field::new(f.name(), f.data_type().clone(), f.is_nullable()),
                    p.clone(),
                    1,
                )),
                Some((g, first, seen)) => {
                    let t = match (g.data_type(), f.data_type()) {
                        (a, b) if a == b => a.clone(),
                        (DataType::Float32, DataType::Float64) | (DataType::Float64, DataType::Float32) => {
                            DataType::Float64
                        }
                        (a, b) => {
                            return Err(EngineError::Schema {
                                path: p.clone(),
                                what: format!(
                                    "column `{}` is {b} here but {a} in {}: one table cannot hold both",
                                    f.name(),
                                    first.display()
                                ),
                            })
                        }
                    };
                    *g = Field::new(g.name(), t, g.is_nullable() || f.is_nullable());
                    *seen += 1;
                }
            }
        }
    }
    Ok(Schema::new(
        fields
            .into_iter()
            .map(|(f, _, seen)| {
                let nullable = f.is_nullable() || seen < paths.len();
                f.with_nullable(nullable)
            })
            .collect::<Vec<_>>(),
    ))
}

/// A Parquet file's Arrow schema, from its footer alone.
fn file_schema(path: &Path) -> Result<datafusion::arrow::datatypes::SchemaRef, EngineError> {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let file = std::fs::File::open(path).map_err(|e| DataError::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| DataError::Parquet {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })?;
    Ok(builder.schema().clone())
}
