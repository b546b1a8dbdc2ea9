//! The Validation report (DESIGN.md, "Validation report", contract) and a
//! plain-text comparison with the thesis's Tables 3.3, 3.4 and 3.6-3.8.
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use std::collections::BTreeMap;
use std::fmt::Write;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::metrics::{en_band_masked, metrics, Metrics, MetricsError, DEFAULT_MAX_LAG_M};
use super::warning::{slot_peaks, Slot, WarningError, WarningReport, GREY_FALSE_RATE_GOAL, GREY_RECALL_GOAL};
use crate::ident::Output;
use crate::track::bands::Band;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum ReportError {
    #[error("{band} metrics: {source}")]
    Metrics { band: &'static str, source: MetricsError },
    #[error("warning test: {0}")]
    Warning(#[from] WarningError),
}

/// `validate --json` output. Unknown keys are ignored on reading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationReport {
    pub model: String,
    pub data: Vec<String>,
    pub from_m: f64,
    pub to_m: f64,
    /// Keyed by output, written by its name (`I_ll`, `I_vl`, `I_e`, ...).
    pub channels: BTreeMap<Output, ChannelReport>,
}

/// Figures of one output channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelReport {
    pub broadband: Metrics,
    pub d1: Metrics,
    pub d2: Metrics,
    /// The thesis's warning table, its grey zone and operating curve.
    pub warning: WarningReport,
}

/// One run of one channel as scored: truth and estimate at the run's own
/// sample positions (uniform in time), the mean distance between them, and
/// the run's warning slot.
#[derive(Debug, Clone, Copy)]
pub struct RunPair<'a> {
    pub actual: &'a [f64],
    /// NaN where masked.
    pub estimate: &'a [f64],
    /// Mean sample spacing, m: the run's length over its sample steps.
    pub step_m: f64,
    pub slot: Slot,
}

/// NaN samples laid between runs when they are scored as one sequence: more
/// than the lag search reaches at the finest spacing, so that no shifted
/// pair mixes two runs.
pub fn run_gap(runs: &[RunPair]) -> usize {
    let finest = runs.iter().map(|r| r.step_m).fold(f64::INFINITY, f64::min);
    if finest.is_finite() && finest > 0.0 {
        (DEFAULT_MAX_LAG_M / finest).ceil() as usize + 1
    } else {
        0
    }
}

/// The parts laid end to end with `gap` NaN samples between them.
pub fn join_runs<'a>(parts: impl IntoIterator<Item = &'a [f64]>, gap: usize) -> Vec<f64> {
    let mut out = Vec::new();
    for (k, p) in parts.into_iter().enumerate() {
        if k > 0 {
            out.extend(std::iter::repeat_n(f64::NAN, gap));
        }
        out.extend_from_slice(p);
    }
    out
}

/// [`channel_report_runs`] of a single run.
pub fn channel_report(
    actual: &[f64],
    estimate: &[f64],
    dx_m: f64,
    slot: Slot,
    threshold_mm: f64,
    grey_margin: f64,
) -> Result<ChannelReport, ReportError> {
    let run = RunPair {
        actual,
        estimate,
        step_m: dx_m,
        slot,
    };
    channel_report_runs(&[run], threshold_mm, grey_margin)
}

