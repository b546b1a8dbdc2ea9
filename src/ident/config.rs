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
/// orders take the defaults above; the orders of the other kind are refused.
///
/// Read through [`RawStructureSpec`] (`serde(try_from)`): serde cannot
/// flatten an internally tagged enum into a table that refuses unknown keys
/// (every key of the variant then counts as unknown to the table), but it
/// can flatten a plain struct of known keys, which is then checked into
/// this enum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "RawStructureSpec", into = "RawStructureSpec")]
pub enum StructureSpec {
    Arx {
        na: usize,
        nb: usize,
        nk: usize,
        reverse: bool,
    },
    Fir {
        lead: usize,
        lag: usize,
        reverse: bool,
    },
}

/// The keys of a [`StructureSpec`] as a table writes them, before the
/// `structure` word decides which of them belong.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RawStructureSpec {
    /// `arx` or `fir`.
    pub structure: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub na: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nb: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nk: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lead: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lag: Option<usize>,
    #[serde(default)]
    pub reverse: bool,
}

/// Why a table's structure keys do not make a [`StructureSpec`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StructureSpecError {
    #[error("structure `{0}`: expected arx or fir")]
    Unknown(String),
    #[error("`{key}` is an order of structure = \"{owner}\", not of \"{given}\"")]
    Misplaced {
        key: &'static str,
        owner: &'static str,
        given: &'static str,
    },
}

impl TryFrom<RawStructureSpec> for StructureSpec {
    type Error = StructureSpecError;

    fn try_from(r: RawStructureSpec) -> Result<Self, Self::Error> {
        let (given, owner, foreign): (_, _, &[(&'static str, Option<usize>)]) = match r.structure.as_str() {
            "arx" => ("arx", "fir", &[("lead", r.lead), ("lag", r.lag)]),
            "fir" => ("fir", "arx", &[("na", r.na), ("nb", r.nb), ("nk", r.nk)]),
            _ => return Err(StructureSpecError::Unknown(r.structure)),
        };
        if let Some(&(key, _)) = foreign.iter().find(|(_, v)| v.is_some()) {
            return Err(StructureSpecError::Misplaced { key, owner, given });
        }
        Ok(if given == "arx" {
            StructureSpec::Arx {
                na: r.na.unwrap_or(THESIS_NA),
                nb: r.nb.unwrap_or(THESIS_NB),
                nk: r.nk.unwrap_or(THESIS_NK),
                reverse: r.reverse,
            }
        } else {
            StructureSpec::Fir {
                lead: r.lead.unwrap_or(DEFAULT_FIR_LEAD),
                lag: r.lag.unwrap_or(DEFAULT_FIR_LAG),
                reverse: r.reverse,
            }
        })
    }
}

impl From<StructureSpec> for RawStructureSpec {
    fn from(s: StructureSpec) -> Self {
        let none = RawStructureSpec {
            structure: String::new(),
            na: None,
            nb: None,
            nk: None,
            lead: None,
            lag: None,
            reverse: s.reverse(),
        };
        match s {
            StructureSpec::Arx { na, nb, nk, .. } => RawStructureSpec {
                structure: "arx".into(),
                na: Some(na),
                nb: Some(nb),
                nk: Some(nk),
                ..none
            },
            StructureSpec::Fir { lead, lag, .. } => RawStructureSpec {
                structure: "fir".into(),
                lead: Some(lead),
                lag: Some(lag),
                ..none
            },
        }
    }
}

impl StructureSpec {
    /// Fit (and run) on time-reversed data.
    pub fn reverse(&self) -> bool {
        match *self {
            StructureSpec::Arx { reverse, .. } | StructureSpec::Fir { reverse, .. } => reverse,
        }
    }

    /// The structure between `ny` outputs and `nu` inputs, every pair with
    /// the same orders.
    pub fn structure(&self, ny: usize, nu: usize) -> Structure {
        match *self {
            StructureSpec::Arx { na, nb, nk, .. } => Structure::arx_scalar(ny, nu, na, nb, nk),
            StructureSpec::Fir { lead, lag, .. } => Structure::Fir { lead, lag },
        }
    }

    /// A fit of this structure (and direction) on these channels, every
    /// other setting at [`FitConfig::default`]: callers set the rest.
    pub fn fit_config(&self, inputs: Vec<InputExpr>, outputs: Vec<Output>) -> FitConfig {
        FitConfig {
            structure: self.structure(outputs.len(), inputs.len()),
            inputs,
            outputs,
            reverse: self.reverse(),
            ..FitConfig::default()
        }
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
        assert_eq!(
            t.structure,
            StructureSpec::Arx {
                na: 4,
                nb: 10,
                nk: 1,
                reverse: true
            }
        );
        let fir = parse("name = \"f\"\nstructure = \"fir\"\nlead = 7").unwrap().structure;
        assert_eq!(
            fir,
            StructureSpec::Fir {
                lead: 7,
                lag: 20,
                reverse: false
            }
        );
        assert_eq!(fir.structure(3, 2), Structure::Fir { lead: 7, lag: 20 });
        assert!(parse("name = \"f\"\nstructure = \"fir\"\nleed = 7")
            .unwrap_err()
            .contains("leed"));
        assert!(parse("name = \"f\"\nlead = 7").unwrap_err().contains("structure"));
        assert_eq!(
            parse("name = \"s\"\nstructure = \"ssm\"").unwrap_err(),
            "structure `ssm`: expected arx or fir"
        );
    }

    #[test]
    fn the_orders_of_the_other_kind_are_refused() {
        assert_eq!(
            parse("name = \"m\"\nstructure = \"arx\"\nlag = 4").unwrap_err(),
            "`lag` is an order of structure = \"fir\", not of \"arx\""
        );
        for key in ["na", "nb", "nk"] {
            let err = parse(&format!("name = \"m\"\nstructure = \"fir\"\n{key} = 4")).unwrap_err();
            assert!(
                err.starts_with(&format!("`{key}` is an order of structure = \"arx\"")),
                "{err}"
            );
        }
    }

    #[test]
    fn a_spec_written_out_reads_back_the_same() {
        for s in [
            StructureSpec::Arx {
                na: 3,
                nb: 5,
                nk: 2,
                reverse: true,
            },
            StructureSpec::Fir {
                lead: 9,
                lag: 11,
                reverse: false,
            },
        ] {
            let text = toml::to_string(&s).unwrap();
            assert_eq!(toml::from_str::<StructureSpec>(&text).unwrap(), s, "{text}");
        }
    }

    #[test]
    fn the_defaults_are_the_fit_defaults() {
        let arx = parse("name = \"m\"\nstructure = \"arx\"").unwrap().structure;
        let d = FitConfig::default();
        let c = arx.fit_config(d.inputs.clone(), d.outputs.clone());
        assert_eq!(c.structure, d.structure);
        assert_eq!(c.reverse, d.reverse);
    }
}
