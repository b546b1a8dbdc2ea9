//! `fleetgeom vehicle modes`: natural frequencies, damping and hunting speed of a preset.

use super::check_range;
use anyhow::Result;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum VehicleCommand {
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

pub fn run(c: VehicleCommand) -> Result<()> {
    match c {
        VehicleCommand::Modes { vehicle, speed } => modes(&vehicle, speed),
    }
}

fn modes(vehicle: &str, speed: f64) -> Result<()> {
    check_range("--speed", speed, 0.0, 150.0, " m/s")?;
    let p = match fleetgeom::vehicle::preset(vehicle) {
        Ok(p) => p,
        Err(e) => super::usage!("--vehicle {vehicle}: {e}"),
    };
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
