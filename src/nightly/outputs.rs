//! The files of a night, `OUT/<date>/`:
//!
//! - `estimates/<line>.parquet`: fused profile, columns `x` (m), `I_ll`,
//!   `I_vl`, `I_e` (mm), `I_ll_se`, `I_vl_se`, `I_e_se` (standard error, mm;
//!   null with a single pass), `passes`; null where no pass covers the point.
//! - `segments.parquet`: `line`, `start_m`, `end_m`, per parameter P of
//!   longitudinal_level, alignment, cross_level, twist: `sd_P` (D1, mm;
//!   twist mm/m), `class_P` (A-E), `d_sd_P` (change since the previous
//!   night), `rate_P` (per day); `overall`, `nights`.
//! - `defects.parquet` and `defects.csv`: `line`, `start_m`, `end_m`,
//!   `parameter`, `peak_m`, `peak_mm`, `limit_class`, `passes_seen`,
//!   `passes`, `first_seen`, `status`, `previous_peak_mm`.
//! - `defects.geojson` when the fleet has a line geometry.
//! - `summary.json` and `report.html`.
//!
//! The night is written to a hidden temporary folder and renamed into place
//! when complete; no timestamps, sorted iteration: the same night gives the
//! same bytes.

use super::geo::Polyline;
use super::table::{write_mixed, Col};
use super::{io_err, DefectRow, Limits, Night, NightlyError, GAUGE_NOTE, SD_PARAMS};
use crate::data::table::{write_bytes_atomic, write_table, Column};
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::{Path, PathBuf};

pub const SUMMARY_FORMAT: &str = "fleetgeom-nightly/1";

/// Writes the night and moves it into `out/<date>`; returns that folder.
pub fn write_night(
    out: &Path,
    night: &Night,
    limits: &Limits,
    geometry: Option<&BTreeMap<String, Polyline>>,
) -> Result<PathBuf, NightlyError> {
    recover_interrupted(out, &night.date)?;
    let tmp = out.join(format!(".tmp-{}-{}", night.date, std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    std::fs::create_dir_all(tmp.join("estimates")).map_err(io_err(&tmp))?;
    let result = write_files(&tmp, night, limits, geometry);
    if let Err(e) = result {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let dest = out.join(&night.date);
    let old = out.join(format!(".old-{}-{}", night.date, std::process::id()));
    if dest.exists() {
        std::fs::rename(&dest, &old).map_err(io_err(&dest))?;
    }
    std::fs::rename(&tmp, &dest).map_err(io_err(&dest))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    Ok(dest)
}

/// Cleans up after a run killed while replacing this night: a night moved
/// aside (`.old-<date>-<pid>`) with nothing in its place is put back, and
/// temporary folders of the date are removed (nightly runs on one output
/// folder are not meant to overlap).
pub fn recover_interrupted(out: &Path, date: &str) -> Result<(), NightlyError> {
    let dest = out.join(date);
    let Ok(rd) = std::fs::read_dir(out) else {
        return Ok(());
    };
    let mut names: Vec<(String, PathBuf)> = rd
        .flatten()
        .map(|e| (e.file_name().to_string_lossy().into_owned(), e.path()))
        .collect();
    names.sort();
    for (name, path) in names {
        if name.starts_with(&format!(".old-{date}-")) {
            if dest.exists() {
                std::fs::remove_dir_all(&path).map_err(io_err(&path))?;
            } else {
                std::fs::rename(&path, &dest).map_err(io_err(&path))?;
            }
        } else if name.starts_with(&format!(".tmp-{date}-")) {
            std::fs::remove_dir_all(&path).map_err(io_err(&path))?;
        }
    }
    Ok(())
}

fn write_files(
    dir: &Path,
    night: &Night,
    limits: &Limits,
    geometry: Option<&BTreeMap<String, Polyline>>,
) -> Result<(), NightlyError> {
    let dx = limits_dx(night);
    for l in &night.lines {
        let f = &l.fused;
        let n = f.passes.len();
        let x: Vec<f64> = (0..n).map(|i| (f.k0 + i as i64) as f64 * dx).collect();
        let passes: Vec<f64> = f.passes.iter().map(|p| *p as f64).collect();
        let valid: Vec<Vec<bool>> = f
            .values
            .iter()
            .chain(&f.se)
            .map(|c| c.iter().map(|v| v.is_finite()).collect())
            .collect();
        let names = ["I_ll", "I_vl", "I_e", "I_ll_se", "I_vl_se", "I_e_se"];
        let mut cols = vec![Column::new("x", &x)];
        for (k, c) in f.values.iter().chain(&f.se).enumerate() {
            cols.push(Column {
                name: names[k],
                values: c,
                valid: Some(&valid[k]),
            });
        }
        cols.push(Column::new("passes", &passes));
        let mut meta = BTreeMap::new();
        meta.insert("fleetgeom.kind".to_string(), "fused_profile".to_string());
        meta.insert("fleetgeom.schema".to_string(), "1".to_string());
        meta.insert("line".to_string(), l.line.clone());
        meta.insert("date".to_string(), night.date.clone());
        meta.insert("dx_m".to_string(), format!("{dx}"));
        meta.insert("note".to_string(), GAUGE_NOTE.to_string());
        write_table(&dir.join("estimates").join(format!("{}.parquet", l.line)), &cols, &meta)?;
    }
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
            Col::Text(segs.iter().map(|s| s.class[k].clone()).collect()),
        ));
        cols.push((format!("d_sd_{p}"), Col::Num(segs.iter().map(|s| s.d_sd[k]).collect())));
        cols.push((format!("rate_{p}"), Col::Num(segs.iter().map(|s| s.rate[k]).collect())));
    }
    cols.push((
        "overall".into(),
        Col::Text(segs.iter().map(|s| s.overall.clone()).collect()),
    ));
    cols.push((
        "nights".into(),
        Col::Num(segs.iter().map(|s| s.nights as f64).collect()),
    ));
    let named: Vec<(&str, Col)> = cols.iter().map(|(n, c)| (n.as_str(), c.clone())).collect();
    let mut meta = BTreeMap::new();
    meta.insert("date".to_string(), night.date.clone());
    meta.insert("note".to_string(), GAUGE_NOTE.to_string());
    write_mixed(&dir.join("segments.parquet"), &named, &meta)?;

    let defects: Vec<&DefectRow> = night.lines.iter().flat_map(|l| &l.defects).collect();
    write_mixed(&dir.join("defects.parquet"), &defect_columns(&defects), &meta)?;
    write_bytes_atomic(&dir.join("defects.csv"), defects_csv(&defects).as_bytes())?;
    let mut geo_notes = Vec::new();
    if let Some(g) = geometry {
        let (text, missing) = defects_geojson(&defects, g);
        write_bytes_atomic(&dir.join("defects.geojson"), text.as_bytes())?;
        geo_notes = missing;
    }
    let summary = summary_json(night, limits, &geo_notes);
    let mut text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    text.push('\n');
    write_bytes_atomic(&dir.join("summary.json"), text.as_bytes())?;
    let html = super::report::night_html(night, limits, dx, &geo_notes);
    write_bytes_atomic(&dir.join("report.html"), html.as_bytes())?;
    Ok(())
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
        ("parameter", t(&|r| r.parameter.clone())),
        ("peak_m", n(&|r| r.peak_m)),
        ("peak_mm", n(&|r| r.peak_mm)),
        ("limit_class", t(&|r| r.limit_class.clone())),
        ("passes_seen", n(&|r| r.passes_seen as f64)),
        ("passes", n(&|r| r.passes as f64)),
        ("first_seen", t(&|r| r.first_seen.clone())),
        ("status", t(&|r| r.status.clone())),
        ("previous_peak_mm", n(&|r| r.previous_peak_mm)),
    ]
}

