//! Trends against earlier nights in the output folder (`OUT/<date>/`): the
//! change of each segment's standard deviation since the previous night,
//! a degradation rate (least-squares slope over every night up to this one,
//! mm per day; twist mm/m per day), and defects matched to the previous
//! night by parameter and overlapping chainage: new, growing (|peak| up by
//! more than the two nights' uncertainty allows, [`GrowthRule`]),
//! persisting; and those of the previous night not found again: vanished.
//!
//! Layer: workflows (nightly). May import the analysis layer's types and its siblings;
//! nothing above.

use super::fusion::Fused;
use super::select::PerFused;
use super::table::{num, read_mixed, text};
use super::{DefectRow, DefectStatus, SegmentRow, SD_PARAMS};
use crate::assess::defects::{DefectParameter, LimitClass};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Days since 1970-01-01 of a proleptic Gregorian date (H. Hinnant,
/// "chrono-Compatible Low-Level Date Algorithms", days_from_civil).
pub fn days_from_civil(date: &str) -> Option<i64> {
    let mut it = date.split('-');
    let y: i64 = it.next()?.parse().ok()?;
    let m: i64 = it.next()?.parse().ok()?;
    let d: i64 = it.next()?.parse().ok()?;
    if it.next().is_some() || !(1..=12).contains(&m) || !(1..=31).contains(&d) {
        return None;
    }
    let y = if m <= 2 { y - 1 } else { y };
    let era = (if y >= 0 { y } else { y - 399 }) / 400;
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    Some(era * 146_097 + doe - 719_468)
}

/// An earlier night as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct PastNight {
    pub date: String,
    pub day: i64,
    /// `(line, track, start_m) -> sd per SD_PARAMS`.
    pub segments: BTreeMap<(String, String, i64), [f64; 4]>,
    pub defects: Vec<DefectRow>,
}

/// Segment key on a millimetre grid of its start.
pub fn seg_key(line: &str, track: &str, start_m: f64) -> (String, String, i64) {
    (line.to_string(), track.to_string(), (start_m * 1000.0).round() as i64)
}

/// The `track` column of an earlier night's table; a night written before
/// tracks were told has none, and every row of it is on track `1`.
fn tracks(t: &BTreeMap<String, super::table::Col>, path: &Path, rows: usize) -> Result<Vec<String>, String> {
    if t.get("track").is_none() {
        return Ok(vec!["1".to_string(); rows]);
    }
    text(t, path, "track").map(|v| v.to_vec()).map_err(|e| e.to_string())
}

/// Complete nights (a `summary.json` present) dated before `date`, oldest
/// first; unreadable ones are returned as notes.
pub fn past_nights(out: &Path, date: &str) -> (Vec<PastNight>, Vec<String>) {
    let mut notes = Vec::new();
    let mut dirs: Vec<(String, PathBuf)> = match std::fs::read_dir(out) {
        Ok(rd) => rd
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let p = e.path();
                (days_from_civil(&name).is_some() && name.as_str() < date && p.join("summary.json").is_file())
                    .then_some((name, p))
            })
            .collect(),
        Err(_) => Vec::new(),
    };
    dirs.sort();
    let mut nights = Vec::new();
    for (name, p) in dirs {
        match read_night(&name, &p) {
            Ok(n) => nights.push(n),
            Err(e) => notes.push(format!("earlier night {name} not used: {e}")),
        }
    }
    (nights, notes)
}

