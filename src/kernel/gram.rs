//! Lagged Gram matrices of the stacked signal z = [y; u], built from their
//! structure: with regressors ordered lag-major, block (l1, l2) equals block
//! (l1-1, l2-1) plus two edge corrections, so only the first block row — the
//! lagged correlations S_d = sum_t z(t) z(t-d)^T — is computed from the data.
//!
//! Layer: kernels (the bottom). May import `simd`, the other kernels (the
//! FFT plans of `fft_fir`) and `rng` in tests.

use super::fft_fir::plans;
use crate::simd::{F64x4, Isa, Kernel};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use realfft::num_complex::Complex64;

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
/// the Gram is formed once ([`LagSums::gram`]): the refit's per-cell Grams.
///
/// The lagged correlations S_d (d = 0..=max_lag) are summed as spectra
/// (overlap-save): each block of a segment's scored samples, zero-padded,
/// and the window reaching `max_lag` samples before it are transformed, and
/// the block adds conj(A_i) W_j to pair (i, j)'s cross-spectrum. The inverse
/// transform is linear, so one inverse per pair, in [`LagSums::gram`], gives
/// the sums over every block of every segment. At max_lag = 240 and six
/// channels that is about 550 floating-point operations per sample (twelve
/// transforms and 36 products per bin, per block of 1808 samples), against
/// the direct form's 2 x 241 x 36 = 17,352. The products are a vector kernel
/// over real and imaginary planes ([`CrossAdd`]). Transform rounding is
/// relative to a block's energy, so entries agree with the direct sums to
/// about 1e-15 of the Gram's largest one, not bit for bit; the bits are the
/// same on any thread count, but follow the FFT's instruction set. A non-finite
/// sample would spread over every entry; the readers refuse such files
/// (`data::plausible`).
///
/// The edges (the first and last `max_lag` samples of each segment, the
/// rows that block (l1, l2) of the Gram gains and loses against block
/// (l1 - 1, l2 - 1)) are kept and multiplied out once, for all segments
/// together, as one matrix product.
#[derive(Debug, Clone, PartialEq)]
pub struct LagSums {
    channels: usize,
    max_lag: usize,
    n_fft: usize,
    /// Sum over blocks of conj(A_i) W_j: pair (i, j)'s real parts at
    /// `(i * c + j) * 2 * width`, its imaginary parts `width` further on,
    /// `width` being the bins rounded up to a whole vector (the lanes past
    /// the last bin stay zero).
    cross: Vec<f64>,
    /// Per segment, z(L - 1), z(L - 2), .., z(0), each sample's channels
    /// together (L = max_lag): element `(l - 1) c + i` is z_i(L - l).
    heads: Vec<f64>,
    /// Per segment, z(n - 1), .., z(n - L) likewise (n its length).
    tails: Vec<f64>,
    rows: usize,
    segments: usize,
}

/// The buffers one thread's [`LagSums::add_filled`] works in, made once for
/// many segments of sums of one shape: two transform inputs, a block's
/// spectra and their planes, and the transform's own scratch.
pub struct SumsScratch {
    window: Vec<f64>,
    block: Vec<f64>,
    spectra: Vec<Complex64>,
    planes: Vec<f64>,
    fft: Vec<Complex64>,
}

impl SumsScratch {
    /// Buffers for sums of the shape of `sums`.
    pub fn new(sums: &LagSums) -> Self {
        let (c, n_fft) = (sums.channels, sums.n_fft);
        let zero = Complex64::new(0.0, 0.0);
        SumsScratch {
            window: vec![0.0; n_fft],
            block: vec![0.0; n_fft],
            spectra: vec![zero; 2 * c * (n_fft / 2 + 1)],
            planes: vec![0.0; 4 * c * plane_width(n_fft)],
            fft: vec![zero; plans(n_fft).0.get_scratch_len()],
        }
    }
}

/// What [`LagSums::to_bytes`] starts with.
const SUMS_TAG: &[u8] = b"fleetgeom.lagsums/1\n";

