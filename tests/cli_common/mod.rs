//! What the end-to-end tests that drive the binary share: running it in a
//! folder, and holding two nights' fused D1 errors to a ratio.

use fleetgeom::nightly::select::PerFused;
use std::path::Path;
use std::process::{Command, Output};

/// `fleetgeom --quiet ARGS` in `dir`.
pub fn fleetgeom(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fleetgeom"))
        .current_dir(dir)
        .arg("--quiet")
        .args(args)
        .output()
        .unwrap()
}

/// [`fleetgeom`], which must succeed; its stdout.
pub fn run(dir: &Path, args: &[&str]) -> String {
    let o = fleetgeom(dir, args);
    assert!(
        o.status.success(),
        "{args:?}: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Prints each channel's D1 error of `new` against `base` (labelled
/// `what`) and asserts every ratio is at most `bound`, naming the ones over.
pub fn within(base: &PerFused<f64>, new: &PerFused<f64>, what: [&str; 2], bound: f64) {
    let mut over = Vec::new();
    for ((o, a), (_, b)) in base.iter().zip(new.iter()) {
        let ratio = b / a;
        eprintln!(
            "{}: D1 RMS error {a:.3} mm {}, {b:.3} mm {} ({ratio:.3}x)",
            o.symbol(),
            what[0],
            what[1]
        );
        if ratio > bound {
            over.push(format!("{}: {ratio:.3}x", o.symbol()));
        }
    }
    assert!(over.is_empty(), "over {bound}x: {over:?}");
}
