//! The raw form of a simulated run (DESIGN.md "Raw run"): what a logger on
//! the car would have written had it made the run, so that tests, the
//! benchmark and the demo can start where users start. From a simulated
//! recording (travel frame, uniform time, chainage of the leading wheelset)
//! it makes:
//!
//! - IMU rows on a logger clock with an offset and a drift, jittered
//!   sampling instants, single dropped samples and longer gaps, each sensor
//!   rotated off its nominal mounting, reading specific force with gravity;
//! - GNSS fixes of the antenna on the network with white noise and a slowly
//!   wandering bias (a first-order Gauss-Markov process per axis), tunnels
//!   without fixes, stretches of RTK fixed or float solutions, and a few
//!   wrong time stamps;
//! - an odometer whose scale is off.
//!
//! The run is laid on one track of a network from a chosen place, in either
//! direction along it, with either end of the car leading: the car's
//! dynamics do not depend on which end leads, so end B leading is the same
//! motion with the body's x and y turned round.
//!
//! Layer: domain (simulation). May import the data layer; nothing above.

use super::SimError;
use crate::data::network::{metres_per_degree, Network};
use crate::data::raw::{
    mat_mul, rotation_zyx, GnssRows, ImuRows, OdometerRows, RawRun, RunInfo, SensorMount, RAW_FORMAT,
};
use crate::data::resample::interp;
use crate::data::Recording;
use crate::rng::Rng;
use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::path::PathBuf;

/// Standard gravity, m/s^2 (CGPM 1901), the same value `ingest` removes.
const GRAVITY: f64 = 9.806_65;
/// Half-width of the interpolation kernel, input samples.
const SINC_HALF: isize = 8;

/// How the raw run is made.
#[derive(Debug, Clone, PartialEq)]
pub struct RawSpec {
    /// The network track the run is laid on, where the leading wheelset is
    /// at the recording's first sample (m along the track), and the way it
    /// runs (+1: in the track's vertex order).
    pub track: usize,
    pub along0_m: f64,
    pub sign: f64,
    /// `A` or `B`.
    pub leading_end: char,
    /// GNSS time of the recording's t = 0, s since 1970.
    pub utc0: f64,
    /// The logger: nominal IMU rate (Hz, on its own clock), its clock's
    /// reading at t = 0 and rate error (0.006: 0.6 % fast), the sampling
    /// instants' jitter (s, rms), the share of single samples dropped, and
    /// windows of the recording's time with no IMU rows at all.
    pub imu_rate_hz: f64,
    pub clock_offset_s: f64,
    pub clock_drift: f64,
    pub jitter_s: f64,
    pub drop_share: f64,
    pub gaps_s: Vec<[f64; 2]>,
    /// Accelerometer noise added to every axis, m/s^2 rms. The recording's
    /// channels already carry their sensors' noise (`noise_ug_rthz`), so
    /// the default adds none: the raw run is the same run, not a noisier one.
    pub imu_noise: f64,
    /// Each sensor's nominal mounting and its true deviation from it, as
    /// `[roll, pitch, yaw]` degrees (DESIGN.md: true = nominal Rz Ry Rx).
    pub nominal: [[f64; 3]; 3],
    pub deviation_deg: BTreeMap<String, [f64; 3]>,
    /// The antenna, m in the car-body frame.
    pub antenna: [f64; 3],
    /// GNSS: rate, fix quality written (1 single, 4 RTK fixed), white
    /// noise and wandering bias per horizontal axis (m rms) with the bias's
    /// correlation time (s), the share of rows stamped a second off, and
    /// stretches along the track without fixes (tunnels, m along).
    pub gnss_rate_hz: f64,
    pub fix: u8,
    pub gnss_noise_m: f64,
    pub gnss_bias_m: f64,
    pub bias_time_s: f64,
    pub stamp_outliers: f64,
    pub tunnels_m: Vec<[f64; 2]>,
    /// Stretches along the track where the receiver has a better solution
    /// than `fix`: `(from, to, quality)` in m along, quality 4 (RTK fixed,
    /// 2 cm) or 5 (RTK float, 0.3 m of noise and a third of the bias).
    pub rtk_m: Vec<(f64, f64, u8)>,
    /// The odometer's scale error (0.015: reads 1.5 % long); None: no odometer.
    pub odometer_scale: Option<f64>,
    pub seed: u64,
}

