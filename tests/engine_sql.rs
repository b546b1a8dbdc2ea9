#![cfg(feature = "cluster")]
//! `fleetgeom sql` in-process: the table `fleet` against counts and sums
//! taken by reading each recording with our own reader; `estimates(...)`
//! against the nightly job's map run directly; the command's outputs and
//! its refusals: only queries run (a write is refused before anything is
//! read, in-process and on a cluster, and the fleet is the same bytes).

mod engine_common;

use datafusion::arrow::array::{Array, Float64Array, Int64Array, RecordBatch, StringArray};
use datafusion::arrow::compute::concat_batches;
use engine_common::{build, RUNS};
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{read_recording, scan_fleet, FleetFilter, Projection};
use fleetgeom::engine::read_only::{parse_query, plan, NotAQuery};
use fleetgeom::engine::{context, runtime, EngineError};
use fleetgeom::nightly::select::Banks;
use fleetgeom::nightly::{estimate_runs, NightlyParams};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn query(fleet: &Path, sql: &str) -> RecordBatch {
    let rt = runtime().unwrap();
    rt.block_on(async {
        let (ctx, _) = context(fleet, None, 1 << 32).await.unwrap();
        let batches = ctx.sql(sql).await.unwrap().collect().await.unwrap();
        let schema = batches[0].schema();
        concat_batches(&schema, &batches).unwrap()
    })
}

fn text<'a>(b: &'a RecordBatch, name: &str) -> Vec<&'a str> {
    let a = b
        .column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<StringArray>()
        .unwrap();
    (0..a.len()).map(|i| a.value(i)).collect()
}

fn int(b: &RecordBatch, name: &str) -> Vec<i64> {
    let a = b
        .column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<Int64Array>()
        .unwrap();
    a.values().to_vec()
}

fn float(b: &RecordBatch, name: &str) -> Vec<Option<f64>> {
    let a = b
        .column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<Float64Array>()
        .unwrap();
    (0..a.len()).map(|i| a.is_valid(i).then(|| a.value(i))).collect()
}

#[test]
fn counts_and_sums_match_the_files() {
    let f = build();
    // by reading every recording ourselves
    let mut want: BTreeMap<(String, String, String), (i64, f64, f64)> = BTreeMap::new();
    let scan = scan_fleet(&f.fleet, &FleetFilter::default()).unwrap();
    assert_eq!(scan.entries.len(), RUNS.len());
    for e in &scan.entries {
        let r = read_recording(&e.path, Projection::All).unwrap();
        let w = want
            .entry((e.line.clone(), e.date.clone(), e.vehicle.clone()))
            .or_default();
        w.0 += r.len() as i64;
        w.1 += r.speed.iter().sum::<f64>();
        w.2 = w.2.max(r.x.iter().copied().fold(f64::NEG_INFINITY, f64::max));
    }
    let b = query(
        &f.fleet,
        "SELECT line, date, vehicle, count(*) AS n, sum(speed) AS s, max(x) AS top \
         FROM fleet GROUP BY line, date, vehicle ORDER BY line, date, vehicle",
    );
    let got: Vec<(String, String, String)> = (0..b.num_rows())
        .map(|i| {
            (
                text(&b, "line")[i].into(),
                text(&b, "date")[i].into(),
                text(&b, "vehicle")[i].into(),
            )
        })
        .collect();
    assert_eq!(got, want.keys().cloned().collect::<Vec<_>>());
    for (i, (n, s, top)) in want.values().enumerate() {
        assert_eq!(int(&b, "n")[i], *n, "row {i}");
        let gs = float(&b, "s")[i].unwrap();
        assert!((gs - s).abs() <= 1e-9 * s.abs(), "row {i}: sum {gs} against {s}");
        assert_eq!(float(&b, "top")[i].unwrap(), *top, "row {i}");
    }
}

