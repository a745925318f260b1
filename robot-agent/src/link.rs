//! The agent's network side: everything Zenoh, on its own thread, never on the control thread.
//!
//! * drains the control loop's [`StepRecord`] queue, numbers transitions with the agent's
//!   sequence numbers and publishes [`TransitionBatch`]es on `<prefix>/agent/<id>/transitions`;
//! * keeps every transition the learner has not checkpointed (`durable_through` of the
//!   [`TransitionAck`]s on `<prefix>/agent/<id>/ack`) in a bounded resend buffer, and publishes
//!   those from the learner's `next_expected` on again when no ack moved for `resend_after` (after
//!   a disconnect, say) or at once when `next_expected` went back (a learner restarted from its
//!   checkpoint after a crash); a full buffer drops its oldest entry and counts it, and every batch
//!   says which is the oldest kept (`oldest_kept`), so that the learner skips what can never come;
//! * numbers its transitions within its *stream*, the process's start time: a restarted agent is
//!   a new stream the learner follows from its first batch, and acks of another stream are not
//!   this process's;
//! * publishes [`EpisodeSummary`]s on `<prefix>/agent/<id>/episodes`, and answers queries on
//!   that key (`?from=N`) with the last 4096 it put, for a subscriber that missed some, and
//!   applies the operator's labels and manual rewards to them ([`EpisodeHistory`]);
//! * receives [`PolicyWeights`] (subscriber on `<prefix>/learner/policy`, plus one query at start
//!   for a late joiner and one whenever the learner's liveliness token comes back) into the
//!   latest-only [`WeightMailbox`];
//! * publishes every `state_every`-th step as an [`AgentState`] on `<prefix>/agent/<id>/state`
//!   (for viewers and the experiment runner's exploration plots);
//! * publishes an [`AgentStatus`] every `status_every` (and once more, with the final counters,
//!   when it stops) on `<prefix>/agent/<id>/status`, with the learner link state taken from the
//!   learner's Zenoh liveliness token (`<prefix>/learner/alive`), not from TCP;
//! * puts the agent's [`AgentRunConfig`] once at start on `<prefix>/agent/<id>/config` (what a
//!   re-simulation of the run needs, [`crate::resim`]);
//! * answers queries on `<prefix>/agent/<id>/primitive` with the agent's [`PrimitiveSummary`]
//!   (demonstrations, reference, null trajectory, exploration bound), and puts it once at start;
//! * declares the agent's own liveliness token `<prefix>/agent/<id>/alive`.
//!
//! The thread sleeps between batches: the control loop wakes it when a batch is queued or an
//! episode ends ([`AgentLink::queue_waker`] → [`QueueWaker`]), and its clocked work runs at
//! least every [`LINK_STEP_WAIT`] while steps come ([`LINK_IDLE_WAIT`] when idle). Without a
//! waker it polls the queue every [`LINK_POLL`].
//!
//! The ack key also carries the learner's [`kgrl_protocol::TrainingProgress`] (`trained_through`,
//! `policy_version`); [`AgentLink::wait_for_learner`] uses it to keep an agent in lockstep with
//! the learner at episode boundaries. A push the agent never received (a link that dropped it,
//! a shared-memory chunk invalidated in transit) does not stall that wait: once training has
//! caught up and the announced version is still missing after [`WEIGHT_REFETCH_AFTER`], the
//! agent asks the learner's policy queryable for its latest weights (again every
//! [`WEIGHT_REFETCH_AFTER`], counted in [`LinkCounters::weights_refetched`]).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::{
    decode, decode_body, encode, AgentRunConfig, AgentState, AgentStatus, Body, CommandKind, CommandTarget,
    Envelope, EpisodeSummary, Header, KeySpace, LinkState, Method, Phase, PrimitiveSummary, SuccessSource,
    Transition, TransitionBatch,
};
use zenoh::Wait;

use crate::control::{EpisodeRecord, LoopCounters, QueueWaker, StepRecord, WeightMailbox};
use crate::episode_history::EpisodeHistory;
use crate::event_count::EventCount;
use crate::net::{zenoh_error, NetError};

/// Settings of the link.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    pub agent_id: String,
    /// This process's stream ([`TransitionBatch::stream`]): its start time, ns since the epoch.
    pub stream: u64,
    pub keys: KeySpace,
    pub method: Method,
    /// Transitions per published batch (a batch is also sent at every episode end).
    pub batch_size: usize,
    /// Transitions kept for resending (everything the learner has not checkpointed).
    pub resend_capacity: usize,
    /// Resend everything unacknowledged when no ack has advanced for this long.
    pub resend_after: Duration,
    /// Publish every `state_every`-th step as an `AgentState` (0 = none).
    pub state_every: u32,
    /// Period of `AgentStatus`.
    pub status_every: Duration,
    /// Served on `<prefix>/agent/<id>/primitive`.
    pub primitive: Option<PrimitiveSummary>,
    /// Run episodes from the start (`false`: wait for the operator's `Start`).
    pub start_running: bool,
    /// Put once at start on `<prefix>/agent/<id>/config` (what a re-simulation needs; see
    /// [`crate::resim`]).
    pub run_config: Option<AgentRunConfig>,
    /// Refusals counted by the agent's other subscriptions (its target estimates,
    /// [`crate::target::TargetEstimates::rejected`]), added to `AgentStatus::rejected_messages`.
    pub also_rejected: Option<Arc<AtomicU64>>,
    /// A `TrainingProgress` announcing a policy version further than this past the version in
    /// use is refused: the control loop's [`crate::policy::PolicyLimits::max_version_jump`],
    /// taken from the same `PolicyLimits` (`robot-agent run` builds both from one).
    pub max_version_jump: u64,
}

