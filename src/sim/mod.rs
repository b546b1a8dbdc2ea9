//! Scenarios and the integrator driver: runs a vehicle over a track and
//! writes what its floor accelerometers would have recorded.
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

mod motion;
pub mod scenario;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::data::{Recording, RecordingMeta, Track, Truth};
use crate::rng::Rng;
use crate::vehicle::{
    default_sensors, specific_force, AntiAlias, Inputs, Model, RailInput, SensorSpec, State, VehicleError,
    VehicleParams, CAR, NQ,
};
use motion::Motion;

/// Mass of one passenger, kg.
pub const PASSENGER_KG: f64 = 80.0;
/// Largest integrator step, s: keeps RK4 well inside its stability region
/// for the wheel-on-rail vertical modes (about 70 Hz, damped) and creep.
const MAX_DT: f64 = 1e-3;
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
    pub direction: String,
    pub date: String,
    pub run_id: String,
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

    fn speed_profile(&self) -> Result<Vec<[f64; 2]>, SimError> {
        let [lo, hi] = limits::SPEED_MPS;
        match (&self.speed_mps, &self.speed_points) {
            (Some(v), None) => {
                if !(lo..=hi).contains(v) {
                    return Err(cfg("speed_mps", &format!("{v} m/s is outside {lo}..{hi} m/s")));
                }
                Ok(vec![[self.start_m, *v]])
            }
            (None, Some(p)) => {
                if let Some(q) = p.iter().find(|q| !(q[1] == 0.0 || (lo..=hi).contains(&q[1]))) {
                    return Err(cfg(
                        "speed_points",
                        &format!(
                            "{} m/s at {} m: a speed is 0 (a stop) or within {lo}..{hi} m/s",
                            q[1], q[0]
                        ),
                    ));
                }
                Ok(p.clone())
            }
            (Some(_), Some(_)) => Err(cfg("speed_mps", "give speed_mps or speed_points, not both")),
            (None, None) => Err(cfg("speed_mps", "give speed_mps or speed_points")),
        }
    }
}

/// A checked run: its integrator step and the output decimation.
struct Plan {
    dt: f64,
    decim: usize,
}

impl RunConfig {
    /// Checks every field against [`limits`] and the run's size (samples and
    /// integrator steps, from its duration in closed form) without
    /// allocating; the track is checked by [`simulate`].
    pub fn check(&self) -> Result<(), SimError> {
        self.plan().map(|_| ())
    }

    fn plan(&self) -> Result<Plan, SimError> {
        let within = |field: &str, v: f64, [lo, hi]: [f64; 2], unit: &str| {
            if (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(cfg(field, &format!("{v}{unit} is outside {lo}..{hi}{unit}")))
            }
        };
        let fs = self.sample_rate_hz;
        within("sample_rate_hz", fs, limits::RATE_HZ, " Hz")?;
        if !(self.length_m > 0.0 && self.length_m <= limits::LENGTH_M) {
            return Err(cfg(
                "length_m",
                &format!(
                    "{} m: must be above 0 and at most {} m",
                    self.length_m,
                    limits::LENGTH_M
                ),
            ));
        }
        within("start_m", self.start_m, [-limits::START_M, limits::START_M], " m")?;
        within(
            "added mass (passengers x 80 kg + extra_mass_kg)",
            self.added_mass_kg(),
            limits::ADDED_MASS_KG,
            " kg",
        )?;
        within("noise_ug_rthz", self.noise_ug_rthz, limits::NOISE_UG_RTHZ, "")?;
        within(
            "bias_mps2",
            self.bias_mps2,
            [-limits::BIAS_MPS2, limits::BIAS_MPS2],
            " m/s^2",
        )?;
        for s in self.sensors.iter().flatten() {
            if let Some(d) = s.noise_ug_rthz {
                within(
                    &format!("sensor {} noise_ug_rthz", s.channel()),
                    d,
                    limits::NOISE_UG_RTHZ,
                    "",
                )?;
            }
            if let Some(b) = s.bias_mps2 {
                within(
                    &format!("sensor {} bias_mps2", s.channel()),
                    b,
                    [-limits::BIAS_MPS2, limits::BIAS_MPS2],
                    " m/s^2",
                )?;
            }
        }
        within(
            "odometry_scale_error",
            self.odometry_scale_error,
            [-limits::ODOMETRY_SCALE, limits::ODOMETRY_SCALE],
            "",
        )?;
        within(
            "odometry_jitter_m",
            self.odometry_jitter_m,
            limits::ODOMETRY_JITTER_M,
            " m",
        )?;
        within("stop_dwell_s", self.stop_dwell_s, limits::DWELL_S, " s")?;
        let (dt, decim) = step_for(fs);
        let motion = Motion::new(self.speed_profile()?, self.stop_dwell_s, self.start_m)?;
        let duration = motion.travel_time(self.start_m + self.length_m);
        let samples = (duration * fs).floor() + 1.0;
        let [fewest, most] = limits::SAMPLES;
        if samples < fewest {
            return Err(cfg(
                "length_m",
                &format!(
                    "the run lasts {duration:.2} s, {samples} samples at {fs} Hz; at least {fewest} are needed: \
                     lengthen the run, lower the speed or raise sample_rate_hz"
                ),
            ));
        }
        if samples > most {
            return Err(cfg(
                "length_m",
                &format!(
                    "the run lasts {duration:.0} s, {samples:.3e} samples at {fs} Hz; at most {most:.0e} per run: \
                     shorten the run, raise the speed or lower sample_rate_hz"
                ),
            ));
        }
        let steps = duration / dt;
        if steps > limits::STEPS {
            return Err(cfg(
                "length_m",
                &format!(
                    "the run lasts {duration:.0} s, {steps:.3e} integrator steps of {dt} s; at most {:.0e}: \
                     shorten the run or raise the speed",
                    limits::STEPS
                ),
            ));
        }
        Ok(Plan { dt, decim })
    }
}

