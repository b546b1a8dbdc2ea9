//! GPU path (wgpu): a context module and one module per shader; the compute
//! stages each have a CPU twin that follows the shader's arithmetic (and an
//! f64 reference) so that stages can be compared one by one.

pub mod bandwidth;
pub mod context;
pub mod filter;
pub mod gram;

pub use bandwidth::copy_bandwidth;
pub use context::{list_adapters, AdapterSummary, DeviceChoice, GpuContext, GpuError};
pub use filter::{
    filter_bank, filter_bank_twin, filter_bank_with, filter_ref, fits_loop_budget, FilterConfig, FilterModel,
    FilterStats, RunInput,
};
pub use gram::{
    lagged_correlations, lagged_correlations_ref, lagged_correlations_twin, lagged_correlations_with, GramConfig,
    GramStats, Segment,
};
