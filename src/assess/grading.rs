//! Track grading for the nightly job, in the manner of EN 13848-6: standard
//! deviation of each geometry parameter per fixed-length segment (200 m) in
//! band D1, and a quality class A (best) to E (worst) per parameter from a
//! configurable limits table.
//!
//! Parameters (DESIGN.md definitions): longitudinal level = mean of the two
//! vertical rails, alignment = mean of the two lateral rails, cross level =
//! left - right vertical, gauge = left - right lateral, twist = change of
//! cross level over the twist base divided by the base (mm/m). Every
//! parameter is taken in D1, which also removes cant and gauge offsets.
//!
//! Limits file (TOML), all keys optional:
//! ```toml
//! segment_m = 200.0
//! twist_base_m = 3.0
//! min_fill = 0.5
//! [limits]            # upper SD bounds of classes A, B, C, D; above: E
//! longitudinal_level = [1.0, 1.5, 2.0, 3.0]
//! ```
//!
//! Layer: analysis (assess). May import the track and data types and its
//! sibling `metrics`; never the workflows.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::metrics::en_band_masked;
use crate::data::Track;
use crate::track::bands::Band;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum GradingError {
    #[error("grading limits: {0}")]
    Toml(String),
    #[error("grading limits: {0}")]
    BadConfig(String),
    #[error("track grid step must be positive and finite, got {0}")]
    BadStep(f64),
    #[error("track channel {name} has {len} samples, lat_left has {expected}")]
    ChannelLength {
        name: &'static str,
        len: usize,
        expected: usize,
    },
}

/// EN 13848-6 style quality class, A best.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum QualityClass {
    A,
    B,
    C,
    D,
    E,
}

impl QualityClass {
    /// Its name in files and reports (the serde name, the letter).
    pub fn as_str(self) -> &'static str {
        match self {
            QualityClass::A => "A",
            QualityClass::B => "B",
            QualityClass::C => "C",
            QualityClass::D => "D",
            QualityClass::E => "E",
        }
    }
}

impl std::fmt::Display for QualityClass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

/// One value per graded parameter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PerParameter<T> {
    pub longitudinal_level: T,
    pub alignment: T,
    pub cross_level: T,
    pub gauge: T,
    pub twist: T,
}

impl<T> PerParameter<T> {
    fn map<U>(self, mut f: impl FnMut(T) -> U) -> PerParameter<U> {
        PerParameter {
            longitudinal_level: f(self.longitudinal_level),
            alignment: f(self.alignment),
            cross_level: f(self.cross_level),
            gauge: f(self.gauge),
            twist: f(self.twist),
        }
    }

    fn zip<U>(self, other: PerParameter<U>) -> PerParameter<(T, U)> {
        PerParameter {
            longitudinal_level: (self.longitudinal_level, other.longitudinal_level),
            alignment: (self.alignment, other.alignment),
            cross_level: (self.cross_level, other.cross_level),
            gauge: (self.gauge, other.gauge),
            twist: (self.twist, other.twist),
        }
    }

    fn as_ref(&self) -> PerParameter<&T> {
        PerParameter {
            longitudinal_level: &self.longitudinal_level,
            alignment: &self.alignment,
            cross_level: &self.cross_level,
            gauge: &self.gauge,
            twist: &self.twist,
        }
    }

    fn into_array(self) -> [T; 5] {
        [
            self.longitudinal_level,
            self.alignment,
            self.cross_level,
            self.gauge,
            self.twist,
        ]
    }
}

/// Grading configuration. The class limits are placeholders of plausible
/// magnitude (mm; twist mm/m), not EN 13848-6 values: each infrastructure
/// manager sets its own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GradingConfig {
    /// Segment length, m (EN 13848-6 uses 200 m).
    pub segment_m: f64,
    /// Twist base, m.
    pub twist_base_m: f64,
    /// A segment is graded when at least this fraction of its nominal
    /// samples are valid (shorter last segments and masked data drop out).
    pub min_fill: f64,
    pub limits: ClassLimits,
}

/// Upper SD bounds of classes A, B, C and D (ascending), mm (twist mm/m);
/// a larger SD is class E.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClassLimits {
    pub longitudinal_level: [f64; 4],
    pub alignment: [f64; 4],
    pub cross_level: [f64; 4],
    pub gauge: [f64; 4],
    pub twist: [f64; 4],
}

