//! The files of a night, `OUT/<date>/`:
//!
//! - `estimates/<line>.parquet` (track `1`; another track T of the line:
//!   `estimates/<line>.track-<T>.parquet`): fused profile, columns `x` (m), `I_ll`,
//!   `I_vl`, `I_e` (mm), `I_ll_se`, `I_vl_se`, `I_e_se` (standard error, mm;
//!   null with a single pass), `passes`; null where no pass covers the
//!   point; `line` and `track` on every row.
//! - `segments.parquet`: `line`, `start_m`, `end_m`, per parameter P of
//!   longitudinal_level, alignment, cross_level, twist: `sd_P` (D1, mm;
//!   twist mm/m), `class_P` (A-E), `d_sd_P` (change since the previous
//!   night), `rate_P` (per day); `overall`, `nights`, `track`; with
//!   `--network`, also `km_start`, `km_end` and `lon`, `lat` of the
//!   segment's middle (null where it is off the network).
//! - `defects.parquet` and `defects.csv`: `line`, `start_m`, `end_m`,
//!   `parameter`, `peak_m`, `peak_mm`, `limit_class`, `passes_seen`,
//!   `passes`, `first_seen`, `status`, `previous_peak_mm`, `peak_se_mm`
//!   (standard error of the peak, `trend::peak_se`; null with one pass),
//!   `growth_mm_per_day` (change of |peak| since the previous night, per
//!   day), `growth_threshold_mm` (the change beyond which it is growing,
//!   `trend::GrowthRule`); the last two null for a new defect; `track`; with
//!   `--network`, also `km`, `lon`, `lat` of the peak.
//! - `defects.geojson` when the fleet has a line geometry or the night a
//!   network.
//! - `summary.json` and `report.html`.
//!
//! The night is written to a hidden temporary folder and renamed into place
//! when complete; no timestamps, sorted iteration: the same night gives the
//! same bytes. All of it happens under the output folder's lock
//! (`data::outputs::lock_folder`), so no other run's temporary folders can
//! be present, and an existing `OUT/<date>` is replaced only when it is a
//! night of ours (it holds `summary.json`).
//!
//! Layer: workflows (nightly). May import the data writers and the analysis layer's
//! types; nothing above. (`sim::scenario::is_calendar_date` is borrowed
//! from the simulator for the date check of a night's folder name.)

use super::geo::Geometry;
use super::select::{PerFused, FUSED_OUTPUTS};
use super::table::{write_mixed, Col};
use super::timing::{peak_rss_mb, StageTimes};
use super::{io_err, DefectRow, DefectStatus, Limits, Night, NightlyError, GAUGE_NOTE, SD_PARAMS};
use crate::assess::defects::LimitClass;
use crate::data::outputs::{check_ours, FolderKind, FolderLock};
use crate::data::table::{write_arrays, write_bytes_atomic};
use crate::sim::scenario::is_calendar_date;
use arrow::array::{ArrayRef, DictionaryArray, Float64Array, Int32Array, StringArray};
use arrow::datatypes::{DataType, Field, Int32Type};
use rayon::prelude::*;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

pub const SUMMARY_FORMAT: &str = "fleetgeom-nightly/1";

/// A night as written.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    /// `out/<date>`.
    pub folder: PathBuf,
    /// The night's stage times with `write` (every file but the summary).
    pub timings: StageTimes,
    /// Peak resident memory of the process just before the summary, MB.
    pub peak_rss_mb: Option<f64>,
}

/// A line with more grid points than this (about 1,000 km at 0.25 m) has
/// its profile written and its report drawn one after the other, and is
/// graded before its defects are searched (`line::grade_line`), rather than
/// both at once: each holds several copies of the line.
pub(super) const LONG_LINE_POINTS: usize = 1 << 22;

