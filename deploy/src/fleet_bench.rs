//! `kgrl bench fleet`: N robot agents (sim2d, separate processes) feeding one learner on this
//! machine, for N = 1, 2, 4, 8 by default.
//!
//! Per N: the real `learner` listens on loopback; N real `robot-agent run --free-running`
//! processes (no lockstep: each steps its simulation as fast as it can and streams everything)
//! connect to it, each logging what it hears to its own MCAP file (`--mcap`). After a warm-up the
//! bench reads the learner's `LearnerMetrics` at the start and end of a window:
//!
//! * `transitions_per_s` — transitions the learner *stored* (screened, deduplicated, acked) per
//!   second over the window;
//! * `updates_per_s` — its gradient steps per second (TQC at the thesis's settings, 256 × 256
//!   networks, on whatever device the learner picks);
//! * `weight_push_p50_ms` / `weight_push_p99_ms` — over every `PolicyWeights` message every agent
//!   received in the window: the agent's receive time (its recorder's Zenoh callback) minus the
//!   message's header stamp (set when the learner's training thread encoded it). One clock: the
//!   processes share the machine. The learner publishes every `--publish-every-s`.
//!
//! Each fleet size runs in up to three modes (`--modes`), each its own learner and agents:
//!
//! * `saturated` — the agents free-running, the learner training: everything flat out at once
//!   (on a small machine the agents' simulations, the learner's ingestion and its gradient steps
//!   share the same cores). These are the `points` of the report.
//! * `ingest` — the agents free-running, the learner never training (`learning_starts` out of
//!   reach): the capacity of the learner's ingestion path (Zenoh, screening, deduplication,
//!   storing, acks). No weights are published, so no push latency.
//! * `paced` — every agent at a fixed control rate (`--paced-rate-hz`, a real robot's loop), the
//!   learner training and publishing: the weight push as a deployed fleet sees it.
//!
//! Before each point the bench writes the machine's dirty pages to disk (`sync`): the agents'
//! MCAP logs of a flooding mode run to gigabytes, and their writeback would otherwise land in
//! the next point's window.
//!
//! The figures go to `--out` (default `results/bench/fleet.json`) with the machine and the
//! command line.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context};
use kgrl_protocol::{decode, decode_body, Body, Envelope, LearnerMetrics};
use serde::Serialize;
use zenoh::Wait;

use crate::run::{spawn_agent, Binaries, Proc};
use kgrl_log::recorder::part_path;
use kgrl_log_tools::LogFile;
use kgrl_robot_agent::run_settings::{Adapter, RunSettings};
use kgrl_session::{free_loopback_port, ConnectArgs};

/// What to measure.
#[derive(Debug, Clone)]
pub struct FleetBenchSpec {
    /// Fleet sizes, in order.
    pub agents: Vec<usize>,
    pub warmup: Duration,
    pub window: Duration,
    /// Seconds between two weight publications of the learner.
    pub publish_every_s: f64,
    /// Transitions per batch the agents send (`robot-agent run --batch`).
    pub batch: usize,
    /// libtorch threads of the learner.
    pub learner_threads: usize,
    /// The modes measured per fleet size, in order.
    pub modes: Vec<FleetMode>,
    /// Control rate of every agent in [`FleetMode::Paced`], Hz.
    pub paced_rate_hz: f64,
    /// Policy pushes through shared memory (the default; `--no-shared-memory` on every process
    /// otherwise).
    pub shared_memory: bool,
    /// Scratch folder: logs, MCAP files, checkpoints (kept for inspection).
    pub work_dir: PathBuf,
    pub command: String,
}

/// How the agents and the learner run in one measurement (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum FleetMode {
    Saturated,
    Ingest,
    Paced,
}

impl FleetMode {
    /// The name `--modes` and `fleet.json` use.
    pub fn name(self) -> &'static str {
        match self {
            FleetMode::Saturated => "saturated",
            FleetMode::Ingest => "ingest",
            FleetMode::Paced => "paced",
        }
    }
}