fn cfg(field: &str, reason: &str) -> SimError {
    SimError::Config {
        field: field.into(),
        reason: reason.into(),
    }
}

/// What the integrator exposes at each step, before stepping.
pub(crate) struct StepView<'a> {
    pub t: f64,
    pub x: f64,
    pub v: f64,
    pub accel: f64,
    /// The train has stopped for good.
    pub ended: bool,
    pub state: &'a State,
    pub deriv: &'a State,
}

fn rail_input(track: &Track, x: f64, v: f64) -> RailInput {
    let h = track.dx;
    let c = track.at(x);
    let p = track.at(x + h);
    let m = track.at(x - h);
    let mut r = RailInput::default();
    for k in 0..4 {
        r.pos[k] = c[k] * 1e-3;
        r.rate[k] = v * (p[k] - m[k]) * 1e-3 / (2.0 * h);
    }
    r
}

fn inputs(track: &Track, model: &Model, x: f64, v: f64, accel: f64) -> Inputs {
    let mut inp = Inputs {
        speed: v,
        accel,
        ..Inputs::default()
    };
    for (r, off) in inp.rails.iter_mut().zip(model.offsets) {
        *r = rail_input(track, x - off, v);
    }
    inp
}

/// Fixed-step RK4 from static equilibrium; calls `obs` at every step and
/// stops when it returns false.
pub(crate) fn integrate(
    track: &Track,
    model: &Model,
    motion: &mut Motion,
    dt: f64,
    mut obs: impl FnMut(&StepView) -> bool,
) -> Result<(), SimError> {
    let mut s = model.equilibrium(&inputs(track, model, motion.x, motion.v, 0.0))?;
    let (mut k1, mut k2, mut k3, mut k4) = ([0.0; _], [0.0; _], [0.0; _], [0.0; _]);
    let mut tmp: State = [0.0; _];
    let act = model.active_states();
    let mut t = 0.0;
    loop {
        if t > MAX_DURATION_S {
            return Err(SimError::TooLong);
        }
        let (x0, v0) = (motion.x, motion.v);
        motion.advance(dt);
        let (x1, v1) = (motion.x, motion.v);
        let accel = (v1 - v0) / dt;
        let xm = 0.5 * (x0 + x1) - 0.125 * accel * dt * dt;
        let vm = 0.5 * (v0 + v1);
        let in0 = inputs(track, model, x0, v0, accel);
        let inm = inputs(track, model, xm, vm, accel);
        let in1 = inputs(track, model, x1, v1, accel);
        model.deriv(&s, &in0, &mut k1);
        let view = StepView {
            t,
            x: x0,
            v: v0,
            accel,
            ended: motion.ended,
            state: &s,
            deriv: &k1,
        };
        if !obs(&view) {
            return Ok(());
        }
        for &i in &act {
            tmp[i] = s[i] + 0.5 * dt * k1[i];
        }
        model.deriv(&tmp, &inm, &mut k2);
        for &i in &act {
            tmp[i] = s[i] + 0.5 * dt * k2[i];
        }
        model.deriv(&tmp, &inm, &mut k3);
        for &i in &act {
            tmp[i] = s[i] + dt * k3[i];
        }
        model.deriv(&tmp, &in1, &mut k4);
        for &i in &act {
            s[i] += dt / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
        }
        t += dt;
    }
}

/// Integrator step and decimation factor for an output rate.
fn step_for(rate_hz: f64) -> (f64, usize) {
    let m = (1.0 / (rate_hz * MAX_DT)).ceil().max(1.0) as usize;
    (1.0 / (rate_hz * m as f64), m)
}

