//! The agent's network side: everything Zenoh, on its own thread, never on the control thread.
//!
//! * drains the control loop's [`StepRecord`] queue, numbers transitions with the agent's
//!   sequence numbers and publishes [`TransitionBatch`]es on `<prefix>/agent/<id>/transitions`;
//! * keeps every transition the learner has not acknowledged ([`TransitionAck`] on
//!   `<prefix>/agent/<id>/ack`) in a bounded resend buffer and publishes it again when no ack
//!   moved for `resend_after` (after a disconnect, say); a full buffer drops its oldest entry and
//!   counts it;
//! * publishes [`EpisodeSummary`]s on `<prefix>/agent/<id>/episodes`;
//! * receives [`PolicyWeights`] (subscriber on `<prefix>/learner/policy`, plus one query at start
//!   for a late joiner) into the latest-only [`WeightMailbox`].

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::{
    decode, decode_body, encode, Body, Envelope, EpisodeSummary, Header, KeySpace, Method, SuccessSource,
    Transition, TransitionBatch,
};
use zenoh::Wait;

use crate::control::{EpisodeRecord, StepRecord, WeightMailbox};

/// Settings of the link.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    pub agent_id: String,
    pub keys: KeySpace,
    pub method: Method,
    /// Transitions per published batch (a batch is also sent at every episode end).
    pub batch_size: usize,
    /// Unacknowledged transitions kept for resending.
    pub resend_capacity: usize,
    /// Resend everything unacknowledged when no ack has advanced for this long.
    pub resend_after: Duration,
}

/// Counters of the link, shared with the agent's status.
#[derive(Debug, Default)]
pub struct LinkCounters {
    pub published: AtomicU64,
    pub resent: AtomicU64,
    pub dropped: AtomicU64,
    /// Next sequence number the learner expects (everything below is acknowledged).
    pub acked: AtomicU64,
    pub next_seq: AtomicU64,
    pub weights_received: AtomicU64,
    pub bad_messages: AtomicU64,
}

impl LinkCounters {
    pub fn unacked(&self) -> u64 {
        self.next_seq.load(Ordering::Relaxed).saturating_sub(self.acked.load(Ordering::Relaxed))
    }
}

/// A running link thread.
pub struct AgentLink {
    pub counters: Arc<LinkCounters>,
    pub episodes: Arc<ArrayQueue<EpisodeRecord>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<anyhow::Result<()>>>,
}

impl AgentLink {
    /// Starts the link thread on `session`.
    pub fn spawn(
        session: zenoh::Session,
        cfg: LinkConfig,
        steps: Arc<ArrayQueue<StepRecord>>,
        mailbox: WeightMailbox,
    ) -> anyhow::Result<Self> {
        let counters = Arc::new(LinkCounters::default());
        let episodes = Arc::new(ArrayQueue::new(1024));
        let stop = Arc::new(AtomicBool::new(false));

        // Weights: subscriber into the mailbox, and one query for whatever is latest.
        let (mb, c) = (mailbox.clone(), counters.clone());
        let on_weights = move |bytes: &[u8]| match decode_body(bytes, "PolicyWeights") {
            Ok(Envelope { body: Body::PolicyWeights(w), .. }) => {
                c.weights_received.fetch_add(1, Ordering::Relaxed);
                mb.post(w);
            }
            Ok(_) => {}
            Err(e) => {
                c.bad_messages.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("rejected policy weights: {e}");
            }
        };
        let on_weights = Arc::new(on_weights);
        let ow = on_weights.clone();
        let weights_sub = session
            .declare_subscriber(cfg.keys.learner_policy())
            .callback(move |s| ow(&s.payload().to_bytes()))
            .wait()
            .map_err(anyhow::Error::msg)?;
        let c = counters.clone();
        let agent = cfg.agent_id.clone();
        let ack_sub = session
            .declare_subscriber(cfg.keys.agent_ack(&cfg.agent_id)?)
            .callback(move |s| match decode(&s.payload().to_bytes()) {
                Ok(Envelope { body: Body::TransitionAck(a), .. }) if a.agent_id == agent => {
                    c.acked.fetch_max(a.next_expected, Ordering::Relaxed);
                }
                Ok(_) => {}
                Err(e) => {
                    c.bad_messages.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("rejected ack: {e}");
                }
            })
            .wait()
            .map_err(anyhow::Error::msg)?;
        if let Ok(replies) = session.get(cfg.keys.learner_policy()).timeout(Duration::from_secs(2)).wait() {
            let ow = on_weights.clone();
            std::thread::spawn(move || {
                while let Ok(r) = replies.recv() {
                    if let Ok(s) = r.result() {
                        ow(&s.payload().to_bytes());
                    }
                }
            });
        }

        let (st, ep, cn) = (stop.clone(), episodes.clone(), counters.clone());
        let handle = std::thread::Builder::new().name("agent-link".into()).spawn(move || {
            let _keep = (weights_sub, ack_sub);
            run(session, cfg, steps, ep, cn, st)
        })?;
        Ok(Self { counters, episodes, stop, handle: Some(handle) })
    }

