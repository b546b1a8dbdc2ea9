//! Tests of the simulator: responses against closed-form references,
//! the run checks, and recordings end to end.

use super::integrate::{integrate, step_for};
use super::*;
use crate::vehicle::{preset, ContactModel, State};
use std::collections::BTreeMap;
use std::f64::consts::TAU;

/// Track whose four channels are `f(channel, x)` in mm.
fn track(len_m: f64, dx: f64, f: impl Fn(usize, f64) -> f64) -> Track {
    let n = (len_m / dx) as usize + 1;
    let ch = |c: usize| (0..n).map(|i| f(c, i as f64 * dx)).collect::<Vec<_>>();
    Track {
        x0: 0.0,
        dx,
        lat_left: ch(0),
        lat_right: ch(1),
        vert_left: ch(2),
        vert_right: ch(3),
        curvature: Vec::new(),
        cant_mm: Vec::new(),
        meta: BTreeMap::new(),
    }
}

/// A few incommensurate sines, mm, amplitude ~`amp`, wavelengths 4-60 m.
fn rough(amp: f64, phase: f64, x: f64) -> f64 {
    [(4.3, 0.3), (7.9, 0.6), (13.1, 1.0), (29.0, 1.0), (61.0, 0.8)]
        .iter()
        .map(|&(l, a)| amp * a * (TAU * x / l + phase * l).sin())
        .sum()
}

/// State at every output sample of a run.
fn states(track: &Track, p: &VehicleParams, run: &RunConfig) -> Vec<State> {
    let (dt, decim) = step_for(run.sample_rate_hz);
    let model = Model::new(p, run.added_mass_kg(), dt).expect("model");
    let mut motion = Motion::new(run.speed_profile().expect("speed"), run.stop_dwell_s, run.start_m).expect("motion");
    let x_end = run.start_m + run.length_m;
    let mut out = Vec::new();
    let mut until_out = 0;
    integrate(track, &model, &mut motion, dt, |sv| {
        if until_out == 0 {
            out.push(*sv.state);
            until_out = decim;
        }
        until_out -= 1;
        sv.x < x_end
    })
    .expect("integrate");
    out
}

/// Amplitude of the `f` Hz component of `y` sampled at `fs`, least
/// squares on [1, sin, cos] over samples from `skip` on.
fn amplitude(y: &[f64], fs: f64, f: f64, skip: usize) -> f64 {
    let mut ata = [[0.0; 3]; 3];
    let mut atb = [0.0; 3];
    for (k, &v) in y.iter().enumerate().skip(skip) {
        let w = TAU * f * k as f64 / fs;
        let r = [1.0, w.sin(), w.cos()];
        for i in 0..3 {
            atb[i] += r[i] * v;
            for j in 0..3 {
                ata[i][j] += r[i] * r[j];
            }
        }
    }
    // Cramer's rule on the 3x3 normal equations.
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&ata);
    let sol = |c: usize| {
        let mut m = ata;
        for i in 0..3 {
            m[i][c] = atb[i];
        }
        det(&m) / d
    };
    sol(1).hypot(sol(2))
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|a| a * a).sum::<f64>() / v.len() as f64).sqrt()
}

fn short_run(speed: f64, length: f64) -> RunConfig {
    RunConfig {
        speed_mps: Some(speed),
        start_m: 30.0,
        length_m: length,
        ..RunConfig::default()
    }
}

#[test]
fn perfect_track_gives_zero_response() {
    let p = preset("e2").expect("e2");
    let t = track(400.0, 0.25, |_, _| 0.0);
    let rec = simulate(&t, &p, &short_run(30.0, 300.0)).expect("sim");
    assert!(rec.len() > 1900);
    for (name, ch) in &rec.acc {
        let m = ch.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        assert!(m < 1e-9, "{name}: {m}");
    }
    assert_eq!(rec.meta.vehicle_type, "e2");
    assert_eq!(rec.meta.sensors.len(), 3);
    assert!(rec.acc.contains_key("acc_lat_left") && rec.acc.contains_key("acc_vert_right"));
}