/// Report of one channel over runs scored at their own samples: metrics on
/// the signals as given and after the D1 and D2 band filters, and the
/// warning test on the signals as given, with its grey zone of
/// `grey_margin` (a fraction of the threshold, 0 < margin < 1; see
/// [`crate::assess::warning::GreyZone`]) and its operating curve.
///
/// The band filters are defined in distance, while a run's samples are
/// uniform in time, `speed / rate` apart. Each run is filtered on its own
/// sample sequence taken as uniform at the run's mean spacing, with both
/// signals masked wherever either is (gaps bridged alike, masked samples
/// kept masked). That is the exact band filter when the run's speed is
/// constant, whatever the speeds of the other runs. Where the speed varies
/// along a run it is a filter in time whose band edges follow the local
/// speed: a 3 m edge sits at `3 v / v_mean` m, +/-15 % for a speed wandering
/// +/-15 %. Truth and estimate still pass through the same filter, so the
/// band-filtered error is the error's own; only the band's edges move.
/// Interpolating onto a uniform grid instead would smooth the truth, which
/// the comparison must not do.
///
/// Every figure pools the runs' sample pairs. The lag is searched in whole
/// sample shifts over the runs laid end to end and converted to metres at
/// the mean spacing of all the runs: exact for runs at one speed, and for
/// runs at different speeds a shift in samples, hence an average over the
/// runs' spacings. Warning slots are cut per run, each of its own length in
/// samples, and their peaks pooled for the table, the grey zone and the
/// curve.
pub fn channel_report_runs(
    runs: &[RunPair],
    threshold_mm: f64,
    grey_margin: f64,
) -> Result<ChannelReport, ReportError> {
    // both signals masked where either is, so the gap bridging is the same
    // for both and the band-filtered error stays the error's own
    let both = |s: &[f64], t: &[f64]| -> Vec<f64> {
        s.iter()
            .zip(t)
            .map(|(x, y)| if y.is_finite() { *x } else { f64::NAN })
            .collect()
    };
    // per band (D1, D2): each run's filtered truth and estimate
    let mut band_a: [Vec<Vec<f64>>; 2] = Default::default();
    let mut band_e: [Vec<Vec<f64>>; 2] = Default::default();
    let mut peaks = Vec::new();
    let (mut span, mut steps) = (0.0, 0usize);
    for r in runs {
        if r.actual.len() != r.estimate.len() {
            let source = MetricsError::LengthMismatch {
                actual: r.actual.len(),
                estimate: r.estimate.len(),
            };
            return Err(ReportError::Metrics {
                band: "broadband",
                source,
            });
        }
        if !(r.step_m > 0.0 && r.step_m.is_finite()) {
            let source = MetricsError::BadStep(r.step_m);
            return Err(ReportError::Metrics {
                band: "broadband",
                source,
            });
        }
        let (am, em) = (both(r.actual, r.estimate), both(r.estimate, r.actual));
        for (k, b) in [Band::D1, Band::D2].into_iter().enumerate() {
            band_a[k].push(en_band_masked(&am, r.step_m, b));
            band_e[k].push(en_band_masked(&em, r.step_m, b));
        }
        peaks.extend(slot_peaks(r.actual, r.estimate, r.slot)?);
        let n = r.actual.len().saturating_sub(1);
        span += r.step_m * n as f64;
        steps += n;
    }
    let gap = run_gap(runs);
    let dx_m = if steps > 0 {
        span / steps as f64
    } else {
        runs.first().map_or(f64::NAN, |r| r.step_m)
    };
    let m = |band: &'static str, a: Vec<f64>, e: Vec<f64>| {
        metrics(&a, &e, dx_m).map_err(|source| ReportError::Metrics { band, source })
    };
    let joined = |parts: &[Vec<f64>]| join_runs(parts.iter().map(|p| p.as_slice()), gap);
    let broadband = m(
        "broadband",
        join_runs(runs.iter().map(|r| r.actual), gap),
        join_runs(runs.iter().map(|r| r.estimate), gap),
    )?;
    let d1 = m("d1", joined(&band_a[0]), joined(&band_e[0]))?;
    let d2 = m("d2", joined(&band_a[1]), joined(&band_e[1]))?;
    let slot_s = runs.first().map_or(f64::NAN, |r| r.slot.seconds);
    Ok(ChannelReport {
        broadband,
        d1,
        d2,
        warning: WarningReport::from_peaks(&peaks, slot_s, threshold_mm, grey_margin)?,
    })
}

/// The thesis's figures for one channel (Tables 3.3, 3.4, 3.6-3.8).
struct ThesisChannel {
    output: Output,
    label: &'static str,
    /// Table 3.3, validation column.
    rms_validation: f64,
    /// Table 3.3, "resulting model" column: Table 3.4's resolution is twice
    /// this one (0.948 x 2 = 1.896), not twice the validation figure.
    rms_model: f64,
    range: f64,
    resolution: f64,
    resolving_power: f64,
    table: &'static str,
    threshold: f64,
    /// tn, fp, fn, tp.
    counts: [usize; 4],
    /// As printed: normal/no warning, normal/warning, abnormal/no warning,
    /// abnormal/warning, subtotal no warning, subtotal warning (%).
    printed: [f64; 6],
}

