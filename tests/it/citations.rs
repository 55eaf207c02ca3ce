//! `.ci/check-citations`: every docs citation with a heading must resolve, and documents outside the
//! repository must not be cited. The script runs on small made-up trees (each problem it must catch) and on
//! the repository itself.

use std::path::{Path, PathBuf};
use std::process::Command;

/// A leading `@` stands for the docs folder, so that this file cites no document itself.
fn cite(text: &str) -> String {
    text.replace('@', "docs/")
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(".ci/check-citations")
}

/// Runs the checker on `root`: (exit code, stdout).
fn check(root: &Path) -> (i32, String) {
    let out = Command::new("perl")
        .arg(script())
        .arg(root)
        .output()
        .expect("perl runs");
    (
        out.status.code().expect("exit code"),
        String::from_utf8_lossy(&out.stdout).into_owned(),
    )
}

/// A tree with `@notes.md` (two headings) and one source file with `src_text`.
fn tree(src_text: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("docs")).unwrap();
    std::fs::create_dir_all(dir.path().join("src")).unwrap();
    std::fs::write(
        dir.path().join("docs").join("notes.md"),
        "# Notes\n\n## Head: losses\n\ntext\n\n```sh\n# not a heading\n```\n### Voxel grid\n",
    )
    .unwrap();
    std::fs::write(dir.path().join("src/lib.rs"), cite(src_text)).unwrap();
    dir
}

#[test]
fn resolving_citations_pass() {
    let dir = tree(
        "//! See @notes.md, \"Head: losses\", \"Voxel grid\" and `@notes.md`.\n\
         /// Also (`@notes.md`, \"Voxel grid\", step 3).\n",
    );
    assert_eq!(check(dir.path()), (0, String::new()));
}

#[test]
fn each_kind_of_broken_citation_is_reported_with_file_and_line() {
    let section = '\u{a7}';
    let cases = [
        (
            "//! ok\n//! (@notes.md, \"Head: loss\")\n".to_string(),
            "src/lib.rs:2: @notes.md has no heading \"Head: loss\"",
        ),
        (
            "// @notes.md, \"Voxel grid\", \"not a heading\"\n".to_string(),
            "src/lib.rs:1: @notes.md has no heading \"not a heading\"",
        ),
        (
            "// @missing.md, \"Voxel grid\"\n".to_string(),
            "src/lib.rs:1: cites @missing.md, which does not exist",
        ),
        (
            "// a heading inside a code fence is not one: @notes.md, \"not a heading\"\n"
                .to_string(),
            "has no heading \"not a heading\"",
        ),
        (
            "// @notes.md, \"Head:\n// losses\"\n".to_string(),
            "src/lib.rs:1: a cited heading of @notes.md runs past the end of the line",
        ),
        (
            format!("// as in design {section}4.3\n"),
            "src/lib.rs:1: cites a document that is not in the repository",
        ),
        (
            format!("// see reference-behaviour.md {section}2.6\n"),
            "src/lib.rs:1: cites a document that is not in the repository",
        ),
    ];
    for (text, expected) in cases {
        let dir = tree(&text);
        let expected = cite(expected);
        let (code, out) = check(dir.path());
        assert_eq!(code, 1, "{text:?} must fail, got {out:?}");
        assert!(
            out.contains(&expected),
            "{text:?}: {out:?} lacks {expected:?}"
        );
        assert!(out.contains("1 citation problem(s)"), "{out:?}");
    }
}

#[test]
fn the_repository_cites_only_headings_it_has() {
    let (code, out) = check(Path::new(env!("CARGO_MANIFEST_DIR")));
    assert_eq!(code, 0, "{out}");
}
