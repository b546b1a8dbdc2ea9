//! The nightly job with a bank per vehicle type (`nightly --bank` given
//! more than once): each run is estimated by the bank of its recording's
//! vehicle type, a run of a type without a bank is listed as not used, a
//! line of several types is fused per wavelength band, and with one bank
//! every run goes to it as before. The fleet: one line, two e2 cars, one
//! manchester1 and one crh380a; an e2 and a manchester1 bank, each one ARX
//! model fitted on a calibration track, and given band accuracies.

use fleetgeom::batch::NoProgress;
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{write_to_fleet, Recording, Track};
use fleetgeom::ident::{fit, FitConfig};
use fleetgeom::nightly::{run_nightly, run_nightly_banks, NightlyConfig, NightlyError, NightlyParams};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{synthesize, Spectrum, SynthConfig};
use fleetgeom::uncertainty::bank::{d1_bands, BandAccuracy, Bank};
use std::path::{Path, PathBuf};

const LINE: &str = "l1";
const NIGHT: &str = "2026-03-01";

/// Random FRA class 6 track, halved, faded in after 60 m (the simulator
/// starts from equilibrium on level track).
fn track(seed: u64) -> Track {
    let mut cfg = SynthConfig::new(Spectrum::Fra6, 1700.0, seed);
    cfg.wavelength_max_m = 100.0;
    let mut t = synthesize(&cfg).unwrap();
    for c in [&mut t.lat_left, &mut t.lat_right, &mut t.vert_left, &mut t.vert_right] {
        for (i, v) in c.iter_mut().enumerate() {
            let x = i as f64 * t.dx;
            *v *= 0.5 * ((x - 60.0) / 40.0).clamp(0.0, 1.0);
        }
    }
    t
}

fn run(track: &Track, preset: &str, vehicle: &str, speed: f64, seed: u64) -> Recording {
    let veh = fleetgeom::vehicle::preset(preset).unwrap();
    let rc = RunConfig {
        speed_mps: Some(speed),
        start_m: 50.0,
        length_m: 1500.0,
        sample_rate_hz: 20.0,
        noise_ug_rthz: 30.0,
        seed,
        vehicle_id: vehicle.into(),
        line: LINE.into(),
        date: NIGHT.into(),
        run_id: format!("run-{seed}"),
        ..RunConfig::default()
    };
    simulate(track, &veh, &rc).unwrap()
}

/// A one-cell bank in `dir` of a model fitted to `preset`'s calibration
/// run, every band of its cell `rms_mm` off (I_ll, I_vl, I_e alike).
fn bank(dir: &Path, preset: &str, rms_mm: Vec<f64>) {
    let cal = run(&track(99), preset, "cal", 25.0, 1);
    let cfg = FitConfig {
        reverse: true,
        rate_hz: Some(20.0),
        stabilise: true,
        ..FitConfig::default()
    };
    let model = fit(&[("cal".into(), cal)], &cfg, &CpuBackend).unwrap();
    assert_eq!(
        model.vehicle_type.as_deref(),
        Some(preset),
        "a model knows its vehicle type"
    );
    std::fs::create_dir_all(dir).unwrap();
    model.save(&dir.join("model.json")).unwrap();
    let text = r#"{"kind": "grid", "cells": [{"model": "model.json", "mass_kg": [20000, 80000],
        "speed_mps": [5, 40], "nominal_mass_kg": 52000, "nominal_speed_mps": 25}]}"#;
    let mut b = Bank::from_json_str(text).unwrap();
    b.cells[0].band_accuracy = Some(BandAccuracy {
        wavelength_m: d1_bands(),
        rms_mm: ["I_ll", "I_vl", "I_e"]
            .iter()
            .map(|o| (o.to_string(), rms_mm.clone()))
            .collect(),
        validated_m: 1300.0,
    });
    std::fs::write(dir.join("bank.json"), serde_json::to_string_pretty(&b).unwrap()).unwrap();
}

struct Fleet {
    _dir: tempfile::TempDir,
    root: PathBuf,
    fleet: PathBuf,
    e2: PathBuf,
    m1: PathBuf,
}

fn build() -> Fleet {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let fleet = root.join("fleet");
    let t = track(7);
    for (preset, vehicle, speed, seed) in [
        ("e2", "v-e2-a", 22.0, 11),
        ("e2", "v-e2-b", 26.0, 12),
        ("manchester1", "v-m1", 24.0, 13),
        ("crh380a", "v-crh", 25.0, 14),
    ] {
        write_to_fleet(&fleet, &run(&t, preset, vehicle, speed, seed)).unwrap();
    }
    // e2 poor in the long half of D1, manchester1 in the short half
    let half = d1_bands().len() / 2;
    let e2 = root.join("bank-e2");
    bank(
        &e2,
        "e2",
        (0..2 * half).map(|b| if b < half { 1.0 } else { 0.1 }).collect(),
    );
    let m1 = root.join("bank-m1");
    bank(
        &m1,
        "manchester1",
        (0..2 * half).map(|b| if b < half { 0.1 } else { 1.0 }).collect(),
    );
    Fleet {
        _dir: dir,
        root,
        fleet,
        e2,
        m1,
    }
}

