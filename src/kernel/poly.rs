//! Running a model over data on the CPU: free-run simulation (what estimation
//! does: the irregularity is never measured) and one-step prediction (what
//! the least-squares fit minimises).
//!
//! Layer: kernels (the bottom). May import `simd` (and `rng` in tests) only.

use super::input_terms::input_terms;
use super::signals::Signals;
use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{evd_real, evd_scratch, ComputeEigenvectors};
use faer::Par;

/// Largest companion matrix of the stability check, outputs x na: its
/// eigenvalues take seconds at this size (every load of the model checks
/// them) and grow with its cube (a minute at 3000).
pub const MAX_COMPANION: usize = 1000;

/// Whether the stability check of `ny` outputs at output order `na` is
/// within [`MAX_COMPANION`].
pub fn companion_fits(ny: usize, na: usize) -> bool {
    ny.saturating_mul(na) <= MAX_COMPANION
}

/// MIMO polynomial coefficients in physical units:
/// y(t) = -sum_{k=1}^{na} A_k y(t-k) + sum_j B_j u(t - b_first_lag - j).
#[derive(Debug, Clone, PartialEq)]
pub struct Poly {
    pub ny: usize,
    pub nu: usize,
    /// `a[k-1]` is A_k, row-major ny x ny.
    pub a: Vec<Vec<f64>>,
    /// `b[j]` is B_j, row-major ny x nu, for input lag `b_first_lag + j`.
    pub b: Vec<Vec<f64>>,
    pub b_first_lag: i64,
}

impl Poly {
    /// Free run from zero initial state over inputs `u[channel][t]`; input
    /// samples outside the record count as zero. Returns `y[channel][t]`.
    pub fn simulate(&self, u: &[&[f64]]) -> Signals {
        self.run(u, None)
    }

    /// One-step-ahead prediction: past outputs are the measured `y`.
    pub fn predict(&self, u: &[&[f64]], y: &[&[f64]]) -> Signals {
        self.run(u, Some(y))
    }

    /// The input terms (vectorised along time, in parallel), then the output
    /// terms in time order: over the model's own outputs for a free run,
    /// over the `measured` ones for a prediction.
    fn run(&self, u: &[&[f64]], measured: Option<&[&[f64]]>) -> Signals {
        let mut y = input_terms(self, u);
        if self.a.is_empty() {
            return y;
        }
        let (ny, n) = (self.ny, y.len());
        let mut yt = time_major(&y.slices(), n);
        let mt = measured.map(|m| time_major(m, n));
        for t in 0..n {
            for i in 0..ny {
                let mut acc = yt[t * ny + i];
                for (k, ak) in self.a.iter().enumerate().take(t) {
                    let src = mt.as_deref().unwrap_or(&yt);
                    let row = &src[(t - k - 1) * ny..(t - k) * ny];
                    acc -= ak[i * ny..(i + 1) * ny]
                        .iter()
                        .zip(row)
                        .map(|(c, v)| c * v)
                        .sum::<f64>();
                }
                yt[t * ny + i] = acc;
            }
        }
        for (i, c) in y.iter_mut().enumerate() {
            for (t, v) in c.iter_mut().enumerate() {
                *v = yt[t * ny + i];
            }
        }
        y
    }

    /// Spectral radius of the output recurrence (largest |pole| of det A(z));
    /// >= 1 means the free run diverges.
    ///
    /// A recurrence beyond [`MAX_COMPANION`]
    /// (outputs x na), which no checked configuration or model file has, is
    /// not analysed: it counts as unstable (infinity) instead of allocating
    /// its companion matrix (720 GB at 3 outputs and na = 100000).
    pub fn spectral_radius(&self) -> f64 {
        let (ny, na) = (self.ny, self.a.len());
        if na == 0 {
            return 0.0;
        }
        if !companion_fits(ny, na) {
            return f64::INFINITY;
        }
        let dim = ny * na;
        let comp = faer::Mat::<f64>::from_fn(dim, dim, |r, c| {
            if r < ny {
                -self.a[c / ny][r * ny + c % ny]
            } else if c == r - ny {
                1.0
            } else {
                0.0
            }
        });
        // Sequential, passed explicitly: faer's global setting is left alone.
        let par = Par::Seq;
        let (mut re, mut im) = (Diag::<f64>::zeros(dim), Diag::<f64>::zeros(dim));
        let mut mem = MemBuffer::new(evd_scratch::<f64>(
            dim,
            ComputeEigenvectors::No,
            ComputeEigenvectors::No,
            par,
            Default::default(),
        ));
        let done = evd_real(
            comp.as_ref(),
            re.as_mut(),
            im.as_mut(),
            None,
            None,
            par,
            MemStack::new(&mut mem),
            Default::default(),
        );
        match done {
            Ok(_) => (0..dim)
                .map(|k| (re[k] * re[k] + im[k] * im[k]).sqrt())
                .fold(0.0, f64::max),
            Err(_) => f64::INFINITY,
        }
    }

    /// Scales every pole by `factor` (A_k -> factor^k A_k): a stable model
    /// with the same structure when the fitted one is not.
    pub fn contract_poles(&mut self, factor: f64) {
        for (k, ak) in self.a.iter_mut().enumerate() {
            let f = factor.powi(k as i32 + 1);
            ak.iter_mut().for_each(|v| *v *= f);
        }
    }

