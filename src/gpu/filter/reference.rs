//! The filter bank's f64 reference: the defining recurrence, sample by
//! sample, sharing no code with the plan or the executors (only the input
//! checks), so that it can tell either of them wrong.
//!
//! Layer: kernels (part of `gpu::filter`). Imports its parent module and
//! `gpu::context`'s error type.

use super::{validate, PackedFilter, RunInput};
use crate::gpu::context::GpuError;

/// Plain f64 reference: the defining recurrence, sample by sample.
pub fn filter_ref(model: &PackedFilter, run: &RunInput) -> Result<Vec<f64>, GpuError> {
    validate(std::slice::from_ref(model), std::slice::from_ref(run))?;
    let (ny, nu, n) = (model.ny, model.nu, run.len);
    let phys = |t: usize| if model.reverse { n - 1 - t } else { t };
    let u = |t: i64, i: usize| -> f64 {
        if t < 0 || t >= n as i64 {
            0.0
        } else {
            run.data[phys(t as usize) * nu + i] as f64
        }
    };
    let mut y = vec![0.0f64; n * ny];
    for t in 0..n {
        for o in 0..ny {
            let mut acc = 0.0;
            for k in 1..=model.na.min(t) {
                for p in 0..ny {
                    acc -= model.a[((k - 1) * ny + o) * ny + p] as f64 * y[(t - k) * ny + p];
                }
            }
            for j in 0..model.nb() {
                let ti = t as i64 - model.b_first_lag as i64 - j as i64;
                for i in 0..nu {
                    acc += model.b[(j * ny + o) * nu + i] as f64 * u(ti, i);
                }
            }
            y[t * ny + o] = acc;
        }
    }
    let mut out = vec![0.0f64; n * ny];
    for t in 0..n {
        let p = phys(t);
        out[p * ny..(p + 1) * ny].copy_from_slice(&y[t * ny..(t + 1) * ny]);
    }
    Ok(out)
}
