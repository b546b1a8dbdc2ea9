//! The night's self-contained HTML page (no external assets, no script):
//! per line the fused profile with its defects marked, the segment SDs
//! along the line, and the trend per segment; the runs with their masked
//! shares and positioning corrections; the files that could not be used.
//!
//! Layer: workflows (nightly). May import `report::svg` (plots) and its siblings; nothing
//! above.

use super::select::PerFused;
use super::{Coverage, Limits, Night, GAUGE_NOTE, SD_PARAMS};
use crate::report::svg::{escape, LinePlot, Marker, Series};
use std::fmt::Write;

const STYLE: &str = "body{font-family:sans-serif;margin:2em;max-width:75em}\
table{border-collapse:collapse;margin:0.5em 0 1.5em}\
td,th{border:1px solid #bbb;padding:0.2em 0.6em;text-align:right}\
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}\
h2{border-bottom:1px solid #888;margin-top:2em}figure{margin:0.5em 0}";

fn num(v: f64, decimals: usize) -> String {
    if v.is_finite() {
        format!("{v:.decimals$}")
    } else {
        "-".into()
    }
}

/// Step series over segments: `(start, v), (end, v)` per segment, broken
/// between segments that do not touch.
fn steps(label: &str, segs: &[(f64, f64, f64)]) -> Series {
    let (mut x, mut y) = (Vec::new(), Vec::new());
    let mut last_end = f64::NAN;
    for &(s, e, v) in segs {
        if last_end.is_finite() && (s - last_end).abs() > 1e-6 {
            x.push(s);
            y.push(f64::NAN);
        }
        x.extend([s, e]);
        y.extend([v, v]);
        last_end = e;
    }
    Series {
        label: label.into(),
        x,
        y,
        color: None,
    }
}

/// Graded and masked length in words.
fn coverage_text(c: &Coverage) -> String {
    format!(
        "Graded {:.0} m of track ({} segments), estimated {:.0} m; {:.1} % of the samples masked \
         ({:.0} of {:.0} pass-metres).",
        c.graded_m,
        c.segments_graded,
        c.covered_m,
        100.0 * c.masked_share(),
        c.masked_pass_m,
        c.masked_pass_m + c.estimated_pass_m
    )
}

