//! Many single-input single-output recurrences over many signals on the CPU
//! (the scipy `lfilter` workload), run eight at a time in
//! interleaved lanes (one AVX-512 register, or two AVX2 ones) so that the
//! vector units stay busy and the output recursion's latency is hidden
//! behind independent lanes.
//!
//! Layer: kernels (the bottom). May import `simd` (and `rng` in tests) only.

use crate::simd::{F64x8, Isa, Kernel8};
use rayon::prelude::*;

/// Lanes filtered together: one eight-wide vector.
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
        let mut y = vec![0.0; u.len()];
        self.filter_into(u, &mut y);
        y
    }

    /// [`Siso::filter`] into `y`, which must be as long as `u`; every value is overwritten.
    fn filter_into(&self, u: &[f64], y: &mut [f64]) {
        let n = u.len();
        assert_eq!(y.len(), n, "output length");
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
    }
}

/// Applies `filters[p.0]` to `inputs[p.1]` for every pair; all filters share
/// one shape (orders and first lag). Returns outputs in pair order.
pub fn filter_pairs(filters: &[Siso], inputs: &[&[f64]], pairs: &[(usize, usize)]) -> Vec<Vec<f64>> {
    let mut out: Vec<Vec<f64>> = pairs.iter().map(|p| output_buffer(inputs[p.1].len())).collect();
    filter_pairs_into(filters, inputs, pairs, &mut out);
    out
}

/// [`filter_pairs`] into caller-owned `outputs` (one per pair), each replaced
/// by its input's filtered values. Buffers kept from an earlier call of the
/// same sizes, as chunked callers do, need no allocation and no page faults,
/// which for fresh outputs cost about as much as the filtering.
pub fn filter_pairs_into(filters: &[Siso], inputs: &[&[f64]], pairs: &[(usize, usize)], outputs: &mut [Vec<f64>]) {
    filter_pairs_on(Isa::best(), filters, inputs, pairs, outputs)
}

/// [`filter_pairs_into`] on a chosen instruction set. Outputs are filled by
/// appending, chunk after chunk, in the thread that filters them: no pass
/// zeroes them first, and the first touches of fresh memory are spread over
/// the threads.
fn filter_pairs_on(isa: Isa, filters: &[Siso], inputs: &[&[f64]], pairs: &[(usize, usize)], outputs: &mut [Vec<f64>]) {
    assert_eq!(outputs.len(), pairs.len(), "one output per pair");
    pairs
        .par_chunks(LANES)
        .zip(outputs.par_chunks_mut(LANES))
        .for_each(|(g, out)| {
            for (o, p) in out.iter_mut().zip(g) {
                o.clear();
                o.reserve_exact(inputs[p.1].len());
            }
            let same_len = g.iter().all(|p| inputs[p.1].len() == inputs[g[0].1].len());
            let shape_ok = g.iter().all(|p| {
                let f = &filters[p.0];
                let f0 = &filters[g[0].0];
                f.a.len() == f0.a.len() && f.b.len() == f0.b.len() && f.first_lag == f0.first_lag
            });
            if g.len() == LANES && same_len && shape_ok {
                let mut out = out.iter_mut();
                isa.run8(Lanes {
                    filters: std::array::from_fn(|l| &filters[g[l].0]),
                    inputs: std::array::from_fn(|l| inputs[g[l].1]),
                    outputs: std::array::from_fn(|_| out.next().expect("eight outputs")),
                })
            } else {
                for (p, o) in g.iter().zip(out) {
                    o.resize(inputs[p.1].len(), 0.0);
                    filters[p.0].filter_into(inputs[p.1], o);
                }
            }
        });
}

/// Runs `$body` with `$v` (a slice) bound to a copy of it as an array of its
/// exact length when that is at most 12: once the functions it calls are
/// inlined, their loops over it unroll and its rows stay in registers.
macro_rules! unrolled {
    ($v:expr, |$s:ident| $body:expr) => {
        unrolled!(@ $v, $s, $body, 0 1 2 3 4 5 6 7 8 9 10 11 12)
    };
    (@ $v:expr, $s:ident, $body:expr, $($n:literal)*) => {
        match $v.len() {
            $($n => {
                let fixed: [_; $n] = $v[..].try_into().expect("length checked");
                let $s = &fixed[..];
                $body
            })*
            _ => {
                let $s = &$v[..];
                $body
            }
        }
    };
}

/// Samples per chunk, a multiple of eight: a chunk's interleaved input and
/// output rows (64 bytes per sample) stay in L1 cache together.
const CHUNK: usize = 256;

