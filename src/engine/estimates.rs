//! The table function `estimates('BANK' [, 'BANK' ...])`: the nightly
//! job's map (each recording read, its input faults masked, estimated by
//! the bank's models and blended, `nightly::estimate_runs`) as a table, one
//! partition per recording file, so that a cluster spreads the files over
//! its executors. With several banks, one per vehicle type, each run goes
//! to the bank of its type (as `nightly --bank` given more than once).
//!
//! The same plan in its [`Form::Runs`] form is how `nightly --cluster` runs
//! its map: one row per recording holding the whole estimated run (or why
//! it could not be used), which [`decode_runs`] turns back into the
//! nightly job's own values, bit for bit.
//!
//! One row per estimate sample: the run's keys (`line`, `date`, `vehicle`,
//! `run`), the sample's index `k` in the run and its reported chainage `x`
//! (m), the estimated `i_ll`, `i_vl`, `i_e` (mm; null where masked), and
//! the run's figures that the per-line reduce needs beside the samples
//! (`mass_kg`, `median_speed_mps`, `estimated_m`, `masked_m`). Fusion's
//! weights are the runs' residuals against each other, computed in the
//! reduce from these rows.
//!
//! The bank is read on the client, when the query is planned, and travels
//! in the plan as the bytes of its files ([`BankFiles`]): executors need
//! the recordings, not the bank folder. Equality filters on `line`, `date`,
//! `vehicle` and `run` choose the recordings before any is read.
//!
//! A recording that cannot be estimated (unreadable, outside the bank)
//! fails the query with one line naming the file: a table of estimates
//! with runs silently missing would read as complete.

use super::EngineError;
use crate::batch::Failure;
use crate::compute::CpuBackend;
use crate::data::outputs::check_component;
use crate::data::FleetEntry;
use crate::nightly::mask::MaskCounts;
use crate::nightly::select::{Banks, LoadedBank};
use crate::nightly::{estimate_runs, NightlyParams, RunResult};
use crate::uncertainty::bank::Bank;
use datafusion::arrow::array::{Array, ArrayRef, BinaryArray, Float64Array, Int64Array, RecordBatch, StringArray};
use datafusion::arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use datafusion::catalog::{Session, TableFunctionArgs, TableFunctionImpl, TableProvider};
use datafusion::common::tree_node::TreeNodeRecursion;
use datafusion::common::{DataFusionError, Result as DfResult, ScalarValue};
use datafusion::datasource::memory::MemorySourceConfig;
use datafusion::datasource::TableType;
use datafusion::execution::TaskContext;
use datafusion::logical_expr::{BinaryExpr, Expr, Operator, TableProviderFilterPushDown};
use datafusion::physical_expr::{EquivalenceProperties, PhysicalExpr};
use datafusion::physical_plan::empty::EmptyExec;
use datafusion::physical_plan::execution_plan::{Boundedness, EmissionType};
use datafusion::physical_plan::stream::RecordBatchStreamAdapter;
use datafusion::physical_plan::{
    ChildrenPropertiesMode, DisplayAs, DisplayFormatType, ExecutionPlan, Partitioning, PlanProperties,
    ReplaceChildrenOptions, SendableRecordBatchStream,
};
use futures::StreamExt;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// The key columns a filter may choose recordings by (`run` is the run id).
const KEYS: [&str; 4] = ["line", "date", "vehicle", "run"];

/// The table's columns, in order.
pub fn estimates_schema() -> SchemaRef {
    let text = |n: &str| Field::new(n, DataType::Utf8, false);
    let num = |n: &str, nullable: bool| Field::new(n, DataType::Float64, nullable);
    Arc::new(Schema::new(vec![
        text("line"),
        text("date"),
        text("vehicle"),
        text("run"),
        Field::new("k", DataType::Int64, false),
        num("x", false),
        num("i_ll", true),
        num("i_vl", true),
        num("i_e", true),
        num("mass_kg", false),
        num("median_speed_mps", true),
        num("estimated_m", false),
        num("masked_m", false),
    ]))
}

/// The columns of the [`Form::Runs`] table: the run's file (relative to
/// the fleet), why it could not be used (null when it could), the run's
/// figures as JSON, and its samples (positions, then I_ll, I_vl, I_e, each
/// as little-endian f64, so NaN where masked travels as it is).
pub fn runs_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("path", DataType::Utf8, false),
        Field::new("failure", DataType::Utf8, true),
        Field::new("meta", DataType::Utf8, true),
        Field::new("samples", DataType::Binary, true),
    ]))
}

