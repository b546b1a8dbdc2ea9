//! Why identification failed: one enum for the whole layer.
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

use super::channels::ChannelError;
use super::limits::{human_bytes, MIN_ROWS_PER_PARAMETER};
use super::structure::StructureError;
use crate::data::DataError;

#[derive(Debug, thiserror::Error)]
pub enum IdentError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Structure(#[from] StructureError),
    #[error("{file}: {source}")]
    Channel { file: String, source: ChannelError },
    #[error("no usable training data: {0}")]
    NoData(String),
    #[error("channel `{0}` is constant over the training data: it cannot be scaled or identified")]
    Constant(String),
    #[error("{path}: {what}")]
    BadModel { path: String, what: String },
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Compute(#[from] crate::compute::ComputeError),
    /// A parameter outside its documented range (see `ident::limits`),
    /// named by its command-line flag: a usage error, found before any
    /// data is read or any work starts.
    #[error("{flag} {value}: {rule}")]
    Param { flag: String, value: String, rule: String },
    /// Too few rows for the parameters: the least-squares problem would be
    /// (nearly) underdetermined.
    #[error(
        "{rows} usable rows for {params} parameters per output; need at least {need} \
         ({MIN_ROWS_PER_PARAMETER} per parameter): give more data or lower {lower}"
    )]
    TooFewRows {
        rows: usize,
        params: usize,
        need: usize,
        lower: String,
    },
    /// The model's history is at least as long as every segment, so no
    /// segment has a single usable row.
    #[error(
        "the model looks {history} samples back, but the longest segment has {longest} samples: \
         lower {lower}, or give longer runs"
    )]
    HistoryTooLong {
        history: usize,
        longest: usize,
        lower: String,
    },
    /// The job's estimated peak memory exceeds the limit.
    #[error(
        "{job} needs about {} ({part}) but the memory limit is {}: {lower}, or raise --max-memory",
        human_bytes(*.estimate_bytes as f64),
        human_bytes(*.limit_bytes as f64)
    )]
    Memory {
        job: &'static str,
        estimate_bytes: u64,
        limit_bytes: u64,
        /// The largest part of the estimate, with its size.
        part: String,
        lower: String,
    },
    /// A fit whose output recursion diverges, without `--stabilise`.
    #[error(
        "the fitted model is unstable (spectral radius {0:.4} >= 1): its free run diverges; \
         refit with --stabilise, lower orders or --ridge"
    )]
    Unstable(f64),
}

impl IdentError {
    /// Bad usage (exit code 2): a parameter outside its range or a
    /// structure that does not fit the channels, found before any data was
    /// used. Everything else is bad input or a job the data or machine
    /// cannot carry (exit code 1).
    pub fn is_usage(&self) -> bool {
        matches!(self, IdentError::Param { .. } | IdentError::Structure(_))
    }
}