impl Default for ClassLimits {
    /// Placeholders to be set by the infrastructure manager.
    fn default() -> Self {
        ClassLimits {
            longitudinal_level: [1.0, 1.5, 2.0, 3.0],
            alignment: [0.7, 1.0, 1.5, 2.0],
            cross_level: [0.8, 1.2, 1.6, 2.5],
            gauge: [0.8, 1.2, 1.6, 2.5],
            twist: [0.3, 0.5, 0.7, 1.0],
        }
    }
}

impl ClassLimits {
    fn per_parameter(&self) -> PerParameter<[f64; 4]> {
        PerParameter {
            longitudinal_level: self.longitudinal_level,
            alignment: self.alignment,
            cross_level: self.cross_level,
            gauge: self.gauge,
            twist: self.twist,
        }
    }
}

impl Default for GradingConfig {
    fn default() -> Self {
        GradingConfig {
            segment_m: 200.0,
            twist_base_m: 3.0,
            min_fill: 0.5,
            limits: ClassLimits::default(),
        }
    }
}

impl GradingConfig {
    /// Reads a limits file; keys left out keep their defaults.
    pub fn from_toml_str(text: &str) -> Result<GradingConfig, GradingError> {
        let c: GradingConfig = toml::from_str(text).map_err(|e| GradingError::Toml(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Checks lengths are positive and each limit row ascending.
    pub fn validate(&self) -> Result<(), GradingError> {
        let pos = |v: f64, name: &str| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(GradingError::BadConfig(format!("{name} = {v} must be positive")))
            }
        };
        pos(self.segment_m, "segment_m")?;
        pos(self.twist_base_m, "twist_base_m")?;
        if !(self.min_fill > 0.0 && self.min_fill <= 1.0) {
            return Err(GradingError::BadConfig(format!(
                "min_fill = {} must be in (0, 1]",
                self.min_fill
            )));
        }
        let names = ["longitudinal_level", "alignment", "cross_level", "gauge", "twist"];
        for (row, name) in self.limits.per_parameter().into_array().iter().zip(names) {
            let ok = row[0] >= 0.0 && row.windows(2).all(|w| w[0] < w[1]) && row[3].is_finite();
            if !ok {
                return Err(GradingError::BadConfig(format!(
                    "limits.{name} = {row:?} must be ascending and non-negative"
                )));
            }
        }
        Ok(())
    }
}

/// Class of a standard deviation against ascending bounds of A..D.
pub fn classify(sd: f64, bounds: &[f64; 4]) -> QualityClass {
    const CLASSES: [QualityClass; 4] = [QualityClass::A, QualityClass::B, QualityClass::C, QualityClass::D];
    bounds
        .iter()
        .zip(CLASSES)
        .find(|(b, _)| sd <= **b)
        .map_or(QualityClass::E, |(_, c)| c)
}

/// Grade of one segment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SegmentGrade {
    pub start_m: f64,
    pub end_m: f64,
    /// Standard deviation in D1, mm (twist mm/m).
    pub sd: PerParameter<f64>,
    pub class: PerParameter<QualityClass>,
    /// Worst class over the parameters.
    pub overall: QualityClass,
}

/// The five parameters of `track` in D1, sample by sample (twist is NaN for
/// the first base length).
pub fn d1_parameters(track: &Track, twist_base_m: f64) -> Result<PerParameter<Vec<f64>>, GradingError> {
    check_track(track)?;
    let dx = track.dx;
    let combine = |f: &(dyn Fn(usize) -> f64 + Sync)| -> Vec<f64> {
        let raw: Vec<f64> = (0..track.len()).map(f).collect();
        en_band_masked(&raw, dx, Band::D1)
    };
    // the four band-passes are independent: run them side by side
    let ((ll, al), (cl, ga)) = rayon::join(
        || {
            rayon::join(
                || combine(&|i| 0.5 * (track.vert_left[i] + track.vert_right[i])),
                || combine(&|i| 0.5 * (track.lat_left[i] + track.lat_right[i])),
            )
        },
        || {
            rayon::join(
                || combine(&|i| track.vert_left[i] - track.vert_right[i]),
                || combine(&|i| track.lat_left[i] - track.lat_right[i]),
            )
        },
    );
    // base rounded to whole steps; divide by the base actually used
    let k = ((twist_base_m / dx).round() as usize).max(1);
    let base = k as f64 * dx;
    let tw = (0..cl.len())
        .map(|i| if i < k { f64::NAN } else { (cl[i] - cl[i - k]) / base })
        .collect();
    Ok(PerParameter {
        longitudinal_level: ll,
        alignment: al,
        cross_level: cl,
        gauge: ga,
        twist: tw,
    })
}

