//! Sensors closer to the rail (issue 20): the bogie-frame and axle-box
//! layouts through the commands (simulate one run, a scenario vehicle, fit
//! and estimate at 500 Hz), and the car-body channels of earlier layouts
//! kept to the bit.

use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
}

fn run(args: &[&str]) -> Output {
    let out = bin().args(args).arg("--quiet").output().expect("binary runs");
    if !out.status.success() {
        eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    }
    out
}

/// A scenario with car-body sensors only: a preset layout at 50 Hz and a
/// sensor list (heights, noise and bias overrides) at 500 Hz.
const GOLDEN: &str = r#"
name = "golden"
description = "car-body sensors, kept byte for byte"

[[line]]
id = "a"
length_m = 1400.0
spectrum = "erri-high"
seed = 9
wavelength_max_m = 100.0

[[vehicle]]
id = "v1"
preset = "e2"
layout = "both-bogies"

[[vehicle]]
id = "v2"
preset = "crh380a"
sensors = [
  { place = "left", direction = "lat", x = 8.75, y = 1.0 },
  { place = "left", direction = "vert", x = 8.75, y = 1.0 },
  { place = "right", direction = "vert", x = 8.75, y = -1.0 },
  { place = "high", direction = "vert", x = -3.0, y = -0.4, z = 0.9, noise_ug_rthz = 300.0, bias_mps2 = 0.01 },
  { place = "high", direction = "lat", x = -3.0, y = -0.4, z = 0.9 },
]

[[run]]
line = "a"
vehicle = "v1"
date = "2026-01-01"
run_id = "r1"
speed_points = [[30.0, 18.0], [1230.0, 24.0]]
length_m = 1200.0
passengers = 30
noise_ug_rthz = 100.0
sample_rate_hz = 50.0
seed = 1

[[run]]
line = "a"
vehicle = "v2"
date = "2026-01-01"
run_id = "r2"
speed_mps = 25.0
length_m = 1200.0
noise_ug_rthz = 100.0
sample_rate_hz = 500.0
seed = 2
"#;

