use super::*;
use crate::assess::grading::QualityClass;

#[test]
fn civil_days_and_slopes() {
    assert_eq!(days_from_civil("1970-01-01"), Some(0));
    assert_eq!(days_from_civil("2000-03-01"), Some(11_017));
    assert_eq!(
        days_from_civil("2024-03-01").unwrap() - days_from_civil("2024-02-28").unwrap(),
        2
    );
    assert_eq!(days_from_civil("2024-13-01"), None);
    assert!((slope(&[(0.0, 1.0), (2.0, 2.0), (4.0, 3.0)]) - 0.5).abs() < 1e-12);
    assert!(slope(&[(0.0, 1.0)]).is_nan());
}

#[test]
fn only_complete_earlier_nights_are_read() {
    use crate::nightly::table::{write_mixed, Col};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let night = |d: &str, sd: f64| {
        let p = out.join(d);
        std::fs::create_dir_all(&p).unwrap();
        let mut cols = vec![
            ("line", Col::Text(vec!["a".into()])),
            ("start_m", Col::Num(vec![200.0])),
        ];
        let names: Vec<String> = SD_PARAMS.iter().map(|q| format!("sd_{q}")).collect();
        for n in &names {
            cols.push((n.as_str(), Col::Num(vec![sd])));
        }
        write_mixed(&p.join("segments.parquet"), &cols, &BTreeMap::new()).unwrap();
        let t = |v: &str| Col::Text(vec![v.to_string()]);
        let n = |v: f64| Col::Num(vec![v]);
        let d_cols = vec![
            ("line", t("a")),
            ("parameter", t("alignment_left")),
            ("limit_class", t("AL")),
            ("first_seen", t(d)),
            ("start_m", n(1.0)),
            ("end_m", n(2.0)),
            ("peak_m", n(1.5)),
            ("peak_mm", n(5.0)),
            ("passes_seen", n(1.0)),
            ("passes", n(2.0)),
        ];
        write_mixed(&p.join("defects.parquet"), &d_cols, &BTreeMap::new()).unwrap();
        std::fs::write(p.join("summary.json"), "{}").unwrap();
        p
    };
    night("2026-01-01", 1.0);
    night("2026-01-03", 1.4);
    // an interrupted night: no summary.json; a temporary folder; a later night
    let broken = night("2026-01-04", 9.0);
    std::fs::remove_file(broken.join("summary.json")).unwrap();
    std::fs::create_dir_all(out.join(".tmp-2026-01-02-77")).unwrap();
    night("2026-01-09", 9.0);
    // a complete night whose segments file is corrupt: noted, not used
    let bad = night("2026-01-02", 9.0);
    std::fs::write(bad.join("segments.parquet"), b"junk").unwrap();
    // a night that graded nothing: noted, not used
    let empty = night("2025-12-30", 9.0);
    std::fs::write(empty.join("summary.json"), r#"{"status": "nothing_graded"}"#).unwrap();
    let (nights, notes) = past_nights(out, "2026-01-05");
    let dates: Vec<&str> = nights.iter().map(|n| n.date.as_str()).collect();
    assert_eq!(dates, ["2026-01-01", "2026-01-03"]);
    assert_eq!(notes.len(), 2);
    assert!(
        notes[0].contains("2025-12-30") && notes[0].contains("graded nothing"),
        "{notes:?}"
    );
    assert!(notes[1].contains("2026-01-02"), "{notes:?}");
    // trend over the two nights and tonight (day 4 after the first): 1.0, 1.4, 1.8
    let mut rows = vec![SegmentRow {
        line: "a".into(),
        track: "1".into(),
        start_m: 200.0,
        end_m: 400.0,
        sd: [1.8; 4],
        class: [QualityClass::A; 4],
        overall: QualityClass::A,
        d_sd: [f64::NAN; 4],
        rate: [f64::NAN; 4],
        nights: 1,
    }];
    segment_trends(&mut rows, &nights, days_from_civil("2026-01-05").unwrap());
    assert!((rows[0].d_sd[0] - 0.4).abs() < 1e-12);
    assert!((rows[0].rate[0] - 0.2).abs() < 1e-12, "{}", rows[0].rate[0]);
    assert_eq!(rows[0].nights, 3);
    assert_eq!(nights[1].defects[0].first_seen, "2026-01-03");
}

fn defect(line: &str, param: DefectParameter, start: f64, end: f64, peak: f64) -> DefectRow {
    DefectRow {
        line: line.into(),
        track: "1".into(),
        parameter: param,
        start_m: start,
        end_m: end,
        peak_m: 0.5 * (start + end),
        peak_mm: peak,
        limit_class: LimitClass::Al,
        passes_seen: 1,
        passes: 1,
        first_seen: "2026-01-01".into(),
        status: DefectStatus::New,
        previous_peak_mm: f64::NAN,
        peak_se_mm: f64::NAN,
        growth_mm_per_day: f64::NAN,
        growth_threshold_mm: f64::NAN,
    }
}

#[test]
fn status_names_are_the_serde_names() {
    use DefectStatus::*;
    for (st, name) in [
        (New, "new"),
        (Growing, "growing"),
        (Persisting, "persisting"),
        (Vanished, "vanished"),
    ] {
        assert_eq!(st.as_str(), name);
        assert_eq!(serde_json::to_value(st).unwrap(), name);
    }
}

#[test]
fn defects_match_by_parameter_and_overlap() {
    use DefectParameter::{AlignmentLeft as AlLeft, LongitudinalLevelLeft as LlLeft};
    let prev = PastNight {
        date: "2026-01-01".into(),
        day: 0,
        segments: BTreeMap::new(),
        defects: vec![
            defect("a", LlLeft, 100.0, 104.0, -15.0),
            defect("a", AlLeft, 500.0, 503.0, 10.0),
            defect("a", AlLeft, 900.0, 903.0, 10.0),
        ],
    };
    let mut now = vec![
        defect("a", LlLeft, 101.0, 106.0, -19.0), // grew by 4
        defect("a", AlLeft, 502.0, 505.0, 10.5),  // same
        defect("a", AlLeft, 700.0, 702.0, 9.5),   // new
        defect("a", LlLeft, 96.0, 98.0, 7.0),     // overshoot beside the dip: new
    ];
    let rule = GrowthRule::default();
    let gone = match_defects(&mut now, Some(&prev), "2026-01-02", 2.0, &rule, |_, _, s, _| s < 800.0);
    assert_eq!(now[0].status, DefectStatus::Growing);
    assert_eq!(now[0].first_seen, "2026-01-01");
    assert_eq!(now[0].previous_peak_mm, -15.0);
    assert_eq!(now[1].status, DefectStatus::Persisting);
    assert_eq!(now[2].status, DefectStatus::New);
    assert_eq!(now[2].first_seen, "2026-01-02");
    assert_eq!(now[3].status, DefectStatus::New, "opposite sign must not match");
    // the defect at 900 m lies outside tonight's coverage: not vanished
    assert!(gone.is_empty());
    let gone = match_defects(&mut now, Some(&prev), "2026-01-02", 2.0, &rule, |_, _, _, _| true);
    assert_eq!(gone.len(), 1);
    assert_eq!(gone[0].start_m, 900.0);
}

/// One defect on two nights `days` apart: (status, growth per day,
/// threshold) of tonight's under `rule`.
fn judged(
    rule: &GrowthRule,
    param: DefectParameter,
    (peak_prev, se_prev): (f64, f64),
    (peak_now, se_now): (f64, f64),
    days: i64,
) -> (DefectStatus, f64, f64) {
    let mut p = defect("a", param, 100.0, 104.0, peak_prev);
    p.peak_se_mm = se_prev;
    let prev = PastNight {
        date: "2026-01-01".into(),
        day: days_from_civil("2026-01-01").unwrap(),
        segments: BTreeMap::new(),
        defects: vec![p],
    };
    let mut now = vec![defect("a", param, 100.5, 104.5, peak_now)];
    now[0].peak_se_mm = se_now;
    let date = format!("2026-01-{:02}", 1 + days);
    match_defects(&mut now, Some(&prev), &date, 2.0, rule, |_, _, _, _| true);
    (now[0].status, now[0].growth_mm_per_day, now[0].growth_threshold_mm)
}

#[test]
fn growth_is_judged_against_the_two_nights_standard_errors() {
    use DefectParameter::{
        AlignmentLeft as AlLeft, LongitudinalLevelLeft as LlLeft, LongitudinalLevelRight as LlRight,
    };
    use DefectStatus::{Growing, Persisting};
    let rule = GrowthRule::default();
    assert_eq!((rule.k, rule.floor_mm, rule.single_pass_se_mm), (2.0, 1.0, 0.7));
    // (rise of |peak| in a night, se of each night, expected, threshold):
    // the threshold is max(1, 2 sqrt(se_prev^2 + se_now^2)), worked by hand
    let cases = [
        // deepening 1.5, 2 and 3 mm a night, small standard errors: growing
        (1.5, 0.1, 0.1, Growing, 1.0),
        (2.0, 0.3, 0.3, Growing, 1.0),
        (3.0, 0.2, 0.4, Growing, 1.0),
        // with three passes a night (the demo's 0.4 mm): 2 x 0.566 = 1.13
        (1.5, 0.4, 0.4, Growing, 1.131_370_849_898_476),
        // stable within the noise of realistic standard errors
        (0.8, 0.4, 0.4, Persisting, 1.131_370_849_898_476),
        (0.3, 0.5, 0.5, Persisting, std::f64::consts::SQRT_2),
        (-0.9, 0.4, 0.4, Persisting, 1.131_370_849_898_476),
        // a rise of 1 mm is growth only beyond the floor
        (1.0, 0.1, 0.1, Persisting, 1.0),
        // large standard errors: 2, 3 mm are not beyond 2 x 1.414 = 2.83, 2 x 1.70 = 3.39
        (2.0, 1.0, 1.0, Persisting, 2.828_427_124_746_19),
        (3.0, 1.2, 1.2, Persisting, 3.394_112_549_695_428),
    ];
    for (rise, se_prev, se_now, want, thr) in cases {
        for param in [LlLeft, AlLeft] {
            // a dip deepens downwards, a kink grows to the left
            let sign = if param == LlLeft { -1.0 } else { 1.0 };
            let (st, rate, t) = judged(&rule, param, (sign * 15.0, se_prev), (sign * (15.0 + rise), se_now), 1);
            assert_eq!(st, want, "{param} rise {rise}, se {se_prev} {se_now}");
            assert!((t - thr).abs() < 1e-12, "threshold {t}, by hand {thr}");
            assert!((rate - rise).abs() < 1e-12, "rate {rate} over one day, rise {rise}");
        }
    }
    // nights two days apart: the rate is per day, the rise is what is judged
    let (st, rate, _) = judged(&rule, LlLeft, (-15.0, 0.3), (-18.0, 0.3), 2);
    assert_eq!((st, rate), (Growing, 1.5));
    // a night without a standard error (one pass) takes 0.7 mm per channel:
    // one-channel parameters need 2 sqrt(2) 0.7 = 1.98 mm, the right rail's
    // level (two channels) 2 x 2 x 0.7 = 2.8 mm
    let nan = f64::NAN;
    for (param, rise, want, thr) in [
        (LlLeft, 1.9, Persisting, 1.979_898_987_322_333),
        (LlLeft, 2.1, Growing, 1.979_898_987_322_333),
        (LlRight, 2.5, Persisting, 2.8),
        (LlRight, 2.9, Growing, 2.8),
    ] {
        let (st, _, t) = judged(&rule, param, (-15.0, nan), (-15.0 - rise, nan), 1);
        assert_eq!(st, want, "{param} rise {rise} with one pass");
        assert!((t - thr).abs() < 1e-12, "{param}: threshold {t}, by hand {thr}");
    }
    // one night with a standard error, one without: 2 sqrt(0.3^2 + 0.7^2) = 1.52
    let (_, _, t) = judged(&rule, LlLeft, (-15.0, 0.3), (-16.0, nan), 1);
    assert!((t - 2.0 * 0.58_f64.sqrt()).abs() < 1e-12, "{t}");
    // a new defect has no growth and no threshold
    let mut now = vec![defect("a", LlLeft, 100.0, 104.0, -15.0)];
    match_defects(&mut now, None, "2026-01-02", 2.0, &rule, |_, _, _, _| true);
    assert_eq!(now[0].status, DefectStatus::New);
    assert!(now[0].growth_mm_per_day.is_nan() && now[0].growth_threshold_mm.is_nan());
}

/// The rule's error rates against the normal distribution: peaks measured
/// with normal errors of the standard error they carry. An unchanged
/// defect is called growing on 1 - Phi(2) = 2.275 % of nights; one that
/// rose by three combined standard errors is found on Phi(1) = 84.13 %.
#[test]
fn growth_rule_error_rates_match_the_normal_distribution() {
    let rule = GrowthRule::default();
    // 0.6 mm a night: 2 x 0.849 = 1.70 mm, above the floor
    let se = 0.6;
    let combined = se * 2f64.sqrt();
    let n = 20_000;
    let mut rng = crate::rng::Rng::new(2026);
    let mut rate = |rise: f64| {
        let mut growing = 0;
        for _ in 0..n {
            let prev = -15.0 + se * rng.normal();
            let now = -15.0 - rise + se * rng.normal();
            let (st, _, _) = judged(&rule, DefectParameter::LongitudinalLevelLeft, (prev, se), (now, se), 1);
            growing += usize::from(st == DefectStatus::Growing);
        }
        growing as f64 / n as f64
    };
    // binomial standard deviations: 0.0011 and 0.0026
    let false_growing = rate(0.0);
    assert!(
        (false_growing - 0.02275).abs() < 0.005,
        "stable defects called growing: {false_growing}"
    );
    let found = rate(3.0 * combined);
    assert!((found - 0.8413).abs() < 0.012, "growing defects found: {found}");
}

#[test]
fn the_peaks_standard_error_is_the_fusions_or_the_passes_spread_at_the_peak() {
    use DefectParameter::*;
    let ch = PerFused::CHANNEL;
    // grid from k0 = 400 (100 m at 0.25 m), 8 points; se 0.3 on I_ll, 0.4
    // on I_vl, 0.3 on I_e, except the last point of I_vl
    let mut se = vec![vec![0.0; 8]; 3];
    se[ch.lat_left] = vec![0.3; 8];
    se[ch.vert_left] = vec![0.4; 8];
    se[ch.level] = vec![0.3; 8];
    se[ch.vert_left][7] = 1.2;
    let f = Fused {
        k0: 400,
        values: vec![vec![0.0; 8]; 3],
        se,
        passes: vec![3; 8],
    };
    let dx = 0.25;
    assert_eq!(peak_se(&f, dx, LongitudinalLevelLeft, 100.5, &[]), 0.4);
    assert_eq!(peak_se(&f, dx, LongitudinalLevelLeft, 101.75, &[]), 1.2);
    // I_vl - I_e, independent: sqrt(0.4^2 + 0.3^2) = 0.5
    assert!((peak_se(&f, dx, LongitudinalLevelRight, 100.5, &[]) - 0.5).abs() < 1e-12);
    assert_eq!(peak_se(&f, dx, AlignmentLeft, 100.0, &[]), 0.3);
    assert_eq!(peak_se(&f, dx, AlignmentRight, 100.0, &[]), 0.3);
    // off the profile, or a fusion of one pass: none
    assert!(peak_se(&f, dx, AlignmentLeft, 99.75, &[]).is_nan());
    assert!(peak_se(&f, dx, AlignmentLeft, 102.0, &[]).is_nan());
    let mut one = f.clone();
    one.se.iter_mut().for_each(|c| c.iter_mut().for_each(|v| *v = f64::NAN));
    assert!(peak_se(&one, dx, LongitudinalLevelRight, 100.5, &[]).is_nan());
    // the passes' own D1 values at the peak, -15, -16, -17 mm: standard
    // deviation 1, standard error of their mean 1 / sqrt(3) = 0.577, above
    // the fusion's 0.4 (a missing value is left out)
    let three = [-15.0, f64::NAN, -16.0, -17.0];
    let want = 1.0 / 3f64.sqrt();
    assert!((peak_se(&f, dx, LongitudinalLevelLeft, 100.5, &three) - want).abs() < 1e-12);
    // below the fusion's 1.2 at the last point: the fusion's
    assert_eq!(peak_se(&f, dx, LongitudinalLevelLeft, 101.75, &three), 1.2);
    // one value has no spread; where the fusion has no standard error the
    // spread alone counts, and with neither there is none
    assert_eq!(peak_se(&f, dx, LongitudinalLevelLeft, 100.5, &[-15.0]), 0.4);
    assert!((peak_se(&one, dx, LongitudinalLevelLeft, 100.5, &three) - want).abs() < 1e-12);
    assert!(peak_se(&one, dx, LongitudinalLevelLeft, 100.5, &[-15.0]).is_nan());
}

#[test]
fn the_peaks_standard_error_is_read_back_and_old_nights_still_load() {
    use crate::nightly::table::{write_mixed, Col};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let night = |d: &str, se: Option<f64>| {
        let p = out.join(d);
        std::fs::create_dir_all(&p).unwrap();
        let mut cols = vec![
            ("line", Col::Text(vec!["a".into()])),
            ("start_m", Col::Num(vec![200.0])),
        ];
        let names: Vec<String> = SD_PARAMS.iter().map(|q| format!("sd_{q}")).collect();
        for n in &names {
            cols.push((n.as_str(), Col::Num(vec![1.0])));
        }
        write_mixed(&p.join("segments.parquet"), &cols, &BTreeMap::new()).unwrap();
        let t = |v: &str| Col::Text(vec![v.to_string()]);
        let n = |v: f64| Col::Num(vec![v]);
        let mut d_cols = vec![
            ("line", t("a")),
            ("parameter", t("longitudinal_level_left")),
            ("limit_class", t("AL")),
            ("first_seen", t(d)),
            ("start_m", n(1.0)),
            ("end_m", n(2.0)),
            ("peak_m", n(1.5)),
            ("peak_mm", n(-15.0)),
            ("passes_seen", n(3.0)),
            ("passes", n(3.0)),
        ];
        if let Some(se) = se {
            d_cols.push(("peak_se_mm", n(se)));
        }
        write_mixed(&p.join("defects.parquet"), &d_cols, &BTreeMap::new()).unwrap();
        std::fs::write(p.join("summary.json"), "{}").unwrap();
    };
    // a night written before the column, one with it, one of a single pass
    night("2026-01-01", None);
    night("2026-01-02", Some(0.35));
    night("2026-01-03", Some(f64::NAN));
    let (nights, notes) = past_nights(out, "2026-01-04");
    assert!(notes.is_empty(), "{notes:?}");
    let se: Vec<f64> = nights.iter().map(|n| n.defects[0].peak_se_mm).collect();
    assert!(se[0].is_nan() && se[1] == 0.35 && se[2].is_nan(), "{se:?}");
    // matched to the 0.35 mm night, tonight at 0.35 too: 2 x 0.495 = 0.99, the floor 1 mm
    let mut now = vec![defect("a", DefectParameter::LongitudinalLevelLeft, 1.0, 2.0, -16.2)];
    now[0].peak_se_mm = 0.35;
    match_defects(
        &mut now,
        Some(&nights[1]),
        "2026-01-03",
        2.0,
        &GrowthRule::default(),
        |_, _, _, _| true,
    );
    assert_eq!(now[0].status, DefectStatus::Growing);
    assert_eq!(now[0].growth_threshold_mm, 1.0);
}
