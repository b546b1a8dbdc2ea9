//! Recording files (DESIGN.md, "Files"): one run of one vehicle.

use super::plausible::{self, check_column, check_meta};
use super::table::{check_non_decreasing, check_non_increasing, check_uniform, write_table, Column, Table};
use super::{DataError, Recording, RecordingMeta, SensorPosition, Truth};
use std::collections::BTreeMap;
use std::path::Path;

/// Acceleration channels every recording must carry.
pub const REQUIRED_ACC: [&str; 3] = ["acc_lat_left", "acc_vert_left", "acc_vert_right"];
/// [`REQUIRED_ACC`] of a car led by end B (metadata `leading_end = B`): its
/// sensors are named in the travel frame (DESIGN.md "Raw run", `sensors`),
/// so the lateral sensor on the car's left side is the travel frame's right.
pub const REQUIRED_ACC_END_B: [&str; 3] = ["acc_lat_right", "acc_vert_right", "acc_vert_left"];
pub const TRUTH_COLUMNS: [&str; 4] = ["irr_lat_left", "irr_lat_right", "irr_vert_left", "irr_vert_right"];

pub fn write_recording(path: &Path, rec: &Recording) -> Result<(), DataError> {
    let m = &rec.meta;
    let mut meta = BTreeMap::new();
    meta.insert("fleetgeom.kind".into(), "recording".into());
    meta.insert("fleetgeom.schema".into(), "1".into());
    meta.insert("sample_rate_hz".into(), format!("{}", m.sample_rate_hz));
    meta.insert("vehicle_id".into(), m.vehicle_id.clone());
    meta.insert("vehicle_type".into(), m.vehicle_type.clone());
    meta.insert("mass_kg".into(), format!("{}", m.mass_kg));
    meta.insert("line".into(), m.line.clone());
    meta.insert("direction".into(), m.direction.clone());
    meta.insert("date".into(), m.date.clone());
    meta.insert("run_id".into(), m.run_id.clone());
    meta.insert(
        "sensors".into(),
        serde_json::to_string(&m.sensors).map_err(|e| DataError::meta(path, "sensors", e.to_string()))?,
    );
    let optional = [
        ("track", &m.track),
        ("leading_end", &m.leading_end),
        ("start_utc", &m.start_utc),
        ("mounting", &m.mounting),
    ];
    for (key, value) in optional {
        if let Some(v) = value {
            meta.insert(key.into(), v.clone());
        }
    }
    let mut cols = vec![Column::new("t", &rec.t), Column::new("x", &rec.x)];
    if let Some(xr) = &rec.x_reported {
        cols.push(Column::new("x_reported", xr));
    }
    cols.push(Column::new("speed", &rec.speed));
    for (name, v) in &rec.acc {
        cols.push(Column::new(name, v));
    }
    if let Some(tr) = &rec.truth {
        cols.push(Column::new("irr_lat_left", &tr.lat_left));
        cols.push(Column::new("irr_lat_right", &tr.lat_right));
        cols.push(Column::new("irr_vert_left", &tr.vert_left));
        cols.push(Column::new("irr_vert_right", &tr.vert_right));
    }
    let n = rec.t.len();
    if let Some(c) = cols.iter().find(|c| c.values.len() != n) {
        return Err(DataError::BadValue {
            path: path.to_path_buf(),
            column: c.name.to_string(),
            row: c.values.len(),
            what: format!("has {} rows, `t` has {n}", c.values.len()),
        });
    }
    write_table(path, &cols, &meta)
}

/// What to read of a recording: everything, or only the columns a job needs
/// (the estimate job never touches truth columns it does not score).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Projection {
    All,
    NoTruth,
}

