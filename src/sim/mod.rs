//! Scenarios and the integrator driver: runs a vehicle over a track and
//! writes what its accelerometers (on the car-body floor, the bogie frames
//! or the axle boxes) would have recorded.
//!
//! Integration is classical RK4 at a fixed step of at most 1 ms (an integer
//! fraction of the output period), from the static equilibrium on the rails
//! found under the vehicle at the start, so no start-up transient appears.
//! The stiffest dynamics (wheel on rail support, about 70 Hz; creep damping,
//! kept finite at low speed by the regularisation in the wheel-rail model;
//! massless lateral rails, time constant c/k of a few ms) all sit inside
//! RK4's stability region at that step. Each wheelset reads the track at its
//! own chainage (leading wheelset minus wheelbase and bogie spacing); before
//! the track's first sample the trailing wheelsets see its first values.
//!
//! [`simulate`] in steps, one file each: `run` (the run checked against
//! [`limits`], the track and the vehicle's sensors), `integrate` (RK4),
//! `sensors` (specific force, anti-alias, bias and noise), `output` (the
//! [`Recording`]); `motion` is the speed profile, [`scenario`] many runs.
//!
//! Layer: simulation, a test-data generator beside the analysis layer. May
//! import the vehicle model, the track, the data types and the seeded RNG;
//! never identification, analysis or the workflows.

mod integrate;
mod motion;
mod output;
pub mod raw;
mod run;
pub mod scenario;
mod sensors;
#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};

use crate::data::{Recording, Track};
use crate::vehicle::{Model, SensorSpec, VehicleError, VehicleParams};
use motion::Motion;

/// Mass of one passenger, kg.
pub const PASSENGER_KG: f64 = 80.0;
/// Longest simulated duration accepted, s.
const MAX_DURATION_S: f64 = 1e6;

/// Accepted ranges of a run (inclusive), checked by [`RunConfig::check`]
/// before anything is allocated. They bound what the model is meant for
/// (rail vehicles in service) and what a run may cost.
pub mod limits {
    /// Speed of a moving train, m/s (`speed_mps`; `speed_points` also take 0, a stop).
    pub const SPEED_MPS: [f64; 2] = [0.5, 150.0];
    /// Output sample rate, Hz.
    pub const RATE_HZ: [f64; 2] = [1.0, 5000.0];
    /// Distance run, m (above 0).
    pub const LENGTH_M: f64 = 1e7;
    /// |start chainage|, m.
    pub const START_M: f64 = 1e7;
    /// Load added to the car body (passengers x 80 kg + extra mass), kg.
    pub const ADDED_MASS_KG: [f64; 2] = [0.0, 100_000.0];
    /// Sensor white noise density, micro-g per root hertz.
    pub const NOISE_UG_RTHZ: [f64; 2] = [0.0, 1e5];
    /// |sensor bias|, m/s^2.
    pub const BIAS_MPS2: f64 = 100.0;
    /// |relative odometry scale error|.
    pub const ODOMETRY_SCALE: f64 = 0.1;
    /// Odometry jitter (standard deviation), m.
    pub const ODOMETRY_JITTER_M: [f64; 2] = [0.0, 100.0];
    /// Dwell at each stop, s.
    pub const DWELL_S: [f64; 2] = [0.0, 3600.0];
    /// Output samples of one run: fewer give no usable recording (an
    /// identification or an estimate needs several hundred), more would
    /// hold gigabytes in memory.
    pub const SAMPLES: [f64; 2] = [200.0, 5e7];
    /// Integrator steps of one run (a step is at most 1 ms): about an hour
    /// of compute on one core at most (about 10 us a step).
    pub const STEPS: f64 = 2e8;
}

