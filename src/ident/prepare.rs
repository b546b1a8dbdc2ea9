//! Layer: identification. Data preparation for a fit: a recording's model
//! channels evaluated and put on the model's grid (resampled in time, or
//! interpolated onto chainage), target bands applied in distance, the
//! chainage window and minimum speed cut into segments, and the memory this
//! takes estimated before any of it is allocated. May import `data`,
//! `track` (band-pass filters) and the rest of `ident` below `fit`.

use super::channels::{ChannelError, InputExpr, Output};
use super::config::FitConfig;
use super::grid::Grid;
use super::limits::{memory_limit_bytes, order_flags, solve_memory, MemoryEstimate};
use super::model::TargetBand;
use super::IdentError;
use crate::data::resample::{resample, Interpolation};
use crate::data::Recording;
use crate::kernel::Signals;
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

/// A recording's signals on a model's grid.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    pub x_reported: Option<Vec<f64>>,
    pub speed: Vec<f64>,
    /// The model's inputs, in the form the compute backends run over, so
    /// that estimation lends them instead of copying them.
    pub u: Signals,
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
    let (u, y) = model_signals(rec, inputs, outputs, band, with_truth, name)?;
    match grid {
        Grid::Time(rate_hz) => on_time_grid(rec, u, y, rate_hz),
        Grid::Distance(step_m) => on_distance_grid(rec, u, y, step_m, name),
    }
}

/// Inputs, and outputs when there is truth, channel by channel.
type ModelSignals = (Vec<Vec<f64>>, Option<Vec<Vec<f64>>>);

/// The model's inputs and (when `with_truth`) outputs on the recording's own
/// samples: outputs from the truth, band-passed in the distance domain when
/// a target band is set.
fn model_signals(
    rec: &Recording,
    inputs: &[InputExpr],
    outputs: &[Output],
    band: TargetBand,
    with_truth: bool,
    name: &str,
) -> Result<ModelSignals, IdentError> {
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
    Ok((u, y))
}

/// A calibration recording's model channels as the refit reads them,
/// outputs then inputs, and its speed on the model's grid. On a distance
/// grid the channels stay on the recording's samples and are interpolated
/// as they are read ([`GridChannels::fill`]): the refit puts only the
/// stretches it uses on the grid, once, straight into its transforms.
pub struct GridChannels {
    pub speed: Vec<f64>,
    channels: Vec<Vec<f64>>,
    /// From the recording's samples to the grid; None when the channels
    /// are on the grid already.
    steps: Option<Interpolation>,
}

impl GridChannels {
    /// The channels of [`prepare`] (with truth) on a distance grid, or
    /// `prepare`'s own on a time grid.
    pub fn new(
        rec: &Recording,
        inputs: &[InputExpr],
        outputs: &[Output],
        grid: Grid,
        band: TargetBand,
        name: &str,
    ) -> Result<GridChannels, IdentError> {
        let Grid::Distance(step_m) = grid else {
            return Ok(GridChannels::on_grid(prepare(
                rec, inputs, outputs, grid, band, true, name,
            )?));
        };
        let (u, y) = model_signals(rec, inputs, outputs, band, true, name)?;
        let steps = distance_steps(rec, step_m, name)?;
        Ok(GridChannels {
            speed: steps.apply(&rec.speed),
            channels: y.into_iter().flatten().chain(u).collect(),
            steps: Some(steps),
        })
    }

    /// The outputs (the truth) and inputs of a recording already prepared.
    pub fn on_grid(p: Prepared) -> GridChannels {
        let mut channels = p.y.unwrap_or_default();
        channels.extend(p.u.iter().map(<[f64]>::to_vec));
        GridChannels {
            speed: p.speed,
            channels,
            steps: None,
        }
    }

    /// Points on the grid.
    pub fn len(&self) -> usize {
        self.speed.len()
    }

    /// Whether the grid has no point.
    pub fn is_empty(&self) -> bool {
        self.speed.is_empty()
    }

    /// Writes channel `ch` at the grid points `points` into `out` (as many),
    /// each divided by `scale`; last point first when `reverse`.
    pub fn fill(&self, ch: usize, points: std::ops::Range<usize>, reverse: bool, scale: f64, out: &mut [f64]) {
        debug_assert_eq!(points.len(), out.len());
        let ys = &self.channels[ch];
        match &self.steps {
            Some(steps) => put(steps.values(ys, points), reverse, scale, out),
            None => put(ys[points].iter().copied(), reverse, scale, out),
        }
    }
}

