//! Lagged correlation sums for structured Gram matrices (shader `gram.wgsl`).
//!
//! For every cell and lag d in 0..=D: S_d[i][j] = sum over the cell's segments
//! of sum_{t=m}^{n-1} z_i(t) z_j(t-d). The shader sums f32 products per tile
//! and per block of time; the per-block partials come back and are added in
//! f64 here, so the f32 error stays that of one block (design: f32 kernels,
//! f64 final reductions).

use super::context::{groups, GpuContext, GpuError};

const SHADER: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/gram.wgsl"));
/// Must match `WG`, `LG` and `TILE_FLOATS` in `gram.wgsl`.
const WG: usize = 256;
const LG: usize = 8;
const TILE_FLOATS: usize = 4096;

/// A stretch of the stacked signal: samples `offset .. offset + len` of the
/// data; sums run over t = `start` .. `len` (t relative to `offset`), so
/// `start >= max_lag` keeps every lagged sample inside the segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    pub offset: usize,
    pub len: usize,
    pub start: usize,
    pub cell: usize,
}

/// Blocking of the sums; exposed so tests can force tiny blocks and buffers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GramConfig {
    /// Samples per block (one f32 partial per block and coefficient).
    pub block_len: usize,
    /// Samples per shared-memory tile inside a block (clipped to fit).
    pub tile_len: usize,
    /// Cap on any one device buffer, bytes; bigger data streams in chunks.
    pub max_buffer_bytes: Option<u64>,
}

impl Default for GramConfig {
    fn default() -> Self {
        GramConfig {
            block_len: 512,
            tile_len: 128,
            max_buffer_bytes: None,
        }
    }
}

/// Memory and traffic of one GPU call, for benchmark reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GramStats {
    pub bytes_uploaded: u64,
    pub bytes_read_back: u64,
    /// Sum of the device buffers' sizes (all live at once).
    pub peak_device_bytes: u64,
    pub chunks: usize,
    pub blocks: usize,
}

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

/// One block of time: absolute first sample, length, cell.
#[derive(Debug, Clone, Copy)]
struct Block {
    start: usize,
    len: usize,
    cell: usize,
}

/// Consecutive blocks (sorted by start) whose data window `lo .. hi` fits a buffer.
#[derive(Debug, Clone)]
struct Chunk {
    lo: usize,
    hi: usize,
    first: usize,
    count: usize,
}

fn validate(data: &[f32], channels: usize, segments: &[Segment], max_lag: usize, cells: usize) -> Result<(), GpuError> {
    if channels == 0 {
        return Err(GpuError::InvalidInput("zero channels".into()));
    }
    if !data.len().is_multiple_of(channels) {
        return Err(GpuError::InvalidInput(format!(
            "data length {} is not a multiple of {channels} channels",
            data.len()
        )));
    }
    let samples = data.len() / channels;
    for (k, s) in segments.iter().enumerate() {
        if s.cell >= cells {
            return Err(GpuError::InvalidInput(format!(
                "segment {k}: cell {} but only {cells} cells",
                s.cell
            )));
        }
        if s.start < max_lag || s.start > s.len {
            return Err(GpuError::InvalidInput(format!(
                "segment {k}: start {} must lie in max_lag {max_lag} ..= len {}",
                s.start, s.len
            )));
        }
        if s.offset.checked_add(s.len).is_none_or(|end| end > samples) {
            return Err(GpuError::InvalidInput(format!(
                "segment {k}: samples {} + {} beyond the data's {samples}",
                s.offset, s.len
            )));
        }
    }
    Ok(())
}

fn out_index(channels: usize, max_lag: usize, cell: usize, d: usize, pair: usize) -> usize {
    (cell * (max_lag + 1) + d) * channels * channels + pair
}

/// Tile length the shader will use: whole tiles plus their lag history
/// must fit its shared array.
fn effective_tile(cfg: &GramConfig, channels: usize, max_lag: usize) -> Result<usize, GpuError> {
    let rows = TILE_FLOATS / channels;
    if rows <= max_lag {
        return Err(GpuError::TooLarge(format!(
            "{channels} channels x max lag {max_lag} exceed the shader's {TILE_FLOATS}-float tile"
        )));
    }
    Ok(cfg.tile_len.clamp(1, rows - max_lag))
}

