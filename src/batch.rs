//! Many files, one job: each file is processed on its own (in parallel), a
//! bad file is named with its reason and the rest go on. Long work reports
//! how far it has got through [`Progress`]; the binary draws it.

use crate::data::walk::walk_folder;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// One file that could not be processed, and why.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Failure {
    pub path: PathBuf,
    pub reason: String,
}

/// Where long work says how far it has got. The library only reports; how
/// (or whether) it is shown is the caller's: the binary draws bars on
/// stderr, tests and benchmarks pass [`NoProgress`]. Called from worker
/// threads, hence `Sync`.
pub trait Progress: Sync {
    /// Work called `what` begins, of `len` steps when the count is known.
    fn start(&self, what: &str, len: Option<u64>);
    /// `n` more steps of it are done.
    fn advance(&self, n: u64);
    /// Names what is being worked on now (a stage, a run).
    fn note(&self, what: &str);
    /// The work begun by the last `start` is over.
    fn finish(&self);
}

/// Reports nothing.
pub struct NoProgress;

impl Progress for NoProgress {
    fn start(&self, _: &str, _: Option<u64>) {}
    fn advance(&self, _: u64) {}
    fn note(&self, _: &str) {}
    fn finish(&self) {}
}

/// Shows a job run inside a larger one as notes on the larger one's line:
/// its start and notes name what is being done, its steps and end are not
/// shown (the larger job's line stays until the larger job ends).
pub struct Nested<'a>(pub &'a dyn Progress);

impl Progress for Nested<'_> {
    fn start(&self, what: &str, _: Option<u64>) {
        self.0.note(what);
    }
    fn advance(&self, _: u64) {}
    fn note(&self, what: &str) {
        self.0.note(what);
    }
    fn finish(&self) {}
}

/// Runs `job` over `paths` in parallel; returns the successes in input
/// order and the failures with their reasons.
pub fn run_each<T, E, F>(
    paths: &[PathBuf],
    what: &str,
    progress: &dyn Progress,
    job: F,
) -> (Vec<(PathBuf, T)>, Vec<Failure>)
where
    T: Send,
    E: std::fmt::Display,
    F: Fn(&Path) -> Result<T, E> + Sync,
{
    progress.start(what, Some(paths.len() as u64));
    let results: Vec<(PathBuf, Result<T, String>)> = paths
        .par_iter()
        .map(|p| {
            let r = job(p).map_err(|e| e.to_string());
            progress.advance(1);
            (p.clone(), r)
        })
        .collect();
    progress.finish();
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

/// The files a command's path arguments name, and what it passed over.
#[derive(Debug, Default)]
pub struct Expanded {
    /// Each file once, in argument order (a folder's files sorted).
    pub files: Vec<PathBuf>,
    /// Links inside a folder that were not followed, duplicates of a file
    /// already named, unreadable folders: each once, with its reason.
    pub skipped: Vec<Failure>,
}

/// Expands arguments that name folders into the `.parquet` files beneath them
/// (sorted, hidden files skipped, symbolic links listed and not followed:
/// `data::walk`); plain files pass through. A file reached twice (named
/// twice, or named and inside a named folder) is kept once, at its first
/// place, compared as a canonical path.
pub fn expand_paths(args: &[PathBuf]) -> Expanded {
    let mut out = Expanded::default();
    let mut seen = std::collections::HashSet::new();
    let mut take = |p: PathBuf, out: &mut Expanded| {
        let key = p.canonicalize().unwrap_or_else(|_| p.clone());
        if seen.insert(key) {
            out.files.push(p);
        } else {
            out.skipped.push(Failure {
                reason: "named twice (the same file as an earlier argument or a file in a named folder); read once"
                    .into(),
                path: p,
            });
        }
    };
    for a in args {
        if a.is_dir() {
            let walk = walk_folder(a, |_, _| true, |p| p.extension().is_some_and(|x| x == "parquet"));
            out.skipped
                .extend(walk.skipped.into_iter().map(|(path, reason)| Failure { path, reason }));
            for p in walk.files {
                take(p, &mut out);
            }
        } else {
            take(a.clone(), &mut out);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    /// Writes down every report, in order, as text.
    #[derive(Default)]
    struct Log(Mutex<Vec<String>>);

    impl Progress for Log {
        fn start(&self, what: &str, len: Option<u64>) {
            self.0.lock().unwrap().push(format!("start {what} {len:?}"));
        }
        fn advance(&self, n: u64) {
            self.0.lock().unwrap().push(format!("advance {n}"));
        }
        fn note(&self, what: &str) {
            self.0.lock().unwrap().push(format!("note {what}"));
        }
        fn finish(&self) {
            self.0.lock().unwrap().push("finish".into());
        }
    }

    #[test]
    fn run_each_counts_every_file_and_keeps_input_order() {
        let paths: Vec<PathBuf> = ["a", "bad1", "b", "bad2", "c"].iter().map(PathBuf::from).collect();
        let log = Log::default();
        let (ok, failed) = run_each(&paths, "reading", &log, |p| {
            let name = p.display().to_string();
            if name.starts_with("bad") {
                Err(format!("{name} is bad"))
            } else {
                Ok(name.len())
            }
        });
        let names = |v: Vec<&PathBuf>| v.iter().map(|p| p.display().to_string()).collect::<Vec<_>>();
        assert_eq!(names(ok.iter().map(|(p, _)| p).collect()), ["a", "b", "c"]);
        assert_eq!(names(failed.iter().map(|f| &f.path).collect()), ["bad1", "bad2"]);
        assert_eq!(failed[1].reason, "bad2 is bad");
        let log = log.0.into_inner().unwrap();
        assert_eq!(log.first().map(String::as_str), Some("start reading Some(5)"));
        assert_eq!(log.last().map(String::as_str), Some("finish"));
        assert_eq!(log.iter().filter(|l| *l == "advance 1").count(), 5);
        assert_eq!(log.len(), 7);
    }

    #[test]
    fn nested_work_shows_as_notes_only() {
        let outer = Log::default();
        let inner = Nested(&outer);
        inner.start("simulating", Some(3));
        inner.advance(1);
        inner.note("run 1");
        inner.finish();
        assert_eq!(outer.0.into_inner().unwrap(), ["note simulating", "note run 1"]);
    }
}
