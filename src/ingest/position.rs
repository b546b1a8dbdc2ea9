//! Places one run on the railway network from its GNSS fixes, in two stages,
//! as track-selective train positioning does (DLR's railpos; Heirich, Robertson
//! & Strang, "Bayesian train localization with particle filter, loosely coupled
//! GNSS, IMU, and a track map", J. Sensors 2016; Newson & Krumm, "Hidden Markov
//! map matching through noise and sparseness", ACM SIGSPATIAL 2009):
//!
//! 1. **Which tracks.** A hidden-Markov model whose states are, per fix, the
//!    tracks passing within `max_offset_m` of the fix, decoded by Viterbi. The emission is
//!    a Gaussian in the lateral offset with a floor (an outlier explains itself
//!    at a fixed cost); the transition is Newson & Krumm's exponential in the
//!    difference between the distance along the network and the distance
//!    between the fixes, and a change of track is possible only through the
//!    network's joints (a switch or a crossover end), so two parallel tracks
//!    4 m apart are never mixed up by noise. A fix that no state can reach is
//!    dropped as an outlier.
//! 2. **Where along them.** The chosen tracks are chained, joint to joint, into
//!    one path with a coordinate s that grows in the direction of travel, and
//!    a Kalman filter with a Rauch-Tung-Striebel smoother estimates s(t) from
//!    the fixes projected onto the path, the GNSS speed, the odometer (its
//!    scale estimated) and the along-track acceleration, so that a tunnel
//!    without fixes is bridged by the odometer or the accelerometer.
//!
//! Filter state (6): `s` (m), `v = ds/dt` (m/s), `b_a` (accelerometer bias,
//! m/s^2, random walk: grades and mounting), `beta` (the GNSS along-track
//! bias in units of its 1-sigma for the fix's quality: a first-order
//! Gauss-Markov state, time constant `bias_tau_s`, so a wandering bias is
//! explained as bias instead of being chased), `mu` (odometer scale: path
//! metres per odometer metre = 1 + mu/1000) and `e` (odometer offset, m,
//! a slow random walk for wheel slip). The odometer enters as the linear
//! pseudo-measurement `s - mu d/1000 - e = d` for its reading d.
//!
//! GNSS noise by fix quality (1-sigma per horizontal axis; hdop absent = 1;
//! others, e.g. 6 dead reckoning, are not used):
//!
//! | fix | quality | white noise | wandering bias | speed |
//! |---|---|---|---|---|
//! | single | 1 | 1.5 m x hdop | 0.7 m | 0.15 m/s |
//! | DGNSS | 2 | 0.7 m x hdop | 0.4 m | 0.10 m/s |
//! | RTK float | 5 | 0.3 m | 0.15 m | 0.05 m/s |
//! | RTK fixed | 4 | 0.03 m | 0.01 m | 0.03 m/s |
//!
//! A run is assumed not to reverse on the way (s only grows); a run that
//! changes direction must be cut into runs first.
//!
//! Layer: workflows (ingest). May import `crate::data::network`; nothing above.

use crate::data::network::{metres_per_degree, Network, Projection};

/// One GNSS epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    /// s, common time base, increasing.
    pub t: f64,
    pub lon: f64,
    /// NaN: no fix.
    pub lat: f64,
    /// 0 none, 1 single, 2 DGNSS, 4 RTK fixed, 5 RTK float.
    pub quality: u8,
    /// NaN if absent.
    pub hdop: f64,
    /// >= 0, NaN if absent.
    pub speed_mps: f64,
}

/// Cumulative distance, its scale off by up to a few per cent.
#[derive(Debug, Clone, Copy)]
pub struct Odometer<'a> {
    pub t: &'a [f64],
    pub distance_m: &'a [f64],
}

/// Acceleration along the direction of travel, m/s^2 (specific force: a grade adds g sin(grade)).
#[derive(Debug, Clone, Copy)]
pub struct AlongAcc<'a> {
    pub t: &'a [f64],
    pub acc: &'a [f64],
}

#[derive(Debug, Clone, PartialEq)]
pub struct PositionParams {
    /// A fix farther from every track is not on the network, m.
    pub max_offset_m: f64,
    /// A fix farther from its chosen track than this many sigmas of its noise (and than
    /// `min_gate_m`) is an outlier: the filter does not use it.
    pub gate_sigmas: f64,
    pub min_gate_m: f64,
    /// 1-sigma of the network's geometry against the true track, m (in the emission only).
    pub map_sigma_m: f64,
    /// Scale of Newson & Krumm's exponential transition, m.
    pub route_beta_m: f64,
    /// A transition whose route differs from the fixes' distance by more than this is impossible, m.
    pub route_cap_m: f64,
    /// Cost of one change of track, nats (keeps the decoding from flickering at a switch).
    pub switch_penalty: f64,
    /// Floor of the emission likelihood: what an outlier costs.
    pub outlier_floor: f64,
    /// Power spectral density of the acceleration when no accelerometer is given, m^2/s^3.
    pub accel_psd: f64,
    /// PSD of the accelerometer's white noise, m^2/s^3.
    pub acc_noise_psd: f64,
    /// PSD of the accelerometer bias random walk, m^2/s^5.
    pub acc_bias_psd: f64,
    /// Time constant of the GNSS bias, s.
    pub bias_tau_s: f64,
    /// 1-sigma of one odometer reading, m.
    pub odometer_sigma_m: f64,
    /// PSD of the odometer offset random walk (slip), m^2/s.
    pub odometer_drift_psd: f64,
    /// Innovations beyond this many sigmas are rejected (outliers).
    pub innovation_gate: f64,
}

impl Default for PositionParams {
    fn default() -> Self {
        PositionParams {
            max_offset_m: 50.0,
            gate_sigmas: 4.0,
            min_gate_m: 5.0,
            map_sigma_m: 0.3,
            route_beta_m: 3.0,
            route_cap_m: 30.0,
            switch_penalty: 2.0,
            outlier_floor: 1e-3,
            // A train's acceleration changes by ~0.5 m/s^2 over ~10 s.
            accel_psd: 0.05,
            acc_noise_psd: 0.01,
            acc_bias_psd: 1e-5,
            bias_tau_s: 120.0,
            odometer_sigma_m: 0.05,
            odometer_drift_psd: 1e-4,
            innovation_gate: 4.0,
        }
    }
}

/// One stretch of the path on one track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leg {
    pub track: usize,
    pub s_start: f64,
    pub s_end: f64,
    /// Along the track at `s_start`, m.
    pub along_at_start: f64,
    /// +1: along grows with s; -1: the train runs against the vertex order.
    pub sign: f64,
}

/// The chosen path: consecutive legs on tracks, s = path coordinate in m.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackPath {
    pub legs: Vec<Leg>,
}

impl TrackPath {
    /// The leg holding `s` and the along position on its track (clamped to the path).
    pub fn locate(&self, s: f64) -> (usize, f64) {
        let k = self
            .legs
            .partition_point(|l| l.s_end < s)
            .min(self.legs.len().saturating_sub(1));
        let leg = &self.legs[k];
        (
            k,
            leg.along_at_start + leg.sign * (s.clamp(leg.s_start, leg.s_end) - leg.s_start),
        )
    }

