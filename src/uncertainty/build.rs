//! `bank build`: simulate calibration runs across a mass and a speed grid,
//! fit a model at every grid point, measure with singular values how far
//! each model stays within the maintenance standards at its neighbours'
//! conditions, and choose the fewest cells that cover the range (the
//! thesis's Tables 4.4-4.5 procedure, automated).

use super::bank::{select_cells, AxisCell, Bank};
use super::report::{analyse, UncertaintyReport};
use super::thesis_standards_mm;
use crate::assess::validate::{validate, ValidateConfig};
use crate::compute::Backend;
use crate::data::table::{write_bytes_atomic, write_folder_atomic};
use crate::ident::fit::FitConfig;
use crate::ident::{fit, thesis_inputs, thesis_outputs, Model, Structure, TargetBand};
use crate::sim::scenario::{run_config, RunSpec, Scenario};
use crate::sim::simulate;
use crate::vehicle::preset;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The `[bank]` table of a scenario file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankSpec {
    pub line: String,
    pub vehicle: String,
    /// Car-body masses of the grid, kg, increasing (the first may equal the empty car body).
    pub masses_kg: Vec<f64>,
    pub speeds_mps: Vec<f64>,
    /// Calibration run length per grid point, m.
    pub length_m: f64,
    #[serde(default = "default_rate")]
    pub sample_rate_hz: f64,
    /// Fit on a chainage grid with this step, m, instead of in time (`fit --step-m`).
    #[serde(default)]
    pub step_m: Option<f64>,
    /// `arx` (na, nb, nk, reverse) or `fir` (lead, lag).
    pub structure: String,
    #[serde(default = "ten")]
    pub na: usize,
    #[serde(default = "ten")]
    pub nb: usize,
    #[serde(default = "one")]
    pub nk: usize,
    #[serde(default)]
    pub reverse: bool,
    #[serde(default = "forty")]
    pub lead: usize,
    #[serde(default = "forty")]
    pub lag: usize,
    #[serde(default)]
    pub target_band: TargetBand,
    /// Band of interest, Hz (thesis Figures 4.2-4.3: 0.9-1.85 Hz).
    #[serde(default = "thesis_band")]
    pub band_hz: [f64; 2],
    /// Standards per output, mm (default thesis Table 4.1: 4, 7, 5).
    #[serde(default)]
    pub standards_mm: Option<BTreeMap<String, f64>>,
    #[serde(default)]
    pub noise_ug_rthz: f64,
    #[serde(default)]
    pub seed: u64,
    /// Also fit one LPV model with these (speed, mass) polynomial orders and
    /// compare it with the bank.
    #[serde(default)]
    pub lpv: Option<[usize; 2]>,
}

fn default_rate() -> f64 {
    20.0
}
fn ten() -> usize {
    10
}
fn one() -> usize {
    1
}
fn forty() -> usize {
    40
}
fn thesis_band() -> [f64; 2] {
    [0.9, 1.85]
}

