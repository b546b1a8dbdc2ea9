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
    /// Goals every layout is held to (issue 20); without them the targets
    /// are the accuracy issue's own ([`super::doc::target_resolving_power`]).
    #[serde(default)]
    pub goals: Option<GoalsSpec>,
}

/// The `[eval.goals]` table: a D1 resolving power per output, and how far
/// each channel's D1 RMS may lie above its layout's linear bound.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalsSpec {
    #[serde(default)]
    pub resolving_power: BTreeMap<String, f64>,
    pub bound_ratio: f64,
}

/// Checked goals, by output.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Goals {
    pub resolving_power: BTreeMap<Output, f64>,
    pub bound_ratio: f64,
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
        spec.goals()?;
        Ok(spec)
    }

    /// The goals, if the file sets any: outputs it evaluates, positive
    /// figures, a bound ratio of at least 1 (the bound is the floor).
    pub(crate) fn goals(&self) -> Result<Option<Goals>, String> {
        let Some(g) = &self.goals else {
            return Ok(None);
        };
        if !(g.bound_ratio.is_finite() && g.bound_ratio >= 1.0) {
            return Err(format!(
                "[eval.goals] bound_ratio = {}: must be at least 1 (no method beats its bound)",
                g.bound_ratio
            ));
        }
        let outputs = self.outputs()?;
        let mut resolving_power = BTreeMap::new();
        for (k, v) in &g.resolving_power {
            let o = Output::parse(k).map_err(|e| format!("[eval.goals] resolving_power: {e}"))?;
            if !outputs.contains(&o) {
                return Err(format!("[eval.goals] resolving_power: `{k}` is not one of the outputs"));
            }
            if !(v.is_finite() && *v > 0.0) {
                return Err(format!("[eval.goals] resolving_power {k} = {v}: must be above 0"));
            }
            resolving_power.insert(o, *v);
        }
        Ok(Some(Goals {
            resolving_power,
            bound_ratio: g.bound_ratio,
        }))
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
