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
