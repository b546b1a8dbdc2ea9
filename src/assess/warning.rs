//! Warning test (thesis 3.4.3, Tables 3.5-3.8): the record is cut into slots
//! of fixed length; a slot *warns* when any estimate in it exceeds the
//! threshold in magnitude and is *abnormal* when any actual value does.
//!
//! Rates follow the thesis's column percentages and are fractions:
//! type 1 = false warnings / all warnings, type 2 = missed / all non-warnings,
//! reliability = correct warnings / all warnings, recall = tp / abnormal.
//! A rate whose denominator is zero is NaN (`null` in JSON).
//!
//! Beside the thesis's table, issue 20's grey zone and operating curve
//! (DESIGN.md, "Validation report"). A slot whose true peak lies within the
//! estimator's error of the threshold is a coin toss for any estimator, and
//! track engineers act on a threshold with a margin, so the report also
//! states how the estimate does on the slots that are clearly over or
//! clearly under the threshold ([`GreyZone`]), and how recall trades against
//! false warnings when the warning threshold moves ([`operating_curve`]).
//! Both are computed from the same slot peaks as the table ([`slot_peaks`]).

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
    #[error("grey-zone margin must be a fraction of the threshold between 0 and 1 (exclusive), got {0}")]
    BadMargin(f64),
}

/// Grey-zone margin, as a fraction of the threshold (issue 20): slots whose
/// true peak is within 20 % of the threshold are left out of the grey-zone
/// rates.
pub const DEFAULT_GREY_MARGIN: f64 = 0.2;

/// Issue 20's goals for the grey-zone rates: recall of the slots above the
/// margin at least 99 %, false warnings among those below it at most 2 %.
pub const GREY_RECALL_GOAL: f64 = 0.99;
pub const GREY_FALSE_RATE_GOAL: f64 = 0.02;

/// Warning thresholds of the operating curve, in tenths of the channel's
/// threshold: 0.5 to 2 times it in steps of 0.1 (16 rows). Fixed, so that
/// every report has the same rows and the curves of two models can be laid
/// over each other. Tenths, not factors like 0.7, so that 7 x 3 mm / 10
/// reads 2.1 mm and not 2.0999999999999996.
pub const OPERATING_CURVE_TENTHS: std::ops::RangeInclusive<u32> = 5..=20;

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
    let peaks = slot_peaks(actual, estimate, slot)?;
    for t in [abnormal_mm, warn_mm] {
        check_threshold(t)?;
    }
    Ok(table_of_peaks(&peaks, slot.seconds, abnormal_mm, warn_mm))
}

/// `a / b`, NaN when `b` is zero: a rate with nothing to count is undefined,
/// never 0 or 1.
fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        f64::NAN
    } else {
        a as f64 / b as f64
    }
}

fn check_threshold(t: f64) -> Result<(), WarningError> {
    if t >= 0.0 && t.is_finite() {
        Ok(())
    } else {
        Err(WarningError::BadThreshold(t))
    }
}

/// The peaks of one counted slot: the largest |truth| and the largest
/// |estimate| over the slot's pairs with both values finite. A slot is
/// abnormal at threshold `t` when `actual > t` and warns when
/// `estimate > t`, which is the thesis's "any value exceeds".
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlotPeak {
    pub actual: f64,
    pub estimate: f64,
}

/// Peaks of the full slots of a run, in order. Only pairs with both values
/// finite count, so a masked sample masks its pair; a slot without such a
/// pair (masked, or no truth) is left out, here and in every rate built on
/// the peaks. A trailing part slot is left out too.
pub fn slot_peaks(actual: &[f64], estimate: &[f64], slot: Slot) -> Result<Vec<SlotPeak>, WarningError> {
    if actual.len() != estimate.len() {
        return Err(WarningError::LengthMismatch {
            actual: actual.len(),
            estimate: estimate.len(),
        });
    }
    if !(slot.samples >= 1.0 && slot.samples.is_finite()) {
        return Err(WarningError::EmptySlot {
            seconds: slot.seconds,
            samples: slot.samples,
        });
    }
    let mut peaks = Vec::new();
    for r in slot.ranges(actual.len()) {
        let mut peak: Option<SlotPeak> = None;
        for (x, y) in actual[r.clone()].iter().zip(&estimate[r]) {
            if x.is_finite() && y.is_finite() {
                let p = peak.get_or_insert(SlotPeak {
                    actual: 0.0,
                    estimate: 0.0,
                });
                p.actual = p.actual.max(x.abs());
                p.estimate = p.estimate.max(y.abs());
            }
        }
        peaks.extend(peak);
    }
    Ok(peaks)
}

/// tp, fp, fn, tn of slot peaks, abnormal above `abnormal_mm`, warned
/// above `warn_mm`.
fn counts(peaks: &[SlotPeak], abnormal_mm: f64, warn_mm: f64) -> [usize; 4] {
    let mut c = [0; 4];
    for p in peaks {
        let k = match (p.actual > abnormal_mm, p.estimate > warn_mm) {
            (true, true) => 0,
            (false, true) => 1,
            (true, false) => 2,
            (false, false) => 3,
        };
        c[k] += 1;
    }
    c
}

