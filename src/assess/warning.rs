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
mod tests {
    use super::*;

    /// Signals whose slots (of `k` samples) reproduce the given counts, in
    /// the thesis's table order: normal/no warning, normal/warning,
    /// abnormal/no warning, abnormal/warning.
    fn slots_from_counts(tn: usize, fp: usize, fn_: usize, tp: usize, k: usize, t: f64) -> (Vec<f64>, Vec<f64>) {
        let (lo, hi) = (0.5 * t, 1.5 * t);
        let mut a = Vec::new();
        let mut e = Vec::new();
        // interleave the kinds so no ordering artefact helps
        let mut left = [tn, fp, fn_, tp];
        let kinds = [(lo, lo), (lo, hi), (hi, lo), (hi, hi)];
        let mut turn = 0;
        while left.iter().any(|&c| c > 0) {
            if left[turn % 4] > 0 {
                left[turn % 4] -= 1;
                let (av, ev) = kinds[turn % 4];
                // one excursion in the slot's middle, sign alternating
                let sign = if turn % 2 == 0 { 1.0 } else { -1.0 };
                for j in 0..k {
                    let mid = j == k / 2;
                    a.push(if mid { sign * av } else { 0.1 * sign });
                    e.push(if mid { sign * ev } else { -0.1 * sign });
                }
            }
            turn += 1;
        }
        (a, e)
    }

    /// Thesis Tables 3.6-3.8 (counts; printed column percentages).
    #[test]
    fn thesis_counts_give_printed_percentages() {
        // (tn, fp, fn, tp, threshold, type1 %, type2 %, reliability %)
        let tables = [
            (371, 4, 7, 18, 3.0, 18.2, 1.9, 81.8),
            (369, 4, 3, 24, 5.0, 14.2, 0.8, 85.7),
            (358, 21, 5, 16, 1.0, 56.7, 1.4, 43.2),
        ];
        for (tn, fp, fn_, tp, t, t1, t2, rel) in tables {
            let (a, e) = slots_from_counts(tn, fp, fn_, tp, 25, t);
            let slot = Slot::from_time(0.25, 100.0).unwrap();
            let w = warning_test(&a, &e, slot, t).unwrap();
            assert_eq!((w.tn, w.fp, w.fn_, w.tp, w.slots), (tn, fp, fn_, tp, 400));
            // the thesis truncates 14.29 -> 14.2 and 56.76 -> 56.7; one printed
            // digit (0.1 %) covers both truncation and rounding
            assert!((100.0 * w.type1_rate - t1).abs() < 0.1, "type1 {}", w.type1_rate);
            assert!((100.0 * w.type2_rate - t2).abs() < 0.05, "type2 {}", w.type2_rate);
            assert!((100.0 * w.reliability - rel).abs() < 0.05, "rel {}", w.reliability);
            assert!((w.recall - tp as f64 / (tp + fn_) as f64).abs() < 1e-15);
            assert_eq!(w.slot_s, 0.25);
        }
    }

    #[test]
    fn json_keys_match_contract() {
        let w = WarningTable::from_counts(3.0, 0.25, 18, 4, 7, 371);
        let v: serde_json::Value = serde_json::to_value(w).unwrap();
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        keys.sort_unstable();
        assert_eq!(
            keys,
            [
                "fn",
                "fp",
                "recall",
                "reliability",
                "slot_s",
                "slots",
                "threshold_mm",
                "tn",
                "tp",
                "type1_rate",
                "type2_rate"
            ]
        );
        assert!((v["type1_rate"].as_f64().unwrap() - 0.1818).abs() < 1e-4);
        let none = WarningTable::from_counts(3.0, 0.25, 0, 0, 2, 5);
        let back: WarningTable = serde_json::from_str(&serde_json::to_string(&none).unwrap()).unwrap();
        assert!(back.type1_rate.is_nan() && back.recall == 0.0);
    }

    #[test]
    fn masked_and_partial_slots_are_not_counted() {
        let a = vec![4.0, 0.0, 0.0, 0.0, 0.0, 0.0, 4.0];
        let e = vec![f64::NAN, 0.0, f64::NAN, f64::NAN, 4.0, 0.0, 4.0];
        let slot = Slot {
            samples: 2.0,
            seconds: 0.02,
        };
        // slots: [4,0]/[NaN,0] -> valid pair (0,0) only: tn; [0,0]/[NaN,NaN]
        // skipped; [0,0]/[4,0] -> fp; trailing [4]/[4] is partial: dropped
        let w = warning_test(&a, &e, slot, 3.0).unwrap();
        assert_eq!((w.tp, w.fp, w.fn_, w.tn, w.slots), (0, 1, 0, 1, 2));
    }

