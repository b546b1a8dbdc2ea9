//! The railway network (DESIGN.md, "Network"): a GeoJSON FeatureCollection
//! (RFC 7946, WGS84 lon/lat) with one LineString per track, its properties
//! `line`, `track` and `km_start`. A position on the network is its address
//! (line, track, km); km grows along the vertex order by the geodesic length
//! (Karney 2013, through geo's `Geodesic`), so chainage x = km * 1000 agrees
//! with what a surveyor's kilometre posts say. Tracks connect where an end of
//! one lies within 1 m of another track (a switch, a crossover, or one track
//! continuing another): those contacts are the network's joints, which the
//! positioning uses as the only places where a train may change track.
//!
//! Points are projected onto segments in a local east-north plane around each
//! segment (metres per degree from the WGS84 ellipsoid at the segment's mean
//! latitude): over segments of hundreds of metres its error is far below a
//! centimetre, and it makes `position` the exact inverse of `project`. A grid
//! of 0.005 degree cells indexes the segments so that `project` looks at a
//! handful of them.
//!
//! Layer: data (network file). May import std and crates only; nothing above.

use geo::{Distance, Geodesic, Point};
use serde_json::{json, Value};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Two ends closer than this are one place (DESIGN.md: "within 1 m").
pub const JOIN_TOLERANCE_M: f64 = 1.0;

/// Side of a grid cell, degrees: about 550 m north-south, a few segments each.
const CELL_DEG: f64 = 0.005;

/// WGS84 semi-major axis, m, and flattening (NIMA TR8350.2, 3rd ed., table 3.1).
const WGS84_A: f64 = 6_378_137.0;
const WGS84_F: f64 = 1.0 / 298.257_223_563;

#[derive(Debug, thiserror::Error)]
pub enum NetworkError {
    #[error("cannot read network {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("network {}: not JSON: {source}", path.display())]
    NotJson {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("network {}: not a GeoJSON FeatureCollection: {found}", path.display())]
    NotFeatureCollection { path: PathBuf, found: String },
    #[error("network {}: the FeatureCollection has no features", path.display())]
    Empty { path: PathBuf },
    #[error("network {}: feature {index} is {found}, not a GeoJSON Feature", path.display())]
    NotFeature { path: PathBuf, index: usize, found: String },
    #[error("network {}: {feature}: property `{field}` is missing", path.display())]
    MissingProperty {
        path: PathBuf,
        feature: String,
        field: &'static str,
    },
    #[error("network {}: {feature}: property `{field}` is {value}, not a string", path.display())]
    NotString {
        path: PathBuf,
        feature: String,
        field: &'static str,
        value: String,
    },
    /// A line or track id that cannot name a folder or file of the
    /// recordings and nights made from it.
    #[error("network {}: {feature}: property `{field}` {why}: it names output files", path.display())]
    BadId {
        path: PathBuf,
        feature: String,
        field: &'static str,
        why: crate::data::outputs::BadComponent,
    },
    #[error("network {}: {feature}: property `km_start` is {value}, not a finite number", path.display())]
    BadKmStart {
        path: PathBuf,
        feature: String,
        value: String,
    },
    #[error("network {}: {feature}: geometry is {found}, not a LineString", path.display())]
    NotLineString {
        path: PathBuf,
        feature: String,
        found: String,
    },
    #[error("network {}: {feature}: the LineString has {count} vertices, a track needs at least 2", path.display())]
    TooFewVertices {
        path: PathBuf,
        feature: String,
        count: usize,
    },
    #[error("network {}: {feature}: vertex {vertex} is {value}: {why}", path.display())]
    BadCoordinate {
        path: PathBuf,
        feature: String,
        vertex: usize,
        value: String,
        why: &'static str,
    },
    #[error(
        "network {}: {first} and {second} are the same track, but neither's end lies within 1 m of the other's \
         start (unconnected duplicates)",
        path.display()
    )]
    UnconnectedDuplicates {
        path: PathBuf,
        first: String,
        second: String,
    },
    #[error("network track {index} (line {line} track {track}): {problem}")]
    BadTrack {
        index: usize,
        line: String,
        track: String,
        problem: String,
    },
}

/// One track: its address (line, track, km at the first vertex) and geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct NetTrack {
    pub line: String,
    pub track: String,
    pub km_start: f64,
    /// Vertices, `[lon, lat]` in degrees.
    pub points: Vec<[f64; 2]>,
    /// Geodesic distance of each vertex from the first, m (filled by `Network::from_tracks`).
    pub along_m: Vec<f64>,
}

/// An end of `track` (at `at_m`, 0 or its length) lying within 1 m of `other`
/// at `other_at_m`: a switch when that is inside `other`, a plain connection
/// when it is an end of `other` too (then it is listed once, from the track
/// with the lower index).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Joint {
    pub track: usize,
    pub at_m: f64,
    pub other: usize,
    pub other_at_m: f64,
}

