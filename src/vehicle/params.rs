//! Vehicle parameters (all SI) and the built-in presets.
//!
//! Layer: physical models (`vehicle`, `track`, `sim` sit beside the kernels
//! at the bottom: the simulator, not the estimator). May import `track` and
//! the rest of `vehicle`; not `ident` or anything above (tests excepted).

use serde::{Deserialize, Serialize};

use super::VehicleError;

/// Names accepted by [`preset`].
pub const PRESETS: &[&str] = &["e2", "manchester1", "crh380a"];

/// Mass properties of one rigid body about its centre of mass (principal axes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyParams {
    /// kg.
    pub mass: f64,
    /// Roll inertia, kg m^2.
    pub ixx: f64,
    /// Pitch inertia, kg m^2.
    pub iyy: f64,
    /// Yaw inertia, kg m^2.
    pub izz: f64,
    /// Height of the centre of mass above the rail top, m.
    pub cg_height: f64,
}

/// Positions of the suspension attachments, m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Geometry {
    /// Half the distance between bogie centres.
    pub semi_bogie_spacing: f64,
    /// Half the bogie wheelbase.
    pub semi_wheelbase: f64,
    /// Nominal rolling radius.
    pub wheel_radius: f64,
    /// Half the distance between the two wheel-rail contact points.
    pub contact_semi_span: f64,
    /// Half the lateral distance between axle-box springs.
    pub primary_semi_span: f64,
    /// Half the lateral distance between air springs.
    pub secondary_semi_span: f64,
    /// Height above rail of the secondary (air spring) forces.
    pub secondary_height: f64,
    /// Height above rail of the traction rod.
    pub traction_rod_height: f64,
    /// Height above rail of the secondary lateral damper and bump stop.
    pub lateral_damper_height: f64,
    /// Half the lateral distance between the two yaw dampers of a bogie.
    pub yaw_damper_semi_span: f64,
    /// Height above rail of the yaw dampers.
    pub yaw_damper_height: f64,
    /// Height above rail of the car-body floor (where sensors sit).
    pub floor_height: f64,
}

/// Bilinear damper: slope `c` up to `knee_velocity`, then `c_after`
/// (the usual blow-off characteristic of hydraulic dampers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Damper {
    /// N s/m.
    pub c: f64,
    /// m/s; 0 or less means linear throughout.
    #[serde(default)]
    pub knee_velocity: f64,
    /// N s/m beyond the knee.
    #[serde(default)]
    pub c_after: f64,
}

impl Damper {
    /// Force for stroke velocity `v` (odd function).
    pub(crate) fn force(&self, v: f64) -> f64 {
        let a = v.abs();
        if self.knee_velocity <= 0.0 || a <= self.knee_velocity {
            self.c * v
        } else {
            (self.c * self.knee_velocity + self.c_after * (a - self.knee_velocity)).copysign(v)
        }
    }

    /// Stroke velocity that produces force `f` (inverse of [`Damper::force`]).
    pub(crate) fn velocity(&self, f: f64) -> f64 {
        let a = f.abs();
        let f_knee = self.c * self.knee_velocity;
        if self.knee_velocity <= 0.0 || a <= f_knee {
            f / self.c
        } else {
            (self.knee_velocity + (a - f_knee) / self.c_after).copysign(f)
        }
    }
}

/// Primary suspension, per axle box.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Primary {
    /// N/m.
    pub kx: f64,
    pub ky: f64,
    pub kz: f64,
    pub vertical_damper: Damper,
}

/// Yaw damper: a bilinear damper in series with its end-bush stiffness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct YawDamper {
    pub damper: Damper,
    /// N/m.
    pub series_stiffness: f64,
}

/// Secondary suspension (per air spring = per side of a bogie, unless noted).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Secondary {
    /// Air spring stiffness, N/m.
    pub kx: f64,
    pub ky: f64,
    pub kz: f64,
    /// Vertical damper, one per side.
    pub vertical_damper: Damper,
    /// Lateral damper, one per bogie.
    pub lateral_damper: Damper,
    /// Yaw dampers, one per side; omitted for bogies without them.
    #[serde(default)]
    pub yaw_damper: Option<YawDamper>,
    /// Traction rod, one per bogie, N/m (0: none).
    pub traction_rod_stiffness: f64,
    /// Lateral free play before the bump stop engages, m.
    pub bump_stop_clearance: f64,
    /// Bump stop stiffness, N/m.
    pub bump_stop_stiffness: f64,
    /// Anti-roll bar, per bogie, N m/rad.
    pub anti_roll_stiffness: f64,
    /// Extra torsional yaw stiffness per bogie, N m/rad.
    #[serde(default)]
    pub yaw_stiffness: f64,
}

/// How the wheels meet the rails.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ContactModel {
    /// Elastic rails, creep forces, flange contact.
    #[default]
    Creep,
    /// Wheelsets follow the rails exactly (no creep, rigid rails): a ride-only
    /// reduction for checks against closed-form suspension responses.
    Rigid,
}

/// Kalker's linear theory: f11 = G a b C11, f22 = G a b C22,
/// f23 = G (a b)^1.5 C23, f33 = G (a b)^2 C33 (Kalker 1967).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Kalker {
    /// Combined shear modulus, Pa.
    pub shear_modulus: f64,
    /// Hertz semi-axes (longitudinal, lateral), m.
    pub semi_axis_a: f64,
    pub semi_axis_b: f64,
    pub c11: f64,
    pub c22: f64,
    pub c23: f64,
    pub c33: f64,
}

