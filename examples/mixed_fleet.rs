//! Fusion across a mixed fleet (issue 20), measured: the D1 RMS error
//! against the truth of one pass, of ten fused passes of one vehicle type,
//! and of ten fused passes of three types, per channel.
//!
//! `cargo run --release --example mixed_fleet [-- WORKDIR]` (default
//! `target/mixed-fleet`) simulates `datasets/scenarios/mixed.toml` (one
//! line, ten cars each of e2, crh380a and manchester1, one pass each),
//! builds each type's bank from `mixed-bank-<type>.toml`, and runs the
//! nightly job with the three banks on subsets of the passes, each subset a
//! fleet folder of hard links. The mixed subsets run twice: with the banks
//! as built (per-band weights) and with copies whose `band_accuracy` is
//! taken out (per-pass weights, the fusion of one-type lines). A second run
//! reuses the fleet and the banks. Results: docs/mixed-fleet.md.

use fleetgeom::batch::NoProgress;
use fleetgeom::compute::{open, DeviceRequest};
use fleetgeom::nightly::demo::d1_errors;
use fleetgeom::nightly::select::PerFused;
use fleetgeom::nightly::{run_nightly_banks, NightlyConfig, NightlyParams};
use fleetgeom::sim::scenario::{generate, Scenario};
use fleetgeom::uncertainty::bank::Bank;
use std::path::{Path, PathBuf};

const TYPES: [(&str, &str); 3] = [("e2", "E2"), ("crh380a", "CRH"), ("manchester1", "M1")];
const LINE: &str = "west";
const NIGHT: &str = "2026-12-01";

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn main() -> Result<()> {
    let work = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "target/mixed-fleet".into()));
    let scenarios = Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenarios");
    let backend = open(DeviceRequest::Cpu)?;
    claim_work_folder(&work)?;
    let fleet = work.join("fleet");
    if !fleet.join("_complete").exists() {
        eprintln!("simulating {}", scenarios.join("mixed.toml").display());
        if fleet.exists() {
            std::fs::remove_dir_all(&fleet)?;
        }
        generate(&Scenario::load(&scenarios.join("mixed.toml"))?, &fleet, &NoProgress)?;
        std::fs::write(fleet.join("_complete"), "mixed fleet complete\n")?;
    }
    let mut banks = Vec::new();
    let mut plain = Vec::new();
    for (t, _) in TYPES {
        let bank = work.join(format!("bank-{t}"));
        if !bank.join("bank.json").exists() {
            eprintln!("building the {t} bank");
            let sc = scenarios.join(format!("mixed-bank-{t}.toml"));
            fleetgeom::banks::build::build_bank(&sc, &bank, backend.as_ref(), &NoProgress)?;
        }
        plain.push(without_band_accuracy(&bank, &work.join(format!("plain-{t}")))?);
        banks.push(bank);
    }
    let truth = fleetgeom::data::read_track(&fleet.join("_tracks").join(format!("{LINE}_{NIGHT}.parquet")))?;
    let passes = list_passes(&fleet)?;
    let of = |prefix: &str, n: usize| -> Vec<PathBuf> {
        passes
            .iter()
            .filter(|(v, _)| v.starts_with(&format!("{prefix}-")))
            .take(n)
            .map(|(_, p)| p.clone())
            .collect()
    };
    let night = |name: &str, files: &[PathBuf], banks: &[PathBuf]| -> Result<PerFused<f64>> {
        let sub = work.join("subsets").join(name);
        link_fleet(&fleet, files, &sub.join("fleet"))?;
        let out = sub.join("nights");
        if out.exists() {
            std::fs::remove_dir_all(&out)?;
        }
        let cfg = NightlyConfig {
            network: None,
            fleet: sub.join("fleet"),
            bank: banks[0].clone(),
            out: out.clone(),
            filter: Default::default(),
            limits: None,
            params: NightlyParams::default(),
        };
        let briefs = run_nightly_banks(&cfg, &banks[1..], backend.as_ref(), &NoProgress)?;
        let used: usize = briefs.iter().map(|b| b.runs_used).sum();
        if used != files.len() {
            return Err(format!("{name}: {used} of {} runs used", files.len()).into());
        }
        let est = out.join(NIGHT).join("estimates").join(format!("{LINE}.parquet"));
        d1_errors(&est, &truth)
            .0
            .ok_or_else(|| format!("{name}: no profile to judge").into())
    };
    let row = |what: &str, e: &PerFused<f64>| {
        println!("{what:<44} {:>6.3} {:>6.3} {:>6.3}", e.lat_left, e.vert_left, e.level);
    };
    println!("D1 RMS error against the truth, mm, line {LINE}, {NIGHT}");
    println!("{:<44} {:>6} {:>6} {:>6}", "", "I_ll", "I_vl", "I_e");
    // every pass alone: the best per channel is the baseline
    let mut best = PerFused {
        lat_left: f64::INFINITY,
        vert_left: f64::INFINITY,
        level: f64::INFINITY,
    };
    for (t, prefix) in TYPES {
        let mut singles = Vec::new();
        for f in of(prefix, 10) {
            let name = format!(
                "single-{}",
                f.parent().and_then(Path::file_name).unwrap().to_string_lossy()
            );
            singles.push(night(&name, &[f], &banks)?);
        }
        let mut type_best = singles[0];
        for s in &singles {
            type_best = type_best.zip(*s).map(|(a, b)| a.min(b));
        }
        let mean = |pick: fn(&PerFused<f64>) -> f64| singles.iter().map(pick).sum::<f64>() / singles.len() as f64;
        row(&format!("one {t} pass, best of 10"), &type_best);
        row(
            &format!("one {t} pass, mean of 10"),
            &PerFused {
                lat_left: mean(|e| e.lat_left),
                vert_left: mean(|e| e.vert_left),
                level: mean(|e| e.level),
            },
        );
        best = best.zip(type_best).map(|(a, b)| a.min(b));
    }
    row("best single pass (any type, per channel)", &best);
    for (t, prefix) in TYPES {
        row(
            &format!("10 {t} passes fused"),
            &night(&format!("ten-{t}"), &of(prefix, 10), &banks)?,
        );
    }
    // ten passes of three types: 4 + 3 + 3
    let mut mixed10 = of("E2", 4);
    mixed10.extend(of("CRH", 3));
    mixed10.extend(of("M1", 3));
    let mixed30: Vec<PathBuf> = passes.iter().map(|(_, p)| p.clone()).collect();
    let m10 = night("mixed10", &mixed10, &banks)?;
    row(
        "10 mixed passes (4+3+3), per-pass weights",
        &night("mixed10-plain", &mixed10, &plain)?,
    );
    row("10 mixed passes (4+3+3), per-band weights", &m10);
    row(
        "30 mixed passes (10+10+10), per-pass weights",
        &night("mixed30-plain", &mixed30, &plain)?,
    );
    row(
        "30 mixed passes (10+10+10), per-band weights",
        &night("mixed30", &mixed30, &banks)?,
    );
    // The lateral channel is the left rail's: half the gauge variation is in
    // it, and a car body, riding on the track's centre line, does not see it.
    let half_gauge: Vec<f64> = truth
        .lat_left
        .iter()
        .zip(&truth.lat_right)
        .map(|(l, r)| 0.5 * (l - r))
        .collect();
    let d1 = fleetgeom::track::en_band(&half_gauge, truth.dx, fleetgeom::track::Band::D1);
    let inner = &d1[d1.len() / 10..d1.len() - d1.len() / 10];
    let rms = (inner.iter().map(|v| v * v).sum::<f64>() / inner.len() as f64).sqrt();
    println!("{:<44} {rms:>6.3}", "D1 RMS of half the gauge variation");
    let gain = best.zip(m10).map(|(b, m)| b / m);
    row("gain: best single / 10 mixed per-band", &gain);
    let met = gain.iter().all(|(_, g)| *g >= 1.5);
    println!(
        "goal (10 mixed passes 1.5x below the best single pass on every channel): {}",
        if met { "met" } else { "missed" }
    );
    Ok(())
}

