//! The filter batch's plan: everything that decides what each batch, job and
//! shader invocation does. Models are grouped (by direction, within the loop
//! budget and one coefficient buffer together), each group gets a chunk
//! length and a window; runs go through in windows, one batch per round, and
//! [`run_plan`] hands every batch to an executor (the GPU in `dispatch`, the
//! twin in `twin`), so that both run exactly the same plan.
//!
//! Layer: kernels (part of `gpu::filter`). Imports only its parent module
//! and `gpu::context`'s error type.

use super::{validate, FilterConfig, FilterStats, PackedFilter, Reach, RunInput, LOOP_BUDGET, MAX_GROUPS, WG};
use crate::gpu::context::GpuError;

/// One model as the shader reads it: sizes and where its coefficients lie
/// in the group's coefficient buffer (`Model` in `filter.wgsl`).
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(super) struct ModelDesc {
    pub(super) ny: u32,
    pub(super) nu: u32,
    pub(super) na: u32,
    pub(super) nb: u32,
    pub(super) b_first_lag: i32,
    /// A_k[o][p] at `a_off + ((k - 1) * ny + o) * ny + p`.
    pub(super) a_off: u32,
    /// B_j[o][i] at `b_off + (j * ny + o) * nu + i`.
    pub(super) b_off: u32,
    /// Free response h_s(tau)[o] at `h_off + (s * chunk_len + tau) * ny + o`.
    pub(super) h_off: u32,
    /// Chunk transition M[s'][s] at `m_off + s * ny * na + s'`.
    pub(super) m_off: u32,
}

/// One model on one window of one run (`Job` in `filter.wgsl`).
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub(super) struct JobDesc {
    /// Index into the batch's models.
    pub(super) model: u32,
    /// Where the input of filter time `in_lo` (relative to the window's
    /// start) lies in the batch's input.
    pub(super) in_off: u32,
    /// Input outside `in_lo .. in_hi` (window-relative) is zero.
    pub(super) in_lo: i32,
    pub(super) in_hi: i32,
    /// Samples of the window.
    pub(super) len: u32,
    /// Where the window's output starts in the batch's output.
    pub(super) out_off: u32,
    /// Where the job's chunk states start (ny * na floats per chunk; the
    /// host writes chunk 0's, the carried state of the previous window).
    pub(super) state_off: u32,
    pub(super) nchunks: u32,
}

/// The largest loop trip counts over a group of models, and from them upper
/// bounds on the loop passes of one invocation of each entry point of
/// `filter.wgsl`, counted as lavapipe counts them (see [`super::twin::counted`]). lavapipe
/// runs invocations in SIMD groups whose loops go on while any lane needs
/// them, and a group's lanes may hold different models, so each loop is
/// bounded by the largest trip count of any model in the group.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct LoopDims {
    pub(super) ny: u64,
    pub(super) nu: u64,
    pub(super) na: u64,
    pub(super) nb: u64,
    /// ny * na.
    pub(super) ns: u64,
}

/// Passes of a loop of `n` iterations whose body costs `body` passes and has
/// `inner` loops written in it: n + 1 passes of its own (the last finds the
/// condition false) and one more for each inner loop in that last pass.
fn loop_cost(n: u64, body: u64, inner: u64) -> u64 {
    n * body + n + 1 + inner
}

impl LoopDims {
    fn of(m: &PackedFilter) -> LoopDims {
        LoopDims {
            ny: m.ny as u64,
            nu: m.nu as u64,
            na: m.na as u64,
            nb: m.nb() as u64,
            ns: (m.ny * m.na) as u64,
        }
    }

    fn max(self, o: LoopDims) -> LoopDims {
        LoopDims {
            ny: self.ny.max(o.ny),
            nu: self.nu.max(o.nu),
            na: self.na.max(o.na),
            nb: self.nb.max(o.nb),
            ns: self.ns.max(o.ns),
        }
    }

    /// `inputs`: o { j { if { i } } } (a false `if` still costs its loop one pass).
    fn inputs(&self) -> u64 {
        loop_cost(self.ny, loop_cost(self.nb, self.nu + 1, 1), 2)
    }