#[test]
fn symmetric_and_antisymmetric_inputs_decouple() {
    let p = preset("e2").expect("e2");
    let run = short_run(25.0, 250.0);
    let sym = track(300.0, 0.1, |c, x| if c >= 2 { rough(1.0, 0.0, x) } else { 0.0 });
    let anti = track(300.0, 0.1, |c, x| match c {
        2 => rough(1.0, 0.0, x),
        3 => -rough(1.0, 0.0, x),
        _ => 0.0,
    });
    let s_sym = states(&sym, &p, &run);
    let s_anti = states(&anti, &p, &run);
    let spread = |s: &[State], dof: usize| {
        let v: Vec<f64> = s.iter().map(|st| st[dof]).collect();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        rms(&v.iter().map(|a| a - m).collect::<Vec<_>>())
    };
    for body in 0..7 {
        let o = body * 6;
        // Vertical-plane DOFs respond to symmetric input; lateral ones to antisymmetric.
        let (bounce, roll) = (spread(&s_sym, o + 2), spread(&s_anti, o + 3));
        assert!(bounce > 1e-5 && roll > 1e-6, "body {body}: {bounce} {roll}");
        for dof in [1, 3, 5] {
            let v = spread(&s_sym, o + dof);
            assert!(v < 1e-12, "symmetric input moved body {body} dof {dof}: {v}");
        }
        for dof in [2, 4] {
            let v = spread(&s_anti, o + dof);
            assert!(
                v < 1e-3 * bounce,
                "antisymmetric input moved body {body} dof {dof}: {v}"
            );
        }
    }
}

#[test]
fn small_inputs_respond_linearly() {
    let p = preset("crh380a").expect("crh380a");
    let run = short_run(30.0, 450.0);
    let mk = |amp: f64| track(500.0, 0.1, move |c, x| rough(amp, 0.37 * c as f64 + 0.1, x));
    let full = simulate(&mk(0.1), &p, &run).expect("sim");
    let half = simulate(&mk(0.05), &p, &run).expect("sim");
    for (name, a) in &full.acc {
        let b = &half.acc[name];
        let err: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - 2.0 * y).collect();
        let rel = rms(&err) / rms(a);
        assert!(rel < 0.01, "{name}: {rel}");
    }
}

#[test]
fn rigid_contact_matches_two_mass_transmissibility() {
    // With every wheel in phase (wavelength 2.5 m divides both the 2.5 m
    // wheelbase and the 17.5 m bogie spacing) the bounce reduces to the
    // chain rail -> primary -> bogies (m1) -> secondary -> car body (m2).
    let mut p = preset("e2").expect("e2");
    p.wheel_rail.contact = ContactModel::Rigid;
    p.primary.vertical_damper.knee_velocity = 0.0;
    let lam = 2.5;
    let (m1, m2) = (2.0 * p.bogie.mass, p.car_body.mass);
    let (k1, c1) = (8.0 * p.primary.kz, 8.0 * p.primary.vertical_damper.c);
    let (k2, c2) = (4.0 * p.secondary.kz, 4.0 * p.secondary.vertical_damper.c);
    for f in [0.6, 1.5, 4.0, 8.0] {
        let w: f64 = TAU * f;
        // Complex arithmetic by hand: (re, im).
        let mul = |a: (f64, f64), b: (f64, f64)| (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0);
        let a11 = (k1 + k2 - w * w * m1, w * (c1 + c2));
        let a12 = (-k2, -w * c2);
        let a22 = (k2 - w * w * m2, w * c2);
        let rhs1 = (k1, w * c1);
        // X2 = -a12 rhs1 / (a11 a22 - a12^2)
        let num = mul((k2, w * c2), rhs1);
        let a12sq = mul(a12, a12);
        let prod = mul(a11, a22);
        let den = (prod.0 - a12sq.0, prod.1 - a12sq.1);
        let want = num.0.hypot(num.1) / den.0.hypot(den.1);

        let v = f * lam;
        let dur = 14.0;
        let t = track(
            v * dur + 60.0,
            0.02,
            |c, x| {
                if c >= 2 {
                    (TAU * x / lam).sin()
                } else {
                    0.0
                }
            },
        );
        let mut run = short_run(v, v * dur);
        run.sensors = Some(vec![SensorSpec {
            place: "centre".into(),
            direction: crate::vehicle::Direction::Vert,
            mount: Default::default(),
            x: 0.0,
            y: 0.0,
            z: None,
            noise_ug_rthz: None,
            bias_mps2: None,
        }]);
        let rec = simulate(&t, &p, &run).expect("sim");
        let a = &rec.acc["acc_vert_centre"];
        let got = amplitude(a, 200.0, f, 200 * 7) / (w * w * 1e-3);
        assert!(((got - want) / want).abs() < 0.02, "{f} Hz: {got} vs {want}");
    }
}

