//! Changing sample rates and grids: a model fitted at 20 Hz must be able to
//! read a 200 Hz recording, and estimates in time must land on a chainage grid.

use std::f64::consts::PI;

/// Half-length, in output samples, of the windowed-sinc anti-alias kernel.
const HALF_TAPS_PER_RATIO: usize = 8;

/// Resamples a uniformly sampled signal from `from_hz` to `to_hz`. Down-
/// sampling low-passes first with a zero-phase windowed sinc (Blackman window)
/// whose cut-off is 0.9 x the new Nyquist frequency; sample k of the output
/// sits at time k / to_hz like sample 0 of the input.
pub fn resample(signal: &[f64], from_hz: f64, to_hz: f64) -> Vec<f64> {
    if signal.is_empty() || (from_hz - to_hz).abs() <= 1e-12 * from_hz {
        return signal.to_vec();
    }
    let duration = (signal.len() - 1) as f64 / from_hz;
    let n_out = (duration * to_hz + 1e-9).floor() as usize + 1;
    let ratio = from_hz / to_hz;
    if ratio <= 1.0 {
        return (0..n_out).map(|k| lerp_index(signal, k as f64 * ratio)).collect();
    }
    let cutoff = 0.9 * 0.5 / ratio; // cycles per input sample
    let half = (HALF_TAPS_PER_RATIO as f64 * ratio).ceil() as isize;
    let kernel: Vec<f64> = (-half..=half)
        .map(|i| {
            let x = i as f64;
            let sinc = if i == 0 {
                2.0 * cutoff
            } else {
                (2.0 * PI * cutoff * x).sin() / (PI * x)
            };
            let w = 0.42 + 0.5 * (PI * x / half as f64).cos() + 0.08 * (2.0 * PI * x / half as f64).cos();
            sinc * w
        })
        .collect();
    let gain: f64 = kernel.iter().sum();
    let n = signal.len() as isize;
    (0..n_out)
        .map(|k| {
            let c = k as f64 * ratio;
            let i0 = c.round() as isize;
            // Evaluate the filtered signal at the nearest input sample, then
            // correct the fractional offset linearly (the band is far below Nyquist).
            let at = |j: isize| -> f64 {
                let mut s = 0.0;
                for (t, w) in kernel.iter().enumerate() {
                    let idx = (j + t as isize - half).clamp(0, n - 1);
                    s += w * signal[idx as usize];
                }
                s / gain
            };
            let frac = c - i0 as f64;
            let y0 = at(i0.clamp(0, n - 1));
            if frac.abs() < 1e-9 {
                y0
            } else {
                let j1 = if frac > 0.0 { i0 + 1 } else { i0 - 1 };
                let y1 = at(j1.clamp(0, n - 1));
                y0 + frac.abs() * (y1 - y0)
            }
        })
        .collect()
}

fn lerp_index(signal: &[f64], pos: f64) -> f64 {
    let n = signal.len();
    let p = pos.clamp(0.0, (n - 1) as f64);
    let i = (p.floor() as usize).min(n.saturating_sub(2));
    let f = p - i as f64;
    if n == 1 {
        signal[0]
    } else {
        signal[i] + f * (signal[i + 1] - signal[i])
    }
}

/// Linear interpolation of `(xs, ys)` at `x`, where `xs` is non-decreasing.
/// Outside the covered range, or inside a stretch where `ys` is NaN, gives NaN.
pub fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let n = xs.len();
    if n == 0 || x < xs[0] || x > xs[n - 1] {
        return f64::NAN;
    }
    let j = xs.partition_point(|v| *v <= x);
    if j == 0 {
        return ys[0];
    }
    if j >= n {
        return ys[n - 1];
    }
    let (x0, x1) = (xs[j - 1], xs[j]);
    if x1 <= x0 {
        return ys[j];
    }
    let f = (x - x0) / (x1 - x0);
    ys[j - 1] + f * (ys[j] - ys[j - 1])
}

/// Where each of a list of points falls among the knots `xs` (non-decreasing),
/// found once so that several channels sampled at `xs` are interpolated at
/// the same points without searching again: [`Interpolation::apply`] gives
/// exactly [`interp`]'s values, channel by channel.
pub struct Interpolation {
    steps: Vec<Step>,
}

