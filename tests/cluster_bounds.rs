#![cfg(feature = "cluster")]
//! No cluster command waits without bound, every process on 127.0.0.1 at
//! free ports: a client with no executor (none started, or the last one
//! gone in the middle of its job) fails within its `--executor-wait` with one
//! line, exit 1, and writes nothing; a scheduler that accepts connections
//! but never answers fails a client and an executor after 5 s; an executor
//! stops within 2 s of SIGTERM, idle or in the middle of a task. Whether
//! the scheduler counts an executor is read from the scheduler itself
//! (its `/readyz`), not from our client code.

mod engine_common;

use engine_common::build;
use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A `fleetgeom` process, killed when dropped.
struct Process(Child);

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Process {
    fn pid(&self) -> libc::pid_t {
        libc::pid_t::try_from(self.0.id()).unwrap()
    }

    /// Sends SIGTERM and returns how long the process took to exit.
    fn terminate(&mut self) -> Duration {
        let t0 = Instant::now();
        assert_eq!(unsafe { libc::kill(self.pid(), libc::SIGTERM) }, 0);
        // bounded: a process that does not stop is killed when dropped
        while t0.elapsed() < Duration::from_secs(30) {
            if self.0.try_wait().unwrap().is_some() {
                return t0.elapsed();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!("the process did not stop within 30 s of SIGTERM");
    }
}

fn spawn(args: &[&str]) -> Process {
    Process(
        Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    )
}

/// A scheduler on a free port, once it listens.
fn scheduler() -> (Process, u16) {
    let port = free_port();
    let p = spawn(&["cluster", "scheduler", "--bind", &format!("127.0.0.1:{port}")]);
    let t0 = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(t0.elapsed() < Duration::from_secs(20), "the scheduler did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    (p, port)
}

fn executor(scheduler: u16, extra: &[&str]) -> Process {
    let mut args = vec![
        "cluster".to_string(),
        "executor".into(),
        "--scheduler".into(),
        format!("127.0.0.1:{scheduler}"),
        "--bind".into(),
        format!("127.0.0.1:{}", free_port()),
        "--concurrency".into(),
        "1".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    spawn(&args)
}

/// The scheduler's own count: `/readyz` answers 200 once it has an executor.
fn has_executor(port: u16) -> bool {
    let Ok(mut s) = TcpStream::connect(("127.0.0.1", port)) else {
        return false;
    };
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let ask = format!("GET /readyz HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n");
    let mut answer = String::new();
    s.write_all(ask.as_bytes()).is_ok() && s.read_to_string(&mut answer).is_ok() && answer.starts_with("HTTP/1.1 200")
}

fn wait_for_executor(port: u16) {
    let t0 = Instant::now();
    while !has_executor(port) {
        assert!(t0.elapsed() < Duration::from_secs(30), "no executor registered");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A client command, started.
fn client(args: &[&str]) -> (Child, Instant) {
    let child = Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    (child, Instant::now())
}

/// Waits for a client to end and says how long it ran; one that runs past
/// 90 s is killed and fails the test (a hang is a failure here, not a test
/// that never ends).
fn finish((mut child, t0): (Child, Instant)) -> (Output, Duration) {
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(90) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("the client still runs after 90 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let took = t0.elapsed();
    (child.wait_with_output().unwrap(), took)
}

fn fleetgeom(args: &[&str]) -> (Output, Duration) {
    finish(client(args))
}

/// Exit 1 and one line on stderr holding `needle`.
fn one_line_error(o: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains(needle), "{err}");
}

/// The names in a folder (none when it does not exist).
fn names(dir: &Path) -> BTreeSet<String> {
    match std::fs::read_dir(dir) {
        Ok(entries) => entries
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect(),
        Err(_) => BTreeSet::new(),
    }
}

/// What a failed night may leave in its output folder: the folder's lock
/// (taken before the first night), never a night or a temporary folder.
fn no_night(dir: &Path) {
    let left = names(dir);
    assert!(left.iter().all(|n| n == ".fleetgeom.lock"), "{left:?}");
}

/// The arguments of a nightly job into `night` and of a refit into `refit`
/// of the fleet `f` (the cluster's flags to be added).
fn night_and_refit(f: &engine_common::Fleet, night: &Path, refit: &Path) -> [Vec<String>; 2] {
    let (fleet, bank) = (f.fleet.display().to_string(), f.bank.display().to_string());
    let job = |command: &[&str], out: &Path| {
        let mut args: Vec<String> = std::iter::once("--quiet")
            .chain(command.iter().copied())
            .map(String::from)
            .collect();
        args.extend([
            "--fleet".into(),
            fleet.clone(),
            "--bank".into(),
            bank.clone(),
            "--out".into(),
        ]);
        args.push(out.display().to_string());
        args
    };
    [job(&["nightly"], night), job(&["bank", "refit"], refit)]
}

/// `args` with `extra` after them.
fn joined<'a>(args: &'a [String], extra: &[&'a str]) -> Vec<&'a str> {
    args.iter().map(String::as_str).chain(extra.iter().copied()).collect()
}

#[test]
fn with_no_executor_every_client_fails_within_its_wait() {
    let f = build();
    let (_scheduler, port) = scheduler();
    let url = format!("df://127.0.0.1:{port}");
    assert!(!has_executor(port));
    let (fleet, bank) = (f.fleet.to_str().unwrap(), f.bank.to_str().unwrap());
    let (rows, night, refit) = (f.root.join("rows.csv"), f.root.join("nights"), f.root.join("refit"));
    let query = format!("SELECT count(*) FROM estimates('{bank}')");
    let wait = ["--cluster", url.as_str(), "--executor-wait", "2"];
    let [nightly, refit_args] = night_and_refit(&f, &night, &refit);
    let sql = ["sql", "--fleet", fleet, "--out", rows.to_str().unwrap(), query.as_str()];
    let commands = [
        [&sql[..5], &wait[..], &sql[5..]].concat(),
        joined(&nightly, &wait),
        joined(&refit_args, &wait),
    ];
    for args in &commands {
        let (o, took) = fleetgeom(args);
        eprintln!("{}: exit 1 after {took:?} (--executor-wait 2)", args[..3].join(" "));
        one_line_error(&o, "no executor registered within 2 s");
        assert!(took >= Duration::from_secs(2), "{args:?}: gave up after {took:?}");
        assert!(took < Duration::from_secs(20), "{args:?}: took {took:?}");
    }
    assert!(!rows.exists() && !night.exists() && !refit.exists());
    assert_eq!(names(&f.root), ["bank", "fleet"].map(String::from).into());
    // the default wait is tens of seconds, and the flag is checked
    let (o, _) = fleetgeom(&[
        "sql",
        "--fleet",
        fleet,
        "--cluster",
        &url,
        "--executor-wait",
        "-1",
        "SELECT 1",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
    let help = String::from_utf8(fleetgeom(&["nightly", "--help"]).0.stdout).unwrap();
    assert!(
        help.contains("--executor-wait <SECONDS>") && help.contains("[default: 30]"),
        "{help}"
    );
}

#[test]
fn a_scheduler_that_never_answers_fails_clients_and_executors_after_5_s() {
    let silent = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = silent.local_addr().unwrap().port();
    // accepts every connection and holds it open, answering nothing
    std::thread::spawn(move || {
        let mut held = Vec::new();
        for s in silent.incoming() {
            held.push(s);
        }
    });
    let f = build();
    let url = format!("df://127.0.0.1:{port}");
    let (o, took) = fleetgeom(&[
        "sql",
        "--fleet",
        f.fleet.to_str().unwrap(),
        "--cluster",
        &url,
        "SELECT 1",
    ]);
    eprintln!("sql with a silent scheduler: exit 1 after {took:?}");
    one_line_error(&o, &format!("scheduler 127.0.0.1:{port}: no answer within 5 s"));
    assert!(
        took >= Duration::from_secs(5) && took < Duration::from_secs(15),
        "{took:?}"
    );

    let mut e = executor(port, &[]);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = e.0.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "the executor still waits");
        std::thread::sleep(Duration::from_millis(50));
    };
    let took = t0.elapsed();
    eprintln!("executor with a silent scheduler: exit 1 after {took:?}");
    let mut err = String::new();
    e.0.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert_eq!(status.code(), Some(1), "{err}");
    // its start line, then the one line of the error
    let lines: Vec<&str> = err.trim_end().lines().collect();
    assert_eq!(lines.len(), 2, "{err}");
    assert!(lines[0].starts_with("executor on "), "{err}");
    assert!(lines[1].contains("no answer within 5 s"), "{err}");
    assert!(
        took >= Duration::from_secs(5) && took < Duration::from_secs(15),
        "{took:?}"
    );
}

#[test]
fn an_executor_stops_within_2_s_of_sigterm_and_a_job_left_without_one_fails() {
    let f = build();
    let (_scheduler, port) = scheduler();
    // idle
    let mut idle = executor(port, &[]);
    wait_for_executor(port);
    let took = idle.terminate();
    eprintln!("idle executor: stopped {took:?} after SIGTERM");
    assert!(took < Duration::from_secs(2), "{took:?}");
    assert!(idle.0.wait().unwrap().success());

    // in the middle of a task (every task waits 20 s first)
    let mut busy = executor(port, &["--task-delay-ms", "20000"]);
    wait_for_executor(port);
    let rows = f.root.join("rows.csv");
    let query = format!("SELECT count(*) FROM estimates('{}')", f.bank.display());
    let url = format!("df://127.0.0.1:{port}");
    let job = client(&[
        "sql",
        "--fleet",
        f.fleet.to_str().unwrap(),
        "--out",
        rows.to_str().unwrap(),
        "--cluster",
        &url,
        "--executor-wait",
        "2",
        &query,
    ]);
    // the job's first task has started (a client takes well under a second)
    std::thread::sleep(Duration::from_secs(3));
    let took = busy.terminate();
    eprintln!("executor mid-task: stopped {took:?} after SIGTERM");
    assert!(took < Duration::from_secs(2), "{took:?}");
    // the scheduler has no executor left: the job fails after the wait,
    // long before its task would have ended
    let (o, ran) = finish(job);
    eprintln!("its client: exit 1 after {ran:?}");
    one_line_error(&o, "no executor left within 2 s");
    assert!(ran < Duration::from_secs(20), "{ran:?}");
    assert_eq!(names(&f.root), ["bank", "fleet"].map(String::from).into());
}

#[test]
fn the_last_executor_killed_mid_job_fails_the_night_and_the_refit_writing_nothing() {
    let f = build();
    let (_scheduler, port) = scheduler();
    let url = format!("df://127.0.0.1:{port}");
    let (night, refit) = (f.root.join("nights"), f.root.join("refit"));
    for args in night_and_refit(&f, &night, &refit) {
        let mut e = executor(port, &["--task-delay-ms", "5000"]);
        wait_for_executor(port);
        let args = joined(&args, &["--cluster", url.as_str(), "--executor-wait", "2"]);
        let job = client(&args);
        std::thread::sleep(Duration::from_millis(1500));
        e.0.kill().unwrap();
        e.0.wait().unwrap();
        // counted lost after 10 s without a heartbeat, then the 2 s wait
        let (o, ran) = finish(job);
        eprintln!("{}, its executor killed after 1.5 s: exit 1 after {ran:?}", args[1]);
        one_line_error(&o, "no executor left within 2 s");
        assert!(ran < Duration::from_secs(40), "{ran:?}");
        assert!(!has_executor(port));
    }
    no_night(&night);
    assert!(!refit.exists());
}
