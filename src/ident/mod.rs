//! Identification of inverse models (thesis 3.2-3.3): MIMO ARX and two-sided
//! FIR structures, structured Gram matrices, faer solves, order selection,
//! free-run estimation.
//!
//! Layer: identification. May import `kernel`, `compute`, `data` and
//! `track`; never `assess`, `uncertainty`, the workflows or the CLI. The
//! kernels it runs on (`Poly`, `LagGram`) live in `kernel` and are
//! re-exported here at their old paths.

pub mod channels;
pub mod config;
mod error;
pub mod estimate;
pub mod fit;
pub mod grid;
pub mod limits;
pub mod lpv;
pub mod model;
pub mod order;
pub mod prepare;
pub mod solve;
pub mod structure;

// The kernels this engine runs on, at the paths they had before they moved
// down to `kernel` (below `compute`, which uses them too).
pub use crate::kernel::gram;
pub use crate::kernel::poly as filter;

pub use crate::kernel::Poly;
pub use channels::{thesis_inputs, thesis_outputs, InputExpr, Output};
pub use error::IdentError;
pub use estimate::{write_estimate, Estimate};
pub use fit::{fit, fit_segments, fit_within, FitConfig, Segment};
pub use limits::memory_limit_bytes;
pub use model::{Model, TargetBand};
pub use structure::Structure;
