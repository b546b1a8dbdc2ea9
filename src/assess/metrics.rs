//! Error metrics of an estimated channel against the truth (thesis 3.4.2,
//! Tables 3.3-3.4), plus MATLAB `compare`-style fit, correlation and lag.
//!
//! Samples where either signal is not finite (masked estimates are NaN) are
//! left out of every figure, pair by pair.
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use rayon::prelude::*;
use serde::{Deserialize, Deserializer, Serialize};
use thiserror::Error;

use crate::track::bands::{en_band, Band, TRANSITION_OCTAVES};

/// Lag search range of [`metrics`]: well beyond the thesis's 4 m phase gap
/// (3.3.1) and short of a D1 wavelength pair.
pub const DEFAULT_MAX_LAG_M: f64 = 20.0;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum MetricsError {
    #[error("actual has {actual} samples but estimate has {estimate}")]
    LengthMismatch { actual: usize, estimate: usize },
    #[error("only {0} valid sample pairs, need at least 2")]
    TooFewPairs(usize),
    #[error("spatial step must be positive and finite, got {0}")]
    BadStep(f64),
}

/// Figures of one channel. Undefined ratios (flat truth, perfect estimate)
/// are NaN in memory and `null` in JSON.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Root of the mean squared error (the thesis's "MSE"), mm.
    #[serde(deserialize_with = "nullable")]
    pub rms_mm: f64,
    /// 2 x RMS (thesis 3.4.2), mm.
    #[serde(deserialize_with = "nullable")]
    pub resolution_mm: f64,
    /// max - min of the actual signal, mm.
    #[serde(deserialize_with = "nullable")]
    pub range_mm: f64,
    /// range / resolution.
    #[serde(deserialize_with = "nullable")]
    pub resolving_power: f64,
    /// 100 (1 - ||y - yhat|| / ||y - mean(y)||), as MATLAB `compare`.
    #[serde(deserialize_with = "nullable")]
    pub fit_percent: f64,
    /// Pearson correlation.
    #[serde(deserialize_with = "nullable")]
    pub correlation: f64,
    /// Shift of the estimate behind the actual, m: positive when a feature
    /// appears at a larger chainage (later) in the estimate than in the truth.
    #[serde(deserialize_with = "nullable")]
    pub lag_m: f64,
}

/// serde_json writes non-finite floats as `null`; read them back as NaN.
pub(crate) fn nullable<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// [`metrics_with_max_lag`] with [`DEFAULT_MAX_LAG_M`].
pub fn metrics(actual: &[f64], estimate: &[f64], dx_m: f64) -> Result<Metrics, MetricsError> {
    metrics_with_max_lag(actual, estimate, dx_m, DEFAULT_MAX_LAG_M)
}

/// All figures of one channel; `dx_m` is the spatial step (speed / rate for
/// time signals) and the lag is searched within +/- `max_lag_m` (a periodic
/// signal correlates every period: keep the search under half of one).
pub fn metrics_with_max_lag(
    actual: &[f64],
    estimate: &[f64],
    dx_m: f64,
    max_lag_m: f64,
) -> Result<Metrics, MetricsError> {
    if actual.len() != estimate.len() {
        return Err(MetricsError::LengthMismatch {
            actual: actual.len(),
            estimate: estimate.len(),
        });
    }
    if !(dx_m > 0.0 && dx_m.is_finite()) {
        return Err(MetricsError::BadStep(dx_m));
    }
    let pairs: Vec<(f64, f64)> = actual
        .iter()
        .zip(estimate)
        .filter(|(a, e)| a.is_finite() && e.is_finite())
        .map(|(a, e)| (*a, *e))
        .collect();
    let n = pairs.len();
    if n < 2 {
        return Err(MetricsError::TooFewPairs(n));
    }
    let nf = n as f64;
    let sse: f64 = pairs.iter().map(|(a, e)| (a - e) * (a - e)).sum();
    let rms = (sse / nf).sqrt();
    let (lo, hi) = pairs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (a, _)| {
            (lo.min(*a), hi.max(*a))
        });
    let range = hi - lo;
    let mean_a = pairs.iter().map(|p| p.0).sum::<f64>() / nf;
    let sst: f64 = pairs.iter().map(|(a, _)| (a - mean_a) * (a - mean_a)).sum();
    let fit = 100.0 * (1.0 - (sse / sst).sqrt());
    let correlation = pearson(pairs.iter().copied());
    let max_lag = ((max_lag_m.max(0.0) / dx_m).round() as usize).min(actual.len() / 2);
    let lag_m = lag_samples(actual, estimate, max_lag) * dx_m;
    Ok(Metrics {
        rms_mm: rms,
        resolution_mm: 2.0 * rms,
        range_mm: range,
        resolving_power: range / (2.0 * rms),
        fit_percent: fit,
        correlation,
        lag_m,
    })
}

