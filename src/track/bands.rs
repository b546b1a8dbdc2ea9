//! EN 13848 wavelength bands, a zero-phase FFT band-pass and the mid-chord
//! versine. All take a sample step `dx_m`: in the distance domain it is the
//! grid step, on time-domain signals `speed / sample_rate` (wavelengths are
//! then speed / frequency).

use super::fft;

/// Width of each raised-cosine transition, in octaves of wavenumber, centred
/// on the nominal band edge (gain 1/2 there). Gains are exactly 1 from a
/// quarter octave inside each edge and exactly 0 from a quarter octave
/// outside, and two bands sharing an edge sum to 1 across it.
pub const TRANSITION_OCTAVES: f64 = 0.5;

/// EN 13848-1 wavelength ranges for isolated defects and standard deviations
/// (EN 13848-1:2019, wavelength ranges D1-D3; values as in
/// /work/shared/DOMAIN.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Band {
    D1,
    D2,
    /// D3 for longitudinal level.
    D3Vertical,
    /// D3 for alignment.
    D3Lateral,
}

impl Band {
    /// `(shortest, longest)` wavelength in m.
    pub fn wavelengths(self) -> (f64, f64) {
        match self {
            Band::D1 => (3.0, 25.0),
            Band::D2 => (25.0, 70.0),
            Band::D3Vertical => (70.0, 150.0),
            Band::D3Lateral => (70.0, 200.0),
        }
    }
}

/// `2^(TRANSITION_OCTAVES / 2)`: a transition spans wavenumbers from its
/// edge over this to its edge times this.
const HALF_TRANSITION: f64 = 1.189_207_115_002_721;

/// Gain of the band-pass at wavenumber `f` (1/m). `f_lo` = 0 means no
/// high-pass, `f_hi` = infinity no low-pass.
fn band_gain(f: f64, f_lo: f64, f_hi: f64) -> f64 {
    let step = |f: f64, edge: f64| {
        // 0 below the transition, 1 above, raised cosine in log2(f) between.
        // Most bins of a long signal lie outside both transitions, where the
        // clamp gives exactly 0 or 1 (cos 0 = 1 and cos pi = -1 exactly): they
        // skip log2 and cos, which were most of the filter's time. The margin
        // keeps every bin that rounding in log2 could put inside on the exact
        // path, so the gains are the same bits as without the shortcut.
        let r = f / edge;
        if r <= (1.0 - 1e-9) / HALF_TRANSITION {
            return 0.0;
        }
        if r >= (1.0 + 1e-9) * HALF_TRANSITION {
            return 1.0;
        }
        let t = (r.log2() / TRANSITION_OCTAVES + 0.5).clamp(0.0, 1.0);
        0.5 - 0.5 * (std::f64::consts::PI * t).cos()
    };
    let high_pass = if f_lo > 0.0 {
        if f > 0.0 {
            step(f, f_lo)
        } else {
            0.0
        }
    } else {
        1.0
    };
    let low_pass = if f_hi.is_finite() {
        if f > 0.0 {
            1.0 - step(f, f_hi)
        } else {
            1.0
        }
    } else {
        1.0
    };
    high_pass * low_pass
}

/// Sample `i` (any integer) of the signal extended by point reflection about
/// each end, `x[-i] = 2 x[0] - x[i]` (as MATLAB's `filtfilt` extends), which
/// keeps value and slope continuous at the ends; beyond one signal length
/// the extension holds its last value.
fn odd_extension(signal: &[f64], i: i64) -> f64 {
    let n = signal.len() as i64;
    if i < 0 {
        let r = (-i).min(n - 1) as usize;
        2.0 * signal[0] - signal[r]
    } else if i >= n {
        let r = (2 * (n - 1) - i).max(0) as usize;
        2.0 * signal[n as usize - 1] - signal[r]
    } else {
        signal[i as usize]
    }
}