impl Default for RawSpec {
    fn default() -> Self {
        RawSpec {
            track: 0,
            along0_m: 0.0,
            sign: 1.0,
            leading_end: 'A',
            utc0: 1_798_761_600.0, // 2027-01-01T00:00:00Z
            imu_rate_hz: 200.0,
            clock_offset_s: 1234.5,
            clock_drift: 0.006,
            jitter_s: 0.0005,
            drop_share: 0.005,
            gaps_s: Vec::new(),
            imu_noise: 0.0,
            nominal: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            deviation_deg: BTreeMap::new(),
            antenna: [0.0, 0.0, 4.0],
            gnss_rate_hz: 10.0,
            fix: 1,
            gnss_noise_m: 1.0,
            gnss_bias_m: 0.5,
            bias_time_s: 120.0,
            stamp_outliers: 0.01,
            tunnels_m: Vec::new(),
            rtk_m: Vec::new(),
            odometer_scale: Some(0.015),
            seed: 1,
        }
    }
}

/// What the raw run hides, for scoring what `ingest` makes of it.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTruth {
    /// GNSS time of the recording's t = 0.
    pub utc0: f64,
    /// The leading wheelset's chainage on the network (km x 1000) at the
    /// recording's samples.
    pub x: Vec<f64>,
    /// The recording's sample times, s.
    pub t: Vec<f64>,
}

impl RawTruth {
    /// The true chainage at GNSS time `utc`, linear between samples (NaN
    /// outside the run).
    pub fn x_at(&self, utc: f64) -> f64 {
        interp(&self.t, &self.x, utc - self.utc0)
    }
}

