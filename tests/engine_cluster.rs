#![cfg(feature = "cluster")]
//! A cluster of our own on 127.0.0.1 (ports chosen free): in this process
//! (a scheduler and two executors on the test's runtime) the nightly job,
//! a refit and SQL queries give exactly what they give locally; as separate
//! processes, an executor killed in the middle of a night leaves the night
//! complete and the same, and a scheduler that is not there is one line;
//! `bench --cluster local` times the night here and through the cluster.

mod engine_common;

use datafusion::arrow::array::{AsArray, RecordBatch};
use datafusion::arrow::datatypes::Int64Type;
use datafusion::arrow::util::pretty::pretty_format_batches;
use datafusion::parquet::file::reader::{FileReader, SerializedFileReader};
use engine_common::build;
use fleetgeom::banks::refit::{cell_sums, load_bank, refit, RefitOptions};
use fleetgeom::batch::NoProgress;
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{read_recording, scan_fleet, FleetFilter, Projection};
use fleetgeom::engine::cluster::{start_local, ClusterAddr, Remote};
use fleetgeom::engine::estimates::decoded_runs;
use fleetgeom::engine::grams::refit_cluster;
use fleetgeom::engine::nightly::run_nightly_cluster;
use fleetgeom::engine::{context, runtime};
use fleetgeom::nightly::select::Banks;
use fleetgeom::nightly::{estimate_runs, run_nightly_banks, NightlyConfig, NightlyParams};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

async fn collect(fleet: &Path, cluster: Option<&str>, sql: &str) -> Vec<RecordBatch> {
    let remote = match cluster {
        Some(url) => Some(Remote::connect(&ClusterAddr::new(url)).await.unwrap()),
        None => None,
    };
    let (ctx, _) = context(fleet, remote.as_ref(), 1 << 32).await.unwrap();
    ctx.sql(sql).await.unwrap().collect().await.unwrap()
}

async fn table(fleet: &Path, cluster: Option<&str>, sql: &str) -> String {
    pretty_format_batches(&collect(fleet, cluster, sql).await)
        .unwrap()
        .to_string()
}

/// Every file under `dir`, relative path -> bytes; in `summary.json` the
/// wall times and the peak memory (which differ between any two runs) are
/// taken out.
fn files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
                continue;
            }
            let mut bytes = std::fs::read(&p).unwrap();
            if p.file_name().is_some_and(|n| n == "summary.json") {
                let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                let o = v.as_object_mut().unwrap();
                assert!(o.remove("timings_s").is_some() && o.remove("peak_rss_mb").is_some());
                bytes = serde_json::to_vec(&v).unwrap();
            }
            out.insert(p.strip_prefix(dir).unwrap().to_path_buf(), bytes);
        }
    }
    out
}

fn same_files(local: &Path, remote: &Path) {
    let (a, b) = (files(local), files(remote));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (name, bytes) in &a {
        assert!(
            bytes == &b[name],
            "{} differs between the local and the cluster run",
            name.display()
        );
    }
    assert!(a.keys().any(|k| k.ends_with("summary.json")), "{:?}", a.keys());
}

fn night(f: &engine_common::Fleet, out: &str) -> NightlyConfig {
    NightlyConfig {
        network: None,
        fleet: f.fleet.clone(),
        bank: f.bank.clone(),
        out: f.root.join(out),
        filter: FleetFilter::default(),
        limits: None,
        params: NightlyParams::default(),
    }
}