/// Writes the night and moves it into `out/<date>`.
/// `_held` is the lock on `out` (taken by the caller for its whole run).
pub fn write_night(
    out: &Path,
    night: &Night,
    limits: &Limits,
    geometry: Option<&Geometry>,
    _held: &FolderLock,
) -> Result<Written, NightlyError> {
    let dest = out.join(&night.date);
    check_ours(&dest, FolderKind::Night)?;
    let tmp = out.join(format!(".tmp-{}-{}", night.date, std::process::id()));
    if tmp.exists() {
        // under the lock: a leftover of an earlier process with our id
        std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    std::fs::create_dir_all(tmp.join("estimates")).map_err(io_err(&tmp))?;
    let (timings, peak_rss_mb) = match write_files(&tmp, night, limits, geometry) {
        Ok(t) => t,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    let old = out.join(format!(".old-{}-{}", night.date, std::process::id()));
    if dest.exists() {
        std::fs::rename(&dest, &old).map_err(io_err(&dest))?;
    }
    std::fs::rename(&tmp, &dest).map_err(io_err(&dest))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    Ok(Written {
        folder: dest,
        timings,
        peak_rss_mb,
    })
}

/// Cleans up after runs killed while writing into `out`. Under the lock
/// (`_held`) no other run is writing, so every leftover of ours is stale:
/// a temporary night (`.tmp-<date>-<pid>`) is removed, and a night moved
/// aside (`.old-<date>-<pid>`) is put back when nothing took its place,
/// removed otherwise. Ours means a folder with exactly such a name (a real
/// date, a process id); a moved-aside night must also still be a night
/// (`summary.json`, or empty). Anything else is left alone.
pub fn recover_interrupted(out: &Path, _held: &FolderLock) -> Result<(), NightlyError> {
    let Ok(rd) = std::fs::read_dir(out) else {
        return Ok(());
    };
    let mut names: Vec<(String, PathBuf)> = rd
        .flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .map(|e| (e.file_name().to_string_lossy().into_owned(), e.path()))
        .collect();
    names.sort();
    for (name, path) in names {
        let Some((kind, date)) = leftover(&name) else {
            continue;
        };
        if kind == "tmp" {
            std::fs::remove_dir_all(&path).map_err(io_err(&path))?;
            continue;
        }
        if check_ours(&path, FolderKind::Night).is_err() {
            continue;
        }
        let dest = out.join(date);
        if dest.exists() {
            std::fs::remove_dir_all(&path).map_err(io_err(&path))?;
        } else {
            std::fs::rename(&path, &dest).map_err(io_err(&path))?;
        }
    }
    Ok(())
}

/// `("tmp" | "old", date)` for a name `.<kind>-<YYYY-MM-DD>-<pid>` that this
/// module writes.
fn leftover(name: &str) -> Option<(&str, &str)> {
    let rest = name.strip_prefix('.')?;
    let (kind, rest) = rest.split_once('-')?;
    if kind != "tmp" && kind != "old" {
        return None;
    }
    let (date, pid) = (rest.get(..10)?, rest.get(10..)?.strip_prefix('-')?);
    let ok = is_calendar_date(date) && !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit());
    ok.then_some((kind, date))
}

/// The fused profile's file name in `estimates/`
/// (`data::line_track_stem`: `<line>.parquet` for track `1`,
/// `<line>.track-<T>.parquet` for another track).
pub fn fused_file_name(line: &str, track: &str) -> String {
    format!("{}.parquet", crate::data::line_track_stem(line, track))
}

/// `estimates/<line>.parquet`: the line's fused profile and its standard
/// errors on the grid, with the passes per point.
fn write_fused(dir: &Path, night: &Night, l: &super::LineResult, dx: f64) -> Result<(), NightlyError> {
    let f = &l.fused;
    let n = f.passes.len();
    // the columns go straight into their arrays: a long line's profile is
    // held once more, not twice
    let plain = |name: &str, values: Float64Array| (Field::new(name, DataType::Float64, false), values);
    let mut cols = vec![plain(
        "x",
        Float64Array::from_iter_values((0..n).map(|i| (f.k0 + i as i64) as f64 * dx)),
    )];
    // the values, then their standard errors, each in channel order; NaN is null
    let names = FUSED_OUTPUTS
        .iter()
        .map(|o| o.symbol().to_string())
        .chain(FUSED_OUTPUTS.iter().map(|o| format!("{}_se", o.symbol())));
    for (name, c) in names.zip(f.values.iter().chain(&f.se)) {
        let a: Float64Array = c.iter().map(|v| v.is_finite().then_some(*v)).collect();
        cols.push((Field::new(name, DataType::Float64, true), a));
    }
    cols.push(plain(
        "passes",
        Float64Array::from_iter_values(f.passes.iter().map(|p| *p as f64)),
    ));
    let (mut fields, mut arrays): (Vec<Field>, Vec<ArrayRef>) =
        cols.into_iter().map(|(f, a)| (f, Arc::new(a) as ArrayRef)).unzip();
    // every row names its line and track; one dictionary entry each, so a
    // long line's profile grows by its keys only
    for (name, value) in [("line", &l.line), ("track", &l.track)] {
        let keys = Int32Array::from(vec![0; n]);
        let dict = DictionaryArray::<Int32Type>::try_new(keys, Arc::new(StringArray::from(vec![value.as_str()])))
            .map_err(|e| NightlyError::Assess {
                line: l.line.clone(),
                what: e.to_string(),
            })?;
        fields.push(Field::new(
            name,
            DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)),
            false,
        ));
        arrays.push(Arc::new(dict));
    }
    let mut meta = BTreeMap::new();
    meta.insert("fleetgeom.kind".to_string(), "fused_profile".to_string());
    meta.insert("fleetgeom.schema".to_string(), "1".to_string());
    meta.insert("line".to_string(), l.line.clone());
    meta.insert("track".to_string(), l.track.clone());
    meta.insert("date".to_string(), night.date.clone());
    meta.insert("dx_m".to_string(), format!("{dx}"));
    meta.insert("note".to_string(), GAUGE_NOTE.to_string());
    write_arrays(
        &dir.join("estimates").join(fused_file_name(&l.line, &l.track)),
        fields,
        arrays,
        &meta,
    )?;
    Ok(())
}

