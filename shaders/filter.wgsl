// Bank of MIMO ARX / FIR filters applied to many runs at once.
//
//   y(t) = -sum_{k=1}^{na} A_k y(t-k) + sum_j B_j u(t - b_first_lag - j)
//
// Each job is one model on one window of one run, in filter time (the host
// has already reversed the input of time-reversed models). A job's window is
// cut into chunks of chunk_len samples, and four passes compute it, exact for
// a linear recurrence:
//   inputs:     per sample, the input terms sum_j B_j u(...) (all a FIR
//               model needs);
//   zero_state: per chunk, the AR recursion over them from zero state;
//   carry:      per job, the true state at each chunk start, sequentially:
//               x_{q+1} = M x_q + (end state of chunk q's zero-state output),
//               where column s of M is the end state of the free response to
//               unit initial state s (precomputed on the host, f64 -> f32);
//   correct:    per sample, y += sum_s x_q[s] h_s(tau), h_s the free response.
// State index s = l * ny + o stands for y(t0 - 1 - l)[o].
//
// Loop budget: lavapipe (the software adapter) gives one invocation 65535
// passes through its loops, all loops together, and then silently leaves
// them: an invocation that filters a whole chunk of a high-order model
// stopped part-way and left the rest of the chunk at zero (issue 16). So each
// invocation handles one item (no grid-stride loops) and the host plans chunk
// and window lengths that keep every entry point's passes below half that
// cap (`LoopDims` in src/gpu/filter/plan.rs counts them as lavapipe does).
// The CPU twin in src/gpu/filter/twin.rs follows these loops and the limiter.

struct Params {
    jobs: u32,
    chunks: u32,
    chunk_len: u32,
    pad: u32,
}

struct Model {
    ny: u32,
    nu: u32,
    na: u32,
    nb: u32,
    b_first_lag: i32,
    a_off: u32,   // A_k[o][p] at a_off + ((k - 1) * ny + o) * ny + p
    b_off: u32,   // B_j[o][i] at b_off + (j * ny + o) * nu + i
    h_off: u32,   // h_s(tau)[o] at h_off + (s * chunk_len + tau) * ny + o
    m_off: u32,   // M[s'][s] at m_off + s * ny * na + s' (column-major)
}

struct Job {
    model: u32,
    in_off: u32,  // input of filter time in_lo (relative to the window) starts here
    in_lo: i32,
    in_hi: i32,   // input outside in_lo .. in_hi is zero
    len: u32,
    out_off: u32,
    state_off: u32,  // ny * na floats per chunk; the host writes chunk 0's
    nchunks: u32,
}

const WG: u32 = 64u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> models: array<Model>;
@group(0) @binding(2) var<storage, read> jobs: array<Job>;
@group(0) @binding(3) var<storage, read> chunks: array<vec2<u32>>;  // (job, chunk)
@group(0) @binding(4) var<storage, read> coef: array<f32>;
@group(0) @binding(5) var<storage, read> input: array<f32>;
@group(0) @binding(6) var<storage, read_write> output: array<f32>;
@group(0) @binding(7) var<storage, read_write> states: array<f32>;

// sum_j B_j u(t - b_first_lag - j), output o, zero outside the input.
fn drive(m: Model, job: Job, t: u32, o: u32) -> f32 {
    var acc = 0.0;
    for (var j = 0u; j < m.nb; j++) {
        let ti = i32(t) - m.b_first_lag - i32(j);
        if (ti >= job.in_lo && ti < job.in_hi) {
            let base = job.in_off + u32(ti - job.in_lo) * m.nu;
            let cb = m.b_off + (j * m.ny + o) * m.nu;
            for (var i = 0u; i < m.nu; i++) {
                acc += coef[cb + i] * input[base + i];
            }
        }
    }
    return acc;
}

// One thread per sample slot: the input terms of every model.
@compute @workgroup_size(64)
fn inputs(@builtin(global_invocation_id) gid: vec3<u32>) {
    let g = gid.x;
    if (g >= p.chunks * p.chunk_len) {
        return;
    }
    let ch = chunks[g / p.chunk_len];
    let job = jobs[ch.x];
    let m = models[job.model];
    let t = ch.y * p.chunk_len + g % p.chunk_len;
    if (t < job.len) {
        for (var o = 0u; o < m.ny; o++) {
            output[job.out_off + t * m.ny + o] = drive(m, job, t, o);
        }
    }
}

// ARX models: one thread per chunk, the recursion from zero state over the
// input terms already in `output`.
@compute @workgroup_size(64)
fn zero_state(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    if (e >= p.chunks) {
        return;
    }
    let ch = chunks[e];
    let job = jobs[ch.x];
    let m = models[job.model];
    if (m.na == 0u) {
        return;
    }
    let t0 = ch.y * p.chunk_len;
    let t1 = min(t0 + p.chunk_len, job.len);
    for (var t = t0; t < t1; t++) {
        for (var o = 0u; o < m.ny; o++) {
            var acc = output[job.out_off + t * m.ny + o];
            for (var k = 1u; k <= m.na && k <= t - t0; k++) {
                let base = job.out_off + (t - k) * m.ny;
                let ca = m.a_off + ((k - 1u) * m.ny + o) * m.ny;
                for (var q = 0u; q < m.ny; q++) {
                    acc -= coef[ca + q] * output[base + q];
                }
            }
            output[job.out_off + t * m.ny + o] = acc;
        }
    }
}

// One workgroup per job; lane lid owns the state entries lid, lid + WG, ...
@compute @workgroup_size(64)
fn carry(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let jb = wg.x;
    if (jb >= p.jobs) {
        return;
    }
    let job = jobs[jb];
    let m = models[job.model];
    let ns = m.ny * m.na;
    for (var q = 0u; q + 1u < job.nchunks; q++) {
        let cur = job.state_off + q * ns;
        for (var s2 = lid; s2 < ns; s2 += WG) {
            let l = s2 / m.ny;
            let o = s2 % m.ny;
            let tend = q * p.chunk_len + p.chunk_len - 1u - l;
            var acc = output[job.out_off + tend * m.ny + o];
            for (var s = 0u; s < ns; s++) {
                acc += coef[m.m_off + s * ns + s2] * states[cur + s];
            }
            states[cur + ns + s2] = acc;
        }
        storageBarrier();
    }
}

@compute @workgroup_size(64)
fn correct(@builtin(global_invocation_id) gid: vec3<u32>) {
    let g = gid.x;
    if (g >= p.chunks * p.chunk_len) {
        return;
    }
    let ch = chunks[g / p.chunk_len];
    let tau = g % p.chunk_len;
    let job = jobs[ch.x];
    let m = models[job.model];
    let t = ch.y * p.chunk_len + tau;
    let ns = m.ny * m.na;
    if (t < job.len && ns > 0u) {
        let st = job.state_off + ch.y * ns;
        for (var o = 0u; o < m.ny; o++) {
            var acc = 0.0;
            for (var s = 0u; s < ns; s++) {
                acc += states[st + s] * coef[m.h_off + (s * p.chunk_len + tau) * m.ny + o];
            }
            output[job.out_off + t * m.ny + o] += acc;
        }
    }
}
