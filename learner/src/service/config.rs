//! The learner service's settings file (`--settings FILE`, TOML).
//!
//! Every key is optional; an empty file (or no file) runs the thesis's 2-D simulation: obs 2,
//! act 2 (ζ ∈ [−1, 1]²), TQC with [`TqcConfig::thesis_sim`]. See `deploy/configs/learner.toml`
//! for a commented example.
//!
//! ```toml
//! metrics_every_seconds = 1.0   # LearnerMetrics period
//! queue_capacity = 8192         # transition batches waiting for the training thread
//! updates_per_loop = 8          # gradient steps per loop (the queue is drained after each)
//! sender_id = "learner"         # header sender of every message the service publishes
//!
//! [env]                         # what the agents send
//! obs_dim = 2
//! act_dim = 2
//! action_low = [-1.0, -1.0]     # default: −1 per action dimension
//! action_high = [1.0, 1.0]      # default: +1 per action dimension
//! time_limit = "bootstrap"      # or "terminal": an episode cut at the horizon ends the target
//! reward_limit = 1e6            # |reward| above this (per transition, and manual rewards) is refused
//! observation_limit = 1e6       # |observation entry| above this is refused
//! max_agents = 256              # agents the learner follows; a batch from one more is refused
//!
//! [tqc]                         # TqcConfig fields; missing ones come from the preset
//! preset = "thesis-sim"         # "thesis-sim" (default), "thesis-robot" or "sb3"
//! learning_starts = 100
//!
//! [publish]                     # PolicyWeights: whichever comes first (0 = that trigger off)
//! every_updates = 256
//! every_seconds = 2.0
//!
//! [checkpoint]
//! dir = "checkpoints/learner"
//! every_updates = 10000         # 0 = only on shutdown
//! keep_last = 3
//! ```

use std::path::{Path, PathBuf};

/// A learner setting refused, by its key (`[env] obs_dim`, `[tqc] gamma`, …), or a settings file
/// that cannot be read or parsed.
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    /// A value breaks its rule (the message names the key and the rule).
    #[error("{0}")]
    Invalid(String),
    /// The TOML does not parse, or a key is unknown or of the wrong type.
    #[error("{context}: {message}")]
    Toml { context: &'static str, message: String },
    #[error("reading {path}: {source}")]
    Read { path: std::path::PathBuf, source: std::io::Error },
    /// One of the above in the settings file at `path`.
    #[error("settings file {}: {source}", path.display())]
    File { path: std::path::PathBuf, source: Box<SettingsError> },
}

/// Returns `Err(SettingsError::Invalid(format!(…)))` unless `$cond` holds.
macro_rules! ensure {
    ($cond:expr, $($fmt:tt)+) => {
        let holds: bool = $cond;
        if !holds {
            return Err(SettingsError::Invalid(format!($($fmt)+)));
        }
    };
}
use serde::Deserialize;

use crate::config::TqcConfig;
use crate::learner::{EnvSpec, TimeLimit};

/// `[env]`: the dimensions and action bounds of the agents' environment.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvSettings {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Box lower bounds (default −1 per dimension).
    pub action_low: Option<Vec<f32>>,
    /// Box upper bounds (default +1 per dimension).
    pub action_high: Option<Vec<f32>>,
    /// `"bootstrap"` (default, sb3's time-limit handling) or `"terminal"`: whether the TQC
    /// target bootstraps past an episode cut at the horizon ([`TimeLimit`]).
    pub time_limit: TimeLimit,
    /// Largest |reward| of a transition (and of an operator's manual reward); a batch with a
    /// larger one is refused by name. A finite reward of 1e30 would train the critic into NaN.
    pub reward_limit: f32,
    /// Largest |entry| of an observation; a batch with a larger one is refused by name.
    pub observation_limit: f32,
    /// Most agents the learner follows (its per-agent table is bounded); a batch from another
    /// agent once this many are known is refused.
    pub max_agents: usize,
}

impl Default for EnvSettings {
    fn default() -> Self {
        EnvSettings {
            obs_dim: 2,
            act_dim: 2,
            action_low: None,
            action_high: None,
            time_limit: TimeLimit::Bootstrap,
            reward_limit: 1e6,
            observation_limit: 1e6,
            max_agents: 256,
        }
    }
}

impl EnvSettings {
    /// What a received transition is held to beyond its shape ([`super::ingest::screen`]).
    pub fn input_limits(&self) -> Result<InputLimits, SettingsError> {
        for (name, v) in [("reward_limit", self.reward_limit), ("observation_limit", self.observation_limit)]
        {
            ensure!(v.is_finite() && v > 0.0, "[env] {name} must be a positive finite number, got {v}");
        }
        ensure!(self.max_agents > 0, "[env] max_agents must be >= 1");
        Ok(InputLimits {
            reward: self.reward_limit,
            observation: self.observation_limit,
            max_agents: self.max_agents,
        })
    }

