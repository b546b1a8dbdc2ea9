//! The library's progress reports drawn on stderr: a bar for work of known
//! length, a spinner for the rest. Nothing is drawn under `--quiet` or when
//! stderr is not a terminal, so piped output and tests see no bars.

use fleetgeom::batch::Progress;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::sync::Mutex;

/// One line on stderr at a time; each `start` replaces it.
pub struct Bars {
    shown: bool,
    current: Mutex<Option<ProgressBar>>,
}

impl Bars {
    /// Bars that draw unless `quiet` or stderr is not a terminal.
    pub fn new(quiet: bool) -> Bars {
        Bars {
            shown: !quiet && std::io::stderr().is_terminal(),
            current: Mutex::new(None),
        }
    }

    /// Runs `f` (which prints to stdout) with the current line lifted, so
    /// the two do not overwrite each other.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        match self.bar() {
            Some(pb) => pb.suspend(f),
            None => f(),
        }
    }

    fn bar(&self) -> Option<ProgressBar> {
        // a worker that panicked while holding the lock leaves the bar usable
        self.current.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    fn replace(&self, next: Option<ProgressBar>) {
        let old = std::mem::replace(&mut *self.current.lock().unwrap_or_else(|e| e.into_inner()), next);
        if let Some(pb) = old {
            pb.finish_and_clear();
        }
    }
}

impl Progress for Bars {
    fn start(&self, what: &str, len: Option<u64>) {
        if !self.shown {
            return;
        }
        let pb = match len {
            Some(n) => {
                let pb = ProgressBar::new(n);
                pb.set_style(
                    ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
                        .expect("valid template")
                        .progress_chars("=> "),
                );
                pb.set_message(what.to_string());
                pb
            }
            None => {
                let pb = ProgressBar::new_spinner();
                pb.set_style(
                    ProgressStyle::with_template("{spinner} {prefix} {elapsed_precise} {msg}").expect("valid template"),
                );
                pb.set_prefix(what.to_string());
                pb.enable_steady_tick(std::time::Duration::from_millis(120));
                pb
            }
        };
        self.replace(Some(pb));
    }

    fn advance(&self, n: u64) {
        if let Some(pb) = self.bar() {
            pb.inc(n);
        }
    }

    fn note(&self, what: &str) {
        if let Some(pb) = self.bar() {
            pb.set_message(what.to_string());
        }
    }

    fn finish(&self) {
        self.replace(None);
    }
}
