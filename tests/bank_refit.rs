//! `bank refit`: refitting from calibration runs of a changed vehicle
//! (stiffer primary suspension) restores the accuracy the old bank lost,
//! cells without data, or without a held-out run to validate their refit,
//! keep their model files byte for byte (unless unvalidated refits are
//! accepted), refits split across fleet folders merge by summing their Gram
//! matrices, and an estimate names the bank and the cell model behind it.
//! Bad shares and outputs that are not banks are refused before any work.

mod common;
use common::snapshot;
use fleetgeom::banks::refit::{cell_grams, load_bank, refit, RefitError, RefitOptions, Verdict};
use fleetgeom::batch::NoProgress;
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{write_to_fleet, Recording, Track};
use fleetgeom::ident::fit::{prepare, FitConfig, MIN_SPEED_MPS};
use fleetgeom::ident::{fit, Structure};
use fleetgeom::kernel::gram::{naive_gram, LagGram};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{synthesize, Spectrum, SynthConfig};
use fleetgeom::uncertainty::{Bank, BankCell, BankKind};
use fleetgeom::vehicle::{preset, VehicleParams};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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
        from_m: Some(150.0),
        ..FitConfig::default()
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
        band_accuracy: None,
        leading_end: None,
    };
    let bank = Bank {
        kind: BankKind::Grid,
        cells: vec![cell("slow.json", 15.0, 30.0, 22.0), cell("fast.json", 30.0, 60.0, 40.0)],
    };
    std::fs::write(dir.join("bank.json"), serde_json::to_string(&bank).unwrap()).unwrap();
    old.save(&dir.join("slow.json")).unwrap();
    old.save(&dir.join("fast.json")).unwrap();
}

fn options(holdout: f64, dry_run: bool, accept_unvalidated: bool) -> RefitOptions {
    RefitOptions {
        holdout,
        seed: 3,
        dry_run,
        accept_unvalidated,
    }
}

/// The old bank (both cells fitted on the old car) and calibration runs of
/// the changed car, all slow: the fast cell gets no data. Runs alternate
/// between `fleet_a` and `fleet_b`; `fleet_all` holds them all.
struct Setup {
    dir: tempfile::TempDir,
    old_model: fleetgeom::ident::Model,
    old_car: VehicleParams,
    track: Track,
}

impl Setup {
    fn new() -> Setup {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let old_car = preset("e2").unwrap();
        let mut new_car = old_car.clone();
        new_car.primary.kz *= 3.0;
        new_car.primary.ky *= 3.0;
        let t = track(11);
        let old_model = fit_one(&run(&t, &old_car, 22.0, "2026-11-01", "before", 1));
        write_bank(&d.join("bank"), &old_model);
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
        Setup {
            dir,
            old_model,
            old_car,
            track: t2,
        }
    }

    fn path(&self, p: &str) -> PathBuf {
        self.dir.path().join(p)
    }

    fn bytes(&self, p: &str) -> Vec<u8> {
        std::fs::read(self.path(p)).unwrap()
    }
}

fn read_fleet(root: &Path) -> Vec<(String, Recording)> {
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
}

