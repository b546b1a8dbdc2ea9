//! The accuracy harness on a small evaluation scenario: the linear bound
//! bounds what it should, a superset layout's bound is no worse, results are
//! deterministic, and the document shows the measured figures.

use fleetgeom::accuracy::{doc::markdown, run_file};
use fleetgeom::batch::NoProgress;
use fleetgeom::compute::CpuBackend;
use fleetgeom::ident::Output;
use std::path::Path;

const EVAL: &str = r#"
name = "tiny"
description = "two short training runs, one held-out run"

[[line]]
id = "train"
length_m = 1700.0
spectrum = "fra6"
seed = 3
wavelength_max_m = 60.0

[[line]]
id = "heldout"
length_m = 1300.0
spectrum = "erri-low"
seed = 4
wavelength_max_m = 60.0

[[vehicle]]
id = "car"
preset = "e2"
layout = "both-bogies"

[[run]]
line = "train"
vehicle = "car"
date = "2026-01-01"
run_id = "t1"
speed_points = [[30.0, 16.0], [1600.0, 22.0]]
length_m = 1600.0
passengers = 0
noise_ug_rthz = 50.0
sample_rate_hz = 50.0
seed = 1

[[run]]
line = "train"
vehicle = "car"
date = "2026-01-01"
run_id = "t2"
speed_points = [[30.0, 23.0], [1600.0, 17.0]]
length_m = 1600.0
passengers = 100
noise_ug_rthz = 50.0
sample_rate_hz = 50.0
seed = 2

[[run]]
line = "heldout"
vehicle = "car"
date = "2026-01-01"
run_id = "v1"
speed_points = [[30.0, 18.0], [1200.0, 21.0]]
length_m = 1200.0
passengers = 50
noise_ug_rthz = 100.0
sample_rate_hz = 50.0
seed = 3

[eval]
train_lines = ["train"]
validate_lines = ["heldout"]
layout_method = "FIR distance"
thresholds_mm = { I_ll = 1.5, I_vl = 2.5, I_e = 3.0 }

[eval.bound]
name = "bound"
structure = "fir"
step_m = 1.0
lead = 25
lag = 25

[[eval.method]]
name = "Thesis ARX(10,10,1) reversed"
structure = "arx"
reverse = true

[[eval.method]]
name = "FIR distance"
structure = "fir"
step_m = 1.0
lead = 15
lag = 15

[[eval.method]]
name = "FIR distance, LPV speed"
structure = "fir"
step_m = 1.0
lead = 15
lag = 15
lpv = [1, 0]

[[eval.layout]]
name = "thesis"
inputs = ["acc_lat_left", "acc_vert_left", "acc_vert_right - acc_vert_left"]

[[eval.layout]]
name = "both bogies"
inputs = ["acc_lat_left", "acc_vert_left", "acc_vert_right - acc_vert_left", "acc_lat_rear_left", "acc_vert_rear_left", "acc_vert_rear_right - acc_vert_rear_left"]
"#;

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write eval file");
    p
}

