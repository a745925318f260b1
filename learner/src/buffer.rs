//! FIFO replay buffer in contiguous `f32` storage (sb3 `ReplayBuffer` with
//! `handle_timeout_termination = True`).
//!
//! Each slot holds `(obs, action ∈ [−1, 1]^A, reward, next_obs, terminated, truncated)`.
//! Termination and truncation are kept apart: by default the TQC target uses `done = terminated`
//! only, so a time-limit truncation bootstraps from `next_obs` (which must be the true final
//! observation, not the reset one); with [`ReplayBuffer::truncation_ends_episode`]
//! (`[env] time_limit = "terminal"`) it uses `done = terminated or truncated`. Both flags are
//! stored as received, so the choice is made when sampling. Sampling is uniform with replacement over the filled slots, as sb3's
//! `np.random.randint(0, size, batch_size)`, from the caller's seeded RNG.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Tensor};

/// One environment transition, as ingested.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub obs: Vec<f32>,
    /// The policy's `[−1, 1]` action (not the env-scaled one).
    pub action: Vec<f32>,
    pub reward: f32,
    pub next_obs: Vec<f32>,
    pub terminated: bool,
    pub truncated: bool,
}

pub struct ReplayBuffer {
    pub capacity: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Next slot to write.
    pub pos: usize,
    /// Number of filled slots (≤ capacity).
    pub len: usize,
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    /// 0.0 / 1.0 flags, stored as f32 so the whole buffer is one kind of storage.
    pub terminated: Vec<f32>,
    pub truncated: Vec<f32>,
    /// Whether a truncation ends the episode for the target (`done = 1`) instead of
    /// bootstrapping (`done = 0`, the default).
    pub truncation_ends_episode: bool,
}

/// A sampled minibatch on the host, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// `terminated` (or, with `truncation_ends_episode`, `terminated or truncated`) as 0/1: what
    /// removes the bootstrap term.
    pub dones: Vec<f32>,
}

/// A minibatch on the training device: `obs [B, O]`, `actions [B, A]`, `rewards [B, 1]`,
/// `next_obs [B, O]`, `dones [B, 1]`.
pub struct TensorBatch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_obs: Tensor,
    pub dones: Tensor,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Self {
        ReplayBuffer {
            capacity,
            obs_dim,
            act_dim,
            pos: 0,
            len: 0,
            obs: vec![0.0; capacity * obs_dim],
            next_obs: vec![0.0; capacity * obs_dim],
            actions: vec![0.0; capacity * act_dim],
            rewards: vec![0.0; capacity],
            terminated: vec![0.0; capacity],
            truncated: vec![0.0; capacity],
            truncation_ends_episode: false,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Store a transition, overwriting the oldest one when full.
    pub fn push(&mut self, t: &Transition) {
        assert_eq!(t.obs.len(), self.obs_dim, "obs dimension");
        assert_eq!(t.next_obs.len(), self.obs_dim, "next_obs dimension");
        assert_eq!(t.action.len(), self.act_dim, "action dimension");
        let (o, a, i) = (self.obs_dim, self.act_dim, self.pos);
        self.obs[i * o..(i + 1) * o].copy_from_slice(&t.obs);
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(&t.next_obs);
        self.actions[i * a..(i + 1) * a].copy_from_slice(&t.action);
        self.rewards[i] = t.reward;
        self.terminated[i] = f32::from(u8::from(t.terminated));
        self.truncated[i] = f32::from(u8::from(t.truncated));
        self.pos = (self.pos + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Slot `i` as a transition (for tests and inspection).
    pub fn get(&self, i: usize) -> Transition {
        let (o, a) = (self.obs_dim, self.act_dim);
        Transition {
            obs: self.obs[i * o..(i + 1) * o].to_vec(),
            action: self.actions[i * a..(i + 1) * a].to_vec(),
            reward: self.rewards[i],
            next_obs: self.next_obs[i * o..(i + 1) * o].to_vec(),
            terminated: self.terminated[i] != 0.0,
            truncated: self.truncated[i] != 0.0,
        }
    }

    /// Slots in `indices`, gathered into one batch.
    pub fn gather(&self, indices: &[usize]) -> Batch {
        let (o, a) = (self.obs_dim, self.act_dim);
        let n = indices.len();
        let mut b = Batch {
            size: n,
            obs: Vec::with_capacity(n * o),
            actions: Vec::with_capacity(n * a),
            rewards: Vec::with_capacity(n),
            next_obs: Vec::with_capacity(n * o),
            dones: Vec::with_capacity(n),
        };
        for &i in indices {
            assert!(i < self.len, "index {i} outside the filled part ({})", self.len);
            b.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            b.next_obs.extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            b.actions.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            b.rewards.push(self.rewards[i]);
            let truncated = if self.truncation_ends_episode { self.truncated[i] } else { 0.0 };
            b.dones.push(self.terminated[i].max(truncated));
        }
        b
    }

    /// `batch_size` slots drawn uniformly with replacement.
    pub fn sample(&self, rng: &mut ChaCha8Rng, batch_size: usize) -> Batch {
        self.sample_excluding_newest(rng, batch_size, 0)
    }

    /// `batch_size` slots drawn uniformly with replacement from all but the `newest` most
    /// recently pushed transitions (those a schedule has not reached yet).
    pub fn sample_excluding_newest(&self, rng: &mut ChaCha8Rng, batch_size: usize, newest: usize) -> Batch {
        assert!(
            self.len > newest,
            "sampling from {} of {} stored transitions",
            self.len.saturating_sub(newest),
            self.len
        );
        let n = self.len - newest;
        // Slots in age order start at 0 until the ring is full, then at `pos` (the oldest).
        let oldest = if self.len < self.capacity { 0 } else { self.pos };
        let idx: Vec<usize> =
            (0..batch_size).map(|_| (oldest + rng.random_range(0..n)) % self.capacity).collect();
        self.gather(&idx)
    }
}

impl Batch {
    pub fn to_device(&self, obs_dim: usize, act_dim: usize, device: Device) -> TensorBatch {
        let b = self.size as i64;
        let t = |v: &[f32], cols: usize| Tensor::from_slice(v).view([b, cols as i64]).to_device(device);
        TensorBatch {
            obs: t(&self.obs, obs_dim),
            actions: t(&self.actions, act_dim),
            rewards: t(&self.rewards, 1),
            next_obs: t(&self.next_obs, obs_dim),
            dones: t(&self.dones, 1),
        }
    }
}