    pub fn spec(&self) -> Result<EnvSpec, SettingsError> {
        ensure!(self.obs_dim > 0 && self.act_dim > 0, "[env] obs_dim and act_dim must be >= 1");
        let low = self.action_low.clone().unwrap_or_else(|| vec![-1.0; self.act_dim]);
        let high = self.action_high.clone().unwrap_or_else(|| vec![1.0; self.act_dim]);
        ensure!(
            low.len() == self.act_dim && high.len() == self.act_dim,
            "[env] action_low/action_high need act_dim = {} entries",
            self.act_dim
        );
        ensure!(
            low.iter().zip(&high).all(|(l, h)| l.is_finite() && h.is_finite() && l < h),
            "[env] every action_low must be finite and below its action_high"
        );
        // The weights carry the box, and a robot agent takes no other than the null-space
        // action's (it owns its bounds): any other would make every agent refuse every push.
        ensure!(
            low.iter().all(|&l| l == -1.0) && high.iter().all(|&h| h == 1.0),
            "[env] action_low/action_high must be -1/+1: robot agents act in [-1, 1] (the null-space \
             action ζ, scaled by their own --zeta-max) and refuse weights with another box"
        );
        Ok(EnvSpec {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            action_low: low,
            action_high: high,
            time_limit: self.time_limit,
        })
    }
}

/// Range limits on received transitions and manual rewards (`[env] reward_limit`,
/// `observation_limit`, `max_agents`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputLimits {
    pub reward: f32,
    pub observation: f32,
    pub max_agents: usize,
}

impl Default for InputLimits {
    fn default() -> Self {
        let d = EnvSettings::default();
        InputLimits { reward: d.reward_limit, observation: d.observation_limit, max_agents: d.max_agents }
    }
}

/// `[publish]`: when to publish policy weights (after the first gradient steps, then whenever
/// either trigger fires).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PublishSettings {
    /// Publish after this many gradient steps since the last publication (0 = off).
    pub every_updates: u64,
    /// Publish when this many seconds passed since the last publication and there were new
    /// gradient steps (0 = off).
    pub every_seconds: f64,
}

impl Default for PublishSettings {
    fn default() -> Self {
        PublishSettings { every_updates: 256, every_seconds: 2.0 }
    }
}

/// `[checkpoint]`: where and how often to save.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CheckpointSettings {
    /// Directory of `ckpt-<seq>.kgrl` files (relative paths: to the working directory).
    pub dir: PathBuf,
    /// Save after this many gradient steps since the last save (0 = only on shutdown; the
    /// agents then keep every transition for resending until that final checkpoint).
    pub every_updates: u64,
    /// Checkpoints kept (older ones are deleted).
    pub keep_last: usize,
}

impl Default for CheckpointSettings {
    fn default() -> Self {
        CheckpointSettings { dir: PathBuf::from("checkpoints/learner"), every_updates: 10_000, keep_last: 3 }
    }
}

/// The whole settings file.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceConfig {
    pub env: EnvSettings,
    pub tqc: TqcConfig,
    pub publish: PublishSettings,
    pub checkpoint: CheckpointSettings,
    /// Period of `LearnerMetrics` (and of the progress line), seconds.
    pub metrics_every_seconds: f64,
    /// Batches that may wait for the training thread; a batch arriving at a full queue is
    /// dropped unacknowledged (the agent resends it, and every batch after it with it:
    /// go-back-N). Deep enough for 8 agents on 2 cores, where one gradient step can take 0.6 s
    /// (BENCHMARKS.md, "Fleet"). A batch of 64 sim2d transitions is roughly 16 kB in memory
    /// (an estimate from the field sizes), so a full queue holds about 130 MB.
    pub queue_capacity: usize,
    /// Gradient steps the training thread runs per loop, between two looks at operator commands,
    /// publishing and checkpointing (the queue is drained after every step).
    pub updates_per_loop: u64,
    /// `Header::sender` of the service's messages.
    pub sender_id: String,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            env: EnvSettings::default(),
            tqc: TqcConfig::thesis_sim(),
            publish: PublishSettings::default(),
            checkpoint: CheckpointSettings::default(),
            metrics_every_seconds: 1.0,
            queue_capacity: 8192,
            updates_per_loop: 8,
            sender_id: "learner".into(),
        }
    }
}

/// The file as written, before the `[tqc]` table is laid over its preset.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    #[serde(default)]
    env: EnvSettings,
    #[serde(default)]
    tqc: Option<toml::Table>,
    #[serde(default)]
    publish: PublishSettings,
    #[serde(default)]
    checkpoint: CheckpointSettings,
    metrics_every_seconds: Option<f64>,
    queue_capacity: Option<usize>,
    updates_per_loop: Option<u64>,
    sender_id: Option<String>,
}

