//! The GPU backend against the CPU backend at the level users see: per-cell
//! Gram matrices, whole fits (coefficients to 1e-4 relative, estimates to
//! 1e-3 of the signal RMS) and model filters, the latter asserting that the
//! GPU filter ran (not the CPU fallback for models it does not admit). Runs
//! on any adapter, the software one included; skips with a notice when there
//! is none, and fails instead when FLEETGEOM_REQUIRE_GPU=1.
#![cfg(feature = "gpu")]

use fleetgeom::compute::{open, Backend, CellSegment, CpuBackend, DeviceRequest, Filter, FilterUse};
use fleetgeom::ident::fit::{fit_segments, fit_segments_with};
use fleetgeom::ident::{Poly, Segment, Structure};
use fleetgeom::kernel::Signals;
use fleetgeom::rng::Rng;
use fleetgeom::synthetic::arx_data;

/// Channels as a signal matrix, the form the backends run over.
fn signals(channels: &[Vec<f64>]) -> Signals {
    Signals::from_channels(channels.to_vec()).expect("equal lengths")
}

fn gpu() -> Option<Box<dyn Backend>> {
    let required = std::env::var("FLEETGEOM_REQUIRE_GPU").is_ok_and(|v| v == "1");
    match open(DeviceRequest::Gpu) {
        Ok(b) => {
            eprintln!("GPU backend: {}", b.describe());
            Some(b)
        }
        Err(e) if required => panic!("FLEETGEOM_REQUIRE_GPU=1 but no GPU backend: {e}"),
        Err(e) => {
            eprintln!("skipping: no GPU adapter ({e})");
            None
        }
    }
}

#[test]
fn gram_cells_agree() {
    let Some(g) = gpu() else { return };
    let mut r = Rng::new(3);
    let data: Vec<Vec<Vec<f64>>> = [1, 7, 300, 2500, 999]
        .iter()
        .map(|&n| (0..4).map(|_| (0..n).map(|_| r.normal() + 0.5).collect()).collect())
        .collect();
    let segs: Vec<CellSegment> = data
        .iter()
        .enumerate()
        .map(|(k, z)| CellSegment {
            cell: k % 3,
            z: z.iter().map(|c| c.as_slice()).collect(),
        })
        .collect();
    let cpu = CpuBackend.gram_cells(&segs, 4, 6, 3).unwrap();
    let gpu = g.gram_cells(&segs, 4, 6, 3).unwrap();
    for (a, b) in cpu.iter().zip(&gpu) {
        assert_eq!((a.rows, a.segments), (b.rows, b.segments));
        let scale = a.g.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        for (x, y) in a.g.iter().zip(&b.g) {
            assert!((x - y).abs() <= 2e-6 * scale, "{x} vs {y} (scale {scale})");
        }
    }
}

#[test]
fn fit_and_estimate_agree_on_thesis_sized_problem() {
    let Some(g) = gpu() else { return };
    // 3 x 3 ARX(10, 10, 1), as the thesis model; 20,000 samples.
    let seg = arx_data(20_000, 7);
    let s = Structure::arx_scalar(3, 3, 10, 10, 1);
    let cpu = fit_segments_with(&CpuBackend, std::slice::from_ref(&seg), &s, 0.0).unwrap();
    let gpu = fit_segments_with(g.as_ref(), std::slice::from_ref(&seg), &s, 0.0).unwrap();
    let flat = |p: &Poly| p.a.iter().chain(&p.b).flatten().copied().collect::<Vec<f64>>();
    let (fc, fg) = (flat(&cpu.poly), flat(&gpu.poly));
    let scale = fc.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let worst = fc
        .iter()
        .zip(&fg)
        .map(|(a, b)| (a - b).abs() / scale)
        .fold(0.0, f64::max);
    // An f32 Gram perturbs the normal matrix by about 1e-9 relative after
    // hierarchical summation; the solve amplifies that by the condition
    // number (6e4 here), so the coefficient bound is 1e-4 or 2e-9 x cond.
    let cond = cpu.condition.iter().fold(0.0f64, |m, c| m.max(*c));
    let bound = 1e-4f64.max(2e-9 * cond);
    assert!(
        worst <= bound,
        "coefficient relative error {worst:e} (bound {bound:e}, condition {cond:e})"
    );
    let u: Vec<&[f64]> = seg.u.iter().map(|c| c.as_slice()).collect();
    let (yc, yg) = (cpu.poly.simulate(&u), gpu.poly.simulate(&u));
    for (c, gg) in yc.iter().zip(&yg) {
        let rms = (c.iter().map(|v| v * v).sum::<f64>() / c.len() as f64).sqrt();
        let diff = (c.iter().zip(gg).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / c.len() as f64).sqrt();
        assert!(diff <= 1e-3 * rms, "estimate RMS difference {diff} vs signal RMS {rms}");
    }
}

