//! A pure FIR model (no output recursion) run by overlap-save FFT
//! convolution: the same `v[i][t] = sum_j sum_k b[k][i nu + j] u[j][t -
//! first - k]` as the direct form in `input_terms`, input samples outside the
//! record counting as zero, at a cost per sample that grows with log(taps)
//! instead of taps.
//!
//! The record is cut into blocks of `L = N - nb + 1` output samples (N the
//! FFT size, a power of two chosen from the tap count by [`fft_size`]). A
//! block's N input samples are transformed once per input; every output
//! multiplies them by its tap spectra, sums over the inputs in the frequency
//! domain (a MIMO FIR is a sum of SISO convolutions) and takes one inverse
//! transform. The last `L` samples of that circular convolution are the
//! linear one. Blocks are independent, so they are spread over the threads
//! in groups that each reuse one set of buffers; the result does not depend
//! on the grouping, so the bytes do not depend on the thread count.
//!
//! A non-finite input sample (NaN, infinity) would spread over its whole
//! block through the transform. It enters the transform as zero instead,
//! and every output sample within its reach is then recomputed by the
//! direct sum, in the direct kernel's order (input by input, tap by tap, one
//! fused multiply-add each), so those samples are the direct form's bytes.
//!
//! Layer: kernels (the bottom). May import `simd` (and `rng` in tests) only.

use super::poly::Poly;
use super::signals::Signals;
use rayon::prelude::*;
use realfft::num_complex::Complex64;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use std::sync::{Arc, Mutex};

/// Smallest FFT size considered: below it the transforms' fixed costs
/// dominate and the direct kernel always wins.
const MIN_FFT: usize = 64;

/// Largest FFT size considered (2^16): past it the per-sample cost hardly
/// falls and the per-task buffers (inputs x N complex values) outgrow the
/// caches.
const MAX_FFT: usize = 1 << 16;

/// Cost model, in nanoseconds of one core. The direct form is one fused
/// multiply-add per tap, input, output and sample (0.065 ns: the README's
/// 0.14 s for 1e6 samples x 3 outputs x 6 inputs x 241 taps on 2 cores,
/// AVX-512). The two FFT constants are set from `benches/backends.rs`'s
/// `fir_direct_vs_fft_3x6` group (3 outputs x 6 inputs, 2e5 samples, on
/// the same 2 cores): the two forms tie at 8 taps (23.5 ms direct, 25.9 ms
/// FFT) and the FFT wins from 16 (36.9 ms against 25.3 ms), so the model
/// puts the crossover between them; at 241 taps it measured 307 ms against
/// 30 ms.
const DIRECT_NS_PER_MAC: f64 = 0.065;
/// One real transform of N samples costs `FFT_NS * N log2 N`.
const FFT_NS: f64 = 0.12;
/// One complex multiply-add of the spectral products.
const SPECTRAL_NS_PER_MAC: f64 = 0.3;

/// FFT plans by size, shared by all threads (plans are immutable). Sizes are
/// powers of two up to [`MAX_FFT`], so the cache holds at most 17 pairs.
type Plans = (Arc<dyn RealToComplex<f64>>, Arc<dyn ComplexToReal<f64>>);
static PLANS: Mutex<Vec<(usize, Plans)>> = Mutex::new(Vec::new());

/// The forward and inverse plans of size `n_fft`, planned on first use
/// (also the refit's lagged sums, `gram::LagSums`).
pub(super) fn plans(n_fft: usize) -> Plans {
    // The cache is consistent between statements, so a panic elsewhere while
    // it was held leaves nothing to repair.
    let mut cache = PLANS.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((_, p)) = cache.iter().find(|(n, _)| *n == n_fft) {
        return p.clone();
    }
    let mut planner = RealFftPlanner::new();
    let p = (planner.plan_fft_forward(n_fft), planner.plan_fft_inverse(n_fft));
    cache.push((n_fft, p.clone()));
    p
}

/// Modelled cost of the direct form over `n` samples, in nanoseconds.
pub fn direct_cost(ny: usize, nu: usize, nb: usize, n: usize) -> f64 {
    (ny * nu * nb) as f64 * n as f64 * DIRECT_NS_PER_MAC
}

/// Modelled cost of overlap-save at FFT size `n_fft` over `n` samples, in
/// nanoseconds: per block, one forward transform per input, one inverse per
/// output and `ny nu` spectral products; `None` when `n_fft` cannot hold
/// the taps.
pub fn fft_cost(ny: usize, nu: usize, nb: usize, n: usize, n_fft: usize) -> Option<f64> {
    let block = (n_fft + 1).checked_sub(nb).filter(|&l| l > 0)?;
    let blocks = n.div_ceil(block) as f64;
    let transforms = (nu + ny) as f64 * FFT_NS * n_fft as f64 * n_fft.ilog2() as f64;
    let products = (ny * nu * (n_fft / 2 + 1)) as f64 * SPECTRAL_NS_PER_MAC;
    Some(blocks * (transforms + products))
}

