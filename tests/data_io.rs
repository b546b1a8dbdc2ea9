//! Round trips of the file formats and one test per kind of bad input; the
//! corrupt files are built here.

use arrow::array::{ArrayRef, Float64Array, Int64Array};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use fleetgeom::data::table::{write_table, Column};
use fleetgeom::data::*;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

fn sample_recording(n: usize) -> Recording {
    let rate = 200.0;
    let t: Vec<f64> = (0..n).map(|i| i as f64 / rate).collect();
    let x: Vec<f64> = t.iter().map(|s| 100.0 + 20.0 * s).collect();
    let mut acc = BTreeMap::new();
    for (k, name) in ["acc_lat_left", "acc_vert_left", "acc_vert_right", "acc_vert_right_rear"]
        .iter()
        .enumerate()
    {
        acc.insert(name.to_string(), t.iter().map(|s| (s * (k + 1) as f64).sin()).collect());
    }
    let mut sensors = BTreeMap::new();
    sensors.insert("acc_lat_left".to_string(), [8.75, 1.2, 0.0].into());
    Recording {
        meta: RecordingMeta {
            sample_rate_hz: rate,
            vehicle_id: "E2-1001".into(),
            vehicle_type: "e2".into(),
            mass_kg: 52_000.0,
            line: "chuo".into(),
            direction: "up".into(),
            date: "2026-12-01".into(),
            run_id: "r001".into(),
            sensors,
            ..RecordingMeta::default()
        },
        x_reported: Some(x.iter().map(|v| v * 1.001).collect()),
        speed: vec![20.0; n],
        truth: Some(Truth {
            lat_left: t.iter().map(|s| s.cos()).collect(),
            lat_right: t.iter().map(|s| 2.0 * s.cos()).collect(),
            vert_left: t.iter().map(|s| 3.0 * s.cos()).collect(),
            vert_right: t.iter().map(|s| 4.0 * s.cos()).collect(),
        }),
        t,
        x,
        acc,
    }
}

#[test]
fn recording_round_trip_keeps_columns_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.parquet");
    // More rows than one row group, so reading is parallel over groups.
    let rec = sample_recording(150_000);
    write_recording(&p, &rec).unwrap();
    let back = read_recording(&p, Projection::All).unwrap();
    assert_eq!(back, rec);
    let no_truth = read_recording(&p, Projection::NoTruth).unwrap();
    assert!(no_truth.truth.is_none());
    assert_eq!(no_truth.acc, rec.acc);
    // No temporary file is left behind.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
}

#[test]
fn track_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.parquet");
    let n = 1000;
    let mut meta = BTreeMap::new();
    meta.insert("spectrum".to_string(), "fra4".to_string());
    let tr = Track {
        x0: 0.0,
        dx: 0.25,
        lat_left: (0..n).map(|i| (i as f64 * 0.1).sin()).collect(),
        lat_right: (0..n).map(|i| (i as f64 * 0.2).sin()).collect(),
        vert_left: (0..n).map(|i| (i as f64 * 0.3).sin()).collect(),
        vert_right: (0..n).map(|i| (i as f64 * 0.4).sin()).collect(),
        curvature: Vec::new(),
        cant_mm: Vec::new(),
        meta,
    };
    write_track(&p, &tr).unwrap();
    let back = read_track(&p).unwrap();
    assert_eq!(back.lat_left, tr.lat_left);
    assert_eq!(back.vert_right, tr.vert_right);
    assert!((back.dx - 0.25).abs() < 1e-12);
    assert_eq!(back.meta.get("spectrum").map(|s| s.as_str()), Some("fra4"));
    assert!(read_recording(&p, Projection::All)
        .unwrap_err()
        .to_string()
        .contains("fleetgeom.kind"));
}