fn put(values: impl DoubleEndedIterator<Item = f64>, reverse: bool, scale: f64, out: &mut [f64]) {
    if reverse {
        out.iter_mut().zip(values.rev()).for_each(|(o, v)| *o = v);
    } else {
        out.iter_mut().zip(values).for_each(|(o, v)| *o = v);
    }
    // Apart from the interpolation, so that the divisions go four at a time
    // (each is still the correctly rounded quotient).
    out.iter_mut().for_each(|o| *o /= scale);
}

/// Packs channels made on the grid into the inputs' signal matrix. They all
/// come from channels of the recording's length, so they are of one length.
fn packed(channels: impl Iterator<Item = Vec<f64>>) -> Result<Signals, IdentError> {
    Signals::from_channels(channels).map_err(|e| IdentError::Invalid(format!("model inputs: {e}")))
}

fn on_time_grid(
    rec: &Recording,
    u: Vec<Vec<f64>>,
    y: Option<Vec<Vec<f64>>>,
    rate_hz: f64,
) -> Result<Prepared, IdentError> {
    let from = rec.meta.sample_rate_hz;
    // At the recording's own rate a channel is already on the grid: it is
    // moved, not copied. Otherwise each evaluated channel is dropped once
    // its resampled copy is made.
    let same_rate = (from - rate_hz).abs() <= 1e-12 * from;
    let rs = |v: Vec<f64>| if same_rate { v } else { resample(&v, from, rate_hz) };
    let u = packed(u.into_iter().map(rs))?;
    let y = y.map(|y| y.into_iter().map(rs).collect());
    let n_out = u.len();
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
    Ok(Prepared {
        t: (0..n_out).map(|k| t0 + k as f64 / rate_hz).collect(),
        x: resample_lin(&rec.x),
        x_reported: rec.x_reported.as_deref().map(resample_lin),
        speed: resample_lin(&rec.speed),
        u,
        y,
    })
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
    let steps = distance_steps(rec, step_m, name)?;
    // Every channel through the same steps together (one read of them).
    let (nu, ny) = (u.len(), y.as_ref().map_or(0, Vec::len));
    let mut channels: Vec<&[f64]> = vec![&rec.t, &rec.x, &rec.speed];
    channels.extend(u.iter().map(Vec::as_slice));
    channels.extend(y.iter().flatten().map(Vec::as_slice));
    channels.extend(rec.x_reported.as_deref());
    let mut on_grid = steps.apply_each(&channels).into_iter();
    let mut next = || on_grid.next().expect("one result per channel");
    let (t, x, speed) = (next(), next(), next());
    let u = packed((0..nu).map(|_| next()))?;
    let y = y.map(|_| (0..ny).map(|_| next()).collect());
    let x_reported = rec.x_reported.as_ref().map(|_| next());
    Ok(Prepared {
        t,
        x,
        x_reported,
        speed,
        u,
        y,
    })
}

/// The steps from a recording's samples to distances `k step_m` run since
/// the start (see [`on_distance_grid`]).
fn distance_steps(rec: &Recording, step_m: f64, name: &str) -> Result<Interpolation, IdentError> {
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
    Ok(Interpolation::new(&run, grid))
}

/// Band-passes a signal sampled at chainages `x` (monotonic either way,
/// with possible stops) by going to a uniform 0.25 m grid and back.
pub fn band_in_distance(x: &[f64], v: &[f64], lo: f64, hi: f64) -> Vec<f64> {
    const DX: f64 = 0.25;
    if x.len() >= 2 && x[x.len() - 1] < x[0] {
        // a run in decreasing chainage: the same filter along -x
        let flipped: Vec<f64> = x.iter().map(|x| -x).collect();
        return band_in_distance(&flipped, v, lo, hi);
    }
    if x.len() < 2 || x[x.len() - 1] - x[0] < 2.0 * hi {
        return vec![0.0; v.len()];
    }
    let n = ((x[x.len() - 1] - x[0]) / DX).floor() as usize + 1;
    let grid = Interpolation::new(x, (0..n).map(|k| x[0] + k as f64 * DX)).apply(v);
    let f = crate::track::bands::band_pass(&grid, DX, lo, hi);
    let gx: Vec<f64> = (0..n).map(|k| x[0] + k as f64 * DX).collect();
    Interpolation::new(&gx, x.iter().copied())
        .apply(&f)
        .into_iter()
        .map(|r| if r.is_nan() { f[n - 1] } else { r })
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
        let cut = |c: &[f64]| c[start..k].to_vec();
        let mut seg = Segment {
            y: y.iter().map(|c| cut(c)).collect(),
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
