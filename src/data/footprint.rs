//! What a data file's Parquet footer says of its size, read before any of
//! its data: the row count, the float columns (each is read into 8 bytes a
//! row, whether stored as f32 or f64), the chainage range its statistics
//! record, and the sample rate. Jobs turn these shapes into an estimate of
//! their peak memory ([`MemoryNeed`]) and refuse, before reading, a job
//! whose estimate exceeds the memory limit (`--max-memory`).

use super::recording_file::TRUTH_COLUMNS;
use super::{DataError, Projection};
use parquet::basic::Type as PhysicalType;
use parquet::file::metadata::{ParquetMetaData, ParquetMetaDataReader};
use parquet::file::statistics::Statistics;
use std::path::{Path, PathBuf};

/// What every job's process holds whatever its data: code, allocator
/// arenas, thread stacks, models (a job on a few rows peaks at 45 to 60 MB).
pub const PROCESS_BYTES: f64 = 64.0 * 1024.0 * 1024.0;

/// The size of a data file as its footer gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct FileShape {
    pub path: PathBuf,
    pub rows: u64,
    /// Names of the float columns (f32 or f64).
    pub float_columns: Vec<String>,
    /// Smallest and largest chainage of `x_reported`, else `x`, over the row
    /// groups' statistics, m; None where the statistics are missing.
    pub chainage: Option<(f64, f64)>,
    /// The `sample_rate_hz` metadata, when it is a positive number.
    pub sample_rate_hz: Option<f64>,
}

impl FileShape {
    /// Float columns a recording reader decodes with `projection`.
    pub fn columns_read(&self, projection: Projection) -> usize {
        self.float_columns
            .iter()
            .filter(|c| projection == Projection::All || !TRUTH_COLUMNS.contains(&c.as_str()))
            .count()
    }

    /// Bytes of the columns read with `projection`, as f64.
    pub fn read_bytes(&self, projection: Projection) -> f64 {
        8.0 * self.rows as f64 * self.columns_read(projection) as f64
    }

    /// Points of a grid of step `dx_m` over the file's chainage. Without
    /// statistics the run is taken at the fastest plausible speed
    /// (`plausible::SPEED`) for its duration, which bounds its distance.
    pub fn grid_points(&self, dx_m: f64) -> f64 {
        let span = match (self.chainage, self.sample_rate_hz) {
            (Some((lo, hi)), _) => hi - lo,
            (None, Some(rate)) => super::plausible::SPEED.hi * self.rows as f64 / rate,
            // a rate too small to read: every row a metre (the shape check
            // of the reader refuses such a file anyway)
            (None, None) => self.rows as f64,
        };
        span.abs() / dx_m + 1.0
    }
}

/// Reads the footer of the Parquet file at `path`: nothing of its data.
pub fn read_shape(path: &Path) -> Result<FileShape, DataError> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let meta = ParquetMetaDataReader::new()
        .parse_and_finish(&file)
        .map_err(|e| DataError::parquet(path, e))?;
    let schema = meta.file_metadata().schema_descr();
    let float_columns = schema
        .columns()
        .iter()
        .filter(|c| matches!(c.physical_type(), PhysicalType::DOUBLE | PhysicalType::FLOAT))
        .map(|c| c.name().to_string())
        .collect();
    let chainage = chainage_range(&meta, "x_reported").or_else(|| chainage_range(&meta, "x"));
    let sample_rate_hz = meta
        .file_metadata()
        .key_value_metadata()
        .and_then(|kv| kv.iter().find(|k| k.key == "sample_rate_hz"))
        .and_then(|k| k.value.as_deref())
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|r| r.is_finite() && *r > 0.0);
    Ok(FileShape {
        path: path.to_path_buf(),
        rows: u64::try_from(meta.file_metadata().num_rows()).unwrap_or(0),
        float_columns,
        chainage,
        sample_rate_hz,
    })
}

