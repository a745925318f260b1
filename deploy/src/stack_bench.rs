//! `kgrl bench stack`: one (method, seed) training run done twice on this machine, in the same
//! invocation: by this system (`kgrl run`: a learner and a robot agent as separate processes over
//! Zenoh) and by a Python stack of the kind the thesis used (sb3-contrib TQC plus a NumPy
//! primitive step in one process, `deploy/benches/sb3_sim2d.py`), and the ratio of their wall
//! clocks.
//!
//! The Python peer gets the run as a case file from `robot-agent-tools sim2d case` (the same primitive,
//! start, seeded goals, scene and rules) and checks its primitive against the Rust outputs before
//! it trains. Both train with the thesis's simulation TQC settings and one gradient step per
//! transition (8 per 8), so both do about the same number of gradient steps; the report holds each
//! side's counts so that a reader can check.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context};
use kgrl_protocol::Method;
use serde::{Deserialize, Serialize};

use crate::run::{Binaries, RunJson};
use crate::study::{run_dir, run_study, StudySpec};
use kgrl_log::records::read_episodes;

/// What `kgrl bench stack` measures.
#[derive(Debug, Clone)]
pub struct StackBenchSpec {
    pub method: Method,
    pub seed: u64,
    pub episodes: u64,
    /// libtorch threads of the Rust learner (`kgrl run --learner-threads`).
    pub learner_threads: usize,
    /// PyTorch threads of the Python stack.
    pub python_threads: usize,
    /// The Python interpreter with torch (the project's `.venv/bin/python`).
    pub python: PathBuf,
    /// `deploy/benches/sb3_sim2d.py`.
    pub peer_script: PathBuf,
    /// Run folders and the case file.
    pub work_dir: PathBuf,
    /// Skip the Rust run (the Python side alone, e.g. to check the peer).
    pub python_only: bool,
    pub command: String,
}

/// One side's figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StackSide {
    /// End to end: processes started to training finished (Rust: the run's own `wall_clock_s`;
    /// Python: interpreter start-up after imports to `learn()` returned, imports included).
    pub wall_clock_s: f64,
    pub episodes: u64,
    pub transitions: u64,
    pub gradient_steps: Option<u64>,
    pub success_mean: f64,
    pub final50_success: f64,
    pub restricted_zone_entries: u64,
    pub threads: usize,
}

/// `results/bench/stack.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StackReport {
    pub command: String,
    pub machine: String,
    pub method: Method,
    pub seed: u64,
    pub episodes: u64,
    pub rust: Option<StackSide>,
    pub python: StackSide,
    /// The Python peer's raw report (versions, primitive check).
    pub python_report: serde_json::Value,
    /// `python.wall_clock_s / rust.wall_clock_s`.
    pub ratio: Option<f64>,
    /// The same ratio per gradient step (wall clock / gradient steps on each side): the two sides
    /// differ by about one episode of gradient steps, since this system's run ends when the last
    /// episode does, before the learner trains on it, and SB3 trains during it.
    pub ratio_per_gradient_step: Option<f64>,
}

