//! Frequency-domain study of model uncertainty (thesis Chapter 4): frequency
//! responses of polynomial models, singular values, additive uncertainty
//! `Delta = G_variant - G_nominal` against the maintenance standards, the
//! singular value plot, and the design of a model bank over mass and speed.
//!
//! Layer: analysis. Imports `kernel`, `ident`, `data` and `assess` only;
//! the jobs that build and refit banks are in `crate::banks`.

pub mod band;
pub mod bank;
pub mod freq;
pub mod plot;
pub mod poly;
pub mod report;
pub mod svd;

use crate::ident::Output;
pub use band::dominant_band;
pub use bank::{select_cells, AxisCell, Bank, BankCell, BankError, BankKind};
pub use freq::{freq_response, freq_response_hz, CMatrix};
pub use plot::{sigma_curves, sigma_plot_svg, SigmaCurves};
pub use poly::PolyModel;
pub use report::{
    additive_delta, analyse, format_table, log_grid, thesis_standards_mm, worst_case, UncertaintyReport, VariantReport,
    WorstCase, MAX_GRID_POINTS,
};
pub use svd::{sigma, singular_values, svd, ComplexSvd};

/// Why an uncertainty computation could not be done.
#[derive(Debug, thiserror::Error)]
pub enum UncertaintyError {
    #[error("invalid model: {0}")]
    InvalidModel(String),
    #[error("model '{variant}' does not match nominal '{nominal}': {why}")]
    ModelMismatch {
        nominal: String,
        variant: String,
        why: String,
    },
    #[error("frequency {0} is not a finite number")]
    InvalidFrequency(f64),
    #[error("frequency {f_hz} Hz is above the Nyquist frequency {nyquist_hz} Hz")]
    AboveNyquist { f_hz: f64, nyquist_hz: f64 },
    #[error("A(e^jw) is singular at w = {omega_rad_per_sample} rad/sample (pole on the unit circle)")]
    SingularDenominator { omega_rad_per_sample: f64 },
    #[error("matrix is empty")]
    EmptyMatrix,
    #[error("matrix has a non-finite entry")]
    NonFiniteMatrix,
    #[error("SVD did not converge")]
    SvdNoConvergence,
    #[error("band [{lo_hz}, {hi_hz}] Hz is invalid: need 0 < lo <= hi <= Nyquist ({nyquist_hz} Hz)")]
    InvalidBand { lo_hz: f64, hi_hz: f64, nyquist_hz: f64 },
    #[error("grid_points = {0}: need 2 to {max} frequencies (exactly 1 only for a single-frequency band)", max = report::MAX_GRID_POINTS)]
    InvalidGrid(usize),
    #[error("no maintenance standard given for output '{0}'")]
    MissingStandard(Output),
    #[error("maintenance standard for '{name}' is {value} mm: must be a positive number")]
    InvalidStandard { name: Output, value: f64 },
    #[error("share {0} must lie in (0, 1]")]
    InvalidShare(f64),
    #[error("sample rate {0} Hz must be a positive number")]
    InvalidSampleRate(f64),
    #[error("signal has {0} samples: need at least 8")]
    SignalTooShort(usize),
    #[error("signal has a non-finite sample")]
    NonFiniteSignal,
    #[error("signals carry no power outside DC")]
    NoSignalPower,
}
