//! Parameter guards and model-file validation: every out-of-range parameter,
//! data too short for the structure, a job over the memory limit and every
//! broken model file is refused with one line naming what is at fault,
//! before anything large is allocated. The cases are those of issue #15;
//! without the guards, several of them abort the test process (allocation
//! failure), hang or return a garbage model.

use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{Recording, RecordingMeta, Truth};
use fleetgeom::ident::fit::{fit_segments, prepare_training_within, FitConfig};
use fleetgeom::ident::order::{check_order_range, select_arx_order, select_arx_order_within, Criterion};
use fleetgeom::ident::{
    fit, fit_within, memory_limit_bytes, IdentError, InputExpr, Model, Output, Segment, Structure, TargetBand,
};
use fleetgeom::rng::Rng;
use std::collections::BTreeMap;
use std::path::Path;

/// Far above what any test here needs, so that only the rule under test can refuse.
const PLENTY: u64 = 64 << 30;

/// A recording of `n` samples at `rate` Hz, 10 m/s, with independent white
/// accelerations and irregularities: every fit of it is stable and well
/// conditioned.
fn noise_recording(n: usize, rate: f64, seed: u64) -> Recording {
    let mut r = Rng::new(seed);
    let mut col = || (0..n).map(|_| r.normal()).collect::<Vec<f64>>();
    let acc = BTreeMap::from([
        ("acc_lat_left".to_string(), col()),
        ("acc_vert_left".to_string(), col()),
        ("acc_vert_right".to_string(), col()),
    ]);
    let truth = Truth {
        lat_left: col(),
        lat_right: col(),
        vert_left: col(),
        vert_right: col(),
    };
    let t: Vec<f64> = (0..n).map(|k| k as f64 / rate).collect();
    Recording {
        meta: RecordingMeta {
            sample_rate_hz: rate,
            mass_kg: 50_000.0,
            ..RecordingMeta::default()
        },
        x: t.iter().map(|t| 10.0 * t).collect(),
        speed: vec![10.0; n],
        t,
        x_reported: None,
        acc,
        truth: Some(truth),
    }
}

fn named(rec: Recording) -> Vec<(String, Recording)> {
    vec![("run.parquet".to_string(), rec)]
}

fn fir(lead: usize, lag: usize) -> FitConfig {
    FitConfig {
        structure: Structure::Fir { lead, lag },
        ..FitConfig::default()
    }
}

fn arx(na: usize, nb: usize, nk: usize) -> FitConfig {
    FitConfig {
        structure: Structure::arx_scalar(3, 3, na, nb, nk),
        ..FitConfig::default()
    }
}

#[test]
fn the_default_configuration_is_the_commands_and_passes_its_check() {
    let d = FitConfig::default();
    assert_eq!(d.structure, Structure::arx_scalar(3, 3, 10, 10, 1));
    assert_eq!(d.outputs, vec![Output::LatLeft, Output::VertLeft, Output::Level]);
    let inputs: Vec<&str> = d.inputs.iter().map(|e| e.text()).collect();
    assert_eq!(
        inputs,
        ["acc_lat_left", "acc_vert_left", "acc_vert_right - acc_vert_left"]
    );
    assert!(!d.reverse && !d.detrend && !d.stabilise);
    assert_eq!(
        (d.rate_hz, d.step_m, d.from_m, d.to_m, d.lpv_orders),
        (None, None, None, None, None)
    );
    assert_eq!((d.target_band, d.ridge), (TargetBand::Raw, 0.0));
    assert!(d.clone().check().is_ok());
}

