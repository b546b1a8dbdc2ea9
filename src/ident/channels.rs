//! Which signals go in and out of a model. Inputs are linear combinations of
//! acceleration columns (the thesis's third input is `acc_vert_right -
//! acc_vert_left`); outputs are named irregularities with a fixed definition
//! (DESIGN.md, "Definitions").
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

use crate::data::{Recording, Truth};
use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ChannelError {
    #[error("input `{0}`: expected column names joined by + or -, e.g. `acc_vert_right - acc_vert_left`")]
    BadExpr(String),
    #[error("input `{expr}`: the recording has no column `{column}`")]
    MissingColumn { expr: String, column: String },
    #[error("unknown output `{0}` (known: I_ll, I_lr, I_vl, I_vr, I_e, I_g, I_a, I_lv)")]
    UnknownOutput(String),
    #[error("the recording has no truth columns (irr_*), which fitting needs")]
    NoTruth,
}

/// A signed sum of acceleration columns, kept as the text the user gave.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct InputExpr {
    text: String,
    terms: Vec<(f64, String)>,
}

impl InputExpr {
    pub fn parse(text: &str) -> Result<Self, ChannelError> {
        let bad = || ChannelError::BadExpr(text.to_string());
        let mut terms = Vec::new();
        let mut sign = 1.0;
        let mut expect_name = true;
        for tok in text.split_whitespace().flat_map(split_ops) {
            match (tok, expect_name) {
                ("+", true) | ("-", true) if terms.is_empty() => {
                    if tok == "-" {
                        sign = -sign;
                    }
                }
                ("+", false) => {
                    sign = 1.0;
                    expect_name = true;
                }
                ("-", false) => {
                    sign = -1.0;
                    expect_name = true;
                }
                (name, true) if name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') && !name.is_empty() => {
                    terms.push((sign, name.to_string()));
                    expect_name = false;
                }
                _ => return Err(bad()),
            }
        }
        if terms.is_empty() || expect_name {
            return Err(bad());
        }
        Ok(InputExpr {
            text: text.split_whitespace().collect::<Vec<_>>().join(" "),
            terms,
        })
    }

    pub fn text(&self) -> &str {
        &self.text
    }

    /// Evaluates the expression over a recording's columns.
    pub fn eval(&self, rec: &Recording) -> Result<Vec<f64>, ChannelError> {
        let mut out = vec![0.0; rec.len()];
        for (s, name) in &self.terms {
            let col = rec.channel(name).ok_or_else(|| ChannelError::MissingColumn {
                expr: self.text.clone(),
                column: name.clone(),
            })?;
            for (o, v) in out.iter_mut().zip(col) {
                *o += s * v;
            }
        }
        Ok(out)
    }

    /// Columns the expression reads.
    pub fn columns(&self) -> impl Iterator<Item = &str> {
        self.terms.iter().map(|(_, n)| n.as_str())
    }
}

fn split_ops(tok: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let mut start = 0;
    for (i, c) in tok.char_indices() {
        if c == '+' || c == '-' {
            if i > start {
                out.push(&tok[start..i]);
            }
            out.push(&tok[i..i + 1]);
            start = i + 1;
        }
    }
    if start < tok.len() {
        out.push(&tok[start..]);
    }
    out
}

impl TryFrom<String> for InputExpr {
    type Error = ChannelError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        InputExpr::parse(&s)
    }
}

impl From<InputExpr> for String {
    fn from(e: InputExpr) -> String {
        e.text
    }
}

/// An estimated irregularity, by the thesis's symbol. Maps of channels are
/// keyed by it; its symbol is written only where a file or a printout names
/// the channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Output {
    /// Lateral position of the left rail.
    #[serde(rename = "I_ll")]
    LatLeft,
    #[serde(rename = "I_lr")]
    LatRight,
    /// Vertical position of the left rail.
    #[serde(rename = "I_vl")]
    VertLeft,
    #[serde(rename = "I_vr")]
    VertRight,
    /// Cross level, `vert_left - vert_right`.
    #[serde(rename = "I_e")]
    Level,
    /// Gauge deviation, `lat_left - lat_right`.
    #[serde(rename = "I_g")]
    Gauge,
    /// Alignment, mean of the two lateral positions.
    #[serde(rename = "I_a")]
    Alignment,
    /// Longitudinal level, mean of the two vertical positions.
    #[serde(rename = "I_lv")]
    LongitudinalLevel,
}

/// Outputs sort by symbol (`I_e` < `I_ll` < `I_vl`), so that a map keyed by
/// them writes its keys in the order the files have always had, from when
/// they were keyed by the symbol text.
impl Ord for Output {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.symbol().cmp(other.symbol())
    }
}

impl PartialOrd for Output {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl std::fmt::Display for Output {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.symbol())
    }
}

impl Output {
    pub const ALL: [Output; 8] = [
        Output::LatLeft,
        Output::LatRight,
        Output::VertLeft,
        Output::VertRight,
        Output::Level,
        Output::Gauge,
        Output::Alignment,
        Output::LongitudinalLevel,
    ];

