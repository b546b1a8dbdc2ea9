//! Compute backends: the data-heavy stages (lagged Gram sums per model cell,
//! filter banks) behind one trait, with a rayon CPU implementation and a wgpu
//! one. `--device auto|cpu|gpu` picks; solves and SVDs stay on the CPU (faer).

use crate::ident::gram::LagGram;
use crate::ident::Poly;
use rayon::prelude::*;

/// What the user asked for with `--device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Default)]
pub enum DeviceRequest {
    /// A real GPU when one exists, otherwise the CPU (a software adapter is
    /// slower than rayon, so it is never picked automatically).
    #[default]
    Auto,
    Cpu,
    /// Any GPU adapter, the software one (lavapipe) included; an error if none.
    Gpu,
}

#[derive(Debug, thiserror::Error)]
pub enum ComputeError {
    #[cfg(feature = "gpu")]
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    #[error("--device gpu: this build has no GPU support (built without the `gpu` feature)")]
    NoGpuBuild,
    #[error("--device gpu: no GPU adapter found")]
    NoAdapter,
}

/// One stretch of standardised stacked signal [y; u] (channel-major), tagged
/// with the model cell whose Gram it feeds.
pub struct CellSegment<'a> {
    pub cell: usize,
    pub z: Vec<&'a [f64]>,
}

/// A model to run over inputs: free simulation from zero state, on
/// time-reversed input when `reverse`.
#[derive(Debug, Clone)]
pub struct BankModel {
    pub poly: Poly,
    pub reverse: bool,
}

pub trait Backend: Sync {
    /// Adapter or CPU description for logs and reports.
    fn describe(&self) -> String;

    /// One lagged Gram per cell (`cells` of them) over the segments.
    fn gram_cells(
        &self,
        segments: &[CellSegment],
        channels: usize,
        max_lag: usize,
        cells: usize,
    ) -> Result<Vec<LagGram>, ComputeError>;

    /// The lagged Gram of segments (`segments[k][channel][t]`) standardised
    /// channel by channel, `z / scales`. This default standardises copies of
    /// the data, which the GPU path converts anyway.
    fn gram_standardised(
        &self,
        segments: &[Vec<&[f64]>],
        scales: &[f64],
        max_lag: usize,
    ) -> Result<LagGram, ComputeError> {
        let scaled: Vec<Vec<Vec<f64>>> = segments
            .par_iter()
            .map(|z| {
                z.iter()
                    .zip(scales)
                    .map(|(ch, s)| ch.iter().map(|v| v / s).collect())
                    .collect()
            })
            .collect();
        let cells: Vec<CellSegment> = scaled
            .iter()
            .map(|z| CellSegment {
                cell: 0,
                z: z.iter().map(|v| v.as_slice()).collect(),
            })
            .collect();
        Ok(self.gram_cells(&cells, scales.len(), max_lag, 1)?.remove(0))
    }

    /// Every model over every run: `out[model * runs.len() + run][channel][t]`;
    /// `runs[r][channel][t]`.
    fn filter_bank(&self, models: &[BankModel], runs: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, ComputeError>;

    /// Where this backend's filter banks ran since it was opened: `None` for
    /// the CPU backend, which has nowhere else to run them.
    fn filter_use(&self) -> Option<FilterUse> {
        None
    }
}

/// Counts of a GPU backend's filter-bank work, so that callers and tests can
/// tell the GPU filter from the CPU fallback for models it does not admit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FilterUse {
    /// Batches dispatched to the GPU filter shader.
    pub gpu_batches: usize,
    /// (model, run) pairs filtered on the GPU.
    pub gpu_pairs: usize,
    /// (model, run) pairs filtered on the CPU because their model is not
    /// admitted to the GPU filter ([`gpu_filter_admits`]).
    pub cpu_pairs: usize,
}

/// rayon over segments and (model, run) pairs; f64 throughout.
pub struct CpuBackend;

/// Segments one CPU task sums before its partial Gram is merged: enough to
/// amortise a partial for many short segments, few enough to spread them.
const SEGMENTS_PER_TASK: usize = 8;

