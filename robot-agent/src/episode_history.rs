//! The episode summaries an agent has published: one store for the operator's late corrections
//! and for the recovery queries of a subscriber that missed some.
//!
//! Each published [`EpisodeSummary`] is kept once, as the [`Envelope`] it went out in, for the
//! last [`EpisodeHistory::KEPT`] episodes:
//!
//! * **corrections** (thesis §4.3): a `Label` sets the episode's `success` (with
//!   `success_source = Operator`); a `ManualReward` is added to its `episode_return` (the learner
//!   adds the same reward to the episode's final transition). A command for a published episode
//!   yields its corrected summary, to be published again at once (and kept in place of the old
//!   one); one for an episode still running waits and is applied when it ends; one for an episode
//!   older than the last [`EpisodeHistory::KEPT`] is refused (logged);
//! * **recovery**: a subscriber that was cut off meanwhile (a link down, a launcher starved of
//!   CPU) asks `<prefix>/agent/<id>/episodes?from=N` and gets one reply per kept summary of
//!   episode `N` or later, in episode order, each encoded as it was put
//!   ([`EpisodeHistory::since`]).

use std::collections::VecDeque;

use kgrl_protocol::{Body, CommandKind, Envelope, EpisodeSummary, SuccessSource};

/// The last [`Self::KEPT`] published episode summaries, in episode order, and the corrections
/// waiting for an episode that has not ended yet.
#[derive(Debug, Default)]
pub struct EpisodeHistory {
    /// Envelopes whose body is an [`EpisodeSummary`], oldest episode first.
    kept: VecDeque<Envelope>,
    waiting: Vec<CommandKind>,
}

fn summary_of(e: &Envelope) -> Option<&EpisodeSummary> {
    match &e.body {
        Body::EpisodeSummary(s) => Some(s),
        _ => None,
    }
}

fn summary_of_mut(e: &mut Envelope) -> Option<&mut EpisodeSummary> {
    match &mut e.body {
        Body::EpisodeSummary(s) => Some(s),
        _ => None,
    }
}

impl EpisodeHistory {
    /// Summaries kept (for late corrections and recovery queries); also the bound on waiting
    /// corrections.
    pub const KEPT: usize = 4096;

    fn episode_of(kind: &CommandKind) -> Option<u64> {
        match kind {
            CommandKind::Label { episode_id, .. } | CommandKind::ManualReward { episode_id, .. } => {
                Some(*episode_id)
            }
            _ => None,
        }
    }

    fn correct(s: &mut EpisodeSummary, kind: &CommandKind) {
        match kind {
            CommandKind::Label { success, .. } => {
                s.success = *success;
                s.success_source = SuccessSource::Operator;
                tracing::info!(episode = s.episode_id, success, "operator: episode labelled");
            }
            CommandKind::ManualReward { reward, .. } => {
                s.episode_return += reward;
                tracing::info!(episode = s.episode_id, reward, "operator: manual reward");
            }
            _ => {}
        }
    }

    /// A summary about to be published for the first time: applies the corrections that
    /// waited for its episode.
    pub fn on_episode(&mut self, s: &mut EpisodeSummary) {
        let id = s.episode_id;
        self.waiting.retain(|k| {
            let mine = Self::episode_of(k) == Some(id);
            if mine {
                Self::correct(s, k);
            }
            !mine
        });
    }

    /// Keeps `put`, an envelope with an [`EpisodeSummary`] as it was just published: in place of
    /// an earlier version of its episode, else as the newest (dropping the oldest past
    /// [`Self::KEPT`]). Other bodies are ignored.
    pub fn keep(&mut self, put: Envelope) {
        let Some(id) = summary_of(&put).map(|s| s.episode_id) else {
            return;
        };
        if let Some(e) =
            self.kept.iter_mut().rev().find(|e| summary_of(e).is_some_and(|s| s.episode_id == id))
        {
            *e = put;
            return;
        }
        if self.kept.len() >= Self::KEPT {
            self.kept.pop_front();
        }
        self.kept.push_back(put);
    }

    /// One operator command: the corrected summary to publish again, if its episode was
    /// published already (the kept one is corrected too). A command for a later episode waits
    /// for it; one for an episode no longer kept is refused.
    pub fn apply(&mut self, kind: CommandKind) -> Option<EpisodeSummary> {
        let id = Self::episode_of(&kind)?;
        let found = self.kept.iter_mut().rev().filter_map(summary_of_mut).find(|s| s.episode_id == id);
        if let Some(s) = found {
            Self::correct(s, &kind);
            return Some(s.clone());
        }
        match self.kept.back().and_then(summary_of) {
            Some(last) if id <= last.episode_id => {
                tracing::warn!(episode = id, "operator: episode too old to correct (or never run); ignored");
            }
            _ => {
                if self.waiting.len() < Self::KEPT {
                    self.waiting.push(kind);
                }
            }
        }
        None
    }

    /// The kept envelopes of episode `from` on, in episode order (cloned: encode them outside
    /// the lock this store is kept behind).
    pub fn since(&self, from: u64) -> Vec<Envelope> {
        self.kept.iter().filter(|e| summary_of(e).is_some_and(|s| s.episode_id >= from)).cloned().collect()
    }

