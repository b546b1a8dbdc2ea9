//! Model structures and the regressors they imply. Every regressor is a
//! (channel, lag) pair of the stacked signal z = [y_1..y_ny, u_1..u_nu], so
//! one lagged Gram of z serves every output and every order.

use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum StructureError {
    #[error("order matrix `{name}` is {rows}x{cols}, expected {want_rows}x{want_cols}")]
    Shape {
        name: &'static str,
        rows: usize,
        cols: usize,
        want_rows: usize,
        want_cols: usize,
    },
    #[error("output {0} has no regressors (all its orders are zero)")]
    Empty(usize),
}

/// A model structure (MATLAB conventions for ARX: `na` is ny x ny, `nb` and
/// `nk` are ny x nu; `nk` counts the leading zeros of B, so nk = 1 makes the
/// first input term u(t-1)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "structure", rename_all = "lowercase")]
pub enum Structure {
    Arx {
        na: Vec<Vec<usize>>,
        nb: Vec<Vec<usize>>,
        nk: Vec<Vec<usize>>,
    },
    /// Two-sided FIR: each output regresses on inputs from `lead` samples
    /// ahead to `lag` samples behind (no output feedback).
    Fir { lead: usize, lag: usize },
}

/// One regressor or target: channel index into z and lag in samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Term {
    pub channel: usize,
    pub lag: usize,
}

/// The least-squares problem of one output.
#[derive(Debug, Clone, PartialEq)]
pub struct Design {
    pub target: Term,
    /// Regressors in nesting order: a structure of lower scalar order uses a
    /// prefix of this list (see [`Structure::arx_scalar`]).
    pub terms: Vec<Term>,
    /// For each term, the smallest scalar order that contains it.
    pub order_of: Vec<usize>,
}

impl Structure {
    /// ARX with the same order for every pair (MATLAB's scalar shorthand).
    pub fn arx_scalar(ny: usize, nu: usize, na: usize, nb: usize, nk: usize) -> Structure {
        Structure::Arx {
            na: vec![vec![na; ny]; ny],
            nb: vec![vec![nb; nu]; ny],
            nk: vec![vec![nk; nu]; ny],
        }
    }

    pub fn check(&self, ny: usize, nu: usize) -> Result<(), StructureError> {
        if let Structure::Arx { na, nb, nk } = self {
            let shape = |name, m: &Vec<Vec<usize>>, r, c| {
                let cols = m.first().map_or(0, |row| row.len());
                if m.len() != r || m.iter().any(|row| row.len() != c) {
                    Err(StructureError::Shape {
                        name,
                        rows: m.len(),
                        cols,
                        want_rows: r,
                        want_cols: c,
                    })
                } else {
                    Ok(())
                }
            };
            shape("na", na, ny, ny)?;
            shape("nb", nb, ny, nu)?;
            shape("nk", nk, ny, nu)?;
        }
        for (i, d) in self.designs(ny, nu).iter().enumerate() {
            if d.terms.is_empty() {
                return Err(StructureError::Empty(i));
            }
        }
        Ok(())
    }

    /// The largest lag any term or target uses: the history each segment
    /// spends before its first scored sample.
    pub fn max_lag(&self, ny: usize, nu: usize) -> usize {
        self.designs(ny, nu)
            .iter()
            .flat_map(|d| d.terms.iter().chain(std::iter::once(&d.target)))
            .map(|t| t.lag)
            .max()
            .unwrap_or(0)
    }

    /// Per output, the target and its regressors. For ARX the time frame is
    /// the output's own (target lag 0); for FIR it is shifted by `lead` so
    /// that the look-ahead input u(t + lead) has lag 0.
    pub fn designs(&self, ny: usize, nu: usize) -> Vec<Design> {
        (0..ny)
            .map(|i| {
                let mut terms: Vec<(usize, Term)> = Vec::new();
                let target = match self {
                    Structure::Arx { na, nb, nk } => {
                        for (j, &order) in na[i].iter().enumerate() {
                            for lag in 1..=order {
                                terms.push((lag, Term { channel: j, lag }));
                            }
                        }
                        for j in 0..nu {
                            for m in 0..nb[i][j] {
                                let lag = nk[i][j] + m;
                                terms.push((m + 1, Term { channel: ny + j, lag }));
                            }
                        }
                        Term { channel: i, lag: 0 }
                    }
                    Structure::Fir { lead, lag } => {
                        for j in 0..nu {
                            for l in 0..=(lead + lag) {
                                let dist = l.abs_diff(*lead);
                                terms.push((
                                    dist + 1,
                                    Term {
                                        channel: ny + j,
                                        lag: l,
                                    },
                                ));
                            }
                        }
                        Term { channel: i, lag: *lead }
                    }
                };
                terms.sort_by_key(|(o, t)| (*o, t.lag, t.channel));
                Design {
                    target,
                    order_of: terms.iter().map(|(o, _)| *o).collect(),
                    terms: terms.into_iter().map(|(_, t)| t).collect(),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arx_terms_follow_matlab_orders() {
        let s = Structure::arx_scalar(2, 1, 2, 3, 1);
        s.check(2, 1).unwrap();
        let d = &s.designs(2, 1)[1];
        assert_eq!(d.target, Term { channel: 1, lag: 0 });
        // na = 2 lags of both outputs, nb = 3 input lags starting at nk = 1.
        let mut got: Vec<_> = d.terms.iter().map(|t| (t.channel, t.lag)).collect();
        got.sort();
        assert_eq!(got, vec![(0, 1), (0, 2), (1, 1), (1, 2), (2, 1), (2, 2), (2, 3)]);
        assert_eq!(s.max_lag(2, 1), 3);
        // Order 1 is a prefix: y lags 1 and the first input lag.
        assert_eq!(d.order_of.iter().filter(|o| **o == 1).count(), 3);
        assert!(d.order_of.windows(2).all(|w| w[0] <= w[1]));
    }

    #[test]
    fn nk_zero_and_fir_frames() {
        let s = Structure::arx_scalar(1, 1, 1, 2, 0);
        let d = &s.designs(1, 1)[0];
        let mut got: Vec<_> = d.terms.iter().map(|t| (t.channel, t.lag)).collect();
        got.sort();
        assert_eq!(got, vec![(0, 1), (1, 0), (1, 1)]);
        let f = Structure::Fir { lead: 2, lag: 1 };
        let d = &f.designs(1, 2)[0];
        assert_eq!(d.target, Term { channel: 0, lag: 2 });
        assert_eq!(d.terms.len(), 8);
        assert_eq!(f.max_lag(1, 2), 3);
        let bad = Structure::Arx {
            na: vec![vec![1]],
            nb: vec![vec![1, 1]],
            nk: vec![vec![1]],
        };
        assert!(matches!(bad.check(1, 1), Err(StructureError::Shape { name: "nb", .. })));
    }
}
