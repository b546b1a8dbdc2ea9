//! Linearised model: eigenmodes and the hunting (critical) speed.
//!
//! Layer: physical models (`vehicle`, `track`, `sim` sit beside the kernels
//! at the bottom: the simulator, not the estimator). May import `track` and
//! the rest of `vehicle`; not `ident` or anything above (tests excepted).

use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{evd_real, evd_scratch, ComputeEigenvectors};
use faer::{Mat, Par};

use super::model::{Inputs, Model, CAR, NB, NQ};
use super::{VehicleError, VehicleParams};

/// One oscillatory eigenmode of the linearised vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct Mode {
    /// Dominant body and motion, e.g. "car body bounce", "bogie 1 yaw".
    pub name: String,
    /// Undamped natural frequency |lambda| / (2 pi), Hz.
    pub freq_hz: f64,
    /// -Re(lambda) / |lambda| (negative when the mode grows).
    pub damping_ratio: f64,
}

/// Parlett-Reinsch balancing (a diagonal similarity, so eigenvalues are
/// unchanged): evens out row and column norms before the QR iterations.
fn balance(a: &mut [f64], n: usize) -> Vec<f64> {
    let mut d = vec![1.0; n];
    for _ in 0..50 {
        let mut done = true;
        for i in 0..n {
            let (mut c, mut r) = (0.0, 0.0);
            for j in 0..n {
                if j != i {
                    c += a[j * n + i].abs();
                    r += a[i * n + j].abs();
                }
            }
            if c == 0.0 || r == 0.0 {
                continue;
            }
            let mut f = 1.0;
            let s = c + r;
            let (mut cc, mut rr) = (c, r);
            while cc < rr / 2.0 {
                cc *= 2.0;
                rr /= 2.0;
                f *= 2.0;
            }
            while cc >= rr * 2.0 {
                cc /= 2.0;
                rr *= 2.0;
                f /= 2.0;
            }
            if (cc + rr) < 0.95 * s {
                done = false;
                d[i] *= f;
                for j in 0..n {
                    a[i * n + j] /= f;
                    a[j * n + i] *= f;
                }
            }
        }
        if done {
            break;
        }
    }
    d
}

/// Speed range searched by [`critical_speed`], m/s.
pub const CRITICAL_SPEED_SEARCH_MPS: f64 = 200.0;

/// Time step used for the creep regularisation of the linearised model, s.
const LIN_DT: f64 = 1e-3;

struct Eig {
    lambda: (f64, f64),
    /// |eigenvector| entries for each coordinate (free ones; others 0).
    q: Vec<(f64, f64)>,
}

fn eigen(params: &VehicleParams, speed: f64, vectors: bool) -> Result<Vec<Eig>, VehicleError> {
    if !(speed.is_finite() && speed >= 0.0) {
        return Err(VehicleError::Invalid {
            field: "speed".into(),
            reason: "must be finite and not negative".into(),
        });
    }
    let model = Model::new(params, 0.0, LIN_DT)?;
    let inp = Inputs {
        speed,
        ..Inputs::default()
    };
    let s0 = model.equilibrium(&inp)?;
    let (act, mut jac) = model.jacobian(&s0, &inp);
    let n = act.len();
    // Balancing also keeps faer's QR iterations from stalling on this
    // badly scaled matrix (seen on manchester1 at 23.5 m/s).
    let d = balance(&mut jac, n);
    let a = Mat::<f64>::from_fn(n, n, |i, j| jac[i * n + j]);
    let (lambda, z) = real_eigen(&a, vectors)?;
    let Some(z) = z else {
        return Ok(lambda.into_iter().map(|lambda| Eig { lambda, q: Vec::new() }).collect());
    };
    Ok(lambda
        .into_iter()
        .zip(z)
        .map(|(lambda, zk)| {
            let mut q = vec![(0.0, 0.0); NQ];
            for (r, &i) in act.iter().enumerate() {
                if i < NQ {
                    q[i] = (d[r] * zk[r].0, d[r] * zk[r].1);
                }
            }
            Eig { lambda, q }
        })
        .collect())
}

/// Eigenvalues of a real matrix, (re, im).
type Values = Vec<(f64, f64)>;
/// Its eigenvectors, one list of (re, im) entries per eigenvalue.
type Vectors = Vec<Vec<(f64, f64)>>;

