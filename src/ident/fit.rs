//! From recordings to a model: channel transforms, resampling, chainage
//! windows, segments, one Gram over all of them, one solve per output.

use super::channels::{thesis_inputs, thesis_outputs, ChannelError, InputExpr, Output};
use super::filter::Poly;
use super::gram::LagGram;
use super::limits::{
    self, memory_limit_bytes, order_flags, MemoryEstimate, ADVISED_ROWS_PER_PARAMETER, MIN_ROWS_PER_PARAMETER,
};
use super::model::{Model, Scales, TargetBand, Training, MODEL_FORMAT};
use super::solve::{solve_normal, Method, POOR_CONDITION};
use super::structure::Structure;
use super::IdentError;
use crate::compute::{Backend, CpuBackend};
use crate::data::resample::{interp, resample};
use crate::data::Recording;
use rayon::prelude::*;

/// Below this speed (m/s) samples are dropped: a standing car feels no track.
pub const MIN_SPEED_MPS: f64 = 1.0;

/// One contiguous stretch of data: outputs and inputs, channel-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub y: Vec<Vec<f64>>,
    pub u: Vec<Vec<f64>>,
}

impl Segment {
    pub fn len(&self) -> usize {
        self.u.first().map_or(0, |c| c.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn reversed(mut self) -> Segment {
        self.y.iter_mut().chain(self.u.iter_mut()).for_each(|c| c.reverse());
        self
    }
}

/// The result of a least-squares fit on segments.
#[derive(Debug, Clone, PartialEq)]
pub struct CoreFit {
    pub poly: Poly,
    pub scales: Scales,
    /// Mean squared residual per output in physical units.
    pub loss: Vec<f64>,
    pub condition: Vec<f64>,
    pub method: Vec<Method>,
    pub rows: usize,
    pub segments: usize,
}

/// Samples summed by one task of [`channel_scales`]; a fixed size, so the
/// summation order (and the bytes) do not depend on the thread count.
const SCALE_BLOCK: usize = 1 << 16;

/// Standard deviation of each channel over all segments (about the mean,
/// which is not removed from the data: MATLAB `arx` fits the data as given).
pub fn channel_scales(segments: &[Segment]) -> (Vec<f64>, Vec<f64>) {
    let ny = segments.first().map_or(0, |s| s.y.len());
    let nu = segments.first().map_or(0, |s| s.u.len());
    let sd = |k: usize| -> f64 {
        let blocks: Vec<&[f64]> = segments
            .iter()
            .flat_map(|seg| if k < ny { &seg.y[k] } else { &seg.u[k - ny] }.chunks(SCALE_BLOCK))
            .collect();
        let sums: Vec<(f64, f64)> = blocks.par_iter().map(|b| sum_and_squares(b)).collect();
        let n: usize = blocks.iter().map(|b| b.len()).sum();
        let (s, s2) = sums.iter().fold((0.0, 0.0), |(s, s2), (a, b)| (s + a, s2 + b));
        let m = s / n.max(1) as f64;
        (s2 / n.max(1) as f64 - m * m).max(0.0).sqrt()
    };
    ((0..ny).map(sd).collect(), (ny..ny + nu).map(sd).collect())
}

/// Sum and sum of squares in eight independent lanes (which the compiler
/// vectorises), combined pairwise.
fn sum_and_squares(v: &[f64]) -> (f64, f64) {
    let (mut s, mut s2) = ([0.0f64; 8], [0.0f64; 8]);
    let mut chunks = v.chunks_exact(8);
    for c in &mut chunks {
        for l in 0..8 {
            s[l] += c[l];
            s2[l] += c[l] * c[l];
        }
    }
    let pairwise = |a: [f64; 8]| ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
    let rest = chunks.remainder();
    (
        pairwise(s) + rest.iter().sum::<f64>(),
        pairwise(s2) + rest.iter().map(|x| x * x).sum::<f64>(),
    )
}

/// The lagged Gram of standardised [y; u] over all segments, on `backend`.
pub fn build_gram(
    backend: &dyn Backend,
    segments: &[Segment],
    max_lag: usize,
    sy: &[f64],
    su: &[f64],
) -> Result<LagGram, IdentError> {
    let z: Vec<Vec<&[f64]>> = segments
        .iter()
        .map(|seg| seg.y.iter().chain(&seg.u).map(|c| c.as_slice()).collect())
        .collect();
    let scales: Vec<f64> = sy.iter().chain(su).copied().collect();
    Ok(backend.gram_standardised(&z, &scales, max_lag)?)
}

/// Least squares of `structure` on segments, standardising every channel by
/// its standard deviation first (the scales are recorded). `ridge` adds
/// ridge x rows to the diagonal of the standardised normal matrix.
pub fn fit_segments(segments: &[Segment], structure: &Structure, ridge: f64) -> Result<CoreFit, IdentError> {
    fit_segments_with(&CpuBackend, segments, structure, ridge)
}

/// [`fit_segments`] with the Gram built on a chosen backend, within the
/// default memory limit.
pub fn fit_segments_with(
    backend: &dyn Backend,
    segments: &[Segment],
    structure: &Structure,
    ridge: f64,
) -> Result<CoreFit, IdentError> {
    fit_segments_within(backend, segments, structure, ridge, memory_limit_bytes(None))
}

/// [`fit_segments_with`] within `memory_limit` bytes. Before anything is
/// allocated: the orders and ridge are checked against their ranges, the
/// structure against the channels, the data against the model's history
/// and the rows it needs per parameter, and the peak memory against the
/// limit.
pub fn fit_segments_within(
    backend: &dyn Backend,
    segments: &[Segment],
    structure: &Structure,
    ridge: f64,
    memory_limit: u64,
) -> Result<CoreFit, IdentError> {
    let first = segments
        .first()
        .ok_or_else(|| IdentError::NoData("no segments".into()))?;
    let (ny, nu) = (first.y.len(), first.u.len());
    limits::check_orders_for(structure, ny)?;
    limits::check_ridge(ridge)?;
    structure.check(ny, nu)?;
    if segments.iter().any(|s| s.y.len() != ny || s.u.len() != nu) {
        return Err(IdentError::Invalid(
            "segments differ in their numbers of channels".into(),
        ));
    }
    let lower = order_flags(structure);
    check_rows(segments, structure, lower)?;
    let mut need = segment_memory(segments, structure, &format!("lower {lower}"));
    need.add("segments", data_bytes(segments), "give less data");
    need.check("the fit", memory_limit)?;
    let (sy, su) = channel_scales(segments);
    for (k, s) in sy.iter().chain(&su).enumerate() {
        if s.is_nan() || *s <= 0.0 {
            let name = if k < ny {
                format!("output {k}")
            } else {
                format!("input {}", k - ny)
            };
            return Err(IdentError::Constant(name));
        }
    }
    let max_lag = structure.max_lag(ny, nu);
    let gram = build_gram(backend, segments, max_lag, &sy, &su)?;
    solve_designs(&gram, structure, ny, nu, ridge, &sy, &su)
}

/// One solve per output from a Gram (shared by the CPU and GPU Gram builds).
pub fn solve_designs(
    gram: &LagGram,
    structure: &Structure,
    ny: usize,
    nu: usize,
    ridge: f64,
    sy: &[f64],
    su: &[f64],
) -> Result<CoreFit, IdentError> {
    let designs = structure.designs(ny, nu);
    let layout = structure.layout(ny, nu);
    let b_first = layout.b_first_lag;
    let mut poly = Poly {
        ny,
        nu,
        a: vec![vec![0.0; ny * ny]; layout.a_len],
        b: vec![vec![0.0; ny * nu]; layout.b_len],
        b_first_lag: b_first,
    };
    let scale = |ch: usize| if ch < ny { sy[ch] } else { su[ch - ny] };
    let (mut loss, mut condition, mut method) = (Vec::new(), Vec::new(), Vec::new());
    for (i, d) in designs.iter().enumerate() {
        let p = d.terms.len();
        let idx = |t: &super::structure::Term| gram.index(t.lag, t.channel);
        let dim = gram.dim();
        let a: Vec<f64> = d
            .terms
            .iter()
            .flat_map(|r| d.terms.iter().map(move |c| (idx(r), idx(c))))
            .map(|(r, c)| gram.g[r * dim + c])
            .collect();
        let ti = idx(&d.target);
        let b: Vec<f64> = d.terms.iter().map(|r| gram.g[idx(r) * dim + ti]).collect();
        let yy = gram.g[ti * dim + ti];
        let sol = solve_normal(&a, &b, yy, ridge * gram.rows as f64, None);
        if sol.condition > POOR_CONDITION {
            tracing::warn!(
                "output {i}: normal matrix condition number {:.3e} is poor; consider lower orders or --ridge",
                sol.condition
            );
        }
        debug_assert_eq!(sol.theta.len(), p);
        for (t, th) in d.terms.iter().zip(&sol.theta) {
            let phys = th * sy[i] / scale(t.channel);
            if t.channel < ny {
                poly.a[t.lag - 1][i * ny + t.channel] = -phys;
            } else {
                let m = (input_lag(structure, t.lag) - b_first) as usize;
                poly.b[m][i * nu + t.channel - ny] = phys;
            }
        }
        loss.push(sol.rss / gram.rows as f64 * sy[i] * sy[i]);
        // JSON has no infinity: a singular matrix records f64::MAX.
        condition.push(sol.condition.min(f64::MAX));
        method.push(sol.method);
    }
    Ok(CoreFit {
        poly,
        scales: Scales {
            inputs: su.to_vec(),
            outputs: sy.to_vec(),
        },
        loss,
        condition,
        method,
        rows: gram.rows,
        segments: gram.segments,
    })
}

/// Input lag, in the output's time frame, of a term at Gram lag `lag`.
fn input_lag(structure: &Structure, lag: usize) -> i64 {
    match structure {
        Structure::Arx { .. } => lag as i64,
        Structure::Fir { lead, .. } => lag as i64 - *lead as i64,
    }
}

/// How recordings become training data.
#[derive(Debug, Clone)]
pub struct FitConfig {
    pub structure: Structure,
    pub inputs: Vec<InputExpr>,
    pub outputs: Vec<Output>,
    pub reverse: bool,
    /// Chainage window on `x`, m.
    pub from_m: Option<f64>,
    pub to_m: Option<f64>,
    /// Model sample rate; None keeps the data's own.
    pub rate_hz: Option<f64>,
    /// Fit on a chainage grid with this step, m, instead of in time.
    pub step_m: Option<f64>,
    pub target_band: TargetBand,
    pub ridge: f64,
    /// Remove each channel's mean per recording before fitting (recorded).
    pub detrend: bool,
    /// Contract the poles of an unstable fitted model inside the unit circle.
    pub stabilise: bool,
    /// LPV polynomial orders in (speed, mass); None fits an ordinary model.
    pub lpv_orders: Option<(usize, usize)>,
}

/// The uniform grid a model's signals are sampled on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Grid {
    /// Time samples at this rate, Hz (the thesis's choice).
    Time(f64),
    /// Chainage samples this far apart, m. The wheel-rail geometry (bogie
    /// and wheelset spacing) then sits at the same lags whatever the speed,
    /// so one model serves runs whose speed varies.
    Distance(f64),
}

impl Default for FitConfig {
    /// The defaults of `fleetgeom fit`: ARX na = nb = 10, nk = 1 (the
    /// thesis's orders) from the thesis's inputs to I_ll, I_vl, I_e, not
    /// reversed, the whole data at its own sample rate on a time grid, raw
    /// target, no ridge, no detrending, no stabilisation, not LPV. (The
    /// command's FIR defaults, lead = lag = 20, apply with `--structure fir`.)
    fn default() -> Self {
        let (inputs, outputs) = (thesis_inputs(), thesis_outputs());
        FitConfig {
            structure: Structure::arx_scalar(outputs.len(), inputs.len(), 10, 10, 1),
            inputs,
            outputs,
            reverse: false,
            from_m: None,
            to_m: None,
            rate_hz: None,
            step_m: None,
            target_band: TargetBand::Raw,
            ridge: 0.0,
            detrend: false,
            stabilise: false,
            lpv_orders: None,
        }
    }
}

impl FitConfig {
    /// The grid of the fit, given the time rate it would otherwise use.
    pub fn grid(&self, rate_hz: f64) -> Grid {
        self.step_m.map_or(Grid::Time(rate_hz), Grid::Distance)
    }

