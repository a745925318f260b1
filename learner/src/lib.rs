//! kgrl-learner: TQC exactly as sb3-contrib implements it (method.md §12), in tch.
//!
//! Read top to bottom:
//! - [`config`] — hyper-parameters (sb3 defaults, thesis presets, `ent_coef` parsing)
//! - [`device`] — CPU / CUDA choice and thread count
//! - [`float_env`] — denormal floats flushed to zero on the training thread
//! - [`init`] — PyTorch's default Linear init from a seeded stream
//! - [`actor`] — squashed-Gaussian policy
//! - [`critic`] — `n_critics` quantile critics, fused into one batched network
//! - [`adam`] — Adam with inspectable, checkpointable moments
//! - [`buffer`] — FIFO replay buffer
//! - [`tqc`] — one gradient step (critic, actor, α, Polyak)
//! - [`scheduler`] — sb3's train_freq / gradient_steps / learning_starts as a counter
//! - [`learner`] — the above put together, as a service drives it
//! - [`checkpoint`] — atomic, self-checking, rotating checkpoints of a `Learner`
//! - [`export`] — the actor as plain f32 tensors for a libtorch-free agent
//! - [`pendulum`] — gymnasium Pendulum-v1 for the learning check

pub mod actor;
pub mod adam;
pub mod buffer;
pub mod checkpoint;
pub mod config;
pub mod critic;
pub mod device;
pub mod export;
pub mod float_env;
pub mod init;
pub mod learner;
pub mod pendulum;
pub mod scheduler;
pub mod service;
pub mod tqc;

pub use buffer::{Batch, ReplayBuffer, Transition};
pub use checkpoint::CheckpointManager;
pub use config::{DeviceChoice, EntCoef, TargetEntropy, TqcConfig};
pub use export::ExportedActor;
pub use learner::{Counters, EnvSpec, Learner, TimeLimit};
pub use scheduler::UpdateScheduler;
pub use tqc::{Tqc, UpdateNoise, UpdateStats};
