//! Every command against bad input and dangerous output paths (issue 15):
//! one table of cases, each run on its own copy of a small fixture (a track,
//! recordings with truth, models, a one-cell bank, a simulated fleet and the
//! scenario that made it). Each case asserts the exit code, one error line
//! naming the file, field or value at fault, and that the case's folder is
//! unchanged afterwards: every input byte-identical, no file left behind,
//! nothing renamed aside.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fleetgeom"));
    c.env_remove("FLEETGEOM_LOG");
    c
}

/// Runs the binary in `dir`, panicking with its output when it fails.
fn must(dir: &Path, args: &[&str]) {
    let out = bin().current_dir(dir).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "fixture step {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

const LINES: &str = r#"
name = "tiny"
[[line]]
id = "west"
length_m = 900.0
spectrum = "fra6"
seed = 7
wavelength_max_m = 100.0
[[vehicle]]
id = "E2-7"
preset = "e2"
passengers = 20
"#;

const SCHEDULE: &str = r#"
[schedule]
nights = ["2026-12-01"]
runs_per_night = 1
speed_mps = [20.0, 22.0]
sample_rate_hz = 50.0
seed = 5
"#;

const BANK_TABLE: &str = r#"
[bank]
line = "west"
vehicle = "E2-7"
masses_kg = [52000.0, 58000.0]
speeds_mps = [20.0, 25.0]
length_m = 800.0
sample_rate_hz = 20.0
structure = "fir"
lead = 20
lag = 20
"#;

/// The fixture folder, made once per test process.
fn fixture() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap().keep();
        let d = dir.as_path();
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
                "--seed",
                "2",
                "--speed",
                "25",
                "--out",
                "rec2.parquet",
            ],
        );
        must(d, &["fit", "--data", "rec.parquet", "--out", "model.json"]);
        must(
            d,
            &[
                "fit",
                "--data",
                "rec.parquet",
                "--na",
                "4",
                "--nb",
                "4",
                "--out",
                "m4.json",
            ],
        );
        must(
            d,
            &[
                "fit",
                "--data",
                "rec.parquet",
                "--structure",
                "fir",
                "--lead",
                "5",
                "--lag",
                "5",
                "--out",
                "fir.json",
            ],
        );
        std::fs::create_dir(d.join("bank")).unwrap();
        std::fs::copy(d.join("model.json"), d.join("bank/model.json")).unwrap();
        let bank = serde_json::json!({"kind": "grid", "cells": [{"model": "model.json", "mass_kg": [0.0, 1e6],
            "speed_mps": [0.0, 200.0], "nominal_mass_kg": 52000.0, "nominal_speed_mps": 20.0}]});
        std::fs::write(d.join("bank/bank.json"), bank.to_string()).unwrap();
        std::fs::write(d.join("scen.toml"), format!("{LINES}{SCHEDULE}")).unwrap();
        std::fs::write(d.join("bankscen.toml"), format!("{LINES}{SCHEDULE}{BANK_TABLE}")).unwrap();
        must(
            d,
            &["simulate", "--scenario", "scen.toml", "--out", "fleet", "--raw", "raw"],
        );
        for (a, b) in [("a", "rec.parquet"), ("b", "rec2.parquet")] {
            std::fs::create_dir(d.join(a)).unwrap();
            std::fs::copy(d.join(b), d.join(a).join("run.parquet")).unwrap();
        }
        std::fs::create_dir(d.join("precious")).unwrap();
        std::fs::write(d.join("precious/thesis.txt"), "years of work").unwrap();
        std::fs::write(d.join("notes.txt"), "a user's file").unwrap();
        dir
    })
}

/// Every entry under `dir`: kind, size and a hash of the bytes.
fn listing(dir: &Path) -> BTreeMap<PathBuf, String> {
    use std::hash::{Hash, Hasher};
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            let rel = p.strip_prefix(dir).unwrap().to_path_buf();
            let meta = std::fs::symlink_metadata(&p).unwrap();
            if meta.is_dir() {
                out.insert(rel, "dir".into());
                stack.push(p);
            } else if meta.is_file() {
                let mut h = std::collections::hash_map::DefaultHasher::new();
                std::fs::read(&p).unwrap().hash(&mut h);
                out.insert(rel, format!("file {} {:x}", meta.len(), h.finish()));
            } else {
                out.insert(rel, format!("special {:?}", meta.file_type()));
            }
        }
    }
    out
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let (src, dst) = (e.path(), to.join(e.file_name()));
        if e.file_type().unwrap().is_dir() {
            copy_tree(&src, &dst);
        } else {
            std::fs::copy(&src, &dst).unwrap();
        }
    }
}

/// Rewrites a JSON file in the case folder.
fn edit_json(dir: &Path, file: &str, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join(file);
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(p, v.to_string()).unwrap();
}

/// Rewrites a recording in the case folder through the library.
fn edit_recording(dir: &Path, file: &str, f: impl FnOnce(&mut fleetgeom::data::Recording)) {
    let p = dir.join(file);
    let mut r = fleetgeom::data::read_recording(&p, fleetgeom::data::Projection::All).unwrap();
    f(&mut r);
    std::fs::remove_file(&p).unwrap();
    fleetgeom::data::write_recording(&p, &r).unwrap();
}

fn write(dir: &Path, file: &str, text: &str) {
    std::fs::write(dir.join(file), text).unwrap();
}

type Prep = fn(&Path);

struct Case {
    name: &'static str,
    args: &'static [&'static str],
    prep: Option<Prep>,
    code: i32,
    /// Substrings the error line must hold (the file, field or value at fault).
    says: &'static [&'static str],
}

