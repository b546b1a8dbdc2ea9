//! Applying a model to a recording: the estimate of the irregularities under
//! the leading wheelset, with samples the model cannot estimate left null.

use super::channels::Output;
use super::fit::{prepare, MIN_SPEED_MPS};
use super::model::Model;
use super::IdentError;
use crate::data::table::{write_table, Column};
use crate::data::{DataError, Recording};
use std::collections::BTreeMap;
use std::path::Path;

/// Estimated channels at the model's sample rate; NaN marks a null sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    pub x_reported: Option<Vec<f64>>,
    pub speed: Vec<f64>,
    pub outputs: Vec<Output>,
    pub values: Vec<Vec<f64>>,
    /// Samples left null (warm-up and stops).
    pub masked: usize,
}

impl Model {
    /// Runs the model's free simulation over a recording (reversed in time
    /// when the model is), masking the warm-up and stops.
    pub fn estimate(&self, rec: &Recording, name: &str) -> Result<Estimate, IdentError> {
        let p = prepare(
            rec,
            &self.inputs,
            &self.outputs,
            self.sample_rate_hz,
            self.target_band,
            false,
            name,
        )?;
        let poly = self.poly();
        let n = p.t.len();
        let mut u = p.u.clone();
        if self.reverse {
            u.iter_mut().for_each(|c| c.reverse());
        }
        let ur: Vec<&[f64]> = u.iter().map(|c| c.as_slice()).collect();
        let mut y = poly.simulate(&ur);
        let warm = poly.warm_up().min(n);
        let fir_tail = match &self.structure {
            super::structure::Structure::Fir { lead, lag } => Some((*lead, *lag)),
            _ => None,
        };
        for c in y.iter_mut() {
            // Warm-up lies at the start of the processing direction.
            c[..warm].iter_mut().for_each(|v| *v = f64::NAN);
            if let Some((lead, _)) = fir_tail {
                // A look-ahead filter lacks future input over the last `lead` samples.
                let from = n.saturating_sub(lead);
                c[from..].iter_mut().for_each(|v| *v = f64::NAN);
            }
            if self.reverse {
                c.reverse();
            }
        }
        for (k, s) in p.speed.iter().enumerate() {
            if *s < MIN_SPEED_MPS {
                y.iter_mut().for_each(|c| c[k] = f64::NAN);
            }
        }
        let masked = y.first().map_or(0, |c| c.iter().filter(|v| v.is_nan()).count());
        Ok(Estimate {
            t: p.t,
            x: p.x,
            x_reported: p.x_reported,
            speed: p.speed,
            outputs: self.outputs.clone(),
            values: y,
            masked,
        })
    }
}

/// Writes an Estimate file (DESIGN.md): `t`, `x`, `x_reported` when known,
/// and `est_<output>` in mm with nulls where the model could not estimate.
pub fn write_estimate(
    path: &Path,
    est: &Estimate,
    model_name: &str,
    source: &BTreeMap<String, String>,
) -> Result<(), DataError> {
    let valid: Vec<Vec<bool>> = est
        .values
        .iter()
        .map(|c| c.iter().map(|v| v.is_finite()).collect())
        .collect();
    let mut cols = vec![Column::new("t", &est.t), Column::new("x", &est.x)];
    if let Some(xr) = &est.x_reported {
        cols.push(Column::new("x_reported", xr));
    }
    for ((o, v), ok) in est.outputs.iter().zip(&est.values).zip(&valid) {
        cols.push(Column {
            name: o.estimate_column(),
            values: v,
            valid: Some(ok),
        });
    }
    let mut meta = source.clone();
    meta.insert("fleetgeom.kind".into(), "estimate".into());
    meta.insert("fleetgeom.schema".into(), "1".into());
    meta.insert("model".into(), model_name.to_string());
    meta.insert("masked_samples".into(), est.masked.to_string());
    write_table(path, &cols, &meta)
}