/// A curved, canted track keeps its shape through its file; a straight,
/// level one is written without the two columns, as older files are, and
/// reads back straight; one shape column without the other is refused.
#[test]
fn a_curved_track_keeps_its_shape_and_a_straight_one_writes_no_shape_columns() {
    let dir = tempfile::tempdir().unwrap();
    let n = 800;
    let mut tr = Track {
        x0: 10.0,
        dx: 0.5,
        lat_left: vec![0.1; n],
        lat_right: vec![0.2; n],
        vert_left: vec![0.3; n],
        vert_right: vec![0.4; n],
        curvature: Vec::new(),
        cant_mm: Vec::new(),
        meta: BTreeMap::new(),
    };
    let straight = dir.path().join("straight.parquet");
    write_track(&straight, &tr).unwrap();
    let cols = |p: &std::path::Path| -> Vec<String> {
        let f = std::fs::File::open(p).unwrap();
        let r = parquet::file::reader::SerializedFileReader::new(f).unwrap();
        use parquet::file::reader::FileReader;
        r.metadata()
            .file_metadata()
            .schema_descr()
            .columns()
            .iter()
            .map(|c| c.name().to_string())
            .collect()
    };
    assert!(!cols(&straight).iter().any(|c| c == "curvature" || c == "cant_mm"));
    assert!(read_track(&straight).unwrap().is_straight());

    tr.curvature = (0..n).map(|i| -1.0 / 900.0 * (i as f64 / n as f64)).collect();
    tr.cant_mm = (0..n).map(|i| 90.0 * (i as f64 / n as f64)).collect();
    let curved = dir.path().join("curved.parquet");
    write_track(&curved, &tr).unwrap();
    let back = read_track(&curved).unwrap();
    assert_eq!(
        (back.curvature.clone(), back.cant_mm.clone()),
        (tr.curvature.clone(), tr.cant_mm.clone())
    );
    assert_eq!(back.shape_at(10.0 + 0.5 * 400.0), (tr.curvature[400], tr.cant_mm[400]));

    // a cant without its curvature: the file is refused, naming the column
    let x: Vec<f64> = (0..n).map(|i| tr.x(i)).collect();
    let half = dir.path().join("half.parquet");
    let mut meta = BTreeMap::new();
    meta.insert("fleetgeom.kind".to_string(), "track".to_string());
    meta.insert("fleetgeom.schema".to_string(), "1".to_string());
    fleetgeom::data::table::write_table(
        &half,
        &[
            fleetgeom::data::table::Column::new("x", &x),
            fleetgeom::data::table::Column::new("lat_left", &tr.lat_left),
            fleetgeom::data::table::Column::new("lat_right", &tr.lat_right),
            fleetgeom::data::table::Column::new("vert_left", &tr.vert_left),
            fleetgeom::data::table::Column::new("vert_right", &tr.vert_right),
            fleetgeom::data::table::Column::new("cant_mm", &tr.cant_mm),
        ],
        &meta,
    )
    .unwrap();
    let e = read_track(&half).unwrap_err().to_string();
    assert!(e.contains("curvature") && e.contains("half.parquet"), "{e}");
}

/// Writes a recording, then lets `spoil` change one column or metadata item.
fn spoiled(
    dir: &Path,
    name: &str,
    spoil: impl FnOnce(&mut Columns, &mut BTreeMap<String, String>),
) -> std::path::PathBuf {
    let rec = sample_recording(100);
    let p = dir.join(name);
    write_recording(&p, &rec).unwrap();
    let mut t = table_of(&p);
    spoil(&mut t.0, &mut t.1);
    let cols: Vec<Column> = t.0.iter().map(|(n, v)| Column::new(n, v)).collect();
    write_table(&p, &cols, &t.1).unwrap();
    p
}

/// Named columns and file metadata, as a test edits them.
type Columns = Vec<(String, Vec<f64>)>;

fn table_of(p: &Path) -> (Columns, BTreeMap<String, String>) {
    let mut t = table::Table::read(p, None, &[]).unwrap();
    let names: Vec<String> = t.names().map(|s| s.to_string()).collect();
    let cols = names.iter().map(|n| (n.clone(), t.take(n).unwrap())).collect();
    let meta = t.meta.clone();
    (cols, meta)
}

fn err_of(p: &Path) -> String {
    read_recording(p, Projection::All).unwrap_err().to_string()
}

