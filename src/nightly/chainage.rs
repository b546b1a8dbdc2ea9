//! From time to track: each run's estimate is put on a common chainage grid
//! (`k * dx`, the same for every run and night) through its reported
//! position, after a linear positioning correction
//! `x' = pivot + (1 + scale) (x - pivot) + offset`. The correction is found
//! by cross-correlating the run's D1 profile with a reference profile of the
//! line, window by window, and fitting offset and scale to the window lags.
//!
//! Layer: workflows (nightly). May import the analysis layer (`assess::metrics`), the
//! kernels layer (`simd`) and the
//! track bands; nothing above.

use crate::assess::metrics::en_band_masked;
use crate::simd::{F64x4, Isa, Kernel};
use crate::track::bands::Band;
use rayon::prelude::*;
use realfft::num_complex::Complex;
use realfft::RealFftPlanner;
use serde::Serialize;
use std::sync::OnceLock;

/// A run's profile on the grid: sample `i` of each channel sits at
/// chainage `(k0 + i) * dx`; NaN where the run has no estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct GridProfile {
    pub k0: i64,
    pub values: Vec<Vec<f64>>,
}

impl GridProfile {
    pub fn len(&self) -> usize {
        self.values.first().map_or(0, |c| c.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Value of channel `c` at grid index `k` (NaN outside).
    pub fn at(&self, c: usize, k: i64) -> f64 {
        let i = k - self.k0;
        if i < 0 || i as usize >= self.len() {
            f64::NAN
        } else {
            self.values[c][i as usize]
        }
    }
}

/// A linear positioning correction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Correction {
    /// Shift at the pivot, m.
    pub offset_m: f64,
    /// Relative scale error removed (0.001 = the run's odometry read 0.1 % short).
    pub scale: f64,
    /// Chainage the scale turns about, m.
    pub pivot_m: f64,
}

impl Correction {
    pub fn none(pivot_m: f64) -> Self {
        Correction {
            offset_m: 0.0,
            scale: 0.0,
            pivot_m,
        }
    }

    pub fn apply(&self, x: f64) -> f64 {
        self.pivot_m + (1.0 + self.scale) * (x - self.pivot_m) + self.offset_m
    }

    /// This correction followed by `then` (same pivot).
    pub fn then(&self, then_offset: f64, then_scale: f64) -> Correction {
        Correction {
            offset_m: (1.0 + then_scale) * self.offset_m + then_offset,
            scale: (1.0 + then_scale) * (1.0 + self.scale) - 1.0,
            pivot_m: self.pivot_m,
        }
    }
}

/// Resamples channels known at positions `pos` (any order of arrival; only
/// samples that advance beyond every earlier one are used) onto the grid,
/// by linear interpolation between the neighbouring samples. A grid point is
/// NaN when a neighbour is NaN or the neighbours are more than `max_gap_m`
/// apart.
pub fn to_grid(pos: &[f64], values: &[Vec<f64>], corr: &Correction, dx: f64, max_gap_m: f64) -> GridProfile {
    let mut xs = Vec::with_capacity(pos.len());
    let mut keep = Vec::with_capacity(pos.len());
    for (k, p) in pos.iter().enumerate() {
        let x = corr.apply(*p);
        if x.is_finite() && xs.last().is_none_or(|l| x > *l) {
            xs.push(x);
            keep.push(k);
        }
    }
    let plan = interpolation(xs.len(), |j| xs[j], dx, max_gap_m);
    GridProfile {
        k0: plan.k0,
        values: values.iter().map(|v| plan.channel(|j| v[keep[j]])).collect(),
    }
}

/// Where each grid point falls among samples at increasing chainages
/// `x_of(0) < x_of(1) < ...` (`len` of them).
struct Interpolation {
    /// First grid index.
    k0: i64,
    /// Samples known.
    len: usize,
    /// Per grid point, the sample `a` it lies after and the weight `f` of
    /// the next one (`a + 1`, or `a` itself at the end); `f` NaN across a gap
    /// wider than `max_gap_m`, so that the point comes out NaN.
    at: Vec<(usize, f64)>,
}

/// The [`Interpolation`] of the grid among the samples: one walk for all
/// channels, which are then filled each in a loop of its own.
fn interpolation(len: usize, x_of: impl Fn(usize) -> f64, dx: f64, max_gap_m: f64) -> Interpolation {
    if len == 0 {
        return Interpolation {
            k0: 0,
            len,
            at: Vec::new(),
        };
    }
    let k0 = (x_of(0) / dx).ceil() as i64;
    let k1 = (x_of(len - 1) / dx).floor() as i64;
    let n = (k1 - k0 + 1).max(0) as usize;
    let mut at = Vec::with_capacity(n);
    let (mut j, mut xa, mut xb) = (0usize, x_of(0), x_of(1.min(len - 1)));
    for i in 0..n {
        let x = (k0 + i as i64) as f64 * dx;
        while j + 1 < len && xb < x {
            j += 1;
            xa = xb;
            if j + 1 < len {
                xb = x_of(j + 1);
            }
        }
        let f = if xb - xa > max_gap_m {
            f64::NAN
        } else if xb > xa {
            ((x - xa) / (xb - xa)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        at.push((j, f));
    }
    Interpolation { k0, len, at }
}

impl Interpolation {
    /// One channel on the grid, its samples read through `v`.
    fn channel(&self, v: impl Fn(usize) -> f64) -> Vec<f64> {
        let last = self.len.saturating_sub(1);
        self.at
            .iter()
            .map(|&(j, f)| {
                let (a, b) = (v(j), v((j + 1).min(last)));
                a + f * (b - a)
            })
            .collect()
    }
}

/// The D1 (3-25 m) part of each channel, NaN kept where the profile is NaN:
/// positioning is matched on the wavelengths the estimates resolve best.
pub fn d1_profile(p: &GridProfile, dx: f64) -> GridProfile {
    GridProfile {
        k0: p.k0,
        values: p.values.par_iter().map(|c| en_band_masked(c, dx, Band::D1)).collect(),
    }
}

/// A profile on the uncorrected grid moved by `corr`: its points are taken
/// as samples at their grid chainage and resampled onto the grid as
/// [`to_grid`] does (the same walk and arithmetic, so the same bits), their
/// moved chainages computed as the walk needs them. A correction that could
/// fold the grid (scale at or beyond -50 % or +100 %, or not finite) goes
/// through [`to_grid`], which drops the points that do not advance.
pub fn regrid(p: &GridProfile, corr: &Correction, dx: f64, max_gap_m: f64) -> GridProfile {
    let sane = corr.scale > -0.5 && corr.scale < 1.0 && corr.offset_m.is_finite() && corr.pivot_m.is_finite();
    let x_of = |i: usize| (p.k0 + i as i64) as f64 * dx;
    if !sane {
        let pos: Vec<f64> = (0..p.len()).map(x_of).collect();
        return to_grid(&pos, &p.values, corr, dx, max_gap_m);
    }
    let plan = interpolation(p.len(), |i| corr.apply(x_of(i)), dx, max_gap_m);
    GridProfile {
        k0: plan.k0,
        values: p.values.iter().map(|v| plan.channel(|j| v[j])).collect(),
    }
}

/// Alignment settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AlignConfig {
    /// Largest shift searched, m.
    pub search_m: f64,
    /// Window length for the local lags, m.
    pub window_m: f64,
    /// Windows whose peak normalised correlation is below this are not used.
    pub min_correlation: f64,
    /// Largest scale correction accepted; beyond it only an offset is fitted.
    pub max_scale: f64,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            search_m: 30.0,
            window_m: 300.0,
            min_correlation: 0.3,
            max_scale: 0.01,
        }
    }
}

