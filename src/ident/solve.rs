//! Normal equations, solved with faer: Cholesky when the Gram is positive
//! definite, an eigenvalue pseudo-inverse when it is not. Matrices here hold
//! tens to a few thousand regressors, one solve per output, so faer runs
//! sequentially inside whatever rayon task called it.
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{self_adjoint_evd, self_adjoint_evd_scratch, ComputeEigenvectors};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};

/// How faer runs here: sequentially, inside the rayon task of one output.
/// Passed to every call instead of set as faer's global parallelism, which
/// would change how every other faer user in the process runs.
const PAR: Par = Par::Seq;

/// Condition numbers above this make the fit untrustworthy: a warning is logged.
pub const POOR_CONDITION: f64 = 1e10;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    Cholesky,
    /// Rank-revealing fallback: eigen-decomposition with small eigenvalues dropped.
    Eigen,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub theta: Vec<f64>,
    /// Residual sum of squares (without the ridge penalty).
    pub rss: f64,
    /// 2-norm condition number of the (regularised) normal matrix.
    pub condition: f64,
    pub method: Method,
}

/// The Cholesky factor L (lower triangle, zeros above) of a symmetric `m`
/// read from its lower triangle; None if `m` is not positive definite.
fn cholesky(m: &Mat<f64>) -> Option<Mat<f64>> {
    use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
    let n = m.nrows();
    let mut l = Mat::<f64>::from_fn(n, n, |i, j| if i >= j { m[(i, j)] } else { 0.0 });
    let mut mem = MemBuffer::new(cholesky_in_place_scratch::<f64>(n, PAR, Default::default()));
    cholesky_in_place(
        l.as_mut(),
        Default::default(),
        PAR,
        MemStack::new(&mut mem),
        Default::default(),
    )
    .ok()?;
    // The factorisation leaves the strict upper triangle as it found it.
    for j in 0..n {
        for i in 0..j {
            l[(i, j)] = 0.0;
        }
    }
    Some(l)
}

/// `x` solving L L' x = `rhs` for a Cholesky factor `l`.
fn cholesky_solve(l: &Mat<f64>, rhs: &Mat<f64>) -> Mat<f64> {
    use faer::linalg::cholesky::llt::solve::{solve_in_place, solve_in_place_scratch};
    let mut x = rhs.clone();
    let mut mem = MemBuffer::new(solve_in_place_scratch::<f64>(l.nrows(), x.ncols(), PAR));
    solve_in_place(l.as_ref(), x.as_mut(), PAR, MemStack::new(&mut mem));
    x
}

/// Eigenvalues (nondecreasing) of a symmetric `m` read from its lower
/// triangle, and the eigenvectors as columns when `vectors`.
fn symmetric_eigen(m: &Mat<f64>, vectors: bool) -> Option<(Vec<f64>, Option<Mat<f64>>)> {
    let n = m.nrows();
    let (want, mut u) = if vectors {
        (ComputeEigenvectors::Yes, Some(Mat::<f64>::zeros(n, n)))
    } else {
        (ComputeEigenvectors::No, None)
    };
    let mut s = Diag::<f64>::zeros(n);
    let mut mem = MemBuffer::new(self_adjoint_evd_scratch::<f64>(n, want, PAR, Default::default()));
    self_adjoint_evd(
        m.as_ref(),
        s.as_mut(),
        u.as_mut().map(|u| u.as_mut()),
        PAR,
        MemStack::new(&mut mem),
        Default::default(),
    )
    .ok()?;
    Some(((0..n).map(|k| s[k]).collect(), u))
}

/// `m v`.
fn times(m: &Mat<f64>, v: &Mat<f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(m.nrows(), v.ncols());
    matmul(out.as_mut(), Accum::Replace, m.as_ref(), v.as_ref(), 1.0, PAR);
    out
}