#[test]
fn wheelbase_filters_bogie_bounce_and_pitch() {
    let p = preset("e2").expect("e2");
    let aw = p.geometry.semi_wheelbase;
    let v = 20.0;
    let resp = |lam: f64| {
        let t = track(330.0, 0.02, |c, x| if c >= 2 { (TAU * x / lam).sin() } else { 0.0 });
        let s = states(&t, &p, &short_run(v, 280.0));
        // Leading bogie's coordinates.
        let o = 6;
        let z: Vec<f64> = s.iter().map(|st| st[o + 2]).collect();
        let pitch: Vec<f64> = s.iter().map(|st| st[o + 4] * aw).collect();
        let f = v / lam;
        (amplitude(&z, 200.0, f, 600), amplitude(&pitch, 200.0, f, 600))
    };
    let (z_two, pitch_two) = resp(4.0 * aw);
    let (z_one, pitch_one) = resp(2.0 * aw);
    assert!(z_two < 0.03 * z_one, "bounce {z_two} vs {z_one}");
    assert!(pitch_one < 0.03 * pitch_two, "pitch {pitch_one} vs {pitch_two}");
}

#[test]
fn vehicle_follows_long_waves_quasi_statically() {
    // At 0.05 Hz, far below every mode, the car body must ride the rails:
    // 5 mm of alignment or level gives 5 mm of body motion, same sign.
    let p = preset("e2").expect("e2");
    let lam = 200.0;
    for (chs, dof) in [([0usize, 1], 1usize), ([2, 3], 2)] {
        let t = track(450.0, 0.25, |c, x| {
            if chs.contains(&c) {
                5.0 * (TAU * x / lam).sin()
            } else {
                0.0
            }
        });
        let run = short_run(10.0, 400.0);
        let s = states(&t, &p, &run);
        let y: Vec<f64> = s.iter().map(|st| st[dof]).collect();
        // Body centre lags the leading wheelset by the semi bogie spacing
        // plus semi wheelbase; compare with the rails under the body centre.
        let lag = p.geometry.semi_bogie_spacing + p.geometry.semi_wheelbase;
        let want = |k: usize| {
            let x = run.start_m + 10.0 * k as f64 / 200.0 - lag;
            5e-3 * (TAU * x / lam).sin()
        };
        // The static sag (vertical) is the offset at the start.
        let sag = y[0] - want(0);
        let mut err = 0.0f64;
        for (k, v) in y.iter().enumerate().skip(400) {
            err = err.max((v - sag - want(k)).abs());
        }
        assert!(err < 0.3e-3, "dof {dof}: {err}");
    }
}

#[test]
fn stops_and_restarts_stay_finite() {
    let p = preset("manchester1").expect("manchester1");
    let t = track(400.0, 0.25, |c, x| rough(1.0, c as f64, x));
    let run = RunConfig {
        speed_mps: None,
        speed_points: Some(vec![[0.0, 15.0], [100.0, 15.0], [160.0, 0.0], [220.0, 12.0]]),
        stop_dwell_s: 3.0,
        start_m: 30.0,
        length_m: 300.0,
        noise_ug_rthz: 50.0,
        odometry_scale_error: 0.01,
        odometry_jitter_m: 0.1,
        seed: 3,
        ..RunConfig::default()
    };
    let rec = simulate(&t, &p, &run).expect("sim");
    let stopped = rec.speed.iter().filter(|&&s| s == 0.0).count();
    assert!(stopped as f64 > 2.5 * 200.0, "dwell samples {stopped}");
    assert!(*rec.x.last().expect("samples") > 325.0);
    for (name, ch) in &rec.acc {
        assert!(ch.iter().all(|a| a.is_finite() && a.abs() < 10.0), "{name}");
    }
    // Noise sigma D * 9.81e-6 * sqrt(fs / 2): the difference to a noise-free run.
    let quiet = simulate(
        &t,
        &p,
        &RunConfig {
            noise_ug_rthz: 0.0,
            ..run.clone()
        },
    )
    .expect("sim");
    let diff: Vec<f64> = rec.acc["acc_vert_left"]
        .iter()
        .zip(&quiet.acc["acc_vert_left"])
        .map(|(a, b)| a - b)
        .collect();
    let sd = rms(&diff);
    let want = 50.0 * 9.81e-6 * 10.0;
    assert!((sd / want - 1.0).abs() < 0.1, "{sd} vs {want}");
    let xr = rec.x_reported.as_ref().expect("reported");
    let last = rec.len() - 1;
    let drift = xr[last] - rec.x[last];
    assert!((drift - 0.01 * (rec.x[last] - 30.0)).abs() < 0.5, "{drift}");
}

