//! The `learner` service: TQC fed by any number of agents over Zenoh.
//!
//! ```text
//! learner [--settings FILE] [--resume [DIR]] [--max-updates N] [--exit-after-seconds S]
//!         [--no-progress] [--config ZENOH.json5] [--connect EP]… [--listen EP]… [--mode M] [--prefix P]
//! ```
//!
//! * `--settings FILE` (alias `--learner-config`): the learner's TOML settings ([`config`]; no
//!   file = the thesis's 2-D simulation). `--config` is the *Zenoh* config file, as for every
//!   binary of the system (`kgrl_session::ConnectArgs`).
//! * `--resume [DIR]`: restore the newest intact checkpoint of `DIR` (default: the settings'
//!   `[checkpoint] dir`) — networks, optimisers, α, replay buffer, RNG, counters, scheduler and
//!   the agents' acknowledged sequence numbers — and keep checkpointing into `DIR`. The scheduler's
//!   outstanding debt is forgiven (`UpdateScheduler::on_resume`): no catch-up burst. Fails if `DIR`
//!   holds no usable checkpoint.
//! * `--max-updates N` / `--exit-after-seconds S`: stop on their own (final checkpoint, exit 0);
//!   for tests and bounded runs.
//! * `--no-progress`: plain log lines even in a terminal (otherwise an indicatif bar when stderr is
//!   a terminal). Log level from `RUST_LOG` (default `info`).
//!
//! # Keys (under `--prefix`, see `kgrl_protocol::keys`)
//!
//! | key | direction | message |
//! |---|---|---|
//! | `<prefix>/agent/*/transitions` | subscribed | `TransitionBatch` (agent id from the key) |
//! | `<prefix>/agent/<id>/ack` | put after each stored batch / when training caught up | `TransitionAck` / `TrainingProgress` |
//! | `<prefix>/learner/policy` | put (latest only) + queryable answering the latest | `PolicyWeights` |
//! | `<prefix>/learner/metrics` | put every `metrics_every_seconds` | `LearnerMetrics` |
//! | `<prefix>/learner/alive` | liveliness token | — |
//! | `<prefix>/command`, `<prefix>/agent/*/command` | subscribed | `Command`: `PauseTraining`, `ManualReward` |
//!
//! # Threads
//!
//! * **Zenoh callbacks** decode and screen each batch ([`ingest::screen`]: protocol version,
//!   wire format, finite values, shapes, increasing `seq`, the key's agent id, the configured
//!   `obs_dim` / `act_dim`, actions in `[−1, 1]`) and `try_send` it into a bounded queue
//!   (`queue_capacity`). They never wait: a rejected message is counted (`LearnerMetrics.rejected`)
//!   and logged with its key and reason; a batch that finds the queue full is dropped *without*
//!   an ack, so the agent resends it.
//! * **The training thread** ([`trainer`]) owns the `Learner` (tch tensors stay on one thread). Each
//!   loop it drains the queue (at most one queue's worth, so that agents sending faster than it
//!   stores cannot keep it from training), stores new transitions, acks, then runs at most
//!   `updates_per_loop` of the gradient steps the update-to-data schedule owes (thesis: 8 per 8
//!   transitions; `train_freq` / `gradient_steps` / `learning_starts` of `[tqc]`), draining the queue again
//!   after each step. If it falls behind, the debt carries over and the ratio is kept; ingestion
//!   waits for at most one gradient step. It exports weights
//!   after the first gradient steps and then every `[publish] every_updates` updates or
//!   `every_seconds` seconds (whichever first), and checkpoints every `[checkpoint] every_updates`.
//! * **Lockstep.** Whenever the schedule owes nothing for what is stored, training has *caught
//!   up*: if an episode ended in the new data the weights are published, then every agent whose
//!   data was new gets `TrainingProgress { trained_through, policy_version }` on its ack key. A
//!   `robot-agent run` waits for it between episodes (see ARCHITECTURE.md, "Lockstep").
//! * **Async tasks** ([`server`]) put acks and the latest weights, answer policy queries, publish
//!   metrics and the progress display, and wait for SIGINT / SIGTERM.
//!
//! # Acknowledgements
//!
//! Per agent the learner follows one *stream* (`TransitionBatch::stream`, the agent process's
//! start time) and keeps its `next_expected` ([`ingest::AckTable`]): transitions with
//! `seq < next_expected` are duplicates and ignored; `seq == next_expected` is stored; a transition
//! after a gap (`seq > next_expected`) and the rest of its batch are dropped. After each batch the
//! learner puts `TransitionAck { agent_id, stream, next_expected, durable_through }`: every
//! `seq < next_expected` is stored, and every `seq < durable_through` is in the newest checkpoint.
//! The agent resends from `next_expected` and keeps everything from `durable_through` on, so a
//! learner killed outright and started again with `--resume` asks again (its `next_expected` goes
//! back to the checkpoint's) and loses nothing. An agent's first batch sets its starting point,
//! and so does the first batch of a later stream (a restarted agent, counting from 0 again); a
//! batch of an earlier stream is stale (ignored, counted). A gap below a batch's `oldest_kept` is
//! what the agent could not keep: skipped and counted as lost. The table is saved with each
//! checkpoint (`ckpt-<seq>.service.json`, next to `ckpt-<seq>.kgrl`), and each periodic
//! checkpoint's policy is published, so a resumed learner serves a policy the agents have seen.
//!
//! # Human in the loop
//!
//! `PauseTraining(true)` stops gradient steps (ingestion and acks go on; the schedule's debt is
//! kept). `ManualReward { episode_id, reward }` is added to the reward of that episode's final
//! transition in the replay buffer ([`manual_reward`]): at once if it is stored, when it arrives
//! if the episode is still running, refused (logged) if it was overwritten.
//!
//! # Shutdown
//!
//! SIGINT / SIGTERM: the subscriber is undeclared, the training thread stores what is queued
//! (acking it), saves a final checkpoint and returns; the last metrics and acks are put, the
//! session closed, exit status 0.

pub mod config;
pub mod error;
pub mod ingest;
pub mod manual_reward;
pub mod progress;
pub mod server;
pub mod trainer;
pub mod weights;

pub use config::ServiceConfig;
pub use error::ServiceError;
pub use server::{run, Outcome, RunOptions};