/// A point's nearest place on one track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    pub track: usize,
    /// Along the track from its first vertex, m.
    pub along_m: f64,
    /// Distance from the track, m, positive to the left facing the vertex order.
    pub offset_m: f64,
}

/// The tracks, their joints and a grid index of their segments.
#[derive(Debug, Clone)]
pub struct Network {
    pub tracks: Vec<NetTrack>,
    pub joints: Vec<Joint>,
    segments: Vec<Segment>,
    grid: HashMap<(i64, i64), Vec<u32>>,
}

/// A segment in its local east-north plane, kept so that a projection costs a
/// few multiplications: origin `a` (lon, lat), metres per degree there, the
/// segment vector in metres and its along range on the track.
#[derive(Debug, Clone)]
struct Segment {
    track: usize,
    a: [f64; 2],
    m_per_deg: (f64, f64),
    b: (f64, f64),
    along: (f64, f64),
}

impl Segment {
    fn new(track: usize, t: &NetTrack, k: usize) -> Segment {
        let (a, b) = (t.points[k], t.points[k + 1]);
        let (mx, my) = metres_per_degree(0.5 * (a[1] + b[1]));
        Segment {
            track,
            a,
            m_per_deg: (mx, my),
            b: ((b[0] - a[0]) * mx, (b[1] - a[1]) * my),
            along: (t.along_m[k], t.along_m[k + 1]),
        }
    }

