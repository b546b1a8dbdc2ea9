use super::*;
use std::f64::consts::PI;

fn sine(n: usize, dx: f64, wavelength: f64, phase: f64) -> Vec<f64> {
    (0..n)
        .map(|i| (2.0 * PI * i as f64 * dx / wavelength + phase).sin())
        .collect()
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

const ALL: [Band; 4] = [Band::D1, Band::D2, Band::D3Vertical, Band::D3Lateral];

#[test]
fn in_band_sine_passes_with_unit_gain_and_zero_phase() {
    let dx = 0.25;
    let n = 16_000; // 4 km
    for band in ALL {
        let (lo, hi) = band.wavelengths();
        for wl in [(lo * hi).sqrt(), lo * 1.25, hi / 1.25] {
            let x = sine(n, dx, wl, 0.3);
            let y = en_band(&x, dx, band);
            // Interior only (four longest wavelengths in from each end),
            // sample by sample, so gain and phase are both checked.
            let skip = (4.0 * hi / dx) as usize;
            let err = (skip..n - skip).map(|i| (y[i] - x[i]).abs()).fold(0.0, f64::max);
            assert!(err < 0.01, "{band:?} at {wl} m: max error {err}");
        }
    }
}

#[test]
fn sine_an_octave_outside_is_stopped_by_20_db() {
    let dx = 0.25;
    let n = 16_000;
    for band in ALL {
        let (lo, hi) = band.wavelengths();
        for wl in [lo / 2.0, hi * 2.0] {
            let x = sine(n, dx, wl, 1.1);
            let y = en_band(&x, dx, band);
            let skip = (4.0 * hi / dx) as usize;
            let ratio = rms(&y[skip..n - skip]) / rms(&x[skip..n - skip]);
            assert!(ratio < 0.1, "{band:?} at {wl} m: gain {ratio}");
        }
    }
}

/// The shortcut outside the transitions gives the same bits as the
/// raised cosine, including on the bins nearest the transitions.
#[test]
fn gain_outside_the_transitions_is_exactly_the_clamped_cosine() {
    assert!((HALF_TRANSITION - 2f64.powf(TRANSITION_OCTAVES / 2.0)).abs() < 1e-15);
    let full = |f: f64, edge: f64| {
        let t = ((f / edge).log2() / TRANSITION_OCTAVES + 0.5).clamp(0.0, 1.0);
        0.5 - 0.5 * (std::f64::consts::PI * t).cos()
    };
    let reference = |f: f64, lo: f64, hi: f64| {
        let hp = if f > 0.0 { full(f, lo) } else { 0.0 };
        let lp = if f > 0.0 { 1.0 - full(f, hi) } else { 1.0 };
        hp * lp
    };
    let (lo, hi) = (1.0 / 25.0, 1.0 / 3.0);
    for m in [1usize << 10, 1 << 16, 1 << 20] {
        let df = 1.0 / (m as f64 * 0.25);
        for k in 0..=m / 2 {
            let f = k as f64 * df;
            assert_eq!(
                band_gain(f, lo, hi).to_bits(),
                reference(f, lo, hi).to_bits(),
                "m {m} bin {k}"
            );
        }
    }
}

#[test]
fn gain_is_one_half_at_the_edges_and_adjacent_bands_sum_to_one() {
    for band in ALL {
        let (lo, hi) = band.wavelengths();
        let (fl, fh) = (1.0 / hi, 1.0 / lo);
        assert!((band_gain(fl, fl, fh) - 0.5).abs() < 1e-12);
        assert!((band_gain(fh, fl, fh) - 0.5).abs() < 1e-12);
    }
    // D1 + D2 equals the 3-70 m band, sample by sample.
    let dx = 0.25;
    let n = 12_000;
    let mut r = crate::rng::Rng::new(4);
    let x: Vec<f64> = (0..n).map(|_| r.normal()).collect();
    let d1 = en_band(&x, dx, Band::D1);
    let d2 = en_band(&x, dx, Band::D2);
    let both = band_pass(&x, dx, 3.0, 70.0);
    let scale = rms(&both);
    let err = (0..n).map(|i| (d1[i] + d2[i] - both[i]).abs()).fold(0.0, f64::max);
    assert!(err < 1e-3 * scale, "partition error {err} (rms {scale})");
}

/// Time-domain use: 50 m/s at 100 Hz is dx = 0.5 m; a 2.5 Hz signal is a
/// 20 m wavelength, inside D1.
#[test]
fn works_on_time_signals_through_dx() {
    let (speed, rate) = (50.0, 100.0);
    let dx = speed / rate;
    let x: Vec<f64> = (0..20_000).map(|i| (2.0 * PI * 2.5 * i as f64 / rate).sin()).collect();
    let y = en_band(&x, dx, Band::D1);
    let mid = &y[5_000..15_000];
    assert!((rms(mid) / rms(&x[5_000..15_000]) - 1.0).abs() < 0.01);
    let z = en_band(&x, dx, Band::D2);
    assert!(rms(&z[5_000..15_000]) < 0.01);
}

#[test]
fn low_pass_and_short_inputs() {
    let dx = 0.5;
    let x = sine(4000, dx, 400.0, 0.0);
    let y = band_pass(&x, dx, 10.0, f64::INFINITY);
    let err = (400..3600).map(|i| (y[i] - x[i]).abs()).fold(0.0, f64::max);
    assert!(err < 0.01, "low-pass keeps 400 m: {err}");
    assert!(band_pass(&[], dx, 3.0, 25.0).is_empty());
    let one = band_pass(&[2.0], dx, 3.0, 25.0);
    assert!(one.len() == 1 && one[0].abs() < 1e-12, "{one:?}");
}

/// The band-pass by its definition, with O(m^2) DFTs: extend, transform,
/// weight every bin k (and its mirror m - k) by the gain at its
/// wavenumber, transform back, cut out the signal.
fn naive_band_pass(x: &[f64], dx: f64, lo: f64, hi: f64) -> Vec<f64> {
    let n = x.len();
    let pad = (8.0 * hi * 2f64.powf(TRANSITION_OCTAVES / 2.0) / dx).ceil() as usize;
    let m = (n + 2 * pad).next_power_of_two();
    let left = (m - n) / 2;
    let ext: Vec<f64> = (0..m).map(|j| odd_extension(x, j as i64 - left as i64)).collect();
    let phase = |k: usize, j: usize| 2.0 * PI * ((k * j) % m) as f64 / m as f64;
    let spectrum: Vec<(f64, f64)> = (0..m)
        .map(|k| {
            let g = band_gain(k.min(m - k) as f64 / (m as f64 * dx), 1.0 / hi, 1.0 / lo);
            let (re, im) = ext.iter().enumerate().fold((0.0, 0.0), |(re, im), (j, v)| {
                (re + v * phase(k, j).cos(), im - v * phase(k, j).sin())
            });
            (g * re, g * im)
        })
        .collect();
    (left..left + n)
        .map(|j| {
            let sum: f64 = spectrum
                .iter()
                .enumerate()
                .map(|(k, (re, im))| re * phase(k, j).cos() - im * phase(k, j).sin())
                .sum();
            sum / m as f64
        })
        .collect()
}

#[test]
fn fft_band_pass_matches_the_naive_dft_definition() {
    // 200 samples of noise at 0.25 m in D1: pads to m = 4096.
    let dx = 0.25;
    let mut r = crate::rng::Rng::new(12);
    let x: Vec<f64> = (0..200).map(|_| r.normal()).collect();
    let (lo, hi) = Band::D1.wavelengths();
    let got = band_pass(&x, dx, lo, hi);
    let want = naive_band_pass(&x, dx, lo, hi);
    let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    assert!(err < 1e-10, "max difference {err}");
}

/// On a band edge the gain is exactly 1/2 (zero phase): a sine at 3 m or
/// 25 m comes out of D1 at half its amplitude, sample by sample.
#[test]
fn sine_on_a_band_edge_passes_at_half_gain() {
    let dx = 0.25;
    let n = 16_000;
    for wl in [3.0, 25.0] {
        let x = sine(n, dx, wl, 0.7);
        let y = en_band(&x, dx, Band::D1);
        let skip = (4.0 * 25.0 / dx) as usize;
        let err = (skip..n - skip).map(|i| (y[i] - 0.5 * x[i]).abs()).fold(0.0, f64::max);
        assert!(err < 0.01, "{wl} m: max error {err}");
    }
}

/// Thesis 2.2.1: the 10 m versine of a 10 m sine is twice its amplitude,
/// of a 5 m sine zero.
#[test]
fn ten_metre_versine_of_ten_and_five_metre_sines() {
    let dx = 0.25;
    let n = 4000;
    let amp = 3.0;
    let z10: Vec<f64> = sine(n, dx, 10.0, PI / 2.0).iter().map(|v| amp * v).collect();
    let v10 = versine(&z10, dx, 10.0);
    let peak = v10.iter().filter(|v| v.is_finite()).fold(0.0f64, |m, v| m.max(v.abs()));
    assert!((peak - 2.0 * amp).abs() < 1e-3, "peak {peak}");
    for i in 20..n - 20 {
        assert!((v10[i] - 2.0 * z10[i]).abs() < 1e-9);
    }
    let z5: Vec<f64> = sine(n, dx, 5.0, 0.4).iter().map(|v| amp * v).collect();
    let v5 = versine(&z5, dx, 10.0);
    assert!(v5[20..n - 20].iter().all(|v| v.abs() < 1e-9));
    assert!(v5[..20].iter().chain(&v5[n - 20..]).all(|v| v.is_nan()));
    assert!(v5[20].is_finite() && v5[n - 21].is_finite());
}

#[test]
fn versine_gain_matches_versine_of_sines() {
    let dx = 0.1;
    let n = 20_000;
    for wl in [3.0, 7.5, 10.0, 13.0, 40.0, 120.0] {
        for chord in [10.0, 20.0] {
            let z = sine(n, dx, wl, 0.0);
            let v = versine(&z, dx, chord);
            let h = (chord / (2.0 * dx)).round() as usize;
            let inner = &v[h..n - h];
            let ratio: f64 = inner.iter().zip(&z[h..n - h]).map(|(a, b)| a * b).sum::<f64>()
                / z[h..n - h].iter().map(|b| b * b).sum::<f64>();
            let g = versine_gain(wl, chord);
            assert!((ratio - g).abs() < 1e-9, "{wl} m, chord {chord}: {ratio} vs {g}");
        }
    }
    assert!((versine_gain(10.0, 10.0) - 2.0).abs() < 1e-12);
    assert!(versine_gain(5.0, 10.0).abs() < 1e-12);
}
