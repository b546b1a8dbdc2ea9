//! Scenario files: lines (synthesized track with planted defects), vehicles,
//! and runs (listed, or drawn from a seeded schedule), simulated in parallel
//! into a Fleet dataset. The same file always gives the same bytes.
//!
//! Layer: simulation (a test-data generator beside the analysis layer). May
//! import the vehicle model, the track synthesis, the data writers and the
//! seeded RNG; never identification, analysis or the workflows.

use super::{simulate, RunConfig, SimError};
use crate::batch::Progress;
use crate::data::outputs::{check_component, check_ours, FolderKind, OutputError};
use crate::data::{write_to_fleet, write_track, DataError, Recording, Track};
use crate::rng::Rng;
use crate::track::shape::{check_curves, lay_out, CurveSpec};
use crate::track::{apply_defects, synthesize, Defect, Spectrum, SynthConfig, TrackError};
use crate::vehicle::{preset, SensorSpec, VehicleError, VehicleParams};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("scenario: {0}")]
    Parse(String),
    #[error("scenario: {0}")]
    Invalid(String),
    /// A scenario file that cannot be read, parsed or accepted.
    #[error("{path}: {what}")]
    File { path: PathBuf, what: String },
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error("scenario line `{line}`: {source}")]
    Track { line: String, source: TrackError },
    #[error("scenario vehicle `{vehicle}`: {source}")]
    Vehicle { vehicle: String, source: VehicleError },
    #[error("run {run}: {source}")]
    Sim { run: String, source: SimError },
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("{path}: not empty and not a finished `{scenario}` fleet (its `{FLEET_FINISHED}` file is missing or the scenario differs); give a new or empty folder")]
    NotFinished { path: PathBuf, scenario: String },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    #[serde(rename = "line")]
    pub lines: Vec<LineSpec>,
    #[serde(rename = "vehicle")]
    pub vehicles: Vec<VehicleSpec>,
    #[serde(default, rename = "run")]
    pub runs: Vec<RunSpec>,
    #[serde(default)]
    pub schedule: Option<Schedule>,
    /// The model bank to build from this scenario (`bank build` reads it).
    #[serde(default)]
    pub bank: Option<toml::Table>,
    /// The accuracy evaluation of this scenario (`accuracy` reads it).
    #[serde(default)]
    pub eval: Option<toml::Table>,
}

fn default_dx() -> f64 {
    0.25
}
fn default_lmin() -> f64 {
    1.0
}
fn default_lmax() -> f64 {
    200.0
}
fn default_rate() -> f64 {
    200.0
}
fn default_direction() -> String {
    "up".into()
}

/// A line: synthesized track, planted defects (some growing night by night)
/// and, optionally, its geometry as a WGS84 polyline `[[lon, lat], ...]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LineSpec {
    pub id: String,
    pub length_m: f64,
    pub spectrum: Spectrum,
    pub seed: u64,
    #[serde(default = "default_dx")]
    pub dx_m: f64,
    #[serde(default = "default_lmin")]
    pub wavelength_min_m: f64,
    #[serde(default = "default_lmax")]
    pub wavelength_max_m: f64,
    #[serde(default, rename = "defect")]
    pub defects: Vec<Defect>,
    /// Growth of planted defects: `{ defect = index, mm_per_night = ... }`.
    #[serde(default)]
    pub growth: Vec<Growth>,
    #[serde(default)]
    pub geometry: Option<Vec<[f64; 2]>>,
    /// The irregularities fade in over the first metres (raised cosine), so
    /// a run starting there begins in static equilibrium without a transient.
    #[serde(default = "default_run_in")]
    pub run_in_m: f64,
    /// Horizontal curves with their cant (`[[line.curve]]`); none: straight
    /// and level. Every track of the line follows them.
    #[serde(default, rename = "curve")]
    pub curves: Vec<CurveSpec>,
}

