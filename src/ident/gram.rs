//! Lagged Gram matrices of the stacked signal z = [y; u], built from their
//! structure: with regressors ordered lag-major, block (l1, l2) equals block
//! (l1-1, l2-1) plus two edge corrections, so only the first block row — the
//! lagged correlations S_d = sum_t z(t) z(t-d)^T — is computed from the data.

use rayon::prelude::*;

/// Samples per parallel work item when summing lagged correlations: the block
/// of all channels stays in L2 cache while every lag is taken over it.
const BLOCK: usize = 2048;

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
    let c = z.len();
    let size = (max_d + 1) * c * c;
    let blocks: Vec<(usize, usize)> = (first..n).step_by(BLOCK).map(|t0| (t0, (t0 + BLOCK).min(n))).collect();
    blocks
        .par_iter()
        .fold(
            || vec![0.0; size],
            |mut acc, &(t0, t1)| {
                block_sums(z, max_d, t0, t1, &mut acc);
                acc
            },
        )
        .reduce(
            || vec![0.0; size],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(&b) {
                    *x += y;
                }
                a
            },
        )
}

/// Lags handled together: each input vector of z_i is loaded once for
/// LAG_GROUP multiply-adds against shifted views of z_j.
const LAG_GROUP: usize = 8;

fn block_sums(z: &[&[f64]], max_d: usize, t0: usize, t1: usize, acc: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature the function is compiled for was detected above.
        unsafe { block_sums_avx2(z, max_d, t0, t1, acc) };
        return;
    }
    block_sums_body(z, max_d, t0, t1, acc)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn block_sums_avx2(z: &[&[f64]], max_d: usize, t0: usize, t1: usize, acc: &mut [f64]) {
    block_sums_body(z, max_d, t0, t1, acc)
}

/// Plain multiplies and adds (no fused multiply-add), so every processor
/// path gives the same bytes.
#[inline(always)]
fn block_sums_body(z: &[&[f64]], max_d: usize, t0: usize, t1: usize, acc: &mut [f64]) {
    let c = z.len();
    let len = t1 - t0;
    let quads = len / 4;
    for i in 0..c {
        let zi = &z[i][t0..t1];
        for j in 0..c {
            // zj[k] is z_j(t0 - max_d + k): lag d of sample t0 + t is zj[max_d - d + t].
            let zj = &z[j][t0 - max_d..t1];
            let mut d0 = 0;
            while d0 <= max_d {
                let g = LAG_GROUP.min(max_d + 1 - d0);
                let mut s = [[0.0f64; 4]; LAG_GROUP];
                for q in 0..quads {
                    let t = 4 * q;
                    let a: &[f64; 4] = zi[t..t + 4].try_into().expect("four samples");
                    for (k, sk) in s.iter_mut().enumerate().take(g) {
                        let off = max_d - d0 - k + t;
                        let b: &[f64; 4] = zj[off..off + 4].try_into().expect("four samples");
                        for l in 0..4 {
                            sk[l] += a[l] * b[l];
                        }
                    }
                }
                for (k, sk) in s.iter().enumerate().take(g) {
                    let d = d0 + k;
                    let mut tail = 0.0;
                    for t in 4 * quads..len {
                        tail += zi[t] * zj[max_d - d + t];
                    }
                    acc[(d * c + i) * c + j] += (sk[0] + sk[1]) + (sk[2] + sk[3]) + tail;
                }
                d0 += g;
            }
        }
    }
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
