//! Assessment of estimates against truth and of track against EN 13848 limits.
//!
//! Layer: analysis (above `ident`). May import `kernel`, `compute` (a
//! backend to estimate with), `ident`, `data` and `track`; never the
//! workflows or the CLI.

pub mod defects;
pub mod grading;
pub mod metrics;
pub mod report;
pub mod validate;
pub mod warning;
