//! The railway's shape under its irregularities: horizontal curves and their
//! cant along the chainage. A scenario's curve is an entry transition, a
//! circular arc and an exit transition of the same length; along each
//! transition the curvature ramps linearly (a clothoid) and so does the cant
//! (a straight ramp), as alignment design does it (EN 13803). The shape is
//! sampled on the track's own grid into its `curvature` and `cant_mm`
//! columns (DESIGN.md "Files", Track).
//!
//! Cant turns into the track plane's roll through the distance between the
//! rails' running centres, 1.5 m for standard gauge, the figure the cant
//! deficiency `v^2 / R - g h / 1.5` is written with.
//!
//! Layer: physical models (`track`). May import the data types; nothing above.

use crate::data::Track;
use serde::{Deserialize, Serialize};

/// Distance between the rails' running centres (standard gauge), m: a cant
/// of h rolls the track plane by asin(h / 1.5 m).
pub const RAIL_CENTRES_M: f64 = 1.5;
/// Largest cant a curve may have, mm: EN 13803 allows up to 180 mm (160 on
/// most passenger lines); 200 leaves room for a what-if.
pub const MAX_CANT_MM: f64 = 200.0;
/// Tightest curve radius, m: main lines stay above 150 m (EN 13803 tables
/// start at 150 m; tighter is yard or tram territory).
pub const MIN_RADIUS_M: f64 = 150.0;

/// One `[[line.curve]]` of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CurveSpec {
    /// Where the entry transition begins, m of chainage.
    pub start_m: f64,
    /// Length of each transition (clothoid, linear cant ramp), m.
    pub transition_m: f64,
    /// Length of the circular arc between them, m.
    pub arc_m: f64,
    /// Radius of the arc, m: positive curves to the left facing increasing
    /// chainage, negative to the right.
    pub radius_m: f64,
    /// Cant on the arc (the outer rail raised), mm.
    #[serde(default)]
    pub cant_mm: f64,
}

impl CurveSpec {
    /// Where the exit transition ends, m.
    pub fn end_m(&self) -> f64 {
        self.start_m + 2.0 * self.transition_m + self.arc_m
    }

    /// Curvature (1/m, positive left) and cant (mm) at chainage `x`.
    pub fn at(&self, x: f64) -> (f64, f64) {
        let (l, a) = (self.transition_m, self.arc_m);
        let u = x - self.start_m;
        let share = if u <= 0.0 || u >= 2.0 * l + a {
            0.0
        } else if u < l {
            u / l
        } else if u <= l + a {
            1.0
        } else {
            (2.0 * l + a - u) / l
        };
        (share / self.radius_m, share * self.cant_mm)
    }

    /// The curve's own bounds; the message names the field.
    pub fn check(&self) -> Result<(), String> {
        let finite = [
            ("start_m", self.start_m),
            ("transition_m", self.transition_m),
            ("arc_m", self.arc_m),
            ("radius_m", self.radius_m),
            ("cant_mm", self.cant_mm),
        ];
        if let Some((field, v)) = finite.iter().find(|(_, v)| !v.is_finite()) {
            return Err(format!("{field} = {v}: not a number"));
        }
        if self.transition_m <= 0.0 {
            return Err(format!(
                "transition_m = {}: must be positive (curvature and cant ramp along it)",
                self.transition_m
            ));
        }
        if self.arc_m < 0.0 {
            return Err(format!("arc_m = {}: must be 0 or more", self.arc_m));
        }
        if self.radius_m.abs() < MIN_RADIUS_M {
            return Err(format!(
                "radius_m = {}: tighter than {MIN_RADIUS_M} m (signed: positive curves left)",
                self.radius_m
            ));
        }
        if !(0.0..=MAX_CANT_MM).contains(&self.cant_mm) {
            return Err(format!("cant_mm = {}: outside 0..={MAX_CANT_MM} mm", self.cant_mm));
        }
        Ok(())
    }
}

/// Checks a line's curves: each within its bounds, inside the line, and
/// none overlapping the next (in chainage order). Returns the index of the
/// curve at fault and why.
pub fn check_curves(curves: &[CurveSpec], length_m: f64) -> Result<(), (usize, String)> {
    for (i, c) in curves.iter().enumerate() {
        c.check().map_err(|why| (i, why))?;
        if c.start_m < 0.0 || c.end_m() > length_m {
            return Err((
                i,
                format!(
                    "runs {}..{} m, outside the line's 0..{length_m} m",
                    c.start_m,
                    c.end_m()
                ),
            ));
        }
    }
    let mut order: Vec<usize> = (0..curves.len()).collect();
    order.sort_by(|&a, &b| curves[a].start_m.total_cmp(&curves[b].start_m));
    for w in order.windows(2) {
        let (a, b) = (&curves[w[0]], &curves[w[1]]);
        if b.start_m < a.end_m() {
            return Err((
                w[1],
                format!("starts at {} m, inside the curve ending at {} m", b.start_m, a.end_m()),
            ));
        }
    }
    Ok(())
}

/// Samples the curves onto the track's grid (`curvature`, `cant_mm`); with
/// no curves the track stays straight and level (both columns empty).
pub fn lay_out(track: &mut Track, curves: &[CurveSpec]) {
    if curves.is_empty() {
        track.curvature.clear();
        track.cant_mm.clear();
        return;
    }
    let n = track.len();
    let (mut k, mut h) = (vec![0.0; n], vec![0.0; n]);
    for i in 0..n {
        let x = track.x(i);
        for c in curves {
            let (ki, hi) = c.at(x);
            k[i] += ki;
            h[i] += hi;
        }
    }
    track.curvature = k;
    track.cant_mm = h;
}

