//! Accelerometers: the body each is fixed to (the car-body floor, a bogie
//! frame, an axle box), where it sits, what it measures, and its anti-alias
//! filter.
//!
//! Layer: physical models (`vehicle`, `track`, `sim` sit beside the kernels
//! at the bottom: the simulator, not the estimator). May import `track` and
//! the rest of `vehicle`; not `ident` or anything above (tests excepted).

use serde::{Deserialize, Serialize};

use super::model::{bogie, wheelset, State, CAR, G, NQ};
use super::{ContactModel, VehicleParams};

/// Sensing axis of an accelerometer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    Lat,
    Vert,
}

impl Direction {
    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Lat => "lat",
            Direction::Vert => "vert",
        }
    }
}

/// The body an accelerometer is fixed to. A bogie frame or an axle box sits
/// under the secondary (or also the primary) suspension, so it sees the
/// rails' short wavelengths that the car body filters out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mount {
    /// The car body.
    #[default]
    Car,
    /// The leading bogie's frame.
    BogieFront,
    /// The trailing bogie's frame.
    BogieRear,
    /// An axle box of the leading wheelset: it moves with the wheelset
    /// (bounce, sway, roll, yaw) but does not spin with it.
    AxleFront,
}

impl Mount {
    /// The names a sensor's `mount` accepts.
    pub const NAMES: [&'static str; 4] = ["car", "bogie_front", "bogie_rear", "axle_front"];

    pub fn as_str(self) -> &'static str {
        match self {
            Mount::Car => "car",
            Mount::BogieFront => "bogie_front",
            Mount::BogieRear => "bogie_rear",
            Mount::AxleFront => "axle_front",
        }
    }

    /// The car body is the default and is not written out, so a sensor
    /// list serialised before mounts existed reads the same.
    fn is_car(&self) -> bool {
        *self == Mount::Car
    }

    /// The mounting body's index in the model and its centre of mass
    /// relative to the car body's, in the nominal geometry, m.
    fn body(self, params: &VehicleParams) -> (usize, [f64; 3]) {
        let g = &params.geometry;
        let hc = params.car_body.cg_height;
        let (a_b, a_w) = (g.semi_bogie_spacing, g.semi_wheelbase);
        match self {
            Mount::Car => (CAR, [0.0; 3]),
            Mount::BogieFront => (bogie(0), [a_b, 0.0, params.bogie.cg_height - hc]),
            Mount::BogieRear => (bogie(1), [-a_b, 0.0, params.bogie.cg_height - hc]),
            Mount::AxleFront => (wheelset(0), [a_b + a_w, 0.0, params.wheelset.cg_height - hc]),
        }
    }

    /// How far from its body's centre a sensor may sit, m (along x, along
    /// y): within the bogie frame, or on the axle beside the wheels.
    fn reach(self, params: &VehicleParams) -> Option<[f64; 2]> {
        let g = &params.geometry;
        match self {
            Mount::Car => None,
            Mount::BogieFront | Mount::BogieRear => Some([g.semi_wheelbase + 0.5, g.primary_semi_span + 0.5]),
            Mount::AxleFront => Some([0.5, g.primary_semi_span + 0.5]),
        }
    }
}

/// One accelerometer; its channel is `acc_<direction>_<place>`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    /// e.g. "left", "right_rear", "axle_left".
    pub place: String,
    pub direction: Direction,
    /// The body it is fixed to (default the car body).
    #[serde(default, skip_serializing_if = "Mount::is_car")]
    pub mount: Mount,
    /// Position relative to the car-body centre of mass in the nominal
    /// geometry, m (x forward, y left), whatever the mount: the recording's
    /// `sensors` metadata keeps one frame for every channel.
    pub x: f64,
    pub y: f64,
    /// Height relative to the car-body centre of mass, m; default: the
    /// floor on the car body, the frame's centre of mass on a bogie, the
    /// axle's centre line on an axle box.
    #[serde(default)]
    pub z: Option<f64>,
    /// Overrides the run's noise density, micro-g per root hertz.
    #[serde(default)]
    pub noise_ug_rthz: Option<f64>,
    /// Overrides the run's bias, m/s^2.
    #[serde(default)]
    pub bias_mps2: Option<f64>,
}