/// The `[tqc] preset` names.
pub fn tqc_preset(name: &str) -> Result<TqcConfig, SettingsError> {
    Ok(match name {
        "thesis-sim" | "thesis_sim" => TqcConfig::thesis_sim(),
        "thesis-robot" | "thesis_robot" => TqcConfig::thesis_robot(),
        "sb3" | "default" => TqcConfig::default(),
        other => {
            return Err(SettingsError::Invalid(format!(
                "[tqc] preset `{other}`: expected \"thesis-sim\", \"thesis-robot\" or \"sb3\""
            )))
        }
    })
}

/// `[tqc]`: the preset's fields, overridden by the keys the table sets.
fn tqc_from_table(table: Option<toml::Table>) -> Result<TqcConfig, SettingsError> {
    let Some(mut table) = table else {
        return Ok(TqcConfig::thesis_sim());
    };
    let preset = match table.remove("preset") {
        None => TqcConfig::thesis_sim(),
        Some(toml::Value::String(s)) => tqc_preset(&s)?,
        Some(v) => return Err(SettingsError::Invalid(format!("[tqc] preset must be a string, got {v}"))),
    };
    let mut merged = toml::Table::try_from(&preset).map_err(|e| SettingsError::Toml {
        context: "serialising the [tqc] preset",
        message: e.to_string(),
    })?;
    merged.extend(table);
    let cfg: TqcConfig = merged
        .try_into()
        .map_err(|e: toml::de::Error| SettingsError::Toml { context: "[tqc]", message: e.to_string() })?;
    Ok(cfg)
}

impl ServiceConfig {
    /// The settings `text` gives (every key checked: [`ServiceConfig::validate`]).
    pub fn from_toml(text: &str) -> Result<Self, SettingsError> {
        let raw: RawConfig = toml::from_str(text)
            .map_err(|e| SettingsError::Toml { context: "learner settings", message: e.to_string() })?;
        let d = ServiceConfig::default();
        let cfg = ServiceConfig {
            env: raw.env,
            tqc: tqc_from_table(raw.tqc)?,
            publish: raw.publish,
            checkpoint: raw.checkpoint,
            metrics_every_seconds: raw.metrics_every_seconds.unwrap_or(d.metrics_every_seconds),
            queue_capacity: raw.queue_capacity.unwrap_or(d.queue_capacity),
            updates_per_loop: raw.updates_per_loop.unwrap_or(d.updates_per_loop),
            sender_id: raw.sender_id.unwrap_or(d.sender_id),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The settings of the file at `path` ([`ServiceConfig::from_toml`]).
    pub fn from_file(path: &Path) -> Result<Self, SettingsError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| SettingsError::Read { path: path.to_path_buf(), source })?;
        Self::from_toml(&text)
            .map_err(|e| SettingsError::File { path: path.to_path_buf(), source: Box::new(e) })
    }

    /// Checks every setting; the error names the key and its rule.
    pub fn validate(&self) -> Result<(), SettingsError> {
        self.env.spec()?;
        self.env.input_limits()?;
        self.tqc.validate().map_err(|e| SettingsError::Invalid(format!("[tqc] {e}")))?;
        ensure!(
            self.metrics_every_seconds.is_finite() && self.metrics_every_seconds > 0.0,
            "metrics_every_seconds must be > 0"
        );
        ensure!(
            self.publish.every_seconds.is_finite() && self.publish.every_seconds >= 0.0,
            "[publish] every_seconds must be >= 0"
        );
        ensure!(
            self.publish.every_updates > 0 || self.publish.every_seconds > 0.0,
            "[publish] needs every_updates or every_seconds"
        );
        ensure!(self.checkpoint.keep_last >= 1, "[checkpoint] keep_last must be >= 1");
        ensure!(self.queue_capacity >= 1, "queue_capacity must be >= 1");
        ensure!(self.updates_per_loop >= 1, "updates_per_loop must be >= 1");
        kgrl_protocol::keys::check_id(&self.sender_id)
            .map_err(|e| SettingsError::Invalid(format!("sender_id: {e}")))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::EntCoef;

    #[test]
    fn empty_file_is_the_thesis_simulation() {
        let c = ServiceConfig::from_toml("").unwrap();
        assert_eq!(c, ServiceConfig::default());
        assert_eq!(c.tqc, TqcConfig::thesis_sim());
        let spec = c.env.spec().unwrap();
        assert_eq!((spec.obs_dim, spec.act_dim), (2, 2));
        assert_eq!(spec.action_low, vec![-1.0, -1.0]);
    }

    #[test]
    fn the_committed_insertion_settings_are_the_thesis_robot_on_19_by_6() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/configs/learner-insertion.toml");
        let c = ServiceConfig::from_file(Path::new(path)).unwrap();
        assert_eq!(c.tqc, TqcConfig::thesis_robot());
        let spec = c.env.spec().unwrap();
        assert_eq!((spec.obs_dim, spec.act_dim), (19, 6));
        assert_eq!(spec.action_low, vec![-1.0; 6]);
        assert_eq!(spec.time_limit, TimeLimit::Bootstrap, "method.md §15.8: truncations bootstrap");
    }

