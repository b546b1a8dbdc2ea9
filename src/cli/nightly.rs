//! `fleetgeom nightly`: the network-wide nightly assessment.

use super::progress::Bars;
use super::{skipped_line, DeviceArg, Globals};
use anyhow::{bail, Result};
use clap::Args;
use fleetgeom::data::outputs::{FolderKind, Inputs};
use std::path::PathBuf;

#[derive(Args)]
pub struct NightlyArgs {
    /// Fleet dataset (line=/date=/vehicle=/run.parquet); may hold _lines.json or _lines.toml (line geometry).
    #[arg(long)]
    fleet: PathBuf,
    /// Model bank folder with bank.json, or a single model .json (a one-cell bank). Give it once per
    /// vehicle type for a mixed fleet: each run then goes to the bank whose models are of its recording's
    /// vehicle_type, and a run of a type without a bank is listed as not used. Given once, the bank serves
    /// every run.
    #[arg(long, required = true, value_name = "BANK")]
    bank: Vec<PathBuf>,
    /// Output folder: one subfolder per night (OUT/<date>/), kept across nights for trends; new, empty,
    /// or holding nothing but nights.
    #[arg(long)]
    out: PathBuf,
    /// Only this line.
    #[arg(long)]
    line: Option<String>,
    /// Only this date (YYYY-MM-DD).
    #[arg(long)]
    date: Option<String>,
    /// Only this vehicle.
    #[arg(long)]
    vehicle: Option<String>,
    /// Limits file (TOML) with [grading] and [defects] tables.
    #[arg(long)]
    limits: Option<PathBuf>,
    /// Network (GeoJSON, as `ingest` takes it): segments and defects get their address on it (km and
    /// lon/lat columns) and defects.geojson places each defect on its line's track. Without it, the
    /// fleet's _lines.json places track 1 of each line.
    #[arg(long, value_name = "FILE.geojson")]
    network: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArg,
    /// Run the map (read, mask, estimate, blend: nearly all the work) on a Ballista cluster of
    /// `fleetgeom cluster` processes, one task per recording; alignment, fusion, grading and the files
    /// stay here. Executors estimate on their CPUs and need the recordings at the same absolute paths;
    /// the banks travel with the job. The files are those of a local `--device cpu` night.
    #[cfg(feature = "cluster")]
    #[arg(long, value_name = "df://HOST:PORT")]
    cluster: Option<String>,
    #[cfg(feature = "cluster")]
    #[command(flatten)]
    executor_wait: super::cluster::ExecutorWaitArg,
}

pub fn run(a: NightlyArgs, g: &Globals) -> Result<()> {
    use fleetgeom::nightly::{MapOn, NightPlan, NightlyConfig, NightlyError, NightlyParams};
    let mut inputs = Inputs::new(std::iter::once(a.fleet.as_path()).chain(a.bank.iter().map(PathBuf::as_path)));
    if let Some(l) = &a.limits {
        inputs.add(l);
    }
    if let Some(n) = &a.network {
        inputs.add(n);
    }
    inputs.check_folder(&a.out, FolderKind::Nights)?;
    if let Some(d) = a
        .date
        .as_deref()
        .filter(|d| !fleetgeom::sim::scenario::is_calendar_date(d))
    {
        super::usage!("--date {d}: not a calendar date YYYY-MM-DD");
    }
    #[cfg(feature = "cluster")]
    let remote = match &a.cluster {
        Some(c) => {
            let addr = a.executor_wait.addr(c)?;
            if a.device.device == fleetgeom::compute::DeviceRequest::Gpu {
                super::usage!("--device gpu with --cluster: the cluster's executors estimate on their CPUs");
            }
            Some(addr)
        }
        None => None,
    };
    #[cfg(not(feature = "cluster"))]
    let remote: Option<()> = None;
    // clap requires one --bank at least
    let mut banks = a.bank.into_iter();
    let first = banks.next().unwrap_or_default();
    let other_banks: Vec<PathBuf> = banks.collect();
    let cfg = NightlyConfig {
        network: a.network,
        fleet: a.fleet,
        bank: first,
        out: a.out,
        filter: fleetgeom::data::FleetFilter {
            line: a.line,
            date: a.date,
            vehicle: a.vehicle,
        },
        limits: a.limits,
        params: NightlyParams::default(),
    };
    // A night that graded nothing still wrote its folder: print every
    // night's line first, then fail with the reason.
    let bars = Bars::new(g.quiet);
    let outcome = match &remote {
        #[cfg(feature = "cluster")]
        Some(addr) => fleetgeom::engine::nightly::run_nightly_cluster(&cfg, &other_banks, addr, g.memory_limit, &bars),
        _ => {
            // the device starts while the banks load and the fleet is scanned
            let (device, plan) = std::thread::scope(|s| {
                let plan = s.spawn(|| NightPlan::load(&cfg, &other_banks));
                (a.device.open(), plan.join())
            });
            let device = device?;
            let plan = plan.unwrap_or_else(|panic| std::panic::resume_unwind(panic));
            plan.and_then(|plan| {
                plan.check_memory(&cfg.params, g.memory_limit)?;
                plan.run(&cfg, MapOn::Here(device.as_ref()), &bars)
            })
        }
    };
    let nights = match &outcome {
        Ok(nights) | Err(NightlyError::NothingGraded { nights }) => nights,
        Err(_) => return outcome.map(|_| ()).map_err(Into::into),
    };
    if nights.is_empty() {
        bail!("{}: no runs match the filters", cfg.fleet.display());
    }
    for n in nights {
        for f in &n.failures {
            eprintln!("{}", skipped_line(f));
        }
        println!("{}", night_line(n));
        if g.verbose {
            let stages: Vec<String> = n.timings_s.iter().map(|(s, t)| format!("{s} {t:.2} s")).collect();
            let rss = n.peak_rss_mb.map_or("unknown".to_string(), |m| format!("{m:.0} MB"));
            println!("  {}: {}; peak memory {rss}", n.date, stages.join(", "));
        }
    }
    outcome.map(|_| ()).map_err(Into::into)
}

/// One night in one line: what was used, what was graded and how much of
/// the data was masked, so a partly masked night never reads as an all-clear.
fn night_line(n: &fleetgeom::nightly::NightBrief) -> String {
    let c = &n.coverage;
    let graded = match &n.nothing_graded {
        Some(_) => "NOTHING GRADED".to_string(),
        None => format!(
            "{:.1} km graded in {} segments, {:.1} % of samples masked, {} defects",
            c.graded_m / 1000.0,
            c.segments_graded,
            100.0 * c.masked_share(),
            n.defects
        ),
    };
    let lines = if n.lines > n.distinct_lines {
        format!("{} lines ({} tracks)", n.distinct_lines, n.lines)
    } else {
        format!("{} lines", n.lines)
    };
    format!(
        "{}: {} runs used, {} files not used, {lines}, {graded} -> {}",
        n.date,
        n.runs_used,
        n.runs_failed,
        n.folder.display()
    )
}
