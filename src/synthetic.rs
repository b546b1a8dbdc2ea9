//! Seeded synthetic data for tests and benchmarks: a stable MIMO ARX
//! system with its simulated outputs, and random stable SISO recurrences.
//! Layer: identification (it builds `ident::Segment`s from a kernel `Poly`).

use crate::ident::Segment;
use crate::kernel::Poly;
use crate::rng::Rng;

/// Data of the reference benchmark shape: a stable 3 x 3 ARX(10, 10, 1)
/// driven by white noise, plus a little output noise.
pub fn arx_data(n: usize, seed: u64) -> Segment {
    let mut r = Rng::new(seed);
    let (ny, nu, na, nb) = (3, 3, 10, 10);
    let poly = Poly {
        ny,
        nu,
        a: (0..na)
            .map(|k: i32| (0..ny * ny).map(|_| 0.5f64.powi(k + 2) * r.normal()).collect())
            .collect(),
        b: (0..nb).map(|_| (0..ny * nu).map(|_| r.normal()).collect()).collect(),
        b_first_lag: 1,
    };
    let u: Vec<Vec<f64>> = (0..nu).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
    let ur: Vec<&[f64]> = u.iter().map(|c| c.as_slice()).collect();
    let mut y = poly.simulate(&ur);
    y.iter_mut().flatten().for_each(|v| *v += 0.1 * r.normal());
    Segment {
        y: y.into_channels(),
        u,
    }
}

/// A random stable SISO recurrence of order `order` (poles inside 0.95).
pub fn stable_siso(order: usize, r: &mut Rng) -> crate::kernel::siso_filters::Siso {
    // Multiply out prod (1 - p z^-1) over real poles and conjugate pairs.
    let mut a = vec![1.0f64];
    let mut k = 0;
    while k < order {
        let rad = 0.3 + 0.65 * r.uniform();
        let factor: Vec<f64> = if order - k >= 2 {
            let th = std::f64::consts::PI * r.uniform();
            k += 2;
            vec![1.0, -2.0 * rad * th.cos(), rad * rad]
        } else {
            k += 1;
            vec![1.0, -rad]
        };
        let mut next = vec![0.0; a.len() + factor.len() - 1];
        for (i, x) in a.iter().enumerate() {
            for (j, y) in factor.iter().enumerate() {
                next[i + j] += x * y;
            }
        }
        a = next;
    }
    crate::kernel::siso_filters::Siso {
        a: a[1..].to_vec(),
        b: (0..=order).map(|_| r.normal()).collect(),
        first_lag: 0,
    }
}