/// What the rows of an estimates table are.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Form {
    /// One row per estimate sample ([`estimates_schema`]): SQL's `estimates(...)`.
    Samples,
    /// One row per recording ([`runs_schema`]): `nightly --cluster`.
    Runs,
    /// The refit's Gram pass ([`super::grams::grams_schema`]): a row per
    /// cell a training run reaches, or one row for a run that reaches none
    /// or does not train; the first bank is the one refitted. SQL's
    /// `gram_states(...)`, and `bank refit --cluster`.
    Grams { seed: u64, holdout: f64 },
}

impl Form {
    fn schema(self) -> SchemaRef {
        match self {
            Form::Samples => estimates_schema(),
            Form::Runs => runs_schema(),
            Form::Grams { .. } => super::grams::grams_schema(),
        }
    }
}

/// A bank as the files it is made of, so that it can travel inside a plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BankFiles {
    /// Where the client read it (named in errors).
    pub origin: PathBuf,
    /// One model file taken as a bank of one cell (`LoadedBank::load`'s rule).
    pub single_model: bool,
    /// `(file name, contents)`: `bank.json` and every model it names, or the one model.
    pub files: Vec<(String, String)>,
}

/// Extra time each task of this process takes before its work, ms
/// (`cluster executor --task-delay-ms`): a drill for losing an executor in
/// the middle of a job, which tests need to be sure to catch one there.
static TASK_DELAY_MS: AtomicU64 = AtomicU64::new(0);

/// Makes every task of this process wait `ms` first (0: none, the default).
pub fn set_task_delay_ms(ms: u64) {
    TASK_DELAY_MS.store(ms, Ordering::Relaxed);
}

/// Runs this process has mapped from plans that came through our codec,
/// that is on a cluster's executors: what shows a test that a job ran
/// there and not here (a local plan is never decoded).
static DECODED_RUNS: AtomicU64 = AtomicU64::new(0);

/// How many runs this process has mapped from decoded plans so far.
pub fn decoded_runs() -> u64 {
    DECODED_RUNS.load(Ordering::Relaxed)
}

/// Gives each unpacked bank a folder of its own within the process.
static UNPACKED: AtomicU64 = AtomicU64::new(0);

impl BankFiles {
    /// Reads a bank folder (or one model file), checking it completely first
    /// (`LoadedBank::load`), so a bad bank fails on the client.
    pub fn read(path: &Path) -> Result<BankFiles, EngineError> {
        let bad = |what: String| EngineError::Bank {
            path: path.to_path_buf(),
            what,
        };
        LoadedBank::load(path)?;
        let read = |p: &Path| std::fs::read_to_string(p).map_err(|e| bad(format!("{}: {e}", p.display())));
        let name = |p: &Path| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        };
        if path.is_file() {
            return Ok(BankFiles {
                origin: path.to_path_buf(),
                single_model: true,
                files: vec![(name(path), read(path)?)],
            });
        }
        let text = read(&path.join("bank.json"))?;
        let bank = Bank::from_json_str(&text).map_err(|e| bad(e.to_string()))?;
        let mut files = vec![("bank.json".to_string(), text)];
        for c in &bank.cells {
            if !files.iter().any(|(n, _)| *n == c.model) {
                files.push((c.model.clone(), read(&path.join(&c.model))?));
            }
        }
        Ok(BankFiles {
            origin: path.to_path_buf(),
            single_model: false,
            files,
        })
    }

    /// Loads banks from their files ([`Banks::load`], one bank per vehicle
    /// type when there are several), through private temporary folders
    /// (removed again), so that every check of the bank and its models runs
    /// on the executor too.
    pub fn unpack(all: &[BankFiles]) -> Result<Banks, EngineError> {
        let mut dirs = Vec::with_capacity(all.len());
        let loaded = (|| {
            for files in all {
                dirs.push(files.write_out()?);
            }
            let at: Vec<PathBuf> = all
                .iter()
                .zip(&dirs)
                .map(|(f, dir)| match (f.single_model, f.files.first()) {
                    (true, Some((name, _))) => dir.join(name),
                    _ => dir.clone(),
                })
                .collect();
            let at: Vec<&Path> = at.iter().map(PathBuf::as_path).collect();
            Banks::load(&at).map_err(|e| EngineError::Bank {
                path: all.first().map(|f| f.origin.clone()).unwrap_or_default(),
                what: e.to_string(),
            })
        })();
        for dir in dirs {
            let _ = std::fs::remove_dir_all(dir);
        }
        loaded
    }

    /// Writes the files into a new private folder and returns it (the
    /// caller removes it).
    pub(super) fn write_out(&self) -> Result<PathBuf, EngineError> {
        let bad = |what: String| EngineError::Bank {
            path: self.origin.clone(),
            what,
        };
        for (n, _) in &self.files {
            check_component(n).map_err(|why| bad(format!("file name {why}")))?;
        }
        let n = UNPACKED.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("fleetgeom-bank-{}-{n}", std::process::id()));
        std::fs::create_dir(&dir).map_err(|e| bad(format!("cannot unpack into {}: {e}", dir.display())))?;
        for (name, text) in &self.files {
            if let Err(e) = std::fs::write(dir.join(name), text) {
                let _ = std::fs::remove_dir_all(&dir);
                return Err(bad(format!("cannot unpack {name}: {e}")));
            }
        }
        Ok(dir)
    }
}