/// The raw run a logger would have written for `rec` laid on `network` as
/// `spec` says, and the truth to score it against.
pub fn raw_run(rec: &Recording, network: &Network, spec: &RawSpec) -> Result<(RawRun, RawTruth), SimError> {
    let bad = |reason: String| SimError::Config {
        field: "raw".into(),
        reason,
    };
    if rec.len() < 2 || spec.track >= network.tracks.len() {
        return Err(bad(
            "a recording of two samples or more on a track of the network".into()
        ));
    }
    let u = if spec.leading_end == 'B' { -1.0 } else { 1.0 };
    // the leading wheelset from the car-body centre, as `ingest` places it
    let g = crate::vehicle::preset(&rec.meta.vehicle_type)?.geometry;
    let lead_m = g.semi_bogie_spacing + g.semi_wheelbase;
    let fs = rec.meta.sample_rate_hz;
    let duration = (rec.len() - 1) as f64 / fs;
    let mut rng = Rng::new(spec.seed);
    let places = places(rec);
    let acc_lon = derivative(&rec.speed, fs);
    let x0 = rec.x[0];
    let along_lead = |tau: f64| spec.along0_m + spec.sign * (interp(&rec.t, &rec.x, tau) - x0);
    let track = &network.tracks[spec.track];
    let truth = RawTruth {
        utc0: spec.utc0,
        x: rec
            .x
            .iter()
            .map(|x| 1000.0 * track.km_start + spec.along0_m + spec.sign * (x - x0))
            .collect(),
        t: rec.t.clone(),
    };

    // the IMU: jittered instants on the logger's clock, dropped samples, gaps
    let logger = |tau: f64| spec.clock_offset_s + (1.0 + spec.clock_drift) * tau;
    let n_imu = (duration * spec.imu_rate_hz * (1.0 + spec.clock_drift)).floor() as usize;
    let mut taus = Vec::with_capacity(n_imu);
    for k in 0..n_imu {
        let nominal = k as f64 / (spec.imu_rate_hz * (1.0 + spec.clock_drift));
        let tau = nominal + spec.jitter_s * rng.normal();
        let in_gap = spec.gaps_s.iter().any(|g| tau >= g[0] && tau <= g[1]);
        let dropped = rng.uniform() < spec.drop_share;
        if tau > 0.0 && tau < duration && !in_gap && !dropped {
            taus.push(tau);
        }
    }
    let mut imu = ImuRows {
        t: taus.iter().map(|t| logger(*t)).collect(),
        axes: BTreeMap::new(),
    };
    let mut sensors = BTreeMap::new();
    for (place, p) in &places {
        let body_name = if u < 0.0 { swap_side(place) } else { place.clone() };
        let dev = spec.deviation_deg.get(&body_name).copied().unwrap_or([0.0; 3]);
        let [roll, pitch, yaw] = dev.map(f64::to_radians);
        let r = mat_mul(&spec.nominal, &rotation_zyx(roll, pitch, yaw));
        let zeros = vec![0.0; rec.len()];
        let lat = p.lat.map_or(&zeros, |n| &rec.acc[n]);
        let vert = p.vert.map_or(&zeros, |n| &rec.acc[n]);
        let mut axes = [
            Vec::with_capacity(taus.len()),
            Vec::with_capacity(taus.len()),
            Vec::with_capacity(taus.len()),
        ];
        for tau in &taus {
            let s = tau * fs;
            let body = [
                u * sinc_at(&acc_lon, s),
                u * sinc_at(lat, s),
                sinc_at(vert, s) + GRAVITY,
            ];
            // f_sensor = R^T f_body
            for (a, out) in axes.iter_mut().enumerate() {
                let v: f64 = (0..3).map(|b| r[b][a] * body[b]).sum();
                out.push(v + spec.imu_noise * rng.normal());
            }
        }
        imu.axes.insert(body_name.clone(), axes);
        sensors.insert(
            body_name,
            SensorMount {
                position: [u * p.position[0], u * p.position[1], p.position[2]],
                rotation: spec.nominal,
            },
        );
    }

    // the GNSS antenna, the receiver's rows and the odometer's
    let ahead = lead_m - u * spec.antenna[0];
    let n_gnss = (duration * spec.gnss_rate_hz).floor() as usize;
    let decay = (-1.0 / (spec.gnss_rate_hz * spec.bias_time_s)).exp();
    let kick = spec.gnss_bias_m * (1.0 - decay * decay).sqrt();
    let mut bias = [spec.gnss_bias_m * rng.normal(), spec.gnss_bias_m * rng.normal()];
    let mut gnss = GnssRows {
        hdop: Some(Vec::new()),
        ..GnssRows::default()
    };
    let mut odometer = OdometerRows::default();
    let scale = spec.odometer_scale.unwrap_or(0.0);
    for j in 0..n_gnss {
        let tau = j as f64 / spec.gnss_rate_hz;
        let along = along_lead(tau) - spec.sign * ahead;
        for b in &mut bias {
            *b = decay * *b + kick * rng.normal();
        }
        let in_tunnel = spec.tunnels_m.iter().any(|w| along >= w[0] && along <= w[1]);
        let [lon, lat] = network.position(spec.track, along);
        let quality = spec
            .rtk_m
            .iter()
            .find(|(from, to, _)| along >= *from && along <= *to)
            .map_or(spec.fix, |s| s.2);
        let (east, north) = match quality {
            4 => (0.02 * rng.normal(), 0.02 * rng.normal()),
            5 => (bias[0] / 3.0 + 0.3 * rng.normal(), bias[1] / 3.0 + 0.3 * rng.normal()),
            _ => (
                bias[0] + spec.gnss_noise_m * rng.normal(),
                bias[1] + spec.gnss_noise_m * rng.normal(),
            ),
        };
        let (m_per_deg_lon, m_per_deg_lat) = metres_per_degree(lat);
        let stamp_off = if rng.uniform() < spec.stamp_outliers { 1.0 } else { 0.0 };
        gnss.t.push(logger(tau));
        gnss.utc_s.push(spec.utc0 + tau + stamp_off);
        if in_tunnel {
            gnss.lat.push(f64::NAN);
            gnss.lon.push(f64::NAN);
            gnss.speed_mps.push(f64::NAN);
            gnss.fix.push(0);
        } else {
            gnss.lat.push(lat + north / m_per_deg_lat);
            gnss.lon.push(lon + east / m_per_deg_lon);
            let v = interp(&rec.t, &rec.speed, tau);
            gnss.speed_mps.push((v + 0.05 * rng.normal()).max(0.0));
            gnss.fix.push(quality);
        }
        if let Some(h) = gnss.hdop.as_mut() {
            h.push(0.9 + 0.2 * rng.uniform());
        }
        odometer.t.push(logger(tau));
        // cumulative distance, whichever way the run goes
        odometer
            .distance_m
            .push((1.0 + scale) * (interp(&rec.t, &rec.x, tau) - x0).abs());
    }
    let info = RunInfo {
        format: RAW_FORMAT.into(),
        run_id: rec.meta.run_id.clone(),
        vehicle_id: rec.meta.vehicle_id.clone(),
        vehicle_type: rec.meta.vehicle_type.clone(),
        mass_kg: rec.meta.mass_kg,
        date: rec.meta.date.clone(),
        sensors,
        antenna: spec.antenna,
    };
    let raw = RawRun {
        dir: PathBuf::new(),
        info,
        imu,
        gnss,
        odometer: spec.odometer_scale.map(|_| odometer),
    };
    Ok((raw, truth))
}

