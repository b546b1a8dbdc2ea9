//! The documented ranges of every fit parameter and model-file field, and
//! the memory a job may use. Everything here is checked before the work it
//! guards allocates anything, so that a typo (`--lead 1000000`) is one line
//! on stderr instead of an allocation abort or an hour of swapping.
//!
//! | parameter (flag)          | range                                        |
//! |---------------------------|----------------------------------------------|
//! | `--na` (every entry)      | 0 ..= [`MAX_NA`], outputs x na <= [`MAX_COMPANION`] |
//! | `--nb`, `--nk`            | 0 ..= [`MAX_LAG`]                            |
//! | `--lead`, `--lag`         | 0 ..= [`MAX_LAG`]                            |
//! | `--orders A..B`           | 1 <= A <= B <= [`MAX_NA`]                    |
//! | `--rate`                  | [`MIN_RATE_HZ`] ..= [`MAX_RATE_HZ`] Hz       |
//! | `--step-m`                | [`MIN_STEP_M`] ..= [`MAX_STEP_M`] m          |
//! | `--ridge`                 | 0 ..= [`MAX_RIDGE`], finite                  |
//! | `--train-from/--train-to` | finite, from < to                            |
//! | `--lpv-*-order`           | 0 ..= [`MAX_LPV_ORDER`]                      |
//! | `--input`                 | 1 ..= [`MAX_INPUTS`] distinct expressions    |
//! | `--output`                | at least one, each at most once              |
//!
//! A fit also needs [`MIN_ROWS_PER_PARAMETER`] usable rows per parameter of
//! each output (and warns below [`ADVISED_ROWS_PER_PARAMETER`]), a segment
//! longer than the model's history, and an estimated
//! peak memory (see [`MemoryEstimate`]) within the limit of
//! [`memory_limit_bytes`].
//!
//! Layer: identification (above `kernel` and `compute`, below the analysis
//! layer). May import `kernel`, `compute`, `data`, `track` and the rest of
//! `ident`; never `assess`, `uncertainty`, the workflows or the CLI.

use super::structure::Structure;
use super::IdentError;
use crate::data::footprint::FileShape;
use crate::data::Projection;
/// The stability check's size limit belongs to the kernel that runs it.
pub use crate::kernel::poly::{companion_fits, MAX_COMPANION};

/// Largest ARX output order (of one output; with several, see
/// [`MAX_COMPANION`]). The thesis uses na = 10.
pub const MAX_NA: usize = 1000;
/// Largest input order, input delay, FIR look-ahead or look-behind, in
/// samples (500 s at 20 Hz, 5 km on a 0.5 m grid).
pub const MAX_LAG: usize = 10_000;
/// Model sample rates, Hz: accelerometers sample at tens of Hz to tens of kHz.
pub const MIN_RATE_HZ: f64 = 0.1;
pub const MAX_RATE_HZ: f64 = 1e6;
/// Chainage grid steps, m.
pub const MIN_STEP_M: f64 = 1e-3;
pub const MAX_STEP_M: f64 = 100.0;
/// Ridge factors: the standardised normal matrix has diagonal ~ rows, so a
/// ridge of 1 already halves the coefficients; far larger ones only
/// overflow.
pub const MAX_RIDGE: f64 = 1e6;
/// LPV polynomial orders in speed and in mass.
pub const MAX_LPV_ORDER: usize = 6;
/// Base input channels of one model.
pub const MAX_INPUTS: usize = 64;
/// Usable rows a fit needs per parameter of each output. With N rows and p
/// white regressors the normal matrix has condition about
/// ((1 + sqrt(p/N)) / (1 - sqrt(p/N)))^2 (Marchenko-Pastur): 14 at N = 3p,
/// unbounded as N approaches p, where the fit reproduces noise exactly (RMS
/// 0, condition 1e308). Fewer rows are refused.
pub const MIN_ROWS_PER_PARAMETER: usize = 3;
/// Below this many rows per parameter a fit is accepted with a warning: the
/// one-step loss it reports is optimistic by the factor (N - p) / N (10 %
/// here) and the coefficients are noisy.
pub const ADVISED_ROWS_PER_PARAMETER: usize = 10;
/// Largest |coefficient| a model file may hold, in physical units. Fitted
/// inverse models are many orders below; larger values come from a broken
/// fit or file, and their free run loses every digit to cancellation.
pub const MAX_COEFFICIENT: f64 = 1e12;
/// Largest model file read: far above any model within the ranges above
/// that fits in memory, and bounded before the file is read.
pub const MAX_MODEL_FILE_BYTES: u64 = 256 << 20;
/// The default memory limit is this share of the physical memory.
pub const DEFAULT_MEMORY_SHARE: f64 = 0.5;
/// Physical memory assumed where it cannot be read.
const FALLBACK_PHYSICAL_BYTES: u64 = 8 << 30;

