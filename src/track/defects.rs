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
mod tests {
    use super::*;
    use crate::track::serde_test::{parse, V};
    use crate::track::synth::{synthesize, SynthConfig};
    use crate::track::Spectrum;
    use std::collections::BTreeMap;

    fn flat(length_m: f64, dx: f64) -> Track {
        let n = (length_m / dx).round() as usize + 1;
        Track {
            x0: 0.0,
            dx,
            lat_left: vec![0.0; n],
            lat_right: vec![0.0; n],
            vert_left: vec![0.0; n],
            vert_right: vec![0.0; n],
            meta: BTreeMap::new(),
        }
    }

    fn argmin(v: &[f64]) -> usize {
        (0..v.len()).min_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap_or(0)
    }

    #[test]
    fn planted_dip_has_its_depth_and_chainage_on_a_random_track() {
        let base = synthesize(&SynthConfig::new(Spectrum::Fra4, 3000.0, 9)).expect("valid");
        let mut t = base.clone();
        let dip = Defect::Dip {
            chainage_m: 1500.0,
            length_m: 10.0,
            depth_mm: 12.0,
            rail: Rail::Both,
        };
        apply_defects(&mut t, &[dip]).expect("inside the track");
        let diff: Vec<f64> = (0..t.len()).map(|i| t.vert_left[i] - base.vert_left[i]).collect();
        let i = argmin(&diff);
        assert!((t.x(i) - 1500.0).abs() <= t.dx / 2.0, "bottom at {}", t.x(i));
        assert!((diff[i] + 12.0).abs() < 1e-9, "depth {}", diff[i]);
        // Quarter length from the centre the cosine dip is at half depth.
        let q = ((1502.5 - t.x0) / t.dx).round() as usize;
        assert!((diff[q] + 6.0).abs() < 1e-9, "{}", diff[q]);
        // Nothing changes outside the defect or on the lateral channels.
        for j in 0..t.len() {
            if (t.x(j) - 1500.0).abs() >= 5.0 {
                assert_eq!(t.vert_left[j], base.vert_left[j]);
                assert_eq!(t.vert_right[j], base.vert_right[j]);
            }
            assert_eq!(t.lat_left[j], base.lat_left[j]);
        }
    }

    #[test]
    fn level_gauge_alignment_relations_of_one_sided_defects() {
        let mut t = flat(100.0, 0.25);
        let defects = [
            Defect::Dip {
                chainage_m: 20.0,
                length_m: 4.0,
                depth_mm: 8.0,
                rail: Rail::Left,
            },
            Defect::LateralKink {
                chainage_m: 50.0,
                length_m: 6.0,
                amplitude_mm: 5.0,
                rail: Rail::Both,
            },
            Defect::LateralKink {
                chainage_m: 60.0,
                length_m: 6.0,
                amplitude_mm: 3.0,
                rail: Rail::Right,
            },
            Defect::Twist {
                chainage_m: 80.0,
                length_m: 12.0,
                depth_mm: 6.0,
                rail: Rail::Right,
            },
        ];
        apply_defects(&mut t, &defects).expect("inside");
        let at = |x: f64| ((x - t.x0) / t.dx).round() as usize;
        let level = |i: usize| t.vert_left[i] - t.vert_right[i];
        let long_level = |i: usize| 0.5 * (t.vert_left[i] + t.vert_right[i]);
        let gauge = |i: usize| t.lat_left[i] - t.lat_right[i];
        let alignment = |i: usize| 0.5 * (t.lat_left[i] + t.lat_right[i]);
        // Left-rail dip: level -8, longitudinal level -4.
        assert!((level(at(20.0)) + 8.0).abs() < 1e-12);
        assert!((long_level(at(20.0)) + 4.0).abs() < 1e-12);
        // Kink on both rails: alignment 5, gauge untouched.
        assert!((alignment(at(50.0)) - 5.0).abs() < 1e-12);
        assert_eq!(gauge(at(50.0)), 0.0);
        // Right rail moved 3 mm left: gauge -3, alignment 1.5.
        assert!((gauge(at(60.0)) + 3.0).abs() < 1e-12);
        assert!((alignment(at(60.0)) - 1.5).abs() < 1e-12);
        // Twist of the right rail: level ramps to +6 with 2*6/12 = 1 mm/m.
        assert!((level(at(80.0)) - 6.0).abs() < 1e-12);
        let slope = (level(at(77.0)) - level(at(75.0))) / 2.0;
        assert!((slope - 1.0).abs() < 1e-12, "twist {slope} mm/m");
        assert_eq!(level(at(86.0)), 0.0);
    }

