//! The nightly network-wide assessment: every run of the fleet for a night
//! is estimated with the model bank, masked where it cannot be estimated,
//! put on a common chainage grid, aligned and fused per line, graded in the
//! manner of EN 13848-6 and searched for isolated defects (EN 13848-5), and
//! compared with earlier nights; see DESIGN.md "nightly".
//!
//! This file holds the job's config and result types and the orchestration
//! ([`run_nightly`], [`assess_night`]). The stages, one file each, in the
//! order the data flows: [`select`] (bank, blend weights, one backend batch
//! per model), `estimate` (per run: read, mask, estimate, blend), [`mask`],
//! [`chainage`] (time to track, positioning correction), `align` (the runs
//! of a line to each other), [`fusion`], `line` (a line graded and searched
//! for defects), [`trend`], [`outputs`] (files of a night), [`report`]
//! (HTML), with [`geo`] for line geometry and [`table`] for text-and-number
//! tables.
//!
//! Layer: workflows. May import the analysis layer (`assess`,
//! `uncertainty`), identification (`ident`), the compute backends and the
//! data layer; never the CLI. Its one other import: `sim::scenario`'s
//! calendar-date check (the simulator sits beside the analysis layer).

mod align;
pub mod chainage;
pub mod demo;
mod estimate;
pub mod fusion;
pub mod geo;
mod line;
pub mod mask;
pub mod memory;
pub mod outputs;
pub mod report;
pub mod select;
pub mod table;
pub mod timing;
pub mod trend;

