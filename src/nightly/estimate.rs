//! Per-run estimation, a chunk of runs at a time: each recording is read,
//! its input faults are masked (`mask`), every model of the bank that some
//! sample needs estimates it (one backend batch per model, `select`), and the
//! models' estimates are blended sample by sample with the bank's weights
//! into a [`RunResult`].
//!
//! Layer: workflows (nightly). May import the analysis layer, identification
//! (`ident`), the compute backends and the data readers; nothing above.

use super::mask::{self, MaskCounts, Reason};
use super::select::{estimate_per_model, Banks, LoadedBank, PerFused, Weights};
use super::timing::StageTimes;
use super::{rel_path, NightlyParams, RunResult};
use crate::batch::{run_each, Failure, Progress};
use crate::compute::Backend;
use crate::data::{read_recording, FleetEntry, Projection, Recording};
use crate::ident::{Estimate, IdentError};
use crate::uncertainty::bank::BandAccuracy;
use rayon::prelude::*;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What is known of a run before estimation.
struct Prep {
    entry: FleetEntry,
    /// The bank serving the run's vehicle type (`Banks::for_type`).
    bank: usize,
    rec: Recording,
    /// Per recording sample: input faults (dilated).
    fault: Vec<Option<Reason>>,
    /// Bank cells any sample may need.
    needed: BTreeSet<usize>,
}

/// Reads a chunk of runs in parallel, masks input faults, estimates with
/// every model any run needs (one batch per model and bank), blends. Each
/// run goes to the bank of its vehicle type; a run of a type without a
/// bank is not used.
pub(super) fn estimate_chunk(
    root: &Path,
    chunk: &[FleetEntry],
    banks: &Banks,
    p: &NightlyParams,
    backend: &dyn Backend,
    progress: &dyn Progress,
    times: &mut StageTimes,
) -> (Vec<RunResult>, Vec<Failure>) {
    let paths: Vec<PathBuf> = chunk.iter().map(|e| e.path.clone()).collect();
    let (ok, bad) = times.time("read", || {
        run_each(&paths, "reading", progress, |path| {
            read_recording(path, Projection::NoTruth)
        })
    });
    let mut failed: Vec<Failure> = bad
        .into_iter()
        .map(|f| Failure {
            path: rel_path(root, &f.path).into(),
            reason: f.reason,
        })
        .collect();
    let by_path: BTreeMap<&Path, &FleetEntry> = chunk.iter().map(|e| (e.path.as_path(), e)).collect();
    let preps: Vec<Result<Prep, Failure>> = times.time("mask", || {
        ok.into_par_iter()
            .map(|(path, rec)| {
                let entry = by_path
                    .get(path.as_path())
                    .map(|e| (*e).clone())
                    .ok_or_else(|| Failure {
                        path: rel_path(root, &path).into(),
                        reason: "not in the scan".into(),
                    })?;
                // the track names the line's fused profile file
                if let Err(why) = crate::data::outputs::check_component(rec.meta.track_or_default()) {
                    return Err(Failure {
                        path: rel_path(root, &path).into(),
                        reason: format!("metadata track {why}: it cannot name an output file"),
                    });
                }
                let bank = banks.for_type(&rec.meta.vehicle_type).map_err(|reason| Failure {
                    path: rel_path(root, &path).into(),
                    reason,
                })?;
                prepare_run(entry, rec, bank, banks.get(bank), p).map_err(|reason| Failure {
                    path: rel_path(root, &path).into(),
                    reason,
                })
            })
            .collect()
    });
    let mut good = Vec::new();
    for r in preps {
        match r {
            Ok(pr) => good.push(pr),
            Err(f) => failed.push(f),
        }
    }
    let items: Vec<(&str, &Recording)> = good.iter().map(|g| (g.entry.run_id.as_str(), &g.rec)).collect();
    // one bank at a time, each over the runs it serves
    let mut by_model: Vec<BTreeMap<usize, Result<Estimate, IdentError>>> =
        good.iter().map(|_| BTreeMap::new()).collect();
    times.time("estimate", || {
        for b in 0..banks.banks.len() {
            let mine: Vec<usize> = (0..good.len()).filter(|&i| good[i].bank == b).collect();
            if mine.is_empty() {
                continue;
            }
            let their: Vec<(&str, &Recording)> = mine.iter().map(|&i| items[i]).collect();
            let results = estimate_per_model(
                banks.get(b).models.iter().map(|(_, m, _)| m),
                &their,
                |i, m| good[mine[i]].needed.contains(&m),
                backend,
            );
            for (&i, r) in mine.iter().zip(results) {
                by_model[i] = r;
            }
        }
    });
    // runs are blended in parallel; their results keep the input order
    let blended: Vec<Result<RunResult, Failure>> = times.time("blend", || {
        good.into_par_iter()
            .zip(by_model)
            .map(|(pr, results)| {
                let bank = banks.get(pr.bank);
                let prefix = banks.model_prefix(pr.bank);
                let vehicle_type = banks.banks[pr.bank].1.clone().unwrap_or_default();
                blend_run(root, pr, results, (bank, &prefix, vehicle_type), p)
            })
            .collect()
    });
    let mut runs = Vec::new();
    for r in blended {
        match r {
            Ok(r) => runs.push(r),
            Err(f) => failed.push(f),
        }
    }
    runs.sort_by(|a, b| a.id.cmp(&b.id));
    (runs, failed)
}

