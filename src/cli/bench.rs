//! `fleetgeom bench`: our kernels against the peers and CPU against GPU.

use super::check_range;
use anyhow::Result;
use clap::Args;
use fleetgeom::compute::{self, Backend, DeviceRequest};
use fleetgeom::data::outputs::Inputs;
use fleetgeom::sim::scenario::{ensure_fleet, run_km, Scenario};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchDevice {
    Cpu,
    Gpu,
    Both,
}

#[derive(Args)]
pub struct BenchArgs {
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
    /// The scale night (issue #18): simulates datasets/scenarios/scale.toml
    /// (about 1,000 km) into this folder unless it already holds that fleet,
    /// then times the nightly job on it with --bank (wall, CPU, peak memory).
    #[arg(long, requires = "bank")]
    scale_fleet: Option<PathBuf>,
    /// The nightly job on --fleet through a cluster against the same job here: `local` starts one in this
    /// process (one executor running two tasks at once, then two running one each), or give the
    /// df://HOST:PORT of a running cluster. Reports km/s and the cluster's overhead per run.
    #[cfg(feature = "cluster")]
    #[arg(long, requires = "fleet", value_name = "df://HOST:PORT|local")]
    cluster: Option<String>,
    /// A folder of raw runs with their network.geojson (as `simulate --raw` writes them): times
    /// `ingest` of it (median of --reps: km/s and seconds per stage) beside the nightly job on what
    /// it ingested (with --bank).
    #[arg(long, value_name = "DIR")]
    raw: Option<PathBuf>,
    /// The bank for the nightly-job and refit throughput cases.
    #[arg(long)]
    bank: Option<PathBuf>,
    /// Results as JSON.
    #[arg(long)]
    json: PathBuf,
}

pub fn run(a: BenchArgs) -> Result<()> {
    use super::peers::{backend_cases, filter_vs_scipy, fit_vs_numpy, model_vs_scipy};
    if a.bank.is_some() && a.fleet.is_none() && a.scale_fleet.is_none() && a.raw.is_none() {
        super::usage!("--bank needs --fleet, --scale-fleet or --raw");
    }
    // the scale fleet is read too: the results may not go into it
    let inputs = Inputs::new(
        a.fleet
            .iter()
            .chain(&a.bank)
            .chain(&a.scale_fleet)
            .chain(&a.raw)
            .map(PathBuf::as_path),
    );
    inputs.check_file(&a.json)?;
    check_range("--samples", a.samples as f64, 1000.0, 1e8, "")?;
    check_range("--max-samples", a.max_samples as f64, 1000.0, 1e8, "")?;
    check_range("--reps", a.reps as f64, 1.0, 1000.0, "")?;
    #[cfg(feature = "cluster")]
    if let Some(c) = a.cluster.as_deref().filter(|c| *c != "local") {
        if let Err(why) = fleetgeom::engine::cluster::parse_url(c) {
            super::usage!("--{why} (or `local`)");
        }
    }
    if let (Some(fleet), Some(bank)) = (&a.fleet, &a.bank) {
        check_fleet_and_bank(fleet, bank)?;
    }
    // Before the other cases: a folder it may not use is refused at once.
    let scale = match (&a.scale_fleet, &a.bank) {
        (Some(dir), Some(bank)) => Some(scale_night(dir, bank, a.reps)?),
        _ => None,
    };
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
        cases.extend(super::peers::fleet_cases(fleet, bank, &backends));
    }
    if let Some(sc) = &scale {
        cases.extend(sc.cases());
    }
    if let Some(raw) = &a.raw {
        eprintln!("ingest of {} ...", raw.display());
        cases.extend(ingest_cases(raw, a.bank.as_deref(), a.reps)?);
    }
    #[cfg(feature = "cluster")]
    if let (Some(url), Some(fleet), Some(bank)) = (&a.cluster, &a.fleet, &a.bank) {
        cases.extend(super::bench_cluster::cluster_cases(url, fleet, bank, a.reps)?);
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
        "scale_night": scale,
    });
    fleetgeom::data::table::write_bytes_atomic(&a.json, serde_json::to_string_pretty(&out)?.as_bytes())?;
    println!("wrote {}", a.json.display());
    Ok(())
}

