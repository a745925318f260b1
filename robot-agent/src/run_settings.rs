//! `robot-agent run`'s settings, typed: [`RunSettings`] is at once the command line of `run`
//! (clap), the schema of `run --settings agent.toml`, and what the launcher (`kgrl`) hands an
//! agent: it builds a [`RunSettings`], writes it with [`RunSettings::write_file`] and starts
//! `robot-agent run --settings FILE`, so no setting travels as argv text.
//!
//! A settings file's keys are `run`'s flags in snake_case (`rate_hz = 100`,
//! `connect = ["tcp/10.0.0.2:7447"]`, `eval = true`), as the learner's and vision's own
//! `--settings`. A key becomes that flag's default, so a flag on the command line still
//! overrides it, and every value goes through the flag's own parser: a value of the wrong type or
//! out of range is refused exactly as the flag would be, with the file named. A key that is no
//! flag of `run`, a table, or a list for a flag that takes one value is refused by name.
//! `deploy/configs/agent.toml` lists every key with its default.
//!
//! Reading and writing are one path: [`RunSettings::from_table`] parses a table through `run`'s
//! own parser, and [`RunSettings::to_table`] writes the keys whose values differ from the
//! defaults, each in the spelling that parser takes (enums by their flag names), so
//! `from_table(to_table(s)) == s` (tested).

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use clap::{Args as _, FromArgMatches as _};

/// Why settings could not be read, written or used.
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    #[error("--settings {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{origin}: not TOML: {message}")]
    NotToml { origin: String, message: String },
    #[error("{origin}: unknown key `{key}` (the keys are run's flags in snake_case: {known})")]
    UnknownKey { origin: String, key: String, known: String },
    #[error("{origin}: `{key}` must be a string, number or boolean, got a {kind}")]
    NotAValue { origin: String, key: String, kind: &'static str },
    #[error("{origin}: `{key}` takes one value, not a list")]
    NotAList { origin: String, key: String },
    /// `run`'s own parser refused a value (its message names the flag).
    #[error("with the settings of {origin}: {message}")]
    Refused { origin: String, message: String },
    #[error("writing the settings {path}: {message}")]
    Write { path: String, message: String },
    /// A check that needs no network or file refused a value ([`RunSettings::check`]).
    #[error("{0}")]
    Invalid(String),
}

/// Serialises a method as its flag name (`eu-kgrl`), the spelling `--method` takes.
fn by_name<S: serde::Serializer>(m: &kgrl_protocol::Method, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(m.name())
}

/// The `--settings FILE` of a `run` command line, if there is one (`argv[0]` is the program).
pub fn settings_path(argv: &[OsString]) -> Option<PathBuf> {
    let args: Vec<&str> = argv.iter().skip(1).filter_map(|a| a.to_str()).collect();
    if args.first() != Some(&"run") {
        return None;
    }
    args.iter().enumerate().skip(1).find_map(|(i, a)| match a.strip_prefix("--settings") {
        Some("") => args.get(i + 1).map(PathBuf::from),
        Some(v) => v.strip_prefix('=').map(PathBuf::from),
        None => None,
    })
}

/// Reads the settings file at `path` as a TOML table.
pub fn read_table(path: &Path) -> Result<toml::Table, SettingsError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| SettingsError::Read { path: path.display().to_string(), source })?;
    toml::from_str(&text)
        .map_err(|e| SettingsError::NotToml { origin: path.display().to_string(), message: e.to_string() })
}

/// `run` (the clap command `run`) with the keys of `table` as its flags' defaults; `origin`
/// names the table in errors (a file's path).
pub fn with_defaults(
    run: clap::Command,
    table: &toml::Table,
    origin: &str,
) -> Result<clap::Command, SettingsError> {
    let mut run = run;
    for (key, value) in table {
        let Some(arg) = run
            .get_arguments()
            .find(|a| a.get_id().as_str() == key && a.get_long().is_some() && key != "settings")
        else {
            let known: Vec<String> = run
                .get_arguments()
                .filter(|a| a.get_long().is_some() && a.get_id().as_str() != "settings")
                .map(|a| a.get_id().to_string())
                .collect();
            return Err(SettingsError::UnknownKey {
                origin: origin.to_owned(),
                key: key.clone(),
                known: known.join(", "),
            });
        };
        let takes_a_list = matches!(arg.get_action(), clap::ArgAction::Append);
        let scalar = |v: &toml::Value| -> Result<String, SettingsError> {
            match v {
                toml::Value::String(s) => Ok(s.clone()),
                toml::Value::Integer(i) => Ok(i.to_string()),
                toml::Value::Float(f) => Ok(f.to_string()),
                toml::Value::Boolean(b) => Ok(b.to_string()),
                other => Err(SettingsError::NotAValue {
                    origin: origin.to_owned(),
                    key: key.clone(),
                    kind: other.type_str(),
                }),
            }
        };
        let values: Vec<String> = match value {
            toml::Value::Array(items) if takes_a_list => {
                items.iter().map(scalar).collect::<Result<_, _>>()?
            }
            toml::Value::Array(_) => {
                return Err(SettingsError::NotAList { origin: origin.to_owned(), key: key.clone() })
            }
            v => vec![scalar(v)?],
        };
        run = run
            .mut_arg(key.as_str(), |a| a.default_values(values.into_iter().map(clap::builder::OsStr::from)));
    }
    Ok(run)
}