use crate::assess::defects::{DefectConfig, DefectParameter, LimitClass};
use crate::assess::grading::{GradingConfig, QualityClass};
use crate::batch::{Failure, NoProgress, Progress};
use crate::compute::Backend;
use crate::data::outputs::{check_component, check_ours, lock_folder, FolderKind, OutputError};
use crate::data::{scan_fleet, DataError, FleetEntry, FleetFilter};
use chainage::{AlignConfig, Correction};
use estimate::estimate_chunk;
use fusion::{Fused, FusionConfig};
pub use line::{grade_line, line_track, place_line};
use mask::MaskCounts;
use select::Banks;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use timing::StageTimes;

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
    /// `--network` could not be read (the message names the file).
    #[error(transparent)]
    Network(#[from] crate::data::network::NetworkError),
    #[error(transparent)]
    Output(#[from] OutputError),
    /// The nights' estimated peak memory is over the limit (`memory`):
    /// nothing was read or written.
    #[error(transparent)]
    Memory(#[from] crate::data::footprint::MemoryError),
    /// At least one night graded nothing. Every night was still written
    /// (its summary says why); `nights` are all the night's briefs, in date
    /// order, those that graded nothing with `nothing_graded` set.
    #[error("{}", nothing_graded_line(.nights))]
    NothingGraded { nights: Vec<NightBrief> },
    /// The map could not run where it was sent (a cluster that failed the
    /// job): nothing of the night is written.
    #[error("{0}")]
    Map(String),
}

/// How messages, headings and the summary's keys name a line's track: `L`
/// for track `1` (a line of one track, as before tracks were told), `L
/// track T` for any other; messages put `line ` before it.
pub fn line_label(line: &str, track: &str) -> String {
    if track == "1" {
        line.to_string()
    } else {
        format!("{line} track {track}")
    }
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
    /// When a matched defect counts as growing (`trend::GrowthRule`).
    pub growth: trend::GrowthRule,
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
            growth: trend::GrowthRule::default(),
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
    /// The network (DESIGN.md "Network") the night's rows are placed on:
    /// km and lon/lat columns, `defects.geojson` (`geo::Geometry`).
    pub network: Option<PathBuf>,
    pub params: NightlyParams,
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
    /// The vehicle type of the bank that estimated the run (empty when its
    /// models name none). With one bank every run has the same, whatever
    /// its recording says, so a night with one bank is fused as before.
    pub vehicle_type: String,
    /// The band accuracies of the run's models, each with its mean weight
    /// over the run; None when one of them has none (`fusion::fuse_bands`).
    pub band_accuracy: Option<Vec<(f64, crate::uncertainty::bank::BandAccuracy)>>,
    /// The track of the line the run was on (metadata `track`, else `"1"`).
    pub track: String,
    /// Whether the run went in decreasing chainage: its `pos` and `values`
    /// are then turned round into the track frame
    /// (`estimate::to_track_frame`).
    pub decreasing: bool,
    /// Reported chainage (`x_reported`, else `x`) of each sample, m (emptied
    /// once the run's line is assessed: `Night::runs` keeps no samples).
    pub pos: Vec<f64>,
    /// I_ll, I_vl, I_e, mm; NaN where masked (emptied with `pos`).
    pub values: Vec<Vec<f64>>,
}

/// One graded segment with its trend.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentRow {
    pub line: String,
    /// The track within the line (`"1"` for runs without one).
    pub track: String,
    pub start_m: f64,
    pub end_m: f64,
    /// Standard deviation in D1 per SD_PARAMS, mm (twist mm/m).
    pub sd: [f64; 4],
    pub class: [QualityClass; 4],
    /// Worst class over SD_PARAMS.
    pub overall: QualityClass,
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
    /// The track within the line (`"1"` for runs without one).
    pub track: String,
    pub parameter: DefectParameter,
    pub start_m: f64,
    pub end_m: f64,
    pub peak_m: f64,
    pub peak_mm: f64,
    pub limit_class: LimitClass,
    /// Passes whose own profile exceeds the alert limit there.
    pub passes_seen: u32,
    /// Passes covering the defect's peak.
    pub passes: u32,
    pub first_seen: String,
    /// New, growing, persisting (vanished ones are listed in the summary).
    pub status: DefectStatus,
    pub previous_peak_mm: f64,
    /// Standard error of `peak_mm` (`trend::peak_se`), mm; NaN with one pass.
    pub peak_se_mm: f64,
    /// Change of |peak| since the previous night, per day between the two,
    /// mm/day (NaN when new).
    pub growth_mm_per_day: f64,
    /// The change of |peak| beyond which the defect counts as growing
    /// (`trend::GrowthRule`), mm (NaN when new).
    pub growth_threshold_mm: f64,
}

/// A defect against the previous night (`trend::match_defects`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DefectStatus {
    /// Not found the night before (also every defect before matching).
    New,
    /// Found again, its |peak| grown by more than its uncertainty allows
    /// (`trend::GrowthRule`).
    Growing,
    /// Found again, not grown.
    Persisting,
    /// Of the previous night, on track assessed tonight, not found again.
    Vanished,
}

impl DefectStatus {
    /// Its name in files and reports (the serde name).
    pub fn as_str(self) -> &'static str {
        match self {
            DefectStatus::New => "new",
            DefectStatus::Growing => "growing",
            DefectStatus::Persisting => "persisting",
            DefectStatus::Vanished => "vanished",
        }
    }
}

impl std::fmt::Display for DefectStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

/// A line's results for the night, for one of its tracks (a line of
/// several tracks is assessed per track).
#[derive(Debug, Clone)]
pub struct LineResult {
    pub line: String,
    /// The track within the line (`"1"` for runs without one).
    pub track: String,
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
    pub(super) fn of_runs<'a>(runs: impl IntoIterator<Item = &'a RunResult>) -> Coverage {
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
    /// Wall seconds per stage (`timing::STAGES`); `write` is filled in by
    /// `run_nightly` before the summary is written and covers the files
    /// written before it.
    pub timings: StageTimes,
}