    /// Foot of `p` on the segment in its local plane; the along distance of
    /// the foot is scaled to the segment's geodesic length.
    fn project(&self, p: [f64; 2]) -> Projection {
        let (bx, by) = self.b;
        let (px, py) = (
            (p[0] - self.a[0]) * self.m_per_deg.0,
            (p[1] - self.a[1]) * self.m_per_deg.1,
        );
        let len2 = bx * bx + by * by;
        let r = if len2 > 0.0 {
            ((px * bx + py * by) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (dx, dy) = (px - r * bx, py - r * by);
        let side = if bx * py - by * px >= 0.0 { 1.0 } else { -1.0 };
        Projection {
            track: self.track,
            along_m: self.along.0 + r * (self.along.1 - self.along.0),
            offset_m: side * dx.hypot(dy),
        }
    }
}

/// Metres per degree of longitude and of latitude at `lat_deg` on the WGS84
/// ellipsoid: the prime-vertical radius N cos(lat) and the meridian radius M
/// (Torge & Mueller, "Geodesy", 4th ed., section 4.1.2), times pi/180.
pub fn metres_per_degree(lat_deg: f64) -> (f64, f64) {
    let e2 = WGS84_F * (2.0 - WGS84_F);
    let (s, c) = lat_deg.to_radians().sin_cos();
    let w = (1.0 - e2 * s * s).sqrt();
    let n = WGS84_A / w;
    let m = WGS84_A * (1.0 - e2) / (w * w * w);
    (n * c * std::f64::consts::PI / 180.0, m * std::f64::consts::PI / 180.0)
}

/// Geodesic (Karney) distance between two `[lon, lat]` points, m.
pub fn geodesic_m(a: [f64; 2], b: [f64; 2]) -> f64 {
    Geodesic.distance(Point::new(a[0], a[1]), Point::new(b[0], b[1]))
}

pub fn read_network(path: &Path) -> Result<Network, NetworkError> {
    let text = std::fs::read_to_string(path).map_err(|source| NetworkError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Network::parse(path, &text)
}

/// One Feature as read, before pieces of the same track are joined.
struct Piece {
    label: String,
    line: String,
    track: String,
    km_start: f64,
    points: Vec<[f64; 2]>,
}

impl Network {
    /// Reads a network's GeoJSON text; `path` only names the file in errors.
    pub fn parse(path: &Path, text: &str) -> Result<Network, NetworkError> {
        let root: Value = serde_json::from_str(text).map_err(|source| NetworkError::NotJson {
            path: path.to_path_buf(),
            source,
        })?;
        let features = feature_array(path, &root)?;
        if features.is_empty() {
            return Err(NetworkError::Empty {
                path: path.to_path_buf(),
            });
        }
        let pieces = features
            .iter()
            .enumerate()
            .map(|(index, f)| parse_feature(path, index, f))
            .collect::<Result<Vec<_>, _>>()?;
        let tracks = join_pieces(path, pieces)?;
        Network::from_tracks(tracks)
    }

    /// Checks the tracks, measures them (geodesic length per segment), finds
    /// their joints and indexes their segments. `along_m` as given is ignored.
    pub fn from_tracks(mut tracks: Vec<NetTrack>) -> Result<Network, NetworkError> {
        for (index, t) in tracks.iter_mut().enumerate() {
            check_track(t).map_err(|problem| NetworkError::BadTrack {
                index,
                line: t.line.clone(),
                track: t.track.clone(),
                problem,
            })?;
            t.along_m = cumulative_m(&t.points);
        }
        let mut net = Network {
            tracks,
            joints: Vec::new(),
            segments: Vec::new(),
            grid: HashMap::new(),
        };
        net.index_segments();
        net.joints = net.find_joints();
        Ok(net)
    }

    /// A FeatureCollection that `parse` reads back to the same tracks.
    pub fn to_geojson(&self) -> String {
        let features: Vec<Value> = self
            .tracks
            .iter()
            .map(|t| {
                json!({
                    "type": "Feature",
                    "properties": {"line": t.line, "track": t.track, "km_start": t.km_start},
                    "geometry": {"type": "LineString", "coordinates": t.points},
                })
            })
            .collect();
        json!({"type": "FeatureCollection", "features": features}).to_string()
    }

    pub fn length_m(&self, track: usize) -> f64 {
        self.tracks[track].along_m.last().copied().unwrap_or(0.0)
    }

    /// The track named (line, track).
    pub fn find(&self, line: &str, track: &str) -> Option<usize> {
        self.tracks.iter().position(|t| t.line == line && t.track == track)
    }

    /// lon/lat of the point `along_m` along `track` (clamped to the track).
    pub fn position(&self, track: usize, along_m: f64) -> [f64; 2] {
        let t = &self.tracks[track];
        let (k, r) = segment_at(&t.along_m, along_m);
        let (a, b) = (t.points[k], t.points[k + 1]);
        [a[0] + r * (b[0] - a[0]), a[1] + r * (b[1] - a[1])]
    }

    /// Heading of the track at `along_m`, radians clockwise from north, in the vertex order.
    pub fn heading(&self, track: usize, along_m: f64) -> f64 {
        let t = &self.tracks[track];
        let (k, _) = segment_at(&t.along_m, along_m);
        let (a, b) = (t.points[k], t.points[k + 1]);
        let (mx, my) = metres_per_degree(0.5 * (a[1] + b[1]));
        ((b[0] - a[0]) * mx)
            .atan2((b[1] - a[1]) * my)
            .rem_euclid(std::f64::consts::TAU)
    }

    /// Every track passing within `radius_m` of (lon, lat): its nearest point,
    /// nearest track first.
    pub fn project(&self, lon: f64, lat: f64, radius_m: f64) -> Vec<Projection> {
        let mut best: Vec<Projection> = Vec::new();
        if !(lon.is_finite() && lat.is_finite() && radius_m >= 0.0) {
            return best;
        }
        let (mx, my) = metres_per_degree(lat);
        let (dlon, dlat) = (radius_m / mx.max(1.0), radius_m / my);
        for cx in cell(lon - dlon)..=cell(lon + dlon) {
            for cy in cell(lat - dlat)..=cell(lat + dlat) {
                for &seg in self.grid.get(&(cx, cy)).map(Vec::as_slice).unwrap_or(&[]) {
                    let p = self.segments[seg as usize].project([lon, lat]);
                    if p.offset_m.abs() <= radius_m {
                        keep_nearest(&mut best, p);
                    }
                }
            }
        }
        best.sort_by(|a, b| a.offset_m.abs().total_cmp(&b.offset_m.abs()));
        best
    }

    /// The nearest point of the whole network, however far (every segment is
    /// looked at: for error messages, not for the hot path).
    pub fn nearest(&self, lon: f64, lat: f64) -> Option<Projection> {
        self.segments
            .iter()
            .map(|seg| seg.project([lon, lat]))
            .min_by(|a, b| a.offset_m.abs().total_cmp(&b.offset_m.abs()))
    }

    fn index_segments(&mut self) {
        let mut grid: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        let mut segments = Vec::new();
        for (i, t) in self.tracks.iter().enumerate() {
            for (k, w) in t.points.windows(2).enumerate() {
                let (lo, hi) = (w[0][0].min(w[1][0]), w[0][0].max(w[1][0]));
                let (la, ha) = (w[0][1].min(w[1][1]), w[0][1].max(w[1][1]));
                for cx in cell(lo)..=cell(hi) {
                    for cy in cell(la)..=cell(ha) {
                        grid.entry((cx, cy)).or_default().push(segments.len() as u32);
                    }
                }
                segments.push(Segment::new(i, t, k));
            }
        }
        self.segments = segments;
        self.grid = grid;
    }

    /// Each track end within 1 m of another track, listed once per contact.
    fn find_joints(&self) -> Vec<Joint> {
        let mut joints: Vec<Joint> = Vec::new();
        for (i, t) in self.tracks.iter().enumerate() {
            for (at_m, end) in [(0.0, t.points[0]), (self.length_m(i), t.points[t.points.len() - 1])] {
                for p in self.project(end[0], end[1], JOIN_TOLERANCE_M) {
                    let seen = joints
                        .iter()
                        .any(|j| j.track == p.track && j.other == i && (j.other_at_m - at_m).abs() <= JOIN_TOLERANCE_M);
                    if p.track != i && !seen {
                        joints.push(Joint {
                            track: i,
                            at_m,
                            other: p.track,
                            other_at_m: p.along_m,
                        });
                    }
                }
            }
        }
        joints
    }
}

fn cell(deg: f64) -> i64 {
    (deg / CELL_DEG).floor() as i64
}

/// Keeps, per track, the projection nearest the point.
fn keep_nearest(best: &mut Vec<Projection>, p: Projection) {
    match best.iter_mut().find(|b| b.track == p.track) {
        Some(b) if p.offset_m.abs() < b.offset_m.abs() => *b = p,
        Some(_) => {}
        None => best.push(p),
    }
}

/// The segment holding `along` (clamped to the track) and the fraction of it.
fn segment_at(along_m: &[f64], along: f64) -> (usize, f64) {
    let last = along_m.len() - 2;
    let a = along.clamp(0.0, along_m[last + 1]);
    let k = along_m.partition_point(|&v| v <= a).saturating_sub(1).min(last);
    let len = along_m[k + 1] - along_m[k];
    (
        k,
        if len > 0.0 {
            ((a - along_m[k]) / len).clamp(0.0, 1.0)
        } else {
            0.0
        },
    )
}

fn cumulative_m(points: &[[f64; 2]]) -> Vec<f64> {
    let mut along = Vec::with_capacity(points.len());
    let mut sum = 0.0;
    along.push(0.0);
    for w in points.windows(2) {
        sum += geodesic_m(w[0], w[1]);
        along.push(sum);
    }
    along
}

/// Why a vertex cannot be a WGS84 position, if it cannot.
fn vertex_fault(p: [f64; 2]) -> Option<&'static str> {
    if !(p[0].is_finite() && p[1].is_finite()) {
        Some("not finite")
    } else if !(-180.0..=180.0).contains(&p[0]) {
        Some("longitude outside [-180, 180]")
    } else if !(-90.0..=90.0).contains(&p[1]) {
        Some("latitude outside [-90, 90]")
    } else {
        None
    }
}

fn check_track(t: &NetTrack) -> Result<(), String> {
    if t.points.len() < 2 {
        return Err(format!("{} vertices, a track needs at least 2", t.points.len()));
    }
    if !t.km_start.is_finite() {
        return Err(format!("km_start is {}, not finite", t.km_start));
    }
    match t
        .points
        .iter()
        .enumerate()
        .find_map(|(k, &p)| vertex_fault(p).map(|why| (k, p, why)))
    {
        Some((k, p, why)) => Err(format!("vertex {k} is [{}, {}]: {why}", p[0], p[1])),
        None => Ok(()),
    }
}

fn feature_array<'a>(path: &Path, root: &'a Value) -> Result<&'a [Value], NetworkError> {
    let not = |found: String| NetworkError::NotFeatureCollection {
        path: path.to_path_buf(),
        found,
    };
    match root.get("type").and_then(Value::as_str) {
        Some("FeatureCollection") => {}
        Some(other) => return Err(not(format!("its type is \"{other}\""))),
        None => return Err(not("it has no `type`".into())),
    }
    match root.get("features") {
        Some(Value::Array(a)) => Ok(a),
        Some(other) => Err(not(format!("`features` is {}, not an array", brief(other)))),
        None => Err(not("it has no `features`".into())),
    }
}

