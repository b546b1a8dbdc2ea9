//! The refit's Gram pass as DataFusion plans: the table function
//! `gram_states('BANK' [, holdout [, seed]])` gives every recording's part
//! of every cell's lagged sums (`banks::refit::run_sums`), one task per
//! recording, and the aggregate `merge_grams(ord, state)` adds a cell's
//! parts in the order of `ord`, so the merged sums are the same bits
//! whatever the cluster's partitioning. `bank refit --cluster` runs both on
//! the executors; the solve (faer) and the held-out scoring stay on the
//! client ([`refit_cluster`]).
//!
//! Rows of `gram_states`: `path` (relative to the fleet), `ord` (the
//! recording's place in the fleet's scan), `role` (`train`, `held_out` or
//! `skipped`, as `banks::refit::run_role` decides it), `reason` (why it was
//! skipped), and for each cell a training run reaches: `cell`, `rows` (its
//! scored rows there) and `state` (the sums as bytes, `LagSums::to_bytes`).
//! A run that reaches no cell, or does not train, has one row with `cell`
//! null.

use super::cluster::{client, ClusterAddr, Remote};
use super::estimates::{as_given, BankFiles, EstimatesSpec, EstimatesTable, Form, MapParams, RunKey};
use super::{runtime, EngineError};
use crate::banks::refit::{
    load_bank, merge_cell, refit_on, run_role, run_sums, GramMap, LoadedBank, RefitError, RefitOptions, RefitReport,
    RunRole,
};
use crate::compute::Backend;
use crate::data::{read_recording, FleetEntry, Projection};
use crate::kernel::gram::LagSums;
use crate::nightly::NightlyParams;
use datafusion::arrow::array::{
    Array, ArrayRef, AsArray, BinaryArray, Int64Array, ListArray, RecordBatch, StringArray,
};
use datafusion::arrow::datatypes::{DataType, Field, FieldRef, Int64Type, Schema, SchemaRef};
use datafusion::common::{DataFusionError, Result as DfResult, ScalarValue};
use datafusion::functions_aggregate::expr_fn::array_agg;
use datafusion::logical_expr::function::{AccumulatorArgs, StateFieldsArgs};
use datafusion::logical_expr::utils::format_state_name;
use datafusion::logical_expr::{Accumulator, AggregateUDF, AggregateUDFImpl, Expr, Signature, Volatility};
use datafusion::prelude::{col, SessionContext};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The name of the aggregate in SQL and on the wire.
pub const MERGE_GRAMS: &str = "merge_grams";

/// The columns of `gram_states(...)`.
pub fn grams_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("path", DataType::Utf8, false),
        Field::new("ord", DataType::Int64, false),
        Field::new("role", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, true),
        Field::new("cell", DataType::Int64, true),
        Field::new("rows", DataType::Int64, true),
        Field::new("state", DataType::Binary, true),
    ]))
}

/// `gram_states`' arguments: the bank, then optionally the held-out share
/// and the seed of the split (the defaults of `bank refit`).
pub fn gram_states_args(args: &[Expr]) -> DfResult<(PathBuf, Form)> {
    let usage = || {
        DataFusionError::Plan(
            "gram_states('BANK' [, holdout [, seed]]): the bank folder, then the held-out share (0 to 0.9) \
             and the split's seed"
                .into(),
        )
    };
    let defaults = RefitOptions::default();
    let number = |e: &Expr| match e {
        Expr::Literal(ScalarValue::Float64(Some(v)), _) => Some(*v),
        Expr::Literal(ScalarValue::Int64(Some(v)), _) => Some(*v as f64),
        _ => None,
    };
    let bank = match args.first() {
        Some(Expr::Literal(
            ScalarValue::Utf8(Some(s)) | ScalarValue::LargeUtf8(Some(s)) | ScalarValue::Utf8View(Some(s)),
            _,
        )) => PathBuf::from(s),
        _ => return Err(usage()),
    };
    let holdout = match args.get(1) {
        None => defaults.holdout,
        Some(e) => number(e).filter(|h| (0.0..=0.9).contains(h)).ok_or_else(usage)?,
    };
    let seed = match args.get(2) {
        None => defaults.seed,
        Some(Expr::Literal(ScalarValue::Int64(Some(v)), _)) if *v >= 0 => *v as u64,
        Some(_) => return Err(usage()),
    };
    if args.len() > 3 {
        return Err(usage());
    }
    Ok((bank, Form::Grams { seed, holdout }))
}