/// The memory limit of a job: `user` (e.g. from `--max-memory`) when given,
/// else [`DEFAULT_MEMORY_SHARE`] of the physical memory (on Linux the
/// smaller of `/proc/meminfo`'s MemTotal and a cgroup v2 `memory.max`;
/// elsewhere an assumed 8 GiB).
pub fn memory_limit_bytes(user: Option<u64>) -> u64 {
    user.unwrap_or_else(|| (physical_memory_bytes() as f64 * DEFAULT_MEMORY_SHARE) as u64)
}

/// Physical memory available to this process, bytes.
pub fn physical_memory_bytes() -> u64 {
    let total = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| meminfo_total(&t))
        .unwrap_or(FALLBACK_PHYSICAL_BYTES);
    // A container's own limit, where there is one ("max" means none).
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
        .ok()
        .and_then(|t| t.trim().parse::<u64>().ok());
    cgroup.map_or(total, |c| c.min(total))
}

/// MemTotal from the text of /proc/meminfo, in bytes.
fn meminfo_total(text: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// Bytes as a short human figure (GiB, MiB or KiB).
pub use crate::data::footprint::human_bytes;

/// A number as a message shows it: plain where that is short, else in
/// exponent form (Rust prints 1e300 with 301 digits).
pub fn fmt_num(v: f64) -> String {
    if v == 0.0 || !v.is_finite() || (1e-4..1e9).contains(&v.abs()) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// A parameter outside its range: the error every guard here returns.
pub(crate) fn param(flag: &str, value: impl std::fmt::Display, rule: impl Into<String>) -> IdentError {
    IdentError::Param {
        flag: flag.to_string(),
        value: value.to_string(),
        rule: rule.into(),
    }
}

/// `v` finite and within `lo..=hi`.
pub(crate) fn check_range(flag: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<(), IdentError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(param(
            flag,
            fmt_num(v),
            format!("must be a finite number from {} to {}{unit}", fmt_num(lo), fmt_num(hi)),
        ))
    }
}

/// A ridge factor: finite, >= 0 and at most [`MAX_RIDGE`].
pub fn check_ridge(ridge: f64) -> Result<(), IdentError> {
    if !(ridge.is_finite() && ridge >= 0.0) {
        return Err(param("--ridge", fmt_num(ridge), "must be a finite number >= 0"));
    }
    if ridge > MAX_RIDGE {
        return Err(param(
            "--ridge",
            fmt_num(ridge),
            format!("must be at most {}", fmt_num(MAX_RIDGE)),
        ));
    }
    Ok(())
}

/// The first order of `structure` above its documented maximum, as (field,
/// value, maximum); it allocates nothing, so it can run before anything
/// that sizes buffers from the orders.
pub fn order_out_of_range(structure: &Structure) -> Option<(&'static str, usize, usize)> {
    let worst = |m: &Vec<Vec<usize>>| m.iter().flatten().copied().max().unwrap_or(0);
    let fields: Vec<(&'static str, usize, usize)> = match structure {
        Structure::Arx { na, nb, nk } => vec![
            ("na", worst(na), MAX_NA),
            ("nb", worst(nb), MAX_LAG),
            ("nk", worst(nk), MAX_LAG),
        ],
        Structure::Fir { lead, lag } => vec![("lead", *lead, MAX_LAG), ("lag", *lag, MAX_LAG)],
    };
    fields.into_iter().find(|(_, v, max)| v > max)
}

/// [`order_out_of_range`] as a usage error naming the flag.
pub fn check_orders(structure: &Structure) -> Result<(), IdentError> {
    match order_out_of_range(structure) {
        Some((field, v, max)) => Err(param(&format!("--{field}"), v, format!("must be at most {max}"))),
        None => Ok(()),
    }
}

/// [`check_orders`], and the stability check's size for `ny` outputs.
pub fn check_orders_for(structure: &Structure, ny: usize) -> Result<(), IdentError> {
    check_orders(structure)?;
    if let Structure::Arx { na, .. } = structure {
        let top = na.iter().flatten().copied().max().unwrap_or(0);
        if !companion_fits(ny, top) {
            return Err(param(
                "--na",
                top,
                format!(
                    "with {ny} outputs must be at most {} (outputs x na <= {MAX_COMPANION})",
                    MAX_COMPANION / ny
                ),
            ));
        }
    }
    Ok(())
}

/// The flags that shrink a structure's regressors, for messages.
pub fn order_flags(structure: &Structure) -> &'static str {
    match structure {
        Structure::Arx { .. } => "--na/--nb",
        Structure::Fir { .. } => "--lead/--lag",
    }
}

