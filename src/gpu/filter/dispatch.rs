//! The filter bank's GPU executor: device buffers (grown on demand and
//! reused across batches), bind groups, uploads, the four dispatches of
//! `filter.wgsl` per batch, and the readback. What each dispatch computes is
//! decided in [`super::plan`]; nothing here changes it.
//!
//! Layer: kernels (part of `gpu::filter`). Imports its parent module and
//! `gpu::context`.

use super::plan::{run_plan, Batch};
use super::{FilterConfig, FilterStats, PackedFilter, RunInput, MAX_GROUPS, WG};
use crate::gpu::context::{GpuContext, GpuError, Kernel};

const SHADER: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/filter.wgsl"));

/// The uniform of `filter.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    jobs: u32,
    chunks: u32,
    chunk_len: u32,
    pad: u32,
}

/// [`run_filters_with`] with the default chunking; output `[model * R + run]`,
/// time-major ny channels.
pub fn run_filters(ctx: &GpuContext, models: &[PackedFilter], runs: &[RunInput]) -> Result<Vec<Vec<f32>>, GpuError> {
    run_filters_with(ctx, models, runs, &FilterConfig::default()).map(|(y, _)| y)
}

/// Device buffers, grown on demand and reused across batches.
struct Buffers {
    models: wgpu::Buffer,
    jobs: wgpu::Buffer,
    chunks: wgpu::Buffer,
    coef: wgpu::Buffer,
    input: wgpu::Buffer,
    output: wgpu::Buffer,
    states: wgpu::Buffer,
    staging: wgpu::Buffer,
    params: wgpu::Buffer,
}

impl Buffers {
    fn new(ctx: &GpuContext, b: &Batch) -> Buffers {
        let bytes = |floats: usize| 4 * floats as u64;
        Buffers {
            models: ctx.storage_buffer("filter models", std::mem::size_of_val(b.descs) as u64, false),
            jobs: ctx.storage_buffer("filter jobs", std::mem::size_of_val(&b.jobs[..]) as u64, false),
            chunks: ctx.storage_buffer("filter chunks", 8 * b.chunks.len() as u64, false),
            coef: ctx.storage_buffer("filter coefficients", bytes(b.coef.len()), false),
            input: ctx.storage_buffer("filter input", bytes(b.input.len()), false),
            output: ctx.storage_buffer("filter output", bytes(b.out_floats), true),
            states: ctx.storage_buffer("filter states", bytes(b.states.len()), true),
            staging: ctx.staging_buffer("filter readback", bytes(b.out_floats)),
            params: ctx.uniform_buffer("filter params", std::mem::size_of::<Params>() as u64),
        }
    }

    fn fits(&self, b: &Batch) -> bool {
        self.models.size() >= std::mem::size_of_val(b.descs) as u64
            && self.jobs.size() >= std::mem::size_of_val(&b.jobs[..]) as u64
            && self.chunks.size() >= 8 * b.chunks.len() as u64
            && self.coef.size() >= 4 * b.coef.len() as u64
            && self.input.size() >= 4 * b.input.len() as u64
            && self.output.size() >= 4 * b.out_floats as u64
            && self.states.size() >= 4 * b.states.len() as u64
    }

    fn bytes(&self) -> u64 {
        [
            &self.models,
            &self.jobs,
            &self.chunks,
            &self.coef,
            &self.input,
            &self.output,
            &self.states,
            &self.staging,
            &self.params,
        ]
        .iter()
        .map(|b| b.size())
        .sum()
    }
}

