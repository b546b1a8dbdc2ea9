//! The `validate` job: estimate on held-out recordings with a model, put
//! estimate and truth on a common chainage grid, and score every output
//! channel (thesis 3.4) broadband, in D1 and D2, with the warning test.

use super::report::{channel_report, ReportError, ValidationReport};
use super::warning::{ChannelKind, Slot, WarningError};
use crate::compute::Backend;
use crate::data::resample::interp;
use crate::data::Recording;
use crate::ident::fit::band_in_distance;
use crate::ident::{Estimate, IdentError, Model};
use crate::report::html::{thesis_acceptable_mm, ChannelSeries};
use std::collections::BTreeMap;

/// Grid step on which estimates and truth are compared, m.
pub const GRID_M: f64 = 0.25;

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
    #[error("no samples inside the chainage window {from}..{to} m")]
    EmptyWindow { from: f64, to: f64 },
}

/// How validation slots and thresholds are chosen.
#[derive(Debug, Clone)]
pub struct ValidateConfig {
    pub from_m: Option<f64>,
    pub to_m: Option<f64>,
    /// Warning slot length in seconds at the data's mean speed (thesis: 0.25 s).
    pub slot_s: f64,
    /// Thresholds per output symbol; missing ones take the thesis's defaults.
    pub thresholds_mm: BTreeMap<String, f64>,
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

/// Scores `model` on the recordings. Several recordings are laid end to end
/// on the grid with a masked gap between them.
pub fn validate(
    model: &Model,
    model_name: &str,
    recordings: &[(String, Recording)],
    cfg: &ValidateConfig,
    backend: &dyn Backend,
) -> Result<(ValidationReport, BTreeMap<String, ChannelSeries>), ValidateError> {
    let items: Vec<(&str, &Recording)> = recordings.iter().map(|(n, r)| (n.as_str(), r)).collect();
    let estimates = model.estimate_batch(&items, backend);
    score(model, model_name, recordings, estimates, cfg)
}

/// The part of a recording's chainage inside the validation window, if any.
fn window(rec: &Recording, cfg: &ValidateConfig) -> Option<(f64, f64)> {
    let lo = cfg.from_m.unwrap_or(f64::NEG_INFINITY).max(rec.x[0]);
    let hi = cfg.to_m.unwrap_or(f64::INFINITY).min(rec.x[rec.x.len() - 1]);
    (hi > lo).then_some((lo, hi))
}

/// The warning test's slot on the comparison grid: `cfg.slot_s` seconds at
/// the mean speed of the recordings that reach into the window.
pub fn warning_slot(recordings: &[(String, Recording)], cfg: &ValidateConfig) -> Result<Slot, ValidateError> {
    let speeds: Vec<f64> = recordings
        .iter()
        .filter(|(_, r)| window(r, cfg).is_some())
        .flat_map(|(_, r)| r.speed.iter().copied().filter(|v| *v > 0.0))
        .collect();
    let mean_speed = speeds.iter().sum::<f64>() / speeds.len().max(1) as f64;
    Ok(Slot::from_length(cfg.slot_s * mean_speed, GRID_M, mean_speed)?)
}

/// Scores given estimates, one per recording, of a model's outputs (a bank
/// gives each recording its own cell's estimate).
pub fn score(
    model: &Model,
    model_name: &str,
    recordings: &[(String, Recording)],
    estimates: Vec<Result<Estimate, IdentError>>,
    cfg: &ValidateConfig,
) -> Result<(ValidationReport, BTreeMap<String, ChannelSeries>), ValidateError> {
    let mut estimates = estimates.into_iter();
    let ny = model.outputs.len();
    let mut actual: Vec<Vec<f64>> = vec![Vec::new(); ny];
    let mut estimate: Vec<Vec<f64>> = vec![Vec::new(); ny];
    let mut grid_x: Vec<f64> = Vec::new();
    for (name, rec) in recordings {
        let truth = rec.truth.as_ref().ok_or_else(|| ValidateError::NoTruth(name.clone()))?;
        let est = estimates.next().expect("one estimate per recording")?;
        let Some((lo, hi)) = window(rec, cfg) else {
            continue;
        };
        let n = ((hi - lo) / GRID_M).floor() as usize + 1;
        let xs: Vec<f64> = (0..n).map(|k| lo + k as f64 * GRID_M).collect();
        for (i, o) in model.outputs.iter().enumerate() {
            let raw = o.truth(truth);
            let t = match model.target_band.wavelengths() {
                None => raw,
                Some((a, b)) => band_in_distance(&rec.x, &raw, a, b),
            };
            if !grid_x.is_empty() {
                // A masked gap keeps runs apart in lags and band filters.
                actual[i].extend(std::iter::repeat_n(f64::NAN, 400));
                estimate[i].extend(std::iter::repeat_n(f64::NAN, 400));
            }
            actual[i].extend(xs.iter().map(|x| interp(&rec.x, &t, *x)));
            estimate[i].extend(xs.iter().map(|x| interp(&est.x, &est.values[i], *x)));
        }
        if !grid_x.is_empty() {
            let last = *grid_x.last().unwrap_or(&0.0);
            grid_x.extend((1..=400).map(|k| last + k as f64 * GRID_M));
        }
        grid_x.extend(&xs);
    }
    if grid_x.is_empty() {
        return Err(ValidateError::EmptyWindow {
            from: cfg.from_m.unwrap_or(f64::NAN),
            to: cfg.to_m.unwrap_or(f64::NAN),
        });
    }
    let slot = warning_slot(recordings, cfg)?;
    let mut channels = BTreeMap::new();
    let mut series = BTreeMap::new();
    for (i, o) in model.outputs.iter().enumerate() {
        let sym = o.symbol();
        let threshold = cfg
            .thresholds_mm
            .get(sym)
            .copied()
            .or_else(|| ChannelKind::of(sym).map(|k| k.default_threshold_mm()))
            .unwrap_or(3.0);
        channels.insert(
            sym.to_string(),
            channel_report(&actual[i], &estimate[i], GRID_M, slot, threshold)?,
        );
        series.insert(
            sym.to_string(),
            ChannelSeries {
                x_m: grid_x.clone(),
                actual: actual[i].clone(),
                estimate: estimate[i].clone(),
                acceptable_mm: thesis_acceptable_mm(sym),
            },
        );
    }
    let report = ValidationReport {
        model: model_name.to_string(),
        data: recordings.iter().map(|(n, _)| n.clone()).collect(),
        from_m: cfg.from_m.unwrap_or(grid_x[0]),
        to_m: cfg.to_m.unwrap_or(grid_x[grid_x.len() - 1]),
        channels,
    };
    Ok((report, series))
}
