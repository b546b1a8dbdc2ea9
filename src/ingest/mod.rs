//! `fleetgeom ingest`: raw logger runs (DESIGN.md "Raw run") in, recordings
//! of a Fleet dataset out, each placed on one track of the network. A run
//! goes through five stages:
//!
//! 1. **clock** (`clock`): the logger's clock against GNSS time, offset and
//!    drift, robust to wrong stamps;
//! 2. **resampling** (`resample`): the IMU onto a uniform grid with a
//!    band-limited kernel, single dropped samples filled, longer gaps split
//!    off so that no sample is invented;
//! 3. **positioning** (`position`): the fixes matched to the network with
//!    its topology, then smoothed along the chosen path with the speed and
//!    the odometer, so that a tunnel is bridged;
//! 4. **mounting** (`mounting`): each sensor's rotation off its nominal from
//!    gravity and the accelerations the motion implies, after the leading
//!    end is read from the sign of the longitudinal force against dv/dt;
//! 5. **writing**: the channels in the travel frame, 1 g off the vertical,
//!    `x` at the leading wheelset, one recording per stretch on one track.
//!
//! A run that reverses is cut at its standstills into legs first
//! (`reversal`), and each leg goes through the stages on its own.
//!
//! Layer: workflows (ingest). May import the domain (vehicle presets) and
//! the data layer; nothing above.

pub mod clock;
pub mod mounting;
pub mod position;
mod report;
pub mod resample;
pub mod reversal;

use report::Lap;
pub use report::{IngestSummary, PieceReport, RunReport, StageSeconds};

