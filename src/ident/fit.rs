//! Layer: identification. From training data to a model: channel scales,
//! one lagged Gram over all segments (on a `compute` backend), one solve per
//! output, then the model with its training record. Getting recordings onto
//! the model's grid and into segments is `prepare`; the settings are
//! `config`. May import `kernel`, `compute` and `data`, and the rest of
//! `ident`; nothing from the analysis layer or above.

use super::limits::{
    self, memory_limit_bytes, order_flags, solve_memory, MemoryEstimate, ADVISED_ROWS_PER_PARAMETER,
    MIN_ROWS_PER_PARAMETER,
};
use super::model::{Model, Scales, Training, MODEL_FORMAT};
use super::solve::{solve_normal, Method, POOR_CONDITION};
use super::structure::Structure;
use super::IdentError;
use crate::compute::{Backend, CpuBackend};
use crate::data::Recording;
use crate::kernel::{LagGram, Poly};
use rayon::prelude::*;

// The configuration, the grid and the data preparation used to live here:
// their old paths keep working.
pub use super::config::FitConfig;
pub use super::grid::Grid;
pub use super::prepare::{
    band_in_distance, prepare, prepare_training, prepare_training_within, segments_of, window_text, GridChannels,
    Prepared, Segment, MIN_SPEED_MPS,
};

/// The result of a least-squares fit on segments.
#[derive(Debug, Clone, PartialEq)]
pub struct CoreFit {
    pub poly: Poly,
    pub scales: Scales,
    /// Mean squared residual per output in physical units.
    pub loss: Vec<f64>,
    pub condition: Vec<f64>,
    pub method: Vec<Method>,
    pub rows: usize,
    pub segments: usize,
}

/// Samples summed by one task of [`channel_scales`]; a fixed size, so the
/// summation order (and the bytes) do not depend on the thread count.
const SCALE_BLOCK: usize = 1 << 16;

/// Standard deviation of each channel over all segments (about the mean,
/// which is not removed from the data: MATLAB `arx` fits the data as given).
pub fn channel_scales(segments: &[Segment]) -> (Vec<f64>, Vec<f64>) {
    let ny = segments.first().map_or(0, |s| s.y.len());
    let nu = segments.first().map_or(0, |s| s.u.len());
    let sd = |k: usize| -> f64 {
        let blocks: Vec<&[f64]> = segments
            .iter()
            .flat_map(|seg| if k < ny { &seg.y[k] } else { &seg.u[k - ny] }.chunks(SCALE_BLOCK))
            .collect();
        let sums: Vec<(f64, f64)> = blocks.par_iter().map(|b| sum_and_squares(b)).collect();
        let n: usize = blocks.iter().map(|b| b.len()).sum();
        let (s, s2) = sums.iter().fold((0.0, 0.0), |(s, s2), (a, b)| (s + a, s2 + b));
        let m = s / n.max(1) as f64;
        (s2 / n.max(1) as f64 - m * m).max(0.0).sqrt()
    };
    ((0..ny).map(sd).collect(), (ny..ny + nu).map(sd).collect())
}

/// Sum and sum of squares in eight independent lanes (which the compiler
/// vectorises), combined pairwise.
fn sum_and_squares(v: &[f64]) -> (f64, f64) {
    let (mut s, mut s2) = ([0.0f64; 8], [0.0f64; 8]);
    let mut chunks = v.chunks_exact(8);
    for c in &mut chunks {
        for l in 0..8 {
            s[l] += c[l];
            s2[l] += c[l] * c[l];
        }
    }
    let pairwise = |a: [f64; 8]| ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
    let rest = chunks.remainder();
    (
        pairwise(s) + rest.iter().sum::<f64>(),
        pairwise(s2) + rest.iter().map(|x| x * x).sum::<f64>(),
    )
}

/// The lagged Gram of standardised [y; u] over all segments, on `backend`.
pub fn build_gram(
    backend: &dyn Backend,
    segments: &[Segment],
    max_lag: usize,
    sy: &[f64],
    su: &[f64],
) -> Result<LagGram, IdentError> {
    let z: Vec<Vec<&[f64]>> = segments
        .iter()
        .map(|seg| seg.y.iter().chain(&seg.u).map(|c| c.as_slice()).collect())
        .collect();
    let scales: Vec<f64> = sy.iter().chain(su).copied().collect();
    Ok(backend.gram_standardised(&z, &scales, max_lag)?)
}

/// Least squares of `structure` on segments, standardising every channel by
/// its standard deviation first (the scales are recorded). `ridge` adds
/// ridge x rows to the diagonal of the standardised normal matrix.
pub fn fit_segments(segments: &[Segment], structure: &Structure, ridge: f64) -> Result<CoreFit, IdentError> {
    fit_segments_with(&CpuBackend, segments, structure, ridge)
}

