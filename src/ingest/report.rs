//! What `ingest` says about each run: where it was placed (tracks and km),
//! how well (fix coverage, the smoother's position uncertainty), and what
//! was done to its rows (clock drift, mounting, samples filled and gaps
//! left out). The command prints it as a table and writes it with `--json`.
//!
//! Layer: workflows (ingest). May import the data layer; nothing above.

use super::clock::ClockFit;
use super::resample::ResamplePlan;
use crate::batch::Failure;
use crate::data::raw::RawRun;
use crate::data::Recording;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// One recording written.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PieceReport {
    pub file: PathBuf,
    pub line: String,
    pub track: String,
    pub direction: String,
    /// Chainage of the leading wheelset at the first and last sample, m.
    pub from_m: f64,
    pub to_m: f64,
    pub samples: usize,
}

impl PieceReport {
    pub(super) fn of(rec: &Recording, file: PathBuf) -> PieceReport {
        PieceReport {
            file,
            line: rec.meta.line.clone(),
            track: rec.meta.track.clone().unwrap_or_else(|| "1".into()),
            direction: rec.meta.direction.clone(),
            from_m: rec.x.first().copied().unwrap_or(f64::NAN),
            to_m: rec.x.last().copied().unwrap_or(f64::NAN),
            samples: rec.len(),
        }
    }

    pub fn km(&self) -> f64 {
        (self.to_m - self.from_m).abs() / 1000.0
    }
}

/// Seconds a run spent in each stage (summed over runs, the work a night
/// of runs gives each stage).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct StageSeconds {
    /// run.json and the tables, parsed and checked.
    pub read: f64,
    /// The logger's clock against GNSS time.
    pub clock: f64,
    /// Matching the fixes to the tracks (the HMM and the path).
    pub matching: f64,
    /// Smoothing the position along the path (Kalman filter and RTS smoother).
    pub smoothing: f64,
    /// The IMU onto the uniform grid.
    pub resample: f64,
    /// The leading end, each sensor's mounting, the travel frame.
    pub mounting: f64,
    /// The recordings written.
    pub write: f64,
}

impl StageSeconds {
    pub fn total(&self) -> f64 {
        self.read + self.clock + self.matching + self.smoothing + self.resample + self.mounting + self.write
    }

    fn add(&mut self, o: &StageSeconds) {
        self.read += o.read;
        self.clock += o.clock;
        self.matching += o.matching;
        self.smoothing += o.smoothing;
        self.resample += o.resample;
        self.mounting += o.mounting;
        self.write += o.write;
    }
}

/// Time since the last lap, s.
pub(super) struct Lap(std::time::Instant);

impl Lap {
    pub(super) fn start() -> Lap {
        Lap(std::time::Instant::now())
    }

    pub(super) fn next(&mut self) -> f64 {
        let now = std::time::Instant::now();
        let s = (now - self.0).as_secs_f64();
        self.0 = now;
        s
    }
}

/// One raw run ingested.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RunReport {
    pub dir: PathBuf,
    pub run_id: String,
    pub vehicle_id: String,
    /// run.json's `date`.
    pub date: String,
    /// Which leg of the run this is, from 1, of `legs` (a run that
    /// reverses is ingested leg by leg; 1 of 1 otherwise).
    pub leg: usize,
    pub legs: usize,
    pub leading_end: String,
    /// Share of the GNSS rows with a fix.
    pub fix_coverage: f64,
    /// The smoother's 1-sigma along-track position uncertainty, m.
    pub sigma_median_m: f64,
    pub sigma_max_m: f64,
    /// The logger clock's rate error against GNSS time, parts per million
    /// (positive: the logger's clock runs fast).
    pub clock_drift_ppm: f64,
    pub clock_rms_ms: f64,
    pub clock_outliers: usize,
    /// Sensor -> [roll, pitch, yaw] off the nominal mounting, degrees.
    pub mounting_deg: BTreeMap<String, [f64; 3]>,
    /// Sensors whose yaw the run could not fix (too little speed change
    /// and no curve): their tilt is estimated from gravity, yaw is the
    /// nominal's.
    pub yaw_kept: Vec<String>,
    pub rate_hz: f64,
    /// Single dropped samples filled.
    pub samples_filled: usize,
    /// Gaps too long to fill, and the time they left out, s.
    pub gaps: usize,
    pub gap_s: f64,
    /// Stretches on one track too short to write.
    pub short_pieces: usize,
    pub stage_s: StageSeconds,
    pub pieces: Vec<PieceReport>,
}

impl RunReport {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        raw: &RawRun,
        clock: &ClockFit,
        plan: &ResamplePlan,
        fix_coverage: f64,
        sigma: &[f64],
        mounting_deg: &BTreeMap<String, [f64; 3]>,
        leading_end: &str,
        short_pieces: usize,
    ) -> RunReport {
        let mut s: Vec<f64> = sigma.iter().copied().filter(|v| v.is_finite()).collect();
        s.sort_by(f64::total_cmp);
        RunReport {
            dir: raw.dir.clone(),
            run_id: raw.info.run_id.clone(),
            vehicle_id: raw.info.vehicle_id.clone(),
            date: raw.info.date.clone(),
            leg: 1,
            legs: 1,
            leading_end: leading_end.into(),
            fix_coverage,
            sigma_median_m: s.get(s.len() / 2).copied().unwrap_or(f64::NAN),
            sigma_max_m: s.last().copied().unwrap_or(f64::NAN),
            clock_drift_ppm: (1.0 / clock.rate - 1.0) * 1e6,
            clock_rms_ms: 1e3 * clock.residual_rms_s,
            clock_outliers: clock.outliers,
            mounting_deg: mounting_deg.clone(),
            yaw_kept: Vec::new(),
            rate_hz: plan.rate_hz,
            samples_filled: plan.filled,
            gaps: plan.gaps,
            gap_s: plan.gap_s,
            short_pieces,
            stage_s: StageSeconds::default(),
            pieces: Vec::new(),
        }
    }

    pub fn km(&self) -> f64 {
        self.pieces.iter().map(PieceReport::km).sum()
    }
}

/// A whole `ingest`: the runs written, the runs that failed, and what the
/// folder walk passed over.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct IngestSummary {
    pub runs: Vec<RunReport>,
    pub failed: Vec<Failure>,
    pub skipped: Vec<Failure>,
}

impl IngestSummary {
    pub fn km(&self) -> f64 {
        self.runs.iter().map(RunReport::km).sum()
    }

    /// Each stage's seconds over every run ingested.
    pub fn stage_s(&self) -> StageSeconds {
        let mut t = StageSeconds::default();
        for r in &self.runs {
            t.add(&r.stage_s);
        }
        t
    }
}
