//! A Ballista cluster made of fleetgeom processes: the scheduler and the
//! executors run from the `ballista-scheduler` and `ballista-executor`
//! library entry points with our codecs ([`super::codec`]) installed, and a
//! client session sends its plans to the scheduler. Stock Ballista binaries
//! cannot decode the `estimates` plan; every process must be this build.
//!
//! Tasks are pulled: an idle executor asks the scheduler for work, so an
//! executor needs one port (Arrow Flight, which serves its results) and the
//! scheduler one (gRPC).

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
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

/// How long a client waits for the scheduler to accept a connection.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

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

/// A session whose queries run on the cluster at `url` (`df://HOST:PORT`).
/// The scheduler must accept a connection within [`CONNECT_TIMEOUT`]: a
/// cluster that is down is one line at once, not a hang at the first query.
pub async fn client(url: &str) -> Result<SessionContext, EngineError> {
    let (host, port) = parse_url(url).map_err(EngineError::Cluster)?;
    match tokio::time::timeout(CONNECT_TIMEOUT, tokio::net::TcpStream::connect((host.as_str(), port))).await {
        Ok(Ok(_)) => {}
        Ok(Err(e)) => return Err(EngineError::Cluster(format!("scheduler {host}:{port}: {e}"))),
        Err(_) => {
            return Err(EngineError::Cluster(format!(
                "scheduler {host}:{port}: no answer within {} s",
                CONNECT_TIMEOUT.as_secs()
            )))
        }
    }
    let config = SessionConfig::new_with_ballista()
        .with_ballista_logical_extension_codec(Arc::new(FleetLogicalCodec::default()))
        .with_ballista_physical_extension_codec(Arc::new(FleetPhysicalCodec::default()));
    let state = SessionStateBuilder::new()
        .with_config(config)
        .with_default_features()
        .build()
        .upgrade_for_ballista(format!("http://{host}:{port}"))?;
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

/// Runs an executor until the process ends (or it is told to stop). The
/// scheduler must be reachable at start: an executor that cannot register
/// fails at once.
pub async fn serve_executor(o: &ExecutorOptions) -> Result<(), EngineError> {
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
    start_executor_process(Arc::new(config))
        .await
        .map_err(cluster_err("executor"))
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
                if let Err(e) = serve_executor(&o).await {
                    tracing::error!("local executor: {e}");
                }
            });
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        Ok(format!("df://127.0.0.1:{port}"))
    })
}