impl Backend for CpuBackend {
    fn describe(&self) -> String {
        format!("CPU (rayon, {} threads, f64)", rayon::current_num_threads())
    }

    /// Segments are summed in fixed runs of [`SEGMENTS_PER_TASK`] and the
    /// runs merged in order, so the bytes do not depend on the thread count.
    fn gram_cells(
        &self,
        segments: &[CellSegment],
        channels: usize,
        max_lag: usize,
        cells: usize,
    ) -> Result<Vec<LagGram>, ComputeError> {
        let fresh = || (0..cells).map(|_| LagGram::new(channels, max_lag)).collect::<Vec<_>>();
        let runs: Vec<Vec<LagGram>> = segments
            .par_chunks(SEGMENTS_PER_TASK)
            .map(|run| {
                let mut acc = fresh();
                for s in run {
                    acc[s.cell].add_segment(&s.z);
                }
                acc
            })
            .collect();
        let mut total = fresh();
        for run in &runs {
            for (x, y) in total.iter_mut().zip(run) {
                x.merge(y);
            }
        }
        Ok(total)
    }

    /// Sums the raw data and divides each Gram entry by its two channels'
    /// scales afterwards (D G D), instead of a standardised copy of every
    /// channel: one pass over the data fewer and no large allocation.
    fn gram_standardised(
        &self,
        segments: &[Vec<&[f64]>],
        scales: &[f64],
        max_lag: usize,
    ) -> Result<LagGram, ComputeError> {
        let cells: Vec<CellSegment> = segments.iter().map(|z| CellSegment { cell: 0, z: z.clone() }).collect();
        let mut g = self.gram_cells(&cells, scales.len(), max_lag, 1)?.remove(0);
        g.standardise(scales);
        Ok(g)
    }

