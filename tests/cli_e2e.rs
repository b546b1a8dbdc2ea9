//! The command line end to end on the thesis scenario (Table 3.1): simulate,
//! fit ARX(10,10,1) reversed on 8,000 m, estimate, validate; plus exit codes
//! and byte-for-byte reproducibility.

use std::path::{Path, PathBuf};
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

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

#[test]
fn thesis_scenario_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let scenario = repo("datasets/scenarios/thesis.toml").display().to_string();
    assert!(run(&["simulate", "--scenario", &scenario, "--out", &d("fleet")])
        .status
        .success());
    let rec = d("fleet/line=chuo/date=2011-06-01/vehicle=E2-1001/thesis.parquet");
    assert!(Path::new(&rec).exists());
    let fit = run(&[
        "fit",
        "--data",
        &rec,
        "--structure",
        "arx",
        "--na",
        "10",
        "--nb",
        "10",
        "--nk",
        "1",
        "--reverse",
        "--train-from",
        "300",
        "--train-to",
        "8300",
        "--device",
        "cpu",
        "--out",
        &d("model.json"),
    ]);
    assert!(fit.status.success());
    let model: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("model.json")).unwrap()).unwrap();
    assert_eq!(model["format"], "fleetgeom-model/1");
    assert_eq!(model["structure"], "arx");
    assert_eq!(model["reverse"], true);
    assert_eq!(model["coefficients"]["a"].as_array().unwrap().len(), 10);
    // Order selection scores orders 2..4 on the data outside the training
    // window, then fits the chosen one.
    let orders = run(&[
        "fit",
        "--data",
        &rec,
        "--structure",
        "arx",
        "--orders",
        "2..4",
        "--criterion",
        "validation",
        "--nk",
        "1",
        "--reverse",
        "--train-from",
        "300",
        "--train-to",
        "6000",
        "--device",
        "cpu",
        "--out",
        &d("ordered.json"),
    ]);
    assert!(orders.status.success(), "{}", String::from_utf8_lossy(&orders.stderr));
    let text = String::from_utf8_lossy(&orders.stdout);
    let rows: Vec<&str> = text
        .lines()
        .filter(|l| l.split_whitespace().next().is_some_and(|w| w.parse::<usize>().is_ok()))
        .collect();
    assert_eq!(rows.len(), 3, "{text}");
    assert!(
        rows.iter().all(|r| !r.contains(" - ")),
        "validation losses missing: {text}"
    );
    let chosen = text
        .lines()
        .find_map(|l| l.strip_prefix("chosen order "))
        .expect("chosen order line");
    let order: usize = chosen.split_whitespace().next().unwrap().parse().unwrap();
    assert!((2..=4).contains(&order) && chosen.contains("Validation"), "{chosen}");
    let ordered: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("ordered.json")).unwrap()).unwrap();
    assert_eq!(ordered["coefficients"]["a"].as_array().unwrap().len(), order);
    assert!(run(&[
        "estimate",
        "--model",
        &d("model.json"),
        "--data",
        &rec,
        "--device",
        "cpu",
        "--out",
        &d("est")
    ])
    .status
    .success());
    let mut est = fleetgeom::data::table::Table::read(&dir.path().join("est/thesis.parquet"), None, &[]).unwrap();
    for c in ["t", "x", "x_reported", "est_lat_left", "est_vert_left", "est_level"] {
        assert!(est.has(c), "estimate column {c}");
    }
    assert!(est.null_count("est_level") > 0, "warm-up samples are null, not zero");
    let lv = est.take("est_level").unwrap();
    assert!(lv.iter().filter(|v| v.is_finite()).count() > lv.len() / 2);
    let v = run(&[
        "validate",
        "--model",
        &d("model.json"),
        "--data",
        &rec,
        "--from",
        "8300",
        "--to",
        "10300",
        "--device",
        "cpu",
        "--json",
        &d("val.json"),
        "--html",
        &d("val.html"),
    ]);
    assert!(v.status.success());
    let text = String::from_utf8_lossy(&v.stdout);
    assert!(
        text.contains("Table 3.6") && text.contains("9.494"),
        "thesis tables printed beside ours"
    );
    let val: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("val.json")).unwrap()).unwrap();
    for ch in ["I_ll", "I_vl", "I_e"] {
        for band in ["broadband", "d1", "d2"] {
            for k in [
                "rms_mm",
                "resolution_mm",
                "range_mm",
                "resolving_power",
                "fit_percent",
                "correlation",
                "lag_m",
            ] {
                assert!(val["channels"][ch][band].get(k).is_some(), "{ch}.{band}.{k}");
            }
        }
        for k in [
            "threshold_mm",
            "slot_s",
            "slots",
            "tp",
            "fp",
            "fn",
            "tn",
            "type1_rate",
            "type2_rate",
            "reliability",
            "recall",
        ] {
            assert!(val["channels"][ch]["warning"].get(k).is_some(), "{ch}.warning.{k}");
        }
        // issue 20's grey zone and operating curve, beside the thesis's table
        let w = &val["channels"][ch]["warning"];
        let g = &w["grey_zone"];
        assert_eq!(g["margin"].as_f64(), Some(0.2), "{ch}: default margin, a fraction");
        for (n, rate) in [("slots_above", "recall_above"), ("slots_below", "false_rate_below")] {
            let slots = g[n].as_u64().unwrap_or_else(|| panic!("{ch}.grey_zone.{n}: {g}"));
            // a rate over no slots is null, else a fraction
            match g[rate].as_f64() {
                Some(r) => assert!(slots > 0 && (0.0..=1.0).contains(&r), "{ch}.{rate}: {g}"),
                None => assert!(slots == 0 && g[rate].is_null(), "{ch}.{rate}: {g}"),
            }
        }
        let slots = w["slots"].as_u64().unwrap();
        assert!(g["slots_above"].as_u64().unwrap() + g["slots_below"].as_u64().unwrap() <= slots);
        let threshold = w["threshold_mm"].as_f64().unwrap();
        let curve = w["operating_curve"].as_array().expect("operating_curve rows");
        assert_eq!(curve.len(), 16, "{ch}: 0.5 to 2 times the threshold in tenths");
        let mut last = (f64::INFINITY, f64::INFINITY);
        for (row, k) in curve.iter().zip(5..=20) {
            assert_eq!(
                row["threshold_mm"].as_f64(),
                Some(k as f64 * threshold / 10.0),
                "{ch}: {row}"
            );
            // abnormal and normal slots exist on this run: both rates defined
            let (r, f) = (row["recall"].as_f64().unwrap(), row["false_rate"].as_f64().unwrap());
            assert!(
                r <= last.0 && f <= last.1,
                "{ch}: rates fall as the warning threshold rises: {row}"
            );
            last = (r, f);
        }
        assert_eq!(
            curve[5]["recall"], w["recall"],
            "{ch}: the row at the threshold is the table's"
        );
        let rms = val["channels"][ch]["broadband"]["rms_mm"].as_f64().unwrap();
        assert!(rms.is_finite() && rms > 0.0);
    }
    // 2,000 m at 20 m/s in 0.25 s slots: the thesis's 400 slots, less those
    // inside the reversed model's warm-up at the end of the run (null samples).
    let slots = val["channels"]["I_vl"]["warning"]["slots"].as_u64().unwrap();
    assert!((380..=400).contains(&slots), "{slots} slots");
    let html = std::fs::read_to_string(d("val.html")).unwrap();
    assert!(html.contains("<svg") && html.contains("I_vl"));
}

