//! End to end: a small generated fleet (one line of 1.5 km, a planted dip
//! and a lateral kink, runs at different speeds with known positioning
//! offsets, two nights with the dip deeper on the second), a bank of one
//! ARX model fitted on a separate calibration track, a corrupt file, a
//! clipped sensor. Every expected figure below is known by construction
//! (where the defects were planted, which offsets were added, what the
//! truth is), not taken from the code under test.

use fleetgeom::batch::NoProgress;
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::table::Table;
use fleetgeom::data::{write_to_fleet, FleetFilter, Recording, Track};
use fleetgeom::ident::{fit, FitConfig};
use fleetgeom::nightly::table::{num, read_mixed, text};
use fleetgeom::nightly::{run_nightly, NightlyConfig, NightlyParams};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{apply_defects, en_band, synthesize, Band, Defect, Rail, Spectrum, SynthConfig};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const DIP_M: f64 = 700.0;
const KINK_M: f64 = 1100.0;
const START_M: f64 = 50.0;
const LINE: &str = "l1";
const NIGHTS: [&str; 2] = ["2026-03-01", "2026-03-02"];

/// Random FRA class 6 track, halved, faded in after 60 m (the simulator
/// starts from equilibrium on level track), with the planted defects.
fn track(seed: u64, dip_mm: Option<f64>) -> Track {
    let mut cfg = SynthConfig::new(Spectrum::Fra6, 1700.0, seed);
    cfg.wavelength_max_m = 100.0;
    let mut t = synthesize(&cfg).unwrap();
    for c in [&mut t.lat_left, &mut t.lat_right, &mut t.vert_left, &mut t.vert_right] {
        for (i, v) in c.iter_mut().enumerate() {
            let x = i as f64 * t.dx;
            *v *= 0.5 * ((x - 60.0) / 40.0).clamp(0.0, 1.0);
        }
    }
    if let Some(depth) = dip_mm {
        apply_defects(
            &mut t,
            &[
                Defect::Dip {
                    chainage_m: DIP_M,
                    length_m: 8.0,
                    depth_mm: depth,
                    rail: Rail::Both,
                },
                Defect::LateralKink {
                    chainage_m: KINK_M,
                    length_m: 10.0,
                    amplitude_mm: 20.0,
                    rail: Rail::Both,
                },
            ],
        )
        .unwrap();
    }
    t
}

/// A planted run: speed, reported-position offset and odometry scale error.
#[derive(Clone, Copy)]
struct Plan {
    vehicle: &'static str,
    speed: f64,
    offset_m: f64,
    scale: f64,
    seed: u64,
}

const PLANS: [[Plan; 3]; 2] = [
    [
        Plan {
            vehicle: "v1",
            speed: 22.0,
            offset_m: 6.0,
            scale: 0.0,
            seed: 11,
        },
        Plan {
            vehicle: "v2",
            speed: 25.0,
            offset_m: -4.0,
            scale: 0.002,
            seed: 12,
        },
        Plan {
            vehicle: "v3",
            speed: 28.0,
            offset_m: 1.0,
            scale: 0.0,
            seed: 13,
        },
    ],
    [
        Plan {
            vehicle: "v1",
            speed: 24.0,
            offset_m: -3.0,
            scale: 0.0,
            seed: 21,
        },
        Plan {
            vehicle: "v2",
            speed: 27.0,
            offset_m: 5.0,
            scale: -0.001,
            seed: 22,
        },
        Plan {
            vehicle: "v3",
            speed: 23.0,
            offset_m: 0.5,
            scale: 0.0,
            seed: 23,
        },
    ],
];

impl Plan {
    /// Reported position of true chainage x.
    fn reported(&self, x: f64) -> f64 {
        START_M + (x - START_M) * (1.0 + self.scale) + self.offset_m
    }
}

fn run(track: &Track, p: &Plan, date: &str) -> Recording {
    run_with(track, p, date, |_| {})
}

fn run_with(track: &Track, p: &Plan, date: &str, edit: impl FnOnce(&mut RunConfig)) -> Recording {
    let veh = fleetgeom::vehicle::preset("e2").unwrap();
    let mut rc = RunConfig {
        speed_mps: Some(p.speed),
        start_m: START_M,
        length_m: 1500.0,
        sample_rate_hz: 20.0,
        noise_ug_rthz: 30.0,
        odometry_scale_error: p.scale,
        seed: p.seed,
        vehicle_id: p.vehicle.into(),
        line: LINE.into(),
        date: date.into(),
        run_id: format!("run-{}", p.seed),
        ..RunConfig::default()
    };
    edit(&mut rc);
    let mut r = simulate(track, &veh, &rc).unwrap();
    if let Some(xr) = r.x_reported.as_mut() {
        xr.iter_mut().for_each(|x| *x += p.offset_m);
    }
    r
}