/// A recording's keys and path, as the plan carries them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunKey {
    pub line: String,
    pub date: String,
    pub vehicle: String,
    pub run: String,
    pub path: PathBuf,
}

impl RunKey {
    pub fn of(e: &FleetEntry) -> RunKey {
        RunKey {
            line: e.line.clone(),
            date: e.date.clone(),
            vehicle: e.vehicle.clone(),
            run: e.run_id.clone(),
            path: e.path.clone(),
        }
    }

    fn entry(&self) -> FleetEntry {
        FleetEntry {
            line: self.line.clone(),
            date: self.date.clone(),
            vehicle: self.vehicle.clone(),
            run_id: self.run.clone(),
            path: self.path.clone(),
        }
    }

    fn key(&self, name: &str) -> &str {
        match name {
            "line" => &self.line,
            "date" => &self.date,
            "vehicle" => &self.vehicle,
            _ => &self.run,
        }
    }
}

/// The nightly settings the map uses (the others are the reduce's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapParams {
    pub min_speed_mps: f64,
    pub zone_mps: f64,
    pub guard_s: f64,
    pub clip_fraction: f64,
    pub clip_samples: usize,
    pub gap_tolerance_m: f64,
}

impl MapParams {
    pub fn of(p: &NightlyParams) -> MapParams {
        MapParams {
            min_speed_mps: p.min_speed_mps,
            zone_mps: p.zone_mps,
            guard_s: p.guard_s,
            clip_fraction: p.clip_fraction,
            clip_samples: p.clip_samples,
            gap_tolerance_m: p.gap_tolerance_m,
        }
    }

    pub fn params(&self) -> NightlyParams {
        NightlyParams {
            min_speed_mps: self.min_speed_mps,
            zone_mps: self.zone_mps,
            guard_s: self.guard_s,
            clip_fraction: self.clip_fraction,
            clip_samples: self.clip_samples,
            gap_tolerance_m: self.gap_tolerance_m,
            ..NightlyParams::default()
        }
    }
}

/// All an executor needs to estimate its recordings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EstimatesSpec {
    pub fleet: PathBuf,
    /// One partition each, in this order.
    pub runs: Vec<RunKey>,
    /// One bank, or one per vehicle type.
    pub banks: Vec<BankFiles>,
    pub params: MapParams,
    pub form: Form,
}

/// `estimates('BANK' [, 'BANK' ...])` or `gram_states('BANK' [, holdout
/// [, seed]])`, bound to one fleet; it remembers the banks the session's
/// queries named (outputs must not replace them).
#[derive(Debug)]
pub struct EstimatesFunction {
    fleet: PathBuf,
    runs: Vec<RunKey>,
    banks: Mutex<Vec<PathBuf>>,
    grams: bool,
}

impl EstimatesFunction {
    pub fn new(fleet: PathBuf, entries: &[FleetEntry]) -> EstimatesFunction {
        EstimatesFunction {
            fleet,
            runs: entries.iter().map(RunKey::of).collect(),
            banks: Mutex::new(Vec::new()),
            grams: false,
        }
    }

    /// `gram_states(...)`: the refit's per-run Gram sums.
    pub fn grams(fleet: PathBuf, entries: &[FleetEntry]) -> EstimatesFunction {
        EstimatesFunction {
            grams: true,
            ..EstimatesFunction::new(fleet, entries)
        }
    }

    /// The banks named by the queries planned so far.
    pub fn banks_used(&self) -> Vec<PathBuf> {
        self.banks.lock().map(|b| b.clone()).unwrap_or_default()
    }
}

