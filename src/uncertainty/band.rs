//! The band of interest: where the input spectra hold their power
//! (thesis Figures 4.2-4.3 found 0.9-1.85 Hz lateral and 1.35-1.80 Hz vertical).
//!
//! Rule: each signal's Welch power spectrum (Hann window, 50 % overlap, mean
//! removed, DC bin dropped) is normalised to unit total power so that lateral
//! and vertical channels count equally whatever their scale; the normalised
//! spectra are summed; the band is the central `share` of the summed power,
//! i.e. from the `(1 - share) / 2` to the `(1 + share) / 2` quantile of the
//! cumulative spectrum, interpolated linearly inside a bin.
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use faer::c64;

use super::UncertaintyError;

/// Shortest Welch segment worth using; shorter signals use their own length.
const MIN_SEGMENT: usize = 256;

/// Band `(lo_hz, hi_hz)` holding the central `share` (0 < share <= 1) of the
/// spectral power of `signals`, all sampled at `sample_rate_hz`.
pub fn dominant_band(signals: &[&[f64]], sample_rate_hz: f64, share: f64) -> Result<(f64, f64), UncertaintyError> {
    if !(share > 0.0 && share <= 1.0) {
        return Err(UncertaintyError::InvalidShare(share));
    }
    if !(sample_rate_hz.is_finite() && sample_rate_hz > 0.0) {
        return Err(UncertaintyError::InvalidSampleRate(sample_rate_hz));
    }
    let shortest = signals.iter().map(|s| s.len()).min().unwrap_or(0);
    if shortest < 8 {
        return Err(UncertaintyError::SignalTooShort(shortest));
    }
    if signals.iter().flat_map(|s| s.iter()).any(|x| !x.is_finite()) {
        return Err(UncertaintyError::NonFiniteSignal);
    }
    // About 8 overlapping segments on long records: finer bins than that make
    // the estimate noisy, coarser ones blur a 1 Hz band.
    let seg = prev_pow2((shortest / 4).max(MIN_SEGMENT.min(shortest)));
    let bins = seg / 2;
    let mut total = vec![0.0; bins];
    let mut any_power = false;
    for s in signals {
        let p = welch(s, seg);
        let sum: f64 = p.iter().sum();
        if sum > 0.0 {
            any_power = true;
            for (t, x) in total.iter_mut().zip(&p) {
                *t += x / sum;
            }
        }
    }
    if !any_power {
        return Err(UncertaintyError::NoSignalPower);
    }
    // Bin k (1-based over total) is centred at k * df and spans +-df/2.
    let df = sample_rate_hz / seg as f64;
    let sum: f64 = total.iter().sum();
    let quantile = |q: f64| -> f64 {
        let target = q * sum;
        let mut acc = 0.0;
        for (i, &p) in total.iter().enumerate() {
            if acc + p >= target && p > 0.0 {
                let frac = (target - acc) / p;
                return ((i + 1) as f64 - 0.5 + frac) * df;
            }
            acc += p;
        }
        (bins as f64 + 0.5) * df
    };
    let lo = quantile(0.5 * (1.0 - share)).max(0.0);
    let hi = quantile(0.5 * (1.0 + share)).min(0.5 * sample_rate_hz);
    Ok((lo, hi))
}

fn prev_pow2(n: usize) -> usize {
    let mut p = 1;
    while p * 2 <= n {
        p *= 2;
    }
    p
}

/// Averaged Hann-windowed periodogram of `x` over bins 1..seg/2 (DC dropped;
/// absolute scaling does not matter since spectra are normalised).
fn welch(x: &[f64], seg: usize) -> Vec<f64> {
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    let window: Vec<f64> = (0..seg)
        .map(|i| {
            let t = std::f64::consts::PI * i as f64 / seg as f64;
            t.sin() * t.sin()
        })
        .collect();
    let step = (seg / 2).max(1);
    let mut acc = vec![0.0; seg / 2];
    let mut buf = vec![c64::new(0.0, 0.0); seg];
    let mut start = 0;
    while start + seg <= x.len() {
        for (i, b) in buf.iter_mut().enumerate() {
            *b = c64::new((x[start + i] - mean) * window[i], 0.0);
        }
        fft_in_place(&mut buf);
        for (k, a) in acc.iter_mut().enumerate() {
            *a += buf[k + 1].norm_sqr();
        }
        start += step;
    }
    acc
}

