//! Filter banks on the CPU: many single-input single-output recurrences over
//! many signals (the scipy `lfilter` workload), run eight at a time in
//! interleaved lanes so that the compiler keeps vector registers full and the
//! output recursion's latency is hidden behind independent lanes.

use crate::simd::{F64x4, Isa, Kernel};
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
    siso_bank_on(Isa::best(), filters, inputs, pairs)
}

/// [`siso_bank`] on a chosen instruction set.
fn siso_bank_on(isa: Isa, filters: &[Siso], inputs: &[&[f64]], pairs: &[(usize, usize)]) -> Vec<Vec<f64>> {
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
                isa.run(Lanes {
                    filters: std::array::from_fn(|l| &filters[g[l].0]),
                    inputs: std::array::from_fn(|l| inputs[g[l].1]),
                })
            } else {
                g.iter().map(|p| filters[p.0].filter(inputs[p.1])).collect()
            }
        })
        .collect()
}

/// Samples per chunk: a chunk's interleaved rows and staged outputs stay in
/// L2 cache, and no full-length scratch copy is ever allocated.
const CHUNK: usize = 1024;

/// Eight filters over eight equal-length inputs, chunk by chunk of time. The
/// input terms are summed per channel along time, straight from the inputs,
/// and transposed into interleaved rows `[t][lane]`; the output recursion
/// runs over those rows, eight channels side by side, so the latency of one
/// channel's chain hides behind the others; the rows are transposed back and
/// each output is written once. The last `na` rows carry the state into the
/// next chunk.
struct Lanes<'a> {
    filters: [&'a Siso; LANES],
    inputs: [&'a [f64]; LANES],
}

impl Kernel for Lanes<'_> {
    type Output = Vec<Vec<f64>>;

    #[inline(always)]
    fn run<V: F64x4>(self) -> Vec<Vec<f64>> {
        let Lanes { filters, inputs } = self;
        let (na, nb, first) = (filters[0].a.len(), filters[0].b.len(), filters[0].first_lag);
        let n = inputs[0].len();
        // a[k] is coefficient k of every lane, as two vectors of four lanes.
        let a: Vec<[V; 2]> = (0..na)
            .map(|k| {
                let row: [f64; LANES] = std::array::from_fn(|l| filters[l].a[k]);
                [V::load(&row[..4]), V::load(&row[4..])]
            })
            .collect();
        // b[j] is input coefficient j of every lane.
        let b: Vec<[f64; LANES]> = (0..nb).map(|j| std::array::from_fn(|l| filters[l].b[j])).collect();
        let mut rows = vec![[0.0f64; LANES]; na + CHUNK];
        let mut stage = vec![0.0f64; LANES * CHUNK];
        let mut edge = vec![0.0f64; LANES * (nb + 3)];
        let mut out: Vec<Vec<f64>> = (0..LANES).map(|_| output_buffer(n)).collect();
        for c0 in (0..n).step_by(CHUNK) {
            let len = CHUNK.min(n - c0);
            // A ragged last quad is computed whole; its extra rows are never written out.
            let quads = len.div_ceil(4);
            for q in 0..quads {
                let v = input_terms::<V>(&b, &inputs, (c0 + 4 * q) as i64 - first, &mut edge);
                for h in 0..2 {
                    let cols = [v[4 * h], v[4 * h + 1], v[4 * h + 2], v[4 * h + 3]];
                    for (r, x) in V::transpose(cols).into_iter().enumerate() {
                        x.store(&mut rows[na + 4 * q + r][4 * h..]);
                    }
                }
            }
            for t in na..na + 4 * quads {
                let (hist, cur) = rows.split_at_mut(t);
                let hist = &hist[t - na..];
                // Oldest output first, so that the newest enters the chain last.
                let mut back = [V::zero(); 2];
                for (ak, y) in a.iter().skip(1).rev().zip(hist) {
                    for h in 0..2 {
                        back[h] = back[h].add(ak[h].mul(V::load(&y[4 * h..])));
                    }
                }
                let row = &mut cur[0];
                for h in 0..2 {
                    let mut y = V::load(&row[4 * h..]).sub(back[h]);
                    if let (Some(a1), Some(y1)) = (a.first(), hist.last()) {
                        y = y.sub(a1[h].mul(V::load(&y1[4 * h..])));
                    }
                    y.store(&mut row[4 * h..]);
                }
            }
            for q in 0..quads {
                for h in 0..2 {
                    let v: [V; 4] = std::array::from_fn(|r| V::load(&rows[na + 4 * q + r][4 * h..]));
                    for (m, y) in V::transpose(v).into_iter().enumerate() {
                        y.store(&mut stage[(4 * h + m) * CHUNK + 4 * q..]);
                    }
                }
            }
            for (l, o) in out.iter_mut().enumerate() {
                o.extend_from_slice(&stage[l * CHUNK..l * CHUNK + len]);
            }
            rows.copy_within(len..len + na, 0);
        }
        out
    }
}