struct Fleet {
    _dir: tempfile::TempDir,
    root: PathBuf,
    fleet: PathBuf,
    bank: PathBuf,
    limits: PathBuf,
    tracks: Vec<Track>,
    /// Samples of the stopping run below 5 m/s (from its speed column).
    slow_samples: usize,
}

/// Index of the clipped stretch in night 2, vehicle v3, and its length.
const CLIP_AT: usize = 400;
const CLIP_LEN: usize = 10;

fn build() -> Fleet {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let fleet = root.join("fleet");
    // calibration: another track, no defects, with truth
    let cal_track = track(99, None);
    let cal = run(
        &cal_track,
        &Plan {
            vehicle: "cal",
            speed: 25.0,
            offset_m: 0.0,
            scale: 0.0,
            seed: 1,
        },
        "2026-01-01",
    );
    // the thesis structure (ARX 10/10/1, reversed) at 20 Hz, stabilised
    let cfg = FitConfig {
        reverse: true,
        rate_hz: Some(20.0),
        stabilise: true,
        ..FitConfig::default()
    };
    let model = fit(&[("cal".into(), cal)], &cfg, &CpuBackend).unwrap();
    // a two-cell bank of the same model: exercises blending at 25 m/s
    // without changing the estimate
    let bank = root.join("bank");
    std::fs::create_dir_all(&bank).unwrap();
    model.save(&bank.join("slow.json")).unwrap();
    model.save(&bank.join("fast.json")).unwrap();
    std::fs::write(
        bank.join("bank.json"),
        r#"{"kind": "grid", "cells": [
            {"model": "slow.json", "mass_kg": [40000, 80000], "speed_mps": [5, 25], "nominal_mass_kg": 52000, "nominal_speed_mps": 20},
            {"model": "fast.json", "mass_kg": [40000, 80000], "speed_mps": [25, 40], "nominal_mass_kg": 52000, "nominal_speed_mps": 30}]}"#,
    )
    .unwrap();
    let tracks = vec![track(7, Some(20.0)), track(7, Some(32.0))];
    for (n, date) in NIGHTS.iter().enumerate() {
        for p in &PLANS[n] {
            let mut r = run(&tracks[n], p, date);
            if n == 1 && p.vehicle == "v3" {
                let a = r.acc.get_mut("acc_lat_left").unwrap();
                let top = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                a[CLIP_AT..CLIP_AT + CLIP_LEN].iter_mut().for_each(|v| *v = top);
            }
            write_to_fleet(&fleet, &r).unwrap();
        }
    }
    // night 1, line l2: one run with a stop at 600 m (speed below 5 m/s is masked)
    let stop = Plan {
        vehicle: "v4",
        speed: 25.0,
        offset_m: 0.0,
        scale: 0.0,
        seed: 14,
    };
    let r = run_with(&tracks[0], &stop, NIGHTS[0], |rc| {
        rc.line = "l2".into();
        rc.speed_mps = None;
        rc.speed_points = Some(vec![
            [START_M, 25.0],
            [550.0, 25.0],
            [600.0, 0.0],
            [650.0, 25.0],
            [1600.0, 25.0],
        ]);
        rc.stop_dwell_s = 5.0;
    });
    let slow_samples = r.speed.iter().filter(|v| **v < 5.0).count();
    assert!(slow_samples > 100, "the stop lasts at least the dwell");
    write_to_fleet(&fleet, &r).unwrap();
    // night 2: a car loaded beyond the bank's mass range (52 t + 30 t > 80 t)
    let heavy = Plan {
        vehicle: "v8",
        speed: 25.0,
        offset_m: 0.0,
        scale: 0.0,
        seed: 28,
    };
    write_to_fleet(
        &fleet,
        &run_with(&tracks[1], &heavy, NIGHTS[1], |rc| rc.extra_mass_kg = 30_000.0),
    )
    .unwrap();
    let bad = fleet.join(format!("line={LINE}/date={}/vehicle=v9/junk.parquet", NIGHTS[0]));
    std::fs::create_dir_all(bad.parent().unwrap()).unwrap();
    std::fs::write(&bad, b"this is not parquet at all").unwrap();
    // geometry: along the equator from 10 E
    std::fs::write(fleet.join("_lines.json"), r#"{"l1": [[10.0, 0.0], [10.02, 0.0]]}"#).unwrap();
    // defect limits low enough for the planted defects (the default
    // IAL-derived tiers suit real track, not a 1.5 km test line)
    let limits = root.join("limits.toml");
    std::fs::write(
        &limits,
        "[defects]\ngap_tolerance_m = 1.0\n[[defects.speed_bands]]\nmax_speed_kmh = 300.0\n\
         longitudinal_level = { al_mm = 6.0, il_mm = 9.0, ial_mm = 20.0 }\n\
         alignment = { al_mm = 4.0, il_mm = 6.0, ial_mm = 15.0 }\n",
    )
    .unwrap();
    Fleet {
        _dir: dir,
        root,
        fleet,
        bank,
        limits,
        tracks,
        slow_samples,
    }
}

