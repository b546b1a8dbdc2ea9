//! `--max-memory` holds on a long recording (issue #32): the nightly job on
//! one run of 2*10^6 rows (1,000 km) is refused before it reads anything,
//! in one line naming the file and the estimate, when the limit is below
//! its estimated peak, and completes when the limit is the estimate, its
//! peak resident memory (read from the kernel for the child process,
//! `getrusage(RUSAGE_CHILDREN)`, not the job's own report) under the
//! limit. A memory bound, not a speed test.
//!
//! `FLEETGEOM_LONG_ROWS` sets the rows (the README's 10^7-row figures come
//! from `FLEETGEOM_LONG_ROWS=10000000`, run with `--nocapture`);
//! `FLEETGEOM_LONG_KEEP=1` keeps the fleet and bank for a look afterwards;
//! `FLEETGEOM_MEMORY_TEST_BIN` names another binary to measure.

#![cfg(target_os = "linux")]

mod memory_common;

use fleetgeom::data::{scan_fleet, write_to_fleet, FleetEntry, FleetFilter};
use fleetgeom::nightly::{memory::night_need, NightlyParams};
use memory_common::{bank, binary, children_peak_mb, run, tiled, track};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Output};

const ROWS: usize = 2_000_000;

fn nightly(fleet: &Path, bank: &Path, out: &Path, limit: u64) -> Output {
    Command::new(binary())
        .args(["--quiet", "--max-memory", &limit.to_string(), "nightly", "--fleet"])
        .arg(fleet)
        .arg("--bank")
        .arg(bank)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
fn a_long_run_is_refused_over_the_limit_and_peaks_under_it_within() {
    let rows = std::env::var("FLEETGEOM_LONG_ROWS")
        .ok()
        .map(|v| v.parse::<usize>().expect("FLEETGEOM_LONG_ROWS: a number of rows"))
        .unwrap_or(ROWS);
    let dir = tempfile::tempdir().unwrap();
    let kept;
    let root = if std::env::var_os("FLEETGEOM_LONG_KEEP").is_some() {
        kept = dir.keep();
        eprintln!("kept in {}", kept.display());
        kept.as_path()
    } else {
        dir.path()
    };
    let bank = bank(root);
    let fleet = root.join("fleet");
    // 2 km at 25 m/s and 50 Hz, repeated: 0.5 m a row
    write_to_fleet(&fleet, &tiled(&run(&track(7, 2300.0), 2000.0, 50.0, 11), rows)).unwrap();
    let scan = scan_fleet(&fleet, &FleetFilter::default()).unwrap();
    let file = scan.entries[0].path.clone();
    let mut by_date: BTreeMap<String, Vec<FleetEntry>> = BTreeMap::new();
    for e in scan.entries {
        by_date.entry(e.date.clone()).or_default().push(e);
    }
    let need = night_need(&by_date, &NightlyParams::default(), true).total().ceil() as u64;
    let file_mb = std::fs::metadata(&file).unwrap().len() as f64 / 1e6;

    // below the estimate: one line naming the file, exit 1, nothing written
    let out = root.join("refused");
    let o = nightly(&fleet, &bank, &out, need - 1);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains(&file.display().to_string()) && err.contains("needs about"),
        "{err}"
    );
    assert!(!out.exists(), "a refused night wrote {}", out.display());

    // at the estimate: done, and the kernel's peak stays under it
    let out = root.join("night");
    let o = nightly(&fleet, &bank, &out, need);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let peak = children_peak_mb();
    eprintln!(
        "{rows} rows ({file_mb:.0} MB of Parquet): estimate {:.1} MB, peak RSS {peak:.1} MB",
        need as f64 / 1e6
    );
    assert!(
        peak * 1e6 <= need as f64,
        "peak {peak:.1} MB over the limit of {:.1} MB",
        need as f64 / 1e6
    );
}

/// Every command that reads recordings checks them against the limit on
/// their footers first: below what any job needs, each is refused with
/// exit 1 and one line naming the file, and writes nothing.
#[test]
fn every_command_that_reads_recordings_refuses_a_job_over_the_limit() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let model = bank(root);
    let fleet = root.join("fleet");
    write_to_fleet(&fleet, &run(&track(7, 1300.0), 1000.0, 50.0, 11)).unwrap();
    let file = scan_fleet(&fleet, &FleetFilter::default()).unwrap().entries[0]
        .path
        .clone();
    let f = file.to_str().unwrap();
    let (m, fl) = (model.to_str().unwrap(), fleet.to_str().unwrap());
    // outputs beside the inputs' folder: the refit's bank is the whole root
    let outputs = tempfile::tempdir().unwrap();
    let out = outputs.path().join("out");
    let o = out.to_str().unwrap();
    let json = format!("{o}.json");
    // with its map on a cluster, the night's reduce is checked here before
    // the cluster (none listens at this address) is asked for anything
    #[cfg(feature = "cluster")]
    let remote: &[&str] = &[
        "nightly",
        "--fleet",
        fl,
        "--bank",
        m,
        "--out",
        o,
        "--cluster",
        "df://127.0.0.1:9",
    ];
    #[cfg(not(feature = "cluster"))]
    let remote: &[&str] = &["nightly", "--fleet", fl, "--bank", m, "--out", o];
    let cases: [&[&str]; 6] = [
        remote,
        &["estimate", "--model", m, "--data", f, "--out", o],
        &["validate", "--model", m, "--data", f, "--json", &json],
        &["fit", "--data", f, "--out", &json],
        &["nightly", "--fleet", fl, "--bank", m, "--out", o],
        &[
            "bank",
            "refit",
            "--fleet",
            fl,
            "--bank",
            root.to_str().unwrap(),
            "--out",
            o,
        ],
    ];
    for args in cases {
        let r = Command::new(binary())
            .args(["--quiet", "--max-memory", "1000000"])
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(1), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains(f) && err.contains("needs about"), "{args:?}: {err}");
        assert!(!out.exists() && !Path::new(&json).exists(), "{args:?} wrote its output");
    }
}
