//! `fleetgeom fit`: identify one inverse model from recordings with truth.

use super::progress::Bars;
use super::{choice, parse_pair, report_failures, usage, DeviceArg, Globals};
use anyhow::Result;
use clap::Args;
use fleetgeom::batch::{expand_paths, run_each};
use fleetgeom::data::footprint::check_held_together;
use fleetgeom::data::outputs::Inputs;
use fleetgeom::data::{read_recording, Projection};
use fleetgeom::ident::config::{self, FitConfig};
use fleetgeom::ident::order::Criterion;
use fleetgeom::ident::{self, InputExpr, Output, Structure, TargetBand};
use std::path::PathBuf;

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StructureKind {
    Arx,
    Fir,
}

#[derive(Args)]
pub struct FitArgs {
    /// Recording files, or folders searched for .parquet files.
    #[arg(long, num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    #[arg(long, value_enum, default_value_t = StructureKind::Arx)]
    structure: StructureKind,
    /// ARX output order (lags of every output in every equation).
    #[arg(long, default_value_t = config::THESIS_NA)]
    na: usize,
    /// ARX input order (number of input lags per input).
    #[arg(long, default_value_t = config::THESIS_NB)]
    nb: usize,
    /// ARX input delay: leading zeros of B (1 makes the first input term u(t-1)).
    #[arg(long, default_value_t = config::THESIS_NK)]
    nk: usize,
    /// Choose na = nb in A..B by --criterion instead of fixing them, e.g. 2..20.
    #[arg(long, value_name = "A..B")]
    orders: Option<String>,
    /// How --orders chooses: saturation (the thesis's 1 % rule), validation, aic or mdl.
    #[arg(long, default_value = "saturation", value_parser = choice::<Criterion>(&Criterion::NAMES))]
    criterion: Criterion,
    /// FIR look-ahead in samples.
    #[arg(long, default_value_t = config::DEFAULT_FIR_LEAD)]
    lead: usize,
    /// FIR look-behind in samples.
    #[arg(long, default_value_t = config::DEFAULT_FIR_LAG)]
    lag: usize,
    /// Fit and apply on time-reversed data (thesis 3.2.1), making the inverse causal.
    #[arg(long)]
    reverse: bool,
    /// Training window start, chainage m (on column `x`).
    #[arg(long)]
    train_from: Option<f64>,
    /// Training window end, chainage m.
    #[arg(long)]
    train_to: Option<f64>,
    /// Model sample rate, Hz (default: the data's own).
    #[arg(long, conflicts_with = "step_m")]
    rate: Option<f64>,
    /// Fit on a chainage grid with this step, m, instead of in time: the
    /// wheel-rail geometry then keeps its lags when the speed varies
    /// (e.g. 0.5; no coarser than the slowest speed / the data's rate).
    #[arg(long)]
    step_m: Option<f64>,
    /// Fit the raw irregularity, or its EN 13848 D1 (3-25 m) or D1+D2 (3-70 m) band.
    #[arg(long, default_value = "raw", value_parser = choice::<TargetBand>(&TargetBand::NAMES))]
    target_band: TargetBand,
    /// Ridge: adds L x rows to the diagonal of the standardised normal matrix.
    #[arg(long, default_value_t = 0.0)]
    ridge: f64,
    /// Remove each channel's mean per recording before fitting.
    #[arg(long)]
    detrend: bool,
    /// Contract the poles of an unstable fit inside the unit circle.
    #[arg(long)]
    stabilise: bool,
    /// LPV: input coefficients as polynomials of this order in the local speed (0: not LPV).
    #[arg(long, default_value_t = 0)]
    lpv_speed_order: usize,
    /// LPV: polynomial order in the run's mass.
    #[arg(long, default_value_t = 0)]
    lpv_mass_order: usize,
    /// Input channel expressions (default: the thesis's three).
    #[arg(long = "input", value_name = "EXPR")]
    inputs: Vec<String>,
    /// Take the inputs of a named sensor layout: thesis, both-bogies,
    /// bogie-frame, axle-box.
    #[arg(long, conflicts_with = "inputs")]
    layout: Option<String>,
    /// Output irregularities (default: I_ll I_vl I_e).
    #[arg(long = "output", value_name = "NAME")]
    outputs: Vec<String>,
    /// Model file to write.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArg,
}

fn parse_range(s: &str) -> Result<(usize, usize)> {
    let (lo, hi) = parse_pair::<usize>("--orders", s, "a whole number", "2..20")?;
    if lo == 0 || hi < lo {
        usage!("--orders `{s}`: need 1 <= A <= B");
    }
    Ok((lo, hi))
}

/// Parses every value of a repeated flag: a value that does not parse is a
/// usage error naming the flag and the value.
fn parse_each<T, E: std::fmt::Display>(
    flag: &str,
    values: &[String],
    parse: impl Fn(&str) -> Result<T, E>,
) -> Result<Vec<T>> {
    let mut parsed = Vec::with_capacity(values.len());
    for s in values {
        match parse(s) {
            Ok(v) => parsed.push(v),
            Err(e) => usage!("{flag} `{s}`: {e}"),
        }
    }
    Ok(parsed)
}