/// Counters of the link, shared with the agent's status.
#[derive(Debug, Default)]
pub struct LinkCounters {
    pub published: AtomicU64,
    pub resent: AtomicU64,
    pub dropped: AtomicU64,
    /// Next sequence number the learner expects (everything below is acknowledged), as of its
    /// latest ack: it goes back when a learner restarts from an older checkpoint.
    pub acked: AtomicU64,
    /// Everything below is in the learner's newest checkpoint (no longer kept for resending).
    pub durable: AtomicU64,
    /// The learner's `next_expected` went back: resend from it at once.
    pub rewound: AtomicBool,
    pub next_seq: AtomicU64,
    pub weights_received: AtomicU64,
    /// Queries for the learner's latest weights sent because a lockstep wait found training
    /// caught up but the announced policy version missing ([`AgentLink::wait_for_learner`]).
    pub weights_refetched: AtomicU64,
    pub bad_messages: AtomicU64,
    /// Errors of the link thread (a message refused by `encode`, a put that failed): counted, the
    /// message dropped, the thread goes on.
    pub link_errors: AtomicU64,
    /// The latest link error, named (for `AgentStatus::last_link_error`).
    pub last_link_error: Mutex<Option<String>>,
    /// From `TrainingProgress`: every transition below this has had its gradient steps.
    pub trained_through: AtomicU64,
    /// From `TrainingProgress`: the newest policy version when training last caught up.
    pub ack_policy_version: AtomicU64,
    /// The learner's liveliness token is visible.
    pub learner_alive: AtomicBool,
    /// Bumped whenever something [`AgentLink::wait_for_learner`] looks at changes (training
    /// progress, weights posted, the learner's token, an operator command), so that the wait
    /// sleeps instead of polling.
    pub learner_events: EventCount,
    /// The token has been seen at least once (a later appearance is a learner coming back).
    pub learner_seen: AtomicBool,
    pub states_published: AtomicU64,
    /// The agent waits for a fresh target estimate before its next episode (phase
    /// `WaitingForTarget`).
    pub waiting_for_target: AtomicBool,
    /// Operator commands (thesis §4.3), set by the command subscriber.
    pub operator: Arc<OperatorFlags>,
}

/// What the operator's `Command`s asked for; read by the agent's main loop and (e-stop) by the
/// control thread at every step.
#[derive(Debug)]
pub struct OperatorFlags {
    /// Run episodes (cleared by an e-stop; set by `Start`).
    pub running: AtomicBool,
    /// Stop after the current episode (`Stop`).
    pub stop: AtomicBool,
    /// Emergency stop: the control loop ends the episode at once and commands nothing more.
    pub estop: Arc<AtomicBool>,
    /// The control loop's thread ([`OperatorFlags::wake_on_estop`]): unparked by an e-stop, so
    /// that a fixed-rate loop waiting out its period stops at once.
    pub control_thread: OnceLock<Thread>,
    /// The send time (`Header::stamp_ns`) of the latest e-stop command: with the control loop's
    /// [`EpisodeRecord::estop_seen_ns`] it gives the e-stop's latency, sender to control loop.
    pub estop_sent_ns: AtomicU64,
    /// SIGINT / SIGTERM: the control loop ends the episode at once (truncated, like an e-stop but
    /// not counted as one) and the agent stops as on `Stop` (it sends what is queued, waits for
    /// the learner's acks and finishes its log).
    pub interrupt: Arc<AtomicBool>,
    /// `PauseTraining`: the learner does not train, so the agent does not wait for it.
    pub training_paused: AtomicBool,
    pub commands: AtomicU64,
    /// The adapter fault the agent stopped on (status phase `Fault`); `Start` clears it.
    pub fault: Mutex<Option<String>>,
    /// `Label` / `ManualReward` commands for the link thread, which re-publishes the episode's
    /// summary with them applied.
    pub corrections: ArrayQueue<CommandKind>,
}

impl Default for OperatorFlags {
    fn default() -> Self {
        Self::new(true)
    }
}

impl OperatorFlags {
    pub fn new(running: bool) -> Self {
        Self {
            running: AtomicBool::new(running),
            stop: AtomicBool::new(false),
            estop: Arc::new(AtomicBool::new(false)),
            control_thread: OnceLock::new(),
            estop_sent_ns: AtomicU64::new(0),
            interrupt: Arc::new(AtomicBool::new(false)),
            training_paused: AtomicBool::new(false),
            commands: AtomicU64::new(0),
            fault: Mutex::new(None),
            corrections: ArrayQueue::new(256),
        }
    }

    /// Registers the calling thread as the control loop's: an e-stop unparks it.
    pub fn wake_on_estop(&self) {
        let _ = self.control_thread.set(std::thread::current());
    }

    /// Records the fault the agent stopped on and holds it (not running) until `Start`.
    pub fn set_fault(&self, why: String) {
        self.running.store(false, Ordering::Relaxed);
        if let Ok(mut f) = self.fault.lock() {
            *f = Some(why);
        }
    }

    pub fn fault(&self) -> Option<String> {
        self.fault.lock().ok().and_then(|f| f.clone())
    }

    /// Applies one command meant for this agent.
    pub fn apply(&self, kind: &CommandKind) {
        self.commands.fetch_add(1, Ordering::Relaxed);
        match kind {
            CommandKind::Start => {
                self.estop.store(false, Ordering::Relaxed);
                if let Some(f) = self.fault.lock().ok().and_then(|mut f| f.take()) {
                    tracing::info!("operator: fault cleared ({f})");
                }
                self.running.store(true, Ordering::Relaxed);
                tracing::info!("operator: start");
            }
            CommandKind::Stop => {
                self.stop.store(true, Ordering::Relaxed);
                tracing::info!("operator: stop after this episode");
            }
            CommandKind::EStop => {
                self.estop.store(true, Ordering::Release);
                if let Some(t) = self.control_thread.get() {
                    t.unpark();
                }
                self.running.store(false, Ordering::Relaxed);
                tracing::warn!("operator: EMERGENCY STOP (send Start to resume)");
            }
            CommandKind::PauseTraining(p) => {
                self.training_paused.store(*p, Ordering::Relaxed);
                tracing::info!("operator: training {}", if *p { "paused" } else { "resumed" });
            }
            CommandKind::Label { episode_id, .. } | CommandKind::ManualReward { episode_id, .. } => {
                if self.corrections.push(kind.clone()).is_err() {
                    tracing::warn!(
                        episode_id,
                        "operator: too many labels/rewards waiting; this one is dropped"
                    );
                }
            }
            CommandKind::Discard => {
                tracing::info!("operator: `discard` is for demonstration recording; ignored")
            }
        }
    }
}

