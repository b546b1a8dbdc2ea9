//! `fleetgeom ingest` end to end on raw runs the simulator wrote (issue
//! #33): a run's rows on a drifting logger clock with jitter, drops and a
//! gap, its sensors mounted a few degrees off, single-frequency GNSS with a
//! wandering bias and a 350 m tunnel, an odometer 1.5 % long, laid on a
//! double-track line with a crossover and a siding. What comes out is
//! scored against what the simulator hid: the track, the leading
//! wheelset's chainage, the mounting angles, the direction and the leading
//! end, and the channels themselves.

use fleetgeom::data::network::Network;
use fleetgeom::data::raw::write_raw_run;
use fleetgeom::data::resample::interp;
use fleetgeom::data::table::Table;
use fleetgeom::data::{Recording, Track};
use fleetgeom::sim::raw::{double_track, raw_run, RawSpec, RawTruth};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{synthesize, Spectrum, SynthConfig};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn binary() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_fleetgeom"))
}

fn network() -> Network {
    double_track("west", [11.0, 48.0], 60.0, 6000.0, 12.0).unwrap()
}

fn track(seed: u64, length_m: f64) -> Track {
    let mut cfg = SynthConfig::new(Spectrum::Fra6, length_m, seed);
    cfg.wavelength_max_m = 100.0;
    let mut t = synthesize(&cfg).unwrap();
    for c in [&mut t.lat_left, &mut t.lat_right, &mut t.vert_left, &mut t.vert_right] {
        for (i, v) in c.iter_mut().enumerate() {
            *v *= 0.5 * ((i as f64 * t.dx - 60.0) / 40.0).clamp(0.0, 1.0);
        }
    }
    t
}

/// A run that speeds up, cruises and slows down (the accelerations the
/// mounting needs), 3.5 km at 200 Hz.
fn simulated(run_id: &str, seed: u64) -> Recording {
    simulated_with(
        run_id,
        seed,
        vec![[50.0, 12.0], [600.0, 30.0], [3000.0, 30.0], [3550.0, 12.0]],
        3500.0,
    )
}

fn deviations() -> BTreeMap<String, [f64; 3]> {
    BTreeMap::from([
        ("left".to_string(), [3.0, -4.0, 5.0]),
        ("right".to_string(), [-2.0, 1.5, -3.0]),
    ])
}

fn ingest(args: &[&Path]) -> Output {
    let mut c = Command::new(binary());
    c.arg("--quiet").arg("ingest");
    for (flag, v) in ["--network", "--raw", "--out", "--json"].iter().zip(args) {
        c.arg(flag).arg(v);
    }
    c.output().unwrap()
}

/// The pieces written for a run, read as tables, in file order.
fn pieces(fleet: &Path) -> Vec<Table> {
    let walk =
        fleetgeom::data::walk::walk_folder(fleet, |_, _| true, |p| p.extension().is_some_and(|e| e == "parquet"));
    walk.files.iter().map(|f| Table::read(f, None, &[]).unwrap()).collect()
}

fn start_utc(t: &Table) -> f64 {
    let s = &t.meta["start_utc"];
    let d = chrono::DateTime::parse_from_rfc3339(s).unwrap();
    d.timestamp_millis() as f64 / 1000.0
}

/// RMS of the chainage error over a piece, and the worst error.
fn x_error(t: &Table, truth: &RawTruth) -> (f64, f64, usize) {
    let t0 = start_utc(t);
    let mut t = Table::read(&t.path, Some(&["t", "x"]), &[]).unwrap();
    let time = t.take("t").unwrap();
    let x = t.take("x").unwrap();
    let errs: Vec<f64> = time.iter().zip(&x).map(|(s, x)| x - truth.x_at(t0 + s)).collect();
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    let worst = errs.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    (rms, worst, errs.len())
}

struct Ingested {
    tables: Vec<Table>,
    report: serde_json::Value,
    truth: RawTruth,
}

