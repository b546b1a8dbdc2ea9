//! Equations of motion: seven rigid bodies (car body, two bogie frames, four
//! wheelsets) joined by suspension elements, on elastic rails.
//!
//! Coordinates are small displacements from the unloaded nominal geometry in
//! a frame that moves with the train (x forward, y left, z up; roll, pitch,
//! yaw right-handed about x, y, z). Gravity is applied explicitly, so the
//! static sag of every spring is part of the solution; suspension moments use
//! the rotated attachment arm, which gives the usual gravitational (M g h)
//! roll and pitch stiffness of a body on springs below its centre of mass.
//!
//! Layer: physical models (`vehicle`, `track`, `sim` sit beside the kernels
//! at the bottom: the simulator, not the estimator). May import `track` and
//! the rest of `vehicle`; not `ident` or anything above (tests excepted).

use super::params::{ContactModel, Damper, VehicleParams};
use super::VehicleError;
use faer::{Mat, Par};

/// Gravitational acceleration, m/s^2.
pub(crate) const G: f64 = 9.81;
/// Bodies: car body, bogie 1 (leading), bogie 2, wheelsets 1..4 (leading first).
pub(crate) const NB: usize = 7;
/// Generalised coordinates, six per body (wheelsets lock x and pitch).
pub(crate) const NQ: usize = NB * 6;
/// Wheelsets.
pub(crate) const NW: usize = 4;
/// First rail lateral deflection state (left, right per wheelset).
pub(crate) const RAIL0: usize = 2 * NQ;
/// First yaw-damper stroke state.
pub(crate) const MAXW0: usize = RAIL0 + 2 * NW;
/// Yaw dampers (two per bogie).
const NMAXW: usize = 4;
/// Full state length.
pub(crate) const NS: usize = MAXW0 + NMAXW;

pub(crate) type State = [f64; NS];

/// Car body index.
pub(crate) const CAR: usize = 0;
/// Body index of bogie `i` (0 leading).
pub(crate) const fn bogie(i: usize) -> usize {
    1 + i
}
/// Body index of wheelset `j` (0 leading).
pub(crate) const fn wheelset(j: usize) -> usize {
    3 + j
}

/// Rail geometry under one wheelset: positions (m) `[lat_left, lat_right,
/// vert_left, vert_right]` and their time rates (m/s).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct RailInput {
    pub pos: [f64; 4],
    pub rate: [f64; 4],
    /// The rails' direction at the wheelset against the model's frame, rad
    /// (a curve's tangent turns along the car).
    pub yaw: f64,
    /// The track's curvature at the wheelset, 1/m: the frame turns at
    /// speed x curvature, which the wheels' creepages see.
    pub kappa: f64,
}

/// Everything outside the vehicle at one instant.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Inputs {
    /// Forward speed, m/s.
    pub speed: f64,
    /// Forward acceleration of the moving frame, m/s^2.
    pub accel: f64,
    pub rails: [RailInput; NW],
    /// Per body, what the model's frame (following the track at the car
    /// body's centre, rolled by its cant) adds to it: lateral and vertical
    /// force per unit mass (curving and the cant's share of gravity), m/s^2,
    /// and yaw moment per unit yaw inertia (the frame's turning
    /// accelerating in a transition), rad/s^2. Zero on straight, level track.
    pub frame: [[f64; 3]; NB],
}

#[derive(Debug, Clone)]
enum Law {
    /// Spring, bilinear damper (none where both its rates are zero) and a
    /// bump stop beyond `gap`.
    Spring {
        k: f64,
        damper: Option<Damper>,
        gap: f64,
        k_gap: f64,
    },
    /// Damper in series with a spring; `slot` holds the damper stroke.
    Maxwell { k: f64, damper: Damper, slot: usize },
}

#[derive(Debug, Clone)]
struct Element {
    a: usize,
    pa: [f64; 3],
    b: usize,
    pb: [f64; 3],
    axis: usize,
    /// Acts on the relative rotation about `axis` instead of a translation.
    rot: bool,
    law: Law,
}

/// The assembled vehicle, ready for evaluation.
#[derive(Debug, Clone)]
pub(crate) struct Model {
    pub mass: [f64; NQ],
    pub free: [bool; NQ],
    elements: Vec<Element>,
    rigid: bool,
    r0: f64,
    b: f64,
    conicity: f64,
    eps: f64,
    friction: f64,
    saturation: bool,
    f: [f64; 4],
    flange_gap: f64,
    flange_k: f64,
    /// Creep regularisation speed, m/s.
    pub v_reg: f64,
    spin_inertia: f64,
    rail_k: [f64; 2],
    rail_c: [f64; 2],
    /// Chainage of each wheelset behind the leading one, m.
    pub offsets: [f64; NW],
    n_maxwell: usize,
}

/// The regularised creep speeds of [`Model::creep_speed`].
#[derive(Clone, Copy)]
pub(crate) struct CreepSpeed {
    ve: f64,
    kin: f64,
}