fn plan_blocks(segments: &[Segment], block_len: usize) -> Vec<Block> {
    let step = block_len.max(1);
    let mut blocks = Vec::new();
    for s in segments {
        let mut t = s.start;
        while t < s.len {
            let len = step.min(s.len - t);
            blocks.push(Block {
                start: s.offset + t,
                len,
                cell: s.cell,
            });
            t += len;
        }
    }
    blocks.sort_by_key(|b| b.start);
    blocks
}

fn plan_chunks(
    blocks: &[Block],
    channels: usize,
    max_lag: usize,
    per_block: usize,
    budget: u64,
) -> Result<Vec<Chunk>, GpuError> {
    let max_window = (budget / (4 * channels as u64)) as usize;
    let max_blocks = ((budget / (4 * per_block as u64)) as usize).min((budget / 8) as usize);
    if max_blocks == 0 {
        return Err(GpuError::TooLarge(format!(
            "{per_block} partial sums per block exceed the {budget}-byte buffer budget"
        )));
    }
    let mut chunks: Vec<Chunk> = Vec::new();
    for (k, b) in blocks.iter().enumerate() {
        let lo = b.start - max_lag;
        let hi = b.start + b.len;
        if hi - lo > max_window {
            return Err(GpuError::TooLarge(format!(
                "a block of {} samples plus lag {max_lag} exceeds the {budget}-byte buffer budget",
                b.len
            )));
        }
        if let Some(c) = chunks.last_mut() {
            let new_hi = c.hi.max(hi);
            if c.count < max_blocks && new_hi - c.lo <= max_window {
                c.hi = new_hi;
                c.count += 1;
                continue;
            }
        }
        chunks.push(Chunk {
            lo,
            hi,
            first: k,
            count: 1,
        });
    }
    Ok(chunks)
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
    validate(data, channels, segments, max_lag, cells)?;
    let pairs = channels * channels;
    let per_block = (max_lag + 1) * pairs;
    let mut out = vec![0.0f64; cells * per_block];
    let tile = effective_tile(cfg, channels, max_lag)?;
    let blocks = plan_blocks(segments, cfg.block_len);
    let budget = ctx.buffer_budget(cfg.max_buffer_bytes);
    let chunks = plan_chunks(&blocks, channels, max_lag, per_block, budget)?;
    let mut stats = GramStats {
        chunks: chunks.len(),
        blocks: blocks.len(),
        ..GramStats::default()
    };
    if chunks.is_empty() {
        return Ok((out, stats));
    }
    let slots = pairs * (max_lag + 1).div_ceil(LG);
    let max_window = chunks.iter().map(|c| c.hi - c.lo).max().unwrap_or(0) * channels;
    let max_blocks = chunks.iter().map(|c| c.count).max().unwrap_or(0);

    ctx.capture(|| {
        let zbuf = ctx.storage_buffer("gram z", 4 * max_window as u64, false);
        let bbuf = ctx.storage_buffer("gram blocks", 8 * max_blocks as u64, false);
        let pbytes = 4 * (max_blocks * per_block) as u64;
        let pbuf = ctx.storage_buffer("gram partials", pbytes, true);
        let staging = ctx.staging_buffer("gram readback", pbytes);
        let ubuf = ctx.uniform_buffer("gram params", std::mem::size_of::<Params>() as u64);
        stats.peak_device_bytes = zbuf.size() + bbuf.size() + pbuf.size() + staging.size() + ubuf.size();
        let kernel = ctx.kernel("gram", SHADER, 3, &[3], &["main"]);
        let bind = ctx.bind_group(&kernel.layout, &[&ubuf, &zbuf, &bbuf, &pbuf]);

        for chunk in &chunks {
            let blks = &blocks[chunk.first..chunk.first + chunk.count];
            let table: Vec<[u32; 2]> = blks
                .iter()
                .map(|b| [(b.start - chunk.lo) as u32, b.len as u32])
                .collect();
            let params = Params {
                channels: channels as u32,
                max_lag: max_lag as u32,
                pairs: pairs as u32,
                slots: slots as u32,
                tile_len: tile as u32,
                blocks: chunk.count as u32,
                per_block: per_block as u32,
                pad: 0,
            };
            let zs = &data[chunk.lo * channels..chunk.hi * channels];
            ctx.write(&zbuf, zs);
            ctx.write(&bbuf, &table);
            ctx.write(&ubuf, &[params]);
            stats.bytes_uploaded += 4 * zs.len() as u64 + 8 * table.len() as u64 + 32;

            let floats = chunk.count * per_block;
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                pass.set_pipeline(&kernel.pipelines[0]);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(
                    groups(chunk.count as u64, 1, ctx.max_groups()),
                    slots.div_ceil(WG) as u32,
                    1,
                );
            }
            enc.copy_buffer_to_buffer(&pbuf, 0, &staging, 0, 4 * floats as u64);
            ctx.queue.submit([enc.finish()]);
            let partials = ctx.read_f32(&staging, floats)?;
            stats.bytes_read_back += 4 * floats as u64;
            for (b, part) in blks.iter().zip(partials.chunks_exact(per_block)) {
                let dst = &mut out[b.cell * per_block..(b.cell + 1) * per_block];
                for (o, v) in dst.iter_mut().zip(part) {
                    *o += *v as f64;
                }
            }
        }
        Ok(())
    })?;
    Ok((out, stats))
}

