//! Lagged Gram matrices of the stacked signal z = [y; u], built from their
//! structure: with regressors ordered lag-major, block (l1, l2) equals block
//! (l1-1, l2-1) plus two edge corrections, so only the first block row — the
//! lagged correlations S_d = sum_t z(t) z(t-d)^T — is computed from the data.
//!
//! Layer: kernels (the bottom). May import `simd` (and `rng` in tests) only.

use crate::simd::{F64x4, Isa, Kernel};
use rayon::prelude::*;

/// Samples per parallel work item when summing lagged correlations: the block
/// of all channels stays in L2 cache while every lag is taken over it.
pub(crate) const BLOCK: usize = 2048;

/// Gram of every (lag, channel) pair of z for lags 0..=max_lag, summed over
/// segments, each segment contributing rows t = max_lag .. n-1.
#[derive(Debug, Clone, PartialEq)]
pub struct LagGram {
    pub channels: usize,
    pub max_lag: usize,
    /// Row-major, dimension `(max_lag + 1) * channels`, index `lag * channels + channel`.
    pub g: Vec<f64>,
    /// Scored rows over all segments.
    pub rows: usize,
    pub segments: usize,
}

impl LagGram {
    pub fn new(channels: usize, max_lag: usize) -> Self {
        let dim = (max_lag + 1) * channels;
        LagGram {
            channels,
            max_lag,
            g: vec![0.0; dim * dim],
            rows: 0,
            segments: 0,
        }
    }

    pub fn dim(&self) -> usize {
        (self.max_lag + 1) * self.channels
    }

    pub fn index(&self, lag: usize, channel: usize) -> usize {
        lag * self.channels + channel
    }

    pub fn at(&self, a: (usize, usize), b: (usize, usize)) -> f64 {
        self.g[self.index(a.0, a.1) * self.dim() + self.index(b.0, b.1)]
    }

    /// Adds another Gram of the same shape (segments, or machines, merge by sum).
    pub fn merge(&mut self, other: &LagGram) {
        assert_eq!((self.channels, self.max_lag), (other.channels, other.max_lag));
        for (a, b) in self.g.iter_mut().zip(&other.g) {
            *a += b;
        }
        self.rows += other.rows;
        self.segments += other.segments;
    }

    /// Divides every entry by the scales of its two channels: the Gram of
    /// the data with channel k divided by `scales[k]`.
    pub fn standardise(&mut self, scales: &[f64]) {
        assert_eq!(scales.len(), self.channels);
        let dim = self.dim();
        let s = |a: usize| scales[a % self.channels];
        for (a, row) in self.g.chunks_exact_mut(dim).enumerate() {
            for (b, v) in row.iter_mut().enumerate() {
                *v /= s(a) * s(b);
            }
        }
    }

    /// Adds one segment given channel-major (`z[channel][t]`, equal lengths).
    /// A segment no longer than `max_lag` has no scored row and adds nothing.
    pub fn add_segment(&mut self, z: &[&[f64]]) {
        assert_eq!(z.len(), self.channels);
        let n = z.first().map_or(0, |c| c.len());
        if n <= self.max_lag {
            return;
        }
        let s = lagged_correlations(z, self.max_lag, self.max_lag, n);
        self.add_correlations(&s);
        self.add_edges(z);
    }

    /// Adds lagged correlations S_d (layout `[(d * c + i) * c + j]`,
    /// `S_d[i][j] = sum_t z_i(t) z_j(t-d)` over scored rows) to every block
    /// on the d-th block diagonal. S is additive over segments, so the GPU
    /// path sums it on the device over many segments and adds it once.
    pub fn add_correlations(&mut self, s: &[f64]) {
        let (c, lmax, dim) = (self.channels, self.max_lag, self.dim());
        for l1 in 0..=lmax {
            for l2 in l1..=lmax {
                let d = l2 - l1;
                for i in 0..c {
                    for j in 0..c {
                        let v = s[(d * c + i) * c + j];
                        self.g[(l1 * c + i) * dim + l2 * c + j] += v;
                        if l2 > l1 {
                            self.g[(l2 * c + j) * dim + l1 * c + i] += v;
                        }
                    }
                }
            }
        }
    }

    /// Adds one segment's edge corrections and counts its rows: block
    /// (l1, l2 = l1 + d) differs from S_d by
    /// sum_{k=1}^{l1} [z(L-k) z(L-k-d)' - z(n-k) z(n-k-d)'], which unrolls
    /// block (l1, l2) = block (l1-1, l2-1) + one entering - one leaving row.
    pub fn add_edges(&mut self, z: &[&[f64]]) {
        let (c, lmax, dim) = (self.channels, self.max_lag, self.dim());
        let n = z.first().map_or(0, |ch| ch.len());
        if n <= lmax {
            return;
        }
        for d in 0..=lmax {
            for i in 0..c {
                for j in 0..c {
                    let mut acc = 0.0;
                    for l1 in 1..=lmax - d {
                        let k = l1;
                        acc += z[i][lmax - k] * z[j][lmax - k - d] - z[i][n - k] * z[j][n - k - d];
                        let l2 = l1 + d;
                        self.g[(l1 * c + i) * dim + l2 * c + j] += acc;
                        if d > 0 {
                            self.g[(l2 * c + j) * dim + l1 * c + i] += acc;
                        }
                    }
                }
            }
        }
        self.rows += n - lmax;
        self.segments += 1;
    }
}