impl LinkCounters {
    /// Counts a link-thread error and keeps its text as the latest (cut to the protocol's text
    /// limit at a character boundary).
    pub fn note_link_error(&self, what: &str, e: &dyn std::fmt::Display) {
        let n = self.link_errors.fetch_add(1, Ordering::Relaxed) + 1;
        let mut text = format!("{what}: {e}");
        if text.len() > kgrl_protocol::limits::MAX_TEXT_BYTES {
            let mut cut = kgrl_protocol::limits::MAX_TEXT_BYTES;
            while !text.is_char_boundary(cut) {
                cut -= 1;
            }
            text.truncate(cut);
        }
        tracing::warn!(link_errors = n, "link: {text} (dropped; the link goes on)");
        if let Ok(mut last) = self.last_link_error.lock() {
            *last = Some(text);
        }
    }

    pub fn unacked(&self) -> u64 {
        self.next_seq.load(Ordering::Relaxed).saturating_sub(self.acked.load(Ordering::Relaxed))
    }

    pub fn learner_link(&self) -> LinkState {
        if self.learner_alive.load(Ordering::Relaxed) {
            LinkState::Connected
        } else {
            LinkState::Disconnected
        }
    }
}

/// How [`AgentLink::wait_for_learner`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LearnerSync {
    /// Training covers every transition sent and the newest weights are here.
    InStep { policy_version: u64 },
    /// No learner liveliness token: nothing to wait for (act on the last weights).
    NoLearner,
    /// Training is paused by the operator (or the agent is e-stopped): nothing to wait for.
    Paused,
    /// The deadline passed first.
    TimedOut,
    /// The agent is stopping (the operator's `Stop`, SIGINT / SIGTERM): no next episode to wait for.
    Stopping,
}

/// What the link thread shares with [`AgentLink`] and the Zenoh callbacks.
#[derive(Debug, Default)]
struct LinkShared {
    /// Send partial batches at once (set by [`AgentLink::shutdown`] before the wait for acks).
    drain: AtomicBool,
    /// Send what is left, put the last status and leave.
    stop: AtomicBool,
    /// The episode summaries put: for recovery queries and the operator's corrections.
    history: Mutex<EpisodeHistory>,
    /// The link thread, for [`LinkShared::wake`].
    thread: OnceLock<Thread>,
    /// Set by [`LinkShared::wake`]: the link thread polls again for [`LINK_LINGER`].
    nudged: AtomicBool,
    /// A [`QueueWaker`] was handed to the control loop ([`AgentLink::queue_waker`]): while steps
    /// come the link thread sleeps until a batch is full or an episode ends (at most
    /// [`LINK_STEP_WAIT`]) instead of polling every [`LINK_POLL`].
    loop_wakes: AtomicBool,
}

impl LinkShared {
    /// Work for the link thread is coming or waiting (an episode starts, a summary is queued,
    /// a resend or a stop is asked for): out of its idle wait now, and poll again.
    fn wake(&self) {
        self.nudged.store(true, Ordering::Release);
        if let Some(t) = self.thread.get() {
            t.unpark();
        }
    }
}

/// Without a [`QueueWaker`], the link thread polls its step queue this often while steps come
/// in (and for [`LINK_LINGER`] after the last one or after a [`LinkShared::wake`]).
const LINK_POLL: Duration = Duration::from_millis(1);
/// While steps come and the control loop wakes the link thread ([`AgentLink::queue_waker`]):
/// its longest sleep between two batches, so that a partial batch's `AgentState`s (viewers) and
/// the clocked work go out at least this often.
const LINK_STEP_WAIT: Duration = Duration::from_millis(10);
/// How long the link thread goes on polling after the last step before it parks.
const LINK_LINGER: Duration = Duration::from_millis(50);
/// The longest idle wait of a parked link thread: what it does on a clock (status, resends
/// after `resend_after`) runs at least this often.
const LINK_IDLE_WAIT: Duration = Duration::from_millis(20);
/// The longest sleep of a lockstep wait between two checks, for what does not notify
/// [`LinkCounters::learner_events`] (a signal setting the operator's stop flag).
const LOCKSTEP_RECHECK: Duration = Duration::from_millis(50);

/// How long a lockstep wait tolerates training caught up but the announced policy version
/// missing before it asks the learner's policy queryable for the latest weights.
pub const WEIGHT_REFETCH_AFTER: Duration = Duration::from_secs(1);

/// Handles every encoded `PolicyWeights` message, whether pushed or answered to a query.
type WeightsHandler = Arc<dyn Fn(&[u8]) + Send + Sync>;

/// A running link thread.
pub struct AgentLink {
    pub counters: Arc<LinkCounters>,
    pub episodes: Arc<ArrayQueue<EpisodeRecord>>,
    shared: Arc<LinkShared>,
    loop_counters: Arc<LoopCounters>,
    /// Queries `<prefix>/learner/policy` for the latest weights (on a thread of its own).
    fetch_weights: Box<dyn Fn() + Send + Sync>,
    /// Transitions per batch (`LinkConfig::batch_size`), for [`AgentLink::queue_waker`].
    batch_size: usize,
    handle: Option<JoinHandle<Result<(), NetError>>>,
    /// Set when the link thread has ended, however (returned, panicked): the control loop stops
    /// commanding ([`crate::control::ControlLoop::link_lost`]).
    lost: Arc<AtomicBool>,
    /// The subscribers, queryables and tokens. Owned here, not by the link thread: the e-stop
    /// and the other commands keep arriving whatever becomes of the publishing side.
    _subscriptions: Box<dyn std::any::Any + Send>,
}

/// Sets its flag when dropped: on the link thread's way out, by return or by panic.
struct SetOnDrop(Arc<AtomicBool>);

