//! Raw runs as a car's logger writes them (DESIGN.md "Raw run"): one folder
//! per run holding `run.json`, the IMU's rows and the GNSS receiver's rows
//! (and, when the car has one, an odometer's), each as Parquet or CSV. The
//! rows are read as they come, on the logger's own clock; `ingest` puts
//! them on GNSS time, a uniform grid and the network.
//!
//! A table's columns may be any numeric type (pyarrow writes `fix` as an
//! integer); a null reads as NaN. Every check names the file and the field.
//!
//! Layer: data. May import the data layer's own modules; nothing above.

use super::table::{write_table, Column};
use super::walk::walk_folder;
use super::DataError;
use arrow::array::{Array, Float64Array};
use arrow::datatypes::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// `run.json`'s `format`.
pub const RAW_FORMAT: &str = "fleetgeom-raw/1";
/// A run's description.
pub const RUN_JSON: &str = "run.json";

/// One sensor as `run.json` describes it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SensorMount {
    /// m in the car-body frame: x towards end A, y left facing end A, z up.
    pub position: [f64; 3],
    /// Nominal mounting: rows are car-body axes, columns sensor axes.
    #[serde(default = "identity")]
    pub rotation: Mat3,
}

fn identity() -> Mat3 {
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

/// `run.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunInfo {
    pub format: String,
    pub run_id: String,
    pub vehicle_id: String,
    pub vehicle_type: String,
    pub mass_kg: f64,
    /// `YYYY-MM-DD`.
    pub date: String,
    pub sensors: BTreeMap<String, SensorMount>,
    /// The GNSS antenna in the car-body frame, m.
    #[serde(default)]
    pub antenna: [f64; 3],
}

/// The IMU's rows: `t` on the logger's clock, and per sensor its specific
/// force along its own x, y and z axes (m/s^2, gravity included).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImuRows {
    pub t: Vec<f64>,
    pub axes: BTreeMap<String, [Vec<f64>; 3]>,
}

/// The GNSS receiver's rows.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GnssRows {
    /// On the logger's clock, s.
    pub t: Vec<f64>,
    /// GNSS time, s since 1970.
    pub utc_s: Vec<f64>,
    /// Degrees; NaN without a fix.
    pub lat: Vec<f64>,
    pub lon: Vec<f64>,
    pub speed_mps: Vec<f64>,
    /// 0 none, 1 single, 2 DGNSS, 4 RTK fixed, 5 RTK float.
    pub fix: Vec<u8>,
    pub hdop: Option<Vec<f64>>,
    pub heading_deg: Option<Vec<f64>>,
}

/// The odometer's rows: cumulative distance, m.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OdometerRows {
    pub t: Vec<f64>,
    pub distance_m: Vec<f64>,
}

/// A raw run, read whole.
#[derive(Debug, Clone, PartialEq)]
pub struct RawRun {
    pub dir: PathBuf,
    pub info: RunInfo,
    pub imu: ImuRows,
    pub gnss: GnssRows,
    pub odometer: Option<OdometerRows>,
}

/// The raw runs under a folder: every folder holding a `run.json` (links
/// are not followed, `data::walk`), and what the walk passed over.
pub fn find_raw_runs(root: &Path) -> (Vec<PathBuf>, Vec<(PathBuf, String)>) {
    if root.join(RUN_JSON).is_file() {
        return (vec![root.to_path_buf()], Vec::new());
    }
    let walk = walk_folder(root, |_, _| true, |p| p.file_name().is_some_and(|n| n == RUN_JSON));
    let dirs = walk
        .files
        .iter()
        .filter_map(|f| f.parent().map(Path::to_path_buf))
        .collect();
    (dirs, walk.skipped)
}