/// Normalised cross-correlation of `run` against `reference` over grid
/// indices `lo..hi` of the run, at each lag in `-max_lag..=max_lag` samples
/// (positive lag: the run's feature at k matches the reference at k + lag).
/// Only points where both profiles have a value count: missing values are
/// zeros beside a mask of ones and zeros, and the numerator and both
/// energies are correlations of those, computed for every lag at once by
/// FFT (`sum_i a[i] b[i + l]` is the inverse transform of `conj(A) B`; the
/// transform is long enough that no lag wraps around).
struct Correlator {
    planner: RealFftPlanner<f64>,
    /// Real input of one transform.
    input: Vec<f64>,
    /// Spectra of the run's values, squares and mask, then of the reference's.
    spectra: [Vec<Complex<f64>>; 6],
    /// Sums over channels: numerator, run energy, reference energy, overlap.
    sums: [Vec<Complex<f64>>; 4],
    /// One inverse transform per sum, real.
    out: [Vec<f64>; 4],
    scratch: Vec<Complex<f64>>,
}

impl Correlator {
    fn new() -> Self {
        Correlator {
            planner: RealFftPlanner::new(),
            input: Vec::new(),
            spectra: Default::default(),
            sums: Default::default(),
            out: Default::default(),
            scratch: Vec::new(),
        }
    }

    /// Forward transform of `len` values of channel `c` of `p` from grid
    /// index `from` (as `kind`: 0 values, 1 squares, 2 mask), zero-padded,
    /// into `self.spectra[slot]`.
    fn forward(&mut self, p: &GridProfile, c: usize, from: i64, len: usize, kind: usize, slot: usize) -> bool {
        let n = self.input.len();
        let fft = self.planner.plan_fft_forward(n);
        self.input.fill(0.0);
        for (i, v) in self.input[..len].iter_mut().enumerate() {
            let x = p.at(c, from + i as i64);
            if x.is_finite() {
                *v = match kind {
                    0 => x,
                    1 => x * x,
                    _ => 1.0,
                };
            }
        }
        self.scratch.resize(fft.get_scratch_len(), Complex::default());
        fft.process_with_scratch(&mut self.input, &mut self.spectra[slot], &mut self.scratch)
            .is_ok()
    }

