//! `fleetgeom ingest` on bad raw runs and bad networks (issue #33 item 4):
//! each bad run is named on one line with what is wrong and skipped, the
//! good ones go on, the command fails (exit 1) only when nothing was
//! ingested; a bad network is one line and exit 1; outputs over inputs are
//! refused and change nothing. A run written as CSV, and one whose GNSS
//! table pyarrow wrote with an integer `fix`, read like our Parquet.

use fleetgeom::data::network::Network;
use fleetgeom::data::raw::{write_raw_run, RawRun, RUN_JSON};
use fleetgeom::data::Track;
use fleetgeom::sim::raw::{double_track, raw_run, RawSpec};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{synthesize, Spectrum, SynthConfig};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn network() -> Network {
    double_track("west", [11.0, 48.0], 60.0, 3000.0, 0.0).unwrap()
}

/// One good raw run (1 km, speeding up and slowing down), made once.
fn good() -> &'static RawRun {
    static RUN: OnceLock<RawRun> = OnceLock::new();
    RUN.get_or_init(|| {
        let mut cfg = SynthConfig::new(Spectrum::Fra6, 1300.0, 2);
        cfg.wavelength_max_m = 100.0;
        let track: Track = synthesize(&cfg).unwrap();
        let rc = RunConfig {
            speed_points: Some(vec![[50.0, 10.0], [350.0, 25.0], [750.0, 25.0], [1050.0, 10.0]]),
            start_m: 50.0,
            length_m: 1000.0,
            sample_rate_hz: 100.0,
            vehicle_id: "car-1".into(),
            date: "2027-01-01".into(),
            run_id: "good".into(),
            ..RunConfig::default()
        };
        let rec = simulate(&track, &fleetgeom::vehicle::preset("e2").unwrap(), &rc).unwrap();
        let spec = RawSpec {
            imu_rate_hz: 100.0,
            along0_m: 500.0,
            ..RawSpec::default()
        };
        raw_run(&rec, &network(), &spec).unwrap().0
    })
}

fn write(root: &Path, name: &str, change: impl FnOnce(&mut RawRun)) -> PathBuf {
    let mut r = good().clone();
    r.info.run_id = name.into();
    change(&mut r);
    let dir = root.join("raw").join(name);
    write_raw_run(&dir, &r).unwrap();
    dir
}

fn ingest(root: &Path, network: &Path, out: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .current_dir(root)
        .arg("--quiet")
        .arg("ingest")
        .arg("--network")
        .arg(network)
        .args(["--raw", "raw", "--out", out])
        .output()
        .unwrap()
}

fn net_file(root: &Path) -> PathBuf {
    let p = root.join("net.geojson");
    std::fs::write(&p, network().to_geojson()).unwrap();
    p
}

fn skipped_lines(stderr: &str) -> Vec<String> {
    stderr
        .lines()
        .filter(|l| l.starts_with("skipped "))
        .map(str::to_string)
        .collect()
}

