//! The GPU backend: the Gram sums and the model filters on wgpu shaders
//! (`crate::gpu`), f32 kernels with f64 final reductions on the host, and
//! the admission rule that keeps a model off the GPU filter unless f32
//! holds parity for it (refused models run on the CPU backend).
//!
//! Layer: compute backends. May import the kernel layer (`crate::gpu`),
//! rayon and tracing, and the shared types of `super`.

use super::{simulate_one, Backend, CellSegment, ComputeError, Filter, FilterUse, LagGram, Poly, Signals};
use crate::gpu::OverLoopBudget;
use rayon::prelude::*;

/// Largest l1 gain of a model's AR part admitted to the GPU filter (see
/// [`gpu_filter_admits`]).
pub const GPU_MAX_AR_GAIN: f64 = 1e4;

/// Longest impulse response [`ar_l1_gain`] sums; a model whose slowest pole
/// needs longer to decay (spectral radius above about 0.99998) is refused.
const GAIN_HORIZON: usize = 1 << 20;

/// Why the GPU filter does not run a model ([`gpu_filter_admits`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GpuRefusal {
    #[error(transparent)]
    LoopBudget(#[from] OverLoopBudget),
    #[error(transparent)]
    ArGain(#[from] ArGainError),
    #[error(
        "the l1 gain of its AR part exceeds {:e}, too much growth for f32 rounding",
        GPU_MAX_AR_GAIN
    )]
    GainTooLarge,
}

/// Why [`ar_l1_gain`] cannot sum a model's impulse response.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArGainError {
    #[error("its spectral radius {0:.6} is not below 1")]
    Unstable(f64),
    #[error("its spectral radius {0:.6} is too close to 1")]
    SlowDecay(f64),
}

/// Whether the GPU filter runs `poly`; `Err` says why not. Both `--device
/// auto` and `--device gpu` run a refused model on the CPU instead (with a
/// warning), so the GPU only ever filters models it holds parity for:
///
/// 1. the filter shader can run it within its loop budget
///    ([`crate::gpu::filter::fits_loop_budget`]): about ny (ny + 2) na^2 and
///    ny (nu + 2) nb up to 32,000, so na <= 46 with 3 outputs, nb <= 1,364
///    with 3 outputs and 6 inputs;
/// 2. its AR part is stable with an l1 gain ([`ar_l1_gain`]) of at most
///    [`GPU_MAX_AR_GAIN`]: a rounding error made anywhere in the recursion
///    grows by at most this gain, so the f32 filter stays within about
///    2^-24 x 1e4 = 6e-4 of the signal's peak of the f64 one (measured: 3e-5
///    of the signal RMS at gain 4e3, a 3 x 3 ARX(10, 10) with spectral radius
///    0.9999). This refuses unstable models and those with a spectral radius
///    above about 0.99998.
pub fn gpu_filter_admits(poly: &Poly) -> Result<(), GpuRefusal> {
    crate::gpu::filter::fits_loop_budget(&filter_model(&Filter {
        poly: poly.clone(),
        reverse: false,
    }))?;
    let gain = ar_l1_gain(poly, GPU_MAX_AR_GAIN)?;
    if gain > GPU_MAX_AR_GAIN {
        return Err(GpuRefusal::GainTooLarge);
    }
    Ok(())
}

/// The l1 gain of `poly`'s AR part, sum_t max_o sum_p |H_t[o][p]| for
/// H(q) = A(q)^-1 (1 for a FIR model), summed until the slowest pole has
/// decayed by 1e-9, or until the sum passes `cap` (then the partial sum,
/// over `cap`). `Err` when the model is unstable or decays too slowly to sum
/// (spectral radius above about 0.99998).
pub fn ar_l1_gain(poly: &Poly, cap: f64) -> Result<f64, ArGainError> {
    let (ny, na) = (poly.ny, poly.a.len());
    if na == 0 {
        return Ok(1.0);
    }
    let rho = poly.spectral_radius();
    if rho.is_nan() || rho >= 1.0 {
        return Err(ArGainError::Unstable(rho));
    }
    let horizon = ((1e-9f64).ln() / rho.ln()).ceil() + na as f64;
    if horizon > GAIN_HORIZON as f64 {
        return Err(ArGainError::SlowDecay(rho));
    }
    // H_t in a ring of na + 1 steps, each ny x ny row-major.
    let block = ny * ny;
    let mut ring = vec![0.0f64; (na + 1) * block];
    let mut gain = 0.0;
    for t in 0..horizon as usize {
        let slot = t % (na + 1);
        let mut worst = 0.0f64;
        for o in 0..ny {
            let mut row = 0.0;
            for c in 0..ny {
                let mut v = if t == 0 && o == c { 1.0 } else { 0.0 };
                for k in 1..=na.min(t) {
                    let past = &ring[((t - k) % (na + 1)) * block..][..block];
                    for p in 0..ny {
                        v -= poly.a[k - 1][o * ny + p] * past[p * ny + c];
                    }
                }
                ring[slot * block + o * ny + c] = v;
                row += v.abs();
            }
            worst = worst.max(row);
        }
        gain += worst;
        if gain > cap {
            break;
        }
    }
    Ok(gain)
}

