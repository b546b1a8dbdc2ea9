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

/// What a lagged Gram is assembled from, summed over many segments before
/// the Gram is formed once ([`LagSums::gram`]): the lagged correlations S_d
/// and the edge increments of [`LagGram::add_edges`]. Both are small beside
/// the Gram (S_d has `(max_lag + 1) c^2` entries, the increments about half
/// the Gram's upper triangle) and are written in order, so a segment costs
/// its products only, not a pass over the whole Gram as `add_segment` does.
#[derive(Debug, Clone, PartialEq)]
pub struct LagSums {
    channels: usize,
    max_lag: usize,
    /// S_d, layout `[(d * c + i) * c + j]`.
    s: Vec<f64>,
    /// For step k in 1..=max_lag and lag d in 0..=max_lag-k, the sum over
    /// segments of z_i(L-k) z_j(L-k-d) - z_i(n-k) z_j(n-k-d) (L = max_lag,
    /// n the segment's length), at `edge_offset(k) + (d * c + i) * c + j`.
    e: Vec<f64>,
    rows: usize,
    segments: usize,
}

impl LagSums {
    pub fn new(channels: usize, max_lag: usize) -> Self {
        let c2 = channels * channels;
        LagSums {
            channels,
            max_lag,
            s: vec![0.0; (max_lag + 1) * c2],
            e: vec![0.0; max_lag * (max_lag + 1) / 2 * c2],
            rows: 0,
            segments: 0,
        }
    }

    /// Start of step k's increments in `e`: steps 1..k hold L, L-1, ... lags.
    fn edge_offset(&self, k: usize) -> usize {
        let l = self.max_lag;
        ((k - 1) * l - (k - 1) * (k - 2) / 2) * self.channels * self.channels
    }

    /// Adds one segment given channel-major (`z[channel][t]`, equal lengths);
    /// one no longer than `max_lag` has no scored row and adds nothing.
    pub fn add_segment(&mut self, z: &[&[f64]]) {
        let (c, l) = (self.channels, self.max_lag);
        assert_eq!(z.len(), c);
        let n = z.first().map_or(0, |ch| ch.len());
        if n <= l {
            return;
        }
        for (a, b) in self.s.iter_mut().zip(lagged_correlations(z, l, l, n)) {
            *a += b;
        }
        // The first and last max_lag samples, time-major: step k and lag d
        // multiply rows L-k and L-k-d of both.
        let time_major =
            |from: usize| -> Vec<f64> { (from..from + l).flat_map(|t| z.iter().map(move |ch| ch[t])).collect() };
        let (head, tail) = (time_major(0), time_major(n - l));
        for k in 1..=l {
            let off = self.edge_offset(k);
            let a = l - k;
            let (ha, ta) = (&head[a * c..(a + 1) * c], &tail[a * c..(a + 1) * c]);
            for d in 0..=a {
                let b = a - d;
                let (hb, tb) = (&head[b * c..(b + 1) * c], &tail[b * c..(b + 1) * c]);
                let out = &mut self.e[off + d * c * c..off + (d + 1) * c * c];
                for i in 0..c {
                    for j in 0..c {
                        out[i * c + j] += ha[i] * hb[j] - ta[i] * tb[j];
                    }
                }
            }
        }
        self.rows += n - l;
        self.segments += 1;
    }

    /// The Gram of every segment added: block (l1, l1 + d) is S_d plus the
    /// increments of steps 1..=l1, computed for the upper block triangle and
    /// copied to the lower one (the Gram is symmetric).
    pub fn gram(&self) -> LagGram {
        let (c, l) = (self.channels, self.max_lag);
        let c2 = c * c;
        let mut out = LagGram::new(c, l);
        let dim = out.dim();
        let mut acc = self.s.clone();
        for l1 in 0..=l {
            if l1 > 0 {
                let inc = &self.e[self.edge_offset(l1)..];
                for (a, b) in acc[..(l - l1 + 1) * c2].iter_mut().zip(inc) {
                    *a += b;
                }
            }
            for i in 0..c {
                let row = &mut out.g[(l1 * c + i) * dim..(l1 * c + i + 1) * dim];
                for d in 0..=l - l1 {
                    let l2 = l1 + d;
                    row[l2 * c..(l2 + 1) * c].copy_from_slice(&acc[(d * c + i) * c..(d * c + i + 1) * c]);
                }
            }
        }
        for r in 0..dim {
            for q in 0..r {
                out.g[r * dim + q] = out.g[q * dim + r];
            }
        }
        out.rows = self.rows;
        out.segments = self.segments;
        out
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

    /// Several segments (short ones included, ragged time blocks) summed
    /// by `LagSums` against the plain definition per segment, and against
    /// the per-segment structured build to rounding.
    #[test]
    fn lag_sums_equal_naive_and_per_segment_grams() {
        for (c, lag, lens) in [
            (3, 4, vec![50, 3, 4, 5, 61]),
            (2, 13, vec![2 * BLOCK + 7, 14, 9, 300]),
            (1, 0, vec![7, 1, 30]),
            (4, 1, vec![2, 2, 3]),
        ] {
            let data: Vec<Vec<Vec<f64>>> = lens
                .iter()
                .enumerate()
                .map(|(k, &n)| random_signal(c, n, 40 + k as u64))
                .collect();
            let mut sums = LagSums::new(c, lag);
            let mut naive = LagGram::new(c, lag);
            let mut each = LagGram::new(c, lag);
            for z in &data {
                let zr: Vec<&[f64]> = z.iter().map(|v| v.as_slice()).collect();
                sums.add_segment(&zr);
                naive.merge(&naive_gram(&zr, lag));
                each.add_segment(&zr);
            }
            let got = sums.gram();
            assert_eq!(
                (got.rows, got.segments),
                (naive.rows, naive.segments),
                "c={c} lag={lag}"
            );
            let scale = naive.g.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
            for (k, ((a, b), e)) in got.g.iter().zip(&naive.g).zip(&each.g).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-12 * scale,
                    "c={c} lag={lag} entry {k}: {a} vs naive {b}"
                );
                assert!(
                    (a - e).abs() <= 1e-13 * scale,
                    "c={c} lag={lag} entry {k}: {a} vs add_segment {e}"
                );
            }
            let dim = got.dim();
            for r in 0..dim {
                for q in 0..dim {
                    assert_eq!(got.g[r * dim + q].to_bits(), got.g[q * dim + r].to_bits());
                }
            }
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
