//! The accuracy evaluation (issue "estimator accuracy"): scenario files with
//! an `[eval]` table name training lines and held-out validation lines (other
//! seed, other spectrum), the methods to compare, a linear bound and sensor
//! layouts. Everything is simulated in memory, fitted, and scored by the
//! same `validate` scoring the command line uses; `doc` turns the results
//! into `docs/accuracy.md`.
//!
//! Layer: workflows (above the analysis layer, below the CLI). May import
//! every layer below: `sim`, `kernel`, `compute`, `ident`, `assess`,
//! `uncertainty`; never the CLI.
//!
//! Layer: workflows. May import every layer below the CLI.

pub mod doc;
mod spec;

pub use spec::{EvalSpec, Goals, GoalsSpec, LayoutSpec, MethodSpec};

use crate::assess::report::ValidationReport;
use crate::assess::validate::{score, validate, ValidateConfig};
use crate::batch::{NoProgress, Progress};
use crate::compute::Backend;
use crate::data::Recording;
use crate::ident::fit::MIN_SPEED_MPS;
use crate::ident::{fit, InputExpr, Model, Output};
use crate::sim::scenario::{simulate_runs, Scenario};
use serde::Serialize;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum AccuracyError {
    #[error("{file}: {what}")]
    Spec { file: String, what: String },
    #[error("{file}: simulation: {source}")]
    Scenario {
        file: String,
        source: crate::sim::scenario::ScenarioError,
    },
    #[error("{file}: method `{method}`: {what}")]
    Method { file: String, method: String, what: String },
}

/// What the runs of one side (training or validation) cover.
#[derive(Debug, Clone, Serialize)]
pub struct DataSummary {
    pub lines: Vec<String>,
    pub spectra: Vec<String>,
    pub runs: usize,
    pub km: f64,
    pub speed_mps: [f64; 2],
    pub mass_kg: [f64; 2],
    pub noise_ug_rthz: [f64; 2],
}

/// One scored model.
#[derive(Debug, Clone, Serialize)]
pub struct Scored {
    pub name: String,
    pub description: String,
    pub inputs: Vec<String>,
    pub report: ValidationReport,
    /// Share of warning slots whose true peak lies within one RMS error of
    /// the threshold: slots an estimate this accurate cannot classify surely.
    pub near_threshold_share: BTreeMap<Output, f64>,
    /// Fitted coefficients per output, and the samples they were fitted on.
    pub coefficients: usize,
    pub samples: usize,
}

/// The results of one evaluation file.
#[derive(Debug, Clone, Serialize)]
pub struct EvalResult {
    pub file: String,
    pub name: String,
    pub description: String,
    /// Outputs in the evaluation's order.
    pub outputs: Vec<Output>,
    pub train: DataSummary,
    pub validate: DataSummary,
    pub methods: Vec<Scored>,
    /// Methods that could not be fitted on this data, with the reason.
    pub skipped: Vec<(String, String)>,
    /// The linear bound for each input set used, keyed by the inputs joined by ", ".
    pub bounds: BTreeMap<String, Scored>,
    /// Layout study: the layout method with each layout's inputs, and its bound.
    pub layouts: Vec<(Scored, Scored)>,
    /// The file's own goals (`[eval.goals]`), if it sets them.
    pub goals: Option<Goals>,
}

