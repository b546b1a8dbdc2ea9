//! Layer: identification. The sampling grid shared by the fit (which puts
//! data on it) and the model (which records it); its own module so that
//! neither of the two has to import the other for it. Imports nothing.

/// The uniform grid a model's signals are sampled on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Grid {
    /// Time samples at this rate, Hz (the thesis's choice).
    Time(f64),
    /// Chainage samples this far apart, m. The wheel-rail geometry (bogie
    /// and wheelset spacing) then sits at the same lags whatever the speed,
    /// so one model serves runs whose speed varies.
    Distance(f64),
}
