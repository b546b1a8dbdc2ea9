//! From time to track: each run's estimate is put on a common chainage grid
//! (`k * dx`, the same for every run and night) through its reported
//! position, after a linear positioning correction
//! `x' = pivot + (1 + scale) (x - pivot) + offset`. The correction is found
//! by cross-correlating the run's D1 profile with a reference profile of the
//! line, window by window, and fitting offset and scale to the window lags.
//!
//! Layer: workflows (nightly). May import the analysis layer (`assess::metrics`) and the
//! track bands; nothing above.

use crate::assess::metrics::en_band_masked;
use crate::track::bands::Band;
use serde::Serialize;

/// A run's profile on the grid: sample `i` of each channel sits at
/// chainage `(k0 + i) * dx`; NaN where the run has no estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct GridProfile {
    pub k0: i64,
    pub values: Vec<Vec<f64>>,
}

impl GridProfile {
    pub fn len(&self) -> usize {
        self.values.first().map_or(0, |c| c.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Value of channel `c` at grid index `k` (NaN outside).
    pub fn at(&self, c: usize, k: i64) -> f64 {
        let i = k - self.k0;
        if i < 0 || i as usize >= self.len() {
            f64::NAN
        } else {
            self.values[c][i as usize]
        }
    }
}

/// A linear positioning correction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Correction {
    /// Shift at the pivot, m.
    pub offset_m: f64,
    /// Relative scale error removed (0.001 = the run's odometry read 0.1 % short).
    pub scale: f64,
    /// Chainage the scale turns about, m.
    pub pivot_m: f64,
}

impl Correction {
    pub fn none(pivot_m: f64) -> Self {
        Correction {
            offset_m: 0.0,
            scale: 0.0,
            pivot_m,
        }
    }

    pub fn apply(&self, x: f64) -> f64 {
        self.pivot_m + (1.0 + self.scale) * (x - self.pivot_m) + self.offset_m
    }

    /// This correction followed by `then` (same pivot).
    pub fn then(&self, then_offset: f64, then_scale: f64) -> Correction {
        Correction {
            offset_m: (1.0 + then_scale) * self.offset_m + then_offset,
            scale: (1.0 + then_scale) * (1.0 + self.scale) - 1.0,
            pivot_m: self.pivot_m,
        }
    }
}

// one index walks the grid and several channels at once
#[allow(clippy::needless_range_loop)]
/// Resamples channels known at positions `pos` (any order of arrival; only
/// samples that advance beyond every earlier one are used) onto the grid,
/// by linear interpolation between the neighbouring samples. A grid point is
/// NaN when a neighbour is NaN or the neighbours are more than `max_gap_m`
/// apart.
pub fn to_grid(pos: &[f64], values: &[Vec<f64>], corr: &Correction, dx: f64, max_gap_m: f64) -> GridProfile {
    let mut xs = Vec::with_capacity(pos.len());
    let mut keep = Vec::with_capacity(pos.len());
    for (k, p) in pos.iter().enumerate() {
        let x = corr.apply(*p);
        if x.is_finite() && xs.last().is_none_or(|l| x > *l) {
            xs.push(x);
            keep.push(k);
        }
    }
    let (Some(&first), Some(&last)) = (xs.first(), xs.last()) else {
        return GridProfile {
            k0: 0,
            values: values.iter().map(|_| Vec::new()).collect(),
        };
    };
    let k0 = (first / dx).ceil() as i64;
    let k1 = (last / dx).floor() as i64;
    let n = (k1 - k0 + 1).max(0) as usize;
    let mut out: Vec<Vec<f64>> = values.iter().map(|_| vec![f64::NAN; n]).collect();
    let mut j = 0usize;
    for i in 0..n {
        let x = (k0 + i as i64) as f64 * dx;
        while j + 1 < xs.len() && xs[j + 1] < x {
            j += 1;
        }
        let j1 = (j + 1).min(xs.len() - 1);
        let (xa, xb) = (xs[j], xs[j1]);
        if xb - xa > max_gap_m {
            continue;
        }
        let f = if xb > xa {
            ((x - xa) / (xb - xa)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        for (c, v) in values.iter().enumerate() {
            let (a, b) = (v[keep[j]], v[keep[j1]]);
            out[c][i] = a + f * (b - a);
        }
    }
    GridProfile { k0, values: out }
}

/// The D1 (3-25 m) part of each channel, NaN kept where the profile is NaN:
/// positioning is matched on the wavelengths the estimates resolve best.
pub fn d1_profile(p: &GridProfile, dx: f64) -> GridProfile {
    GridProfile {
        k0: p.k0,
        values: p.values.iter().map(|c| en_band_masked(c, dx, Band::D1)).collect(),
    }
}

/// Alignment settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AlignConfig {
    /// Largest shift searched, m.
    pub search_m: f64,
    /// Window length for the local lags, m.
    pub window_m: f64,
    /// Windows whose peak normalised correlation is below this are not used.
    pub min_correlation: f64,
    /// Largest scale correction accepted; beyond it only an offset is fitted.
    pub max_scale: f64,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            search_m: 30.0,
            window_m: 300.0,
            min_correlation: 0.3,
            max_scale: 0.01,
        }
    }
}