/// FFT size for lags up to `max_lag`: eight times the lags' span, so each
/// block scores seven eighths of its transform's length. The cost per
/// sample is nearly flat from four to sixteen times.
fn spectral_size(max_lag: usize) -> usize {
    (8 * (max_lag + 1)).next_power_of_two().max(64)
}

/// Bins of a transform of `n_fft` rounded up to whole four-wide vectors.
fn plane_width(n_fft: usize) -> usize {
    (n_fft / 2 + 1).next_multiple_of(4)
}

impl LagSums {
    pub fn new(channels: usize, max_lag: usize) -> Self {
        let n_fft = spectral_size(max_lag);
        LagSums {
            channels,
            max_lag,
            n_fft,
            cross: vec![0.0; channels * channels * 2 * plane_width(n_fft)],
            heads: Vec::new(),
            tails: Vec::new(),
            rows: 0,
            segments: 0,
        }
    }

    /// Scored rows over all segments added (the Gram's `rows`).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Empty sums of this one's shape (channels and lags).
    pub fn empty_like(&self) -> LagSums {
        LagSums::new(self.channels, self.max_lag)
    }

    /// Adds one segment given channel-major (`z[channel][t]`, equal lengths);
    /// one no longer than `max_lag` has no scored row and adds nothing.
    pub fn add_segment(&mut self, z: &[&[f64]]) {
        assert_eq!(z.len(), self.channels);
        let n = z.first().map_or(0, |ch| ch.len());
        assert!(z.iter().all(|ch| ch.len() == n), "channels of one length");
        let mut scratch = SumsScratch::new(self);
        self.add_filled(n, &mut scratch, |ch, t0, out| {
            out.copy_from_slice(&z[ch][t0..t0 + out.len()])
        });
    }

    /// Adds one segment of `n` samples that `fill(channel, t0, out)` writes
    /// into `out`, z_channel(t0 + k) at `out[k]`, a stretch at a time, so
    /// the segment need not exist in memory: the refit fills the transforms'
    /// inputs straight from a recording's channels, scaled and on its grid.
    /// Gives the bits
    /// [`LagSums::add_segment`] gives for the same values. A sample may be
    /// asked for more than once: the samples a block's lags reach are asked
    /// again with the next block, and the edges are asked at the end.
    pub fn add_filled(&mut self, n: usize, scratch: &mut SumsScratch, mut fill: impl FnMut(usize, usize, &mut [f64])) {
        let (c, l, n_fft) = (self.channels, self.max_lag, self.n_fft);
        if n <= l {
            return;
        }
        let (bins, width) = (n_fft / 2 + 1, plane_width(n_fft));
        assert_eq!(scratch.window.len(), n_fft, "scratch made for these sums");
        let SumsScratch {
            window,
            block: x,
            spectra,
            planes,
            fft,
        } = scratch;
        let (forward, _) = plans(n_fft);
        let isa = Isa::best();
        let block = n_fft - l;
        for t0 in (l..n).step_by(block) {
            let len = (t0 + block).min(n) - t0;
            let (blocks, windows) = spectra.split_at_mut(c * bins);
            for (ch, (a, w)) in blocks
                .chunks_exact_mut(bins)
                .zip(windows.chunks_exact_mut(bins))
                .enumerate()
            {
                // The block, zero-padded, and the samples its lags reach:
                // lag d of block sample k is window sample k + l - d, which
                // stays below len + l <= n_fft, so nothing wraps around.
                fill(ch, t0 - l, &mut window[..len + l]);
                window[len + l..].fill(0.0);
                x[..len].copy_from_slice(&window[l..l + len]);
                x[len..].fill(0.0);
                forward
                    .process_with_scratch(x, a, fft)
                    .expect("buffer sizes from the plan");
                forward
                    .process_with_scratch(window, w, fft)
                    .expect("buffer sizes from the plan");
            }
            for (spectrum, plane) in spectra.chunks_exact(bins).zip(planes.chunks_exact_mut(2 * width)) {
                let (re, im) = plane.split_at_mut(width);
                for ((r, i), v) in re.iter_mut().zip(im.iter_mut()).zip(spectrum) {
                    (*r, *i) = (v.re, v.im);
                }
            }
            isa.run(CrossAdd {
                planes,
                channels: c,
                width,
                cross: &mut self.cross,
            });
        }
        // The edges: element (lag - 1) c + ch of a segment's heads is
        // z_ch(l - lag), of its tails z_ch(n - lag).
        let (head_at, tail_at) = (self.heads.len(), self.tails.len());
        self.heads.resize(head_at + l * c, 0.0);
        self.tails.resize(tail_at + l * c, 0.0);
        let edge = &mut window[..l];
        for ch in 0..c {
            fill(ch, 0, edge);
            for (lag, v) in (1..=l).zip(edge.iter().rev()) {
                self.heads[head_at + (lag - 1) * c + ch] = *v;
            }
            fill(ch, n - l, edge);
            for (lag, v) in (1..=l).zip(edge.iter().rev()) {
                self.tails[tail_at + (lag - 1) * c + ch] = *v;
            }
        }
        self.rows += n - l;
        self.segments += 1;
    }

