//! The option table (`pointsieve::options`) is what the user reads: docs/cli.md's options
//! table and `pointsieve denoise --help` list exactly its CLI options, with its defaults.
//! (The Python keywords are checked against it by python/tests/test_native.py.)

mod common;

use pointsieve::options::{OPTIONS, Opt};
use std::collections::BTreeSet;

fn cli_options() -> Vec<&'static Opt> {
    OPTIONS.iter().filter(|o| o.fronts.cli).collect()
}

/// The flag names (without dashes) in a piece of text, in order.
fn flags(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(i) = rest.find("--") {
        let tail = &rest[i + 2..];
        let n = tail
            .find(|c: char| !(c.is_ascii_lowercase() || c == '-'))
            .unwrap_or(tail.len());
        if n > 0 {
            out.push(tail[..n].to_string());
        }
        rest = &tail[n..];
    }
    out
}

/// docs/cli.md's options table: (flags of the first cell, the default cell).
fn docs_rows() -> Vec<(Vec<String>, String)> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/cli.md"))
        .expect("docs/cli.md");
    let mut lines = text
        .lines()
        .skip_while(|l| !l.starts_with("| option | default |"))
        .skip(2);
    let mut rows = Vec::new();
    for l in lines.by_ref() {
        if !l.starts_with('|') {
            break;
        }
        // A cell may hold `\|` (the alternatives of a value).
        let cells: Vec<String> = l
            .replace("\\|", "\u{0}")
            .split('|')
            .map(|c| c.trim().replace('\u{0}', "|"))
            .collect();
        let option = &cells[1];
        let head = option.split(' ').next().unwrap_or("");
        rows.push((
            flags(head.trim_end_matches(','))
                .into_iter()
                .chain(
                    // `-q, --quiet`: the long flag is the second word.
                    if head.ends_with(',') {
                        flags(option)
                    } else {
                        vec![]
                    },
                )
                .collect(),
            cells[2].clone(),
        ));
    }
    assert!(!rows.is_empty(), "no options table in docs/cli.md");
    rows
}

#[test]
fn docs_table_is_the_option_table() {
    let rows = docs_rows();
    let mut seen = BTreeSet::new();
    for (names, default) in &rows {
        assert_eq!(names.len(), 1, "one option a row in docs/cli.md: {names:?}");
        let name = &names[0];
        let Some(o) = cli_options().into_iter().find(|o| o.name == name) else {
            panic!("docs/cli.md lists --{name}, which is not in the option table");
        };
        assert!(seen.insert(name.clone()), "--{name} twice in docs/cli.md");
        if let Some(d) = o.default {
            assert_eq!(default, d, "the default of --{name} in docs/cli.md");
        }
    }
    for o in cli_options() {
        assert!(
            seen.contains(o.name),
            "docs/cli.md does not list --{}",
            o.name
        );
    }
}

#[test]
fn help_is_the_option_table() {
    let out = common::ok(&["denoise", "--help"]);
    let help = String::from_utf8(out.stdout).unwrap();
    // Each option's block: from its flag at the start of a line to the next one.
    let mut blocks: Vec<(String, String)> = Vec::new();
    for line in help.lines() {
        let t = line.trim_start();
        let head = t.split(' ').next().unwrap_or("");
        let flag = if head.starts_with("--") {
            Some(head)
        } else if head.starts_with('-') && head.ends_with(',') {
            t.split(' ').nth(1)
        } else {
            None
        };
        match flag {
            Some(f) if line.starts_with("  ") => {
                blocks.push((f.trim_start_matches("--").to_string(), t.to_string()))
            }
            _ => {
                if let Some(b) = blocks.last_mut() {
                    b.1 = format!("{} {t}", b.1);
                }
            }
        }
    }
    let listed: BTreeSet<&str> = blocks.iter().map(|(n, _)| n.as_str()).collect();
    let mut expected: BTreeSet<&str> = cli_options().iter().map(|o| o.name).collect();
    expected.extend(["output", "help"]);
    assert_eq!(listed, expected, "the flags of `pointsieve denoise --help`");
    for o in cli_options() {
        let (_, text) = blocks.iter().find(|(n, _)| n == o.name).unwrap();
        assert!(text.contains(o.help), "--{}: {text}", o.name);
        if let Some(r) = o.range {
            assert!(text.contains(&format!("({r})")), "--{}: {text}", o.name);
        }
        if let Some(d) = o.default_help.or(o.default) {
            assert!(
                text.contains(&format!("default: {d}]"))
                    || text.contains(&format!("default: {d};")),
                "--{}: the help does not show the default {d:?}: {text}",
                o.name
            );
        }
        if !o.applies.is_empty() {
            assert!(
                text.contains(&format!("[{}", o.applies)),
                "--{}: {text}",
                o.name
            );
        }
    }
}