/// Normalised cross-correlation of `run` against `reference` over grid
/// indices `lo..hi` of the run, at each lag in `-max_lag..=max_lag` samples
/// (positive lag: the run's feature at k matches the reference at k + lag).
/// Only points where both profiles have a value count: missing values are
/// copied as zeros beside a mask of ones and zeros, so that every lag is
/// three plain dot products (in eight interleaved sums, which vectorise).
fn correlation(run: &GridProfile, reference: &GridProfile, lo: i64, hi: i64, max_lag: i64) -> Vec<f64> {
    let width = (hi - lo).max(0) as usize;
    let lags = (2 * max_lag + 1) as usize;
    // Per channel: the run's values and squares over lo..hi, and the
    // reference's over lo - max_lag .. hi + max_lag, each with its mask.
    let copy = |p: &GridProfile, c: usize, from: i64, len: usize| {
        let (mut v, mut v2, mut m) = (vec![0.0; len], vec![0.0; len], vec![0.0; len]);
        for i in 0..len {
            let x = p.at(c, from + i as i64);
            if x.is_finite() {
                (v[i], v2[i], m[i]) = (x, x * x, 1.0);
            }
        }
        (v, v2, m)
    };
    let channels: Vec<_> = (0..run.values.len())
        .map(|c| {
            (
                copy(run, c, lo, width),
                copy(reference, c, lo - max_lag, width + lags - 1),
            )
        })
        .collect();
    (0..lags)
        .map(|l| {
            let (mut num, mut ea, mut eb) = (0.0, 0.0, 0.0);
            for ((a, a2, ma), (b, b2, mb)) in &channels {
                num += dot(a, &b[l..l + width]);
                ea += dot(a2, &mb[l..l + width]);
                eb += dot(ma, &b2[l..l + width]);
            }
            if ea > 0.0 && eb > 0.0 {
                num / (ea * eb).sqrt()
            } else {
                f64::NAN
            }
        })
        .collect()
}