    /// The one name of the output in files and printouts (serde's renames
    /// above spell the same; a test checks them).
    pub fn symbol(self) -> &'static str {
        match self {
            Output::LatLeft => "I_ll",
            Output::LatRight => "I_lr",
            Output::VertLeft => "I_vl",
            Output::VertRight => "I_vr",
            Output::Level => "I_e",
            Output::Gauge => "I_g",
            Output::Alignment => "I_a",
            Output::LongitudinalLevel => "I_lv",
        }
    }

    /// Column name in Estimate files (DESIGN.md).
    pub fn estimate_column(self) -> &'static str {
        match self {
            Output::LatLeft => "est_lat_left",
            Output::LatRight => "est_lat_right",
            Output::VertLeft => "est_vert_left",
            Output::VertRight => "est_vert_right",
            Output::Level => "est_level",
            Output::Gauge => "est_gauge",
            Output::Alignment => "est_alignment",
            Output::LongitudinalLevel => "est_longitudinal_level",
        }
    }

    pub fn parse(s: &str) -> Result<Output, ChannelError> {
        Output::ALL
            .into_iter()
            .find(|o| o.symbol() == s)
            .ok_or_else(|| ChannelError::UnknownOutput(s.to_string()))
    }

    /// The true value from a recording's truth columns, mm.
    pub fn truth(self, t: &Truth) -> Vec<f64> {
        let z = |a: &[f64], b: &[f64], f: fn(f64, f64) -> f64| a.iter().zip(b).map(|(x, y)| f(*x, *y)).collect();
        match self {
            Output::LatLeft => t.lat_left.clone(),
            Output::LatRight => t.lat_right.clone(),
            Output::VertLeft => t.vert_left.clone(),
            Output::VertRight => t.vert_right.clone(),
            Output::Level => z(&t.vert_left, &t.vert_right, |a, b| a - b),
            Output::Gauge => z(&t.lat_left, &t.lat_right, |a, b| a - b),
            Output::Alignment => z(&t.lat_left, &t.lat_right, |a, b| 0.5 * (a + b)),
            Output::LongitudinalLevel => z(&t.vert_left, &t.vert_right, |a, b| 0.5 * (a + b)),
        }
    }
}

/// The thesis's inputs (3.2.3): left lateral, left vertical, and the right-left
/// vertical difference, all on the floor over the leading bogie.
pub fn thesis_inputs() -> Vec<InputExpr> {
    ["acc_lat_left", "acc_vert_left", "acc_vert_right - acc_vert_left"]
        .iter()
        .map(|s| InputExpr::parse(s).expect("valid built-in expression"))
        .collect()
}

/// The thesis's outputs: I_ll, I_vl, I_e.
pub fn thesis_outputs() -> Vec<Output> {
    vec![Output::LatLeft, Output::VertLeft, Output::Level]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expressions_parse_and_evaluate() {
        let e = InputExpr::parse("acc_vert_right-acc_vert_left").unwrap();
        assert_eq!(e.text(), "acc_vert_right-acc_vert_left");
        let mut rec = Recording {
            t: vec![0.0, 1.0],
            ..Default::default()
        };
        rec.acc.insert("acc_vert_right".into(), vec![3.0, 5.0]);
        rec.acc.insert("acc_vert_left".into(), vec![1.0, 1.5]);
        assert_eq!(e.eval(&rec).unwrap(), vec![2.0, 3.5]);
        let e = InputExpr::parse("- acc_vert_left + acc_vert_right").unwrap();
        assert_eq!(e.eval(&rec).unwrap(), vec![2.0, 3.5]);
        for bad in ["", "a +", "a b", "a * b", "+"] {
            assert!(InputExpr::parse(bad).is_err(), "{bad:?} should not parse");
        }
        let missing = InputExpr::parse("acc_lat_left").unwrap().eval(&rec);
        assert!(matches!(missing, Err(ChannelError::MissingColumn { .. })));
    }

    #[test]
    fn outputs_follow_design_definitions() {
        let t = Truth {
            lat_left: vec![3.0],
            lat_right: vec![1.0],
            vert_left: vec![-2.0],
            vert_right: vec![4.0],
        };
        assert_eq!(Output::Level.truth(&t), vec![-6.0]);
        assert_eq!(Output::Gauge.truth(&t), vec![2.0]);
        assert_eq!(Output::Alignment.truth(&t), vec![2.0]);
        assert_eq!(Output::LongitudinalLevel.truth(&t), vec![1.0]);
        assert_eq!(Output::parse("I_e").unwrap(), Output::Level);
        assert_eq!(serde_json::to_string(&Output::VertLeft).unwrap(), "\"I_vl\"");
    }

    #[test]
    fn serde_names_and_order_follow_the_symbol() {
        for o in Output::ALL {
            assert_eq!(serde_json::to_string(&o).unwrap(), format!("\"{}\"", o.symbol()));
            assert_eq!(serde_json::from_str::<Output>(&format!("\"{o}\"")).unwrap(), o);
            assert_eq!(Output::parse(o.symbol()).unwrap(), o);
        }
        // a map keyed by outputs writes its keys as one keyed by the symbols did
        let by_output: std::collections::BTreeMap<Output, usize> = Output::ALL.iter().map(|o| (*o, 0)).collect();
        let by_text: std::collections::BTreeMap<&str, usize> = Output::ALL.iter().map(|o| (o.symbol(), 0)).collect();
        assert_eq!(
            serde_json::to_string(&by_output).unwrap(),
            serde_json::to_string(&by_text).unwrap()
        );
    }
}