/// One output row's cell columns: the cell, the rows its sums hold and the
/// sums as bytes; all null on the one row of a run that reaches no cell.
type CellRow = (Option<i64>, Option<i64>, Option<Vec<u8>>);

/// The rows of recording `ord` (an executor's task): read, its role
/// decided, and a training run's sums per cell.
pub fn grams_partition(
    spec: &EstimatesSpec,
    key: &RunKey,
    ord: usize,
    seed: u64,
    holdout: f64,
) -> DfResult<RecordBatch> {
    let exec = |e: &dyn std::fmt::Display| DataFusionError::Execution(e.to_string());
    let files = spec
        .banks
        .first()
        .ok_or_else(|| DataFusionError::Internal("gram_states: no bank".into()))?;
    let lb = unpack_refit_bank(files).map_err(|e| exec(&e))?;
    let read = read_recording(&key.path, Projection::All).map_err(|e| e.to_string());
    let vtype = lb.models[0].vehicle_type.clone();
    let role = run_role(read.as_ref().map_err(String::as_str), vtype.as_deref(), seed, holdout);
    let mut rows: Vec<CellRow> = Vec::new();
    let (role_name, reason) = match (&role, &read) {
        (RunRole::Train, Ok(rec)) => {
            let name = key.path.display().to_string();
            let sums = run_sums(&lb, &name, rec).map_err(|e| exec(&e))?;
            for (c, s) in sums.iter().enumerate() {
                if let Some(s) = s {
                    rows.push((Some(c as i64), Some(s.rows() as i64), Some(s.to_bytes())));
                }
            }
            ("train", None)
        }
        (RunRole::HeldOut, _) => ("held_out", None),
        (RunRole::Skipped(why), _) => ("skipped", Some(why.clone())),
        (RunRole::Train, Err(why)) => ("skipped", Some(why.clone())),
    };
    if rows.is_empty() {
        rows.push((None, None, None));
    }
    let n = rows.len();
    let rel = key
        .path
        .strip_prefix(&spec.fleet)
        .unwrap_or(&key.path)
        .display()
        .to_string();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![rel; n])),
        Arc::new(Int64Array::from(vec![ord as i64; n])),
        Arc::new(StringArray::from(vec![role_name; n])),
        Arc::new(StringArray::from(vec![reason; n])),
        Arc::new(rows.iter().map(|r| r.0).collect::<Int64Array>()),
        Arc::new(rows.iter().map(|r| r.1).collect::<Int64Array>()),
        Arc::new(BinaryArray::from(
            rows.iter().map(|r| r.2.as_deref()).collect::<Vec<_>>(),
        )),
    ];
    Ok(RecordBatch::try_new(grams_schema(), columns)?)
}

/// The refit bank from its files, through a private folder removed again.
fn unpack_refit_bank(files: &BankFiles) -> Result<LoadedBank, EngineError> {
    let dir = files.write_out()?;
    let lb = load_bank(&dir).map_err(|e| EngineError::Bank {
        path: files.origin.clone(),
        what: e.to_string(),
    });
    let _ = std::fs::remove_dir_all(&dir);
    lb
}

/// `merge_grams(ord, state)`: a cell's lagged sums, its parts added in the
/// order of `ord` (a part's `ord` must be unique), null when there are none.
#[derive(Debug, PartialEq, Eq, Hash)]
pub struct MergeGrams {
    signature: Signature,
}

impl MergeGrams {
    pub fn new() -> MergeGrams {
        MergeGrams {
            signature: Signature::exact(vec![DataType::Int64, DataType::Binary], Volatility::Immutable),
        }
    }
}

impl Default for MergeGrams {
    fn default() -> Self {
        MergeGrams::new()
    }
}

fn list_of(item: DataType) -> DataType {
    DataType::List(Arc::new(Field::new_list_field(item, true)))
}

