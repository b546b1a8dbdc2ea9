//! The nightly network-wide assessment: every run of the fleet for a night
//! is estimated with the model bank, masked where it cannot be estimated,
//! put on a common chainage grid, aligned and fused per line, graded in the
//! manner of EN 13848-6 and searched for isolated defects (EN 13848-5), and
//! compared with earlier nights; see DESIGN.md "nightly".
//!
//! Stages, one file each: [`select`] (bank and blend weights), [`mask`],
//! [`chainage`] (time to track, positioning correction), [`fusion`],
//! [`trend`], [`outputs`] (files of a night), [`report`] (HTML), with
//! [`geo`] for line geometry and [`table`] for text-and-number tables.

pub mod chainage;
pub mod demo;
pub mod fusion;
pub mod geo;
pub mod mask;
pub mod outputs;
pub mod report;
pub mod select;
pub mod table;
pub mod trend;

use crate::assess::defects::{detect_defects, DefectConfig, DefectParameter};
use crate::assess::grading::{grade, GradingConfig, QualityClass};
use crate::assess::metrics::en_band_masked;
use crate::batch::{run_each, Failure};
use crate::compute::Backend;
use crate::data::outputs::{check_component, check_ours, lock_folder, FolderKind, OutputError};
use crate::data::{read_recording, scan_fleet, DataError, FleetEntry, FleetFilter, Projection, Recording, Track};
use crate::ident::Estimate;
use crate::track::bands::Band;
use chainage::{align, d1_profile, to_grid, AlignConfig, Correction, GridProfile};
use fusion::{fuse, Fused, FusionConfig, Sums};
use mask::{MaskCounts, Reason};
use rayon::prelude::*;
use select::{LoadedBank, Weights};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Graded parameters reported per segment (gauge is left out: the thesis
/// channels do not estimate it).
pub const SD_PARAMS: [&str; 4] = ["longitudinal_level", "alignment", "cross_level", "twist"];

/// Said in every summary and report.
pub const GAUGE_NOTE: &str =
    "gauge is not estimated from the thesis channels (I_ll, I_vl, I_e): the graded track takes \
     lat_right = lat_left and vert_right = I_vl - I_e, so gauge and right-rail alignment are not assessed";

#[derive(Debug, thiserror::Error)]
pub enum NightlyError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("bank {path}: {what}")]
    Bank { path: PathBuf, what: String },
    #[error("limits {path}: {what}")]
    Limits { path: PathBuf, what: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("line {line}: {what}")]
    Assess { line: String, what: String },
    #[error(transparent)]
    Output(#[from] OutputError),
    /// At least one night graded nothing. Every night was still written
    /// (its summary says why); `nights` are all the night's briefs, in date
    /// order, those that graded nothing with `nothing_graded` set.
    #[error("{}", nothing_graded_line(.nights))]
    NothingGraded { nights: Vec<NightBrief> },
}

/// `<date>: nothing graded: <why>` for each night that graded nothing, on one line.
fn nothing_graded_line(nights: &[NightBrief]) -> String {
    let parts: Vec<String> = nights
        .iter()
        .filter_map(|n| {
            n.nothing_graded
                .as_ref()
                .map(|why| format!("{}: nothing graded: {why}", n.date))
        })
        .collect();
    parts.join("; ")
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> NightlyError + '_ {
    move |source| NightlyError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The limits file (`--limits FILE.toml`): `[grading]` as
/// `assess::grading::GradingConfig`, `[defects]` as
/// `assess::defects::DefectConfig`; tables left out keep their defaults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    pub grading: GradingConfig,
    pub defects: DefectConfig,
}

impl Limits {
    pub fn load(path: Option<&Path>) -> Result<Limits, NightlyError> {
        let Some(path) = path else {
            return Ok(Limits::default());
        };
        let bad = |what: String| NightlyError::Limits {
            path: path.to_path_buf(),
            what,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let l: Limits = toml::from_str(&text).map_err(|e| bad(e.to_string()))?;
        l.grading.validate().map_err(|e| bad(e.to_string()))?;
        l.defects.validate().map_err(|e| bad(e.to_string()))?;
        Ok(l)
    }
}

/// Tuning of the nightly job (defaults documented per field).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NightlyParams {
    /// Chainage grid step, m.
    pub dx_m: f64,
    /// Speeds below this are not estimated (stops), m/s.
    pub min_speed_mps: f64,
    /// Width of the blending zone at bank speed borders, m/s.
    pub zone_mps: f64,
    /// Time masked either side of an input fault, s.
    pub guard_s: f64,
    /// Clipping: |acc| at or above this fraction of the channel's maximum...
    pub clip_fraction: f64,
    /// ... flat for at least this many samples.
    pub clip_samples: usize,
    /// A reported position step off speed x dt by more than this is a gap, m.
    pub gap_tolerance_m: f64,
    /// Grid points between estimate samples further apart are left empty, m.
    pub max_gap_m: f64,
    pub align: AlignConfig,
    pub fusion: FusionConfig,
    /// Fuse-align rounds.
    pub iterations: usize,
    /// Defects of two nights match when their spans, widened by this, overlap, m.
    pub match_tolerance_m: f64,
    /// A matched defect whose |peak| grew by more than this is growing, mm.
    pub grow_tolerance_mm: f64,
    /// Runs read and estimated together (bounds memory).
    pub batch_runs: usize,
}