/// The range of column `name` over every row group's statistics; None when
/// the column is absent or a row group has none.
fn chainage_range(meta: &ParquetMetaData, name: &str) -> Option<(f64, f64)> {
    let schema = meta.file_metadata().schema_descr();
    let col = schema.columns().iter().position(|c| c.name() == name)?;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for rg in meta.row_groups() {
        let (a, b) = match rg.column(col).statistics()? {
            Statistics::Double(s) => (*s.min_opt()?, *s.max_opt()?),
            Statistics::Float(s) => (f64::from(*s.min_opt()?), f64::from(*s.max_opt()?)),
            _ => return None,
        };
        lo = lo.min(a);
        hi = hi.max(b);
    }
    (lo.is_finite() && hi.is_finite() && lo <= hi).then_some((lo, hi))
}

/// A job refused before it read anything: its estimated peak memory is
/// over the limit. Names the file that needs the most.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "{}: {job} needs about {} ({} for its {rows} rows) but the memory limit is {}",
    .path.display(),
    human_bytes(*.total_bytes as f64),
    human_bytes(*.need_bytes as f64),
    human_bytes(*.limit_bytes as f64)
)]
pub struct MemoryError {
    pub job: &'static str,
    /// The file whose share of the estimate is the largest.
    pub path: PathBuf,
    pub rows: u64,
    /// That file's share, bytes.
    pub need_bytes: u64,
    /// The whole estimate ([`MemoryNeed::total`]), bytes.
    pub total_bytes: u64,
    pub limit_bytes: u64,
}

/// A job's estimated peak memory, file by file: what each file costs while
/// the job holds it, and the most the job holds at once.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MemoryNeed {
    /// Per file: its shape's path, rows and bytes.
    files: Vec<(PathBuf, u64, f64)>,
    /// The largest total held at once, bytes.
    peak: f64,
}

impl MemoryNeed {
    /// One more file costing `bytes` while held.
    pub fn add(&mut self, shape: &FileShape, bytes: f64) {
        self.files.push((shape.path.clone(), shape.rows, bytes));
    }

    /// The job holds `bytes` at once at some point (the sum of the files of
    /// one batch, a line's runs...); the peak is the largest such sum.
    pub fn held(&mut self, bytes: f64) {
        self.peak = self.peak.max(bytes);
    }

    /// The estimated peak of the process, bytes: the most held at once and
    /// [`PROCESS_BYTES`].
    pub fn total(&self) -> f64 {
        self.peak + PROCESS_BYTES
    }

    /// Refuses a `job` whose [`total`](Self::total) is over `limit` bytes,
    /// naming the file that costs the most.
    pub fn check(&self, job: &'static str, limit: u64) -> Result<(), MemoryError> {
        // a job without data has nothing to refuse: it says so itself
        if self.files.is_empty() || self.total() <= limit as f64 {
            return Ok(());
        }
        let (path, rows, bytes) = self
            .files
            .iter()
            .max_by(|a, b| a.2.total_cmp(&b.2))
            .cloned()
            .unwrap_or_default();
        Err(MemoryError {
            job,
            path,
            rows,
            // saturating: an absurd estimate is u64::MAX bytes
            need_bytes: bytes as u64,
            total_bytes: self.total() as u64,
            limit_bytes: limit,
        })
    }
}

/// Bytes as a short human figure (GiB, MiB or KiB).
pub fn human_bytes(b: f64) -> String {
    const KIB: f64 = 1024.0;
    if b >= KIB * KIB * KIB {
        format!("{:.1} GiB", b / (KIB * KIB * KIB))
    } else if b >= KIB * KIB {
        format!("{:.1} MiB", b / (KIB * KIB))
    } else {
        format!("{:.1} KiB", b / KIB)
    }
}

/// The footers of `paths`; a file whose footer cannot be read has no
/// shape here (its reader refuses it with the reason when the job reads
/// it).
fn shapes(paths: &[PathBuf]) -> Vec<Option<FileShape>> {
    paths.iter().map(|p| read_shape(p).ok()).collect()
}

/// Refuses a `job` that holds every file of `paths` at once, each costing
/// `cost` of its shape, when their sum is over `limit` bytes.
pub fn check_held_together(
    paths: &[PathBuf],
    job: &'static str,
    limit: u64,
    cost: impl Fn(&FileShape) -> f64,
) -> Result<f64, MemoryError> {
    let mut need = MemoryNeed::default();
    let mut sum = 0.0;
    for s in shapes(paths).iter().flatten() {
        let c = cost(s);
        need.add(s, c);
        sum += c;
    }
    need.held(sum);
    need.check(job, limit)?;
    Ok(sum)
}