/// Each rule of `FitConfig::check`, with the message it gives. All are usage
/// errors, and `fit` refuses them the same way before touching the data:
/// without the checks, `--lead 1000000` aborts on a 288 TB allocation and
/// `--rate 1e7` resamples 10 s of data to 10^8 samples per channel.
#[test]
fn parameters_outside_their_ranges_are_usage_errors_naming_the_flag() {
    let one_input = |c: FitConfig| FitConfig {
        inputs: vec![InputExpr::parse("acc_vert_left").unwrap()],
        structure: Structure::Fir { lead: 2, lag: 2 },
        ..c
    };
    let cases: Vec<(FitConfig, &str)> = vec![
        (fir(1_000_000, 20), "--lead 1000000: must be at most 10000"),
        (fir(20, 1_000_000), "--lag 1000000: must be at most 10000"),
        (arx(100_000, 10, 1), "--na 100000: must be at most 1000"),
        (
            arx(1000, 10, 1),
            "--na 1000: with 3 outputs must be at most 333 (outputs x na <= 1000)",
        ),
        (arx(10, 100_000, 1), "--nb 100000: must be at most 10000"),
        (arx(10, 10, 100_000), "--nk 100000: must be at most 10000"),
        (arx(0, 0, 1), "output 0 has no regressors (all its orders are zero)"),
        (
            FitConfig {
                rate_hz: Some(1e7),
                ..fir(20, 20)
            },
            "--rate 10000000: must be a finite number from 0.1 to 1000000 Hz",
        ),
        (
            FitConfig {
                rate_hz: Some(f64::NAN),
                ..fir(20, 20)
            },
            "--rate NaN: must be a finite number from 0.1 to 1000000 Hz",
        ),
        (
            FitConfig {
                step_m: Some(1e-6),
                ..fir(20, 20)
            },
            "--step-m 1e-6: must be a finite number from 0.001 to 100 m",
        ),
        (
            FitConfig {
                ridge: -1.0,
                ..FitConfig::default()
            },
            "--ridge -1: must be a finite number >= 0",
        ),
        (
            FitConfig {
                ridge: f64::NAN,
                ..FitConfig::default()
            },
            "--ridge NaN: must be a finite number >= 0",
        ),
        (
            FitConfig {
                ridge: 1e300,
                ..FitConfig::default()
            },
            "--ridge 1e300: must be at most 1000000",
        ),
        (
            FitConfig {
                from_m: Some(f64::INFINITY),
                ..FitConfig::default()
            },
            "--train-from inf: must be a finite chainage in m",
        ),
        (
            FitConfig {
                from_m: Some(500.0),
                to_m: Some(300.0),
                ..FitConfig::default()
            },
            "--train-to 300: must be above --train-from 500",
        ),
        (
            one_input(FitConfig {
                lpv_orders: Some((7, 0)),
                ..FitConfig::default()
            }),
            "--lpv-speed-order 7: must be at most 6",
        ),
        (
            FitConfig {
                outputs: vec![Output::VertLeft, Output::VertLeft],
                ..fir(2, 2)
            },
            "--output I_vl: is given twice",
        ),
        (
            FitConfig {
                inputs: vec![],
                ..fir(2, 2)
            },
            "--input (0 given): a model needs 1 to 64 inputs",
        ),
    ];
    let data = named(noise_recording(400, 20.0, 1));
    for (cfg, want) in cases {
        let err = cfg.check_ref().expect_err(want);
        assert_eq!(err.to_string(), want);
        assert!(err.is_usage(), "{want}: a usage error");
        let from_fit = fit(&data, &cfg, &CpuBackend).expect_err(want);
        assert_eq!(from_fit.to_string(), want, "fit refuses it the same way");
    }
}

#[test]
fn order_ranges_are_checked_before_any_gram() {
    assert_eq!(
        check_order_range(1, 100_000, 1, 3).unwrap_err().to_string(),
        "--orders 1..100000: B must be at most 1000"
    );
    assert_eq!(
        check_order_range(1, 400, 1, 3).unwrap_err().to_string(),
        "--orders 1..400: B with 3 outputs must be at most 333"
    );
    for (lo, hi) in [(0, 4), (5, 2)] {
        let e = check_order_range(lo, hi, 1, 3).unwrap_err();
        assert!(
            e.is_usage() && e.to_string().contains("must satisfy 1 <= A <= B"),
            "{e}"
        );
    }
    assert!(check_order_range(2, 20, 1, 3).is_ok());
    // On data: the 1..100000 Gram would take 2.9 TB.
    let seg = segment(300, 2);
    let e = select_arx_order(std::slice::from_ref(&seg), &[], 1, 100_000, 1, Criterion::Aic).unwrap_err();
    assert_eq!(e.to_string(), "--orders 1..100000: B must be at most 1000");
    // In range, but the top order (48 parameters per output) needs more
    // rows than the data has; a lower top passes.
    let short = segment(150, 2);
    let e = select_arx_order(std::slice::from_ref(&short), &[], 1, 12, 1, Criterion::Aic).unwrap_err();
    assert_eq!(
        e.to_string(),
        "138 usable rows for 48 parameters per output; need at least 144 (3 per parameter): \
         give more data or lower the top of --orders"
    );
    assert!(!e.is_usage());
    let table = select_arx_order(std::slice::from_ref(&short), &[], 1, 3, 1, Criterion::Aic).unwrap();
    assert_eq!(table.rows.len(), 3);
    // And within a memory limit: the Grams of orders 1..300 on 2 + 2
    // channels are 11 MiB each.
    let long = segment(30_000, 3);
    let e = select_arx_order_within(std::slice::from_ref(&long), &[], 1, 300, 1, Criterion::Aic, 16 << 20)
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("order selection needs about ") && e.contains("but the memory limit is 16.0 MiB"),
        "{e}"
    );
}

