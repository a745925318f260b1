//! The launcher's links really drop, and it gets back what it missed: `kgrl run` (a real learner
//! and a real robot agent over Zenoh on loopback) is frozen with SIGSTOP for longer than Zenoh's
//! lease (10 s), so the agent and the learner close their links to it while training goes on
//! (lockstep runs between the learner and the agent, not through the launcher). Every episode
//! summary the agent puts meanwhile is lost to the launcher. Once it runs again the links come
//! back, it sees the hole (a later episode, or the agent's status counting more episodes than it
//! recorded), asks the agent (`<prefix>/agent/<id>/episodes?from=N`) and records the answers:
//! `episodes.csv` holds every episode once, in order, and `run.json` counts the recovered ones.
//!
//! This is the failure session 11 saw when a benchmark starved the study's launcher of CPU.
//! Needs the workspace binaries (`cargo build --release --workspace --bins --tests`).

use kgrl_tests::{bin, small_learner_settings, wait_until, Proc};
use std::fs::File;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const EPISODES: u64 = 100;

/// The episode ids in `episodes.csv`, in file order (none while it is missing).
fn episode_ids(csv: &Path) -> Vec<u64> {
    let Ok(text) = std::fs::read_to_string(csv) else { return vec![] };
    text.lines().skip(1).filter_map(|l| l.split(',').next()?.parse().ok()).collect()
}

/// Episodes the agent has finished, from its log's progress lines (`a0: episode N/M …`, every
/// 10th episode); 0 before the first.
fn agent_episodes(log: &Path) -> u64 {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines()
        .filter_map(|l| l.split("a0: episode ").nth(1)?.split('/').next()?.parse().ok())
        .max()
        .unwrap_or(0)
}

/// A process stopped with SIGSTOP, continued (SIGCONT) when dropped, also when the test fails.
struct Frozen(u32);

impl Frozen {
    fn new(pid: u32) -> Self {
        let st = Command::new("kill").args(["-STOP", &pid.to_string()]).status().unwrap();
        assert!(st.success(), "kill -STOP {pid}");
        Frozen(pid)
    }
}

impl Drop for Frozen {
    fn drop(&mut self) {
        let _ = Command::new("kill").args(["-CONT", &self.0.to_string()]).status();
    }
}

#[test]
fn a_launcher_cut_off_from_its_agent_gets_the_missed_episode_summaries_back() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = small_learner_settings(tmp.path());
    let out = tmp.path().join("run");
    let log_path = tmp.path().join("kgrl.log");
    let log = File::create(&log_path).unwrap();
    let mut kgrl = Proc::spawn(
        Command::new(bin("kgrl"))
            .args(["run", "--method", "eu-kgrl", "--seed", "5", "--episodes", &EPISODES.to_string()])
            .args(["--no-recording", "--no-mcap"])
            .arg("--out")
            .arg(&out)
            .arg("--learner-settings")
            .arg(&settings)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(log.try_clone().unwrap())
            .stderr(log),
    );
    let run = out.join("eu-kgrl").join("seed-5");
    let csv = run.join("episodes.csv");
    let agent_log = run.join("agent-a0.log");
    wait_until("the launcher to record 2 episodes", Duration::from_secs(180), || {
        episode_ids(&csv).len() >= 2
    });

    let (recorded_at_freeze, done_at_wake) = {
        let _frozen = Frozen::new(kgrl.0.id());
        let recorded = episode_ids(&csv).len() as u64;
        // The fault: frozen past the 10 s lease, so the others close their links to it, and
        // until the agent reports episodes the launcher did not hear about.
        std::thread::sleep(Duration::from_secs(12));
        wait_until("the agent to train on while the launcher is frozen", Duration::from_secs(120), || {
            agent_episodes(&agent_log) >= recorded + 3
        });
        (recorded, agent_episodes(&agent_log))
    };
    assert!(
        done_at_wake < EPISODES,
        "the agent finished all {EPISODES} episodes while the launcher was frozen; nothing left to recover from"
    );

    let status = kgrl.wait_exit(Duration::from_secs(600));
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(status.success(), "kgrl run exited with {status}:\n{log}");
    let ids = episode_ids(&csv);
    assert_eq!(ids, (0..EPISODES).collect::<Vec<_>>(), "every episode once, in order:\n{log}");
    let run_json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(run_json["episodes_recorded"].as_u64(), Some(EPISODES));
    let recovered = run_json["episodes_recovered"].as_u64().expect("run.json counts recovered summaries");
    // The summaries put while the launcher was frozen were lost to it and came back by query.
    // Summaries put after the links closed (the lease ran out some seconds into the freeze, and
    // they came back only after it) were lost to the launcher and came back by query.
    eprintln!(
        "{recorded_at_freeze} episodes recorded when the launcher froze, the agent at {done_at_wake} when it woke, {recovered} recovered"
    );
    assert!(recovered > 0, "no summary was lost, so no link dropped:\n{log}");
    assert!(recovered < EPISODES - recorded_at_freeze, "recovered {recovered}:\n{log}");
    assert!(log.contains("lost episode summaries recovered from the agent"), "{log}");
}