impl Drop for SetOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Weights payloads waiting for the weights thread (a push of the largest policy takes tens of
/// milliseconds to validate: never on Zenoh's receive thread, where it would hold up the e-stop
/// behind it). Over this many waiting, a push is dropped and counted.
const WEIGHTS_QUEUE: usize = 4;

/// Asks the learner's policy queryable for its latest weights on a thread of its own and hands
/// every reply to `on_weights` (duplicates are harmless: the mailbox keeps the newest version).
fn query_latest_weights(session: &zenoh::Session, key: String, on_weights: WeightsHandler) {
    let session = session.clone();
    std::thread::spawn(move || {
        if let Ok(replies) = session.get(key).timeout(Duration::from_secs(2)).wait() {
            while let Ok(r) = replies.recv() {
                if let Ok(s) = r.result() {
                    on_weights(&s.payload().to_bytes());
                }
            }
        }
    });
}

impl AgentLink {
    /// Starts the link thread on `session`.
    pub fn spawn(
        session: zenoh::Session,
        cfg: LinkConfig,
        steps: Arc<ArrayQueue<StepRecord>>,
        mailbox: WeightMailbox,
        loop_counters: Arc<LoopCounters>,
    ) -> Result<Self, NetError> {
        let counters = Arc::new(LinkCounters {
            operator: Arc::new(OperatorFlags::new(cfg.start_running)),
            ..LinkCounters::default()
        });
        let episodes = Arc::new(ArrayQueue::new(1024));
        let shared = Arc::new(LinkShared::default());
        let batch_size = cfg.batch_size;

        // Weights: subscriber into the mailbox, and one query for whatever is latest.
        let (mb, c) = (mailbox.clone(), counters.clone());
        let on_weights = move |bytes: &[u8]| match decode_body(bytes, "PolicyWeights") {
            Ok(Envelope { body: Body::PolicyWeights(w), .. }) => {
                c.weights_received.fetch_add(1, Ordering::Relaxed);
                mb.post(w);
                c.learner_events.notify();
            }
            Ok(_) => {}
            Err(e) => {
                c.bad_messages.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("rejected policy weights: {e}");
            }
        };
        let on_weights: WeightsHandler = Arc::new(on_weights);
        // Zenoh's receive thread only hands the payload over (a reference count, no copy).
        let (weights_tx, weights_rx) = std::sync::mpsc::sync_channel::<zenoh::bytes::ZBytes>(WEIGHTS_QUEUE);
        let ow = on_weights.clone();
        std::thread::Builder::new().name("agent-weights".into()).spawn(move || {
            while let Ok(payload) = weights_rx.recv() {
                ow(&payload.to_bytes());
            }
        })?;
        let c = counters.clone();
        let weights_sub = session
            .declare_subscriber(cfg.keys.learner_policy())
            .callback(move |s| {
                // The version, kind and size from the first bytes, before anything is queued.
                let payload = s.payload();
                let mut prefix = [0u8; kgrl_protocol::PREAMBLE_BYTES];
                let (mut n, mut reader) = (0, payload.reader());
                while n < prefix.len() {
                    match std::io::Read::read(&mut reader, &mut prefix[n..]) {
                        Ok(0) | Err(_) => break,
                        Ok(k) => n += k,
                    }
                }
                if let Err(e) = kgrl_protocol::peek_kind(&prefix[..n], payload.len(), "PolicyWeights") {
                    c.bad_messages.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("rejected policy weights: {e}");
                    return;
                }
                if weights_tx.try_send(payload.clone()).is_err() {
                    c.bad_messages.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        "rejected policy weights: {WEIGHTS_QUEUE} pushes already wait to be checked (a flood?)"
                    );
                }
            })
            .wait()
            .map_err(zenoh_error("declaring the policy-weights subscriber"))?;
        let (c, sh, lc) = (counters.clone(), shared.clone(), loop_counters.clone());
        let (agent, stream, max_jump) = (cfg.agent_id.clone(), cfg.stream, cfg.max_version_jump);
        let ack_sub = session
            .declare_subscriber(cfg.keys.agent_ack(&cfg.agent_id)?)
            .callback(move |s| match decode(&s.payload().to_bytes()) {
                Ok(Envelope { body: Body::TransitionAck(a), .. })
                    if a.agent_id == agent && a.stream == stream =>
                {
                    // Nothing can be acknowledged that was never sent: a forged ack from the future
                    // would empty the resend buffer.
                    let sent = c.next_seq.load(Ordering::Relaxed);
                    if a.next_expected > sent {
                        c.bad_messages.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(
                            "rejected ack: next_expected {} is past the {sent} transitions this agent has numbered",
                            a.next_expected
                        );
                        return;
                    }
                    // The latest ack rules (the learner's acks come in order): after a learner
                    // crash and `--resume` it asks again from its checkpoint.
                    let before = c.acked.swap(a.next_expected, Ordering::Relaxed);
                    if a.next_expected < before {
                        tracing::warn!(
                            next_expected = a.next_expected,
                            before,
                            "the learner went back (restarted from a checkpoint): resending"
                        );
                        c.rewound.store(true, Ordering::Relaxed);
                        sh.wake();
                    }
                    c.durable.fetch_max(a.durable_through, Ordering::Relaxed);
                }
                Ok(Envelope { body: Body::TrainingProgress(p), .. })
                    if p.agent_id == agent && p.stream == stream =>
                {
                    let sent = c.next_seq.load(Ordering::Relaxed);
                    let in_use = lc.weight_version.load(Ordering::Relaxed);
                    let known = in_use.max(c.ack_policy_version.load(Ordering::Relaxed));
                    if p.trained_through > sent || p.policy_version > known.saturating_add(max_jump) {
                        c.bad_messages.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(
                            "rejected training progress: trained through {} of {sent} sent, policy version {} \
                             (in use {in_use}, largest plausible step {max_jump})",
                            p.trained_through,
                            p.policy_version
                        );
                        return;
                    }
                    c.ack_policy_version.fetch_max(p.policy_version, Ordering::Relaxed);
                    c.trained_through.fetch_max(p.trained_through, Ordering::Relaxed);
                    c.learner_events.notify();
                }
                Ok(_) => {}
                Err(e) => {
                    c.bad_messages.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("rejected ack: {e}");
                }
            })
            .wait()
            .map_err(zenoh_error("declaring the acknowledgement subscriber"))?;
        // Operator commands: for this agent, or for all.
        let mut command_subs = Vec::new();
        for key in [cfg.keys.agent_command(&cfg.agent_id)?, cfg.keys.command_all()] {
            let (c, sh, me) = (counters.clone(), shared.clone(), cfg.agent_id.clone());
            let apply = move |kind: &CommandKind, sent_ns: u64| {
                if *kind == CommandKind::EStop {
                    c.operator.estop_sent_ns.store(sent_ns, Ordering::Relaxed);
                }
                c.operator.apply(kind);
                c.learner_events.notify();
                sh.wake();
            };
            let c = counters.clone();
            command_subs.push(
                session
                    .declare_subscriber(&key)
                    .callback(move |s| match decode_body(&s.payload().to_bytes(), "Command") {
                        Ok(Envelope { header, body: Body::Command(cmd) }) => match &cmd.target {
                            CommandTarget::All => apply(&cmd.kind, header.stamp_ns),
                            CommandTarget::Agent(id) if *id == me => apply(&cmd.kind, header.stamp_ns),
                            CommandTarget::Agent(_) => {}
                        },
                        Ok(_) => {}
                        Err(e) => {
                            c.bad_messages.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("rejected command: {e}");
                        }
                    })
                    .wait()
                    .map_err(zenoh_error("declaring an operator-command subscriber"))?,
            );
        }
        // Learner presence from its liveliness token (history: a token that exists already counts).
        // When it comes back (a restarted learner, a link restored), ask for its latest weights
        // at once: a learner resumed from a checkpoint put them before this agent was back.
        let c = counters.clone();
        let (ow, requery, policy_key) = (on_weights.clone(), session.clone(), cfg.keys.learner_policy());
        let alive_sub = session
            .liveliness()
            .declare_subscriber(cfg.keys.learner_alive())
            .history(true)
            .callback(move |s| {
                let alive = s.kind() == zenoh::sample::SampleKind::Put;
                let was = c.learner_alive.swap(alive, Ordering::Relaxed);
                let seen_before = c.learner_seen.swap(true, Ordering::Relaxed);
                c.learner_events.notify();
                tracing::info!("learner link {}", if alive { "up" } else { "down" });
                if alive && !was && seen_before {
                    query_latest_weights(&requery, policy_key.clone(), ow.clone());
                }
            })
            .wait()
            .map_err(zenoh_error("declaring the learner-liveliness subscriber"))?;
        let own_token = session
            .liveliness()
            .declare_token(cfg.keys.agent_alive(&cfg.agent_id)?)
            .wait()
            .map_err(zenoh_error("declaring the agent's liveliness token"))?;
        // The run configuration, once, before any transition (recorders listen already). A
        // diagnostic message: refusing it stops re-simulation of this run, not the run.
        if let Some(c) = &cfg.run_config {
            match encode(&Envelope::new(
                Header::new(cfg.agent_id.clone(), 0),
                Body::AgentRunConfig(c.clone()),
            )) {
                Ok(bytes) => session
                    .put(cfg.keys.agent_config(&cfg.agent_id)?, bytes)
                    .wait()
                    .map_err(zenoh_error("putting the run configuration"))?,
                Err(e) => {
                    tracing::warn!("run configuration not published (no re-simulation of this run): {e}")
                }
            }
        }
        // The primitive summary: queryable, and one put for whoever listens already.
        let primitive_key = cfg.keys.agent_primitive(&cfg.agent_id)?;
        let primitive_bytes = match &cfg.primitive {
            Some(p) => Some(encode(&Envelope::new(
                Header::new(cfg.agent_id.clone(), 0),
                Body::PrimitiveSummary(p.clone()),
            ))?),
            None => None,
        };
        let primitive_queryable = match primitive_bytes.clone() {
            Some(bytes) => {
                let key = primitive_key.clone();
                Some(
                    session
                        .declare_queryable(&primitive_key)
                        .callback(move |q| {
                            if let Err(e) = q.reply(&key, bytes.clone()).wait() {
                                tracing::warn!("primitive query reply failed: {e}");
                            }
                        })
                        .wait()
                        .map_err(zenoh_error("declaring the primitive queryable"))?,
                )
            }
            None => None,
        };
        if let Some(bytes) = primitive_bytes {
            session
                .put(&primitive_key, bytes)
                .wait()
                .map_err(zenoh_error("putting the primitive summary"))?;
        }
        query_latest_weights(&session, cfg.keys.learner_policy(), on_weights.clone());
        let fetch_weights: Box<dyn Fn() + Send + Sync> = {
            let (session, key) = (session.clone(), cfg.keys.learner_policy());
            Box::new(move || query_latest_weights(&session, key.clone(), on_weights.clone()))
        };

        // Recovery queries for episode summaries (see `EpisodeHistory`): one reply per kept
        // summary, all on the episodes key, so the querier must not consolidate.
        let (episodes_key, sh) = (cfg.keys.agent_episodes(&cfg.agent_id)?, shared.clone());
        let reply_key = episodes_key.clone();
        let episodes_queryable = session
            .declare_queryable(&episodes_key)
            .callback(move |q| {
                let from = q.parameters().get("from").and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
                let replies = sh.history.lock().unwrap_or_else(|p| p.into_inner()).since(from);
                for envelope in replies {
                    let bytes = match encode(&envelope) {
                        Ok(b) => b,
                        Err(e) => {
                            tracing::warn!("episode summary reply not encoded: {e}");
                            break;
                        }
                    };
                    if let Err(e) = q.reply(&reply_key, bytes).wait() {
                        tracing::warn!("episode summary reply failed: {e}");
                        break;
                    }
                }
            })
            .wait()
            .map_err(zenoh_error("declaring the episodes queryable"))?;
        let (sd, ep, cn, lc) = (shared.clone(), episodes.clone(), counters.clone(), loop_counters.clone());
        let lost = Arc::new(AtomicBool::new(false));
        let on_exit = SetOnDrop(lost.clone());
        let handle = std::thread::Builder::new().name("agent-link".into()).spawn(move || {
            let _on_exit = on_exit;
            let result = run(session, cfg, steps, ep, cn, lc, sd);
            if let Err(e) = &result {
                tracing::error!("the agent's link thread ended: {e:#}");
            }
            result
        })?;
        let subscriptions = Box::new((
            weights_sub,
            ack_sub,
            alive_sub,
            own_token,
            primitive_queryable,
            episodes_queryable,
            command_subs,
        ));
        let _ = shared.thread.set(handle.thread().clone());
        Ok(Self {
            counters,
            episodes,
            shared,
            loop_counters,
            fetch_weights,
            batch_size,
            handle: Some(handle),
            lost,
            _subscriptions: subscriptions,
        })
    }

    /// Set once the link thread has ended, however: hand it to
    /// [`crate::control::ControlLoop::link_lost`] so that the control loop stops commanding.
    pub fn lost_flag(&self) -> Arc<AtomicBool> {
        self.lost.clone()
    }

    /// Lockstep with the learner, called between episodes once `sent` transitions have been
    /// pushed in total: waits until the learner reports that training covers all of them and
    /// `mailbox` (or the policy in use, `in_use`) holds the newest weights it published. Returns
    /// at once when no learner is alive.
    pub fn wait_for_learner(
        &self,
        sent: u64,
        mailbox: &WeightMailbox,
        in_use: u64,
        timeout: Duration,
    ) -> LearnerSync {
        let deadline = Instant::now() + timeout;
        let mut missing_since: Option<Instant> = None;
        let c = &self.counters;
        loop {
            let seen = c.learner_events.current();
            if !c.learner_alive.load(Ordering::Relaxed) {
                return LearnerSync::NoLearner;
            }
            if c.operator.stop.load(Ordering::Relaxed) {
                return LearnerSync::Stopping;
            }
            if c.operator.training_paused.load(Ordering::Relaxed) || c.operator.estop.load(Ordering::Relaxed)
            {
                return LearnerSync::Paused;
            }
            let version = c.ack_policy_version.load(Ordering::Relaxed);
            let have = mailbox.waiting_version().unwrap_or(0).max(in_use);
            let caught_up = c.trained_through.load(Ordering::Relaxed) >= sent;
            if caught_up && have >= version {
                return LearnerSync::InStep { policy_version: version };
            }
            if caught_up {
                // Trained, but the announced weights never came: ask for them.
                let since = *missing_since.get_or_insert_with(Instant::now);
                if since.elapsed() >= WEIGHT_REFETCH_AFTER {
                    tracing::warn!(
                        version,
                        have,
                        "lockstep: training caught up, policy never arrived; querying the learner"
                    );
                    c.weights_refetched.fetch_add(1, Ordering::Relaxed);
                    (self.fetch_weights)();
                    missing_since = Some(Instant::now());
                }
            } else {
                missing_since = None;
            }
            let now = Instant::now();
            if now >= deadline {
                return LearnerSync::TimedOut;
            }
            c.learner_events.wait_past(seen, (deadline - now).min(LOCKSTEP_RECHECK));
        }
    }

    /// For [`ControlLoop::set_queue_waker`](crate::control::ControlLoop::set_queue_waker): the
    /// control loop wakes this link's thread when a batch of steps is queued or an episode
    /// ends, and the thread sleeps in between (no 1 ms polling while an episode runs).
    pub fn queue_waker(&self) -> QueueWaker {
        self.shared.loop_wakes.store(true, Ordering::Relaxed);
        let thread = self.shared.thread.get().expect("the link thread is set at spawn").clone();
        QueueWaker::new(thread, self.batch_size)
    }

    /// Work for the link thread is coming: an episode is about to start or its summary is
    /// queued. The link thread sleeps between batches (or polls every [`LINK_POLL`] without a
    /// [`QueueWaker`]) and parks when idle (a lockstep wait), so call this before an episode's
    /// first step.
    pub fn wake(&self) {
        self.shared.wake();
    }

    /// Sends what is queued (a partial batch too: an episode cut by a signal ends without a
    /// terminal step), waits up to `grace` for the learner to acknowledge everything (not at all
    /// while no learner's liveliness token is visible: no ack can come), closes the session.
    pub fn shutdown(mut self, grace: Duration) -> Result<(), NetError> {
        let deadline = Instant::now() + grace;
        self.shared.drain.store(true, Ordering::Relaxed);
        self.shared.wake();
        let (c, lc) = (&self.counters, &self.loop_counters);
        let produced = || lc.steps.load(Ordering::Relaxed).saturating_sub(lc.dropped.load(Ordering::Relaxed));
        let outstanding = || c.next_seq.load(Ordering::Relaxed) < produced() || c.unacked() > 0;
        while outstanding() && c.learner_alive.load(Ordering::Relaxed) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared.wake();
        match self.handle.take() {
            Some(h) => h.join().map_err(|_| NetError::Panicked("link"))?,
            None => Ok(()),
        }
    }
}

