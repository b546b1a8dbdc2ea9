//! Layer: identification. The settings of a fit ([`FitConfig`], with the
//! thesis's defaults and the range checks every entry point runs) and the
//! one serialised form of a model structure that specification files use.
//! May import the rest of `ident` below `fit`.

use super::channels::{thesis_inputs, thesis_outputs, InputExpr, Output};
use super::grid::Grid;
use super::limits;
use super::model::TargetBand;
use super::structure::Structure;
use super::IdentError;

/// How recordings become training data.
#[derive(Debug, Clone)]
pub struct FitConfig {
    pub structure: Structure,
    pub inputs: Vec<InputExpr>,
    pub outputs: Vec<Output>,
    pub reverse: bool,
    /// Chainage window on `x`, m.
    pub from_m: Option<f64>,
    pub to_m: Option<f64>,
    /// Model sample rate; None keeps the data's own.
    pub rate_hz: Option<f64>,
    /// Fit on a chainage grid with this step, m, instead of in time.
    pub step_m: Option<f64>,
    pub target_band: TargetBand,
    pub ridge: f64,
    /// Remove each channel's mean per recording before fitting (recorded).
    pub detrend: bool,
    /// Contract the poles of an unstable fitted model inside the unit circle.
    pub stabilise: bool,
    /// LPV polynomial orders in (speed, mass); None fits an ordinary model.
    pub lpv_orders: Option<(usize, usize)>,
}

impl Default for FitConfig {
    /// The defaults of `fleetgeom fit`: ARX na = nb = 10, nk = 1 (the
    /// thesis's orders) from the thesis's inputs to I_ll, I_vl, I_e, not
    /// reversed, the whole data at its own sample rate on a time grid, raw
    /// target, no ridge, no detrending, no stabilisation, not LPV. (The
    /// command's FIR defaults, lead = lag = 20, apply with `--structure fir`.)
    fn default() -> Self {
        let (inputs, outputs) = (thesis_inputs(), thesis_outputs());
        FitConfig {
            structure: Structure::arx_scalar(outputs.len(), inputs.len(), 10, 10, 1),
            inputs,
            outputs,
            reverse: false,
            from_m: None,
            to_m: None,
            rate_hz: None,
            step_m: None,
            target_band: TargetBand::Raw,
            ridge: 0.0,
            detrend: false,
            stabilise: false,
            lpv_orders: None,
        }
    }
}

impl FitConfig {
    /// The grid of the fit, given the time rate it would otherwise use.
    pub fn grid(&self, rate_hz: f64) -> Grid {
        self.step_m.map_or(Grid::Time(rate_hz), Grid::Distance)
    }

    /// Input channels the structure sees: the base inputs, times the LPV
    /// basis terms.
    pub fn model_inputs(&self) -> usize {
        self.inputs.len() * self.lpv_orders.map_or(1, |(s, m)| 1 + s + m)
    }

    /// Checks every field against its documented range (`ident::limits`)
    /// without touching data, and returns the configuration: the
    /// `ParamGuard` of linfa. Errors name the command-line flag and are
    /// usage errors ([`IdentError::is_usage`]). [`fit`] checks too; call
    /// this first to refuse bad usage before reading any data.
    pub fn check(self) -> Result<FitConfig, IdentError> {
        self.check_ref()?;
        Ok(self)
    }

    /// [`FitConfig::check`] on a borrowed configuration.
    pub fn check_ref(&self) -> Result<&FitConfig, IdentError> {
        use limits::{check_range, param};
        if self.inputs.is_empty() || self.inputs.len() > limits::MAX_INPUTS {
            return Err(param(
                "--input",
                format!("({} given)", self.inputs.len()),
                format!("a model needs 1 to {} inputs", limits::MAX_INPUTS),
            ));
        }
        for (k, e) in self.inputs.iter().enumerate() {
            if self.inputs[..k].iter().any(|o| o.text() == e.text()) {
                return Err(param("--input", e.text(), "is given twice"));
            }
        }
        if self.outputs.is_empty() {
            return Err(param("--output", "(none given)", "a model needs at least one output"));
        }
        for (k, o) in self.outputs.iter().enumerate() {
            if self.outputs[..k].contains(o) {
                return Err(param("--output", o.symbol(), "is given twice"));
            }
        }
        if let Some((speed, mass)) = self.lpv_orders {
            for (flag, v) in [("--lpv-speed-order", speed), ("--lpv-mass-order", mass)] {
                if v > limits::MAX_LPV_ORDER {
                    return Err(param(flag, v, format!("must be at most {}", limits::MAX_LPV_ORDER)));
                }
            }
        }
        limits::check_orders_for(&self.structure, self.outputs.len())?;
        self.structure.check(self.outputs.len(), self.model_inputs())?;
        for (flag, v) in [("--train-from", self.from_m), ("--train-to", self.to_m)] {
            if let Some(v) = v.filter(|v| !v.is_finite()) {
                return Err(param(flag, v, "must be a finite chainage in m"));
            }
        }
        if let (Some(from), Some(to)) = (self.from_m, self.to_m) {
            if from >= to {
                return Err(param("--train-to", to, format!("must be above --train-from {from}")));
            }
        }
        if let Some(r) = self.rate_hz {
            check_range("--rate", r, limits::MIN_RATE_HZ, limits::MAX_RATE_HZ, " Hz")?;
        }
        if let Some(s) = self.step_m {
            check_range("--step-m", s, limits::MIN_STEP_M, limits::MAX_STEP_M, " m")?;
        }
        limits::check_ridge(self.ridge)?;
        Ok(self)
    }
}