/// Runs every `.toml` evaluation file in `dir` (or the one file `dir` names),
/// in name order.
pub fn run_all(dir: &Path, backend: &dyn Backend, progress: &dyn Progress) -> Result<Vec<EvalResult>, AccuracyError> {
    let mut files: Vec<std::path::PathBuf> = if dir.is_dir() {
        std::fs::read_dir(dir)
            .map_err(|e| spec_err(dir, e.to_string()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect()
    } else {
        vec![dir.to_path_buf()]
    };
    files.sort();
    if files.is_empty() {
        return Err(spec_err(dir, "no .toml evaluation files".into()));
    }
    files.iter().map(|f| run_file(f, backend, progress)).collect()
}

fn spec_err(p: &Path, what: String) -> AccuracyError {
    AccuracyError::Spec {
        file: p.display().to_string(),
        what,
    }
}

/// Simulates, fits and scores one evaluation file.
pub fn run_file(path: &Path, backend: &dyn Backend, progress: &dyn Progress) -> Result<EvalResult, AccuracyError> {
    let file = path.display().to_string();
    let scenario = Scenario::load(path).map_err(|e| spec_err(path, e.to_string()))?;
    let spec = EvalSpec::of(&scenario).map_err(|what| spec_err(path, what))?;
    let sim = |lines: &[String], what: &str| {
        progress.note(&format!("{}: simulating {what} runs", scenario.name));
        simulate_runs(&scenario, &|r| lines.contains(&r.line), &NoProgress).map_err(|source| AccuracyError::Scenario {
            file: file.clone(),
            source,
        })
    };
    let train = sim(&spec.train_lines, "training")?;
    let valid = sim(&spec.validate_lines, "validation")?;
    if train.is_empty() || valid.is_empty() {
        return Err(spec_err(path, "no runs on the training or the validation lines".into()));
    }
    let vcfg = ValidateConfig {
        thresholds_mm: spec.thresholds_mm().map_err(|w| spec_err(path, w))?,
        ..ValidateConfig::default()
    };
    let method_err = |m: &MethodSpec, what: String| AccuracyError::Method {
        file: file.clone(),
        method: m.name.clone(),
        what,
    };
    let mut bounds: BTreeMap<String, Scored> = BTreeMap::new();
    let mut bound_for = |inputs: &[InputExpr]| -> Result<String, AccuracyError> {
        let key = inputs_key(inputs);
        if !bounds.contains_key(&key) {
            progress.note(&format!("{}: linear bound on [{key}]", scenario.name));
            let m = spec.bound.with_inputs(inputs);
            let s = run_method(&m, &spec, &valid, &valid, &vcfg, backend).map_err(|w| method_err(&m, w))?;
            bounds.insert(key.clone(), s);
        }
        Ok(key)
    };
    let mut methods = Vec::new();
    let mut skipped = Vec::new();
    for m in &spec.methods {
        progress.note(&format!("{}: {}", scenario.name, m.name));
        match run_method(m, &spec, &train, &valid, &vcfg, backend) {
            Ok(s) => {
                bound_for(&m.input_exprs().map_err(|w| method_err(m, w))?)?;
                methods.push(s);
            }
            // A method the data cannot support (LPV at one speed) is listed, not fatal.
            Err(reason) => skipped.push((m.name.clone(), reason)),
        }
    }
    let mut layouts = Vec::new();
    if let Some(name) = &spec.layout_method {
        let base = spec
            .methods
            .iter()
            .find(|m| &m.name == name)
            .ok_or_else(|| spec_err(path, format!("layout_method `{name}` is not one of the methods")))?;
        for l in &spec.layouts {
            progress.note(&format!("{}: layout {}", scenario.name, l.name));
            let exprs = l.input_exprs().map_err(|w| spec_err(path, w))?;
            let texts: Vec<String> = exprs.iter().map(|e| e.text().to_string()).collect();
            // A layout with the layout method's own inputs is that method's result.
            let done = methods.iter().find(|s| &s.name == name && s.inputs == texts).cloned();
            let mut s = match done {
                Some(s) => s,
                None => {
                    let m = base.with_inputs(&exprs);
                    run_method(&m, &spec, &train, &valid, &vcfg, backend).map_err(|w| method_err(&m, w))?
                }
            };
            s.name = l.name.clone();
            s.description = l.description.clone();
            layouts.push((s, bound_for(&exprs)?));
        }
    }
    let layouts = layouts.into_iter().map(|(s, key)| (s, bounds[&key].clone())).collect();
    Ok(EvalResult {
        file,
        name: scenario.name.clone(),
        description: scenario.description.clone(),
        outputs: spec.outputs().map_err(|w| spec_err(path, w))?,
        train: summary(&scenario, &spec.train_lines, &train),
        validate: summary(&scenario, &spec.validate_lines, &valid),
        methods,
        skipped,
        bounds,
        layouts,
        goals: spec.goals().map_err(|w| spec_err(path, w))?,
    })
}

fn inputs_key(inputs: &[InputExpr]) -> String {
    inputs.iter().map(|e| e.text()).collect::<Vec<_>>().join(", ")
}

/// Fits one method on `train` and scores it on `valid`. A bank method fits
/// one model per mass cell and estimates each run with its own cell's model.
fn run_method(
    m: &MethodSpec,
    spec: &EvalSpec,
    train: &[(String, Recording)],
    valid: &[(String, Recording)],
    vcfg: &ValidateConfig,
    backend: &dyn Backend,
) -> Result<Scored, String> {
    let cfg = m.fit_config(spec)?;
    let ((report, series), size) = match &m.bank_masses_kg {
        None => {
            let model = fit(train, &cfg, backend).map_err(|e| e.to_string())?;
            let scored = validate(&model, &m.name, valid, vcfg, backend).map_err(|e| e.to_string())?;
            (scored, fit_size(&model))
        }
        Some(edges) => {
            let cell_of = |r: &Recording| {
                edges
                    .windows(2)
                    .position(|w| r.meta.mass_kg >= w[0] && r.meta.mass_kg <= w[1])
            };
            let mut models: Vec<Option<Model>> = Vec::new();
            for c in 0..edges.len().saturating_sub(1) {
                let runs: Vec<(String, Recording)> =
                    train.iter().filter(|(_, r)| cell_of(r) == Some(c)).cloned().collect();
                models.push(if runs.is_empty() {
                    None
                } else {
                    Some(fit(&runs, &cfg, backend).map_err(|e| format!("cell {c}: {e}"))?)
                });
            }
            let first = models
                .iter()
                .flatten()
                .next()
                .ok_or("no training run inside the bank's mass cells")?;
            let estimates = valid
                .iter()
                .map(|(n, r)| {
                    // The nearest fitted cell serves runs outside every cell.
                    let c = cell_of(r).unwrap_or(if r.meta.mass_kg < edges[0] { 0 } else { models.len() - 1 });
                    let model = (0..models.len())
                        .filter_map(|k| models[k].as_ref().map(|m| (k.abs_diff(c), m)))
                        .min_by_key(|(d, _)| *d)
                        .map(|(_, m)| m)
                        .expect("one fitted cell");
                    model
                        .estimate_batch(&[(n.as_str(), r)], backend)
                        .pop()
                        .expect("one estimate")
                })
                .collect();
            let scored = score(first, &m.name, valid, estimates, vcfg).map_err(|e| e.to_string())?;
            (scored, fit_size(first))
        }
    };
    let near_threshold_share = report
        .channels
        .iter()
        .map(|(k, c)| {
            let s = &series[k];
            let share = near_threshold(
                &s.actual,
                &s.estimate,
                &s.slots,
                c.warning.table.threshold_mm,
                c.broadband.rms_mm,
            );
            (*k, share)
        })
        .collect();
    Ok(Scored {
        name: m.name.clone(),
        description: m.description.clone(),
        inputs: cfg.inputs.iter().map(|e| e.text().to_string()).collect(),
        report,
        near_threshold_share,
        coefficients: size.0,
        samples: size.1,
    })
}

/// Coefficients per output and training samples (per cell, for a bank).
fn fit_size(m: &Model) -> (usize, usize) {
    let c = &m.coefficients;
    let per_output = c.a.len() * m.outputs.len() + c.b.len() * m.model_inputs();
    (per_output, m.training.samples)
}

/// Share of the warning test's slots (those holding pairs with both values
/// finite, as in the test) whose true peak |actual| lies within `band` of
/// `threshold`.
fn near_threshold(actual: &[f64], estimate: &[f64], slots: &[Range<usize>], threshold: f64, band: f64) -> f64 {
    let (mut near, mut counted) = (0usize, 0usize);
    for r in slots {
        let peak = actual[r.clone()]
            .iter()
            .zip(&estimate[r.clone()])
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(x, _)| x.abs())
            .fold(f64::NAN, f64::max);
        if peak.is_finite() {
            counted += 1;
            near += usize::from((peak - threshold).abs() <= band);
        }
    }
    near as f64 / counted.max(1) as f64
}

fn summary(s: &Scenario, lines: &[String], runs: &[(String, Recording)]) -> DataSummary {
    let span =
        |v: &mut dyn Iterator<Item = f64>| v.fold([f64::INFINITY, f64::NEG_INFINITY], |[a, b], x| [a.min(x), b.max(x)]);
    let moving = |r: &Recording| {
        r.speed
            .iter()
            .copied()
            .filter(|v| *v >= MIN_SPEED_MPS)
            .collect::<Vec<_>>()
    };
    let noise: Vec<f64> = s
        .all_runs()
        .iter()
        .filter(|r| lines.contains(&r.line))
        .map(|r| r.noise_ug_rthz)
        .collect();
    DataSummary {
        lines: lines.to_vec(),
        spectra: s
            .lines
            .iter()
            .filter(|l| lines.contains(&l.id))
            .map(|l| format!("{} (seed {})", l.spectrum.name(), l.seed))
            .collect(),
        runs: runs.len(),
        km: runs.iter().map(|(_, r)| (r.x[r.x.len() - 1] - r.x[0]) / 1000.0).sum(),
        speed_mps: span(&mut runs.iter().flat_map(|(_, r)| moving(r))),
        mass_kg: span(&mut runs.iter().map(|(_, r)| r.meta.mass_kg)),
        noise_ug_rthz: span(&mut noise.into_iter()),
    }
}
