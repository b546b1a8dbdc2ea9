//! The library's layers point one way (docs/ARCHITECTURE.md): a module may
//! use modules of its own layer or below, never above, and no two top-level
//! modules use each other. This test reads the sources, so a new import that
//! points up a layer fails here with the file and the line.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Top-level library modules by layer, bottom first (docs/ARCHITECTURE.md,
/// after ../shared/DESIGN.md "Layout").
const LAYERS: &[(&str, &[&str])] = &[
    ("data", &["data", "rng", "batch"]),
    ("domain", &["track", "vehicle", "sim"]),
    ("kernels", &["simd", "kernel"]),
    ("compute", &["compute", "gpu"]),
    ("identification", &["ident", "synthetic"]),
    ("analysis", &["assess", "uncertainty", "report"]),
    ("workflows", &["banks", "nightly", "accuracy", "engine", "ingest"]),
];

fn layer_of(module: &str) -> Option<usize> {
    LAYERS.iter().position(|(_, ms)| ms.contains(&module))
}

/// Every `.rs` file below `dir`, sorted.
fn sources(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// The top-level modules a line names after `crate::`, including those in a
/// `crate::{a::.., b}` group.
fn crate_refs(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = line;
    while let Some(i) = rest.find("crate::") {
        rest = &rest[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            // the first name of each entry at depth 0 of the group
            let (mut depth, mut expecting, mut name) = (0, true, String::new());
            for c in group.chars() {
                let ident = c.is_alphanumeric() || c == '_';
                if expecting && depth == 0 && ident {
                    name.push(c);
                    continue;
                }
                if !name.is_empty() {
                    out.push(std::mem::take(&mut name));
                    expecting = false;
                }
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => expecting = true,
                    _ => {}
                }
            }
        } else {
            let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            if !name.is_empty() {
                out.push(name);
            }
        }
    }
    out
}

#[test]
fn crate_refs_reads_paths_and_groups() {
    assert_eq!(crate_refs("use crate::ident::Poly;"), ["ident"]);
    assert_eq!(
        crate_refs("use crate::{data::Track, rng::Rng, kernel};"),
        ["data", "rng", "kernel"]
    );
    assert_eq!(
        crate_refs("let x = crate::track::fft(crate::simd::dot(a));"),
        ["track", "simd"]
    );
    assert!(crate_refs("no paths here").is_empty());
}

#[test]
fn layers_point_one_way() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut uses: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut upward = Vec::new();
    let mut unknown = BTreeSet::new();
    for file in sources(&src) {
        let rel = file.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        // the binary's side may use everything; tests may reach across layers
        if ["main", "lib", "cli"].contains(&top.as_str()) || rel.ends_with("tests.rs") {
            continue;
        }
        let Some(own) = layer_of(&top) else {
            unknown.insert(top);
            continue;
        };
        let text = std::fs::read_to_string(&file).unwrap();
        for (k, line) in text.lines().enumerate() {
            // test modules sit at the end of a file
            if line.trim_start().starts_with("#[cfg(test)]") {
                break;
            }
            if line.trim_start().starts_with("//") {
                continue;
            }
            for m in crate_refs(line) {
                if m == top {
                    continue;
                }
                match layer_of(&m) {
                    None => {
                        unknown.insert(m);
                    }
                    Some(l) if l > own => upward.push(format!(
                        "src/{}:{}: {top} ({}) uses {m} ({})",
                        rel.display(),
                        k + 1,
                        LAYERS[own].0,
                        LAYERS[l].0
                    )),
                    Some(_) => {
                        uses.entry(top.clone()).or_default().insert(m);
                    }
                }
            }
        }
    }
    assert!(unknown.is_empty(), "modules missing from LAYERS: {unknown:?}");
    assert!(
        upward.is_empty(),
        "imports that point up a layer:\n{}",
        upward.join("\n")
    );
    let mut cycles = Vec::new();
    for (a, bs) in &uses {
        for b in bs {
            if a < b && uses.get(b).is_some_and(|s| s.contains(a)) {
                cycles.push(format!("{a} <-> {b}"));
            }
        }
    }
    assert!(cycles.is_empty(), "modules that use each other: {cycles:?}");
}
