//! FFT plans for the track module, from the realfft and rustfft crates.
//!
//! Planning a transform (choosing its algorithm, computing its twiddle
//! factors) costs about as much as running it, and the track module runs the
//! same few lengths many times (the band-pass pads to powers of two, Welch
//! repeats one segment length), so plans are kept in small caches keyed by
//! length and shared by all threads (plans are immutable). Each cache holds
//! plans whose lengths add up to at most [`CACHE_BUDGET`], evicting the least
//! recently used, so a one-off huge transform (a long synthesis) does not pin
//! its twiddles in memory for the life of the process.
//!
//! rustfft picks its kernels (AVX, SSE or scalar) for the CPU it runs on, so
//! results are the same bytes run to run on one machine but may differ at
//! rounding level between CPUs.

use std::sync::{Arc, Mutex, MutexGuard};

use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};

pub(crate) use rustfft::num_complex::Complex64;

/// Largest sum of the lengths of the plans one cache keeps: a plan's twiddles
/// take about its length in complex numbers, so this bounds each cache near
/// 256 MiB, far above the band-pass and Welch lengths of a night.
const CACHE_BUDGET: usize = 1 << 24;

/// Plans by length, least recently used first.
struct PlanCache<P> {
    budget: usize,
    plans: Vec<(usize, P)>,
}

impl<P: Clone> PlanCache<P> {
    const fn new(budget: usize) -> Self {
        PlanCache {
            budget,
            plans: Vec::new(),
        }
    }

    /// The cached plan for `len`, now the most recently used.
    fn take(&mut self, len: usize) -> Option<P> {
        let i = self.plans.iter().position(|(l, _)| *l == len)?;
        let entry = self.plans.remove(i);
        let plan = entry.1.clone();
        self.plans.push(entry);
        Some(plan)
    }

    /// Keeps `plan` unless it alone exceeds the budget, then evicts the
    /// least recently used until the rest fit.
    fn keep(&mut self, len: usize, plan: P) {
        if len > self.budget || self.plans.iter().any(|(l, _)| *l == len) {
            return;
        }
        self.plans.push((len, plan));
        while self.plans.iter().map(|(l, _)| l).sum::<usize>() > self.budget {
            self.plans.remove(0);
        }
    }
}

fn lock<P>(cache: &Mutex<PlanCache<P>>) -> MutexGuard<'_, PlanCache<P>> {
    // The cache is consistent between statements, so a panic elsewhere while
    // it was held leaves nothing to repair.
    cache.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The plan for `len` from `cache`, made by `make` on a miss. Planning runs
/// outside the lock so one thread planning a long transform does not hold up
/// the others (two threads may then plan the same length; one plan is kept).
fn cached<P: Clone>(cache: &Mutex<PlanCache<P>>, len: usize, make: impl FnOnce() -> P) -> P {
    if let Some(plan) = lock(cache).take(len) {
        return plan;
    }
    let plan = make();
    lock(cache).keep(len, plan.clone());
    plan
}

type RealForward = Arc<dyn RealToComplex<f64>>;
type RealInverse = Arc<dyn ComplexToReal<f64>>;
type ComplexPlan = Arc<dyn Fft<f64>>;

static REAL_FORWARD: Mutex<PlanCache<RealForward>> = Mutex::new(PlanCache::new(CACHE_BUDGET));
static REAL_INVERSE: Mutex<PlanCache<RealInverse>> = Mutex::new(PlanCache::new(CACHE_BUDGET));
static COMPLEX_INVERSE: Mutex<PlanCache<ComplexPlan>> = Mutex::new(PlanCache::new(CACHE_BUDGET));

/// Forward real-to-complex transform of `len` samples (`len / 2 + 1` bins,
/// unnormalised: `X_k = sum_j x_j e^{-2 pi i k j / len}`), any length.
pub(crate) fn real_forward(len: usize) -> RealForward {
    cached(&REAL_FORWARD, len, || RealFftPlanner::new().plan_fft_forward(len))
}

/// Inverse complex-to-real transform of `len` samples from `len / 2 + 1`
/// bins, unnormalised (`x_j = sum_k X_k e^{+2 pi i k j / len}` over the
/// Hermitian spectrum); the imaginary parts of DC and, for even `len`,
/// Nyquist must be zero.
pub(crate) fn real_inverse(len: usize) -> RealInverse {
    cached(&REAL_INVERSE, len, || RealFftPlanner::new().plan_fft_inverse(len))
}

