use super::*;

/// Signals whose slots (of `k` samples) reproduce the given counts, in
/// the thesis's table order: normal/no warning, normal/warning,
/// abnormal/no warning, abnormal/warning.
fn slots_from_counts(tn: usize, fp: usize, fn_: usize, tp: usize, k: usize, t: f64) -> (Vec<f64>, Vec<f64>) {
    let (lo, hi) = (0.5 * t, 1.5 * t);
    let mut a = Vec::new();
    let mut e = Vec::new();
    // interleave the kinds so no ordering artefact helps
    let mut left = [tn, fp, fn_, tp];
    let kinds = [(lo, lo), (lo, hi), (hi, lo), (hi, hi)];
    let mut turn = 0;
    while left.iter().any(|&c| c > 0) {
        if left[turn % 4] > 0 {
            left[turn % 4] -= 1;
            let (av, ev) = kinds[turn % 4];
            // one excursion in the slot's middle, sign alternating
            let sign = if turn % 2 == 0 { 1.0 } else { -1.0 };
            for j in 0..k {
                let mid = j == k / 2;
                a.push(if mid { sign * av } else { 0.1 * sign });
                e.push(if mid { sign * ev } else { -0.1 * sign });
            }
        }
        turn += 1;
    }
    (a, e)
}

/// Thesis Tables 3.6-3.8 (counts; printed column percentages).
#[test]
fn thesis_counts_give_printed_percentages() {
    // (tn, fp, fn, tp, threshold, type1 %, type2 %, reliability %)
    let tables = [
        (371, 4, 7, 18, 3.0, 18.2, 1.9, 81.8),
        (369, 4, 3, 24, 5.0, 14.2, 0.8, 85.7),
        (358, 21, 5, 16, 1.0, 56.7, 1.4, 43.2),
    ];
    for (tn, fp, fn_, tp, t, t1, t2, rel) in tables {
        let (a, e) = slots_from_counts(tn, fp, fn_, tp, 25, t);
        let slot = Slot::from_time(0.25, 100.0).unwrap();
        let w = warning_test(&a, &e, slot, t).unwrap();
        assert_eq!((w.tn, w.fp, w.fn_, w.tp, w.slots), (tn, fp, fn_, tp, 400));
        // the thesis truncates 14.29 -> 14.2 and 56.76 -> 56.7; one printed
        // digit (0.1 %) covers both truncation and rounding
        assert!((100.0 * w.type1_rate - t1).abs() < 0.1, "type1 {}", w.type1_rate);
        assert!((100.0 * w.type2_rate - t2).abs() < 0.05, "type2 {}", w.type2_rate);
        assert!((100.0 * w.reliability - rel).abs() < 0.05, "rel {}", w.reliability);
        assert!((w.recall - tp as f64 / (tp + fn_) as f64).abs() < 1e-15);
        assert_eq!(w.slot_s, 0.25);
    }
}

#[test]
fn json_keys_match_contract() {
    let w = WarningTable::from_counts(3.0, 0.25, 18, 4, 7, 371);
    let v: serde_json::Value = serde_json::to_value(w).unwrap();
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    keys.sort_unstable();
    assert_eq!(
        keys,
        [
            "fn",
            "fp",
            "recall",
            "reliability",
            "slot_s",
            "slots",
            "threshold_mm",
            "tn",
            "tp",
            "type1_rate",
            "type2_rate"
        ]
    );
    assert!((v["type1_rate"].as_f64().unwrap() - 0.1818).abs() < 1e-4);
    let none = WarningTable::from_counts(3.0, 0.25, 0, 0, 2, 5);
    let back: WarningTable = serde_json::from_str(&serde_json::to_string(&none).unwrap()).unwrap();
    assert!(back.type1_rate.is_nan() && back.recall == 0.0);
}

#[test]
fn masked_and_partial_slots_are_not_counted() {
    let a = vec![4.0, 0.0, 0.0, 0.0, 0.0, 0.0, 4.0];
    let e = vec![f64::NAN, 0.0, f64::NAN, f64::NAN, 4.0, 0.0, 4.0];
    let slot = Slot {
        samples: 2.0,
        seconds: 0.02,
    };
    // slots: [4,0]/[NaN,0] -> valid pair (0,0) only: tn; [0,0]/[NaN,NaN]
    // skipped; [0,0]/[4,0] -> fp; trailing [4]/[4] is partial: dropped
    let w = warning_test(&a, &e, slot, 3.0).unwrap();
    assert_eq!((w.tp, w.fp, w.fn_, w.tn, w.slots), (0, 1, 0, 1, 2));
}