#[derive(Clone, Copy)]
enum Step {
    /// Outside the knots.
    Outside,
    /// The value of knot `j`.
    Knot(usize),
    /// Between knots `j - 1` and `j`, fraction `f` of the way.
    Between(usize, f64),
}

impl Interpolation {
    /// The steps of `points` among `xs`. Points in increasing order (the
    /// usual case: a grid) search only from the last point's knot on.
    pub fn new(xs: &[f64], points: impl IntoIterator<Item = f64>) -> Self {
        let n = xs.len();
        let mut from = 0usize;
        let mut last = f64::NEG_INFINITY;
        let steps = points
            .into_iter()
            .map(|x| {
                if n == 0 || x < xs[0] || x > xs[n - 1] {
                    return Step::Outside;
                }
                // The first knot past the point, as `interp` finds it. A
                // point below the last one (or NaN) searches all of `xs`;
                // otherwise the knots before `from` are all <= the last
                // point, hence <= this one, and successive points of a grid
                // lie a knot or a few apart: a walk from the last point's
                // knot finds it.
                let restart = x.is_nan() || x < last;
                last = x;
                let j = if restart {
                    xs.partition_point(|v| *v <= x)
                } else {
                    let mut j = from;
                    while j < n && xs[j] <= x {
                        j += 1;
                    }
                    j
                };
                from = j.saturating_sub(1);
                if j == 0 {
                    Step::Knot(0)
                } else if j >= n {
                    Step::Knot(n - 1)
                } else if xs[j] <= xs[j - 1] {
                    Step::Knot(j)
                } else {
                    Step::Between(j, (x - xs[j - 1]) / (xs[j] - xs[j - 1]))
                }
            })
            .collect();
        Interpolation { steps }
    }

    /// The channel `ys` (one value per knot) at the points.
    pub fn apply(&self, ys: &[f64]) -> Vec<f64> {
        self.values(ys, 0..self.steps.len()).collect()
    }

    /// The points `range` of the channel `ys`, in order: the values
    /// [`Interpolation::apply`] gives them.
    pub fn values<'a>(
        &'a self,
        ys: &'a [f64],
        range: std::ops::Range<usize>,
    ) -> impl DoubleEndedIterator<Item = f64> + 'a {
        self.steps[range].iter().map(|s| s.value(ys))
    }

    /// [`Interpolation::apply`] on each channel of `ys` (all sampled at the
    /// same knots), a stretch of points at a time: the stretch's steps are
    /// read from memory once and stay in cache for every channel. Each
    /// channel gets the bits `apply` gives it.
    pub fn apply_each(&self, ys: &[&[f64]]) -> Vec<Vec<f64>> {
        /// Steps per stretch: 24 kB of them, within the first-level cache.
        const STRETCH: usize = 1024;
        let mut out: Vec<Vec<f64>> = ys.iter().map(|_| Vec::with_capacity(self.steps.len())).collect();
        for stretch in self.steps.chunks(STRETCH) {
            for (o, y) in out.iter_mut().zip(ys) {
                o.extend(stretch.iter().map(|s| s.value(y)));
            }
        }
        out
    }
}