    #[test]
    fn bad_defects_are_rejected_and_leave_the_track_alone() {
        let good = Defect::Dip {
            chainage_m: 50.0,
            length_m: 5.0,
            depth_mm: 3.0,
            rail: Rail::Both,
        };
        let cases = [
            Defect::Dip {
                chainage_m: 50.0,
                length_m: 0.0,
                depth_mm: 3.0,
                rail: Rail::Both,
            },
            Defect::Twist {
                chainage_m: 50.0,
                length_m: 5.0,
                depth_mm: 3.0,
                rail: Rail::Both,
            },
            Defect::LateralKink {
                chainage_m: 50.0,
                length_m: 5.0,
                amplitude_mm: f64::NAN,
                rail: Rail::Left,
            },
        ];
        for bad in cases {
            let mut t = flat(100.0, 0.5);
            let err = apply_defects(&mut t, &[good.clone(), bad]).expect_err("rejected");
            assert!(matches!(err, TrackError::InvalidDefect { index: 1, .. }), "{err}");
            assert_eq!(t, flat(100.0, 0.5));
        }
        let mut t = flat(100.0, 0.5);
        let far = Defect::Dip {
            chainage_m: 5000.0,
            length_m: 5.0,
            depth_mm: 3.0,
            rail: Rail::Both,
        };
        let err = apply_defects(&mut t, &[far]).expect_err("outside");
        assert!(err.to_string().contains("5000"), "{err}");
    }

    #[test]
    fn scenario_file_shape_deserializes() {
        let dip: Defect = parse(&[
            ("kind", V::S("dip")),
            ("chainage_m", V::N(1500.0)),
            ("length_m", V::N(10.0)),
            ("depth_mm", V::N(12.0)),
            ("rail", V::S("both")),
        ])
        .expect("the documented example parses");
        assert_eq!(
            dip,
            Defect::Dip {
                chainage_m: 1500.0,
                length_m: 10.0,
                depth_mm: 12.0,
                rail: Rail::Both
            }
        );
        let kink: Defect = parse(&[
            ("kind", V::S("lateral_kink")),
            ("chainage_m", V::N(10.0)),
            ("length_m", V::N(3.0)),
            ("amplitude_mm", V::N(4.0)),
        ])
        .expect("rail defaults to both");
        assert!(matches!(kink, Defect::LateralKink { rail: Rail::Both, .. }));
        let twist: Defect = parse(&[
            ("kind", V::S("twist")),
            ("chainage_m", V::N(10.0)),
            ("length_m", V::N(3.0)),
            ("depth_mm", V::N(4.0)),
            ("rail", V::S("left")),
        ])
        .expect("twist parses");
        assert!(matches!(twist, Defect::Twist { rail: Rail::Left, .. }));
        let typo = parse::<Defect>(&[
            ("kind", V::S("dip")),
            ("chainage_m", V::N(1.0)),
            ("length_m", V::N(1.0)),
            ("depht_mm", V::N(1.0)),
        ]);
        assert!(typo.is_err(), "a misspelt field must not pass silently");
        let unknown_kind = parse::<Defect>(&[("kind", V::S("hump")), ("chainage_m", V::N(1.0))]);
        assert!(unknown_kind.is_err());
    }
}
