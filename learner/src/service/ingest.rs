//! Incoming transitions: screening in the Zenoh callback ([`screen`]) and per-agent sequence
//! bookkeeping in the training thread ([`AckTable`]).
//!
//! Ack rule (per agent and stream, contiguous): the table keeps the agent's stream and
//! `next_expected`. A transition with `seq < next_expected` is a duplicate and ignored;
//! `seq == next_expected` is stored and advances `next_expected`; `seq > next_expected` is a gap:
//! it and the rest of its batch are dropped (counted), so that the acknowledgement `next_expected`
//! tells the agent to resend from the gap. The first batch ever seen from an agent sets its
//! starting point at the batch's `oldest_kept` (an agent that joins, or reconnects to a learner
//! started without `--resume`, is asked for what it still has, not for history it dropped), and
//! so does the first batch of a *later* stream (a restarted agent process, which counts from 0
//! again). A batch of an *earlier* stream is stale.
//! A gap below the batch's `oldest_kept` can never be filled (the agent's resend buffer dropped
//! it): `next_expected` skips to `oldest_kept` and the skipped transitions are counted as lost.

use std::collections::BTreeMap;

use kgrl_protocol::{decode_body, Body, DecodeError, TransitionBatch};
use serde::{Deserialize, Serialize};

use super::config::InputLimits;
use crate::buffer::Transition;
use crate::learner::EnvSpec;

/// Why a message on a transitions key was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    #[error("{0}")]
    Decode(#[from] DecodeError),
    #[error("key `{key}` does not name an agent")]
    BadKey { key: String },
    #[error("batch says agent `{in_body}` but arrived on the key of agent `{in_key}`")]
    AgentMismatch { in_key: String, in_body: String },
    #[error(
        "dimensions obs {obs} / act {act}, the learner is configured for obs {want_obs} / act {want_act}"
    )]
    WrongDims { obs: u32, act: u32, want_obs: usize, want_act: usize },
    #[error("transition seq {seq}: action {value} outside the policy range [-1, 1]")]
    ActionRange { seq: u64, value: f32 },
    #[error("transition seq {seq}: reward {value:e} outside [-{limit:e}, {limit:e}] ([env] reward_limit)")]
    RewardRange { seq: u64, value: f32, limit: f32 },
    #[error(
        "transition seq {seq}: observation entry {value:e} outside [-{limit:e}, {limit:e}] ([env] observation_limit)"
    )]
    ObservationRange { seq: u64, value: f32, limit: f32 },
    #[error("stream {stream} is a start time {ahead_s:.0} s in the future: not a running agent's")]
    FutureStream { stream: u64, ahead_s: f64 },
    #[error(
        "sequence number {seq} in stream {stream}: more than one transition a microsecond since the \
         stream started, not a running agent's"
    )]
    ImplausibleSeq { stream: u64, seq: u64 },
}

/// How far ahead of this host's clock an agent's stream (its start time) may be: the hosts'
/// clock offset.
pub const STREAM_CLOCK_SKEW_NS: u64 = 60_000_000_000;

/// Slack on the `[−1, 1]` action range (a float32 `tanh` can round to exactly ±1).
const ACTION_SLACK: f32 = 1e-5;

/// Decode and check one payload that arrived on `<prefix>/agent/<agent_id>/transitions`:
/// protocol version, kind, size and wire format, validation (finite values, consistent shapes,
/// increasing sequence numbers) by [`decode_body`], then the agent id, the configured dimensions,
/// the action, reward and observation ranges (`limits`), and that the stream and its sequence
/// numbers are those of a running agent (`now_ns`: this host's clock): a stream is the agent's
/// start time, so it lies in the past, and an agent numbers at most one transition a microsecond
/// from then. A forged stream in the far future or a sequence number near 2⁶² would otherwise
/// make the learner follow it and ignore the real agent.
pub fn screen(
    agent_id: Option<&str>,
    key: &str,
    bytes: &[u8],
    spec: &EnvSpec,
    limits: &InputLimits,
    now_ns: u64,
) -> Result<TransitionBatch, Rejection> {
    let Some(in_key) = agent_id else {
        return Err(Rejection::BadKey { key: key.to_string() });
    };
    let env = decode_body(bytes, "TransitionBatch")?;
    let Body::TransitionBatch(batch) = env.body else { unreachable!("decode_body checked the kind") };
    if batch.agent_id != in_key {
        return Err(Rejection::AgentMismatch { in_key: in_key.to_string(), in_body: batch.agent_id });
    }
    if batch.obs_dim as usize != spec.obs_dim || batch.act_dim as usize != spec.act_dim {
        return Err(Rejection::WrongDims {
            obs: batch.obs_dim,
            act: batch.act_dim,
            want_obs: spec.obs_dim,
            want_act: spec.act_dim,
        });
    }
    if batch.stream > now_ns.saturating_add(STREAM_CLOCK_SKEW_NS) {
        return Err(Rejection::FutureStream {
            stream: batch.stream,
            ahead_s: (batch.stream - now_ns) as f64 * 1e-9,
        });
    }
    let most_seq = now_ns.saturating_add(STREAM_CLOCK_SKEW_NS).saturating_sub(batch.stream) / 1_000;
    for t in &batch.transitions {
        if t.seq > most_seq || batch.oldest_kept > most_seq {
            return Err(Rejection::ImplausibleSeq {
                stream: batch.stream,
                seq: t.seq.max(batch.oldest_kept),
            });
        }
        if let Some(&value) = t.action.iter().find(|a| a.abs() > 1.0 + ACTION_SLACK) {
            return Err(Rejection::ActionRange { seq: t.seq, value });
        }
        if t.reward.abs() > limits.reward {
            return Err(Rejection::RewardRange { seq: t.seq, value: t.reward, limit: limits.reward });
        }
        let obs = t.obs.iter().chain(&t.next_obs);
        if let Some(&value) = obs.into_iter().find(|o| o.abs() > limits.observation) {
            return Err(Rejection::ObservationRange { seq: t.seq, value, limit: limits.observation });
        }
    }
    Ok(batch)
}

