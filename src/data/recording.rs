//! In-memory forms of the Track and Recording files (DESIGN.md, "Files").

use std::collections::BTreeMap;

/// The four rail positions on a uniform chainage grid, in mm (DESIGN.md sign
/// conventions: lateral positive to the left, vertical positive up).
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Chainage of the first sample, m.
    pub x0: f64,
    /// Grid step, m.
    pub dx: f64,
    pub lat_left: Vec<f64>,
    pub lat_right: Vec<f64>,
    pub vert_left: Vec<f64>,
    pub vert_right: Vec<f64>,
    /// Horizontal curvature, 1/m, positive to the left facing increasing
    /// chainage (`track::shape`); empty: straight.
    pub curvature: Vec<f64>,
    /// Cant (the outer rail raised), mm; empty: level.
    pub cant_mm: Vec<f64>,
    /// Free-form provenance written to the file's metadata (spectrum, seed, ...).
    pub meta: BTreeMap<String, String>,
}

impl Track {
    pub fn len(&self) -> usize {
        self.lat_left.len()
    }

    pub fn is_empty(&self) -> bool {
        self.lat_left.is_empty()
    }

    /// Chainage of sample `i`, m.
    pub fn x(&self, i: usize) -> f64 {
        self.x0 + self.dx * i as f64
    }

    /// Curvature (1/m) and cant (mm) at chainage `x`, linearly interpolated
    /// and clamped to the ends; `(0, 0)` on a straight, level track.
    pub fn shape_at(&self, x: f64) -> (f64, f64) {
        let [k, _, h, _] = self.shape_slopes_at(x);
        (k, h)
    }

    /// [`Track::shape_at`] with the slopes along the chainage: `[curvature,
    /// its slope in 1/m^2, cant in mm, its slope in mm/m]`, from one lookup
    /// (the simulator asks at every body and every step).
    pub fn shape_slopes_at(&self, x: f64) -> [f64; 4] {
        let n = self.curvature.len().min(self.cant_mm.len());
        match n {
            0 => [0.0; 4],
            1 => [self.curvature[0], 0.0, self.cant_mm[0], 0.0],
            _ => {
                let s = ((x - self.x0) / self.dx).clamp(0.0, (n - 1) as f64);
                let i = (s.floor() as usize).min(n - 2);
                let f = s - i as f64;
                let at = |c: &[f64]| (c[i] + f * (c[i + 1] - c[i]), (c[i + 1] - c[i]) / self.dx);
                let ((k, dk), (h, dh)) = (at(&self.curvature), at(&self.cant_mm));
                [k, dk, h, dh]
            }
        }
    }

    /// Whether the track has a shape (curvature or cant) at all.
    pub fn is_straight(&self) -> bool {
        self.curvature.is_empty() && self.cant_mm.is_empty()
    }

    /// Linear interpolation of the four channels at chainage `x` (m), clamped
    /// to the ends; returns `[lat_left, lat_right, vert_left, vert_right]` in mm.
    pub fn at(&self, x: f64) -> [f64; 4] {
        let n = self.len();
        if n == 0 {
            return [0.0; 4];
        }
        let s = ((x - self.x0) / self.dx).clamp(0.0, (n - 1) as f64);
        let i = (s.floor() as usize).min(n.saturating_sub(2));
        let f = if n > 1 { s - i as f64 } else { 0.0 };
        let j = (i + 1).min(n - 1);
        let lerp = |c: &[f64]| c[i] + f * (c[j] - c[i]);
        [
            lerp(&self.lat_left),
            lerp(&self.lat_right),
            lerp(&self.vert_left),
            lerp(&self.vert_right),
        ]
    }
}

/// The truth under the leading wheelset, mm, one value per recording sample.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Truth {
    pub lat_left: Vec<f64>,
    pub lat_right: Vec<f64>,
    pub vert_left: Vec<f64>,
    pub vert_right: Vec<f64>,
}