/// Eight filters over eight equal-length inputs, chunk by chunk of time, one
/// vector lane per filter. Each chunk's inputs (with the `nb - 1` samples
/// before it) are transposed into interleaved rows `[t][lane]`; input terms
/// and the output recursion then run along those rows, eight channels side by
/// side, so the latency of one channel's chain hides behind the others; the
/// output rows are transposed back and appended to the outputs. The last
/// `na` output rows carry the state into the next chunk.
struct Lanes<'a> {
    filters: [&'a Siso; LANES],
    inputs: [&'a [f64]; LANES],
    /// Empty, with room for the inputs' length.
    outputs: [&'a mut Vec<f64>; LANES],
}

impl Kernel8 for Lanes<'_> {
    type Output = ();

    #[inline(always)]
    fn run<V: F64x8>(self) {
        let Lanes {
            filters,
            inputs,
            mut outputs,
        } = self;
        let (na, nb, first) = (filters[0].a.len(), filters[0].b.len(), filters[0].first_lag);
        let n = inputs[0].len();
        // a[k] is coefficient k of every lane, b[j] likewise.
        let coef = |c: fn(&Siso) -> &[f64], k: usize| V::load(&filters.map(|f| c(f)[k]));
        let a: Vec<V> = (0..na).map(|k| coef(|f| &f.a, k)).collect();
        let b: Vec<V> = (0..nb).map(|j| coef(|f| &f.b, j)).collect();
        let hist = nb.saturating_sub(1);
        // x[i] is input sample c0 - first - hist + i; y[na + t] is output c0 + t.
        let mut x = vec![V::zero(); (CHUNK + hist).next_multiple_of(LANES)];
        let mut y = vec![V::zero(); na + CHUNK];
        for c0 in (0..n).step_by(CHUNK) {
            let len = CHUNK.min(n - c0);
            let s0 = c0 as i64 - first - hist as i64;
            // Whole octets: the input terms of a ragged tail are computed and never used.
            let octets = len.next_multiple_of(LANES);
            for (i, xs) in x[..octets + hist].chunks_mut(LANES).enumerate() {
                let rows = input_rows::<V>(&inputs, s0 + (i * LANES) as i64);
                for (d, r) in xs.iter_mut().zip(rows) {
                    *d = r;
                }
            }
            let y_now = &mut y[na..];
            unrolled!(b, |b| input_terms(b, &x, y_now, len));
            unrolled!(a, |a| recursion(a, &mut y, len));
            // A ragged last octet is transposed whole; only its `len` samples are kept.
            for t in (0..len).step_by(LANES) {
                let cols = V::transpose(std::array::from_fn(|r| y[na + t + r]));
                let keep = LANES.min(len - t);
                for (o, c) in outputs.iter_mut().zip(cols) {
                    let mut w = [0.0; LANES];
                    c.store(&mut w);
                    o.extend_from_slice(&w[..keep]);
                }
            }
            y.copy_within(len..len + na, 0);
        }
    }
}

/// `y[t] = sum_j b[j] x[t + nb - 1 - j]` for t < len (rounded up to four),
/// four samples at a time: four independent sums, each row of `b` loaded
/// once for all four.
#[inline(always)]
fn input_terms<V: F64x8>(b: &[V], x: &[V], y: &mut [V], len: usize) {
    let hist = b.len().saturating_sub(1);
    for t in (0..len).step_by(4) {
        let mut acc = [V::zero(); 4];
        for (j, bj) in b.iter().enumerate() {
            let xs = &x[t + hist - j..t + hist - j + 4];
            for (ac, xj) in acc.iter_mut().zip(xs) {
                *ac = bj.mul_add(*xj, *ac);
            }
        }
        y[t..t + 4].copy_from_slice(&acc);
    }
}

/// `y[na + t] -= sum_k a[k] y[na + t - 1 - k]` for t < len, in time order
/// (`na = a.len()`).
/// The older outputs go into two interleaved sums, oldest first, so that
/// the chain of adds is half as long and the newest output enters last.
#[inline(always)]
fn recursion<V: F64x8>(a: &[V], y: &mut [V], len: usize) {
    let Some((&a1, older)) = a.split_first() else {
        return;
    };
    let na = a.len();
    // The newest output stays in a register: its chain is one fused multiply-subtract per sample.
    let mut y1 = y[na - 1];
    for t in 0..len {
        // h[i] is output t - na + i, which older[m - 1 - i] multiplies.
        let m = older.len();
        let h = &y[t..t + m];
        let (mut even, mut odd) = (V::zero(), V::zero());
        for i in (0..m / 2).map(|p| 2 * p) {
            even = older[m - 1 - i].mul_add(h[i], even);
            odd = older[m - 2 - i].mul_add(h[i + 1], odd);
        }
        if m % 2 == 1 {
            even = older[0].mul_add(h[m - 1], even);
        }
        y1 = a1.neg_mul_add(y1, y[na + t].sub(even.add(odd)));
        y[na + t] = y1;
    }
}

/// Input samples `s0 .. s0 + 8` of every lane as interleaved rows (`out[r]`
/// holds sample s0 + r), zero outside the records.
#[inline(always)]
fn input_rows<V: F64x8>(u: &[&[f64]; LANES], s0: i64) -> [V; LANES] {
    let n = u[0].len() as i64;
    let cols = if s0 >= 0 && s0 + LANES as i64 <= n {
        std::array::from_fn(|l| V::load(&u[l][s0 as usize..]))
    } else {
        std::array::from_fn(|l| {
            let w: [f64; LANES] = std::array::from_fn(|r| {
                let s = s0 + r as i64;
                if s >= 0 && s < n {
                    u[l][s as usize]
                } else {
                    0.0
                }
            });
            V::load(&w)
        })
    };
    V::transpose(cols)
}

/// An empty vector with room for `n` values, not yet touched. Large ones ask
/// Linux for transparent huge pages, as numpy does for its arrays: a fresh
/// output then faults once per 2 MiB instead of once per 4 KiB, which
/// otherwise costs more than the filtering.
fn output_buffer(n: usize) -> Vec<f64> {
    let v: Vec<f64> = Vec::with_capacity(n);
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
        // (first lag, na, nb, samples): chunk boundaries, ragged octets, no
        // recursion, a one-term recursion, records shorter than the filter,
        // whole chunks, a lag longer than a chunk.
        for (first, na, nb, n) in [
            (1i64, 4, 6, 777),
            (0, 10, 11, 2 * CHUNK + 5),
            (-3, 1, 3, CHUNK + 2),
            (2, 0, 4, 3001),
            (-1, 3, 8, 5),
            (0, 2, 1, 3 * CHUNK),
            (CHUNK as i64 + 9, 3, 2, 2 * CHUNK + 1),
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
            let run = |isa| {
                let mut out = vec![Vec::new(); pairs.len()];
                filter_pairs_on(isa, &filters, &inputs, &pairs, &mut out);
                out
            };
            let out = run(Isa::Plain);
            assert_eq!(out.len(), 20);
            let bits = |v: &Vec<Vec<f64>>| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            for isa in Isa::available() {
                assert_eq!(bits(&run(isa)), bits(&out), "{isa:?}");
            }
            for (o, p) in out.iter().zip(&pairs) {
                let want = filters[p.0].filter(inputs[p.1]);
                assert_eq!(o.len(), want.len());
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
    fn reused_dirty_outputs_give_the_fresh_bytes() {
        let mut r = Rng::new(8);
        let filters: Vec<Siso> = (0..9).map(|_| crate::synthetic::stable_siso(4, &mut r)).collect();
        // Two lengths, so that some reused buffers grow and others shrink.
        let data: Vec<Vec<f64>> = [CHUNK + 3, 2 * CHUNK + 7]
            .iter()
            .flat_map(|&n| (0..9).map(move |_| n))
            .map(|n| (0..n).map(|_| r.normal()).collect())
            .collect();
        let inputs: Vec<&[f64]> = data.iter().map(|d| d.as_slice()).collect();
        let pairs: Vec<(usize, usize)> = (0..18).map(|k| (k % 9, k)).collect();
        let want = filter_pairs(&filters, &inputs, &pairs);
        let mut out: Vec<Vec<f64>> = (0..18).map(|k| vec![f64::NAN; 40 * k]).collect();
        for _ in 0..2 {
            filter_pairs_into(&filters, &inputs, &pairs, &mut out);
            assert_eq!(out.len(), want.len());
            for (o, w) in out.iter().zip(&want) {
                assert_eq!(o.len(), w.len());
                assert!(o.iter().zip(w).all(|(x, y)| x.to_bits() == y.to_bits()));
            }
        }
        assert!(want.iter().flatten().all(|v| v.is_finite()));
        // Shorter inputs into the same buffers: no stale tail survives.
        let short: Vec<&[f64]> = inputs.iter().map(|u| &u[..50]).collect();
        filter_pairs_into(&filters, &short, &pairs, &mut out);
        let bits = |v: &Vec<Vec<f64>>| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert!(out.iter().all(|o| o.len() == 50));
        assert_eq!(bits(&out), bits(&filter_pairs(&filters, &short, &pairs)));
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