/// Longest transform [`en_band_masked`] runs, points: a signal whose one
/// transform would be longer (beyond about 1,000 km on the nightly job's
/// 0.25 m grid) is band-passed in overlapping pieces, each one transform of
/// at most this length (64 MiB of samples and spectrum), so that memory
/// stays bounded however long the recording. Shorter signals take one
/// transform, as they always have.
const WHOLE_MAX_POINTS: usize = 1 << 22;

/// Each piece reaches this many of the band's longest wavelengths beyond
/// the part of it that is kept. The filter's impulse response (raised
/// cosine transitions half an octave wide) has decayed there far enough
/// that the pieces agree with one long transform to 1e-6 of the signal's
/// scale (a test checks it), far below the estimates' resolution.
const PIECE_MARGIN_WAVELENGTHS: f64 = 256.0;

/// `signal` band-filtered to `band` where it has NaN gaps: the gaps are
/// bridged linearly (held at the ends) so the filter sees no NaN, and are
/// NaN again in the result so that masked samples stay masked. A very long
/// signal is filtered in pieces (see [`WHOLE_MAX_POINTS`]).
pub fn en_band_masked(signal: &[f64], dx_m: f64, band: Band) -> Vec<f64> {
    en_band_masked_within(signal, dx_m, band, WHOLE_MAX_POINTS)
}

/// [`en_band_masked`] with transforms of at most `whole_max` points.
fn en_band_masked_within(signal: &[f64], dx_m: f64, band: Band, whole_max: usize) -> Vec<f64> {
    if !signal.iter().any(|v| v.is_finite()) {
        return vec![f64::NAN; signal.len()];
    }
    // a band-pass of zeros is zeros (the gauge of a track whose two lateral
    // rails are one profile, as the nightly job's are): skip the transform
    if signal.iter().all(|s| !s.is_finite() || *s == 0.0) {
        return signal
            .iter()
            .map(|s| if s.is_finite() { 0.0 } else { f64::NAN })
            .collect();
    }
    let mut out = band_in_pieces(signal, dx_m, band, whole_max);
    for (o, s) in out.iter_mut().zip(signal) {
        if !s.is_finite() {
            *o = f64::NAN;
        }
    }
    out
}

/// Samples `lo..hi` of `signal` (which has a finite sample) with its NaN
/// gaps bridged linearly between the finite samples either side, and held
/// at the first and last finite values beyond them: the same values
/// whichever stretch is asked for, so that pieces join.
fn bridged(signal: &[f64], lo: usize, hi: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(hi - lo);
    // the last finite sample before the one at hand
    let mut a = signal[..lo].iter().rposition(|v| v.is_finite());
    let mut k = lo;
    while k < hi {
        if signal[k].is_finite() {
            out.push(signal[k]);
            a = Some(k);
            k += 1;
            continue;
        }
        // a gap from k to the next finite sample b, which may lie beyond hi
        let b = signal[k..].iter().position(|v| v.is_finite()).map(|i| k + i);
        let end = b.map_or(hi, |b| b.min(hi));
        out.extend((k..end).map(|j| match (a, b) {
            (Some(a), Some(b)) => {
                let t = (j - a) as f64 / (b - a) as f64;
                signal[a] + t * (signal[b] - signal[a])
            }
            (None, Some(b)) => signal[b],
            (Some(a), None) => signal[a],
            (None, None) => f64::NAN,
        }));
        k = end;
    }
    out
}

