//! The integrator: fixed-step RK4 of the vehicle model from its static
//! equilibrium, each wheelset reading the track at its own chainage.
//!
//! Layer: simulation (a test-data generator beside the analysis layer). May
//! import the vehicle model, the track and data types; nothing above.

use super::motion::Motion;
use super::{SimError, MAX_DURATION_S};
use crate::data::Track;
use crate::track::shape::{roll, roll_and_slope, RAIL_CENTRES_M};
use crate::vehicle::{wheelset, Inputs, Model, RailInput, State, CAR, G, NB};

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
    if !track.is_straight() {
        shaped(track, model, x, v, accel, &mut inp);
    }
    inp
}

/// Half the distance between the rails' running centres, m.
const HALF_RAILS_M: f64 = 0.5 * RAIL_CENTRES_M;

/// What a curve adds to the inputs with the leading wheelset at `x`. The
/// model's frame follows the track at the car body's centre, rolled by the
/// cant there (the bodies' coordinates stay small against it): every body
/// is pushed by the frame's curving and by the cant's share of gravity at
/// its own chainage, each wheelset's rails sit off the frame's axis by the
/// curve's versine, turned by its tangent and rolled by the twist of a
/// transition, and the wheels' creepages see the frame turning.
fn shaped(track: &Track, model: &Model, x: f64, v: f64, accel: f64, inp: &mut Inputs) {
    let offsets = model.body_offsets();
    let xc = x - offsets[CAR];
    // one lookup per body: curvature, cant and their slopes
    let at: [[f64; 4]; NB] = std::array::from_fn(|b| track.shape_slopes_at(x - offsets[b]));
    let [kc, dkc, hc, _] = at[CAR];
    let phic = roll(kc, hc);
    let (sphi, cphi) = phic.sin_cos();
    // the frame turns at v kappa; in a transition that turning accelerates
    let yaw = -(accel * kc + v * v * dkc);
    for (b, [kb, ..]) in at.iter().enumerate() {
        inp.frame[b] = [
            -(v * v * kb * cphi + G * sphi),
            G * (1.0 - cphi) + v * v * kb * sphi,
            yaw,
        ];
    }
    // the rails' roll and its slope along the chainage
    let roll_slope = |[k, _, h, dh]: [f64; 4]| roll_and_slope(k, h, dh);
    let (_, dphic) = roll_slope(at[CAR]);
    for (j, (r, off)) in inp.rails.iter_mut().zip(model.offsets).enumerate() {
        let d = offsets[CAR] - off;
        let kw = at[wheelset(j)][0];
        // the centreline at d ahead of the frame's origin, off its axis
        // (exact where the curvature is linear, as along a clothoid), and
        // its rate as the frame moves on; the rails' roll there against
        // the frame's
        let [km, dkm, ..] = track.shape_slopes_at(xc + 0.5 * d);
        let y = d * d / 6.0 * (kc + 2.0 * km);
        let dy = v * d * d / 6.0 * (dkc + 2.0 * dkm);
        let (phiw, dphiw) = roll_slope(at[wheelset(j)]);
        let (z, dz) = (HALF_RAILS_M * (phiw - phic), v * HALF_RAILS_M * (dphiw - dphic));
        for k in [0, 1] {
            r.pos[k] += y;
            r.rate[k] += dy;
        }
        for (k, s) in [(2, 1.0), (3, -1.0)] {
            r.pos[k] += s * z;
            r.rate[k] += s * dz;
        }
        r.yaw = 0.5 * d * (kc + kw);
        r.kappa = kw;
    }
}

/// The lateral specific force of the model's frame at a sensor on body
/// `body` at `p` (relative to its centre), and its vertical one less 1 g,
/// m/s^2, with the leading wheelset at `x`: a curve's cant deficiency
/// `v^2 kappa cos(phi) + g sin(phi)` and the extra load; zero on straight,
/// level track.
pub(super) fn frame_at_sensor(track: &Track, model: &Model, x: f64, v: f64, (body, p): &(usize, [f64; 3])) -> [f64; 2] {
    if track.is_straight() {
        return [0.0; 2];
    }
    let offsets = model.body_offsets();
    let (kc, hc) = track.shape_at(x - offsets[CAR]);
    let (sphi, cphi) = roll(kc, hc).sin_cos();
    let ks = track.shape_at(x - offsets[*body] + p[0]).0;
    [v * v * ks * cphi + G * sphi, G * cphi - v * v * ks * sphi - G]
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
            Some((rails, frame, c)) => (
                Inputs {
                    speed: v0,
                    accel,
                    rails,
                    frame,
                },
                c,
            ),
            None => (inputs(track, model, x0, v0, accel), model.creep_speed(v0)),
        };
        let (inm, cm) = (inputs(track, model, xm, vm, accel), model.creep_speed(vm));
        let (in1, c1) = (inputs(track, model, x1, v1, accel), model.creep_speed(v1));
        next = Some((in1.rails, in1.frame, c1));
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
