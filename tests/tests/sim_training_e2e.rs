//! The main job end to end: `kgrl run` starts a real learner and a real robot agent as separate
//! processes over a real Zenoh session on loopback, trains a few episodes, and writes the run's
//! CSV, summary and figures. A second run with the same seed must run the same episodes.
//!
//! Needs the workspace binaries (`kgrl`, `learner`, `robot-agent`) in the target folder, which
//! `cargo test --workspace` builds.

use kgrl_tests::bin;
use std::path::Path;
use std::process::Command;

fn kgrl_run(out: &Path, settings: &Path, seed: u64, episodes: u64) {
    // Every agent's settings as a file: a key that changes nothing the comparisons below see.
    let agent = out.with_extension("agent.toml");
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    std::fs::write(&agent, "status_every_s = 0.5\nbatch = 8\n").unwrap();
    let status = Command::new(bin("kgrl"))
        .args([
            "run",
            "--method",
            "eu-kgrl",
            "--seed",
            &seed.to_string(),
            "--episodes",
            &episodes.to_string(),
        ])
        .arg("--out")
        .arg(out)
        .arg("--learner-settings")
        .arg(settings)
        .arg("--agent-settings")
        .arg(&agent)
        .env("RUST_LOG", "info,zenoh=warn")
        .status()
        .unwrap();
    assert!(status.success(), "kgrl run exited with {status}");
}