use crate::batch::{Failure, Progress};
use crate::data::footprint::{read_shape, FileShape, MemoryError, MemoryNeed};
use crate::data::network::Network;
use crate::data::raw::{find_raw_runs, mat_mul, read_raw_run, Mat3, RawRun};
use crate::data::{write_to_fleet, DataError, Recording, RecordingMeta, SensorPosition};
use position::{AlongAcc, Fix, Odometer, Placement, PositionParams};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Standard gravity, m/s^2 (the value a logger's specific force is taken
/// against; CGPM 1901).
pub const GRAVITY: f64 = 9.806_65;

/// How runs are ingested.
#[derive(Debug, Clone, PartialEq)]
pub struct IngestParams {
    /// Output sample rate, Hz; None: the logger's own, rounded to 1 Hz.
    pub rate_hz: Option<f64>,
    /// A stretch or a piece on one track shorter than this is left out, s.
    pub min_piece_s: f64,
    /// A fix farther than this from every track is off the network, m.
    pub max_offset_m: f64,
    /// The memory the job may use, bytes (`--max-memory`).
    pub memory_limit: u64,
}

impl Default for IngestParams {
    fn default() -> Self {
        IngestParams {
            rate_hz: None,
            min_piece_s: 10.0,
            max_offset_m: 50.0,
            memory_limit: u64::MAX,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("{dir}: {what}")]
    Run { dir: PathBuf, what: String },
}

fn run_error(dir: &Path, what: impl std::fmt::Display) -> IngestError {
    IngestError::Run {
        dir: dir.to_path_buf(),
        what: what.to_string(),
    }
}

/// Ingests every raw run under `raw` into the fleet folder `fleet`, runs in
/// parallel; a run that fails is listed with its reason and the rest go on.
/// The runs' memory is estimated from their IMU tables' sizes first, and a
/// job over `p.memory_limit` is refused before anything is read.
pub fn ingest_all(
    network: &Network,
    raw: &Path,
    fleet: &Path,
    p: &IngestParams,
    progress: &dyn Progress,
) -> Result<IngestSummary, MemoryError> {
    let (dirs, passed_over) = find_raw_runs(raw);
    memory_need(&dirs).check("ingest", p.memory_limit)?;
    let (dirs, clashes) = one_per_recording_name(dirs);
    progress.start("ingesting raw runs", Some(dirs.len() as u64));
    let results: Vec<(PathBuf, Result<Vec<RunReport>, IngestError>)> = dirs
        .par_iter()
        .map(|d| {
            let r = ingest_run(network, d, fleet, p);
            progress.advance(1);
            (d.clone(), r)
        })
        .collect();
    progress.finish();
    let mut summary = IngestSummary {
        skipped: passed_over
            .into_iter()
            .map(|(path, reason)| Failure { path, reason })
            .collect(),
        failed: clashes,
        ..IngestSummary::default()
    };
    for (dir, r) in results {
        match r {
            Ok(reports) => summary.runs.extend(reports),
            Err(e) => summary.failed.push(Failure {
                path: dir,
                reason: e.to_string(),
            }),
        }
    }
    Ok(summary)
}

/// Keeps the first of the runs whose recordings would have the same name
/// (the same date, vehicle and run id in `run.json`; a fleet's file is
/// `line=/date=/vehicle=/<run_id>.parquet`), so that no run's recording is
/// written over another's; the others are listed as failed. A run whose
/// run.json cannot be read is kept, to fail with its reason.
fn one_per_recording_name(dirs: Vec<PathBuf>) -> (Vec<PathBuf>, Vec<Failure>) {
    let mut first: BTreeMap<(String, String, String), PathBuf> = BTreeMap::new();
    let mut kept = Vec::new();
    let mut clashes = Vec::new();
    for d in dirs {
        let Ok(info) = crate::data::raw::read_run_info(&d.join(crate::data::raw::RUN_JSON)) else {
            kept.push(d);
            continue;
        };
        let key = (info.date, info.vehicle_id, info.run_id);
        match first.get(&key) {
            Some(other) => clashes.push(Failure {
                reason: format!(
                    "the same date, vehicle and run id as {}: its recordings would be written over that run's",
                    other.display()
                ),
                path: d,
            }),
            None => {
                first.insert(key, d.clone());
                kept.push(d);
            }
        }
    }
    (kept, clashes)
}

/// Bytes held per IMU value while a run is ingested: the value as read,
/// its resampled and travel-frame copies, the moving means of the mounting
/// fit and the recordings' own copies (measured peaks are below this).
const BYTES_PER_IMU_VALUE: f64 = 48.0;
/// Bytes per IMU row beyond its values: the grid's times, the placement
/// (path position, speed, uncertainty, address) and the chainage.
const BYTES_PER_IMU_ROW: f64 = 120.0;
/// A CSV number takes at least this many bytes of text (digits and a comma).
const MIN_CSV_BYTES_PER_VALUE: f64 = 4.0;

/// The job's peak: the runs are ingested as many at a time as there are
/// worker threads, so the largest such set is held at once. A run whose
/// IMU table cannot be sized is left to fail when it is read.
fn memory_need(dirs: &[PathBuf]) -> MemoryNeed {
    let mut need = MemoryNeed::default();
    let mut costs: Vec<f64> = Vec::new();
    for d in dirs {
        let Some((shape, bytes)) = imu_cost(d) else { continue };
        need.add(&shape, bytes);
        costs.push(bytes);
    }
    costs.sort_by(|a, b| b.total_cmp(a));
    need.held(costs.iter().take(rayon::current_num_threads()).sum());
    need
}

fn imu_cost(dir: &Path) -> Option<(FileShape, f64)> {
    let parquet = dir.join("imu.parquet");
    let shape = if parquet.is_file() {
        read_shape(&parquet).ok()?
    } else {
        // a CSV's rows, at most: its size over the shortest row its
        // header allows
        use std::io::{BufRead, Read};
        let csv = dir.join("imu.csv");
        let bytes = std::fs::metadata(&csv).ok()?.len() as f64;
        let mut header = String::new();
        std::io::BufReader::new(std::fs::File::open(&csv).ok()?)
            .take(1 << 16)
            .read_line(&mut header)
            .ok()?;
        let columns: Vec<String> = header.trim().split(',').map(|c| c.trim().to_string()).collect();
        FileShape {
            rows: (bytes / (MIN_CSV_BYTES_PER_VALUE * columns.len() as f64)) as u64,
            path: csv,
            float_columns: columns,
            chainage: None,
            sample_rate_hz: None,
        }
    };
    let values = shape.rows as f64 * shape.float_columns.len().max(1) as f64;
    let bytes = BYTES_PER_IMU_VALUE * values + BYTES_PER_IMU_ROW * shape.rows as f64;
    Some((shape, bytes))
}

/// Ingests the raw run in `dir` into `fleet`: one report per leg (a run
/// that reverses is ingested leg by leg, `reversal`), the run's recordings
/// numbered across its legs.
pub fn ingest_run(
    network: &Network,
    dir: &Path,
    fleet: &Path,
    p: &IngestParams,
) -> Result<Vec<RunReport>, IngestError> {
    let mut lap = Lap::start();
    let raw = read_raw_run(dir)?;
    let read = lap.next();
    let cuts = reversal::reversals(&raw.gnss);
    // the legs own their rows: the run is not held twice
    let legs = reversal::legs(raw, &cuts);
    let mut placed = Vec::with_capacity(legs.len());
    for (i, leg) in legs.iter().enumerate() {
        let leg_placed = place_run(network, leg, p, &mut lap).map_err(|e| match e {
            IngestError::Run { dir, what } if legs.len() > 1 => IngestError::Run {
                dir,
                what: format!("leg {} of {} (the run reverses): {what}", i + 1, legs.len()),
            },
            e => e,
        })?;
        placed.push(leg_placed);
    }
    let pieces: usize = placed.iter().map(|p| p.pieces.len()).sum();
    let mut reports = Vec::with_capacity(legs.len());
    let mut k = 0;
    for (i, (leg, placed)) in legs.iter().zip(&placed).enumerate() {
        let mut report = placed.report.clone();
        report.leg = i + 1;
        report.legs = legs.len();
        for piece in &placed.pieces {
            let rec = placed.recording(network, leg, piece, k, pieces);
            let path = write_to_fleet(fleet, &rec)?;
            report.pieces.push(PieceReport::of(&rec, path));
            k += 1;
        }
        reports.push(report);
    }
    reports[0].stage_s.read = read;
    if let Some(last) = reports.last_mut() {
        last.stage_s.write = lap.next();
    }
    Ok(reports)
}

/// One stretch of samples on one track, in one direction.
#[derive(Debug, Clone, PartialEq)]
struct Piece {
    /// Grid samples `from..to` of the run.
    from: usize,
    to: usize,
    track: usize,
    increasing: bool,
}

/// A run on its grid and on the network, before it is written.
struct PlacedRun {
    rate_hz: f64,
    /// Seconds since 1970 of each grid sample.
    utc: Vec<f64>,
    /// Chainage of the leading wheelset, m, and its track.
    x: Vec<f64>,
    speed: Vec<f64>,
    /// Travel-frame channels by name (`acc_lon_left`, ...).
    channels: BTreeMap<String, Vec<f64>>,
    /// Sensor positions in the travel frame, by travel-frame name.
    sensors: BTreeMap<String, SensorPosition>,
    leading_end: &'static str,
    mounting_json: String,
    pieces: Vec<Piece>,
    report: RunReport,
}

/// All stages but writing.
fn place_run(network: &Network, raw: &RawRun, p: &IngestParams, lap: &mut Lap) -> Result<PlacedRun, IngestError> {
    let dir = raw.dir.as_path();
    let info = &raw.info;
    let vehicle = crate::vehicle::preset(&info.vehicle_type).map_err(|e| run_error(dir, e))?;
    let lead_m = vehicle.geometry.semi_bogie_spacing + vehicle.geometry.semi_wheelbase;

    // 1. the logger's clock on GNSS time
    let g = &raw.gnss;
    let clock = clock::fit_clock(&g.t, &g.utc_s).map_err(|e| run_error(dir, format!("gnss clock: {e}")))?;
    let base = clock.to_utc(raw.imu.t[0]).floor();
    let imu_tau: Vec<f64> = raw.imu.t.iter().map(|t| clock.to_utc(*t) - base).collect();
    let mut stage_s = StageSeconds {
        clock: lap.next(),
        ..StageSeconds::default()
    };

    // 2. the uniform grid
    let rate_hz = match p.rate_hz {
        Some(r) => r,
        None => resample::nominal_rate(&raw.imu.t)
            .map_err(|e| run_error(dir, e))?
            .round(),
    };
    let plan = resample::plan(&imu_tau, rate_hz, p.min_piece_s).map_err(|e| run_error(dir, e))?;
    stage_s.resample = lap.next();
    if plan.stretches.is_empty() {
        return Err(run_error(
            dir,
            format!("no stretch of the IMU's rows lasts {} s without a gap", p.min_piece_s),
        ));
    }
    let times: Vec<f64> = plan
        .stretches
        .iter()
        .flat_map(|s| (0..s.len).map(move |k| s.start + k as f64 / rate_hz))
        .collect();
    let stretch_of: Vec<usize> = plan
        .stretches
        .iter()
        .enumerate()
        .flat_map(|(i, s)| std::iter::repeat_n(i, s.len))
        .collect();

    // 3. on the network
    let fixes: Vec<Fix> = (0..g.t.len())
        .map(|i| Fix {
            t: clock.to_utc(g.t[i]) - base,
            lon: if g.fix[i] > 0 { g.lon[i] } else { f64::NAN },
            lat: if g.fix[i] > 0 { g.lat[i] } else { f64::NAN },
            quality: g.fix[i],
            hdop: g.hdop.as_ref().map_or(f64::NAN, |h| h[i]),
            speed_mps: g.speed_mps[i],
        })
        .collect();
    let with_fix = fixes.iter().filter(|f| f.quality > 0).count();
    let odo_tau: Option<Vec<f64>> = raw
        .odometer
        .as_ref()
        .map(|o| o.t.iter().map(|t| clock.to_utc(*t) - base).collect());
    let odometer = raw.odometer.as_ref().zip(odo_tau.as_ref()).map(|(o, t)| Odometer {
        t,
        distance_m: &o.distance_m,
    });
    let params = PositionParams {
        max_offset_m: p.max_offset_m,
        ..PositionParams::default()
    };
    let placement = position::place(network, &fixes, odometer, None::<AlongAcc>, &times, &params)
        .map_err(|e| run_error(dir, format!("positioning: {e}")))?;
    // the lap holds both halves; the placement says where matching ended
    let positioning = lap.next();
    stage_s.matching = placement.matching_s.min(positioning);
    stage_s.smoothing = positioning - stage_s.matching;

    // 4. the sensors' axes on the grid, the leading end and the mounting
    let forces = resample_forces(raw, &imu_tau, &plan, rate_hz);
    stage_s.resample += lap.next();
    let a_travel = along_acceleration(&placement, &stretch_of, rate_hz);
    let a_left = left_acceleration(network, &placement);
    let first = info
        .sensors
        .keys()
        .next()
        .ok_or_else(|| run_error(dir, "run.json names no sensor"))?;
    let u = leading_sign(
        &info.sensors[first].rotation,
        &forces[first],
        &a_travel,
        &stretch_of,
        rate_hz,
    )
    .ok_or_else(|| {
        run_error(
            dir,
            "the leading end cannot be told: the run never speeds up or slows down enough",
        )
    })?;
    let half = (rate_hz / 2.0).round().max(1.0) as usize;
    let mut channels = BTreeMap::new();
    let mut sensors = BTreeMap::new();
    let mut mounting_deg = BTreeMap::new();
    let mut yaw_kept = Vec::new();
    for (name, mount) in &info.sensors {
        let f = &forces[name];
        let (m, yaw_estimated) = estimate_mounting(&mount.rotation, f, &a_travel, &a_left, u, &stretch_of, half)
            .map_err(|e| run_error(dir, format!("sensor `{name}`: {e}")))?;
        if !yaw_estimated {
            yaw_kept.push(name.clone());
        }
        let r = mat_mul(&mount.rotation, &m.deviation);
        let travel_name = travel_name(name, u);
        let [lon, lat, vert] = travel_channels(&r, f, u);
        channels.insert(format!("acc_lon_{travel_name}"), lon);
        channels.insert(format!("acc_lat_{travel_name}"), lat);
        channels.insert(format!("acc_vert_{travel_name}"), vert);
        let [x, y, z] = mount.position;
        sensors.insert(travel_name, SensorPosition::from([u * x, u * y, z]));
        mounting_deg.insert(name.clone(), m.angles_deg);
    }

    // 5. the leading wheelset's chainage, and the pieces on one track
    let ahead_m = lead_m - u * info.antenna[0];
    let located: Vec<(usize, f64)> = placement.s.iter().map(|s| placement.path.locate(s + ahead_m)).collect();
    let x: Vec<f64> = located
        .iter()
        .map(|(leg, along)| {
            let t = &network.tracks[placement.path.legs[*leg].track];
            1000.0 * t.km_start + along
        })
        .collect();
    let min_len = (p.min_piece_s * rate_hz).ceil() as usize;
    let (pieces, short) = split_pieces(&located, &stretch_of, &placement, min_len);
    if pieces.is_empty() {
        return Err(run_error(
            dir,
            format!("no stretch of {} s on one track of the network", p.min_piece_s),
        ));
    }
    let sigma = placement.sigma_m.clone();
    let report = RunReport::new(
        raw,
        &clock,
        &plan,
        with_fix as f64 / fixes.len().max(1) as f64,
        &sigma,
        &mounting_deg,
        if u > 0.0 { "A" } else { "B" },
        short,
    );
    stage_s.mounting = lap.next();
    let report = RunReport {
        yaw_kept,
        stage_s,
        ..report
    };
    Ok(PlacedRun {
        rate_hz,
        utc: times.iter().map(|t| t + base).collect(),
        x,
        speed: placement.v.iter().map(|v| v.abs()).collect(),
        channels,
        sensors,
        leading_end: if u > 0.0 { "A" } else { "B" },
        mounting_json: serde_json::to_string(&mounting_deg).unwrap_or_default(),
        pieces,
        report,
    })
}

impl PlacedRun {
    /// Piece `k` of the run's `pieces` (over all its legs) as a recording
    /// (`<run_id>` when the run is one piece, `<run_id>.<k>` from 1
    /// otherwise).
    fn recording(&self, network: &Network, raw: &RawRun, piece: &Piece, k: usize, pieces: usize) -> Recording {
        let info = &raw.info;
        let track = &network.tracks[piece.track];
        let range = piece.from..piece.to;
        let run_id = if pieces == 1 {
            info.run_id.clone()
        } else {
            format!("{}.{}", info.run_id, k + 1)
        };
        let t0 = self.utc[piece.from];
        Recording {
            meta: RecordingMeta {
                sample_rate_hz: self.rate_hz,
                vehicle_id: info.vehicle_id.clone(),
                vehicle_type: info.vehicle_type.clone(),
                mass_kg: info.mass_kg,
                line: track.line.clone(),
                direction: if piece.increasing { "increasing" } else { "decreasing" }.into(),
                date: info.date.clone(),
                run_id,
                sensors: self.sensors.clone(),
                track: Some(track.track.clone()),
                leading_end: Some(self.leading_end.into()),
                start_utc: Some(rfc3339(t0)),
                mounting: Some(self.mounting_json.clone()),
            },
            t: (0..piece.to - piece.from).map(|i| i as f64 / self.rate_hz).collect(),
            x: self.x[range.clone()].to_vec(),
            x_reported: None,
            speed: self.speed[range.clone()].to_vec(),
            acc: self
                .channels
                .iter()
                .map(|(n, v)| (n.clone(), v[range.clone()].to_vec()))
                .collect(),
            truth: None,
        }
    }
}

/// Seconds since 1970 as RFC 3339 UTC, to the millisecond.
pub fn rfc3339(utc_s: f64) -> String {
    let ms = (utc_s * 1000.0).round() as i64;
    chrono::DateTime::from_timestamp_millis(ms)
        .map(|d| d.to_rfc3339_opts(chrono::SecondsFormat::Millis, true))
        .unwrap_or_default()
}

/// Every sensor's three axes on the grid, stretch after stretch (the
/// interpolation weights computed once per stretch for all the axes).
fn resample_forces(
    raw: &RawRun,
    imu_tau: &[f64],
    plan: &resample::ResamplePlan,
    rate_hz: f64,
) -> BTreeMap<String, [Vec<f64>; 3]> {
    let names: Vec<&String> = raw.imu.axes.keys().collect();
    let columns: Vec<&[f64]> = raw
        .imu
        .axes
        .values()
        .flat_map(|a| a.iter().map(Vec::as_slice))
        .collect();
    let per_stretch: Vec<Vec<Vec<f64>>> = plan
        .stretches
        .par_iter()
        .map(|s| resample::resample_channels(imu_tau, &columns, s, rate_hz))
        .collect();
    let mut out = BTreeMap::new();
    for (k, name) in names.iter().enumerate() {
        let axis = |a: usize| -> Vec<f64> { per_stretch.iter().flat_map(|s| s[3 * k + a].iter().copied()).collect() };
        out.insert((*name).clone(), [axis(0), axis(1), axis(2)]);
    }
    out
}

/// The along-track acceleration the smoothed motion implies (dv/dt,
/// central differences within each stretch), m/s^2.
fn along_acceleration(pl: &Placement, stretch_of: &[usize], rate_hz: f64) -> Vec<f64> {
    let n = pl.v.len();
    (0..n)
        .map(|i| {
            let lo = if i > 0 && stretch_of[i - 1] == stretch_of[i] {
                i - 1
            } else {
                i
            };
            let hi = if i + 1 < n && stretch_of[i + 1] == stretch_of[i] {
                i + 1
            } else {
                i
            };
            if hi == lo {
                0.0
            } else {
                (pl.v[hi] - pl.v[lo]) * rate_hz / (hi - lo) as f64
            }
        })
        .collect()
}

/// The centripetal acceleration towards the travel frame's left, v^2 x
/// curvature, the curvature from the track's heading 10 m either side.
fn left_acceleration(network: &Network, pl: &Placement) -> Vec<f64> {
    pl.s.iter()
        .zip(&pl.v)
        .map(|(s, v)| {
            let (leg, along) = pl.path.locate(*s);
            let l = &pl.path.legs[leg];
            let h = |a: f64| network.heading(l.track, a);
            let mut dpsi = h(along + 10.0) - h(along - 10.0);
            dpsi = (dpsi + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
            // heading turns clockwise; a left curve in the travel direction
            // turns it anticlockwise along the travel
            let kappa_left = -l.sign * dpsi / 20.0;
            v * v * kappa_left
        })
        .collect()
}

/// +1 when end A leads, -1 when end B does: the car body's x force (from
/// the nominal mounting) follows dv/dt with end A leading and opposes it
/// with end B. Both are averaged over 5 s, which leaves the slow changes of
/// speed and takes out the vibration; None when the run's speed changes
/// too little to tell (under 0.02 m/s^2 rms, or a correlation under 0.5).
fn leading_sign(
    nominal: &Mat3,
    f: &[Vec<f64>; 3],
    a_travel: &[f64],
    stretch_of: &[usize],
    rate_hz: f64,
) -> Option<f64> {
    let half = (2.5 * rate_hz).round().max(1.0) as usize;
    let fx: Vec<f64> = (0..a_travel.len())
        .map(|i| nominal[0][0] * f[0][i] + nominal[0][1] * f[1][i] + nominal[0][2] * f[2][i])
        .collect();
    let fx = mean_within(&fx, stretch_of, half);
    let a = mean_within(a_travel, stretch_of, half);
    let ma = a.iter().sum::<f64>() / a.len() as f64;
    let mf = fx.iter().sum::<f64>() / fx.len() as f64;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(&fx) {
        sxy += (x - ma) * (y - mf);
        sxx += (x - ma) * (x - ma);
        syy += (y - mf) * (y - mf);
    }
    let rms_a = (sxx / a.len() as f64).sqrt();
    let corr = sxy / (sxx * syy).sqrt();
    (rms_a > 0.02 && corr.abs() > 0.5).then_some(corr.signum())
}

/// Moving means that do not reach across stretches.
fn mean_within(x: &[f64], stretch_of: &[usize], half: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(x.len());
    let mut from = 0;
    while from < x.len() {
        let to = from
            + stretch_of[from..]
                .iter()
                .take_while(|s| **s == stretch_of[from])
                .count();
        out.extend(mounting::moving_mean(&x[from..to], half));
        from = to;
    }
    out
}

/// The mounting of one sensor from its low-passed force against the body
/// force the motion implies, sampled every half second, and whether its
/// yaw was estimated: a run without enough speed change (or curve) to fix
/// yaw gets its tilt from gravity alone, yaw kept at the nominal.
fn estimate_mounting(
    nominal: &Mat3,
    f: &[Vec<f64>; 3],
    a_travel: &[f64],
    a_left: &[f64],
    u: f64,
    stretch_of: &[usize],
    half: usize,
) -> Result<(mounting::Mounting, bool), mounting::MountingError> {
    let fs: Vec<Vec<f64>> = f.iter().map(|c| mean_within(c, stretch_of, half)).collect();
    let ax = mean_within(a_travel, stretch_of, half);
    let ay = mean_within(a_left, stretch_of, half);
    let step = half.max(1);
    let mut body = Vec::new();
    let mut sensor = Vec::new();
    for i in (0..ax.len()).step_by(step) {
        // near a stretch's ends the means are one-sided: left out
        let inside = i >= half
            && i + half < ax.len()
            && stretch_of[i - half] == stretch_of[i]
            && stretch_of[i + half] == stretch_of[i];
        if inside {
            body.push([u * ax[i], u * ay[i], GRAVITY]);
            sensor.push([fs[0][i], fs[1][i], fs[2][i]]);
        }
    }
    match mounting::estimate(nominal, &body, &sensor) {
        Err(mounting::MountingError::YawNotObservable { .. }) => {
            mounting::estimate_tilt(nominal, &sensor).map(|m| (m, false))
        }
        other => other.map(|m| (m, true)),
    }
}

/// `[lon, lat, vert]` in the travel frame from a sensor's axes: body force
/// `r f`, then x and y turned with the direction of travel, 1 g off z.
fn travel_channels(r: &Mat3, f: &[Vec<f64>; 3], u: f64) -> [Vec<f64>; 3] {
    let n = f[0].len();
    let mut out = [Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n)];
    for ((x, y), z) in f[0].iter().zip(&f[1]).zip(&f[2]) {
        let b = |row: usize| r[row][0] * x + r[row][1] * y + r[row][2] * z;
        out[0].push(u * b(0));
        out[1].push(u * b(1));
        out[2].push(b(2) - GRAVITY);
    }
    out
}

/// A sensor's name in the travel frame: with end B leading, left is right.
fn travel_name(name: &str, u: f64) -> String {
    match (name, u < 0.0) {
        ("left", true) => "right".into(),
        ("right", true) => "left".into(),
        _ => name.into(),
    }
}

/// Splits the grid into pieces on one leg of the path within one stretch;
/// pieces shorter than `min_len` samples are left out and counted.
fn split_pieces(located: &[(usize, f64)], stretch_of: &[usize], pl: &Placement, min_len: usize) -> (Vec<Piece>, usize) {
    let mut pieces = Vec::new();
    let mut short = 0;
    let mut from = 0;
    while from < located.len() {
        let key = (located[from].0, stretch_of[from]);
        let to = from
            + located[from..]
                .iter()
                .zip(&stretch_of[from..])
                .take_while(|(l, s)| (l.0, **s) == key)
                .count();
        if to - from >= min_len {
            let leg = &pl.path.legs[key.0];
            pieces.push(Piece {
                from,
                to,
                track: leg.track,
                increasing: leg.sign > 0.0,
            });
        } else {
            short += 1;
        }
        from = to;
    }
    (pieces, short)
}