fn ingest_one(root: &Path, spec: &RawSpec, rec: &Recording) -> Ingested {
    let net = network();
    let (mut raw, truth) = raw_run(rec, &net, spec).unwrap();
    raw.dir = root.join("raw").join(&rec.meta.run_id);
    write_raw_run(&raw.dir, &raw).unwrap();
    let net_path = root.join("net.geojson");
    std::fs::write(&net_path, net.to_geojson()).unwrap();
    let fleet = root.join("fleet");
    let json = root.join("report.json");
    let o = ingest(&[&net_path, &root.join("raw"), &fleet, &json]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    Ingested {
        tables: pieces(&fleet),
        report,
        truth,
    }
}

#[test]
fn a_single_frequency_run_lands_on_its_track_within_a_metre() {
    let dir = tempfile::tempdir().unwrap();
    let rec = simulated("r1", 3);
    let spec = RawSpec {
        track: 0,
        along0_m: 800.0,
        deviation_deg: deviations(),
        gaps_s: vec![[70.0, 72.0]],
        tunnels_m: vec![[2600.0, 2950.0]],
        seed: 5,
        ..RawSpec::default()
    };
    let mut got = ingest_one(dir.path(), &spec, &rec);
    // the 2 s gap splits the run in two; no sample is invented in it
    assert_eq!(got.tables.len(), 2, "{:?}", got.report);
    let mut all = (0.0, 0usize);
    for t in &mut got.tables {
        assert_eq!(t.meta["line"], "west");
        assert_eq!(t.meta["track"], "1", "the run was on track 1, 4 m from track 2");
        assert_eq!(t.meta["direction"], "increasing");
        assert_eq!(t.meta["leading_end"], "A");
        let (rms, worst, n) = x_error(t, &got.truth);
        eprintln!("piece: {n} samples, x error rms {rms:.3} m, worst {worst:.3} m");
        all.0 += rms * rms * n as f64;
        all.1 += n;
        assert!(worst < 3.0, "worst x error {worst:.2} m (tunnel included)");
    }
    let rms = (all.0 / all.1 as f64).sqrt();
    assert!(rms <= 1.0, "x error {rms:.3} m RMS over the run");
    let run = &got.report["runs"][0];
    for (name, want) in deviations() {
        let est = &run["mounting_deg"][&name];
        for k in 0..3 {
            let e = est[k].as_f64().unwrap();
            eprintln!("{name} angle {k}: {e:.3} degrees against {}", want[k]);
            assert!(
                (e - want[k]).abs() <= 0.5,
                "{name} angle {k}: {e:.2} against {}",
                want[k]
            );
        }
    }
    let drift = run["clock_drift_ppm"].as_f64().unwrap();
    eprintln!("clock drift {drift:.1} ppm against 6000");
    assert!((drift - 6000.0).abs() < 50.0, "clock drift {drift} ppm against 6000");
}

#[test]
fn a_run_against_the_km_with_end_b_leading_and_rtk_is_placed_to_a_third_of_a_metre() {
    let dir = tempfile::tempdir().unwrap();
    let rec = simulated("r2", 4);
    let spec = RawSpec {
        track: 1,
        along0_m: 5200.0,
        sign: -1.0,
        leading_end: 'B',
        fix: 4,
        deviation_deg: deviations(),
        odometer_scale: None,
        seed: 6,
        ..RawSpec::default()
    };
    let mut got = ingest_one(dir.path(), &spec, &rec);
    assert_eq!(got.tables.len(), 1, "{:?}", got.report);
    let t = &mut got.tables[0];
    assert_eq!(t.meta["track"], "2");
    assert_eq!(t.meta["direction"], "decreasing");
    assert_eq!(t.meta["leading_end"], "B");
    let (rms, worst, _) = x_error(t, &got.truth);
    eprintln!("RTK, decreasing, end B: x error rms {rms:.3} m, worst {worst:.3} m");
    assert!(rms <= 0.3, "x error {rms:.3} m RMS with RTK fixes");
    // with end B leading the sensor on the body's left is on the travel
    // frame's right: its channels and position say so
    let sensors: BTreeMap<String, Vec<f64>> = serde_json::from_str(&t.meta["sensors"]).unwrap();
    assert!(sensors.contains_key("left") && sensors.contains_key("right"));
    let ch = t.take("acc_vert_left").unwrap();
    let t0 = start_utc(t) - got.truth.utc0;
    let time = t.take("t").unwrap();
    let want: Vec<f64> = time
        .iter()
        .map(|s| interp(&rec.t, &rec.acc["acc_vert_left"], t0 + s))
        .collect();
    let err = rms_of(ch.iter().zip(&want).map(|(a, b)| a - b));
    let sig = rms_of(want.iter().copied());
    eprintln!("acc_vert_left: error {err:.4} m/s^2 rms against a signal of {sig:.4}");
    assert!(
        err < 0.1 * sig,
        "acc_vert_left off by {err:.4} m/s^2 rms (signal {sig:.4})"
    );
}

fn rms_of(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n.max(1) as f64).sqrt()
}

/// A simulated run of `length_m` with the given speed profile (m from 50).
fn simulated_with(run_id: &str, seed: u64, points: Vec<[f64; 2]>, length_m: f64) -> Recording {
    let veh = fleetgeom::vehicle::preset("e2").unwrap();
    let rc = RunConfig {
        speed_points: Some(points),
        start_m: 50.0,
        length_m,
        sample_rate_hz: 200.0,
        noise_ug_rthz: 30.0,
        seed,
        vehicle_id: "car-7".into(),
        line: "sim".into(),
        date: "2027-01-01".into(),
        run_id: run_id.into(),
        ..RunConfig::default()
    };
    simulate(&track(seed, length_m + 200.0), &veh, &rc).unwrap()
}

