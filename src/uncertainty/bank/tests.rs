use super::*;
use crate::rng::Rng;

fn mass_grid() -> Vec<f64> {
    (0..=160).map(|i| 52_000.0 + 100.0 * i as f64).collect()
}

#[test]
fn thesis_mass_range_needs_three_models() {
    // +-5 % of the nominal mass over 52-68 t (thesis section 4.3, Table 4.4).
    let g = mass_grid();
    let cells = select_cells(&g, |a, b| (g[b] - g[a]).abs() <= 0.05 * g[a]).unwrap();
    assert_eq!(cells.len(), 3, "{cells:?}");
    assert_eq!(cells[0].lo, 52_000.0);
    assert_eq!(cells[2].hi, 68_000.0);
    // The thesis's Table 4.4 borders and first nominal, 57,300 / 62,600 kg
    // and 54,600 kg, come out of the even-cell tie-break.
    assert_eq!((cells[0].hi, cells[1].hi), (57_300.0, 62_600.0));
    assert_eq!(cells[0].nominal, 54_600.0);
    for w in cells.windows(2) {
        assert_eq!(w[0].hi_index, w[1].lo_index, "gap or overlap: {cells:?}");
    }
    for c in &cells {
        assert!(c.lo <= c.nominal && c.nominal <= c.hi);
        for x in &g[c.lo_index..=c.hi_index] {
            assert!((x - c.nominal).abs() <= 0.05 * c.nominal);
        }
    }
}

/// Exhaustive search: every choice of shared borders, each cell checked
/// against the definition directly.
fn brute_force(n: usize, ok: &[Vec<bool>]) -> Option<usize> {
    let feasible = |s: usize, e: usize| (s..=e).any(|a| (s..=e).all(|k| ok[a][k]));
    if n == 1 {
        return feasible(0, 0).then_some(1);
    }
    let inner = n - 2;
    let mut best: Option<usize> = None;
    for mask in 0u32..(1 << inner) {
        let mut borders = vec![0];
        borders.extend((0..inner).filter(|i| mask & (1 << i) != 0).map(|i| i + 1));
        borders.push(n - 1);
        if borders.windows(2).all(|w| feasible(w[0], w[1])) {
            let c = borders.len() - 1;
            best = Some(best.map_or(c, |b: usize| b.min(c)));
        }
    }
    best
}

#[test]
fn selection_is_minimal_against_brute_force() {
    let mut rng = Rng::new(11);
    for trial in 0..300 {
        let n = 1 + trial % 9;
        let g: Vec<f64> = (0..n).map(|i| i as f64).collect();
        // Random validity intervals around each nominal, sometimes with holes.
        let ok: Vec<Vec<bool>> = (0..n)
            .map(|a: usize| {
                let l = a.saturating_sub((rng.uniform() * 3.0) as usize);
                let r = (a + (rng.uniform() * 3.0) as usize).min(n - 1);
                (0..n).map(|b| b >= l && b <= r && rng.uniform() > 0.05).collect()
            })
            .collect();
        let got = select_cells(&g, |a, b| ok[a][b]);
        match (brute_force(n, &ok), got) {
            (Some(want), Ok(cells)) => {
                assert_eq!(cells.len(), want, "trial {trial}");
                assert_eq!(cells[0].lo_index, 0);
                assert_eq!(cells.last().map(|c| c.hi_index), Some(n - 1));
                for w in cells.windows(2) {
                    assert_eq!(w[0].hi_index, w[1].lo_index);
                }
                for c in &cells {
                    assert!((c.lo_index..=c.hi_index).all(|k| ok[c.nominal_index][k]));
                    assert!(c.lo_index <= c.nominal_index && c.nominal_index <= c.hi_index);
                }
            }
            (None, Err(BankError::Uncovered { .. })) => {}
            (want, got) => panic!("trial {trial}: brute force {want:?}, got {got:?}"),
        }
    }
}

#[test]
fn bad_grids_are_refused() {
    assert!(matches!(select_cells(&[], |_, _| true), Err(BankError::InvalidGrid(_))));
    assert!(matches!(
        select_cells(&[1.0, 1.0], |_, _| true),
        Err(BankError::InvalidGrid(_))
    ));
    let r = select_cells(&[0.0, 1.0, 2.0], |a, b| a == b);
    assert!(matches!(r, Err(BankError::Uncovered { lo, hi }) if lo == 0.0 && hi == 1.0));
}