const fn case(name: &'static str, args: &'static [&'static str], code: i32, says: &'static [&'static str]) -> Case {
    Case {
        name,
        args,
        prep: None,
        code,
        says,
    }
}

const fn prep(mut c: Case, p: Prep) -> Case {
    c.prep = Some(p);
    c
}

fn cases() -> Vec<Case> {
    vec![
        // Data loss: outputs that are inputs, folders that are not ours.
        case(
            "simulate over its track",
            &[
                "simulate",
                "--track",
                "track.parquet",
                "--vehicle",
                "e2",
                "--out",
                "track.parquet",
            ],
            1,
            &["track.parquet", "input"],
        ),
        case(
            "fit over its data",
            &["fit", "--data", "rec.parquet", "--out", "rec.parquet"],
            1,
            &["rec.parquet", "input"],
        ),
        case(
            "fit over data found in a folder",
            &["fit", "--data", "a", "--out", "a/run.parquet"],
            1,
            &["run.parquet", "input"],
        ),
        case(
            "estimate into the data's folder",
            &[
                "estimate",
                "--model",
                "model.json",
                "--data",
                "a/run.parquet",
                "--out",
                "a",
            ],
            1,
            &["run.parquet", "input"],
        ),
        case(
            "estimate: two inputs, one output name",
            &[
                "estimate",
                "--model",
                "model.json",
                "--data",
                "a/run.parquet",
                "b/run.parquet",
                "--out",
                "o",
            ],
            1,
            &["a/run.parquet", "b/run.parquet"],
        ),
        case(
            "validate --json over the data",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--json",
                "rec.parquet",
            ],
            1,
            &["rec.parquet", "input"],
        ),
        case(
            "validate --json over the model",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--json",
                "model.json",
            ],
            1,
            &["model.json", "input"],
        ),
        case(
            "validate --html over the data",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--json",
                "v.json",
                "--html",
                "rec.parquet",
            ],
            1,
            &["rec.parquet", "input"],
        ),
        case(
            "validate --html equal to --json",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--json",
                "v.json",
                "--html",
                "v.json",
            ],
            1,
            &["v.json"],
        ),
        case(
            "uncertainty --json over the nominal",
            &[
                "uncertainty",
                "--nominal",
                "model.json",
                "--variant",
                "m4.json",
                "--json",
                "model.json",
            ],
            1,
            &["model.json", "input"],
        ),
        case(
            "bank refit --out equal to --bank",
            &["bank", "refit", "--fleet", "fleet", "--bank", "bank", "--out", "bank"],
            1,
            &["bank", "input"],
        ),
        case(
            "bank refit --out a folder holding the bank",
            &["bank", "refit", "--fleet", "fleet", "--bank", "bank", "--out", "."],
            1,
            &["input"],
        ),
        case(
            "bank build --out an unrelated folder",
            &["bank", "build", "--scenario", "bankscen.toml", "--out", "precious"],
            1,
            &["precious", "bank.json"],
        ),
        case(
            "bank refit --out an unrelated folder",
            &[
                "bank", "refit", "--fleet", "fleet", "--bank", "bank", "--out", "precious",
            ],
            1,
            &["precious", "bank.json"],
        ),
        case(
            "bank refit --out a file",
            &[
                "bank",
                "refit",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--out",
                "notes.txt",
            ],
            1,
            &["notes.txt", "not a folder"],
        ),
        case(
            "track synth --out a folder",
            &[
                "track",
                "synth",
                "--spectrum",
                "fra6",
                "--length",
                "100",
                "--out",
                "precious",
            ],
            1,
            &["precious", "not a regular file"],
        ),
        prep(
            case(
                "track synth --out a pipe",
                &[
                    "track",
                    "synth",
                    "--spectrum",
                    "fra6",
                    "--length",
                    "100",
                    "--out",
                    "pipe",
                ],
                1,
                &["pipe", "not a regular file"],
            ),
            |d| {
                let ok = Command::new("mkfifo").arg(d.join("pipe")).status().map(|s| s.success());
                assert!(matches!(ok, Ok(true)), "mkfifo");
            },
        ),
        case(
            "simulate --scenario into an unrelated folder",
            &["simulate", "--scenario", "scen.toml", "--out", "precious"],
            1,
            &["precious"],
        ),
        case(
            "simulate --scenario into a folder holding it",
            &["simulate", "--scenario", "scen.toml", "--out", "."],
            1,
            &["scen.toml"],
        ),
        case(
            "nightly --out the fleet",
            &["nightly", "--fleet", "fleet", "--bank", "bank", "--out", "fleet"],
            1,
            &["fleet", "input"],
        ),
        // --bank given more than once: one bank per vehicle type
        case(
            "nightly --bank twice for one vehicle type",
            &[
                "nightly",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--bank",
                "model.json",
                "--out",
                "nights",
            ],
            1,
            &["model.json", "vehicle type `e2` already has a bank"],
        ),
        case(
            "ingest --device gpu",
            &[
                "ingest",
                "--network",
                "net.geojson",
                "--raw",
                "raw",
                "--out",
                "ingested",
                "--device",
                "gpu",
            ],
            2,
            &["--device gpu", "no GPU stage"],
        ),
        case(
            "nightly --network missing",
            &[
                "nightly",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--network",
                "nonet.geojson",
                "--out",
                "nights",
            ],
            1,
            &["nonet.geojson"],
        ),
        case(
            "nightly --network not GeoJSON",
            &[
                "nightly",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--network",
                "scen.toml",
                "--out",
                "nights",
            ],
            1,
            &["scen.toml"],
        ),
        case(
            "nightly --out the network",
            &[
                "nightly",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--network",
                "scen.toml",
                "--out",
                "scen.toml",
            ],
            1,
            &["scen.toml", "not a folder"],
        ),
        case(
            "nightly --bank twice, the second missing",
            &[
                "nightly", "--fleet", "fleet", "--bank", "bank", "--bank", "nobank", "--out", "nights",
            ],
            1,
            &["nobank"],
        ),
        prep(
            case(
                "nightly --bank twice, one model naming no vehicle type",
                &[
                    "nightly",
                    "--fleet",
                    "fleet",
                    "--bank",
                    "bank",
                    "--bank",
                    "notype.json",
                    "--out",
                    "nights",
                ],
                1,
                &["notype.json", "no vehicle type"],
            ),
            |d| {
                let mut m: serde_json::Value =
                    serde_json::from_str(&std::fs::read_to_string(d.join("model.json")).unwrap()).unwrap();
                m.as_object_mut().unwrap().remove("vehicle_type");
                std::fs::write(d.join("notype.json"), m.to_string()).unwrap();
            },
        ),
        prep(
            case(
                "scenario run id with a path",
                &["simulate", "--scenario", "evil.toml", "--out", "evil"],
                1,
                &["evil.toml", "../../../../pwn"],
            ),
            |d| {
                write(d, "evil.toml", &format!("{LINES}\n[[run]]\nline = \"west\"\nvehicle = \"E2-7\"\ndate = \"2026-12-02\"\nspeed_mps = 20.0\nrun_id = \"../../../../pwn\"\n"))
            },
        ),
        prep(
            case(
                "scenario date with slashes",
                &["simulate", "--scenario", "evil.toml", "--out", "evil"],
                1,
                &["evil.toml", "2026/01/01"],
            ),
            |d| {
                write(
                    d,
                    "evil.toml",
                    &format!("{LINES}{}", SCHEDULE.replace("2026-12-01", "2026/01/01")),
                )
            },
        ),
        // Sizes checked before allocation, hangs refused.
        case(
            "fit --lead 1000000",
            &[
                "fit",
                "--data",
                "rec.parquet",
                "--structure",
                "fir",
                "--lead",
                "1000000",
                "--out",
                "m.json",
            ],
            2,
            &["--lead", "1000000"],
        ),
        case(
            "fit --lag 1000000",
            &[
                "fit",
                "--data",
                "rec.parquet",
                "--structure",
                "fir",
                "--lag",
                "1000000",
                "--out",
                "m.json",
            ],
            2,
            &["--lag", "1000000"],
        ),
        // Silent success (issue 32): a bench whose fleet rows cannot run
        // must not exit 0 without them.
        case(
            "bench --fleet a missing folder",
            &["bench", "--fleet", "nowhere", "--bank", "bank", "--json", "b.json"],
            1,
            &["nowhere"],
        ),
        case(
            "bench --fleet a file",
            &["bench", "--fleet", "notes.txt", "--bank", "bank", "--json", "b.json"],
            1,
            &["notes.txt", "not a folder"],
        ),
        case(
            "bench --fleet a folder without recordings",
            &["bench", "--fleet", "precious", "--bank", "bank", "--json", "b.json"],
            1,
            &["precious", "no recordings"],
        ),
        case(
            "bench --bank that does not load",
            &["bench", "--fleet", "fleet", "--bank", "notes.txt", "--json", "b.json"],
            1,
            &["notes.txt"],
        ),
        case(
            "fit --na 100000",
            &["fit", "--data", "rec.parquet", "--na", "100000", "--out", "m.json"],
            2,
            &["--na", "100000"],
        ),
        case(
            "fit --nb 100000",
            &["fit", "--data", "rec.parquet", "--nb", "100000", "--out", "m.json"],
            2,
            &["--nb", "100000"],
        ),
        case(
            "fit --nk 100000",
            &["fit", "--data", "rec.parquet", "--nk", "100000", "--out", "m.json"],
            2,
            &["--nk", "100000"],
        ),
        case(
            "fit --orders 1..100000",
            &[
                "fit",
                "--data",
                "rec.parquet",
                "--orders",
                "1..100000",
                "--out",
                "m.json",
            ],
            2,
            &["--orders"],
        ),
        case(
            "fit --rate 1e7",
            &["fit", "--data", "rec.parquet", "--rate", "1e7", "--out", "m.json"],
            2,
            &["--rate"],
        ),
        case(
            "fit --step-m 1e-6",
            &["fit", "--data", "rec.parquet", "--step-m", "1e-6", "--out", "m.json"],
            2,
            &["--step-m"],
        ),
        case(
            "fit --lead 2000 on short data",
            &[
                "fit",
                "--data",
                "rec.parquet",
                "--structure",
                "fir",
                "--lead",
                "2000",
                "--out",
                "m.json",
            ],
            1,
            &["--lead"],
        ),
        case(
            "fit --na 1000: orders x outputs over the limit",
            &[
                "fit",
                "--data",
                "rec.parquet",
                "--na",
                "1000",
                "--nb",
                "10",
                "--out",
                "m.json",
            ],
            2,
            &["--na", "1000"],
        ),
        case(
            "simulate --rate 1e9",
            &[
                "simulate",
                "--track",
                "track.parquet",
                "--vehicle",
                "e2",
                "--rate",
                "1e9",
                "--out",
                "r.parquet",
            ],
            2,
            &["--rate"],
        ),
        case(
            "simulate --speed 1e-9",
            &[
                "simulate",
                "--track",
                "track.parquet",
                "--vehicle",
                "e2",
                "--speed",
                "1e-9",
                "--out",
                "r.parquet",
            ],
            2,
            &["--speed"],
        ),
        case(
            "simulate --speed 1e6",
            &[
                "simulate",
                "--track",
                "track.parquet",
                "--vehicle",
                "e2",
                "--speed",
                "1e6",
                "--out",
                "r.parquet",
            ],
            2,
            &["--speed"],
        ),
        case(
            "uncertainty --grid 1e8",
            &[
                "uncertainty",
                "--nominal",
                "model.json",
                "--variant",
                "m4.json",
                "--grid",
                "100000000",
                "--json",
                "u.json",
            ],
            2,
            &["--grid"],
        ),
        prep(
            case(
                "bank build with lead = 100000",
                &["bank", "build", "--scenario", "b.toml", "--out", "nb"],
                1,
                &["b.toml", "lead"],
            ),
            |d| {
                write(
                    d,
                    "b.toml",
                    &format!("{LINES}{SCHEDULE}{}", BANK_TABLE.replace("lead = 20", "lead = 100000")),
                )
            },
        ),
        prep(
            case(
                "bank build with masses_kg = []",
                &["bank", "build", "--scenario", "b.toml", "--out", "nb"],
                1,
                &["b.toml", "masses_kg"],
            ),
            |d| {
                write(
                    d,
                    "b.toml",
                    &format!("{LINES}{SCHEDULE}{}", BANK_TABLE.replace("[52000.0, 58000.0]", "[]")),
                )
            },
        ),
        prep(
            case(
                "estimate with a model of na = 100000",
                &[
                    "estimate",
                    "--model",
                    "model.json",
                    "--data",
                    "rec.parquet",
                    "--out",
                    "o",
                ],
                1,
                &["model.json", "na"],
            ),
            |d| edit_json(d, "model.json", |m| m["na"][0][0] = 100000.into()),
        ),
        prep(
            case(
                "validate with a model of na = 100000",
                &[
                    "validate",
                    "--model",
                    "model.json",
                    "--data",
                    "rec.parquet",
                    "--json",
                    "v.json",
                ],
                1,
                &["model.json", "na"],
            ),
            |d| edit_json(d, "model.json", |m| m["na"][0][0] = 100000.into()),
        ),
        prep(
            case(
                "nightly with a bank model of na = 100000",
                &["nightly", "--fleet", "fleet", "--bank", "bank", "--out", "nights"],
                1,
                &["model.json", "na"],
            ),
            |d| edit_json(d, "bank/model.json", |m| m["na"][0][0] = 100000.into()),
        ),
        // Garbage accepted with exit 0.
        case(
            "fit --ridge -1",
            &["fit", "--data", "rec.parquet", "--ridge=-1", "--out", "m.json"],
            2,
            &["--ridge"],
        ),
        case(
            "fit --ridge nan",
            &["fit", "--data", "rec.parquet", "--ridge", "nan", "--out", "m.json"],
            2,
            &["--ridge"],
        ),
        case(
            "bank refit --holdout -0.1",
            &[
                "bank",
                "refit",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--out",
                "nb",
                "--holdout=-0.1",
            ],
            2,
            &["--holdout"],
        ),
        case(
            "bank refit --holdout nan",
            &[
                "bank",
                "refit",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--out",
                "nb",
                "--holdout",
                "nan",
            ],
            2,
            &["--holdout"],
        ),
        case(
            "validate --from nan",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--from",
                "nan",
                "--json",
                "v.json",
            ],
            2,
            &["--from"],
        ),
        case(
            "validate --grey-margin 0",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--grey-margin",
                "0",
                "--json",
                "v.json",
            ],
            2,
            &["--grey-margin"],
        ),
        case(
            "validate --grey-margin 1",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--grey-margin",
                "1",
                "--json",
                "v.json",
            ],
            2,
            &["--grey-margin"],
        ),
        case(
            "validate --grey-margin nan",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--grey-margin",
                "nan",
                "--json",
                "v.json",
            ],
            2,
            &["--grey-margin"],
        ),
        prep(
            case(
                "fit on 50 rows",
                &["fit", "--data", "short.parquet", "--out", "m.json"],
                1,
                &["rows"],
            ),
            |d| {
                std::fs::copy(d.join("rec.parquet"), d.join("short.parquet")).unwrap();
                edit_recording(d, "short.parquet", |r| {
                    let keep = 50;
                    r.t.truncate(keep);
                    r.x.truncate(keep);
                    r.speed.truncate(keep);
                    if let Some(x) = r.x_reported.as_mut() {
                        x.truncate(keep);
                    }
                    for v in r.acc.values_mut() {
                        v.truncate(keep);
                    }
                    if let Some(t) = r.truth.as_mut() {
                        for v in [&mut t.lat_left, &mut t.lat_right, &mut t.vert_left, &mut t.vert_right] {
                            v.truncate(keep);
                        }
                    }
                });
            },
        ),
        prep(
            case(
                "speed 1e300",
                &["fit", "--data", "rec.parquet", "--out", "m.json"],
                1,
                &["rec.parquet", "speed"],
            ),
            |d| edit_recording(d, "rec.parquet", |r| r.speed.iter_mut().for_each(|v| *v = 1e300)),
        ),
        prep(
            case(
                "model with a shortened b",
                &[
                    "estimate",
                    "--model",
                    "model.json",
                    "--data",
                    "rec.parquet",
                    "--out",
                    "o",
                ],
                1,
                &["model.json", "b"],
            ),
            |d| {
                edit_json(d, "model.json", |m| {
                    m["coefficients"]["b"].as_array_mut().unwrap().pop();
                })
            },
        ),
        prep(
            case(
                "FIR model with lead 100000",
                &["estimate", "--model", "fir.json", "--data", "rec.parquet", "--out", "o"],
                1,
                &["fir.json", "lead"],
            ),
            |d| edit_json(d, "fir.json", |m| m["lead"] = 100000.into()),
        ),
        prep(
            case(
                "model with a zero input scale",
                &[
                    "estimate",
                    "--model",
                    "model.json",
                    "--data",
                    "rec.parquet",
                    "--out",
                    "o",
                ],
                1,
                &["model.json", "scale"],
            ),
            |d| edit_json(d, "model.json", |m| m["scales"]["inputs"][0] = 0.0.into()),
        ),
        prep(
            case(
                "model with 1e300 coefficients",
                &[
                    "estimate",
                    "--model",
                    "model.json",
                    "--data",
                    "rec.parquet",
                    "--out",
                    "o",
                ],
                1,
                &["model.json"],
            ),
            |d| edit_json(d, "model.json", |m| m["coefficients"]["b"][0][0][0] = 1e300.into()),
        ),
        prep(
            case(
                "unstable model refused on load",
                &["nightly", "--fleet", "fleet", "--bank", "bank", "--out", "nights"],
                1,
                &["model.json", "unstable"],
            ),
            |d| {
                edit_json(d, "bank/model.json", |m| {
                    // a_1 = -2 on every output's own lag: a pole at 2.
                    for k in 0..3 {
                        m["coefficients"]["a"][0][k][k] = (-2.0).into();
                    }
                })
            },
        ),
        // Messages and exit codes.
        case(
            "--orders abc",
            &["fit", "--data", "rec.parquet", "--orders", "abc", "--out", "m.json"],
            2,
            &["--orders", "abc"],
        ),
        case(
            "--threshold bogus",
            &[
                "validate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--threshold",
                "bogus",
                "--json",
                "v.json",
            ],
            2,
            &["--threshold", "bogus"],
        ),
        case(
            "--band abc",
            &[
                "uncertainty",
                "--nominal",
                "model.json",
                "--variant",
                "m4.json",
                "--band",
                "abc",
                "--json",
                "u.json",
            ],
            2,
            &["--band", "abc"],
        ),
        case(
            "simulate with neither --track nor --scenario",
            &["simulate", "--out", "r.parquet"],
            2,
            &["--scenario", "--track"],
        ),
        case(
            "--rate -20",
            &[
                "simulate",
                "--track",
                "track.parquet",
                "--vehicle",
                "e2",
                "--rate",
                "-20",
                "--out",
                "r.parquet",
            ],
            2,
            &["--rate", "-20"],
        ),
        prep(
            case(
                "scenario sensor with an unknown mount",
                &["simulate", "--scenario", "mount.toml", "--out", "fm"],
                1,
                &["mount.toml", "roof", "axle_front"],
            ),
            |d| {
                write(
                    d,
                    "mount.toml",
                    &format!(
                        "{LINES}sensors = [{{ place = \"axle_left\", direction = \"vert\", mount = \"roof\", x = 10.0, y = 1.0 }}]\n{SCHEDULE}"
                    ),
                )
            },
        ),
        prep(
            case(
                "scenario sensor placed off its mount",
                &["simulate", "--scenario", "off.toml", "--out", "fo"],
                1,
                &["acc_vert_axle_left", "axle_front", "x = -10"],
            ),
            |d| {
                write(
                    d,
                    "off.toml",
                    &format!(
                        "{LINES}sensors = [{{ place = \"axle_left\", direction = \"vert\", mount = \"axle_front\", x = -10.0, y = 1.0 }}]\n{SCHEDULE}"
                    ),
                )
            },
        ),
        prep(
            case(
                "TOML syntax error on one line",
                &["simulate", "--scenario", "bad.toml", "--out", "f2"],
                1,
                &["bad.toml"],
            ),
            |d| write(d, "bad.toml", "name = \"x\"\n[[line]]\nid = \n"),
        ),
        case(
            "bank refit --out a file is left as it was",
            &[
                "bank",
                "refit",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--out",
                "rec.parquet",
            ],
            1,
            &["rec.parquet"],
        ),
        // Issue 32's probe: outputs over inputs, into folders that are not
        // ours, a lock left behind, a silently shortened line, exit codes.
        prep(
            case(
                "estimate --out an unrelated folder holding a run.parquet",
                &[
                    "estimate",
                    "--model",
                    "model.json",
                    "--data",
                    "a/run.parquet",
                    "--out",
                    "mine",
                ],
                1,
                &["mine", "_estimates.json"],
            ),
            |d| {
                std::fs::create_dir(d.join("mine")).unwrap();
                std::fs::copy(d.join("rec2.parquet"), d.join("mine/run.parquet")).unwrap();
            },
        ),
        case(
            "estimate --out a fleet folder",
            &[
                "estimate",
                "--model",
                "model.json",
                "--data",
                "rec.parquet",
                "--out",
                "fleet",
            ],
            1,
            &["fleet", "_estimates.json"],
        ),
        case(
            "estimate --out the bank it reads",
            &["estimate", "--model", "bank", "--data", "rec.parquet", "--out", "bank"],
            1,
            &["bank", "input"],
        ),
        case(
            "bench --json a bank's bank.json",
            &[
                "bench",
                "--device",
                "cpu",
                "--fleet",
                "fleet",
                "--bank",
                "bank",
                "--json",
                "bank/bank.json",
            ],
            1,
            &["bank/bank.json", "input"],
        ),
        case(
            "nightly --out an unrelated folder: refused, no lock left",
            &["nightly", "--fleet", "fleet", "--bank", "bank", "--out", "precious"],
            1,
            &["precious", "thesis.txt"],
        ),
        prep(
            case(
                "nightly --out a bank that is not its input",
                &["nightly", "--fleet", "fleet", "--bank", "bank", "--out", "bank2"],
                1,
                &["bank2", "not a night"],
            ),
            |d| copy_tree(&d.join("bank"), &d.join("bank2")),
        ),
        prep(
            case(
                "nightly --out holding a night-named folder of theirs: no lock left",
                &["nightly", "--fleet", "fleet", "--bank", "bank", "--out", "nights"],
                1,
                &["nights", "2026-12-01"],
            ),
            |d| {
                std::fs::create_dir_all(d.join("nights/2026-12-01")).unwrap();
                write(d, "nights/2026-12-01/thesis.pdf", "precious");
            },
        ),
        prep(
            case(
                "bank build with length_m = 1e9",
                &["bank", "build", "--scenario", "b.toml", "--out", "nb"],
                1,
                &["b.toml", "length_m", "1000000000"],
            ),
            |d| {
                write(
                    d,
                    "b.toml",
                    &format!(
                        "{LINES}{SCHEDULE}{}",
                        BANK_TABLE.replace("length_m = 800.0", "length_m = 1e9")
                    ),
                )
            },
        ),
        case(
            "simulate --layout bogus",
            &[
                "simulate",
                "--track",
                "track.parquet",
                "--vehicle",
                "e2",
                "--layout",
                "bogus",
                "--out",
                "r.parquet",
            ],
            2,
            &["--layout", "bogus"],
        ),
        case(
            "simulate --vehicle bogus",
            &[
                "simulate",
                "--track",
                "track.parquet",
                "--vehicle",
                "bogus",
                "--out",
                "r.parquet",
            ],
            2,
            &["--vehicle", "bogus"],
        ),
        case(
            "simulate --mass-kg below the empty car body",
            &[
                "simulate",
                "--track",
                "track.parquet",
                "--vehicle",
                "e2",
                "--mass-kg",
                "10",
                "--out",
                "r.parquet",
            ],
            2,
            &["--mass-kg", "10"],
        ),
        case(
            "fit --output bogus",
            &["fit", "--data", "rec.parquet", "--output", "bogus", "--out", "m.json"],
            2,
            &["--output", "bogus"],
        ),
        case(
            "fit --input 'acc_lat_left +'",
            &[
                "fit",
                "--data",
                "rec.parquet",
                "--input",
                "acc_lat_left +",
                "--out",
                "m.json",
            ],
            2,
            &["--input", "acc_lat_left +"],
        ),
        case(
            "fit --layout roof",
            &["fit", "--data", "rec.parquet", "--layout", "roof", "--out", "m.json"],
            2,
            &["--layout", "roof", "both-bogies"],
        ),
        case(
            "nightly --date garbage",
            &[
                "nightly", "--fleet", "fleet", "--bank", "bank", "--date", "garbage", "--out", "nights",
            ],
            2,
            &["--date", "garbage"],
        ),
        case(
            "vehicle modes --vehicle bogus",
            &["vehicle", "modes", "--vehicle", "bogus"],
            2,
            &["--vehicle", "bogus"],
        ),
    ]
}

