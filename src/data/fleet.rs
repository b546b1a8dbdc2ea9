//! Fleet datasets: hive-partitioned folders of recordings,
//! `line=<id>/date=<YYYY-MM-DD>/vehicle=<id>/<run_id>.parquet`.

use super::walk::walk_folder;
use super::{DataError, Recording, RecordingMeta};
use std::path::{Path, PathBuf};

/// One file of a fleet, with the keys its path carries.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct FleetEntry {
    pub line: String,
    pub date: String,
    pub vehicle: String,
    pub run_id: String,
    pub path: PathBuf,
}

/// Filters on the partition keys; `None` keeps everything.
#[derive(Debug, Clone, Default)]
pub struct FleetFilter {
    pub line: Option<String>,
    pub date: Option<String>,
    pub vehicle: Option<String>,
}

impl FleetFilter {
    fn keeps(&self, e: &FleetEntry) -> bool {
        self.line.as_ref().is_none_or(|l| *l == e.line)
            && self.date.as_ref().is_none_or(|d| *d == e.date)
            && self.vehicle.as_ref().is_none_or(|v| *v == e.vehicle)
    }
}

/// A scan's result: entries in path order, and the paths that do not fit the
/// layout with the reason (they are reported, never fatal).
#[derive(Debug, Default)]
pub struct FleetScan {
    pub entries: Vec<FleetEntry>,
    pub rejected: Vec<(PathBuf, String)>,
}

/// Walks a fleet folder. Only an unreadable root is an error. Symbolic
/// links inside it are not followed (`data::walk`): each is listed once
/// among the rejected paths.
pub fn scan_fleet(root: &Path, filter: &FleetFilter) -> Result<FleetScan, DataError> {
    if !root.is_dir() {
        return Err(DataError::io(
            root,
            std::io::Error::new(std::io::ErrorKind::NotFound, "not a folder"),
        ));
    }
    // Only `line=` folders hold recordings; siblings such as `tracks/` are not scanned.
    let enter =
        |p: &Path, depth: usize| depth > 1 || p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("line="));
    let walk = walk_folder(root, enter, |p| p.extension().is_some_and(|e| e == "parquet"));
    let mut scan = FleetScan {
        rejected: walk.skipped,
        ..FleetScan::default()
    };
    for p in walk.files {
        match parse_entry(root, &p) {
            Ok(e) if filter.keeps(&e) => scan.entries.push(e),
            Ok(_) => {}
            Err(why) => scan.rejected.push((p, why)),
        }
    }
    Ok(scan)
}

fn parse_entry(root: &Path, path: &Path) -> Result<FleetEntry, String> {
    let rel = path.strip_prefix(root).map_err(|e| e.to_string())?;
    let parts: Vec<String> = rel.iter().map(|s| s.to_string_lossy().into_owned()).collect();
    if parts.len() != 4 {
        return Err("not at line=<id>/date=<YYYY-MM-DD>/vehicle=<id>/<run_id>.parquet".into());
    }
    let key = |s: &str, k: &str| -> Result<String, String> {
        s.strip_prefix(&format!("{k}="))
            .filter(|v| !v.is_empty())
            .map(|v| v.to_string())
            .ok_or_else(|| format!("folder `{s}` should be `{k}=<value>`"))
    };
    let date = key(&parts[1], "date")?;
    if !is_date(&date) {
        return Err(format!("date `{date}` is not YYYY-MM-DD"));
    }
    Ok(FleetEntry {
        line: key(&parts[0], "line")?,
        date,
        vehicle: key(&parts[2], "vehicle")?,
        run_id: parts[3].trim_end_matches(".parquet").to_string(),
        path: path.to_path_buf(),
    })
}

fn is_date(s: &str) -> bool {
    let b = s.as_bytes();
    b.len() == 10
        && b[4] == b'-'
        && b[7] == b'-'
        && b.iter()
            .enumerate()
            .all(|(i, c)| i == 4 || i == 7 || c.is_ascii_digit())
}

/// The stem of a file holding one track of a line (a night's fused
/// profile, a simulated fleet's true track): `<line>` for track `1`, as
/// before tracks were told, `<line>.track-<T>` for another track.
pub fn line_track_stem(line: &str, track: &str) -> String {
    if track == "1" {
        line.to_string()
    } else {
        format!("{line}.track-{track}")
    }
}

/// The path a recording takes inside a fleet folder.
pub fn fleet_path(root: &Path, meta: &RecordingMeta) -> PathBuf {
    root.join(format!("line={}", meta.line))
        .join(format!("date={}", meta.date))
        .join(format!("vehicle={}", meta.vehicle_id))
        .join(format!("{}.parquet", meta.run_id))
}

/// Writes a recording into its partition.
pub fn write_to_fleet(root: &Path, rec: &Recording) -> Result<PathBuf, DataError> {
    let p = fleet_path(root, &rec.meta);
    super::write_recording(&p, rec)?;
    Ok(p)
}