#[test]
fn split_thresholds_and_sweep() {
    // truth peaks 6 mm, estimate peaks 4 mm in every other slot
    let mut a = Vec::new();
    let mut e = Vec::new();
    for s in 0..100 {
        let (pa, pe) = if s % 2 == 0 { (6.0, 4.0) } else { (1.0, 2.0) };
        a.extend([0.0, pa, 0.0]);
        e.extend([0.0, pe, 0.0]);
    }
    let slot = Slot {
        samples: 3.0,
        seconds: 0.03,
    };
    let w = warning_test_split(&a, &e, slot, 5.0, 3.0).unwrap();
    assert_eq!((w.tp, w.fp, w.fn_, w.tn), (50, 0, 0, 50));
    let w = warning_test_split(&a, &e, slot, 5.0, 1.5).unwrap();
    assert_eq!((w.tp, w.fp, w.fn_, w.tn), (50, 50, 0, 0));
    assert!(w.type2_rate.is_nan());
    // joint thresholds: 0.5 all warn & abnormal (type 2 undefined),
    // 1.5: est 2 & 4 warn, truth 6 abnormal, 1 normal -> fp 50, tp 50
    // 3.0: tp 50 (6 & 4), tn 50; 4.5: truth 6 abnormal, est 4 silent -> fn 50
    // 6.5: all normal and silent
    let curve = sweep(&a, &e, slot, &[0.5, 1.5, 3.0, 4.5, 6.5]).unwrap();
    let counts: Vec<_> = curve.iter().map(|w| (w.tp, w.fp, w.fn_, w.tn)).collect();
    assert_eq!(
        counts,
        [
            (100, 0, 0, 0),
            (50, 50, 0, 0),
            (50, 0, 0, 50),
            (0, 0, 50, 50),
            (0, 0, 0, 100)
        ]
    );
    assert_eq!(lowest_threshold_under_type2(&curve, 0.02), Some(6.5));
    assert_eq!(lowest_threshold_under_type2(&curve[..3], 0.02), Some(3.0));
    assert_eq!(lowest_threshold_under_type2(&curve[..1], 0.02), None);
}

#[test]
fn fractional_slots_follow_the_clock() {
    // 0.25 s at 50 Hz: slot j holds the samples whose time 0.02 i lies
    // in [0.25 j, 0.25 (j + 1)), counted here directly
    let slot = Slot::from_time(0.25, 50.0).unwrap();
    let n = 103;
    let got: Vec<std::ops::Range<usize>> = slot.ranges(n).collect();
    let mut want = Vec::new();
    let mut j = 0;
    loop {
        let inside: Vec<usize> = (0..n)
            .filter(|&i| (4 * i) as f64 / 50.0 >= j as f64 && ((4 * i) as f64 / 50.0) < (j + 1) as f64)
            .collect();
        // only full slots: the slot's end must lie inside the run
        if (j + 1) as f64 * 12.5 > n as f64 {
            break;
        }
        want.push(inside[0]..inside[inside.len() - 1] + 1);
        j += 1;
    }
    assert_eq!(got, want);
    assert_eq!(
        got.iter().map(|r| r.len()).collect::<Vec<_>>(),
        [13, 12, 13, 12, 13, 12, 13, 12]
    );
    // whole lengths are exact: 0.25 s at 20 Hz is chunks of 5
    let five: Vec<_> = Slot::from_time(0.25, 20.0).unwrap().ranges(17).collect();
    assert_eq!(five, [0..5, 5..10, 10..15]);
    // a warning test counts one slot per range
    let a = vec![0.0; n];
    let w = warning_test(&a, &a, slot, 1.0).unwrap();
    assert_eq!(w.slots, 8);
}

#[test]
fn slot_constructors_and_defaults() {
    assert_eq!(Slot::from_time(0.25, 200.0).unwrap().samples, 50.0);
    let s = Slot::from_time(0.25, 20.0).unwrap();
    assert_eq!((s.samples, s.seconds), (5.0, 0.25));
    assert!(Slot::from_time(0.001, 100.0).is_err());
    assert!(Slot::from_time(0.5, 1.5).is_err(), "0.75 samples");
    assert!(Slot::from_time(-1.0, 100.0).is_err());
    assert!(warning_test(&[0.0], &[0.0], s, f64::NAN).is_err());
    let threshold = |o| ChannelKind::of(o).map(|k| k.default_threshold_mm());
    assert_eq!(threshold(Output::Level), Some(1.0));
    assert_eq!(threshold(Output::LatLeft), Some(3.0));
    assert_eq!(threshold(Output::LatRight), Some(3.0));
    assert_eq!(threshold(Output::VertLeft), Some(5.0));
    assert_eq!(threshold(Output::Gauge), None);
}

