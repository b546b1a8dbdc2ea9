//! Fusing the passes of a line per grid point: a weighted mean with per-run
//! weights 1/sigma_r^2, sigma_r being the run's RMS residual against the
//! weighted mean of the other runs (leave-one-out, so a run does not vouch
//! for itself), and Huber down-weighting of single values more than
//! `huber_k` sigma from the point's mean (M-estimation, Huber 1964). The
//! uncertainty per point is the standard error of a weighted mean,
//! `1 / sqrt(sum of weights)`, which falls as passes are added.
//!
//! Layer: workflows (nightly). May import its siblings' grid types only; nothing above.

use super::chainage::GridProfile;
use rayon::prelude::*;

/// Fused profile of a line on the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Fused {
    pub k0: i64,
    /// Per channel; NaN where no pass covers the point.
    pub values: Vec<Vec<f64>>,
    /// Standard error per channel and point; NaN with fewer than two passes
    /// on the line (one pass gives no residual to judge it by).
    pub se: Vec<Vec<f64>>,
    /// Passes with a value at the point (first channel).
    pub passes: Vec<u32>,
}

/// Fusion settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FusionConfig {
    /// Huber threshold in units of the run's sigma.
    pub huber_k: f64,
    /// Reweighting rounds.
    pub rounds: usize,
    /// Smallest sigma a run may get, mm (keeps one very good run from
    /// taking all the weight).
    pub sigma_floor_mm: f64,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            huber_k: 2.5,
            rounds: 3,
            sigma_floor_mm: 0.05,
        }
    }
}

/// Grid span `(k0, n)` covering every profile.
pub fn span(profiles: &[&GridProfile]) -> (i64, usize) {
    let lo = profiles.iter().filter(|p| !p.is_empty()).map(|p| p.k0).min();
    let hi = profiles
        .iter()
        .filter(|p| !p.is_empty())
        .map(|p| p.k0 + p.len() as i64)
        .max();
    match (lo, hi) {
        (Some(lo), Some(hi)) => (lo, (hi - lo) as usize),
        _ => (0, 0),
    }
}

/// Grid points fused by one task (the points are independent).
const BLOCK: usize = 8192;

/// Weighted mean of the profiles with per-run, per-channel sigmas and Huber
/// weights about the mean of each point, in blocks of points in parallel.
fn weighted(profiles: &[&GridProfile], sigma: &[Vec<f64>], k0: i64, n: usize, cfg: &FusionConfig) -> Fused {
    let nc = profiles.first().map_or(0, |p| p.values.len());
    let blocks: Vec<Fused> = (0..n.div_ceil(BLOCK))
        .into_par_iter()
        .map(|b| weighted_block(profiles, sigma, k0 + (b * BLOCK) as i64, BLOCK.min(n - b * BLOCK), cfg))
        .collect();
    let mut values = vec![Vec::with_capacity(n); nc];
    let mut se = vec![Vec::with_capacity(n); nc];
    let mut passes = Vec::with_capacity(n);
    for b in blocks {
        for c in 0..nc {
            values[c].extend_from_slice(&b.values[c]);
            se[c].extend_from_slice(&b.se[c]);
        }
        passes.extend_from_slice(&b.passes);
    }
    Fused { k0, values, se, passes }
}

/// [`weighted`] on the `n` grid points from `k0`.
fn weighted_block(profiles: &[&GridProfile], sigma: &[Vec<f64>], k0: i64, n: usize, cfg: &FusionConfig) -> Fused {
    let nc = profiles.first().map_or(0, |p| p.values.len());
    let mut values = vec![vec![f64::NAN; n]; nc];
    let mut se = vec![vec![f64::NAN; n]; nc];
    let mut passes = vec![0u32; n];
    let used: Vec<usize> = (0..profiles.len()).collect();
    let mut ys: Vec<(f64, f64)> = Vec::with_capacity(used.len());
    for i in 0..n {
        let k = k0 + i as i64;
        for c in 0..nc {
            ys.clear();
            for &r in &used {
                let y = profiles[r].at(c, k);
                if y.is_finite() {
                    let s = sigma[r][c].max(cfg.sigma_floor_mm);
                    ys.push((y, 1.0 / (s * s)));
                }
            }
            if c == 0 {
                passes[i] = ys.len() as u32;
            }
            if ys.is_empty() {
                continue;
            }
            let mean = |h: &dyn Fn(f64, f64) -> f64| {
                let (mut sw, mut sy) = (0.0, 0.0);
                for &(y, w) in &ys {
                    let ww = w * h(y, w);
                    sw += ww;
                    sy += ww * y;
                }
                (sy / sw, sw)
            };
            let (mut m, mut sw) = mean(&|_, _| 1.0);
            if ys.len() >= 3 {
                for _ in 0..cfg.rounds {
                    let mm = m;
                    // u = |y - m| / sigma = |y - m| sqrt(w)
                    (m, sw) = mean(&|y, w| {
                        let u = (y - mm).abs() * w.sqrt();
                        if u <= cfg.huber_k {
                            1.0
                        } else {
                            cfg.huber_k / u
                        }
                    });
                }
            }
            values[c][i] = m;
            se[c][i] = 1.0 / sw.sqrt();
        }
    }
    Fused { k0, values, se, passes }
}

