//! Forward motion of the train along the run: speed as a function of chainage.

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
                a[1] + (b[1] - a[1]) * (x - a[0]) / (b[0] - a[0])
            }
            None => last[1],
        }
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
}