/// SD per segment and class. Segments start at the track's first sample;
/// NaN samples are left out; a segment with too few valid samples in any
/// parameter is not graded.
pub fn grade(track: &Track, config: &GradingConfig) -> Result<Vec<SegmentGrade>, GradingError> {
    config.validate()?;
    let p = d1_parameters(track, config.twist_base_m)?;
    let per_seg = ((config.segment_m / track.dx).round() as usize).max(1);
    let need = ((config.min_fill * per_seg as f64).ceil() as usize).max(2);
    let n = track.len();
    let mut out = Vec::new();
    let mut start = 0;
    while start < n {
        let end = (start + per_seg).min(n);
        let sd = p.as_ref().map(|v| sd_valid(&v[start..end], need));
        if sd.into_array().iter().all(|v| v.is_some()) {
            let sd = sd.map(|v| v.unwrap_or(f64::NAN));
            let class = sd.zip(config.limits.per_parameter()).map(|(s, b)| classify(s, &b));
            let overall = class.into_array().into_iter().max().unwrap_or(QualityClass::E);
            out.push(SegmentGrade {
                start_m: track.x(start),
                end_m: track.x0 + end as f64 * track.dx,
                sd,
                class,
                overall,
            });
        }
        start = end;
    }
    Ok(out)
}

/// Population standard deviation of the finite values, when there are at
/// least `need` of them.
fn sd_valid(v: &[f64], need: usize) -> Option<f64> {
    let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if f.len() < need {
        return None;
    }
    let n = f.len() as f64;
    let m = f.iter().sum::<f64>() / n;
    Some((f.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n).sqrt())
}