#[test]
fn bound_bounds_the_fir_and_the_document_shows_the_figures() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = write(dir.path(), "tiny.toml", EVAL);
    let r = run_file(&path, &CpuBackend, &NoProgress).expect("evaluation runs");
    let names: Vec<&str> = r.methods.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "Thesis ARX(10,10,1) reversed",
            "FIR distance",
            "FIR distance, LPV speed"
        ]
    );
    assert!(r.skipped.is_empty(), "{:?}", r.skipped);
    assert_eq!(r.train.runs, 2);
    assert_eq!(r.validate.runs, 1);
    assert_eq!(r.outputs, [Output::LatLeft, Output::VertLeft, Output::Level]);

    // The bound (a longer FIR of the same inputs fitted on the validation
    // run itself) is no worse than the FIR fitted on other track.
    let fir = &r.methods[1];
    let bound = &r.bounds[&fir.inputs.join(", ")];
    for c in &r.outputs {
        let (m, b) = (fir.report.channels[c].d1.rms_mm, bound.report.channels[c].d1.rms_mm);
        assert!(m.is_finite() && m > 0.0, "{c}: {m}");
        assert!(b <= 1.02 * m, "{c}: bound {b} above the method's {m}");
    }
    // More sensors fitted on the same data cannot fit worse.
    assert_eq!(r.layouts.len(), 2);
    let (thesis, both) = (&r.layouts[0], &r.layouts[1]);
    assert_eq!(thesis.0.inputs.len(), 3);
    assert_eq!(both.0.inputs.len(), 6);
    for c in &r.outputs {
        let (b3, b6) = (
            thesis.1.report.channels[c].d1.rms_mm,
            both.1.report.channels[c].d1.rms_mm,
        );
        assert!(b6 <= 1.02 * b3, "{c}: six-sensor bound {b6} above three-sensor {b3}");
    }
    // The layout with the layout method's own inputs is that method's result.
    assert_eq!(thesis.0.report.channels, fir.report.channels);

    let md = markdown(std::slice::from_ref(&r), "fleetgeom accuracy --eval tiny.toml");
    assert!(md.contains("fleetgeom accuracy --eval tiny.toml"));
    for m in &r.methods {
        let d = &m.report.channels[&Output::VertLeft].d1;
        let row = format!("| {} | {} | ", m.name, m.inputs.len());
        let line = md.lines().find(|l| l.starts_with(&row)).expect("method row");
        assert!(line.contains(&format!("{:.2}", d.rms_mm)), "{line}");
    }
    assert!(md.contains("### Targets"));
    assert!(!md.contains("### Layout goals"), "no goals, no goal table");

    // With goals, each layout is held to them against its own bound, and a
    // goal beyond even the bound says so with the bound's figure.
    let b_vl = |l: &(fleetgeom::accuracy::Scored, fleetgeom::accuracy::Scored)| {
        l.1.report.channels[&Output::VertLeft].d1.resolving_power
    };
    let beyond = (b_vl(thesis).max(b_vl(both)) + 5.0).round();
    let mut g = r.clone();
    g.goals = Some(fleetgeom::accuracy::Goals {
        resolving_power: [(Output::LatLeft, 1.0), (Output::VertLeft, beyond)]
            .into_iter()
            .collect(),
        bound_ratio: 1.15,
    });
    let md = markdown(std::slice::from_ref(&g), "fleetgeom accuracy --eval tiny.toml");
    assert!(
        md.contains("### Layout goals") && md.contains("RMS / bound (≤ 1.15)"),
        "{md}"
    );
    for (m, b) in &r.layouts {
        let line = md
            .lines()
            .skip_while(|l| !l.starts_with("### Layout goals"))
            .find(|l| l.starts_with(&format!("| {} |", m.name)))
            .expect("goal row");
        let (ll, vl) = (
            &m.report.channels[&Output::LatLeft].d1,
            &m.report.channels[&Output::VertLeft].d1,
        );
        assert!(
            line.contains(&format!("| {:.1} (1, met) |", ll.resolving_power)),
            "{line}"
        );
        assert!(
            line.contains(&format!("| {:.1} ({beyond:.0}, missed) |", vl.resolving_power)),
            "{line}"
        );
        let q = vl.rms_mm / b.report.channels[&Output::VertLeft].d1.rms_mm;
        let mark = if q <= 1.15 { "met" } else { "missed" };
        assert!(line.contains(&format!("| {q:.2} ({mark}) |")), "{line}");
        assert!(
            line.contains(&format!("| {:.1} (out of reach) |", b_vl(&(m.clone(), b.clone())))),
            "{line}"
        );
        assert!(
            md.contains(&format!(
                "I_vl on {} (bound {:.1} < {beyond:.0})",
                m.name,
                b_vl(&(m.clone(), b.clone()))
            )),
            "{md}"
        );
    }

    // Same inputs, same bytes.
    let again = run_file(&path, &CpuBackend, &NoProgress).expect("second run");
    assert_eq!(
        serde_json::to_string(&again).expect("json"),
        serde_json::to_string(&r).expect("json")
    );
}

