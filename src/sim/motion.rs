//! Forward motion of the train along the run: speed as a function of chainage.
//!
//! Layer: simulation (a test-data generator beside the analysis layer).
//! Imports only the simulator's error type.

use super::SimError;

/// Piecewise-linear speed over chainage. A segment that ends (or starts) at
/// zero speed is run at constant deceleration (acceleration) instead, since a
/// speed linear in chainage never reaches zero in finite time; the train then
/// dwells at the stop before moving on.
#[derive(Debug, Clone)]
pub(crate) struct Motion {
    pts: Vec<[f64; 2]>,
    dwell_s: f64,
    pub x: f64,
    pub v: f64,
    waiting: f64,
    /// Stopped for good (zero speed at or beyond the last point).
    pub ended: bool,
}

impl Motion {
    pub fn new(pts: Vec<[f64; 2]>, dwell_s: f64, x0: f64) -> Result<Self, SimError> {
        let bad = |reason: &str| SimError::Config {
            field: "speed_points".into(),
            reason: reason.into(),
        };
        if pts.is_empty() {
            return Err(bad("needs at least one point"));
        }
        for w in pts.windows(2) {
            if w[1][0] <= w[0][0] || w[1][0].is_nan() {
                return Err(bad("chainages must increase strictly"));
            }
            if w[0][1] == 0.0 && w[1][1] == 0.0 {
                return Err(bad("two consecutive zero speeds: the train never moves on"));
            }
        }
        if pts
            .iter()
            .any(|p| !(p[0].is_finite() && p[1].is_finite() && p[1] >= 0.0))
        {
            return Err(bad("speeds must be finite and not negative"));
        }
        if !(dwell_s.is_finite() && dwell_s >= 0.0) {
            return Err(SimError::Config {
                field: "stop_dwell_s".into(),
                reason: "must be finite and not negative".into(),
            });
        }
        let mut m = Motion {
            pts,
            dwell_s,
            x: x0,
            v: 0.0,
            waiting: 0.0,
            ended: false,
        };
        m.v = m.profile_speed(x0);
        if m.v <= 0.0 && m.segment(x0).is_none() {
            return Err(bad("zero speed at the start chainage outside an accelerating segment"));
        }
        Ok(m)
    }

    fn segment(&self, x: f64) -> Option<usize> {
        (0..self.pts.len().saturating_sub(1)).find(|&i| x >= self.pts[i][0] && x < self.pts[i + 1][0])
    }

    fn profile_speed(&self, x: f64) -> f64 {
        let first = self.pts[0];
        let last = self.pts[self.pts.len() - 1];
        if x <= first[0] {
            return first[1];
        }
        if x >= last[0] {
            return last[1];
        }
        match self.segment(x) {
            Some(i) => {
                let (a, b) = (self.pts[i], self.pts[i + 1]);
                let f = (x - a[0]) / (b[0] - a[0]);
                if a[1] > 0.0 && b[1] > 0.0 {
                    a[1] + (b[1] - a[1]) * f
                } else {
                    // constant acceleration, as `advance` runs it: v^2 linear
                    // in chainage (a start inside a braking segment would
                    // otherwise be too slow and stop short of the stop)
                    (a[1] * a[1] + (b[1] * b[1] - a[1] * a[1]) * f).sqrt()
                }
            }
            None => last[1],
        }
    }

    /// Time from the start to the leading wheelset reaching `x_end`, s, the
    /// dwell at each stop on the way included; when the train stops for good
    /// before `x_end`, the time to that stop and its dwell. Computed in
    /// closed form per segment (the integrator follows the same laws), so a
    /// run's size is known before anything is allocated.
    pub fn travel_time(&self, x_end: f64) -> f64 {
        let pts = &self.pts;
        let (first, last) = (pts[0], pts[pts.len() - 1]);
        let mut t = 0.0;
        let mut x = self.x;
        if x < first[0] {
            // before the profile: its first speed, positive (checked in `new`)
            let hi = first[0].min(x_end);
            t += (hi - x).max(0.0) / first[1];
            x = hi;
        }
        for w in pts.windows(2) {
            let (a, b) = (w[0], w[1]);
            let (lo, hi) = (x.max(a[0]), b[0].min(x_end));
            if hi <= lo {
                continue;
            }
            t += segment_time(a, b, lo, hi);
            x = hi;
            if b[1] == 0.0 && b[0] < x_end {
                t += self.dwell_s;
            }
        }
        if x < x_end && last[1] > 0.0 {
            t += (x_end - x.max(last[0])) / last[1];
        }
        t
    }