pub fn run(a: FitArgs, g: &Globals) -> Result<()> {
    let memory_limit = g.memory_limit;
    let orders = a.orders.as_deref().map(parse_range).transpose()?;
    if orders.is_some() && a.structure != StructureKind::Arx {
        usage!("--orders selects ARX orders; use it with --structure arx");
    }
    let found = expand_paths(&a.data);
    let paths = found.files;
    Inputs::new(a.data.iter().chain(&paths).map(PathBuf::as_path)).check_file(&a.out)?;
    let inputs = if let Some(l) = &a.layout {
        let Some(names) = fleetgeom::vehicle::layout_inputs(l) else {
            usage!(
                "--layout {l}: unknown layout (known: {})",
                fleetgeom::vehicle::LAYOUTS.join(", ")
            );
        };
        names.iter().map(|s| InputExpr::parse(s)).collect::<Result<_, _>>()?
    } else if a.inputs.is_empty() {
        ident::thesis_inputs()
    } else {
        parse_each("--input", &a.inputs, InputExpr::parse)?
    };
    let outputs = if a.outputs.is_empty() {
        ident::thesis_outputs()
    } else {
        parse_each("--output", &a.outputs, Output::parse)?
    };
    let (ny, nu) = (outputs.len(), inputs.len());
    let cfg = FitConfig {
        structure: match a.structure {
            StructureKind::Arx => Structure::arx_scalar(ny, nu, a.na, a.nb, a.nk),
            StructureKind::Fir => Structure::Fir {
                lead: a.lead,
                lag: a.lag,
            },
        },
        inputs,
        outputs,
        reverse: a.reverse,
        from_m: a.train_from,
        to_m: a.train_to,
        rate_hz: a.rate,
        step_m: a.step_m,
        target_band: a.target_band,
        ridge: a.ridge,
        detrend: a.detrend,
        stabilise: a.stabilise,
        lpv_orders: (a.lpv_speed_order + a.lpv_mass_order > 0).then_some((a.lpv_speed_order, a.lpv_mass_order)),
    };
    // Every parameter is checked before any file is read.
    let mut cfg = cfg.check()?;
    if let Some((lo, hi)) = orders {
        ident::order::check_order_range(lo, hi, a.nk, ny)?;
    }
    // the recordings are read whole: checked on their footers first (the
    // fit's own estimate, on the data, follows)
    check_held_together(&paths, "fit", memory_limit, ident::limits::fit_read_bytes)?;
    let backend = a.device.open()?;
    let (ok, mut failed) = run_each(&paths, "reading", &Bars::new(g.quiet), |p| {
        read_recording(p, Projection::All)
    });
    failed.splice(0..0, found.skipped);
    report_failures(&failed, ok.len())?;
    let recs: Vec<(String, fleetgeom::data::Recording)> =
        ok.into_iter().map(|(p, r)| (p.display().to_string(), r)).collect();
    if let Some((lo, hi)) = orders {
        let table = ident::order::select_order_for(&recs, &cfg, lo, hi, a.nk, a.criterion, memory_limit)?;
        if table.criterion != a.criterion {
            eprintln!("note: no data outside the training window; choosing by saturation instead of validation loss");
        }
        println!("order  params  train loss   valid loss          AIC          MDL");
        for row in &table.rows {
            let mark = if row.order == table.chosen { " <" } else { "" };
            let vl = row.validation_loss.map_or("-".to_string(), |v| format!("{v:.6}"));
            println!(
                "{:>5} {:>7} {:>11.6} {:>12} {:>12.1} {:>12.1}{mark}",
                row.order, row.parameters, row.loss, vl, row.aic, row.mdl
            );
        }
        println!("chosen order {} by {:?}", table.chosen, table.criterion);
        cfg.structure = Structure::arx_scalar(ny, nu, table.chosen, table.chosen, a.nk);
    }
    let model = ident::fit_within(&recs, &cfg, backend.as_ref(), memory_limit)?;
    model.save(&a.out)?;
    println!("wrote {} ({})", a.out.display(), model.describe());
    println!(
        "trained on {} samples in {} segments from {} recordings",
        model.training.samples,
        model.training.segments,
        recs.len()
    );
    for (k, o) in model.outputs.iter().enumerate() {
        println!(
            "  {:<5} one-step RMS {:.4} mm   condition {:.3e}   {:?}",
            o.symbol(),
            model.training.loss[k].sqrt(),
            model.training.condition_number[k],
            model.training.method[k]
        );
    }
    println!(
        "  spectral radius {:.4}{}",
        model.spectral_radius,
        if model.stabilised.is_some() {
            " (stabilised)"
        } else {
            ""
        }
    );
    Ok(())
}
