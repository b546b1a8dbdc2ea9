//! Columnar Parquet I/O shared by the Track, Recording and Estimate files:
//! f64 columns with file-level metadata, atomic writes, projected and
//! row-group-parallel reads.

use super::DataError;
use arrow::array::{Array, ArrayRef, Float32Array, Float64Array};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder};
use parquet::arrow::{ArrowWriter, ProjectionMask};
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Rows per row group: small enough that a 10 km run splits into several
/// groups that decode in parallel, large enough to compress well.
const ROW_GROUP_ROWS: usize = 65_536;

/// A column to write: f64 values where `valid` is None or true, null elsewhere.
pub struct Column<'a> {
    pub name: &'a str,
    pub values: &'a [f64],
    pub valid: Option<&'a [bool]>,
}

impl<'a> Column<'a> {
    pub fn new(name: &'a str, values: &'a [f64]) -> Self {
        Column {
            name,
            values,
            valid: None,
        }
    }
}

/// Writes `columns` (all of one length) with `meta` as file metadata, to a
/// temporary file beside `path` that is renamed into place once complete.
pub fn write_table(path: &Path, columns: &[Column], meta: &BTreeMap<String, String>) -> Result<(), DataError> {
    let fields: Vec<Field> = columns
        .iter()
        .map(|c| Field::new(c.name, DataType::Float64, c.valid.is_some()))
        .collect();
    let arrays: Vec<ArrayRef> = columns
        .iter()
        .map(|c| {
            let a: Float64Array = match c.valid {
                None => Float64Array::from(c.values.to_vec()),
                Some(v) => c.values.iter().zip(v).map(|(x, ok)| ok.then_some(*x)).collect(),
            };
            Arc::new(a) as ArrayRef
        })
        .collect();
    write_arrays(path, fields, arrays, meta)
}

/// Writes Arrow columns with file metadata (in the Arrow schema and as
/// Parquet key-value pairs, so every reader sees it), atomically: the one
/// Parquet writer of the project, also used for tables with text columns.
pub fn write_arrays(
    path: &Path,
    fields: Vec<Field>,
    arrays: Vec<ArrayRef>,
    meta: &BTreeMap<String, String>,
) -> Result<(), DataError> {
    let meta_map: HashMap<String, String> = meta.clone().into_iter().collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, meta_map));
    let batch = RecordBatch::try_new(schema.clone(), arrays).map_err(|e| DataError::parquet(path, e))?;
    let kv = meta
        .iter()
        .map(|(k, v)| parquet::file::metadata::KeyValue::new(k.clone(), v.clone()))
        .collect();
    let mut props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_max_row_group_row_count(Some(ROW_GROUP_ROWS))
        .set_key_value_metadata(Some(kv))
        .set_created_by("fleetgeom".to_string());
    // measured values seldom repeat: a float column's dictionary would hold
    // nearly every value once more beside its indices, at a hash per value
    for f in schema.fields() {
        if f.data_type() == &DataType::Float64 {
            props = props.set_column_dictionary_enabled(ColumnPath::from(f.name().as_str()), false);
        }
    }
    let props = props.build();
    atomic_write(path, |file| {
        let mut w = ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| DataError::parquet(path, e))?;
        w.write(&batch).map_err(|e| DataError::parquet(path, e))?;
        w.close().map_err(|e| DataError::parquet(path, e))?;
        Ok(())
    })
}

/// Runs `write` on a temporary file in the target's folder, then renames it
/// over `path`: readers see the old file or the whole new one, never half.
/// An existing target that is not a regular file (a folder, a device such as
/// /dev/full, a pipe) is refused: a rename would replace it.
pub fn atomic_write<F>(path: &Path, write: F) -> Result<(), DataError>
where
    F: FnOnce(File) -> Result<(), DataError>,
{
    if let Ok(meta) = std::fs::metadata(path) {
        if !meta.is_file() {
            return Err(DataError::io(
                path,
                std::io::Error::other("exists and is not a regular file; it is never replaced"),
            ));
        }
    }
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let file = File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    let result = write(file).and_then(|_| std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e)));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes bytes atomically (JSON, CSV, HTML outputs).
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<(), DataError> {
    use std::io::Write;
    atomic_write(path, |mut f| f.write_all(bytes).map_err(|e| DataError::io(path, e)))
}