/// In-place inverse complex transform of `len` points, unnormalised
/// (`x_j = sum_k X_k e^{+2 pi i k j / len}`), any length.
pub(crate) fn complex_inverse(len: usize) -> ComplexPlan {
    cached(&COMPLEX_INVERSE, len, || FftPlanner::new().plan_fft_inverse(len))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// The DFT by its definition, O(n^2), with the phase index reduced
    /// modulo n so long sums keep their accuracy.
    fn naive_dft(x: &[Complex64], sign: f64) -> Vec<Complex64> {
        let n = x.len();
        (0..n)
            .map(|k| {
                x.iter()
                    .enumerate()
                    .map(|(j, v)| v * Complex64::cis(sign * 2.0 * PI * ((k * j) % n) as f64 / n as f64))
                    .sum()
            })
            .collect()
    }

    fn noise(n: usize, seed: u64) -> Vec<f64> {
        let mut r = crate::rng::Rng::new(seed);
        (0..n).map(|_| r.normal()).collect()
    }

    // Powers of two, smooth, odd and prime lengths (realfft and rustfft use
    // different algorithms for each).
    const LENGTHS: [usize; 10] = [1, 2, 3, 8, 12, 64, 100, 243, 257, 1000];

    #[test]
    fn real_forward_matches_the_naive_dft() {
        for n in LENGTHS {
            let x = noise(n, n as u64);
            let xc: Vec<Complex64> = x.iter().map(|&v| Complex64::new(v, 0.0)).collect();
            let want = naive_dft(&xc, -1.0);
            let plan = real_forward(n);
            let (mut input, mut out) = (x.clone(), plan.make_output_vec());
            plan.process(&mut input, &mut out).expect("lengths from the plan");
            assert_eq!(out.len(), n / 2 + 1);
            let e = out.iter().zip(&want).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max);
            assert!(e < 1e-10 * n as f64, "n {n}: error {e}");
        }
    }

    #[test]
    fn real_inverse_matches_the_naive_dft_of_the_hermitian_spectrum() {
        for n in LENGTHS {
            let mut half: Vec<Complex64> = noise(2 * (n / 2 + 1), 7 + n as u64)
                .chunks(2)
                .map(|c| Complex64::new(c[0], c[1]))
                .collect();
            half[0].im = 0.0;
            if n % 2 == 0 {
                half[n / 2].im = 0.0;
            }
            let full: Vec<Complex64> = (0..n)
                .map(|k| if k <= n / 2 { half[k] } else { half[n - k].conj() })
                .collect();
            let want = naive_dft(&full, 1.0);
            let plan = real_inverse(n);
            let mut out = plan.make_output_vec();
            plan.process(&mut half, &mut out).expect("lengths and Hermitian ends");
            let e = out.iter().zip(&want).map(|(a, b)| (a - b.re).abs()).fold(0.0, f64::max);
            assert!(e < 1e-10 * n as f64, "n {n}: error {e}");
        }
    }

    #[test]
    fn complex_inverse_matches_the_naive_dft() {
        for n in LENGTHS {
            let x: Vec<Complex64> = noise(2 * n, 3 + n as u64)
                .chunks(2)
                .map(|c| Complex64::new(c[0], c[1]))
                .collect();
            let want = naive_dft(&x, 1.0);
            let mut y = x.clone();
            complex_inverse(n).process(&mut y);
            let e = y.iter().zip(&want).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max);
            assert!(e < 1e-10 * n as f64, "n {n}: error {e}");
        }
    }

    #[test]
    fn plans_are_reused_per_length() {
        let a = real_forward(4096);
        let b = real_forward(4096);
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!(a.len(), 4096);
        assert_eq!(real_inverse(4096).len(), 4096);
        assert_eq!(complex_inverse(4096).len(), 4096);
    }

    #[test]
    fn cache_keeps_within_its_budget_least_recently_used_out() {
        let mut c = PlanCache::new(10);
        c.keep(4, 'a');
        c.keep(4, 'x'); // already there: the first plan stays
        c.keep(3, 'b');
        assert_eq!(c.take(4), Some('a')); // 4 is now the most recent
        c.keep(5, 'c'); // 4 + 3 + 5 > 10: 3 goes
        assert_eq!(c.take(3), None);
        assert_eq!(c.take(4), Some('a'));
        assert_eq!(c.take(5), Some('c'));
        c.keep(11, 'd'); // alone over the budget: not kept
        assert_eq!(c.take(11), None);
        assert_eq!(c.plans.len(), 2);
    }
}
