use super::channels::ChannelError;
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
}