    pub fn length_m(&self) -> f64 {
        self.legs.last().map_or(0.0, |l| l.s_end)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Placement {
    pub path: TrackPath,
    pub t: Vec<f64>,
    pub s: Vec<f64>,
    /// ds/dt, m/s.
    pub v: Vec<f64>,
    /// Smoothed 1-sigma of s, m.
    pub sigma_m: Vec<f64>,
    /// The track each fix was matched to (None: no fix, off the network, or an outlier).
    pub track_of_fix: Vec<Option<usize>>,
    /// Odometer metres per path metre, when an odometer was given.
    pub odometer_scale: Option<f64>,
    /// Seconds spent matching the fixes to the tracks (the HMM and the
    /// path), and smoothing along the path (the filter and the smoother).
    pub matching_s: f64,
    pub smoothing_s: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum PositionError {
    #[error("no usable GNSS fix in the run (every fix has quality 0, an unknown quality or no position)")]
    NoFix,
    #[error("the run is not on the network: its fixes are {nearest_m:.1} m or more from every track")]
    OffNetwork { nearest_m: f64 },
    #[error("{what} time {index} is {t}: times must be finite and increasing")]
    NotIncreasing { what: &'static str, index: usize, t: f64 },
    #[error("{what}: {t_len} times but {values_len} values")]
    LengthMismatch {
        what: &'static str,
        t_len: usize,
        values_len: usize,
    },
    #[error("{what} value {index} is {value}, not finite")]
    NotFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error("position parameter `{field}` is {value}; it must be finite and positive")]
    BadParam { field: &'static str, value: f64 },
    #[error("no path along the network joins the run's fixes ({usable} fixes near a track, none on a path through its joints)")]
    NoPath { usable: usize },
}

/// Place the run at the times `times` (the uniform output grid, same time base as the fixes).
pub fn place(
    network: &Network,
    fixes: &[Fix],
    odometer: Option<Odometer>,
    acc: Option<AlongAcc>,
    times: &[f64],
    params: &PositionParams,
) -> Result<Placement, PositionError> {
    let start = std::time::Instant::now();
    check_params(params)?;
    check_inputs(fixes, odometer, acc, times)?;
    let usable = usable_fixes(network, fixes, params)?;
    let links = links(network);
    let chosen = viterbi(&links, &usable, params);
    let (path, leg_of) = build_path(network, &links, &usable, &chosen, params);
    let measurements = path_measurements(&path, &usable, &chosen, &leg_of);
    if measurements.is_empty() || times.is_empty() {
        return Err(PositionError::NoPath { usable: usable.len() });
    }
    let mut track_of_fix = vec![None; fixes.len()];
    for (u, c) in usable.iter().zip(&chosen) {
        track_of_fix[u.index] = c.map(|c| u.candidates[c].track);
    }
    let matched = std::time::Instant::now();
    let odo = odometer.map(OdometerTrack::new);
    let acc = acc.map(AccTrack::new);
    let smoothed = smooth(&measurements, odo.as_ref(), acc.as_ref(), times, params);
    Ok(Placement {
        path,
        t: times.to_vec(),
        s: smoothed.s,
        v: smoothed.v,
        sigma_m: smoothed.sigma_m,
        track_of_fix,
        odometer_scale: odo.map(|_| 1.0 / (1.0 + smoothed.mu / 1000.0)),
        matching_s: (matched - start).as_secs_f64(),
        smoothing_s: matched.elapsed().as_secs_f64(),
    })
}

fn check_params(p: &PositionParams) -> Result<(), PositionError> {
    let fields = [
        ("max_offset_m", p.max_offset_m),
        ("gate_sigmas", p.gate_sigmas),
        ("min_gate_m", p.min_gate_m),
        ("map_sigma_m", p.map_sigma_m),
        ("route_beta_m", p.route_beta_m),
        ("route_cap_m", p.route_cap_m),
        ("switch_penalty", p.switch_penalty),
        ("outlier_floor", p.outlier_floor),
        ("accel_psd", p.accel_psd),
        ("acc_noise_psd", p.acc_noise_psd),
        ("acc_bias_psd", p.acc_bias_psd),
        ("bias_tau_s", p.bias_tau_s),
        ("odometer_sigma_m", p.odometer_sigma_m),
        ("odometer_drift_psd", p.odometer_drift_psd),
        ("innovation_gate", p.innovation_gate),
    ];
    match fields.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
        Some(&(field, value)) => Err(PositionError::BadParam { field, value }),
        None => Ok(()),
    }
}

fn check_increasing(what: &'static str, t: &[f64]) -> Result<(), PositionError> {
    for (index, w) in t.windows(2).enumerate() {
        if w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater) {
            return Err(PositionError::NotIncreasing {
                what,
                index: index + 1,
                t: w[1],
            });
        }
    }
    match t.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(PositionError::NotIncreasing {
            what,
            index,
            t: t[index],
        }),
        None => Ok(()),
    }
}

fn check_series(what: &'static str, t: &[f64], values: &[f64]) -> Result<(), PositionError> {
    if t.len() != values.len() {
        return Err(PositionError::LengthMismatch {
            what,
            t_len: t.len(),
            values_len: values.len(),
        });
    }
    check_increasing(what, t)?;
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(PositionError::NotFinite {
            what,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

fn check_inputs(
    fixes: &[Fix],
    odometer: Option<Odometer>,
    acc: Option<AlongAcc>,
    times: &[f64],
) -> Result<(), PositionError> {
    check_increasing("fix", &fixes.iter().map(|f| f.t).collect::<Vec<_>>())?;
    check_increasing("output", times)?;
    if let Some(o) = odometer {
        check_series("odometer", o.t, o.distance_m)?;
    }
    if let Some(a) = acc {
        check_series("along acceleration", a.t, a.acc)?;
    }
    Ok(())
}

/// A fix's noise (see the table in the module comment).
#[derive(Debug, Clone, Copy)]
struct Noise {
    white_m: f64,
    bias_m: f64,
    speed_mps: f64,
}

fn noise(quality: u8, hdop: f64) -> Option<Noise> {
    let h = if hdop.is_finite() { hdop.max(0.5) } else { 1.0 };
    let (white_m, bias_m, speed_mps) = match quality {
        1 => (1.5 * h, 0.7, 0.15),
        2 => (0.7 * h, 0.4, 0.10),
        5 => (0.3, 0.15, 0.05),
        4 => (0.03, 0.01, 0.03),
        _ => return None,
    };
    Some(Noise {
        white_m,
        bias_m,
        speed_mps,
    })
}

/// A fix that some track passes within `max_offset_m`.
#[derive(Debug, Clone)]
struct Usable {
    index: usize,
    t: f64,
    lonlat: [f64; 2],
    noise: Noise,
    speed_mps: f64,
    /// The emission's sigma, m.
    sigma_m: f64,
    /// Farther than this from its track, the fix is an outlier for the filter, m.
    gate_m: f64,
    /// Every track within `max_offset_m`, nearest first.
    candidates: Vec<Projection>,
}

fn usable_fixes(network: &Network, fixes: &[Fix], p: &PositionParams) -> Result<Vec<Usable>, PositionError> {
    let mut usable = Vec::new();
    let mut valid = Vec::new();
    for (index, f) in fixes.iter().enumerate() {
        let Some(noise) = noise(f.quality, f.hdop).filter(|_| f.lon.is_finite() && f.lat.is_finite()) else {
            continue;
        };
        valid.push(index);
        let sigma_m = (noise.white_m.powi(2) + noise.bias_m.powi(2) + p.map_sigma_m.powi(2)).sqrt();
        // Every track within max_offset_m stays a candidate, however poor the
        // fix: an outlier must not be able to leave the true track out.
        let candidates = network.project(f.lon, f.lat, p.max_offset_m);
        let gate_m = (p.gate_sigmas * sigma_m).max(p.min_gate_m);
        if !candidates.is_empty() {
            let speed_mps = f.speed_mps;
            usable.push(Usable {
                index,
                t: f.t,
                lonlat: [f.lon, f.lat],
                noise,
                speed_mps,
                sigma_m,
                gate_m,
                candidates,
            });
        }
    }
    if valid.is_empty() {
        return Err(PositionError::NoFix);
    }
    if usable.is_empty() {
        // Nothing within max_offset_m: say how far the network really is.
        let nearest_m = valid
            .iter()
            .filter_map(|&i| network.nearest(fixes[i].lon, fixes[i].lat))
            .map(|c| c.offset_m.abs())
            .fold(f64::INFINITY, f64::min);
        return Err(PositionError::OffNetwork { nearest_m });
    }
    Ok(usable)
}

/// A joint seen from one of its tracks: at `from_at` on this track one can
/// pass to track `to` at `to_at`.
#[derive(Debug, Clone, Copy)]
struct Link {
    from_at: f64,
    to: usize,
    to_at: f64,
}

/// The joints as links from each track, both ways.
fn links(network: &Network) -> Vec<Vec<Link>> {
    let mut links = vec![Vec::new(); network.tracks.len()];
    for j in &network.joints {
        links[j.track].push(Link {
            from_at: j.at_m,
            to: j.other,
            to_at: j.other_at_m,
        });
        links[j.other].push(Link {
            from_at: j.other_at_m,
            to: j.track,
            to_at: j.at_m,
        });
    }
    links
}

/// Most changes of track between two consecutive fixes (a crossover is two).
const MAX_HOPS: usize = 4;

/// The shortest way along the network from (a, alpha) to (b, beta) through
/// at most `hops` joints and no longer than `limit` m: its length and links.
fn route(
    links: &[Vec<Link>],
    a: usize,
    alpha: f64,
    b: usize,
    beta: f64,
    hops: usize,
    limit: f64,
) -> Option<(f64, Vec<Link>)> {
    let mut best = (a == b && (beta - alpha).abs() <= limit).then(|| ((beta - alpha).abs(), Vec::new()));
    if hops == 0 {
        return best;
    }
    for link in &links[a] {
        let d0 = (link.from_at - alpha).abs();
        let bound = best.as_ref().map_or(limit, |(d, _)| d.min(limit));
        if d0 > bound {
            continue;
        }
        let further = route(links, link.to, link.to_at, b, beta, hops - 1, bound - d0);
        if let Some((d1, rest)) = further.filter(|(d1, _)| best.as_ref().is_none_or(|(d, _)| d0 + d1 < *d)) {
            best = Some((d0 + d1, std::iter::once(*link).chain(rest).collect()));
        }
    }
    best
}

/// Distance between two lon/lat points in the local plane, m.
fn plane_m(a: [f64; 2], b: [f64; 2]) -> f64 {
    let (mx, my) = metres_per_degree(0.5 * (a[1] + b[1]));
    ((b[0] - a[0]) * mx).hypot((b[1] - a[1]) * my)
}

fn emission(u: &Usable, c: &Projection, p: &PositionParams) -> f64 {
    ((-0.5 * (c.offset_m / u.sigma_m).powi(2)).exp() + p.outlier_floor).ln()
}

/// log p of moving from candidate `from` to `to` between fixes `straight_m` apart.
fn transition(links: &[Vec<Link>], from: &Projection, to: &Projection, straight_m: f64, p: &PositionParams) -> f64 {
    let limit = straight_m + p.route_cap_m;
    match route(links, from.track, from.along_m, to.track, to.along_m, MAX_HOPS, limit) {
        Some((d, hops)) if (d - straight_m).abs() <= p.route_cap_m => {
            -(d - straight_m).abs() / p.route_beta_m - p.switch_penalty * hops.len() as f64
        }
        _ => f64::NEG_INFINITY,
    }
}

/// Viterbi over the candidates: the chosen candidate per usable fix (None: dropped).
fn viterbi(links: &[Vec<Link>], usable: &[Usable], p: &PositionParams) -> Vec<Option<usize>> {
    let mut back: Vec<Option<Vec<usize>>> = vec![None; usable.len()];
    let mut prev = 0;
    let mut score: Vec<f64> = usable[0]
        .candidates
        .iter()
        .map(|c| emission(&usable[0], c, p))
        .collect();
    back[0] = Some(vec![0; score.len()]);
    for (i, u) in usable.iter().enumerate().skip(1) {
        let straight_m = plane_m(usable[prev].lonlat, u.lonlat);
        let mut next = Vec::with_capacity(u.candidates.len());
        let mut from = Vec::with_capacity(u.candidates.len());
        for c in &u.candidates {
            let (best, arg) = usable[prev]
                .candidates
                .iter()
                .zip(&score)
                .enumerate()
                .map(|(k, (q, s))| (s + transition(links, q, c, straight_m, p), k))
                .fold((f64::NEG_INFINITY, 0), |a, b| if b.0 > a.0 { b } else { a });
            next.push(best + emission(u, c, p));
            from.push(arg);
        }
        if next.iter().all(|s| *s == f64::NEG_INFINITY) {
            continue;
        }
        back[i] = Some(from);
        score = next;
        prev = i;
    }
    let mut chosen = vec![None; usable.len()];
    let mut c = (0..score.len())
        .max_by(|&a, &b| score[a].total_cmp(&score[b]))
        .unwrap_or(0);
    for i in (0..=prev).rev() {
        if let Some(from) = &back[i] {
            chosen[i] = Some(c);
            c = from[c];
        }
    }
    chosen
}

/// One visit of the path to a track: where it came on and where it left
/// (None at the path's two ends).
#[derive(Debug, Clone, Copy)]
struct Visit {
    track: usize,
    from: Option<f64>,
    to: Option<f64>,
    /// Along positions of its first and last matched fix.
    first_fix: f64,
    last_fix: f64,
}

/// Chains the decoded tracks joint to joint into legs; also returns, per
/// usable fix, the index of its leg.
fn build_path(
    network: &Network,
    links: &[Vec<Link>],
    usable: &[Usable],
    chosen: &[Option<usize>],
    p: &PositionParams,
) -> (TrackPath, Vec<Option<usize>>) {
    let mut visits: Vec<Visit> = Vec::new();
    let mut visit_of = vec![None; usable.len()];
    let mut last: Option<(usize, Projection)> = None;
    for (i, c) in chosen.iter().enumerate() {
        let Some(c) = *c else { continue };
        let here = usable[i].candidates[c];
        match last {
            None => visits.push(Visit {
                track: here.track,
                from: None,
                to: None,
                first_fix: here.along_m,
                last_fix: here.along_m,
            }),
            Some((j, prev)) if prev.track != here.track => {
                // The route the decoding allowed between these two fixes.
                let limit = plane_m(usable[j].lonlat, usable[i].lonlat) + p.route_cap_m;
                let hops = route(
                    links,
                    prev.track,
                    prev.along_m,
                    here.track,
                    here.along_m,
                    MAX_HOPS,
                    limit,
                );
                // The decoding checked this very route, so it exists.
                for link in hops.map(|(_, h)| h).unwrap_or_default() {
                    if let Some(v) = visits.last_mut() {
                        v.to = Some(link.from_at);
                    }
                    let at = link.to_at;
                    visits.push(Visit {
                        track: link.to,
                        from: Some(at),
                        to: None,
                        first_fix: at,
                        last_fix: at,
                    });
                }
                if let Some(v) = visits.last_mut() {
                    v.first_fix = here.along_m;
                }
            }
            Some(_) => {}
        }
        if let Some(v) = visits.last_mut() {
            v.last_fix = here.along_m;
        }
        visit_of[i] = Some(visits.len() - 1);
        last = Some((i, here));
    }
    let (path, leg_of_visit) = legs(network, &visits);
    let leg_of = visit_of.iter().map(|v| v.map(|v| leg_of_visit[v])).collect();
    (path, leg_of)
}

/// Turns visits into legs: the direction of each from where it came on and
/// left (the first and last from their fixes), the path's two ends stretched
/// to the ends of their tracks. Visits of no length are left out.
fn legs(network: &Network, visits: &[Visit]) -> (TrackPath, Vec<usize>) {
    let mut legs: Vec<Leg> = Vec::new();
    let mut leg_of_visit = Vec::with_capacity(visits.len());
    for v in visits {
        let len = network.length_m(v.track);
        let sign = match (v.from, v.to) {
            (Some(a), Some(b)) => direction(b - a),
            (None, Some(b)) => direction(b - v.first_fix),
            (Some(a), None) => direction(v.last_fix - a),
            (None, None) => direction(v.last_fix - v.first_fix),
        };
        let end_behind = if sign > 0.0 { 0.0 } else { len };
        let start = v.from.unwrap_or(end_behind);
        let end = v.to.unwrap_or(len - end_behind);
        let s_start = legs.last().map_or(0.0, |l| l.s_end);
        let length = (end - start).abs();
        if length > 0.0 || legs.is_empty() {
            legs.push(Leg {
                track: v.track,
                s_start,
                s_end: s_start + length,
                along_at_start: start,
                sign,
            });
        }
        leg_of_visit.push(legs.len() - 1);
    }
    (TrackPath { legs }, leg_of_visit)
}

/// +1 or -1; a run that did not move is taken along the vertex order.
fn direction(d: f64) -> f64 {
    if d < 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// A fix as a measurement of the path coordinate.
#[derive(Debug, Clone, Copy)]
struct PathFix {
    t: f64,
    s: f64,
    noise: Noise,
    speed_mps: f64,
}

/// Each matched fix's s: its projection onto its own leg or a neighbouring
/// one (near a joint the fix may lie past its leg's end), the nearest wins.
fn path_measurements(
    path: &TrackPath,
    usable: &[Usable],
    chosen: &[Option<usize>],
    leg_of: &[Option<usize>],
) -> Vec<PathFix> {
    let mut out = Vec::new();
    for (i, u) in usable.iter().enumerate() {
        let (Some(_), Some(leg)) = (chosen[i], leg_of[i]) else {
            continue;
        };
        let near = leg.saturating_sub(1)..=(leg + 1).min(path.legs.len() - 1);
        let best = path.legs[near]
            .iter()
            .filter_map(|l| {
                let c = u.candidates.iter().find(|c| c.track == l.track)?;
                let s = l.s_start + l.sign * (c.along_m - l.along_at_start);
                let inside = s >= l.s_start - 2.0 && s <= l.s_end + 2.0 && c.offset_m.abs() <= u.gate_m;
                inside.then_some((c.offset_m.abs(), s))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0));
        if let Some((_, s)) = best {
            out.push(PathFix {
                t: u.t,
                s,
                noise: u.noise,
                speed_mps: u.speed_mps,
            });
        }
    }
    out
}

/// The odometer relative to its first reading, for linear interpolation.
struct OdometerTrack<'a> {
    t: &'a [f64],
    d: Vec<f64>,
}

impl<'a> OdometerTrack<'a> {
    fn new(o: Odometer<'a>) -> Self {
        let d0 = o.distance_m.first().copied().unwrap_or(0.0);
        OdometerTrack {
            t: o.t,
            d: o.distance_m.iter().map(|d| d - d0).collect(),
        }
    }

    fn at(&self, t: f64) -> Option<f64> {
        interpolate(self.t, &self.d, t)
    }
}

/// The accelerometer's first and second integrals (trapezoid), so the
/// filter's steps get exact velocity and distance increments.
struct AccTrack<'a> {
    t: &'a [f64],
    v: Vec<f64>,
    s: Vec<f64>,
}

impl<'a> AccTrack<'a> {
    fn new(a: AlongAcc<'a>) -> Self {
        let (mut v, mut s) = (vec![0.0; a.t.len()], vec![0.0; a.t.len()]);
        for k in 1..a.t.len() {
            let dt = a.t[k] - a.t[k - 1];
            v[k] = v[k - 1] + 0.5 * dt * (a.acc[k] + a.acc[k - 1]);
            s[k] = s[k - 1] + 0.5 * dt * (v[k] + v[k - 1]);
        }
        AccTrack { t: a.t, v, s }
    }

    /// (delta s, delta v) from the acceleration alone over [t0, t1], if covered.
    fn increments(&self, t0: f64, t1: f64) -> Option<(f64, f64)> {
        let (v0, v1) = (interpolate(self.t, &self.v, t0)?, interpolate(self.t, &self.v, t1)?);
        let (s0, s1) = (interpolate(self.t, &self.s, t0)?, interpolate(self.t, &self.s, t1)?);
        Some((s1 - s0 - v0 * (t1 - t0), v1 - v0))
    }
}

fn interpolate(t: &[f64], y: &[f64], at: f64) -> Option<f64> {
    if t.is_empty() || at < t[0] || at > t[t.len() - 1] {
        return None;
    }
    let k = t.partition_point(|&v| v <= at).clamp(1, t.len()) - 1;
    if k + 1 == t.len() {
        return Some(y[k]);
    }
    let r = (at - t[k]) / (t[k + 1] - t[k]);
    Some(y[k] + r * (y[k + 1] - y[k]))
}

const N: usize = 6;
const S: usize = 0;
const V: usize = 1;
const BA: usize = 2;
const BETA: usize = 3;
const MU: usize = 4;
const E: usize = 5;
type Vector = [f64; N];
type Matrix = [[f64; N]; N];

fn identity() -> Matrix {
    let mut m = [[0.0; N]; N];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

fn mul(a: &Matrix, b: &Matrix) -> Matrix {
    let mut c = [[0.0; N]; N];
    for i in 0..N {
        for k in 0..N {
            if a[i][k] != 0.0 {
                for j in 0..N {
                    c[i][j] += a[i][k] * b[k][j];
                }
            }
        }
    }
    c
}

/// a + w b.
fn combine(a: &Matrix, b: &Matrix, w: f64) -> Matrix {
    std::array::from_fn(|i| std::array::from_fn(|j| a[i][j] + w * b[i][j]))
}

fn transpose(a: &Matrix) -> Matrix {
    let mut t = [[0.0; N]; N];
    for i in 0..N {
        for j in 0..N {
            t[j][i] = a[i][j];
        }
    }
    t
}

fn mul_vec(a: &Matrix, x: &Vector) -> Vector {
    let mut y = [0.0; N];
    for i in 0..N {
        y[i] = (0..N).map(|j| a[i][j] * x[j]).sum();
    }
    y
}

/// Solves A X = B for X (A symmetric positive definite here) by Gaussian
/// elimination with partial pivoting; None when A is singular.
fn solve(a: &Matrix, b: &Matrix) -> Option<Matrix> {
    let (mut a, mut x) = (*a, *b);
    for col in 0..N {
        let piv = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[piv][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, piv);
        x.swap(col, piv);
        for r in 0..N {
            if r != col {
                let f = a[r][col] / a[col][col];
                for c in 0..N {
                    a[r][c] -= f * a[col][c];
                    x[r][c] -= f * x[col][c];
                }
            }
        }
    }
    for (r, row) in x.iter_mut().enumerate() {
        for v in row.iter_mut() {
            *v /= a[r][r];
        }
    }
    Some(x)
}

/// The filter's belief at one step.
#[derive(Debug, Clone, Copy)]
struct Belief {
    x: Vector,
    p: Matrix,
}

/// One scalar measurement z = h . x + noise (variance r), covariance
/// update; returns false (and changes nothing) when the innovation fails the gate.
fn update(b: &mut Belief, h: &Vector, z: f64, r: f64, gate: Option<f64>) -> bool {
    let ph: Vector = mul_vec(&b.p, h);
    let s = h.iter().zip(&ph).map(|(a, c)| a * c).sum::<f64>() + r;
    let nu = z - h.iter().zip(&b.x).map(|(a, c)| a * c).sum::<f64>();
    if gate.is_some_and(|g| nu * nu > g * g * s) {
        return false;
    }
    // The Joseph form (I - KH) P (I - KH)' + K r K' with K = P h / s is,
    // for one scalar measurement, exactly P - (P h)(P h)' / s: computed so,
    // it stays symmetric and costs N^2 rather than two N^3 products.
    for i in 0..N {
        b.x[i] += ph[i] / s * nu;
        for j in 0..N {
            b.p[i][j] -= ph[i] * ph[j] / s;
        }
    }
    true
}

/// One step of the filter's time grid: an output time, a fix, or both.
#[derive(Debug, Clone, Copy)]
struct Step {
    t: f64,
    fix: Option<usize>,
}

fn steps(fixes: &[PathFix], times: &[f64]) -> Vec<Step> {
    let mut steps: Vec<Step> = fixes
        .iter()
        .enumerate()
        .map(|(i, f)| Step { t: f.t, fix: Some(i) })
        .chain(times.iter().map(|&t| Step { t, fix: None }))
        .collect();
    steps.sort_by(|a, b| a.t.total_cmp(&b.t).then(b.fix.is_some().cmp(&a.fix.is_some())));
    steps
}

/// Transition matrix, control and process noise from `t0` to `t1`.
fn predict(b: &Belief, t0: f64, t1: f64, acc: Option<&AccTrack>, p: &PositionParams) -> (Belief, Matrix) {
    let dt = t1 - t0;
    let mut f = identity();
    f[S][V] = dt;
    let phi = (-dt / p.bias_tau_s).exp();
    f[BETA][BETA] = phi;
    let increments = acc.and_then(|a| a.increments(t0, t1));
    let q_acc = if increments.is_some() {
        f[S][BA] = -0.5 * dt * dt;
        f[V][BA] = -dt;
        p.acc_noise_psd
    } else {
        p.accel_psd
    };
    let mut x = mul_vec(&f, &b.x);
    if let Some((ds, dv)) = increments {
        x[S] += ds;
        x[V] += dv;
    }
    // F P F' = F (F P)' for symmetric P: both products skip F's zeros
    let mut q = mul(&f, &transpose(&mul(&f, &b.p)));
    q[S][S] += q_acc * dt.powi(3) / 3.0;
    q[S][V] += q_acc * dt * dt / 2.0;
    q[V][S] += q_acc * dt * dt / 2.0;
    q[V][V] += q_acc * dt;
    q[BA][BA] += p.acc_bias_psd * dt;
    q[BETA][BETA] += 1.0 - phi * phi;
    // The scale is a constant; a whisper of noise keeps P invertible for the smoother.
    q[MU][MU] += 1e-9 * dt;
    q[E][E] += p.odometer_drift_psd * dt;
    (Belief { x, p: q }, f)
}

struct Smoothed {
    s: Vec<f64>,
    v: Vec<f64>,
    sigma_m: Vec<f64>,
    mu: f64,
}

fn initial(fixes: &[PathFix], odo: Option<&OdometerTrack>, t0: f64) -> Belief {
    let first = fixes[0];
    let v0 = if first.speed_mps.is_finite() {
        first.speed_mps
    } else {
        0.0
    };
    let s0 = first.s - v0 * (first.t - t0);
    let d0 = odo.and_then(|o| o.at(t0)).unwrap_or(0.0);
    let mut p = [[0.0; N]; N];
    for (i, var) in [1e4, 400.0, 0.09, 1.0, 900.0, 1e4].into_iter().enumerate() {
        p[i][i] = var;
    }
    Belief {
        x: [s0, v0, 0.0, 0.0, 0.0, s0 - d0],
        p,
    }
}

/// Forward Kalman filter over the steps, then the Rauch-Tung-Striebel pass
/// (Rauch, Tung & Striebel, AIAA J. 3(8), 1965); s, v and sigma at the output times.
fn smooth(
    fixes: &[PathFix],
    odo: Option<&OdometerTrack>,
    acc: Option<&AccTrack>,
    times: &[f64],
    p: &PositionParams,
) -> Smoothed {
    let steps = steps(fixes, &filter_times(times));
    let mut predicted: Vec<Belief> = Vec::with_capacity(steps.len());
    let mut filtered: Vec<Belief> = Vec::with_capacity(steps.len());
    let mut transitions: Vec<Matrix> = Vec::with_capacity(steps.len());
    let mut belief = initial(fixes, odo, steps[0].t);
    let mut rejected = 0usize;
    for (k, step) in steps.iter().enumerate() {
        let (pred, f) = if k == 0 {
            (belief, identity())
        } else {
            predict(&belief, steps[k - 1].t, step.t, acc, p)
        };
        predicted.push(pred);
        transitions.push(f);
        belief = pred;
        if let Some(d) = odo.and_then(|o| o.at(step.t)) {
            let mut h = [0.0; N];
            (h[S], h[MU], h[E]) = (1.0, -d / 1000.0, -1.0);
            update(&mut belief, &h, d, p.odometer_sigma_m.powi(2), None);
        }
        if let Some(fix) = step.fix.map(|i| fixes[i]) {
            // After many rejections in a row the filter, not the fixes, is wrong: take the fix.
            let gate = (rejected < 10).then_some(p.innovation_gate);
            let mut h = [0.0; N];
            (h[S], h[BETA]) = (1.0, fix.noise.bias_m);
            let taken = update(&mut belief, &h, fix.s, fix.noise.white_m.powi(2), gate);
            rejected = if taken { 0 } else { rejected + 1 };
            if taken && fix.speed_mps.is_finite() {
                let mut h = [0.0; N];
                h[V] = 1.0;
                update(
                    &mut belief,
                    &h,
                    fix.speed_mps,
                    fix.noise.speed_mps.powi(2),
                    Some(p.innovation_gate),
                );
            }
        }
        filtered.push(belief);
    }
    let smoothed = rts(&predicted, &filtered, &transitions);
    let mu = smoothed[smoothed.len() - 1].x[MU];
    let at_steps: Vec<(f64, &Belief)> = steps.iter().map(|st| st.t).zip(&smoothed).collect();
    read_off(&at_steps, times, mu)
}

/// The filter's longest step between two output times, s. Between fixes
/// the filter only integrates the odometer and the along acceleration,
/// both smooth on this scale, so the output times in between are read off
/// the smoothed s and v by cubic Hermite interpolation, whose error is
/// under a dt^2 / 8 (1.3 mm at 1 m/s^2); a step at every output time (50 Hz
/// or more) cost five times as much for no gain.
const FILTER_STEP_S: f64 = 0.1;

/// The output times the filter steps on: the first, the last, and none
/// closer than `FILTER_STEP_S` to the one before (to a nanosecond: time
/// stamps k / rate differ in their last bits).
fn filter_times(times: &[f64]) -> Vec<f64> {
    let mut kept: Vec<f64> = Vec::with_capacity(times.len());
    for (k, &t) in times.iter().enumerate() {
        if k + 1 == times.len() || kept.last().is_none_or(|&last| t - last >= FILTER_STEP_S - 1e-9) {
            kept.push(t);
        }
    }
    kept
}

/// s, v and sigma at `times` from the smoothed beliefs at the filter's
/// steps (in time order, each output time within their span).
fn read_off(at_steps: &[(f64, &Belief)], times: &[f64], mu: f64) -> Smoothed {
    let mut out = Smoothed {
        s: Vec::with_capacity(times.len()),
        v: Vec::with_capacity(times.len()),
        sigma_m: Vec::with_capacity(times.len()),
        mu,
    };
    let sigma = |b: &Belief| b.p[S][S].max(0.0).sqrt();
    let mut k = 0;
    for &t in times {
        while k + 2 < at_steps.len() && at_steps[k + 1].0 <= t {
            k += 1;
        }
        let ((t0, b0), (t1, b1)) = (at_steps[k], at_steps[(k + 1).min(at_steps.len() - 1)]);
        let h = t1 - t0;
        if h <= 0.0 || t <= t0 {
            let b = if t >= t1 { b1 } else { b0 };
            out.s.push(b.x[S]);
            out.v.push(b.x[V]);
            out.sigma_m.push(sigma(b));
            continue;
        }
        let r = ((t - t0) / h).min(1.0);
        let (r2, r3) = (r * r, r * r * r);
        let (h00, h10, h01, h11) = (
            2.0 * r3 - 3.0 * r2 + 1.0,
            r3 - 2.0 * r2 + r,
            3.0 * r2 - 2.0 * r3,
            r3 - r2,
        );
        let (s0, v0, s1, v1) = (b0.x[S], b0.x[V], b1.x[S], b1.x[V]);
        out.s.push(h00 * s0 + h10 * h * v0 + h01 * s1 + h11 * h * v1);
        out.v.push(v0 + r * (v1 - v0));
        out.sigma_m.push(sigma(b0) + r * (sigma(b1) - sigma(b0)));
    }
    out
}

fn rts(predicted: &[Belief], filtered: &[Belief], transitions: &[Matrix]) -> Vec<Belief> {
    let n = filtered.len();
    let mut smoothed = filtered.to_vec();
    for k in (0..n.saturating_sub(1)).rev() {
        let (f, pred, next) = (&transitions[k + 1], &predicted[k + 1], smoothed[k + 1]);
        let pf = &filtered[k].p;
        // Gain C = Pf F' Pp^-1, from Pp C' = F Pf (Pp symmetric).
        let Some(ct) = solve(&pred.p, &mul(f, pf)) else {
            continue;
        };
        let c = transpose(&ct);
        let dx: Vector = std::array::from_fn(|i| next.x[i] - pred.x[i]);
        let corr = mul_vec(&c, &dx);
        let cdp = mul(&mul(&c, &combine(&next.p, &pred.p, -1.0)), &ct);
        let b = &mut smoothed[k];
        b.p = combine(&b.p, &cdp, 1.0);
        b.x = std::array::from_fn(|i| b.x[i] + corr[i]);
    }
    smoothed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::network::NetTrack;

    const ORIGIN: [f64; 2] = [11.0, 48.0];
    /// Curve radius of the line, m, and its direction at u = 0 (radians from east).
    const RADIUS: f64 = 20_000.0;
    const PSI0: f64 = 0.3;

    use crate::rng::Rng;

    /// Local metres (east, north) of the point at u along track 1's
    /// centreline, `off` m to its left.
    fn local(u: f64, off: f64) -> (f64, f64) {
        let psi = PSI0 + u / RADIUS;
        (
            RADIUS * (psi.sin() - PSI0.sin()) - off * psi.sin(),
            -RADIUS * (psi.cos() - PSI0.cos()) + off * psi.cos(),
        )
    }

    fn lonlat((e, n): (f64, f64)) -> [f64; 2] {
        let (mx, my) = metres_per_degree(ORIGIN[1]);
        [ORIGIN[0] + e / mx, ORIGIN[1] + n / my]
    }

    fn track(name: &str, us: &[(f64, f64)]) -> NetTrack {
        NetTrack {
            line: "L".into(),
            track: name.into(),
            km_start: 12.0,
            points: us.iter().map(|&(u, off)| lonlat(local(u, off))).collect(),
            along_m: Vec::new(),
        }
    }

    /// A 5 km double-track line (1, and 2 4 m to its right), a crossover X
    /// from 1 at u = 1500 to 2 at u = 1560, and a 600 m siding S leaving 2 to
    /// the right at u = 3000 and coming back at u = 3600.
    fn network() -> Network {
        let along = |off: f64| (0..=100).map(|k| (k as f64 * 50.0, off)).collect::<Vec<_>>();
        let mut siding = vec![(3000.0, -4.0)];
        siding.extend((0..=8).map(|k| (3060.0 + 60.0 * k as f64, -9.0)));
        siding.push((3600.0, -4.0));
        Network::from_tracks(vec![
            track("1", &along(0.0)),
            track("2", &along(-4.0)),
            track("X", &[(1500.0, 0.0), (1560.0, -4.0)]),
            track("S", &siding),
        ])
        .expect("valid network")
    }

    fn joint(net: &Network, track: usize, other: usize, at_end: bool) -> f64 {
        let j = net
            .joints
            .iter()
            .find(|j| j.track == track && j.other == other && (j.at_m > 0.0) == at_end)
            .expect("joint exists");
        j.other_at_m
    }

    fn along_of(net: &Network, track: usize, u: f64, off: f64) -> f64 {
        let p = lonlat(local(u, off));
        net.project(p[0], p[1], 1.0)
            .into_iter()
            .find(|c| c.track == track)
            .expect("on track")
            .along_m
    }

    /// Speed profile: (duration s, acceleration m/s^2) from `v0`.
    fn motion(v0: f64, phases: &[(f64, f64)], dt: f64) -> Vec<(f64, f64, f64)> {
        let (mut t, mut s, mut v) = (0.0, 0.0, v0);
        let mut out = vec![(t, s, v)];
        for &(dur, a) in phases {
            let n = (dur / dt).round() as usize;
            for _ in 0..n {
                s += v * dt + 0.5 * a * dt * dt;
                v += a * dt;
                t += dt;
                out.push((t, s, v));
            }
        }
        out
    }

    struct Scenario {
        net: Network,
        truth: TrackPath,
        /// (t, s, v) every 0.01 s.
        motion: Vec<(f64, f64, f64)>,
        tunnel: (f64, f64),
    }

    impl Scenario {
        fn at(&self, t: f64) -> (f64, f64, f64) {
            let k = ((t / 0.01).round() as usize).min(self.motion.len() - 1);
            self.motion[k]
        }

        fn truth_point(&self, s: f64) -> (usize, [f64; 2]) {
            let (leg, along) = self.truth.locate(s);
            let track = self.truth.legs[leg].track;
            (track, self.net.position(track, along))
        }

        fn end_t(&self) -> f64 {
            self.motion[self.motion.len() - 1].0
        }
    }

    fn legs_from(pieces: &[(usize, f64, f64)]) -> TrackPath {
        let mut s = 0.0;
        let legs = pieces
            .iter()
            .map(|&(track, a, b)| {
                let leg = Leg {
                    track,
                    s_start: s,
                    s_end: s + (b - a).abs(),
                    along_at_start: a,
                    sign: direction(b - a),
                };
                s = leg.s_end;
                leg
            })
            .collect();
        TrackPath { legs }
    }

    /// Along 1 from u = 100, over X onto 2 (a tunnel at u 2000-2350, a stop
    /// before the siding), through S and on along 2 to u = 4900; 20-38 m/s.
    fn forward() -> Scenario {
        let net = network();
        let (x_len, s_len) = (net.length_m(2), net.length_m(3));
        let pieces = [
            (0, along_of(&net, 0, 100.0, 0.0), joint(&net, 2, 0, false)),
            (2, 0.0, x_len),
            (1, joint(&net, 2, 1, true), joint(&net, 3, 1, false)),
            (3, 0.0, s_len),
            (1, joint(&net, 3, 1, true), along_of(&net, 1, 4900.0, -4.0)),
        ];
        let truth = legs_from(&pieces);
        let phases = [
            (20.0, 0.0),
            (10.0, 0.5),
            (50.0, 0.0),
            (20.0, -1.5),
            (10.0, 0.0),
            (30.0, 1.0),
            (20.0, 0.4),
            (40.0, 0.0),
        ];
        let mut motion = motion(25.0, &phases, 0.01);
        motion.retain(|m| m.1 <= truth.length_m());
        let t0 = truth.legs[2].s_start + along_of(&net, 1, 2000.0, -4.0) - truth.legs[2].along_at_start;
        Scenario {
            net,
            truth,
            motion,
            tunnel: (t0, t0 + 350.0),
        }
    }

    /// Against the vertex order along track 2 from u = 4800 to u = 2400, past both ends of the siding.
    fn backward() -> Scenario {
        let net = network();
        let truth = legs_from(&[(1, along_of(&net, 1, 4800.0, -4.0), along_of(&net, 1, 2400.0, -4.0))]);
        let mut motion = motion(30.0, &[(30.0, 0.0), (20.0, 0.5), (40.0, 0.0)], 0.01);
        motion.retain(|m| m.1 <= truth.length_m());
        Scenario {
            net,
            truth,
            motion,
            tunnel: (-1.0, -1.0),
        }
    }

    struct Gnss {
        quality: u8,
        white_m: f64,
        bias_m: f64,
        /// Every n-th fix is thrown 15-30 m off (0: none).
        outlier_every: usize,
    }

    const SINGLE: Gnss = Gnss {
        quality: 1,
        white_m: 1.0,
        bias_m: 0.5,
        outlier_every: 97,
    };
    const RTK: Gnss = Gnss {
        quality: 4,
        white_m: 0.02,
        bias_m: 0.01,
        outlier_every: 0,
    };

    /// Fixes at 10 Hz: white noise plus a wandering bias (Gauss-Markov, 60 s)
    /// per axis, outliers, none in the tunnel; speed with 0.1 m/s noise.
    fn fixes(sc: &Scenario, g: &Gnss, seed: u64) -> Vec<Fix> {
        let mut rng = Rng::new(seed);
        let (mx, my) = metres_per_degree(ORIGIN[1]);
        let (tau, dt): (f64, f64) = (60.0, 0.1);
        let phi: f64 = (-dt / tau).exp();
        let mut bias = [g.bias_m * rng.normal(), g.bias_m * rng.normal()];
        let n = (sc.end_t() / dt).floor() as usize;
        (0..=n)
            .map(|k| {
                let t = k as f64 * dt;
                let (_, s, v) = sc.at(t);
                for b in bias.iter_mut() {
                    *b = phi * *b + g.bias_m * (1.0 - phi * phi).sqrt() * rng.normal();
                }
                let (_, p) = sc.truth_point(s);
                let mut e = g.white_m * rng.normal() + bias[0];
                let mut nn = g.white_m * rng.normal() + bias[1];
                if g.outlier_every > 0 && k % g.outlier_every == g.outlier_every / 2 {
                    let (r, a) = (15.0 + 15.0 * rng.uniform(), std::f64::consts::TAU * rng.uniform());
                    (e, nn) = (e + r * a.cos(), nn + r * a.sin());
                }
                let speed = (v + 0.1 * rng.normal()).max(0.0);
                if s >= sc.tunnel.0 && s <= sc.tunnel.1 {
                    Fix {
                        t,
                        lon: f64::NAN,
                        lat: f64::NAN,
                        quality: 0,
                        hdop: f64::NAN,
                        speed_mps: f64::NAN,
                    }
                } else {
                    Fix {
                        t,
                        lon: p[0] + e / mx,
                        lat: p[1] + nn / my,
                        quality: g.quality,
                        hdop: 1.0,
                        speed_mps: speed,
                    }
                }
            })
            .collect()
    }

    /// Odometer at 10 Hz, 1.5 % long, offset, 1 cm resolution.
    fn odometer(sc: &Scenario) -> (Vec<f64>, Vec<f64>) {
        let n = (sc.end_t() / 0.1).floor() as usize;
        let t: Vec<f64> = (0..n).map(|k| k as f64 * 0.1 + 0.03).collect();
        let d = t
            .iter()
            .map(|&t| ((1.015 * sc.at(t).1 + 1234.5) * 100.0).round() / 100.0)
            .collect();
        (t, d)
    }

    fn output_times(sc: &Scenario) -> Vec<f64> {
        let n = (sc.end_t() / 0.1).floor() as usize;
        (0..n).map(|k| k as f64 * 0.1 + 0.05).collect()
    }

    struct Score {
        right_track: f64,
        rms_m: f64,
        tunnel_max_m: f64,
        max_m: f64,
    }

    fn score(sc: &Scenario, pl: &Placement) -> Score {
        let (mx, my) = metres_per_degree(ORIGIN[1]);
        let (mut right, mut sum2, mut tunnel_max, mut max) = (0usize, 0.0, 0.0f64, 0.0f64);
        for (&t, &s) in pl.t.iter().zip(&pl.s) {
            let (_, s_true, _) = sc.at(t);
            let (true_track, p) = sc.truth_point(s_true);
            let (leg, along) = pl.path.locate(s);
            let track = pl.path.legs[leg].track;
            let q = sc.net.position(track, along);
            let err = ((q[0] - p[0]) * mx).hypot((q[1] - p[1]) * my);
            right += usize::from(track == true_track);
            sum2 += err * err;
            max = max.max(err);
            if s_true >= sc.tunnel.0 && s_true <= sc.tunnel.1 {
                tunnel_max = tunnel_max.max(err);
            }
        }
        let n = pl.t.len() as f64;
        Score {
            right_track: right as f64 / n,
            rms_m: (sum2 / n).sqrt(),
            tunnel_max_m: tunnel_max,
            max_m: max,
        }
    }

    #[test]
    fn single_frequency_run_over_crossover_siding_and_tunnel() {
        let sc = forward();
        let fx = fixes(&sc, &SINGLE, 11);
        let (ot, od) = odometer(&sc);
        let times = output_times(&sc);
        let odo = Odometer {
            t: &ot,
            distance_m: &od,
        };
        let pl = place(&sc.net, &fx, Some(odo), None, &times, &PositionParams::default()).expect("placed");
        let sc_ = score(&sc, &pl);
        let scale = pl.odometer_scale.expect("odometer given");
        eprintln!(
            "single: right track {:.4}, rms {:.3} m, max {:.3} m, tunnel max {:.3} m, odometer scale {scale:.5}, legs {:?}",
            sc_.right_track,
            sc_.rms_m,
            sc_.max_m,
            sc_.tunnel_max_m,
            pl.path.legs.iter().map(|l| (l.track, l.sign)).collect::<Vec<_>>()
        );
        assert_eq!(
            pl.path.legs.iter().map(|l| l.track).collect::<Vec<_>>(),
            vec![0, 2, 1, 3, 1]
        );
        assert!(sc_.right_track >= 0.995, "{}", sc_.right_track);
        assert!(sc_.rms_m <= 1.0, "{}", sc_.rms_m);
        assert!(sc_.tunnel_max_m <= 3.0, "{}", sc_.tunnel_max_m);
        assert!((scale - 1.015).abs() < 1e-3, "{scale}");
        assert!(pl.path.legs.iter().all(|l| l.sign == 1.0));
    }

    #[test]
    fn rtk_fixed_run_is_within_decimetres() {
        let sc = forward();
        let fx = fixes(&sc, &RTK, 12);
        let (ot, od) = odometer(&sc);
        let times = output_times(&sc);
        let odo = Odometer {
            t: &ot,
            distance_m: &od,
        };
        let pl = place(&sc.net, &fx, Some(odo), None, &times, &PositionParams::default()).expect("placed");
        let sc_ = score(&sc, &pl);
        eprintln!(
            "rtk: right track {:.4}, rms {:.3} m, max {:.3} m, tunnel max {:.3} m",
            sc_.right_track, sc_.rms_m, sc_.max_m, sc_.tunnel_max_m
        );
        assert!(sc_.right_track >= 0.995, "{}", sc_.right_track);
        assert!(sc_.rms_m <= 0.3, "{}", sc_.rms_m);
        assert!(sc_.tunnel_max_m <= 3.0, "{}", sc_.tunnel_max_m);
    }

    #[test]
    fn accelerometer_alone_bridges_the_tunnel() {
        let sc = forward();
        let fx = fixes(&sc, &SINGLE, 14);
        let mut rng = Rng::new(15);
        // 100 Hz, the true dv/dt plus a grade's 0.05 m/s^2 and 0.05 m/s^2 of noise.
        let at: Vec<f64> = (0..sc.motion.len() - 1).map(|k| sc.motion[k].0).collect();
        let acc: Vec<f64> = (0..at.len())
            .map(|k| (sc.motion[k + 1].2 - sc.motion[k].2) / 0.01 + 0.05 + 0.05 * rng.normal())
            .collect();
        let times = output_times(&sc);
        let along = AlongAcc { t: &at, acc: &acc };
        let pl = place(&sc.net, &fx, None, Some(along), &times, &PositionParams::default()).expect("placed");
        let sc_ = score(&sc, &pl);
        eprintln!(
            "acc only: right track {:.4}, rms {:.3} m, max {:.3} m, tunnel max {:.3} m",
            sc_.right_track, sc_.rms_m, sc_.max_m, sc_.tunnel_max_m
        );
        assert!(
            sc_.right_track >= 0.995 && sc_.rms_m <= 1.0,
            "{} {}",
            sc_.right_track,
            sc_.rms_m
        );
        assert!(sc_.tunnel_max_m <= 3.0, "{}", sc_.tunnel_max_m);
        assert_eq!(pl.odometer_scale, None);
    }

    #[test]
    fn run_against_the_vertex_order_is_placed_with_its_direction() {
        let sc = backward();
        let fx = fixes(&sc, &SINGLE, 13);
        let times = output_times(&sc);
        let pl = place(&sc.net, &fx, None, None, &times, &PositionParams::default()).expect("placed");
        let sc_ = score(&sc, &pl);
        let mean_v = pl.v.iter().sum::<f64>() / pl.v.len() as f64;
        eprintln!(
            "backward: right track {:.4}, rms {:.3} m, max {:.3} m, mean v {mean_v:.2}",
            sc_.right_track, sc_.rms_m, sc_.max_m
        );
        assert_eq!(pl.path.legs.len(), 1);
        assert_eq!((pl.path.legs[0].track, pl.path.legs[0].sign), (1, -1.0));
        assert!(
            pl.s.windows(2).all(|w| w[1] > w[0]),
            "s grows in the direction of travel"
        );
        assert!(
            sc_.right_track >= 0.995 && sc_.rms_m <= 1.0,
            "{} {}",
            sc_.right_track,
            sc_.rms_m
        );
        let true_mean = sc.motion.iter().map(|m| m.2).sum::<f64>() / sc.motion.len() as f64;
        assert!((mean_v - true_mean).abs() < 0.2, "{mean_v} vs {true_mean}");
    }

    #[test]
    fn fixes_far_from_every_track_are_off_the_network() {
        let net = network();
        let fx: Vec<Fix> = (0..50)
            .map(|k| {
                let p = lonlat(local(1000.0 + 3.0 * k as f64, 60.0));
                Fix {
                    t: k as f64 * 0.1,
                    lon: p[0],
                    lat: p[1],
                    quality: 1,
                    hdop: 1.0,
                    speed_mps: 30.0,
                }
            })
            .collect();
        match place(&net, &fx, None, None, &[0.5], &PositionParams::default()) {
            Err(PositionError::OffNetwork { nearest_m }) => assert!((nearest_m - 60.0).abs() < 0.1, "{nearest_m}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn no_fix_at_all_is_an_error() {
        let net = network();
        let p = lonlat(local(1000.0, 0.0));
        let fx: Vec<Fix> = (0..20)
            .map(|k| Fix {
                t: k as f64,
                lon: p[0],
                lat: if k % 2 == 0 { f64::NAN } else { p[1] },
                quality: 0,
                hdop: f64::NAN,
                speed_mps: f64::NAN,
            })
            .collect();
        assert!(matches!(
            place(&net, &fx, None, None, &[1.0], &PositionParams::default()),
            Err(PositionError::NoFix)
        ));
        assert!(matches!(
            place(&net, &[], None, None, &[1.0], &PositionParams::default()),
            Err(PositionError::NoFix)
        ));
    }

    #[test]
    fn bad_inputs_name_what_is_wrong() {
        let net = network();
        let p = lonlat(local(1000.0, 0.0));
        let fix = |t| Fix {
            t,
            lon: p[0],
            lat: p[1],
            quality: 1,
            hdop: 1.0,
            speed_mps: 0.0,
        };
        let params = PositionParams::default();
        let err = place(&net, &[fix(1.0), fix(1.0)], None, None, &[1.0], &params).expect_err("repeated time");
        assert!(
            matches!(
                err,
                PositionError::NotIncreasing {
                    what: "fix",
                    index: 1,
                    ..
                }
            ),
            "{err}"
        );
        let odo = Odometer {
            t: &[0.0, 1.0],
            distance_m: &[0.0],
        };
        let err = place(&net, &[fix(0.0)], Some(odo), None, &[0.0], &params).expect_err("lengths");
        assert_eq!(err.to_string(), "odometer: 2 times but 1 values");
        let acc = AlongAcc {
            t: &[0.0, 1.0],
            acc: &[0.0, f64::NAN],
        };
        let err = place(&net, &[fix(0.0)], None, Some(acc), &[0.0], &params).expect_err("NaN");
        assert!(matches!(err, PositionError::NotFinite { index: 1, .. }), "{err}");
        let bad = PositionParams {
            route_beta_m: -1.0,
            ..PositionParams::default()
        };
        let err = place(&net, &[fix(0.0)], None, None, &[0.0], &bad).expect_err("param");
        assert!(err.to_string().contains("`route_beta_m` is -1"), "{err}");
    }

    #[test]
    fn locate_walks_the_legs_in_both_directions() {
        let path = TrackPath {
            legs: vec![
                Leg {
                    track: 0,
                    s_start: 0.0,
                    s_end: 100.0,
                    along_at_start: 50.0,
                    sign: 1.0,
                },
                Leg {
                    track: 1,
                    s_start: 100.0,
                    s_end: 160.0,
                    along_at_start: 300.0,
                    sign: -1.0,
                },
            ],
        };
        assert_eq!(path.locate(30.0), (0, 80.0));
        assert_eq!(path.locate(100.0), (0, 150.0));
        assert_eq!(path.locate(130.0), (1, 270.0));
        assert_eq!(path.locate(500.0), (1, 240.0));
        assert_eq!(path.locate(-5.0), (0, 50.0));
    }

    #[test]
    fn the_filter_steps_at_most_every_tenth_of_a_second_and_keeps_both_ends() {
        let times: Vec<f64> = (0..=1003).map(|k| k as f64 * 0.02).collect();
        let kept = filter_times(&times);
        assert_eq!((kept[0], *kept.last().unwrap()), (0.0, times[1003]));
        assert!(kept.windows(2).all(|w| w[1] > w[0]));
        assert!(kept[..kept.len() - 1]
            .windows(2)
            .all(|w| w[1] - w[0] >= FILTER_STEP_S - 1e-9));
        // every fifth output time, and the last
        assert_eq!(kept.len(), 1003 / 5 + 2);
    }

    #[test]
    fn output_times_between_steps_are_read_off_exactly_for_a_cubic_run() {
        // s = 3 + 20 t + 0.4 t^2 - 0.05 t^3: Hermite interpolation from exact
        // s and v at the steps is exact for a cubic
        let s = |t: f64| 3.0 + 20.0 * t + 0.4 * t * t - 0.05 * t.powi(3);
        let v = |t: f64| 20.0 + 0.8 * t - 0.15 * t * t;
        let belief = |t: f64, sigma: f64| {
            let mut p = [[0.0; N]; N];
            p[S][S] = sigma * sigma;
            let mut x = [0.0; N];
            (x[S], x[V]) = (s(t), v(t));
            Belief { x, p }
        };
        let step_t = [0.0, 0.13, 0.13, 0.2, 0.45, 0.5];
        let beliefs: Vec<Belief> = step_t.iter().map(|&t| belief(t, 1.0 + t)).collect();
        let at: Vec<(f64, &Belief)> = step_t.iter().copied().zip(&beliefs).collect();
        let times: Vec<f64> = (0..=25).map(|k| k as f64 * 0.02).collect();
        let out = read_off(&at, &times, 0.5);
        for (k, &t) in times.iter().enumerate() {
            assert!(
                (out.s[k] - s(t)).abs() < 1e-12,
                "s at {t}: {} against {}",
                out.s[k],
                s(t)
            );
            // speed and sigma are interpolated linearly
            assert!((out.v[k] - v(t)).abs() < 0.01, "v at {t}");
            assert!((out.sigma_m[k] - (1.0 + t)).abs() < 1e-12, "sigma at {t}");
        }
        assert_eq!(out.mu, 0.5);
    }
}
