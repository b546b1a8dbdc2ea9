//! The model file (DESIGN.md, "Model"): structure, orders, channels, scales,
//! coefficients in physical units and a training summary, as versioned JSON.
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

use super::channels::{InputExpr, Output};
use super::grid::Grid;
use super::limits::{
    companion_fits, fmt_num, human_bytes, order_out_of_range, MAX_COEFFICIENT, MAX_COMPANION, MAX_INPUTS,
    MAX_LPV_ORDER, MAX_MODEL_FILE_BYTES, MAX_RATE_HZ, MAX_STEP_M, MIN_RATE_HZ, MIN_STEP_M,
};
use super::structure::Structure;
use super::IdentError;
use crate::data::UnknownName;
use crate::kernel::Poly;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `v` finite and > 0, or a message naming `field`.
fn positive(field: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(format!("{field} {}: must be a finite number > 0", fmt_num(v)))
    }
}

pub const MODEL_FORMAT: &str = "fleetgeom-model/1";

/// What the outputs were fitted to: the raw irregularity, or its EN 13848
/// band-passed part (wavelengths a car body cannot feel are not estimable).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TargetBand {
    #[default]
    Raw,
    D1,
    D1d2,
}

impl TargetBand {
    /// The names `fit --target-band` takes (the serde names).
    pub const NAMES: [&'static str; 3] = ["raw", "d1", "d1d2"];

    /// Wavelength range in m, None for raw.
    pub fn wavelengths(self) -> Option<(f64, f64)> {
        match self {
            TargetBand::Raw => None,
            TargetBand::D1 => Some((3.0, 25.0)),
            TargetBand::D1d2 => Some((3.0, 70.0)),
        }
    }
}

impl std::str::FromStr for TargetBand {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        crate::data::parse_name("target band", s, &Self::NAMES)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scales {
    pub inputs: Vec<f64>,
    pub outputs: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Coefficients {
    /// `a[k-1][i][j]`: A_k, output i on output j at lag k.
    pub a: Vec<Vec<Vec<f64>>>,
    /// `b[m][i][j]`: B_m, output i on input j at lag `b_first_lag + m`.
    pub b: Vec<Vec<Vec<f64>>>,
    pub b_first_lag: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Training {
    pub data: Vec<String>,
    pub segments: usize,
    pub samples: usize,
    pub from_m: Option<f64>,
    pub to_m: Option<f64>,
    /// Mean squared one-step residual per output, mm^2.
    pub loss: Vec<f64>,
    pub condition_number: Vec<f64>,
    pub method: Vec<super::solve::Method>,
    pub ridge: f64,
    pub detrend: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Model {
    pub format: String,
    #[serde(flatten)]
    pub structure: Structure,
    /// Fitted and applied on time-reversed data (thesis 3.2.1).
    pub reverse: bool,
    pub inputs: Vec<InputExpr>,
    pub outputs: Vec<Output>,
    /// For a distance-grid model, the equivalent rate at its nominal speed.
    pub sample_rate_hz: f64,
    /// Present for a model on a chainage grid: the grid step, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_m: Option<f64>,
    pub target_band: TargetBand,
    pub scales: Scales,
    pub coefficients: Coefficients,
    /// Largest |pole| of the output recurrence as fitted.
    pub spectral_radius: f64,
    /// Pole contraction factor applied to make the model stable, if any.
    pub stabilised: Option<f64>,
    pub nominal_mass_kg: Option<f64>,
    pub nominal_speed_mps: Option<f64>,
    pub vehicle_type: Option<String>,
    pub training: Training,
    /// Present for a linear-parameter-varying model: its inputs are the base
    /// inputs times polynomial terms in speed and mass (see `ident::lpv`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lpv: Option<super::lpv::Lpv>,
}

impl Model {
    pub fn poly(&self) -> Poly {
        let flat = |m: &Vec<Vec<f64>>| m.iter().flatten().copied().collect::<Vec<f64>>();
        Poly {
            ny: self.outputs.len(),
            nu: self.model_inputs(),
            a: self.coefficients.a.iter().map(flat).collect(),
            b: self.coefficients.b.iter().map(flat).collect(),
            b_first_lag: self.coefficients.b_first_lag,
        }
    }

    /// The grid the model's signals are sampled on.
    pub fn grid(&self) -> Grid {
        self.step_m.map_or(Grid::Time(self.sample_rate_hz), Grid::Distance)
    }

    /// Input channels the recursion sees: the base inputs, times the LPV
    /// basis terms for an LPV model.
    pub fn model_inputs(&self) -> usize {
        self.inputs.len() * self.lpv.as_ref().map_or(1, |l| l.terms().len())
    }

    /// The ordinary model an LPV model equals at one speed and mass (a copy
    /// for a model that is not LPV).
    pub fn at_condition(&self, speed_mps: f64, mass_kg: f64) -> Model {
        let Some(l) = &self.lpv else {
            return self.clone();
        };
        let mut m = self.clone();
        let (ny, nu) = (self.outputs.len(), self.inputs.len());
        let p = self.poly();
        let b = l.collapse(&p.b, ny, nu, speed_mps, mass_kg);
        m.lpv = None;
        m.scales.inputs = self.scales.inputs.iter().step_by(l.terms().len()).copied().collect();
        m.set_poly(&Poly { nu, b, ..p });
        m.nominal_speed_mps = Some(speed_mps);
        m.nominal_mass_kg = Some(mass_kg);
        m
    }

    pub fn set_poly(&mut self, p: &Poly) {
        let unflat = |v: &Vec<f64>, cols: usize| v.chunks(cols).map(|r| r.to_vec()).collect::<Vec<_>>();
        self.coefficients = Coefficients {
            a: p.a.iter().map(|m| unflat(m, p.ny)).collect(),
            b: p.b.iter().map(|m| unflat(m, p.nu)).collect(),
            b_first_lag: p.b_first_lag,
        };
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("model serialises")
    }

    pub fn save(&self, path: &Path) -> Result<(), IdentError> {
        crate::data::table::write_bytes_atomic(path, self.to_json().as_bytes())?;
        Ok(())
    }

    /// Loads and checks a model file completely ([`Model::check_fields`]:
    /// every size against its range and the declared structure, every
    /// number against its range) and refuses an unstable one. The file's
    /// size is bounded before it is read, and the declared sizes before
    /// anything is sized from them.
    pub fn load(path: &Path) -> Result<Model, IdentError> {
        let bad = |what: String| IdentError::BadModel {
            path: path.display().to_string(),
            what,
        };
        let size = std::fs::metadata(path).map_err(|e| bad(e.to_string()))?.len();
        if size > MAX_MODEL_FILE_BYTES {
            return Err(bad(format!(
                "{} is larger than any model file ({} at most)",
                human_bytes(size as f64),
                human_bytes(MAX_MODEL_FILE_BYTES as f64)
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        // Only the format is read first: a file of another version may
        // not parse as this one.
        #[derive(Deserialize)]
        struct Probe {
            #[serde(default)]
            format: Option<serde_json::Value>,
        }
        let format = match serde_json::from_str::<Probe>(&text) {
            Ok(p) => p.format,
            Err(e) if e.is_syntax() || e.is_eof() => return Err(bad(format!("not valid JSON: {e}"))),
            Err(_) => None,
        };
        match format.as_ref().and_then(|f| f.as_str()) {
            Some(MODEL_FORMAT) => {}
            Some(other) => {
                return Err(bad(format!(
                    "format `{other}` is not supported (this build reads {MODEL_FORMAT})"
                )))
            }
            None => return Err(bad("no `format` key: not a fleetgeom model".into())),
        }
        let m: Model = serde_json::from_str(&text).map_err(|e| bad(format!("malformed model: {e}")))?;
        m.check_fields().map_err(bad)?;
        m.check_stable().map_err(bad)?;
        Ok(m)
    }

    /// Checks every field of a model: channel lists, LPV basis, orders
    /// within their ranges (before anything is sized from them), the
    /// structure against the channels, sample rate and grid step, scales
    /// (finite, > 0), the coefficient arrays against the declared structure
    /// (count, first lag, shape; zero outside the declared orders; finite
    /// and at most [`MAX_COEFFICIENT`] in magnitude) and the summary
    /// numbers. Stability is [`Model::check_stable`]. Messages name the
    /// field.
    pub(crate) fn check_fields(&self) -> Result<(), String> {
        let (ny, n_base) = (self.outputs.len(), self.inputs.len());
        if ny == 0 || n_base == 0 {
            return Err("a model needs at least one input and one output".into());
        }
        if n_base > MAX_INPUTS {
            return Err(format!("inputs: {n_base} given, at most {MAX_INPUTS}"));
        }
        for (k, o) in self.outputs.iter().enumerate() {
            if self.outputs[..k].contains(o) {
                return Err(format!("outputs: {} appears twice", o.symbol()));
            }
        }
        for (k, e) in self.inputs.iter().enumerate() {
            if self.inputs[..k].iter().any(|o| o.text() == e.text()) {
                return Err(format!("inputs: `{}` appears twice", e.text()));
            }
        }
        if let Some(l) = &self.lpv {
            for (field, v) in [("lpv.speed_order", l.speed_order), ("lpv.mass_order", l.mass_order)] {
                if v > MAX_LPV_ORDER {
                    return Err(format!("{field} {v}: must be at most {MAX_LPV_ORDER}"));
                }
            }
            for (field, v) in [
                ("lpv.speed_ref_mps", l.speed_ref_mps),
                ("lpv.mass_ref_kg", l.mass_ref_kg),
            ] {
                if !v.is_finite() {
                    return Err(format!("{field} {v}: must be finite"));
                }
            }
            for (field, v) in [
                ("lpv.speed_span_mps", l.speed_span_mps),
                ("lpv.mass_span_kg", l.mass_span_kg),
            ] {
                positive(field, v)?;
            }
        }
        let nu = self.model_inputs();
        if let Some((field, v, max)) = order_out_of_range(&self.structure) {
            return Err(format!("{field} {v}: must be at most {max}"));
        }
        let layout = self.structure.layout(ny, nu);
        if !companion_fits(ny, layout.a_len) {
            return Err(format!(
                "na {} with {ny} outputs: outputs x na must be at most {MAX_COMPANION}",
                layout.a_len
            ));
        }
        self.structure.check(ny, nu).map_err(|e| e.to_string())?;
        let rate = self.sample_rate_hz;
        match self.step_m {
            None if !(rate.is_finite() && (MIN_RATE_HZ..=MAX_RATE_HZ).contains(&rate)) => {
                return Err(format!(
                    "sample_rate_hz {}: must be a finite number from {MIN_RATE_HZ} to {} Hz",
                    fmt_num(rate),
                    fmt_num(MAX_RATE_HZ)
                ));
            }
            Some(step) if !(step.is_finite() && (MIN_STEP_M..=MAX_STEP_M).contains(&step)) => {
                return Err(format!(
                    "step_m {}: must be a finite number from {MIN_STEP_M} to {MAX_STEP_M} m",
                    fmt_num(step)
                ));
            }
            // A distance-grid model's rate is the equivalent at its nominal speed.
            Some(_) if !(rate.is_finite() && rate > 0.0 && rate <= MAX_RATE_HZ) => {
                return Err(format!(
                    "sample_rate_hz {}: must be a finite number > 0 and at most {} Hz",
                    fmt_num(rate),
                    fmt_num(MAX_RATE_HZ)
                ));
            }
            _ => {}
        }
        for (field, v, want) in [
            ("scales.inputs", &self.scales.inputs, nu),
            ("scales.outputs", &self.scales.outputs, ny),
        ] {
            if v.len() != want {
                return Err(format!("{field} holds {} values for {want} channels", v.len()));
            }
            for (k, s) in v.iter().enumerate() {
                positive(&format!("{field}[{k}]"), *s)?;
            }
        }
        self.check_coefficients(ny, nu)?;
        let r = self.spectral_radius;
        if !(r.is_finite() && r >= 0.0) {
            return Err(format!("spectral_radius {}: must be a finite number >= 0", fmt_num(r)));
        }
        if let Some(f) = self.stabilised.filter(|f| !(f.is_finite() && *f > 0.0 && *f <= 1.0)) {
            return Err(format!(
                "stabilised {}: a pole contraction factor must be in (0, 1]",
                fmt_num(f)
            ));
        }
        for (field, v) in [
            ("nominal_mass_kg", self.nominal_mass_kg),
            ("nominal_speed_mps", self.nominal_speed_mps),
        ] {
            if let Some(v) = v.filter(|v| !(v.is_finite() && *v >= 0.0)) {
                return Err(format!("{field} {}: must be a finite number >= 0", fmt_num(v)));
            }
        }
        let t = &self.training;
        if !(t.ridge.is_finite() && t.ridge >= 0.0) {
            return Err(format!(
                "training.ridge {}: must be a finite number >= 0",
                fmt_num(t.ridge)
            ));
        }
        for (field, n) in [
            ("training.loss", t.loss.len()),
            ("training.condition_number", t.condition_number.len()),
            ("training.method", t.method.len()),
        ] {
            if n != ny {
                return Err(format!("{field} holds {n} values for {ny} outputs"));
            }
        }
        Ok(())
    }

    /// The coefficient arrays against the declared structure: as many A and
    /// B matrices as the orders give, B starting at the declared delay,
    /// each ny x ny or ny x nu, finite and bounded, zero where the declared
    /// orders have no term.
    fn check_coefficients(&self, ny: usize, nu: usize) -> Result<(), String> {
        let c = &self.coefficients;
        let want = self.structure.layout(ny, nu);
        let declared = self.describe_structure();
        if c.a.len() != want.a_len {
            return Err(format!(
                "coefficients.a holds {} matrices; the declared structure ({declared}) has {}",
                c.a.len(),
                want.a_len
            ));
        }
        if c.b_first_lag != want.b_first_lag {
            return Err(format!(
                "coefficients.b_first_lag {}; the declared structure ({declared}) starts B at lag {}",
                c.b_first_lag, want.b_first_lag
            ));
        }
        if c.b.len() != want.b_len {
            return Err(format!(
                "coefficients.b holds {} matrices; the declared structure ({declared}) has {}",
                c.b.len(),
                want.b_len
            ));
        }
        let check = |name: &str, k: usize, m: &Vec<Vec<f64>>, cols: usize, allowed: &dyn Fn(usize, usize) -> bool| {
            if m.len() != ny {
                return Err(format!("coefficients.{name}[{k}] has {} rows, expected {ny}", m.len()));
            }
            if let Some((i, r)) = m.iter().enumerate().find(|(_, r)| r.len() != cols) {
                return Err(format!(
                    "coefficients.{name}[{k}][{i}] holds {} values, expected {cols}",
                    r.len()
                ));
            }
            for (i, row) in m.iter().enumerate() {
                for (j, v) in row.iter().enumerate() {
                    let at = || format!("coefficients.{name}[{k}][{i}][{j}] {}", fmt_num(*v));
                    if !(v.is_finite() && v.abs() <= MAX_COEFFICIENT) {
                        return Err(format!(
                            "{}: must be finite and at most {} in magnitude",
                            at(),
                            fmt_num(MAX_COEFFICIENT)
                        ));
                    }
                    if *v != 0.0 && !allowed(i, j) {
                        return Err(format!(
                            "{}: outside the declared structure ({declared}), so it must be 0",
                            at()
                        ));
                    }
                }
            }
            Ok(())
        };
        for (k, m) in c.a.iter().enumerate() {
            check("a", k, m, ny, &|i, j| self.structure.has_output_term(i, j, k + 1))?;
        }
        for (k, m) in c.b.iter().enumerate() {
            let lag = c.b_first_lag + k as i64;
            check("b", k, m, nu, &|i, j| self.structure.has_input_term(i, j, lag))?;
        }
        Ok(())
    }

    /// Refuses a model whose output recursion diverges (spectral radius of
    /// its coefficients >= 1): its free run, which estimation is, would
    /// only measure the divergence. Needs [`Model::check_fields`] first.
    pub(crate) fn check_stable(&self) -> Result<(), String> {
        let rho = self.poly().spectral_radius();
        if rho < 1.0 {
            Ok(())
        } else {
            Err(format!(
                "the model is unstable (spectral radius {rho:.4} >= 1): its free run diverges; \
                 refit it with --stabilise, lower orders or --ridge"
            ))
        }
    }

    /// One line for logs and tables.
    pub fn describe(&self) -> String {
        format!(
            "{}{} at {} Hz",
            self.describe_structure(),
            if self.reverse { " reversed" } else { "" },
            self.sample_rate_hz
        )
    }

    /// The structure and its orders, e.g. `arx na=10 nb=10 nk=1`.
    fn describe_structure(&self) -> String {
        match &self.structure {
            Structure::Arx { na, nb, nk } => {
                let one = |m: &Vec<Vec<usize>>| {
                    let v = m[0][0];
                    if m.iter().flatten().all(|x| *x == v) {
                        v.to_string()
                    } else {
                        "mixed".to_string()
                    }
                };
                format!("arx na={} nb={} nk={}", one(na), one(nb), one(nk))
            }
            Structure::Fir { lead, lag } => format!("fir lead={lead} lag={lag}"),
        }
    }
}