/// The bank on the GPU, streaming long runs in windows that fit the binding
/// limit (or `cfg.max_buffer_bytes`).
pub fn run_filters_with(
    ctx: &GpuContext,
    models: &[PackedFilter],
    runs: &[RunInput],
    cfg: &FilterConfig,
) -> Result<(Vec<Vec<f32>>, FilterStats), GpuError> {
    let budget = ctx.buffer_budget(cfg.max_buffer_bytes);
    let mut io = FilterStats::default();
    let (y, plan) = ctx.capture(|| {
        if ctx.max_groups() < MAX_GROUPS as u32 {
            return Err(GpuError::Device(format!(
                "the adapter allows {} workgroups per dispatch, fewer than WebGPU's {MAX_GROUPS}",
                ctx.max_groups()
            )));
        }
        let kernel = ctx.kernel(
            "filter",
            SHADER,
            7,
            &[6, 7],
            &["inputs", "zero_state", "carry", "correct"],
        );
        let mut bufs: Option<(Buffers, wgpu::BindGroup)> = None;
        let mut loaded_group = None;
        let mut exec = |b: &Batch| -> Result<Vec<f32>, GpuError> {
            if !bufs.as_ref().is_some_and(|(bb, _)| bb.fits(b)) {
                drop(bufs.take());
                let nb = Buffers::new(ctx, b);
                let bind = ctx.bind_group(
                    &kernel.layout,
                    &[
                        &nb.params, &nb.models, &nb.jobs, &nb.chunks, &nb.coef, &nb.input, &nb.output, &nb.states,
                    ],
                );
                bufs = Some((nb, bind));
                loaded_group = None;
            }
            let Some((bb, bind)) = bufs.as_ref() else {
                return Err(GpuError::Device("buffers".into()));
            };
            io.peak_device_bytes = io.peak_device_bytes.max(bb.bytes());
            if loaded_group != Some(b.group) {
                ctx.write(&bb.models, b.descs);
                ctx.write(&bb.coef, b.coef);
                io.bytes_uploaded += (std::mem::size_of_val(b.descs) + 4 * b.coef.len()) as u64;
                loaded_group = Some(b.group);
            }
            io.bytes_uploaded += upload(ctx, bb, b);
            io.bytes_read_back += 4 * b.out_floats as u64;
            submit(ctx, &kernel, bb, bind, b)
        };
        run_plan(models, runs, cfg, budget, &mut exec)
    })?;
    let stats = FilterStats {
        batches: plan.batches,
        chunks: plan.chunks,
        loop_passes: plan.loop_passes,
        ..io
    };
    Ok((y, stats))
}

/// Writes a batch's own tables (not the group's models and coefficients);
/// returns the bytes written.
fn upload(ctx: &GpuContext, bb: &Buffers, b: &Batch) -> u64 {
    let params = Params {
        jobs: b.jobs.len() as u32,
        chunks: b.chunks.len() as u32,
        chunk_len: b.chunk_len as u32,
        pad: 0,
    };
    ctx.write(&bb.params, &[params]);
    ctx.write(&bb.jobs, &b.jobs);
    ctx.write(&bb.chunks, &b.chunks);
    ctx.write(&bb.input, &b.input);
    ctx.write(&bb.states, &b.states);
    (16 + std::mem::size_of_val(&b.jobs[..]) + 8 * b.chunks.len() + 4 * (b.input.len() + b.states.len())) as u64
}

/// The four passes over an uploaded batch, then its output read back.
fn submit(
    ctx: &GpuContext,
    kernel: &Kernel,
    bb: &Buffers,
    bind: &wgpu::BindGroup,
    b: &Batch,
) -> Result<Vec<f32>, GpuError> {
    // One invocation per sample slot, per chunk, one workgroup per job: the
    // plan keeps each count within MAX_GROUPS workgroups.
    let nch = b.chunks.len() as u64;
    let slots = nch * b.chunk_len as u64;
    let dispatch = [
        slots.div_ceil(WG),
        nch.div_ceil(WG),
        b.jobs.len() as u64,
        slots.div_ceil(WG),
    ];
    if dispatch.iter().any(|&n| n > MAX_GROUPS) {
        return Err(GpuError::Device(format!(
            "plan exceeds {MAX_GROUPS} workgroups: {dispatch:?}"
        )));
    }
    let mut enc = ctx
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
    for (pipe, n) in kernel.pipelines.iter().zip(dispatch) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
        pass.set_pipeline(pipe);
        pass.set_bind_group(0, bind, &[]);
        pass.dispatch_workgroups(n as u32, 1, 1);
    }
    enc.copy_buffer_to_buffer(&bb.output, 0, &bb.staging, 0, 4 * b.out_floats as u64);
    ctx.queue.submit([enc.finish()]);
    ctx.read_f32(&bb.staging, b.out_floats)
}