    /// Input channels the structure sees: the base inputs, times the LPV
    /// basis terms.
    pub fn model_inputs(&self) -> usize {
        self.inputs.len() * self.lpv_orders.map_or(1, |(s, m)| 1 + s + m)
    }

    /// Checks every field against its documented range (`ident::limits`)
    /// without touching data, and returns the configuration: the
    /// `ParamGuard` of linfa. Errors name the command-line flag and are
    /// usage errors ([`IdentError::is_usage`]). [`fit`] checks too; call
    /// this first to refuse bad usage before reading any data.
    pub fn check(self) -> Result<FitConfig, IdentError> {
        self.check_ref()?;
        Ok(self)
    }

    /// [`FitConfig::check`] on a borrowed configuration.
    pub fn check_ref(&self) -> Result<&FitConfig, IdentError> {
        use limits::{check_range, param};
        if self.inputs.is_empty() || self.inputs.len() > limits::MAX_INPUTS {
            return Err(param(
                "--input",
                format!("({} given)", self.inputs.len()),
                format!("a model needs 1 to {} inputs", limits::MAX_INPUTS),
            ));
        }
        for (k, e) in self.inputs.iter().enumerate() {
            if self.inputs[..k].iter().any(|o| o.text() == e.text()) {
                return Err(param("--input", e.text(), "is given twice"));
            }
        }
        if self.outputs.is_empty() {
            return Err(param("--output", "(none given)", "a model needs at least one output"));
        }
        for (k, o) in self.outputs.iter().enumerate() {
            if self.outputs[..k].contains(o) {
                return Err(param("--output", o.symbol(), "is given twice"));
            }
        }
        if let Some((speed, mass)) = self.lpv_orders {
            for (flag, v) in [("--lpv-speed-order", speed), ("--lpv-mass-order", mass)] {
                if v > limits::MAX_LPV_ORDER {
                    return Err(param(flag, v, format!("must be at most {}", limits::MAX_LPV_ORDER)));
                }
            }
        }
        limits::check_orders_for(&self.structure, self.outputs.len())?;
        self.structure.check(self.outputs.len(), self.model_inputs())?;
        for (flag, v) in [("--train-from", self.from_m), ("--train-to", self.to_m)] {
            if let Some(v) = v.filter(|v| !v.is_finite()) {
                return Err(param(flag, v, "must be a finite chainage in m"));
            }
        }
        if let (Some(from), Some(to)) = (self.from_m, self.to_m) {
            if from >= to {
                return Err(param("--train-to", to, format!("must be above --train-from {from}")));
            }
        }
        if let Some(r) = self.rate_hz {
            check_range("--rate", r, limits::MIN_RATE_HZ, limits::MAX_RATE_HZ, " Hz")?;
        }
        if let Some(s) = self.step_m {
            check_range("--step-m", s, limits::MIN_STEP_M, limits::MAX_STEP_M, " m")?;
        }
        limits::check_ridge(self.ridge)?;
        Ok(self)
    }
}

/// A recording's signals on a model's grid.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    pub x_reported: Option<Vec<f64>>,
    pub speed: Vec<f64>,
    pub u: Vec<Vec<f64>>,
    pub y: Option<Vec<Vec<f64>>>,
}

