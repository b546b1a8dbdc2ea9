//! Criterion benchmarks of the identification kernels. The peer comparison
//! (numpy, scipy, side by side in one run) is `fleetgeom bench`; these track
//! our own speed over sizes.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use fleetgeom::ident::gram::LagGram;
use fleetgeom::ident::{fit_segments, Structure};
use fleetgeom::kernel::siso_filters::filter_pairs;
use fleetgeom::synthetic::{arx_data, stable_siso};

fn gram_and_fit(c: &mut Criterion) {
    let mut g = c.benchmark_group("arx_3x3_order10");
    g.sample_size(10);
    for n in [100_000usize, 1_000_000] {
        let seg = arx_data(n, 1);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::new("fit", n), &seg, |b, seg| {
            let s = Structure::arx_scalar(3, 3, 10, 10, 1);
            b.iter(|| fit_segments(std::slice::from_ref(seg), &s, 0.0).expect("fit"))
        });
        g.bench_with_input(BenchmarkId::new("gram", n), &seg, |b, seg| {
            let z: Vec<&[f64]> = seg.y.iter().chain(&seg.u).map(|c| c.as_slice()).collect();
            b.iter(|| {
                let mut gr = LagGram::new(6, 10);
                gr.add_segment(&z);
                gr
            })
        });
    }
    g.finish();
}

/// The CPU filter bank (the scipy `lfilter` workload) at small sizes: 16
/// order-10 filters (two full lane groups) over each input length.
fn run_filters(c: &mut Criterion) {
    let mut g = c.benchmark_group("siso_bank_16x_order10");
    g.sample_size(20);
    let mut r = fleetgeom::rng::Rng::new(5);
    let filters: Vec<_> = (0..16).map(|_| stable_siso(10, &mut r)).collect();
    for n in [10_000usize, 100_000] {
        let data: Vec<Vec<f64>> = (0..16).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
        let inputs: Vec<&[f64]> = data.iter().map(|d| d.as_slice()).collect();
        let pairs: Vec<(usize, usize)> = (0..16).map(|k| (k, k)).collect();
        g.throughput(Throughput::Elements((16 * n) as u64));
        g.bench_with_input(BenchmarkId::new("lanes", n), &inputs, |b, inputs| {
            b.iter(|| filter_pairs(&filters, inputs, &pairs))
        });
    }
    g.finish();
}

criterion_group!(benches, gram_and_fit, run_filters);
criterion_main!(benches);