/// The transition of step record `r`, numbered `seq` (what the learner receives).
pub fn to_transition(r: &StepRecord, seq: u64) -> Transition {
    let (od, ad) = (r.obs_dim as usize, r.act_dim as usize);
    Transition {
        seq,
        episode_id: r.episode_id,
        step: r.step,
        obs: r.obs[..od].to_vec(),
        action: r.action[..ad].to_vec(),
        reward: r.reward,
        terms: r.terms,
        next_obs: r.next_obs[..od].to_vec(),
        terminated: r.terminated,
        truncated: r.truncated,
    }
}

/// The `AgentState` of step record `r` (measured and commanded pose, ζ = the action).
pub fn agent_state(agent_id: &str, r: &StepRecord) -> AgentState {
    let o = r.act_dim as usize;
    AgentState {
        agent_id: agent_id.to_owned(),
        episode_id: r.episode_id,
        step: r.step,
        pose: r.pose[..o].to_vec(),
        commanded_pose: r.commanded[..o].to_vec(),
        wrench: r.wrench,
        zeta: r.action[..o].iter().map(|&a| a as f64).collect(),
        phase: Phase::Running,
    }
}

/// Measures the loop rate between two status messages.
struct StatusClock {
    at: Instant,
    steps: u64,
}

impl StatusClock {
    fn new(c: &LoopCounters) -> Self {
        Self { at: Instant::now(), steps: c.steps.load(Ordering::Relaxed) }
    }