fn default_run_in() -> f64 {
    100.0
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Growth {
    pub defect: usize,
    pub mm_per_night: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleSpec {
    pub id: String,
    pub preset: String,
    #[serde(default)]
    pub passengers: u32,
    #[serde(default)]
    pub sensors: Option<Vec<SensorSpec>>,
    /// A named sensor layout (`vehicle::LAYOUTS`) instead of `sensors`.
    #[serde(default)]
    pub layout: Option<String>,
}

/// One run; unset fields take the line's and vehicle's defaults.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    pub line: String,
    pub vehicle: String,
    pub date: String,
    #[serde(default)]
    pub run_id: Option<String>,
    /// `increasing` (default; the older `up` means the same) or `decreasing`.
    #[serde(default = "default_direction")]
    pub direction: String,
    /// The track of the line the run is on (recording metadata `track`);
    /// each track of a line has its own irregularities (`Scenario::track_of`).
    /// Default: track `1`, left out of the metadata.
    #[serde(default)]
    pub track: Option<String>,
    /// `A` (default) or `B`: the car's end that leads; with B its sensors
    /// ride over the trailing bogie (`RunConfig::leading_end`).
    #[serde(default)]
    pub leading_end: Option<String>,
    #[serde(default)]
    pub speed_mps: Option<f64>,
    #[serde(default)]
    pub speed_points: Option<Vec<[f64; 2]>>,
    /// Default: 30 m, inside the line's fade-in, where the run starts at
    /// rest; a run in decreasing chainage starts 50 m before the line's end.
    #[serde(default)]
    pub start_m: Option<f64>,
    /// Default: the rest of the line less 50 m (decreasing: down to 30 m).
    #[serde(default)]
    pub length_m: Option<f64>,
    #[serde(default = "default_rate")]
    pub sample_rate_hz: f64,
    #[serde(default)]
    pub passengers: Option<u32>,
    #[serde(default)]
    pub extra_mass_kg: f64,
    #[serde(default)]
    pub noise_ug_rthz: f64,
    #[serde(default)]
    pub odometry_scale_error: f64,
    #[serde(default)]
    pub odometry_jitter_m: f64,
    #[serde(default)]
    pub seed: u64,
}

/// Runs drawn per night: every vehicle runs every line `runs_per_night`
/// times, at a speed drawn from `speed_mps` and varying by up to
/// +/-`speed_variation` along the run, with a load drawn from `passengers`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Schedule {
    pub nights: Vec<String>,
    #[serde(default = "one")]
    pub runs_per_night: usize,
    pub speed_mps: [f64; 2],
    #[serde(default)]
    pub speed_variation: f64,
    #[serde(default)]
    pub passengers: [u32; 2],
    #[serde(default = "default_rate")]
    pub sample_rate_hz: f64,
    #[serde(default)]
    pub noise_ug_rthz: f64,
    /// Largest relative odometry scale error drawn (+/-).
    #[serde(default)]
    pub odometry_scale_error: f64,
    #[serde(default)]
    pub odometry_jitter_m: f64,
    /// The directions the runs of a night take in turn (run k of a vehicle
    /// on a line: `directions[k % len]`); default `["increasing"]`.
    #[serde(default = "increasing_only")]
    pub directions: Vec<String>,
    pub seed: u64,
}

fn increasing_only() -> Vec<String> {
    vec!["increasing".into()]
}

fn one() -> usize {
    1
}

/// Most runs a scenario may hold (listed and scheduled together).
pub const MAX_RUNS: usize = 100_000;

/// Whether `s` is a real calendar date written `YYYY-MM-DD` (Gregorian,
/// years 0001-9999): dates name folders and are compared as text, so
/// `2026-2-1` or `2026-02-30` would sort or partition wrongly.
pub fn is_calendar_date(s: &str) -> bool {
    let b = s.as_bytes();
    let digits = |r: std::ops::Range<usize>| b[r].iter().all(u8::is_ascii_digit);
    if !(b.len() == 10 && b[4] == b'-' && b[7] == b'-' && digits(0..4) && digits(5..7) && digits(8..10)) {
        return false;
    }
    let num = |r: std::ops::Range<usize>| s[r].parse::<u32>().unwrap_or(0);
    let (y, m, d) = (num(0..4), num(5..7), num(8..10));
    let leap = (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
    let days = match m {
        1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
        4 | 6 | 9 | 11 => 30,
        2 if leap => 29,
        2 => 28,
        _ => 0,
    };
    y >= 1 && (1..=days).contains(&d)
}

/// A date field: a calendar date, in the message's words.
fn check_date(d: &str) -> Result<(), String> {
    if is_calendar_date(d) {
        Ok(())
    } else {
        Err(format!("`{d}` is not a calendar date written YYYY-MM-DD"))
    }
}

/// The parser's message on one line, with where it stopped.
fn toml_error(text: &str, e: &toml::de::Error) -> String {
    let msg = e.message().trim().replace('\n', " ");
    match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            format!("line {line}, column {column}: {msg}")
        }
        None => msg,
    }
}