/// The FFT size for `nb` taps: the power of two, from [`MIN_FFT`] to
/// [`MAX_FFT`] and at least twice the taps, with the lowest modelled cost
/// per output sample of a long record.
pub fn fft_size(ny: usize, nu: usize, nb: usize) -> usize {
    let per_sample = |n_fft: usize| {
        let block = (n_fft + 1 - nb) as f64;
        fft_cost(ny, nu, nb, 1, n_fft).map_or(f64::INFINITY, |c| c / block)
    };
    let smallest = (2 * nb).next_power_of_two().clamp(MIN_FFT, MAX_FFT);
    std::iter::successors(Some(smallest), |&s| (s < MAX_FFT).then_some(2 * s))
        .min_by(|&a, &b| per_sample(a).total_cmp(&per_sample(b)))
        .unwrap_or(MAX_FFT)
}

/// Whether overlap-save is cheaper than the direct form for `poly` over `n`
/// samples: only a pure FIR (no output recursion) with finite taps that fit
/// the largest FFT, and only where [`fft_cost`] at [`fft_size`] is below
/// [`direct_cost`].
pub fn fft_pays(poly: &Poly, n: usize) -> bool {
    let (ny, nu, nb) = (poly.ny, poly.nu, poly.b.len());
    if !poly.a.is_empty() || ny == 0 || nu == 0 || nb == 0 || 2 * nb > MAX_FFT || n == 0 {
        return false;
    }
    if !poly.b.iter().flatten().all(|c| c.is_finite()) {
        return false;
    }
    let n_fft = fft_size(ny, nu, nb);
    fft_cost(ny, nu, nb, n, n_fft).is_some_and(|f| f < direct_cost(ny, nu, nb, n))
}

/// A pure FIR model's taps as spectra at one FFT size, made once and used
/// for every run.
pub struct FftFir {
    ny: usize,
    nu: usize,
    nb: usize,
    first: i64,
    n_fft: usize,
    forward: Arc<dyn RealToComplex<f64>>,
    inverse: Arc<dyn ComplexToReal<f64>>,
    /// `spectra[(i nu + j) bins + f]`: bin f of the taps from input j to
    /// output i, divided by N (the inverse transform is unnormalised).
    spectra: Vec<Complex64>,
    /// `coef[(i nu + j) nb + k]`, for the direct recomputation near
    /// non-finite inputs, in the direct kernel's order.
    coef: Vec<f64>,
}

impl FftFir {
    /// The spectra of a pure FIR's taps at [`fft_size`]; `None` for a model
    /// with an output recursion, non-finite taps, no taps or more taps than
    /// the largest FFT holds (those run in the direct form).
    pub fn new(poly: &Poly) -> Option<FftFir> {
        let (ny, nu, nb) = (poly.ny, poly.nu, poly.b.len());
        let finite = poly.b.iter().flatten().all(|c| c.is_finite());
        if !poly.a.is_empty() || ny == 0 || nu == 0 || nb == 0 || 2 * nb > MAX_FFT || !finite {
            return None;
        }
        Some(FftFir::with_size(poly, fft_size(ny, nu, nb)))
    }

    /// As [`FftFir::new`] at a chosen FFT size (a power of two of at least
    /// the tap count), for the tests of block edges.
    fn with_size(poly: &Poly, n_fft: usize) -> FftFir {
        let (ny, nu, nb) = (poly.ny, poly.nu, poly.b.len());
        let (forward, inverse) = plans(n_fft);
        let bins = n_fft / 2 + 1;
        let coef: Vec<f64> = (0..ny * nu)
            .flat_map(|ij| poly.b.iter().map(move |bk| bk[ij]))
            .collect();
        let mut spectra = vec![Complex64::new(0.0, 0.0); ny * nu * bins];
        let mut x = vec![0.0; n_fft];
        let mut scratch = vec![Complex64::new(0.0, 0.0); forward.get_scratch_len()];
        let scale = 1.0 / n_fft as f64;
        for (taps, spectrum) in coef.chunks_exact(nb).zip(spectra.chunks_exact_mut(bins)) {
            x.fill(0.0);
            x[..nb].iter_mut().zip(taps).for_each(|(v, c)| *v = c * scale);
            forward
                .process_with_scratch(&mut x, spectrum, &mut scratch)
                .expect("buffers sized by the plan");
        }
        FftFir {
            ny,
            nu,
            nb,
            first: poly.b_first_lag,
            n_fft,
            forward,
            inverse,
            spectra,
            coef,
        }
    }

