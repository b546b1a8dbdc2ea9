//! Additive uncertainty of variant models against a nominal one, evaluated at
//! the worst frequency of the band of interest (thesis section 4.2, eqs.
//! 4.3-4.5), and the report that `fleetgeom uncertainty --json` writes.
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use faer::Mat;
use serde::{Deserialize, Serialize};

use super::freq::{eval_checked_model, omega_of_hz, CMatrix};
use super::poly::PolyModel;
use super::svd::{singular_values, svd, ComplexSvd};
use super::UncertaintyError;
use crate::assess::validate::thesis_acceptable_mm;
use crate::ident::Output;

/// Uncertainty report (DESIGN.md contract).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UncertaintyReport {
    /// Name of the nominal model (usually its file name).
    pub nominal: String,
    /// Band of interest `[lo, hi]` in Hz.
    pub band_hz: [f64; 2],
    /// One entry per variant, in the order given.
    pub variants: Vec<VariantReport>,
}

/// Worst case of one variant inside the band.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VariantReport {
    /// Name of the variant model.
    pub model: String,
    /// Frequency of the largest `sigma_max(Delta)` on the band grid.
    pub worst_freq_hz: f64,
    /// `sigma_max(Delta)` there.
    pub sigma_max_delta: f64,
    /// `sigma_max(G_nominal)` at the same frequency, for scale.
    pub sigma_max_nominal: f64,
    /// `|sigma_max U_max|` per output (mm for irregularity outputs), written
    /// keyed by the output's name (thesis eq. 4.5).
    pub deviation_mm: BTreeMap<Output, f64>,
    /// Every deviation is at most its maintenance standard.
    pub within_standards: bool,
}

/// Everything known about a variant at its worst frequency, including the
/// directions `U_max = svd.u[.., 0]` and `V_max = svd.v[.., 0]`.
#[derive(Debug, Clone)]
pub struct WorstCase {
    /// Worst frequency on the grid, Hz.
    pub freq_hz: f64,
    /// `Delta(e^{jw})` there.
    pub delta: CMatrix,
    /// SVD of `delta`.
    pub svd: ComplexSvd,
    /// `sigma_max` of the nominal response there.
    pub sigma_max_nominal: f64,
    /// `|sigma_max U_max[i]|` for each output `i`.
    pub deviation: Vec<f64>,
}

/// Maintenance standards of thesis Table 4.1: 4, 7 and 5 mm for the lateral
/// (I_ll), vertical (I_vl) and level (I_e) irregularities.
/// The values are those of [`thesis_acceptable_mm`], the one place they are written.
pub fn thesis_standards_mm() -> BTreeMap<Output, f64> {
    [Output::LatLeft, Output::VertLeft, Output::Level]
        .into_iter()
        .filter_map(|o| Some((o, thesis_acceptable_mm(o)?)))
        .collect()
}

/// `points` logarithmically spaced frequencies from `lo` to `hi` inclusive, as
/// MATLAB `logspace` (the thesis's `sigma` grid, Appendix C).
pub fn log_grid(lo_hz: f64, hi_hz: f64, points: usize) -> Vec<f64> {
    match points {
        0 => vec![],
        1 => vec![lo_hz],
        _ => {
            let (a, b) = (lo_hz.ln(), hi_hz.ln());
            (0..points)
                .map(|i| {
                    if i + 1 == points {
                        hi_hz
                    } else {
                        (a + (b - a) * i as f64 / (points - 1) as f64).exp()
                    }
                })
                .collect()
        }
    }
}

pub(crate) fn check_pair(nominal: (&str, &PolyModel), variant: (&str, &PolyModel)) -> Result<(), UncertaintyError> {
    let (n, v) = (nominal.1, variant.1);
    let mismatch = |why: String| {
        Err(UncertaintyError::ModelMismatch {
            nominal: nominal.0.to_string(),
            variant: variant.0.to_string(),
            why,
        })
    };
    n.validate()?;
    v.validate()?;
    let (n_shape, v_shape) = ((n.poly.ny, n.poly.nu), (v.poly.ny, v.poly.nu));
    if n_shape != v_shape {
        return mismatch(format!(
            "shape {}x{} vs {}x{}",
            v_shape.0, v_shape.1, n_shape.0, n_shape.1
        ));
    }
    if n.outputs != v.outputs {
        let names = |m: &PolyModel| m.outputs.iter().map(|o| o.symbol()).collect::<Vec<_>>();
        return mismatch(format!("outputs {:?} vs {:?}", names(v), names(n)));
    }
    if n.input_names != v.input_names {
        return mismatch(format!("inputs {:?} vs {:?}", v.input_names, n.input_names));
    }
    Ok(())
}