impl Scenario {
    pub fn from_toml(text: &str) -> Result<Scenario, ScenarioError> {
        let s: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse(toml_error(text, &e)))?;
        s.check().map_err(ScenarioError::Invalid)?;
        Ok(s)
    }

    /// Reads and checks a scenario file; every error is one line naming the
    /// file and the field at fault.
    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        let file = |what: String| ScenarioError::File {
            path: path.to_path_buf(),
            what,
        };
        let text = std::fs::read_to_string(path).map_err(|e| file(e.to_string()))?;
        let s: Scenario = toml::from_str(&text).map_err(|e| file(toml_error(&text, &e)))?;
        s.check().map_err(file)?;
        Ok(s)
    }

    /// Everything that can be known wrong before simulating: ids that become
    /// path parts (single safe components, unique), dates, the schedule, and
    /// every run's configuration and size (`RunConfig::check`), within its
    /// line. The message names the field.
    fn check(&self) -> Result<(), String> {
        if self.lines.is_empty() || self.vehicles.is_empty() {
            return Err("needs at least one [[line]] and one [[vehicle]]".into());
        }
        let mut seen = BTreeSet::new();
        for (k, l) in self.lines.iter().enumerate() {
            check_component(&l.id).map_err(|e| format!("line {}: id {e}", k + 1))?;
            if !seen.insert(l.id.as_str()) {
                return Err(format!("line {}: id `{}` is used twice", k + 1, l.id));
            }
            check_curves(&l.curves, l.length_m)
                .map_err(|(c, why)| format!("line `{}`: curve {}: {why}", l.id, c + 1))?;
        }
        let mut seen = BTreeSet::new();
        for (k, v) in self.vehicles.iter().enumerate() {
            check_component(&v.id).map_err(|e| format!("vehicle {}: id {e}", k + 1))?;
            if !seen.insert(v.id.as_str()) {
                return Err(format!("vehicle {}: id `{}` is used twice", k + 1, v.id));
            }
            preset(&v.preset).map_err(|e| format!("vehicle `{}`: {e}", v.id))?;
        }
        for (k, r) in self.runs.iter().enumerate() {
            let at = format!("run {}", k + 1);
            if !self.lines.iter().any(|l| l.id == r.line) {
                return Err(format!("{at}: unknown line `{}`", r.line));
            }
            if !self.vehicles.iter().any(|v| v.id == r.vehicle) {
                return Err(format!("{at}: unknown vehicle `{}`", r.vehicle));
            }
            check_date(&r.date).map_err(|e| format!("{at}: date {e}"))?;
            if let Some(id) = &r.run_id {
                check_component(id).map_err(|e| format!("{at}: run_id {e}"))?;
            }
        }
        if let Some(s) = &self.schedule {
            self.check_schedule(s).map_err(|e| format!("schedule: {e}"))?;
        }
        for v in &self.vehicles {
            if v.sensors.is_some() && v.layout.is_some() {
                return Err(format!("vehicle `{}`: give `sensors` or `layout`, not both", v.id));
            }
            // Checked before any run; an unknown preset is reported where
            // the vehicle is built.
            if let (Some(sensors), Ok(p)) = (&v.sensors, preset(&v.preset)) {
                if let Some((sp, why)) = sensors.iter().find_map(|sp| sp.mount_problem(&p).map(|w| (sp, w))) {
                    return Err(format!("vehicle `{}`: sensor {}: {why}", v.id, sp.channel()));
                }
            }
            if let Some(l) = v
                .layout
                .as_deref()
                .filter(|l| crate::vehicle::layout_inputs(l).is_none())
            {
                return Err(format!(
                    "vehicle `{}`: unknown layout `{l}` (known: {})",
                    v.id,
                    crate::vehicle::LAYOUTS.join(", ")
                ));
            }
        }
        for l in &self.lines {
            for g in &l.growth {
                if g.defect >= l.defects.len() {
                    return Err(format!(
                        "line `{}`: growth names defect {} of {}",
                        l.id,
                        g.defect,
                        l.defects.len()
                    ));
                }
                if !g.mm_per_night.is_finite() {
                    return Err(format!("line `{}`: growth mm_per_night must be finite", l.id));
                }
            }
            if !(l.length_m > 0.0 && l.length_m <= super::limits::LENGTH_M) {
                return Err(format!(
                    "line `{}`: length_m {} must be above 0 and at most {} m",
                    l.id,
                    l.length_m,
                    super::limits::LENGTH_M
                ));
            }
            if !(l.dx_m > 0.0 && l.dx_m <= l.length_m) {
                return Err(format!(
                    "line `{}`: dx_m {} must be above 0 and at most length_m",
                    l.id, l.dx_m
                ));
            }
            if !(l.run_in_m.is_finite() && l.run_in_m >= 0.0) {
                return Err(format!("line `{}`: run_in_m must be finite and not negative", l.id));
            }
        }
        let runs = self.all_runs();
        if runs.is_empty() {
            return Err("no runs: give [[run]] entries or a [schedule]".into());
        }
        // Every track of every line is held for every night while the runs simulate.
        let nights = self.nights().len() as f64;
        let track_ids: BTreeSet<(&str, &str)> = runs.iter().map(|r| (r.line.as_str(), run_track(r))).collect();
        let track_samples: f64 = self
            .lines
            .iter()
            .map(|l| {
                let tracks = track_ids.iter().filter(|(line, t)| *line == l.id && *t != "1").count() + 1;
                (l.length_m / l.dx_m + 1.0) * nights * tracks as f64
            })
            .sum();
        if track_samples > crate::track::MAX_SYNTH_SAMPLES as f64 {
            return Err(format!(
                "the lines' tracks over {nights} nights hold {track_samples:.3e} samples, at most {:.3e}: \
                 shorten the lines, raise dx_m or simulate fewer nights",
                crate::track::MAX_SYNTH_SAMPLES as f64
            ));
        }
        let mut paths = BTreeSet::new();
        for (k, r) in runs.iter().enumerate() {
            let id = r.run_id.as_deref().unwrap_or_default();
            let at = format!("run {} (`{id}`)", k + 1);
            check_component(id).map_err(|e| format!("{at}: run_id {e}"))?;
            if !paths.insert((&r.line, &r.date, &r.vehicle, id)) {
                return Err(format!(
                    "{at}: a second run `{id}` of vehicle `{}` on line `{}` on {}: run ids must differ there",
                    r.vehicle, r.line, r.date
                ));
            }
            let line = self
                .line(&r.line)
                .ok_or_else(|| format!("{at}: unknown line `{}`", r.line))?;
            let vehicle = self
                .vehicles
                .iter()
                .find(|v| v.id == r.vehicle)
                .ok_or_else(|| format!("{at}: unknown vehicle `{}`", r.vehicle))?;
            super::is_decreasing(&r.direction).map_err(|e| format!("{at}: {e}"))?;
            if let Some(t) = &r.track {
                check_component(t).map_err(|e| format!("{at}: track {e}"))?;
            }
            if let Some(e) = r.leading_end.as_deref().filter(|e| !matches!(*e, "A" | "B")) {
                return Err(format!("{at}: leading_end `{e}`: `A` or `B`"));
            }
            let cfg = run_config(self, r, vehicle);
            cfg.check().map_err(|e| match e {
                SimError::Config { field, reason } => format!("{at}: {field}: {reason}"),
                e => format!("{at}: {e}"),
            })?;
            // the synthesized track's last sample
            let end = (line.length_m / line.dx_m + 1e-9).floor() * line.dx_m;
            let (from, to) = if r.direction == "decreasing" {
                (cfg.start_m - cfg.length_m, cfg.start_m)
            } else {
                (cfg.start_m, cfg.start_m + cfg.length_m)
            };
            if from < 0.0 || to > end {
                return Err(format!(
                    "{at}: runs from {} to {} m, but line `{}` covers 0 to {end} m",
                    cfg.start_m,
                    if r.direction == "decreasing" { from } else { to },
                    line.id
                ));
            }
        }
        Ok(())
    }

    fn line(&self, id: &str) -> Option<&LineSpec> {
        self.lines.iter().find(|l| l.id == id)
    }

    /// The schedule's own fields; its runs are checked with the listed ones.
    fn check_schedule(&self, s: &Schedule) -> Result<(), String> {
        if s.nights.is_empty() {
            return Err("nights is empty".into());
        }
        for n in &s.nights {
            check_date(n).map_err(|e| format!("night {e}"))?;
        }
        let runs =
            s.nights.len() as f64 * self.lines.len() as f64 * self.vehicles.len() as f64 * s.runs_per_night as f64;
        if s.runs_per_night == 0 || runs + self.runs.len() as f64 > MAX_RUNS as f64 {
            return Err(format!(
                "runs_per_night {} gives {runs} runs; between 1 run per night and {MAX_RUNS} runs in all",
                s.runs_per_night
            ));
        }
        if s.directions.is_empty() {
            return Err("directions is empty: give `increasing`, `decreasing` or both".into());
        }
        for d in &s.directions {
            super::is_decreasing(d)?;
        }
        if !(0.0..=0.5).contains(&s.speed_variation) {
            return Err(format!("speed_variation {} is outside 0..0.5", s.speed_variation));
        }
        let [lo, hi] = s.speed_mps;
        let [slow, fast] = super::limits::SPEED_MPS;
        if !(lo <= hi && lo * (1.0 - s.speed_variation) >= slow && hi * (1.0 + s.speed_variation) <= fast) {
            return Err(format!(
                "speed_mps [{lo}, {hi}] with speed_variation {}: speeds must stay within {slow}..{fast} m/s, lowest first",
                s.speed_variation
            ));
        }
        let most = (super::limits::ADDED_MASS_KG[1] / super::PASSENGER_KG) as u32;
        if s.passengers[1] > most {
            return Err(format!(
                "passengers [{}, {}]: at most {most}",
                s.passengers[0], s.passengers[1]
            ));
        }
        if s.passengers[0] > s.passengers[1] {
            return Err(format!(
                "passengers [{}, {}]: the fewest come first",
                s.passengers[0], s.passengers[1]
            ));
        }
        Ok(())
    }

    /// Listed runs followed by the schedule's, each with a unique run id.
    pub fn all_runs(&self) -> Vec<RunSpec> {
        let mut runs = self.runs.clone();
        if let Some(s) = &self.schedule {
            let mut rng = Rng::new(s.seed);
            for night in &s.nights {
                for line in &self.lines {
                    for v in &self.vehicles {
                        for k in 0..s.runs_per_night {
                            let speed = s.speed_mps[0] + (s.speed_mps[1] - s.speed_mps[0]) * rng.uniform();
                            let direction = s.directions[k % s.directions.len()].clone();
                            // both ways over the same stretch, 30 m to 50 m before the end
                            let (start, way) = if direction == "decreasing" {
                                (line.length_m - 50.0, -1.0)
                            } else {
                                (30.0, 1.0)
                            };
                            let length = line.length_m - 80.0;
                            // Speed wanders along the run by up to +/- speed_variation.
                            let points: Vec<[f64; 2]> = (0..=4)
                                .map(|i| {
                                    let f = 1.0 + s.speed_variation * (2.0 * rng.uniform() - 1.0);
                                    [start + way * length * i as f64 / 4.0, speed * f]
                                })
                                .collect();
                            let pax = s.passengers[0]
                                + (rng.uniform() * (s.passengers[1] - s.passengers[0] + 1) as f64) as u32;
                            runs.push(RunSpec {
                                line: line.id.clone(),
                                vehicle: v.id.clone(),
                                date: night.clone(),
                                run_id: Some(format!("{}-{}-{}", v.id, line.id, k + 1)),
                                direction,
                                track: None,
                                leading_end: None,
                                speed_mps: None,
                                speed_points: Some(points),
                                start_m: Some(start),
                                length_m: Some(length),
                                sample_rate_hz: s.sample_rate_hz,
                                passengers: Some(pax.min(s.passengers[1])),
                                extra_mass_kg: 0.0,
                                noise_ug_rthz: s.noise_ug_rthz,
                                odometry_scale_error: s.odometry_scale_error * (2.0 * rng.uniform() - 1.0),
                                odometry_jitter_m: s.odometry_jitter_m,
                                seed: rng.next_u64(),
                            });
                        }
                    }
                }
            }
        }
        for (k, r) in runs.iter_mut().enumerate() {
            if r.run_id.is_none() {
                r.run_id = Some(format!("run-{:04}", k + 1));
            }
        }
        runs
    }

    /// Nights in date order; a line's planted defects grow with the index.
    pub fn nights(&self) -> Vec<String> {
        let mut d: Vec<String> = self.all_runs().into_iter().map(|r| r.date).collect();
        d.sort();
        d.dedup();
        d
    }

    /// The track of a line on a given night (index into [`Scenario::nights`]).
    pub fn track(&self, line: &LineSpec, night: usize) -> Result<Track, ScenarioError> {
        self.track_of(line, "1", night)
    }

    /// Track `track_id` of a line on a given night. Track `1` is drawn from
    /// the line's seed; another track from a seed derived from it and the
    /// track's name, so the tracks of a line differ but share its spectrum
    /// and its planted defects (at the same chainages).
    pub fn track_of(&self, line: &LineSpec, track_id: &str, night: usize) -> Result<Track, ScenarioError> {
        let err = |source| ScenarioError::Track {
            line: line.id.clone(),
            source,
        };
        let seed = if track_id == "1" {
            line.seed
        } else {
            let name = track_id
                .bytes()
                .fold(0u64, |h, b| h.wrapping_mul(131).wrapping_add(b as u64));
            Rng::derive(line.seed, name).next_u64()
        };
        let mut t = synthesize(&SynthConfig {
            spectrum: line.spectrum,
            length_m: line.length_m,
            dx_m: line.dx_m,
            seed,
            wavelength_min_m: line.wavelength_min_m,
            wavelength_max_m: line.wavelength_max_m,
        })
        .map_err(err)?;
        let mut defects = line.defects.clone();
        for g in &line.growth {
            grow(&mut defects[g.defect], g.mm_per_night * night as f64);
        }
        fade_in(&mut t, line.run_in_m);
        apply_defects(&mut t, &defects).map_err(err)?;
        lay_out(&mut t, &line.curves);
        t.meta.insert("line".into(), line.id.clone());
        if track_id != "1" {
            t.meta.insert("track".into(), track_id.to_string());
        }
        t.meta
            .insert("defects".into(), serde_json::to_string(&defects).unwrap_or_default());
        Ok(t)
    }
}

