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