/// The eigenvalues (re, im) of a real square matrix, and its right
/// eigenvectors when `vectors`, by faer's real eigen-decomposition run
/// sequentially: `Mat::eigen` would follow the process-wide parallelism
/// setting, which other code may change.
fn real_eigen(a: &Mat<f64>, vectors: bool) -> Result<(Values, Option<Vectors>), VehicleError> {
    let par = Par::Seq;
    let n = a.nrows();
    let (mut re, mut im) = (Diag::<f64>::zeros(n), Diag::<f64>::zeros(n));
    let mut u = vectors.then(|| Mat::<f64>::zeros(n, n));
    let right = if vectors {
        ComputeEigenvectors::Yes
    } else {
        ComputeEigenvectors::No
    };
    let mut mem = MemBuffer::new(evd_scratch::<f64>(
        n,
        ComputeEigenvectors::No,
        right,
        par,
        Default::default(),
    ));
    evd_real(
        a.as_ref(),
        re.as_mut(),
        im.as_mut(),
        None,
        u.as_mut().map(|u| u.as_mut()),
        par,
        MemStack::new(&mut mem),
        Default::default(),
    )
    .map_err(|_| VehicleError::Eigen)?;
    let (re, im) = (re.column_vector(), im.column_vector());
    let Some(u) = u else {
        return Ok(((0..n).map(|k| (re[k], im[k])).collect(), None));
    };
    // A complex pair (j, j + 1) comes as the value at j and two real
    // columns: the vectors are u_j + i u_(j+1) and its conjugate.
    let mut lambda = Vec::with_capacity(n);
    let mut z: Vectors = Vec::with_capacity(n);
    let mut j = 0;
    while j < n {
        if im[j] == 0.0 || j + 1 == n {
            lambda.push((re[j], 0.0));
            z.push((0..n).map(|r| (u[(r, j)], 0.0)).collect());
            j += 1;
        } else {
            lambda.push((re[j], im[j]));
            lambda.push((re[j], -im[j]));
            z.push((0..n).map(|r| (u[(r, j)], u[(r, j + 1)])).collect());
            z.push((0..n).map(|r| (u[(r, j)], -u[(r, j + 1)])).collect());
            j += 2;
        }
    }
    Ok((lambda, Some(z)))
}

const MOTION: [&str; 6] = ["longitudinal", "lateral", "bounce", "roll", "pitch", "yaw"];

fn body_name(b: usize) -> String {
    match b {
        CAR => "car body".to_string(),
        1 | 2 => format!("bogie {b}"),
        _ => format!("wheelset {}", b - 2),
    }
}

/// Names a mode by the body and motion holding most kinetic energy; coupled
/// lateral-roll motion of the car body is split by where its roll centre lies.
fn name_mode(q: &[(f64, f64)], mass: &[f64; NQ]) -> String {
    let e: Vec<f64> = (0..NQ).map(|i| mass[i] * (q[i].0 * q[i].0 + q[i].1 * q[i].1)).collect();
    let body = (0..NB)
        .max_by(|&a, &b| {
            let sa: f64 = e[a * 6..a * 6 + 6].iter().sum();
            let sb: f64 = e[b * 6..b * 6 + 6].iter().sum();
            sa.total_cmp(&sb)
        })
        .unwrap_or(CAR);
    let o = body * 6;
    let mut groups = [e[o], e[o + 1] + e[o + 3], e[o + 2], 0.0, e[o + 4], e[o + 5]];
    if body != CAR {
        groups[1] = e[o + 1];
        groups[3] = e[o + 3];
    }
    let m = (0..6).max_by(|&a, &b| groups[a].total_cmp(&groups[b])).unwrap_or(2);
    if body == CAR && m == 1 {
        // Height above the centre of mass of the point without lateral motion.
        let (yr, yi) = q[o + 1];
        let (pr, pi) = q[o + 3];
        let den = pr * pr + pi * pi;
        let h = if den > 0.0 {
            (yr * pr + yi * pi) / den
        } else {
            f64::INFINITY
        };
        // Lower sway rolls about a point below the centre of mass, upper sway
        // about one above it.
        return if h < 0.0 {
            "car body lateral (lower sway)".to_string()
        } else {
            "car body roll (upper sway)".to_string()
        };
    }
    if body == 1 || body == 2 {
        // Both bogies alike: say whether they move in phase.
        let (i1, i2) = (6 + m, 12 + m);
        if e[i1].min(e[i2]) > 0.5 * e[i1].max(e[i2]) {
            let dot = q[i1].0 * q[i2].0 + q[i1].1 * q[i2].1;
            let phase = if dot >= 0.0 { "in phase" } else { "anti-phase" };
            return format!("bogies {} ({phase})", MOTION[m]);
        }
    }
    format!("{} {}", body_name(body), MOTION[m])
}