/// Errors from running a simulation.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Vehicle(#[from] VehicleError),
    #[error("run config {field}: {reason}")]
    Config { field: String, reason: String },
    #[error("run config file: {0}")]
    Parse(String),
    #[error("track covers {from_m} to {to_m} m but the run needs {need_from_m} to {need_to_m} m")]
    TrackTooShort {
        from_m: f64,
        to_m: f64,
        need_from_m: f64,
        need_to_m: f64,
    },
    #[error("the run would last more than {MAX_DURATION_S} s")]
    TooLong,
    #[error("the integration diverged: `{channel}` is not finite at t = {time_s} s (a suspension element beyond its range, or too large an irregularity)")]
    Diverged { channel: String, time_s: f64 },
}

/// One simulated run (a scenario file's `[run]` table, or built in code).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Constant speed, m/s (exclusive with `speed_points`).
    pub speed_mps: Option<f64>,
    /// Piecewise-linear speed over chainage `[[x_m, v_mps], ...]`; 0 is a stop.
    pub speed_points: Option<Vec<[f64; 2]>>,
    /// Time spent standing at each stop, s.
    pub stop_dwell_s: f64,
    /// Chainage of the leading wheelset at the start, m.
    pub start_m: f64,
    /// Distance run by the leading wheelset, m.
    pub length_m: f64,
    /// Output sample rate, Hz (the thesis used 20 Hz).
    pub sample_rate_hz: f64,
    /// Anti-alias cut-off, Hz; default 0.4 x the sample rate.
    pub anti_alias_hz: Option<f64>,
    /// Passengers, 80 kg each, added to the car body.
    pub passengers: u32,
    /// Further load on the car body, kg.
    pub extra_mass_kg: f64,
    /// Accelerometers; default: the named `layout`, else the thesis's.
    pub sensors: Option<Vec<SensorSpec>>,
    /// A named sensor layout (`vehicle::LAYOUTS`) used when `sensors` is unset.
    pub layout: Option<String>,
    /// White noise density, micro-g per root hertz.
    pub noise_ug_rthz: f64,
    /// Constant offset on every channel, m/s^2.
    pub bias_mps2: f64,
    /// Relative scale error of the odometry (0.001 = +0.1 %).
    pub odometry_scale_error: f64,
    /// Standard deviation of the reported position's jitter, m.
    pub odometry_jitter_m: f64,
    pub seed: u64,
    pub vehicle_id: String,
    pub line: String,
    /// `increasing` (the older `up` means the same) or `decreasing`: the
    /// leading wheelset runs from `start_m` down to `start_m - length_m`.
    pub direction: String,
    pub date: String,
    pub run_id: String,
    /// The track within the line (recording metadata `track`); None: left out (track `1`).
    pub track: Option<String>,
    /// The car's end that leads, `A` or `B` (metadata `leading_end`); None:
    /// A, left out. With B the car runs turned round: its sensors sit where
    /// `run::turned_round` puts them.
    pub leading_end: Option<String>,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            speed_mps: None,
            speed_points: None,
            stop_dwell_s: 10.0,
            start_m: 0.0,
            length_m: 1000.0,
            sample_rate_hz: 200.0,
            anti_alias_hz: None,
            passengers: 0,
            extra_mass_kg: 0.0,
            sensors: None,
            layout: None,
            noise_ug_rthz: 0.0,
            bias_mps2: 0.0,
            odometry_scale_error: 0.0,
            odometry_jitter_m: 0.0,
            seed: 0,
            vehicle_id: "veh-1".into(),
            line: "line-1".into(),
            direction: "up".into(),
            date: "2000-01-01".into(),
            run_id: "run-1".into(),
            track: None,
            leading_end: None,
        }
    }
}

impl RunConfig {
    pub fn from_toml(text: &str) -> Result<Self, SimError> {
        toml::from_str(text).map_err(|e| SimError::Parse(e.to_string()))
    }

    /// Car-body load added by passengers and extra mass, kg.
    pub fn added_mass_kg(&self) -> f64 {
        self.passengers as f64 * PASSENGER_KG + self.extra_mass_kg
    }
}

/// Runs `vehicle` over `track` as `run` says and returns the recording:
/// checks (`run`), the integration with the sensors' readings (`sensors`),
/// the recording (`output`).
pub fn simulate(track: &Track, vehicle: &VehicleParams, run: &RunConfig) -> Result<Recording, SimError> {
    if run.decreasing()? {
        simulate_decreasing(track, vehicle, run)
    } else {
        simulate_increasing(track, vehicle, run)
    }
}

