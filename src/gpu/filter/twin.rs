//! The filter bank's CPU twin: the same plan as the GPU ([`run_plan`]) and
//! the same four passes as `filter.wgsl`, in f32 and in the shader's order,
//! each invocation under a copy of lavapipe's loop limiter, so that a plan
//! whose loops the software adapter would cut short fails here too.
//!
//! Layer: kernels (part of `gpu::filter`). Imports its parent module and
//! `gpu::context`.

use super::plan::{run_plan, Batch, JobDesc, ModelDesc};
use super::{FilterConfig, FilterStats, PackedFilter, RunInput, LAVAPIPE_LOOP_LIMIT, WG};
use crate::gpu::context::{twin_buffer_budget, GpuError};

/// CPU twin of `filter.wgsl`: the same plan and the same passes in f32, each
/// invocation under lavapipe's loop limiter (invocations are followed one by
/// one, where lavapipe runs SIMD groups of them whose loops count together).
/// `cfg.max_buffer_bytes` (default 256 MiB) stands in for the binding limit.
pub fn run_filters_twin(
    models: &[PackedFilter],
    runs: &[RunInput],
    cfg: &FilterConfig,
) -> Result<Vec<Vec<f32>>, GpuError> {
    twin_counted(models, runs, cfg).map(|run| run.outputs)
}

/// What the twin computed and how far its loops went (the counts are read
/// by the tests, which check the plan's loop bound against them).
#[cfg_attr(not(test), expect(dead_code, reason = "the counts are read by the tests only"))]
pub(super) struct CountedRun {
    /// Output `[model * R + run]`, as [`run_filters_twin`] returns it.
    pub(super) outputs: Vec<Vec<f32>>,
    /// The plan's counts (no device traffic).
    pub(super) stats: FilterStats,
    /// The most loop passes any one invocation made.
    pub(super) peak_passes: u64,
}

/// The twin, counting loop passes.
pub(super) fn twin_counted(
    models: &[PackedFilter],
    runs: &[RunInput],
    cfg: &FilterConfig,
) -> Result<CountedRun, GpuError> {
    let budget = twin_buffer_budget(cfg.max_buffer_bytes);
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
    let (outputs, stats) = run_plan(models, runs, cfg, budget, &mut exec)?;
    Ok(CountedRun {
        outputs,
        stats,
        peak_passes: peak,
    })
}

/// The twin's copy of one invocation's limiter.
pub(super) struct Limiter {
    /// Loop passes left before lavapipe would leave every loop.
    left: u64,
}

impl Limiter {
    pub(super) fn new() -> Limiter {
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
pub(super) fn counted(lim: &mut Limiter, n: usize, inner: u64, mut body: impl FnMut(&mut Limiter, usize)) {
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
