//! The operator's manual rewards (thesis §4.3; protocol `CommandKind::ManualReward`): a reward
//! added to the **final transition** of one agent's episode, in the replay buffer.
//!
//! [`ManualRewardLedger`] remembers where each episode's final transition was stored (slot and
//! the store count at the time). A reward for an episode
//! * whose final transition is still in the buffer is added to that slot's reward at once;
//! * that has not ended yet (its id is above the agent's last finished episode) waits, and is
//!   added when the final transition arrives (the operator may judge while watching);
//! * that was overwritten by newer transitions, or is unknown, is refused (the caller logs it).
//!
//! A command for all agents applies to the episode with that id of every agent the learner knows.
//! The ledger is not checkpointed: after `--resume`, rewards for episodes stored before the
//! restart are refused.

use std::collections::{BTreeMap, VecDeque};

use kgrl_protocol::CommandTarget;

use crate::buffer::ReplayBuffer;

/// Final transitions remembered (older ones cannot be rewarded any more).
const FINALS_KEPT: usize = 100_000;
/// Rewards waiting for an episode to end.
const PENDING_KEPT: usize = 1024;

#[derive(Debug, Clone, PartialEq)]
struct FinalSlot {
    agent: String,
    episode: u64,
    slot: usize,
    /// The buffer's store count right after this transition was stored.
    stored_at: u64,
}

/// What became of one agent's share of a manual reward.
#[derive(Debug, Clone, PartialEq)]
pub enum Applied {
    /// Added to the final transition's reward in slot `slot`.
    Now { agent: String, episode: u64, slot: usize },
    /// The episode has not ended; added when it does.
    Pending { agent: String, episode: u64 },
    /// The final transition is no longer in the buffer (or was never stored here).
    Refused { agent: String, episode: u64, why: String },
}

/// See the module docs.
#[derive(Debug, Default)]
pub struct ManualRewardLedger {
    finals: VecDeque<FinalSlot>,
    last_finished: BTreeMap<String, u64>,
    pending: VecDeque<(String, u64, f64)>,
}

impl ManualRewardLedger {
    /// Records that `agent`'s episode `episode` ended with the transition just stored in `slot`
    /// (`stored` = the buffer's store count after it) and adds any reward waiting for it.
    pub fn on_final(
        &mut self,
        agent: &str,
        episode: u64,
        slot: usize,
        stored: u64,
        buffer: &mut ReplayBuffer,
    ) -> Vec<Applied> {
        if self.finals.len() >= FINALS_KEPT {
            self.finals.pop_front();
        }
        self.finals.push_back(FinalSlot { agent: agent.to_owned(), episode, slot, stored_at: stored });
        let last = self.last_finished.entry(agent.to_owned()).or_insert(episode);
        *last = (*last).max(episode);
        let mut done = Vec::new();
        self.pending.retain(|(a, e, r)| {
            if a == agent && *e == episode {
                buffer.rewards[slot] += *r as f32;
                done.push(Applied::Now { agent: a.clone(), episode, slot });
                false
            } else {
                true
            }
        });
        done
    }

