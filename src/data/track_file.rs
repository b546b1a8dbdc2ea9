//! Track files (DESIGN.md, "Files"): `x` on a uniform grid and the four rail
//! positions in mm.

use super::plausible::{self, check_column};
use super::table::{check_uniform, write_table, Column, Table};
use super::{DataError, Track};
use std::path::Path;

pub const TRACK_COLUMNS: [&str; 4] = ["lat_left", "lat_right", "vert_left", "vert_right"];
/// The track's shape (`track::shape`), optional: 1/m positive left, and mm.
pub const SHAPE_COLUMNS: [&str; 2] = ["curvature", "cant_mm"];

pub fn write_track(path: &Path, track: &Track) -> Result<(), DataError> {
    let x: Vec<f64> = (0..track.len()).map(|i| track.x(i)).collect();
    let mut meta = track.meta.clone();
    meta.insert("fleetgeom.kind".into(), "track".into());
    meta.insert("fleetgeom.schema".into(), "1".into());
    let mut cols = vec![
        Column::new("x", &x),
        Column::new("lat_left", &track.lat_left),
        Column::new("lat_right", &track.lat_right),
        Column::new("vert_left", &track.vert_left),
        Column::new("vert_right", &track.vert_right),
    ];
    // a straight, level track is written as before the shape was told
    if !track.is_straight() {
        cols.push(Column::new("curvature", &track.curvature));
        cols.push(Column::new("cant_mm", &track.cant_mm));
    }
    write_table(path, &cols, &meta)
}

pub fn read_track(path: &Path) -> Result<Track, DataError> {
    let mut wanted = vec!["x"];
    wanted.extend(TRACK_COLUMNS);
    wanted.extend(SHAPE_COLUMNS);
    let mut t = Table::read(path, Some(&wanted), &SHAPE_COLUMNS)?;
    t.expect_kind("track")?;
    if t.rows < 2 {
        return Err(DataError::Empty {
            path: path.to_path_buf(),
        });
    }
    let x = t.take("x")?;
    check_column(path, "x", &x, plausible::CHAINAGE)?;
    let dx = check_uniform(path, "x", &x, 1e-6)?;
    let mut ch = Vec::with_capacity(4);
    for name in TRACK_COLUMNS {
        let v = t.take(name)?;
        check_column(path, name, &v, plausible::IRREGULARITY)?;
        ch.push(v);
    }
    // older files, and straight level tracks, have neither shape column
    let mut shape = Vec::with_capacity(2);
    for (name, range) in SHAPE_COLUMNS.into_iter().zip([plausible::CURVATURE, plausible::CANT]) {
        let v = if t.has(name) { t.take(name)? } else { Vec::new() };
        check_column(path, name, &v, range)?;
        shape.push(v);
    }
    // the two come together: one alone is a file cut short
    if shape[0].is_empty() != shape[1].is_empty() {
        let missing = if shape[0].is_empty() {
            SHAPE_COLUMNS[0]
        } else {
            SHAPE_COLUMNS[1]
        };
        return Err(DataError::MissingColumn {
            path: path.to_path_buf(),
            column: missing.into(),
        });
    }
    let cant_mm = shape.pop().unwrap_or_default();
    let curvature = shape.pop().unwrap_or_default();
    let mut meta = t.meta.clone();
    meta.retain(|k, _| !k.starts_with("fleetgeom.") && k != "ARROW:schema");
    let mut ch = ch.into_iter();
    Ok(Track {
        x0: x[0],
        dx,
        lat_left: ch.next().unwrap_or_default(),
        lat_right: ch.next().unwrap_or_default(),
        vert_left: ch.next().unwrap_or_default(),
        vert_right: ch.next().unwrap_or_default(),
        curvature,
        cant_mm,
        meta,
    })
}