    /// Summaries kept.
    pub fn len(&self) -> usize {
        self.kept.len()
    }

    /// Nothing published yet.
    pub fn is_empty(&self) -> bool {
        self.kept.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_protocol::{Header, Method};

    fn summary(id: u64) -> EpisodeSummary {
        EpisodeSummary {
            agent_id: "a0".into(),
            episode_id: id,
            method: Method::EuKgrl,
            episode_return: -10.0,
            success: false,
            success_source: SuccessSource::Automatic,
            action_cost: 0.0,
            obstacle_cost: 0.0,
            force_cost: 0.0,
            terminal_reward: 0.0,
            length: 5,
            truncated: false,
            target_estimate: vec![0.0, 0.0],
            true_target: None,
            policy_version: 0,
            restricted_zone_entries: 0,
            null_space_fallback: false,
            rng_word_pos: 0,
        }
    }

    fn envelope(seq: u64, s: EpisodeSummary) -> Envelope {
        Envelope::new(Header::new("a0", seq), Body::EpisodeSummary(s))
    }

    /// Publishes episode `id` as the link does: waiting corrections first, then kept as put.
    fn publish(h: &mut EpisodeHistory, seq: u64, id: u64) {
        let mut s = summary(id);
        h.on_episode(&mut s);
        h.keep(envelope(seq, s));
    }

    fn ids(h: &EpisodeHistory, from: u64) -> Vec<u64> {
        h.since(from).iter().map(|e| summary_of(e).unwrap().episode_id).collect()
    }

    #[test]
    fn recovery_returns_the_kept_summaries_from_an_episode_on_in_order() {
        let mut h = EpisodeHistory::default();
        for id in 0..10 {
            publish(&mut h, id + 1, id);
        }
        assert_eq!(ids(&h, 0), (0..10).collect::<Vec<_>>());
        assert_eq!(ids(&h, 7), vec![7, 8, 9]);
        assert!(ids(&h, 10).is_empty());
        // As put: the header of each is the one it went out with.
        assert_eq!(h.since(7)[0].header.seq, 8);
    }

    #[test]
    fn only_the_last_kept_summaries_stay() {
        let mut h = EpisodeHistory::default();
        let n = EpisodeHistory::KEPT as u64 + 5;
        for id in 0..n {
            publish(&mut h, id + 1, id);
        }
        assert_eq!(h.len(), EpisodeHistory::KEPT);
        assert_eq!(ids(&h, 0).first(), Some(&5));
        assert_eq!(ids(&h, 0).last(), Some(&(n - 1)));
    }

    #[test]
    fn a_correction_of_a_published_episode_replaces_its_kept_summary() {
        let mut h = EpisodeHistory::default();
        for id in 0..3 {
            publish(&mut h, id + 1, id);
        }
        let corrected = h.apply(CommandKind::Label { episode_id: 1, success: true }).expect("published");
        assert!(corrected.success);
        assert_eq!(corrected.success_source, SuccessSource::Operator);
        let corrected = h.apply(CommandKind::ManualReward { episode_id: 1, reward: 2.5 }).expect("published");
        assert_eq!(corrected.episode_return, -7.5);
        assert!(corrected.success, "the label stays");
        // Published again with a new header: the store keeps one entry for the episode, the new one.
        h.keep(envelope(10, corrected));
        assert_eq!(ids(&h, 0), vec![0, 1, 2]);
        let kept = &h.since(1)[0];
        assert_eq!(kept.header.seq, 10);
        let s = summary_of(kept).unwrap();
        assert!(s.success);
        assert_eq!(s.episode_return, -7.5);
    }

    #[test]
    fn a_correction_for_a_running_episode_waits_for_it_and_one_for_a_forgotten_episode_is_refused() {
        let mut h = EpisodeHistory::default();
        publish(&mut h, 1, 0);
        assert!(h.apply(CommandKind::Label { episode_id: 1, success: true }).is_none());
        publish(&mut h, 2, 1);
        let s = summary_of(&h.since(1)[0]).unwrap().clone();
        assert!(s.success, "the waiting label was applied when episode 1 ended");
        assert_eq!(s.success_source, SuccessSource::Operator);
        // Episode 2 is unaffected.
        publish(&mut h, 3, 2);
        assert!(!summary_of(&h.since(2)[0]).unwrap().success);

        let mut h = EpisodeHistory::default();
        for id in 0..EpisodeHistory::KEPT as u64 + 1 {
            publish(&mut h, id + 1, id);
        }
        assert!(h.apply(CommandKind::Label { episode_id: 0, success: true }).is_none());
        assert!(h.waiting.is_empty(), "a forgotten episode's command does not wait");
    }

    #[test]
    fn other_commands_and_bodies_are_ignored() {
        let mut h = EpisodeHistory::default();
        assert!(h.apply(CommandKind::PauseTraining(true)).is_none());
        assert!(h.waiting.is_empty());
        h.keep(Envelope::new(
            Header::new("a0", 1),
            Body::Command(kgrl_protocol::Command {
                target: kgrl_protocol::CommandTarget::All,
                kind: CommandKind::PauseTraining(true),
            }),
        ));
        assert!(h.is_empty());
    }
}
