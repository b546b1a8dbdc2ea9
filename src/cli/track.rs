//! `fleetgeom track synth`: track irregularity files from a published spectrum.

use super::{check_range, usage};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use fleetgeom::data::outputs::Inputs;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum TrackCommand {
    /// Synthesize the four rail channels from a published spectrum (seeded, reproducible).
    Synth(SynthArgs),
}

#[derive(Args)]
pub struct SynthArgs {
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

pub fn run(c: TrackCommand) -> Result<()> {
    match c {
        TrackCommand::Synth(a) => synth(a),
    }
}

fn synth(a: SynthArgs) -> Result<()> {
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
        let file = fleetgeom::track::DefectFile::load(p)?;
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
