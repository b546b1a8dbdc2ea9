//! `bank refit`: every cell of a bank refitted from calibration recordings
//! (runs with truth columns), in one pass over the data: each stretch of each
//! run goes to the cell of its vehicle type, the run's mass and the local
//! speed, and feeds that cell's Gram; then every cell is solved. Held-out
//! runs compare old and new models. A cell's model is replaced only on
//! evidence (the refit is no worse on its held-out runs) or when the caller
//! accepts unvalidated refits; every other cell keeps its old file byte for
//! byte.
//!
//! Layer: workflows (see `crate::banks`).

use crate::assess::validate::{validate, ValidateConfig};
use crate::compute::Backend;
use crate::data::footprint::check_held_together;
use crate::data::outputs::FolderKind;
use crate::data::table::{write_bytes_atomic, write_folder_atomic};
use crate::data::{read_recording, scan_fleet, FleetFilter, Projection, Recording};
use crate::ident::fit::{prepare, solve_designs, GridChannels, MIN_SPEED_MPS};
use crate::ident::Model;
use crate::kernel::gram::{LagSums, SumsScratch};
use crate::kernel::LagGram;
use crate::uncertainty::bank::Bank;
use rayon::prelude::*;
use serde::{Serialize, Serializer};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum RefitError {
    #[error("bank refit: {0}")]
    Invalid(String),
    #[error("bank refit: holdout share {0}: must lie in 0..=0.9 (a share of the runs)")]
    Holdout(f64),
    #[error(transparent)]
    Output(#[from] crate::data::outputs::OutputError),
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
    #[error(transparent)]
    Ident(#[from] crate::ident::IdentError),
    #[error(transparent)]
    Bank(#[from] crate::uncertainty::bank::BankError),
    #[error(transparent)]
    Memory(#[from] crate::data::footprint::MemoryError),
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

/// The largest share of runs that may be held out: the rest must train.
pub const MAX_HOLDOUT: f64 = 0.9;

/// A refitted model must beat the old one by this factor on the held-out
/// runs to count as improved, and loses to it beyond the inverse: between
/// the two the models are comparable.
const SCORE_MARGIN: f64 = 0.02;

/// How a refit runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefitOptions {
    /// Share of runs held out for validation, 0..=[`MAX_HOLDOUT`] (seeded
    /// split by line/date/vehicle/run).
    pub holdout: f64,
    pub seed: u64,
    /// Report only: write nothing.
    pub dry_run: bool,
    /// Replace the model of a cell that has training data but no held-out
    /// run (so the refit cannot be scored); by default such a cell keeps
    /// its old model.
    pub accept_unvalidated: bool,
}

impl Default for RefitOptions {
    /// A fifth of the runs held out, seed 1 (`bank refit`'s defaults).
    fn default() -> Self {
        RefitOptions {
            holdout: 0.2,
            seed: 1,
            dry_run: false,
            accept_unvalidated: false,
        }
    }
}

/// What a cell's refit showed, and so whether its model changes.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Fewer training samples than `needed` (ten per parameter): kept.
    NotEnoughData { needed: usize },
    /// Lower D1 RMS on the held-out runs by more than the margin: replaced.
    Improved,
    /// Within the margin of the old model on the held-out runs: replaced,
    /// since the refit is fitted on the newer data.
    Comparable,
    /// Higher D1 RMS on the held-out runs beyond the margin: kept.
    Worse,
    /// Training data but no held-out run in the cell: kept.
    NoHeldOut,
    /// As `NoHeldOut`, replaced because unvalidated refits were accepted.
    AcceptedUnvalidated,
    /// Held-out runs that could not be scored (the reason): kept.
    NotScored(String),
}

impl Verdict {
    /// Whether the new bank carries the refitted model for this cell.
    pub fn replaces(&self) -> bool {
        matches!(
            self,
            Verdict::Improved | Verdict::Comparable | Verdict::AcceptedUnvalidated
        )
    }

    /// Short machine-readable name (the `verdict` field of the JSON report).
    pub fn token(&self) -> &'static str {
        match self {
            Verdict::NotEnoughData { .. } => "not_enough_data",
            Verdict::Improved => "improved",
            Verdict::Comparable => "comparable",
            Verdict::Worse => "worse",
            Verdict::NoHeldOut => "no_held_out_run",
            Verdict::AcceptedUnvalidated => "accepted_unvalidated",
            Verdict::NotScored(_) => "not_scored",
        }
    }
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let pct = 100.0 * SCORE_MARGIN;
        match self {
            Verdict::NotEnoughData { needed } => write!(f, "not enough data: need {needed} samples (10 per parameter)"),
            Verdict::Improved => write!(f, "improved by more than {pct} % on the held-out runs"),
            Verdict::Comparable => write!(f, "within {pct} % of the old model on the held-out runs"),
            Verdict::Worse => write!(f, "worse by more than {pct} % on the held-out runs"),
            Verdict::NoHeldOut => write!(
                f,
                "no held-out run in this cell: refit not validated (--accept-unvalidated replaces it)"
            ),
            Verdict::AcceptedUnvalidated => write!(f, "no held-out run in this cell: replaced unvalidated, as asked"),
            Verdict::NotScored(why) => write!(f, "held-out runs could not be scored: {why}"),
        }
    }
}

impl Serialize for Verdict {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.token())
    }
}