impl Kalker {
    /// `[f11, f22, f23, f33]` in N, N, N m, N m^2.
    pub fn coefficients(&self) -> [f64; 4] {
        let ab = self.semi_axis_a * self.semi_axis_b;
        let g = self.shear_modulus;
        [
            g * ab * self.c11,
            g * ab * self.c22,
            g * ab.powf(1.5) * self.c23,
            g * ab * ab * self.c33,
        ]
    }
}

/// Wheel-rail interface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WheelRail {
    #[serde(default)]
    pub contact: ContactModel,
    /// Equivalent conicity.
    pub conicity: f64,
    /// Wickens' contact-angle parameter epsilon: delta_L - delta_R = 2 eps y / b;
    /// sets the gravitational stiffness W eps / b.
    pub contact_angle_parameter: f64,
    /// Friction coefficient for creep saturation.
    pub friction: f64,
    /// Shen-Hedrick-Elkins saturation on (true) or purely linear creep.
    pub saturation: bool,
    pub kalker: Kalker,
    /// Lateral play before the flange touches, m.
    pub flangeway_clearance: f64,
    /// Flange contact stiffness, N/m.
    pub flange_stiffness: f64,
    /// Creep forces use max-like speed (v^4 + v0^4)^(1/4) so that stops stay
    /// finite; the integrator may raise v0 further for stability. m/s.
    pub creep_min_speed: f64,
}

/// Rail-to-ground support under each wheel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RailSupport {
    /// N/m.
    pub lateral_stiffness: f64,
    /// N s/m.
    pub lateral_damping: f64,
    pub vertical_stiffness: f64,
    pub vertical_damping: f64,
}

/// One vehicle (car body, two bogies, four wheelsets), SI units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleParams {
    pub name: String,
    /// m/s.
    pub max_service_speed: f64,
    pub car_body: BodyParams,
    pub bogie: BodyParams,
    pub wheelset: BodyParams,
    pub geometry: Geometry,
    pub primary: Primary,
    pub secondary: Secondary,
    pub wheel_rail: WheelRail,
    pub rail: RailSupport,
}

const E2_TOML: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/datasets/vehicles/e2.toml"));
const MANCHESTER1_TOML: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/datasets/vehicles/manchester1.toml"
));
const CRH380A_TOML: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/datasets/vehicles/crh380a.toml"));

/// A built-in vehicle by name (see [`PRESETS`]).
pub fn preset(name: &str) -> Result<VehicleParams, VehicleError> {
    let text = match name {
        "e2" => E2_TOML,
        "manchester1" => MANCHESTER1_TOML,
        "crh380a" => CRH380A_TOML,
        _ => {
            return Err(VehicleError::UnknownPreset {
                name: name.to_string(),
                valid: PRESETS.join(", "),
            })
        }
    };
    VehicleParams::from_toml(text)
}

impl VehicleParams {
    /// Parses and validates a vehicle file.
    pub fn from_toml(text: &str) -> Result<Self, VehicleError> {
        let p: VehicleParams = toml::from_str(text).map_err(|e| VehicleError::Parse(e.to_string()))?;
        p.validate()?;
        Ok(p)
    }

    /// Rejects values the equations cannot use (non-positive masses, ...).
    pub fn validate(&self) -> Result<(), VehicleError> {
        let bad = |field: &str, reason: &str| {
            Err(VehicleError::Invalid {
                field: field.to_string(),
                reason: reason.to_string(),
            })
        };
        let bodies = [
            ("car_body", &self.car_body),
            ("bogie", &self.bogie),
            ("wheelset", &self.wheelset),
        ];
        for (n, b) in bodies {
            for (f, v) in [("mass", b.mass), ("ixx", b.ixx), ("iyy", b.iyy), ("izz", b.izz)] {
                if !(v.is_finite() && v > 0.0) {
                    return bad(&format!("{n}.{f}"), "must be positive");
                }
            }
        }
        let g = &self.geometry;
        for (f, v) in [
            ("geometry.semi_bogie_spacing", g.semi_bogie_spacing),
            ("geometry.semi_wheelbase", g.semi_wheelbase),
            ("geometry.wheel_radius", g.wheel_radius),
            ("geometry.contact_semi_span", g.contact_semi_span),
            ("rail.lateral_stiffness", self.rail.lateral_stiffness),
            ("rail.lateral_damping", self.rail.lateral_damping),
            ("rail.vertical_stiffness", self.rail.vertical_stiffness),
            ("wheel_rail.friction", self.wheel_rail.friction),
            ("wheel_rail.creep_min_speed", self.wheel_rail.creep_min_speed),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(f, "must be positive");
            }
        }
        if g.semi_bogie_spacing <= g.semi_wheelbase {
            return bad("geometry.semi_bogie_spacing", "must exceed geometry.semi_wheelbase");
        }
        let dampers = [
            ("primary.vertical_damper", &self.primary.vertical_damper),
            ("secondary.vertical_damper", &self.secondary.vertical_damper),
            ("secondary.lateral_damper", &self.secondary.lateral_damper),
        ];
        for (n, d) in dampers {
            if d.c < 0.0 || d.c_after < 0.0 {
                return bad(n, "damping must not be negative");
            }
        }
        if let Some(y) = &self.secondary.yaw_damper {
            if !(y.damper.c > 0.0 && y.series_stiffness > 0.0) {
                return bad("secondary.yaw_damper", "c and series_stiffness must be positive");
            }
            if y.damper.knee_velocity > 0.0 && y.damper.c_after <= 0.0 {
                return bad("secondary.yaw_damper.c_after", "must be positive when a knee is set");
            }
        }
        Ok(())
    }
}