fn write_files(
    dir: &Path,
    night: &Night,
    limits: &Limits,
    geometry: Option<&Geometry>,
) -> Result<(StageTimes, Option<f64>), NightlyError> {
    let t_write = Instant::now();
    let dx = limits_dx(night);
    let segs: Vec<&super::SegmentRow> = night.lines.iter().flat_map(|l| &l.segments).collect();
    let mut cols: Vec<(String, Col)> = vec![
        ("line".into(), Col::Text(segs.iter().map(|s| s.line.clone()).collect())),
        ("start_m".into(), Col::Num(segs.iter().map(|s| s.start_m).collect())),
        ("end_m".into(), Col::Num(segs.iter().map(|s| s.end_m).collect())),
    ];
    for (k, p) in SD_PARAMS.iter().enumerate() {
        cols.push((format!("sd_{p}"), Col::Num(segs.iter().map(|s| s.sd[k]).collect())));
        cols.push((
            format!("class_{p}"),
            Col::Text(segs.iter().map(|s| s.class[k].to_string()).collect()),
        ));
        cols.push((format!("d_sd_{p}"), Col::Num(segs.iter().map(|s| s.d_sd[k]).collect())));
        cols.push((format!("rate_{p}"), Col::Num(segs.iter().map(|s| s.rate[k]).collect())));
    }
    cols.push((
        "overall".into(),
        Col::Text(segs.iter().map(|s| s.overall.to_string()).collect()),
    ));
    cols.push((
        "nights".into(),
        Col::Num(segs.iter().map(|s| s.nights as f64).collect()),
    ));
    cols.push((
        "track".into(),
        Col::Text(segs.iter().map(|s| s.track.clone()).collect()),
    ));
    if let Some(g) = geometry.filter(|g| g.is_network()) {
        let mid: Vec<[f64; 2]> = segs
            .iter()
            .map(|s| {
                g.place(&s.line, &s.track, 0.5 * (s.start_m + s.end_m))
                    .unwrap_or([f64::NAN; 2])
            })
            .collect();
        cols.push((
            "km_start".into(),
            Col::Num(segs.iter().map(|s| s.start_m / 1000.0).collect()),
        ));
        cols.push((
            "km_end".into(),
            Col::Num(segs.iter().map(|s| s.end_m / 1000.0).collect()),
        ));
        cols.push(("lon".into(), Col::Num(mid.iter().map(|p| p[0]).collect())));
        cols.push(("lat".into(), Col::Num(mid.iter().map(|p| p[1]).collect())));
    }
    let named: Vec<(&str, Col)> = cols.iter().map(|(n, c)| (n.as_str(), c.clone())).collect();
    let mut meta = BTreeMap::new();
    meta.insert("date".to_string(), night.date.clone());
    meta.insert("note".to_string(), GAUGE_NOTE.to_string());
    write_mixed(&dir.join("segments.parquet"), &named, &meta)?;

    let defects: Vec<&DefectRow> = night.lines.iter().flat_map(|l| &l.defects).collect();
    // each defect placed once, for the Parquet and CSV files and the GeoJSON
    let places = geometry.map(|g| DefectPlaces::of(&defects, g));
    let on_network = places.as_ref().filter(|p| p.on_network);
    let mut defect_cols = defect_columns(&defects);
    if let Some(p) = on_network {
        defect_cols.extend(network_columns(&defects, p));
    }
    write_mixed(&dir.join("defects.parquet"), &defect_cols, &meta)?;
    write_bytes_atomic(&dir.join("defects.csv"), defects_csv(&defects, on_network).as_bytes())?;
    let mut geo_notes = Vec::new();
    if let Some(p) = &places {
        let (text, missing) = defects_geojson(&defects, p);
        write_bytes_atomic(&dir.join("defects.geojson"), text.as_bytes())?;
        geo_notes = missing;
    }
    // the lines' profiles are written while the report is drawn, unless a
    // line is so long that their buffers are better not held at once
    let long = night.lines.iter().any(|l| l.fused.passes.len() > LONG_LINE_POINTS);
    let write = || night.lines.par_iter().try_for_each(|l| write_fused(dir, night, l, dx));
    let draw = || super::report::night_html(night, limits, dx, &geo_notes);
    let (fused, html) = if long {
        (write(), draw())
    } else {
        rayon::join(write, draw)
    };
    fused?;
    write_bytes_atomic(&dir.join("report.html"), html.as_bytes())?;
    let mut timings = night.timings.clone();
    timings.add("write", t_write.elapsed().as_secs_f64());
    let rss = peak_rss_mb();
    let summary = summary_json(night, limits, &geo_notes, &timings, rss);
    let mut text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    text.push('\n');
    write_bytes_atomic(&dir.join("summary.json"), text.as_bytes())?;
    Ok((timings, rss))
}