    fn due(&self, every: Duration) -> bool {
        !every.is_zero() && self.at.elapsed() >= every
    }

    fn status(&mut self, cfg: &LinkConfig, link: &LinkCounters, c: &LoopCounters) -> AgentStatus {
        let steps = c.steps.load(Ordering::Relaxed);
        let dt = self.at.elapsed().as_secs_f64();
        let rate = if dt > 0.0 { (steps - self.steps) as f64 / dt } else { 0.0 };
        (self.at, self.steps) = (Instant::now(), steps);
        let accepted = c.weights_received_ns.load(Ordering::Relaxed);
        let op = &link.operator;
        let fault = op.fault();
        let phase = if fault.is_some() {
            Phase::Fault
        } else if op.estop.load(Ordering::Relaxed) {
            Phase::EStopped
        } else if !op.running.load(Ordering::Relaxed) {
            Phase::Paused
        } else if link.waiting_for_target.load(Ordering::Relaxed) {
            Phase::WaitingForTarget
        } else if rate > 0.0 {
            Phase::Running
        } else {
            Phase::Idle
        };
        AgentStatus {
            agent_id: cfg.agent_id.clone(),
            phase,
            method: cfg.method,
            loop_rate_hz: rate,
            deadline_misses: c.deadline_misses.load(Ordering::Relaxed),
            weight_version: c.weight_version.load(Ordering::Relaxed),
            weight_age_s: (accepted != 0)
                .then(|| kgrl_protocol::now_ns().saturating_sub(accepted) as f64 * 1e-9),
            null_space_fallback: c.null_space_fallback.load(Ordering::Relaxed),
            learner_link: link.learner_link(),
            episodes_done: c.episodes.load(Ordering::Relaxed),
            unacked_transitions: link.unacked(),
            dropped_transitions: link.dropped.load(Ordering::Relaxed),
            rejected_weights: c.rejected_weights.load(Ordering::Relaxed),
            corrected_actions: c.corrected_actions.load(Ordering::Relaxed),
            rejected_messages: link.bad_messages.load(Ordering::Relaxed)
                + cfg.also_rejected.as_ref().map_or(0, |r| r.load(Ordering::Relaxed)),
            fault,
            link_errors: link.link_errors.load(Ordering::Relaxed),
            last_link_error: link.last_link_error.lock().ok().and_then(|e| e.clone()),
        }
    }
}

