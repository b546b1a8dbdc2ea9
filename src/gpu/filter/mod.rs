//! Filter bank (shader `filter.wgsl`): K MIMO ARX/FIR models on R runs at once.
//!
//! Layer: kernels. May import std, wgpu, bytemuck and `super::context`;
//! nothing from the compute backends or above.
//!
//! Parallel across models, runs and chunks of time; the AR recursion is made
//! parallel in time by filtering chunks from zero state and then carrying the
//! true state across chunk boundaries (see the shader's header). Long runs are
//! cut into windows that fit the device's buffers; the state at a window's
//! end comes back to the host and seeds the next window.
//!
//! Chunks and windows are also sized to the shader's loop budget: lavapipe
//! silently ends the loops of an invocation after 65535 passes, and before
//! this budget the zero-state pass of a 3 x 3 ARX(10, 10) ran a whole
//! 256-sample chunk (about 80,000 passes) in one invocation, so every chunk
//! stopped near sample 206 and the rest of the record came out wrong (issue
//! 16). [`plan::LoopDims`] counts the passes as lavapipe does; the twin runs
//! every invocation under the same limiter, so it fails as the shader would.
//!
//! The data flow, one file each: [`plan`] decides what every batch, job and
//! invocation does (groups of models, chunk lengths, windows) and drives an
//! executor batch by batch; [`dispatch`] is the GPU executor (buffers,
//! bind groups, submit, readback); [`twin`] the CPU one, following the
//! shader's f32 arithmetic under lavapipe's loop limiter; [`reference`] is
//! the defining recurrence in f64, which neither executor shares code with.

mod dispatch;
mod plan;
mod reference;
#[cfg(test)]
mod tests;
mod twin;

pub use dispatch::{run_filters, run_filters_with};
pub use plan::{fits_loop_budget, OverLoopBudget};
pub use reference::filter_ref;
pub use twin::run_filters_twin;

use super::context::GpuError;

/// Must match `WG` in `filter.wgsl`.
const WG: u64 = 64;
/// Workgroups per dispatch the plan uses at most: WebGPU's guaranteed
/// `max_compute_workgroups_per_dimension`, the same on every adapter, so
/// that every adapter and the twin get one plan and the same bytes.
const MAX_GROUPS: u64 = 65535;
/// lavapipe's loop limiter (gallivm's `LP_MAX_TGSI_LOOP_ITERATIONS` in Mesa):
/// one counter per shader invocation, shared by all its loops, decremented
/// at the end of every pass through any loop; at zero every loop is left at
/// the end of its current pass. Nothing reports it: the invocation just
/// stops computing.
const LAVAPIPE_LOOP_LIMIT: u64 = 65535;
/// Loop passes the plan allows one invocation: half of lavapipe's limit, a
/// margin for Mesa versions that lower loops into more passes than the
/// count in [`twin::counted`] (measured on Mesa 22.3).
const LOOP_BUDGET: u64 = LAVAPIPE_LOOP_LIMIT / 2;
/// Bound on |b_first_lag|, far beyond any model, so that the shader's i32
/// time arithmetic cannot overflow.
const MAX_LAG: u32 = 1 << 24;

/// A [`crate::kernel::Poly`] packed for the shader (f32, row-major), in the MATLAB ARX convention:
/// y(t) = -sum_{k=1}^{na} A_k y(t-k) + sum_j B_j u(t - b_first_lag - j),
/// zero initial state, u = 0 outside the run. `na = 0` is a FIR filter.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedFilter {
    pub ny: usize,
    pub nu: usize,
    /// A_k row-major ny x ny for k = 1..=na.
    pub a: Vec<f32>,
    pub na: usize,
    /// B_j row-major ny x nu for j = 0..nb (nb = b.len() / (ny * nu)).
    pub b: Vec<f32>,
    /// Lag of B_0: 1 means u(t-1); negative for FIR look-ahead (-lead).
    pub b_first_lag: i32,
    /// Apply on the time-reversed input and reverse the output back.
    pub reverse: bool,
}

