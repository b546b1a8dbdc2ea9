//! fleetgeom: railway track irregularities estimated from the car-body
//! accelerations of ordinary passenger trains, for a whole fleet at once.
//!
//! Data flow (DESIGN.md): `track` and `vehicle` feed `sim`, which writes
//! recordings (`data`); `ident` fits inverse models from them; `assess`,
//! `uncertainty` and `report` judge the models and the track.
//!
//! Layers, bottom to top (a module imports only from its own layer and
//! the ones below; `tests/layers.rs` checks it): data (`data`, `rng`,
//! `batch`) -> domain (`track`, `vehicle`, `sim`) -> kernels (`simd`,
//! `kernel`) -> compute backends (`compute`, `gpu`) -> identification
//! (`ident`, `synthetic`) -> analysis (`assess`, `uncertainty`, `report`) ->
//! workflows (`nightly`, `accuracy`, `banks`); the binary's `cli` sits on
//! top. `docs/ARCHITECTURE.md` says where a new piece goes.

pub mod accuracy;
pub mod assess;
pub mod banks;
pub mod batch;
pub mod compute;
pub mod data;
#[cfg(feature = "cluster")]
pub mod engine;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod ident;
pub mod ingest;
pub mod kernel;
pub mod nightly;
pub mod report;
pub mod rng;
pub mod sim;
pub mod simd;
pub mod synthetic;
pub mod track;
pub mod uncertainty;
pub mod vehicle;
