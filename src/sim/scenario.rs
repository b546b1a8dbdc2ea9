//! Scenario files: lines (synthesized track with planted defects), vehicles,
//! and runs (listed, or drawn from a seeded schedule), simulated in parallel
//! into a Fleet dataset. The same file always gives the same bytes.

use super::{simulate, RunConfig, SimError};
use crate::data::{write_to_fleet, write_track, DataError, Recording, Track};
use crate::rng::Rng;
use crate::track::{apply_defects, synthesize, Defect, Spectrum, SynthConfig, TrackError};
use crate::vehicle::{preset, SensorSpec, VehicleError, VehicleParams};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("scenario: {0}")]
    Parse(String),
    #[error("scenario: {0}")]
    Invalid(String),
    #[error("scenario line `{line}`: {source}")]
    Track { line: String, source: TrackError },
    #[error("scenario vehicle `{vehicle}`: {source}")]
    Vehicle { vehicle: String, source: VehicleError },
    #[error("run {run}: {source}")]
    Sim { run: String, source: SimError },
    #[error(transparent)]
    Data(#[from] DataError),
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
    /// A named sensor layout (`thesis`, `both-bogies`) instead of `sensors`.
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
    #[serde(default = "default_direction")]
    pub direction: String,
    #[serde(default)]
    pub speed_mps: Option<f64>,
    #[serde(default)]
    pub speed_points: Option<Vec<[f64; 2]>>,
    /// Default: 30 m, inside the line's fade-in, where the run starts at rest.
    #[serde(default)]
    pub start_m: Option<f64>,
    /// Default: the rest of the line less 50 m.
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
    pub seed: u64,
}

fn one() -> usize {
    1
}

/// Most runs a schedule may expand to (each is a simulation of its own).
const MAX_SCHEDULED_RUNS: usize = 100_000;