/// [`en_band`] of `signal`, its gaps [`bridged`], in transforms of at most
/// `whole_max` points: one when it fits, else consecutive pieces, each
/// filtered with [`PIECE_MARGIN_WAVELENGTHS`] of the signal either side of
/// the part kept (bridged piece by piece, so that no bridged copy of the
/// whole signal is held).
fn band_in_pieces(signal: &[f64], dx_m: f64, band: Band, whole_max: usize) -> Vec<f64> {
    let n = signal.len();
    let hi = band.wavelengths().1;
    // the extension `band_pass` adds at each end
    let pad = (8.0 * hi * 2f64.powf(TRANSITION_OCTAVES / 2.0) / dx_m).ceil() as usize;
    let margin = (PIECE_MARGIN_WAVELENGTHS * hi / dx_m).ceil() as usize;
    let piece = whole_max.saturating_sub(2 * pad);
    if n <= piece || piece <= 2 * margin {
        return en_band(&bridged(signal, 0, n), dx_m, band);
    }
    let core = piece - 2 * margin;
    let mut out = Vec::with_capacity(n);
    for s in (0..n).step_by(core) {
        let e = (s + core).min(n);
        let (a, b) = (s.saturating_sub(margin), (e + margin).min(n));
        out.extend_from_slice(&en_band(&bridged(signal, a, b), dx_m, band)[s - a..e - a]);
    }
    out
}

fn pearson(pairs: impl Iterator<Item = (f64, f64)> + Clone) -> f64 {
    let (mut n, mut sa, mut se) = (0.0, 0.0, 0.0);
    for (a, e) in pairs.clone() {
        n += 1.0;
        sa += a;
        se += e;
    }
    if n < 2.0 {
        return f64::NAN;
    }
    let (ma, me) = (sa / n, se / n);
    let (mut saa, mut see, mut sae) = (0.0, 0.0, 0.0);
    for (a, e) in pairs {
        saa += (a - ma) * (a - ma);
        see += (e - me) * (e - me);
        sae += (a - ma) * (e - me);
    }
    sae / (saa * see).sqrt()
}

/// Lags [`pearson_at_lags`] takes in one sweep: four lags' three sums each
/// stay in registers.
const LAGS_AT_ONCE: usize = 4;

/// [`pearson`] of the pairs (actual[i], estimate[i + k]) (both finite) for
/// the `G` lags k = k0 .. k0 + G, in one sweep over the indices all of them
/// share: each lag's sums run in index order, as `pearson` runs them, so each
/// gets `pearson`'s bits, while the lags' independent chains of additions
/// overlap in the processor (one lag alone waits on each addition).
fn pearson_at_lags<const G: usize>(actual: &[f64], estimate: &[f64], k0: isize) -> [f64; G] {
    let n = actual.len() as isize;
    // Lag k pairs indices lo..hi of `actual` (empty when k is beyond n).
    let range = |k: isize| {
        let lo = 0.max(-k).min(n);
        (lo, n.min(n - k).max(lo))
    };
    let ranges: [(isize, isize); G] = std::array::from_fn(|g| range(k0 + g as isize));
    // The indices every lag pairs: lo_all..hi_all (possibly none).
    let lo_all = ranges.iter().map(|r| r.0).max().unwrap_or(0);
    let hi_all = ranges.iter().map(|r| r.1).min().unwrap_or(0).max(lo_all);
    let ok = |a: f64, e: f64| a.is_finite() && e.is_finite();
    let (data, shared) = ((actual, estimate, k0), (lo_all, hi_all));
    let (mut count, mut sa, mut se) = ([0.0; G], [0.0; G], [0.0; G]);
    sweep(data, &ranges, shared, |g, a, e| {
        if ok(a, e) {
            count[g] += 1.0;
            sa[g] += a;
            se[g] += e;
        }
    });
    let ma: [f64; G] = std::array::from_fn(|g| sa[g] / count[g]);
    let me: [f64; G] = std::array::from_fn(|g| se[g] / count[g]);
    let (mut saa, mut see, mut sae) = ([0.0; G], [0.0; G], [0.0; G]);
    sweep(data, &ranges, shared, |g, a, e| {
        if ok(a, e) {
            saa[g] += (a - ma[g]) * (a - ma[g]);
            see[g] += (e - me[g]) * (e - me[g]);
            sae[g] += (a - ma[g]) * (e - me[g]);
        }
    });
    std::array::from_fn(|g| {
        if count[g] < 2.0 {
            f64::NAN
        } else {
            sae[g] / (saa[g] * see[g]).sqrt()
        }
    })
}