    /// Applies `reward` to `episode` of the agents `target` names; `stored` is the buffer's
    /// store count now.
    pub fn apply(
        &mut self,
        target: &CommandTarget,
        episode: u64,
        reward: f64,
        stored: u64,
        buffer: &mut ReplayBuffer,
    ) -> Vec<Applied> {
        let agents: Vec<String> = match target {
            CommandTarget::Agent(a) => vec![a.clone()],
            CommandTarget::All => self.last_finished.keys().cloned().collect(),
        };
        let mut out = Vec::new();
        for agent in agents {
            let found = self.finals.iter().rev().find(|f| f.agent == agent && f.episode == episode);
            match (found, self.last_finished.get(&agent)) {
                (Some(f), _) if stored < f.stored_at + buffer.capacity as u64 => {
                    buffer.rewards[f.slot] += reward as f32;
                    out.push(Applied::Now { agent, episode, slot: f.slot });
                }
                (Some(_), _) => out.push(Applied::Refused {
                    agent,
                    episode,
                    why: "its final transition was overwritten in the replay buffer".into(),
                }),
                (None, Some(&last)) if episode <= last => out.push(Applied::Refused {
                    agent,
                    episode,
                    why: format!("no final transition of it is stored (episodes up to {last} ended)"),
                }),
                (None, _) => {
                    if self.pending.len() >= PENDING_KEPT {
                        self.pending.pop_front();
                    }
                    self.pending.push_back((agent.clone(), episode, reward));
                    out.push(Applied::Pending { agent, episode });
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::buffer::Transition;

    fn push(buffer: &mut ReplayBuffer, reward: f32, done: bool) -> usize {
        let slot = buffer.pos;
        buffer.push(&Transition {
            obs: vec![0.0],
            action: vec![0.0],
            reward,
            next_obs: vec![0.0],
            terminated: done,
            truncated: false,
        });
        slot
    }

    #[test]
    fn rewards_land_on_the_final_transition_now_later_or_never() {
        let mut b = ReplayBuffer::new(4, 1, 1);
        let mut ledger = ManualRewardLedger::default();
        let mut stored = 0u64;
        // Episode 0 of a0: two steps.
        push(&mut b, -1.0, false);
        let s = push(&mut b, 5.0, true);
        stored += 2;
        assert!(ledger.on_final("a0", 0, s, stored, &mut b).is_empty());
        // Now: added to slot 1 only.
        let r = ledger.apply(&CommandTarget::Agent("a0".into()), 0, 2.5, stored, &mut b);
        assert_eq!(r, vec![Applied::Now { agent: "a0".into(), episode: 0, slot: 1 }]);
        assert_eq!(b.rewards[..2], [-1.0, 7.5]);
        // Pending: episode 1 has not ended; the reward lands when it does.
        let r = ledger.apply(&CommandTarget::All, 1, -3.0, stored, &mut b);
        assert_eq!(r, vec![Applied::Pending { agent: "a0".into(), episode: 1 }]);
        let s = push(&mut b, 0.5, true);
        stored += 1;
        let r = ledger.on_final("a0", 1, s, stored, &mut b);
        assert_eq!(r, vec![Applied::Now { agent: "a0".into(), episode: 1, slot: 2 }]);
        assert_eq!(b.rewards[2], -2.5);
        // Still there after two more stores (slots 3 and 0; capacity 4)…
        push(&mut b, 0.0, false);
        push(&mut b, 0.0, false);
        stored += 2;
        let r = ledger.apply(&CommandTarget::Agent("a0".into()), 0, 0.5, stored, &mut b);
        assert_eq!(r, vec![Applied::Now { agent: "a0".into(), episode: 0, slot: 1 }]);
        assert_eq!(b.rewards[1], 8.0);
        // …never after the third overwrites slot 1.
        push(&mut b, 0.0, false);
        stored += 1;
        let r = ledger.apply(&CommandTarget::Agent("a0".into()), 0, 1.0, stored, &mut b);
        assert!(matches!(&r[..], [Applied::Refused { why, .. }] if why.contains("overwritten")), "{r:?}");
        assert_eq!(b.rewards[1], 0.0, "the overwriting transition must not be touched");
        // An old episode id that was never stored here is refused, not left pending.
        let s = push(&mut b, 1.0, true);
        stored += 1;
        ledger.on_final("a1", 5, s, stored, &mut b);
        let r = ledger.apply(&CommandTarget::Agent("a1".into()), 3, 1.0, stored, &mut b);
        assert!(matches!(&r[..], [Applied::Refused { why, .. }] if why.contains("up to 5")), "{r:?}");
        assert_eq!(b.rewards[s], 1.0);
    }
}