fn read_night(date: &str, dir: &Path) -> Result<PastNight, String> {
    // a night that graded nothing has no segments or defects to compare
    // with: taken as the previous night, every defect would read as new
    let summary = std::fs::read_to_string(dir.join("summary.json")).map_err(|e| e.to_string())?;
    let status = serde_json::from_str::<serde_json::Value>(&summary).map_err(|e| format!("summary.json: {e}"))?;
    if status["status"] == "nothing_graded" {
        return Err("it graded nothing".into());
    }
    let sp = dir.join("segments.parquet");
    let t = read_mixed(&sp).map_err(|e| e.to_string())?;
    let lines = text(&t, &sp, "line").map_err(|e| e.to_string())?;
    let starts = num(&t, &sp, "start_m").map_err(|e| e.to_string())?;
    let seg_tracks = tracks(&t, &sp, lines.len())?;
    let sds: Vec<&[f64]> = SD_PARAMS
        .iter()
        .map(|p| num(&t, &sp, &format!("sd_{p}")))
        .collect::<Result<_, _>>()
        .map_err(|e| e.to_string())?;
    let mut segments = BTreeMap::new();
    for i in 0..lines.len() {
        segments.insert(
            seg_key(&lines[i], &seg_tracks[i], starts[i]),
            [sds[0][i], sds[1][i], sds[2][i], sds[3][i]],
        );
    }
    let dp = dir.join("defects.parquet");
    let t = read_mixed(&dp).map_err(|e| e.to_string())?;
    let g = |n: &str| num(&t, &dp, n).map_err(|e| e.to_string());
    let s = |n: &str| text(&t, &dp, n).map_err(|e| e.to_string());
    let (line, param, class, first) = (s("line")?, s("parameter")?, s("limit_class")?, s("first_seen")?);
    let track = tracks(&t, &dp, line.len())?;
    // the texts are ours; any other is a file we did not write
    let unknown = |col: &str, v: &str| format!("{}: {col} `{v}` is not one this job writes", dp.display());
    let (start, end, peak_m, peak, seen, passes) = (
        g("start_m")?,
        g("end_m")?,
        g("peak_m")?,
        g("peak_mm")?,
        g("passes_seen")?,
        g("passes")?,
    );
    // written since growth is judged on it; a night from before has none,
    // and its peaks take the rule's single-pass standard error
    let peak_se = match t.get("peak_se_mm") {
        None => vec![f64::NAN; line.len()],
        Some(_) => g("peak_se_mm")?.to_vec(),
    };
    let defects = (0..line.len())
        .map(|i| {
            Ok(DefectRow {
                line: line[i].clone(),
                track: track[i].clone(),
                parameter: DefectParameter::from_name(&param[i]).ok_or_else(|| unknown("parameter", &param[i]))?,
                start_m: start[i],
                end_m: end[i],
                peak_m: peak_m[i],
                peak_mm: peak[i],
                limit_class: LimitClass::from_name(&class[i]).ok_or_else(|| unknown("limit_class", &class[i]))?,
                passes_seen: seen[i] as u32,
                passes: passes[i] as u32,
                first_seen: first[i].clone(),
                // that night's status and growth are not read back:
                // tonight's matching sets them
                status: DefectStatus::New,
                previous_peak_mm: f64::NAN,
                peak_se_mm: peak_se[i],
                growth_mm_per_day: f64::NAN,
                growth_threshold_mm: f64::NAN,
            })
        })
        .collect::<Result<_, String>>()?;
    Ok(PastNight {
        date: date.to_string(),
        day: days_from_civil(date).ok_or_else(|| format!("`{date}` is not a date"))?,
        segments,
        defects,
    })
}

/// Least-squares slope of `(day, value)` points, per day; NaN with fewer
/// than two distinct days.
pub fn slope(points: &[(f64, f64)]) -> f64 {
    let pts: Vec<(f64, f64)> = points.iter().copied().filter(|p| p.1.is_finite()).collect();
    let n = pts.len() as f64;
    if pts.len() < 2 {
        return f64::NAN;
    }
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx <= 0.0 {
        return f64::NAN;
    }
    pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>() / sxx
}

/// Fills the trend columns of tonight's segments.
pub fn segment_trends(rows: &mut [SegmentRow], past: &[PastNight], today: i64) {
    for r in rows.iter_mut() {
        let key = seg_key(&r.line, &r.track, r.start_m);
        let hist: Vec<(f64, [f64; 4])> = past
            .iter()
            .filter_map(|n| n.segments.get(&key).map(|s| (n.day as f64, *s)))
            .collect();
        r.nights = hist.len() as u32 + 1;
        for p in 0..4 {
            r.d_sd[p] = hist.last().map_or(f64::NAN, |h| r.sd[p] - h.1[p]);
            let mut pts: Vec<(f64, f64)> = hist.iter().map(|h| (h.0, h.1[p])).collect();
            pts.push((today as f64, r.sd[p]));
            r.rate[p] = slope(&pts);
        }
    }
}