#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("bank build: {0}")]
    Invalid(String),
    #[error(transparent)]
    Scenario(#[from] crate::sim::scenario::ScenarioError),
    #[error(transparent)]
    Ident(#[from] crate::ident::IdentError),
    #[error(transparent)]
    Uncertainty(#[from] super::UncertaintyError),
    #[error(transparent)]
    Bank(#[from] super::bank::BankError),
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
}

#[derive(Debug, Deserialize)]
struct BankFile {
    bank: BankSpec,
}

/// What the build found, for the report and the note.
#[derive(Debug, Clone, Serialize)]
pub struct BuildReport {
    pub mass_axis: AxisReport,
    pub speed_axis: AxisReport,
    pub cells: usize,
    /// The LPV model against the bank at every axis condition, when asked for.
    pub lpv: Option<Vec<LpvRow>>,
}

/// Validation D1 RMS (mean over outputs) of the bank and of the LPV model.
#[derive(Debug, Clone, Serialize)]
pub struct LpvRow {
    pub mass_kg: f64,
    pub speed_mps: f64,
    pub bank_d1_rms_mm: f64,
    pub lpv_d1_rms_mm: f64,
}

/// One axis: the deviation table (thesis Tables 4.2/4.3) of the central
/// model against every grid point, and the cells chosen (Tables 4.4/4.5).
#[derive(Debug, Clone, Serialize)]
pub struct AxisReport {
    pub grid: Vec<f64>,
    pub nominal_index: usize,
    pub deviations: UncertaintyReport,
    pub cells: Vec<[f64; 3]>,
    /// False when neighbouring grid points already differ beyond the
    /// standards: then every grid point gets its own cell, with borders at
    /// the midpoints, and a finer grid is needed to meet the standards.
    pub within_standards: bool,
}

/// One cell per grid point, bordered at the midpoints.
fn point_cells(grid: &[f64]) -> Vec<AxisCell> {
    (0..grid.len())
        .map(|i| AxisCell {
            nominal_index: i,
            lo_index: i,
            hi_index: i,
            nominal: grid[i],
            lo: if i == 0 { grid[0] } else { 0.5 * (grid[i - 1] + grid[i]) },
            hi: if i + 1 == grid.len() {
                grid[i]
            } else {
                0.5 * (grid[i] + grid[i + 1])
            },
        })
        .collect()
}

/// Builds the bank described by the scenario's `[bank]` table into `out`.
pub fn build_bank(
    scenario_path: &Path,
    out: &Path,
    backend: &dyn Backend,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<BuildReport, BuildError> {
    let scenario = Scenario::load(scenario_path)?;
    let text = std::fs::read_to_string(scenario_path).map_err(|e| BuildError::Invalid(e.to_string()))?;
    let spec = toml::from_str::<BankFile>(&text)
        .map_err(|e| BuildError::Invalid(format!("{}: [bank] table: {e}", scenario_path.display())))?
        .bank;
    let line = scenario
        .lines
        .iter()
        .find(|l| l.id == spec.line)
        .ok_or_else(|| BuildError::Invalid(format!("[bank] line `{}` is not in the scenario", spec.line)))?;
    let vehicle = scenario
        .vehicles
        .iter()
        .find(|v| v.id == spec.vehicle)
        .ok_or_else(|| BuildError::Invalid(format!("[bank] vehicle `{}` is not in the scenario", spec.vehicle)))?;
    let params = preset(&vehicle.preset).map_err(|e| BuildError::Invalid(e.to_string()))?;
    let empty = params.car_body.mass;
    if spec.masses_kg.iter().any(|m| *m < empty) {
        return Err(BuildError::Invalid(format!(
            "[bank] masses_kg must be at least the empty car body, {empty} kg"
        )));
    }
    let track = scenario.track(line, 0)?;
    let structure = match spec.structure.as_str() {
        "arx" => Structure::arx_scalar(3, 3, spec.na, spec.nb, spec.nk),
        "fir" => Structure::Fir {
            lead: spec.lead,
            lag: spec.lag,
        },
        other => {
            return Err(BuildError::Invalid(format!(
                "[bank] structure `{other}`: use arx or fir"
            )))
        }
    };
    let (mi, si) = (spec.masses_kg.len() / 2, spec.speeds_mps.len() / 2);
    // A calibration run at one condition on a given track.
    let simulate_at =
        |track: &crate::data::Track, mass: f64, speed: f64| -> Result<crate::data::Recording, BuildError> {
            let run = RunSpec {
                line: line.id.clone(),
                vehicle: vehicle.id.clone(),
                date: "2000-01-01".into(),
                run_id: Some(format!("cal-{mass:.0}kg-{speed:.1}mps")),
                direction: "up".into(),
                speed_mps: Some(speed),
                speed_points: None,
                start_m: Some(30.0),
                length_m: Some(spec.length_m.min(line.length_m - 80.0)),
                sample_rate_hz: 200.0,
                passengers: Some(0),
                extra_mass_kg: mass - empty,
                noise_ug_rthz: spec.noise_ug_rthz,
                odometry_scale_error: 0.0,
                odometry_jitter_m: 0.0,
                seed: spec.seed,
            };
            let cfg = run_config(&scenario, &run, vehicle);
            let rec =
                simulate(track, &params, &cfg).map_err(|e| BuildError::Invalid(format!("{}: {e}", cfg.run_id)))?;
            progress(&cfg.run_id);
            Ok(rec)
        };
    let fit_recs =
        |recs: &[(String, crate::data::Recording)], lpv_orders: Option<(usize, usize)>| -> Result<Model, BuildError> {
            let fc = FitConfig {
                structure: structure.clone(),
                inputs: thesis_inputs(),
                outputs: thesis_outputs(),
                reverse: spec.reverse,
                from_m: Some(150.0),
                to_m: None,
                rate_hz: Some(spec.sample_rate_hz),
                step_m: spec.step_m,
                target_band: spec.target_band,
                ridge: 0.0,
                detrend: false,
                stabilise: true,
                lpv_orders,
            };
            Ok(fit(recs, &fc, backend)?)
        };
    // Every grid point that an axis study or a cell needs, fitted once.
    let fit_at = |mass: f64, speed: f64| -> Result<Model, BuildError> {
        let rec = simulate_at(&track, mass, speed)?;
        fit_recs(&[(rec.meta.run_id.clone(), rec)], None)
    };
    let mut points: Vec<(usize, usize)> = (0..spec.masses_kg.len()).map(|i| (i, si)).collect();
    points.extend((0..spec.speeds_mps.len()).map(|j| (mi, j)));
    points.sort();
    points.dedup();
    let fitted: Vec<((usize, usize), Model)> = points
        .par_iter()
        .map(|&(i, j)| fit_at(spec.masses_kg[i], spec.speeds_mps[j]).map(|m| ((i, j), m)))
        .collect::<Result<_, _>>()?;
    let models: BTreeMap<(usize, usize), Model> = fitted.into_iter().collect();
    let standards = spec.standards_mm.clone().unwrap_or_else(thesis_standards_mm);
    let band = (spec.band_hz[0], spec.band_hz[1]);
    let axis =
        |keys: Vec<(usize, usize)>, grid: &[f64], centre: usize| -> Result<(AxisReport, Vec<AxisCell>), BuildError> {
            let polys: Vec<_> = keys.iter().map(|k| models[k].poly_model()).collect();
            let names: Vec<String> = grid.iter().map(|g| format!("{g}")).collect();
            // ok[a][b]: the model fitted at point a is within standards at point b.
            let mut ok = vec![vec![false; grid.len()]; grid.len()];
            let mut central = None;
            for a in 0..grid.len() {
                let variants: Vec<(&str, &super::PolyModel)> =
                    names.iter().map(|n| n.as_str()).zip(polys.iter()).collect();
                let rep = analyse((&names[a], &polys[a]), &variants, band, &standards, 60)?;
                for (b, v) in rep.variants.iter().enumerate() {
                    ok[a][b] = v.within_standards;
                }
                if a == centre {
                    central = Some(rep);
                }
            }
            let (cells, covered) = match select_cells(grid, |a, b| ok[a][b]) {
                Ok(c) => (c, true),
                Err(_) => (point_cells(grid), false),
            };
            Ok((
                AxisReport {
                    grid: grid.to_vec(),
                    nominal_index: centre,
                    deviations: central.expect("centre analysed"),
                    cells: cells.iter().map(|c| [c.lo, c.nominal, c.hi]).collect(),
                    within_standards: covered,
                },
                cells,
            ))
        };
    let (mass_rep, mass_cells) = axis(
        (0..spec.masses_kg.len()).map(|i| (i, si)).collect(),
        &spec.masses_kg,
        mi,
    )?;
    let (speed_rep, speed_cells) = axis(
        (0..spec.speeds_mps.len()).map(|j| (mi, j)).collect(),
        &spec.speeds_mps,
        si,
    )?;
    let cell_points: Vec<(usize, usize)> = mass_cells
        .iter()
        .flat_map(|m| speed_cells.iter().map(move |s| (m.nominal_index, s.nominal_index)))
        .filter(|k| !models.contains_key(k))
        .collect();
    let extra: Vec<((usize, usize), Model)> = cell_points
        .par_iter()
        .map(|&(i, j)| fit_at(spec.masses_kg[i], spec.speeds_mps[j]).map(|m| ((i, j), m)))
        .collect::<Result<_, _>>()?;
    let mut models = models;
    models.extend(extra);
    let name = |i: usize, j: usize| format!("model_m{i}_s{j}.json");
    let bank = Bank::from_axes(&mass_cells, &speed_cells, |a, b| {
        name(mass_cells[a].nominal_index, speed_cells[b].nominal_index)
    });
    bank.validate()?;
    // Beyond the thesis: one LPV model over every axis condition, scored
    // against the bank on fresh runs over another stretch of track.
    let lpv = match spec.lpv {
        None => None,
        Some([ps, pm]) => {
            let recs: Vec<(String, crate::data::Recording)> = points
                .par_iter()
                .map(|&(i, j)| {
                    simulate_at(&track, spec.masses_kg[i], spec.speeds_mps[j]).map(|r| (r.meta.run_id.clone(), r))
                })
                .collect::<Result<_, _>>()?;
            let lpv_model = fit_recs(&recs, Some((ps, pm)))?;
            let mut other = line.clone();
            other.seed = line.seed.wrapping_add(1000);
            let vtrack = scenario.track(&other, 0)?;
            let rows: Vec<LpvRow> = points
                .par_iter()
                .map(|&(i, j)| -> Result<LpvRow, BuildError> {
                    let (m, v) = (spec.masses_kg[i], spec.speeds_mps[j]);
                    let rec = simulate_at(&vtrack, m, v)?;
                    // The cell model the bank selects at this condition.
                    let pick = |cells: &[AxisCell], x: f64| {
                        cells
                            .iter()
                            .rev()
                            .find(|c| c.lo <= x)
                            .map_or(cells[0].nominal_index, |c| c.nominal_index)
                    };
                    let cm = &models[&(pick(&mass_cells, m), pick(&speed_cells, v))];
                    let score = |model: &Model| -> Result<f64, BuildError> {
                        let (rep, _) = validate(
                            model,
                            "",
                            &[("v".into(), rec.clone())],
                            &ValidateConfig {
                                from_m: Some(150.0),
                                ..Default::default()
                            },
                            backend,
                        )
                        .map_err(|e| BuildError::Invalid(e.to_string()))?;
                        Ok(rep.channels.values().map(|c| c.d1.rms_mm).sum::<f64>() / rep.channels.len() as f64)
                    };
                    Ok(LpvRow {
                        mass_kg: m,
                        speed_mps: v,
                        bank_d1_rms_mm: score(cm)?,
                        lpv_d1_rms_mm: score(&lpv_model)?,
                    })
                })
                .collect::<Result<_, _>>()?;
            Some((lpv_model, rows))
        }
    };
    let report = BuildReport {
        mass_axis: mass_rep,
        speed_axis: speed_rep,
        cells: bank.cells.len(),
        lpv: lpv.as_ref().map(|(_, rows)| rows.clone()),
    };
    // Written to a sibling folder, then renamed: a night never sees half a bank.
    write_folder_atomic(
        out,
        crate::data::outputs::FolderKind::Bank,
        |tmp| -> Result<(), BuildError> {
            for m in &mass_cells {
                for s in &speed_cells {
                    let k = (m.nominal_index, s.nominal_index);
                    models[&k].save(&tmp.join(name(k.0, k.1)))?;
                }
            }
            let bank_json = serde_json::to_string_pretty(&bank).map_err(|e| BuildError::Invalid(e.to_string()))?;
            write_bytes_atomic(&tmp.join("bank.json"), bank_json.as_bytes())?;
            if let Some((m, _)) = &lpv {
                // Usable on its own as a one-model bank: `nightly --bank DIR/lpv.json`.
                m.save(&tmp.join("lpv.json"))?;
            }
            let rep_json = serde_json::to_string_pretty(&report).map_err(|e| BuildError::Invalid(e.to_string()))?;
            write_bytes_atomic(&tmp.join("build_report.json"), rep_json.as_bytes())?;
            Ok(())
        },
    )?;
    Ok(report)
}
