//! Each sensor's true mounting, from the run itself. `run.json` gives a
//! nominal rotation (body axes from sensor axes), and the sensor is off it
//! by up to 5 degrees about any axis: 5 degrees of pitch puts 0.85 m/s^2 of
//! gravity into a longitudinal channel, far above the track's signal. The
//! contract (DESIGN.md "Raw run"): true rotation = nominal x Rz(yaw) x
//! Ry(pitch) x Rx(roll), applied as f_body = R f_sensor.
//!
//! The deviation comes from pairs of (expected body-frame specific force,
//! measured sensor-frame specific force) at the same instants, vibration
//! averaged out of both (`moving_mean`): the rotation that best maps the
//! one onto the other, Wahba's problem (Wahba 1965), solved by the SVD of
//! the attitude profile matrix B = sum w_i b_i s_i^T as
//! R = U diag(1, 1, det U det V) V^T (Markley 1988, "Attitude determination
//! using vector observations and the singular value decomposition"), whose
//! last factor keeps R a rotation rather than a reflection.
//!
//! Gravity alone fixes roll and pitch but leaves yaw (the turn about the
//! vertical) free; yaw needs the car to accelerate, along the track (dv/dt)
//! or across it (v^2 x curvature). Then the body vectors spread off the
//! vertical and B's second singular value grows: sqrt(s2 / s1) times the
//! vectors' rms length is about the rms acceleration across gravity, and
//! `estimate` refuses a run where that is under 0.1 m/s^2.
//!
//! Layer: workflows (ingest). May import the data layer (the rotation
//! convention of `data::raw`); nothing above.

use faer::Mat;

pub use crate::data::raw::{rotation_zyx, Mat3};

/// Fewest pairs `wahba` takes: two non-parallel vectors fix a rotation.
pub const MIN_PAIRS: usize = 2;

/// The least rms acceleration across gravity (m/s^2) that fixes yaw: at
/// 0.1 m/s^2 a 0.01 m/s^2 error in the averaged vectors is ~0.1 degree.
pub const MIN_SPREAD_MPS2: f64 = 0.1;

/// B's second singular value below this fraction of the first: the
/// vectors are all parallel, and the rotation about them is not fixed.
const PARALLEL: f64 = 1e-12;

/// How far a nominal rotation may be from orthonormal (max |R^T R - I|):
/// run.json's matrices are written with a few decimals.
const ROTATION_TOLERANCE: f64 = 1e-3;

#[derive(Debug, thiserror::Error)]
pub enum MountingError {
    #[error("mounting: {body} expected body vectors but {sensor} sensor vectors")]
    LengthMismatch { body: usize, sensor: usize },
    #[error("mounting: {weights} weights for {pairs} vector pairs")]
    WeightsMismatch { weights: usize, pairs: usize },
    #[error("mounting: {pairs} vector pairs; the rotation needs at least {MIN_PAIRS}")]
    TooFewPairs { pairs: usize },
    #[error("mounting: the {which} vector of pair {row} is not finite: {vector:?}")]
    NonFinite {
        which: &'static str,
        row: usize,
        vector: [f64; 3],
    },
    #[error("mounting: the weight of pair {row} is {weight}, not a finite number >= 0")]
    BadWeight { row: usize, weight: f64 },
    #[error("mounting: the vector pairs carry no signal (every vector or weight is zero)")]
    NoSignal,
    #[error("mounting: the vectors are all parallel; the rotation about them is not determined")]
    Parallel,
    #[error("mounting: the SVD of the attitude profile matrix failed (no convergence, or vectors too large)")]
    SvdFailed,
    #[error(
        "mounting: yaw not observable: the run has no acceleration ({spread_mps2:.3} m/s^2 rms across gravity, \
         {MIN_SPREAD_MPS2} needed)"
    )]
    YawNotObservable { spread_mps2: f64 },
    #[error(
        "mounting: nominal `rotation` {rotation:?} is not a rotation (max |R^T R - I| = {error:.1e}, det {det:.4})"
    )]
    NotARotation { rotation: Mat3, error: f64, det: f64 },
}