impl Default for NightlyParams {
    fn default() -> Self {
        NightlyParams {
            dx_m: 0.25,
            min_speed_mps: 5.0,
            zone_mps: 2.0,
            guard_s: 1.0,
            clip_fraction: 0.98,
            clip_samples: 3,
            gap_tolerance_m: 2.0,
            max_gap_m: 5.0,
            align: AlignConfig::default(),
            fusion: FusionConfig::default(),
            iterations: 4,
            match_tolerance_m: 5.0,
            grow_tolerance_mm: 2.0,
            batch_runs: 32,
        }
    }
}

/// What to assess and where to write it.
#[derive(Debug, Clone)]
pub struct NightlyConfig {
    pub fleet: PathBuf,
    pub bank: PathBuf,
    pub out: PathBuf,
    pub filter: FleetFilter,
    pub limits: Option<PathBuf>,
    pub params: NightlyParams,
    pub quiet: bool,
}

/// One run as estimated: positions and the three channels at the model rate.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// `line/date/vehicle/run_id`.
    pub id: String,
    /// Path relative to the fleet root.
    pub path: String,
    pub line: String,
    pub vehicle: String,
    pub mass_kg: f64,
    pub median_speed_mps: f64,
    pub counts: MaskCounts,
    /// Distance run over the estimated samples, m (each sample counts the
    /// reported distance to the next).
    pub estimated_m: f64,
    /// Distance run over the masked samples, m.
    pub masked_m: f64,
    /// Model file -> mean weight over the estimated samples.
    pub model_share: BTreeMap<String, f64>,
    /// Model file -> samples masked because that model's estimate was not
    /// finite there (warm-up, or a model that diverges).
    pub not_finite: BTreeMap<String, usize>,
    /// Reported chainage (`x_reported`, else `x`) of each sample, m.
    pub pos: Vec<f64>,
    /// I_ll, I_vl, I_e, mm; NaN where masked.
    pub values: Vec<Vec<f64>>,
}

/// One graded segment with its trend.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentRow {
    pub line: String,
    pub start_m: f64,
    pub end_m: f64,
    /// Standard deviation in D1 per SD_PARAMS, mm (twist mm/m).
    pub sd: [f64; 4],
    pub class: [String; 4],
    /// Worst class over SD_PARAMS.
    pub overall: String,
    /// Change since the previous night that graded the segment (NaN if none).
    pub d_sd: [f64; 4],
    /// Least-squares slope over the nights, per day (NaN with one night).
    pub rate: [f64; 4],
    /// Nights with this segment graded, tonight included.
    pub nights: u32,
}

/// One isolated defect as written.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DefectRow {
    pub line: String,
    pub parameter: String,
    pub start_m: f64,
    pub end_m: f64,
    pub peak_m: f64,
    pub peak_mm: f64,
    pub limit_class: String,
    /// Passes whose own profile exceeds the alert limit there.
    pub passes_seen: u32,
    /// Passes covering the defect's peak.
    pub passes: u32,
    pub first_seen: String,
    /// new, growing, persisting (vanished ones are listed in the summary).
    pub status: String,
    pub previous_peak_mm: f64,
}

/// A line's results for the night.
#[derive(Debug, Clone)]
pub struct LineResult {
    pub line: String,
    /// Indices into `Night::runs`, in run order.
    pub runs: Vec<usize>,
    pub corrections: Vec<Correction>,
    /// Per run, per channel RMS residual against the others, mm.
    pub sigmas: Vec<Vec<f64>>,
    pub fused: Fused,
    /// Grid step, m.
    pub dx_m: f64,
    pub speed_kmh: f64,
    pub segments: Vec<SegmentRow>,
    pub defects: Vec<DefectRow>,
    pub notes: Vec<String>,
    /// What of the line's runs was estimated and graded.
    pub coverage: Coverage,
}

/// How much of the work was done, for a line or a night: samples of the
/// runs' estimates and metres, estimated and masked, and the track length
/// covered and graded. A night that graded no metre is not an all-clear.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Coverage {
    /// Runs used.
    pub runs: usize,
    /// Estimate samples of those runs.
    pub samples: usize,
    /// Of those, masked (see `mask::MaskCounts` for the reasons).
    pub masked_samples: usize,
    /// Distance run over estimated samples, summed over the runs, m.
    pub estimated_pass_m: f64,
    /// Distance run over masked samples, summed over the runs, m.
    pub masked_pass_m: f64,
    /// Track length with at least one estimated pass (searched for defects), m.
    pub covered_m: f64,
    /// Track length in graded segments, m.
    pub graded_m: f64,
    pub segments_graded: usize,
}

impl Coverage {
    /// The runs' share: samples and metres.
    fn of_runs<'a>(runs: impl IntoIterator<Item = &'a RunResult>) -> Coverage {
        let mut c = Coverage::default();
        for r in runs {
            c.runs += 1;
            c.samples += r.counts.samples;
            c.masked_samples += r.counts.masked;
            c.estimated_pass_m += r.estimated_m;
            c.masked_pass_m += r.masked_m;
        }
        c
    }

    /// Masked share of the samples, 0..1 (0 without samples).
    pub fn masked_share(&self) -> f64 {
        if self.samples == 0 {
            0.0
        } else {
            self.masked_samples as f64 / self.samples as f64
        }
    }
}