/// Whether two chainage spans overlap once widened by `tol_m`.
fn overlaps(a: (f64, f64), b: (f64, f64), tol_m: f64) -> bool {
    a.0 - tol_m <= b.1 && b.0 - tol_m <= a.1
}

/// When a defect found again counts as growing. Its peak is a D1 value of
/// the night's fused profile, known to within an uncertainty `u`: the
/// standard error of the peak ([`peak_se`]), or `single_pass_se_mm` per
/// fused channel where the night has none. The defect is growing when its
/// |peak| rose since the previous night by more than
/// `max(floor_mm, k sqrt(u_prev^2 + u_now^2))`; with independent, normal
/// errors an unchanged defect rises that much on a share 1 - Phi(k) of
/// nights (2.3 % at k = 2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GrowthRule {
    /// Coverage factor on the two nights' combined standard error.
    pub k: f64,
    /// Smallest rise called growth, mm, however small the standard errors
    /// get with many passes: errors that all of a night's passes share are
    /// in neither estimate of [`peak_se`] (the mean of the bank's errors at
    /// the defect's shape, which moves with the night's mix of speeds and
    /// loads), and a rise of a
    /// millimetre is a tenth of the smaller alert limits (longitudinal
    /// level 10 to 18 mm by default).
    pub floor_mm: f64,
    /// Standard error per fused channel of a night's peak without one (a
    /// single pass on the line, or a night written before `peak_se_mm`), mm:
    /// about a single pass's D1 RMS error (0.65 to 0.74 mm for the demo's
    /// bank on fresh runs). Two such nights then need a rise of 2 mm on a
    /// one-channel parameter, the fixed tolerance this rule replaced.
    pub single_pass_se_mm: f64,
}

impl Default for GrowthRule {
    fn default() -> Self {
        GrowthRule {
            k: 2.0,
            floor_mm: 1.0,
            single_pass_se_mm: 0.7,
        }
    }
}

/// The fused channels a parameter's signal is made of (DESIGN.md
/// definitions, as `line::line_track` grades them): the left rail's level
/// is I_vl, the right rail's I_vl - I_e, alignment I_ll.
fn signal_channels(param: DefectParameter) -> &'static [usize] {
    const C: PerFused<usize> = PerFused::CHANNEL;
    match param {
        DefectParameter::LongitudinalLevelLeft => &[C.vert_left],
        DefectParameter::LongitudinalLevelRight => &[C.vert_left, C.level],
        DefectParameter::AlignmentLeft | DefectParameter::AlignmentRight => &[C.lat_left],
    }
}

/// The standard error of a defect's peak, mm: the larger of two estimates.
/// The fusion's standard error at the peak's grid point, of the
/// parameter's signal (the right rail's level, I_vl - I_e, with the two
/// taken as independent: the root sum of squares), comes from each pass's
/// residual over the whole line; as the D1 filter's gain is at most 1 it
/// bounds the D1 value's standard error for errors of that size. But
/// errors that grow with the signal (each pass's sampling of a sharp dip,
/// its model's gain at its speed) are larger at a defect than along the
/// line, and show as the spread of the passes' own D1 values at the peak,
/// `at_peak`: their standard deviation over sqrt(n) is the standard error
/// of their mean, the fused peak. NaN when neither is known (a single pass).
pub fn peak_se(fused: &Fused, dx: f64, param: DefectParameter, peak_m: f64, at_peak: &[f64]) -> f64 {
    let i = (peak_m / dx).round() as i64 - fused.k0;
    let at = |c: usize| {
        usize::try_from(i)
            .ok()
            .and_then(|i| fused.se.get(c).and_then(|s| s.get(i)))
            .copied()
            .unwrap_or(f64::NAN)
    };
    let fusion = signal_channels(param)
        .iter()
        .map(|&c| at(c).powi(2))
        .sum::<f64>()
        .sqrt();
    let v: Vec<f64> = at_peak.iter().copied().filter(|v| v.is_finite()).collect();
    let spread = if v.len() >= 2 {
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt()
    } else {
        f64::NAN
    };
    // f64::max takes the known one where the other is NaN
    fusion.max(spread)
}