/// The grid step the night used (every line shares it).
fn limits_dx(night: &Night) -> f64 {
    night.lines.first().map_or(0.25, |l| l.dx_m)
}

fn defect_columns(d: &[&DefectRow]) -> Vec<(&'static str, Col)> {
    let t = |f: &dyn Fn(&DefectRow) -> String| Col::Text(d.iter().map(|r| f(r)).collect());
    let n = |f: &dyn Fn(&DefectRow) -> f64| Col::Num(d.iter().map(|r| f(r)).collect());
    vec![
        ("line", t(&|r| r.line.clone())),
        ("start_m", n(&|r| r.start_m)),
        ("end_m", n(&|r| r.end_m)),
        ("parameter", t(&|r| r.parameter.to_string())),
        ("peak_m", n(&|r| r.peak_m)),
        ("peak_mm", n(&|r| r.peak_mm)),
        ("limit_class", t(&|r| r.limit_class.to_string())),
        ("passes_seen", n(&|r| r.passes_seen as f64)),
        ("passes", n(&|r| r.passes as f64)),
        ("first_seen", t(&|r| r.first_seen.clone())),
        ("status", t(&|r| r.status.to_string())),
        ("previous_peak_mm", n(&|r| r.previous_peak_mm)),
        ("peak_se_mm", n(&|r| r.peak_se_mm)),
        ("growth_mm_per_day", n(&|r| r.growth_mm_per_day)),
        ("growth_threshold_mm", n(&|r| r.growth_threshold_mm)),
        ("track", t(&|r| r.track.clone())),
    ]
}

/// Where each defect's peak lies (`Geometry::place`), in the defects'
/// order, or why it has no place; and whether that is on a network (the
/// rows then carry `km`, `lon`, `lat`).
pub struct DefectPlaces {
    pub at: Vec<Result<[f64; 2], String>>,
    pub on_network: bool,
}

impl DefectPlaces {
    pub fn of(d: &[&DefectRow], g: &Geometry) -> DefectPlaces {
        DefectPlaces {
            at: d.iter().map(|r| g.place(&r.line, &r.track, r.peak_m)).collect(),
            on_network: g.is_network(),
        }
    }

    /// `[lon, lat]` of defect `i`, NaN (written null or empty) without a place.
    fn lon_lat(&self, i: usize) -> [f64; 2] {
        self.at[i].clone().unwrap_or([f64::NAN; 2])
    }
}

