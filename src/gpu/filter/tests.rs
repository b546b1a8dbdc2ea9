//! Tests of the filter bank: the reference against analytic responses, the
//! twin against the reference, the GPU against both, and the plan's loop
//! counts against the adapter's own limiter.

use super::plan::{free_responses, plan_groups, LoopDims};
use super::twin::{counted, twin_counted, Limiter};
use super::*;
use crate::gpu::context::test_context;
use crate::rng::Rng;

/// A stable MIMO ARX model: A(q) lower triangular, so det A(q) is the
/// product of its diagonal polynomials, each built from sections with
/// poles of radius < 0.9 (stable by construction).
fn stable_model(rng: &mut Rng, ny: usize, nu: usize, na: usize, nb: usize, lag: i32) -> PackedFilter {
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
    PackedFilter {
        ny,
        nu,
        a,
        na,
        b,
        b_first_lag: lag,
        reverse: rng.uniform() < 0.5,
    }
}

fn random_bank(rng: &mut Rng, nu: usize, count: usize) -> Vec<PackedFilter> {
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
fn ar_gain(m: &PackedFilter) -> f64 {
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
fn assert_series(what: &str, got: &[f32], want: &[f64], model: &PackedFilter, rel: f64) {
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
    let m = PackedFilter {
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
    let fir = PackedFilter {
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
    let m = PackedFilter {
        ny: 1,
        nu: 1,
        a: vec![-1.2, 0.5],
        na: 2,
        b: vec![],
        b_first_lag: 0,
        reverse: false,
    };
    let free = free_responses(&m, 4);
    let (h, mm) = (&free.h, &free.transition);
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
        let twin = run_filters_twin(&models, &runs, &cfg).expect("valid");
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
        let r = run_filters_twin(&[bad], &[ok], &FilterConfig::default());
        assert!(matches!(r, Err(GpuError::InvalidInput(_))), "{r:?}");
    }
    let r = run_filters_twin(&[m, bad_nu], &[ok], &FilterConfig::default());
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
        let (gpu, stats) = run_filters_with(&ctx, &models, &runs, &cfg).expect("gpu run");
        assert!(stats.batches > 2, "{stats:?}");
        let twin = run_filters_twin(&models, &runs, &cfg).expect("valid");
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
    let (gpu, stats) = run_filters_with(&ctx, &models, &runs, &cfg).expect("gpu run");
    assert!(stats.batches > 4, "{stats:?}");
    assert!(stats.peak_device_bytes <= 9 * cap, "{stats:?}");
    for (k, m) in models.iter().enumerate() {
        for (r, run) in runs.iter().enumerate() {
            let want = filter_ref(m, run).expect("valid");
            assert_series(&format!("model {k} run {r}"), &gpu[k * runs.len() + r], &want, m, 1e-6);
        }
    }
    let (empty, st) = run_filters_with(&ctx, &models, &[], &cfg).expect("no runs");
    assert!(empty.is_empty() && st.batches == 0);
}

/// A 3 x 3 ARX model like issue 16's fitted ones: stable sections of
/// radius up to 0.97, across several orders.
fn high_order(rng: &mut Rng, na: usize, nb: usize, reverse: bool) -> PackedFilter {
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
        let run = twin_counted(&models, &runs, &cfg).expect("valid");
        let (y, stats, peak) = (&run.outputs, run.stats, run.peak_passes);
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
        let why = fits_loop_budget(&bad).expect_err("over the budget").to_string();
        assert!(why.contains("loop passes"), "{why}");
        let u = vec![0.0f32; 6 * 10];
        let run = RunInput {
            data: &u[..bad.nu * 10],
            len: 10,
        };
        let r = run_filters_twin(&[bad], &[run], &FilterConfig::default());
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
    let deep = PackedFilter {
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
    let twin = run_filters_twin(&models, &runs, &FilterConfig::default()).expect("valid");
    let gpu = test_context().map(|ctx| run_filters_with(&ctx, &models, &runs, &FilterConfig::default()));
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
    let models: Vec<PackedFilter> = [(10, 10, true), (20, 20, true), (20, 20, false), (15, 3, false)]
        .iter()
        .map(|&(na, nb, rev)| high_order(&mut rng, na, nb, rev))
        .collect();
    let data = random_runs(&mut rng, 3, &[60_000, 999]);
    let runs = inputs(&data, 3);
    let cfg = FilterConfig {
        window_len: Some(20_000),
        ..FilterConfig::default()
    };
    let (gpu, stats) = run_filters_with(&ctx, &models, &runs, &cfg).expect("gpu run");
    assert!(stats.chunks > 1000 && stats.batches >= 6, "{stats:?}");
    assert!(stats.loop_passes <= LOOP_BUDGET, "{stats:?}");
    let twin = run_filters_twin(&models, &runs, &cfg).expect("valid");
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
    let mut models: Vec<PackedFilter> = (0..2).map(|_| stable_model(&mut rng, 3, nu, 10, 20, 1)).collect();
    models.extend((0..2).map(|_| stable_model(&mut rng, 3, nu, 0, 81, -40)));
    let data = random_runs(&mut rng, nu, &[1 << 17; 4]);
    let runs = inputs(&data, nu);
    let cfg = FilterConfig::default();
    run_filters_with(&ctx, &models, &runs, &cfg).expect("warm-up");
    let start = std::time::Instant::now();
    let (_, stats) = run_filters_with(&ctx, &models, &runs, &cfg).expect("gpu run");
    let secs = start.elapsed().as_secs_f64();
    let samples = (models.len() * runs.len() * (1 << 17)) as f64;
    let cpu = std::time::Instant::now();
    run_filters_twin(&models, &runs, &cfg).expect("twin");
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