fn thesis_bank() -> Bank {
    let g = mass_grid();
    let mass = select_cells(&g, |a, b| (g[b] - g[a]).abs() <= 0.05 * g[a]).unwrap();
    // 0-75 m/s (0-270 km/h) in 2.5 m/s steps, each model good for +-5 m/s.
    let sg: Vec<f64> = (0..=30).map(|i| 2.5 * i as f64).collect();
    let speed = select_cells(&sg, |a, b| (sg[b] - sg[a]).abs() <= 5.0).unwrap();
    Bank::from_axes(&mass, &speed, |i, j| format!("m{i}_s{j}.json"))
}

#[test]
fn bank_covers_its_range_without_gaps_or_overlaps() {
    let bank = thesis_bank();
    bank.validate().unwrap();
    let (m0, m1) = (52_000.0, 68_000.0);
    let (v0, v1) = (0.0, 75.0);
    let borders_m: Vec<f64> = bank.cells.iter().flat_map(|c| c.mass_kg).collect();
    let borders_v: Vec<f64> = bank.cells.iter().flat_map(|c| c.speed_mps).collect();
    for i in 0..=200 {
        for j in 0..=150 {
            let m = m0 + (m1 - m0) * i as f64 / 200.0;
            let v = v0 + (v1 - v0) * j as f64 / 150.0;
            let k = bank
                .select(m, v, "A")
                .unwrap_or_else(|| panic!("gap at {m} kg, {v} m/s"));
            let c = &bank.cells[k];
            assert!(c.mass_kg[0] <= m && m <= c.mass_kg[1] && c.speed_mps[0] <= v && v <= c.speed_mps[1]);
            let on_border = borders_m.contains(&m) || borders_v.contains(&v);
            let holders = bank
                .cells
                .iter()
                .filter(|c| c.mass_kg[0] <= m && m <= c.mass_kg[1] && c.speed_mps[0] <= v && v <= c.speed_mps[1])
                .count();
            assert!(on_border || holders == 1, "overlap at {m} kg, {v} m/s");
        }
    }
    assert_eq!(bank.select(51_999.0, 10.0, "A"), None);
    assert_eq!(bank.select(60_000.0, 75.1, "A"), None);
    assert_eq!(bank.select(f64::NAN, 10.0, "A"), None);
}

#[test]
fn blend_weights_sum_to_one_and_are_continuous() {
    let bank = thesis_bank();
    let value = |w: &[(usize, f64)]| w.iter().map(|&(i, x)| x * (1.0 + (i * i) as f64)).sum::<f64>();
    let zone = 2.0;
    let step = 1e-3;
    let max_jump = |i: usize| 1.0 + (i * i) as f64;
    let bound = max_jump(bank.cells.len()) * step / zone * 1.01 + 1e-12;
    for m in [52_000.0, 57_000.0, 60_000.0, 68_000.0] {
        let mut prev: Option<f64> = None;
        let mut v = 0.0;
        while v <= 75.0 {
            let w = bank.blend(m, v, zone, "A").unwrap();
            let sum: f64 = w.iter().map(|p| p.1).sum();
            assert!((sum - 1.0).abs() < 1e-12, "sum {sum} at {v}");
            assert!(w.iter().all(|p| (0.0..=1.0).contains(&p.1)));
            let x = value(&w);
            if let Some(p) = prev {
                assert!((x - p).abs() <= bound, "jump {} at {m} kg {v} m/s", x - p);
            }
            prev = Some(x);
            v += step;
        }
    }
    // Hard switching away from borders, half-half on a border.
    let k = bank.select(60_000.0, 30.0, "A").unwrap();
    let mid = 0.5 * (bank.cells[k].speed_mps[0] + bank.cells[k].speed_mps[1]);
    assert_eq!(
        *bank.blend(60_000.0, mid, zone, "A").unwrap(),
        [(bank.select(60_000.0, mid, "A").unwrap(), 1.0)]
    );
    let b = bank.cells[k].speed_mps[0];
    if b > 0.0 {
        let w = bank.blend(60_000.0, b, zone, "A").unwrap();
        assert_eq!(w.len(), 2);
        assert!((w[0].1 - 0.5).abs() < 1e-12 && (w[1].1 - 0.5).abs() < 1e-12);
    }
    assert_eq!(bank.blend(60_000.0, 80.0, zone, "A"), None);
}

