//! `nightly --cluster`: the nightly job with its map (read, mask, estimate,
//! blend: nearly all of its work) on a cluster's executors, one task per
//! recording, and its reduce (alignment, fusion, grading, defects, trend,
//! the files) here, as `nightly::run_nightly_on` does it for a local map.
//!
//! Each line's runs go to the cluster as one plan: the estimates table in
//! its `Runs` form, the banks' files inside. The executors estimate on
//! their CPUs, as `nightly --device cpu` does here, so the night's files
//! are the same bytes as a local CPU night's (their timings aside). A job
//! the cluster cannot finish (every executor gone, a task failing past its
//! retries) fails the night before anything of it is written.

use super::cluster::{client, ClusterAddr, Remote};
use super::estimates::{as_given, decode_runs, BankFiles, EstimatesSpec, EstimatesTable, Form, MapParams, RunKey};
use super::{runtime, EngineError};
use crate::batch::{Failure, Progress};
use crate::data::FleetEntry;
use crate::nightly::timing::StageTimes;
use crate::nightly::{MapOn, NightBrief, NightPlan, NightlyConfig, NightlyError, RunMap, RunResult};
use datafusion::prelude::SessionContext;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Runs the nightly job with its map on the cluster at `addr`. Errors and
/// results are the local job's; a cluster that is down is one line at once
/// ([`super::cluster::CONNECT_TIMEOUT`]), and so is one with no executor
/// for the wait ([`Remote::job`]), before anything of the night is written.
///
/// The plan is read and its memory on this machine (the runs' results and
/// the reduce, `NightPlan::check_reduce_memory`) checked against
/// `memory_limit` bytes before the cluster is asked for anything.
pub fn run_nightly_cluster(
    cfg: &NightlyConfig,
    other_banks: &[PathBuf],
    addr: &ClusterAddr,
    memory_limit: u64,
    progress: &dyn Progress,
) -> Result<Vec<NightBrief>, NightlyError> {
    let plan = NightPlan::load(cfg, other_banks)?;
    plan.check_reduce_memory(&cfg.params, memory_limit)?;
    let map = ClusterMap::connect(cfg, other_banks, addr).map_err(|e| match e {
        EngineError::Nightly(n) => n,
        other => NightlyError::Map(other.to_string()),
    })?;
    plan.run(cfg, MapOn::Remote(&map), progress)
}

/// A connected client and what every plan of the night carries.
struct ClusterMap {
    rt: tokio::runtime::Runtime,
    remote: Remote,
    ctx: SessionContext,
    /// The fleet as the user named it (the scan's paths start with it) ...
    given: PathBuf,
    /// ... and as the executors must read it (absolute).
    fleet: PathBuf,
    banks: Vec<BankFiles>,
    params: MapParams,
}

impl ClusterMap {
    fn connect(cfg: &NightlyConfig, other_banks: &[PathBuf], addr: &ClusterAddr) -> Result<ClusterMap, EngineError> {
        let rt = runtime()?;
        let remote = rt.block_on(Remote::connect(addr))?;
        // before the output folder is locked: no executor, no trace
        rt.block_on(remote.ready())?;
        let ctx = rt.block_on(client(&remote))?;
        let fleet = cfg.fleet.canonicalize().map_err(|e| {
            EngineError::Data(crate::data::DataError::Io {
                path: cfg.fleet.clone(),
                source: e,
            })
        })?;
        let banks = std::iter::once(&cfg.bank)
            .chain(other_banks)
            .map(|b| BankFiles::read(b))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ClusterMap {
            rt,
            remote,
            ctx,
            given: cfg.fleet.clone(),
            fleet,
            banks,
            params: MapParams::of(&cfg.params),
        })
    }

    fn relative<'a>(&self, p: &'a Path) -> &'a Path {
        p.strip_prefix(&self.given).unwrap_or(p)
    }

    fn run_plan(&self, entries: &[FleetEntry]) -> Result<(Vec<RunResult>, Vec<Failure>), EngineError> {
        let runs: Vec<RunKey> = entries
            .iter()
            .map(|e| RunKey {
                path: self.fleet.join(self.relative(&e.path)),
                ..RunKey::of(e)
            })
            .collect();
        let spec = EstimatesSpec {
            fleet: self.fleet.clone(),
            runs,
            banks: self.banks.clone(),
            params: self.params,
            form: Form::Runs,
        };
        let table = Arc::new(EstimatesTable { spec: Arc::new(spec) });
        let batches = self.rt.block_on(
            self.remote
                .job(async { Ok(self.ctx.read_table(table)?.collect().await?) }),
        )?;
        let (runs, mut failed) = decode_runs(&batches)?;
        for f in &mut failed {
            f.reason = as_given(&f.reason, &self.fleet, &self.given);
        }
        // every recording exactly once: a task answered twice or lost is a
        // wrong night, not a smaller one
        let mut seen: BTreeMap<PathBuf, usize> = BTreeMap::new();
        for p in runs
            .iter()
            .map(|r| PathBuf::from(&r.path))
            .chain(failed.iter().map(|f| f.path.clone()))
        {
            *seen.entry(p).or_default() += 1;
        }
        for e in entries {
            let rel = self.relative(&e.path);
            match seen.remove(rel) {
                Some(1) => {}
                Some(n) => {
                    return Err(EngineError::Cluster(format!(
                        "the cluster returned {} {n} times",
                        e.path.display()
                    )))
                }
                None => {
                    return Err(EngineError::Cluster(format!(
                        "the cluster returned nothing for {}",
                        e.path.display()
                    )))
                }
            }
        }
        if let Some(p) = seen.keys().next() {
            return Err(EngineError::Cluster(format!(
                "the cluster returned {}, which was not asked for",
                p.display()
            )));
        }
        Ok((runs, failed))
    }
}

impl RunMap for ClusterMap {
    fn estimate_line(
        &self,
        entries: &[FleetEntry],
        times: &mut StageTimes,
    ) -> Result<(Vec<RunResult>, Vec<Failure>), NightlyError> {
        let t0 = std::time::Instant::now();
        let got = self
            .run_plan(entries)
            .map_err(|e| NightlyError::Map(format!("cluster job failed: {e}")));
        times.add("estimate", t0.elapsed().as_secs_f64());
        got
    }
}
