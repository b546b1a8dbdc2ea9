//! Plots (SVG) and the self-contained HTML validation report.

pub mod html;
pub mod svg;