#[test]
fn bad_runs_are_named_and_skipped_and_the_good_ones_go_on() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let net = net_file(root);
    write(root, "good", |_| {});
    // (run, what its line must say)
    let mut cases: Vec<(&str, &str)> = Vec::new();
    let broken = write(root, "broken-json", |_| {});
    std::fs::write(broken.join(RUN_JSON), "{ not json").unwrap();
    cases.push(("broken-json", "run.json"));
    let no_imu = write(root, "no-imu", |_| {});
    std::fs::remove_file(no_imu.join("imu.parquet")).unwrap();
    cases.push(("no-imu", "imu"));
    write(root, "empty-gnss", |r| {
        let g = &mut r.gnss;
        for c in [&mut g.t, &mut g.utc_s, &mut g.lat, &mut g.lon, &mut g.speed_mps] {
            c.clear();
        }
        g.fix.clear();
        g.hdop = None;
    });
    cases.push(("empty-gnss", "gnss.parquet"));
    write(root, "time-goes-back", |r| {
        let k = r.imu.t.len() / 2;
        r.imu.t[k] = r.imu.t[k - 1] - 0.5;
    });
    cases.push(("time-goes-back", "goes back"));
    write(root, "no-fix", |r| r.gnss.fix.iter_mut().for_each(|q| *q = 0));
    cases.push(("no-fix", "fix"));
    // 70 m to the left of the line (bearing 60 degrees), GNSS noise and all
    write(root, "off-network", |r| {
        let (m_lon, m_lat) = fleetgeom::data::network::metres_per_degree(48.0);
        let left = (-30.0f64).to_radians();
        r.gnss.lat.iter_mut().for_each(|v| *v += 70.0 * left.cos() / m_lat);
        r.gnss.lon.iter_mut().for_each(|v| *v += 70.0 * left.sin() / m_lon);
    });
    cases.push(("off-network", "not on the network"));
    write(root, "unknown-vehicle", |r| r.info.vehicle_type = "zeppelin".into());
    cases.push(("unknown-vehicle", "zeppelin"));
    // a copy of the good run in another folder: the same recording name
    let copy = root.join("raw/twin-of-good");
    std::fs::create_dir_all(&copy).unwrap();
    for f in std::fs::read_dir(root.join("raw/good")).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, copy.join(f.file_name().unwrap())).unwrap();
    }
    cases.push(("twin-of-good", "the same date, vehicle and run id"));
    write(root, "bad-rotation", |r| {
        r.info.sensors.values_mut().for_each(|s| s.rotation[0][0] = 2.0)
    });
    cases.push(("bad-rotation", "rotation"));
    // ids that would name files outside the fleet
    write(root, "escaping-run-id", |r| r.info.run_id = "../../escaped".into());
    cases.push(("escaping-run-id", "run_id"));
    write(root, "escaping-vehicle", |r| r.info.vehicle_id = "a/b".into());
    cases.push(("escaping-vehicle", "vehicle_id"));

    let o = ingest(root, &net, "fleet");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    let lines = skipped_lines(&stderr);
    assert_eq!(lines.len(), cases.len(), "{stderr}");
    for (run, says) in cases {
        let line = lines
            .iter()
            .find(|l| l.contains(&format!("raw/{run}")))
            .unwrap_or_else(|| panic!("no line names {run}:\n{stderr}"));
        assert!(line.contains(says), "{run}: `{line}` does not say `{says}`");
    }
    let written = fleetgeom::data::scan_fleet(&root.join("fleet"), &Default::default()).unwrap();
    assert_eq!(written.entries.len(), 1, "only the good run is written");
    assert!(written.entries[0].path.ends_with("good.parquet"));
    assert!(!root.join("escaped.parquet").exists() && !dir.path().join("../escaped.parquet").exists());
}

#[test]
fn nothing_ingested_is_exit_1_and_a_bad_network_is_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let net = net_file(root);
    write(root, "no-fix", |r| r.gnss.fix.iter_mut().for_each(|q| *q = 0));
    let o = ingest(root, &net, "fleet");
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));

    std::fs::remove_dir_all(root.join("raw")).unwrap();
    write(root, "good", |_| {});
    let bad = root.join("bad.geojson");
    std::fs::write(&bad, "[1, 2").unwrap();
    // the same track twice, the copy 500 m away: unconnected duplicates
    let mut dup = network();
    let mut copy = dup.tracks[0].clone();
    copy.points.iter_mut().for_each(|p| p[1] += 0.005);
    dup.tracks.push(copy);
    let dup_path = root.join("dup.geojson");
    std::fs::write(&dup_path, dup.to_geojson()).unwrap();
    for (file, says) in [(&bad, "bad.geojson"), (&dup_path, "dup.geojson")] {
        let o = ingest(root, file, "fleet2");
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
        assert!(stderr.contains(says), "{stderr}");
        assert!(!root.join("fleet2").exists());
    }
}