/// `[roll, pitch, yaw]` in radians of a rotation, the inverse of
/// [`rotation_zyx`] for pitch inside (-90, 90) degrees.
pub fn angles_zyx(r: &Mat3) -> [f64; 3] {
    let pitch = (-r[2][0]).clamp(-1.0, 1.0).asin();
    [r[2][1].atan2(r[2][2]), pitch, r[1][0].atan2(r[0][0])]
}

/// The rotation R minimising sum w_i |body_i - R sensor_i|^2 (Wahba's
/// problem): maps sensor-frame vectors onto body-frame ones.
pub fn wahba(body: &[[f64; 3]], sensor: &[[f64; 3]], weights: &[f64]) -> Result<Mat3, MountingError> {
    let b = profile(body, sensor, weights)?;
    Ok(solve(&b)?.0)
}

/// A sensor's estimated mounting deviation.
#[derive(Debug, Clone, PartialEq)]
pub struct Mounting {
    /// Rz(yaw) Ry(pitch) Rx(roll): true rotation = nominal x deviation.
    pub deviation: Mat3,
    /// `[roll, pitch, yaw]` of the deviation, degrees.
    pub angles_deg: [f64; 3],
    /// RMS of |body - nominal deviation sensor| over the pairs (m/s^2).
    pub residual_rms: f64,
    pub pairs: usize,
}

/// Estimates the deviation from the `nominal` mounting (run.json's
/// `rotation`); `body_expected[i]` and `sensor[i]` are taken at the same
/// instants, vibration averaged out. Refuses a run whose body vectors do
/// not spread off gravity enough to fix yaw.
pub fn estimate(nominal: &Mat3, body_expected: &[[f64; 3]], sensor: &[[f64; 3]]) -> Result<Mounting, MountingError> {
    check_rotation(nominal)?;
    if body_expected.len() != sensor.len() {
        return Err(MountingError::LengthMismatch {
            body: body_expected.len(),
            sensor: sensor.len(),
        });
    }
    // f_body = N D f_sensor, so D maps sensor vectors onto N^T f_body.
    let in_nominal: Vec<[f64; 3]> = body_expected.iter().map(|b| mul_transposed(nominal, b)).collect();
    let b = profile(&in_nominal, sensor, &vec![1.0; sensor.len()])?;
    let (deviation, singular) = solve(&b)?;
    let rms_length = (in_nominal.iter().map(|v| dot(v, v)).sum::<f64>() / sensor.len() as f64).sqrt();
    let spread_mps2 = (singular[1] / singular[0]).sqrt() * rms_length;
    if spread_mps2 < MIN_SPREAD_MPS2 {
        return Err(MountingError::YawNotObservable { spread_mps2 });
    }
    Ok(Mounting::new(deviation, &in_nominal, sensor))
}

/// The tilt alone, for a run whose accelerations cannot fix yaw (no
/// speed change, no curve): the smallest rotation that turns the mean
/// sensor vector onto the nominal mounting's vertical (Rodrigues' formula),
/// so roll and pitch are estimated from gravity and yaw stays at the
/// nominal (its angle comes out second-order small, not estimated).
pub fn estimate_tilt(nominal: &Mat3, sensor: &[[f64; 3]]) -> Result<Mounting, MountingError> {
    check_rotation(nominal)?;
    if sensor.is_empty() {
        return Err(MountingError::TooFewPairs { pairs: 0 });
    }
    let mut mean = [0.0; 3];
    for (row, v) in sensor.iter().enumerate() {
        check_vector("sensor", row, v)?;
        for k in 0..3 {
            mean[k] += v[k] / sensor.len() as f64;
        }
    }
    let g = dot(&mean, &mean).sqrt();
    if g < 1.0 {
        return Err(MountingError::NoSignal);
    }
    let from = mean.map(|v| v / g);
    // the body's z axis in the nominally mounted sensor's frame
    let to = mul_transposed(nominal, &[0.0, 0.0, 1.0]);
    let k = [
        from[1] * to[2] - from[2] * to[1],
        from[2] * to[0] - from[0] * to[2],
        from[0] * to[1] - from[1] * to[0],
    ];
    let c = dot(&from, &to);
    if c <= 0.0 {
        return Err(MountingError::Parallel);
    }
    let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
    let deviation: Mat3 = std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            let k2: f64 = (0..3).map(|m| kx[i][m] * kx[m][j]).sum();
            f64::from(u8::from(i == j)) + kx[i][j] + k2 / (1.0 + c)
        })
    });
    let vertical = vec![to.map(|t| t * g); sensor.len()];
    Ok(Mounting::new(deviation, &vertical, sensor))
}

