//! Growth of isolated defects over three nights, end to end: one simulated
//! line with a 12 m dip that deepens by 4.5 mm a night (20, 24.5, 29 mm)
//! and one of the same size that stays as it is (22 mm), six passes a
//! night at different speeds, positioning offsets and odometry jitter,
//! estimated with one ARX model fitted on another track. The growing dip
//! must be called growing on the second and third nights and the stable
//! one persisting, each with a growth per day within its own threshold of
//! the truth's, the truth's D1 peaks computed here from the planted track.
//!
//! Why 4.5 mm a night: the D1 peak of a 12 m dip is about 0.54 of its
//! depth, and this model recovers about 0.86 of that, so 3 mm a night would
//! show as a rise of 1.4 mm, within one standard error (0.4 mm with these
//! passes) of the rule's 1 mm floor: growing or not by chance. 4.5 mm a
//! night shows as about 2.1 mm, three standard errors clear of it.

use fleetgeom::batch::NoProgress;
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{write_to_fleet, FleetFilter, Recording, Track};
use fleetgeom::ident::{fit, FitConfig};
use fleetgeom::nightly::{run_nightly, NightlyConfig, NightlyParams};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{apply_defects, en_band, synthesize, Band, Defect, Rail, Spectrum, SynthConfig};
use std::collections::BTreeMap;
use std::path::Path;

const GROWING_M: f64 = 350.0;
const STABLE_M: f64 = 650.0;
const START_M: f64 = 50.0;
const RUN_M: f64 = 850.0;
const NIGHTS: [&str; 3] = ["2026-05-04", "2026-05-05", "2026-05-06"];
/// The growing dip's depth per night, mm.
const DEPTHS: [f64; 3] = [20.0, 24.5, 29.0];
const STABLE_MM: f64 = 22.0;

/// Random FRA class 6 track, halved, faded in after 60 m (the simulator
/// starts from equilibrium on level track), with the two dips when given.
fn track(seed: u64, growing_mm: Option<f64>) -> Track {
    let mut cfg = SynthConfig::new(Spectrum::Fra6, 1000.0, seed);
    cfg.wavelength_max_m = 100.0;
    let mut t = synthesize(&cfg).unwrap();
    for c in [&mut t.lat_left, &mut t.lat_right, &mut t.vert_left, &mut t.vert_right] {
        for (i, v) in c.iter_mut().enumerate() {
            let x = i as f64 * t.dx;
            *v *= 0.5 * ((x - 60.0) / 40.0).clamp(0.0, 1.0);
        }
    }
    if let Some(depth) = growing_mm {
        let dip = |chainage_m, depth_mm| Defect::Dip {
            chainage_m,
            length_m: 12.0,
            depth_mm,
            rail: Rail::Both,
        };
        apply_defects(&mut t, &[dip(GROWING_M, depth), dip(STABLE_M, STABLE_MM)]).unwrap();
    }
    t
}

fn run(track: &Track, vehicle: &str, speed: f64, offset_m: f64, seed: u64, date: &str) -> Recording {
    let veh = fleetgeom::vehicle::preset("e2").unwrap();
    let rc = RunConfig {
        speed_mps: Some(speed),
        start_m: START_M,
        length_m: RUN_M,
        sample_rate_hz: 20.0,
        noise_ug_rthz: 30.0,
        odometry_jitter_m: 0.3,
        seed,
        vehicle_id: vehicle.into(),
        line: "l1".into(),
        date: date.into(),
        run_id: format!("run-{seed}"),
        ..RunConfig::default()
    };
    let mut r = simulate(track, &veh, &rc).unwrap();
    if let Some(xr) = r.x_reported.as_mut() {
        xr.iter_mut().for_each(|x| *x += offset_m);
    }
    r
}

/// The D1 peak of the truth's left-rail level within 5 m of `at`, mm.
fn true_d1_peak(t: &Track, at: f64) -> f64 {
    let d1 = en_band(&t.vert_left, t.dx, Band::D1);
    (0..d1.len())
        .filter(|&i| (t.x(i) - at).abs() <= 5.0)
        .map(|i| d1[i])
        .fold(0.0f64, |m, v| if v.abs() > m.abs() { v } else { m })
}

fn csv_rows(path: &Path) -> Vec<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let head: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| head.iter().cloned().zip(l.split(',').map(String::from)).collect())
        .collect()
}

