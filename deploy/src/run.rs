//! One training run on this machine: a learner and one or more `sim2d` agents as separate OS
//! processes, peer-to-peer over Zenoh on loopback (explicit endpoints, no scouting), and the
//! launcher's own Zenoh session recording what they publish.
//!
//! Topology (every process is a Zenoh peer; gossip and multicast scouting are off, so links are
//! exactly these):
//!
//! ```text
//! launcher  listens tcp/127.0.0.1:P0          (records episodes, states, primitive, metrics)
//! learner   listens tcp/127.0.0.1:P1, connects P0
//! agent a_i connects P0 and P1
//! viz       listens tcp/127.0.0.1:P2 (with a Rerun recording); learner and agents also connect P2
//! ```
//!
//! The run directory gets `episodes.csv`, `trajectories.csv`, `null_trajectory.csv`, `run.json`,
//! for 6-D runs (the insertion) `states.csv` (the kept episodes' pose, commanded pose, wrench and
//! ζ per step, [`kgrl_log::records::StateTrajectories`]), the learner's checkpoints (`checkpoints/`), one log file per process and, with
//! [`RunSpec::mcap_log`], `run.mcap`: every message under the run's prefix as the launcher
//! received it ([`kgrl_log::recorder`]). Stopping (Ctrl-C, or the caller's stop flag): the agents get
//! SIGTERM, then the learner, which saves its final checkpoint; nothing already recorded is lost.
//!
//! Episode summaries are put once. When the launcher sees a hole in an agent's episode ids (a
//! later episode arrives, or the agent's status counts more episodes than arrived), it asks the
//! agent for the missing ones (`<prefix>/agent/<id>/episodes?from=N`, answered from the agent's
//! last 4096) and records them as they come back; `episodes.csv` is then rewritten in episode
//! order at the end. A link that was down while an agent's very last episodes went out can still
//! leave a hole (the agent is gone by then); `run.json`'s `episodes_recorded` says so, and
//! `--resume` repeats such a run.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use indicatif::ProgressBar;
use kgrl_protocol::{decode, decode_body, Body, Envelope, EpisodeSummary, Method};
use serde::{Deserialize, Serialize};
use zenoh::Wait;

use crate::provenance::{Build, Provenance};
use kgrl_log::recorder::{McapRecorder, RecorderOptions};
use kgrl_log::records::{write_points, EpisodeCsv, EpisodeRow, StateTrajectories, Trajectories};
use kgrl_robot_agent::run_settings::{Adapter, RunSettings};
use kgrl_session::{free_loopback_port, ConnectArgs};

/// The run's MCAP log, in its folder.
pub const MCAP_FILE: &str = "run.mcap";

/// Where the `learner` and `robot-agent` executables are.
#[derive(Debug, Clone)]
pub struct Binaries {
    pub learner: PathBuf,
    pub agent: PathBuf,
    /// The agent's offline tools (`robot-agent-tools`: scene geometry, peer cases).
    pub agent_tools: PathBuf,
    /// The Rerun recorder (`viz`), when it was built.
    pub viz: Option<PathBuf>,
    /// The vision host (`vision`), when it was built.
    pub vision: Option<PathBuf>,
    /// The MuJoCo arm's controller (`sim-arm`), when it was built.
    pub sim_arm: Option<PathBuf>,
}

impl Binaries {
    /// `dir/learner`, `dir/robot-agent` and `dir/robot-agent-tools`; `dir` defaults to the folder of the running `kgrl`
    /// (cargo puts all workspace binaries there).
    pub fn locate(dir: Option<&Path>) -> anyhow::Result<Self> {
        let dir = match dir {
            Some(d) => d.to_path_buf(),
            None => std::env::current_exe()
                .context("locating the kgrl executable")?
                .parent()
                .context("the kgrl executable has no folder")?
                .to_path_buf(),
        };
        let viz = Some(dir.join("viz")).filter(|p| p.is_file());
        let vision = Some(dir.join("vision")).filter(|p| p.is_file());
        let sim_arm = Some(dir.join("sim-arm")).filter(|p| p.is_file());
        let b = Binaries {
            learner: dir.join("learner"),
            agent: dir.join("robot-agent"),
            agent_tools: dir.join("robot-agent-tools"),
            viz,
            vision,
            sim_arm,
        };
        for p in [&b.learner, &b.agent, &b.agent_tools] {
            if !p.is_file() {
                bail!(
                    "{} not found; build the workspace binaries (`cargo build --release --workspace --bins`) \
                     or pass --bin-dir",
                    p.display()
                );
            }
        }
        Ok(b)
    }
}

