//! The learner as a service drives it: replay buffer + TQC + scheduler + RNG + counters.
//!
//! Everything a checkpoint must capture lives in [`Learner`]; `checkpoint.rs` saves and restores it.

use crate::buffer::{ReplayBuffer, Transition};
use crate::config::TqcConfig;
use crate::export::{export_actor, ExportedActor};
use crate::scheduler::UpdateScheduler;
use crate::tqc::{Tqc, UpdateStats};
use crate::{device, float_env};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{no_grad, Tensor};

/// What a time-limit truncation (an episode cut at the horizon, neither success nor failure)
/// means to the TQC target.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimeLimit {
    /// The target bootstraps from the final observation (`done = terminated`): sb3's
    /// `handle_timeout_termination = True` (method.md §12), right when the horizon is not part of
    /// the task and the observation does not show the time left.
    #[default]
    Bootstrap,
    /// The horizon ends the task (`done = terminated or truncated`): nothing follows the last
    /// step. A choice where the observation carries the time step and reaching the horizon is
    /// the task's failure, as the insertion's could be read (method.md §14.2: the 19-D
    /// observation starts with `t`; an episode that has not seated the plug by step 400 gets
    /// `r_T = 0`); method.md §15.8 assumes `Bootstrap`.
    Terminal,
}

/// Shapes and bounds of the environment the policy acts in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Box bounds: the env receives `low + ½(a + 1)(high − low)` for a policy action `a ∈ [−1, 1]`.
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// How the TQC target treats a truncation (checkpoints written before this field existed
    /// read as `Bootstrap`, what they trained with).
    #[serde(default)]
    pub time_limit: TimeLimit,
}

impl EnvSpec {
    /// An env whose actions are already in `[−1, 1]`; truncations bootstrap.
    pub fn unit_box(obs_dim: usize, act_dim: usize) -> Self {
        EnvSpec {
            obs_dim,
            act_dim,
            action_low: vec![-1.0; act_dim],
            action_high: vec![1.0; act_dim],
            time_limit: TimeLimit::Bootstrap,
        }
    }

