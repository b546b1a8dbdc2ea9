//! The Gram sums' GPU executor: buffers sized once from the plan, one
//! dispatch of `gram.wgsl` per chunk and the partials read back. Which
//! blocks a chunk holds is decided in [`super::plan`].
//!
//! Layer: kernels (part of `gpu::gram`). Imports its parent module and
//! `gpu::context`.

use super::plan::{ChunkWork, GramPlan};
use super::{GramConfig, GramStats, Segment};
use crate::gpu::context::{groups, GpuContext, GpuError};

const SHADER: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/gram.wgsl"));
/// Must match `WG` and `LG` in `gram.wgsl`.
const WG: usize = 256;
const LG: usize = 8;

/// The uniform of `gram.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    channels: u32,
    max_lag: u32,
    pairs: u32,
    slots: u32,
    tile_len: u32,
    blocks: u32,
    per_block: u32,
    pad: u32,
}

/// [`lagged_correlations_with`] with the default blocking; returns the sums
/// flattened as `[cell][d][i][j]`.
pub fn lagged_correlations(
    ctx: &GpuContext,
    data: &[f32],
    channels: usize,
    segments: &[Segment],
    max_lag: usize,
    cells: usize,
) -> Result<Vec<f64>, GpuError> {
    lagged_correlations_with(ctx, data, channels, segments, max_lag, cells, &GramConfig::default())
        .map(|(sums, _)| sums)
}

/// The lagged sums on the GPU, streaming the data through buffers of at most
/// the binding limit (or `cfg.max_buffer_bytes`), with `max_lag` samples of
/// overlap in front of every chunk.
pub fn lagged_correlations_with(
    ctx: &GpuContext,
    data: &[f32],
    channels: usize,
    segments: &[Segment],
    max_lag: usize,
    cells: usize,
    cfg: &GramConfig,
) -> Result<(Vec<f64>, GramStats), GpuError> {
    let budget = ctx.buffer_budget(cfg.max_buffer_bytes);
    let plan = GramPlan::new(data, channels, segments, max_lag, cells, cfg, budget)?;
    let mut stats = plan.stats();
    if plan.chunks.is_empty() {
        return Ok((plan.zeros(), stats));
    }
    let pairs = channels * channels;
    let per_block = plan.per_block;
    let slots = pairs * (max_lag + 1).div_ceil(LG);
    let max_blocks = plan.max_blocks();

    let out = ctx.capture(|| {
        let zbuf = ctx.storage_buffer("gram z", 4 * plan.max_window_floats() as u64, false);
        let bbuf = ctx.storage_buffer("gram blocks", 8 * max_blocks as u64, false);
        let pbytes = 4 * (max_blocks * per_block) as u64;
        let pbuf = ctx.storage_buffer("gram partials", pbytes, true);
        let staging = ctx.staging_buffer("gram readback", pbytes);
        let ubuf = ctx.uniform_buffer("gram params", std::mem::size_of::<Params>() as u64);
        stats.peak_device_bytes = zbuf.size() + bbuf.size() + pbuf.size() + staging.size() + ubuf.size();
        let kernel = ctx.kernel("gram", SHADER, 3, &[3], &["main"]);
        let bind = ctx.bind_group(&kernel.layout, &[&ubuf, &zbuf, &bbuf, &pbuf]);

        let mut exec = |work: &ChunkWork| -> Result<Vec<f32>, GpuError> {
            let count = work.table.len();
            let params = Params {
                channels: channels as u32,
                max_lag: max_lag as u32,
                pairs: pairs as u32,
                slots: slots as u32,
                tile_len: plan.tile as u32,
                blocks: count as u32,
                per_block: per_block as u32,
                pad: 0,
            };
            ctx.write(&zbuf, work.data);
            ctx.write(&bbuf, &work.table);
            ctx.write(&ubuf, &[params]);
            stats.bytes_uploaded += 4 * work.data.len() as u64 + 8 * count as u64 + 32;

            let floats = count * per_block;
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                pass.set_pipeline(&kernel.pipelines[0]);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(groups(count as u64, 1, ctx.max_groups()), slots.div_ceil(WG) as u32, 1);
            }
            enc.copy_buffer_to_buffer(&pbuf, 0, &staging, 0, 4 * floats as u64);
            ctx.queue.submit([enc.finish()]);
            let partials = ctx.read_f32(&staging, floats)?;
            stats.bytes_read_back += 4 * floats as u64;
            Ok(partials)
        };
        plan.run(data, &mut exec)
    })?;
    Ok((out, stats))
}