/// What one run trains.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunSpec {
    pub method: Method,
    /// Seeds the goals (agent `i` uses `seed + i`) and the learner (`seed`).
    pub seed: u64,
    pub episodes: u64,
    pub agents: u32,
    pub out_dir: PathBuf,
    /// Zenoh key prefix of this run (runs side by side use different prefixes).
    pub prefix: String,
    /// The learner's settings file (`learner --settings`); `None`: thesis 2-D defaults.
    pub learner_settings: Option<PathBuf>,
    /// libtorch threads of the learner.
    pub learner_threads: usize,
    /// Episodes kept for the exploration plots: the first and last `trajectory_episodes`.
    pub trajectory_episodes: u64,
    /// Longest wait for the learner to come up (libtorch start-up).
    pub learner_start_timeout: Duration,
    /// Record the run for the Rerun viewer (`viz --save <out_dir>/recording.rrd`) with this scene
    /// file: `robot-agent-tools sim2d geometry`'s (`viz --sim2d-scene`) or, with the insertion
    /// adapters, `robot-agent-tools insertion geometry`'s or on the MuJoCo arm `sim-arm geometry`'s
    /// (`viz --insertion-scene`; with a controller also `--arm-view`, the arm's links).
    #[serde(default)]
    pub rerun_scene: Option<PathBuf>,
    /// Log every message under the run's prefix to `<out_dir>/run.mcap` (the launcher's own
    /// session records it; see [`kgrl_log::recorder`]).
    #[serde(default)]
    pub mcap_log: bool,
    /// The agents' settings (`robot-agent run --settings`), the same for every agent: the adapter,
    /// the demonstrations, the primitive's and the task's settings. The launcher sets the keys
    /// of [`LAUNCHER_KEYS`] per agent and writes `<out_dir>/agent-<id>.toml`. In `run.json`: the
    /// keys that differ from the agent's defaults.
    #[serde(with = "settings_table")]
    pub agent: RunSettings,
    /// Run a vision host with this `vision.toml` (`vision --settings`, its synthetic cameras
    /// seeded with the run's seed); the agents connect to it.
    #[serde(default)]
    pub vision_config: Option<PathBuf>,
    /// Run the robot's controller in its own process (the MuJoCo arm, `sim-arm run`); the
    /// agents' adapter is then `external-insertion` with its robot id and time scale.
    #[serde(default)]
    pub controller: Option<SimArmController>,
}

/// The MuJoCo Panda's controller a run starts (`sim-arm run`), as a real robot's controller
/// would be running beside the agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimArmController {
    /// Its robot id (`robot-agent run --robot-id`).
    pub robot_id: String,
    /// Simulated seconds per wall second (`sim-arm run --time-scale`, `robot-agent run
    /// --time-scale`).
    pub time_scale: f64,
}

impl SimArmController {
    /// The controller's scheduling priority: above the learners and agents, as a real arm's
    /// controller runs with real-time priority, so that its clock keeps the pace it was given
    /// (`time_scale`) while learners fill the cores.
    pub const NICE: i32 = -10;
    /// Where in the run's folder `sim-arm` writes what its clock did (`sim-arm run --stats-out`).
    pub const STATS_FILE: &'static str = "sim-arm.json";

    /// Ticks between two link-pose messages when the run is recorded (about 30 Hz of simulated
    /// time, `sim-arm run --links-every`).
    pub const LINKS_EVERY: u64 = 33;

    /// `sim-arm run`'s arguments before the connection flags: paced at `time_scale`, a state
    /// report about every wall millisecond (every `ceil(time_scale)` ticks), and the links' poses
    /// for the Rerun recorder when `recorded` (otherwise none: nobody would draw them).
    pub fn args(&self, recorded: bool) -> Vec<String> {
        let every = self.time_scale.ceil().max(1.0) as u64;
        let links = if recorded { Self::LINKS_EVERY } else { 0 };
        [
            "run",
            "--robot-id",
            &self.robot_id,
            "--time-scale",
            &self.time_scale.to_string(),
            "--publish-every",
            &every.to_string(),
            "--links-every",
            &links.to_string(),
        ]
        .map(String::from)
        .to_vec()
    }
}

/// The keys of an agent's settings the launcher sets itself, per agent: a run's base settings
/// ([`RunSpec::agent`]) may not give them.
pub const LAUNCHER_KEYS: [&str; 6] = ["method", "episodes", "seed", "agent_id", "connect", "prefix"];

/// Refuses base agent settings that give a key of [`LAUNCHER_KEYS`] (the launcher's own flag
/// sets it), naming the key; `origin` names where they came from.
pub fn check_base_agent_settings(agent: &RunSettings, origin: &str) -> anyhow::Result<()> {
    let table = agent.to_table()?;
    if let Some(k) = LAUNCHER_KEYS.iter().find(|k| table.contains_key(**k)) {
        bail!("{origin}: `{k}` is set by the launcher for each agent (use kgrl's own flags: --method, --seeds, --episodes, --agents)");
    }
    agent.check().with_context(|| origin.to_string())?;
    Ok(())
}

/// Starts `robot-agent run --settings <dir>/agent-<id>.toml` with `agent` written there (`why`:
/// who starts it, in the file's header), its output in `<dir>/agent-<id>.log`.
pub(crate) fn spawn_agent(bin: &Path, agent: &RunSettings, dir: &Path, why: &str) -> anyhow::Result<Proc> {
    let id = &agent.agent_id;
    let file = dir.join(format!("agent-{id}.toml"));
    let header = format!("Written by the launcher ({why}): robot-agent run --settings {}", file.display());
    agent.write_file(&file, &header).with_context(|| format!("agent {id}"))?;
    let args = ["run".to_string(), "--settings".into(), file.display().to_string()];
    Proc::spawn(id, bin, &args, &dir.join(format!("agent-{id}.log")))
}

/// [`RunSpec::agent`] in `run.json`: the settings table ([`RunSettings::to_table`]), read back
/// through the agent's own parser.
mod settings_table {
    use kgrl_robot_agent::run_settings::RunSettings;
    use serde::{Deserialize, Serialize};

    pub fn serialize<S: serde::Serializer>(agent: &RunSettings, s: S) -> Result<S::Ok, S::Error> {
        agent.to_table().map_err(serde::ser::Error::custom)?.serialize(s)
    }

    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<RunSettings, D::Error> {
        let table = toml::Table::deserialize(d)?;
        RunSettings::from_table(&table, "run.json's agent settings").map_err(serde::de::Error::custom)
    }
}

