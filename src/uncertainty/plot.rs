//! Singular value plot as hand-written SVG: every singular value of the
//! nominal `G` and of each `Delta` over frequency on log-log axes (thesis
//! Figures 4.4-4.5, which plot MATLAB `sigma`; here the frequency is in Hz).
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use std::fmt::Write as _;

use super::poly::PolyModel;
use super::report::{check_pair, difference, response_at};
use super::svd::singular_values;
use super::UncertaintyError;

/// One family of singular value curves (`sigma[f][k]`, the k-th largest at
/// `freqs_hz[f]`).
#[derive(Debug, Clone, PartialEq)]
pub struct SigmaCurves {
    /// Legend text.
    pub label: String,
    /// Whether to dash the lines (used for the uncertainties).
    pub dashed: bool,
    /// Frequencies in Hz, increasing and positive.
    pub freqs_hz: Vec<f64>,
    /// Singular values per frequency.
    pub sigma: Vec<Vec<f64>>,
}

/// Curves of `G_nominal` (solid) and of each `Delta = G_variant - G_nominal`
/// (dashed) on `freqs_hz`.
pub fn sigma_curves(
    nominal: (&str, &PolyModel),
    variants: &[(&str, &PolyModel)],
    freqs_hz: &[f64],
) -> Result<Vec<SigmaCurves>, UncertaintyError> {
    let n = nominal.1;
    n.validate()?;
    let gs = freqs_hz
        .iter()
        .map(|&f| response_at(n, f))
        .collect::<Result<Vec<_>, _>>()?;
    let mut out = vec![SigmaCurves {
        label: format!("G {}", nominal.0),
        dashed: false,
        freqs_hz: freqs_hz.to_vec(),
        sigma: gs.iter().map(singular_values).collect::<Result<_, _>>()?,
    }];
    for &(name, v) in variants {
        check_pair(nominal, (name, v))?;
        let mut sig = Vec::with_capacity(freqs_hz.len());
        for (&f, g) in freqs_hz.iter().zip(&gs) {
            sig.push(singular_values(&difference(&response_at(v, f)?, g))?);
        }
        out.push(SigmaCurves {
            label: format!("Delta {name}"),
            dashed: true,
            freqs_hz: freqs_hz.to_vec(),
            sigma: sig,
        });
    }
    Ok(out)
}

const W: f64 = 820.0;
const H: f64 = 520.0;
const LEFT: f64 = 80.0;
const RIGHT: f64 = 200.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 60.0;
/// Dynamic range shown below the largest value: smaller values (e.g. an exact
/// zero Delta) are clipped rather than stretching the axis.
const MAX_DECADES: f64 = 8.0;
const COLOURS: [&str; 8] = [
    "#1f4e9c", "#c0392b", "#27ae60", "#8e44ad", "#d35400", "#16a085", "#7f8c8d", "#b7950b",
];

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn tick_label(v: f64) -> String {
    if (1e-3..1e4).contains(&v) {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.0e}")
    }
}

