//! The integrator: fixed-step RK4 of the vehicle model from its static
//! equilibrium, each wheelset reading the track at its own chainage.
//!
//! Layer: simulation (a test-data generator beside the analysis layer). May
//! import the vehicle model, the track and data types; nothing above.

use super::motion::Motion;
use super::{SimError, MAX_DURATION_S};
use crate::data::Track;
use crate::vehicle::{Inputs, Model, RailInput, State};

/// Largest integrator step, s: keeps RK4 well inside its stability region
/// for the wheel-on-rail vertical modes (about 70 Hz, damped) and creep.
const MAX_DT: f64 = 1e-3;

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
    // The stages update every state, active or not: an inactive one starts
    // at zero with a zero derivative and stays zero, so looping over all of
    // them gives the same numbers as over the active ones, and vectorises.
    debug_assert!((0..s.len()).all(|i| s[i] == 0.0 || model.active_states().contains(&i)));
    let mut t = 0.0;
    // The rails and creep speeds at the end of a step are those at the start
    // of the next (they depend on chainage and speed only): find them once.
    let mut next = None;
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
        let (in0, c0) = match next {
            Some((rails, c)) => (
                Inputs {
                    speed: v0,
                    accel,
                    rails,
                },
                c,
            ),
            None => (inputs(track, model, x0, v0, accel), model.creep_speed(v0)),
        };
        let (inm, cm) = (inputs(track, model, xm, vm, accel), model.creep_speed(vm));
        let (in1, c1) = (inputs(track, model, x1, v1, accel), model.creep_speed(v1));
        next = Some((in1.rails, c1));
        model.deriv_at(&s, &in0, c0, &mut k1);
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
        for i in 0..s.len() {
            tmp[i] = s[i] + 0.5 * dt * k1[i];
        }
        model.deriv_at(&tmp, &inm, cm, &mut k2);
        for i in 0..s.len() {
            tmp[i] = s[i] + 0.5 * dt * k2[i];
        }
        model.deriv_at(&tmp, &inm, cm, &mut k3);
        for i in 0..s.len() {
            tmp[i] = s[i] + dt * k3[i];
        }
        model.deriv_at(&tmp, &in1, c1, &mut k4);
        for i in 0..s.len() {
            s[i] += dt / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
        }
        t += dt;
    }
}

/// Integrator step and decimation factor for an output rate.
pub(super) fn step_for(rate_hz: f64) -> (f64, usize) {
    let m = (1.0 / (rate_hz * MAX_DT)).ceil().max(1.0) as usize;
    (1.0 / (rate_hz * m as f64), m)
}