const THESIS: [ThesisChannel; 3] = [
    ThesisChannel {
        output: Output::LatLeft,
        label: "lateral",
        rms_validation: 1.070,
        rms_model: 0.948,
        range: 18.0,
        resolution: 1.896,
        resolving_power: 9.494,
        table: "3.6",
        threshold: 3.0,
        counts: [371, 4, 7, 18],
        printed: [98.1, 18.2, 1.9, 81.8, 94.5, 5.5],
    },
    ThesisChannel {
        output: Output::VertLeft,
        label: "vertical",
        rms_validation: 1.336,
        rms_model: 1.336,
        range: 30.0,
        resolution: 2.672,
        resolving_power: 11.228,
        table: "3.7",
        threshold: 5.0,
        counts: [369, 4, 3, 24],
        printed: [99.2, 14.2, 0.8, 85.7, 93.0, 7.0],
    },
    ThesisChannel {
        output: Output::Level,
        label: "level",
        rms_validation: 0.761,
        rms_model: 0.718,
        range: 10.0,
        resolution: 1.436,
        resolving_power: 6.964,
        table: "3.8",
        threshold: 1.0,
        counts: [358, 21, 5, 16],
        // 92.5 / 7.5 as printed; the counts give 90.75 / 9.25
        printed: [98.6, 56.7, 1.4, 43.2, 92.5, 7.5],
    },
];

/// The thesis's validation RMS (mm) and resolving power of one channel
/// (Tables 3.3, 3.4), for reports that set ours beside them.
pub fn thesis_validation(channel: Output) -> Option<(f64, f64)> {
    THESIS
        .iter()
        .find(|t| t.output == channel)
        .map(|t| (t.rms_validation, t.resolving_power))
}

fn pct(a: usize, b: usize) -> String {
    if b == 0 {
        "-".to_string()
    } else {
        format!("{:.1}", 100.0 * a as f64 / b as f64)
    }
}