/// Whether `direction` runs against the km: `decreasing` does;
/// `increasing` and the older `up` do not; any other is refused, in words
/// that name the value.
pub fn is_decreasing(direction: &str) -> Result<bool, String> {
    match direction {
        "decreasing" => Ok(true),
        "increasing" | "up" => Ok(false),
        other => Err(format!(
            "direction `{other}`: `increasing` or `decreasing` (the older `up` means increasing)"
        )),
    }
}

impl RunConfig {
    /// [`is_decreasing`] of the run's `direction`.
    pub fn decreasing(&self) -> Result<bool, SimError> {
        is_decreasing(&self.direction).map_err(|reason| SimError::Config {
            field: "direction".into(),
            reason,
        })
    }
}

/// A run in decreasing chainage (DESIGN.md "Running direction and the
/// track frame") is the same physics as a run in increasing chainage over
/// the track as the car sees it: the track turned round (a chainage `x`
/// becomes `x0 + x_end - x`) with its rails swapped, lateral positive to
/// the car's left. That run is simulated, and its positions are turned
/// back; its channels and truth stay in the travel frame.
fn simulate_decreasing(track: &Track, vehicle: &VehicleParams, run: &RunConfig) -> Result<Recording, SimError> {
    let n = track.len();
    if n < 2 {
        return Err(run::cfg("track", "needs at least two samples and a positive step"));
    }
    let (t0, t1) = (track.x(0), track.x(n - 1));
    if run.start_m > t1 || run.start_m - run.length_m < t0 {
        return Err(SimError::TrackTooShort {
            from_m: t0,
            to_m: t1,
            need_from_m: run.start_m - run.length_m,
            need_to_m: run.start_m,
        });
    }
    let flip = t0 + t1;
    let turned = |v: &[f64], sign: f64| -> Vec<f64> { v.iter().rev().map(|x| sign * x).collect() };
    let seen = Track {
        x0: track.x0,
        dx: track.dx,
        lat_left: turned(&track.lat_right, -1.0),
        lat_right: turned(&track.lat_left, -1.0),
        vert_left: turned(&track.vert_right, 1.0),
        vert_right: turned(&track.vert_left, 1.0),
        // a left curve seen from the other way is a right curve
        curvature: turned(&track.curvature, -1.0),
        cant_mm: turned(&track.cant_mm, 1.0),
        meta: track.meta.clone(),
    };
    let mut forward = run.clone();
    forward.direction = "increasing".into();
    forward.start_m = flip - run.start_m;
    forward.speed_points = run
        .speed_points
        .as_ref()
        .map(|p| p.iter().map(|&[x, v]| [flip - x, v]).collect());
    let mut rec = simulate_increasing(&seen, vehicle, &forward)?;
    for x in rec.x.iter_mut().chain(rec.x_reported.iter_mut().flatten()) {
        *x = flip - *x;
    }
    rec.meta.direction = "decreasing".into();
    Ok(rec)
}

fn simulate_increasing(track: &Track, vehicle: &VehicleParams, run: &RunConfig) -> Result<Recording, SimError> {
    let (plan, cutoff) = run::check_on_track(track, run)?;
    let model = Model::new(vehicle, run.added_mass_kg(), plan.dt)?;
    let mut motion = Motion::new(run.speed_profile()?, run.stop_dwell_s, run.start_m)?;
    let sensors = run::run_sensors(run, vehicle)?;
    let pos: Vec<[f64; 3]> = sensors.iter().map(|s| s.position(vehicle)).collect();
    let mounts: Vec<(usize, [f64; 3])> = sensors.iter().map(|s| s.mounted(vehicle)).collect();
    let readings = sensors::read_sensors(track, &model, &mut motion, run, &plan, cutoff, &sensors, &mounts)?;
    output::recording(track, vehicle, run, &sensors, &pos, readings)
}