/// Evaluates the model's channels on a recording and puts them on `grid`.
/// Outputs come from the truth when `with_truth`, band-passed in the
/// distance domain when a target band is set.
pub fn prepare(
    rec: &Recording,
    inputs: &[InputExpr],
    outputs: &[Output],
    grid: Grid,
    band: TargetBand,
    with_truth: bool,
    name: &str,
) -> Result<Prepared, IdentError> {
    let ch_err = |source: ChannelError| IdentError::Channel {
        file: name.to_string(),
        source,
    };
    let u = inputs
        .iter()
        .map(|e| e.eval(rec))
        .collect::<Result<Vec<_>, _>>()
        .map_err(ch_err)?;
    let y = if with_truth {
        let truth = rec.truth.as_ref().ok_or_else(|| ch_err(ChannelError::NoTruth))?;
        Some(
            outputs
                .iter()
                .map(|o| {
                    let raw = o.truth(truth);
                    match band.wavelengths() {
                        None => raw,
                        Some((lo, hi)) => band_in_distance(&rec.x, &raw, lo, hi),
                    }
                })
                .collect::<Vec<_>>(),
        )
    } else {
        None
    };
    match grid {
        Grid::Time(rate_hz) => Ok(on_time_grid(rec, u, y, rate_hz)),
        Grid::Distance(step_m) => on_distance_grid(rec, u, y, step_m, name),
    }
}