/// The table of slot peaks (thresholds already checked).
fn table_of_peaks(peaks: &[SlotPeak], slot_s: f64, abnormal_mm: f64, warn_mm: f64) -> WarningTable {
    let [tp, fp, fn_, tn] = counts(peaks, abnormal_mm, warn_mm);
    WarningTable::from_counts(warn_mm, slot_s, tp, fp, fn_, tn)
}

/// Issue 20's grey-zone figures at one threshold (DESIGN.md validation
/// contract: `warning.grey_zone`). With `t` the threshold and `m` the
/// margin, a slot is *above* when its true peak is at least `(1 + m) t` and
/// *below* when it is under `(1 - m) t`; the slots between are the grey zone
/// and count in neither. A slot is warned when its estimated peak exceeds
/// `t`, as in the thesis's test. Masked slots are not counted
/// ([`slot_peaks`]). A rate over no slots is NaN (`null` in JSON): no
/// above-slot is no evidence that abnormal track is caught.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GreyZone {
    /// Fraction of the threshold (0.2: 20 %).
    pub margin: f64,
    pub slots_above: usize,
    /// Warned above-slots / above-slots.
    #[serde(deserialize_with = "nullable")]
    pub recall_above: f64,
    pub slots_below: usize,
    /// Warned below-slots / below-slots.
    #[serde(deserialize_with = "nullable")]
    pub false_rate_below: f64,
}

/// A grey-zone margin must lie strictly between 0 (no grey zone: plain
/// recall) and 1 (no slot below).
pub fn check_grey_margin(margin: f64) -> Result<(), WarningError> {
    if margin > 0.0 && margin < 1.0 {
        Ok(())
    } else {
        Err(WarningError::BadMargin(margin))
    }
}

/// The grey-zone figures of slot peaks at `threshold_mm` with `margin`
/// (0 < margin < 1).
pub fn grey_zone(peaks: &[SlotPeak], threshold_mm: f64, margin: f64) -> Result<GreyZone, WarningError> {
    check_threshold(threshold_mm)?;
    check_grey_margin(margin)?;
    let (hi, lo) = ((1.0 + margin) * threshold_mm, (1.0 - margin) * threshold_mm);
    let (mut above, mut caught, mut below, mut false_warned) = (0, 0, 0, 0);
    for p in peaks {
        let warned = p.estimate > threshold_mm;
        if p.actual >= hi {
            above += 1;
            caught += usize::from(warned);
        } else if p.actual < lo {
            below += 1;
            false_warned += usize::from(warned);
        }
    }
    Ok(GreyZone {
        margin,
        slots_above: above,
        recall_above: ratio(caught, above),
        slots_below: below,
        false_rate_below: ratio(false_warned, below),
    })
}

/// One row of the operating curve (contract: `warning.operating_curve`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OperatingPoint {
    /// Warning threshold applied to the estimate, mm.
    pub threshold_mm: f64,
    /// Warned abnormal slots / abnormal slots (NaN, `null`, when none).
    #[serde(deserialize_with = "nullable")]
    pub recall: f64,
    /// Warned normal slots / normal slots (NaN, `null`, when none). Not the
    /// thesis's type 1 rate, which divides by the warnings: this one reads
    /// how often sound track raises a warning.
    #[serde(deserialize_with = "nullable")]
    pub false_rate: f64,
}

/// Operating curve: abnormality stays judged on the truth at
/// `threshold_mm` (the truth's abnormal/normal split does not move), while
/// the warning threshold on the estimate moves over
/// [`OPERATING_CURVE_TENTHS`] of it, rising. Both rates can only fall as the
/// warning threshold rises.
pub fn operating_curve(peaks: &[SlotPeak], threshold_mm: f64) -> Result<Vec<OperatingPoint>, WarningError> {
    check_threshold(threshold_mm)?;
    Ok(OPERATING_CURVE_TENTHS
        .map(|k| {
            let warn_mm = f64::from(k) * threshold_mm / 10.0;
            let [tp, fp, fn_, tn] = counts(peaks, threshold_mm, warn_mm);
            OperatingPoint {
                threshold_mm: warn_mm,
                recall: ratio(tp, tp + fn_),
                false_rate: ratio(fp, fp + tn),
            }
        })
        .collect())
}

/// The `warning` object of a channel's report: the thesis's table with the
/// grey zone and the operating curve beside it. The table's keys stay at
/// the object's top level, as the contract has them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WarningReport {
    #[serde(flatten)]
    pub table: WarningTable,
    pub grey_zone: GreyZone,
    pub operating_curve: Vec<OperatingPoint>,
}

impl WarningReport {
    /// All three from slot peaks (pooled over any number of runs) at
    /// `threshold_mm`, with the grey zone's `margin`; `slot_s` is the slot
    /// length the table states.
    pub fn from_peaks(
        peaks: &[SlotPeak],
        slot_s: f64,
        threshold_mm: f64,
        margin: f64,
    ) -> Result<WarningReport, WarningError> {
        Ok(WarningReport {
            grey_zone: grey_zone(peaks, threshold_mm, margin)?,
            operating_curve: operating_curve(peaks, threshold_mm)?,
            table: table_of_peaks(peaks, slot_s, threshold_mm, threshold_mm),
        })
    }
}

/// The thesis's test at each threshold (in the order given): abnormality
/// and warning move together. [`operating_curve`] moves the warning
/// threshold alone.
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
