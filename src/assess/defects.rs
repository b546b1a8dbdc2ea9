//! Isolated defects: mean-to-peak exceedances of each rail's longitudinal
//! level and alignment in band D1 against alert (AL), intervention (IL) and
//! immediate-action (IAL) limits by speed band, in the manner of EN 13848-5.
//! Exceeding samples closer than a gap tolerance merge into one defect,
//! classed by the highest limit its peak exceeds.
//!
//! Limits file (TOML); the whole `speed_bands` list replaces the default:
//! ```toml
//! gap_tolerance_m = 1.0
//! [[speed_bands]]
//! max_speed_kmh = 80.0
//! longitudinal_level = { al_mm = 18.0, il_mm = 26.0, ial_mm = 35.0 }
//! alignment = { al_mm = 11.0, il_mm = 17.0, ial_mm = 22.0 }
//! ```
//!
//! Layer: analysis (assess). May import the track and data types and its
//! sibling `metrics`/`grading`; never the workflows.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::grading::check_track;
use super::metrics::en_band_masked;
use crate::data::Track;
use crate::track::bands::Band;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum DefectError {
    #[error("defect limits: {0}")]
    Toml(String),
    #[error("defect limits: {0}")]
    BadConfig(String),
    #[error("no defect limits for {0} km/h (above the fastest speed band)")]
    NoLimitsForSpeed(f64),
    #[error("track: {0}")]
    BadTrack(String),
}

/// Geometry signal a defect is found in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DefectParameter {
    LongitudinalLevelLeft,
    LongitudinalLevelRight,
    AlignmentLeft,
    AlignmentRight,
}

/// Highest limit tier a defect exceeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum LimitClass {
    #[serde(rename = "AL")]
    Al,
    #[serde(rename = "IL")]
    Il,
    #[serde(rename = "IAL")]
    Ial,
}

impl DefectParameter {
    pub const ALL: [DefectParameter; 4] = [
        DefectParameter::LongitudinalLevelLeft,
        DefectParameter::LongitudinalLevelRight,
        DefectParameter::AlignmentLeft,
        DefectParameter::AlignmentRight,
    ];

    /// Its name in files and reports (the serde name).
    pub fn as_str(self) -> &'static str {
        match self {
            DefectParameter::LongitudinalLevelLeft => "longitudinal_level_left",
            DefectParameter::LongitudinalLevelRight => "longitudinal_level_right",
            DefectParameter::AlignmentLeft => "alignment_left",
            DefectParameter::AlignmentRight => "alignment_right",
        }
    }

    /// The parameter [`Self::as_str`] calls `name`.
    pub fn from_name(name: &str) -> Option<DefectParameter> {
        Self::ALL.into_iter().find(|p| p.as_str() == name)
    }

    /// An alignment (lateral) parameter, else a longitudinal level.
    pub fn is_alignment(self) -> bool {
        matches!(self, DefectParameter::AlignmentLeft | DefectParameter::AlignmentRight)
    }
}

impl std::fmt::Display for DefectParameter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

impl LimitClass {
    pub const ALL: [LimitClass; 3] = [LimitClass::Al, LimitClass::Il, LimitClass::Ial];

    /// Its name in files and reports (the serde name).
    pub fn as_str(self) -> &'static str {
        match self {
            LimitClass::Al => "AL",
            LimitClass::Il => "IL",
            LimitClass::Ial => "IAL",
        }
    }

    /// The class [`Self::as_str`] calls `name`.
    pub fn from_name(name: &str) -> Option<LimitClass> {
        Self::ALL.into_iter().find(|c| c.as_str() == name)
    }
}

impl std::fmt::Display for LimitClass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

/// Mean-to-peak limits of one parameter, mm, `al < il < ial`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TierLimits {
    pub al_mm: f64,
    pub il_mm: f64,
    pub ial_mm: f64,
}

impl TierLimits {
    /// Tier of a mean-to-peak magnitude; `None` below AL.
    fn class_of(&self, magnitude: f64) -> Option<LimitClass> {
        if magnitude > self.ial_mm {
            Some(LimitClass::Ial)
        } else if magnitude > self.il_mm {
            Some(LimitClass::Il)
        } else if magnitude > self.al_mm {
            Some(LimitClass::Al)
        } else {
            None
        }
    }
}