impl TableFunctionImpl for EstimatesFunction {
    fn call_with_args(&self, args: TableFunctionArgs) -> DfResult<Arc<dyn TableProvider>> {
        if self.grams {
            let (bank, form) = super::grams::gram_states_args(args.exprs())?;
            let files = BankFiles::read(&bank).map_err(|e| DataFusionError::Plan(e.to_string()))?;
            if let Ok(mut b) = self.banks.lock() {
                b.push(bank);
            }
            return Ok(Arc::new(EstimatesTable {
                spec: Arc::new(EstimatesSpec {
                    fleet: self.fleet.clone(),
                    runs: self.runs.clone(),
                    banks: vec![files],
                    params: MapParams::of(&NightlyParams::default()),
                    form,
                }),
            }));
        }
        let usage = || {
            DataFusionError::Plan(
                "estimates('BANK' [, 'BANK' ...]): give each bank folder or model file as a text argument".into(),
            )
        };
        let paths = args
            .exprs()
            .iter()
            .map(|e| match e {
                Expr::Literal(
                    ScalarValue::Utf8(Some(s)) | ScalarValue::LargeUtf8(Some(s)) | ScalarValue::Utf8View(Some(s)),
                    _,
                ) => Ok(PathBuf::from(s)),
                _ => Err(usage()),
            })
            .collect::<DfResult<Vec<PathBuf>>>()?;
        if paths.is_empty() {
            return Err(usage());
        }
        let plan_err = |e: &dyn std::fmt::Display| DataFusionError::Plan(e.to_string());
        // the banks' own checks and the one-bank-per-type rule, on the client
        let given: Vec<&Path> = paths.iter().map(PathBuf::as_path).collect();
        Banks::load(&given).map_err(|e| plan_err(&e))?;
        let banks = paths
            .iter()
            .map(|p| BankFiles::read(p).map_err(|e| plan_err(&e)))
            .collect::<DfResult<Vec<_>>>()?;
        if let Ok(mut b) = self.banks.lock() {
            b.extend(paths);
        }
        Ok(Arc::new(EstimatesTable {
            spec: Arc::new(EstimatesSpec {
                fleet: self.fleet.clone(),
                runs: self.runs.clone(),
                banks,
                params: MapParams::of(&NightlyParams::default()),
                form: Form::Samples,
            }),
        }))
    }
}

/// The table `estimates(...)` returns.
#[derive(Debug, Clone)]
pub struct EstimatesTable {
    pub spec: Arc<EstimatesSpec>,
}

/// `key = 'text'` (either way round) on one of the key columns.
fn key_equality(e: &Expr) -> Option<(&'static str, String)> {
    let Expr::BinaryExpr(BinaryExpr { left, op, right }) = e else {
        return None;
    };
    if *op != Operator::Eq {
        return None;
    }
    let (col, value) = match (left.as_ref(), right.as_ref()) {
        (Expr::Column(c), Expr::Literal(v, _)) | (Expr::Literal(v, _), Expr::Column(c)) => (c, v),
        _ => return None,
    };
    let key = KEYS.iter().find(|k| **k == col.name)?;
    match value {
        ScalarValue::Utf8(Some(s)) | ScalarValue::LargeUtf8(Some(s)) | ScalarValue::Utf8View(Some(s)) => {
            Some((key, s.clone()))
        }
        _ => None,
    }
}

#[async_trait::async_trait]
impl TableProvider for EstimatesTable {
    fn schema(&self) -> SchemaRef {
        self.spec.form.schema()
    }

    fn table_type(&self) -> TableType {
        TableType::Temporary
    }

    fn supports_filters_pushdown(&self, filters: &[&Expr]) -> DfResult<Vec<TableProviderFilterPushDown>> {
        // Inexact: the filter still runs above the scan; here it only
        // spares the recordings it rules out.
        Ok(filters
            .iter()
            .map(|f| {
                if key_equality(f).is_some() {
                    TableProviderFilterPushDown::Inexact
                } else {
                    TableProviderFilterPushDown::Unsupported
                }
            })
            .collect())
    }

    async fn scan(
        &self,
        _state: &dyn Session,
        projection: Option<&Vec<usize>>,
        filters: &[Expr],
        _limit: Option<usize>,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        let keys: Vec<(&str, String)> = filters.iter().filter_map(key_equality).collect();
        let runs: Vec<RunKey> = self
            .spec
            .runs
            .iter()
            .filter(|r| keys.iter().all(|(k, v)| r.key(k) == v))
            .cloned()
            .collect();
        if runs.is_empty() {
            let schema = project_schema(self.spec.form, projection.map(Vec::as_slice))?;
            return Ok(Arc::new(EmptyExec::new(schema)));
        }
        let spec = EstimatesSpec {
            runs,
            ..(*self.spec).clone()
        };
        Ok(Arc::new(EstimatesExec::new(Arc::new(spec), projection.cloned())?))
    }
}

fn project_schema(form: Form, projection: Option<&[usize]>) -> DfResult<SchemaRef> {
    let full = form.schema();
    Ok(match projection {
        Some(p) => Arc::new(full.project(p)?),
        None => full,
    })
}

