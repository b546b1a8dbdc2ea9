//! The model file (DESIGN.md, "Model"): structure, orders, channels, scales,
//! coefficients in physical units and a training summary, as versioned JSON.

use super::channels::{InputExpr, Output};
use super::filter::Poly;
use super::structure::Structure;
use super::IdentError;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const MODEL_FORMAT: &str = "fleetgeom-model/1";

/// What the outputs were fitted to: the raw irregularity, or its EN 13848
/// band-passed part (wavelengths a car body cannot feel are not estimable).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TargetBand {
    #[default]
    Raw,
    D1,
    D1d2,
}

impl TargetBand {
    /// Wavelength range in m, None for raw.
    pub fn wavelengths(self) -> Option<(f64, f64)> {
        match self {
            TargetBand::Raw => None,
            TargetBand::D1 => Some((3.0, 25.0)),
            TargetBand::D1d2 => Some((3.0, 70.0)),
        }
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
    pub fn grid(&self) -> super::fit::Grid {
        self.step_m
            .map_or(super::fit::Grid::Time(self.sample_rate_hz), super::fit::Grid::Distance)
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

    /// Loads and checks a model file: format version, shapes of every
    /// coefficient array against the channel lists.
    pub fn load(path: &Path) -> Result<Model, IdentError> {
        let bad = |what: String| IdentError::BadModel {
            path: path.display().to_string(),
            what,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let probe: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(format!("not valid JSON: {e}")))?;
        match probe.get("format").and_then(|f| f.as_str()) {
            Some(MODEL_FORMAT) => {}
            Some(other) => {
                return Err(bad(format!(
                    "format `{other}` is not supported (this build reads {MODEL_FORMAT})"
                )))
            }
            None => return Err(bad("no `format` key: not a fleetgeom model".into())),
        }
        let m: Model = serde_json::from_value(probe).map_err(|e| bad(format!("malformed model: {e}")))?;
        m.check().map_err(bad)?;
        Ok(m)
    }

    fn check(&self) -> Result<(), String> {
        let (ny, nu) = (self.outputs.len(), self.model_inputs());
        if ny == 0 || nu == 0 {
            return Err("a model needs at least one input and one output".into());
        }
        self.structure.check(ny, nu).map_err(|e| e.to_string())?;
        if self.sample_rate_hz.is_nan() || self.sample_rate_hz <= 0.0 {
            return Err("sample_rate_hz must be positive".into());
        }
        if self.step_m.is_some_and(|s| !(s.is_finite() && s > 0.0)) {
            return Err("step_m must be positive".into());
        }
        if self.scales.inputs.len() != nu || self.scales.outputs.len() != ny {
            return Err("scales do not match the channel lists".into());
        }
        let c = &self.coefficients;
        let ok = |m: &Vec<Vec<f64>>, cols: usize| {
            m.len() == ny && m.iter().all(|r| r.len() == cols && r.iter().all(|v| v.is_finite()))
        };
        if !c.a.iter().all(|m| ok(m, ny)) || !c.b.iter().all(|m| ok(m, nu)) {
            return Err("coefficient arrays do not match the channel lists, or hold non-finite values".into());
        }
        Ok(())
    }

    /// One line for logs and tables.
    pub fn describe(&self) -> String {
        let s = match &self.structure {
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
        };
        format!(
            "{s}{} at {} Hz",
            if self.reverse { " reversed" } else { "" },
            self.sample_rate_hz
        )
    }
}

impl Model {
    /// The polynomial form the frequency-domain analysis reads.
    pub fn poly_model(&self) -> crate::uncertainty::PolyModel {
        if let Some(l) = &self.lpv {
            // The analysis reads an LPV model at its reference condition.
            return self.at_condition(l.speed_ref_mps, l.mass_ref_kg).poly_model();
        }
        let p = self.poly();
        crate::uncertainty::PolyModel {
            ny: p.ny,
            nu: p.nu,
            a: p.a,
            b: p.b,
            b_first_lag: p.b_first_lag as i32,
            sample_rate_hz: self.sample_rate_hz,
            output_names: self.outputs.iter().map(|o| o.symbol().to_string()).collect(),
            input_names: self.inputs.iter().map(|e| e.text().to_string()).collect(),
        }
    }
}