/// One night, assessed.
#[derive(Debug, Clone)]
pub struct Night {
    pub date: String,
    pub runs: Vec<RunResult>,
    pub failed: Vec<Failure>,
    pub lines: Vec<LineResult>,
    pub vanished: Vec<DefectRow>,
    pub previous_night: Option<String>,
    pub notes: Vec<String>,
    /// The night's totals: every run used, the lines' metres.
    pub coverage: Coverage,
    /// Why nothing was graded, when no segment was.
    pub nothing_graded: Option<String>,
}

/// What the command prints per night.
#[derive(Debug, Clone, PartialEq)]
pub struct NightBrief {
    pub date: String,
    pub folder: PathBuf,
    pub runs_used: usize,
    pub runs_failed: usize,
    pub lines: usize,
    pub defects: usize,
    pub failures: Vec<Failure>,
    /// Lines with at least one graded segment.
    pub lines_graded: usize,
    pub coverage: Coverage,
    /// Why nothing was graded, when no segment was (then `run_nightly`
    /// returns [`NightlyError::NothingGraded`]).
    pub nothing_graded: Option<String>,
}

/// Runs the nightly job: one night per date found by the scan, in date
/// order, each written to `out/<date>/` when complete.
///
/// `out` is locked for the whole run (a second run into it fails at once),
/// leftovers of interrupted runs are cleaned up under that lock, and an
/// existing `out/<date>` is replaced only when it is a night of ours
/// (`summary.json`), all checked before any run is estimated. Ids that name
/// output files (the partition's line and date) must be safe path
/// components and real dates; runs whose ids are not are listed as not used.
///
/// A night that graded nothing (no segment: every sample masked, no run
/// usable, no line assessable) is still written, with the reason in its
/// summary, and then the whole call returns [`NightlyError::NothingGraded`]
/// carrying every night's brief: such a night must never read as an
/// all-clear.
pub fn run_nightly(cfg: &NightlyConfig, backend: &dyn Backend) -> Result<Vec<NightBrief>, NightlyError> {
    let bank = LoadedBank::load(&cfg.bank)?;
    let limits = Limits::load(cfg.limits.as_deref())?;
    let scan = scan_fleet(&cfg.fleet, &cfg.filter)?;
    let mut notes = Vec::new();
    let geometry = match geo::load_lines(&cfg.fleet) {
        Ok(g) => g,
        Err(e) => {
            notes.push(format!("line geometry not used: {e}"));
            None
        }
    };
    let mut layout_failures: Vec<Failure> = scan
        .rejected
        .iter()
        .map(|(p, why)| Failure {
            path: rel_path(&cfg.fleet, p).into(),
            reason: why.clone(),
        })
        .collect();
    let mut by_date: BTreeMap<String, Vec<FleetEntry>> = BTreeMap::new();
    let mut id_failures: BTreeMap<String, Vec<Failure>> = BTreeMap::new();
    for e in scan.entries {
        let fail = |reason: String| Failure {
            path: rel_path(&cfg.fleet, &e.path).into(),
            reason,
        };
        // the date names the night's folder, the line its estimate file
        if !crate::sim::scenario::is_calendar_date(&e.date) {
            layout_failures.push(fail(format!("date `{}` is not a calendar date", e.date)));
        } else if let Err(why) = check_component(&e.line) {
            let f = fail(format!("line {why}: it cannot name an output file"));
            id_failures.entry(e.date.clone()).or_default().push(f);
        } else {
            by_date.entry(e.date.clone()).or_default().push(e);
        }
    }
    for date in id_failures.keys() {
        by_date.entry(date.clone()).or_default();
    }
    let lock = lock_folder(&cfg.out)?;
    outputs::recover_interrupted(&cfg.out, &lock)?;
    for date in by_date.keys() {
        check_ours(&cfg.out.join(date), FolderKind::Night)?;
    }
    let mut briefs = Vec::new();
    for (date, entries) in by_date {
        let mut night = assess_night(cfg, &bank, &limits, &date, &entries, backend);
        night.failed.extend(layout_failures.iter().cloned());
        night.failed.extend(id_failures.remove(&date).unwrap_or_default());
        night.failed.sort_by(|a, b| a.path.cmp(&b.path));
        night.notes.extend(notes.iter().cloned());
        night.nothing_graded = nothing_graded(&night, &limits);
        let folder = outputs::write_night(&cfg.out, &night, &limits, geometry.as_ref(), &lock)?;
        briefs.push(NightBrief {
            date: date.clone(),
            folder,
            runs_used: night.runs.len(),
            runs_failed: night.failed.len(),
            lines: night.lines.len(),
            defects: night.lines.iter().map(|l| l.defects.len()).sum(),
            failures: night.failed.clone(),
            lines_graded: night.lines.iter().filter(|l| l.coverage.segments_graded > 0).count(),
            coverage: night.coverage,
            nothing_graded: night.nothing_graded.clone(),
        });
    }
    if briefs.iter().any(|b| b.nothing_graded.is_some()) {
        return Err(NightlyError::NothingGraded { nights: briefs });
    }
    Ok(briefs)
}