impl AggregateUDFImpl for MergeGrams {
    fn name(&self) -> &str {
        MERGE_GRAMS
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, _args: &[DataType]) -> DfResult<DataType> {
        Ok(DataType::Binary)
    }

    fn accumulator(&self, _args: AccumulatorArgs) -> DfResult<Box<dyn Accumulator>> {
        Ok(Box::<MergeAccumulator>::default())
    }

    // the parts themselves, unmerged: only the final step knows their order
    fn state_fields(&self, args: StateFieldsArgs) -> DfResult<Vec<FieldRef>> {
        Ok(vec![
            Arc::new(Field::new(
                format_state_name(args.name, "ords"),
                list_of(DataType::Int64),
                true,
            )),
            Arc::new(Field::new(
                format_state_name(args.name, "states"),
                list_of(DataType::Binary),
                true,
            )),
        ])
    }
}

/// The parts of one group, as `(ord, bytes)`.
#[derive(Debug, Default)]
struct MergeAccumulator {
    parts: Vec<(i64, Vec<u8>)>,
}

impl Accumulator for MergeAccumulator {
    fn update_batch(&mut self, values: &[ArrayRef]) -> DfResult<()> {
        let [ords, states] = values else {
            return Err(DataFusionError::Internal(format!("{MERGE_GRAMS}: two arguments")));
        };
        let (ords, states) = (ords.as_primitive::<Int64Type>(), states.as_binary::<i32>());
        for i in 0..ords.len() {
            if ords.is_valid(i) && states.is_valid(i) {
                self.parts.push((ords.value(i), states.value(i).to_vec()));
            }
        }
        Ok(())
    }

    fn merge_batch(&mut self, states: &[ArrayRef]) -> DfResult<()> {
        let [ords, parts] = states else {
            return Err(DataFusionError::Internal(format!("{MERGE_GRAMS}: two state columns")));
        };
        let (ords, parts): (&ListArray, &ListArray) = (ords.as_list::<i32>(), parts.as_list::<i32>());
        for row in 0..ords.len() {
            if ords.is_null(row) || parts.is_null(row) {
                continue;
            }
            let (o, p) = (ords.value(row), parts.value(row));
            self.update_batch(&[o, p])?;
        }
        Ok(())
    }

    fn state(&mut self) -> DfResult<Vec<ScalarValue>> {
        let ords: Vec<ScalarValue> = self.parts.iter().map(|(o, _)| ScalarValue::Int64(Some(*o))).collect();
        let bytes: Vec<ScalarValue> = self
            .parts
            .iter()
            .map(|(_, b)| ScalarValue::Binary(Some(b.clone())))
            .collect();
        Ok(vec![
            ScalarValue::List(ScalarValue::new_list_nullable(&ords, &DataType::Int64)),
            ScalarValue::List(ScalarValue::new_list_nullable(&bytes, &DataType::Binary)),
        ])
    }

    fn evaluate(&mut self) -> DfResult<ScalarValue> {
        self.parts.sort_by_key(|(o, _)| *o);
        if let Some(w) = self.parts.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(DataFusionError::Execution(format!(
                "{MERGE_GRAMS}: two parts with ord {} (a recording counted twice)",
                w[0].0
            )));
        }
        let sums = self
            .parts
            .iter()
            .map(|(o, b)| {
                LagSums::from_bytes(b).map_err(|e| DataFusionError::Execution(format!("{MERGE_GRAMS}: part {o}: {e}")))
            })
            .collect::<DfResult<Vec<_>>>()?;
        let Some(first) = sums.first() else {
            return Ok(ScalarValue::Binary(None));
        };
        // as banks::refit::merge_cell: empty sums, then each part in order
        let mut total = first.empty_like();
        for s in &sums {
            total.merge(s);
        }
        Ok(ScalarValue::Binary(Some(total.to_bytes())))
    }

    fn size(&self) -> usize {
        std::mem::size_of::<Self>() + self.parts.iter().map(|(_, b)| b.capacity() + 8).sum::<usize>()
    }
}