/// The defects' address on the network: `km` of the peak and its `lon`,
/// `lat` (NaN, written null, where the network does not hold the place).
fn network_columns(d: &[&DefectRow], p: &DefectPlaces) -> Vec<(&'static str, Col)> {
    let at: Vec<[f64; 2]> = (0..d.len()).map(|i| p.lon_lat(i)).collect();
    vec![
        ("km", Col::Num(d.iter().map(|r| r.peak_m / 1000.0).collect())),
        ("lon", Col::Num(at.iter().map(|p| p[0]).collect())),
        ("lat", Col::Num(at.iter().map(|p| p[1]).collect())),
    ]
}

/// CSV with a header; numbers at 0.01 m / 0.01 mm, empty when unknown;
/// text fields quoted when they hold a comma, quote or newline (RFC 4180).
/// The columns are the Parquet file's, in its order; with a network, `km`
/// at 0.00001 km (1 cm) and `lon`, `lat` at 1e-7 degrees.
pub fn defects_csv(d: &[&DefectRow], network: Option<&DefectPlaces>) -> String {
    let q = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    let f = |v: f64| {
        if v.is_finite() {
            format!("{v:.2}")
        } else {
            String::new()
        }
    };
    let g = |v: f64, places: usize| {
        if v.is_finite() {
            format!("{v:.places$}")
        } else {
            String::new()
        }
    };
    let mut out = String::from(
        "line,start_m,end_m,parameter,peak_m,peak_mm,limit_class,passes_seen,passes,first_seen,status,previous_peak_mm,\
         peak_se_mm,growth_mm_per_day,growth_threshold_mm,track",
    );
    if network.is_some() {
        out.push_str(",km,lon,lat");
    }
    out.push('\n');
    for (i, r) in d.iter().enumerate() {
        let _ = write!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            q(&r.line),
            f(r.start_m),
            f(r.end_m),
            r.parameter,
            f(r.peak_m),
            f(r.peak_mm),
            r.limit_class,
            r.passes_seen,
            r.passes,
            r.first_seen,
            r.status,
            f(r.previous_peak_mm),
            f(r.peak_se_mm),
            f(r.growth_mm_per_day),
            f(r.growth_threshold_mm),
            q(&r.track)
        );
        if let Some(places) = network {
            let [lon, lat] = places.lon_lat(i);
            let _ = write!(out, ",{},{},{}", g(r.peak_m / 1000.0, 5), g(lon, 7), g(lat, 7));
        }
        out.push('\n');
    }
    out
}

/// A FeatureCollection of Points at each defect's peak; the notes name
/// defects that could not be placed (no geometry for the line or track,
/// off its ends).
pub fn defects_geojson(d: &[&DefectRow], places: &DefectPlaces) -> (String, Vec<String>) {
    let mut features = Vec::new();
    let mut notes = Vec::new();
    for (r, at) in d.iter().zip(&places.at) {
        let [lon, lat] = match at {
            Ok(p) => *p,
            Err(why) => {
                notes.push(format!(
                    "line {}: defect at {:.1} m not placed: {why}",
                    super::line_label(&r.line, &r.track),
                    r.peak_m
                ));
                continue;
            }
        };
        let mut properties = json!({
            "line": r.line, "track": r.track, "parameter": r.parameter, "start_m": r.start_m, "end_m": r.end_m,
            "peak_m": r.peak_m, "peak_mm": r.peak_mm, "limit_class": r.limit_class,
            "passes_seen": r.passes_seen, "first_seen": r.first_seen, "status": r.status,
            "growth_mm_per_day": r.growth_mm_per_day,
        });
        if places.on_network {
            properties["km"] = json!(r.peak_m / 1000.0);
        }
        features.push(json!({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [lon, lat]},
            "properties": properties,
        }));
    }
    let fc = json!({"type": "FeatureCollection", "features": features});
    let mut s = serde_json::to_string_pretty(&fc).unwrap_or_default();
    s.push('\n');
    (s, notes)
}

/// One figure per fused output from a value per channel (NaN where missing).
fn triple(v: &[f64]) -> PerFused<f64> {
    PerFused::CHANNEL.map(|c| v.get(c).copied().unwrap_or(f64::NAN))
}

fn median_finite(v: &[f64]) -> f64 {
    let mut f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    super::estimate::median(&mut f)
}