impl Default for RunSettings {
    /// `run` with no flag: every default (the thesis's 2-D scene, EU-KGRL).
    fn default() -> Self {
        Self::from_table(&toml::Table::new(), "the defaults").expect("run's defaults parse")
    }
}

impl PartialEq for RunSettings {
    /// Equal when they write the same settings.
    fn eq(&self, other: &Self) -> bool {
        matches!((self.to_table(), other.to_table()), (Ok(a), Ok(b)) if a == b)
    }
}

impl RunSettings {
    /// The clap command `run` these settings are the arguments of.
    pub fn command() -> clap::Command {
        RunSettings::augment_args(clap::Command::new("run").no_binary_name(true))
    }

    /// The settings `table` gives (its keys as flags, nothing on a command line), through `run`'s
    /// own parser; `origin` names the table in errors.
    pub fn from_table(table: &toml::Table, origin: &str) -> Result<Self, SettingsError> {
        let command = with_defaults(Self::command(), table, origin)?;
        Self::parse_with(command, std::iter::empty::<OsString>(), origin)
    }

    /// `command` (`run`'s, maybe with defaults from a table) on `args`; `origin` names them in
    /// the error.
    fn parse_with<I: IntoIterator<Item = T>, T: Into<OsString> + Clone>(
        command: clap::Command,
        args: I,
        origin: &str,
    ) -> Result<Self, SettingsError> {
        let refused = |e: clap::Error| SettingsError::Refused {
            origin: origin.to_owned(),
            message: e.render().to_string().trim().to_owned(),
        };
        let matches = command.try_get_matches_from(args).map_err(refused)?;
        Self::from_arg_matches(&matches).map_err(refused)
    }

    /// The settings a `run` command line gives (`args` without `run` itself, e.g.
    /// `["--adapter", "insertion", "--lambda=1e4"]`), through `run`'s parser.
    pub fn from_args<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Result<Self, SettingsError> {
        Self::parse_with(Self::command(), args.iter().map(|a| a.as_ref().to_os_string()), "the command line")
    }

    /// The settings of the file at `path` ([`Self::from_table`]).
    pub fn from_file(path: &Path) -> Result<Self, SettingsError> {
        Self::from_table(&read_table(path)?, &path.display().to_string())
    }

    /// The keys whose values differ from [`RunSettings::default`], in the spelling `run`'s
    /// parser takes: a settings table that gives back these settings.
    pub fn to_table(&self) -> Result<toml::Table, SettingsError> {
        let table = |s: &RunSettings| -> Result<toml::Table, SettingsError> {
            match toml::Value::try_from(s) {
                Ok(toml::Value::Table(t)) => Ok(t),
                Ok(other) => {
                    Err(SettingsError::Invalid(format!("settings serialise as a {}", other.type_str())))
                }
                Err(e) => Err(SettingsError::Invalid(format!("settings do not serialise: {e}"))),
            }
        };
        let defaults = table(&RunSettings::from_table(&toml::Table::new(), "the defaults")?)?;
        let mut t = table(self)?;
        t.retain(|k, v| defaults.get(k) != Some(v));
        Ok(t)
    }

    /// Writes [`Self::to_table`] to `path` as TOML, `header` as its first comment lines.
    pub fn write_file(&self, path: &Path, header: &str) -> Result<(), SettingsError> {
        let write = |message: String| SettingsError::Write { path: path.display().to_string(), message };
        let body = toml::to_string(&self.to_table()?).map_err(|e| write(e.to_string()))?;
        let comment: String = header.lines().map(|l| format!("# {l}\n")).collect();
        std::fs::write(path, format!("{comment}{body}")).map_err(|e| write(e.to_string()))
    }