/// One slot of `k` samples per (true peak, estimated peak) pair: the peaks
/// in the slot's middle (signs alternating), small values elsewhere.
fn slots_from_peaks(peaks: &[(f64, f64)], k: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut a, mut e) = (Vec::new(), Vec::new());
    for (s, &(pa, pe)) in peaks.iter().enumerate() {
        let sign = if s % 2 == 0 { 1.0 } else { -1.0 };
        for j in 0..k {
            let mid = j == k / 2;
            a.push(if mid { sign * pa } else { -0.05 * sign });
            e.push(if mid { sign * pe } else { 0.05 * sign });
        }
    }
    (a, e)
}

const SLOT3: Slot = Slot {
    samples: 3.0,
    seconds: 0.03,
};

/// The thesis's "any value exceeds" test written out sample by sample, as
/// before slot peaks existed: the table must not have changed.
#[test]
fn table_from_peaks_matches_the_sample_by_sample_test() {
    let mut rng = crate::rng::Rng::new(20);
    let n = 5000;
    let a: Vec<f64> = (0..n).map(|_| 4.0 * rng.normal()).collect();
    let e: Vec<f64> = a
        .iter()
        .map(|x| {
            if rng.uniform() < 0.1 {
                f64::NAN
            } else {
                x + rng.normal()
            }
        })
        .collect();
    let slot = Slot::from_time(0.25, 50.0).unwrap();
    for (ab, wa) in [(3.0, 3.0), (5.0, 4.0), (1.0, 6.5)] {
        let (mut tp, mut fp, mut fn_, mut tn) = (0, 0, 0, 0);
        for r in slot.ranges(n) {
            let (mut valid, mut abnormal, mut warns) = (false, false, false);
            for i in r {
                if a[i].is_finite() && e[i].is_finite() {
                    valid = true;
                    abnormal |= a[i].abs() > ab;
                    warns |= e[i].abs() > wa;
                }
            }
            match (valid, abnormal, warns) {
                (false, _, _) => {}
                (true, true, true) => tp += 1,
                (true, false, true) => fp += 1,
                (true, true, false) => fn_ += 1,
                (true, false, false) => tn += 1,
            }
        }
        let w = warning_test_split(&a, &e, slot, ab, wa).unwrap();
        assert_eq!((w.tp, w.fp, w.fn_, w.tn), (tp, fp, fn_, tn), "{ab} / {wa}");
    }
}

#[test]
fn grey_zone_counts_hand_built_slots() {
    // threshold 5 mm, margin 0.2: above means a true peak >= 6 mm, below
    // one < 4 mm (both edges exact in binary); warned means an estimated
    // peak > 5 mm
    let peaks = [
        (7.0, 6.0),  // above, warned
        (6.0, 5.5),  // above (on the edge), warned
        (6.0, 4.0),  // above, missed
        (5.9, 9.0),  // grey zone: in neither
        (4.0, 9.0),  // grey zone (4 is not under 4)
        (5.0, 5.0),  // grey zone
        (3.9, 5.1),  // below, false warning
        (1.0, 1.0),  // below, silent
        (2.0, 5.0),  // below, silent (5 does not exceed 5)
        (0.0, 0.0),  // below, silent
        (12.0, 0.0), // above, missed
    ];
    let (mut a, mut e) = slots_from_peaks(&peaks, 3);
    // a masked slot with a large truth is not counted anywhere
    a.extend([0.0, 9.0, 0.0]);
    e.extend([f64::NAN; 3]);
    let p = slot_peaks(&a, &e, SLOT3).unwrap();
    assert_eq!(p.len(), peaks.len());
    assert_eq!(
        p[0],
        SlotPeak {
            actual: 7.0,
            estimate: 6.0
        }
    );
    let g = grey_zone(&p, 5.0, 0.2).unwrap();
    assert_eq!((g.slots_above, g.slots_below), (4, 4));
    assert_eq!(g.recall_above, 2.0 / 4.0);
    assert_eq!(g.false_rate_below, 1.0 / 4.0);
    assert_eq!(g.margin, 0.2);
    // a wider margin moves (6, 4) and (12, 0) only: above is now >= 7.5
    let g = grey_zone(&p, 5.0, 0.5).unwrap();
    assert_eq!((g.slots_above, g.slots_below), (1, 3));
    assert_eq!((g.recall_above, g.false_rate_below), (0.0, 0.0));
    // the table from the same peaks, as the thesis counts it
    let r = WarningReport::from_peaks(&p, 0.03, 5.0, 0.2).unwrap();
    let w = r.table;
    // abnormal (true peak > 5): 7, 6, 6, 5.9, 12; of them warned (estimated
    // peak > 5): 7, 6 (5.5), 5.9; normal and warned: 4 (9), 3.9 (5.1)
    assert_eq!((w.tp, w.fp, w.fn_, w.tn, w.slots), (3, 2, 2, 4, 11));
    assert_eq!(w, warning_test(&a, &e, SLOT3, 5.0).unwrap());
    assert_eq!(r.grey_zone, grey_zone(&p, 5.0, 0.2).unwrap());
}

