//! What a night cost: wall-clock seconds per stage and the process's peak
//! resident memory. Written to `summary.json` (`timings_s`, `peak_rss_mb`)
//! and handed to the command (`NightBrief`), never used in any result: the
//! rest of the summary stays the same bytes from run to run.
//!
//! Layer: workflows (nightly). Imports nothing of the project.

use std::collections::BTreeMap;
use std::time::Instant;

/// The stages of a night, in the order the data flows; `timings_s` lists
/// them all (zero when a stage did not run).
pub const STAGES: [&str; 9] = [
    "read", "mask", "estimate", "blend", "align", "fuse", "grade", "trend", "write",
];

/// Seconds per stage, summed over the lines and chunks of a night. Each
/// stage is timed where it runs as a whole (its parallel work inside), so
/// the sum is the night's wall time less the little done between stages.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StageTimes {
    seconds: BTreeMap<&'static str, f64>,
}

impl StageTimes {
    pub fn new() -> StageTimes {
        StageTimes {
            seconds: STAGES.iter().map(|s| (*s, 0.0)).collect(),
        }
    }

    /// Runs `f`, adding its wall time to `stage`.
    pub fn time<T>(&mut self, stage: &'static str, f: impl FnOnce() -> T) -> T {
        let t0 = Instant::now();
        let out = f();
        self.add(stage, t0.elapsed().as_secs_f64());
        out
    }

    pub fn add(&mut self, stage: &'static str, seconds: f64) {
        *self.seconds.entry(stage).or_default() += seconds;
    }

    /// Adds every stage of `other`.
    pub fn merge(&mut self, other: &StageTimes) {
        for (s, t) in &other.seconds {
            self.add(s, *t);
        }
    }

    /// Stage -> seconds, stages in [`STAGES`] order.
    pub fn ordered(&self) -> Vec<(&'static str, f64)> {
        STAGES
            .iter()
            .map(|s| (*s, self.seconds.get(s).copied().unwrap_or(0.0)))
            .collect()
    }

    pub fn total(&self) -> f64 {
        self.seconds.values().sum()
    }
}

/// Peak resident memory of this process so far, MB (10^6 bytes): `VmHWM`
/// of `/proc/self/status`; None where that is not available.
pub fn peak_rss_mb() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = text.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line
        .trim_start_matches("VmHWM:")
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024.0 / 1e6)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_add_up_and_keep_their_order() {
        let mut t = StageTimes::new();
        t.add("fuse", 1.5);
        t.add("read", 0.25);
        let mut u = StageTimes::new();
        u.add("fuse", 0.5);
        t.merge(&u);
        let o = t.ordered();
        assert_eq!(o.len(), STAGES.len());
        assert_eq!(o[0], ("read", 0.25));
        assert_eq!(o[5], ("fuse", 2.0));
        assert_eq!(t.total(), 2.25);
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn peak_rss_grows_with_a_touched_allocation() {
        let before = peak_rss_mb().expect("VmHWM on Linux");
        // 64 MB written page by page is resident at once
        let v = vec![1u8; 64_000_000];
        let after = peak_rss_mb().expect("VmHWM on Linux");
        assert!(v.iter().step_by(4096).all(|b| *b == 1));
        assert!(after >= before.max(64.0) - 1.0, "before {before} MB, after {after} MB");
    }
}