    /// The checks of these settings that need neither the network nor a file, each error naming
    /// its flag: the ids, the durations, the rate, the policy bounds, and the insertion's
    /// primitive and rules, and that the insertion's flags come with `adapter = "insertion"`.
    /// `robot-agent run` makes them before it opens a session; the launcher makes them before
    /// it starts anything.
    pub fn check(&self) -> Result<(), SettingsError> {
        let bad = |m: String| Err(SettingsError::Invalid(m));
        for (flag, id) in [("--agent-id", &self.agent_id), ("--robot-id", &self.robot_id)] {
            if let Err(e) = kgrl_protocol::keys::check_id(id) {
                return bad(format!("{flag}: {e}"));
            }
        }
        if self.batch == 0 {
            return bad("--batch must be at least 1".into());
        }
        for (flag, v) in [
            ("--lockstep-timeout-s", Some(self.lockstep_timeout_s)),
            ("--status-every-s", Some(self.status_every_s)),
            ("--target-max-age-s", Some(self.target_max_age_s)),
            ("--target-clock-skew-s", Some(self.target_clock_skew_s)),
            ("--estimate-timeout-s", Some(self.estimate_timeout_s)),
            ("--ack-grace-s", Some(self.ack_grace_s)),
            ("--reset-timeout-s", Some(self.reset_timeout_s)),
            ("--state-timeout-ms", Some(self.state_timeout_ms * 1e-3)),
            ("--weight-staleness-s", self.weight_staleness_s),
        ] {
            if let Some(v) = v {
                if std::time::Duration::try_from_secs_f64(v).is_err() {
                    return bad(format!("{flag} must be a non-negative number of seconds, got {v}"));
                }
            }
        }
        if let Some(hz) = self.rate_hz {
            if !(hz.is_finite() && hz > 0.0) {
                return bad(format!("--rate-hz must be a positive number, got {hz}"));
            }
        }
        if let Err(e) = self.policy_limits.limits() {
            return bad(format!("--zeta-max / --policy-hidden / --max-version-jump: {e}"));
        }
        if let Some(p) = &self.port_pose {
            if !self.adapter.is_external_insertion() {
                return bad("--port-pose is for --adapter external-insertion or ros2-insertion (the in-process simulator has its own port)".into());
            }
            if !(p.len() == 6 && p.iter().all(|v| v.is_finite())) {
                return bad(format!("--port-pose must be 6 finite numbers x,y,z,a_z,a_y,a_x, got {p:?}"));
            }
        }
        if !(self.time_scale.is_finite() && self.time_scale > 0.0 && self.time_scale <= 100.0) {
            return bad(format!("--time-scale must be a number in (0, 100], got {}", self.time_scale));
        }
        if self.time_scale != 1.0 && !self.adapter.is_external_insertion() {
            return bad("--time-scale is for --adapter external-insertion (a controller whose clock runs faster than the wall's)".into());
        }
        if self.adapter.is_ros2() {
            let link = self.ros2.link(&self.agent_id);
            for topic in [&link.pose_topic, &link.wrench_topic, &link.target_topic] {
                if let Err(e) = link.resolve(topic) {
                    return bad(e.to_string());
                }
            }
            if let Err(e) = kgrl_ros2::rmw_zenoh::check_name("namespace", &link.namespace) {
                return bad(format!("--ros2-namespace: {e}"));
            }
            if let Err(e) = kgrl_ros2::rmw_zenoh::check_node_name(&link.node_name) {
                return bad(format!("--ros2-node-name: {e}"));
            }
            for (flag, frame) in
                [("--ros2-base-frame", &link.base_frame), ("--ros2-tool-frame", &link.tool_frame)]
            {
                if frame.is_empty() || frame.contains('\0') {
                    return bad(format!("{flag} must be a frame name, got {frame:?}"));
                }
            }
        }
        if self.adapter.is_insertion() {
            let mut params = crate::insertion::setup::InsertionPrimitiveParams::default();
            if let Err(e) = self.primitive.apply(&mut params).and_then(|()| self.rules.rules().map(|_| ())) {
                return bad(e.to_string());
            }
        } else {
            if self.primitive.any() {
                return bad("--lambda, --beta and --reg-covar are for the insertion's primitive (--adapter insertion or external-insertion)".into());
            }
            if self.rules.success_depth_mm.is_some()
                || self.rules.observation.is_some()
                || self.rules.force_weight.is_some()
            {
                return bad("--success-depth-mm, --observation and --force-weight are for the insertion (--adapter insertion or external-insertion)".into());
            }
            if self.align_estimates || self.estimates_from.is_some() || self.offsets_mm.is_some() {
                return bad("--align-estimates, --estimates-from and --offsets-mm are for the insertion (--adapter insertion or external-insertion)".into());
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Adapter {
    /// The thesis's 2-D simulation, in this process.
    Sim2d,
    /// A robot controller in its own process over Zenoh (`robot-agent point-mass` is the
    /// reference one); the 2-D scene's rules are judged on the poses it reports.
    External,
    /// The connector-insertion simulator (6-D, wrench, collisions), in this process.
    Insertion,
    /// The connector insertion over a 6-D robot controller with a force-torque sensor in its own
    /// process over Zenoh (`sim-arm`: the Franka Emika Panda in MuJoCo; or a real arm's
    /// controller): the insertion task judged on the poses and wrenches it reports, its
    /// collision reflexes the episodes' collisions. The port is `--port-pose` (default:
    /// `sim-arm`'s).
    ExternalInsertion,
    /// `external` over a ROS 2 robot's topics through rmw_zenoh (`--ros2-*`): the tool's
    /// `PoseStamped` in, `PoseStamped` targets out; the 2-D scene in the base's xy-plane.
    Ros2,
    /// `external-insertion` over a ROS 2 robot's topics (pose, `WrenchStamped` and target).
    Ros2Insertion,
}

impl Adapter {
    /// The insertion task runs over this adapter (its primitive, rules and estimates apply).
    pub fn is_insertion(self) -> bool {
        matches!(self, Self::Insertion | Self::ExternalInsertion | Self::Ros2Insertion)
    }

    /// A controller in its own process (`--robot-id`, `--state-timeout-ms`, `--reset-timeout-s`).
    pub fn is_external(self) -> bool {
        matches!(self, Self::External | Self::ExternalInsertion | Self::Ros2 | Self::Ros2Insertion)
    }

    /// The insertion over a 6-D controller in its own process (`external-insertion`,
    /// `ros2-insertion`).
    pub fn is_external_insertion(self) -> bool {
        matches!(self, Self::ExternalInsertion | Self::Ros2Insertion)
    }

    /// Over ROS 2 topics (`--ros2-*`).
    pub fn is_ros2(self) -> bool {
        matches!(self, Self::Ros2 | Self::Ros2Insertion)
    }
}

#[derive(clap::Args, Debug, Clone, serde::Serialize)]
pub struct RunSettings {
    /// A settings file: each key is one of these flags in snake_case (`rate_hz = 100`,
    /// `connect = ["tcp/10.0.0.2:7447"]`, `eval = true`) and becomes its default, so the flags
    /// given here still override it; unknown keys and bad values are refused by name. Every key:
    /// `deploy/configs/agent.toml`.
    #[arg(long, value_name = "FILE")]
    #[serde(skip)]
    pub settings: Option<PathBuf>,
    /// Hardware adapter.
    #[arg(long, value_enum, default_value = "sim2d")]
    pub adapter: Adapter,
    /// `external`: the controller's robot id.
    #[arg(long, default_value = "r0")]
    pub robot_id: String,
    /// `external`: a robot state older than this (ms) is a fault: the agent stops commanding.
    #[arg(long, default_value_t = 100.0)]
    pub state_timeout_ms: f64,
    /// `external`: longest wait for the robot to settle at the start pose, seconds.
    #[arg(long, default_value_t = 10.0)]
    pub reset_timeout_s: f64,
    /// Take the target estimate (frame of the observation) and, from the first one, the external
    /// covariance Σ_E from the vision host's pose-with-covariance of this object. Each episode
    /// waits for a fresh estimate from a newer frame than the previous episode's.
    #[arg(long)]
    pub target_object: Option<String>,
    /// Camera of `--target-object` (default: any camera).
    #[arg(long, requires = "target_object")]
    pub target_camera: Option<String>,
    /// An estimate older than this (seconds since it arrived) is not fresh.
    #[arg(long, default_value_t = 1.0)]
    pub target_max_age_s: f64,
    /// The frame the target estimates must be in (their `frame_id`); others are refused and
    /// counted. Default: `world` for `insertion`, `robot_base` otherwise (the vision host's
    /// default).
    #[arg(long)]
    pub target_frame: Option<String>,
    /// Largest offset of the vision host's clock ahead of this host's, seconds: an estimate
    /// stamped further in the future is refused (it would hold the agent's "newer frame" wait).
    #[arg(long, default_value_t = 5.0)]
    pub target_clock_skew_s: f64,
    /// With `--target-object`: Σ_E from the vision host's "estimate now" over this many new
    /// frames (their empirical covariance; the thesis's R2 takes 50) instead of the first
    /// estimate's own covariance.
    #[arg(long, requires = "target_object", value_parser = clap::value_parser!(u32).range(2..=10_000))]
    pub estimate_frames: Option<u32>,
    /// Longest wait for the `--estimate-frames` answer, seconds.
    #[arg(long, default_value_t = 60.0)]
    pub estimate_timeout_s: f64,
    /// `insertion` with `--estimate-frames`: the thesis's R2 bias correction. The mean of those
    /// frames is aligned to the simulator's true target (a translation) and every episode's
    /// estimate is corrected by the same translation.
    #[arg(long, requires = "estimate_frames")]
    pub align_estimates: bool,
    /// `insertion`: replay the per-episode target estimates of an earlier run (its
    /// `episodes.csv`, agent a0): episode k uses row k's `estimate_x,y,z`. The thesis trains
    /// KGRL on the estimates EU-KGRL logged in R2.
    #[arg(long, value_name = "CSV", conflicts_with_all = ["target_object", "offsets_mm"])]
    pub estimates_from: Option<PathBuf>,
    /// External covariance Σ_E, row-major 2×2 in m² (`xx,xy,yx,yy`); default: the simulation's
    /// Σ_g (thesis). `insertion`: 6 numbers (diagonal) or 36 (6×6), world frame, m² and rad²
    /// (default: the thesis's Σ̃_g). Must be symmetric positive definite. `--target-object`
    /// overrides it.
    #[arg(long, value_delimiter = ',', conflicts_with = "target_object")]
    pub sigma_e: Option<Vec<f64>>,
    /// Fit the primitive on these demonstrations instead of the committed ones: a folder's
    /// `demo_*.csv` (as `robot-agent record` writes them) or files (`.csv`, `.json`, `.npy`,
    /// `.npz`).
    #[arg(long, value_name = "DIR|FILE", num_args = 1..)]
    pub demos: Vec<PathBuf>,
    /// `insertion`: the estimates of the target cycle through these offsets along the world x
    /// (mm), one per episode (default: the thesis's R1 cycle 0,1,-1,2,-2). Ignored with
    /// `--target-object`.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub offsets_mm: Option<Vec<f64>>,
    /// `external-insertion`: the true target (the port) in the robot's base frame,
    /// `x,y,z,a_z,a_y,a_x` (m, rad; the port's `z` out of the port). On a real robot it is taught
    /// once; default: the port of `sim-arm`'s MuJoCo scene.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, num_args = 6, value_name = "POSE")]
    pub port_pose: Option<Vec<f64>>,
    /// `external-insertion`: the controller's clock runs this many times the wall clock (a
    /// simulator paced faster than real time, `sim-arm run --time-scale`). The loop's wall rate
    /// and the reset's approach speeds are multiplied by it, so that in the controller's time the
    /// agent runs exactly as at 1 (`--rate-hz` is in the controller's time). A real robot: 1.
    /// Above 1 it is checked against the controller's reported clock before the first reset moves
    /// the arm, which is refused by name when the clock runs more than 1.5× slower
    /// (`kgrl_robot_agent::external::CLOCK_TOLERANCE`): a real arm is never driven faster.
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// EU-KGRL switch index t_s (thesis: 284 for the simulation, 200 for the insertion).
    #[arg(long)]
    pub t_s: Option<usize>,
    /// EU-KGRL covariance modifier C_mod (thesis: 40).
    #[arg(long)]
    pub c_mod: Option<f64>,
    #[command(flatten)]
    #[serde(flatten)]
    pub primitive: crate::insertion::overrides::PrimitiveOverrides,
    #[command(flatten)]
    #[serde(flatten)]
    pub rules: crate::insertion::overrides::RuleOverrides,
    /// kgrl | eu-kgrl | eu-kgrl-corrected | residual | residual-constrained
    #[arg(long, default_value = "eu-kgrl")]
    #[serde(serialize_with = "by_name")]
    pub method: kgrl_protocol::Method,
    /// Episodes to run.
    #[arg(long, default_value_t = 250)]
    pub episodes: u64,
    /// Seed of the goals (simulation) and of the exploration noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// This agent's id (a key chunk).
    #[arg(long, default_value = "a0")]
    pub agent_id: String,
    /// Act deterministically (`tanh(mean)`) instead of sampling.
    #[arg(long)]
    pub eval: bool,
    #[command(flatten)]
    #[serde(flatten)]
    pub policy_limits: PolicyLimitSettings,
    #[command(flatten)]
    #[serde(flatten)]
    pub ros2: Ros2Settings,
    /// Run the control loop at this fixed rate (Hz, deadline misses counted) instead of as fast
    /// as possible (`external` default: 100 Hz).
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// Transitions per published batch.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Fall back to ζ = 0 after this many seconds without fresh weights (once weights came).
    #[arg(long)]
    pub weight_staleness_s: Option<f64>,
    /// Wait this long at the end for the learner to acknowledge every transition.
    #[arg(long, default_value_t = 10.0)]
    pub ack_grace_s: f64,
    /// Transitions kept for resending: everything the learner has not yet checkpointed, so that
    /// none is lost when the learner crashes and resumes. Over this bound the oldest is dropped
    /// (counted in the status's `dropped_transitions`; the learner counts it lost).
    #[arg(long, default_value_t = 1 << 20, value_parser = clap::value_parser!(u64).range(1..))]
    pub resend_capacity: u64,
    /// Do not wait for the learner between episodes. By default an agent whose learner is alive
    /// (liveliness) starts an episode only once training has caught up with every transition it
    /// sent and it holds the weights published then (SB3's collect-then-train schedule, with the
    /// policy changing only at episode boundaries).
    #[arg(long)]
    pub free_running: bool,
    /// Longest wait for the learner between two episodes; then the episode starts anyway
    /// (logged and counted).
    #[arg(long, default_value_t = 300.0)]
    pub lockstep_timeout_s: f64,
    /// Publish every N-th control step as an `AgentState` for viewers (0 = none).
    #[arg(long, default_value_t = 1)]
    pub state_every: u32,
    /// Period of the `AgentStatus` messages, seconds.
    #[arg(long, default_value_t = 1.0)]
    pub status_every_s: f64,
    /// Do not run episodes until an operator's `Start` command arrives (`kgrl operator`).
    #[arg(long)]
    pub wait_for_start: bool,
    #[command(flatten)]
    #[serde(flatten)]
    pub net: kgrl_session::ConnectArgs,
}

/// Where a ROS 2 robot's topics are (`--adapter ros2 | ros2-insertion`; see
/// `kgrl_robot_agent::external::ros2`).
#[derive(clap::Args, Debug, Clone, serde::Serialize)]
pub struct Ros2Settings {
    /// `ros2`: the ROS domain id (`ROS_DOMAIN_ID`).
    #[arg(long, default_value_t = 0)]
    pub ros2_domain_id: u32,
    /// `ros2`: the namespace that relative topic names resolve in (`/panda`).
    #[arg(long, default_value = "/")]
    pub ros2_namespace: String,
    /// `ros2`: this agent's node name in the ROS graph (default: `kgrl_agent_<agent id>`).
    #[arg(long)]
    pub ros2_node_name: Option<String>,
    /// `ros2`: the tool's measured pose (`geometry_msgs/PoseStamped` in `--ros2-base-frame`).
    #[arg(long, default_value = "current_pose")]
    pub ros2_pose_topic: String,
    /// `ros2-insertion`: the tool's measured wrench (`geometry_msgs/WrenchStamped` in
    /// `--ros2-tool-frame`).
    #[arg(long, default_value = "ft_sensor_wrench")]
    pub ros2_wrench_topic: String,
    /// `ros2`: the controller's target (`geometry_msgs/PoseStamped`; `cartesian_controllers`'
    /// name).
    #[arg(long, default_value = "target_frame")]
    pub ros2_target_topic: String,
    /// `ros2`: the robot's base frame: the poses' `frame_id`, both ways.
    #[arg(long, default_value = "base_link")]
    pub ros2_base_frame: String,
    /// `ros2-insertion`: the tool frame (of the measured pose) the wrench must be in.
    #[arg(long, default_value = "tool0")]
    pub ros2_tool_frame: String,
    /// `ros2`: reliability of the target publisher and the subscriptions: reliable or
    /// best-effort.
    #[arg(long, default_value = "reliable")]
    pub ros2_reliability: Ros2Reliability,
    /// `ros2`: keep-last depth of the target publisher and the subscriptions.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..))]
    pub ros2_depth: u32,
}

/// ROS 2 QoS reliability.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Ros2Reliability {
    Reliable,
    BestEffort,
}

impl Ros2Settings {
    /// The link these settings give the agent `agent_id`.
    pub fn link(&self, agent_id: &str) -> crate::external::Ros2Link {
        let mut link = crate::external::Ros2Link::new(
            self.ros2_node_name
                .clone()
                .unwrap_or_else(|| format!("kgrl_agent_{}", kgrl_ros2::rmw_zenoh::ros_token(agent_id))),
        );
        link.domain_id = self.ros2_domain_id;
        link.namespace = self.ros2_namespace.clone();
        link.pose_topic = self.ros2_pose_topic.clone();
        link.wrench_topic = self.ros2_wrench_topic.clone();
        link.target_topic = self.ros2_target_topic.clone();
        link.base_frame = self.ros2_base_frame.clone();
        link.tool_frame = self.ros2_tool_frame.clone();
        link.qos = kgrl_ros2::rmw_zenoh::PublisherQos {
            reliable: self.ros2_reliability == Ros2Reliability::Reliable,
            transient_local: false,
            depth: self.ros2_depth,
        };
        link
    }
}

/// The agent's own bounds on its policy, whatever a weights message says.
#[derive(clap::Args, Debug, Clone, serde::Serialize)]
pub struct PolicyLimitSettings {
    /// Largest |ζ_i| the control loop commands, in (0, 1]: every action is clamped to
    /// [−B, B]^d on the control thread (1: the method's exploration bound S_r · unit ball).
    #[arg(long, default_value_t = 1.0)]
    pub zeta_max: f64,
    /// The learner's actor's hidden widths (e.g. `256,256`): weights of another architecture
    /// are refused by name. Default: any within the protocol's limits.
    #[arg(long, value_delimiter = ',')]
    pub policy_hidden: Option<Vec<u32>>,
    /// Weights whose version is more than this past the version in use are refused (a forged
    /// far-future version would lock out every later learner update).
    #[arg(long, default_value_t = crate::policy::PolicyLimits::DEFAULT_MAX_VERSION_JUMP)]
    pub max_version_jump: u64,
}

impl PolicyLimitSettings {
    /// The limits these settings give; a bound out of range is an error naming it.
    pub fn limits(&self) -> Result<crate::policy::PolicyLimits, crate::policy::LimitsError> {
        crate::policy::PolicyLimits::new(self.zeta_max, self.policy_hidden.clone(), self.max_version_jump)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn argv(a: &[&str]) -> Vec<OsString> {
        std::iter::once("robot-agent").chain(a.iter().copied()).map(OsString::from).collect()
    }

    #[test]
    fn the_settings_flag_is_found_in_either_spelling_and_only_for_run() {
        assert_eq!(
            settings_path(&argv(&["run", "--seed", "1", "--settings", "a.toml"])),
            Some("a.toml".into())
        );
        assert_eq!(settings_path(&argv(&["run", "--settings=b.toml"])), Some("b.toml".into()));
        assert_eq!(settings_path(&argv(&["record", "--settings", "a.toml"])), None);
        assert_eq!(settings_path(&argv(&["run", "--seed", "1"])), None);
    }

    #[test]
    fn the_defaults_write_no_key() {
        assert!(RunSettings::default().to_table().unwrap().is_empty());
    }

    /// Every kind of value (enums, options, lists, booleans, flattened groups, floats that print
    /// long) is written in a spelling that `run`'s parser reads back to the same settings.
    #[test]
    fn settings_written_read_back_equal() {
        let mut s = RunSettings {
            adapter: Adapter::Insertion,
            method: kgrl_protocol::Method::ResidualConstrained,
            seed: 7,
            episodes: 3,
            eval: true,
            free_running: true,
            sigma_e: Some(vec![1e-6, 2.5e-7, 0.1 + 0.2]),
            offsets_mm: Some(vec![-1.5, 0.0, 2.0]),
            port_pose: Some(vec![0.45, -0.0, 0.3, -1.25, 1e-9, 0.0]),
            demos: vec!["a/b.csv".into(), "c".into()],
            rate_hz: Some(123.456789012345),
            time_scale: 2.5,
            ..Default::default()
        };
        s.primitive.lambda = Some(1e4);
        s.primitive.reg_covar = Some(1e-8);
        s.rules.observation = Some(crate::insertion::ObservationScaling::Coarse);
        s.policy_limits.zeta_max = 0.25;
        s.policy_limits.policy_hidden = Some(vec![64, 32]);
        s.net.connect = vec!["tcp/127.0.0.1:7447".into(), "tcp/127.0.0.1:7448".into()];
        s.net.mode = Some(kgrl_session::Mode::Client);
        s.net.prefix = "kgrl/x".into();
        s.net.no_shared_memory = true;
        s.net.security.identity = Some("agent-a0".into());
        s.estimates_from = Some("/tmp/episodes.csv".into());
        let table = s.to_table().unwrap();
        assert_eq!(table.get("method"), Some(&toml::Value::String("residual-constrained".into())));
        assert_eq!(table.get("adapter"), Some(&toml::Value::String("insertion".into())));
        assert_eq!(table.get("observation"), Some(&toml::Value::String("coarse".into())));
        assert_eq!(table.get("mode"), Some(&toml::Value::String("client".into())));
        assert!(!table.contains_key("batch"), "a default is not written: {table:?}");
        let back = RunSettings::from_table(&table, "test").unwrap();
        assert_eq!(back.to_table().unwrap(), table);
        assert_eq!(back.sigma_e, s.sigma_e);
        assert_eq!(back.rate_hz, s.rate_hz);
        assert_eq!(back.method, s.method);
        assert_eq!(back.net.connect, s.net.connect);
        assert_eq!(back.policy_limits.policy_hidden, s.policy_limits.policy_hidden);
        // And through a file.
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("agent.toml");
        s.write_file(&file, "written by a test").unwrap();
        assert!(std::fs::read_to_string(&file).unwrap().starts_with("# written by a test\n"));
        assert!(RunSettings::from_file(&file).unwrap() == s);
    }

    #[test]
    fn bad_tables_are_refused_by_name() {
        let t = |text: &str| {
            RunSettings::from_table(&toml::from_str(text).unwrap(), "f.toml").unwrap_err().to_string()
        };
        assert!(t("rate = 5").contains("f.toml: unknown key `rate`"));
        assert!(t("seed = [1, 2]").contains("`seed` takes one value, not a list"));
        assert!(t("episodes = \"many\"").contains("'many' for '--episodes"));
        assert!(t("method = \"ppo\"").contains("ppo"));
    }

    #[test]
    fn checks_name_the_flag() {
        let check = |f: &dyn Fn(&mut RunSettings)| {
            let mut s = RunSettings::default();
            f(&mut s);
            s.check().unwrap_err().to_string()
        };
        assert!(check(&|s| s.agent_id = "a/b".into()).contains("--agent-id"));
        assert!(check(&|s| s.batch = 0).contains("--batch"));
        assert!(check(&|s| s.rate_hz = Some(f64::NAN)).contains("--rate-hz"));
        assert!(check(&|s| s.lockstep_timeout_s = -1.0).contains("--lockstep-timeout-s"));
        assert!(check(&|s| s.policy_limits.zeta_max = 2.0).contains("--zeta-max"));
        assert!(check(&|s| s.primitive.beta = Some(1.0)).contains("--adapter insertion"));
        assert!(check(&|s| s.offsets_mm = Some(vec![1.0])).contains("--offsets-mm"));
        assert!(check(&|s| s.port_pose = Some(vec![0.0; 6])).contains("--port-pose is for"));
        assert!(check(&|s| {
            s.adapter = Adapter::ExternalInsertion;
            s.port_pose = Some(vec![0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0])
        })
        .contains("--port-pose must be 6 finite"));
        assert!(check(&|s| s.time_scale = 3.0).contains("--time-scale is for --adapter external-insertion"));
        for bad in [0.0, -1.0, f64::INFINITY, f64::NAN, 1000.0] {
            assert!(check(&|s| {
                s.adapter = Adapter::ExternalInsertion;
                s.time_scale = bad
            })
            .contains("--time-scale must be a number in (0, 100]"));
        }
        assert!(check(&|s| {
            s.adapter = Adapter::Insertion;
            s.primitive.lambda = Some(-1.0)
        })
        .contains("--lambda"));
        RunSettings::default().check().unwrap();
    }
}