/// The bank serving a run: the bank, what its model names are told with
/// (`Banks::model_prefix`) and the vehicle type of its models (empty when
/// they name none).
type RunBank<'a> = (&'a LoadedBank, &'a str, String);

/// One run's model results blended into its [`RunResult`]; a run any of
/// whose models failed is not used (the last failure is told).
fn blend_run(
    root: &Path,
    pr: Prep,
    results: BTreeMap<usize, Result<Estimate, IdentError>>,
    run_bank: RunBank,
    p: &NightlyParams,
) -> Result<RunResult, Failure> {
    let (bank, prefix, _) = run_bank;
    let mut e: BTreeMap<usize, Estimate> = BTreeMap::new();
    let mut why = None;
    for (m, r) in results {
        match r {
            Ok(x) => {
                e.insert(m, x);
            }
            Err(x) => why = Some(format!("model {prefix}{}: {x}", bank.models[m].0)),
        }
    }
    let path = rel_path(root, &pr.entry.path);
    if let Some(reason) = why {
        return Err(Failure {
            path: path.into(),
            reason,
        });
    }
    combine(pr, &e, run_bank, p, path.clone()).map_err(|reason| Failure {
        path: path.into(),
        reason,
    })
}

fn prepare_run(
    entry: FleetEntry,
    rec: Recording,
    bank_index: usize,
    bank: &LoadedBank,
    p: &NightlyParams,
) -> Result<Prep, String> {
    let mass = rec.meta.mass_kg;
    let end = rec.meta.leading_end_or_default();
    if let Some(why) = bank.refuses(mass, end) {
        return Err(why);
    }
    if rec.len() < 2 {
        return Err("fewer than two samples".into());
    }
    let fs = rec.meta.sample_rate_hz;
    let guard = (p.guard_s * fs).round() as usize;
    // input channels the bank's models read
    let mut cols: BTreeSet<&str> = BTreeSet::new();
    for (_, m, _) in &bank.models {
        for e in &m.inputs {
            cols.extend(e.columns());
        }
    }
    let mut sat = vec![false; rec.len()];
    for c in cols {
        if let Some(a) = rec.channel(c) {
            for (s, m) in sat.iter_mut().zip(mask::clipped(a, p.clip_fraction, p.clip_samples)) {
                *s |= m;
            }
        }
    }
    let sat = mask::dilate(&sat, guard);
    let pos = rec.x_reported.as_deref().unwrap_or(&rec.x);
    let way = if rec.meta.is_decreasing() { -1.0 } else { 1.0 };
    let gap = mask::dilate(
        &mask::position_jumps(pos, &rec.speed, way / fs, p.gap_tolerance_m),
        guard,
    );
    let fault = sat
        .iter()
        .zip(&gap)
        .map(|(s, g)| {
            if *s {
                Some(Reason::Saturated)
            } else if *g {
                Some(Reason::Gap)
            } else {
                None
            }
        })
        .collect();
    let mut needed = BTreeSet::new();
    for w in bank.weights(mass, end, &rec.speed, p.zone_mps).flatten() {
        needed.extend(w.iter().filter(|(_, x)| *x > 0.0).map(|(c, _)| *c));
    }
    if needed.is_empty() {
        return Err(format!(
            "no sample within the bank's speeds (run at {:.1}..{:.1} m/s)",
            rec.speed.iter().copied().fold(f64::INFINITY, f64::min),
            rec.speed.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        ));
    }
    Ok(Prep {
        entry,
        bank: bank_index,
        rec,
        fault,
        needed,
    })
}

/// The median in IEEE total order (the mean of the two middle values when
/// the count is even); `v` is reordered. A selection, not a sort: the
/// night's summary takes it over every grid point of every line.
pub(super) fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let n = v.len();
    let (below, mid, _) = v.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        *mid
    } else {
        // the largest of the lower half is the other middle value
        let lower = below
            .iter()
            .copied()
            .max_by(f64::total_cmp)
            .expect("n is even and positive");
        0.5 * (lower + *mid)
    }
}