#[test]
fn model_filters_agree() {
    let Some(g) = gpu() else { return };
    let seg: Segment = arx_data(3_001, 9);
    let fit = fit_segments_with(
        &CpuBackend,
        std::slice::from_ref(&seg),
        &Structure::arx_scalar(3, 3, 4, 4, 1),
        0.0,
    )
    .unwrap();
    let fir = fit_segments_with(
        &CpuBackend,
        std::slice::from_ref(&seg),
        &Structure::Fir { lead: 3, lag: 5 },
        0.0,
    )
    .unwrap();
    let models = vec![
        Filter {
            poly: fit.poly.clone(),
            reverse: false,
        },
        Filter {
            poly: fit.poly,
            reverse: true,
        },
        Filter {
            poly: fir.poly,
            reverse: false,
        },
    ];
    let short: Vec<Vec<f64>> = seg.u.iter().map(|c| c[..17].to_vec()).collect();
    let (long, short) = (signals(&seg.u), signals(&short));
    let runs = [&long, &short];
    let cpu = CpuBackend.run_filters(&models, &runs).unwrap();
    let before = usage(g.as_ref());
    let gpu = g.run_filters(&models, &runs).unwrap();
    assert_gpu_ran(g.as_ref(), before, 6);
    assert_eq!(cpu.len(), 6);
    for (c, gg) in cpu.iter().zip(&gpu) {
        for (a, b) in c.iter().zip(gg) {
            assert_eq!(a.len(), b.len());
            let peak = a.iter().fold(1e-12f64, |m, v| m.max(v.abs()));
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-4 * peak, "{x} vs {y}");
            }
        }
    }
}

/// The check on the thesis scenario itself: ARX(10,10,1) reversed
/// fitted on 8,000 m with the GPU Gram and with the CPU Gram; coefficients to
/// 1e-4 relative and the validation estimates to 1e-3 of their RMS.
#[test]
fn thesis_scenario_fit_agrees() {
    use fleetgeom::ident::{fit, FitConfig};
    use fleetgeom::sim::scenario::{simulate_runs, Scenario};
    let Some(g) = gpu() else { return };
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenarios/thesis.toml");
    let scenario = Scenario::load(&path).unwrap();
    let recs = simulate_runs(&scenario, &|_| true, &fleetgeom::batch::NoProgress).unwrap();
    // The thesis's ARX(10, 10, 1) on its inputs and outputs (the defaults),
    // reversed, on the scenario's training window at 20 Hz.
    let cfg = FitConfig {
        reverse: true,
        from_m: Some(300.0),
        to_m: Some(8300.0),
        rate_hz: Some(20.0),
        ..FitConfig::default()
    };
    assert_eq!(cfg.structure, Structure::arx_scalar(3, 3, 10, 10, 1));
    let cpu = fit(&recs, &cfg, &CpuBackend).unwrap();
    let gpu = fit(&recs, &cfg, g.as_ref()).unwrap();
    let (fc, fg) = (cpu.poly(), gpu.poly());
    let flat = |p: &Poly| p.a.iter().chain(&p.b).flatten().copied().collect::<Vec<f64>>();
    let (fc, fg) = (flat(&fc), flat(&fg));
    let scale = fc.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let worst = fc
        .iter()
        .zip(&fg)
        .map(|(a, b)| (a - b).abs() / scale)
        .fold(0.0, f64::max);
    eprintln!("thesis ARX(10,10,1) reversed: GPU-CPU coefficient relative error {worst:e}");
    assert!(worst <= 1e-4, "coefficient relative error {worst:e}");
    let items: Vec<(&str, &fleetgeom::data::Recording)> = recs.iter().map(|(n, r)| (n.as_str(), r)).collect();
    let ec = cpu.estimate_batch(&items, &CpuBackend).pop().unwrap().unwrap();
    let eg = gpu.estimate_batch(&items, &CpuBackend).pop().unwrap().unwrap();
    for (c, gg) in ec.values.iter().zip(&eg.values) {
        let pairs: Vec<(f64, f64)> = c
            .iter()
            .zip(gg)
            .zip(&ec.x)
            .filter(|((a, b), x)| a.is_finite() && b.is_finite() && (8300.0..10300.0).contains(*x))
            .map(|((a, b), _)| (*a, *b))
            .collect();
        assert!(pairs.len() > 1000);
        let rms = (pairs.iter().map(|(a, _)| a * a).sum::<f64>() / pairs.len() as f64).sqrt();
        let diff = (pairs.iter().map(|(a, b)| (a - b).powi(2)).sum::<f64>() / pairs.len() as f64).sqrt();
        eprintln!("validation estimate RMS difference {:e} of the signal RMS", diff / rms);
        assert!(diff <= 1e-3 * rms, "estimate RMS difference {diff} vs signal RMS {rms}");
    }
}

