//! `fleetgeom uncertainty`: singular-value uncertainty of variant models (thesis 4.2).

use super::progress::Bars;
use super::{check_range, parse_pair, report_failures, usage, Globals};
use anyhow::{Context, Result};
use clap::Args;
use fleetgeom::batch::{expand_paths, run_each};
use fleetgeom::data::outputs::{check_distinct, Inputs};
use fleetgeom::data::{read_recording, Projection};
use fleetgeom::ident::Model;
use std::path::PathBuf;

#[derive(Args)]
pub struct UncertaintyArgs {
    /// The nominal model.
    #[arg(long)]
    nominal: PathBuf,
    /// Models fitted under varied conditions (mass, speed, ...).
    #[arg(long, num_args = 1.., required = true)]
    variant: Vec<PathBuf>,
    /// Band of interest in Hz, e.g. 0.9..1.85; default: the dominant band of --data's inputs, else 0.9..1.85 (thesis).
    #[arg(long, value_name = "LO..HI")]
    band: Option<String>,
    /// Recordings whose model inputs define the dominant band (central 80 % of power).
    #[arg(long, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Frequencies searched in the band.
    #[arg(long, default_value_t = 200)]
    grid: usize,
    #[arg(long)]
    json: PathBuf,
    /// Singular value plot (SVG).
    #[arg(long)]
    plot: Option<PathBuf>,
}

fn parse_band(s: &str) -> Result<(f64, f64)> {
    let (lo, hi) = parse_pair::<f64>("--band", s, "a number", "0.9..1.85 (Hz)")?;
    if !(lo > 0.0 && hi > lo && hi.is_finite()) {
        usage!("--band `{s}`: need 0 < LO < HI, in Hz");
    }
    Ok((lo, hi))
}

pub fn run(a: UncertaintyArgs, g: &Globals) -> Result<()> {
    use fleetgeom::uncertainty::{
        analyse, dominant_band, format_table, log_grid, sigma_curves, sigma_plot_svg, thesis_standards_mm,
    };
    let mut inputs = Inputs::new(
        a.variant
            .iter()
            .chain(&a.data)
            .chain([&a.nominal])
            .map(PathBuf::as_path),
    );
    for p in expand_paths(&a.data).files {
        inputs.add(&p);
    }
    inputs.check_file(&a.json)?;
    if let Some(p) = &a.plot {
        inputs.check_file(p)?;
        check_distinct(&[
            (PathBuf::from("--json"), a.json.clone()),
            (PathBuf::from("--plot"), p.clone()),
        ])?;
    }
    check_range("--grid", a.grid as f64, 2.0, 100_000.0, " frequencies")?;
    let nominal = Model::load(&a.nominal)?;
    let variants = a
        .variant
        .iter()
        .map(|p| Model::load(p))
        .collect::<Result<Vec<_>, _>>()?;
    let band = match (&a.band, a.data.is_empty()) {
        (Some(b), _) => parse_band(b)?,
        (None, false) => {
            let found = expand_paths(&a.data);
            let paths = found.files;
            let (ok, mut failed) = run_each(&paths, "reading", &Bars::new(g.quiet), |p| {
                read_recording(p, Projection::NoTruth)
            });
            failed.splice(0..0, found.skipped);
            report_failures(&failed, ok.len())?;
            let mut signals = Vec::new();
            for (p, r) in &ok {
                for e in &nominal.inputs {
                    signals.push(e.eval(r).with_context(|| p.display().to_string())?);
                }
            }
            let refs: Vec<&[f64]> = signals.iter().map(|s| s.as_slice()).collect();
            dominant_band(&refs, ok[0].1.meta.sample_rate_hz, 0.8)?
        }
        (None, true) => (0.9, 1.85),
    };
    let np = nominal.poly_model();
    let vps: Vec<_> = variants.iter().map(|m| m.poly_model()).collect();
    let names: Vec<String> = a.variant.iter().map(|p| p.display().to_string()).collect();
    let pairs: Vec<(&str, &fleetgeom::uncertainty::PolyModel)> =
        names.iter().map(|s| s.as_str()).zip(vps.iter()).collect();
    let nominal_name = a.nominal.display().to_string();
    let standards = thesis_standards_mm();
    let report = analyse((&nominal_name, &np), &pairs, band, &standards, a.grid)?;
    fleetgeom::data::table::write_bytes_atomic(&a.json, serde_json::to_string_pretty(&report)?.as_bytes())?;
    print!("{}", format_table(&report, &nominal.outputs, &standards));
    println!("wrote {}", a.json.display());
    if let Some(p) = &a.plot {
        let nyq = nominal.sample_rate_hz / 2.0;
        let freqs = log_grid(0.05_f64.min(band.0 / 2.0), 0.98 * nyq, 300);
        let curves = sigma_curves((&nominal_name, &np), &pairs, &freqs)?;
        let svg = sigma_plot_svg(&curves, Some(band), "Singular values of G and Delta");
        fleetgeom::data::table::write_bytes_atomic(p, svg.as_bytes())?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