/// The index of each run in the spec, one run per partition: the leaf below
/// [`EstimatesExec`]. A Ballista task runs every partition of its plan, and
/// its scheduler cuts a plan down to the task's partitions only at leaves
/// it knows (a memory table is one), so the runs are chosen there: a leaf
/// of our own would be run whole by every task, each run once per task.
fn run_indices(n: usize) -> DfResult<Arc<dyn ExecutionPlan>> {
    let schema = Arc::new(Schema::new(vec![Field::new("run_index", DataType::Int64, false)]));
    let partitions = (0..n as i64)
        .map(|i| {
            let column: ArrayRef = Arc::new(Int64Array::from(vec![i]));
            RecordBatch::try_new(Arc::clone(&schema), vec![column]).map(|b| vec![b])
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(MemorySourceConfig::try_new_exec(&partitions, schema, None)?)
}

/// Estimates the runs its input names ([`run_indices`]), each partition's
/// in turn.
#[derive(Debug)]
pub struct EstimatesExec {
    spec: Arc<EstimatesSpec>,
    projection: Option<Vec<usize>>,
    input: Arc<dyn ExecutionPlan>,
    props: Arc<PlanProperties>,
    /// Whether the plan arrived through our codec (it runs on a cluster).
    decoded: bool,
}

impl EstimatesExec {
    /// Over every run of the spec, one partition each.
    pub fn new(spec: Arc<EstimatesSpec>, projection: Option<Vec<usize>>) -> DfResult<EstimatesExec> {
        let input = run_indices(spec.runs.len())?;
        EstimatesExec::over(spec, projection, input)
    }

    /// Over the runs that `input` (a restriction of [`run_indices`]) names.
    pub fn over(
        spec: Arc<EstimatesSpec>,
        projection: Option<Vec<usize>>,
        input: Arc<dyn ExecutionPlan>,
    ) -> DfResult<EstimatesExec> {
        let schema = project_schema(spec.form, projection.as_deref())?;
        let props = PlanProperties::new(
            EquivalenceProperties::new(schema),
            Partitioning::UnknownPartitioning(input.properties().output_partitioning().partition_count()),
            EmissionType::Incremental,
            Boundedness::Bounded,
        );
        Ok(EstimatesExec {
            spec,
            projection,
            input,
            props: Arc::new(props),
            decoded: false,
        })
    }

    /// The same plan, marked as decoded by our codec: its runs count in
    /// [`decoded_runs`].
    pub fn decoded(self) -> EstimatesExec {
        EstimatesExec { decoded: true, ..self }
    }

    pub fn spec(&self) -> &Arc<EstimatesSpec> {
        &self.spec
    }

    pub fn projection(&self) -> Option<&[usize]> {
        self.projection.as_deref()
    }
}

impl DisplayAs for EstimatesExec {
    fn fmt_as(&self, _t: DisplayFormatType, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "EstimatesExec: runs={}, banks={}, form={:?}",
            self.spec.runs.len(),
            self.spec.banks.len(),
            self.spec.form
        )
    }
}

impl ExecutionPlan for EstimatesExec {
    fn name(&self) -> &str {
        "EstimatesExec"
    }

    fn properties(&self) -> &Arc<PlanProperties> {
        &self.props
    }

    fn children(&self) -> Vec<&Arc<dyn ExecutionPlan>> {
        vec![&self.input]
    }

    // one run per partition already; a repartition would only add a shuffle
    fn benefits_from_input_partitioning(&self) -> Vec<bool> {
        vec![false]
    }

    fn apply_expressions(
        &self,
        _f: &mut dyn FnMut(&Arc<dyn PhysicalExpr>) -> DfResult<TreeNodeRecursion>,
    ) -> DfResult<TreeNodeRecursion> {
        Ok(TreeNodeRecursion::Continue)
    }

    fn replace_children(
        self: Arc<Self>,
        mut children: Vec<Arc<dyn ExecutionPlan>>,
        _options: ReplaceChildrenOptions,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        if children.len() != 1 {
            return Err(DataFusionError::Internal(format!(
                "EstimatesExec has one input, not {}",
                children.len()
            )));
        }
        let input = children.swap_remove(0);
        let exec = EstimatesExec::over(Arc::clone(&self.spec), self.projection.clone(), input)?;
        Ok(Arc::new(EstimatesExec {
            decoded: self.decoded,
            ..exec
        }))
    }

    fn with_new_children(self: Arc<Self>, children: Vec<Arc<dyn ExecutionPlan>>) -> DfResult<Arc<dyn ExecutionPlan>> {
        self.replace_children(children, ReplaceChildrenOptions::new(ChildrenPropertiesMode::Recompute))
    }

    fn execute(&self, partition: usize, context: Arc<TaskContext>) -> DfResult<SendableRecordBatchStream> {
        let spec = Arc::clone(&self.spec);
        let projection = self.projection.clone();
        let decoded = self.decoded;
        let indices = self.input.execute(partition, context)?;
        // the map is CPU work on rayon: it runs off the async threads
        let rows = indices.flat_map(move |batch| {
            let runs: DfResult<Vec<usize>> = batch.and_then(|b| {
                let column = b
                    .column(0)
                    .as_any()
                    .downcast_ref::<Int64Array>()
                    .ok_or_else(|| DataFusionError::Internal("estimates: run indices are not Int64".into()))?;
                Ok(column.values().iter().map(|&i| i as usize).collect())
            });
            let (spec, projection) = (Arc::clone(&spec), projection.clone());
            let items: Vec<DfResult<usize>> = match runs {
                Ok(r) => r.into_iter().map(Ok).collect(),
                Err(e) => vec![Err(e)],
            };
            futures::stream::iter(items).then(move |i| {
                let (spec, projection) = (Arc::clone(&spec), projection.clone());
                async move {
                    let i = i?;
                    if decoded {
                        DECODED_RUNS.fetch_add(1, Ordering::Relaxed);
                    }
                    tokio::task::spawn_blocking(move || estimate_partition(&spec, i, projection.as_deref()))
                        .await
                        .map_err(|e| DataFusionError::Execution(format!("estimates: {e}")))?
                }
            })
        });
        Ok(Box::pin(RecordBatchStreamAdapter::new(self.schema(), rows)))
    }
}

/// The rows of run `i` of the spec, projected.
pub fn estimate_partition(spec: &EstimatesSpec, i: usize, projection: Option<&[usize]>) -> DfResult<RecordBatch> {
    let delay = TASK_DELAY_MS.load(Ordering::Relaxed);
    if delay > 0 {
        std::thread::sleep(std::time::Duration::from_millis(delay));
    }
    let key = spec
        .runs
        .get(i)
        .ok_or_else(|| DataFusionError::Internal(format!("estimates: no partition {i}")))?;
    if let Form::Grams { seed, holdout } = spec.form {
        let batch = super::grams::grams_partition(spec, key, i, seed, holdout)?;
        return Ok(match projection {
            Some(p) => batch.project(p)?,
            None => batch,
        });
    }
    let banks = BankFiles::unpack(&spec.banks).map_err(|e| DataFusionError::Execution(e.to_string()))?;
    let (runs, failed) = estimate_runs(&spec.fleet, &[key.entry()], &banks, &spec.params.params(), &CpuBackend);
    let batch = match (spec.form, runs.first(), failed.first()) {
        (Form::Runs | Form::Grams { .. }, run, failure) => run_row(key, &spec.fleet, run, failure)?,
        (Form::Samples, _, Some(f)) => {
            return Err(DataFusionError::Execution(format!(
                "{}: {}",
                spec.fleet.join(&f.path).display(),
                f.reason
            )))
        }
        (Form::Samples, Some(run), None) => run_batch(key, run)?,
        (Form::Samples, None, None) => {
            return Err(DataFusionError::Execution(format!(
                "{}: no estimate",
                key.path.display()
            )))
        }
    };
    Ok(match projection {
        Some(p) => batch.project(p)?,
        None => batch,
    })
}

/// A run's figures besides its samples, as they travel (JSON has no NaN:
/// a median speed that is not finite travels as null).
#[derive(Serialize, Deserialize)]
struct RunMeta {
    id: String,
    path: String,
    line: String,
    vehicle: String,
    mass_kg: f64,
    median_speed_mps: Option<f64>,
    counts: MaskCounts,
    estimated_m: f64,
    masked_m: f64,
    model_share: std::collections::BTreeMap<String, f64>,
    not_finite: std::collections::BTreeMap<String, usize>,
    vehicle_type: String,
    band_accuracy: Option<Vec<(f64, crate::uncertainty::bank::BandAccuracy)>>,
    track: String,
    decreasing: bool,
}

/// One recording as a row of [`runs_schema`]: its run, or why it failed.
fn run_row(key: &RunKey, fleet: &Path, run: Option<&RunResult>, failure: Option<&Failure>) -> DfResult<RecordBatch> {
    let rel = key.path.strip_prefix(fleet).unwrap_or(&key.path).display().to_string();
    let (failure, meta, samples) = match (run, failure) {
        (_, Some(f)) => (Some(f.reason.clone()), None, None),
        (Some(r), None) => {
            let meta = RunMeta {
                id: r.id.clone(),
                path: r.path.clone(),
                line: r.line.clone(),
                vehicle: r.vehicle.clone(),
                mass_kg: r.mass_kg,
                median_speed_mps: r.median_speed_mps.is_finite().then_some(r.median_speed_mps),
                counts: r.counts,
                estimated_m: r.estimated_m,
                masked_m: r.masked_m,
                model_share: r.model_share.clone(),
                not_finite: r.not_finite.clone(),
                vehicle_type: r.vehicle_type.clone(),
                band_accuracy: r.band_accuracy.clone(),
                track: r.track.clone(),
                decreasing: r.decreasing,
            };
            let json = serde_json::to_string(&meta).map_err(|e| {
                DataFusionError::Execution(format!("{}: cannot encode the run: {e}", key.path.display()))
            })?;
            let n = r.pos.len();
            if r.values.len() != 3 || r.values.iter().any(|v| v.len() != n) {
                return Err(DataFusionError::Internal(format!(
                    "{}: the estimate's channels and positions differ in length",
                    key.path.display()
                )));
            }
            let mut bytes = Vec::with_capacity(32 * n);
            for v in std::iter::once(&r.pos).chain(&r.values).flatten() {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            (None, Some(json), Some(bytes))
        }
        (None, None) => (Some("no estimate".to_string()), None, None),
    };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![rel])),
        Arc::new(StringArray::from(vec![failure])),
        Arc::new(StringArray::from(vec![meta])),
        Arc::new(BinaryArray::from(vec![samples.as_deref()])),
    ];
    Ok(RecordBatch::try_new(runs_schema(), columns)?)
}

