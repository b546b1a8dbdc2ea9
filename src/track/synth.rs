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
mod tests {
    use super::*;

    /// DESIGN.md definitions: longitudinal level, alignment, level, gauge.
    fn params_of(t: &Track) -> [Vec<f64>; 4] {
        let n = t.len();
        let mean = |a: &[f64], b: &[f64]| (0..n).map(|i| 0.5 * (a[i] + b[i])).collect();
        let diff = |a: &[f64], b: &[f64]| (0..n).map(|i| a[i] - b[i]).collect();
        [
            mean(&t.vert_left, &t.vert_right),
            mean(&t.lat_left, &t.lat_right),
            diff(&t.vert_left, &t.vert_right),
            diff(&t.lat_left, &t.lat_right),
        ]
    }

    fn mean_square(v: &[f64]) -> f64 {
        v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64
    }

    #[test]
    fn variance_matches_psd_integral_for_every_spectrum_and_parameter() {
        for sp in Spectrum::ALL {
            let cfg = SynthConfig::new(sp, 20_000.0, 11);
            let t = synthesize(&cfg).expect("valid config");
            assert_eq!(t.len(), 80_001);
            for (param, z) in Param::ALL.into_iter().zip(params_of(&t)) {
                let want = sp.variance(param, 1.0, 200.0);
                let got = mean_square(&z);
                let rel = got / want - 1.0;
                assert!(rel.abs() < 0.05, "{sp} {param:?}: {got} vs {want} ({rel:+.3})");
            }
        }
    }

    /// The bin integration keeps short tracks right too (the FFT period is
    /// then about the track length, so sampling noise stays small).
    #[test]
    fn short_track_variance_is_unbiased_on_average() {
        let sp = Spectrum::Fra4;
        let want = sp.variance(Param::VerticalProfile, 1.0, 200.0);
        let runs = 40;
        let mean: f64 = (0..runs)
            .map(|seed| {
                let t = synthesize(&SynthConfig::new(sp, 1500.0, seed)).expect("valid");
                mean_square(&params_of(&t)[0])
            })
            .sum::<f64>()
            / runs as f64;
        assert!((mean / want - 1.0).abs() < 0.05, "{mean} vs {want}");
    }

    #[test]
    fn same_seed_same_track_other_seed_differs() {
        let cfg = SynthConfig::new(Spectrum::ErriHigh, 2_000.0, 5);
        let a = synthesize(&cfg).expect("valid");
        let b = synthesize(&cfg).expect("valid");
        assert_eq!(a, b);
        let c = synthesize(&SynthConfig { seed: 6, ..cfg }).expect("valid");
        assert_eq!(c.len(), a.len());
        let differing = (0..a.len())
            .filter(|&i| a.vert_left[i] != c.vert_left[i] && a.lat_left[i] != c.lat_left[i])
            .count();
        assert!(differing > a.len() * 9 / 10, "only {differing} samples differ");
    }

    #[test]
    fn rails_are_built_from_independent_parameters() {
        let t = synthesize(&SynthConfig::new(Spectrum::Fra5, 20_000.0, 3)).expect("valid");
        let [p, a, c, g] = params_of(&t);
        let corr = |x: &[f64], y: &[f64]| {
            let xy: f64 = x.iter().zip(y).map(|(u, v)| u * v).sum();
            xy / (x.iter().map(|u| u * u).sum::<f64>() * y.iter().map(|v| v * v).sum::<f64>()).sqrt()
        };
        for (name, x, y) in [("p-c", &p, &c), ("a-g", &a, &g), ("p-a", &p, &a)] {
            let r = corr(x, y);
            assert!(r.abs() < 0.15, "{name} correlation {r}");
        }
    }

    /// Direct O(N K) sum of the method's definition, z(x) = sum_k sqrt(2 P_k)
    /// cos(Omega_k x + phi_k) with the phases of sub-stream `index`, against
    /// which the FFT path and the rail assembly are checked.
    fn naive_stream(cfg: &SynthConfig, param: Param, index: u64, n: usize, m: usize) -> Vec<f64> {
        let d_omega = 2.0 * PI / (m as f64 * cfg.dx_m);
        let (lo, hi) = (2.0 * PI / cfg.wavelength_max_m, 2.0 * PI / cfg.wavelength_min_m);
        let mut rng = Rng::derive(cfg.seed, index);
        let mut harmonics = Vec::new();
        for k in 1..m.div_ceil(2) {
            let (a, b) = ((k as f64 - 0.5) * d_omega, (k as f64 + 0.5) * d_omega);
            if b <= lo || a >= hi {
                continue;
            }
            let phase = 2.0 * PI * rng.uniform();
            let power = gauss_legendre(a.max(lo), b.min(hi), |om| cfg.spectrum.psd(param, om));
            harmonics.push((k as f64 * d_omega, (2.0 * power).sqrt(), phase));
        }
        (0..n)
            .map(|j| {
                let x = j as f64 * cfg.dx_m;
                harmonics.iter().map(|(om, amp, ph)| amp * (om * x + ph).cos()).sum()
            })
            .collect()
    }

