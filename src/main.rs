//! The `fleetgeom` command line: parses the arguments and hands each
//! command to its module in `cli/`. Exit codes: 0 success, 1 bad input (one
//! line naming the file, column or value at fault), 2 bad usage; a bug
//! prints one line starting `internal error:` and exits 1.

mod cli;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "fleetgeom",
    version,
    about = "Estimate railway track irregularities from passenger-train car-body accelerations, fleet-wide",
    long_about = "fleetgeom identifies inverse models (accelerations in, rail irregularities out) from \
                  recordings, applies them to every run of a fleet, and grades the track to EN 13848.\n\n\
                  Start with `fleetgeom demo`, which runs the whole nightly job on a built-in sample."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Hide progress bars (they are also hidden when stderr is not a terminal).
    #[arg(long, global = true)]
    quiet: bool,
    /// Memory limit for a job, bytes (default: half the physical memory). estimate, validate, fit, nightly
    /// and bank refit estimate their peak from the files' Parquet footers before reading any and are refused
    /// (exit 1, naming the file and the estimate) above it (estimate reads in batches within it); fit also
    /// checks its Gram on the data, sql keeps DataFusion's memory pool within it.
    #[arg(long, global = true, value_name = "BYTES")]
    max_memory: Option<u64>,
    /// More log output (-v info, -vv debug); FLEETGEOM_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
}

#[derive(Subcommand)]
enum Command {
    /// The main job on the built-in sample: simulate the demo fleet, build the bank, run three nights.
    Demo(cli::demo::DemoArgs),
    /// Track irregularity files.
    #[command(subcommand)]
    Track(cli::track::TrackCommand),
    /// Simulate recordings: one run over a track file, or a whole scenario into a Fleet dataset.
    Simulate(cli::simulate::SimulateArgs),
    /// Vehicle presets: natural frequencies, damping and hunting speed.
    #[command(subcommand)]
    Vehicle(cli::vehicle::VehicleCommand),
    /// Fit an inverse model (accelerations -> irregularities) to recordings with truth columns.
    Fit(cli::fit::FitArgs),
    /// Apply a model to recordings and write one Estimate file per recording.
    Estimate(cli::estimate::EstimateArgs),
    /// Singular-value uncertainty of variant models against a nominal one (thesis 4.2).
    Uncertainty(cli::uncertainty::UncertaintyArgs),
    /// Speed against peers (numpy, scipy) and CPU against GPU, side by side in one run.
    Bench(cli::bench::BenchArgs),
    /// Model banks: build one across a mass and speed grid from a scenario.
    #[command(subcommand)]
    Bank(cli::bank::BankCommand),
    /// Score a model on recordings with truth: RMS, resolving power, fit, lag, warning test (thesis 3.4).
    Validate(cli::validate::ValidateArgs),
    /// Raw logger runs (IMU, GNSS, odometer) onto the network's tracks, into a Fleet dataset.
    Ingest(cli::ingest::IngestArgs),
    /// Network-wide nightly assessment: estimate every run, fuse the passes per line, grade, list defects, trend.
    Nightly(cli::nightly::NightlyArgs),
    /// Accuracy evaluation: simulate the eval scenarios, fit every method, score on held-out track, write docs/accuracy.md.
    Accuracy(cli::accuracy::AccuracyArgs),
    /// SQL over a Fleet dataset (Apache DataFusion), in this process or on a cluster (--cluster).
    #[cfg(feature = "cluster")]
    Sql(cli::sql::SqlArgs),
    /// The processes of a Ballista cluster that runs fleetgeom's plans: scheduler, executor.
    #[cfg(feature = "cluster")]
    #[command(subcommand)]
    Cluster(cli::cluster::ClusterCommand),
}

fn main() -> ExitCode {
    cli::alloc::keep_freed_memory();
    cli::setup::quiet_vulkan_loader();
    let args = parse_cli();
    #[cfg(feature = "cluster")]
    let cluster_process = matches!(args.command, Command::Cluster(_));
    #[cfg(not(feature = "cluster"))]
    let cluster_process = false;
    cli::setup::init_logs(args.verbose, cluster_process);
    cli::setup::panic_hook();
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(args))) {
        Ok(Ok(code)) => code,
        Ok(Err(e)) => {
            let usage = cli::is_usage(&e);
            eprintln!("{}: {}", if usage { "usage" } else { "error" }, cli::error_line(&e));
            ExitCode::from(if usage { 2 } else { 1 })
        }
        Err(_) => ExitCode::from(1),
    }
}

/// Parses the command line with negative numbers accepted as values in
/// every subcommand, so `--rate -20` reaches the range check (and its clear
/// message) instead of reading as an unknown flag `-2`.
fn parse_cli() -> Cli {
    use clap::{CommandFactory, FromArgMatches};
    fn negatives(c: clap::Command) -> clap::Command {
        c.allow_negative_numbers(true).mut_subcommands(negatives)
    }
    let matches = negatives(Cli::command()).get_matches();
    Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit())
}

fn run(args: Cli) -> anyhow::Result<ExitCode> {
    let g = cli::Globals {
        quiet: args.quiet,
        memory_limit: fleetgeom::ident::memory_limit_bytes(args.max_memory),
        verbose: args.verbose > 0,
    };
    match args.command {
        Command::Demo(a) => cli::demo::run(a, &g),
        Command::Track(c) => cli::track::run(c),
        Command::Simulate(a) => cli::simulate::run(a, &g),
        Command::Vehicle(c) => cli::vehicle::run(c),
        Command::Fit(a) => cli::fit::run(a, &g),
        Command::Estimate(a) => cli::estimate::run(a, &g),
        Command::Validate(a) => cli::validate::run(a, &g),
        Command::Uncertainty(a) => cli::uncertainty::run(a, &g),
        Command::Bench(a) => cli::bench::run(a),
        Command::Bank(c) => cli::bank::run(c, &g),
        Command::Ingest(a) => cli::ingest::run(a, &g),
        Command::Nightly(a) => cli::nightly::run(a, &g),
        Command::Accuracy(a) => cli::accuracy::run(a, &g),
        #[cfg(feature = "cluster")]
        Command::Sql(a) => cli::sql::run(a, &g),
        #[cfg(feature = "cluster")]
        Command::Cluster(c) => cli::cluster::run(c),
    }?;
    Ok(ExitCode::SUCCESS)
}
