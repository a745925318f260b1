//! `kgrl`: the launcher. Starts the whole system on this machine — a learner and robot agents as
//! separate processes, peer-to-peer over Zenoh on loopback — and runs experiments.
//!
//! ```text
//! kgrl run [--method eu-kgrl] [--seed 0] [--episodes 250] [--agents 1] [--out runs/main]
//! kgrl experiment sim --methods kgrl,eu-kgrl,eu-kgrl-corrected,residual --seeds 10 --episodes 250 [--jobs 2]
//! kgrl plot DIR [--methods …] [--seeds N]
//! kgrl operator [--agent ID] [connection flags]      # start/stop/e-stop/pause from the keyboard
//! kgrl log list|summary|filter|replay FILE …         # the MCAP logs of runs (run.mcap, --mcap)
//! kgrl bench fleet [--agents 1,2,4,8] [--out results/bench/fleet.json]   # N agents → one learner
//! kgrl config router [--prefix kgrl] --agents a0,a1 [--robot a0=r0] [--out router.json5]  # access control
//! kgrl ros2-bridge [--ros-connect tcp/127.0.0.1:7447] [--domain-id 0] [connection flags]  # poses → ROS 2 topics
//! ```

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context;
use clap::{ArgMatches, Args, CommandFactory, FromArgMatches, Parser, Subcommand};
use kgrl_deploy::run::Binaries;
use kgrl_deploy::study::{run_study, summarize, StudySpec, Summary};
use kgrl_protocol::Method;
use kgrl_robot_agent::insertion::overrides::{PrimitiveOverrides, RuleOverrides};
use kgrl_robot_agent::run_settings::{Adapter, RunSettings};

#[derive(Parser)]
#[command(name = "kgrl", version, about = "EU-KGRL launcher: learner + robot agents over Zenoh, experiments")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// The main job: one training run (default: EU-KGRL on the 2-D simulation, 250 episodes).
    Run(RunArgs),
    /// A study over methods × seeds.
    Experiment {
        #[command(subcommand)]
        which: Experiment,
    },
    /// Human in the loop: read commands from the keyboard (one per line: start, stop, estop,
    /// pause, resume, label EP success|failure, reward EP VALUE, quit) and send them.
    Operator {
        /// Send to this agent only (training pause/resume always goes to everyone).
        #[arg(long)]
        agent: Option<String>,
        #[command(flatten)]
        net: kgrl_session::ConnectArgs,
    },
    /// The MCAP logs of runs (`<run>/run.mcap`, `--mcap FILE`): list, summary, filter, replay.
    Log {
        #[command(subcommand)]
        which: LogCmd,
    },
    /// Benchmarks of the running system.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
    /// Generated deployment files.
    Config {
        #[command(subcommand)]
        which: ConfigCmd,
    },
    /// ROS 2 interop: publish the vision poses (`PoseWithCovarianceStamped`) and the agents'
    /// commanded poses (`PoseStamped`) as ROS 2 topics on an rmw_zenoh network (ROS 2 Jazzy).
    /// The connection flags join the fleet; the `--ros-*` flags join the ROS 2 side.
    #[command(name = "ros2-bridge")]
    Ros2Bridge(Ros2BridgeArgs),
    /// Re-derive summary.json and the figures of a study folder (the 2-D study, or an insertion
    /// study: R1, R2, sweep) from its CSV files.
    Plot {
        dir: PathBuf,
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "kgrl,eu-kgrl,eu-kgrl-corrected,residual,residual-constrained"
        )]
        methods: Vec<Method>,
        /// Seeds 0..N looked for.
        #[arg(long, default_value_t = 10)]
        seeds: u64,
    },
}