/// Iterative radix-2 decimation-in-time FFT; `buf.len()` must be a power of two.
fn fft_in_place(buf: &mut [c64]) {
    let n = buf.len();
    let mut j = 0;
    for i in 1..n {
        let mut bit = n >> 1;
        while j & bit != 0 {
            j ^= bit;
            bit >>= 1;
        }
        j |= bit;
        if i < j {
            buf.swap(i, j);
        }
    }
    let mut len = 2;
    while len <= n {
        let ang = -2.0 * std::f64::consts::PI / len as f64;
        for start in (0..n).step_by(len) {
            for k in 0..len / 2 {
                let t = ang * k as f64;
                let w = c64::new(t.cos(), t.sin());
                let a = buf[start + k];
                let b = buf[start + k + len / 2] * w;
                buf[start + k] = a + b;
                buf[start + k + len / 2] = a - b;
            }
        }
        len *= 2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn fft_matches_naive_dft() {
        let mut rng = Rng::new(7);
        let x: Vec<c64> = (0..64).map(|_| c64::new(rng.normal(), rng.normal())).collect();
        let mut y = x.clone();
        fft_in_place(&mut y);
        for (k, yk) in y.iter().enumerate() {
            let want: c64 = x
                .iter()
                .enumerate()
                .map(|(n, &xn)| {
                    let t = -2.0 * std::f64::consts::PI * (k * n) as f64 / 64.0;
                    xn * c64::new(t.cos(), t.sin())
                })
                .sum();
            assert!((yk - want).norm() < 1e-10);
        }
    }

    #[test]
    fn band_brackets_two_tones_and_excludes_noise_floor() {
        // Lateral-like tone at 1.0 Hz and vertical-like at 1.6 Hz, with weak
        // white noise: the central 90 % must lie around [1.0, 1.6] Hz.
        let fs = 100.0;
        let n = 60_000;
        let mut rng = Rng::new(42);
        let lat: Vec<f64> = (0..n)
            .map(|i| (2.0 * std::f64::consts::PI * 1.0 * i as f64 / fs).sin() + 0.01 * rng.normal())
            .collect();
        let vert: Vec<f64> = (0..n)
            .map(|i| 50.0 * (2.0 * std::f64::consts::PI * 1.6 * i as f64 / fs).sin() + 0.5 * rng.normal())
            .collect();
        let (lo, hi) = dominant_band(&[&lat, &vert], fs, 0.9).unwrap();
        assert!(lo > 0.9 && lo < 1.02, "lo = {lo}");
        assert!(hi > 1.58 && hi < 1.7, "hi = {hi}");
        // Each tone alone: a narrow band around it (scale of vert is 50x,
        // normalisation makes that irrelevant).
        let (lo, hi) = dominant_band(&[&vert], fs, 0.5).unwrap();
        assert!(lo > 1.55 && hi < 1.65 && lo < hi, "{lo}..{hi}");
    }

    #[test]
    fn white_noise_band_is_the_central_share_of_frequencies() {
        // Flat spectrum: the central 50 % of power is the middle half of 0..fs/2.
        let fs = 200.0;
        let mut rng = Rng::new(3);
        let x: Vec<f64> = (0..200_000).map(|_| rng.normal()).collect();
        let (lo, hi) = dominant_band(&[&x], fs, 0.5).unwrap();
        assert!((lo - 25.0).abs() < 1.5 && (hi - 75.0).abs() < 1.5, "{lo}..{hi}");
    }

    #[test]
    fn bad_inputs_are_refused() {
        let x = vec![0.0; 100];
        assert!(matches!(
            dominant_band(&[&x], 100.0, 0.9),
            Err(UncertaintyError::NoSignalPower)
        ));
        assert!(matches!(
            dominant_band(&[&x], 100.0, 1.5),
            Err(UncertaintyError::InvalidShare(_))
        ));
        assert!(matches!(
            dominant_band(&[], 100.0, 0.5),
            Err(UncertaintyError::SignalTooShort(0))
        ));
        assert!(matches!(
            dominant_band(&[&x], 0.0, 0.5),
            Err(UncertaintyError::InvalidSampleRate(_))
        ));
    }
}
