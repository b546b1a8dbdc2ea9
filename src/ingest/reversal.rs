//! Runs that change direction. A train reverses only from a standstill (a
//! terminus, a shunt), and the positioning filter follows a path on which
//! the run only moves one way, so a run that reverses is cut into legs at
//! each such standstill and every leg is ingested on its own: its
//! direction, its leading end (the same car leads with its other end once
//! the train has reversed) and its place on the network come from its own
//! motion.
//!
//! A standstill is a stretch of GNSS rows whose speed stays below
//! [`STILL_MPS`] for [`MIN_STILL_S`] or more. The train reversed there when
//! the way it moved in the [`WINDOW_S`] before the standstill and the way
//! it moved in the [`WINDOW_S`] after it point against each other (their
//! displacements' dot product is negative), each displacement at least
//! [`MIN_MOVE_M`] long so that the receiver's noise cannot decide it. A
//! stop where the train goes on the same way is no cut. A reversal without
//! fixes on either side (in a tunnel) is not seen.
//!
//! Layer: workflows (ingest). May import the data layer; nothing above.

use crate::data::network::metres_per_degree;
use crate::data::raw::{GnssRows, ImuRows, OdometerRows, RawRun};

/// Below this speed a GNSS row is standing, m/s.
pub const STILL_MPS: f64 = 0.3;
/// A standstill lasts at least this long, s.
pub const MIN_STILL_S: f64 = 2.0;
/// How far before and after a standstill the way of travel is read, s.
pub const WINDOW_S: f64 = 30.0;
/// The displacement either side must be at least this long, m.
pub const MIN_MOVE_M: f64 = 10.0;

/// The logger times (its own clock) at which the run reverses: the middle
/// of each standstill the train left the other way, in time order.
pub fn reversals(g: &GnssRows) -> Vec<f64> {
    let n = g.t.len();
    let still = |i: usize| g.speed_mps[i].is_finite() && g.speed_mps[i] < STILL_MPS;
    let mut cuts = Vec::new();
    let mut i = 0;
    while i < n {
        if !still(i) {
            i += 1;
            continue;
        }
        let a = i;
        while i + 1 < n && still(i + 1) {
            i += 1;
        }
        let b = i;
        i += 1;
        let (ta, tb) = (g.t[a], g.t[b]);
        if tb - ta < MIN_STILL_S {
            continue;
        }
        let before = displacement(g, ta - WINDOW_S, ta);
        let after = displacement(g, tb, tb + WINDOW_S);
        if let (Some(u), Some(v)) = (before, after) {
            let long = |d: [f64; 2]| d[0].hypot(d[1]) >= MIN_MOVE_M;
            if long(u) && long(v) && u[0] * v[0] + u[1] * v[1] < 0.0 {
                cuts.push(0.5 * (ta + tb));
            }
        }
    }
    cuts
}

/// East and north from the first to the last fix with logger time in
/// `from..=to`, m; None with fewer than two fixes there.
fn displacement(g: &GnssRows, from: f64, to: f64) -> Option<[f64; 2]> {
    let fixed = |i: &usize| g.fix[*i] > 0 && g.lat[*i].is_finite() && g.lon[*i].is_finite();
    let mut inside = (0..g.t.len()).filter(|&i| g.t[i] >= from && g.t[i] <= to).filter(fixed);
    let first = inside.next()?;
    let last = inside.next_back()?;
    let (m_lon, m_lat) = metres_per_degree(0.5 * (g.lat[first] + g.lat[last]));
    Some([
        (g.lon[last] - g.lon[first]) * m_lon,
        (g.lat[last] - g.lat[first]) * m_lat,
    ])
}

