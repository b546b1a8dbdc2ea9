//! `bank build`: simulate calibration runs across a mass and a speed grid,
//! fit a model at every grid point, measure with singular values how far
//! each model stays within the maintenance standards at its neighbours'
//! conditions, and choose the fewest cells that cover the range (the
//! thesis's Tables 4.4-4.5 procedure, automated).
//!
//! Layer: workflows (see `crate::banks`).

use crate::assess::validate::{validate, ValidateConfig};
use crate::batch::Progress;
use crate::compute::Backend;
use crate::data::outputs::{FolderKind, Inputs};
use crate::data::table::{write_bytes_atomic, write_folder_atomic};
use crate::ident::config::StructureSpec;
use crate::ident::fit::{FitConfig, MIN_SPEED_MPS};
use crate::ident::{fit, thesis_inputs, thesis_outputs, IdentError, InputExpr, Model, Output, TargetBand};
use crate::sim::scenario::{run_config, RunSpec, Scenario};
use crate::sim::simulate;
use crate::uncertainty::bank::{band_rms, d1_bands, select_cells, AxisCell, BandAccuracy, Bank, BankKind};
use crate::uncertainty::report::{analyse, UncertaintyReport};
use crate::uncertainty::thesis_standards_mm;
use crate::vehicle::{preset, swap_sides};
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
    /// `structure = "arx"` (na, nb, nk) or `"fir"` (lead, lag), and `reverse`.
    #[serde(flatten)]
    pub structure: StructureSpec,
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
    /// Fit a set of cells for each of these leading ends (`"A"`, `"B"`):
    /// with end B leading the sensors ride over the trailing bogie. The
    /// cells' ranges come from the first end's study and are shared.
    /// Absent: one set, fitted with end A leading, that serves runs led by
    /// either end.
    #[serde(default)]
    pub leading_ends: Option<Vec<String>>,
}

fn default_rate() -> f64 {
    20.0
}
fn thesis_band() -> [f64; 2] {
    [0.9, 1.85]
}

