//! The polynomial (ARX / FIR) model form the frequency-domain analysis works on.
//!
//! The identification engine converts its fitted models into this form, so the
//! uncertainty study never depends on how a model was estimated.

use serde::{Deserialize, Serialize};

use super::UncertaintyError;

/// A MIMO polynomial model
/// `y(t) = -sum_{k=1}^{na} A_k y(t-k) + sum_{j} B_j u(t - b_first_lag - j)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolyModel {
    /// Number of outputs.
    pub ny: usize,
    /// Number of inputs.
    pub nu: usize,
    /// `A_k`, row-major `ny * ny`, for `k = 1..=na` (empty for a FIR model).
    pub a: Vec<Vec<f64>>,
    /// `B_j`, row-major `ny * nu`, for `j = 0..`.
    pub b: Vec<Vec<f64>>,
    /// Lag of `B_0`: 1 means the first term is `u(t-1)`; negative values are
    /// look-ahead taps of a non-causal FIR.
    pub b_first_lag: i32,
    /// Sample rate the coefficients were identified at.
    pub sample_rate_hz: f64,
    /// One name per output (e.g. `I_ll`, `I_vl`, `I_e`).
    pub output_names: Vec<String>,
    /// One name per input (e.g. `acc_lat_left`).
    pub input_names: Vec<String>,
}

impl PolyModel {
    /// Checks the shapes and the sample rate, so that evaluation can index freely.
    pub fn validate(&self) -> Result<(), UncertaintyError> {
        let bad = |why: String| Err(UncertaintyError::InvalidModel(why));
        if self.ny == 0 || self.nu == 0 {
            return bad(format!("ny = {} and nu = {} must both be positive", self.ny, self.nu));
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return bad(format!(
                "sample_rate_hz = {} is not a positive number",
                self.sample_rate_hz
            ));
        }
        if self.b.is_empty() {
            return bad("no B coefficients".to_string());
        }
        for (k, a) in self.a.iter().enumerate() {
            if a.len() != self.ny * self.ny {
                return bad(format!(
                    "A_{} has {} entries, expected ny*ny = {}",
                    k + 1,
                    a.len(),
                    self.ny * self.ny
                ));
            }
        }
        for (j, b) in self.b.iter().enumerate() {
            if b.len() != self.ny * self.nu {
                return bad(format!(
                    "B_{} has {} entries, expected ny*nu = {}",
                    j,
                    b.len(),
                    self.ny * self.nu
                ));
            }
        }
        if let Some(x) = self.a.iter().chain(self.b.iter()).flatten().find(|x| !x.is_finite()) {
            return bad(format!("coefficient {x} is not finite"));
        }
        if self.output_names.len() != self.ny {
            return bad(format!("{} output names for ny = {}", self.output_names.len(), self.ny));
        }
        if self.input_names.len() != self.nu {
            return bad(format!("{} input names for nu = {}", self.input_names.len(), self.nu));
        }
        Ok(())
    }

    /// Nyquist frequency in Hz: the top of the range where `G` is defined uniquely.
    pub fn nyquist_hz(&self) -> f64 {
        0.5 * self.sample_rate_hz
    }
}
