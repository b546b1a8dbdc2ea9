#![cfg(feature = "cluster")]
//! A cluster in this process: a scheduler and two executors of our own on
//! 127.0.0.1 (ports chosen free), queried through `sql --cluster`'s
//! session; every result equals the same query run in-process.

mod engine_common;

use datafusion::arrow::array::RecordBatch;
use datafusion::arrow::util::pretty::pretty_format_batches;
use engine_common::build;
use fleetgeom::engine::cluster::{serve_executor, serve_scheduler, ExecutorOptions};
use fleetgeom::engine::{context, runtime};
use std::path::Path;
use std::time::Duration;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

async fn run(fleet: &Path, cluster: Option<&str>, sql: &str) -> String {
    let (ctx, _) = context(fleet, cluster, 1 << 32).await.unwrap();
    let batches: Vec<RecordBatch> = ctx.sql(sql).await.unwrap().collect().await.unwrap();
    pretty_format_batches(&batches).unwrap().to_string()
}

#[test]
fn two_executors_give_the_embedded_results() {
    let f = build();
    let rt = runtime().unwrap();
    let url = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = listener.local_addr().unwrap().port();
        tokio::spawn(async move { serve_scheduler(listener).await.unwrap() });
        for _ in 0..2 {
            let o = ExecutorOptions {
                bind: format!("127.0.0.1:{}", free_port()).parse().unwrap(),
                scheduler_host: "127.0.0.1".into(),
                scheduler_port: port,
                concurrency: 1,
            };
            // the executor registers at start: give the scheduler a moment to listen
            tokio::time::sleep(Duration::from_millis(200)).await;
            tokio::spawn(async move { serve_executor(&o).await.unwrap() });
        }
        format!("df://127.0.0.1:{port}")
    });
    let bank = f.bank.display().to_string();
    let queries = [
        "SELECT line, date, vehicle, count(*) AS n, sum(speed) AS s, min(x) AS lo, max(x) AS hi \
         FROM fleet GROUP BY line, date, vehicle ORDER BY line, date, vehicle"
            .to_string(),
        format!(
            "SELECT line, run, count(*) AS n, count(i_vl) AS estimated, sum(i_ll) AS s_ll, sum(i_e) AS s_e \
             FROM estimates('{bank}') GROUP BY line, run ORDER BY line, run"
        ),
        format!("SELECT run, k, x, i_ll, i_vl, i_e FROM estimates('{bank}') WHERE line = 'l2' ORDER BY run, k"),
    ];
    for q in &queries {
        let local = rt.block_on(run(&f.fleet, None, q));
        let remote = rt.block_on(run(&f.fleet, Some(&url), q));
        assert_eq!(remote, local, "{q}");
        assert!(local.lines().count() > 4, "{local}");
    }
    rt.shutdown_timeout(Duration::from_secs(1));
}
