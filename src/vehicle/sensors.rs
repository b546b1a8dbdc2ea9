//! Floor accelerometers: where they sit, what they measure, and their
//! anti-alias filter.
//!
//! Layer: physical models (`vehicle`, `track`, `sim` sit beside the kernels
//! at the bottom: the simulator, not the estimator). May import `track` and
//! the rest of `vehicle`; not `ident` or anything above (tests excepted).

use serde::{Deserialize, Serialize};

use super::model::G;
use super::VehicleParams;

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

/// One accelerometer on the car body; its channel is `acc_<direction>_<place>`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    /// e.g. "left", "right_rear".
    pub place: String,
    pub direction: Direction,
    /// Position relative to the car-body centre of mass, m (x forward, y left).
    pub x: f64,
    pub y: f64,
    /// Height relative to the car-body centre of mass, m; default: the floor.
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
        let floor = params.geometry.floor_height - params.car_body.cg_height;
        [self.x, self.y, self.z.unwrap_or(floor)]
    }
}

/// Lateral offset of the thesis layout's sensors from the centre line, m.
const THESIS_SENSOR_Y: f64 = 1.0;
/// Lateral offset of the both-bogies layout's vertical pairs, m: a wider
/// pair reads roll with less noise (docs/accuracy.md, sensor layouts).
const WIDE_SENSOR_Y: f64 = 1.4;

/// Named layouts, for `--layout` and a scenario vehicle's `layout`.
pub const LAYOUTS: [&str; 2] = ["thesis", "both-bogies"];

/// A named sensor layout and the model inputs it is meant for.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub sensors: Vec<SensorSpec>,
    pub inputs: Vec<&'static str>,
}

fn sensor(place: &str, direction: Direction, x: f64, y: f64) -> SensorSpec {
    SensorSpec {
        place: place.to_string(),
        direction,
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
        _ => None,
    }
}

/// A named layout on a vehicle: `thesis` (its Figure 3.4 c: left lateral,
/// vertical pair at +/-1.0 m, on the floor over the leading bogie) or
/// `both-bogies` (left lateral and a vertical pair at +/-1.4 m over each
/// bogie: the best layout of the accuracy study, docs/accuracy.md).
pub fn layout(name: &str, params: &VehicleParams) -> Option<Layout> {
    let x = params.geometry.semi_bogie_spacing;
    let sensors = match name {
        "thesis" => vec![
            sensor("left", Direction::Lat, x, THESIS_SENSOR_Y),
            sensor("left", Direction::Vert, x, THESIS_SENSOR_Y),
            sensor("right", Direction::Vert, x, -THESIS_SENSOR_Y),
        ],
        "both-bogies" => vec![
            sensor("left", Direction::Lat, x, WIDE_SENSOR_Y),
            sensor("left", Direction::Vert, x, WIDE_SENSOR_Y),
            sensor("right", Direction::Vert, x, -WIDE_SENSOR_Y),
            sensor("rear_left", Direction::Lat, -x, WIDE_SENSOR_Y),
            sensor("rear_left", Direction::Vert, -x, WIDE_SENSOR_Y),
            sensor("rear_right", Direction::Vert, -x, -WIDE_SENSOR_Y),
        ],
        _ => return None,
    };
    Some(Layout {
        sensors,
        inputs: layout_inputs(name)?,
    })
}

/// The thesis's final layout (its Figure 3.4 c).
pub fn default_sensors(params: &VehicleParams) -> Vec<SensorSpec> {
    layout("thesis", params).expect("built-in layout").sensors
}

/// Specific force along the body-fixed sensing axis at `p`, m/s^2, with the
/// static 1 g taken out of vertical channels. `q` and `acc` are the car-body
/// coordinates and accelerations; `train_accel` the forward acceleration.
pub(crate) fn specific_force(dir: Direction, p: &[f64; 3], q: &[f64], acc: &[f64], train_accel: f64) -> f64 {
    let (phi, theta, psi) = (q[3], q[4], q[5]);
    let ax = acc[0] + acc[4] * p[2] - acc[5] * p[1];
    let ay = acc[1] + acc[5] * p[0] - acc[3] * p[2];
    let az = acc[2] + acc[3] * p[1] - acc[4] * p[0];
    match dir {
        // Body y axis in the track frame is (-psi, 1, phi).
        Direction::Lat => ay + phi.sin() * (G + az) - psi * (train_accel + ax),
        // Body z axis is (theta, -phi, 1); gravity's share is g cos(phi) cos(theta).
        Direction::Vert => az + theta * (train_accel + ax) - phi * ay + G * (phi.cos() * theta.cos() - 1.0),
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
        let bb = layout("both-bogies", &params).expect("both-bogies").sensors;
        let x = params.geometry.semi_bogie_spacing;
        assert_eq!(bb.iter().filter(|s| s.x == x).count(), 3);
        assert_eq!(bb.iter().filter(|s| s.x == -x).count(), 3);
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
        assert_eq!(specific_force(Direction::Vert, &p, &q, &acc, 0.0), 0.0);
        q[3] = 0.01;
        let lat = specific_force(Direction::Lat, &p, &q, &acc, 0.0);
        assert!((lat - G * 0.01f64.sin()).abs() < 1e-12);
    }
}