// The element loop runs a few hundred times per derivative. Each
// translational element is evaluated by `translational::<AXIS>` with its
// axis a constant, on its two bodies' coordinates taken as six-element
// arrays: every index is then known when compiling, and the loop is
// straight-line arithmetic without bounds checks. The operations and their
// order are those of the per-axis formulas (x: q0 + q4 pz - q5 py;
// y: q1 + q5 px - q3 pz; z: q2 + q3 py - q4 px), so the results are the
// same to the bit.
//
// The second body of every element (a bogie or a wheelset) holds it on its
// centre plane, with no arm along x: its end is evaluated with `CENTRE`
// set, which leaves out the products with that zero component. Each adds
// only a signed zero, so every sum keeps its value, zeros aside: no result
// can then differ except in the sign of a zero, and no later step divides
// by such a zero or reads its sign.
/// `(a + b) - c` without the terms that are left out (`None`).
#[inline(always)]
fn sum(a: Option<f64>, b: Option<f64>, c: Option<f64>) -> f64 {
    let ab = match (a, b) {
        (Some(a), Some(b)) => a + b,
        (Some(x), None) | (None, Some(x)) => x,
        (None, None) => 0.0,
    };
    c.map_or(ab, |c| ab - c)
}

/// Arm component `k`, unless it is the x component of a `CENTRE` arm.
#[inline(always)]
fn comp<const CENTRE: bool>(p: &[f64; 3], k: usize) -> Option<f64> {
    (!(CENTRE && k == 0)).then(|| p[k])
}

/// `x` times arm component `k`, unless that component is left out.
#[inline(always)]
fn times<const CENTRE: bool>(x: f64, p: &[f64; 3], k: usize) -> Option<f64> {
    comp::<CENTRE>(p, k).map(|pk| x * pk)
}

/// Displacement along axis `A` of the point at arm `p` of a body with
/// coordinates `q`.
#[inline(always)]
fn disp<const A: usize, const CENTRE: bool>(q: &[f64; 6], p: &[f64; 3]) -> f64 {
    sum(
        Some(q[A]),
        times::<CENTRE>(q[3 + (A + 1) % 3], p, (A + 2) % 3),
        times::<CENTRE>(q[3 + (A + 2) % 3], p, (A + 1) % 3),
    )
}

/// Adds a force along axis `A` at arm `p` of a body with coordinates `q`
/// and generalised forces `f`, with the arm rotated (component k of the
/// rotated arm is p[k] + rot[k+1] p[k+2] - rot[k+2] p[k+1]).
#[inline(always)]
fn apply<const A: usize, const CENTRE: bool>(f: &mut [f64], q: &[f64; 6], p: &[f64; 3], force: f64) {
    let arm = |k: usize| {
        sum(
            comp::<CENTRE>(p, k),
            times::<CENTRE>(q[3 + (k + 1) % 3], p, (k + 2) % 3),
            times::<CENTRE>(q[3 + (k + 2) % 3], p, (k + 1) % 3),
        )
    };
    f[A] += force;
    f[3 + (A + 1) % 3] += arm((A + 2) % 3) * force;
    f[3 + (A + 2) % 3] -= arm((A + 1) % 3) * force;
}

/// The six coordinates of the body whose first one is at `o`.
#[inline(always)]
fn body(x: &[f64], o: usize) -> &[f64; 6] {
    x[o..o + 6].try_into().expect("six coordinates per body")
}

/// The damper, unless both its rates are zero (then it exerts no force).
fn damper_if_any(d: &Damper) -> Option<Damper> {
    (d.c != 0.0 || d.c_after != 0.0).then(|| d.clone())
}

impl Element {
    /// The force of the element's law at stretch `d` and rate `dd()` (found
    /// only where a damper needs it); a series damper's stroke rate goes to
    /// `ds`.
    #[inline(always)]
    fn force(&self, d: f64, dd: impl FnOnce() -> f64, s: &State, ds: &mut State) -> f64 {
        match &self.law {
            Law::Spring { k, damper, gap, k_gap } => {
                let over = d.abs() - gap;
                let bump = if *k_gap > 0.0 && over > 0.0 {
                    k_gap * over.copysign(d)
                } else {
                    0.0
                };
                // A damper with both rates zero adds a signed zero at any
                // finite rate; `bump` (+0.0 or not zero) follows, so the sum
                // is the same to the bit without it.
                match damper {
                    Some(damper) => k * d + damper.force(dd()) + bump,
                    None => k * d + bump,
                }
            }
            Law::Maxwell { k, damper, slot } => {
                let fm = k * (d - s[*slot]);
                ds[*slot] = damper.velocity(fm);
                fm
            }
        }
    }

    /// A translational element along axis `A`: its force on both bodies.
    #[inline(always)]
    fn translational<const A: usize>(&self, q: &[f64], v: &[f64], s: &State, f: &mut [f64; NQ], ds: &mut State) {
        let (oa, ob) = (self.a * 6, self.b * 6);
        let (qa, qb) = (body(q, oa), body(q, ob));
        let d = disp::<A, false>(qa, &self.pa) - disp::<A, true>(qb, &self.pb);
        let dd = || disp::<A, false>(body(v, oa), &self.pa) - disp::<A, true>(body(v, ob), &self.pb);
        let force = self.force(d, dd, s, ds);
        apply::<A, false>(&mut f[oa..oa + 6], qa, &self.pa, -force);
        apply::<A, true>(&mut f[ob..ob + 6], qb, &self.pb, force);
    }
}