#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("bank build: {0}")]
    Invalid(String),
    #[error("{}: [bank] {field}: {why}", file.display())]
    Field {
        file: std::path::PathBuf,
        field: &'static str,
        why: String,
    },
    #[error(transparent)]
    Output(#[from] crate::data::outputs::OutputError),
    #[error(transparent)]
    Scenario(#[from] crate::sim::scenario::ScenarioError),
    #[error(transparent)]
    Ident(#[from] crate::ident::IdentError),
    #[error(transparent)]
    Uncertainty(#[from] crate::uncertainty::UncertaintyError),
    #[error(transparent)]
    Bank(#[from] crate::uncertainty::bank::BankError),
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

/// Bounds on the `[bank]` table, all checked before any simulation so that
/// a wrong value costs one line of error, not an hour or an abort.
mod limits {
    /// Points per axis: each is a simulation and a fit.
    pub const GRID_POINTS: usize = 64;
    /// Calibration speeds, m/s (540 km/h is beyond any passenger train).
    pub const SPEED_MPS: f64 = 150.0;
    /// A payload more than the empty car body is outside the suspension
    /// model's range.
    pub const MASS_OVER_EMPTY: f64 = 2.0;
    /// ARX orders na, nb.
    pub const ORDER: usize = 200;
    /// Lags: ARX delay nk and FIR look-ahead/look-back lead, lag.
    pub const LAG: usize = 500;
    /// LPV polynomial orders in speed and in mass.
    pub const LPV_ORDER: usize = 4;
    /// One fit's Gram matrix, bytes: fits run in parallel, several at once.
    pub const GRAM_BYTES: f64 = 1024.0 * 1024.0 * 1024.0;
    /// One calibration run's duration, s.
    pub const RUN_S: f64 = 3.0 * 3600.0;
    /// Rate the calibration runs are simulated at, Hz (the fit rate may not exceed it).
    pub const SIM_RATE_HZ: f64 = 200.0;
    /// Fit grid step on a distance grid, m.
    pub const STEP_M: [f64; 2] = [0.05, 10.0];
    /// Sensor noise, ug/sqrt(Hz) (10 mg/sqrt(Hz) is beyond any accelerometer).
    pub const NOISE_UG_RTHZ: f64 = 1e4;
}

/// Runs start this far into the line and stop this far before its end, m.
const RUN_START_M: f64 = 30.0;
const RUN_END_MARGIN_M: f64 = 50.0;
/// The fit uses each run from this chainage on, m (the start settles).
const FIT_FROM_M: f64 = 150.0;

/// Checks that a grid is non-empty, bounded, finite, inside `lo..=hi`, and
/// sorts it (refusing repeated values: cells need distinct conditions).
fn check_grid(v: &mut [f64], lo: f64, hi: f64, unit: &str, range: &str) -> Result<(), String> {
    if v.is_empty() {
        return Err("is empty: give at least one value".into());
    }
    if v.len() > limits::GRID_POINTS {
        return Err(format!("has {} values: at most {}", v.len(), limits::GRID_POINTS));
    }
    if let Some(x) = v.iter().find(|x| !(x.is_finite() && **x >= lo && **x <= hi)) {
        return Err(format!("{x} {unit} is outside {lo}..={hi} {unit} ({range})"));
    }
    v.sort_by(f64::total_cmp);
    if let Some(w) = v.windows(2).find(|w| w[0] == w[1]) {
        return Err(format!("{} {unit} appears twice", w[0]));
    }
    Ok(())
}

/// What the checks need to know beyond the table itself.
struct SpecContext {
    empty_car_body_kg: f64,
    line_length_m: f64,
}

/// Every field of the `[bank]` table against its bounds, and the sizes they
/// imply (run duration, Gram matrix, samples per parameter); sorts the grids.
/// Returns the field at fault and why.
// Once `FitConfig::check` (branch `guards`) lands, the model spec fields are
// best checked by building the FitConfig here and calling it, keeping only
// the bank-specific bounds below.
fn check_spec(spec: &mut BankSpec, ctx: &SpecContext) -> Result<(), (&'static str, String)> {
    if let Some(ends) = &spec.leading_ends {
        if ends.is_empty() {
            return Err(("leading_ends", "empty: name `A`, `B` or both, or leave it out".into()));
        }
        if let Some(bad) = ends.iter().find(|e| !matches!(e.as_str(), "A" | "B")) {
            return Err(("leading_ends", format!("`{bad}`: `A` or `B`")));
        }
        if ends.len() == 2 && ends[0] == ends[1] {
            return Err(("leading_ends", format!("`{}` twice", ends[0])));
        }
    }
    let empty = ctx.empty_car_body_kg;
    check_grid(
        &mut spec.masses_kg,
        empty,
        limits::MASS_OVER_EMPTY * empty,
        "kg",
        "the empty car body to twice it",
    )
    .map_err(|w| ("masses_kg", w))?;
    check_grid(
        &mut spec.speeds_mps,
        MIN_SPEED_MPS,
        limits::SPEED_MPS,
        "m/s",
        "the fit's lowest speed to 540 km/h",
    )
    .map_err(|w| ("speeds_mps", w))?;
    let (v_lo, v_hi) = (spec.speeds_mps[0], spec.speeds_mps[spec.speeds_mps.len() - 1]);
    if !(spec.length_m.is_finite() && spec.length_m > FIT_FROM_M) {
        return Err((
            "length_m",
            format!(
                "{} m: need more than {FIT_FROM_M} m (the fit starts there)",
                spec.length_m
            ),
        ));
    }
    let room = ctx.line_length_m - RUN_START_M - RUN_END_MARGIN_M;
    if room <= FIT_FROM_M {
        return Err((
            "line",
            format!(
                "line `{}` is {} m long: runs start at {RUN_START_M} m, end {RUN_END_MARGIN_M} m before its end, and are fitted from {FIT_FROM_M} m",
                spec.line, ctx.line_length_m
            ),
        ));
    }
    // a longer run would be cut short without a word: refused instead
    if spec.length_m > room {
        return Err((
            "length_m",
            format!(
                "{} m: line `{}` is {} m long and runs start at {RUN_START_M} m and end {RUN_END_MARGIN_M} m before its end, so at most {room} m",
                spec.length_m, spec.line, ctx.line_length_m
            ),
        ));
    }
    let run_m = spec.length_m;
    if run_m / v_lo > limits::RUN_S {
        return Err((
            "length_m",
            format!(
                "a run of {run_m} m at {v_lo} m/s lasts {:.0} s: at most {} s",
                run_m / v_lo,
                limits::RUN_S
            ),
        ));
    }
    let rate = spec.sample_rate_hz;
    if !(rate.is_finite() && rate > 0.0 && rate <= limits::SIM_RATE_HZ) {
        return Err((
            "sample_rate_hz",
            format!(
                "{rate} Hz: need 0 < rate <= {} Hz (the simulation rate)",
                limits::SIM_RATE_HZ
            ),
        ));
    }
    if let Some(step) = spec.step_m {
        let [lo, hi] = limits::STEP_M;
        if !(step.is_finite() && (lo..=hi).contains(&step)) {
            return Err(("step_m", format!("{step} m is outside {lo}..={hi} m")));
        }
    }
    // The bank's own budget (many fits at once), tighter than a single fit's.
    let orders: &[(&'static str, usize, usize)] = match spec.structure {
        StructureSpec::Arx { na, nb, nk, .. } => &[
            ("na", na, limits::ORDER),
            ("nb", nb, limits::ORDER),
            ("nk", nk, limits::LAG),
        ],
        StructureSpec::Fir { lead, lag, .. } => &[("lead", lead, limits::LAG), ("lag", lag, limits::LAG)],
    };
    for &(field, v, max) in orders {
        if v > max {
            return Err((field, format!("{v} is above {max}")));
        }
    }
    let (field, max_lag, terms_per_input, own_terms) = match spec.structure {
        StructureSpec::Arx { nb: 0, .. } => return Err(("nb", "0: an ARX model needs at least one input term".into())),
        StructureSpec::Arx { na, nb, nk, .. } => ("na/nb/nk", na.max(nk + nb - 1), nb, 3 * na),
        StructureSpec::Fir { lead, lag, .. } => ("lead/lag", lead + lag, lead + lag + 1, 0),
    };
    let lpv_factor = match spec.lpv {
        None => 1,
        Some([ps, pm]) => {
            for (what, p, points) in [("speed", ps, spec.speeds_mps.len()), ("mass", pm, spec.masses_kg.len())] {
                if p > limits::LPV_ORDER {
                    return Err(("lpv", format!("{what} order {p} is above {}", limits::LPV_ORDER)));
                }
                if p >= points {
                    return Err((
                        "lpv",
                        format!(
                            "{what} order {p} needs at least {} grid points, the grid has {points}",
                            p + 1
                        ),
                    ));
                }
            }
            (ps + 1) * (pm + 1)
        }
    };
    // Three outputs and three inputs (the thesis's channels), each input
    // expanded by the LPV basis.
    let channels = 3 + 3 * lpv_factor;
    let dim = ((max_lag + 1) * channels) as f64;
    if dim * dim * 8.0 > limits::GRAM_BYTES {
        return Err((
            if spec.lpv.is_some() { "lpv" } else { field },
            format!(
                "a largest lag of {max_lag} over {channels} channels needs a {dim}x{dim} Gram matrix ({:.1} GiB): at most 1 GiB; lower the orders",
                dim * dim * 8.0 / limits::GRAM_BYTES
            ),
        ));
    }
    // One grid point's run on the fit grid, at the fastest speed (fewest
    // samples), against the parameters each output's fit solves for.
    let grid_step_m = spec.step_m.unwrap_or(v_hi / rate);
    let rows = ((run_m - FIT_FROM_M) / grid_step_m).floor() - max_lag as f64;
    let params = 3 * terms_per_input + own_terms;
    if rows < 2.0 * params as f64 {
        return Err((
            field,
            format!(
                "{params} parameters per output, but a run of {run_m} m at {v_hi} m/s gives {} samples to fit: need at least twice as many; lengthen the runs or lower the orders",
                rows.max(0.0)
            ),
        ));
    }
    // The LPV model pools the runs of every axis point, with each input
    // term expanded by the basis.
    let points = spec.masses_kg.len() + spec.speeds_mps.len() - 1;
    let lpv_params = 3 * terms_per_input * lpv_factor + own_terms;
    if spec.lpv.is_some() && rows * (points as f64) < 2.0 * lpv_params as f64 {
        return Err((
            "lpv",
            format!(
                "{lpv_params} parameters per output, but {points} runs give {} samples to fit: need at least twice as many; lengthen the runs or lower the orders",
                rows.max(0.0) * points as f64
            ),
        ));
    }
    let nyquist = match spec.step_m {
        Some(step) => v_lo / (2.0 * step),
        None => rate / 2.0,
    };
    let [b_lo, b_hi] = spec.band_hz;
    if !(b_lo.is_finite() && b_hi.is_finite() && b_lo > 0.0 && b_lo <= b_hi && b_hi <= nyquist) {
        return Err((
            "band_hz",
            format!("[{b_lo}, {b_hi}] Hz: need 0 < lo <= hi <= {nyquist} Hz (the models' Nyquist frequency)"),
        ));
    }
    if let Some(st) = &spec.standards_mm {
        let want: Vec<&str> = thesis_outputs().iter().map(|o| o.symbol()).collect();
        if let Some(k) = st.keys().find(|k| !want.contains(&k.as_str())) {
            return Err((
                "standards_mm",
                format!("unknown output `{k}` (the outputs are {})", want.join(", ")),
            ));
        }
        if let Some(k) = want.iter().find(|k| !st.contains_key(**k)) {
            return Err(("standards_mm", format!("no standard for `{k}`")));
        }
        if let Some((k, v)) = st.iter().find(|(_, v)| !(v.is_finite() && **v > 0.0)) {
            return Err(("standards_mm", format!("`{k}` = {v} mm: must be a positive number")));
        }
    }
    let noise = spec.noise_ug_rthz;
    if !(noise.is_finite() && (0.0..=limits::NOISE_UG_RTHZ).contains(&noise)) {
        return Err((
            "noise_ug_rthz",
            format!("{noise} is outside 0..={} ug/sqrt(Hz)", limits::NOISE_UG_RTHZ),
        ));
    }
    // What every fit of the build will be asked, refused now rather than
    // after the simulations: the fit's own ranges (`FitConfig::check`).
    let lpv = spec.lpv.map(|[s, m]| (s, m));
    for orders in [None, lpv] {
        fit_config(spec, orders, None)
            .check_ref()
            .map_err(|e| (fit_field(&e), e.to_string()))?;
    }
    Ok(())
}

/// The fit of one grid point (`lpv_orders` None) or of the LPV model, for
/// runs led by `end`. A car led by end B names its sensors in the travel
/// frame (DESIGN.md "Raw run", `sensors`): the vertical pair keeps its
/// names, each still over the rail it names, and the one lateral sensor,
/// on the car's left, is the travel frame's right
/// (`data::REQUIRED_ACC_END_B`). Its models read them so.
fn fit_config(spec: &BankSpec, lpv_orders: Option<(usize, usize)>, end: Option<&str>) -> FitConfig {
    let inputs = match end {
        Some("B") => thesis_inputs()
            .iter()
            .map(|e| {
                let text: Vec<String> = e
                    .text()
                    .split_whitespace()
                    .map(|t| {
                        if t.starts_with("acc_lat_") {
                            swap_sides(t)
                        } else {
                            t.to_string()
                        }
                    })
                    .collect();
                InputExpr::parse(&text.join(" ")).expect("a built-in expression, its lateral mirrored")
            })
            .collect(),
        _ => thesis_inputs(),
    };
    FitConfig {
        from_m: Some(FIT_FROM_M),
        rate_hz: Some(spec.sample_rate_hz),
        step_m: spec.step_m,
        target_band: spec.target_band,
        stabilise: true,
        lpv_orders,
        ..spec.structure.fit_config(inputs, thesis_outputs())
    }
}

/// The `[bank]` key a refusal of [`FitConfig::check`] is about.
fn fit_field(e: &IdentError) -> &'static str {
    match e {
        IdentError::Param { flag, .. } => match flag.as_str() {
            "--na" => "na",
            "--nb" => "nb",
            "--nk" => "nk",
            "--lead" => "lead",
            "--lag" => "lag",
            "--rate" => "sample_rate_hz",
            "--step-m" => "step_m",
            "--lpv-speed-order" | "--lpv-mass-order" => "lpv",
            _ => "structure",
        },
        _ => "structure",
    }
}

/// Grid step the validation errors are resampled to before their spectrum
/// is taken, m: the nightly job's grid, whose profiles the accuracy weights.
const BAND_GRID_M: f64 = 0.25;

/// The fewest metres of validation needed to score bands: 20 periods of the
/// longest D1 wavelength, so each band holds several spectral bins.
const BAND_MIN_M: f64 = 500.0;

/// `model`'s RMS error in each D1 band (`uncertainty::bank::d1_bands`) on
/// recordings with truth, scored from `from_m` on: per recording, the
/// longest stretch with a finite estimate, its error resampled to a
/// uniform grid; the bands' variances averaged over the recordings,
/// weighted by their lengths. Shared by `bank build` and `bank refit`.
pub(crate) fn band_accuracy(
    model: &Model,
    recordings: &[(String, crate::data::Recording)],
    from_m: Option<f64>,
    backend: &dyn Backend,
) -> Result<BandAccuracy, String> {
    let bands = d1_bands();
    let mut var: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut total_m = 0.0;
    for rec in recordings {
        let cfg = ValidateConfig {
            from_m,
            ..Default::default()
        };
        let (_, series) = validate(model, "", std::slice::from_ref(rec), &cfg, backend).map_err(|e| e.to_string())?;
        let mut scored = None;
        for (out, s) in &series {
            let finite = |i: usize| s.estimate[i].is_finite() && s.actual[i].is_finite();
            // the longest run of finite samples (the warm-up and the ends are NaN)
            let (mut best, mut start) = ((0, 0), None);
            for i in 0..=s.x_m.len() {
                match (i < s.x_m.len() && finite(i), start) {
                    (true, None) => start = Some(i),
                    (false, Some(a)) => {
                        if i - a > best.1 - best.0 {
                            best = (a, i);
                        }
                        start = None;
                    }
                    _ => {}
                }
            }
            let (a, b) = best;
            let length = if b > a + 1 { s.x_m[b - 1] - s.x_m[a] } else { 0.0 };
            if length < BAND_MIN_M {
                return Err(format!(
                    "{}: {length:.0} m with a finite estimate, need {BAND_MIN_M} m to score bands",
                    rec.0
                ));
            }
            let x = &s.x_m[a..b];
            let e: Vec<f64> = (a..b).map(|i| s.estimate[i] - s.actual[i]).collect();
            let n = (length / BAND_GRID_M).floor() as usize;
            let grid: Vec<f64> = (0..n)
                .map(|k| crate::data::resample::interp(x, &e, x[0] + k as f64 * BAND_GRID_M))
                .collect();
            let rms = band_rms(&grid, BAND_GRID_M, &bands);
            let acc = var
                .entry(out.symbol().to_string())
                .or_insert_with(|| vec![0.0; bands.len()]);
            for (v, r) in acc.iter_mut().zip(&rms) {
                *v += r * r * length;
            }
            scored = Some(length);
        }
        total_m += scored.unwrap_or(0.0);
    }
    if total_m <= 0.0 {
        return Err("no validation run to score bands on".into());
    }
    Ok(BandAccuracy {
        wavelength_m: bands,
        rms_mm: var
            .into_iter()
            .map(|(o, v)| (o, v.iter().map(|v| (v / total_m).sqrt()).collect()))
            .collect(),
        validated_m: total_m,
    })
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
/// `out` must not be or hold the scenario and must be new, empty or a bank;
/// it and the whole table are checked before any simulation.
pub fn build_bank(
    scenario_path: &Path,
    out: &Path,
    backend: &dyn Backend,
    progress: &dyn Progress,
) -> Result<BuildReport, BuildError> {
    Inputs::new([scenario_path]).check_folder(out, FolderKind::Bank)?;
    let scenario = Scenario::load(scenario_path)?;
    let text = std::fs::read_to_string(scenario_path).map_err(|e| crate::data::DataError::Io {
        path: scenario_path.to_path_buf(),
        source: e,
    })?;
    let mut spec = toml::from_str::<BankFile>(&text)
        .map_err(|e| BuildError::Invalid(format!("{}: [bank] table: {e}", scenario_path.display())))?
        .bank;
    let field = |field: &'static str, why: String| BuildError::Field {
        file: scenario_path.to_path_buf(),
        field,
        why,
    };
    let line = scenario
        .lines
        .iter()
        .find(|l| l.id == spec.line)
        .ok_or_else(|| field("line", format!("`{}` is not a [[line]] of the scenario", spec.line)))?;
    let vehicle = scenario.vehicles.iter().find(|v| v.id == spec.vehicle).ok_or_else(|| {
        field(
            "vehicle",
            format!("`{}` is not a [[vehicle]] of the scenario", spec.vehicle),
        )
    })?;
    let params = preset(&vehicle.preset).map_err(|e| field("vehicle", e.to_string()))?;
    let empty = params.car_body.mass;
    check_spec(
        &mut spec,
        &SpecContext {
            empty_car_body_kg: empty,
            line_length_m: line.length_m,
        },
    )
    .map_err(|(f, why)| field(f, why))?;
    let spec = spec;
    // the number of calibration runs follows from the cell choice: not known yet
    progress.start("calibrating", None);
    let track = scenario.track(line, 0)?;
    let (mi, si) = (spec.masses_kg.len() / 2, spec.speeds_mps.len() / 2);
    // A calibration run at one condition on a given track.
    // the first end's cells are studied, the others fitted in the same ranges
    let ends: Vec<Option<&str>> = match &spec.leading_ends {
        Some(e) => e.iter().map(|e| Some(e.as_str())).collect(),
        None => vec![None],
    };
    let simulate_end = |track: &crate::data::Track,
                        mass: f64,
                        speed: f64,
                        end: Option<&str>|
     -> Result<crate::data::Recording, BuildError> {
        let led = end.map_or(String::new(), |e| format!("-end{e}"));
        let run = RunSpec {
            line: line.id.clone(),
            vehicle: vehicle.id.clone(),
            date: "2000-01-01".into(),
            run_id: Some(format!("cal-{mass:.0}kg-{speed:.1}mps{led}")),
            direction: "up".into(),
            track: None,
            leading_end: end.map(String::from),
            speed_mps: Some(speed),
            speed_points: None,
            start_m: Some(RUN_START_M),
            length_m: Some(spec.length_m),
            sample_rate_hz: 200.0,
            passengers: Some(0),
            extra_mass_kg: mass - empty,
            noise_ug_rthz: spec.noise_ug_rthz,
            odometry_scale_error: 0.0,
            odometry_jitter_m: 0.0,
            seed: spec.seed,
        };
        let cfg = run_config(&scenario, &run, vehicle);
        let rec = simulate(track, &params, &cfg).map_err(|e| BuildError::Invalid(format!("{}: {e}", cfg.run_id)))?;
        progress.note(&cfg.run_id);
        Ok(rec)
    };
    let simulate_at = |track: &crate::data::Track, mass: f64, speed: f64| simulate_end(track, mass, speed, ends[0]);
    let fit_end = |recs: &[(String, crate::data::Recording)],
                   lpv_orders: Option<(usize, usize)>,
                   end: Option<&str>|
     -> Result<Model, BuildError> {
        let fc = fit_config(&spec, lpv_orders, end);
        Ok(fit(recs, &fc, backend)?)
    };
    let fit_recs = |recs: &[(String, crate::data::Recording)], lpv_orders: Option<(usize, usize)>| {
        fit_end(recs, lpv_orders, ends[0])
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
    let standards = match &spec.standards_mm {
        // the names were checked with the spec
        Some(st) => st
            .iter()
            .map(|(k, v)| Ok((Output::parse(k).map_err(|e| BuildError::Invalid(e.to_string()))?, *v)))
            .collect::<Result<_, BuildError>>()?,
        None => thesis_standards_mm(),
    };
    let band = (spec.band_hz[0], spec.band_hz[1]);
    let axis =
        |keys: Vec<(usize, usize)>, grid: &[f64], centre: usize| -> Result<(AxisReport, Vec<AxisCell>), BuildError> {
            let polys: Vec<_> = keys.iter().map(|k| models[k].poly_model()).collect();
            let names: Vec<String> = grid.iter().map(|g| format!("{g}")).collect();
            // ok[a][b]: the model fitted at point a is within standards at point b.
            let mut ok = vec![vec![false; grid.len()]; grid.len()];
            let mut central = None;
            for a in 0..grid.len() {
                let variants: Vec<(&str, &crate::uncertainty::PolyModel)> =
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
    let name = |i: usize, j: usize, end: Option<&str>| match end {
        Some(e) => format!("model_m{i}_s{j}_end{e}.json"),
        None => format!("model_m{i}_s{j}.json"),
    };
    let keys: Vec<(usize, usize)> = mass_cells
        .iter()
        .flat_map(|m| speed_cells.iter().map(move |s| (m.nominal_index, s.nominal_index)))
        .collect();
    // the other ends' models, at each cell's nominal condition
    // (end index, mass index, speed index) of every model, end by end
    let every: Vec<(usize, usize, usize)> = (0..ends.len())
        .flat_map(|e| keys.iter().map(move |&(i, j)| (e, i, j)))
        .collect();
    let other_models: BTreeMap<(usize, usize, usize), Model> = every[keys.len()..]
        .par_iter()
        .map(|&(e, i, j)| {
            let rec = simulate_end(&track, spec.masses_kg[i], spec.speeds_mps[j], ends[e])?;
            Ok(((e, i, j), fit_end(&[(rec.meta.run_id.clone(), rec)], None, ends[e])?))
        })
        .collect::<Result<_, BuildError>>()?;
    let model_of = |e: usize, i: usize, j: usize| -> &Model {
        match e {
            0 => &models[&(i, j)],
            _ => &other_models[&(e, i, j)],
        }
    };
    let mut bank = Bank {
        kind: BankKind::Grid,
        cells: Vec::new(),
    };
    for &end in &ends {
        let mut one = Bank::from_axes(&mass_cells, &speed_cells, |a, b| {
            name(mass_cells[a].nominal_index, speed_cells[b].nominal_index, end)
        });
        for c in one.cells.iter_mut() {
            c.leading_end = end.map(String::from);
        }
        bank.cells.extend(one.cells);
    }
    // Fresh runs over another stretch of track: for the cells' band
    // accuracies and for the LPV comparison.
    let mut other = line.clone();
    other.seed = line.seed.wrapping_add(1000);
    let vtrack = scenario.track(&other, 0)?;
    // Each cell's model scored per D1 band at its own nominal condition
    // and leading end, for the nightly job's fusion of mixed fleets.
    let accuracies: Vec<BandAccuracy> = every
        .par_iter()
        .map(|&(e, i, j)| -> Result<BandAccuracy, BuildError> {
            let rec = simulate_end(&vtrack, spec.masses_kg[i], spec.speeds_mps[j], ends[e])?;
            band_accuracy(
                model_of(e, i, j),
                &[(rec.meta.run_id.clone(), rec)],
                Some(FIT_FROM_M),
                backend,
            )
            .map_err(|why| BuildError::Invalid(format!("band accuracy of {}: {why}", name(i, j, ends[e]))))
        })
        .collect::<Result<_, _>>()?;
    // `from_axes` lists the cells mass-major, as `keys`, one end after the other
    for (cell, acc) in bank.cells.iter_mut().zip(accuracies) {
        cell.band_accuracy = Some(acc);
    }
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
                                from_m: Some(FIT_FROM_M),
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
    write_folder_atomic(out, FolderKind::Bank, |tmp| -> Result<(), BuildError> {
        for &(e, i, j) in &every {
            model_of(e, i, j).save(&tmp.join(name(i, j, ends[e])))?;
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
    })?;
    progress.finish();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `[bank]` table of a shipped scenario with what its checks need.
    fn shipped(name: &str) -> (BankSpec, SpecContext) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("datasets/scenarios")
            .join(name);
        let scenario = Scenario::load(&path).unwrap();
        let spec = toml::from_str::<BankFile>(&std::fs::read_to_string(&path).unwrap())
            .unwrap()
            .bank;
        let line = scenario.lines.iter().find(|l| l.id == spec.line).unwrap();
        let vehicle = scenario.vehicles.iter().find(|v| v.id == spec.vehicle).unwrap();
        let ctx = SpecContext {
            empty_car_body_kg: preset(&vehicle.preset).unwrap().car_body.mass,
            line_length_m: line.length_m,
        };
        (spec, ctx)
    }

    #[test]
    fn shipped_bank_scenarios_pass_the_checks() {
        for name in ["bank.toml", "demo.toml"] {
            let (mut spec, ctx) = shipped(name);
            let grids = (spec.masses_kg.clone(), spec.speeds_mps.clone());
            check_spec(&mut spec, &ctx).unwrap_or_else(|e| panic!("{name}: {e:?}"));
            assert_eq!(
                (spec.masses_kg, spec.speeds_mps),
                grids,
                "{name}: sorted grids stay as given"
            );
        }
    }

    #[test]
    fn a_run_longer_than_the_line_is_refused_not_shortened() {
        let (mut spec, ctx) = shipped("demo.toml");
        let room = ctx.line_length_m - RUN_START_M - RUN_END_MARGIN_M;
        spec.length_m = room;
        assert!(check_spec(&mut spec, &ctx).is_ok(), "a run filling the line");
        spec.length_m = 1e9;
        let (field, why) = check_spec(&mut spec, &ctx).unwrap_err();
        assert_eq!(field, "length_m");
        assert!(
            why.starts_with("1000000000 m: ") && why.contains(&format!("at most {room} m")),
            "{why}"
        );
    }

    #[test]
    fn unsorted_grids_are_sorted() {
        let (mut spec, ctx) = shipped("demo.toml");
        spec.masses_kg = vec![58_000.0, 52_000.0, 61_000.0, 55_000.0];
        spec.speeds_mps = vec![36.0, 20.0, 31.0, 25.0];
        check_spec(&mut spec, &ctx).unwrap();
        assert_eq!(spec.masses_kg, [52_000.0, 55_000.0, 58_000.0, 61_000.0]);
        assert_eq!(spec.speeds_mps, [20.0, 25.0, 31.0, 36.0]);
    }

    #[test]
    fn leading_ends_are_a_or_b_once_each() {
        let (mut spec, ctx) = shipped("demo.toml");
        for (ends, says) in [
            (vec![], "empty"),
            (vec!["C"], "`C`: `A` or `B`"),
            (vec!["B", "B"], "`B` twice"),
        ] {
            spec.leading_ends = Some(ends.iter().map(|e| e.to_string()).collect());
            let (field, why) = check_spec(&mut spec, &ctx).unwrap_err();
            assert_eq!(field, "leading_ends");
            assert!(why.contains(says), "{why}");
        }
        spec.leading_ends = Some(vec!["B".into(), "A".into()]);
        assert!(check_spec(&mut spec, &ctx).is_ok());
    }
}
