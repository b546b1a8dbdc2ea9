//! Warning test (thesis 3.4.3, Tables 3.5-3.8): the record is cut into slots
//! of fixed length; a slot *warns* when any estimate in it exceeds the
//! threshold in magnitude and is *abnormal* when any actual value does.
//!
//! Rates follow the thesis's column percentages and are fractions:
//! type 1 = false warnings / all warnings, type 2 = missed / all non-warnings,
//! reliability = correct warnings / all warnings, recall = tp / abnormal.
//! A rate whose denominator is zero is NaN (`null` in JSON).

use std::ops::Range;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::metrics::nullable;
use crate::ident::Output;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum WarningError {
    #[error("actual has {actual} samples but estimate has {estimate}")]
    LengthMismatch { actual: usize, estimate: usize },
    #[error("a slot must hold at least one sample (got {seconds} s, {samples} samples)")]
    EmptySlot { seconds: f64, samples: f64 },
    #[error("invalid slot definition: {0}")]
    BadSlot(String),
    #[error("threshold must be finite and non-negative, got {0}")]
    BadThreshold(f64),
}

/// A slot: its length in samples (what the test uses) and its duration
/// (what the report states).
///
/// The length need not be whole: 0.25 s at 50 Hz is 12.5 samples. Slot `j`
/// of a run holds the samples `i` with `j L <= i < (j + 1) L`, i.e. those
/// whose time falls in the slot's own `seconds`-long interval, so slots of
/// 13 and 12 samples alternate and every slot spans exactly `seconds` of
/// the recording. Rounding the length instead would make 0.26 s slots and
/// report them as 0.25 s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slot {
    pub samples: f64,
    pub seconds: f64,
}

impl Slot {
    /// The thesis's 0.25 s slots are `Slot::from_time(0.25, rate)`.
    pub fn from_time(seconds: f64, sample_rate_hz: f64) -> Result<Slot, WarningError> {
        if !(seconds > 0.0 && sample_rate_hz > 0.0 && (seconds * sample_rate_hz).is_finite()) {
            return Err(WarningError::BadSlot(format!("{seconds} s at {sample_rate_hz} Hz")));
        }
        let samples = seconds * sample_rate_hz;
        if samples < 1.0 {
            return Err(WarningError::EmptySlot { seconds, samples });
        }
        Ok(Slot { samples, seconds })
    }

    /// Index ranges of the full slots of a run of `n` samples, in order; a
    /// trailing part slot is left out. Each holds at least one sample when
    /// `samples >= 1`, as the constructor ensures.
    pub fn ranges(self, n: usize) -> impl Iterator<Item = Range<usize>> {
        // A boundary that is whole up to rounding (5 x 0.25 s at 20 Hz) is
        // that whole number, not the next one up.
        let edge = move |j: usize| (j as f64 * self.samples - 1e-9).ceil().max(0.0) as usize;
        let usable = self.samples >= 1.0 && self.samples.is_finite();
        (0..).map_while(move |j| (usable && edge(j + 1) <= n).then(|| edge(j)..edge(j + 1)))
    }
}

/// Kind of output channel, for the thesis's default thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChannelKind {
    Lateral,
    Vertical,
    Level,
}

impl ChannelKind {
    /// Kind of an output; the thesis sets no threshold for the others.
    pub fn of(output: Output) -> Option<ChannelKind> {
        match output {
            Output::LatLeft | Output::LatRight => Some(ChannelKind::Lateral),
            Output::VertLeft | Output::VertRight => Some(ChannelKind::Vertical),
            Output::Level => Some(ChannelKind::Level),
            Output::Gauge | Output::Alignment | Output::LongitudinalLevel => None,
        }
    }

    /// Thesis Table 3.5: +/-3 mm lateral, +/-5 mm vertical, +/-1 mm level.
    pub fn default_threshold_mm(self) -> f64 {
        match self {
            ChannelKind::Lateral => 3.0,
            ChannelKind::Vertical => 5.0,
            ChannelKind::Level => 1.0,
        }
    }
}

/// Contingency table of one warning test (DESIGN.md validation contract).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WarningTable {
    /// Threshold applied to the estimate, mm.
    pub threshold_mm: f64,
    #[serde(deserialize_with = "nullable")]
    pub slot_s: f64,
    /// Slots counted (those holding at least one valid pair).
    pub slots: usize,
    /// Correct warnings (abnormal, warned).
    pub tp: usize,
    /// Type 1 errors (normal, warned).
    pub fp: usize,
    /// Type 2 errors (abnormal, not warned).
    #[serde(rename = "fn")]
    pub fn_: usize,
    /// Correct silences (normal, not warned).
    pub tn: usize,
    #[serde(deserialize_with = "nullable")]
    pub type1_rate: f64,
    #[serde(deserialize_with = "nullable")]
    pub type2_rate: f64,
    #[serde(deserialize_with = "nullable")]
    pub reliability: f64,
    #[serde(deserialize_with = "nullable")]
    pub recall: f64,
}