impl Model {
    /// Builds the model; `extra_car_mass` (kg, e.g. passengers) scales the
    /// car-body inertias in proportion, as for a load spread like the body.
    pub fn new(p: &VehicleParams, extra_car_mass: f64, dt: f64) -> Result<Self, VehicleError> {
        p.validate()?;
        if !(extra_car_mass.is_finite() && extra_car_mass >= 0.0) {
            return Err(VehicleError::Invalid {
                field: "extra mass".into(),
                reason: "must be finite and not negative".into(),
            });
        }
        let g = &p.geometry;
        let r0 = g.wheel_radius;
        let scale = (p.car_body.mass + extra_car_mass) / p.car_body.mass;
        let mut mass = [0.0; NQ];
        let mut free = [true; NQ];
        let set = |m: &mut [f64; NQ], body: usize, bp: &super::params::BodyParams, s: f64| {
            let o = body * 6;
            m[o] = bp.mass * s;
            m[o + 1] = bp.mass * s;
            m[o + 2] = bp.mass * s;
            m[o + 3] = bp.ixx * s;
            m[o + 4] = bp.iyy * s;
            m[o + 5] = bp.izz * s;
        };
        set(&mut mass, CAR, &p.car_body, scale);
        for i in 0..2 {
            set(&mut mass, bogie(i), &p.bogie, 1.0);
        }
        let rigid = p.wheel_rail.contact == ContactModel::Rigid;
        for j in 0..NW {
            set(&mut mass, wheelset(j), &p.wheelset, 1.0);
            let o = wheelset(j) * 6;
            free[o] = false;
            free[o + 4] = false;
            if rigid {
                free[o + 1..o + 6].iter_mut().for_each(|v| *v = false);
            }
        }

        let hc = p.car_body.cg_height;
        let hb = p.bogie.cg_height;
        let s = &p.secondary;
        let pr = &p.primary;
        let none = Damper {
            c: 0.0,
            knee_velocity: 0.0,
            c_after: 0.0,
        };
        let spring = |k: f64, damper: &Damper| Law::Spring {
            k,
            damper: damper_if_any(damper),
            gap: 0.0,
            k_gap: 0.0,
        };
        let mut el = Vec::new();
        let mut slot = 0;
        for i in 0..2 {
            let bg = bogie(i);
            let xs = if i == 0 {
                g.semi_bogie_spacing
            } else {
                -g.semi_bogie_spacing
            };
            // Primary: three springs and a vertical damper per axle box.
            for k in 0..2 {
                let ws = wheelset(2 * i + k);
                let xw = if k == 0 { g.semi_wheelbase } else { -g.semi_wheelbase };
                for side in [1.0, -1.0] {
                    let pa = [xw, side * g.primary_semi_span, r0 - hb];
                    let pb = [0.0, side * g.primary_semi_span, 0.0];
                    for (axis, kk, d) in [(0, pr.kx, &none), (1, pr.ky, &none), (2, pr.kz, &pr.vertical_damper)] {
                        el.push(Element {
                            a: bg,
                            pa,
                            b: ws,
                            pb,
                            axis,
                            rot: false,
                            law: spring(kk, d),
                        });
                    }
                }
            }
            // Secondary: air springs and vertical dampers per side.
            for side in [1.0, -1.0] {
                let pa = [xs, side * g.secondary_semi_span, g.secondary_height - hc];
                let pb = [0.0, side * g.secondary_semi_span, g.secondary_height - hb];
                for (axis, kk, d) in [(0, s.kx, &none), (1, s.ky, &none), (2, s.kz, &s.vertical_damper)] {
                    el.push(Element {
                        a: CAR,
                        pa,
                        b: bg,
                        pb,
                        axis,
                        rot: false,
                        law: spring(kk, d),
                    });
                }
                if let Some(yd) = &s.yaw_damper {
                    el.push(Element {
                        a: CAR,
                        pa: [xs, side * g.yaw_damper_semi_span, g.yaw_damper_height - hc],
                        b: bg,
                        pb: [0.0, side * g.yaw_damper_semi_span, g.yaw_damper_height - hb],
                        axis: 0,
                        rot: false,
                        law: Law::Maxwell {
                            k: yd.series_stiffness,
                            damper: yd.damper.clone(),
                            slot: MAXW0 + slot,
                        },
                    });
                    slot += 1;
                }
            }
            // Lateral damper with the bump stop at the same place.
            el.push(Element {
                a: CAR,
                pa: [xs, 0.0, g.lateral_damper_height - hc],
                b: bg,
                pb: [0.0, 0.0, g.lateral_damper_height - hb],
                axis: 1,
                rot: false,
                law: Law::Spring {
                    k: 0.0,
                    damper: damper_if_any(&s.lateral_damper),
                    gap: s.bump_stop_clearance,
                    k_gap: s.bump_stop_stiffness,
                },
            });
            if s.traction_rod_stiffness > 0.0 {
                el.push(Element {
                    a: CAR,
                    pa: [xs, 0.0, g.traction_rod_height - hc],
                    b: bg,
                    pb: [0.0, 0.0, g.traction_rod_height - hb],
                    axis: 0,
                    rot: false,
                    law: spring(s.traction_rod_stiffness, &none),
                });
            }
            for (axis, kk) in [(0, s.anti_roll_stiffness), (2, s.yaw_stiffness)] {
                if kk > 0.0 {
                    el.push(Element {
                        a: CAR,
                        pa: [0.0; 3],
                        b: bg,
                        pb: [0.0; 3],
                        axis,
                        rot: true,
                        law: spring(kk, &none),
                    });
                }
            }
        }

        let wr = &p.wheel_rail;
        let f = wr.kalker.coefficients();
        let b = g.contact_semi_span;
        let mw = p.wheelset.mass;
        // Creep damping rates (1/s) at speed v are these over v; RK4 needs
        // rate * dt below about 2.8, so v_reg keeps them at 2 or less.
        let lat_rate = 2.0 * f[1] / mw + 2.0 * f[1] * r0 * r0 / p.wheelset.ixx;
        let yaw_rate = 2.0 * f[0] * b * b / p.wheelset.izz;
        let v_stable = dt * lat_rate.max(yaw_rate) / 2.0;
        let a_w = g.semi_wheelbase;
        let a_b = g.semi_bogie_spacing;
        // The second body's end is on its centre plane (see `disp`).
        debug_assert!(el.iter().all(|e| e.rot || e.pb[0] == 0.0));
        Ok(Model {
            mass,
            free,
            elements: el,
            rigid,
            r0,
            b,
            conicity: wr.conicity,
            eps: wr.contact_angle_parameter,
            friction: wr.friction,
            saturation: wr.saturation,
            f,
            flange_gap: wr.flangeway_clearance,
            flange_k: wr.flange_stiffness,
            v_reg: wr.creep_min_speed.max(v_stable),
            spin_inertia: p.wheelset.iyy,
            rail_k: [p.rail.lateral_stiffness, p.rail.vertical_stiffness],
            rail_c: [p.rail.lateral_damping, p.rail.vertical_damping],
            offsets: [0.0, 2.0 * a_w, 2.0 * a_b, 2.0 * a_b + 2.0 * a_w],
            n_maxwell: slot,
        })
    }