    fn correlation(&mut self, run: &GridProfile, reference: &GridProfile, lo: i64, hi: i64, max_lag: i64) -> Vec<f64> {
        let width = (hi - lo).max(0) as usize;
        let lags = (2 * max_lag + 1) as usize;
        let span = width + lags - 1;
        // even (the last bin is then real), at least the reference's span
        let n = span.next_power_of_two().max(2);
        let bins = n / 2 + 1;
        self.input.resize(n, 0.0);
        for v in self.spectra.iter_mut().chain(self.sums.iter_mut()) {
            v.clear();
            v.resize(bins, Complex::default());
        }
        let nan = || vec![f64::NAN; lags];
        if width == 0 {
            return nan();
        }
        if dense(run, lo, width) && dense(reference, lo - max_lag, span) {
            return self.dense_correlation(run, reference, lo, width, max_lag, n);
        }
        for c in 0..run.values.len() {
            for kind in 0..3 {
                if !self.forward(run, c, lo, width, kind, kind)
                    || !self.forward(reference, c, lo - max_lag, span, kind, 3 + kind)
                {
                    return nan();
                }
            }
            let [a, a2, ma, b, b2, mb] = &self.spectra;
            let [num, ea, eb, both] = &mut self.sums;
            for k in 0..bins {
                num[k] += a[k].conj() * b[k];
                ea[k] += a2[k].conj() * mb[k];
                eb[k] += ma[k].conj() * b2[k];
                both[k] += ma[k].conj() * mb[k];
            }
        }
        let inv = self.planner.plan_fft_inverse(n);
        self.scratch.resize(inv.get_scratch_len(), Complex::default());
        for (s, o) in self.sums.iter_mut().zip(self.out.iter_mut()) {
            // the spectrum of a real correlation: its end bins are real
            s[0].im = 0.0;
            s[bins - 1].im = 0.0;
            o.resize(n, 0.0);
            if inv.process_with_scratch(s, o, &mut self.scratch).is_err() {
                return nan();
            }
        }
        let [num, ea, eb, both] = &self.out;
        // energies below this are rounding left-overs of the transform
        let tiny = 1e-9 * ea.iter().chain(eb.iter()).fold(0.0f64, |m, v| m.max(v.abs()));
        (0..lags)
            .map(|l| {
                let (ea, eb) = (ea[l], eb[l]);
                // the overlap is a count: at least one point in common
                if both[l] >= 0.5 * n as f64 && ea > tiny && eb > tiny {
                    num[l] / (ea * eb).sqrt()
                } else {
                    f64::NAN
                }
            })
            .collect()
    }
    /// [`Correlator::correlation`] where both stretches have every value:
    /// the overlap is the whole window at every lag, so the run's energy is
    /// one sum and the reference's a sliding sum (prefix differences), and
    /// only the numerator needs transforms (two per channel and one inverse
    /// instead of six and four).
    fn dense_correlation(
        &mut self,
        run: &GridProfile,
        reference: &GridProfile,
        lo: i64,
        width: usize,
        max_lag: i64,
        n: usize,
    ) -> Vec<f64> {
        let lags = (2 * max_lag + 1) as usize;
        let span = width + lags - 1;
        let bins = n / 2 + 1;
        let nan = || vec![f64::NAN; lags];
        let (ra, fa) = ((lo - run.k0) as usize, (lo - max_lag - reference.k0) as usize);
        let mut ea = 0.0;
        let mut prefix = vec![0.0; span + 1];
        for c in 0..run.values.len() {
            ea += run.values[c][ra..ra + width].iter().map(|v| v * v).sum::<f64>();
            let mut acc = 0.0;
            for (p, v) in prefix[1..].iter_mut().zip(&reference.values[c][fa..fa + span]) {
                acc += v * v;
                *p += acc;
            }
            if !self.forward(run, c, lo, width, 0, 0) || !self.forward(reference, c, lo - max_lag, span, 0, 3) {
                return nan();
            }
            let (head, tail) = self.spectra.split_at(3);
            for ((s, a), b) in self.sums[0].iter_mut().zip(&head[0]).zip(&tail[0]) {
                *s += a.conj() * b;
            }
        }
        let inv = self.planner.plan_fft_inverse(n);
        self.scratch.resize(inv.get_scratch_len(), Complex::default());
        let (s, o) = (&mut self.sums[0], &mut self.out[0]);
        s[0].im = 0.0;
        s[bins - 1].im = 0.0;
        o.resize(n, 0.0);
        if inv.process_with_scratch(s, o, &mut self.scratch).is_err() {
            return nan();
        }
        let eb: Vec<f64> = (0..lags).map(|l| prefix[l + width] - prefix[l]).collect();
        // energies below this are rounding left-overs of the differences
        let tiny = 1e-9 * eb.iter().fold(ea, |m: f64, v| m.max(v.abs()));
        (0..lags)
            .map(|l| {
                if ea > tiny && eb[l] > tiny {
                    o[l] / n as f64 / (ea * eb[l]).sqrt()
                } else {
                    f64::NAN
                }
            })
            .collect()
    }
}

/// Whether every channel of `p` has a value at each of the `len` grid
/// indices from `from`.
fn dense(p: &GridProfile, from: i64, len: usize) -> bool {
    let i = from - p.k0;
    i >= 0
        && i as usize + len <= p.len()
        && p.values
            .iter()
            .all(|c| c[i as usize..i as usize + len].iter().all(|v| v.is_finite()))
}

/// Index of the largest finite value (the last of equals).
fn best_index(corr: &[f64]) -> Option<usize> {
    corr.iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, _)| i)
}

/// Best lag (in samples, sub-sample by a parabola through the peak and its
/// neighbours) and the peak correlation; `corr[i]` is the correlation at lag
/// `i - max_lag`.
fn peak(corr: &[f64], max_lag: i64) -> Option<(f64, f64)> {
    let i = best_index(corr)?;
    let best = corr[i];
    let mut frac = 0.0;
    if i > 0 && i + 1 < corr.len() && corr[i - 1].is_finite() && corr[i + 1].is_finite() {
        let (a, b, c) = (corr[i - 1], best, corr[i + 1]);
        let den = a - 2.0 * b + c;
        if den < 0.0 {
            frac = (0.5 * (a - c) / den).clamp(-0.5, 0.5);
        }
    }
    Some((i as f64 - max_lag as f64 + frac, best))
}