/// The night's summary. `timings_s` and `peak_rss_mb` are what the run
/// cost; everything else is the same bytes for the same inputs.
fn summary_json(
    night: &Night,
    limits: &Limits,
    geo_notes: &[String],
    timings: &StageTimes,
    peak_rss: Option<f64>,
) -> Value {
    let mut runs_used = Vec::new();
    for l in &night.lines {
        for (j, &ri) in l.runs.iter().enumerate() {
            let r = &night.runs[ri];
            runs_used.push(json!({
                "run": r.id, "path": r.path, "line": r.line, "track": r.track,
                "direction": if r.decreasing { "decreasing" } else { "increasing" },
                "vehicle": r.vehicle,
                "mass_kg": r.mass_kg, "median_speed_mps": r.median_speed_mps,
                "masked_share": r.counts.share(), "masked": r.counts,
                "estimated_m": r.estimated_m, "masked_m": r.masked_m,
                "models": r.model_share,
                "correction": l.corrections[j],
                "sigma_mm": triple(&l.sigmas[j]),
            }));
        }
    }
    let runs_failed: Vec<Value> = night
        .failed
        .iter()
        .map(|f| json!({"path": f.path.display().to_string(), "reason": f.reason}))
        .collect();
    let mut lines = BTreeMap::new();
    let no_class = || -> BTreeMap<&str, usize> { LimitClass::ALL.iter().map(|c| (c.as_str(), 0)).collect() };
    let mut total = no_class();
    let mut status: BTreeMap<&str, usize> = [DefectStatus::New, DefectStatus::Growing, DefectStatus::Persisting]
        .iter()
        .map(|s| (s.as_str(), 0))
        .collect();
    let (mut worse, mut better) = (0usize, 0usize);
    // every grid point of every line: the one costly figure here
    let median_se: Vec<Vec<f64>> = night
        .lines
        .par_iter()
        .map(|l| l.fused.se.par_iter().map(|c| median_finite(c)).collect())
        .collect();
    for (l, median_se) in night.lines.iter().zip(&median_se) {
        let mut by_class = no_class();
        for d in &l.defects {
            *by_class.entry(d.limit_class.as_str()).or_default() += 1;
            *total.entry(d.limit_class.as_str()).or_default() += 1;
            *status.entry(d.status.as_str()).or_default() += 1;
        }
        let mut grades: BTreeMap<&str, usize> = BTreeMap::new();
        for s in &l.segments {
            *grades.entry(s.overall.as_str()).or_default() += 1;
            if s.d_sd[0] > 0.0 {
                worse += 1;
            } else if s.d_sd[0] < 0.0 {
                better += 1;
            }
        }
        let covered: Vec<usize> = (0..l.fused.passes.len()).filter(|&i| l.fused.passes[i] > 0).collect();
        let dx = l.dx_m;
        let span = |i: Option<&usize>| i.map_or(f64::NAN, |i| (l.fused.k0 + *i as i64) as f64 * dx);
        // a line's track 1 under the line's id, as before tracks were told
        lines.insert(
            super::line_label(&l.line, &l.track),
            json!({
                "line": l.line, "track": l.track,
                "passes": l.runs.len(),
                "from_m": span(covered.first()), "to_m": span(covered.last()),
                "speed_band_kmh": l.speed_kmh,
                "median_se_mm": triple(median_se),
                "segments_graded": l.segments.len(),
                "segments_by_overall_class": grades,
                // no estimated metre: no search, and zero would read as none there
                "defects_by_class": if l.coverage.covered_m > 0.0 { json!(by_class) } else { Value::Null },
                "graded": l.coverage,
                "notes": l.notes,
            }),
        );
    }
    status.insert(DefectStatus::Vanished.as_str(), night.vanished.len());
    let vanished: Vec<Value> = night
        .vanished
        .iter()
        .map(|d| json!({"line": d.line, "track": d.track, "parameter": d.parameter, "start_m": d.start_m, "end_m": d.end_m, "peak_mm": d.peak_mm, "first_seen": d.first_seen}))
        .collect();
    let mut notes = Vec::new();
    if let Some(why) = &night.nothing_graded {
        notes.push(format!("NOTHING GRADED: {why}"));
    }
    notes.push(GAUGE_NOTE.to_string());
    notes.extend(night.notes.iter().cloned());
    notes.extend(geo_notes.iter().cloned());
    let c = &night.coverage;
    let graded = json!({
        "runs": c.runs, "samples": c.samples, "masked_samples": c.masked_samples,
        "masked_share": c.masked_share(),
        "estimated_pass_m": c.estimated_pass_m, "masked_pass_m": c.masked_pass_m,
        "covered_m": c.covered_m, "graded_m": c.graded_m, "segments_graded": c.segments_graded,
        "lines": night.lines.len(),
        "lines_graded": night.lines.iter().filter(|l| l.coverage.segments_graded > 0).count(),
    });
    json!({
        "format": SUMMARY_FORMAT,
        "date": night.date,
        "status": if night.nothing_graded.is_some() { "nothing_graded" } else { "graded" },
        "nothing_graded": night.nothing_graded,
        "graded": graded,
        "runs_used": runs_used,
        "runs_failed": runs_failed,
        "lines": lines,
        // no estimated metre: no defect search was possible
        "defect_counts": if c.covered_m > 0.0 { json!(total) } else { Value::Null },
        "trend": {
            "previous_night": night.previous_night,
            "defects": status,
            "vanished": vanished,
            "segments_longitudinal_level_worse": worse,
            "segments_longitudinal_level_better": better,
        },
        "limits": limits,
        "notes": notes,
        // rounded to the millisecond and the tenth of a MB: a cost, not a result
        "timings_s": timings
            .ordered()
            .into_iter()
            .map(|(k, t)| (k, (t * 1000.0).round() / 1000.0))
            .map(|(k, t)| (k.to_string(), json!(t))).collect::<serde_json::Map<String, Value>>(),
        "peak_rss_mb": peak_rss.map(|m| (m * 10.0).round() / 10.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::outputs::{lock_folder, OutputError};

    fn night_folder(p: &Path, summary: &str) {
        std::fs::create_dir_all(p.join("estimates")).unwrap();
        std::fs::write(p.join("summary.json"), summary).unwrap();
    }

    #[test]
    fn leftovers_of_ours_are_cleaned_up_under_the_lock_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        let lock = lock_folder(out).unwrap();
        // killed after moving the old night aside, before the new one was in place
        night_folder(&out.join(".old-2026-03-01-4242"), "{\"date\": \"2026-03-01\"}");
        std::fs::create_dir_all(out.join(".tmp-2026-03-01-4242/estimates")).unwrap();
        // another night's temporary folder, another process id: stale as well
        std::fs::create_dir_all(out.join(".tmp-2026-03-02-17")).unwrap();
        // killed after the new night was in place: the old one goes
        night_folder(&out.join("2026-03-03"), "{\"new\": true}");
        night_folder(&out.join(".old-2026-03-03-5"), "{\"new\": false}");
        // not ours: a moved-aside name holding something else, names that
        // are not ours exactly
        let foreign = out.join(".old-2026-03-04-9");
        std::fs::create_dir_all(&foreign).unwrap();
        std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
        for other in [".tmp-backup", ".tmp-2026-03-05-x", ".tmp-2026-02-30-1"] {
            std::fs::create_dir_all(out.join(other)).unwrap();
        }
        recover_interrupted(out, &lock).unwrap();
        assert_eq!(
            std::fs::read_to_string(out.join("2026-03-01/summary.json")).unwrap(),
            "{\"date\": \"2026-03-01\"}"
        );
        assert_eq!(
            std::fs::read_to_string(out.join("2026-03-03/summary.json")).unwrap(),
            "{\"new\": true}"
        );
        for gone in [
            ".old-2026-03-01-4242",
            ".tmp-2026-03-01-4242",
            ".tmp-2026-03-02-17",
            ".old-2026-03-03-5",
        ] {
            assert!(!out.join(gone).exists(), "{gone} left");
        }
        assert_eq!(std::fs::read_to_string(foreign.join("notes.txt")).unwrap(), "mine");
        assert!(!out.join("2026-03-04").exists());
        for other in [".tmp-backup", ".tmp-2026-03-05-x", ".tmp-2026-02-30-1"] {
            assert!(out.join(other).exists(), "{other} removed");
        }
    }

    #[test]
    fn defects_csv_keeps_its_columns_and_adds_the_growth_ones_at_the_end() {
        use crate::assess::defects::DefectParameter;
        let row = |status, previous: f64, se: f64, growth: f64, threshold: f64| DefectRow {
            line: "north".into(),
            track: "1".into(),
            parameter: DefectParameter::LongitudinalLevelLeft,
            start_m: 1202.0,
            end_m: 1203.5,
            peak_m: 1202.75,
            peak_mm: -16.444,
            limit_class: LimitClass::Al,
            passes_seen: 3,
            passes: 3,
            first_seen: "2026-12-01".into(),
            status,
            previous_peak_mm: previous,
            peak_se_mm: se,
            growth_mm_per_day: growth,
            growth_threshold_mm: threshold,
        };
        let new = row(DefectStatus::New, f64::NAN, f64::NAN, f64::NAN, f64::NAN);
        let grown = row(DefectStatus::Growing, -14.886, 0.4962, 1.558, 1.3211);
        let csv = defects_csv(&[&new, &grown], None);
        let lines: Vec<&str> = csv.lines().collect();
        // the columns written before growth was judged, unchanged and first; then the track
        assert_eq!(
            lines[0],
            "line,start_m,end_m,parameter,peak_m,peak_mm,limit_class,passes_seen,passes,first_seen,status,\
             previous_peak_mm,peak_se_mm,growth_mm_per_day,growth_threshold_mm,track"
        );
        // a new defect of a single pass: all four unknown, empty
        assert_eq!(
            lines[1],
            "north,1202.00,1203.50,longitudinal_level_left,1202.75,-16.44,AL,3,3,2026-12-01,new,,,,,1"
        );
        assert_eq!(
            lines[2],
            "north,1202.00,1203.50,longitudinal_level_left,1202.75,-16.44,AL,3,3,2026-12-01,growing,-14.89,0.50,1.56,1.32,1"
        );
        let names: Vec<&str> = defect_columns(&[&grown]).iter().map(|c| c.0).collect();
        assert_eq!(
            names.join(","),
            lines[0],
            "the Parquet file has the CSV's columns, in its order"
        );
    }

    fn empty_night(date: &str, why: &str) -> Night {
        Night {
            date: date.into(),
            runs: vec![],
            failed: vec![],
            lines: vec![],
            vanished: vec![],
            previous_night: None,
            notes: vec![],
            coverage: Default::default(),
            nothing_graded: Some(why.into()),
            timings: StageTimes::new(),
        }
    }

    #[test]
    fn a_folder_named_like_a_date_is_replaced_only_when_it_is_a_night() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        let lock = lock_folder(out).unwrap();
        let theirs = out.join("2026-03-01");
        std::fs::create_dir_all(&theirs).unwrap();
        std::fs::write(theirs.join("thesis.pdf"), "precious").unwrap();
        let limits = Limits::default();
        let e = write_night(out, &empty_night("2026-03-01", "test"), &limits, None, &lock).unwrap_err();
        assert!(matches!(e, NightlyError::Output(OutputError::NotOurs { .. })), "{e}");
        assert!(e.to_string().contains("summary.json"), "{e}");
        assert_eq!(std::fs::read_to_string(theirs.join("thesis.pdf")).unwrap(), "precious");
        assert_eq!(std::fs::read_dir(&theirs).unwrap().count(), 1);
        // a night of ours is replaced
        let why = "none of the 0 files could be used";
        let dest = write_night(out, &empty_night("2026-03-02", why), &limits, None, &lock)
            .unwrap()
            .folder;
        write_night(out, &empty_night("2026-03-02", why), &limits, None, &lock).unwrap();
        let s: Value = serde_json::from_str(&std::fs::read_to_string(dest.join("summary.json")).unwrap()).unwrap();
        // a night that graded nothing says so and never reads as an all-clear
        assert_eq!(s["status"], "nothing_graded");
        assert_eq!(s["nothing_graded"], why);
        assert!(s["defect_counts"].is_null(), "{s}");
        assert_eq!(s["graded"]["graded_m"], 0.0);
        assert!(s["notes"][0].as_str().unwrap().starts_with("NOTHING GRADED"));
        let html = std::fs::read_to_string(dest.join("report.html")).unwrap();
        assert!(html.contains("Nothing graded"));
        // what the night cost: every stage, and the process's peak memory
        let t = s["timings_s"].as_object().unwrap();
        assert_eq!(t.len(), super::super::timing::STAGES.len(), "{t:?}");
        assert!(t["write"].as_f64().unwrap() >= 0.0);
        #[cfg(target_os = "linux")]
        assert!(s["peak_rss_mb"].as_f64().unwrap() > 1.0, "{s}");
    }
}
