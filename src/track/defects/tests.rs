use super::*;
use crate::track::serde_test::{parse, V};
use crate::track::synth::{synthesize, SynthConfig};
use crate::track::Spectrum;
use std::collections::BTreeMap;

fn flat(length_m: f64, dx: f64) -> Track {
    let n = (length_m / dx).round() as usize + 1;
    Track {
        x0: 0.0,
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

fn argmin(v: &[f64]) -> usize {
    (0..v.len()).min_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap_or(0)
}

#[test]
fn planted_dip_has_its_depth_and_chainage_on_a_random_track() {
    let base = synthesize(&SynthConfig::new(Spectrum::Fra4, 3000.0, 9)).expect("valid");
    let mut t = base.clone();
    let dip = Defect::Dip {
        chainage_m: 1500.0,
        length_m: 10.0,
        depth_mm: 12.0,
        rail: Rail::Both,
    };
    apply_defects(&mut t, &[dip]).expect("inside the track");
    let diff: Vec<f64> = (0..t.len()).map(|i| t.vert_left[i] - base.vert_left[i]).collect();
    let i = argmin(&diff);
    assert!((t.x(i) - 1500.0).abs() <= t.dx / 2.0, "bottom at {}", t.x(i));
    assert!((diff[i] + 12.0).abs() < 1e-9, "depth {}", diff[i]);
    // Quarter length from the centre the cosine dip is at half depth.
    let q = ((1502.5 - t.x0) / t.dx).round() as usize;
    assert!((diff[q] + 6.0).abs() < 1e-9, "{}", diff[q]);
    // Nothing changes outside the defect or on the lateral channels.
    for j in 0..t.len() {
        if (t.x(j) - 1500.0).abs() >= 5.0 {
            assert_eq!(t.vert_left[j], base.vert_left[j]);
            assert_eq!(t.vert_right[j], base.vert_right[j]);
        }
        assert_eq!(t.lat_left[j], base.lat_left[j]);
    }
}

#[test]
fn level_gauge_alignment_relations_of_one_sided_defects() {
    let mut t = flat(100.0, 0.25);
    let defects = [
        Defect::Dip {
            chainage_m: 20.0,
            length_m: 4.0,
            depth_mm: 8.0,
            rail: Rail::Left,
        },
        Defect::LateralKink {
            chainage_m: 50.0,
            length_m: 6.0,
            amplitude_mm: 5.0,
            rail: Rail::Both,
        },
        Defect::LateralKink {
            chainage_m: 60.0,
            length_m: 6.0,
            amplitude_mm: 3.0,
            rail: Rail::Right,
        },
        Defect::Twist {
            chainage_m: 80.0,
            length_m: 12.0,
            depth_mm: 6.0,
            rail: Rail::Right,
        },
    ];
    apply_defects(&mut t, &defects).expect("inside");
    let at = |x: f64| ((x - t.x0) / t.dx).round() as usize;
    let level = |i: usize| t.vert_left[i] - t.vert_right[i];
    let long_level = |i: usize| 0.5 * (t.vert_left[i] + t.vert_right[i]);
    let gauge = |i: usize| t.lat_left[i] - t.lat_right[i];
    let alignment = |i: usize| 0.5 * (t.lat_left[i] + t.lat_right[i]);
    // Left-rail dip: level -8, longitudinal level -4.
    assert!((level(at(20.0)) + 8.0).abs() < 1e-12);
    assert!((long_level(at(20.0)) + 4.0).abs() < 1e-12);
    // Kink on both rails: alignment 5, gauge untouched.
    assert!((alignment(at(50.0)) - 5.0).abs() < 1e-12);
    assert_eq!(gauge(at(50.0)), 0.0);
    // Right rail moved 3 mm left: gauge -3, alignment 1.5.
    assert!((gauge(at(60.0)) + 3.0).abs() < 1e-12);
    assert!((alignment(at(60.0)) - 1.5).abs() < 1e-12);
    // Twist of the right rail: level ramps to +6 with 2*6/12 = 1 mm/m.
    assert!((level(at(80.0)) - 6.0).abs() < 1e-12);
    let slope = (level(at(77.0)) - level(at(75.0))) / 2.0;
    assert!((slope - 1.0).abs() < 1e-12, "twist {slope} mm/m");
    assert_eq!(level(at(86.0)), 0.0);
}

#[test]
fn bad_defects_are_rejected_and_leave_the_track_alone() {
    let good = Defect::Dip {
        chainage_m: 50.0,
        length_m: 5.0,
        depth_mm: 3.0,
        rail: Rail::Both,
    };
    let cases = [
        Defect::Dip {
            chainage_m: 50.0,
            length_m: 0.0,
            depth_mm: 3.0,
            rail: Rail::Both,
        },
        Defect::Twist {
            chainage_m: 50.0,
            length_m: 5.0,
            depth_mm: 3.0,
            rail: Rail::Both,
        },
        Defect::LateralKink {
            chainage_m: 50.0,
            length_m: 5.0,
            amplitude_mm: f64::NAN,
            rail: Rail::Left,
        },
    ];
    for bad in cases {
        let mut t = flat(100.0, 0.5);
        let err = apply_defects(&mut t, &[good.clone(), bad]).expect_err("rejected");
        assert!(matches!(err, TrackError::InvalidDefect { index: 1, .. }), "{err}");
        assert_eq!(t, flat(100.0, 0.5));
    }
    let mut t = flat(100.0, 0.5);
    let far = Defect::Dip {
        chainage_m: 5000.0,
        length_m: 5.0,
        depth_mm: 3.0,
        rail: Rail::Both,
    };
    let err = apply_defects(&mut t, &[far]).expect_err("outside");
    assert!(err.to_string().contains("5000"), "{err}");
}

#[test]
fn scenario_file_shape_deserializes() {
    let dip: Defect = parse(&[
        ("kind", V::S("dip")),
        ("chainage_m", V::N(1500.0)),
        ("length_m", V::N(10.0)),
        ("depth_mm", V::N(12.0)),
        ("rail", V::S("both")),
    ])
    .expect("the documented example parses");
    assert_eq!(
        dip,
        Defect::Dip {
            chainage_m: 1500.0,
            length_m: 10.0,
            depth_mm: 12.0,
            rail: Rail::Both
        }
    );
    let kink: Defect = parse(&[
        ("kind", V::S("lateral_kink")),
        ("chainage_m", V::N(10.0)),
        ("length_m", V::N(3.0)),
        ("amplitude_mm", V::N(4.0)),
    ])
    .expect("rail defaults to both");
    assert!(matches!(kink, Defect::LateralKink { rail: Rail::Both, .. }));
    let twist: Defect = parse(&[
        ("kind", V::S("twist")),
        ("chainage_m", V::N(10.0)),
        ("length_m", V::N(3.0)),
        ("depth_mm", V::N(4.0)),
        ("rail", V::S("left")),
    ])
    .expect("twist parses");
    assert!(matches!(twist, Defect::Twist { rail: Rail::Left, .. }));
    let typo = parse::<Defect>(&[
        ("kind", V::S("dip")),
        ("chainage_m", V::N(1.0)),
        ("length_m", V::N(1.0)),
        ("depht_mm", V::N(1.0)),
    ]);
    assert!(typo.is_err(), "a misspelt field must not pass silently");
    let unknown_kind = parse::<Defect>(&[("kind", V::S("hump")), ("chainage_m", V::N(1.0))]);
    assert!(unknown_kind.is_err());
}