/// Refuses a `--fleet` that is not a Fleet dataset with recordings, or a
/// `--bank` that does not load, before any case runs: a benchmark that
/// left out its fleet rows would otherwise exit 0 as if it had run them.
fn check_fleet_and_bank(fleet: &Path, bank: &Path) -> Result<()> {
    let scan = fleetgeom::data::scan_fleet(fleet, &fleetgeom::data::FleetFilter::default())?;
    if scan.entries.is_empty() {
        anyhow::bail!(
            "{}: holds no recordings at line=<id>/date=<YYYY-MM-DD>/vehicle=<id>/<run_id>.parquet",
            fleet.display()
        );
    }
    if bank.is_dir() {
        fleetgeom::banks::refit::load_bank(bank)?;
    } else {
        fleetgeom::ident::Model::load(bank)?;
    }
    Ok(())
}

/// The scale scenario of issue #18, the fleet `--scale-fleet` builds.
const SCALE_SCENARIO: &str = include_str!("../../datasets/scenarios/scale.toml");

/// The simulator's cost of building a fleet.
#[derive(Serialize)]
struct SimCost {
    wall_s: f64,
    cpu_s: f64,
    /// CPU seconds per 10 km of one car's run.
    s_per_10km_per_core: f64,
    /// CPU time over wall time and threads, 0..1.
    cpu_utilisation: f64,
}

/// One nightly job as a child process: its own wall, CPU and peak memory.
#[derive(Serialize, Clone, Copy)]
struct JobCost {
    wall_s: f64,
    cpu_s: f64,
    peak_rss_mb: f64,
}

/// The scale night's figures (medians over the repetitions).
#[derive(Serialize)]
struct ScaleNight {
    fleet: PathBuf,
    runs: usize,
    km: f64,
    threads: usize,
    /// `None` when the folder already held the fleet.
    simulator: Option<SimCost>,
    reps: usize,
    nightly_wall_s: f64,
    nightly_km_per_s: f64,
    nightly_cpu_s: f64,
    nightly_cpu_utilisation: f64,
    nightly_peak_rss_mb: f64,
    /// pyarrow reading the columns the job reads, one read after each job
    /// (median), s; `None` with the reason when python3 or pyarrow failed.
    pyarrow_read_s: Option<f64>,
    pyarrow_error: Option<String>,
}

/// The peer of the scale night: pyarrow reads every recording's columns
/// but the truth (`irr_*`, which the nightly job does not read either), one
/// file after another on one thread, with the page cache as warm as the
/// job found it.
const PYARROW_READ: &str = r#"
import sys, time, json, glob
import pyarrow, pyarrow.parquet as pq
files = sorted(glob.glob(sys.argv[1] + '/line=*/date=*/vehicle=*/*.parquet'))
s = time.perf_counter()
rows = 0
for f in files:
    cols = [c for c in pq.read_schema(f).names if not c.startswith('irr_')]
    rows += pq.read_table(f, columns=cols, use_threads=False).num_rows
t = time.perf_counter() - s
print(json.dumps({"pyarrow": pyarrow.__version__, "files": len(files), "rows": rows, "s": t}))
"#;

impl ScaleNight {
    fn cases(&self) -> Vec<super::peers::Case> {
        let size = format!("{} runs, {:.1} km, {} threads", self.runs, self.km, self.threads);
        let mut cases = Vec::new();
        if let Some(sim) = &self.simulator {
            cases.push(super::peers::Case {
                name: "simulator: scale fleet (scenario path)".into(),
                size: size.clone(),
                ours: format!(
                    "{:.2} s per 10 km per core, {:.0} CPU s, CPU {:.0} % of {}",
                    sim.s_per_10km_per_core,
                    sim.cpu_s,
                    100.0 * sim.cpu_utilisation * self.threads as f64,
                    100 * self.threads
                ),
                ours_median_s: sim.wall_s,
                peer: None,
                peer_median_s: None,
                speedup: None,
                note: String::new(),
            });
        }
        cases.push(super::peers::Case {
            name: "nightly job on the scale fleet (process)".into(),
            size,
            ours: format!(
                "{:.1} km/s, {:.1} CPU s, CPU {:.0} % of {}, peak RSS {:.0} MB",
                self.nightly_km_per_s,
                self.nightly_cpu_s,
                100.0 * self.nightly_cpu_utilisation * self.threads as f64,
                100 * self.threads,
                self.nightly_peak_rss_mb
            ),
            ours_median_s: self.nightly_wall_s,
            peer: Some(match (&self.pyarrow_read_s, &self.pyarrow_error) {
                (Some(_), _) => "pyarrow reading the columns the job reads (all but irr_*), one thread".into(),
                (None, e) => format!("pyarrow read not measured: {}", e.as_deref().unwrap_or("")),
            }),
            peer_median_s: self.pyarrow_read_s,
            speedup: self.pyarrow_read_s.map(|p| p / self.nightly_wall_s),
            note: format!(
                "median of {}; the fleet is {}; the job takes {} the time of reading its columns (goal: 10x or less)",
                self.reps,
                self.fleet.display(),
                self.pyarrow_read_s
                    .map_or("-".into(), |p| format!("{:.1}x", self.nightly_wall_s / p))
            ),
        });
        cases
    }
}

