//! Criterion benchmarks of the compute backends side by side: the lagged Gram
//! (`gram_cells`) and the filter bank (`run_filters`) on the CPU (rayon) and
//! on the GPU backend, same data in the same run, per size. Sizes go up by
//! 10x from 1e5 samples to FLEETGEOM_BENCH_MAX_SAMPLES (default 1e5, so that
//! a software adapter finishes in minutes; 1e8 on a big machine); banks of 1,
//! 7 and 21 models. The GPU half is skipped with
//! a notice when there is no adapter, and a software adapter (llvmpipe,
//! lavapipe) is labelled as running on the CPU.
//!
//! `fir_direct_vs_fft` runs a pure two-sided FIR (3 outputs x 6 inputs, the
//! nightly job's shape) in the direct form and by overlap-save FFT over a
//! range of tap counts, the measurement behind the CPU backend's choice
//! between them (`kernel::fft_fir`).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use fleetgeom::compute::{Backend, CellSegment, CpuBackend, Filter};
use fleetgeom::ident::{fit_segments, Structure};
use fleetgeom::kernel::fft_fir::{fft_pays, FftFir};
use fleetgeom::kernel::{Poly, Signals};
use fleetgeom::rng::Rng;
use fleetgeom::synthetic::arx_data;
use std::time::Duration;

const MODELS: [usize; 3] = [1, 7, 21];

/// Bank runs whose outputs (3 channels of f64 per model-sample) would pass
/// about 10 GB are skipped with a notice.
const MAX_MODEL_SAMPLES: usize = 400_000_000;

fn sizes() -> Vec<usize> {
    let max = std::env::var("FLEETGEOM_BENCH_MAX_SAMPLES")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(100_000, |v| v as usize);
    std::iter::successors(Some(100_000usize), |n| Some(n * 10))
        .take_while(|&n| n <= max)
        .collect()
}

/// The GPU backend and its label, or `None` (after a notice) without one.
#[cfg(feature = "gpu")]
fn gpu() -> Option<(String, Box<dyn Backend>)> {
    use fleetgeom::gpu::{DeviceChoice, GpuContext};
    match GpuContext::new(DeviceChoice::Gpu) {
        Ok(Some(ctx)) => {
            let a = ctx.adapter();
            let kind = if a.is_software() {
                "cpu adapter".to_string()
            } else {
                format!("{:?}", a.device_type)
            };
            let label = format!("gpu-backend ({}, {kind})", a.name);
            eprintln!("GPU backend: {}", a.describe());
            Some((label, Box::new(fleetgeom::compute::GpuBackend::new(ctx))))
        }
        Ok(None) => {
            eprintln!("no GPU adapter: benchmarking the CPU backend only");
            None
        }
        Err(e) => {
            eprintln!("no GPU backend ({e}): benchmarking the CPU backend only");
            None
        }
    }
}

#[cfg(not(feature = "gpu"))]
fn gpu() -> Option<(String, Box<dyn Backend>)> {
    eprintln!("built without the `gpu` feature: benchmarking the CPU backend only");
    None
}

fn backends(c: &mut Criterion) {
    let gpu = gpu();
    let mut all: Vec<(String, &dyn Backend)> = vec![(
        format!("cpu (rayon, {} threads)", rayon::current_num_threads()),
        &CpuBackend,
    )];
    if let Some((label, b)) = &gpu {
        all.push((label.clone(), b.as_ref()));
    }
    for n in sizes() {
        let seg = arx_data(n, 2);
        let z: Vec<&[f64]> = seg.y.iter().chain(&seg.u).map(|c| c.as_slice()).collect();
        let segs = [CellSegment { cell: 0, z }];
        let mut g = c.benchmark_group("gram_cells_6ch_lag10");
        g.sample_size(10).warm_up_time(Duration::from_secs(1));
        g.measurement_time(Duration::from_secs(3));
        g.throughput(Throughput::Elements(n as u64));
        for (label, b) in &all {
            g.bench_with_input(BenchmarkId::new(label.as_str(), n), &segs, |bench, segs| {
                bench.iter(|| b.gram_cells(segs, 6, 10, 1).expect("gram"))
            });
        }
        g.finish();

        let fit = fit_segments(std::slice::from_ref(&seg), &Structure::arx_scalar(3, 3, 10, 10, 1), 0.0).expect("fit");
        let u = Signals::from_channels(seg.u.clone()).expect("equal lengths");
        let mut g = c.benchmark_group("filter_bank_3x3_arx10");
        g.sample_size(10).warm_up_time(Duration::from_secs(1));
        g.measurement_time(Duration::from_secs(3));
        for k in MODELS {
            if k * n > MAX_MODEL_SAMPLES {
                eprintln!("skipping run_filters {k} models x {n} samples: outputs would pass 10 GB");
                continue;
            }
            let models: Vec<Filter> = (0..k)
                .map(|i| Filter {
                    poly: fit.poly.clone(),
                    reverse: i % 2 == 1,
                })
                .collect();
            g.throughput(Throughput::Elements((k * n) as u64));
            for (label, b) in &all {
                let id = BenchmarkId::new(label.as_str(), format!("{k}x{n}"));
                g.bench_with_input(id, &models, |bench, models| {
                    bench.iter(|| b.run_filters(models, &[&u]).expect("filter batch"))
                });
            }
        }
        g.finish();
    }
}

/// Tap counts of `fir_direct_vs_fft`, around the crossover and up to the
/// nightly job's 241 and beyond.
const FIR_TAPS: [usize; 7] = [8, 16, 24, 32, 64, 241, 1001];

fn fir_direct_vs_fft(c: &mut Criterion) {
    let (ny, nu, n) = (3usize, 6usize, 200_000usize);
    let mut r = Rng::new(4);
    let u: Vec<Vec<f64>> = (0..nu).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
    let u: Vec<&[f64]> = u.iter().map(|c| c.as_slice()).collect();
    let mut g = c.benchmark_group("fir_direct_vs_fft_3x6");
    g.sample_size(10).warm_up_time(Duration::from_millis(500));
    g.measurement_time(Duration::from_secs(2));
    g.throughput(Throughput::Elements(n as u64));
    for nb in FIR_TAPS {
        let poly = Poly {
            ny,
            nu,
            a: vec![],
            b: (0..nb).map(|_| (0..ny * nu).map(|_| r.normal()).collect()).collect(),
            b_first_lag: -(nb as i64) / 2,
        };
        let plan = FftFir::new(&poly).expect("a pure FIR");
        eprintln!(
            "{nb} taps: the CPU backend picks {}",
            if fft_pays(&poly, n) { "fft" } else { "direct" }
        );
        g.bench_with_input(BenchmarkId::new("direct", nb), &u, |bench, u| {
            bench.iter(|| poly.simulate(u))
        });
        g.bench_with_input(BenchmarkId::new("fft", nb), &u, |bench, u| bench.iter(|| plan.run(u)));
    }
    g.finish();
}

criterion_group!(benches, backends, fir_direct_vs_fft);
criterion_main!(benches);
