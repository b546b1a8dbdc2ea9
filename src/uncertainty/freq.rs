//! Frequency response `G(e^{jw}) = A(e^{jw})^{-1} B(e^{jw})` of a [`PolyModel`].
//!
//! The polynomial matrices are evaluated directly and a small complex linear
//! system is solved per frequency. Expanding `A^{-1} B` into one high-order
//! transfer function per channel (as the thesis's MATLAB script did, Appendix
//! C) loses accuracy quickly with the order, so it is never done here.
//!
//! Layer: analysis (above `ident`). May import `kernel`, `ident`, `data`,
//! `track` and the rest of the analysis layer (`assess`, `uncertainty`);
//! never the workflows (`accuracy`, `nightly`, `bank build`/`refit`) or the CLI.

use faer::{c64, Mat};

use super::poly::PolyModel;
use super::UncertaintyError;

/// A dense complex matrix (`ny x nu` for a frequency response).
pub type CMatrix = Mat<c64>;

/// `G(e^{jw})` at `omega_rad_per_sample` (`w = 2 pi f / fs`).
pub fn freq_response(m: &PolyModel, omega_rad_per_sample: f64) -> Result<CMatrix, UncertaintyError> {
    m.validate()?;
    if !omega_rad_per_sample.is_finite() {
        return Err(UncertaintyError::InvalidFrequency(omega_rad_per_sample));
    }
    eval_checked_model(m, omega_rad_per_sample)
}

/// `G` on a grid of frequencies in Hz, each converted with the model's own
/// sample rate; frequencies beyond Nyquist are refused because they alias.
pub fn freq_response_hz(m: &PolyModel, freqs_hz: &[f64]) -> Result<Vec<CMatrix>, UncertaintyError> {
    m.validate()?;
    freqs_hz
        .iter()
        .map(|&f| eval_checked_model(m, omega_of_hz(m, f)?))
        .collect()
}

/// `w = 2 pi f / fs` after checking `|f| <= fs / 2`.
pub(crate) fn omega_of_hz(m: &PolyModel, f_hz: f64) -> Result<f64, UncertaintyError> {
    if !f_hz.is_finite() {
        return Err(UncertaintyError::InvalidFrequency(f_hz));
    }
    if f_hz.abs() > m.nyquist_hz() {
        return Err(UncertaintyError::AboveNyquist {
            f_hz,
            nyquist_hz: m.nyquist_hz(),
        });
    }
    Ok(2.0 * std::f64::consts::PI * f_hz / m.sample_rate_hz)
}

/// `e^{-j w k}`, from the angle directly so that high lags keep full accuracy.
fn delay(omega: f64, k: f64) -> c64 {
    let t = omega * k;
    c64::new(t.cos(), -t.sin())
}

/// Evaluation for a model that already passed [`PolyModel::validate`].
pub(crate) fn eval_checked_model(m: &PolyModel, omega: f64) -> Result<CMatrix, UncertaintyError> {
    let (ny, nu) = (m.poly.ny, m.poly.nu);
    let mut a = vec![c64::new(0.0, 0.0); ny * ny];
    for i in 0..ny {
        a[i * ny + i] = c64::new(1.0, 0.0);
    }
    for (k, ak) in m.poly.a.iter().enumerate() {
        let z = delay(omega, (k + 1) as f64);
        for (dst, &x) in a.iter_mut().zip(ak) {
            *dst += z * x;
        }
    }
    let mut b = vec![c64::new(0.0, 0.0); ny * nu];
    for (j, bj) in m.poly.b.iter().enumerate() {
        let z = delay(omega, m.poly.b_first_lag as f64 + j as f64);
        for (dst, &x) in b.iter_mut().zip(bj) {
            *dst += z * x;
        }
    }
    lu_solve(&mut a, &mut b, ny, nu).ok_or(UncertaintyError::SingularDenominator {
        omega_rad_per_sample: omega,
    })?;
    Ok(Mat::from_fn(ny, nu, |i, j| b[i * nu + j]))
}

