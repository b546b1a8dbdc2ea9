//! Output safety: what a command may write, checked before any work starts.
//! Every command that writes goes through [`Inputs`]: `check_file` for an
//! output file, `check_folder` for an output folder of one of our kinds.
//!
//! The rules (DESIGN.md, Conventions): no command writes over one of its own
//! inputs (compared as canonical paths, so `./a/../a/run.parquet` and a
//! symbolic link count as the same file), nor inside an input folder (a file
//! written there would be read as an input by the next run); a non-regular
//! file (a folder, a device, a pipe) is never replaced by a file; an existing
//! folder is written into only when it is empty or one of ours of the same
//! kind ([`check_ours`]); two runs writing into one folder are kept apart by
//! a lock, taken only once every check has passed.

use std::fs::File;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{out}: this output is also an input ({input}); choose another output path")]
    IsInput { out: PathBuf, input: PathBuf },
    #[error("{out}: this folder holds the input {input}; choose an output folder that holds no input")]
    HoldsInput { out: PathBuf, input: PathBuf },
    #[error("{out}: inside the input folder {input}, where it would be read as an input of the next run; choose an output outside it")]
    InsideInput { out: PathBuf, input: PathBuf },
    #[error("{path}: exists and is not a regular file; it is never replaced")]
    NotRegular { path: PathBuf },
    #[error("{path}: exists and is not a folder")]
    NotAFolder { path: PathBuf },
    #[error(
        "{path}: an existing folder that is not {kind} ({why}); it is left as it is: choose a new or empty folder"
    )]
    NotOurs {
        path: PathBuf,
        kind: &'static str,
        why: String,
    },
    #[error("{a} and {b} would both be written to {out}")]
    Collision { out: PathBuf, a: PathBuf, b: PathBuf },
    #[error("{path}: another fleetgeom run is writing into this folder (lock {lock} held); wait for it or choose another output")]
    Locked { path: PathBuf, lock: PathBuf },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// A kind of output folder that we create and may later replace or write
/// into, with the file that marks one of ours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FolderKind {
    /// A model bank (`bank build`, `bank refit`).
    Bank,
    /// A Fleet dataset written by `simulate --scenario`.
    Fleet,
    /// One night of `nightly` (`OUT/<date>/`).
    Night,
    /// The nightly job's `--out`: a folder of nights, and nothing else.
    Nights,
    /// The demo's folder (fleet, bank and nights).
    Demo,
    /// The recordings' estimates written by `estimate --out`.
    Estimates,
    /// Simulated raw runs and their network (`simulate --raw`).
    Raw,
}

impl FolderKind {
    /// The file whose presence marks a folder of this kind as ours; for
    /// [`FolderKind::Nights`], which has none, the marker of each night in it.
    pub fn marker(self) -> &'static str {
        match self {
            FolderKind::Bank => "bank.json",
            FolderKind::Fleet => "_scenario.json",
            FolderKind::Night | FolderKind::Nights => "summary.json",
            FolderKind::Demo => "demo.json",
            FolderKind::Estimates => "_estimates.json",
            FolderKind::Raw => "network.geojson",
        }
    }

    fn describe(self) -> &'static str {
        match self {
            FolderKind::Bank => "a fleetgeom model bank",
            FolderKind::Fleet => "a fleetgeom fleet",
            FolderKind::Night => "a fleetgeom night",
            FolderKind::Nights => "a fleetgeom folder of nights",
            FolderKind::Demo => "a fleetgeom demo folder",
            FolderKind::Estimates => "a fleetgeom estimates folder",
            FolderKind::Raw => "a fleetgeom folder of simulated raw runs",
        }
    }
}

/// One input as given and in canonical form.
#[derive(Debug, Clone)]
struct Input {
    given: PathBuf,
    canonical: PathBuf,
    /// A folder: nothing may be written inside it.
    folder: bool,
}

