//! Random track synthesis from a spectrum: random-phase harmonic sum
//! z(x) = sum_k sqrt(2 P_k) cos(Omega_k x + phi_k), evaluated by inverse FFT.
//!
//! The harmonics sit on the DFT grid Omega_k = k dOmega, and P_k is the
//! integral of the PSD over the bin [Omega_k - dOmega/2, Omega_k + dOmega/2]
//! clipped to the wavelength band (rather than S(Omega_k) dOmega, which the
//! steep low end of the spectra would bias on short tracks). The DFT period
//! is the track itself (N = length / dx + 1 samples, any N: rustfft plans
//! mixed radices, and Rader or Bluestein for large prime factors), so each track's mean square equals the band integral
//! of the PSD exactly; only when the track is shorter than two longest
//! wavelengths is the period longer and the track a part of it. (A track
//! that is its own period also joins smoothly end to start.)

use std::collections::BTreeMap;
use std::f64::consts::PI;

use super::fft::{self, Complex64};
use super::spectrum::{gauss_legendre, Param, Spectrum};
use serde::{Deserialize, Serialize};

use super::TrackError;
use crate::data::Track;
use crate::rng::Rng;

/// Largest FFT length synthesis accepts (2^27 samples, e.g. 33,000 km at
/// 0.25 m), to fail clearly instead of exhausting memory.
pub const MAX_SYNTH_SAMPLES: usize = 1 << 27;

/// What to synthesise. Wavelengths bound the harmonics included. In
/// scenario files `dx_m` and the wavelengths may be left out (defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SynthConfig {
    pub spectrum: Spectrum,
    /// Track length, m; samples at 0, dx, ... up to `length_m` (inclusive
    /// when it is a multiple of `dx_m`).
    pub length_m: f64,
    /// Grid step, m (default 0.25).
    #[serde(default = "default_dx")]
    pub dx_m: f64,
    pub seed: u64,
    /// Shortest wavelength, m (default 1); must exceed 2 `dx_m`.
    #[serde(default = "default_wavelength_min")]
    pub wavelength_min_m: f64,
    /// Longest wavelength, m (default 200).
    #[serde(default = "default_wavelength_max")]
    pub wavelength_max_m: f64,
}

fn default_dx() -> f64 {
    0.25
}

fn default_wavelength_min() -> f64 {
    1.0
}

fn default_wavelength_max() -> f64 {
    200.0
}

impl SynthConfig {
    /// The defaults: dx 0.25 m, wavelengths 1-200 m.
    pub fn new(spectrum: Spectrum, length_m: f64, seed: u64) -> Self {
        SynthConfig {
            spectrum,
            length_m,
            dx_m: default_dx(),
            seed,
            wavelength_min_m: default_wavelength_min(),
            wavelength_max_m: default_wavelength_max(),
        }
    }

    fn validate(&self) -> Result<(), TrackError> {
        let bad = |name, value, requirement: &str| {
            Err(TrackError::InvalidParameter {
                name,
                value,
                requirement: requirement.to_string(),
            })
        };
        if !(self.length_m > 0.0 && self.length_m.is_finite()) {
            return bad("length_m", self.length_m, "must be positive and finite");
        }
        if !(self.dx_m > 0.0 && self.dx_m.is_finite()) {
            return bad("dx_m", self.dx_m, "must be positive and finite");
        }
        if self.dx_m > self.length_m {
            return bad("dx_m", self.dx_m, "must not exceed length_m");
        }
        if !(self.wavelength_min_m > 2.0 * self.dx_m && self.wavelength_min_m.is_finite()) {
            return bad(
                "wavelength_min_m",
                self.wavelength_min_m,
                &format!("must exceed 2 dx_m = {} m (Nyquist) and be finite", 2.0 * self.dx_m),
            );
        }
        if !(self.wavelength_max_m > self.wavelength_min_m && self.wavelength_max_m.is_finite()) {
            return bad(
                "wavelength_max_m",
                self.wavelength_max_m,
                &format!(
                    "must exceed wavelength_min_m = {} m and be finite",
                    self.wavelength_min_m
                ),
            );
        }
        Ok(())
    }
}