#[test]
fn estimates_are_the_nightly_map() {
    let f = build();
    let bank = Banks::load(&[f.bank.as_path()]).unwrap();
    let scan = scan_fleet(&f.fleet, &FleetFilter::default()).unwrap();
    let (runs, failed) = estimate_runs(&f.fleet, &scan.entries, &bank, &NightlyParams::default(), &CpuBackend);
    assert!(failed.is_empty(), "{failed:?}");
    assert_eq!(runs.len(), RUNS.len());
    let sql = format!(
        "SELECT line, date, vehicle, run, k, x, i_ll, i_vl, i_e, mass_kg FROM estimates('{}') ORDER BY line, date, vehicle, run, k",
        f.bank.display()
    );
    let b = query(&f.fleet, &sql);
    let n: usize = runs.iter().map(|r| r.pos.len()).sum();
    assert_eq!(b.num_rows(), n);
    let mut row = 0;
    // RunResult ids are line/date/vehicle/run, the query's order
    for r in &runs {
        let id: Vec<&str> = r.id.split('/').collect();
        for k in 0..r.pos.len() {
            let key = [
                text(&b, "line")[row],
                text(&b, "date")[row],
                text(&b, "vehicle")[row],
                text(&b, "run")[row],
            ];
            assert_eq!(key.as_slice(), id.as_slice());
            assert_eq!(int(&b, "k")[row], k as i64);
            assert_eq!(float(&b, "x")[row].unwrap().to_bits(), r.pos[k].to_bits());
            for (c, name) in ["i_ll", "i_vl", "i_e"].iter().enumerate() {
                let v = r.values[c][k];
                let got = float(&b, name)[row];
                match got {
                    None => assert!(!v.is_finite(), "{} k {k}: null where the map has {v}", r.id),
                    Some(g) => assert_eq!(g.to_bits(), v.to_bits(), "{} k {k} {name}", r.id),
                }
            }
            assert_eq!(float(&b, "mass_kg")[row].unwrap(), r.mass_kg);
            row += 1;
        }
    }
    // some samples are estimated, the warm-up is not
    let est = float(&b, "i_vl").iter().filter(|v| v.is_some()).count();
    assert!(est > n / 2 && est < n, "{est} of {n} estimated");
    // an equality filter on a key chooses the recordings
    let one = query(
        &f.fleet,
        &format!(
            "SELECT DISTINCT vehicle, line FROM estimates('{}') WHERE vehicle = 'v2' AND line = 'l1'",
            f.bank.display()
        ),
    );
    assert_eq!(one.num_rows(), 1);
    assert_eq!(text(&one, "vehicle"), ["v2"]);
}