impl GrowthRule {
    /// The uncertainty of a night's peak: its standard error, or the
    /// single-pass one of each of its signal's channels.
    fn uncertainty(&self, d: &DefectRow) -> f64 {
        if d.peak_se_mm.is_finite() {
            d.peak_se_mm
        } else {
            self.single_pass_se_mm * (signal_channels(d.parameter).len() as f64).sqrt()
        }
    }

    /// The rise of |peak| from `previous` to `now` beyond which the defect
    /// is growing, mm.
    pub fn threshold(&self, previous: &DefectRow, now: &DefectRow) -> f64 {
        let combined = self.uncertainty(previous).hypot(self.uncertainty(now));
        (self.k * combined).max(self.floor_mm)
    }
}

/// Matches tonight's defects to the previous night's, one to one: a pair
/// needs the same line, track and parameter, peaks of the same sign (a dip is not
/// the overshoot beside it) and spans that overlap once widened by
/// `tol_m`; pairs are taken greedily by peak distance. Sets status (`new`,
/// `growing` when |peak| rose by more than `rule`'s threshold,
/// `persisting`), first_seen, previous_peak_mm, the growth per day since
/// the previous night and the threshold, and returns the previous night's
/// defects on covered track not found again (`covered(line, track, start,
/// end)` says whether tonight assessed that span).
pub fn match_defects(
    rows: &mut [DefectRow],
    previous: Option<&PastNight>,
    date: &str,
    tol_m: f64,
    rule: &GrowthRule,
    covered: impl Fn(&str, &str, f64, f64) -> bool,
) -> Vec<DefectRow> {
    let prev: &[DefectRow] = previous.map_or(&[], |p| p.defects.as_slice());
    // past nights are dated before tonight: at least one day between
    let days = match (previous, days_from_civil(date)) {
        (Some(p), Some(today)) => (today - p.day) as f64,
        _ => f64::NAN,
    };
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        for (j, p) in prev.iter().enumerate() {
            if p.line == r.line
                && p.track == r.track
                && p.parameter == r.parameter
                && p.peak_mm.signum() == r.peak_mm.signum()
                && overlaps((p.start_m, p.end_m), (r.start_m, r.end_m), tol_m)
            {
                pairs.push(((p.peak_m - r.peak_m).abs(), i, j));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut used = vec![false; prev.len()];
    let mut matched: Vec<Option<usize>> = vec![None; rows.len()];
    for (_, i, j) in pairs {
        if matched[i].is_none() && !used[j] {
            matched[i] = Some(j);
            used[j] = true;
        }
    }
    for (r, m) in rows.iter_mut().zip(&matched) {
        match m {
            Some(j) => {
                let p = &prev[*j];
                r.first_seen = p.first_seen.clone();
                r.previous_peak_mm = p.peak_mm;
                let rise = r.peak_mm.abs() - p.peak_mm.abs();
                r.growth_mm_per_day = rise / days;
                r.growth_threshold_mm = rule.threshold(p, r);
                r.status = if rise > r.growth_threshold_mm {
                    DefectStatus::Growing
                } else {
                    DefectStatus::Persisting
                };
            }
            None => {
                r.first_seen = date.to_string();
                r.status = DefectStatus::New;
                r.growth_mm_per_day = f64::NAN;
                r.growth_threshold_mm = f64::NAN;
            }
        }
    }
    prev.iter()
        .zip(&used)
        .filter(|(p, u)| !**u && covered(&p.line, &p.track, p.start_m, p.end_m))
        .map(|(p, _)| {
            let mut v = p.clone();
            v.status = DefectStatus::Vanished;
            v
        })
        .collect()
}

#[cfg(test)]
mod tests;