#[test]
fn refit_restores_accuracy_after_a_suspension_change_and_grams_merge_by_sum() {
    let s = Setup::new();
    let rep = refit(
        &s.path("fleet_all"),
        &s.path("bank"),
        &s.path("bank_new"),
        &options(0.34, false, false),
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
    let before = run(&s.track, &s.old_car, 23.0, "2026-11-02", "before-check", 99);
    let (rep0, _) = fleetgeom::assess::validate::validate(
        &s.old_model,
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
    assert_eq!(slow.verdict, Verdict::Improved);
    assert!(slow.changed && slow.held_out_runs > 0, "{slow:?}");
    let fast = &rep.cells[1];
    assert!(
        matches!(fast.verdict, Verdict::NotEnoughData { needed } if fast.samples < needed),
        "{fast:?}"
    );
    assert!(!fast.changed);
    assert_eq!(
        s.bytes("bank/fast.json"),
        s.bytes("bank_new/fast.json"),
        "a cell without data keeps its model file byte for byte"
    );
    assert_ne!(s.bytes("bank/slow.json"), s.bytes("bank_new/slow.json"));
    // The report, printed and in bank.json, says what changed and why.
    let table = rep.table();
    let row = |m: &str| table.lines().find(|l| l.starts_with(m)).unwrap().to_string();
    assert!(
        row("slow.json").contains("changed") && row("slow.json").contains(&format!("{n:.3}")),
        "{table}"
    );
    assert!(
        row("fast.json").contains("kept") && row("fast.json").contains("not enough data"),
        "{table}"
    );
    assert!(table.contains("1 of 2 cells changed, 1 kept"), "{table}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(s.path("bank_new/bank.json")).unwrap()).unwrap();
    let cells = &json["provenance"]["report"]["cells"];
    assert_eq!(cells[0]["verdict"], "improved");
    assert_eq!(cells[0]["changed"], true);
    assert_eq!(cells[0]["held_out_runs"], slow.held_out_runs);
    assert_eq!(cells[1]["verdict"], "not_enough_data");
    assert_eq!(cells[1]["changed"], false);
    assert_eq!(json["provenance"]["accept_unvalidated"], false);
    // Dry run writes nothing.
    refit(
        &s.path("fleet_all"),
        &s.path("bank"),
        &s.path("bank_dry"),
        &options(0.34, true, false),
        &CpuBackend,
    )
    .unwrap();
    assert!(!s.path("bank_dry").exists());
    // Split refits merge: Gram(A) + Gram(B) = Gram(A and B).
    let lb = load_bank(&s.path("bank")).unwrap();
    let ga = cell_grams(&lb, &read_fleet(&s.path("fleet_a"))).unwrap();
    let gb = cell_grams(&lb, &read_fleet(&s.path("fleet_b"))).unwrap();
    let gall = cell_grams(&lb, &read_fleet(&s.path("fleet_all"))).unwrap();
    for ((a, b), all) in ga.iter().zip(&gb).zip(&gall) {
        let mut sum = a.clone();
        sum.merge(b);
        assert_eq!(sum.rows, all.rows);
        let scale = all.g.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
        for (x, y) in sum.g.iter().zip(&all.g) {
            assert!((x - y).abs() <= 1e-12 * scale, "{x} vs {y}");
        }
    }
    estimates_name_the_bank_and_cell_model(&s);
}

/// After the refit: an estimate made with the new bank names the bank and
/// the cell model file that produced it (and is that model's estimate, not
/// the old bank's), and the nightly summary names each run's cell models.
fn estimates_name_the_bank_and_cell_model(s: &Setup) {
    let rec_path = fleetgeom::data::scan_fleet(&s.path("fleet_all"), &Default::default())
        .unwrap()
        .entries[0]
        .path
        .clone();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args(["estimate", "--model"])
        .arg(s.path("bank_new"))
        .arg("--data")
        .arg(&rec_path)
        .arg("--out")
        .arg(s.path("est"))
        .args(["--device", "cpu", "--quiet"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let file = s.path("est").join(rec_path.file_name().unwrap());
    let mut t = fleetgeom::data::table::Table::read(&file, None, &[]).unwrap();
    let cell = s.path("bank_new").join("slow.json");
    assert_eq!(t.meta["model"], cell.display().to_string(), "bank folder and cell file");
    let rec = fleetgeom::data::read_recording(&rec_path, fleetgeom::data::Projection::NoTruth).unwrap();
    let want = |bank: &str| {
        let m = fleetgeom::ident::Model::load(&s.path(bank).join("slow.json")).unwrap();
        m.estimate(&rec, "r").unwrap().values[0].clone()
    };
    let got = t.take(fleetgeom::ident::Output::LatLeft.estimate_column()).unwrap();
    let same =
        |a: &[f64], b: &[f64]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x == y || (x.is_nan() && y.is_nan()));
    assert!(same(&got, &want("bank_new")), "the estimate is the named model's");
    assert!(
        !same(&got, &want("bank")),
        "and not the old bank's model of the same name"
    );
    // The nightly summary: each run's models are cells of the bank it was given.
    let cfg = fleetgeom::nightly::NightlyConfig {
        network: None,
        fleet: s.path("fleet_all"),
        bank: s.path("bank_new"),
        out: s.path("nights"),
        filter: Default::default(),
        limits: None,
        params: Default::default(),
    };
    fleetgeom::nightly::run_nightly(&cfg, &CpuBackend, &NoProgress).unwrap();
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(s.path("nights/2026-12-01/summary.json")).unwrap()).unwrap();
    let runs = summary["runs_used"].as_array().unwrap();
    assert!(!runs.is_empty(), "{summary}");
    for r in runs {
        let models: BTreeMap<String, f64> = serde_json::from_value(r["models"].clone()).unwrap();
        assert_eq!(models.keys().collect::<Vec<_>>(), ["slow.json"], "{r}");
    }
}

/// The per-cell Grams against the plain definition, built here the long
/// way: each sample goes to the cell `Bank::select` names at its speed (none
/// below the minimum speed), each maximal stretch of one cell is divided by
/// that cell's scales, and its Gram is Phi' Phi (`naive_gram`), summed per
/// cell. The run crosses the bank's 30 m/s border both ways and stops, so
/// stretches begin and end inside it. Both ways in time: a model fitted on
/// time-reversed data sums each stretch reversed.
#[test]
fn cell_grams_are_the_plain_grams_of_each_cells_stretches() {
    for reverse in [false, true] {
        plain_grams_of_each_cells_stretches(reverse);
    }
}

fn plain_grams_of_each_cells_stretches(reverse: bool) {
    let dir = tempfile::tempdir().unwrap();
    let car = preset("e2").unwrap();
    let t = track(21);
    write_bank(
        &dir.path().join("bank"),
        &fit_one(&run(&t, &car, 22.0, "2026-11-01", "fit", 1)),
    );
    let mut lb = load_bank(&dir.path().join("bank")).unwrap();
    for m in &mut lb.models {
        m.reverse = reverse;
    }
    let varied = simulate(
        &t,
        &car,
        &RunConfig {
            speed_points: Some(vec![
                [30.0, 24.0],
                [500.0, 34.0],
                [900.0, 26.0],
                [1200.0, 0.0],
                [1300.0, 32.0],
                [2130.0, 27.0],
            ]),
            start_m: 30.0,
            length_m: 2100.0,
            sample_rate_hz: 20.0,
            seed: 5,
            date: "2026-12-02".into(),
            run_id: "varied".into(),
            vehicle_id: "v-varied".into(),
            line: "cal".into(),
            ..Default::default()
        },
    )
    .unwrap();
    let recs = vec![
        ("varied".to_string(), varied),
        ("steady".to_string(), run(&t, &car, 23.0, "2026-12-02", "steady", 6)),
    ];
    let got = cell_grams(&lb, &recs).unwrap();
    let m0 = &lb.models[0];
    let (ny, nu) = (m0.outputs.len(), m0.model_inputs());
    let max_lag = m0.structure.max_lag(ny, nu);
    let mut want: Vec<LagGram> = lb.models.iter().map(|_| LagGram::new(ny + nu, max_lag)).collect();
    for (name, r) in &recs {
        let p = prepare(r, &m0.inputs, &m0.outputs, m0.grid(), m0.target_band, true, name).unwrap();
        let y = p.y.as_ref().unwrap();
        let cell: Vec<Option<usize>> = p
            .speed
            .iter()
            .map(|&v| {
                (v >= MIN_SPEED_MPS)
                    .then(|| lb.bank.select(r.meta.mass_kg, v, "A"))
                    .flatten()
            })
            .collect();
        let mut start = 0;
        for k in 1..=cell.len() {
            if k < cell.len() && cell[k] == cell[start] {
                continue;
            }
            if let Some(c) = cell[start] {
                let sc = &lb.models[c].scales;
                let cut = |ch: &[f64], s: f64| {
                    let mut v: Vec<f64> = ch[start..k].iter().map(|v| v / s).collect();
                    if reverse {
                        v.reverse();
                    }
                    v
                };
                let z: Vec<Vec<f64>> = y
                    .iter()
                    .zip(&sc.outputs)
                    .map(|(ch, s)| cut(ch, *s))
                    .chain(p.u.iter().zip(&sc.inputs).map(|(ch, s)| cut(ch, *s)))
                    .collect();
                want[c].merge(&naive_gram(&z.iter().map(Vec::as_slice).collect::<Vec<_>>(), max_lag));
            }
            start = k;
        }
    }
    assert!(
        want[0].segments >= 3 && want[1].segments >= 1,
        "stretches in both cells, the stop splitting the slow ones: {} and {}",
        want[0].segments,
        want[1].segments
    );
    for (c, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!((g.rows, g.segments), (w.rows, w.segments), "cell {c}");
        let scale = w.g.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
        for (k, (a, b)) in g.g.iter().zip(&w.g).enumerate() {
            assert!(
                (a - b).abs() <= 1e-12 * scale,
                "cell {c} entry {k} (reverse {reverse}): {a} vs {b}"
            );
        }
    }
}

#[test]
fn a_cell_without_held_out_runs_keeps_its_model_unless_unvalidated_refits_are_accepted() {
    let s = Setup::new();
    // No run held out: the slow cell has data but nothing to validate its refit on.
    let kept = refit(
        &s.path("fleet_all"),
        &s.path("bank"),
        &s.path("kept"),
        &options(0.0, false, false),
        &CpuBackend,
    )
    .unwrap();
    let slow = &kept.cells[0];
    assert_eq!(slow.verdict, Verdict::NoHeldOut, "{slow:?}");
    assert!(!slow.changed && slow.held_out_runs == 0 && slow.samples > 0);
    assert_eq!((slow.old_d1_rms_mm, slow.new_d1_rms_mm), (None, None));
    for cell in ["slow.json", "fast.json"] {
        assert_eq!(
            s.bytes(&format!("bank/{cell}")),
            s.bytes(&format!("kept/{cell}")),
            "{cell}: kept byte for byte"
        );
    }
    assert!(
        kept.table().contains("0 of 2 cells changed, 2 kept"),
        "{}",
        kept.table()
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(s.path("kept/bank.json")).unwrap()).unwrap();
    assert_eq!(json["provenance"]["report"]["cells"][0]["verdict"], "no_held_out_run");
    // Asked for: the unvalidated refit replaces the model, and says so.
    let accepted = refit(
        &s.path("fleet_all"),
        &s.path("bank"),
        &s.path("accepted"),
        &options(0.0, false, true),
        &CpuBackend,
    )
    .unwrap();
    let slow = &accepted.cells[0];
    assert_eq!(slow.verdict, Verdict::AcceptedUnvalidated);
    assert!(slow.changed);
    assert_ne!(s.bytes("bank/slow.json"), s.bytes("accepted/slow.json"));
    assert_eq!(s.bytes("bank/fast.json"), s.bytes("accepted/fast.json"));
}

#[test]
fn bad_shares_and_outputs_that_are_not_a_bank_are_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // A bank folder that is never read: every refusal comes first.
    std::fs::create_dir_all(d.join("bank")).unwrap();
    std::fs::write(d.join("bank/bank.json"), b"not read").unwrap();
    std::fs::create_dir_all(d.join("fleet")).unwrap();
    let go = |out: &Path, holdout: f64| {
        refit(
            &d.join("fleet"),
            &d.join("bank"),
            out,
            &options(holdout, false, false),
            &CpuBackend,
        )
        .expect_err("refused")
    };
    for h in [f64::NAN, -0.1, 0.95, f64::INFINITY] {
        let e = go(&d.join("new"), h);
        assert!(
            matches!(e, RefitError::Holdout(x) if x.to_bits() == h.to_bits()),
            "{h}: {e}"
        );
        assert!(e.to_string().contains("holdout"), "{e}");
    }
    // An unrelated folder, a file, and the old bank itself.
    let thesis = d.join("thesis");
    std::fs::create_dir_all(thesis.join("figures")).unwrap();
    std::fs::write(thesis.join("thesis.tex"), b"\\chapter{Banks}").unwrap();
    std::fs::write(thesis.join("figures/sigma.svg"), b"<svg/>").unwrap();
    let file = d.join("notes.txt");
    std::fs::write(&file, b"keep me").unwrap();
    let before = snapshot(d);
    for (out, says) in [
        (thesis.clone(), "bank.json"),
        (file.clone(), "not a folder"),
        (d.join("bank"), "holds the input"),
        (d.to_path_buf(), "holds the input"),
    ] {
        let e = go(&out, 0.2);
        assert!(matches!(e, RefitError::Output(_)), "{}: {e}", out.display());
        assert!(e.to_string().contains(says), "{}: {e}", out.display());
        assert_eq!(
            snapshot(d),
            before,
            "{}: nothing changed, renamed or added",
            out.display()
        );
    }
}
