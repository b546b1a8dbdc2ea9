//! Device memory bandwidth probe (shader `copy.wgsl`), so benchmark reports
//! can put kernel throughput next to what the memory allows.
//!
//! Layer: kernels. May import std, wgpu and `super::context`.

use std::time::Instant;

use super::context::{groups, GpuContext, GpuError};

const SHADER: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/copy.wgsl"));

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    pad: [u32; 3],
}

/// Copies at least `bytes` (through a buffer no larger than the binding
/// limit) and returns bytes moved per second, reads plus writes, best of
/// three timed rounds after a warm-up. Wall-clock timing around submit and
/// wait, so small sizes understate the device.
pub fn copy_bandwidth(ctx: &GpuContext, bytes: usize) -> Result<f64, GpuError> {
    if bytes == 0 {
        return Err(GpuError::InvalidInput("copy of zero bytes".into()));
    }
    // Half the budget each for source and destination, in whole vec4s.
    let per_buffer = (bytes as u64).min(ctx.buffer_budget(None) / 2).max(16) / 16 * 16;
    let passes = (bytes as u64).div_ceil(per_buffer);
    let n = per_buffer / 16;
    ctx.capture(|| {
        let ubuf = ctx.uniform_buffer("copy params", std::mem::size_of::<Params>() as u64);
        let src = ctx.storage_buffer("copy src", per_buffer, false);
        let dst = ctx.storage_buffer("copy dst", per_buffer, true);
        ctx.write(
            &ubuf,
            &[Params {
                n: n as u32,
                pad: [0; 3],
            }],
        );
        let kernel = ctx.kernel("copy", SHADER, 2, &[2], &["main"]);
        let bind = ctx.bind_group(&kernel.layout, &[&ubuf, &src, &dst]);
        let wgs = groups(n, 256, ctx.max_groups());
        let round = |count: u64| -> Result<f64, GpuError> {
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            for _ in 0..count {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                pass.set_pipeline(&kernel.pipelines[0]);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(wgs, 1, 1);
            }
            let start = Instant::now();
            ctx.queue.submit([enc.finish()]);
            ctx.wait()?;
            Ok(start.elapsed().as_secs_f64())
        };
        round(1)?;
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            best = best.min(round(passes)?);
        }
        Ok(2.0 * (per_buffer * passes) as f64 / best.max(1e-9))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::context::test_context;

    #[test]
    fn copy_probe_reports_a_positive_rate_and_refuses_zero() {
        let Some(ctx) = test_context() else { return };
        let rate = copy_bandwidth(&ctx, 1 << 20).expect("probe");
        assert!(rate.is_finite() && rate > 0.0, "{rate}");
        assert!(matches!(copy_bandwidth(&ctx, 0), Err(GpuError::InvalidInput(_))));
    }

    #[test]
    #[ignore]
    fn copy_throughput() {
        let Some(ctx) = test_context() else { return };
        let rate = copy_bandwidth(&ctx, 64 << 20).expect("probe");
        eprintln!("copy on {}: {:.3} GB/s (read + write)", ctx.describe(), rate / 1e9);
    }
}
