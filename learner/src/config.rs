//! TQC hyper-parameters with sb3-contrib defaults (method.md §12) and the thesis presets.
//!
//! Everything is plain serde so that a `[tqc]` table in a TOML file maps onto [`TqcConfig`]
//! directly; missing keys take the sb3-contrib default.
//!
//! `ent_coef` accepts the same spellings as sb3: `"auto"` (learned, initial value 1.0),
//! `"auto_<init>"` (learned, initial value `<init>`) or a number (fixed, not learned).
//! `target_entropy` accepts `"auto"` (= −dim(A)) or a number.

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::str::FromStr;

/// Entropy coefficient α setting.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EntCoef {
    /// Learned on log α with Adam, starting from `init` (sb3 `"auto"` = `"auto_1.0"`).
    Auto { init: f64 },
    /// Fixed value; no optimiser for α.
    Fixed(f64),
}

impl EntCoef {
    /// The value α starts from (learned or fixed).
    pub fn initial_value(&self) -> f64 {
        match *self {
            EntCoef::Auto { init } => init,
            EntCoef::Fixed(v) => v,
        }
    }

    pub fn is_learned(&self) -> bool {
        matches!(self, EntCoef::Auto { .. })
    }
}

impl FromStr for EntCoef {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s == "auto" {
            return Ok(EntCoef::Auto { init: 1.0 });
        }
        if let Some(init) = s.strip_prefix("auto_") {
            let init: f64 = init.parse().map_err(|e| format!("ent_coef {s:?}: bad initial value: {e}"))?;
            if !(init > 0.0 && init.is_finite()) {
                return Err(format!("ent_coef {s:?}: initial value must be > 0"));
            }
            return Ok(EntCoef::Auto { init });
        }
        let v: f64 = s
            .parse()
            .map_err(|_| format!("ent_coef {s:?}: expected \"auto\", \"auto_<init>\" or a number"))?;
        if !(v >= 0.0 && v.is_finite()) {
            return Err(format!("ent_coef {s:?}: fixed value must be >= 0"));
        }
        Ok(EntCoef::Fixed(v))
    }
}

impl fmt::Display for EntCoef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            EntCoef::Auto { init: 1.0 } => write!(f, "auto"),
            EntCoef::Auto { init } => write!(f, "auto_{init}"),
            EntCoef::Fixed(v) => write!(f, "{v}"),
        }
    }
}

/// `"auto"` or a number, in TOML / JSON.
#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum StrOrNum {
    Str(String),
    Num(f64),
}

impl Serialize for EntCoef {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match *self {
            EntCoef::Fixed(v) => s.serialize_f64(v),
            _ => s.serialize_str(&self.to_string()),
        }
    }
}

impl<'de> Deserialize<'de> for EntCoef {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match StrOrNum::deserialize(d)? {
            StrOrNum::Str(s) => s.parse().map_err(serde::de::Error::custom),
            StrOrNum::Num(v) => format!("{v}").parse().map_err(serde::de::Error::custom),
        }
    }
}

/// Target entropy H̄ for the α loss.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TargetEntropy {
    /// −dim(A), the sb3 default.
    Auto,
    Value(f64),
}

impl TargetEntropy {
    pub fn resolve(&self, act_dim: usize) -> f64 {
        match *self {
            TargetEntropy::Auto => -(act_dim as f64),
            TargetEntropy::Value(v) => v,
        }
    }
}

impl Serialize for TargetEntropy {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match *self {
            TargetEntropy::Auto => s.serialize_str("auto"),
            TargetEntropy::Value(v) => s.serialize_f64(v),
        }
    }
}

impl<'de> Deserialize<'de> for TargetEntropy {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match StrOrNum::deserialize(d)? {
            StrOrNum::Str(s) if s == "auto" => Ok(TargetEntropy::Auto),
            StrOrNum::Str(s) => s
                .parse()
                .map(TargetEntropy::Value)
                .map_err(|_| serde::de::Error::custom(format!("target_entropy {s:?}"))),
            StrOrNum::Num(v) => Ok(TargetEntropy::Value(v)),
        }
    }
}

/// Where the networks live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// CUDA when `tch::Cuda::is_available()`, else CPU.
    #[default]
    Auto,
    Cpu,
    Cuda,
}

/// A TQC setting [`TqcConfig::validate`] refuses: the keys and the rule they break.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{keys} {rule}")]
pub struct TqcConfigError {
    pub keys: &'static str,
    pub rule: &'static str,
}

