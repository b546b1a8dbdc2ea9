//! From a logger's jittered, gappy sample times onto uniform grids: the
//! recordings' `t` is uniform, and the estimation filters assume it.
//!
//! The method: each output value comes from the polynomial through the 10
//! samples nearest to it (5 each side, degree 9), evaluated at the samples'
//! real times (Lagrange interpolation). Its error for a tone of frequency f
//! sampled at fs is of order (2 pi f / fs)^10 / 10!, so it is band-limited in
//! effect (2e-6 rms at 20 Hz from 200 Hz, 7e-5 at worst next to a dropped
//! sample), and it stays exact for polynomials of degree 9 whatever the
//! spacing. Why not a windowed sinc: that kernel is band-limited only on a
//! uniform lattice; evaluated at times jittered by 10 % of a step (0.5 ms at
//! 200 Hz) and normalised by its sum, it is 3 to 6 % wrong at 20 Hz (and
//! near 1 % at 3 Hz), worse than linear interpolation's 3 %.
//!
//! When the output rate is lower than the logger's, content between the new
//! Nyquist and the old one would fold into the band, so the polynomial
//! stage writes a uniform grid `factor` times finer than the output (at
//! least the logger's rate, aligned with the output grid), and a
//! Kaiser-windowed sinc low-pass (pass band to 0.3 of the output rate, stop
//! band from 0.5, 60 dB; Kaiser 1974, as in Oppenheim & Schafer, *Discrete-
//! Time Signal Processing*, 3rd ed., 7.6) keeps every `factor`-th point. On
//! that uniform grid the sinc is exact. What the polynomial stage cannot do
//! is undo jitter at high frequency: a tone near the logger's Nyquist leaks
//! into the band in proportion to the jitter (a 70 Hz tone at 200 Hz: 0.3 %
//! at 0.05 ms rms jitter, ~3 % at 0.5 ms).
//!
//! The weights depend only on the times, so [`resample_channels`] computes
//! them once for all channels of a sensor.
//!
//! A single dropped sample (a step between 1.5 and 2.5 nominal steps) is
//! bridged by the polynomial; a longer gap splits the samples into
//! stretches, each with its own grid, and a grid point is produced only
//! where its whole stencil lies inside one stretch, so no value is invented
//! across a gap. Grid points lie on multiples of `1 / rate_hz` of the time
//! base, so all stretches share one phase.
//!
//! Layer: workflows (ingest). May import std and thiserror, nothing of the crate; nothing above.

/// Samples each side of an output point.
const SIDE: usize = 5;

/// Samples the interpolating polynomial runs through.
const NODES: usize = 2 * SIDE;

/// A step this many nominal steps long or more is a dropped sample...
const DROP_STEPS: f64 = 1.5;

/// ...and this many or more a gap (more than one sample missing).
const GAP_STEPS: f64 = 2.5;

/// The output rate counts as the logger's (no anti-alias stage) down to
/// this fraction of it: what folds from the top 1 % of the band is nil.
const SAME_RATE: f64 = 0.99;

/// Anti-alias low-pass: pass band edge, stop band edge (fractions of the
/// output rate) and stop-band attenuation (dB).
const PASS_EDGE: f64 = 0.3;
const STOP_EDGE: f64 = 0.5;
const STOP_DB: f64 = 60.0;

/// Steps the nominal rate's median looks at, at most, evenly spread: the
/// median of 4095 steps is the logger's step whatever the run's length.
const MAX_MEDIAN_STEPS: usize = 4095;

/// Grid points keep this fraction of a step away from the ends of their
/// valid range, so rounding in `start + n / rate` never picks a stencil
/// one sample across a gap.
const EDGE_GUARD_STEPS: f64 = 1e-6;

/// A uniform grid: `len` points from `start`, `1 / rate_hz` apart.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// Time of the first point (s, on the samples' time base).
    pub start: f64,
    pub len: usize,
}

impl Grid {
    /// Time of point `n` at `rate_hz`.
    pub fn time(&self, n: usize, rate_hz: f64) -> f64 {
        self.start + n as f64 / rate_hz
    }
}