/// CPU twin of `gram.wgsl`: same blocks and tiles, f32 products and partial
/// sums, f64 sum of the block partials.
pub fn lagged_correlations_twin(
    data: &[f32],
    channels: usize,
    segments: &[Segment],
    max_lag: usize,
    cells: usize,
    cfg: &GramConfig,
) -> Result<Vec<f64>, GpuError> {
    validate(data, channels, segments, max_lag, cells)?;
    let c = channels;
    let pairs = c * c;
    let tile = effective_tile(cfg, c, max_lag)?;
    let mut out = vec![0.0f64; cells * (max_lag + 1) * pairs];
    for b in plan_blocks(segments, cfg.block_len) {
        for pair in 0..pairs {
            let (i, j) = (pair / c, pair % c);
            for d in 0..=max_lag {
                let mut acc = 0.0f32;
                let mut t0 = 0;
                while t0 < b.len {
                    let tl = tile.min(b.len - t0);
                    let mut tacc = 0.0f32;
                    for tau in 0..tl {
                        let t = b.start + t0 + tau;
                        tacc += data[t * c + i] * data[(t - d) * c + j];
                    }
                    acc += tacc;
                    t0 += tile;
                }
                out[out_index(c, max_lag, b.cell, d, pair)] += acc as f64;
            }
        }
    }
    Ok(out)
}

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::context::test_context;
    use crate::rng::Rng;

    struct Case {
        data: Vec<f32>,
        channels: usize,
        segments: Vec<Segment>,
        max_lag: usize,
        cells: usize,
    }

    fn random_case(rng: &mut Rng, channels: usize, max_lag: usize, max_len: usize) -> Case {
        let nseg = 1 + (rng.uniform() * 5.0) as usize;
        let cells = 1 + (rng.uniform() * 3.0) as usize;
        let mut segments = Vec::new();
        let mut total = 0;
        for _ in 0..nseg {
            let len = max_lag + 1 + (rng.uniform() * max_len as f64) as usize;
            let start = max_lag + (rng.uniform() * 3.0) as usize;
            let gap = (rng.uniform() * 7.0) as usize;
            segments.push(Segment {
                offset: total + gap,
                len,
                start: start.min(len),
                cell: (rng.uniform() * cells as f64) as usize,
            });
            total += gap + len;
        }
        // One segment overlapping another, as overlapping windows may.
        if let Some(&s) = segments.first() {
            segments.push(Segment {
                offset: s.offset + s.len / 2,
                len: s.len / 2 + max_lag,
                start: max_lag,
                cell: cells - 1,
            });
        }
        let data = (0..(total + max_lag) * channels)
            .map(|_| rng.normal() as f32 + 0.3)
            .collect();
        Case {
            data,
            channels,
            segments,
            max_lag,
            cells,
        }
    }

    /// Sum of |terms| of each coefficient: the reference on |z|.
    fn abs_sums(case: &Case) -> Vec<f64> {
        let abs: Vec<f32> = case.data.iter().map(|v| v.abs()).collect();
        lagged_correlations_ref(&abs, case.channels, &case.segments, case.max_lag, case.cells).expect("valid case")
    }

    fn assert_close(what: &str, got: &[f64], want: &[f64], scale: &[f64], rel: f64) {
        assert_eq!(got.len(), want.len(), "{what}: length");
        for (k, ((g, w), s)) in got.iter().zip(want).zip(scale).enumerate() {
            let tol = rel * s + 1e-30;
            assert!((g - w).abs() <= tol, "{what}: coefficient {k}: {g} vs {w} (tol {tol})");
        }
    }

    #[test]
    fn reference_matches_analytic_sums() {
        // z_0 = 1, z_1 = (-1)^t: S_d[0][0] = n - m, S_d[0][1] = sum (-1)^(t-d),
        // S_d[1][1] = (-1)^d (n - m).
        let n = 11;
        let data: Vec<f32> = (0..n)
            .flat_map(|t| [1.0, if t % 2 == 0 { 1.0 } else { -1.0 }])
            .collect();
        let seg = [Segment {
            offset: 0,
            len: n,
            start: 3,
            cell: 0,
        }];
        let s = lagged_correlations_ref(&data, 2, &seg, 3, 1).expect("valid");
        for d in 0..=3usize {
            let sign = if d % 2 == 0 { 1.0 } else { -1.0 };
            let alt: f64 = (3..n).map(|t| if (t - d) % 2 == 0 { 1.0 } else { -1.0 }).sum();
            assert_eq!(s[d * 4], 8.0);
            assert_eq!(s[d * 4 + 1], alt);
            assert_eq!(s[d * 4 + 3], sign * 8.0);
        }
    }

    #[test]
    fn twin_matches_reference() {
        let mut rng = Rng::new(11);
        for round in 0..12 {
            let c = 1 + round % 6;
            let lag = (rng.uniform() * 12.0) as usize;
            let case = random_case(&mut rng, c, lag, 300);
            let cfg = GramConfig {
                block_len: 1 + (rng.uniform() * 90.0) as usize,
                tile_len: 1 + (rng.uniform() * 40.0) as usize,
                max_buffer_bytes: None,
            };
            let twin = lagged_correlations_twin(&case.data, c, &case.segments, lag, case.cells, &cfg).expect("valid");
            let reference = lagged_correlations_ref(&case.data, c, &case.segments, lag, case.cells).expect("valid");
            assert_close("twin", &twin, &reference, &abs_sums(&case), 1e-5);
        }
    }

    #[test]
    fn invalid_segments_are_refused() {
        let data = vec![0.0f32; 40];
        let seg = |offset, len, start, cell| Segment {
            offset,
            len,
            start,
            cell,
        };
        for bad in [seg(0, 10, 2, 0), seg(15, 10, 4, 0), seg(0, 10, 4, 2), seg(0, 5, 6, 0)] {
            let r = lagged_correlations_ref(&data, 2, &[bad], 4, 2);
            assert!(matches!(r, Err(GpuError::InvalidInput(_))), "{bad:?}: {r:?}");
        }
        assert!(matches!(
            lagged_correlations_ref(&data, 3, &[], 0, 1),
            Err(GpuError::InvalidInput(_))
        ));
    }

    #[test]
    fn chunk_plan_covers_every_block_within_budget() {
        let mut rng = Rng::new(5);
        let case = random_case(&mut rng, 3, 4, 200);
        let blocks = plan_blocks(&case.segments, 17);
        let per_block = 5 * 9;
        let budget = 4 * 9 * 40;
        let chunks = plan_chunks(&blocks, 3, 4, per_block, budget).expect("fits");
        let mut next = 0;
        for c in &chunks {
            assert_eq!(c.first, next);
            next += c.count;
            assert!(4 * 3 * (c.hi - c.lo) as u64 <= budget);
            assert!(4 * (c.count * per_block) as u64 <= budget);
            for b in &blocks[c.first..c.first + c.count] {
                assert!(b.start - 4 >= c.lo && b.start + b.len <= c.hi);
            }
        }
        assert_eq!(next, blocks.len());
        assert!(matches!(
            plan_chunks(&blocks, 3, 4, per_block, 64),
            Err(GpuError::TooLarge(_))
        ));
    }

    #[test]
    fn gpu_matches_twin_and_reference() {
        let Some(ctx) = test_context() else { return };
        let mut rng = Rng::new(23);
        for round in 0..10 {
            let c = 1 + round % 7;
            let lag = (rng.uniform() * 13.0) as usize;
            let case = random_case(&mut rng, c, lag, 400);
            let block_len = 1 + (rng.uniform() * 100.0) as usize;
            // Buffers for at most two blocks: many chunks, so chunk
            // boundaries fall inside segments.
            let cap = (2 * c * c * (lag + 1)).max(c * (block_len + lag + 1));
            let cfg = GramConfig {
                block_len,
                tile_len: 1 + (rng.uniform() * 50.0) as usize,
                max_buffer_bytes: Some(4 * cap as u64),
            };
            let (gpu, stats) =
                lagged_correlations_with(&ctx, &case.data, c, &case.segments, lag, case.cells, &cfg).expect("gpu run");
            assert!(
                stats.chunks >= stats.blocks.div_ceil(2) && stats.chunks > 1,
                "round {round}: {stats:?}"
            );
            let twin = lagged_correlations_twin(&case.data, c, &case.segments, lag, case.cells, &cfg).expect("valid");
            let reference = lagged_correlations_ref(&case.data, c, &case.segments, lag, case.cells).expect("valid");
            let scale = abs_sums(&case);
            assert_close("gpu vs twin", &gpu, &twin, &scale, 1e-5);
            assert_close("gpu vs reference", &gpu, &reference, &scale, 1e-5);
        }
    }

    #[test]
    fn gpu_many_channels_and_lags_use_several_slot_groups() {
        let Some(ctx) = test_context() else { return };
        let mut rng = Rng::new(3);
        // 16 channels, lag 40: 1536 slots, six workgroups per block.
        let case = random_case(&mut rng, 16, 40, 150);
        let gpu = lagged_correlations(&ctx, &case.data, 16, &case.segments, 40, case.cells).expect("gpu run");
        let reference = lagged_correlations_ref(&case.data, 16, &case.segments, 40, case.cells).expect("valid");
        assert_close("gpu 16x40", &gpu, &reference, &abs_sums(&case), 1e-5);
    }

    #[test]
    fn gpu_streaming_is_bounded_and_agrees_with_one_chunk() {
        let Some(ctx) = test_context() else { return };
        let mut rng = Rng::new(8);
        let case = random_case(&mut rng, 6, 10, 3000);
        let run = |cap| {
            let cfg = GramConfig {
                max_buffer_bytes: cap,
                ..GramConfig::default()
            };
            lagged_correlations_with(&ctx, &case.data, 6, &case.segments, 10, case.cells, &cfg).expect("gpu run")
        };
        let (whole, one) = run(None);
        let cap = 64 * 1024;
        let (streamed, many) = run(Some(cap));
        assert_eq!(one.chunks, 1);
        assert!(many.chunks > 1, "{many:?}");
        // Four buffers of at most `cap` (padded to 16 bytes) and the uniform.
        assert!(many.peak_device_bytes <= 4 * cap + 128, "{many:?}");
        assert!(many.bytes_uploaded >= 4 * case.data.len() as u64 / 2);
        assert_close("streamed", &streamed, &whole, &abs_sums(&case), 1e-6);
        // Empty input: nothing to do, zeros back.
        let (empty, st) = lagged_correlations_with(&ctx, &[], 6, &[], 10, 2, &GramConfig::default()).expect("empty");
        assert_eq!(empty, vec![0.0; 2 * 11 * 36]);
        assert_eq!(st.chunks, 0);
    }

    /// `cargo test --release -- --ignored --nocapture throughput`: samples/s
    /// of this adapter for 6 channels, lag 40 (numbers for reports, no assert
    /// on timing).
    #[test]
    #[ignore]
    fn gram_throughput() {
        let Some(ctx) = test_context() else { return };
        let (c, lag, n) = (6, 40, 1 << 19);
        let mut rng = Rng::new(1);
        let data: Vec<f32> = (0..n * c).map(|_| rng.normal() as f32).collect();
        let segs: Vec<Segment> = (0..8)
            .map(|k| Segment {
                offset: k * n / 8,
                len: n / 8,
                start: lag,
                cell: k % 2,
            })
            .collect();
        let cfg = GramConfig::default();
        lagged_correlations_with(&ctx, &data, c, &segs, lag, 2, &cfg).expect("warm-up");
        let start = std::time::Instant::now();
        let (_, stats) = lagged_correlations_with(&ctx, &data, c, &segs, lag, 2, &cfg).expect("gpu run");
        let secs = start.elapsed().as_secs_f64();
        let cpu = std::time::Instant::now();
        lagged_correlations_twin(&data, c, &segs, lag, 2, &cfg).expect("twin");
        let cpu_secs = cpu.elapsed().as_secs_f64();
        eprintln!(
            "gram on {}: {n} samples x {c} channels, lag {lag}: {:.3} s, {:.3e} samples/s \
             (single-thread twin {:.3e} samples/s); {stats:?}",
            ctx.describe(),
            secs,
            n as f64 / secs,
            n as f64 / cpu_secs
        );
    }
}