    /// Map a policy action in `[−1, 1]` to the env's Box (sb3 `unscale_action`).
    pub fn scale_action(&self, a: &[f32]) -> Vec<f32> {
        a.iter()
            .zip(self.action_low.iter().zip(&self.action_high))
            .map(|(&a, (&lo, &hi))| lo + 0.5 * (a + 1.0) * (hi - lo))
            .collect()
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Transitions ingested.
    pub env_steps: u64,
    /// Episodes ended (terminated or truncated) among them.
    pub episodes: u64,
    /// Gradient steps taken.
    pub updates: u64,
    /// Incremented by every [`Learner::export_policy`].
    pub policy_version: u64,
}

pub struct Learner {
    pub cfg: TqcConfig,
    pub spec: EnvSpec,
    pub tqc: Tqc,
    pub buffer: ReplayBuffer,
    /// Replay sampling and update noise.
    pub rng: ChaCha8Rng,
    pub scheduler: UpdateScheduler,
    pub counters: Counters,
}

/// Why a [`Learner`] could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LearnerError {
    #[error(transparent)]
    Config(#[from] crate::config::TqcConfigError),
    #[error("action bounds must have act_dim = {act_dim} entries, got {low} low and {high} high")]
    ActionBounds { act_dim: usize, low: usize, high: usize },
    #[error(transparent)]
    Device(#[from] device::CudaUnavailable),
}

impl Learner {
    /// A fresh learner for `spec` with `cfg`; a refused setting, action bounds of another
    /// length than `act_dim` or a CUDA device that is not there is an error naming it.
    pub fn new(cfg: TqcConfig, spec: EnvSpec) -> Result<Self, LearnerError> {
        cfg.validate()?;
        if spec.action_low.len() != spec.act_dim || spec.action_high.len() != spec.act_dim {
            return Err(LearnerError::ActionBounds {
                act_dim: spec.act_dim,
                low: spec.action_low.len(),
                high: spec.action_high.len(),
            });
        }
        let dev = device::select(cfg.device)?;
        if cfg.threads.is_some() {
            device::set_threads(cfg.threads);
        }
        // On the thread that trains (and so on libtorch's workers, which it creates).
        if cfg.flush_denormals && !float_env::flush_denormals() {
            tracing::warn!("flush_denormals: not supported on this target, denormals are kept");
        }
        // Separate streams of the same seed: one for parameter init, one for training.
        let mut init_rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        init_rng.set_stream(1);
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let tqc = Tqc::new(&cfg, spec.obs_dim, spec.act_dim, dev, &mut init_rng);
        let mut buffer = ReplayBuffer::new(cfg.buffer_size, spec.obs_dim, spec.act_dim);
        buffer.truncation_ends_episode = spec.time_limit == TimeLimit::Terminal;
        Ok(Learner {
            buffer,
            scheduler: UpdateScheduler::new(cfg.train_freq, cfg.gradient_steps, cfg.learning_starts),
            counters: Counters::default(),
            cfg,
            spec,
            tqc,
            rng,
        })
    }

    /// Store one transition and count it.
    pub fn ingest(&mut self, t: &Transition) {
        self.buffer.push(t);
        self.scheduler.on_ingest(1);
        self.counters.env_steps += 1;
        if t.terminated || t.truncated {
            self.counters.episodes += 1;
        }
    }

    /// One gradient step on a minibatch sampled from the whole buffer.
    pub fn train_step(&mut self) -> UpdateStats {
        self.train_step_excluding_newest(0)
    }

    /// One gradient step on a minibatch sampled from all but the `newest` transitions.
    fn train_step_excluding_newest(&mut self, newest: usize) -> UpdateStats {
        let batch = self
            .buffer
            .sample_excluding_newest(&mut self.rng, self.cfg.batch_size, newest)
            .to_device(self.spec.obs_dim, self.spec.act_dim, self.tqc.device);
        let noise = self.tqc.sample_noise(&mut self.rng, self.cfg.batch_size);
        let stats = self.tqc.update(&batch, &noise);
        self.counters.updates += 1;
        self.scheduler.on_updates(1);
        stats
    }

    /// Run the gradient steps the scheduler says are owed (at most `max`); returns how many ran
    /// and the stats of the last one. Each step samples only the transitions sb3 had collected
    /// when it ran that step ([`UpdateScheduler::visible_for_next_step`]): transitions that
    /// arrived in the same batch but belong to later rollouts are left out, so a one-agent run is
    /// the same whatever the network's timing.
    pub fn train_owed(&mut self, max: Option<u64>) -> (u64, Option<UpdateStats>) {
        let n = self.scheduler.owed().min(max.unwrap_or(u64::MAX));
        let mut last = None;
        for _ in 0..n {
            let ahead = self.scheduler.ingested.saturating_sub(self.scheduler.visible_for_next_step());
            let newest = usize::try_from(ahead).unwrap_or(usize::MAX).min(self.buffer.len.saturating_sub(1));
            last = Some(self.train_step_excluding_newest(newest));
        }
        (n, last)
    }

    /// Policy action in `[−1, 1]^A` for one observation: `tanh(mean)` when `rng` is `None`,
    /// otherwise a sample with noise from `rng`.
    pub fn act(&self, obs: &[f32], rng: Option<&mut ChaCha8Rng>) -> Vec<f32> {
        let o = Tensor::from_slice(obs).view([1, self.spec.obs_dim as i64]).to_device(self.tqc.device);
        let a = no_grad(|| match rng {
            None => self.tqc.actor.deterministic(&o),
            Some(rng) => {
                let eps: Vec<f32> = (0..self.spec.act_dim)
                    .map(|_| rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng))
                    .collect();
                let eps =
                    Tensor::from_slice(&eps).view([1, self.spec.act_dim as i64]).to_device(self.tqc.device);
                self.tqc.actor.sample(&o, &eps).0
            }
        });
        Vec::<f32>::try_from(&a.flatten(0, -1).to_device(tch::Device::Cpu)).expect("actor output is f32")
    }

    /// Export the actor as plain tensors, stamped with a new policy version.
    pub fn export_policy(&mut self) -> ExportedActor {
        self.counters.policy_version += 1;
        export_actor(&self.tqc.actor, self.counters.policy_version, &self.spec)
    }
}