impl Scenario {
    pub fn from_toml(text: &str) -> Result<Scenario, ScenarioError> {
        let s: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse(e.to_string()))?;
        s.check()?;
        Ok(s)
    }

    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        let text =
            std::fs::read_to_string(path).map_err(|e| ScenarioError::Parse(format!("{}: {e}", path.display())))?;
        Scenario::from_toml(&text).map_err(|e| ScenarioError::Parse(format!("{}: {e}", path.display())))
    }

    fn check(&self) -> Result<(), ScenarioError> {
        let bad = |m: String| Err(ScenarioError::Invalid(m));
        if self.lines.is_empty() || self.vehicles.is_empty() {
            return bad("needs at least one [[line]] and one [[vehicle]]".into());
        }
        if let Some(s) = &self.schedule {
            // all_runs() builds every scheduled run: bound the count first.
            let runs = [s.nights.len(), self.lines.len(), self.vehicles.len(), s.runs_per_night]
                .into_iter()
                .try_fold(1usize, |a, b| a.checked_mul(b));
            if runs.is_none_or(|n| n > MAX_SCHEDULED_RUNS) {
                return bad(format!(
                    "[schedule] gives {} nights x {} lines x {} vehicles x {} runs per night, \
                     more than {MAX_SCHEDULED_RUNS} runs",
                    s.nights.len(),
                    self.lines.len(),
                    self.vehicles.len(),
                    s.runs_per_night
                ));
            }
        }
        for r in self.all_runs() {
            if !self.lines.iter().any(|l| l.id == r.line) {
                return bad(format!("run on unknown line `{}`", r.line));
            }
            if !self.vehicles.iter().any(|v| v.id == r.vehicle) {
                return bad(format!("run with unknown vehicle `{}`", r.vehicle));
            }
        }
        for v in &self.vehicles {
            if v.sensors.is_some() && v.layout.is_some() {
                return bad(format!("vehicle `{}`: give `sensors` or `layout`, not both", v.id));
            }
            if let Some(l) = v
                .layout
                .as_deref()
                .filter(|l| crate::vehicle::layout_inputs(l).is_none())
            {
                return bad(format!(
                    "vehicle `{}`: unknown layout `{l}` (known: {})",
                    v.id,
                    crate::vehicle::LAYOUTS.join(", ")
                ));
            }
        }
        for l in &self.lines {
            for g in &l.growth {
                if g.defect >= l.defects.len() {
                    return bad(format!(
                        "line `{}`: growth names defect {} of {}",
                        l.id,
                        g.defect,
                        l.defects.len()
                    ));
                }
            }
        }
        if self.all_runs().is_empty() {
            return bad("no runs: give [[run]] entries or a [schedule]".into());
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
                            let start = 30.0;
                            let length = line.length_m - 80.0;
                            // Speed wanders along the run by up to +/- speed_variation.
                            let points: Vec<[f64; 2]> = (0..=4)
                                .map(|i| {
                                    let f = 1.0 + s.speed_variation * (2.0 * rng.uniform() - 1.0);
                                    [start + length * i as f64 / 4.0, speed * f]
                                })
                                .collect();
                            let pax = s.passengers[0]
                                + (rng.uniform() * (s.passengers[1] - s.passengers[0] + 1) as f64) as u32;
                            runs.push(RunSpec {
                                line: line.id.clone(),
                                vehicle: v.id.clone(),
                                date: night.clone(),
                                run_id: Some(format!("{}-{}-{}", v.id, line.id, k + 1)),
                                direction: default_direction(),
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
        let err = |source| ScenarioError::Track {
            line: line.id.clone(),
            source,
        };
        let mut t = synthesize(&SynthConfig {
            spectrum: line.spectrum,
            length_m: line.length_m,
            dx_m: line.dx_m,
            seed: line.seed,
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
        t.meta.insert("line".into(), line.id.clone());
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
    let start = r.start_m.unwrap_or(30.0);
    RunConfig {
        speed_mps: r.speed_mps,
        speed_points: r.speed_points.clone(),
        start_m: start,
        length_m: r.length_m.unwrap_or(line.length_m - start - 50.0),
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
        ..RunConfig::default()
    }
}

/// Simulates every run of a scenario into a Fleet dataset at `out`, with the
/// tracks under `out/_tracks/` and line geometry in `out/_lines.json` (the
/// leading underscore keeps dataset readers such as pyarrow from taking them
/// for data files).
/// `progress` is called once per finished run.
pub fn generate(s: &Scenario, out: &Path, progress: &(dyn Fn() + Sync)) -> Result<Generated, ScenarioError> {
    let nights = s.nights();
    let vehicles = vehicle_params(s)?;
    let tracks = tracks_of(s, &nights)?;
    let mut gen = Generated::default();
    for ((line, k), t) in &tracks {
        let p = out.join("_tracks").join(format!("{line}_{}.parquet", nights[*k]));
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
    let results: Vec<Result<PathBuf, ScenarioError>> = runs
        .par_iter()
        .map(|r| {
            let rec = simulate_one(s, r, &nights, &tracks, &vehicles)?;
            let p = write_to_fleet(out, &rec)?;
            progress();
            Ok(p)
        })
        .collect();
    for r in results {
        gen.recordings.push(r?);
    }
    Ok(gen)
}

/// Simulates, in memory, the scenario's runs for which `keep` holds, in run
/// order, each named by its run id.
pub fn simulate_runs(
    s: &Scenario,
    keep: &(dyn Fn(&RunSpec) -> bool + Sync),
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<(String, Recording)>, ScenarioError> {
    let nights = s.nights();
    let vehicles = vehicle_params(s)?;
    let tracks = tracks_of(s, &nights)?;
    let runs: Vec<RunSpec> = s.all_runs().into_iter().filter(|r| keep(r)).collect();
    runs.par_iter()
        .map(|r| {
            let rec = simulate_one(s, r, &nights, &tracks, &vehicles)?;
            progress();
            Ok((r.run_id.clone().unwrap_or_default(), rec))
        })
        .collect()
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

/// Every line's track on every night, keyed by (line id, night index).
fn tracks_of(s: &Scenario, nights: &[String]) -> Result<BTreeMap<(String, usize), Track>, ScenarioError> {
    let mut tracks = BTreeMap::new();
    for line in &s.lines {
        for k in 0..nights.len() {
            tracks.insert((line.id.clone(), k), s.track(line, k)?);
        }
    }
    Ok(tracks)
}

fn simulate_one(
    s: &Scenario,
    r: &RunSpec,
    nights: &[String],
    tracks: &BTreeMap<(String, usize), Track>,
    vehicles: &BTreeMap<String, VehicleParams>,
) -> Result<Recording, ScenarioError> {
    let v = s.vehicles.iter().find(|v| v.id == r.vehicle).expect("checked vehicle");
    let night = nights.iter().position(|n| *n == r.date).expect("night of run");
    let track = &tracks[&(r.line.clone(), night)];
    let cfg = run_config(s, r, v);
    simulate(track, &vehicles[&v.id], &cfg).map_err(|source| ScenarioError::Sim {
        run: cfg.run_id.clone(),
        source,
    })
}
