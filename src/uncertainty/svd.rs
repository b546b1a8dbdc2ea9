//! Singular value decomposition of complex matrices and singular values of a
//! model over frequency (MATLAB `sigma`), via faer.
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::svd::{self as fsvd, ComputeSvdVectors};
use faer::{c64, Mat, Par};

use super::freq::{eval_checked_model, omega_of_hz, CMatrix};
use super::poly::PolyModel;
use super::UncertaintyError;

/// Thin SVD `M = U diag(sigma) V^*`, singular values in nonincreasing order;
/// column 0 of `u` / `v` is `U_max` / `V_max` of thesis eq. 4.2.
#[derive(Debug, Clone)]
pub struct ComplexSvd {
    /// Left singular vectors, `nrows x k`, `k = min(nrows, ncols)`.
    pub u: CMatrix,
    /// Singular values, length `k`, nonincreasing.
    pub sigma: Vec<f64>,
    /// Right singular vectors, `ncols x k`.
    pub v: CMatrix,
}

fn check_finite(m: &CMatrix) -> Result<(), UncertaintyError> {
    if m.nrows() == 0 || m.ncols() == 0 {
        return Err(UncertaintyError::EmptyMatrix);
    }
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            let x = m[(i, j)];
            if !(x.re.is_finite() && x.im.is_finite()) {
                return Err(UncertaintyError::NonFiniteMatrix);
            }
        }
    }
    Ok(())
}