    /// One output sample of `zero_state`: o { k { q } }.
    fn zero_state_sample(&self) -> u64 {
        loop_cost(self.ny, loop_cost(self.na, self.ny + 1, 1), 2)
    }

    /// `zero_state` over a chunk of `len` samples: t { o { k { q } } }.
    pub(super) fn zero_state(&self, len: u64) -> u64 {
        loop_cost(len, self.zero_state_sample(), 3)
    }

    /// One chunk step of `carry`: s2 { s }.
    fn carry_step(&self) -> u64 {
        loop_cost(self.ns.div_ceil(WG), self.ns + 1, 1)
    }

    /// `carry` over a window of `chunks` chunks: q { s2 { s } }.
    fn carry(&self, chunks: u64) -> u64 {
        loop_cost(chunks.saturating_sub(1), self.carry_step(), 2)
    }

    /// `correct`: o { s }.
    fn correct(&self) -> u64 {
        loop_cost(self.ny, self.ns + 1, 1)
    }

    /// The chunk length for a wish of `wanted` samples: at least na (the
    /// carry reads a chunk's last na outputs), at most what keeps
    /// `zero_state` within the budget; `None` when these cross or another
    /// per-sample pass is over the budget.
    pub(super) fn chunk_len(&self, wanted: usize) -> Option<usize> {
        let fit = (LOOP_BUDGET - 4) / (self.zero_state_sample() + 1);
        let len = (wanted as u64).min(fit).max(self.na).max(1);
        let ok = self.zero_state(len) <= LOOP_BUDGET && self.inputs() <= LOOP_BUDGET && self.correct() <= LOOP_BUDGET;
        ok.then_some(len as usize)
    }

    /// Most chunks per window that keep `carry` within the budget.
    fn window_chunks(&self) -> u64 {
        (LOOP_BUDGET - 3) / (self.carry_step() + 1) + 1
    }

    /// The largest of the four bounds for windows of `chunks` chunks of `len`.
    fn worst(&self, len: u64, chunks: u64) -> u64 {
        self.inputs()
            .max(self.zero_state(len))
            .max(self.carry(chunks))
            .max(self.correct())
    }

    fn refusal(&self) -> OverLoopBudget {
        OverLoopBudget {
            ny: self.ny,
            nu: self.nu,
            na: self.na,
            nb: self.nb,
            passes: self.zero_state(self.na.max(1)).max(self.inputs()).max(self.correct()),
        }
    }
}

/// A model (or group of models) whose shader loops would pass the budget.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "ny {ny}, nu {nu}, na {na}, nb {nb} need {passes} loop passes in one shader invocation, over the budget of {}",
    LOOP_BUDGET
)]
pub struct OverLoopBudget {
    pub ny: u64,
    pub nu: u64,
    pub na: u64,
    pub nb: u64,
    /// Loop passes of the costliest entry point for one chunk of na samples.
    pub passes: u64,
}

/// Whether the filter shader can run `model` within its loop budget (the
/// per-invocation limit of software adapters, see [`LOOP_BUDGET`]); `Err`
/// says why not. Models are grouped so that each group fits, so a batch of
/// admitted models always runs.
pub fn fits_loop_budget(model: &PackedFilter) -> Result<(), OverLoopBudget> {
    let dims = LoopDims::of(model);
    match dims.chunk_len(1) {
        Some(_) => Ok(()),
        None => Err(dims.refusal()),
    }
}

/// Models of one direction whose coefficients and free responses share one
/// buffer, and whose loops fit the budget together.
pub(super) struct Group {
    /// Indices into the caller's models.
    pub(super) members: Vec<usize>,
    /// The members as the shader reads them, offsets into `coef`.
    descs: Vec<ModelDesc>,
    /// Every member's A, B, free responses and chunk transition.
    coef: Vec<f32>,
    /// Whether the members filter time-reversed input.
    reverse: bool,
    /// The farthest any member's input taps reach.
    reach: Reach,
    /// The members' loop trip counts, largest of each.
    dims: LoopDims,
    /// Samples per chunk, the same for every member.
    pub(super) chunk_len: usize,
    /// Samples of a run one batch filters at most, whole chunks.
    window: usize,
}

