//! One line's assessment for the night, in two halves: its runs aligned to
//! each other (`align`) and fused per grid point (`fusion`) by
//! [`place_line`]; the fused profile graded per segment (`assess::grading`)
//! and searched for isolated defects (`assess::defects`), each defect with
//! the passes that show it on their own, by [`grade_line`]. The nightly job
//! grades one line while it places the next.
//!
//! Layer: workflows (nightly). May import the analysis layer (`assess`), the
//! track and data types; nothing above.

use super::align::align_runs;
use super::chainage::{Correction, GridProfile};
use super::estimate::median;
use super::fusion::{fuse_line, Fused, PassBands};
use super::select::PerFused;
use super::timing::StageTimes;
use super::{
    Coverage, DefectRow, DefectStatus, Limits, LineResult, NightlyError, NightlyParams, RunResult, SegmentRow,
};
use crate::assess::defects::{detect_defects, Defect, DefectParameter};
use crate::assess::grading::{grade, QualityClass};
use crate::assess::metrics::en_band_masked;
use crate::data::Track;
use crate::track::bands::Band;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// A line's runs placed on the grid and fused, waiting to be graded: all
/// that grading needs, without the runs' samples.
pub struct Placed {
    pub corrections: Vec<Correction>,
    /// Each run's profile on the grid, corrected.
    pub profiles: Vec<GridProfile>,
    pub fused: Fused,
    pub sigmas: Vec<Vec<f64>>,
    /// Median of the runs' median speeds, km/h.
    pub speed_kmh: f64,
    /// How a line of several vehicle types was fused (`fusion::fuse_line`).
    pub fusion_note: Option<String>,
}

/// Aligns and fuses one line's runs (the parallel, memory-heavy half of a
/// line's assessment; [`grade_line`] is the rest).
pub fn place_line(
    line: &str,
    runs: &[&RunResult],
    p: &NightlyParams,
    times: &mut StageTimes,
) -> Result<Placed, NightlyError> {
    let dx = p.dx_m;
    let (lo, hi) = runs
        .iter()
        .flat_map(|r| r.pos.iter())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)));
    if !(lo.is_finite() && hi.is_finite()) {
        return Err(NightlyError::Assess {
            line: line.into(),
            what: "no positions".into(),
        });
    }
    let pivot = (0.5 * (lo + hi) / dx).round() * dx;
    let (corrections, profiles) = times.time("align", || align_runs(runs, p, pivot));
    let refs: Vec<&GridProfile> = profiles.iter().collect();
    let bands: Vec<PassBands> = runs
        .iter()
        .map(|r| PassBands {
            vehicle_type: &r.vehicle_type,
            accuracy: r.band_accuracy.as_deref(),
        })
        .collect();
    let (fused, sigmas, fusion_note) = times.time("fuse", || fuse_line(&refs, &bands, dx, &p.fusion));
    let mut speeds: Vec<f64> = runs
        .iter()
        .map(|r| r.median_speed_mps)
        .filter(|v| v.is_finite())
        .collect();
    Ok(Placed {
        corrections,
        profiles,
        fused,
        sigmas,
        speed_kmh: 3.6 * median(&mut speeds),
        fusion_note,
    })
}

