//! Folder walks see each recording once (issue 32): a fleet holding
//! symbolic links that loop (`up -> ..`, `line=west -> <fleet root>`) or
//! lead out of it gives every command its real recordings once, and each
//! link is listed once as skipped. The probe found `estimate` writing 5,166
//! files for 6 recordings through such links, and `nightly` and `bank
//! refit` printing 5,160 `skipped` lines.

#![cfg(unix)]

use std::os::unix::fs::symlink;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .env_remove("FLEETGEOM_LOG")
        .current_dir(dir)
        .args(args)
        .output()
        .unwrap()
}

fn must(dir: &Path, args: &[&str]) -> Output {
    let out = bin(dir, args);
    assert!(
        out.status.success(),
        "{args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Every regular file below `dir` (links not followed).
fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let t = e.file_type().unwrap();
            if t.is_dir() {
                stack.push(e.path());
            } else if t.is_file() {
                out.push(e.path());
            }
        }
    }
    out.sort();
    out
}

/// Two recordings in a fleet, a model, and the links of the probe.
fn fixture(d: &Path) -> PathBuf {
    must(
        d,
        &[
            "track",
            "synth",
            "--spectrum",
            "fra6",
            "--length",
            "700",
            "--seed",
            "3",
            "--out",
            "track.parquet",
        ],
    );
    must(
        d,
        &[
            "simulate",
            "--track",
            "track.parquet",
            "--vehicle",
            "e2",
            "--rate",
            "50",
            "--out",
            "rec.parquet",
        ],
    );
    must(d, &["fit", "--data", "rec.parquet", "--out", "model.json"]);
    let fleet = d.join("fleet");
    for v in ["a", "b"] {
        let run = fleet.join(format!("line=west/date=2026-12-01/vehicle={v}"));
        std::fs::create_dir_all(&run).unwrap();
        std::fs::copy(d.join("rec.parquet"), run.join("run.parquet")).unwrap();
    }
    let vehicle_a = fleet.join("line=west/date=2026-12-01/vehicle=a");
    symlink("..", vehicle_a.join("up")).unwrap();
    symlink(&fleet, fleet.join("line=loop")).unwrap();
    symlink(d.join("rec.parquet"), vehicle_a.join("outside.parquet")).unwrap();
    fleet
}

const LINKS: [&str; 3] = [
    "line=loop",
    "line=west/date=2026-12-01/vehicle=a/outside.parquet",
    "line=west/date=2026-12-01/vehicle=a/up",
];

/// Each link of the fixture is named on exactly one `skipped` line.
fn each_link_skipped_once(stderr: &str) {
    let skipped: Vec<&str> = stderr.lines().filter(|l| l.starts_with("skipped ")).collect();
    for link in LINKS {
        let n = skipped.iter().filter(|l| l.contains(&format!("{link}:"))).count();
        assert_eq!(n, 1, "{link} named {n} times:\n{stderr}");
    }
    assert_eq!(skipped.len(), LINKS.len(), "{stderr}");
}

#[test]
fn estimate_reads_each_recording_once_and_lists_each_link() {
    let d = tempfile::tempdir().unwrap();
    fixture(d.path());
    let out = must(
        d.path(),
        &[
            "estimate",
            "--model",
            "model.json",
            "--data",
            "fleet",
            "--out",
            "est",
            "--device",
            "cpu",
        ],
    );
    each_link_skipped_once(&String::from_utf8_lossy(&out.stderr));
    let written: Vec<PathBuf> = files(&d.path().join("est"))
        .into_iter()
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect();
    let est = d.path().join("est");
    assert_eq!(
        written,
        [
            est.join("line=west/date=2026-12-01/vehicle=a/run.parquet"),
            est.join("line=west/date=2026-12-01/vehicle=b/run.parquet"),
        ]
    );
}

#[test]
fn nightly_lists_each_link_once() {
    let d = tempfile::tempdir().unwrap();
    fixture(d.path());
    let out = bin(
        d.path(),
        &[
            "nightly",
            "--fleet",
            "fleet",
            "--bank",
            "model.json",
            "--out",
            "nights",
            "--device",
            "cpu",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    each_link_skipped_once(&stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("2 runs used"), "{stdout}\n{stderr}");
}

#[test]
fn a_file_named_twice_is_read_once() {
    let d = tempfile::tempdir().unwrap();
    fixture(d.path());
    let out = must(
        d.path(),
        &[
            "estimate",
            "--model",
            "model.json",
            "--data",
            "fleet/line=west",
            "fleet/line=west/date=2026-12-01/vehicle=b/run.parquet",
            "--out",
            "est",
            "--device",
            "cpu",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    let twice: Vec<&str> = stderr.lines().filter(|l| l.contains("named twice")).collect();
    assert_eq!(twice.len(), 1, "{stderr}");
    assert!(twice[0].contains("vehicle=b/run.parquet"), "{stderr}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("2 estimated"));
}