impl Group {
    /// Output channels of all members together.
    fn ny_sum(&self) -> usize {
        self.descs.iter().map(|d| d.ny as usize).sum()
    }

    /// State floats of one chunk of all members together.
    fn ns_sum(&self) -> usize {
        self.descs.iter().map(|d| (d.ny * d.na) as usize).sum()
    }
}

/// What one batch hands to an executor (GPU or twin).
pub(super) struct Batch<'a> {
    /// Index of the group, so that an executor uploads `descs` and `coef`
    /// once per group.
    pub(super) group: usize,
    pub(super) descs: &'a [ModelDesc],
    pub(super) coef: &'a [f32],
    pub(super) jobs: Vec<JobDesc>,
    /// (job, chunk within the job), one entry per chunk of every job.
    pub(super) chunks: Vec<[u32; 2]>,
    /// The jobs' input windows, in filter time.
    pub(super) input: Vec<f32>,
    /// Every job's chunk states, the first chunk's set by the host.
    pub(super) states: Vec<f32>,
    /// Floats of output the batch writes.
    pub(super) out_floats: usize,
    pub(super) chunk_len: usize,
}

/// A model's responses to its unit initial states over one chunk, computed
/// in f64 on the host and stored in f32 for the shader.
pub(super) struct FreeResponses {
    /// h_s(tau) for tau < chunk_len, stored `[s][tau][o]`.
    pub(super) h: Vec<f32>,
    /// The chunk transition M (the state at the chunk's end from the state
    /// at its start), stored column by column (`[s][s']`) so that the carry
    /// pass reads it coalesced.
    pub(super) transition: Vec<f32>,
}

/// The free responses of `m` over chunks of `chunk_len` samples.
pub(super) fn free_responses(m: &PackedFilter, chunk_len: usize) -> FreeResponses {
    let (ny, na) = (m.ny, m.na);
    let ns = ny * na;
    let mut h = vec![0.0f32; ns * chunk_len * ny];
    let mut mm = vec![0.0f32; ns * ns];
    let mut hist = vec![0.0f64; (na + chunk_len) * ny];
    for s in 0..ns {
        hist.iter_mut().for_each(|v| *v = 0.0);
        let (l0, o0) = (s / ny, s % ny);
        hist[(na - 1 - l0) * ny + o0] = 1.0;
        for t in 0..chunk_len {
            for o in 0..ny {
                let mut y = 0.0;
                for k in 1..=na {
                    for p in 0..ny {
                        y -= m.a[((k - 1) * ny + o) * ny + p] as f64 * hist[(t + na - k) * ny + p];
                    }
                }
                hist[(t + na) * ny + o] = y;
                h[(s * chunk_len + t) * ny + o] = y as f32;
            }
        }
        for s2 in 0..ns {
            let (l, o) = (s2 / ny, s2 % ny);
            mm[s * ns + s2] = hist[(chunk_len - 1 - l + na) * ny + o] as f32;
        }
    }
    FreeResponses { h, transition: mm }
}

/// Floats of a model's coefficients and free responses for chunks of `len`.
fn coef_floats(m: &PackedFilter, len: usize) -> usize {
    let ns = m.ny * m.na;
    m.a.len() + m.b.len() + ns * len * m.ny + ns * ns
}