fn config(f: &Fleet, out: &Path, vehicle: Option<&str>, date: Option<&str>) -> NightlyConfig {
    NightlyConfig {
        network: None,
        fleet: f.fleet.clone(),
        bank: f.bank.clone(),
        out: out.to_path_buf(),
        filter: FleetFilter {
            line: None,
            date: date.map(String::from),
            vehicle: vehicle.map(String::from),
        },
        limits: Some(f.limits.clone()),
        params: NightlyParams::default(),
    }
}

/// Every file's bytes under `dir`; `summary.json` without `timings_s` and
/// `peak_rss_mb`, what the run cost, which differs from run to run (both
/// must be there: the time of every stage, the process's peak memory).
fn files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().is_some_and(|n| n == "summary.json") {
                let mut s: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
                let o = s.as_object_mut().unwrap();
                let t = o.remove("timings_s").expect("timings_s in the summary");
                for stage in [
                    "read", "mask", "estimate", "blend", "align", "fuse", "grade", "trend", "write",
                ] {
                    assert!(t[stage].as_f64().is_some_and(|v| v >= 0.0), "{stage}: {t}");
                }
                let rss = o.remove("peak_rss_mb").expect("peak_rss_mb in the summary");
                assert!(rss.as_f64().is_some_and(|v| v > 0.0), "peak_rss_mb {rss}");
                out.insert(p.strip_prefix(dir).unwrap().to_path_buf(), s.to_string().into_bytes());
            } else {
                out.insert(p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

fn csv_rows(path: &Path) -> Vec<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let head: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| head.iter().cloned().zip(l.split(',').map(String::from)).collect())
        .collect()
}

/// D1 RMS error of a fused I_vl / I_ll profile against the truth over
/// 150..1450 m of true chainage; `true_x(u)` maps the profile's chainage to
/// the true one.
fn d1_errors(est: &Path, truth: &Track, true_x: impl Fn(f64) -> f64) -> [f64; 2] {
    let mut t = Table::read(est, None, &[]).unwrap();
    let x = t.take("x").unwrap();
    let ll = t.take("I_ll").unwrap();
    let vl = t.take("I_vl").unwrap();
    let dx = x[1] - x[0];
    let keep: Vec<usize> = (0..x.len())
        .filter(|&i| (150.0..1450.0).contains(&true_x(x[i])) && ll[i].is_finite())
        .collect();
    assert!(keep.len() > 4000, "too little overlap: {}", keep.len());
    let mut out = [0.0; 2];
    for (k, (est, ch)) in [(&ll, 0usize), (&vl, 2usize)].into_iter().enumerate() {
        let e: Vec<f64> = keep.iter().map(|&i| est[i]).collect();
        let tr: Vec<f64> = keep.iter().map(|&i| truth.at(true_x(x[i]))[ch]).collect();
        let (eb, tb) = (en_band(&e, dx, Band::D1), en_band(&tr, dx, Band::D1));
        let m = eb.len();
        // leave the filter's ends out
        let s: f64 = (200..m - 200).map(|i| (eb[i] - tb[i]).powi(2)).sum();
        out[k] = (s / (m - 400) as f64).sqrt();
    }
    out
}