/// A JSON value shortened for a one-line message.
fn brief(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 40 {
        format!("{}...", s.chars().take(40).collect::<String>())
    } else {
        s
    }
}

fn parse_feature(path: &Path, index: usize, f: &Value) -> Result<Piece, NetworkError> {
    let p = path.to_path_buf();
    if f.get("type").and_then(Value::as_str) != Some("Feature") {
        return Err(NetworkError::NotFeature {
            path: p,
            index,
            found: brief(f),
        });
    }
    let props = f.get("properties").unwrap_or(&Value::Null);
    let line = string_property(path, &format!("feature {index}"), props, "line")?;
    let track = string_property(path, &format!("feature {index} (line {line})"), props, "track")?;
    let label = format!("feature {index} (line {line} track {track})");
    let km_start = match props.get("km_start") {
        None | Some(Value::Null) => {
            return Err(NetworkError::MissingProperty {
                path: p,
                feature: label,
                field: "km_start",
            });
        }
        Some(v) => v
            .as_f64()
            .filter(|k| k.is_finite())
            .ok_or_else(|| NetworkError::BadKmStart {
                path: p.clone(),
                feature: label.clone(),
                value: brief(v),
            })?,
    };
    let points = line_string(path, &label, f.get("geometry").unwrap_or(&Value::Null))?;
    Ok(Piece {
        label,
        line,
        track,
        km_start,
        points,
    })
}