/// Groups the models: by direction, then in order while the members' loops
/// fit the budget together and their coefficients fit one buffer.
pub(super) fn plan_groups(
    models: &[PackedFilter],
    nu: usize,
    cfg: &FilterConfig,
    budget: u64,
) -> Result<Vec<Group>, GpuError> {
    let floats = (budget / 4) as usize;
    let mut groups = Vec::new();
    for reverse in [false, true] {
        let mut members: Vec<usize> = Vec::new();
        let mut dims = LoopDims::default();
        for (k, m) in models.iter().enumerate().filter(|(_, m)| m.reverse == reverse) {
            let own = LoopDims::of(m);
            let Some(len) = own.chunk_len(cfg.chunk_len) else {
                return Err(GpuError::TooLarge(format!("model {k}: {}", own.refusal())));
            };
            if coef_floats(m, len) > floats {
                return Err(GpuError::TooLarge(format!(
                    "model {k}: {} coefficients and free responses exceed the buffer budget",
                    coef_floats(m, len)
                )));
            }
            let joint = dims.max(own);
            let fits = joint.chunk_len(cfg.chunk_len).is_some_and(|len| {
                let size: usize = members.iter().chain([&k]).map(|&i| coef_floats(&models[i], len)).sum();
                size <= floats && members.len() < MAX_GROUPS as usize
            });
            if !members.is_empty() && !fits {
                groups.push(build_group(
                    models,
                    std::mem::take(&mut members),
                    dims,
                    reverse,
                    nu,
                    cfg,
                    budget,
                )?);
                dims = LoopDims::default();
            }
            dims = dims.max(own);
            members.push(k);
        }
        if !members.is_empty() {
            groups.push(build_group(models, members, dims, reverse, nu, cfg, budget)?);
        }
    }
    Ok(groups)
}

/// A group's coefficient buffer, chunk length and window.
fn build_group(
    models: &[PackedFilter],
    members: Vec<usize>,
    dims: LoopDims,
    reverse: bool,
    nu: usize,
    cfg: &FilterConfig,
    budget: u64,
) -> Result<Group, GpuError> {
    let floats = (budget / 4) as usize;
    let chunk_len = dims
        .chunk_len(cfg.chunk_len)
        .ok_or_else(|| GpuError::TooLarge(format!("models {members:?} together: {}", dims.refusal())))?;
    let mut g = Group {
        members,
        descs: Vec::new(),
        coef: Vec::new(),
        reverse,
        reach: Reach::default(),
        dims,
        chunk_len,
        window: 0,
    };
    for &k in &g.members {
        let m = &models[k];
        let free = free_responses(m, chunk_len);
        let off = g.coef.len();
        g.descs.push(ModelDesc {
            ny: m.ny as u32,
            nu: m.nu as u32,
            na: m.na as u32,
            nb: m.nb() as u32,
            b_first_lag: m.b_first_lag,
            a_off: off as u32,
            b_off: (off + m.a.len()) as u32,
            h_off: (off + m.a.len() + m.b.len()) as u32,
            m_off: (off + m.a.len() + m.b.len() + free.h.len()) as u32,
        });
        g.coef.extend_from_slice(&m.a);
        g.coef.extend_from_slice(&m.b);
        g.coef.extend_from_slice(&free.h);
        g.coef.extend_from_slice(&free.transition);
        g.reach = g.reach.max(m.reach());
    }
    let ny_sum = g.ny_sum();
    let ns_sum = g.ns_sum();
    let members = g.members.len();
    // Largest whole number of chunks per window that fits every buffer, the
    // carry pass's loop budget and one invocation per sample slot.
    let mut chunks = (floats / ny_sum) / chunk_len;
    chunks = chunks.min((floats / nu).saturating_sub(g.reach.back + g.reach.ahead) / chunk_len);
    if let Some(fit) = floats.checked_div(ns_sum) {
        chunks = chunks.min(fit);
    }
    chunks = chunks.min((budget / 8) as usize / members);
    chunks = chunks.min(dims.window_chunks() as usize);
    chunks = chunks.min((MAX_GROUPS * WG) as usize / chunk_len / members);
    if let Some(w) = cfg.window_len {
        chunks = chunks.min((w / chunk_len).max(1));
    }
    if chunks == 0 {
        return Err(GpuError::TooLarge(format!(
            "one chunk of {chunk_len} samples for {members} models exceeds the {budget}-byte buffer budget \
             or the {}-invocation dispatch",
            MAX_GROUPS * WG
        )));
    }
    g.window = chunks * chunk_len;
    Ok(g)
}