/// S_d for d = 0..=max_d over rows t = first .. n-1, in parallel over time
/// blocks; layout `[(d * c + i) * c + j]`. Needs `first >= max_d`.
pub fn lagged_correlations(z: &[&[f64]], max_d: usize, first: usize, n: usize) -> Vec<f64> {
    lagged_correlations_on(Isa::best(), z, max_d, first, n)
}

/// [`lagged_correlations`] on a chosen instruction set. Each block writes its
/// own partial sums and the partials are added in block order, so the result
/// depends neither on the number of threads nor on scheduling.
fn lagged_correlations_on(isa: Isa, z: &[&[f64]], max_d: usize, first: usize, n: usize) -> Vec<f64> {
    let c = z.len();
    let size = (max_d + 1) * c * c;
    if first >= n || size == 0 {
        return vec![0.0; size];
    }
    let blocks = (n - first).div_ceil(BLOCK);
    let mut partial = vec![0.0; blocks * size];
    partial.par_chunks_mut(size).enumerate().for_each(|(b, out)| {
        let t0 = first + b * BLOCK;
        isa.run(BlockSums {
            z,
            max_d,
            t0,
            t1: (t0 + BLOCK).min(n),
            out,
        });
    });
    let mut chunks = partial.chunks_exact(size);
    let mut total = chunks.next().expect("at least one block").to_vec();
    for p in chunks {
        for (x, y) in total.iter_mut().zip(p) {
            *x += y;
        }
    }
    total
}

/// Most lags summed together: each loaded vector of z_i meets up to this many
/// shifted views of z_j while the partial sums stay in vector registers (12
/// accumulators, the multiplier and a temporary fit AVX2's 16).
const MAX_GROUP: usize = 12;

/// Every S_d entry of one time block `t0..t1`, written into `out`.
struct BlockSums<'a> {
    z: &'a [&'a [f64]],
    max_d: usize,
    t0: usize,
    t1: usize,
    out: &'a mut [f64],
}

impl Kernel for BlockSums<'_> {
    type Output = ();

    /// S_0 is symmetric and its two triangles are the same products in the
    /// same order, so the lower one is copied instead of summed.
    #[inline(always)]
    fn run<V: F64x4>(self) {
        let BlockSums { z, max_d, t0, t1, out } = self;
        let c = z.len();
        for i in 0..c {
            let zi = &z[i][t0..t1];
            for j in 0..c {
                // zj[k] is z_j(t0 - max_d + k): lag d of sample t0 + t is zj[max_d - d + t].
                let zj = &z[j][t0 - max_d..t1];
                let d_first = usize::from(j < i);
                let lags = max_d + 1 - d_first;
                let groups = lags.div_ceil(MAX_GROUP);
                let mut d0 = d_first;
                for k in 0..groups {
                    // Even group sizes: 11 lags are one group, 13 are 6 + 7.
                    let g = (lags * (k + 1)) / groups - (lags * k) / groups;
                    let mut s = [0.0; MAX_GROUP];
                    lag_group::<V>(g, zi, &zj[max_d - (d0 + g - 1)..], &mut s);
                    for (m, v) in s[..g].iter().enumerate() {
                        out[((d0 + m) * c + i) * c + j] = *v;
                    }
                    d0 += g;
                }
                if j < i {
                    out[i * c + j] = out[j * c + i];
                }
            }
        }
    }
}

/// `s[m] = sum_t zi[t] * w[g - 1 - m + t]` for m < g, with the group size
/// made a compile-time constant so that the accumulators live in registers.
#[inline(always)]
fn lag_group<V: F64x4>(g: usize, zi: &[f64], w: &[f64], s: &mut [f64; MAX_GROUP]) {
    macro_rules! sizes {
        ($($n:literal)*) => {
            match g {
                $($n => s[..$n].copy_from_slice(&lag_sums::<V, $n>(zi, w)),)*
                _ => unreachable!("group sizes are 1..=MAX_GROUP"),
            }
        };
    }
    sizes!(1 2 3 4 5 6 7 8 9 10 11 12);
}

/// Four-lane partial sums per lag, combined pairwise at the end, then the
/// tail.
#[inline(always)]
fn lag_sums<V: F64x4, const G: usize>(zi: &[f64], w: &[f64]) -> [f64; G] {
    let len = zi.len();
    let quads = len / 4;
    let w = &w[..len + G - 1];
    let mut s = [V::zero(); G];
    for q in 0..quads {
        let t = 4 * q;
        let a = V::load(&zi[t..t + 4]);
        let win = &w[t..t + G + 3];
        for (m, sm) in s.iter_mut().enumerate() {
            *sm = sm.add(a.mul(V::load(&win[G - 1 - m..])));
        }
    }
    let mut out = [0.0; G];
    for (m, (o, sm)) in out.iter_mut().zip(&s).enumerate() {
        let mut tail = 0.0;
        for t in 4 * quads..len {
            tail += zi[t] * w[G - 1 - m + t];
        }
        let v = sm.to_array();
        *o = (v[0] + v[1]) + (v[2] + v[3]) + tail;
    }
    out
}