/// CSV with a header; numbers at 0.01 m / 0.01 mm, empty when unknown;
/// text fields quoted when they hold a comma, quote or newline (RFC 4180).
pub fn defects_csv(d: &[&DefectRow]) -> String {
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
    let mut out = String::from(
        "line,start_m,end_m,parameter,peak_m,peak_mm,limit_class,passes_seen,passes,first_seen,status,previous_peak_mm\n",
    );
    for r in d {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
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
            f(r.previous_peak_mm)
        );
    }
    out
}

/// A FeatureCollection of Points at each defect's peak; the notes name
/// defects that could not be placed (line without geometry, off its ends).
pub fn defects_geojson(d: &[&DefectRow], lines: &BTreeMap<String, Polyline>) -> (String, Vec<String>) {
    let mut features = Vec::new();
    let mut notes = Vec::new();
    for r in d {
        let Some(p) = lines.get(&r.line) else {
            notes.push(format!(
                "line {}: no geometry, defect at {:.1} m not placed",
                r.line, r.peak_m
            ));
            continue;
        };
        let Some([lon, lat]) = p.locate(r.peak_m) else {
            notes.push(format!(
                "line {}: defect at {:.1} m lies off the geometry",
                r.line, r.peak_m
            ));
            continue;
        };
        features.push(json!({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [lon, lat]},
            "properties": {
                "line": r.line, "parameter": r.parameter, "start_m": r.start_m, "end_m": r.end_m,
                "peak_m": r.peak_m, "peak_mm": r.peak_mm, "limit_class": r.limit_class,
                "passes_seen": r.passes_seen, "first_seen": r.first_seen, "status": r.status,
            }
        }));
    }
    let fc = json!({"type": "FeatureCollection", "features": features});
    let mut s = serde_json::to_string_pretty(&fc).unwrap_or_default();
    s.push('\n');
    (s, notes)
}

