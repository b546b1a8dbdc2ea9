//! Physically plausible ranges of the recorded quantities. A value outside
//! its range is not a measurement but a fault (a corrupt file, a unit
//! mix-up, a converter's sentinel such as 1e300), and the readers refuse the
//! file with one line naming the column, row and value, instead of letting
//! it reach a fit or an estimate where it turns into a wrong-looking result
//! with a misleading cause. The ranges are wide on purpose: no real
//! recording comes near them, so a refusal always means a broken file.
//!
//! Why refuse rather than mask single samples: every consumer of a
//! recording (the fit's Gram sums, the recursive filters of an estimate)
//! treats a sample as data, and one masked (NaN) sample would spoil a whole
//! fit or the rest of a run's estimate without saying why.

use super::DataError;
use std::path::Path;

/// A closed range `lo..=hi` with the unit the messages quote.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plausible {
    pub lo: f64,
    pub hi: f64,
    pub unit: &'static str,
}

/// Accelerations `acc_*`, m/s^2: +-500 (about 50 g). Car-body floor
/// accelerations in service stay within a few m/s^2 (ride comfort limits
/// are near 1 to 3 m/s^2), bogie frames within a few tens, and axle boxes
/// within some tens away from impacts (simulated at 500 Hz on the rough
/// held-out track of docs/accuracy.md at 28.5 m/s: peaks of 23 m/s^2); the
/// accelerometers fitted there have full scales of 2 to 50 g. A file in
/// mm/s^2 instead of m/s^2 lands outside, as it should.
pub const ACCELERATION: Plausible = Plausible {
    lo: -500.0,
    hi: 500.0,
    unit: "m/s^2",
};

/// Forward speed, m/s: 0 to 150 (540 km/h). The fastest passenger service
/// runs at 350 km/h (97 m/s) and the wheel-on-rail record is 575 km/h
/// (160 m/s) on a specially prepared train; a recording of a service train
/// above 150 m/s is a fault. Speed is a magnitude: negative is a fault too.
pub const SPEED: Plausible = Plausible {
    lo: 0.0,
    hi: 150.0,
    unit: "m/s",
};

/// Rail irregularities (truth `irr_*`, Track files), mm: +-1000. The
/// immediate-action limits of EN 13848-5 are a few tens of mm; the roughest
/// synthetic class (`fra1`) peaks near 220 mm over 200 km (rms 50 mm), and
/// the limit leaves room for longer wavelengths than the synthesis uses. A
/// metre is no longer a track geometry, and a column in um lands outside.
pub const IRREGULARITY: Plausible = Plausible {
    lo: -1000.0,
    hi: 1000.0,
    unit: "mm",
};

/// Curvature, 1/m: +-0.01 (a 100 m radius, tighter than any line's).
pub const CURVATURE: Plausible = Plausible {
    lo: -0.01,
    hi: 0.01,
    unit: "1/m",
};
/// Cant, mm: 0 to 250 (EN 13803 allows 180).
pub const CANT: Plausible = Plausible {
    lo: 0.0,
    hi: 250.0,
    unit: "mm",
};

/// Chainage `x`, `x_reported`, m: +-10 000 km, longer than any railway line
/// (the Trans-Siberian is 9 289 km).
pub const CHAINAGE: Plausible = Plausible {
    lo: -1.0e7,
    hi: 1.0e7,
    unit: "m",
};

/// Time `t`, s: +-1e10 (317 years), so that clock times in Unix seconds
/// pass and a sentinel does not.
pub const TIME: Plausible = Plausible {
    lo: -1.0e10,
    hi: 1.0e10,
    unit: "s",
};

/// `sample_rate_hz` metadata: above 0 and at most 1 MHz (vibration data
/// loggers sample at up to some tens of kHz).
pub const SAMPLE_RATE: Plausible = Plausible {
    lo: 0.0,
    hi: 1.0e6,
    unit: "Hz",
};

/// `mass_kg` metadata, the vehicle's mass: above 0 and at most 1 000 t (the
/// heaviest locomotives and loaded wagons weigh some 200 t).
pub const MASS: Plausible = Plausible {
    lo: 0.0,
    hi: 1.0e6,
    unit: "kg",
};

impl Plausible {
    pub fn contains(&self, v: f64) -> bool {
        v >= self.lo && v <= self.hi
    }

    /// `0..150 m/s`, as the messages quote it.
    pub fn describe(&self) -> String {
        format!("{}..{} {}", short(self.lo), short(self.hi), self.unit)
    }
}

/// A number as a person reads it: `1e300` rather than 301 digits.
pub fn short(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 || (1e-3..1e6).contains(&a) || !a.is_finite() {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// Fails on the first sample that is not finite or lies outside `range`;
/// the message counts the samples outside, so that a single spike and a
/// column in the wrong unit read differently.
pub fn check_column(path: &Path, column: &str, values: &[f64], range: Plausible) -> Result<(), DataError> {
    let bad = |row: usize, what: String| DataError::BadValue {
        path: path.to_path_buf(),
        column: column.to_string(),
        row,
        what,
    };
    if let Some(row) = values.iter().position(|v| !v.is_finite()) {
        return Err(bad(
            row,
            format!("value {} is not finite (null, NaN or infinity)", values[row]),
        ));
    }
    let Some(row) = values.iter().position(|v| !range.contains(*v)) else {
        return Ok(());
    };
    let outside = values.iter().filter(|v| !range.contains(**v)).count();
    Err(bad(
        row,
        format!(
            "{} {} is outside the plausible range {} ({outside} of {} samples outside)",
            short(values[row]),
            range.unit,
            range.describe(),
            values.len()
        ),
    ))
}

/// Checks a metadata number against `range`, whose lower end is excluded
/// (a rate or a mass of zero is as wrong as a negative one).
pub fn check_meta(path: &Path, key: &str, v: f64, range: Plausible) -> Result<(), DataError> {
    if v > range.lo && v <= range.hi {
        return Ok(());
    }
    Err(DataError::meta(
        path,
        key,
        format!(
            "{} {} is outside the plausible range: above {} and at most {} {}",
            short(v),
            range.unit,
            short(range.lo),
            short(range.hi),
            range.unit
        ),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_read_short_and_ranges_are_closed() {
        assert_eq!(short(1e300), "1e300");
        assert_eq!(short(-2.5e-7), "-2.5e-7");
        assert_eq!(short(150.0), "150");
        assert_eq!(short(0.0), "0");
        assert_eq!(short(-1e7), "-1e7");
        assert!(SPEED.contains(0.0) && SPEED.contains(-0.0) && SPEED.contains(150.0));
        assert!(!SPEED.contains(150.000001) && !SPEED.contains(f64::NAN));
        assert_eq!(CHAINAGE.describe(), "-1e7..1e7 m");
    }
}