/// The figures of one fleet size in one mode.
#[derive(Debug, Clone, Serialize)]
pub struct FleetPoint {
    pub agents: usize,
    pub mode: FleetMode,
    /// The agents' fixed control rate (`paced`); `None`: as fast as they can.
    pub agent_rate_hz: Option<f64>,
    pub transitions_per_s: f64,
    /// Transitions the agents put in the window (from their own logs, resends included): with
    /// `transitions_per_s` it tells whether the learner or the agents set the pace.
    pub transitions_sent_per_s: f64,
    pub updates_per_s: f64,
    /// `None` where nothing was published (`ingest`).
    pub weight_push_p50_ms: Option<f64>,
    pub weight_push_p99_ms: Option<f64>,
    /// Weight messages received in the window, summed over the agents.
    pub weight_pushes: usize,
    /// Size of one encoded `PolicyWeights` message.
    pub weight_push_bytes: usize,
    pub window_s: f64,
    /// The learner's counters at the start and end of the window.
    pub transitions_stored: [u64; 2],
    pub updates: [u64; 2],
    /// From the learner's log at the end: transitions dropped after a gap (they are resent),
    /// and batches its queue had no room for.
    pub after_gap: u64,
    pub queue_full: u64,
    /// Samples the agents' own MCAP recorders had no queue room for (whole run, summed; from
    /// each finished log's `kgrl.recorder` metadata): `transitions_sent_per_s` undercounts by at
    /// most the transition batches among them. `None` where a log was not finished.
    pub agent_log_dropped: Option<u64>,
}

/// `results/bench/fleet.json`.
#[derive(Debug, Clone, Serialize)]
pub struct FleetReport {
    pub command: String,
    pub machine: String,
    pub learner_device: String,
    pub publish_every_s: f64,
    pub agent_batch: usize,
    /// Whether the processes were allowed shared memory (policy pushes as descriptors).
    pub shared_memory: bool,
    /// `saturated`, one per fleet size (the headline figures).
    pub points: Vec<FleetPoint>,
    /// `ingest`, one per fleet size.
    pub ingest_points: Vec<FleetPoint>,
    /// `paced`, one per fleet size.
    pub paced_points: Vec<FleetPoint>,
}

/// Runs every fleet size in `spec.agents` and returns the figures.
pub fn run_fleet_bench(spec: &FleetBenchSpec, bins: &Binaries) -> anyhow::Result<FleetReport> {
    ensure!(!spec.agents.is_empty(), "--agents: no fleet size given");
    ensure!(spec.agents.iter().all(|&n| n >= 1), "--agents: a fleet has at least one agent");
    ensure!(
        spec.publish_every_s.is_finite() && spec.publish_every_s > 0.0,
        "--publish-every-s must be a positive number of seconds, not {}",
        spec.publish_every_s
    );
    ensure!(!spec.window.is_zero(), "--window-s must be positive");
    ensure!(!spec.modes.is_empty(), "--modes: no mode given");
    ensure!(
        spec.paced_rate_hz.is_finite() && spec.paced_rate_hz > 0.0,
        "--paced-rate-hz must be a positive rate, not {}",
        spec.paced_rate_hz
    );
    let mut report = FleetReport {
        command: spec.command.clone(),
        machine: kgrl_session::machine(),
        learner_device: String::new(),
        publish_every_s: spec.publish_every_s,
        agent_batch: spec.batch,
        shared_memory: spec.shared_memory,
        points: vec![],
        ingest_points: vec![],
        paced_points: vec![],
    };
    for &n in &spec.agents {
        for &mode in &spec.modes {
            let dir = spec.work_dir.join(format!("agents-{n}-{}", mode.name()));
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            // The previous point's logs (gigabytes after a flooding mode) go to disk now, not
            // during this point's window, where the writeback would take the agents' cores.
            flush_to_disk();
            let (p, dev) = one_fleet(spec, bins, n, mode, &dir)?;
            let ms = |x: Option<f64>| x.map_or("-".into(), |v| format!("{v:.2}"));
            tracing::info!(
                agents = n,
                mode = mode.name(),
                transitions_per_s = format!("{:.0}", p.transitions_per_s),
                updates_per_s = format!("{:.1}", p.updates_per_s),
                p50_ms = ms(p.weight_push_p50_ms),
                p99_ms = ms(p.weight_push_p99_ms),
                "fleet measured"
            );
            report.learner_device = dev;
            match mode {
                FleetMode::Saturated => report.points.push(p),
                FleetMode::Ingest => report.ingest_points.push(p),
                FleetMode::Paced => report.paced_points.push(p),
            }
        }
    }
    Ok(report)
}

