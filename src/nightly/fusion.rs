//! Fusing the passes of a line per grid point: a weighted mean with per-run
//! weights 1/sigma_r^2, sigma_r being the run's RMS residual against the
//! weighted mean of the other runs (leave-one-out, so a run does not vouch
//! for itself), and Huber down-weighting of single values more than
//! `huber_k` sigma from the point's mean (M-estimation, Huber 1964). The
//! uncertainty per point is the standard error of a weighted mean,
//! `1 / sqrt(sum of weights)`, which falls as passes are added.
//!
//!
//! A line whose passes come from more than one vehicle type is then fused
//! again per wavelength band ([`fuse_line`], [`fuse_bands`]): a vehicle's
//! geometric filter (bogie spacing, wheelbase) has blind spots at fixed
//! wavelengths, so its passes share their errors there and a per-pass
//! weight cannot help; a type with other spacings sees into those
//! wavelengths, and each pass is weighted in each band by how well its
//! model did there on validation runs (the bank's `band_accuracy`).
//!
//! Layer: workflows (nightly). May import its siblings' grid types and the
//! bank's accuracy record (`uncertainty::bank`) only; nothing above.

use super::chainage::GridProfile;
use super::select::FUSED_OUTPUTS;
use crate::uncertainty::bank::BandAccuracy;
use rayon::prelude::*;
use realfft::num_complex::Complex;
use realfft::RealFftPlanner;
use std::collections::BTreeMap;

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

/// What per-band fusion knows of a pass: its vehicle type and its models'
/// band accuracies, each with its share of the pass (`RunResult`).
#[derive(Debug, Clone, Copy)]
pub struct PassBands<'a> {
    pub vehicle_type: &'a str,
    /// None when a model of the pass has no band accuracy.
    pub accuracy: Option<&'a [(f64, BandAccuracy)]>,
}

impl PassBands<'_> {
    /// The pass's expected error variance per unit wavenumber in output
    /// `symbol` at wavenumber `k` (1/m): its models' densities mixed by
    /// their shares. None outside the bands measured.
    fn density(&self, symbol: &str, k: f64) -> Option<f64> {
        let mut sum = 0.0;
        for (share, acc) in self.accuracy? {
            sum += share * acc.density(symbol, k)?;
        }
        Some(sum)
    }
}

/// Grid points of zero padding after a line before its spectrum is taken
/// (256 m at 0.25 m): the band weights' impulse responses are about
/// 1 / (band width) = 110 m long, and padding keeps them from wrapping
/// around from one end of the line to the other.
const BAND_PAD: usize = 1024;

/// The fusion of a line ([`fuse`]), then, when its passes come from more
/// than one vehicle type and every pass has band accuracies, per wavelength
/// band ([`fuse_bands`]). Returns the fused profile, the per-run sigmas and,
/// for a line fused per band or one that could not be, a note saying so.
/// A line of one vehicle type is fused by [`fuse`] alone, as before band
/// accuracies existed: its passes share their blind spots, so weighting
/// them per band has nothing to gain.
pub fn fuse_line(
    profiles: &[&GridProfile],
    passes: &[PassBands],
    dx: f64,
    cfg: &FusionConfig,
) -> (Fused, Vec<Vec<f64>>, Option<String>) {
    let (fused, sigma) = fuse(profiles, cfg);
    let types: std::collections::BTreeSet<&str> = passes.iter().map(|p| p.vehicle_type).collect();
    if types.len() < 2 || profiles.len() != passes.len() {
        return (fused, sigma, None);
    }
    let names: Vec<&str> = types.into_iter().collect();
    if passes.iter().any(|p| p.accuracy.is_none()) {
        let note = format!(
            "passes of {} vehicle types ({}) fused with per-pass weights: a bank has no band accuracy \
             (built before it was measured)",
            names.len(),
            names.join(", ")
        );
        return (fused, sigma, Some(note));
    }
    let banded = fuse_bands(profiles, passes, &fused, &sigma, dx, cfg);
    let note = format!(
        "passes of {} vehicle types ({}) fused per wavelength band by their models' validation accuracy",
        names.len(),
        names.join(", ")
    );
    (banded, sigma, Some(note))
}

