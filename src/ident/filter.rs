//! Running a model over data on the CPU: free-run simulation (what estimation
//! does: the irregularity is never measured) and one-step prediction (what
//! the least-squares fit minimises).

use rayon::prelude::*;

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
    pub fn simulate(&self, u: &[&[f64]]) -> Vec<Vec<f64>> {
        self.run(u, None)
    }

    /// One-step-ahead prediction: past outputs are the measured `y`.
    pub fn predict(&self, u: &[&[f64]], y: &[&[f64]]) -> Vec<Vec<f64>> {
        self.run(u, Some(y))
    }

    fn run(&self, u: &[&[f64]], measured: Option<&[&[f64]]>) -> Vec<Vec<f64>> {
        let (ny, nu) = (self.ny, self.nu);
        let n = u.first().map_or(0, |c| c.len());
        // Time-major working copies keep each step's reads contiguous.
        let ut: Vec<f64> = (0..n).flat_map(|t| (0..nu).map(move |j| u[j][t])).collect();
        let mt: Option<Vec<f64>> = measured.map(|y| (0..n).flat_map(|t| (0..ny).map(move |i| y[i][t])).collect());
        let mut yt = vec![0.0; n * ny];
        for t in 0..n {
            for i in 0..ny {
                let mut acc = 0.0;
                for (j, bj) in self.b.iter().enumerate() {
                    let s = t as i64 - self.b_first_lag - j as i64;
                    if s < 0 || s >= n as i64 {
                        continue;
                    }
                    let row = &ut[s as usize * nu..s as usize * nu + nu];
                    let coef = &bj[i * nu..i * nu + nu];
                    acc += coef.iter().zip(row).map(|(c, v)| c * v).sum::<f64>();
                }
                for (k, ak) in self.a.iter().enumerate() {
                    let lag = k + 1;
                    if lag > t {
                        break;
                    }
                    let src = mt.as_deref().unwrap_or(&yt);
                    let row = &src[(t - lag) * ny..(t - lag) * ny + ny];
                    let coef = &ak[i * ny..i * ny + ny];
                    acc -= coef.iter().zip(row).map(|(c, v)| c * v).sum::<f64>();
                }
                yt[t * ny + i] = acc;
            }
        }
        (0..ny).map(|i| (0..n).map(|t| yt[t * ny + i]).collect()).collect()
    }

    /// Spectral radius of the output recurrence (largest |pole| of det A(z));
    /// >= 1 means the free run diverges.
    pub fn spectral_radius(&self) -> f64 {
        let (ny, na) = (self.ny, self.a.len());
        if na == 0 {
            return 0.0;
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
        match comp.eigenvalues() {
            Ok(ev) => ev
                .iter()
                .map(|z| (z.re * z.re + z.im * z.im).sqrt())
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

    /// Runs the model over many independent records in parallel (rayon).
    pub fn simulate_many(&self, runs: &[Vec<Vec<f64>>]) -> Vec<Vec<Vec<f64>>> {
        runs.par_iter()
            .map(|u| {
                let r: Vec<&[f64]> = u.iter().map(|c| c.as_slice()).collect();
                self.simulate(&r)
            })
            .collect()
    }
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
        assert_eq!(y[0], vec![0.0, 2.0, 1.0, 0.5]);
        let meas = [0.0, 10.0, 0.0, 0.0];
        let yp = p.predict(&[&u], &[&meas]);
        assert_eq!(yp[0], vec![0.0, 2.0, 5.0, 0.0]);
        assert!((p.spectral_radius() - 0.5).abs() < 1e-12);
        assert_eq!(p.warm_up(), 1 + 7);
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
        assert_eq!(p.simulate(&[&u])[0], vec![2.0, 3.0, 6.0, -4.0]);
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
}