/// One run's share of a batch: the window it filters and the input that
/// window reads.
struct RunWindow {
    /// Index into the caller's runs.
    run: usize,
    /// First filter-time sample of the window.
    start: usize,
    /// One past its last sample.
    end: usize,
    /// First input sample read: `start` less the group's reach back,
    /// clipped to the run.
    input_lo: usize,
    /// One past the last input sample read: `end` plus the reach ahead,
    /// clipped to the run.
    input_hi: usize,
    /// Chunks of the window (the last one may be short).
    chunks: usize,
}

/// The sizes of a batch's tables.
#[derive(Debug, Clone, Copy, Default)]
struct BatchSize {
    /// Input floats.
    input: usize,
    /// Output floats.
    output: usize,
    /// State floats.
    states: usize,
    /// Entries of the chunk table (two u32 each).
    chunks: usize,
}

/// Where a run stands between batches of one group.
#[derive(Debug, Clone, Default)]
struct RunProgress {
    /// First sample of the next window.
    next: usize,
    /// The state each member carries into that window (its last na
    /// outputs), empty before the first window.
    carried: Vec<Vec<f32>>,
}

/// Runs the plan: groups, then batches of at most one window per run, each
/// handed to `exec`, which returns the batch's output (filter time).
pub(super) fn run_plan(
    models: &[PackedFilter],
    runs: &[RunInput],
    cfg: &FilterConfig,
    budget: u64,
    exec: &mut dyn FnMut(&Batch) -> Result<Vec<f32>, GpuError>,
) -> Result<(Vec<Vec<f32>>, FilterStats), GpuError> {
    let mut stats = FilterStats::default();
    let nu = validate(models, runs)?;
    let nruns = runs.len();
    let mut out: Vec<Vec<f32>> = (0..models.len() * nruns)
        .map(|i| vec![0.0; runs[i % nruns].len * models[i / nruns].ny])
        .collect();
    if models.is_empty() {
        return Ok((out, stats));
    }
    let floats = (budget / 4) as usize;
    for (gi, g) in plan_groups(models, nu, cfg, budget)?.iter().enumerate() {
        stats.loop_passes = stats
            .loop_passes
            .max(g.dims.worst(g.chunk_len as u64, (g.window / g.chunk_len) as u64));
        let mut progress = vec![RunProgress::default(); nruns];
        loop {
            let (windows, size) = next_windows(g, runs, nu, &progress, floats);
            if windows.is_empty() {
                break;
            }
            let batch = assemble_batch(gi, g, runs, nu, &windows, size, &progress);
            let y = exec(&batch)?;
            stats.batches += 1;
            stats.chunks += batch.chunks.len();
            scatter(g, runs, &windows, &batch, &y, &mut out, &mut progress)?;
        }
    }
    Ok((out, stats))
}

/// The next window of every unfinished run, in run order, while the batch
/// fits `floats` per buffer, one invocation per sample slot and one
/// workgroup per job; at least one window while any run is unfinished.
fn next_windows(
    g: &Group,
    runs: &[RunInput],
    nu: usize,
    progress: &[RunProgress],
    floats: usize,
) -> (Vec<RunWindow>, BatchSize) {
    let (ny_sum, ns_sum, members) = (g.ny_sum(), g.ns_sum(), g.members.len());
    let mut windows: Vec<RunWindow> = Vec::new();
    let mut size = BatchSize::default();
    for (r, run) in runs.iter().enumerate() {
        let start = progress[r].next;
        if start >= run.len {
            continue;
        }
        let end = (start + g.window).min(run.len);
        let w = RunWindow {
            run: r,
            start,
            end,
            input_lo: start.saturating_sub(g.reach.back),
            input_hi: (end + g.reach.ahead).min(run.len),
            chunks: (end - start).div_ceil(g.chunk_len),
        };
        let need = BatchSize {
            input: size.input + (w.input_hi - w.input_lo) * nu,
            output: size.output + (end - start) * ny_sum,
            states: size.states + w.chunks * ns_sum,
            chunks: size.chunks + w.chunks * members,
        };
        let jobs = (windows.len() + 1) * members;
        let fits = need.input <= floats
            && need.output <= floats
            && need.states <= floats
            && need.chunks * 2 <= floats
            && jobs * 8 <= floats
            && need.chunks * g.chunk_len <= (MAX_GROUPS * WG) as usize
            && jobs <= MAX_GROUPS as usize;
        if !windows.is_empty() && !fits {
            break;
        }
        size = need;
        windows.push(w);
    }
    (windows, size)
}