/// Spacing of the coarse grid the lag search runs on, m. D1 holds
/// wavelengths of 3 m and more (its transition reaches down to about
/// 2.5 m), below the coarse grid's Nyquist wavelength of 2 m, so taking
/// every q-th point keeps the band unaliased.
const COARSE_DX_M: f64 = 1.0;

/// `a / q` rounded up (`q` > 0): the first multiple of `q` at or above `a`,
/// in units of `q`.
fn ceil_div(a: i64, q: i64) -> i64 {
    a.div_euclid(q) + i64::from(a.rem_euclid(q) != 0)
}

/// Every `q`-th grid point of `p` (those with `k` a multiple of `q`), as a
/// profile on the grid of spacing `q dx`.
fn decimate(p: &GridProfile, q: i64) -> GridProfile {
    let k0 = ceil_div(p.k0, q);
    let first = (k0 * q - p.k0) as usize;
    GridProfile {
        k0,
        values: p
            .values
            .iter()
            .map(|c| c.iter().skip(first).step_by(q as usize).copied().collect())
            .collect(),
    }
}

/// Normalised correlation of `run` on grid indices `lo..hi` against
/// `reference` shifted by `lag`, over the points where both have a value
/// (the definition [`Correlator::correlation`] computes for all lags at
/// once); NaN without a point in common.
fn correlation_at(run: &GridProfile, reference: &GridProfile, lo: i64, hi: i64, lag: i64) -> f64 {
    // the run's indices whose shifted partner lies inside the reference
    let a = lo.max(reference.k0 - lag);
    let b = hi.min(reference.k0 + reference.len() as i64 - lag);
    // four independent partial sums per quantity, so that the loop vectorises
    let (mut num, mut ea, mut eb) = ([0.0; 4], [0.0; 4], [0.0; 4]);
    let mut add = |j: usize, u: f64, v: f64| {
        let (u, v) = if u.is_finite() && v.is_finite() {
            (u, v)
        } else {
            (0.0, 0.0)
        };
        num[j] += u * v;
        ea[j] += u * u;
        eb[j] += v * v;
    };
    if a < b {
        let (ra, rb) = ((a - run.k0) as usize, (b - run.k0) as usize);
        let fa = (a + lag - reference.k0) as usize;
        for (x, y) in run.values.iter().zip(&reference.values) {
            let (x, y) = (&x[ra..rb], &y[fa..fa + (rb - ra)]);
            let (xs, ys) = (x.chunks_exact(4), y.chunks_exact(4));
            let (xr, yr) = (xs.remainder(), ys.remainder());
            for (u, v) in xs.zip(ys) {
                for j in 0..4 {
                    add(j, u[j], v[j]);
                }
            }
            for (u, v) in xr.iter().zip(yr) {
                add(0, *u, *v);
            }
        }
    }
    let total = |s: [f64; 4]| (s[0] + s[1]) + (s[2] + s[3]);
    let (num, ea, eb) = (total(num), total(ea), total(eb));
    if ea > 0.0 && eb > 0.0 {
        num / (ea * eb).sqrt()
    } else {
        f64::NAN
    }
}

/// Sums of products of two slices, `(a.b, b.b)`, on the processor's widest
/// vectors (the same bytes on every instruction set).
struct Dots<'a> {
    a: &'a [f64],
    b: &'a [f64],
}

impl Kernel for Dots<'_> {
    type Output = (f64, f64);

    // inlined into the instruction set's entry point, which enables its features
    #[inline(always)]
    fn run<V: F64x4>(self) -> (f64, f64) {
        let n = self.a.len().min(self.b.len());
        let (mut ab, mut bb) = (V::zero(), V::zero());
        let mut i = 0;
        while i + 4 <= n {
            let (x, y) = (V::load(&self.a[i..]), V::load(&self.b[i..]));
            ab = x.mul_add(y, ab);
            bb = y.mul_add(y, bb);
            i += 4;
        }
        let total = |v: V| {
            let t = v.to_array();
            (t[0] + t[1]) + (t[2] + t[3])
        };
        let (mut ab, mut bb) = (total(ab), total(bb));
        for (x, y) in self.a[i..n].iter().zip(&self.b[i..n]) {
            ab = x.mul_add(*y, ab);
            bb = y.mul_add(*y, bb);
        }
        (ab, bb)
    }
}

/// The normalised correlation of one window of `run` against `reference`
/// lag by lag on the full grid. Where the window and the reference's whole
/// search span have every value (the common case) the sums are plain dot
/// products and the run's energy is computed once; elsewhere
/// [`correlation_at`] counts only the points both have.
struct FineCorrelation<'a> {
    run: &'a GridProfile,
    reference: &'a GridProfile,
    lo: i64,
    hi: i64,
    /// The run's energy over the window when both stretches are dense.
    dense_energy: Option<f64>,
    isa: Isa,
}

