//! Line geometry: `_lines.json` or `_lines.toml` in the fleet root maps a line
//! id to a WGS84 polyline `[[lon, lat], ...]` (degrees) whose first vertex is
//! chainage 0 (or `{ start_m = .., coordinates = [...] }` for another
//! origin). Chainage maps to a point by distance along the polyline, each
//! leg measured on the sphere (haversine, mean Earth radius 6,371,008.8 m,
//! IUGG) and interpolated linearly in lon/lat inside the leg.
//!
//! With `nightly --network FILE` the network (DESIGN.md "Network") places
//! the night's rows instead: a row's `x` is its address's km x 1000 on its
//! line and track, as `ingest` writes recordings ([`Geometry`]).
//!
//! Layer: workflows (nightly). Reads one fleet file; imports the data
//! layer's network.

use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Mean Earth radius R1 of IUGG/GRS80, m (Moritz 2000, "Geodetic Reference System 1980").
pub const EARTH_RADIUS_M: f64 = 6_371_008.8;

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
enum LineSpec {
    Plain(Vec<[f64; 2]>),
    WithStart { start_m: f64, coordinates: Vec<[f64; 2]> },
}

/// One line's polyline with cumulative distances.
#[derive(Debug, Clone, PartialEq)]
pub struct Polyline {
    pub start_m: f64,
    pub points: Vec<[f64; 2]>,
    /// Distance from the first vertex to each vertex, m.
    pub cumulative_m: Vec<f64>,
}

/// Great-circle distance between two `[lon, lat]` points in degrees, m.
pub fn haversine_m(a: [f64; 2], b: [f64; 2]) -> f64 {
    let (la1, la2) = (a[1].to_radians(), b[1].to_radians());
    let dla = la2 - la1;
    let dlo = (b[0] - a[0]).to_radians();
    let h = (0.5 * dla).sin().powi(2) + la1.cos() * la2.cos() * (0.5 * dlo).sin().powi(2);
    2.0 * EARTH_RADIUS_M * h.sqrt().min(1.0).asin()
}

impl Polyline {
    fn new(start_m: f64, points: Vec<[f64; 2]>) -> Result<Polyline, String> {
        if points.len() < 2 {
            return Err("a polyline needs at least two points".into());
        }
        if let Some(p) = points
            .iter()
            .find(|p| !(p[0].is_finite() && p[1].is_finite() && p[0].abs() <= 180.0 && p[1].abs() <= 90.0))
        {
            return Err(format!("point {p:?} is not [lon, lat] in degrees"));
        }
        if !start_m.is_finite() {
            return Err(format!("start_m = {start_m} must be finite"));
        }
        let mut cumulative_m = vec![0.0];
        for w in points.windows(2) {
            let last = *cumulative_m.last().unwrap_or(&0.0);
            cumulative_m.push(last + haversine_m(w[0], w[1]));
        }
        Ok(Polyline {
            start_m,
            points,
            cumulative_m,
        })
    }

    /// `[lon, lat]` at chainage `x_m`; `None` off the ends of the polyline.
    pub fn locate(&self, x_m: f64) -> Option<[f64; 2]> {
        let d = x_m - self.start_m;
        let total = *self.cumulative_m.last()?;
        if !(0.0..=total).contains(&d) {
            return None;
        }
        let j = self
            .cumulative_m
            .partition_point(|c| *c <= d)
            .clamp(1, self.points.len() - 1);
        let (c0, c1) = (self.cumulative_m[j - 1], self.cumulative_m[j]);
        let f = if c1 > c0 { (d - c0) / (c1 - c0) } else { 0.0 };
        let (a, b) = (self.points[j - 1], self.points[j]);
        Some([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])])
    }
}

/// What places the night's rows on the map: the fleet's line polylines
/// (track `1` of each line, chainage along the polyline) or a network
/// (every track, `x` = km x 1000).
#[derive(Debug, Clone)]
pub enum Geometry {
    Lines(BTreeMap<String, Polyline>),
    Network(crate::data::network::Network),
}

