//! `bank refit`: refitting from calibration runs of a changed vehicle
//! (stiffer primary suspension) restores the accuracy the old bank lost,
//! cells without data keep their models, and refits split across fleet
//! folders merge by summing their Gram matrices.

use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{write_to_fleet, Recording, Track};
use fleetgeom::ident::fit::FitConfig;
use fleetgeom::ident::{fit, thesis_inputs, thesis_outputs, Structure, TargetBand};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{synthesize, Spectrum, SynthConfig};
use fleetgeom::uncertainty::refit::{cell_grams, load_bank, refit};
use fleetgeom::uncertainty::{Bank, BankCell, BankKind};
use fleetgeom::vehicle::{preset, VehicleParams};
use std::path::Path;

fn track(seed: u64) -> Track {
    let mut t = synthesize(&SynthConfig {
        spectrum: Spectrum::Fra6,
        length_m: 2200.0,
        dx_m: 0.25,
        seed,
        wavelength_min_m: 1.0,
        wavelength_max_m: 60.0,
    })
    .unwrap();
    // Fade in so that every run starts in equilibrium.
    for i in 0..400 {
        let w = i as f64 / 400.0;
        for c in [&mut t.lat_left, &mut t.lat_right, &mut t.vert_left, &mut t.vert_right] {
            c[i] *= w;
        }
    }
    t
}

fn run(t: &Track, v: &VehicleParams, speed: f64, date: &str, id: &str, seed: u64) -> Recording {
    simulate(
        t,
        v,
        &RunConfig {
            speed_mps: Some(speed),
            start_m: 30.0,
            length_m: 2100.0,
            sample_rate_hz: 20.0,
            seed,
            date: date.into(),
            run_id: id.into(),
            vehicle_id: format!("v-{id}"),
            line: "cal".into(),
            ..Default::default()
        },
    )
    .unwrap()
}

fn fit_one(r: &Recording) -> fleetgeom::ident::Model {
    let cfg = FitConfig {
        structure: Structure::Fir { lead: 15, lag: 15 },
        inputs: thesis_inputs(),
        outputs: thesis_outputs(),
        reverse: false,
        from_m: Some(150.0),
        to_m: None,
        rate_hz: None,
        step_m: None,
        target_band: TargetBand::Raw,
        ridge: 0.0,
        detrend: false,
        stabilise: false,
        lpv_orders: None,
    };
    fit(&[("cal".into(), r.clone())], &cfg, &CpuBackend).unwrap()
}

/// A two-cell bank split at 30 m/s; both cells start from the old vehicle's model.
fn write_bank(dir: &Path, old: &fleetgeom::ident::Model) {
    std::fs::create_dir_all(dir).unwrap();
    let cell = |m: &str, lo: f64, hi: f64, nom: f64| BankCell {
        model: m.into(),
        mass_kg: [50_000.0, 60_000.0],
        speed_mps: [lo, hi],
        nominal_mass_kg: 52_000.0,
        nominal_speed_mps: nom,
    };
    let bank = Bank {
        kind: BankKind::Grid,
        cells: vec![cell("slow.json", 15.0, 30.0, 22.0), cell("fast.json", 30.0, 60.0, 40.0)],
    };
    std::fs::write(dir.join("bank.json"), serde_json::to_string(&bank).unwrap()).unwrap();
    old.save(&dir.join("slow.json")).unwrap();
    old.save(&dir.join("fast.json")).unwrap();
}

