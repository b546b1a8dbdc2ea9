//! GPU path (wgpu): a context module and one module per shader; the compute
//! stages each have a CPU twin that follows the shader's arithmetic (and an
//! f64 reference) so that stages can be compared one by one.
//!
//! Layer: kernels (the bottom layer, beside `simd`). May import std, wgpu,
//! bytemuck and pollster; nothing from the crate's other modules (the tests
//! use `crate::rng`). The compute backends (`crate::compute`) are its only
//! users above.
//!
//! Each stage with a plan (`filter`, `gram`) is split the same way: `plan`
//! decides what every dispatch does and drives an executor, `dispatch` runs
//! that plan on the device, `twin` runs the same plan on the CPU, and
//! `reference` is the defining sum in f64.

pub mod bandwidth;
pub mod context;
pub mod filter;
pub mod gram;

pub use bandwidth::copy_bandwidth;
pub use context::{list_adapters, AdapterSummary, DeviceChoice, GpuContext, GpuError};
pub use filter::{
    filter_ref, fits_loop_budget, run_filters, run_filters_twin, run_filters_with, FilterConfig, FilterStats,
    OverLoopBudget, PackedFilter, RunInput,
};
pub use gram::{
    lagged_correlations, lagged_correlations_ref, lagged_correlations_twin, lagged_correlations_with, GramConfig,
    GramStats, Segment,
};