/// The GPU filter's form of a model (coefficients rounded to f32).
fn filter_model(m: &Filter) -> crate::gpu::PackedFilter {
    crate::gpu::PackedFilter {
        ny: m.poly.ny,
        nu: m.poly.nu,
        a: m.poly.a.iter().flatten().map(|v| *v as f32).collect(),
        na: m.poly.a.len(),
        b: m.poly.b.iter().flatten().map(|v| *v as f32).collect(),
        b_first_lag: m.poly.b_first_lag as i32,
        reverse: m.reverse,
    }
}

/// wgpu compute shaders (f32 kernels, f64 final reductions on the host).
pub struct GpuBackend {
    pub ctx: crate::gpu::GpuContext,
    usage: std::sync::Mutex<FilterUse>,
}

impl GpuBackend {
    pub fn new(ctx: crate::gpu::GpuContext) -> GpuBackend {
        GpuBackend {
            ctx,
            usage: std::sync::Mutex::new(FilterUse::default()),
        }
    }

    /// Models admitted to the GPU over every run, `[model * runs + run]`;
    /// counts the batches dispatched.
    fn run_on_gpu(&self, models: &[&Filter], runs: &[&Signals]) -> Result<Vec<Signals>, ComputeError> {
        use crate::gpu::{run_filters_with, FilterConfig, RunInput};
        let fm: Vec<_> = models.iter().map(|m| filter_model(m)).collect();
        let packed: Vec<Vec<f32>> = runs
            .iter()
            .map(|u| (0..u.len()).flat_map(|t| u.iter().map(move |c| c[t] as f32)).collect())
            .collect();
        let inputs: Vec<RunInput> = packed
            .iter()
            .zip(runs)
            .map(|(d, u)| RunInput { data: d, len: u.len() })
            .collect();
        let (y, stats) = run_filters_with(&self.ctx, &fm, &inputs, &FilterConfig::default())?;
        self.usage.lock().unwrap_or_else(|e| e.into_inner()).gpu_batches += stats.batches;
        y.into_iter()
            .enumerate()
            .map(|(k, v)| {
                let ny = models[k / runs.len().max(1)].poly.ny;
                let n = v.len() / ny.max(1);
                let mut out = Signals::zeros(ny, n)?;
                for (i, c) in out.iter_mut().enumerate() {
                    c.iter_mut()
                        .zip(v[i..].iter().step_by(ny))
                        .for_each(|(o, x)| *o = *x as f64);
                }
                Ok(out)
            })
            .collect()
    }
}

impl Backend for GpuBackend {
    fn describe(&self) -> String {
        self.ctx.describe()
    }

    fn gram_cells(
        &self,
        segments: &[CellSegment],
        channels: usize,
        max_lag: usize,
        cells: usize,
    ) -> Result<Vec<LagGram>, ComputeError> {
        use crate::gpu::{lagged_correlations, Segment};
        let mut data: Vec<f32> = Vec::new();
        let mut table = Vec::new();
        for s in segments {
            let n = s.z.first().map_or(0, |c| c.len());
            if n <= max_lag {
                continue;
            }
            table.push(Segment {
                offset: data.len() / channels,
                len: n,
                start: max_lag,
                cell: s.cell,
            });
            data.extend((0..n).flat_map(|t| s.z.iter().map(move |c| c[t] as f32)));
        }
        let mut out: Vec<LagGram> = (0..cells).map(|_| LagGram::new(channels, max_lag)).collect();
        if !table.is_empty() {
            let sums = lagged_correlations(&self.ctx, &data, channels, &table, max_lag, cells)?;
            let per_cell = (max_lag + 1) * channels * channels;
            for (c, g) in out.iter_mut().enumerate() {
                g.add_correlations(&sums[c * per_cell..(c + 1) * per_cell]);
            }
        }
        // Edge corrections are a few rows per segment: exact, on the host.
        for s in segments {
            out[s.cell].add_edges(&s.z);
        }
        Ok(out)
    }