/// [`fit_segments`] with the Gram built on a chosen backend, within the
/// default memory limit.
pub fn fit_segments_with(
    backend: &dyn Backend,
    segments: &[Segment],
    structure: &Structure,
    ridge: f64,
) -> Result<CoreFit, IdentError> {
    fit_segments_within(backend, segments, structure, ridge, memory_limit_bytes(None))
}

/// [`fit_segments_with`] within `memory_limit` bytes. Before anything is
/// allocated: the orders and ridge are checked against their ranges, the
/// structure against the channels, the data against the model's history
/// and the rows it needs per parameter, and the peak memory against the
/// limit.
pub fn fit_segments_within(
    backend: &dyn Backend,
    segments: &[Segment],
    structure: &Structure,
    ridge: f64,
    memory_limit: u64,
) -> Result<CoreFit, IdentError> {
    let first = segments
        .first()
        .ok_or_else(|| IdentError::NoData("no segments".into()))?;
    let (ny, nu) = (first.y.len(), first.u.len());
    limits::check_orders_for(structure, ny)?;
    limits::check_ridge(ridge)?;
    structure.check(ny, nu)?;
    if segments.iter().any(|s| s.y.len() != ny || s.u.len() != nu) {
        return Err(IdentError::Invalid(
            "segments differ in their numbers of channels".into(),
        ));
    }
    let lower = order_flags(structure);
    check_rows(segments, structure, lower)?;
    let mut need = segment_memory(segments, structure, &format!("lower {lower}"));
    need.add("segments", data_bytes(segments), "give less data");
    need.check("the fit", memory_limit)?;
    let (sy, su) = channel_scales(segments);
    for (k, s) in sy.iter().chain(&su).enumerate() {
        if s.is_nan() || *s <= 0.0 {
            let name = if k < ny {
                format!("output {k}")
            } else {
                format!("input {}", k - ny)
            };
            return Err(IdentError::Constant(name));
        }
    }
    let max_lag = structure.max_lag(ny, nu);
    let gram = build_gram(backend, segments, max_lag, &sy, &su)?;
    solve_designs(&gram, structure, ny, nu, ridge, &sy, &su)
}

/// One solve per output from a Gram (shared by the CPU and GPU Gram builds).
pub fn solve_designs(
    gram: &LagGram,
    structure: &Structure,
    ny: usize,
    nu: usize,
    ridge: f64,
    sy: &[f64],
    su: &[f64],
) -> Result<CoreFit, IdentError> {
    let designs = structure.designs(ny, nu);
    let layout = structure.layout(ny, nu);
    let b_first = layout.b_first_lag;
    let mut poly = Poly {
        ny,
        nu,
        a: vec![vec![0.0; ny * ny]; layout.a_len],
        b: vec![vec![0.0; ny * nu]; layout.b_len],
        b_first_lag: b_first,
    };
    let scale = |ch: usize| if ch < ny { sy[ch] } else { su[ch - ny] };
    let (mut loss, mut condition, mut method) = (Vec::new(), Vec::new(), Vec::new());
    for (i, d) in designs.iter().enumerate() {
        let p = d.terms.len();
        let idx = |t: &super::structure::Term| gram.index(t.lag, t.channel);
        let dim = gram.dim();
        let a: Vec<f64> = d
            .terms
            .iter()
            .flat_map(|r| d.terms.iter().map(move |c| (idx(r), idx(c))))
            .map(|(r, c)| gram.g[r * dim + c])
            .collect();
        let ti = idx(&d.target);
        let b: Vec<f64> = d.terms.iter().map(|r| gram.g[idx(r) * dim + ti]).collect();
        let yy = gram.g[ti * dim + ti];
        let sol = solve_normal(&a, &b, yy, ridge * gram.rows as f64, None);
        if sol.condition > POOR_CONDITION {
            tracing::warn!(
                "output {i}: normal matrix condition number {:.3e} is poor; consider lower orders or --ridge",
                sol.condition
            );
        }
        debug_assert_eq!(sol.theta.len(), p);
        for (t, th) in d.terms.iter().zip(&sol.theta) {
            let phys = th * sy[i] / scale(t.channel);
            if t.channel < ny {
                poly.a[t.lag - 1][i * ny + t.channel] = -phys;
            } else {
                let m = (input_lag(structure, t.lag) - b_first) as usize;
                poly.b[m][i * nu + t.channel - ny] = phys;
            }
        }
        loss.push(sol.rss / gram.rows as f64 * sy[i] * sy[i]);
        // JSON has no infinity: a singular matrix records f64::MAX.
        condition.push(sol.condition.min(f64::MAX));
        method.push(sol.method);
    }
    Ok(CoreFit {
        poly,
        scales: Scales {
            inputs: su.to_vec(),
            outputs: sy.to_vec(),
        },
        loss,
        condition,
        method,
        rows: gram.rows,
        segments: gram.segments,
    })
}