#[test]
fn bad_inputs_give_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();

    let p = spoiled(d, "missing.parquet", |c, _| c.retain(|(n, _)| n != "acc_vert_left"));
    let e = err_of(&p);
    assert!(
        e.contains("missing.parquet") && e.contains("missing column `acc_vert_left`"),
        "{e}"
    );

    let p = spoiled(d, "nan.parquet", |c, _| {
        c.iter_mut().find(|(n, _)| n == "speed").unwrap().1[7] = f64::NAN
    });
    let e = err_of(&p);
    assert!(e.contains("column `speed` row 7") && e.contains("not finite"), "{e}");

    let p = spoiled(d, "inf.parquet", |c, _| {
        c.iter_mut().find(|(n, _)| n == "acc_lat_left").unwrap().1[3] = f64::INFINITY
    });
    assert!(err_of(&p).contains("column `acc_lat_left` row 3"));

    let p = spoiled(d, "jitter.parquet", |c, _| {
        c.iter_mut().find(|(n, _)| n == "t").unwrap().1[50] += 0.002
    });
    let e = err_of(&p);
    assert!(e.contains("column `t`") && e.contains("non-uniform"), "{e}");

    let p = spoiled(d, "backwards.parquet", |c, _| {
        c.iter_mut().find(|(n, _)| n == "x").unwrap().1[20] = 0.0
    });
    let e = err_of(&p);
    assert!(e.contains("column `x` row 20") && e.contains("decreases"), "{e}");

    let p = spoiled(d, "schema.parquet", |_, m| {
        m.insert("fleetgeom.schema".into(), "7".into());
    });
    assert!(err_of(&p).contains("unknown schema version `7`"));

    let p = spoiled(d, "rate.parquet", |_, m| {
        m.insert("sample_rate_hz".into(), "100".into());
    });
    assert!(err_of(&p).contains("sample_rate_hz"));

    let p = spoiled(d, "empty.parquet", |c, _| c.iter_mut().for_each(|(_, v)| v.clear()));
    assert!(err_of(&p).contains("no rows"), "{}", err_of(&p));

    // Mistyped column: integers where f64 is expected.
    let p = d.join("typed.parquet");
    let (cols, meta) = table_of(&spoiled(d, "base.parquet", |_, _| {}));
    let mut fields = Vec::new();
    let mut arrays: Vec<ArrayRef> = Vec::new();
    for (n, v) in &cols {
        if n == "x" {
            fields.push(Field::new(n, DataType::Int64, false));
            arrays.push(Arc::new(Int64Array::from(
                v.iter().map(|x| *x as i64).collect::<Vec<_>>(),
            )));
        } else {
            fields.push(Field::new(n, DataType::Float64, false));
            arrays.push(Arc::new(Float64Array::from(v.clone())));
        }
    }
    let schema = Arc::new(Schema::new_with_metadata(
        fields,
        meta.into_iter().collect::<HashMap<_, _>>(),
    ));
    let batch = RecordBatch::try_new(schema.clone(), arrays).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&p).unwrap(), schema, None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    let e = err_of(&p);
    assert!(e.contains("column `x` has type Int64"), "{e}");

    // Truncated and non-Parquet files.
    let good = d.join("base.parquet");
    let bytes = std::fs::read(&good).unwrap();
    let p = d.join("truncated.parquet");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    assert!(err_of(&p).contains("not a readable Parquet file"));
    let p = d.join("text.parquet");
    std::fs::write(&p, "t,x\n0,0\n").unwrap();
    assert!(err_of(&p).contains("text.parquet: not a readable Parquet file"));
    let e = err_of(&d.join("absent.parquet"));
    assert!(e.contains("absent.parquet"), "{e}");
}

