//! `fleetgeom demo`: the whole nightly job on the built-in sample.

use super::progress::Bars;
use super::{DeviceArg, Globals};
use anyhow::Result;
use clap::Args;
use fleetgeom::batch::Progress;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct DemoArgs {
    /// Where the fleet, bank and nights go (reused when already there).
    #[arg(long, default_value = "fleetgeom-demo")]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArg,
}

pub fn run(a: DemoArgs, g: &Globals) -> Result<()> {
    let (out, device): (&Path, &DeviceArg) = (&a.out, &a.device);
    let backend = device.open()?;
    let started = std::time::Instant::now();
    let bars = Bars::new(g.quiet);
    bars.start("demo", None);
    let rep = fleetgeom::nightly::demo::run_demo(out, backend.as_ref(), &bars)?;
    bars.finish();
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
            e.line,
            e.single_pass.lat_left,
            e.single_pass.vert_left,
            e.single_pass.level,
            e.passes,
            e.fused.lat_left,
            e.fused.vert_left,
            e.fused.level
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
