//! Linear-parameter-varying inverse models: every input coefficient is a
//! low-order polynomial in the local speed and the run's mass,
//! B(v, m) = B_0 + sum_p B_p vn^p + sum_q B_q mn^q (vn, mn normalised), fitted in one least-
//! squares problem over all conditions. It is an ordinary model on expanded
//! inputs u_j * vn(t)^p * mn^q, so fitting, estimating, the GPU path and the
//! nightly job need nothing new; the output recursion A stays constant.
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

use crate::kernel::Signals;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Lpv {
    pub speed_order: usize,
    pub mass_order: usize,
    pub speed_ref_mps: f64,
    pub speed_span_mps: f64,
    pub mass_ref_kg: f64,
    pub mass_span_kg: f64,
}

impl Lpv {
    /// Basis terms per input as (speed power, mass power): 1, vn..vn^P,
    /// mn..mn^Q. No cross terms: calibration grids vary speed and mass
    /// along separate axes, where vn mn would be collinear with vn or mn.
    pub fn terms(&self) -> Vec<(usize, usize)> {
        let speed = (0..=self.speed_order).map(|p| (p, 0));
        let mass = (1..=self.mass_order).map(|q| (0, q));
        speed.chain(mass).collect()
    }

    /// Basis values at one condition.
    pub fn basis(&self, speed: f64, mass: f64) -> Vec<f64> {
        let vn = (speed - self.speed_ref_mps) / self.speed_span_mps;
        let mn = (mass - self.mass_ref_kg) / self.mass_span_kg;
        self.terms()
            .iter()
            .map(|(p, q)| vn.powi(*p as i32) * mn.powi(*q as i32))
            .collect()
    }

    /// Expands base inputs `u[j][t]` into `u[j * K + k][t] = u[j][t] * basis_k(v(t), m)`.
    /// `speed` has one value per sample of `u`.
    pub fn expand(&self, u: &Signals, speed: &[f64], mass: f64) -> Signals {
        let basis: Vec<Vec<f64>> = speed.iter().map(|v| self.basis(*v, mass)).collect();
        let k = self.terms().len();
        let expanded = u
            .iter()
            .flat_map(|ch| (0..k).map(move |b| (ch, b)))
            .map(|(ch, b)| ch.iter().zip(&basis).map(|(x, bs)| x * bs[b]).collect::<Vec<f64>>());
        // Equal lengths by construction; the size was counted in the fit's
        // and the estimate's memory before the inputs were prepared.
        Signals::from_channels(expanded).expect("expanded channels of one length")
    }

    /// Collapses expanded input coefficients (`b[m]` row-major ny x (nu K))
    /// to ordinary ones at one condition (row-major ny x nu).
    pub fn collapse(&self, b: &[Vec<f64>], ny: usize, nu: usize, speed: f64, mass: f64) -> Vec<Vec<f64>> {
        let basis = self.basis(speed, mass);
        let k = basis.len();
        b.iter()
            .map(|bm| {
                (0..ny)
                    .flat_map(|i| (0..nu).map(move |j| (i, j)))
                    .map(|(i, j)| (0..k).map(|t| bm[i * nu * k + j * k + t] * basis[t]).sum())
                    .collect()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expansion_and_collapse_agree() {
        let l = Lpv {
            speed_order: 2,
            mass_order: 1,
            speed_ref_mps: 25.0,
            speed_span_mps: 5.0,
            mass_ref_kg: 56_000.0,
            mass_span_kg: 4_000.0,
        };
        assert_eq!(l.terms(), vec![(0, 0), (1, 0), (2, 0), (0, 1)]);
        let b = l.basis(30.0, 60_000.0);
        assert_eq!(b, vec![1.0, 1.0, 1.0, 1.0]);
        let b = l.basis(20.0, 56_000.0);
        assert_eq!(b, vec![1.0, -1.0, 1.0, 0.0]);
        // One output, one input: y = sum_k theta_k u * basis_k equals the collapsed coefficient times u.
        let theta = vec![vec![0.5, 1.0, -2.0, 0.25]];
        let u = Signals::from_channels(vec![vec![2.0]]).unwrap();
        let e = l.expand(&u, &[27.0], 58_000.0);
        assert_eq!((e.channels(), e.len()), (4, 1));
        let direct: f64 = theta[0].iter().zip(&e).map(|(t, c)| t * c[0]).sum();
        let c = l.collapse(&theta, 1, 1, 27.0, 58_000.0);
        assert!((c[0][0] * 2.0 - direct).abs() < 1e-12);
    }
}
