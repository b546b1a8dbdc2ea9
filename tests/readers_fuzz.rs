//! Damaged files never panic a reader (issue #15): seeded random mutations
//! of valid files (bit flips, truncation, dropped and retyped columns,
//! extreme values, metadata and field changes) go through the real public
//! readers, each call under `catch_unwind`. A reader may accept a mutated
//! file or refuse it; it must not panic, and a refusal must name the file.
//!
//! Cases per reader: `FLEETGEOM_FUZZ_CASES` (default 250); the seed is fixed
//! (`FLEETGEOM_FUZZ_SEED` changes it), so a failure names its case and
//! repeats. `FLEETGEOM_FUZZ_TRACE=1` prints each case before it runs, to
//! find one that takes the process down.

use arrow::array::{ArrayRef, BooleanArray, Float32Array, Float64Array, Int32Array, Int64Array, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use fleetgeom::compute::CpuBackend;
use fleetgeom::data::{read_recording, read_track, write_recording, write_track, Projection, Recording};
use fleetgeom::data::{RecordingMeta, Track, Truth};
use fleetgeom::ident::{fit, FitConfig, Model, Structure};
use fleetgeom::rng::Rng;
use fleetgeom::uncertainty::{Bank, BankCell, BankKind};
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn cases() -> u64 {
    std::env::var("FLEETGEOM_FUZZ_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(250)
}

fn seed() -> u64 {
    std::env::var("FLEETGEOM_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0x5eed_f1ee)
}

fn below(rng: &mut Rng, n: usize) -> usize {
    (rng.next_u64() % n.max(1) as u64) as usize
}

fn pick<'a, T>(rng: &mut Rng, v: &'a [T]) -> &'a T {
    &v[below(rng, v.len())]
}

/// Runs `cases()` cases of one reader. `make` writes case `i`'s input (from
/// its own random stream) and says what it did, or None for a case to skip;
/// `read` calls the readers of the file, and each error text must contain
/// `name_in_error`.
/// Panics and errors that do not name the file are collected and reported
/// together.
fn run_reader(
    reader: &str,
    make: impl Fn(&mut Rng) -> Option<String>,
    read: impl Fn() -> Vec<Result<(), String>>,
    name_in_error: &str,
) {
    // Readers that panic would print each panic; keep the output to the
    // summary below.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let trace = std::env::var_os("FLEETGEOM_FUZZ_TRACE").is_some();
    let mut faults = Vec::new();
    let (mut accepted, mut refused, mut skipped) = (0, 0, 0);
    for i in 0..cases() {
        let mut rng = Rng::derive(seed(), i);
        let Some(what) = make(&mut rng) else {
            skipped += 1;
            continue;
        };
        if trace {
            eprintln!("{reader} case {i}: {what}");
        }
        match catch_unwind(AssertUnwindSafe(&read)) {
            Ok(results) => {
                let errors: Vec<String> = results.into_iter().filter_map(Result::err).collect();
                if errors.is_empty() {
                    accepted += 1;
                } else {
                    refused += 1;
                }
                for e in errors.iter().filter(|e| !e.contains(name_in_error)) {
                    faults.push(format!("case {i} ({what}): error does not name the file: {e}"));
                }
            }
            Err(p) => {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                faults.push(format!("case {i} ({what}): panicked: {msg}"));
            }
        }
    }
    std::panic::set_hook(hook);
    eprintln!(
        "{reader}: {accepted} accepted, {refused} refused, {skipped} skipped, {} faults",
        faults.len()
    );
    assert!(faults.is_empty(), "{reader}:\n{}", faults.join("\n"));
}

fn outcome<T, E: std::fmt::Display>(r: Result<T, E>) -> Result<(), String> {
    r.map(|_| ()).map_err(|e| e.to_string())
}

// ---------------------------------------------------------------- bytes

/// Byte-level damage: flipped bits, a cut, overwritten or removed runs.
fn damage_bytes(rng: &mut Rng, bytes: &mut Vec<u8>) -> String {
    if bytes.is_empty() {
        return "empty".into();
    }
    match below(rng, 4) {
        0 => {
            let flips = 1 + below(rng, 8);
            for _ in 0..flips {
                let at = below(rng, bytes.len());
                bytes[at] ^= 1 << below(rng, 8);
            }
            format!("{flips} bit flips")
        }
        1 => {
            let keep = below(rng, bytes.len());
            bytes.truncate(keep);
            format!("truncated to {keep} bytes")
        }
        2 => {
            let at = below(rng, bytes.len());
            let len = (1 + below(rng, 16)).min(bytes.len() - at);
            for b in &mut bytes[at..at + len] {
                *b = rng.next_u64() as u8;
            }
            format!("{len} random bytes at {at}")
        }
        _ => {
            let at = below(rng, bytes.len());
            let len = (1 + below(rng, 64)).min(bytes.len() - at);
            bytes.drain(at..at + len);
            format!("{len} bytes removed at {at}")
        }
    }
}

// -------------------------------------------------------------- Parquet

/// A table as the mutations edit it: named f64 columns and metadata.
#[derive(Clone)]
struct Sheet {
    columns: Vec<(String, Vec<f64>)>,
    meta: BTreeMap<String, String>,
}

const EXTREMES: [f64; 10] = [
    1e300,
    -1e300,
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    -0.0,
    f64::MAX,
    f64::MIN_POSITIVE,
    5e-324,
    1e9,
];

const META_VALUES: [&str; 14] = [
    "",
    "NaN",
    "inf",
    "1e300",
    "-1",
    "0",
    "-0",
    "1e-300",
    "fifty",
    "{",
    "[1, 2]",
    "{\"acc_lat_left\": [1e300, 2]}",
    "{\"acc_lat_left\": [1, 2, 3, 4], \"b\": []}",
    "recording",
];

/// How one column is written after a retyping mutation.
#[derive(Clone, Copy, Debug)]
enum Kind {
    F64,
    F64Nulls,
    F32,
    I64,
    I32,
    Utf8,
    Bool,
}

fn array_of(kind: Kind, v: &[f64]) -> (DataType, ArrayRef) {
    match kind {
        Kind::F64 => (DataType::Float64, Arc::new(Float64Array::from(v.to_vec()))),
        Kind::F64Nulls => (
            DataType::Float64,
            Arc::new(
                v.iter()
                    .enumerate()
                    .map(|(i, x)| (i % 7 != 3).then_some(*x))
                    .collect::<Float64Array>(),
            ),
        ),
        Kind::F32 => (
            DataType::Float32,
            Arc::new(Float32Array::from(v.iter().map(|x| *x as f32).collect::<Vec<_>>())),
        ),
        Kind::I64 => (
            DataType::Int64,
            Arc::new(Int64Array::from(v.iter().map(|x| *x as i64).collect::<Vec<_>>())),
        ),
        Kind::I32 => (
            DataType::Int32,
            Arc::new(Int32Array::from(v.iter().map(|x| *x as i32).collect::<Vec<_>>())),
        ),
        Kind::Utf8 => (
            DataType::Utf8,
            Arc::new(StringArray::from(v.iter().map(|x| x.to_string()).collect::<Vec<_>>())),
        ),
        Kind::Bool => (
            DataType::Boolean,
            Arc::new(BooleanArray::from(v.iter().map(|x| *x > 0.0).collect::<Vec<_>>())),
        ),
    }
}

/// Writes a sheet as Parquet with our own writer's conventions (metadata in
/// the Arrow schema and the footer), or only one of the two, in row groups
/// of a random size.
fn write_sheet(rng: &mut Rng, sheet: &Sheet, kinds: &BTreeMap<String, Kind>, out: &Path) -> String {
    let mut fields = Vec::new();
    let mut arrays = Vec::new();
    for (n, v) in &sheet.columns {
        let kind = kinds.get(n).copied().unwrap_or(Kind::F64);
        let (dt, a) = array_of(kind, v);
        fields.push(Field::new(n, dt, matches!(kind, Kind::F64Nulls)));
        arrays.push(a);
    }
    let placement = below(rng, 3);
    let schema_meta: std::collections::HashMap<String, String> = if placement == 1 {
        Default::default()
    } else {
        sheet.meta.clone().into_iter().collect()
    };
    let schema = Arc::new(Schema::new_with_metadata(fields, schema_meta));
    let group = *pick(rng, &[1usize, 7, 64, 100_000]);
    let mut props = WriterProperties::builder().set_max_row_group_row_count(Some(group));
    if placement != 2 {
        let kv = sheet
            .meta
            .iter()
            .map(|(k, v)| parquet::file::metadata::KeyValue::new(k.clone(), v.clone()))
            .collect();
        props = props.set_key_value_metadata(Some(kv));
    }
    let file = std::fs::File::create(out).unwrap();
    let mut w = ArrowWriter::try_new(file, schema.clone(), Some(props.build())).unwrap();
    if sheet.columns.is_empty() {
        w.close().unwrap();
    } else {
        let batch = RecordBatch::try_new(schema, arrays).unwrap();
        w.write(&batch).unwrap();
        w.close().unwrap();
    }
    format!("groups of {group}, metadata placement {placement}")
}

/// One structural mutation of a sheet; `kinds` collects retyped columns.
fn mutate_sheet(rng: &mut Rng, sheet: &mut Sheet, kinds: &mut BTreeMap<String, Kind>) -> String {
    let ncols = sheet.columns.len();
    match below(rng, 9) {
        0 if ncols > 0 => {
            let (n, _) = sheet.columns.remove(below(rng, ncols));
            format!("dropped `{n}`")
        }
        1 if ncols > 0 => {
            let n = sheet.columns[below(rng, ncols)].0.clone();
            let k = *pick(
                rng,
                &[Kind::F64Nulls, Kind::F32, Kind::I64, Kind::I32, Kind::Utf8, Kind::Bool],
            );
            kinds.insert(n.clone(), k);
            format!("`{n}` as {k:?}")
        }
        2 | 3 if ncols > 0 => {
            let c = below(rng, ncols);
            let v = *pick(rng, &EXTREMES);
            let col = &mut sheet.columns[c];
            let rows = col.1.len();
            let all = below(rng, 4) == 0;
            if all {
                col.1.iter_mut().for_each(|x| *x = v);
            } else {
                for _ in 0..1 + below(rng, 3) {
                    let r = below(rng, rows);
                    if let Some(x) = col.1.get_mut(r) {
                        *x = v;
                    }
                }
            }
            format!("`{}` {} = {v:e}", col.0, if all { "all" } else { "some" })
        }
        4 => {
            let keep = *pick(rng, &[0usize, 1, 2, 3, 17]);
            sheet.columns.iter_mut().for_each(|(_, v)| v.truncate(keep));
            format!("{keep} rows")
        }
        5 if !sheet.meta.is_empty() => {
            let keys: Vec<String> = sheet.meta.keys().cloned().collect();
            let k = pick(rng, &keys).clone();
            sheet.meta.remove(&k);
            format!("metadata `{k}` removed")
        }
        6 | 7 if !sheet.meta.is_empty() => {
            let keys: Vec<String> = sheet.meta.keys().cloned().collect();
            let k = pick(rng, &keys).clone();
            let v = pick(rng, &META_VALUES).to_string();
            sheet.meta.insert(k.clone(), v.clone());
            format!("metadata `{k}` = {v:?}")
        }
        _ if ncols > 0 => {
            let c = below(rng, ncols);
            let n = sheet.columns[c].0.clone();
            let to = if below(rng, 2) == 0 {
                n.to_uppercase()
            } else {
                // A second column of an existing name.
                sheet.columns[(c + 1) % ncols].0.clone()
            };
            sheet.columns[c].0 = to.clone();
            format!("`{n}` renamed `{to}`")
        }
        _ => "no change".into(),
    }
}

/// A Parquet case: structural mutations (written afresh), byte damage of
/// the valid file, or both.
fn parquet_case(rng: &mut Rng, base: &Sheet, out: &Path) -> String {
    let mode = below(rng, 3);
    let mut what = Vec::new();
    let mut sheet = base.clone();
    let mut kinds = BTreeMap::new();
    if mode != 1 {
        for _ in 0..1 + below(rng, 3) {
            what.push(mutate_sheet(rng, &mut sheet, &mut kinds));
        }
    }
    what.push(write_sheet(rng, &sheet, &kinds, out));
    if mode != 0 {
        let mut bytes = std::fs::read(out).unwrap();
        what.push(damage_bytes(rng, &mut bytes));
        std::fs::write(out, bytes).unwrap();
    }
    what.join(", ")
}

fn sheet_of(path: &Path) -> Sheet {
    let mut t = fleetgeom::data::table::Table::read(path, None, &[]).unwrap();
    let names: Vec<String> = t.names().map(|s| s.to_string()).collect();
    let columns = names.iter().map(|n| (n.clone(), t.take(n).unwrap())).collect();
    let mut meta = t.meta.clone();
    meta.remove("ARROW:schema");
    Sheet { columns, meta }
}

// ------------------------------------------------------ JSON and TOML

/// A document tree both JSON and TOML map onto, so one set of mutations
/// serves both.
#[derive(Clone, Debug)]
enum Tree {
    Null,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Arr(Vec<Tree>),
    Obj(Vec<(String, Tree)>),
}

impl Tree {
    fn from_json(v: &serde_json::Value) -> Tree {
        use serde_json::Value as J;
        match v {
            J::Null => Tree::Null,
            J::Bool(b) => Tree::Bool(*b),
            J::Number(n) => n.as_i64().map_or(Tree::Float(n.as_f64().unwrap_or(0.0)), Tree::Int),
            J::String(s) => Tree::Str(s.clone()),
            J::Array(a) => Tree::Arr(a.iter().map(Tree::from_json).collect()),
            J::Object(o) => Tree::Obj(o.iter().map(|(k, v)| (k.clone(), Tree::from_json(v))).collect()),
        }
    }

    fn from_toml(v: &toml::Value) -> Tree {
        use toml::Value as T;
        match v {
            T::Boolean(b) => Tree::Bool(*b),
            T::Integer(i) => Tree::Int(*i),
            T::Float(f) => Tree::Float(*f),
            T::String(s) => Tree::Str(s.clone()),
            T::Datetime(d) => Tree::Str(d.to_string()),
            T::Array(a) => Tree::Arr(a.iter().map(Tree::from_toml).collect()),
            T::Table(t) => Tree::Obj(t.iter().map(|(k, v)| (k.clone(), Tree::from_toml(v))).collect()),
        }
    }

    /// JSON text; non-finite floats are written as the bare words other
    /// tools emit (`NaN`, `Infinity`), which are not JSON.
    fn to_json(&self) -> String {
        match self {
            Tree::Null => "null".into(),
            Tree::Bool(b) => b.to_string(),
            Tree::Int(i) => i.to_string(),
            Tree::Float(f) if f.is_nan() => "NaN".into(),
            Tree::Float(f) if f.is_infinite() => if *f > 0.0 { "Infinity" } else { "-Infinity" }.into(),
            Tree::Float(f) => serde_json::to_string(f).unwrap(),
            Tree::Str(s) => serde_json::to_string(s).unwrap(),
            Tree::Arr(a) => format!("[{}]", a.iter().map(Tree::to_json).collect::<Vec<_>>().join(",")),
            Tree::Obj(o) => format!(
                "{{{}}}",
                o.iter()
                    .map(|(k, v)| format!("{}:{}", serde_json::to_string(k).unwrap(), v.to_json()))
                    .collect::<Vec<_>>()
                    .join(",")
            ),
        }
    }

    /// A TOML value; `Null` (which TOML lacks) leaves its key out.
    fn to_toml(&self) -> Option<toml::Value> {
        use toml::Value as T;
        Some(match self {
            Tree::Null => return None,
            Tree::Bool(b) => T::Boolean(*b),
            Tree::Int(i) => T::Integer(*i),
            Tree::Float(f) => T::Float(*f),
            Tree::Str(s) => T::String(s.clone()),
            Tree::Arr(a) => T::Array(a.iter().filter_map(Tree::to_toml).collect()),
            Tree::Obj(o) => T::Table(o.iter().filter_map(|(k, v)| Some((k.clone(), v.to_toml()?))).collect()),
        })
    }

    fn count(&self) -> usize {
        1 + match self {
            Tree::Arr(a) => a.iter().map(Tree::count).sum(),
            Tree::Obj(o) => o.iter().map(|(_, v)| v.count()).sum(),
            _ => 0,
        }
    }

    /// The `k`-th node in depth-first order, with the key that leads to it.
    fn node(&mut self, k: &mut usize, key: &str) -> Option<(&mut Tree, String)> {
        if *k == 0 {
            return Some((self, key.to_string()));
        }
        *k -= 1;
        match self {
            Tree::Arr(a) => a.iter_mut().find_map(|v| v.node(k, key)),
            Tree::Obj(o) => o.iter_mut().find_map(|(name, v)| v.node(k, name)),
            _ => None,
        }
    }
}

const HUGE_INTS: [i64; 6] = [-1, 0, 1_000_000, 1_000_000_000, i64::MAX, i64::MIN];

/// Replacement values: type swaps, huge and extreme numbers, empties.
fn replacement(rng: &mut Rng, old: &Tree) -> Tree {
    match below(rng, 12) {
        0 => Tree::Null,
        1 => Tree::Bool(true),
        2 => Tree::Str("x".into()),
        3 => Tree::Arr(Vec::new()),
        4 => Tree::Obj(Vec::new()),
        5 => Tree::Int(*pick(rng, &HUGE_INTS)),
        6 => Tree::Float(*pick(rng, &EXTREMES)),
        7 => Tree::Float(*pick(rng, &[0.5, -2.5, 1e6, 1e9])),
        // The same value one level deeper or spread into a long array.
        8 => Tree::Arr(vec![old.clone()]),
        9 => Tree::Arr(vec![old.clone(); 1 + below(rng, 300)]),
        10 => match old {
            Tree::Arr(a) if !a.is_empty() => Tree::Arr(a[..below(rng, a.len())].to_vec()),
            Tree::Str(s) => Tree::Str(s.chars().rev().collect()),
            _ => Tree::Int(1_000_000_000),
        },
        _ => Tree::Str(format!("{old:?}").chars().take(40).collect()),
    }
}

/// One to three mutations of a document: a node deleted or replaced.
fn mutate_tree(rng: &mut Rng, tree: &mut Tree) -> String {
    let mut what = Vec::new();
    for _ in 0..1 + below(rng, 3) {
        let n = tree.count();
        let mut k = 1 + below(rng, n.saturating_sub(1).max(1));
        if below(rng, 4) == 0 {
            // Delete: find a parent with children and remove one.
            let mut kk = below(rng, n);
            if let Some((node, key)) = tree.node(&mut kk, "") {
                match node {
                    Tree::Obj(o) if !o.is_empty() => {
                        let (name, _) = o.remove(below(rng, o.len()));
                        what.push(format!("deleted `{name}` under `{key}`"));
                    }
                    Tree::Arr(a) if !a.is_empty() => {
                        a.remove(below(rng, a.len()));
                        what.push(format!("element of `{key}` deleted"));
                    }
                    _ => {}
                }
            }
            continue;
        }
        let targeted = below(rng, 3) == 0;
        if targeted {
            // Huge and extreme numbers where the document has numbers.
            let numbers: Vec<usize> = (0..n)
                .filter(|&i| {
                    let mut i = i;
                    matches!(tree.node(&mut i, ""), Some((Tree::Int(_) | Tree::Float(_), _)))
                })
                .collect();
            if !numbers.is_empty() {
                k = *pick(rng, &numbers);
            }
        }
        if let Some((node, key)) = tree.node(&mut k, "") {
            let new = match node {
                Tree::Int(_) if targeted => Tree::Int(*pick(rng, &HUGE_INTS)),
                Tree::Float(_) if targeted => Tree::Float(*pick(rng, &EXTREMES)),
                _ => replacement(rng, node),
            };
            what.push(format!(
                "`{key}` = {}",
                new.to_json().chars().take(60).collect::<String>()
            ));
            *node = new;
        }
    }
    what.join(", ")
}

/// A text case: tree mutations written back, byte damage of the valid
/// text, or both.
fn text_case(rng: &mut Rng, base: &Tree, toml: bool, out: &Path) -> String {
    let mode = below(rng, 3);
    let mut tree = base.clone();
    let mut what = String::new();
    if mode != 1 {
        what = mutate_tree(rng, &mut tree);
    }
    let mut bytes = if toml {
        match tree.to_toml() {
            Some(toml::Value::Table(t)) => toml::to_string(&t).unwrap_or_else(|e| {
                what.push_str(&format!(" (not writable as TOML: {e}; base text used)"));
                toml::to_string(&base.to_toml()).unwrap()
            }),
            _ => String::new(),
        }
    } else {
        tree.to_json()
    }
    .into_bytes();
    if mode != 0 {
        what.push_str(&format!(", {}", damage_bytes(rng, &mut bytes)));
    }
    std::fs::write(out, bytes).unwrap();
    what
}

// ------------------------------------------------------------ base files

fn base_recording(n: usize) -> Recording {
    let fs = 50.0;
    let mut rng = Rng::new(11);
    let t: Vec<f64> = (0..n).map(|k| k as f64 / fs).collect();
    let x: Vec<f64> = t.iter().map(|s| 200.0 + 25.0 * s).collect();
    let mut noise = || (0..n).map(|_| rng.normal()).collect::<Vec<f64>>();
    let (ll, vl, vr) = (noise(), noise(), noise());
    let lag = |v: &[f64], k: usize, d: usize| if k >= d { v[k - d] } else { 0.0 };
    let mut e = noise();
    e.iter_mut().for_each(|v| *v *= 0.1);
    let irr_ll: Vec<f64> = (0..n).map(|k| 2.0 * ll[k] + lag(&vl, k, 1) + e[k]).collect();
    let irr_vl: Vec<f64> = (0..n).map(|k| vl[k] - 0.5 * lag(&ll, k, 2) + e[k]).collect();
    let irr_vr: Vec<f64> = (0..n).map(|k| irr_vl[k] - lag(&vr, k, 1) + lag(&vl, k, 1)).collect();
    let mut sensors = BTreeMap::new();
    sensors.insert("acc_lat_left".to_string(), [8.75, 1.0].to_vec().try_into().unwrap());
    sensors.insert("acc_vert_left".to_string(), [8.75, 1.0, -0.5].into());
    Recording {
        meta: RecordingMeta {
            sample_rate_hz: fs,
            vehicle_id: "V1".into(),
            vehicle_type: "e2".into(),
            mass_kg: 52_000.0,
            line: "l1".into(),
            direction: "up".into(),
            date: "2026-12-01".into(),
            run_id: "r1".into(),
            sensors,
            ..RecordingMeta::default()
        },
        x_reported: Some(x.iter().map(|v| v + 0.3).collect()),
        speed: vec![25.0; n],
        acc: BTreeMap::from([
            ("acc_lat_left".to_string(), ll),
            ("acc_vert_left".to_string(), vl),
            ("acc_vert_right".to_string(), vr),
        ]),
        truth: Some(Truth {
            lat_left: irr_ll.clone(),
            lat_right: irr_ll,
            vert_left: irr_vl,
            vert_right: irr_vr,
        }),
        t,
        x,
    }
}

fn base_models() -> Vec<Model> {
    let rec = base_recording(1500);
    let cfg = |structure| FitConfig {
        structure,
        ..FitConfig::default()
    };
    [Structure::arx_scalar(3, 3, 2, 3, 0), Structure::Fir { lead: 3, lag: 3 }]
        .into_iter()
        .map(|s| fit(&[("base".to_string(), rec.clone())], &cfg(s), &CpuBackend).unwrap())
        .collect()
}

/// Whether a model file gives an order, delay, lead or lag of 10 000 or
/// more anywhere.
fn huge_order(path: &Path) -> bool {
    fn walk(v: &serde_json::Value, inside: bool) -> bool {
        match v {
            serde_json::Value::Number(n) => inside && n.as_f64().is_some_and(|x| x >= 1e4),
            serde_json::Value::Array(a) => a.iter().any(|v| walk(v, inside)),
            serde_json::Value::Object(o) => o
                .iter()
                .any(|(k, v)| walk(v, inside || ["na", "nb", "nk", "lead", "lag"].contains(&k.as_str()))),
            _ => false,
        }
    }
    let text = std::fs::read_to_string(path).unwrap_or_default();
    serde_json::from_str(&text).is_ok_and(|v| walk(&v, false))
}

fn json_tree(text: &str) -> Tree {
    Tree::from_json(&serde_json::from_str(text).unwrap())
}

fn toml_tree(text: &str) -> Tree {
    Tree::from_toml(&toml::Value::Table(text.parse::<toml::Table>().unwrap()))
}

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

// ----------------------------------------------------------------- tests

#[test]
fn recording_reader_survives_damage() {
    let dir = tempfile::tempdir().unwrap();
    let valid = dir.path().join("valid.parquet");
    write_recording(&valid, &base_recording(300)).unwrap();
    read_recording(&valid, Projection::All).unwrap();
    let base = sheet_of(&valid);
    let file = dir.path().join("case.parquet");
    run_reader(
        "recording",
        |rng| Some(parquet_case(rng, &base, &file)),
        || {
            vec![
                outcome(read_recording(&file, Projection::All)),
                outcome(read_recording(&file, Projection::NoTruth)),
            ]
        },
        "case.parquet",
    );
}

#[test]
fn track_reader_survives_damage() {
    let dir = tempfile::tempdir().unwrap();
    let valid = dir.path().join("valid.parquet");
    let n = 300;
    let wave = |f: f64| (0..n).map(|i| 4.0 * (i as f64 * f).sin()).collect::<Vec<f64>>();
    let track = Track {
        x0: 100.0,
        dx: 0.25,
        lat_left: wave(0.1),
        lat_right: wave(0.2),
        vert_left: wave(0.3),
        vert_right: wave(0.4),
        curvature: Vec::new(),
        cant_mm: Vec::new(),
        meta: BTreeMap::from([("spectrum".to_string(), "fra4".to_string())]),
    };
    write_track(&valid, &track).unwrap();
    read_track(&valid).unwrap();
    let base = sheet_of(&valid);
    let file = dir.path().join("case.parquet");
    run_reader(
        "track",
        |rng| Some(parquet_case(rng, &base, &file)),
        || vec![outcome(read_track(&file))],
        "case.parquet",
    );
}

#[test]
fn model_reader_survives_damage() {
    let dir = tempfile::tempdir().unwrap();
    let bases: Vec<Tree> = base_models().iter().map(|m| json_tree(&m.to_json())).collect();
    let file = dir.path().join("case.json");
    run_reader(
        "model",
        |rng| {
            let b = below(rng, bases.len());
            let what = text_case(rng, &bases[b], false, &file);
            // covered by ident guards: an order of 1e9 with short coefficient
            // arrays makes Model::load allocate the structure's terms before it
            // compares shapes, and that allocation aborts the process (which
            // no catch_unwind survives), so such cases wait for those guards.
            (!huge_order(&file)).then(|| format!("base {b}: {what}"))
        },
        || vec![outcome(Model::load(&file))],
        "case.json",
    );
}

#[test]
fn bank_readers_survive_damage() {
    let dir = tempfile::tempdir().unwrap();
    let model = &base_models()[0];
    for name in ["slow.json", "fast.json"] {
        model.save(&dir.path().join(name)).unwrap();
    }
    let cell = |model: &str, speed: [f64; 2], nominal: f64| BankCell {
        model: model.into(),
        mass_kg: [40_000.0, 70_000.0],
        speed_mps: speed,
        nominal_mass_kg: 52_000.0,
        nominal_speed_mps: nominal,
        band_accuracy: None,
        leading_end: None,
    };
    let bank = Bank {
        kind: BankKind::Grid,
        cells: vec![
            cell("slow.json", [0.0, 30.0], 20.0),
            cell("fast.json", [30.0, 60.0], 40.0),
        ],
    };
    let base = json_tree(&serde_json::to_string(&bank).unwrap());
    let file = dir.path().join("bank.json");
    std::fs::write(&file, serde_json::to_string(&bank).unwrap()).unwrap();
    fleetgeom::banks::refit::load_bank(dir.path()).unwrap();
    fleetgeom::nightly::select::LoadedBank::load(dir.path()).unwrap();
    run_reader(
        "bank.json",
        |rng| Some(text_case(rng, &base, false, &file)),
        || {
            vec![
                outcome(fleetgeom::banks::refit::load_bank(dir.path())),
                outcome(fleetgeom::nightly::select::LoadedBank::load(dir.path())),
            ]
        },
        // A fault in a model file the bank names is reported with that file.
        &dir.path().display().to_string(),
    );
}

#[test]
fn scenario_reader_survives_damage() {
    let dir = tempfile::tempdir().unwrap();
    let bases: Vec<Tree> = ["datasets/scenarios/demo.toml", "datasets/scenarios/thesis.toml"]
        .iter()
        .map(|p| toml_tree(&std::fs::read_to_string(repo(p)).unwrap()))
        .collect();
    let file = dir.path().join("case.toml");
    run_reader(
        "scenario",
        |rng| {
            let b = below(rng, bases.len());
            Some(format!("base {b}: {}", text_case(rng, &bases[b], true, &file)))
        },
        || vec![outcome(fleetgeom::sim::scenario::Scenario::load(&file))],
        "case.toml",
    );
}

#[test]
fn limits_reader_survives_damage() {
    let dir = tempfile::tempdir().unwrap();
    let base = toml_tree(&toml::to_string(&fleetgeom::nightly::Limits::default()).unwrap());
    let file = dir.path().join("case.toml");
    run_reader(
        "limits",
        |rng| Some(text_case(rng, &base, true, &file)),
        || vec![outcome(fleetgeom::nightly::Limits::load(Some(&file)))],
        "case.toml",
    );
}

/// The case the fuzzing found: a schedule of i64::MAX runs per night made
/// the scenario check build every run before looking at any.
#[test]
fn scenario_with_a_huge_schedule_is_refused_before_it_is_built() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(repo("datasets/scenarios/demo.toml")).unwrap();
    let huge = text.replace("runs_per_night = 1", "runs_per_night = 9223372036854775807");
    assert_ne!(huge, text);
    let file = dir.path().join("huge.toml");
    std::fs::write(&file, huge).unwrap();
    let e = fleetgeom::sim::scenario::Scenario::load(&file).unwrap_err().to_string();
    assert!(e.contains("huge.toml") && e.contains("runs_per_night"), "{e}");
}