impl SensorSpec {
    /// Column name of this sensor's channel.
    pub fn channel(&self) -> String {
        format!("acc_{}_{}", self.direction.as_str(), self.place)
    }

    /// Position `[x, y, z]` relative to the car-body centre of mass, m.
    pub fn position(&self, params: &VehicleParams) -> [f64; 3] {
        let z = self.z.unwrap_or_else(|| match self.mount {
            Mount::Car => params.geometry.floor_height - params.car_body.cg_height,
            m => m.body(params).1[2],
        });
        [self.x, self.y, z]
    }

    /// The mounting body's index in the model and the sensor's position
    /// relative to that body's centre of mass, m. On the car body that is
    /// [`SensorSpec::position`] itself, not a difference from zero.
    pub(crate) fn mounted(&self, params: &VehicleParams) -> (usize, [f64; 3]) {
        let p = self.position(params);
        match self.mount {
            Mount::Car => (CAR, p),
            m => {
                let (body, c) = m.body(params);
                (body, [p[0] - c[0], p[1] - c[1], p[2] - c[2]])
            }
        }
    }

    /// Why this sensor cannot be read on this vehicle, if it cannot: a
    /// bogie or axle-box sensor placed off its body (a position meant for
    /// another body), or an axle box on wheelsets that only follow the
    /// rails (`contact = "rigid"` gives them no motion of their own).
    pub fn mount_problem(&self, params: &VehicleParams) -> Option<String> {
        let reach = self.mount.reach(params)?;
        if self.mount == Mount::AxleFront && params.wheel_rail.contact == ContactModel::Rigid {
            return Some(format!(
                "mount {} needs the creep contact model: with contact = \"rigid\" the wheelsets have no motion of their own",
                self.mount.as_str()
            ));
        }
        let (_, rel) = self.mounted(params);
        for (k, axis) in ["x", "y"].into_iter().enumerate() {
            if rel[k].is_nan() || rel[k].abs() > reach[k] {
                return Some(format!(
                    "{axis} = {} m is {:.2} m from the centre of its mount {} along {axis} (at most {:.2} m): \
                     positions are relative to the car-body centre",
                    [self.x, self.y][k],
                    rel[k].abs(),
                    self.mount.as_str(),
                    reach[k]
                ));
            }
        }
        None
    }
}

/// Lateral offset of the thesis layout's sensors from the centre line, m.
const THESIS_SENSOR_Y: f64 = 1.0;
/// Lateral offset of the both-bogies layout's vertical pairs, m: a wider
/// pair reads roll with less noise (docs/accuracy.md, sensor layouts).
const WIDE_SENSOR_Y: f64 = 1.4;

/// Named layouts, for `--layout` and a scenario vehicle's `layout`.
pub const LAYOUTS: [&str; 4] = ["thesis", "both-bogies", "bogie-frame", "axle-box"];

/// A named sensor layout and the model inputs it is meant for.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub sensors: Vec<SensorSpec>,
    pub inputs: Vec<&'static str>,
}

fn sensor(place: &str, direction: Direction, x: f64, y: f64) -> SensorSpec {
    mounted(Mount::Car, place, direction, x, y)
}

fn mounted(mount: Mount, place: &str, direction: Direction, x: f64, y: f64) -> SensorSpec {
    SensorSpec {
        place: place.to_string(),
        direction,
        mount,
        x,
        y,
        z: None,
        noise_ug_rthz: None,
        bias_mps2: None,
    }
}

