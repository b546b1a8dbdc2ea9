//! Model structures and the regressors they imply. Every regressor is a
//! (channel, lag) pair of the stacked signal z = [y_1..y_ny, u_1..u_nu], so
//! one lagged Gram of z serves every output and every order.
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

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

/// Sizes of a fitted model's coefficient arrays: A_1..A_{a_len}, and B at
/// input lags `b_first_lag .. b_first_lag + b_len`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub a_len: usize,
    pub b_first_lag: i64,
    pub b_len: usize,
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
        if let Some(i) = self.parameter_counts(ny, nu).iter().position(|p| *p == 0) {
            return Err(StructureError::Empty(i));
        }
        Ok(())
    }

    /// The coefficient arrays a fit of this structure writes (the model
    /// file's `coefficients`), sized from the orders alone.
    pub fn layout(&self, ny: usize, nu: usize) -> Layout {
        match self {
            Structure::Arx { na, nb, nk } => {
                let b_first = nk.iter().flatten().copied().min().unwrap_or(0) as i64;
                let pairs = || nb.iter().zip(nk).take(ny).flat_map(|(b, k)| b.iter().zip(k).take(nu));
                // Without any input term B is one zero matrix at the first delay.
                let b_last = pairs()
                    .filter(|(b, _)| **b > 0)
                    .map(|(b, k)| (k + b - 1) as i64)
                    .max()
                    .unwrap_or(b_first);
                Layout {
                    a_len: na.iter().flatten().copied().max().unwrap_or(0),
                    b_first_lag: b_first,
                    b_len: (b_last - b_first + 1).max(0) as usize,
                }
            }
            Structure::Fir { lead, lag } => Layout {
                a_len: 0,
                b_first_lag: -(*lead as i64),
                b_len: lead + lag + 1,
            },
        }
    }

    /// Whether coefficient (output `i`, input `j`) of B at input lag `lag`
    /// belongs to the structure; entries outside it are zero in a fit.
    pub fn has_input_term(&self, i: usize, j: usize, lag: i64) -> bool {
        match self {
            Structure::Arx { nb, nk, .. } => {
                let first = nk[i][j] as i64;
                (first..first + nb[i][j] as i64).contains(&lag)
            }
            Structure::Fir { lead, lag: behind } => (-(*lead as i64)..=*behind as i64).contains(&lag),
        }
    }

    /// Whether coefficient (output `i`, output `j`) of A_k belongs to the
    /// structure.
    pub fn has_output_term(&self, i: usize, j: usize, k: usize) -> bool {
        match self {
            Structure::Arx { na, .. } => (1..=na[i][j]).contains(&k),
            Structure::Fir { .. } => false,
        }
    }

    /// Regressors of each output's design, counted without building the
    /// designs (so that it can size a job before anything is allocated).
    /// An ARX structure must have the shape [`Structure::check`] asks for.
    pub fn parameter_counts(&self, ny: usize, nu: usize) -> Vec<usize> {
        (0..ny)
            .map(|i| match self {
                Structure::Arx { na, nb, .. } => {
                    na[i].iter().fold(0usize, |s, v| s.saturating_add(*v))
                        + nb[i].iter().fold(0usize, |s, v| s.saturating_add(*v))
                }
                Structure::Fir { lead, lag } => nu.saturating_mul(lead.saturating_add(*lag).saturating_add(1)),
            })
            .collect()
    }

    /// The largest lag any term or target uses: the history each segment
    /// spends before its first scored sample. Computed from the orders
    /// (equal to the largest lag of [`Structure::designs`]) without
    /// allocating.
    pub fn max_lag(&self, ny: usize, nu: usize) -> usize {
        match self {
            Structure::Arx { na, nb, nk } => {
                let ar = na.iter().take(ny).flatten().copied().max().unwrap_or(0);
                let input = nb
                    .iter()
                    .zip(nk)
                    .take(ny)
                    .flat_map(|(b, k)| b.iter().zip(k).take(nu))
                    .filter(|(b, _)| **b > 0)
                    .map(|(b, k)| k.saturating_add(*b - 1))
                    .max()
                    .unwrap_or(0);
                ar.max(input)
            }
            Structure::Fir { lead, lag } => lead.saturating_add(*lag),
        }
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

    /// The counted parameters and history equal those of the designs.
    #[test]
    fn counts_and_history_without_designs_equal_the_designs() {
        let mixed = Structure::Arx {
            na: vec![vec![2, 0], vec![1, 3]],
            nb: vec![vec![0, 4, 1], vec![2, 0, 0]],
            nk: vec![vec![9, 1, 3], vec![0, 7, 2]],
        };
        let cases = [
            (mixed, 2, 3),
            (Structure::arx_scalar(3, 3, 10, 10, 1), 3, 3),
            (Structure::arx_scalar(1, 2, 0, 3, 5), 1, 2),
            (Structure::arx_scalar(2, 1, 4, 0, 0), 2, 1),
            (Structure::Fir { lead: 3, lag: 0 }, 2, 4),
            (Structure::Fir { lead: 0, lag: 0 }, 1, 1),
        ];
        for (s, ny, nu) in cases {
            let designs = s.designs(ny, nu);
            let counts: Vec<usize> = designs.iter().map(|d| d.terms.len()).collect();
            assert_eq!(s.parameter_counts(ny, nu), counts, "{s:?}");
            let lag = designs
                .iter()
                .flat_map(|d| d.terms.iter().chain(std::iter::once(&d.target)))
                .map(|t| t.lag)
                .max()
                .unwrap_or(0);
            assert_eq!(s.max_lag(ny, nu), lag, "{s:?}");
        }
        let none = Structure::arx_scalar(2, 1, 0, 0, 1);
        assert_eq!(none.check(2, 1), Err(StructureError::Empty(0)));
    }
}
