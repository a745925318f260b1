//! The training thread: owns the [`Learner`] (tch tensors stay on one thread), drains the queue of
//! screened batches, runs owed gradient steps in chunks, exports weights and saves checkpoints on
//! schedule. It talks to the async side only through channels: acks on an unbounded channel,
//! weights on a latest-only `watch`, a [`Snapshot`] for metrics on another `watch`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use kgrl_protocol::{encode, Body, CommandTarget, Envelope, Header, TransitionBatch};
use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, oneshot, watch};
use zenoh::bytes::ZBytes;

use super::config::ServiceConfig;
use super::error::ServiceError;
use super::ingest::{to_buffer, AckTable, StreamPosition};
use super::manual_reward::{Applied, ManualRewardLedger};
use super::weights::policy_weights;
use crate::checkpoint::{write_atomic, CheckpointError, CheckpointManager};
use crate::learner::Learner;
use crate::tqc::UpdateStats;

/// Counters shared between the Zenoh callbacks and the training thread.
#[derive(Debug, Default)]
pub struct Shared {
    /// Messages rejected by [`super::ingest::screen`].
    pub rejected: AtomicU64,
    /// Screened batches dropped unacknowledged because the queue was full.
    pub queue_full: AtomicU64,
    /// Set by the async side: stop training, drain the queue, save, return.
    pub stop: AtomicBool,
    /// Operator's `PauseTraining`: no gradient steps while set (ingestion and acks go on).
    pub paused: AtomicBool,
    /// Operator's `ManualReward`s, `(target, episode_id, reward)`, for the training thread.
    pub manual_rewards: Mutex<Vec<(CommandTarget, u64, f64)>>,
}

/// The latest published weights.
#[derive(Debug, Clone)]
pub struct Published {
    pub version: u64,
    pub updates: u64,
    /// The encoded `PolicyWeights` envelope.
    pub payload: ZBytes,
}

/// What the training thread tells the async side.
#[derive(Debug, Clone)]
pub enum Outbound {
    Ack { agent_id: String, payload: Vec<u8> },
}

/// The training thread's state for metrics and the progress display.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Snapshot {
    pub updates: u64,
    /// Transitions stored (accepted).
    pub env_steps: u64,
    pub episodes: u64,
    pub buffer_len: u64,
    pub buffer_capacity: u64,
    pub policy_version: u64,
    /// Gradient steps owed by the update-to-data schedule but not run yet.
    pub owed: u64,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub ent_coef: f64,
    pub ent_coef_loss: f64,
    pub duplicates: u64,
    pub after_gap: u64,
    /// Transitions of an agent's earlier stream, ignored (a restarted agent's old process).
    pub stale: u64,
    /// Transitions skipped because the agent no longer kept them.
    pub lost: u64,
    pub agents: usize,
    /// Training stopped: a gradient step went non-finite ([`LearnerMetrics::fault`](kgrl_protocol::LearnerMetrics::fault)).
    pub fault: Option<String>,
}

/// Service state saved inside each checkpoint ([`CheckpointManager::save_with`]), with a readable
/// copy next to it (`ckpt-<seq>.service.json`; read on restore only for checkpoints written
/// before the state moved inside).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ServiceState {
    pub acks: AckTable,
    pub rejected: u64,
    pub queue_full: u64,
    pub duplicates: u64,
    pub after_gap: u64,
    #[serde(default)]
    pub stale: u64,
    #[serde(default)]
    pub lost: u64,
}

/// The sidecar of checkpoint `ckpt`.
pub fn sidecar_of(ckpt: &Path) -> PathBuf {
    ckpt.with_extension("service.json")
}

/// A bound on the policy versions this learner ever published, kept in its checkpoint folder
/// (`<dir>/published-version`): no version above it has left the process. A learner killed
/// after its last checkpoint and resumed from it numbers its policies on from there, so that a
/// version never names two different policies. The bound is written (durably) ahead of the
/// versions it covers, [`VERSIONS_RESERVED`] at a time: the next block right after the last
/// version of the current one went out, so that the next publication finds its version covered
/// and no weight push waits for a disk sync (only the very first, the first after a checkpoint,
/// which tightens the bound to the newest version, or one after a failed write). After a crash
/// the versions jump by up to [`VERSIONS_RESERVED`].
pub const VERSIONS_RESERVED: u64 = 64;

pub fn published_version_path(checkpoint_dir: &Path) -> PathBuf {
    checkpoint_dir.join("published-version")
}