#[derive(Serialize)]
struct ChannelTriple {
    #[serde(rename = "I_ll")]
    ll: f64,
    #[serde(rename = "I_vl")]
    vl: f64,
    #[serde(rename = "I_e")]
    e: f64,
}

fn triple(v: &[f64]) -> ChannelTriple {
    let g = |k: usize| v.get(k).copied().unwrap_or(f64::NAN);
    ChannelTriple {
        ll: g(0),
        vl: g(1),
        e: g(2),
    }
}

fn median_finite(v: &[f64]) -> f64 {
    let mut f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    super::median(&mut f)
}

fn summary_json(night: &Night, limits: &Limits, geo_notes: &[String]) -> Value {
    let mut runs_used = Vec::new();
    for l in &night.lines {
        for (j, &ri) in l.runs.iter().enumerate() {
            let r = &night.runs[ri];
            runs_used.push(json!({
                "run": r.id, "path": r.path, "line": r.line, "vehicle": r.vehicle,
                "mass_kg": r.mass_kg, "median_speed_mps": r.median_speed_mps,
                "masked_share": r.counts.share(), "masked": r.counts,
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
    let mut total: BTreeMap<String, usize> = ["AL", "IL", "IAL"].iter().map(|k| (k.to_string(), 0)).collect();
    let mut status: BTreeMap<String, usize> = ["new", "growing", "persisting"]
        .iter()
        .map(|k| (k.to_string(), 0))
        .collect();
    let (mut worse, mut better) = (0usize, 0usize);
    for l in &night.lines {
        let mut by_class: BTreeMap<String, usize> = ["AL", "IL", "IAL"].iter().map(|k| (k.to_string(), 0)).collect();
        for d in &l.defects {
            *by_class.entry(d.limit_class.clone()).or_default() += 1;
            *total.entry(d.limit_class.clone()).or_default() += 1;
            *status.entry(d.status.clone()).or_default() += 1;
        }
        let mut grades: BTreeMap<String, usize> = BTreeMap::new();
        for s in &l.segments {
            *grades.entry(s.overall.clone()).or_default() += 1;
            if s.d_sd[0] > 0.0 {
                worse += 1;
            } else if s.d_sd[0] < 0.0 {
                better += 1;
            }
        }
        let covered: Vec<usize> = (0..l.fused.passes.len()).filter(|&i| l.fused.passes[i] > 0).collect();
        let dx = l.dx_m;
        let span = |i: Option<&usize>| i.map_or(f64::NAN, |i| (l.fused.k0 + *i as i64) as f64 * dx);
        lines.insert(
            l.line.clone(),
            json!({
                "passes": l.runs.len(),
                "from_m": span(covered.first()), "to_m": span(covered.last()),
                "speed_band_kmh": l.speed_kmh,
                "median_se_mm": triple(&l.fused.se.iter().map(|c| median_finite(c)).collect::<Vec<_>>()),
                "segments_graded": l.segments.len(),
                "segments_by_overall_class": grades,
                "defects_by_class": by_class,
                "notes": l.notes,
            }),
        );
    }
    status.insert("vanished".into(), night.vanished.len());
    let vanished: Vec<Value> = night
        .vanished
        .iter()
        .map(|d| json!({"line": d.line, "parameter": d.parameter, "start_m": d.start_m, "end_m": d.end_m, "peak_mm": d.peak_mm, "first_seen": d.first_seen}))
        .collect();
    let mut notes = vec![GAUGE_NOTE.to_string()];
    notes.extend(night.notes.iter().cloned());
    notes.extend(geo_notes.iter().cloned());
    json!({
        "format": SUMMARY_FORMAT,
        "date": night.date,
        "runs_used": runs_used,
        "runs_failed": runs_failed,
        "lines": lines,
        "defect_counts": total,
        "trend": {
            "previous_night": night.previous_night,
            "defects": status,
            "vanished": vanished,
            "segments_longitudinal_level_worse": worse,
            "segments_longitudinal_level_better": better,
        },
        "limits": limits,
        "notes": notes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interrupted_replacement_is_undone() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        // killed after moving the old night aside, before the new one was in place
        let old = out.join(".old-2026-03-01-4242");
        std::fs::create_dir_all(&old).unwrap();
        std::fs::write(old.join("summary.json"), "{\"date\": \"2026-03-01\"}").unwrap();
        std::fs::create_dir_all(out.join(".tmp-2026-03-01-4242/estimates")).unwrap();
        std::fs::create_dir_all(out.join(".tmp-2026-03-02-4242")).unwrap();
        recover_interrupted(out, "2026-03-01").unwrap();
        assert_eq!(
            std::fs::read_to_string(out.join("2026-03-01/summary.json")).unwrap(),
            "{\"date\": \"2026-03-01\"}"
        );
        assert!(!old.exists());
        assert!(!out.join(".tmp-2026-03-01-4242").exists());
        // another night's folders are left alone
        assert!(out.join(".tmp-2026-03-02-4242").exists());
    }
}