// one index walks the estimates of several models and the recording at once
#[allow(clippy::needless_range_loop)]
/// Blends the models' estimates sample by sample and applies the masks.
fn combine(
    pr: Prep,
    est: &BTreeMap<usize, Estimate>,
    run_bank: RunBank,
    p: &NightlyParams,
    path: String,
) -> Result<RunResult, String> {
    let (bank, prefix, vehicle_type) = run_bank;
    let first = est.values().next().ok_or("no estimate")?;
    let n = first.t.len();
    if est.values().any(|e| e.t.len() != n) {
        return Err("the bank's models gave estimates of different lengths".into());
    }
    let mass = pr.rec.meta.mass_kg;
    let fs = pr.rec.meta.sample_rate_hz;
    let t0 = pr.rec.t[0];
    let end = pr.rec.meta.leading_end_or_default();
    let floor = p.min_speed_mps.max(bank.lowest_speed(mass, end).unwrap_or(0.0));
    let mut counts = MaskCounts {
        samples: n,
        ..Default::default()
    };
    let mut values: PerFused<Vec<f64>> = PerFused::from_fn(|_| vec![f64::NAN; n]);
    let mut share: BTreeMap<usize, f64> = BTreeMap::new();
    let mut not_finite: BTreeMap<usize, usize> = BTreeMap::new();
    let mut used = 0usize;
    let blender = bank.bank.blender(mass, p.zone_mps, end);
    for k in 0..n {
        let i = (((first.t[k] - t0) * fs).round().max(0.0) as usize).min(pr.rec.len() - 1);
        let v = first.speed[k];
        let w: Weights = blender.as_ref().and_then(|b| b.at(v));
        let reason = match (pr.fault[i], &w) {
            (Some(r), _) => Some(r),
            _ if v < floor => Some(Reason::LowSpeed),
            (None, None) => Some(Reason::OutsideBank),
            _ => None,
        };
        match reason {
            Some(Reason::Saturated) => counts.saturated += 1,
            Some(Reason::Gap) => counts.gap += 1,
            Some(Reason::LowSpeed) => counts.low_speed += 1,
            Some(Reason::OutsideBank) => counts.outside_bank += 1,
            None => {}
        }
        if reason.is_some() {
            counts.masked += 1;
            continue;
        }
        let w = w.unwrap_or_default();
        let mut acc = PerFused::<f64>::default();
        let mut ok = true;
        let mut finite = true;
        for (cell, wt) in w.iter() {
            if *wt <= 0.0 {
                continue;
            }
            let (Some(e), Some((_, _, idx))) = (est.get(cell), bank.models.get(*cell)) else {
                ok = false;
                break;
            };
            let v = idx.map(|i| e.values[i][k]);
            if v.iter().any(|(_, x)| !x.is_finite()) {
                *not_finite.entry(*cell).or_default() += 1;
                finite = false;
            }
            acc = acc.zip(v).map(|(a, x)| a + wt * x);
        }
        if !ok {
            counts.outside_bank += 1;
            counts.masked += 1;
            continue;
        }
        if !finite || acc.iter().any(|(_, a)| !a.is_finite()) {
            counts.warm_up += 1;
            counts.masked += 1;
            continue;
        }
        for (column, a) in values.as_mut().zip(acc).into_array() {
            column[k] = a;
        }
        for (cell, wt) in w.iter() {
            *share.entry(*cell).or_default() += wt;
        }
        used += 1;
    }
    let mut speeds: Vec<f64> = first.speed.iter().copied().filter(|v| *v >= floor).collect();
    let median_speed_mps = median(&mut speeds);
    let pos = first.x_reported.clone().unwrap_or_else(|| first.x.clone());
    // each sample counts the reported distance to the next one
    let (mut estimated_m, mut masked_m) = (0.0, 0.0);
    for k in 0..n.saturating_sub(1).min(pos.len().saturating_sub(1)) {
        let d = (pos[k + 1] - pos[k]).abs();
        if !d.is_finite() {
            continue;
        }
        // the three outputs are masked together
        if values.lat_left[k].is_finite() {
            estimated_m += d;
        } else {
            masked_m += d;
        }
    }
    let mut values: Vec<Vec<f64>> = values.into_array().into();
    let mut pos = pos;
    if pr.rec.meta.is_decreasing() {
        to_track_frame(&mut pos, &mut values);
    }
    let e = &pr.entry;
    let name = |c: usize| format!("{prefix}{}", bank.models[c].0);
    // the run's models' band accuracies with their shares; none unless every model used has one
    let accuracy: Option<Vec<(f64, BandAccuracy)>> = share
        .iter()
        .map(|(c, s)| {
            let acc = bank.bank.cells[*c].band_accuracy.clone()?;
            Some((s / used.max(1) as f64, acc))
        })
        .collect();
    Ok(RunResult {
        id: format!("{}/{}/{}/{}", e.line, e.date, e.vehicle, e.run_id),
        path,
        line: e.line.clone(),
        vehicle: e.vehicle.clone(),
        mass_kg: mass,
        median_speed_mps,
        counts,
        estimated_m,
        masked_m,
        model_share: share
            .into_iter()
            .map(|(c, s)| (name(c), s / used.max(1) as f64))
            .collect(),
        not_finite: not_finite.into_iter().map(|(c, k)| (name(c), k)).collect(),
        vehicle_type,
        band_accuracy: accuracy.filter(|a| !a.is_empty()),
        track: pr.rec.meta.track_or_default().to_string(),
        decreasing: pr.rec.meta.is_decreasing(),
        pos,
        values,
    })
}