#[test]
fn a_grey_zone_without_slots_is_undefined_never_an_all_clear() {
    // every true peak within 20 % of the 5 mm threshold
    let (a, e) = slots_from_peaks(&[(4.5, 9.0), (5.5, 1.0), (4.0, 0.0)], 3);
    let r = WarningReport::from_peaks(&slot_peaks(&a, &e, SLOT3).unwrap(), 0.03, 5.0, 0.2).unwrap();
    let g = r.grey_zone;
    assert_eq!((g.slots_above, g.slots_below), (0, 0));
    assert!(g.recall_above.is_nan() && g.false_rate_below.is_nan());
    let v = serde_json::to_value(&r).unwrap();
    assert!(v["grey_zone"]["recall_above"].is_null());
    assert!(v["grey_zone"]["false_rate_below"].is_null());
    assert_eq!(v["grey_zone"]["slots_above"], 0);
    // only below-slots: recall above stays null, the false rate is defined
    let (a, e) = slots_from_peaks(&[(1.0, 6.0), (2.0, 1.0)], 3);
    let g = grey_zone(&slot_peaks(&a, &e, SLOT3).unwrap(), 5.0, 0.2).unwrap();
    assert!(g.recall_above.is_nan());
    assert_eq!((g.slots_below, g.false_rate_below), (2, 0.5));
    // nothing counted at all (all masked)
    let g = grey_zone(&slot_peaks(&[9.0; 6], &[f64::NAN; 6], SLOT3).unwrap(), 5.0, 0.2).unwrap();
    assert_eq!((g.slots_above, g.slots_below), (0, 0));
    assert!(g.recall_above.is_nan() && g.false_rate_below.is_nan());
}

#[test]
fn grey_margins_outside_zero_to_one_are_refused() {
    let p = [SlotPeak {
        actual: 1.0,
        estimate: 1.0,
    }];
    for m in [0.0, 1.0, -0.2, 1.5, f64::NAN, f64::INFINITY] {
        let err = grey_zone(&p, 5.0, m).unwrap_err();
        assert!(matches!(err, WarningError::BadMargin(_)), "{m}: {err}");
        assert!(WarningReport::from_peaks(&p, 0.25, 5.0, m).is_err(), "{m}");
    }
    assert!(err_text(grey_zone(&p, 5.0, 1.0)).contains("between 0 and 1"));
    assert!(grey_zone(&p, f64::NAN, 0.2).is_err());
    assert!(operating_curve(&p, -1.0).is_err());
    assert!(check_grey_margin(DEFAULT_GREY_MARGIN).is_ok());
}

fn err_text<T: std::fmt::Debug>(r: Result<T, WarningError>) -> String {
    r.unwrap_err().to_string()
}