/// The one line that carries the error: the line starting `error:` or
/// `usage:`; lines naming skipped files may precede it.
fn error_line(stderr: &str) -> Result<String, String> {
    let lines: Vec<&str> = stderr.lines().collect();
    let errors: Vec<&&str> = lines
        .iter()
        .filter(|l| l.starts_with("error:") || l.starts_with("usage:"))
        .collect();
    if errors.len() != 1 {
        return Err(format!("expected one error line, got {}", errors.len()));
    }
    let clap = lines
        .iter()
        .any(|l| l.starts_with("Usage:") || l.starts_with("For more information"));
    let others = lines
        .iter()
        .filter(|l| {
            !l.is_empty()
                && !l.starts_with("error:")
                && !l.starts_with("usage:")
                && !l.starts_with("skipped ")
                && !l.starts_with("compute:")
        })
        .count();
    if others > 0 && !clap {
        return Err("stray lines beside the error".into());
    }
    if stderr.contains('\u{1b}') {
        return Err("colour codes on a non-terminal stderr".into());
    }
    Ok(errors[0].to_string())
}

/// Runs a case's command with a memory ceiling and a time limit, so that a
/// regression (an allocation before its check, a hang) fails the case
/// instead of taking the machine down.
fn run_bounded(cmd: &mut Command) -> Result<std::process::Output, String> {
    use std::io::Read;
    use std::process::Stdio;
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: setrlimit is async-signal-safe and touches no memory of the
        // parent; it runs in the child between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                let lim = libc::rlimit {
                    rlim_cur: 8 << 30,
                    rlim_max: 8 << 30,
                };
                libc::setrlimit(libc::RLIMIT_AS, &lim);
                Ok(())
            });
        }
    }
    let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = stderr.read_to_end(&mut s);
        s
    });
    let mut stdout = child.stdout.take().unwrap();
    let out_reader = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = stdout.read_to_end(&mut s);
        s
    });
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > std::time::Duration::from_secs(120) {
            let _ = child.kill();
            let _ = child.wait();
            return Err("still running after 120 s (a hang)".into());
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    Ok(std::process::Output {
        status,
        stdout: out_reader.join().unwrap(),
        stderr: reader.join().unwrap(),
    })
}