/// Why a night graded nothing, or None when some segment was graded. The
/// reason says what happened to the work: no usable run, every sample
/// masked (with the reasons and the models that gave no finite estimate),
/// or estimated stretches too short to grade.
pub fn nothing_graded(night: &Night, limits: &Limits) -> Option<String> {
    if night.coverage.graded_m > 0.0 {
        return None;
    }
    let c = &night.coverage;
    if night.runs.is_empty() {
        let first = night
            .failed
            .first()
            .map(|f| format!(" (first: {}: {})", f.path.display(), f.reason))
            .unwrap_or_default();
        return Some(format!("none of the {} files could be used{first}", night.failed.len()));
    }
    if c.masked_samples == c.samples {
        let mut total = MaskCounts::default();
        let mut models: BTreeMap<&str, usize> = BTreeMap::new();
        for r in &night.runs {
            let k = &r.counts;
            total.saturated += k.saturated;
            total.gap += k.gap;
            total.low_speed += k.low_speed;
            total.outside_bank += k.outside_bank;
            total.warm_up += k.warm_up;
            for (m, n) in &r.not_finite {
                *models.entry(m.as_str()).or_default() += n;
            }
        }
        let mut why: Vec<String> = [
            (total.warm_up, "without a finite estimate"),
            (total.low_speed, "below the speed floor"),
            (total.outside_bank, "outside the bank's speeds"),
            (total.gap, "around positioning gaps"),
            (total.saturated, "around clipped sensors"),
        ]
        .iter()
        .filter(|(n, _)| *n > 0)
        .map(|(n, what)| format!("{n} of {} samples {what}", c.samples))
        .collect();
        why.extend(
            models
                .iter()
                .map(|(m, n)| format!("model {m}: no finite estimate on {n} samples")),
        );
        return Some(format!(
            "all {} runs were masked ({})",
            night.runs.len(),
            why.join(", ")
        ));
    }
    if night.lines.is_empty() {
        let first = night.notes.first().map(|n| format!(" ({n})")).unwrap_or_default();
        return Some(format!("no line could be assessed{first}"));
    }
    Some(format!(
        "{:.0} m of track estimated, in stretches too short or too sparse to grade a {} m segment \
         ({:.0} % of its samples needed); {:.0} % of the samples masked",
        c.covered_m,
        limits.grading.segment_m,
        100.0 * limits.grading.min_fill,
        100.0 * c.masked_share()
    ))
}

/// Wall-clock throughput of one nightly job (a benchmark helper: timing
/// lives here, never in the outputs).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Throughput {
    pub nights: usize,
    pub runs: usize,
    pub seconds: f64,
    pub runs_per_s: f64,
}

/// Runs the nightly job once and measures it.
pub fn nightly_throughput(cfg: &NightlyConfig, backend: &dyn Backend) -> Result<Throughput, NightlyError> {
    let t0 = std::time::Instant::now();
    let briefs = run_nightly(cfg, backend)?;
    let seconds = t0.elapsed().as_secs_f64();
    let runs: usize = briefs.iter().map(|b| b.runs_used).sum();
    Ok(Throughput {
        nights: briefs.len(),
        runs,
        seconds,
        runs_per_s: if seconds > 0.0 { runs as f64 / seconds } else { f64::NAN },
    })
}

fn rel_path(root: &Path, p: &Path) -> String {
    p.strip_prefix(root).unwrap_or(p).display().to_string()
}

/// Estimates, fuses, grades and trends one night.
pub fn assess_night(
    cfg: &NightlyConfig,
    bank: &LoadedBank,
    limits: &Limits,
    date: &str,
    entries: &[FleetEntry],
    backend: &dyn Backend,
) -> Night {
    let p = &cfg.params;
    let mut runs = Vec::new();
    let mut failed = Vec::new();
    for chunk in entries.chunks(p.batch_runs.max(1)) {
        let (ok, bad) = estimate_chunk(&cfg.fleet, chunk, bank, p, backend, cfg.quiet);
        runs.extend(ok);
        failed.extend(bad);
    }
    let mut by_line: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, r) in runs.iter().enumerate() {
        by_line.entry(r.line.clone()).or_default().push(i);
    }
    let (past, mut notes) = trend::past_nights(&cfg.out, date);
    let today = trend::days_from_civil(date).unwrap_or(0);
    let mut lines = Vec::new();
    for (line, idx) in by_line {
        let members: Vec<&RunResult> = idx.iter().map(|&i| &runs[i]).collect();
        match assess_line(&line, &members, p, limits) {
            Ok(mut lr) => {
                lr.runs = idx;
                trend::segment_trends(&mut lr.segments, &past, today);
                lines.push(lr);
            }
            Err(e) => notes.push(e.to_string()),
        }
    }
    let previous = past.last();
    let mut all: Vec<DefectRow> = lines.iter().flat_map(|l| l.defects.clone()).collect();
    let covered = |line: &str, s: f64, e: f64| {
        lines.iter().any(|l| {
            l.line == line && {
                let f = &l.fused;
                let at = |x: f64| {
                    let i = (x / p.dx_m).round() as i64 - f.k0;
                    i >= 0 && (i as usize) < f.passes.len() && f.passes[i as usize] > 0
                };
                at(s) && at(e)
            }
        })
    };
    let vanished = trend::match_defects(
        &mut all,
        previous,
        date,
        p.match_tolerance_m,
        p.grow_tolerance_mm,
        covered,
    );
    let mut it = all.into_iter();
    for l in lines.iter_mut() {
        for d in l.defects.iter_mut() {
            if let Some(m) = it.next() {
                *d = m;
            }
        }
    }
    let mut coverage = Coverage::of_runs(&runs);
    for l in &lines {
        coverage.covered_m += l.coverage.covered_m;
        coverage.graded_m += l.coverage.graded_m;
        coverage.segments_graded += l.coverage.segments_graded;
    }
    Night {
        date: date.to_string(),
        runs,
        failed,
        lines,
        vanished,
        previous_night: previous.map(|n| n.date.clone()),
        notes,
        coverage,
        nothing_graded: None,
    }
}

