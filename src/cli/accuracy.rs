//! `fleetgeom accuracy`: the evaluation harness and `docs/accuracy.md`.

use super::progress::Bars;
use super::{DeviceArg, Globals};
use anyhow::{Context, Result};
use clap::Args;
use fleetgeom::batch::Progress;
use fleetgeom::data::outputs::Inputs;
use std::path::PathBuf;

#[derive(Args)]
pub struct AccuracyArgs {
    /// Evaluation scenario file, or a folder of them (each with an [eval] table).
    #[arg(long, default_value = "datasets/scenarios/eval")]
    eval: PathBuf,
    /// Markdown report to write.
    #[arg(long, default_value = "docs/accuracy.md")]
    doc: PathBuf,
    /// Optional JSON with every report (the validate report per method).
    #[arg(long)]
    json: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArg,
}

pub fn run(a: AccuracyArgs, g: &Globals) -> Result<()> {
    let inputs = Inputs::new([a.eval.as_path()]);
    inputs.check_file(&a.doc)?;
    if let Some(j) = &a.json {
        inputs.check_file(j)?;
    }
    let backend = a.device.open()?;
    let started = std::time::Instant::now();
    let bars = Bars::new(g.quiet);
    bars.start("accuracy", None);
    let results = fleetgeom::accuracy::run_all(&a.eval, backend.as_ref(), &bars)?;
    bars.finish();
    let command = format!(
        "fleetgeom accuracy --eval {} --doc {}",
        a.eval.display(),
        a.doc.display()
    );
    let md = fleetgeom::accuracy::doc::markdown(&results, &command);
    if let Some(dir) = a.doc.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    fleetgeom::data::table::write_bytes_atomic(&a.doc, md.as_bytes())?;
    if let Some(j) = &a.json {
        fleetgeom::data::table::write_bytes_atomic(j, serde_json::to_string_pretty(&results)?.as_bytes())?;
    }
    for r in &results {
        println!("{}: {} methods, {} layouts", r.name, r.methods.len(), r.layouts.len());
    }
    println!("wrote {} in {:.1} s", a.doc.display(), started.elapsed().as_secs_f64());
    Ok(())
}