/// `kgrl run` with `agent_settings` as `--agent-settings` must stop before starting anything,
/// naming `named`.
fn kgrl_run_refuses(agent_settings: &str, extra: &[&str], named: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("agent.toml");
    std::fs::write(&file, agent_settings).unwrap();
    let out = Command::new(bin("kgrl"))
        .args(["run", "--episodes", "1", "--no-recording", "--no-mcap", "--agent-settings"])
        .arg(&file)
        .args(extra)
        .arg("--out")
        .arg(tmp.path().join("run"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{agent_settings:?} {extra:?} was accepted");
    assert!(err.contains(named), "{agent_settings:?}: `{named}` not in: {err}");
    assert!(!tmp.path().join("run").join("eu-kgrl").exists(), "nothing ran");
}

#[test]
fn bad_agent_settings_stop_the_launcher_before_anything_runs() {
    kgrl_run_refuses("zeta_maxx = 0.5\n", &[], "unknown key `zeta_maxx`");
    kgrl_run_refuses("zeta_max = 2.0\n", &[], "ζ bound must be in (0, 1]");
    kgrl_run_refuses("seed = 3\n", &[], "`seed` is set by the launcher");
    kgrl_run_refuses("connect = [\"tcp/10.0.0.1:7447\"]\n", &[], "`connect` is set by the launcher");
    kgrl_run_refuses("lambda = 10.0\n", &[], "are for the insertion's primitive");
    kgrl_run_refuses("episodes = \"many\"\n", &[], "'many' for '--episodes");
    kgrl_run_refuses("", &["--adapter", "external"], "--adapter external");
    kgrl_run_refuses(
        "adapter = \"insertion\"\nestimates_from = \"x.csv\"\n",
        &[],
        "`estimates_from` is set by the study",
    );
}

fn csv(path: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines().skip(1).map(|l| l.split(',').map(str::to_string).collect()).collect()
}

fn is_png(path: &Path) -> bool {
    std::fs::read(path).is_ok_and(|b| b.len() > 1000 && b.starts_with(b"\x89PNG\r\n\x1a\n"))
}

#[test]
fn a_short_training_flows_through_the_real_processes() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_learner_settings(tmp.path());
    // Publications by update count only: the default `every_seconds` trigger adds versions
    // whenever the wall clock says so, and the repeated run below compares policy versions (a
    // loaded machine published one more in one of two otherwise identical runs).
    let mut text = std::fs::read_to_string(&settings).unwrap();
    text.push_str("[publish]\nevery_updates = 256\nevery_seconds = 0.0\n");
    std::fs::write(&settings, text).unwrap();
    let out = tmp.path().join("run");
    kgrl_run(&out, &settings, 3, 4);

    let run = out.join("eu-kgrl").join("seed-3");
    // The agent ran on the settings the launcher wrote: the file's keys and its own, per agent.
    let written = std::fs::read_to_string(run.join("agent-a0.toml")).unwrap();
    let table: toml::Table = toml::from_str(&written).unwrap();
    assert_eq!(table.get("status_every_s"), Some(&toml::Value::Float(0.5)), "{written}");
    assert_eq!(table.get("seed"), Some(&toml::Value::Integer(3)), "{written}");
    assert_eq!(table.get("episodes"), Some(&toml::Value::Integer(4)), "{written}");
    assert!(!table.contains_key("batch"), "a default is not written: {written}");
    let rows = csv(&run.join("episodes.csv"));
    assert_eq!(rows.len(), 4, "one row per episode: {rows:?}");
    let episodes: Vec<u64> = rows.iter().map(|r| r[0].parse().unwrap()).collect();
    assert_eq!(episodes, vec![0, 1, 2, 3]);
    // Weights were published and applied: the first episode acts before any (v0), later ones
    // with the learner's (lockstep: each episode starts with the weights trained on all before).
    let versions: Vec<u64> = rows.iter().map(|r| r[11].parse().unwrap()).collect();
    assert_eq!(versions[0], 0, "{versions:?}");
    assert!(
        versions.windows(2).all(|w| w[1] > w[0]),
        "policy version must increase per episode: {versions:?}"
    );
    // Transitions flowed: the learner trained on them (lockstep: 8 per 8 after learning_starts).
    let run_json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    let updates = run_json["learner_updates"].as_u64().expect("learner metrics were recorded");
    let steps: u64 = rows.iter().map(|r| r[7].parse::<u64>().unwrap()).sum();
    assert!(updates > 0 && updates <= steps, "updates {updates} for {steps} transitions");
    assert_eq!(run_json["t_s"].as_u64(), Some(284));
    assert_eq!(run_json["spec"]["agent"]["status_every_s"].as_f64(), Some(0.5), "{run_json}");
    // Provenance: the executables' sha256, the source tree's commit, the settings files' digests.
    let prov = &run_json["provenance"];
    for bin in ["kgrl", "learner", "robot-agent", "robot-agent-tools"] {
        let d = prov["binaries"][bin].as_str().unwrap_or_else(|| panic!("no digest of {bin}: {prov}"));
        assert!(d.len() == 64 && d.chars().all(|c| c.is_ascii_hexdigit()), "{bin}: {d}");
    }
    assert!(prov["commit"].as_str().is_some_and(|c| c.len() == 40), "{prov}");
    assert!(prov["dirty"].is_boolean(), "{prov}");
    assert!(prov["command"].as_str().is_some_and(|c| c.contains("--agent-settings")), "{prov}");
    let hashed: Vec<&String> = prov["settings"].as_object().unwrap().keys().collect();
    assert!(hashed.iter().any(|k| k.ends_with("agent-a0.toml")), "{hashed:?}");
    assert!(
        hashed.iter().any(|k| k.ends_with(".toml") && !k.ends_with("agent-a0.toml")),
        "the learner's: {hashed:?}"
    );
    // The learner saved its final checkpoint on SIGTERM.
    let ckpts: Vec<_> = std::fs::read_dir(run.join("checkpoints")).unwrap().flatten().collect();
    assert!(ckpts.iter().any(|e| e.file_name().to_string_lossy().ends_with(".kgrl")), "{ckpts:?}");
    // Trajectories (AgentState stream) and the null trajectory (PrimitiveSummary query).
    let traj = csv(&run.join("trajectories.csv"));
    let traj_steps = traj.iter().filter(|r| r[0] == "0").count() as u64;
    assert_eq!(traj_steps, rows[0][7].parse::<u64>().unwrap(), "every step of episode 0 was recorded");
    assert_eq!(csv(&run.join("null_trajectory.csv")).len(), 450);
    // Summary and figures.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["runs"][0]["run"].as_str(), Some("eu-kgrl/seed-3"), "{summary}");
    assert_eq!(summary["runs"][0]["provenance"]["binaries"], prov["binaries"]);
    assert_eq!(summary["mixed_builds"].as_bool(), Some(false));
    let m = &summary["methods"]["eu-kgrl"];
    assert_eq!(m["seeds"].as_u64(), Some(1));
    assert_eq!(m["episodes"].as_u64(), Some(4));
    assert_eq!(m["restricted_zone_entries"].as_u64(), Some(0), "EU-KGRL never enters the zone");
    assert!(m["final50_success_per_seed"][0].as_f64().is_some());
    assert!(is_png(&out.join("learning_curves.png")));
    assert!(is_png(&out.join("exploration-eu-kgrl.png")));
    // The main job records the run for the Rerun viewer (learner metrics included).
    let rrd = run.join("recording.rrd");
    let text = kgrl_tests::rrd_print(&rrd);
    for entity in ["/learner/updates_per_s", "/curves/a0/return", "/world/agents/a0/null_trajectory"] {
        assert!(text.contains(entity), "{entity} missing from the recording");
    }

    // Same seed, same goals (a fresh learner and agent) and, one agent in lockstep, the same
    // episodes: every gradient step samples only what sb3 had collected when it ran, so network
    // timing changes nothing (returns, lengths and policy versions are equal to the last bit;
    // versions because publications here follow the update count, not the clock).
    let again = tmp.path().join("again");
    kgrl_run(&again, &settings, 3, 2);
    let rows2 = csv(&again.join("eu-kgrl").join("seed-3").join("episodes.csv"));
    assert_eq!(rows2.len(), 2);
    for (a, b) in rows.iter().zip(&rows2) {
        assert_eq!((&a[9], &a[10]), (&b[9], &b[10]), "goal of episode {}", a[0]);
        assert_eq!(a, b, "episode {} of the same seed differs", a[0]);
    }
    assert!(rows2[1][11].parse::<u64>().unwrap() > 0, "the second episode ran on trained weights");
    let other = tmp.path().join("other");
    kgrl_run(&other, &settings, 4, 1);
    let rows3 = csv(&other.join("eu-kgrl").join("seed-4").join("episodes.csv"));
    assert_ne!((&rows[0][9], &rows[0][10]), (&rows3[0][9], &rows3[0][10]));
}
