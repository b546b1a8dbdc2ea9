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
use serde::{Deserialize, Serialize};

/// The thesis's ARX orders (Table 3.2): na = nb = 10, nk = 1. The default
/// of [`FitConfig`] and of a specification's `arx` structure.
pub const THESIS_NA: usize = 10;
pub const THESIS_NB: usize = 10;
pub const THESIS_NK: usize = 1;
/// FIR look-ahead and look-behind, samples, when none is given: the
/// `fleetgeom fit --structure fir` default and a specification's.
pub const DEFAULT_FIR_LEAD: usize = 20;
pub const DEFAULT_FIR_LAG: usize = 20;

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
    /// command's FIR defaults, [`DEFAULT_FIR_LEAD`] and [`DEFAULT_FIR_LAG`],
    /// apply with `--structure fir`.)
    fn default() -> Self {
        let (inputs, outputs) = (thesis_inputs(), thesis_outputs());
        FitConfig {
            structure: Structure::arx_scalar(outputs.len(), inputs.len(), THESIS_NA, THESIS_NB, THESIS_NK),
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

/// A model structure as specification tables write it (`[bank]`,
/// `[[eval.method]]`), flattened among the table's other keys:
/// `structure = "arx"` with `na`, `nb`, `nk`, or `structure = "fir"` with
/// `lead`, `lag`; `reverse` fits on time-reversed data either way. Missing
/// orders take the defaults above.
///
/// Why a word and flat orders, not a tagged enum: serde cannot flatten an
/// internally tagged enum into a table that refuses unknown keys (every
/// key of the variant then counts as unknown to the table), and the tables
/// must keep refusing misspelt keys. [`StructureSpec::orders`] turns the
/// word into the typed [`Orders`]; the orders of the other kind are read
/// (and range-checked by the bank) but unused, as they always were.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StructureSpec {
    /// `arx` or `fir`.
    pub structure: String,
    #[serde(default = "thesis_na")]
    pub na: usize,
    #[serde(default = "thesis_nb")]
    pub nb: usize,
    #[serde(default = "thesis_nk")]
    pub nk: usize,
    #[serde(default = "default_fir_lead")]
    pub lead: usize,
    #[serde(default = "default_fir_lag")]
    pub lag: usize,
    #[serde(default)]
    pub reverse: bool,
}

fn thesis_na() -> usize {
    THESIS_NA
}
fn thesis_nb() -> usize {
    THESIS_NB
}
fn thesis_nk() -> usize {
    THESIS_NK
}
fn default_fir_lead() -> usize {
    DEFAULT_FIR_LEAD
}
fn default_fir_lag() -> usize {
    DEFAULT_FIR_LAG
}

/// The orders of the structure a [`StructureSpec`] names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Orders {
    Arx { na: usize, nb: usize, nk: usize },
    Fir { lead: usize, lag: usize },
}

impl StructureSpec {
    /// The kind and its orders; for any word but `arx` or `fir`, why not.
    pub fn orders(&self) -> Result<Orders, String> {
        match self.structure.as_str() {
            "arx" => Ok(Orders::Arx {
                na: self.na,
                nb: self.nb,
                nk: self.nk,
            }),
            "fir" => Ok(Orders::Fir {
                lead: self.lead,
                lag: self.lag,
            }),
            other => Err(format!("`{other}`: expected arx or fir")),
        }
    }

    /// The structure between `ny` outputs and `nu` inputs, every pair with
    /// the same orders.
    pub fn structure(&self, ny: usize, nu: usize) -> Result<Structure, String> {
        Ok(match self.orders()? {
            Orders::Arx { na, nb, nk } => Structure::arx_scalar(ny, nu, na, nb, nk),
            Orders::Fir { lead, lag } => Structure::Fir { lead, lag },
        })
    }

    /// A fit of this structure (and direction) on these channels, every
    /// other setting at [`FitConfig::default`]: callers set the rest.
    pub fn fit_config(&self, inputs: Vec<InputExpr>, outputs: Vec<Output>) -> Result<FitConfig, String> {
        Ok(FitConfig {
            structure: self.structure(outputs.len(), inputs.len())?,
            inputs,
            outputs,
            reverse: self.reverse,
            ..FitConfig::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Table {
        name: String,
        #[serde(flatten)]
        structure: StructureSpec,
    }

    fn parse(text: &str) -> Result<Table, String> {
        toml::from_str::<Table>(text).map_err(|e| e.message().to_string())
    }

    #[test]
    fn flattened_keys_parse_with_their_defaults_and_misspelt_keys_are_refused() {
        let t = parse("name = \"m\"\nstructure = \"arx\"\nna = 4\nreverse = true").unwrap();
        assert_eq!(t.name, "m");
        assert_eq!(t.structure.orders(), Ok(Orders::Arx { na: 4, nb: 10, nk: 1 }));
        assert!(t.structure.reverse);
        let fir = parse("name = \"f\"\nstructure = \"fir\"\nlead = 7").unwrap().structure;
        assert_eq!(fir.orders(), Ok(Orders::Fir { lead: 7, lag: 20 }));
        assert_eq!(fir.structure(3, 2), Ok(Structure::Fir { lead: 7, lag: 20 }));
        assert!(parse("name = \"f\"\nstructure = \"fir\"\nleed = 7")
            .unwrap_err()
            .contains("leed"));
        assert!(parse("name = \"f\"\nlead = 7").unwrap_err().contains("structure"));
        let ssm = parse("name = \"s\"\nstructure = \"ssm\"").unwrap().structure;
        assert_eq!(ssm.orders(), Err("`ssm`: expected arx or fir".to_string()));
    }

    #[test]
    fn the_defaults_are_the_fit_defaults() {
        let arx = parse("name = \"m\"\nstructure = \"arx\"").unwrap().structure;
        let d = FitConfig::default();
        let c = arx.fit_config(d.inputs.clone(), d.outputs.clone()).unwrap();
        assert_eq!(c.structure, d.structure);
        assert_eq!(c.reverse, d.reverse);
    }
}
