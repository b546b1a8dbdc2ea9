//! The nightly job on ingested runs (issue #33): the demo's scenario is
//! simulated, written in its raw form (a drifting logger clock, sensors
//! mounted up to 3 degrees off, single-frequency GNSS with a wandering
//! bias, a 350 m tunnel, an odometer 1.5 % long), ingested, and assessed
//! with the demo's bank beside the same runs handed in as the simulator
//! wrote them. The fused profiles' D1 errors against the true track are
//! compared per line and channel: the ingested runs must be within 1.10x of
//! the ideal recordings. The positions, clock and mounting are all
//! estimated, so this scores everything `ingest` does at once.

use fleetgeom::data::read_track;
use fleetgeom::nightly::demo::{d1_errors, demo_scenario};
use std::path::Path;
use std::process::Command;

fn run(dir: &Path, args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .current_dir(dir)
        .arg("--quiet")
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn ingested_runs_assess_within_a_tenth_of_the_ideal_recordings() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let scenario = demo_scenario();
    let s = scenario.to_str().unwrap();
    run(root, &["simulate", "--scenario", s, "--out", "fleet", "--raw", "raw"]);
    run(root, &["bank", "build", "--scenario", s, "--out", "bank"]);
    run(
        root,
        &[
            "ingest",
            "--network",
            "raw/network.geojson",
            "--raw",
            "raw",
            "--out",
            "ingested",
        ],
    );
    for (fleet, out) in [("fleet", "ideal"), ("ingested", "ingest")] {
        run(root, &["nightly", "--fleet", fleet, "--bank", "bank", "--out", out]);
    }
    let last = "2026-12-03";
    let mut worst: f64 = 0.0;
    for line in ["north", "south"] {
        let truth = read_track(&root.join(format!("fleet/_tracks/{line}_{last}.parquet"))).unwrap();
        let est = |out: &str| root.join(format!("{out}/{last}/estimates/{line}.parquet"));
        let (ideal, _) = d1_errors(&est("ideal"), &truth);
        let (ingested, _) = d1_errors(&est("ingest"), &truth);
        let (ideal, ingested) = (ideal.unwrap(), ingested.unwrap());
        for ((o, a), (_, b)) in ideal.iter().zip(ingested.iter()) {
            let ratio = b / a;
            eprintln!(
                "{line} {}: D1 RMS error {a:.3} mm ideal, {b:.3} mm ingested ({ratio:.3}x)",
                o.symbol()
            );
            worst = worst.max(ratio);
        }
    }
    assert!(
        worst <= 1.10,
        "ingested runs' D1 error up to {worst:.3}x the ideal recordings'"
    );
}
