//! Memory of the nightly job grows with the longest line, not with the
//! network: a night of four lines must peak at no more than 1.5 times the
//! resident memory of a night of one of them (issue #18). The two fleets
//! hold the same runs (one simulated recording, copied under other car and
//! run names with its reported positions shifted); the binary runs each
//! night as a child process and its peak is read from the kernel
//! (`getrusage(RUSAGE_CHILDREN)`), not from the job's own report. A memory
//! bound, not a speed test.
//!
//! `FLEETGEOM_MEMORY_TEST_BIN` names another binary to measure (to show
//! that a build which holds every run of the night fails the bound).

#![cfg(target_os = "linux")]

mod memory_common;

use fleetgeom::data::{write_to_fleet, Recording};
use memory_common::{bank, binary, children_peak_mb, run, track, DATE};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Length of each line, m, and runs per line.
const LINE_M: f64 = 10000.0;
const RUNS: usize = 10;

/// A fleet of `lines` lines, each with `RUNS` copies of `rec`.
fn fleet(root: &Path, rec: &Recording, lines: usize) -> PathBuf {
    let fleet = root.join(format!("fleet{lines}"));
    for l in 0..lines {
        for r in 0..RUNS {
            let mut c = rec.clone();
            c.meta.line = format!("line{l}");
            c.meta.vehicle_id = format!("car{r}");
            c.meta.run_id = format!("run{r}");
            // a positioning offset per run, within the alignment's search
            let shift = 0.75 * r as f64 - 2.0;
            if let Some(x) = c.x_reported.as_mut() {
                x.iter_mut().for_each(|x| *x += shift);
            }
            write_to_fleet(&fleet, &c).unwrap();
        }
    }
    fleet
}

/// Runs the night on `fleet` and returns the child's peak (kernel) and the
/// peak the job wrote into its summary, MB.
fn night(bin: &Path, fleet: &Path, bank: &Path, out: &Path) -> (f64, f64) {
    let o = Command::new(bin)
        .args(["--quiet", "nightly", "--fleet"])
        .arg(fleet)
        .arg("--bank")
        .arg(bank)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join(DATE).join("summary.json")).unwrap()).unwrap();
    // binaries from before the field have none: report the kernel's only
    let own = s["peak_rss_mb"].as_f64().unwrap_or(f64::NAN);
    (children_peak_mb(), own)
}

#[test]
fn four_lines_peak_at_most_one_and_a_half_times_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let bank = bank(root);
    let rec = run(&track(7, LINE_M + 200.0), LINE_M, 50.0, 11);
    let one = fleet(root, &rec, 1);
    let four = fleet(root, &rec, 4);
    drop(rec);
    let bin = binary();
    // the kernel keeps the largest child's peak: the smaller night goes first
    let (peak1, own1) = night(&bin, &one, &bank, &root.join("out1"));
    let (peak4, own4) = night(&bin, &four, &bank, &root.join("out4"));
    eprintln!("peak RSS: 1 line {peak1:.1} MB (summary {own1:.1}), 4 lines {peak4:.1} MB (summary {own4:.1})");
    assert!(
        peak4 <= 1.5 * peak1,
        "4 lines peak at {peak4:.1} MB, more than 1.5 x {peak1:.1} MB for 1 line"
    );
    // the summary's own figure is the same peak, read a little earlier
    if own1.is_finite() {
        assert!(
            own1 > 0.0 && own1 <= peak1 + 0.5,
            "summary {own1} MB, kernel {peak1} MB"
        );
        assert!(
            own4 > 0.0 && own4 <= peak4 + 0.5,
            "summary {own4} MB, kernel {peak4} MB"
        );
    }
}