/// Writes every dirty page of the machine to disk and waits for it (`sync(2)`).
fn flush_to_disk() {
    #[cfg(unix)]
    // SAFETY: `sync` takes no arguments and cannot fail.
    unsafe {
        libc::sync()
    };
}

fn one_fleet(
    spec: &FleetBenchSpec,
    bins: &Binaries,
    n: usize,
    mode: FleetMode,
    dir: &Path,
) -> anyhow::Result<(FleetPoint, String)> {
    let settings = dir.join("learner.toml");
    // `ingest`: the learner never reaches its first gradient step.
    let learning_starts = if mode == FleetMode::Ingest { u64::MAX / 2 } else { 1000 };
    std::fs::write(
        &settings,
        format!(
            "metrics_every_seconds = 0.25\n\
             [tqc]\npreset = \"thesis-sim\"\nlearning_starts = {learning_starts}\n\
             [publish]\nevery_updates = 0\nevery_seconds = {}\n\
             [checkpoint]\ndir = {:?}\nevery_updates = 0\nkeep_last = 1\n",
            spec.publish_every_s,
            dir.join("ckpt").display().to_string()
        ),
    )?;
    let port = free_loopback_port()?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let prefix = format!("fleet{n}");
    let mut learner_net = ConnectArgs::listening(&endpoint);
    learner_net.prefix = prefix.clone();
    learner_net.no_shared_memory = !spec.shared_memory;
    let mut args = learner_net.to_args();
    args.extend(["--no-progress".into(), "--settings".into(), settings.display().to_string()]);
    args.extend(["--threads".into(), spec.learner_threads.to_string()]);
    let mut learner = Proc::spawn("learner", &bins.learner, &args, &dir.join("learner.log"))?;

    // The bench's own session: the learner's metrics.
    let mut own = ConnectArgs::connecting(&endpoint);
    own.prefix = prefix.clone();
    own.no_shared_memory = !spec.shared_memory;
    let keys = own.key_space()?;
    let session = own.open_blocking()?;
    let latest: Arc<Mutex<Option<(Instant, LearnerMetrics)>>> = Arc::default();
    let l = latest.clone();
    let _metrics = session
        .declare_subscriber(keys.learner_metrics())
        .callback(move |s| {
            if let Ok(Envelope { body: Body::LearnerMetrics(m), .. }) =
                decode_body(&s.payload().to_bytes(), "LearnerMetrics")
            {
                *l.lock().unwrap() = Some((Instant::now(), m));
            }
        })
        .wait()
        .map_err(anyhow::Error::msg)?;
    wait_for("the learner's first metrics", Duration::from_secs(120), &mut learner, || {
        latest.lock().unwrap().is_some()
    })?;

    let mut agents = Vec::new();
    for i in 0..n {
        let id = format!("a{i}");
        let mut net = ConnectArgs::connecting(&endpoint);
        net.prefix = prefix.clone();
        net.no_shared_memory = !spec.shared_memory;
        net.mcap = Some(dir.join(format!("{id}.mcap")));
        let agent = RunSettings {
            adapter: Adapter::Sim2d,
            method: kgrl_protocol::Method::EuKgrl,
            free_running: true,
            agent_id: id.clone(),
            seed: i as u64,
            episodes: 1_000_000,
            batch: spec.batch,
            state_every: 0,
            ack_grace_s: 0.0,
            rate_hz: (mode == FleetMode::Paced).then_some(spec.paced_rate_hz),
            net,
            ..Default::default()
        };
        agents.push(spawn_agent(&bins.agent, &agent, dir, "the fleet bench")?);
    }
    // Warm-up: every agent connected and training under way (`ingest`: transitions arriving).
    let t_start = Instant::now();
    wait_for("all agents' transitions to arrive", Duration::from_secs(120), &mut learner, || {
        latest.lock().unwrap().as_ref().is_some_and(|(_, m)| match mode {
            FleetMode::Ingest => m.transitions > 0,
            _ => m.updates > 0,
        })
    })?;
    std::thread::sleep(spec.warmup.saturating_sub(t_start.elapsed()));
    let (t0, m0) = latest.lock().unwrap().clone().context("metrics")?;
    let w0 = kgrl_protocol::now_ns();
    std::thread::sleep(spec.window);
    let (t1, m1) = latest.lock().unwrap().clone().context("metrics")?;
    let w1 = kgrl_protocol::now_ns();
    for a in agents.iter_mut() {
        if let Some(st) = a.exited()? {
            bail!("an agent stopped during the window ({st}); see {}", dir.display());
        }
    }
    for mut a in agents {
        a.stop(Duration::from_secs(20))?;
    }
    learner.stop(Duration::from_secs(60))?;

    let dt = (t1 - t0).as_secs_f64();
    ensure!(dt > 0.0, "no metrics during the window");
    let mut latencies = Vec::new();
    let (mut bytes, mut sent, mut dropped) = (0, 0, Some(0));
    for i in 0..n {
        let seen = agent_log(&dir.join(format!("a{i}.mcap")), w0, w1)?;
        latencies.extend(seen.weight_latencies_ms);
        bytes = bytes.max(seen.weight_bytes);
        sent += seen.transitions_sent;
        dropped = dropped.zip(seen.dropped).map(|(a, b)| a + b);
    }
    ensure!(
        mode == FleetMode::Ingest || !latencies.is_empty(),
        "no weights reached the agents during the window"
    );
    latencies.sort_by(f64::total_cmp);
    let log = std::fs::read_to_string(dir.join("learner.log")).unwrap_or_default();
    let (after_gap, queue_full) = last_loss_counters(&log);
    let device = Some(&log)
        .and_then(|t| t.lines().find(|l| l.contains("device=")).map(|l| l.to_string()))
        .and_then(|l| {
            l.split("device=").nth(1).map(|d| d.split_whitespace().next().unwrap_or("").to_string())
        })
        .unwrap_or_default();
    Ok((
        FleetPoint {
            agents: n,
            mode,
            agent_rate_hz: (mode == FleetMode::Paced).then_some(spec.paced_rate_hz),
            transitions_per_s: (m1.transitions - m0.transitions) as f64 / dt,
            transitions_sent_per_s: sent as f64 / ((w1 - w0) as f64 * 1e-9),
            updates_per_s: (m1.updates - m0.updates) as f64 / dt,
            weight_push_p50_ms: (!latencies.is_empty()).then(|| percentile(&latencies, 0.50)),
            weight_push_p99_ms: (!latencies.is_empty()).then(|| percentile(&latencies, 0.99)),
            weight_pushes: latencies.len(),
            weight_push_bytes: bytes,
            window_s: dt,
            transitions_stored: [m0.transitions, m1.transitions],
            updates: [m0.updates, m1.updates],
            after_gap,
            queue_full,
            agent_log_dropped: dropped,
        },
        device,
    ))
}

