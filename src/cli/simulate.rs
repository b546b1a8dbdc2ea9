//! `fleetgeom simulate`: one run over a track file, or a scenario into a Fleet dataset.

use super::progress::Bars;
use super::{check_range, usage, Globals};
use anyhow::Result;
use clap::Args;
use fleetgeom::data::outputs::{canonical_target, FolderKind, Inputs};
use std::path::PathBuf;

#[derive(Args)]
pub struct SimulateArgs {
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
    /// Named sensor layout: thesis (default), both-bogies, bogie-frame
    /// (on the leading bogie frame), axle-box (on the leading axle boxes);
    /// the last two also carry the thesis's car-body sensors.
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
    /// With --scenario: also write every run as a car's logger would (run.json, imu, gnss and odometer tables, one folder per run: drifting clock, jitter, mounting errors, GNSS noise, a tunnel) and the network they run on (network.geojson), the input of `fleetgeom ingest`.
    #[arg(long, requires = "scenario")]
    raw: Option<PathBuf>,
}

pub fn run(a: SimulateArgs, g: &Globals) -> Result<()> {
    use fleetgeom::sim::scenario::{generate, Scenario};
    if let Some(path) = &a.scenario {
        Inputs::new([path.as_path()]).check_folder(&a.out, FolderKind::Fleet)?;
        if let Some(raw) = &a.raw {
            Inputs::new([path.as_path()]).check_folder(raw, FolderKind::Raw)?;
            let (r, o) = (canonical_target(raw), canonical_target(&a.out));
            if r.starts_with(&o) || o.starts_with(&r) {
                usage!(
                    "--raw {} and --out {}: give two separate folders",
                    raw.display(),
                    a.out.display()
                );
            }
        }
        let s = Scenario::load(path)?;
        let started = std::time::Instant::now();
        let gen = generate(&s, &a.out, &Bars::new(g.quiet))?;
        println!(
            "scenario `{}`: {} recordings, {} tracks under {} in {:.1} s",
            s.name,
            gen.recordings.len(),
            gen.tracks.len(),
            a.out.display(),
            started.elapsed().as_secs_f64()
        );
        if let Some(raw) = &a.raw {
            let lines: Vec<(String, f64)> = s.lines.iter().map(|l| (l.id.clone(), l.length_m)).collect();
            let runs = fleetgeom::sim::raw::raw_fleet(&lines, &gen.recordings, raw, a.seed)?;
            println!(
                "raw form: {} runs and their network under {}",
                runs.len(),
                raw.display()
            );
        }
        return Ok(());
    }
    let (Some(track), Some(vehicle)) = (&a.track, &a.vehicle) else {
        usage!("simulate: give --scenario FILE, or --track FILE with --vehicle PRESET");
    };
    Inputs::new([track.as_path()]).check_file(&a.out)?;
    if let Some(l) = a.layout.as_deref().filter(|l| !fleetgeom::vehicle::LAYOUTS.contains(l)) {
        usage!(
            "--layout {l}: unknown layout (known: {})",
            fleetgeom::vehicle::LAYOUTS.join(", ")
        );
    }
    let params = match fleetgeom::vehicle::preset(vehicle) {
        Ok(p) => p,
        Err(e) => usage!("--vehicle {vehicle}: {e}"),
    };
    check_range("--speed", a.speed, 0.5, 150.0, " m/s")?;
    check_range("--rate", a.rate, 1.0, 5000.0, " Hz")?;
    check_range("--noise-ug-rthz", a.noise_ug_rthz, 0.0, 1e5, " micro-g per root hertz")?;
    for (flag, v) in [("--start", a.start), ("--length", a.length), ("--mass-kg", a.mass_kg)] {
        if let Some(v) = v {
            check_range(flag, v, 0.0, 1e7, "")?;
        }
    }
    let mut t = fleetgeom::data::read_track(track)?;
    // A run that starts on rough track has no static state to start from;
    // fading the first 100 m in lets it start at rest, as scenarios do.
    fleetgeom::sim::scenario::fade_in(&mut t, 100.0);
    let start = a.start.unwrap_or(t.x0 + 30.0);
    let end = t.x(t.len().saturating_sub(1));
    let extra = match a.mass_kg {
        Some(m) if m < params.car_body.mass => usage!(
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
