//! Output safety: what a command may write, checked before any work starts.
//!
//! The rules (DESIGN.md, Conventions): no command writes over one of its own
//! inputs (compared as canonical paths, so `./a/../a/run.parquet` and a
//! symbolic link count as the same file); a non-regular file (a folder, a
//! device, a pipe) is never replaced by a file; an existing folder is
//! replaced or merged into only when it is one of ours of the same kind,
//! recognised by its marker file; two runs writing into one folder are kept
//! apart by a lock.

use std::fs::File;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{out}: this output is also an input ({input}); choose another output path")]
    IsInput { out: PathBuf, input: PathBuf },
    #[error("{out}: this folder holds the input {input}; choose an output folder that holds no input")]
    HoldsInput { out: PathBuf, input: PathBuf },
    #[error("{path}: exists and is not a regular file; it is never replaced")]
    NotRegular { path: PathBuf },
    #[error("{path}: exists and is not a folder")]
    NotAFolder { path: PathBuf },
    #[error("{path}: an existing folder that is not {kind} (no {marker} in it); it is never replaced: choose a new or empty folder")]
    NotOurs {
        path: PathBuf,
        kind: &'static str,
        marker: &'static str,
    },
    #[error("{a} and {b} would both be written to {out}")]
    Collision { out: PathBuf, a: PathBuf, b: PathBuf },
    #[error("{path}: another fleetgeom run is writing into this folder (lock {lock} held); wait for it or choose another output")]
    Locked { path: PathBuf, lock: PathBuf },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// A kind of output folder that we create and may later replace or merge
/// into, with the file that marks one of ours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FolderKind {
    /// A model bank (`bank build`, `bank refit`).
    Bank,
    /// A Fleet dataset written by `simulate --scenario`.
    Fleet,
    /// One night of `nightly` (`OUT/<date>/`).
    Night,
    /// The demo's folder (fleet, bank and nights).
    Demo,
}

impl FolderKind {
    /// The file whose presence marks a folder of this kind as ours.
    pub fn marker(self) -> &'static str {
        match self {
            FolderKind::Bank => "bank.json",
            FolderKind::Fleet => "_scenario.json",
            FolderKind::Night => "summary.json",
            FolderKind::Demo => "demo.json",
        }
    }

    fn describe(self) -> &'static str {
        match self {
            FolderKind::Bank => "a fleetgeom model bank",
            FolderKind::Fleet => "a fleetgeom simulated fleet",
            FolderKind::Night => "a fleetgeom night",
            FolderKind::Demo => "a fleetgeom demo folder",
        }
    }
}

/// The canonical paths of a command's inputs (files and folders), against
/// which every output is checked.
#[derive(Debug, Default, Clone)]
pub struct Inputs {
    canonical: Vec<(PathBuf, PathBuf)>,
}

impl Inputs {
    /// Records the inputs that exist (a missing input is the reader's error,
    /// not an output conflict).
    pub fn new<'a>(paths: impl IntoIterator<Item = &'a Path>) -> Self {
        let mut s = Inputs::default();
        for p in paths {
            s.add(p);
        }
        s
    }

    pub fn add(&mut self, p: &Path) {
        if let Ok(c) = p.canonicalize() {
            self.canonical.push((p.to_path_buf(), c));
        }
    }

    /// Checks an output file: not one of the inputs (an input folder is
    /// fine to write into: its recordings are the inputs), and not an
    /// existing non-regular file.
    pub fn check_file(&self, out: &Path) -> Result<(), OutputError> {
        if let Ok(meta) = std::fs::metadata(out) {
            if !meta.is_file() {
                return Err(OutputError::NotRegular {
                    path: out.to_path_buf(),
                });
            }
        }
        let c = canonical_target(out);
        for (given, input) in &self.canonical {
            if *input == c {
                return Err(OutputError::IsInput {
                    out: out.to_path_buf(),
                    input: given.clone(),
                });
            }
        }
        Ok(())
    }

    /// Checks an output folder that will be replaced as a whole: it must not
    /// be, or hold, an input, and if it exists it must be an empty folder or
    /// one of ours of `kind`.
    pub fn check_folder_replace(&self, out: &Path, kind: FolderKind) -> Result<(), OutputError> {
        self.check_folder_merge(out)?;
        self.check_holds_none(out)?;
        check_ours(out, kind)
    }

    /// Checks that no input is `out` or lies inside it.
    pub fn check_holds_none(&self, out: &Path) -> Result<(), OutputError> {
        let c = canonical_target(out);
        for (given, input) in &self.canonical {
            if input.starts_with(&c) {
                return Err(OutputError::HoldsInput {
                    out: out.to_path_buf(),
                    input: given.clone(),
                });
            }
        }
        Ok(())
    }

    /// Checks an output folder that files are written into: if it exists it
    /// is a folder, and it is not itself an input file.
    pub fn check_folder_merge(&self, out: &Path) -> Result<(), OutputError> {
        match std::fs::metadata(out) {
            Ok(m) if !m.is_dir() => Err(OutputError::NotAFolder {
                path: out.to_path_buf(),
            }),
            _ => Ok(()),
        }
    }
}

