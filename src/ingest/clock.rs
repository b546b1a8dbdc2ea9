//! The logger's clock against GNSS time: a straight line `utc = utc_ref +
//! offset_s + rate * (t - t_ref)` fitted to the GNSS rows' pairs of (logger
//! stamp, GNSS second). A logger's crystal runs off by up to 1 % and starts
//! at an unknown offset, so every IMU stamp must go through this line before
//! it can be placed on GNSS positions or on `start_utc`.
//!
//! The fit must survive the receiver's bad stamps (a wrong second, a 1 s leap
//! jump; a few % of rows), which plain least squares would follow. It starts
//! from a robust line (a Theil-Sen slope over pairs half the run apart, the
//! median intercept), keeps the pairs whose residual is within a few robust
//! standard deviations (MAD), refits those by least squares, and repeats
//! until the set of inliers stops changing.
//!
//! GNSS seconds are ~1.7e9, where an f64 resolves ~0.2 us; every sum works on
//! differences from one reference pair, so nothing of that size is ever
//! squared or summed.
//!
//! Layer: workflows (ingest). May import std and thiserror, nothing of the crate; nothing above.

/// Fewest usable pairs: two fix a line, the third lets an outlier show.
pub const MIN_PAIRS: usize = 3;

/// The largest drift accepted, as `|rate - 1|`: twice the 1 % a logger is
/// specified to, so a value beyond it means the pairs are not one clock.
pub const MAX_DRIFT: f64 = 0.02;

/// Inliers lie within this many robust standard deviations of the line.
const INLIER_SIGMAS: f64 = 4.0;

/// The smallest inlier band (s): noiseless pairs give a MAD of zero, and
/// rounding alone must not make outliers of good pairs.
const MIN_INLIER_BAND_S: f64 = 1e-4;

/// Normal-distribution consistency factor of the MAD (sigma = 1.4826 MAD).
const MAD_TO_SIGMA: f64 = 1.4826;

/// Reweighting rounds at most; the inlier set settles in two or three.
const MAX_ROUNDS: usize = 20;

/// Steps of the Theil-Sen start at most: enough for a median of slopes
/// precise to far better than the least-squares rounds need.
const MAX_SLOPES: usize = 4096;

/// A fitted logger clock: `utc = utc_ref + offset_s + rate * (t - t_ref)`.
#[derive(Debug, Clone, PartialEq)]
pub struct ClockFit {
    /// GNSS time at `t_ref` less `utc_ref` (s).
    pub offset_s: f64,
    /// GNSS seconds per logger second.
    pub rate: f64,
    /// The reference logger stamp (s): the first usable pair's.
    pub t_ref: f64,
    /// The reference GNSS time (s since 1970): the first usable pair's.
    pub utc_ref: f64,
    /// `(rate - 1) * 1e6`.
    pub drift_ppm: f64,
    /// RMS residual of the inliers (s).
    pub residual_rms_s: f64,
    /// Usable pairs left out as outliers.
    pub outliers: usize,
    /// Usable (finite) pairs.
    pub pairs: usize,
}

