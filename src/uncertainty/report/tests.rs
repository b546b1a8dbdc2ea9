use super::*;
use crate::kernel::Poly;
use faer::c64;

const FS: f64 = 100.0;
const F_RES: f64 = 1.2;

fn names() -> Vec<Output> {
    vec![Output::LatLeft, Output::VertLeft, Output::Level]
}

fn inputs() -> Vec<String> {
    vec!["acc_lat_left".into(), "acc_vert_left".into(), "acc_dv".into()]
}

fn diag(d: [f64; 3]) -> Vec<f64> {
    vec![d[0], 0.0, 0.0, 0.0, d[1], 0.0, 0.0, 0.0, d[2]]
}

/// Static gains diag(1, 2, 3): G is constant.
fn nominal() -> PolyModel {
    PolyModel {
        poly: Poly {
            ny: 3,
            nu: 3,
            a: vec![],
            b: vec![diag([1.0, 2.0, 3.0])],
            b_first_lag: 0,
        },
        sample_rate_hz: FS,
        outputs: names(),
        input_names: inputs(),
    }
}

/// Resonance coefficients (a1, a2, b0) of channel 0: unit DC gain, lightly
/// damped pole pair at F_RES.
fn resonance() -> (f64, f64, f64) {
    let r: f64 = 0.99;
    let th = 2.0 * std::f64::consts::PI * F_RES / FS;
    let (a1, a2) = (-2.0 * r * th.cos(), r * r);
    (a1, a2, 1.0 + a1 + a2)
}

/// Channel 0 resonant, channels 1 and 2 with gains 2.1 and 3.1.
fn variant() -> PolyModel {
    let (a1, a2, b0) = resonance();
    let n = nominal();
    PolyModel {
        poly: Poly {
            a: vec![diag([a1, 0.0, 0.0]), diag([a2, 0.0, 0.0])],
            b: vec![diag([b0, 2.1, 3.1])],
            ..n.poly
        },
        ..n
    }
}

/// Hand-written scalar |G_0(f) - 1| of the resonant channel.
fn delta0(f: f64) -> f64 {
    let (a1, a2, b0) = resonance();
    let w = 2.0 * std::f64::consts::PI * f / FS;
    let z1 = c64::new(w.cos(), -w.sin());
    let g = c64::new(b0, 0.0) / (c64::new(1.0, 0.0) + z1 * a1 + z1 * z1 * a2);
    (g - c64::new(1.0, 0.0)).norm()
}

#[test]
fn model_against_itself_has_zero_delta() {
    let m = variant();
    for f in [0.5, 1.2, 7.0] {
        let d = additive_delta(&m, &m, f).unwrap();
        for j in 0..3 {
            for i in 0..3 {
                assert_eq!(d[(i, j)], c64::new(0.0, 0.0));
            }
        }
    }
    let r = analyse(("m", &m), &[("m", &m)], (0.9, 1.85), &thesis_standards_mm(), 50).unwrap();
    assert_eq!(r.variants[0].sigma_max_delta, 0.0);
    assert!(r.variants[0].deviation_mm.values().all(|&x| x == 0.0));
    assert!(r.variants[0].within_standards);
}

#[test]
fn worst_frequency_and_deviation_of_a_diagonal_variant() {
    // Delta = diag(G_0 - 1, 0.1, 0.1): sigma_max = |G_0 - 1| where that
    // exceeds 0.1, U_max = e_0, so the deviation is all in I_ll.
    let grid = log_grid(0.9, 1.85, 200);
    let (f_want, d_want) = grid
        .iter()
        .map(|&f| (f, delta0(f)))
        .fold((0.0, -1.0), |b, c| if c.1 > b.1 { c } else { b });
    let r = analyse(
        ("nom.json", &nominal()),
        &[("var.json", &variant())],
        (0.9, 1.85),
        &thesis_standards_mm(),
        200,
    )
    .unwrap();
    let v = &r.variants[0];
    assert_eq!(v.worst_freq_hz, f_want);
    assert!((f_want - F_RES).abs() < 0.05, "peak at {f_want}");
    assert!((v.sigma_max_delta - d_want).abs() < 1e-9 * d_want);
    assert!((v.sigma_max_nominal - 3.0).abs() < 1e-12);
    assert!((v.deviation_mm[&Output::LatLeft] - d_want).abs() < 1e-9 * d_want);
    assert!(v.deviation_mm[&Output::VertLeft] < 1e-9 && v.deviation_mm[&Output::Level] < 1e-9);
    assert_eq!(v.within_standards, d_want <= 4.0);
    // A looser lateral standard flips the verdict exactly at the deviation.
    let mut loose = thesis_standards_mm();
    loose.insert(Output::LatLeft, d_want * 1.0001);
    let r2 = analyse(("n", &nominal()), &[("v", &variant())], (0.9, 1.85), &loose, 200).unwrap();
    assert!(r2.variants[0].within_standards);
    loose.insert(Output::LatLeft, d_want * 0.9999);
    let r3 = analyse(("n", &nominal()), &[("v", &variant())], (0.9, 1.85), &loose, 200).unwrap();
    assert!(!r3.variants[0].within_standards);
}