#[test]
fn without_a_zone_the_blender_gives_the_cell_holding_the_speed() {
    // Against the definition: of the cells holding the condition, the one
    // with the highest lower speed (the upper on a shared border); none
    // outside the row, for a NaN speed or a mass outside the bank. Masses
    // are cell centres, away from the mass borders.
    let bank = thesis_bank();
    let mut speeds: Vec<f64> = bank.cells.iter().flat_map(|c| c.speed_mps).collect();
    speeds.extend((0..=8000).map(|k| -1.0 + k as f64 * 0.01));
    speeds.push(f64::NAN);
    let mut masses: Vec<f64> = bank.cells.iter().map(|c| 0.5 * (c.mass_kg[0] + c.mass_kg[1])).collect();
    masses.dedup();
    masses.push(10.0);
    for m in masses {
        for &v in &speeds {
            let holding = (0..bank.cells.len())
                .filter(|&i| {
                    let c = &bank.cells[i];
                    c.mass_kg[0] <= m && m <= c.mass_kg[1] && c.speed_mps[0] <= v && v <= c.speed_mps[1]
                })
                .max_by(|&a, &b| bank.cells[a].speed_mps[0].total_cmp(&bank.cells[b].speed_mps[0]));
            let picked = bank.blend(m, v, 0.0, "A").map(|w| w.to_vec());
            assert_eq!(picked, holding.map(|c| vec![(c, 1.0)]), "{m} kg, {v} m/s");
            assert_eq!(bank.select(m, v, "A"), holding, "{m} kg, {v} m/s");
        }
    }
}

#[test]
fn bank_json_round_trips_and_is_validated() {
    let bank = thesis_bank();
    let text = serde_json::to_string(&bank).unwrap();
    assert!(text.contains(r#""kind":"grid""#));
    for key in ["model", "mass_kg", "speed_mps", "nominal_mass_kg", "nominal_speed_mps"] {
        assert!(text.contains(&format!("\"{key}\"")), "{key}");
    }
    assert_eq!(Bank::from_json_str(&text).unwrap(), bank);
    let mut gap = bank.clone();
    gap.cells[1].speed_mps[0] += 1.0;
    let gap_text = serde_json::to_string(&gap).unwrap();
    assert!(matches!(
        Bank::from_json_str(&gap_text),
        Err(BankError::NotContiguous { axis: "speed", .. })
    ));
    let mut outside = bank;
    outside.cells[0].nominal_mass_kg = 1.0;
    assert!(matches!(outside.validate(), Err(BankError::InvalidCell { .. })));
    for bad in ["../model.json", "sub/model.json", "", ".hidden.json"] {
        let mut escape = thesis_bank();
        escape.cells[0].model = bad.into();
        let e = Bank::from_json_str(&serde_json::to_string(&escape).unwrap()).unwrap_err();
        assert!(
            matches!(&e, BankError::InvalidCell { why, .. } if why.starts_with("model file name")),
            "{bad:?}: {e}"
        );
    }
    assert!(matches!(Bank::from_json_str("{"), Err(BankError::Json(_))));
}

/// A band accuracy of `rms` mm in every D1 band, for I_ll.
fn flat_accuracy(rms: f64) -> BandAccuracy {
    let bands = d1_bands();
    BandAccuracy {
        rms_mm: [("I_ll".to_string(), vec![rms; bands.len()])].into(),
        wavelength_m: bands,
        validated_m: 2000.0,
    }
}

#[test]
fn banks_load_with_and_without_band_accuracy() {
    // a bank.json written before band accuracies existed
    let old = r#"{"kind": "grid", "cells": [{"model": "a.json", "mass_kg": [0, 1e6], "speed_mps": [0, 100],
        "nominal_mass_kg": 52000, "nominal_speed_mps": 20}]}"#;
    let bank = Bank::from_json_str(old).unwrap();
    assert_eq!(bank.cells[0].band_accuracy, None);
    // and written again without the key, as older readers expect
    assert!(!serde_json::to_string(&bank).unwrap().contains("band_accuracy"));
    let mut with = bank.clone();
    with.cells[0].band_accuracy = Some(flat_accuracy(0.2));
    let text = serde_json::to_string(&with).unwrap();
    assert!(text.contains("band_accuracy"));
    assert_eq!(Bank::from_json_str(&text).unwrap(), with);
    // refused: values that could not weight a fusion, each naming the cell
    let bad = |edit: fn(&mut BandAccuracy), says: &str| {
        let mut b = with.clone();
        edit(b.cells[0].band_accuracy.as_mut().unwrap());
        let e = Bank::from_json_str(&serde_json::to_string(&b).unwrap()).unwrap_err();
        assert!(
            matches!(&e, BankError::InvalidCell { model, why } if model == "a.json" && why.contains(says)),
            "{says}: {e}"
        );
    };
    bad(|a| a.rms_mm.get_mut("I_ll").unwrap()[3] = 0.0, "positive");
    bad(|a| a.rms_mm.get_mut("I_ll").unwrap()[3] = -0.1, "positive");
    bad(
        |a| a.rms_mm.get_mut("I_ll").unwrap().truncate(31),
        "31 values for 32 bands",
    );
    bad(|a| a.wavelength_m[2] = [3.0, 25.0], "not a [long, short]");
    bad(|a| a.wavelength_m.swap(1, 2), "overlaps");
    bad(|a| a.wavelength_m.clear(), "no bands");
    bad(|a| a.validated_m = 0.0, "validated_m");
}