/// Runs `vehicle` over `track` as `run` says and returns the recording.
pub fn simulate(track: &Track, vehicle: &VehicleParams, run: &RunConfig) -> Result<Recording, SimError> {
    let Plan { dt, decim } = run.plan()?;
    let fs = run.sample_rate_hz;
    let extra = run.added_mass_kg();
    let x_end = run.start_m + run.length_m;
    if track.len() < 2 || track.dx.is_nan() || track.dx <= 0.0 {
        return Err(cfg("track", "needs at least two samples and a positive step"));
    }
    let (t0, t1) = (track.x(0), track.x(track.len() - 1));
    if run.start_m < t0 || x_end > t1 {
        return Err(SimError::TrackTooShort {
            from_m: t0,
            to_m: t1,
            need_from_m: run.start_m,
            need_to_m: x_end,
        });
    }
    let cutoff = run.anti_alias_hz.unwrap_or(0.4 * fs);
    if !(cutoff > 0.0 && cutoff < 0.5 / dt) {
        return Err(cfg("anti_alias_hz", "must lie between 0 and half the integrator rate"));
    }
    let model = Model::new(vehicle, extra, dt)?;
    let mut motion = Motion::new(run.speed_profile()?, run.stop_dwell_s, run.start_m)?;
    let sensors = match (&run.sensors, &run.layout) {
        (Some(s), _) => s.clone(),
        (None, Some(name)) => {
            crate::vehicle::layout(name, vehicle)
                .ok_or_else(|| {
                    cfg(
                        "layout",
                        &format!(
                            "unknown layout `{name}` (known: {})",
                            crate::vehicle::LAYOUTS.join(", ")
                        ),
                    )
                })?
                .sensors
        }
        (None, None) => default_sensors(vehicle),
    };
    if sensors.is_empty() {
        return Err(cfg("sensors", "needs at least one sensor"));
    }
    let mut names = BTreeMap::new();
    for (i, sp) in sensors.iter().enumerate() {
        if names.insert(sp.channel(), i).is_some() {
            return Err(cfg("sensors", &format!("channel {} appears twice", sp.channel())));
        }
    }
    let pos: Vec<[f64; 3]> = sensors.iter().map(|s| s.position(vehicle)).collect();
    let mut filters: Vec<AntiAlias> = sensors.iter().map(|_| AntiAlias::new(cutoff, 1.0 / dt)).collect();
    let mut out: Vec<Vec<f64>> = vec![Vec::new(); sensors.len()];
    let (mut ts, mut xs, mut vs) = (Vec::new(), Vec::new(), Vec::new());
    let mut n = 0usize;
    let mut until_out = 0usize;
    integrate(track, &model, &mut motion, dt, |sv| {
        // Every `decim`-th integrator step is an output sample.
        let out_step = until_out == 0;
        until_out = if out_step { decim - 1 } else { until_out - 1 };
        let q = &sv.state[CAR * 6..CAR * 6 + 6];
        let acc = &sv.deriv[NQ + CAR * 6..NQ + CAR * 6 + 6];
        for (i, sp) in sensors.iter().enumerate() {
            let a = specific_force(sp.direction, &pos[i], q, acc, sv.accel);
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
    let mut acc = BTreeMap::new();
    for (i, sp) in sensors.iter().enumerate() {
        let mut ch = std::mem::take(&mut out[i]);
        ch.truncate(keep);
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
    let mut rng = Rng::derive(run.seed, 0);
    let x_reported: Vec<f64> = xs
        .iter()
        .map(|&x| {
            let j = if run.odometry_jitter_m > 0.0 {
                run.odometry_jitter_m * rng.normal()
            } else {
                0.0
            };
            run.start_m + (x - run.start_m) * (1.0 + run.odometry_scale_error) + j
        })
        .collect();
    let mut truth = Truth::default();
    for &x in &xs {
        let r = track.at(x);
        truth.lat_left.push(r[0]);
        truth.lat_right.push(r[1]);
        truth.vert_left.push(r[2]);
        truth.vert_right.push(r[3]);
    }
    let meta = RecordingMeta {
        sample_rate_hz: fs,
        vehicle_id: run.vehicle_id.clone(),
        vehicle_type: vehicle.name.clone(),
        mass_kg: vehicle.car_body.mass + extra,
        line: run.line.clone(),
        direction: run.direction.clone(),
        date: run.date.clone(),
        run_id: run.run_id.clone(),
        sensors: sensors
            .iter()
            .zip(&pos)
            .map(|(s, p)| (s.channel(), (*p).into()))
            .collect(),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::{preset, ContactModel};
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
        let mut motion =
            Motion::new(run.speed_profile().expect("speed"), run.stop_dwell_s, run.start_m).expect("motion");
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
}
