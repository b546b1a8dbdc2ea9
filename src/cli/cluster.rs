//! `fleetgeom cluster scheduler|executor`: the processes of a Ballista
//! cluster that runs fleetgeom's plans (`sql --cluster`), and the flag every
//! client command of a cluster takes.

use super::{check_range, usage};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use fleetgeom::engine::cluster::{
    parse_url, serve_executor, serve_scheduler, stop_signal, ClusterAddr, ExecutorOptions, EXECUTOR_WAIT,
};
use fleetgeom::engine::runtime;
use std::net::SocketAddr;
use std::time::Duration;

/// `--executor-wait`, beside `--cluster` in `sql`, `nightly` and `bank refit`.
#[derive(Args, Debug, Clone)]
pub struct ExecutorWaitArg {
    /// With --cluster: how long a job waits for the scheduler to have an executor, at its start and
    /// whenever every executor is gone, before it fails (exit 1, nothing written).
    #[arg(long, value_name = "SECONDS", default_value_t = EXECUTOR_WAIT.as_secs(), requires = "cluster")]
    executor_wait: u64,
}

impl ExecutorWaitArg {
    /// The cluster `--cluster URL` names; a bad address or wait is a usage error.
    pub fn addr(&self, url: &str) -> Result<ClusterAddr> {
        if let Err(why) = parse_url(url) {
            usage!("--{why}");
        }
        check_range("--executor-wait", self.executor_wait as f64, 0.0, 86_400.0, " s")?;
        Ok(ClusterAddr {
            url: url.to_string(),
            executor_wait: Duration::from_secs(self.executor_wait),
        })
    }
}

#[derive(Subcommand)]
pub enum ClusterCommand {
    /// The scheduler: clients send it their queries, executors ask it for tasks.
    Scheduler(SchedulerArgs),
    /// An executor: runs tasks of the scheduler's jobs; it reads the recordings at the paths the clients name.
    Executor(ExecutorArgs),
}

#[derive(Args)]
pub struct SchedulerArgs {
    /// Address to listen on (gRPC).
    #[arg(long, default_value = "127.0.0.1:50050")]
    bind: SocketAddr,
}

#[derive(Args)]
pub struct ExecutorArgs {
    /// The scheduler's address, HOST:PORT.
    #[arg(long, value_name = "HOST:PORT")]
    scheduler: String,
    /// Address to listen on (Arrow Flight: results are fetched from here).
    #[arg(long, default_value = "127.0.0.1:50051")]
    bind: SocketAddr,
    /// Tasks run at once (0: one per core).
    #[arg(long, default_value_t = 0)]
    concurrency: usize,
    /// Make every task wait this long first, ms: a drill for losing an executor in the middle of a job.
    #[arg(long, default_value_t = 0, hide = true)]
    task_delay_ms: u64,
}

pub fn run(c: ClusterCommand) -> Result<()> {
    match c {
        ClusterCommand::Scheduler(a) => {
            let rt = runtime()?;
            rt.block_on(async {
                let listener = tokio::net::TcpListener::bind(a.bind)
                    .await
                    .with_context(|| format!("--bind {}", a.bind))?;
                eprintln!("scheduler listening on {}", a.bind);
                serve_scheduler(listener).await?;
                Ok(())
            })
        }
        ClusterCommand::Executor(a) => {
            let (scheduler_host, scheduler_port) = match parse_url(&format!("df://{}", a.scheduler)) {
                Ok(hp) => hp,
                Err(_) => usage!("--scheduler `{}`: expected HOST:PORT", a.scheduler),
            };
            check_range("--concurrency", a.concurrency as f64, 0.0, 1024.0, "")?;
            check_range("--task-delay-ms", a.task_delay_ms as f64, 0.0, 600_000.0, "")?;
            fleetgeom::engine::estimates::set_task_delay_ms(a.task_delay_ms);
            let o = ExecutorOptions {
                bind: a.bind,
                scheduler_host,
                scheduler_port,
                concurrency: a.concurrency,
            };
            eprintln!("executor on {} for scheduler {}", a.bind, a.scheduler);
            let rt = runtime()?;
            let served = rt.block_on(async { serve_executor(&o, stop_signal()?).await });
            // tasks still running (past the stop's grace) are abandoned, not awaited
            rt.shutdown_background();
            served?;
            eprintln!("executor stopped");
            Ok(())
        }
    }
}
