//! Criterion benchmarks of the track module's FFT work: the EN 13848
//! band-pass (the nightly job's D1 filter), the Welch PSD, and the bare
//! transform pair `band_pass` runs (forward real-to-complex and inverse
//! complex-to-real, realfft), at the padded lengths `band_pass` uses for
//! 1e5 and 1e6 samples at 0.25 m (2^17 and 2^20). Also the refit's lagged
//! sums (`LagSums::add_segment`, 6 channels, 240 lags) beside the forward
//! transforms alone that they must do: the floor under the Gram pass.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use fleetgeom::track::{band_pass, welch_psd, Band};
use realfft::RealFftPlanner;

fn noise(n: usize, seed: u64) -> Vec<f64> {
    let mut r = fleetgeom::rng::Rng::new(seed);
    (0..n).map(|_| r.normal()).collect()
}

fn band_pass_d1(c: &mut Criterion) {
    let mut g = c.benchmark_group("band_pass_d1_dx0.25");
    g.sample_size(10);
    let (lo, hi) = Band::D1.wavelengths();
    for n in [100_000usize, 1_000_000] {
        let x = noise(n, 1);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::from_parameter(n), &x, |b, x| {
            b.iter(|| band_pass(x, 0.25, lo, hi))
        });
    }
    g.finish();
}

fn welch(c: &mut Criterion) {
    let mut g = c.benchmark_group("welch_psd_1e6");
    g.sample_size(10);
    let x = noise(1_000_000, 2);
    // A power of two and a length with a large prime factor (1000 = 2^3 5^3
    // is smooth; 4099 is prime).
    for seg in [4096usize, 4099] {
        g.bench_with_input(BenchmarkId::from_parameter(seg), &seg, |b, &seg| {
            b.iter(|| welch_psd(&x, 0.25, seg))
        });
    }
    g.finish();
}

fn transform_pair(c: &mut Criterion) {
    let mut g = c.benchmark_group("real_fft_forward_inverse");
    g.sample_size(10);
    let mut planner = RealFftPlanner::<f64>::new();
    for m in [1usize << 17, 1 << 20] {
        let forward = planner.plan_fft_forward(m);
        let inverse = planner.plan_fft_inverse(m);
        let x = noise(m, 3);
        let mut input = x.clone();
        let mut spectrum = forward.make_output_vec();
        let mut scratch = forward.make_scratch_vec();
        scratch.resize(scratch.len().max(inverse.get_scratch_len()), Default::default());
        g.throughput(Throughput::Elements(m as u64));
        g.bench_function(BenchmarkId::from_parameter(m), |b| {
            b.iter(|| {
                input.copy_from_slice(&x);
                forward
                    .process_with_scratch(&mut input, &mut spectrum, &mut scratch)
                    .expect("lengths from the plan");
                inverse
                    .process_with_scratch(&mut spectrum, &mut input, &mut scratch)
                    .expect("lengths from the plan");
            })
        });
    }
    g.finish();
}

/// One cell's lagged sums over a 25 km run on the demo bank's grid (6
/// channels, 50,040 samples, 240 lags), and the transforms inside them on
/// their own: at 240 lags `LagSums` transforms 2048 points (8 x 241 rounded
/// up to a power of two), scores 2048 - 240 = 1808 samples a block, and
/// does two forward transforms per channel and block.
fn lagged_sums(c: &mut Criterion) {
    use fleetgeom::kernel::gram::LagSums;
    const N: usize = 50_040;
    const LAGS: usize = 240;
    const CHANNELS: usize = 6;
    const N_FFT: usize = 2048;
    let mut g = c.benchmark_group("lagged_sums_6ch_240lags");
    g.sample_size(20);
    g.throughput(Throughput::Elements(N as u64));
    let z: Vec<Vec<f64>> = (0..CHANNELS).map(|k| noise(N, 10 + k as u64)).collect();
    let zr: Vec<&[f64]> = z.iter().map(Vec::as_slice).collect();
    g.bench_function("add_segment", |b| {
        b.iter(|| {
            let mut s = LagSums::new(CHANNELS, LAGS);
            s.add_segment(&zr);
            s
        })
    });
    let blocks = (N - LAGS).div_ceil(N_FFT - LAGS);
    let forward = RealFftPlanner::<f64>::new().plan_fft_forward(N_FFT);
    let mut input = vec![0.0; N_FFT];
    let mut spectrum = forward.make_output_vec();
    let mut scratch = forward.make_scratch_vec();
    g.bench_function("its_transforms_alone", |b| {
        b.iter(|| {
            for k in 0..blocks * 2 * CHANNELS {
                let ch = &z[k % CHANNELS];
                let t0 = (k / (2 * CHANNELS)) * (N_FFT - LAGS);
                let take = N_FFT.min(N - t0);
                input[..take].copy_from_slice(&ch[t0..t0 + take]);
                input[take..].fill(0.0);
                forward
                    .process_with_scratch(&mut input, &mut spectrum, &mut scratch)
                    .expect("lengths from the plan");
            }
        })
    });
    g.finish();
}

criterion_group!(benches, band_pass_d1, welch, transform_pair, lagged_sums);
criterion_main!(benches);