/// The version [`published_version_path`] holds (`None`: no file; an error names a damaged one).
pub fn read_published_version(checkpoint_dir: &Path) -> Result<Option<u64>, CheckpointError> {
    let path = published_version_path(checkpoint_dir);
    match std::fs::read_to_string(&path) {
        Ok(text) => text.trim().parse().map(Some).map_err(|e| {
            CheckpointError::Corrupt(format!(
                "{}: not a policy version: {:?} ({e})",
                path.display(),
                text.trim()
            ))
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(CheckpointError::Io { what: "reading", path, source }),
    }
}

/// How the training thread started.
#[derive(Debug, Clone)]
pub struct Ready {
    /// The checkpoint resumed from.
    pub restored_from: Option<PathBuf>,
    pub state: ServiceState,
    pub updates: u64,
    pub env_steps: u64,
    pub policy_version: u64,
}

fn log_manual_reward(a: &Applied) {
    match a {
        Applied::Now { agent, episode, slot } => {
            tracing::info!(
                agent,
                episode,
                slot,
                "operator: manual reward added to the episode's final transition"
            )
        }
        Applied::Pending { agent, episode } => {
            tracing::info!(agent, episode, "operator: manual reward waits for the episode to end")
        }
        Applied::Refused { agent, episode, why } => {
            tracing::warn!(agent, episode, "operator: manual reward refused: {why}")
        }
    }
}

/// How the training thread ended.
#[derive(Debug, Clone)]
pub struct Finished {
    /// Why it stopped on its own (`--max-updates`, `--exit-after-seconds`); `None`: asked to.
    pub own_reason: Option<String>,
    pub final_checkpoint: PathBuf,
    pub updates: u64,
    pub policy_version: u64,
}

pub struct TrainerArgs {
    pub cfg: ServiceConfig,
    pub checkpoint_dir: PathBuf,
    pub resume: bool,
    pub max_updates: Option<u64>,
    pub exit_after: Option<Duration>,
}

pub struct Channels {
    pub inbox: Receiver<TransitionBatch>,
    pub shared: Arc<Shared>,
    pub outbox: mpsc::UnboundedSender<Outbound>,
    pub weights: watch::Sender<Option<Published>>,
    pub snapshot: watch::Sender<Snapshot>,
    pub ready: oneshot::Sender<Result<Ready, ServiceError>>,
}

/// Start the training thread. It reports on `ready` once the learner is built (and restored).
pub fn spawn(args: TrainerArgs, ch: Channels) -> std::io::Result<JoinHandle<Result<Finished, ServiceError>>> {
    std::thread::Builder::new().name("learner-train".into()).spawn(move || {
        let Channels { inbox, shared, outbox, weights, snapshot, ready } = ch;
        let mut t = match Trainer::new(args, shared, outbox, weights, snapshot) {
            Ok(t) => t,
            Err(e) => {
                let msg = e.to_string();
                let _ = ready.send(Err(e));
                return Err(ServiceError::Start(msg));
            }
        };
        t.update_snapshot(true);
        let _ = ready.send(Ok(t.ready()));
        t.run(&inbox)
    })
}

struct Trainer {
    cfg: ServiceConfig,
    learner: Learner,
    ckpt: CheckpointManager,
    restored_from: Option<PathBuf>,
    state: ServiceState,
    shared: Arc<Shared>,
    outbox: mpsc::UnboundedSender<Outbound>,
    weights: watch::Sender<Option<Published>>,
    snapshot: watch::Sender<Snapshot>,
    max_updates: Option<u64>,
    exit_after: Option<Duration>,
    started: Instant,
    last_stats: Option<UpdateStats>,
    last_publish: Option<(Instant, u64)>,
    /// Versions up to this one may be published without writing `published-version` again.
    versions_reserved: u64,
    last_ckpt_updates: u64,
    last_snapshot: Instant,
    ack_seq: u64,
    /// The ack table as of the newest checkpoint: what survives a crash of this process
    /// (`TransitionAck::durable_through`).
    durable: BTreeMap<String, StreamPosition>,
    /// Per agent: every transition `< trained_through` has had its owed gradient steps
    /// (reported in each ack; lockstep agents wait on it at episode boundaries).
    trained_through: BTreeMap<String, u64>,
    /// An episode ended in what was stored since training last caught up: publish the weights
    /// as soon as it catches up, so that the agent starts its next episode with them.
    episode_end_pending: bool,
    manual_rewards: ManualRewardLedger,
    /// Set when a gradient step gave a non-finite loss: no more gradient steps, weights or
    /// checkpoints from this process (the last good ones stay published and on disk); ingestion
    /// and acks go on, and the metrics name the fault.
    fault: Option<String>,
}

impl Trainer {
    fn new(
        args: TrainerArgs,
        shared: Arc<Shared>,
        outbox: mpsc::UnboundedSender<Outbound>,
        weights: watch::Sender<Option<Published>>,
        snapshot: watch::Sender<Snapshot>,
    ) -> Result<Self, ServiceError> {
        let spec = args.cfg.env.spec()?;
        let mut learner = Learner::new(args.cfg.tqc.clone(), spec)?;
        tracing::info!(device = ?learner.tqc.device, time_limit = ?learner.spec.time_limit, "learner built");
        let ckpt = CheckpointManager::new(&args.checkpoint_dir, args.cfg.checkpoint.keep_last)?;
        let mut state = ServiceState::default();
        let mut restored_from = None;
        if args.resume && ckpt.list()?.is_empty() {
            tracing::info!(
                dir = %args.checkpoint_dir.display(),
                "--resume: no checkpoint in the folder yet: starting fresh"
            );
        } else if args.resume {
            // restore_latest forgives the scheduler's outstanding debt (on_resume): no burst.
            let restored = ckpt
                .restore_latest_with(&mut learner)?
                .ok_or_else(|| ServiceError::NoUsableCheckpoint { dir: args.checkpoint_dir.clone() })?;
            let path = restored.path;
            let side = sidecar_of(&path);
            match restored.service {
                // The service state travels inside the checkpoint (one atomic unit).
                Some(v) => {
                    state = serde_json::from_value(v)
                        .map_err(|error| ServiceError::ServiceState { path: path.clone(), error })?
                }
                // Checkpoints written before it did have it beside them.
                None => match std::fs::read(&side) {
                    Ok(bytes) => {
                        state = serde_json::from_slice(&bytes)
                            .map_err(|error| ServiceError::ServiceState { path: side.clone(), error })?
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => tracing::warn!(
                        path = %side.display(),
                        "no service state in or next to the checkpoint: agents' sequence numbers start afresh"
                    ),
                    Err(error) => return Err(ServiceError::Io { what: "reading", path: side, error }),
                },
            }
            shared.rejected.store(state.rejected, Ordering::Relaxed);
            shared.queue_full.store(state.queue_full, Ordering::Relaxed);
            if let Some(v) = read_published_version(&args.checkpoint_dir)? {
                if v > learner.counters.policy_version {
                    tracing::info!(
                        checkpoint_version = learner.counters.policy_version,
                        published = v,
                        "policies were published after this checkpoint; versions go on after them"
                    );
                    learner.counters.policy_version = v;
                }
            }
            restored_from = Some(path);
        }
        let updates = learner.counters.updates;
        // A resumed learner owes nothing (no catch-up burst): all it had stored counts as trained.
        let trained_through =
            state.acks.agents.iter().map(|(agent, p)| (agent.clone(), p.next_expected)).collect();
        let durable = state.acks.agents.clone();
        Ok(Trainer {
            cfg: args.cfg,
            learner,
            ckpt,
            restored_from,
            state,
            shared,
            outbox,
            weights,
            snapshot,
            max_updates: args.max_updates,
            exit_after: args.exit_after,
            started: Instant::now(),
            last_stats: None,
            last_publish: None,
            versions_reserved: 0,
            last_ckpt_updates: updates,
            last_snapshot: Instant::now(),
            ack_seq: 0,
            durable,
            trained_through,
            episode_end_pending: false,
            manual_rewards: ManualRewardLedger::default(),
            fault: None,
        })
    }

    fn ready(&self) -> Ready {
        let c = self.learner.counters;
        Ready {
            restored_from: self.restored_from.clone(),
            state: self.state.clone(),
            updates: c.updates,
            env_steps: c.env_steps,
            policy_version: c.policy_version,
        }
    }

    fn run(&mut self, inbox: &Receiver<TransitionBatch>) -> Result<Finished, ServiceError> {
        // A resumed learner that had trained serves its weights at once (late-joining agents).
        if self.learner.counters.updates > 0 {
            self.publish();
        }
        let own_reason = loop {
            if self.shared.stop.load(Ordering::Relaxed) {
                break None;
            }
            if let Some(reason) = self.own_stop_reason() {
                break Some(reason);
            }
            let mut got = self.drain(inbox);
            let manual =
                std::mem::take(&mut *self.shared.manual_rewards.lock().unwrap_or_else(|p| p.into_inner()));
            for (target, episode, reward) in manual {
                let stored = self.learner.counters.env_steps;
                let applied =
                    self.manual_rewards.apply(&target, episode, reward, stored, &mut self.learner.buffer);
                if applied.is_empty() {
                    tracing::warn!(
                        episode,
                        reward,
                        "manual reward for all agents, but no agent is known yet; ignored"
                    );
                }
                applied.iter().for_each(log_manual_reward);
            }
            let halted = self.shared.paused.load(Ordering::Relaxed) || self.fault.is_some();
            let mut chunk = if halted { 0 } else { self.cfg.updates_per_loop };
            if let Some(max) = self.max_updates {
                chunk = chunk.min(max.saturating_sub(self.learner.counters.updates));
            }
            // One gradient step at a time, storing what arrived after each: a slow step (CPU,
            // large networks) must not leave the queue to overflow, which would make the agents
            // resend (and the learner drop everything after the first lost batch).
            let mut n = 0;
            while n < chunk {
                let (k, stats) = self.learner.train_owed(Some(1));
                if let Some(s) = stats {
                    if let Some(why) = non_finite_loss(&s) {
                        let fault = format!("update {}: {why}", self.learner.counters.updates);
                        tracing::error!(
                            "{fault}: training stopped; the last good weights stay published and the \
                             last checkpoint is the last good state (resume from it)"
                        );
                        self.fault = Some(fault);
                        break;
                    }
                    self.last_stats = Some(s);
                }
                if k == 0 {
                    break;
                }
                n += k;
                got |= self.drain(inbox);
            }
            if self.fault.is_some() {
                // Nothing trained leaves the process any more; acks and metrics go on.
                n = 0;
            } else if self.learner.scheduler.owed() == 0 && !self.agents_behind().is_empty() {
                self.caught_up();
            }
            if n > 0 {
                if self.publish_due() {
                    self.publish();
                }
                let every = self.cfg.checkpoint.every_updates;
                if every > 0 && self.learner.counters.updates - self.last_ckpt_updates >= every {
                    match self.save() {
                        // The checkpoint's own policy goes out too: what a learner resumed from
                        // this checkpoint serves is then a policy the agents have seen.
                        Ok(_) if self.last_publish.is_none_or(|(_, u)| u < self.learner.counters.updates) => {
                            self.publish()
                        }
                        Ok(_) => {}
                        Err(e) => {
                            tracing::error!(error = %e, "periodic checkpoint failed; training continues")
                        }
                    }
                }
            } else if self.fault.is_none() && self.publish_due() {
                self.publish();
            }
            self.update_snapshot(false);
            if n == 0 && !got {
                match inbox.recv_timeout(Duration::from_millis(20)) {
                    Ok(batch) => self.handle(&batch),
                    Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => {}
                }
            }
        };
        // Drain what was already accepted by the callbacks (their acks go out), then save.
        // (One queue's worth: agents still flooding cannot hold the shutdown.)
        self.drain(inbox);
        if let Some(fault) = &self.fault {
            return Err(ServiceError::NonFinite(fault.clone()));
        }
        let path = self.save().map_err(|e| ServiceError::FinalCheckpoint(Box::new(e)))?;
        self.update_snapshot(true);
        let c = self.learner.counters;
        tracing::info!(path = %path.display(), updates = c.updates, env_steps = c.env_steps, "final checkpoint saved");
        Ok(Finished {
            own_reason,
            final_checkpoint: path,
            updates: c.updates,
            policy_version: c.policy_version,
        })
    }

    /// Stores the batches waiting in the queue, at most one queue's worth (`queue_capacity`):
    /// agents that send faster than this thread stores must not keep it here for ever, with no
    /// gradient step, publication or snapshot (eight free-running agents on two cores did, in
    /// the fleet bench's saturated mode). Whether there was any.
    fn drain(&mut self, inbox: &Receiver<TransitionBatch>) -> bool {
        let most = self.cfg.queue_capacity.max(1);
        drain_at_most(inbox, most, |batch| self.handle(&batch)) > 0
    }

    fn own_stop_reason(&self) -> Option<String> {
        if let Some(max) = self.max_updates {
            if self.learner.counters.updates >= max {
                return Some(format!("--max-updates {max} reached"));
            }
        }
        if let Some(limit) = self.exit_after {
            if self.started.elapsed() >= limit {
                return Some(format!("--exit-after-seconds {} passed", limit.as_secs_f64()));
            }
        }
        None
    }

    /// Store the new transitions of one screened batch and acknowledge.
    fn handle(&mut self, batch: &TransitionBatch) {
        let known = self.state.acks.agents.contains_key(&batch.agent_id);
        let max_agents = self.cfg.env.max_agents;
        if !known && self.state.acks.agents.len() >= max_agents {
            self.shared.rejected.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(
                agent = %batch.agent_id,
                "transition batch rejected: {max_agents} agents are known already ([env] max_agents)"
            );
            return;
        }
        let adm = self.state.acks.admit(batch);
        let first_seq = adm.next_expected() - adm.accepted.len() as u64;
        if adm.stale > 0 {
            self.state.stale += adm.stale;
            tracing::warn!(
                agent = %batch.agent_id,
                stream = batch.stream,
                following = adm.position.stream,
                n = adm.stale,
                "transitions of an earlier run of this agent ignored"
            );
            return;
        }
        if !known {
            tracing::info!(agent = %batch.agent_id, stream = batch.stream, first_seq, "new agent");
        }
        if adm.lost > 0 {
            self.state.lost += adm.lost;
            tracing::warn!(
                agent = %batch.agent_id,
                lost = adm.lost,
                resumed_at = batch.oldest_kept,
                "transitions the agent could no longer resend (its resend buffer overflowed) skipped"
            );
        }
        if let Some(old) = adm.restarted_from {
            // Training owes nothing for the new stream yet; the old stream's data stays stored.
            self.trained_through.insert(batch.agent_id.clone(), first_seq);
            tracing::info!(
                agent = %batch.agent_id,
                stream = batch.stream,
                previous_stream = old,
                first_seq,
                "agent restarted: following its new stream"
            );
        }
        for &i in &adm.accepted {
            let t = &batch.transitions[i];
            let slot = self.learner.buffer.pos;
            self.learner.ingest(&to_buffer(t));
            if t.terminated || t.truncated {
                self.episode_end_pending = true;
                let stored = self.learner.counters.env_steps;
                let applied = self.manual_rewards.on_final(
                    &batch.agent_id,
                    t.episode_id,
                    slot,
                    stored,
                    &mut self.learner.buffer,
                );
                applied.iter().for_each(log_manual_reward);
            }
        }
        self.trained_through.entry(batch.agent_id.clone()).or_insert(first_seq);
        self.state.duplicates += adm.duplicates;
        self.state.after_gap += adm.after_gap;
        if adm.duplicates > 0 {
            tracing::debug!(agent = %batch.agent_id, n = adm.duplicates, "duplicate transitions ignored");
        }
        if adm.after_gap > 0 {
            tracing::warn!(
                agent = %batch.agent_id,
                next_expected = adm.next_expected(),
                dropped = adm.after_gap,
                "gap in sequence numbers; transitions after it dropped until resent"
            );
        }
        self.send_ack(&batch.agent_id);
    }

    /// Training owes nothing for what is stored: publish the weights if an episode ended in the
    /// new data, then tell every agent how far training got (`TrainingProgress`).
    fn caught_up(&mut self) {
        let updated_since_publish = self
            .last_publish
            .map_or(self.learner.counters.updates > 0, |(_, u)| self.learner.counters.updates > u);
        if self.episode_end_pending && updated_since_publish {
            self.publish();
        }
        self.episode_end_pending = false;
        for agent in self.agents_behind() {
            let next = self.state.acks.agents[&agent].next_expected;
            self.trained_through.insert(agent.clone(), next);
            self.send_progress(&agent);
        }
    }

    /// Agents with stored transitions that training has not been reported caught up on.
    fn agents_behind(&self) -> Vec<String> {
        self.trained_through
            .iter()
            .filter(|(agent, &t)| self.state.acks.next_expected(agent).is_some_and(|n| n > t))
            .map(|(agent, _)| agent.clone())
            .collect()
    }

    /// `TransitionAck` (receipt of a batch) on the agent's ack key.
    fn send_ack(&mut self, agent_id: &str) {
        let pos = self.state.acks.agents.get(agent_id).copied().unwrap_or_default();
        let body = Body::TransitionAck(kgrl_protocol::TransitionAck {
            agent_id: agent_id.to_owned(),
            stream: pos.stream,
            next_expected: pos.next_expected,
            durable_through: self.durable_through(agent_id, pos),
        });
        self.send_on_ack_key(agent_id, body);
    }

    /// What of `agent_id`'s stream at `pos` the newest checkpoint holds. Without periodic
    /// checkpoints (`every_updates = 0`) that is nothing until the final one: the agents keep
    /// every transition (up to their resend capacity), so that a learner that crashed and starts
    /// again, from no checkpoint, is sent them all again instead of losing them.
    fn durable_through(&self, agent_id: &str, pos: StreamPosition) -> u64 {
        match self.durable.get(agent_id) {
            Some(d) if d.stream == pos.stream => d.next_expected.min(pos.next_expected),
            _ => 0,
        }
    }

    fn send_progress(&mut self, agent_id: &str) {
        let stream = self.state.acks.agents.get(agent_id).map_or(0, |p| p.stream);
        let body = Body::TrainingProgress(kgrl_protocol::TrainingProgress {
            agent_id: agent_id.to_owned(),
            stream,
            trained_through: self.trained_through.get(agent_id).copied().unwrap_or(0),
            policy_version: self.learner.counters.policy_version,
        });
        self.send_on_ack_key(agent_id, body);
    }

    fn send_on_ack_key(&mut self, agent_id: &str, body: Body) {
        let env = Envelope::new(Header::new(self.cfg.sender_id.clone(), self.ack_seq), body);
        self.ack_seq += 1;
        match encode(&env) {
            Ok(payload) => {
                let _ = self.outbox.send(Outbound::Ack { agent_id: agent_id.to_owned(), payload });
            }
            Err(e) => tracing::error!(error = %e, "encoding an ack failed"),
        }
    }

    fn publish_due(&self) -> bool {
        let updates = self.learner.counters.updates;
        let Some((at, at_updates)) = self.last_publish else {
            return updates > 0;
        };
        if updates <= at_updates {
            return false;
        }
        let p = &self.cfg.publish;
        (p.every_updates > 0 && updates - at_updates >= p.every_updates)
            || (p.every_seconds > 0.0 && at.elapsed().as_secs_f64() >= p.every_seconds)
    }

    fn publish(&mut self) {
        let updates = self.learner.counters.updates;
        let actor = self.learner.export_policy();
        let result = policy_weights(&actor, updates).map_err(|e| e.to_string()).and_then(|w| {
            let env =
                Envelope::new(Header::new(self.cfg.sender_id.clone(), w.version), Body::PolicyWeights(w));
            encode(&env).map_err(|e| e.to_string())
        });
        self.last_publish = Some((Instant::now(), updates));
        if actor.version > self.versions_reserved {
            // Not covered yet (the first publication, the first after a checkpoint, or an
            // earlier write failed): wait for it.
            self.reserve_versions_from(actor.version);
        }
        match result {
            Ok(bytes) => {
                tracing::debug!(version = actor.version, updates, "policy weights published");
                self.weights.send_replace(Some(Published {
                    version: actor.version,
                    updates,
                    payload: ZBytes::from(bytes),
                }));
            }
            Err(e) => tracing::error!(error = %e, "policy weights not published"),
        }
        if actor.version == self.versions_reserved {
            // The last covered version is out: reserve the next block now, after the push was
            // handed over and before the next publication needs it.
            self.reserve_versions_from(actor.version + 1);
        }
    }

    /// Writes (durably) the bound `first + VERSIONS_RESERVED − 1` on the published versions.
    /// A failed write is logged; the bound stays where it was, so the next publication tries again.
    fn reserve_versions_from(&mut self, first: u64) {
        let reserve = first + VERSIONS_RESERVED - 1;
        let mark = published_version_path(&self.ckpt.dir);
        match write_atomic(&mark, reserve.to_string().as_bytes()) {
            Ok(()) => self.versions_reserved = reserve,
            Err(e) => {
                tracing::warn!(path = %mark.display(), error = %e, "could not record the published policy version")
            }
        }
    }

    /// Checkpoint with the service state inside, plus its readable copy (`.service.json`);
    /// copies of rotated-out checkpoints are removed.
    fn save(&mut self) -> Result<PathBuf, ServiceError> {
        self.state.rejected = self.shared.rejected.load(Ordering::Relaxed);
        self.state.queue_full = self.shared.queue_full.load(Ordering::Relaxed);
        // The ack table goes inside the checkpoint: a checkpoint never exists without the
        // positions it goes with (a restore would otherwise store resent transitions twice).
        let service = serde_json::to_value(&self.state).map_err(ServiceError::SerialiseState)?;
        let path = self.ckpt.save_with(&self.learner, Some(&service))?;
        // A readable copy beside it, for people and tools; a restore reads the one inside.
        let side = sidecar_of(&path);
        let readable = serde_json::to_vec_pretty(&self.state).map_err(ServiceError::SerialiseState)?;
        write_atomic(&side, &readable).map_err(|error| ServiceError::Io {
            what: "writing",
            path: side,
            error,
        })?;
        // Tighten the bound on published versions to the newest one handed out: a clean stop
        // (or a crash right after this checkpoint) resumes without a jump in versions.
        let newest = self.learner.counters.policy_version;
        if self.versions_reserved != newest {
            let mark = published_version_path(&self.ckpt.dir);
            write_atomic(&mark, newest.to_string().as_bytes()).map_err(|error| ServiceError::Io {
                what: "writing",
                path: mark,
                error,
            })?;
            self.versions_reserved = newest;
        }
        self.last_ckpt_updates = self.learner.counters.updates;
        self.durable = self.state.acks.agents.clone();
        let kept = self.ckpt.list()?;
        let entries = std::fs::read_dir(&self.ckpt.dir).map_err(|error| ServiceError::Io {
            what: "listing",
            path: self.ckpt.dir.clone(),
            error,
        })?;
        for entry in entries.flatten() {
            let p = entry.path();
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if let Some(stem) = name.strip_suffix(".service.json") {
                if !kept.iter().any(|k| k.file_stem().and_then(|s| s.to_str()) == Some(stem)) {
                    let _ = std::fs::remove_file(&p);
                }
            }
        }
        tracing::info!(path = %path.display(), updates = self.learner.counters.updates, "checkpoint saved");
        Ok(path)
    }

    fn update_snapshot(&mut self, force: bool) {
        if !force && self.last_snapshot.elapsed() < Duration::from_millis(100) {
            return;
        }
        self.last_snapshot = Instant::now();
        let l = &self.learner;
        let mut s = Snapshot {
            updates: l.counters.updates,
            env_steps: l.counters.env_steps,
            episodes: l.counters.episodes,
            buffer_len: l.buffer.len as u64,
            buffer_capacity: l.buffer.capacity as u64,
            policy_version: l.counters.policy_version,
            owed: l.scheduler.owed(),
            duplicates: self.state.duplicates,
            after_gap: self.state.after_gap,
            stale: self.state.stale,
            lost: self.state.lost,
            agents: self.state.acks.agents.len(),
            fault: self.fault.clone(),
            ..Snapshot::default()
        };
        if let Some(stats) = &self.last_stats {
            let h = stats.to_host();
            let finite = |v: f64| if v.is_finite() { v } else { 0.0 };
            s.critic_loss = finite(h.critic_loss);
            s.actor_loss = finite(h.actor_loss);
            s.ent_coef = finite(h.ent_coef);
            s.ent_coef_loss = finite(h.ent_coef_loss.unwrap_or(0.0));
        } else {
            s.ent_coef = l.cfg.ent_coef.initial_value();
        }
        self.snapshot.send_replace(s);
    }
}

/// The first non-finite loss or entropy coefficient of a gradient step, named (`None`: all
/// finite). One device-to-host copy of four scalars a step.
fn non_finite_loss(stats: &UpdateStats) -> Option<String> {
    let h = stats.to_host();
    [
        ("critic loss", h.critic_loss),
        ("actor loss", h.actor_loss),
        ("entropy coefficient", h.ent_coef),
        ("entropy coefficient loss", h.ent_coef_loss.unwrap_or(0.0)),
    ]
    .into_iter()
    .find(|(_, v)| !v.is_finite())
    .map(|(name, v)| format!("{name} is {v}"))
}

/// Hands at most `most` of the items already waiting in `inbox` to `handle` (no waiting); how
/// many it handed over.
fn drain_at_most<T>(inbox: &Receiver<T>, most: usize, mut handle: impl FnMut(T)) -> usize {
    let mut n = 0;
    while n < most {
        match inbox.try_recv() {
            Ok(item) => handle(item),
            Err(_) => break,
        }
        n += 1;
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{DeviceChoice, TqcConfig};
    use crate::service::config::{CheckpointSettings, PublishSettings};
    use kgrl_protocol::{RewardTerms, Transition as WireTransition};
    use std::sync::mpsc::sync_channel;

    fn batch(agent: &str, seqs: std::ops::Range<u64>) -> TransitionBatch {
        TransitionBatch {
            agent_id: agent.into(),
            stream: 1,
            oldest_kept: 0,
            obs_dim: 2,
            act_dim: 2,
            transitions: seqs
                .map(|s| WireTransition {
                    seq: s,
                    episode_id: 0,
                    step: 1 + s as u32,
                    obs: vec![(s as f32 * 0.1).sin(), 0.5],
                    action: vec![0.25, -0.5],
                    reward: -1.0,
                    terms: RewardTerms { action: -1.0, ..Default::default() },
                    next_obs: vec![(s as f32 * 0.1 + 0.1).sin(), 0.5],
                    terminated: false,
                    truncated: s % 20 == 19,
                })
                .collect(),
        }
    }

    struct Run {
        acks: Vec<u64>,
        progress: Vec<kgrl_protocol::TrainingProgress>,
        versions: Vec<u64>,
        finished: Finished,
        ready: Ready,
    }

    /// A training thread started on `cfg`, and the test's ends of its channels.
    struct Started {
        tx: std::sync::mpsc::SyncSender<TransitionBatch>,
        out_rx: mpsc::UnboundedReceiver<Outbound>,
        weights_rx: watch::Receiver<Option<Published>>,
        snap_rx: watch::Receiver<Snapshot>,
        shared: Arc<Shared>,
        handle: JoinHandle<Result<Finished, ServiceError>>,
        ready: Ready,
    }

    fn start(cfg: &ServiceConfig, resume: bool) -> Started {
        let (tx, inbox) = sync_channel(64);
        let (outbox, out_rx) = mpsc::unbounded_channel();
        let (weights, weights_rx) = watch::channel(None);
        let (snapshot, snap_rx) = watch::channel(Snapshot::default());
        let (ready_tx, ready_rx) = oneshot::channel();
        let shared = Arc::new(Shared::default());
        let args = TrainerArgs {
            cfg: cfg.clone(),
            checkpoint_dir: cfg.checkpoint.dir.clone(),
            resume,
            max_updates: None,
            exit_after: None,
        };
        let ch = Channels { inbox, shared: shared.clone(), outbox, weights, snapshot, ready: ready_tx };
        let handle = spawn(args, ch).unwrap();
        let ready = ready_rx.blocking_recv().unwrap().unwrap();
        Started { tx, out_rx, weights_rx, snap_rx, shared, handle, ready }
    }

    /// Feed `batches` to a training thread, wait for `updates` gradient steps, stop it.
    fn run(cfg: &ServiceConfig, resume: bool, batches: Vec<TransitionBatch>, updates: u64) -> Run {
        let Started { tx, mut out_rx, mut weights_rx, snap_rx, shared, handle, ready } = start(cfg, resume);
        for b in batches {
            tx.send(b).unwrap();
        }
        let mut versions = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(60);
        while snap_rx.borrow().updates < updates {
            assert!(Instant::now() < deadline, "training thread stuck at {:?}", *snap_rx.borrow());
            if weights_rx.has_changed().unwrap_or(false) {
                versions.extend(weights_rx.borrow_and_update().as_ref().map(|p| p.version));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        shared.stop.store(true, Ordering::Relaxed);
        let finished = handle.join().unwrap().unwrap();
        versions.extend(weights_rx.borrow_and_update().as_ref().map(|p| p.version));
        versions.dedup();
        let (mut acks, mut progress) = (Vec::new(), Vec::new());
        while let Ok(Outbound::Ack { payload, .. }) = out_rx.try_recv() {
            match kgrl_protocol::decode(&payload).unwrap().body {
                Body::TransitionAck(a) => acks.push(a.next_expected),
                Body::TrainingProgress(p) => progress.push(p),
                other => panic!("unexpected {}", other.kind()),
            }
        }
        Run { acks, progress, versions, finished, ready }
    }

    /// Tiny networks, a publish every 8 updates, checkpoints in `dir` only on shutdown.
    fn small_config(dir: &Path) -> ServiceConfig {
        ServiceConfig {
            tqc: TqcConfig {
                learning_starts: 16,
                batch_size: 8,
                buffer_size: 500,
                net_arch: vec![16, 16],
                threads: Some(1),
                device: DeviceChoice::Cpu,
                ..TqcConfig::thesis_sim()
            },
            publish: PublishSettings { every_updates: 8, every_seconds: 0.0 },
            checkpoint: CheckpointSettings { dir: dir.to_path_buf(), every_updates: 0, keep_last: 1 },
            ..ServiceConfig::default()
        }
    }

    #[test]
    fn a_drain_takes_at_most_one_queue_s_worth() {
        let (tx, inbox) = sync_channel(16);
        (0..10).for_each(|i| tx.send(i).unwrap());
        let mut got = Vec::new();
        assert_eq!(drain_at_most(&inbox, 4, |i| got.push(i)), 4);
        assert_eq!(got, [0, 1, 2, 3], "the oldest first");
        assert_eq!(drain_at_most(&inbox, 100, |i| got.push(i)), 6, "then what is left");
        assert_eq!(got, (0..10).collect::<Vec<_>>());
        assert_eq!(drain_at_most(&inbox, 4, |i| got.push(i)), 0, "an empty queue: none, no waiting");
    }

    #[test]
    fn trains_acks_publishes_checkpoints_and_resumes() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = small_config(dir.path());
        // 48 new transitions (one duplicate batch): entitled = 8·(48/8 − 16/8) = 32 updates.
        let batches = vec![batch("a0", 0..16), batch("a0", 8..16), batch("a0", 16..48)];
        let r = run(&cfg, false, batches, 32);
        assert_eq!(r.acks, vec![16, 16, 48]);
        // Training caught up with everything stored: the last progress says so, with the last
        // version; progress never goes back.
        let last = r.progress.last().unwrap();
        assert_eq!((last.trained_through, last.policy_version), (48, 4), "{:?}", r.progress);
        assert!(
            r.progress.windows(2).all(|w| w[0].trained_through < w[1].trained_through),
            "{:?}",
            r.progress
        );
        assert_eq!(r.finished.updates, 32);
        // First weights after the first gradient steps, then every 8 updates: 4 versions.
        assert_eq!(r.finished.policy_version, 4);
        assert_eq!(r.versions.last(), Some(&4));
        assert!(r.versions.windows(2).all(|w| w[0] < w[1]), "{:?}", r.versions);
        assert!(r.ready.restored_from.is_none());
        let v_before = r.finished.policy_version;
        let side = sidecar_of(&r.finished.final_checkpoint);
        let state: ServiceState = serde_json::from_slice(&std::fs::read(&side).unwrap()).unwrap();
        assert_eq!(state.acks.next_expected("a0"), Some(48));
        assert_eq!(state.duplicates, 8);

        // Resume: counters, acks and version continue; no burst; old data is a duplicate.
        let r2 = run(&cfg, true, vec![batch("a0", 40..56)], 32 + 8);
        assert_eq!(r2.ready.restored_from.as_deref(), Some(r.finished.final_checkpoint.as_path()));
        assert_eq!((r2.ready.updates, r2.ready.env_steps), (32, 48));
        assert_eq!(r2.acks, vec![56]);
        // Resumed: what was stored before counts as trained (no burst), the new 8 get their 8 steps.
        assert_eq!(r2.progress.iter().map(|p| p.trained_through).collect::<Vec<_>>(), vec![56]);
        assert_eq!(r2.finished.updates, 40);
        assert!(r2.versions.iter().all(|&v| v > v_before), "{:?} after {v_before}", r2.versions);
        // The restored policy is served at once (v5), then once more after 8 updates (v6).
        assert_eq!(r2.finished.policy_version, v_before + 2);
        // keep_last = 1: one checkpoint and its sidecar, and the newest version published.
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name()).collect();
        assert_eq!(names.len(), 3, "{names:?}");
        // The final checkpoint tightened the bound written ahead of the publications.
        assert_eq!(read_published_version(dir.path()).unwrap(), Some(v_before + 2));
    }

    #[test]
    fn a_non_finite_update_stops_training_keeps_the_last_good_weights_and_names_the_fault() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = small_config(dir.path());
        cfg.publish = PublishSettings { every_updates: 1, every_seconds: 0.0 };
        cfg.env.max_agents = 1;
        let Started { tx, weights_rx, snap_rx, shared, handle, .. } = start(&cfg, false);
        // Good data first, then (past the screening a live learner does) rewards at f32::MAX.
        tx.send(batch("a0", 0..32)).unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        while snap_rx.borrow().policy_version == 0 {
            assert!(Instant::now() < deadline, "no weights from the good data");
            std::thread::sleep(Duration::from_millis(5));
        }
        let mut poison = batch("a0", 32..200);
        for t in &mut poison.transitions {
            t.reward = f32::MAX;
        }
        tx.send(poison).unwrap();
        // A second agent is over `max_agents = 1`: refused and counted.
        tx.send(batch("a1", 0..8)).unwrap();
        while snap_rx.borrow().fault.is_none() {
            assert!(Instant::now() < deadline, "no fault: {:?}", *snap_rx.borrow());
            std::thread::sleep(Duration::from_millis(5));
        }
        let fault = snap_rx.borrow().fault.clone().unwrap();
        assert!(fault.contains(" is "), "{fault}");
        let published = weights_rx.borrow().as_ref().map(|p| p.version).unwrap();
        let updates = snap_rx.borrow().updates;
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(snap_rx.borrow().updates, updates, "no gradient step after the fault");
        assert_eq!(weights_rx.borrow().as_ref().map(|p| p.version), Some(published), "no push after it");
        let w = kgrl_protocol::decode(&weights_rx.borrow().as_ref().unwrap().payload.to_bytes()).unwrap();
        assert!(matches!(w.body, Body::PolicyWeights(_)), "the last good weights are valid");
        assert_eq!(shared.rejected.load(Ordering::Relaxed), 1, "the agent over the limit");
        shared.stop.store(true, Ordering::Relaxed);
        let e = handle.join().unwrap().unwrap_err();
        assert!(matches!(e, ServiceError::NonFinite(_)), "{e}");
        assert!(e.to_string().contains("no final checkpoint of a non-finite state"), "{e}");
        assert!(CheckpointManager::new(dir.path(), 1).unwrap().list().unwrap().is_empty());
    }

    #[test]
    fn the_version_bound_is_written_ahead_of_the_versions_it_covers() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = small_config(dir.path());
        let (out_tx, _out_rx) = mpsc::unbounded_channel();
        let (weights, _weights_rx) = watch::channel(None);
        let (snapshot, _snapshot_rx) = watch::channel(Snapshot::default());
        let args = TrainerArgs {
            cfg: cfg.clone(),
            checkpoint_dir: dir.path().to_path_buf(),
            resume: false,
            max_updates: None,
            exit_after: None,
        };
        let mut t = Trainer::new(args, Arc::new(Shared::default()), out_tx, weights, snapshot).unwrap();
        // The file is replaced (a new inode) whenever it is written.
        let inode = || {
            std::os::unix::fs::MetadataExt::ino(
                &std::fs::metadata(published_version_path(dir.path())).unwrap(),
            )
        };
        t.publish();
        // Version 1 went out: the bound covers it and the next VERSIONS_RESERVED − 1 ahead.
        assert_eq!(read_published_version(dir.path()).unwrap(), Some(VERSIONS_RESERVED));
        let before = inode();
        for _ in 2..VERSIONS_RESERVED {
            t.publish();
        }
        assert_eq!(t.learner.counters.policy_version, VERSIONS_RESERVED - 1);
        assert_eq!(inode(), before, "no rewrite while the versions are covered");
        // The block's last version goes out, and right after it the next block is reserved, so
        // that version VERSIONS_RESERVED + 1 is covered before it exists.
        t.publish();
        assert_eq!(t.learner.counters.policy_version, VERSIONS_RESERVED);
        assert_eq!(read_published_version(dir.path()).unwrap(), Some(2 * VERSIONS_RESERVED));
        let before = inode();
        t.publish();
        assert_eq!(inode(), before, "version VERSIONS_RESERVED + 1 was covered already");
        // A checkpoint tightens it to the newest version handed out.
        t.save().unwrap();
        assert_eq!(read_published_version(dir.path()).unwrap(), Some(VERSIONS_RESERVED + 1));
    }

    #[test]
    fn versions_published_after_the_checkpoint_are_not_reused_after_a_crash() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = small_config(dir.path());
        let r = run(&cfg, false, vec![batch("a0", 0..48)], 32);
        assert_eq!(r.finished.policy_version, 4);
        // As if versions 5..=9 went out after that checkpoint before the process was killed.
        write_atomic(&published_version_path(dir.path()), b"9").unwrap();
        let r2 = run(&cfg, true, vec![], 0);
        assert_eq!(r2.versions.first(), Some(&10), "{:?}", r2.versions);
        std::fs::write(published_version_path(dir.path()), "nine").unwrap();
        let e = Trainer::new(
            TrainerArgs {
                cfg: cfg.clone(),
                checkpoint_dir: dir.path().to_path_buf(),
                resume: true,
                max_updates: None,
                exit_after: None,
            },
            Arc::new(Shared::default()),
            mpsc::unbounded_channel().0,
            watch::channel(None).0,
            watch::channel(Snapshot::default()).0,
        )
        .err()
        .expect("a damaged version file is refused");
        assert!(matches!(e, ServiceError::Checkpoint(CheckpointError::Corrupt(_))), "{e}");
        assert!(e.to_string().contains("published-version: not a policy version"), "{e}");
    }
}