#[test]
fn d1_bands_tile_d1_evenly_in_wavenumber() {
    let b = d1_bands();
    assert_eq!(b.len(), D1_BANDS);
    assert!((b[0][0] - 25.0).abs() < 1e-9 && (b[D1_BANDS - 1][1] - 3.0).abs() < 1e-9);
    let width = 1.0 / b[0][1] - 1.0 / b[0][0];
    for w in b.windows(2) {
        assert!((w[0][1] - w[1][0]).abs() < 1e-12, "contiguous");
        assert!((1.0 / w[1][1] - 1.0 / w[1][0] - width).abs() < 1e-12, "equal widths");
    }
    // density: the band's variance over its width, none outside
    let a = flat_accuracy(0.3);
    assert!((a.density("I_ll", 0.1).unwrap() - 0.09 / width).abs() < 1e-12);
    assert_eq!(a.density("I_ll", 1.0 / 30.0), None);
    assert_eq!(a.density("I_e", 0.1), None);
}

#[test]
fn band_rms_finds_a_sinusoid_in_its_band() {
    // amplitude 2 mm at 10 m plus 0.5 mm at 4 m (RMS 1.414 and 0.354 mm),
    // and a long wave at 60 m (outside D1) that must not leak in
    let dx = 0.25;
    let n = 8000;
    let x: Vec<f64> = (0..n)
        .map(|i| {
            let s = i as f64 * dx;
            let w = |l: f64, a: f64| a * (2.0 * std::f64::consts::PI * s / l).sin();
            w(10.0, 2.0) + w(4.0, 0.5) + w(60.0, 5.0)
        })
        .collect();
    let bands = d1_bands();
    let rms = band_rms(&x, dx, &bands);
    let of = |l: f64| {
        bands
            .iter()
            .position(|[a, b]| 1.0 / a <= 1.0 / l && 1.0 / l < 1.0 / b)
            .unwrap()
    };
    let (b10, b4) = (of(10.0), of(4.0));
    // a Hann window spreads a line over three bins, all inside the band here
    assert!((rms[b10] - 2.0 / 2f64.sqrt()).abs() < 0.03, "10 m: {}", rms[b10]);
    assert!((rms[b4] - 0.5 / 2f64.sqrt()).abs() < 0.01, "4 m: {}", rms[b4]);
    for (b, r) in rms.iter().enumerate() {
        if b != b10 && b != b4 {
            assert!(*r < 0.02, "band {b}: {r}");
        }
    }
}