impl PackedFilter {
    fn nb(&self) -> usize {
        self.b.len() / (self.ny * self.nu).max(1)
    }

    /// The input samples one output sample reads around its own time.
    fn reach(&self) -> Reach {
        if self.nb() == 0 {
            return Reach::default();
        }
        let last = self.b_first_lag as i64 + self.nb() as i64 - 1;
        Reach {
            back: last.max(0) as usize,
            ahead: (-(self.b_first_lag as i64)).max(0) as usize,
        }
    }
}

/// How far a model's input taps reach from the current sample, in filter
/// time (after any reversal).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Reach {
    /// Samples before the current one.
    back: usize,
    /// Samples after it (look-ahead taps, negative `b_first_lag`).
    ahead: usize,
}

impl Reach {
    /// The reach of a group: the farthest of either.
    fn max(self, o: Reach) -> Reach {
        Reach {
            back: self.back.max(o.back),
            ahead: self.ahead.max(o.ahead),
        }
    }
}

/// One run's input: `len` samples of nu channels, time-major.
#[derive(Debug, Clone, Copy)]
pub struct RunInput<'a> {
    pub data: &'a [f32],
    pub len: usize,
}

/// Chunking; exposed so tests can force tiny chunks, windows and buffers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FilterConfig {
    /// Samples per chunk of the parallel-in-time recursion (raised to the
    /// largest na of a group of models, lowered to the loop budget).
    pub chunk_len: usize,
    /// Cap on the window a run is cut into per batch (rounded to chunks).
    pub window_len: Option<usize>,
    /// Cap on any one device buffer, bytes.
    pub max_buffer_bytes: Option<u64>,
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            chunk_len: 256,
            window_len: None,
            max_buffer_bytes: None,
        }
    }
}

/// Memory and traffic of one call, for benchmark reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FilterStats {
    pub bytes_uploaded: u64,
    pub bytes_read_back: u64,
    pub peak_device_bytes: u64,
    /// Batches, each one dispatch of the four passes of `filter.wgsl`.
    pub batches: usize,
    pub chunks: usize,
    /// The plan's bound on the loop passes of any one shader invocation
    /// (never over the loop budget, half of lavapipe's limit).
    pub loop_passes: u64,
}

/// Checks the models against each other and the runs against the models'
/// inputs before anything is sized from them; returns nu (0 for no models).
fn validate(models: &[PackedFilter], runs: &[RunInput]) -> Result<usize, GpuError> {
    let Some(first) = models.first() else {
        return Ok(0);
    };
    let nu = first.nu;
    for (k, m) in models.iter().enumerate() {
        let bad = |what: String| Err(GpuError::InvalidInput(format!("model {k}: {what}")));
        if m.ny == 0 || m.nu == 0 {
            return bad(format!("ny {} and nu {} must be positive", m.ny, m.nu));
        }
        if m.nu != nu {
            return bad(format!("nu {} differs from model 0's {nu}", m.nu));
        }
        if m.a.len() != m.na * m.ny * m.ny {
            return bad(format!(
                "a has {} values, na * ny * ny = {}",
                m.a.len(),
                m.na * m.ny * m.ny
            ));
        }
        if m.b.len() % (m.ny * m.nu) != 0 {
            return bad(format!("b has {} values, not a multiple of ny * nu", m.b.len()));
        }
        if m.b_first_lag.unsigned_abs() > MAX_LAG {
            return bad(format!("b_first_lag {} beyond +-{MAX_LAG}", m.b_first_lag));
        }
        if m.a.iter().chain(&m.b).any(|v| !v.is_finite()) {
            return bad("non-finite coefficient".into());
        }
    }
    for (r, run) in runs.iter().enumerate() {
        if run.len.checked_mul(nu) != Some(run.data.len()) {
            return Err(GpuError::InvalidInput(format!(
                "run {r}: {} values for {} samples of {nu} channels",
                run.data.len(),
                run.len
            )));
        }
    }
    Ok(nu)
}
