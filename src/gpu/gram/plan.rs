//! The Gram sums' plan: the segments' sums cut into blocks of time (one f32
//! partial per block and coefficient) and the blocks, sorted by start, into
//! chunks whose data window fits one buffer. [`GramPlan::run`] hands the
//! chunks one by one to an executor (the GPU in `dispatch`, the twin in
//! `twin`) and adds the partials it returns in f64, so that both stream
//! through exactly the same chunks.
//!
//! Layer: kernels (part of `gpu::gram`). Imports only its parent module and
//! `gpu::context`'s error type.

use super::{validate, GramConfig, GramStats, Segment, TILE_FLOATS};
use crate::gpu::context::GpuError;

/// One block of time: absolute first sample, length, cell.
#[derive(Debug, Clone, Copy)]
pub(super) struct Block {
    pub(super) start: usize,
    pub(super) len: usize,
    pub(super) cell: usize,
}

/// Consecutive blocks (sorted by start) whose data window `lo .. hi` fits a
/// buffer: blocks `first .. first + count`.
#[derive(Debug, Clone)]
pub(super) struct Chunk {
    pub(super) lo: usize,
    pub(super) hi: usize,
    pub(super) first: usize,
    pub(super) count: usize,
}

/// What an executor computes for one chunk.
pub(super) struct ChunkWork<'a> {
    /// Samples `lo .. hi` of the data, channel-interleaved.
    pub(super) data: &'a [f32],
    /// The shader's block table: per block, its first sample relative to
    /// `data` and its length.
    pub(super) table: Vec<[u32; 2]>,
}

/// Every decision of one call: tile length, blocks and chunks.
pub(super) struct GramPlan {
    pub(super) channels: usize,
    pub(super) max_lag: usize,
    pub(super) cells: usize,
    /// Samples per tile inside a block.
    pub(super) tile: usize,
    /// Partial sums per block, `(max_lag + 1) * channels^2`, laid out as one
    /// cell's sums.
    pub(super) per_block: usize,
    pub(super) blocks: Vec<Block>,
    pub(super) chunks: Vec<Chunk>,
}

impl GramPlan {
    /// Checks the input, then plans blocks of `cfg.block_len` and chunks
    /// within `budget` bytes per buffer.
    pub(super) fn new(
        data: &[f32],
        channels: usize,
        segments: &[Segment],
        max_lag: usize,
        cells: usize,
        cfg: &GramConfig,
        budget: u64,
    ) -> Result<GramPlan, GpuError> {
        validate(data, channels, segments, max_lag, cells)?;
        let per_block = (max_lag + 1) * channels * channels;
        let tile = effective_tile(cfg, channels, max_lag)?;
        let blocks = plan_blocks(segments, cfg.block_len);
        let chunks = plan_chunks(&blocks, channels, max_lag, per_block, budget)?;
        Ok(GramPlan {
            channels,
            max_lag,
            cells,
            tile,
            per_block,
            blocks,
            chunks,
        })
    }

    /// The plan's counts, before any device traffic.
    pub(super) fn stats(&self) -> GramStats {
        GramStats {
            chunks: self.chunks.len(),
            blocks: self.blocks.len(),
            ..GramStats::default()
        }
    }

    /// Zero sums, `[cell][d][i][j]`.
    pub(super) fn zeros(&self) -> Vec<f64> {
        vec![0.0f64; self.cells * self.per_block]
    }

    /// The most data floats of any chunk.
    pub(super) fn max_window_floats(&self) -> usize {
        self.chunks.iter().map(|c| c.hi - c.lo).max().unwrap_or(0) * self.channels
    }

    /// The most blocks of any chunk.
    pub(super) fn max_blocks(&self) -> usize {
        self.chunks.iter().map(|c| c.count).max().unwrap_or(0)
    }

    /// Hands every chunk of `data` to `exec`, which returns its blocks'
    /// partials (`per_block` f32 each, in block order), and adds them to
    /// their cells' sums in f64, in block order.
    pub(super) fn run(
        &self,
        data: &[f32],
        exec: &mut dyn FnMut(&ChunkWork) -> Result<Vec<f32>, GpuError>,
    ) -> Result<Vec<f64>, GpuError> {
        let c = self.channels;
        let per_block = self.per_block;
        let mut out = self.zeros();
        for chunk in &self.chunks {
            let blks = &self.blocks[chunk.first..chunk.first + chunk.count];
            let work = ChunkWork {
                data: &data[chunk.lo * c..chunk.hi * c],
                table: blks
                    .iter()
                    .map(|b| [(b.start - chunk.lo) as u32, b.len as u32])
                    .collect(),
            };
            let partials = exec(&work)?;
            for (b, part) in blks.iter().zip(partials.chunks_exact(per_block)) {
                let dst = &mut out[b.cell * per_block..(b.cell + 1) * per_block];
                for (o, v) in dst.iter_mut().zip(part) {
                    *o += *v as f64;
                }
            }
        }
        Ok(out)
    }
}

/// Tile length the shader will use: whole tiles plus their lag history
/// must fit its shared array.
fn effective_tile(cfg: &GramConfig, channels: usize, max_lag: usize) -> Result<usize, GpuError> {
    let rows = TILE_FLOATS / channels;
    if rows <= max_lag {
        return Err(GpuError::TooLarge(format!(
            "{channels} channels x max lag {max_lag} exceed the shader's {TILE_FLOATS}-float tile"
        )));
    }
    Ok(cfg.tile_len.clamp(1, rows - max_lag))
}

/// Every segment's summed stretch cut into blocks of `block_len` samples
/// (the last one of a segment shorter), sorted by first sample.
pub(super) fn plan_blocks(segments: &[Segment], block_len: usize) -> Vec<Block> {
    let step = block_len.max(1);
    let mut blocks = Vec::new();
    for s in segments {
        let mut t = s.start;
        while t < s.len {
            let len = step.min(s.len - t);
            blocks.push(Block {
                start: s.offset + t,
                len,
                cell: s.cell,
            });
            t += len;
        }
    }
    blocks.sort_by_key(|b| b.start);
    blocks
}

/// Consecutive blocks grouped while their data window (with `max_lag`
/// samples of history in front) and their partials fit `budget` bytes each.
pub(super) fn plan_chunks(
    blocks: &[Block],
    channels: usize,
    max_lag: usize,
    per_block: usize,
    budget: u64,
) -> Result<Vec<Chunk>, GpuError> {
    let max_window = (budget / (4 * channels as u64)) as usize;
    let max_blocks = ((budget / (4 * per_block as u64)) as usize).min((budget / 8) as usize);
    if max_blocks == 0 {
        return Err(GpuError::TooLarge(format!(
            "{per_block} partial sums per block exceed the {budget}-byte buffer budget"
        )));
    }
    let mut chunks: Vec<Chunk> = Vec::new();
    for (k, b) in blocks.iter().enumerate() {
        let lo = b.start - max_lag;
        let hi = b.start + b.len;
        if hi - lo > max_window {
            return Err(GpuError::TooLarge(format!(
                "a block of {} samples plus lag {max_lag} exceeds the {budget}-byte buffer budget",
                b.len
            )));
        }
        if let Some(c) = chunks.last_mut() {
            let new_hi = c.hi.max(hi);
            if c.count < max_blocks && new_hi - c.lo <= max_window {
                c.hi = new_hi;
                c.count += 1;
                continue;
            }
        }
        chunks.push(Chunk {
            lo,
            hi,
            first: k,
            count: 1,
        });
    }
    Ok(chunks)
}