/// TQC hyper-parameters. Defaults are sb3-contrib's `TQC(...)` / `TQCPolicy` defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TqcConfig {
    pub learning_rate: f64,
    pub buffer_size: usize,
    pub learning_starts: u64,
    pub batch_size: usize,
    pub tau: f64,
    pub gamma: f64,
    /// Train every `train_freq` ingested env steps (sb3 unit "step").
    pub train_freq: u64,
    /// Gradient steps per rollout; −1 = as many as env steps collected in the rollout.
    pub gradient_steps: i64,
    pub ent_coef: EntCoef,
    pub target_entropy: TargetEntropy,
    pub target_update_interval: u64,
    pub top_quantiles_to_drop_per_net: usize,
    pub n_quantiles: usize,
    pub n_critics: usize,
    /// Hidden layer sizes of the actor and of each critic.
    pub net_arch: Vec<usize>,
    /// Adam betas and epsilon (PyTorch defaults).
    pub adam_betas: (f64, f64),
    pub adam_eps: f64,
    /// Seeds parameter init, replay sampling and the update noise.
    pub seed: u64,
    pub device: DeviceChoice,
    /// Intra-op threads for libtorch; `None` = number of available cores.
    pub threads: Option<usize>,
    /// Flush denormal floats to zero on the training thread (PyTorch's
    /// `torch.set_flush_denormal(True)`; [`crate::float_env`]). Adam's moments of parameters
    /// with zero gradients otherwise decay into the denormal range, where CPU float operations
    /// are an order of magnitude slower. Off only for bit-level comparisons with a peer that
    /// keeps denormals.
    pub flush_denormals: bool,
}

impl Default for TqcConfig {
    fn default() -> Self {
        TqcConfig {
            learning_rate: 3e-4,
            buffer_size: 1_000_000,
            learning_starts: 100,
            batch_size: 256,
            tau: 0.005,
            gamma: 0.99,
            train_freq: 1,
            gradient_steps: 1,
            ent_coef: EntCoef::Auto { init: 1.0 },
            target_entropy: TargetEntropy::Auto,
            target_update_interval: 1,
            top_quantiles_to_drop_per_net: 2,
            n_quantiles: 25,
            n_critics: 2,
            net_arch: vec![256, 256],
            adam_betas: (0.9, 0.999),
            adam_eps: 1e-8,
            seed: 0,
            device: DeviceChoice::Auto,
            threads: None,
            flush_denormals: true,
        }
    }
}

impl TqcConfig {
    /// Thesis, 2-D simulation (method.md §12 "Thesis settings"): ζ ∈ [−1, 1]².
    pub fn thesis_sim() -> Self {
        TqcConfig {
            learning_rate: 1e-3,
            tau: 0.02,
            gamma: 0.99,
            train_freq: 8,
            gradient_steps: 8,
            ent_coef: EntCoef::Auto { init: 1.0 },
            target_entropy: TargetEntropy::Value(-2.0),
            ..TqcConfig::default()
        }
    }

    /// Thesis, real robot: ζ ∈ [−1, 1]⁶.
    pub fn thesis_robot() -> Self {
        TqcConfig {
            learning_rate: 1e-3,
            tau: 0.01,
            gamma: 0.995,
            train_freq: 8,
            gradient_steps: 8,
            ent_coef: EntCoef::Auto { init: 0.1 },
            target_entropy: TargetEntropy::Value(-6.0),
            ..TqcConfig::default()
        }
    }

    /// Number of target atoms kept after truncation: `n_quantiles·n_critics − drop·n_critics`.
    pub fn n_target_quantiles(&self) -> usize {
        (self.n_quantiles - self.top_quantiles_to_drop_per_net) * self.n_critics
    }

    /// Sanity checks that would otherwise surface as shape errors deep inside libtorch.
    pub fn validate(&self) -> Result<(), TqcConfigError> {
        let bad = |keys, rule| Err(TqcConfigError { keys, rule });
        if self.n_critics == 0 || self.n_quantiles == 0 {
            return bad("n_critics and n_quantiles", "must be >= 1");
        }
        if self.top_quantiles_to_drop_per_net >= self.n_quantiles {
            return bad("top_quantiles_to_drop_per_net", "must be < n_quantiles");
        }
        if self.batch_size == 0 || self.buffer_size == 0 || self.train_freq == 0 {
            return bad("batch_size, buffer_size and train_freq", "must be >= 1");
        }
        if self.gradient_steps < -1 {
            return bad("gradient_steps", "must be >= -1");
        }
        if self.target_update_interval == 0 {
            return bad("target_update_interval", "must be >= 1");
        }
        if self.net_arch.is_empty() || self.net_arch.contains(&0) {
            return bad("net_arch", "needs at least one non-zero layer");
        }
        if !(0.0..=1.0).contains(&self.tau) || !(0.0..=1.0).contains(&self.gamma) {
            return bad("tau and gamma", "must lie in [0, 1]");
        }
        Ok(())
    }

    /// Parse a TOML document whose keys are the fields of this struct.
    pub fn from_toml(s: &str) -> Result<Self, toml::de::Error> {
        toml::from_str(s)
    }
}
