//! Tests of the Gram sums: the reference against analytic sums, the twin
//! against the reference (one chunk and many), the chunk plan against its
//! budget, and the GPU against both.

use super::plan::{plan_blocks, plan_chunks, GramPlan};
use super::*;
use crate::gpu::context::{test_context, twin_buffer_budget};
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

/// Random blocks and tiles of up to `max_block` and `max_tile` samples, in
/// buffers for at most two blocks: many chunks, so that chunk boundaries
/// fall inside segments.
fn two_block_buffers(rng: &mut Rng, c: usize, lag: usize, max_block: f64, max_tile: f64) -> GramConfig {
    let block_len = 1 + (rng.uniform() * max_block) as usize;
    let cap = (2 * c * c * (lag + 1)).max(c * (block_len + lag + 1));
    GramConfig {
        block_len,
        tile_len: 1 + (rng.uniform() * max_tile) as usize,
        max_buffer_bytes: Some(4 * cap as u64),
    }
}

/// The twin streams through many chunks, as the GPU does.
#[test]
fn twin_streams_through_tiny_buffers() {
    let mut rng = Rng::new(29);
    for round in 0..8 {
        let c = 1 + round % 5;
        let lag = (rng.uniform() * 10.0) as usize;
        let case = random_case(&mut rng, c, lag, 300);
        let cfg = two_block_buffers(&mut rng, c, lag, 60.0, 30.0);
        // The plan the twin runs, made with the twin's budget.
        let budget = twin_buffer_budget(cfg.max_buffer_bytes);
        let plan = GramPlan::new(&case.data, c, &case.segments, lag, case.cells, &cfg, budget).expect("fits");
        let stats = plan.stats();
        assert!(
            stats.chunks >= stats.blocks.div_ceil(2) && stats.chunks > 1,
            "round {round}: {stats:?}"
        );
        let twin = lagged_correlations_twin(&case.data, c, &case.segments, lag, case.cells, &cfg).expect("valid");
        let reference = lagged_correlations_ref(&case.data, c, &case.segments, lag, case.cells).expect("valid");
        assert_close("streamed twin", &twin, &reference, &abs_sums(&case), 1e-5);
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
        let cfg = two_block_buffers(&mut rng, c, lag, 100.0, 50.0);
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