fn string_property(path: &Path, feature: &str, props: &Value, field: &'static str) -> Result<String, NetworkError> {
    match props.get(field) {
        None | Some(Value::Null) => Err(NetworkError::MissingProperty {
            path: path.to_path_buf(),
            feature: feature.into(),
            field,
        }),
        Some(Value::String(s)) => match crate::data::outputs::check_component(s) {
            Ok(()) => Ok(s.clone()),
            Err(why) => Err(NetworkError::BadId {
                path: path.to_path_buf(),
                feature: feature.into(),
                field,
                why,
            }),
        },
        Some(v) => Err(NetworkError::NotString {
            path: path.to_path_buf(),
            feature: feature.into(),
            field,
            value: brief(v),
        }),
    }
}

fn line_string(path: &Path, label: &str, geometry: &Value) -> Result<Vec<[f64; 2]>, NetworkError> {
    let p = || path.to_path_buf();
    let kind = geometry.get("type").and_then(Value::as_str);
    let coords = match (kind, geometry.get("coordinates")) {
        (Some("LineString"), Some(Value::Array(c))) => c,
        (Some("LineString"), _) => {
            return Err(NetworkError::NotLineString {
                path: p(),
                feature: label.into(),
                found: "a LineString without coordinates".into(),
            });
        }
        (Some(other), _) => {
            return Err(NetworkError::NotLineString {
                path: p(),
                feature: label.into(),
                found: format!("a {other}"),
            });
        }
        (None, _) => {
            return Err(NetworkError::NotLineString {
                path: p(),
                feature: label.into(),
                found: brief(geometry),
            });
        }
    };
    if coords.len() < 2 {
        return Err(NetworkError::TooFewVertices {
            path: p(),
            feature: label.into(),
            count: coords.len(),
        });
    }
    let vertex = |(k, c): (usize, &Value)| {
        let bad = |why| NetworkError::BadCoordinate {
            path: p(),
            feature: label.into(),
            vertex: k,
            value: brief(c),
            why,
        };
        let pos = c
            .as_array()
            .filter(|a| a.len() >= 2)
            .ok_or_else(|| bad("not a position [lon, lat]"))?;
        let (lon, lat) = (pos[0].as_f64(), pos[1].as_f64());
        let pt = [
            lon.ok_or_else(|| bad("not a number"))?,
            lat.ok_or_else(|| bad("not a number"))?,
        ];
        match vertex_fault(pt) {
            Some(why) => Err(bad(why)),
            None => Ok(pt),
        }
    };
    coords.iter().enumerate().map(vertex).collect()
}

/// Joins the Features of one (line, track) into one track, piece after piece
/// where an end lies within 1 m of the next one's start (GIS exports split a
/// track at km posts); the km goes on from the first piece's `km_start`.
fn join_pieces(path: &Path, pieces: Vec<Piece>) -> Result<Vec<NetTrack>, NetworkError> {
    let mut groups: Vec<Vec<Piece>> = Vec::new();
    for piece in pieces {
        match groups
            .iter_mut()
            .find(|g| g[0].line == piece.line && g[0].track == piece.track)
        {
            Some(g) => g.push(piece),
            None => groups.push(vec![piece]),
        }
    }
    groups.into_iter().map(|g| chain(path, g)).collect()
}