#[test]
fn the_cluster_gives_the_local_nights_banks_and_results() {
    let f = build();
    let rt = runtime().unwrap();
    let url = start_local(&rt, 2, 1).unwrap();
    let addr = ClusterAddr::new(url.as_str());

    // the nightly job: the same files, and the same outcome (both written
    // to one folder in turn: a night's notes may name its folder)
    // every recording mapped once on the executors (from a decoded plan),
    // none there for the local night
    let recordings = scan_fleet(&f.fleet, &FleetFilter::default()).unwrap().entries.len() as u64;
    assert!(recordings > 0);
    let cfg = night(&f, "nights");
    let mapped = decoded_runs();
    let a = run_nightly_banks(&cfg, &[], &CpuBackend, &NoProgress);
    assert_eq!(decoded_runs(), mapped, "the local night went to the cluster");
    let local = f.root.join("nights-local");
    std::fs::rename(&cfg.out, &local).unwrap();
    let b = run_nightly_cluster(&cfg, &[], &addr, u64::MAX, &NoProgress);
    assert_eq!(
        decoded_runs() - mapped,
        recordings,
        "the cluster night's runs on the executors"
    );
    let briefs = |r: &Result<Vec<fleetgeom::nightly::NightBrief>, fleetgeom::nightly::NightlyError>| match r {
        Ok(n) | Err(fleetgeom::nightly::NightlyError::NothingGraded { nights: n }) => n
            .iter()
            .map(|b| (b.date.clone(), b.runs_used, b.defects))
            .collect::<Vec<_>>(),
        Err(e) => panic!("{e}"),
    };
    assert_eq!(briefs(&a), briefs(&b));
    assert_eq!(briefs(&a).len(), 2);
    same_files(&local, &cfg.out);

    // a refit: the same bank, byte for byte (models replaced, so written anew)
    let opts = RefitOptions {
        holdout: 0.4,
        accept_unvalidated: true,
        ..RefitOptions::default()
    };
    let (ra, rb) = (f.root.join("refit-local"), f.root.join("refit-remote"));
    let rep_a = refit(&f.fleet, &f.bank, &ra, &opts, &CpuBackend).unwrap();
    let mapped = decoded_runs();
    let rep_b = refit_cluster(&f.fleet, &f.bank, &rb, &opts, &CpuBackend, &addr).unwrap();
    assert_eq!(
        decoded_runs() - mapped,
        recordings,
        "the refit's Gram pass on the executors"
    );
    assert_eq!(rep_a.table(), rep_b.table());
    assert_eq!(
        (rep_a.used.len(), rep_a.held_out.len()),
        (rep_b.used.len(), rep_b.held_out.len())
    );
    assert!(!rep_a.used.is_empty());
    assert_ne!(
        std::fs::read(ra.join("m.json")).unwrap(),
        std::fs::read(f.bank.join("m.json")).unwrap(),
        "the refit replaced the model"
    );
    let (fa, fb) = (files(&ra), files(&rb));
    assert_eq!(fa, fb);

    // SQL: the fleet, the estimates and the Gram sums against counts and
    // sums taken without SQL, on the cluster and in this process alike
    let bank = f.bank.display().to_string();
    let scan = scan_fleet(&f.fleet, &FleetFilter::default()).unwrap();
    let samples: usize = scan
        .entries
        .iter()
        .map(|e| read_recording(&e.path, Projection::NoTruth).unwrap().len())
        .sum();
    let banks = Banks::load(&[f.bank.as_path()]).unwrap();
    let (runs, failed) = estimate_runs(&f.fleet, &scan.entries, &banks, &NightlyParams::default(), &CpuBackend);
    assert!(failed.is_empty());
    let estimated: usize = runs.iter().map(|r| r.pos.len()).sum();
    let count = |cluster: Option<&str>, sql: &str| -> i64 {
        let b = rt.block_on(collect(&f.fleet, cluster, sql));
        b[0].column(0).as_primitive::<Int64Type>().value(0)
    };
    for cluster in [None, Some(url.as_str())] {
        assert_eq!(count(cluster, "SELECT count(*) FROM fleet"), samples as i64);
        let sql = format!("SELECT count(*) FROM estimates('{bank}')");
        let mapped = decoded_runs();
        assert_eq!(count(cluster, &sql), estimated as i64, "{cluster:?}");
        let remote = if cluster.is_some() { recordings } else { 0 };
        assert_eq!(decoded_runs() - mapped, remote, "{cluster:?}");
    }
    // every recording trains (no held-out share): merge_grams is cell_sums
    let lb = load_bank(&f.bank).unwrap();
    let recs: Vec<(String, _)> = scan
        .entries
        .iter()
        .map(|e| {
            (
                e.path.display().to_string(),
                read_recording(&e.path, Projection::All).unwrap(),
            )
        })
        .collect();
    let want = cell_sums(&lb, &recs).unwrap();
    let sql = format!(
        "SELECT cell, merge_grams(ord, state) AS s, sum(rows) AS n FROM gram_states('{bank}', 0.0) \
         WHERE cell IS NOT NULL GROUP BY cell ORDER BY cell"
    );
    let b = rt.block_on(collect(&f.fleet, Some(&url), &sql));
    let b = &b[0];
    assert_eq!(b.num_rows(), 1);
    assert_eq!(b.column(1).as_binary::<i32>().value(0), want[0].to_bytes().as_slice());
    assert_eq!(b.column(2).as_primitive::<Int64Type>().value(0), want[0].rows() as i64);
    // and any other query's table is the local one's
    let queries = [
        "SELECT line, date, vehicle, count(*) AS n, sum(speed) AS s, min(x) AS lo, max(x) AS hi \
         FROM fleet GROUP BY line, date, vehicle ORDER BY line, date, vehicle"
            .to_string(),
        format!(
            "SELECT line, run, count(*) AS n, count(i_vl) AS estimated, sum(i_ll) AS s_ll, sum(i_e) AS s_e \
             FROM estimates('{bank}') GROUP BY line, run ORDER BY line, run"
        ),
        format!("SELECT run, k, x, i_ll, i_vl, i_e FROM estimates('{bank}') WHERE line = 'l2' ORDER BY run, k"),
        format!("SELECT path, role, cell, rows FROM gram_states('{bank}') ORDER BY path, cell"),
    ];
    for q in &queries {
        let local = rt.block_on(table(&f.fleet, None, q));
        let remote = rt.block_on(table(&f.fleet, Some(&url), q));
        assert_eq!(remote, local, "{q}");
        assert!(local.lines().count() > 4, "{local}");
    }
    rt.shutdown_timeout(Duration::from_secs(1));
}