/// The model inputs of a named layout, None for an unknown name.
pub fn layout_inputs(name: &str) -> Option<Vec<&'static str>> {
    match name {
        "thesis" => Some(vec!["acc_lat_left", "acc_vert_left", "acc_vert_right - acc_vert_left"]),
        "both-bogies" => Some(vec![
            "acc_lat_left",
            "acc_vert_left",
            "acc_vert_right - acc_vert_left",
            "acc_lat_rear_left",
            "acc_vert_rear_left",
            "acc_vert_rear_right - acc_vert_rear_left",
        ]),
        // The near-rail sensors first, then the thesis's car-body three,
        // which see the long wavelengths with less noise.
        "bogie-frame" => Some(vec![
            "acc_lat_bogie_left",
            "acc_vert_bogie_left",
            "acc_vert_bogie_right - acc_vert_bogie_left",
            "acc_lat_left",
            "acc_vert_left",
            "acc_vert_right - acc_vert_left",
        ]),
        "axle-box" => Some(vec![
            "acc_lat_axle",
            "acc_vert_axle_left",
            "acc_vert_axle_right - acc_vert_axle_left",
            "acc_lat_left",
            "acc_vert_left",
            "acc_vert_right - acc_vert_left",
        ]),
        _ => None,
    }
}

/// A named layout on a vehicle: `thesis` (its Figure 3.4 c: left lateral,
/// vertical pair at +/-1.0 m, on the floor over the leading bogie) or
/// `both-bogies` (left lateral and a vertical pair at +/-1.4 m over each
/// bogie: the best layout of the accuracy study, docs/accuracy.md),
/// `bogie-frame` (the leading bogie's frame: lateral on its left side and a
/// vertical pair over the axle-box springs, at the bogie centre) or
/// `axle-box` (the leading wheelset: vertical on both axle boxes, lateral
/// on the axle's centre line). Both keep the thesis's car-body sensors: a
/// recording always carries `acc_lat_left`, `acc_vert_left` and
/// `acc_vert_right` (DESIGN.md, Recording).
pub fn layout(name: &str, params: &VehicleParams) -> Option<Layout> {
    let g = &params.geometry;
    let x = g.semi_bogie_spacing;
    let (axle_x, box_y) = (x + g.semi_wheelbase, g.primary_semi_span);
    let thesis = vec![
        sensor("left", Direction::Lat, x, THESIS_SENSOR_Y),
        sensor("left", Direction::Vert, x, THESIS_SENSOR_Y),
        sensor("right", Direction::Vert, x, -THESIS_SENSOR_Y),
    ];
    let sensors = match name {
        "thesis" => thesis,
        "both-bogies" => vec![
            sensor("left", Direction::Lat, x, WIDE_SENSOR_Y),
            sensor("left", Direction::Vert, x, WIDE_SENSOR_Y),
            sensor("right", Direction::Vert, x, -WIDE_SENSOR_Y),
            sensor("rear_left", Direction::Lat, -x, WIDE_SENSOR_Y),
            sensor("rear_left", Direction::Vert, -x, WIDE_SENSOR_Y),
            sensor("rear_right", Direction::Vert, -x, -WIDE_SENSOR_Y),
        ],
        "bogie-frame" => [
            thesis,
            vec![
                mounted(Mount::BogieFront, "bogie_left", Direction::Lat, x, box_y),
                mounted(Mount::BogieFront, "bogie_left", Direction::Vert, x, box_y),
                mounted(Mount::BogieFront, "bogie_right", Direction::Vert, x, -box_y),
            ],
        ]
        .concat(),
        "axle-box" => [
            thesis,
            vec![
                mounted(Mount::AxleFront, "axle", Direction::Lat, axle_x, 0.0),
                mounted(Mount::AxleFront, "axle_left", Direction::Vert, axle_x, box_y),
                mounted(Mount::AxleFront, "axle_right", Direction::Vert, axle_x, -box_y),
            ],
        ]
        .concat(),
        _ => return None,
    };
    Some(Layout {
        sensors,
        inputs: layout_inputs(name)?,
    })
}

/// `left` and `right` swapped in a sensor's place or a channel name: the
/// names a car's sensors take when its other end leads (DESIGN.md "Raw
/// run", `sensors`).
pub fn swap_sides(name: &str) -> String {
    name.replace("left", "\u{0}")
        .replace("right", "left")
        .replace('\u{0}', "right")
}