/// Running sums of a plain weighted mean over all runs, so that the mean
/// of all runs but one costs one pass over that run's span (leave-one-out
/// in O(runs x points), not O(runs^2 x points)).
pub struct Sums {
    k0: i64,
    /// Per channel: sum of w y and of w per grid point.
    sy: Vec<Vec<f64>>,
    sw: Vec<Vec<f64>>,
}

/// The weighted mean of sums `sy`, `sw` once a value `y` of weight `w` is
/// taken out (`y` NaN: nothing to take out).
#[inline]
fn left_out(sy: f64, sw: f64, y: f64, w: f64) -> f64 {
    let (sy, sw) = if y.is_finite() { (sy - w * y, sw - w) } else { (sy, sw) };
    // below a thousandth of one run's weight: rounding left-overs
    if sw > 1e-3 * w {
        sy / sw
    } else {
        f64::NAN
    }
}

fn weight(sigma: f64, cfg: &FusionConfig) -> f64 {
    let s = sigma.max(cfg.sigma_floor_mm);
    1.0 / (s * s)
}

impl Sums {
    pub fn new(profiles: &[&GridProfile], sigma: &[Vec<f64>], cfg: &FusionConfig) -> Sums {
        let (k0, n) = span(profiles);
        let nc = profiles.first().map_or(0, |p| p.values.len());
        // channels in parallel; each adds the runs in their order
        let (sy, sw): (Vec<Vec<f64>>, Vec<Vec<f64>>) = (0..nc)
            .into_par_iter()
            .map(|c| {
                let (mut sy, mut sw) = (vec![0.0; n], vec![0.0; n]);
                for (p, sg) in profiles.iter().zip(sigma) {
                    let off = (p.k0 - k0) as usize;
                    let w = weight(sg[c], cfg);
                    // without a branch, so that the loop vectorises: a
                    // missing value adds zeros (the sums never hold -0.0,
                    // so adding +0.0 leaves their bits as they are)
                    let n = p.values[c].len();
                    for ((y, sy), sw) in p.values[c].iter().zip(&mut sy[off..off + n]).zip(&mut sw[off..off + n]) {
                        let f = y.is_finite();
                        *sy += if f { w * y } else { 0.0 };
                        *sw += if f { w } else { 0.0 };
                    }
                }
                (sy, sw)
            })
            .unzip();
        Sums { k0, sy, sw }
    }

    /// The weighted mean of every run but `run` (with its sigmas
    /// `sigma_run`) on grid indices `lo..hi`; NaN where no other run has a
    /// value.
    pub fn without(&self, run: &GridProfile, sigma_run: &[f64], cfg: &FusionConfig, lo: i64, hi: i64) -> GridProfile {
        let n = (hi - lo).max(0) as usize;
        let values = (0..self.sy.len())
            .map(|c| {
                let w = weight(sigma_run[c], cfg);
                let mut out = vec![f64::NAN; n];
                // the indices of lo..hi that the sums cover, and of those the run's
                let a = lo.max(self.k0);
                let b = hi.min(self.k0 + self.sy[c].len() as i64).max(a);
                let r0 = run.k0.clamp(a, b);
                let r1 = (run.k0 + run.len() as i64).clamp(r0, b);
                let sums = |k: i64, m: i64| {
                    let (i, j) = ((k - self.k0) as usize, (m - self.k0) as usize);
                    self.sy[c][i..j].iter().zip(&self.sw[c][i..j])
                };
                let at = |k: i64| (k - lo) as usize;
                // slices, not lookups per point, so that the loops vectorise
                for (o, (sy, sw)) in out[at(a)..at(r0)].iter_mut().zip(sums(a, r0)) {
                    *o = left_out(*sy, *sw, f64::NAN, w);
                }
                let ys = &run.values[c][(r0 - run.k0) as usize..(r1 - run.k0) as usize];
                for ((o, (sy, sw)), y) in out[at(r0)..at(r1)].iter_mut().zip(sums(r0, r1)).zip(ys) {
                    *o = left_out(*sy, *sw, *y, w);
                }
                for (o, (sy, sw)) in out[at(r1)..at(b)].iter_mut().zip(sums(r1, b)) {
                    *o = left_out(*sy, *sw, f64::NAN, w);
                }
                out
            })
            .collect();
        GridProfile { k0: lo, values }
    }
}

