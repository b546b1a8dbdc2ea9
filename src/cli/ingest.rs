//! `fleetgeom ingest`: raw logger runs onto the network, into a Fleet dataset.

use super::progress::Bars;
use super::{check_range, report_failures, skipped_line, Globals};
use anyhow::Result;
use clap::Args;
use fleetgeom::data::network::read_network;
use fleetgeom::data::outputs::{FolderKind, Inputs};
use fleetgeom::ingest::{ingest_all, IngestParams, IngestSummary};
use std::path::PathBuf;

#[derive(Args)]
pub struct IngestArgs {
    /// The network's track centrelines: GeoJSON, one LineString Feature per track with `line`, `track`, `km_start`.
    #[arg(long)]
    network: PathBuf,
    /// A raw run's folder (run.json, imu, gnss, optional odometer), or a folder of them at any depth.
    #[arg(long)]
    raw: PathBuf,
    /// The Fleet dataset to add the recordings to (created if missing; an existing one must be a fleet).
    #[arg(long)]
    out: PathBuf,
    /// Output sample rate, Hz (default: the logger's own, rounded to 1 Hz).
    #[arg(long, value_name = "HZ")]
    rate: Option<f64>,
    /// A stretch shorter than this on one track, or between two gaps, is left out, s.
    #[arg(long, default_value_t = 10.0, value_name = "S")]
    min_piece_s: f64,
    /// Report of every run (JSON: placement, fix coverage, uncertainty, clock, mounting, gaps).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Where the work runs. Every stage of ingest (clock, matching, smoothing, resampling, mounting)
    /// runs on the CPU, so auto and cpu are the same, and gpu is refused rather than quietly run on
    /// the CPU.
    #[arg(long, default_value = "auto", value_parser = ["auto", "cpu", "gpu"])]
    device: String,
}

pub fn run(a: IngestArgs, g: &Globals) -> Result<()> {
    if a.device == "gpu" {
        super::usage!("--device gpu: ingest has no GPU stage; its work runs on the CPU (--device cpu or auto)");
    }
    if let Some(r) = a.rate {
        check_range("--rate", r, 1.0, 10_000.0, " Hz")?;
    }
    check_range("--min-piece-s", a.min_piece_s, 1.0, 3600.0, " s")?;
    let inputs = Inputs::new([a.network.as_path(), a.raw.as_path()]);
    inputs.check_folder(&a.out, FolderKind::Fleet)?;
    if let Some(j) = &a.json {
        inputs.check_file(j)?;
        Inputs::new([a.out.as_path()]).check_file(j)?;
    }
    if !a.raw.is_dir() {
        anyhow::bail!("{}: not a folder of raw runs", a.raw.display());
    }
    let network = read_network(&a.network)?;
    let params = IngestParams {
        rate_hz: a.rate,
        min_piece_s: a.min_piece_s,
        memory_limit: g.memory_limit,
        ..IngestParams::default()
    };
    let bars = Bars::new(g.quiet);
    let summary = ingest_all(&network, &a.raw, &a.out, &params, &bars)?;
    for s in &summary.skipped {
        eprintln!("{}", skipped_line(s));
    }
    if summary.runs.is_empty() && summary.failed.is_empty() {
        anyhow::bail!(
            "{}: no raw run in it (a raw run is a folder holding run.json)",
            a.raw.display()
        );
    }
    print_table(&summary);
    if let Some(j) = &a.json {
        fleetgeom::data::table::write_bytes_atomic(j, serde_json::to_string_pretty(&summary)?.as_bytes())?;
    }
    report_failures(&summary.failed, summary.runs.len())
}

fn print_table(s: &IngestSummary) {
    println!(
        "{:<10} {:<16} {:>4} {:>9} {:>6} {:>8} {:>9} {:>7} {:>7}  placed on",
        "date", "run", "lead", "km", "fix %", "sigma m", "drift ppm", "filled", "gaps s"
    );
    for r in &s.runs {
        let tracks: Vec<String> = r
            .pieces
            .iter()
            .map(|p| format!("{}/{} {:.3}-{:.3} km", p.line, p.track, p.from_m / 1e3, p.to_m / 1e3))
            .collect();
        // a run that reverses has a row per leg
        let run = if r.legs > 1 {
            format!("{} {}/{}", r.run_id, r.leg, r.legs)
        } else {
            r.run_id.clone()
        };
        println!(
            "{:<10} {:<16} {:>4} {:>9.3} {:>6.1} {:>8.2} {:>9.0} {:>7} {:>7.1}  {}",
            r.date,
            run,
            r.leading_end,
            r.km(),
            100.0 * r.fix_coverage,
            r.sigma_median_m,
            r.clock_drift_ppm,
            r.samples_filled,
            r.gap_s,
            tracks.join(", ")
        );
    }
    let kept: Vec<&str> = s
        .runs
        .iter()
        .filter(|r| !r.yaw_kept.is_empty())
        .map(|r| r.run_id.as_str())
        .collect();
    if !kept.is_empty() {
        println!(
            "note: {} of {} runs changed speed too little to fix their sensors' yaw: roll and pitch are estimated from gravity, yaw is the nominal one (`yaw_kept` in --json)",
            kept.len(),
            s.runs.len()
        );
    }
    let legs = s.runs.len();
    let runs = s.runs.iter().filter(|r| r.leg == 1).count();
    let counted = if legs > runs {
        format!("{runs} runs ({legs} legs: some reverse)")
    } else {
        format!("{runs} runs")
    };
    println!("{counted} ingested, {:.1} km; {} failed", s.km(), s.failed.len());
}
