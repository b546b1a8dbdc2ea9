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
use rayon::prelude::*;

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
    // a signal equal to an earlier one (the nightly job's two lateral rails
    // are one profile) shares its band-pass; the others run in parallel
    let same_as: Vec<usize> = (0..signals.len())
        .map(|i| (0..i).find(|&j| same_bits(signals[j].1, signals[i].1)).unwrap_or(i))
        .collect();
    let d1: Vec<Option<Vec<f64>>> = (0..signals.len())
        .into_par_iter()
        .map(|i| (same_as[i] == i).then(|| en_band_masked(signals[i].1, track.dx, Band::D1)))
        .collect();
    let mut out = Vec::new();
    for (i, (parameter, _, tiers)) in signals.into_iter().enumerate() {
        out.extend(merge_exceedances(
            d1[same_as[i]].as_deref().unwrap_or_default(),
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

/// Whether two signals hold the same values, NaN included.
fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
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
mod tests;