/// RMS residual of each run against the weighted mean of the others, per
/// channel, mm (NaN when the run shares no point with the others).
fn loo_sigmas(profiles: &[&GridProfile], sigma: &[Vec<f64>], cfg: &FusionConfig) -> Vec<Vec<f64>> {
    let sums = Sums::new(profiles, sigma, cfg);
    profiles
        .par_iter()
        .zip(sigma)
        .map(|(p, sg)| sums.residual_rms(p, sg, cfg))
        .collect()
}

impl Sums {
    /// Per channel, the RMS of `run` less the weighted mean of the others
    /// over the points where both have a value ([`Sums::without`] on the
    /// run's span, summed as it goes instead of kept).
    fn residual_rms(&self, run: &GridProfile, sigma_run: &[f64], cfg: &FusionConfig) -> Vec<f64> {
        (0..self.sy.len())
            .map(|c| {
                let w = weight(sigma_run[c], cfg);
                // the run's points the sums cover (all of them: the sums span every run)
                let a = run.k0.max(self.k0);
                let b = (run.k0 + run.len() as i64)
                    .min(self.k0 + self.sy[c].len() as i64)
                    .max(a);
                let (i, j) = ((a - self.k0) as usize, (b - self.k0) as usize);
                let ys = &run.values[c][(a - run.k0) as usize..(b - run.k0) as usize];
                // the squared residuals first, in a loop without branches
                // that vectorises (NaN where not both have a value), then
                // their sum in order
                let sq: Vec<f64> = self.sy[c][i..j]
                    .iter()
                    .zip(&self.sw[c][i..j])
                    .zip(ys)
                    .map(|((sy, sw), y)| {
                        let d = y - left_out(*sy, *sw, *y, w);
                        d * d
                    })
                    .collect();
                let (mut s, mut m) = (0.0, 0usize);
                for v in &sq {
                    if v.is_finite() {
                        s += v;
                        m += 1;
                    }
                }
                if m > 0 {
                    (s / m as f64).sqrt()
                } else {
                    f64::NAN
                }
            })
            .collect()
    }
}

/// Robust fusion: start from equal weights, then estimate each run's sigma
/// against the others and refuse, `cfg.rounds` times. Returns the fused
/// profile and the per-run sigmas (mm, per channel).
pub fn fuse(profiles: &[&GridProfile], cfg: &FusionConfig) -> (Fused, Vec<Vec<f64>>) {
    let (k0, n) = span(profiles);
    let mut sigma = run_sigmas(profiles, cfg);
    let mut fused = weighted(profiles, &sigma, k0, n, cfg);
    if profiles.len() < 2 {
        fused
            .se
            .iter_mut()
            .for_each(|c| c.iter_mut().for_each(|v| *v = f64::NAN));
        sigma.iter_mut().for_each(|v| v.iter_mut().for_each(|s| *s = f64::NAN));
    }
    (fused, sigma)
}