impl WarningTable {
    /// Share of the slots whose truth exceeds the threshold.
    pub fn abnormal_share(&self) -> f64 {
        (self.tp + self.fn_) as f64 / self.slots.max(1) as f64
    }

    /// The table and its rates from the four counts.
    pub fn from_counts(threshold_mm: f64, slot_s: f64, tp: usize, fp: usize, fn_: usize, tn: usize) -> WarningTable {
        let ratio = |a: usize, b: usize| {
            if b == 0 {
                f64::NAN
            } else {
                a as f64 / b as f64
            }
        };
        WarningTable {
            threshold_mm,
            slot_s,
            slots: tp + fp + fn_ + tn,
            tp,
            fp,
            fn_,
            tn,
            type1_rate: ratio(fp, tp + fp),
            type2_rate: ratio(fn_, fn_ + tn),
            reliability: ratio(tp, tp + fp),
            recall: ratio(tp, tp + fn_),
        }
    }
}

/// The thesis's test: one threshold decides both warning and abnormality.
pub fn warning_test(
    actual: &[f64],
    estimate: &[f64],
    slot: Slot,
    threshold_mm: f64,
) -> Result<WarningTable, WarningError> {
    warning_test_split(actual, estimate, slot, threshold_mm, threshold_mm)
}

/// Warning test where abnormality is judged at `abnormal_mm` on the truth
/// and warnings at `warn_mm` on the estimate (e.g. a maintenance limit and a
/// more sensitive alarm level). Only full slots count; within a slot only
/// pairs with both values finite count; slots without such pairs are skipped.
pub fn warning_test_split(
    actual: &[f64],
    estimate: &[f64],
    slot: Slot,
    abnormal_mm: f64,
    warn_mm: f64,
) -> Result<WarningTable, WarningError> {
    if actual.len() != estimate.len() {
        return Err(WarningError::LengthMismatch {
            actual: actual.len(),
            estimate: estimate.len(),
        });
    }
    for t in [abnormal_mm, warn_mm] {
        if !(t >= 0.0 && t.is_finite()) {
            return Err(WarningError::BadThreshold(t));
        }
    }
    if !(slot.samples >= 1.0 && slot.samples.is_finite()) {
        return Err(WarningError::EmptySlot {
            seconds: slot.seconds,
            samples: slot.samples,
        });
    }
    let (mut tp, mut fp, mut fn_, mut tn) = (0, 0, 0, 0);
    for r in slot.ranges(actual.len()) {
        let (a, e) = (&actual[r.clone()], &estimate[r]);
        let mut valid = false;
        let (mut abnormal, mut warns) = (false, false);
        for (x, y) in a.iter().zip(e) {
            if x.is_finite() && y.is_finite() {
                valid = true;
                abnormal |= x.abs() > abnormal_mm;
                warns |= y.abs() > warn_mm;
            }
        }
        match (valid, abnormal, warns) {
            (false, _, _) => {}
            (true, true, true) => tp += 1,
            (true, false, true) => fp += 1,
            (true, true, false) => fn_ += 1,
            (true, false, false) => tn += 1,
        }
    }
    Ok(WarningTable::from_counts(warn_mm, slot.seconds, tp, fp, fn_, tn))
}

/// Operating curve: the thesis's test at each threshold (in the order given).
pub fn sweep(
    actual: &[f64],
    estimate: &[f64],
    slot: Slot,
    thresholds_mm: &[f64],
) -> Result<Vec<WarningTable>, WarningError> {
    thresholds_mm
        .iter()
        .map(|&t| warning_test(actual, estimate, slot, t))
        .collect()
}

/// The lowest threshold of `curve` from which on every higher threshold of
/// the curve keeps `type2_rate` below `target` (thesis 3.4.3: 2 %, i.e.
/// 0.02). An undefined type 2 rate (no silent slot) does not qualify.
pub fn lowest_threshold_under_type2(curve: &[WarningTable], target: f64) -> Option<f64> {
    let mut sorted: Vec<&WarningTable> = curve.iter().collect();
    sorted.sort_by(|a, b| a.threshold_mm.total_cmp(&b.threshold_mm));
    let mut best = None;
    for w in sorted.iter().rev() {
        if w.type2_rate < target {
            best = Some(w.threshold_mm);
        } else {
            break;
        }
    }
    best
}

#[cfg(test)]
mod tests;