/// Grades a placed line and lists its defects, each with the passes that
/// show it on their own; `runs` are the line's runs (their samples may be
/// gone: only their counts are read).
pub fn grade_line(
    line: &str,
    track_id: &str,
    placed: Placed,
    runs: &[RunResult],
    p: &NightlyParams,
    limits: &Limits,
    times: &mut StageTimes,
) -> Result<LineResult, NightlyError> {
    let dx = p.dx_m;
    let t_grade = std::time::Instant::now();
    let Placed {
        corrections,
        profiles,
        fused,
        sigmas,
        speed_kmh,
        fusion_note,
    } = placed;
    let label = super::line_label(line, track_id);
    let mut notes: Vec<String> = fusion_note.into_iter().map(|n| format!("line {label}: {n}")).collect();
    let track = line_track(&fused, dx, limits.grading.segment_m);
    let grades = || grade(&track, &limits.grading);
    let detected = || detect_defects(&track, speed_kmh, &limits.defects);
    // side by side, unless the line is so long that their band-passes are
    // better not held at once
    let (grades, detected) = if track.len() > super::outputs::LONG_LINE_POINTS {
        (grades(), detected())
    } else {
        rayon::join(grades, detected)
    };
    let grades = grades.map_err(|e| NightlyError::Assess {
        line: label.clone(),
        what: e.to_string(),
    })?;
    let segments = grades
        .iter()
        .map(|g| {
            let sd = [g.sd.longitudinal_level, g.sd.alignment, g.sd.cross_level, g.sd.twist];
            let cl = [
                g.class.longitudinal_level,
                g.class.alignment,
                g.class.cross_level,
                g.class.twist,
            ];
            let overall = cl.iter().copied().max().unwrap_or(QualityClass::E);
            SegmentRow {
                line: line.into(),
                track: track_id.into(),
                start_m: g.start_m,
                end_m: g.end_m,
                sd,
                class: cl,
                overall,
                d_sd: [f64::NAN; 4],
                rate: [f64::NAN; 4],
                nights: 1,
            }
        })
        .collect();
    let defects = match detected {
        Ok(d) => {
            let al = limits.defects.limits_for(speed_kmh).ok();
            let d: Vec<_> = d
                .into_iter()
                .filter(|d| d.parameter != DefectParameter::AlignmentRight)
                .collect();
            let d1 = PassSignals::for_defects(&profiles, dx, &d);
            d.into_iter()
                .map(|d| {
                    let limit = al.map_or(f64::INFINITY, |l| {
                        if d.parameter.is_alignment() {
                            l.alignment.al_mm
                        } else {
                            l.longitudinal_level.al_mm
                        }
                    });
                    let (seen, covering, at_peak) =
                        passes_seeing(&d1, d.parameter, d.start_m, d.end_m, d.peak_m, limit, dx);
                    DefectRow {
                        line: line.into(),
                        track: track_id.into(),
                        parameter: d.parameter,
                        start_m: d.start_m,
                        end_m: d.end_m,
                        peak_m: d.peak_m,
                        peak_mm: d.peak_mm,
                        limit_class: d.limit_class,
                        passes_seen: seen,
                        passes: covering,
                        first_seen: String::new(),
                        status: DefectStatus::New,
                        previous_peak_mm: f64::NAN,
                        peak_se_mm: super::trend::peak_se(&fused, dx, d.parameter, d.peak_m, &at_peak),
                        growth_mm_per_day: f64::NAN,
                        growth_threshold_mm: f64::NAN,
                    }
                })
                .collect()
        }
        Err(e) => {
            notes.push(format!("line {label}: defects not assessed: {e}"));
            Vec::new()
        }
    };
    let mut coverage = Coverage::of_runs(runs);
    coverage.covered_m = fused.passes.iter().filter(|p| **p > 0).count() as f64 * dx;
    coverage.graded_m = grades.iter().map(|g| g.end_m - g.start_m).sum();
    coverage.segments_graded = grades.len();
    times.add("grade", t_grade.elapsed().as_secs_f64());
    Ok(LineResult {
        line: line.into(),
        track: track_id.into(),
        runs: Vec::new(),
        corrections,
        sigmas,
        fused,
        dx_m: dx,
        speed_kmh,
        segments,
        defects,
        notes,
        coverage,
    })
}

/// The graded track of a fused profile (DESIGN.md definitions): vert_left =
/// I_vl, vert_right = I_vl - I_e, both lateral rails I_ll. The grid is
/// padded with NaN in front to a multiple of `segment_m`, so that segments
/// keep the same borders from night to night.
pub fn line_track(f: &Fused, dx: f64, segment_m: f64) -> Track {
    let x0 = f.k0 as f64 * dx;
    let start = (x0 / segment_m).floor() * segment_m;
    let pad = ((x0 - start) / dx).round().max(0.0) as usize;
    // made padded straight away: a long line's channels are not copied twice
    fn padded(pad: usize, v: impl Iterator<Item = f64>) -> Vec<f64> {
        std::iter::repeat_n(f64::NAN, pad).chain(v).collect()
    }
    let ll = padded(pad, f.values[0].iter().copied());
    Track {
        x0: start,
        dx,
        lat_left: ll.clone(),
        lat_right: ll,
        vert_left: padded(pad, f.values[1].iter().copied()),
        vert_right: padded(pad, f.values[1].iter().zip(&f.values[2]).map(|(v, e)| v - e)),
        curvature: Vec::new(),
        cant_mm: Vec::new(),
        meta: BTreeMap::new(),
    }
}

/// The signals a line's defects are judged by, per pass: D1 of the left
/// rail's level, of the right rail's level or of the alignment, each made
/// once per pass (a line's defects share them), all of them up front and
/// over the threads: for the night's last line nothing else is left to run
/// beside them.
struct PassSignals<'a> {
    profiles: &'a [GridProfile],
    /// Per pass, in [`signal_slot`] order, the signals of the defects whose
    /// peak the pass covers.
    d1: Vec<[Option<Vec<f64>>; 3]>,
}