#[test]
fn scenarios_reproduce_bytes_and_tracks_synthesize() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let sc = dir.path().join("s.toml");
    std::fs::write(
        &sc,
        "name = \"tiny\"\n[[line]]\nid = \"l1\"\nlength_m = 700.0\nspectrum = \"erri-low\"\nseed = 3\n\
         [[line.defect]]\nkind = \"dip\"\nchainage_m = 400.0\nlength_m = 8.0\ndepth_mm = 10.0\n\
         [[vehicle]]\nid = \"v1\"\npreset = \"crh380a\"\npassengers = 20\n\
         [[run]]\nline = \"l1\"\nvehicle = \"v1\"\ndate = \"2026-12-01\"\nspeed_mps = 30.0\nsample_rate_hz = 50.0\nnoise_ug_rthz = 100.0\nseed = 5\n",
    )
    .unwrap();
    let s = sc.display().to_string();
    assert!(run(&["simulate", "--scenario", &s, "--out", &d("a")]).status.success());
    assert!(run(&["simulate", "--scenario", &s, "--out", &d("b")]).status.success());
    let f = "line=l1/date=2026-12-01/vehicle=v1/run-0001.parquet";
    let (a, b) = (
        std::fs::read(dir.path().join("a").join(f)).unwrap(),
        std::fs::read(dir.path().join("b").join(f)).unwrap(),
    );
    assert_eq!(a, b, "same scenario, same bytes");
    let rec = fleetgeom::data::read_recording(&dir.path().join("a").join(f), fleetgeom::data::Projection::All).unwrap();
    assert_eq!(
        rec.meta.mass_kg,
        fleetgeom::vehicle::preset("crh380a").unwrap().car_body.mass + 20.0 * 80.0
    );
    // The planted dip is in the truth under the leading wheelset.
    let truth = rec.truth.unwrap();
    let k = rec.x.iter().position(|x| *x >= 400.0).unwrap();
    let around: f64 = truth.vert_left[k - 3..k + 3]
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    let elsewhere = truth.vert_left[k - 100..k - 50]
        .iter()
        .map(|v| v.abs())
        .fold(0.0, f64::max);
    assert!(
        around < -10.0 + elsewhere,
        "dip of 10 mm at 400 m: {around} (background {elsewhere})"
    );
    assert!(run(&[
        "track",
        "synth",
        "--spectrum",
        "china-hsr",
        "--length",
        "500",
        "--seed",
        "9",
        "--out",
        &d("t.parquet")
    ])
    .status
    .success());
    let t = fleetgeom::data::read_track(&dir.path().join("t.parquet")).unwrap();
    assert_eq!(t.len(), 2001);
    assert_eq!(t.meta.get("spectrum").map(String::as_str), Some("china-hsr"));
}

