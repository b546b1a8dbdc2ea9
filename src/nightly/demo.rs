//! `fleetgeom demo`: the main job on the built-in sample, end to end, from
//! where users start. It simulates the demo fleet (or reuses it), writes
//! its runs as the cars' loggers would and ingests them onto the network
//! (`ingest`), builds the bank (or reuses it), runs every night on the
//! ingested fleet, and checks the result against what the scenario
//! planted: each planted defect found at its chainage, false defects
//! counted, and the fused profile's error against the truth next to a
//! single pass's.
//!
//! Layer: workflows (nightly). It drives the other workflows end to end: may import the
//! simulator, the bank builder (`banks::build`), `ingest`, the data layer and
//! the nightly job; nothing above (the CLI calls it).

use super::select::PerFused;
use super::{run_nightly, NightBrief, NightlyConfig, NightlyError, NightlyParams};
use crate::banks::build::build_bank;
use crate::batch::{Nested, NoProgress, Progress};
use crate::compute::Backend;
use crate::data::outputs::{check_ours, lock_folder, FolderKind, OutputError};
use crate::data::resample::interp;
use crate::data::table::Table;
use crate::data::{read_track, FleetFilter, Truth};
use crate::sim::scenario::{generate, Scenario};
use crate::track::{en_band, Band, Defect as Planted};
use std::path::{Path, PathBuf};

/// The demo scenario, shipped in the repository.
pub fn demo_scenario() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenarios/demo.toml")
}