fn usage(g: &dyn Backend) -> FilterUse {
    g.filter_use().expect("the GPU backend counts its filter work")
}

/// The GPU filter ran `pairs` (model, run) pairs since `before`, in at
/// least one dispatch, and none went to the CPU fallback.
fn assert_gpu_ran(g: &dyn Backend, before: FilterUse, pairs: usize) {
    let now = usage(g);
    assert!(
        now.gpu_batches > before.gpu_batches,
        "no GPU dispatch: {before:?} -> {now:?}"
    );
    assert_eq!(now.gpu_pairs - before.gpu_pairs, pairs, "{before:?} -> {now:?}");
    assert_eq!(
        now.cpu_pairs, before.cpu_pairs,
        "CPU fallback used: {before:?} -> {now:?}"
    );
}

/// Issue 16's recordings: 3 inputs of AR(1)-coloured noise (pole 0.8), 3
/// outputs the inputs through random 31-tap filters, plus noise.
fn coloured_records(seed: u64, lens: &[usize]) -> Vec<Segment> {
    let mut r = Rng::new(seed);
    let taps: Vec<Vec<f64>> = (0..9).map(|_| (0..31).map(|_| 0.3 * r.normal()).collect()).collect();
    lens.iter()
        .map(|&n| {
            let u: Vec<Vec<f64>> = (0..3)
                .map(|_| {
                    let mut x = 0.0;
                    (0..n)
                        .map(|_| {
                            x = 0.8 * x + r.normal();
                            x
                        })
                        .collect()
                })
                .collect();
            let y = (0..3)
                .map(|o| {
                    (0..n)
                        .map(|t| {
                            let mut acc = 0.1 * r.normal();
                            for (i, ui) in u.iter().enumerate() {
                                for (j, h) in taps[o * 3 + i].iter().enumerate().take(t + 1) {
                                    acc += h * ui[t - j];
                                }
                            }
                            acc
                        })
                        .collect()
                })
                .collect();
            Segment { y, u }
        })
        .collect()
}

/// `fit --structure arx --na NA --nb NB --nk 1 --reverse` on the training
/// recordings, with the poles then scaled to spectral radius `rho`.
fn reversed_fit(train: &[Segment], na: usize, nb: usize, rho: f64) -> Filter {
    let rev: Vec<Segment> = train.iter().cloned().map(Segment::reversed).collect();
    let mut poly = fit_segments(&rev, &Structure::arx_scalar(3, 3, na, nb, 1), 0.0)
        .unwrap()
        .poly;
    let fitted = poly.spectral_radius();
    poly.contract_poles(rho / fitted);
    assert!((poly.spectral_radius() - rho).abs() < 1e-9);
    Filter { poly, reverse: true }
}