/// The uniform grids one run's samples fill.
#[derive(Debug, Clone, PartialEq)]
pub struct ResamplePlan {
    pub rate_hz: f64,
    /// One grid per stretch between gaps, in time order.
    pub stretches: Vec<Grid>,
    /// Single dropped samples bridged.
    pub filled: usize,
    /// Gaps of more than one missing sample.
    pub gaps: usize,
    /// Time left out (s): the gaps, and stretches shorter than asked for.
    pub gap_s: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum ResampleError {
    #[error("imu: column `t` has {samples} samples; resampling needs at least {need}")]
    TooFewSamples { samples: usize, need: usize },
    #[error("imu: column `t` is not finite at row {row}: {t}")]
    NonFinite { row: usize, t: f64 },
    #[error("imu: column `t` does not increase at row {row}: {t} s after {previous} s")]
    NotIncreasing { row: usize, t: f64, previous: f64 },
    #[error("resample: output rate {rate_hz} Hz is not a positive finite number")]
    BadRate { rate_hz: f64 },
    #[error("resample: shortest stretch {min_stretch_s} s is not a finite number >= 0")]
    BadMinStretch { min_stretch_s: f64 },
}

/// Nominal rate of a logger's stamps (Hz): the median step's inverse, the
/// median taken over at most 4095 evenly spread steps. `t` must be finite
/// and increasing (checked).
pub fn nominal_rate(t: &[f64]) -> Result<f64, ResampleError> {
    check_times(t)?;
    median_step(t).map(|h| 1.0 / h).ok_or(ResampleError::TooFewSamples {
        samples: t.len(),
        need: 2,
    })
}

/// Plans the uniform grids at `rate_hz` for samples at times `t` (already
/// on the output time base, increasing). Stretches whose grid is shorter
/// than `min_stretch_s` are left out.
pub fn plan(t: &[f64], rate_hz: f64, min_stretch_s: f64) -> Result<ResamplePlan, ResampleError> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(ResampleError::BadRate { rate_hz });
    }
    if !(min_stretch_s.is_finite() && min_stretch_s >= 0.0) {
        return Err(ResampleError::BadMinStretch { min_stretch_s });
    }
    if t.len() < NODES {
        return Err(ResampleError::TooFewSamples {
            samples: t.len(),
            need: NODES,
        });
    }
    check_times(t)?;
    // The same estimate `resample` makes, so both pick the same stages.
    let step = median_step(t).ok_or(ResampleError::TooFewSamples {
        samples: t.len(),
        need: NODES,
    })?;
    let margin_s = anti_alias(step, rate_hz).map_or(0.0, |aa| aa.half_width_s(rate_hz));
    let mut plan = ResamplePlan {
        rate_hz,
        stretches: Vec::new(),
        filled: 0,
        gaps: 0,
        gap_s: 0.0,
    };
    let mut first = 0;
    for i in 1..=t.len() {
        let dt = t.get(i).map_or(f64::INFINITY, |ti| ti - t[i - 1]);
        if dt < GAP_STEPS * step {
            plan.filled += usize::from(dt >= DROP_STEPS * step);
            continue;
        }
        let grid = stretch_grid(&t[first..i], step, rate_hz, margin_s);
        match grid.filter(|g| g.len as f64 / rate_hz >= min_stretch_s) {
            Some(g) => plan.stretches.push(g),
            None => plan.gap_s += t[i - 1] - t[first],
        }
        if i < t.len() {
            plan.gaps += 1;
            plan.gap_s += dt;
        }
        first = i;
    }
    Ok(plan)
}

/// One channel's values `y` (sampled at `t`) on `grid` at `rate_hz`. The
/// grid should come from [`plan`] on the same `t`; a point whose stencil
/// would leave the samples uses the nearest stencil inside them instead.
/// Fewer than 10 samples give NaN.
pub fn resample(t: &[f64], y: &[f64], grid: &Grid, rate_hz: f64) -> Vec<f64> {
    resample_channels(t, &[y], grid, rate_hz).pop().unwrap_or_default()
}