/// Input lag, in the output's time frame, of a term at Gram lag `lag`.
fn input_lag(structure: &Structure, lag: usize) -> i64 {
    match structure {
        Structure::Arx { .. } => lag as i64,
        Structure::Fir { lead, .. } => lag as i64 - *lead as i64,
    }
}

/// Bytes of the segments' samples.
pub(crate) fn data_bytes(segments: &[Segment]) -> f64 {
    segments
        .iter()
        .map(|s| (s.y.len() + s.u.len()) as f64 * s.len() as f64 * 8.0)
        .sum()
}

/// [`solve_memory`] for these segments.
fn segment_memory(segments: &[Segment], structure: &Structure, lower: &str) -> MemoryEstimate {
    let (ny, nu) = segments.first().map_or((0, 0), |s| (s.y.len(), s.u.len()));
    let longest = segments.iter().map(Segment::len).max().unwrap_or(0);
    solve_memory(ny, nu, structure, segments.len(), longest, lower)
}

/// Flags that shorten a structure's history.
fn history_flags(structure: &Structure) -> &'static str {
    match structure {
        Structure::Arx { .. } => "--na/--nb/--nk",
        Structure::Fir { .. } => "--lead/--lag",
    }
}

/// Refuses training data that cannot determine the structure: no segment
/// longer than the model's history (segments no longer than it are
/// skipped, as they have no usable row), or fewer than
/// [`MIN_ROWS_PER_PARAMETER`] usable rows per parameter of an output
/// (warning below [`ADVISED_ROWS_PER_PARAMETER`]).
/// `lower` names what reduces the parameters.
pub(crate) fn check_rows(segments: &[Segment], structure: &Structure, lower: &str) -> Result<(), IdentError> {
    let (ny, nu) = segments.first().map_or((0, 0), |s| (s.y.len(), s.u.len()));
    let history = structure.max_lag(ny, nu);
    let longest = segments.iter().map(Segment::len).max().unwrap_or(0);
    if longest <= history {
        return Err(IdentError::HistoryTooLong {
            history,
            longest,
            lower: history_flags(structure).into(),
        });
    }
    let rows: usize = segments.iter().map(|s| s.len().saturating_sub(history)).sum();
    let params = structure.parameter_counts(ny, nu).into_iter().max().unwrap_or(0);
    let need = params.saturating_mul(MIN_ROWS_PER_PARAMETER);
    if rows < need {
        return Err(IdentError::TooFewRows {
            rows,
            params,
            need,
            lower: lower.into(),
        });
    }
    if rows < params.saturating_mul(ADVISED_ROWS_PER_PARAMETER) {
        tracing::warn!(
            "{rows} usable rows for {params} parameters per output: below {ADVISED_ROWS_PER_PARAMETER} \
             per parameter the fit is noisy and its loss optimistic; give more data or lower {lower}"
        );
    }
    Ok(())
}

/// Fits a model to named recordings within the default memory limit.
pub fn fit(recordings: &[(String, Recording)], cfg: &FitConfig, backend: &dyn Backend) -> Result<Model, IdentError> {
    fit_within(recordings, cfg, backend, memory_limit_bytes(None))
}