#[test]
fn bad_configs_are_rejected() {
    let p = preset("e2").expect("e2");
    let t = track(100.0, 0.25, |_, _| 0.0);
    assert!(matches!(
        simulate(&t, &p, &short_run(20.0, 1000.0)),
        Err(SimError::TrackTooShort { .. })
    ));
    let both = RunConfig {
        speed_points: Some(vec![[0.0, 10.0]]),
        ..short_run(20.0, 10.0)
    };
    assert!(matches!(simulate(&t, &p, &both), Err(SimError::Config { .. })));
    let pts = RunConfig::from_toml("speed_points = [[0.0, 10.0], [50.0, 0.0]]\n").expect("toml");
    assert!(pts.speed_profile().is_ok());
    assert!(RunConfig::default().speed_profile().is_err());
    let cfg = RunConfig::from_toml("speed_mps = 12.0\nlength_m = 50.0\nsample_rate_hz = 20.0\n").expect("toml");
    assert_eq!(cfg.sample_rate_hz, 20.0);
    assert!(RunConfig::from_toml("speed = 1").is_err());
}

#[test]
fn out_of_range_runs_are_refused_before_any_work() {
    let p = preset("e2").expect("e2");
    let t = track(400.0, 0.25, |_, _| 0.0);
    // each of these is refused from the configuration alone (unchecked,
    // the slow and long ones would run for hours, the fast one write 1 row)
    let refused = |run: RunConfig, field: &str, words: &str| match simulate(&t, &p, &run) {
        Err(SimError::Config { field: f, reason }) => {
            assert_eq!(f, field, "{reason}");
            assert!(reason.contains(words), "{words:?} not in {reason}");
        }
        other => panic!("{field}: {other:?}"),
    };
    refused(short_run(1e-9, 300.0), "speed_mps", "outside 0.5..150");
    refused(short_run(1e6, 300.0), "speed_mps", "outside 0.5..150");
    refused(
        RunConfig {
            sample_rate_hz: 1e9,
            ..short_run(30.0, 300.0)
        },
        "sample_rate_hz",
        "outside 1..5000",
    );
    // 50 m at 150 m/s and 20 Hz: 7 samples
    refused(
        RunConfig {
            sample_rate_hz: 20.0,
            ..short_run(150.0, 50.0)
        },
        "length_m",
        "at least 200",
    );
    // 10,000 km at 0.5 m/s: 2e7 s, 4e9 samples at 200 Hz
    refused(short_run(0.5, 1e7), "length_m", "at most 5e7 per run");
    // 1,000 km at 1 m/s and 1 Hz: 1e6 samples, but 1e9 steps of 1 ms
    refused(
        RunConfig {
            sample_rate_hz: 1.0,
            ..short_run(1.0, 1e6)
        },
        "length_m",
        "integrator steps",
    );
    refused(
        RunConfig {
            speed_mps: None,
            speed_points: Some(vec![[0.0, 20.0], [100.0, 1e-6]]),
            ..short_run(1.0, 300.0)
        },
        "speed_points",
        "0 (a stop)",
    );
    refused(
        RunConfig {
            passengers: 100_000,
            ..short_run(30.0, 300.0)
        },
        "added mass (passengers x 80 kg + extra_mass_kg)",
        "outside 0..100000",
    );
    refused(
        RunConfig {
            noise_ug_rthz: f64::NAN,
            ..short_run(30.0, 300.0)
        },
        "noise_ug_rthz",
        "NaN",
    );
    // a run within the ranges gives the samples its duration implies:
    // 300 m at 30 m/s is 10 s, 2001 samples at 200 Hz
    let rec = simulate(&t, &p, &short_run(30.0, 300.0)).expect("sim");
    assert!((2000..=2002).contains(&rec.len()), "{}", rec.len());
}