    fn filter_bank(&self, models: &[BankModel], runs: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, ComputeError> {
        let pairs: Vec<(usize, usize)> = (0..models.len())
            .flat_map(|m| (0..runs.len()).map(move |r| (m, r)))
            .collect();
        Ok(pairs
            .par_iter()
            .map(|&(m, r)| simulate_one(&models[m], &runs[r]))
            .collect())
    }
}

/// The CPU free run of one model over one run (the reference for the GPU).
pub fn simulate_one(model: &BankModel, u: &[Vec<f64>]) -> Vec<Vec<f64>> {
    if model.reverse {
        let rev: Vec<Vec<f64>> = u.iter().map(|c| c.iter().rev().copied().collect()).collect();
        let rr: Vec<&[f64]> = rev.iter().map(|c| c.as_slice()).collect();
        let mut y = model.poly.simulate(&rr);
        y.iter_mut().for_each(|c| c.reverse());
        y
    } else {
        let ur: Vec<&[f64]> = u.iter().map(|c| c.as_slice()).collect();
        model.poly.simulate(&ur)
    }
}

/// Opens the backend the user asked for.
pub fn open(request: DeviceRequest) -> Result<Box<dyn Backend>, ComputeError> {
    match request {
        DeviceRequest::Cpu => Ok(Box::new(CpuBackend)),
        #[cfg(feature = "gpu")]
        DeviceRequest::Auto => match crate::gpu::GpuContext::new(crate::gpu::DeviceChoice::Auto) {
            Ok(Some(ctx)) => Ok(Box::new(GpuBackend::new(ctx))),
            Ok(None) => Ok(Box::new(CpuBackend)),
            Err(e) => {
                tracing::warn!("no usable GPU ({e}); using the CPU");
                Ok(Box::new(CpuBackend))
            }
        },
        #[cfg(feature = "gpu")]
        DeviceRequest::Gpu => match crate::gpu::GpuContext::new(crate::gpu::DeviceChoice::Gpu)? {
            Some(ctx) => Ok(Box::new(GpuBackend::new(ctx))),
            None => Err(ComputeError::NoAdapter),
        },
        #[cfg(not(feature = "gpu"))]
        DeviceRequest::Auto => Ok(Box::new(CpuBackend)),
        #[cfg(not(feature = "gpu"))]
        DeviceRequest::Gpu => Err(ComputeError::NoGpuBuild),
    }
}

/// Largest l1 gain of a model's AR part admitted to the GPU filter (see
/// [`gpu_filter_admits`]).
#[cfg(feature = "gpu")]
pub const GPU_MAX_AR_GAIN: f64 = 1e4;

/// Longest impulse response [`ar_l1_gain`] sums; a model whose slowest pole
/// needs longer to decay (spectral radius above about 0.99998) is refused.
const GAIN_HORIZON: usize = 1 << 20;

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
#[cfg(feature = "gpu")]
pub fn gpu_filter_admits(poly: &Poly) -> Result<(), String> {
    crate::gpu::filter::fits_loop_budget(&filter_model(&BankModel {
        poly: poly.clone(),
        reverse: false,
    }))?;
    let gain = ar_l1_gain(poly, GPU_MAX_AR_GAIN)?;
    if gain > GPU_MAX_AR_GAIN {
        return Err(format!(
            "the l1 gain of its AR part exceeds {GPU_MAX_AR_GAIN:e}, too much growth for f32 rounding"
        ));
    }
    Ok(())
}

/// The l1 gain of `poly`'s AR part, sum_t max_o sum_p |H_t[o][p]| for
/// H(q) = A(q)^-1 (1 for a FIR model), summed until the slowest pole has
/// decayed by 1e-9, or until the sum passes `cap` (then the partial sum,
/// over `cap`). `Err` when the model is unstable or decays too slowly to sum
/// (spectral radius above about 0.99998).
pub fn ar_l1_gain(poly: &Poly, cap: f64) -> Result<f64, String> {
    let (ny, na) = (poly.ny, poly.a.len());
    if na == 0 {
        return Ok(1.0);
    }
    let rho = poly.spectral_radius();
    if rho.is_nan() || rho >= 1.0 {
        return Err(format!("its spectral radius {rho:.6} is not below 1"));
    }
    let horizon = ((1e-9f64).ln() / rho.ln()).ceil() + na as f64;
    if horizon > GAIN_HORIZON as f64 {
        return Err(format!("its spectral radius {rho:.6} is too close to 1"));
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

/// The GPU filter's form of a bank model (coefficients rounded to f32).
#[cfg(feature = "gpu")]
fn filter_model(m: &BankModel) -> crate::gpu::FilterModel {
    crate::gpu::FilterModel {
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
#[cfg(feature = "gpu")]
pub struct GpuBackend {
    pub ctx: crate::gpu::GpuContext,
    usage: std::sync::Mutex<FilterUse>,
}

#[cfg(feature = "gpu")]
impl GpuBackend {
    pub fn new(ctx: crate::gpu::GpuContext) -> GpuBackend {
        GpuBackend {
            ctx,
            usage: std::sync::Mutex::new(FilterUse::default()),
        }
    }

    /// Models admitted to the GPU over every run, `[model * runs + run]`;
    /// counts the batches dispatched.
    fn gpu_bank(&self, models: &[&BankModel], runs: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, ComputeError> {
        use crate::gpu::{filter_bank_with, FilterConfig, RunInput};
        let fm: Vec<_> = models.iter().map(|m| filter_model(m)).collect();
        let packed: Vec<Vec<f32>> = runs
            .iter()
            .map(|u| {
                let n = u.first().map_or(0, |c| c.len());
                (0..n).flat_map(|t| u.iter().map(move |c| c[t] as f32)).collect()
            })
            .collect();
        let inputs: Vec<RunInput> = packed
            .iter()
            .zip(runs)
            .map(|(d, u)| RunInput {
                data: d,
                len: u.first().map_or(0, |c| c.len()),
            })
            .collect();
        let (y, stats) = filter_bank_with(&self.ctx, &fm, &inputs, &FilterConfig::default())?;
        self.usage.lock().unwrap_or_else(|e| e.into_inner()).gpu_batches += stats.batches;
        Ok(y.into_iter()
            .enumerate()
            .map(|(k, v)| {
                let ny = models[k / runs.len().max(1)].poly.ny;
                let n = v.len() / ny.max(1);
                (0..ny)
                    .map(|i| (0..n).map(|t| v[t * ny + i] as f64).collect())
                    .collect()
            })
            .collect())
    }
}

#[cfg(feature = "gpu")]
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
    fn filter_bank(&self, models: &[BankModel], runs: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, ComputeError> {
        let verdicts: Vec<Result<(), String>> = models.iter().map(|m| gpu_filter_admits(&m.poly)).collect();
        for (k, v) in verdicts.iter().enumerate() {
            if let Err(why) = v {
                tracing::warn!("model {k} is filtered on the CPU, not the GPU: {why}");
            }
        }
        let admitted: Vec<&BankModel> = models
            .iter()
            .zip(&verdicts)
            .filter(|(_, v)| v.is_ok())
            .map(|(m, _)| m)
            .collect();
        let gpu_out = if admitted.is_empty() {
            Vec::new()
        } else {
            self.gpu_bank(&admitted, runs)?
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

    /// The CPU Gram without its `gram_standardised` override: the trait's
    /// default, which standardises copies of the data.
    struct Copying;

    impl Backend for Copying {
        fn describe(&self) -> String {
            "copying".into()
        }
        fn gram_cells(
            &self,
            segments: &[CellSegment],
            channels: usize,
            max_lag: usize,
            cells: usize,
        ) -> Result<Vec<LagGram>, ComputeError> {
            CpuBackend.gram_cells(segments, channels, max_lag, cells)
        }
        fn filter_bank(
            &self,
            models: &[BankModel],
            runs: &[Vec<Vec<f64>>],
        ) -> Result<Vec<Vec<Vec<f64>>>, ComputeError> {
            CpuBackend.filter_bank(models, runs)
        }
    }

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
        assert!(ar_l1_gain(&ar1(1.01), f64::INFINITY)
            .unwrap_err()
            .contains("not below 1"));
        assert!(ar_l1_gain(&ar1(0.999999), f64::INFINITY)
            .unwrap_err()
            .contains("too close"));
        // Stops once past the cap.
        let g = ar_l1_gain(&ar1(0.9999), 100.0).unwrap();
        assert!(g > 100.0 && g < 102.0, "{g}");
    }

    #[cfg(feature = "gpu")]
    #[test]
    fn gpu_admission_follows_the_documented_criterion() {
        // Gains 5,000 and 20,000 either side of the limit.
        assert!(gpu_filter_admits(&ar1(0.9998)).is_ok());
        assert!(gpu_filter_admits(&ar1(0.99995)).unwrap_err().contains("gain"));
        assert!(gpu_filter_admits(&ar1(1.01)).unwrap_err().contains("spectral radius"));
        // FIR models have gain 1: admitted unless over the loop budget.
        let fir = |nb: usize| Poly {
            ny: 3,
            nu: 6,
            a: vec![],
            b: vec![vec![0.1; 18]; nb],
            b_first_lag: -(nb as i64) / 2,
        };
        assert!(gpu_filter_admits(&fir(241)).is_ok());
        assert!(gpu_filter_admits(&fir(3000)).unwrap_err().contains("loop passes"));
    }

    #[test]
    fn folded_scaling_equals_standardised_copies() {
        let mut r = crate::rng::Rng::new(3);
        let data: Vec<Vec<Vec<f64>>> = [500usize, 9, 4100, 2]
            .iter()
            .map(|&n| {
                (0..3)
                    .map(|k| (0..n).map(|_| (k + 1) as f64 * r.normal() + 0.2).collect())
                    .collect()
            })
            .collect();
        let segs: Vec<Vec<&[f64]>> = data.iter().map(|s| s.iter().map(|c| c.as_slice()).collect()).collect();
        let scales = [0.7, 2.5, 40.0];
        let want = Copying.gram_standardised(&segs, &scales, 5).unwrap();
        let got = CpuBackend.gram_standardised(&segs, &scales, 5).unwrap();
        assert_eq!((got.rows, got.segments), (want.rows, want.segments));
        let scale = want.g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (a, b) in got.g.iter().zip(&want.g) {
            assert!((a - b).abs() <= 1e-12 * scale, "{a} vs {b}");
        }
    }
}
