//! Helpers shared by the integration tests (`mod common;` in a test file).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Every entry below `dir` with its bytes (folders as `<dir>`), so a test
/// can assert that a refused command changed, added and removed nothing.
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p.clone());
                out.insert(p, b"<dir>".to_vec());
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}