/// Prints the figures for the report: `cargo test --release -- --ignored --nocapture`.
#[test]
#[ignore]
fn report_modes_and_speed() {
    for name in crate::vehicle::PRESETS {
        let p = preset(name).expect("preset");
        println!("== {name}");
        for m in crate::vehicle::modes(&p, 20.0).expect("modes") {
            if m.freq_hz < 30.0 {
                println!("  {:<34} {:7.3} Hz  zeta {:6.3}", m.name, m.freq_hz, m.damping_ratio);
            }
        }
        println!(
            "  critical speed {:?} m/s, max service {:.1} m/s",
            crate::vehicle::critical_speed(&p),
            p.max_service_speed
        );
    }
    let t = track(10_100.0, 0.25, |c, x| rough(1.0, c as f64, x));
    let run = RunConfig {
        speed_mps: Some(20.0),
        start_m: 40.0,
        length_m: 10_000.0,
        ..RunConfig::default()
    };
    let p = preset("e2").expect("e2");
    let start = std::time::Instant::now();
    let rec = simulate(&t, &p, &run).expect("sim");
    println!(
        "10 km at 20 m/s, e2: {:.2} s wall for {} samples",
        start.elapsed().as_secs_f64(),
        rec.len()
    );
}

/// One sensor of `mount` at `(x, y)` (relative to the car-body centre).
fn on(mount: crate::vehicle::Mount, place: &str, direction: crate::vehicle::Direction, x: f64, y: f64) -> SensorSpec {
    SensorSpec {
        place: place.into(),
        direction,
        mount,
        x,
        y,
        z: None,
        noise_ug_rthz: None,
        bias_mps2: None,
    }
}

#[test]
fn axle_boxes_read_the_rails_second_derivative() {
    // A vertical sine of both rails at constant speed: the leading
    // wheelset rides its rail supports (about 70 Hz) far below their
    // resonance, so an axle box reads the rail's acceleration,
    // (2 pi v / lambda)^2 A, through the anti-alias filter's gain. In
    // anti-phase the wheelset rolls by about A / b (the roll also shifts it
    // sideways through creep, and the conicity turns that shift into a
    // little more roll: a few per cent), and a box at y reads y times the
    // roll: two boxes at different y on the same run read in the ratio of
    // their y exactly. The car body, above two suspension stages, reads less.
    use crate::vehicle::{Direction, Mount};
    let p = preset("e2").expect("e2");
    let g = &p.geometry;
    let (axle_x, b) = (g.semi_bogie_spacing + g.semi_wheelbase, g.contact_semi_span);
    let (v, lam, amp_mm, fs) = (24.0, 6.0, 1.0, 500.0);
    let f = v / lam;
    let w = TAU * f;
    // The anti-alias filter (0.4 fs, at the integrator's 1 kHz) at f.
    let (dt, _) = step_for(fs);
    let warp = |f: f64| (std::f64::consts::PI * f * dt).tan();
    let gain = 1.0 / (1.0 + (warp(f) / warp(0.4 * fs)).powi(8)).sqrt();
    for (sign, y_box) in [(1.0, 1.0), (-1.0, 1.0)] {
        let t = track(300.0, 0.05, |c, x| match c {
            2 => amp_mm * (TAU * x / lam).sin(),
            3 => sign * amp_mm * (TAU * x / lam).sin(),
            _ => 0.0,
        });
        let mut run = short_run(v, 240.0);
        run.sample_rate_hz = fs;
        run.sensors = Some(vec![
            on(Mount::AxleFront, "axle_left", Direction::Vert, axle_x, y_box),
            on(Mount::AxleFront, "axle_right", Direction::Vert, axle_x, -y_box),
            on(Mount::AxleFront, "axle_inner", Direction::Vert, axle_x, 0.6),
            on(Mount::Car, "left", Direction::Vert, g.semi_bogie_spacing, y_box),
        ]);
        let rec = simulate(&t, &p, &run).expect("sim");
        assert_eq!(rec.meta.sample_rate_hz, 500.0);
        let skip = 500; // one second of start-up
        let rail = w * w * amp_mm * 1e-3 * gain;
        let (want, tol) = if sign > 0.0 {
            (rail, 0.02)
        } else {
            (rail * y_box / b, 0.08)
        };
        for ch in ["acc_vert_axle_left", "acc_vert_axle_right"] {
            let got = amplitude(&rec.acc[ch], fs, f, skip);
            assert!(((got - want) / want).abs() < tol, "{sign} {ch}: {got} vs {want}");
        }
        if sign < 0.0 {
            let (outer, inner) = (
                amplitude(&rec.acc["acc_vert_axle_left"], fs, f, skip),
                amplitude(&rec.acc["acc_vert_axle_inner"], fs, f, skip),
            );
            assert!((outer / inner - y_box / 0.6).abs() < 0.01, "{outer} / {inner}");
        } else {
            let inner = amplitude(&rec.acc["acc_vert_axle_inner"], fs, f, skip);
            assert!(((inner - want) / want).abs() < 0.02, "inner {inner} vs {want}");
        }
        // Left and right move together in phase, oppositely in anti-phase.
        let (l, r) = (&rec.acc["acc_vert_axle_left"], &rec.acc["acc_vert_axle_right"]);
        let dot: f64 = l.iter().zip(r).skip(skip).map(|(a, b)| a * b).sum();
        assert_eq!(dot > 0.0, sign > 0.0);
        let car = amplitude(&rec.acc["acc_vert_left"], fs, f, skip);
        assert!(car < 0.7 * want, "car body {car} vs {want}");
    }
}