pub fn read_recording(path: &Path, projection: Projection) -> Result<Recording, DataError> {
    let probe = Table::read(path, Some(&[]), &[])?;
    probe.expect_kind("recording")?;
    let all: Vec<String> = parquet_columns(path)?;
    let required = match probe.meta.get("leading_end").map(String::as_str) {
        Some("B") => REQUIRED_ACC_END_B,
        _ => REQUIRED_ACC,
    };
    let mut wanted: Vec<&str> = vec!["t", "x", "speed"];
    wanted.extend(required);
    let extra_acc: Vec<&str> = all
        .iter()
        .map(|s| s.as_str())
        .filter(|c| c.starts_with("acc_") && !required.contains(c))
        .collect();
    wanted.extend(&extra_acc);
    let mut optional = vec!["x_reported"];
    if projection == Projection::All {
        optional.extend(TRUTH_COLUMNS);
    }
    wanted.extend(&optional);
    let mut t = Table::read(path, Some(&wanted), &optional)?;
    if t.rows == 0 {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
        });
    }
    let meta = read_meta(&t)?;
    let time = t.take("t")?;
    check_column(path, "t", &time, plausible::TIME)?;
    let dt = check_uniform(path, "t", &time, 1e-6)?;
    if time.len() > 1 && ((1.0 / dt) - meta.sample_rate_hz).abs() > 1e-6 * meta.sample_rate_hz {
        return Err(DataError::meta(
            path,
            "sample_rate_hz",
            format!(
                "{} Hz disagrees with the step of `t` ({} Hz)",
                meta.sample_rate_hz,
                1.0 / dt
            ),
        ));
    }
    let x = t.take("x")?;
    check_column(path, "x", &x, plausible::CHAINAGE)?;
    // DESIGN.md "Running direction": x runs the way `direction` says
    if meta.is_decreasing() {
        check_non_increasing(path, "x", &x)?;
    } else {
        check_non_decreasing(path, "x", &x)?;
    }
    let x_reported = if t.has("x_reported") {
        let v = t.take("x_reported")?;
        check_column(path, "x_reported", &v, plausible::CHAINAGE)?;
        Some(v)
    } else {
        None
    };
    let speed = t.take("speed")?;
    check_column(path, "speed", &speed, plausible::SPEED)?;
    let mut acc = BTreeMap::new();
    let acc_names: Vec<String> = t
        .names()
        .filter(|n| n.starts_with("acc_"))
        .map(|s| s.to_string())
        .collect();
    for name in acc_names {
        let v = t.take(&name)?;
        check_column(path, &name, &v, plausible::ACCELERATION)?;
        acc.insert(name, v);
    }
    let truth = if TRUTH_COLUMNS.iter().all(|c| t.has(c)) {
        let mut get = |c: &str| -> Result<Vec<f64>, DataError> {
            let v = t.take(c)?;
            check_column(path, c, &v, plausible::IRREGULARITY)?;
            Ok(v)
        };
        Some(Truth {
            lat_left: get("irr_lat_left")?,
            lat_right: get("irr_lat_right")?,
            vert_left: get("irr_vert_left")?,
            vert_right: get("irr_vert_right")?,
        })
    } else {
        None
    };
    Ok(Recording {
        meta,
        t: time,
        x,
        x_reported,
        speed,
        acc,
        truth,
    })
}

/// Column names of a Parquet file, without reading data.
fn parquet_columns(path: &Path) -> Result<Vec<String>, DataError> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| DataError::parquet(path, e))?;
    Ok(b.schema().fields().iter().map(|f| f.name().clone()).collect())
}

fn read_meta(t: &Table) -> Result<RecordingMeta, DataError> {
    let path = &t.path;
    let rate = t.meta_f64("sample_rate_hz")?;
    check_meta(path, "sample_rate_hz", rate, plausible::SAMPLE_RATE)?;
    let mass_kg = t.meta_f64("mass_kg")?;
    check_meta(path, "mass_kg", mass_kg, plausible::MASS)?;
    let s = |k: &str| t.meta.get(k).cloned().unwrap_or_default();
    Ok(RecordingMeta {
        sample_rate_hz: rate,
        vehicle_id: s("vehicle_id"),
        vehicle_type: s("vehicle_type"),
        mass_kg,
        line: s("line"),
        direction: s("direction"),
        date: s("date"),
        run_id: s("run_id"),
        sensors: read_sensors(t),
        track: t.meta.get("track").cloned(),
        leading_end: t.meta.get("leading_end").cloned(),
        start_utc: t.meta.get("start_utc").cloned(),
        mounting: t.meta.get("mounting").cloned(),
    })
}

/// The optional `sensors` metadata. No command needs the positions to run,
/// so a malformed value is logged and left out rather than costing the file.
fn read_sensors(t: &Table) -> BTreeMap<String, SensorPosition> {
    let Some(j) = t.meta.get("sensors") else {
        return BTreeMap::new();
    };
    match serde_json::from_str(j) {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!(
                "{}: metadata `sensors` ignored: not a JSON object of name -> [x, y] or [x, y, z] in m ({e})",
                t.path.display()
            );
            BTreeMap::new()
        }
    }
}