fn run_case(c: &Case) -> Result<(), String> {
    let dir = tempfile::tempdir().unwrap();
    copy_tree(fixture(), dir.path());
    if let Some(p) = c.prep {
        p(dir.path());
    }
    let before = listing(dir.path());
    let out = run_bounded(bin().current_dir(dir.path()).args(c.args))?;
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let why = |what: String| format!("{what}\n  stderr: {}", stderr.trim_end().replace('\n', "\n          "));
    if out.status.code() != Some(c.code) {
        return Err(why(format!("exit {:?}, expected {}", out.status.code(), c.code)));
    }
    let line = error_line(&stderr).map_err(why)?;
    for s in c.says {
        // The fault may be named on the error line or on the `skipped FILE:`
        // line of the file that caused it.
        if !line.contains(s) && !stderr.lines().any(|l| l.starts_with("skipped ") && l.contains(s)) {
            return Err(why(format!("the error line does not name `{s}`")));
        }
    }
    let after = listing(dir.path());
    if after != before {
        let changed: Vec<String> = after
            .iter()
            .filter(|(k, v)| before.get(*k) != Some(v))
            .map(|(k, _)| format!("+{}", k.display()))
            .chain(
                before
                    .keys()
                    .filter(|k| !after.contains_key(*k))
                    .map(|k| format!("-{}", k.display())),
            )
            .collect();
        return Err(why(format!("the folder changed: {}", changed.join(" "))));
    }
    Ok(())
}