/// Two outputs and two inputs of white noise: a segment for order selection.
fn segment(n: usize, seed: u64) -> Segment {
    let mut r = Rng::new(seed);
    let mut col = || (0..n).map(|_| r.normal()).collect::<Vec<f64>>();
    Segment {
        y: vec![col(), col()],
        u: vec![col(), col()],
    }
}

/// The model's history is longer than the data (`fit --lead 2000` on 40 s
/// at 20 Hz): refused as bad input, naming what to lower.
#[test]
fn a_history_longer_than_every_segment_is_refused() {
    let data = named(noise_recording(800, 20.0, 4));
    let e = fit_within(&data, &fir(2000, 20), &CpuBackend, PLENTY).unwrap_err();
    assert_eq!(
        e.to_string(),
        "the model looks 2020 samples back, but the longest segment has 800 samples: \
         lower --lead/--lag, or give longer runs"
    );
    assert!(matches!(e, IdentError::HistoryTooLong { .. }) && !e.is_usage());
}

/// `fit` on 50 usable rows for a FIR of 3 x 41 = 123 parameters used to
/// write a model with RMS 0 and condition 1.8e308.
#[test]
fn a_fit_needs_three_rows_per_parameter() {
    let short = named(noise_recording(90, 20.0, 5));
    let e = fit_within(&short, &fir(20, 20), &CpuBackend, PLENTY).unwrap_err();
    assert_eq!(
        e.to_string(),
        "50 usable rows for 123 parameters per output; need at least 369 (3 per parameter): \
         give more data or lower --lead/--lag"
    );
    assert!(!e.is_usage());
    // Exactly enough rows fit.
    let enough = named(noise_recording(369 + 40, 20.0, 5));
    let m = fit_within(&enough, &fir(20, 20), &CpuBackend, PLENTY).unwrap();
    assert_eq!(m.training.samples, 369);
    let one_short = named(noise_recording(368 + 40, 20.0, 5));
    assert!(matches!(
        fit_within(&one_short, &fir(20, 20), &CpuBackend, PLENTY),
        Err(IdentError::TooFewRows { rows: 368, .. })
    ));
    // More parameters than rows (`--na 1000`, one output): refused, not solved.
    let one = FitConfig {
        structure: Structure::arx_scalar(1, 1, 1000, 10, 1),
        inputs: vec![InputExpr::parse("acc_vert_left").unwrap()],
        outputs: vec![Output::VertLeft],
        ..FitConfig::default()
    };
    let data = named(noise_recording(3000, 20.0, 6));
    let e = fit_within(&data, &one, &CpuBackend, PLENTY).unwrap_err();
    assert_eq!(
        e.to_string(),
        "2000 usable rows for 1010 parameters per output; need at least 3030 (3 per parameter): \
         give more data or lower --na/--nb"
    );
}

#[test]
fn fit_segments_checks_the_ridge_and_the_rows_too() {
    let seg = segment(500, 7);
    let s = Structure::arx_scalar(2, 2, 2, 2, 1);
    for (ridge, want) in [
        (f64::NAN, "--ridge NaN: must be a finite number >= 0"),
        (-1.0, "--ridge -1: must be a finite number >= 0"),
    ] {
        let e = fit_segments(std::slice::from_ref(&seg), &s, ridge).unwrap_err();
        assert_eq!(e.to_string(), want);
    }
    let e = fit_segments(&[segment(25, 8)], &s, 0.0).unwrap_err();
    assert!(
        matches!(
            e,
            IdentError::TooFewRows {
                rows: 23,
                params: 8,
                need: 24,
                ..
            }
        ),
        "{e}"
    );
    assert!(fit_segments(std::slice::from_ref(&seg), &s, 0.0).is_ok());
}