#[test]
fn refit_restores_accuracy_after_a_suspension_change_and_grams_merge_by_sum() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let old_car = preset("e2").unwrap();
    let mut new_car = old_car.clone();
    new_car.primary.kz *= 3.0;
    new_car.primary.ky *= 3.0;
    let t = track(11);
    let old_model = fit_one(&run(&t, &old_car, 22.0, "2026-11-01", "before", 1));
    write_bank(&d.join("bank"), &old_model);
    // Calibration runs after the change, all slow: the fast cell gets no data.
    let t2 = track(12);
    for (k, s) in [20.0, 22.0, 24.0, 21.0, 23.0, 25.0].iter().enumerate() {
        let root = if k % 2 == 0 {
            d.join("fleet_a")
        } else {
            d.join("fleet_b")
        };
        let r = run(&t2, &new_car, *s, "2026-12-01", &format!("after{k}"), 10 + k as u64);
        write_to_fleet(&root, &r).unwrap();
        write_to_fleet(&d.join("fleet_all"), &r).unwrap();
    }
    let rep = refit(
        &d.join("fleet_all"),
        &d.join("bank"),
        &d.join("bank_new"),
        0.34,
        3,
        false,
        &CpuBackend,
    )
    .unwrap();
    assert!(!rep.held_out.is_empty() && !rep.used.is_empty(), "{:?}", rep);
    let slow = &rep.cells[0];
    let (o, n) = (
        slow.old_d1_rms_mm.expect("held-out score"),
        slow.new_d1_rms_mm.expect("held-out score"),
    );
    // The accuracy the old model had on the car it was fitted for, same track.
    let before = run(&t2, &old_car, 23.0, "2026-11-02", "before-check", 99);
    let (rep0, _) = fleetgeom::assess::validate::validate(
        &old_model,
        "old",
        &[("before".into(), before)],
        &Default::default(),
        &CpuBackend,
    )
    .unwrap();
    let a0 = rep0.channels.values().map(|c| c.d1.rms_mm).sum::<f64>() / 3.0;
    assert!(
        o > 1.05 * a0,
        "the change costs the old model accuracy: {a0:.3} -> {o:.3} mm"
    );
    assert!(
        n < o && n <= 1.1 * a0,
        "refit restores it: old bank {o:.3}, refit {n:.3}, before the change {a0:.3} mm"
    );
    assert_eq!(slow.verdict, "improved");
    assert!(rep.cells[1].verdict.contains("not enough data"), "{:?}", rep.cells[1]);
    let same = std::fs::read(d.join("bank/fast.json")).unwrap() == std::fs::read(d.join("bank_new/fast.json")).unwrap();
    assert!(same, "a cell without data keeps its model file byte for byte");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("bank_new/bank.json")).unwrap()).unwrap();
    assert!(json["provenance"]["report"]["cells"].is_array());
    // Dry run writes nothing.
    refit(
        &d.join("fleet_all"),
        &d.join("bank"),
        &d.join("bank_dry"),
        0.34,
        3,
        true,
        &CpuBackend,
    )
    .unwrap();
    assert!(!d.join("bank_dry").exists());
    // Split refits merge: Gram(A) + Gram(B) = Gram(A and B).
    let lb = load_bank(&d.join("bank")).unwrap();
    let read = |root: &Path| -> Vec<(String, Recording)> {
        let scan = fleetgeom::data::scan_fleet(root, &Default::default()).unwrap();
        scan.entries
            .iter()
            .map(|e| {
                (
                    e.run_id.clone(),
                    fleetgeom::data::read_recording(&e.path, fleetgeom::data::Projection::All).unwrap(),
                )
            })
            .collect()
    };
    let ga = cell_grams(&lb, &read(&d.join("fleet_a")), &CpuBackend).unwrap();
    let gb = cell_grams(&lb, &read(&d.join("fleet_b")), &CpuBackend).unwrap();
    let gall = cell_grams(&lb, &read(&d.join("fleet_all")), &CpuBackend).unwrap();
    for ((a, b), all) in ga.iter().zip(&gb).zip(&gall) {
        let mut sum = a.clone();
        sum.merge(b);
        assert_eq!(sum.rows, all.rows);
        let scale = all.g.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
        for (x, y) in sum.g.iter().zip(&all.g) {
            assert!((x - y).abs() <= 1e-12 * scale, "{x} vs {y}");
        }
    }
}