#[test]
fn sensor_mount_problems_are_refused_naming_the_sensor() {
    use crate::vehicle::{Direction, Mount};
    let p = preset("e2").expect("e2");
    let t = track(400.0, 0.25, |_, _| 0.0);
    let mut run = short_run(20.0, 300.0);
    run.sensors = Some(vec![on(Mount::BogieRear, "bogie_left", Direction::Vert, 8.75, 1.0)]);
    let e = simulate(&t, &p, &run)
        .expect_err("front position on the rear bogie")
        .to_string();
    assert!(e.contains("acc_vert_bogie_left") && e.contains("bogie_rear"), "{e}");
    let mut rigid = p.clone();
    rigid.wheel_rail.contact = ContactModel::Rigid;
    run.sensors = None;
    run.layout = Some("axle-box".into());
    let e = simulate(&t, &rigid, &run).expect_err("rigid wheelsets").to_string();
    assert!(e.contains("acc_lat_axle") && e.contains("rigid"), "{e}");
    run.layout = Some("roof".into());
    let e = simulate(&t, &p, &run).expect_err("unknown layout").to_string();
    assert!(
        e.contains("roof") && e.contains("axle-box") && e.contains("bogie-frame"),
        "{e}"
    );
}

#[test]
fn rates_up_to_1000_hz_run_every_layout() {
    let p = preset("e2").expect("e2");
    let t = track(400.0, 0.25, |c, x| rough(0.5, c as f64, x));
    for (fs, layout) in [(500.0, "axle-box"), (1000.0, "bogie-frame"), (500.0, "both-bogies")] {
        let mut run = short_run(25.0, 100.0);
        run.sample_rate_hz = fs;
        run.noise_ug_rthz = 100.0;
        run.layout = Some(layout.into());
        let rec = simulate(&t, &p, &run).expect("sim");
        let want = crate::vehicle::layout(layout, &p).expect("layout");
        assert_eq!(rec.acc.len(), want.sensors.len(), "{layout}");
        assert!(rec.len() as f64 >= 100.0 / 25.0 * fs, "{layout}: {} samples", rec.len());
        for (name, ch) in &rec.acc {
            assert!(ch.iter().all(|a| a.is_finite() && a.abs() < 50.0), "{layout} {name}");
        }
    }
}

