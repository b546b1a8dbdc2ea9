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

/// `scenario` simulated into `root/fleet` and its raw form `root/raw`, the
/// demo's bank built into `root/bank`, and the raw runs ingested into
/// `root/ingested`.
fn simulate_bank_ingest(root: &Path, scenario: &Path) {
    let s = scenario.to_str().unwrap();
    run(root, &["simulate", "--scenario", s, "--out", "fleet", "--raw", "raw"]);
    let demo = demo_scenario();
    run(
        root,
        &["bank", "build", "--scenario", demo.to_str().unwrap(), "--out", "bank"],
    );
    let ingest = [
        "ingest",
        "--network",
        "raw/network.geojson",
        "--raw",
        "raw",
        "--out",
        "ingested",
    ];
    run(root, &ingest);
}

#[test]
fn ingested_runs_assess_within_a_tenth_of_the_ideal_recordings() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    simulate_bank_ingest(root, &demo_scenario());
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

/// The file stem of a line's track as the README names it: `<line>` for
/// track 1, `<line>.track-<T>` for another (fused profiles in
/// `estimates/`, true tracks in `_tracks/`).
fn stem(line: &str, track: &str) -> String {
    if track == "1" {
        line.to_string()
    } else {
        format!("{line}.track-{track}")
    }
}

/// D1 RMS errors of a night's fused profile of `line` track `track`
/// against the truth of track `truth_track` (the same one, unless a test
/// scores it against another), per fused output, in the track frame.
fn errors_against(
    root: &Path,
    out: &str,
    line: &str,
    track: &str,
    truth_track: &str,
    night: &str,
) -> Vec<(String, f64)> {
    let truth = read_track(&root.join(format!("fleet/_tracks/{}_{night}.parquet", stem(line, truth_track)))).unwrap();
    let est = root.join(format!("{out}/{night}/estimates/{}.parquet", stem(line, track)));
    let (e, _) = d1_errors(&est, &truth);
    e.unwrap_or_else(|| panic!("{out}: no fused profile of {line} track {track}"))
        .iter()
        .map(|(o, v)| (o.symbol().to_string(), *v))
        .collect()
}

fn errors(root: &Path, out: &str, line: &str, track: &str, night: &str) -> Vec<(String, f64)> {
    errors_against(root, out, line, track, track, night)
}