/// A random track whose four parameters follow `cfg.spectrum`, independent of
/// one another (sub-streams 0-3 of the seed: profile, alignment, cross level,
/// gauge), assembled per DESIGN.md: vert = p +/- c/2, lat = a +/- g/2.
pub fn synthesize(cfg: &SynthConfig) -> Result<Track, TrackError> {
    cfg.validate()?;
    let n = (cfg.length_m / cfg.dx_m + 1e-9).floor() as usize + 1;
    // The FFT period covers the track and at least two longest wavelengths,
    // so the lowest harmonics are resolved on short tracks too.
    let min_period = (2.0 * cfg.wavelength_max_m / cfg.dx_m).ceil();
    if min_period > MAX_SYNTH_SAMPLES as f64 || n > MAX_SYNTH_SAMPLES {
        return Err(TrackError::TooManySamples {
            samples: n.max(min_period as usize),
            max: MAX_SYNTH_SAMPLES,
        });
    }
    let m = n.max(min_period as usize);
    let d_omega = 2.0 * PI / (m as f64 * cfg.dx_m);
    let (om_lo, om_hi) = (2.0 * PI / cfg.wavelength_max_m, 2.0 * PI / cfg.wavelength_min_m);
    // Bins [k - 1/2, k + 1/2] dOmega that overlap the band; DC left out and
    // k < m / 2, so no bin is its own mirror (om_hi < pi / dx keeps the band
    // below Nyquist).
    let k_lo = ((om_lo / d_omega - 0.5).floor() as usize + 1).max(1);
    let k_hi = (((om_hi / d_omega + 0.5).ceil() as usize).saturating_sub(1)).min((m - 1) / 2);
    let mut half_spectra: Vec<Vec<Complex64>> = Vec::with_capacity(4);
    for (index, param) in Param::ALL.into_iter().enumerate() {
        let mut rng = Rng::derive(cfg.seed, index as u64);
        let coeffs = (k_lo..=k_hi)
            .map(|k| {
                let phase = 2.0 * PI * rng.uniform();
                let a = (k as f64 - 0.5) * d_omega;
                let b = (k as f64 + 0.5) * d_omega;
                let (a, b) = (a.max(om_lo), b.min(om_hi));
                let power = if b > a {
                    gauss_legendre(a, b, |om| cfg.spectrum.psd(param, om))
                } else {
                    0.0
                };
                Complex64::from_polar((2.0 * power).sqrt(), phase)
            })
            .collect();
        half_spectra.push(coeffs);
    }
    let p = &half_spectra[0];
    let a = &half_spectra[1];
    let c = &half_spectra[2];
    let g = &half_spectra[3];
    let (profile, cross_level) = two_real_syntheses(p, c, k_lo, m, n);
    let (alignment, gauge) = two_real_syntheses(a, g, k_lo, m, n);

    let combine = |mean: &[f64], diff: &[f64], sign: f64| -> Vec<f64> {
        mean.iter().zip(diff).map(|(mv, dv)| mv + sign * 0.5 * dv).collect()
    };
    let mut meta = BTreeMap::new();
    meta.insert("spectrum".to_string(), cfg.spectrum.to_string());
    meta.insert("seed".to_string(), cfg.seed.to_string());
    meta.insert("length_m".to_string(), cfg.length_m.to_string());
    meta.insert("dx_m".to_string(), cfg.dx_m.to_string());
    meta.insert("wavelength_min_m".to_string(), cfg.wavelength_min_m.to_string());
    meta.insert("wavelength_max_m".to_string(), cfg.wavelength_max_m.to_string());
    meta.insert(
        "synthesis".to_string(),
        "random-phase harmonic sum, FFT grid, bin-integrated PSD".to_string(),
    );
    Ok(Track {
        x0: 0.0,
        dx: cfg.dx_m,
        lat_left: combine(&alignment, &gauge, 1.0),
        lat_right: combine(&alignment, &gauge, -1.0),
        vert_left: combine(&profile, &cross_level, 1.0),
        vert_right: combine(&profile, &cross_level, -1.0),
        curvature: Vec::new(),
        cant_mm: Vec::new(),
        meta,
    })
}

/// Two real sums z_j = Re sum_k Y_k e^{i 2 pi k j / m} (k from `k0`) by one
/// complex inverse DFT: the Hermitian halves H1, H2 of Y1, Y2 (H_k = Y_k / 2,
/// H_{m-k} = conj(Y_k) / 2) have real inverse transforms, so the inverse
/// transform of H1 + i H2 is z1 + i z2.
fn two_real_syntheses(y1: &[Complex64], y2: &[Complex64], k0: usize, m: usize, n: usize) -> (Vec<f64>, Vec<f64>) {
    let i = Complex64::i();
    let mut w = vec![Complex64::default(); m];
    for (offset, (a, b)) in y1.iter().zip(y2).enumerate() {
        let k = k0 + offset;
        w[k] = 0.5 * (a + i * b);
        w[m - k] = 0.5 * (a.conj() + i * b.conj());
    }
    fft::complex_inverse(m).process(&mut w);
    (
        w[..n].iter().map(|v| v.re).collect(),
        w[..n].iter().map(|v| v.im).collect(),
    )
}

#[cfg(test)]
mod tests;