    /// Indices of the states that evolve (the rest stay zero).
    pub fn active_states(&self) -> Vec<usize> {
        let mut v: Vec<usize> = (0..NQ).filter(|&i| self.free[i]).collect();
        let vel: Vec<usize> = v.iter().map(|i| i + NQ).collect();
        v.extend(vel);
        if !self.rigid {
            v.extend(RAIL0..RAIL0 + 2 * NW);
        }
        v.extend(MAXW0..MAXW0 + self.n_maxwell);
        v
    }

    /// Time derivative of the state.
    pub fn deriv(&self, s: &State, inp: &Inputs, ds: &mut State) {
        self.deriv_at(s, inp, self.creep_speed(inp.speed), ds);
    }

    /// [`Model::deriv`] with the creep speeds of `inp.speed` given: the
    /// integrator finds them once per speed, not once per evaluation.
    pub(crate) fn deriv_at(&self, s: &State, inp: &Inputs, speed: CreepSpeed, ds: &mut State) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { self.deriv_avx2(s, inp, speed, ds) };
            return;
        }
        self.deriv_body(s, inp, speed, ds);
    }

    /// [`Model::deriv_body`] compiled for AVX2: the same IEEE operations
    /// in the same order (Rust never fuses a multiply and an add on its
    /// own), so the same bits, in three-operand instructions.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn deriv_avx2(&self, s: &State, inp: &Inputs, speed: CreepSpeed, ds: &mut State) {
        self.deriv_body(s, inp, speed, ds);
    }

    #[inline(always)]
    fn deriv_body(&self, s: &State, inp: &Inputs, speed: CreepSpeed, ds: &mut State) {
        // Only the rigid contact overrides coordinates (the wheelsets follow
        // the rails); otherwise the state is read in place.
        let rigid_qv: [f64; 2 * NQ];
        let qv: &[f64] = if self.rigid {
            let mut qv: [f64; 2 * NQ] = s[..2 * NQ].try_into().expect("positions and velocities");
            for (j, r) in inp.rails.iter().enumerate() {
                let o = wheelset(j) * 6;
                for (off, src) in [(0, &r.pos), (NQ, &r.rate)] {
                    qv[off + o + 1] = 0.5 * (src[0] + src[1]);
                    qv[off + o + 2] = 0.5 * (src[2] + src[3]);
                    qv[off + o + 3] = (src[2] - src[3]) / (2.0 * self.b);
                }
            }
            rigid_qv = qv;
            &rigid_qv
        } else {
            &s[..2 * NQ]
        };
        let (q, v) = qv.split_at(NQ);
        let (q, v): (&[f64; NQ], &[f64; NQ]) = (q.try_into().expect("positions"), v.try_into().expect("velocities"));
        let mut f = [0.0; NQ];
        for body in 0..NB {
            let o = body * 6;
            f[o + 2] -= self.mass[o] * G;
            f[o] -= self.mass[o] * inp.accel;
            let [lat, vert, yaw] = inp.frame[body];
            f[o + 1] += self.mass[o] * lat;
            f[o + 2] += self.mass[o] * vert;
            f[o + 5] += self.mass[o + 5] * yaw;
        }
        ds[MAXW0..].iter_mut().for_each(|d| *d = 0.0);
        for e in &self.elements {
            match (e.rot, e.axis) {
                (true, axis) => {
                    let (ia, ib) = (e.a * 6 + 3 + axis, e.b * 6 + 3 + axis);
                    let force = e.force(q[ia] - q[ib], || v[ia] - v[ib], s, ds);
                    f[ia] -= force;
                    f[ib] += force;
                }
                (false, 0) => e.translational::<0>(q, v, s, &mut f, ds),
                (false, 1) => e.translational::<1>(q, v, s, &mut f, ds),
                _ => e.translational::<2>(q, v, s, &mut f, ds),
            }
        }
        if self.rigid {
            ds[RAIL0..MAXW0].iter_mut().for_each(|d| *d = 0.0);
        } else {
            for j in 0..NW {
                self.contact(j, s, q, v, inp, speed, &mut f, ds);
            }
        }
        // Every mass is non-zero: all the divisions go first, in a loop
        // without branches that runs them several at a time.
        let mut acc = [0.0; NQ];
        for ((a, fi), m) in acc.iter_mut().zip(&f).zip(&self.mass) {
            *a = fi / m;
        }
        let (dq, dv) = ds[..2 * NQ].split_at_mut(NQ);
        for i in 0..NQ {
            let free = self.free[i];
            dq[i] = if free { v[i] } else { 0.0 };
            dv[i] = if free { acc[i] } else { 0.0 };
        }
    }

    /// Creep speeds at forward speed `speed`, the same for every wheelset:
    /// the regularised speed v_eff that the damping terms divide by, and
    /// v / v_eff, which scales the kinematic (rolling) terms so they vanish
    /// at a stop. Found once per derivative: `powf` is costly.
    pub(crate) fn creep_speed(&self, speed: f64) -> CreepSpeed {
        let vs = speed.abs();
        let ve = (vs.powi(4) + self.v_reg.powi(4)).powf(0.25);
        CreepSpeed { ve, kin: vs / ve }
    }

    /// Wheel-rail forces on wheelset `j` and the rail deflection rates.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn contact(
        &self,
        j: usize,
        s: &State,
        q: &[f64],
        v: &[f64],
        inp: &Inputs,
        CreepSpeed { ve, kin }: CreepSpeed,
        f: &mut [f64; NQ],
        ds: &mut State,
    ) {
        let o = wheelset(j) * 6;
        let r = &inp.rails[j];
        let (y, z, phi, psi) = (q[o + 1], q[o + 2], q[o + 3], q[o + 5]);
        let (dy, dz, dphi, dpsi) = (v[o + 1], v[o + 2], v[o + 3], v[o + 5]);
        let (b, r0, lam) = (self.b, self.r0, self.conicity);
        let rl = RAIL0 + 2 * j;
        let lat = [r.pos[0] + s[rl], r.pos[1] + s[rl + 1]];
        let y_rel = y - 0.5 * (lat[0] + lat[1]);
        let dy_rel = dy - 0.5 * (r.rate[0] + r.rate[1]);
        // Rigid normal contact on the rail support springs; rolling radius
        // r0 +/- lambda y lifts the wheels (unilateral: no tension).
        let w = [
            z + b * phi - lam * y_rel - r.pos[2],
            z - b * phi + lam * y_rel - r.pos[3],
        ];
        let dw = [
            dz + b * dphi - lam * dy_rel - r.rate[2],
            dz - b * dphi + lam * dy_rel - r.rate[3],
        ];
        let n = [
            (-(self.rail_k[1] * w[0] + self.rail_c[1] * dw[0])).max(0.0),
            (-(self.rail_k[1] * w[1] + self.rail_c[1] * dw[1])).max(0.0),
        ];
        // Creepages with speed regularised (`creep_speed`). In a curve the
        // frame turns at v kappa: the outer wheel must roll further (the
        // wheelset's pure-rolling offset is -b kappa r0 / lambda), and the
        // angle of attack is taken against the rails' own direction.
        let kappa = r.kappa;
        let xi_x = [
            -(b * dpsi) / ve - kin * lam * y_rel / r0 - kin * b * kappa,
            (b * dpsi) / ve + kin * lam * y_rel / r0 + kin * b * kappa,
        ];
        let xi_y = (dy + r0 * dphi) / ve - kin * (psi - r.yaw);
        let xi_sp = dpsi / ve + kin * kappa;
        let [f11, f22, f23, f33] = self.f;
        let grav = -(n[0] + n[1]) * self.eps * y_rel / b;
        let flange = [
            {
                let d = y - lat[0] - self.flange_gap;
                if d > 0.0 {
                    -self.flange_k * d
                } else {
                    0.0
                }
            },
            {
                let d = y - lat[1] + self.flange_gap;
                if d < 0.0 {
                    -self.flange_k * d
                } else {
                    0.0
                }
            },
        ];
        let mut fy_sum = 0.0;
        let mut mz_sum = 0.0;
        for side in 0..2 {
            let mut fx = -f11 * xi_x[side];
            let mut fy = -f22 * xi_y - f23 * xi_sp;
            let mut mz = f23 * xi_y - f33 * xi_sp;
            let scale = if self.saturation {
                let lim = self.friction * n[side];
                let fr = fx.hypot(fy);
                if lim <= 0.0 {
                    0.0
                } else if fr > 0.0 {
                    let rr = fr / lim;
                    if rr < 3.0 {
                        1.0 - rr / 3.0 + rr * rr / 27.0
                    } else {
                        1.0 / rr
                    }
                } else {
                    1.0
                }
            } else if n[side] > 0.0 {
                1.0
            } else {
                0.0
            };
            fx *= scale;
            fy *= scale;
            mz *= scale;
            let fy_tot = fy + flange[side] + 0.5 * grav;
            ds[rl + side] = (-self.rail_k[0] * s[rl + side] - fy_tot) / self.rail_c[0];
            fy_sum += fy_tot;
            let arm = if side == 0 { b } else { -b };
            mz_sum += -arm * fx + mz;
        }
        let spin = self.spin_inertia * inp.speed / r0;
        f[o + 1] += fy_sum;
        f[o + 2] += n[0] + n[1];
        f[o + 3] += b * (n[0] - n[1]) + r0 * fy_sum + spin * dpsi;
        f[o + 5] += mz_sum - spin * dphi;
    }

    /// Chainage of each body's centre behind the leading wheelset, m, in
    /// body order.
    pub(crate) fn body_offsets(&self) -> [f64; NB] {
        let o = self.offsets;
        let mut b = [0.0; NB];
        b[CAR] = 0.25 * (o[0] + o[1] + o[2] + o[3]);
        b[bogie(0)] = 0.5 * (o[0] + o[1]);
        b[bogie(1)] = 0.5 * (o[2] + o[3]);
        for (j, off) in o.iter().enumerate() {
            b[wheelset(j)] = *off;
        }
        b
    }

    /// Static equilibrium under gravity for the given (frozen) inputs, found
    /// from the one on perfect track so that Newton starts with all wheels
    /// loaded, through a ramp of scaled inputs (flange contact and saturated
    /// creep are reached step by step). Where a laterally displaced wheelset
    /// has no static state (it would roll along its conicity), the equilibrium
    /// on perfect track is returned: the run then starts with a short
    /// transient, which scenarios avoid by fading the track in.
    pub fn equilibrium(&self, inp: &Inputs) -> Result<State, VehicleError> {
        let flat = Inputs {
            rails: Default::default(),
            frame: [[0.0; 3]; NB],
            ..*inp
        };
        let base = self.newton(&flat, [0.0; NS])?;
        const STEPS: usize = 8;
        let mut s = base;
        for k in 1..=STEPS {
            let f = k as f64 / STEPS as f64;
            let mut scaled = *inp;
            // Frozen geometry: with rail rates a series damper would keep
            // moving and no static state would exist.
            for r in scaled.rails.iter_mut() {
                r.pos.iter_mut().for_each(|v| *v *= f);
                r.rate = [0.0; 4];
                r.yaw *= f;
                r.kappa *= f;
            }
            for b in scaled.frame.iter_mut() {
                b.iter_mut().for_each(|v| *v *= f);
            }
            match self.newton(&scaled, s) {
                Ok(next) => s = next,
                Err(_) => return Ok(base),
            }
        }
        Ok(s)
    }

    fn newton(&self, inp: &Inputs, start: State) -> Result<State, VehicleError> {
        let free_q: Vec<usize> = (0..NQ).filter(|&i| self.free[i]).collect();
        let mut unknown = free_q.clone();
        if !self.rigid {
            unknown.extend(RAIL0..RAIL0 + 2 * NW);
        }
        unknown.extend(MAXW0..MAXW0 + self.n_maxwell);
        let n = unknown.len();
        let residual = |s: &State| -> Vec<f64> {
            let mut ds = [0.0; NS];
            self.deriv(s, inp, &mut ds);
            unknown
                .iter()
                .map(|&i| if i < NQ { ds[NQ + i] } else { ds[i] })
                .collect()
        };
        let mut s = start;
        for _ in 0..30 {
            let r0 = residual(&s);
            let mut jac = vec![0.0; n * n];
            let h = 1e-6;
            for (c, &i) in unknown.iter().enumerate() {
                let keep = s[i];
                s[i] = keep + h;
                let rp = residual(&s);
                s[i] = keep - h;
                let rm = residual(&s);
                s[i] = keep;
                for r in 0..n {
                    jac[r * n + c] = (rp[r] - rm[r]) / (2.0 * h);
                }
            }
            let mut rhs: Vec<f64> = r0.iter().map(|v| -v).collect();
            solve_dense(&jac, &mut rhs, n).ok_or(VehicleError::NoEquilibrium)?;
            // Backtracking keeps Newton from cycling where creep saturates.
            let norm = |r: &[f64]| r.iter().map(|v| v * v).sum::<f64>();
            let n0 = norm(&r0);
            let base = s;
            let mut alpha = 1.0;
            loop {
                for (c, &i) in unknown.iter().enumerate() {
                    s[i] = base[i] + alpha * rhs[c];
                }
                if alpha < 1e-3 || norm(&residual(&s)) < n0 {
                    break;
                }
                alpha *= 0.5;
            }
            let step = alpha * rhs.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let scale = unknown.iter().fold(1.0f64, |m, &i| m.max(s[i].abs()));
            // Linear in most unknowns: a few steps reach round-off; a Jacobian
            // from differences cannot resolve further, so stop at 1e-9.
            if step < 1e-9 * scale {
                return Ok(s);
            }
        }
        Err(VehicleError::NoEquilibrium)
    }

    /// Jacobian of the active states' derivative at `s`, row-major, with the
    /// active index list.
    pub fn jacobian(&self, s: &State, inp: &Inputs) -> (Vec<usize>, Vec<f64>) {
        let act = self.active_states();
        let n = act.len();
        let mut jac = vec![0.0; n * n];
        let mut x = *s;
        let mut dp = [0.0; NS];
        let mut dm = [0.0; NS];
        let h = 1e-7;
        for (c, &i) in act.iter().enumerate() {
            let keep = x[i];
            x[i] = keep + h;
            self.deriv(&x, inp, &mut dp);
            x[i] = keep - h;
            self.deriv(&x, inp, &mut dm);
            x[i] = keep;
            for (r, &k) in act.iter().enumerate() {
                jac[r * n + c] = (dp[k] - dm[k]) / (2.0 * h);
            }
        }
        (act, jac)
    }
}