#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Scenario(#[from] crate::sim::scenario::ScenarioError),
    #[error(transparent)]
    Build(#[from] crate::banks::build::BuildError),
    #[error(transparent)]
    Nightly(#[from] NightlyError),
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
    #[error(transparent)]
    Network(#[from] crate::data::network::NetworkError),
    #[error(transparent)]
    Memory(#[from] crate::data::footprint::MemoryError),
    #[error("{path}: the demo's raw run could not be ingested: {reason}")]
    Ingest { path: PathBuf, reason: String },
}

/// One planted defect and what the last night reported near it.
#[derive(Debug, Clone)]
pub struct PlantedCheck {
    pub line: String,
    pub kind: String,
    pub chainage_m: f64,
    /// Reported peak chainage and value of the nearest matching defect.
    pub found: Option<(f64, f64, String)>,
}

/// D1 RMS error against the truth, per channel, mm.
#[derive(Debug, Clone)]
pub struct ErrorCheck {
    pub line: String,
    pub single_pass: PerFused<f64>,
    pub fused: PerFused<f64>,
    pub passes: usize,
}

#[derive(Debug, Clone)]
pub struct DemoReport {
    pub nights: Vec<NightBrief>,
    pub planted: Vec<PlantedCheck>,
    /// Reported defects farther than 15 m from every planted one.
    pub false_defects: usize,
    pub errors: Vec<ErrorCheck>,
    pub report: PathBuf,
}

/// Format of the demo folder's `demo.json` marker.
pub const DEMO_FORMAT: &str = "fleetgeom-demo/1";

/// Runs the demo into `out` (fleet, bank and nights beneath it). `out` must
/// be new, empty or the demo's (`data::outputs::check_ours`, which also
/// knows a demo folder made before the `demo.json` marker); it is locked
/// for the run and marked with `demo.json`.
pub fn run_demo(out: &Path, backend: &dyn Backend, progress: &dyn Progress) -> Result<DemoReport, DemoError> {
    let sc_path = demo_scenario();
    let scenario = Scenario::load(&sc_path)?;
    check_ours(out, FolderKind::Demo)?;
    let _lock = lock_folder(out)?;
    let mut text = serde_json::to_string_pretty(&serde_json::json!({"format": DEMO_FORMAT, "scenario": scenario.name}))
        .unwrap_or_default();
    text.push('\n');
    crate::data::table::write_bytes_atomic(&out.join(FolderKind::Demo.marker()), text.as_bytes())?;
    let fleet = out.join("fleet");
    let marker = fleet.join("_complete");
    if !marker.exists() {
        progress.note("simulating the demo fleet");
        // an interrupted simulation's leftovers go, but only from a fleet of ours
        check_ours(&fleet, FolderKind::Fleet)?;
        if fleet.exists() {
            std::fs::remove_dir_all(&fleet).map_err(|source| DemoError::Io {
                path: fleet.clone(),
                source,
            })?;
        }
        generate(&scenario, &fleet, &Nested(progress))?;
        crate::data::table::write_bytes_atomic(&marker, b"demo fleet complete\n")?;
    }
    let ingested = out.join("ingested");
    if !ingested.join("_complete").exists() {
        progress.note("writing the runs as loggers would and ingesting them");
        ingest_demo(&scenario, &fleet, &out.join("raw"), &ingested, progress)?;
    }
    let bank = out.join("bank");
    if !bank.join("bank.json").exists() {
        progress.note("building the model bank");
        build_bank(&sc_path, &bank, backend, &Nested(progress))?;
    }
    progress.note("running the nights");
    // the nights' own bars (one per chunk of files) would hide the demo's line
    let nights_dir = out.join("nights");
    let cfg = |fleet_filter: FleetFilter, dir: PathBuf| NightlyConfig {
        network: None,
        fleet: ingested.clone(),
        bank: bank.clone(),
        out: dir,
        filter: fleet_filter,
        limits: None,
        params: NightlyParams::default(),
    };
    let nights = run_nightly(&cfg(FleetFilter::default(), nights_dir.clone()), backend, &NoProgress)?;
    let last = scenario.nights().last().cloned().unwrap_or_default();
    // One car alone on the last night: the single-pass baseline.
    let single_dir = out.join("single-pass");
    let first_vehicle = scenario.vehicles[0].id.clone();
    run_nightly(
        &cfg(
            FleetFilter {
                line: None,
                date: Some(last.clone()),
                vehicle: Some(first_vehicle),
            },
            single_dir.clone(),
        ),
        backend,
        &NoProgress,
    )?;
    let night = nights_dir.join(&last);
    let reported = read_defects(&night.join("defects.csv"));
    let mut planted = Vec::new();
    for line in &scenario.lines {
        for d in &line.defects {
            let (kind, x, len) = match d {
                Planted::Dip {
                    chainage_m, length_m, ..
                } => ("dip", *chainage_m, *length_m),
                Planted::LateralKink {
                    chainage_m, length_m, ..
                } => ("lateral kink", *chainage_m, *length_m),
                Planted::Twist {
                    chainage_m, length_m, ..
                } => ("twist", *chainage_m, *length_m),
            };
            let near = reported
                .iter()
                .filter(|r| r.0 == line.id && (r.1 - x).abs() <= len / 2.0 + 5.0)
                .max_by(|a, b| a.2.abs().total_cmp(&b.2.abs()))
                .map(|r| (r.1, r.2, r.3.clone()));
            planted.push(PlantedCheck {
                line: line.id.clone(),
                kind: kind.into(),
                chainage_m: x,
                found: near,
            });
        }
    }
    let false_defects = reported
        .iter()
        .filter(|r| {
            !scenario
                .lines
                .iter()
                .filter(|l| l.id == r.0)
                .flat_map(|l| l.defects.iter())
                .any(|d| (d.chainage_m() - r.1).abs() <= 15.0 + d.length_m() / 2.0)
        })
        .count();
    let mut errors = Vec::new();
    for line in &scenario.lines {
        let truth = read_track(&fleet.join("_tracks").join(format!("{}_{last}.parquet", line.id)))?;
        let (fused, passes) = d1_errors(&night.join("estimates").join(format!("{}.parquet", line.id)), &truth);
        let (single, _) = d1_errors(
            &single_dir
                .join(&last)
                .join("estimates")
                .join(format!("{}.parquet", line.id)),
            &truth,
        );
        if let (Some(f), Some(s)) = (fused, single) {
            errors.push(ErrorCheck {
                line: line.id.clone(),
                single_pass: s,
                fused: f,
                passes,
            });
        }
    }
    Ok(DemoReport {
        nights,
        planted,
        false_defects,
        errors,
        report: night.join("report.html"),
    })
}

/// The demo fleet's runs in the raw form a logger writes (`raw`, with the
/// network) and ingested from it (`ingested`): the nights run on what
/// `ingest` made, as a railway's would. Leftovers of an interrupted demo
/// go first, but only from folders of ours.
fn ingest_demo(
    scenario: &Scenario,
    fleet: &Path,
    raw: &Path,
    ingested: &Path,
    progress: &dyn Progress,
) -> Result<(), DemoError> {
    use crate::ingest::{ingest_all, IngestParams};
    for (dir, kind) in [(raw, FolderKind::Raw), (ingested, FolderKind::Fleet)] {
        check_ours(dir, kind)?;
        if dir.exists() {
            std::fs::remove_dir_all(dir).map_err(|source| DemoError::Io {
                path: dir.to_path_buf(),
                source,
            })?;
        }
    }
    let lines: Vec<(String, f64)> = scenario.lines.iter().map(|l| (l.id.clone(), l.length_m)).collect();
    let recordings: Vec<PathBuf> = crate::data::scan_fleet(fleet, &FleetFilter::default())?
        .entries
        .into_iter()
        .map(|e| e.path)
        .collect();
    crate::sim::raw::raw_fleet(&lines, &recordings, raw, 1)?;
    let network = crate::data::network::read_network(&raw.join(crate::sim::raw::NETWORK_FILE))?;
    let summary = ingest_all(&network, raw, ingested, &IngestParams::default(), &Nested(progress))?;
    if let Some(f) = summary.failed.first() {
        return Err(DemoError::Ingest {
            path: f.path.clone(),
            reason: f.reason.clone(),
        });
    }
    crate::data::table::write_bytes_atomic(&ingested.join("_complete"), b"demo fleet ingested\n")?;
    Ok(())
}

/// (line, peak_m, peak_mm, limit class) rows of a defects.csv.
fn read_defects(path: &Path) -> Vec<(String, f64, f64, String)> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name);
    let (Some(l), Some(x), Some(p), Some(c)) = (col("line"), col("peak_m"), col("peak_mm"), col("limit_class")) else {
        return Vec::new();
    };
    lines
        .filter_map(|row| {
            let f: Vec<&str> = row.split(',').collect();
            Some((
                f.get(l)?.to_string(),
                f.get(x)?.parse().ok()?,
                f.get(p)?.parse().ok()?,
                f.get(c)?.to_string(),
            ))
        })
        .collect()
}

/// D1 RMS error of a fused profile against the truth track, per fused
/// output, and the most passes at any point.
pub fn d1_errors(path: &Path, track: &crate::data::Track) -> (Option<PerFused<f64>>, usize) {
    let Ok(mut t) = Table::read(path, Some(&["x", "I_ll", "I_vl", "I_e", "passes"]), &[]) else {
        return (None, 0);
    };
    let Ok(x) = t.take("x") else {
        return (None, 0);
    };
    let Ok(est) = PerFused::try_from_fn(|o| t.take(o.symbol())) else {
        return (None, 0);
    };
    let passes = t
        .take("passes")
        .map(|p| p.iter().fold(0.0f64, |m, v| m.max(*v)) as usize)
        .unwrap_or(0);
    let tx: Vec<f64> = (0..track.len()).map(|i| track.x(i)).collect();
    let truth = Truth {
        lat_left: track.lat_left.clone(),
        lat_right: track.lat_right.clone(),
        vert_left: track.vert_left.clone(),
        vert_right: track.vert_right.clone(),
    };
    let errors = est
        .zip(PerFused::from_fn(|o| o.truth(&truth)))
        .map(|(est, tr)| d1_error(&x, &est, &tx, &tr));
    (errors.transpose(), passes)
}

/// D1 RMS error of one estimated channel at chainages `x` against the
/// truth `tr` at `tx`; `None` where the profile is too short to judge.
fn d1_error(x: &[f64], est: &[f64], tx: &[f64], tr: &[f64]) -> Option<f64> {
    // Compare where the fused profile exists, away from its ends.
    let on: Vec<(f64, f64)> = x
        .iter()
        .zip(est.iter())
        .filter(|(_, v)| v.is_finite())
        .map(|(xi, v)| (interp(tx, tr, *xi), *v))
        .collect();
    if on.len() < 400 {
        return None;
    }
    let a: Vec<f64> = on.iter().map(|p| p.0).collect();
    let b: Vec<f64> = on.iter().map(|p| p.1).collect();
    let (a1, b1) = (en_band(&a, 0.25, Band::D1), en_band(&b, 0.25, Band::D1));
    Some(windowed_rms(&a1, &b1))
}

/// RMS difference after aligning each 500 m window by its best shift within
/// +/-10 m: the estimate's shape is judged here, its georeferencing (the
/// fleet's mean odometry) separately, by the positioning corrections.
fn windowed_rms(truth: &[f64], est: &[f64]) -> f64 {
    const WIN: usize = 2000;
    const MAX_SHIFT: i64 = 40;
    let n = truth.len().min(est.len()) as i64;
    let (mut sum, mut count) = (0.0, 0usize);
    let mut w0 = 200i64;
    while w0 + (WIN as i64) + 200 <= n {
        let best = (-MAX_SHIFT..=MAX_SHIFT)
            .map(|s| {
                let e: f64 = (w0..w0 + WIN as i64)
                    .map(|i| (truth[(i + s) as usize] - est[i as usize]).powi(2))
                    .sum();
                (e, s)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|p| p.0)
            .unwrap_or(0.0);
        sum += best;
        count += WIN;
        w0 += WIN as i64;
    }
    if count == 0 {
        f64::NAN
    } else {
        (sum / count as f64).sqrt()
    }
}
