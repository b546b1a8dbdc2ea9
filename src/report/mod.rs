//! Plots (SVG) and the self-contained HTML validation report.
//!
//! Layer: presentation of analysis results; read only by the CLI.

pub mod html;
pub mod svg;