#[test]
fn fleet_scan_lists_layout_errors_and_filters() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let mut rec = sample_recording(50);
    for (line, date, veh) in [
        ("a", "2026-12-01", "v1"),
        ("a", "2026-12-02", "v1"),
        ("b", "2026-12-01", "v2"),
    ] {
        rec.meta.line = line.into();
        rec.meta.date = date.into();
        rec.meta.vehicle_id = veh.into();
        let p = write_to_fleet(root, &rec).unwrap();
        assert!(p.ends_with(format!("line={line}/date={date}/vehicle={veh}/r001.parquet")));
    }
    std::fs::create_dir_all(root.join("line=a/date=yesterday/vehicle=v1")).unwrap();
    std::fs::write(root.join("line=a/date=yesterday/vehicle=v1/x.parquet"), b"junk").unwrap();
    std::fs::write(root.join("stray.parquet"), b"junk").unwrap();
    let all = scan_fleet(root, &FleetFilter::default()).unwrap();
    assert_eq!(all.entries.len(), 3);
    assert_eq!(all.rejected.len(), 2, "{:?}", all.rejected);
    assert!(all.rejected.iter().any(|(_, why)| why.contains("not YYYY-MM-DD")));
    let only_a = scan_fleet(
        root,
        &FleetFilter {
            line: Some("a".into()),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(only_a.entries.len(), 2);
    assert!(only_a.entries.iter().all(|e| e.line == "a" && e.run_id == "r001"));
}

/// Writes recordings with pyarrow alone (no code of ours involved) into
/// `dir`, one file per case the tests below read. Returns false, after
/// saying so, when pyarrow is missing outside CI; in CI a missing pyarrow
/// is a failure, so these tests cannot silently stop running there.
fn pyarrow_files(dir: &Path) -> bool {
    let have = std::process::Command::new("python3")
        .args(["-c", "import pyarrow"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !have {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI is set but python3 cannot import pyarrow (python3 -m pip install pyarrow)"
        );
        eprintln!("skipped: python3 with pyarrow is not available (python3 -m pip install pyarrow)");
        return false;
    }
    let out = std::process::Command::new("python3")
        .arg("-c")
        .arg(PYARROW_WRITER)
        .arg(dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    true
}

/// The other tool: 3000 samples at 50 Hz, one acceleration channel in f32,
/// columns the contract does not name (an integer frame counter, a text
/// note), metadata as pyarrow writes it from the table's schema. The
/// truth is an exact FIR of the inputs (taps within +-3 samples), with the
/// inputs zero at both ends so the relation holds at every sample.
const PYARROW_WRITER: &str = r#"
import json, random, struct, sys
import pyarrow as pa, pyarrow.parquet as pq
out = sys.argv[1]
n, fs = 3000, 50.0
rng = random.Random(7)
f32 = lambda v: struct.unpack('f', struct.pack('f', v))[0]
def noise(as_f32=False):
    v = [rng.gauss(0.0, 1.0) if 10 <= k < n - 10 else 0.0 for k in range(n)]
    return [f32(a) for a in v] if as_f32 else v
ll, vl, vr = noise(True), noise(), noise()
at = lambda c, k: c[k] if 0 <= k < n else 0.0
irr_ll = [3.0 * at(ll, k) + at(vl, k - 1) for k in range(n)]
irr_vl = [at(vl, k - 2) - 0.5 * at(ll, k + 3) for k in range(n)]
irr_vr = [irr_vl[k] - (at(vr, k + 1) - at(vl, k + 1)) for k in range(n)]
irr_lr = [0.5 * a for a in irr_ll]
t = [k / fs for k in range(n)]
cols = {
    't': pa.array(t, pa.float64()),
    'x': pa.array([500.0 + 20.0 * s for s in t], pa.float64()),
    'speed': pa.array([20.0] * n, pa.float64()),
    'acc_lat_left': pa.array(ll, pa.float32()),
    'acc_vert_left': pa.array(vl, pa.float64()),
    'acc_vert_right': pa.array(vr, pa.float64()),
    'irr_lat_left': pa.array(irr_ll, pa.float64()),
    'irr_lat_right': pa.array(irr_lr, pa.float64()),
    'irr_vert_left': pa.array(irr_vl, pa.float64()),
    'irr_vert_right': pa.array(irr_vr, pa.float64()),
    'frame': pa.array(list(range(n)), pa.int64()),
    'note': pa.array(['ok'] * n, pa.string()),
}
meta = {
    'fleetgeom.kind': 'recording', 'fleetgeom.schema': '1', 'sample_rate_hz': '50.0',
    'vehicle_id': 'X-7', 'vehicle_type': 'other', 'mass_kg': '41000', 'line': 'west',
    'direction': 'down', 'date': '2026-11-30', 'run_id': 'run-7',
    'sensors': json.dumps({'acc_lat_left': [8.0, 1.1], 'acc_vert_left': [8.0, 1.1],
                           'acc_vert_right': [8.0, -1.1]}),
}
def write(name, meta=meta, cols=cols):
    table = pa.table(cols).replace_schema_metadata(meta)
    pq.write_table(table, f'{out}/{name}.parquet')
write('xy')
write('xyz', dict(meta, sensors=json.dumps({'acc_lat_left': [8.0, 1.1, -0.4], 'acc_vert_left': [8.0, 1.1]})))
write('sensors_not_json', dict(meta, sensors='acc_lat_left: 8.0 1.1'))
write('sensors_four_numbers', dict(meta, sensors=json.dumps({'acc_lat_left': [8.0, 1.1, 0.0, 2.0]})))
write('no_mass', {k: v for k, v in meta.items() if k != 'mass_kg'})
write('rate_text', dict(meta, sample_rate_hz='fifty'))
spiked = dict(cols, speed=pa.array([1e300 if k == 5 else 20.0 for k in range(n)], pa.float64()))
write('speed_1e300', cols=spiked)
spiked = dict(cols, acc_vert_left=pa.array([1e300 if k == 700 else v for k, v in enumerate(vl)], pa.float64()))
write('acc_1e300', cols=spiked)
milli = dict(cols, acc_vert_right=pa.array([1000.0 * v for v in vr], pa.float64()))
write('acc_in_mm', cols=milli)
"#;

#[test]
fn pyarrow_recordings_with_floor_positions_read_and_fit() {
    let dir = tempfile::tempdir().unwrap();
    if !pyarrow_files(dir.path()) {
        return;
    }
    let rec = read_recording(&dir.path().join("xy.parquet"), Projection::All).unwrap();
    assert_eq!(rec.len(), 3000);
    assert_eq!(rec.meta.mass_kg, 41_000.0);
    assert_eq!(rec.meta.run_id, "run-7");
    let floor = SensorPosition {
        x: 8.0,
        y: -1.1,
        z: None,
    };
    assert_eq!(rec.meta.sensors.get("acc_vert_right"), Some(&floor));
    assert_eq!(rec.meta.sensors.len(), 3);
    // Columns the contract does not name are not read.
    assert_eq!(rec.acc.len(), 3);

    let rec3 = read_recording(&dir.path().join("xyz.parquet"), Projection::All).unwrap();
    let s = &rec3.meta.sensors;
    assert_eq!(
        s["acc_lat_left"],
        SensorPosition {
            x: 8.0,
            y: 1.1,
            z: Some(-0.4)
        }
    );
    assert_eq!(s["acc_vert_left"].z, None);
    // A floor position stays a floor position when we write the file again.
    let again = dir.path().join("again.parquet");
    write_recording(&again, &rec3).unwrap();
    assert_eq!(read_recording(&again, Projection::All).unwrap().meta.sensors, *s);

    // The fit the issue saw fail with "no usable input" now runs, and finds
    // the exact FIR the other tool wrote.
    use fleetgeom::ident::{fit, FitConfig, Structure};
    let cfg = FitConfig {
        structure: Structure::Fir { lead: 4, lag: 4 },
        ..FitConfig::default()
    };
    let model = fit(&[("xy".to_string(), rec)], &cfg, &fleetgeom::compute::CpuBackend).unwrap();
    assert_eq!(model.sample_rate_hz, 50.0);
    for (o, (loss, sy)) in model.training.loss.iter().zip(&model.scales.outputs).enumerate() {
        assert!(
            *loss < 1e-12 * sy * sy,
            "output {o}: mean squared residual {loss}, scale {sy}"
        );
    }
}

/// Runs `f` with the log going to a buffer, returned beside `f`'s result.
fn logged<T>(f: impl FnOnce() -> T) -> (T, String) {
    #[derive(Clone, Default)]
    struct Buffer(Arc<std::sync::Mutex<Vec<u8>>>);
    impl std::io::Write for Buffer {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let buf = Buffer::default();
    let sink = buf.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || sink.clone())
        .with_ansi(false)
        .finish();
    let out = tracing::subscriber::with_default(subscriber, f);
    let text = String::from_utf8_lossy(&buf.0.lock().unwrap()).into_owned();
    (out, text)
}

#[test]
fn pyarrow_metadata_optional_warns_required_refuses() {
    let dir = tempfile::tempdir().unwrap();
    if !pyarrow_files(dir.path()) {
        return;
    }
    // A malformed optional field costs the field, not the file, and says so.
    for name in ["sensors_not_json", "sensors_four_numbers"] {
        let path = dir.path().join(format!("{name}.parquet"));
        let (rec, log) = logged(|| read_recording(&path, Projection::All));
        let rec = rec.unwrap();
        assert!(rec.meta.sensors.is_empty(), "{name}");
        assert_eq!(rec.len(), 3000);
        assert!(
            log.contains("WARN") && log.contains(&format!("{name}.parquet: metadata `sensors` ignored")),
            "{log}"
        );
    }
    // A missing or malformed required field is one line naming file and key.
    let e = err_of(&dir.path().join("no_mass.parquet"));
    assert!(e.contains("no_mass.parquet: metadata `mass_kg`: missing"), "{e}");
    assert_eq!(e.lines().count(), 1);
    let e = err_of(&dir.path().join("rate_text.parquet"));
    assert!(
        e.contains("rate_text.parquet: metadata `sample_rate_hz`: `fifty` is not a finite number"),
        "{e}"
    );
}

#[test]
fn pyarrow_implausible_values_are_refused_with_the_right_cause() {
    let dir = tempfile::tempdir().unwrap();
    if !pyarrow_files(dir.path()) {
        return;
    }
    let e = err_of(&dir.path().join("speed_1e300.parquet"));
    assert!(
        e.contains(
            "speed_1e300.parquet: column `speed` row 5: 1e300 m/s is outside the plausible range 0..150 m/s \
             (1 of 3000 samples outside)"
        ),
        "{e}"
    );
    let e = err_of(&dir.path().join("acc_1e300.parquet"));
    assert!(
        e.contains("column `acc_vert_left` row 700: 1e300 m/s^2 is outside the plausible range -500..500 m/s^2"),
        "{e}"
    );
    // A channel in mm/s^2: many samples outside, and the count says so.
    let e = err_of(&dir.path().join("acc_in_mm.parquet"));
    assert!(
        e.contains("column `acc_vert_right`") && e.contains("of 3000 samples outside"),
        "{e}"
    );
    let outside: usize = e
        .split('(')
        .next_back()
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap();
    assert!(outside > 1500, "{e}");
}

#[test]
fn track_values_outside_plausible_ranges_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let n = 200;
    let x: Vec<f64> = (0..n).map(|i| 1000.0 + 0.25 * i as f64).collect();
    let wave: Vec<f64> = (0..n).map(|i| 5.0 * (i as f64 * 0.1).sin()).collect();
    let mut spiked = wave.clone();
    spiked[42] = -1e300;
    let meta = BTreeMap::from([
        ("fleetgeom.kind".to_string(), "track".to_string()),
        ("fleetgeom.schema".to_string(), "1".to_string()),
    ]);
    let write = |name: &str, x: &[f64], vl: &[f64]| {
        let p = dir.path().join(name);
        let cols = [
            Column::new("x", x),
            Column::new("lat_left", &wave),
            Column::new("lat_right", &wave),
            Column::new("vert_left", vl),
            Column::new("vert_right", &wave),
        ];
        write_table(&p, &cols, &meta).unwrap();
        p
    };
    let e = read_track(&write("spike.parquet", &x, &spiked))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(
            "spike.parquet: column `vert_left` row 42: -1e300 mm is outside the plausible range -1000..1000 mm \
             (1 of 200 samples outside)"
        ),
        "{e}"
    );
    // A chainage beyond any line is named as such, not as a non-uniform step.
    let far: Vec<f64> = x.iter().map(|v| v + 2e7).collect();
    let e = read_track(&write("far.parquet", &far, &wave)).unwrap_err().to_string();
    assert!(
        e.contains("column `x` row 0: 2.0001e7 m is outside the plausible range -1e7..1e7 m"),
        "{e}"
    );
    let ok = read_track(&write("ok.parquet", &x, &wave)).unwrap();
    assert_eq!(ok.vert_left, wave);
}
