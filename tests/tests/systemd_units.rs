//! The systemd units in `deploy/systemd/` call the real binaries with flags those binaries have:
//! each unit's `ExecStart` is parsed (binary, subcommand, `--flags`) and every flag must appear
//! in that command's `--help`. A renamed flag (vision's `--zenoh-config` became `--config`) fails
//! here instead of on a production host.

use std::process::Command;

use kgrl_tests::{bin, repo_root};

/// `(binary, subcommand words, flags)` of a unit's `ExecStart`.
fn exec_start(unit: &str) -> (String, Vec<String>, Vec<String>) {
    // The `ExecStart=` line and its `\`-continued lines.
    let mut joined = String::new();
    for line in unit.lines().skip_while(|l| !l.starts_with("ExecStart=")) {
        let line = line.strip_prefix("ExecStart=").unwrap_or(line).trim();
        let (text, continued) = match line.strip_suffix('\\') {
            Some(t) => (t, true),
            None => (line, false),
        };
        joined.push_str(text);
        joined.push(' ');
        if !continued {
            break;
        }
    }
    let words: Vec<&str> = joined.split_whitespace().collect();
    let at = words
        .iter()
        .position(|w| w.starts_with("${KGRL_BIN}/"))
        .expect("ExecStart runs ${KGRL_BIN}/<binary>");
    let binary = words[at].trim_start_matches("${KGRL_BIN}/").to_string();
    let sub: Vec<String> =
        words[at + 1..].iter().take_while(|w| !w.starts_with('-')).map(|w| w.to_string()).collect();
    let flags = words[at + 1..]
        .iter()
        .filter(|w| w.starts_with("--"))
        .map(|w| w.trim_end_matches('\'').split('=').next().unwrap().to_string())
        .collect();
    (binary, sub, flags)
}

#[test]
fn every_unit_uses_flags_its_binary_has() {
    let dir = repo_root().join("deploy/systemd");
    let mut units: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "service"))
        .collect();
    units.sort();
    assert!(units.len() >= 5, "units in {}: {units:?}", dir.display());
    for unit in units {
        let text = std::fs::read_to_string(&unit).unwrap();
        let (binary, sub, flags) = exec_start(&text);
        assert!(!flags.is_empty(), "{}: no flags parsed", unit.display());
        let out = Command::new(bin(&binary)).args(&sub).arg("--help").output().unwrap();
        assert!(out.status.success(), "{} {sub:?} --help failed", binary);
        let help = String::from_utf8_lossy(&out.stdout);
        for flag in &flags {
            assert!(
                help.split(|c: char| c.is_whitespace() || c == ',').any(|w| w == flag),
                "{}: `{binary} {}` has no flag {flag}",
                unit.display(),
                sub.join(" ")
            );
        }
    }
}
