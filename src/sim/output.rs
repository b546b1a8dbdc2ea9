//! The recording of a simulated run: the sensors' channels, the true and
//! the reported position (odometry scale error and jitter), the track's
//! true irregularities under the leading wheelset, and the metadata.
//!
//! Layer: simulation (a test-data generator beside the analysis layer). May
//! import the vehicle model, the track and data types; nothing above.

use super::sensors::Readings;
use super::{RunConfig, SimError};
use crate::data::{Recording, RecordingMeta, Track, Truth};
use crate::rng::Rng;
use crate::vehicle::{SensorSpec, VehicleParams};

/// Builds the recording from the readings; fails when a channel is not
/// finite (the integration diverged).
pub(super) fn recording(
    track: &Track,
    vehicle: &VehicleParams,
    run: &RunConfig,
    sensors: &[SensorSpec],
    pos: &[[f64; 3]],
    readings: Readings,
) -> Result<Recording, SimError> {
    let Readings {
        t: ts,
        x: xs,
        v: vs,
        acc,
    } = readings;
    let x_reported = reported_positions(&xs, run);
    let mut truth = Truth::default();
    for &x in &xs {
        let r = track.at(x);
        truth.lat_left.push(r[0]);
        truth.lat_right.push(r[1]);
        truth.vert_left.push(r[2]);
        truth.vert_right.push(r[3]);
    }
    let meta = RecordingMeta {
        sample_rate_hz: run.sample_rate_hz,
        vehicle_id: run.vehicle_id.clone(),
        vehicle_type: vehicle.name.clone(),
        mass_kg: vehicle.car_body.mass + run.added_mass_kg(),
        line: run.line.clone(),
        direction: run.direction.clone(),
        date: run.date.clone(),
        run_id: run.run_id.clone(),
        track: run.track.clone(),
        leading_end: run.leading_end.clone(),
        sensors: sensors
            .iter()
            .zip(pos)
            .map(|(s, p)| (s.channel(), (*p).into()))
            .collect(),
        ..RecordingMeta::default()
    };
    if let Some((name, k)) = acc
        .iter()
        .find_map(|(n, v)| v.iter().position(|a| !a.is_finite()).map(|k| (n.clone(), k)))
    {
        return Err(SimError::Diverged {
            channel: name,
            time_s: ts.get(k).copied().unwrap_or(f64::NAN),
        });
    }
    Ok(Recording {
        meta,
        t: ts,
        x: xs,
        x_reported: Some(x_reported),
        speed: vs,
        acc,
        truth: Some(truth),
    })
}

/// The position the train reports: the true chainage with the odometry's
/// scale error from the start and its jitter (seeded stream 0).
fn reported_positions(xs: &[f64], run: &RunConfig) -> Vec<f64> {
    let mut rng = Rng::derive(run.seed, 0);
    xs.iter()
        .map(|&x| {
            let j = if run.odometry_jitter_m > 0.0 {
                run.odometry_jitter_m * rng.normal()
            } else {
                0.0
            };
            run.start_m + (x - run.start_m) * (1.0 + run.odometry_scale_error) + j
        })
        .collect()
}