/// `G` at `f_hz` of an already validated model.
pub(crate) fn response_at(m: &PolyModel, f_hz: f64) -> Result<CMatrix, UncertaintyError> {
    eval_checked_model(m, omega_of_hz(m, f_hz)?)
}

pub(crate) fn difference(a: &CMatrix, b: &CMatrix) -> CMatrix {
    Mat::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] - b[(i, j)])
}

/// Additive uncertainty `Delta(e^{jw}) = G_variant - G_nominal` at `f_hz`
/// (thesis eq. 4.3); each model is evaluated at its own sample rate.
pub fn additive_delta(nominal: &PolyModel, variant: &PolyModel, f_hz: f64) -> Result<CMatrix, UncertaintyError> {
    check_pair(("nominal", nominal), ("variant", variant))?;
    Ok(difference(&response_at(variant, f_hz)?, &response_at(nominal, f_hz)?))
}

fn check_band(band_hz: (f64, f64), models: &[&PolyModel]) -> Result<(), UncertaintyError> {
    let nyquist = models.iter().map(|m| m.nyquist_hz()).fold(f64::INFINITY, f64::min);
    let (lo, hi) = band_hz;
    if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi && hi <= nyquist) {
        return Err(UncertaintyError::InvalidBand {
            lo_hz: lo,
            hi_hz: hi,
            nyquist_hz: nyquist,
        });
    }
    Ok(())
}

/// The most frequencies a band is searched on: beyond it the search only
/// costs time (and a grid of 1e8 points hangs the command).
pub const MAX_GRID_POINTS: usize = 100_000;

fn band_grid(band_hz: (f64, f64), grid_points: usize) -> Result<Vec<f64>, UncertaintyError> {
    let single = band_hz.0 == band_hz.1;
    if grid_points == 0 || grid_points > MAX_GRID_POINTS || (grid_points == 1 && !single) {
        return Err(UncertaintyError::InvalidGrid(grid_points));
    }
    Ok(log_grid(band_hz.0, band_hz.1, if single { 1 } else { grid_points }))
}

/// The frequency of `grid_points` log-spaced ones in `band_hz` where
/// `sigma_max(Delta)` is largest (the first one on ties), and its SVD.
pub fn worst_case(
    nominal: &PolyModel,
    variant: &PolyModel,
    band_hz: (f64, f64),
    grid_points: usize,
) -> Result<WorstCase, UncertaintyError> {
    check_pair(("nominal", nominal), ("variant", variant))?;
    check_band(band_hz, &[nominal, variant])?;
    worst_case_checked(nominal, variant, &band_grid(band_hz, grid_points)?)
}

fn worst_case_checked(nominal: &PolyModel, variant: &PolyModel, grid: &[f64]) -> Result<WorstCase, UncertaintyError> {
    let mut best: Option<(f64, f64, CMatrix, CMatrix)> = None;
    for &f in grid {
        let g = response_at(nominal, f)?;
        let d = difference(&response_at(variant, f)?, &g);
        let s = singular_values(&d)?[0];
        if best.as_ref().is_none_or(|b| s > b.1) {
            best = Some((f, s, d, g));
        }
    }
    let (freq_hz, _, delta, g) = best.ok_or(UncertaintyError::InvalidGrid(grid.len()))?;
    let svd = svd(&delta)?;
    let sigma_max_nominal = singular_values(&g)?[0];
    let deviation = (0..delta.nrows())
        .map(|i| svd.sigma[0] * svd.u[(i, 0)].norm())
        .collect();
    Ok(WorstCase {
        freq_hz,
        delta,
        svd,
        sigma_max_nominal,
        deviation,
    })
}

