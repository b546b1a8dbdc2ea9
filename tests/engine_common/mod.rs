//! A small simulated fleet and a one-model bank for the engine's tests:
//! two lines, two dates, three vehicles, short runs at 20 Hz.

use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{write_to_fleet, Recording, Track};
use fleetgeom::ident::{fit, FitConfig};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{synthesize, Spectrum, SynthConfig};
use std::path::PathBuf;

pub struct Fleet {
    pub _dir: tempfile::TempDir,
    pub root: PathBuf,
    pub fleet: PathBuf,
    /// A bank folder of one cell (bank.json and its model).
    pub bank: PathBuf,
}

/// Random FRA class 6 track, halved, faded in after 60 m (the simulator
/// starts from equilibrium on level track).
fn track(seed: u64, length_m: f64) -> Track {
    let mut cfg = SynthConfig::new(Spectrum::Fra6, length_m, seed);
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

fn run(track: &Track, line: &str, date: &str, vehicle: &str, speed: f64, seed: u64, length_m: f64) -> Recording {
    let veh = fleetgeom::vehicle::preset("e2").unwrap();
    let rc = RunConfig {
        speed_mps: Some(speed),
        start_m: 50.0,
        length_m,
        sample_rate_hz: 20.0,
        noise_ug_rthz: 30.0,
        seed,
        vehicle_id: vehicle.into(),
        line: line.into(),
        date: date.into(),
        run_id: format!("run-{seed}"),
        ..RunConfig::default()
    };
    simulate(track, &veh, &rc).unwrap()
}

/// The fleet: (line, date, vehicle, speed, seed) per run.
pub const RUNS: [(&str, &str, &str, f64, u64); 5] = [
    ("l1", "2026-03-01", "v1", 22.0, 11),
    ("l1", "2026-03-01", "v2", 26.0, 12),
    ("l1", "2026-03-02", "v1", 24.0, 13),
    ("l2", "2026-03-01", "v3", 25.0, 14),
    ("l2", "2026-03-02", "v2", 28.0, 15),
];

pub fn build() -> Fleet {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    let fleet = root.join("fleet");
    let cal = run(&track(99, 900.0), "cal", "2026-01-01", "cal", 25.0, 1, 800.0);
    let cfg = FitConfig {
        reverse: true,
        rate_hz: Some(20.0),
        stabilise: true,
        ..FitConfig::default()
    };
    let model = fit(&[("cal".into(), cal)], &cfg, &CpuBackend).unwrap();
    let bank = root.join("bank");
    std::fs::create_dir_all(&bank).unwrap();
    model.save(&bank.join("m.json")).unwrap();
    std::fs::write(
        bank.join("bank.json"),
        r#"{"kind": "grid", "cells": [
            {"model": "m.json", "mass_kg": [20000, 90000], "speed_mps": [5, 40], "nominal_mass_kg": 52000, "nominal_speed_mps": 25}]}"#,
    )
    .unwrap();
    let t = track(7, 500.0);
    for (line, date, vehicle, speed, seed) in RUNS {
        write_to_fleet(&fleet, &run(&t, line, date, vehicle, speed, seed, 400.0)).unwrap();
    }
    // a sibling that is not a recording: the table must not read it
    std::fs::create_dir_all(fleet.join("tracks")).unwrap();
    fleetgeom::data::write_track(&fleet.join("tracks/t.parquet"), &t).unwrap();
    Fleet {
        _dir: dir,
        root,
        fleet,
        bank,
    }
}