#[test]
fn json_keys_follow_the_contract() {
    let r = analyse(
        ("nom.json", &nominal()),
        &[("var.json", &variant())],
        (0.9, 1.85),
        &thesis_standards_mm(),
        20,
    )
    .unwrap();
    let j: serde_json::Value = serde_json::to_value(&r).unwrap();
    assert_eq!(j["nominal"], "nom.json");
    assert_eq!(j["band_hz"], serde_json::json!([0.9, 1.85]));
    let v = &j["variants"][0];
    assert_eq!(v["model"], "var.json");
    for k in ["worst_freq_hz", "sigma_max_delta", "sigma_max_nominal"] {
        assert!(v[k].is_f64(), "{k}");
    }
    assert!(v["within_standards"].is_boolean());
    for k in ["I_ll", "I_vl", "I_e"] {
        assert!(v["deviation_mm"][k].is_f64(), "{k}");
    }
    let back: UncertaintyReport = serde_json::from_value(j).unwrap();
    assert_eq!(back, r);
}

#[test]
fn table_lists_every_output_and_verdict() {
    let r = analyse(
        ("nom", &nominal()),
        &[("var", &variant())],
        (0.9, 1.85),
        &thesis_standards_mm(),
        20,
    )
    .unwrap();
    let t = format_table(&r, &names(), &thesis_standards_mm());
    for needle in [
        "I_ll [mm]",
        "I_vl [mm]",
        "I_e [mm]",
        "within standards",
        "var",
        "4.00",
        "7.00",
    ] {
        assert!(t.contains(needle), "{needle} missing in\n{t}");
    }
    let ll = t.lines().find(|l| l.starts_with("I_ll")).unwrap();
    assert!(ll.contains(&format!("{:.2}", r.variants[0].deviation_mm[&Output::LatLeft])));
}

#[test]
fn bad_requests_are_refused() {
    let n = nominal();
    let std = thesis_standards_mm();
    let bad_band = analyse(("n", &n), &[("v", &variant())], (0.0, 1.0), &std, 10);
    assert!(matches!(bad_band, Err(UncertaintyError::InvalidBand { .. })));
    let above = analyse(("n", &n), &[("v", &variant())], (1.0, 60.0), &std, 10);
    assert!(matches!(above, Err(UncertaintyError::InvalidBand { .. })));
    let mut fewer = std.clone();
    fewer.remove(&Output::Level);
    let missing = analyse(("n", &n), &[("v", &variant())], (1.0, 2.0), &fewer, 10);
    assert!(matches!(missing, Err(UncertaintyError::MissingStandard(s)) if s == Output::Level));
    let mut other = variant();
    other.outputs.swap(0, 1);
    let mism = analyse(("n", &n), &[("v", &other)], (1.0, 2.0), &std, 10);
    assert!(matches!(mism, Err(UncertaintyError::ModelMismatch { .. })));
    let grid = analyse(("n", &n), &[("v", &variant())], (1.0, 2.0), &std, 1);
    assert!(matches!(grid, Err(UncertaintyError::InvalidGrid(1))));
    for points in [0, MAX_GRID_POINTS + 1, 100_000_000] {
        let huge = analyse(("n", &n), &[("v", &variant())], (1.0, 2.0), &std, points);
        assert!(
            matches!(huge, Err(UncertaintyError::InvalidGrid(p)) if p == points),
            "{points}"
        );
        let wc = worst_case(&n, &variant(), (1.0, 2.0), points);
        assert!(
            matches!(wc, Err(UncertaintyError::InvalidGrid(p)) if p == points),
            "{points}"
        );
    }
    assert!(analyse(("n", &n), &[("v", &variant())], (1.0, 2.0), &std, MAX_GRID_POINTS).is_ok());
}

#[test]
fn log_grid_matches_logspace() {
    let g = log_grid(1.0, 100.0, 3);
    assert!((g[0] - 1.0).abs() < 1e-15 && (g[1] - 10.0).abs() < 1e-12 && g[2] == 100.0);
}