/// Solves (A + R) theta = b for symmetric A (p x p, row-major), where R is the
/// ridge matrix (`lambda * I` when `ridge_matrix` is None), and reports the
/// residual sum of squares `yy - 2 theta'b + theta'A theta`.
pub fn solve_normal(a: &[f64], b: &[f64], yy: f64, ridge: f64, ridge_matrix: Option<&[f64]>) -> Solution {
    let p = b.len();
    let m = Mat::<f64>::from_fn(p, p, |i, j| {
        let r = match ridge_matrix {
            Some(rm) => ridge * rm[i * p + j],
            None if i == j => ridge,
            None => 0.0,
        };
        a[i * p + j] + r
    });
    let rhs = Mat::<f64>::from_fn(p, 1, |i, _| b[i]);
    let llt = cholesky(&m);
    let condition = match &llt {
        Some(llt) if p > EXACT_CONDITION_MAX => estimated_condition(&m, llt),
        _ => {
            let eig = symmetric_eigen(&m, false).map(|(v, _)| v).unwrap_or_default();
            let (lo, hi) = eig
                .iter()
                .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| (lo.min(*v), hi.max(v.abs())));
            if lo > 0.0 {
                hi / lo
            } else {
                f64::INFINITY
            }
        }
    };
    let (theta, method) = match llt {
        Some(llt) if condition.is_finite() && condition < 1e15 => {
            let x = cholesky_solve(&llt, &rhs);
            ((0..p).map(|i| x[(i, 0)]).collect::<Vec<_>>(), Method::Cholesky)
        }
        _ => (pseudo_solve(&m, b), Method::Eigen),
    };
    let mut quad = 0.0;
    for i in 0..p {
        let mut s = 0.0;
        for j in 0..p {
            s += a[i * p + j] * theta[j];
        }
        quad += theta[i] * (s - 2.0 * b[i]);
    }
    Solution {
        rss: (yy + quad).max(0.0),
        theta,
        condition,
        method,
    }
}

/// Above this many regressors the condition number is estimated by power
/// iterations instead of a full eigenvalue decomposition, which would cost
/// far more than the solve itself (O(p^2) per iteration against O(p^3)).
const EXACT_CONDITION_MAX: usize = 400;

/// Iterations of each power iteration; the estimate approaches the true
/// extreme eigenvalues from inside, typically within a few percent.
const POWER_ITERATIONS: usize = 40;

/// lambda_max / lambda_min of a positive definite `m`: power iteration on
/// `m`, inverse iteration through its Cholesky factor. Deterministic start.
fn estimated_condition(m: &Mat<f64>, llt: &Mat<f64>) -> f64 {
    let p = m.nrows();
    let start = || Mat::<f64>::from_fn(p, 1, |i, _| 1.0 + 0.5 * ((i * 7919) % 13) as f64 / 13.0);
    let norm = |v: &Mat<f64>| (0..p).map(|i| v[(i, 0)] * v[(i, 0)]).sum::<f64>().sqrt();
    let rayleigh = |step: &dyn Fn(&Mat<f64>) -> Mat<f64>| {
        let mut v = start();
        let mut lam = 0.0;
        for _ in 0..POWER_ITERATIONS {
            let n = norm(&v);
            if !(n > 0.0 && n.is_finite()) {
                return f64::NAN;
            }
            let u = Mat::<f64>::from_fn(p, 1, |i, _| v[(i, 0)] / n);
            v = step(&u);
            lam = (0..p).map(|i| u[(i, 0)] * v[(i, 0)]).sum::<f64>();
        }
        lam
    };
    let hi = rayleigh(&|u| times(m, u));
    let inv = rayleigh(&|u| cholesky_solve(llt, u));
    if inv > 0.0 && hi.is_finite() {
        hi * inv
    } else {
        f64::INFINITY
    }
}

/// Minimum-norm solution through the eigen-decomposition, dropping
/// eigenvalues below p * eps * lambda_max (numerical rank).
fn pseudo_solve(m: &Mat<f64>, b: &[f64]) -> Vec<f64> {
    let p = b.len();
    let Some((vals, Some(u))) = symmetric_eigen(m, true) else {
        return vec![0.0; p];
    };
    let top = vals.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let tol = p as f64 * f64::EPSILON * top;
    let mut theta = vec![0.0; p];
    for (k, lam) in vals.iter().enumerate() {
        if *lam <= tol {
            continue;
        }
        let coef: f64 = (0..p).map(|i| u[(i, k)] * b[i]).sum::<f64>() / lam;
        for (i, t) in theta.iter_mut().enumerate() {
            *t += coef * u[(i, k)];
        }
    }
    theta
}