/// The memory a fit needs is estimated from its parameters and the data's
/// lengths before anything is resampled or summed.
#[test]
fn a_job_over_the_memory_limit_is_refused_naming_what_to_lower() {
    // 10 s at 200 Hz resampled to 1 MHz: 10^7 samples per channel, GBs of signals.
    let data = named(noise_recording(2000, 200.0, 9));
    let fast = FitConfig {
        rate_hz: Some(1e6),
        ..fir(2, 2)
    };
    let e = prepare_training_within(&data, &fast, 1 << 30).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.starts_with("the fit needs about ")
            && msg.contains("(signals ")
            && msg.ends_with("but the memory limit is 1.0 GiB: lower --rate, or give less data, or raise --max-memory"),
        "{msg}"
    );
    assert!(matches!(e, IdentError::Memory { limit_bytes, .. } if limit_bytes == 1 << 30));
    // A 1 mm grid over 100 m is 10^5 samples: small; over the limit of 1 MiB.
    let fine = FitConfig {
        step_m: Some(1e-3),
        ..fir(2, 2)
    };
    let msg = prepare_training_within(&data, &fine, 1 << 20).unwrap_err().to_string();
    assert!(msg.contains("raise --step-m"), "{msg}");
    // The Gram of a long FIR on ample data: 4001 lags x 6 channels, 4.3 GiB.
    let long = named(noise_recording(50_000, 20.0, 10));
    let msg = fit_within(&long, &fir(2000, 2000), &CpuBackend, 2 << 30)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("(Gram matrices ") && msg.contains("lower --lead/--lag, or raise --max-memory"),
        "{msg}"
    );
    // The default limit is a share of the machine's memory.
    assert!(memory_limit_bytes(None) > 0 && memory_limit_bytes(Some(5)) == 5);
}

/// A recording whose output follows y(t) = 1.01 y(t-1) + u(t-1): the fit
/// recovers a diverging recursion.
fn growing_recording(n: usize) -> Recording {
    let mut rec = noise_recording(n, 20.0, 11);
    let u = rec.acc["acc_vert_left"].clone();
    let mut y = vec![0.0; n];
    for t in 1..n {
        y[t] = 1.01 * y[t - 1] + u[t - 1];
    }
    rec.truth.as_mut().unwrap().vert_left = y;
    rec
}

#[test]
fn an_unstable_fit_is_refused_unless_stabilised() {
    let data = named(growing_recording(1000));
    let cfg = FitConfig {
        structure: Structure::arx_scalar(1, 1, 1, 1, 1),
        inputs: vec![InputExpr::parse("acc_vert_left").unwrap()],
        outputs: vec![Output::VertLeft],
        ..FitConfig::default()
    };
    let e = fit_within(&data, &cfg, &CpuBackend, PLENTY).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.starts_with("the fitted model is unstable (spectral radius 1.0100 >= 1)") && msg.contains("--stabilise"),
        "{msg}"
    );
    let m = fit_within(&data, &FitConfig { stabilise: true, ..cfg }, &CpuBackend, PLENTY).unwrap();
    assert!((m.poly().spectral_radius() - 0.995).abs() < 1e-9);
}

/// A valid model file (ARX 2/2/1 or FIR 2/2 on noise) as JSON, for editing.
fn model_json(structure: Structure) -> serde_json::Value {
    let data = named(noise_recording(2000, 20.0, 12));
    let m = fit_within(
        &data,
        &FitConfig {
            structure,
            ..FitConfig::default()
        },
        &CpuBackend,
        PLENTY,
    )
    .unwrap();
    serde_json::from_str(&m.to_json()).unwrap()
}

/// Writes `v` and loads it: the error's one line, which must name the file.
fn load_error(dir: &Path, v: &serde_json::Value) -> String {
    let path = dir.join("model.json");
    std::fs::write(&path, serde_json::to_string_pretty(v).unwrap()).unwrap();
    let e = Model::load(&path).unwrap_err().to_string();
    let prefix = format!("{}: ", path.display());
    assert!(e.starts_with(&prefix) && e.lines().count() == 1, "{e}");
    e[prefix.len()..].to_string()
}