/// A run in decreasing chainage (DESIGN.md "Running direction and the
/// track frame") over a track with an irregularity under its left rail
/// only: its x falls from `start_m` by `length_m`, its truth is the track
/// in its travel frame (the track's left rail is the car's right one), and
/// its accelerometers' two sides read what an increasing run's read on
/// the other side.
#[test]
fn a_decreasing_run_sees_the_track_turned_round() {
    let t = track(700.0, 0.25, |c, x| if c == 2 { rough(2.0, 0.4, x) } else { 0.0 });
    let p = preset("e2").unwrap();
    let rms = |v: &[f64]| (v.iter().skip(400).map(|a| a * a).sum::<f64>() / (v.len() - 400) as f64).sqrt();
    let run = |direction: &str, start_m: f64| RunConfig {
        speed_mps: Some(20.0),
        start_m,
        length_m: 400.0,
        direction: direction.into(),
        ..RunConfig::default()
    };
    let up = simulate(&t, &p, &run("increasing", 150.0)).unwrap();
    let down = simulate(&t, &p, &run("decreasing", 550.0)).unwrap();
    assert_eq!(down.meta.direction, "decreasing");
    assert!((down.x[0] - 550.0).abs() < 1e-9, "{}", down.x[0]);
    assert!(down.x.windows(2).all(|w| w[1] <= w[0]));
    assert!(
        (down.x[down.len() - 1] - 150.0).abs() < 0.5,
        "{}",
        down.x[down.len() - 1]
    );
    let truth = down.truth.as_ref().unwrap();
    for (k, &x) in down.x.iter().enumerate().step_by(37) {
        let at = t.at(x);
        assert!((truth.vert_right[k] - at[2]).abs() < 1e-9, "vert_right at {x}");
        assert!(truth.vert_left[k].abs() < 1e-12 && truth.lat_left[k].abs() < 1e-12);
    }
    let (l_up, r_up) = (rms(&up.acc["acc_vert_left"]), rms(&up.acc["acc_vert_right"]));
    let (l_down, r_down) = (rms(&down.acc["acc_vert_left"]), rms(&down.acc["acc_vert_right"]));
    // the same rail under the other side of the car: the sides' responses swap
    assert!(
        (l_up / r_up - 1.0).abs() > 0.1,
        "the sides differ: left {l_up}, right {r_up}"
    );
    assert!((r_down / l_up - 1.0).abs() < 0.05, "{r_down} against {l_up}");
    assert!((l_down / r_up - 1.0).abs() < 0.05, "{l_down} against {r_up}");
    assert!(matches!(
        simulate(&t, &p, &run("sideways", 150.0)),
        Err(SimError::Config { .. })
    ));
}

/// With end B leading the car runs turned round: the thesis's sensors,
/// over the leading bogie with end A leading, ride over the trailing one,
/// their sides trade names, and the metadata says so. The sensor on the
/// travel frame's right then reads, over the same track at the same speed,
/// what the right sensor over the leading bogie read, later by about the
/// time the car takes to run the 17.5 m between the bogies (within 10 %:
/// the body's pitch reads with the other sign at the rear).
#[test]
fn a_run_with_end_b_leading_reads_over_the_trailing_bogie() {
    let t = track(900.0, 0.25, |c, x| rough(2.0, 0.1 * c as f64, x));
    let p = preset("e2").unwrap();
    let run = |end: Option<&str>| RunConfig {
        speed_mps: Some(20.0),
        start_m: 100.0,
        length_m: 600.0,
        leading_end: end.map(String::from),
        ..RunConfig::default()
    };
    let a = simulate(&t, &p, &run(None)).unwrap();
    let b = simulate(&t, &p, &run(Some("B"))).unwrap();
    assert_eq!(b.meta.leading_end.as_deref(), Some("B"));
    let right = b.meta.sensors["acc_vert_right"];
    assert!(right.x < -8.0 && right.y < 0.0, "{right:?}");
    let (ya, yb) = (&a.acc["acc_vert_right"], &b.acc["acc_vert_right"]);
    let fs = a.meta.sample_rate_hz;
    let corr = |lag: usize| -> f64 {
        let n = ya.len() - lag - 400;
        let (s, sa, sb) = (400..400 + n).fold((0.0, 0.0, 0.0), |(s, sa, sb), k| {
            (
                s + ya[k] * yb[k + lag],
                sa + ya[k] * ya[k],
                sb + yb[k + lag] * yb[k + lag],
            )
        });
        s / (sa * sb).sqrt()
    };
    let expected = (2.0 * p.geometry.semi_bogie_spacing / 20.0 * fs).round() as usize;
    let best = (0..2 * expected).max_by(|&i, &j| corr(i).total_cmp(&corr(j))).unwrap();
    assert!(
        // not a pure delay: the body's pitch reads with the other sign at the rear
        (best as f64 - expected as f64).abs() <= 0.1 * expected as f64 && corr(best) > 0.8,
        "best lag {best} samples against {expected}: corr {:.3} there, {:.3} at 0",
        corr(best),
        corr(0)
    );
    let mut axle = run(Some("B"));
    axle.layout = Some("axle-box".into());
    let e = simulate(&t, &p, &axle).unwrap_err().to_string();
    assert!(e.contains("trailing wheelset"), "{e}");
    assert!(simulate(&t, &p, &run(Some("C"))).is_err());
}