/// The canonical form of a path that may not exist yet: its nearest existing
/// ancestor canonicalised, with the rest appended.
pub fn canonical_target(p: &Path) -> PathBuf {
    if let Ok(c) = p.canonicalize() {
        return c;
    }
    let abs = if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir().unwrap_or_default().join(p)
    };
    let mut rest = Vec::new();
    let mut cur = abs.as_path();
    loop {
        if let Ok(c) = cur.canonicalize() {
            let mut out = c;
            for part in rest.iter().rev() {
                out.push(part);
            }
            return out;
        }
        match (cur.parent(), cur.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                cur = parent;
            }
            _ => return abs,
        }
    }
}

/// An existing folder may be replaced only when it is empty or holds the
/// marker of `kind`; a missing folder is fine; anything else is refused.
pub fn check_ours(out: &Path, kind: FolderKind) -> Result<(), OutputError> {
    let meta = match std::fs::symlink_metadata(out) {
        Err(_) => return Ok(()),
        Ok(m) => m,
    };
    if !meta.is_dir() {
        return Err(OutputError::NotAFolder {
            path: out.to_path_buf(),
        });
    }
    if out.join(kind.marker()).is_file() {
        return Ok(());
    }
    let empty = std::fs::read_dir(out)
        .map_err(|source| OutputError::Io {
            path: out.to_path_buf(),
            source,
        })?
        .next()
        .is_none();
    if empty {
        Ok(())
    } else {
        Err(OutputError::NotOurs {
            path: out.to_path_buf(),
            kind: kind.describe(),
            marker: kind.marker(),
        })
    }
}

/// Refuses two outputs with one path: `pairs` are (input, output).
pub fn check_distinct(pairs: &[(PathBuf, PathBuf)]) -> Result<(), OutputError> {
    let mut seen: std::collections::HashMap<PathBuf, &Path> = std::collections::HashMap::new();
    for (input, out) in pairs {
        if let Some(prev) = seen.insert(canonical_target(out), input) {
            return Err(OutputError::Collision {
                out: out.clone(),
                a: prev.to_path_buf(),
                b: input.clone(),
            });
        }
    }
    Ok(())
}

/// Checks that `name` (an id from a scenario or from metadata) can be one
/// path component: not empty, not `.`/`..`, no separator, no control
/// character, no leading dot (hidden files are ours: temporary folders).
pub fn check_component(name: &str) -> Result<(), BadComponent> {
    if name.is_empty() {
        return Err(BadComponent::Empty);
    }
    if name.starts_with('.') {
        return Err(BadComponent::Dot(name.to_string()));
    }
    if let Some(c) = name.chars().find(|c| matches!(c, '/' | '\\' | '\0') || c.is_control()) {
        return Err(BadComponent::Char(name.to_string(), c));
    }
    if name.len() > MAX_COMPONENT_BYTES {
        let head = name.char_indices().nth(40).map_or(name, |(i, _)| &name[..i]);
        return Err(BadComponent::Long(head.to_string()));
    }
    Ok(())
}

/// The longest id [`check_component`] takes, bytes.
const MAX_COMPONENT_BYTES: usize = 200;

/// Why an id cannot be one path component ([`check_component`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BadComponent {
    #[error("is empty")]
    Empty,
    #[error("`{0}` may not start with a dot")]
    Dot(String),
    #[error("`{0}` holds {1:?}, which cannot be part of a file name")]
    Char(String, char),
    #[error("`{0}...` is longer than {MAX_COMPONENT_BYTES} bytes")]
    Long(String),
}

/// An exclusive lock on a folder that a run writes into, held until dropped.
/// It is an advisory `flock` on `<dir>/.fleetgeom.lock`: the kernel releases
/// it when the process ends, so a killed run never leaves a stale lock.
#[derive(Debug)]
pub struct FolderLock {
    _file: File,
}