/// Runs `bank refit` with its Gram pass on the cluster at `addr`; writes the
/// same bank as a local refit. A cluster with no executor for the wait
/// fails the refit before the bank is written ([`Remote::job`]).
pub fn refit_cluster(
    fleet: &Path,
    bank_dir: &Path,
    out: &Path,
    opts: &RefitOptions,
    backend: &dyn Backend,
    addr: &ClusterAddr,
) -> Result<RefitReport, RefitError> {
    let cluster = |e: EngineError| RefitError::Invalid(format!("cluster: {e}"));
    let rt = runtime().map_err(cluster)?;
    let remote = rt.block_on(Remote::connect(addr)).map_err(cluster)?;
    let ctx = rt.block_on(client(&remote)).map_err(cluster)?;
    let map = ClusterGrams {
        rt,
        remote,
        ctx,
        given: fleet.to_path_buf(),
        fleet: fleet.canonicalize().map_err(|e| crate::data::DataError::Io {
            path: fleet.to_path_buf(),
            source: e,
        })?,
        bank: bank_dir.to_path_buf(),
    };
    refit_on(fleet, bank_dir, out, opts, backend, Some(&map))
}

struct ClusterGrams {
    rt: tokio::runtime::Runtime,
    remote: Remote,
    ctx: SessionContext,
    given: PathBuf,
    fleet: PathBuf,
    bank: PathBuf,
}

impl ClusterGrams {
    fn run(
        &self,
        entries: &[FleetEntry],
        seed: u64,
        holdout: f64,
    ) -> Result<(Vec<RunRole>, Vec<LagSums>), EngineError> {
        let lb = load_bank(&self.bank).map_err(|e| EngineError::Bank {
            path: self.bank.clone(),
            what: e.to_string(),
        })?;
        let runs: Vec<RunKey> = entries
            .iter()
            .map(|e| RunKey {
                path: self.fleet.join(e.path.strip_prefix(&self.given).unwrap_or(&e.path)),
                ..RunKey::of(e)
            })
            .collect();
        let spec = EstimatesSpec {
            fleet: self.fleet.clone(),
            runs,
            banks: vec![BankFiles::read(&self.bank)?],
            params: MapParams::of(&NightlyParams::default()),
            form: Form::Grams { seed, holdout },
        };
        let table = Arc::new(EstimatesTable { spec: Arc::new(spec) });
        let merge = AggregateUDF::from(MergeGrams::new());
        let batches = self.rt.block_on(self.remote.job(async {
            Ok(self
                .ctx
                .read_table(table)?
                .aggregate(
                    vec![col("cell")],
                    vec![
                        merge.call(vec![col("ord"), col("state")]).alias("state"),
                        array_agg(col("ord")).alias("ords"),
                        array_agg(col("role")).alias("roles"),
                        array_agg(col("reason")).alias("reasons"),
                    ],
                )?
                .collect()
                .await?)
        }))?;
        let bad = |what: String| EngineError::Query(format!("the cluster's Gram pass: {what}"));
        let mut roles: BTreeMap<usize, RunRole> = BTreeMap::new();
        let mut sums: Vec<Option<LagSums>> = vec![None; lb.models.len()];
        for b in &batches {
            let cells = b.column(0).as_primitive::<Int64Type>();
            let states = b.column(1).as_binary::<i32>();
            let (ords, names, reasons) = (
                b.column(2).as_list::<i32>(),
                b.column(3).as_list::<i32>(),
                b.column(4).as_list::<i32>(),
            );
            for row in 0..b.num_rows() {
                let (o, n, r) = (ords.value(row), names.value(row), reasons.value(row));
                let (o, n, r) = (
                    o.as_primitive::<Int64Type>(),
                    n.as_string::<i32>(),
                    r.as_string::<i32>(),
                );
                for k in 0..o.len() {
                    let role = match n.value(k) {
                        "train" => RunRole::Train,
                        "held_out" => RunRole::HeldOut,
                        _ if r.is_null(k) => RunRole::Skipped(String::new()),
                        _ => RunRole::Skipped(as_given(r.value(k), &self.fleet, &self.given)),
                    };
                    roles.insert(o.value(k) as usize, role);
                }
                if cells.is_null(row) {
                    continue;
                }
                let c = cells.value(row) as usize;
                let slot = sums
                    .get_mut(c)
                    .ok_or_else(|| bad(format!("cell {c} is not in the bank")))?;
                let s = LagSums::from_bytes(states.value(row)).map_err(|e| bad(format!("cell {c}: {e}")))?;
                *slot = Some(s);
            }
        }
        if roles.len() != entries.len() || roles.keys().any(|&o| o >= entries.len()) {
            return Err(bad(format!(
                "{} of the {} recordings came back",
                roles.len(),
                entries.len()
            )));
        }
        let empty: Vec<LagSums> = Vec::new();
        let sums = sums
            .into_iter()
            .map(|s| s.unwrap_or_else(|| merge_cell(&lb, empty.iter())))
            .collect();
        Ok((roles.into_values().collect(), sums))
    }
}

