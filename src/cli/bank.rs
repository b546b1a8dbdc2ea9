//! `fleetgeom bank build` and `bank refit`: model banks over mass and speed.

use super::progress::Bars;
use super::{check_range, one_line, DeviceArg, Globals};
use anyhow::Result;
use clap::Subcommand;
use fleetgeom::banks::refit::RefitOptions;
use fleetgeom::data::outputs::{FolderKind, Inputs};
use std::path::{Path, PathBuf};

#[cfg(feature = "cluster")]
use fleetgeom::engine::cluster::ClusterAddr;
/// Builds without a cluster never name one.
#[cfg(not(feature = "cluster"))]
type ClusterAddr = std::convert::Infallible;

#[derive(Subcommand)]
pub enum BankCommand {
    /// Simulate calibration runs over the scenario's [bank] grid, fit, and choose cells by singular values.
    Build {
        #[arg(long)]
        scenario: PathBuf,
        /// Bank folder to write (bank.json, one model per cell, build_report.json).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Refit every cell from calibration runs (recordings with truth) in one pass; compare on held-out runs.
    Refit {
        /// Fleet dataset with calibration runs.
        #[arg(long)]
        fleet: PathBuf,
        /// The bank to refit.
        #[arg(long)]
        bank: PathBuf,
        /// Folder for the new bank (written beside the old one, atomically).
        #[arg(long)]
        out: PathBuf,
        /// Share of runs held out for validation (seeded, by line/date/vehicle/run).
        #[arg(long, default_value_t = RefitOptions::default().holdout)]
        holdout: f64,
        /// Seed of the held-out split.
        #[arg(long, default_value_t = RefitOptions::default().seed)]
        seed: u64,
        /// Report what would change without writing.
        #[arg(long)]
        dry_run: bool,
        /// Replace the model of a cell that has training data but no held-out
        /// run (its refit cannot be scored); by default such a cell keeps its old model.
        #[arg(long)]
        accept_unvalidated: bool,
        #[command(flatten)]
        device: DeviceArg,
        /// Run the Gram pass (reading every run and its lagged sums: nearly all the work) on a Ballista
        /// cluster of `fleetgeom cluster` processes, one task per recording; the solve and the held-out
        /// scoring stay here. Executors need the recordings at the same absolute paths. The bank written is
        /// the local refit's.
        #[cfg(feature = "cluster")]
        #[arg(long, value_name = "df://HOST:PORT")]
        cluster: Option<String>,
        #[cfg(feature = "cluster")]
        #[command(flatten)]
        executor_wait: super::cluster::ExecutorWaitArg,
    },
}

pub fn run(c: BankCommand, g: &Globals) -> Result<()> {
    match c {
        BankCommand::Build { scenario, out, device } => build(&scenario, &out, &device, g.quiet),
        BankCommand::Refit {
            fleet,
            bank,
            out,
            holdout,
            seed,
            dry_run,
            accept_unvalidated,
            device,
            #[cfg(feature = "cluster")]
            cluster,
            #[cfg(feature = "cluster")]
            executor_wait,
        } => {
            let opts = RefitOptions {
                holdout,
                seed,
                dry_run,
                accept_unvalidated,
            };
            #[cfg(feature = "cluster")]
            let cluster = match cluster {
                Some(c) => Some(executor_wait.addr(&c)?),
                None => None,
            };
            #[cfg(not(feature = "cluster"))]
            let cluster: Option<ClusterAddr> = None;
            refit(&fleet, &bank, &out, &opts, &device, cluster.as_ref(), g.memory_limit)
        }
    }
}

fn build(scenario: &Path, out: &Path, device: &DeviceArg, quiet: bool) -> Result<()> {
    Inputs::new([scenario]).check_folder(out, FolderKind::Bank)?;
    let backend = device.open()?;
    let started = std::time::Instant::now();
    let rep = fleetgeom::banks::build::build_bank(scenario, out, backend.as_ref(), &Bars::new(quiet))?;
    for (label, axis, unit) in [("mass", &rep.mass_axis, "kg"), ("speed", &rep.speed_axis, "m/s")] {
        println!(
            "{label} axis: deviation of the model at {} {unit} (thesis Tables 4.2/4.3)",
            axis.grid[axis.nominal_index]
        );
        println!(
            "  {:>10} {:>9} {:>9} {:>9}  within",
            unit, "I_ll mm", "I_vl mm", "I_e mm"
        );
        for (g, v) in axis.grid.iter().zip(&axis.deviations.variants) {
            let d = |k: fleetgeom::ident::Output| v.deviation_mm.get(&k).copied().unwrap_or(f64::NAN);
            println!(
                "  {:>10.1} {:>9.3} {:>9.3} {:>9.3}  {}",
                g,
                d(fleetgeom::ident::Output::LatLeft),
                d(fleetgeom::ident::Output::VertLeft),
                d(fleetgeom::ident::Output::Level),
                if v.within_standards { "yes" } else { "no" }
            );
        }
        if !axis.within_standards {
            println!("  neighbouring grid points already differ beyond the standards: one cell per grid point (refine the grid)");
        }
        println!("  cells (thesis Tables 4.4/4.5):");
        for c in &axis.cells {
            println!("    {:.1}..{:.1} {unit}, model at {:.1}", c[0], c[2], c[1]);
        }
    }
    if let Some(rows) = &rep.lpv {
        println!("LPV model against the bank on fresh runs (D1 RMS, mean of I_ll, I_vl, I_e):");
        println!("  {:>9} {:>7} {:>9} {:>9}", "kg", "m/s", "bank mm", "LPV mm");
        for r in rows {
            println!(
                "  {:>9.0} {:>7.1} {:>9.3} {:>9.3}",
                r.mass_kg, r.speed_mps, r.bank_d1_rms_mm, r.lpv_d1_rms_mm
            );
        }
    }
    println!(
        "wrote {} ({} cells) in {:.1} s",
        out.display(),
        rep.cells,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn refit(
    fleet: &Path,
    bank: &Path,
    out: &Path,
    opts: &RefitOptions,
    device: &DeviceArg,
    cluster: Option<&ClusterAddr>,
    memory_limit: u64,
) -> Result<()> {
    let (holdout, dry_run) = (opts.holdout, opts.dry_run);
    check_range("--holdout", holdout, 0.0, 0.9, " (a share of the runs)")?;
    if !dry_run {
        Inputs::new([fleet, bank]).check_folder(out, FolderKind::Bank)?;
    }
    // a local refit reads every recording at once (a cluster's executors read them)
    if cluster.is_none() {
        fleetgeom::banks::refit::check_refit_memory(fleet, memory_limit)?;
    }
    let backend = device.open()?;
    let rep = match cluster {
        #[cfg(feature = "cluster")]
        Some(addr) => fleetgeom::engine::grams::refit_cluster(fleet, bank, out, opts, backend.as_ref(), addr)?,
        _ => fleetgeom::banks::refit::refit(fleet, bank, out, opts, backend.as_ref())?,
    };
    for (file, why) in &rep.skipped {
        eprintln!("skipped {file}: {}", one_line(why));
    }
    println!(
        "{} calibration runs used, {} held out, {} skipped",
        rep.used.len(),
        rep.held_out.len(),
        rep.skipped.len()
    );
    print!("{}", rep.table());
    if dry_run {
        println!("dry run: nothing written");
    } else {
        println!("wrote {}", out.display());
    }
    Ok(())
}