/// Takes the folder's lock, creating the folder; refuses at once when another
/// run holds it.
pub fn lock_folder(dir: &Path) -> Result<FolderLock, OutputError> {
    let io = |source| OutputError::Io {
        path: dir.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    let lock = dir.join(".fleetgeom.lock");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock)
        .map_err(|source| OutputError::Io {
            path: lock.clone(),
            source,
        })?;
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::io::AsRawFd;
        // SAFETY: flock on a file descriptor we own and keep open for the
        // lock's lifetime; no memory is passed.
        let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if r != 0 {
            return Err(OutputError::Locked {
                path: dir.to_path_buf(),
                lock,
            });
        }
    }
    Ok(FolderLock { _file: file })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_equal_to_an_input_is_refused_whatever_its_spelling() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("run.parquet");
        std::fs::write(&f, b"x").unwrap();
        let inputs = Inputs::new([f.as_path()]);
        let other = d.path().join("sub/../run.parquet");
        std::fs::create_dir(d.path().join("sub")).unwrap();
        assert!(matches!(inputs.check_file(&other), Err(OutputError::IsInput { .. })));
        assert!(inputs.check_file(&d.path().join("model.json")).is_ok());
        #[cfg(unix)]
        {
            let link = d.path().join("link.parquet");
            std::os::unix::fs::symlink(&f, &link).unwrap();
            assert!(matches!(inputs.check_file(&link), Err(OutputError::IsInput { .. })));
        }
    }

    #[test]
    fn non_regular_files_are_never_replaced() {
        let d = tempfile::tempdir().unwrap();
        let inputs = Inputs::default();
        assert!(matches!(
            inputs.check_file(d.path()),
            Err(OutputError::NotRegular { .. })
        ));
        #[cfg(target_os = "linux")]
        assert!(matches!(
            inputs.check_file(Path::new("/dev/null")),
            Err(OutputError::NotRegular { .. })
        ));
    }

    #[test]
    fn only_empty_folders_or_ours_are_replaced() {
        let d = tempfile::tempdir().unwrap();
        let inputs = Inputs::default();
        let out = d.path().join("bank");
        assert!(inputs.check_folder_replace(&out, FolderKind::Bank).is_ok());
        std::fs::create_dir(&out).unwrap();
        assert!(inputs.check_folder_replace(&out, FolderKind::Bank).is_ok());
        std::fs::write(out.join("thesis.pdf"), b"precious").unwrap();
        let e = inputs.check_folder_replace(&out, FolderKind::Bank).unwrap_err();
        assert!(e.to_string().contains("bank.json"), "{e}");
        std::fs::write(out.join("bank.json"), b"{}").unwrap();
        assert!(inputs.check_folder_replace(&out, FolderKind::Bank).is_ok());
        let file = d.path().join("file");
        std::fs::write(&file, b"x").unwrap();
        assert!(matches!(
            inputs.check_folder_replace(&file, FolderKind::Bank),
            Err(OutputError::NotAFolder { .. })
        ));
    }

    #[test]
    fn a_folder_holding_an_input_is_not_replaced() {
        let d = tempfile::tempdir().unwrap();
        let bank = d.path().join("bank");
        std::fs::create_dir(&bank).unwrap();
        std::fs::write(bank.join("bank.json"), b"{}").unwrap();
        let inputs = Inputs::new([bank.as_path()]);
        assert!(matches!(
            inputs.check_folder_replace(&bank, FolderKind::Bank),
            Err(OutputError::HoldsInput { .. })
        ));
        assert!(matches!(
            inputs.check_folder_replace(d.path(), FolderKind::Bank),
            Err(OutputError::HoldsInput { .. })
        ));
    }

    #[test]
    fn colliding_outputs_are_named() {
        let pairs = vec![
            (PathBuf::from("a/run.parquet"), PathBuf::from("o/run.parquet")),
            (PathBuf::from("b/run.parquet"), PathBuf::from("o/run.parquet")),
        ];
        let e = check_distinct(&pairs).unwrap_err().to_string();
        assert!(e.contains("a/run.parquet") && e.contains("b/run.parquet"), "{e}");
        assert!(check_distinct(&pairs[..1]).is_ok());
    }

    #[test]
    fn path_components_are_single_and_safe() {
        for bad in ["", ".", "..", "../../pwn", "2026/01/01", "a\\b", ".hidden", "a\nb"] {
            assert!(check_component(bad).is_err(), "{bad:?} accepted");
        }
        for good in ["north", "2026-01-01", "e2-07", "run_3"] {
            assert!(check_component(good).is_ok(), "{good:?} refused");
        }
    }

    #[test]
    fn a_long_id_is_shortened_on_a_character_boundary() {
        // 39 ASCII bytes, then two-byte characters: byte 40 falls inside one.
        let name = format!("{}{}", "a".repeat(39), "é".repeat(100));
        let e = check_component(&name).unwrap_err();
        assert_eq!(e, BadComponent::Long(format!("{}é", "a".repeat(39))));
        assert!(e.to_string().ends_with("...` is longer than 200 bytes"), "{e}");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_second_lock_on_one_folder_is_refused_until_the_first_is_dropped() {
        let d = tempfile::tempdir().unwrap();
        let first = lock_folder(d.path()).unwrap();
        assert!(matches!(lock_folder(d.path()), Err(OutputError::Locked { .. })));
        drop(first);
        assert!(lock_folder(d.path()).is_ok());
    }
}