impl GramMap for ClusterGrams {
    fn roles_and_sums(
        &self,
        entries: &[FleetEntry],
        seed: u64,
        holdout: f64,
    ) -> Result<(Vec<RunRole>, Vec<LagSums>), RefitError> {
        self.run(entries, seed, holdout)
            .map_err(|e| RefitError::Invalid(format!("cluster job failed: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sums(seed: u64) -> LagSums {
        let mut rng = crate::rng::Rng::new(seed);
        let z: Vec<Vec<f64>> = (0..2).map(|_| (0..60).map(|_| rng.normal()).collect()).collect();
        let mut s = LagSums::new(2, 3);
        s.add_segment(&[z[0].as_slice(), z[1].as_slice()]);
        s
    }

    fn batch(parts: &[(i64, &LagSums)]) -> Vec<ArrayRef> {
        vec![
            Arc::new(parts.iter().map(|(o, _)| Some(*o)).collect::<Int64Array>()),
            Arc::new(BinaryArray::from(
                parts
                    .iter()
                    .map(|(_, s)| Some(s.to_bytes()))
                    .collect::<Vec<_>>()
                    .iter()
                    .map(|b| b.as_deref())
                    .collect::<Vec<_>>(),
            )),
        ]
    }

    /// However the parts arrive (one batch, shuffled, through partial
    /// states merged in any order), the result is the sums added in `ord`
    /// order to empty sums: the bits of `banks::refit::merge_cell`.
    #[test]
    fn merge_grams_adds_in_ord_order_whatever_the_split() {
        let s: Vec<LagSums> = (0..5).map(|k| sums(10 + k)).collect();
        let mut want = s[0].empty_like();
        for x in &s {
            want.merge(x);
        }
        let want = ScalarValue::Binary(Some(want.to_bytes()));
        let mut one = MergeAccumulator::default();
        one.update_batch(&batch(&[(0, &s[0]), (1, &s[1]), (2, &s[2]), (3, &s[3]), (4, &s[4])]))
            .unwrap();
        assert_eq!(one.evaluate().unwrap(), want);
        // two partial aggregates, their states merged in the other order
        let (mut a, mut b) = (MergeAccumulator::default(), MergeAccumulator::default());
        a.update_batch(&batch(&[(3, &s[3]), (0, &s[0])])).unwrap();
        b.update_batch(&batch(&[(4, &s[4]), (2, &s[2]), (1, &s[1])])).unwrap();
        let state = |acc: &mut MergeAccumulator| -> Vec<ArrayRef> {
            acc.state().unwrap().iter().map(|v| v.to_array().unwrap()).collect()
        };
        let (sa, sb) = (state(&mut a), state(&mut b));
        let mut fin = MergeAccumulator::default();
        fin.merge_batch(&sb).unwrap();
        fin.merge_batch(&sa).unwrap();
        assert_eq!(fin.evaluate().unwrap(), want);
        // a float sum in another order would differ in its last bits
        let mut other = s[4].empty_like();
        for x in s.iter().rev() {
            other.merge(x);
        }
        assert_ne!(ScalarValue::Binary(Some(other.to_bytes())), want);
        // a part counted twice is refused, none is null
        let mut twice = MergeAccumulator::default();
        twice.update_batch(&batch(&[(1, &s[1]), (1, &s[1])])).unwrap();
        assert!(twice.evaluate().is_err());
        assert_eq!(
            MergeAccumulator::default().evaluate().unwrap(),
            ScalarValue::Binary(None)
        );
    }
}
