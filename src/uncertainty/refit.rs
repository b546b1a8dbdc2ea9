//! `bank refit`: every cell of a bank refitted from calibration recordings
//! (runs with truth columns), in one pass over the data: each stretch of each
//! run goes to the cell of its vehicle type, the run's mass and the local
//! speed, and feeds that cell's Gram; then every cell is solved. Held-out
//! runs compare old and new models; cells without enough data keep theirs.

use super::bank::Bank;
use crate::assess::validate::{validate, ValidateConfig};
use crate::compute::{Backend, CellSegment};
use crate::data::table::{write_bytes_atomic, write_folder_atomic};
use crate::data::{read_recording, scan_fleet, FleetFilter, Projection, Recording};
use crate::ident::fit::{prepare, solve_designs, MIN_SPEED_MPS};
use crate::ident::gram::LagGram;
use crate::ident::Model;
use rayon::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum RefitError {
    #[error("bank refit: {0}")]
    Invalid(String),
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
    #[error(transparent)]
    Ident(#[from] crate::ident::IdentError),
    #[error(transparent)]
    Bank(#[from] super::bank::BankError),
}

/// A bank as loaded: its cells and their models.
pub struct LoadedBank {
    pub bank: Bank,
    pub models: Vec<Model>,
}

pub fn load_bank(dir: &Path) -> Result<LoadedBank, RefitError> {
    let p = dir.join("bank.json");
    let text = std::fs::read_to_string(&p).map_err(|e| crate::data::DataError::Io {
        path: p.clone(),
        source: e,
    })?;
    let bank = Bank::from_json_str(&text).map_err(|e| RefitError::Invalid(format!("{}: {e}", p.display())))?;
    let models = bank
        .cells
        .iter()
        .map(|c| Model::load(&dir.join(&c.model)))
        .collect::<Result<Vec<_>, _>>()?;
    let first = &models[0];
    if models.iter().any(|m| {
        m.inputs != first.inputs
            || m.outputs != first.outputs
            || m.grid() != first.grid()
            || m.structure != first.structure
            || m.reverse != first.reverse
    }) {
        return Err(RefitError::Invalid(format!(
            "{}: cells differ in structure, channels or rate; refit needs one shape",
            dir.display()
        )));
    }
    Ok(LoadedBank { bank, models })
}

/// What happened to one cell.
#[derive(Debug, Clone, Serialize)]
pub struct CellOutcome {
    pub model: String,
    pub samples: usize,
    pub verdict: String,
    /// Mean over outputs of the D1 RMS error on held-out runs, mm.
    pub old_d1_rms_mm: Option<f64>,
    pub new_d1_rms_mm: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RefitReport {
    pub used: Vec<String>,
    pub held_out: Vec<String>,
    pub skipped: Vec<(String, String)>,
    pub cells: Vec<CellOutcome>,
}

/// Per-cell Grams of the calibration recordings (standardised by each cell's
/// model scales). Grams add, so refits split across machines merge by sum.
pub fn cell_grams(
    lb: &LoadedBank,
    recs: &[(String, Recording)],
    backend: &dyn Backend,
) -> Result<Vec<LagGram>, RefitError> {
    let m0 = &lb.models[0];
    let (ny, nu) = (m0.outputs.len(), m0.model_inputs());
    let max_lag = m0.structure.max_lag(ny, nu);
    let prepared = recs
        .par_iter()
        .map(|(n, r)| {
            prepare(r, &m0.inputs, &m0.outputs, m0.grid(), m0.target_band, true, n).map(|mut p| {
                if let Some(l) = &m0.lpv {
                    p.u = l.expand(&p.u, &p.speed, r.meta.mass_kg);
                }
                (p, r.meta.mass_kg)
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    // Stretches of constant cell, standardised by that cell's scales.
    let mut stretches: Vec<(usize, Vec<Vec<f64>>)> = Vec::new();
    for (p, mass) in &prepared {
        let y = p.y.as_ref().expect("calibration data has truth");
        let cell_at = |k: usize| {
            if p.speed[k] >= MIN_SPEED_MPS {
                lb.bank.select(*mass, p.speed[k])
            } else {
                None
            }
        };
        let mut k = 0;
        while k < p.t.len() {
            let Some(c) = cell_at(k) else {
                k += 1;
                continue;
            };
            let start = k;
            while k < p.t.len() && cell_at(k) == Some(c) {
                k += 1;
            }
            let sc = &lb.models[c].scales;
            let mut z: Vec<Vec<f64>> = y
                .iter()
                .zip(&sc.outputs)
                .map(|(ch, s)| ch[start..k].iter().map(|v| v / s).collect())
                .collect();
            z.extend(
                p.u.iter()
                    .zip(&sc.inputs)
                    .map(|(ch, s)| ch[start..k].iter().map(|v| v / s).collect()),
            );
            if m0.reverse {
                z.iter_mut().for_each(|c| c.reverse());
            }
            stretches.push((c, z));
        }
    }
    let segs: Vec<CellSegment> = stretches
        .iter()
        .map(|(c, z)| CellSegment {
            cell: *c,
            z: z.iter().map(|v| v.as_slice()).collect(),
        })
        .collect();
    Ok(backend
        .gram_cells(&segs, ny + nu, max_lag, lb.models.len())
        .map_err(crate::ident::IdentError::from)?)
}

/// A run's identity across the fleet (run ids repeat across nights).
fn run_key(r: &Recording) -> String {
    let m = &r.meta;
    format!("{}/{}/{}/{}", m.line, m.date, m.vehicle_id, m.run_id)
}

/// Seeded split of runs into training and held-out sets.
fn held_out(run_id: &str, seed: u64, share: f64) -> bool {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in run_id.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    (crate::rng::Rng::new(h).uniform()) < share
}

/// Refits `bank_dir` from the calibration runs in `fleet`, writing the new
/// bank to `out` (unless `dry_run`).
pub fn refit(
    fleet: &Path,
    bank_dir: &Path,
    out: &Path,
    holdout: f64,
    seed: u64,
    dry_run: bool,
    backend: &dyn Backend,
) -> Result<RefitReport, RefitError> {
    let lb = load_bank(bank_dir)?;
    let vtype = lb.models[0].vehicle_type.clone();
    let scan = scan_fleet(fleet, &FleetFilter::default())?;
    let mut skipped: Vec<(String, String)> = scan
        .rejected
        .iter()
        .map(|(p, w)| (p.display().to_string(), w.clone()))
        .collect();
    let read: Vec<(PathBuf, Result<Recording, String>)> = scan
        .entries
        .par_iter()
        .map(|e| {
            (
                e.path.clone(),
                read_recording(&e.path, Projection::All).map_err(|x| x.to_string()),
            )
        })
        .collect();
    let (mut train, mut hold) = (Vec::new(), Vec::new());
    for (p, r) in read {
        let name = p.display().to_string();
        match r {
            Err(why) => skipped.push((name, why)),
            Ok(r) if r.truth.is_none() => skipped.push((name, "no truth columns (not a calibration run)".into())),
            Ok(r) if vtype.as_ref().is_some_and(|v| *v != r.meta.vehicle_type) => skipped.push((
                name,
                format!("vehicle type `{}` is not the bank's", r.meta.vehicle_type),
            )),
            Ok(r) if holdout > 0.0 && held_out(&run_key(&r), seed, holdout) => hold.push((name, r)),
            Ok(r) => train.push((name, r)),
        }
    }
    if train.is_empty() {
        return Err(RefitError::Invalid(format!(
            "no calibration runs with truth in {}",
            fleet.display()
        )));
    }
    let grams = cell_grams(&lb, &train, backend)?;
    let m0 = &lb.models[0];
    let (ny, nu) = (m0.outputs.len(), m0.model_inputs());
    let params: usize = m0
        .structure
        .designs(ny, nu)
        .iter()
        .map(|d| d.terms.len())
        .max()
        .unwrap_or(1);
    let mut new_models = Vec::new();
    let mut cells = Vec::new();
    for (c, (g, old)) in grams.iter().zip(&lb.models).enumerate() {
        let name = lb.bank.cells[c].model.clone();
        // Too little excitation: fewer than ten rows per parameter.
        if g.rows < 10 * params {
            new_models.push(old.clone());
            cells.push(CellOutcome {
                model: name,
                samples: g.rows,
                verdict: "not enough data (kept)".into(),
                old_d1_rms_mm: None,
                new_d1_rms_mm: None,
            });
            continue;
        }
        let core = solve_designs(
            g,
            &old.structure,
            ny,
            nu,
            old.training.ridge,
            &old.scales.outputs,
            &old.scales.inputs,
        )?;
        let mut m = old.clone();
        m.set_poly(&core.poly);
        m.spectral_radius = core.poly.spectral_radius();
        m.training.samples = core.rows;
        m.training.segments = core.segments;
        m.training.loss = core.loss.clone();
        m.training.condition_number = core.condition.clone();
        m.training.method = core.method.clone();
        m.training.data = train.iter().map(|(n, _)| n.clone()).collect();
        let cell = &lb.bank.cells[c];
        let mine: Vec<(String, Recording)> = hold
            .iter()
            .filter(|(_, r)| {
                let v = r.speed.iter().sum::<f64>() / r.speed.len().max(1) as f64;
                lb.bank.select(r.meta.mass_kg, v) == Some(c) && cell.mass_kg[0] <= r.meta.mass_kg
            })
            .cloned()
            .collect();
        let score = |model: &Model| -> Option<f64> {
            let (rep, _) = validate(model, "", &mine, &ValidateConfig::default(), backend).ok()?;
            Some(rep.channels.values().map(|c| c.d1.rms_mm).sum::<f64>() / rep.channels.len() as f64)
        };
        let (o, n) = if mine.is_empty() {
            (None, None)
        } else {
            (score(old), score(&m))
        };
        let verdict = match (o, n) {
            (Some(o), Some(n)) if n < 0.98 * o => "improved",
            (Some(o), Some(n)) if n > 1.02 * o => "worse (kept the old model)",
            (Some(_), Some(_)) => "unchanged",
            _ => "refitted (no held-out run in this cell)",
        };
        cells.push(CellOutcome {
            model: name,
            samples: g.rows,
            verdict: verdict.into(),
            old_d1_rms_mm: o,
            new_d1_rms_mm: n,
        });
        new_models.push(if verdict.starts_with("worse") { old.clone() } else { m });
    }
    let report = RefitReport {
        used: train.iter().map(|(n, _)| n.clone()).collect(),
        held_out: hold.iter().map(|(n, _)| n.clone()).collect(),
        skipped,
        cells,
    };
    if !dry_run {
        write_folder_atomic(
            out,
            crate::data::outputs::FolderKind::Bank,
            |tmp| -> Result<(), RefitError> {
                for ((cell, m), outcome) in lb.bank.cells.iter().zip(&new_models).zip(&report.cells) {
                    if outcome.verdict.contains("kept") {
                        // Kept models are copied, so the file stays the same bytes.
                        let (from, to) = (bank_dir.join(&cell.model), tmp.join(&cell.model));
                        std::fs::copy(&from, &to).map_err(|e| crate::data::DataError::Io {
                            path: from.clone(),
                            source: e,
                        })?;
                    } else {
                        m.save(&tmp.join(&cell.model))?;
                    }
                }
                let mut json = serde_json::to_value(&lb.bank).map_err(|e| RefitError::Invalid(e.to_string()))?;
                json["provenance"] = serde_json::json!({
                    "refit_from": bank_dir.display().to_string(),
                    "fleet": fleet.display().to_string(),
                    "holdout": holdout,
                    "seed": seed,
                    "report": report,
                });
                let text = serde_json::to_string_pretty(&json).map_err(|e| RefitError::Invalid(e.to_string()))?;
                write_bytes_atomic(&tmp.join("bank.json"), text.as_bytes())?;
                Ok(())
            },
        )?;
    }
    Ok(report)
}