/// Per-band fusion of passes about the robust fused profile `fused` (with
/// the per-run sigmas `sigma` of [`fuse`]), on a grid of step `dx` m.
///
/// Per channel, each pass's difference from `fused` is clipped at
/// `huber_k` sigma (Huber's psi, so an outlier is down-weighted here as in
/// [`fuse`]), zero where the pass has no value (it adds nothing there),
/// and transformed. In every frequency bin inside the passes' bands the
/// differences are averaged with weights
///
/// `w[p][bin] = 1 / (density_p(bin) (sigma_p / sigma_type(p))^2)`,
///
/// `density_p` being the pass's validation error per unit wavenumber there
/// (its models' band accuracies) and `sigma_type` the median sigma of the
/// line's passes of its vehicle type: validation says how good each type is
/// in each band, the run's leave-one-out sigma how this run compares with
/// the others of its type. Bins outside the bands keep `fused` as it is.
/// Because the mean is linear, adding the averaged differences back to
/// `fused` gives, where every pass covers the point, exactly the per-bin
/// weighted mean of the passes themselves.
///
/// The standard error is `fused`'s scaled by the ratio this weighting
/// predicts between the two means' error over the bands (the same
/// densities and sigmas, passes independent): the passes' coverage of each
/// point is still told by `fused`'s error, the gain by the band weights.
pub fn fuse_bands(
    profiles: &[&GridProfile],
    passes: &[PassBands],
    fused: &Fused,
    sigma: &[Vec<f64>],
    dx: f64,
    cfg: &FusionConfig,
) -> Fused {
    let n = fused.passes.len();
    let len = (n + BAND_PAD).next_power_of_two();
    let mut planner = RealFftPlanner::<f64>::new();
    let (forward, inverse) = (planner.plan_fft_forward(len), planner.plan_fft_inverse(len));
    let nc = fused.values.len();
    let mut out = fused.clone();
    let sig = |p: usize, c: usize| sigma[p][c].max(cfg.sigma_floor_mm);
    for c in 0..nc {
        let symbol = FUSED_OUTPUTS.get(c).map_or("", |o| o.symbol());
        // each pass's sigma against the median of its vehicle type's
        let mut by_type: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        for (p, pb) in passes.iter().enumerate() {
            by_type.entry(pb.vehicle_type).or_default().push(sig(p, c));
        }
        let median: BTreeMap<&str, f64> = by_type
            .into_iter()
            .map(|(t, mut v)| {
                v.sort_by(f64::total_cmp);
                (t, v[v.len() / 2])
            })
            .collect();
        let rel: Vec<f64> = passes
            .iter()
            .enumerate()
            .map(|(p, pb)| (sig(p, c) / median[pb.vehicle_type]).powi(2))
            .collect();
        let bins = len / 2 + 1;
        let (mut num, mut den) = (vec![Complex::new(0.0, 0.0); bins], vec![0.0; bins]);
        let mut buf = forward.make_input_vec();
        let mut spec = forward.make_output_vec();
        let w_time: Vec<f64> = (0..passes.len()).map(|p| 1.0 / (sig(p, c) * sig(p, c))).collect();
        let sum_time: f64 = w_time.iter().sum();
        let weights: Vec<Vec<f64>> = passes
            .iter()
            .enumerate()
            .map(|(p, pb)| {
                (0..bins)
                    .map(|j| {
                        let k = j as f64 / (len as f64 * dx);
                        pb.density(symbol, k).map_or(f64::NAN, |d| 1.0 / (d * rel[p]))
                    })
                    .collect()
            })
            .collect();
        // the bins every pass has a band accuracy for
        let inside: Vec<bool> = (0..bins)
            .map(|j| j > 0 && weights.iter().all(|w| w[j].is_finite() && w[j] > 0.0))
            .collect();
        // the two means' predicted error over the bands (for the standard error)
        let (mut var_band, mut var_time) = (0.0, 0.0);
        for j in (0..bins).filter(|&j| inside[j]) {
            let total: f64 = weights.iter().map(|w| w[j]).sum();
            var_band += 1.0 / total;
            var_time += weights.iter().zip(&w_time).map(|(w, v)| v * v / w[j]).sum::<f64>() / (sum_time * sum_time);
        }
        for (p, prof) in profiles.iter().enumerate() {
            let limit = cfg.huber_k * sig(p, c);
            buf.iter_mut().for_each(|v| *v = 0.0);
            for (i, b) in buf.iter_mut().enumerate().take(n) {
                let (y, f) = (prof.at(c, fused.k0 + i as i64), fused.values[c][i]);
                if y.is_finite() && f.is_finite() {
                    *b = (y - f).clamp(-limit, limit);
                }
            }
            if forward.process(&mut buf, &mut spec).is_err() {
                return fused.clone();
            }
            for j in (0..bins).filter(|&j| inside[j]) {
                num[j] += spec[j] * weights[p][j];
                den[j] += weights[p][j];
            }
        }
        for j in 0..bins {
            spec[j] = if inside[j] {
                num[j] / den[j]
            } else {
                Complex::new(0.0, 0.0)
            };
        }
        // a real signal's first and (even length) last bins are real
        spec[0].im = 0.0;
        spec[bins - 1].im = 0.0;
        if inverse.process(&mut spec, &mut buf).is_err() {
            return fused.clone();
        }
        let ratio = if var_time > 0.0 {
            (var_band / var_time).sqrt()
        } else {
            1.0
        };
        for (i, b) in buf.iter().enumerate().take(n) {
            let f = fused.values[c][i];
            if f.is_finite() {
                out.values[c][i] = f + b / len as f64;
                out.se[c][i] = fused.se[c][i] * ratio;
            }
        }
    }
    out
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

    /// Band accuracies of two types: `a` poor in the long half of the D1
    /// bands and good in the short half, `b` the other way round.
    fn two_accuracies() -> (BandAccuracy, BandAccuracy) {
        let bands = crate::uncertainty::bank::d1_bands();
        let half = bands.len() / 2;
        let acc = |poor_long: bool| BandAccuracy {
            wavelength_m: bands.clone(),
            rms_mm: [(
                "I_ll".to_string(),
                (0..bands.len())
                    .map(|b| if (b < half) == poor_long { 1.0 } else { 0.01 })
                    .collect(),
            )]
            .into(),
            validated_m: 1000.0,
        };
        (acc(true), acc(false))
    }

    /// The naive DFT of `x` (bins 0..=n/2).
    fn dft(x: &[f64]) -> Vec<Complex<f64>> {
        let n = x.len();
        (0..=n / 2)
            .map(|j| {
                x.iter()
                    .enumerate()
                    .map(|(i, v)| {
                        let a = -2.0 * std::f64::consts::PI * (j * i % n) as f64 / n as f64;
                        Complex::new(v * a.cos(), v * a.sin())
                    })
                    .sum()
            })
            .collect()
    }

    /// The real signal of length `n` with the spectrum `s` (bins 0..=n/2).
    fn idft(s: &[Complex<f64>], n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let mut v = s[0].re;
                for (j, c) in s.iter().enumerate().skip(1) {
                    let a = 2.0 * std::f64::consts::PI * (j * i % n) as f64 / n as f64;
                    let twin = if 2 * j == n { 1.0 } else { 2.0 };
                    v += twin * (c.re * a.cos() - c.im * a.sin());
                }
                v / n as f64
            })
            .collect()
    }

    #[test]
    fn band_fusion_recovers_errors_in_disjoint_bands() {
        let (n, dx) = (2048usize, 0.25);
        let (acc_a, acc_b) = two_accuracies();
        let bands = crate::uncertainty::bank::d1_bands();
        let band_of = |j: usize| {
            let k = j as f64 / (n as f64 * dx);
            bands.iter().position(|[l, s]| 1.0 / l <= k && k < 1.0 / s)
        };
        // periodic signals on the span: the truth at every bin up to 1/1.5 m,
        // pass a's error in the long half of D1 (where its model is poor),
        // pass b's in the short half
        let mut rng = Rng::new(5);
        let mut truth = vec![0.0; n];
        let (mut ea, mut eb) = (vec![0.0; n], vec![0.0; n]);
        for j in 1..(n as f64 * dx / 1.5) as usize {
            let wave = |amp: f64, phase: f64| -> Vec<f64> {
                (0..n)
                    .map(|i| amp * (2.0 * std::f64::consts::PI * (j * i) as f64 / n as f64 + phase).cos())
                    .collect()
            };
            let t = wave(1.0 / j as f64, std::f64::consts::TAU * rng.uniform());
            truth.iter_mut().zip(&t).for_each(|(a, b)| *a += b);
            if let Some(b) = band_of(j) {
                let e = wave(0.3, std::f64::consts::TAU * rng.uniform());
                let err = if b < bands.len() / 2 { &mut ea } else { &mut eb };
                err.iter_mut().zip(&e).for_each(|(a, b)| *a += b);
            }
        }
        let pa = GridProfile {
            k0: 0,
            values: vec![truth.iter().zip(&ea).map(|(t, e)| t + e).collect()],
        };
        let pb = GridProfile {
            k0: 0,
            values: vec![truth.iter().zip(&eb).map(|(t, e)| t + e).collect()],
        };
        let refs = [&pa, &pb];
        let cfg = FusionConfig::default();
        let (fused, sigma) = fuse(&refs, &cfg);
        let (sa, sb) = ([(1.0, acc_a.clone())], [(1.0, acc_b.clone())]);
        let passes = [
            PassBands {
                vehicle_type: "a",
                accuracy: Some(&sa),
            },
            PassBands {
                vehicle_type: "b",
                accuracy: Some(&sb),
            },
        ];
        let banded = fuse_bands(&refs, &passes, &fused, &sigma, dx, &cfg);
        // the reference: per bin, the passes' DFTs weighted by 1 / density
        // inside the bands (one pass per type: no relative sigma), the plain
        // fused profile's outside
        let (ya, yb, yf) = (dft(&pa.values[0]), dft(&pb.values[0]), dft(&fused.values[0]));
        let spec: Vec<Complex<f64>> = (0..=n / 2)
            .map(|j| {
                let k = j as f64 / (n as f64 * dx);
                match (acc_a.density("I_ll", k), acc_b.density("I_ll", k)) {
                    (Some(da), Some(db)) if j > 0 => (ya[j] / da + yb[j] / db) / (1.0 / da + 1.0 / db),
                    _ => yf[j],
                }
            })
            .collect();
        let reference = idft(&spec, n);
        let inner = 256..n - 256;
        let rms = |v: &[f64], w: &[f64]| {
            (inner.clone().map(|i| (v[i] - w[i]).powi(2)).sum::<f64>() / inner.len() as f64).sqrt()
        };
        let (err_a, err_b) = (rms(&pa.values[0], &truth), rms(&pb.values[0], &truth));
        let err_fused = rms(&fused.values[0], &truth);
        let err_banded = rms(&banded.values[0], &truth);
        let err_ref = rms(&reference, &truth);
        // each pass errs by about 1.8 mm, their mean by 1.3 mm; the naive
        // per-bin mean, on these periodic signals, recovers the truth all but
        // exactly, and the band fusion within a few percent of a pass's error
        // (it pads the line instead of taking it as periodic, so each pass's
        // error leaks a little into the neighbouring bands)
        assert!(err_a > 1.5 && err_b > 1.5, "passes {err_a} {err_b}");
        assert!(err_fused > 1.0, "per-pass weights {err_fused}");
        assert!(err_ref < 0.01, "reference {err_ref}");
        let scale = err_a.min(err_b);
        assert!(err_banded < 0.06 * scale, "per band {err_banded}");
        let agree = rms(&banded.values[0], &reference);
        assert!(
            agree < 0.06 * scale,
            "band fusion against the naive per-bin mean: {agree}"
        );
        // the standard error falls by what the weights predict, here far below the plain mean's
        assert!(
            banded.se[0][1000] < 0.2 * fused.se[0][1000],
            "se {} {}",
            banded.se[0][1000],
            fused.se[0][1000]
        );
        assert_eq!(banded.passes, fused.passes);
    }

    /// A pass's models' band accuracies with their shares.
    type Shares = [(f64, BandAccuracy)];

    fn with<'a>(types: [&'a str; 4], accs: [Option<&'a Shares>; 4]) -> Vec<PassBands<'a>> {
        types
            .iter()
            .zip(accs)
            .map(|(t, a)| PassBands {
                vehicle_type: t,
                accuracy: a,
            })
            .collect()
    }

    fn same_bits(a: &Fused, b: &Fused) -> bool {
        let bits = |v: &Vec<Vec<f64>>| -> Vec<Vec<u64>> {
            v.iter().map(|c| c.iter().map(|x| x.to_bits()).collect()).collect()
        };
        a.k0 == b.k0 && a.passes == b.passes && bits(&a.values) == bits(&b.values) && bits(&a.se) == bits(&b.se)
    }

    #[test]
    fn one_type_lines_fuse_as_before() {
        let t = truth(3000);
        let runs: Vec<GridProfile> = (0..4).map(|s| pass(&t, 0.4, 0.0, 70 + s)).collect();
        let refs: Vec<&GridProfile> = runs.iter().collect();
        let cfg = FusionConfig::default();
        let (plain, plain_sigma) = fuse(&refs, &cfg);
        let (acc_a, acc_b) = two_accuracies();
        let (sa, sb) = ([(1.0, acc_a)], [(1.0, acc_b)]);
        let (sa, sb): (&Shares, &Shares) = (&sa, &sb);
        // one type, every pass with band accuracies: the plain fusion, bit for bit
        let (f, sigma, note) = fuse_line(
            &refs,
            &with(["e2"; 4], [Some(sa), Some(sb), Some(sa), Some(sb)]),
            0.25,
            &cfg,
        );
        assert!(same_bits(&f, &plain));
        assert_eq!(format!("{sigma:?}"), format!("{plain_sigma:?}"));
        assert_eq!(note, None);
        // two types, one bank without band accuracies: the plain fusion, said so
        let (f, _, note) = fuse_line(
            &refs,
            &with(["e2", "e2", "m1", "m1"], [Some(sa), Some(sa), None, None]),
            0.25,
            &cfg,
        );
        assert!(same_bits(&f, &plain));
        assert!(note.unwrap().contains("per-pass weights"));
        // two types with band accuracies: fused per band
        let (f, _, note) = fuse_line(
            &refs,
            &with(["e2", "e2", "m1", "m1"], [Some(sa), Some(sa), Some(sb), Some(sb)]),
            0.25,
            &cfg,
        );
        assert!(!same_bits(&f, &plain));
        assert!(note.unwrap().contains("per wavelength band"));
    }
}