/// Runs the comparison (Rust first, then Python, one after the other).
pub fn run_stack_bench(
    spec: &StackBenchSpec,
    bins: &Binaries,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<StackReport> {
    if !matches!(spec.method, Method::Kgrl | Method::EuKgrl) {
        bail!("--method {}: the Python peer exists for kgrl and eu-kgrl only", spec.method);
    }
    if !spec.peer_script.is_file() {
        bail!("the Python peer {} is missing (run from the repository root)", spec.peer_script.display());
    }
    std::fs::create_dir_all(&spec.work_dir)
        .with_context(|| format!("creating {}", spec.work_dir.display()))?;
    let case = spec.work_dir.join("case.json");
    let status = Command::new(&bins.agent_tools)
        .args(["sim2d", "case", "--method", &spec.method.to_string(), "--seed", &spec.seed.to_string()])
        .args(["--episodes", &spec.episodes.to_string(), "--out"])
        .arg(&case)
        .stdout(std::process::Stdio::null())
        .status()
        .with_context(|| format!("starting {}", bins.agent_tools.display()))?;
    if !status.success() {
        bail!("robot-agent-tools sim2d case exited with {status}");
    }

    let rust = if spec.python_only { None } else { Some(rust_side(spec, bins, stop)?) };
    tracing::info!("Python stack: {} {}", spec.python.display(), spec.peer_script.display());
    let python_report = python_side(spec, &case)?;
    let python = StackSide {
        wall_clock_s: number(&python_report, "wall_clock_s")?,
        episodes: number(&python_report, "episodes")? as u64,
        transitions: number(&python_report, "transitions")? as u64,
        gradient_steps: python_report["gradient_steps"].as_u64(),
        success_mean: number(&python_report, "success_mean")?,
        final50_success: number(&python_report, "final50_success")?,
        restricted_zone_entries: number(&python_report, "restricted_zone_entries")? as u64,
        threads: spec.python_threads,
    };
    if python.episodes != spec.episodes {
        bail!("the Python stack ran {} episodes, not {}", python.episodes, spec.episodes);
    }
    let ratio = rust.as_ref().map(|r| python.wall_clock_s / r.wall_clock_s);
    let per_step = |s: &StackSide| s.gradient_steps.filter(|&g| g > 0).map(|g| s.wall_clock_s / g as f64);
    let ratio_per_gradient_step = rust.as_ref().and_then(|r| Some(per_step(&python)? / per_step(r)?));
    Ok(StackReport {
        command: spec.command.clone(),
        machine: kgrl_session::machine(),
        method: spec.method,
        seed: spec.seed,
        episodes: spec.episodes,
        rust,
        python,
        python_report,
        ratio,
        ratio_per_gradient_step,
    })
}

fn number(v: &serde_json::Value, key: &str) -> anyhow::Result<f64> {
    v[key].as_f64().with_context(|| format!("the Python stack's report has no number `{key}`: {v}"))
}

fn rust_side(spec: &StackBenchSpec, bins: &Binaries, stop: Arc<AtomicBool>) -> anyhow::Result<StackSide> {
    let out = spec.work_dir.join("rust");
    let study = StudySpec {
        methods: vec![spec.method],
        seeds: vec![spec.seed],
        episodes: spec.episodes,
        agents: 1,
        jobs: 1,
        out: out.clone(),
        learner_settings: None,
        learner_threads: spec.learner_threads,
        command: spec.command.clone(),
        rerun_recording: false,
        mcap_log: false,
        agent: kgrl_robot_agent::run_settings::RunSettings::default(),
        resume: false,
        allow_mixed_builds: false,
    };
    run_study(&study, bins, stop)?;
    let dir = run_dir(&out, spec.method, spec.seed);
    let run = RunJson::read(&dir).with_context(|| format!("no readable run.json in {}", dir.display()))?;
    if run.interrupted {
        bail!("the Rust run was interrupted");
    }
    let rows = read_episodes(&dir.join("episodes.csv"))?;
    side_from_rows(&run, &rows, spec.learner_threads)
}

fn side_from_rows(
    run: &RunJson,
    rows: &[kgrl_log::records::EpisodeRow],
    threads: usize,
) -> anyhow::Result<StackSide> {
    if rows.is_empty() {
        bail!("the Rust run recorded no episode");
    }
    let succ: Vec<f64> = rows.iter().map(|r| f64::from(u8::from(r.success))).collect();
    let tail = &succ[succ.len().saturating_sub(50)..];
    Ok(StackSide {
        wall_clock_s: run.wall_clock_s,
        episodes: rows.len() as u64,
        transitions: rows.iter().map(|r| u64::from(r.length)).sum(),
        gradient_steps: run.learner_updates,
        success_mean: succ.iter().sum::<f64>() / succ.len() as f64,
        final50_success: tail.iter().sum::<f64>() / tail.len() as f64,
        restricted_zone_entries: rows.iter().map(|r| u64::from(r.restricted_zone_entries)).sum(),
        threads,
    })
}

fn python_side(spec: &StackBenchSpec, case: &Path) -> anyhow::Result<serde_json::Value> {
    let out = Command::new(&spec.python)
        .arg(&spec.peer_script)
        .arg("--case")
        .arg(case)
        .arg("--out")
        .arg(spec.work_dir.join("python"))
        .args(["--threads", &spec.python_threads.to_string()])
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| format!("starting {}", spec.python.display()))?;
    if !out.status.success() {
        bail!("the Python stack exited with {}", out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let last = text.lines().rev().find(|l| l.trim_start().starts_with('{')).unwrap_or("");
    serde_json::from_str(last).with_context(|| format!("the Python stack printed no JSON report: {text}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_without_a_peer_are_refused_before_anything_runs() {
        let spec = StackBenchSpec {
            method: Method::Residual,
            seed: 0,
            episodes: 1,
            learner_threads: 1,
            python_threads: 1,
            python: "python3".into(),
            peer_script: "deploy/benches/sb3_sim2d.py".into(),
            work_dir: std::env::temp_dir().join("kgrl-stack-refused"),
            python_only: false,
            command: String::new(),
        };
        let bins = Binaries {
            learner: "x".into(),
            agent: "y".into(),
            agent_tools: "z".into(),
            viz: None,
            vision: None,
            sim_arm: None,
        };
        let e = run_stack_bench(&spec, &bins, Arc::new(AtomicBool::new(false))).unwrap_err().to_string();
        assert!(e.contains("residual") && e.contains("kgrl and eu-kgrl"), "{e}");
        assert!(!spec.work_dir.exists(), "nothing was created");
    }
}