#[test]
fn nightly_end_to_end() {
    let f = build();
    let out = f.root.join("out");
    let briefs = run_nightly(&config(&f, &out, None, None), &CpuBackend, &NoProgress).unwrap();
    assert_eq!(briefs.len(), 2);
    assert_eq!(briefs.iter().map(|b| b.runs_used).collect::<Vec<_>>(), [4, 3]);
    for (n, date) in NIGHTS.iter().enumerate() {
        let night = out.join(date);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(night.join("summary.json")).unwrap()).unwrap();
        // the corrupt file is listed with a reason, on the night it belongs to
        let failed = summary["runs_failed"].as_array().unwrap();
        assert_eq!(failed.len(), 1, "{failed:?}");
        if n == 0 {
            assert!(failed[0]["path"].as_str().unwrap().ends_with("junk.parquet"));
            assert!(failed[0]["reason"].as_str().unwrap().contains("Parquet"), "{failed:?}");
            // the stopping run: every sample below 5 m/s is masked as low speed
            let l2 = summary["runs_used"]
                .as_array()
                .unwrap()
                .iter()
                .find(|u| u["line"] == "l2")
                .unwrap();
            assert_eq!(l2["masked"]["low_speed"].as_u64().unwrap(), f.slow_samples as u64);
            assert!(
                summary["lines"]["l2"]["median_se_mm"]["I_vl"].is_null(),
                "one pass has no standard error"
            );
        } else {
            assert!(failed[0]["path"].as_str().unwrap().contains("vehicle=v8"));
            assert!(failed[0]["reason"].as_str().unwrap().contains("mass"), "{failed:?}");
        }
        let used = summary["runs_used"].as_array().unwrap();
        let plans = &PLANS[n];
        // graded and masked: every run's distance is accounted for (1500 m
        // as its odometry reports it), the night's totals add its runs up
        assert_eq!(summary["status"], "graded");
        assert!(summary["nothing_graded"].is_null());
        let g = &summary["graded"];
        assert_eq!(g["runs"].as_u64().unwrap() as usize, briefs[n].runs_used);
        assert_eq!(g["samples"].as_u64().unwrap() as usize, briefs[n].coverage.samples);
        for (u, p) in used.iter().filter(|u| u["line"] == LINE).zip(plans) {
            let run_m = u["estimated_m"].as_f64().unwrap() + u["masked_m"].as_f64().unwrap();
            let want = 1500.0 * (1.0 + p.scale);
            assert!(
                (run_m / want - 1.0).abs() < 0.01,
                "{}: {run_m} m run, planted {want}",
                p.vehicle
            );
        }
        let sum = |k: &str| used.iter().map(|u| u[k].as_f64().unwrap()).sum::<f64>();
        assert!((g["estimated_pass_m"].as_f64().unwrap() - sum("estimated_m")).abs() < 1e-6);
        assert!((g["masked_pass_m"].as_f64().unwrap() - sum("masked_m")).abs() < 1e-6);
        let masked: u64 = used.iter().map(|u| u["masked"]["masked"].as_u64().unwrap()).sum();
        assert_eq!(g["masked_samples"].as_u64().unwrap(), masked);
        // grading: 200 m segments over the covered stretch of each line
        let l1 = &summary["lines"][LINE]["graded"];
        let graded_m = l1["graded_m"].as_f64().unwrap();
        let segments = l1["segments_graded"].as_f64().unwrap();
        assert!(
            graded_m <= 200.0 * segments && graded_m > 200.0 * (segments - 1.0),
            "{l1}"
        );
        assert!(
            graded_m >= 1000.0 && graded_m <= l1["covered_m"].as_f64().unwrap() + 200.0,
            "{l1}"
        );
        assert_eq!(briefs[n].lines_graded, briefs[n].lines);
        if n == 0 {
            // the stopping run's slow samples are masked, and so is their distance
            let l2 = &summary["lines"]["l2"]["graded"];
            assert!(l2["masked_samples"].as_u64().unwrap() >= f.slow_samples as u64);
            assert!(l2["masked_pass_m"].as_f64().unwrap() > 0.0);
        }
        // positioning: each correction is the run's planted error relative
        // to the fleet mean, evaluated at the pivot
        let pivot = used[0]["correction"]["pivot_m"].as_f64().unwrap();
        let err_at = |p: &Plan, x: f64| p.reported(x) - x;
        let mean_err = plans.iter().map(|p| err_at(p, pivot)).sum::<f64>() / 3.0;
        for (u, p) in used.iter().zip(plans) {
            assert_eq!(u["vehicle"], p.vehicle);
            let got = u["correction"]["offset_m"].as_f64().unwrap();
            let want = mean_err - err_at(p, pivot);
            assert!(
                (got - want).abs() < 0.5,
                "{date} {}: offset {got:.2}, planted {want:.2}",
                p.vehicle
            );
            let scale = u["correction"]["scale"].as_f64().unwrap();
            let mean_scale = plans.iter().map(|q| q.scale).sum::<f64>() / 3.0;
            assert!(
                (scale - (mean_scale - p.scale)).abs() < 1e-3,
                "{}: scale {scale}",
                p.vehicle
            );
            println!(
                "{date} {}: offset {got:.2} m (planted {want:.2}), scale {scale:.5}",
                p.vehicle
            );
            let sat = u["masked"]["saturated"].as_u64().unwrap();
            if n == 1 && p.vehicle == "v3" {
                // 10 clipped samples and a 1 s guard (20 samples) each side
                assert_eq!(sat, (CLIP_LEN + 40) as u64);
            } else {
                assert_eq!(sat, 0);
            }
        }
        // defects at the planted chainages, as the fleet's mean positioning
        // reports them
        let mean_rep = |x: f64| plans.iter().map(|p| p.reported(x)).sum::<f64>() / 3.0;
        let rows = csv_rows(&night.join("defects.csv"));
        let find = |param: &str, at: f64| {
            rows.iter()
                .filter(|r| r["line"] == LINE && r["parameter"] == param)
                .min_by(|a, b| {
                    let d = |r: &BTreeMap<String, String>| (r["peak_m"].parse::<f64>().unwrap() - at).abs();
                    d(a).total_cmp(&d(b))
                })
                .cloned()
                .unwrap_or_else(|| panic!("{date}: no {param} defect: {rows:?}"))
        };
        let dip = find("longitudinal_level_left", mean_rep(DIP_M));
        let kink = find("alignment_left", mean_rep(KINK_M));
        for (d, at) in [(&dip, mean_rep(DIP_M)), (&kink, mean_rep(KINK_M))] {
            let peak: f64 = d["peak_m"].parse().unwrap();
            println!(
                "{date}: {} peak {peak:.2} m ({} mm), planted at {at:.2} m",
                d["parameter"], d["peak_mm"]
            );
            assert!(
                (peak - at).abs() < 3.0,
                "{date}: {} at {peak}, planted {at}",
                d["parameter"]
            );
            assert_eq!(d["passes"], "3");
        }
        assert!(dip["peak_mm"].parse::<f64>().unwrap() < 0.0, "a dip goes down");
        assert!(kink["peak_mm"].parse::<f64>().unwrap() > 0.0, "the kink goes left");
        if n == 0 {
            assert_eq!(dip["status"], "new");
            assert_eq!(dip["first_seen"], NIGHTS[0]);
        } else {
            // the dip deepened from 20 to 32 mm: growing, first seen on night 1
            assert_eq!(dip["status"], "growing", "{dip:?}");
            assert_eq!(dip["first_seen"], NIGHTS[0]);
            assert_eq!(kink["status"], "persisting", "{kink:?}");
            assert_eq!(summary["trend"]["previous_night"], NIGHTS[0]);
        }
        // geometry: 0.01 degree of longitude on the equator is R pi / 18000 m
        let gj: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(night.join("defects.geojson")).unwrap()).unwrap();
        let feat = gj["features"]
            .as_array()
            .unwrap()
            .iter()
            .find(|ft| {
                ft["properties"]["parameter"] == "longitudinal_level_left"
                    && (ft["properties"]["peak_m"].as_f64().unwrap() - dip["peak_m"].parse::<f64>().unwrap()).abs()
                        < 0.01
            })
            .unwrap();
        let lon = feat["geometry"]["coordinates"][0].as_f64().unwrap();
        let peak: f64 = feat["properties"]["peak_m"].as_f64().unwrap();
        let metres_per_degree = 6_371_008.8 * std::f64::consts::PI / 180.0;
        assert!((lon - (10.0 + peak / metres_per_degree)).abs() < 1e-9, "{lon}");
        assert!(
            std::fs::read_to_string(night.join("report.html"))
                .unwrap()
                .contains("junk.parquet")
                == (n == 0)
        );
        // trend of the segment holding the dip: none on night 1; on night 2
        // the SD grew (the dip deepened) and, over two nights one day apart,
        // the rate is that change per day
        let sp = night.join("segments.parquet");
        let t = read_mixed(&sp).unwrap();
        let (line, start) = (text(&t, &sp, "line").unwrap(), num(&t, &sp, "start_m").unwrap());
        let i = (0..line.len())
            .find(|&i| line[i] == LINE && start[i] <= DIP_M && DIP_M < start[i] + 200.0)
            .unwrap();
        assert_eq!(start[i], 600.0, "segments keep 200 m borders");
        let d = num(&t, &sp, "d_sd_longitudinal_level").unwrap()[i];
        let rate = num(&t, &sp, "rate_longitudinal_level").unwrap()[i];
        let nights = num(&t, &sp, "nights").unwrap()[i];
        if n == 0 {
            assert!(d.is_nan() && rate.is_nan() && nights == 1.0);
        } else {
            assert!(d > 0.3, "SD change {d}");
            assert!((rate - d).abs() < 1e-12, "rate {rate} vs change {d} over one day");
            assert_eq!(nights, 2.0);
        }
    }
    // fused against single passes, night 1, D1 against the truth
    let fused_true_x = |plans: &[Plan; 3]| {
        let mo = plans.iter().map(|p| p.offset_m).sum::<f64>() / 3.0;
        let ms = plans.iter().map(|p| p.scale).sum::<f64>() / 3.0;
        move |u: f64| START_M + (u - START_M - mo) / (1.0 + ms)
    };
    let est = |o: &Path| o.join(NIGHTS[0]).join("estimates").join(format!("{LINE}.parquet"));
    let fused = d1_errors(&est(&out), &f.tracks[0], fused_true_x(&PLANS[0]));
    let mut single = Vec::new();
    for p in &PLANS[0] {
        let o = f.root.join(format!("out-{}", p.vehicle));
        run_nightly(
            &config(&f, &o, Some(p.vehicle), Some(NIGHTS[0])),
            &CpuBackend,
            &NoProgress,
        )
        .unwrap();
        let p = *p;
        single.push(d1_errors(&est(&o), &f.tracks[0], move |u| {
            START_M + (u - START_M - p.offset_m) / (1.0 + p.scale)
        }));
    }
    println!("D1 RMS error I_ll, I_vl: fused {fused:?}, single passes {single:?}");
    for k in 0..2 {
        let best = single.iter().map(|s| s[k]).fold(f64::INFINITY, f64::min);
        assert!(
            fused[k] < best,
            "channel {k}: fused {} not below the best single pass {best}",
            fused[k]
        );
    }
    // rerunning gives the same bytes
    let before = files(&out);
    run_nightly(&config(&f, &out, None, None), &CpuBackend, &NoProgress).unwrap();
    let after = files(&out);
    assert_eq!(before.keys().collect::<Vec<_>>(), after.keys().collect::<Vec<_>>());
    for (k, v) in &before {
        assert!(after[k] == *v, "{} changed on rerun", k.display());
    }
    // one model file as the bank gives the same night as the two-cell bank
    // of that model (blending a model with itself changes nothing)
    let one = f.root.join("out-one-model");
    let mut c = config(&f, &one, None, Some(NIGHTS[0]));
    c.bank = f.bank.join("slow.json");
    run_nightly(&c, &CpuBackend, &NoProgress).unwrap();
    let read = |o: &Path| std::fs::read_to_string(o.join(NIGHTS[0]).join("defects.csv")).unwrap();
    assert_eq!(read(&one), read(&out));
    let tp = fleetgeom::nightly::nightly_throughput(&config(&f, &f.root.join("out-bench"), None, None), &CpuBackend)
        .unwrap();
    assert_eq!((tp.nights, tp.runs), (2, 7));
    println!("throughput: {tp:?}");
    // the command line writes the same bytes as the library
    let cli_out = f.root.join("out-cli");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args(["nightly", "--quiet", "--device", "cpu", "--fleet"])
        .arg(&f.fleet)
        .arg("--bank")
        .arg(&f.bank)
        .arg("--out")
        .arg(&cli_out)
        .arg("--limits")
        .arg(&f.limits)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let stdout = String::from_utf8_lossy(&status.stdout);
    assert!(stdout.contains("2026-03-01: 4 runs used, 1 files not used"), "{stdout}");
    // each night says how much was graded and how much was masked
    for line in stdout.lines() {
        assert!(
            line.contains(" km graded in ") && line.contains(" % of samples masked, "),
            "{line}"
        );
    }
    assert!(String::from_utf8_lossy(&status.stderr).contains("junk.parquet"));
    assert!(files(&cli_out) == before, "CLI output differs from the library's");
}