/// Solves `A X = B` in place (`X` replaces `B`), row-major, by Gaussian
/// elimination with partial pivoting. `None` when `A` is numerically singular,
/// i.e. the model has a pole on the unit circle at this frequency.
fn lu_solve(a: &mut [c64], b: &mut [c64], n: usize, m: usize) -> Option<()> {
    let scale = a.iter().map(|x| x.norm()).fold(0.0_f64, f64::max);
    let tiny = scale * f64::EPSILON * (n as f64) * 16.0;
    for col in 0..n {
        let (piv, piv_abs) = (col..n)
            .map(|r| (r, a[r * n + col].norm()))
            .fold((col, -1.0), |best, cur| if cur.1 > best.1 { cur } else { best });
        if !piv_abs.is_finite() || piv_abs <= tiny {
            return None;
        }
        if piv != col {
            for j in 0..n {
                a.swap(col * n + j, piv * n + j);
            }
            for j in 0..m {
                b.swap(col * m + j, piv * m + j);
            }
        }
        let d = a[col * n + col];
        for r in col + 1..n {
            let f = a[r * n + col] / d;
            if f == c64::new(0.0, 0.0) {
                continue;
            }
            for j in col..n {
                let t = a[col * n + j];
                a[r * n + j] -= f * t;
            }
            for j in 0..m {
                let t = b[col * m + j];
                b[r * m + j] -= f * t;
            }
        }
    }
    for col in (0..n).rev() {
        let d = a[col * n + col];
        for j in 0..m {
            let mut s = b[col * m + j];
            for k in col + 1..n {
                s -= a[col * n + k] * b[k * m + j];
            }
            b[col * m + j] = s / d;
        }
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::Poly;

    fn model(ny: usize, nu: usize, a: Vec<Vec<f64>>, b: Vec<Vec<f64>>, lag: i64) -> PolyModel {
        PolyModel {
            poly: Poly {
                ny,
                nu,
                a,
                b,
                b_first_lag: lag,
            },
            sample_rate_hz: 100.0,
            outputs: crate::ident::Output::ALL[..ny].to_vec(),
            input_names: (0..nu).map(|i| format!("u{i}")).collect(),
        }
    }

    fn close(a: c64, b: c64, tol: f64) -> bool {
        (a - b).norm() <= tol * (1.0 + b.norm())
    }

    #[test]
    fn first_order_arx_matches_analytic() {
        // y(t) = 0.8 y(t-1) + 0.5 u(t-1)  =>  G = 0.5 z^-1 / (1 - 0.8 z^-1).
        let m = model(1, 1, vec![vec![-0.8]], vec![vec![0.5]], 1);
        for &w in &[0.0, 0.1, 0.7, 2.0, std::f64::consts::PI] {
            let zi = c64::new(w.cos(), -w.sin());
            let want = zi * 0.5 / (c64::new(1.0, 0.0) - zi * 0.8);
            let got = freq_response(&m, w).unwrap()[(0, 0)];
            assert!(close(got, want, 1e-13), "w={w}: {got} vs {want}");
        }
        // DC gain 0.5 / 0.2 = 2.5, by hand.
        assert!(close(
            freq_response(&m, 0.0).unwrap()[(0, 0)],
            c64::new(2.5, 0.0),
            1e-13
        ));
    }

    #[test]
    fn fir_with_look_ahead_matches_dtft() {
        // h[-2] = 0.3, h[-1] = -1.0, h[0] = 2.0, h[1] = 0.25 (taps at lag -2..=1).
        let h = [0.3, -1.0, 2.0, 0.25];
        let m = model(1, 1, vec![], h.iter().map(|&x| vec![x]).collect(), -2);
        for &w in &[0.05, 0.9, 1.7, 3.0] {
            let want: c64 = h
                .iter()
                .enumerate()
                .map(|(j, &x)| {
                    let n = j as f64 - 2.0;
                    c64::new((w * n).cos(), -(w * n).sin()) * x
                })
                .sum();
            let got = freq_response(&m, w).unwrap()[(0, 0)];
            assert!(close(got, want, 1e-13), "w={w}: {got} vs {want}");
        }
        // At w = pi: sum h[n] (-1)^n = 0.3 + 1.0 + 2.0 - 0.25 = 3.05.
        let g = freq_response(&m, std::f64::consts::PI).unwrap()[(0, 0)];
        assert!(close(g, c64::new(3.05, 0.0), 1e-12), "{g}");
    }

    #[test]
    fn mimo_arx_matches_explicit_inverse() {
        // Two outputs, one input: check A(z) G = B(z) by multiplying back with
        // a hand-written 2x2 inverse (naive, independent of the LU).
        let a1 = vec![-0.5, 0.2, 0.1, -0.3];
        let a2 = vec![0.06, 0.0, -0.02, 0.04];
        let m = model(
            2,
            1,
            vec![a1.clone(), a2.clone()],
            vec![vec![1.0, -0.4], vec![0.3, 0.7]],
            0,
        );
        let w: f64 = 0.63;
        let z1 = c64::new(w.cos(), -w.sin());
        let z2 = z1 * z1;
        let one = c64::new(1.0, 0.0);
        let am = |i: usize, j: usize| {
            let d = if i == j { one } else { c64::new(0.0, 0.0) };
            d + z1 * a1[i * 2 + j] + z2 * a2[i * 2 + j]
        };
        let bm = |i: usize| c64::new(1.0, 0.0) * [1.0, -0.4][i] + z1 * [0.3, 0.7][i];
        let det = am(0, 0) * am(1, 1) - am(0, 1) * am(1, 0);
        let g0 = (am(1, 1) * bm(0) - am(0, 1) * bm(1)) / det;
        let g1 = (-am(1, 0) * bm(0) + am(0, 0) * bm(1)) / det;
        let g = freq_response(&m, w).unwrap();
        assert!(close(g[(0, 0)], g0, 1e-13));
        assert!(close(g[(1, 0)], g1, 1e-13));
    }

    #[test]
    fn pivoting_handles_zero_leading_entry() {
        // A(1) = I + A_1 = [[0, 1], [1, 0]]: elimination without a row swap
        // would divide by the zero leading entry.
        let m = model(
            2,
            2,
            vec![vec![-1.0, 1.0, 1.0, -1.0]],
            vec![vec![1.0, 0.0, 0.0, 1.0]],
            0,
        );
        let g = freq_response(&m, 0.0).unwrap();
        // That A is its own inverse, and B(1) = I.
        assert!(close(g[(0, 1)], c64::new(1.0, 0.0), 1e-14));
        assert!(close(g[(1, 0)], c64::new(1.0, 0.0), 1e-14));
        assert!(g[(0, 0)].norm() < 1e-14 && g[(1, 1)].norm() < 1e-14);
    }

    #[test]
    fn pole_on_unit_circle_is_an_error() {
        // Integrator y(t) = y(t-1) + u(t-1): A(1) = 0.
        let m = model(1, 1, vec![vec![-1.0]], vec![vec![1.0]], 1);
        assert!(matches!(
            freq_response(&m, 0.0),
            Err(UncertaintyError::SingularDenominator { .. })
        ));
    }

    #[test]
    fn hz_grid_uses_sample_rate_and_refuses_above_nyquist() {
        let m = model(1, 1, vec![vec![-0.8]], vec![vec![0.5]], 1);
        let g = freq_response_hz(&m, &[10.0]).unwrap();
        let direct = freq_response(&m, 2.0 * std::f64::consts::PI * 10.0 / 100.0).unwrap();
        assert!(close(g[0][(0, 0)], direct[(0, 0)], 1e-15));
        assert!(matches!(
            freq_response_hz(&m, &[50.5]),
            Err(UncertaintyError::AboveNyquist { .. })
        ));
    }

    #[test]
    fn malformed_model_is_refused() {
        let m = model(2, 1, vec![vec![0.0; 3]], vec![vec![1.0, 1.0]], 1);
        assert!(matches!(freq_response(&m, 0.1), Err(UncertaintyError::InvalidModel(_))));
    }
}