/// A sensor place of the recording: its lateral and vertical channels and
/// its position in the travel frame.
struct Place<'a> {
    lat: Option<&'a str>,
    vert: Option<&'a str>,
    position: [f64; 3],
}

fn places(rec: &Recording) -> BTreeMap<String, Place<'_>> {
    let mut out: BTreeMap<String, Place<'_>> = BTreeMap::new();
    for name in rec.acc.keys() {
        let Some(rest) = name.strip_prefix("acc_") else {
            continue;
        };
        let Some((dir, place)) = rest.split_once('_') else {
            continue;
        };
        let pos = rec
            .meta
            .sensors
            .get(name)
            .map(|p| [p.x, p.y, p.z.unwrap_or(0.0)])
            .unwrap_or([0.0; 3]);
        let e = out.entry(place.to_string()).or_insert(Place {
            lat: None,
            vert: None,
            position: pos,
        });
        match dir {
            "lat" => e.lat = Some(name.as_str()),
            "vert" => e.vert = Some(name.as_str()),
            _ => {}
        }
    }
    out
}

fn swap_side(place: &str) -> String {
    match place {
        "left" => "right".into(),
        "right" => "left".into(),
        p => p.into(),
    }
}

/// Central differences, samples at rate `fs`.
fn derivative(v: &[f64], fs: f64) -> Vec<f64> {
    let n = v.len();
    (0..n)
        .map(|i| {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            (v[b] - v[a]) * fs / (b - a).max(1) as f64
        })
        .collect()
}

/// A uniformly sampled signal between its samples, at fractional index
/// `s`: a Lanczos-windowed sinc of half-width 8 samples, its weights
/// normalised to sum to one (the simulator's channels are low-passed at
/// 0.4 x their rate, so the kernel reproduces them to well under 1 %).
fn sinc_at(y: &[f64], s: f64) -> f64 {
    let c = s.floor() as isize;
    let (mut sum, mut wsum) = (0.0, 0.0);
    for j in (c - SINC_HALF + 1)..=(c + SINC_HALF) {
        let Some(v) = usize::try_from(j).ok().and_then(|j| y.get(j)) else {
            continue;
        };
        let d = s - j as f64;
        let w = sinc(d) * sinc(d / SINC_HALF as f64);
        sum += w * v;
        wsum += w;
    }
    if wsum.abs() > 1e-12 {
        sum / wsum
    } else {
        f64::NAN
    }
}

fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-12 {
        1.0
    } else {
        (PI * x).sin() / (PI * x)
    }
}

/// A straight double-track line for raw runs to be laid on: tracks `1` and
/// `2` (4 m to the right of `1`, facing the vertex order) from `origin`
/// (lon, lat) along `bearing_deg` (clockwise from north), a crossover `X1`
/// from track 1 at a third of the length to track 2 60 m on, and a siding
/// `S1` off track 2 at two thirds that runs 4 m further right for 600 m
/// and rejoins it. Vertices every 100 m; km from `km_start` on every track.
pub fn double_track(
    line: &str,
    origin: [f64; 2],
    bearing_deg: f64,
    length_m: f64,
    km_start: f64,
) -> Result<Network, crate::data::network::NetworkError> {
    use crate::data::network::NetTrack;
    let (m_lon, m_lat) = metres_per_degree(origin[1]);
    let b = bearing_deg.to_radians();
    // (along, right) in m from the origin to lon/lat
    let at = |along: f64, right: f64| -> [f64; 2] {
        let east = along * b.sin() + right * b.cos();
        let north = along * b.cos() - right * b.sin();
        [origin[0] + east / m_lon, origin[1] + north / m_lat]
    };
    let straight = |right: f64, from: f64, to: f64| -> Vec<[f64; 2]> {
        let n = ((to - from) / 100.0).ceil().max(1.0) as usize;
        (0..=n)
            .map(|k| at(from + (to - from) * k as f64 / n as f64, right))
            .collect()
    };
    let track = |name: &str, points: Vec<[f64; 2]>, km: f64| NetTrack {
        line: line.into(),
        track: name.into(),
        km_start: km,
        points,
        along_m: Vec::new(),
    };
    let x1 = length_m / 3.0;
    let s1 = 2.0 * length_m / 3.0;
    Network::from_tracks(vec![
        track("1", straight(0.0, 0.0, length_m), km_start),
        track("2", straight(4.0, 0.0, length_m), km_start),
        track("X1", vec![at(x1, 0.0), at(x1 + 60.0, 4.0)], 0.0),
        track(
            "S1",
            vec![
                at(s1, 4.0),
                at(s1 + 100.0, 8.0),
                at(s1 + 700.0, 8.0),
                at(s1 + 800.0, 4.0),
            ],
            0.0,
        ),
    ])
}

