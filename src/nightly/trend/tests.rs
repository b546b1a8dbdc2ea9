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
    let gone = match_defects(&mut now, Some(&prev), "2026-01-02", 2.0, 2.0, |_, s, _| s < 800.0);
    assert_eq!(now[0].status, DefectStatus::Growing);
    assert_eq!(now[0].first_seen, "2026-01-01");
    assert_eq!(now[0].previous_peak_mm, -15.0);
    assert_eq!(now[1].status, DefectStatus::Persisting);
    assert_eq!(now[2].status, DefectStatus::New);
    assert_eq!(now[2].first_seen, "2026-01-02");
    assert_eq!(now[3].status, DefectStatus::New, "opposite sign must not match");
    // the defect at 900 m lies outside tonight's coverage: not vanished
    assert!(gone.is_empty());
    let gone = match_defects(&mut now, Some(&prev), "2026-01-02", 2.0, 2.0, |_, _, _| true);
    assert_eq!(gone.len(), 1);
    assert_eq!(gone[0].start_m, 900.0);
}
