//! Welch PSD estimate in the module's convention (one-sided, mm^2/(rad/m)
//! against Omega in rad/m when the signal is in mm and `dx_m` in m), so that
//! estimates compare directly with [`crate::track::Spectrum::psd`].

use std::f64::consts::PI;

use super::fft;

/// Welch estimate with a periodic Hann window, 50 % overlap and each
/// segment's mean removed. Returns `(omega, psd)` for bins 0..=segment_len/2,
/// with omega_k = 2 pi k / (segment_len dx_m). A `segment_len` longer than the
/// signal is cut to the signal's length; fewer than 2 samples give empty
/// vectors. Any segment length works (rustfft plans mixed radices and
/// Rader or Bluestein for large prime factors).
///
/// Scaling: PSD_k = c |X_k|^2 dx / (2 pi sum w^2), c = 2 except at DC and
/// Nyquist, so the sum of PSD_k dOmega is the mean square of the windowed data.
pub fn welch_psd(signal: &[f64], dx_m: f64, segment_len: usize) -> (Vec<f64>, Vec<f64>) {
    let l = segment_len.min(signal.len());
    if l < 2 || !(dx_m > 0.0 && dx_m.is_finite()) {
        return (Vec::new(), Vec::new());
    }
    let window: Vec<f64> = (0..l)
        .map(|i| 0.5 - 0.5 * (2.0 * PI * i as f64 / l as f64).cos())
        .collect();
    let w2: f64 = window.iter().map(|w| w * w).sum();
    let hop = (l / 2).max(1);
    let bins = l / 2 + 1;
    let mut acc = vec![0.0; bins];
    let plan = fft::real_forward(l);
    let mut buf = vec![0.0; l];
    let mut spectrum = plan.make_output_vec();
    let mut scratch = plan.make_scratch_vec();
    let mut segments = 0usize;
    let mut start = 0;
    while start + l <= signal.len() {
        let seg = &signal[start..start + l];
        let mean = seg.iter().sum::<f64>() / l as f64;
        for ((b, x), w) in buf.iter_mut().zip(seg).zip(&window) {
            *b = (x - mean) * w;
        }
        plan.process_with_scratch(&mut buf, &mut spectrum, &mut scratch)
            .expect("buffers sized by the plan");
        for (a, s) in acc.iter_mut().zip(&spectrum) {
            *a += s.norm_sqr();
        }
        segments += 1;
        start += hop;
    }
    let base = dx_m / (2.0 * PI * w2 * segments as f64);
    let psd = acc
        .iter()
        .enumerate()
        .map(|(k, a)| {
            let one_sided = if k == 0 || (l.is_multiple_of(2) && k == l / 2) {
                1.0
            } else {
                2.0
            };
            one_sided * base * a
        })
        .collect();
    let omega = (0..bins).map(|k| 2.0 * PI * k as f64 / (l as f64 * dx_m)).collect();
    (omega, psd)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::{synthesize, Param, Spectrum, SynthConfig};

    /// Sum of the estimate over the bins of an octave against the analytic
    /// integral over exactly those bins' extent.
    fn octave_check(sp: Spectrum, param: Param, z: &[f64], dx: f64) {
        let seg = 4096; // 1024 m
        let (om, psd) = welch_psd(z, dx, seg);
        let d_om = om[1] - om[0];
        // Octaves of bins 10-19 (102-54 m) up to 320-639 (3.2-1.6 m), away
        // from the synthesis cut-offs at 200 m and 1 m.
        for i in 0..6 {
            let k0 = 10usize << i;
            let est: f64 = psd[k0..2 * k0].iter().sum::<f64>() * d_om;
            let (om_a, om_b) = ((k0 as f64 - 0.5) * d_om, (2 * k0) as f64 * d_om - 0.5 * d_om);
            let want = sp.variance(param, 2.0 * PI / om_b, 2.0 * PI / om_a);
            let rel = est / want - 1.0;
            assert!(
                rel.abs() < 0.2,
                "{sp} {param:?} octave from bin {k0}: {est} vs {want} ({rel:+.3})"
            );
        }
    }

    #[test]
    fn welch_matches_analytic_psd_per_octave() {
        let dx = 0.25;
        for sp in Spectrum::ALL {
            let t = synthesize(&SynthConfig::new(sp, 20_000.0, 21)).expect("valid");
            let n = t.len();
            let p: Vec<f64> = (0..n).map(|i| 0.5 * (t.vert_left[i] + t.vert_right[i])).collect();
            let a: Vec<f64> = (0..n).map(|i| 0.5 * (t.lat_left[i] + t.lat_right[i])).collect();
            let c: Vec<f64> = (0..n).map(|i| t.vert_left[i] - t.vert_right[i]).collect();
            let g: Vec<f64> = (0..n).map(|i| t.lat_left[i] - t.lat_right[i]).collect();
            for (param, z) in Param::ALL.into_iter().zip([p, a, c, g]) {
                octave_check(sp, param, &z, dx);
            }
        }
    }

    /// White noise of variance s^2 at step dx has the flat one-sided PSD
    /// s^2 dx / pi in rad/m (its band is 0..pi/dx).
    #[test]
    fn white_noise_level_and_odd_segment_length() {
        let dx = 0.5;
        let mut r = crate::rng::Rng::new(8);
        let x: Vec<f64> = (0..200_000).map(|_| 2.0 * r.normal()).collect();
        let expect = 4.0 * dx / PI;
        for seg in [1024usize, 1000, 777] {
            let (om, psd) = welch_psd(&x, dx, seg);
            assert_eq!(om.len(), seg / 2 + 1);
            assert!((om[seg / 2] - 2.0 * PI * (seg / 2) as f64 / (seg as f64 * dx)).abs() < 1e-12);
            let inner = &psd[5..seg / 2 - 5];
            let mean = inner.iter().sum::<f64>() / inner.len() as f64;
            assert!((mean / expect - 1.0).abs() < 0.02, "seg {seg}: {mean} vs {expect}");
        }
        assert_eq!(welch_psd(&[1.0], dx, 16), (Vec::new(), Vec::new()));
    }

    #[test]
    fn sine_power_lands_in_its_bin() {
        let dx = 0.25;
        let l = 1024;
        // 32 cycles per segment: exactly on bin 32.
        let wl = l as f64 * dx / 32.0;
        let x: Vec<f64> = (0..l * 8)
            .map(|i| 3.0 * (2.0 * PI * i as f64 * dx / wl).cos())
            .collect();
        let (om, psd) = welch_psd(&x, dx, l);
        let d_om = om[1] - om[0];
        let total: f64 = psd[28..37].iter().sum::<f64>() * d_om;
        assert!((total - 4.5).abs() < 0.01 * 4.5, "power {total} vs 4.5");
        assert!((om[32] - 2.0 * PI / wl).abs() < 1e-12);
    }
}