/// `sum_j b[j] u(s - j)` of every lane for the four samples s = s0 .. s0 + 3,
/// u zero outside the record (copied into `edge` near the ends). The lanes'
/// sums are independent chains, interleaved to keep the adders busy.
#[inline(always)]
fn input_terms<V: F64x4>(b: &[[f64; LANES]], u: &[&[f64]; LANES], s0: i64, edge: &mut [f64]) -> [V; LANES] {
    let nb = b.len();
    let width = nb + 3;
    let lo = s0 + 1 - nb as i64;
    let n = u[0].len() as i64;
    let w: [&[f64]; LANES] = if lo >= 0 && s0 + 4 <= n {
        std::array::from_fn(|l| &u[l][lo as usize..lo as usize + width])
    } else {
        for (e, ul) in edge.chunks_exact_mut(width).zip(u) {
            for (k, v) in e.iter_mut().enumerate() {
                let s = lo + k as i64;
                *v = if s >= 0 && s < n { ul[s as usize] } else { 0.0 };
            }
        }
        let edge: &[f64] = edge;
        std::array::from_fn(|l| &edge[l * width..(l + 1) * width])
    };
    let mut acc = [V::zero(); LANES];
    for (j, bj) in b.iter().enumerate() {
        let p = nb - 1 - j;
        for l in 0..LANES {
            acc[l] = acc[l].add(V::splat(bj[l]).mul(V::load(&w[l][p..p + 4])));
        }
    }
    acc
}

/// An empty vector with room for `n` values. Large ones ask Linux for
/// transparent huge pages, as numpy does for its arrays: a fresh output then
/// faults once per 2 MiB instead of once per 4 KiB, which otherwise costs
/// more than the filtering.
fn output_buffer(n: usize) -> Vec<f64> {
    let v = Vec::with_capacity(n);
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let start = v.as_ptr() as usize;
        let lo = start.next_multiple_of(HUGE);
        let hi = (start + n * std::mem::size_of::<f64>()) / HUGE * HUGE;
        if hi > lo {
            // SAFETY: the range lies inside the vector's own allocation, and
            // the advice only changes how its pages are backed, not its data.
            // Failure (huge pages off) leaves ordinary pages: ignored.
            unsafe { libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_HUGEPAGE) };
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn lanes_equal_plain_recurrence_including_look_ahead_and_ragged_groups() {
        let mut r = Rng::new(5);
        // (first lag, na, nb, samples): chunk boundaries, ragged quads, no
        // recursion, a one-term recursion, records shorter than the filter.
        for (first, na, nb, n) in [
            (1i64, 4, 6, 777),
            (0, 10, 11, 2 * CHUNK + 5),
            (-3, 1, 3, CHUNK + 2),
            (2, 0, 4, 3001),
            (-1, 3, 8, 5),
        ] {
            let filters: Vec<Siso> = (0..5)
                .map(|_| Siso {
                    a: (0..na).map(|k| 0.3f64.powi(k + 1) * r.normal()).collect(),
                    b: (0..nb).map(|_| r.normal()).collect(),
                    first_lag: first,
                })
                .collect();
            let data: Vec<Vec<f64>> = (0..4).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
            let inputs: Vec<&[f64]> = data.iter().map(|d| d.as_slice()).collect();
            let pairs: Vec<(usize, usize)> = (0..5).flat_map(|m| (0..4).map(move |i| (m, i))).collect();
            let out = siso_bank_on(Isa::Plain, &filters, &inputs, &pairs);
            assert_eq!(out.len(), 20);
            let bits = |v: &Vec<Vec<f64>>| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            for isa in Isa::available() {
                assert_eq!(
                    bits(&siso_bank_on(isa, &filters, &inputs, &pairs)),
                    bits(&out),
                    "{isa:?}"
                );
            }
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
