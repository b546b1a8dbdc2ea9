//! A Ballista cluster made of fleetgeom processes: the scheduler and the
//! executors run from the `ballista-scheduler` and `ballista-executor`
//! library entry points with our codecs ([`super::codec`]) installed, and a
//! client session sends its plans to the scheduler. Stock Ballista binaries
//! cannot decode the `estimates` plan; every process must be this build.
//!
//! Tasks are pulled: an idle executor asks the scheduler for work, so an
//! executor needs one port (Arrow Flight, which serves its results) and the
//! scheduler one (gRPC).
//!
//! Nothing waits without bound: a scheduler must answer within
//! [`CONNECT_TIMEOUT`]; a client's job waits for an executor for its
//! [`ClusterAddr::executor_wait`] at most, at the start and whenever none is
//! left ([`Remote`]); a stopping executor takes [`STOP_GRACE`] at most.

use super::codec::{FleetLogicalCodec, FleetPhysicalCodec};
use super::EngineError;
use ballista_core::config::TaskSchedulingPolicy;
use ballista_core::extension::{SessionConfigExt, SessionStateExt};
use ballista_executor::executor_process::{start_executor_process, ExecutorProcessConfig};
use ballista_scheduler::cluster::BallistaCluster;
use ballista_scheduler::config::SchedulerConfig;
use ballista_scheduler::scheduler_process::{create_scheduler, start_grpc_service_with_listener};
use datafusion::execution::SessionStateBuilder;
use datafusion::prelude::{SessionConfig, SessionContext};
use datafusion_proto::protobuf::{LogicalPlanNode, PhysicalPlanNode};
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long the scheduler may take to answer (a client at connect, an
/// executor at start): one that does not is one line, not a hang.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// How long a client's job waits for the scheduler to have an executor by
/// default, at its start and whenever every executor is gone.
pub const EXECUTOR_WAIT: Duration = Duration::from_secs(30);

/// How often a waiting client asks the scheduler for its executors.
const POLL: Duration = Duration::from_millis(250);

/// How long a stopping executor (SIGTERM, Ctrl-C) lets Ballista tell the
/// scheduler and finish its tasks before it stops anyway (telling takes
/// milliseconds; a task can take minutes, and the scheduler runs it again
/// on another executor).
pub const STOP_GRACE: Duration = Duration::from_millis(500);

/// Seconds between an executor's heartbeats (Ballista's default is 60) ...
pub const HEARTBEAT_S: u64 = 2;

/// ... and without one before the scheduler counts it lost and gives its
/// tasks to the others (Ballista's default is 180 s: a job would wait three
/// minutes on a dead executor).
pub const EXECUTOR_TIMEOUT_S: u64 = 10;

/// The largest gRPC message between our processes: a plan carries its
/// banks' files (a bank is a few MB of JSON), beyond Ballista's 16 MiB.
pub const MAX_MESSAGE_BYTES: u32 = 1 << 28;

/// `(host, port)` of `df://HOST:PORT`.
pub fn parse_url(url: &str) -> Result<(String, u16), String> {
    let rest = url
        .strip_prefix("df://")
        .ok_or_else(|| format!("cluster `{url}`: expected df://HOST:PORT"))?;
    let rest = rest.strip_suffix('/').unwrap_or(rest);
    let (host, port) = rest
        .rsplit_once(':')
        .ok_or_else(|| format!("cluster `{url}`: no port (expected df://HOST:PORT)"))?;
    let port: u16 = port
        .parse()
        .ok()
        .filter(|p| *p > 0)
        .ok_or_else(|| format!("cluster `{url}`: port `{port}` is not a number from 1 to 65535"))?;
    if host.is_empty() {
        return Err(format!("cluster `{url}`: no host (expected df://HOST:PORT)"));
    }
    Ok((host.to_string(), port))
}

/// A cluster as a client names it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClusterAddr {
    /// The scheduler, `df://HOST:PORT`.
    pub url: String,
    /// How long a job waits for an executor ([`Remote::job`]).
    pub executor_wait: Duration,
}