/// Fades a track's irregularities in over its first `length_m` (raised
/// cosine), so that a run starting inside that stretch begins at rest.
pub fn fade_in(t: &mut Track, length_m: f64) {
    if length_m <= 0.0 {
        return;
    }
    for i in 0..t.len() {
        let x = t.x(i) - t.x0;
        if x >= length_m {
            break;
        }
        let w = 0.5 * (1.0 - (std::f64::consts::PI * x / length_m).cos());
        for c in [&mut t.lat_left, &mut t.lat_right, &mut t.vert_left, &mut t.vert_right] {
            c[i] *= w;
        }
    }
}

fn grow(d: &mut Defect, by: f64) {
    match d {
        Defect::Dip { depth_mm, .. } | Defect::Twist { depth_mm, .. } => *depth_mm += by,
        Defect::LateralKink { amplitude_mm, .. } => *amplitude_mm += by,
    }
}

/// What a scenario run produced.
#[derive(Debug, Default)]
pub struct Generated {
    pub recordings: Vec<PathBuf>,
    pub tracks: Vec<PathBuf>,
}

/// The run configuration the simulator takes for one scenario run.
pub fn run_config(s: &Scenario, r: &RunSpec, vehicle: &VehicleSpec) -> RunConfig {
    let line = s.lines.iter().find(|l| l.id == r.line).expect("checked line");
    let (start, length) = if r.direction == "decreasing" {
        let start = r.start_m.unwrap_or(line.length_m - 50.0);
        (start, r.length_m.unwrap_or(start - 30.0))
    } else {
        let start = r.start_m.unwrap_or(30.0);
        (start, r.length_m.unwrap_or(line.length_m - start - 50.0))
    };
    RunConfig {
        speed_mps: r.speed_mps,
        speed_points: r.speed_points.clone(),
        start_m: start,
        length_m: length,
        sample_rate_hz: r.sample_rate_hz,
        passengers: r.passengers.unwrap_or(vehicle.passengers),
        extra_mass_kg: r.extra_mass_kg,
        sensors: vehicle.sensors.clone(),
        layout: vehicle.layout.clone(),
        noise_ug_rthz: r.noise_ug_rthz,
        odometry_scale_error: r.odometry_scale_error,
        odometry_jitter_m: r.odometry_jitter_m,
        seed: r.seed,
        vehicle_id: vehicle.id.clone(),
        line: r.line.clone(),
        direction: r.direction.clone(),
        date: r.date.clone(),
        run_id: r.run_id.clone().unwrap_or_default(),
        track: r.track.clone(),
        leading_end: r.leading_end.clone(),
        ..RunConfig::default()
    }
}

