//! The documentation runs as written: every `sh` block of `README.md` and `docs/*.md` is
//! run with bash (`-euo pipefail`) from a sandbox laid out like the repository's root
//! (`tests/data` linked in, `pointsieve` on PATH and at `target/release/pointsieve`), one
//! sandbox per page so that a page's blocks can build on each other, in order.
//!
//! A block preceded by `<!-- docs-test: skip (REASON) -->` is not run (a tool that is not
//! installed here); `<!-- docs-test: python (…) -->` blocks need the installed Python
//! package and are run by `python/tests/test_docs.py`. The README's quick start begins with
//! `cargo build --release && `: that prefix is dropped, the binary this test was built
//! with standing for the build. Relative links must name files that exist, and no page may
//! point at files outside the repository.

use std::path::{Path, PathBuf};
use std::process::Command;

/// One fenced block of a Markdown page.
struct Block {
    lang: String,
    /// The `docs-test:` marker of the comment line just before the fence, if any.
    marker: Option<String>,
    body: String,
    line: usize,
}

fn blocks(text: &str) -> Vec<Block> {
    let mut out = Vec::new();
    let mut marker: Option<String> = None;
    let mut open: Option<Block> = None;
    for (i, line) in text.lines().enumerate() {
        if let Some(b) = open.as_mut() {
            if line.trim_start().starts_with("```") {
                out.push(open.take().unwrap());
            } else {
                b.body.push_str(line);
                b.body.push('\n');
            }
            continue;
        }
        if let Some(rest) = line.trim().strip_prefix("```") {
            open = Some(Block {
                lang: rest.trim().to_string(),
                marker: marker.take(),
                body: String::new(),
                line: i + 1,
            });
        } else if let Some(m) = line
            .trim()
            .strip_prefix("<!-- docs-test:")
            .and_then(|m| m.strip_suffix("-->"))
        {
            marker = Some(m.trim().to_string());
        } else if !line.trim().is_empty() {
            marker = None;
        }
    }
    assert!(open.is_none(), "a fence is never closed");
    out
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn pages() -> Vec<PathBuf> {
    let mut v = vec![root().join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    assert!(docs.len() >= 5, "docs/ holds {docs:?}");
    v.extend(docs);
    v
}

/// A folder laid out like the repository's root for the examples.
fn sandbox(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pointsieve-docs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let exe = Path::new(env!("CARGO_BIN_EXE_pointsieve"));
    for sub in ["tests", "target/release", "bin"] {
        std::fs::create_dir_all(d.join(sub)).unwrap();
    }
    std::os::unix::fs::symlink(root().join("tests/data"), d.join("tests/data")).unwrap();
    std::os::unix::fs::symlink(exe, d.join("target/release/pointsieve")).unwrap();
    std::os::unix::fs::symlink(exe, d.join("bin/pointsieve")).unwrap();
    d
}

#[test]
fn every_sh_example_runs_as_written() {
    let mut ran = 0;
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        let name = page.file_name().unwrap().to_string_lossy().to_string();
        let sh: Vec<Block> = blocks(&text)
            .into_iter()
            .filter(|b| b.lang == "sh")
            .collect();
        if sh.is_empty() {
            continue;
        }
        let dir = sandbox(&name);
        let path = format!(
            "{}:{}",
            dir.join("bin").display(),
            std::env::var("PATH").unwrap()
        );
        for b in sh {
            match b.marker.as_deref() {
                Some(m) if m.starts_with("skip (") && m.ends_with(')') && m.len() > 8 => continue,
                Some(m) if m.starts_with("python") => continue,
                Some(m) => panic!("{name}:{}: unknown docs-test marker {m:?}", b.line),
                None => {}
            }
            let body = b.body.replace("cargo build --release && ", "");
            assert!(!body.contains("cargo "), "{name}:{}: runs cargo", b.line);
            let out = Command::new("bash")
                .args(["-euo", "pipefail", "-c", &body])
                .current_dir(&dir)
                .env("PATH", &path)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "{name}:{}: the example failed ({})\n--- block\n{body}--- stdout\n{}--- stderr\n{}",
                b.line,
                out.status,
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
            ran += 1;
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
    // The README's quick start, the CLI page, pipelines (stdin, COPC, VPC) at least.
    assert!(ran >= 5, "only {ran} examples ran");
}

#[test]
fn every_python_block_is_run_or_marked() {
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for b in blocks(&text).into_iter().filter(|b| b.lang == "python") {
            // Unmarked Python blocks are run by python/tests/test_docs.py.
            if let Some(m) = b.marker {
                assert!(
                    m.starts_with("skip ("),
                    "{}:{}: marker {m:?}",
                    page.display(),
                    b.line
                );
            }
        }
    }
}

#[test]
fn links_name_files_of_the_repository() {
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        let here = page.parent().unwrap();
        assert!(
            !text.contains("../shared") && !text.contains("SPEC"),
            "{}: points outside the repository",
            page.display()
        );
        let mut rest = text.as_str();
        while let Some(i) = rest.find("](") {
            rest = &rest[i + 2..];
            let target = &rest[..rest.find(')').unwrap_or(0)];
            let file = target.split('#').next().unwrap();
            if file.is_empty() || file.contains("://") || file.contains(' ') {
                continue;
            }
            assert!(
                here.join(file).exists(),
                "{}: link to missing {file}",
                page.display()
            );
        }
    }
}