/// `sum x[i] y[i]` in eight interleaved partial sums, added in a fixed order.
fn dot(x: &[f64], y: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let tail: f64 = xc.remainder().iter().zip(yc.remainder()).map(|(a, b)| a * b).sum();
    for (a, b) in xc.zip(yc) {
        for l in 0..8 {
            acc[l] += a[l] * b[l];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Best lag (in samples, sub-sample by a parabola through the peak and its
/// neighbours) and the peak correlation.
fn peak(corr: &[f64], max_lag: i64) -> Option<(f64, f64)> {
    let (i, &best) = corr
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .max_by(|a, b| a.1.total_cmp(b.1))?;
    let mut frac = 0.0;
    if i > 0 && i + 1 < corr.len() && corr[i - 1].is_finite() && corr[i + 1].is_finite() {
        let (a, b, c) = (corr[i - 1], best, corr[i + 1]);
        let den = a - 2.0 * b + c;
        if den < 0.0 {
            frac = (0.5 * (a - c) / den).clamp(-0.5, 0.5);
        }
    }
    Some((i as f64 - max_lag as f64 + frac, best))
}

/// The correction that moves `run` (D1, already on the grid) onto
/// `reference` (D1): `(offset_m, scale)` about `pivot_m`, or `None` when no
/// window correlates well enough.
pub fn align(
    run: &GridProfile,
    reference: &GridProfile,
    dx: f64,
    pivot_m: f64,
    cfg: &AlignConfig,
) -> Option<(f64, f64)> {
    let n = run.len() as i64;
    if n == 0 {
        return None;
    }
    let max_lag = (cfg.search_m / dx).round() as i64;
    let win = ((cfg.window_m / dx).round() as i64).clamp(1, n);
    let windows = (n / win).max(1);
    // (centre m, lag m, weight)
    let mut pts: Vec<(f64, f64, f64)> = Vec::new();
    for w in 0..windows {
        let lo = run.k0 + w * win;
        let hi = if w + 1 == windows { run.k0 + n } else { lo + win };
        let corr = correlation(run, reference, lo, hi, max_lag);
        if let Some((lag, q)) = peak(&corr, max_lag) {
            if q >= cfg.min_correlation {
                pts.push((0.5 * (lo + hi) as f64 * dx, lag * dx, q));
            }
        }
    }
    if pts.is_empty() {
        return None;
    }
    let sw: f64 = pts.iter().map(|p| p.2).sum();
    let mean_lag = pts.iter().map(|p| p.2 * p.1).sum::<f64>() / sw;
    if pts.len() >= 2 {
        // weighted least squares lag = a + b (centre - pivot)
        let mc = pts.iter().map(|p| p.2 * (p.0 - pivot_m)).sum::<f64>() / sw;
        let sxx: f64 = pts.iter().map(|p| p.2 * (p.0 - pivot_m - mc).powi(2)).sum();
        let sxy: f64 = pts.iter().map(|p| p.2 * (p.0 - pivot_m - mc) * (p.1 - mean_lag)).sum();
        if sxx > 0.0 {
            let b = sxy / sxx;
            if b.abs() <= cfg.max_scale {
                return Some((mean_lag - b * mc, b));
            }
        }
    }
    Some((mean_lag, 0.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// A random D1-like profile on 0..len m.
    fn profile(len_m: f64, dx: f64, seed: u64) -> (Vec<f64>, Vec<Vec<f64>>) {
        let n = (len_m / dx) as usize + 1;
        let mut r = Rng::new(seed);
        let waves: Vec<(f64, f64, f64)> = (0..40)
            .map(|_| {
                (
                    3.0 + 22.0 * r.uniform(),
                    r.uniform() * std::f64::consts::TAU,
                    0.5 + r.uniform(),
                )
            })
            .collect();
        let x: Vec<f64> = (0..n).map(|i| i as f64 * dx).collect();
        let ch = |c: usize| -> Vec<f64> {
            x.iter()
                .map(|x| {
                    waves
                        .iter()
                        .map(|(l, p, a)| a * (std::f64::consts::TAU * x / l + p + c as f64).sin())
                        .sum()
                })
                .collect()
        };
        let v = vec![ch(0), ch(1), ch(2)];
        (x, v)
    }

    #[test]
    fn alignment_recovers_known_offset_and_scale() {
        let dx = 0.25;
        let (x, v) = profile(1500.0, dx, 3);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        // the run reports x_rep = x + 7.3 + 0.002 (x - 750): the correction
        // to find is its inverse, about -7.3 m and scale -0.002 at 750 m
        let (off, sc, pivot) = (7.3, 0.002, 750.0);
        let sub: Vec<usize> = (400..5600).step_by(5).collect(); // 1.25 m sampling
        let pos: Vec<f64> = sub.iter().map(|&i| pivot + (1.0 + sc) * (x[i] - pivot) + off).collect();
        let vals: Vec<Vec<f64>> = v.iter().map(|c| sub.iter().map(|&i| c[i]).collect()).collect();
        let raw = to_grid(&pos, &vals, &Correction::none(pivot), dx, 5.0);
        let (o, s) = align(&raw, &reference, dx, pivot, &AlignConfig::default()).unwrap();
        let c = Correction::none(pivot).then(o, s);
        // the fitted map sends reported positions back to the truth
        for &i in &[500usize, 3000, 5500] {
            let rep = pivot + (1.0 + sc) * (x[i] - pivot) + off;
            assert!((c.apply(rep) - x[i]).abs() < 0.15, "at {} m: {} ", x[i], c.apply(rep));
        }
        // and the re-gridded run matches the reference
        let fixed = to_grid(&pos, &vals, &c, dx, 5.0);
        let k = 2000i64;
        assert!((fixed.at(1, k) - reference.at(1, k)).abs() < 0.1);
    }

    #[test]
    fn search_is_bounded() {
        let dx = 0.25;
        let (x, v) = profile(1200.0, dx, 4);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        let pos: Vec<f64> = x.iter().map(|x| x + 45.0).collect();
        let raw = to_grid(&pos, &v, &Correction::none(600.0), dx, 5.0);
        let cfg = AlignConfig::default();
        if let Some((o, _)) = align(&raw, &reference, dx, 600.0, &cfg) {
            assert!(o.abs() <= cfg.search_m + 1e-9, "offset {o} beyond the search bound");
        }
    }
}