    /// Adds the sums of another set of segments of the same shape, as if
    /// its segments had been added after this one's.
    pub fn merge(&mut self, other: &LagSums) {
        assert_eq!((self.channels, self.max_lag), (other.channels, other.max_lag));
        for (a, b) in self.cross.iter_mut().zip(&other.cross) {
            *a += b;
        }
        self.heads.extend_from_slice(&other.heads);
        self.tails.extend_from_slice(&other.tails);
        self.rows += other.rows;
        self.segments += other.segments;
    }

    /// The sums as bytes, to travel between machines (a cluster's refit):
    /// a tag, the shape, then every number as little-endian f64 or u64, so
    /// [`LagSums::from_bytes`] gives the same bits back.
    pub fn to_bytes(&self) -> Vec<u8> {
        let floats = 2 * self.channels * self.channels * (self.n_fft / 2 + 1) + self.heads.len() + self.tails.len();
        let mut b = Vec::with_capacity(SUMS_TAG.len() + 8 * (5 + floats));
        b.extend_from_slice(SUMS_TAG);
        for v in [self.channels, self.max_lag, self.rows, self.segments] {
            b.extend_from_slice(&(v as u64).to_le_bytes());
        }
        let (bins, width) = (self.n_fft / 2 + 1, plane_width(self.n_fft));
        for pair in self.cross.chunks_exact(2 * width) {
            let (re, im) = pair.split_at(width);
            for (r, i) in re.iter().zip(im).take(bins) {
                b.extend_from_slice(&r.to_le_bytes());
                b.extend_from_slice(&i.to_le_bytes());
            }
        }
        for v in self.heads.iter().chain(&self.tails) {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    /// The sums [`LagSums::to_bytes`] wrote, or why the bytes are not such
    /// sums. Every size is checked against the shape before anything is
    /// allocated.
    pub fn from_bytes(b: &[u8]) -> Result<LagSums, String> {
        let rest = b
            .strip_prefix(SUMS_TAG)
            .ok_or("not lagged sums (wrong tag: are both sides the same fleetgeom version?)")?;
        if rest.len() < 32 {
            return Err(format!("lagged sums cut short at {} bytes", b.len()));
        }
        let word = |i: usize| u64::from_le_bytes(rest[8 * i..8 * i + 8].try_into().expect("8 bytes"));
        let [channels, max_lag, rows, segments] = [word(0), word(1), word(2), word(3)];
        if channels == 0 || channels > 4096 || max_lag > 1 << 20 {
            return Err(format!("lagged sums of {channels} channels and {max_lag} lags"));
        }
        let (c, l) = (channels as usize, max_lag as usize);
        let n_fft = spectral_size(l);
        let cross = c * c * (n_fft / 2 + 1);
        // heads and tails: lags x channels per segment, each
        let per_end = (segments as u128) * (l as u128) * (c as u128);
        let floats = 2 * cross as u128 + 2 * per_end;
        let body = &rest[32..];
        if body.len() as u128 != 8 * floats {
            return Err(format!(
                "lagged sums of {c} channels, {l} lags and {segments} segments need {} bytes, not {}",
                8 * floats,
                body.len()
            ));
        }
        let mut f = body
            .chunks_exact(8)
            .map(|v| f64::from_le_bytes(v.try_into().expect("8 bytes")));
        let (bins, width) = (n_fft / 2 + 1, plane_width(n_fft));
        let mut planes = vec![0.0; c * c * 2 * width];
        for pair in planes.chunks_exact_mut(2 * width) {
            let (re, im) = pair.split_at_mut(width);
            for (r, i) in re.iter_mut().zip(im.iter_mut()).take(bins) {
                *r = f.next().unwrap_or(0.0);
                *i = f.next().unwrap_or(0.0);
            }
        }
        let heads: Vec<f64> = f.by_ref().take(per_end as usize).collect();
        let tails: Vec<f64> = f.collect();
        Ok(LagSums {
            channels: c,
            max_lag: l,
            n_fft,
            cross: planes,
            heads,
            tails,
            rows: rows as usize,
            segments: segments as usize,
        })
    }

    /// S_d from the cross-spectra, layout `[(d * c + i) * c + j]`: pair
    /// (i, j)'s inverse transform at L - d, over n_fft (the inverse is
    /// unnormalised; a power of two divides exactly).
    fn correlations(&self) -> Vec<f64> {
        let (c, l, n_fft) = (self.channels, self.max_lag, self.n_fft);
        let (bins, width) = (n_fft / 2 + 1, plane_width(n_fft));
        let (_, inverse) = plans(n_fft);
        let mut s = vec![0.0; (l + 1) * c * c];
        let mut spectrum = vec![Complex64::new(0.0, 0.0); bins];
        let mut r = vec![0.0; n_fft];
        let mut scratch = vec![Complex64::new(0.0, 0.0); inverse.get_scratch_len()];
        for (pair, sums) in self.cross.chunks_exact(2 * width).enumerate() {
            let (re, im) = sums.split_at(width);
            for ((v, r), i) in spectrum.iter_mut().zip(re).zip(im) {
                *v = Complex64::new(*r, *i);
            }
            // Products of real signals' spectra are real at 0 and Nyquist;
            // the transform asks for exact zeros there.
            spectrum[0].im = 0.0;
            spectrum[bins - 1].im = 0.0;
            inverse
                .process_with_scratch(&mut spectrum, &mut r, &mut scratch)
                .expect("buffer sizes from the plan");
            for d in 0..=l {
                s[d * c * c + pair] = r[l - d] / n_fft as f64;
            }
        }
        s
    }

    /// The Gram of every segment added. Block (0, l2) is S_l2; every other
    /// block (l1, l2) is block (l1 - 1, l2 - 1) plus the edge term
    /// E(l1, l2) = sum over segments of z(L - l1) z(L - l2)' - z(n - l1)
    /// z(n - l2)', a matrix product of the stacked edge rows. The Gram is
    /// built in panels of rows, top to bottom, each panel's edge terms,
    /// diagonal sums and mirrored lower triangle made while it is in cache
    /// and then appended: the whole Gram is written once and never zeroed.
    /// The upper triangle is computed; the lower one is its copy.
    pub fn gram(&self) -> LagGram {
        /// Rows per panel: a panel of a 1446-wide Gram is 370 kB, within L2.
        const PANEL: usize = 32;
        let (c, l) = (self.channels, self.max_lag);
        let dim = (l + 1) * c;
        if self.segments == 0 {
            return LagGram::new(c, l);
        }
        let s = self.correlations();
        // Row m of `a` times row m of `b`, summed over m, is E: heads with
        // heads, tails with negated tails.
        let k = l * c;
        let a: Vec<f64> = self.heads.iter().chain(&self.tails).copied().collect();
        let b: Vec<f64> = self
            .heads
            .iter()
            .copied()
            .chain(self.tails.iter().map(|v| -v))
            .collect();
        let a = MatRef::from_row_major_slice(&a, 2 * self.segments, k);
        let b = MatRef::from_row_major_slice(&b, 2 * self.segments, k);
        let mut g: Vec<f64> = Vec::with_capacity(dim * dim);
        let mut panel = vec![0.0; PANEL.min(dim) * dim];
        for r0 in (0..dim).step_by(PANEL) {
            let r1 = (r0 + PANEL).min(dim);
            let rows = &mut panel[..(r1 - r0) * dim];
            // E for the panel's rows past the first block row, from their
            // diagonal block's first column on (the part left of the
            // diagonal is overwritten by the mirror below).
            let p0 = r0.max(c);
            if p0 < r1 {
                // The row-major view, made as the transpose of a
                // column-major one: faer 0.24's
                // `from_row_major_slice_with_stride_mut` swaps the strides.
                let dst = MatMut::from_column_major_slice_with_stride_mut(
                    &mut rows[(p0 - r0) * dim + p0..],
                    dim - p0,
                    r1 - p0,
                    dim,
                )
                .transpose_mut();
                matmul(
                    dst,
                    Accum::Replace,
                    a.transpose().subrows(p0 - c, r1 - p0),
                    b.subcols(p0 - c, dim - p0),
                    1.0,
                    Par::Seq,
                );
            }
            for r in r0..r1 {
                let (before, this) = rows.split_at_mut((r - r0) * dim);
                let row = &mut this[..dim];
                if r < c {
                    for (q, v) in row.iter_mut().enumerate().skip(r) {
                        *v = s[((q / c) * c + r) * c + q % c];
                    }
                } else {
                    // The finished row one block up, one block to the left.
                    let up = r - c;
                    let prev = if up >= r0 {
                        &before[(up - r0) * dim..(up - r0 + 1) * dim]
                    } else {
                        &g[up * dim..(up + 1) * dim]
                    };
                    for (v, p) in row[r..].iter_mut().zip(&prev[up..dim - c]) {
                        *v += p;
                    }
                }
                // Left of the diagonal within the panel: the panel's rows
                // above, mirrored.
                for (q, v) in row[r0..r].iter_mut().enumerate() {
                    *v = before[q * dim + r];
                }
            }
            // Left of the panel: the transpose of the finished rows' column
            // strip r0..r1.
            Isa::best().run(Transpose {
                src: &g[r0..],
                dst: rows,
                stride: dim,
                rows: r0,
                cols: r1 - r0,
            });
            g.extend_from_slice(rows);
        }
        LagGram {
            channels: c,
            max_lag: l,
            g,
            rows: self.rows,
            segments: self.segments,
        }
    }
}

/// One block's products: `cross` (laid out as [`LagSums`]'s) gains
/// conj(A_i) W_j for every pair, from `planes`, which holds each of the
/// block's 2 c spectra (A_0 .. A_c-1, then W_0 .. W_c-1) as a real plane and
/// an imaginary plane of `width` lanes. With the parts apart, four bins go
/// through four fused multiply-adds, where interleaved complex numbers
/// would need shuffles (the complex loop it replaces took half of
/// `add_segment`'s time).
struct CrossAdd<'a> {
    planes: &'a [f64],
    channels: usize,
    width: usize,
    cross: &'a mut [f64],
}

impl Kernel for CrossAdd<'_> {
    type Output = ();