/// Reads the raw run in `dir`, checking what the contract asks of each file.
pub fn read_raw_run(dir: &Path) -> Result<RawRun, DataError> {
    let info = read_run_info(&dir.join(RUN_JSON))?;
    let imu_path = table_path(dir, "imu")?;
    let mut imu_table = NumericTable::read(&imu_path)?;
    let t = imu_table.take("t")?;
    check_increasing(&imu_path, "t", &t)?;
    let mut axes = BTreeMap::new();
    for name in info.sensors.keys() {
        let mut axis = |a: &str| -> Result<Vec<f64>, DataError> {
            let col = format!("{name}_{a}");
            let v = imu_table.take(&col)?;
            check_all_finite(&imu_path, &col, &v)?;
            Ok(v)
        };
        axes.insert(name.clone(), [axis("x")?, axis("y")?, axis("z")?]);
    }
    let gnss_path = table_path(dir, "gnss")?;
    let gnss = read_gnss(&gnss_path)?;
    let odometer = match optional_table_path(dir, "odometer") {
        None => None,
        Some(p) => {
            let mut o = NumericTable::read(&p)?;
            let t = o.take("t")?;
            check_increasing(&p, "t", &t)?;
            let distance_m = o.take("distance_m")?;
            check_all_finite(&p, "distance_m", &distance_m)?;
            Some(OdometerRows { t, distance_m })
        }
    };
    Ok(RawRun {
        dir: dir.to_path_buf(),
        info,
        imu: ImuRows { t, axes },
        gnss,
        odometer,
    })
}

fn read_gnss(path: &Path) -> Result<GnssRows, DataError> {
    let mut g = NumericTable::read(path)?;
    let t = g.take("t")?;
    check_increasing(path, "t", &t)?;
    let utc_s = g.take("utc_s")?;
    let lat = g.take("lat")?;
    let lon = g.take("lon")?;
    let speed_mps = g.take("speed_mps")?;
    let fix_f = g.take("fix")?;
    let mut fix = Vec::with_capacity(fix_f.len());
    for (row, f) in fix_f.iter().enumerate() {
        match *f as i64 {
            q @ (0 | 1 | 2 | 4 | 5) if *f == q as f64 => fix.push(q as u8),
            _ if f.is_nan() => fix.push(0),
            _ => {
                return Err(bad(path, "fix", row, format!("{f} is not 0, 1, 2, 4 or 5")));
            }
        }
    }
    for (row, ((la, lo), q)) in lat.iter().zip(&lon).zip(&fix).enumerate() {
        if *q == 0 {
            continue;
        }
        if !(la.is_finite() && la.abs() <= 90.0) {
            return Err(bad(path, "lat", row, format!("{la} is not a latitude (fix {q})")));
        }
        if !(lo.is_finite() && lo.abs() <= 180.0) {
            return Err(bad(path, "lon", row, format!("{lo} is not a longitude (fix {q})")));
        }
    }
    let hdop = g.take_optional("hdop");
    let heading_deg = g.take_optional("heading_deg");
    Ok(GnssRows {
        t,
        utc_s,
        lat,
        lon,
        speed_mps,
        fix,
        hdop,
        heading_deg,
    })
}

/// Reads and checks a run's `run.json`.
pub fn read_run_info(path: &Path) -> Result<RunInfo, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let info: RunInfo =
        serde_json::from_str(&text).map_err(|e| DataError::meta(path, "run.json", format!("not a raw run: {e}")))?;
    if info.format != RAW_FORMAT {
        return Err(DataError::meta(
            path,
            "format",
            format!("is `{}`, expected `{RAW_FORMAT}`", info.format),
        ));
    }
    // they name the recordings' partition folders and files
    for (field, id) in [
        ("run_id", &info.run_id),
        ("vehicle_id", &info.vehicle_id),
        ("date", &info.date),
    ] {
        if let Err(why) = super::outputs::check_component(id) {
            return Err(DataError::meta(
                path,
                field,
                format!("{why}: it names the recordings' files"),
            ));
        }
    }
    if !(info.mass_kg.is_finite() && info.mass_kg > 0.0) {
        return Err(DataError::meta(
            path,
            "mass_kg",
            format!("{} is not a mass", info.mass_kg),
        ));
    }
    if info.sensors.is_empty() {
        return Err(DataError::meta(path, "sensors", "names no sensor"));
    }
    for (name, s) in &info.sensors {
        if let Err(why) = check_rotation(&s.rotation) {
            return Err(DataError::meta(path, &format!("sensors.{name}.rotation"), why));
        }
        if s.position.iter().any(|v| !v.is_finite() || v.abs() > 50.0) {
            return Err(DataError::meta(
                path,
                &format!("sensors.{name}.position"),
                format!("{:?} is not a place on a car (m)", s.position),
            ));
        }
    }
    if info.antenna.iter().any(|v| !v.is_finite() || v.abs() > 50.0) {
        return Err(DataError::meta(
            path,
            "antenna",
            format!("{:?} is not a place on a car (m)", info.antenna),
        ));
    }
    Ok(info)
}