fn fleetgeom(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_command_prints_writes_and_refuses() {
    let f = build();
    let fleet = f.fleet.to_str().unwrap();
    let sql = "SELECT vehicle, count(*) AS n FROM fleet GROUP BY vehicle ORDER BY vehicle";
    let o = fleetgeom(&["sql", "--fleet", fleet, sql]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8(o.stdout).unwrap();
    assert!(out.contains("| vehicle | n ") && out.contains("| v3 "), "{out}");
    // to CSV: counts as read by our reader
    let csv = f.root.join("n.csv");
    let o = fleetgeom(&["sql", "--fleet", fleet, "--out", csv.to_str().unwrap(), sql]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut want: BTreeMap<String, usize> = BTreeMap::new();
    for e in scan_fleet(&f.fleet, &FleetFilter::default()).unwrap().entries {
        *want.entry(e.vehicle.clone()).or_default() += read_recording(&e.path, Projection::NoTruth).unwrap().len();
    }
    let mut expected = String::from("vehicle,n\n");
    for (v, n) in &want {
        expected.push_str(&format!("{v},{n}\n"));
    }
    assert_eq!(std::fs::read_to_string(&csv).unwrap(), expected);
    // to Parquet, read back by the parquet crate's reader
    let pq = f.root.join("n.parquet");
    let o = fleetgeom(&["sql", "--fleet", fleet, "--out", pq.to_str().unwrap(), sql]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let reader =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&pq).unwrap())
            .unwrap()
            .build()
            .unwrap();
    let batches: Vec<RecordBatch> = reader.map(Result::unwrap).collect();
    let b = concat_batches(&batches[0].schema(), &batches).unwrap();
    let n: Vec<i64> = want.values().map(|n| *n as i64).collect();
    assert_eq!(int(&b, "n"), n);
    assert_eq!(text(&b, "vehicle"), want.keys().map(String::as_str).collect::<Vec<_>>());

    let fails = |args: &[&str], code: i32, needle: &str| {
        let o = fleetgeom(args);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert_eq!(o.status.code(), Some(code), "{args:?}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: one line: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    };
    fails(&["sql", "--fleet", fleet, "SELEC nonsense"], 1, "error:");
    fails(&["sql", "--fleet", fleet, "SELECT nope FROM fleet"], 1, "nope");
    fails(&["sql", "--fleet", fleet, "--out", "x.json", sql], 2, "--out");
    fails(&["sql", "--fleet", fleet, "--cluster", "http://h:1", sql], 2, "df://");
    // an input is never replaced, nor is anything written into the dataset
    let rec = scan_fleet(&f.fleet, &FleetFilter::default()).unwrap().entries[0]
        .path
        .clone();
    let before = std::fs::read(&rec).unwrap();
    fails(
        &["sql", "--fleet", fleet, "--out", rec.to_str().unwrap(), sql],
        1,
        "input",
    );
    assert_eq!(std::fs::read(&rec).unwrap(), before);
    let inside = f.fleet.join("line=l1/x.csv");
    fails(
        &["sql", "--fleet", fleet, "--out", inside.to_str().unwrap(), sql],
        1,
        "inside the input folder",
    );
    assert!(!inside.exists());
    // a one-model bank is an input too, whatever its name
    let model = f.root.join("m.csv");
    std::fs::copy(f.bank.join("m.json"), &model).unwrap();
    let before = std::fs::read(&model).unwrap();
    let est = format!("SELECT count(*) FROM estimates('{}')", model.display());
    fails(
        &["sql", "--fleet", fleet, "--out", model.to_str().unwrap(), &est],
        1,
        "input",
    );
    assert_eq!(std::fs::read(&model).unwrap(), before);
    // a scheduler that is not there: one line, at once
    let t0 = std::time::Instant::now();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    fails(
        &[
            "sql",
            "--fleet",
            fleet,
            "--cluster",
            &format!("df://127.0.0.1:{port}"),
            sql,
        ],
        1,
        "scheduler",
    );
    assert!(t0.elapsed().as_secs() < 10);
}

fn refused(sql: &str) -> String {
    match parse_query(sql) {
        Err(EngineError::NotAQuery(NotAQuery::Writes { kind })) => kind,
        other => panic!("{sql}: {other:?}"),
    }
}

#[test]
fn only_queries_parse_and_every_write_is_named() {
    for sql in [
        "SELECT 1",
        "WITH a AS (SELECT 1 AS x) SELECT x FROM a",
        "EXPLAIN SELECT * FROM fleet",
        "EXPLAIN ANALYZE SELECT count(*) FROM fleet",
        "SHOW TABLES",
        "SHOW COLUMNS FROM fleet",
        "SHOW datafusion.execution.batch_size",
        "DESCRIBE fleet",
        "SELECT 1 UNION ALL SELECT 2",
        "VALUES (1), (2)",
    ] {
        assert!(parse_query(sql).is_ok(), "{sql}: {:?}", parse_query(sql).err());
    }
    for (sql, kind) in [
        ("COPY (SELECT 1) TO '/tmp/x.parquet'", "COPY"),
        ("copy fleet to 'x.parquet'", "COPY"),
        ("INSERT INTO fleet SELECT * FROM fleet LIMIT 5", "INSERT"),
        ("EXPLAIN ANALYZE INSERT INTO fleet SELECT * FROM fleet", "INSERT"),
        ("EXPLAIN COPY (SELECT 1) TO 'x.csv'", "COPY"),
        ("CREATE TABLE t AS SELECT 1", "CREATE TABLE"),
        ("CREATE VIEW v AS SELECT 1", "CREATE VIEW"),
        (
            "CREATE EXTERNAL TABLE t STORED AS CSV LOCATION 'x.csv'",
            "CREATE EXTERNAL TABLE",
        ),
        ("DROP TABLE fleet", "DROP"),
        ("DELETE FROM fleet", "DELETE"),
        ("UPDATE fleet SET x = 1", "UPDATE"),
        ("SET datafusion.execution.batch_size = 1", "SET"),
        ("RESET datafusion.execution.batch_size", "RESET"),
        ("SELECT 1 INTO t", "SELECT INTO"),
        ("SELECT 1; INSERT INTO fleet SELECT * FROM fleet", "INSERT"),
        ("SELECT 1; COPY (SELECT 1) TO 'x.csv'; SELECT 2", "COPY"),
    ] {
        assert_eq!(refused(sql), kind, "{sql}");
    }
    assert!(matches!(
        parse_query("SELECT 1; SELECT 2"),
        Err(EngineError::NotAQuery(NotAQuery::Several(2)))
    ));
    assert!(matches!(
        parse_query(" ; "),
        Err(EngineError::NotAQuery(NotAQuery::Empty))
    ));
    assert!(matches!(parse_query("SELEC nonsense"), Err(EngineError::Query(_))));
}

/// Every file under `dir` (links not followed), relative path -> bytes.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let e = e.unwrap();
            let p = e.path();
            if e.file_type().unwrap().is_dir() {
                todo.push(p);
            } else {
                out.insert(p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn writes_are_refused_before_anything_runs_and_change_nothing() {
    let f = build();
    let fleet = f.fleet.to_str().unwrap();
    let rec = scan_fleet(&f.fleet, &FleetFilter::default()).unwrap().entries[0]
        .path
        .clone();
    let (fleet_before, bank_before) = (snapshot(&f.fleet), snapshot(&f.bank));
    let rec_s = rec.display().to_string();
    let evil = f.fleet.join("line=l1/evil.parquet").display().to_string();
    let writes = [
        (format!("COPY (SELECT * FROM fleet LIMIT 3) TO '{rec_s}'"), "COPY"),
        (format!("COPY (SELECT * FROM fleet LIMIT 3) TO '{evil}'"), "COPY"),
        (format!("COPY fleet TO '{evil}' STORED AS PARQUET"), "COPY"),
        ("INSERT INTO fleet SELECT * FROM fleet LIMIT 5".to_string(), "INSERT"),
        (
            "EXPLAIN ANALYZE INSERT INTO fleet SELECT * FROM fleet LIMIT 5".to_string(),
            "INSERT",
        ),
        (
            format!("CREATE EXTERNAL TABLE t STORED AS CSV LOCATION '{evil}'"),
            "CREATE EXTERNAL TABLE",
        ),
        ("CREATE TABLE t AS SELECT * FROM fleet".to_string(), "CREATE TABLE"),
        ("SET datafusion.execution.target_partitions = 1".to_string(), "SET"),
        ("DELETE FROM fleet".to_string(), "DELETE"),
        (format!("SELECT 1; COPY (SELECT 1) TO '{evil}'"), "COPY"),
    ];
    // the same refusal in-process and with --cluster: a cluster that is
    // not there (port 1) is never asked, so a refusal cannot be its error
    for cluster in [None, Some("df://127.0.0.1:1")] {
        for (sql, kind) in &writes {
            let mut args = vec!["sql", "--fleet", fleet];
            if let Some(c) = cluster {
                args.extend(["--cluster", c]);
            }
            args.push(sql);
            let o = fleetgeom(&args);
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{sql} ({cluster:?}): {err}");
            assert_eq!(err.trim_end().lines().count(), 1, "{sql}: {err}");
            assert!(
                err.contains("only queries run") && err.contains(&format!("; {kind} is refused")),
                "{sql}: {err}"
            );
            assert!(o.stdout.is_empty(), "{sql}");
        }
    }
    assert!(snapshot(&f.fleet) == fleet_before, "the fleet changed");
    assert!(snapshot(&f.bank) == bank_before, "the bank changed");
    // what only reads still runs, with --cluster too when there is one
    let o = fleetgeom(&["sql", "--fleet", fleet, "EXPLAIN SELECT count(*) FROM fleet"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = fleetgeom(&["sql", "--fleet", fleet, "DESCRIBE fleet"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("vehicle"), "{o:?}");

    // the second check: a write that reached planning (here, past the
    // parsed check) is refused by the plan's, and writes nothing
    let rt = runtime().unwrap();
    for sql in [
        "INSERT INTO fleet SELECT * FROM fleet LIMIT 5".to_string(),
        format!("COPY (SELECT * FROM fleet LIMIT 3) TO '{evil}'"),
        "CREATE VIEW v AS SELECT * FROM fleet".to_string(),
    ] {
        let statement = datafusion::sql::parser::DFParser::parse_sql(&sql)
            .unwrap()
            .pop_front()
            .unwrap();
        let got = rt.block_on(async {
            let (ctx, _) = context(&f.fleet, None, 1 << 32).await.unwrap();
            plan(&ctx, statement).await.map(|_| ())
        });
        match got {
            Err(EngineError::NotAQuery(NotAQuery::Writes { kind })) => {
                assert!(kind.starts_with("a plan with D"), "{sql}: {kind}")
            }
            other => panic!("{sql}: {other:?}"),
        }
    }
    assert!(snapshot(&f.fleet) == fleet_before, "the fleet changed");
}

#[test]
fn the_out_file_is_never_an_input_a_special_file_or_in_the_fleet() {
    let f = build();
    let fleet = f.fleet.to_str().unwrap();
    let sql = "SELECT vehicle, count(*) AS n FROM fleet GROUP BY vehicle";
    let before = snapshot(&f.fleet);
    let fails = |out: &Path, query: &str, needle: &str| {
        let o = fleetgeom(&["sql", "--fleet", fleet, "--out", out.to_str().unwrap(), query]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{}: {err}", out.display());
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(err.contains(needle), "{}: {err}", out.display());
    };
    // a folder and a named pipe are never replaced (a pipe would block a reader)
    let folder = f.root.join("rows.csv");
    std::fs::create_dir(&folder).unwrap();
    fails(&folder, sql, "not a regular file");
    assert!(folder.is_dir());
    let fifo = f.root.join("rows.parquet");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    fails(&fifo, sql, "not a regular file");
    use std::os::unix::fs::FileTypeExt;
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
    // the fleet folder's own files, by another spelling, and a new file in it
    let rec = scan_fleet(&f.fleet, &FleetFilter::default()).unwrap().entries[0]
        .path
        .clone();
    let rel = rec.strip_prefix(&f.root).unwrap();
    let dotted = f.root.join("fleet/../").join(rel);
    fails(&dotted, sql, "input");
    fails(&f.fleet.join("line=l2/new.csv"), sql, "inside the input folder");
    fails(&f.fleet.join("tracks/t.csv"), sql, "inside the input folder");
    assert!(snapshot(&f.fleet) == before, "the fleet changed");
}