    #[inline(always)]
    fn run<V: F64x4>(self) {
        let CrossAdd {
            planes,
            channels: c,
            width,
            cross,
        } = self;
        let plane = |k: usize| planes[2 * k * width..(2 * k + 2) * width].split_at(width);
        for (pair, out) in cross.chunks_exact_mut(2 * width).enumerate() {
            let ((ar, ai), (wr, wi)) = (plane(pair / c), plane(c + pair % c));
            let (or, oi) = out.split_at_mut(width);
            for k in (0..width).step_by(4) {
                let (a_r, a_i) = (V::load(&ar[k..]), V::load(&ai[k..]));
                let (w_r, w_i) = (V::load(&wr[k..]), V::load(&wi[k..]));
                // conj(a) w = (a_r w_r + a_i w_i) + i (a_r w_i - a_i w_r)
                a_i.mul_add(w_i, a_r.mul_add(w_r, V::load(&or[k..])))
                    .store(&mut or[k..]);
                a_i.neg_mul_add(w_r, a_r.mul_add(w_i, V::load(&oi[k..])))
                    .store(&mut oi[k..]);
            }
        }
    }
}

/// `dst[r * stride + q] = src[q * stride + r]` for q < `rows`, r < `cols`:
/// four by four in registers, so that every load and store moves four
/// neighbours instead of one value a row apart.
struct Transpose<'a> {
    src: &'a [f64],
    dst: &'a mut [f64],
    stride: usize,
    rows: usize,
    cols: usize,
}