/// A `run.json` spec written before the typed settings (`adapter`, `demos` and `agent_args`,
/// argv text) with those turned into `agent`, the settings they gave; other specs unchanged.
fn upgrade_spec(spec: &mut serde_json::Value) -> anyhow::Result<()> {
    let Some(obj) = spec.as_object_mut() else { return Ok(()) };
    if obj.contains_key("agent") {
        return Ok(());
    }
    let text = |v: Option<serde_json::Value>| -> Vec<String> {
        match v {
            Some(serde_json::Value::Array(a)) => {
                a.iter().filter_map(|x| x.as_str().map(str::to_owned)).collect()
            }
            Some(serde_json::Value::String(s)) => vec![s],
            _ => vec![],
        }
    };
    let mut argv = vec!["--adapter".to_owned()];
    argv.push(text(obj.remove("adapter")).into_iter().next().unwrap_or_else(|| "sim2d".into()));
    let demos = text(obj.remove("demos"));
    if !demos.is_empty() {
        argv.push("--demos".into());
        argv.extend(demos);
    }
    argv.extend(text(obj.remove("agent_args")));
    let agent = RunSettings::from_args(&argv)?;
    obj.insert("agent".into(), serde_json::to_value(agent.to_table()?)?);
    Ok(())
}

/// What a run produced.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunResult {
    pub spec: RunSpec,
    pub rows: Vec<EpisodeRow>,
    pub wall_clock_s: f64,
    /// The run was stopped before every agent finished.
    pub interrupted: bool,
    pub learner_updates: Option<u64>,
    pub t_s: Option<u32>,
    /// Episode summaries the launcher missed and got back from the agents by query.
    pub episodes_recovered: u64,
    /// The build, command, settings and machine of the run ([`crate::provenance`]).
    pub provenance: Option<Provenance>,
}

#[derive(Default)]
struct Recorded {
    rows: Vec<EpisodeRow>,
    csv_error: Option<String>,
    trajectories: Trajectories,
    /// The same kept episodes' 6-D steps (the insertion), for `states.csv`.
    states: StateTrajectories,
    learner_updates: Option<u64>,
    bad_messages: u64,
    /// (agent, episode) of every summary recorded.
    seen: std::collections::BTreeSet<(String, u64)>,
    /// Summaries recovered by query (they arrived out of order).
    recovered: u64,
    /// Each agent's `episodes_done` in its previous status.
    status_done: std::collections::BTreeMap<String, u64>,
}

impl Recorded {
    /// The smallest episode id of `agent` not recorded yet.
    fn first_missing(&self, agent: &str) -> u64 {
        let mut n = 0;
        for (_, id) in self.seen.range((agent.to_string(), 0)..=(agent.to_string(), u64::MAX)) {
            if *id != n {
                break;
            }
            n += 1;
        }
        n
    }

    /// Episodes of `agent` recorded.
    fn count(&self, agent: &str) -> u64 {
        self.seen.range((agent.to_string(), 0)..=(agent.to_string(), u64::MAX)).count() as u64
    }

    /// Records summary `e` (a re-published, corrected one too, unless `recovered`: a recovery
    /// reply for an episode already here is dropped). Returns the first missing episode of its
    /// agent when this one reveals a hole.
    fn take(&mut self, e: &EpisodeSummary, csv: &Mutex<EpisodeCsv>, recovered: bool) -> Option<u64> {
        let key = (e.agent_id.clone(), e.episode_id);
        let new = self.seen.insert(key);
        if recovered && !new {
            return None;
        }
        self.recovered += recovered as u64;
        let row = EpisodeRow::from_summary(e);
        if let Err(err) = csv.lock().unwrap().append(&row) {
            self.csv_error.get_or_insert(format!("{err:#}"));
        }
        self.rows.push(row);
        let missing = self.first_missing(&e.agent_id);
        (missing < e.episode_id).then_some(missing)
    }
}

/// Asks the agents for the episode summaries the launcher missed (see the module docs): one
/// request `(agent, first missing episode)` at a time, replies recorded into `recorded`. Ends once
/// `stop` is set and no request waits (or every sender of `requests` is gone).
fn recover_summaries(
    session: zenoh::Session,
    keys: kgrl_protocol::KeySpace,
    requests: std::sync::mpsc::Receiver<(String, u64)>,
    recorded: Arc<Mutex<Recorded>>,
    csv: Arc<Mutex<EpisodeCsv>>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    use std::sync::mpsc::RecvTimeoutError;
    std::thread::Builder::new().name("summary-recovery".into()).spawn(move || {
        let mut asked: std::collections::BTreeMap<String, (u64, Instant)> = Default::default();
        loop {
            let (agent, from) = match requests.recv_timeout(Duration::from_millis(100)) {
                Ok(request) => request,
                Err(RecvTimeoutError::Timeout) if !stop.load(Ordering::Relaxed) => continue,
                Err(_) => break,
            };
            // One query per hole: the same request again within 2 s is the same hole.
            if asked.get(&agent).is_some_and(|(f, t)| *f == from && t.elapsed() < Duration::from_secs(2)) {
                continue;
            }
            asked.insert(agent.clone(), (from, Instant::now()));
            let Ok(key) = keys.agent_episodes(&agent) else { continue };
            tracing::info!(agent, from, "episode summaries missing; asking the agent for them");
            // Every reply comes on the agent's one key: no consolidation (it would keep only the
            // newest).
            let Ok(replies) = session
                .get(format!("{key}?from={from}"))
                .consolidation(zenoh::query::ConsolidationMode::None)
                .timeout(Duration::from_secs(2))
                .wait()
            else {
                continue;
            };
            let mut got = 0;
            while let Ok(reply) = replies.recv() {
                let Ok(sample) = reply.result() else { continue };
                if let Ok(Envelope { body: Body::EpisodeSummary(e), .. }) =
                    decode_body(&sample.payload().to_bytes(), "EpisodeSummary")
                {
                    if e.agent_id == agent {
                        let mut r = recorded.lock().unwrap();
                        let before = r.recovered;
                        let _ = r.take(&e, &csv, true);
                        got += r.recovered - before;
                    }
                }
            }
            if got > 0 {
                tracing::warn!(
                    agent,
                    from,
                    recovered = got,
                    "lost episode summaries recovered from the agent"
                );
            }
        }
    })
}

