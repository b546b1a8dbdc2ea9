//! Criterion benchmarks of the track module's FFT work: the EN 13848
//! band-pass (the nightly job's D1 filter), the Welch PSD, and the bare
//! transform pair `band_pass` runs (forward real-to-complex and inverse
//! complex-to-real, realfft), at the padded lengths `band_pass` uses for
//! 1e5 and 1e6 samples at 0.25 m (2^17 and 2^20).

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

criterion_group!(benches, band_pass_d1, welch, transform_pair);
criterion_main!(benches);
