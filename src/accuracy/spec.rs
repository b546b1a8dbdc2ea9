//! The `[eval]` table of an evaluation scenario file.
//!
//! Layer: workflows (above the analysis layer, below the CLI). May import
//! every layer below: `sim`, `kernel`, `compute`, `ident`, `assess`,
//! `uncertainty`; never the CLI.

use crate::ident::config::StructureSpec;
use crate::ident::{thesis_inputs, thesis_outputs, FitConfig, InputExpr, Output, TargetBand};
use crate::sim::scenario::Scenario;
use serde::Deserialize;
use std::collections::BTreeMap;

/// What to compare, on which data.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Lines whose runs train every method.
    pub train_lines: Vec<String>,
    /// Lines whose runs score them: other track (seed and spectrum).
    pub validate_lines: Vec<String>,
    /// Outputs (default the thesis's I_ll, I_vl, I_e).
    #[serde(default)]
    pub outputs: Option<Vec<String>>,
    /// Warning thresholds per output, mm (missing ones: the thesis's).
    #[serde(default)]
    pub thresholds_mm: BTreeMap<String, f64>,
    /// The linear bound: this structure fitted on the validation runs
    /// themselves, with each method's inputs.
    pub bound: MethodSpec,
    #[serde(rename = "method")]
    pub methods: Vec<MethodSpec>,
    /// The method (by name) every sensor layout is fitted with.
    #[serde(default)]
    pub layout_method: Option<String>,
    #[serde(default, rename = "layout")]
    pub layouts: Vec<LayoutSpec>,
}

/// One estimator: a structure, its grid and regularisation, its inputs.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// `structure = "arx"` (na, nb, nk) or `"fir"` (lead, lag), and `reverse`.
    #[serde(flatten)]
    pub structure: StructureSpec,
    /// Time grid rate, Hz (default 20, the thesis's).
    #[serde(default)]
    pub rate_hz: Option<f64>,
    /// Distance grid step, m (instead of a time grid).
    #[serde(default)]
    pub step_m: Option<f64>,
    #[serde(default)]
    pub ridge: f64,
    /// LPV orders in (speed, mass).
    #[serde(default)]
    pub lpv: Option<[usize; 2]>,
    /// Input expressions (default the thesis's three).
    #[serde(default)]
    pub inputs: Option<Vec<String>>,
    /// A bank: mass cell edges, kg; one model per cell, each run estimated by
    /// its own cell's model.
    #[serde(default)]
    pub bank_masses_kg: Option<Vec<f64>>,
    #[serde(default = "d1")]
    pub target_band: TargetBand,
}

/// A sensor layout: the inputs its accelerometers give.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayoutSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub inputs: Vec<String>,
}

fn d1() -> TargetBand {
    TargetBand::D1
}

fn parse_inputs(v: &[String]) -> Result<Vec<InputExpr>, String> {
    v.iter()
        .map(|s| InputExpr::parse(s).map_err(|e| e.to_string()))
        .collect()
}

impl EvalSpec {
    /// The scenario's `[eval]` table, checked against its lines.
    pub(crate) fn of(s: &Scenario) -> Result<EvalSpec, String> {
        let t = s.eval.clone().ok_or("no [eval] table: not an evaluation scenario")?;
        let spec: EvalSpec = toml::Value::Table(t).try_into().map_err(|e| format!("[eval]: {e}"))?;
        for l in spec.train_lines.iter().chain(&spec.validate_lines) {
            if !s.lines.iter().any(|x| &x.id == l) {
                return Err(format!("[eval] names unknown line `{l}`"));
            }
        }
        if spec.train_lines.iter().any(|l| spec.validate_lines.contains(l)) {
            return Err("[eval]: a line both trains and validates; validation must be on held-out track".into());
        }
        if spec.methods.is_empty() {
            return Err("[eval] has no [[eval.method]]".into());
        }
        spec.outputs()?;
        spec.thresholds_mm()?;
        for m in spec.methods.iter().chain([&spec.bound]) {
            m.fit_config(&spec).map_err(|e| format!("method `{}`: {e}", m.name))?;
        }
        for l in &spec.layouts {
            l.input_exprs().map_err(|e| format!("layout `{}`: {e}", l.name))?;
        }
        Ok(spec)
    }

    pub(crate) fn outputs(&self) -> Result<Vec<Output>, String> {
        match &self.outputs {
            None => Ok(thesis_outputs()),
            Some(v) => v.iter().map(|s| Output::parse(s).map_err(|e| e.to_string())).collect(),
        }
    }

    /// The warning thresholds by output; a name that is no output is refused.
    pub fn thresholds_mm(&self) -> Result<BTreeMap<Output, f64>, String> {
        self.thresholds_mm
            .iter()
            .map(|(k, v)| Ok((Output::parse(k).map_err(|e| format!("thresholds_mm: {e}"))?, *v)))
            .collect()
    }
}

impl LayoutSpec {
    pub(crate) fn input_exprs(&self) -> Result<Vec<InputExpr>, String> {
        parse_inputs(&self.inputs)
    }
}

impl MethodSpec {
    pub(crate) fn input_exprs(&self) -> Result<Vec<InputExpr>, String> {
        self.inputs.as_deref().map_or(Ok(thesis_inputs()), parse_inputs)
    }

    /// The same method with other inputs.
    pub fn with_inputs(&self, inputs: &[InputExpr]) -> MethodSpec {
        MethodSpec {
            inputs: Some(inputs.iter().map(|e| e.text().to_string()).collect()),
            ..self.clone()
        }
    }

    /// The method's fit, checked against the fit's ranges
    /// ([`FitConfig::check`]) so that a bad method is refused on loading.
    pub(crate) fn fit_config(&self, spec: &EvalSpec) -> Result<FitConfig, String> {
        let base = self.structure.fit_config(self.input_exprs()?, spec.outputs()?);
        if let Some(e) = &self.bank_masses_kg {
            if e.len() < 2 || e.windows(2).any(|w| w[1] <= w[0]) {
                return Err("bank_masses_kg needs at least two increasing cell edges".into());
            }
        }
        FitConfig {
            rate_hz: Some(self.rate_hz.unwrap_or(20.0)),
            step_m: self.step_m,
            target_band: self.target_band,
            ridge: self.ridge,
            // An unstable free run would only measure its divergence.
            stabilise: true,
            lpv_orders: self.lpv.map(|[s, m]| (s, m)),
            ..base
        }
        .check()
        .map_err(|e| e.to_string())
    }
}
