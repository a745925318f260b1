//! `kgrl bench estop`: how long an operator's e-stop takes to stop a robot agent's control loop,
//! with and without a flood of large and malformed messages at the agent.
//!
//! One real `robot-agent run` (the 2-D scene at `--rate-hz`, no learner) listens on loopback.
//! The bench opens two sessions to it: the *operator*'s, which sends `Start` and `EStop`, and an
//! *attacker*'s, which in the flooded trials puts `--flood-messages` payloads of
//! `--flood-mib` MiB of garbage on the agent's weights key and as many malformed commands on its
//! command key, and sends the e-stop half-way through. Per trial the latency is what the agent
//! itself logs: the control loop's time when it saw the e-stop minus the command's header stamp
//! (one clock: one machine). Quiet and flooded trials alternate, so both see the same machine.
//! The target (issue 31) is p99 ≤ one control period.
//!
//! The figures go to `--out` (default `results/bench/estop.json`) with the machine, the command
//! line and the commit (`-dirty` when the working tree has uncommitted changes: run it from a
//! committed tree, whose binaries were built from it).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use kgrl_protocol::{decode, encode, Body, Command, CommandKind, CommandTarget, Envelope, Header, Phase};
use serde::Serialize;
use zenoh::Wait;

use crate::run::{spawn_agent, Binaries};
use kgrl_robot_agent::run_settings::{Adapter, RunSettings};
use kgrl_session::{free_loopback_port, ConnectArgs};

/// What to measure.
#[derive(Debug, Clone)]
pub struct EstopBenchSpec {
    /// Trials of each kind (quiet, flooded).
    pub trials: usize,
    /// The agent's control rate, Hz.
    pub rate_hz: f64,
    /// Payloads per flood, each put once on the weights key and once (cut to 3000 bytes, under
    /// the command limit) on the command key.
    pub flood_messages: usize,
    /// Size of each weights-key payload, MiB.
    pub flood_mib: usize,
    pub work_dir: PathBuf,
}

/// Latency statistics of one kind of trial, ms.
#[derive(Debug, Clone, Serialize)]
pub struct LatencyStats {
    pub trials: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Every trial's latency, in order.
    pub samples_ms: Vec<f64>,
}

/// The report written to `--out`.
#[derive(Debug, Clone, Serialize)]
pub struct EstopBenchReport {
    pub command: String,
    pub machine: String,
    pub commit: String,
    pub rate_hz: f64,
    pub control_period_ms: f64,
    pub flood_messages: usize,
    pub flood_mib: usize,
    pub quiet: LatencyStats,
    pub flooded: LatencyStats,
    /// Trials whose e-stop came between two episodes (no control loop running to stop).
    pub between_episodes: usize,
    /// `AgentStatus` at the end: what the agent refused (the flood) and its link's errors.
    pub rejected_messages: u64,
    pub link_errors: u64,
}

fn stats(samples: Vec<f64>) -> LatencyStats {
    if samples.is_empty() {
        return LatencyStats {
            trials: 0,
            p50_ms: f64::NAN,
            p99_ms: f64::NAN,
            max_ms: f64::NAN,
            samples_ms: samples,
        };
    }
    let mut s = samples.clone();
    s.sort_by(f64::total_cmp);
    let q = |p: f64| s[((p * (s.len() - 1) as f64).round() as usize).min(s.len() - 1)];
    LatencyStats { trials: s.len(), p50_ms: q(0.5), p99_ms: q(0.99), max_ms: q(1.0), samples_ms: samples }
}

/// The latencies (ms) the agent logged so far, in order (`… ended by the emergency stop after N
/// steps, X ms after it was sent`).
fn logged_latencies(log: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines()
        .filter(|l| l.contains("ended by the emergency stop"))
        .filter_map(|l| {
            let head = l.split(" ms after it was sent").next()?;
            head.rsplit(' ').next()?.parse().ok()
        })
        .collect()
}