/// What must not happen: two runs writing into one output folder, a folder
/// of someone else's replaced, and a night that graded nothing reading as
/// an all-clear.
#[test]
fn nightly_refuses_what_it_cannot_do_safely() {
    use fleetgeom::data::outputs::{lock_folder, OutputError};
    use fleetgeom::nightly::NightlyError;
    let f = build();
    // another run holds the output folder: refused at once, its temporary
    // folder left alone, by the library and by the command line
    let out = f.root.join("out-locked");
    let held = lock_folder(&out).unwrap();
    let running = out.join(format!(".tmp-{}-999999", NIGHTS[0]));
    std::fs::create_dir_all(running.join("estimates")).unwrap();
    let e = run_nightly(&config(&f, &out, None, None), &CpuBackend, &NoProgress).unwrap_err();
    assert!(matches!(e, NightlyError::Output(OutputError::Locked { .. })), "{e}");
    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args(["nightly", "--quiet", "--device", "cpu", "--fleet"])
        .arg(&f.fleet)
        .arg("--bank")
        .arg(&f.bank)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&cli.stderr);
    assert_eq!(cli.status.code(), Some(1), "{err}");
    assert!(
        err.contains("another fleetgeom run") && err.trim().lines().count() == 1,
        "{err}"
    );
    assert!(
        running.join("estimates").is_dir(),
        "a running night's folder was removed"
    );
    drop(held);
    // once the lock is free the stale folder is cleaned up and the job runs
    run_nightly(&config(&f, &out, None, Some(NIGHTS[0])), &CpuBackend, &NoProgress).unwrap();
    assert!(!running.exists());
    assert!(out.join(NIGHTS[0]).join("summary.json").is_file());

    // a folder named like a night that is not one of ours
    let theirs = f.root.join("out-theirs");
    std::fs::create_dir_all(theirs.join(NIGHTS[1])).unwrap();
    std::fs::write(theirs.join(NIGHTS[1]).join("thesis.pdf"), "precious").unwrap();
    let e = run_nightly(&config(&f, &theirs, None, None), &CpuBackend, &NoProgress).unwrap_err();
    assert!(matches!(e, NightlyError::Output(OutputError::NotOurs { .. })), "{e}");
    assert_eq!(
        std::fs::read_to_string(theirs.join(NIGHTS[1]).join("thesis.pdf")).unwrap(),
        "precious"
    );
    assert!(!theirs.join(NIGHTS[0]).exists(), "refused before any night was written");

    // every sample masked (a speed floor above every run's speed): the night
    // is written, says it graded nothing, and the call fails naming why
    let masked = f.root.join("out-masked");
    let mut c = config(&f, &masked, None, Some(NIGHTS[1]));
    c.params.min_speed_mps = 100.0;
    let e = run_nightly(&c, &CpuBackend, &NoProgress).unwrap_err();
    let NightlyError::NothingGraded { nights } = &e else {
        panic!("not NothingGraded: {e}");
    };
    assert_eq!(nights.len(), 1);
    assert_eq!(nights[0].runs_used, 3);
    assert_eq!(nights[0].coverage.masked_samples, nights[0].coverage.samples);
    let line = e.to_string();
    assert!(
        line.starts_with(&format!("{}: nothing graded: all 3 runs were masked", NIGHTS[1]))
            && line.contains("below the speed floor")
            && line.lines().count() == 1,
        "{line}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(masked.join(NIGHTS[1]).join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["status"], "nothing_graded");
    assert_eq!(summary["graded"]["graded_m"], 0.0);
    assert_eq!(summary["graded"]["masked_share"], 1.0);
    assert!(summary["defect_counts"].is_null(), "zero defects would read as none");
    // the masked distance is the runs' length: 1500 m each, as reported
    let masked_m = summary["graded"]["masked_pass_m"].as_f64().unwrap();
    let planted: f64 = PLANS[1].iter().map(|p| 1500.0 * (1.0 + p.scale)).sum();
    assert!((masked_m / planted - 1.0).abs() < 0.01, "{masked_m} vs {planted}");

    // no usable file at all (only the corrupt one): nothing graded too
    let none = f.root.join("out-none");
    let e = run_nightly(
        &config(&f, &none, Some("v9"), Some(NIGHTS[0])),
        &CpuBackend,
        &NoProgress,
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("nothing graded: none of the 1 files could be used"),
        "{e}"
    );
    // and the command line exits 1 with one line
    let cli = std::process::Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args(["nightly", "--quiet", "--device", "cpu", "--vehicle", "v9", "--fleet"])
        .arg(&f.fleet)
        .arg("--bank")
        .arg(&f.bank)
        .arg("--out")
        .arg(f.root.join("out-none-cli"))
        .output()
        .unwrap();
    assert_eq!(cli.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&cli.stderr).contains("nothing graded"));
    // the night is still listed, loudly, on stdout
    let stdout = String::from_utf8_lossy(&cli.stdout);
    assert!(
        stdout.starts_with(&format!("{}: 0 runs used", NIGHTS[0])) && stdout.contains("NOTHING GRADED"),
        "{stdout}"
    );

    // a recording whose track would name a fused profile outside the
    // night's folder is not used, and nothing is written there
    let escaping = f.root.join("fleet-escaping");
    let scan = fleetgeom::data::scan_fleet(&f.fleet, &FleetFilter::default()).unwrap();
    let mut rec = fleetgeom::data::read_recording(&scan.entries[0].path, fleetgeom::data::Projection::All).unwrap();
    rec.meta.track = Some("../../escaped".into());
    write_to_fleet(&escaping, &rec).unwrap();
    let mut c = config(&f, &f.root.join("out-escaping"), None, None);
    c.fleet = escaping;
    let e = run_nightly(&c, &CpuBackend, &NoProgress).unwrap_err();
    let NightlyError::NothingGraded { nights } = &e else {
        panic!("not NothingGraded: {e}");
    };
    assert!(
        nights[0].failures[0]
            .reason
            .contains("metadata track `../../escaped` may not start with a dot"),
        "{:?}",
        nights[0].failures
    );
    assert!(!f.root.join("escaped.parquet").exists());
}