impl ClusterAddr {
    /// The scheduler at `url`, waited for [`EXECUTOR_WAIT`].
    pub fn new(url: impl Into<String>) -> ClusterAddr {
        ClusterAddr {
            url: url.into(),
            executor_wait: EXECUTOR_WAIT,
        }
    }
}

/// A scheduler that answered, and the wait its client's jobs allow.
///
/// Ballista's client polls a job's status for as long as the job lasts, and
/// a job with no executor to run it lasts for ever (its scheduler fails a
/// job only when it loses its last executor during the job). So a client
/// asks the scheduler itself how many executors it counts alive: the
/// readiness probe (`GET /readyz`, 200 with one executor or more, 503 with
/// none) that Ballista's scheduler serves on its gRPC port.
#[derive(Debug, Clone)]
pub struct Remote {
    host: String,
    port: u16,
    executor_wait: Duration,
}

impl Remote {
    /// Parses the address and checks that the scheduler answers within
    /// [`CONNECT_TIMEOUT`]: a cluster that is down is one line at once.
    pub async fn connect(addr: &ClusterAddr) -> Result<Remote, EngineError> {
        let (host, port) = parse_url(&addr.url).map_err(EngineError::Cluster)?;
        probe(&host, port).await?;
        Ok(Remote {
            host,
            port,
            executor_wait: addr.executor_wait,
        })
    }

    /// Waits until the scheduler counts an executor alive; none within the
    /// wait fails, before a job is sent that nothing would run.
    pub async fn ready(&self) -> Result<(), EngineError> {
        let t0 = Instant::now();
        while !probe(&self.host, self.port).await? {
            if t0.elapsed() >= self.executor_wait {
                return Err(self.no_executor("registered"));
            }
            tokio::time::sleep(POLL).await;
        }
        Ok(())
    }

    /// Runs `job` (a part of a cluster job: the job itself, or fetching a
    /// piece of its result) while watching the scheduler: when it has
    /// counted no executor alive for the whole wait (its executors lost,
    /// none come back, or it stopped answering), the job is given up.
    /// Executors lost while others remain only slow the job: the scheduler
    /// runs their tasks again on the others.
    pub async fn guard<T>(&self, job: impl Future<Output = Result<T, EngineError>>) -> Result<T, EngineError> {
        tokio::select! {
            done = job => done,
            lost = self.watch() => Err(lost),
        }
    }

    /// [`Remote::ready`], then [`Remote::guard`]: one job of a client.
    pub async fn job<T>(&self, job: impl Future<Output = Result<T, EngineError>>) -> Result<T, EngineError> {
        self.ready().await?;
        self.guard(job).await
    }

    /// Returns once the scheduler has counted no executor for the wait.
    async fn watch(&self) -> EngineError {
        let mut seen = Instant::now();
        loop {
            tokio::time::sleep(POLL).await;
            if matches!(probe(&self.host, self.port).await, Ok(true)) {
                seen = Instant::now();
            } else if seen.elapsed() >= self.executor_wait {
                return self.no_executor("left");
            }
        }
    }

    fn no_executor(&self, what: &str) -> EngineError {
        EngineError::Cluster(format!(
            "scheduler {}:{}: no executor {what} within {} s",
            self.host,
            self.port,
            self.executor_wait.as_secs()
        ))
    }
}

/// [`Remote::guard`] on a cluster, `job` as it is in this process.
pub async fn guarded<T>(
    remote: Option<&Remote>,
    job: impl Future<Output = Result<T, EngineError>>,
) -> Result<T, EngineError> {
    match remote {
        Some(r) => r.guard(job).await,
        None => job.await,
    }
}

