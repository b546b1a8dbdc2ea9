//! Many files, one job: each file is processed on its own (in parallel), a
//! bad file is named with its reason and the rest go on, and a progress bar
//! shows the work when stderr is a terminal.

use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

/// One file that could not be processed, and why.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Failure {
    pub path: PathBuf,
    pub reason: String,
}

/// A progress bar on stderr, hidden when `quiet` or when stderr is not a terminal.
pub fn progress(len: usize, what: &str, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// A spinner with a message for work of unknown length (hidden like `progress`).
pub fn spinner(what: &str, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new_spinner();
    pb.set_style(ProgressStyle::with_template("{spinner} {prefix} {elapsed_precise} {msg}").expect("valid template"));
    pb.set_prefix(what.to_string());
    pb.enable_steady_tick(std::time::Duration::from_millis(120));
    pb
}

/// Runs `job` over `paths` in parallel; returns the successes in input
/// order and the failures with their reasons.
pub fn run_each<T, E, F>(paths: &[PathBuf], what: &str, quiet: bool, job: F) -> (Vec<(PathBuf, T)>, Vec<Failure>)
where
    T: Send,
    E: std::fmt::Display,
    F: Fn(&Path) -> Result<T, E> + Sync,
{
    let pb = progress(paths.len(), what, quiet);
    let results: Vec<(PathBuf, Result<T, String>)> = paths
        .par_iter()
        .map(|p| {
            let r = job(p).map_err(|e| e.to_string());
            pb.inc(1);
            (p.clone(), r)
        })
        .collect();
    pb.finish_and_clear();
    let mut ok = Vec::new();
    let mut failed = Vec::new();
    for (p, r) in results {
        match r {
            Ok(v) => ok.push((p, v)),
            Err(reason) => failed.push(Failure { path: p, reason }),
        }
    }
    (ok, failed)
}

/// Expands arguments that name folders into the `.parquet` files beneath them
/// (sorted, hidden files skipped); plain files pass through.
pub fn expand_paths(args: &[PathBuf]) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for a in args {
        if a.is_dir() {
            let mut stack = vec![a.clone()];
            let mut found = Vec::new();
            while let Some(d) = stack.pop() {
                if let Ok(rd) = std::fs::read_dir(&d) {
                    for e in rd.flatten() {
                        let p = e.path();
                        if p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')) {
                            continue;
                        }
                        if p.is_dir() {
                            stack.push(p);
                        } else if p.extension().is_some_and(|x| x == "parquet") {
                            found.push(p);
                        }
                    }
                }
            }
            found.sort();
            out.extend(found);
        } else {
            out.push(a.clone());
        }
    }
    out
}