/// The plain definition, Phi^T Phi with one row per scored sample: the
/// reference the structured build is tested against.
pub fn naive_gram(z: &[&[f64]], max_lag: usize) -> LagGram {
    let mut out = LagGram::new(z.len(), max_lag);
    let n = z.first().map_or(0, |c| c.len());
    if n <= max_lag {
        return out;
    }
    let dim = out.dim();
    let c = z.len();
    let mut row = vec![0.0; dim];
    for t in max_lag..n {
        for l in 0..=max_lag {
            for i in 0..c {
                row[l * c + i] = z[i][t - l];
            }
        }
        for a in 0..dim {
            for b in 0..dim {
                out.g[a * dim + b] += row[a] * row[b];
            }
        }
    }
    out.rows = n - max_lag;
    out.segments = 1;
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn random_signal(c: usize, n: usize, seed: u64) -> Vec<Vec<f64>> {
        let mut r = Rng::new(seed);
        (0..c).map(|_| (0..n).map(|_| r.normal() + 0.3).collect()).collect()
    }

    #[test]
    fn structured_equals_naive() {
        for (c, n, lag, seed) in [(3, 50, 4, 1), (6, 9000, 10, 2), (2, 6, 5, 3), (1, 7, 0, 4)] {
            let z = random_signal(c, n, seed);
            let zr: Vec<&[f64]> = z.iter().map(|v| v.as_slice()).collect();
            let mut s = LagGram::new(c, lag);
            s.add_segment(&zr);
            let r = naive_gram(&zr, lag);
            assert_eq!(s.rows, r.rows);
            let scale = r.g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (k, (a, b)) in s.g.iter().zip(&r.g).enumerate() {
                assert!((a - b).abs() <= 1e-12 * scale, "c={c} n={n} entry {k}: {a} vs {b}");
            }
        }
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn every_isa_and_thread_count_gives_the_same_bytes() {
        // 14 lags split into two register groups (13 for the copied S_0
        // triangle), lengths with ragged quads and a ragged last block.
        for (c, n, lag) in [(3, 2 * BLOCK + 7, 13), (6, BLOCK + 1, 10), (2, 30, 0)] {
            let z = random_signal(c, n, 7);
            let zr: Vec<&[f64]> = z.iter().map(|v| v.as_slice()).collect();
            let want = lagged_correlations_on(Isa::Plain, &zr, lag, lag, n);
            for isa in Isa::available() {
                for threads in [1, 3] {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .expect("pool");
                    let got = pool.install(|| lagged_correlations_on(isa, &zr, lag, lag, n));
                    assert_eq!(bits(&got), bits(&want), "{isa:?}, {threads} threads, c={c} lag={lag}");
                }
            }
            let mut g = LagGram::new(c, lag);
            g.add_segment(&zr);
            let r = naive_gram(&zr, lag);
            let scale = r.g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(g.g.iter().zip(&r.g).all(|(a, b)| (a - b).abs() <= 1e-12 * scale));
        }
    }

    #[test]
    fn standardised_gram_is_the_gram_of_scaled_data() {
        let z = random_signal(4, 3000, 8);
        let scales = [0.5, 3.0, 1e-3, 7.25];
        let scaled: Vec<Vec<f64>> = z
            .iter()
            .zip(&scales)
            .map(|(c, s)| c.iter().map(|v| v / s).collect())
            .collect();
        let zr: Vec<&[f64]> = z.iter().map(|v| v.as_slice()).collect();
        let sr: Vec<&[f64]> = scaled.iter().map(|v| v.as_slice()).collect();
        let mut g = LagGram::new(4, 6);
        g.add_segment(&zr);
        g.standardise(&scales);
        let r = naive_gram(&sr, 6);
        let scale = r.g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (k, (a, b)) in g.g.iter().zip(&r.g).enumerate() {
            assert!((a - b).abs() <= 1e-12 * scale, "entry {k}: {a} vs {b}");
        }
    }

    #[test]
    fn segments_sum_and_short_ones_add_nothing() {
        let z1 = random_signal(2, 40, 5);
        let z2 = random_signal(2, 3, 6);
        let r1: Vec<&[f64]> = z1.iter().map(|v| v.as_slice()).collect();
        let r2: Vec<&[f64]> = z2.iter().map(|v| v.as_slice()).collect();
        let mut g = LagGram::new(2, 3);
        g.add_segment(&r1);
        g.add_segment(&r2);
        assert_eq!(g.segments, 1);
        assert_eq!(g.rows, 37);
        assert_eq!(g, {
            let mut one = LagGram::new(2, 3);
            one.add_segment(&r1);
            one
        });
    }
}