/// This process's CPU time so far (user and system), s.
fn own_cpu_s() -> f64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    cpu_of(&ru)
}

fn cpu_of(ru: &libc::rusage) -> f64 {
    let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    s(ru.ru_utime) + s(ru.ru_stime)
}

/// Runs `cmd` to its end and returns its own wall time, CPU time and peak
/// memory (waited for with `wait4`, so earlier children do not count).
fn measured(cmd: &mut Command) -> Result<JobCost> {
    let start = Instant::now();
    let child = cmd.spawn()?;
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: wait4 only writes the status and the struct it is given; the
    // child is ours and not waited for elsewhere.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let got = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
    let wall_s = start.elapsed().as_secs_f64();
    if got != pid {
        anyhow::bail!("waiting for the nightly job: {}", std::io::Error::last_os_error());
    }
    if !(libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0) {
        anyhow::bail!("the nightly job failed (status {status}): {cmd:?}");
    }
    Ok(JobCost {
        wall_s,
        cpu_s: cpu_of(&ru),
        // Linux gives ru_maxrss in KiB.
        peak_rss_mb: ru.ru_maxrss as f64 / 1024.0,
    })
}

/// Builds the scale fleet into `dir` when it does not hold it yet, then runs
/// the nightly job on it `reps` times as a child process of this binary.
fn scale_night(dir: &Path, bank: &Path, reps: usize) -> Result<ScaleNight> {
    // ensure_fleet keeps to a new, empty or finished fleet; not in the bank either
    Inputs::new([bank]).check_outside(dir)?;
    let scenario = Scenario::from_toml(SCALE_SCENARIO)?;
    let km = run_km(&scenario);
    let threads = rayon::current_num_threads();
    eprintln!("scale fleet in {} ...", dir.display());
    let (wall0, cpu0) = (Instant::now(), own_cpu_s());
    let built = ensure_fleet(&scenario, dir, &fleetgeom::batch::NoProgress)?;
    let simulator = built.map(|_| {
        let (wall_s, cpu_s) = (wall0.elapsed().as_secs_f64(), own_cpu_s() - cpu0);
        SimCost {
            wall_s,
            cpu_s,
            s_per_10km_per_core: cpu_s / (km / 10.0),
            cpu_utilisation: cpu_s / wall_s / threads as f64,
        }
    });
    let exe = std::env::current_exe()?;
    let mut jobs = Vec::new();
    let (mut reads, mut read_error) = (Vec::new(), None);
    for rep in 0..reps {
        eprintln!("nightly job on the scale fleet, {} of {reps} ...", rep + 1);
        // created here, so it is ours to remove: an existing folder of that
        // name is an error, never emptied
        let out = std::env::temp_dir().join(format!("fleetgeom-bench-scale-{}-{rep}", std::process::id()));
        std::fs::create_dir(&out).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
        let job = measured(
            Command::new(&exe)
                .arg("--quiet")
                .arg("nightly")
                .arg("--fleet")
                .arg(dir)
                .arg("--bank")
                .arg(bank)
                .arg("--out")
                .arg(&out),
        );
        std::fs::remove_dir_all(&out).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
        jobs.push(job?);
        // the peer right after, on the same warm files
        let read = super::peers::python_json(PYARROW_READ, &[dir.as_os_str().to_owned()]).and_then(|v| {
            v["s"]
                .as_f64()
                .ok_or_else(|| "no time in the pyarrow peer's output".to_string())
        });
        match read {
            Ok(s) => reads.push(s),
            Err(e) => read_error = Some(e),
        }
    }
    let median = |f: fn(&JobCost) -> f64| {
        let mut v: Vec<f64> = jobs.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let wall = median(|j| j.wall_s);
    let cpu = median(|j| j.cpu_s);
    Ok(ScaleNight {
        fleet: dir.to_path_buf(),
        runs: scenario.all_runs().len(),
        km,
        threads,
        simulator,
        reps,
        nightly_wall_s: wall,
        nightly_km_per_s: km / wall,
        nightly_cpu_s: cpu,
        nightly_cpu_utilisation: cpu / wall / threads as f64,
        nightly_peak_rss_mb: median(|j| j.peak_rss_mb),
        pyarrow_read_s: (read_error.is_none() && !reads.is_empty()).then(|| {
            reads.sort_by(f64::total_cmp);
            reads[reads.len() / 2]
        }),
        pyarrow_error: read_error,
    })
}

/// `ingest` of the raw runs in `raw` (median wall time of `reps`, into a
/// scratch fleet of ours that is removed), with the seconds each stage
/// took over all runs; with a bank, the nightly job on the ingested fleet
/// is the peer, so the ratio says whether a night is ingested faster than
/// it is assessed.
fn ingest_cases(raw: &Path, bank: Option<&Path>, reps: usize) -> Result<Vec<super::peers::Case>> {
    use super::peers::Case;
    use fleetgeom::batch::NoProgress;
    use fleetgeom::ingest::{ingest_all, IngestParams};
    use fleetgeom::nightly::{nightly_throughput, NightlyConfig, NightlyParams};
    let network = fleetgeom::data::network::read_network(&raw.join(fleetgeom::sim::raw::NETWORK_FILE))?;
    let scratch = std::env::temp_dir().join(format!(".fleetgeom-bench-ingest-{}", std::process::id()));
    let fleet = scratch.join("fleet");
    let mut walls = Vec::new();
    let mut last = None;
    for _ in 0..reps.max(1) {
        let _ = std::fs::remove_dir_all(&scratch);
        let t0 = std::time::Instant::now();
        let summary = ingest_all(&network, raw, &fleet, &IngestParams::default(), &NoProgress)?;
        walls.push(t0.elapsed().as_secs_f64());
        last = Some(summary);
    }
    walls.sort_by(f64::total_cmp);
    let wall = walls[walls.len() / 2];
    let summary = last.unwrap_or_default();
    if summary.runs.is_empty() {
        let _ = std::fs::remove_dir_all(&scratch);
        anyhow::bail!("{}: no raw run could be ingested", raw.display());
    }
    let km = summary.km();
    let st = summary.stage_s();
    let share = |v: f64| 100.0 * v / st.total().max(1e-12);
    let mut case = Case {
        name: "ingest (raw runs to recordings)".into(),
        size: format!("{} runs, {:.1} km", summary.runs.len(), km),
        ours: format!(
            "{:.0} km/s; stages (share of {:.2} s over the runs): read {:.0} %, clock {:.0} %, matching {:.0} %, smoothing {:.0} %, resample {:.0} %, mounting {:.0} %, write {:.0} %",
            km / wall,
            st.total(),
            share(st.read),
            share(st.clock),
            share(st.matching),
            share(st.smoothing),
            share(st.resample),
            share(st.mounting),
            share(st.write)
        ),
        ours_median_s: wall,
        peer: None,
        peer_median_s: None,
        speedup: None,
        note: format!("{} runs failed", summary.failed.len()),
    };
    if let Some(bank) = bank {
        let cfg = NightlyConfig {
            network: None,
            fleet: fleet.clone(),
            bank: bank.to_path_buf(),
            out: scratch.join("nights"),
            filter: fleetgeom::data::FleetFilter::default(),
            limits: None,
            params: NightlyParams::default(),
        };
        let mut nights = Vec::new();
        let mut runs = 0;
        for _ in 0..reps.max(1) {
            let _ = std::fs::remove_dir_all(&cfg.out);
            let t = nightly_throughput(&cfg, &compute::CpuBackend)?;
            nights.push(t.seconds);
            runs = t.runs;
        }
        nights.sort_by(f64::total_cmp);
        let night = nights[nights.len() / 2];
        case.peer = Some(format!(
            "the nightly job on the ingested fleet (CPU): {:.0} km/s over {runs} runs",
            km / night
        ));
        case.peer_median_s = Some(night);
        case.speedup = Some(night / wall);
    }
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(vec![case])
}
