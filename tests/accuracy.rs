//! The accuracy harness on a small evaluation scenario: the linear bound
//! bounds what it should, a superset layout's bound is no worse, results are
//! deterministic, and the document shows the measured figures.

use fleetgeom::accuracy::{doc::markdown, run_file};
use fleetgeom::compute::CpuBackend;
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
    let r = run_file(&path, &CpuBackend, &|_| {}).expect("evaluation runs");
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
    assert_eq!(r.outputs, ["I_ll", "I_vl", "I_e"]);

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
        let d = &m.report.channels["I_vl"].d1;
        let row = format!("| {} | {} | ", m.name, m.inputs.len());
        let line = md.lines().find(|l| l.starts_with(&row)).expect("method row");
        assert!(line.contains(&format!("{:.2}", d.rms_mm)), "{line}");
    }
    assert!(md.contains("### Targets"));

    // Same inputs, same bytes.
    let again = run_file(&path, &CpuBackend, &|_| {}).expect("second run");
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
    let err = run_file(&same, &CpuBackend, &|_| {}).expect_err("same line");
    assert!(
        err.to_string().contains("same.toml") && err.to_string().contains("held-out"),
        "{err}"
    );
    let bad = write(
        dir.path(),
        "bad.toml",
        &EVAL.replace(r#"structure = "arx""#, r#"structure = "ssm""#),
    );
    let err = run_file(&bad, &CpuBackend, &|_| {}).expect_err("unknown structure");
    assert!(err.to_string().contains("ssm"), "{err}");
    let plain = write(
        dir.path(),
        "plain.toml",
        &EVAL[..EVAL.find("[eval]").expect("eval table")],
    );
    let err = run_file(&plain, &CpuBackend, &|_| {}).expect_err("no eval table");
    assert!(err.to_string().contains("[eval]"), "{err}");
}