impl Mounting {
    /// The deviation with its angles and its residual over the pairs
    /// (`target[i]` against the deviation applied to `sensor[i]`).
    fn new(deviation: Mat3, target: &[[f64; 3]], sensor: &[[f64; 3]]) -> Mounting {
        let residual: f64 = target
            .iter()
            .zip(sensor)
            .map(|(b, s)| {
                let e = sub(b, &mul(&deviation, s));
                dot(&e, &e)
            })
            .sum();
        Mounting {
            deviation,
            angles_deg: angles_zyx(&deviation).map(f64::to_degrees),
            residual_rms: (residual / sensor.len() as f64).sqrt(),
            pairs: sensor.len(),
        }
    }
}

/// Centred moving mean over `half` samples each side, the window shrinking
/// at the ends; non-finite samples are left out of every window (a window
/// with none finite gives NaN).
pub fn moving_mean(x: &[f64], half: usize) -> Vec<f64> {
    // sums[i], counts[i]: over the finite samples before i.
    let mut sums = Vec::with_capacity(x.len() + 1);
    let mut counts = Vec::with_capacity(x.len() + 1);
    let (mut sum, mut count) = (0.0, 0usize);
    sums.push(sum);
    counts.push(count);
    for v in x {
        if v.is_finite() {
            sum += v;
            count += 1;
        }
        sums.push(sum);
        counts.push(count);
    }
    (0..x.len())
        .map(|i| {
            let (lo, hi) = (i.saturating_sub(half), (i + half + 1).min(x.len()));
            let n = counts[hi] - counts[lo];
            if n == 0 {
                f64::NAN
            } else {
                (sums[hi] - sums[lo]) / n as f64
            }
        })
        .collect()
}

/// The attitude profile matrix B = sum w_i b_i s_i^T, checking the inputs.
fn profile(body: &[[f64; 3]], sensor: &[[f64; 3]], weights: &[f64]) -> Result<Mat3, MountingError> {
    if body.len() != sensor.len() {
        return Err(MountingError::LengthMismatch {
            body: body.len(),
            sensor: sensor.len(),
        });
    }
    if weights.len() != body.len() {
        return Err(MountingError::WeightsMismatch {
            weights: weights.len(),
            pairs: body.len(),
        });
    }
    if body.len() < MIN_PAIRS {
        return Err(MountingError::TooFewPairs { pairs: body.len() });
    }
    let mut b = [[0.0; 3]; 3];
    for (row, ((bi, si), &w)) in body.iter().zip(sensor).zip(weights).enumerate() {
        check_vector("body", row, bi)?;
        check_vector("sensor", row, si)?;
        if !(w.is_finite() && w >= 0.0) {
            return Err(MountingError::BadWeight { row, weight: w });
        }
        for (j, bj) in bi.iter().enumerate() {
            for (k, sk) in si.iter().enumerate() {
                b[j][k] += w * bj * sk;
            }
        }
    }
    Ok(b)
}

fn check_vector(which: &'static str, row: usize, v: &[f64; 3]) -> Result<(), MountingError> {
    if v.iter().all(|c| c.is_finite()) {
        Ok(())
    } else {
        Err(MountingError::NonFinite { which, row, vector: *v })
    }
}