/// The columns and metadata of a file as read: every column is f64 (f32
/// columns are widened), nulls are NaN.
pub struct Table {
    pub path: PathBuf,
    pub meta: BTreeMap<String, String>,
    pub rows: usize,
    columns: BTreeMap<String, Vec<f64>>,
    nulls: BTreeMap<String, usize>,
}

impl Table {
    /// Reads the named columns (every number column when `wanted` is None); columns listed in
    /// `optional` may be absent. Row groups decode in parallel.
    pub fn read(path: &Path, wanted: Option<&[&str]>, optional: &[&str]) -> Result<Table, DataError> {
        // The Parquet decoder panics on some damaged files instead of
        // returning an error (seen: a cut dictionary page); such a file is
        // refused like any other unreadable one. Everything the closure
        // touches is its own, so nothing is left half-changed by the unwind.
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            Table::read_unguarded(path, wanted, optional)
        }))
        .unwrap_or_else(|panic| {
            let why = panic
                .downcast_ref::<String>()
                .map(|s| s.as_str())
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("no message");
            Err(DataError::parquet(
                path,
                format!("the decoder failed on damaged data: {why}"),
            ))
        })
    }

    fn read_unguarded(path: &Path, wanted: Option<&[&str]>, optional: &[&str]) -> Result<Table, DataError> {
        let file = File::open(path).map_err(|e| DataError::io(path, e))?;
        let meta =
            ArrowReaderMetadata::load(&file, ArrowReaderOptions::new()).map_err(|e| DataError::parquet(path, e))?;
        let schema = meta.schema().clone();
        let names: Vec<String> = match wanted {
            // every number column; text (a fused profile's `line`, `track`) is not a table's
            None => schema
                .fields()
                .iter()
                .filter(|f| matches!(f.data_type(), DataType::Float64 | DataType::Float32))
                .map(|f| f.name().clone())
                .collect(),
            Some(w) => {
                let mut names = Vec::new();
                for n in w {
                    if schema.field_with_name(n).is_ok() {
                        names.push(n.to_string());
                    } else if !optional.contains(n) {
                        return Err(DataError::MissingColumn {
                            path: path.to_path_buf(),
                            column: n.to_string(),
                        });
                    }
                }
                names
            }
        };
        for n in &names {
            let f = schema.field_with_name(n).map_err(|e| DataError::parquet(path, e))?;
            if !matches!(f.data_type(), DataType::Float64 | DataType::Float32) {
                return Err(DataError::BadType {
                    path: path.to_path_buf(),
                    column: n.clone(),
                    found: f.data_type().to_string(),
                    expected: "f64 or f32",
                });
            }
        }
        let mut kv: BTreeMap<String, String> = schema.metadata().clone().into_iter().collect();
        if let Some(list) = meta.metadata().file_metadata().key_value_metadata() {
            for item in list {
                if let Some(v) = &item.value {
                    if item.key != "ARROW:schema" {
                        kv.entry(item.key.clone()).or_insert_with(|| v.clone());
                    }
                }
            }
        }
        // Each column is decoded by its own reader, batch by batch straight
        // into its vector, so the data is held once rather than as decoded
        // batches and again as columns. The footer's row count only sizes
        // the vectors: a damaged file's claim that cannot be reserved leaves
        // them to grow as they fill, and the rows are those decoded.
        let claimed = usize::try_from(meta.metadata().file_metadata().num_rows()).unwrap_or(0);
        let decoded: Vec<Result<(Vec<f64>, usize), DataError>> = names
            .par_iter()
            .map(|n| {
                let file = File::open(path).map_err(|e| DataError::io(path, e))?;
                let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(file, meta.clone());
                let mask = ProjectionMask::columns(builder.parquet_schema(), [n.as_str()]);
                let reader = builder
                    .with_projection(mask)
                    .with_batch_size(ROW_GROUP_ROWS)
                    .build()
                    .map_err(|e| DataError::parquet(path, e))?;
                let mut out = Vec::new();
                if out.try_reserve_exact(claimed).is_err() {
                    tracing::debug!("{}: footer claims {claimed} rows; not reserved", path.display());
                }
                let mut nulls = 0;
                for batch in reader {
                    let batch = batch.map_err(|e| DataError::parquet(path, e))?;
                    let arr = batch.column_by_name(n).ok_or_else(|| DataError::MissingColumn {
                        path: path.to_path_buf(),
                        column: n.clone(),
                    })?;
                    nulls += arr.null_count();
                    append_f64(arr.as_ref(), &mut out).map_err(|found| DataError::BadType {
                        path: path.to_path_buf(),
                        column: n.clone(),
                        found,
                        expected: "f64 or f32",
                    })?;
                }
                Ok((out, nulls))
            })
            .collect();
        let mut columns: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut nulls: BTreeMap<String, usize> = BTreeMap::new();
        let mut rows = None;
        for (n, d) in names.iter().zip(decoded) {
            let (values, null_count) = d?;
            match rows {
                None => rows = Some(values.len()),
                Some(r) if r != values.len() => {
                    return Err(DataError::parquet(
                        path,
                        format!("column `{n}` decodes to {} rows, others to {r}", values.len()),
                    ))
                }
                Some(_) => {}
            }
            nulls.insert(n.clone(), null_count);
            columns.insert(n.clone(), values);
        }
        // With no column asked for, the footer's count is all there is.
        let rows = rows.unwrap_or(claimed);
        Ok(Table {
            path: path.to_path_buf(),
            meta: kv,
            rows,
            columns,
            nulls,
        })
    }

    pub fn has(&self, name: &str) -> bool {
        self.columns.contains_key(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.columns.keys().map(|s| s.as_str())
    }

    /// Takes a column out of the table; the caller has checked it exists.
    pub fn take(&mut self, name: &str) -> Result<Vec<f64>, DataError> {
        self.columns.remove(name).ok_or_else(|| DataError::MissingColumn {
            path: self.path.clone(),
            column: name.to_string(),
        })
    }

    /// Nulls in a column (they read as NaN).
    pub fn null_count(&self, name: &str) -> usize {
        self.nulls.get(name).copied().unwrap_or(0)
    }

    pub fn meta_str(&self, key: &str) -> Result<&str, DataError> {
        self.meta
            .get(key)
            .map(|s| s.as_str())
            .ok_or_else(|| DataError::meta(&self.path, key, "missing"))
    }

    pub fn meta_f64(&self, key: &str) -> Result<f64, DataError> {
        let s = self.meta_str(key)?;
        s.trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| DataError::meta(&self.path, key, format!("`{s}` is not a finite number")))
    }

    /// Checks `fleetgeom.kind` and `fleetgeom.schema` (this build reads schema 1).
    pub fn expect_kind(&self, kind: &str) -> Result<(), DataError> {
        let found = self.meta_str("fleetgeom.kind")?;
        if found != kind {
            return Err(DataError::meta(
                &self.path,
                "fleetgeom.kind",
                format!("is `{found}`, expected `{kind}`"),
            ));
        }
        let schema = self.meta_str("fleetgeom.schema")?;
        if schema != "1" {
            return Err(DataError::meta(
                &self.path,
                "fleetgeom.schema",
                format!("unknown schema version `{schema}` (this build reads 1)"),
            ));
        }
        Ok(())
    }
}

