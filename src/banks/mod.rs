//! Model banks as jobs: `bank build` (simulate calibration runs over a mass
//! and speed grid, fit, and choose the cells by singular values) and `bank
//! refit` (refit every cell from a fleet's calibration runs in one pass).
//!
//! Layer: workflows. May import every layer below (`sim`, `compute`,
//! `ident`, `assess`, `uncertainty`); the bank's cells and the singular-value
//! analysis it drives stay in `uncertainty`.

pub mod build;
pub mod refit;
