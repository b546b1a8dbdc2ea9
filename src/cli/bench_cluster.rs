//! `fleetgeom bench --cluster`: the nightly job through a cluster against
//! the same job run here, on the same fleet.

use super::peers::{median_time, recording_km, Case};
use anyhow::Result;
use fleetgeom::batch::NoProgress;
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{read_recording, scan_fleet, FleetFilter, Projection};
use fleetgeom::engine::cluster::{start_local, ClusterAddr};
use fleetgeom::engine::nightly::run_nightly_cluster;
use fleetgeom::engine::runtime;
use fleetgeom::nightly::{run_nightly, NightBrief, NightlyConfig, NightlyError, NightlyParams};
use std::path::Path;

/// The recordings of `fleet` that read, and their km (`recording_km`, as
/// the other throughput cases count them).
fn fleet_km(fleet: &Path) -> (usize, f64) {
    let Ok(scan) = scan_fleet(fleet, &FleetFilter::default()) else {
        return (0, 0.0);
    };
    scan.entries
        .iter()
        .filter_map(|e| read_recording(&e.path, Projection::NoTruth).ok())
        .fold((0, 0.0), |(n, km), r| (n + 1, km + recording_km(&r)))
}

/// Whether a night ran to its end (a night that graded nothing still did).
fn finished(r: Result<Vec<NightBrief>, NightlyError>) -> Result<()> {
    match r {
        Ok(_) | Err(NightlyError::NothingGraded { .. }) => Ok(()),
        Err(e) => Err(e.into()),
    }
}

/// `cluster` is `local` (a scheduler and first one executor running two
/// tasks at once, then two running one each, all in this process) or the
/// `df://` address of a running cluster, measured as it is.
pub fn cluster_cases(cluster: &str, fleet: &Path, bank: &Path, reps: usize) -> Result<Vec<Case>> {
    let scratch = std::env::temp_dir().join(format!("fleetgeom-bench-cluster-{}", std::process::id()));
    let cfg = |name: &str| NightlyConfig {
        network: None,
        fleet: fleet.to_path_buf(),
        bank: bank.to_path_buf(),
        out: scratch.join(name),
        filter: Default::default(),
        limits: None,
        params: NightlyParams::default(),
    };
    let mut failed = None;
    let mut time = |name: &str, job: &dyn Fn(&NightlyConfig) -> Result<Vec<NightBrief>, NightlyError>| {
        median_time(reps, || {
            let c = cfg(name);
            let _ = std::fs::remove_dir_all(&c.out);
            if let Err(e) = finished(job(&c)) {
                failed = Some(e);
            }
        })
    };
    eprintln!("nightly job here and through the cluster ({cluster}) ...");
    let (runs, km) = fleet_km(fleet);
    let local_s = time("local", &|c| run_nightly(c, &CpuBackend, &NoProgress));
    let mut through: Vec<(String, f64)> = Vec::new();
    if cluster == "local" {
        let cores = rayon::current_num_threads().max(2);
        for (executors, slots) in [(1, cores), (2, cores / 2)] {
            let rt = runtime()?;
            let url = start_local(&rt, executors, slots)?;
            let s = time("cluster", &|c| {
                run_nightly_cluster(c, &[], &ClusterAddr::new(url.as_str()), u64::MAX, &NoProgress)
            });
            through.push((format!("{executors} executor(s) x {slots} tasks, in this process"), s));
            rt.shutdown_background();
        }
    } else {
        let s = time("cluster", &|c| {
            run_nightly_cluster(c, &[], &ClusterAddr::new(cluster), u64::MAX, &NoProgress)
        });
        through.push((format!("cluster {cluster}"), s));
    }
    let _ = std::fs::remove_dir_all(&scratch);
    if let Some(e) = failed {
        return Err(e);
    }
    let size = format!("{runs} runs, {km:.1} km");
    let mut cases = vec![Case {
        name: "nightly job here (CPU)".into(),
        size: size.clone(),
        ours: format!("{:.1} km/s", km / local_s),
        ours_median_s: local_s,
        peer: None,
        peer_median_s: None,
        speedup: None,
        note: String::new(),
    }];
    for (how, s) in through {
        cases.push(Case {
            name: "nightly job through the cluster".into(),
            size: size.clone(),
            ours: format!("{how}: {:.1} km/s", km / s),
            ours_median_s: s,
            peer: Some("the same night here".into()),
            peer_median_s: Some(local_s),
            speedup: Some(local_s / s),
            note: format!(
                "cluster overhead {:+.3} s per run (wall time over the local night's, per run)",
                (s - local_s) / runs.max(1) as f64
            ),
        });
    }
    Ok(cases)
}
