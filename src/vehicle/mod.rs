//! Rail vehicle: parameters and presets, multibody equations, wheel-rail
//! contact, suspension elements, sensors, and the linearised model.
//!
//! Layer: physical models (the simulator's side, at the bottom beside the
//! kernels). Imports `track` only; nothing of the estimator.

mod model;
mod modes;
mod params;
mod sensors;

pub(crate) use model::{wheelset, Inputs, Model, RailInput, State, CAR, G, NB};
pub use modes::{critical_speed, modes, Mode, CRITICAL_SPEED_SEARCH_MPS};
pub use params::{
    preset, BodyParams, ContactModel, Damper, Geometry, Kalker, Primary, RailSupport, Secondary, VehicleParams,
    WheelRail, YawDamper, PRESETS,
};
pub use sensors::{default_sensors, layout, layout_inputs, swap_sides, Direction, Layout, Mount, SensorSpec, LAYOUTS};
pub(crate) use sensors::{read_mounted, AntiAlias};

/// Errors from building or analysing a vehicle.
#[derive(Debug, thiserror::Error)]
pub enum VehicleError {
    #[error("unknown vehicle preset '{name}' (valid: {valid})")]
    UnknownPreset { name: String, valid: String },
    #[error("vehicle file: {0}")]
    Parse(String),
    #[error("vehicle parameter {field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error("no static equilibrium found (unstable or singular suspension)")]
    NoEquilibrium,
    #[error("eigenvalue computation failed")]
    Eigen,
}
