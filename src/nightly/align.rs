//! Positioning alignment of a line's runs to each other: each run's
//! linear correction (`chainage::Correction`) is found against the others'
//! fused profile and kept centred over the fleet.
//!
//! Layer: workflows (nightly). May import the analysis layer and the data
//! types; nothing above.

use super::chainage::{align, d1_profile, regrid, to_grid, Correction, GridProfile, Search};
use super::fusion::{run_sigmas, Sums};
use super::{NightlyParams, RunResult};
use rayon::prelude::*;

/// Positioning corrections of every run of a line and their profiles on the
/// grid. First each run is aligned to the run covering most of the line;
/// then, `iterations` times, each run is aligned to the weighted mean of the
/// others, a run the first round placed searched near where it is
/// (`chainage::Search::Near`: its windows' lags are small by then, and the
/// whole range's coarse search was most of a round's time). Corrections are kept centred (mean offset and scale zero): the
/// fleet's positioning is taken as right on average.
///
/// Each run's D1 profile is band-passed once, on the uncorrected grid; a
/// round moves it with the run's correction (`chainage::regrid`), and the
/// others' reference is the weighted mean of their moved D1 profiles (the
/// band-pass is linear, so this is the D1 of their weighted mean wherever
/// the same runs cover a stretch), weighted by the fusion's sigmas of the
/// runs as placed by the first round.
pub(super) fn align_runs(runs: &[&RunResult], p: &NightlyParams, pivot: f64) -> (Vec<Correction>, Vec<GridProfile>) {
    let dx = p.dx_m;
    let grid = |corr: &[Correction]| -> Vec<GridProfile> {
        runs.par_iter()
            .zip(corr)
            .map(|(r, c)| to_grid(&r.pos, &r.values, c, dx, p.max_gap_m))
            .collect()
    };
    let mut corr = vec![Correction::none(pivot); runs.len()];
    if runs.len() < 2 {
        return (corr.clone(), grid(&corr));
    }
    // each run's D1 profile and coverage, its full profile dropped as soon
    // as they are taken (the rounds need D1 only; the full profiles are
    // made again once the corrections are final)
    let coverage = |g: &GridProfile| g.values[0].iter().filter(|v| v.is_finite()).count();
    let (covered, d1): (Vec<usize>, Vec<GridProfile>) = runs
        .par_iter()
        .zip(&corr)
        .map(|(r, c)| {
            let g = to_grid(&r.pos, &r.values, c, dx, p.max_gap_m);
            (coverage(&g), d1_profile(&g, dx))
        })
        .unzip();
    let anchor = (0..runs.len())
        .max_by_key(|&i| (covered[i], std::cmp::Reverse(i)))
        .unwrap_or(0);
    let steps: Vec<Option<(f64, f64)>> = (0..runs.len())
        .into_par_iter()
        .map(|i| {
            if i == anchor {
                Some((0.0, 0.0))
            } else {
                align(&d1[i], &d1[anchor], dx, pivot, &p.align, Search::Whole)
            }
        })
        .collect();
    apply_steps(&mut corr, &steps, p.align.search_m);
    // a run the first round placed is searched near where it is from then on
    let search: Vec<Search> = steps
        .iter()
        .map(|s| if s.is_some() { Search::Near } else { Search::Whole })
        .collect();
    // each run's weight: its sigma once it is roughly in place (the sigmas
    // barely move in the later, finer rounds)
    let placed = grid(&corr);
    let sigma = run_sigmas(&placed.iter().collect::<Vec<_>>(), &p.fusion);
    drop(placed);
    let margin = (p.align.search_m / dx).ceil() as i64 + 1;
    for _ in 0..p.iterations {
        let moved_d1: Vec<GridProfile> = d1
            .par_iter()
            .zip(&corr)
            .map(|(g, c)| regrid(g, c, dx, p.max_gap_m))
            .collect();
        let d1_refs: Vec<&GridProfile> = moved_d1.iter().collect();
        let sums = Sums::new(&d1_refs, &sigma, &p.fusion);
        let steps: Vec<Option<(f64, f64)>> = (0..runs.len())
            .into_par_iter()
            .map(|i| {
                let r = &moved_d1[i];
                let others = sums.without(r, &sigma[i], &p.fusion, r.k0 - margin, r.k0 + r.len() as i64 + margin);
                align(r, &others, dx, pivot, &p.align, search[i])
            })
            .collect();
        let before = corr.clone();
        apply_steps(&mut corr, &steps, p.align.search_m);
        let moved = before
            .iter()
            .zip(&corr)
            .map(|(a, b)| (a.offset_m - b.offset_m).abs() + (a.scale - b.scale).abs() * 1000.0)
            .fold(0.0, f64::max);
        if moved < 0.01 {
            break;
        }
    }
    drop(d1);
    let profiles = grid(&corr);
    (corr, profiles)
}

/// Composes each run's correction with its step, re-centres them and keeps
/// every offset inside the search bound.
fn apply_steps(corr: &mut [Correction], steps: &[Option<(f64, f64)>], bound_m: f64) {
    for (c, s) in corr.iter_mut().zip(steps) {
        if let Some((o, sc)) = s {
            *c = c.then(*o, *sc);
        }
    }
    let n = corr.len() as f64;
    let mo = corr.iter().map(|c| c.offset_m).sum::<f64>() / n;
    let ms = corr.iter().map(|c| c.scale).sum::<f64>() / n;
    for c in corr.iter_mut() {
        c.offset_m = (c.offset_m - mo).clamp(-bound_m, bound_m);
        c.scale -= ms;
    }
}
