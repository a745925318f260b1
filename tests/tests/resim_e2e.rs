//! Deterministic re-simulation end to end: a short real `kgrl run` (learner and robot agent over
//! Zenoh, weights swapped between episodes) writes `run.mcap`; `robot-agent-tools resim` re-runs the
//! agent's control code on the logged inputs and finds every action and commanded pose identical
//! bit for bit, for the whole run and for one episode alone. A copy of the log with one action
//! changed by one ulp is caught at that episode, step and field; a log without the weights an
//! episode used, an unknown agent or episode and a file that is not MCAP get errors that name
//! the problem.
//!
//! Needs the workspace binaries (`kgrl`, `learner`, `robot-agent`), which `cargo test --workspace`
//! builds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use kgrl_log::recorder::McapLogWriter;
use kgrl_log_tools::LogFile;
use kgrl_protocol::{decode, encode, Body};
use kgrl_tests::bin;

fn resim(args: &[&str]) -> Output {
    Command::new(bin("robot-agent-tools")).arg("resim").args(args).env("RUST_LOG", "warn").output().unwrap()
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn fails_naming(args: &[&str], needle: &str) {
    let out = resim(args);
    assert!(!out.status.success(), "robot-agent-tools resim {args:?} succeeded: {}", text(&out));
    assert!(
        text(&out).contains(needle),
        "robot-agent-tools resim {args:?}: expected `{needle}` in: {}",
        text(&out)
    );
}

/// Copies `src` to `dst` message by message (keys, receive times, order), passing each decoded
/// message through `edit`: `None` drops it, `Some(body)` writes it re-encoded with its header.
fn rewrite(src: &Path, dst: &Path, mut edit: impl FnMut(&str, Body) -> Option<Body>) {
    let log = LogFile::open(src).unwrap();
    let mut w = McapLogWriter::create(dst, "resim-e2e", Some("kgrl/eu-kgrl/s2")).unwrap();
    let mut out = Vec::new();
    log.scan(|m| {
        let mut env = decode(m.data).expect("the run's log decodes");
        if let Some(body) = edit(&m.channel.key, env.body) {
            env.body = body;
            out.push((m.channel.key.clone(), encode(&env).unwrap(), m.log_time));
        }
    });
    for (key, payload, t) in out {
        w.write_sample(&key, &payload, t).unwrap();
    }
    w.finish(&BTreeMap::new()).unwrap();
}

#[test]
fn a_logged_run_re_simulates_bit_for_bit_and_a_tampered_log_is_caught() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_learner_settings(tmp.path());
    let out = tmp.path().join("run");
    let episodes = 3u64;
    let status = Command::new(bin("kgrl"))
        .args([
            "run",
            "--method",
            "eu-kgrl",
            "--seed",
            "2",
            "--episodes",
            &episodes.to_string(),
            "--no-recording",
        ])
        .arg("--out")
        .arg(&out)
        .arg("--learner-settings")
        .arg(&settings)
        .env("RUST_LOG", "info,zenoh=warn")
        .status()
        .unwrap();
    assert!(status.success(), "kgrl run exited with {status}");
    let mcap: PathBuf = out.join("eu-kgrl").join("seed-2").join("run.mcap");
    let file = mcap.to_str().unwrap();

    // The whole run: identical, every step's commanded pose compared.
    let ok = resim(&["--log", file, "--agent", "a0", "--json"]);
    assert!(ok.status.success(), "{}", text(&ok));
    let report: serde_json::Value = serde_json::from_slice(&ok.stdout).unwrap();
    let eps = report["episodes"].as_array().unwrap();
    assert_eq!(eps.len() as u64, episodes, "{report:#}");
    assert!(eps.iter().all(|e| e["mismatch"].is_null()), "{report:#}");
    let steps: u64 = eps.iter().map(|e| e["steps"].as_u64().unwrap()).sum();
    let checked: u64 = eps.iter().map(|e| e["commanded_checked"].as_u64().unwrap()).sum();
    assert!(steps > 100, "{report:#}");
    assert_eq!(checked, steps, "the launcher logged every step's AgentState");
    let versions: Vec<u64> = eps.iter().map(|e| e["policy_version"].as_u64().unwrap()).collect();
    assert_eq!(versions[0], 0, "the first episode acts before any weights");
    assert!(versions[1..].iter().all(|&v| v >= 1), "later episodes act with learned weights: {versions:?}");
    let csv = std::fs::read_to_string(out.join("eu-kgrl/seed-2/episodes.csv")).unwrap();
    let lengths: u64 =
        csv.lines().skip(1).map(|l| l.split(',').nth(7).unwrap().parse::<u64>().unwrap()).sum();
    assert_eq!(lengths, steps, "the episodes of episodes.csv, step for step");
    let plain = resim(&["--log", file]);
    assert!(plain.status.success(), "{}", text(&plain));
    assert!(
        text(&plain).contains(&format!("a0: {episodes} episodes, {steps} steps identical")),
        "{}",
        text(&plain)
    );

    // One episode alone, from its logged RNG position and weights.
    let one = resim(&["--log", file, "--episode", "2", "--json"]);
    assert!(one.status.success(), "{}", text(&one));
    let r: serde_json::Value = serde_json::from_slice(&one.stdout).unwrap();
    assert_eq!(r["episodes"].as_array().unwrap().len(), 1);
    assert_eq!(r["episodes"][0]["episode"], 2);

    // One action of episode 1, step 5, one ulp off.
    let tampered = tmp.path().join("tampered.mcap");
    let mut changed = None;
    rewrite(&mcap, &tampered, |_, body| match body {
        Body::TransitionBatch(mut b) => {
            if let Some(t) = b.transitions.iter_mut().find(|t| t.episode_id == 1 && t.step == 5) {
                let a = t.action[1];
                t.action[1] = f32::from_bits(a.to_bits() ^ 1);
                changed = Some((a, t.action[1]));
            }
            Some(Body::TransitionBatch(b))
        }
        other => Some(other),
    });
    let (orig, bad) = changed.expect("episode 1 has a step 5");
    let out_t = resim(&["--log", tampered.to_str().unwrap(), "--agent", "a0"]);
    assert!(!out_t.status.success(), "a tampered log must fail: {}", text(&out_t));
    let t = text(&out_t);
    assert!(t.contains("MISMATCH at episode 1 step 5: action[1]"), "{t}");
    assert!(t.contains(&format!("{bad:e}")) && t.contains(&format!("{orig:e}")), "both values named: {t}");
    assert!(t.contains("1 of 3 episodes differ: [1]"), "{t}");
    // The other episodes of the tampered log are still identical.
    let e2 = resim(&["--log", tampered.to_str().unwrap(), "--episode", "2"]);
    assert!(e2.status.success(), "{}", text(&e2));

    // Without the weights of the last episode's version.
    let last = *versions.last().unwrap();
    let no_weights = tmp.path().join("no-weights.mcap");
    rewrite(&mcap, &no_weights, |_, body| match body {
        Body::PolicyWeights(w) if w.version == last => None,
        other => Some(other),
    });
    fails_naming(
        &["--log", no_weights.to_str().unwrap()],
        &format!("episode 2 acted with policy version {last}, which is not in the log"),
    );

    // Other mistakes.
    fails_naming(
        &["--log", file, "--agent", "a7"],
        "no AgentRunConfig of agent `a7` in the log (agents seen: a0)",
    );
    fails_naming(
        &["--log", file, "--episode", "99"],
        "agent `a0` has no episode 99 in the log; logged episodes: 0-2",
    );
    let csv_path = out.join("eu-kgrl/seed-2/episodes.csv");
    fails_naming(&["--log", csv_path.to_str().unwrap()], "is not an MCAP file");
    fails_naming(&["--log", tmp.path().join("missing.mcap").to_str().unwrap()], "missing.mcap");
    fails_naming(&["--log", file, "--agent", "a/0"], "--agent `a/0`");
}

/// An agent's own `--mcap` log (no launcher, no learner): deterministic actions (`--eval`),
/// commanded poses logged at every 7th step only, and re-simulated from it alone.
#[test]
fn an_agents_own_log_re_simulates() {
    let tmp = tempfile::tempdir().unwrap();
    let own = tmp.path().join("agent.mcap");
    let status = Command::new(bin("robot-agent"))
        .args(["run", "--episodes", "2", "--seed", "5", "--eval", "--state-every", "7", "--ack-grace-s", "0"])
        .args(["--method", "kgrl", "--prefix", "own"])
        .arg("--mcap")
        .arg(&own)
        .env("RUST_LOG", "info,zenoh=warn")
        .status()
        .unwrap();
    assert!(status.success(), "robot-agent run exited with {status}");
    let out = resim(&["--log", own.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", text(&out));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let eps = r["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2, "{r:#}");
    for e in eps {
        let (steps, checked) = (e["steps"].as_u64().unwrap(), e["commanded_checked"].as_u64().unwrap());
        // Step 1, every 7th and the last.
        assert!(steps > 100 && checked >= steps / 7 && checked <= steps / 7 + 2, "{r:#}");
        assert!(e["mismatch"].is_null(), "{r:#}");
    }
}