pub fn night_html(night: &Night, _limits: &Limits, dx: f64, geo_notes: &[String]) -> String {
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>Nightly assessment {d}</title>\
         <style>{STYLE}</style></head><body><h1>Nightly assessment {d}</h1>",
        d = escape(&night.date)
    );
    let defects: usize = night.lines.iter().map(|l| l.defects.len()).sum();
    let _ = write!(
        h,
        "<p>{} runs used, {} files not used, {} lines, {} defects{}.</p><p><em>{}</em></p>",
        night.runs.len(),
        night.failed.len(),
        night.lines.len(),
        defects,
        night
            .previous_night
            .as_ref()
            .map_or(String::from("; no earlier night to compare"), |p| format!(
                "; compared with {}",
                escape(p)
            )),
        escape(GAUGE_NOTE)
    );
    if let Some(why) = &night.nothing_graded {
        let _ = write!(
            h,
            "<p style=\"color:#b00;font-weight:bold\">Nothing graded: {}. This night is no all-clear.</p>",
            escape(why)
        );
    }
    let _ = write!(h, "<p>{}</p>", coverage_text(&night.coverage));
    for l in &night.lines {
        let _ = write!(h, "<h2>Line {}</h2>", escape(&super::line_label(&l.line, &l.track)));
        let _ = write!(
            h,
            "<p>{} passes; defect limits of the {:.0} km/h speed band (median run speed). {}</p>",
            l.runs.len(),
            l.speed_kmh,
            coverage_text(&l.coverage)
        );
        let f = &l.fused;
        let x: Vec<f64> = (0..f.passes.len()).map(|i| (f.k0 + i as i64) as f64 * dx).collect();
        let mut plot = LinePlot::new("Fused profile", "chainage (m)", "mm");
        let what = PerFused {
            lat_left: "lateral left",
            vert_left: "vertical left",
            level: "cross level",
        };
        for (o, (c, what)) in PerFused::CHANNEL.zip(what).iter() {
            plot.series.push(Series {
                label: format!("{} ({what})", o.symbol()),
                x: x.clone(),
                y: f.values[*c].clone(),
                color: None,
            });
        }
        for d in &l.defects {
            // the alignment defects are drawn on I_ll, the level ones on I_vl
            let ch = PerFused::CHANNEL;
            let c = if d.parameter.is_alignment() {
                ch.lat_left
            } else {
                ch.vert_left
            };
            let i = ((d.peak_m / dx).round() as i64 - f.k0).clamp(0, f.passes.len().saturating_sub(1) as i64) as usize;
            plot.markers.push(Marker {
                x: d.peak_m,
                y: f.values[c].get(i).copied().unwrap_or(d.peak_mm),
                label: if d.growth_mm_per_day.is_finite() {
                    format!(
                        "{} {} {:.1} mm at {:.1} m ({}, {:+.2} mm/day)",
                        d.limit_class, d.parameter, d.peak_mm, d.peak_m, d.status, d.growth_mm_per_day
                    )
                } else {
                    format!(
                        "{} {} {:.1} mm at {:.1} m ({})",
                        d.limit_class, d.parameter, d.peak_mm, d.peak_m, d.status
                    )
                },
            });
        }
        let _ = write!(h, "<figure>{}</figure>", plot.to_svg());
        let mut sd_plot = LinePlot::new("Segment standard deviation in D1", "chainage (m)", "mm (twist mm/m)");
        let mut rate_plot = LinePlot::new("Degradation rate per segment", "chainage (m)", "mm per day");
        for (k, p) in SD_PARAMS.iter().enumerate() {
            let s: Vec<(f64, f64, f64)> = l.segments.iter().map(|s| (s.start_m, s.end_m, s.sd[k])).collect();
            sd_plot.series.push(steps(p, &s));
            let r: Vec<(f64, f64, f64)> = l.segments.iter().map(|s| (s.start_m, s.end_m, s.rate[k])).collect();
            rate_plot.series.push(steps(p, &r));
        }
        let _ = write!(h, "<figure>{}</figure>", sd_plot.to_svg());
        if l.segments.iter().any(|s| s.rate.iter().any(|r| r.is_finite())) {
            let _ = write!(h, "<figure>{}</figure>", rate_plot.to_svg());
        } else {
            h.push_str("<p>No trend yet: this is the first night with these segments.</p>");
        }
        h.push_str("<table><tr><th>segment (m)</th>");
        for p in SD_PARAMS {
            let _ = write!(h, "<th>{p} SD</th><th>class</th><th>change</th>");
        }
        h.push_str("<th>overall</th></tr>");
        for s in &l.segments {
            let _ = write!(h, "<tr><td>{:.0}-{:.0}</td>", s.start_m, s.end_m);
            for k in 0..4 {
                let _ = write!(
                    h,
                    "<td>{}</td><td>{}</td><td>{}</td>",
                    num(s.sd[k], 2),
                    s.class[k],
                    num(s.d_sd[k], 2)
                );
            }
            let _ = write!(h, "<td>{}</td></tr>", s.overall);
        }
        h.push_str("</table>");
        if !l.defects.is_empty() {
            h.push_str("<table><tr><th>parameter</th><th>from (m)</th><th>to (m)</th><th>peak (m)</th><th>peak (mm)</th><th>standard error (mm)</th><th>class</th><th>passes seen</th><th>status</th><th>growth (mm/day)</th><th>growing beyond (mm)</th><th>first seen</th></tr>");
            for d in &l.defects {
                let _ = write!(
                    h,
                    "<tr><td>{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{}</td><td>{}</td><td>{}/{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                    d.parameter, d.start_m, d.end_m, d.peak_m, d.peak_mm, num(d.peak_se_mm, 2), d.limit_class, d.passes_seen, d.passes, d.status,
                    num(d.growth_mm_per_day, 2), num(d.growth_threshold_mm, 2), escape(&d.first_seen)
                );
            }
            h.push_str(
                "</table><p>Growing: |peak| rose since the previous night by more than \"growing beyond\": the two \
                 nights' combined standard error of the peak times a coverage factor (2 by default), never below a \
                 floor for the errors all of a night's passes share (1 mm by default). A night without a standard \
                 error (a single pass) takes a single pass's typical error.</p>",
            );
        }
        h.push_str("<table><tr><th>run</th><th>masked</th><th>offset (m)</th><th>scale</th><th>sigma I_ll / I_vl / I_e (mm)</th></tr>");
        for (j, &ri) in l.runs.iter().enumerate() {
            let r = &night.runs[ri];
            let c = &l.corrections[j];
            let s = &l.sigmas[j];
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{:.1} %</td><td>{:.2}</td><td>{:.5}</td><td>{} / {} / {}</td></tr>",
                escape(&r.id),
                100.0 * r.counts.share(),
                c.offset_m,
                c.scale,
                num(s[0], 2),
                num(s[1], 2),
                num(s[2], 2)
            );
        }
        h.push_str("</table>");
    }
    if !night.vanished.is_empty() {
        h.push_str("<h2>Vanished since the previous night</h2><table><tr><th>line</th><th>parameter</th><th>from (m)</th><th>to (m)</th><th>peak (mm)</th></tr>");
        for d in &night.vanished {
            let _ = write!(
                h,
                "<tr><td>{}</td><td>{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td></tr>",
                escape(&d.line),
                d.parameter,
                d.start_m,
                d.end_m,
                d.peak_mm
            );
        }
        h.push_str("</table>");
    }
    h.push_str("<h2>Files not used</h2>");
    if night.failed.is_empty() {
        h.push_str("<p>None.</p>");
    } else {
        h.push_str("<table><tr><th>file</th><th>reason</th></tr>");
        for f in &night.failed {
            let _ = write!(
                h,
                "<tr><td>{}</td><td style=\"text-align:left\">{}</td></tr>",
                escape(&f.path.display().to_string()),
                escape(&f.reason)
            );
        }
        h.push_str("</table>");
    }
    let notes: Vec<&String> = night.notes.iter().chain(geo_notes).collect();
    if !notes.is_empty() {
        h.push_str("<h2>Notes</h2><ul>");
        for n in notes {
            let _ = write!(h, "<li>{}</li>", escape(n));
        }
        h.push_str("</ul>");
    }
    h.push_str("</body></html>\n");
    h
}