/// `reason` with the fleet's absolute path, as the executors read it, put
/// back as the user named it (a client's messages name files so).
pub fn as_given(reason: &str, fleet: &Path, given: &Path) -> String {
    let (from, to) = (fleet.display().to_string(), given.display().to_string());
    if from.is_empty() {
        return reason.to_string();
    }
    reason.replace(&format!("{from}/"), &format!("{}/", to.trim_end_matches('/')))
}

/// The runs and failures in batches of [`runs_schema`], as the nightly
/// job's map gives them (failure paths relative to the fleet).
pub fn decode_runs(batches: &[RecordBatch]) -> Result<(Vec<RunResult>, Vec<Failure>), EngineError> {
    let bad = |what: String| EngineError::Query(format!("the cluster's estimates: {what}"));
    let (mut runs, mut failed) = (Vec::new(), Vec::new());
    for b in batches {
        let col = |i: usize| b.column(i);
        let text = |i: usize| {
            col(i)
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| bad(format!("column {i} is not text")))
        };
        let (path, failure, meta) = (text(0)?, text(1)?, text(2)?);
        let samples = col(3)
            .as_any()
            .downcast_ref::<BinaryArray>()
            .ok_or_else(|| bad("column samples is not binary".into()))?;
        for row in 0..b.num_rows() {
            if !failure.is_null(row) {
                failed.push(Failure {
                    path: path.value(row).into(),
                    reason: failure.value(row).to_string(),
                });
                continue;
            }
            if meta.is_null(row) || samples.is_null(row) {
                return Err(bad(format!("{}: neither a run nor a failure", path.value(row))));
            }
            let m: RunMeta =
                serde_json::from_str(meta.value(row)).map_err(|e| bad(format!("{}: {e}", path.value(row))))?;
            let bytes = samples.value(row);
            if bytes.len() % 32 != 0 {
                return Err(bad(format!("{}: {} sample bytes", path.value(row), bytes.len())));
            }
            let n = bytes.len() / 32;
            let mut values: Vec<Vec<f64>> = bytes
                .chunks_exact(8 * n.max(1))
                .take(4)
                .map(|c| {
                    c.chunks_exact(8)
                        .map(|v| f64::from_le_bytes(v.try_into().expect("8 bytes")))
                        .collect()
                })
                .collect();
            values.resize(4, Vec::new());
            let pos = values.remove(0);
            runs.push(RunResult {
                id: m.id,
                path: m.path,
                line: m.line,
                vehicle: m.vehicle,
                mass_kg: m.mass_kg,
                median_speed_mps: m.median_speed_mps.unwrap_or(f64::NAN),
                counts: m.counts,
                estimated_m: m.estimated_m,
                masked_m: m.masked_m,
                model_share: m.model_share,
                not_finite: m.not_finite,
                vehicle_type: m.vehicle_type,
                band_accuracy: m.band_accuracy,
                track: m.track,
                decreasing: m.decreasing,
                pos,
                values,
            });
        }
    }
    Ok((runs, failed))
}