#[test]
fn bad_evaluation_files_are_named_and_explained() {
    let dir = tempfile::tempdir().expect("tempdir");
    let same = write(
        dir.path(),
        "same.toml",
        &EVAL.replace(r#"validate_lines = ["heldout"]"#, r#"validate_lines = ["train"]"#),
    );
    let err = run_file(&same, &CpuBackend, &NoProgress).expect_err("same line");
    assert!(
        err.to_string().contains("same.toml") && err.to_string().contains("held-out"),
        "{err}"
    );
    let bad = write(
        dir.path(),
        "bad.toml",
        &EVAL.replace(r#"structure = "arx""#, r#"structure = "ssm""#),
    );
    let err = run_file(&bad, &CpuBackend, &NoProgress).expect_err("unknown structure");
    assert!(err.to_string().contains("ssm"), "{err}");
    let plain = write(
        dir.path(),
        "plain.toml",
        &EVAL[..EVAL.find("[eval]").expect("eval table")],
    );
    let err = run_file(&plain, &CpuBackend, &NoProgress).expect_err("no eval table");
    assert!(err.to_string().contains("[eval]"), "{err}");
    let ratio = write(
        dir.path(),
        "ratio.toml",
        &format!("{EVAL}\n[eval.goals]\nbound_ratio = 0.9\n"),
    );
    let err = run_file(&ratio, &CpuBackend, &NoProgress).expect_err("ratio below 1");
    assert!(
        err.to_string().contains("ratio.toml") && err.to_string().contains("bound_ratio = 0.9"),
        "{err}"
    );
    let other = write(
        dir.path(),
        "other.toml",
        &format!("{EVAL}\n[eval.goals]\nbound_ratio = 1.1\nresolving_power = {{ I_a = 10.0 }}\n"),
    );
    let err = run_file(&other, &CpuBackend, &NoProgress).expect_err("goal on no output");
    assert!(
        err.to_string().contains("I_a") && err.to_string().contains("outputs"),
        "{err}"
    );
}

/// Two constant-speed runs at 20 Hz over one line: 20 m/s (samples 1 m
/// apart) and 12.5 m/s (0.625 m apart).
const RUNS: &str = r#"
name = "grid"

[[line]]
id = "l"
length_m = 1400.0
spectrum = "fra6"
seed = 5
wavelength_max_m = 60.0

[[vehicle]]
id = "car"
preset = "e2"

[[run]]
line = "l"
vehicle = "car"
date = "2026-01-01"
run_id = "fast"
speed_mps = 20.0
length_m = 1300.0
sample_rate_hz = 20.0

[[run]]
line = "l"
vehicle = "car"
date = "2026-01-01"
run_id = "slow"
speed_mps = 12.5
length_m = 1300.0
sample_rate_hz = 20.0
"#;

fn runs() -> Vec<(String, fleetgeom::data::Recording)> {
    let s = fleetgeom::sim::scenario::Scenario::from_toml(RUNS).expect("scenario");
    fleetgeom::sim::scenario::simulate_runs(&s, &|_| true, &NoProgress).expect("simulation")
}

fn fir(step_m: Option<f64>) -> fleetgeom::ident::FitConfig {
    use fleetgeom::ident::{FitConfig, Structure};
    FitConfig {
        structure: Structure::Fir { lead: 10, lag: 10 },
        from_m: Some(150.0),
        step_m,
        ..FitConfig::default()
    }
}

/// Plain RMS of `e - a` over the pairs where both are finite.
fn naive_rms(a: &[f64], e: &[f64]) -> f64 {
    let d: Vec<f64> = a
        .iter()
        .zip(e)
        .filter(|(a, e)| a.is_finite() && e.is_finite())
        .map(|(a, e)| e - a)
        .collect();
    (d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64).sqrt()
}

/// Linear interpolation at `x` of `ys` given at the increasing `xs`, NaN
/// outside, written here independently of the library's.
fn lerp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    if x < xs[0] || x > xs[xs.len() - 1] {
        return f64::NAN;
    }
    let j = (1..xs.len()).find(|&j| xs[j] >= x).unwrap_or(xs.len() - 1);
    if xs[j] == x {
        return ys[j];
    }
    let f = (x - xs[j - 1]) / (xs[j] - xs[j - 1]);
    ys[j - 1] * (1.0 - f) + ys[j] * f
}

#[test]
fn validate_scores_at_the_recordings_own_samples() {
    use fleetgeom::assess::validate::{score, validate, ValidateConfig};
    use fleetgeom::track::bands::{en_band, Band};
    let all = runs();
    let fast = vec![all[0].clone()];
    let rec = &fast[0].1;
    let model = fleetgeom::ident::fit(&fast, &fir(None), &CpuBackend).expect("fit");
    let cfg = ValidateConfig {
        from_m: Some(200.0),
        ..ValidateConfig::default()
    };
    let inside: Vec<usize> = (0..rec.x.len()).filter(|&k| rec.x[k] >= 200.0).collect();
    let truth = rec.truth.as_ref().expect("simulated truth");

    // An error that alternates sign sample to sample (plus a 7 m wave, in
    // D1) on every sample: interpolating to a finer grid would average the
    // alternation away between samples and flatter the RMS.
    let mut est = model.estimate(rec, "fast").expect("estimate");
    let err: Vec<f64> = rec
        .x
        .iter()
        .enumerate()
        .map(|(k, x)| if k % 2 == 0 { 0.5 } else { -0.5 } + 0.3 * (std::f64::consts::TAU * x / 7.0).sin())
        .collect();
    let targets: Vec<Vec<f64>> = model.outputs.iter().map(|o| o.truth(truth)).collect();
    est.values = targets
        .iter()
        .map(|t| t.iter().zip(&err).map(|(t, e)| t + e).collect())
        .collect();
    let (rep, series) = score(&model, "m", &fast, vec![Ok(est)], &cfg).expect("score");
    for (o, t) in model.outputs.iter().zip(&targets) {
        let c = &rep.channels[o];
        let a: Vec<f64> = inside.iter().map(|&k| t[k]).collect();
        let e: Vec<f64> = inside.iter().map(|&k| t[k] + err[k]).collect();
        let want = naive_rms(&a, &e);
        assert!(
            (c.broadband.rms_mm - want).abs() < 1e-12,
            "{}: report {} vs {want} at the samples",
            o.symbol(),
            c.broadband.rms_mm
        );
        // D1 of both on the recording's own samples, 1 m apart
        let (a1, e1) = (en_band(&a, 1.0, Band::D1), en_band(&e, 1.0, Band::D1));
        let want1 = naive_rms(&a1, &e1);
        assert!(
            (c.d1.rms_mm - want1).abs() < 1e-6 * want1,
            "{}: d1 {} vs {want1}",
            o.symbol(),
            c.d1.rms_mm
        );
        // 0.25 s slots of 5 samples, counted here directly
        let thr = c.warning.table.threshold_mm;
        let (mut tp, mut fp, mut fn_, mut tn) = (0, 0, 0, 0);
        for (sa, se) in a.chunks_exact(5).zip(e.chunks_exact(5)) {
            let abnormal = sa.iter().any(|v| v.abs() > thr);
            let warns = se.iter().any(|v| v.abs() > thr);
            match (abnormal, warns) {
                (true, true) => tp += 1,
                (false, true) => fp += 1,
                (true, false) => fn_ += 1,
                (false, false) => tn += 1,
            }
        }
        let w = &c.warning.table;
        assert_eq!((w.tp, w.fp, w.fn_, w.tn), (tp, fp, fn_, tn), "{}", o.symbol());
        assert_eq!(w.slot_s, 0.25);
        assert_eq!(series[o].slots.len(), a.len() / 5);
    }

    // The model's real estimate, on the recording's samples
    let (rep, _) = validate(&model, "m", &fast, &cfg, &CpuBackend).expect("validate");
    let est = model.estimate(rec, "fast").expect("estimate");
    for (i, o) in model.outputs.iter().enumerate() {
        let a: Vec<f64> = inside.iter().map(|&k| targets[i][k]).collect();
        let e: Vec<f64> = inside.iter().map(|&k| est.values[i][k]).collect();
        let want = naive_rms(&a, &e);
        let got = rep.channels[o].broadband.rms_mm;
        assert!((got - want).abs() < 1e-12, "{}: {got} vs {want}", o.symbol());
    }

    // A chainage-grid model's estimate is interpolated to the samples; the
    // truth is not touched.
    let chain = fleetgeom::ident::fit(&fast, &fir(Some(0.5)), &CpuBackend).expect("fit on a 0.5 m grid");
    let (rep, _) = validate(&chain, "m", &fast, &cfg, &CpuBackend).expect("validate");
    let est = chain.estimate(rec, "fast").expect("estimate");
    assert_ne!(est.x.len(), rec.x.len(), "the estimate is on its own grid");
    for (i, o) in chain.outputs.iter().enumerate() {
        let a: Vec<f64> = inside.iter().map(|&k| targets[i][k]).collect();
        let e: Vec<f64> = inside.iter().map(|&k| lerp(&est.x, &est.values[i], rec.x[k])).collect();
        let want = naive_rms(&a, &e);
        let got = rep.channels[o].broadband.rms_mm;
        assert!((got - want).abs() < 1e-12, "{}: {got} vs {want}", o.symbol());
    }
}

#[test]
fn runs_at_different_speeds_are_band_filtered_at_their_own_spacing() {
    use fleetgeom::assess::validate::{score, ValidateConfig};
    use fleetgeom::track::bands::{en_band, Band};
    let all = runs();
    let model = fleetgeom::ident::fit(&all[..1], &fir(None), &CpuBackend).expect("fit");
    let cfg = ValidateConfig {
        from_m: Some(200.0),
        ..ValidateConfig::default()
    };
    // estimate = truth + a 5 m wave (D1) + a 40 m wave (D2), unmasked
    let wave = |x: f64| 0.4 * (std::f64::consts::TAU * x / 5.0).sin() + 0.6 * (std::f64::consts::TAU * x / 40.0).sin();
    let mut estimates = Vec::new();
    let mut pooled = [
        (Vec::new(), Vec::new()),
        (Vec::new(), Vec::new()),
        (Vec::new(), Vec::new()),
    ];
    for ((name, rec), speed) in all.iter().zip([20.0, 12.5]) {
        let truth = rec.truth.as_ref().expect("truth");
        let t = model.outputs[0].truth(truth);
        let mut est = model.estimate(rec, name).expect("estimate");
        est.values = model
            .outputs
            .iter()
            .map(|o| o.truth(truth).iter().zip(&rec.x).map(|(v, x)| v + wave(*x)).collect())
            .collect();
        estimates.push(Ok(est));
        let inside: Vec<usize> = (0..rec.x.len()).filter(|&k| rec.x[k] >= 200.0).collect();
        let a: Vec<f64> = inside.iter().map(|&k| t[k]).collect();
        let e: Vec<f64> = inside.iter().map(|&k| t[k] + wave(rec.x[k])).collect();
        let dx = speed / 20.0;
        for ((pa, pe), p) in [
            (a.clone(), e.clone()),
            (en_band(&a, dx, Band::D1), en_band(&e, dx, Band::D1)),
            (en_band(&a, dx, Band::D2), en_band(&e, dx, Band::D2)),
        ]
        .into_iter()
        .zip(pooled.iter_mut())
        {
            p.0.extend(pa);
            p.1.extend(pe);
        }
    }
    let (rep, _) = score(&model, "m", &all, estimates, &cfg).expect("score");
    let c = &rep.channels[&model.outputs[0]];
    for (got, (a, e), what) in [
        (c.broadband.rms_mm, &pooled[0], "broadband"),
        (c.d1.rms_mm, &pooled[1], "d1"),
        (c.d2.rms_mm, &pooled[2], "d2"),
    ] {
        let want = naive_rms(a, e);
        assert!((got - want).abs() < 1e-6 * want, "{what}: {got} vs {want}");
    }
    // D1 holds the 5 m wave (RMS 0.4/sqrt 2), D2 the 40 m one (0.6/sqrt 2)
    assert!((c.d1.rms_mm - 0.4 / 2f64.sqrt()).abs() < 0.02, "{}", c.d1.rms_mm);
    assert!((c.d2.rms_mm - 0.6 / 2f64.sqrt()).abs() < 0.03, "{}", c.d2.rms_mm);
}