    /// The FIR over inputs `u[channel][t]` (as many channels as the model
    /// has inputs, of equal length): `ny` channels of `u[0].len()` samples.
    pub fn run(&self, u: &[&[f64]]) -> Signals {
        let (ny, nb) = (self.ny, self.nb);
        assert_eq!(u.len(), self.nu, "one channel per model input");
        let n = u.first().map_or(0, |c| c.len());
        let mut y = Signals::zeros(ny, n).expect("outputs x samples fit in memory");
        if n == 0 {
            return y;
        }
        let block = self.n_fft + 1 - nb;
        let blocks = n.div_ceil(block);
        // Groups of blocks, a few per thread so that uneven ones even out;
        // each group allocates its buffers once.
        let per_task = blocks.div_ceil(4 * rayon::current_num_threads()).max(1);
        let task_len = per_task * block;
        let redo = self.affected(u, n);
        let mut chunks: Vec<_> = y.iter_mut().map(|c| c.chunks_mut(task_len)).collect();
        // Task k holds samples k task_len .. of every output.
        let tasks: Vec<Vec<&mut [f64]>> = (0..n.div_ceil(task_len))
            .map(|_| {
                chunks
                    .iter_mut()
                    .map(|c| c.next().expect("one chunk per task"))
                    .collect()
            })
            .collect();
        tasks.into_par_iter().enumerate().for_each(|(k, mut out)| {
            let start = k * task_len;
            self.run_task(u, start, &mut out, !redo.is_empty());
            for &(lo, hi) in &redo {
                let end = start + out[0].len();
                for t in lo.max(start)..hi.min(end) {
                    for (i, o) in out.iter_mut().enumerate() {
                        o[t - start] = self.direct_sample(u, i, t);
                    }
                }
            }
        });
        y
    }

    /// The output samples within reach of a non-finite input sample, as
    /// sorted disjoint ranges `lo..hi`: sample s reaches outputs `s + first`
    /// to `s + first + nb - 1`.
    fn affected(&self, u: &[&[f64]], n: usize) -> Vec<(usize, usize)> {
        let mut ranges: Vec<(usize, usize)> = Vec::new();
        for s in 0..n {
            if u.iter().all(|c| c[s].is_finite()) {
                continue;
            }
            let lo = (s as i64 + self.first).clamp(0, n as i64) as usize;
            let hi = (s as i64 + self.first + self.nb as i64).clamp(0, n as i64) as usize;
            match ranges.last_mut() {
                Some(last) if lo <= last.1 => last.1 = last.1.max(hi),
                _ if lo < hi => ranges.push((lo, hi)),
                _ => {}
            }
        }
        ranges
    }

    /// Output sample `t` of output `i` by the direct sum, in the order and
    /// rounding of `input_terms`'s kernel.
    fn direct_sample(&self, u: &[&[f64]], i: usize, t: usize) -> f64 {
        let n = u[0].len() as i64;
        let mut acc = 0.0f64;
        for (j, c) in u.iter().enumerate() {
            let taps = &self.coef[(i * self.nu + j) * self.nb..][..self.nb];
            for (k, &b) in taps.iter().enumerate() {
                let s = t as i64 - self.first - k as i64;
                let x = if (0..n).contains(&s) { c[s as usize] } else { 0.0 };
                acc = b.mul_add(x, acc);
            }
        }
        acc
    }