/// A pass in decreasing chainage put into the track frame (DESIGN.md
/// "Running direction and the track frame"), its samples turned round so
/// that its positions grow like every other pass's. Its car's left rail is
/// the track's right rail, seen from the other side: its lateral and its
/// level change sign, and the track's left rail stands the level above the
/// right one, `I_vl = vert_left(car) - level(car)`. Lateral: the graded
/// track takes the two rails' alignment as one (`GAUGE_NOTE`), so the
/// car's left-rail alignment, turned round, is the track's.
pub(super) fn to_track_frame(pos: &mut [f64], values: &mut [Vec<f64>]) {
    let c = PerFused::CHANNEL;
    pos.reverse();
    for v in values.iter_mut() {
        v.reverse();
    }
    for v in values[c.lat_left].iter_mut() {
        *v = -*v;
    }
    let (vert, level) = (c.vert_left, c.level);
    let level_values = std::mem::take(&mut values[level]);
    for (v, l) in values[vert].iter_mut().zip(&level_values) {
        *v -= l;
    }
    values[level] = level_values.iter().map(|l| -l).collect();
}

#[cfg(test)]
mod tests {
    use super::{median, to_track_frame};
    use crate::rng::Rng;

    /// The selection gives the bits of the middle of a total-order sort,
    /// for odd and even counts, repeats, signed zeros and infinities.
    #[test]
    fn median_is_the_middle_of_the_sorted_values() {
        let mut rng = Rng::new(7);
        for n in (1..40).chain([1000, 1001]) {
            let mut v: Vec<f64> = (0..n).map(|_| (4.0 * rng.normal()).round() * 0.5).collect();
            v.extend([0.0, -0.0, f64::INFINITY, f64::NEG_INFINITY].iter().take(n % 5));
            let mut sorted = v.clone();
            sorted.sort_by(f64::total_cmp);
            let m = sorted.len();
            let want = if m % 2 == 1 {
                sorted[m / 2]
            } else {
                0.5 * (sorted[m / 2 - 1] + sorted[m / 2])
            };
            assert_eq!(median(&mut v).to_bits(), want.to_bits(), "n = {m}");
        }
        assert!(median(&mut []).is_nan());
    }

    /// A pass in decreasing chainage over a track whose rails carry known
    /// irregularities (the same alignment on both, as the graded track
    /// takes it) reads, in its travel frame, the rails swapped and turned
    /// round; put into the track frame it gives the track's own I_ll, I_vl
    /// and I_e at increasing positions.
    #[test]
    fn a_decreasing_pass_turned_into_the_track_frame_reads_the_track() {
        let xs: Vec<f64> = (0..50).map(|k| k as f64 * 0.5).collect();
        let lat = |x: f64| (0.3 * x).sin();
        let vl = |x: f64| (0.2 * x).cos() + 0.1 * x;
        let vr = |x: f64| (0.5 * x).sin() - 0.05 * x;
        // the car's samples, last chainage first
        let mut pos: Vec<f64> = xs.iter().rev().copied().collect();
        let car_lat: Vec<f64> = pos.iter().map(|&x| -lat(x)).collect();
        let car_vl: Vec<f64> = pos.iter().map(|&x| vr(x)).collect();
        let car_level: Vec<f64> = pos.iter().map(|&x| vr(x) - vl(x)).collect();
        let mut values = vec![car_lat, car_vl, car_level];
        to_track_frame(&mut pos, &mut values);
        assert_eq!(pos, xs);
        for (k, &x) in xs.iter().enumerate() {
            assert!((values[0][k] - lat(x)).abs() < 1e-12);
            assert!((values[1][k] - vl(x)).abs() < 1e-12);
            assert!((values[2][k] - (vl(x) - vr(x))).abs() < 1e-12);
        }
    }
}
