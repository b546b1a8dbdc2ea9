//! How our plan nodes cross the wire between client, scheduler and
//! executors: the `estimates` table (client to scheduler, in the logical
//! plan) and its execution plan (scheduler to executors), each as a tag
//! and the JSON of its [`EstimatesSpec`] (the bank's files inside). Every
//! other node goes to Ballista's own codecs, which ours wrap, so the same
//! codec serves every plan on every process. Our aggregate
//! (`merge_grams`) travels by name and is known to every process's codec.

use super::estimates::{EstimatesExec, EstimatesSpec, EstimatesTable};
use super::grams::{MergeGrams, MERGE_GRAMS};
use ballista_core::serde::{BallistaLogicalExtensionCodec, BallistaPhysicalExtensionCodec};
use datafusion::arrow::datatypes::SchemaRef;
use datafusion::catalog::TableProvider;
use datafusion::common::{DataFusionError, Result as DfResult, TableReference};
use datafusion::datasource::file_format::FileFormatFactory;
use datafusion::execution::TaskContext;
use datafusion::logical_expr::{AggregateUDF, Extension, LogicalPlan};
use datafusion::physical_plan::ExecutionPlan;
use datafusion_proto::logical_plan::LogicalExtensionCodec;
use datafusion_proto::physical_plan::{PhysicalExtensionCodec, PhysicalProtoConverterExtension};
use serde::{Deserialize, Serialize};
use std::any::Any;
use std::sync::Arc;

/// Starts our encodings. Ballista's are protobuf messages, and no protobuf
/// message starts with `f`: 0x66 as a field key means wire type 6, which
/// does not exist.
const TABLE_TAG: &[u8] = b"fleetgeom.estimates-table/1\n";
const EXEC_TAG: &[u8] = b"fleetgeom.estimates-exec/1\n";

fn encode_err(e: serde_json::Error) -> DataFusionError {
    DataFusionError::Internal(format!("cannot encode the estimates plan: {e}"))
}

fn decode_err(e: serde_json::Error) -> DataFusionError {
    DataFusionError::Plan(format!(
        "cannot decode the estimates plan ({e}): are client, scheduler and executors the same fleetgeom version?"
    ))
}

/// The logical codec of every fleetgeom session and cluster process.
#[derive(Debug, Default)]
pub struct FleetLogicalCodec {
    inner: BallistaLogicalExtensionCodec,
}

impl LogicalExtensionCodec for FleetLogicalCodec {
    fn try_decode(&self, buf: &[u8], inputs: &[LogicalPlan], ctx: &TaskContext) -> DfResult<Extension> {
        self.inner.try_decode(buf, inputs, ctx)
    }

    fn try_encode(&self, node: &Extension, buf: &mut Vec<u8>) -> DfResult<()> {
        self.inner.try_encode(node, buf)
    }

    fn try_decode_table_provider(
        &self,
        buf: &[u8],
        table_ref: &TableReference,
        schema: SchemaRef,
        ctx: &TaskContext,
    ) -> DfResult<Arc<dyn TableProvider>> {
        match buf.strip_prefix(TABLE_TAG) {
            Some(json) => {
                let spec: EstimatesSpec = serde_json::from_slice(json).map_err(decode_err)?;
                Ok(Arc::new(EstimatesTable { spec: Arc::new(spec) }))
            }
            None => self.inner.try_decode_table_provider(buf, table_ref, schema, ctx),
        }
    }

    fn try_encode_table_provider(
        &self,
        table_ref: &TableReference,
        node: Arc<dyn TableProvider>,
        buf: &mut Vec<u8>,
    ) -> DfResult<()> {
        match (node.as_ref() as &dyn Any).downcast_ref::<EstimatesTable>() {
            Some(t) => {
                buf.extend_from_slice(TABLE_TAG);
                serde_json::to_writer(buf, t.spec.as_ref()).map_err(encode_err)
            }
            None => self.inner.try_encode_table_provider(table_ref, node, buf),
        }
    }

    fn try_decode_udaf(&self, name: &str, buf: &[u8]) -> DfResult<Arc<AggregateUDF>> {
        our_udaf(name).map_or_else(|| self.inner.try_decode_udaf(name, buf), Ok)
    }

    fn try_encode_udaf(&self, node: &AggregateUDF, buf: &mut Vec<u8>) -> DfResult<()> {
        self.inner.try_encode_udaf(node, buf)
    }

    fn try_decode_file_format(&self, buf: &[u8], ctx: &TaskContext) -> DfResult<Arc<dyn FileFormatFactory>> {
        self.inner.try_decode_file_format(buf, ctx)
    }

    fn try_encode_file_format(&self, buf: &mut Vec<u8>, node: Arc<dyn FileFormatFactory>) -> DfResult<()> {
        self.inner.try_encode_file_format(buf, node)
    }
}

/// Our aggregates by name: a process that has not registered them (a
/// scheduler, an executor) still decodes plans that use them.
fn our_udaf(name: &str) -> Option<Arc<AggregateUDF>> {
    (name == MERGE_GRAMS).then(|| Arc::new(AggregateUDF::from(MergeGrams::new())))
}

/// What the execution plan's encoding holds beside the spec.
#[derive(Serialize, Deserialize)]
struct ExecPayload {
    spec: EstimatesSpec,
    projection: Option<Vec<usize>>,
}

/// The physical codec of every fleetgeom session and cluster process.
#[derive(Debug, Default)]
pub struct FleetPhysicalCodec {
    inner: BallistaPhysicalExtensionCodec,
}

impl PhysicalExtensionCodec for FleetPhysicalCodec {
    fn try_decode(
        &self,
        buf: &[u8],
        inputs: &[Arc<dyn ExecutionPlan>],
        ctx: &TaskContext,
        proto_converter: &dyn PhysicalProtoConverterExtension,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        match buf.strip_prefix(EXEC_TAG) {
            Some(json) => {
                let p: ExecPayload = serde_json::from_slice(json).map_err(decode_err)?;
                let [input] = inputs else {
                    return Err(DataFusionError::Plan(format!(
                        "the estimates plan has one input, not {}",
                        inputs.len()
                    )));
                };
                Ok(Arc::new(
                    EstimatesExec::over(Arc::new(p.spec), p.projection, Arc::clone(input))?.decoded(),
                ))
            }
            None => self.inner.try_decode(buf, inputs, ctx, proto_converter),
        }
    }

    fn try_encode(
        &self,
        node: Arc<dyn ExecutionPlan>,
        buf: &mut Vec<u8>,
        proto_converter: &dyn PhysicalProtoConverterExtension,
    ) -> DfResult<()> {
        match (node.as_ref() as &dyn Any).downcast_ref::<EstimatesExec>() {
            Some(e) => {
                buf.extend_from_slice(EXEC_TAG);
                let p = ExecPayload {
                    spec: e.spec().as_ref().clone(),
                    projection: e.projection().map(<[usize]>::to_vec),
                };
                serde_json::to_writer(buf, &p).map_err(encode_err)
            }
            None => self.inner.try_encode(node, buf, proto_converter),
        }
    }

    fn try_decode_udaf(&self, name: &str, buf: &[u8]) -> DfResult<Arc<AggregateUDF>> {
        our_udaf(name).map_or_else(|| self.inner.try_decode_udaf(name, buf), Ok)
    }

    fn try_encode_udaf(&self, node: &AggregateUDF, buf: &mut Vec<u8>) -> DfResult<()> {
        self.inner.try_encode_udaf(node, buf)
    }
}
