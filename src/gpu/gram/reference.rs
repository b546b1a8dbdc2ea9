//! The Gram sums' f64 reference: the defining double sum, sharing no code
//! with the plan or the executors (only the input checks).
//!
//! Layer: kernels (part of `gpu::gram`). Imports its parent module and
//! `gpu::context`'s error type.

use super::{out_index, validate, Segment};
use crate::gpu::context::GpuError;

/// Plain f64 reference: the defining double sum, nothing else.
pub fn lagged_correlations_ref(
    data: &[f32],
    channels: usize,
    segments: &[Segment],
    max_lag: usize,
    cells: usize,
) -> Result<Vec<f64>, GpuError> {
    validate(data, channels, segments, max_lag, cells)?;
    let c = channels;
    let mut out = vec![0.0f64; cells * (max_lag + 1) * c * c];
    let z = |t: usize, i: usize| data[t * c + i] as f64;
    for s in segments {
        for d in 0..=max_lag {
            for i in 0..c {
                for j in 0..c {
                    let sum: f64 = (s.start..s.len)
                        .map(|t| z(s.offset + t, i) * z(s.offset + t - d, j))
                        .sum();
                    out[out_index(c, max_lag, s.cell, d, i * c + j)] += sum;
                }
            }
        }
    }
    Ok(out)
}
