//! Compute backends: the data-heavy stages (lagged Gram sums per model cell,
//! many models run as filters over many runs) behind one trait, with a
//! rayon CPU implementation ([`cpu`]) and a wgpu one ([`gpu`]). `--device auto|cpu|gpu` picks; solves
//! and SVDs stay on the CPU (faer).
//!
//! Layer: compute backends, above the kernels (`crate::gpu`, `crate::simd`,
//! the Gram and filter kernels) and below identification. May import the
//! kernel layer, rayon and tracing; nothing from `ident` and above.

mod cpu;
#[cfg(feature = "gpu")]
mod gpu;

pub use cpu::{simulate_one, CpuBackend};
#[cfg(feature = "gpu")]
pub use gpu::{ar_l1_gain, gpu_filter_admits, ArGainError, GpuBackend, GpuRefusal, GPU_MAX_AR_GAIN};

// The kernel types the backends compute with; `cpu` and `gpu` import them
// from here.
use crate::kernel::LagGram;
use crate::kernel::Poly;
use crate::kernel::Signals;

use rayon::prelude::*;

/// What the user asked for with `--device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceRequest {
    /// A real GPU when one exists, otherwise the CPU (a software adapter is
    /// slower than rayon, so it is never picked automatically).
    #[default]
    Auto,
    Cpu,
    /// Any GPU adapter, the software one (lavapipe) included; an error if none.
    Gpu,
}

impl DeviceRequest {
    /// The names `--device` takes, in the order of the variants.
    pub const NAMES: [&'static str; 3] = ["auto", "cpu", "gpu"];
}

impl std::str::FromStr for DeviceRequest {
    type Err = crate::data::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        crate::data::parse_name("device", s, &Self::NAMES)
    }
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
    #[error(transparent)]
    Signals(#[from] crate::kernel::SignalsError),
}

/// One stretch of standardised stacked signal [y; u] (channel-major), tagged
/// with the model cell whose Gram it feeds.
pub struct CellSegment<'a> {
    pub cell: usize,
    pub z: Vec<&'a [f64]>,
}

/// A polynomial model run as a filter over inputs: free simulation from zero
/// state, on time-reversed input when `reverse`. (A model *bank* is the mass
/// x speed cells of `uncertainty::Bank`; this is one filter of a batch.)
#[derive(Debug, Clone)]
pub struct Filter {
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

    /// Every model over every run: `out[model * runs.len() + run]`, each
    /// with the model's outputs as channels. The runs are borrowed, so a
    /// caller lends the inputs it holds instead of copying them.
    fn run_filters(&self, models: &[Filter], runs: &[&Signals]) -> Result<Vec<Signals>, ComputeError>;

    /// Where this backend's filters ran since it was opened: `None` for
    /// the CPU backend, which has nowhere else to run them.
    fn filter_use(&self) -> Option<FilterUse> {
        None
    }
}

/// Counts of a GPU backend's filter work, so that callers and tests can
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