fn on_time_grid(rec: &Recording, u: Vec<Vec<f64>>, y: Option<Vec<Vec<f64>>>, rate_hz: f64) -> Prepared {
    let from = rec.meta.sample_rate_hz;
    let rs = |v: &[f64]| resample(v, from, rate_hz);
    let u: Vec<Vec<f64>> = u.iter().map(|c| rs(c)).collect();
    let y = y.map(|y| y.iter().map(|c| rs(c)).collect());
    let n_out = u.first().map_or(0, |c| c.len());
    // Positions and speed are interpolated, not low-passed: they are smooth.
    let resample_lin = |v: &[f64]| -> Vec<f64> {
        if (from - rate_hz).abs() <= 1e-12 * from {
            return v.to_vec();
        }
        (0..n_out)
            .map(|k| {
                let pos = (k as f64 * from / rate_hz).min((v.len() - 1) as f64);
                let i = (pos.floor() as usize).min(v.len().saturating_sub(2));
                let f = pos - i as f64;
                if v.len() == 1 {
                    v[0]
                } else {
                    v[i] + f * (v[i + 1] - v[i])
                }
            })
            .collect()
    };
    let t0 = rec.t.first().copied().unwrap_or(0.0);
    Prepared {
        t: (0..n_out).map(|k| t0 + k as f64 / rate_hz).collect(),
        x: resample_lin(&rec.x),
        x_reported: rec.x_reported.as_deref().map(resample_lin),
        speed: resample_lin(&rec.speed),
        u,
        y,
    }
}

/// Linear interpolation onto distances `k step_m` run since the start, as
/// the train's own speed integrates them (no positioning needed, so jitter
/// in a reported position cannot bend the grid); `x` is carried along. Where
/// the train stands, the grid takes the values at the end of the stop, and
/// the speed there (interpolated) masks it. Samples arrive speed / rate apart,
/// so a step no finer than that loses nothing the recording holds.
fn on_distance_grid(
    rec: &Recording,
    u: Vec<Vec<f64>>,
    y: Option<Vec<Vec<f64>>>,
    step_m: f64,
    name: &str,
) -> Result<Prepared, IdentError> {
    if !(step_m.is_finite() && step_m > 0.0) {
        return Err(IdentError::Invalid(format!("grid step {step_m} m must be positive")));
    }
    if rec.speed.iter().any(|v| v.is_nan() || *v < 0.0) {
        return Err(IdentError::Invalid(format!(
            "{name}: speed is negative or missing somewhere, so the run cannot go on a distance grid"
        )));
    }
    let mut run = vec![0.0; rec.len()];
    for k in 1..rec.len() {
        run[k] = run[k - 1] + 0.5 * (rec.speed[k] + rec.speed[k - 1]) * (rec.t[k] - rec.t[k - 1]);
    }
    let end = run.last().copied().unwrap_or(0.0);
    let n = (end / step_m + 1e-9).floor() as usize + 1;
    // The last point may overshoot the end by rounding: it is the end.
    let grid: Vec<f64> = (0..n).map(|k| (k as f64 * step_m).min(end)).collect();
    let at = |v: &[f64]| -> Vec<f64> { grid.iter().map(|g| interp(&run, v, *g)).collect() };
    Ok(Prepared {
        t: at(&rec.t),
        x: at(&rec.x),
        x_reported: rec.x_reported.as_deref().map(at),
        speed: at(&rec.speed),
        u: u.iter().map(|c| at(c)).collect(),
        y: y.map(|y| y.iter().map(|c| at(c)).collect()),
    })
}

/// Band-passes a signal sampled at chainages `x` (non-decreasing, with
/// possible stops) by going to a uniform 0.25 m grid and back.
pub fn band_in_distance(x: &[f64], v: &[f64], lo: f64, hi: f64) -> Vec<f64> {
    const DX: f64 = 0.25;
    if x.len() < 2 || x[x.len() - 1] - x[0] < 2.0 * hi {
        return vec![0.0; v.len()];
    }
    let n = ((x[x.len() - 1] - x[0]) / DX).floor() as usize + 1;
    let grid: Vec<f64> = (0..n).map(|k| interp(x, v, x[0] + k as f64 * DX)).collect();
    let f = crate::track::bands::band_pass(&grid, DX, lo, hi);
    let gx: Vec<f64> = (0..n).map(|k| x[0] + k as f64 * DX).collect();
    x.iter()
        .map(|xi| {
            let r = interp(&gx, &f, *xi);
            if r.is_nan() {
                f[n - 1]
            } else {
                r
            }
        })
        .collect()
}

/// A chainage window in words, for messages: "in the whole record",
/// "from 100 m", "up to 900 m" or "inside the chainage window 100..900 m".
pub fn window_text(from_m: Option<f64>, to_m: Option<f64>) -> String {
    match (from_m, to_m) {
        (None, None) => "in the whole record".to_string(),
        (Some(a), None) => format!("from {a} m"),
        (None, Some(b)) => format!("up to {b} m"),
        (Some(a), Some(b)) => format!("inside the chainage window {a}..{b} m"),
    }
}

