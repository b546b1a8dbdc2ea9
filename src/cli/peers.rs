//! The cases of `fleetgeom bench`: our kernels and the peers a user would otherwise write
//! (numpy, scipy), side by side on the same data in the same run, with
//! medians and ratios. Absolute times on shared machines are noisy; the
//! ratios are what to quote.

use fleetgeom::ident::{fit_segments, Poly, Segment, Structure};
use fleetgeom::rng::Rng;
use fleetgeom::synthetic::{arx_data, stable_siso};
use serde::Serialize;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct Case {
    pub name: String,
    pub size: String,
    pub ours: String,
    pub ours_median_s: f64,
    pub peer: Option<String>,
    pub peer_median_s: Option<f64>,
    /// Peer time / our time (above 1: we are faster).
    pub speedup: Option<f64>,
    pub note: String,
}

/// Median wall time of `reps` runs of `f`.
pub fn median_time(reps: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

const NUMPY_FIT: &str = r#"
import sys, time, json
import numpy as np
n, reps, path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
z = np.fromfile(path, dtype=np.float64).reshape(6, n)
y, u = z[:3], z[3:]
na = nb = 10
m = max(na, nb)
def build():
    cols = [-y[:, m - k:n - k] for k in range(1, na + 1)] + [u[:, m - k:n - k] for k in range(1, nb + 1)]
    return np.vstack(cols).T, y[:, m:].T
def lstsq():
    phi, yy = build()
    return np.linalg.lstsq(phi, yy, rcond=None)[0]
def gram_chol():
    phi, yy = build()
    g = phi.T @ phi
    c = np.linalg.cholesky(g)
    return np.linalg.solve(c.T, np.linalg.solve(c, phi.T @ yy))
def med(f):
    t = []
    for _ in range(reps):
        s = time.perf_counter(); f(); t.append(time.perf_counter() - s)
    return sorted(t)[len(t) // 2]
print(json.dumps({"numpy": np.__version__, "lstsq": med(lstsq), "gram_chol": med(gram_chol), "build": med(build)}))
"#;

/// Our ARX(10,10,1) fit of 3 x 3 data against numpy's regressor build +
/// `lstsq` and regressor build + Gram + Cholesky, on the same samples.
pub fn fit_vs_numpy(n: usize, reps: usize, scratch: &Path) -> Vec<Case> {
    let seg = arx_data(n, 1);
    let structure = Structure::arx_scalar(3, 3, 10, 10, 1);
    let ours = median_time(reps, || {
        let f = fit_segments(std::slice::from_ref(&seg), &structure, 0.0).expect("fit");
        std::hint::black_box(f);
    });
    let size = format!("N = {n}, 3 in x 3 out, na = nb = 10, nk = 1 (60 regressors per output)");
    let peer = run_numpy(&seg, n, reps.min(3), scratch);
    let mut cases = Vec::new();
    let ours_name = "fleetgeom fit_segments (standardise + structured Gram + faer Cholesky)".to_string();
    match peer {
        Ok(v) => {
            let version = v["numpy"].as_str().unwrap_or("?").to_string();
            for (key, label) in [
                ("lstsq", "regressor build + lstsq (gelsd)"),
                ("gram_chol", "regressor build + Gram + Cholesky"),
            ] {
                let t = v[key].as_f64();
                cases.push(Case {
                    name: format!("ARX fit vs numpy {label}"),
                    size: size.clone(),
                    ours: ours_name.clone(),
                    ours_median_s: ours,
                    peer: Some(format!("numpy {version} {label}")),
                    peer_median_s: t,
                    speedup: t.map(|t| t / ours),
                    note: String::new(),
                });
            }
        }
        Err(why) => cases.push(Case {
            name: "ARX fit".into(),
            size,
            ours: ours_name,
            ours_median_s: ours,
            peer: None,
            peer_median_s: None,
            speedup: None,
            note: format!("numpy peer not run: {why}"),
        }),
    }
    cases
}

fn run_numpy(seg: &Segment, n: usize, reps: usize, scratch: &Path) -> Result<serde_json::Value, String> {
    let bytes: Vec<u8> = seg
        .y
        .iter()
        .chain(&seg.u)
        .flat_map(|c| c.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    run_python(NUMPY_FIT, &[n, reps], &bytes, "fleetgeom-bench-arx.f64", scratch)
}

/// Runs a peer script under python3, with this binary's allocator policy,
/// on `bytes` written to a scratch file whose path follows `args`; returns
/// the JSON it prints.
fn run_python(
    script: &str,
    args: &[usize],
    bytes: &[u8],
    file: &str,
    scratch: &Path,
) -> Result<serde_json::Value, String> {
    let path = scratch.join(file);
    std::fs::create_dir_all(scratch)
        .and_then(|_| std::fs::write(&path, bytes))
        .map_err(|e| e.to_string())?;
    let mut argv: Vec<std::ffi::OsString> = args.iter().map(|v| v.to_string().into()).collect();
    argv.push(path.clone().into());
    let out = python_json(script, &argv);
    let _ = std::fs::remove_file(&path);
    out
}

/// Runs a peer script under python3 with this binary's allocator policy and
/// `args`; returns the JSON it prints.
pub fn python_json(script: &str, args: &[std::ffi::OsString]) -> Result<serde_json::Value, String> {
    let out = Command::new("python3")
        .envs(crate::cli::alloc::env())
        .args(["-c", script])
        .args(args)
        .output();
    let out = out.map_err(|e| format!("python3 not available ({e})"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(format!("python3 peer failed: {}", err.lines().last().unwrap_or("")));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("python3 peer output: {e}"))
}

const SCIPY_LFILTER: &str = r#"
import sys, time, json
import numpy as np, scipy
from scipy.signal import lfilter
ch, n, order, reps, path = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
raw = np.fromfile(path, dtype=np.float64)
x = raw[:ch * n].reshape(ch, n)
coef = raw[ch * n:].reshape(ch, 2 * order + 1)
b = coef[:, :order + 1]
a = np.hstack([np.ones((ch, 1)), coef[:, order + 1:]])
def run():
    return [lfilter(b[k], a[k], x[k]) for k in range(ch)]
t = []
for _ in range(reps):
    s = time.perf_counter(); run(); t.append(time.perf_counter() - s)
print(json.dumps({"scipy": scipy.__version__, "median_s": sorted(t)[len(t) // 2]}))
"#;

/// Our CPU filter bank (eight interleaved lanes, rayon) against scipy
/// `lfilter` channel by channel, same data and coefficients: one row with
/// fresh outputs per call, as `lfilter` allocates them, and one with outputs
/// written into the buffers of the previous call, as chunked callers do
/// (`lfilter` has no output argument, so its time is the same in both).
pub fn filter_vs_scipy(channels: usize, n: usize, order: usize, reps: usize, scratch: &Path) -> Vec<Case> {
    use fleetgeom::kernel::siso_filters::{filter_pairs, filter_pairs_into};
    let mut r = Rng::new(5);
    let filters: Vec<_> = (0..channels).map(|_| stable_siso(order, &mut r)).collect();
    let data: Vec<Vec<f64>> = (0..channels).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
    let inputs: Vec<&[f64]> = data.iter().map(|d| d.as_slice()).collect();
    let pairs: Vec<(usize, usize)> = (0..channels).map(|k| (k, k)).collect();
    let fresh = median_time(reps, || {
        std::hint::black_box(filter_pairs(&filters, &inputs, &pairs));
    });
    let mut out = filter_pairs(&filters, &inputs, &pairs);
    let reused = median_time(reps, || {
        filter_pairs_into(&filters, &inputs, &pairs, &mut out);
        std::hint::black_box(&out);
    });
    drop(out);
    let (peer, note) = match run_scipy(&data, &filters, order, reps.min(3), scratch) {
        Ok(v) => (Some(v), String::new()),
        Err(e) => (None, e),
    };
    let case = |what: &str, function: &str, ours: f64| {
        let peer_s = peer.as_ref().and_then(|v| v["median_s"].as_f64());
        Case {
            name: format!("filter bank vs scipy lfilter ({what})"),
            size: format!("{channels} channels x {n} samples, order {order}"),
            ours: format!(
                "fleetgeom {function} (8 lanes, rayon): {:.0} M channel-samples/s",
                (channels * n) as f64 / ours / 1e6
            ),
            ours_median_s: ours,
            peer: peer.as_ref().map(|v| {
                format!(
                    "scipy {} signal.lfilter per channel (allocates its outputs; same allocator policy)",
                    v["scipy"].as_str().unwrap_or("?")
                )
            }),
            peer_median_s: peer_s,
            speedup: peer_s.map(|t| t / ours),
            note: note.clone(),
        }
    };
    vec![
        case("fresh outputs", "filter_pairs", fresh),
        case("reused outputs", "filter_pairs_into", reused),
    ]
}

/// scipy's median time over the same data and coefficients, as JSON.
fn run_scipy(
    data: &[Vec<f64>],
    filters: &[fleetgeom::kernel::siso_filters::Siso],
    order: usize,
    reps: usize,
    scratch: &Path,
) -> Result<serde_json::Value, String> {
    let mut bytes: Vec<u8> = data.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    for f in filters {
        bytes.extend(f.b.iter().chain(&f.a).flat_map(|v| v.to_le_bytes()));
    }
    let (channels, n) = (data.len(), data.first().map_or(0, |d| d.len()));
    run_python(
        SCIPY_LFILTER,
        &[channels, n, order, reps],
        &bytes,
        "fleetgeom-bench-lfilter.f64",
        scratch,
    )
}

const SCIPY_FIR: &str = r#"
import sys, time, json
import numpy as np, scipy
from scipy.signal import oaconvolve
ny, nu, taps, lead, n, reps = (int(v) for v in sys.argv[1:7])
path = sys.argv[7]
raw = np.fromfile(path, dtype=np.float64)
u = raw[:nu * n].reshape(nu, n)
b = raw[nu * n:].reshape(ny, nu, taps)
def run():
    return [sum(oaconvolve(u[j], b[i, j])[lead:lead + n] for j in range(nu)) for i in range(ny)]
t = []
for _ in range(reps):
    s = time.perf_counter(); run(); t.append(time.perf_counter() - s)
print(json.dumps({"scipy": scipy.__version__, "median_s": sorted(t)[len(t) // 2]}))
"#;

/// A model run as the nightly job does it: a two-sided FIR on the chainage
/// grid (3 outputs, 6 inputs, 241 taps, 120 ahead), through
/// `CpuBackend::run_filters`, against scipy's overlap-add FFT convolution
/// (`oaconvolve`, the fast way to apply a long FIR there) summed over inputs.
pub fn model_vs_scipy(n: usize, reps: usize, scratch: &Path) -> Case {
    use fleetgeom::compute::{Backend, CpuBackend, Filter};
    use fleetgeom::kernel::Signals;
    let (ny, nu, taps, lead) = (3usize, 6usize, 241usize, 120usize);
    let mut r = Rng::new(9);
    let poly = Poly {
        ny,
        nu,
        a: vec![],
        b: (0..taps).map(|_| (0..ny * nu).map(|_| r.normal()).collect()).collect(),
        b_first_lag: -(lead as i64),
    };
    let u = Signals::from_channels((0..nu).map(|_| (0..n).map(|_| r.normal()).collect())).expect("equal lengths");
    let bank = [Filter { poly, reverse: false }];
    let ours = median_time(reps, || {
        std::hint::black_box(CpuBackend.run_filters(&bank, &[&u]).expect("cpu filter"));
    });
    let mut bytes: Vec<u8> = u.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    for i in 0..ny {
        for j in 0..nu {
            bytes.extend(bank[0].poly.b.iter().flat_map(|bk| bk[i * nu + j].to_le_bytes()));
        }
    }
    let peer = run_python(
        SCIPY_FIR,
        &[ny, nu, taps, lead, n, reps.min(3)],
        &bytes,
        "fleetgeom-bench-fir.f64",
        scratch,
    );
    let peer_s = peer.as_ref().ok().and_then(|v| v["median_s"].as_f64());
    Case {
        name: "model run vs scipy oaconvolve".into(),
        size: format!("{n} samples, two-sided FIR, {ny} outputs x {nu} inputs x {taps} taps"),
        ours: format!(
            "fleetgeom CpuBackend::run_filters (overlap-save FFT, kernel::fft_fir): {:.1} M samples/s",
            n as f64 / ours / 1e6
        ),
        ours_median_s: ours,
        peer: peer.as_ref().ok().map(|v| {
            format!(
                "scipy {} signal.oaconvolve per input and output, summed",
                v["scipy"].as_str().unwrap_or("?")
            )
        }),
        peer_median_s: peer_s,
        speedup: peer_s.map(|t| t / ours),
        note: peer.err().unwrap_or_default(),
    }
}

/// Gram build and filter bank, CPU backend against another backend (the
/// GPU), same data in the same run; `speedup` is CPU time / other time.
/// `copy_bytes_per_s`, the device's copy-kernel bandwidth measured in the
/// same run, turns each row's bytes per second into a share of it.
pub fn backend_cases(
    other: &dyn fleetgeom::compute::Backend,
    sizes: &[usize],
    models: &[usize],
    reps: usize,
    copy_bytes_per_s: Option<f64>,
) -> Vec<Case> {
    use fleetgeom::compute::{Backend, CellSegment, CpuBackend, Filter};
    use fleetgeom::kernel::Signals;
    let rate = |bytes: f64, s: f64| {
        let r = bytes / s;
        match copy_bytes_per_s {
            Some(c) => format!("{:.2} GB/s, {:.0} % of the copy kernel's", r / 1e9, 100.0 * r / c),
            None => format!("{:.2} GB/s", r / 1e9),
        }
    };
    let mut cases = Vec::new();
    for &n in sizes {
        let seg = arx_data(n, 2);
        let z: Vec<&[f64]> = seg.y.iter().chain(&seg.u).map(|c| c.as_slice()).collect();
        let segs = [CellSegment { cell: 0, z: z.clone() }];
        let cpu = median_time(reps, || {
            std::hint::black_box(CpuBackend.gram_cells(&segs, 6, 10, 1).expect("cpu gram"));
        });
        let gpu = median_time(reps, || {
            std::hint::black_box(other.gram_cells(&segs, 6, 10, 1).expect("gram"));
        });
        cases.push(Case {
            name: "Gram build (6 channels, lags 0..10)".into(),
            size: format!("{n} samples"),
            ours: format!(
                "{}: {:.1} M samples/s, f32 input read at {}",
                other.describe(),
                n as f64 / gpu / 1e6,
                rate((n * 24) as f64, gpu)
            ),
            ours_median_s: gpu,
            peer: Some(format!(
                "{}: {:.1} M samples/s",
                CpuBackend.describe(),
                n as f64 / cpu / 1e6
            )),
            peer_median_s: Some(cpu),
            speedup: Some(cpu / gpu),
            note: String::new(),
        });
        let fit =
            fleetgeom::ident::fit_segments(std::slice::from_ref(&seg), &Structure::arx_scalar(3, 3, 10, 10, 1), 0.0)
                .expect("fit");
        for &k in models {
            let bank: Vec<Filter> = (0..k)
                .map(|i| Filter {
                    poly: fit.poly.clone(),
                    reverse: i % 2 == 1,
                })
                .collect();
            let u = Signals::from_channels(seg.u.clone()).expect("equal lengths");
            let cpu = median_time(reps, || {
                std::hint::black_box(CpuBackend.run_filters(&bank, &[&u]).expect("cpu filter"));
            });
            let gpu = median_time(reps, || {
                std::hint::black_box(other.run_filters(&bank, &[&u]).expect("filter"));
            });
            let samples = (n * k) as f64;
            cases.push(Case {
                name: "filter bank, 3x3 ARX(10,10,1)".into(),
                size: format!("{k} models x {n} samples"),
                // f32 inputs (3 channels) read once, every model's 3 outputs written.
                ours: format!(
                    "{}: {:.1} M model-samples/s, data moved at {}",
                    other.describe(),
                    samples / gpu / 1e6,
                    rate((n * 12 + n * k * 12) as f64, gpu)
                ),
                ours_median_s: gpu,
                peer: Some(format!(
                    "{}: {:.1} M model-samples/s",
                    CpuBackend.describe(),
                    samples / cpu / 1e6
                )),
                peer_median_s: Some(cpu),
                speedup: Some(cpu / gpu),
                note: String::new(),
            });
        }
    }
    cases
}

/// A recording's length in km of chainage, first sample to last: the km
/// every throughput case of a fleet divides by.
pub fn recording_km(r: &fleetgeom::data::Recording) -> f64 {
    (r.x[r.x.len() - 1] - r.x[0]) / 1000.0
}

/// Every f64 column of a recording (time, chainages, speed, accelerations,
/// truth).
fn columns(r: &fleetgeom::data::Recording) -> impl Iterator<Item = &Vec<f64>> {
    let truth = r
        .truth
        .iter()
        .flat_map(|t| [&t.lat_left, &t.lat_right, &t.vert_left, &t.vert_right]);
    [&r.t, &r.x, &r.speed]
        .into_iter()
        .chain(r.x_reported.iter())
        .chain(r.acc.values())
        .chain(truth)
}

/// The sum of a column, eight running sums apart so that the loop is
/// limited by memory, not by the latency of one chain of additions.
fn column_sum(c: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let chunks = c.chunks_exact(8);
    let rest: f64 = chunks.remainder().iter().sum();
    for ch in chunks {
        for (a, v) in acc.iter_mut().zip(ch) {
            *a += v;
        }
    }
    acc.iter().sum::<f64>() + rest
}

/// Nightly-job and refit throughput on a given fleet and bank, for each
/// backend: km of recordings per second for the whole night, and samples
/// per second for the refit's one-pass per-cell Grams.
pub fn fleet_cases(fleet: &Path, bank: &Path, backends: &[&dyn fleetgeom::compute::Backend]) -> Vec<Case> {
    use fleetgeom::banks::refit::{cell_grams, load_bank};
    use fleetgeom::data::{read_recording, scan_fleet, FleetFilter, Projection};
    use fleetgeom::nightly::{nightly_throughput, NightlyConfig, NightlyParams};
    use rayon::prelude::*;
    let mut cases = Vec::new();
    let Ok(scan) = scan_fleet(fleet, &FleetFilter::default()) else {
        return cases;
    };
    let recs: Vec<(String, fleetgeom::data::Recording)> = scan
        .entries
        .iter()
        .filter_map(|e| {
            read_recording(&e.path, Projection::All)
                .ok()
                .map(|r| (e.run_id.clone(), r))
        })
        .collect();
    let km: f64 = recs.iter().map(|(_, r)| recording_km(r)).sum();
    let lb = load_bank(bank).ok();
    for b in backends {
        let scratch = std::env::temp_dir().join(format!("fleetgeom-bench-nightly-{}", std::process::id()));
        let cfg = NightlyConfig {
            network: None,
            fleet: fleet.to_path_buf(),
            bank: bank.to_path_buf(),
            out: scratch.clone(),
            filter: FleetFilter::default(),
            limits: None,
            params: NightlyParams::default(),
        };
        if let Ok(t) = nightly_throughput(&cfg, *b) {
            cases.push(Case {
                name: "nightly job (scan to report)".into(),
                size: format!("{} runs, {:.1} km, {} nights", t.runs, km, t.nights),
                ours: format!(
                    "{}: {:.2} km/s, {:.1} runs/s",
                    b.describe(),
                    km / t.seconds,
                    t.runs_per_s
                ),
                ours_median_s: t.seconds,
                peer: None,
                peer_median_s: None,
                speedup: None,
                note: String::new(),
            });
        }
        let _ = std::fs::remove_dir_all(&scratch);
    }
    if let Some(lb) = &lb {
        let with_truth: Vec<(String, fleetgeom::data::Recording)> =
            recs.iter().filter(|(_, r)| r.truth.is_some()).cloned().collect();
        // the refit reads the runs with truth only
        let samples: usize = with_truth.iter().map(|(_, r)| r.len()).sum();
        let s = median_time(3, || {
            std::hint::black_box(cell_grams(lb, &with_truth).ok());
        });
        // What "at memory speed" means here, in the same run: every value
        // of the same recordings read once, on every core.
        let values: usize = with_truth.iter().flat_map(|(_, r)| columns(r)).map(Vec::len).sum();
        let read_s = median_time(3, || {
            let sum: f64 = with_truth
                .par_iter()
                .map(|(_, r)| columns(r).map(|c| column_sum(c)).sum::<f64>())
                .sum();
            std::hint::black_box(sum);
        });
        let m0 = &lb.models[0];
        cases.push(Case {
            name: "bank refit: per-cell Grams, one pass".into(),
            size: format!("{} cells, {}, {samples} samples", lb.models.len(), m0.describe()),
            ours: format!(
                "CPU f64 on any device: {:.2} M samples/s (channel transforms and resampling included)",
                samples as f64 / s / 1e6
            ),
            ours_median_s: s,
            peer: Some(format!(
                "one read of the same recordings in memory ({} f64 columns summed, every core): {:.1} M samples/s",
                values / samples.max(1),
                samples as f64 / read_s / 1e6
            )),
            peer_median_s: Some(read_s),
            speedup: Some(read_s / s),
            note: "the ratio is the share of memory speed the pass reaches".into(),
        });
    }
    cases
}
