//! Self-contained HTML validation page (no external assets, no script):
//! per channel, actual against estimate and the error with its acceptable
//! band (as thesis Figures 3.15-3.20), the metrics, the warning table with
//! its grey zone, and the warning test's operating curve.
//!
//! Layer: presentation of the analysis layer's results (beside `assess`,
//! which it reads; nothing imports it but the command line). May import
//! `assess` and `report::svg`; holds no domain constant of its own.

use std::collections::BTreeMap;
use std::fmt::Write;

use super::svg::{escape, LinePlot, Marker, Series, Shade};
use crate::assess::metrics::Metrics;
use crate::assess::report::ValidationReport;
use crate::assess::warning::{WarningReport, OPERATING_CURVE_TENTHS};
use crate::ident::Output;
// The series and the acceptable bands are the analysis layer's: their old
// paths here keep working.
pub use crate::assess::validate::{thesis_acceptable_mm, ChannelSeries};

/// At most this many "error outside the band" markers per plot.
const MAX_MARKERS: usize = 60;

const STYLE: &str = "body{font-family:sans-serif;margin:2em;max-width:70em}\
table{border-collapse:collapse;margin:0.5em 0 1.5em}\
td,th{border:1px solid #bbb;padding:0.2em 0.6em;text-align:right}\
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}\
h2{border-bottom:1px solid #888;margin-top:2em}figure{margin:0.5em 0}";

/// The page. Channels of the report without series get tables only.
pub fn validation_html(report: &ValidationReport, series: &BTreeMap<Output, ChannelSeries>) -> String {
    let mut h = String::new();
    // writing into a String cannot fail
    let _ = write!(
        h,
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>Validation of {}</title><style>{STYLE}</style></head><body>",
        escape(&report.model)
    );
    let _ = write!(
        h,
        "<h1>Validation of {}</h1><p>Chainage {:.1} to {:.1} m. Data: {}.</p>",
        escape(&report.model),
        report.from_m,
        report.to_m,
        escape(&report.data.join(", "))
    );
    for (output, ch) in &report.channels {
        let name = output.symbol();
        let _ = write!(h, "<h2>{}</h2>", escape(name));
        if let Some(s) = series.get(output) {
            h.push_str(&plots(name, s));
        }
        h.push_str(&metrics_table(&[
            ("broadband", &ch.broadband),
            ("D1 (3-25 m)", &ch.d1),
            ("D2 (25-70 m)", &ch.d2),
        ]));
        h.push_str(&warning_table(&ch.warning));
        let _ = write!(
            h,
            "<figure>{}</figure>",
            operating_curve_plot(name, &ch.warning).to_svg()
        );
    }
    h.push_str("</body></html>");
    h
}

fn plots(name: &str, s: &ChannelSeries) -> String {
    let n = s.x_m.len().min(s.actual.len()).min(s.estimate.len());
    let x = s.x_m[..n].to_vec();
    let err: Vec<f64> = (0..n).map(|i| s.actual[i] - s.estimate[i]).collect();
    let mut both = LinePlot::new(
        &format!("{name}: actual and estimate"),
        "chainage [m]",
        "irregularity [mm]",
    );
    both.series.push(Series {
        label: "actual".into(),
        x: x.clone(),
        y: s.actual[..n].to_vec(),
        color: Some("#1f77b4".into()),
    });
    both.series.push(Series {
        label: "estimate".into(),
        x: x.clone(),
        y: s.estimate[..n].to_vec(),
        color: Some("#d62728".into()),
    });
    let mut e = LinePlot::new(
        &format!("{name}: error (actual - estimate)"),
        "chainage [m]",
        "error [mm]",
    );
    if let Some(a) = s.acceptable_mm {
        e.shade = Some(Shade {
            lo: -a,
            hi: a,
            label: format!("acceptable +/-{a} mm"),
        });
        e.markers = outside_band(&x, &err, a);
    }
    e.series.push(Series {
        label: "error".into(),
        x,
        y: err,
        color: Some("#333".into()),
    });
    format!("<figure>{}</figure><figure>{}</figure>", both.to_svg(), e.to_svg())
}

/// Peak of each excursion of |error| beyond the band, the largest first.
fn outside_band(x: &[f64], err: &[f64], band: f64) -> Vec<Marker> {
    let mut peaks: Vec<(f64, f64)> = Vec::new();
    let mut current: Option<(f64, f64)> = None;
    for (xi, e) in x.iter().zip(err) {
        if e.abs() > band {
            current = match current {
                Some(c) if c.1.abs() >= e.abs() => Some(c),
                _ => Some((*xi, *e)),
            };
        } else if let Some(c) = current.take() {
            peaks.push(c);
        }
    }
    peaks.extend(current);
    peaks.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
    peaks
        .into_iter()
        .take(MAX_MARKERS)
        .map(|(x, y)| Marker {
            x,
            y,
            label: format!("{y:.2} mm at {x:.1} m"),
        })
        .collect()
}