/// What is known of a run before estimation.
struct Prep {
    entry: FleetEntry,
    rec: Recording,
    /// Per recording sample: input faults (dilated).
    fault: Vec<Option<Reason>>,
    /// Bank cells any sample may need.
    needed: BTreeSet<usize>,
}

/// Reads a chunk of runs in parallel, masks input faults, estimates with
/// every model any run needs (one batch per model), blends.
fn estimate_chunk(
    root: &Path,
    chunk: &[FleetEntry],
    bank: &LoadedBank,
    p: &NightlyParams,
    backend: &dyn Backend,
    quiet: bool,
) -> (Vec<RunResult>, Vec<Failure>) {
    let paths: Vec<PathBuf> = chunk.iter().map(|e| e.path.clone()).collect();
    let (ok, bad) = run_each(&paths, "reading", quiet, |path| {
        read_recording(path, Projection::NoTruth)
    });
    let mut failed: Vec<Failure> = bad
        .into_iter()
        .map(|f| Failure {
            path: rel_path(root, &f.path).into(),
            reason: f.reason,
        })
        .collect();
    let by_path: BTreeMap<&Path, &FleetEntry> = chunk.iter().map(|e| (e.path.as_path(), e)).collect();
    let preps: Vec<Result<Prep, Failure>> = ok
        .into_par_iter()
        .map(|(path, rec)| {
            let entry = by_path
                .get(path.as_path())
                .map(|e| (*e).clone())
                .ok_or_else(|| Failure {
                    path: rel_path(root, &path).into(),
                    reason: "not in the scan".into(),
                })?;
            prepare_run(entry, rec, bank, p).map_err(|reason| Failure {
                path: rel_path(root, &path).into(),
                reason,
            })
        })
        .collect();
    let mut good = Vec::new();
    for r in preps {
        match r {
            Ok(pr) => good.push(pr),
            Err(f) => failed.push(f),
        }
    }
    // one batch per model over the runs that need it
    let mut est: Vec<BTreeMap<usize, Estimate>> = good.iter().map(|_| BTreeMap::new()).collect();
    let mut est_fail: Vec<Option<String>> = vec![None; good.len()];
    for (m, (name, model, _)) in bank.models.iter().enumerate() {
        let users: Vec<usize> = (0..good.len()).filter(|&i| good[i].needed.contains(&m)).collect();
        if users.is_empty() {
            continue;
        }
        let items: Vec<(&str, &Recording)> = users
            .iter()
            .map(|&i| (good[i].entry.run_id.as_str(), &good[i].rec))
            .collect();
        for (i, r) in users.iter().zip(model.estimate_batch(&items, backend)) {
            match r {
                Ok(e) => {
                    est[*i].insert(m, e);
                }
                Err(e) => est_fail[*i] = Some(format!("model {name}: {e}")),
            }
        }
    }
    let mut runs = Vec::new();
    for ((pr, e), why) in good.into_iter().zip(est).zip(est_fail) {
        let path = rel_path(root, &pr.entry.path);
        if let Some(reason) = why {
            failed.push(Failure {
                path: path.into(),
                reason,
            });
            continue;
        }
        match combine(pr, &e, bank, p, path.clone()) {
            Ok(r) => runs.push(r),
            Err(reason) => failed.push(Failure {
                path: path.into(),
                reason,
            }),
        }
    }
    runs.sort_by(|a, b| a.id.cmp(&b.id));
    (runs, failed)
}

