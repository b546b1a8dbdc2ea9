//! What the accelerometers read: the specific force at each sensor's place
//! on its body (car body, bogie frame or axle box), through its anti-alias
//! filter at the integrator rate,
//! taken every `decim`-th step; then each channel's bias and white noise.
//!
//! Layer: simulation (a test-data generator beside the analysis layer). May
//! import the vehicle model, the track and data types; nothing above.

use super::integrate::{frame_at_sensor, integrate};
use super::motion::Motion;
use super::run::Plan;
use super::{RunConfig, SimError};
use crate::data::Track;
use crate::rng::Rng;
use crate::vehicle::{read_mounted, AntiAlias, Model, SensorSpec};
use std::collections::BTreeMap;

/// Output samples of a run up to its end: time, chainage and speed of the
/// leading wheelset, and each sensor's reading by channel name.
pub(super) struct Readings {
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    pub v: Vec<f64>,
    pub acc: BTreeMap<String, Vec<f64>>,
}

/// Runs the integrator to the run's end (or a final stop) and reads the
/// sensors at `mounts` (each one's body index and its place relative to
/// that body's centre, [`SensorSpec::mounted`]) at the output rate,
/// through anti-alias filters cutting at `cutoff_hz`, with bias and noise.
#[allow(clippy::too_many_arguments)]
pub(super) fn read_sensors(
    track: &Track,
    model: &Model,
    motion: &mut Motion,
    run: &RunConfig,
    plan: &Plan,
    cutoff_hz: f64,
    sensors: &[SensorSpec],
    mounts: &[(usize, [f64; 3])],
) -> Result<Readings, SimError> {
    let x_end = run.start_m + run.length_m;
    let Plan { dt, decim } = *plan;
    let mut filters: Vec<AntiAlias> = sensors.iter().map(|_| AntiAlias::new(cutoff_hz, 1.0 / dt)).collect();
    let mut out: Vec<Vec<f64>> = vec![Vec::new(); sensors.len()];
    let (mut ts, mut xs, mut vs) = (Vec::new(), Vec::new(), Vec::new());
    let mut n = 0usize;
    let mut until_out = 0usize;
    integrate(track, model, motion, dt, |sv| {
        // Every `decim`-th integrator step is an output sample.
        let out_step = until_out == 0;
        until_out = if out_step { decim - 1 } else { until_out - 1 };
        for (i, sp) in sensors.iter().enumerate() {
            let frame = frame_at_sensor(track, model, sv.x, sv.v, &mounts[i]);
            let a = read_mounted(sp.direction, &mounts[i], sv.state, sv.deriv, sv.accel, frame);
            if n == 0 {
                filters[i].settle(a);
            }
            let y = filters[i].step(a);
            if out_step {
                out[i].push(y);
            }
        }
        if out_step {
            ts.push(sv.t);
            xs.push(sv.x);
            vs.push(sv.v);
        }
        n += 1;
        !(out_step && (sv.x >= x_end || sv.ended))
    })?;
    // The last pushed sample may lie past the end; keep samples up to x_end.
    let keep = xs.iter().take_while(|&&x| x <= x_end).count().max(1);
    ts.truncate(keep);
    xs.truncate(keep);
    vs.truncate(keep);
    for ch in out.iter_mut() {
        ch.truncate(keep);
    }
    Ok(Readings {
        t: ts,
        x: xs,
        v: vs,
        acc: add_bias_and_noise(out, sensors, run),
    })
}

/// Adds each sensor's bias and white noise (its own, else the run's) to its
/// channel, each sensor with its own seeded stream; returns the channels
/// by name.
fn add_bias_and_noise(channels: Vec<Vec<f64>>, sensors: &[SensorSpec], run: &RunConfig) -> BTreeMap<String, Vec<f64>> {
    let fs = run.sample_rate_hz;
    let mut acc = BTreeMap::new();
    for (i, (sp, mut ch)) in sensors.iter().zip(channels).enumerate() {
        let d = sp.noise_ug_rthz.unwrap_or(run.noise_ug_rthz);
        let sigma = d * 9.81e-6 * (fs / 2.0).sqrt();
        let bias = sp.bias_mps2.unwrap_or(run.bias_mps2);
        let mut rng = Rng::derive(run.seed, i as u64 + 1);
        for v in ch.iter_mut() {
            *v += bias;
            if sigma > 0.0 {
                *v += sigma * rng.normal();
            }
        }
        acc.insert(sp.channel(), ch);
    }
    acc
}
