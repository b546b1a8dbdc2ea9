//! The fit and the grids it prepares, on synthetic data with a known answer.

use super::*;
use crate::data::{RecordingMeta, Truth};
use crate::ident::channels::{InputExpr, Output};
use crate::ident::model::TargetBand;
use std::collections::BTreeMap;

/// Wavelengths, m, and phases of a smooth "track" u(x): more waves than
/// half the FIR's taps, so that its lags are not collinear.
const WAVES: [(f64, f64); 8] = [
    (9.0, 0.3),
    (13.0, 2.5),
    (17.0, 1.7),
    (29.0, 1.1),
    (43.0, 2.0),
    (57.0, 0.4),
    (73.0, 2.9),
    (97.0, 0.7),
];
/// A FIR in distance: weights at shifts k x STEP, k = -2..=2.
const STEP: f64 = 3.0;
const H: [f64; 5] = [0.2, -0.5, 1.0, 0.7, -0.3];

fn u_at(x: f64) -> f64 {
    WAVES
        .iter()
        .map(|(l, p)| (std::f64::consts::TAU * x / l + p).sin())
        .sum()
}

/// y(x) = sum_k H[k] u(x - (k - 2) STEP): a relation fixed in distance.
fn y_at(x: f64) -> f64 {
    H.iter()
        .enumerate()
        .map(|(k, h)| h * u_at(x - (k as f64 - 2.0) * STEP))
        .sum()
}

/// A 50 Hz recording whose speed ramps from `v0` to `v1` m/s.
fn recording(v0: f64, v1: f64, seconds: f64) -> Recording {
    let fs = 50.0;
    let n = (seconds * fs) as usize;
    let t: Vec<f64> = (0..n).map(|k| k as f64 / fs).collect();
    let speed: Vec<f64> = t.iter().map(|t| v0 + (v1 - v0) * t / seconds).collect();
    let x: Vec<f64> = t
        .iter()
        .map(|t| 100.0 + v0 * t + 0.5 * (v1 - v0) * t * t / seconds)
        .collect();
    let zero = vec![0.0; n];
    Recording {
        meta: RecordingMeta {
            sample_rate_hz: fs,
            mass_kg: 50_000.0,
            ..RecordingMeta::default()
        },
        acc: BTreeMap::from([("acc_vert_left".to_string(), x.iter().map(|x| u_at(*x)).collect())]),
        truth: Some(Truth {
            lat_left: zero.clone(),
            lat_right: zero.clone(),
            vert_left: x.iter().map(|x| y_at(*x)).collect(),
            vert_right: zero,
        }),
        t,
        x,
        x_reported: None,
        speed,
    }
}

fn config(step_m: Option<f64>) -> FitConfig {
    FitConfig {
        structure: Structure::Fir { lead: 4, lag: 4 },
        inputs: vec![InputExpr::parse("acc_vert_left").expect("expr")],
        outputs: vec![Output::VertLeft],
        rate_hz: Some(20.0),
        step_m,
        ..FitConfig::default()
    }
}

#[test]
fn distance_grid_at_constant_speed_equals_time_grid() {
    // 10 m/s at 50 Hz: samples every 0.2 m, so a 0.2 m grid hits them.
    let rec = recording(10.0, 10.0, 30.0);
    let inputs = config(None).inputs;
    let time = prepare(
        &rec,
        &inputs,
        &[Output::VertLeft],
        Grid::Time(50.0),
        TargetBand::Raw,
        true,
        "r",
    )
    .expect("time");
    let dist = prepare(
        &rec,
        &inputs,
        &[Output::VertLeft],
        Grid::Distance(0.2),
        TargetBand::Raw,
        true,
        "r",
    )
    .expect("distance");
    assert_eq!(time.u[0].len(), dist.u[0].len());
    for (a, b) in time.u[0].iter().zip(&dist.u[0]).chain(time.x.iter().zip(&dist.x)) {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    }
}

#[test]
fn distance_fir_is_recovered_when_speed_varies_and_a_time_fir_is_not() {
    let train = [("a".to_string(), recording(8.0, 20.0, 200.0))];
    let test = recording(18.0, 9.0, 200.0);
    let rms_error = |m: &Model| {
        let e = m.estimate(&test, "t").expect("estimate");
        let (mut se, mut ss, mut n) = (0.0, 0.0, 0);
        for (x, v) in e.x.iter().zip(&e.values[0]).filter(|(_, v)| v.is_finite()) {
            se += (v - y_at(*x)).powi(2);
            ss += y_at(*x).powi(2);
            n += 1;
        }
        assert!(n > 500, "{n} estimated samples");
        (se / ss).sqrt()
    };
    let dist = fit(&train, &config(Some(STEP)), &CpuBackend).expect("distance fit");
    assert_eq!(dist.step_m, Some(STEP));
    // The weights at lags -2..=2 are H (interpolation error only); the rest vanish.
    let b: Vec<f64> = dist.coefficients.b.iter().map(|m| m[0][0]).collect();
    for (k, bk) in b.iter().enumerate() {
        let want = if (2..=6).contains(&k) { H[k - 2] } else { 0.0 };
        assert!((bk - want).abs() < 2e-3, "lag {k}: {bk} vs {want}");
    }
    let time = fit(&train, &config(None), &CpuBackend).expect("time fit");
    let (ed, et) = (rms_error(&dist), rms_error(&time));
    assert!(ed < 2e-3, "distance-grid relative error {ed}");
    assert!(et > 10.0 * ed, "time-grid error {et} should be far above {ed}");
}

#[test]
fn negative_speed_cannot_go_on_a_distance_grid() {
    let mut rec = recording(10.0, 10.0, 10.0);
    rec.speed[7] = -1.0;
    let err = prepare(
        &rec,
        &config(None).inputs,
        &[],
        Grid::Distance(0.5),
        TargetBand::Raw,
        false,
        "back.parquet",
    )
    .expect_err("negative speed");
    assert!(err.to_string().contains("back.parquet"), "{err}");
}