impl Geometry {
    /// `[lon, lat]` of chainage `x_m` on `track` of `line`, or why it has
    /// none (in words for the night's notes, after "line L[ track T]: ").
    pub fn place(&self, line: &str, track: &str, x_m: f64) -> Result<[f64; 2], String> {
        match self {
            Geometry::Lines(lines) => {
                let p = lines.get(line).filter(|_| track == "1").ok_or("no geometry")?;
                p.locate(x_m).ok_or_else(|| "lies off the geometry".to_string())
            }
            Geometry::Network(net) => {
                let i = net.find(line, track).ok_or("not in the network")?;
                let along = x_m - 1000.0 * net.tracks[i].km_start;
                if !(0.0..=net.length_m(i)).contains(&along) {
                    return Err("lies off the network's track".into());
                }
                Ok(net.position(i, along))
            }
        }
    }

    /// Whether the rows are placed on a network (they then carry km and
    /// lon/lat columns).
    pub fn is_network(&self) -> bool {
        matches!(self, Geometry::Network(_))
    }
}

/// Reads `_lines.json` or `_lines.toml` from the fleet root. `Ok(None)` when
/// neither exists; an error names the file and the fault.
pub fn load_lines(root: &Path) -> Result<Option<BTreeMap<String, Polyline>>, String> {
    let json = root.join("_lines.json");
    let toml_path = root.join("_lines.toml");
    let (path, specs): (&Path, BTreeMap<String, LineSpec>) = if json.is_file() {
        let text = std::fs::read_to_string(&json).map_err(|e| format!("{}: {e}", json.display()))?;
        (
            &json,
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", json.display()))?,
        )
    } else if toml_path.is_file() {
        let text = std::fs::read_to_string(&toml_path).map_err(|e| format!("{}: {e}", toml_path.display()))?;
        (
            &toml_path,
            toml::from_str(&text).map_err(|e| format!("{}: {e}", toml_path.display()))?,
        )
    } else {
        return Ok(None);
    };
    let mut out = BTreeMap::new();
    for (line, spec) in specs {
        let (start, pts) = match spec {
            LineSpec::Plain(p) => (0.0, p),
            LineSpec::WithStart { start_m, coordinates } => (start_m, coordinates),
        };
        let p = Polyline::new(start, pts).map_err(|e| format!("{}: line `{line}`: {e}", path.display()))?;
        out.insert(line, p);
    }
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chainage_maps_along_a_known_polyline() {
        // 0.01 degree along the equator, then 0.01 degree north along a
        // meridian: each leg is R * 0.01 * pi / 180 = 1111.95 m exactly
        let leg = EARTH_RADIUS_M * 0.01_f64.to_radians();
        let p = Polyline::new(0.0, vec![[0.0, 0.0], [0.01, 0.0], [0.01, 0.01]]).unwrap();
        assert!((p.cumulative_m[2] - 2.0 * leg).abs() < 1e-6);
        let a = p.locate(0.5 * leg).unwrap();
        assert!((a[0] - 0.005).abs() < 1e-12 && a[1].abs() < 1e-12, "{a:?}");
        let b = p.locate(1.5 * leg).unwrap();
        assert!((b[0] - 0.01).abs() < 1e-12 && (b[1] - 0.005).abs() < 1e-9, "{b:?}");
        assert!(p.locate(-1.0).is_none());
        assert!(p.locate(2.0 * leg + 1.0).is_none());
        // a line whose chainage starts at 1000 m
        let q = Polyline::new(1000.0, vec![[0.0, 0.0], [0.01, 0.0]]).unwrap();
        assert!((q.locate(1000.0 + 0.25 * leg).unwrap()[0] - 0.0025).abs() < 1e-12);
    }

    #[test]
    fn lines_files_parse_and_faults_are_named() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(load_lines(dir.path()).unwrap(), None);
        std::fs::write(
            dir.path().join("_lines.toml"),
            "l1 = [[10.0, 50.0], [10.01, 50.0]]\n[l2]\nstart_m = 500.0\ncoordinates = [[0.0, 0.0], [0.0, 0.01]]\n",
        )
        .unwrap();
        let lines = load_lines(dir.path()).unwrap().unwrap();
        assert_eq!(lines["l2"].start_m, 500.0);
        assert_eq!(lines["l1"].points.len(), 2);
        std::fs::write(dir.path().join("_lines.json"), "{\"l1\": [[0, 0]]}").unwrap();
        let e = load_lines(dir.path()).unwrap_err();
        assert!(e.contains("_lines.json") && e.contains("l1"), "{e}");
    }
}
