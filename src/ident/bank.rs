//! Filter banks on the CPU: many single-input single-output recurrences over
//! many signals (the scipy `lfilter` workload), run eight at a time in
//! interleaved lanes so that the compiler keeps vector registers full and the
//! output recursion's latency is hidden behind independent lanes.

use rayon::prelude::*;

/// Lanes filtered together; a multiple of the 2- and 4-wide vector units.
const LANES: usize = 8;

/// A SISO recurrence in MATLAB/scipy form:
/// y(t) = sum_j b[j] u(t - first_lag - j) - sum_{k>=1} a[k-1] y(t-k).
#[derive(Debug, Clone, PartialEq)]
pub struct Siso {
    pub a: Vec<f64>,
    pub b: Vec<f64>,
    /// Lag of b[0]; negative looks ahead.
    pub first_lag: i64,
}

impl Siso {
    /// Plain sample-by-sample recurrence (the reference for the lane kernel).
    pub fn filter(&self, u: &[f64]) -> Vec<f64> {
        let n = u.len();
        let mut y = vec![0.0; n];
        for t in 0..n {
            let mut acc = 0.0;
            for (j, bj) in self.b.iter().enumerate() {
                let s = t as i64 - self.first_lag - j as i64;
                if s >= 0 && (s as usize) < n {
                    acc += bj * u[s as usize];
                }
            }
            for (k, ak) in self.a.iter().enumerate() {
                if k < t {
                    acc -= ak * y[t - k - 1];
                }
            }
            y[t] = acc;
        }
        y
    }
}

/// Applies `filters[p.0]` to `inputs[p.1]` for every pair; all filters share
/// one shape (orders and first lag). Returns outputs in pair order.
pub fn siso_bank(filters: &[Siso], inputs: &[&[f64]], pairs: &[(usize, usize)]) -> Vec<Vec<f64>> {
    let groups: Vec<&[(usize, usize)]> = pairs.chunks(LANES).collect();
    groups
        .par_iter()
        .flat_map_iter(|g| {
            let same_len = g.iter().all(|p| inputs[p.1].len() == inputs[g[0].1].len());
            let shape_ok = g.iter().all(|p| {
                let f = &filters[p.0];
                let f0 = &filters[g[0].0];
                f.a.len() == f0.a.len() && f.b.len() == f0.b.len() && f.first_lag == f0.first_lag
            });
            if g.len() == LANES && same_len && shape_ok {
                lanes(filters, inputs, g)
            } else {
                g.iter().map(|p| filters[p.0].filter(inputs[p.1])).collect()
            }
        })
        .collect()
}

/// Eight filters over eight equal-length inputs, interleaved `[t][lane]`.
fn lanes(filters: &[Siso], inputs: &[&[f64]], g: &[(usize, usize)]) -> Vec<Vec<f64>> {
    let f0 = &filters[g[0].0];
    let (na, nb, first) = (f0.a.len(), f0.b.len(), f0.first_lag);
    let n = inputs[g[0].1].len();
    let mut a = vec![[0.0f64; LANES]; na];
    let mut b = vec![[0.0f64; LANES]; nb];
    for (l, p) in g.iter().enumerate() {
        for (ak, v) in a.iter_mut().zip(&filters[p.0].a) {
            ak[l] = *v;
        }
        for (bj, v) in b.iter_mut().zip(&filters[p.0].b) {
            bj[l] = *v;
        }
    }
    let mut u = vec![[0.0f64; LANES]; n];
    for (l, p) in g.iter().enumerate() {
        for (t, v) in inputs[p.1].iter().enumerate() {
            u[t][l] = *v;
        }
    }
    let mut y = vec![[0.0f64; LANES]; n];
    // Samples whose every input index lies inside the record and whose every
    // output lag is past the start take the unchecked interior loop.
    let lo = (na as i64).max(first + nb as i64 - 1).max(0) as usize;
    let hi = (n as i64 + first.min(0)).max(0) as usize;
    let step = |t: usize, y: &mut Vec<[f64; LANES]>, checked: bool| {
        let mut acc = [0.0f64; LANES];
        for (j, bj) in b.iter().enumerate() {
            let s = t as i64 - first - j as i64;
            if checked && (s < 0 || s as usize >= n) {
                continue;
            }
            let us = &u[s as usize];
            for l in 0..LANES {
                acc[l] += bj[l] * us[l];
            }
        }
        for (k, ak) in a.iter().enumerate() {
            if checked && k >= t {
                break;
            }
            let yk = y[t - k - 1];
            for l in 0..LANES {
                acc[l] -= ak[l] * yk[l];
            }
        }
        y[t] = acc;
    };
    for t in 0..lo.min(n) {
        step(t, &mut y, true);
    }
    for t in lo..hi.max(lo).min(n) {
        step(t, &mut y, false);
    }
    for t in hi.max(lo).min(n)..n {
        step(t, &mut y, true);
    }
    (0..g.len()).map(|l| y.iter().map(|v| v[l]).collect()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn lanes_equal_plain_recurrence_including_look_ahead_and_ragged_groups() {
        let mut r = Rng::new(5);
        for first in [1i64, 0, -3] {
            let filters: Vec<Siso> = (0..5)
                .map(|_| Siso {
                    a: (0..4).map(|k| 0.3f64.powi(k + 1) * r.normal()).collect(),
                    b: (0..6).map(|_| r.normal()).collect(),
                    first_lag: first,
                })
                .collect();
            let data: Vec<Vec<f64>> = (0..4).map(|_| (0..777).map(|_| r.normal()).collect()).collect();
            let inputs: Vec<&[f64]> = data.iter().map(|d| d.as_slice()).collect();
            let pairs: Vec<(usize, usize)> = (0..5).flat_map(|m| (0..4).map(move |i| (m, i))).collect();
            let out = siso_bank(&filters, &inputs, &pairs);
            assert_eq!(out.len(), 20);
            for (o, p) in out.iter().zip(&pairs) {
                let want = filters[p.0].filter(inputs[p.1]);
                for (x, w) in o.iter().zip(&want) {
                    assert!(
                        (x - w).abs() <= 1e-12 * (1.0 + w.abs()),
                        "first_lag {first}: {x} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn siso_filter_matches_hand_values() {
        let f = Siso {
            a: vec![-0.5],
            b: vec![1.0, 1.0],
            first_lag: 0,
        };
        assert_eq!(f.filter(&[1.0, 0.0, 0.0]), vec![1.0, 1.5, 0.75]);
    }
}