/// Wahba's rotation from B and B's singular values (largest first).
fn solve(b: &Mat3) -> Result<(Mat3, [f64; 3]), MountingError> {
    let svd = Mat::<f64>::from_fn(3, 3, |i, j| b[i][j])
        .svd()
        .map_err(|_| MountingError::SvdFailed)?;
    let s = svd.S().column_vector();
    let singular = [s[0], s[1], s[2]];
    if !singular.iter().all(|s| s.is_finite()) {
        return Err(MountingError::SvdFailed);
    }
    if singular[0] <= 0.0 {
        return Err(MountingError::NoSignal);
    }
    if singular[1] <= PARALLEL * singular[0] {
        return Err(MountingError::Parallel);
    }
    let u: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| svd.U()[(i, j)]));
    let v: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| svd.V()[(i, j)]));
    let d = [1.0, 1.0, det(&u) * det(&v)];
    let r = std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| u[i][k] * d[k] * v[j][k]).sum()));
    Ok((r, singular))
}

fn check_rotation(r: &Mat3) -> Result<(), MountingError> {
    let (error, det) = crate::data::raw::rotation_error(r);
    if error <= ROTATION_TOLERANCE && det > 0.0 {
        Ok(())
    } else {
        Err(MountingError::NotARotation {
            rotation: *r,
            error,
            det,
        })
    }
}

fn det(m: &Mat3) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

fn mul(m: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| dot(&m[i], v))
}