/// [`resample`] for several channels sampled at the same `t`: the weights,
/// most of the work, are computed once for all of them.
pub fn resample_channels(t: &[f64], channels: &[&[f64]], grid: &Grid, rate_hz: f64) -> Vec<Vec<f64>> {
    let n = channels.iter().map(|y| y.len()).fold(t.len(), usize::min);
    let t = &t[..n];
    let channels: Vec<&[f64]> = channels.iter().map(|y| &y[..n]).collect();
    let Some(step) = median_step(t).filter(|_| n >= NODES && grid.len > 0) else {
        return vec![vec![f64::NAN; grid.len]; channels.len()];
    };
    let samples = Samples {
        t,
        channels: &channels,
        step,
    };
    let Some(aa) = anti_alias(step, rate_hz) else {
        return samples.interpolate(grid.start, 1.0 / rate_hz, grid.len);
    };
    let half = aa.taps.len() / 2;
    let fine_rate = aa.factor as f64 * rate_hz;
    let fine_len = (grid.len - 1) * aa.factor + aa.taps.len();
    let fine = samples.interpolate(grid.start - half as f64 / fine_rate, 1.0 / fine_rate, fine_len);
    fine.iter().map(|f| aa.decimate(f, grid.len)).collect()
}

fn check_times(t: &[f64]) -> Result<(), ResampleError> {
    let mut previous = f64::NEG_INFINITY;
    for (row, &ti) in t.iter().enumerate() {
        if !ti.is_finite() {
            return Err(ResampleError::NonFinite { row, t: ti });
        }
        if ti <= previous {
            return Err(ResampleError::NotIncreasing { row, t: ti, previous });
        }
        previous = ti;
    }
    Ok(())
}

/// The median of at most `MAX_MEDIAN_STEPS` evenly spread steps; `None`
/// for fewer than two samples or a step that is not positive.
fn median_step(t: &[f64]) -> Option<f64> {
    let steps = t.len().checked_sub(1).filter(|&s| s > 0)?;
    let count = steps.min(MAX_MEDIAN_STEPS);
    let mut picked: Vec<f64> = (0..count)
        .map(|k| {
            let i = k * steps / count;
            t[i + 1] - t[i]
        })
        .collect();
    let (_, &mut median, _) = picked.select_nth_unstable_by(count / 2, f64::total_cmp);
    (median > 0.0).then_some(median)
}

/// The grid of one stretch of samples: the points on multiples of
/// `1 / rate_hz` whose polynomial stencil (and anti-alias window of
/// `margin_s` each side) lies inside the stretch; `None` when none does.
fn stretch_grid(t: &[f64], step: f64, rate_hz: f64, margin_s: f64) -> Option<Grid> {
    if t.len() < NODES {
        return None;
    }
    let guard = EDGE_GUARD_STEPS * step;
    let lo = t[SIDE - 1] + margin_s + guard;
    let hi = t[t.len() - SIDE] - margin_s - guard;
    let first = (lo * rate_hz).ceil();
    let start = first / rate_hz;
    let span = hi - start;
    if span <= 0.0 {
        return None;
    }
    // Points start + n / rate for n < len lie below hi.
    let mut len = (span * rate_hz).ceil() as usize;
    while len > 0 && (Grid { start, len }).time(len - 1, rate_hz) >= hi {
        len -= 1;
    }
    (len > 0).then_some(Grid { start, len })
}

/// Channels sampled at the same times `t`, whose nominal step is `step`.
struct Samples<'a> {
    t: &'a [f64],
    channels: &'a [&'a [f64]],
    step: f64,
}

impl Samples<'_> {
    /// Each channel's values at `start + i * grid_step`, `i < count`, each
    /// from the polynomial through the `NODES` samples around it.
    fn interpolate(&self, start: f64, grid_step: f64, count: usize) -> Vec<Vec<f64>> {
        let t = self.t;
        let last_stencil = t.len() - NODES;
        let inv_step = 1.0 / self.step;
        let mut out: Vec<Vec<f64>> = self.channels.iter().map(|_| Vec::with_capacity(count)).collect();
        // k: the last sample at or before the current point.
        let mut k = t.partition_point(|&ti| ti <= start).saturating_sub(1);
        for i in 0..count {
            let tau = start + i as f64 * grid_step;
            while k + 1 < t.len() && t[k + 1] <= tau {
                k += 1;
            }
            let s = (k + 1).saturating_sub(SIDE).min(last_stencil);
            let w = lagrange_weights(&t[s..s + NODES], tau, inv_step);
            for (o, y) in out.iter_mut().zip(self.channels) {
                o.push(y[s..s + NODES].iter().zip(&w).map(|(v, wi)| v * wi).sum());
            }
        }
        out
    }
}