/// Polls `ready` until it holds; fails if `learner` exits first or after `limit`.
fn wait_for(
    what: &str,
    limit: Duration,
    learner: &mut Proc,
    mut ready: impl FnMut() -> bool,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + limit;
    while !ready() {
        if let Some(st) = learner.exited()? {
            bail!("the learner exited ({st}) while waiting for {what}");
        }
        ensure!(Instant::now() < deadline, "timed out after {limit:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// What one agent's MCAP log holds for the window.
struct AgentWindow {
    /// Delivery latency of each `PolicyWeights` received, ms.
    weight_latencies_ms: Vec<f64>,
    /// The largest encoded `PolicyWeights`.
    weight_bytes: usize,
    /// Transitions in the batches it put.
    transitions_sent: u64,
    /// The recorder's `dropped` count (`None`: the log was not finished).
    dropped: Option<u64>,
}

/// Reads an agent's MCAP log (finished, or the `.part` of a killed agent) for the messages
/// received between `from_ns` and `to_ns`.
fn agent_log(mcap: &Path, from_ns: u64, to_ns: u64) -> anyhow::Result<AgentWindow> {
    let file = LogFile::open(mcap)
        .or_else(|_| LogFile::open(&part_path(mcap)))
        .with_context(|| format!("reading the agent log {}", mcap.display()))?;
    let mut w =
        AgentWindow { weight_latencies_ms: Vec::new(), weight_bytes: 0, transitions_sent: 0, dropped: None };
    let mut kinds: BTreeMap<&'static str, usize> = BTreeMap::new();
    let end = file.scan(|m| {
        let Ok(env) = decode(m.data) else { return };
        *kinds.entry(env.body.kind()).or_default() += 1;
        if !(from_ns..=to_ns).contains(&m.log_time) {
            return;
        }
        match &env.body {
            Body::PolicyWeights(_) => {
                w.weight_latencies_ms.push(m.log_time.saturating_sub(env.header.stamp_ns) as f64 * 1e-6);
                w.weight_bytes = w.weight_bytes.max(m.data.len());
            }
            Body::TransitionBatch(b) => w.transitions_sent += b.transitions.len() as u64,
            _ => {}
        }
    });
    w.dropped = end
        .metadata
        .iter()
        .find(|m| m.name == kgrl_log::recorder::RECORDER_METADATA)
        .and_then(|m| m.metadata.get("dropped"))
        .and_then(|d| d.parse().ok());
    tracing::debug!(log = %mcap.display(), ?kinds, dropped = ?w.dropped, "agent log read");
    Ok(w)
}

/// The `gap N full M` counters of the learner's last progress line (0 if there is none).
fn last_loss_counters(log: &str) -> (u64, u64) {
    let Some(line) = log.lines().rev().find(|l| l.contains(" gap ") && l.contains(" full ")) else {
        return (0, 0);
    };
    let after = |word: &str| {
        line.split(word).nth(1).and_then(|r| r.split_whitespace().next()).and_then(|v| v.parse().ok())
    };
    (after(" gap ").unwrap_or(0), after(" full ").unwrap_or(0))
}

/// The `q` quantile of sorted `xs` (nearest rank).
fn percentile(xs: &[f64], q: f64) -> f64 {
    let rank = ((q * xs.len() as f64).ceil() as usize).clamp(1, xs.len());
    xs[rank - 1]
}

#[cfg(test)]
mod tests {
    use super::{last_loss_counters, percentile};

    #[test]
    fn loss_counters_come_from_the_last_progress_line() {
        let log =
            "x | rejected 0 dup 0 gap 7 full 0\ny | rejected 0 dup 5 gap 720 full 3917\nshutting down\n";
        assert_eq!(last_loss_counters(log), (720, 3917));
        assert_eq!(last_loss_counters("no progress here"), (0, 0));
    }

    #[test]
    fn nearest_rank_percentiles() {
        let xs: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&xs, 0.5), 50.0);
        assert_eq!(percentile(&xs, 0.99), 99.0);
        assert_eq!(percentile(&[3.0], 0.99), 3.0);
        assert_eq!(percentile(&[1.0, 2.0], 0.5), 1.0);
    }
}