fn prepare_run(entry: FleetEntry, rec: Recording, bank: &LoadedBank, p: &NightlyParams) -> Result<Prep, String> {
    let mass = rec.meta.mass_kg;
    if !bank.serves_mass(mass) {
        return Err(format!("mass {mass} kg is outside every cell of the bank"));
    }
    if rec.len() < 2 {
        return Err("fewer than two samples".into());
    }
    let fs = rec.meta.sample_rate_hz;
    let guard = (p.guard_s * fs).round() as usize;
    // input channels the bank's models read
    let mut cols: BTreeSet<&str> = BTreeSet::new();
    for (_, m, _) in &bank.models {
        for e in &m.inputs {
            cols.extend(e.columns());
        }
    }
    let mut sat = vec![false; rec.len()];
    for c in cols {
        if let Some(a) = rec.channel(c) {
            for (s, m) in sat.iter_mut().zip(mask::clipped(a, p.clip_fraction, p.clip_samples)) {
                *s |= m;
            }
        }
    }
    let sat = mask::dilate(&sat, guard);
    let pos = rec.x_reported.as_deref().unwrap_or(&rec.x);
    let gap = mask::dilate(
        &mask::position_jumps(pos, &rec.speed, 1.0 / fs, p.gap_tolerance_m),
        guard,
    );
    let fault = sat
        .iter()
        .zip(&gap)
        .map(|(s, g)| {
            if *s {
                Some(Reason::Saturated)
            } else if *g {
                Some(Reason::Gap)
            } else {
                None
            }
        })
        .collect();
    let mut needed = BTreeSet::new();
    for w in bank.weights(mass, &rec.speed, p.zone_mps).into_iter().flatten() {
        needed.extend(w.into_iter().filter(|(_, x)| *x > 0.0).map(|(c, _)| c));
    }
    if needed.is_empty() {
        return Err(format!(
            "no sample within the bank's speeds (run at {:.1}..{:.1} m/s)",
            rec.speed.iter().copied().fold(f64::INFINITY, f64::min),
            rec.speed.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        ));
    }
    Ok(Prep {
        entry,
        rec,
        fault,
        needed,
    })
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

// one index walks the estimates of several models and the recording at once
#[allow(clippy::needless_range_loop)]
/// Blends the models' estimates sample by sample and applies the masks.
fn combine(
    pr: Prep,
    est: &BTreeMap<usize, Estimate>,
    bank: &LoadedBank,
    p: &NightlyParams,
    path: String,
) -> Result<RunResult, String> {
    let first = est.values().next().ok_or("no estimate")?;
    let n = first.t.len();
    if est.values().any(|e| e.t.len() != n) {
        return Err("the bank's models gave estimates of different lengths".into());
    }
    let mass = pr.rec.meta.mass_kg;
    let fs = pr.rec.meta.sample_rate_hz;
    let t0 = pr.rec.t[0];
    let floor = p.min_speed_mps.max(bank.lowest_speed(mass).unwrap_or(0.0));
    let mut counts = MaskCounts {
        samples: n,
        ..Default::default()
    };
    let mut values = vec![vec![f64::NAN; n]; 3];
    let mut share: BTreeMap<usize, f64> = BTreeMap::new();
    let mut not_finite: BTreeMap<usize, usize> = BTreeMap::new();
    let mut used = 0usize;
    for k in 0..n {
        let i = (((first.t[k] - t0) * fs).round().max(0.0) as usize).min(pr.rec.len() - 1);
        let v = first.speed[k];
        let w: Weights = bank.bank.blend(mass, v, p.zone_mps);
        let reason = match (pr.fault[i], &w) {
            (Some(r), _) => Some(r),
            _ if v < floor => Some(Reason::LowSpeed),
            (None, None) => Some(Reason::OutsideBank),
            _ => None,
        };
        match reason {
            Some(Reason::Saturated) => counts.saturated += 1,
            Some(Reason::Gap) => counts.gap += 1,
            Some(Reason::LowSpeed) => counts.low_speed += 1,
            Some(Reason::OutsideBank) => counts.outside_bank += 1,
            None => {}
        }
        if reason.is_some() {
            counts.masked += 1;
            continue;
        }
        let w = w.unwrap_or_default();
        let mut acc = [0.0f64; 3];
        let mut ok = true;
        let mut finite = true;
        for (cell, wt) in &w {
            if *wt <= 0.0 {
                continue;
            }
            let (Some(e), Some((_, _, idx))) = (est.get(cell), bank.models.get(*cell)) else {
                ok = false;
                break;
            };
            let v = [0, 1, 2].map(|c| e.values[idx[c]][k]);
            if v.iter().any(|x| !x.is_finite()) {
                *not_finite.entry(*cell).or_default() += 1;
                finite = false;
            }
            for c in 0..3 {
                acc[c] += wt * v[c];
            }
        }
        if !ok {
            counts.outside_bank += 1;
            counts.masked += 1;
            continue;
        }
        if !finite || acc.iter().any(|a| !a.is_finite()) {
            counts.warm_up += 1;
            counts.masked += 1;
            continue;
        }
        for c in 0..3 {
            values[c][k] = acc[c];
        }
        for (cell, wt) in &w {
            *share.entry(*cell).or_default() += wt;
        }
        used += 1;
    }
    let mut speeds: Vec<f64> = first.speed.iter().copied().filter(|v| *v >= floor).collect();
    let median_speed_mps = median(&mut speeds);
    let pos = first.x_reported.clone().unwrap_or_else(|| first.x.clone());
    // each sample counts the reported distance to the next one
    let (mut estimated_m, mut masked_m) = (0.0, 0.0);
    for k in 0..n.saturating_sub(1).min(pos.len().saturating_sub(1)) {
        let d = (pos[k + 1] - pos[k]).abs();
        if !d.is_finite() {
            continue;
        }
        if values[0][k].is_finite() {
            estimated_m += d;
        } else {
            masked_m += d;
        }
    }
    let e = &pr.entry;
    let name = |c: usize| bank.models[c].0.clone();
    Ok(RunResult {
        id: format!("{}/{}/{}/{}", e.line, e.date, e.vehicle, e.run_id),
        path,
        line: e.line.clone(),
        vehicle: e.vehicle.clone(),
        mass_kg: mass,
        median_speed_mps,
        counts,
        estimated_m,
        masked_m,
        model_share: share
            .into_iter()
            .map(|(c, s)| (name(c), s / used.max(1) as f64))
            .collect(),
        not_finite: not_finite.into_iter().map(|(c, k)| (name(c), k)).collect(),
        pos,
        values,
    })
}

/// Aligns, fuses, grades and lists the defects of one line.
pub fn assess_line(
    line: &str,
    runs: &[&RunResult],
    p: &NightlyParams,
    limits: &Limits,
) -> Result<LineResult, NightlyError> {
    let dx = p.dx_m;
    let (lo, hi) = runs
        .iter()
        .flat_map(|r| r.pos.iter())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)));
    if !(lo.is_finite() && hi.is_finite()) {
        return Err(NightlyError::Assess {
            line: line.into(),
            what: "no positions".into(),
        });
    }
    let pivot = (0.5 * (lo + hi) / dx).round() * dx;
    let (corrections, profiles) = align_runs(runs, p, pivot);
    let refs: Vec<&GridProfile> = profiles.iter().collect();
    let (fused, sigmas) = fuse(&refs, &p.fusion);
    let mut speeds: Vec<f64> = runs
        .iter()
        .map(|r| r.median_speed_mps)
        .filter(|v| v.is_finite())
        .collect();
    let speed_kmh = 3.6 * median(&mut speeds);
    let mut notes = Vec::new();
    let track = line_track(&fused, dx, limits.grading.segment_m);
    let grades = grade(&track, &limits.grading).map_err(|e| NightlyError::Assess {
        line: line.into(),
        what: e.to_string(),
    })?;
    let segments = grades
        .iter()
        .map(|g| {
            let sd = [g.sd.longitudinal_level, g.sd.alignment, g.sd.cross_level, g.sd.twist];
            let cl = [
                g.class.longitudinal_level,
                g.class.alignment,
                g.class.cross_level,
                g.class.twist,
            ];
            let overall = cl.iter().copied().max().unwrap_or(QualityClass::E);
            SegmentRow {
                line: line.into(),
                start_m: g.start_m,
                end_m: g.end_m,
                sd,
                class: cl.map(|c| format!("{c:?}")),
                overall: format!("{overall:?}"),
                d_sd: [f64::NAN; 4],
                rate: [f64::NAN; 4],
                nights: 1,
            }
        })
        .collect();
    let defects = match detect_defects(&track, speed_kmh, &limits.defects) {
        Ok(d) => {
            let al = limits.defects.limits_for(speed_kmh).ok();
            d.into_iter()
                .filter(|d| d.parameter != DefectParameter::AlignmentRight)
                .map(|d| {
                    let limit = al.map_or(f64::INFINITY, |l| match d.parameter {
                        DefectParameter::AlignmentLeft | DefectParameter::AlignmentRight => l.alignment.al_mm,
                        _ => l.longitudinal_level.al_mm,
                    });
                    let (seen, covering) =
                        passes_seeing(&profiles, d.parameter, d.start_m, d.end_m, d.peak_m, limit, dx);
                    DefectRow {
                        line: line.into(),
                        parameter: parameter_name(d.parameter).into(),
                        start_m: d.start_m,
                        end_m: d.end_m,
                        peak_m: d.peak_m,
                        peak_mm: d.peak_mm,
                        limit_class: serde_json::to_value(d.limit_class)
                            .ok()
                            .and_then(|v| v.as_str().map(String::from))
                            .unwrap_or_default(),
                        passes_seen: seen,
                        passes: covering,
                        first_seen: String::new(),
                        status: String::new(),
                        previous_peak_mm: f64::NAN,
                    }
                })
                .collect()
        }
        Err(e) => {
            notes.push(format!("line {line}: defects not assessed: {e}"));
            Vec::new()
        }
    };
    let mut coverage = Coverage::of_runs(runs.iter().copied());
    coverage.covered_m = fused.passes.iter().filter(|p| **p > 0).count() as f64 * dx;
    coverage.graded_m = grades.iter().map(|g| g.end_m - g.start_m).sum();
    coverage.segments_graded = grades.len();
    Ok(LineResult {
        line: line.into(),
        runs: Vec::new(),
        corrections,
        sigmas,
        fused,
        dx_m: dx,
        speed_kmh,
        segments,
        defects,
        notes,
        coverage,
    })
}

