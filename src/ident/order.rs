//! Order selection (thesis Table 3.2 chose orders by trial and error until
//! the loss saturated): the losses of every nested ARX order from one
//! factorisation, scored by validation loss, AIC, MDL and the saturation rule.
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

use super::fit::{build_gram, channel_scales, check_rows, data_bytes, Segment};
use super::limits::{self, memory_limit_bytes, param, MAX_LAG, MAX_NA};
use super::limits::{gram_set_bytes, solve_memory};
use super::solve::{nested_rss, prefix_solution};
use super::structure::Structure;
use super::IdentError;
use crate::compute::CpuBackend;
use crate::kernel::LagGram;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Criterion {
    /// Lowest one-step loss on the validation segments.
    Validation,
    /// Akaike: N log V + 2 d.
    Aic,
    /// Rissanen's minimum description length: N log V + d log N.
    Mdl,
    /// Thesis rule: the first order whose next order improves the loss by
    /// less than 1 %.
    #[default]
    Saturation,
}

impl Criterion {
    /// The names `fit --criterion` takes (the serde names).
    pub const NAMES: [&'static str; 4] = ["validation", "aic", "mdl", "saturation"];
}

impl std::str::FromStr for Criterion {
    type Err = crate::data::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        crate::data::parse_name("criterion", s, &Self::NAMES)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OrderRow {
    pub order: usize,
    pub parameters: usize,
    /// Mean squared one-step residual on the training data (standardised units, summed over outputs).
    pub loss: f64,
    pub validation_loss: Option<f64>,
    pub aic: f64,
    pub mdl: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OrderTable {
    pub nk: usize,
    pub rows: Vec<OrderRow>,
    pub chosen: usize,
    pub criterion: Criterion,
}

/// Checks an order range `--orders lo..hi` with delay `--nk nk` for `ny`
/// outputs against the documented ranges (1 <= lo <= hi <= [`MAX_NA`],
/// outputs x hi within the stability check, nk <= [`MAX_LAG`]): a usage
/// error, before any data is read.
pub fn check_order_range(lo: usize, hi: usize, nk: usize, ny: usize) -> Result<(), IdentError> {
    let range = format!("{lo}..{hi}");
    if lo == 0 || hi < lo {
        return Err(param("--orders", range, "must satisfy 1 <= A <= B"));
    }
    if hi > MAX_NA {
        return Err(param("--orders", range, format!("B must be at most {MAX_NA}")));
    }
    if !limits::companion_fits(ny, hi) {
        return Err(param(
            "--orders",
            range,
            format!("B with {ny} outputs must be at most {}", limits::MAX_COMPANION / ny),
        ));
    }
    if nk > MAX_LAG {
        return Err(param("--nk", nk, format!("must be at most {MAX_LAG}")));
    }
    Ok(())
}

/// Scores ARX orders na = nb = k (k = lo..=hi, fixed nk) for every output at
/// once, within the default memory limit. `validation` may be empty (then
/// the validation criterion is refused).
pub fn select_arx_order(
    training: &[Segment],
    validation: &[Segment],
    lo: usize,
    hi: usize,
    nk: usize,
    criterion: Criterion,
) -> Result<OrderTable, IdentError> {
    select_arx_order_within(training, validation, lo, hi, nk, criterion, memory_limit_bytes(None))
}

/// Chooses na = nb in `lo..=hi` for recordings and a fit configuration:
/// trains inside the configuration's chainage window and validates on the
/// data outside it. With no data outside the window, validation falls back
/// to saturation (the returned table's `criterion` says which was used).
pub fn select_order_for(
    recordings: &[(String, crate::data::Recording)],
    cfg: &super::FitConfig,
    lo: usize,
    hi: usize,
    nk: usize,
    criterion: Criterion,
    memory_limit: u64,
) -> Result<OrderTable, IdentError> {
    use super::prepare::{prepare_training_within, segments_of};
    let mut train = Vec::new();
    let mut valid = Vec::new();
    for p in prepare_training_within(recordings, cfg, memory_limit)?.1 {
        train.extend(segments_of(&p, cfg.from_m, cfg.to_m, cfg.detrend));
        if cfg.from_m.is_some() || cfg.to_m.is_some() {
            valid.extend(segments_of(&p, None, cfg.from_m, cfg.detrend));
            valid.extend(segments_of(&p, cfg.to_m, None, cfg.detrend));
        }
    }
    if cfg.reverse {
        train = train.into_iter().map(Segment::reversed).collect();
        valid = valid.into_iter().map(Segment::reversed).collect();
    }
    let criterion = if criterion == Criterion::Validation && valid.is_empty() {
        Criterion::Saturation
    } else {
        criterion
    };
    select_arx_order_within(&train, &valid, lo, hi, nk, criterion, memory_limit)
}

/// [`select_arx_order`] within `memory_limit` bytes. Before any Gram is
/// built: the range is checked ([`check_order_range`]), the training data
/// against the top order's history and rows per parameter, and the memory
/// of both Grams and the top order's factorisation against the limit.
pub fn select_arx_order_within(
    training: &[Segment],
    validation: &[Segment],
    lo: usize,
    hi: usize,
    nk: usize,
    criterion: Criterion,
    memory_limit: u64,
) -> Result<OrderTable, IdentError> {
    let ny = training.first().map_or(0, |s| s.y.len());
    check_order_range(lo, hi, nk, ny)?;
    if criterion == Criterion::Validation && validation.is_empty() {
        return Err(IdentError::Invalid(
            "the validation criterion needs data outside the training window".into(),
        ));
    }
    let first = training
        .first()
        .ok_or_else(|| IdentError::NoData("no training segments".into()))?;
    let (ny, nu) = (first.y.len(), first.u.len());
    let top = Structure::arx_scalar(ny, nu, hi, hi, nk);
    top.check(ny, nu)?;
    if training
        .iter()
        .chain(validation)
        .any(|s| s.y.len() != ny || s.u.len() != nu)
    {
        return Err(IdentError::Invalid(
            "segments differ in their numbers of channels".into(),
        ));
    }
    let lower = "the top of --orders";
    check_rows(training, &top, lower)?;
    let longest = training.iter().chain(validation).map(Segment::len).max().unwrap_or(0);
    let mut need = solve_memory(ny, nu, &top, training.len(), longest, lower);
    // The validation Gram is built while the training one is held.
    if !validation.is_empty() {
        need.add(
            "validation Gram matrices",
            gram_set_bytes(ny, nu, &top, validation.len()),
            lower,
        );
    }
    need.add(
        "segments",
        data_bytes(training) + data_bytes(validation),
        "give less data",
    );
    need.check("order selection", memory_limit)?;
    let max_lag = top.max_lag(ny, nu);
    let (sy, su) = channel_scales(training);
    let g = build_gram(&CpuBackend, training, max_lag, &sy, &su)?;
    let gv = if validation.is_empty() {
        None
    } else {
        Some(build_gram(&CpuBackend, validation, max_lag, &sy, &su)?)
    };
    let designs = top.designs(ny, nu);
    let mut rows: Vec<OrderRow> = (lo..=hi)
        .map(|k| OrderRow {
            order: k,
            parameters: 0,
            loss: 0.0,
            validation_loss: gv.as_ref().map(|_| 0.0),
            aic: 0.0,
            mdl: 0.0,
        })
        .collect();
    for d in &designs {
        let (a, b, yy) = extract(&g, d);
        let rss = nested_rss(&a, &b, yy).ok_or_else(|| {
            IdentError::Invalid(
                "the training Gram is not positive definite at the largest order; lower the range".into(),
            )
        })?;
        for row in rows.iter_mut() {
            let p = d.order_of.iter().filter(|o| **o <= row.order).count();
            row.parameters += p;
            row.loss += rss[p] / g.rows as f64;
            if let (Some(gv), Some(vl)) = (&gv, row.validation_loss.as_mut()) {
                let sol = prefix_solution(&a, &b, yy, p);
                let (av, bv, yyv) = extract(gv, d);
                let mut q = yyv;
                for i in 0..p {
                    let s: f64 = (0..p).map(|j| av[i * b.len() + j] * sol.theta[j]).sum();
                    q += sol.theta[i] * (s - 2.0 * bv[i]);
                }
                *vl += q.max(0.0) / gv.rows.max(1) as f64;
            }
        }
    }
    let n = g.rows as f64 * ny as f64;
    for r in rows.iter_mut() {
        let v = r.loss.max(f64::MIN_POSITIVE);
        r.aic = n * v.ln() + 2.0 * r.parameters as f64;
        r.mdl = n * v.ln() + r.parameters as f64 * n.ln();
    }
    let argmin = |f: &dyn Fn(&OrderRow) -> f64| {
        rows.iter()
            .min_by(|a, b| f(a).total_cmp(&f(b)))
            .map(|r| r.order)
            .unwrap_or(lo)
    };
    let chosen = match criterion {
        Criterion::Validation => argmin(&|r| r.validation_loss.unwrap_or(f64::INFINITY)),
        Criterion::Aic => argmin(&|r| r.aic),
        Criterion::Mdl => argmin(&|r| r.mdl),
        Criterion::Saturation => rows
            .windows(2)
            .find(|w| w[1].loss > (1.0 - 0.01) * w[0].loss)
            .map(|w| w[0].order)
            .unwrap_or(hi),
    };
    Ok(OrderTable {
        nk,
        rows,
        chosen,
        criterion,
    })
}

fn extract(g: &LagGram, d: &super::structure::Design) -> (Vec<f64>, Vec<f64>, f64) {
    let dim = g.dim();
    let idx: Vec<usize> = d.terms.iter().map(|t| g.index(t.lag, t.channel)).collect();
    let ti = g.index(d.target.lag, d.target.channel);
    let a = idx
        .iter()
        .flat_map(|r| idx.iter().map(move |c| g.g[r * dim + c]))
        .collect();
    let b = idx.iter().map(|r| g.g[r * dim + ti]).collect();
    (a, b, g.g[ti * dim + ti])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ident::TargetBand;

    /// Every listed name reads back as the variant that writes it, and a
    /// wrong one is refused with the list: `NAMES` and the serde names agree.
    #[test]
    fn flag_names_are_the_serde_names() {
        for n in Criterion::NAMES {
            let c: Criterion = n.parse().unwrap();
            assert_eq!(serde_json::to_string(&c).unwrap(), format!("\"{n}\""));
        }
        for n in TargetBand::NAMES {
            let t: TargetBand = n.parse().unwrap();
            assert_eq!(serde_json::to_string(&t).unwrap(), format!("\"{n}\""));
        }
        assert_eq!(
            "bic".parse::<Criterion>().unwrap_err().to_string(),
            "unknown criterion `bic` (known: validation, aic, mdl, saturation)"
        );
        assert_eq!(
            "d3".parse::<TargetBand>().unwrap_err().to_string(),
            "unknown target band `d3` (known: raw, d1, d1d2)"
        );
    }
}
