//! The house rules of docs/architecture.md, "Module map", checked on the sources: kernels/ holds no graph op,
//! no file in src/ is over 800 lines, and no two files import each other.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Every `.rs` file under `dir`, relative to the crate root.
fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

fn src_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut v = Vec::new();
    rust_files(&root, &mut v);
    v.sort();
    v
}

/// The module path of a file under src/ (`kernels/conv/mod.rs` -> ["kernels", "conv"]; `lib.rs` -> []).
fn module_of(file: &Path) -> Vec<String> {
    let rel = file
        .strip_prefix(Path::new(env!("CARGO_MANIFEST_DIR")).join("src"))
        .unwrap();
    let mut parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if !matches!(stem, "mod" | "lib" | "main") {
        parts.push(stem.to_string());
    }
    parts
}

/// The `use` statements of a file (outside `#[cfg(test)]` modules and comments), joined onto one line each.
fn use_statements(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur: Option<String> = None;
    for line in text.lines() {
        let t = line.trim();
        if t.starts_with("#[cfg(test)]") {
            break;
        }
        if let Some(c) = cur.as_mut() {
            c.push_str(t);
            if t.ends_with(';') {
                out.push(cur.take().unwrap());
            }
            continue;
        }
        let t = t.strip_prefix("pub ").unwrap_or(t);
        let t = t
            .strip_prefix("pub(crate) ")
            .or_else(|| t.strip_prefix("pub(super) "))
            .unwrap_or(t);
        if let Some(rest) = t.strip_prefix("use ") {
            if rest.ends_with(';') {
                out.push(rest.to_string());
            } else {
                cur = Some(rest.to_string());
            }
        }
    }
    out
}

/// The module paths a `use` statement imports from (`crate::a::b::{c, d::e}` -> a::b::c, a::b::d::e ...),
/// relative to `here` for `super::` and `self::`. Items are kept as path ends; the caller resolves them to files.
fn imported_paths(stmt: &str, here: &[String]) -> Vec<Vec<String>> {
    let stmt = stmt.trim_end_matches(';').replace(' ', "");
    fn expand(prefix: &str, rest: &str, out: &mut Vec<String>) {
        if let Some(i) = rest.find('{') {
            let head = &rest[..i];
            let inner = &rest[i + 1..rest.len() - 1];
            let mut depth = 0;
            let mut start = 0;
            let bytes: Vec<char> = inner.chars().collect();
            for (j, ch) in bytes.iter().enumerate() {
                match ch {
                    '{' => depth += 1,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        let part: String = bytes[start..j].iter().collect();
                        expand(&format!("{prefix}{head}"), &part, out);
                        start = j + 1;
                    }
                    _ => {}
                }
            }
            let part: String = bytes[start..].iter().collect();
            if !part.is_empty() {
                expand(&format!("{prefix}{head}"), &part, out);
            }
        } else {
            out.push(format!("{prefix}{rest}"));
        }
    }
    let mut flat = Vec::new();
    expand("", &stmt, &mut flat);
    flat.into_iter()
        .filter_map(|p| {
            let p = p.split("as").next().unwrap().to_string();
            let segs: Vec<&str> = p.split("::").filter(|s| !s.is_empty()).collect();
            let (first, rest) = segs.split_first()?;
            let mut base: Vec<String> = match *first {
                "crate" => Vec::new(),
                "super" => here[..here.len().saturating_sub(1)].to_vec(),
                "self" => here.to_vec(),
                _ => return None, // std, other crates, or a child module path (resolved by rustc)
            };
            let mut rest = rest.to_vec();
            while rest.first() == Some(&"super") {
                base.pop();
                rest.remove(0);
            }
            base.extend(rest.iter().map(|s| s.to_string()));
            Some(base)
        })
        .collect()
}

#[test]
fn kernels_hold_no_graph_op() {
    let bad: Vec<String> = src_files()
        .into_iter()
        .filter(|f| module_of(f).first().is_some_and(|m| m == "kernels"))
        .filter(|f| {
            let t = std::fs::read_to_string(f).unwrap();
            t.contains("from_op") || t.contains("impl<T: Float> Tensor<T>")
        })
        .map(|f| f.display().to_string())
        .collect();
    assert!(bad.is_empty(), "graph ops under src/kernels: {bad:?}");
}

#[test]
fn no_source_file_is_over_800_lines() {
    let long: Vec<(String, usize)> = src_files()
        .into_iter()
        .map(|f| {
            let n = std::fs::read_to_string(&f).unwrap().lines().count();
            (f.display().to_string(), n)
        })
        .filter(|(_, n)| *n > 800)
        .collect();
    assert!(long.is_empty(), "files over 800 lines: {long:?}");
}

#[test]
fn no_two_files_import_each_other() {
    let files = src_files();
    let by_module: BTreeMap<Vec<String>, PathBuf> =
        files.iter().map(|f| (module_of(f), f.clone())).collect();
    // file -> the files it imports from (the longest module path prefix that is a file)
    let mut imports: BTreeMap<PathBuf, BTreeSet<PathBuf>> = BTreeMap::new();
    for f in &files {
        let here = module_of(f);
        let text = std::fs::read_to_string(f).unwrap();
        for stmt in use_statements(&text) {
            for path in imported_paths(&stmt, &here) {
                let target = (1..=path.len())
                    .rev()
                    .find_map(|n| by_module.get(&path[..n]))
                    .or_else(|| by_module.get(&Vec::new()));
                if let Some(t) = target
                    && t != f
                {
                    imports.entry(f.clone()).or_default().insert(t.clone());
                }
            }
        }
    }
    let mut circles = Vec::new();
    for (a, targets) in &imports {
        for b in targets {
            if a < b && imports.get(b).is_some_and(|t| t.contains(a)) {
                circles.push(format!("{} <-> {}", a.display(), b.display()));
            }
        }
    }
    // the check itself must see imports: the detector imports the volume builder
    let det = by_module[&vec!["model".to_string(), "detector".to_string()]].clone();
    assert!(imports[&det].contains(&by_module[&vec!["model".to_string(), "volume".to_string()]]));
    assert!(circles.is_empty(), "two-file import circles: {circles:#?}");
}