#[test]
fn outputs_over_inputs_are_refused_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let net = net_file(root);
    write(root, "good", |_| {});
    std::fs::create_dir(root.join("precious")).unwrap();
    std::fs::write(root.join("precious/notes.txt"), "mine").unwrap();
    let before = std::fs::read(&net).unwrap();
    for out in ["raw", "raw/inside", "net.geojson", "precious"] {
        let o = ingest(root, &net, out);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{out}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "{out}: {stderr}");
        assert!(stderr.contains(out), "{out}: {stderr}");
    }
    assert_eq!(std::fs::read(&net).unwrap(), before);
    assert!(!root.join("raw/inside").exists());
    assert_eq!(
        std::fs::read_to_string(root.join("precious/notes.txt")).unwrap(),
        "mine"
    );
}

#[test]
fn a_run_written_as_csv_or_by_pyarrow_reads_like_ours() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let net = net_file(root);
    let csv_dir = write(root, "as-csv", |_| {});
    let r = good();
    let mut imu = String::from("t");
    let names: Vec<&String> = r.imu.axes.keys().collect();
    for n in &names {
        imu.push_str(&format!(",{n}_x,{n}_y,{n}_z"));
    }
    imu.push('\n');
    for k in 0..r.imu.t.len() {
        imu.push_str(&format!("{}", r.imu.t[k]));
        for n in &names {
            for a in &r.imu.axes[*n] {
                imu.push_str(&format!(",{}", a[k]));
            }
        }
        imu.push('\n');
    }
    let g = &r.gnss;
    let mut gnss = String::from("t,utc_s,lat,lon,speed_mps,fix\n");
    for k in 0..g.t.len() {
        let (lat, lon) = if g.fix[k] > 0 {
            (g.lat[k].to_string(), g.lon[k].to_string())
        } else {
            (String::new(), String::new())
        };
        gnss.push_str(&format!(
            "{},{},{lat},{lon},{},{}\n",
            g.t[k], g.utc_s[k], g.speed_mps[k], g.fix[k]
        ));
    }
    for f in ["imu.parquet", "gnss.parquet"] {
        std::fs::remove_file(csv_dir.join(f)).unwrap();
    }
    std::fs::write(csv_dir.join("imu.csv"), imu).unwrap();
    std::fs::write(csv_dir.join("gnss.csv"), gnss).unwrap();

    // pyarrow rewrites the GNSS table of a second run with `fix` as int8
    let py_dir = write(root, "by-pyarrow", |_| {});
    let script = "import pyarrow.parquet as pq, pyarrow as pa, sys\n\
        t = pq.read_table(sys.argv[1])\n\
        i = t.schema.get_field_index('fix')\n\
        t = t.set_column(i, 'fix', t.column('fix').cast(pa.int8()))\n\
        pq.write_table(t, sys.argv[1])\n";
    let py = Command::new("python3")
        .args(["-c", script])
        .arg(py_dir.join("gnss.parquet"))
        .output()
        .expect("python3 runs");
    assert!(py.status.success(), "pyarrow: {}", String::from_utf8_lossy(&py.stderr));

    let o = ingest(root, &net, "fleet");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(skipped_lines(&stderr).is_empty(), "{stderr}");
    let written = fleetgeom::data::scan_fleet(&root.join("fleet"), &Default::default()).unwrap();
    assert_eq!(written.entries.len(), 2, "{stderr}");
}

#[test]
fn a_job_over_the_memory_limit_is_refused_before_reading() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let net = net_file(root);
    let run = write(root, "good", |_| {});
    let o = Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .current_dir(root)
        .args(["--quiet", "--max-memory", "1000000", "ingest", "--network"])
        .arg(&net)
        .args(["--raw", "raw", "--out", "fleet"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    let imu = run.join("imu.parquet");
    assert!(
        stderr.contains(&*imu.to_string_lossy()) || stderr.contains("raw/good/imu.parquet"),
        "{stderr}"
    );
    assert!(stderr.contains("needs about"), "{stderr}");
    assert!(!root.join("fleet").exists());
}