/// The Lagrange weights of `nodes` at `tau`: the interpolating polynomial
/// there is the weighted sum of the values. Distances are taken from `tau`
/// and counted in the samples' steps (`inv_step` = 1 / step), so every product
/// stays near 1 whatever the rate; each pair's difference serves both of
/// its denominators.
fn lagrange_weights(nodes: &[f64], tau: f64, inv_step: f64) -> [f64; NODES] {
    let mut d = [0.0; NODES];
    d.iter_mut().zip(nodes).for_each(|(di, ti)| *di = (tau - ti) * inv_step);
    // w[i] starts as the product over j != i of (t_i - t_j), in steps.
    let mut w = [1.0; NODES];
    for i in 0..NODES {
        for j in i + 1..NODES {
            let diff = d[j] - d[i];
            w[i] *= diff;
            w[j] *= -diff;
        }
    }
    // left: product of d[j] for j < i; right: for j > i.
    let mut left = 1.0;
    let mut numerator = [1.0; NODES];
    for i in 0..NODES {
        numerator[i] = left;
        left *= d[i];
    }
    // One division for all the reciprocals: 1 / w[i] is the product of the
    // other denominators over the product of all (each is 1 to ~1e5 in
    // steps, so the product of ten stays far inside f64's range).
    let mut prefix = [1.0; NODES];
    for i in 1..NODES {
        prefix[i] = prefix[i - 1] * w[i - 1];
    }
    let inv_all = 1.0 / (prefix[NODES - 1] * w[NODES - 1]);
    let (mut right, mut suffix) = (1.0, 1.0);
    for i in (0..NODES).rev() {
        let den = w[i];
        w[i] = numerator[i] * right * prefix[i] * suffix * inv_all;
        right *= d[i];
        suffix *= den;
    }
    w
}

/// The anti-alias stage: a uniform grid `factor` times finer than the
/// output, and the low-pass taps on it (odd count, summing to 1).
struct AntiAlias {
    factor: usize,
    taps: Vec<f64>,
}

impl AntiAlias {
    /// Every `factor`-th point of the low-passed fine grid, `len` of them.
    fn decimate(&self, fine: &[f64], len: usize) -> Vec<f64> {
        (0..len)
            .map(|i| {
                let window = &fine[i * self.factor..i * self.factor + self.taps.len()];
                window.iter().zip(&self.taps).map(|(v, h)| v * h).sum()
            })
            .collect()
    }

    /// How far the taps reach each side of an output point (s).
    fn half_width_s(&self, rate_hz: f64) -> f64 {
        (self.taps.len() / 2) as f64 / (self.factor as f64 * rate_hz)
    }
}

/// `None` when the output rate is at least (nearly) the logger's; else the
/// finest-grid factor (the fine grid at least as dense as the samples) and
/// its Kaiser-windowed sinc taps.
fn anti_alias(step: f64, rate_hz: f64) -> Option<AntiAlias> {
    let ratio = 1.0 / (step * rate_hz);
    if ratio <= 1.0 / SAME_RATE {
        return None;
    }
    let factor = (ratio * SAME_RATE).ceil() as usize;
    Some(AntiAlias {
        factor,
        taps: kaiser_lowpass(factor),
    })
}

/// Low-pass taps at `factor` times the output rate: cutoff midway between
/// the pass and stop edges, length and window shape from Kaiser's formulas
/// for `STOP_DB`: beta = 0.1102 (A - 8.7), N - 1 = (A - 8) / (2.285 dw).
fn kaiser_lowpass(factor: usize) -> Vec<f64> {
    let fine = factor as f64;
    let cutoff = 0.5 * (PASS_EDGE + STOP_EDGE) / fine; // cycles per fine step
    let transition = 2.0 * std::f64::consts::PI * (STOP_EDGE - PASS_EDGE) / fine;
    let beta = 0.1102 * (STOP_DB - 8.7);
    let half = ((STOP_DB - 8.0) / (2.285 * transition) / 2.0).ceil() as usize;
    let norm = bessel_i0(beta);
    let taps: Vec<f64> = (0..=2 * half)
        .map(|i| {
            let j = i as f64 - half as f64;
            let x = 2.0 * cutoff * j;
            let sinc = if j == 0.0 {
                1.0
            } else {
                (std::f64::consts::PI * x).sin() / (std::f64::consts::PI * x)
            };
            let r = j / half as f64;
            sinc * bessel_i0(beta * (1.0 - r * r).max(0.0).sqrt()) / norm
        })
        .collect();
    let sum: f64 = taps.iter().sum();
    taps.into_iter().map(|h| h / sum).collect()
}