/// Format of the `_scenario.json` marker of a simulated fleet.
pub const FLEET_FORMAT: &str = "fleetgeom-fleet/1";

/// The marker's text: the scenario as read (its whole definition, so the
/// fleet says what made it), deterministic like everything else.
fn fleet_marker(s: &Scenario) -> Result<String, ScenarioError> {
    let marker = serde_json::json!({
        "format": FLEET_FORMAT,
        "scenario": s.name,
        "nights": s.nights(),
        "runs": s.all_runs().len(),
        "definition": s,
    });
    let mut text = serde_json::to_string_pretty(&marker).map_err(|e| ScenarioError::Invalid(e.to_string()))?;
    text.push('\n');
    Ok(text)
}

/// Simulates every run of a scenario into a Fleet dataset at `out`, with the
/// tracks under `out/_tracks/`, line geometry in `out/_lines.json` and the
/// marker `out/_scenario.json` (the leading underscore keeps dataset readers
/// such as pyarrow from taking them for data files). `out` must be new,
/// empty or a fleet of ours (`data::outputs::check_ours`, which also knows a
/// fleet made before the marker existed); the marker is written
/// first, so an interrupted run leaves a folder still known as ours.
/// `progress` counts the runs as they finish.
pub fn generate(s: &Scenario, out: &Path, progress: &dyn Progress) -> Result<Generated, ScenarioError> {
    // a Scenario may also be built or edited in code: its ids become paths
    s.check().map_err(ScenarioError::Invalid)?;
    check_ours(out, FolderKind::Fleet)?;
    crate::data::table::write_bytes_atomic(&out.join(FolderKind::Fleet.marker()), fleet_marker(s)?.as_bytes())?;
    let nights = s.nights();
    let vehicles = vehicle_params(s)?;
    let tracks = tracks_of(s, &nights)?;
    let mut gen = Generated::default();
    for ((line, track, k), t) in &tracks {
        let name = format!("{}_{}.parquet", crate::data::line_track_stem(line, track), nights[*k]);
        let p = out.join("_tracks").join(name);
        write_track(&p, t)?;
        gen.tracks.push(p);
    }
    let geometry: BTreeMap<&str, &Vec<[f64; 2]>> = s
        .lines
        .iter()
        .filter_map(|l| l.geometry.as_ref().map(|g| (l.id.as_str(), g)))
        .collect();
    if !geometry.is_empty() {
        let json = serde_json::to_string_pretty(&geometry).map_err(|e| ScenarioError::Invalid(e.to_string()))?;
        crate::data::table::write_bytes_atomic(&out.join("_lines.json"), json.as_bytes())?;
    }
    let runs = s.all_runs();
    progress.start("simulating", Some(runs.len() as u64));
    let results: Vec<Result<PathBuf, ScenarioError>> = runs
        .par_iter()
        .map(|r| {
            let rec = simulate_one(s, r, &nights, &tracks, &vehicles)?;
            let p = write_to_fleet(out, &rec)?;
            progress.advance(1);
            Ok(p)
        })
        .collect();
    progress.finish();
    for r in results {
        gen.recordings.push(r?);
    }
    Ok(gen)
}