#[test]
fn operating_curve_counts_at_each_warning_threshold() {
    // threshold 10 mm, so the warning thresholds are 5, 6, ..., 20 mm.
    // Abnormal slots (truth 12 mm) with estimated peaks 4.5, 5.5, ..., 20.5:
    // at warning threshold k mm, the 21 - k of them from k + 0.5 up warn.
    // Normal slots (truth 2 mm) with estimated peaks 6.5, 9.5, 12.5, 15.5.
    let mut peaks: Vec<(f64, f64)> = (4..=20).map(|k| (12.0, k as f64 + 0.5)).collect();
    peaks.extend([6.5, 9.5, 12.5, 15.5].map(|e| (2.0, e)));
    let (a, e) = slots_from_peaks(&peaks, 3);
    let p = slot_peaks(&a, &e, SLOT3).unwrap();
    let curve = operating_curve(&p, 10.0).unwrap();
    assert_eq!(curve.len(), 16);
    for (row, k) in curve.iter().zip(5..=20) {
        assert_eq!(row.threshold_mm, k as f64, "warning thresholds are tenths of 10 mm");
        assert_eq!(row.recall, (21 - k) as f64 / 17.0, "at {k} mm");
        let false_warned = [6.5, 9.5, 12.5, 15.5].iter().filter(|e| **e > k as f64).count();
        assert_eq!(row.false_rate, false_warned as f64 / 4.0, "at {k} mm");
    }
    // the row at the threshold itself is the thesis's table's recall
    let w = WarningReport::from_peaks(&p, 0.03, 10.0, 0.2).unwrap();
    assert_eq!(w.operating_curve[5].recall, w.table.recall);
    assert_eq!(
        w.operating_curve[5].false_rate,
        w.table.fp as f64 / (w.table.fp + w.table.tn) as f64
    );
    // tenths give clean thresholds: 0.7 x 3 mm reads 2.1, not 2.0999999999999996
    let c3 = operating_curve(&p, 3.0).unwrap();
    assert_eq!(c3[2].threshold_mm, 2.1);
    assert_eq!(c3.last().unwrap().threshold_mm, 6.0);
}

#[test]
fn operating_curve_falls_as_the_warning_threshold_rises() {
    let mut rng = crate::rng::Rng::new(7);
    let a: Vec<f64> = (0..20_000).map(|_| 3.0 * rng.normal()).collect();
    let e: Vec<f64> = a.iter().map(|x| 0.9 * x + 0.8 * rng.normal()).collect();
    let p = slot_peaks(&a, &e, Slot::from_time(0.25, 20.0).unwrap()).unwrap();
    for t in [1.0, 3.0, 5.0] {
        let c = operating_curve(&p, t).unwrap();
        for pair in c.windows(2) {
            assert!(pair[1].threshold_mm > pair[0].threshold_mm);
            assert!(pair[1].recall <= pair[0].recall, "{t}: {pair:?}");
            assert!(pair[1].false_rate <= pair[0].false_rate, "{t}: {pair:?}");
        }
        // this estimate is informative: it must move both rates
        assert!(
            c[0].recall > c[15].recall && c[0].false_rate > c[15].false_rate,
            "{t}: {c:?}"
        );
    }
    // with no abnormal slot the recall is undefined on every row
    let low = operating_curve(&p, 1e3).unwrap();
    assert!(low.iter().all(|o| o.recall.is_nan() && o.false_rate == 0.0));
}

#[test]
fn warning_report_json_keeps_the_table_keys_and_adds_the_contracts() {
    let (a, e) = slots_from_peaks(&[(7.0, 6.0), (1.0, 6.0), (5.0, 1.0)], 3);
    let r = WarningReport::from_peaks(&slot_peaks(&a, &e, SLOT3).unwrap(), 0.25, 5.0, 0.2).unwrap();
    let v = serde_json::to_value(&r).unwrap();
    let table = serde_json::to_value(r.table).unwrap();
    let obj = v.as_object().unwrap();
    // the thesis table's keys stay at the top level with the same values
    for (k, want) in table.as_object().unwrap() {
        assert_eq!(&obj[k], want, "{k}");
    }
    assert_eq!(obj.len(), table.as_object().unwrap().len() + 2);
    let keys = |x: &serde_json::Value| {
        let mut k: Vec<String> = x.as_object().unwrap().keys().cloned().collect();
        k.sort_unstable();
        k
    };
    assert_eq!(
        keys(&v["grey_zone"]),
        [
            "false_rate_below",
            "margin",
            "recall_above",
            "slots_above",
            "slots_below"
        ]
    );
    assert_eq!(v["grey_zone"]["margin"], 0.2);
    assert_eq!(v["grey_zone"]["slots_above"], 1);
    assert_eq!(v["grey_zone"]["recall_above"], 1.0);
    assert_eq!(v["grey_zone"]["slots_below"], 1);
    assert_eq!(v["grey_zone"]["false_rate_below"], 1.0);
    let curve = v["operating_curve"].as_array().unwrap();
    assert_eq!(curve.len(), OPERATING_CURVE_TENTHS.count());
    for row in curve {
        assert_eq!(keys(row), ["false_rate", "recall", "threshold_mm"]);
        assert!(row["threshold_mm"].is_f64());
    }
    assert_eq!(curve[0]["threshold_mm"], 2.5);
    // and it reads back
    let back: WarningReport = serde_json::from_value(v).unwrap();
    assert_eq!(back, r);
}