/// The network file of a raw fleet, beside its runs.
pub const NETWORK_FILE: &str = "network.geojson";

/// The raw form of simulated recordings, as a railway's loggers would
/// deliver them: one raw run folder per recording under
/// `out/<date>/<run_id>/` and the network as
/// `out/network.geojson`. Each line of `lines` (id, length in m) becomes a
/// straight double track ([`double_track`]) whose km 0 is the line's
/// chainage 0, the lines 5 km apart; every run is laid on its recording's
/// track (`1` when it names none) from its own first chainage, the way its
/// chainage runs, with its recording's leading end, else every other run
/// with end B leading (a recording that names none has its sensors where
/// the travel frame puts them, so either end may be the one over them: the
/// body axes turn round), its
/// sensors mounted up to 3 degrees off about each
/// axis (drawn from `seed`), with a tunnel of 350 m at 60 % of each line,
/// 300 m of RTK fixed at 20 % and 300 m of RTK float at 40 %.
/// Returns the run folders written.
pub fn raw_fleet(
    lines: &[(String, f64)],
    recordings: &[PathBuf],
    out: &std::path::Path,
    seed: u64,
) -> Result<Vec<PathBuf>, super::scenario::ScenarioError> {
    use super::scenario::ScenarioError;
    use crate::data::network::NetTrack;
    use rayon::prelude::*;
    let invalid = |e: crate::data::network::NetworkError| ScenarioError::Invalid(e.to_string());
    let mut tracks: Vec<NetTrack> = Vec::new();
    for (k, (id, length)) in lines.iter().enumerate() {
        let origin = [11.0, 48.0 + 0.045 * k as f64];
        tracks.extend(
            double_track(id, origin, 90.0, length + 200.0, 0.0)
                .map_err(invalid)?
                .tracks,
        );
    }
    let network = Network::from_tracks(tracks).map_err(invalid)?;
    crate::data::table::write_bytes_atomic(&out.join(NETWORK_FILE), network.to_geojson().as_bytes())?;
    let written: Vec<Result<PathBuf, ScenarioError>> = recordings
        .par_iter()
        .enumerate()
        .map(|(i, path)| {
            let rec = crate::data::read_recording(path, crate::data::Projection::All)?;
            let on = rec.meta.track_or_default();
            let track = network.find(&rec.meta.line, on).ok_or_else(|| {
                ScenarioError::Invalid(format!(
                    "{}: track `{on}` of line `{}` is not in the network",
                    path.display(),
                    rec.meta.line
                ))
            })?;
            let length = network.length_m(track);
            let mut rng = Rng::derive(seed, i as u64);
            let mut deviation_deg = BTreeMap::new();
            for sensor in ["left", "right"] {
                let d: [f64; 3] = std::array::from_fn(|_| 3.0 * (2.0 * rng.uniform() - 1.0));
                deviation_deg.insert(sensor.to_string(), d);
            }
            let spec = RawSpec {
                track,
                along0_m: rec.x[0],
                // the recording's own leading end; else, as a car runs
                // either end first, every other run leads with end B
                leading_end: match rec.meta.leading_end.as_deref() {
                    Some("B") => 'B',
                    Some(_) => 'A',
                    None if i % 2 == 1 => 'B',
                    None => 'A',
                },
                imu_rate_hz: rec.meta.sample_rate_hz,
                deviation_deg,
                tunnels_m: vec![[0.6 * length, 0.6 * length + 350.0]],
                // a station with RTK fixed, and a stretch of RTK float
                rtk_m: vec![
                    (0.2 * length, 0.2 * length + 300.0, 4),
                    (0.4 * length, 0.4 * length + 300.0, 5),
                ],
                seed: rng.next_u64(),
                ..RawSpec::default()
            };
            let (mut raw, _) = raw_run(&rec, &network, &spec).map_err(|source| ScenarioError::Sim {
                run: rec.meta.run_id.clone(),
                source,
            })?;
            raw.dir = out.join(&rec.meta.date).join(&rec.meta.run_id);
            crate::data::raw::write_raw_run(&raw.dir, &raw)?;
            Ok(raw.dir)
        })
        .collect();
    written.into_iter().collect()
}
