//! Folder walks that see each file once. A folder given to a command is
//! walked without following symbolic links: a link to a folder could lead
//! back up the tree (`up -> ..`, `line=west -> <root>`) and make the same
//! recordings appear under thousands of paths, and a link out of the folder
//! reads what the user did not name. Every link met is listed once, with the
//! reason it was not followed, so nothing is skipped silently; a file or
//! folder named on the command line is taken as given, link or not.

use std::path::{Path, PathBuf};

/// What a walk found: the files kept, in path order, and the entries it did
/// not follow (links, unreadable folders), each once with its reason.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Walk {
    pub files: Vec<PathBuf>,
    pub skipped: Vec<(PathBuf, String)>,
}

/// Walks the folder `root`: descends into every real sub-folder that
/// `enter(folder, depth)` accepts (depth 1 for `root`'s own entries), keeps
/// every regular file that `keep` accepts, and passes over hidden entries
/// (ours: temporary folders, locks). Paths are reported under `root` as
/// given.
pub fn walk_folder(root: &Path, enter: impl Fn(&Path, usize) -> bool, keep: impl Fn(&Path) -> bool) -> Walk {
    let mut walk = Walk::default();
    let inside = root.canonicalize().ok();
    let mut stack = vec![(root.to_path_buf(), 0usize)];
    while let Some((dir, depth)) = stack.pop() {
        let rd = match std::fs::read_dir(&dir) {
            Ok(rd) => rd,
            Err(e) => {
                walk.skipped.push((dir, format!("cannot be read: {e}")));
                continue;
            }
        };
        for entry in rd.flatten() {
            let p = entry.path();
            if p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')) {
                continue;
            }
            let Ok(kind) = entry.file_type() else {
                walk.skipped.push((p, "cannot be read".into()));
                continue;
            };
            if kind.is_symlink() {
                if enter(&p, depth + 1) || keep(&p) {
                    walk.skipped.push((p.clone(), link_reason(&p, inside.as_deref())));
                }
            } else if kind.is_dir() {
                if enter(&p, depth + 1) {
                    stack.push((p, depth + 1));
                }
            } else if kind.is_file() && keep(&p) {
                walk.files.push(p);
            }
        }
    }
    walk.files.sort();
    walk.skipped.sort();
    walk
}

/// Why the link `p` was not followed.
fn link_reason(p: &Path, root: Option<&Path>) -> String {
    match p.canonicalize() {
        Err(_) => "a symbolic link to nothing (or a loop); not followed".into(),
        Ok(target) if root.is_some_and(|r| target.starts_with(r)) => format!(
            "a symbolic link to {} inside the same folder, which is read at its own place; not followed",
            target.display()
        ),
        Ok(target) => format!(
            "a symbolic link out of the folder (to {}); not followed: name the target itself to read it",
            target.display()
        ),
    }
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;
    use std::os::unix::fs::symlink;

    fn parquet(p: &Path) -> bool {
        p.extension().is_some_and(|x| x == "parquet")
    }

    #[test]
    fn link_loops_and_links_out_are_listed_once_and_not_followed() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("fleet");
        let deep = root.join("a/b");
        std::fs::create_dir_all(&deep).unwrap();
        std::fs::write(deep.join("run.parquet"), b"x").unwrap();
        std::fs::write(root.join("a/notes.txt"), b"x").unwrap();
        std::fs::create_dir(root.join(".tmp")).unwrap();
        std::fs::write(root.join(".tmp/hidden.parquet"), b"x").unwrap();
        let outside = d.path().join("elsewhere.parquet");
        std::fs::write(&outside, b"x").unwrap();
        symlink("..", deep.join("up")).unwrap();
        symlink(&root, root.join("a/again")).unwrap();
        symlink(&outside, root.join("a/out.parquet")).unwrap();
        symlink(root.join("missing"), root.join("dangling.parquet")).unwrap();
        let w = walk_folder(&root, |_, _| true, parquet);
        assert_eq!(w.files, [deep.join("run.parquet")]);
        let skipped: Vec<&Path> = w.skipped.iter().map(|(p, _)| p.as_path()).collect();
        assert_eq!(
            skipped,
            [
                root.join("a/again").as_path(),
                root.join("a/b/up").as_path(),
                root.join("a/out.parquet").as_path(),
                root.join("dangling.parquet").as_path(),
            ]
        );
        let reason = |name: &str| &w.skipped.iter().find(|(p, _)| p.ends_with(name)).unwrap().1;
        assert!(
            reason("a/again").contains("inside the same folder"),
            "{}",
            reason("a/again")
        );
        assert!(
            reason("out.parquet").contains("out of the folder"),
            "{}",
            reason("out.parquet")
        );
        // `up` is `a`, a folder walked at its own place
        assert!(reason("b/up").contains("inside the same folder"), "{}", reason("b/up"));
        assert!(reason("dangling.parquet").contains("to nothing"));
    }

    #[test]
    fn enter_sees_each_folder_with_its_depth() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("keep/x")).unwrap();
        std::fs::create_dir_all(d.path().join("other")).unwrap();
        std::fs::write(d.path().join("keep/x/r.parquet"), b"x").unwrap();
        std::fs::write(d.path().join("other/r.parquet"), b"x").unwrap();
        let w = walk_folder(
            d.path(),
            |p, depth| depth > 1 || p.file_name().is_some_and(|n| n == "keep"),
            parquet,
        );
        assert_eq!(w.files, [d.path().join("keep/x/r.parquet")]);
        assert!(w.skipped.is_empty());
    }
}