    #[test]
    fn the_committed_terminal_insertion_settings_differ_only_in_the_time_limit() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/configs/");
        let base = ServiceConfig::from_file(&Path::new(dir).join("learner-insertion.toml")).unwrap();
        let mut terminal =
            ServiceConfig::from_file(&Path::new(dir).join("learner-insertion-terminal.toml")).unwrap();
        assert_eq!(terminal.env.spec().unwrap().time_limit, TimeLimit::Terminal);
        terminal.env.time_limit = TimeLimit::Bootstrap;
        assert_eq!(terminal, base);
    }

    #[test]
    fn the_time_limit_is_bootstrap_unless_set_and_a_bad_value_is_named() {
        assert_eq!(
            ServiceConfig::from_toml("").unwrap().env.spec().unwrap().time_limit,
            TimeLimit::Bootstrap
        );
        let t = ServiceConfig::from_toml(
            "[env]
time_limit = \"terminal\"\n",
        )
        .unwrap();
        assert_eq!(t.env.spec().unwrap().time_limit, TimeLimit::Terminal);
        let err = format!(
            "{:#}",
            ServiceConfig::from_toml(
                "[env]
time_limit = \"sometimes\"\n"
            )
            .unwrap_err()
        );
        assert!(err.contains("sometimes") && err.contains("bootstrap"), "{err}");
        // A checkpoint header written before the field existed reads as what it trained with.
        let old: EnvSpec = serde_json::from_str(
            r#"{"obs_dim":2,"act_dim":2,"action_low":[-1.0,-1.0],"action_high":[1.0,1.0]}"#,
        )
        .unwrap();
        assert_eq!(old, EnvSpec::unit_box(2, 2));
    }

    #[test]
    fn tqc_keys_override_the_preset() {
        let c = ServiceConfig::from_toml(
            "[tqc]\nlearning_starts = 50\nbatch_size = 32\nthreads = 1\n[publish]\nevery_updates = 16\n",
        )
        .unwrap();
        let want =
            TqcConfig { learning_starts: 50, batch_size: 32, threads: Some(1), ..TqcConfig::thesis_sim() };
        assert_eq!(c.tqc, want);
        assert_eq!(c.publish.every_updates, 16);
        assert_eq!(c.publish.every_seconds, 2.0);

        let r = ServiceConfig::from_toml("[tqc]\npreset = \"thesis-robot\"\ngamma = 0.9\n").unwrap();
        assert_eq!(r.tqc.ent_coef, EntCoef::Auto { init: 0.1 });
        assert_eq!(r.tqc.gamma, 0.9);
        let s = ServiceConfig::from_toml("[tqc]\npreset = \"sb3\"\n").unwrap();
        assert_eq!(s.tqc, TqcConfig::default());
    }

    #[test]
    fn the_sample_file_is_the_defaults() {
        let sample = include_str!("../../../deploy/configs/learner.toml");
        let mut c = ServiceConfig::from_toml(sample).unwrap();
        let d = ServiceConfig::default();
        // The file spells out the bounds the defaults leave implicit.
        assert_eq!(c.env.spec().unwrap(), d.env.spec().unwrap());
        c.env = d.env.clone();
        assert_eq!(c, d);
    }

    #[test]
    fn bad_settings_are_refused() {
        for bad in [
            "[tqc]\nno_such_key = 1\n",
            "[tqc]\npreset = \"nope\"\n",
            "[env]\nact_dim = 3\naction_low = [-1.0]\n",
            "[env]\nobs_dim = 0\n",
            "[publish]\nevery_updates = 0\nevery_seconds = 0.0\n",
            "unknown = 3\n",
            "[checkpoint]\nkeep_last = 0\n",
            "metrics_every_seconds = 0.0\n",
            "[env]\nreward_limit = 0.0\n",
            "[env]\nobservation_limit = inf\n",
            "[env]\nmax_agents = 0\n",
        ] {
            assert!(ServiceConfig::from_toml(bad).is_err(), "{bad}");
        }
        // Another action box: every agent would refuse every push.
        let e = ServiceConfig::from_toml("[env]\naction_low = [-2.0, -2.0]\naction_high = [2.0, 2.0]\n");
        assert!(format!("{:#}", e.unwrap_err()).contains("robot agents act in [-1, 1]"));
    }
}