#[test]
fn a_deepening_dip_is_growing_and_a_stable_one_persisting() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let fleet = root.join("fleet");
    let cal = run(&track(99, None), "cal", 25.0, 0.0, 1, "2026-01-01");
    let cfg = FitConfig {
        reverse: true,
        rate_hz: Some(20.0),
        stabilise: true,
        ..FitConfig::default()
    };
    let model = fit(&[("cal".into(), cal)], &cfg, &CpuBackend).unwrap();
    let bank = root.join("model.json");
    model.save(&bank).unwrap();
    let tracks: Vec<Track> = DEPTHS.iter().map(|d| track(7, Some(*d))).collect();
    let speeds = [21.0, 21.8, 22.6, 23.4, 24.2, 25.0, 25.8, 26.6, 27.4, 28.2];
    let offsets = [1.5, -2.0, 0.5, -0.5, 2.5, -1.0, 0.0, 1.0, -1.5, 2.0];
    for (n, date) in NIGHTS.iter().enumerate() {
        for (v, offset) in offsets.iter().enumerate() {
            let seed = 100 * (n as u64 + 1) + v as u64;
            // each car at another speed each night
            let speed = speeds[(v + n) % speeds.len()];
            let r = run(&tracks[n], &format!("v{v}"), speed, *offset, seed, date);
            write_to_fleet(&fleet, &r).unwrap();
        }
    }
    let limits = root.join("limits.toml");
    std::fs::write(
        &limits,
        "[defects]\ngap_tolerance_m = 1.0\n[[defects.speed_bands]]\nmax_speed_kmh = 300.0\n\
         longitudinal_level = { al_mm = 6.0, il_mm = 9.0, ial_mm = 20.0 }\n\
         alignment = { al_mm = 4.0, il_mm = 6.0, ial_mm = 15.0 }\n",
    )
    .unwrap();
    let out = root.join("out");
    let config = NightlyConfig {
        network: None,
        fleet,
        bank,
        out: out.clone(),
        filter: FleetFilter::default(),
        limits: Some(limits),
        params: NightlyParams::default(),
    };
    run_nightly(&config, &CpuBackend, &NoProgress).unwrap();
    let truth: Vec<[f64; 2]> = tracks
        .iter()
        .map(|t| [true_d1_peak(t, GROWING_M), true_d1_peak(t, STABLE_M)])
        .collect();
    // per night, the reported left-rail dip near each planted one (not the
    // overshoot beside it)
    let found: Vec<[BTreeMap<String, String>; 2]> = NIGHTS
        .iter()
        .map(|date| {
            let rows = csv_rows(&out.join(date).join("defects.csv"));
            [GROWING_M, STABLE_M].map(|at| {
                rows.iter()
                    .filter(|r| r["parameter"] == "longitudinal_level_left" && r["peak_mm"].starts_with('-'))
                    .find(|r| (r["peak_m"].parse::<f64>().unwrap() - at).abs() < 5.0)
                    .cloned()
                    .unwrap_or_else(|| panic!("{date}: no level dip near {at} m: {rows:?}"))
            })
        })
        .collect();
    let num = |d: &BTreeMap<String, String>, c: &str| d[c].parse::<f64>().unwrap_or(f64::NAN);
    // what the estimate recovers of a D1 peak of this shape, measured on
    // the stable dip: a rise shows scaled by it
    let gain = (0..3).map(|n| num(&found[n][1], "peak_mm") / truth[n][1]).sum::<f64>() / 3.0;
    assert!((0.6..1.2).contains(&gain), "gain {gain}");
    for (n, date) in NIGHTS.iter().enumerate() {
        for (k, name) in ["growing", "stable"].into_iter().enumerate() {
            let d = &found[n][k];
            let se = num(d, "peak_se_mm");
            // ten passes: a standard error well below a single pass's 0.7 mm
            assert!(se > 0.0 && se < 0.6, "{date} {name}: peak_se_mm {se}");
            if n == 0 {
                assert_eq!(d["status"], "new");
                assert!(num(d, "growth_mm_per_day").is_nan() && num(d, "growth_threshold_mm").is_nan());
                continue;
            }
            let (rate, thr) = (num(d, "growth_mm_per_day"), num(d, "growth_threshold_mm"));
            // nights one day apart: the rise of the truth's |D1 peak| per day,
            // as the estimate recovers it
            let want = gain * (truth[n][k].abs() - truth[n - 1][k].abs());
            println!(
                "{date} {name} dip: peak {} mm (truth {:.2}), se {se}, growth {rate} mm/day (expected {want:.2}), \
                 threshold {thr}: {}",
                d["peak_mm"], truth[n][k], d["status"]
            );
            assert!(
                (rate - want).abs() < thr,
                "{date} {name}: growth {rate}, expected {want:.2}, threshold {thr}"
            );
            let expected = if k == 0 { "growing" } else { "persisting" };
            assert_eq!(d["status"], expected, "{date} {name} dip: {d:?}");
        }
    }
    // what was planted: the growing dip's D1 peak rises night by night, the
    // stable one's stays
    for n in 1..3 {
        let rise = truth[n][0].abs() - truth[n - 1][0].abs();
        assert!(rise > 2.0, "truth's D1 rise {rise} mm");
        assert!((truth[n][1] - truth[0][1]).abs() < 0.01, "the stable dip moved");
    }
}