impl Step {
    #[inline(always)]
    fn value(self, ys: &[f64]) -> f64 {
        match self {
            Step::Outside => f64::NAN,
            Step::Knot(j) => ys[j],
            Step::Between(j, f) => ys[j - 1] + f * (ys[j] - ys[j - 1]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shared steps give `interp`'s bits, on knots with stops (repeated
    /// positions), points outside, points on knots and points out of order.
    #[test]
    fn interpolation_steps_give_interps_values() {
        let xs = [0.0, 0.5, 0.5, 0.5, 1.25, 2.0, 2.0, 3.0];
        let ys = [1.0, -2.0, 4.0, 0.25, 3.0, f64::NAN, 7.0, -1.5];
        let mut points: Vec<f64> = (-4..=34).map(|k| k as f64 * 0.1).collect();
        points.extend([0.5, 2.0, 3.0, 0.0, 1.3, -0.0, f64::NAN, 0.7, 2.5]);
        let shared = Interpolation::new(&xs, points.iter().copied()).apply(&ys);
        for (x, got) in points.iter().zip(&shared) {
            assert_eq!(got.to_bits(), interp(&xs, &ys, *x).to_bits(), "at {x}");
        }
        assert!(Interpolation::new(&[], [0.0]).apply(&[])[0].is_nan());
        // Many knots with repeats, points a fraction of a knot apart and
        // then many knots apart, so the galloping search meets short and
        // long windows.
        let xs: Vec<f64> = (0..300).map(|k| (k / 3) as f64).collect();
        let ys: Vec<f64> = (0..300).map(|k| (k as f64 * 0.7).sin()).collect();
        let mut points: Vec<f64> = (0..140).map(|k| k as f64 * 0.77).collect();
        points.extend((0..9).map(|k| k as f64 * 13.1));
        let shared = Interpolation::new(&xs, points.iter().copied()).apply(&ys);
        for (x, got) in points.iter().zip(&shared) {
            assert_eq!(got.to_bits(), interp(&xs, &ys, *x).to_bits(), "at {x}");
        }
    }

    /// Several channels at once give each channel's own `interp` bits, over
    /// more points than one stretch holds.
    #[test]
    fn interpolating_channels_together_gives_each_ones_values() {
        let xs: Vec<f64> = (0..5000).map(|k| (k / 2) as f64 * 0.9).collect();
        let ys: Vec<Vec<f64>> = (0..3)
            .map(|c| (0..5000).map(|k| (k as f64 * 0.01 * (c + 1) as f64).cos()).collect())
            .collect();
        let points: Vec<f64> = (0..3100).map(|k| -3.0 + k as f64 * 0.75).collect();
        let steps = Interpolation::new(&xs, points.iter().copied());
        let together = steps.apply_each(&ys.iter().map(Vec::as_slice).collect::<Vec<_>>());
        assert_eq!(together.len(), 3);
        for (y, got) in ys.iter().zip(&together) {
            assert_eq!(got.len(), points.len());
            for (x, v) in points.iter().zip(got) {
                assert_eq!(v.to_bits(), interp(&xs, y, *x).to_bits(), "at {x}");
            }
        }
        assert!(steps.apply_each(&[]).is_empty());
    }

    #[test]
    fn decimation_keeps_slow_sine_and_removes_fast_one() {
        let from = 200.0;
        let n = 4000;
        let slow: Vec<f64> = (0..n).map(|i| (2.0 * PI * 1.0 * i as f64 / from).sin()).collect();
        let fast: Vec<f64> = (0..n).map(|i| (2.0 * PI * 15.0 * i as f64 / from).sin()).collect();
        let s = resample(&slow, from, 20.0);
        let f = resample(&fast, from, 20.0);
        assert_eq!(s.len(), 400);
        for (k, v) in s.iter().enumerate().skip(10).take(380) {
            let want = (2.0 * PI * 1.0 * k as f64 / 20.0).sin();
            assert!((v - want).abs() < 0.01, "k={k} {v} vs {want}");
        }
        let rms = (f[10..390].iter().map(|v| v * v).sum::<f64>() / 380.0).sqrt();
        assert!(rms < 0.01, "15 Hz leaked through a 10 Hz Nyquist: rms {rms}");
    }

    #[test]
    fn upsampling_interpolates_and_interp_handles_edges() {
        let s = resample(&[0.0, 1.0, 2.0], 1.0, 2.0);
        assert_eq!(s, vec![0.0, 0.5, 1.0, 1.5, 2.0]);
        let xs = [0.0, 1.0, 1.0, 3.0];
        let ys = [0.0, 1.0, 5.0, 9.0];
        assert_eq!(interp(&xs, &ys, 2.0), 7.0);
        assert!(interp(&xs, &ys, -0.1).is_nan());
        assert!(interp(&xs, &ys, 3.1).is_nan());
        assert_eq!(interp(&xs, &ys, 0.5), 0.5);
    }
}