/// Zero-phase band-pass keeping wavelengths between `lo_wavelength_m` and
/// `hi_wavelength_m` (gain 1/2 at each, transitions [`TRANSITION_OCTAVES`]
/// wide). Done in the FFT domain on the signal extended at both ends by
/// point reflection (at least eight longest wavelengths, or the whole signal
/// when `hi_wavelength_m` is infinite) and padded to a power of two. End
/// effects (the extension forces the output to zero at the end samples)
/// fade to below 1 % of an in-band sine within four longest wavelengths.
/// `hi_wavelength_m = f64::INFINITY` gives a low-pass, `lo_wavelength_m = 0`
/// a high-pass.
///
/// # Panics
/// If `dx_m` is not positive and finite, or a wavelength is negative or NaN.
pub fn band_pass(signal: &[f64], dx_m: f64, lo_wavelength_m: f64, hi_wavelength_m: f64) -> Vec<f64> {
    assert!(
        dx_m > 0.0 && dx_m.is_finite(),
        "band_pass: dx_m = {dx_m} must be positive"
    );
    assert!(
        lo_wavelength_m >= 0.0 && hi_wavelength_m >= 0.0,
        "band_pass: wavelengths {lo_wavelength_m}, {hi_wavelength_m} must be non-negative"
    );
    let n = signal.len();
    if n == 0 {
        return Vec::new();
    }
    let f_hi = if lo_wavelength_m > 0.0 {
        1.0 / lo_wavelength_m
    } else {
        f64::INFINITY
    };
    let f_lo = if hi_wavelength_m.is_finite() {
        1.0 / hi_wavelength_m
    } else {
        0.0
    };
    let pad = if hi_wavelength_m.is_finite() {
        (8.0 * hi_wavelength_m * 2f64.powf(TRANSITION_OCTAVES / 2.0) / dx_m).ceil() as usize
    } else {
        n
    };
    // A power of two: rustfft's fastest lengths, and the grid the filter has
    // always been sampled on.
    let m = (n + 2 * pad).next_power_of_two();
    let left = (m - n) / 2;
    let mut buf: Vec<f64> = (0..m).map(|j| odd_extension(signal, j as i64 - left as i64)).collect();
    let (forward, inverse) = (fft::real_forward(m), fft::real_inverse(m));
    let mut spectrum = forward.make_output_vec();
    let mut scratch = forward.make_scratch_vec();
    scratch.resize(scratch.len().max(inverse.get_scratch_len()), fft::Complex64::default());
    forward
        .process_with_scratch(&mut buf, &mut spectrum, &mut scratch)
        .expect("buffers sized by the plan");
    let df = 1.0 / (m as f64 * dx_m);
    for (k, v) in spectrum.iter_mut().enumerate() {
        *v *= band_gain(k as f64 * df, f_lo, f_hi) / m as f64;
    }
    // A real signal's DC and Nyquist bins are real; zero whatever rounding
    // left in their imaginary parts, as the inverse requires.
    spectrum[0].im = 0.0;
    spectrum[m / 2].im = 0.0;
    inverse
        .process_with_scratch(&mut spectrum, &mut buf, &mut scratch)
        .expect("buffers sized by the plan, real DC and Nyquist");
    buf.truncate(left + n);
    buf.drain(..left);
    buf
}

/// The signal restricted to an EN 13848 band (see [`band_pass`]).
pub fn en_band(signal: &[f64], dx_m: f64, band: Band) -> Vec<f64> {
    let (lo, hi) = band.wavelengths();
    band_pass(signal, dx_m, lo, hi)
}

/// Mid-chord offset (versine) over a chord of `chord_m`:
/// `v(x) = z(x) - (z(x - chord/2) + z(x + chord/2)) / 2`, the quantity a
/// three-point inspection car measures (thesis 2.2.1). The half chord is
/// rounded to whole samples; samples whose chord leaves the signal are NaN.
pub fn versine(signal: &[f64], dx_m: f64, chord_m: f64) -> Vec<f64> {
    let n = signal.len();
    let h = (0.5 * chord_m / dx_m).round();
    if !(h.is_finite() && h >= 0.0) {
        return vec![f64::NAN; n];
    }
    let h = h as usize;
    (0..n)
        .map(|i| {
            if i >= h && i + h < n {
                signal[i] - 0.5 * (signal[i - h] + signal[i + h])
            } else {
                f64::NAN
            }
        })
        .collect()
}

/// Gain of [`versine`] on a sine of `wavelength_m`: `1 - cos(pi chord / wavelength)`
/// (2 at wavelength = chord, 0 at chord / 2, zero phase).
pub fn versine_gain(wavelength_m: f64, chord_m: f64) -> f64 {
    1.0 - (std::f64::consts::PI * chord_m / wavelength_m).cos()
}

#[cfg(test)]
mod tests;
