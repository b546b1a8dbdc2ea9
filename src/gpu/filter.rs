//! Filter bank (shader `filter.wgsl`): K MIMO ARX/FIR models on R runs at once.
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
//! 16). [`LoopDims`] counts the passes as lavapipe does; the twin runs every
//! invocation under the same limiter, so it fails as the shader would.

use super::context::{GpuContext, GpuError};

const SHADER: &str = include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/filter.wgsl"));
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
/// count in [`counted`] (measured on Mesa 22.3).
const LOOP_BUDGET: u64 = LAVAPIPE_LOOP_LIMIT / 2;
/// Bound on |b_first_lag|, far beyond any model, so that the shader's i32
/// time arithmetic cannot overflow.
const MAX_LAG: u32 = 1 << 24;

/// A MIMO model in the MATLAB ARX convention:
/// y(t) = -sum_{k=1}^{na} A_k y(t-k) + sum_j B_j u(t - b_first_lag - j),
/// zero initial state, u = 0 outside the run. `na = 0` is a FIR filter.
#[derive(Debug, Clone, PartialEq)]
pub struct FilterModel {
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

impl FilterModel {
    fn nb(&self) -> usize {
        self.b.len() / (self.ny * self.nu).max(1)
    }

    /// Filter-time input samples needed before (`back`) and after (`ahead`)
    /// the current one.
    fn reach(&self) -> (usize, usize) {
        if self.nb() == 0 {
            return (0, 0);
        }
        let last = self.b_first_lag as i64 + self.nb() as i64 - 1;
        (last.max(0) as usize, (-(self.b_first_lag as i64)).max(0) as usize)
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

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    jobs: u32,
    chunks: u32,
    chunk_len: u32,
    pad: u32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ModelDesc {
    ny: u32,
    nu: u32,
    na: u32,
    nb: u32,
    b_first_lag: i32,
    a_off: u32,
    b_off: u32,
    h_off: u32,
    m_off: u32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct JobDesc {
    model: u32,
    in_off: u32,
    in_lo: i32,
    in_hi: i32,
    len: u32,
    out_off: u32,
    state_off: u32,
    nchunks: u32,
}

/// The largest loop trip counts over a group of models, and from them upper
/// bounds on the loop passes of one invocation of each entry point of
/// `filter.wgsl`, counted as lavapipe counts them (see [`counted`]). lavapipe
/// runs invocations in SIMD groups whose loops go on while any lane needs
/// them, and a group's lanes may hold different models, so each loop is
/// bounded by the largest trip count of any model in the group.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct LoopDims {
    ny: u64,
    nu: u64,
    na: u64,
    nb: u64,
    /// ny * na.
    ns: u64,
}

/// Passes of a loop of `n` iterations whose body costs `body` passes and has
/// `inner` loops written in it: n + 1 passes of its own (the last finds the
/// condition false) and one more for each inner loop in that last pass.
fn loop_cost(n: u64, body: u64, inner: u64) -> u64 {
    n * body + n + 1 + inner
}

impl LoopDims {
    fn of(m: &FilterModel) -> LoopDims {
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
    fn zero_state(&self, len: u64) -> u64 {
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
    fn chunk_len(&self, wanted: usize) -> Option<usize> {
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

    fn refusal(&self) -> String {
        let passes = self.zero_state(self.na.max(1)).max(self.inputs()).max(self.correct());
        format!(
            "ny {}, nu {}, na {}, nb {} need {passes} loop passes in one shader invocation, over the budget of {LOOP_BUDGET}",
            self.ny, self.nu, self.na, self.nb
        )
    }
}

/// Whether the filter shader can run `model` within its loop budget (the
/// per-invocation limit of software adapters, see [`LOOP_BUDGET`]); `Err`
/// says why not. A bank's models are grouped so that each group fits, so a
/// bank of admitted models always runs.
pub fn fits_loop_budget(model: &FilterModel) -> Result<(), String> {
    let dims = LoopDims::of(model);
    match dims.chunk_len(1) {
        Some(_) => Ok(()),
        None => Err(dims.refusal()),
    }
}

/// Models of one direction whose coefficients and free responses share one
/// buffer, and whose loops fit the budget together.
struct Group {
    /// Indices into the caller's models.
    members: Vec<usize>,
    descs: Vec<ModelDesc>,
    coef: Vec<f32>,
    reverse: bool,
    back: usize,
    ahead: usize,
    dims: LoopDims,
    chunk_len: usize,
    window: usize,
}

/// What one batch hands to an executor (GPU or twin).
struct Batch<'a> {
    group: usize,
    descs: &'a [ModelDesc],
    coef: &'a [f32],
    jobs: Vec<JobDesc>,
    chunks: Vec<[u32; 2]>,
    input: Vec<f32>,
    states: Vec<f32>,
    out_floats: usize,
    chunk_len: usize,
}

fn validate(models: &[FilterModel], runs: &[RunInput]) -> Result<usize, GpuError> {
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

/// Free responses h_s(tau), tau < chunk_len, to the unit initial states
/// (f64, stored f32 as `[s][tau][o]`), and the chunk transition M stored
/// column by column (`[s][s']`, so the carry pass reads it coalesced).
fn free_responses(m: &FilterModel, chunk_len: usize) -> (Vec<f32>, Vec<f32>) {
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
    (h, mm)
}

/// Floats of a model's coefficients and free responses for chunks of `len`.
fn coef_floats(m: &FilterModel, len: usize) -> usize {
    let ns = m.ny * m.na;
    m.a.len() + m.b.len() + ns * len * m.ny + ns * ns
}

/// Groups the models: by direction, then in order while the members' loops
/// fit the budget together and their coefficients fit one buffer.
fn plan_groups(models: &[FilterModel], nu: usize, cfg: &FilterConfig, budget: u64) -> Result<Vec<Group>, GpuError> {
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
    models: &[FilterModel],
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
        back: 0,
        ahead: 0,
        dims,
        chunk_len,
        window: 0,
    };
    for &k in &g.members {
        let m = &models[k];
        let (h, mm) = free_responses(m, chunk_len);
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
            m_off: (off + m.a.len() + m.b.len() + h.len()) as u32,
        });
        g.coef.extend_from_slice(&m.a);
        g.coef.extend_from_slice(&m.b);
        g.coef.extend_from_slice(&h);
        g.coef.extend_from_slice(&mm);
        let (back, ahead) = m.reach();
        g.back = g.back.max(back);
        g.ahead = g.ahead.max(ahead);
    }
    let ny_sum: usize = g.descs.iter().map(|d| d.ny as usize).sum();
    let ns_sum: usize = g.descs.iter().map(|d| (d.ny * d.na) as usize).sum();
    let members = g.members.len();
    // Largest whole number of chunks per window that fits every buffer, the
    // carry pass's loop budget and one invocation per sample slot.
    let mut chunks = (floats / ny_sum) / chunk_len;
    chunks = chunks.min((floats / nu).saturating_sub(g.back + g.ahead) / chunk_len);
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

/// Runs the plan: groups, then batches of at most one window per run, each
/// handed to `exec`, which returns the batch's output (filter time).
fn run_plan(
    models: &[FilterModel],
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
        let chunk_len = g.chunk_len;
        stats.loop_passes = stats
            .loop_passes
            .max(g.dims.worst(chunk_len as u64, (g.window / chunk_len) as u64));
        let ny_sum: usize = g.descs.iter().map(|d| d.ny as usize).sum();
        let ns_sum: usize = g.descs.iter().map(|d| (d.ny * d.na) as usize).sum();
        // Window start and carried states per run (states per member).
        let mut cursor = vec![0usize; nruns];
        let mut carried: Vec<Vec<Vec<f32>>> = vec![Vec::new(); nruns];
        loop {
            let mut items = Vec::new();
            let (mut fin, mut fout, mut fst, mut nch) = (0usize, 0usize, 0usize, 0usize);
            for (r, run) in runs.iter().enumerate() {
                if cursor[r] >= run.len {
                    continue;
                }
                let w0 = cursor[r];
                let w1 = (w0 + g.window).min(run.len);
                let lo = w0.saturating_sub(g.back);
                let hi = (w1 + g.ahead).min(run.len);
                let nc = (w1 - w0).div_ceil(chunk_len);
                let need = (
                    fin + (hi - lo) * nu,
                    fout + (w1 - w0) * ny_sum,
                    fst + nc * ns_sum,
                    nch + nc * g.members.len(),
                );
                let jobs = (items.len() + 1) * g.members.len();
                // One invocation per sample slot and one workgroup per job.
                let fits = need.0 <= floats
                    && need.1 <= floats
                    && need.2 <= floats
                    && need.3 * 2 <= floats
                    && jobs * 8 <= floats
                    && need.3 * chunk_len <= (MAX_GROUPS * WG) as usize
                    && jobs <= MAX_GROUPS as usize;
                if !items.is_empty() && !fits {
                    break;
                }
                (fin, fout, fst, nch) = need;
                items.push((r, w0, w1, lo, hi, nc));
            }
            if items.is_empty() {
                break;
            }
            let mut batch = Batch {
                group: gi,
                descs: &g.descs,
                coef: &g.coef,
                jobs: Vec::new(),
                chunks: Vec::with_capacity(nch),
                input: Vec::with_capacity(fin),
                states: vec![0.0; fst],
                out_floats: fout,
                chunk_len,
            };
            let mut out_off = 0;
            let mut state_off = 0;
            for &(r, w0, w1, lo, hi, nc) in &items {
                let run = &runs[r];
                let in_off = batch.input.len();
                if g.reverse {
                    for t in lo..hi {
                        let p = run.len - 1 - t;
                        batch.input.extend_from_slice(&run.data[p * nu..(p + 1) * nu]);
                    }
                } else {
                    batch.input.extend_from_slice(&run.data[lo * nu..hi * nu]);
                }
                for (mi, d) in g.descs.iter().enumerate() {
                    let ns = (d.ny * d.na) as usize;
                    if let Some(x) = carried[r].get(mi) {
                        batch.states[state_off..state_off + ns].copy_from_slice(x);
                    }
                    for q in 0..nc {
                        batch.chunks.push([batch.jobs.len() as u32, q as u32]);
                    }
                    batch.jobs.push(JobDesc {
                        model: mi as u32,
                        in_off: in_off as u32,
                        in_lo: -((w0 - lo) as i32),
                        in_hi: (hi - w0) as i32,
                        len: (w1 - w0) as u32,
                        out_off: out_off as u32,
                        state_off: state_off as u32,
                        nchunks: nc as u32,
                    });
                    out_off += (w1 - w0) * d.ny as usize;
                    state_off += nc * ns;
                }
            }
            let y = exec(&batch)?;
            stats.batches += 1;
            stats.chunks += batch.chunks.len();
            let mut jobs = batch.jobs.iter();
            for &(r, w0, w1, _, _, _) in &items {
                let len = runs[r].len;
                let mut next = Vec::with_capacity(g.members.len());
                for (mi, &k) in g.members.iter().enumerate() {
                    let job = jobs.next().ok_or_else(|| GpuError::Device("job table".into()))?;
                    let ny = models[k].ny;
                    let win = &y[job.out_off as usize..job.out_off as usize + (w1 - w0) * ny];
                    let dst = &mut out[k * nruns + r];
                    for (tau, v) in win.chunks_exact(ny).enumerate() {
                        let t = if g.reverse { len - 1 - (w0 + tau) } else { w0 + tau };
                        dst[t * ny..(t + 1) * ny].copy_from_slice(v);
                    }
                    if w1 < len {
                        let na = g.descs[mi].na as usize;
                        let mut x = vec![0.0f32; na * ny];
                        for l in 0..na {
                            let tau = w1 - w0 - 1 - l;
                            x[l * ny..(l + 1) * ny].copy_from_slice(&win[tau * ny..(tau + 1) * ny]);
                        }
                        next.push(x);
                    }
                }
                carried[r] = next;
                cursor[r] = w1;
            }
        }
    }
    Ok((out, stats))
}

/// [`filter_bank_with`] with the default chunking; output `[model * R + run]`,
/// time-major ny channels.
pub fn filter_bank(ctx: &GpuContext, models: &[FilterModel], runs: &[RunInput]) -> Result<Vec<Vec<f32>>, GpuError> {
    filter_bank_with(ctx, models, runs, &FilterConfig::default()).map(|(y, _)| y)
}

/// Device buffers, grown on demand and reused across batches.
struct Buffers {
    models: wgpu::Buffer,
    jobs: wgpu::Buffer,
    chunks: wgpu::Buffer,
    coef: wgpu::Buffer,
    input: wgpu::Buffer,
    output: wgpu::Buffer,
    states: wgpu::Buffer,
    staging: wgpu::Buffer,
    params: wgpu::Buffer,
}

impl Buffers {
    fn new(ctx: &GpuContext, b: &Batch) -> Buffers {
        let bytes = |floats: usize| 4 * floats as u64;
        Buffers {
            models: ctx.storage_buffer("filter models", std::mem::size_of_val(b.descs) as u64, false),
            jobs: ctx.storage_buffer("filter jobs", std::mem::size_of_val(&b.jobs[..]) as u64, false),
            chunks: ctx.storage_buffer("filter chunks", 8 * b.chunks.len() as u64, false),
            coef: ctx.storage_buffer("filter coefficients", bytes(b.coef.len()), false),
            input: ctx.storage_buffer("filter input", bytes(b.input.len()), false),
            output: ctx.storage_buffer("filter output", bytes(b.out_floats), true),
            states: ctx.storage_buffer("filter states", bytes(b.states.len()), true),
            staging: ctx.staging_buffer("filter readback", bytes(b.out_floats)),
            params: ctx.uniform_buffer("filter params", std::mem::size_of::<Params>() as u64),
        }
    }

    fn fits(&self, b: &Batch) -> bool {
        self.models.size() >= std::mem::size_of_val(b.descs) as u64
            && self.jobs.size() >= std::mem::size_of_val(&b.jobs[..]) as u64
            && self.chunks.size() >= 8 * b.chunks.len() as u64
            && self.coef.size() >= 4 * b.coef.len() as u64
            && self.input.size() >= 4 * b.input.len() as u64
            && self.output.size() >= 4 * b.out_floats as u64
            && self.states.size() >= 4 * b.states.len() as u64
    }

    fn bytes(&self) -> u64 {
        [
            &self.models,
            &self.jobs,
            &self.chunks,
            &self.coef,
            &self.input,
            &self.output,
            &self.states,
            &self.staging,
            &self.params,
        ]
        .iter()
        .map(|b| b.size())
        .sum()
    }
}

/// The bank on the GPU, streaming long runs in windows that fit the binding
/// limit (or `cfg.max_buffer_bytes`).
pub fn filter_bank_with(
    ctx: &GpuContext,
    models: &[FilterModel],
    runs: &[RunInput],
    cfg: &FilterConfig,
) -> Result<(Vec<Vec<f32>>, FilterStats), GpuError> {
    let budget = ctx.buffer_budget(cfg.max_buffer_bytes);
    let mut io = FilterStats::default();
    let (y, plan) = ctx.capture(|| {
        if ctx.max_groups() < MAX_GROUPS as u32 {
            return Err(GpuError::Device(format!(
                "the adapter allows {} workgroups per dispatch, fewer than WebGPU's {MAX_GROUPS}",
                ctx.max_groups()
            )));
        }
        let kernel = ctx.kernel(
            "filter",
            SHADER,
            7,
            &[6, 7],
            &["inputs", "zero_state", "carry", "correct"],
        );
        let mut bufs: Option<(Buffers, wgpu::BindGroup)> = None;
        let mut loaded_group = None;
        let mut exec = |b: &Batch| -> Result<Vec<f32>, GpuError> {
            if !bufs.as_ref().is_some_and(|(bb, _)| bb.fits(b)) {
                drop(bufs.take());
                let nb = Buffers::new(ctx, b);
                let bind = ctx.bind_group(
                    &kernel.layout,
                    &[
                        &nb.params, &nb.models, &nb.jobs, &nb.chunks, &nb.coef, &nb.input, &nb.output, &nb.states,
                    ],
                );
                bufs = Some((nb, bind));
                loaded_group = None;
            }
            let Some((bb, bind)) = bufs.as_ref() else {
                return Err(GpuError::Device("buffers".into()));
            };
            io.peak_device_bytes = io.peak_device_bytes.max(bb.bytes());
            if loaded_group != Some(b.group) {
                ctx.write(&bb.models, b.descs);
                ctx.write(&bb.coef, b.coef);
                io.bytes_uploaded += (std::mem::size_of_val(b.descs) + 4 * b.coef.len()) as u64;
                loaded_group = Some(b.group);
            }
            let params = Params {
                jobs: b.jobs.len() as u32,
                chunks: b.chunks.len() as u32,
                chunk_len: b.chunk_len as u32,
                pad: 0,
            };
            ctx.write(&bb.params, &[params]);
            ctx.write(&bb.jobs, &b.jobs);
            ctx.write(&bb.chunks, &b.chunks);
            ctx.write(&bb.input, &b.input);
            ctx.write(&bb.states, &b.states);
            io.bytes_uploaded +=
                (16 + std::mem::size_of_val(&b.jobs[..]) + 8 * b.chunks.len() + 4 * (b.input.len() + b.states.len()))
                    as u64;
            // One invocation per sample slot, per chunk, one workgroup per
            // job: the plan keeps each count within MAX_GROUPS workgroups.
            let nch = b.chunks.len() as u64;
            let slots = nch * b.chunk_len as u64;
            let dispatch = [
                slots.div_ceil(WG),
                nch.div_ceil(WG),
                b.jobs.len() as u64,
                slots.div_ceil(WG),
            ];
            if dispatch.iter().any(|&n| n > MAX_GROUPS) {
                return Err(GpuError::Device(format!(
                    "plan exceeds {MAX_GROUPS} workgroups: {dispatch:?}"
                )));
            }
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            for (pipe, n) in kernel.pipelines.iter().zip(dispatch) {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                pass.set_pipeline(pipe);
                pass.set_bind_group(0, bind, &[]);
                pass.dispatch_workgroups(n as u32, 1, 1);
            }
            enc.copy_buffer_to_buffer(&bb.output, 0, &bb.staging, 0, 4 * b.out_floats as u64);
            ctx.queue.submit([enc.finish()]);
            io.bytes_read_back += 4 * b.out_floats as u64;
            ctx.read_f32(&bb.staging, b.out_floats)
        };
        run_plan(models, runs, cfg, budget, &mut exec)
    })?;
    let stats = FilterStats {
        batches: plan.batches,
        chunks: plan.chunks,
        loop_passes: plan.loop_passes,
        ..io
    };
    Ok((y, stats))
}

/// CPU twin of `filter.wgsl`: the same plan and the same passes in f32, each
/// invocation under lavapipe's loop limiter (invocations are followed one by
/// one, where lavapipe runs SIMD groups of them whose loops count together).
/// `cfg.max_buffer_bytes` (default 256 MiB) stands in for the binding limit.
pub fn filter_bank_twin(
    models: &[FilterModel],
    runs: &[RunInput],
    cfg: &FilterConfig,
) -> Result<Vec<Vec<f32>>, GpuError> {
    twin_counted(models, runs, cfg).map(|(y, _, _)| y)
}

/// The twin's output, the plan's stats and the most loop passes any of its
/// invocations made.
fn twin_counted(
    models: &[FilterModel],
    runs: &[RunInput],
    cfg: &FilterConfig,
) -> Result<(Vec<Vec<f32>>, FilterStats, u64), GpuError> {
    let budget = cfg.max_buffer_bytes.unwrap_or(256 << 20) & !3;
    let mut peak = 0u64;
    let mut exec = |b: &Batch| {
        let mut y = vec![0.0f32; b.out_floats];
        let mut states = b.states.clone();
        twin_inputs(b, &mut y, &mut peak);
        twin_zero_state(b, &mut y, &mut peak);
        twin_carry(b, &y, &mut states, &mut peak);
        twin_correct(b, &mut y, &states, &mut peak);
        Ok(y)
    };
    let (y, stats) = run_plan(models, runs, cfg, budget, &mut exec)?;
    Ok((y, stats, peak))
}

/// The twin's copy of one invocation's limiter.
struct Limiter {
    left: u64,
}

impl Limiter {
    fn new() -> Limiter {
        Limiter {
            left: LAVAPIPE_LOOP_LIMIT,
        }
    }

    /// Records the passes this invocation made into `peak`.
    fn record(&self, peak: &mut u64) {
        *peak = (*peak).max(LAVAPIPE_LOOP_LIMIT - self.left);
    }
}

/// `for i in 0..n { body(i) }` as lavapipe runs a shader loop, whose code
/// executes under lane masks: every pass costs one, the last pass (which
/// finds the condition false) included, and that last pass also runs the
/// rest of the body masked, so each of the `inner` loops written inside the
/// body makes one more (empty) pass. Measured on Mesa 22.3 with single
/// invocations, to the pass.
fn counted(lim: &mut Limiter, n: usize, inner: u64, mut body: impl FnMut(&mut Limiter, usize)) {
    let mut i = 0;
    loop {
        let more = i < n;
        if more {
            body(lim, i);
            i += 1;
        }
        lim.left = lim.left.saturating_sub(1);
        if !more || lim.left == 0 {
            break;
        }
    }
    lim.left = lim.left.saturating_sub(inner);
}

/// Twin of the shader's `drive`: sum_j B_j u(t - b_first_lag - j), output `o`.
fn twin_drive(lim: &mut Limiter, b: &Batch, m: &ModelDesc, job: &JobDesc, t: usize, o: usize) -> f32 {
    let (ny, nu) = (m.ny as usize, m.nu as usize);
    let mut acc = 0.0f32;
    counted(lim, m.nb as usize, 1, |lim, j| {
        let ti = t as i32 - m.b_first_lag - j as i32;
        if ti >= job.in_lo && ti < job.in_hi {
            let base = job.in_off as usize + (ti - job.in_lo) as usize * nu;
            let cb = m.b_off as usize + (j * ny + o) * nu;
            counted(lim, nu, 0, |_, i| acc += b.coef[cb + i] * b.input[base + i]);
        } else {
            // A false `if` still runs its body masked: one pass of the loop.
            counted(lim, 0, 0, |_, _| {});
        }
    });
    acc
}

fn twin_inputs(b: &Batch, output: &mut [f32], peak: &mut u64) {
    let lc = b.chunk_len;
    for ch in &b.chunks {
        let job = &b.jobs[ch[0] as usize];
        let m = &b.descs[job.model as usize];
        let ny = m.ny as usize;
        for tau in 0..lc {
            let t = ch[1] as usize * lc + tau;
            if t < job.len as usize {
                let mut lim = Limiter::new();
                counted(&mut lim, ny, 2, |lim, o| {
                    output[job.out_off as usize + t * ny + o] = twin_drive(lim, b, m, job, t, o);
                });
                lim.record(peak);
            }
        }
    }
}

fn twin_zero_state(b: &Batch, output: &mut [f32], peak: &mut u64) {
    let (coef, lc) = (b.coef, b.chunk_len);
    for ch in &b.chunks {
        let job = &b.jobs[ch[0] as usize];
        let m = &b.descs[job.model as usize];
        if m.na == 0 {
            continue;
        }
        let ny = m.ny as usize;
        let out_off = job.out_off as usize;
        let t0 = ch[1] as usize * lc;
        let t1 = (t0 + lc).min(job.len as usize);
        let mut lim = Limiter::new();
        counted(&mut lim, t1 - t0, 3, |lim, dt| {
            let t = t0 + dt;
            counted(lim, ny, 2, |lim, o| {
                let mut acc = output[out_off + t * ny + o];
                counted(lim, (m.na as usize).min(dt), 1, |lim, k1| {
                    let base = out_off + (t - k1 - 1) * ny;
                    let ca = m.a_off as usize + (k1 * ny + o) * ny;
                    counted(lim, ny, 0, |_, q| acc -= coef[ca + q] * output[base + q]);
                });
                output[out_off + t * ny + o] = acc;
            });
        });
        lim.record(peak);
    }
}

fn twin_carry(b: &Batch, output: &[f32], states: &mut [f32], peak: &mut u64) {
    let lc = b.chunk_len;
    for job in &b.jobs {
        let m = &b.descs[job.model as usize];
        let ny = m.ny as usize;
        let ns = ny * m.na as usize;
        // One limiter per lane; lane `lid` owns s2 = lid, lid + WG, ... Steps
        // go in order over all lanes, as the barrier makes them.
        let lanes = ns.min(WG as usize);
        let mut lims: Vec<Limiter> = (0..lanes).map(|_| Limiter::new()).collect();
        let steps = (job.nchunks as usize).saturating_sub(1);
        for q in 0..steps {
            let cur = job.state_off as usize + q * ns;
            for (lid, lim) in lims.iter_mut().enumerate() {
                if lim.left == 0 {
                    continue;
                }
                let mine = (lid..ns).step_by(WG as usize).count();
                counted(lim, mine, 1, |lim, r| {
                    let s2 = lid + r * WG as usize;
                    let (l, o) = (s2 / ny, s2 % ny);
                    let tend = q * lc + lc - 1 - l;
                    let mut acc = output[job.out_off as usize + tend * ny + o];
                    counted(lim, ns, 0, |_, s| {
                        acc += b.coef[m.m_off as usize + s * ns + s2] * states[cur + s]
                    });
                    states[cur + ns + s2] = acc;
                });
                // The pass of the step loop.
                lim.left = lim.left.saturating_sub(1);
            }
        }
        for lim in &mut lims {
            // The step loop's last pass, with its two inner loops.
            lim.left = lim.left.saturating_sub(3);
            lim.record(peak);
        }
    }
}

fn twin_correct(b: &Batch, output: &mut [f32], states: &[f32], peak: &mut u64) {
    let lc = b.chunk_len;
    for ch in &b.chunks {
        let job = &b.jobs[ch[0] as usize];
        let m = &b.descs[job.model as usize];
        let ny = m.ny as usize;
        let ns = ny * m.na as usize;
        let q = ch[1] as usize;
        for tau in 0..lc {
            let t = q * lc + tau;
            if t >= job.len as usize || ns == 0 {
                continue;
            }
            let st = job.state_off as usize + q * ns;
            let mut lim = Limiter::new();
            counted(&mut lim, ny, 1, |lim, o| {
                let mut acc = 0.0f32;
                counted(lim, ns, 0, |_, s| {
                    acc += states[st + s] * b.coef[m.h_off as usize + (s * lc + tau) * ny + o]
                });
                output[job.out_off as usize + t * ny + o] += acc;
            });
            lim.record(peak);
        }
    }
}

/// Plain f64 reference: the defining recurrence, sample by sample.
pub fn filter_ref(model: &FilterModel, run: &RunInput) -> Result<Vec<f64>, GpuError> {
    validate(std::slice::from_ref(model), std::slice::from_ref(run))?;
    let (ny, nu, n) = (model.ny, model.nu, run.len);
    let phys = |t: usize| if model.reverse { n - 1 - t } else { t };
    let u = |t: i64, i: usize| -> f64 {
        if t < 0 || t >= n as i64 {
            0.0
        } else {
            run.data[phys(t as usize) * nu + i] as f64
        }
    };
    let mut y = vec![0.0f64; n * ny];
    for t in 0..n {
        for o in 0..ny {
            let mut acc = 0.0;
            for k in 1..=model.na.min(t) {
                for p in 0..ny {
                    acc -= model.a[((k - 1) * ny + o) * ny + p] as f64 * y[(t - k) * ny + p];
                }
            }
            for j in 0..model.nb() {
                let ti = t as i64 - model.b_first_lag as i64 - j as i64;
                for i in 0..nu {
                    acc += model.b[(j * ny + o) * nu + i] as f64 * u(ti, i);
                }
            }
            y[t * ny + o] = acc;
        }
    }
    let mut out = vec![0.0f64; n * ny];
    for t in 0..n {
        let p = phys(t);
        out[p * ny..(p + 1) * ny].copy_from_slice(&y[t * ny..(t + 1) * ny]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::context::test_context;
    use crate::rng::Rng;

    /// A stable MIMO ARX model: A(q) lower triangular, so det A(q) is the
    /// product of its diagonal polynomials, each built from sections with
    /// poles of radius < 0.9 (stable by construction).
    fn stable_model(rng: &mut Rng, ny: usize, nu: usize, na: usize, nb: usize, lag: i32) -> FilterModel {
        let mut a = vec![0.0f32; na * ny * ny];
        for o in 0..ny {
            let mut poly = vec![1.0f64];
            while poly.len() <= na {
                let section = if na + 1 - poly.len() >= 2 {
                    let r = 0.3 + 0.6 * rng.uniform();
                    let th = std::f64::consts::PI * rng.uniform();
                    vec![1.0, -2.0 * r * th.cos(), r * r]
                } else {
                    vec![1.0, -(1.8 * rng.uniform() - 0.9)]
                };
                let mut next = vec![0.0; poly.len() + section.len() - 1];
                for (i, p) in poly.iter().enumerate() {
                    for (j, s) in section.iter().enumerate() {
                        next[i + j] += p * s;
                    }
                }
                poly = next;
            }
            for k in 1..=na {
                a[((k - 1) * ny + o) * ny + o] = poly[k] as f32;
                for p in 0..o {
                    a[((k - 1) * ny + o) * ny + p] = (0.15 * rng.normal()) as f32;
                }
            }
        }
        let b = (0..nb * ny * nu).map(|_| rng.normal() as f32).collect();
        FilterModel {
            ny,
            nu,
            a,
            na,
            b,
            b_first_lag: lag,
            reverse: rng.uniform() < 0.5,
        }
    }

    fn random_bank(rng: &mut Rng, nu: usize, count: usize) -> Vec<FilterModel> {
        (0..count)
            .map(|k| {
                let ny = 1 + (rng.uniform() * 3.0) as usize;
                if k % 3 == 2 {
                    // FIR with look-ahead, as for the inverse models.
                    let lead = (rng.uniform() * 6.0) as i32;
                    let nb = 1 + lead as usize + (rng.uniform() * 6.0) as usize;
                    stable_model(rng, ny, nu, 0, nb, -lead)
                } else {
                    let na = 1 + (rng.uniform() * 4.0) as usize;
                    let nb = (rng.uniform() * 4.0) as usize;
                    let lag = (rng.uniform() * 3.0) as i32;
                    stable_model(rng, ny, nu, na, nb, lag)
                }
            })
            .collect()
    }

    fn random_runs(rng: &mut Rng, nu: usize, lens: &[usize]) -> Vec<Vec<f32>> {
        lens.iter()
            .map(|&n| (0..n * nu).map(|_| rng.normal() as f32).collect())
            .collect()
    }

    fn inputs(data: &[Vec<f32>], nu: usize) -> Vec<RunInput<'_>> {
        data.iter()
            .map(|d| RunInput {
                data: d,
                len: d.len() / nu,
            })
            .collect()
    }

    /// l1 gain of the AR part, sum_t max_o sum_p |H_t[o][p]| for
    /// H(q) = A(q)^-1: how much a rounding error made at one step can grow.
    fn ar_gain(m: &FilterModel) -> f64 {
        let (ny, na) = (m.ny, m.na);
        let steps = 2000;
        let mut h = vec![0.0f64; steps * ny * ny];
        let mut gain = 0.0;
        for t in 0..steps {
            let mut worst_row = 0.0f64;
            for o in 0..ny {
                let mut row = 0.0;
                for c in 0..ny {
                    let mut v = if t == 0 && o == c { 1.0 } else { 0.0 };
                    for k in 1..=na.min(t) {
                        for p in 0..ny {
                            v -= m.a[((k - 1) * ny + o) * ny + p] as f64 * h[((t - k) * ny + p) * ny + c];
                        }
                    }
                    h[(t * ny + o) * ny + c] = v;
                    row += v.abs();
                }
                worst_row = worst_row.max(row);
            }
            gain += worst_row;
        }
        gain
    }

    /// |got - want| <= rel * gain * (largest |want| of the series): f32
    /// rounding made anywhere grows by at most the AR part's l1 gain.
    fn assert_series(what: &str, got: &[f32], want: &[f64], model: &FilterModel, rel: f64) {
        assert_eq!(got.len(), want.len(), "{what}: length");
        let scale = ar_gain(model) * want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (t, (g, w)) in got.iter().zip(want).enumerate() {
            let tol = rel * scale + 1e-30;
            assert!(
                (*g as f64 - w).abs() <= tol,
                "{what}: value {t}: {g} vs {w} (tol {tol})"
            );
        }
    }

    #[test]
    fn reference_matches_analytic_responses() {
        // y(t) = 0.5 y(t-1) + 2 u(t-1): impulse at 0 gives y(t) = 2 * 0.5^(t-1).
        let m = FilterModel {
            ny: 1,
            nu: 1,
            a: vec![-0.5],
            na: 1,
            b: vec![2.0],
            b_first_lag: 1,
            reverse: false,
        };
        let mut u = vec![0.0f32; 8];
        u[0] = 1.0;
        let y = filter_ref(&m, &RunInput { data: &u, len: 8 }).expect("valid");
        assert_eq!(y[0], 0.0);
        for (t, v) in y.iter().enumerate().skip(1) {
            assert_eq!(*v, 2.0 * 0.5f64.powi(t as i32 - 1));
        }
        // FIR look-ahead y(t) = u(t+2) + 3 u(t+1), time-reversed: on reversed
        // time the taps look back, y(t) = u(t-2) + 3 u(t-1).
        let fir = FilterModel {
            ny: 1,
            nu: 1,
            a: vec![],
            na: 0,
            b: vec![1.0, 3.0],
            b_first_lag: -2,
            reverse: true,
        };
        let u: Vec<f32> = (0..6).map(|t| (t * t) as f32).collect();
        let y = filter_ref(&fir, &RunInput { data: &u, len: 6 }).expect("valid");
        let want = [0.0, 0.0, 3.0, 1.0 + 12.0, 4.0 + 27.0, 9.0 + 48.0];
        assert_eq!(y, want);
    }

    #[test]
    fn free_responses_follow_the_recursion() {
        // Scalar AR(2): y(t) = 1.2 y(t-1) - 0.5 y(t-2); state s=0 is y(-1)=1,
        // s=1 is y(-2)=1.
        let m = FilterModel {
            ny: 1,
            nu: 1,
            a: vec![-1.2, 0.5],
            na: 2,
            b: vec![],
            b_first_lag: 0,
            reverse: false,
        };
        let (h, mm) = free_responses(&m, 4);
        let y0 = [1.2f32, 1.2 * 1.2 - 0.5];
        let y1 = [-0.5f32, -0.5 * 1.2];
        assert!((h[0] - y0[0]).abs() < 1e-6 && (h[1] - y0[1]).abs() < 1e-6);
        assert!((h[4] - y1[0]).abs() < 1e-6 && (h[5] - y1[1]).abs() < 1e-6);
        // M's column 0 is the end state (y(3), y(2)) of response 0.
        assert_eq!(mm[0], h[3]);
        assert_eq!(mm[1], h[2]);
        assert_eq!(mm[2], h[7]);
    }

    #[test]
    fn twin_matches_reference_across_chunks_and_windows() {
        let mut rng = Rng::new(41);
        for round in 0..6 {
            let nu = 1 + round % 3;
            let models = random_bank(&mut rng, nu, 5);
            let data = random_runs(&mut rng, nu, &[0, 1, 5, 37, 301, 1000 + round]);
            let runs = inputs(&data, nu);
            let cfg = FilterConfig {
                chunk_len: 3 + round,
                window_len: Some(20 + 7 * round),
                max_buffer_bytes: None,
            };
            let twin = filter_bank_twin(&models, &runs, &cfg).expect("valid");
            for (k, m) in models.iter().enumerate() {
                for (r, run) in runs.iter().enumerate() {
                    let want = filter_ref(m, run).expect("valid");
                    assert_series(
                        &format!("round {round} model {k} run {r}"),
                        &twin[k * runs.len() + r],
                        &want,
                        m,
                        1e-6,
                    );
                }
            }
        }
    }

    #[test]
    fn invalid_inputs_are_refused() {
        let mut rng = Rng::new(2);
        let m = stable_model(&mut rng, 2, 3, 2, 2, 1);
        let u = vec![0.0f32; 30];
        let ok = RunInput { data: &u, len: 10 };
        let short = RunInput { data: &u, len: 11 };
        assert!(filter_ref(&m, &ok).is_ok());
        assert!(matches!(filter_ref(&m, &short), Err(GpuError::InvalidInput(_))));
        let mut bad_a = m.clone();
        bad_a.a.pop();
        let mut bad_nu = m.clone();
        bad_nu.nu = 2;
        bad_nu.b.truncate(2 * 2 * 2);
        let mut nan = m.clone();
        nan.b[0] = f32::NAN;
        for bad in [bad_a, nan] {
            let r = filter_bank_twin(&[bad], &[ok], &FilterConfig::default());
            assert!(matches!(r, Err(GpuError::InvalidInput(_))), "{r:?}");
        }
        let r = filter_bank_twin(&[m, bad_nu], &[ok], &FilterConfig::default());
        assert!(matches!(r, Err(GpuError::InvalidInput(_))), "{r:?}");
    }

    #[test]
    fn gpu_matches_twin_and_reference() {
        let Some(ctx) = test_context() else { return };
        let mut rng = Rng::new(77);
        for round in 0..4 {
            let nu = 1 + round % 3;
            let models = random_bank(&mut rng, nu, 5);
            let data = random_runs(&mut rng, nu, &[1, 4, 33, 250, 777 + round]);
            let runs = inputs(&data, nu);
            let cfg = FilterConfig {
                chunk_len: 4 + 3 * round,
                window_len: Some(30 + 11 * round),
                max_buffer_bytes: None,
            };
            let (gpu, stats) = filter_bank_with(&ctx, &models, &runs, &cfg).expect("gpu run");
            assert!(stats.batches > 2, "{stats:?}");
            let twin = filter_bank_twin(&models, &runs, &cfg).expect("valid");
            for (k, m) in models.iter().enumerate() {
                for (r, run) in runs.iter().enumerate() {
                    let i = k * runs.len() + r;
                    let want = filter_ref(m, run).expect("valid");
                    let what = format!("round {round} model {k} run {r}");
                    assert_series(&what, &gpu[i], &want, m, 1e-6);
                    let twin64: Vec<f64> = twin[i].iter().map(|&v| v as f64).collect();
                    assert_series(&what, &gpu[i], &twin64, m, 1e-6);
                }
            }
        }
    }

    #[test]
    fn gpu_streams_through_tiny_buffers() {
        let Some(ctx) = test_context() else { return };
        let mut rng = Rng::new(9);
        let nu = 3;
        let models = random_bank(&mut rng, nu, 4);
        let data = random_runs(&mut rng, nu, &[2000, 3, 640]);
        let runs = inputs(&data, nu);
        let cap = 8 * 1024;
        let cfg = FilterConfig {
            chunk_len: 16,
            window_len: None,
            max_buffer_bytes: Some(cap),
        };
        let (gpu, stats) = filter_bank_with(&ctx, &models, &runs, &cfg).expect("gpu run");
        assert!(stats.batches > 4, "{stats:?}");
        assert!(stats.peak_device_bytes <= 9 * cap, "{stats:?}");
        for (k, m) in models.iter().enumerate() {
            for (r, run) in runs.iter().enumerate() {
                let want = filter_ref(m, run).expect("valid");
                assert_series(&format!("model {k} run {r}"), &gpu[k * runs.len() + r], &want, m, 1e-6);
            }
        }
        let (empty, st) = filter_bank_with(&ctx, &models, &[], &cfg).expect("no runs");
        assert!(empty.is_empty() && st.batches == 0);
    }

    /// A 3 x 3 ARX model like issue 16's fitted ones: stable sections of
    /// radius up to 0.97, across several orders.
    fn high_order(rng: &mut Rng, na: usize, nb: usize, reverse: bool) -> FilterModel {
        let mut m = stable_model(rng, 3, 3, na, nb, 1);
        m.reverse = reverse;
        m
    }

    #[test]
    fn plan_bounds_every_invocations_loop_passes() {
        let mut rng = Rng::new(16);
        let mut models = random_bank(&mut rng, 3, 6);
        for (na, nb) in [(10, 10), (20, 20), (20, 2), (2, 20)] {
            models.push(high_order(&mut rng, na, nb, na % 20 == 0));
        }
        // A long two-sided FIR, as in the nightly job's inverse filters.
        models.push(stable_model(&mut rng, 3, 3, 0, 241, -120));
        let data = random_runs(&mut rng, 3, &[7, 3000, 2500]);
        let runs = inputs(&data, 3);
        for cfg in [
            FilterConfig::default(),
            FilterConfig {
                chunk_len: 100_000,
                window_len: None,
                max_buffer_bytes: None,
            },
            FilterConfig {
                chunk_len: 8,
                window_len: Some(400),
                max_buffer_bytes: Some(64 * 1024),
            },
        ] {
            let (y, stats, peak) = twin_counted(&models, &runs, &cfg).expect("valid");
            assert!(peak > 0 && peak <= stats.loop_passes, "{peak} vs {stats:?}");
            assert!(stats.loop_passes <= LOOP_BUDGET, "{stats:?}");
            for (k, m) in models.iter().enumerate() {
                for (r, run) in runs.iter().enumerate() {
                    let want = filter_ref(m, run).expect("valid");
                    // The FIR's 723-term f32 sums round to about 1e-6 of the peak.
                    let rel = if m.na == 0 { 1e-5 } else { 1e-6 };
                    assert_series(
                        &format!("{cfg:?} model {k} run {r}"),
                        &y[k * runs.len() + r],
                        &want,
                        m,
                        rel,
                    );
                }
            }
        }
    }

    /// The thesis structure, 3 x 3 ARX(10, 10): a 256-sample chunk in one
    /// invocation is over the budget, so the plan shortens its chunks.
    #[test]
    fn thesis_model_chunks_are_cut_to_the_budget() {
        let dims = LoopDims {
            ny: 3,
            nu: 3,
            na: 10,
            nb: 10,
            ns: 30,
        };
        assert!(dims.zero_state(256) > LOOP_BUDGET);
        let len = dims.chunk_len(256).expect("fits");
        assert!((10..256).contains(&len), "{len}");
        assert!(dims.zero_state(len as u64) <= LOOP_BUDGET && dims.zero_state(len as u64 + 1) > LOOP_BUDGET);
    }

    #[test]
    fn budget_refuses_models_the_shader_cannot_run() {
        let mut rng = Rng::new(5);
        let fits = high_order(&mut rng, 20, 20, true);
        assert!(fits_loop_budget(&fits).is_ok());
        let deep = stable_model(&mut rng, 3, 3, 120, 2, 1);
        let long_fir = stable_model(&mut rng, 3, 6, 0, 3000, -1500);
        for bad in [deep, long_fir] {
            let why = fits_loop_budget(&bad).expect_err("over the budget");
            assert!(why.contains("loop passes"), "{why}");
            let u = vec![0.0f32; 6 * 10];
            let run = RunInput {
                data: &u[..bad.nu * 10],
                len: 10,
            };
            let r = filter_bank_twin(&[bad], &[run], &FilterConfig::default());
            assert!(matches!(r, Err(GpuError::TooLarge(_))), "{r:?}");
        }
    }

    /// Two models that each fit the budget but not together (many outputs
    /// with a short recursion, one output with a long one) go to separate
    /// groups, each with its own chunk length.
    #[test]
    fn models_too_costly_together_get_their_own_groups() {
        let mut rng = Rng::new(12);
        let mut wide = stable_model(&mut rng, 6, 1, 2, 1, 1);
        wide.reverse = false;
        // sum |a_k| < 1 keeps it stable, and its coefficients small enough
        // for an f32 recursion (a product of 30 sections would not be).
        let deep = FilterModel {
            ny: 1,
            nu: 1,
            a: (1..=60)
                .map(|k| (0.9 * 0.5f64.powi(k) * rng.normal().signum()) as f32)
                .collect(),
            na: 60,
            b: vec![1.0],
            b_first_lag: 1,
            reverse: false,
        };
        let models = vec![wide, deep];
        let groups = plan_groups(&models, 1, &FilterConfig::default(), 256 << 20).expect("plan");
        assert_eq!(groups.len(), 2);
        assert!(groups[1].chunk_len >= 60 && groups[0].chunk_len != groups[1].chunk_len);
        let data = random_runs(&mut rng, 1, &[5000]);
        let runs = inputs(&data, 1);
        let twin = filter_bank_twin(&models, &runs, &FilterConfig::default()).expect("valid");
        let gpu = test_context().map(|ctx| filter_bank_with(&ctx, &models, &runs, &FilterConfig::default()));
        for (k, m) in models.iter().enumerate() {
            let want = filter_ref(m, &runs[0]).expect("valid");
            assert_series(&format!("twin model {k}"), &twin[k], &want, m, 1e-6);
            if let Some(g) = &gpu {
                let (y, _) = g.as_ref().expect("gpu run");
                assert_series(&format!("gpu model {k}"), &y[k], &want, m, 1e-6);
            }
        }
    }

    /// The twin's pass count against the adapter's own limiter: one
    /// invocation runs t { o { j { i } } } until its loops are cut short.
    /// A software adapter must cut them no earlier than [`counted`] predicts
    /// (so the loop budget holds); other adapters must not cut them at all.
    #[test]
    fn twin_limiter_counts_no_fewer_passes_than_the_adapter() {
        let Some(ctx) = test_context() else { return };
        const SRC: &str = r#"
struct P { n: u32, o: u32, j: u32, i: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x != 0u) {
        return;
    }
    for (var t = 0u; t < p.n; t++) {
        var acc = 0.0;
        for (var o = 0u; o < p.o; o++) {
            for (var j = 0u; j < p.j; j++) {
                for (var i = 0u; i < p.i; i++) {
                    acc += 1.0;
                }
            }
        }
        out[t] = acc + 1.0;
    }
}
"#;
        let kernel = ctx.kernel("filter loop probe", SRC, 1, &[1], &["main"]);
        let n = 40_000u32;
        for (o, j, i) in [(1u32, 1u32, 1u32), (3, 10, 3), (2, 0, 5), (3, 20, 4)] {
            let params = ctx.uniform_buffer("probe params", 16);
            ctx.write(&params, &[n, o, j, i]);
            let out = ctx.storage_buffer("probe out", 4 * n as u64, true);
            let staging = ctx.staging_buffer("probe readback", 4 * n as u64);
            let bind = ctx.bind_group(&kernel.layout, &[&params, &out]);
            let mut enc = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                pass.set_pipeline(&kernel.pipelines[0]);
                pass.set_bind_group(0, &bind, &[]);
                pass.dispatch_workgroups(1, 1, 1);
            }
            enc.copy_buffer_to_buffer(&out, 0, &staging, 0, 4 * n as u64);
            ctx.queue.submit([enc.finish()]);
            let full = (o * j * i) as f32 + 1.0;
            let got = ctx.read_f32(&staging, n as usize).expect("readback");
            let adapter_cut = got.iter().position(|v| *v != full);
            // The same loops in the twin's count.
            let mut lim = Limiter::new();
            let mut reached = 0;
            counted(&mut lim, n as usize, 3, |lim, t| {
                let mut acc = 1.0f32;
                counted(lim, o as usize, 2, |lim, _| {
                    counted(lim, j as usize, 1, |lim, _| {
                        counted(lim, i as usize, 0, |_, _| acc += 1.0)
                    })
                });
                if acc == full {
                    reached = t + 1;
                }
            });
            let twin_cut = (reached < n as usize).then_some(reached);
            eprintln!("loops ({o}, {j}, {i}): adapter stops at {adapter_cut:?}, twin at {twin_cut:?}");
            if ctx.is_software() {
                let (a, t) = (
                    adapter_cut.expect("a software adapter cuts the loops"),
                    twin_cut.expect("cut"),
                );
                assert!(
                    a >= t,
                    "adapter stops at {a}, before the twin's {t}: the count misses passes"
                );
            } else {
                assert_eq!(adapter_cut, None);
            }
        }
    }

    /// Issue 16's shape on the GPU: 3 x 3 ARX(10..20) models in both
    /// directions over long runs of many chunks and several windows.
    #[test]
    fn gpu_high_orders_over_many_chunks_and_windows() {
        let Some(ctx) = test_context() else { return };
        let mut rng = Rng::new(1616);
        let models: Vec<FilterModel> = [(10, 10, true), (20, 20, true), (20, 20, false), (15, 3, false)]
            .iter()
            .map(|&(na, nb, rev)| high_order(&mut rng, na, nb, rev))
            .collect();
        let data = random_runs(&mut rng, 3, &[60_000, 999]);
        let runs = inputs(&data, 3);
        let cfg = FilterConfig {
            window_len: Some(20_000),
            ..FilterConfig::default()
        };
        let (gpu, stats) = filter_bank_with(&ctx, &models, &runs, &cfg).expect("gpu run");
        assert!(stats.chunks > 1000 && stats.batches >= 6, "{stats:?}");
        assert!(stats.loop_passes <= LOOP_BUDGET, "{stats:?}");
        let twin = filter_bank_twin(&models, &runs, &cfg).expect("valid");
        for (k, m) in models.iter().enumerate() {
            for (r, run) in runs.iter().enumerate() {
                let i = k * runs.len() + r;
                let want = filter_ref(m, run).expect("valid");
                assert_series(&format!("model {k} run {r}"), &gpu[i], &want, m, 1e-6);
                let twin64: Vec<f64> = twin[i].iter().map(|&v| v as f64).collect();
                assert_series(&format!("model {k} run {r} vs twin"), &gpu[i], &twin64, m, 1e-6);
            }
        }
    }

    /// `cargo test --release -- --ignored --nocapture throughput`: output
    /// samples/s (per model and run) of this adapter for 3x3 ARX(10, 20) and
    /// FIR(lead 40, lag 40) models (numbers for reports, no assert on timing).
    #[test]
    #[ignore]
    fn filter_throughput() {
        let Some(ctx) = test_context() else { return };
        let mut rng = Rng::new(4);
        let nu = 3;
        let mut models: Vec<FilterModel> = (0..2).map(|_| stable_model(&mut rng, 3, nu, 10, 20, 1)).collect();
        models.extend((0..2).map(|_| stable_model(&mut rng, 3, nu, 0, 81, -40)));
        let data = random_runs(&mut rng, nu, &[1 << 17; 4]);
        let runs = inputs(&data, nu);
        let cfg = FilterConfig::default();
        filter_bank_with(&ctx, &models, &runs, &cfg).expect("warm-up");
        let start = std::time::Instant::now();
        let (_, stats) = filter_bank_with(&ctx, &models, &runs, &cfg).expect("gpu run");
        let secs = start.elapsed().as_secs_f64();
        let samples = (models.len() * runs.len() * (1 << 17)) as f64;
        let cpu = std::time::Instant::now();
        filter_bank_twin(&models, &runs, &cfg).expect("twin");
        let cpu_secs = cpu.elapsed().as_secs_f64();
        eprintln!(
            "filter on {}: {} models x {} runs x {} samples: {:.3} s, {:.3e} samples/s \
             (single-thread twin {:.3e} samples/s); {stats:?}",
            ctx.describe(),
            models.len(),
            runs.len(),
            1 << 17,
            secs,
            samples / secs,
            samples / cpu_secs
        );
    }
}