/// Asks the scheduler at `host:port` whether it counts an executor alive
/// (its `/readyz`, HTTP/1.1 beside gRPC on one port); an error when it does
/// not answer within [`CONNECT_TIMEOUT`] or answers as no scheduler would.
async fn probe(host: &str, port: u16) -> Result<bool, EngineError> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let ask = async {
        let mut s = tokio::net::TcpStream::connect((host, port)).await?;
        s.write_all(format!("GET /readyz HTTP/1.1\r\nHost: {host}:{port}\r\nConnection: close\r\n\r\n").as_bytes())
            .await?;
        // the status line is all we need
        let mut head = Vec::new();
        let mut buf = [0u8; 256];
        while !head.contains(&b'\n') && head.len() < 1024 {
            let n = s.read(&mut buf).await?;
            if n == 0 {
                break;
            }
            head.extend_from_slice(&buf[..n]);
        }
        Ok::<_, std::io::Error>(head)
    };
    let at = format!("scheduler {host}:{port}");
    let head = match tokio::time::timeout(CONNECT_TIMEOUT, ask).await {
        Ok(Ok(head)) => head,
        Ok(Err(e)) => return Err(EngineError::Cluster(format!("{at}: {e}"))),
        Err(_) => {
            return Err(EngineError::Cluster(format!(
                "{at}: no answer within {} s",
                CONNECT_TIMEOUT.as_secs()
            )))
        }
    };
    let line = String::from_utf8_lossy(&head);
    let status = line.lines().next().unwrap_or("").split_whitespace().nth(1);
    match status {
        Some("200") => Ok(true),
        Some("503") => Ok(false),
        _ => Err(EngineError::Cluster(format!(
            "{at}: answers, but not as a fleetgeom scheduler (`GET /readyz` gave `{}`)",
            line.lines().next().unwrap_or("").trim()
        ))),
    }
}

/// A session whose queries run on the cluster behind `remote`.
pub async fn client(remote: &Remote) -> Result<SessionContext, EngineError> {
    let config = SessionConfig::new_with_ballista()
        .with_ballista_logical_extension_codec(Arc::new(FleetLogicalCodec::default()))
        .with_ballista_physical_extension_codec(Arc::new(FleetPhysicalCodec::default()));
    let state = SessionStateBuilder::new()
        .with_config(config)
        .with_default_features()
        .build()
        .upgrade_for_ballista(format!("http://{}:{}", remote.host, remote.port))?;
    Ok(SessionContext::new_with_state(state))
}

fn cluster_err(what: &str) -> impl FnOnce(ballista_core::error::BallistaError) -> EngineError + '_ {
    move |e| EngineError::Cluster(format!("{what}: {e}"))
}

/// Runs a scheduler on `listener` until the process ends.
pub async fn serve_scheduler(listener: tokio::net::TcpListener) -> Result<(), EngineError> {
    let addr = listener
        .local_addr()
        .map_err(|e| EngineError::Cluster(format!("scheduler: {e}")))?;
    let mut config = SchedulerConfig::default()
        .with_hostname(addr.ip().to_string())
        .with_port(addr.port())
        .with_scheduler_policy(TaskSchedulingPolicy::PullStaged);
    config.bind_host = addr.ip().to_string();
    config.executor_timeout_seconds = EXECUTOR_TIMEOUT_S;
    config.expire_dead_executor_interval_seconds = 1;
    config.no_executors_grace_period_seconds = EXECUTOR_TIMEOUT_S;
    config.grpc_server_max_decoding_message_size = MAX_MESSAGE_BYTES;
    config.grpc_server_max_encoding_message_size = MAX_MESSAGE_BYTES;
    config.grpc_client_max_message_size = MAX_MESSAGE_BYTES;
    config.override_logical_codec = Some(Arc::new(FleetLogicalCodec::default()));
    config.override_physical_codec = Some(Arc::new(FleetPhysicalCodec::default()));
    let cluster = BallistaCluster::new_from_config(&config)
        .await
        .map_err(cluster_err("scheduler"))?;
    let server = create_scheduler::<LogicalPlanNode, PhysicalPlanNode>(cluster, Arc::new(config))
        .await
        .map_err(cluster_err("scheduler"))?;
    start_grpc_service_with_listener(listener, server)
        .await
        .map_err(cluster_err("scheduler"))
}

/// Where an executor listens and whom it works for.
#[derive(Debug, Clone)]
pub struct ExecutorOptions {
    /// Its Arrow Flight address (clients and other executors fetch results there).
    pub bind: SocketAddr,
    pub scheduler_host: String,
    pub scheduler_port: u16,
    /// Tasks run at once; 0 takes every core.
    pub concurrency: usize,
}