    #[test]
    fn fft_synthesis_and_rail_assembly_match_the_direct_sum() {
        // 300 m at 0.5 m: 601 samples, period 2 x 200 m = 800 samples.
        let cfg = SynthConfig {
            dx_m: 0.5,
            wavelength_min_m: 2.0,
            ..SynthConfig::new(Spectrum::Fra3, 300.0, 77)
        };
        let t = synthesize(&cfg).expect("valid");
        let (n, m) = (t.len(), 800);
        assert_eq!(n, 601);
        let [p, a, c, g] = Param::ALL.map(|q| naive_stream(&cfg, q, q as u64, n, m));
        let scale = c.iter().fold(0.0f64, |s, v| s.max(v.abs()));
        for i in 0..n {
            let want = [
                p[i] + c[i] / 2.0,
                p[i] - c[i] / 2.0,
                a[i] + g[i] / 2.0,
                a[i] - g[i] / 2.0,
            ];
            let got = [t.vert_left[i], t.vert_right[i], t.lat_left[i], t.lat_right[i]];
            for (w, v) in want.iter().zip(got) {
                assert!((w - v).abs() < 1e-9 * scale, "sample {i}: {v} vs {w}");
            }
        }
    }

    #[test]
    fn scenario_table_deserializes_with_defaults() {
        use crate::track::serde_test::{parse, V};
        let cfg: SynthConfig = parse(&[
            ("spectrum", V::S("erri-low")),
            ("length_m", V::N(5000.0)),
            ("seed", V::U(3)),
        ])
        .expect("minimal table parses");
        assert_eq!(cfg, SynthConfig::new(Spectrum::ErriLow, 5000.0, 3));
        let bad = parse::<SynthConfig>(&[
            ("spectrum", V::S("fra9")),
            ("length_m", V::N(5000.0)),
            ("seed", V::U(3)),
        ]);
        assert!(bad.is_err());
        let typo = parse::<SynthConfig>(&[
            ("spectrum", V::S("fra1")),
            ("length_m", V::N(5000.0)),
            ("seed", V::U(3)),
            ("dx", V::N(0.5)),
        ]);
        assert!(typo.is_err(), "misspelt dx_m must not pass silently");
    }

    #[test]
    fn meta_records_the_recipe() {
        let cfg = SynthConfig::new(Spectrum::ChinaHsr, 100.0, 42);
        let t = synthesize(&cfg).expect("valid");
        assert_eq!(t.meta["spectrum"], "china-hsr");
        assert_eq!(t.meta["seed"], "42");
        assert_eq!(t.meta["length_m"], "100");
        assert_eq!(t.meta["dx_m"], "0.25");
        assert_eq!(t.meta["wavelength_min_m"], "1");
        assert_eq!(t.meta["wavelength_max_m"], "200");
        assert_eq!(t.len(), 401);
        assert!((t.x(400) - 100.0).abs() < 1e-12);
    }

    #[test]
    fn bad_inputs_are_rejected_with_the_field_named() {
        let base = SynthConfig::new(Spectrum::Fra4, 1000.0, 1);
        let cases = [
            (
                SynthConfig {
                    length_m: 0.0,
                    ..base.clone()
                },
                "length_m",
            ),
            (
                SynthConfig {
                    length_m: f64::NAN,
                    ..base.clone()
                },
                "length_m",
            ),
            (
                SynthConfig {
                    dx_m: -0.1,
                    ..base.clone()
                },
                "dx_m",
            ),
            (
                SynthConfig {
                    dx_m: 2000.0,
                    ..base.clone()
                },
                "dx_m",
            ),
            (
                SynthConfig {
                    wavelength_min_m: 0.5,
                    ..base.clone()
                },
                "wavelength_min_m",
            ),
            (
                SynthConfig {
                    wavelength_max_m: 0.9,
                    ..base.clone()
                },
                "wavelength_max_m",
            ),
            (
                SynthConfig {
                    wavelength_max_m: f64::INFINITY,
                    ..base.clone()
                },
                "wavelength_max_m",
            ),
        ];
        for (cfg, field) in cases {
            let err = synthesize(&cfg).expect_err("must be rejected");
            assert!(err.to_string().contains(field), "{err}");
        }
        let huge = SynthConfig { length_m: 1e12, ..base };
        assert!(matches!(synthesize(&huge), Err(TrackError::TooManySamples { .. })));
    }
}