/// Where a parameter's D1 signal is kept: the left rail's level (I_vl),
/// the right rail's level (I_vl - I_e), or the alignment of both rails
/// (I_ll, the fused lateral output).
fn signal_slot(param: DefectParameter) -> usize {
    match param {
        DefectParameter::LongitudinalLevelLeft => 0,
        DefectParameter::LongitudinalLevelRight => 1,
        DefectParameter::AlignmentLeft | DefectParameter::AlignmentRight => 2,
    }
}

impl<'a> PassSignals<'a> {
    /// The signals `defects` are judged by, in every pass that covers them.
    fn for_defects(profiles: &'a [GridProfile], dx: f64, defects: &[Defect]) -> Self {
        let mut wanted: Vec<[Option<DefectParameter>; 3]> = vec![[None; 3]; profiles.len()];
        for d in defects {
            for (w, pr) in wanted.iter_mut().zip(profiles) {
                if covers(pr, d.peak_m, dx) {
                    w[signal_slot(d.parameter)] = Some(d.parameter);
                }
            }
        }
        let todo: Vec<(usize, DefectParameter)> = wanted
            .iter()
            .enumerate()
            .flat_map(|(r, w)| w.iter().flatten().map(move |&param| (r, param)))
            .collect();
        let made: Vec<Vec<f64>> = todo
            .par_iter()
            .map(|&(r, param)| d1_signal(&profiles[r], dx, param))
            .collect();
        let mut d1: Vec<[Option<Vec<f64>>; 3]> = profiles.iter().map(|_| Default::default()).collect();
        for ((r, param), signal) in todo.into_iter().zip(made) {
            d1[r][signal_slot(param)] = Some(signal);
        }
        PassSignals { profiles, d1 }
    }

    /// D1 of pass `r`'s signal for `param`, for a pass that covers a
    /// defect of `param` ([`covers`]).
    fn get(&self, r: usize, param: DefectParameter) -> &[f64] {
        self.d1[r][signal_slot(param)]
            .as_deref()
            .expect("made for every pass covering a defect")
    }
}

/// D1 of a pass's signal for `param`.
fn d1_signal(pr: &GridProfile, dx: f64, param: DefectParameter) -> Vec<f64> {
    let ch = PerFused::CHANNEL;
    let signal: Vec<f64> = match param {
        DefectParameter::LongitudinalLevelLeft => pr.values[ch.vert_left].clone(),
        DefectParameter::LongitudinalLevelRight => {
            let (vl, e) = (&pr.values[ch.vert_left], &pr.values[ch.level]);
            vl.iter().zip(e).map(|(v, e)| v - e).collect()
        }
        DefectParameter::AlignmentLeft | DefectParameter::AlignmentRight => pr.values[ch.lat_left].clone(),
    };
    en_band_masked(&signal, dx, Band::D1)
}

/// Whether a pass has a value at `peak` (m): whether it covers a defect.
fn covers(pr: &GridProfile, peak: f64, dx: f64) -> bool {
    pr.at(0, (peak / dx).round() as i64).is_finite()
}

/// How many passes show the defect on their own (their D1 signal exceeds
/// `limit` within the span, widened by 1 m), how many cover its peak, and
/// the D1 value of each covering pass at the peak.
fn passes_seeing(
    passes: &PassSignals,
    param: DefectParameter,
    start: f64,
    end: f64,
    peak: f64,
    limit: f64,
    dx: f64,
) -> (u32, u32, Vec<f64>) {
    let (mut seen, mut covering) = (0u32, 0u32);
    let mut at_peak = Vec::new();
    for r in 0..passes.profiles.len() {
        let pr = &passes.profiles[r];
        if !covers(pr, peak, dx) {
            continue;
        }
        let k_peak = (peak / dx).round() as i64;
        covering += 1;
        let k0 = pr.k0;
        let d1 = passes.get(r, param);
        let k_lo = ((start - 1.0) / dx).floor() as i64 - k0;
        let k_hi = ((end + 1.0) / dx).ceil() as i64 - k0;
        let hit = (k_lo.max(0)..k_hi.min(d1.len() as i64)).any(|i| d1[i as usize].abs() > limit);
        if hit {
            seen += 1;
        }
        if let Some(v) = usize::try_from(k_peak - k0).ok().and_then(|i| d1.get(i)) {
            at_peak.push(*v);
        }
    }
    (seen, covering, at_peak)
}