/// The replay-buffer form of a protocol transition.
pub fn to_buffer(t: &kgrl_protocol::Transition) -> Transition {
    Transition {
        obs: t.obs.clone(),
        action: t.action.clone(),
        reward: t.reward,
        next_obs: t.next_obs.clone(),
        terminated: t.terminated,
        truncated: t.truncated,
    }
}

/// What [`AckTable::admit`] made of one batch.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Admitted {
    /// Indices into the batch's transitions to store, in order.
    pub accepted: Vec<usize>,
    /// Transitions already stored before (`seq < next_expected`).
    pub duplicates: u64,
    /// Transitions dropped after a gap (`seq > next_expected`); the agent resends them.
    pub after_gap: u64,
    /// The whole batch came from an earlier stream of the agent than the one followed (a process
    /// of the agent that has since restarted): ignored, and not acknowledged.
    pub stale: u64,
    /// Transitions the agent can no longer send (`seq < oldest_kept`, a resend buffer that
    /// overflowed): skipped over and counted.
    pub lost: u64,
    /// The batch started a new stream of a known agent (it restarted): the earlier stream's.
    pub restarted_from: Option<u64>,
    /// The agent's stream and `next_expected` after this batch (what the ack carries).
    pub position: StreamPosition,
}

impl Admitted {
    pub fn next_expected(&self) -> u64 {
        self.position.next_expected
    }
}

/// Where one agent's stream stands: the stream followed and the next sequence number expected
/// in it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamPosition {
    /// [`TransitionBatch::stream`]: the agent process's start time, ns.
    pub stream: u64,
    pub next_expected: u64,
}

/// Per-agent [`StreamPosition`], saved next to each checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AckTable {
    pub agents: BTreeMap<String, StreamPosition>,
}

impl AckTable {
    /// The next sequence number expected from `agent` (in the stream followed), if known.
    pub fn next_expected(&self, agent: &str) -> Option<u64> {
        self.agents.get(agent).map(|p| p.next_expected)
    }

