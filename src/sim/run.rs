//! Checks of a run before any work: its config against [`limits`] and its
//! size (samples and integrator steps, in closed form, without allocating),
//! then against the track it runs on and the vehicle's sensors.
//!
//! Layer: simulation (a test-data generator beside the analysis layer). May
//! import the vehicle model, the track and data types; nothing above.

use super::integrate::step_for;
use super::motion::Motion;
use super::{limits, RunConfig, SimError};
use crate::data::Track;
use crate::vehicle::{default_sensors, SensorSpec, VehicleParams};
use std::collections::BTreeMap;

impl RunConfig {
    pub(super) fn speed_profile(&self) -> Result<Vec<[f64; 2]>, SimError> {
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
pub(super) struct Plan {
    pub dt: f64,
    pub decim: usize,
}

impl RunConfig {
    /// Checks every field against [`limits`] and the run's size (samples and
    /// integrator steps, from its duration in closed form) without
    /// allocating; the track is checked by [`simulate`].
    pub fn check(&self) -> Result<(), SimError> {
        self.plan().map(|_| ())
    }

    pub(super) fn plan(&self) -> Result<Plan, SimError> {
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
        let mut profile = self.speed_profile()?;
        if self.decreasing()? {
            // the same motion measured the way the run goes: chainages
            // turned round about the start
            profile = profile.iter().map(|&[x, v]| [2.0 * self.start_m - x, v]).collect();
        }
        let motion = Motion::new(profile, self.stop_dwell_s, self.start_m)?;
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

pub(super) fn cfg(field: &str, reason: &str) -> SimError {
    SimError::Config {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Checks a run against the track it runs on (it must cover the whole run)
/// and its anti-alias cut-off against the integrator rate; returns the
/// plan and the cut-off, Hz.
pub(super) fn check_on_track(track: &Track, run: &RunConfig) -> Result<(Plan, f64), SimError> {
    let plan = run.plan()?;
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
    let cutoff = run.anti_alias_hz.unwrap_or(0.4 * run.sample_rate_hz);
    if !(cutoff > 0.0 && cutoff < 0.5 / plan.dt) {
        return Err(cfg("anti_alias_hz", "must lie between 0 and half the integrator rate"));
    }
    Ok((plan, cutoff))
}

/// The run's accelerometers: its own list, else its named layout on this
/// vehicle, else the vehicle's default; at least one, no channel twice,
/// each on its mounting body ([`SensorSpec::mount_problem`]).
pub(super) fn run_sensors(run: &RunConfig, vehicle: &VehicleParams) -> Result<Vec<SensorSpec>, SimError> {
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
    let sensors = match run.leading_end.as_deref() {
        None | Some("A") => sensors,
        Some("B") => sensors.iter().map(turned_round).collect::<Result<_, _>>()?,
        Some(other) => return Err(cfg("leading_end", &format!("`{other}`: `A` or `B`"))),
    };
    if sensors.is_empty() {
        return Err(cfg("sensors", "needs at least one sensor"));
    }
    let mut names = BTreeMap::new();
    for (i, sp) in sensors.iter().enumerate() {
        if names.insert(sp.channel(), i).is_some() {
            return Err(cfg("sensors", &format!("channel {} appears twice", sp.channel())));
        }
        if let Some(why) = sp.mount_problem(vehicle) {
            return Err(cfg(&format!("sensor {}", sp.channel()), &why));
        }
    }
    Ok(sensors)
}

/// A sensor of the car as the travel frame sees it when end B leads: the
/// car is turned round under it, so its position's x and y change sign, a
/// sensor on the leading bogie is on the trailing one and the reverse, and
/// its place's `left` and `right` trade names (DESIGN.md "Raw run": the
/// names `ingest` gives such a sensor). Its channels are then read in the
/// travel frame like any other's. The trailing wheelsets' axle boxes are
/// not modelled, so an axle-box sensor cannot lead with end B.
fn turned_round(s: &SensorSpec) -> Result<SensorSpec, SimError> {
    use crate::vehicle::Mount;
    let mount = match s.mount {
        Mount::Car => Mount::Car,
        Mount::BogieFront => Mount::BogieRear,
        Mount::BogieRear => Mount::BogieFront,
        Mount::AxleFront => {
            return Err(cfg(
                "leading_end",
                &format!(
                    "B with the axle-box sensor {}: with end B leading it rides on a trailing wheelset, whose axle boxes are not modelled",
                    s.channel()
                ),
            ))
        }
    };
    let place = crate::vehicle::swap_sides(&s.place);
    Ok(SensorSpec {
        place,
        mount,
        x: -s.x,
        y: -s.y,
        ..s.clone()
    })
}