/// Ids from a scenario become path parts; folders that are not ours are
/// never written into. Both checked before any work.
#[test]
fn simulate_and_demo_refuse_unsafe_paths() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let bin = |args: &[&std::ffi::OsStr]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
            .arg("--quiet")
            .args(args)
            .output()
            .unwrap()
    };
    let sc = root.join("evil.toml");
    std::fs::write(
        &sc,
        "name = \"evil\"\n[[line]]\nid = \"l1\"\nlength_m = 700.0\nspectrum = \"erri-low\"\nseed = 3\n\
         [[vehicle]]\nid = \"v1\"\npreset = \"e2\"\n\
         [[run]]\nline = \"l1\"\nvehicle = \"v1\"\ndate = \"2026-12-01\"\nrun_id = \"../../../../pwn\"\nspeed_mps = 30.0\n",
    )
    .unwrap();
    let out = root.join("a/b/c/fleet");
    let r = bin(&[
        "simulate".as_ref(),
        "--scenario".as_ref(),
        sc.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(
        err.contains("evil.toml") && err.contains("run_id `../../../../pwn`") && err.trim().lines().count() == 1,
        "{err}"
    );
    assert!(!root.join("a").exists(), "nothing written");
    // a scenario that is fine, into someone's folder: refused, left as it was
    std::fs::write(
        &sc,
        std::fs::read_to_string(&sc).unwrap().replace("../../../../pwn", "r1"),
    )
    .unwrap();
    let theirs = root.join("theirs");
    std::fs::create_dir_all(&theirs).unwrap();
    std::fs::write(theirs.join("thesis.pdf"), "precious").unwrap();
    let r = bin(&[
        "simulate".as_ref(),
        "--scenario".as_ref(),
        sc.as_os_str(),
        "--out".as_ref(),
        theirs.as_os_str(),
    ]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("_scenario.json"), "{err}");
    assert_eq!(std::fs::read_dir(&theirs).unwrap().count(), 1);
    // the demo into the same folder, and into one holding a `fleet` of someone else's
    let r = bin(&[
        "demo".as_ref(),
        "--device".as_ref(),
        "cpu".as_ref(),
        "--out".as_ref(),
        theirs.as_os_str(),
    ]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("demo.json"), "{err}");
    let fleet_of_theirs = root.join("demo-theirs");
    std::fs::create_dir_all(fleet_of_theirs.join("fleet")).unwrap();
    std::fs::write(fleet_of_theirs.join("fleet/data.csv"), "precious").unwrap();
    let r = bin(&[
        "demo".as_ref(),
        "--device".as_ref(),
        "cpu".as_ref(),
        "--out".as_ref(),
        fleet_of_theirs.as_os_str(),
    ]);
    assert_eq!(r.status.code(), Some(1));
    assert_eq!(
        std::fs::read_to_string(fleet_of_theirs.join("fleet/data.csv")).unwrap(),
        "precious"
    );
    assert_eq!(std::fs::read_dir(&theirs).unwrap().count(), 1);
}