/// Residual sums of squares of every nested prefix of the regressors from one
/// Cholesky factorisation of the augmented matrix [[A, b], [b', yy]]:
/// RSS(p) = yy - sum_{k < p} l_k^2 where l is the last row of its factor.
/// Returns None when A is not positive definite.
pub fn nested_rss(a: &[f64], b: &[f64], yy: f64) -> Option<Vec<f64>> {
    let p = b.len();
    let m = Mat::<f64>::from_fn(p + 1, p + 1, |i, j| match (i == p, j == p) {
        (false, false) => a[i * p + j],
        (true, false) => b[j],
        (false, true) => b[i],
        (true, true) => yy * (1.0 + 1e-13) + f64::MIN_POSITIVE,
    });
    let l = cholesky(&m)?;
    let mut out = Vec::with_capacity(p + 1);
    let mut acc = yy;
    out.push(acc);
    for k in 0..p {
        acc -= l[(p, k)] * l[(p, k)];
        out.push(acc.max(0.0));
    }
    Some(out)
}

/// Solves the nested prefix problem of size `k` from the same normal matrix.
pub fn prefix_solution(a: &[f64], b: &[f64], yy: f64, k: usize) -> Solution {
    let p = b.len();
    let sub: Vec<f64> = (0..k).flat_map(|i| (0..k).map(move |j| a[i * p + j])).collect();
    solve_normal(&sub, &b[..k], yy, 0.0, None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use faer::linalg::solvers::Solve;
    use faer::Side;

    /// The explicit-parallelism calls agree with faer's high-level API,
    /// which runs at faer's global parallelism: never set here (setting it
    /// would change every other test in the process), so it may be
    /// parallel and round differently; hence a tolerance, not the bits.
    #[test]
    fn explicit_parallelism_agrees_with_the_high_level_api() {
        let mut r = Rng::new(5);
        let (n, p) = (200, 40);
        let x: Vec<f64> = (0..n * p).map(|_| r.normal()).collect();
        let m = Mat::<f64>::from_fn(p, p, |i, j| (0..n).map(|k| x[k * p + i] * x[k * p + j]).sum::<f64>());
        let rhs = Mat::<f64>::from_fn(p, 2, |i, j| (i * 3 + j) as f64 - 20.0);
        // Largest difference relative to the largest entry of `want`.
        let off = |got: &Mat<f64>, want: &Mat<f64>| -> f64 {
            assert_eq!((got.nrows(), got.ncols()), (want.nrows(), want.ncols()));
            let (mut diff, mut scale) = (0.0f64, 0.0f64);
            for j in 0..want.ncols() {
                for i in 0..want.nrows() {
                    diff = diff.max((got[(i, j)] - want[(i, j)]).abs());
                    scale = scale.max(want[(i, j)].abs());
                }
            }
            diff / scale
        };
        let llt = m.llt(Side::Lower).expect("positive definite");
        let l = cholesky(&m).expect("positive definite");
        assert!(off(&l, &llt.L().to_owned()) <= 1e-12);
        assert!(off(&cholesky_solve(&l, &rhs), &llt.solve(&rhs)) <= 1e-10);
        assert!(off(&times(&m, &rhs), &(&m * &rhs)) <= 1e-12);
        let evd = m.self_adjoint_eigen(Side::Lower).expect("eigen");
        let (vals, u) = symmetric_eigen(&m, true).expect("eigen");
        let top = evd.S()[p - 1].abs();
        for (k, v) in vals.iter().enumerate() {
            assert!((v - evd.S()[k]).abs() <= 1e-12 * top, "eigenvalue {k}");
        }
        // Eigenvectors agree up to sign (the eigenvalues of this Gram are distinct).
        let u = u.expect("vectors");
        let high_u = evd.U().to_owned();
        for k in 0..p {
            let dot: f64 = (0..p).map(|i| u[(i, k)] * high_u[(i, k)]).sum();
            assert!((dot.abs() - 1.0).abs() <= 1e-8, "eigenvector {k}: {dot}");
        }
        let only = symmetric_eigen(&m, false).expect("eigen").0;
        let high = m.self_adjoint_eigenvalues(Side::Lower).unwrap();
        assert_eq!(only.len(), high.len());
        for (a, b) in only.iter().zip(&high) {
            assert!((a - b).abs() <= 1e-12 * top, "{a} vs {b}");
        }
        // Not positive definite: refused, as faer's own factorisation refuses it.
        let neg = Mat::<f64>::from_fn(2, 2, |i, j| if i == j { -1.0 } else { 0.0 });
        assert!(cholesky(&neg).is_none() && neg.llt(Side::Lower).is_err());
    }

    #[test]
    fn estimated_condition_matches_the_eigenvalues() {
        let mut r = Rng::new(11);
        let (n, p) = (300, 60);
        let x: Vec<f64> = (0..n * p).map(|_| r.normal()).collect();
        // Columns of very different scales: condition in the thousands.
        let m = Mat::<f64>::from_fn(p, p, |i, j| {
            let s = (1.0 + i as f64) * (1.0 + j as f64);
            (0..n).map(|k| x[k * p + i] * x[k * p + j]).sum::<f64>() * s
        });
        let eig = m.self_adjoint_eigenvalues(Side::Lower).expect("eigenvalues");
        let exact = eig.iter().fold(0.0f64, |a, v| a.max(*v)) / eig.iter().fold(f64::INFINITY, |a, v| a.min(*v));
        let llt = cholesky(&m).expect("positive definite");
        let est = estimated_condition(&m, &llt);
        assert!(exact > 1e3, "{exact}");
        assert!((est / exact - 1.0).abs() < 0.05, "estimate {est} vs exact {exact}");
    }

    /// A least-squares problem with a known answer: b = A theta exactly.
    fn problem(p: usize, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut r = Rng::new(seed);
        let n = 3 * p;
        let x: Vec<f64> = (0..n * p).map(|_| r.normal()).collect();
        let theta: Vec<f64> = (0..p).map(|_| r.normal()).collect();
        let mut a = vec![0.0; p * p];
        for i in 0..p {
            for j in 0..p {
                a[i * p + j] = (0..n).map(|t| x[t * p + i] * x[t * p + j]).sum();
            }
        }
        let b = (0..p).map(|i| (0..p).map(|j| a[i * p + j] * theta[j]).sum()).collect();
        (a, b, theta)
    }

    #[test]
    fn cholesky_recovers_known_solution() {
        let (a, b, theta) = problem(12, 3);
        let yy: f64 = theta.iter().zip(&b).map(|(t, v)| t * v).sum();
        let s = solve_normal(&a, &b, yy, 0.0, None);
        assert_eq!(s.method, Method::Cholesky);
        for (x, y) in s.theta.iter().zip(&theta) {
            assert!((x - y).abs() < 1e-10);
        }
        assert!(s.rss < 1e-9 * yy);
        assert!(s.condition > 1.0 && s.condition.is_finite());
    }

    #[test]
    fn singular_matrix_falls_back_to_minimum_norm() {
        // Two identical regressors: the minimum-norm answer splits the weight.
        let a = vec![2.0, 2.0, 2.0, 2.0];
        let b = vec![2.0, 2.0];
        let s = solve_normal(&a, &b, 2.0, 0.0, None);
        assert_eq!(s.method, Method::Eigen);
        assert!((s.theta[0] - 0.5).abs() < 1e-12 && (s.theta[1] - 0.5).abs() < 1e-12);
        assert!(s.rss < 1e-12);
    }

    #[test]
    fn ridge_shrinks_and_nested_losses_match_separate_fits() {
        let (a, b, _) = problem(6, 9);
        let yy = 1e3;
        let free = solve_normal(&a, &b, yy, 0.0, None);
        let shrunk = solve_normal(&a, &b, yy, 50.0, None);
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>();
        assert!(norm(&shrunk.theta) < norm(&free.theta));
        let nested = nested_rss(&a, &b, yy).unwrap();
        for (k, rss) in nested.iter().enumerate().skip(1) {
            let sep = prefix_solution(&a, &b, yy, k);
            assert!((rss - sep.rss).abs() < 1e-8 * yy, "k={k}: {rss} vs {}", sep.rss);
        }
    }
}