/// The run cut at `cuts` (logger times, increasing) into legs, each with
/// the rows of its own time span; one leg, the run itself, without cuts.
pub fn legs(raw: RawRun, cuts: &[f64]) -> Vec<RawRun> {
    if cuts.is_empty() {
        return vec![raw];
    }
    let mut bounds = vec![f64::NEG_INFINITY];
    bounds.extend_from_slice(cuts);
    bounds.push(f64::INFINITY);
    bounds
        .windows(2)
        .map(|w| {
            let keep = |t: &[f64]| -> Vec<usize> { (0..t.len()).filter(|&i| t[i] >= w[0] && t[i] < w[1]).collect() };
            let pick = |v: &[f64], rows: &[usize]| -> Vec<f64> { rows.iter().map(|&i| v[i]).collect() };
            let imu_rows = keep(&raw.imu.t);
            let imu = ImuRows {
                t: pick(&raw.imu.t, &imu_rows),
                axes: raw
                    .imu
                    .axes
                    .iter()
                    .map(|(name, axes)| (name.clone(), axes.each_ref().map(|a| pick(a, &imu_rows))))
                    .collect(),
            };
            let g = &raw.gnss;
            let rows = keep(&g.t);
            let gnss = GnssRows {
                t: pick(&g.t, &rows),
                utc_s: pick(&g.utc_s, &rows),
                lat: pick(&g.lat, &rows),
                lon: pick(&g.lon, &rows),
                speed_mps: pick(&g.speed_mps, &rows),
                fix: rows.iter().map(|&i| g.fix[i]).collect(),
                hdop: g.hdop.as_ref().map(|h| pick(h, &rows)),
                heading_deg: g.heading_deg.as_ref().map(|h| pick(h, &rows)),
            };
            let odometer = raw.odometer.as_ref().map(|o| {
                let rows = keep(&o.t);
                OdometerRows {
                    t: pick(&o.t, &rows),
                    distance_m: pick(&o.distance_m, &rows),
                }
            });
            RawRun {
                dir: raw.dir.clone(),
                info: raw.info.clone(),
                imu,
                gnss,
                odometer,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// GNSS rows at 10 Hz of a train moving east at `v(t)` m/s from 11 E, 48 N.
    fn rows(v: impl Fn(f64) -> f64, seconds: f64) -> GnssRows {
        let (m_lon, _) = metres_per_degree(48.0);
        let mut g = GnssRows::default();
        let mut east = 0.0;
        let n = (seconds * 10.0) as usize;
        for k in 0..n {
            let t = k as f64 / 10.0;
            east += v(t) / 10.0;
            g.t.push(t);
            g.utc_s.push(t);
            g.lat.push(48.0);
            g.lon.push(11.0 + east / m_lon);
            g.speed_mps.push(v(t).abs());
            g.fix.push(1);
        }
        g
    }

    /// Out, a 20 s stand, and back: one cut in the middle of the stand; a
    /// stop where the train goes on, a stand too short, or no fixes after
    /// it: none.
    #[test]
    fn a_reversal_is_found_in_the_middle_of_its_standstill() {
        let there_and_back = |t: f64| {
            if t < 100.0 {
                15.0
            } else if t < 120.0 {
                0.0
            } else {
                -15.0
            }
        };
        let cuts = reversals(&rows(there_and_back, 200.0));
        assert_eq!(cuts.len(), 1, "{cuts:?}");
        assert!((cuts[0] - 109.95).abs() < 0.1, "{cuts:?}");
        let stop_and_go = |t: f64| if (100.0..120.0).contains(&t) { 0.0 } else { 15.0 };
        assert!(reversals(&rows(stop_and_go, 200.0)).is_empty());
        let brief = |t: f64| {
            if (100.0..101.0).contains(&t) {
                0.0
            } else if t < 100.0 {
                15.0
            } else {
                -15.0
            }
        };
        assert!(reversals(&rows(brief, 200.0)).is_empty());
        let mut blind = rows(there_and_back, 200.0);
        for k in 1200..blind.t.len() {
            blind.fix[k] = 0;
            blind.lat[k] = f64::NAN;
        }
        assert!(reversals(&blind).is_empty());
    }
}
