//! The linear-parameter-varying model: with polynomial order zero it is the
//! nominal model, coefficient for coefficient; with order one in speed it is
//! an ordinary model at every speed, which estimation applies sample by sample.

use fleetgeom::compute::CpuBackend;
use fleetgeom::data::Track;
use fleetgeom::ident::fit::FitConfig;
use fleetgeom::ident::{fit, Structure};
use fleetgeom::sim::{simulate, RunConfig};
use fleetgeom::track::{synthesize, Spectrum, SynthConfig};
use fleetgeom::vehicle::preset;

fn track() -> Track {
    let mut t = synthesize(&SynthConfig::new(Spectrum::Fra6, 1500.0, 4)).unwrap();
    fleetgeom::sim::scenario::fade_in(&mut t, 100.0);
    t
}

fn cfg(lpv_orders: Option<(usize, usize)>) -> FitConfig {
    FitConfig {
        structure: Structure::Fir { lead: 10, lag: 10 },
        from_m: Some(150.0),
        rate_hz: Some(20.0),
        lpv_orders,
        ..FitConfig::default()
    }
}

#[test]
fn order_zero_is_the_nominal_model_and_order_one_collapses_per_speed() {
    let t = track();
    let car = preset("e2").unwrap();
    let run = |v: f64| {
        let rc = RunConfig {
            speed_mps: Some(v),
            start_m: 30.0,
            length_m: 1400.0,
            sample_rate_hz: 20.0,
            run_id: format!("v{v}"),
            ..Default::default()
        };
        (format!("v{v}"), simulate(&t, &car, &rc).unwrap())
    };
    let recs = vec![run(20.0), run(28.0)];
    let plain = fit(&recs, &cfg(None), &CpuBackend).unwrap();
    let zero = fit(&recs, &cfg(Some((0, 0))), &CpuBackend).unwrap();
    assert!(zero.lpv.is_some());
    let (a, b) = (plain.poly(), zero.at_condition(24.0, 52_000.0).poly());
    let scale = a.b.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    for (x, y) in a.b.iter().flatten().zip(b.b.iter().flatten()) {
        assert!(
            (x - y).abs() <= 1e-9 * scale,
            "order-0 LPV differs from the nominal model: {x} vs {y}"
        );
    }
    // Order one in speed: estimating with the LPV model on a constant-speed
    // run equals estimating with its collapsed model at that speed.
    let lpv = fit(&recs, &cfg(Some((1, 0))), &CpuBackend).unwrap();
    let (_, probe) = run(24.0);
    let direct = lpv.estimate(&probe, "probe").unwrap();
    let collapsed = lpv
        .at_condition(24.0, probe.meta.mass_kg)
        .estimate(&probe, "probe")
        .unwrap();
    for (c1, c2) in direct.values.iter().zip(&collapsed.values) {
        for (x, y) in c1.iter().zip(c2) {
            assert!(
                (x.is_nan() && y.is_nan()) || (x - y).abs() < 1e-9 * (1.0 + y.abs()),
                "{x} vs {y}"
            );
        }
    }
    // The two coefficient sets really differ between 20 and 28 m/s.
    let (p20, p28) = (
        lpv.at_condition(20.0, 52_000.0).poly(),
        lpv.at_condition(28.0, 52_000.0).poly(),
    );
    let diff = p20
        .b
        .iter()
        .flatten()
        .zip(p28.b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(diff > 1e-3 * scale, "speed dependence {diff}");
}
