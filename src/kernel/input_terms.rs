//! The input part of a MIMO model, `sum_j B_j u(t - b_first_lag - j)`, for
//! every output: the bulk of the work when a model runs over a record (a
//! 241-tap two-sided FIR over five inputs is 1205 multiply-adds per output
//! sample). It does not depend on earlier outputs, so it runs in parallel
//! along time: blocks of 64 samples, eight vectors of eight, accumulate tap
//! after tap in registers, and blocks are spread over the threads.
//!
//! Layer: kernels (the bottom). May import `simd` (and `rng` in tests) only.

use super::poly::Poly;
use super::signals::Signals;
use crate::simd::{F64x8, Isa, Kernel8};
use rayon::prelude::*;

/// Output samples one kernel pass accumulates in registers.
const BLOCK: usize = 64;

/// Samples per parallel task (a multiple of [`BLOCK`]).
const TASK: usize = 64 * BLOCK;

/// `v[i][t] = sum_j sum_k b[k][i nu + j] u[j][t - first - k]`, input samples
/// outside the record counting as zero; `v[i]` has `u[0].len()` values.
pub fn input_terms(poly: &Poly, u: &[&[f64]]) -> Signals {
    input_terms_on(Isa::best(), poly, u)
}

/// [`input_terms`] on a chosen instruction set (every one gives the same bytes).
pub fn input_terms_on(isa: Isa, poly: &Poly, u: &[&[f64]]) -> Signals {
    let (ny, nu, nb) = (poly.ny, poly.nu, poly.b.len());
    let n = u.first().map_or(0, |c| c.len());
    let rounded = n.next_multiple_of(BLOCK);
    // As the nested vectors this replaced, a size past memory is a panic:
    // models have a handful of outputs, and the record is already in memory.
    let mut v = Signals::zeros(ny, n).expect("outputs x samples fit in memory");
    if nb == 0 || nu == 0 {
        return v;
    }
    let first = poly.b_first_lag;
    // Zero padding so that every tap of every block reads inside the copy:
    // padded[front + s] is u(s) for s in -front .. rounded + back - front.
    let front = (first + nb as i64 - 1).max(0) as usize;
    let back = (-first).max(0) as usize;
    let padded: Vec<Vec<f64>> = u
        .iter()
        .map(|c| {
            let mut p = vec![0.0; front + rounded + back];
            p[front..front + n].copy_from_slice(c);
            p
        })
        .collect();
    // Tap k of block sample t reads padded[start + t - k].
    let start = (front as i64 - first) as usize;
    for (i, vi) in v.iter_mut().enumerate() {
        // coef[j nb + k] multiplies input j at tap k.
        let coef: Vec<f64> = (0..nu)
            .flat_map(|j| poly.b.iter().map(move |bk| bk[i * nu + j]))
            .collect();
        vi.par_chunks_mut(TASK).enumerate().for_each(|(c, out)| {
            isa.run8(Blocks {
                padded: &padded,
                coef: &coef,
                nb,
                start: start + c * TASK,
                out,
            })
        });
    }
    v
}

/// One output's input terms over `out`, whose first sample reads
/// `padded[j][start - k]` at tap k. A short last block is computed whole
/// (the padding covers it) and only its first samples kept.
struct Blocks<'a> {
    padded: &'a [Vec<f64>],
    coef: &'a [f64],
    nb: usize,
    start: usize,
    out: &'a mut [f64],
}

impl Kernel8 for Blocks<'_> {
    type Output = ();

    #[inline(always)]
    fn run<V: F64x8>(self) {
        let Blocks {
            padded,
            coef,
            nb,
            start,
            out,
        } = self;
        for (b, block) in out.chunks_mut(BLOCK).enumerate() {
            let t0 = start + b * BLOCK;
            let mut acc = [V::zero(); BLOCK / 8];
            for (p, cj) in padded.iter().zip(coef.chunks_exact(nb)) {
                for (k, &c) in cj.iter().enumerate() {
                    let c = V::splat(c);
                    let x: &[f64; BLOCK] = p[t0 - k..t0 - k + BLOCK].try_into().expect("one block");
                    for (q, a) in acc.iter_mut().enumerate() {
                        *a = c.mul_add(V::load(&x[8 * q..]), *a);
                    }
                }
            }
            if block.len() == BLOCK {
                for (q, a) in acc.iter().enumerate() {
                    a.store(&mut block[8 * q..]);
                }
            } else {
                let mut whole = [0.0; BLOCK];
                for (q, a) in acc.iter().enumerate() {
                    a.store(&mut whole[8 * q..]);
                }
                block.copy_from_slice(&whole[..block.len()]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// The definition, term by term.
    fn naive(p: &Poly, u: &[&[f64]]) -> Vec<Vec<f64>> {
        let n = u[0].len() as i64;
        (0..p.ny)
            .map(|i| {
                (0..n)
                    .map(|t| {
                        let mut acc = 0.0;
                        for (k, bk) in p.b.iter().enumerate() {
                            let s = t - p.b_first_lag - k as i64;
                            if (0..n).contains(&s) {
                                for (j, c) in u.iter().enumerate() {
                                    acc += bk[i * p.nu + j] * c[s as usize];
                                }
                            }
                        }
                        acc
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn equals_the_definition_for_odd_shapes_and_every_isa() {
        let mut r = Rng::new(41);
        // (ny, nu, nb, first lag, n): look-ahead, delay, lags longer than the record, block edges.
        let cases = [
            (1, 1, 1, 0, 1),
            (3, 5, 241, -120, 1000),
            (2, 3, 11, 1, 63),
            (2, 2, 7, 3, 64),
            (3, 1, 4, -9, 65),
            (1, 4, 300, -150, 129),
            (2, 2, 5, 2, 0),
            (3, 2, 9, -2, TASK + 7),
        ];
        for (ny, nu, nb, first, n) in cases {
            let p = Poly {
                ny,
                nu,
                a: vec![],
                b: (0..nb).map(|_| (0..ny * nu).map(|_| r.normal()).collect()).collect(),
                b_first_lag: first,
            };
            let data: Vec<Vec<f64>> = (0..nu).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
            let u: Vec<&[f64]> = data.iter().map(|c| c.as_slice()).collect();
            let want = naive(&p, &u);
            let plain = input_terms_on(Isa::Plain, &p, &u);
            assert_eq!(plain.channels(), ny);
            for (w, g) in want.iter().zip(&plain) {
                assert_eq!(w.len(), g.len());
                for (a, b) in w.iter().zip(g) {
                    assert!(
                        (a - b).abs() <= 1e-12 * (1.0 + a.abs()),
                        "{a} vs {b}, case {ny} {nu} {nb} {first} {n}"
                    );
                }
            }
            for isa in Isa::available() {
                assert_eq!(input_terms_on(isa, &p, &u), plain, "{isa:?}");
            }
        }
    }
}