    /// Flushes what is queued, waits up to `grace` for the learner to acknowledge everything,
    /// closes the session.
    pub fn shutdown(mut self, grace: Duration) -> anyhow::Result<()> {
        let deadline = Instant::now() + grace;
        while self.counters.unacked() > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        self.stop.store(true, Ordering::Relaxed);
        match self.handle.take() {
            Some(h) => h.join().map_err(|_| anyhow::anyhow!("link thread panicked"))?,
            None => Ok(()),
        }
    }
}

fn to_transition(r: &StepRecord, seq: u64) -> Transition {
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

fn summary(cfg: &LinkConfig, r: &EpisodeRecord) -> EpisodeSummary {
    let d = r.targets.dims;
    EpisodeSummary {
        agent_id: cfg.agent_id.clone(),
        episode_id: r.episode_id,
        method: cfg.method,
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
    }
}

fn run(
    session: zenoh::Session,
    cfg: LinkConfig,
    steps: Arc<ArrayQueue<StepRecord>>,
    episodes: Arc<ArrayQueue<EpisodeRecord>>,
    counters: Arc<LinkCounters>,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<()> {
    let tkey = cfg.keys.agent_transitions(&cfg.agent_id)?;
    let ekey = cfg.keys.agent_episodes(&cfg.agent_id)?;
    let mut header_seq = 0u64;
    let mut envelope = |body: Body| {
        header_seq += 1;
        Envelope::new(Header::new(cfg.agent_id.clone(), header_seq), body)
    };
    let mut pending: Vec<Transition> = Vec::with_capacity(cfg.batch_size);
    let mut unacked: VecDeque<Transition> = VecDeque::new();
    let mut last_progress = (Instant::now(), 0u64);
    let mut dims = (0u32, 0u32);
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        let mut flush = false;
        while let Some(r) = steps.pop() {
            let seq = counters.next_seq.fetch_add(1, Ordering::Relaxed);
            dims = (r.obs_dim as u32, r.act_dim as u32);
            flush |= r.terminated || r.truncated;
            pending.push(to_transition(&r, seq));
            if pending.len() >= cfg.batch_size {
                break;
            }
        }
        if !pending.is_empty() && (flush || pending.len() >= cfg.batch_size || stopping) {
            let batch = TransitionBatch {
                agent_id: cfg.agent_id.clone(),
                obs_dim: dims.0,
                act_dim: dims.1,
                transitions: std::mem::take(&mut pending),
            };
            session
                .put(&tkey, encode(&envelope(Body::TransitionBatch(batch.clone())))?)
                .wait()
                .map_err(anyhow::Error::msg)?;
            counters.published.fetch_add(batch.transitions.len() as u64, Ordering::Relaxed);
            for t in batch.transitions {
                if unacked.len() >= cfg.resend_capacity {
                    unacked.pop_front();
                    counters.dropped.fetch_add(1, Ordering::Relaxed);
                }
                unacked.push_back(t);
            }
        }
        // Forget what the learner acknowledged; resend the rest when acks stall.
        let acked = counters.acked.load(Ordering::Relaxed);
        while unacked.front().is_some_and(|t| t.seq < acked) {
            unacked.pop_front();
        }
        if acked != last_progress.1 {
            last_progress = (Instant::now(), acked);
        } else if !unacked.is_empty() && last_progress.0.elapsed() >= cfg.resend_after {
            for chunk in unacked.make_contiguous().chunks(cfg.batch_size.max(1)) {
                let batch = TransitionBatch {
                    agent_id: cfg.agent_id.clone(),
                    obs_dim: dims.0,
                    act_dim: dims.1,
                    transitions: chunk.to_vec(),
                };
                session
                    .put(&tkey, encode(&envelope(Body::TransitionBatch(batch)))?)
                    .wait()
                    .map_err(anyhow::Error::msg)?;
                counters.resent.fetch_add(chunk.len() as u64, Ordering::Relaxed);
            }
            last_progress.0 = Instant::now();
        }
        while let Some(e) = episodes.pop() {
            session
                .put(&ekey, encode(&envelope(Body::EpisodeSummary(summary(&cfg, &e))))?)
                .wait()
                .map_err(anyhow::Error::msg)?;
        }
        if stopping && steps.is_empty() && pending.is_empty() {
            break;
        }
        if steps.is_empty() {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    session.close().wait().map_err(anyhow::Error::msg)?;
    Ok(())
}