/// The per-run sigmas of [`fuse`] (mm, per channel) without the fused
/// profile: what alignment weighs the other runs by. With fewer than two
/// runs every sigma is 1 (fusion then reports them as NaN).
pub fn run_sigmas(profiles: &[&GridProfile], cfg: &FusionConfig) -> Vec<Vec<f64>> {
    let nc = profiles.first().map_or(0, |p| p.values.len());
    let mut sigma = vec![vec![1.0; nc]; profiles.len()];
    if profiles.len() >= 2 {
        for _ in 0..cfg.rounds {
            let s = loo_sigmas(profiles, &sigma, cfg);
            // a run without overlap keeps the median sigma of the others
            for c in 0..nc {
                let mut known: Vec<f64> = s.iter().map(|v| v[c]).filter(|v| v.is_finite()).collect();
                known.sort_by(f64::total_cmp);
                let med = known.get(known.len() / 2).copied().unwrap_or(1.0);
                for (r, v) in s.iter().enumerate() {
                    sigma[r][c] = if v[c].is_finite() { v[c] } else { med };
                }
            }
        }
    }
    sigma
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn truth(n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| 3.0 * (i as f64 * 0.05).sin() + (i as f64 * 0.013).cos())
            .collect()
    }

    fn pass(t: &[f64], noise: f64, bias: f64, seed: u64) -> GridProfile {
        let mut r = Rng::new(seed);
        GridProfile {
            k0: 100,
            values: vec![t.iter().map(|v| v + bias + noise * r.normal()).collect()],
        }
    }

    fn rms_err(f: &Fused, t: &[f64]) -> f64 {
        (f.values[0].iter().zip(t).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / t.len() as f64).sqrt()
    }

    #[test]
    fn outlier_pass_is_rejected() {
        let n = 4000;
        let t = truth(n);
        // four good passes (0.3 mm noise) and one bad pass (3 mm noise, 4 mm bias)
        let mut runs: Vec<GridProfile> = (0..4).map(|s| pass(&t, 0.3, 0.0, s)).collect();
        runs.push(pass(&t, 3.0, 4.0, 99));
        let refs: Vec<&GridProfile> = runs.iter().collect();
        let (f, sigma) = fuse(&refs, &FusionConfig::default());
        let err = rms_err(&f, &t);
        // the plain mean of the five would be off by 0.8 mm (bias / 5) at least
        assert!(err < 0.25, "fused error {err}");
        assert!(sigma[4][0] > 4.0 * sigma[0][0], "{sigma:?}");
        // the good passes alone: 0.3 / 2 = 0.15 mm; the fused profile is close
        assert!((f.se[0][10] - 0.15).abs() < 0.05, "se {}", f.se[0][10]);
        assert_eq!(f.passes[10], 5);
    }

    #[test]
    fn spike_in_one_pass_is_downweighted() {
        let n = 2000;
        let t = truth(n);
        let mut runs: Vec<GridProfile> = (0..4).map(|s| pass(&t, 0.2, 0.0, 10 + s)).collect();
        for i in 1000..1010 {
            runs[2].values[0][i] += 30.0;
        }
        let refs: Vec<&GridProfile> = runs.iter().collect();
        let (f, _) = fuse(&refs, &FusionConfig::default());
        // a plain mean would be 7.5 mm off there; Huber keeps it near the others
        for (i, t) in t.iter().enumerate().take(1010).skip(1000) {
            assert!((f.values[0][i] - t).abs() < 1.5, "at {i}: {}", f.values[0][i] - t);
        }
    }

    #[test]
    fn leave_one_out_mean_from_sums() {
        // constant passes 1, 2, 4 mm with sigmas 1, 1, 2 (weights 1, 1, 1/4);
        // the second covers only part of the span
        let flat = |v: f64, k0: i64, n: usize| GridProfile {
            k0,
            values: vec![vec![v; n]],
        };
        let runs = [flat(1.0, 0, 100), flat(2.0, 20, 30), flat(4.0, 0, 100)];
        let refs: Vec<&GridProfile> = runs.iter().collect();
        let sigma = vec![vec![1.0], vec![1.0], vec![2.0]];
        let cfg = FusionConfig::default();
        let sums = Sums::new(&refs, &sigma, &cfg);
        let loo = sums.without(&runs[0], &sigma[0], &cfg, -5, 100);
        // outside the span: nothing; where only run 2 is left: 4; with runs 1 and 2: (2 + 1) / 1.25
        assert!(loo.at(0, -1).is_nan());
        assert!((loo.at(0, 5) - 4.0).abs() < 1e-12);
        assert!((loo.at(0, 30) - 3.0 / 1.25).abs() < 1e-12);
    }

    #[test]
    fn error_falls_as_passes_are_added() {
        let n = 3000;
        let t = truth(n);
        let runs: Vec<GridProfile> = (0..8).map(|s| pass(&t, 0.5, 0.0, 50 + s)).collect();
        let mut last = f64::INFINITY;
        for m in [2usize, 4, 8] {
            let refs: Vec<&GridProfile> = runs[..m].iter().collect();
            let (f, _) = fuse(&refs, &FusionConfig::default());
            let err = rms_err(&f, &t);
            // independent noise: 0.5 / sqrt(m)
            assert!((err - 0.5 / (m as f64).sqrt()).abs() < 0.05, "{m} passes: {err}");
            assert!(err < last);
            last = err;
        }
    }
}