/// m^T v.
fn mul_transposed(m: &Mat3, v: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| (0..3).map(|k| m[k][i] * v[k]).sum())
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| a[i] - b[i])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::raw::mat_mul;
    use crate::rng::Rng;
    use std::f64::consts::PI;

    const G: f64 = 9.80665;
    const RATE: f64 = 100.0;

    fn max_diff(a: &Mat3, b: &Mat3) -> f64 {
        (0..9)
            .map(|k| (a[k / 3][k % 3] - b[k / 3][k % 3]).abs())
            .fold(0.0, f64::max)
    }

    /// A sensor turned 90 degrees about z and then upside down: its x is
    /// the body's y, its y the body's x, its z the body's -z.
    const NOMINAL: Mat3 = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]];

    /// Vibration on one axis: twelve tones between 1.5 and 20 Hz with
    /// random phases, 0.3 m/s^2 rms in all.
    fn vibration(rng: &mut Rng, samples: usize) -> Vec<f64> {
        let tones: Vec<(f64, f64)> = (0..12)
            .map(|_| (1.5 + 18.5 * rng.uniform(), 2.0 * PI * rng.uniform()))
            .collect();
        let amplitude = 0.3 * (2.0 / tones.len() as f64).sqrt();
        (0..samples)
            .map(|i| {
                let t = i as f64 / RATE;
                tones
                    .iter()
                    .map(|(f, p)| amplitude * (2.0 * PI * f * t + p).sin())
                    .sum()
            })
            .collect()
    }

    /// A run at 100 Hz: body specific force (longitudinal `accel(t)`, level
    /// track) and what a sensor mounted at `nominal x deviation` reads with
    /// vibration, both averaged over 1 s as `estimate`'s callers do.
    fn run(accel: impl Fn(f64) -> f64, seconds: f64, deviation: &Mat3, seed: u64) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
        let mut rng = Rng::new(seed);
        let n = (seconds * RATE) as usize;
        let truth = mat_mul(&NOMINAL, deviation);
        let body: Vec<[f64; 3]> = (0..n).map(|i| [accel(i as f64 / RATE), 0.0, G]).collect();
        let shake: Vec<Vec<f64>> = (0..3).map(|_| vibration(&mut rng, n)).collect();
        let raw: Vec<[f64; 3]> = body
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let s = mul_transposed(&truth, b);
                std::array::from_fn(|k| s[k] + shake[k][i])
            })
            .collect();
        (smooth(&body), smooth(&raw))
    }

    fn smooth(v: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let axes: Vec<Vec<f64>> = (0..3)
            .map(|k| moving_mean(&v.iter().map(|x| x[k]).collect::<Vec<_>>(), 50))
            .collect();
        (0..v.len()).map(|i| [axes[0][i], axes[1][i], axes[2][i]]).collect()
    }

    /// +0.5 m/s^2 for 30 s, cruise 30 s, -0.5 m/s^2 for 30 s, cruise 30 s.
    fn stop_and_go(t: f64) -> f64 {
        match (t % 120.0) as u32 {
            0..30 => 0.5,
            60..90 => -0.5,
            _ => 0.0,
        }
    }

    #[test]
    fn angles_round_trip() {
        for (roll, pitch, yaw) in [(0.1, -0.2, 0.3), (-2.5, 1.2, 3.0), (3.0, -1.5, -2.9), (0.0, 0.0, 0.0)] {
            let r = rotation_zyx(roll, pitch, yaw);
            let [r2, p2, y2] = angles_zyx(&r);
            assert!((r2 - roll).abs() < 1e-12 && (p2 - pitch).abs() < 1e-12 && (y2 - yaw).abs() < 1e-12);
            assert!(check_rotation(&r).is_ok() && (det(&r) - 1.0).abs() < 1e-12);
        }
        // The composition order: Rz(yaw) Ry(pitch) Rx(roll).
        let (a, b, c): (f64, f64, f64) = (0.3, -0.4, 0.5);
        let rx = [[1.0, 0.0, 0.0], [0.0, a.cos(), -a.sin()], [0.0, a.sin(), a.cos()]];
        let ry = [[b.cos(), 0.0, b.sin()], [0.0, 1.0, 0.0], [-b.sin(), 0.0, b.cos()]];
        let rz = [[c.cos(), -c.sin(), 0.0], [c.sin(), c.cos(), 0.0], [0.0, 0.0, 1.0]];
        assert!(max_diff(&rotation_zyx(a, b, c), &mat_mul(&rz, &mat_mul(&ry, &rx))) < 1e-15);
    }

    #[test]
    fn wahba_recovers_a_rotation_and_never_a_reflection() {
        let truth = rotation_zyx(0.7, -0.3, 2.0);
        let sensor = [[1.0, 0.2, 0.0], [0.3, -1.0, 0.0], [0.5, 0.5, 0.0]];
        // Coplanar vectors: the unconstrained fit is free to mirror them.
        let body: Vec<[f64; 3]> = sensor.iter().map(|s| mul(&truth, s)).collect();
        let r = wahba(&body, &sensor, &[1.0, 2.0, 0.5]).expect("wahba");
        assert!(max_diff(&r, &truth) < 1e-12, "{r:?}");
        assert!((det(&r) - 1.0).abs() < 1e-12);
        // Mirrored vectors: the best orthogonal fit is the mirror itself,
        // and the rotation is what is asked for.
        let sensor = [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]];
        let body = sensor.map(|s| [s[0], s[1], -s[2]]);
        let r = wahba(&body, &sensor, &[1.0; 3]).expect("wahba");
        assert!((det(&r) - 1.0).abs() < 1e-12, "{r:?}");
        assert!(
            max_diff(&r, &[[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]) < 1e-12,
            "{r:?}"
        );
    }

    #[test]
    fn wahba_refuses_what_does_not_fix_a_rotation() {
        let z = [0.0, 0.0, G];
        assert!(matches!(
            wahba(&[z, z], &[z, z], &[1.0, 1.0]),
            Err(MountingError::Parallel)
        ));
        assert!(matches!(
            wahba(&[z], &[z], &[1.0]),
            Err(MountingError::TooFewPairs { pairs: 1 })
        ));
        assert!(matches!(
            wahba(&[z, z], &[z, z], &[0.0, 0.0]),
            Err(MountingError::NoSignal)
        ));
        let err = wahba(&[z, [f64::NAN, 0.0, 0.0]], &[z, z], &[1.0, 1.0]).unwrap_err();
        assert!(
            matches!(
                err,
                MountingError::NonFinite {
                    which: "body",
                    row: 1,
                    ..
                }
            ),
            "{err}"
        );
        assert!(matches!(
            wahba(&[z, z], &[z, z], &[1.0, -1.0]),
            Err(MountingError::BadWeight { row: 1, .. })
        ));
        assert!(matches!(
            wahba(&[z, z], &[z], &[1.0]),
            Err(MountingError::LengthMismatch { .. })
        ));
    }

    #[test]
    fn estimate_recovers_the_deviation_through_vibration() {
        let deviation = rotation_zyx(3f64.to_radians(), (-4f64).to_radians(), 5f64.to_radians());
        let (body, sensor) = run(stop_and_go, 240.0, &deviation, 21);
        let m = estimate(&NOMINAL, &body, &sensor).expect("estimate");
        let [roll, pitch, yaw] = m.angles_deg;
        eprintln!(
            "angles {roll:.4} {pitch:.4} {yaw:.4}, residual {:.4} m/s^2",
            m.residual_rms
        );
        assert!(
            (roll - 3.0).abs() < 0.1 && (pitch + 4.0).abs() < 0.1 && (yaw - 5.0).abs() < 0.1,
            "{m:?}"
        );
        assert!(m.residual_rms < 0.1, "residual {}", m.residual_rms);
        assert_eq!(m.pairs, 24_000);
    }

    #[test]
    fn estimate_refuses_a_constant_speed_run() {
        let deviation = rotation_zyx(0.05, -0.07, 0.09);
        let (mut body, sensor) = run(|_| 0.0, 60.0, &deviation, 22);
        // A speed-derived expectation is never exactly level: 0.02 m/s^2.
        let mut rng = Rng::new(23);
        body.iter_mut().for_each(|b| b[0] += 0.02 * rng.normal());
        let err = estimate(&NOMINAL, &body, &sensor).unwrap_err();
        eprintln!("{err}");
        assert!(
            matches!(err, MountingError::YawNotObservable { spread_mps2 } if spread_mps2 < 0.05),
            "{err}"
        );
        assert!(
            err.to_string()
                .contains("yaw not observable: the run has no acceleration"),
            "{err}"
        );
    }

    #[test]
    fn estimate_refuses_a_nominal_that_is_not_a_rotation() {
        let mirror = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
        let z = [[0.0, 0.0, G]; 3];
        assert!(matches!(
            estimate(&mirror, &z, &z),
            Err(MountingError::NotARotation { .. })
        ));
        let skewed = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(matches!(
            estimate(&skewed, &z, &z),
            Err(MountingError::NotARotation { .. })
        ));
    }

    #[test]
    fn moving_mean_matches_the_definition() {
        let mut rng = Rng::new(24);
        let mut x: Vec<f64> = (0..200).map(|_| rng.normal()).collect();
        x[17] = f64::NAN;
        x[150] = f64::INFINITY;
        let fast = moving_mean(&x, 7);
        for (i, f) in fast.iter().enumerate() {
            let window: Vec<f64> = x[i.saturating_sub(7)..(i + 8).min(200)]
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .collect();
            let slow = window.iter().sum::<f64>() / window.len() as f64;
            assert!((f - slow).abs() < 1e-12, "at {i}: {f} vs {slow}");
        }
        assert!(moving_mean(&[f64::NAN, f64::NAN], 0)[0].is_nan());
        assert_eq!(moving_mean(&[1.0, 2.0, 3.0], 0), vec![1.0, 2.0, 3.0]);
    }

    #[test]
    fn tilt_alone_recovers_roll_and_pitch_from_gravity() {
        let nominal = rotation_zyx(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let truth = rotation_zyx(2f64.to_radians(), (-3f64).to_radians(), 0.0);
        // a level car at constant speed: the body reads g on z only
        let body = [0.0, 0.0, 9.81];
        let dn: Mat3 =
            std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| nominal[i][k] * truth[k][j]).sum()));
        let s = mul_transposed(&dn, &body);
        let m = estimate_tilt(&nominal, &[s; 10]).unwrap();
        let [roll, pitch, yaw] = m.angles_deg;
        assert!(
            (roll - 2.0).abs() < 0.01 && (pitch + 3.0).abs() < 0.01,
            "{:?}",
            m.angles_deg
        );
        assert!(yaw.abs() < 0.1, "yaw {yaw} should stay near the nominal");
        assert!(m.residual_rms < 1e-9);
    }
}