/// Thesis section 4.2 for each variant: worst frequency of `Delta` in the band
/// (on `grid_points` log-spaced frequencies), the per-output deviation there,
/// and whether every deviation is within `standards_mm` (which must name
/// every output of the nominal model).
pub fn analyse(
    nominal: (&str, &PolyModel),
    variants: &[(&str, &PolyModel)],
    band_hz: (f64, f64),
    standards_mm: &BTreeMap<Output, f64>,
    grid_points: usize,
) -> Result<UncertaintyReport, UncertaintyError> {
    nominal.1.validate()?;
    let mut limits = Vec::with_capacity(nominal.1.poly.ny);
    for &name in &nominal.1.outputs {
        let value = *standards_mm.get(&name).ok_or(UncertaintyError::MissingStandard(name))?;
        if !(value.is_finite() && value > 0.0) {
            return Err(UncertaintyError::InvalidStandard { name, value });
        }
        limits.push(value);
    }
    let mut models = vec![nominal.1];
    for &v in variants {
        check_pair(nominal, v)?;
        models.push(v.1);
    }
    check_band(band_hz, &models)?;
    let grid = band_grid(band_hz, grid_points)?;
    let mut out = Vec::with_capacity(variants.len());
    for &(name, variant) in variants {
        let w = worst_case_checked(nominal.1, variant, &grid)?;
        let within_standards = w.deviation.iter().zip(&limits).all(|(d, l)| d <= l);
        out.push(VariantReport {
            model: name.to_string(),
            worst_freq_hz: w.freq_hz,
            sigma_max_delta: w.svd.sigma[0],
            sigma_max_nominal: w.sigma_max_nominal,
            deviation_mm: nominal
                .1
                .outputs
                .iter()
                .copied()
                .zip(w.deviation.iter().copied())
                .collect(),
            within_standards,
        });
    }
    Ok(UncertaintyReport {
        nominal: nominal.0.to_string(),
        band_hz: [band_hz.0, band_hz.1],
        variants: out,
    })
}

/// Plain-text table like thesis Tables 4.2-4.3: one column per variant plus
/// the standard, one row per output in `outputs` order (names absent from the
/// report print as `-`).
pub fn format_table(report: &UncertaintyReport, outputs: &[Output], standards_mm: &BTreeMap<Output, f64>) -> String {
    let label_w = outputs
        .iter()
        .map(|o| o.symbol().len() + 5)
        .chain([18])
        .max()
        .unwrap_or(18);
    let col_w = report
        .variants
        .iter()
        .map(|v| v.model.len() + 2)
        .chain([10])
        .max()
        .unwrap_or(10);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Deviations against nominal '{}', band {:.3}-{:.3} Hz",
        report.nominal, report.band_hz[0], report.band_hz[1]
    );
    let _ = write!(s, "{:<label_w$}", "");
    for v in &report.variants {
        let _ = write!(s, "{:>col_w$}", v.model);
    }
    let _ = writeln!(s, "{:>col_w$}", "standard");
    let mut row = |label: &str, cells: Vec<String>, last: String| {
        let _ = write!(s, "{label:<label_w$}");
        for c in cells {
            let _ = write!(s, "{c:>col_w$}");
        }
        let _ = writeln!(s, "{last:>col_w$}");
    };
    let per = |f: &dyn Fn(&VariantReport) -> String| report.variants.iter().map(f).collect();
    row(
        "worst f [Hz]",
        per(&|v| format!("{:.3}", v.worst_freq_hz)),
        String::new(),
    );
    row(
        "sigma_max Delta",
        per(&|v| format!("{:.4}", v.sigma_max_delta)),
        String::new(),
    );
    row(
        "sigma_max G",
        per(&|v| format!("{:.4}", v.sigma_max_nominal)),
        String::new(),
    );
    for o in outputs {
        let std = standards_mm
            .get(o)
            .map_or_else(|| "-".to_string(), |x| format!("{x:.2}"));
        row(
            &format!("{o} [mm]"),
            per(&|v| {
                v.deviation_mm
                    .get(o)
                    .map_or_else(|| "-".to_string(), |x| format!("{x:.2}"))
            }),
            std,
        );
    }
    row(
        "within standards",
        per(&|v| if v.within_standards { "yes" } else { "NO" }.to_string()),
        String::new(),
    );
    s
}

#[cfg(test)]
mod tests;