    #[test]
    fn split_thresholds_and_sweep() {
        // truth peaks 6 mm, estimate peaks 4 mm in every other slot
        let mut a = Vec::new();
        let mut e = Vec::new();
        for s in 0..100 {
            let (pa, pe) = if s % 2 == 0 { (6.0, 4.0) } else { (1.0, 2.0) };
            a.extend([0.0, pa, 0.0]);
            e.extend([0.0, pe, 0.0]);
        }
        let slot = Slot {
            samples: 3.0,
            seconds: 0.03,
        };
        let w = warning_test_split(&a, &e, slot, 5.0, 3.0).unwrap();
        assert_eq!((w.tp, w.fp, w.fn_, w.tn), (50, 0, 0, 50));
        let w = warning_test_split(&a, &e, slot, 5.0, 1.5).unwrap();
        assert_eq!((w.tp, w.fp, w.fn_, w.tn), (50, 50, 0, 0));
        assert!(w.type2_rate.is_nan());
        // joint thresholds: 0.5 all warn & abnormal (type 2 undefined),
        // 1.5: est 2 & 4 warn, truth 6 abnormal, 1 normal -> fp 50, tp 50
        // 3.0: tp 50 (6 & 4), tn 50; 4.5: truth 6 abnormal, est 4 silent -> fn 50
        // 6.5: all normal and silent
        let curve = sweep(&a, &e, slot, &[0.5, 1.5, 3.0, 4.5, 6.5]).unwrap();
        let counts: Vec<_> = curve.iter().map(|w| (w.tp, w.fp, w.fn_, w.tn)).collect();
        assert_eq!(
            counts,
            [
                (100, 0, 0, 0),
                (50, 50, 0, 0),
                (50, 0, 0, 50),
                (0, 0, 50, 50),
                (0, 0, 0, 100)
            ]
        );
        assert_eq!(lowest_threshold_under_type2(&curve, 0.02), Some(6.5));
        assert_eq!(lowest_threshold_under_type2(&curve[..3], 0.02), Some(3.0));
        assert_eq!(lowest_threshold_under_type2(&curve[..1], 0.02), None);
    }

    #[test]
    fn fractional_slots_follow_the_clock() {
        // 0.25 s at 50 Hz: slot j holds the samples whose time 0.02 i lies
        // in [0.25 j, 0.25 (j + 1)), counted here directly
        let slot = Slot::from_time(0.25, 50.0).unwrap();
        let n = 103;
        let got: Vec<std::ops::Range<usize>> = slot.ranges(n).collect();
        let mut want = Vec::new();
        let mut j = 0;
        loop {
            let inside: Vec<usize> = (0..n)
                .filter(|&i| (4 * i) as f64 / 50.0 >= j as f64 && ((4 * i) as f64 / 50.0) < (j + 1) as f64)
                .collect();
            // only full slots: the slot's end must lie inside the run
            if (j + 1) as f64 * 12.5 > n as f64 {
                break;
            }
            want.push(inside[0]..inside[inside.len() - 1] + 1);
            j += 1;
        }
        assert_eq!(got, want);
        assert_eq!(
            got.iter().map(|r| r.len()).collect::<Vec<_>>(),
            [13, 12, 13, 12, 13, 12, 13, 12]
        );
        // whole lengths are exact: 0.25 s at 20 Hz is chunks of 5
        let five: Vec<_> = Slot::from_time(0.25, 20.0).unwrap().ranges(17).collect();
        assert_eq!(five, [0..5, 5..10, 10..15]);
        // a warning test counts one slot per range
        let a = vec![0.0; n];
        let w = warning_test(&a, &a, slot, 1.0).unwrap();
        assert_eq!(w.slots, 8);
    }

    #[test]
    fn slot_constructors_and_defaults() {
        assert_eq!(Slot::from_time(0.25, 200.0).unwrap().samples, 50.0);
        let s = Slot::from_time(0.25, 20.0).unwrap();
        assert_eq!((s.samples, s.seconds), (5.0, 0.25));
        assert!(Slot::from_time(0.001, 100.0).is_err());
        assert!(Slot::from_time(0.5, 1.5).is_err(), "0.75 samples");
        assert!(Slot::from_time(-1.0, 100.0).is_err());
        assert!(warning_test(&[0.0], &[0.0], s, f64::NAN).is_err());
        let threshold = |o| ChannelKind::of(o).map(|k| k.default_threshold_mm());
        assert_eq!(threshold(Output::Level), Some(1.0));
        assert_eq!(threshold(Output::LatLeft), Some(3.0));
        assert_eq!(threshold(Output::LatRight), Some(3.0));
        assert_eq!(threshold(Output::VertLeft), Some(5.0));
        assert_eq!(threshold(Output::Gauge), None);
    }
}
