//! Identification of inverse models (thesis 3.2-3.3): MIMO ARX and two-sided
//! FIR structures, structured Gram matrices, faer solves, order selection,
//! free-run estimation.

pub mod bank;
pub mod channels;
mod error;
pub mod estimate;
pub mod filter;
pub mod fit;
pub mod gram;
mod input_terms;
pub mod limits;
pub mod lpv;
pub mod model;
pub mod order;
pub mod solve;
pub mod structure;

pub use channels::{thesis_inputs, thesis_outputs, InputExpr, Output};
pub use error::IdentError;
pub use estimate::{write_estimate, Estimate};
pub use filter::Poly;
pub use fit::{fit, fit_segments, fit_within, FitConfig, Segment};
pub use limits::memory_limit_bytes;
pub use model::{Model, TargetBand};
pub use structure::Structure;