/// A child process in its own process group (Ctrl-C in the terminal reaches only the launcher,
/// which then stops the children in order).
pub(crate) struct Proc {
    name: String,
    child: Child,
}

impl Proc {
    pub(crate) fn spawn(name: &str, program: &Path, args: &[String], log: &Path) -> anyhow::Result<Self> {
        Self::spawn_niced(name, program, args, log, None)
    }

    /// [`Proc::spawn`] at the scheduling priority `nice` (−20 … 19; lower runs first), set in the
    /// child before it starts, so every thread it makes has it. A priority the launcher may not
    /// give (an unprivileged user asking for a negative one) is warned about and the child runs
    /// at the default.
    pub(crate) fn spawn_niced(
        name: &str,
        program: &Path,
        args: &[String],
        log: &Path,
        nice: Option<i32>,
    ) -> anyhow::Result<Self> {
        use std::os::unix::process::CommandExt;
        let file = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
        let mut command = Command::new(program);
        if let Some(n) = nice {
            // SAFETY: setpriority(2) is async-signal-safe; nothing else runs between fork and exec.
            unsafe {
                command.pre_exec(move || {
                    // Not permitted: the child runs at the default priority (warned below).
                    let _ = libc::setpriority(libc::PRIO_PROCESS, 0, n);
                    Ok(())
                });
            }
        }
        let child = command
            .args(args)
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file)
            .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()))
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {}", program.display()))?;
        tracing::debug!(name, pid = child.id(), "started");
        if let Some(n) = nice {
            // SAFETY: getpriority(2) of a child we own.
            let got = unsafe { libc::getpriority(libc::PRIO_PROCESS, child.id()) };
            if got != n {
                tracing::warn!(name, "could not run at priority {n} (it runs at {got}): its clock may fall behind on a busy machine");
            }
        }
        Ok(Proc { name: name.to_string(), child })
    }

    fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on a pid we own; failure (already gone) is harmless.
        unsafe {
            libc::kill(self.child.id() as i32, sig);
        }
    }

    pub(crate) fn exited(&mut self) -> anyhow::Result<Option<std::process::ExitStatus>> {
        Ok(self.child.try_wait()?)
    }

    /// SIGTERM, then wait up to `grace`, then SIGKILL.
    pub(crate) fn stop(&mut self, grace: Duration) -> anyhow::Result<std::process::ExitStatus> {
        if let Some(st) = self.child.try_wait()? {
            return Ok(st);
        }
        self.signal(libc::SIGTERM);
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if let Some(st) = self.child.try_wait()? {
                return Ok(st);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        tracing::warn!(name = %self.name, "did not stop within {:.0} s; killed", grace.as_secs_f64());
        self.child.kill()?;
        Ok(self.child.wait()?)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Starts `exe args` listening on a free loopback port under `prefix` (and connecting to
/// `connect`), logging to `out/<name>.log`; returns the process and the endpoint the others
/// connect to.
fn spawn_listener(
    name: &str,
    exe: &Path,
    args: Vec<String>,
    prefix: &str,
    connect: &[String],
    out: &Path,
) -> anyhow::Result<(Proc, String)> {
    spawn_listener_niced(name, exe, args, prefix, connect, out, None)
}

/// [`spawn_listener`] at the scheduling priority `nice` ([`Proc::spawn_niced`]).
fn spawn_listener_niced(
    name: &str,
    exe: &Path,
    mut args: Vec<String>,
    prefix: &str,
    connect: &[String],
    out: &Path,
    nice: Option<i32>,
) -> anyhow::Result<(Proc, String)> {
    let ep = endpoint(free_loopback_port()?);
    let mut net = ConnectArgs::listening(&ep);
    net.connect = connect.to_vec();
    net.prefix = prefix.to_string();
    args.extend(net.to_args());
    Ok((Proc::spawn_niced(name, exe, &args, &out.join(format!("{name}.log")), nice)?, ep))
}

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Runs `spec` to the end (or until `stop` is set); `progress` counts episodes.
pub fn run_training(
    spec: &RunSpec,
    bins: &Binaries,
    progress: &ProgressBar,
    stop: &AtomicBool,
) -> anyhow::Result<RunResult> {
    let started = Instant::now();
    let build = Build::of(bins)?;
    std::fs::create_dir_all(&spec.out_dir).with_context(|| format!("creating {}", spec.out_dir.display()))?;
    let out = &spec.out_dir;
    let total = spec.episodes * spec.agents as u64;
    progress.set_length(total);

    // The launcher's session and recorders.
    let (p0, p1) = (free_loopback_port()?, free_loopback_port()?);
    let mut own = ConnectArgs::listening(&endpoint(p0));
    own.prefix = spec.prefix.clone();
    let keys = own.key_space()?;
    let session = own.open_blocking()?;
    // The MCAP log of everything under the prefix, started before any other process.
    let mcap = if spec.mcap_log {
        let opts = RecorderOptions { prefix: Some(spec.prefix.clone()), ..Default::default() };
        let all = [format!("{}/**", keys.prefix())];
        Some(McapRecorder::start_with(&session, out.join(MCAP_FILE), "kgrl", &all, opts)?)
    } else {
        None
    };
    let keep: Vec<u64> = (0..spec.trajectory_episodes.min(spec.episodes))
        .chain(spec.episodes.saturating_sub(spec.trajectory_episodes)..spec.episodes)
        .collect();
    let recorded = Arc::new(Mutex::new(Recorded {
        trajectories: Trajectories::new(keep.clone()),
        states: StateTrajectories::new(keep),
        ..Default::default()
    }));
    let csv = Arc::new(Mutex::new(EpisodeCsv::create(&out.join("episodes.csv"))?));

    let (gaps, gap_requests) = std::sync::mpsc::channel::<(String, u64)>();
    let recovery_stop = Arc::new(AtomicBool::new(false));
    let recovery = recover_summaries(
        session.clone(),
        keys.clone(),
        gap_requests,
        recorded.clone(),
        csv.clone(),
        recovery_stop.clone(),
    )?;
    let (rec, csv2, pb, holes) = (recorded.clone(), csv.clone(), progress.clone(), gaps.clone());
    let _episodes = session
        .declare_subscriber(keys.all_agents("episodes"))
        .callback(move |s| {
            let mut r = rec.lock().unwrap();
            match decode_body(&s.payload().to_bytes(), "EpisodeSummary") {
                Ok(Envelope { body: Body::EpisodeSummary(e), .. }) => {
                    if let Some(from) = r.take(&e, &csv2, false) {
                        let _ = holes.send((e.agent_id.clone(), from));
                    }
                    let n = r.rows.len();
                    let recent = &r.rows[n.saturating_sub(10)..];
                    let rate = recent.iter().filter(|x| x.success).count() as f64 / recent.len() as f64;
                    pb.set_position(n as u64);
                    pb.set_message(format!("success(MA10) {rate:.2}  policy v{}", e.policy_version));
                }
                _ => r.bad_messages += 1,
            }
        })
        .wait()
        .map_err(anyhow::Error::msg)?;
    // An agent's status counts its episodes: if the count of its previous status (a status
    // period ago: every summary of those went out long since) is more than arrived, the last ones
    // were lost, and no later episode may come to show it.
    let (rec, holes) = (recorded.clone(), gaps.clone());
    let _statuses = session
        .declare_subscriber(keys.all_agents("status"))
        .callback(move |s| {
            if let Ok(Envelope { body: Body::AgentStatus(st), .. }) = decode(&s.payload().to_bytes()) {
                let mut r = rec.lock().unwrap();
                let before = r.status_done.insert(st.agent_id.clone(), st.episodes_done).unwrap_or(0);
                if before > r.count(&st.agent_id) {
                    let _ = holes.send((st.agent_id.clone(), r.first_missing(&st.agent_id)));
                }
            }
        })
        .wait()
        .map_err(anyhow::Error::msg)?;
    let rec = recorded.clone();
    let _states = session
        .declare_subscriber(keys.all_agents("state"))
        .callback(move |s| {
            if let Ok(Envelope { body: Body::AgentState(st), .. }) = decode(&s.payload().to_bytes()) {
                let mut r = rec.lock().unwrap();
                r.trajectories.record(&st);
                r.states.record(&st);
            }
        })
        .wait()
        .map_err(anyhow::Error::msg)?;
    let rec = recorded.clone();
    let _metrics = session
        .declare_subscriber(keys.learner_metrics())
        .callback(move |s| {
            if let Ok(Envelope { body: Body::LearnerMetrics(m), .. }) = decode(&s.payload().to_bytes()) {
                rec.lock().unwrap().learner_updates = Some(m.updates);
            }
        })
        .wait()
        .map_err(anyhow::Error::msg)?;
    let learner_up = Arc::new(AtomicBool::new(false));
    let up = learner_up.clone();
    let _alive = session
        .liveliness()
        .declare_subscriber(keys.learner_alive())
        .history(true)
        .callback(move |s| up.store(s.kind() == zenoh::sample::SampleKind::Put, Ordering::Relaxed))
        .wait()
        .map_err(anyhow::Error::msg)?;

    // The Rerun recorder: peers do not forward each other's traffic, so it listens and the
    // learner and the agents connect to it.
    let mut extra_connect = Vec::new();
    let mut viz = None;
    if let Some(scene) = &spec.rerun_scene {
        let exe = bins.viz.as_ref().context(
            "a Rerun recording needs the `viz` binary next to `kgrl` (cargo build --release --workspace --bins)",
        )?;
        let insertion = spec.agent.adapter.is_insertion();
        let mut args = vec![
            "--save".to_string(),
            out.join("recording.rrd").display().to_string(),
            if insertion { "--insertion-scene" } else { "--sim2d-scene" }.into(),
            scene.display().to_string(),
        ];
        if spec.controller.is_some() {
            args.push("--arm-view".into());
        }
        if spec.vision_config.is_some() {
            // The vision host's camera images (its cameras' `image_every`) get their own view.
            args.push("--camera-view".into());
        }
        let (p, ep) = spawn_listener("viz", exe, args, &spec.prefix, &[], out)?;
        viz = Some(p);
        extra_connect.push(ep);
    }

    // The vision host: it listens, the agents connect to it; it connects to the launcher and the
    // viz process itself (peers do not forward), so that the MCAP log and the recording have its
    // per-frame estimates.
    let mut vision = None;
    let mut vision_connect = Vec::new();
    if let Some(config) = &spec.vision_config {
        let exe = bins.vision.as_ref().context(
            "this run needs the `vision` binary next to `kgrl` (cargo build --release --workspace --bins)",
        )?;
        let args = vec![
            "--settings".to_string(),
            config.display().to_string(),
            "--synthetic-seed".into(),
            spec.seed.to_string(),
        ];
        let connect = [vec![endpoint(p0)], extra_connect.clone()].concat();
        let (p, ep) = spawn_listener("vision", exe, args, &spec.prefix, &connect, out)?;
        vision = Some(p);
        vision_connect.push(ep);
    }

    // The robot's controller (the MuJoCo arm): it listens, the agents connect to it; it connects
    // to the launcher and the viz process so that the MCAP log and the recording have its
    // state reports.
    let mut controller = None;
    let mut controller_connect = Vec::new();
    if let Some(c) = &spec.controller {
        let exe = bins.sim_arm.as_ref().context(
            "this run needs the `sim-arm` binary next to `kgrl` (cargo build --release --workspace --bins)",
        )?;
        let connect = [vec![endpoint(p0)], extra_connect.clone()].concat();
        let mut args = c.args(spec.rerun_scene.is_some());
        args.extend(["--stats-out".into(), out.join(SimArmController::STATS_FILE).display().to_string()]);
        let nice = Some(SimArmController::NICE);
        let (p, ep) = spawn_listener_niced("sim-arm", exe, args, &spec.prefix, &connect, out, nice)?;
        controller = Some(p);
        controller_connect.push(ep);
    }

    // The learner.
    let mut largs = ConnectArgs::listening(&endpoint(p1));
    largs.connect = [vec![endpoint(p0)], extra_connect.clone()].concat();
    largs.prefix = spec.prefix.clone();
    let mut args = largs.to_args();
    args.extend([
        "--no-progress".into(),
        "--seed".into(),
        spec.seed.to_string(),
        "--threads".into(),
        spec.learner_threads.to_string(),
        "--checkpoint-dir".into(),
        out.join("checkpoints").display().to_string(),
    ]);
    if let Some(s) = &spec.learner_settings {
        args.extend(["--settings".into(), s.display().to_string()]);
    }
    let mut learner = Proc::spawn("learner", &bins.learner, &args, &out.join("learner.log"))?;
    let deadline = Instant::now() + spec.learner_start_timeout;
    while !learner_up.load(Ordering::Relaxed) {
        if let Some(st) = learner.exited()? {
            bail!("the learner exited during start-up ({st}); see {}", out.join("learner.log").display());
        }
        if Instant::now() > deadline || stop.load(Ordering::Relaxed) {
            learner.stop(Duration::from_secs(10))?;
            bail!(
                "the learner did not come up within {:.0} s; see {}",
                spec.learner_start_timeout.as_secs_f64(),
                out.join("learner.log").display()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }

    // The agents.
    let mut agents = Vec::new();
    for i in 0..spec.agents {
        let id = format!("a{i}");
        let connect = [
            vec![endpoint(p0), endpoint(p1)],
            extra_connect.clone(),
            vision_connect.clone(),
            controller_connect.clone(),
        ]
        .concat();
        let mut agent = spec.agent.clone();
        if let Some(c) = &spec.controller {
            agent.adapter = Adapter::ExternalInsertion;
            agent.robot_id = c.robot_id.clone();
            agent.time_scale = c.time_scale;
        }
        agent.method = spec.method;
        agent.episodes = spec.episodes;
        agent.seed = spec.seed + i as u64;
        agent.agent_id = id.clone();
        agent.net.connect = connect;
        agent.net.prefix = spec.prefix.clone();
        agents.push(spawn_agent(&bins.agent, &agent, out, &format!("run {}", spec.prefix))?);
    }

    // Wait for the agents; ask for the primitive once the first episode is in.
    let mut null_written = None;
    let mut interrupted = false;
    let mut failures = Vec::new();
    loop {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        if null_written.is_none() && !recorded.lock().unwrap().rows.is_empty() {
            null_written = fetch_null_trajectory(&session, &keys, out);
        }
        let mut running = 0;
        for a in agents.iter_mut() {
            match a.exited()? {
                None => running += 1,
                Some(st) if !st.success() => failures.push(format!("{} exited with {st}", a.name)),
                Some(_) => {}
            }
        }
        if let Some(st) = learner.exited()? {
            failures.push(format!("the learner exited early ({st})"));
            break;
        }
        if let Some(st) = controller.as_mut().map(|v| v.exited()).transpose()?.flatten() {
            failures.push(format!(
                "the robot's controller exited early ({st}); see {}",
                out.join("sim-arm.log").display()
            ));
            break;
        }
        if let Some(st) = vision.as_mut().map(|v| v.exited()).transpose()?.flatten() {
            failures.push(format!(
                "the vision host exited early ({st}); see {}",
                out.join("vision.log").display()
            ));
            break;
        }
        if running == 0 || !failures.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    for a in agents.iter_mut() {
        a.stop(Duration::from_secs(20))?;
    }
    if let Some(mut v) = vision.take() {
        v.stop(Duration::from_secs(10))?;
    }
    if let Some(mut c) = controller.take() {
        let st = c.stop(Duration::from_secs(10))?;
        if !st.success() {
            failures.push(format!("sim-arm stopped with {st}; see {}", out.join("sim-arm.log").display()));
        }
    }
    // Give the last episode summaries a moment to arrive, then stop the learner (final checkpoint).
    let settle = Instant::now() + Duration::from_secs(2);
    while recorded.lock().unwrap().rows.len() < total as usize && Instant::now() < settle {
        std::thread::sleep(Duration::from_millis(20));
    }
    let learner_status = learner.stop(Duration::from_secs(120))?;
    if !learner_status.success() {
        failures.push(format!("the learner stopped with {learner_status}"));
    }
    if null_written.is_none() {
        null_written = fetch_null_trajectory(&session, &keys, out);
    }
    if let Some(mut v) = viz {
        // SIGTERM: viz flushes the recording and exits.
        let st = v.stop(Duration::from_secs(30))?;
        if st.success() {
            tracing::info!(
                "Rerun recording: {} (open it with `rerun {0}`)",
                out.join("recording.rrd").display()
            );
        } else {
            failures.push(format!("viz stopped with {st}; see {}", out.join("viz.log").display()));
        }
    }
    if let Some(m) = mcap {
        match m.finish() {
            Ok(s) if s.dropped > 0 => {
                tracing::warn!(
                    "{}: {} message(s) dropped (writer behind)",
                    out.join(MCAP_FILE).display(),
                    s.dropped
                )
            }
            Ok(_) => tracing::info!("MCAP log: {} (read it with `kgrl log`)", out.join(MCAP_FILE).display()),
            Err(e) => failures.push(format!("the MCAP log failed: {e}")),
        }
    }
    // The recovery thread answers what is asked so far, then ends.
    drop((_episodes, _statuses, gaps));
    recovery_stop.store(true, Ordering::Relaxed);
    if recovery.join().is_err() {
        failures.push("the summary recovery thread panicked".into());
    }
    let _ = session.close().wait();

    let r = recorded.lock().unwrap();
    r.trajectories.write(&out.join("trajectories.csv"))?;
    if !r.states.is_empty() {
        r.states.write(&out.join("states.csv"))?;
    }
    if let Some(e) = &r.csv_error {
        bail!("writing episodes.csv failed: {e}");
    }
    let mut rows = r.rows.clone();
    rows.sort_by(|a, b| (a.agent_id.as_str(), a.episode).cmp(&(b.agent_id.as_str(), b.episode)));
    if r.recovered > 0 {
        // Recovered summaries were appended when they came back: put the file in episode order.
        let mut ordered = rows.clone();
        ordered.sort_by(|a, b| (a.episode, a.agent_id.as_str()).cmp(&(b.episode, b.agent_id.as_str())));
        let mut csv = EpisodeCsv::create(&out.join("episodes.csv"))?;
        for row in &ordered {
            csv.append(row)?;
        }
        tracing::warn!(
            recovered = r.recovered,
            "episodes.csv rewritten in episode order (recovered summaries)"
        );
    }
    let settings_files: Vec<PathBuf> = (spec.learner_settings.iter().chain(&spec.vision_config).cloned())
        .chain((0..spec.agents).map(|i| out.join(format!("agent-a{i}.toml"))))
        .collect();
    let result = RunResult {
        spec: spec.clone(),
        rows,
        wall_clock_s: started.elapsed().as_secs_f64(),
        interrupted,
        learner_updates: r.learner_updates,
        t_s: null_written,
        episodes_recovered: r.recovered,
        provenance: Some(Provenance::new(build, &settings_files, spec.learner_threads)),
    };
    std::fs::write(out.join("run.json"), serde_json::to_vec_pretty(&RunJson::from(&result))?)?;
    if !failures.is_empty() {
        bail!("run {} failed: {}; logs in {}", spec.prefix, failures.join("; "), out.display());
    }
    Ok(result)
}

/// `run.json`: the spec and the figures of a run, without the rows.
#[derive(Debug, Serialize, Deserialize)]
pub struct RunJson {
    pub spec: RunSpec,
    pub episodes_recorded: usize,
    pub wall_clock_s: f64,
    pub interrupted: bool,
    pub learner_updates: Option<u64>,
    pub t_s: Option<u32>,
    /// Episode summaries the launcher missed (a link down, the launcher starved of CPU) and got
    /// back from the agents by query; `episodes.csv` holds them in order. 0 in runs written before
    /// this field existed.
    #[serde(default)]
    pub episodes_recovered: u64,
    /// The build, command line, settings files and machine of the run; `None` in runs written
    /// before it was recorded.
    #[serde(default)]
    pub provenance: Option<Provenance>,
}

impl RunJson {
    /// The `run.json` in run folder `dir`, if there is a readable one.
    /// What a study's summary takes from the run in `dir`: its wall clock (s; 0 without a
    /// readable `run.json`) and its learner's updates (`None` where not recorded).
    pub fn figures(dir: &Path) -> (f64, Option<u64>) {
        Self::read(dir).map_or((0.0, None), |j| (j.wall_clock_s, j.learner_updates))
    }

    /// Folders written before the typed agent settings are read too ([`upgrade_spec`]).
    pub fn read(dir: &Path) -> Option<Self> {
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("run.json")).ok()?).ok()?;
        upgrade_spec(v.get_mut("spec")?).ok()?;
        serde_json::from_value(v).ok()
    }
}

impl From<&RunResult> for RunJson {
    fn from(r: &RunResult) -> Self {
        RunJson {
            spec: r.spec.clone(),
            episodes_recorded: r.rows.len(),
            wall_clock_s: r.wall_clock_s,
            interrupted: r.interrupted,
            learner_updates: r.learner_updates,
            t_s: r.t_s,
            episodes_recovered: r.episodes_recovered,
            provenance: r.provenance.clone(),
        }
    }
}

/// Queries agent `a0`'s primitive summary and writes its null trajectory; returns `t_s`.
fn fetch_null_trajectory(
    session: &zenoh::Session,
    keys: &kgrl_protocol::KeySpace,
    out: &Path,
) -> Option<u32> {
    let key = keys.agent_primitive("a0").ok()?;
    let replies = session.get(&key).timeout(Duration::from_secs(5)).wait().ok()?;
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        if let Ok(Envelope { body: Body::PrimitiveSummary(p), .. }) = decode(&sample.payload().to_bytes()) {
            let m = &p.null_trajectory;
            let pts: Vec<[f64; 2]> = (0..m.rows as usize).map(|r| [m.get(r, 0), m.get(r, 1)]).collect();
            if let Err(e) = write_points(&out.join("null_trajectory.csv"), &pts) {
                tracing::warn!("writing the null trajectory failed: {e:#}");
                return None;
            }
            return Some(p.t_s);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_protocol::SuccessSource;

    fn summary(agent: &str, episode_id: u64) -> EpisodeSummary {
        EpisodeSummary {
            agent_id: agent.into(),
            episode_id,
            method: Method::EuKgrl,
            episode_return: -1.0,
            success: false,
            success_source: SuccessSource::Automatic,
            action_cost: -0.5,
            obstacle_cost: 0.0,
            force_cost: 0.0,
            terminal_reward: 0.0,
            length: 400,
            truncated: true,
            target_estimate: vec![0.5, 0.1],
            true_target: None,
            policy_version: 0,
            restricted_zone_entries: 0,
            null_space_fallback: false,
            rng_word_pos: 0,
        }
    }

    #[test]
    fn a_hole_in_the_episode_ids_is_found_and_filled_once() {
        let dir = tempfile::tempdir().unwrap();
        let csv = Mutex::new(EpisodeCsv::create(&dir.path().join("episodes.csv")).unwrap());
        let mut r = Recorded::default();
        assert_eq!(r.take(&summary("a0", 0), &csv, false), None);
        assert_eq!(r.take(&summary("a0", 1), &csv, false), None);
        // Episodes 2 and 3 lost: 4 reveals the hole from 2.
        assert_eq!(r.take(&summary("a0", 4), &csv, false), Some(2));
        assert_eq!(r.take(&summary("a1", 0), &csv, false), None, "agents are apart");
        assert_eq!((r.first_missing("a0"), r.count("a0")), (2, 3));
        // The agent answers 2, 3 and 4 again: 4 is not recorded twice.
        for e in [2, 3, 4] {
            assert_eq!(r.take(&summary("a0", e), &csv, true), None);
        }
        assert_eq!((r.first_missing("a0"), r.count("a0"), r.recovered), (5, 5, 2));
        assert_eq!(r.rows.len(), 6);
        // A corrected summary re-published live is recorded again (as before).
        assert_eq!(r.take(&summary("a0", 1), &csv, false), None);
        assert_eq!(r.rows.len(), 7);
        drop(csv);
        let rows = kgrl_log::records::read_episodes(&dir.path().join("episodes.csv")).unwrap();
        assert_eq!(rows.len(), 7);
    }

    /// The recovery thread against a real `robot-agent run`: asked for an agent's episodes from
    /// 0, it records every summary the agent kept, as recovered, each once.
    #[test]
    fn the_recovery_thread_fetches_the_summaries_from_a_real_agent() {
        // target/<profile>/deps/<this test> → target/<profile>/robot-agent
        let exe = std::env::current_exe().unwrap();
        let agent_exe = exe.parent().and_then(Path::parent).unwrap().join("robot-agent");
        assert!(agent_exe.is_file(), "{} not built (cargo test --workspace builds it)", agent_exe.display());
        let dir = tempfile::tempdir().unwrap();
        let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
        let mut net = ConnectArgs::listening(&endpoint);
        net.prefix = "recov".into();
        let keys = net.key_space().unwrap();
        let session = net.open_blocking().unwrap();
        let mut agent = Proc::spawn(
            "a0",
            &agent_exe,
            &["run", "--episodes", "100000", "--agent-id", "a0", "--rate-hz", "4000", "--state-every", "0"]
                .iter()
                .map(|s| s.to_string())
                .chain(["--ack-grace-s", "0", "--prefix", "recov", "--connect", &endpoint].map(String::from))
                .chain(["--status-every-s", "0"].map(String::from))
                .collect::<Vec<_>>(),
            &dir.path().join("a0.log"),
        )
        .unwrap();
        // The agent's summaries go out unheard (nobody subscribes to them here): ask for them
        // from the first missing one until at least three are in.
        let recorded = Arc::new(Mutex::new(Recorded::default()));
        let csv = Arc::new(Mutex::new(EpisodeCsv::create(&dir.path().join("episodes.csv")).unwrap()));
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::channel();
        let thread =
            recover_summaries(session.clone(), keys, rx, recorded.clone(), csv.clone(), stop.clone())
                .unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        while recorded.lock().unwrap().count("a0") < 3 {
            assert!(
                Instant::now() < deadline,
                "nothing recovered; see {}",
                dir.path().join("a0.log").display()
            );
            let from = recorded.lock().unwrap().first_missing("a0");
            tx.send(("a0".to_string(), from)).unwrap();
            std::thread::sleep(Duration::from_millis(300));
        }
        stop.store(true, Ordering::Relaxed);
        drop(tx);
        thread.join().unwrap();
        let _ = agent.stop(Duration::from_secs(20));
        let r = recorded.lock().unwrap();
        let n = r.count("a0");
        assert_eq!(r.first_missing("a0"), n, "the recovered episodes are 0..{n}, without a hole");
        assert_eq!(r.recovered, n, "each recorded once, as recovered");
        assert_eq!(r.rows.len() as u64, n);
    }
}
