//! `fleetgeom bench`: our kernels against the peers and CPU against GPU.

use super::check_range;
use anyhow::Result;
use clap::Args;
use fleetgeom::compute::{self, Backend, DeviceRequest};
use fleetgeom::data::outputs::Inputs;
use std::path::PathBuf;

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
    /// The bank for the nightly-job and refit throughput cases.
    #[arg(long, requires = "fleet")]
    bank: Option<PathBuf>,
    /// Results as JSON.
    #[arg(long)]
    json: PathBuf,
}

pub fn run(a: BenchArgs) -> Result<()> {
    use super::peers::{backend_cases, filter_vs_scipy, fit_vs_numpy, model_vs_scipy};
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
        cases.extend(super::peers::fleet_cases(fleet, bank, &backends));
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
