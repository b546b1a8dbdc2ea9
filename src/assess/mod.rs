//! Assessment of estimates against truth and of track against EN 13848 limits.

pub mod defects;
pub mod grading;
pub mod metrics;
pub mod report;
pub mod validate;
pub mod warning;
