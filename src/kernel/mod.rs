//! Layer: kernels (the bottom layer, beside `simd`). Pure numerics over
//! slices: the signal matrix runs travel in, the polynomial model form and
//! its free run, long FIRs by FFT, lagged Gram matrices, many SISO filters at once. May import only `simd`, `rng` (tests) and external
//! crates; never `compute`, `ident` or anything above them, so that the
//! compute backends and the identification engine can both build on it.

pub mod fft_fir;
pub mod gram;
mod input_terms;
pub mod poly;
pub mod signals;
pub mod siso_filters;

pub use gram::LagGram;
pub use poly::Poly;
pub use signals::{Signals, SignalsError};