#[derive(Subcommand)]
enum ConfigCmd {
    /// The learner host's Zenoh router config (JSON5): TLS, passwords, and access control for
    /// one fleet — its prefix, its agents and the robot controller each agent drives.
    /// `deploy/zenoh/router.json5` is `--agents a0,a1,a2,a3`.
    Router {
        /// Key-expression prefix of the fleet.
        #[arg(long, default_value = kgrl_protocol::KeySpace::DEFAULT_PREFIX)]
        prefix: String,
        /// Agent ids (identities `agent-<id>`).
        #[arg(long, value_delimiter = ',', required = true)]
        agents: Vec<String>,
        /// `AGENT=ROBOT`: the agent drives robot controller ROBOT (`--adapter external
        /// --robot-id ROBOT`; the controller's identity is `robot-<ROBOT>`). Repeatable.
        #[arg(long = "robot", value_name = "AGENT=ROBOT")]
        robots: Vec<String>,
        /// Write here (default: standard output).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Args)]
struct Ros2BridgeArgs {
    /// The ROS 2 side: endpoint(s) of its Zenoh router (`rmw_zenohd` listens on
    /// tcp/127.0.0.1:7447 by default), joined as a client (repeatable).
    #[arg(long, value_name = "ENDPOINT", default_value = "tcp/127.0.0.1:7447")]
    ros_connect: Vec<String>,
    /// The ROS 2 side: a Zenoh JSON5 config file instead (e.g. one with TLS to the router).
    #[arg(long, value_name = "FILE", conflicts_with = "ros_connect")]
    ros_config: Option<PathBuf>,
    /// ROS domain id (`ROS_DOMAIN_ID`).
    #[arg(long, default_value_t = 0)]
    domain_id: u32,
    /// Namespace of the bridge node and its topics (default: `/<prefix>`).
    #[arg(long)]
    ros_namespace: Option<String>,
    /// Name of the bridge node.
    #[arg(long, default_value = "kgrl_bridge")]
    node_name: String,
    /// `header.frame_id` of the commanded poses.
    #[arg(long, default_value = "world")]
    agent_frame_id: String,
    /// Keep-last depth the publishers announce.
    #[arg(long, default_value_t = 10)]
    depth: u32,
    #[command(flatten)]
    net: kgrl_session::ConnectArgs,
}

#[derive(Subcommand)]
enum BenchCmd {
    /// One sim2d agent (no learner) e-stopped by an operator's session, alternately quiet and
    /// in the middle of another session's flood of large garbage weights and malformed commands:
    /// the latency from the command's send time to the control loop seeing it (p50 / p99 / max).
    Estop {
        /// Trials of each kind.
        #[arg(long, default_value_t = 50)]
        trials: usize,
        /// The agent's control rate, Hz.
        #[arg(long, default_value_t = 1000.0)]
        rate_hz: f64,
        /// Garbage payloads on the weights key per flooded trial (and as many malformed commands).
        #[arg(long, default_value_t = 16)]
        flood_messages: usize,
        /// Size of each garbage weights payload, MiB.
        #[arg(long, default_value_t = 4)]
        flood_mib: usize,
        /// The figures (JSON).
        #[arg(long, default_value = "results/bench/estop.json")]
        out: PathBuf,
        /// The agent's log (default: a folder under /tmp).
        #[arg(long)]
        work_dir: Option<PathBuf>,
        /// Folder of the `robot-agent` binary (default: next to `kgrl`).
        #[arg(long)]
        bin_dir: Option<PathBuf>,
    },
    /// N sim2d agents (separate processes) feeding one learner on loopback: transitions stored
    /// per second, the learner's updates per second, and the delivery latency of its weight
    /// pushes to every agent (p50 / p99), per fleet size and mode: `saturated` (agents
    /// free-running, learner training), `ingest` (agents free-running, learner not training:
    /// the ingestion path alone) and `paced` (agents at `--paced-rate-hz`, learner training).
    Fleet {
        /// Fleet sizes.
        #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
        agents: Vec<usize>,
        /// Seconds from the first gradient step to the start of the measurement window.
        #[arg(long, default_value_t = 10.0)]
        warmup_s: f64,
        /// Length of the measurement window, seconds.
        #[arg(long, default_value_t = 20.0)]
        window_s: f64,
        /// The learner publishes its weights every this many seconds.
        #[arg(long, default_value_t = 0.1)]
        publish_every_s: f64,
        /// Transitions per batch the agents send.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// libtorch threads of the learner.
        #[arg(long, default_value_t = 1)]
        learner_threads: usize,
        /// The modes measured for each fleet size.
        #[arg(long, value_enum, value_delimiter = ',', default_value = "saturated,ingest,paced")]
        modes: Vec<kgrl_deploy::fleet_bench::FleetMode>,
        /// Every agent's control rate in the `paced` mode, Hz.
        #[arg(long, default_value_t = 1000.0)]
        paced_rate_hz: f64,
        /// Every process with `--no-shared-memory`: policy pushes as bytes through loopback TCP.
        #[arg(long)]
        no_shared_memory: bool,
        /// The figures (JSON).
        #[arg(long, default_value = "results/bench/fleet.json")]
        out: PathBuf,
        /// Logs, MCAP files and checkpoints of the runs (default: a folder under /tmp).
        #[arg(long)]
        work_dir: Option<PathBuf>,
        /// Folder of the `learner` and `robot-agent` executables (default: next to `kgrl`).
        #[arg(long)]
        bin_dir: Option<PathBuf>,
    },
    /// One (method, seed) training run done by this system (`kgrl run`: learner and agent
    /// processes over Zenoh) and then by the thesis's kind of Python stack (sb3-contrib TQC plus
    /// a NumPy primitive step, `deploy/benches/sb3_sim2d.py`), one after the other on this
    /// machine: both wall clocks and their ratio. Run it from the repository root.
    Stack {
        /// `--method` is kgrl or eu-kgrl (the methods with a NumPy peer).
        #[command(flatten)]
        run: OneRun,
        /// libtorch threads of this system's learner.
        #[arg(long, default_value_t = 1)]
        learner_threads: usize,
        /// PyTorch threads of the Python stack (default: every core, PyTorch's own default).
        #[arg(long)]
        python_threads: Option<usize>,
        /// The Python with torch and sb3-contrib (sb3-contrib and gymnasium are pip-installed
        /// into it when missing).
        #[arg(long, default_value = ".venv/bin/python")]
        python: PathBuf,
        /// The Python side alone (checks the peer; no ratio).
        #[arg(long)]
        python_only: bool,
        /// The figures (JSON).
        #[arg(long, default_value = "results/bench/stack.json")]
        out: PathBuf,
        /// Both runs' folders and the case file (default: a folder under /tmp).
        #[arg(long)]
        work_dir: Option<PathBuf>,
        #[arg(long)]
        bin_dir: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum LogCmd {
    /// The channels: key, kind, count, bytes, first / last time (s since the first message), rate.
    List {
        file: PathBuf,
        /// JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Episodes per agent, policy versions, sequence gaps, rejected messages, time span.
    Summary {
        file: PathBuf,
        /// JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write the messages of some keys / one kind / a time window to a new MCAP file.
    Filter {
        file: PathBuf,
        /// Keep keys included in this Zenoh key expression (`*` one chunk, `**` any number),
        /// e.g. `kgrl/agent/*/episodes`.
        #[arg(long, value_name = "GLOB")]
        key: Option<String>,
        /// Keep this message kind (`EpisodeSummary`, `PolicyWeights`, …, `Rejected`).
        #[arg(long)]
        kind: Option<String>,
        /// Keep messages received at or after S seconds since the log's first message.
        #[arg(long, value_name = "S")]
        from_s: Option<f64>,
        /// Keep messages received at or before S seconds since the log's first message.
        #[arg(long, value_name = "S")]
        to_s: Option<f64>,
        /// The MCAP file to write.
        #[arg(long, value_name = "FILE2")]
        out: PathBuf,
    },
    /// Re-publish every message onto Zenoh with its original relative timing (payloads unchanged).
    Replay(ReplayArgs),
}

#[derive(Args)]
struct ReplayArgs {
    file: PathBuf,
    /// Playback speed: 2 plays twice as fast as recorded.
    #[arg(long, default_value_t = 1.0, value_name = "X")]
    speed: f64,
    /// Publish one message after the other without waiting.
    #[arg(long, conflicts_with = "speed")]
    as_fast_as_possible: bool,
    /// The recorded prefix that `--prefix` replaces (default: the one the log records).
    #[arg(long, value_name = "OLD", requires = "prefix")]
    from_prefix: Option<String>,
    /// Wait up to S seconds for a subscriber of the replayed keys before publishing.
    #[arg(long, default_value_t = 5.0, value_name = "S")]
    wait_for_subscribers: f64,
    /// The connection flags every binary takes (`--config`, `--connect`, `--listen`, `--mode`,
    /// TLS and user/password). Here `--prefix NEW` publishes under NEW instead of the recorded
    /// prefix; without it the recorded keys are replayed as they are.
    #[command(flatten)]
    net: kgrl_session::ConnectArgs,
}

#[derive(Subcommand)]
enum Experiment {
    /// The thesis's 2-D simulation study (Fig 6.1–6.5).
    Sim(StudyArgs),
    /// The connector-insertion studies (method.md §14.2): `r1` (artificial estimates cycling
    /// 0, +1, −1, +2, −2 mm; Fig 6.15), `r2` (a vision host's synthetic-camera estimates; KGRL
    /// on EU-KGRL's logged ones) or `sweep` (success against the estimate error).
    Insertion(InsertionArgs),
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum InsertionStudy {
    R1,
    R2,
    Sweep,
}

/// The robot of an insertion study.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum StudyRobot {
    /// The insertion simulator inside the agent (its own contact model).
    Simulated,
    /// The Franka Emika Panda in MuJoCo (`sim-arm` beside every agent, `external-insertion`).
    MujocoPanda,
}

#[derive(Args)]
struct InsertionArgs {
    #[arg(long, value_enum, default_value = "r1")]
    study: InsertionStudy,
    /// The robot: the agent's own insertion simulator, or the Panda in MuJoCo (a `sim-arm`
    /// process per run; results default to results/mujoco-r1 …).
    #[arg(long, value_enum, default_value = "simulated")]
    robot: StudyRobot,
    /// `mujoco-panda`: simulated seconds per wall second (`sim-arm run --time-scale`; the agent
    /// keeps its 20 Hz in the simulation's time).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    #[arg(long, value_delimiter = ',', default_value = "kgrl,eu-kgrl")]
    methods: Vec<Method>,
    /// Number of seeds (0..N, offset by --first-seed).
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    #[arg(long, default_value_t = 0)]
    first_seed: u64,
    #[arg(long, default_value_t = 50)]
    episodes: u64,
    /// `r1`: the estimate offsets cycled through (mm along the world x).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_value = "0,1,-1,2,-2")]
    offsets_mm: Vec<f64>,
    /// `r2`: the frames of the estimate before training (Σ_g and the bias correction).
    #[arg(long, default_value_t = 50)]
    estimate_frames: u32,
    /// `r2`: the vision host's config (default: the committed deploy/configs/vision-insertion.toml,
    /// or vision-mujoco.toml with `--robot mujoco-panda`,
    /// copied into the study folder with its camera calibration). It must name camera `cam_r2`
    /// and object `port`.
    #[arg(long)]
    vision_config: Option<PathBuf>,
    /// `sweep`: the estimate errors (mm); each run alternates +e, −e.
    #[arg(long, value_delimiter = ',', default_value = "0,0.5,1,1.5,2,2.5,3")]
    errors_mm: Vec<f64>,
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Default: results/insertion-r1, results/insertion-r2 or results/insertion-sweep.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Log every run's messages to `<run>/run.mcap`.
    #[arg(long)]
    mcap: bool,
    /// Record every run for the Rerun viewer (`<run>/recording.rrd`: the port, the plug's path,
    /// the wrench; on the MuJoCo arm also the arm's links, in their own view).
    #[arg(long)]
    recording: bool,
    /// The learner's settings (default: the committed deploy/configs/learner-insertion.toml,
    /// copied into the study folder).
    #[arg(long)]
    learner_settings: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    learner_threads: usize,
    /// The insertion primitive's hyperparameters for every run (`robot-agent run --lambda`,
    /// `--beta`, `--reg-covar`; check a choice with `robot-agent-tools insertion bound` first).
    #[command(flatten)]
    primitive: PrimitiveOverrides,
    /// The task's settings for every run (`--success-depth-mm`, `--observation`,
    /// `--force-weight`).
    #[command(flatten)]
    rules: RuleOverrides,
    /// Every run's agent settings (`robot-agent run --settings`; see deploy/configs/agent.toml);
    /// the flags above override its keys. The keys the launcher or the study sets per run
    /// (method, seed, episodes, agent id, connect, prefix, the estimates) are refused.
    #[arg(long, value_name = "FILE")]
    agent_settings: Option<PathBuf>,
    /// Every run's `trajectories.csv` and `states.csv` keep its first and last this many
    /// episodes (every step of each; `--trajectory-episodes` at least half of `--episodes`
    /// keeps them all).
    #[arg(long, default_value_t = 5)]
    trajectory_episodes: u64,
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

#[derive(Args)]
struct Common {
    /// Robot agents per run (each with its own goal seed `seed + i`).
    #[arg(long, default_value_t = 1)]
    agents: u32,
    /// The learner's settings file (`learner --settings`); default: thesis 2-D hyperparameters.
    #[arg(long)]
    learner_settings: Option<PathBuf>,
    /// libtorch threads per learner.
    #[arg(long, default_value_t = 1)]
    learner_threads: usize,
    /// Folder of the `learner` and `robot-agent` executables (default: next to `kgrl`).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Fit the agents' primitive on these demonstrations (a `robot-agent record` folder or
    /// files) instead of the committed ones.
    #[arg(long, value_name = "DIR|FILE", num_args = 1..)]
    demos: Vec<PathBuf>,
    /// The agents' adapter: `sim2d` (the thesis's 2-D simulation) or `insertion` (connector
    /// insertion; give `--learner-settings deploy/configs/learner-insertion.toml`). Default: the
    /// `--agent-settings` file's, else `sim2d`.
    #[arg(long, value_enum)]
    adapter: Option<Adapter>,
    /// Every agent's settings (`robot-agent run --settings`; every key: deploy/configs/agent.toml),
    /// checked before anything starts; `--adapter` and `--demos` override its keys. The keys the
    /// launcher sets per agent (method, seed, episodes, agent id, connect, prefix) are refused.
    #[arg(long, value_name = "FILE")]
    agent_settings: Option<PathBuf>,
}

/// The agents' settings of `--agent-settings FILE` (the defaults without one).
fn agent_settings(file: Option<&std::path::Path>) -> anyhow::Result<RunSettings> {
    Ok(match file {
        Some(f) => RunSettings::from_file(f)?,
        None => RunSettings::default(),
    })
}

/// One (method, seed) training run.
#[derive(Args)]
struct OneRun {
    #[arg(long, default_value = "eu-kgrl")]
    method: Method,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 250)]
    episodes: u64,
}

#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    run: OneRun,
    /// Output folder (a one-run study: <out>/<method>/seed-<seed>/…, summary.json, figures).
    #[arg(long, default_value = "runs/main")]
    out: PathBuf,
    /// Do not record the run for the Rerun viewer (default: `<run>/recording.rrd`).
    #[arg(long)]
    no_recording: bool,
    /// Do not log the run's messages (default: `<run>/run.mcap`, see `kgrl log`).
    #[arg(long)]
    no_mcap: bool,
    #[command(flatten)]
    common: Common,
}

#[derive(Args)]
struct StudyArgs {
    #[arg(long, value_delimiter = ',', default_value = "kgrl,eu-kgrl,eu-kgrl-corrected,residual")]
    methods: Vec<Method>,
    /// Number of seeds (0..N, offset by --first-seed).
    #[arg(long, default_value_t = 10)]
    seeds: u64,
    #[arg(long, default_value_t = 0)]
    first_seed: u64,
    #[arg(long, default_value_t = 250)]
    episodes: u64,
    /// Runs executed at the same time.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    #[arg(long, default_value = "results/sim-study")]
    out: PathBuf,
    /// Record every run for the Rerun viewer (`<run>/recording.rrd`).
    #[arg(long)]
    recording: bool,
    /// Log every run's messages to `<run>/run.mcap` (see `kgrl log`).
    #[arg(long)]
    mcap: bool,
    /// Continue a study in `--out`: keep the runs already complete there (same spec) and run the
    /// rest; an incomplete run starts again, its old folder moved to `seed-<s>.partial-<time>`.
    #[arg(long)]
    resume: bool,
    /// With `--resume`: keep complete runs of another build (other binaries, or none recorded)
    /// too; the summary then says `mixed_builds`. Without it they are refused by name.
    #[arg(long, requires = "resume")]
    allow_mixed_builds: bool,
    #[command(flatten)]
    common: Common,
}

/// Ctrl-C / SIGTERM set the flag; the runs then stop their children in order.
fn stop_on_signal() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    kgrl_session::signals::stop_on_signals(stop.clone(), || {
        tracing::warn!("stopping: agents first, then the learner (final checkpoint)")
    })?;
    Ok(stop)
}

fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

fn print_summary(s: &Summary) {
    println!(
        "{:<22} {:>5} {:>8} {:>14} {:>10} {:>10} {:>10}",
        "method", "seeds", "episodes", "final50 succ", "zone", "obstacle", "action"
    );
    for (m, ms) in &s.methods {
        println!(
            "{:<22} {:>5} {:>8} {:>14.3} {:>10} {:>10.3} {:>10.3}",
            m,
            ms.seeds,
            ms.episodes,
            ms.final50_success_mean,
            ms.restricted_zone_entries,
            ms.final50_obstacle_cost_mean,
            ms.final50_action_cost_mean
        );
    }
    if s.wall_clock_s > 0.0 {
        println!("wall clock {:.0} s", s.wall_clock_s);
    }
}

/// What a study records besides the CSV files, and whether it continues one in its folder.
struct StudyOptions {
    rerun: bool,
    mcap: bool,
    /// `--resume`: keep the complete runs already there.
    resume: bool,
    /// `--allow-mixed-builds`: keep them whatever build made them.
    allow_mixed_builds: bool,
}

/// Runs methods × seeds (a single run for `kgrl run`) and prints the summary.
fn study(
    c: Common,
    methods: Vec<Method>,
    seeds: Vec<u64>,
    episodes: u64,
    jobs: usize,
    out: PathBuf,
    options: StudyOptions,
) -> anyhow::Result<()> {
    let bins = Binaries::locate(c.bin_dir.as_deref())?;
    let mut agent = agent_settings(c.agent_settings.as_deref())?;
    if let Some(a) = c.adapter {
        agent.adapter = a;
    }
    if !c.demos.is_empty() {
        agent.demos = c.demos.iter().map(|d| std::path::absolute(d).unwrap_or_else(|_| d.clone())).collect();
    }
    if agent.adapter.is_external() {
        anyhow::bail!(
            "--adapter {}: `kgrl run` trains simulated agents (sim2d, insertion); a robot's agent runs on its host (`robot-agent run --adapter external…`, beside its controller, e.g. `sim-arm run`)",
            match agent.adapter {
                Adapter::External => "external",
                Adapter::Ros2 => "ros2",
                Adapter::Ros2Insertion => "ros2-insertion",
                _ => "external-insertion",
            }
        );
    }
    if agent.adapter == Adapter::Insertion {
        // The insertion has its own study layout and summary (R1's estimate cycle unless the
        // agent settings' `offsets_mm` says otherwise).
        use kgrl_deploy::insertion_study::{run_insertion_study, InsertionStudyKind, InsertionStudySpec};
        anyhow::ensure!(agent.demos.is_empty(), "--demos: the insertion uses its committed demonstrations");
        anyhow::ensure!(!options.resume, "--resume: not available for --adapter insertion");
        let offsets = agent
            .offsets_mm
            .take()
            .unwrap_or_else(|| kgrl_robot_agent::insertion::task::R1_OFFSETS_MM.to_vec());
        let spec = InsertionStudySpec {
            kind: InsertionStudyKind::R1 { offsets_mm: offsets },
            robot: kgrl_deploy::insertion_study::InsertionRobot::Simulated,
            methods,
            seeds,
            episodes,
            jobs: jobs.max(1),
            out: out.clone(),
            learner_settings: c.learner_settings,
            learner_threads: c.learner_threads.max(1),
            command: command_line(),
            mcap_log: options.mcap,
            rerun_recording: options.rerun,
            trajectory_episodes: 5,
            agent,
        };
        let s = run_insertion_study(&spec, &bins, stop_on_signal()?)?;
        println!("{}", serde_json::to_string_pretty(&s.methods)?);
        println!("results in {}", out.display());
        return Ok(());
    }
    let spec = StudySpec {
        methods,
        seeds,
        episodes,
        agents: c.agents.max(1),
        jobs: jobs.max(1),
        out: out.clone(),
        learner_settings: c.learner_settings,
        learner_threads: c.learner_threads.max(1),
        command: command_line(),
        rerun_recording: options.rerun,
        mcap_log: options.mcap,
        agent,
        resume: options.resume,
        allow_mixed_builds: options.allow_mixed_builds,
    };
    let s = run_study(&spec, &bins, stop_on_signal()?)?;
    print_summary(&s);
    println!("results in {}", out.display());
    Ok(())
}

/// Whether `kgrl log replay` was given `--prefix` (on the command line or from the environment):
/// `ConnectArgs::prefix` always holds a value, its default included, and only a prefix the user
/// gave replaces the recorded one.
fn replay_prefix_given(matches: &ArgMatches) -> bool {
    matches
        .subcommand_matches("log")
        .and_then(|m| m.subcommand_matches("replay"))
        .and_then(|m| m.value_source("prefix"))
        .is_some_and(|source| source != clap::parser::ValueSource::DefaultValue)
}

/// `kgrl log …`; `replay_prefix_given`: see [`replay_prefix_given`].
fn log(which: LogCmd, replay_prefix_given: bool) -> anyhow::Result<()> {
    use kgrl_log_tools::{self as log_tool, FilterSpec, LogFile, ReplayOptions};
    use zenoh::Wait;
    let warn = |file: &std::path::Path, problem: &Option<String>| {
        if let Some(p) = problem {
            eprintln!("warning: {}: {p}", file.display());
        }
    };
    match which {
        LogCmd::List { file, json } => {
            let l = log_tool::list(&LogFile::open(&file)?);
            if json {
                println!("{}", serde_json::to_string_pretty(&l)?);
                warn(&file, &l.problem);
            } else {
                print!("{l}");
            }
        }
        LogCmd::Summary { file, json } => {
            let s = log_tool::summarize(&LogFile::open(&file)?);
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
                warn(&file, &s.problem);
            } else {
                print!("{s}");
            }
        }
        LogCmd::Filter { file, key, kind, from_s, to_s, out } => {
            let spec = FilterSpec { key, kind, from_s, to_s };
            let r = log_tool::filter(&LogFile::open(&file)?, &spec, &out)?;
            warn(&file, &r.problem);
            println!("kept {} of {} message(s) in {}", r.kept, r.of, r.out.display());
        }
        LogCmd::Replay(a) => {
            let speed = if a.as_fast_as_possible { None } else { Some(log_tool::check_speed(a.speed)?) };
            anyhow::ensure!(
                a.wait_for_subscribers.is_finite() && a.wait_for_subscribers >= 0.0,
                "--wait-for-subscribers must be a number of seconds ≥ 0, got {}",
                a.wait_for_subscribers
            );
            anyhow::ensure!(
                a.net.mcap.is_none(),
                "kgrl log replay: --mcap is not taken here (the input is a log already); record the \
                 replayed messages with the receiving process's --mcap"
            );
            let file = LogFile::open(&a.file)?;
            let prefix = replay_prefix_given.then(|| a.net.prefix.clone());
            let session = a.net.open_blocking()?;
            let opts = ReplayOptions {
                speed,
                prefix,
                from_prefix: a.from_prefix,
                wait_for_subscribers: std::time::Duration::from_secs_f64(a.wait_for_subscribers),
            };
            let r = log_tool::replay(&file, &session, &opts)?;
            // Let the last puts leave before the session closes (as `kgrl operator`).
            std::thread::sleep(std::time::Duration::from_millis(200));
            session.close().wait().map_err(|e| anyhow::anyhow!("{e}"))?;
            warn(&a.file, &r.problem);
            println!("replayed {} message(s) on {} key(s) in {:.3} s", r.published, r.keys, r.elapsed_s);
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    kgrl_session::signals::init_logging("info,zenoh=error");
    let matches = Cli::command().get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    match cli.command {
        Cmd::Run(a) => {
            let OneRun { method, seed, episodes } = a.run;
            anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
            let options = StudyOptions {
                rerun: !a.no_recording,
                mcap: !a.no_mcap,
                resume: false,
                allow_mixed_builds: false,
            };
            study(a.common, vec![method], vec![seed], episodes, 1, a.out, options)?;
        }
        Cmd::Experiment { which: Experiment::Insertion(a) } => {
            use kgrl_deploy::insertion_study::{
                run_insertion_study, InsertionRobot, InsertionStudyKind, InsertionStudySpec,
            };
            anyhow::ensure!(a.episodes > 0 && a.seeds > 0, "--episodes and --seeds must be at least 1");
            anyhow::ensure!(!a.methods.is_empty(), "--methods must name at least one method");
            let (kind, default_out) = match a.study {
                InsertionStudy::R1 => {
                    (InsertionStudyKind::R1 { offsets_mm: a.offsets_mm }, "results/insertion-r1")
                }
                InsertionStudy::R2 => (
                    InsertionStudyKind::R2 {
                        estimate_frames: a.estimate_frames,
                        vision_config: a.vision_config,
                    },
                    "results/insertion-r2",
                ),
                InsertionStudy::Sweep => {
                    (InsertionStudyKind::Sweep { errors_mm: a.errors_mm }, "results/insertion-sweep")
                }
            };
            let robot = match a.robot {
                StudyRobot::Simulated => {
                    anyhow::ensure!(a.time_scale == 1.0, "--time-scale is for --robot mujoco-panda");
                    InsertionRobot::Simulated
                }
                StudyRobot::MujocoPanda => InsertionRobot::MujocoPanda { time_scale: a.time_scale },
            };
            let default_out = match robot {
                InsertionRobot::Simulated => default_out.to_string(),
                InsertionRobot::MujocoPanda { .. } => {
                    default_out.replace("results/insertion-", "results/mujoco-")
                }
            };
            let out = a.out.unwrap_or_else(|| default_out.into());
            let spec = InsertionStudySpec {
                kind,
                robot,
                methods: a.methods,
                seeds: (a.first_seed..a.first_seed + a.seeds).collect(),
                episodes: a.episodes,
                jobs: a.jobs.max(1),
                out: out.clone(),
                learner_settings: a.learner_settings,
                learner_threads: a.learner_threads.max(1),
                command: command_line(),
                mcap_log: a.mcap,
                rerun_recording: a.recording,
                trajectory_episodes: a.trajectory_episodes,
                agent: {
                    let mut agent = agent_settings(a.agent_settings.as_deref())?;
                    agent.adapter = Adapter::Insertion;
                    let given = |o: Option<f64>, key: &mut Option<f64>| *key = o.or(*key);
                    given(a.primitive.lambda, &mut agent.primitive.lambda);
                    given(a.primitive.beta, &mut agent.primitive.beta);
                    given(a.primitive.reg_covar, &mut agent.primitive.reg_covar);
                    given(a.rules.success_depth_mm, &mut agent.rules.success_depth_mm);
                    given(a.rules.force_weight, &mut agent.rules.force_weight);
                    agent.rules.observation = a.rules.observation.or(agent.rules.observation);
                    agent
                },
            };
            let bins = Binaries::locate(a.bin_dir.as_deref())?;
            let s = run_insertion_study(&spec, &bins, stop_on_signal()?)?;
            println!(
                "{:<12} {:>5} {:>8} {:>14} {:>16} {:>16}",
                "method", "seeds", "episodes", "final10 succ", "force first10", "force last10"
            );
            for (m, ms) in &s.methods {
                println!(
                    "{:<12} {:>5} {:>8} {:>14.3} {:>16.2} {:>16.2}   by offset {:?}, estimate MPE {:.2} mm",
                    m,
                    ms.seeds,
                    ms.episodes,
                    ms.final10_success_mean,
                    ms.force_cost_first10_mean,
                    ms.force_cost_last10_mean,
                    ms.success_by_offset_mm,
                    kgrl_deploy::stats::mean(&ms.estimate_mpe_mm_per_seed)
                );
            }
            println!("results in {}", out.display());
        }
        Cmd::Experiment { which: Experiment::Sim(a) } => {
            anyhow::ensure!(a.episodes > 0 && a.seeds > 0, "--episodes and --seeds must be at least 1");
            anyhow::ensure!(!a.methods.is_empty(), "--methods must name at least one method");
            let seeds = (a.first_seed..a.first_seed + a.seeds).collect();
            let options = StudyOptions {
                rerun: a.recording,
                mcap: a.mcap,
                resume: a.resume,
                allow_mixed_builds: a.allow_mixed_builds,
            };
            study(a.common, a.methods, seeds, a.episodes, a.jobs, a.out, options)?;
        }
        Cmd::Operator { agent, net } => {
            use zenoh::Wait;
            if let Some(a) = &agent {
                kgrl_protocol::keys::check_id(a).map_err(|e| anyhow::anyhow!("--agent: {e}"))?;
            }
            let keys = net.key_space()?;
            let session = net.open_blocking()?;
            let mcap = kgrl_log::McapRecorder::for_connect_args(&net, &session, "operator")?;
            eprintln!("operator: one command per line (start, stop, estop, pause, resume, label EP success|failure, reward EP VALUE, quit)");
            let stdin = std::io::stdin();
            let sent = kgrl_deploy::operator::run(
                &session,
                &keys,
                agent.as_deref(),
                stdin.lock(),
                std::io::stdout(),
            )?;
            // Let the last put leave before the session closes.
            std::thread::sleep(std::time::Duration::from_millis(200));
            if let Some(m) = mcap {
                m.finish()?;
            }
            session.close().wait().map_err(|e| anyhow::anyhow!("{e}"))?;
            eprintln!("operator: {sent} command(s) sent");
        }
        Cmd::Log { which } => log(which, replay_prefix_given(&matches))?,
        Cmd::Ros2Bridge(a) => ros2_bridge(a)?,
        Cmd::Config { which: ConfigCmd::Router { prefix, agents, robots, out } } => {
            use kgrl_deploy::acl::FleetAcl;
            let robots = robots.iter().map(|r| FleetAcl::parse_robot(r)).collect::<Result<Vec<_>, _>>()?;
            let fleet = FleetAcl { keys: kgrl_protocol::KeySpace::new(&prefix)?, agents, robots };
            let text = fleet.router_json5()?;
            match out {
                Some(path) => {
                    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
                    eprintln!("wrote {} ({})", path.display(), fleet.command_line());
                }
                None => print!("{text}"),
            }
        }
        Cmd::Bench {
            which: BenchCmd::Estop { trials, rate_hz, flood_messages, flood_mib, out, work_dir, bin_dir },
        } => {
            use kgrl_deploy::estop_bench::{run_estop_bench, EstopBenchSpec};
            let work_dir = work_dir.unwrap_or_else(|| {
                std::env::temp_dir().join(format!("kgrl-estop-bench-{}", std::process::id()))
            });
            let spec = EstopBenchSpec { trials, rate_hz, flood_messages, flood_mib, work_dir };
            let bins = kgrl_deploy::run::Binaries::locate(bin_dir.as_deref())?;
            let report = run_estop_bench(&spec, &bins)?;
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)?;
            }
            std::fs::write(&out, serde_json::to_string_pretty(&report)? + "\n")?;
            println!("{report}");
            eprintln!("wrote {}", out.display());
        }
        Cmd::Bench {
            which:
                BenchCmd::Fleet {
                    agents,
                    warmup_s,
                    window_s,
                    publish_every_s,
                    batch,
                    learner_threads,
                    modes,
                    paced_rate_hz,
                    no_shared_memory,
                    out,
                    work_dir,
                    bin_dir,
                },
        } => {
            use kgrl_deploy::fleet_bench::{run_fleet_bench, FleetBenchSpec};
            let seconds = |v: f64, flag: &str| {
                anyhow::ensure!(v.is_finite() && v >= 0.0, "{flag} must be a number of seconds ≥ 0, not {v}");
                Ok(std::time::Duration::from_secs_f64(v))
            };
            anyhow::ensure!(batch >= 1, "--batch must be at least 1");
            let work_dir = match work_dir {
                Some(d) => d,
                None => std::env::temp_dir().join(format!("kgrl-fleet-bench-{}", std::process::id())),
            };
            let spec = FleetBenchSpec {
                agents,
                warmup: seconds(warmup_s, "--warmup-s")?,
                window: seconds(window_s, "--window-s")?,
                publish_every_s,
                batch,
                learner_threads: learner_threads.max(1),
                modes,
                paced_rate_hz,
                shared_memory: !no_shared_memory,
                work_dir: work_dir.clone(),
                command: command_line(),
            };
            let bins = Binaries::locate(bin_dir.as_deref())?;
            let report = run_fleet_bench(&spec, &bins)?;
            if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
            }
            std::fs::write(&out, serde_json::to_vec_pretty(&report)?)
                .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "{:>6} {:>10} {:>14} {:>10} {:>10} {:>12} {:>12} {:>10} {:>12}",
                "agents",
                "mode",
                "transitions/s",
                "sent/s",
                "updates/s",
                "push p50 ms",
                "push p99 ms",
                "after gap",
                "log dropped"
            );
            let ms = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.2}"));
            for p in report.points.iter().chain(&report.ingest_points).chain(&report.paced_points) {
                println!(
                    "{:>6} {:>10} {:>14.0} {:>10.0} {:>10.1} {:>12} {:>12} {:>10} {:>12}",
                    p.agents,
                    p.mode.name(),
                    p.transitions_per_s,
                    p.transitions_sent_per_s,
                    p.updates_per_s,
                    ms(p.weight_push_p50_ms),
                    ms(p.weight_push_p99_ms),
                    p.after_gap,
                    p.agent_log_dropped.map_or("-".to_string(), |d| d.to_string())
                );
            }
            println!("figures in {} (runs' logs in {})", out.display(), work_dir.display());
        }
        Cmd::Bench {
            which:
                BenchCmd::Stack {
                    run: OneRun { method, seed, episodes },
                    learner_threads,
                    python_threads,
                    python,
                    python_only,
                    out,
                    work_dir,
                    bin_dir,
                },
        } => {
            use kgrl_deploy::stack_bench::{run_stack_bench, StackBenchSpec};
            anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
            let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
            let work_dir = match work_dir {
                Some(d) => d,
                None => std::env::temp_dir().join(format!("kgrl-stack-bench-{}", std::process::id())),
            };
            let spec = StackBenchSpec {
                method,
                seed,
                episodes,
                learner_threads: learner_threads.max(1),
                python_threads: python_threads.unwrap_or(cores).max(1),
                python,
                peer_script: PathBuf::from("deploy/benches/sb3_sim2d.py"),
                work_dir: work_dir.clone(),
                python_only,
                command: command_line(),
            };
            let bins = Binaries::locate(bin_dir.as_deref())?;
            let report = run_stack_bench(&spec, &bins, stop_on_signal()?)?;
            if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
            }
            std::fs::write(&out, serde_json::to_vec_pretty(&report)?)
                .with_context(|| format!("writing {}", out.display()))?;
            let side = |name: &str, s: &kgrl_deploy::stack_bench::StackSide| {
                println!(
                    "{name:<8} {:>10.1} s  {:>4} episodes  {:>7} transitions  {:>7} gradient steps  success {:.2} (last 50: {:.2})  {} thread(s)",
                    s.wall_clock_s,
                    s.episodes,
                    s.transitions,
                    s.gradient_steps.map_or("-".into(), |g| g.to_string()),
                    s.success_mean,
                    s.final50_success,
                    s.threads
                );
            };
            if let Some(r) = &report.rust {
                side("kgrl", r);
            }
            side("python", &report.python);
            if let Some(r) = report.ratio {
                println!("ratio (Python / kgrl wall clock): {r:.2}");
            }
            if let Some(r) = report.ratio_per_gradient_step {
                println!("ratio per gradient step: {r:.2}");
            }
            println!("figures in {} (runs in {})", out.display(), work_dir.display());
        }
        Cmd::Plot { dir, methods, seeds } => {
            let seeds: Vec<u64> = (0..seeds).collect();
            if let Some(kind) = kgrl_deploy::insertion_study::study_in(&dir)? {
                let s = kgrl_deploy::insertion_study::replot_insertion(&dir, &kind, &methods, &seeds)?;
                println!("{}", serde_json::to_string_pretty(&s.methods)?);
                println!("summary and figures rewritten in {}", dir.display());
                return Ok(());
            }
            let mut s = summarize(&dir, &methods, &seeds).context("summarising")?;
            // Keep the figures a real run recorded (wall clock, command) when re-plotting.
            if let Some(old) = kgrl_deploy::study::RecordedStudy::read(&dir) {
                if let Some(n) = old.invocations {
                    s.invocations = n;
                }
                old.keep_in(&mut s.wall_clock_s, &mut s.jobs, &mut s.command, &mut s.machine);
            }
            std::fs::write(dir.join("summary.json"), serde_json::to_vec_pretty(&s)?)?;
            print_summary(&s);
        }
    }
    Ok(())
}