fn summary(cfg: &LinkConfig, r: &EpisodeRecord) -> EpisodeSummary {
    episode_summary(&cfg.agent_id, cfg.method, r)
}

/// The `EpisodeSummary` of episode record `r` of agent `agent_id` running `method`.
pub fn episode_summary(agent_id: &str, method: Method, r: &EpisodeRecord) -> EpisodeSummary {
    let d = r.targets.dims;
    EpisodeSummary {
        agent_id: agent_id.to_owned(),
        episode_id: r.episode_id,
        method,
        episode_return: r.episode_return,
        success: r.success,
        success_source: SuccessSource::Automatic,
        action_cost: r.action_cost,
        obstacle_cost: r.obstacle_cost,
        force_cost: r.force_cost,
        terminal_reward: r.terminal_reward,
        length: r.length,
        truncated: r.truncated,
        target_estimate: r.targets.estimate[..d].to_vec(),
        true_target: r.targets.truth.map(|t| t[..d].to_vec()),
        policy_version: r.policy_version,
        restricted_zone_entries: r.restricted_zone_entries,
        null_space_fallback: r.null_space_fallback,
        rng_word_pos: r.rng_word_pos,
    }
}

/// The oldest sequence number still kept for resending as `batch` goes out (its own first one
/// when nothing older is kept).
fn oldest_kept(kept: &VecDeque<Transition>, batch: &TransitionBatch) -> u64 {
    let first = batch.transitions.first().map_or(0, |t| t.seq);
    kept.front().map_or(first, |t| t.seq.min(first))
}