pub fn parameter_name(p: DefectParameter) -> &'static str {
    match p {
        DefectParameter::LongitudinalLevelLeft => "longitudinal_level_left",
        DefectParameter::LongitudinalLevelRight => "longitudinal_level_right",
        DefectParameter::AlignmentLeft => "alignment_left",
        DefectParameter::AlignmentRight => "alignment_right",
    }
}

/// The graded track of a fused profile (DESIGN.md definitions): vert_left =
/// I_vl, vert_right = I_vl - I_e, both lateral rails I_ll. The grid is
/// padded with NaN in front to a multiple of `segment_m`, so that segments
/// keep the same borders from night to night.
pub fn line_track(f: &Fused, dx: f64, segment_m: f64) -> Track {
    let x0 = f.k0 as f64 * dx;
    let start = (x0 / segment_m).floor() * segment_m;
    let pad = ((x0 - start) / dx).round().max(0.0) as usize;
    let padded = |v: Vec<f64>| -> Vec<f64> { std::iter::repeat_n(f64::NAN, pad).chain(v).collect() };
    let ll = f.values[0].clone();
    let vl = f.values[1].clone();
    let vr: Vec<f64> = f.values[1].iter().zip(&f.values[2]).map(|(v, e)| v - e).collect();
    Track {
        x0: start,
        dx,
        lat_left: padded(ll.clone()),
        lat_right: padded(ll),
        vert_left: padded(vl),
        vert_right: padded(vr),
        meta: BTreeMap::new(),
    }
}