#[test]
fn exit_codes_name_the_fault() {
    let usage = bin().args(["fit", "--structure", "banana"]).output().unwrap();
    assert_eq!(usage.status.code(), Some(2), "bad usage exits 2");
    let missing = bin()
        .args([
            "estimate",
            "--model",
            "/nonexistent/m.json",
            "--data",
            "x.parquet",
            "--out",
            "/tmp/x",
        ])
        .output()
        .unwrap();
    assert_eq!(missing.status.code(), Some(1), "bad input exits 1");
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(
        err.contains("/nonexistent/m.json") && err.lines().count() == 1,
        "one line naming the file: {err}"
    );
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("m.json");
    std::fs::write(&bad, r#"{"format": "fleetgeom-model/9"}"#).unwrap();
    let est = |m: &Path| {
        bin()
            .args(["estimate", "--model"])
            .arg(m)
            .args(["--data", "x.parquet", "--out"])
            .arg(dir.path().join("est"))
            .output()
            .unwrap()
    };
    let out = est(&bad);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("fleetgeom-model/9` is not supported"));
    std::fs::write(&bad, "{ not json").unwrap();
    assert!(String::from_utf8_lossy(&est(&bad).stderr).contains("not valid JSON"));
    let spec = bin()
        .args([
            "track",
            "synth",
            "--spectrum",
            "fra9",
            "--length",
            "10",
            "--out",
            "/tmp/x.parquet",
        ])
        .output()
        .unwrap();
    assert_eq!(spec.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&spec.stderr).contains("fra1"),
        "lists the valid spectra"
    );
}

#[test]
fn both_bogies_layout_fits_on_a_distance_grid() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).display().to_string();
    let synth = [
        "track",
        "synth",
        "--spectrum",
        "fra6",
        "--length",
        "1500",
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
        "both-bogies",
        "--speed",
        "22",
        "--rate",
        "50",
        "--out",
        &d("r.parquet"),
    ];
    assert!(run(&sim).status.success());
    let rec = fleetgeom::data::read_recording(&dir.path().join("r.parquet"), fleetgeom::data::Projection::All).unwrap();
    for c in fleetgeom::vehicle::layout_inputs("both-bogies").unwrap() {
        let e = fleetgeom::ident::InputExpr::parse(c).unwrap();
        assert!(e.eval(&rec).is_ok(), "the layout's input `{c}` is in the recording");
    }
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
        "both-bogies",
        "--target-band",
        "d1",
        "--out",
        &d("m.json"),
    ]);
    assert!(fit.status.success());
    let model: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("m.json")).unwrap()).unwrap();
    assert_eq!(model["step_m"], 0.5);
    assert_eq!(model["inputs"].as_array().unwrap().len(), 6);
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
    // The estimate lies on the 0.5 m chainage grid of the model.
    assert!(x.windows(2).all(|w| ((w[1] - w[0]) - 0.5).abs() < 1e-9));
    let bad = bin()
        .args([
            "fit",
            "--data",
            &d("r.parquet"),
            "--layout",
            "roof",
            "--out",
            &d("x.json"),
            "--quiet",
        ])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2), "an unknown layout is bad usage");
    assert!(String::from_utf8_lossy(&bad.stderr).contains("both-bogies"));
}
