//! Applying a model to a recording: the estimate of the irregularities under
//! the leading wheelset, with samples the model cannot estimate left null.
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

use super::channels::Output;
use super::model::Model;
use super::prepare::{prepare, Prepared, MIN_SPEED_MPS};
use super::structure::Structure;
use super::IdentError;
use crate::compute::{Backend, CpuBackend, Filter};
use crate::data::table::{write_table, Column};
use crate::data::{DataError, Recording};
use crate::kernel::Signals;
use rayon::prelude::*;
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
        self.estimate_batch(&[(name, rec)], &CpuBackend)
            .pop()
            .expect("one result per recording")
    }

    /// Estimates many recordings at once: their inputs go to the backend,
    /// borrowed, as one batch of runs (on the GPU, one dispatch for them all).
    pub fn estimate_batch(
        &self,
        items: &[(&str, &Recording)],
        backend: &dyn Backend,
    ) -> Vec<Result<Estimate, IdentError>> {
        let prepared: Vec<Result<Prepared, IdentError>> = items
            .par_iter()
            .map(|(name, rec)| {
                prepare(
                    rec,
                    &self.inputs,
                    &self.outputs,
                    self.grid(),
                    self.target_band,
                    false,
                    name,
                )
                .map(|mut p| {
                    if let Some(l) = &self.lpv {
                        p.u = l.expand(&p.u, &p.speed, rec.meta.mass_kg);
                    }
                    p
                })
            })
            .collect();
        let runs: Vec<&Signals> = prepared.iter().filter_map(|p| p.as_ref().ok()).map(|p| &p.u).collect();
        let model = [Filter {
            poly: self.poly(),
            reverse: self.reverse,
        }];
        let outputs = match backend.run_filters(&model, &runs) {
            Ok(y) => y,
            Err(e) => {
                let msg = e.to_string();
                return items
                    .iter()
                    .map(|_| Err(IdentError::Invalid(format!("filter bank failed: {msg}"))))
                    .collect();
            }
        };
        let mut outputs = outputs.into_iter();
        prepared
            .into_iter()
            .map(|p| {
                let p = p?;
                let y = outputs.next().expect("one output per prepared run");
                Ok(self.finish(p, y))
            })
            .collect()
    }

    /// Masks what the model cannot estimate: the warm-up at the start of the
    /// processing direction, a look-ahead filter's missing future, stops.
    fn finish(&self, p: Prepared, y: Signals) -> Estimate {
        let mut y = y.into_channels();
        let n = p.t.len();
        let warm = self.poly().warm_up().min(n);
        let lead = match &self.structure {
            Structure::Fir { lead, .. } => *lead,
            Structure::Arx { .. } => 0,
        };
        for c in y.iter_mut() {
            let (head, tail) = if self.reverse { (lead, warm) } else { (warm, lead) };
            c[..head.min(n)].iter_mut().for_each(|v| *v = f64::NAN);
            c[n.saturating_sub(tail)..].iter_mut().for_each(|v| *v = f64::NAN);
        }
        for (k, s) in p.speed.iter().enumerate() {
            if *s < MIN_SPEED_MPS {
                y.iter_mut().for_each(|c| c[k] = f64::NAN);
            }
        }
        let masked = y.first().map_or(0, |c| c.iter().filter(|v| v.is_nan()).count());
        Estimate {
            t: p.t,
            x: p.x,
            x_reported: p.x_reported,
            speed: p.speed,
            outputs: self.outputs.clone(),
            values: y,
            masked,
        }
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