/// FNV-1a, 64 bits.
fn fnv(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

#[test]
fn car_body_channels_keep_their_bits() {
    // The digest was taken by pyarrow from the recordings that `simulate
    // --scenario` wrote for this scenario before sensors had mounts
    // (commit 1380fdc): the `sensors` metadata, then every acc_ channel's
    // name and its values as little-endian f64, runs r1 and r2 in turn.
    let s = fleetgeom::sim::scenario::Scenario::from_toml(GOLDEN).expect("scenario");
    let recs = fleetgeom::sim::scenario::simulate_runs(&s, &|_| true, &fleetgeom::batch::NoProgress).expect("sim");
    let mut h = 0xcbf29ce484222325u64;
    for (_, r) in &recs {
        h = fnv(h, serde_json::to_string(&r.meta.sensors).expect("json").as_bytes());
        for (name, ch) in &r.acc {
            h = fnv(h, name.as_bytes());
            for v in ch {
                h = fnv(h, &v.to_le_bytes());
            }
        }
    }
    assert_eq!(h, 0x97d38a78f0de7a9b);
}

#[test]
fn near_rail_layouts_simulate_fit_and_estimate_at_500_hz() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let synth = [
        "track",
        "synth",
        "--spectrum",
        "fra6",
        "--length",
        "1200",
        "--seed",
        "4",
    ];
    assert!(run(&[&synth[..], &["--out", &d("t.parquet")]].concat())
        .status
        .success());
    let sim = [
        "simulate",
        "--track",
        &d("t.parquet"),
        "--vehicle",
        "e2",
        "--layout",
        "axle-box",
        "--speed",
        "22",
        "--rate",
        "500",
        "--noise-ug-rthz",
        "100",
        "--out",
        &d("r.parquet"),
    ];
    assert!(run(&sim).status.success());
    let rec = fleetgeom::data::read_recording(&dir.path().join("r.parquet"), fleetgeom::data::Projection::All).unwrap();
    assert_eq!(rec.meta.sample_rate_hz, 500.0);
    let p = fleetgeom::vehicle::preset("e2").unwrap();
    let axle_x = p.geometry.semi_bogie_spacing + p.geometry.semi_wheelbase;
    // Positions stay relative to the car-body centre, at the axle's height.
    let z = p.wheelset.cg_height - p.car_body.cg_height;
    let pos = &rec.meta.sensors["acc_vert_axle_left"];
    assert_eq!(serde_json::to_value(pos).unwrap(), serde_json::json!([axle_x, 1.0, z]));
    for c in fleetgeom::vehicle::layout_inputs("axle-box").unwrap() {
        let e = fleetgeom::ident::InputExpr::parse(c).unwrap();
        assert!(e.eval(&rec).is_ok(), "the layout's input `{c}` is in the recording");
    }
    // The axle boxes see the short wavelengths the car body filters out.
    let rms = |v: &[f64]| (v.iter().map(|a| a * a).sum::<f64>() / v.len() as f64).sqrt();
    assert!(rms(&rec.acc["acc_vert_axle_left"]) > 0.3, "axle box rms");
    let fit = run(&[
        "fit",
        "--data",
        &d("r.parquet"),
        "--structure",
        "fir",
        "--lead",
        "30",
        "--lag",
        "30",
        "--step-m",
        "0.5",
        "--layout",
        "axle-box",
        "--target-band",
        "d1",
        "--out",
        &d("m.json"),
    ]);
    assert!(fit.status.success());
    let model: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("m.json")).unwrap()).unwrap();
    let inputs: Vec<&str> = model["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(inputs, fleetgeom::vehicle::layout_inputs("axle-box").unwrap());
    let est = run(&[
        "estimate",
        "--model",
        &d("m.json"),
        "--data",
        &d("r.parquet"),
        "--out",
        &d("est"),
    ]);
    assert!(est.status.success());
    let mut e = fleetgeom::data::table::Table::read(&dir.path().join("est/r.parquet"), None, &[]).unwrap();
    let x = e.take("x").unwrap();
    assert!(x.len() > 1000 && x.windows(2).all(|w| ((w[1] - w[0]) - 0.5).abs() < 1e-9));

    // A scenario vehicle takes a near-rail layout by name, at 500 Hz.
    let scen = r#"
name = "near"
[[line]]
id = "a"
length_m = 900.0
spectrum = "fra6"
seed = 3
wavelength_max_m = 100.0
[[vehicle]]
id = "v"
preset = "e2"
layout = "bogie-frame"
[[run]]
line = "a"
vehicle = "v"
date = "2026-01-01"
run_id = "b"
speed_mps = 20.0
sample_rate_hz = 500.0
"#;
    std::fs::write(dir.path().join("s.toml"), scen).unwrap();
    assert!(run(&["simulate", "--scenario", &d("s.toml"), "--out", &d("fleet")])
        .status
        .success());
    let path = dir.path().join("fleet/line=a/date=2026-01-01/vehicle=v/b.parquet");
    let rec = fleetgeom::data::read_recording(&path, fleetgeom::data::Projection::All).unwrap();
    let names: Vec<&str> = rec.acc.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        [
            "acc_lat_bogie_left",
            "acc_lat_left",
            "acc_vert_bogie_left",
            "acc_vert_bogie_right",
            "acc_vert_left",
            "acc_vert_right"
        ]
    );
    let path = path.display().to_string();
    let fit = run(&[
        "fit",
        "--data",
        &path,
        "--structure",
        "fir",
        "--lead",
        "20",
        "--lag",
        "20",
        "--rate",
        "50",
        "--layout",
        "bogie-frame",
        "--out",
        &d("mb.json"),
    ]);
    assert!(fit.status.success());
    let model: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("mb.json")).unwrap()).unwrap();
    // A time grid: the 500 Hz recording resampled to 50 Hz.
    assert_eq!(model["sample_rate_hz"], 50.0);
    assert_eq!(model["inputs"].as_array().unwrap().len(), 6);
}
