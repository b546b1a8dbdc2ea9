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
            Ok(Some(ctx)) => Ok(Box::new(GpuBackend { ctx })),
            Ok(None) => Ok(Box::new(CpuBackend)),
            Err(e) => {
                tracing::warn!("no usable GPU ({e}); using the CPU");
                Ok(Box::new(CpuBackend))
            }
        },
        #[cfg(feature = "gpu")]
        DeviceRequest::Gpu => match crate::gpu::GpuContext::new(crate::gpu::DeviceChoice::Gpu)? {
            Some(ctx) => Ok(Box::new(GpuBackend { ctx })),
            None => Err(ComputeError::NoAdapter),
        },
        #[cfg(not(feature = "gpu"))]
        DeviceRequest::Auto => Ok(Box::new(CpuBackend)),
        #[cfg(not(feature = "gpu"))]
        DeviceRequest::Gpu => Err(ComputeError::NoGpuBuild),
    }
}

/// wgpu compute shaders (f32 kernels, f64 final reductions on the host).
#[cfg(feature = "gpu")]
pub struct GpuBackend {
    pub ctx: crate::gpu::GpuContext,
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

    fn filter_bank(&self, models: &[BankModel], runs: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, ComputeError> {
        use crate::gpu::{filter_bank, FilterModel, RunInput};
        let fm: Vec<FilterModel> = models
            .iter()
            .map(|m| FilterModel {
                ny: m.poly.ny,
                nu: m.poly.nu,
                a: m.poly.a.iter().flatten().map(|v| *v as f32).collect(),
                na: m.poly.a.len(),
                b: m.poly.b.iter().flatten().map(|v| *v as f32).collect(),
                b_first_lag: m.poly.b_first_lag as i32,
                reverse: m.reverse,
            })
            .collect();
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
        let y = filter_bank(&self.ctx, &fm, &inputs)?;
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