/// A shuttle: out along track 1 with end A leading, slowing to a stand of
/// 20 s, and back with end B leading, in one raw run (one logger, one
/// clock, one odometer counting on). It is cut at the stand into two legs,
/// each ingested on its own: the first increasing with end A leading, the
/// second decreasing with end B leading, both placed within a metre.
#[test]
fn a_run_that_reverses_is_ingested_leg_by_leg() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let net = network();
    let track1 = net.find("west", "1").unwrap();
    let g = fleetgeom::vehicle::preset("e2").unwrap().geometry;
    let lead_m = g.semi_bogie_spacing + g.semi_wheelbase;
    let out = simulated_with(
        "shuttle",
        8,
        vec![[50.0, 12.0], [500.0, 25.0], [1700.0, 25.0], [2050.0, 2.0]],
        2000.0,
    );
    let back = simulated_with(
        "shuttle",
        9,
        vec![[50.0, 2.0], [400.0, 25.0], [1600.0, 25.0], [2050.0, 12.0]],
        2000.0,
    );
    let stand_s = 20.0;
    let first = RawSpec {
        track: track1,
        along0_m: 800.0,
        deviation_deg: deviations(),
        seed: 11,
        ..RawSpec::default()
    };
    let t1 = (out.len() - 1) as f64 / out.meta.sample_rate_hz;
    let (mut raw, truth1) = raw_run(&out, &net, &first).unwrap();
    // the way back: the train's other end leads, its leading wheelset at
    // the far end of the car from where the way out ended
    let along_end = 800.0 + (out.x[out.len() - 1] - out.x[0]);
    let second = RawSpec {
        along0_m: along_end - 2.0 * lead_m,
        sign: -1.0,
        leading_end: 'B',
        utc0: first.utc0 + t1 + stand_s,
        clock_offset_s: first.clock_offset_s + (1.0 + first.clock_drift) * (t1 + stand_s),
        seed: 12,
        ..first.clone()
    };
    let (raw2, truth2) = raw_run(&back, &net, &second).unwrap();
    // the stand: fixes at rest where the way out ended, no IMU rows
    let [lon, lat] = net.position(track1, along_end - lead_m);
    for k in 1..(10.0 * stand_s) as usize {
        let tau = t1 + 0.1 * k as f64;
        let g = &mut raw.gnss;
        g.t.push(first.clock_offset_s + (1.0 + first.clock_drift) * tau);
        g.utc_s.push(first.utc0 + tau);
        g.lat.push(lat);
        g.lon.push(lon);
        g.speed_mps.push(0.0);
        g.fix.push(1);
        if let Some(h) = g.hdop.as_mut() {
            h.push(1.0);
        }
    }
    raw.imu.t.extend(&raw2.imu.t);
    for (name, axes) in raw.imu.axes.iter_mut() {
        for (a, b) in axes.iter_mut().zip(&raw2.imu.axes[name]) {
            a.extend(b);
        }
    }
    let g2 = &raw2.gnss;
    raw.gnss.t.extend(&g2.t);
    raw.gnss.utc_s.extend(&g2.utc_s);
    raw.gnss.lat.extend(&g2.lat);
    raw.gnss.lon.extend(&g2.lon);
    raw.gnss.speed_mps.extend(&g2.speed_mps);
    raw.gnss.fix.extend(&g2.fix);
    if let (Some(h), Some(h2)) = (raw.gnss.hdop.as_mut(), g2.hdop.as_ref()) {
        h.extend(h2);
    }
    let (odo, odo2) = (raw.odometer.as_mut().unwrap(), raw2.odometer.as_ref().unwrap());
    let counted = *odo.distance_m.last().unwrap();
    odo.t.extend(&odo2.t);
    odo.distance_m.extend(odo2.distance_m.iter().map(|d| counted + d));
    raw.dir = root.join("raw/shuttle");
    write_raw_run(&raw.dir, &raw).unwrap();
    let net_path = root.join("net.geojson");
    std::fs::write(&net_path, net.to_geojson()).unwrap();
    let o = ingest(&[
        &net_path,
        &root.join("raw"),
        &root.join("fleet"),
        &root.join("report.json"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("shuttle 1/2") && stdout.contains("shuttle 2/2"),
        "{stdout}"
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(root.join("report.json")).unwrap()).unwrap();
    let legs = report["runs"].as_array().unwrap();
    assert_eq!(legs.len(), 2, "{report}");
    for (leg, (lead, direction, truth)) in legs
        .iter()
        .zip([("A", "increasing", &truth1), ("B", "decreasing", &truth2)])
    {
        assert_eq!(leg["leading_end"], lead, "{leg}");
        assert_eq!(leg["legs"], 2);
        for piece in leg["pieces"].as_array().unwrap() {
            assert_eq!(piece["direction"], direction, "{piece}");
            assert_eq!(piece["track"], "1", "{piece}");
            let t = Table::read(Path::new(piece["file"].as_str().unwrap()), None, &[]).unwrap();
            let (rms, worst, n) = x_error(&t, truth);
            eprintln!("leg {lead}: {n} samples, x error rms {rms:.3} m, worst {worst:.3} m");
            assert!(
                rms <= 1.0 && worst < 3.0,
                "leg {lead}: x error {rms:.3} m RMS, worst {worst:.3} m"
            );
        }
    }
}