/// Runs the bench and returns its report.
pub fn run_estop_bench(spec: &EstopBenchSpec, bins: &Binaries) -> anyhow::Result<EstopBenchReport> {
    anyhow::ensure!(spec.trials >= 1, "--trials must be at least 1");
    anyhow::ensure!(spec.rate_hz.is_finite() && spec.rate_hz > 0.0, "--rate-hz must be positive");
    std::fs::create_dir_all(&spec.work_dir)
        .with_context(|| format!("creating {}", spec.work_dir.display()))?;
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port()?);
    let prefix = "estopbench";
    let log = spec.work_dir.join("agent-a0.log");
    let mut settings = RunSettings {
        adapter: Adapter::Sim2d,
        agent_id: "a0".into(),
        episodes: 1_000_000_000,
        rate_hz: Some(spec.rate_hz),
        state_every: 0,
        status_every_s: 0.05,
        free_running: true,
        wait_for_start: true,
        ..Default::default()
    };
    settings.net.prefix = prefix.into();
    settings.net.listen = vec![endpoint.clone()];
    let mut agent = spawn_agent(&bins.agent, &settings, &spec.work_dir, "the e-stop bench")?;
    let open = || -> anyhow::Result<zenoh::Session> {
        let mut c = ConnectArgs::connecting(&endpoint);
        c.prefix = prefix.into();
        Ok(c.open_blocking()?)
    };
    let (operator, attacker) = (open()?, open()?);
    let keys = kgrl_protocol::KeySpace::new(prefix)?;
    let status: Arc<Mutex<Option<kgrl_protocol::AgentStatus>>> = Arc::default();
    let s = status.clone();
    let _sub = operator
        .declare_subscriber(keys.agent_status("a0")?)
        .callback(move |x| {
            if let Ok(Envelope { body: Body::AgentStatus(v), .. }) = decode(&x.payload().to_bytes()) {
                *s.lock().unwrap_or_else(|p| p.into_inner()) = Some(v);
            }
        })
        .wait()
        .map_err(anyhow::Error::msg)?;
    let phase = || status.lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|s| s.phase);
    // Polls every `every`. The latency itself is measured by the agent, not by this polling; the
    // agent's log is polled slowly, so that re-reading it does not take the CPU the e-stop needs.
    let wait_every =
        |what: &str, limit: Duration, every: Duration, f: &dyn Fn() -> bool| -> anyhow::Result<()> {
            let deadline = Instant::now() + limit;
            while !f() {
                if Instant::now() > deadline {
                    bail!("timed out waiting for {what} (agent log: {})", log.display());
                }
                std::thread::sleep(every);
            }
            Ok(())
        };
    let wait = |what: &str, limit: Duration, f: &dyn Fn() -> bool| {
        wait_every(what, limit, Duration::from_millis(5), f)
    };
    wait("the agent's status", Duration::from_secs(120), &|| phase().is_some())?;
    let command_key = keys.agent_command("a0")?;
    let mut seq = 0u64;
    let mut send = |kind: CommandKind| -> anyhow::Result<()> {
        seq += 1;
        let env = Envelope::new(
            Header::new("operator", seq),
            Body::Command(Command { target: CommandTarget::Agent("a0".into()), kind }),
        );
        operator
            .put(&command_key, encode(&env)?)
            .priority(zenoh::qos::Priority::RealTime)
            .express(true)
            .wait()
            .map_err(anyhow::Error::msg)
    };
    let (mut quiet, mut flooded, mut between_episodes) = (Vec::new(), Vec::new(), 0usize);
    let progress = indicatif::ProgressBar::new(2 * spec.trials as u64);
    for trial in 0..2 * spec.trials {
        let flood = trial % 2 == 1;
        send(CommandKind::Start)?;
        wait("the agent running", Duration::from_secs(30), &|| phase() == Some(Phase::Running))?;
        // Somewhere inside an episode, not at its start.
        std::thread::sleep(Duration::from_millis(150 + (trial as u64 * 37) % 200));
        let before = logged_latencies(&log).len();
        if flood {
            let (session, wkey, ckey) = (attacker.clone(), keys.learner_policy(), command_key.clone());
            let (n, mib) = (spec.flood_messages, spec.flood_mib);
            let (started_tx, started_rx) = std::sync::mpsc::channel();
            let flooder = std::thread::spawn(move || {
                let big = vec![0xa5u8; mib << 20];
                for i in 0..n {
                    if i == n / 2 {
                        let _ = started_tx.send(());
                    }
                    let _ = session.put(&wkey, big.clone()).wait();
                    let _ = session.put(&ckey, vec![(i % 251) as u8; 3000]).wait();
                }
            });
            let _ = started_rx.recv_timeout(Duration::from_secs(30));
            send(CommandKind::EStop)?;
            flooder.join().map_err(|_| anyhow::anyhow!("the flooding thread panicked"))?;
        } else {
            send(CommandKind::EStop)?;
        }
        wait("the agent e-stopped", Duration::from_secs(30), &|| phase() == Some(Phase::EStopped))?;
        // An e-stop between two episodes stops no control loop (nothing was being commanded): the
        // agent logs no latency for it, and the trial is counted apart.
        let logged = wait_every("the latency", Duration::from_secs(2), Duration::from_millis(100), &|| {
            logged_latencies(&log).len() > before
        });
        match (logged, flood) {
            (Ok(()), true) => flooded.push(logged_latencies(&log)[before]),
            (Ok(()), false) => quiet.push(logged_latencies(&log)[before]),
            (Err(_), _) => between_episodes += 1,
        }
        progress.inc(1);
    }
    progress.finish_and_clear();
    let last = status.lock().unwrap_or_else(|p| p.into_inner()).clone().context("no final status")?;
    send(CommandKind::Stop)?;
    agent.stop(Duration::from_secs(30))?;
    let commit = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    // A tree with uncommitted changes is not the commit it names.
    let dirty = std::process::Command::new("git")
        .args(["status", "--porcelain", "--untracked-files=no"])
        .output()
        .is_ok_and(|o| o.status.success() && !o.stdout.is_empty());
    let commit = if dirty { format!("{commit}-dirty") } else { commit };
    Ok(EstopBenchReport {
        command: std::env::args().collect::<Vec<_>>().join(" "),
        machine: kgrl_session::machine(),
        commit,
        rate_hz: spec.rate_hz,
        control_period_ms: 1e3 / spec.rate_hz,
        flood_messages: spec.flood_messages,
        flood_mib: spec.flood_mib,
        quiet: stats(quiet),
        flooded: stats(flooded),
        between_episodes,
        rejected_messages: last.rejected_messages,
        link_errors: last.link_errors,
    })
}

impl std::fmt::Display for EstopBenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "e-stop latency, sender to control loop ({}; control period {:.3} ms)",
            self.machine, self.control_period_ms
        )?;
        for (name, s) in [("quiet", &self.quiet), ("flooded", &self.flooded)] {
            writeln!(
                f,
                "  {name:8} {:3} trials  p50 {:.3} ms  p99 {:.3} ms  max {:.3} ms",
                s.trials, s.p50_ms, s.p99_ms, s.max_ms
            )?;
        }
        write!(
            f,
            "  flood: {} × {} MiB on the weights key + {} malformed commands a trial; agent refused {} messages, \
             link errors {}; {} e-stops came between episodes (not timed)",
            self.flood_messages,
            self.flood_mib,
            self.flood_messages,
            self.rejected_messages,
            self.link_errors,
            self.between_episodes
        )
    }
}