    /// The blocks of one task: outputs `start .. start + out[i].len()`.
    /// `clean` zeroes non-finite inputs (needed only when the run has any).
    fn run_task(&self, u: &[&[f64]], start: usize, out: &mut [&mut [f64]], clean: bool) {
        let (nu, nb, n_fft) = (self.nu, self.nb, self.n_fft);
        let n = u[0].len() as i64;
        let block = n_fft + 1 - nb;
        let bins = n_fft / 2 + 1;
        let zero = Complex64::new(0.0, 0.0);
        let mut x = vec![0.0; n_fft];
        let mut spectra = vec![zero; nu * bins];
        let mut acc = vec![zero; bins];
        let mut yb = vec![0.0; n_fft];
        let scratch_len = self.forward.get_scratch_len().max(self.inverse.get_scratch_len());
        let mut scratch = vec![zero; scratch_len];
        let len = out[0].len();
        for b0 in (0..len).step_by(block) {
            let m = block.min(len - b0);
            // x[q] is u(s0 + q): the block's outputs reach back nb - 1 taps.
            let s0 = (start + b0) as i64 - self.first - (nb as i64 - 1);
            let lo = s0.clamp(0, n);
            let hi = (s0 + n_fft as i64).clamp(0, n);
            for (c, spectrum) in u.iter().zip(spectra.chunks_exact_mut(bins)) {
                x.fill(0.0);
                if lo < hi {
                    let dst = &mut x[(lo - s0) as usize..(hi - s0) as usize];
                    dst.copy_from_slice(&c[lo as usize..hi as usize]);
                    if clean {
                        dst.iter_mut().filter(|v| !v.is_finite()).for_each(|v| *v = 0.0);
                    }
                }
                self.forward
                    .process_with_scratch(&mut x, spectrum, &mut scratch)
                    .expect("buffers sized by the plan");
            }
            for (i, o) in out.iter_mut().enumerate() {
                let taps = &self.spectra[i * nu * bins..(i + 1) * nu * bins];
                acc.fill(zero);
                for (xs, hs) in spectra.chunks_exact(bins).zip(taps.chunks_exact(bins)) {
                    for ((a, xv), hv) in acc.iter_mut().zip(xs).zip(hs) {
                        *a += xv * hv;
                    }
                }
                // Real inputs give exactly real DC and Nyquist bins; the
                // inverse transform requires them so.
                acc[0].im = 0.0;
                acc[bins - 1].im = 0.0;
                self.inverse
                    .process_with_scratch(&mut acc, &mut yb, &mut scratch)
                    .expect("buffers sized by the plan");
                o[b0..b0 + m].copy_from_slice(&yb[nb - 1..nb - 1 + m]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn fir(r: &mut Rng, ny: usize, nu: usize, nb: usize, first: i64) -> Poly {
        Poly {
            ny,
            nu,
            a: vec![],
            b: (0..nb).map(|_| (0..ny * nu).map(|_| r.normal()).collect()).collect(),
            b_first_lag: first,
        }
    }

    fn noise(r: &mut Rng, nu: usize, n: usize) -> Vec<Vec<f64>> {
        (0..nu)
            .map(|_| (0..n).map(|_| 3.0 * r.normal() + 1.0).collect())
            .collect()
    }

    /// The largest |output| the taps and inputs allow: what FFT rounding is
    /// relative to.
    fn bound(p: &Poly, u: &[&[f64]]) -> f64 {
        let umax = u.iter().flat_map(|c| c.iter()).fold(0.0f64, |m, v| m.max(v.abs()));
        let bmax = (0..p.ny)
            .map(|i| {
                p.b.iter()
                    .map(|bk| bk[i * p.nu..(i + 1) * p.nu].iter().map(|c| c.abs()).sum::<f64>())
                    .sum()
            })
            .fold(0.0f64, f64::max);
        umax * bmax
    }

    /// FFT output against the direct form (`Poly::simulate`): within 1e-13
    /// of [`bound`] where the direct form is finite, the same bytes (NaN
    /// for NaN) where it is not.
    fn assert_matches(got: &Signals, p: &Poly, u: &[&[f64]], case: &str) {
        let want = p.simulate(u);
        assert_eq!((got.channels(), got.len()), (want.channels(), want.len()), "{case}");
        let clean: Vec<Vec<f64>> = u
            .iter()
            .map(|c| c.iter().map(|v| if v.is_finite() { *v } else { 0.0 }).collect())
            .collect();
        let tol = 1e-13 * bound(p, &clean.iter().map(|c| c.as_slice()).collect::<Vec<_>>()).max(1e-300);
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            for (t, (a, b)) in g.iter().zip(w).enumerate() {
                if b.is_finite() {
                    assert!(
                        (a - b).abs() <= tol,
                        "{case}: output {i} sample {t}: {a} vs {b} (tol {tol:e})"
                    );
                } else {
                    assert_eq!(a.to_bits(), b.to_bits(), "{case}: output {i} sample {t}: {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn equals_the_direct_form_over_shapes_lengths_and_block_sizes() {
        let mut r = Rng::new(77);
        // (ny, nu, nb, first lag, n): the nightly job's two-sided FIR, pure
        // delays and look-aheads, records shorter than a block or than the
        // taps, lengths that are not a multiple of the block.
        let cases = [
            (3, 6, 241, -120, 10_000),
            (3, 6, 241, -120, 100),
            (1, 1, 241, -120, 241),
            (2, 3, 64, 0, 5000),
            (2, 1, 301, 5, 7777),
            (1, 4, 500, -600, 3000),
            (3, 2, 1001, -500, 20_001),
            (2, 2, 33, -40, 1),
            (4, 5, 129, -64, 2049),
        ];
        for (ny, nu, nb, first, n) in cases {
            let p = fir(&mut r, ny, nu, nb, first);
            let data = noise(&mut r, nu, n);
            let u: Vec<&[f64]> = data.iter().map(|c| c.as_slice()).collect();
            let smallest = nb.next_power_of_two();
            for n_fft in [smallest, 2 * smallest, fft_size(ny, nu, nb)] {
                let got = FftFir::with_size(&p, n_fft).run(&u);
                assert_matches(&got, &p, &u, &format!("{ny}x{nu}x{nb} first {first} n {n} fft {n_fft}"));
            }
        }
    }

    #[test]
    fn an_impulse_gives_the_taps_back() {
        // A unit impulse at sample s0 of input j: output i at t is the tap
        // b[t - first - s0][i nu + j], zero elsewhere.
        let mut r = Rng::new(5);
        let (ny, nu, nb, first, n) = (2, 3, 241, -120, 3000);
        let p = fir(&mut r, ny, nu, nb, first);
        let plan = FftFir::new(&p).expect("a pure FIR");
        for (j, s0) in [(0, 1000usize), (2, 50), (1, 2990)] {
            let mut data = vec![vec![0.0; n]; nu];
            data[j][s0] = 1.0;
            let u: Vec<&[f64]> = data.iter().map(|c| c.as_slice()).collect();
            let y = plan.run(&u);
            for i in 0..ny {
                for t in 0..n {
                    let k = t as i64 - first - s0 as i64;
                    let want = if (0..nb as i64).contains(&k) {
                        p.b[k as usize][i * nu + j]
                    } else {
                        0.0
                    };
                    assert!((y[i][t] - want).abs() <= 1e-14, "input {j} at {s0}, output {i}, t {t}");
                }
            }
        }
    }

    #[test]
    fn non_finite_inputs_give_the_direct_forms_bytes_within_reach_only() {
        let mut r = Rng::new(12);
        let (ny, nu, nb, first, n) = (3, 4, 241, -120, 9000);
        let p = fir(&mut r, ny, nu, nb, first);
        let mut data = noise(&mut r, nu, n);
        // A lone NaN, a gap of NaN, infinities of both signs in one reach
        // (their sum is NaN), one at each end of the record.
        data[0][4000] = f64::NAN;
        data[1][6000..6300].iter_mut().for_each(|v| *v = f64::NAN);
        data[2][7000] = f64::INFINITY;
        data[3][7010] = f64::NEG_INFINITY;
        data[2][8000] = f64::INFINITY;
        data[1][0] = f64::NAN;
        data[3][n - 1] = f64::NAN;
        let u: Vec<&[f64]> = data.iter().map(|c| c.as_slice()).collect();
        let got = FftFir::with_size(&p, 1024).run(&u);
        assert_matches(&got, &p, &u, "non-finite inputs");
        // Outside every reach the outputs are finite.
        let finite = got[0].iter().filter(|v| v.is_finite()).count();
        assert!(finite > n / 2, "{finite}");
        assert!(got[0][2000].is_finite() && got[0][4000].is_nan() && got[0][8000].is_infinite());
    }

    #[test]
    fn the_rule_keeps_recursions_short_taps_and_short_records_direct() {
        let mut r = Rng::new(1);
        let long = fir(&mut r, 3, 6, 241, -120);
        assert!(fft_pays(&long, 1_000_000));
        // The measured crossover of the 3 x 6 shape lies between 8 and 16 taps.
        assert!(!fft_pays(&fir(&mut r, 3, 6, 8, -4), 1_000_000));
        assert!(fft_pays(&fir(&mut r, 3, 6, 16, -8), 1_000_000));
        assert!(!fft_pays(&fir(&mut r, 1, 1, 10, 1), 1_000_000));
        assert!(!fft_pays(&long, 1), "one sample is cheaper direct");
        let arx = Poly {
            a: vec![vec![0.1; 9]],
            ..fir(&mut r, 3, 3, 241, 1)
        };
        assert!(!fft_pays(&arx, 1_000_000) && FftFir::new(&arx).is_none());
        let mut bad = long.clone();
        bad.b[3][2] = f64::NAN;
        assert!(!fft_pays(&bad, 1_000_000) && FftFir::new(&bad).is_none());
        // The block is at least as long as the taps.
        for nb in [1, 10, 241, 1000, 20_000] {
            let s = fft_size(3, 6, nb);
            assert!(
                s.is_power_of_two() && s >= 2 * nb.min(MAX_FFT / 2) && s <= MAX_FFT,
                "{nb}: {s}"
            );
        }
    }
}