fn cell(v: f64, decimals: usize) -> String {
    if v.is_finite() {
        format!("{v:.decimals$}")
    } else {
        "&ndash;".to_string()
    }
}

fn metrics_table(rows: &[(&str, &Metrics)]) -> String {
    let mut t = String::from(
        "<table><tr><th>band</th><th>RMS [mm]</th><th>resolution [mm]</th><th>range [mm]</th>\
         <th>resolving power</th><th>fit [%]</th><th>correlation</th><th>lag [m]</th></tr>",
    );
    for (name, m) in rows {
        let _ = write!(
            t,
            "<tr><td>{name}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            cell(m.rms_mm, 3),
            cell(m.resolution_mm, 3),
            cell(m.range_mm, 2),
            cell(m.resolving_power, 3),
            cell(m.fit_percent, 1),
            cell(m.correlation, 3),
            cell(m.lag_m, 2)
        );
    }
    t.push_str("</table>");
    t
}

/// Recall against the false-warning rate as the warning threshold moves
/// (abnormality stays judged at the channel's threshold), each point with
/// its warning threshold as tooltip; the diagonal is what warning at random
/// gives.
fn operating_curve_plot(name: &str, w: &WarningReport) -> LinePlot {
    let mut p = LinePlot::new(
        &format!("{name}: operating curve (warning threshold moved)"),
        "false-warning rate (warned / normal slots)",
        "recall (warned / abnormal slots)",
    );
    p.width = 420.0;
    p.height = 360.0;
    p.series.push(Series {
        label: "chance".into(),
        x: vec![0.0, 1.0],
        y: vec![0.0, 1.0],
        color: Some("#bbb".into()),
    });
    let c = &w.operating_curve;
    p.series.push(Series {
        label: "estimate".into(),
        x: c.iter().map(|o| o.false_rate).collect(),
        y: c.iter().map(|o| o.recall).collect(),
        color: Some("#d62728".into()),
    });
    // the rows follow OPERATING_CURVE_TENTHS; ten tenths is the threshold
    p.markers = OPERATING_CURVE_TENTHS
        .zip(c)
        .map(|(k, o)| Marker {
            x: o.false_rate,
            y: o.recall,
            label: format!(
                "warning at {} mm{}: recall {}, false warnings {}",
                o.threshold_mm,
                if k == 10 { " (the threshold)" } else { "" },
                cell(o.recall, 3),
                cell(o.false_rate, 3)
            ),
        })
        .collect();
    p
}

