//! The GPU backend against the CPU backend at the level users see: per-cell
//! Gram matrices, whole fits (coefficients to 1e-4 relative, estimates to
//! 1e-3 of the signal RMS) and filter banks. Runs on any adapter, the
//! software one included; skips with a notice when there is none, and fails
//! instead when FLEETGEOM_REQUIRE_GPU=1.

use fleetgeom::bench::arx_data;
use fleetgeom::compute::{open, Backend, BankModel, CellSegment, CpuBackend, DeviceRequest};
use fleetgeom::ident::fit::fit_segments_with;
use fleetgeom::ident::{Poly, Segment, Structure};
use fleetgeom::rng::Rng;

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
fn filter_banks_agree() {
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
        BankModel {
            poly: fit.poly.clone(),
            reverse: false,
        },
        BankModel {
            poly: fit.poly,
            reverse: true,
        },
        BankModel {
            poly: fir.poly,
            reverse: false,
        },
    ];
    let runs: Vec<Vec<Vec<f64>>> = vec![seg.u.clone(), seg.u.iter().map(|c| c[..17].to_vec()).collect()];
    let cpu = CpuBackend.filter_bank(&models, &runs).unwrap();
    let gpu = g.filter_bank(&models, &runs).unwrap();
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
    use fleetgeom::ident::{fit, thesis_inputs, thesis_outputs, FitConfig, TargetBand};
    use fleetgeom::sim::scenario::{simulate_runs, Scenario};
    let Some(g) = gpu() else { return };
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenarios/thesis.toml");
    let scenario = Scenario::load(&path).unwrap();
    let recs = simulate_runs(&scenario, &|_| true, &|| {}).unwrap();
    let cfg = FitConfig {
        structure: Structure::arx_scalar(3, 3, 10, 10, 1),
        inputs: thesis_inputs(),
        outputs: thesis_outputs(),
        reverse: true,
        from_m: Some(300.0),
        to_m: Some(8300.0),
        rate_hz: Some(20.0),
        step_m: None,
        target_band: TargetBand::Raw,
        ridge: 0.0,
        detrend: false,
        stabilise: false,
        lpv_orders: None,
    };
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
