//! The nightly job's peak memory, estimated from its recordings' Parquet
//! footers before any is read (`data::footprint`), so that a night over the
//! memory limit is refused with one line instead of aborting half-way.
//!
//! The job holds one line at a time while it places it (the recordings of
//! one chunk of `batch_runs` runs with their estimates, every run's blended
//! estimate, and the runs' profiles on the grid) and, beside it, the line
//! before while that one is graded (its profiles and fused profile). The
//! figures per row and per grid point are measured peaks of the job (see
//! `tests/nightly_memory.rs`), rounded up.
//!
//! Layer: workflows (nightly). May import identification and the data
//! layer; nothing above.

use super::NightlyParams;
use crate::data::footprint::{read_shape, FileShape, MemoryNeed};
use crate::data::FleetEntry;
use crate::ident::limits::estimate_bytes;
use std::collections::BTreeMap;

/// Bytes per recording row held while the run's chunk is estimated, beyond
/// its columns and the models' estimates (`ident::limits::estimate_bytes`):
/// the fault masks and the blend.
const BLEND_BYTES_PER_ROW: f64 = 64.0;
/// Bytes per recording row of a run's blended estimate (positions and the
/// three channels), held until its line is placed.
const RESULT_BYTES_PER_ROW: f64 = 32.0;
/// Bytes per grid point of each run's profile while its line is placed
/// and graded: the profile, its D1 band and the resampling plan.
const PROFILE_BYTES_PER_POINT: f64 = 80.0;
/// Bytes per grid point of the line: the fused profile, its bands and the
/// graded track.
const LINE_BYTES_PER_POINT: f64 = 160.0;

/// What one line costs: while placed, and while graded.
struct LineCost {
    placing: f64,
    grading: f64,
}

/// The peak memory of the nights of `by_date` with `p`, from the footers
/// of their recordings, on the machine that runs the reduce (alignment,
/// fusion, grading); with `map_here` the map (read, estimate, blend) runs
/// there too, otherwise on a cluster, whose results arrive as batches that
/// are decoded into the runs. A file whose footer cannot be read is left
/// out (the job lists it as skipped when it fails to read it).
pub fn night_need(by_date: &BTreeMap<String, Vec<FleetEntry>>, p: &NightlyParams, map_here: bool) -> MemoryNeed {
    let mut need = MemoryNeed::default();
    for entries in by_date.values() {
        let mut by_line: BTreeMap<&str, Vec<FileShape>> = BTreeMap::new();
        for e in entries {
            if let Ok(s) = read_shape(&e.path) {
                by_line.entry(e.line.as_str()).or_default().push(s);
            }
        }
        let mut before = 0.0;
        for shapes in by_line.values() {
            let cost = line_cost(shapes, p, map_here, &mut need);
            need.held(cost.placing + before);
            before = cost.grading;
        }
    }
    need
}

/// One line's cost, each of its files added to `need` with its own.
fn line_cost(shapes: &[FileShape], p: &NightlyParams, map_here: bool, need: &mut MemoryNeed) -> LineCost {
    let rows = |s: &FileShape| s.rows as f64;
    // here a file is read and estimated; from a cluster its results arrive
    // as batches of the run's samples, held while they are decoded
    let estimating = |s: &FileShape| {
        if map_here {
            estimate_bytes(s) + BLEND_BYTES_PER_ROW * rows(s)
        } else {
            RESULT_BYTES_PER_ROW * rows(s)
        }
    };
    let results: f64 = shapes.iter().map(|s| RESULT_BYTES_PER_ROW * rows(s)).sum();
    // here the line is estimated in chunks; a cluster's whole line arrives at once
    let chunk = if map_here {
        shapes
            .chunks(p.batch_runs.max(1))
            .map(|c| c.iter().map(estimating).sum::<f64>())
            .fold(0.0, f64::max)
    } else {
        results
    };
    let profiles: f64 = shapes
        .iter()
        .map(|s| PROFILE_BYTES_PER_POINT * s.grid_points(p.dx_m))
        .sum();
    let (lo, hi) = shapes
        .iter()
        .filter_map(|s| s.chainage)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (l, h)| {
            (a.min(l), b.max(h))
        });
    // without statistics, the longest run's reach stands for the line's
    let line_points = if lo <= hi {
        (hi - lo) / p.dx_m + 1.0
    } else {
        shapes.iter().map(|s| s.grid_points(p.dx_m)).fold(0.0, f64::max)
    };
    let grading = profiles + LINE_BYTES_PER_POINT * line_points;
    for s in shapes {
        let own = estimating(s) + PROFILE_BYTES_PER_POINT * s.grid_points(p.dx_m);
        need.add(s, own + LINE_BYTES_PER_POINT * s.grid_points(p.dx_m));
    }
    LineCost {
        placing: chunk + results + grading,
        grading,
    }
}
