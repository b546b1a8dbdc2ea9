use super::*;
use std::collections::BTreeMap;
use std::f64::consts::{PI, TAU};

#[test]
fn names_are_the_serde_names_and_read_back() {
    for p in DefectParameter::ALL {
        assert_eq!(serde_json::to_value(p).unwrap(), p.as_str());
        assert_eq!(DefectParameter::from_name(p.as_str()), Some(p));
        assert_eq!(format!("{p}"), p.as_str());
    }
    for c in LimitClass::ALL {
        assert_eq!(serde_json::to_value(c).unwrap(), c.as_str());
        assert_eq!(LimitClass::from_name(c.as_str()), Some(c));
    }
    assert_eq!(DefectParameter::from_name("gauge"), None);
    assert_eq!(LimitClass::from_name("al"), None);
}

fn flat_track(n: usize, dx: f64, x0: f64) -> Track {
    Track {
        x0,
        dx,
        lat_left: vec![0.0; n],
        lat_right: vec![0.0; n],
        vert_left: vec![0.0; n],
        vert_right: vec![0.0; n],
        curvature: Vec::new(),
        cant_mm: Vec::new(),
        meta: BTreeMap::new(),
    }
}

/// D1 value at the centre of a raised-cosine dip (depth `depth`, length
/// `len`), by quadrature of the ideal 3-25 m band-pass impulse response.
fn ideal_d1_centre(depth: f64, len: f64) -> f64 {
    let sinc = |f: f64, u: f64| {
        if u == 0.0 {
            2.0 * f
        } else {
            (TAU * f * u).sin() / (PI * u)
        }
    };
    let n = 4000;
    let h = len / n as f64;
    (0..=n)
        .map(|k| {
            let u = -0.5 * len + k as f64 * h;
            let w = if k == 0 || k == n { 0.5 } else { 1.0 };
            let dip = -0.5 * depth * (1.0 + (TAU * u / len).cos());
            w * h * dip * (sinc(1.0 / 3.0, u) - sinc(1.0 / 25.0, u))
        })
        .sum()
}

#[test]
fn dip_found_at_its_chainage_with_its_class() {
    // raised-cosine dips 8 m long: left rail at 1500 m (36 mm deep),
    // right rail at 2500 m (18 mm)
    let (dx, x0) = (0.25, 1000.0);
    let mut t = flat_track(8000, dx, x0);
    let dip = |x: f64, at: f64, depth: f64| {
        let u = x - at;
        if u.abs() < 4.0 {
            -0.5 * depth * (1.0 + (PI * u / 4.0).cos())
        } else {
            0.0
        }
    };
    for i in 0..t.len() {
        let x = t.x(i);
        t.vert_left[i] = dip(x, 1500.0, 36.0);
        t.vert_right[i] = dip(x, 2500.0, 18.0);
    }
    // D1 removes the dip's long-wave content: its mean-to-peak depth is
    // about 2/3 of the raw depth (24.6 and 12.3 mm)
    let (deep, shallow) = (ideal_d1_centre(36.0, 8.0), ideal_d1_centre(18.0, 8.0));
    let cfg = DefectConfig::default();
    let d = detect_defects(&t, 100.0, &cfg).unwrap();
    // 100 km/h: longitudinal level AL 14, IL 21, IAL 28
    assert_eq!(d.len(), 1, "{d:?}");
    let a = d[0];
    assert_eq!(a.parameter, DefectParameter::LongitudinalLevelLeft);
    assert!((a.peak_m - 1500.0).abs() <= 0.25, "{a:?}");
    assert!((a.peak_mm - deep).abs() < 0.01 * deep.abs(), "{a:?} vs {deep}");
    assert_eq!(a.limit_class, LimitClass::Il);
    assert!(a.start_m < 1500.0 && a.end_m > 1500.0 && a.end_m - a.start_m < 8.0);
    // 250 km/h: AL 10, IL 15, IAL 20
    let fast = detect_defects(&t, 250.0, &cfg).unwrap();
    assert_eq!(fast.len(), 2, "{fast:?}");
    assert_eq!(fast[0].limit_class, LimitClass::Ial);
    let b = fast[1];
    assert_eq!(b.parameter, DefectParameter::LongitudinalLevelRight);
    assert!((b.peak_m - 2500.0).abs() <= 0.25);
    assert!((b.peak_mm - shallow).abs() < 0.01 * shallow.abs(), "{b:?} vs {shallow}");
    assert_eq!(b.limit_class, LimitClass::Al);
}