/// The track plane's roll, rad (right-handed about the direction of
/// increasing chainage: positive lifts the left rail), for a cant `h_mm`
/// on a curve of curvature `kappa`: the outer rail is raised, so a left
/// curve rolls the plane to the left (negative).
pub fn roll(kappa: f64, h_mm: f64) -> f64 {
    roll_and_slope(kappa, h_mm, 0.0).0
}

/// [`roll`] and its slope along the chainage, rad/m, where the cant
/// changes by `dh_mm` mm per metre.
pub fn roll_and_slope(kappa: f64, h_mm: f64, dh_mm: f64) -> (f64, f64) {
    let s = (h_mm * 1e-3 / RAIL_CENTRES_M).clamp(-1.0, 1.0);
    let slope = dh_mm * 1e-3 / (RAIL_CENTRES_M * (1.0 - s * s).max(1e-12).sqrt());
    // the outer rail is raised: a left curve rolls the plane left
    let side = if kappa > 0.0 {
        -1.0
    } else if kappa < 0.0 {
        1.0
    } else {
        0.0
    };
    (side * s.asin(), side * slope)
}

/// The cant deficiency at speed `v` (m/s) on a curve of curvature `kappa`
/// with cant `h_mm`, m/s^2, positive towards the outside of the curve:
/// `v^2 / R - g h / 1.5` (`g` = `crate::vehicle` gravity).
pub fn cant_deficiency(v: f64, kappa: f64, h_mm: f64, g: f64) -> f64 {
    v * v * kappa.abs() - g * h_mm * 1e-3 / RAIL_CENTRES_M
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn curve() -> CurveSpec {
        CurveSpec {
            start_m: 100.0,
            transition_m: 80.0,
            arc_m: 200.0,
            radius_m: -900.0,
            cant_mm: 90.0,
        }
    }

    #[test]
    fn curvature_and_cant_ramp_along_the_transitions_and_hold_on_the_arc() {
        let c = curve();
        assert_eq!(c.at(100.0), (0.0, 0.0));
        let (k, h) = c.at(140.0);
        assert!((k + 0.5 / 900.0).abs() < 1e-15 && (h - 45.0).abs() < 1e-12);
        assert_eq!(c.at(250.0), (-1.0 / 900.0, 90.0));
        let (k, h) = c.at(420.0);
        assert!((k + 0.5 / 900.0).abs() < 1e-15 && (h - 45.0).abs() < 1e-12);
        assert_eq!(c.at(460.0), (0.0, 0.0));
        assert_eq!(c.end_m(), 460.0);
    }

    #[test]
    fn a_track_is_laid_out_on_its_own_grid() {
        let mut t = Track {
            x0: 0.0,
            dx: 0.5,
            lat_left: vec![0.0; 1201],
            lat_right: vec![0.0; 1201],
            vert_left: vec![0.0; 1201],
            vert_right: vec![0.0; 1201],
            curvature: Vec::new(),
            cant_mm: Vec::new(),
            meta: BTreeMap::new(),
        };
        lay_out(&mut t, &[curve()]);
        assert_eq!((t.curvature.len(), t.cant_mm.len()), (1201, 1201));
        assert_eq!(t.shape_at(250.0), (-1.0 / 900.0, 90.0));
        assert_eq!(t.shape_at(50.0), (0.0, 0.0));
        lay_out(&mut t, &[]);
        assert!(t.curvature.is_empty() && t.shape_at(250.0) == (0.0, 0.0));
    }

    #[test]
    fn bad_curves_are_refused_naming_the_field() {
        let bad = |f: fn(&mut CurveSpec)| {
            let mut c = curve();
            f(&mut c);
            check_curves(&[c], 1000.0).unwrap_err().1
        };
        assert!(bad(|c| c.radius_m = 100.0).contains("radius_m"));
        assert!(bad(|c| c.cant_mm = 250.0).contains("cant_mm"));
        assert!(bad(|c| c.transition_m = 0.0).contains("transition_m"));
        assert!(bad(|c| c.arc_m = f64::NAN).contains("arc_m"));
        assert!(bad(|c| c.start_m = 800.0).contains("outside the line"));
        let mut second = curve();
        second.start_m = 400.0;
        assert_eq!(check_curves(&[curve(), second.clone()], 2000.0).unwrap_err().0, 1);
        second.start_m = 460.0;
        assert!(check_curves(&[curve(), second], 2000.0).is_ok());
    }

    #[test]
    fn a_left_curve_rolls_the_track_plane_left_and_the_deficiency_vanishes_at_balance() {
        assert!(roll(1.0 / 900.0, 90.0) < 0.0 && roll(-1.0 / 900.0, 90.0) > 0.0);
        assert!((roll(1.0 / 900.0, 90.0).sin() + 0.06).abs() < 1e-12);
        let g = 9.81;
        let balance = (g * 0.09 * 900.0 / 1.5f64).sqrt();
        assert!(cant_deficiency(balance, 1.0 / 900.0, 90.0, g).abs() < 1e-12);
        assert!((cant_deficiency(30.0, -1.0 / 900.0, 90.0, g) - (1.0 - g * 0.06)).abs() < 1e-12);
    }
}