/// Written into a fleet by [`ensure_fleet`] once every run is simulated:
/// the fleet marker's text again, so a folder whose build was interrupted
/// (the marker is written first) is told from a finished one.
pub const FLEET_FINISHED: &str = "_finished.json";

/// Makes `out` hold scenario `s`'s finished fleet, simulating it only when
/// needed: a folder already holding it (its marker and [`FLEET_FINISHED`]
/// both describe `s`) is kept as it is and `None` returned; a missing or
/// empty folder is simulated into ([`generate`]) and the files returned;
/// anything else, an interrupted build included, is refused untouched.
pub fn ensure_fleet(s: &Scenario, out: &Path, progress: &dyn Progress) -> Result<Option<Generated>, ScenarioError> {
    let marker = fleet_marker(s)?;
    let holds = |name: &str| std::fs::read_to_string(out.join(name)).is_ok_and(|t| t == marker);
    if holds(FolderKind::Fleet.marker()) && holds(FLEET_FINISHED) {
        return Ok(None);
    }
    let empty = match std::fs::read_dir(out) {
        Ok(mut rd) => rd.next().is_none(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => true,
        Err(_) => false,
    };
    if !empty {
        return Err(ScenarioError::NotFinished {
            path: out.to_path_buf(),
            scenario: s.name.clone(),
        });
    }
    let generated = generate(s, out, progress)?;
    crate::data::table::write_bytes_atomic(&out.join(FLEET_FINISHED), marker.as_bytes())?;
    Ok(Some(generated))
}

/// Total distance of the scenario's runs, km (each run's `length_m`).
pub fn run_km(s: &Scenario) -> f64 {
    s.all_runs()
        .iter()
        .map(|r| {
            let v = s.vehicles.iter().find(|v| v.id == r.vehicle).expect("checked vehicle");
            run_config(s, r, v).length_m / 1000.0
        })
        .sum()
}

/// Simulates, in memory, the scenario's runs for which `keep` holds, in run
/// order, each named by its run id; `progress` counts them as they finish.
pub fn simulate_runs(
    s: &Scenario,
    keep: &(dyn Fn(&RunSpec) -> bool + Sync),
    progress: &dyn Progress,
) -> Result<Vec<(String, Recording)>, ScenarioError> {
    s.check().map_err(ScenarioError::Invalid)?;
    let nights = s.nights();
    let vehicles = vehicle_params(s)?;
    let tracks = tracks_of(s, &nights)?;
    let runs: Vec<RunSpec> = s.all_runs().into_iter().filter(|r| keep(r)).collect();
    progress.start("simulating", Some(runs.len() as u64));
    let recs: Result<Vec<_>, ScenarioError> = runs
        .par_iter()
        .map(|r| {
            let rec = simulate_one(s, r, &nights, &tracks, &vehicles)?;
            progress.advance(1);
            Ok((r.run_id.clone().unwrap_or_default(), rec))
        })
        .collect();
    progress.finish();
    recs
}

fn vehicle_params(s: &Scenario) -> Result<BTreeMap<String, VehicleParams>, ScenarioError> {
    s.vehicles
        .iter()
        .map(|v| {
            let p = preset(&v.preset).map_err(|source| ScenarioError::Vehicle {
                vehicle: v.id.clone(),
                source,
            })?;
            Ok((v.id.clone(), p))
        })
        .collect()
}

/// Track key: (line id, track id, night index).
type TrackKey = (String, String, usize);

/// The track id of a run (`1` when it names none).
fn run_track(r: &RunSpec) -> &str {
    r.track.as_deref().unwrap_or("1")
}

/// Every track some run is on (and track `1` of every line), on every
/// night.
fn tracks_of(s: &Scenario, nights: &[String]) -> Result<BTreeMap<TrackKey, Track>, ScenarioError> {
    let mut wanted: BTreeSet<(String, String)> = s.lines.iter().map(|l| (l.id.clone(), "1".to_string())).collect();
    wanted.extend(s.all_runs().iter().map(|r| (r.line.clone(), run_track(r).to_string())));
    let mut tracks = BTreeMap::new();
    for (line_id, track_id) in wanted {
        let line = s.line(&line_id).expect("checked line");
        for k in 0..nights.len() {
            tracks.insert((line_id.clone(), track_id.clone(), k), s.track_of(line, &track_id, k)?);
        }
    }
    Ok(tracks)
}

fn simulate_one(
    s: &Scenario,
    r: &RunSpec,
    nights: &[String],
    tracks: &BTreeMap<TrackKey, Track>,
    vehicles: &BTreeMap<String, VehicleParams>,
) -> Result<Recording, ScenarioError> {
    let v = s.vehicles.iter().find(|v| v.id == r.vehicle).expect("checked vehicle");
    let night = nights.iter().position(|n| *n == r.date).expect("night of run");
    let track = &tracks[&(r.line.clone(), run_track(r).to_string(), night)];
    let cfg = run_config(s, r, v);
    simulate(track, &vehicles[&v.id], &cfg).map_err(|source| ScenarioError::Sim {
        run: cfg.run_id.clone(),
        source,
    })
}

#[cfg(test)]
mod tests;