/// A rotation matrix: orthonormal and determinant +1, to 1e-3 (run.json's
/// matrices are written with a few decimals).
fn check_rotation(r: &Mat3) -> Result<(), String> {
    let (error, det) = rotation_error(r);
    if error <= 1e-3 && det > 0.0 {
        Ok(())
    } else {
        Err(format!(
            "{r:?} is not a rotation (max |R^T R - I| = {error:.1e}, determinant {det:.4})"
        ))
    }
}

fn table_path(dir: &Path, stem: &str) -> Result<PathBuf, DataError> {
    optional_table_path(dir, stem).ok_or_else(|| {
        DataError::io(
            dir.join(format!("{stem}.parquet")),
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("the run has neither {stem}.parquet nor {stem}.csv"),
            ),
        )
    })
}

fn optional_table_path(dir: &Path, stem: &str) -> Option<PathBuf> {
    ["parquet", "csv"]
        .iter()
        .map(|ext| dir.join(format!("{stem}.{ext}")))
        .find(|p| p.is_file())
}

fn bad(path: &Path, column: &str, row: usize, what: String) -> DataError {
    DataError::BadValue {
        path: path.to_path_buf(),
        column: column.into(),
        row,
        what,
    }
}

fn check_increasing(path: &Path, column: &str, v: &[f64]) -> Result<(), DataError> {
    check_all_finite(path, column, v)?;
    if let Some(k) = v.windows(2).position(|w| w[1] <= w[0]) {
        return Err(bad(
            path,
            column,
            k + 1,
            format!("goes back or stands still ({} after {})", v[k + 1], v[k]),
        ));
    }
    Ok(())
}

fn check_all_finite(path: &Path, column: &str, v: &[f64]) -> Result<(), DataError> {
    if v.is_empty() {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
        });
    }
    match v.iter().position(|x| !x.is_finite()) {
        Some(row) => Err(bad(path, column, row, format!("{} where a number is needed", v[row]))),
        None => Ok(()),
    }
}

/// A table of numeric columns read from Parquet or CSV.
struct NumericTable {
    path: PathBuf,
    columns: BTreeMap<String, Vec<f64>>,
}

impl NumericTable {
    fn read(path: &Path) -> Result<NumericTable, DataError> {
        let columns = if path.extension().is_some_and(|e| e == "csv") {
            read_csv(path)?
        } else {
            read_parquet(path)?
        };
        if columns.values().next().is_none_or(|c| c.is_empty()) {
            return Err(DataError::Empty {
                path: path.to_path_buf(),
            });
        }
        Ok(NumericTable {
            path: path.to_path_buf(),
            columns,
        })
    }

    fn take(&mut self, name: &str) -> Result<Vec<f64>, DataError> {
        self.columns.remove(name).ok_or_else(|| DataError::MissingColumn {
            path: self.path.clone(),
            column: name.into(),
        })
    }

    fn take_optional(&mut self, name: &str) -> Option<Vec<f64>> {
        self.columns.remove(name)
    }
}

fn read_parquet(path: &Path) -> Result<BTreeMap<String, Vec<f64>>, DataError> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| DataError::parquet(path, e))?;
    let mut columns: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for batch in reader {
        let batch = batch.map_err(|e| DataError::parquet(path, e))?;
        for (field, array) in batch.schema().fields().iter().zip(batch.columns()) {
            if !field.data_type().is_numeric() {
                continue;
            }
            let cast = arrow::compute::cast(array, &DataType::Float64).map_err(|e| DataError::BadType {
                path: path.to_path_buf(),
                column: field.name().clone(),
                found: format!("{} ({e})", field.data_type()),
                expected: "a number",
            })?;
            let a = cast
                .as_any()
                .downcast_ref::<Float64Array>()
                .ok_or_else(|| DataError::parquet(path, format!("column `{}` did not cast to f64", field.name())))?;
            let out = columns.entry(field.name().clone()).or_default();
            out.extend((0..a.len()).map(|i| if a.is_null(i) { f64::NAN } else { a.value(i) }));
        }
    }
    Ok(columns)
}

