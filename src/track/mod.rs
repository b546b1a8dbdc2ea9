//! Track irregularities: published spectra, random synthesis, isolated
//! defects, EN 13848 wavelength bands, versine and Welch PSD estimates.
//!
//! Units: chainage and wavelengths in m, irregularities in mm, spatial
//! angular frequency Omega in rad/m, PSDs one-sided in mm^2/(rad/m)
//! (see [`spectrum`]).

pub mod bands;
pub mod defects;
mod fft;
#[cfg(test)]
mod serde_test;
pub mod shape;
pub mod spectrum;
pub mod synth;
pub mod welch;

pub use bands::{band_pass, en_band, versine, versine_gain, Band, TRANSITION_OCTAVES};
pub use defects::{apply_defects, Defect, DefectFile, Rail};
pub use spectrum::{Param, Spectrum};
pub use synth::{synthesize, SynthConfig, MAX_SYNTH_SAMPLES};
pub use welch::welch_psd;

/// Errors of the track module: bad user input, named by the value at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackError {
    #[error("unknown spectrum '{name}' (valid: {valid})")]
    UnknownSpectrum { name: String, valid: String },
    #[error("invalid {name} = {value}: {requirement}")]
    InvalidParameter {
        name: &'static str,
        value: f64,
        requirement: String,
    },
    #[error("track of {samples} samples exceeds the limit of {max}")]
    TooManySamples { samples: usize, max: usize },
    #[error("{}: {reason}", .path.display())]
    DefectFile { path: std::path::PathBuf, reason: String },
    #[error("defect {index}: {reason}")]
    InvalidDefect { index: usize, reason: String },
    #[error("defect {index} at {chainage_m} m touches no sample of the track ({from_m} m to {to_m} m)")]
    DefectOutsideTrack {
        index: usize,
        chainage_m: f64,
        from_m: f64,
        to_m: f64,
    },
}