/// Appends a float column as f64; any other type (a schema that says f64
/// over data that is not) is an error naming the type found.
fn append_f64(arr: &dyn Array, out: &mut Vec<f64>) -> Result<(), String> {
    if let Some(a) = arr.as_any().downcast_ref::<Float64Array>() {
        if a.null_count() == 0 {
            out.extend_from_slice(a.values());
        } else {
            out.extend((0..a.len()).map(|i| if a.is_null(i) { f64::NAN } else { a.value(i) }));
        }
    } else if let Some(a) = arr.as_any().downcast_ref::<Float32Array>() {
        out.extend((0..a.len()).map(|i| if a.is_null(i) { f64::NAN } else { a.value(i) as f64 }));
    } else {
        return Err(arr.data_type().to_string());
    }
    Ok(())
}

/// Fails on the first NaN or infinity in a column that must be complete.
pub fn check_finite(path: &Path, column: &str, values: &[f64]) -> Result<(), DataError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(row) => Err(DataError::BadValue {
            path: path.to_path_buf(),
            column: column.to_string(),
            row,
            what: format!("value {} is not finite (null, NaN or infinity)", values[row]),
        }),
    }
}

/// Checks that a column rises by a constant step (to 1e-6 of the step, or
/// `rel_tol` of it) and returns the step.
pub fn check_uniform(path: &Path, column: &str, values: &[f64], rel_tol: f64) -> Result<f64, DataError> {
    check_finite(path, column, values)?;
    if values.len() < 2 {
        return Ok(0.0);
    }
    let step = (values[values.len() - 1] - values[0]) / (values.len() - 1) as f64;
    let diff = |i: usize| values[i] - values[i - 1];
    let off = |d: f64, reference: f64| (d - reference).abs() > rel_tol * reference.abs();
    let Some(first) = (1..values.len()).find(|&i| diff(i) <= 0.0 || off(diff(i), step)) else {
        return Ok(step);
    };
    // Only a refused column pays for the median: one gap moves the mean step
    // away from every other sample's, so the row to blame is the first that
    // differs from the typical (median) step, not the first row.
    let typical = if diff(first) <= 0.0 {
        step
    } else {
        let mut diffs: Vec<f64> = (1..values.len()).map(diff).collect();
        let mid = diffs.len() / 2;
        *diffs.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let row = (1..values.len())
        .find(|&i| diff(i) <= 0.0 || off(diff(i), typical))
        .unwrap_or(first);
    let what = if diff(row) <= 0.0 {
        format!("not increasing ({} after {})", values[row], values[row - 1])
    } else {
        format!("non-uniform step {} (the other steps are {typical})", diff(row))
    };
    Err(DataError::BadValue {
        path: path.to_path_buf(),
        column: column.to_string(),
        row,
        what,
    })
}

/// Checks that a column never decreases (a chainage with stops).
pub fn check_non_decreasing(path: &Path, column: &str, values: &[f64]) -> Result<(), DataError> {
    check_finite(path, column, values)?;
    match values.windows(2).position(|w| w[1] < w[0]) {
        None => Ok(()),
        Some(i) => Err(DataError::BadValue {
            path: path.to_path_buf(),
            column: column.to_string(),
            row: i + 1,
            what: format!("decreases ({} after {})", values[i + 1], values[i]),
        }),
    }
}

/// [`check_non_decreasing`] the other way: each value at most the one before.
pub fn check_non_increasing(path: &Path, column: &str, values: &[f64]) -> Result<(), DataError> {
    check_finite(path, column, values)?;
    match values.windows(2).position(|w| w[1] > w[0]) {
        None => Ok(()),
        Some(i) => Err(DataError::BadValue {
            path: path.to_path_buf(),
            column: column.to_string(),
            row: i + 1,
            what: format!(
                "increases ({} after {}) in a run whose direction is `decreasing`",
                values[i + 1],
                values[i]
            ),
        }),
    }
}

/// Writes a whole folder atomically: `fill` populates a hidden sibling
/// folder of this process, which then takes the place of `out` (the old one
/// is moved aside first and removed last), so readers never see half of it.
/// An existing `out` is replaced only when it is an empty folder or one of
/// ours of `kind` (outputs::check_ours): an unrelated folder is never emptied.
pub fn write_folder_atomic<E: From<DataError>>(
    out: &Path,
    kind: super::outputs::FolderKind,
    fill: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    super::outputs::check_ours(out, kind).map_err(DataError::from)?;
    let sibling = |what: &str| {
        let name = out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        out.with_file_name(format!(".{name}.{what}-{}", std::process::id()))
    };
    let tmp = sibling("partial");
    // Only this process's own leftover (same pid) is ever removed.
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    if let Err(e) = fill(&tmp) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let old = sibling("old");
    let had_old = out.exists();
    if had_old {
        std::fs::rename(out, &old).map_err(|e| DataError::io(out, e))?;
    }
    std::fs::rename(&tmp, out).map_err(|e| DataError::io(out, e))?;
    if had_old {
        let _ = std::fs::remove_dir_all(&old);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A gap far into the column is blamed on its own row, not on row 1
    /// (the mean step, moved by the gap, differs from every other step).
    #[test]
    fn a_gap_is_blamed_on_its_row() {
        let mut t: Vec<f64> = (0..5000).map(|k| k as f64 * 0.02).collect();
        for v in &mut t[3000..] {
            *v += 0.013;
        }
        let e = check_uniform(Path::new("r.parquet"), "t", &t, 1e-6).unwrap_err();
        let DataError::BadValue { row, what, .. } = &e else {
            panic!("{e}");
        };
        assert_eq!(*row, 3000, "{e}");
        assert!(what.contains("non-uniform step"), "{e}");
        // uniform: the mean step comes back
        let t: Vec<f64> = (0..5000).map(|k| k as f64 * 0.02).collect();
        let step = check_uniform(Path::new("r.parquet"), "t", &t, 1e-6).unwrap();
        assert!((step - 0.02).abs() < 1e-12);
    }
}