impl ClockFit {
    /// GNSS time (s since 1970) of logger stamp `t`.
    pub fn to_utc(&self, t: f64) -> f64 {
        self.utc_ref + (self.offset_s + self.rate * (t - self.t_ref))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ClockError {
    #[error("gnss: column `t` has {t_logger} rows but `utc_s` has {utc_s}")]
    LengthMismatch { t_logger: usize, utc_s: usize },
    #[error("gnss: only {pairs} rows with finite `t` and `utc_s`; the clock fit needs at least {MIN_PAIRS}")]
    TooFewPairs { pairs: usize },
    #[error("gnss: column `t` goes back at row {row}: {t} s after {previous} s")]
    GoesBack { row: usize, t: f64, previous: f64 },
    #[error("gnss: every finite row has the same logger time `t` = {t} s; the clock rate is undetermined")]
    NoTimeSpan { t: f64 },
    #[error("gnss: logger clock drift of {ppm:.0} ppm against `utc_s` is beyond the {} ppm accepted", MAX_DRIFT * 1e6)]
    DriftTooLarge { ppm: f64 },
}

/// Fits the logger clock to the GNSS rows' (`t`, `utc_s`) pairs; rows where
/// either is not finite are ignored.
pub fn fit_clock(t_logger: &[f64], utc_s: &[f64]) -> Result<ClockFit, ClockError> {
    if t_logger.len() != utc_s.len() {
        return Err(ClockError::LengthMismatch {
            t_logger: t_logger.len(),
            utc_s: utc_s.len(),
        });
    }
    let (x, y, t_ref, utc_ref) = relative_pairs(t_logger, utc_s)?;
    let pairs = x.len();
    let (mut offset, mut rate) = theil_sen(&x, &y).ok_or(ClockError::NoTimeSpan { t: t_ref })?;
    let mut inliers = vec![true; pairs];
    for _ in 0..MAX_ROUNDS {
        let next = select_inliers(&x, &y, offset, rate);
        if next.iter().filter(|&&k| k).count() < 2 {
            break;
        }
        let changed = next != inliers;
        inliers = next;
        (offset, rate) = least_squares(&x, &y, &inliers);
        if !changed {
            break;
        }
    }
    let ppm = (rate - 1.0) * 1e6;
    if !ppm.is_finite() || (rate - 1.0).abs() > MAX_DRIFT {
        return Err(ClockError::DriftTooLarge { ppm });
    }
    let kept = inliers.iter().filter(|&&k| k).count();
    Ok(ClockFit {
        offset_s: offset,
        rate,
        t_ref,
        utc_ref,
        drift_ppm: ppm,
        residual_rms_s: inlier_rms(&x, &y, &inliers, offset, rate),
        outliers: pairs - kept,
        pairs,
    })
}

/// `(x, y, t_ref, utc_ref)`: the pairs as differences from the first.
type RelativePairs = (Vec<f64>, Vec<f64>, f64, f64);

/// The finite pairs as differences from the first one (`x = t - t_ref`,
/// `y = utc - utc_ref`), checking that the logger time never goes back.
fn relative_pairs(t_logger: &[f64], utc_s: &[f64]) -> Result<RelativePairs, ClockError> {
    let mut rows = t_logger
        .iter()
        .zip(utc_s)
        .enumerate()
        .filter(|(_, (t, u))| t.is_finite() && u.is_finite());
    let Some((_, (&t_ref, &utc_ref))) = rows.next() else {
        return Err(ClockError::TooFewPairs { pairs: 0 });
    };
    let (mut x, mut y) = (vec![0.0], vec![0.0]);
    let mut previous = t_ref;
    for (row, (&t, &u)) in rows {
        if t < previous {
            return Err(ClockError::GoesBack { row, t, previous });
        }
        previous = t;
        x.push(t - t_ref);
        y.push(u - utc_ref);
    }
    if x.len() < MIN_PAIRS {
        return Err(ClockError::TooFewPairs { pairs: x.len() });
    }
    if previous == t_ref {
        return Err(ClockError::NoTimeSpan { t: t_ref });
    }
    Ok((x, y, t_ref, utc_ref))
}

/// Robust start `(offset, rate)`: the median slope over pairs of points half
/// the run apart (each slope has a long baseline, and an outlier spoils at
/// most two of them), then the median intercept.
fn theil_sen(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    let half = x.len() / 2;
    let stride = half.div_ceil(MAX_SLOPES).max(1);
    let mut slopes: Vec<f64> = (0..half)
        .step_by(stride)
        .filter_map(|i| {
            let dx = x[i + half] - x[i];
            (dx > 0.0).then(|| (y[i + half] - y[i]) / dx)
        })
        .collect();
    let rate = median(&mut slopes)?;
    let mut intercepts: Vec<f64> = x.iter().zip(y).map(|(xi, yi)| yi - rate * xi).collect();
    Some((median(&mut intercepts)?, rate))
}

/// The pairs within `INLIER_SIGMAS` robust standard deviations of the line.
fn select_inliers(x: &[f64], y: &[f64], offset: f64, rate: f64) -> Vec<bool> {
    let residuals: Vec<f64> = x.iter().zip(y).map(|(xi, yi)| yi - offset - rate * xi).collect();
    let mut scratch = residuals.clone();
    let centre = median(&mut scratch).unwrap_or(0.0);
    scratch
        .iter_mut()
        .zip(&residuals)
        .for_each(|(s, r)| *s = (r - centre).abs());
    let mad = median(&mut scratch).unwrap_or(0.0);
    let band = (INLIER_SIGMAS * MAD_TO_SIGMA * mad).max(MIN_INLIER_BAND_S);
    residuals.iter().map(|r| (r - centre).abs() <= band).collect()
}

/// Least-squares `(offset, rate)` over the inliers, about their mean so the
/// normal equations stay well conditioned.
fn least_squares(x: &[f64], y: &[f64], inliers: &[bool]) -> (f64, f64) {
    let kept = || x.iter().zip(y).zip(inliers).filter(|(_, k)| **k).map(|(p, _)| p);
    let n = kept().count() as f64;
    let mx = kept().map(|(xi, _)| xi).sum::<f64>() / n;
    let my = kept().map(|(_, yi)| yi).sum::<f64>() / n;
    let sxy: f64 = kept().map(|(xi, yi)| (xi - mx) * (yi - my)).sum();
    let sxx: f64 = kept().map(|(xi, _)| (xi - mx).powi(2)).sum();
    let rate = sxy / sxx;
    (my - rate * mx, rate)
}

fn inlier_rms(x: &[f64], y: &[f64], inliers: &[bool], offset: f64, rate: f64) -> f64 {
    let (sum, n) = x
        .iter()
        .zip(y)
        .zip(inliers)
        .filter(|(_, k)| **k)
        .fold((0.0, 0usize), |(s, n), ((xi, yi), _)| {
            (s + (yi - offset - rate * xi).powi(2), n + 1)
        });
    (sum / n.max(1) as f64).sqrt()
}

/// Median (mean of the two middle values for an even count); reorders `v`.
fn median(v: &mut [f64]) -> Option<f64> {
    let n = v.len();
    if n == 0 {
        return None;
    }
    let (_, &mut upper, _) = v.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        return Some(upper);
    }
    let lower = v[..n / 2].iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some(0.5 * (lower + upper))
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::rng::Rng;

    const UTC0: f64 = 1_700_000_000.0;

    /// A GNSS log: one row a second for `rows` s, logger time starting at
    /// 37.25 s, true `utc = UTC0 + offset + rate * t`, stamps with 1 ms rms
    /// noise, and `outlier_share` of the rows off by +-1 s. Returns (t,
    /// stamped utc, true utc).
    fn gnss_log(rate: f64, offset: f64, rows: usize, outlier_share: f64, seed: u64) -> [Vec<f64>; 3] {
        let mut rng = Rng::new(seed);
        let t: Vec<f64> = (0..rows).map(|i| 37.25 + i as f64 / rate).collect();
        let truth: Vec<f64> = t.iter().map(|ti| UTC0 + offset + rate * ti).collect();
        let stamped = truth
            .iter()
            .map(|u| {
                let jump = if rng.uniform() < outlier_share {
                    if rng.uniform() < 0.5 {
                        -1.0
                    } else {
                        1.0
                    }
                } else {
                    0.0
                };
                u + 1e-3 * rng.normal() + jump
            })
            .collect();
        [t, stamped, truth]
    }

    fn check_recovery(rate: f64, offset: f64, seed: u64) {
        let [t, stamped, truth] = gnss_log(rate, offset, 3600, 0.03, seed);
        let fit = fit_clock(&t, &stamped).expect("fit");
        assert!((fit.rate - rate).abs() < 1e-6, "rate {} vs {rate}", fit.rate);
        assert!(
            (fit.drift_ppm - (rate - 1.0) * 1e6).abs() < 1.0,
            "drift {} ppm",
            fit.drift_ppm
        );
        let worst = t
            .iter()
            .zip(&truth)
            .map(|(ti, u)| (fit.to_utc(*ti) - u).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "rate {rate}: rate error {:.1e}, worst time error {worst:.1e} s, {} outliers",
            fit.rate - rate,
            fit.outliers
        );
        assert!(worst < 2e-3, "worst time error {worst} s");
        // About 3 % of 3600 rows were made outliers; all of them, and few
        // good rows, must be left out.
        assert!((80..=140).contains(&fit.outliers), "outliers {}", fit.outliers);
        assert!(
            fit.residual_rms_s > 0.7e-3 && fit.residual_rms_s < 1.3e-3,
            "rms {}",
            fit.residual_rms_s
        );
        assert_eq!(fit.pairs, 3600);
    }

    #[test]
    fn recovers_a_fast_clock_through_outliers() {
        check_recovery(1.008, 12.345, 1);
    }

    #[test]
    fn recovers_a_slow_clock_through_outliers() {
        check_recovery(0.99, -3.7, 2);
    }

    #[test]
    fn plain_least_squares_would_be_thrown_by_the_outliers() {
        // The same kind of log with the jumps all one way: an all-rows line
        // is ~30 ms off, so the robust fit's 2 ms above is its own doing.
        let [t, mut stamped, truth] = gnss_log(1.008, 0.0, 3600, 0.0, 3);
        stamped.iter_mut().step_by(33).for_each(|u| *u += 1.0);
        let all = vec![true; t.len()];
        let x: Vec<f64> = t.iter().map(|ti| ti - t[0]).collect();
        let y: Vec<f64> = stamped.iter().map(|u| u - stamped[0]).collect();
        let (offset, rate) = least_squares(&x, &y, &all);
        let naive = stamped[0] + offset + rate * (t[1800] - t[0]);
        assert!(
            (naive - truth[1800]).abs() > 0.02,
            "naive error {}",
            naive - truth[1800]
        );
        let fit = fit_clock(&t, &stamped).expect("fit");
        assert!((fit.to_utc(t[1800]) - truth[1800]).abs() < 2e-3);
    }

    #[test]
    fn ignores_non_finite_pairs() {
        let [mut t, mut stamped, truth] = gnss_log(1.0, 0.5, 200, 0.0, 4);
        t[10] = f64::NAN;
        stamped[20] = f64::INFINITY;
        let fit = fit_clock(&t, &stamped).expect("fit");
        assert_eq!(fit.pairs, 198);
        assert!((fit.to_utc(t[100]) - truth[100]).abs() < 2e-3);
    }

    #[test]
    fn refuses_too_few_pairs() {
        let err = fit_clock(&[1.0, 2.0, f64::NAN], &[UTC0, UTC0 + 1.0, UTC0 + 2.0]).unwrap_err();
        assert!(matches!(err, ClockError::TooFewPairs { pairs: 2 }), "{err}");
        assert!(matches!(
            fit_clock(&[], &[]).unwrap_err(),
            ClockError::TooFewPairs { pairs: 0 }
        ));
    }

    #[test]
    fn refuses_a_logger_time_that_goes_back() {
        let t = [0.0, 1.0, 2.0, 1.5, 4.0];
        let utc: Vec<f64> = (0..5).map(|i| UTC0 + i as f64).collect();
        let err = fit_clock(&t, &utc).unwrap_err();
        assert!(matches!(err, ClockError::GoesBack { row: 3, .. }), "{err}");
        assert!(err.to_string().contains("row 3"), "{err}");
    }

    #[test]
    fn refuses_a_drift_beyond_two_percent() {
        let [t, stamped, _] = gnss_log(1.03, 0.0, 100, 0.0, 5);
        let err = fit_clock(&t, &stamped).unwrap_err();
        assert!(
            matches!(err, ClockError::DriftTooLarge { ppm } if (ppm - 30_000.0).abs() < 10.0),
            "{err}"
        );
    }

    #[test]
    fn refuses_mismatched_columns_and_a_standing_clock() {
        assert!(matches!(
            fit_clock(&[1.0, 2.0], &[UTC0]).unwrap_err(),
            ClockError::LengthMismatch { t_logger: 2, utc_s: 1 }
        ));
        let err = fit_clock(&[5.0; 4], &[UTC0, UTC0 + 1.0, UTC0 + 2.0, UTC0 + 3.0]).unwrap_err();
        assert!(matches!(err, ClockError::NoTimeSpan { .. }), "{err}");
    }
}