/// The thesis's final layout (its Figure 3.4 c).
pub fn default_sensors(params: &VehicleParams) -> Vec<SensorSpec> {
    layout("thesis", params).expect("built-in layout").sensors
}

/// What a sensor on body `body` at `p` (relative to that body's centre, as
/// [`SensorSpec::mounted`] gives them) reads from the model's state and its
/// time derivative, m/s^2.
pub(crate) fn read_mounted(
    dir: Direction,
    (body, p): &(usize, [f64; 3]),
    state: &State,
    deriv: &State,
    train_accel: f64,
    frame: [f64; 2],
) -> f64 {
    let q = &state[body * 6..body * 6 + 6];
    let acc = &deriv[NQ + body * 6..NQ + body * 6 + 6];
    specific_force(dir, p, q, acc, train_accel, frame)
}

/// Specific force along the body-fixed sensing axis at `p`, m/s^2, with the
/// static 1 g taken out of vertical channels. `q` and `acc` are the
/// mounting body's coordinates and accelerations, `p` relative to its
/// centre; `train_accel` the forward acceleration; `frame` the lateral
/// specific force of the model's frame at the sensor and its vertical one
/// less 1 g (a curve's cant deficiency, and its extra load; zero on
/// straight, level track: `sim::integrate::frame_at_sensor`).
fn specific_force(dir: Direction, p: &[f64; 3], q: &[f64], acc: &[f64], train_accel: f64, frame: [f64; 2]) -> f64 {
    let [fy, fz] = frame;
    let (phi, theta, psi) = (q[3], q[4], q[5]);
    let ax = acc[0] + acc[4] * p[2] - acc[5] * p[1];
    let ay = acc[1] + acc[5] * p[0] - acc[3] * p[2];
    let az = acc[2] + acc[3] * p[1] - acc[4] * p[0];
    match dir {
        // Body y axis in the track frame is (-psi, 1, phi).
        Direction::Lat => ay + fy + phi.sin() * (G + fz + az) - psi * (train_accel + ax),
        // Body z axis is (theta, -phi, 1); gravity's share is g cos(phi) cos(theta).
        Direction::Vert => {
            let tilt = phi.cos() * theta.cos();
            az + theta * (train_accel + ax) - phi * (ay + fy) + G * (tilt - 1.0) + fz * tilt
        }
    }
}

/// Fourth-order Butterworth low-pass as two biquads (bilinear transform with
/// pre-warping, RBJ cookbook form), run at the integrator rate before
/// decimation.
#[derive(Debug, Clone)]
pub(crate) struct AntiAlias {
    coef: [[f64; 5]; 2],
    st: [[f64; 2]; 2],
}

impl AntiAlias {
    pub fn new(cutoff_hz: f64, rate_hz: f64) -> Self {
        let w0 = std::f64::consts::TAU * cutoff_hz / rate_hz;
        let (sw, cw) = w0.sin_cos();
        let qs = [
            1.0 / (2.0 * (std::f64::consts::PI / 8.0).cos()),
            1.0 / (2.0 * (3.0 * std::f64::consts::PI / 8.0).cos()),
        ];
        let coef = qs.map(|q| {
            let alpha = sw / (2.0 * q);
            let a0 = 1.0 + alpha;
            let b0 = (1.0 - cw) / 2.0 / a0;
            [b0, 2.0 * b0, b0, -2.0 * cw / a0, (1.0 - alpha) / a0]
        });
        AntiAlias {
            coef,
            st: [[0.0; 2]; 2],
        }
    }

    /// Sets the internal state as if `u` had been applied forever (unit DC gain).
    pub fn settle(&mut self, u: f64) {
        for (c, s) in self.coef.iter().zip(self.st.iter_mut()) {
            s[1] = (c[2] - c[4]) * u;
            s[0] = (c[1] - c[3]) * u + s[1];
        }
    }