fn chain(path: &Path, mut rest: Vec<Piece>) -> Result<NetTrack, NetworkError> {
    let mut head = rest.remove(0);
    while !rest.is_empty() {
        let end = head.points[head.points.len() - 1];
        let start = head.points[0];
        if let Some(k) = rest
            .iter()
            .position(|q| geodesic_m(end, q.points[0]) <= JOIN_TOLERANCE_M)
        {
            let next = rest.remove(k);
            head.points.extend_from_slice(&next.points[1..]);
        } else if let Some(k) = rest
            .iter()
            .position(|q| geodesic_m(q.points[q.points.len() - 1], start) <= JOIN_TOLERANCE_M)
        {
            let mut before = rest.remove(k);
            before.points.extend_from_slice(&head.points[1..]);
            head = Piece {
                points: before.points,
                km_start: before.km_start,
                label: before.label,
                ..head
            };
        } else {
            return Err(NetworkError::UnconnectedDuplicates {
                path: path.to_path_buf(),
                first: head.label,
                second: rest.swap_remove(0).label,
            });
        }
    }
    Ok(NetTrack {
        line: head.line,
        track: head.track,
        km_start: head.km_start,
        points: head.points,
        along_m: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const ORIGIN: [f64; 2] = [11.0, 48.0];

    /// `[lon, lat]` of points given in metres east and north of ORIGIN.
    fn local(pts: &[(f64, f64)]) -> Vec<[f64; 2]> {
        let (mx, my) = metres_per_degree(ORIGIN[1]);
        pts.iter()
            .map(|&(e, n)| [ORIGIN[0] + e / mx, ORIGIN[1] + n / my])
            .collect()
    }

    fn track(line: &str, name: &str, km: f64, pts: &[(f64, f64)]) -> NetTrack {
        NetTrack {
            line: line.into(),
            track: name.into(),
            km_start: km,
            points: local(pts),
            along_m: Vec::new(),
        }
    }

    /// Two tracks 4 m apart running east, a crossover from 1 to 2 and a
    /// siding leaving track 2 to the south and coming back.
    fn small() -> Network {
        Network::from_tracks(vec![
            track("L", "1", 10.0, &[(0.0, 0.0), (500.0, 0.0), (1000.0, 0.0)]),
            track("L", "2", 10.0, &[(0.0, -4.0), (1000.0, -4.0)]),
            track("L", "X", 0.0, &[(200.0, 0.0), (260.0, -4.0)]),
            track(
                "L",
                "S",
                0.0,
                &[(600.0, -4.0), (650.0, -9.0), (850.0, -9.0), (900.0, -4.0)],
            ),
        ])
        .expect("valid network")
    }

    fn parse_err(text: &str) -> NetworkError {
        Network::parse(Path::new("net.geojson"), text).expect_err("bad input must fail")
    }

    fn collection(features: &[String]) -> String {
        format!(
            r#"{{"type": "FeatureCollection", "features": [{}]}}"#,
            features.join(",")
        )
    }

    fn feature(props: &str, geometry: &str) -> String {
        format!(r#"{{"type": "Feature", "properties": {{{props}}}, "geometry": {geometry}}}"#)
    }

    const GOOD_PROPS: &str = r#""line": "L", "track": "1", "km_start": 3.5"#;
    const GOOD_GEOM: &str = r#"{"type": "LineString", "coordinates": [[11.0, 48.0], [11.01, 48.0]]}"#;

    #[test]
    fn km_grows_by_the_geodesic_length() {
        let (a, b) = ([11.0, 48.0], [11.02, 48.013]);
        let net = Network::from_tracks(vec![NetTrack {
            line: "L".into(),
            track: "1".into(),
            km_start: 0.0,
            points: vec![a, b],
            along_m: Vec::new(),
        }])
        .expect("valid");
        let truth = Geodesic.distance(Point::new(a[0], a[1]), Point::new(b[0], b[1]));
        assert!((net.length_m(0) - truth).abs() < 1e-9, "{} vs {truth}", net.length_m(0));
        // The local plane agrees with the ellipsoid to well under a millimetre per 100 m here.
        let (mx, my) = metres_per_degree(48.0065);
        let plane = ((b[0] - a[0]) * mx).hypot((b[1] - a[1]) * my);
        assert!((plane - truth).abs() < 0.02, "plane {plane} vs geodesic {truth}");
    }

    #[test]
    fn joints_are_the_switches_and_crossover_ends() {
        let net = small();
        let mut got: Vec<(usize, usize, f64, f64)> = net
            .joints
            .iter()
            .map(|j| (j.track, j.other, j.at_m, j.other_at_m))
            .collect();
        got.sort_by(|a, b| (a.0, a.1).cmp(&(b.0, b.1)).then(a.2.total_cmp(&b.2)));
        let want = [
            (2, 0, 0.0, 200.0),
            (2, 1, net.length_m(2), 260.0),
            (3, 1, 0.0, 600.0),
            (3, 1, net.length_m(3), 900.0),
        ];
        assert_eq!(got.len(), want.len(), "{got:?}");
        for (g, w) in got.iter().zip(want) {
            assert_eq!((g.0, g.1), (w.0, w.1), "{got:?}");
            assert!((g.2 - w.2).abs() < 1e-6 && (g.3 - w.3).abs() < 0.01, "{g:?} vs {w:?}");
        }
    }

    #[test]
    fn project_inverts_position_and_signs_the_offset() {
        let net = small();
        for along in [0.0, 123.4, 499.9, 500.0, 777.7, 1000.0] {
            let p = net.position(0, along);
            let hits = net.project(p[0], p[1], 2.0);
            assert_eq!(hits[0].track, 0);
            assert!(
                (hits[0].along_m - along).abs() < 1e-6 && hits[0].offset_m.abs() < 1e-6,
                "{hits:?}"
            );
        }
        // 1.5 m north of track 1 (which runs east): left of it, 5.5 m left of track 2.
        let q = local(&[(300.0, 1.5)])[0];
        let hits = net.project(q[0], q[1], 10.0);
        assert_eq!(hits.iter().map(|h| h.track).collect::<Vec<_>>(), vec![0, 1]);
        assert!(
            (hits[0].offset_m - 1.5).abs() < 1e-3 && (hits[1].offset_m - 5.5).abs() < 1e-3,
            "{hits:?}"
        );
        assert!((hits[0].along_m - 300.0).abs() < 0.01);
        assert!((net.heading(0, 300.0) - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        assert!((net.heading(2, 10.0) - (std::f64::consts::FRAC_PI_2 + (4.0f64 / 60.0).atan())).abs() < 1e-6);
        assert!(net.project(q[0], q[1], 1.0).is_empty());
    }

    #[test]
    fn grid_index_finds_what_a_full_search_finds_and_is_fast() {
        // About 3000 segments: 30 parallel tracks of 100 segments of 100 m, 5 m apart.
        let tracks: Vec<NetTrack> = (0..30)
            .map(|i| {
                let pts: Vec<(f64, f64)> = (0..=100)
                    .map(|k| (k as f64 * 100.0, i as f64 * 5.0 + (k as f64 * 0.3).sin() * 20.0))
                    .collect();
                track("G", &i.to_string(), 0.0, &pts)
            })
            .collect();
        let net = Network::from_tracks(tracks).expect("valid");
        const QUERIES: usize = if cfg!(debug_assertions) { 20_000 } else { 100_000 };
        let mut state = 7u64;
        let mut uniform = || {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let queries: Vec<[f64; 2]> = (0..QUERIES)
            .map(|_| local(&[(uniform() * 10_000.0, uniform() * 200.0 - 30.0)])[0])
            .collect();
        for q in queries.iter().take(200) {
            let fast = net.project(q[0], q[1], 50.0);
            let full = net.nearest(q[0], q[1]).expect("non-empty network");
            if full.offset_m.abs() <= 50.0 {
                assert_eq!(fast[0].track, full.track);
                assert!((fast[0].offset_m - full.offset_m).abs() < 1e-9);
            } else {
                assert!(fast.is_empty());
            }
        }
        let start = std::time::Instant::now();
        let hits: usize = queries.iter().map(|q| net.project(q[0], q[1], 50.0).len()).sum();
        let secs = start.elapsed().as_secs_f64();
        eprintln!(
            "{QUERIES} projections on {} tracks: {secs:.3} s, {hits} hits",
            net.tracks.len()
        );
        assert!(hits > QUERIES);
        // A debug build on a shared machine; a release build is about ten times faster.
        assert!(secs < 5.0, "{secs} s");
    }

    #[test]
    fn geojson_round_trip_keeps_tracks_and_joints() {
        let net = small();
        let back = Network::parse(Path::new("rt.geojson"), &net.to_geojson()).expect("reads back");
        assert_eq!(back.tracks.len(), net.tracks.len());
        for (a, b) in net.tracks.iter().zip(&back.tracks) {
            assert_eq!((&a.line, &a.track, a.km_start), (&b.line, &b.track, b.km_start));
            assert_eq!(a.points, b.points);
            assert_eq!(a.along_m, b.along_m);
        }
        assert_eq!(net.joints, back.joints);
        assert_eq!(back.find("L", "S"), Some(3));
        assert_eq!(back.find("L", "9"), None);
    }

    #[test]
    fn pieces_of_one_track_are_joined_in_either_order() {
        let first = r#"{"type": "LineString", "coordinates": [[11.0, 48.0], [11.01, 48.0]]}"#;
        let second = r#"{"type": "LineString", "coordinates": [[11.0100001, 48.0], [11.02, 48.0]]}"#;
        let whole = Network::parse(
            Path::new("w"),
            &collection(&[feature(
                r#""line": "L", "track": "1", "km_start": 2.0"#,
                r#"{"type": "LineString", "coordinates": [[11.0, 48.0], [11.01, 48.0], [11.02, 48.0]]}"#,
            )]),
        )
        .expect("valid");
        for order in [[first, second], [second, first]] {
            let km = |g: &str| if g == first { 2.0 } else { 9.9 };
            let feats: Vec<String> = order
                .iter()
                .map(|g| feature(&format!(r#""line": "L", "track": "1", "km_start": {}"#, km(g)), g))
                .collect();
            let net = Network::parse(Path::new("p"), &collection(&feats)).expect("joins");
            assert_eq!(net.tracks.len(), 1);
            assert_eq!(net.tracks[0].km_start, 2.0);
            assert_eq!(net.tracks[0].points.len(), 3);
            assert!((net.length_m(0) - whole.length_m(0)).abs() < 0.01);
        }
        let far = r#"{"type": "LineString", "coordinates": [[11.03, 48.0], [11.04, 48.0]]}"#;
        let err = parse_err(&collection(&[feature(GOOD_PROPS, first), feature(GOOD_PROPS, far)]));
        assert!(matches!(err, NetworkError::UnconnectedDuplicates { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains("feature 0 (line L track 1)") && msg.contains("feature 1 (line L track 1)"),
            "{msg}"
        );
    }

    #[test]
    fn each_bad_input_names_the_file_and_feature() {
        use NetworkError as E;
        let one =
            |props: &str, geom: &str| parse_err(&collection(&[feature(GOOD_PROPS, GOOD_GEOM), feature(props, geom)]));
        let cases: Vec<(NetworkError, &str)> = vec![
            (parse_err("{not json"), "not JSON"),
            (parse_err(r#"{"type": "Feature"}"#), "\"Feature\""),
            (
                parse_err(r#"{"type": "FeatureCollection", "features": 3}"#),
                "not an array",
            ),
            (parse_err(&collection(&[])), "no features"),
            (parse_err(&collection(&["7".into()])), "feature 0 is 7"),
            (
                one(GOOD_PROPS, r#"{"type": "Point", "coordinates": [11.0, 48.0]}"#),
                "a Point, not a LineString",
            ),
            (
                one(GOOD_PROPS, r#"{"type": "LineString", "coordinates": [[11.0, 48.0]]}"#),
                "1 vertices",
            ),
            (
                one(
                    GOOD_PROPS,
                    r#"{"type": "LineString", "coordinates": [[11.0, 48.0], [191.0, 48.0]]}"#,
                ),
                "vertex 1 is [191.0,48.0]: longitude",
            ),
            (
                one(
                    GOOD_PROPS,
                    r#"{"type": "LineString", "coordinates": [[11.0, 95.0], [11.0, 48.0]]}"#,
                ),
                "vertex 0 is [11.0,95.0]: latitude",
            ),
            (
                one(
                    GOOD_PROPS,
                    r#"{"type": "LineString", "coordinates": [[11.0, 48.0], ["x", 48.0]]}"#,
                ),
                "not a number",
            ),
            (
                one(r#""track": "1", "km_start": 1"#, GOOD_GEOM),
                "feature 1: property `line` is missing",
            ),
            (
                one(r#""line": 5, "track": "1", "km_start": 1"#, GOOD_GEOM),
                "`line` is 5, not a string",
            ),
            (
                one(r#""line": "M", "km_start": 1"#, GOOD_GEOM),
                "feature 1 (line M): property `track` is missing",
            ),
            (
                one(r#""line": "M", "track": 2, "km_start": 1"#, GOOD_GEOM),
                "`track` is 2, not a string",
            ),
            (
                one(r#""line": "M", "track": "2""#, GOOD_GEOM),
                "(line M track 2): property `km_start` is missing",
            ),
            (
                one(r#""line": "M", "track": "2", "km_start": "3""#, GOOD_GEOM),
                "`km_start` is \"3\", not a finite number",
            ),
            (
                one(r#""line": "../M", "track": "1", "km_start": 1"#, GOOD_GEOM),
                "property `line` `../M` may not start with a dot: it names output files",
            ),
            (
                one(r#""line": "M", "track": "a/b", "km_start": 1"#, GOOD_GEOM),
                "property `track` `a/b` holds '/'",
            ),
        ];
        for (err, want) in &cases {
            let msg = err.to_string();
            assert!(msg.contains(want), "{msg:?} lacks {want:?}");
            assert!(msg.contains("net.geojson"), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
        }
        assert!(matches!(cases[5].0, E::NotLineString { .. }));
        assert!(matches!(cases[6].0, E::TooFewVertices { count: 1, .. }));
        assert!(matches!(cases[7].0, E::BadCoordinate { vertex: 1, .. }));
        assert!(matches!(cases[14].0, E::MissingProperty { field: "km_start", .. }));
        assert!(matches!(cases[16].0, E::BadId { field: "line", .. }));
        let nan = Network::from_tracks(vec![NetTrack {
            points: vec![[11.0, 48.0], [f64::NAN, 48.0]],
            ..track("L", "1", 0.0, &[])
        }]);
        assert!(matches!(nan, Err(E::BadTrack { index: 0, .. })), "{nan:?}");
        let io = read_network(Path::new("/nonexistent/net.geojson")).expect_err("missing file");
        assert!(matches!(io, E::Io { .. }) && io.to_string().contains("/nonexistent/net.geojson"));
    }
}
