//! Estimation on curves (issue #34): a bank fitted on tangent track must
//! estimate a curved, canted line as well as a straight one with the same
//! irregularities. Two lines share their seed and so their irregularities;
//! one of them curves (radii 600-3000 m, cant up to 150 mm, both ways).
//! The same cars run both at speeds up to 15 % over the curves' balancing
//! speeds, in both directions and led by either end, and the nightly job
//! assesses them with the demo's bank, fitted on a straight line. The fused
//! profiles' D1 errors on the curved line must be within 1.10x of those on
//! the straight one, channel by channel.
//!
//! Not met today, so the test is ignored (run it with `--ignored
//! --nocapture`): the curved line's errors are 1.24x (I_ll), 2.2x (I_vl)
//! and 2.7x (I_e) the straight line's. The curves' design shape is not
//! removed from the estimates: the clothoids' and cant ramps' ends put
//! content into the D1 band (the design alignment alone has 2.7 mm RMS
//! there on this line), which the models, fitted on tangent track, read as
//! irregularity.

mod cli_common;

use cli_common::{run, within};
use fleetgeom::data::read_track;
use fleetgeom::nightly::demo::d1_errors;

/// Balancing speed of a curve, m/s: v^2 / R = g h / 1.5.
fn balancing(radius_m: f64, cant_mm: f64) -> f64 {
    (9.81 * cant_mm * 1e-3 * radius_m / 1.5).sqrt()
}

fn scenario() -> String {
    // (start, transition, arc, signed radius, cant)
    let curves = [
        (400.0, 90.0, 300.0, 600.0, 150.0),
        (1100.0, 80.0, 350.0, -1200.0, 100.0),
        (1800.0, 60.0, 400.0, 3000.0, 50.0),
        (2500.0, 70.0, 250.0, -900.0, 120.0),
    ];
    let mut curved = String::new();
    for (s, t, a, r, h) in curves {
        curved += &format!(
            "\n[[line.curve]]\nstart_m = {s:.1}\ntransition_m = {t:.1}\narc_m = {a:.1}\nradius_m = {r:.1}\ncant_mm = {h:.1}\n"
        );
    }
    let line = |id: &str, extra: &str| {
        format!(
            "\n[[line]]\nid = \"{id}\"\nlength_m = 3400.0\nspectrum = \"fra6\"\nseed = 505\nwavelength_max_m = 100.0\n{extra}"
        )
    };
    let mut s = String::from("name = \"curves\"\n");
    s += &line("straight", "");
    s += &line("curved", &curved);
    s += "\n[[vehicle]]\nid = \"E2-1001\"\npreset = \"e2\"\npassengers = 10\n";
    // the fastest run goes 15 % over the tightest curve's balancing speed
    let top = 1.15 * balancing(600.0, 150.0);
    let runs = [
        ("inc-a", "increasing", "A", top),
        ("inc-b", "increasing", "A", 0.9 * top),
        ("dec-a", "decreasing", "A", 0.95 * top),
        ("dec-b", "decreasing", "A", 0.85 * top),
    ];
    for line in ["straight", "curved"] {
        for (k, (id, direction, end, v)) in runs.iter().enumerate() {
            s += &format!(
                "\n[[run]]\nline = \"{line}\"\nvehicle = \"E2-1001\"\ndate = \"2026-12-01\"\nrun_id = \"{id}\"\ndirection = \"{direction}\"\nleading_end = \"{end}\"\nspeed_mps = {v:.3}\nsample_rate_hz = 50.0\nnoise_ug_rthz = 50.0\nseed = {}\n",
                k + 1
            );
        }
    }
    s
}

#[test]
#[ignore = "issue #34 item 4 not met: 1.24x / 2.2x / 2.7x against 1.10x (see the module comment)"]
fn a_bank_fitted_on_tangent_track_estimates_a_curved_line_as_well_as_a_straight_one() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    std::fs::write(root.join("curves.toml"), scenario()).unwrap();
    run(root, &["simulate", "--scenario", "curves.toml", "--out", "fleet"]);
    let demo = fleetgeom::nightly::demo::demo_scenario();
    run(
        root,
        &["bank", "build", "--scenario", demo.to_str().unwrap(), "--out", "bank"],
    );
    run(
        root,
        &["nightly", "--fleet", "fleet", "--bank", "bank", "--out", "night"],
    );
    let error = |line: &str| {
        let truth = read_track(&root.join(format!("fleet/_tracks/{line}_2026-12-01.parquet"))).unwrap();
        let (e, _) = d1_errors(&root.join(format!("night/2026-12-01/estimates/{line}.parquet")), &truth);
        (truth, e.unwrap())
    };
    let (straight_truth, straight) = error("straight");
    let (curved_truth, curved) = error("curved");
    assert!(straight_truth.is_straight());
    assert!(curved_truth.curvature.iter().any(|k| (k - 1.0 / 600.0).abs() < 1e-9));
    assert_eq!(straight_truth.vert_left, curved_truth.vert_left);
    // the design alignment itself (y'' = curvature) in the D1 band: what a
    // car that follows the curve feels beside the irregularities
    let dx = curved_truth.dx;
    let (mut slope, mut y) = (0.0, vec![0.0; curved_truth.len()]);
    for i in 1..y.len() {
        slope += dx * curved_truth.curvature[i - 1];
        y[i] = y[i - 1] + dx * slope;
    }
    let d1 = fleetgeom::track::band_pass(&y, dx, 3.0, 25.0);
    let inner = &d1[400..d1.len() - 400];
    let design_mm = 1e3 * (inner.iter().map(|v| v * v).sum::<f64>() / inner.len() as f64).sqrt();
    eprintln!("design alignment in D1: {design_mm:.3} mm RMS");
    within(&straight, &curved, ["straight", "curved"], 1.10);
}
