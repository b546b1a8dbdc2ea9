//! The table function `estimates('BANK')`: the nightly job's map (each
//! recording read, its input faults masked, estimated by the bank's models
//! and blended, `nightly::estimate_runs`) as a table, one partition per
//! recording file, so that a cluster spreads the files over its executors.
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
use crate::compute::CpuBackend;
use crate::data::outputs::check_component;
use crate::data::FleetEntry;
use crate::nightly::select::LoadedBank;
use crate::nightly::{estimate_runs, NightlyParams, RunResult};
use crate::uncertainty::bank::Bank;
use datafusion::arrow::array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use datafusion::arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use datafusion::catalog::{Session, TableFunctionArgs, TableFunctionImpl, TableProvider};
use datafusion::common::tree_node::TreeNodeRecursion;
use datafusion::common::{DataFusionError, Result as DfResult, ScalarValue};
use datafusion::datasource::TableType;
use datafusion::execution::TaskContext;
use datafusion::logical_expr::{BinaryExpr, Expr, Operator, TableProviderFilterPushDown};
use datafusion::physical_expr::{EquivalenceProperties, PhysicalExpr};
use datafusion::physical_plan::empty::EmptyExec;
use datafusion::physical_plan::execution_plan::{Boundedness, EmissionType};
use datafusion::physical_plan::stream::RecordBatchStreamAdapter;
use datafusion::physical_plan::{
    DisplayAs, DisplayFormatType, ExecutionPlan, Partitioning, PlanProperties, ReplaceChildrenOptions,
    SendableRecordBatchStream,
};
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

    /// Loads the bank from its files, through a private temporary folder
    /// (removed again), so that every check of `LoadedBank::load` and
    /// `Model::load` runs on the executor too.
    pub fn load(&self) -> Result<LoadedBank, EngineError> {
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
        let loaded = (|| {
            for (name, text) in &self.files {
                std::fs::write(dir.join(name), text).map_err(|e| bad(format!("cannot unpack {name}: {e}")))?;
            }
            let at = match (self.single_model, self.files.first()) {
                (true, Some((name, _))) => dir.join(name),
                _ => dir.clone(),
            };
            LoadedBank::load(&at).map_err(|e| bad(e.to_string()))
        })();
        let _ = std::fs::remove_dir_all(&dir);
        loaded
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
    fn of(e: &FleetEntry) -> RunKey {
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
    pub bank: BankFiles,
    pub params: MapParams,
}

/// `estimates('BANK')`, bound to one fleet; it remembers the banks the
/// session's queries named (outputs must not replace them).
#[derive(Debug)]
pub struct EstimatesFunction {
    fleet: PathBuf,
    runs: Vec<RunKey>,
    banks: Mutex<Vec<PathBuf>>,
}

impl EstimatesFunction {
    pub fn new(fleet: PathBuf, entries: Vec<FleetEntry>) -> EstimatesFunction {
        EstimatesFunction {
            fleet,
            runs: entries.iter().map(RunKey::of).collect(),
            banks: Mutex::new(Vec::new()),
        }
    }

    /// The banks named by the queries planned so far.
    pub fn banks_used(&self) -> Vec<PathBuf> {
        self.banks.lock().map(|b| b.clone()).unwrap_or_default()
    }
}

impl TableFunctionImpl for EstimatesFunction {
    fn call_with_args(&self, args: TableFunctionArgs) -> DfResult<Arc<dyn TableProvider>> {
        let bank = match args.exprs() {
            [Expr::Literal(
                ScalarValue::Utf8(Some(s)) | ScalarValue::LargeUtf8(Some(s)) | ScalarValue::Utf8View(Some(s)),
                _,
            )] => PathBuf::from(s),
            _ => {
                return Err(DataFusionError::Plan(
                    "estimates('BANK'): give one text argument, the bank folder or a model file".into(),
                ))
            }
        };
        let files = BankFiles::read(&bank).map_err(|e| DataFusionError::Plan(e.to_string()))?;
        if let Ok(mut b) = self.banks.lock() {
            b.push(bank);
        }
        Ok(Arc::new(EstimatesTable {
            spec: Arc::new(EstimatesSpec {
                fleet: self.fleet.clone(),
                runs: self.runs.clone(),
                bank: files,
                params: MapParams::of(&NightlyParams::default()),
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
        estimates_schema()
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
            let schema = project_schema(projection.map(Vec::as_slice))?;
            return Ok(Arc::new(EmptyExec::new(schema)));
        }
        let spec = EstimatesSpec {
            runs,
            ..(*self.spec).clone()
        };
        Ok(Arc::new(EstimatesExec::new(Arc::new(spec), projection.cloned())?))
    }
}

fn project_schema(projection: Option<&[usize]>) -> DfResult<SchemaRef> {
    let full = estimates_schema();
    Ok(match projection {
        Some(p) => Arc::new(full.project(p)?),
        None => full,
    })
}

/// Estimates one recording per partition.
#[derive(Debug)]
pub struct EstimatesExec {
    spec: Arc<EstimatesSpec>,
    projection: Option<Vec<usize>>,
    props: Arc<PlanProperties>,
}

impl EstimatesExec {
    pub fn new(spec: Arc<EstimatesSpec>, projection: Option<Vec<usize>>) -> DfResult<EstimatesExec> {
        let schema = project_schema(projection.as_deref())?;
        let props = PlanProperties::new(
            EquivalenceProperties::new(schema),
            Partitioning::UnknownPartitioning(spec.runs.len()),
            EmissionType::Incremental,
            Boundedness::Bounded,
        );
        Ok(EstimatesExec {
            spec,
            projection,
            props: Arc::new(props),
        })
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
            "EstimatesExec: runs={}, bank={}",
            self.spec.runs.len(),
            self.spec.bank.origin.display()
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
        Vec::new()
    }

    fn apply_expressions(
        &self,
        _f: &mut dyn FnMut(&Arc<dyn PhysicalExpr>) -> DfResult<TreeNodeRecursion>,
    ) -> DfResult<TreeNodeRecursion> {
        Ok(TreeNodeRecursion::Continue)
    }

    // a leaf: there are no children to replace
    fn replace_children(
        self: Arc<Self>,
        _children: Vec<Arc<dyn ExecutionPlan>>,
        _options: ReplaceChildrenOptions,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        Ok(self)
    }

    fn with_new_children(self: Arc<Self>, _children: Vec<Arc<dyn ExecutionPlan>>) -> DfResult<Arc<dyn ExecutionPlan>> {
        Ok(self)
    }

    fn execute(&self, partition: usize, _context: Arc<TaskContext>) -> DfResult<SendableRecordBatchStream> {
        let spec = Arc::clone(&self.spec);
        let projection = self.projection.clone();
        // the map is CPU work on rayon: it runs off the async threads
        let batch = async move {
            tokio::task::spawn_blocking(move || estimate_partition(&spec, partition, projection.as_deref()))
                .await
                .map_err(|e| DataFusionError::Execution(format!("estimates: {e}")))?
        };
        Ok(Box::pin(RecordBatchStreamAdapter::new(
            self.schema(),
            futures::stream::once(batch),
        )))
    }
}

/// The rows of one recording (partition `i`), projected.
pub fn estimate_partition(spec: &EstimatesSpec, i: usize, projection: Option<&[usize]>) -> DfResult<RecordBatch> {
    let key = spec
        .runs
        .get(i)
        .ok_or_else(|| DataFusionError::Internal(format!("estimates: no partition {i}")))?;
    let bank = spec
        .bank
        .load()
        .map_err(|e| DataFusionError::Execution(e.to_string()))?;
    let (runs, failed) = estimate_runs(&spec.fleet, &[key.entry()], &bank, &spec.params.params(), &CpuBackend);
    if let Some(f) = failed.first() {
        return Err(DataFusionError::Execution(format!(
            "{}: {}",
            spec.fleet.join(&f.path).display(),
            f.reason
        )));
    }
    let run = runs
        .first()
        .ok_or_else(|| DataFusionError::Execution(format!("{}: no estimate", key.path.display())))?;
    let batch = run_batch(key, run)?;
    Ok(match projection {
        Some(p) => batch.project(p)?,
        None => batch,
    })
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
