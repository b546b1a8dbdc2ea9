//! `fleetgeom estimate`: apply a model or a bank to recordings.

use super::progress::Bars;
use super::{report_failures, DeviceArg, Globals};
use anyhow::{bail, Context, Result};
use clap::Args;
use fleetgeom::batch::{expand_paths, run_each, Progress};
use fleetgeom::data::footprint::batches_within;
use fleetgeom::data::outputs::{check_distinct, FolderKind, Inputs};
use fleetgeom::data::{read_recording, Projection};
use fleetgeom::ident::{self, Model};
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct EstimateArgs {
    /// Model file, or a bank folder (bank.json): each recording gets the cell of its mass and mean speed.
    #[arg(long)]
    model: PathBuf,
    /// Recording files, or folders searched for .parquet files.
    #[arg(long, num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    /// Output folder (file names, and paths below a given folder, are kept): new, empty, or one this
    /// command wrote (marked by its _estimates.json).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArg,
}

fn output_path(out: &Path, roots: &[PathBuf], file: &Path) -> PathBuf {
    for r in roots {
        if r.is_dir() {
            if let Ok(rel) = file.strip_prefix(r) {
                return out.join(rel);
            }
        }
    }
    out.join(file.file_name().unwrap_or_default())
}

pub fn run(a: EstimateArgs, g: &Globals) -> Result<()> {
    // Every destination is known before any work: none may be an input, and
    // no two recordings may share one.
    let found = expand_paths(&a.data);
    let paths = found.files;
    let inputs = Inputs::new(a.data.iter().chain(&paths).chain([&a.model]).map(PathBuf::as_path));
    inputs.check_folder(&a.out, FolderKind::Estimates)?;
    let dests: Vec<(PathBuf, PathBuf)> = paths
        .iter()
        .map(|p| (p.clone(), output_path(&a.out, &a.data, p)))
        .collect();
    check_distinct(&dests)?;
    for (_, d) in &dests {
        inputs.check_file(d)?;
    }
    // Read and estimated in batches within the memory limit, checked on the
    // files' footers before any is read.
    let batches = batches_within(&paths, "estimate", g.memory_limit, ident::limits::estimate_bytes)?;
    let backend = a.device.open()?;
    // A model file, or a bank folder whose cell is chosen per recording by
    // its mass and mean speed.
    let (models, bank): (Vec<(String, Model)>, Option<fleetgeom::uncertainty::Bank>) = if a.model.is_dir() {
        let lb = fleetgeom::banks::refit::load_bank(&a.model)?;
        let names = lb
            .bank
            .cells
            .iter()
            .map(|c| a.model.join(&c.model).display().to_string());
        (names.zip(lb.models).collect(), Some(lb.bank))
    } else {
        (vec![(a.model.display().to_string(), Model::load(&a.model)?)], None)
    };
    let choose = |r: &fleetgeom::data::Recording| -> Result<usize> {
        let Some(b) = &bank else { return Ok(0) };
        let moving: Vec<f64> = r.speed.iter().copied().filter(|v| *v >= 1.0).collect();
        let v = moving.iter().sum::<f64>() / moving.len().max(1) as f64;
        let end = r.meta.leading_end_or_default();
        b.select(r.meta.mass_kg, v, end).with_context(|| {
            format!(
                "mass {} kg at {v:.1} m/s, led by end {end}, is outside the bank's cells",
                r.meta.mass_kg
            )
        })
    };
    let bars = Bars::new(g.quiet);
    let mut failed = found.skipped;
    let mut written = 0;
    // The marker goes in with the first estimate: a run that writes nothing
    // leaves no folder behind.
    let mut marked = false;
    for batch in batches {
        let (read, bad) = run_each(batch, "reading", &bars, |p| read_recording(p, Projection::NoTruth));
        failed.extend(bad);
        // Batches bound memory; each batch is one filter-bank call per model on the backend.
        bars.start("estimating", Some(read.len() as u64));
        for chunk in read.chunks(64) {
            let names: Vec<String> = chunk.iter().map(|(p, _)| p.display().to_string()).collect();
            let picks: Vec<Result<usize>> = chunk.iter().map(|(_, r)| choose(r)).collect();
            let items: Vec<(&str, &fleetgeom::data::Recording)> =
                chunk.iter().zip(&names).map(|((_, r), n)| (n.as_str(), r)).collect();
            let results = fleetgeom::nightly::select::estimate_per_model(
                models.iter().map(|(_, m)| m),
                &items,
                |i, k| matches!(picks[i], Ok(m) if m == k),
                backend.as_ref(),
            );
            for (((p, _), pick), mut est) in chunk.iter().zip(picks).zip(results) {
                let dest = output_path(&a.out, &a.data, p);
                let mut src = std::collections::BTreeMap::new();
                src.insert("source".to_string(), p.display().to_string());
                let done = pick.and_then(|k| {
                    let e = est.remove(&k).ok_or_else(|| anyhow::anyhow!("not estimated"))??;
                    // An all-null file would read as an estimate; it is a failure.
                    if e.masked >= e.t.len() {
                        bail!("every one of its {} samples was masked (warm-up, stops or implausible values): nothing estimated", e.t.len());
                    }
                    if !marked {
                        mark_estimates(&a.out)?;
                        marked = true;
                    }
                    ident::write_estimate(&dest, &e, &models[k].0, &src)?;
                    Ok((e.t.len(), e.masked))
                });
                match done {
                    Ok((n, masked)) => {
                        written += 1;
                        bars.suspend(|| println!("wrote {} ({n} samples, {masked} null)", dest.display()));
                    }
                    Err(e) => failed.push(fleetgeom::batch::Failure {
                        path: p.clone(),
                        reason: format!("{e:#}"),
                    }),
                }
                bars.advance(1);
            }
        }
    }
    bars.finish();
    report_failures(&failed, written)?;
    println!("{written} estimated, {} failed", failed.len());
    Ok(())
}

/// Marks `out` as an estimates folder of ours (`_estimates.json`), so a later
/// `estimate --out` may write into it again.
fn mark_estimates(out: &Path) -> Result<()> {
    let marker = out.join(FolderKind::Estimates.marker());
    fleetgeom::data::table::write_bytes_atomic(&marker, b"{\n  \"format\": \"fleetgeom-estimates/1\"\n}\n")?;
    Ok(())
}