impl Kernel for Transpose<'_> {
    type Output = ();

    #[inline(always)]
    fn run<V: F64x4>(self) {
        let Transpose {
            src,
            dst,
            stride,
            rows,
            cols,
        } = self;
        let (rows4, cols4) = (rows - rows % 4, cols - cols % 4);
        for q in (0..rows4).step_by(4) {
            for r in (0..cols4).step_by(4) {
                let block = V::transpose(std::array::from_fn(|k| V::load(&src[(q + k) * stride + r..])));
                for (k, v) in block.into_iter().enumerate() {
                    v.store(&mut dst[(r + k) * stride + q..]);
                }
            }
        }
        for q in 0..rows {
            let from = if q < rows4 { cols4 } else { 0 };
            for r in from..cols {
                dst[r * stride + q] = src[q * stride + r];
            }
        }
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

    /// The products' kernel gives, on every instruction set this processor
    /// has, the bits of the scalar sum conj(a) w added to the old value
    /// with two fused multiply-adds per part, pair by pair and bin by bin.
    #[test]
    fn cross_products_are_the_same_bits_on_every_instruction_set() {
        let (c, width) = (3, plane_width(64));
        let mut r = Rng::new(5);
        let planes: Vec<f64> = (0..4 * c * width).map(|_| r.normal()).collect();
        let start: Vec<f64> = (0..c * c * 2 * width).map(|_| r.normal()).collect();
        let mut want = start.clone();
        for (pair, out) in want.chunks_exact_mut(2 * width).enumerate() {
            let (a, w) = (2 * (pair / c) * width, 2 * (c + pair % c) * width);
            for k in 0..width {
                let (ar, ai) = (planes[a + k], planes[a + width + k]);
                let (wr, wi) = (planes[w + k], planes[w + width + k]);
                out[k] = ai.mul_add(wi, ar.mul_add(wr, out[k]));
                out[width + k] = (-ai).mul_add(wr, ar.mul_add(wi, out[width + k]));
            }
        }
        for isa in Isa::available() {
            let mut cross = start.clone();
            isa.run(CrossAdd {
                planes: &planes,
                channels: c,
                width,
                cross: &mut cross,
            });
            let same = cross.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{isa:?}");
        }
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

    /// Several segments (short ones included, FFT blocks with ragged ends,
    /// Grams wider than one panel) summed by `LagSums` against the plain
    /// definition per segment: added one by one, and as two halves merged.
    /// The Gram is symmetric to the bit.
    #[test]
    fn lag_sums_equal_naive_grams() {
        for (c, lag, lens) in [
            (3, 4, vec![50, 3, 4, 5, 61]),
            (2, 13, vec![2 * BLOCK + 7, 14, 9, 300]),
            (1, 0, vec![7, 1, 30]),
            (4, 1, vec![2, 2, 3]),
            // 246 wide (eight panels, the last one ragged), 472-sample blocks.
            (6, 40, vec![700, 41, 42, 2000]),
        ] {
            let data: Vec<Vec<Vec<f64>>> = lens
                .iter()
                .enumerate()
                .map(|(k, &n)| random_signal(c, n, 40 + k as u64))
                .collect();
            let mut sums = LagSums::new(c, lag);
            let (mut first, mut second) = (LagSums::new(c, lag), LagSums::new(c, lag));
            let mut naive = LagGram::new(c, lag);
            for (k, z) in data.iter().enumerate() {
                let zr: Vec<&[f64]> = z.iter().map(|v| v.as_slice()).collect();
                sums.add_segment(&zr);
                if k < data.len() / 2 {
                    first.add_segment(&zr);
                } else {
                    second.add_segment(&zr);
                }
                naive.merge(&naive_gram(&zr, lag));
            }
            first.merge(&second);
            assert_eq!(sums.rows(), naive.rows);
            let scale = naive.g.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
            for (how, got) in [("one by one", sums.gram()), ("merged", first.gram())] {
                assert_eq!(
                    (got.channels, got.max_lag, got.rows, got.segments),
                    (c, lag, naive.rows, naive.segments),
                    "c={c} lag={lag} {how}"
                );
                for (k, (a, b)) in got.g.iter().zip(&naive.g).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-12 * scale,
                        "c={c} lag={lag} {how} entry {k}: {a} vs naive {b}"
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
        // No segment with a scored row: the zero Gram.
        let mut empty = LagSums::new(2, 3);
        let z = random_signal(2, 3, 9);
        empty.add_segment(&[z[0].as_slice(), z[1].as_slice()]);
        assert_eq!(empty.gram(), LagGram::new(2, 3));
    }

    /// Sums through bytes come back the same bits (NaN included); bytes cut
    /// short, padded, of another shape or another tag are refused.
    #[test]
    fn lag_sums_travel_as_bytes_bit_for_bit() {
        let mut sums = LagSums::new(3, 5);
        for (n, seed) in [(80, 1), (9, 2), (40, 3)] {
            let z = random_signal(3, n, seed);
            sums.add_segment(&[z[0].as_slice(), z[1].as_slice(), z[2].as_slice()]);
        }
        sums.heads[0] = f64::NAN;
        let bytes = sums.to_bytes();
        let back = LagSums::from_bytes(&bytes).unwrap();
        assert_eq!(back.to_bytes(), bytes);
        assert_eq!(
            (back.rows(), back.segments, back.heads.len()),
            (sums.rows(), 3, sums.heads.len())
        );
        assert!(back.heads[0].is_nan());
        assert_eq!(back.cross, sums.cross);
        for bad in [
            &bytes[..bytes.len() - 8],
            &bytes[..20],
            &[bytes.as_slice(), &[0u8; 8]].concat()[..],
            b"not sums at all",
        ] {
            assert!(LagSums::from_bytes(bad).is_err(), "{} bytes", bad.len());
        }
        // a shape that would ask for more memory than the bytes hold
        let mut huge = bytes.clone();
        let at = SUMS_TAG.len() + 24;
        huge[at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(LagSums::from_bytes(&huge).is_err());
    }

    /// The register transpose on every instruction set moves every value
    /// and nothing else, with sizes that leave ragged edges.
    #[test]
    fn transpose_moves_every_value_on_every_isa() {
        let (stride, rows, cols) = (13, 11, 7);
        let src: Vec<f64> = (0..rows * stride).map(|k| k as f64 + 0.5).collect();
        for isa in Isa::available() {
            let mut dst = vec![-1.0; cols * stride];
            isa.run(Transpose {
                src: &src,
                dst: &mut dst,
                stride,
                rows,
                cols,
            });
            for r in 0..cols {
                for q in 0..stride {
                    let want = if q < rows { src[q * stride + r] } else { -1.0 };
                    assert_eq!(dst[r * stride + q], want, "{isa:?} row {r} column {q}");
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
