//! The Gram sums' CPU twin: the same plan as the GPU, chunk by chunk, and
//! per block the shader's arithmetic (f32 products summed per tile, the
//! tiles summed in f32), so that streaming and tiling are checked on the
//! CPU against the f64 reference.
//!
//! Layer: kernels (part of `gpu::gram`). Imports its parent module and
//! `gpu::context`.

use super::plan::{ChunkWork, GramPlan};
use super::{out_index, GramConfig, Segment};
use crate::gpu::context::{twin_buffer_budget, GpuError};

/// CPU twin of `gram.wgsl`: same blocks, chunks and tiles, f32 products and
/// partial sums, f64 sum of the block partials. `cfg.max_buffer_bytes`
/// (default 256 MiB) stands in for the binding limit.
pub fn lagged_correlations_twin(
    data: &[f32],
    channels: usize,
    segments: &[Segment],
    max_lag: usize,
    cells: usize,
    cfg: &GramConfig,
) -> Result<Vec<f64>, GpuError> {
    let budget = twin_buffer_budget(cfg.max_buffer_bytes);
    let plan = GramPlan::new(data, channels, segments, max_lag, cells, cfg, budget)?;
    plan.run(data, &mut |work| Ok(chunk_partials(&plan, work)))
}

/// One chunk's block partials, `per_block` each, laid out as one cell's sums.
fn chunk_partials(plan: &GramPlan, work: &ChunkWork) -> Vec<f32> {
    let (c, max_lag, tile) = (plan.channels, plan.max_lag, plan.tile);
    let z = work.data;
    let mut partials = vec![0.0f32; work.table.len() * plan.per_block];
    for (part, &[start, len]) in partials.chunks_exact_mut(plan.per_block).zip(&work.table) {
        let (start, len) = (start as usize, len as usize);
        for pair in 0..c * c {
            let (i, j) = (pair / c, pair % c);
            for d in 0..=max_lag {
                let mut acc = 0.0f32;
                let mut t0 = 0;
                while t0 < len {
                    let tl = tile.min(len - t0);
                    let mut tacc = 0.0f32;
                    for tau in 0..tl {
                        let t = start + t0 + tau;
                        tacc += z[t * c + i] * z[(t - d) * c + j];
                    }
                    acc += tacc;
                    t0 += tile;
                }
                part[out_index(c, max_lag, 0, d, pair)] = acc;
            }
        }
    }
    partials
}