/// Splits a prepared recording into segments inside the chainage window and
/// above the minimum speed.
pub fn segments_of(p: &Prepared, from_m: Option<f64>, to_m: Option<f64>, detrend: bool) -> Vec<Segment> {
    let y = p.y.as_ref().expect("training data carries outputs");
    let keep: Vec<bool> = (0..p.x.len())
        .map(|k| from_m.is_none_or(|f| p.x[k] >= f) && to_m.is_none_or(|t| p.x[k] < t) && p.speed[k] >= MIN_SPEED_MPS)
        .collect();
    let mut out = Vec::new();
    let mut k = 0;
    while k < keep.len() {
        if !keep[k] {
            k += 1;
            continue;
        }
        let start = k;
        while k < keep.len() && keep[k] {
            k += 1;
        }
        let cut = |c: &Vec<f64>| c[start..k].to_vec();
        let mut seg = Segment {
            y: y.iter().map(cut).collect(),
            u: p.u.iter().map(cut).collect(),
        };
        if detrend {
            for c in seg.y.iter_mut().chain(seg.u.iter_mut()) {
                let m = c.iter().sum::<f64>() / c.len() as f64;
                c.iter_mut().for_each(|v| *v -= m);
            }
        }
        out.push(seg);
    }
    out
}

/// The training recordings on the fit's grid, with their truth, in
/// parallel; and the time rate the grid uses (`rate_hz`, or the first
/// recording's own). Within the default memory limit.
pub fn prepare_training(
    recordings: &[(String, Recording)],
    cfg: &FitConfig,
) -> Result<(f64, Vec<Prepared>), IdentError> {
    prepare_training_within(recordings, cfg, memory_limit_bytes(None))
}