/// `(vehicle id, recording path)` of every pass of the line, by vehicle id.
fn list_passes(fleet: &Path) -> Result<Vec<(String, PathBuf)>> {
    let night = fleet.join(format!("line={LINE}")).join(format!("date={NIGHT}"));
    let mut out = Vec::new();
    for v in std::fs::read_dir(&night)? {
        let v = v?.path();
        let Some(id) = v
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_prefix("vehicle="))
        else {
            continue;
        };
        for f in std::fs::read_dir(&v)? {
            let f = f?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                out.push((id.to_string(), f));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Marks `work` as this example's own folder, or refuses it: the example
/// removes and remakes folders inside it, so a folder that is not empty and
/// was not made by it (no marker file) is left untouched.
fn claim_work_folder(work: &Path) -> Result<()> {
    let marker = work.join("_mixed_fleet_work");
    let empty = std::fs::read_dir(work).map_or(true, |mut d| d.next().is_none());
    if work.exists() && !empty && !marker.is_file() {
        return Err(format!(
            "{}: not empty and not a folder this example made (no {}); give a new or empty folder",
            work.display(),
            marker.display()
        )
        .into());
    }
    std::fs::create_dir_all(work)?;
    std::fs::write(
        &marker,
        "made by examples/mixed_fleet.rs, which removes and remakes folders inside it\n",
    )?;
    Ok(())
}

/// A fleet folder at `to` holding hard links to `files` (recordings of
/// `fleet`, at the same relative paths), made anew.
fn link_fleet(fleet: &Path, files: &[PathBuf], to: &Path) -> Result<()> {
    if to.exists() {
        std::fs::remove_dir_all(to)?;
    }
    for f in files {
        let dest = to.join(f.strip_prefix(fleet)?);
        std::fs::create_dir_all(dest.parent().ok_or("no parent")?)?;
        std::fs::hard_link(f, &dest)?;
    }
    Ok(())
}

/// A copy of the bank at `bank` in `to` whose cells have no band accuracy,
/// as a bank built before it was measured: the nightly job then fuses a
/// mixed line with per-pass weights.
fn without_band_accuracy(bank: &Path, to: &Path) -> Result<PathBuf> {
    if to.exists() {
        std::fs::remove_dir_all(to)?;
    }
    std::fs::create_dir_all(to)?;
    let mut b = Bank::from_json_str(&std::fs::read_to_string(bank.join("bank.json"))?)?;
    for c in &mut b.cells {
        c.band_accuracy = None;
        std::fs::copy(bank.join(&c.model), to.join(&c.model))?;
    }
    std::fs::write(to.join("bank.json"), serde_json::to_string_pretty(&b)?)?;
    Ok(to.to_path_buf())
}