/// GPU against CPU for every (model, run): RMS difference at most `rms_tol`
/// of the CPU output's RMS, largest difference at most `peak_tol` of its
/// peak; the GPU filter must have run every pair.
fn assert_filters_agree(g: &dyn Backend, models: &[Filter], runs: &[&Signals], rms_tol: f64, peak_tol: f64) {
    let cpu = CpuBackend.run_filters(models, runs).unwrap();
    let before = usage(g);
    let gpu = g.run_filters(models, runs).unwrap();
    assert_gpu_ran(g, before, models.len() * runs.len());
    for (i, (c, gg)) in cpu.iter().zip(&gpu).enumerate() {
        let (mut sq, mut dsq, mut peak, mut worst, mut n) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0usize);
        for (a, b) in c.iter().zip(gg) {
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(b) {
                sq += x * x;
                dsq += (x - y).powi(2);
                peak = peak.max(x.abs());
                worst = worst.max((x - y).abs());
                n += 1;
            }
        }
        let (rms, drms) = ((sq / n as f64).sqrt(), (dsq / n as f64).sqrt());
        let m = &models[i / runs.len()];
        eprintln!(
            "ARX({}, {}) rho {:.4}, run {}: RMS difference {:.2e} of the RMS, largest {:.2e} of the peak",
            m.poly.a.len(),
            m.poly.b.len(),
            m.poly.spectral_radius(),
            i % runs.len(),
            drms / rms,
            worst / peak
        );
        assert!(
            drms <= rms_tol * rms,
            "pair {i}: RMS difference {drms} vs signal RMS {rms}"
        );
        assert!(
            worst <= peak_tol * peak,
            "pair {i}: largest difference {worst} vs peak {peak}"
        );
    }
}

/// Issue 16: the thesis structure, 3 x 3 ARX(10, 10, 1) reversed, fitted on
/// two recordings and run over a third and over a record of 250,000
/// samples (over a thousand chunks, two windows), with the spectral
/// radius and one close to 1. Before the fix the GPU was off by 0.51 of the
/// signal RMS here; now by about 3e-7.
#[test]
fn thesis_structure_agrees_over_long_records() {
    let Some(g) = gpu() else { return };
    let recs = coloured_records(16, &[30_011, 31_965, 30_500, 250_000]);
    let models = vec![
        reversed_fit(&recs[..2], 10, 10, 0.977),
        reversed_fit(&recs[..2], 10, 10, 0.9999),
    ];
    let (a, b) = (signals(&recs[2].u), signals(&recs[3].u));
    assert_filters_agree(g.as_ref(), &models, &[&a, &b], 1e-4, 1e-3);
}

/// Higher orders, up to 20, with spectral radius 0.999, in both directions.
#[test]
fn higher_orders_agree() {
    let Some(g) = gpu() else { return };
    let recs = coloured_records(20, &[30_011, 31_965, 30_500]);
    let mut models: Vec<Filter> = [(8, 8), (15, 15), (20, 20), (20, 4), (4, 20)]
        .iter()
        .map(|&(na, nb)| reversed_fit(&recs[..2], na, nb, 0.999))
        .collect();
    let mut forward = reversed_fit(&recs[..2], 20, 20, 0.999);
    forward.reverse = false;
    models.push(forward);
    assert_filters_agree(g.as_ref(), &models, &[&signals(&recs[2].u)], 1e-4, 1e-3);
}

/// A model the GPU filter does not admit (spectral radius too close to 1)
/// runs on the CPU, bit for bit as the CPU backend, beside an admitted one
/// on the GPU.
#[test]
fn refused_models_run_on_the_cpu() {
    let Some(g) = gpu() else { return };
    let recs = coloured_records(3, &[20_000, 20_000, 8_000]);
    let admitted = reversed_fit(&recs[..2], 10, 10, 0.977);
    let refused = reversed_fit(&recs[..2], 10, 10, 0.999999);
    assert!(fleetgeom::compute::gpu_filter_admits(&admitted.poly).is_ok());
    let why = fleetgeom::compute::gpu_filter_admits(&refused.poly)
        .unwrap_err()
        .to_string();
    assert!(why.contains("spectral radius"), "{why}");
    let run = signals(&recs[2].u);
    let runs = [&run];
    let models = vec![admitted, refused];
    let cpu = CpuBackend.run_filters(&models, &runs).unwrap();
    let before = usage(g.as_ref());
    let gpu = g.run_filters(&models, &runs).unwrap();
    let now = usage(g.as_ref());
    assert_eq!(now.gpu_pairs - before.gpu_pairs, 1, "{now:?}");
    assert_eq!(now.cpu_pairs - before.cpu_pairs, 1, "{now:?}");
    assert_eq!(gpu[1], cpu[1]);
    let peak = cpu[0].iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    for (a, b) in cpu[0].iter().flatten().zip(gpu[0].iter().flatten()) {
        assert!((a - b).abs() <= 1e-3 * peak, "{a} vs {b}");
    }
}