fn ros2_bridge(a: Ros2BridgeArgs) -> anyhow::Result<()> {
    use kgrl_ros2::{BridgeOptions, RosNode};
    let keys = a.net.key_space()?;
    let options = BridgeOptions {
        domain_id: a.domain_id,
        namespace: a.ros_namespace.unwrap_or_else(|| BridgeOptions::namespace_of(&keys)),
        node_name: a.node_name,
        agent_frame_id: a.agent_frame_id,
        qos: kgrl_ros2::rmw_zenoh::PublisherQos { depth: a.depth, ..Default::default() },
    };
    options.check().context("ros2-bridge")?;
    anyhow::ensure!(a.depth > 0, "--depth must be at least 1");
    let ros_side = match a.ros_config {
        Some(file) => kgrl_session::ConnectArgs { config: Some(file), ..Default::default() },
        None => kgrl_session::ConnectArgs {
            connect: a.ros_connect,
            mode: Some(kgrl_session::Mode::Client),
            ..Default::default()
        },
    };
    let ros_config = ros_side.zenoh_config().context("the ROS 2 side (--ros-connect / --ros-config)")?;
    let fleet_config = a.net.zenoh_config().context("the fleet side")?;
    let stop = Arc::new(AtomicBool::new(false));
    kgrl_session::signals::stop_on_signals(stop.clone(), || tracing::info!("ros2-bridge: stopping"))?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async move {
        let fleet =
            zenoh::open(fleet_config).await.map_err(|e| anyhow::anyhow!("opening the fleet session: {e}"))?;
        let ros =
            zenoh::open(ros_config).await.map_err(|e| anyhow::anyhow!("opening the ROS 2 session: {e}"))?;
        let mcap = kgrl_log::McapRecorder::for_connect_args(&a.net, &fleet, "ros2-bridge")?;
        let node = RosNode::declare(ros.clone(), options).await?;
        let stats = kgrl_ros2::run(&fleet, &keys, node, stop).await?;
        if let Some(m) = mcap {
            m.finish()?;
        }
        ros.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        fleet.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        eprintln!(
            "ros2-bridge: {} forwarded, {} refused, {} topic(s)",
            stats.forwarded, stats.rejected, stats.topics
        );
        anyhow::Ok(())
    })
}