/// The canonical paths of a command's inputs (files and folders), against
/// which every output is checked.
#[derive(Debug, Default, Clone)]
pub struct Inputs {
    inputs: Vec<Input>,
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
            self.inputs.push(Input {
                given: p.to_path_buf(),
                folder: c.is_dir(),
                canonical: c,
            });
        }
    }

    /// Checks an output file: not an existing non-regular file, not one of
    /// the inputs and not inside an input folder.
    pub fn check_file(&self, out: &Path) -> Result<(), OutputError> {
        self.check_outside(out)?;
        // A symbolic link is not followed either: the atomic rename would
        // replace the link itself, dangling or not, with a file.
        match std::fs::symlink_metadata(out) {
            Ok(meta) if !meta.is_file() => Err(OutputError::NotRegular {
                path: out.to_path_buf(),
            }),
            _ => Ok(()),
        }
    }

    /// Checks an output folder of `kind` that is written into or replaced:
    /// if it exists it is a folder, it neither is nor holds an input, it is
    /// not inside an input folder, and it is empty or one of ours of `kind`
    /// ([`check_ours`]).
    pub fn check_folder(&self, out: &Path, kind: FolderKind) -> Result<(), OutputError> {
        self.check_folder_merge(out)?;
        self.check_holds_none(out)?;
        self.check_outside(out)?;
        check_ours(out, kind)
    }

    /// Checks that no input is `out` or lies inside it.
    fn check_holds_none(&self, out: &Path) -> Result<(), OutputError> {
        let c = canonical_target(out);
        for i in &self.inputs {
            if i.canonical.starts_with(&c) {
                return Err(OutputError::HoldsInput {
                    out: out.to_path_buf(),
                    input: i.given.clone(),
                });
            }
        }
        Ok(())
    }

    /// Checks that `out` is no input and lies in no input folder.
    pub fn check_outside(&self, out: &Path) -> Result<(), OutputError> {
        let c = canonical_target(out);
        for i in &self.inputs {
            if i.canonical == c {
                return Err(OutputError::IsInput {
                    out: out.to_path_buf(),
                    input: i.given.clone(),
                });
            }
            if i.folder && c.starts_with(&i.canonical) {
                return Err(OutputError::InsideInput {
                    out: out.to_path_buf(),
                    input: i.given.clone(),
                });
            }
        }
        Ok(())
    }

    /// Checks that an output folder, if it exists, is a folder.
    fn check_folder_merge(&self, out: &Path) -> Result<(), OutputError> {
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

/// One entry of a folder: its name, and whether it is a folder itself (a
/// symbolic link is not).
struct Entry {
    name: String,
    dir: bool,
}

impl Entry {
    fn hidden(&self) -> bool {
        self.name.starts_with('.')
    }
}

/// An existing folder may be written into or replaced only when it is empty
/// or one of ours of `kind`; a missing folder is fine; anything else is
/// refused. Ours is a folder holding the marker of `kind`, or:
/// - for [`FolderKind::Nights`] (which has no marker): one whose every
///   entry but hidden ones (the lock, temporary nights) is a night of ours,
///   a `YYYY-MM-DD` folder holding `summary.json`;
/// - for [`FolderKind::Fleet`]: a fleet made before the marker existed;
/// - for [`FolderKind::Demo`]: a demo folder made before its marker.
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
    let entries = entries(out)?;
    let why = match kind {
        _ if entries.is_empty() => return Ok(()),
        FolderKind::Nights => match entries.iter().find(|e| !e.hidden() && !is_night(out, e)) {
            None => return Ok(()),
            Some(e) => format!("`{}` is not a night: a YYYY-MM-DD folder holding summary.json", e.name),
        },
        _ if out.join(kind.marker()).is_file() => return Ok(()),
        FolderKind::Fleet if is_unmarked_fleet(&entries) => return Ok(()),
        FolderKind::Demo if is_unmarked_demo(out, &entries) => return Ok(()),
        _ => format!("no {} in it", kind.marker()),
    };
    Err(OutputError::NotOurs {
        path: out.to_path_buf(),
        kind: kind.describe(),
        why,
    })
}