/// The batch for `windows`: their input in filter time, one job per member
/// and window, the chunk table and the carried states.
fn assemble_batch<'g>(
    group: usize,
    g: &'g Group,
    runs: &[RunInput],
    nu: usize,
    windows: &[RunWindow],
    size: BatchSize,
    progress: &[RunProgress],
) -> Batch<'g> {
    let mut batch = Batch {
        group,
        descs: &g.descs,
        coef: &g.coef,
        jobs: Vec::new(),
        chunks: Vec::with_capacity(size.chunks),
        input: Vec::with_capacity(size.input),
        states: vec![0.0; size.states],
        out_floats: size.output,
        chunk_len: g.chunk_len,
    };
    let mut out_off = 0;
    let mut state_off = 0;
    for w in windows {
        let run = &runs[w.run];
        let in_off = batch.input.len();
        if g.reverse {
            for t in w.input_lo..w.input_hi {
                let p = run.len - 1 - t;
                batch.input.extend_from_slice(&run.data[p * nu..(p + 1) * nu]);
            }
        } else {
            batch
                .input
                .extend_from_slice(&run.data[w.input_lo * nu..w.input_hi * nu]);
        }
        for (mi, d) in g.descs.iter().enumerate() {
            let ns = (d.ny * d.na) as usize;
            if let Some(x) = progress[w.run].carried.get(mi) {
                batch.states[state_off..state_off + ns].copy_from_slice(x);
            }
            for q in 0..w.chunks {
                batch.chunks.push([batch.jobs.len() as u32, q as u32]);
            }
            batch.jobs.push(JobDesc {
                model: mi as u32,
                in_off: in_off as u32,
                in_lo: -((w.start - w.input_lo) as i32),
                in_hi: (w.input_hi - w.start) as i32,
                len: (w.end - w.start) as u32,
                out_off: out_off as u32,
                state_off: state_off as u32,
                nchunks: w.chunks as u32,
            });
            out_off += (w.end - w.start) * d.ny as usize;
            state_off += w.chunks * ns;
        }
    }
    batch
}

/// Copies a batch's output `y` into the callers' series (back in physical
/// time) and keeps each member's last na outputs as the state it carries
/// into the run's next window.
fn scatter(
    g: &Group,
    runs: &[RunInput],
    windows: &[RunWindow],
    batch: &Batch,
    y: &[f32],
    out: &mut [Vec<f32>],
    progress: &mut [RunProgress],
) -> Result<(), GpuError> {
    let nruns = runs.len();
    let mut jobs = batch.jobs.iter();
    for w in windows {
        let len = runs[w.run].len;
        let mut next = Vec::with_capacity(g.members.len());
        for (mi, &k) in g.members.iter().enumerate() {
            let job = jobs.next().ok_or_else(|| GpuError::Device("job table".into()))?;
            let ny = g.descs[mi].ny as usize;
            let win = &y[job.out_off as usize..job.out_off as usize + (w.end - w.start) * ny];
            let dst = &mut out[k * nruns + w.run];
            for (tau, v) in win.chunks_exact(ny).enumerate() {
                let t = if g.reverse {
                    len - 1 - (w.start + tau)
                } else {
                    w.start + tau
                };
                dst[t * ny..(t + 1) * ny].copy_from_slice(v);
            }
            if w.end < len {
                let na = g.descs[mi].na as usize;
                let mut x = vec![0.0f32; na * ny];
                for l in 0..na {
                    let tau = w.end - w.start - 1 - l;
                    x[l * ny..(l + 1) * ny].copy_from_slice(&win[tau * ny..(tau + 1) * ny]);
                }
                next.push(x);
            }
        }
        progress[w.run] = RunProgress {
            next: w.end,
            carried: next,
        };
    }
    Ok(())
}