/// Limits for line speeds up to `max_speed_kmh` (and above the previous band).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpeedBandLimits {
    pub max_speed_kmh: f64,
    pub longitudinal_level: TierLimits,
    pub alignment: TierLimits,
}

/// Defect detection configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DefectConfig {
    /// Exceeding samples separated by at most this much non-exceeding track
    /// form one defect, m.
    pub gap_tolerance_m: f64,
    /// Ascending in `max_speed_kmh`.
    pub speed_bands: Vec<SpeedBandLimits>,
}

impl Default for DefectConfig {
    /// IAL: the EN 13848-5 (2008+A1:2010) immediate-action figures as quoted
    /// in DOMAIN.md (longitudinal level 35/28/26/23/20 mm, alignment
    /// 22/17/16/12/10 mm for <=80, 80-120, 120-160, 160-230, 230-300 km/h;
    /// not checked against the standard's text). AL and IL are placeholders
    /// (about 1/2 and 3/4 of IAL): the infrastructure manager sets them.
    fn default() -> Self {
        let band = |v: f64, ll: [f64; 3], al: [f64; 3]| SpeedBandLimits {
            max_speed_kmh: v,
            longitudinal_level: TierLimits {
                al_mm: ll[0],
                il_mm: ll[1],
                ial_mm: ll[2],
            },
            alignment: TierLimits {
                al_mm: al[0],
                il_mm: al[1],
                ial_mm: al[2],
            },
        };
        DefectConfig {
            gap_tolerance_m: 1.0,
            speed_bands: vec![
                band(80.0, [18.0, 26.0, 35.0], [11.0, 17.0, 22.0]),
                band(120.0, [14.0, 21.0, 28.0], [9.0, 13.0, 17.0]),
                band(160.0, [13.0, 20.0, 26.0], [8.0, 12.0, 16.0]),
                band(230.0, [12.0, 17.0, 23.0], [6.0, 9.0, 12.0]),
                band(300.0, [10.0, 15.0, 20.0], [5.0, 8.0, 10.0]),
            ],
        }
    }
}