/// Bytes per recording row a model's estimate holds beside the
/// recording's columns: the signals on the model's grid, the filters'
/// outputs and the estimate's columns (measured peaks of `estimate`,
/// rounded up).
pub const ESTIMATE_BYTES_PER_ROW: f64 = 200.0;

/// Bytes per recording row `validate` holds beside the recording's columns
/// (truth included): the estimate, the truth and estimate on the 0.25 m
/// grid, their bands and the series of the report (measured, rounded up).
pub const VALIDATE_BYTES_PER_ROW: f64 = 400.0;

/// Peak bytes of estimating the recording of `shape`: its columns read
/// without truth, and the estimate ([`ESTIMATE_BYTES_PER_ROW`]).
pub fn estimate_bytes(shape: &FileShape) -> f64 {
    shape.read_bytes(Projection::NoTruth) + ESTIMATE_BYTES_PER_ROW * shape.rows as f64
}

/// Bytes `validate` holds for the recording of `shape` ([`VALIDATE_BYTES_PER_ROW`]).
pub fn validate_bytes(shape: &FileShape) -> f64 {
    shape.read_bytes(Projection::All) + VALIDATE_BYTES_PER_ROW * shape.rows as f64
}

/// Bytes a fit holds for the recording of `shape` once read (its columns,
/// truth included); the rest of the fit's need is checked on the data
/// ([`MemoryEstimate`]).
pub fn fit_read_bytes(shape: &FileShape) -> f64 {
    shape.read_bytes(Projection::All)
}

/// One part of a job's peak memory: what it is, bytes, and what lowers it.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryPart {
    pub what: &'static str,
    pub bytes: f64,
    pub lower: String,
}

/// A conservative estimate of a job's peak memory, by part: the sum of
/// every large buffer the job would hold, as if all were held at once.
/// Computed in f64 from the job's parameters and data lengths, so that an
/// absurd job is an enormous number, never an overflow.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MemoryEstimate {
    pub parts: Vec<MemoryPart>,
}

impl MemoryEstimate {
    pub fn add(&mut self, what: &'static str, bytes: f64, lower: impl Into<String>) {
        self.parts.push(MemoryPart {
            what,
            bytes,
            lower: lower.into(),
        });
    }

    pub fn total(&self) -> f64 {
        self.parts.iter().map(|p| p.bytes).sum()
    }

    /// Refuses the job when the estimate exceeds `limit` bytes, naming the
    /// largest part and what lowers it.
    pub fn check(&self, job: &'static str, limit: u64) -> Result<(), IdentError> {
        let total = self.total();
        if total <= limit as f64 {
            return Ok(());
        }
        let top = self
            .parts
            .iter()
            .max_by(|a, b| a.bytes.total_cmp(&b.bytes))
            .expect("an estimate over the limit has parts");
        Err(IdentError::Memory {
            job,
            // Saturates: an absurd job is u64::MAX bytes.
            estimate_bytes: total as u64,
            limit_bytes: limit,
            part: format!("{} {}", top.what, human_bytes(top.bytes)),
            lower: top.lower.clone(),
        })
    }
}