/// Fits a model to named recordings, refusing before any large allocation
/// a configuration outside its ranges, data too short for the structure,
/// and a job whose estimated memory exceeds `memory_limit` bytes; and,
/// after the solve, a model that a model file could not hold (unstable
/// without `stabilise`, non-finite or absurd coefficients).
pub fn fit_within(
    recordings: &[(String, Recording)],
    cfg: &FitConfig,
    backend: &dyn Backend,
    memory_limit: u64,
) -> Result<Model, IdentError> {
    let (rate, prepared) = prepare_training_within(recordings, cfg, memory_limit)?;
    let lpv = cfg
        .lpv_orders
        .map(|(ps, pm)| lpv_basis(&prepared, recordings, ps, pm))
        .transpose()?;
    let mut prepared = prepared;
    if let Some(l) = &lpv {
        for (p, (_, r)) in prepared.iter_mut().zip(recordings) {
            p.u = l.expand(&p.u, &p.speed, r.meta.mass_kg);
        }
    }
    let mean_speed = {
        let s: Vec<f64> = prepared
            .iter()
            .flat_map(|p| p.speed.iter().copied())
            .filter(|v| *v >= MIN_SPEED_MPS)
            .collect();
        (!s.is_empty()).then(|| s.iter().sum::<f64>() / s.len() as f64)
    };
    let mut segments: Vec<Segment> = prepared
        .iter()
        .flat_map(|p| segments_of(p, cfg.from_m, cfg.to_m, cfg.detrend))
        .collect();
    // The segments hold what the fit needs: the full signals go before the Gram is built.
    drop(prepared);
    if cfg.reverse {
        segments = segments.into_iter().map(Segment::reversed).collect();
    }
    if segments.is_empty() {
        return Err(IdentError::NoData(format!(
            "no samples {} above {MIN_SPEED_MPS} m/s",
            window_text(cfg.from_m, cfg.to_m)
        )));
    }
    let core = fit_segments_within(backend, &segments, &cfg.structure, cfg.ridge, memory_limit)?;
    drop(segments);
    let mut poly = core.poly.clone();
    let rho = poly.spectral_radius();
    let mut stabilised = None;
    if rho >= 1.0 {
        if !cfg.stabilise {
            return Err(IdentError::Unstable(rho));
        }
        let f = 0.995 / rho;
        poly.contract_poles(f);
        stabilised = Some(f);
        tracing::warn!("fitted model is unstable (spectral radius {rho:.4}); poles contracted by {f:.4}");
    }
    let masses: Vec<f64> = recordings.iter().map(|(_, r)| r.meta.mass_kg).collect();
    let mut model = Model {
        format: MODEL_FORMAT.to_string(),
        structure: cfg.structure.clone(),
        reverse: cfg.reverse,
        inputs: cfg.inputs.clone(),
        outputs: cfg.outputs.clone(),
        // On a distance grid: the equivalent rate at the mean training speed,
        // so that frequency-domain tools read the model at that speed.
        sample_rate_hz: match (cfg.step_m, mean_speed) {
            (Some(step), Some(v)) => v / step,
            _ => rate,
        },
        step_m: cfg.step_m,
        target_band: cfg.target_band,
        scales: core.scales.clone(),
        coefficients: super::model::Coefficients {
            a: vec![],
            b: vec![],
            b_first_lag: 0,
        },
        spectral_radius: rho,
        stabilised,
        nominal_mass_kg: Some(masses.iter().sum::<f64>() / masses.len() as f64),
        nominal_speed_mps: mean_speed,
        vehicle_type: Some(recordings[0].1.meta.vehicle_type.clone()).filter(|s| !s.is_empty()),
        lpv: None,
        training: Training {
            data: recordings.iter().map(|(n, _)| n.clone()).collect(),
            segments: core.segments,
            samples: core.rows,
            from_m: cfg.from_m,
            to_m: cfg.to_m,
            loss: core.loss.clone(),
            condition_number: core.condition.clone(),
            method: core.method.clone(),
            ridge: cfg.ridge,
            detrend: cfg.detrend,
        },
    };
    model.lpv = lpv;
    model.set_poly(&poly);
    // What a model file must satisfy, a fit must too (stability is settled above).
    model.check_fields().map_err(|what| {
        IdentError::Invalid(format!(
            "the fitted model is not usable ({what}); lower the orders or add --ridge"
        ))
    })?;
    Ok(model)
}

/// LPV normalisation from the training data: speed and mass centred on their
/// means and scaled by their half ranges.
fn lpv_basis(
    prepared: &[Prepared],
    recordings: &[(String, Recording)],
    speed_order: usize,
    mass_order: usize,
) -> Result<super::lpv::Lpv, IdentError> {
    let speeds: Vec<f64> = prepared
        .iter()
        .flat_map(|p| p.speed.iter().copied())
        .filter(|v| *v >= MIN_SPEED_MPS)
        .collect();
    let masses: Vec<f64> = recordings.iter().map(|(_, r)| r.meta.mass_kg).collect();
    let span = |v: &[f64]| {
        let (lo, hi) = v
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)));
        ((lo + hi) / 2.0, (hi - lo) / 2.0)
    };
    let (sr, ss) = span(&speeds);
    let (mr, ms) = span(&masses);
    if speed_order > 0 && (ss.is_nan() || ss <= 0.05) {
        return Err(IdentError::Invalid(
            "an LPV speed order needs training data at several speeds".into(),
        ));
    }
    if mass_order > 0 && (ms.is_nan() || ms <= 1.0) {
        return Err(IdentError::Invalid(
            "an LPV mass order needs training runs at several masses".into(),
        ));
    }
    Ok(super::lpv::Lpv {
        speed_order,
        mass_order,
        speed_ref_mps: sr,
        speed_span_mps: if ss > 0.05 { ss } else { 1.0 },
        mass_ref_kg: mr,
        mass_span_kg: if ms > 1.0 { ms } else { 1.0 },
    })
}

#[cfg(test)]
mod tests;