pub(crate) fn check_track(track: &Track) -> Result<(), GradingError> {
    if !(track.dx > 0.0 && track.dx.is_finite()) {
        return Err(GradingError::BadStep(track.dx));
    }
    let expected = track.lat_left.len();
    for (name, c) in [
        ("lat_right", &track.lat_right),
        ("vert_left", &track.vert_left),
        ("vert_right", &track.vert_right),
    ] {
        if c.len() != expected {
            return Err(GradingError::ChannelLength {
                name,
                len: c.len(),
                expected,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use std::f64::consts::TAU;

    #[test]
    fn class_names_are_the_serde_names() {
        use QualityClass::*;
        for c in [A, B, C, D, E] {
            assert_eq!(serde_json::to_value(c).unwrap(), c.as_str());
            assert_eq!(format!("{c}"), format!("{c:?}"));
        }
    }

    fn track_from(n: usize, dx: f64, f: impl Fn(f64) -> [f64; 4]) -> Track {
        let mut t = Track {
            x0: 1000.0,
            dx,
            lat_left: vec![],
            lat_right: vec![],
            vert_left: vec![],
            vert_right: vec![],
            curvature: Vec::new(),
            cant_mm: Vec::new(),
            meta: BTreeMap::new(),
        };
        for i in 0..n {
            let [a, b, c, d] = f(i as f64 * dx);
            t.lat_left.push(a);
            t.lat_right.push(b);
            t.vert_left.push(c);
            t.vert_right.push(d);
        }
        t
    }

    #[test]
    fn sine_gives_amplitude_over_root_two() {
        let (dx, n) = (0.25, 8000); // 2 km, 10 segments
        let (al, ll, cl) = (1.3, 2.2, 1.6); // amplitudes, mm
        let w = |l: f64| TAU / l;
        let track = track_from(n, dx, |x| {
            let a = al * (w(8.0) * x).sin();
            let v = ll * (w(12.5) * x).sin();
            let c = cl * (w(20.0) * x + 0.4).sin();
            // lat both rails equal: gauge 0; vertical split for cross level
            [a, a, v + 0.5 * c, v - 0.5 * c]
        });
        let g = grade(&track, &GradingConfig::default()).unwrap();
        assert_eq!(g.len(), 10);
        assert_eq!((g[0].start_m, g[0].end_m), (1000.0, 1200.0));
        // twist of a cross-level sine over base b: amplitude 2 C sin(pi b / L) / b
        let tw = 2.0 * cl * (std::f64::consts::PI * 3.0 / 20.0).sin() / 3.0;
        let r2 = 2f64.sqrt();
        // interior segments (the ends see the mirrored filter edges)
        for s in &g[1..9] {
            assert!((s.sd.alignment - al / r2).abs() < 0.01 * al, "{:?}", s.sd);
            assert!((s.sd.longitudinal_level - ll / r2).abs() < 0.01 * ll);
            assert!((s.sd.cross_level - cl / r2).abs() < 0.01 * cl);
            assert!((s.sd.twist - tw / r2).abs() < 0.01 * tw, "{} {}", s.sd.twist, tw / r2);
            assert!(s.sd.gauge < 1e-9);
            // 1.3/sqrt2 = 0.92 -> B; 2.2/sqrt2 = 1.56 -> C; 1.6/sqrt2 = 1.13 -> B;
            // twist 0.55/sqrt2 = 0.39 mm/m -> B; gauge 0 -> A
            assert_eq!(s.class.alignment, QualityClass::B);
            assert_eq!(s.class.longitudinal_level, QualityClass::C);
            assert_eq!(s.class.cross_level, QualityClass::B);
            assert_eq!(s.class.twist, QualityClass::B);
            assert_eq!(s.class.gauge, QualityClass::A);
            assert_eq!(s.overall, QualityClass::C);
        }
    }

    #[test]
    fn long_waves_and_offsets_do_not_count_in_d1() {
        // cant offset of 50 mm and a 150 m wave: outside D1
        let track = track_from(4000, 0.25, |x| {
            let v = 8.0 * (TAU * x / 150.0).sin();
            [0.0, 0.0, v + 50.0, v]
        });
        let g = grade(&track, &GradingConfig::default()).unwrap();
        for s in &g[1..g.len() - 1] {
            assert!(s.sd.longitudinal_level < 0.05, "{:?}", s.sd);
            assert!(s.sd.cross_level < 0.05);
            assert_eq!(s.overall, QualityClass::A);
        }
    }

    #[test]
    fn classify_boundaries_and_config() {
        let b = [1.0, 1.5, 2.0, 3.0];
        assert_eq!(classify(0.2, &b), QualityClass::A);
        assert_eq!(classify(1.0, &b), QualityClass::A);
        assert_eq!(classify(1.01, &b), QualityClass::B);
        assert_eq!(classify(2.5, &b), QualityClass::D);
        assert_eq!(classify(3.5, &b), QualityClass::E);
        let c = GradingConfig::from_toml_str("segment_m = 100.0\n[limits]\ntwist = [0.1, 0.2, 0.3, 0.4]\n").unwrap();
        assert_eq!(c.segment_m, 100.0);
        assert_eq!(c.limits.twist, [0.1, 0.2, 0.3, 0.4]);
        assert_eq!(c.limits.gauge, GradingConfig::default().limits.gauge);
        assert!(GradingConfig::from_toml_str("[limits]\ngauge = [2.0, 1.0, 3.0, 4.0]").is_err());
        assert!(GradingConfig::from_toml_str("segmnt_m = 1.0").is_err());
        let text = toml::to_string(&GradingConfig::default()).unwrap();
        assert_eq!(GradingConfig::from_toml_str(&text).unwrap(), GradingConfig::default());
    }

    #[test]
    fn short_tail_and_bad_tracks() {
        // 450 m: two full segments and a 50 m tail (below min_fill 0.5)
        let track = track_from(1800, 0.25, |x| [0.0, 0.0, (x / 2.0).sin(), 0.0]);
        assert_eq!(grade(&track, &GradingConfig::default()).unwrap().len(), 2);
        let mut bad = track.clone();
        bad.vert_right.pop();
        assert!(matches!(
            grade(&bad, &GradingConfig::default()),
            Err(GradingError::ChannelLength { name: "vert_right", .. })
        ));
        bad = track;
        bad.dx = 0.0;
        assert!(matches!(
            grade(&bad, &GradingConfig::default()),
            Err(GradingError::BadStep(_))
        ));
    }
}