fn read_csv(path: &Path) -> Result<BTreeMap<String, Vec<f64>>, DataError> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| csv_error(path, e))?;
    let names: Vec<String> = reader
        .headers()
        .map_err(|e| csv_error(path, format!("no header row: {e}")))?
        .iter()
        .map(str::to_string)
        .collect();
    let mut columns: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    for (row, record) in reader.records().enumerate() {
        let record = record.map_err(|e| csv_error(path, format!("row {row}: {e}")))?;
        for (k, field) in record.iter().enumerate() {
            let v = if field.is_empty() || field.eq_ignore_ascii_case("null") {
                f64::NAN
            } else {
                field
                    .parse::<f64>()
                    .map_err(|_| bad(path, &names[k], row, format!("`{field}` is not a number")))?
            };
            columns[k].push(v);
        }
    }
    Ok(names.into_iter().zip(columns).collect())
}

fn csv_error(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Csv {
        path: path.to_path_buf(),
        msg: e.to_string(),
    }
}

/// Writes a raw run into `dir` as Parquet, the way a logger's converter
/// would (the simulator's raw output).
pub fn write_raw_run(dir: &Path, run: &RawRun) -> Result<(), DataError> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let none = BTreeMap::new();
    let mut imu: Vec<(String, &[f64])> = vec![("t".into(), &run.imu.t)];
    for (name, axes) in &run.imu.axes {
        for (a, v) in ["x", "y", "z"].iter().zip(axes) {
            imu.push((format!("{name}_{a}"), v));
        }
    }
    let cols: Vec<Column> = imu.iter().map(|(n, v)| Column::new(n, v)).collect();
    write_table(&dir.join("imu.parquet"), &cols, &none)?;
    let g = &run.gnss;
    let has_fix: Vec<bool> = g.fix.iter().map(|q| *q > 0).collect();
    let fix: Vec<f64> = g.fix.iter().map(|q| *q as f64).collect();
    let mut cols = vec![
        Column::new("t", &g.t),
        Column::new("utc_s", &g.utc_s),
        Column {
            name: "lat",
            values: &g.lat,
            valid: Some(&has_fix),
        },
        Column {
            name: "lon",
            values: &g.lon,
            valid: Some(&has_fix),
        },
        Column::new("speed_mps", &g.speed_mps),
        Column::new("fix", &fix),
    ];
    if let Some(h) = &g.hdop {
        cols.push(Column::new("hdop", h));
    }
    if let Some(h) = &g.heading_deg {
        cols.push(Column::new("heading_deg", h));
    }
    write_table(&dir.join("gnss.parquet"), &cols, &none)?;
    if let Some(o) = &run.odometer {
        let cols = [Column::new("t", &o.t), Column::new("distance_m", &o.distance_m)];
        write_table(&dir.join("odometer.parquet"), &cols, &none)?;
    }
    let json = serde_json::to_string_pretty(&run.info).map_err(|e| DataError::meta(dir, "run.json", e.to_string()))?;
    super::table::write_bytes_atomic(&dir.join(RUN_JSON), json.as_bytes())
}

/// A 3x3 rotation, rows by columns.
pub type Mat3 = [[f64; 3]; 3];

/// `Rz(yaw) Ry(pitch) Rx(roll)`, angles in radians: the contract's
/// mounting deviation (true rotation = nominal x this).
pub fn rotation_zyx(roll: f64, pitch: f64, yaw: f64) -> Mat3 {
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

pub fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

/// How far `r` is from a rotation: max |R^T R - I| and its determinant.
pub fn rotation_error(r: &Mat3) -> (f64, f64) {
    let mut error: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let rtr: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            error = error.max((rtr - f64::from(u8::from(i == j))).abs());
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    (error, det)
}
