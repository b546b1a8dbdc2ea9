//! `fleetgeom bench`: our kernels and the peers a user would otherwise write
//! (numpy, scipy), side by side on the same data in the same run, with
//! medians and ratios. Absolute times on shared machines are noisy; the
//! ratios are what to quote.

use crate::ident::{fit_segments, Poly, Segment, Structure};
use crate::rng::Rng;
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

/// Data of the reference benchmark shape: a stable 3 x 3 ARX(10, 10, 1)
/// driven by white noise, plus a little output noise.
pub fn arx_data(n: usize, seed: u64) -> Segment {
    let mut r = Rng::new(seed);
    let (ny, nu, na, nb) = (3, 3, 10, 10);
    let poly = Poly {
        ny,
        nu,
        a: (0..na)
            .map(|k: i32| (0..ny * ny).map(|_| 0.5f64.powi(k + 2) * r.normal()).collect())
            .collect(),
        b: (0..nb).map(|_| (0..ny * nu).map(|_| r.normal()).collect()).collect(),
        b_first_lag: 1,
    };
    let u: Vec<Vec<f64>> = (0..nu).map(|_| (0..n).map(|_| r.normal()).collect()).collect();
    let ur: Vec<&[f64]> = u.iter().map(|c| c.as_slice()).collect();
    let mut y = poly.simulate(&ur);
    y.iter_mut().flatten().for_each(|v| *v += 0.1 * r.normal());
    Segment { y, u }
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
    std::fs::create_dir_all(scratch).map_err(|e| e.to_string())?;
    let path = scratch.join("fleetgeom-bench-arx.f64");
    let bytes: Vec<u8> = seg
        .y
        .iter()
        .chain(&seg.u)
        .flat_map(|c| c.iter().flat_map(|v| v.to_le_bytes()))
        .collect();
    std::fs::write(&path, bytes).map_err(|e| e.to_string())?;
    let out = Command::new("python3")
        .args([
            "-c",
            NUMPY_FIT,
            &n.to_string(),
            &reps.to_string(),
            &path.display().to_string(),
        ])
        .output()
        .map_err(|e| format!("python3 not available ({e})"))?;
    let _ = std::fs::remove_file(&path);
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(format!(
            "python3 with numpy failed: {}",
            err.lines().last().unwrap_or("")
        ));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| e.to_string())
}