fn config(f: &Fleet, bank: &Path, out: &str) -> NightlyConfig {
    NightlyConfig {
        network: None,
        fleet: f.fleet.clone(),
        bank: bank.to_path_buf(),
        out: f.root.join(out),
        filter: Default::default(),
        limits: None,
        params: NightlyParams::default(),
    }
}

fn summary(f: &Fleet, out: &str) -> serde_json::Value {
    let p = f.root.join(out).join(NIGHT).join("summary.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// `(vehicle, model names)` of every run used, by vehicle.
fn runs_used(s: &serde_json::Value) -> Vec<(String, Vec<String>)> {
    let mut v: Vec<(String, Vec<String>)> = s["runs_used"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let models = r["models"].as_object().unwrap().keys().cloned().collect();
            (r["vehicle"].as_str().unwrap().to_string(), models)
        })
        .collect();
    v.sort();
    v
}

/// The summary as text: the lines' notes are in it.
fn notes(s: &serde_json::Value) -> String {
    s.to_string()
}

#[test]
fn runs_go_to_the_bank_of_their_vehicle_type() {
    let f = build();
    // two banks: e2 and manchester1; the crh380a run has none
    let briefs = run_nightly_banks(
        &config(&f, &f.e2, "two"),
        std::slice::from_ref(&f.m1),
        &CpuBackend,
        &NoProgress,
    )
    .unwrap();
    assert_eq!(briefs[0].runs_used, 3);
    assert_eq!(briefs[0].failures.len(), 1, "{:?}", briefs[0].failures);
    let fail = &briefs[0].failures[0];
    assert!(fail.path.to_string_lossy().contains("vehicle=v-crh"), "{fail:?}");
    assert!(
        fail.reason.contains("vehicle type `crh380a` has no bank") && fail.reason.contains("e2, manchester1"),
        "{}",
        fail.reason
    );
    let s = summary(&f, "two");
    let m = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    assert_eq!(
        runs_used(&s),
        vec![
            ("v-e2-a".to_string(), m(&["e2:model.json"])),
            ("v-e2-b".to_string(), m(&["e2:model.json"])),
            ("v-m1".to_string(), m(&["manchester1:model.json"])),
        ]
    );
    assert!(
        notes(&s).contains("passes of 2 vehicle types (e2, manchester1) fused per wavelength band"),
        "{s}"
    );

    // the banks in the other order: the same night, the same bytes
    run_nightly_banks(
        &config(&f, &f.m1, "swapped"),
        std::slice::from_ref(&f.e2),
        &CpuBackend,
        &NoProgress,
    )
    .unwrap();
    let est = |out: &str| {
        std::fs::read(
            f.root
                .join(out)
                .join(NIGHT)
                .join("estimates")
                .join(format!("{LINE}.parquet")),
        )
        .unwrap()
    };
    assert_eq!(est("two"), est("swapped"));

    // one bank serves every run, whatever its type, and is fused per pass as before
    let briefs = run_nightly(&config(&f, &f.e2, "one"), &CpuBackend, &NoProgress).unwrap();
    assert_eq!((briefs[0].runs_used, briefs[0].failures.len()), (4, 0));
    let s = summary(&f, "one");
    assert!(runs_used(&s).iter().all(|(_, m)| m == &["model.json".to_string()]));
    assert!(!notes(&s).contains("vehicle types"), "{s}");
    // and gives the same bytes as through the several-bank entry with no other bank
    run_nightly_banks(&config(&f, &f.e2, "one-b"), &[], &CpuBackend, &NoProgress).unwrap();
    assert_eq!(est("one"), est("one-b"));

    // the same type twice is refused before any work, naming the second bank
    let e = run_nightly_banks(
        &config(&f, &f.e2, "dup"),
        &[f.e2.join("model.json")],
        &CpuBackend,
        &NoProgress,
    )
    .unwrap_err();
    assert!(
        matches!(&e, NightlyError::Bank { path, .. } if path.ends_with("model.json")),
        "{e}"
    );
    assert!(e.to_string().contains("vehicle type `e2` already has a bank"), "{e}");
    assert!(!f.root.join("dup").exists());
}