/// A run's samples as rows of [`estimates_schema`]; NaN (masked) is null.
fn run_batch(key: &RunKey, run: &RunResult) -> DfResult<RecordBatch> {
    let n = run.pos.len();
    if run.values.len() != 3 || run.values.iter().any(|v| v.len() != n) {
        return Err(DataFusionError::Internal(format!(
            "{}: the estimate's channels and positions differ in length",
            key.path.display()
        )));
    }
    let text = |s: &str| Arc::new(StringArray::from(vec![s; n])) as ArrayRef;
    let same = |v: f64| Arc::new(Float64Array::from(vec![v; n])) as ArrayRef;
    let channel = |c: usize| {
        Arc::new(
            run.values[c]
                .iter()
                .map(|v| v.is_finite().then_some(*v))
                .collect::<Float64Array>(),
        ) as ArrayRef
    };
    let columns: Vec<ArrayRef> = vec![
        text(&key.line),
        text(&key.date),
        text(&key.vehicle),
        text(&key.run),
        Arc::new(Int64Array::from_iter_values(0..n as i64)),
        Arc::new(Float64Array::from(run.pos.clone())),
        channel(0),
        channel(1),
        channel(2),
        same(run.mass_kg),
        Arc::new(Float64Array::from(vec![
            run.median_speed_mps
                .is_finite()
                .then_some(run.median_speed_mps);
            n
        ])),
        same(run.estimated_m),
        same(run.masked_m),
    ];
    Ok(RecordBatch::try_new(estimates_schema(), columns)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run through a row and back is the same run, bit for bit: NaN where
    /// masked, a median speed that is not finite, the band accuracies.
    #[test]
    fn runs_travel_as_rows_bit_for_bit() {
        let band = crate::uncertainty::bank::BandAccuracy {
            wavelength_m: vec![[25.0, 10.0], [10.0, 3.0]],
            rms_mm: [("I_vl".to_string(), vec![0.1, 0.2])].into_iter().collect(),
            validated_m: 1234.5,
        };
        let run = RunResult {
            id: "l1/2026-03-01/v1/r1".into(),
            path: "line=l1/date=2026-03-01/vehicle=v1/r1.parquet".into(),
            line: "l1".into(),
            vehicle: "v1".into(),
            mass_kg: 52_000.0,
            median_speed_mps: f64::NAN,
            counts: MaskCounts {
                samples: 3,
                warm_up: 1,
                masked: 1,
                ..MaskCounts::default()
            },
            estimated_m: 0.1 + 0.2,
            masked_m: 1e-300,
            model_share: [("m.json".to_string(), 1.0 / 3.0)].into_iter().collect(),
            not_finite: [("m.json".to_string(), 1)].into_iter().collect(),
            vehicle_type: "e2".into(),
            band_accuracy: Some(vec![(0.75, band)]),
            track: "2".into(),
            decreasing: true,
            pos: vec![0.0, 0.25, f64::MIN_POSITIVE],
            values: vec![vec![f64::NAN, 1.0, -0.0], vec![2.0, f64::NAN, 3.0], vec![4.0, 5.0, 6.0]],
        };
        let fleet = Path::new("/data/fleet");
        let key = RunKey {
            line: "l1".into(),
            date: "2026-03-01".into(),
            vehicle: "v1".into(),
            run: "r1".into(),
            path: fleet.join(&run.path),
        };
        let failure = Failure {
            path: "line=l1/date=2026-03-01/vehicle=v1/bad.parquet".into(),
            reason: "/data/fleet/line=l1/date=2026-03-01/vehicle=v1/bad.parquet: no column t".into(),
        };
        let bad_key = RunKey {
            path: fleet.join(&failure.path),
            ..key.clone()
        };
        let rows = [
            run_row(&key, fleet, Some(&run), None).unwrap(),
            run_row(&bad_key, fleet, None, Some(&failure)).unwrap(),
        ];
        let (runs, failed) = decode_runs(&rows).unwrap();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let back = &runs[0];
        assert_eq!(runs.len(), 1);
        assert_eq!(bits(&back.pos), bits(&run.pos));
        for (a, b) in back.values.iter().zip(&run.values) {
            assert_eq!(bits(a), bits(b));
        }
        assert!(back.median_speed_mps.is_nan());
        assert_eq!(
            (
                &back.id,
                &back.path,
                back.counts,
                back.estimated_m.to_bits(),
                back.masked_m.to_bits()
            ),
            (
                &run.id,
                &run.path,
                run.counts,
                run.estimated_m.to_bits(),
                run.masked_m.to_bits()
            )
        );
        assert_eq!(
            (&back.model_share, &back.not_finite),
            (&run.model_share, &run.not_finite)
        );
        assert_eq!(back.band_accuracy, run.band_accuracy);
        assert_eq!(failed, vec![failure.clone()]);
        // reasons name files as the user named the fleet
        assert_eq!(
            as_given(&failure.reason, fleet, Path::new("fleet")),
            "fleet/line=l1/date=2026-03-01/vehicle=v1/bad.parquet: no column t"
        );
    }
}