/// Plain-text tables of our broadband figures beside the thesis's for
/// I_ll, I_vl and I_e (channels missing from the report show "-"). Each
/// warning table is followed by its grey zone: the recall of the slots whose
/// true peak ("truth") clears the threshold by the margin, and the false
/// warnings among those under it by the margin (issue 20's goals beside).
pub fn thesis_comparison(report: &ValidationReport) -> String {
    let mut s = String::new();
    let f = |v: Option<f64>, d: usize| match v {
        Some(x) if x.is_finite() => format!("{x:.d$}"),
        _ => "-".to_string(),
    };
    // writing into a String cannot fail
    let _ = writeln!(
        s,
        "Validation of {} over {:.1}-{:.1} m against the thesis (section 3.4)",
        report.model, report.from_m, report.to_m
    );
    let _ = writeln!(
        s,
        "\nTables 3.3/3.4 (broadband; thesis resolution uses the model-fit RMS)"
    );
    let _ = writeln!(
        s,
        "{:<5} {:<9} | {:>7} {:>7} {:>7} | {:>6} {:>6} | {:>6} {:>6} | {:>7} {:>7}",
        "chan", "", "RMS", "thesis", "th.fit", "range", "thesis", "resol", "thesis", "power", "thesis"
    );
    for t in &THESIS {
        let c = report.channels.get(&t.output);
        let b = c.map(|c| c.broadband);
        let _ = writeln!(
            s,
            "{:<5} {:<9} | {:>7} {:>7.3} {:>7.3} | {:>6} {:>6.1} | {:>6} {:>6.3} | {:>7} {:>7.3}",
            t.output.symbol(),
            t.label,
            f(b.map(|m| m.rms_mm), 3),
            t.rms_validation,
            t.rms_model,
            f(b.map(|m| m.range_mm), 1),
            t.range,
            f(b.map(|m| m.resolution_mm), 3),
            t.resolution,
            f(b.map(|m| m.resolving_power), 3),
            t.resolving_power,
        );
    }
    for t in &THESIS {
        let Some(c) = report.channels.get(&t.output) else {
            continue;
        };
        let w = &c.warning.table;
        let [ttn, tfp, tfn, ttp] = t.counts;
        let p = t.printed;
        let _ = writeln!(
            s,
            "\nWarning test {} (Table {}): ours at {} mm, {} s slots | thesis at {} mm, 0.25 s",
            t.output.symbol(),
            t.table,
            w.threshold_mm,
            w.slot_s,
            t.threshold
        );
        let _ = writeln!(
            s,
            "{:<9} | {:>14} {:>14} | {:>14} {:>14}",
            "", "no warning", "warning", "no warning", "warning"
        );
        let nw = w.tn + w.fn_;
        let wa = w.tp + w.fp;
        let rows = [
            ("normal", (w.tn, nw), (w.fp, wa), (ttn, p[0]), (tfp, p[1])),
            ("abnormal", (w.fn_, nw), (w.tp, wa), (tfn, p[2]), (ttp, p[3])),
            (
                "subtotal",
                (nw, w.slots),
                (wa, w.slots),
                (ttn + tfn, p[4]),
                (tfp + ttp, p[5]),
            ),
        ];
        for (name, a, b, ta, tb) in rows {
            let _ = writeln!(
                s,
                "{:<9} | {:>6} {:>6}% {:>6} {:>6}% | {:>6} {:>6.1}% {:>6} {:>6.1}%",
                name,
                a.0,
                pct(a.0, a.1),
                b.0,
                pct(b.0, b.1),
                ta.0,
                ta.1,
                tb.0,
                tb.1
            );
        }
        let _ = writeln!(
            s,
            "{:<9} | {:>6} slots, recall {} | {:>6} slots, recall {:.3}",
            "total",
            w.slots,
            f(Some(w.recall), 3),
            ttn + tfp + tfn + ttp,
            ttp as f64 / (ttp + tfn) as f64
        );
        let g = &c.warning.grey_zone;
        let _ = writeln!(
            s,
            "{:<9} | margin {}: recall {} of {} slots with truth >= {} mm (goal >= {}); \
             false warnings {} of {} with truth < {} mm (goal <= {})",
            "grey zone",
            g.margin,
            f(Some(g.recall_above), 3),
            g.slots_above,
            f(Some((1.0 + g.margin) * w.threshold_mm), 2),
            GREY_RECALL_GOAL,
            f(Some(g.false_rate_below), 3),
            g.slots_below,
            f(Some((1.0 - g.margin) * w.threshold_mm), 2),
            GREY_FALSE_RATE_GOAL
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assess::warning::DEFAULT_GREY_MARGIN;
    use std::f64::consts::TAU;

    fn signals(n: usize, dx: f64) -> (Vec<f64>, Vec<f64>) {
        // 10 m (D1) + 40 m (D2) content; estimate: D1 part scaled by 0.9,
        // D2 part exact, first 100 samples masked
        let a: Vec<f64> = (0..n)
            .map(|i| {
                let x = i as f64 * dx;
                4.0 * (TAU * x / 10.0).sin() + 6.0 * (TAU * x / 40.0).sin()
            })
            .collect();
        let e: Vec<f64> = (0..n)
            .map(|i| {
                let x = i as f64 * dx;
                if i < 100 {
                    f64::NAN
                } else {
                    3.6 * (TAU * x / 10.0).sin() + 6.0 * (TAU * x / 40.0).sin()
                }
            })
            .collect();
        (a, e)
    }

    #[test]
    fn channel_report_band_figures_separate_the_bands() {
        let dx = 0.25;
        let (a, e) = signals(8000, dx);
        // 0.25 s at 20 m/s on a 0.25 m step
        let slot = Slot::from_time(0.25, 80.0).unwrap();
        let r = channel_report(&a, &e, dx, slot, 5.0, DEFAULT_GREY_MARGIN).unwrap();
        // broadband error is the 0.4 mm D1 sine: RMS 0.4/sqrt(2)
        let want = 0.4 / 2f64.sqrt();
        assert!((r.broadband.rms_mm - want).abs() < 2e-3, "{}", r.broadband.rms_mm);
        // D1 holds the whole error (edge effects allowed for), D2 almost none
        assert!((r.d1.rms_mm - want).abs() < 0.02, "d1 {}", r.d1.rms_mm);
        assert!(r.d2.rms_mm < 0.05, "d2 {}", r.d2.rms_mm);
        assert!((r.d1.fit_percent - 90.0).abs() < 1.0, "fit {}", r.d1.fit_percent);
        assert!(r.d1.lag_m.abs() < 0.05 && r.broadband.lag_m.abs() < 0.05);
        assert_eq!(r.warning.table.slots, (8000 - 100) / 20);
    }

    #[test]
    fn report_json_has_contract_shape_and_text_shows_thesis() {
        let dx = 0.25;
        let (a, e) = signals(4000, dx);
        // 0.25 s at 20 m/s on a 0.25 m step
        let slot = Slot::from_time(0.25, 80.0).unwrap();
        let mut channels = BTreeMap::new();
        for o in [Output::VertLeft, Output::LatLeft] {
            channels.insert(o, channel_report(&a, &e, dx, slot, 5.0, DEFAULT_GREY_MARGIN).unwrap());
        }
        let rep = ValidationReport {
            model: "m.json".into(),
            data: vec!["run1.parquet".into()],
            from_m: 0.0,
            to_m: 1000.0,
            channels,
        };
        let v: serde_json::Value = serde_json::to_value(&rep).unwrap();
        for key in ["model", "data", "from_m", "to_m", "channels"] {
            assert!(v.get(key).is_some(), "{key}");
        }
        let ch = &v["channels"]["I_vl"];
        for key in ["broadband", "d1", "d2", "warning"] {
            assert!(ch.get(key).is_some(), "{key}");
        }
        assert!(ch["d1"]["resolving_power"].is_number());
        assert!(ch["warning"]["fn"].is_number());
        assert!(ch["warning"]["grey_zone"]["recall_above"].is_number());
        assert_eq!(ch["warning"]["grey_zone"]["margin"], DEFAULT_GREY_MARGIN);
        assert_eq!(ch["warning"]["operating_curve"].as_array().unwrap().len(), 16);
        // extra keys are tolerated on reading
        let mut extended = v.clone();
        extended["note"] = serde_json::json!("extra");
        extended["channels"]["I_vl"]["d3"] = serde_json::json!({});
        let back: ValidationReport = serde_json::from_value(extended).unwrap();
        assert_eq!(back, rep);
        let text = thesis_comparison(&rep);
        assert!(text.contains("9.494") && text.contains("11.228") && text.contains("6.964"));
        assert!(text.contains("1.070") && text.contains("0.761"));
        assert!(text.contains("Table 3.6") && text.contains("Table 3.7"));
        assert!(!text.contains("Table 3.8"), "I_e is absent from the report");
        assert!(text.contains("18.2%") && text.contains("85.7%"));
        // the grey zone beside each of our tables, with the report's figures
        let g = &rep.channels[&Output::VertLeft].warning.grey_zone;
        let line = format!(
            "grey zone | margin 0.2: recall {:.3} of {} slots with truth >= 6.00 mm (goal >= 0.99); \
             false warnings {:.3} of {} with truth < 4.00 mm (goal <= 0.02)",
            g.recall_above, g.slots_above, g.false_rate_below, g.slots_below
        );
        assert!(text.contains(&line), "{text}");
        assert_eq!(text.matches("grey zone |").count(), 2);
    }

    #[test]
    fn thesis_constants_are_self_consistent() {
        // resolving power = range / resolution, resolution = 2 x model RMS,
        // printed column percentages match the counts to a printed digit
        for t in &THESIS {
            assert!((t.resolution - 2.0 * t.rms_model).abs() < 1e-9, "{}", t.output);
            assert!(
                (t.range / t.resolution - t.resolving_power).abs() < 5e-4,
                "{}",
                t.output
            );
            let [tn, fp, fn_, tp] = t.counts;
            assert_eq!(tn + fp + fn_ + tp, 400);
            let col = [(tn, tn + fn_), (fp, fp + tp), (fn_, tn + fn_), (tp, fp + tp)];
            for (k, (a, b)) in col.iter().enumerate() {
                let v = 100.0 * *a as f64 / *b as f64;
                assert!((v - t.printed[k]).abs() < 0.1, "{} cell {k}: {v}", t.output);
            }
        }
    }

    #[test]
    fn errors_name_the_failing_part() {
        let slot = Slot {
            samples: 2.0,
            seconds: 0.1,
        };
        let err = channel_report(&[1.0, 2.0], &[1.0], 0.25, slot, 1.0, DEFAULT_GREY_MARGIN).unwrap_err();
        assert!(err.to_string().starts_with("broadband metrics"), "{err}");
    }
}