    pub fn step(&mut self, u: f64) -> f64 {
        let mut x = u;
        for (c, s) in self.coef.iter().zip(self.st.iter_mut()) {
            let y = c[0] * x + s[0];
            s[0] = c[1] * x - c[3] * y + s[1];
            s[1] = c[2] * x - c[4] * y;
            x = y;
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_layout_input_reads_only_its_own_sensors() {
        let params = crate::vehicle::preset("e2").expect("preset");
        for name in LAYOUTS {
            let l = layout(name, &params).expect("known layout");
            let channels: Vec<String> = l.sensors.iter().map(|s| s.channel()).collect();
            for expr in &l.inputs {
                let e = crate::ident::InputExpr::parse(expr).expect("valid expression");
                for c in e.columns() {
                    assert!(channels.iter().any(|ch| ch == c), "{name}: input `{expr}` reads `{c}`");
                }
            }
        }
        assert!(layout("nope", &params).is_none() && layout_inputs("nope").is_none());
        // The thesis layout is the default, and both-bogies mirrors it on the rear bogie.
        assert_eq!(
            layout("thesis", &params).expect("thesis").sensors,
            default_sensors(&params)
        );
        for name in LAYOUTS {
            let l = layout(name, &params).expect("known layout");
            for sp in &l.sensors {
                assert_eq!(sp.mount_problem(&params), None, "{name}: {}", sp.channel());
            }
        }
        let bb = layout("both-bogies", &params).expect("both-bogies").sensors;
        let x = params.geometry.semi_bogie_spacing;
        assert_eq!(bb.iter().filter(|s| s.x == x).count(), 3);
        assert_eq!(bb.iter().filter(|s| s.x == -x).count(), 3);
    }

    /// Exact kinematics of a point on a rigid body with small-displacement
    /// coordinates `q` (translation, then roll, pitch, yaw applied as
    /// Rz Ry Rx): its place in the moving frame and the body's y and z axes.
    fn exact_point(q: &[f64; 6], centre: &[f64; 3], rel: &[f64; 3]) -> ([f64; 3], [f64; 3], [f64; 3]) {
        let (sf, cf) = q[3].sin_cos();
        let (st, ct) = q[4].sin_cos();
        let (sp, cp) = q[5].sin_cos();
        let r = [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ];
        let at = |k: usize| centre[k] + q[k] + r[k][0] * rel[0] + r[k][1] * rel[1] + r[k][2] * rel[2];
        (
            [at(0), at(1), at(2)],
            [r[0][1], r[1][1], r[2][1]],
            [r[0][2], r[1][2], r[2][2]],
        )
    }

    #[test]
    fn bogie_and_axle_box_sensors_read_their_own_body_in_a_known_motion() {
        // Every body of the model in its own harmonic motion of all six
        // coordinates; a sensor on the leading bogie's frame (or the leading
        // wheelset's axle box) must read that body's specific force at the
        // sensor's point: its exact acceleration (second difference of the
        // exact rigid-body position), less gravity, along the body's own
        // axis, with the static 1 g taken out of vertical channels.
        let params = crate::vehicle::preset("e2").expect("preset");
        let g = &params.geometry;
        let (a_b, a_w, hc) = (g.semi_bogie_spacing, g.semi_wheelbase, params.car_body.cg_height);
        let motion = |body: usize, k: usize, t: f64| {
            let amp = if k < 3 { 2e-4 } else { 1e-4 };
            let f = 1.0 + 0.7 * body as f64 + 0.3 * k as f64;
            amp * (1.0 + 0.1 * k as f64) * (std::f64::consts::TAU * f * t + 0.4 * (body + k) as f64).sin()
        };
        let state_at = |t: f64| {
            let mut s: State = [0.0; super::super::model::NS];
            let mut d: State = [0.0; super::super::model::NS];
            for body in 0..super::super::model::NB {
                for k in 0..6 {
                    let h = 1e-4;
                    let y = |t: f64| motion(body, k, t);
                    s[body * 6 + k] = y(t);
                    d[body * 6 + k] = (y(t + h) - y(t - h)) / (2.0 * h);
                    d[NQ + body * 6 + k] = (y(t + h) - 2.0 * y(t) + y(t - h)) / (h * h);
                }
            }
            (s, d)
        };
        let cases = [
            (
                Mount::BogieFront,
                bogie(0),
                [a_b, 0.0, params.bogie.cg_height - hc],
                [a_b + 1.1, -0.9],
            ),
            (
                Mount::BogieRear,
                bogie(1),
                [-a_b, 0.0, params.bogie.cg_height - hc],
                [-a_b - 0.8, 1.0],
            ),
            (
                Mount::AxleFront,
                wheelset(0),
                [a_b + a_w, 0.0, params.wheelset.cg_height - hc],
                [a_b + a_w, 1.0],
            ),
        ];
        for (mount, body, centre, [x, y]) in cases {
            for dir in [Direction::Lat, Direction::Vert] {
                let sp = SensorSpec {
                    mount,
                    z: Some(centre[2] + 0.15),
                    ..mounted(mount, "p", dir, x, y)
                };
                assert_eq!(sp.mount_problem(&params), None, "{mount:?}");
                let m = sp.mounted(&params);
                assert_eq!(m.0, body);
                let rel = [x - centre[0], y - centre[1], 0.15];
                for t in [0.05, 0.31, 0.77] {
                    let (s, d) = state_at(t);
                    let got = read_mounted(dir, &m, &s, &d, 0.0, [0.0; 2]);
                    let q = |t: f64| std::array::from_fn::<f64, 6, _>(|k| motion(body, k, t));
                    let h = 2e-4;
                    let (p0, ey, ez) = exact_point(&q(t), &centre, &rel);
                    let (pp, _, _) = exact_point(&q(t + h), &centre, &rel);
                    let (pm, _, _) = exact_point(&q(t - h), &centre, &rel);
                    let acc: [f64; 3] = std::array::from_fn(|k| (pp[k] - 2.0 * p0[k] + pm[k]) / (h * h));
                    let force = [acc[0], acc[1], acc[2] + G];
                    let along = |e: [f64; 3]| force[0] * e[0] + force[1] * e[1] + force[2] * e[2];
                    let want = match dir {
                        Direction::Lat => along(ey),
                        Direction::Vert => along(ez) - G,
                    };
                    // The linear model leaves out terms of second order in
                    // the angles (about 1e-4 rad x 0.2 rad/s^2 x 1 m); the
                    // differences' truncation is smaller still.
                    assert!((got - want).abs() < 1e-4, "{mount:?} {dir:?} t {t}: {got} vs {want}");
                    // The car body moves otherwise: a reading of the wrong
                    // body, or at the car-relative arm, would not match.
                    let wrong = read_mounted(dir, &(CAR, sp.position(&params)), &s, &d, 0.0, [0.0; 2]);
                    let arm = read_mounted(dir, &(body, sp.position(&params)), &s, &d, 0.0, [0.0; 2]);
                    assert!(
                        (wrong - want).abs() > 1e-3 && (arm - want).abs() > 1e-3,
                        "{mount:?} {dir:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn mounted_sensors_sit_on_their_bodies() {
        let params = crate::vehicle::preset("e2").expect("preset");
        let g = &params.geometry;
        let hc = params.car_body.cg_height;
        // Default heights: floor, bogie frame centre, axle centre line.
        let at = |m: Mount| mounted(m, "p", Direction::Vert, g.semi_bogie_spacing, 0.0).position(&params)[2];
        assert_eq!(at(Mount::Car), g.floor_height - hc);
        assert_eq!(at(Mount::BogieFront), params.bogie.cg_height - hc);
        assert_eq!(at(Mount::AxleFront), params.wheelset.cg_height - hc);
        // A car-body sensor reads at its own position, bit for bit.
        let car = sensor("left", Direction::Vert, 8.75, 1.0);
        assert_eq!(car.mounted(&params), (CAR, car.position(&params)));
        // A rear position on the front bogie, an axle box off its axle.
        let off = mounted(Mount::BogieFront, "p", Direction::Vert, -g.semi_bogie_spacing, 1.0);
        let why = off.mount_problem(&params).expect("off its bogie");
        assert!(why.contains("bogie_front") && why.contains("x = -8.75"), "{why}");
        let off = mounted(Mount::AxleFront, "p", Direction::Vert, g.semi_bogie_spacing, 1.0);
        assert!(off.mount_problem(&params).is_some());
        let wide = mounted(
            Mount::AxleFront,
            "p",
            Direction::Vert,
            g.semi_bogie_spacing + g.semi_wheelbase,
            2.0,
        );
        assert!(wide
            .mount_problem(&params)
            .expect("beyond the axle")
            .contains("along y"));
        // Rigid wheelsets have no motion of their own to read.
        let mut rigid = params.clone();
        rigid.wheel_rail.contact = ContactModel::Rigid;
        let axle = layout("axle-box", &rigid).expect("axle-box").sensors;
        let on_axle = axle.iter().find(|s| s.mount == Mount::AxleFront).expect("an axle box");
        assert!(on_axle.mount_problem(&rigid).expect("rigid").contains("creep"));
        let bogie = layout("bogie-frame", &rigid).expect("bogie-frame").sensors;
        assert!(bogie.iter().all(|s| s.mount_problem(&rigid).is_none()));
        // The mount reads from TOML, the car body by default, and an unknown
        // one names itself and the known ones.
        let s: SensorSpec =
            toml::from_str("place = \"axle_left\"\ndirection = \"vert\"\nmount = \"axle_front\"\nx = 10.0\ny = 1.0\n")
                .expect("toml");
        assert_eq!(s.mount, Mount::AxleFront);
        let s: SensorSpec =
            toml::from_str("place = \"left\"\ndirection = \"vert\"\nx = 8.75\ny = 1.0\n").expect("toml");
        assert_eq!(s.mount, Mount::Car);
        let e =
            toml::from_str::<SensorSpec>("place = \"l\"\ndirection = \"vert\"\nmount = \"roof\"\nx = 0.0\ny = 0.0\n")
                .expect_err("unknown mount")
                .to_string();
        assert!(e.contains("roof") && Mount::NAMES.iter().all(|n| e.contains(n)), "{e}");
        // A car-body sensor serialises as it did before mounts existed.
        assert!(!serde_json::to_string(&car).expect("json").contains("mount"));
    }

    #[test]
    fn butterworth_gain_matches_closed_form() {
        // |H(f)|^2 = 1 / (1 + (f_a / fc)^8) with f_a the pre-warped frequency.
        let (fc, fs) = (80.0, 1000.0);
        for f in [5.0, 40.0, 80.0, 150.0] {
            let mut filt = AntiAlias::new(fc, fs);
            let n = 20000;
            let w = std::f64::consts::TAU * f / fs;
            let (mut c, mut s) = (0.0, 0.0);
            for k in 0..n {
                let y = filt.step((w * k as f64).sin());
                if k >= n / 2 {
                    c += y * (w * k as f64).cos();
                    s += y * (w * k as f64).sin();
                }
            }
            let gain = 2.0 * c.hypot(s) / (n / 2) as f64;
            let warp = |f: f64| (std::f64::consts::PI * f / fs).tan();
            let want = 1.0 / (1.0 + (warp(f) / warp(fc)).powi(8)).sqrt();
            assert!((gain - want).abs() < 2e-3, "f {f}: {gain} vs {want}");
        }
        let mut filt = AntiAlias::new(fc, fs);
        filt.settle(3.0);
        assert!((filt.step(3.0) - 3.0).abs() < 1e-12);
    }

    #[test]
    fn rolled_body_reads_g_sin_roll_and_level_body_reads_zero() {
        let p = [5.0, 1.0, -0.5];
        let mut q = [0.0; 6];
        let acc = [0.0; 6];
        assert_eq!(specific_force(Direction::Vert, &p, &q, &acc, 0.0, [0.0; 2]), 0.0);
        q[3] = 0.01;
        let lat = specific_force(Direction::Lat, &p, &q, &acc, 0.0, [0.0; 2]);
        assert!((lat - G * 0.01f64.sin()).abs() < 1e-12);
    }
}