/// Calls `each(g, actual[i], estimate[i + k0 + g])` for every index i of
/// every lag g's range `ranges[g]`, in increasing i for each g: first each
/// lag's indices below `lo_all`, then `lo_all..hi_all` (which every range
/// holds) for all lags at each index, then each lag's indices from `hi_all`.
#[inline(always)]
fn sweep<const G: usize>(
    (actual, estimate, k0): (&[f64], &[f64], isize),
    ranges: &[(isize, isize); G],
    (lo_all, hi_all): (isize, isize),
    mut each: impl FnMut(usize, f64, f64),
) {
    // A lag's own indices (fewer than G at each end, unless the signal is
    // shorter than the lags) go through a `dyn` call: inlined beside the
    // shared loop, they made the whole refit about 15 % slower.
    let alone = |each: &mut dyn FnMut(usize, f64, f64), g: usize, from: isize, to: isize| {
        for i in from..to {
            each(g, actual[i as usize], estimate[(i + k0 + g as isize) as usize]);
        }
    };
    for (g, &(lo, hi)) in ranges.iter().enumerate() {
        alone(&mut each, g, lo, lo_all.min(hi));
    }
    if hi_all > lo_all {
        // Every lag reaches hi_all, so the last one's estimate index
        // hi_all - 1 + k0 + G - 1 is in range.
        let a = &actual[lo_all as usize..hi_all as usize];
        let e = &estimate[(lo_all + k0) as usize..(hi_all + k0) as usize + G - 1];
        for (j, &x) in a.iter().enumerate() {
            let ys: &[f64; G] = e[j..j + G].try_into().expect("G values");
            for (g, &y) in ys.iter().enumerate() {
                each(g, x, y);
            }
        }
    }
    for (g, &(_, hi)) in ranges.iter().enumerate() {
        alone(&mut each, g, hi_all, hi);
    }
}