/// Oscillatory modes of the vehicle linearised about static equilibrium on
/// perfect track at `speed_mps`, sorted by frequency.
pub fn modes(params: &VehicleParams, speed_mps: f64) -> Result<Vec<Mode>, VehicleError> {
    let mass = Model::new(params, 0.0, LIN_DT)?.mass;
    let mut out: Vec<Mode> = eigen(params, speed_mps, true)?
        .into_iter()
        .filter(|e| e.lambda.1 > 1e-6 * e.lambda.0.hypot(e.lambda.1))
        .map(|e| {
            let mag = e.lambda.0.hypot(e.lambda.1);
            Mode {
                name: name_mode(&e.q, &mass),
                freq_hz: mag / std::f64::consts::TAU,
                damping_ratio: -e.lambda.0 / mag,
            }
        })
        .collect();
    out.sort_by(|a, b| a.freq_hz.total_cmp(&b.freq_hz));
    Ok(out)
}

/// Largest real part of the eigenvalues at `speed` (1/s).
fn max_growth(params: &VehicleParams, speed: f64) -> Option<f64> {
    let ev = eigen(params, speed, false).ok()?;
    ev.iter().map(|e| e.lambda.0).reduce(f64::max)
}

/// Growth rate (1/s) above which the linearised model counts as unstable.
const UNSTABLE: f64 = 1e-3;

/// Lowest speed (m/s) at which an eigenvalue's real part turns positive, at
/// the nominal conicity; `None` when stable up to
/// [`CRITICAL_SPEED_SEARCH_MPS`] (or when the model cannot be linearised).
pub fn critical_speed(params: &VehicleParams) -> Option<f64> {
    let step = 2.5;
    let mut lo = 1.0;
    if max_growth(params, lo)? > UNSTABLE {
        return Some(lo);
    }
    let mut hi = lo + step;
    while hi <= CRITICAL_SPEED_SEARCH_MPS {
        if max_growth(params, hi)? > UNSTABLE {
            for _ in 0..30 {
                let mid = 0.5 * (lo + hi);
                if max_growth(params, mid)? > UNSTABLE {
                    hi = mid;
                } else {
                    lo = mid;
                }
                if hi - lo < 0.01 {
                    break;
                }
            }
            return Some(hi);
        }
        lo = hi;
        hi += step;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::{preset, PRESETS};

    fn find<'a>(m: &'a [Mode], name: &str) -> &'a Mode {
        m.iter()
            .find(|x| x.name == name)
            .unwrap_or_else(|| panic!("no mode '{name}' in {m:?}"))
    }

    #[test]
    fn preset_frequencies_lie_in_the_usual_bands() {
        for p in PRESETS {
            let v = preset(p).expect("preset");
            let m = modes(&v, 20.0).expect("modes");
            for n in [
                "car body bounce",
                "car body pitch",
                "car body roll (upper sway)",
                "car body lateral (lower sway)",
                "car body yaw",
            ] {
                let f = find(&m, n).freq_hz;
                assert!((0.5..=2.0).contains(&f), "{p} {n}: {f} Hz");
            }
            for n in ["bounce", "pitch", "roll"] {
                for ph in ["in phase", "anti-phase"] {
                    let f = find(&m, &format!("bogies {n} ({ph})")).freq_hz;
                    assert!((3.0..=30.0).contains(&f), "{p} bogie {n}: {f} Hz");
                }
            }
            assert!(m.iter().all(|x| x.damping_ratio > 0.0), "{p} unstable at 20 m/s");
        }
    }

    #[test]
    fn bounce_matches_series_stiffness_estimate() {
        // Car body on 4 air springs in series with 8 axle boxes (bogie mass
        // neglected): f = sqrt(k / M) / 2 pi, within the damping shift.
        let v = preset("manchester1").expect("preset");
        let ks = 4.0 * v.secondary.kz;
        let kp = 8.0 * v.primary.kz;
        let k = ks * kp / (ks + kp);
        let want = (k / v.car_body.mass).sqrt() / std::f64::consts::TAU;
        let got = find(&modes(&v, 20.0).expect("modes"), "car body bounce").freq_hz;
        assert!((got / want - 1.0).abs() < 0.05, "{got} vs {want}");
    }

    #[test]
    fn critical_speed_exceeds_service_speed() {
        for p in PRESETS {
            let v = preset(p).expect("preset");
            let vc = critical_speed(&v).unwrap_or(CRITICAL_SPEED_SEARCH_MPS);
            assert!(vc > v.max_service_speed, "{p}: {vc} m/s");
        }
        // Without yaw restraint from the primary, a high-conicity bogie hunts
        // early: the search must find it.
        let mut v = preset("manchester1").expect("preset");
        v.wheel_rail.conicity = 0.4;
        v.primary.kx *= 0.05;
        let vc = critical_speed(&v).expect("hunts");
        assert!(vc < v.max_service_speed, "{vc}");
    }

    #[test]
    fn unknown_preset_lists_valid_names() {
        let e = preset("tgv").expect_err("unknown");
        let msg = e.to_string();
        assert!(msg.contains("e2") && msg.contains("manchester1") && msg.contains("crh380a"));
    }
}