#[test]
fn model_files_are_validated_completely_on_load() {
    let dir = tempfile::tempdir().unwrap();
    let arx = model_json(Structure::arx_scalar(3, 3, 2, 2, 1));
    let fir = model_json(Structure::Fir { lead: 2, lag: 2 });
    // Both load as written.
    for v in [&arx, &fir] {
        let path = dir.path().join("ok.json");
        std::fs::write(&path, serde_json::to_string_pretty(v).unwrap()).unwrap();
        Model::load(&path).unwrap();
    }
    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&serde_json::Value, Edit, &str)> =
        vec![
        (
            &arx,
            Box::new(|v| v["na"] = serde_json::json!(vec![vec![100000; 3]; 3])),
            "na 100000: must be at most 1000",
        ),
        (
            &arx,
            Box::new(|v| v["na"] = serde_json::json!(vec![vec![5; 3]; 3])),
            "coefficients.a holds 2 matrices; the declared structure (arx na=5 nb=2 nk=1) has 5",
        ),
        (
            &arx,
            Box::new(|v| {
                v["coefficients"]["b"].as_array_mut().unwrap().pop();
            }),
            "coefficients.b holds 1 matrices; the declared structure (arx na=2 nb=2 nk=1) has 2",
        ),
        (
            &arx,
            Box::new(|v| v["nk"] = serde_json::json!(vec![vec![0; 3]; 3])),
            "coefficients.b_first_lag 1; the declared structure (arx na=2 nb=2 nk=0) starts B at lag 0",
        ),
        (
            &arx,
            // A lower declared order for one pair: its second coefficient must then be zero.
            Box::new(|v| {
                v["na"][0][1] = serde_json::json!(1);
                v["coefficients"]["a"][1][0][1] = serde_json::json!(0.25);
            }),
            "coefficients.a[1][0][1] 0.25: outside the declared structure (arx na=mixed nb=2 nk=1), so it must be 0",
        ),
        (
            &arx,
            Box::new(|v| v["coefficients"]["a"][0][1] = serde_json::json!([0.1, 0.2])),
            "coefficients.a[0][1] holds 2 values, expected 3",
        ),
        (
            &fir,
            Box::new(|v| v["lead"] = serde_json::json!(100000)),
            "lead 100000: must be at most 10000",
        ),
        (
            &fir,
            Box::new(|v| v["lead"] = serde_json::json!(3)),
            "coefficients.b_first_lag -2; the declared structure (fir lead=3 lag=2) starts B at lag -3",
        ),
        (
            &arx,
            Box::new(|v| v["scales"]["inputs"][1] = serde_json::json!(0.0)),
            "scales.inputs[1] 0: must be a finite number > 0",
        ),
        (
            &arx,
            Box::new(|v| v["coefficients"]["b"][0][0][2] = serde_json::json!(1e300)),
            "coefficients.b[0][0][2] 1e300: must be finite and at most 1e12 in magnitude",
        ),
        (
            &arx,
            Box::new(|v| {
                v["coefficients"]["a"][0] = serde_json::json!([[-1.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]);
                v["coefficients"]["a"][1] = serde_json::json!(vec![vec![0.0; 3]; 3]);
            }),
            "the model is unstable (spectral radius 1.5000 >= 1): its free run diverges; \
             refit it with --stabilise, lower orders or --ridge",
        ),
        (&arx, Box::new(|v| v["sample_rate_hz"] = serde_json::json!(0.0)), "sample_rate_hz 0: must be"),
        (&arx, Box::new(|v| v["step_m"] = serde_json::json!(1e-6)), "step_m 1e-6: must be"),
        (
            &arx,
            Box::new(|v| v["outputs"][1] = v["outputs"][0].clone()),
            "outputs: I_ll appears twice",
        ),
        (
            &arx,
            Box::new(|v| v["stabilised"] = serde_json::json!(2.0)),
            "stabilised 2: a pole contraction factor must be in (0, 1]",
        ),
        (
            &arx,
            Box::new(|v| {
                v["training"]["loss"].as_array_mut().unwrap().pop();
            }),
            "training.loss holds 2 values for 3 outputs",
        ),
        (
            &fir,
            Box::new(|v| {
                v["lpv"] = serde_json::json!({"speed_order": 1000000000000u64, "mass_order": 0,
                    "speed_ref_mps": 20.0, "speed_span_mps": 5.0, "mass_ref_kg": 5e4, "mass_span_kg": 1.0})
            }),
            "lpv.speed_order 1000000000000: must be at most 6",
        ),
    ];
    for (base, edit, want) in cases {
        let mut v = base.clone();
        edit(&mut v);
        let e = load_error(dir.path(), &v);
        assert!(
            e.contains(want),
            "{e}
  should contain: {want}"
        );
    }
}

#[test]
fn a_model_file_larger_than_any_model_is_not_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.json");
    let f = std::fs::File::create(&path).unwrap();
    // A sparse file: its size is checked, its bytes are never read.
    f.set_len(fleetgeom::ident::limits::MAX_MODEL_FILE_BYTES + 1).unwrap();
    let e = Model::load(&path).unwrap_err().to_string();
    assert!(e.contains("is larger than any model file (256.0 MiB at most)"), "{e}");
}
