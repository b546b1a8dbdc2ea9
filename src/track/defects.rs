//! Isolated defects planted on a track (scenario files, TOML), e.g.
//! `{ kind = "dip", chainage_m = 1500.0, length_m = 10.0, depth_mm = 12.0, rail = "both" }`.
//!
//! Shapes, each centred on `chainage_m` and spanning `length_m`:
//! - `dip`: cosine dip, `-depth (1 - cos(2 pi s / L)) / 2` for s in [0, L],
//!   on the named rail(s); its bottom, `-depth_mm`, is at `chainage_m`.
//! - `lateral_kink`: triangular lateral offset (a kink is a change of
//!   direction: slope `2 amplitude / L` out and back), `amplitude_mm` at
//!   `chainage_m`, positive to the left, on the named rail(s).
//! - `twist`: the named rail goes down linearly to `depth_mm` at `chainage_m`
//!   and back up, so cross level ramps and returns with a twist of
//!   `2 depth / L` mm/m.

use serde::{Deserialize, Serialize};

use super::TrackError;
use crate::data::Track;

/// Which rail a defect is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Rail {
    Left,
    Right,
    Both,
}

fn both() -> Rail {
    Rail::Both
}

/// One isolated defect, tagged by `kind` in scenario files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Defect {
    Dip {
        chainage_m: f64,
        length_m: f64,
        /// Positive: the rail goes down.
        depth_mm: f64,
        #[serde(default = "both")]
        rail: Rail,
    },
    LateralKink {
        chainage_m: f64,
        length_m: f64,
        /// Positive: to the left.
        amplitude_mm: f64,
        #[serde(default = "both")]
        rail: Rail,
    },
    Twist {
        chainage_m: f64,
        length_m: f64,
        /// Positive: `rail` goes down.
        depth_mm: f64,
        /// `left` or `right`.
        rail: Rail,
    },
}

impl Defect {
    pub fn chainage_m(&self) -> f64 {
        match *self {
            Defect::Dip { chainage_m, .. }
            | Defect::LateralKink { chainage_m, .. }
            | Defect::Twist { chainage_m, .. } => chainage_m,
        }
    }

    pub fn length_m(&self) -> f64 {
        match *self {
            Defect::Dip { length_m, .. } | Defect::LateralKink { length_m, .. } | Defect::Twist { length_m, .. } => {
                length_m
            }
        }
    }

    fn check(&self, index: usize) -> Result<(), TrackError> {
        let bad = |reason: String| Err(TrackError::InvalidDefect { index, reason });
        let (c, l) = (self.chainage_m(), self.length_m());
        if !c.is_finite() {
            return bad(format!("chainage_m = {c} must be finite"));
        }
        if !(l > 0.0 && l.is_finite()) {
            return bad(format!("length_m = {l} must be positive and finite"));
        }
        let (name, size) = match *self {
            Defect::Dip { depth_mm, .. } | Defect::Twist { depth_mm, .. } => ("depth_mm", depth_mm),
            Defect::LateralKink { amplitude_mm, .. } => ("amplitude_mm", amplitude_mm),
        };
        if !size.is_finite() {
            return bad(format!("{name} = {size} must be finite"));
        }
        if let Defect::Twist { rail: Rail::Both, .. } = self {
            return bad("a twist lowers one rail: rail must be \"left\" or \"right\"".into());
        }
        Ok(())
    }
}

/// A defects file (`track synth --defects FILE.toml`): `[[defect]]` tables,
/// each a [`Defect`] (`kind = "dip"`, `chainage_m`, `length_m`, `depth_mm`, ...).
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DefectFile {
    #[serde(default)]
    pub defect: Vec<Defect>,
}

impl DefectFile {
    /// Parses a defects file; the error names the file and, for TOML, the
    /// line at fault. Every defect is checked when it is applied.
    pub fn load(path: &std::path::Path) -> Result<DefectFile, TrackError> {
        let bad = |reason: String| TrackError::DefectFile {
            path: path.to_path_buf(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        toml::from_str(&text).map_err(|e| bad(e.to_string()))
    }
}

/// Adds the defects to the track's rails, after checking all of them (so a
/// bad entry leaves the track untouched). A defect that covers no sample of
/// the track is an error: it is almost surely a chainage typo.
pub fn apply_defects(track: &mut Track, defects: &[Defect]) -> Result<(), TrackError> {
    let n = track.len();
    let (from_m, to_m) = (track.x0, track.x(n.saturating_sub(1)));
    let mut spans = Vec::with_capacity(defects.len());
    for (index, d) in defects.iter().enumerate() {
        d.check(index)?;
        let (start, end) = (d.chainage_m() - 0.5 * d.length_m(), d.chainage_m() + 0.5 * d.length_m());
        // Samples strictly inside (start, end); the shapes are zero at the ends.
        let first = ((start - track.x0) / track.dx).floor() + 1.0;
        let last = ((end - track.x0) / track.dx).ceil() - 1.0;
        let first = first.max(0.0);
        let last = last.min(n as f64 - 1.0);
        if n == 0 || first > last {
            return Err(TrackError::DefectOutsideTrack {
                index,
                chainage_m: d.chainage_m(),
                from_m,
                to_m,
            });
        }
        spans.push((first as usize, last as usize, start));
    }
    for (d, (first, last, start)) in defects.iter().zip(spans) {
        let l = d.length_m();
        for i in first..=last {
            let s = ((track.x(i) - start) / l).clamp(0.0, 1.0);
            let cosine = 0.5 * (1.0 - (2.0 * std::f64::consts::PI * s).cos());
            let triangle = 1.0 - (2.0 * s - 1.0).abs();
            match *d {
                Defect::Dip { depth_mm, rail, .. } => {
                    add(&mut track.vert_left, &mut track.vert_right, rail, i, -depth_mm * cosine)
                }
                Defect::LateralKink { amplitude_mm, rail, .. } => add(
                    &mut track.lat_left,
                    &mut track.lat_right,
                    rail,
                    i,
                    amplitude_mm * triangle,
                ),
                Defect::Twist { depth_mm, rail, .. } => add(
                    &mut track.vert_left,
                    &mut track.vert_right,
                    rail,
                    i,
                    -depth_mm * triangle,
                ),
            }
        }
    }
    Ok(())
}

fn add(left: &mut [f64], right: &mut [f64], rail: Rail, i: usize, v: f64) {
    if matches!(rail, Rail::Left | Rail::Both) {
        left[i] += v;
    }
    if matches!(rail, Rail::Right | Rail::Both) {
        right[i] += v;
    }
}

#[cfg(test)]
mod tests;
