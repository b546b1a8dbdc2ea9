#![cfg(feature = "cluster")]
//! `fleetgeom sql` in-process: the table `fleet` against counts and sums
//! taken by reading each recording with our own reader; `estimates(...)`
//! against the nightly job's map run directly; the command's outputs and
//! its refusals.

mod engine_common;

use datafusion::arrow::array::{Array, Float64Array, Int64Array, RecordBatch, StringArray};
use datafusion::arrow::compute::concat_batches;
use engine_common::{build, RUNS};
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{read_recording, scan_fleet, FleetFilter, Projection};
use fleetgeom::engine::{context, runtime};
use fleetgeom::nightly::select::Banks;
use fleetgeom::nightly::{estimate_runs, NightlyParams};
use std::collections::BTreeMap;
use std::path::Path;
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
        "fleet folder",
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