    /// Samples at the start of a free run spoiled by the zero initial state:
    /// the longest input reach plus the time for the slowest pole to decay
    /// to 1 %.
    pub fn warm_up(&self) -> usize {
        let reach = (self.a.len() as i64)
            .max(self.b_first_lag + self.b.len() as i64 - 1)
            .max(0) as usize;
        let rho = self.spectral_radius();
        let decay = if rho <= 1e-12 {
            0
        } else if rho >= 1.0 {
            usize::MAX / 4
        } else {
            ((0.01f64).ln() / rho.ln()).ceil() as usize
        };
        reach.saturating_add(decay)
    }
}

/// Channels `c[channel][t]` as one time-major vector, so that each step's
/// reads are contiguous.
fn time_major<C: AsRef<[f64]>>(c: &[C], n: usize) -> Vec<f64> {
    (0..n).flat_map(|t| c.iter().map(move |v| v.as_ref()[t])).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_order_siso_matches_hand_recursion() {
        // y(t) = 0.5 y(t-1) + 2 u(t-1)
        let p = Poly {
            ny: 1,
            nu: 1,
            a: vec![vec![-0.5]],
            b: vec![vec![2.0]],
            b_first_lag: 1,
        };
        let u = [1.0, 0.0, 0.0, 1.0];
        let y = p.simulate(&[&u]);
        assert_eq!(y[0], [0.0, 2.0, 1.0, 0.5]);
        let meas = [0.0, 10.0, 0.0, 0.0];
        let yp = p.predict(&[&u], &[&meas]);
        assert_eq!(yp[0], [0.0, 2.0, 5.0, 0.0]);
        assert!((p.spectral_radius() - 0.5).abs() < 1e-12);
        assert_eq!(p.warm_up(), 1 + 7);
    }

    /// The definition, sample by sample: every term in one sum.
    fn reference(p: &Poly, u: &[&[f64]], measured: Option<&[&[f64]]>) -> Vec<Vec<f64>> {
        let n = u[0].len();
        let mut y = vec![vec![0.0; n]; p.ny];
        for t in 0..n {
            for i in 0..p.ny {
                let mut acc = 0.0;
                for (j, bj) in p.b.iter().enumerate() {
                    let s = t as i64 - p.b_first_lag - j as i64;
                    if (0..n as i64).contains(&s) {
                        acc += (0..p.nu).map(|l| bj[i * p.nu + l] * u[l][s as usize]).sum::<f64>();
                    }
                }
                for (k, ak) in p.a.iter().enumerate().take(t) {
                    let past = |l: usize| measured.map_or(y[l][t - k - 1], |m| m[l][t - k - 1]);
                    acc -= (0..p.ny).map(|l| ak[i * p.ny + l] * past(l)).sum::<f64>();
                }
                y[i][t] = acc;
            }
        }
        y
    }

    #[test]
    fn coupled_mimo_arx_equals_the_definition() {
        let mut r = crate::rng::Rng::new(8);
        for (ny, nu, na, nb, first, n) in [(3, 3, 10, 10, 1, 700), (2, 5, 3, 41, -20, 333), (1, 2, 2, 1, 0, 5)] {
            let mut p = Poly {
                ny,
                nu,
                a: (0..na)
                    .map(|_| (0..ny * ny).map(|_| 0.3 * r.normal()).collect())
                    .collect(),
                b: (0..nb).map(|_| (0..ny * nu).map(|_| r.normal()).collect()).collect(),
                b_first_lag: first,
            };
            // A stable recursion, so that the free run stays of order one.
            let rho = p.spectral_radius();
            if rho > 0.9 {
                p.contract_poles(0.9 / rho);
            }
            let data: Vec<Vec<f64>> = (0..nu + ny).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
            let u: Vec<&[f64]> = data[..nu].iter().map(|c| c.as_slice()).collect();
            let m: Vec<&[f64]> = data[nu..].iter().map(|c| c.as_slice()).collect();
            for (got, want) in [
                (p.simulate(&u), reference(&p, &u, None)),
                (p.predict(&u, &m), reference(&p, &u, Some(&m))),
            ] {
                for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
                    assert!((g - w).abs() <= 1e-9 * (1.0 + w.abs()), "{g} vs {w}");
                }
                assert_eq!((got.channels(), got.len()), (ny, n));
            }
        }
    }

    #[test]
    fn look_ahead_fir_and_contraction() {
        // y(t) = u(t+1) - u(t-1)
        let p = Poly {
            ny: 1,
            nu: 1,
            a: vec![],
            b: vec![vec![1.0], vec![0.0], vec![-1.0]],
            b_first_lag: -1,
        };
        let u = [1.0, 2.0, 4.0, 8.0];
        assert_eq!(p.simulate(&[&u])[0], [2.0, 3.0, 6.0, -4.0]);
        let mut q = Poly {
            ny: 1,
            nu: 1,
            a: vec![vec![-1.2]],
            b: vec![vec![1.0]],
            b_first_lag: 0,
        };
        assert!(q.spectral_radius() > 1.0);
        q.contract_poles(0.5);
        assert!((q.spectral_radius() - 0.6).abs() < 1e-12);
    }

    #[test]
    fn an_order_beyond_the_stability_check_counts_as_unstable_without_allocating() {
        // na = 100000 at 3 outputs: the companion matrix would take 720 GB.
        let p = Poly {
            ny: 3,
            nu: 1,
            a: vec![vec![0.0; 9]; 100_000],
            b: vec![vec![1.0; 3]],
            b_first_lag: 0,
        };
        assert_eq!(p.spectral_radius(), f64::INFINITY);
        // At the limit it is analysed: zero coefficients put every pole at 0.
        let at_limit = Poly {
            a: vec![vec![0.0; 9]; MAX_COMPANION / 3],
            ..p
        };
        assert_eq!(at_limit.spectral_radius(), 0.0);
    }
}