/// What the command prints per night.
#[derive(Debug, Clone, PartialEq)]
pub struct NightBrief {
    pub date: String,
    pub folder: PathBuf,
    pub runs_used: usize,
    pub runs_failed: usize,
    /// Line tracks assessed (a line of two tracks counts twice).
    pub lines: usize,
    /// Distinct lines among them.
    pub distinct_lines: usize,
    pub defects: usize,
    pub failures: Vec<Failure>,
    /// Line tracks with at least one graded segment.
    pub lines_graded: usize,
    pub coverage: Coverage,
    /// Why nothing was graded, when no segment was (then `run_nightly`
    /// returns [`NightlyError::NothingGraded`]).
    pub nothing_graded: Option<String>,
    /// Wall seconds per stage, in `timing::STAGES` order (as in `summary.json`).
    pub timings_s: Vec<(&'static str, f64)>,
    /// Peak resident memory of the process when the night was written, MB
    /// (None where the system does not tell).
    pub peak_rss_mb: Option<f64>,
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
pub fn run_nightly(
    cfg: &NightlyConfig,
    backend: &dyn Backend,
    progress: &dyn Progress,
) -> Result<Vec<NightBrief>, NightlyError> {
    run_nightly_banks(cfg, &[], backend, progress)
}

/// [`run_nightly`] with a bank per vehicle type: `cfg.bank` and
/// `other_banks` (`nightly --bank` given more than once); each run goes to
/// the bank of its recording's vehicle type (`select::Banks`), and a run of
/// a type without one is listed as not used.
pub fn run_nightly_banks(
    cfg: &NightlyConfig,
    other_banks: &[PathBuf],
    backend: &dyn Backend,
    progress: &dyn Progress,
) -> Result<Vec<NightBrief>, NightlyError> {
    run_nightly_on(cfg, other_banks, MapOn::Here(backend), progress)
}

/// Where the nightly job's map (read, mask, estimate, blend: the costly
/// part) runs; the reduce (alignment, fusion, grading, defects, trend)
/// always runs here.
#[derive(Clone, Copy)]
pub enum MapOn<'a> {
    /// On this machine, on this backend.
    Here(&'a dyn Backend),
    /// Elsewhere (`engine::cluster`'s executors).
    Remote(&'a dyn RunMap),
}

/// A map that runs elsewhere. It must give what [`estimate_runs`] gives on
/// the CPU for the same runs, so that the night's files do not depend on
/// where the map ran; a job it cannot finish is an error, never a night
/// with runs missing.
pub trait RunMap: Sync {
    /// One line's runs, estimated with their samples, in any order, and the
    /// files that could not be used (paths relative to the fleet).
    fn estimate_line(
        &self,
        entries: &[FleetEntry],
        times: &mut StageTimes,
    ) -> Result<(Vec<RunResult>, Vec<Failure>), NightlyError>;
}

/// [`run_nightly_banks`] with the map run `on` this machine or elsewhere.
pub fn run_nightly_on(
    cfg: &NightlyConfig,
    other_banks: &[PathBuf],
    on: MapOn,
    progress: &dyn Progress,
) -> Result<Vec<NightBrief>, NightlyError> {
    NightPlan::load(cfg, other_banks)?.run(cfg, on, progress)
}

/// What the nightly job reads before its map starts: the banks, the
/// limits, the fleet's recordings by night and what was refused on the
/// way. Reading it writes nothing, so the command line opens the compute
/// device while it is read (a GPU's driver takes a while to start).
pub struct NightPlan {
    bank: Banks,
    limits: Limits,
    geometry: Option<geo::Geometry>,
    notes: Vec<String>,
    layout_failures: Vec<Failure>,
    by_date: BTreeMap<String, Vec<FleetEntry>>,
    id_failures: BTreeMap<String, Vec<Failure>>,
}

impl NightPlan {
    /// Loads the banks and the limits and scans the fleet, grouping its
    /// recordings by night.
    pub fn load(cfg: &NightlyConfig, other_banks: &[PathBuf]) -> Result<NightPlan, NightlyError> {
        let paths: Vec<&Path> = std::iter::once(cfg.bank.as_path())
            .chain(other_banks.iter().map(PathBuf::as_path))
            .collect();
        let bank = Banks::load(&paths)?;
        let limits = Limits::load(cfg.limits.as_deref())?;
        let scan = scan_fleet(&cfg.fleet, &cfg.filter)?;
        let mut notes = Vec::new();
        let geometry = match &cfg.network {
            Some(path) => Some(geo::Geometry::Network(crate::data::network::read_network(path)?)),
            None => match geo::load_lines(&cfg.fleet) {
                Ok(g) => g.map(geo::Geometry::Lines),
                Err(e) => {
                    notes.push(format!("line geometry not used: {e}"));
                    None
                }
            },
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
        Ok(NightPlan {
            bank,
            limits,
            geometry,
            notes,
            layout_failures,
            by_date,
            id_failures,
        })
    }

    /// Refuses the plan when its nights' estimated peak memory
    /// ([`memory::night_need`], from the recordings' footers) is over
    /// `limit` bytes; reads no data and writes nothing.
    pub fn check_memory(&self, params: &NightlyParams, limit: u64) -> Result<(), NightlyError> {
        Ok(memory::night_need(&self.by_date, params, true).check("nightly", limit)?)
    }

    /// [`NightPlan::check_memory`] for a night whose map runs on a cluster:
    /// what this machine holds is the runs' results and the reduce.
    pub fn check_reduce_memory(&self, params: &NightlyParams, limit: u64) -> Result<(), NightlyError> {
        Ok(memory::night_need(&self.by_date, params, false).check("nightly --cluster", limit)?)
    }

    /// Assesses and writes every night of the plan, under the output
    /// folder's lock, with the map run `on` this machine or elsewhere.
    pub fn run(
        mut self,
        cfg: &NightlyConfig,
        on: MapOn,
        progress: &dyn Progress,
    ) -> Result<Vec<NightBrief>, NightlyError> {
        let by_date = std::mem::take(&mut self.by_date);
        // Checked before the lock, which creates the folder and its lock
        // file: nothing is created in a folder that is refused. A folder of
        // nights holds nothing but nights, so each night's folder is ours too.
        check_ours(&cfg.out, FolderKind::Nights)?;
        let lock = lock_folder(&cfg.out)?;
        outputs::recover_interrupted(&cfg.out, &lock)?;
        let mut briefs = Vec::new();
        for (date, entries) in by_date {
            let mut night = assess_night(cfg, &self.bank, &self.limits, &date, &entries, on, progress)?;
            night.failed.extend(self.layout_failures.iter().cloned());
            night.failed.extend(self.id_failures.remove(&date).unwrap_or_default());
            night.failed.sort_by(|a, b| a.path.cmp(&b.path));
            night.notes.extend(self.notes.iter().cloned());
            night.nothing_graded = nothing_graded(&night, &self.limits);
            let written = outputs::write_night(&cfg.out, &night, &self.limits, self.geometry.as_ref(), &lock)?;
            briefs.push(NightBrief {
                date: date.clone(),
                folder: written.folder,
                runs_used: night.runs.len(),
                runs_failed: night.failed.len(),
                lines: night.lines.len(),
                distinct_lines: night
                    .lines
                    .iter()
                    .map(|l| l.line.as_str())
                    .collect::<std::collections::BTreeSet<_>>()
                    .len(),
                defects: night.lines.iter().map(|l| l.defects.len()).sum(),
                failures: night.failed.clone(),
                lines_graded: night.lines.iter().filter(|l| l.coverage.segments_graded > 0).count(),
                coverage: night.coverage,
                nothing_graded: night.nothing_graded.clone(),
                timings_s: written.timings.ordered(),
                peak_rss_mb: written.peak_rss_mb,
            });
        }
        if briefs.iter().any(|b| b.nothing_graded.is_some()) {
            return Err(NightlyError::NothingGraded { nights: briefs });
        }
        Ok(briefs)
    }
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
    let briefs = run_nightly(cfg, backend, &NoProgress)?;
    let seconds = t0.elapsed().as_secs_f64();
    let runs: usize = briefs.iter().map(|b| b.runs_used).sum();
    Ok(Throughput {
        nights: briefs.len(),
        runs,
        seconds,
        runs_per_s: if seconds > 0.0 { runs as f64 / seconds } else { f64::NAN },
    })
}

/// The nightly job's map for a chunk of runs, as `run_nightly` does it
/// (read, mask, estimate, blend), for engines that spread the job over
/// machines (`engine::estimates`): the runs in id order, with their samples,
/// and the files that could not be used (paths relative to `fleet`).
pub fn estimate_runs(
    fleet: &Path,
    entries: &[FleetEntry],
    banks: &Banks,
    p: &NightlyParams,
    backend: &dyn Backend,
) -> (Vec<RunResult>, Vec<Failure>) {
    let mut times = StageTimes::new();
    estimate_chunk(fleet, entries, banks, p, backend, &NoProgress, &mut times)
}

pub(super) fn rel_path(root: &Path, p: &Path) -> String {
    p.strip_prefix(root).unwrap_or(p).display().to_string()
}

/// One line's runs estimated and placed ([`line::place_line`]), their
/// samples dropped: what grading the line needs, and the files that failed.
struct PlacedLine {
    line: String,
    track: String,
    runs: Vec<RunResult>,
    failed: Vec<Failure>,
    /// None when no run of the line could be used.
    placed: Option<Result<line::Placed, NightlyError>>,
}

/// Estimates, fuses, grades and trends one night, a line at a time, with
/// one line graded while the next is estimated and placed (grading is
/// mostly serial; the other work keeps the second core busy): a line's runs
/// are estimated (in chunks of `batch_runs`), aligned and fused, their
/// samples dropped, and the line graded, so that memory holds one line's
/// recordings and profiles and the previous line's profiles at a time
/// (plus every line's fused profile, which the files and the report need).
pub fn assess_night(
    cfg: &NightlyConfig,
    bank: &Banks,
    limits: &Limits,
    date: &str,
    entries: &[FleetEntry],
    on: MapOn,
    progress: &dyn Progress,
) -> Result<Night, NightlyError> {
    let p = &cfg.params;
    let mut times = StageTimes::new();
    let mut by_line: BTreeMap<&str, Vec<FleetEntry>> = BTreeMap::new();
    for e in entries {
        by_line.entry(e.line.as_str()).or_default().push(e.clone());
    }
    let (past, mut notes) = times.time("trend", || trend::past_nights(&cfg.out, date));
    let today = trend::days_from_civil(date).unwrap_or(0);
    // a line's runs are estimated together, then placed per track: the
    // tracks of a line share its km, but each has its own irregularities
    let place =
        |line: &str, line_entries: &[FleetEntry], times: &mut StageTimes| -> Result<Vec<PlacedLine>, NightlyError> {
            let (mut runs, mut failed) = (Vec::new(), Vec::new());
            match on {
                MapOn::Here(backend) => {
                    for chunk in line_entries.chunks(p.batch_runs.max(1)) {
                        let (ok, bad) = estimate_chunk(&cfg.fleet, chunk, bank, p, backend, progress, times);
                        runs.extend(ok);
                        failed.extend(bad);
                    }
                }
                MapOn::Remote(map) => {
                    (runs, failed) = map.estimate_line(line_entries, times)?;
                    failed.sort_by(|a, b| a.path.cmp(&b.path));
                }
            }
            let mut by_track: BTreeMap<String, Vec<RunResult>> = BTreeMap::new();
            for r in runs {
                by_track.entry(r.track.clone()).or_default().push(r);
            }
            let mut out = Vec::new();
            for (track, mut runs) in by_track {
                runs.sort_by(|a, b| a.id.cmp(&b.id));
                let members: Vec<&RunResult> = runs.iter().collect();
                let placed = Some(line::place_line(line, &members, p, times));
                // the samples were needed by the line only; the rest of the run stays
                for r in runs.iter_mut() {
                    r.pos = Vec::new();
                    r.values = Vec::new();
                }
                out.push(PlacedLine {
                    line: line.to_string(),
                    track,
                    runs,
                    failed: Vec::new(),
                    placed,
                });
            }
            // the line's unusable files go with its first track (or alone)
            match out.first_mut() {
                Some(first) => first.failed = failed,
                None => out.push(PlacedLine {
                    line: line.to_string(),
                    track: "1".into(),
                    runs: Vec::new(),
                    failed,
                    placed: None,
                }),
            }
            Ok(out)
        };
    let mut runs: Vec<RunResult> = Vec::new();
    let mut failed = Vec::new();
    let mut lines = Vec::new();
    let mut grade = |pl: PlacedLine, times: &mut StageTimes| {
        failed.extend(pl.failed);
        match pl.placed {
            Some(Ok(placed)) => match line::grade_line(&pl.line, &pl.track, placed, &pl.runs, p, limits, times) {
                Ok(mut lr) => {
                    lr.runs = (runs.len()..runs.len() + pl.runs.len()).collect();
                    times.time("trend", || trend::segment_trends(&mut lr.segments, &past, today));
                    lines.push(lr);
                }
                Err(e) => notes.push(e.to_string()),
            },
            Some(Err(e)) => notes.push(e.to_string()),
            None => {}
        }
        runs.extend(pl.runs);
    };
    // line i is placed while line i - 1 is graded
    let mut waiting: Vec<PlacedLine> = Vec::new();
    for (line, line_entries) in &by_line {
        let (mut ta, mut tb) = (StageTimes::new(), StageTimes::new());
        let previous = std::mem::take(&mut waiting);
        let (_, next) = rayon::join(
            || {
                for pl in previous {
                    grade(pl, &mut tb);
                }
            },
            || place(line, line_entries, &mut ta),
        );
        times.merge(&ta);
        times.merge(&tb);
        waiting = next?;
    }
    for pl in waiting {
        grade(pl, &mut times);
    }
    let t_trend = std::time::Instant::now();
    let previous = past.last();
    let mut all: Vec<DefectRow> = lines.iter().flat_map(|l| l.defects.clone()).collect();
    let covered = |line: &str, track: &str, s: f64, e: f64| {
        lines.iter().any(|l| {
            l.line == line && l.track == track && {
                let f = &l.fused;
                let at = |x: f64| {
                    let i = (x / p.dx_m).round() as i64 - f.k0;
                    i >= 0 && (i as usize) < f.passes.len() && f.passes[i as usize] > 0
                };
                at(s) && at(e)
            }
        })
    };
    let vanished = trend::match_defects(&mut all, previous, date, p.match_tolerance_m, &p.growth, covered);
    let mut it = all.into_iter();
    for l in lines.iter_mut() {
        for d in l.defects.iter_mut() {
            if let Some(m) = it.next() {
                *d = m;
            }
        }
    }
    times.add("trend", t_trend.elapsed().as_secs_f64());
    let mut coverage = Coverage::of_runs(&runs);
    for l in &lines {
        coverage.covered_m += l.coverage.covered_m;
        coverage.graded_m += l.coverage.graded_m;
        coverage.segments_graded += l.coverage.segments_graded;
    }
    Ok(Night {
        date: date.to_string(),
        runs,
        failed,
        lines,
        vanished,
        previous_night: previous.map(|n| n.date.clone()),
        notes,
        coverage,
        nothing_graded: None,
        timings: times,
    })
}