/// [`prepare_training`] within `memory_limit` bytes: the configuration is
/// checked, and the memory the fit would need (the signals on the new grid,
/// whose length is rate x duration or distance / step, and at least one
/// Gram and solve of the structure) is estimated from the recordings'
/// lengths before anything is resampled.
pub fn prepare_training_within(
    recordings: &[(String, Recording)],
    cfg: &FitConfig,
    memory_limit: u64,
) -> Result<(f64, Vec<Prepared>), IdentError> {
    cfg.check_ref()?;
    let first = recordings
        .first()
        .ok_or_else(|| IdentError::NoData("no recordings given".into()))?;
    let rate = cfg.rate_hz.unwrap_or(first.1.meta.sample_rate_hz);
    if rate.is_nan() || rate <= 0.0 {
        return Err(IdentError::Invalid(format!("sample rate {rate} Hz must be positive")));
    }
    preparation_memory(recordings, cfg, rate).check("the fit", memory_limit)?;
    let prepared = recordings
        .par_iter()
        .map(|(name, rec)| {
            prepare(
                rec,
                &cfg.inputs,
                &cfg.outputs,
                cfg.grid(rate),
                cfg.target_band,
                true,
                name,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((rate, prepared))
}

/// Samples a recording has on `grid`, as [`prepare`] makes them (0 where
/// the recording's rate or speed is unusable: preparing it fails anyway).
fn grid_len(rec: &Recording, grid: Grid) -> f64 {
    let n = rec.len();
    if n == 0 {
        return 0.0;
    }
    let len = match grid {
        Grid::Time(rate) => {
            let from = rec.meta.sample_rate_hz;
            if (from - rate).abs() <= 1e-12 * from {
                n as f64
            } else {
                ((n - 1) as f64 / from * rate + 1e-9).floor() + 1.0
            }
        }
        Grid::Distance(step) => {
            let run: f64 = (1..n)
                .map(|k| 0.5 * (rec.speed[k] + rec.speed[k - 1]) * (rec.t[k] - rec.t[k - 1]))
                .sum();
            (run / step + 1e-9).floor() + 1.0
        }
    };
    if len.is_nan() {
        0.0
    } else {
        len
    }
}

/// What lowers the signals' memory on this configuration's grid.
fn signal_hint(cfg: &FitConfig) -> &'static str {
    match (cfg.step_m, cfg.rate_hz) {
        (Some(_), _) => "raise --step-m, or give less data",
        (None, Some(_)) => "lower --rate, or give less data",
        (None, None) => "give less data, or resample it with a lower --rate",
    }
}

/// The fit's peak memory estimated before preparing: every recording's
/// channels at its own rate and on the fit's grid (several copies: the
/// evaluated channels, the resampled ones, the LPV expansion, the
/// segments), the band-pass grids, and one Gram build and solve.
fn preparation_memory(recordings: &[(String, Recording)], cfg: &FitConfig, rate: f64) -> MemoryEstimate {
    let (ny, nu, nuk) = (cfg.outputs.len(), cfg.inputs.len(), cfg.model_inputs());
    let k = nuk / nu.max(1);
    let grid = cfg.grid(rate);
    let (mut signals, mut longest) = (0.0, 0.0f64);
    for (_, rec) in recordings {
        let (n_in, n_out) = (rec.len() as f64, grid_len(rec, grid));
        // Inputs and truth at the recording's rate, plus the distance run.
        signals += 8.0 * (ny + nu + 1) as f64 * n_in;
        // Resampled inputs and outputs, t, x, x_reported and speed, the
        // expanded inputs, and the segments cut from them.
        signals += 8.0 * (2 * ny + nu + 2 * nuk + 4) as f64 * n_out;
        if cfg.lpv_orders.is_some() {
            // One small vector of basis values per sample.
            signals += n_out * (8 * k + 48) as f64;
        }
        if cfg.target_band.wavelengths().is_some() {
            // A 0.25 m grid over the chainage span, with the filter's work.
            let span = rec.x.last().copied().unwrap_or(0.0) - rec.x.first().copied().unwrap_or(0.0);
            signals += 8.0 * 12.0 * (span.abs() / 0.25 + 1.0);
        }
        longest = longest.max(n_out);
    }
    let mut need = MemoryEstimate::default();
    need.add("signals", signals, signal_hint(cfg));
    let lower = format!("lower {}", order_flags(&cfg.structure));
    let solve = solve_memory(ny, nuk, &cfg.structure, 1, longest as usize, &lower);
    need.parts.extend(solve.parts);
    need
}

/// The peak memory of building the Gram of `segments` segments (the longest
/// `longest` samples) for `structure` and solving it: the Grams of
/// [`gram_set_bytes`]; the per-block
/// lagged correlations of the segments being summed; the normal matrix of
/// one output with its factors; the companion matrix of the stability check.
pub(crate) fn solve_memory(
    ny: usize,
    nu: usize,
    structure: &Structure,
    segments: usize,
    longest: usize,
    lower: &str,
) -> MemoryEstimate {
    let c = (ny + nu) as f64;
    let lags = structure.max_lag(ny, nu) as f64 + 1.0;
    let concurrent = rayon::current_num_threads().min(segments.max(1)) as f64;
    let blocks = longest.div_ceil(super::gram::BLOCK).max(1) as f64;
    let params = structure.parameter_counts(ny, nu).into_iter().max().unwrap_or(0) as f64;
    let companion = (ny * structure.layout(ny, nu).a_len) as f64;
    let mut need = MemoryEstimate::default();
    need.add("Gram matrices", gram_set_bytes(ny, nu, structure, segments), lower);
    need.add("lagged correlations", concurrent * blocks * lags * c * c * 8.0, lower);
    need.add("normal equations", 6.0 * params * params * 8.0, lower);
    need.add("stability check", 4.0 * companion * companion * 8.0, "lower --na");
    need
}

/// Bytes of the Grams held while `segments` segments are summed: one per
/// group of eight (the CPU backend's task size), all held until they are
/// added to the total.
pub(crate) fn gram_set_bytes(ny: usize, nu: usize, structure: &Structure, segments: usize) -> f64 {
    let dim = (structure.max_lag(ny, nu) as f64 + 1.0) * (ny + nu) as f64;
    (segments.div_ceil(8) + 1) as f64 * dim * dim * 8.0
}

/// Bytes of the segments' samples.
pub(crate) fn data_bytes(segments: &[Segment]) -> f64 {
    segments
        .iter()
        .map(|s| (s.y.len() + s.u.len()) as f64 * s.len() as f64 * 8.0)
        .sum()
}

/// [`solve_memory`] for these segments.
fn segment_memory(segments: &[Segment], structure: &Structure, lower: &str) -> MemoryEstimate {
    let (ny, nu) = segments.first().map_or((0, 0), |s| (s.y.len(), s.u.len()));
    let longest = segments.iter().map(Segment::len).max().unwrap_or(0);
    solve_memory(ny, nu, structure, segments.len(), longest, lower)
}

/// Flags that shorten a structure's history.
fn history_flags(structure: &Structure) -> &'static str {
    match structure {
        Structure::Arx { .. } => "--na/--nb/--nk",
        Structure::Fir { .. } => "--lead/--lag",
    }
}

/// Refuses training data that cannot determine the structure: no segment
/// longer than the model's history (segments no longer than it are
/// skipped, as they have no usable row), or fewer than
/// [`MIN_ROWS_PER_PARAMETER`] usable rows per parameter of an output
/// (warning below [`ADVISED_ROWS_PER_PARAMETER`]).
/// `lower` names what reduces the parameters.
pub(crate) fn check_rows(segments: &[Segment], structure: &Structure, lower: &str) -> Result<(), IdentError> {
    let (ny, nu) = segments.first().map_or((0, 0), |s| (s.y.len(), s.u.len()));
    let history = structure.max_lag(ny, nu);
    let longest = segments.iter().map(Segment::len).max().unwrap_or(0);
    if longest <= history {
        return Err(IdentError::HistoryTooLong {
            history,
            longest,
            lower: history_flags(structure).into(),
        });
    }
    let rows: usize = segments.iter().map(|s| s.len().saturating_sub(history)).sum();
    let params = structure.parameter_counts(ny, nu).into_iter().max().unwrap_or(0);
    let need = params.saturating_mul(MIN_ROWS_PER_PARAMETER);
    if rows < need {
        return Err(IdentError::TooFewRows {
            rows,
            params,
            need,
            lower: lower.into(),
        });
    }
    if rows < params.saturating_mul(ADVISED_ROWS_PER_PARAMETER) {
        tracing::warn!(
            "{rows} usable rows for {params} parameters per output: below {ADVISED_ROWS_PER_PARAMETER} \
             per parameter the fit is noisy and its loss optimistic; give more data or lower {lower}"
        );
    }
    Ok(())
}

/// Fits a model to named recordings within the default memory limit.
pub fn fit(recordings: &[(String, Recording)], cfg: &FitConfig, backend: &dyn Backend) -> Result<Model, IdentError> {
    fit_within(recordings, cfg, backend, memory_limit_bytes(None))
}

/// Fits a model to named recordings, refusing before any large allocation
/// a configuration outside its ranges, data too short for the structure,
/// and a job whose estimated memory exceeds `memory_limit` bytes; and,
/// after the solve, a model that a model file could not hold (unstable
/// without `stabilise`, non-finite or absurd coefficients).
pub fn fit_within(
    recordings: &[(String, Recording)],
    cfg: &FitConfig,
    backend: &dyn Backend,
    memory_limit: u64,
) -> Result<Model, IdentError> {
    let (rate, prepared) = prepare_training_within(recordings, cfg, memory_limit)?;
    let lpv = cfg
        .lpv_orders
        .map(|(ps, pm)| lpv_basis(&prepared, recordings, ps, pm))
        .transpose()?;
    let mut prepared = prepared;
    if let Some(l) = &lpv {
        for (p, (_, r)) in prepared.iter_mut().zip(recordings) {
            p.u = l.expand(&p.u, &p.speed, r.meta.mass_kg);
        }
    }
    let mean_speed = {
        let s: Vec<f64> = prepared
            .iter()
            .flat_map(|p| p.speed.iter().copied())
            .filter(|v| *v >= MIN_SPEED_MPS)
            .collect();
        (!s.is_empty()).then(|| s.iter().sum::<f64>() / s.len() as f64)
    };
    let mut segments: Vec<Segment> = prepared
        .iter()
        .flat_map(|p| segments_of(p, cfg.from_m, cfg.to_m, cfg.detrend))
        .collect();
    // The segments hold what the fit needs: the full signals go before the Gram is built.
    drop(prepared);
    if cfg.reverse {
        segments = segments.into_iter().map(Segment::reversed).collect();
    }
    if segments.is_empty() {
        return Err(IdentError::NoData(format!(
            "no samples {} above {MIN_SPEED_MPS} m/s",
            window_text(cfg.from_m, cfg.to_m)
        )));
    }
    let core = fit_segments_within(backend, &segments, &cfg.structure, cfg.ridge, memory_limit)?;
    drop(segments);
    let mut poly = core.poly.clone();
    let rho = poly.spectral_radius();
    let mut stabilised = None;
    if rho >= 1.0 {
        if !cfg.stabilise {
            return Err(IdentError::Unstable(rho));
        }
        let f = 0.995 / rho;
        poly.contract_poles(f);
        stabilised = Some(f);
        tracing::warn!("fitted model is unstable (spectral radius {rho:.4}); poles contracted by {f:.4}");
    }
    let masses: Vec<f64> = recordings.iter().map(|(_, r)| r.meta.mass_kg).collect();
    let mut model = Model {
        format: MODEL_FORMAT.to_string(),
        structure: cfg.structure.clone(),
        reverse: cfg.reverse,
        inputs: cfg.inputs.clone(),
        outputs: cfg.outputs.clone(),
        // On a distance grid: the equivalent rate at the mean training speed,
        // so that frequency-domain tools read the model at that speed.
        sample_rate_hz: match (cfg.step_m, mean_speed) {
            (Some(step), Some(v)) => v / step,
            _ => rate,
        },
        step_m: cfg.step_m,
        target_band: cfg.target_band,
        scales: core.scales.clone(),
        coefficients: super::model::Coefficients {
            a: vec![],
            b: vec![],
            b_first_lag: 0,
        },
        spectral_radius: rho,
        stabilised,
        nominal_mass_kg: Some(masses.iter().sum::<f64>() / masses.len() as f64),
        nominal_speed_mps: mean_speed,
        vehicle_type: Some(recordings[0].1.meta.vehicle_type.clone()).filter(|s| !s.is_empty()),
        lpv: None,
        training: Training {
            data: recordings.iter().map(|(n, _)| n.clone()).collect(),
            segments: core.segments,
            samples: core.rows,
            from_m: cfg.from_m,
            to_m: cfg.to_m,
            loss: core.loss.clone(),
            condition_number: core.condition.clone(),
            method: core.method.clone(),
            ridge: cfg.ridge,
            detrend: cfg.detrend,
        },
    };
    model.lpv = lpv;
    model.set_poly(&poly);
    // What a model file must satisfy, a fit must too (stability is settled above).
    model.check_fields().map_err(|what| {
        IdentError::Invalid(format!(
            "the fitted model is not usable ({what}); lower the orders or add --ridge"
        ))
    })?;
    Ok(model)
}

/// LPV normalisation from the training data: speed and mass centred on their
/// means and scaled by their half ranges.
fn lpv_basis(
    prepared: &[Prepared],
    recordings: &[(String, Recording)],
    speed_order: usize,
    mass_order: usize,
) -> Result<super::lpv::Lpv, IdentError> {
    let speeds: Vec<f64> = prepared
        .iter()
        .flat_map(|p| p.speed.iter().copied())
        .filter(|v| *v >= MIN_SPEED_MPS)
        .collect();
    let masses: Vec<f64> = recordings.iter().map(|(_, r)| r.meta.mass_kg).collect();
    let span = |v: &[f64]| {
        let (lo, hi) = v
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)));
        ((lo + hi) / 2.0, (hi - lo) / 2.0)
    };
    let (sr, ss) = span(&speeds);
    let (mr, ms) = span(&masses);
    if speed_order > 0 && (ss.is_nan() || ss <= 0.05) {
        return Err(IdentError::Invalid(
            "an LPV speed order needs training data at several speeds".into(),
        ));
    }
    if mass_order > 0 && (ms.is_nan() || ms <= 1.0) {
        return Err(IdentError::Invalid(
            "an LPV mass order needs training runs at several masses".into(),
        ));
    }
    Ok(super::lpv::Lpv {
        speed_order,
        mass_order,
        speed_ref_mps: sr,
        speed_span_mps: if ss > 0.05 { ss } else { 1.0 },
        mass_ref_kg: mr,
        mass_span_kg: if ms > 1.0 { ms } else { 1.0 },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{RecordingMeta, Truth};
    use std::collections::BTreeMap;

    /// Wavelengths, m, and phases of a smooth "track" u(x): more waves than
    /// half the FIR's taps, so that its lags are not collinear.
    const WAVES: [(f64, f64); 8] = [
        (9.0, 0.3),
        (13.0, 2.5),
        (17.0, 1.7),
        (29.0, 1.1),
        (43.0, 2.0),
        (57.0, 0.4),
        (73.0, 2.9),
        (97.0, 0.7),
    ];
    /// A FIR in distance: weights at shifts k x STEP, k = -2..=2.
    const STEP: f64 = 3.0;
    const H: [f64; 5] = [0.2, -0.5, 1.0, 0.7, -0.3];

    fn u_at(x: f64) -> f64 {
        WAVES
            .iter()
            .map(|(l, p)| (std::f64::consts::TAU * x / l + p).sin())
            .sum()
    }

    /// y(x) = sum_k H[k] u(x - (k - 2) STEP): a relation fixed in distance.
    fn y_at(x: f64) -> f64 {
        H.iter()
            .enumerate()
            .map(|(k, h)| h * u_at(x - (k as f64 - 2.0) * STEP))
            .sum()
    }

    /// A 50 Hz recording whose speed ramps from `v0` to `v1` m/s.
    fn recording(v0: f64, v1: f64, seconds: f64) -> Recording {
        let fs = 50.0;
        let n = (seconds * fs) as usize;
        let t: Vec<f64> = (0..n).map(|k| k as f64 / fs).collect();
        let speed: Vec<f64> = t.iter().map(|t| v0 + (v1 - v0) * t / seconds).collect();
        let x: Vec<f64> = t
            .iter()
            .map(|t| 100.0 + v0 * t + 0.5 * (v1 - v0) * t * t / seconds)
            .collect();
        let zero = vec![0.0; n];
        Recording {
            meta: RecordingMeta {
                sample_rate_hz: fs,
                mass_kg: 50_000.0,
                ..RecordingMeta::default()
            },
            acc: BTreeMap::from([("acc_vert_left".to_string(), x.iter().map(|x| u_at(*x)).collect())]),
            truth: Some(Truth {
                lat_left: zero.clone(),
                lat_right: zero.clone(),
                vert_left: x.iter().map(|x| y_at(*x)).collect(),
                vert_right: zero,
            }),
            t,
            x,
            x_reported: None,
            speed,
        }
    }

    fn config(step_m: Option<f64>) -> FitConfig {
        FitConfig {
            structure: Structure::Fir { lead: 4, lag: 4 },
            inputs: vec![InputExpr::parse("acc_vert_left").expect("expr")],
            outputs: vec![Output::VertLeft],
            rate_hz: Some(20.0),
            step_m,
            ..FitConfig::default()
        }
    }

    #[test]
    fn distance_grid_at_constant_speed_equals_time_grid() {
        // 10 m/s at 50 Hz: samples every 0.2 m, so a 0.2 m grid hits them.
        let rec = recording(10.0, 10.0, 30.0);
        let inputs = config(None).inputs;
        let time = prepare(
            &rec,
            &inputs,
            &[Output::VertLeft],
            Grid::Time(50.0),
            TargetBand::Raw,
            true,
            "r",
        )
        .expect("time");
        let dist = prepare(
            &rec,
            &inputs,
            &[Output::VertLeft],
            Grid::Distance(0.2),
            TargetBand::Raw,
            true,
            "r",
        )
        .expect("distance");
        assert_eq!(time.u[0].len(), dist.u[0].len());
        for (a, b) in time.u[0].iter().zip(&dist.u[0]).chain(time.x.iter().zip(&dist.x)) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
    }

    #[test]
    fn distance_fir_is_recovered_when_speed_varies_and_a_time_fir_is_not() {
        let train = [("a".to_string(), recording(8.0, 20.0, 200.0))];
        let test = recording(18.0, 9.0, 200.0);
        let rms_error = |m: &Model| {
            let e = m.estimate(&test, "t").expect("estimate");
            let (mut se, mut ss, mut n) = (0.0, 0.0, 0);
            for (x, v) in e.x.iter().zip(&e.values[0]).filter(|(_, v)| v.is_finite()) {
                se += (v - y_at(*x)).powi(2);
                ss += y_at(*x).powi(2);
                n += 1;
            }
            assert!(n > 500, "{n} estimated samples");
            (se / ss).sqrt()
        };
        let dist = fit(&train, &config(Some(STEP)), &CpuBackend).expect("distance fit");
        assert_eq!(dist.step_m, Some(STEP));
        // The weights at lags -2..=2 are H (interpolation error only); the rest vanish.
        let b: Vec<f64> = dist.coefficients.b.iter().map(|m| m[0][0]).collect();
        for (k, bk) in b.iter().enumerate() {
            let want = if (2..=6).contains(&k) { H[k - 2] } else { 0.0 };
            assert!((bk - want).abs() < 2e-3, "lag {k}: {bk} vs {want}");
        }
        let time = fit(&train, &config(None), &CpuBackend).expect("time fit");
        let (ed, et) = (rms_error(&dist), rms_error(&time));
        assert!(ed < 2e-3, "distance-grid relative error {ed}");
        assert!(et > 10.0 * ed, "time-grid error {et} should be far above {ed}");
    }

    #[test]
    fn negative_speed_cannot_go_on_a_distance_grid() {
        let mut rec = recording(10.0, 10.0, 10.0);
        rec.speed[7] = -1.0;
        let err = prepare(
            &rec,
            &config(None).inputs,
            &[],
            Grid::Distance(0.5),
            TargetBand::Raw,
            false,
            "back.parquet",
        )
        .expect_err("negative speed");
        assert!(err.to_string().contains("back.parquet"), "{err}");
    }
}