/// The entries of a folder, sorted by name.
fn entries(dir: &Path) -> Result<Vec<Entry>, OutputError> {
    let io = |source| OutputError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(io)? {
        let e = e.map_err(io)?;
        out.push(Entry {
            name: e.file_name().to_string_lossy().into_owned(),
            dir: e.file_type().map_err(io)?.is_dir(),
        });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// A night of ours: a folder named `YYYY-MM-DD` holding `summary.json`.
fn is_night(out: &Path, e: &Entry) -> bool {
    let shaped = e.name.len() == 10
        && e.name.bytes().enumerate().all(|(i, b)| {
            if i == 4 || i == 7 {
                b == b'-'
            } else {
                b.is_ascii_digit()
            }
        });
    e.dir && shaped && out.join(&e.name).join(FolderKind::Night.marker()).is_file()
}

/// A fleet written before the `_scenario.json` marker: at least one `line=`
/// folder and nothing but `line=*` and `_tracks` folders, `_lines.json`,
/// `_complete` (the demo's) and hidden files. Those names are all such a
/// version wrote, and a folder of someone else's data is unlikely to hold
/// only them; accepting it lets an old fleet be regenerated in place.
fn is_unmarked_fleet(entries: &[Entry]) -> bool {
    let partition = |e: &Entry| e.dir && e.name.starts_with("line=");
    entries.iter().any(partition)
        && entries.iter().all(|e| {
            partition(e)
                || (e.dir && e.name == "_tracks")
                || (!e.dir && (e.name == "_lines.json" || e.name == "_complete" || e.hidden()))
        })
}

/// The folders the demo writes into its own.
const DEMO_PARTS: [&str; 6] = ["fleet", "raw", "ingested", "bank", "nights", "single-pass"];

/// A demo folder made before the `demo.json` marker: nothing but the demo's
/// four folders and hidden files, its `fleet` one of ours. Accepted so that
/// an upgraded `fleetgeom demo` reuses it.
fn is_unmarked_demo(out: &Path, entries: &[Entry]) -> bool {
    let only_parts = entries
        .iter()
        .all(|e| (e.dir && DEMO_PARTS.contains(&e.name.as_str())) || (!e.dir && e.hidden()));
    let fleet = out.join("fleet");
    only_parts && fleet.is_dir() && check_ours(&fleet, FolderKind::Fleet).is_ok()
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

    #[cfg(unix)]
    #[test]
    fn a_symbolic_link_is_never_replaced_by_a_file() {
        let d = tempfile::tempdir().unwrap();
        let target = d.path().join("notes.txt");
        std::fs::write(&target, b"x").unwrap();
        let link = d.path().join("out.json");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let dangling = d.path().join("dangling.json");
        std::os::unix::fs::symlink(d.path().join("missing"), &dangling).unwrap();
        let inputs = Inputs::default();
        for l in [&link, &dangling] {
            assert!(
                matches!(inputs.check_file(l), Err(OutputError::NotRegular { .. })),
                "{l:?}"
            );
        }
        assert!(inputs.check_file(&target).is_ok());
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
        assert!(inputs.check_folder(&out, FolderKind::Bank).is_ok());
        std::fs::create_dir(&out).unwrap();
        assert!(inputs.check_folder(&out, FolderKind::Bank).is_ok());
        std::fs::write(out.join("thesis.pdf"), b"precious").unwrap();
        let e = inputs.check_folder(&out, FolderKind::Bank).unwrap_err();
        assert!(e.to_string().contains("bank.json"), "{e}");
        std::fs::write(out.join("bank.json"), b"{}").unwrap();
        assert!(inputs.check_folder(&out, FolderKind::Bank).is_ok());
        let file = d.path().join("file");
        std::fs::write(&file, b"x").unwrap();
        assert!(matches!(
            inputs.check_folder(&file, FolderKind::Bank),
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
            inputs.check_folder(&bank, FolderKind::Bank),
            Err(OutputError::HoldsInput { .. })
        ));
        assert!(matches!(
            inputs.check_folder(d.path(), FolderKind::Bank),
            Err(OutputError::HoldsInput { .. })
        ));
    }

    #[test]
    fn nothing_is_written_inside_an_input_folder() {
        let d = tempfile::tempdir().unwrap();
        let fleet = d.path().join("fleet");
        std::fs::create_dir_all(fleet.join("line=a")).unwrap();
        let inputs = Inputs::new([fleet.as_path()]);
        for out in [fleet.join("x.parquet"), fleet.join("line=a/new/x.csv")] {
            assert!(
                matches!(inputs.check_file(&out), Err(OutputError::InsideInput { .. })),
                "{}",
                out.display()
            );
        }
        assert!(matches!(
            inputs.check_folder(&fleet.join("est"), FolderKind::Estimates),
            Err(OutputError::InsideInput { .. })
        ));
        // beside the folder is fine, and so is a file that merely shares its prefix
        assert!(inputs.check_file(&d.path().join("fleet.csv")).is_ok());
        assert!(inputs
            .check_folder(&d.path().join("est"), FolderKind::Estimates)
            .is_ok());
        // an input file is no folder: its siblings are free
        let f = d.path().join("run.parquet");
        std::fs::write(&f, b"x").unwrap();
        assert!(Inputs::new([f.as_path()]).check_file(&d.path().join("m.json")).is_ok());
    }

    #[test]
    fn a_folder_of_nights_holds_only_nights() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("nights");
        assert!(check_ours(&out, FolderKind::Nights).is_ok(), "new");
        std::fs::create_dir(&out).unwrap();
        assert!(check_ours(&out, FolderKind::Nights).is_ok(), "empty");
        std::fs::create_dir_all(out.join("2026-12-01")).unwrap();
        std::fs::write(out.join("2026-12-01/summary.json"), b"{}").unwrap();
        std::fs::write(out.join(".fleetgeom.lock"), b"").unwrap();
        std::fs::create_dir_all(out.join(".tmp-2026-12-02-7")).unwrap();
        assert!(
            check_ours(&out, FolderKind::Nights).is_ok(),
            "nights and hidden entries"
        );
        let refused = |name: &str, make: &dyn Fn(&Path)| {
            let p = out.join(name);
            make(&p);
            let e = check_ours(&out, FolderKind::Nights).unwrap_err();
            assert!(matches!(e, OutputError::NotOurs { .. }), "{name}: {e}");
            assert!(e.to_string().contains(&format!("`{name}`")), "{e}");
            if p.is_dir() {
                std::fs::remove_dir_all(&p).unwrap();
            } else {
                std::fs::remove_file(&p).unwrap();
            }
        };
        refused("thesis.txt", &|p| std::fs::write(p, b"x").unwrap());
        refused("2026-12-03", &|p| std::fs::create_dir(p).unwrap());
        refused("bank", &|p| {
            std::fs::create_dir(p).unwrap();
            std::fs::write(p.join("summary.json"), b"{}").unwrap();
        });
        refused("2026-12-0x", &|p| {
            std::fs::create_dir(p).unwrap();
            std::fs::write(p.join("summary.json"), b"{}").unwrap();
        });
        assert!(check_ours(&out, FolderKind::Nights).is_ok());
    }

    #[test]
    fn old_fleets_and_demo_folders_without_a_marker_are_ours() {
        let d = tempfile::tempdir().unwrap();
        let demo = d.path().join("demo");
        let fleet = demo.join("fleet");
        std::fs::create_dir_all(fleet.join("line=a/date=2026-12-01")).unwrap();
        std::fs::create_dir_all(fleet.join("_tracks")).unwrap();
        std::fs::write(fleet.join("_complete"), b"").unwrap();
        std::fs::create_dir_all(demo.join("nights")).unwrap();
        assert!(check_ours(&fleet, FolderKind::Fleet).is_ok());
        assert!(check_ours(&demo, FolderKind::Demo).is_ok());
        std::fs::write(fleet.join("notes.txt"), b"mine").unwrap();
        assert!(check_ours(&fleet, FolderKind::Fleet).is_err());
        assert!(check_ours(&demo, FolderKind::Demo).is_err(), "its fleet is not ours");
        std::fs::remove_file(fleet.join("notes.txt")).unwrap();
        std::fs::create_dir_all(demo.join("photos")).unwrap();
        assert!(check_ours(&demo, FolderKind::Demo).is_err());
        // a folder of underscored names only, no partition: not a fleet
        let bare = d.path().join("bare");
        std::fs::create_dir_all(bare.join("_tracks")).unwrap();
        assert!(check_ours(&bare, FolderKind::Fleet).is_err());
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