impl<'a> FineCorrelation<'a> {
    fn new(run: &'a GridProfile, reference: &'a GridProfile, lo: i64, hi: i64, max_lag: i64, isa: Isa) -> Self {
        let width = (hi - lo).max(0) as usize;
        let dense_energy = (width > 0
            && dense(run, lo, width)
            && dense(reference, lo - max_lag, width + 2 * max_lag as usize))
        .then(|| {
            let i = (lo - run.k0) as usize;
            run.values
                .iter()
                .map(|c| {
                    isa.run(Dots {
                        a: &c[i..i + width],
                        b: &c[i..i + width],
                    })
                    .1
                })
                .sum()
        });
        FineCorrelation {
            run,
            reference,
            lo,
            hi,
            dense_energy,
            isa,
        }
    }

    fn at(&self, lag: i64) -> f64 {
        let Some(ea) = self.dense_energy else {
            return correlation_at(self.run, self.reference, self.lo, self.hi, lag);
        };
        let width = (self.hi - self.lo) as usize;
        let (i, j) = (
            (self.lo - self.run.k0) as usize,
            (self.lo + lag - self.reference.k0) as usize,
        );
        let (mut num, mut eb) = (0.0, 0.0);
        for (x, y) in self.run.values.iter().zip(&self.reference.values) {
            let (ab, bb) = self.isa.run(Dots {
                a: &x[i..i + width],
                b: &y[j..j + width],
            });
            num += ab;
            eb += bb;
        }
        if ea > 0.0 && eb > 0.0 {
            num / (ea * eb).sqrt()
        } else {
            f64::NAN
        }
    }
}

/// The best lag of window `lo..hi` on the full grid, starting from `guess`
/// (samples): the normalised correlation is computed at the lags within
/// `half` of the guess, and the search walks uphill a lag at a time until
/// the best lag has a lower one on either side or sits on the bound.
/// Returns the sub-sample lag and its peak correlation, as [`peak`] does
/// over all lags.
fn refine(fine: &FineCorrelation, guess: i64, half: i64, max_lag: i64) -> Option<(f64, f64)> {
    let (mut a, mut b) = ((guess - half).max(-max_lag), (guess + half).min(max_lag));
    let mut corr: Vec<f64> = (a..=b).map(|l| fine.at(l)).collect();
    loop {
        let i = best_index(&corr)? as i64;
        if i == 0 && a > -max_lag {
            a -= 1;
            corr.insert(0, fine.at(a));
        } else if i == b - a && b < max_lag {
            b += 1;
            corr.push(fine.at(b));
        } else {
            // corr[j] is the lag a + j
            return peak(&corr, -a);
        }
    }
}

/// Where [`align`] looks for each window's lag.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Search {
    /// Over the whole range: a coarse search by FFT, then refined.
    Whole,
    /// Uphill from lag zero on the full grid, for a run already roughly in
    /// place; a window whose peak found so is below the correlation floor
    /// or further than [`NEAR_M`] from zero is searched over the whole
    /// range after all (a walk that went far may have stopped on a side
    /// peak).
    Near,
}

/// Windows of one run that [`align`] gives one task: enough that a task's
/// scratch and transform plans are made rarely, few enough that a line of
/// ten runs still splits evenly over the cores.
const WINDOWS_PER_TASK: usize = 4;

/// How far from zero a [`Search::Near`] peak may lie, m: a run placed by a
/// first round is left with offsets of well under a metre.
const NEAR_M: f64 = 2.0;