/// Sequential (`Par::Seq`) so that callers may run many of these inside rayon
/// tasks without oversubscribing.
fn run_svd(m: &CMatrix, vectors: bool) -> Result<ComplexSvd, UncertaintyError> {
    check_finite(m)?;
    let (r, c) = (m.nrows(), m.ncols());
    let k = r.min(c);
    let mode = if vectors {
        ComputeSvdVectors::Thin
    } else {
        ComputeSvdVectors::No
    };
    let par = Par::Seq;
    let mut s = Diag::<c64>::zeros(k);
    let mut u = Mat::<c64>::zeros(r, if vectors { k } else { 0 });
    let mut v = Mat::<c64>::zeros(c, if vectors { k } else { 0 });
    let mut buf = MemBuffer::new(fsvd::svd_scratch::<c64>(r, c, mode, mode, par, Default::default()));
    let (u_out, v_out) = if vectors {
        (Some(u.as_mut()), Some(v.as_mut()))
    } else {
        (None, None)
    };
    fsvd::svd(
        m.as_ref(),
        s.as_mut(),
        u_out,
        v_out,
        par,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .map_err(|_| UncertaintyError::SvdNoConvergence)?;
    let sigma = s.column_vector().iter().map(|x| x.re).collect();
    Ok(ComplexSvd { u, sigma, v })
}

/// Full thin SVD with singular vectors.
pub fn svd(m: &CMatrix) -> Result<ComplexSvd, UncertaintyError> {
    run_svd(m, true)
}

/// Singular values only (cheaper: no vectors are accumulated).
pub fn singular_values(m: &CMatrix) -> Result<Vec<f64>, UncertaintyError> {
    run_svd(m, false).map(|s| s.sigma)
}

/// Singular values of `G(e^{j 2 pi f / fs})` for each frequency, like MATLAB
/// `sigma`: one nonincreasing vector of `min(ny, nu)` values per frequency.
pub fn sigma(m: &PolyModel, freqs_hz: &[f64]) -> Result<Vec<Vec<f64>>, UncertaintyError> {
    m.validate()?;
    freqs_hz
        .iter()
        .map(|&f| singular_values(&eval_checked_model(m, omega_of_hz(m, f)?)?))
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::kernel::Poly;

    /// Builds a 3x3 complex matrix from (re, im) pairs typed row by row.
    pub(crate) fn cmat3(rows: [[(f64, f64); 3]; 3]) -> CMatrix {
        Mat::from_fn(3, 3, |i, j| c64::new(rows[i][j].0, rows[i][j].1))
    }

    /// G(e^{j7.0}) of the nominal 52 t model, thesis section 4.2.1.
    pub(crate) fn thesis_g_7_0() -> CMatrix {
        cmat3([
            [(-10.9990, -12.9412), (-0.2203, 0.4728), (2.9353, 15.8930)],
            [(-1.4298, 0.4482), (9.9854, -9.4613), (2.4379, -1.1657)],
            [(-6.7775, -3.3851), (0.4933, -0.1549), (1.9691, 3.8661)],
        ])
    }

    /// Delta(e^{j7.0}) for 1 % mass increase, thesis section 4.2.1.
    pub(crate) fn thesis_delta_m1() -> CMatrix {
        cmat3([
            [(-0.0708, -0.1193), (0.0130, 0.0026), (0.1580, 1.0062)],
            [(0.0200, -0.0225), (-0.0865, 0.0833), (0.1016, -0.0300)],
            [(-0.0834, -0.0481), (0.0031, -0.0007), (0.1408, 0.2781)],
        ])
    }

    /// Delta(e^{j7.2}) for 7 % mass increase, thesis section 4.2.1.
    pub(crate) fn thesis_delta_m7() -> CMatrix {
        cmat3([
            [(-1.9071, 5.7153), (0.4696, 0.0459), (0.8488, 1.3735)],
            [(0.5413, -0.5248), (-6.1680, -1.5133), (-0.5628, 0.2823)],
            [(0.0742, 2.5265), (-0.1721, -0.2938), (0.4964, 0.2331)],
        ])
    }

    fn assert_sv(m: &CMatrix, want: [f64; 3], tol: f64) {
        let s = svd(m).unwrap();
        for (g, w) in s.sigma.iter().zip(want) {
            assert!((g - w).abs() <= tol, "sigma {:?} vs thesis {want:?}", s.sigma);
        }
        let only = singular_values(m).unwrap();
        for (a, b) in only.iter().zip(&s.sigma) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn thesis_nominal_g_singular_values() {
        assert_sv(&thesis_g_7_0(), [25.1881, 13.6667, 1.9917], 1e-3);
    }

    #[test]
    fn thesis_delta_1_percent_singular_values() {
        assert_sv(&thesis_delta_m1(), [1.0819, 0.1301, 0.0488], 1e-3);
        // Eq. 4.4: y = sigma_max U_max = [-0.5524-0.8668j, -0.0767+0.0650j,
        // -0.2500-0.2033j]; compare magnitudes (the SVD fixes U only up to phase).
        let s = svd(&thesis_delta_m1()).unwrap();
        for (i, (re, im)) in [(-0.5524, -0.8668), (-0.0767, 0.0650), (-0.2500, -0.2033)]
            .into_iter()
            .enumerate()
        {
            let dev = s.sigma[0] * s.u[(i, 0)].norm();
            assert!((dev - f64::hypot(re, im)).abs() < 2e-3, "output {i}: {dev}");
        }
        // V_max = [0.1454, 0.0017-0.0084j, -0.9064+0.3965j] up to phase.
        for (i, (re, im)) in [(0.1454, 0.0), (0.0017, -0.0084), (-0.9064, 0.3965)]
            .into_iter()
            .enumerate()
        {
            assert!((s.v[(i, 0)].norm() - f64::hypot(re, im)).abs() < 1e-3);
        }
    }

    #[test]
    fn thesis_delta_7_percent_singular_values_and_deviation() {
        let m = thesis_delta_m7();
        assert_sv(&m, [7.1561, 5.9995, 0.1802], 1e-3);
        // Eq. 4.5: |sigma_max U_max| per irregularity = 5.33, 4.28, 2.10 mm.
        let s = svd(&m).unwrap();
        for (i, want) in [5.33, 4.28, 2.10].into_iter().enumerate() {
            let dev = s.sigma[0] * s.u[(i, 0)].norm();
            assert!((dev - want).abs() <= 0.006, "output {i}: {dev} vs {want}");
        }
        // Thesis U_max up to a common phase: |U_max| = |-0.2560+0.7002j|, ...
        for (i, (re, im)) in [(-0.2560, 0.7002), (0.3687, -0.4711), (0.0348, 0.2917)]
            .into_iter()
            .enumerate()
        {
            let want = f64::hypot(re, im);
            assert!((s.u[(i, 0)].norm() - want).abs() < 1e-3);
        }
    }

    #[test]
    fn svd_reconstructs_the_matrix() {
        let m = thesis_g_7_0();
        let s = svd(&m).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                let r: c64 = (0..3).map(|k| s.u[(i, k)] * s.sigma[k] * s.v[(j, k)].conj()).sum();
                assert!((r - m[(i, j)]).norm() < 1e-10);
            }
        }
    }

    #[test]
    fn sigma_of_static_gain_is_its_singular_values() {
        // FIR with one tap at lag 0: G = B_0 at every frequency. B_0 = diag(3, -2)
        // rotated has singular values 3 and 2 (by hand).
        let (c, s) = (0.6_f64, 0.8_f64);
        let b0 = vec![3.0 * c, 2.0 * s, 3.0 * s, -2.0 * c];
        let m = PolyModel {
            poly: Poly {
                ny: 2,
                nu: 2,
                a: vec![],
                b: vec![b0],
                b_first_lag: 0,
            },
            sample_rate_hz: 50.0,
            outputs: vec![crate::ident::Output::LatLeft, crate::ident::Output::VertLeft],
            input_names: vec!["x".into(), "y".into()],
        };
        let sv = sigma(&m, &[0.0, 3.0, 25.0]).unwrap();
        for row in sv {
            assert!((row[0] - 3.0).abs() < 1e-12 && (row[1] - 2.0).abs() < 1e-12, "{row:?}");
        }
    }

    #[test]
    fn non_finite_matrix_is_refused() {
        let mut m = thesis_g_7_0();
        m[(1, 1)] = c64::new(f64::NAN, 0.0);
        assert!(matches!(svd(&m), Err(UncertaintyError::NonFiniteMatrix)));
    }
}