#[test]
fn sine_peaks_are_defects_at_known_chainages() {
    // alignment sine of 11.5 mm, 10 m wavelength, over 200 m in the middle
    // of 2 km: at 200 km/h every crest and trough exceeds IL (9) and stays
    // under IAL (12)
    let (dx, x0) = (0.25, 0.0);
    let mut t = flat_track(8000, dx, x0);
    let amp = 11.5;
    for i in 0..t.len() {
        let x = t.x(i);
        if (900.0..1100.0).contains(&x) {
            t.lat_left[i] = amp * (TAU * (x - 900.0) / 10.0).sin();
        }
    }
    let d = detect_defects(&t, 200.0, &DefectConfig::default()).unwrap();
    let inner: Vec<&Defect> = d.iter().filter(|d| d.peak_m > 920.0 && d.peak_m < 1080.0).collect();
    // crests at 902.5 + 10 k, troughs at 907.5 + 10 k
    assert_eq!(inner.len(), 32, "{d:?}");
    for def in inner {
        assert_eq!(def.parameter, DefectParameter::AlignmentLeft);
        assert_eq!(def.limit_class, LimitClass::Il);
        assert!((def.peak_mm.abs() - amp).abs() < 0.02 * amp, "{def:?}");
        let phase = (def.peak_m - 902.5).rem_euclid(5.0);
        assert!(!(0.01..=4.99).contains(&phase), "{def:?}");
    }
}

#[test]
fn runs_merge_within_gap_tolerance() {
    let tiers = TierLimits {
        al_mm: 1.0,
        il_mm: 2.0,
        ial_mm: 3.0,
    };
    // exceeding at 2,3 and 6 (gap of two samples = 0.5 m), then 12
    let mut v = vec![0.0; 15];
    v[2] = 1.5;
    v[3] = -2.5;
    v[6] = 1.2;
    v[12] = 3.5;
    let p = DefectParameter::AlignmentRight;
    let merged = merge_exceedances(&v, 10.0, 0.25, tiers, 0.5, p);
    assert_eq!(merged.len(), 2);
    assert_eq!((merged[0].start_m, merged[0].end_m), (10.5, 11.5));
    assert_eq!((merged[0].peak_m, merged[0].peak_mm), (10.75, -2.5));
    assert_eq!(merged[0].limit_class, LimitClass::Il);
    assert_eq!(merged[1].limit_class, LimitClass::Ial);
    let split = merge_exceedances(&v, 10.0, 0.25, tiers, 0.25, p);
    assert_eq!(split.len(), 3);
    v[7] = f64::NAN;
    assert_eq!(merge_exceedances(&v, 10.0, 0.25, tiers, 0.25, p).len(), 3);
}

#[test]
fn config_reading_and_errors() {
    let cfg = DefectConfig::default();
    assert_eq!(cfg.limits_for(80.0).unwrap().longitudinal_level.ial_mm, 35.0);
    assert_eq!(cfg.limits_for(80.1).unwrap().alignment.ial_mm, 17.0);
    assert_eq!(cfg.limits_for(300.0).unwrap().alignment.ial_mm, 10.0);
    assert_eq!(cfg.limits_for(301.0), Err(DefectError::NoLimitsForSpeed(301.0)));
    let text = toml::to_string(&cfg).unwrap();
    assert_eq!(DefectConfig::from_toml_str(&text).unwrap(), cfg);
    let one = DefectConfig::from_toml_str(
        "gap_tolerance_m = 2.0\n[[speed_bands]]\nmax_speed_kmh = 100.0\n\
         longitudinal_level = { al_mm = 5.0, il_mm = 8.0, ial_mm = 20.0 }\n\
         alignment = { al_mm = 4.0, il_mm = 6.0, ial_mm = 15.0 }\n",
    )
    .unwrap();
    assert_eq!(one.speed_bands.len(), 1);
    assert!(DefectConfig::from_toml_str(
        "[[speed_bands]]\nmax_speed_kmh = 100.0\n\
         longitudinal_level = { al_mm = 9.0, il_mm = 8.0, ial_mm = 20.0 }\n\
         alignment = { al_mm = 4.0, il_mm = 6.0, ial_mm = 15.0 }\n"
    )
    .is_err());
    assert!(matches!(
        DefectConfig::from_toml_str("gap = 1"),
        Err(DefectError::Toml(_))
    ));
    let mut bad = flat_track(10, 0.25, 0.0);
    bad.lat_right.clear();
    assert!(matches!(
        detect_defects(&bad, 100.0, &cfg),
        Err(DefectError::BadTrack(_))
    ));
}
