//! What cannot be estimated, sample by sample of a recording: speed below
//! the bank's lowest cell or below a floor (stops included), speeds the bank
//! does not cover, jumps of the reported position (positioning gaps), and
//! saturated (clipped) sensors. Input faults spoil a recursive filter's
//! output for a while around them, so they are widened by a guard time.
//!
//! Layer: workflows (nightly). Plain arithmetic on a recording's samples; imports nothing
//! of the crate.

use serde::{Deserialize, Serialize};

/// Why a sample of a run's estimate is missing; counts per run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MaskCounts {
    /// Estimate samples of the run.
    pub samples: usize,
    /// Left null by the model (warm-up, look-ahead).
    pub warm_up: usize,
    /// Below the speed floor or the bank's lowest cell speed (stops).
    pub low_speed: usize,
    /// Above the bank's highest cell speed.
    pub outside_bank: usize,
    /// Around a jump of the reported position.
    pub gap: usize,
    /// Around a clipped sensor.
    pub saturated: usize,
    /// All masked samples (each counted once, under its first reason above
    /// in the order saturated, gap, low_speed, outside_bank, warm_up).
    pub masked: usize,
}

impl MaskCounts {
    /// Masked share of the run, 0..1.
    pub fn share(&self) -> f64 {
        if self.samples == 0 {
            0.0
        } else {
            self.masked as f64 / self.samples as f64
        }
    }
}

/// Reason for a masked sample (the order is the precedence when counting).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    Saturated,
    Gap,
    LowSpeed,
    OutsideBank,
}

/// Samples of `acc` lying on a clipping plateau: at least `min_run`
/// consecutive samples with |a| >= `fraction` x max|a| of the channel and no
/// change between them beyond 1e-6 x max|a|. A clipped converter repeats its
/// full-scale value; a smooth peak sampled densely also stays near its
/// maximum for several samples, but it does not stay flat, so flatness is
/// required as well.
pub fn clipped(acc: &[f64], fraction: f64, min_run: usize) -> Vec<bool> {
    let n = acc.len();
    let mut out = vec![false; n];
    let peak = acc.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if peak <= 0.0 || n == 0 {
        return out;
    }
    let level = fraction * peak;
    let flat = 1e-6 * peak;
    let mut i = 0;
    while i < n {
        if acc[i].abs() < level {
            i += 1;
            continue;
        }
        let mut j = i + 1;
        while j < n && acc[j].abs() >= level && (acc[j] - acc[j - 1]).abs() <= flat {
            j += 1;
        }
        if j - i >= min_run.max(1) {
            out[i..j].iter_mut().for_each(|m| *m = true);
        }
        i = j;
    }
    out
}

/// Samples after which the reported position jumps: the step differs from
/// speed x dt by more than `tolerance_m` (positioning lost and regained);
/// `dt` is negative for a run in decreasing chainage.
pub fn position_jumps(pos: &[f64], speed: &[f64], dt: f64, tolerance_m: f64) -> Vec<bool> {
    let mut out = vec![false; pos.len()];
    for k in 1..pos.len() {
        let expected = 0.5 * (speed[k] + speed[k - 1]) * dt;
        if ((pos[k] - pos[k - 1]) - expected).abs() > tolerance_m {
            out[k - 1] = true;
            out[k] = true;
        }
    }
    out
}

/// Widens every true sample by `guard` samples on both sides.
pub fn dilate(mask: &[bool], guard: usize) -> Vec<bool> {
    let n = mask.len();
    let mut out = vec![false; n];
    let mut last_true: Option<usize> = None;
    // forward pass: within guard after a true sample
    for k in 0..n {
        if mask[k] {
            last_true = Some(k);
        }
        if last_true.is_some_and(|t| k - t <= guard) {
            out[k] = true;
        }
    }
    let mut next_true: Option<usize> = None;
    for k in (0..n).rev() {
        if mask[k] {
            next_true = Some(k);
        }
        if next_true.is_some_and(|t| t - k <= guard) {
            out[k] = true;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipping_plateau_found_smooth_peak_not() {
        // a densely sampled sine: many samples within 2 % of the peak, none flat
        let mut a: Vec<f64> = (0..2000).map(|k| (k as f64 * 0.01).sin()).collect();
        assert!(clipped(&a, 0.98, 3).iter().all(|m| !m));
        // clip at 0.8: the plateaus are exactly the samples at 0.8 or above
        a.iter_mut().for_each(|v| *v = v.clamp(-0.8, 0.8));
        let c = clipped(&a, 0.98, 3);
        for (v, m) in a.iter().zip(&c) {
            assert_eq!(*m, v.abs() >= 0.8, "{v}");
        }
    }

    #[test]
    fn jumps_and_dilation() {
        // 20 m/s at 10 Hz: 2 m a step; a 15 m jump after sample 5
        let mut pos: Vec<f64> = (0..20).map(|k| 2.0 * k as f64).collect();
        pos[6..].iter_mut().for_each(|p| *p += 15.0);
        let j = position_jumps(&pos, &[20.0; 20], 0.1, 1.0);
        let idx: Vec<usize> = (0..20).filter(|&k| j[k]).collect();
        assert_eq!(idx, vec![5, 6]);
        let d = dilate(&j, 2);
        let idx: Vec<usize> = (0..20).filter(|&k| d[k]).collect();
        assert_eq!(idx, vec![3, 4, 5, 6, 7, 8]);
    }
}