    /// Advances by `dt` seconds.
    pub fn advance(&mut self, dt: f64) {
        if self.ended {
            return;
        }
        if self.waiting > 0.0 {
            self.waiting -= dt;
            return;
        }
        let Some(i) = self.segment(self.x) else {
            // Outside the profile: constant speed (or the final stop).
            if self.v <= 0.0 {
                self.ended = true;
            }
            self.x += self.v * dt;
            return;
        };
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        if a[1] > 0.0 && b[1] > 0.0 {
            // dv/dt = k v with v linear in x: exact exponential step.
            let k = (b[1] - a[1]) / (b[0] - a[0]);
            let v0 = self.v.max(1e-9);
            let v1 = v0 * (k * dt).exp();
            self.x += if (k * dt).abs() < 1e-12 { v0 * dt } else { (v1 - v0) / k };
            self.v = v1;
        } else {
            let acc = (b[1] * b[1] - a[1] * a[1]) / (2.0 * (b[0] - a[0]));
            let v1 = self.v + acc * dt;
            if acc < 0.0 && (v1 <= 0.0 || self.x + self.v * dt + 0.5 * acc * dt * dt >= b[0]) {
                self.x = b[0];
                self.v = 0.0;
                self.waiting = self.dwell_s;
            } else {
                self.x += self.v * dt + 0.5 * acc * dt * dt;
                self.v = v1.max(0.0);
            }
        }
    }
}

/// Time to run from `lo` to `hi` inside the segment `a`-`b`: speed linear in
/// chainage when both ends move (t = ln(v(hi) / v(lo)) / k), constant
/// acceleration when one end is a stop (t = (v(hi) - v(lo)) / acc).
fn segment_time(a: [f64; 2], b: [f64; 2], lo: f64, hi: f64) -> f64 {
    if a[1] > 0.0 && b[1] > 0.0 {
        let k = (b[1] - a[1]) / (b[0] - a[0]);
        let v = |x: f64| a[1] + k * (x - a[0]);
        if (k * (hi - lo)).abs() < 1e-9 * v(lo) {
            (hi - lo) / v(lo)
        } else {
            (v(hi) / v(lo)).ln() / k
        }
    } else {
        let acc = (b[1] * b[1] - a[1] * a[1]) / (2.0 * (b[0] - a[0]));
        let v = |x: f64| (a[1] * a[1] + 2.0 * acc * (x - a[0])).max(0.0).sqrt();
        (v(hi) - v(lo)) / acc
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_segment_follows_profile_and_stop_is_reached_in_finite_time() {
        let mut m =
            Motion::new(vec![[0.0, 10.0], [100.0, 20.0], [200.0, 0.0], [300.0, 10.0]], 2.0, 0.0).expect("valid");
        let dt = 1e-3;
        let mut t = 0.0;
        while m.x < 50.0 {
            m.advance(dt);
            t += dt;
        }
        assert!((m.v - (10.0 + 0.1 * m.x)).abs() < 1e-6, "{} at {}", m.v, m.x);
        // Time from 0 to x on v = v0 + k x is ln(v/v0)/k.
        let want = ((10.0 + 0.1 * m.x) / 10.0).ln() / 0.1;
        assert!((t - want).abs() < 2e-3);
        let mut stopped_at = None;
        for _ in 0..200_000 {
            m.advance(dt);
            t += dt;
            if m.v == 0.0 && stopped_at.is_none() {
                stopped_at = Some(t);
                assert_eq!(m.x, 200.0);
            }
            if m.x > 250.0 {
                break;
            }
        }
        let ts = stopped_at.expect("stops");
        // Deceleration 20^2 / (2 * 100) = 2 m/s^2 from 20 m/s: 10 s after x = 100.
        assert!(ts > 10.0 && t - ts > 2.0);
        assert!(m.x > 250.0, "moves on after the dwell");
    }

    #[test]
    fn travel_time_matches_stepping() {
        // linear rise, a stop with its dwell, a restart, constant speed beyond the profile
        let pts = vec![[0.0, 10.0], [100.0, 20.0], [200.0, 0.0], [300.0, 10.0]];
        for (x0, x_end) in [(0.0, 350.0), (30.0, 150.0), (150.0, 250.0), (-40.0, 60.0)] {
            let mut m = Motion::new(pts.clone(), 2.0, x0).expect("valid");
            let want = m.travel_time(x_end);
            // the simulator's step; stepping overshoots a segment's border by
            // up to one step, so a stop comes a little early: within 1 %
            let dt = 1e-3;
            let mut t = 0.0;
            while m.x < x_end {
                m.advance(dt);
                t += dt;
            }
            assert!(
                (t / want - 1.0).abs() < 0.01,
                "{x0}..{x_end}: stepped {t}, closed form {want}"
            );
        }
        // stopping for good before x_end: the time to the stop and its dwell
        let m = Motion::new(vec![[0.0, 10.0], [100.0, 0.0]], 3.0, 0.0).expect("valid");
        // constant deceleration from 10 m/s over 100 m: 2 * 100 / 10 = 20 s
        assert!((m.travel_time(500.0) - 23.0).abs() < 1e-9);
    }
}