/// How many passes show the defect on their own (their D1 signal exceeds
/// `limit` within the span, widened by 1 m), and how many cover its peak.
fn passes_seeing(
    profiles: &[GridProfile],
    param: DefectParameter,
    start: f64,
    end: f64,
    peak: f64,
    limit: f64,
    dx: f64,
) -> (u32, u32) {
    let (mut seen, mut covering) = (0u32, 0u32);
    for pr in profiles {
        let k_peak = (peak / dx).round() as i64;
        if !pr.at(0, k_peak).is_finite() {
            continue;
        }
        covering += 1;
        let signal: Vec<f64> = match param {
            DefectParameter::LongitudinalLevelLeft => pr.values[1].clone(),
            DefectParameter::LongitudinalLevelRight => {
                pr.values[1].iter().zip(&pr.values[2]).map(|(v, e)| v - e).collect()
            }
            _ => pr.values[0].clone(),
        };
        let d1 = en_band_masked(&signal, dx, Band::D1);
        let k_lo = ((start - 1.0) / dx).floor() as i64 - pr.k0;
        let k_hi = ((end + 1.0) / dx).ceil() as i64 - pr.k0;
        let hit = (k_lo.max(0)..k_hi.min(d1.len() as i64)).any(|i| d1[i as usize].abs() > limit);
        if hit {
            seen += 1;
        }
    }
    (seen, covering)
}

/// Positioning corrections of every run of a line and their profiles on the
/// grid. First each run is aligned to the run covering most of the line;
/// then, `iterations` times, each run is aligned to the weighted mean of the
/// others. Corrections are kept centred (mean offset and scale zero): the
/// fleet's positioning is taken as right on average.
fn align_runs(runs: &[&RunResult], p: &NightlyParams, pivot: f64) -> (Vec<Correction>, Vec<GridProfile>) {
    let dx = p.dx_m;
    let grid = |corr: &[Correction]| -> Vec<GridProfile> {
        runs.par_iter()
            .zip(corr)
            .map(|(r, c)| to_grid(&r.pos, &r.values, c, dx, p.max_gap_m))
            .collect()
    };
    let mut corr = vec![Correction::none(pivot); runs.len()];
    let mut profiles = grid(&corr);
    if runs.len() < 2 {
        return (corr, profiles);
    }
    let coverage = |g: &GridProfile| g.values[0].iter().filter(|v| v.is_finite()).count();
    let anchor = (0..runs.len())
        .max_by_key(|&i| (coverage(&profiles[i]), std::cmp::Reverse(i)))
        .unwrap_or(0);
    let reference = d1_profile(&profiles[anchor], dx);
    let steps: Vec<Option<(f64, f64)>> = (0..runs.len())
        .into_par_iter()
        .map(|i| {
            if i == anchor {
                Some((0.0, 0.0))
            } else {
                align(&d1_profile(&profiles[i], dx), &reference, dx, pivot, &p.align)
            }
        })
        .collect();
    apply_steps(&mut corr, &steps, p.align.search_m);
    profiles = grid(&corr);
    for _ in 0..p.iterations {
        let refs: Vec<&GridProfile> = profiles.iter().collect();
        let (_, sigma) = fuse(&refs, &p.fusion);
        let sums = Sums::new(&refs, &sigma, &p.fusion);
        let margin = (p.align.search_m / dx).ceil() as i64 + 1;
        let steps: Vec<Option<(f64, f64)>> = (0..runs.len())
            .into_par_iter()
            .map(|i| {
                let r = &profiles[i];
                let others = sums.without(r, &sigma[i], &p.fusion, r.k0 - margin, r.k0 + r.len() as i64 + margin);
                align(&d1_profile(r, dx), &d1_profile(&others, dx), dx, pivot, &p.align)
            })
            .collect();
        let before = corr.clone();
        apply_steps(&mut corr, &steps, p.align.search_m);
        profiles = grid(&corr);
        let moved = before
            .iter()
            .zip(&corr)
            .map(|(a, b)| (a.offset_m - b.offset_m).abs() + (a.scale - b.scale).abs() * 1000.0)
            .fold(0.0, f64::max);
        if moved < 0.01 {
            break;
        }
    }
    (corr, profiles)
}

/// Composes each run's correction with its step, re-centres them and keeps
/// every offset inside the search bound.
fn apply_steps(corr: &mut [Correction], steps: &[Option<(f64, f64)>], bound_m: f64) {
    for (c, s) in corr.iter_mut().zip(steps) {
        if let Some((o, sc)) = s {
            *c = c.then(*o, *sc);
        }
    }
    let n = corr.len() as f64;
    let mo = corr.iter().map(|c| c.offset_m).sum::<f64>() / n;
    let ms = corr.iter().map(|c| c.scale).sum::<f64>() / n;
    for c in corr.iter_mut() {
        c.offset_m = (c.offset_m - mo).clamp(-bound_m, bound_m);
        c.scale -= ms;
    }
}
