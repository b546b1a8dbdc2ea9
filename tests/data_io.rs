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
    sensors.insert("acc_lat_left".to_string(), [8.75, 1.2, 0.0]);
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