/// Both directions on both tracks of a double-track line
/// (`datasets/scenarios/both-ways.toml`: on each track two passes in
/// increasing chainage and two in decreasing, each track with its own
/// irregularities). Raw, ingested onto the network's two tracks (a
/// crossover and a siding beside them), and assessed beside the ideal
/// recordings: per track, in the track frame, the ingested runs' D1 error
/// is within 1.10x the ideal recordings'. The decreasing passes are turned
/// into the track frame before fusion: fused with the increasing ones they
/// must lower the error of the increasing passes alone (a pass put in with
/// its rails swapped or its signs wrong would raise it), and each track is
/// scored against its own truth (two tracks fused together would not).
#[test]
fn both_directions_on_both_tracks_assess_per_track_in_the_track_frame() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    simulate_bank_ingest(
        root,
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenarios/both-ways.toml"),
    );
    // the increasing passes alone, as a fleet of their own
    let night = "2026-12-01";
    for v in ["E2-1001", "E2-1002"] {
        let from = root.join(format!("fleet/line=west/date={night}/vehicle={v}"));
        let to = root.join(format!("increasing/line=west/date={night}/vehicle={v}"));
        std::fs::create_dir_all(&to).unwrap();
        for e in std::fs::read_dir(&from).unwrap() {
            let p = e.unwrap().path();
            if p.file_name().unwrap().to_string_lossy().contains("-inc-") {
                std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
            }
        }
    }
    run(
        root,
        &["nightly", "--fleet", "fleet", "--bank", "bank", "--out", "ideal"],
    );
    run(
        root,
        &["nightly", "--fleet", "increasing", "--bank", "bank", "--out", "inc"],
    );
    run(
        root,
        &[
            "nightly",
            "--fleet",
            "ingested",
            "--bank",
            "bank",
            "--out",
            "ingest",
            "--network",
            "raw/network.geojson",
        ],
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join(format!("ingest/{night}/summary.json"))).unwrap())
            .unwrap();
    let mut directions = std::collections::BTreeSet::new();
    for r in summary["runs_used"].as_array().unwrap() {
        directions.insert((
            r["track"].as_str().unwrap().to_string(),
            r["direction"].as_str().unwrap().to_string(),
        ));
    }
    assert_eq!(directions.len(), 4, "both directions on both tracks: {directions:?}");
    let (mut worst, mut worst_gain): (f64, f64) = (0.0, 0.0);
    for track in ["1", "2"] {
        let ideal = errors(root, "ideal", "west", track, night);
        let ingested = errors(root, "ingest", "west", track, night);
        let inc = errors(root, "inc", "west", track, night);
        for (((o, a), (_, b)), (_, c)) in ideal.iter().zip(&ingested).zip(&inc) {
            eprintln!(
                "track {track} {o}: D1 RMS error {a:.3} mm ideal, {b:.3} mm ingested ({:.3}x); \
                 increasing passes alone {c:.3} mm ({:.3}x with the decreasing ones)",
                b / a,
                a / c
            );
            worst = worst.max(b / a);
            if o != "I_ll" {
                worst_gain = worst_gain.max(a / c);
            }
        }
        // scored against the other track's truth the profile is far off:
        // the tracks were assessed apart
        let other = if track == "1" { "2" } else { "1" };
        let mixed = errors_against(root, "ideal", "west", track, other, night);
        for ((o, a), (_, m)) in ideal.iter().zip(mixed.iter()) {
            assert!(
                *m > 1.5 * a,
                "track {track} {o}: {a:.3} mm on its own truth, {m:.3} mm on the other's"
            );
        }
    }
    assert!(
        worst <= 1.10,
        "ingested runs' D1 error up to {worst:.3}x the ideal recordings'"
    );
    assert!(
        worst_gain < 0.95,
        "the decreasing passes lower I_vl and I_e only to {worst_gain:.3}x the increasing passes' error"
    );
    // the night placed on the network: every defect has its km and lon/lat
    let csv = std::fs::read_to_string(root.join(format!("ingest/{night}/defects.csv"))).unwrap();
    let mut rows = csv.lines();
    let header: Vec<&str> = rows.next().unwrap().split(',').collect();
    assert!(header.ends_with(&["track", "km", "lon", "lat"]), "{header:?}");
    let mut tracks = std::collections::BTreeSet::new();
    for r in rows {
        let f: Vec<&str> = r.split(',').collect();
        let (km, lon, lat): (f64, f64, f64) = (
            f[f.len() - 3].parse().unwrap(),
            f[f.len() - 2].parse().unwrap(),
            f[f.len() - 1].parse().unwrap(),
        );
        let peak_m: f64 = f[4].parse().unwrap();
        assert!((km * 1000.0 - peak_m).abs() < 0.01, "{r}");
        // the simulated network's lines run east from 11 E, 48 N
        assert!((11.0..11.1).contains(&lon) && (47.99..48.01).contains(&lat), "{r}");
        tracks.insert(f[f.len() - 4].to_string());
    }
    assert_eq!(tracks.len(), 2, "defects found on both tracks: {csv}");
    // every row of a fused profile names its line and track
    let file = std::fs::File::open(root.join(format!("ingest/{night}/estimates/west.track-2.parquet"))).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let mut rows = 0;
    for batch in reader {
        let batch = batch.unwrap();
        for (name, want) in [("line", "west"), ("track", "2")] {
            let col =
                arrow::compute::cast(batch.column_by_name(name).unwrap(), &arrow::datatypes::DataType::Utf8).unwrap();
            let col = col.as_any().downcast_ref::<arrow::array::StringArray>().unwrap();
            assert!(col.iter().all(|v| v == Some(want)), "{name}");
        }
        rows += batch.num_rows();
    }
    assert!(rows > 10_000, "{rows} rows");
}