/// One cell solved and scored: where the refit replaces the old model, the
/// new one and its band accuracy (None when its held-out runs cannot score
/// bands); and the outcome.
struct SolvedCell {
    replacement: Option<(Model, Option<crate::uncertainty::bank::BandAccuracy>)>,
    outcome: CellOutcome,
}

/// What happened to one cell, and on what evidence.
#[derive(Debug, Clone, Serialize)]
pub struct CellOutcome {
    pub model: String,
    /// Training samples that fell in the cell.
    pub samples: usize,
    /// Held-out runs that fell in the cell (scored with both models).
    pub held_out_runs: usize,
    pub verdict: Verdict,
    /// Whether the new bank carries a new model for the cell (else the old
    /// file, byte for byte).
    pub changed: bool,
    /// The verdict in words.
    pub evidence: String,
    /// Mean over outputs of the D1 RMS error on held-out runs, mm.
    pub old_d1_rms_mm: Option<f64>,
    pub new_d1_rms_mm: Option<f64>,
}

impl CellOutcome {
    fn new(
        model: String,
        samples: usize,
        held_out_runs: usize,
        verdict: Verdict,
        scores: Option<(f64, f64)>,
    ) -> CellOutcome {
        CellOutcome {
            model,
            samples,
            held_out_runs,
            changed: verdict.replaces(),
            evidence: verdict.to_string(),
            verdict,
            old_d1_rms_mm: scores.map(|s| s.0),
            new_d1_rms_mm: scores.map(|s| s.1),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct RefitReport {
    pub used: Vec<String>,
    pub held_out: Vec<String>,
    pub skipped: Vec<(String, String)>,
    pub cells: Vec<CellOutcome>,
}

impl RefitReport {
    /// The per-cell table `bank refit` prints: what changed, and why.
    pub fn table(&self) -> String {
        let mut t = format!(
            "{:<24} {:>9} {:>8} {:>10} {:>10}  {:<7}  evidence\n",
            "cell", "samples", "held-out", "old D1 mm", "new D1 mm", "model"
        );
        let f = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
        for c in &self.cells {
            t.push_str(&format!(
                "{:<24} {:>9} {:>8} {:>10} {:>10}  {:<7}  {}\n",
                c.model,
                c.samples,
                c.held_out_runs,
                f(c.old_d1_rms_mm),
                f(c.new_d1_rms_mm),
                if c.changed { "changed" } else { "kept" },
                c.evidence
            ));
        }
        let changed = self.cells.iter().filter(|c| c.changed).count();
        t.push_str(&format!(
            "{changed} of {} cells changed, {} kept\n",
            self.cells.len(),
            self.cells.len() - changed
        ));
        t
    }
}

/// Per-cell Grams of the calibration recordings (standardised by each cell's
/// model scales), formed from [`cell_sums`] on the CPU in f64 whatever the
/// device. Grams add, so refits split across machines merge by sum.
pub fn cell_grams(lb: &LoadedBank, recs: &[(String, Recording)]) -> Result<Vec<LagGram>, RefitError> {
    Ok(cell_sums(lb, recs)?.par_iter().map(LagSums::gram).collect())
}

/// What each cell's Gram is formed from, in one pass over the calibration
/// recordings. Runs go in parallel, each read once ([`run_sums`]), and each
/// cell then merges its runs' sums in run order ([`merge_sums`]), so the
/// bytes do not depend on the thread count.
pub fn cell_sums(lb: &LoadedBank, recs: &[(String, Recording)]) -> Result<Vec<LagSums>, RefitError> {
    let per_run = recs
        .par_iter()
        .map(|(n, r)| run_sums(lb, n, r))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(merge_sums(lb, &per_run))
}

/// One calibration run's part of every cell's sums (None for a cell it
/// never reached): the run prepared, cut into stretches of constant cell,
/// and each stretch added to its cell's [`LagSums`]. Sums add, so runs can
/// be done anywhere (a cluster's executors) and merged later.
pub fn run_sums(lb: &LoadedBank, name: &str, r: &Recording) -> Result<Vec<Option<LagSums>>, RefitError> {
    let m0 = &lb.models[0];
    let (ny, nu) = (m0.outputs.len(), m0.model_inputs());
    let (channels, max_lag) = (ny + nu, m0.structure.max_lag(ny, nu));
    let cells = lb.models.len();
    let g = match &m0.lpv {
        // The LPV inputs are made from the inputs on the grid.
        Some(l) => {
            let mut p = prepare(r, &m0.inputs, &m0.outputs, m0.grid(), m0.target_band, true, name)?;
            p.u = l.expand(&p.u, &p.speed, r.meta.mass_kg);
            GridChannels::on_grid(p)
        }
        None => GridChannels::new(r, &m0.inputs, &m0.outputs, m0.grid(), m0.target_band, name)?,
    };
    // The run's mass is constant, so its mass row is found once;
    // with no blending zone the row gives `Bank::select`'s cell.
    let row = lb.bank.blender(r.meta.mass_kg, 0.0, r.meta.leading_end_or_default());
    let cell: Vec<Option<usize>> = g
        .speed
        .iter()
        .map(|&v| {
            if v >= MIN_SPEED_MPS {
                row.as_ref()?.at(v).map(|b| b[0].0)
            } else {
                None
            }
        })
        .collect();
    let mut sums: Vec<Option<LagSums>> = vec![None; cells];
    let mut scratch: Option<SumsScratch> = None;
    // One stretch at a time, standardised by its cell's scales and read
    // straight from the channels into the sums' transforms.
    let mut k = 0;
    while k < g.len() {
        let (start, here) = (k, cell[k]);
        k += 1;
        while k < g.len() && cell[k] == here {
            k += 1;
        }
        let Some(c) = here else {
            continue;
        };
        if k - start <= max_lag {
            // No scored row: it would add nothing.
            continue;
        }
        let sc = &lb.models[c].scales;
        let scales: Vec<f64> = sc.outputs.iter().chain(&sc.inputs).copied().collect();
        let sums = sums[c].get_or_insert_with(|| LagSums::new(channels, max_lag));
        let scratch = scratch.get_or_insert_with(|| SumsScratch::new(sums));
        let (end, reverse) = (k, m0.reverse);
        // Sample t of the stretch is grid point start + t, or end - 1 - t
        // on time-reversed data.
        sums.add_filled(end - start, scratch, |ch, t0, out| {
            let m = out.len();
            let points = if reverse {
                end - t0 - m..end - t0
            } else {
                start + t0..start + t0 + m
            };
            g.fill(ch, points, reverse, scales[ch], out);
        });
    }
    Ok(sums)
}

/// Every cell's sums over `per_run` (each run's [`run_sums`]), merged in
/// the order given.
pub fn merge_sums(lb: &LoadedBank, per_run: &[Vec<Option<LagSums>>]) -> Vec<LagSums> {
    (0..lb.models.len())
        .into_par_iter()
        .map(|c| merge_cell(lb, per_run.iter().filter_map(|run| run[c].as_ref())))
        .collect()
}

/// One cell's sums: `runs` added to empty sums of the bank's shape, in order.
pub fn merge_cell<'a>(lb: &LoadedBank, runs: impl Iterator<Item = &'a LagSums>) -> LagSums {
    let mut total = empty_sums(lb);
    for s in runs {
        total.merge(s);
    }
    total
}

/// Empty sums of the shape of the bank's models.
pub fn empty_sums(lb: &LoadedBank) -> LagSums {
    let m0 = &lb.models[0];
    let (ny, nu) = (m0.outputs.len(), m0.model_inputs());
    LagSums::new(ny + nu, m0.structure.max_lag(ny, nu))
}

/// What a recording is to a refit.
#[derive(Debug, Clone, PartialEq)]
pub enum RunRole {
    /// Its stretches feed the cells' Grams.
    Train,
    /// Kept back to score old against new models.
    HeldOut,
    /// Not used, and why.
    Skipped(String),
}

/// The role of a recording as read (or the reason it could not be): a
/// calibration run of the bank's vehicle type trains or, by a seeded draw
/// on its identity, is held out.
pub fn run_role(read: Result<&Recording, &str>, vehicle_type: Option<&str>, seed: u64, holdout: f64) -> RunRole {
    match read {
        Err(why) => RunRole::Skipped(why.to_string()),
        Ok(r) if r.truth.is_none() => RunRole::Skipped("no truth columns (not a calibration run)".into()),
        Ok(r) if vehicle_type.is_some_and(|v| v != r.meta.vehicle_type) => {
            RunRole::Skipped(format!("vehicle type `{}` is not the bank's", r.meta.vehicle_type))
        }
        Ok(r) if holdout > 0.0 && held_out(&run_key(r), seed, holdout) => RunRole::HeldOut,
        Ok(_) => RunRole::Train,
    }
}

/// Where a refit's Gram pass runs when not here (`engine::grams`, a
/// cluster's executors): every recording's [`RunRole`] and, over the
/// training runs, each cell's sums merged in the order of `entries`, as
/// [`cell_sums`] gives them here, bit for bit.
pub trait GramMap {
    fn roles_and_sums(
        &self,
        entries: &[crate::data::FleetEntry],
        seed: u64,
        holdout: f64,
    ) -> Result<(Vec<RunRole>, Vec<LagSums>), RefitError>;
}

/// A run's identity across the fleet (run ids repeat across nights).
fn run_key(r: &Recording) -> String {
    let m = &r.meta;
    format!("{}/{}/{}/{}", m.line, m.date, m.vehicle_id, m.run_id)
}

fn no_training_runs(fleet: &Path) -> RefitError {
    RefitError::Invalid(format!("no calibration runs with truth in {}", fleet.display()))
}

/// Seeded split of runs into training and held-out sets.
fn held_out(run_id: &str, seed: u64, share: f64) -> bool {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in run_id.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    (crate::rng::Rng::new(h).uniform()) < share
}

/// Bytes per recording row a local refit holds beside the recordings'
/// columns: the Gram pass's channels on the grid and the held-out runs'
/// estimates. A generous allowance, not yet a measured figure.
const REFIT_BYTES_PER_ROW: f64 = 100.0;

/// Refuses a local refit of `fleet`, which reads every recording at once,
/// when its estimated peak (from the recordings' footers: nothing is read)
/// is over `limit` bytes.
pub fn check_refit_memory(fleet: &Path, limit: u64) -> Result<(), RefitError> {
    let scan = scan_fleet(fleet, &FleetFilter::default())?;
    let paths: Vec<PathBuf> = scan.entries.into_iter().map(|e| e.path).collect();
    check_held_together(&paths, "bank refit", limit, |s| {
        s.read_bytes(Projection::All) + REFIT_BYTES_PER_ROW * s.rows as f64
    })?;
    Ok(())
}

/// Refits `bank_dir` from the calibration runs in `fleet`, writing the new
/// bank to `out` (unless `opts.dry_run`). `out` must not be or hold an input
/// and must be new, empty or a bank; this is checked before any work.
pub fn refit(
    fleet: &Path,
    bank_dir: &Path,
    out: &Path,
    opts: &RefitOptions,
    backend: &dyn Backend,
) -> Result<RefitReport, RefitError> {
    refit_on(fleet, bank_dir, out, opts, backend, None)
}

/// [`refit`] with its Gram pass on `map` (a cluster) when given: the
/// recordings are read there, and only the held-out ones here (to score
/// old against new models). The bank written is the same either way.
pub fn refit_on(
    fleet: &Path,
    bank_dir: &Path,
    out: &Path,
    opts: &RefitOptions,
    backend: &dyn Backend,
    map: Option<&dyn GramMap>,
) -> Result<RefitReport, RefitError> {
    let holdout = opts.holdout;
    if !(0.0..=MAX_HOLDOUT).contains(&holdout) {
        return Err(RefitError::Holdout(holdout));
    }
    if !opts.dry_run {
        crate::data::outputs::Inputs::new([fleet, bank_dir]).check_folder(out, FolderKind::Bank)?;
    }
    let lb = load_bank(bank_dir)?;
    let mut seen = std::collections::BTreeSet::new();
    if let Some(c) = lb.bank.cells.iter().find(|c| !seen.insert(c.model.as_str())) {
        return Err(RefitError::Invalid(format!(
            "{}: several cells share the model file {}; a refit needs one file per cell",
            bank_dir.display(),
            c.model
        )));
    }
    let vtype = lb.models[0].vehicle_type.clone();
    let scan = scan_fleet(fleet, &FleetFilter::default())?;
    let mut skipped: Vec<(String, String)> = scan
        .rejected
        .iter()
        .map(|(p, w)| (p.display().to_string(), w.clone()))
        .collect();
    let read = |e: &crate::data::FleetEntry| read_recording(&e.path, Projection::All).map_err(|x| x.to_string());
    let (mut train, mut hold) = (Vec::new(), Vec::new());
    let sums = match map {
        None => {
            let read: Vec<(PathBuf, Result<Recording, String>)> =
                scan.entries.par_iter().map(|e| (e.path.clone(), read(e))).collect();
            let mut recs = Vec::new();
            for (p, r) in read {
                let name = p.display().to_string();
                match (
                    run_role(r.as_ref().map_err(String::as_str), vtype.as_deref(), opts.seed, holdout),
                    r,
                ) {
                    (RunRole::Skipped(why), _) => skipped.push((name, why)),
                    (RunRole::HeldOut, Ok(r)) => hold.push((name, r)),
                    (RunRole::Train, Ok(r)) => {
                        train.push(name.clone());
                        recs.push((name, r));
                    }
                    (_, Err(why)) => skipped.push((name, why)),
                }
            }
            if train.is_empty() {
                return Err(no_training_runs(fleet));
            }
            cell_sums(&lb, &recs)?
        }
        Some(map) => {
            let (roles, sums) = map.roles_and_sums(&scan.entries, opts.seed, holdout)?;
            let mut held = Vec::new();
            for (e, role) in scan.entries.iter().zip(roles) {
                let name = e.path.display().to_string();
                match role {
                    RunRole::Skipped(why) => skipped.push((name, why)),
                    RunRole::HeldOut => held.push((name, e)),
                    RunRole::Train => train.push(name),
                }
            }
            if train.is_empty() {
                return Err(no_training_runs(fleet));
            }
            // only the held-out runs are read here, to score the models
            let got: Vec<Result<Recording, String>> = held.par_iter().map(|(_, e)| read(e)).collect();
            for ((name, _), r) in held.into_iter().zip(got) {
                hold.push((name, r.map_err(RefitError::Invalid)?));
            }
            sums
        }
    };
    let m0 = &lb.models[0];
    let (ny, nu) = (m0.outputs.len(), m0.model_inputs());
    let params: usize = m0
        .structure
        .designs(ny, nu)
        .iter()
        .map(|d| d.terms.len())
        .max()
        .unwrap_or(1);
    // Too little excitation: fewer than ten rows per parameter.
    let needed = 10 * params;
    // Each held-out run scores the cell of its mass and mean speed, if the
    // cell's masses start at or below the run's: moved there once.
    let held_out: Vec<String> = hold.iter().map(|(n, _)| n.clone()).collect();
    let mut held_by_cell: Vec<Vec<(String, Recording)>> = lb.models.iter().map(|_| Vec::new()).collect();
    for (name, r) in hold {
        let v = r.speed.iter().sum::<f64>() / r.speed.len().max(1) as f64;
        if let Some(c) = lb.bank.select(r.meta.mass_kg, v, r.meta.leading_end_or_default()) {
            if lb.bank.cells[c].mass_kg[0] <= r.meta.mass_kg {
                held_by_cell[c].push((name, r));
            }
        }
    }
    // Cells are solved and scored apart, in parallel; each cell's outcome
    // depends only on its own sums and held-out runs.
    let solved: Vec<Result<SolvedCell, RefitError>> = sums
        .par_iter()
        .zip(&lb.models)
        .zip(&held_by_cell)
        .enumerate()
        .map(|(c, ((sums, old), mine))| {
            let name = lb.bank.cells[c].model.clone();
            if sums.rows() < needed {
                return Ok(SolvedCell {
                    replacement: None,
                    outcome: CellOutcome::new(name, sums.rows(), 0, Verdict::NotEnoughData { needed }, None),
                });
            }
            // Formed only for the cells that are solved.
            let g = sums.gram();
            let core = solve_designs(
                &g,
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
            m.training.data = train.clone();
            let score = |model: &Model| -> Result<f64, String> {
                let (rep, _) =
                    validate(model, "", mine, &ValidateConfig::default(), backend).map_err(|e| e.to_string())?;
                let d1 = rep.channels.values().map(|c| c.d1.rms_mm).sum::<f64>() / rep.channels.len() as f64;
                if d1.is_finite() {
                    Ok(d1)
                } else {
                    Err("the D1 RMS error is not finite".into())
                }
            };
            let (verdict, scores) = if mine.is_empty() {
                let v = if opts.accept_unvalidated {
                    Verdict::AcceptedUnvalidated
                } else {
                    Verdict::NoHeldOut
                };
                (v, None)
            } else {
                match (score(old), score(&m)) {
                    (Ok(o), Ok(n)) if n < (1.0 - SCORE_MARGIN) * o => (Verdict::Improved, Some((o, n))),
                    (Ok(o), Ok(n)) if n > (1.0 + SCORE_MARGIN) * o => (Verdict::Worse, Some((o, n))),
                    (Ok(o), Ok(n)) => (Verdict::Comparable, Some((o, n))),
                    (Err(why), _) => (Verdict::NotScored(format!("old model: {why}")), None),
                    (_, Err(why)) => (Verdict::NotScored(format!("refitted model: {why}")), None),
                }
            };
            // A replaced model's band accuracy is measured again on its
            // held-out runs (the old one described the old model); without
            // them, or where they are too short to score bands, the cell
            // has none.
            let replacement = verdict.replaces().then(|| {
                let acc = super::build::band_accuracy(&m, mine, None, backend).ok();
                (m, acc)
            });
            Ok(SolvedCell {
                replacement,
                outcome: CellOutcome::new(name, g.rows, mine.len(), verdict, scores),
            })
        })
        .collect();
    let (mut new_models, mut band_accuracies, mut cells) = (Vec::new(), Vec::new(), Vec::new());
    // The first cell's error in bank order, whatever order the threads met them in.
    for (c, s) in solved.into_iter().enumerate() {
        let s = s?;
        let (model, acc) = s.replacement.unzip();
        new_models.push(model);
        if let Some(acc) = acc {
            band_accuracies.push((c, acc));
        }
        cells.push(s.outcome);
    }
    let report = RefitReport {
        used: train,
        held_out,
        skipped,
        cells,
    };
    if !opts.dry_run {
        write_folder_atomic(out, FolderKind::Bank, |tmp| -> Result<(), RefitError> {
            for (cell, new) in lb.bank.cells.iter().zip(&new_models) {
                match new {
                    Some(m) => m.save(&tmp.join(&cell.model))?,
                    None => {
                        // Kept models are copied, so the file stays the same bytes.
                        let (from, to) = (bank_dir.join(&cell.model), tmp.join(&cell.model));
                        std::fs::copy(&from, &to).map_err(|e| crate::data::DataError::Io {
                            path: from.clone(),
                            source: e,
                        })?;
                    }
                }
            }
            let mut bank = lb.bank.clone();
            for (c, acc) in &band_accuracies {
                bank.cells[*c].band_accuracy = acc.clone();
            }
            let mut json = serde_json::to_value(&bank).map_err(|e| RefitError::Invalid(e.to_string()))?;
            json["provenance"] = serde_json::json!({
                "refit_from": bank_dir.display().to_string(),
                "fleet": fleet.display().to_string(),
                "holdout": holdout,
                "seed": opts.seed,
                "accept_unvalidated": opts.accept_unvalidated,
                "report": report,
            });
            let text = serde_json::to_string_pretty(&json).map_err(|e| RefitError::Invalid(e.to_string()))?;
            write_bytes_atomic(&tmp.join("bank.json"), text.as_bytes())?;
            Ok(())
        })?;
    }
    Ok(report)
}