/// SVG text of `curves`, with `band_hz` shaded when given. Non-positive or
/// non-finite values break a line instead of being drawn.
pub fn sigma_plot_svg(curves: &[SigmaCurves], band_hz: Option<(f64, f64)>, title: &str) -> String {
    let good = |x: f64| x.is_finite() && x > 0.0;
    let fs: Vec<f64> = curves
        .iter()
        .flat_map(|c| c.freqs_hz.iter().copied())
        .filter(|&f| good(f))
        .collect();
    let (mut fmin, mut fmax) = fs
        .iter()
        .fold((f64::INFINITY, 0.0_f64), |(a, b), &f| (a.min(f), b.max(f)));
    if fs.is_empty() {
        (fmin, fmax) = (0.1, 10.0);
    }
    if fmax <= fmin {
        (fmin, fmax) = (fmin / 2.0, fmax * 2.0);
    }
    let ymax_v = curves
        .iter()
        .flat_map(|c| c.sigma.iter().flatten().copied())
        .filter(|&x| good(x))
        .fold(0.0_f64, f64::max);
    let ymin_v = curves
        .iter()
        .flat_map(|c| c.sigma.iter().flatten().copied())
        .filter(|&x| good(x))
        .fold(f64::INFINITY, f64::min);
    let (ylo, yhi) = if ymax_v > 0.0 {
        let hi = ymax_v.log10().ceil();
        let lo = ymin_v.log10().floor().max(hi - MAX_DECADES);
        (lo, if hi > lo { hi } else { lo + 1.0 })
    } else {
        (-1.0, 1.0)
    };
    let (lx0, lx1) = (fmin.log10(), fmax.log10());
    let pw = W - LEFT - RIGHT;
    let ph = H - TOP - BOTTOM;
    let x_of = |f: f64| LEFT + (f.log10() - lx0) / (lx1 - lx0) * pw;
    let y_of = |v: f64| TOP + (yhi - v.log10()) / (yhi - ylo) * ph;

    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="{W}" height="{H}" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="22" text-anchor="middle" font-size="14">{}</text>"#,
        LEFT + pw / 2.0,
        escape(title)
    );
    if let Some((lo, hi)) = band_hz {
        let (a, b) = (lo.max(fmin), hi.min(fmax));
        if good(a) && b > a {
            let _ = writeln!(
                s,
                r##"<rect x="{:.2}" y="{TOP}" width="{:.2}" height="{ph}" fill="#f4d03f" fill-opacity="0.25"/>"##,
                x_of(a),
                x_of(b) - x_of(a)
            );
        }
    }
    // Grid: every m * 10^k in range on x, every decade on y.
    let few_decades = lx1 - lx0 < 1.0;
    for k in lx0.floor() as i32..=lx1.ceil() as i32 {
        for m in 1..10 {
            let f = f64::from(m) * 10f64.powi(k);
            if f < fmin * (1.0 - 1e-12) || f > fmax * (1.0 + 1e-12) {
                continue;
            }
            let x = x_of(f);
            let major = m == 1;
            let _ = writeln!(
                s,
                r##"<line x1="{x:.2}" y1="{TOP}" x2="{x:.2}" y2="{}" stroke="{}" stroke-width="1"/>"##,
                TOP + ph,
                if major { "#999" } else { "#ddd" }
            );
            if major || few_decades || m == 2 || m == 5 {
                let _ = writeln!(
                    s,
                    r#"<text x="{x:.2}" y="{}" text-anchor="middle">{}</text>"#,
                    TOP + ph + 16.0,
                    tick_label(f)
                );
            }
        }
    }
    for k in ylo as i32..=yhi as i32 {
        let v = 10f64.powi(k);
        let y = y_of(v);
        let _ = writeln!(
            s,
            r##"<line x1="{LEFT}" y1="{y:.2}" x2="{}" y2="{y:.2}" stroke="#bbb" stroke-width="1"/>"##,
            LEFT + pw
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{:.2}" text-anchor="end">{}</text>"#,
            LEFT - 6.0,
            y + 4.0,
            tick_label(v)
        );
    }
    let _ = writeln!(
        s,
        r#"<rect x="{LEFT}" y="{TOP}" width="{pw}" height="{ph}" fill="none" stroke="black"/>"#
    );
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">Frequency [Hz]</text>"#,
        LEFT + pw / 2.0,
        H - 18.0
    );
    let _ = writeln!(
        s,
        r#"<text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">Singular values</text>"#,
        TOP + ph / 2.0,
        TOP + ph / 2.0
    );
    let floor = 10f64.powf(ylo);
    for (ci, c) in curves.iter().enumerate() {
        let colour = COLOURS[ci % COLOURS.len()];
        let dash = if c.dashed { r#" stroke-dasharray="6 4""# } else { "" };
        let nsv = c.sigma.iter().map(Vec::len).max().unwrap_or(0);
        for k in 0..nsv {
            let mut segments: Vec<Vec<(f64, f64)>> = vec![vec![]];
            for (&f, row) in c.freqs_hz.iter().zip(&c.sigma) {
                match row.get(k) {
                    Some(&v) if good(f) && good(v) && v >= floor && f >= fmin && f <= fmax => {
                        if let Some(seg) = segments.last_mut() {
                            seg.push((x_of(f), y_of(v)));
                        }
                    }
                    _ => segments.push(vec![]),
                }
            }
            for seg in segments.iter().filter(|g| !g.is_empty()) {
                let pts: Vec<String> = seg.iter().map(|(x, y)| format!("{x:.2},{y:.2}")).collect();
                let _ = writeln!(
                    s,
                    r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1.5"{dash}/>"#,
                    pts.join(" ")
                );
            }
        }
        let ly = TOP + 10.0 + 20.0 * ci as f64;
        let lx = LEFT + pw + 14.0;
        let _ = writeln!(
            s,
            r#"<line x1="{lx}" y1="{ly}" x2="{}" y2="{ly}" stroke="{colour}" stroke-width="2"{dash}/><text x="{}" y="{}">{}</text>"#,
            lx + 26.0,
            lx + 32.0,
            ly + 4.0,
            escape(&c.label)
        );
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::Poly;

    fn fir_gain(g: f64) -> PolyModel {
        PolyModel {
            poly: Poly {
                ny: 1,
                nu: 1,
                a: vec![],
                b: vec![vec![g]],
                b_first_lag: 0,
            },
            sample_rate_hz: 100.0,
            outputs: vec![crate::ident::Output::LatLeft],
            input_names: vec!["a".into()],
        }
    }

    #[test]
    fn curves_hold_the_known_singular_values() {
        // Static gains: sigma(G) = 2 and sigma(Delta) = |2.5 - 2| = 0.5 everywhere.
        let c = sigma_curves(("n", &fir_gain(2.0)), &[("v", &fir_gain(2.5))], &[0.5, 1.0, 2.0]).unwrap();
        assert_eq!(c.len(), 2);
        assert!(c[0].sigma.iter().all(|r| (r[0] - 2.0).abs() < 1e-12));
        assert!(c[1].sigma.iter().all(|r| (r[0] - 0.5).abs() < 1e-12));
        assert!(c[1].dashed && !c[0].dashed);
    }

    #[test]
    fn svg_places_points_on_log_axes() {
        // Two points at f = 0.1 and 10 Hz, values 1 and 100: the axes span
        // exactly those decades, so the points sit on the plot's corners.
        let c = SigmaCurves {
            label: "G <a&b>".into(),
            dashed: false,
            freqs_hz: vec![0.1, 10.0],
            sigma: vec![vec![1.0], vec![100.0]],
        };
        let svg = sigma_plot_svg(&[c], Some((0.9, 1.85)), "test");
        let (x0, x1) = (LEFT, W - RIGHT);
        let (ytop, ybot) = (TOP, H - BOTTOM);
        let want = format!("{x0:.2},{ybot:.2} {x1:.2},{ytop:.2}");
        assert!(svg.contains(&want), "missing {want} in\n{svg}");
        assert!(svg.contains("G &lt;a&amp;b&gt;"));
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<polyline").count(), 1);
        assert_eq!(svg.matches("fill-opacity").count(), 1);
    }

    #[test]
    fn zero_values_break_lines_instead_of_plotting() {
        let c = SigmaCurves {
            label: "Delta".into(),
            dashed: true,
            freqs_hz: vec![1.0, 2.0, 3.0, 4.0, 5.0],
            sigma: vec![vec![1.0], vec![2.0], vec![0.0], vec![3.0], vec![4.0]],
        };
        let svg = sigma_plot_svg(&[c], None, "t");
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(!svg.contains("NaN") && !svg.contains("inf"));
    }
}