    /// Sort one (screened) batch into stored, duplicate, after-gap and stale transitions, and
    /// advance the agent's `next_expected` over the stored ones. A first batch from an unknown
    /// agent, or from a later stream of a known one (a restarted agent), sets the starting point
    /// at its `oldest_kept`: the oldest transition the agent can still send.
    pub fn admit(&mut self, batch: &TransitionBatch) -> Admitted {
        // From the oldest transition the agent still has: a first batch that overtook older ones
        // (say, sent before the link was up and resent after) must not hide them.
        let fresh = StreamPosition { stream: batch.stream, next_expected: batch.oldest_kept };
        let mut out = Admitted::default();
        let pos = self.agents.entry(batch.agent_id.clone()).or_insert(fresh);
        if batch.stream < pos.stream {
            out.stale = batch.transitions.len() as u64;
            out.position = *pos;
            return out;
        }
        if batch.stream > pos.stream {
            out.restarted_from = Some(pos.stream);
            *pos = fresh;
        }
        if pos.next_expected < batch.oldest_kept {
            out.lost = batch.oldest_kept - pos.next_expected;
            pos.next_expected = batch.oldest_kept;
        }
        for (i, t) in batch.transitions.iter().enumerate() {
            if t.seq < pos.next_expected {
                out.duplicates += 1;
            } else if t.seq == pos.next_expected {
                out.accepted.push(i);
                pos.next_expected += 1;
            } else {
                out.after_gap = (batch.transitions.len() - i) as u64;
                break;
            }
        }
        out.position = *pos;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_protocol::{encode, encode_unvalidated, Envelope, Header, RewardTerms};

    fn tr(seq: u64, obs_dim: usize) -> kgrl_protocol::Transition {
        kgrl_protocol::Transition {
            seq,
            episode_id: 0,
            step: 1 + seq as u32,
            obs: vec![0.5; obs_dim],
            action: vec![0.1, -0.1],
            reward: -1.0,
            terms: RewardTerms { action: -1.0, ..Default::default() },
            next_obs: vec![0.25; obs_dim],
            terminated: false,
            truncated: false,
        }
    }

    fn batch(agent: &str, seqs: impl IntoIterator<Item = u64>) -> TransitionBatch {
        batch_of(agent, 1, seqs)
    }

    fn batch_of(agent: &str, stream: u64, seqs: impl IntoIterator<Item = u64>) -> TransitionBatch {
        TransitionBatch {
            agent_id: agent.into(),
            stream,
            oldest_kept: 0,
            obs_dim: 2,
            act_dim: 2,
            transitions: seqs.into_iter().map(|s| tr(s, 2)).collect(),
        }
    }

    fn wire(b: TransitionBatch) -> Vec<u8> {
        encode(&Envelope::new(Header::new(b.agent_id.clone(), 0), Body::TransitionBatch(b))).unwrap()
    }

    #[test]
    fn contiguous_batches_duplicates_and_gaps() {
        let mut t = AckTable::default();
        let a = t.admit(&batch("a0", 0..4));
        assert_eq!(
            (a.accepted.clone(), a.duplicates, a.after_gap, a.next_expected()),
            (vec![0, 1, 2, 3], 0, 0, 4)
        );
        // Resent overlap: the old part is ignored, the new part stored.
        let a = t.admit(&batch("a0", 2..6));
        assert_eq!((a.accepted.clone(), a.duplicates, a.after_gap, a.next_expected()), (vec![2, 3], 2, 0, 6));
        // Exact duplicate.
        let a = t.admit(&batch("a0", 4..6));
        assert_eq!((a.accepted.len(), a.duplicates, a.next_expected()), (0, 2, 6));
        // Gap: 6..8 lost, 8..10 dropped until resent.
        let a = t.admit(&batch("a0", 8..10));
        assert_eq!((a.accepted.len(), a.after_gap, a.next_expected()), (0, 2, 6));
        let a = t.admit(&batch("a0", 6..10));
        assert_eq!((a.accepted.len(), a.next_expected()), (4, 10));
        // Agents are independent; a new agent starts at the oldest it still keeps.
        let mut b = batch("a1", 100..102);
        b.oldest_kept = 100;
        let a = t.admit(&b);
        assert_eq!((a.accepted.len(), a.next_expected()), (2, 102));
        // One whose first batch to arrive overtook older ones is asked for those first.
        let mut b = batch("a2", 40..48);
        b.oldest_kept = 0;
        let a = t.admit(&b);
        assert_eq!((a.accepted.len(), a.after_gap, a.next_expected()), (0, 8, 0));
        assert_eq!(t.next_expected("a0"), Some(10));
        assert_eq!(a.restarted_from, None);
    }

    #[test]
    fn a_restarted_agent_is_a_new_stream_and_its_old_stream_is_stale() {
        let mut t = AckTable::default();
        assert_eq!(t.admit(&batch_of("a0", 5, 0..40)).next_expected(), 40);
        // The process restarts (a later stream) and counts from 0 again: stored, not duplicates.
        let a = t.admit(&batch_of("a0", 9, 0..8));
        assert_eq!((a.accepted.len(), a.duplicates, a.restarted_from), (8, 0, Some(5)));
        assert_eq!(a.position, StreamPosition { stream: 9, next_expected: 8 });
        // A late batch of the old process: stale, the position does not move.
        let a = t.admit(&batch_of("a0", 5, 40..48));
        assert_eq!((a.accepted.len(), a.stale, a.position.stream, a.next_expected()), (0, 8, 9, 8));
        // The new stream goes on where it was.
        assert_eq!(t.admit(&batch_of("a0", 9, 8..10)).next_expected(), 10);
    }

    #[test]
    fn a_gap_the_agent_cannot_fill_is_skipped_and_counted_lost() {
        let mut t = AckTable::default();
        t.admit(&batch_of("a0", 1, 0..10));
        // 10..30 were dropped by the agent's full resend buffer; it keeps 30.. only.
        let mut b = batch_of("a0", 1, 30..34);
        b.oldest_kept = 30;
        let a = t.admit(&b);
        assert_eq!((a.lost, a.accepted.len(), a.after_gap, a.next_expected()), (20, 4, 0, 34));
        // A gap the agent can still fill is not lost: 34..36 missing, 36.. kept from 34.
        let mut b = batch_of("a0", 1, 36..38);
        b.oldest_kept = 34;
        let a = t.admit(&b);
        assert_eq!((a.lost, a.after_gap, a.next_expected()), (0, 2, 34));
    }

    #[test]
    fn screening_names_the_reason() {
        let spec = EnvSpec::unit_box(2, 2);
        let limits = InputLimits::default();
        let now = kgrl_protocol::now_ns();
        let screen = |agent: Option<&str>, key: &str, bytes: &[u8], spec: &EnvSpec| {
            super::screen(agent, key, bytes, spec, &limits, now)
        };
        let ok = screen(Some("a0"), "k", &wire(batch("a0", 0..2)), &spec).unwrap();
        assert_eq!(ok.transitions.len(), 2);

        let r = screen(Some("a1"), "k", &wire(batch("a0", 0..2)), &spec);
        assert!(matches!(r, Err(Rejection::AgentMismatch { .. })), "{r:?}");
        assert!(matches!(screen(None, "k", &wire(batch("a0", 0..1)), &spec), Err(Rejection::BadKey { .. })));

        let mut wrong = batch("a0", 0..2);
        wrong.obs_dim = 3;
        for t in &mut wrong.transitions {
            t.obs.push(0.0);
            t.next_obs.push(0.0);
        }
        let r = screen(Some("a0"), "k", &wire(wrong), &spec);
        assert!(matches!(r, Err(Rejection::WrongDims { obs: 3, .. })), "{r:?}");

        let mut nan = batch("a0", 0..2);
        nan.transitions[1].obs[0] = f32::NAN;
        let bytes =
            encode_unvalidated(&Envelope::new(Header::new("a0", 0), Body::TransitionBatch(nan))).unwrap();
        let r = screen(Some("a0"), "k", &bytes, &spec);
        assert!(matches!(r, Err(Rejection::Decode(DecodeError::Invalid(_)))), "{r:?}");

        let mut h = Header::new("a0", 0);
        h.version = kgrl_protocol::PROTOCOL_VERSION + 1;
        let bytes = encode_unvalidated(&Envelope::new(h, Body::TransitionBatch(batch("a0", 0..1)))).unwrap();
        let r = screen(Some("a0"), "k", &bytes, &spec);
        assert!(matches!(r, Err(Rejection::Decode(DecodeError::VersionMismatch { .. }))), "{r:?}");
        assert!(screen(Some("a0"), "k", b"\x01garbage", &spec).is_err());

        let mut far = batch("a0", 0..2);
        far.transitions[0].action[1] = 1.5;
        let r = screen(Some("a0"), "k", &wire(far), &spec);
        assert!(matches!(r, Err(Rejection::ActionRange { seq: 0, .. })), "{r:?}");

        // Finite but out of range: a reward of 1e30, an observation of 1e20.
        let mut big = batch("a0", 0..2);
        big.transitions[1].reward = 1e30;
        big.transitions[1].terms.action = 1e30;
        let r = screen(Some("a0"), "k", &wire(big), &spec);
        assert!(matches!(r, Err(Rejection::RewardRange { seq: 1, .. })), "{r:?}");
        assert!(r.unwrap_err().to_string().contains("reward_limit"));
        let mut far_obs = batch("a0", 0..2);
        far_obs.transitions[0].next_obs[1] = -1e20;
        let r = screen(Some("a0"), "k", &wire(far_obs), &spec);
        assert!(matches!(r, Err(Rejection::ObservationRange { seq: 0, .. })), "{r:?}");

        // A stream that starts in an hour; a sequence number no agent reaches.
        let future = batch_of("a0", now + 3_600_000_000_000, 0..2);
        let r = screen(Some("a0"), "k", &wire(future), &spec);
        assert!(matches!(r, Err(Rejection::FutureStream { .. })), "{r:?}");
        let mut far_seq = batch_of("a0", now - 1_000_000_000, [1 << 62]);
        far_seq.oldest_kept = 1 << 62;
        let r = screen(Some("a0"), "k", &wire(far_seq), &spec);
        assert!(matches!(r, Err(Rejection::ImplausibleSeq { seq, .. }) if seq == 1 << 62), "{r:?}");
        // A stream of one second can have numbered a million transitions, not more.
        let ok = batch_of("a0", now - 1_000_000_000, [999_999]);
        assert!(screen(Some("a0"), "k", &wire(ok), &spec).is_ok());
    }
}