#[test]
fn every_command_refuses_bad_input_and_dangerous_outputs() {
    let cases = cases();
    let only = std::env::var("FLEETGEOM_CASE").ok();
    let mut failed = Vec::new();
    let mut ran = 0;
    for c in cases
        .iter()
        .filter(|c| only.as_ref().is_none_or(|o| c.name.contains(o.as_str())))
    {
        ran += 1;
        if let Err(e) = run_case(c) {
            failed.push(format!("{}: {e}", c.name));
        }
    }
    assert!(ran > 0, "no case matches FLEETGEOM_CASE");
    assert!(
        failed.is_empty(),
        "{} of {ran} cases failed:\n{}",
        failed.len(),
        failed.join("\n")
    );
}

#[test]
fn the_device_node_is_still_a_device() {
    // `track synth --out /dev/full` once replaced the device with a regular
    // file (as root); the check runs before any write.
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::fs::FileTypeExt;
        let out = bin()
            .args([
                "track",
                "synth",
                "--spectrum",
                "fra6",
                "--length",
                "100",
                "--out",
                "/dev/full",
            ])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1));
        assert!(std::fs::metadata("/dev/full").unwrap().file_type().is_char_device());
    }
}

/// What a writing command writes at `OUT`: a file, or a folder of one of our
/// kinds (named as the target of that kind, which it may write into).
#[derive(Clone, Copy, PartialEq)]
enum Writes {
    File,
    Folder(&'static str),
}

/// A command that writes, with `OUT` where its output goes.
struct Writer {
    /// The command line, split at spaces.
    args: &'static str,
    writes: Writes,
    /// One of its inputs (a file or a folder), and one of its input folders.
    input: Option<&'static str>,
    input_folder: Option<&'static str>,
}

/// Every command that writes (`sql --out` is `tests/engine_sql.rs`'s),
/// with each of its outputs.
fn writers() -> Vec<Writer> {
    use Writes::{File, Folder};
    let w = |args, writes, input, input_folder| Writer {
        args,
        writes,
        input,
        input_folder,
    };
    let data = (Some("a/run.parquet"), Some("a"));
    vec![
        w("demo --device cpu --out OUT", Folder("demo"), None, None),
        w(
            "track synth --spectrum fra6 --length 100 --defects defects.toml --out OUT",
            File,
            Some("defects.toml"),
            None,
        ),
        w(
            "simulate --track track.parquet --vehicle e2 --out OUT",
            File,
            Some("track.parquet"),
            None,
        ),
        w(
            "simulate --scenario scen.toml --out OUT",
            Folder("fleet"),
            Some("scen.toml"),
            None,
        ),
        w("fit --data a --out OUT", File, data.0, data.1),
        w(
            "estimate --model model.json --data a --out OUT",
            Folder("estimates"),
            data.0,
            data.1,
        ),
        w(
            "validate --model model.json --data a --json OUT",
            File,
            Some("model.json"),
            data.1,
        ),
        w(
            "validate --model model.json --data a --json v.json --html OUT",
            File,
            data.0,
            data.1,
        ),
        w(
            "uncertainty --nominal model.json --variant m4.json --data a --json OUT",
            File,
            Some("m4.json"),
            data.1,
        ),
        w(
            "uncertainty --nominal model.json --variant m4.json --data a --json u.json --plot OUT",
            File,
            Some("model.json"),
            data.1,
        ),
        w(
            "bench --device cpu --fleet fleet --bank bank --json OUT",
            File,
            Some("bank/bank.json"),
            Some("bank"),
        ),
        w(
            "simulate --scenario scen.toml --out fleet2 --raw OUT",
            Folder("raw"),
            Some("scen.toml"),
            None,
        ),
        w(
            "ingest --network raw/network.geojson --raw raw --out OUT",
            Folder("fleet"),
            Some("raw/network.geojson"),
            Some("raw"),
        ),
        w(
            "ingest --network raw/network.geojson --raw raw --out fleet2 --json OUT",
            File,
            Some("raw/network.geojson"),
            Some("raw"),
        ),
        w(
            "bank build --scenario bankscen.toml --out OUT",
            Folder("bank"),
            Some("bankscen.toml"),
            None,
        ),
        w(
            "bank refit --fleet fleet --bank bank --out OUT",
            Folder("bank"),
            Some("bank"),
            Some("fleet"),
        ),
        w(
            "nightly --fleet fleet --bank bank --out OUT",
            Folder("nights"),
            Some("bank/model.json"),
            Some("fleet"),
        ),
        w("accuracy --device cpu --eval a --doc OUT", File, data.0, data.1),
        w(
            "accuracy --device cpu --eval a --doc d.md --json OUT",
            File,
            data.0,
            data.1,
        ),
    ]
}

/// The forbidden targets for a writer: (what, the path given as `OUT`).
/// A folder of the writer's own kind is left out: it may write there.
fn forbidden_targets(w: &Writer) -> Vec<(&'static str, String)> {
    let mut t = Vec::new();
    if let Some(i) = w.input {
        t.push(("an input", i.to_string()));
        t.push(("a symbolic link to an input", "link".to_string()));
    }
    if let Some(f) = w.input_folder {
        t.push(("a path inside an input folder", format!("{f}/new")));
    }
    t.push(("a non-empty unrelated folder", "precious".into()));
    for (kind, path) in [
        ("bank", "bank"),
        ("fleet", "fleet"),
        ("demo", "demo"),
        ("nights", "nights"),
        ("estimates", "est"),
    ] {
        if w.writes != Writes::Folder(kind) {
            t.push((kind, path.into()));
        }
    }
    t.push(("a device", "/dev/null".into()));
    t.push(("a named pipe", "pipe".into()));
    if w.writes != Writes::File {
        t.push(("a file", "notes.txt".into()));
    }
    t
}

/// The extra things the writers and targets need beside the fixture: a
/// defects file, a demo folder, a folder of nights, an estimates folder, a
/// pipe, and a link to the writer's input.
fn writer_case_folder(d: &Path, w: &Writer) {
    write(
        d,
        "defects.toml",
        "[[defect]]\nkind = \"dip\"\nchainage_m = 50.0\nlength_m = 5.0\ndepth_mm = 3.0\n",
    );
    std::fs::create_dir_all(d.join("demo/nights")).unwrap();
    write(d, "demo/demo.json", "{\"format\": \"fleetgeom-demo/1\"}\n");
    std::fs::create_dir_all(d.join("nights/2026-12-01")).unwrap();
    write(d, "nights/2026-12-01/summary.json", "{}\n");
    std::fs::create_dir_all(d.join("est")).unwrap();
    write(d, "est/_estimates.json", "{\"format\": \"fleetgeom-estimates/1\"}\n");
    std::fs::copy(d.join("rec.parquet"), d.join("est/rec.parquet")).unwrap();
    let ok = Command::new("mkfifo").arg(d.join("pipe")).status().map(|s| s.success());
    assert!(matches!(ok, Ok(true)), "mkfifo");
    #[cfg(unix)]
    if let Some(i) = w.input {
        std::os::unix::fs::symlink(d.join(i), d.join("link")).unwrap();
    }
}

/// Every writing command against every kind of forbidden target: exit 1,
/// one error line naming the target, and the case folder unchanged (no
/// file written, replaced, added or renamed aside, no lock left behind).
#[test]
fn every_writer_refuses_every_forbidden_target() {
    let only = std::env::var("FLEETGEOM_CASE").ok();
    let (mut failed, mut ran) = (Vec::new(), 0);
    for w in writers() {
        for (what, target) in forbidden_targets(&w) {
            let args: Vec<&str> = w
                .args
                .split(' ')
                .map(|a| if a == "OUT" { target.as_str() } else { a })
                .collect();
            let name = format!("{} -> {what} ({target})", w.args);
            if only.as_ref().is_some_and(|o| !name.contains(o.as_str())) {
                continue;
            }
            ran += 1;
            let dir = tempfile::tempdir().unwrap();
            copy_tree(fixture(), dir.path());
            writer_case_folder(dir.path(), &w);
            let before = listing(dir.path());
            let result = run_bounded(bin().current_dir(dir.path()).args(&args)).and_then(|out| {
                let stderr = String::from_utf8_lossy(&out.stderr).to_string();
                let why = |what: String| format!("{what}\n  stderr: {}", stderr.trim_end());
                if out.status.code() != Some(1) {
                    return Err(why(format!("exit {:?}, expected 1", out.status.code())));
                }
                let line = error_line(&stderr).map_err(why)?;
                if !line.contains(target.as_str()) {
                    return Err(why(format!("the error line does not name `{target}`")));
                }
                let after = listing(dir.path());
                if after != before {
                    let changed: Vec<String> = after
                        .keys()
                        .chain(before.keys())
                        .filter(|k| before.get(*k) != after.get(*k))
                        .map(|k| k.display().to_string())
                        .collect();
                    return Err(why(format!("the folder changed: {}", changed.join(" "))));
                }
                Ok(())
            });
            if let Err(e) = result {
                failed.push(format!("{name}: {e}"));
            }
        }
    }
    assert!(ran > 0, "no writer case matches FLEETGEOM_CASE");
    assert!(
        failed.is_empty(),
        "{} of {ran} writer cases failed:\n{}",
        failed.len(),
        failed.join("\n")
    );
}
