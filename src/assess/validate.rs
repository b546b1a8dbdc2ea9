//! The `validate` job: estimate on held-out recordings with a model and
//! score every output channel (thesis 3.4) broadband, in D1 and D2, with the
//! warning test, where the truth is known: at the recordings' own samples.
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use super::report::{channel_report_runs, join_runs, run_gap, ReportError, RunPair, ValidationReport};
use super::warning::{check_grey_margin, ChannelKind, Slot, WarningError, DEFAULT_GREY_MARGIN};
use crate::compute::Backend;
use crate::data::resample::interp;
use crate::data::Recording;
use crate::ident::fit::{band_in_distance, MIN_SPEED_MPS};
use crate::ident::{Estimate, IdentError, Model, Output};
use std::collections::BTreeMap;

/// Signals of one channel for the plots.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelSeries {
    /// Chainage of each sample, m.
    pub x_m: Vec<f64>,
    pub actual: Vec<f64>,
    /// NaN where masked.
    pub estimate: Vec<f64>,
    /// Index ranges of the warning test's slots in these series.
    pub slots: Vec<std::ops::Range<usize>>,
    /// Half-width of the acceptable error band, mm; see [`thesis_acceptable_mm`].
    pub acceptable_mm: Option<f64>,
}

/// The thesis's acceptable ranges (Table 4.1, the standards its error
/// figures are drawn against): lateral +/-4, vertical +/-7, level +/-5 mm.
pub fn thesis_acceptable_mm(channel: Output) -> Option<f64> {
    match channel {
        Output::LatLeft | Output::LatRight => Some(4.0),
        Output::VertLeft | Output::VertRight => Some(7.0),
        Output::Level => Some(5.0),
        Output::Gauge | Output::Alignment | Output::LongitudinalLevel => None,
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ValidateError {
    #[error(transparent)]
    Ident(#[from] IdentError),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error(transparent)]
    Warning(#[from] WarningError),
    #[error("{0}: the recording has no truth columns (irr_*), so it cannot validate a model")]
    NoTruth(String),
    #[error(
        "no samples {} with the train moving (at least {MIN_SPEED_MPS} m/s)",
        crate::ident::fit::window_text(*.from, *.to)
    )]
    EmptyWindow { from: Option<f64>, to: Option<f64> },
}

/// How validation slots and thresholds are chosen.
#[derive(Debug, Clone)]
pub struct ValidateConfig {
    pub from_m: Option<f64>,
    pub to_m: Option<f64>,
    /// Warning slot length in seconds at the data's mean speed (thesis: 0.25 s).
    pub slot_s: f64,
    /// Thresholds per output; missing ones take the thesis's defaults.
    pub thresholds_mm: BTreeMap<Output, f64>,
}

impl Default for ValidateConfig {
    fn default() -> Self {
        ValidateConfig {
            from_m: None,
            to_m: None,
            slot_s: 0.25,
            thresholds_mm: BTreeMap::new(),
        }
    }
}

/// Scores `model` on the recordings (see [`score`]), with the default
/// grey-zone margin [`DEFAULT_GREY_MARGIN`].
pub fn validate(
    model: &Model,
    model_name: &str,
    recordings: &[(String, Recording)],
    cfg: &ValidateConfig,
    backend: &dyn Backend,
) -> Result<(ValidationReport, BTreeMap<Output, ChannelSeries>), ValidateError> {
    validate_with_grey_margin(model, model_name, recordings, cfg, DEFAULT_GREY_MARGIN, backend)
}

/// [`validate`] with the warning test's grey zone at `grey_margin`, a
/// fraction of each threshold with 0 < margin < 1 (an error otherwise).
///
/// The margin is an argument rather than a field of [`ValidateConfig`] so
/// that the configurations written out in full elsewhere keep compiling.
pub fn validate_with_grey_margin(
    model: &Model,
    model_name: &str,
    recordings: &[(String, Recording)],
    cfg: &ValidateConfig,
    grey_margin: f64,
    backend: &dyn Backend,
) -> Result<(ValidationReport, BTreeMap<Output, ChannelSeries>), ValidateError> {
    // checked before the estimation, the long part
    check_grey_margin(grey_margin)?;
    let items: Vec<(&str, &Recording)> = recordings.iter().map(|(n, r)| (n.as_str(), r)).collect();
    let estimates = model.estimate_batch(&items, backend);
    score_with_grey_margin(model, model_name, recordings, estimates, cfg, grey_margin)
}

/// The part of a recording's chainage inside the validation window, if any.
fn window(rec: &Recording, cfg: &ValidateConfig) -> Option<(f64, f64)> {
    // x runs either way (a run in decreasing chainage ends lowest)
    let (first, last) = (rec.x[0], rec.x[rec.x.len() - 1]);
    let lo = cfg.from_m.unwrap_or(f64::NEG_INFINITY).max(first.min(last));
    let hi = cfg.to_m.unwrap_or(f64::INFINITY).min(first.max(last));
    (hi > lo).then_some((lo, hi))
}

/// The warning test's slot on a recording's own samples: `cfg.slot_s`
/// seconds of the recording (the samples are uniform in time), as the
/// thesis's 0.25 s slots.
pub fn warning_slot(rec: &Recording, cfg: &ValidateConfig) -> Result<Slot, ValidateError> {
    Ok(Slot::from_time(cfg.slot_s, rec.meta.sample_rate_hz)?)
}

/// One scored stretch of a recording: consecutive samples inside the window
/// with the train moving.
struct Stretch {
    x: Vec<f64>,
    /// Per output: truth and estimate at the stretch's samples.
    actual: Vec<Vec<f64>>,
    estimate: Vec<Vec<f64>>,
    step_m: f64,
    slot: Slot,
}

/// Index ranges of the samples of `rec` inside `lo..=hi` with the train
/// moving, split where it stands (standing samples repeat one chainage and
/// would weight it; no model estimates them). Stretches of fewer than two
/// samples have no spacing and are left out.
fn moving_stretches(rec: &Recording, lo: f64, hi: f64) -> Vec<std::ops::Range<usize>> {
    let keep = |k: usize| rec.x[k] >= lo && rec.x[k] <= hi && rec.speed[k] >= MIN_SPEED_MPS;
    let mut out = Vec::new();
    let mut k = 0;
    while k < rec.x.len() {
        if !keep(k) {
            k += 1;
            continue;
        }
        let start = k;
        while k < rec.x.len() && keep(k) {
            k += 1;
        }
        if k - start >= 2 {
            out.push(start..k);
        }
    }
    out
}

/// The estimate of output `i` at the recording's samples `range`: its own
/// values when it was computed at those samples (a time-grid model at the
/// recording's rate), otherwise interpolated linearly in chainage from its
/// grid (a chainage-grid model, or another rate). Only the estimate is ever
/// interpolated; a masked neighbour masks the result.
fn estimate_at(est: &Estimate, i: usize, rec: &Recording, range: std::ops::Range<usize>) -> Vec<f64> {
    if est.x == rec.x {
        est.values[i][range].to_vec()
    } else {
        rec.x[range]
            .iter()
            .map(|x| interp(&est.x, &est.values[i], *x))
            .collect()
    }
}

/// Scores given estimates, one per recording, of a model's outputs (a bank
/// gives each recording its own cell's estimate).
///
/// Scores are computed where the truth is known: at the recordings' own
/// sample positions inside the window, with the train moving. The truth is
/// taken as recorded (band-passed first when the model's target is a band,
/// exactly as the fit defines its target); an estimate on another grid is
/// interpolated to those positions. No interpolation smooths the error, so
/// the RMS is the plain RMS of estimate minus truth over those samples.
/// How band filters, lags and slots treat runs whose samples are uniform in
/// time rather than in distance: [`channel_report_runs`]. The warning
/// test's grey zone takes the default margin, [`DEFAULT_GREY_MARGIN`].
pub fn score(
    model: &Model,
    model_name: &str,
    recordings: &[(String, Recording)],
    estimates: Vec<Result<Estimate, IdentError>>,
    cfg: &ValidateConfig,
) -> Result<(ValidationReport, BTreeMap<Output, ChannelSeries>), ValidateError> {
    score_with_grey_margin(model, model_name, recordings, estimates, cfg, DEFAULT_GREY_MARGIN)
}

/// [`score`] with the grey zone at `grey_margin` (0 < margin < 1).
pub fn score_with_grey_margin(
    model: &Model,
    model_name: &str,
    recordings: &[(String, Recording)],
    estimates: Vec<Result<Estimate, IdentError>>,
    cfg: &ValidateConfig,
    grey_margin: f64,
) -> Result<(ValidationReport, BTreeMap<Output, ChannelSeries>), ValidateError> {
    check_grey_margin(grey_margin)?;
    let mut estimates = estimates.into_iter();
    let mut stretches: Vec<Stretch> = Vec::new();
    for (name, rec) in recordings {
        let truth = rec.truth.as_ref().ok_or_else(|| ValidateError::NoTruth(name.clone()))?;
        let est = estimates.next().expect("one estimate per recording")?;
        let Some((lo, hi)) = window(rec, cfg) else {
            continue;
        };
        let ranges = moving_stretches(rec, lo, hi);
        if ranges.is_empty() {
            continue;
        }
        let slot = warning_slot(rec, cfg)?;
        let targets: Vec<Vec<f64>> = model
            .outputs
            .iter()
            .map(|o| {
                let raw = o.truth(truth);
                match model.target_band.wavelengths() {
                    None => raw,
                    Some((a, b)) => band_in_distance(&rec.x, &raw, a, b),
                }
            })
            .collect();
        for r in ranges {
            let x = rec.x[r.clone()].to_vec();
            let step_m = (x[x.len() - 1] - x[0]).abs() / (x.len() - 1) as f64;
            stretches.push(Stretch {
                actual: targets.iter().map(|t| t[r.clone()].to_vec()).collect(),
                estimate: (0..model.outputs.len())
                    .map(|i| estimate_at(&est, i, rec, r.clone()))
                    .collect(),
                x,
                step_m,
                slot,
            });
        }
    }
    if stretches.is_empty() {
        return Err(ValidateError::EmptyWindow {
            from: cfg.from_m,
            to: cfg.to_m,
        });
    }
    let pairs = |i: usize| -> Vec<RunPair> {
        stretches
            .iter()
            .map(|s| RunPair {
                actual: &s.actual[i],
                estimate: &s.estimate[i],
                step_m: s.step_m,
                slot: s.slot,
            })
            .collect()
    };
    // The series lay the stretches end to end with the scoring's own gap;
    // the gap's chainage goes on at the stretch's step, for the plots.
    let gap = run_gap(&pairs(0));
    let mut x_m: Vec<f64> = Vec::new();
    let mut slots = Vec::new();
    for s in &stretches {
        if !x_m.is_empty() {
            let last = x_m[x_m.len() - 1];
            x_m.extend((1..=gap).map(|k| last + k as f64 * s.step_m));
        }
        let base = x_m.len();
        slots.extend(s.slot.ranges(s.x.len()).map(|r| base + r.start..base + r.end));
        x_m.extend(&s.x);
    }
    let mut channels = BTreeMap::new();
    let mut series = BTreeMap::new();
    for (i, &o) in model.outputs.iter().enumerate() {
        let threshold = cfg
            .thresholds_mm
            .get(&o)
            .copied()
            .or_else(|| ChannelKind::of(o).map(|k| k.default_threshold_mm()))
            .unwrap_or(3.0);
        let runs = pairs(i);
        channels.insert(o, channel_report_runs(&runs, threshold, grey_margin)?);
        series.insert(
            o,
            ChannelSeries {
                x_m: x_m.clone(),
                actual: join_runs(runs.iter().map(|r| r.actual), gap),
                estimate: join_runs(runs.iter().map(|r| r.estimate), gap),
                slots: slots.clone(),
                acceptable_mm: thesis_acceptable_mm(o),
            },
        );
    }
    let first = stretches.iter().map(|s| s.x[0]).fold(f64::INFINITY, f64::min);
    let last = stretches
        .iter()
        .map(|s| s.x[s.x.len() - 1])
        .fold(f64::NEG_INFINITY, f64::max);
    let report = ValidationReport {
        model: model_name.to_string(),
        data: recordings.iter().map(|(n, _)| n.clone()).collect(),
        from_m: cfg.from_m.unwrap_or(first),
        to_m: cfg.to_m.unwrap_or(last),
        channels,
    };
    Ok((report, series))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stretches_leave_out_standing_samples_and_the_outside() {
        // 1 m steps, standing at 8 m for samples 8-11, window 2..=15 m
        let mut x: Vec<f64> = Vec::new();
        let mut speed: Vec<f64> = Vec::new();
        let mut at = 0.0;
        for k in 0..22 {
            let stands = (8..12).contains(&k);
            x.push(at);
            speed.push(if stands { 0.0 } else { 20.0 });
            if !stands {
                at += 1.0;
            }
        }
        let rec = Recording {
            x,
            speed,
            ..Recording::default()
        };
        let got = moving_stretches(&rec, 2.0, 15.0);
        // samples 2-7 (x 2-7 m); 8-11 stand at 8 m; 12-19 move on from 8 m
        // to 15 m
        let want: Vec<std::ops::Range<usize>> = vec![2..8, 12..20];
        assert_eq!(got, want, "x = {:?}", rec.x);
        // a lone moving sample has no spacing and is left out
        assert_eq!(moving_stretches(&rec, 5.0, 5.5), Vec::<std::ops::Range<usize>>::new());
    }
}