fn run(
    session: zenoh::Session,
    cfg: LinkConfig,
    steps: Arc<ArrayQueue<StepRecord>>,
    episodes: Arc<ArrayQueue<EpisodeRecord>>,
    counters: Arc<LinkCounters>,
    loop_counters: Arc<LoopCounters>,
    shared: Arc<LinkShared>,
) -> Result<(), NetError> {
    let tkey = cfg.keys.agent_transitions(&cfg.agent_id)?;
    // Transitions are a reliable stream (acked, resent): their puts wait for room in Zenoh's
    // transmit queue rather than drop (`CongestionControl::Drop`, Zenoh's default, drops after
    // 1 ms, and every drop costs a resend of all that follows it). This thread is not the
    // control thread: while it waits, steps queue up behind it (bounded; a fixed-rate control
    // loop counts what does not fit as `dropped`). A link that stays blocked is closed by Zenoh
    // after its `wait_before_close` (5 s by default), and the resend buffer takes over.
    // `Session::put`, not a declared publisher: with agents as clients of the TLS router with
    // access control (tests/tests/fault_e2e.rs), a declared publisher's puts never reached the
    // learner while `Session::put`'s did (a client publisher sends only to subscribers its
    // router has declared to it; which rule withheld that declaration was not traced).
    //
    // No error past this point ends the thread (its subscribers would not go with it, they are
    // owned by `AgentLink`, but the agent would stop publishing): a message `encode` refuses or a
    // put that fails is counted in `link_errors`, named in the status, and dropped.
    let put_transitions = |bytes: Vec<u8>| {
        if let Err(e) =
            session.put(&tkey, bytes).congestion_control(zenoh::qos::CongestionControl::Block).wait()
        {
            counters.note_link_error("transitions not put", &e);
        }
    };
    let put = |key: &str, what: &str, msg: Result<Vec<u8>, kgrl_protocol::EncodeError>| match msg {
        Ok(bytes) => {
            if let Err(e) = session.put(key, bytes).wait() {
                counters.note_link_error(&format!("{what} not put"), &e);
            }
        }
        Err(e) => counters.note_link_error(&format!("{what} not sent"), &e),
    };
    let ekey = cfg.keys.agent_episodes(&cfg.agent_id)?;
    let skey = cfg.keys.agent_state(&cfg.agent_id)?;
    let status_key = cfg.keys.agent_status(&cfg.agent_id)?;
    let mut status_clock = StatusClock::new(&loop_counters);
    let mut header_seq = 0u64;
    let mut envelope = |body: Body| {
        header_seq += 1;
        Envelope::new(Header::new(cfg.agent_id.clone(), header_seq), body)
    };
    let mut pending: Vec<Transition> = Vec::with_capacity(cfg.batch_size);
    // Everything not yet durable at the learner, oldest first (bounded by `resend_capacity`).
    let mut kept: VecDeque<Transition> = VecDeque::new();
    let mut last_progress = (Instant::now(), 0u64);
    let mut dims = (0u32, 0u32);
    // The last step taken from the queue (or wake-up): the thread polls for LINK_LINGER after it.
    let mut last_activity = Instant::now();
    loop {
        let stopping = shared.stop.load(Ordering::Relaxed);
        let mut flush = shared.drain.load(Ordering::Relaxed);
        if shared.nudged.swap(false, Ordering::Acquire) || !steps.is_empty() {
            last_activity = Instant::now();
        }
        while let Some(r) = steps.pop() {
            if cfg.state_every > 0
                && (r.step % cfg.state_every == 0 || r.step == 1 || r.terminated || r.truncated)
            {
                let state = agent_state(&cfg.agent_id, &r);
                put(&skey, "agent state", encode(&envelope(Body::AgentState(state))));
                counters.states_published.fetch_add(1, Ordering::Relaxed);
            }
            flush |= r.terminated || r.truncated;
            // A transition the protocol would refuse (a non-finite value) is dropped here, before
            // it takes a sequence number: the learner sees no gap, the batch is never refused.
            let next = counters.next_seq.load(Ordering::Relaxed);
            let transition = to_transition(&r, next);
            if let Err(e) = kgrl_protocol::Validate::validate(&transition) {
                counters.note_link_error("transition dropped", &e);
                continue;
            }
            counters.next_seq.fetch_add(1, Ordering::Relaxed);
            dims = (r.obs_dim as u32, r.act_dim as u32);
            pending.push(transition);
            if pending.len() >= cfg.batch_size {
                break;
            }
        }
        if !pending.is_empty() && (flush || pending.len() >= cfg.batch_size || stopping) {
            let batch = TransitionBatch {
                agent_id: cfg.agent_id.clone(),
                stream: cfg.stream,
                oldest_kept: 0,
                obs_dim: dims.0,
                act_dim: dims.1,
                transitions: std::mem::take(&mut pending),
            };
            if batch.transitions[0].seq <= counters.acked.load(Ordering::Relaxed) {
                // The resend clock runs only while something is unacknowledged: a first batch
                // after an idle spell (say, a lockstep wait) must not look overdue at once.
                last_progress.0 = Instant::now();
            }
            for t in &batch.transitions {
                if kept.len() >= cfg.resend_capacity {
                    kept.pop_front();
                    counters.dropped.fetch_add(1, Ordering::Relaxed);
                }
                kept.push_back(t.clone());
            }
            let batch = TransitionBatch { oldest_kept: oldest_kept(&kept, &batch), ..batch };
            match encode(&envelope(Body::TransitionBatch(batch.clone()))) {
                Ok(bytes) => put_transitions(bytes),
                Err(e) => counters.note_link_error("transition batch not sent", &e),
            }
            counters.published.fetch_add(batch.transitions.len() as u64, Ordering::Relaxed);
        }
        // Forget what the learner has checkpointed; resend from its `next_expected` when acks
        // stall, or at once when it went back.
        let durable = counters.durable.load(Ordering::Relaxed);
        while kept.front().is_some_and(|t| t.seq < durable) {
            kept.pop_front();
        }
        let acked = counters.acked.load(Ordering::Relaxed);
        let rewound = counters.rewound.swap(false, Ordering::Relaxed);
        // Published but not acknowledged (`pending` is not published yet).
        let sent_through = counters.next_seq.load(Ordering::Relaxed) - pending.len() as u64;
        let missing = sent_through > acked;
        if acked != last_progress.1 && !rewound {
            last_progress = (Instant::now(), acked);
        } else if missing && (rewound || last_progress.0.elapsed() >= cfg.resend_after) {
            let from = kept.partition_point(|t| t.seq < acked);
            let resend: Vec<Transition> = kept.range(from..).cloned().collect();
            for chunk in resend.chunks(cfg.batch_size.max(1)) {
                let batch = TransitionBatch {
                    agent_id: cfg.agent_id.clone(),
                    stream: cfg.stream,
                    // `chunk` is taken from `kept`, so its front is the oldest kept.
                    oldest_kept: kept.front().map_or(chunk[0].seq, |t| t.seq),
                    obs_dim: dims.0,
                    act_dim: dims.1,
                    transitions: chunk.to_vec(),
                };
                match encode(&envelope(Body::TransitionBatch(batch))) {
                    Ok(bytes) => put_transitions(bytes),
                    Err(e) => counters.note_link_error("resent batch not sent", &e),
                }
                counters.resent.fetch_add(chunk.len() as u64, Ordering::Relaxed);
            }
            last_progress = (Instant::now(), acked);
        }
        // The store is locked for each change only, never across a put (the recovery queryable
        // reads it from Zenoh's threads). A poisoned lock (a panic there) keeps its contents.
        let history = || shared.history.lock().unwrap_or_else(|p| p.into_inner());
        let mut put_summary = |s: EpisodeSummary| {
            let msg = envelope(Body::EpisodeSummary(s));
            match encode(&msg) {
                Ok(bytes) => {
                    history().keep(msg);
                    put(&ekey, "episode summary", Ok(bytes));
                }
                Err(e) => counters.note_link_error("episode summary not sent", &e),
            }
        };
        while let Some(e) = episodes.pop() {
            let mut s = summary(&cfg, &e);
            history().on_episode(&mut s);
            put_summary(s);
        }
        while let Some(kind) = counters.operator.corrections.pop() {
            let corrected = history().apply(kind);
            if let Some(s) = corrected {
                put_summary(s);
            }
        }
        // The last round also puts a status, with the final counters, so that a run shorter
        // than `status_every` still reports (and a watcher sees the counts the agent stopped with).
        let last_round = stopping && steps.is_empty() && pending.is_empty();
        if !cfg.status_every.is_zero() && (last_round || status_clock.due(cfg.status_every)) {
            let status = status_clock.status(&cfg, &counters, &loop_counters);
            put(&status_key, "agent status", encode(&envelope(Body::AgentStatus(status))));
        }
        if last_round {
            break;
        }
        if steps.is_empty() {
            // Poll while steps come in; park when idle (a lockstep wait takes most of a run on
            // a machine the learner shares), woken by `LinkShared::wake` or the clock.
            if last_activity.elapsed() >= LINK_LINGER {
                std::thread::park_timeout(LINK_IDLE_WAIT);
            } else if shared.loop_wakes.load(Ordering::Relaxed) {
                std::thread::park_timeout(LINK_STEP_WAIT);
            } else {
                std::thread::sleep(LINK_POLL);
            }
        }
    }
    session.close().wait().map_err(zenoh_error("closing the session"))?;
    Ok(())
}