/// Runs an executor until `stop` resolves (see [`stop_signal`]) or its
/// scheduler stops it. The scheduler must answer at start within
/// [`CONNECT_TIMEOUT`]: an executor that cannot register fails at once.
/// Told to stop, it lets Ballista deregister and drain its tasks for
/// [`STOP_GRACE`], then returns anyway: a scheduler that does not answer or
/// a long task must not keep it (the scheduler gives its tasks to the others).
pub async fn serve_executor(o: &ExecutorOptions, stop: impl Future<Output = ()>) -> Result<(), EngineError> {
    let host = o.bind.ip().to_string();
    let config = ExecutorProcessConfig {
        bind_host: host.clone(),
        // an unspecified address (0.0.0.0) cannot be advertised: Ballista
        // then tells its own default
        external_host: (!o.bind.ip().is_unspecified()).then_some(host),
        port: o.bind.port(),
        // the push-scheduling port, unused with pulled tasks
        grpc_port: o.bind.port().checked_add(1).unwrap_or(o.bind.port() - 1),
        scheduler_host: o.scheduler_host.clone(),
        scheduler_port: o.scheduler_port,
        vcores: o.concurrency,
        task_scheduling_policy: TaskSchedulingPolicy::PullStaged,
        print_thread_info: false,
        executor_heartbeat_interval_seconds: HEARTBEAT_S,
        grpc_max_decoding_message_size: MAX_MESSAGE_BYTES,
        grpc_max_encoding_message_size: MAX_MESSAGE_BYTES,
        override_logical_codec: Some(Arc::new(FleetLogicalCodec::default())),
        override_physical_codec: Some(Arc::new(FleetPhysicalCodec::default())),
        ..ExecutorProcessConfig::default()
    };
    let run = async {
        probe(&o.scheduler_host, o.scheduler_port).await?;
        start_executor_process(Arc::new(config))
            .await
            .map_err(cluster_err("executor"))
    };
    tokio::pin!(run);
    tokio::select! {
        done = &mut run => return done,
        () = stop => {}
    }
    tokio::time::timeout(STOP_GRACE, run).await.unwrap_or(Ok(()))
}

/// Resolves at the first SIGTERM or SIGINT (Ctrl-C) from now on: the stop of
/// an executor process. Ballista's executor listens for them too, and
/// starts deregistering at the same signal.
pub fn stop_signal() -> Result<impl Future<Output = ()>, EngineError> {
    use tokio::signal::unix::{signal, SignalKind};
    let listen = |kind| signal(kind).map_err(|e| EngineError::Cluster(format!("executor: {e}")));
    let (mut term, mut int) = (listen(SignalKind::terminate())?, listen(SignalKind::interrupt())?);
    Ok(async move {
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
    })
}

/// Starts a scheduler and `executors` executors (each running
/// `concurrency` tasks at once) on `rt`, all on 127.0.0.1 at free ports,
/// and returns the scheduler's `df://` address once the executors have had
/// time to register. The cluster lives as long as `rt` (tests, `bench`).
pub fn start_local(rt: &tokio::runtime::Runtime, executors: usize, concurrency: usize) -> Result<String, EngineError> {
    let io = |e: std::io::Error| EngineError::Cluster(format!("local cluster: {e}"));
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.map_err(io)?;
        let port = listener.local_addr().map_err(io)?.port();
        tokio::spawn(async move {
            if let Err(e) = serve_scheduler(listener).await {
                tracing::error!("local scheduler: {e}");
            }
        });
        for _ in 0..executors {
            // a port free now, taken by the executor a moment later
            let bind = std::net::TcpListener::bind("127.0.0.1:0")
                .and_then(|l| l.local_addr())
                .map_err(io)?;
            let o = ExecutorOptions {
                bind,
                scheduler_host: "127.0.0.1".into(),
                scheduler_port: port,
                concurrency,
            };
            // an executor registers at start: give the scheduler a moment to listen
            tokio::time::sleep(Duration::from_millis(200)).await;
            tokio::spawn(async move {
                if let Err(e) = serve_executor(&o, std::future::pending()).await {
                    tracing::error!("local executor: {e}");
                }
            });
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        Ok(format!("df://127.0.0.1:{port}"))
    })
}