    /// Admitted models ([`gpu_filter_admits`]) on the GPU, the others on the
    /// CPU, each with a one-line warning naming why.
    fn run_filters(&self, models: &[Filter], runs: &[&Signals]) -> Result<Vec<Signals>, ComputeError> {
        let verdicts: Vec<Result<(), GpuRefusal>> = models.iter().map(|m| gpu_filter_admits(&m.poly)).collect();
        for (k, v) in verdicts.iter().enumerate() {
            if let Err(why) = v {
                tracing::warn!("model {k} is filtered on the CPU, not the GPU: {why}");
            }
        }
        let admitted: Vec<&Filter> = models
            .iter()
            .zip(&verdicts)
            .filter(|(_, v)| v.is_ok())
            .map(|(m, _)| m)
            .collect();
        let gpu_out = if admitted.is_empty() {
            Vec::new()
        } else {
            self.run_on_gpu(&admitted, runs)?
        };
        let mut gpu_out = gpu_out.into_iter();
        let mut out = Vec::with_capacity(models.len() * runs.len());
        for (m, v) in models.iter().zip(&verdicts) {
            if v.is_ok() {
                out.extend(gpu_out.by_ref().take(runs.len()));
            } else {
                out.extend(runs.par_iter().map(|u| simulate_one(m, u)).collect::<Vec<_>>());
            }
        }
        let mut usage = self.usage.lock().unwrap_or_else(|e| e.into_inner());
        usage.gpu_pairs += admitted.len() * runs.len();
        usage.cpu_pairs += (models.len() - admitted.len()) * runs.len();
        Ok(out)
    }

    fn filter_use(&self) -> Option<FilterUse> {
        Some(*self.usage.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ar1(a: f64) -> Poly {
        Poly {
            ny: 1,
            nu: 1,
            a: vec![vec![-a]],
            b: vec![vec![1.0]],
            b_first_lag: 1,
        }
    }

    #[test]
    fn ar_gain_matches_analytic_sums() {
        // y(t) = a y(t-1): H_t = a^t, gain 1 / (1 - |a|).
        for a in [0.5, -0.9, 0.999] {
            let g = ar_l1_gain(&ar1(a), f64::INFINITY).unwrap();
            assert!((g - 1.0 / (1.0 - f64::abs(a))).abs() <= 1e-6 * g, "{a}: {g}");
        }
        // Two outputs, y0 driven by y1: H_t = [[0.5^t, t 0.5^(t-1) c]; [0, 0.5^t]]
        // for A_1 = -[[0.5, c], [0, 0.5]]; row 0 dominates, sum 2 + 4 c.
        let c = 0.3;
        let p = Poly {
            ny: 2,
            nu: 1,
            a: vec![vec![-0.5, -c, 0.0, -0.5]],
            b: vec![vec![1.0, 1.0]],
            b_first_lag: 1,
        };
        let g = ar_l1_gain(&p, f64::INFINITY).unwrap();
        assert!((g - (2.0 + 4.0 * c)).abs() <= 1e-6, "{g}");
        let msg = |e: ArGainError| e.to_string();
        assert!(msg(ar_l1_gain(&ar1(1.01), f64::INFINITY).unwrap_err()).contains("not below 1"));
        assert!(msg(ar_l1_gain(&ar1(0.999999), f64::INFINITY).unwrap_err()).contains("too close"));
        // Stops once past the cap.
        let g = ar_l1_gain(&ar1(0.9999), 100.0).unwrap();
        assert!(g > 100.0 && g < 102.0, "{g}");
    }

    #[test]
    fn gpu_admission_follows_the_documented_criterion() {
        // Gains 5,000 and 20,000 either side of the limit.
        assert!(gpu_filter_admits(&ar1(0.9998)).is_ok());
        let why = |p: &Poly| gpu_filter_admits(p).unwrap_err().to_string();
        assert_eq!(
            why(&ar1(0.99995)),
            "the l1 gain of its AR part exceeds 1e4, too much growth for f32 rounding"
        );
        assert_eq!(why(&ar1(1.01)), "its spectral radius 1.010000 is not below 1");
        // FIR models have gain 1: admitted unless over the loop budget.
        let fir = |nb: usize| Poly {
            ny: 3,
            nu: 6,
            a: vec![],
            b: vec![vec![0.1; 18]; nb],
            b_first_lag: -(nb as i64) / 2,
        };
        assert!(gpu_filter_admits(&fir(241)).is_ok());
        assert!(why(&fir(3000)).contains("loop passes"));
    }
}