impl DefectConfig {
    /// Reads a limits file; keys left out keep their defaults.
    pub fn from_toml_str(text: &str) -> Result<DefectConfig, DefectError> {
        let c: DefectConfig = toml::from_str(text).map_err(|e| DefectError::Toml(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Checks tiers ascend within each band and bands ascend in speed.
    pub fn validate(&self) -> Result<(), DefectError> {
        if !(self.gap_tolerance_m >= 0.0 && self.gap_tolerance_m.is_finite()) {
            return Err(DefectError::BadConfig(format!(
                "gap_tolerance_m = {} must be non-negative",
                self.gap_tolerance_m
            )));
        }
        if self.speed_bands.is_empty() {
            return Err(DefectError::BadConfig("no speed bands".into()));
        }
        let mut prev = 0.0;
        for b in &self.speed_bands {
            if b.max_speed_kmh.is_nan() || b.max_speed_kmh <= prev {
                return Err(DefectError::BadConfig(format!(
                    "speed band {} km/h is not above {prev} km/h",
                    b.max_speed_kmh
                )));
            }
            prev = b.max_speed_kmh;
            for (name, t) in [("longitudinal_level", b.longitudinal_level), ("alignment", b.alignment)] {
                if !(t.al_mm > 0.0 && t.al_mm < t.il_mm && t.il_mm < t.ial_mm && t.ial_mm.is_finite()) {
                    return Err(DefectError::BadConfig(format!(
                        "{name} at {} km/h: need 0 < al < il < ial, got {t:?}",
                        b.max_speed_kmh
                    )));
                }
            }
        }
        Ok(())
    }

    /// The band of a line speed: the first whose maximum is not below it.
    pub fn limits_for(&self, speed_kmh: f64) -> Result<&SpeedBandLimits, DefectError> {
        self.speed_bands
            .iter()
            .find(|b| speed_kmh <= b.max_speed_kmh)
            .ok_or(DefectError::NoLimitsForSpeed(speed_kmh))
    }
}

/// One isolated defect.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Defect {
    pub parameter: DefectParameter,
    /// Chainage of the first and last exceeding sample, m.
    pub start_m: f64,
    pub end_m: f64,
    /// Chainage of the largest magnitude, m.
    pub peak_m: f64,
    /// D1 value at the peak (signed: negative is a dip), mm.
    pub peak_mm: f64,
    pub limit_class: LimitClass,
}

/// Defects of `track` at line speed `speed_kmh`, sorted by chainage.
pub fn detect_defects(track: &Track, speed_kmh: f64, config: &DefectConfig) -> Result<Vec<Defect>, DefectError> {
    config.validate()?;
    check_track(track).map_err(|e| DefectError::BadTrack(e.to_string()))?;
    let limits = config.limits_for(speed_kmh)?;
    let signals = [
        (
            DefectParameter::LongitudinalLevelLeft,
            &track.vert_left,
            limits.longitudinal_level,
        ),
        (
            DefectParameter::LongitudinalLevelRight,
            &track.vert_right,
            limits.longitudinal_level,
        ),
        (DefectParameter::AlignmentLeft, &track.lat_left, limits.alignment),
        (DefectParameter::AlignmentRight, &track.lat_right, limits.alignment),
    ];
    let mut out = Vec::new();
    for (parameter, raw, tiers) in signals {
        let d1 = en_band_masked(raw, track.dx, Band::D1);
        out.extend(merge_exceedances(
            &d1,
            track.x0,
            track.dx,
            tiers,
            config.gap_tolerance_m,
            parameter,
        ));
    }
    out.sort_by(|a, b| a.start_m.total_cmp(&b.start_m).then(a.parameter.cmp(&b.parameter)));
    Ok(out)
}

/// Runs of samples above AL (NaN never exceeds), merged across gaps of at
/// most `gap_m`, each classed by its peak.
fn merge_exceedances(
    values: &[f64],
    x0: f64,
    dx: f64,
    tiers: TierLimits,
    gap_m: f64,
    parameter: DefectParameter,
) -> Vec<Defect> {
    let max_gap = (gap_m / dx + 1e-9).floor() as usize;
    let mut out = Vec::new();
    // (first, last, peak index) of the run being built
    let mut run: Option<(usize, usize, usize)> = None;
    let close = |(first, last, peak): (usize, usize, usize), out: &mut Vec<Defect>| {
        if let Some(limit_class) = tiers.class_of(values[peak].abs()) {
            out.push(Defect {
                parameter,
                start_m: x0 + first as f64 * dx,
                end_m: x0 + last as f64 * dx,
                peak_m: x0 + peak as f64 * dx,
                peak_mm: values[peak],
                limit_class,
            });
        }
    };
    for (i, v) in values.iter().enumerate() {
        if v.is_nan() || v.abs() <= tiers.al_mm {
            continue;
        }
        run = match run {
            Some((first, last, peak)) if i - last - 1 <= max_gap => {
                let peak = if v.abs() > values[peak].abs() { i } else { peak };
                Some((first, i, peak))
            }
            Some(done) => {
                close(done, &mut out);
                Some((i, i, i))
            }
            None => Some((i, i, i)),
        };
    }
    if let Some(done) = run {
        close(done, &mut out);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use std::f64::consts::{PI, TAU};

    #[test]
    fn names_are_the_serde_names_and_read_back() {
        for p in DefectParameter::ALL {
            assert_eq!(serde_json::to_value(p).unwrap(), p.as_str());
            assert_eq!(DefectParameter::from_name(p.as_str()), Some(p));
            assert_eq!(format!("{p}"), p.as_str());
        }
        for c in LimitClass::ALL {
            assert_eq!(serde_json::to_value(c).unwrap(), c.as_str());
            assert_eq!(LimitClass::from_name(c.as_str()), Some(c));
        }
        assert_eq!(DefectParameter::from_name("gauge"), None);
        assert_eq!(LimitClass::from_name("al"), None);
    }

    fn flat_track(n: usize, dx: f64, x0: f64) -> Track {
        Track {
            x0,
            dx,
            lat_left: vec![0.0; n],
            lat_right: vec![0.0; n],
            vert_left: vec![0.0; n],
            vert_right: vec![0.0; n],
            meta: BTreeMap::new(),
        }
    }

    /// D1 value at the centre of a raised-cosine dip (depth `depth`, length
    /// `len`), by quadrature of the ideal 3-25 m band-pass impulse response.
    fn ideal_d1_centre(depth: f64, len: f64) -> f64 {
        let sinc = |f: f64, u: f64| {
            if u == 0.0 {
                2.0 * f
            } else {
                (TAU * f * u).sin() / (PI * u)
            }
        };
        let n = 4000;
        let h = len / n as f64;
        (0..=n)
            .map(|k| {
                let u = -0.5 * len + k as f64 * h;
                let w = if k == 0 || k == n { 0.5 } else { 1.0 };
                let dip = -0.5 * depth * (1.0 + (TAU * u / len).cos());
                w * h * dip * (sinc(1.0 / 3.0, u) - sinc(1.0 / 25.0, u))
            })
            .sum()
    }

    #[test]
    fn dip_found_at_its_chainage_with_its_class() {
        // raised-cosine dips 8 m long: left rail at 1500 m (36 mm deep),
        // right rail at 2500 m (18 mm)
        let (dx, x0) = (0.25, 1000.0);
        let mut t = flat_track(8000, dx, x0);
        let dip = |x: f64, at: f64, depth: f64| {
            let u = x - at;
            if u.abs() < 4.0 {
                -0.5 * depth * (1.0 + (PI * u / 4.0).cos())
            } else {
                0.0
            }
        };
        for i in 0..t.len() {
            let x = t.x(i);
            t.vert_left[i] = dip(x, 1500.0, 36.0);
            t.vert_right[i] = dip(x, 2500.0, 18.0);
        }
        // D1 removes the dip's long-wave content: its mean-to-peak depth is
        // about 2/3 of the raw depth (24.6 and 12.3 mm)
        let (deep, shallow) = (ideal_d1_centre(36.0, 8.0), ideal_d1_centre(18.0, 8.0));
        let cfg = DefectConfig::default();
        let d = detect_defects(&t, 100.0, &cfg).unwrap();
        // 100 km/h: longitudinal level AL 14, IL 21, IAL 28
        assert_eq!(d.len(), 1, "{d:?}");
        let a = d[0];
        assert_eq!(a.parameter, DefectParameter::LongitudinalLevelLeft);
        assert!((a.peak_m - 1500.0).abs() <= 0.25, "{a:?}");
        assert!((a.peak_mm - deep).abs() < 0.01 * deep.abs(), "{a:?} vs {deep}");
        assert_eq!(a.limit_class, LimitClass::Il);
        assert!(a.start_m < 1500.0 && a.end_m > 1500.0 && a.end_m - a.start_m < 8.0);
        // 250 km/h: AL 10, IL 15, IAL 20
        let fast = detect_defects(&t, 250.0, &cfg).unwrap();
        assert_eq!(fast.len(), 2, "{fast:?}");
        assert_eq!(fast[0].limit_class, LimitClass::Ial);
        let b = fast[1];
        assert_eq!(b.parameter, DefectParameter::LongitudinalLevelRight);
        assert!((b.peak_m - 2500.0).abs() <= 0.25);
        assert!((b.peak_mm - shallow).abs() < 0.01 * shallow.abs(), "{b:?} vs {shallow}");
        assert_eq!(b.limit_class, LimitClass::Al);
    }

    #[test]
    fn sine_peaks_are_defects_at_known_chainages() {
        // alignment sine of 11.5 mm, 10 m wavelength, over 200 m in the middle
        // of 2 km: at 200 km/h every crest and trough exceeds IL (9) and stays
        // under IAL (12)
        let (dx, x0) = (0.25, 0.0);
        let mut t = flat_track(8000, dx, x0);
        let amp = 11.5;
        for i in 0..t.len() {
            let x = t.x(i);
            if (900.0..1100.0).contains(&x) {
                t.lat_left[i] = amp * (TAU * (x - 900.0) / 10.0).sin();
            }
        }
        let d = detect_defects(&t, 200.0, &DefectConfig::default()).unwrap();
        let inner: Vec<&Defect> = d.iter().filter(|d| d.peak_m > 920.0 && d.peak_m < 1080.0).collect();
        // crests at 902.5 + 10 k, troughs at 907.5 + 10 k
        assert_eq!(inner.len(), 32, "{d:?}");
        for def in inner {
            assert_eq!(def.parameter, DefectParameter::AlignmentLeft);
            assert_eq!(def.limit_class, LimitClass::Il);
            assert!((def.peak_mm.abs() - amp).abs() < 0.02 * amp, "{def:?}");
            let phase = (def.peak_m - 902.5).rem_euclid(5.0);
            assert!(!(0.01..=4.99).contains(&phase), "{def:?}");
        }
    }

    #[test]
    fn runs_merge_within_gap_tolerance() {
        let tiers = TierLimits {
            al_mm: 1.0,
            il_mm: 2.0,
            ial_mm: 3.0,
        };
        // exceeding at 2,3 and 6 (gap of two samples = 0.5 m), then 12
        let mut v = vec![0.0; 15];
        v[2] = 1.5;
        v[3] = -2.5;
        v[6] = 1.2;
        v[12] = 3.5;
        let p = DefectParameter::AlignmentRight;
        let merged = merge_exceedances(&v, 10.0, 0.25, tiers, 0.5, p);
        assert_eq!(merged.len(), 2);
        assert_eq!((merged[0].start_m, merged[0].end_m), (10.5, 11.5));
        assert_eq!((merged[0].peak_m, merged[0].peak_mm), (10.75, -2.5));
        assert_eq!(merged[0].limit_class, LimitClass::Il);
        assert_eq!(merged[1].limit_class, LimitClass::Ial);
        let split = merge_exceedances(&v, 10.0, 0.25, tiers, 0.25, p);
        assert_eq!(split.len(), 3);
        v[7] = f64::NAN;
        assert_eq!(merge_exceedances(&v, 10.0, 0.25, tiers, 0.25, p).len(), 3);
    }

    #[test]
    fn config_reading_and_errors() {
        let cfg = DefectConfig::default();
        assert_eq!(cfg.limits_for(80.0).unwrap().longitudinal_level.ial_mm, 35.0);
        assert_eq!(cfg.limits_for(80.1).unwrap().alignment.ial_mm, 17.0);
        assert_eq!(cfg.limits_for(300.0).unwrap().alignment.ial_mm, 10.0);
        assert_eq!(cfg.limits_for(301.0), Err(DefectError::NoLimitsForSpeed(301.0)));
        let text = toml::to_string(&cfg).unwrap();
        assert_eq!(DefectConfig::from_toml_str(&text).unwrap(), cfg);
        let one = DefectConfig::from_toml_str(
            "gap_tolerance_m = 2.0\n[[speed_bands]]\nmax_speed_kmh = 100.0\n\
             longitudinal_level = { al_mm = 5.0, il_mm = 8.0, ial_mm = 20.0 }\n\
             alignment = { al_mm = 4.0, il_mm = 6.0, ial_mm = 15.0 }\n",
        )
        .unwrap();
        assert_eq!(one.speed_bands.len(), 1);
        assert!(DefectConfig::from_toml_str(
            "[[speed_bands]]\nmax_speed_kmh = 100.0\n\
             longitudinal_level = { al_mm = 9.0, il_mm = 8.0, ial_mm = 20.0 }\n\
             alignment = { al_mm = 4.0, il_mm = 6.0, ial_mm = 15.0 }\n"
        )
        .is_err());
        assert!(matches!(
            DefectConfig::from_toml_str("gap = 1"),
            Err(DefectError::Toml(_))
        ));
        let mut bad = flat_track(10, 0.25, 0.0);
        bad.lat_right.clear();
        assert!(matches!(
            detect_defects(&bad, 100.0, &cfg),
            Err(DefectError::BadTrack(_))
        ));
    }
}
