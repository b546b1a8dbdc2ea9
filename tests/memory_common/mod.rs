//! What the memory tests share: a simulated track and run, a one-model
//! bank, a long recording made cheaply from a short one, and the kernel's
//! peak resident memory of the child processes.

#![allow(dead_code)] // each test file uses its own part

use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{Recording, Track};
use fleetgeom::ident::{fit, FitConfig};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{synthesize, Spectrum, SynthConfig};
use std::path::{Path, PathBuf};

pub const DATE: &str = "2026-05-04";

pub fn track(seed: u64, length_m: f64) -> Track {
    let mut cfg = SynthConfig::new(Spectrum::Fra6, length_m, seed);
    cfg.wavelength_max_m = 100.0;
    let mut t = synthesize(&cfg).unwrap();
    // faded in: the simulator starts from equilibrium on level track
    for c in [&mut t.lat_left, &mut t.lat_right, &mut t.vert_left, &mut t.vert_right] {
        for (i, v) in c.iter_mut().enumerate() {
            *v *= 0.5 * ((i as f64 * t.dx - 60.0) / 40.0).clamp(0.0, 1.0);
        }
    }
    t
}

pub fn run(t: &Track, length_m: f64, rate_hz: f64, seed: u64) -> Recording {
    let veh = fleetgeom::vehicle::preset("e2").unwrap();
    let rc = RunConfig {
        speed_mps: Some(25.0),
        start_m: 50.0,
        length_m,
        sample_rate_hz: rate_hz,
        noise_ug_rthz: 30.0,
        seed,
        vehicle_id: "v".into(),
        line: "l".into(),
        date: DATE.into(),
        run_id: format!("run-{seed}"),
        ..RunConfig::default()
    };
    simulate(t, &veh, &rc).unwrap()
}

/// A one-model bank fitted on its own calibration track.
pub fn bank(dir: &Path) -> PathBuf {
    let cal = run(&track(99, 1700.0), 1500.0, 20.0, 1);
    // the thesis structure (ARX 10/10/1, reversed) at 20 Hz, stabilised
    let cfg = FitConfig {
        reverse: true,
        rate_hz: Some(20.0),
        stabilise: true,
        ..FitConfig::default()
    };
    let model = fit(&[("cal".into(), cal)], &cfg, &CpuBackend).unwrap();
    let path = dir.join("model.json");
    model.save(&path).unwrap();
    path
}

/// `rec` repeated end to end to `rows` rows, without its truth: time runs
/// on at the sample rate and each copy's chainage continues where the last
/// one ended, so the result reads as one long run over a track that
/// repeats (a recording of 10^7 rows without simulating 5,000 km).
pub fn tiled(rec: &Recording, rows: usize) -> Recording {
    let n = rec.len();
    let dt = 1.0 / rec.meta.sample_rate_hz;
    // each copy starts one step beyond the end of the one before
    let period = |x: &[f64]| x[n - 1] - x[0] + (x[n - 1] - x[n - 2]);
    let tile = |x: &[f64], p: f64| -> Vec<f64> { (0..rows).map(|k| x[k % n] + p * (k / n) as f64).collect() };
    let repeat = |x: &[f64]| -> Vec<f64> { (0..rows).map(|k| x[k % n]).collect() };
    Recording {
        meta: rec.meta.clone(),
        t: (0..rows).map(|k| rec.t[0] + k as f64 * dt).collect(),
        x: tile(&rec.x, period(&rec.x)),
        x_reported: rec.x_reported.as_deref().map(|x| tile(x, period(&rec.x))),
        speed: repeat(&rec.speed),
        acc: rec.acc.iter().map(|(k, v)| (k.clone(), repeat(v))).collect(),
        truth: None,
    }
}

/// Largest peak resident memory of the children waited for so far, MB.
pub fn children_peak_mb() -> f64 {
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `u` is a valid rusage to fill; RUSAGE_CHILDREN is a valid who
    let rc = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut u) };
    assert_eq!(rc, 0, "getrusage failed");
    u.ru_maxrss as f64 * 1024.0 / 1e6
}

/// The binary to measure: `FLEETGEOM_MEMORY_TEST_BIN`, else this build's.
pub fn binary() -> PathBuf {
    std::env::var_os("FLEETGEOM_MEMORY_TEST_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_fleetgeom")))
}