/// Solves `a x = b` for a row-major `n x n` matrix `a`, leaving `x` in `b`:
/// faer's LU with partial pivoting, sequential because vehicles are
/// simulated inside rayon tasks. `None` when a pivot is zero (or not a
/// number): then no unique solution exists.
fn solve_dense(a: &[f64], b: &mut [f64], n: usize) -> Option<()> {
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::linalg::lu::partial_pivoting::{factor, solve};
    let par = Par::Seq;
    let mut lu = Mat::<f64>::from_fn(n, n, |i, j| a[i * n + j]);
    let (mut fwd, mut bwd) = (vec![0usize; n], vec![0usize; n]);
    let mut mem = MemBuffer::new(factor::lu_in_place_scratch::<usize, f64>(n, n, par, Default::default()));
    let (_, perm) = factor::lu_in_place(
        lu.as_mut(),
        &mut fwd,
        &mut bwd,
        par,
        MemStack::new(&mut mem),
        Default::default(),
    );
    if (0..n).any(|k| lu[(k, k)].is_nan() || lu[(k, k)].abs() < 1e-300) {
        return None;
    }
    // The factors share one matrix; the triangular solves get them apart
    // (L with its unit diagonal), so neither reads the other's half.
    let l = Mat::<f64>::from_fn(n, n, |i, j| match i.cmp(&j) {
        std::cmp::Ordering::Greater => lu[(i, j)],
        std::cmp::Ordering::Equal => 1.0,
        std::cmp::Ordering::Less => 0.0,
    });
    let u = Mat::<f64>::from_fn(n, n, |i, j| if i <= j { lu[(i, j)] } else { 0.0 });
    let mut x = Mat::<f64>::from_fn(n, 1, |i, _| b[i]);
    let mut mem = MemBuffer::new(solve::solve_in_place_scratch::<usize, f64>(n, 1, par));
    solve::solve_in_place(l.as_ref(), u.as_ref(), perm, x.as_mut(), par, MemStack::new(&mut mem));
    for (i, v) in b.iter_mut().enumerate() {
        *v = x[(i, 0)];
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::preset;

    #[test]
    fn dense_solve_recovers_a_known_solution_and_refuses_a_singular_system() {
        // A non-symmetric system that needs row exchanges (zero leading
        // pivot), with the solution x = (1, -2, 3, 0.5) chosen first.
        let a = [
            0.0, 2.0, 1.0, -1.0, //
            4.0, 1.0, 0.0, 2.0, //
            -2.0, 3.0, 5.0, 1.0, //
            1.0, 0.0, -3.0, 6.0,
        ];
        let x = [1.0, -2.0, 3.0, 0.5];
        let mut b: Vec<f64> = (0..4).map(|i| (0..4).map(|j| a[i * 4 + j] * x[j]).sum()).collect();
        solve_dense(&a, &mut b, 4).expect("regular");
        for (got, want) in b.iter().zip(x) {
            assert!((got - want).abs() < 1e-13, "{got} vs {want}");
        }
        // Second row twice the first: elimination leaves an exact zero pivot.
        let singular = [1.0, 2.0, 2.0, 4.0];
        assert!(solve_dense(&singular, &mut [1.0, 2.0], 2).is_none());
    }

    #[test]
    fn dense_solve_agrees_with_cramers_rule() {
        // Cramer's rule, determinants by cofactor expansion: no elimination
        // at all, so it shares no steps with the LU.
        let a = [2.0, -1.0, 0.5, 1.0, 3.0, -2.0, -4.0, 0.25, 1.5];
        let b = [1.0, -2.0, 0.75];
        let det = |m: &[f64; 9]| {
            m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6])
        };
        let mut x = b;
        solve_dense(&a, &mut x, 3).expect("regular");
        for (i, got) in x.iter().enumerate() {
            let mut m = a;
            for r in 0..3 {
                m[r * 3 + i] = b[r];
            }
            let want = det(&m) / det(&a);
            assert!(
                (got - want).abs() < 1e-14 * want.abs().max(1.0),
                "x{i}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn static_sag_matches_hand_calculation() {
        for name in crate::vehicle::PRESETS {
            let p = preset(name).expect("preset");
            let m = Model::new(&p, 0.0, 1e-3).expect("model");
            let s = m.equilibrium(&Inputs::default()).expect("equilibrium");
            let (mc, mb, mw) = (p.car_body.mass, p.bogie.mass, p.wheelset.mass);
            // Loads pass down in series: 8 rail supports, 8 axle boxes, 4 air springs.
            let total = mc + 2.0 * mb + 4.0 * mw;
            let rail = total * G / (8.0 * p.rail.vertical_stiffness);
            let primary = (mc + 2.0 * mb) * G / (8.0 * p.primary.kz);
            let secondary = mc * G / (4.0 * p.secondary.kz);
            let close = |got: f64, want: f64| (got - want).abs() < 1e-9 * want.abs().max(1e-3);
            for j in 0..NW {
                assert!(close(s[wheelset(j) * 6 + 2], -rail), "{name} wheelset {j}");
            }
            for i in 0..2 {
                assert!(close(s[bogie(i) * 6 + 2], -rail - primary), "{name} bogie {i}");
            }
            assert!(close(s[2], -rail - primary - secondary), "{name} car body");
            for dof in [0, 1, 3, 4, 5] {
                assert!(s[dof].abs() < 1e-12, "{name} car body dof {dof}: {}", s[dof]);
            }
            // With the same load on every axle, passengers sink the body by
            // their weight over the series stiffness.
            let mp = Model::new(&p, 8000.0, 1e-3).expect("model");
            let sp = mp.equilibrium(&Inputs::default()).expect("equilibrium");
            let extra = 8000.0
                * G
                * (1.0 / (4.0 * p.secondary.kz) + 1.0 / (8.0 * p.primary.kz) + 1.0 / (8.0 * p.rail.vertical_stiffness));
            assert!(close(sp[2] - s[2], -extra), "{name} passengers");
        }
    }

    #[test]
    fn avx2_derivative_has_the_same_bits_as_the_plain_one() {
        // Both builds of the body must give the same bits (the simulator's
        // outputs do not depend on the CPU), from equilibrium and from
        // states displaced far enough to reach bump stops, the knees of the
        // dampers, flange contact and saturated creep.
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            let mut rng = crate::rng::Rng::new(7);
            for name in crate::vehicle::PRESETS {
                let p = preset(name).expect("preset");
                let m = Model::new(&p, 4000.0, 1e-3).expect("model");
                let base = m.equilibrium(&Inputs::default()).expect("equilibrium");
                for k in 0..50 {
                    let mut s = base;
                    let scale = 1e-4 * k as f64;
                    for &i in &m.active_states() {
                        s[i] += scale * rng.normal();
                    }
                    let mut inp = Inputs {
                        speed: 40.0 * rng.uniform(),
                        accel: rng.normal(),
                        ..Inputs::default()
                    };
                    for r in inp.rails.iter_mut() {
                        r.pos.iter_mut().for_each(|v| *v = 2e-3 * rng.normal());
                        r.rate.iter_mut().for_each(|v| *v = 5e-2 * rng.normal());
                    }
                    let c = m.creep_speed(inp.speed);
                    let (mut plain, mut wide) = ([0.0; NS], [0.0; NS]);
                    m.deriv_body(&s, &inp, c, &mut plain);
                    // SAFETY: AVX2 was detected above.
                    unsafe { m.deriv_avx2(&s, &inp, c, &mut wide) };
                    for i in 0..NS {
                        assert_eq!(plain[i].to_bits(), wide[i].to_bits(), "{name} case {k} state {i}");
                    }
                }
            }
        }
    }

    #[test]
    fn damper_inverse_round_trips() {
        let d = Damper {
            c: 4.9e6,
            knee_velocity: 0.015,
            c_after: 1e4,
        };
        for v in [-0.3, -0.015, -0.001, 0.0, 0.004, 0.02, 1.0] {
            assert!((d.velocity(d.force(v)) - v).abs() < 1e-12);
        }
        assert!((d.force(0.115) - (4.9e6 * 0.015 + 1e4 * 0.1)).abs() < 1e-6);
    }
}