/// The peak memory of building the Gram of `segments` segments (the longest
/// `longest` samples) for `structure` and solving it: the Grams of
/// [`gram_set_bytes`]; the per-block
/// lagged correlations of the segments being summed; the normal matrix of
/// one output with its factors; the companion matrix of the stability check.
pub(crate) fn solve_memory(
    ny: usize,
    nu: usize,
    structure: &Structure,
    segments: usize,
    longest: usize,
    lower: &str,
) -> MemoryEstimate {
    let c = (ny + nu) as f64;
    let lags = structure.max_lag(ny, nu) as f64 + 1.0;
    let concurrent = rayon::current_num_threads().min(segments.max(1)) as f64;
    let blocks = longest.div_ceil(crate::kernel::gram::BLOCK).max(1) as f64;
    let params = structure.parameter_counts(ny, nu).into_iter().max().unwrap_or(0) as f64;
    let companion = (ny * structure.layout(ny, nu).a_len) as f64;
    let mut need = MemoryEstimate::default();
    need.add("Gram matrices", gram_set_bytes(ny, nu, structure, segments), lower);
    need.add("lagged correlations", concurrent * blocks * lags * c * c * 8.0, lower);
    need.add("normal equations", 6.0 * params * params * 8.0, lower);
    need.add("stability check", 4.0 * companion * companion * 8.0, "lower --na");
    need
}

/// Bytes of the Grams held while `segments` segments are summed: one per
/// group of eight (the CPU backend's task size), all held until they are
/// added to the total.
pub(crate) fn gram_set_bytes(ny: usize, nu: usize, structure: &Structure, segments: usize) -> f64 {
    let dim = (structure.max_lag(ny, nu) as f64 + 1.0) * (ny + nu) as f64;
    (segments.div_ceil(8) + 1) as f64 * dim * dim * 8.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meminfo_total_reads_kib() {
        let text = "MemTotal:       24567890 kB\nMemFree:         1234 kB\n";
        assert_eq!(meminfo_total(text), Some(24_567_890 * 1024));
        assert_eq!(meminfo_total("MemFree: 12 kB\n"), None);
    }

    #[test]
    fn the_limit_is_the_users_or_a_share_of_physical_memory() {
        assert_eq!(memory_limit_bytes(Some(12345)), 12345);
        let phys = physical_memory_bytes();
        let dflt = memory_limit_bytes(None);
        assert!(dflt > 0 && dflt < phys, "{dflt} of {phys}");
        assert_eq!(dflt, (phys as f64 * DEFAULT_MEMORY_SHARE) as u64);
    }

    #[test]
    fn an_estimate_over_the_limit_names_its_largest_part() {
        let mut e = MemoryEstimate::default();
        e.add("signals", 1.5 * (1u64 << 30) as f64, "lower --rate");
        e.add("Gram matrices", 3.0 * (1u64 << 30) as f64, "lower --lead/--lag");
        assert!(e.check("fit", 5 << 30).is_ok());
        let err = e.check("fit", 4 << 30).expect_err("over the limit").to_string();
        assert_eq!(
            err,
            "fit needs about 4.5 GiB (Gram matrices 3.0 GiB) but the memory limit is 4.0 GiB: lower --lead/--lag, or raise --max-memory"
        );
    }

    #[test]
    fn orders_above_their_maximum_are_found_without_allocating() {
        let s = Structure::Fir {
            lead: usize::MAX,
            lag: 1,
        };
        assert_eq!(order_out_of_range(&s), Some(("lead", usize::MAX, MAX_LAG)));
        let a = Structure::arx_scalar(3, 3, MAX_NA + 1, 10, 1);
        assert_eq!(
            check_orders(&a).expect_err("na").to_string(),
            format!("--na {}: must be at most {MAX_NA}", MAX_NA + 1)
        );
        assert!(check_orders(&Structure::arx_scalar(3, 3, MAX_NA, MAX_LAG, MAX_LAG)).is_ok());
    }

    #[test]
    fn ridge_must_be_finite_and_not_negative() {
        assert_eq!(
            check_ridge(-1.0).expect_err("negative").to_string(),
            "--ridge -1: must be a finite number >= 0"
        );
        assert!(check_ridge(f64::NAN).is_err());
        assert!(check_ridge(f64::INFINITY).is_err());
        assert!(check_ridge(1e300).is_err());
        assert!(check_ridge(0.0).is_ok() && check_ridge(0.5).is_ok());
    }
}