/// The correction that moves `run` (D1, already on the grid) onto
/// `reference` (D1): `(offset_m, scale)` about `pivot_m`, or `None` when no
/// window correlates well enough. With [`Search::Whole`] each window's lag
/// is searched over the whole range on a coarse grid (every q-th point, by
/// FFT) and then refined on the full grid around the coarse peak
/// ([`refine`]); with [`Search::Near`] it is refined from lag zero.
pub fn align(
    run: &GridProfile,
    reference: &GridProfile,
    dx: f64,
    pivot_m: f64,
    cfg: &AlignConfig,
    search: Search,
) -> Option<(f64, f64)> {
    let n = run.len() as i64;
    if n == 0 {
        return None;
    }
    let max_lag = (cfg.search_m / dx).round() as i64;
    let win = ((cfg.window_m / dx).round() as i64).clamp(1, n);
    let windows = (n / win).max(1);
    let q = ((COARSE_DX_M / dx).floor() as i64).max(1);
    // the coarse grids, made when a window first needs them
    let coarse_pair: OnceLock<(GridProfile, GridProfile)> = OnceLock::new();
    let coarse_lag = (max_lag + q - 1) / q;
    let isa = Isa::best();
    // Window `w`'s (centre m, lag m, weight), when it correlates well enough.
    let window = |correlator: &mut Correlator, w: i64| -> Option<(f64, f64, f64)> {
        let lo = run.k0 + w * win;
        let hi = if w + 1 == windows { run.k0 + n } else { lo + win };
        let (clo, chi) = (ceil_div(lo, q), hi.div_euclid(q));
        let coarse = q > 1 && chi - clo >= 8;
        let near = (search == Search::Near && coarse)
            .then(|| {
                let fine = FineCorrelation::new(run, reference, lo, hi, max_lag, isa);
                refine(&fine, 0, (q / 2).max(1), max_lag)
            })
            .flatten()
            .filter(|(lag, qual)| *qual >= cfg.min_correlation && lag.abs() * dx <= NEAR_M);
        let found = if near.is_some() {
            near
        } else if coarse {
            let (coarse_run, coarse_ref) = coarse_pair.get_or_init(|| (decimate(run, q), decimate(reference, q)));
            let corr = correlator.correlation(coarse_run, coarse_ref, clo, chi, coarse_lag);
            peak(&corr, coarse_lag).and_then(|(lag, _)| {
                let guess = (lag.round() as i64 * q).clamp(-max_lag, max_lag);
                let fine = FineCorrelation::new(run, reference, lo, hi, max_lag, isa);
                refine(&fine, guess, (q / 2).max(1), max_lag)
            })
        } else {
            peak(&correlator.correlation(run, reference, lo, hi, max_lag), max_lag)
        };
        found
            .filter(|(_, qual)| *qual >= cfg.min_correlation)
            .map(|(lag, qual)| (0.5 * (lo + hi) as f64 * dx, lag * dx, qual))
    };
    // The windows over the threads, a few to a task (each task makes its
    // own transforms' scratch); a line's runs are too few to keep both
    // cores busy on their own. Collected in window order, so the fit below
    // sums them in the same order on any thread count.
    let pts: Vec<(f64, f64, f64)> = (0..windows as usize)
        .into_par_iter()
        .with_min_len(WINDOWS_PER_TASK)
        .map_init(Correlator::new, |c, w| window(c, w as i64))
        .flatten()
        .collect();
    if pts.is_empty() {
        return None;
    }
    let sw: f64 = pts.iter().map(|p| p.2).sum();
    let mean_lag = pts.iter().map(|p| p.2 * p.1).sum::<f64>() / sw;
    if pts.len() >= 2 {
        // weighted least squares lag = a + b (centre - pivot)
        let mc = pts.iter().map(|p| p.2 * (p.0 - pivot_m)).sum::<f64>() / sw;
        let sxx: f64 = pts.iter().map(|p| p.2 * (p.0 - pivot_m - mc).powi(2)).sum();
        let sxy: f64 = pts.iter().map(|p| p.2 * (p.0 - pivot_m - mc) * (p.1 - mean_lag)).sum();
        if sxx > 0.0 {
            let b = sxy / sxx;
            if b.abs() <= cfg.max_scale {
                return Some((mean_lag - b * mc, b));
            }
        }
    }
    Some((mean_lag, 0.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// A random D1-like profile on 0..len m.
    fn profile(len_m: f64, dx: f64, seed: u64) -> (Vec<f64>, Vec<Vec<f64>>) {
        let n = (len_m / dx) as usize + 1;
        let mut r = Rng::new(seed);
        let waves: Vec<(f64, f64, f64)> = (0..40)
            .map(|_| {
                (
                    3.0 + 22.0 * r.uniform(),
                    r.uniform() * std::f64::consts::TAU,
                    0.5 + r.uniform(),
                )
            })
            .collect();
        let x: Vec<f64> = (0..n).map(|i| i as f64 * dx).collect();
        let ch = |c: usize| -> Vec<f64> {
            x.iter()
                .map(|x| {
                    waves
                        .iter()
                        .map(|(l, p, a)| a * (std::f64::consts::TAU * x / l + p + c as f64).sin())
                        .sum()
                })
                .collect()
        };
        let v = vec![ch(0), ch(1), ch(2)];
        (x, v)
    }

    #[test]
    fn alignment_recovers_known_offset_and_scale() {
        let dx = 0.25;
        let (x, v) = profile(1500.0, dx, 3);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        // the run reports x_rep = x + 7.3 + 0.002 (x - 750): the correction
        // to find is its inverse, about -7.3 m and scale -0.002 at 750 m
        let (off, sc, pivot) = (7.3, 0.002, 750.0);
        let sub: Vec<usize> = (400..5600).step_by(5).collect(); // 1.25 m sampling
        let pos: Vec<f64> = sub.iter().map(|&i| pivot + (1.0 + sc) * (x[i] - pivot) + off).collect();
        let vals: Vec<Vec<f64>> = v.iter().map(|c| sub.iter().map(|&i| c[i]).collect()).collect();
        let raw = to_grid(&pos, &vals, &Correction::none(pivot), dx, 5.0);
        let (o, s) = align(&raw, &reference, dx, pivot, &AlignConfig::default(), Search::Whole).unwrap();
        let c = Correction::none(pivot).then(o, s);
        // the fitted map sends reported positions back to the truth
        for &i in &[500usize, 3000, 5500] {
            let rep = pivot + (1.0 + sc) * (x[i] - pivot) + off;
            assert!((c.apply(rep) - x[i]).abs() < 0.15, "at {} m: {} ", x[i], c.apply(rep));
        }
        // and the re-gridded run matches the reference
        let fixed = to_grid(&pos, &vals, &c, dx, 5.0);
        let k = 2000i64;
        assert!((fixed.at(1, k) - reference.at(1, k)).abs() < 0.1);
    }

    #[test]
    fn search_near_zero_agrees_with_the_whole_search_for_a_run_roughly_in_place() {
        let dx = 0.25;
        let (x, v) = profile(1500.0, dx, 5);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        // offsets a first round leaves (under a metre) and the scale it found
        for (off, sc) in [(0.4, 0.0), (-0.9, 0.0005), (0.15, -0.001)] {
            let pivot = 750.0;
            let pos: Vec<f64> = x.iter().map(|x| pivot + (1.0 + sc) * (x - pivot) + off).collect();
            let raw = to_grid(&pos, &v, &Correction::none(pivot), dx, 5.0);
            let cfg = AlignConfig::default();
            let whole = align(&raw, &reference, dx, pivot, &cfg, Search::Whole).unwrap();
            let near = align(&raw, &reference, dx, pivot, &cfg, Search::Near).unwrap();
            assert_eq!(whole, near, "offset {off}, scale {sc}");
            assert!((whole.0 + off).abs() < 0.1, "offset {off}: found {}", whole.0);
        }
        // a window that does not correlate near zero is searched over the
        // whole range: a profile with no value in common near lag zero
        let far: Vec<f64> = x.iter().map(|x| x + 20.0).collect();
        let raw = to_grid(&far, &v, &Correction::none(750.0), dx, 5.0);
        let cfg = AlignConfig::default();
        assert_eq!(
            align(&raw, &reference, dx, 750.0, &cfg, Search::Near),
            align(&raw, &reference, dx, 750.0, &cfg, Search::Whole)
        );
    }

    /// The windows go over the threads, but their lags are fitted in window
    /// order: the same bits on one thread and on three.
    #[test]
    fn alignment_gives_the_same_bits_on_any_thread_count() {
        let dx = 0.25;
        let (x, v) = profile(6000.0, dx, 11);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        let pivot = 3000.0;
        let pos: Vec<f64> = x.iter().map(|x| pivot + 1.0007 * (x - pivot) + 3.1).collect();
        let raw = to_grid(&pos, &v, &Correction::none(pivot), dx, 5.0);
        let cfg = AlignConfig::default();
        assert!(raw.len() as f64 * dx > 10.0 * cfg.window_m, "enough windows to split");
        let on = |threads: usize, search: Search| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            let (o, s) = pool
                .install(|| align(&raw, &reference, dx, pivot, &cfg, search))
                .expect("aligned");
            (o.to_bits(), s.to_bits())
        };
        for search in [Search::Whole, Search::Near] {
            assert_eq!(on(1, search), on(3, search), "{search:?}");
        }
    }

    /// The normalised correlation lag by lag, as defined: three sums over
    /// the points where both profiles have a value.
    fn direct_correlation(run: &GridProfile, reference: &GridProfile, lo: i64, hi: i64, max_lag: i64) -> Vec<f64> {
        (-max_lag..=max_lag)
            .map(|lag| {
                let (mut num, mut ea, mut eb) = (0.0, 0.0, 0.0);
                for c in 0..run.values.len() {
                    for k in lo..hi {
                        let (a, b) = (run.at(c, k), reference.at(c, k + lag));
                        if a.is_finite() && b.is_finite() {
                            num += a * b;
                            ea += a * a;
                            eb += b * b;
                        }
                    }
                }
                if ea > 0.0 && eb > 0.0 {
                    num / (ea * eb).sqrt()
                } else {
                    f64::NAN
                }
            })
            .collect()
    }

    #[test]
    fn fft_correlation_matches_the_direct_sums() {
        let dx = 0.25;
        let (x, mut v) = profile(400.0, dx, 5);
        // gaps in both: the sums count only points where both have a value
        for c in v.iter_mut() {
            c[300..340].fill(f64::NAN);
        }
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        let shifted: Vec<f64> = x.iter().map(|x| x + 3.1).collect();
        let mut w = v.clone();
        w[1][900..960].fill(f64::NAN);
        let run = to_grid(&shifted, &w, &Correction::none(0.0), dx, 5.0);
        let mut cor = Correlator::new();
        for (lo, hi, max_lag) in [(run.k0 + 100, run.k0 + 1300, 40), (run.k0, run.k0 + 77, 5)] {
            let fast = cor.correlation(&run, &reference, lo, hi, max_lag);
            let slow = direct_correlation(&run, &reference, lo, hi, max_lag);
            assert_eq!(fast.len(), slow.len());
            for (l, (f, s)) in fast.iter().zip(&slow).enumerate() {
                assert!((f - s).abs() < 1e-12, "lag {l}: {f} vs {s}");
            }
        }
        // no overlap at all: no correlation at any lag
        let far = GridProfile {
            k0: reference.k0 + reference.len() as i64 + 500,
            values: run.values.clone(),
        };
        let none = cor.correlation(&far, &reference, far.k0, far.k0 + 200, 20);
        assert!(none.iter().all(|v| v.is_nan()), "{none:?}");
    }

    #[test]
    fn correlation_of_stretches_without_gaps_matches_the_direct_sums() {
        let dx = 0.25;
        let (x, v) = profile(600.0, dx, 9);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        let shifted: Vec<f64> = x.iter().map(|x| x - 2.2).collect();
        let run = to_grid(&shifted, &v, &Correction::none(0.0), dx, 5.0);
        let mut cor = Correlator::new();
        let (lo, hi, max_lag) = (run.k0 + 300, run.k0 + 1500, 60);
        assert!(dense(&run, lo, 1200) && dense(&reference, lo - max_lag, 1200 + 120));
        let fast = cor.correlation(&run, &reference, lo, hi, max_lag);
        let slow = direct_correlation(&run, &reference, lo, hi, max_lag);
        for (l, (f, s)) in fast.iter().zip(&slow).enumerate() {
            assert!((f - s).abs() < 1e-12, "lag {l}: {f} vs {s}");
            assert!((correlation_at(&run, &reference, lo, hi, l as i64 - max_lag) - s).abs() < 1e-12);
            for isa in Isa::available() {
                let fine = FineCorrelation::new(&run, &reference, lo, hi, max_lag, isa);
                assert!(fine.dense_energy.is_some());
                assert!((fine.at(l as i64 - max_lag) - s).abs() < 1e-12, "{isa:?} lag {l}");
            }
        }
        // a gap anywhere in the reference's span takes the masked path, same sums
        let mut gappy = reference.clone();
        gappy.values[2][(lo - max_lag - gappy.k0) as usize + 3] = f64::NAN;
        assert!(!dense(&gappy, lo - max_lag, 1200 + 120));
        let fast = cor.correlation(&run, &gappy, lo, hi, max_lag);
        let slow = direct_correlation(&run, &gappy, lo, hi, max_lag);
        let fine = FineCorrelation::new(&run, &gappy, lo, hi, max_lag, Isa::best());
        assert!(fine.dense_energy.is_none());
        for (l, (f, s)) in fast.iter().zip(&slow).enumerate() {
            assert!((f - s).abs() < 1e-12, "lag {l}: {f} vs {s}");
            assert!((fine.at(l as i64 - max_lag) - s).abs() < 1e-12, "lag {l}");
        }
    }

    #[test]
    fn coarse_search_then_refinement_finds_the_peak_of_the_full_search() {
        let dx = 0.25;
        let (x, v) = profile(2000.0, dx, 7);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        let mut r = Rng::new(11);
        let mut cor = Correlator::new();
        let max_lag = 120;
        let mut checked = 0;
        for shift in [-23.4, -4.1, 0.3, 2.65, 17.9] {
            // a shifted, noisy, partly missing copy
            let pos: Vec<f64> = x.iter().map(|x| x + shift).collect();
            let mut w: Vec<Vec<f64>> = v
                .iter()
                .map(|c| c.iter().map(|y| y + 0.3 * r.normal()).collect())
                .collect();
            w[0][2000..2100].fill(f64::NAN);
            let run = to_grid(&pos, &w, &Correction::none(0.0), dx, 5.0);
            let coarse = (decimate(&run, 4), decimate(&reference, 4));
            for lo in (run.k0 + 200..run.k0 + run.len() as i64 - 1400).step_by(1300) {
                let hi = lo + 1200;
                let full = peak(&cor.correlation(&run, &reference, lo, hi, max_lag), max_lag).unwrap();
                let (clo, chi) = (ceil_div(lo, 4), hi.div_euclid(4));
                let (cl, _) = peak(&cor.correlation(&coarse.0, &coarse.1, clo, chi, 30), 30).unwrap();
                let isa = Isa::best();
                let fine = FineCorrelation::new(&run, &reference, lo, hi, max_lag, isa);
                let fast = refine(&fine, cl.round() as i64 * 4, 2, max_lag).unwrap();
                assert!(
                    (full.0 - fast.0).abs() < 1e-6,
                    "shift {shift}, window {lo}: {full:?} vs {fast:?}"
                );
                assert!(
                    (full.1 - fast.1).abs() < 1e-9,
                    "shift {shift}, window {lo}: {full:?} vs {fast:?}"
                );
                checked += 1;
            }
        }
        assert!(checked >= 20, "{checked} windows");
    }

    #[test]
    fn refinement_walks_uphill_from_a_poor_guess() {
        let dx = 0.25;
        let (x, v) = profile(800.0, dx, 8);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        let pos: Vec<f64> = x.iter().map(|x| x - 6.0).collect();
        let run = to_grid(&pos, &v, &Correction::none(0.0), dx, 5.0);
        let (lo, hi) = (run.k0 + 400, run.k0 + 1600);
        // the run's feature at k sits at k + 24 in the reference
        let fine = FineCorrelation::new(&run, &reference, lo, hi, 120, Isa::best());
        assert!(fine.dense_energy.is_some());
        let (lag, q) = refine(&fine, 12, 2, 120).unwrap();
        assert!((lag - 24.0).abs() < 1e-3 && q > 0.999, "{lag} {q}");
    }

    #[test]
    fn decimation_keeps_the_points_on_multiples_of_the_step() {
        let p = GridProfile {
            k0: -5,
            values: vec![(0..11).map(|i| i as f64).collect()],
        };
        // k = -5..=5: the multiples of 4 are -4, 0 and 4
        let d = decimate(&p, 4);
        assert_eq!(d.k0, -1);
        assert_eq!(d.values[0], vec![1.0, 5.0, 9.0]);
    }

    #[test]
    fn search_is_bounded() {
        let dx = 0.25;
        let (x, v) = profile(1200.0, dx, 4);
        let reference = to_grid(&x, &v, &Correction::none(0.0), dx, 5.0);
        let pos: Vec<f64> = x.iter().map(|x| x + 45.0).collect();
        let raw = to_grid(&pos, &v, &Correction::none(600.0), dx, 5.0);
        let cfg = AlignConfig::default();
        if let Some((o, _)) = align(&raw, &reference, dx, 600.0, &cfg, Search::Whole) {
            assert!(o.abs() <= cfg.search_m + 1e-9, "offset {o} beyond the search bound");
        }
    }
}
