//! Layer: analysis. The polynomial (ARX / FIR) model form the
//! frequency-domain analysis works on: the kernel's [`Poly`] (the one
//! polynomial type of the engine) with the sample rate and channel names
//! that a frequency axis and a report need. May import `kernel` and `ident`
//! (it reads fitted models), never the workflows above it.
//!
//! The conversion from a fitted [`Model`] lives here, not in `ident`, so
//! that identification does not depend on the analysis layer.

use super::UncertaintyError;
use crate::ident::{Model, Output};
use crate::kernel::Poly;

/// A MIMO polynomial model
/// `y(t) = -sum_{k=1}^{na} A_k y(t-k) + sum_{j} B_j u(t - b_first_lag - j)`
/// at a known sample rate, with named channels.
#[derive(Debug, Clone, PartialEq)]
pub struct PolyModel {
    /// The coefficients: `A_k` row-major `ny * ny` for `k = 1..=na` (empty
    /// for a FIR model), `B_j` row-major `ny * nu`; a negative
    /// `b_first_lag` gives the look-ahead taps of a non-causal FIR.
    pub poly: Poly,
    /// Sample rate the coefficients were identified at.
    pub sample_rate_hz: f64,
    /// The outputs, in row order (e.g. `I_ll`, `I_vl`, `I_e`).
    pub outputs: Vec<Output>,
    /// One name per input (e.g. `acc_lat_left`).
    pub input_names: Vec<String>,
}

impl PolyModel {
    /// Checks the shapes and the sample rate, so that evaluation can index freely.
    pub fn validate(&self) -> Result<(), UncertaintyError> {
        let (ny, nu) = (self.poly.ny, self.poly.nu);
        let (a, b) = (&self.poly.a, &self.poly.b);
        let bad = |why: String| Err(UncertaintyError::InvalidModel(why));
        if ny == 0 || nu == 0 {
            return bad(format!("ny = {} and nu = {} must both be positive", ny, nu));
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return bad(format!(
                "sample_rate_hz = {} is not a positive number",
                self.sample_rate_hz
            ));
        }
        if b.is_empty() {
            return bad("no B coefficients".to_string());
        }
        for (k, a) in a.iter().enumerate() {
            if a.len() != ny * ny {
                return bad(format!(
                    "A_{} has {} entries, expected ny*ny = {}",
                    k + 1,
                    a.len(),
                    ny * ny
                ));
            }
        }
        for (j, b) in b.iter().enumerate() {
            if b.len() != ny * nu {
                return bad(format!("B_{} has {} entries, expected ny*nu = {}", j, b.len(), ny * nu));
            }
        }
        if let Some(x) = a.iter().chain(b.iter()).flatten().find(|x| !x.is_finite()) {
            return bad(format!("coefficient {x} is not finite"));
        }
        if self.outputs.len() != ny {
            return bad(format!("{} output names for ny = {}", self.outputs.len(), ny));
        }
        if self.input_names.len() != nu {
            return bad(format!("{} input names for nu = {}", self.input_names.len(), nu));
        }
        Ok(())
    }

    /// Nyquist frequency in Hz: the top of the range where `G` is defined uniquely.
    pub fn nyquist_hz(&self) -> f64 {
        0.5 * self.sample_rate_hz
    }
}

impl Model {
    /// The polynomial form the frequency-domain analysis reads. (An inherent
    /// method defined in the analysis layer: see the module comment.)
    pub fn poly_model(&self) -> PolyModel {
        if let Some(l) = &self.lpv {
            // The analysis reads an LPV model at its reference condition.
            return self.at_condition(l.speed_ref_mps, l.mass_ref_kg).poly_model();
        }
        PolyModel {
            poly: self.poly(),
            sample_rate_hz: self.sample_rate_hz,
            outputs: self.outputs.clone(),
            input_names: self.inputs.iter().map(|e| e.text().to_string()).collect(),
        }
    }
}