/// `paths` in consecutive batches that each fit in `limit` bytes (each
/// file costing `cost` of its shape), for a job that reads and processes a
/// batch at a time; refuses the `job` when one file alone is over the
/// limit.
pub fn batches_within<'a>(
    paths: &'a [PathBuf],
    job: &'static str,
    limit: u64,
    cost: impl Fn(&FileShape) -> f64,
) -> Result<Vec<&'a [PathBuf]>, MemoryError> {
    let mut need = MemoryNeed::default();
    let mut batches = Vec::new();
    let budget = limit as f64 - PROCESS_BYTES;
    let (mut start, mut sum) = (0, 0.0);
    for (i, s) in shapes(paths).iter().enumerate() {
        let c = s.as_ref().map_or(0.0, &cost);
        if let Some(s) = s {
            need.add(s, c);
        }
        if i > start && sum + c > budget {
            batches.push(&paths[start..i]);
            (start, sum) = (i, 0.0);
        }
        sum += c;
        // a batch of one file is the least the job can hold
        need.held(c);
    }
    if start < paths.len() {
        batches.push(&paths[start..]);
    }
    need.check(job, limit)?;
    Ok(batches)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{write_recording, Recording};

    fn recording(rows: usize, x0: f64) -> Recording {
        let mut r = Recording::default();
        r.meta.sample_rate_hz = 50.0;
        r.meta.mass_kg = 40_000.0;
        r.t = (0..rows).map(|k| k as f64 / 50.0).collect();
        r.x = (0..rows).map(|k| x0 + 0.5 * k as f64).collect();
        r.speed = vec![25.0; rows];
        for c in ["acc_lat_left", "acc_vert_left", "acc_vert_right"] {
            r.acc.insert(c.into(), vec![0.1; rows]);
        }
        r
    }

    /// The footer gives the rows, the float columns and the chainage range
    /// of the row groups' statistics; batches fill up to the limit and one
    /// file over it alone refuses the job, naming it.
    #[test]
    fn shapes_come_from_the_footer_and_batches_keep_within_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let paths: Vec<PathBuf> = (0..3)
            .map(|i| {
                let p = dir.path().join(format!("r{i}.parquet"));
                write_recording(&p, &recording(100_000 * (i + 1), 10.0)).unwrap();
                p
            })
            .collect();
        let s = read_shape(&paths[1]).unwrap();
        assert_eq!(s.rows, 200_000);
        assert_eq!(s.float_columns.len(), 6, "{:?}", s.float_columns);
        assert_eq!(s.chainage, Some((10.0, 10.0 + 0.5 * 199_999.0)));
        assert_eq!(s.sample_rate_hz, Some(50.0));
        assert_eq!(s.read_bytes(Projection::All), 8.0 * 6.0 * 200_000.0);
        assert!((s.grid_points(0.25) - (4.0 * 0.5 * 199_999.0 + 1.0)).abs() < 1e-6);
        // 1 byte a row: batches of at most 350,000 rows beside the process
        let cost = |s: &FileShape| s.rows as f64;
        let limit = (PROCESS_BYTES + 350_000.0) as u64;
        let batches = batches_within(&paths, "estimate", limit, cost).unwrap();
        assert_eq!(batches, vec![&paths[..2], &paths[2..]]);
        let e = batches_within(&paths, "estimate", (PROCESS_BYTES + 250_000.0) as u64, cost).unwrap_err();
        assert_eq!(e.path, paths[2]);
        assert!(
            e.to_string()
                .starts_with(&format!("{}: estimate needs about", paths[2].display())),
            "{e}"
        );
        // held together, the three are refused at less than their sum
        assert!(check_held_together(&paths, "validate", (PROCESS_BYTES + 600_000.0) as u64, cost).is_ok());
        let e = check_held_together(&paths, "validate", (PROCESS_BYTES + 599_999.0) as u64, cost).unwrap_err();
        assert_eq!((e.path.clone(), e.rows), (paths[2].clone(), 300_000));
    }
}