/// A `fleetgeom` process, killed when dropped.
struct Process(Child);

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str]) -> Process {
    Process(
        Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// Waits until something listens on `port` (the scheduler has started).
fn wait_listening(port: u16) {
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(t0.elapsed() < Duration::from_secs(20), "the scheduler did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn an_executor_killed_mid_night_leaves_the_night_complete() {
    let f = build();
    let cfg = night(&f, "nights");
    let local_ok = run_nightly_banks(&cfg, &[], &CpuBackend, &NoProgress).is_ok();
    let local = f.root.join("nights-local");
    std::fs::rename(&cfg.out, &local).unwrap();
    let port = free_port();
    let sched = format!("127.0.0.1:{port}");
    let _scheduler = spawn(&["cluster", "scheduler", "--bind", &sched]);
    wait_listening(port);
    // every task takes 1.5 s more, so a kill after 0.8 s finds both
    // executors in the middle of the first line's two runs
    let executor = |p: u16| {
        spawn(&[
            "cluster",
            "executor",
            "--scheduler",
            &sched,
            "--bind",
            &format!("127.0.0.1:{p}"),
            "--concurrency",
            "1",
            "--task-delay-ms",
            "1500",
        ])
    };
    let _a = executor(free_port());
    let mut b = executor(free_port());
    std::thread::sleep(Duration::from_millis(1500));
    let out = cfg.out.clone();
    let t0 = Instant::now();
    let mut client = Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args(["--quiet", "nightly", "--fleet"])
        .arg(&f.fleet)
        .arg("--bank")
        .arg(&f.bank)
        .arg("--out")
        .arg(&out)
        .args(["--cluster", &format!("df://{sched}")])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(800));
    assert!(client.try_wait().unwrap().is_none(), "the night ended before the kill");
    b.0.kill().unwrap();
    let done = client.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&done.stderr);
    assert_eq!(done.status.success(), local_ok, "{err}");
    assert!(t0.elapsed() < Duration::from_secs(90));
    same_files(&local, &out);

    // the scheduler gone: one line, exit 1, within seconds, nothing written
    drop(_scheduler);
    let gone = f.root.join("gone");
    let t0 = Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args(["--quiet", "nightly", "--fleet"])
        .arg(&f.fleet)
        .arg("--bank")
        .arg(&f.bank)
        .arg("--out")
        .arg(&gone)
        .args(["--cluster", &format!("df://{sched}")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("scheduler"), "{err}");
    assert!(t0.elapsed() < Duration::from_secs(10));
    assert!(!gone.exists());
}

#[test]
fn bench_times_the_night_here_and_through_one_and_two_executors() {
    let f = build();
    let json = f.root.join("bench.json");
    let o = Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args([
            "--quiet",
            "bench",
            "--device",
            "cpu",
            "--samples",
            "1000",
            "--reps",
            "1",
        ])
        .arg("--fleet")
        .arg(&f.fleet)
        .arg("--bank")
        .arg(&f.bank)
        .args(["--cluster", "local", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let cases = doc["cases"].as_array().unwrap();
    let named = |n: &str| cases.iter().filter(|c| c["name"] == n).collect::<Vec<_>>();
    // the km the cases divide by, counted here from the recordings themselves
    let scan = scan_fleet(&f.fleet, &FleetFilter::default()).unwrap();
    let km: f64 = scan
        .entries
        .iter()
        .map(|e| {
            let x = read_recording(&e.path, Projection::All).unwrap().x;
            (x[x.len() - 1] - x[0]) / 1000.0
        })
        .sum();
    let size = format!("{} runs, {km:.1} km", scan.entries.len());
    let here = named("nightly job here (CPU)");
    assert_eq!(here.len(), 1);
    assert_eq!(here[0]["size"], size.as_str());
    let local_s = here[0]["ours_median_s"].as_f64().unwrap();
    let through = named("nightly job through the cluster");
    assert_eq!(through.len(), 2, "{cases:?}");
    for (c, how) in through.iter().zip(["1 executor(s)", "2 executor(s)"]) {
        assert_eq!(c["size"], size.as_str());
        assert!(c["ours"].as_str().unwrap().starts_with(how), "{c}");
        let s = c["ours_median_s"].as_f64().unwrap();
        assert!(s > 0.0);
        assert_eq!(c["peer_median_s"].as_f64().unwrap(), local_s);
        assert!((c["speedup"].as_f64().unwrap() - local_s / s).abs() < 1e-12 * (local_s / s));
    }
    // the refit row counts the samples of the runs with truth, and reads
    // beside it every column of theirs, as many as the files hold
    let refit = named("bank refit: per-cell Grams, one pass");
    assert_eq!(refit.len(), 1, "{cases:?}");
    let samples: usize = scan
        .entries
        .iter()
        .map(|e| read_recording(&e.path, Projection::All).unwrap())
        .filter(|r| r.truth.is_some())
        .map(|r| r.len())
        .sum();
    let r = refit[0];
    assert!(
        r["size"].as_str().unwrap().ends_with(&format!(", {samples} samples")),
        "{r}"
    );
    let file = std::fs::File::open(&scan.entries[0].path).unwrap();
    let reader = SerializedFileReader::new(file).unwrap();
    let columns = reader.metadata().file_metadata().schema_descr().num_columns();
    assert!(
        r["peer"].as_str().unwrap().contains(&format!("({columns} f64 columns")),
        "{r}"
    );
    let (ours, read) = (
        r["ours_median_s"].as_f64().unwrap(),
        r["peer_median_s"].as_f64().unwrap(),
    );
    assert!(ours > 0.0 && read > 0.0);
    assert!((r["speedup"].as_f64().unwrap() - read / ours).abs() < 1e-12 * (read / ours));
}
