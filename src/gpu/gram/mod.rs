//! Lagged correlation sums for structured Gram matrices (shader `gram.wgsl`).
//!
//! Layer: kernels. May import std, wgpu, bytemuck and `super::context`;
//! nothing from the compute backends or above.
//!
//! For every cell and lag d in 0..=D: S_d[i][j] = sum over the cell's segments
//! of sum_{t=m}^{n-1} z_i(t) z_j(t-d). The shader sums f32 products per tile
//! and per block of time; the per-block partials come back and are added in
//! f64 here, so the f32 error stays that of one block (design: f32 kernels,
//! f64 final reductions).
//!
//! The data flow, one file each: [`plan`] cuts the segments into blocks and
//! the blocks into chunks whose data fits the buffers, and drives an
//! executor chunk by chunk, adding its block partials; [`dispatch`] is the
//! GPU executor, [`twin`] the CPU one (the shader's f32 tiles), and
//! [`reference`] the defining double sum in f64.

mod dispatch;
mod plan;
mod reference;
#[cfg(test)]
mod tests;
mod twin;

pub use dispatch::{lagged_correlations, lagged_correlations_with};
pub use reference::lagged_correlations_ref;
pub use twin::lagged_correlations_twin;

use super::context::GpuError;

/// Must match `TILE_FLOATS` in `gram.wgsl`.
const TILE_FLOATS: usize = 4096;

/// A stretch of the stacked signal: samples `offset .. offset + len` of the
/// data; sums run over t = `start` .. `len` (t relative to `offset`), so
/// `start >= max_lag` keeps every lagged sample inside the segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    pub offset: usize,
    pub len: usize,
    pub start: usize,
    pub cell: usize,
}

/// Blocking of the sums; exposed so tests can force tiny blocks and buffers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GramConfig {
    /// Samples per block (one f32 partial per block and coefficient).
    pub block_len: usize,
    /// Samples per shared-memory tile inside a block (clipped to fit).
    pub tile_len: usize,
    /// Cap on any one device buffer, bytes; bigger data streams in chunks.
    pub max_buffer_bytes: Option<u64>,
}

impl Default for GramConfig {
    fn default() -> Self {
        GramConfig {
            block_len: 512,
            tile_len: 128,
            max_buffer_bytes: None,
        }
    }
}

/// Memory and traffic of one GPU call, for benchmark reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GramStats {
    pub bytes_uploaded: u64,
    pub bytes_read_back: u64,
    /// Sum of the device buffers' sizes (all live at once).
    pub peak_device_bytes: u64,
    pub chunks: usize,
    pub blocks: usize,
}

/// Checks the segments against the data and the cells before anything is
/// sized from them.
fn validate(data: &[f32], channels: usize, segments: &[Segment], max_lag: usize, cells: usize) -> Result<(), GpuError> {
    if channels == 0 {
        return Err(GpuError::InvalidInput("zero channels".into()));
    }
    if !data.len().is_multiple_of(channels) {
        return Err(GpuError::InvalidInput(format!(
            "data length {} is not a multiple of {channels} channels",
            data.len()
        )));
    }
    let samples = data.len() / channels;
    for (k, s) in segments.iter().enumerate() {
        if s.cell >= cells {
            return Err(GpuError::InvalidInput(format!(
                "segment {k}: cell {} but only {cells} cells",
                s.cell
            )));
        }
        if s.start < max_lag || s.start > s.len {
            return Err(GpuError::InvalidInput(format!(
                "segment {k}: start {} must lie in max_lag {max_lag} ..= len {}",
                s.start, s.len
            )));
        }
        if s.offset.checked_add(s.len).is_none_or(|end| end > samples) {
            return Err(GpuError::InvalidInput(format!(
                "segment {k}: samples {} + {} beyond the data's {samples}",
                s.offset, s.len
            )));
        }
    }
    Ok(())
}

/// Where S_d[i][j] of `cell` lies in the sums, `pair` = i * channels + j.
fn out_index(channels: usize, max_lag: usize, cell: usize, d: usize, pair: usize) -> usize {
    (cell * (max_lag + 1) + d) * channels * channels + pair
}
