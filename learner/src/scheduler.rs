//! When to train: sb3's `train_freq` / `gradient_steps` / `learning_starts` logic as a counter that
//! an agent-fed service can poll.
//!
//! sb3's off-policy loop collects a rollout of `train_freq` env steps and then, if
//! `num_timesteps > learning_starts`, runs `gradient_steps` gradient steps (`−1` = as many as steps
//! collected). Rollout `k` ends at `k·train_freq` ingested transitions, so after `N` ingested
//! transitions sb3 would have run
//!
//! ```text
//! entitled(N) = per_rollout · max(0, ⌊N / train_freq⌋ − ⌊learning_starts / train_freq⌋)
//! ```
//!
//! gradient steps. The scheduler tracks `N` and the steps actually run and reports the difference.
//! A service may run fewer than owed (it is then behind; the debt carries over, keeping the
//! update-to-data ratio). On resume from a checkpoint, [`UpdateScheduler::on_resume`] forgives any
//! outstanding debt so that a restarted learner does not fire a catch-up burst of updates on
//! stale data; only new data earns new steps.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UpdateScheduler {
    pub train_freq: u64,
    pub gradient_steps: i64,
    pub learning_starts: u64,
    /// Transitions ingested so far.
    pub ingested: u64,
    /// Gradient steps run so far.
    pub done: u64,
    /// Steps written off (see [`UpdateScheduler::on_resume`]).
    pub forgiven: u64,
}

impl UpdateScheduler {
    pub fn new(train_freq: u64, gradient_steps: i64, learning_starts: u64) -> Self {
        assert!(train_freq >= 1, "train_freq must be >= 1");
        assert!(gradient_steps >= -1, "gradient_steps must be >= -1");
        UpdateScheduler { train_freq, gradient_steps, learning_starts, ingested: 0, done: 0, forgiven: 0 }
    }

    /// Gradient steps per completed rollout.
    pub fn per_rollout(&self) -> u64 {
        if self.gradient_steps < 0 {
            self.train_freq
        } else {
            self.gradient_steps as u64
        }
    }

    /// Gradient steps sb3 would have run after `ingested` transitions.
    pub fn entitled(&self) -> u64 {
        let rollouts = self.ingested / self.train_freq;
        let warmup = self.learning_starts / self.train_freq;
        self.per_rollout() * rollouts.saturating_sub(warmup)
    }

    /// Gradient steps owed now.
    pub fn owed(&self) -> u64 {
        self.entitled().saturating_sub(self.done + self.forgiven)
    }

    /// Whether the policy should still act uniformly at random (sb3: `num_timesteps < learning_starts`).
    pub fn in_warmup(&self) -> bool {
        self.ingested < self.learning_starts
    }

    /// Transitions sb3 had collected when it ran the next gradient step (the `done + forgiven`-th,
    /// 0-based): the end of the rollout that earned it, at most `ingested`. An agent-fed service
    /// ingests in batches, so the buffer may already hold transitions of later rollouts; the
    /// step must not sample them (it would see data sb3 had not collected yet, and what it saw
    /// would depend on network timing).
    pub fn visible_for_next_step(&self) -> u64 {
        let per = self.per_rollout();
        if per == 0 {
            return self.ingested;
        }
        let rollout = self.learning_starts / self.train_freq + 1 + (self.done + self.forgiven) / per;
        (rollout * self.train_freq).min(self.ingested)
    }

    pub fn on_ingest(&mut self, n: u64) {
        self.ingested += n;
    }

    pub fn on_updates(&mut self, n: u64) {
        self.done += n;
    }

    /// Called after restoring from a checkpoint: write off the outstanding debt (no burst).
    pub fn on_resume(&mut self) {
        self.forgiven += self.owed();
    }
}