/// Lag in samples (fractional) maximising the correlation of `actual[i]`
/// with `estimate[i + k]` over |k| <= `max_lag`, refined by a parabola
/// through the peak and its neighbours; NaN when no lag correlates.
fn lag_samples(actual: &[f64], estimate: &[f64], max_lag: usize) -> f64 {
    let m = max_lag as isize;
    // The lags are independent: four at a time, and those fours in parallel.
    let quads = (2 * max_lag + 1).div_ceil(LAGS_AT_ONCE) as isize;
    let r: Vec<f64> = (0..quads)
        .into_par_iter()
        .flat_map_iter(|q| {
            let k0 = q * LAGS_AT_ONCE as isize - m;
            let left = (m + 1 - k0).min(LAGS_AT_ONCE as isize) as usize;
            if left == LAGS_AT_ONCE {
                pearson_at_lags::<LAGS_AT_ONCE>(actual, estimate, k0).to_vec()
            } else {
                (0..left as isize)
                    .map(|g| pearson_at_lags::<1>(actual, estimate, k0 + g)[0])
                    .collect()
            }
        })
        .collect();
    let best = r
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .max_by(|a, b| a.1.total_cmp(b.1));
    let Some((j, &peak)) = best else {
        return f64::NAN;
    };
    let mut shift = 0.0;
    if j > 0 && j + 1 < r.len() && r[j - 1].is_finite() && r[j + 1].is_finite() {
        let den = r[j - 1] - 2.0 * peak + r[j + 1];
        if den < 0.0 {
            shift = (0.5 * (r[j - 1] - r[j + 1]) / den).clamp(-0.5, 0.5);
        }
    }
    j as f64 - m as f64 + shift
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use std::f64::consts::TAU;

    /// Lags taken four at a time give each lag's own `pearson` bits: on
    /// signals with masked (NaN) stretches, lags reaching past either end,
    /// signals shorter than the lags, and a lone lag.
    #[test]
    fn lags_swept_together_give_each_lags_own_correlation() {
        let mut rng = Rng::new(5);
        for n in [0usize, 1, 3, 7, 200, 1001] {
            let mut a: Vec<f64> = (0..n).map(|_| rng.normal() + 3.0).collect();
            let mut e: Vec<f64> = a.iter().map(|v| 0.7 * v + rng.normal()).collect();
            if n > 100 {
                a[40..55].fill(f64::NAN);
                e[60..62].fill(f64::NAN);
                e[n - 1] = f64::INFINITY;
            }
            let one = |k: isize| {
                let ni = n as isize;
                pearson(
                    (0.max(-k)..ni.min(ni - k))
                        .map(|i| (a[i as usize], e[(i + k) as usize]))
                        .filter(|(x, y)| x.is_finite() && y.is_finite()),
                )
            };
            for k0 in [-(n as isize) - 6, -30, -3, -1, 0, 2, n as isize - 2, n as isize + 1] {
                let four = pearson_at_lags::<4>(&a, &e, k0);
                for (g, got) in four.iter().enumerate() {
                    let k = k0 + g as isize;
                    assert_eq!(got.to_bits(), one(k).to_bits(), "n {n}, lag {k}: {got} vs {}", one(k));
                }
                assert_eq!(pearson_at_lags::<1>(&a, &e, k0)[0].to_bits(), one(k0).to_bits());
            }
        }
    }

    #[test]
    fn masked_band_pass_of_zeros_is_what_the_transform_gives() {
        let mut zeros = vec![0.0; 3000];
        zeros[100..140].fill(f64::NAN);
        let skipped = en_band_masked(&zeros, 0.25, Band::D1);
        let transformed = en_band(&vec![0.0; 3000], 0.25, Band::D1);
        for (i, (s, t)) in skipped.iter().zip(&transformed).enumerate() {
            if (100..140).contains(&i) {
                assert!(s.is_nan());
            } else {
                assert_eq!(s, t, "sample {i}");
            }
        }
        // one non-zero value takes the transform
        zeros[2000] = 1e-3;
        assert!(en_band_masked(&zeros, 0.25, Band::D1)[1990..2010]
            .iter()
            .any(|v| *v != 0.0));
    }

    /// Gaps are bridged as by a walk over consecutive finite samples (the
    /// reference below), whichever stretch is asked for: pieces join.
    #[test]
    fn bridging_a_stretch_gives_the_whole_signals_values() {
        let mut rng = Rng::new(23);
        let mut s: Vec<f64> = (0..500).map(|_| rng.normal()).collect();
        for (a, b) in [(0, 7), (40, 41), (100, 180), (300, 301), (470, 500)] {
            s[a..b].fill(f64::NAN);
        }
        let finite: Vec<usize> = (0..s.len()).filter(|&i| s[i].is_finite()).collect();
        let (first, last) = (finite[0], *finite.last().unwrap());
        let mut want = s.clone();
        want[..first].fill(s[first]);
        want[last..].fill(s[last]);
        for w in finite.windows(2) {
            for (k, v) in want.iter_mut().enumerate().take(w[1]).skip(w[0] + 1) {
                let t = (k - w[0]) as f64 / (w[1] - w[0]) as f64;
                *v = s[w[0]] + t * (s[w[1]] - s[w[0]]);
            }
        }
        for (lo, hi) in [
            (0, 500),
            (0, 3),
            (5, 120),
            (120, 150),
            (150, 480),
            (490, 500),
            (250, 250),
        ] {
            let got = bridged(&s, lo, hi);
            assert_eq!(got.len(), hi - lo);
            for (k, g) in (lo..hi).zip(&got) {
                assert_eq!(g.to_bits(), want[k].to_bits(), "{lo}..{hi} sample {k}");
            }
        }
    }

    /// A signal too long for one transform is filtered in pieces that agree
    /// with the one transform to 1e-6 of the signal's scale (a micrometre a
    /// millimetre; short pieces here, so that the test is cheap), masked
    /// samples kept NaN. Within 64 longest wavelengths of the signal's ends,
    /// where every transform's end effects depend on its padding (one
    /// transform pads by much more than a piece), to 1e-3.
    #[test]
    fn long_signals_are_band_passed_in_pieces_that_agree_with_one_transform() {
        let mut rng = Rng::new(17);
        let n = 300_000;
        let mut s: Vec<f64> = Vec::with_capacity(n);
        let mut walk = 0.0;
        for _ in 0..n {
            walk = 0.995 * walk + rng.normal();
            s.push(walk);
        }
        s[123_000..123_400].fill(f64::NAN);
        s[5] = f64::NAN;
        // pieces of 2^16 points: 25 of them; 2^18 for D2's longer margin: 3
        for (band, most) in [(Band::D1, 1 << 16), (Band::D2, 1 << 18)] {
            let whole = en_band_masked_within(&s, 0.25, band, usize::MAX);
            let pieces = en_band_masked_within(&s, 0.25, band, most);
            let scale = whole
                .iter()
                .filter(|v| v.is_finite())
                .fold(0.0f64, |m, v| m.max(v.abs()));
            assert_eq!(whole.len(), pieces.len());
            let ends = (64.0 * band.wavelengths().1 / 0.25) as usize;
            for (i, (w, p)) in whole.iter().zip(&pieces).enumerate() {
                assert_eq!(w.is_nan(), p.is_nan(), "{band:?} sample {i}");
                let tolerance = if i < ends || i + ends >= n { 1e-3 } else { 1e-6 };
                if w.is_finite() {
                    assert!((w - p).abs() <= tolerance * scale, "{band:?} sample {i}: {w} vs {p}");
                }
            }
        }
        // a signal that fits takes the one transform: the same bits
        let short = &s[..50_000];
        let one = en_band(&bridged(short, 0, short.len()), 0.25, Band::D1);
        assert!(en_band_masked(short, 0.25, Band::D1)
            .iter()
            .zip(&one)
            .all(|(a, b)| a.to_bits() == b.to_bits() || a.is_nan()));
    }

    #[test]
    fn rms_of_known_errors() {
        // error alternates +/-0.7 mm: RMS 0.7 exactly, resolution 1.4
        let actual: Vec<f64> = (0..400).map(|i| (i as f64 * 0.1).sin() * 9.0).collect();
        let est: Vec<f64> = actual
            .iter()
            .enumerate()
            .map(|(i, a)| a + if i % 2 == 0 { 0.7 } else { -0.7 })
            .collect();
        let m = metrics(&actual, &est, 0.25).unwrap();
        assert!((m.rms_mm - 0.7).abs() < 1e-12);
        assert!((m.resolution_mm - 1.4).abs() < 1e-12);
        let (lo, hi) = actual
            .iter()
            .fold((1e9f64, -1e9f64), |(l, h), v| (l.min(*v), h.max(*v)));
        assert!((m.range_mm - (hi - lo)).abs() < 1e-12);
        assert!((m.resolving_power - (hi - lo) / 1.4).abs() < 1e-9);
        // thesis Table 3.4 arithmetic: range 18 mm, resolution 1.896 -> 9.494
        let a2: Vec<f64> = vec![9.0, -9.0, 9.0, -9.0];
        let e2: Vec<f64> = vec![9.948, -9.948, 9.948, -9.948];
        let m2 = metrics(&a2, &e2, 1.0).unwrap();
        assert!((m2.resolution_mm - 1.896).abs() < 1e-9);
        assert!((m2.resolving_power - 9.494).abs() < 5e-4);
    }

    #[test]
    fn shifted_sine_gives_known_lag_fit_and_correlation() {
        let dx = 0.25;
        let wl = 20.0; // m
        let d = 3.0; // m: estimate lags by 12 samples
        let n = 8000; // 100 whole wavelengths
        let w = TAU / wl;
        let a = 6.0;
        let actual: Vec<f64> = (0..n).map(|i| a * (w * i as f64 * dx).sin()).collect();
        let est: Vec<f64> = (0..n).map(|i| a * (w * (i as f64 * dx - d)).sin()).collect();
        // a sine correlates every wavelength: search less than half of one
        let m = metrics_with_max_lag(&actual, &est, dx, 8.0).unwrap();
        // the overlaps at lags 11 and 13 differ slightly: 1e-5 m of bias
        assert!((m.lag_m - d).abs() < 1e-4, "lag {}", m.lag_m);
        let fit = 100.0 * (1.0 - 2.0 * (w * d / 2.0).sin().abs());
        assert!((m.fit_percent - fit).abs() < 1e-6, "fit {} vs {fit}", m.fit_percent);
        assert!((m.correlation - (w * d).cos()).abs() < 1e-9);
        assert!((m.rms_mm - a * (1.0 - (w * d).cos()).sqrt()).abs() < 1e-9);
        // the other way round the lag changes sign
        let back = metrics_with_max_lag(&est, &actual, dx, 8.0).unwrap();
        assert!((back.lag_m + d).abs() < 1e-4);
    }

    #[test]
    fn sub_sample_lag_of_broadband_signal() {
        // smooth random signal shifted by 2.3 samples by linear interpolation
        let mut rng = Rng::new(11);
        let raw: Vec<f64> = (0..3000).map(|_| rng.normal()).collect();
        let smooth: Vec<f64> = (0..raw.len())
            .map(|i| (i.saturating_sub(10)..(i + 10).min(raw.len())).map(|j| raw[j]).sum())
            .collect();
        let s = 2.3;
        let est: Vec<f64> = (0..smooth.len())
            .map(|i| {
                let p = i as f64 - s;
                if p < 0.0 {
                    return f64::NAN;
                }
                let k = p.floor() as usize;
                let f = p - k as f64;
                smooth[k] * (1.0 - f) + smooth[(k + 1).min(smooth.len() - 1)] * f
            })
            .collect();
        let m = metrics_with_max_lag(&smooth, &est, 0.5, 10.0).unwrap();
        assert!((m.lag_m - s * 0.5).abs() < 0.05, "lag {}", m.lag_m);
    }

    #[test]
    fn masked_pairs_are_skipped_like_removed_pairs() {
        let mut rng = Rng::new(3);
        let actual: Vec<f64> = (0..500).map(|i| (i as f64 * 0.05).sin() * 4.0).collect();
        let mut est: Vec<f64> = actual.iter().map(|a| a + 0.5 * rng.normal()).collect();
        for v in est.iter_mut().take(60) {
            *v = f64::NAN;
        }
        est[300] = f64::NAN;
        let m = metrics(&actual, &est, 0.25).unwrap();
        let keep: Vec<usize> = (0..500).filter(|&i| est[i].is_finite()).collect();
        let a: Vec<f64> = keep.iter().map(|&i| actual[i]).collect();
        let e: Vec<f64> = keep.iter().map(|&i| est[i]).collect();
        let nf = a.len() as f64;
        let rms = (a.iter().zip(&e).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / nf).sqrt();
        let mean = a.iter().sum::<f64>() / nf;
        let den = a.iter().map(|x| (x - mean).powi(2)).sum::<f64>().sqrt();
        let fit = 100.0 * (1.0 - (rms * rms * nf).sqrt() / den);
        assert!((m.rms_mm - rms).abs() < 1e-12);
        assert!((m.fit_percent - fit).abs() < 1e-9);
        assert!(m.lag_m.abs() < 0.25, "noise-only error has no lag: {}", m.lag_m);
    }

    #[test]
    fn bad_input_is_an_error_and_nan_roundtrips_as_null() {
        assert_eq!(
            metrics(&[1.0, 2.0], &[1.0], 0.25),
            Err(MetricsError::LengthMismatch { actual: 2, estimate: 1 })
        );
        assert_eq!(
            metrics(&[1.0, 2.0], &[f64::NAN, 2.0], 0.25),
            Err(MetricsError::TooFewPairs(1))
        );
        assert!(matches!(
            metrics(&[1.0, 2.0], &[1.0, 2.0], 0.0),
            Err(MetricsError::BadStep(_))
        ));
        let perfect = metrics(&[1.0, 2.0, 4.0], &[1.0, 2.0, 4.0], 1.0).unwrap();
        assert!(perfect.resolving_power.is_infinite());
        let json = serde_json::to_string(&perfect).unwrap();
        for key in [
            "rms_mm",
            "resolution_mm",
            "range_mm",
            "resolving_power",
            "fit_percent",
            "correlation",
            "lag_m",
        ] {
            assert!(json.contains(&format!("\"{key}\"")), "{json}");
        }
        let back: Metrics = serde_json::from_str(&json).unwrap();
        assert!(back.resolving_power.is_nan());
        assert_eq!(back.rms_mm, 0.0);
    }

    #[test]
    fn masked_band_filter_keeps_mask_and_passes_band() {
        let dx = 0.25;
        let s: Vec<f64> = (0..3000).map(|i| (TAU * i as f64 * dx / 10.0).sin()).collect();
        let mut m = s.clone();
        for v in m.iter_mut().skip(1400).take(3) {
            *v = f64::NAN;
        }
        let f = en_band_masked(&m, dx, Band::D1);
        assert!(f[1401].is_nan());
        assert!((f[2000] - s[2000]).abs() < 0.02);
    }
}
