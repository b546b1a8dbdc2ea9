//! The Validation report (DESIGN.md, "Validation report", contract) and a
//! plain-text comparison with the thesis's Tables 3.3, 3.4 and 3.6-3.8.

use std::collections::BTreeMap;
use std::fmt::Write;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::metrics::{en_band_masked, metrics, Metrics, MetricsError};
use super::warning::{warning_test, Slot, WarningError, WarningTable};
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
    /// Keyed by output name (`I_ll`, `I_vl`, `I_e`, ...).
    pub channels: BTreeMap<String, ChannelReport>,
}

/// Figures of one output channel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelReport {
    pub broadband: Metrics,
    pub d1: Metrics,
    pub d2: Metrics,
    pub warning: WarningTable,
}

/// Report of one channel: metrics on the signals as given and after the D1
/// and D2 band filters (both signals masked wherever either is, gaps bridged
/// alike, masked samples kept masked), and the warning test on the signals
/// as given.
pub fn channel_report(
    actual: &[f64],
    estimate: &[f64],
    dx_m: f64,
    slot: Slot,
    threshold_mm: f64,
) -> Result<ChannelReport, ReportError> {
    let m = |band: &'static str, a: &[f64], e: &[f64]| {
        metrics(a, e, dx_m).map_err(|source| ReportError::Metrics { band, source })
    };
    let broadband = m("broadband", actual, estimate)?;
    // both signals masked where either is, so the gap bridging is the same
    // for both and the band-filtered error stays the error's own
    let both = |s: &[f64], t: &[f64]| -> Vec<f64> {
        s.iter()
            .zip(t)
            .map(|(x, y)| if y.is_finite() { *x } else { f64::NAN })
            .collect()
    };
    let (am, em) = (both(actual, estimate), both(estimate, actual));
    let band = |b| (en_band_masked(&am, dx_m, b), en_band_masked(&em, dx_m, b));
    let (a1, e1) = band(Band::D1);
    let d1 = m("d1", &a1, &e1)?;
    let (a2, e2) = band(Band::D2);
    let d2 = m("d2", &a2, &e2)?;
    let warning = warning_test(actual, estimate, slot, threshold_mm)?;
    Ok(ChannelReport {
        broadband,
        d1,
        d2,
        warning,
    })
}

/// The thesis's figures for one channel (Tables 3.3, 3.4, 3.6-3.8).
struct ThesisChannel {
    name: &'static str,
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
        name: "I_ll",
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
        name: "I_vl",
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
        name: "I_e",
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
pub fn thesis_validation(channel: &str) -> Option<(f64, f64)> {
    THESIS
        .iter()
        .find(|t| t.name == channel)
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
/// I_ll, I_vl and I_e (channels missing from the report show "-").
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
        let c = report.channels.get(t.name);
        let b = c.map(|c| c.broadband);
        let _ = writeln!(
            s,
            "{:<5} {:<9} | {:>7} {:>7.3} {:>7.3} | {:>6} {:>6.1} | {:>6} {:>6.3} | {:>7} {:>7.3}",
            t.name,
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
        let Some(c) = report.channels.get(t.name) else {
            continue;
        };
        let w = &c.warning;
        let [ttn, tfp, tfn, ttp] = t.counts;
        let p = t.printed;
        let _ = writeln!(
            s,
            "\nWarning test {} (Table {}): ours at {} mm, {} s slots | thesis at {} mm, 0.25 s",
            t.name, t.table, w.threshold_mm, w.slot_s, t.threshold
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
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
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
        let slot = Slot::from_length(5.0, dx, 20.0).unwrap();
        let r = channel_report(&a, &e, dx, slot, 5.0).unwrap();
        // broadband error is the 0.4 mm D1 sine: RMS 0.4/sqrt(2)
        let want = 0.4 / 2f64.sqrt();
        assert!((r.broadband.rms_mm - want).abs() < 2e-3, "{}", r.broadband.rms_mm);
        // D1 holds the whole error (edge effects allowed for), D2 almost none
        assert!((r.d1.rms_mm - want).abs() < 0.02, "d1 {}", r.d1.rms_mm);
        assert!(r.d2.rms_mm < 0.05, "d2 {}", r.d2.rms_mm);
        assert!((r.d1.fit_percent - 90.0).abs() < 1.0, "fit {}", r.d1.fit_percent);
        assert!(r.d1.lag_m.abs() < 0.05 && r.broadband.lag_m.abs() < 0.05);
        assert_eq!(r.warning.slots, (8000 - 100) / 20);
    }

    #[test]
    fn report_json_has_contract_shape_and_text_shows_thesis() {
        let dx = 0.25;
        let (a, e) = signals(4000, dx);
        let slot = Slot::from_length(5.0, dx, 20.0).unwrap();
        let mut channels = BTreeMap::new();
        for name in ["I_vl", "I_ll"] {
            channels.insert(name.to_string(), channel_report(&a, &e, dx, slot, 5.0).unwrap());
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
    }

    #[test]
    fn thesis_constants_are_self_consistent() {
        // resolving power = range / resolution, resolution = 2 x model RMS,
        // printed column percentages match the counts to a printed digit
        for t in &THESIS {
            assert!((t.resolution - 2.0 * t.rms_model).abs() < 1e-9, "{}", t.name);
            assert!((t.range / t.resolution - t.resolving_power).abs() < 5e-4, "{}", t.name);
            let [tn, fp, fn_, tp] = t.counts;
            assert_eq!(tn + fp + fn_ + tp, 400);
            let col = [(tn, tn + fn_), (fp, fp + tp), (fn_, tn + fn_), (tp, fp + tp)];
            for (k, (a, b)) in col.iter().enumerate() {
                let v = 100.0 * *a as f64 / *b as f64;
                assert!((v - t.printed[k]).abs() < 0.1, "{} cell {k}: {v}", t.name);
            }
        }
    }

    #[test]
    fn errors_name_the_failing_part() {
        let slot = Slot {
            samples: 2,
            seconds: 0.1,
        };
        let err = channel_report(&[1.0, 2.0], &[1.0], 0.25, slot, 1.0).unwrap_err();
        assert!(err.to_string().starts_with("broadband metrics"), "{err}");
    }
}