/// File-level metadata of a Recording (DESIGN.md).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RecordingMeta {
    pub sample_rate_hz: f64,
    pub vehicle_id: String,
    pub vehicle_type: String,
    pub mass_kg: f64,
    pub line: String,
    pub direction: String,
    /// `YYYY-MM-DD`.
    pub date: String,
    pub run_id: String,
    /// Sensor name -> position relative to the car-body centre.
    pub sensors: BTreeMap<String, SensorPosition>,
    /// The track within the line (DESIGN.md "Network"); None: track `1`.
    pub track: Option<String>,
    /// The car's end that leads, `A` or `B`; None: A.
    pub leading_end: Option<String>,
    /// When `t = 0` was, RFC 3339 UTC (runs that came in through `ingest`).
    pub start_utc: Option<String>,
    /// The mounting deviations `ingest` estimated, JSON: sensor name ->
    /// `[roll, pitch, yaw]` in degrees.
    pub mounting: Option<String>,
}

impl RecordingMeta {
    /// Whether the run's `x` decreases (DESIGN.md "Running direction and the
    /// track frame"): metadata `direction = decreasing`. Any other value, the
    /// older `up` or none, is a run in increasing chainage.
    pub fn is_decreasing(&self) -> bool {
        self.direction == "decreasing"
    }

    /// The track within the line: metadata `track`, else `"1"`.
    pub fn track_or_default(&self) -> &str {
        self.track.as_deref().unwrap_or("1")
    }

    /// The car's end that led: metadata `leading_end`, else `"A"` (a bank's
    /// cells are picked by it).
    pub fn leading_end_or_default(&self) -> &str {
        self.leading_end.as_deref().unwrap_or("A")
    }
}

/// Where a sensor sits, in m relative to the car-body centre (x forward,
/// y left, z up). Files give `[x, y]` for a sensor on the floor, whose
/// height the file does not state, or `[x, y, z]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "Vec<f64>", into = "Vec<f64>")]
pub struct SensorPosition {
    pub x: f64,
    pub y: f64,
    /// None: on the floor, at the height the file left out.
    pub z: Option<f64>,
}

impl From<[f64; 3]> for SensorPosition {
    fn from([x, y, z]: [f64; 3]) -> Self {
        SensorPosition { x, y, z: Some(z) }
    }
}

/// A sensor position given with other than two or three numbers.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("a position is [x, y] or [x, y, z] in m, not {0} numbers")]
pub struct PositionLength(pub usize);

impl TryFrom<Vec<f64>> for SensorPosition {
    type Error = PositionLength;

    fn try_from(v: Vec<f64>) -> Result<Self, PositionLength> {
        match v[..] {
            [x, y] => Ok(SensorPosition { x, y, z: None }),
            [x, y, z] => Ok(SensorPosition { x, y, z: Some(z) }),
            _ => Err(PositionLength(v.len())),
        }
    }
}

impl From<SensorPosition> for Vec<f64> {
    fn from(p: SensorPosition) -> Vec<f64> {
        match p.z {
            None => vec![p.x, p.y],
            Some(z) => vec![p.x, p.y, z],
        }
    }
}

/// One run of one vehicle.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Recording {
    pub meta: RecordingMeta,
    /// Time, s, uniform step `1 / sample_rate_hz`.
    pub t: Vec<f64>,
    /// True chainage of the leading wheelset, m.
    pub x: Vec<f64>,
    /// Chainage the train's positioning reported, m.
    pub x_reported: Option<Vec<f64>>,
    /// Forward speed, m/s.
    pub speed: Vec<f64>,
    /// Acceleration channels `acc_<direction>_<place>`, m/s^2, in name order.
    pub acc: BTreeMap<String, Vec<f64>>,
    /// Truth columns `irr_*`, when known.
    pub truth: Option<Truth>,
}

impl Recording {
    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// An acceleration channel by its full column name (`acc_lat_left`).
    pub fn channel(&self, name: &str) -> Option<&[f64]> {
        self.acc.get(name).map(|v| v.as_slice())
    }
}