/// Modified Bessel function of the first kind, order 0, by its power
/// series (converges fast for the window's arguments, below 10).
fn bessel_i0(x: f64) -> f64 {
    let q = 0.25 * x * x;
    let (mut term, mut sum, mut k) = (1.0, 1.0, 1.0);
    while term > 1e-17 * sum {
        term *= q / (k * k);
        sum += term;
        k += 1.0;
    }
    sum
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    use crate::rng::Rng;

    /// Stamps of a logger at `rate` Hz for `seconds`, from 0.0013 s (off
    /// the output lattice), each `jitter_s` rms off its slot, with a share
    /// `drops` of single samples missing (never two in a row).
    fn stamps(rate: f64, seconds: f64, jitter_s: f64, drops: f64, seed: u64) -> Vec<f64> {
        let mut rng = Rng::new(seed);
        let mut t = Vec::new();
        let mut dropped_last = false;
        for k in 0..(seconds * rate) as usize {
            let drop = !dropped_last && rng.uniform() < drops;
            let jitter = jitter_s * rng.normal();
            if !drop {
                t.push(0.0013 + k as f64 / rate + jitter);
            }
            dropped_last = drop;
        }
        t
    }

    fn rms(v: impl Iterator<Item = f64>) -> f64 {
        let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
        (s / n as f64).sqrt()
    }

    fn linear(t: &[f64], y: &[f64], tau: f64) -> f64 {
        let k = t.partition_point(|&ti| ti <= tau).clamp(1, t.len() - 1);
        let w = (tau - t[k - 1]) / (t[k] - t[k - 1]);
        y[k - 1] + w * (y[k] - y[k - 1])
    }

    /// Two tones, 20 Hz and 3 Hz, unit amplitude each.
    fn two_tones(t: f64) -> f64 {
        (2.0 * PI * 20.0 * t + 0.3).sin() + (2.0 * PI * 3.0 * t + 1.1).sin()
    }

    #[test]
    fn band_limited_where_linear_interpolation_is_not() {
        let t = stamps(200.0, 30.0, 0.5e-3, 0.01, 11);
        let y: Vec<f64> = t.iter().map(|&ti| two_tones(ti)).collect();
        let plan = plan(&t, 200.0, 1.0).expect("plan");
        assert_eq!((plan.stretches.len(), plan.gaps), (1, 0), "{plan:?}");
        let drops = 6000 - t.len();
        assert!(
            drops > 30 && plan.filled >= drops && plan.filled <= drops + 3,
            "{drops} vs {}",
            plan.filled
        );
        let grid = plan.stretches[0];
        let out = resample(&t, &y, &grid, 200.0);
        assert_eq!(out.len(), grid.len);
        let errors = || out.iter().enumerate().map(|(n, v)| v - two_tones(grid.time(n, 200.0)));
        let ours = rms(errors());
        let worst = errors().fold(0.0, |m: f64, e| m.max(e.abs()));
        let lin = rms((0..grid.len).map(|n| {
            let tau = grid.time(n, 200.0);
            linear(&t, &y, tau) - two_tones(tau)
        }));
        eprintln!("20+3 Hz: rms error {ours:.2e}, worst {worst:.2e}, linear rms {lin:.2e}");
        assert!(ours < 2e-3, "rms error {ours}");
        assert!(worst < 0.03, "worst error {worst}");
        assert!(lin > 0.02, "linear interpolation rms error {lin}");
    }

    #[test]
    fn gaps_split_the_grid_and_nothing_is_invented_inside() {
        let mut t = stamps(200.0, 20.0, 0.2e-3, 0.0, 12);
        // 2 s out at 8 s, and an island of 0.3 s on its own after 14 s.
        t.retain(|&ti| !(8.0..10.0).contains(&ti) && !(14.0..14.5).contains(&ti) && !(14.8..15.0).contains(&ti));
        let y: Vec<f64> = t.iter().map(|&ti| two_tones(ti)).collect();
        let plan = plan(&t, 200.0, 1.0).expect("plan");
        assert_eq!((plan.stretches.len(), plan.gaps), (3, 3), "{plan:?}");
        // 2 + 0.5 + 0.2 s of gaps, the 0.3 s island left out: 3.0 s.
        assert!((plan.gap_s - 3.0).abs() < 0.02, "gap_s {}", plan.gap_s);
        let first_gap = (
            t.iter().rev().find(|&&ti| ti < 8.0).copied(),
            t.iter().find(|&&ti| ti >= 10.0).copied(),
        );
        let (Some(before), Some(after)) = first_gap else {
            panic!("no gap edges")
        };
        for grid in &plan.stretches {
            let out = resample(&t, &y, grid, 200.0);
            for (n, v) in out.iter().enumerate() {
                let tau = grid.time(n, 200.0);
                assert!(!(before..=after).contains(&tau), "grid point {tau} inside the gap");
                assert!(!(14.0..15.0).contains(&tau), "grid point {tau} on the dropped island");
                assert!(
                    (v - two_tones(tau)).abs() < 5e-3,
                    "error at {tau}: {}",
                    v - two_tones(tau)
                );
            }
            // On the lattice of 1/200 s.
            assert!((grid.start * 200.0 - (grid.start * 200.0).round()).abs() < 1e-6);
        }
        assert!(plan.stretches[0].time(plan.stretches[0].len - 1, 200.0) < before);
        assert!(plan.stretches[1].start > after);
    }

    /// Output amplitude of a unit tone at `freq` resampled from 200 Hz
    /// stamps (jitter 0.05 ms) to 100 Hz.
    fn amplitude_at_100_hz(freq: f64) -> (f64, f64) {
        let t = stamps(200.0, 20.0, 0.05e-3, 0.0, 13);
        let tone = |ti: f64| (2.0 * PI * freq * ti + 0.7).sin();
        let y: Vec<f64> = t.iter().map(|&ti| tone(ti)).collect();
        let plan = plan(&t, 100.0, 1.0).expect("plan");
        assert_eq!(plan.stretches.len(), 1);
        let grid = plan.stretches[0];
        let out = resample(&t, &y, &grid, 100.0);
        let amplitude = rms(out.iter().copied()) * 2f64.sqrt();
        let error = rms(out.iter().enumerate().map(|(n, v)| v - tone(grid.time(n, 100.0))));
        (amplitude, error)
    }

    #[test]
    fn downsampling_takes_out_what_would_fold() {
        let (leak, _) = amplitude_at_100_hz(70.0);
        let (_, pass_error) = amplitude_at_100_hz(20.0);
        // Without the anti-alias stage, 70 Hz folds to 30 Hz at full size.
        let t = stamps(200.0, 20.0, 0.05e-3, 0.0, 13);
        let y: Vec<f64> = t.iter().map(|&ti| (2.0 * PI * 70.0 * ti + 0.7).sin()).collect();
        let samples = Samples {
            t: &t,
            channels: &[&y],
            step: 0.005,
        };
        let folded = rms(samples.interpolate(1.0, 0.01, 1800)[0].iter().copied()) * 2f64.sqrt();
        eprintln!("200->100 Hz: 70 Hz left at {leak:.2e}, 20 Hz error {pass_error:.2e}, unfiltered {folded:.2}");
        assert!(leak < 0.01, "70 Hz left at {leak}");
        assert!(pass_error < 5e-3, "20 Hz error {pass_error}");
        assert!(folded > 0.9, "unfiltered 70 Hz at {folded}");
    }

    #[test]
    fn channels_at_once_match_one_by_one_and_upsampling_works() {
        let t = stamps(100.0, 10.0, 0.5e-3, 0.01, 16);
        let slow = |ti: f64| (2.0 * PI * 3.0 * ti).cos();
        let (a, b): (Vec<f64>, Vec<f64>) = t.iter().map(|&ti| (two_tones(ti), slow(ti))).unzip();
        let plan = plan(&t, 250.0, 1.0).expect("plan");
        let grid = plan.stretches[0];
        let both = resample_channels(&t, &[&a, &b], &grid, 250.0);
        assert_eq!(both[0], resample(&t, &a, &grid, 250.0));
        assert_eq!(both[1], resample(&t, &b, &grid, 250.0));
        // 100 Hz up to 250 Hz: the 3 Hz tone comes through to 1e-6.
        let worst = both[1]
            .iter()
            .enumerate()
            .map(|(n, v)| (v - slow(grid.time(n, 250.0))).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "worst {worst}");
    }

    #[test]
    fn anti_alias_taps_meet_their_bands() {
        let taps = kaiser_lowpass(2);
        let centre = (taps.len() / 2) as f64;
        let gain = |f: f64| {
            taps.iter()
                .enumerate()
                .map(|(j, h)| h * (2.0 * PI * f * (j as f64 - centre)).cos())
                .sum::<f64>()
        };
        // Frequencies in cycles per fine sample; the output rate is 1/2.
        let pass = (0..=30)
            .map(|i| (gain(0.15 * i as f64 / 30.0) - 1.0).abs())
            .fold(0.0, f64::max);
        let stop = (0..=50)
            .map(|i| gain(0.25 + 0.25 * i as f64 / 50.0).abs())
            .fold(0.0, f64::max);
        assert!(taps.len() % 2 == 1 && (taps.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(pass < 2e-3, "pass band ripple {pass}");
        assert!(stop < 2e-3, "stop band gain {stop}");
    }

    #[test]
    fn polynomial_stage_is_exact_for_degree_nine() {
        let t = stamps(200.0, 1.0, 0.5e-3, 0.05, 14);
        let p = |x: f64| (0..=9).fold(0.0, |acc, k| acc * (x - 0.5) + (k as f64 - 4.5));
        let y: Vec<f64> = t.iter().map(|&ti| p(ti)).collect();
        let out = Samples {
            t: &t,
            channels: &[&y],
            step: 0.005,
        }
        .interpolate(0.1, 0.0037, 200)
        .remove(0);
        let worst = out
            .iter()
            .enumerate()
            .map(|(i, v)| (v - p(0.1 + i as f64 * 0.0037)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "worst {worst}");
    }

    #[test]
    fn nominal_rate_is_the_median_step() {
        let t = stamps(200.0, 60.0, 0.5e-3, 0.02, 15);
        let rate = nominal_rate(&t).expect("rate");
        assert!((rate - 200.0).abs() < 2.0, "rate {rate}");
        let mut gappy = t.clone();
        gappy.retain(|&ti| !(10.0..30.0).contains(&ti));
        assert!((nominal_rate(&gappy).expect("rate") - 200.0).abs() < 2.0);
    }

    #[test]
    fn refuses_bad_input() {
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 0.005).collect();
        let mut back = t.clone();
        back[20] = back[19];
        assert!(matches!(
            plan(&back, 200.0, 0.0),
            Err(ResampleError::NotIncreasing { row: 20, .. })
        ));
        let mut nan = t.clone();
        nan[7] = f64::NAN;
        assert!(matches!(
            nominal_rate(&nan),
            Err(ResampleError::NonFinite { row: 7, .. })
        ));
        assert!(matches!(
            plan(&t[..5], 200.0, 0.0),
            Err(ResampleError::TooFewSamples { samples: 5, .. })
        ));
        assert!(matches!(plan(&t, 0.0, 0.0), Err(ResampleError::BadRate { .. })));
        assert!(matches!(
            plan(&t, 200.0, -1.0),
            Err(ResampleError::BadMinStretch { .. })
        ));
        assert!(matches!(
            nominal_rate(&t[..1]),
            Err(ResampleError::TooFewSamples { samples: 1, .. })
        ));
        let err = plan(&back, 200.0, 0.0).unwrap_err().to_string();
        assert!(err.contains("`t`") && err.contains("row 20"), "{err}");
    }
}