fn warning_table(report: &WarningReport) -> String {
    let w = &report.table;
    let g = &report.grey_zone;
    let pct = |a: usize, b: usize| cell(100.0 * a as f64 / b as f64, 1);
    let (nw, wa) = (w.tn + w.fn_, w.tp + w.fp);
    format!(
        "<table><tr><th>warning test: &plusmn;{} mm, {} s slots</th><th>no warning</th><th>warning</th></tr>\
         <tr><td>normal</td><td>{} ({} %)</td><td>{} ({} %)</td></tr>\
         <tr><td>abnormal</td><td>{} ({} %)</td><td>{} ({} %)</td></tr>\
         <tr><td>subtotal</td><td>{} ({} %)</td><td>{} ({} %)</td></tr>\
         <tr><td>type 1 / type 2 / reliability / recall</td><td colspan=\"2\">{} / {} / {} / {}</td></tr>\
         <tr><td>grey zone, margin {} %: recall of slots with true peak &ge; {} mm</td><td colspan=\"2\">{} of {} slots</td></tr>\
         <tr><td>grey zone: false warnings among slots with true peak &lt; {} mm</td><td colspan=\"2\">{} of {} slots</td></tr></table>",
        w.threshold_mm,
        w.slot_s,
        w.tn,
        pct(w.tn, nw),
        w.fp,
        pct(w.fp, wa),
        w.fn_,
        pct(w.fn_, nw),
        w.tp,
        pct(w.tp, wa),
        nw,
        pct(nw, w.slots),
        wa,
        pct(wa, w.slots),
        cell(w.type1_rate, 3),
        cell(w.type2_rate, 3),
        cell(w.reliability, 3),
        cell(w.recall, 3),
        cell(100.0 * g.margin, 0),
        cell((1.0 + g.margin) * w.threshold_mm, 2),
        cell(g.recall_above, 3),
        g.slots_above,
        cell((1.0 - g.margin) * w.threshold_mm, 2),
        cell(g.false_rate_below, 3),
        g.slots_below
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assess::report::channel_report;
    use crate::assess::warning::{Slot, DEFAULT_GREY_MARGIN};
    use std::f64::consts::TAU;

    #[test]
    fn page_is_self_contained_and_shows_each_channel() {
        let dx = 0.25;
        let n = 2000;
        let x: Vec<f64> = (0..n).map(|i| 8000.0 + i as f64 * dx).collect();
        let wave = |x: f64| 8.0 * (TAU * x / 12.0).sin() + 3.0 * (TAU * x / 17.3).sin();
        let a: Vec<f64> = x.iter().map(|x| wave(*x)).collect();
        // estimate 5 % small and 4 m late, first samples masked
        let e: Vec<f64> = x
            .iter()
            .enumerate()
            .map(|(i, x)| if i < 40 { f64::NAN } else { 0.95 * wave(x - 4.0) })
            .collect();
        // 0.25 s at 20 m/s on a 0.25 m step
        let slot = Slot::from_time(0.25, 80.0).unwrap();
        let mut channels = BTreeMap::new();
        let mut series = BTreeMap::new();
        for o in [Output::Level, Output::LatLeft] {
            channels.insert(o, channel_report(&a, &e, dx, slot, 8.0, DEFAULT_GREY_MARGIN).unwrap());
        }
        series.insert(
            Output::LatLeft,
            ChannelSeries {
                x_m: x.clone(),
                actual: a.clone(),
                estimate: e.clone(),
                slots: slot.ranges(n).collect(),
                acceptable_mm: thesis_acceptable_mm(Output::LatLeft),
            },
        );
        let rep = ValidationReport {
            model: "model <v1>".into(),
            data: vec!["a.parquet".into()],
            from_m: 8000.0,
            to_m: 8500.0,
            channels,
        };
        let html = validation_html(&rep, &series);
        assert!(html.starts_with("<!DOCTYPE html>") && html.ends_with("</html>"));
        assert!(html.contains("<h2>I_e</h2>") && html.contains("<h2>I_ll</h2>"));
        assert!(html.contains("model &lt;v1&gt;"));
        // only I_ll has series: two plots; every channel has its operating curve
        assert_eq!(html.matches("<svg").count(), 4);
        assert_eq!(html.matches("operating curve (warning threshold moved)").count(), 2);
        assert!(html.contains("class=\"shade\"") && html.contains("class=\"marker\""));
        for bad in ["<script", "src=", "href=", "@import", "url("] {
            assert!(!html.contains(bad), "{bad}");
        }
        let ch = &rep.channels[&Output::LatLeft];
        assert!((ch.broadband.lag_m - 4.0).abs() < 0.02, "{}", ch.broadband.lag_m);
        assert!(html.contains(&format!("<td>{:.2}</td>", ch.broadband.lag_m)));
        assert!(html.contains(&format!("<td>{:.3}</td>", ch.broadband.rms_mm)));
        assert!(html.contains(&format!("{} (", ch.warning.table.tp)));
        // the grey zone beside the table, its counts as the report has them
        // (5 m slots on these waves peak between about 5 and 11 mm: slots on
        // both sides of the 8 mm threshold's grey zone)
        let g = &ch.warning.grey_zone;
        assert!(g.slots_above > 0 && g.slots_below > 0, "{g:?}");
        assert!(html.contains(&format!(
            "{:.3} of {} slots</td></tr><tr><td>grey zone: false warnings",
            g.recall_above, g.slots_above
        )));
        assert!(html.contains(&format!(
            "{:.3} of {} slots</td></tr></table>",
            g.false_rate_below, g.slots_below
        )));
        assert!(html.contains("&ge; 9.60 mm") && html.contains("&lt; 6.40 mm"));
        // one marker per row of the curve, the threshold's own named
        assert!(html.contains("warning at 8 mm (the threshold): recall"));
        assert!(html.contains("warning at 4 mm: recall") && html.contains("warning at 16 mm: recall"));
        assert_eq!(html.matches("<title>warning at ").count(), 2 * 16);
    }

    #[test]
    fn an_empty_grey_zone_reads_as_undefined() {
        use crate::assess::warning::SlotPeak;
        // true peaks 5.5 and 9 mm at a 5 mm threshold: one slot above,
        // none below 4 mm
        let peaks = [(5.5, 1.0), (9.0, 6.0)].map(|(actual, estimate)| SlotPeak { actual, estimate });
        let w = WarningReport::from_peaks(&peaks, 0.25, 5.0, 0.2).unwrap();
        let t = warning_table(&w);
        assert!(
            t.contains("margin 20 %") && t.contains("&ge; 6.00 mm") && t.contains("&lt; 4.00 mm"),
            "{t}"
        );
        assert!(
            t.contains("1.000 of 1 slots") && t.contains("&ndash; of 0 slots"),
            "{t}"
        );
        // no normal slot: every false rate is undefined, so no point is drawn
        let svg = operating_curve_plot("I_vl", &w).to_svg();
        assert_eq!(svg.matches("class=\"marker\"").count(), 0);
    }

    #[test]
    fn excursions_give_one_marker_each() {
        let x: Vec<f64> = (0..10).map(|i| i as f64).collect();
        let err = [0.0, 5.0, 6.0, 1.0, -9.0, 0.0, 0.0, 4.5, 4.6, 4.2];
        let m = outside_band(&x, &err, 4.0);
        let got: Vec<(f64, f64)> = m.iter().map(|m| (m.x, m.y)).collect();
        assert_eq!(got, [(4.0, -9.0), (2.0, 6.0), (8.0, 4.6)]);
    }
}