/// On a steady curve the car-body floor reads the cant deficiency
/// `v^2 / R - g h / 1.5`, enlarged by the body's roll on its suspension (a
/// passenger car's roll coefficient is about 1.1-1.4; the bound is
/// 1.0-1.6x), and about nothing at the balancing speed; the same curve to
/// the other side, or run the other way, reads the other sign, and a car
/// led by end B reads the same on its floor's centre.
#[test]
fn a_steady_curve_reads_the_cant_deficiency_on_the_car_floor() {
    use crate::track::shape::{cant_deficiency, lay_out, CurveSpec};
    use crate::vehicle::{Direction, Mount, G};
    let mut t = track(2600.0, 0.25, |_, _| 0.0);
    let curve = |radius_m: f64| CurveSpec {
        start_m: 400.0,
        transition_m: 120.0,
        arc_m: 1200.0,
        radius_m,
        cant_mm: 90.0,
    };
    let p = preset("e2").unwrap();
    let floor = on(Mount::Car, "floor", Direction::Lat, 0.0, 0.0);
    // the mean over the arc, once the entry's transient has gone, of a run
    // in increasing chainage led by end A, or as `way` changes it
    let on_arc_as = |t: &Track, v: f64, way: &dyn Fn(&mut RunConfig)| {
        let mut run = RunConfig {
            speed_mps: Some(v),
            start_m: 50.0,
            length_m: 2300.0,
            sample_rate_hz: 50.0,
            sensors: Some(vec![floor.clone()]),
            ..RunConfig::default()
        };
        way(&mut run);
        let rec = simulate(t, &p, &run).unwrap();
        let a = &rec.acc[&floor.channel()];
        let on: Vec<f64> = rec
            .x
            .iter()
            .zip(a)
            .filter(|(x, _)| (900.0..1500.0).contains(*x))
            .map(|(_, a)| *a)
            .collect();
        on.iter().sum::<f64>() / on.len() as f64
    };
    let on_arc = |t: &Track, v: f64| on_arc_as(t, v, &|_| {});
    lay_out(&mut t, &[curve(900.0)]);
    let deficiency = cant_deficiency(30.0, 1.0 / 900.0, 90.0, G);
    let at_30 = on_arc(&t, 30.0);
    let balance = (G * 0.09 * 900.0 / 1.5f64).sqrt();
    let at_balance = on_arc(&t, balance);
    eprintln!(
        "floor lateral at 30 m/s: {at_30:.4} m/s^2 against a cant deficiency of {deficiency:.4} ({:.3}x); at the balancing {balance:.2} m/s: {at_balance:.4}",
        at_30 / deficiency
    );
    assert!(
        (1.0..=1.6).contains(&(at_30 / deficiency)),
        "{at_30} against {deficiency}"
    );
    assert!(at_balance.abs() <= 0.05, "{at_balance} at the balancing speed");
    // run the other way, the left curve is a right one in the travel frame;
    // led by end B, the floor's centre reads as with end A
    let back = on_arc_as(&t, 30.0, &|r| {
        r.direction = "decreasing".into();
        r.start_m = 2550.0;
    });
    assert!((back + at_30).abs() <= 0.02 * at_30, "back {back}, forth {at_30}");
    let led_by_b = on_arc_as(&t, 30.0, &|r| r.leading_end = Some("B".into()));
    assert!(
        (led_by_b - at_30).abs() <= 0.02 * at_30,
        "end B {led_by_b}, end A {at_30}"
    );
    lay_out(&mut t, &[curve(-900.0)]);
    let right = on_arc(&t, 30.0);
    assert!((right + at_30).abs() <= 0.02 * at_30, "right {right}, left {at_30}");
}
