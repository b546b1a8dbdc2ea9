//! The `fleetgeom` command line: argument parsing and printing over the
//! library. Exit codes: 0 success, 1 bad input (one line naming the file,
//! column or value at fault), 2 bad usage.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use fleetgeom::batch::{expand_paths, run_each};
use fleetgeom::compute::{self, Backend, DeviceRequest};
use fleetgeom::data::outputs::{check_distinct, FolderKind, Inputs};
use fleetgeom::data::{read_recording, Projection};
use fleetgeom::ident::fit::FitConfig;
use fleetgeom::ident::order::Criterion;
use fleetgeom::ident::{self, InputExpr, Model, Output, Structure, TargetBand};
use std::path::{Path, PathBuf};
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
    /// Memory limit for a job, bytes (default: half the physical memory); a
    /// job whose estimated need exceeds it is refused before it starts.
    #[arg(long, global = true, value_name = "BYTES")]
    max_memory: Option<u64>,
    /// More log output (-v info, -vv debug); FLEETGEOM_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
}

#[derive(Subcommand)]
enum Command {
    /// The main job on the built-in sample: simulate the demo fleet, build the bank, run three nights.
    Demo {
        /// Where the fleet, bank and nights go (reused when already there).
        #[arg(long, default_value = "fleetgeom-demo")]
        out: PathBuf,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Track irregularity files.
    #[command(subcommand)]
    Track(TrackCommand),
    /// Simulate recordings: one run over a track file, or a whole scenario into a Fleet dataset.
    Simulate(SimulateArgs),
    /// Vehicle presets: natural frequencies, damping and hunting speed.
    #[command(subcommand)]
    Vehicle(VehicleCommand),
    /// Fit an inverse model (accelerations -> irregularities) to recordings with truth columns.
    Fit(FitArgs),
    /// Apply a model to recordings and write one Estimate file per recording.
    Estimate(EstimateArgs),
    /// Singular-value uncertainty of variant models against a nominal one (thesis 4.2).
    Uncertainty(UncertaintyArgs),
    /// Speed against peers (numpy, scipy) and CPU against GPU, side by side in one run.
    Bench(BenchArgs),
    /// Model banks: build one across a mass and speed grid from a scenario.
    #[command(subcommand)]
    Bank(BankCommand),
    /// Score a model on recordings with truth: RMS, resolving power, fit, lag, warning test (thesis 3.4).
    Validate(ValidateArgs),
    /// Network-wide nightly assessment: estimate every run, fuse the passes per line, grade, list defects, trend.
    Nightly(NightlyArgs),
    /// Accuracy evaluation: simulate the eval scenarios, fit every method, score on held-out track, write docs/accuracy.md.
    Accuracy(AccuracyArgs),
}

#[derive(Args)]
struct AccuracyArgs {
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

#[derive(Subcommand)]
enum TrackCommand {
    /// Synthesize the four rail channels from a published spectrum (seeded, reproducible).
    Synth(SynthArgs),
}

#[derive(Args)]
struct SynthArgs {
    /// Spectrum: fra1..fra6, erri-low, erri-high, china-hsr.
    #[arg(long)]
    spectrum: fleetgeom::track::Spectrum,
    /// Track length, m.
    #[arg(long)]
    length: f64,
    /// Grid step, m.
    #[arg(long, default_value_t = 0.25)]
    dx: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Shortest wavelength synthesized, m.
    #[arg(long, default_value_t = 1.0)]
    min_wavelength: f64,
    /// Longest wavelength synthesized, m.
    #[arg(long, default_value_t = 200.0)]
    max_wavelength: f64,
    /// TOML file with isolated defects to superimpose: [[defect]] kind = "dip", chainage_m = .., length_m = .., depth_mm = ..
    #[arg(long)]
    defects: Option<PathBuf>,
    /// Track file to write (.parquet).
    #[arg(long)]
    out: PathBuf,
}

/// Where compute runs.
#[derive(Args, Clone)]
struct DeviceArg {
    /// auto: a real GPU when present, else the CPU; cpu; gpu (any adapter, the software one included).
    #[arg(long, value_enum, default_value_t = DeviceRequest::Auto)]
    device: DeviceRequest,
}

impl DeviceArg {
    /// Opens the chosen backend and says which it is: on stderr when the
    /// user asked for the GPU (so they see which adapter ran), else with -v.
    fn open(&self) -> Result<Box<dyn Backend>> {
        let b = compute::open(self.device)?;
        if self.device == DeviceRequest::Gpu {
            eprintln!("compute: {}", b.describe());
        } else {
            tracing::info!("compute: {}", b.describe());
        }
        Ok(b)
    }
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum StructureKind {
    Arx,
    Fir,
}

#[derive(Args)]
struct FitArgs {
    /// Recording files, or folders searched for .parquet files.
    #[arg(long, num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    #[arg(long, value_enum, default_value_t = StructureKind::Arx)]
    structure: StructureKind,
    /// ARX output order (lags of every output in every equation).
    #[arg(long, default_value_t = 10)]
    na: usize,
    /// ARX input order (number of input lags per input).
    #[arg(long, default_value_t = 10)]
    nb: usize,
    /// ARX input delay: leading zeros of B (1 makes the first input term u(t-1)).
    #[arg(long, default_value_t = 1)]
    nk: usize,
    /// Choose na = nb in A..B by --criterion instead of fixing them, e.g. 2..20.
    #[arg(long, value_name = "A..B")]
    orders: Option<String>,
    #[arg(long, value_enum, default_value_t = Criterion::Saturation)]
    criterion: Criterion,
    /// FIR look-ahead in samples.
    #[arg(long, default_value_t = 20)]
    lead: usize,
    /// FIR look-behind in samples.
    #[arg(long, default_value_t = 20)]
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
    #[arg(long, value_enum, default_value_t = TargetBand::Raw)]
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
    /// Take the inputs of a named sensor layout: thesis, both-bogies.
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

#[derive(Args)]
struct EstimateArgs {
    /// Model file, or a bank folder (bank.json): each recording gets the cell of its mass and mean speed.
    #[arg(long)]
    model: PathBuf,
    /// Recording files, or folders searched for .parquet files.
    #[arg(long, num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    /// Output folder (file names, and paths below a given folder, are kept).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArg,
}

#[derive(Args)]
struct ValidateArgs {
    /// Model file.
    #[arg(long)]
    model: PathBuf,
    /// Recordings with truth columns, or folders of them.
    #[arg(long, num_args = 1.., required = true)]
    data: Vec<PathBuf>,
    /// Validation window start, chainage m.
    #[arg(long)]
    from: Option<f64>,
    /// Validation window end, chainage m.
    #[arg(long)]
    to: Option<f64>,
    /// Warning slot, s at the data's mean speed (thesis: 0.25 s).
    #[arg(long, default_value_t = 0.25)]
    slot_s: f64,
    /// Warning threshold for one output, e.g. --threshold I_e=1.5 (defaults: lateral 3, vertical 5, level 1 mm).
    #[arg(long = "threshold", value_name = "OUTPUT=MM")]
    thresholds: Vec<String>,
    /// Report file (JSON, keys as in the README).
    #[arg(long)]
    json: PathBuf,
    /// Optional HTML report with plots and warning tables.
    #[arg(long)]
    html: Option<PathBuf>,
    #[command(flatten)]
    device: DeviceArg,
}

#[derive(Args)]
struct UncertaintyArgs {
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

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum BenchDevice {
    Cpu,
    Gpu,
    Both,
}

#[derive(Args)]
struct NightlyArgs {
    /// Fleet dataset (line=/date=/vehicle=/run.parquet); may hold _lines.json or _lines.toml (line geometry).
    #[arg(long)]
    fleet: PathBuf,
    /// Model bank folder with bank.json, or a single model .json (a one-cell bank).
    #[arg(long)]
    bank: PathBuf,
    /// Output folder: one subfolder per night (OUT/<date>/), kept across nights for trends.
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
    #[command(flatten)]
    device: DeviceArg,
}

#[derive(Args)]
struct BenchArgs {
    /// cpu: fit vs numpy, filter bank vs scipy; gpu: Gram and filter bank, GPU vs CPU; both.
    #[arg(long, value_enum, default_value_t = BenchDevice::Both)]
    device: BenchDevice,
    /// Samples for the fit and filter benchmarks (reference shape: 1,000,000).
    #[arg(long, default_value_t = 1_000_000)]
    samples: usize,
    /// Largest size of the GPU-vs-CPU sweep (sizes go up by 10x from 1e5).
    #[arg(long, default_value_t = 1_000_000)]
    max_samples: usize,
    /// Repetitions per measurement (the median is reported).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// A Fleet dataset for the nightly-job and refit throughput cases (with --bank).
    #[arg(long, requires = "bank")]
    fleet: Option<PathBuf>,
    /// The bank for the nightly-job and refit throughput cases.
    #[arg(long, requires = "fleet")]
    bank: Option<PathBuf>,
    /// Results as JSON.
    #[arg(long)]
    json: PathBuf,
}

#[derive(Args)]
struct SimulateArgs {
    /// Scenario file (lines, vehicles, runs or a schedule); writes a Fleet dataset to --out.
    #[arg(long, conflicts_with_all = ["track", "vehicle"])]
    scenario: Option<PathBuf>,
    /// Track file for a single run.
    #[arg(long, requires = "vehicle")]
    track: Option<PathBuf>,
    /// Vehicle preset for a single run: e2, manchester1, crh380a.
    #[arg(long)]
    vehicle: Option<String>,
    /// Constant speed, m/s.
    #[arg(long, default_value_t = 20.0)]
    speed: f64,
    /// Car-body mass including load, kg (default: the preset's empty car body).
    #[arg(long)]
    mass_kg: Option<f64>,
    /// Output sample rate, Hz.
    #[arg(long, default_value_t = 200.0)]
    rate: f64,
    /// Accelerometer noise density, micro-g per root hertz.
    #[arg(long, default_value_t = 0.0)]
    noise_ug_rthz: f64,
    /// Named sensor layout: thesis (default), both-bogies.
    #[arg(long, requires = "vehicle")]
    layout: Option<String>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Start chainage of the leading wheelset, m (default: 30 m into the track, whose first 100 m are faded in).
    #[arg(long)]
    start: Option<f64>,
    /// Distance to run, m (default: to 50 m before the track's end).
    #[arg(long)]
    length: Option<f64>,
    /// Recording file (single run) or Fleet folder (scenario).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Subcommand)]
enum VehicleCommand {
    /// Natural frequencies and damping ratios of the linearised model, and the hunting speed.
    Modes {
        /// e2, manchester1, crh380a.
        #[arg(long)]
        vehicle: String,
        /// Speed at which the model is linearised, m/s.
        #[arg(long, default_value_t = 20.0)]
        speed: f64,
    },
}

#[derive(Subcommand)]
enum BankCommand {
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
        #[arg(long, default_value_t = 0.2)]
        holdout: f64,
        #[arg(long, default_value_t = 1)]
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
    },
}

fn main() -> ExitCode {
    fleetgeom::alloc::keep_freed_memory();
    quiet_vulkan_loader();
    let cli = parse_cli();
    init_logs(cli.verbose);
    // One line for the first panic only: rayon re-raises a worker's panic on
    // the calling thread, which would print it twice.
    static PANICKED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    std::panic::set_hook(Box::new(|info| {
        if PANICKED.swap(true, std::sync::atomic::Ordering::SeqCst) {
            return;
        }
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        eprintln!(
            "internal error: {}{at} (a bug in fleetgeom; please report it)",
            one_line(&msg)
        );
    }));
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(cli))) {
        Ok(Ok(code)) => code,
        Ok(Err(e)) => {
            let usage = e.chain().any(|c| {
                c.downcast_ref::<Usage>().is_some()
                    || c.downcast_ref::<ident::IdentError>()
                        .is_some_and(ident::IdentError::is_usage)
            });
            eprintln!("{}: {}", if usage { "usage" } else { "error" }, error_line(&e));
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

/// A usage error found after parsing (a flag's value out of range, flags
/// that do not fit together): exit code 2, like clap's own.
#[derive(Debug)]
struct Usage(String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

/// Returns a usage error (exit 2) from the enclosing function.
macro_rules! usage {
    ($($arg:tt)*) => {
        return Err(anyhow::Error::new(Usage(format!($($arg)*))))
    };
}

/// An error and its causes as one line: a cause already spelled out by the
/// message before it is left out (no "X: X"), and multi-line messages
/// (TOML's, with a source excerpt) keep their first and last lines.
fn error_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = one_line(&cause.to_string());
        if text.is_empty() || line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

/// A message on one line: a multi-line message (a parser's, with an excerpt
/// of the source and a caret) keeps its first and last non-empty lines.
fn one_line(msg: &str) -> String {
    let lines: Vec<&str> = msg.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    match lines.as_slice() {
        [] => String::new(),
        [one] => one.to_string(),
        [first, .., last] => format!("{first}: {last}"),
    }
}

/// Checks a numeric flag against its documented range (inclusive), before
/// any work: a NaN or an out-of-range value is a usage error naming the flag.
fn check_range(flag: &str, value: f64, lo: f64, hi: f64, unit: &str) -> Result<()> {
    if !(value >= lo && value <= hi) {
        usage!("{flag} {value}: must be between {lo} and {hi}{unit}");
    }
    Ok(())
}

/// Mesa's Vulkan drivers complain on stderr when XDG_RUNTIME_DIR is unset
/// (as on servers and in CI); give them a private one before any thread starts.
fn quiet_vulkan_loader() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let user = std::env::var("USER").unwrap_or_else(|_| "user".into());
    let dir = std::env::temp_dir().join(format!("fleetgeom-runtime-{user}"));
    #[cfg(unix)]
    let made = {
        use std::os::unix::fs::DirBuilderExt;
        std::fs::DirBuilder::new()
            .mode(0o700)
            .recursive(true)
            .create(&dir)
            .is_ok()
    };
    #[cfg(not(unix))]
    let made = std::fs::create_dir_all(&dir).is_ok();
    if made {
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    }
}

fn init_logs(verbose: u8) {
    let level = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("FLEETGEOM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .init();
}

fn run(cli: Cli) -> Result<ExitCode> {
    let done = match cli.command {
        Command::Demo { out, device } => cmd_demo(&out, &device, cli.quiet),
        Command::Track(TrackCommand::Synth(a)) => cmd_synth(a),
        Command::Simulate(a) => cmd_simulate(a, cli.quiet),
        Command::Vehicle(VehicleCommand::Modes { vehicle, speed }) => cmd_modes(&vehicle, speed),
        Command::Fit(a) => cmd_fit(a, ident::memory_limit_bytes(cli.max_memory), cli.quiet),
        Command::Estimate(a) => cmd_estimate(a, cli.quiet),
        Command::Validate(a) => cmd_validate(a, cli.quiet),
        Command::Uncertainty(a) => cmd_uncertainty(a, cli.quiet),
        Command::Bench(a) => cmd_bench(a),
        Command::Bank(BankCommand::Build { scenario, out, device }) => {
            cmd_bank_build(&scenario, &out, &device, cli.quiet)
        }
        Command::Bank(BankCommand::Refit {
            fleet,
            bank,
            out,
            holdout,
            seed,
            dry_run,
            accept_unvalidated,
            device,
        }) => {
            let opts = fleetgeom::uncertainty::refit::RefitOptions {
                holdout,
                seed,
                dry_run,
                accept_unvalidated,
            };
            cmd_bank_refit(&fleet, &bank, &out, &opts, &device)
        }
        Command::Nightly(a) => cmd_nightly(a, cli.quiet),
        Command::Accuracy(a) => cmd_accuracy(a, cli.quiet),
    };
    done.map(|()| ExitCode::SUCCESS)
}

fn cmd_accuracy(a: AccuracyArgs, quiet: bool) -> Result<()> {
    let inputs = Inputs::new([a.eval.as_path()]);
    inputs.check_file(&a.doc)?;
    if let Some(j) = &a.json {
        inputs.check_file(j)?;
    }
    let backend = a.device.open()?;
    let started = std::time::Instant::now();
    let pb = fleetgeom::batch::spinner("accuracy", quiet);
    let results = fleetgeom::accuracy::run_all(&a.eval, backend.as_ref(), &|step| pb.set_message(step.to_string()))?;
    pb.finish_and_clear();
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

fn cmd_nightly(a: NightlyArgs, quiet: bool) -> Result<()> {
    use fleetgeom::nightly::{run_nightly, NightlyConfig, NightlyError, NightlyParams};
    let mut inputs = Inputs::new([a.fleet.as_path(), a.bank.as_path()]);
    if let Some(l) = &a.limits {
        inputs.add(l);
    }
    inputs.check_folder_merge(&a.out)?;
    inputs.check_holds_none(&a.out)?;
    let backend = a.device.open()?;
    let cfg = NightlyConfig {
        fleet: a.fleet,
        bank: a.bank,
        out: a.out,
        filter: fleetgeom::data::FleetFilter {
            line: a.line,
            date: a.date,
            vehicle: a.vehicle,
        },
        limits: a.limits,
        params: NightlyParams::default(),
        quiet,
    };
    // A night that graded nothing still wrote its folder: print every
    // night's line first, then fail with the reason.
    let (nights, nothing) = match run_nightly(&cfg, backend.as_ref()) {
        Ok(nights) => (nights, None),
        Err(NightlyError::NothingGraded { nights }) => (nights.clone(), Some(NightlyError::NothingGraded { nights })),
        Err(e) => return Err(e.into()),
    };
    if nights.is_empty() {
        bail!("{}: no runs match the filters", cfg.fleet.display());
    }
    for n in &nights {
        for f in &n.failures {
            eprintln!("{}", skipped_line(f));
        }
        println!("{}", night_line(n));
    }
    if let Some(e) = nothing {
        return Err(e.into());
    }
    Ok(())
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
    format!(
        "{}: {} runs used, {} files not used, {} lines, {graded} -> {}",
        n.date,
        n.runs_used,
        n.runs_failed,
        n.lines,
        n.folder.display()
    )
}

/// `skipped FILE: reason`, with the file named once even when the reason
/// already starts with it.
fn skipped_line(f: &fleetgeom::batch::Failure) -> String {
    let path = f.path.display().to_string();
    let reason = one_line(&f.reason);
    let reason = reason.strip_prefix(&format!("{path}: ")).unwrap_or(&reason);
    format!("skipped {path}: {reason}")
}

/// Prints each failed file on stderr; fails when nothing was usable.
fn report_failures(failures: &[fleetgeom::batch::Failure], ok: usize) -> Result<()> {
    for f in failures {
        eprintln!("{}", skipped_line(f));
    }
    if ok == 0 {
        bail!("no usable input: every file failed");
    }
    Ok(())
}

/// Parses `A..B` (flag `flag`) into two values; a malformed range is a
/// usage error.
fn parse_pair<T: std::str::FromStr>(flag: &str, s: &str, what: &str, example: &str) -> Result<(T, T)> {
    let Some((a, b)) = s.split_once("..") else {
        usage!("{flag} `{s}`: expected A..B, e.g. {example}");
    };
    let p = |v: &str| -> Result<T> {
        match v.trim().parse::<T>() {
            Ok(x) => Ok(x),
            Err(_) => usage!("{flag} `{s}`: `{}` is not {what}", v.trim()),
        }
    };
    Ok((p(a)?, p(b)?))
}

fn parse_range(s: &str) -> Result<(usize, usize)> {
    let (lo, hi) = parse_pair::<usize>("--orders", s, "a whole number", "2..20")?;
    if lo == 0 || hi < lo {
        usage!("--orders `{s}`: need 1 <= A <= B");
    }
    Ok((lo, hi))
}

fn cmd_fit(a: FitArgs, memory_limit: u64, quiet: bool) -> Result<()> {
    let orders = a.orders.as_deref().map(parse_range).transpose()?;
    if orders.is_some() && a.structure != StructureKind::Arx {
        usage!("--orders selects ARX orders; use it with --structure arx");
    }
    let paths = expand_paths(&a.data);
    Inputs::new(a.data.iter().chain(&paths).map(PathBuf::as_path)).check_file(&a.out)?;
    let inputs = if let Some(l) = &a.layout {
        fleetgeom::vehicle::layout_inputs(l)
            .with_context(|| {
                format!(
                    "unknown layout `{l}` (known: {})",
                    fleetgeom::vehicle::LAYOUTS.join(", ")
                )
            })?
            .iter()
            .map(|s| InputExpr::parse(s))
            .collect::<Result<_, _>>()?
    } else if a.inputs.is_empty() {
        ident::thesis_inputs()
    } else {
        a.inputs.iter().map(|s| InputExpr::parse(s)).collect::<Result<_, _>>()?
    };
    let outputs = if a.outputs.is_empty() {
        ident::thesis_outputs()
    } else {
        a.outputs.iter().map(|s| Output::parse(s)).collect::<Result<_, _>>()?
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
    let backend = a.device.open()?;
    let (ok, failed) = run_each(&paths, "reading", quiet, |p| read_recording(p, Projection::All));
    report_failures(&failed, ok.len())?;
    let recs: Vec<(String, fleetgeom::data::Recording)> =
        ok.into_iter().map(|(p, r)| (p.display().to_string(), r)).collect();
    if let Some((lo, hi)) = orders {
        let table = order_table(&recs, &cfg, lo, hi, a.nk, a.criterion, memory_limit)?;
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

/// Prepares training and validation segments (outside the training window)
/// and scores the nested orders.
fn order_table(
    recs: &[(String, fleetgeom::data::Recording)],
    cfg: &FitConfig,
    lo: usize,
    hi: usize,
    nk: usize,
    criterion: Criterion,
    memory_limit: u64,
) -> Result<ident::order::OrderTable> {
    use fleetgeom::ident::fit::{prepare_training_within, segments_of};
    let mut train = Vec::new();
    let mut valid = Vec::new();
    for p in prepare_training_within(recs, cfg, memory_limit)?.1 {
        train.extend(segments_of(&p, cfg.from_m, cfg.to_m, cfg.detrend));
        if cfg.from_m.is_some() || cfg.to_m.is_some() {
            valid.extend(segments_of(&p, None, cfg.from_m, cfg.detrend));
            valid.extend(segments_of(&p, cfg.to_m, None, cfg.detrend));
        }
    }
    if cfg.reverse {
        train = train.into_iter().map(ident::Segment::reversed).collect();
        valid = valid.into_iter().map(ident::Segment::reversed).collect();
    }
    let criterion = if criterion == Criterion::Validation && valid.is_empty() {
        eprintln!("note: no data outside the training window; choosing by saturation instead of validation loss");
        Criterion::Saturation
    } else {
        criterion
    };
    Ok(ident::order::select_arx_order_within(
        &train,
        &valid,
        lo,
        hi,
        nk,
        criterion,
        memory_limit,
    )?)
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

fn cmd_estimate(a: EstimateArgs, quiet: bool) -> Result<()> {
    // Every destination is known before any work: none may be an input, and
    // no two recordings may share one.
    let paths = expand_paths(&a.data);
    let inputs = Inputs::new(a.data.iter().chain(&paths).chain([&a.model]).map(PathBuf::as_path));
    inputs.check_folder_merge(&a.out)?;
    let dests: Vec<(PathBuf, PathBuf)> = paths
        .iter()
        .map(|p| (p.clone(), output_path(&a.out, &a.data, p)))
        .collect();
    check_distinct(&dests)?;
    for (_, d) in &dests {
        inputs.check_file(d)?;
    }
    let backend = a.device.open()?;
    // A model file, or a bank folder whose cell is chosen per recording by
    // its mass and mean speed.
    let (models, bank): (Vec<(String, Model)>, Option<fleetgeom::uncertainty::Bank>) = if a.model.is_dir() {
        let lb = fleetgeom::uncertainty::refit::load_bank(&a.model)?;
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
        b.select(r.meta.mass_kg, v)
            .with_context(|| format!("mass {} kg at {v:.1} m/s is outside the bank's cells", r.meta.mass_kg))
    };
    let (read, mut failed) = run_each(&paths, "reading", quiet, |p| read_recording(p, Projection::NoTruth));
    let mut written = 0;
    // Batches bound memory; each batch is one filter-bank call per model on the backend.
    let pb = fleetgeom::batch::progress(read.len(), "estimating", quiet);
    for chunk in read.chunks(64) {
        let names: Vec<String> = chunk.iter().map(|(p, _)| p.display().to_string()).collect();
        let picks: Vec<Result<usize>> = chunk.iter().map(|(_, r)| choose(r)).collect();
        let mut results: Vec<Option<Result<ident::Estimate>>> = (0..chunk.len()).map(|_| None).collect();
        for (k, (_, model)) in models.iter().enumerate() {
            let idx: Vec<usize> = (0..chunk.len())
                .filter(|i| matches!(picks[*i], Ok(m) if m == k))
                .collect();
            if idx.is_empty() {
                continue;
            }
            let items: Vec<(&str, &fleetgeom::data::Recording)> =
                idx.iter().map(|i| (names[*i].as_str(), &chunk[*i].1)).collect();
            for (i, est) in idx.iter().zip(model.estimate_batch(&items, backend.as_ref())) {
                results[*i] = Some(est.map_err(anyhow::Error::from));
            }
        }
        for (((p, _), pick), est) in chunk.iter().zip(picks).zip(results) {
            let dest = output_path(&a.out, &a.data, p);
            let mut src = std::collections::BTreeMap::new();
            src.insert("source".to_string(), p.display().to_string());
            let done = pick.and_then(|k| {
                let e = est.unwrap_or_else(|| Err(anyhow::anyhow!("not estimated")))?;
                // An all-null file would read as an estimate; it is a failure.
                if e.masked >= e.t.len() {
                    bail!("every one of its {} samples was masked (warm-up, stops or implausible values): nothing estimated", e.t.len());
                }
                ident::write_estimate(&dest, &e, &models[k].0, &src)?;
                Ok((e.t.len(), e.masked))
            });
            match done {
                Ok((n, masked)) => {
                    written += 1;
                    pb.suspend(|| println!("wrote {} ({n} samples, {masked} null)", dest.display()));
                }
                Err(e) => failed.push(fleetgeom::batch::Failure {
                    path: p.clone(),
                    reason: format!("{e:#}"),
                }),
            }
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    report_failures(&failed, written)?;
    println!("{written} estimated, {} failed", failed.len());
    Ok(())
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct DefectFile {
    #[serde(default)]
    defect: Vec<fleetgeom::track::Defect>,
}

fn cmd_synth(a: SynthArgs) -> Result<()> {
    use fleetgeom::track::{apply_defects, synthesize, SynthConfig};
    Inputs::new(a.defects.as_deref()).check_file(&a.out)?;
    check_range("--length", a.length, 1.0, 1e7, " m")?;
    check_range("--dx", a.dx, 0.01, 10.0, " m")?;
    check_range(
        "--min-wavelength",
        a.min_wavelength,
        2.0 * a.dx,
        1e4,
        " m (at least twice --dx)",
    )?;
    check_range(
        "--max-wavelength",
        a.max_wavelength,
        a.min_wavelength,
        1e4,
        " m (at least --min-wavelength)",
    )?;
    if a.length / a.dx > 1e8 {
        usage!(
            "--length {} at --dx {}: {:.0} samples is more than 1e8; lower --length or raise --dx",
            a.length,
            a.dx,
            a.length / a.dx
        );
    }
    let cfg = SynthConfig {
        spectrum: a.spectrum,
        length_m: a.length,
        dx_m: a.dx,
        seed: a.seed,
        wavelength_min_m: a.min_wavelength,
        wavelength_max_m: a.max_wavelength,
    };
    let mut track = synthesize(&cfg)?;
    if let Some(p) = &a.defects {
        let text = std::fs::read_to_string(p).with_context(|| format!("{}", p.display()))?;
        let file: DefectFile = toml::from_str(&text).with_context(|| format!("{}", p.display()))?;
        apply_defects(&mut track, &file.defect).with_context(|| format!("{}", p.display()))?;
        track
            .meta
            .insert("defects".into(), serde_json::to_string(&file.defect)?);
    }
    fleetgeom::data::write_track(&a.out, &track)?;
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    println!(
        "wrote {} ({} samples, {} m at {} m; {} seed {})",
        a.out.display(),
        track.len(),
        a.length,
        a.dx,
        a.spectrum,
        a.seed
    );
    println!(
        "  rms mm: lat_left {:.2}  lat_right {:.2}  vert_left {:.2}  vert_right {:.2}",
        rms(&track.lat_left),
        rms(&track.lat_right),
        rms(&track.vert_left),
        rms(&track.vert_right)
    );
    Ok(())
}

fn cmd_validate(a: ValidateArgs, quiet: bool) -> Result<()> {
    use fleetgeom::assess::report::thesis_comparison;
    use fleetgeom::assess::validate::{validate, ValidateConfig};
    let paths = expand_paths(&a.data);
    let inputs = Inputs::new(a.data.iter().chain(&paths).chain([&a.model]).map(PathBuf::as_path));
    inputs.check_file(&a.json)?;
    if let Some(h) = &a.html {
        inputs.check_file(h)?;
        check_distinct(&[
            (PathBuf::from("--json"), a.json.clone()),
            (PathBuf::from("--html"), h.clone()),
        ])?;
    }
    for (flag, v) in [("--from", a.from), ("--to", a.to)] {
        if let Some(v) = v {
            check_range(flag, v, -1e9, 1e9, " m")?;
        }
    }
    if let (Some(f), Some(t)) = (a.from, a.to) {
        if t <= f {
            usage!("--from {f} --to {t}: the window is empty (need --from < --to)");
        }
    }
    check_range("--slot-s", a.slot_s, 0.01, 60.0, " s")?;
    let model = Model::load(&a.model)?;
    let (ok, failed) = run_each(&paths, "reading", quiet, |p| read_recording(p, Projection::All));
    report_failures(&failed, ok.len())?;
    let recs: Vec<(String, fleetgeom::data::Recording)> =
        ok.into_iter().map(|(p, r)| (p.display().to_string(), r)).collect();
    let mut thresholds = std::collections::BTreeMap::new();
    for t in &a.thresholds {
        let Some((k, v)) = t.split_once('=') else {
            usage!("--threshold `{t}`: expected OUTPUT=MM, e.g. I_e=1.5");
        };
        let Ok(mm) = v.trim().parse::<f64>() else {
            usage!("--threshold `{t}`: `{v}` is not a number");
        };
        if !(mm > 0.0 && mm.is_finite()) {
            usage!("--threshold `{t}`: the threshold must be a positive number of mm");
        }
        let output = match Output::parse(k) {
            Ok(o) => o,
            Err(e) => usage!("--threshold `{t}`: {e}"),
        };
        thresholds.insert(output.symbol().to_string(), mm);
    }
    let cfg = ValidateConfig {
        from_m: a.from,
        to_m: a.to,
        slot_s: a.slot_s,
        thresholds_mm: thresholds,
    };
    let backend = a.device.open()?;
    let (report, series) = validate(&model, &a.model.display().to_string(), &recs, &cfg, backend.as_ref())?;
    let json = serde_json::to_string_pretty(&report)?;
    fleetgeom::data::table::write_bytes_atomic(&a.json, json.as_bytes())?;
    print!("{}", thesis_comparison(&report));
    println!("wrote {}", a.json.display());
    if let Some(h) = &a.html {
        let page = fleetgeom::report::html::validation_html(&report, &series);
        fleetgeom::data::table::write_bytes_atomic(h, page.as_bytes())?;
        println!("wrote {}", h.display());
    }
    Ok(())
}

fn parse_band(s: &str) -> Result<(f64, f64)> {
    let (lo, hi) = parse_pair::<f64>("--band", s, "a number", "0.9..1.85 (Hz)")?;
    if !(lo > 0.0 && hi > lo && hi.is_finite()) {
        usage!("--band `{s}`: need 0 < LO < HI, in Hz");
    }
    Ok((lo, hi))
}

fn cmd_uncertainty(a: UncertaintyArgs, quiet: bool) -> Result<()> {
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
    for p in expand_paths(&a.data) {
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
            let paths = expand_paths(&a.data);
            let (ok, failed) = run_each(&paths, "reading", quiet, |p| read_recording(p, Projection::NoTruth));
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
    let outputs: Vec<String> = nominal.outputs.iter().map(|o| o.symbol().to_string()).collect();
    print!("{}", format_table(&report, &outputs, &standards));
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

fn cmd_bench(a: BenchArgs) -> Result<()> {
    use fleetgeom::bench::{backend_cases, filter_vs_scipy, fit_vs_numpy, model_vs_scipy};
    Inputs::new(a.fleet.iter().chain(&a.bank).map(PathBuf::as_path)).check_file(&a.json)?;
    check_range("--samples", a.samples as f64, 1000.0, 1e8, "")?;
    check_range("--max-samples", a.max_samples as f64, 1000.0, 1e8, "")?;
    check_range("--reps", a.reps as f64, 1.0, 1000.0, "")?;
    let scratch = std::env::temp_dir();
    let mut cases = Vec::new();
    let mut adapter = None;
    if a.device != BenchDevice::Gpu {
        eprintln!("fit vs numpy, N = {} ...", a.samples);
        cases.extend(fit_vs_numpy(a.samples, a.reps, &scratch));
        eprintln!("filter bank vs scipy ...");
        cases.extend(filter_vs_scipy(64, a.samples, 10, a.reps, &scratch));
        eprintln!("model run vs scipy ...");
        cases.push(model_vs_scipy(a.samples, a.reps, &scratch));
    }
    #[cfg(feature = "gpu")]
    let bandwidth = match a.device {
        BenchDevice::Cpu => None,
        _ => match fleetgeom::gpu::GpuContext::new(fleetgeom::gpu::DeviceChoice::Gpu) {
            Ok(Some(ctx)) => fleetgeom::gpu::copy_bandwidth(&ctx, 256 << 20).ok(),
            _ => None,
        },
    };
    #[cfg(not(feature = "gpu"))]
    let bandwidth: Option<f64> = None;
    if a.device != BenchDevice::Cpu {
        match compute::open(DeviceRequest::Gpu) {
            Ok(gpu) => {
                eprintln!("GPU vs CPU on {} ...", gpu.describe());
                adapter = Some(gpu.describe());
                let mut sizes = vec![];
                let mut n = 100_000;
                while n <= a.max_samples {
                    sizes.push(n);
                    n *= 10;
                }
                cases.extend(backend_cases(gpu.as_ref(), &sizes, &[1, 21], a.reps, bandwidth));
            }
            Err(e) => eprintln!("no GPU benchmark: {e}"),
        }
    }
    if let (Some(fleet), Some(bank)) = (&a.fleet, &a.bank) {
        eprintln!("nightly and refit throughput on {} ...", fleet.display());
        let cpu = compute::CpuBackend;
        let gpu = if a.device == BenchDevice::Cpu {
            None
        } else {
            compute::open(DeviceRequest::Gpu).ok()
        };
        let mut backends: Vec<&dyn Backend> = Vec::new();
        if a.device != BenchDevice::Gpu {
            backends.push(&cpu);
        }
        if let Some(g) = &gpu {
            backends.push(g.as_ref());
        }
        cases.extend(fleetgeom::bench::fleet_cases(fleet, bank, &backends));
    }
    println!(
        "{:<46} {:<34} {:>10} {:>10} {:>8}",
        "case", "size", "ours s", "peer s", "ratio"
    );
    for c in &cases {
        let peer = c.peer_median_s.map_or("-".into(), |v| format!("{v:.4}"));
        let ratio = c.speedup.map_or("-".into(), |v| format!("{v:.1}x"));
        println!(
            "{:<46} {:<34} {:>10.4} {:>10} {:>8}",
            c.name, c.size, c.ours_median_s, peer, ratio
        );
        println!("    ours: {}", c.ours);
        if let Some(p) = &c.peer {
            println!("    peer: {p}");
        }
        if !c.note.is_empty() {
            println!("    note: {}", c.note);
        }
    }
    if let Some(bw) = bandwidth {
        println!(
            "copy kernel bandwidth: {:.2} GB/s on {}",
            bw / 1e9,
            adapter.as_deref().unwrap_or("?")
        );
    }
    let out = serde_json::json!({
        "threads": rayon::current_num_threads(),
        "adapter": adapter,
        "copy_bandwidth_bytes_per_s": bandwidth,
        "cases": cases,
    });
    fleetgeom::data::table::write_bytes_atomic(&a.json, serde_json::to_string_pretty(&out)?.as_bytes())?;
    println!("wrote {}", a.json.display());
    Ok(())
}

fn cmd_simulate(a: SimulateArgs, quiet: bool) -> Result<()> {
    use fleetgeom::sim::scenario::{generate, Scenario};
    if let Some(path) = &a.scenario {
        let inputs = Inputs::new([path.as_path()]);
        inputs.check_folder_merge(&a.out)?;
        inputs.check_holds_none(&a.out)?;
        let s = Scenario::load(path)?;
        let runs = s.all_runs().len();
        let pb = fleetgeom::batch::progress(runs, "simulating", quiet);
        let started = std::time::Instant::now();
        let gen = generate(&s, &a.out, &|| pb.inc(1))?;
        pb.finish_and_clear();
        println!(
            "scenario `{}`: {} recordings, {} tracks under {} in {:.1} s",
            s.name,
            gen.recordings.len(),
            gen.tracks.len(),
            a.out.display(),
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let (Some(track), Some(vehicle)) = (&a.track, &a.vehicle) else {
        usage!("simulate: give --scenario FILE, or --track FILE with --vehicle PRESET");
    };
    Inputs::new([track.as_path()]).check_file(&a.out)?;
    check_range("--speed", a.speed, 0.5, 150.0, " m/s")?;
    check_range("--rate", a.rate, 1.0, 5000.0, " Hz")?;
    check_range("--noise-ug-rthz", a.noise_ug_rthz, 0.0, 1e5, " micro-g per root hertz")?;
    for (flag, v) in [("--start", a.start), ("--length", a.length), ("--mass-kg", a.mass_kg)] {
        if let Some(v) = v {
            check_range(flag, v, 0.0, 1e7, "")?;
        }
    }
    let mut t = fleetgeom::data::read_track(track)?;
    let params = fleetgeom::vehicle::preset(vehicle)?;
    // A run that starts on rough track has no static state to start from;
    // fading the first 100 m in lets it start at rest, as scenarios do.
    fleetgeom::sim::scenario::fade_in(&mut t, 100.0);
    let start = a.start.unwrap_or(t.x0 + 30.0);
    let end = t.x(t.len().saturating_sub(1));
    let extra = match a.mass_kg {
        Some(m) if m < params.car_body.mass => bail!(
            "--mass-kg {m}: below the {} preset's empty car body ({} kg)",
            vehicle,
            params.car_body.mass
        ),
        Some(m) => m - params.car_body.mass,
        None => 0.0,
    };
    let cfg = fleetgeom::sim::RunConfig {
        speed_mps: Some(a.speed),
        start_m: start,
        length_m: a.length.unwrap_or(end - start - 50.0),
        sample_rate_hz: a.rate,
        extra_mass_kg: extra,
        noise_ug_rthz: a.noise_ug_rthz,
        layout: a.layout.clone(),
        seed: a.seed,
        run_id: a
            .out
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        ..Default::default()
    };
    let started = std::time::Instant::now();
    let rec = fleetgeom::sim::simulate(&t, &params, &cfg)?;
    fleetgeom::data::write_recording(&a.out, &rec)?;
    println!(
        "wrote {} ({} samples at {} Hz, {:.0} m in {:.1} s of compute)",
        a.out.display(),
        rec.len(),
        a.rate,
        cfg.length_m,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn cmd_modes(vehicle: &str, speed: f64) -> Result<()> {
    check_range("--speed", speed, 0.0, 150.0, " m/s")?;
    let p = fleetgeom::vehicle::preset(vehicle)?;
    let modes = fleetgeom::vehicle::modes(&p, speed)?;
    println!("{vehicle} at {speed} m/s: linearised modes");
    println!("{:<32} {:>9} {:>9}", "mode", "freq Hz", "damping");
    for m in &modes {
        println!("{:<32} {:>9.3} {:>9.3}", m.name, m.freq_hz, m.damping_ratio);
    }
    match fleetgeom::vehicle::critical_speed(&p) {
        Some(v) => println!("hunting critical speed {:.1} m/s ({:.0} km/h)", v, v * 3.6),
        None => println!(
            "no hunting below {:.0} m/s ({:.0} km/h)",
            fleetgeom::vehicle::CRITICAL_SPEED_SEARCH_MPS,
            fleetgeom::vehicle::CRITICAL_SPEED_SEARCH_MPS * 3.6
        ),
    }
    Ok(())
}

fn cmd_bank_build(scenario: &Path, out: &Path, device: &DeviceArg, quiet: bool) -> Result<()> {
    Inputs::new([scenario]).check_folder_replace(out, FolderKind::Bank)?;
    let backend = device.open()?;
    let pb = fleetgeom::batch::progress(0, "calibrating", quiet);
    let started = std::time::Instant::now();
    let rep = fleetgeom::uncertainty::build::build_bank(scenario, out, backend.as_ref(), &|run| {
        pb.inc(1);
        pb.set_message(run.to_string());
    })?;
    pb.finish_and_clear();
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
            let d = |k: &str| v.deviation_mm.get(k).copied().unwrap_or(f64::NAN);
            println!(
                "  {:>10.1} {:>9.3} {:>9.3} {:>9.3}  {}",
                g,
                d("I_ll"),
                d("I_vl"),
                d("I_e"),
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

fn cmd_bank_refit(
    fleet: &Path,
    bank: &Path,
    out: &Path,
    opts: &fleetgeom::uncertainty::refit::RefitOptions,
    device: &DeviceArg,
) -> Result<()> {
    let (holdout, dry_run) = (opts.holdout, opts.dry_run);
    check_range("--holdout", holdout, 0.0, 0.9, " (a share of the runs)")?;
    if !dry_run {
        Inputs::new([fleet, bank]).check_folder_replace(out, FolderKind::Bank)?;
    }
    let backend = device.open()?;
    let rep = fleetgeom::uncertainty::refit::refit(fleet, bank, out, opts, backend.as_ref())?;
    print!("{}", rep.table());
    if dry_run {
        println!("dry run: nothing written");
    } else {
        println!("wrote {}", out.display());
    }
    Ok(())
}

fn cmd_demo(out: &Path, device: &DeviceArg, quiet: bool) -> Result<()> {
    let backend = device.open()?;
    let started = std::time::Instant::now();
    let pb = fleetgeom::batch::spinner("demo", quiet);
    let rep =
        fleetgeom::nightly::demo::run_demo(out, backend.as_ref(), true, &|what| pb.set_message(what.to_string()))?;
    pb.finish_and_clear();
    for n in &rep.nights {
        println!(
            "night {}: {} runs used, {} files not used, {} defects -> {}",
            n.date,
            n.runs_used,
            n.runs_failed,
            n.defects,
            n.folder.display()
        );
    }
    println!("planted defects on the last night:");
    for p in &rep.planted {
        match &p.found {
            Some((x, mm, class)) => println!(
                "  {:<6} {:<13} at {:>7.1} m: found at {:>7.1} m, peak {:>6.1} mm, {}",
                p.line, p.kind, p.chainage_m, x, mm, class
            ),
            None => println!("  {:<6} {:<13} at {:>7.1} m: NOT FOUND", p.line, p.kind, p.chainage_m),
        }
    }
    println!("reported defects not near a planted one: {}", rep.false_defects);
    println!("D1 RMS error against the truth, mm (I_ll, I_vl, I_e):");
    for e in &rep.errors {
        println!(
            "  {:<6} single pass {:.2} {:.2} {:.2}   fused ({} passes) {:.2} {:.2} {:.2}",
            e.line, e.single_pass[0], e.single_pass[1], e.single_pass[2], e.passes, e.fused[0], e.fused[1], e.fused[2]
        );
    }
    println!("report: {}", rep.report.display());
    println!(
        "done in {:.0} s on {}",
        started.elapsed().as_secs_f64(),
        backend.describe()
    );
    Ok(())
}
