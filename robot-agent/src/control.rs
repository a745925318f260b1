//! The control loop: per step `observe → policy → LC-NS-KMP step → command → (wait one period
//! in fixed-rate mode) → outcome: reward and termination → queue`.
//!
//! [`ControlLoop::run_episode`] runs one episode on the calling thread (the agent's dedicated
//! control thread). In steady state it does not allocate and does not block: transitions go into
//! a bounded lock-free queue ([`crossbeam_queue::ArrayQueue`]) as fixed-size [`StepRecord`]s;
//! new policy weights are taken from a latest-only [`WeightMailbox`] only between episodes.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::{PolicyWeights, RewardTerms};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::policy::{ActMode, PolicyError, PolicyLimits, PolicyMlp};
use crate::primitives::RecedingHorizon;
use crate::task::{check_finite, AdapterFault, EpisodeTargets, Task, Workspace, MAX_ACT, MAX_OBS};

/// One transition in fixed-size storage (no allocation on the control thread).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRecord {
    pub episode_id: u64,
    /// 1-based step.
    pub step: u32,
    pub obs_dim: u8,
    pub act_dim: u8,
    pub obs: [f32; MAX_OBS],
    pub action: [f32; MAX_ACT],
    pub next_obs: [f32; MAX_OBS],
    pub reward: f32,
    pub terms: RewardTerms,
    pub terminated: bool,
    pub truncated: bool,
    /// Executed pose after the step (first `act_dim` entries; the primitive's output space).
    pub pose: [f64; 6],
    /// Commanded pose (the primitive's output) of the step, same layout.
    pub commanded: [f64; 6],
    /// The wrench after the step, in the frame of `pose` (see [`crate::task::TaskStep::wrench`]).
    pub wrench: Option<[f64; 6]>,
}

/// Summary of a finished episode (fixed size; the network side turns it into a message).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeRecord {
    pub episode_id: u64,
    pub episode_return: f64,
    pub success: bool,
    pub action_cost: f64,
    pub obstacle_cost: f64,
    pub force_cost: f64,
    pub terminal_reward: f64,
    pub length: u32,
    pub truncated: bool,
    pub targets: EpisodeTargets,
    pub policy_version: u64,
    pub restricted_zone_entries: u32,
    /// The policy was stale and the episode ran with ζ = 0.
    pub null_space_fallback: bool,
    /// The episode was ended by an emergency stop (it also counts as truncated).
    pub estopped: bool,
    /// When the control loop saw the e-stop (ns since the epoch; 0: not e-stopped): it commanded
    /// nothing from then on.
    pub estop_seen_ns: u64,
    /// Position of the loop's RNG (`ChaCha8Rng::get_word_pos`) when the episode started.
    pub rng_word_pos: u128,
}

impl EpisodeRecord {
    /// The episode ends here by the e-stop, seen now (truncated; nothing more is commanded).
    fn mark_estopped(&mut self) {
        self.estopped = true;
        self.estop_seen_ns = kgrl_protocol::now_ns();
        self.truncated = true;
    }
}

/// Latest-only slot for policy weights: the network side overwrites, the control loop takes.
/// Each posting is stamped with its arrival time: how old the policy is counts from there, not
/// from when an episode boundary let the control loop take it.
#[derive(Debug, Default, Clone)]
pub struct WeightMailbox(Arc<Mutex<Option<(PolicyWeights, u64)>>>);

impl WeightMailbox {
    /// Replaces whatever is waiting with `w`, received now.
    pub fn post(&self, w: PolicyWeights) {
        if let Ok(mut slot) = self.0.lock() {
            *slot = Some((w, kgrl_protocol::now_ns()));
        }
    }

    /// Takes the waiting weights and their arrival time (ns since the epoch), without blocking
    /// (`None` if empty or busy).
    pub fn take(&self) -> Option<(PolicyWeights, u64)> {
        self.0.try_lock().ok().and_then(|mut s| s.take())
    }

    /// Version of the weights waiting, if any (blocks briefly on the lock; not for the control
    /// thread's steps).
    pub fn waiting_version(&self) -> Option<u64> {
        self.0.lock().ok().and_then(|s| s.as_ref().map(|(w, _)| w.version))
    }
}

/// Counters the control thread shares with the rest of the agent.
#[derive(Debug, Default)]
pub struct LoopCounters {
    pub steps: AtomicU64,
    pub episodes: AtomicU64,
    pub deadline_misses: AtomicU64,
    /// Transitions dropped because the queue was full (real-time mode only).
    pub dropped: AtomicU64,
    pub rejected_weights: AtomicU64,
    pub weight_version: AtomicU64,
    /// Wall-clock (ns since epoch) when the weights in use arrived; 0 = none yet. The policy's
    /// age (status, `weight_staleness`) counts from here.
    pub weights_received_ns: AtomicU64,
    /// The current episode runs with ζ = 0 because the policy is stale.
    pub null_space_fallback: AtomicBool,
    /// Action entries the control thread had to clamp into `[−1, 1]` or zero (non-finite) before
    /// the primitive saw them (0 for a policy that behaves; see [`PolicyMlp::rescale`]).
    pub corrected_actions: AtomicU64,
}

/// `Rate::AsFastAsPossible` with a full queue: yields before the loop starts sleeping.
const QUEUE_FULL_YIELDS: u32 = 16;
/// `Rate::AsFastAsPossible` with a full queue: one wait once yielding did not free a slot.
const QUEUE_FULL_SLEEP: Duration = Duration::from_micros(200);

/// Timing of the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    /// Step as fast as possible (simulators); a full queue makes the loop wait for the network
    /// side instead of dropping data.
    AsFastAsPossible,
    /// Fixed rate (Hz); a step that overruns its period counts a deadline miss; a full queue
    /// drops the newest transition and counts it.
    Fixed(f64),
}

/// Configuration of the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopConfig {
    pub mode: ActMode,
    pub rate: Rate,
    /// After this long without fresh weights (once weights were accepted), act with ζ = 0.
    pub weight_staleness: Option<Duration>,
    pub seed: u64,
}

/// The agent's control loop over a task and its primitive.
pub struct ControlLoop<T: Task> {
    pub task: T,
    pub primitive: RecedingHorizon,
    pub policy: PolicyMlp,
    pub config: LoopConfig,
    rng: ChaCha8Rng,
    queue: Arc<ArrayQueue<StepRecord>>,
    mailbox: WeightMailbox,
    pub counters: Arc<LoopCounters>,
    obs: [f32; MAX_OBS],
    next_obs: [f32; MAX_OBS],
    action: [f32; MAX_ACT],
    zeta: [f64; MAX_ACT],
    p_cmd: [f64; 6],
    start: [f64; 6],
    /// Executed poses of the last episode (for plots; capacity reserved up front).
    pub executed: Vec<[f64; 2]>,
    /// Emergency stop, checked before every step (set from the operator's `EStop`): the episode
    /// ends at once and nothing more is commanded.
    pub estop: Arc<AtomicBool>,
    /// Checked before every step like `estop` (set on SIGINT / SIGTERM): the episode ends at once,
    /// truncated, but is not counted as e-stopped.
    pub interrupt: Arc<AtomicBool>,
    /// Checked before every step like `estop`: set when the agent's network link has ended (its
    /// thread returned or panicked). The episode ends with [`AdapterFault::LinkLost`] and nothing
    /// more is commanded: an agent that cannot be reached (no e-stop, no data out) does not go
    /// on blind.
    pub link_lost: Arc<AtomicBool>,
    /// Every commanded pose must lie in this box (the task's [`Task::workspace_margin`] around
    /// the null trajectory), or it is not commanded.
    pub workspace: Workspace,
    /// Wakes the queue's consumer when it has work ([`ControlLoop::set_queue_waker`]).
    waker: Option<QueueWaker>,
}

/// Wakes the thread that drains the step queue (the link thread) once there is work for it: a
/// full batch queued, or an episode's last step. Without one the consumer polls. Per step this
/// is one comparison and, when due, one [`Thread::unpark`](std::thread::Thread::unpark) (an
/// atomic swap, and a futex wake when the thread is parked; no allocation).
#[derive(Debug, Clone)]
pub struct QueueWaker {
    thread: std::thread::Thread,
    batch: usize,
}

impl QueueWaker {
    /// Wakes `thread` when at least `batch` records are queued (at least 1) or an episode ends.
    pub fn new(thread: std::thread::Thread, batch: usize) -> Self {
        Self { thread, batch: batch.max(1) }
    }

    #[inline]
    fn after_push(&self, queued: usize, episode_end: bool) {
        if episode_end || queued >= self.batch {
            self.thread.unpark();
        }
    }
}

impl<T: Task> ControlLoop<T> {
    pub fn new(
        task: T,
        primitive: RecedingHorizon,
        config: LoopConfig,
        queue: Arc<ArrayQueue<StepRecord>>,
        mailbox: WeightMailbox,
    ) -> Self {
        let (od, ad) = (task.obs_dim(), primitive.o());
        assert!(od <= MAX_OBS && ad <= MAX_ACT, "observation/action larger than MAX_OBS/MAX_ACT");
        assert_eq!(task.output_dim(), primitive.o(), "task and primitive output dimensions differ");
        let horizon = task.horizon();
        let null = primitive.null_trajectory();
        let mut start = [0.0; 6];
        for (i, s) in start.iter_mut().enumerate().take(ad) {
            *s = null[(0, i)];
        }
        let workspace = Workspace::around(null, &task.workspace_margin()[..ad]);
        Self {
            policy: PolicyMlp::untrained(od, ad),
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            task,
            primitive,
            config,
            queue,
            mailbox,
            counters: Arc::new(LoopCounters::default()),
            obs: [0.0; MAX_OBS],
            next_obs: [0.0; MAX_OBS],
            action: [0.0; MAX_ACT],
            zeta: [0.0; MAX_ACT],
            p_cmd: [0.0; 6],
            start,
            executed: Vec::with_capacity(horizon + 1),
            estop: Arc::new(AtomicBool::new(false)),
            interrupt: Arc::new(AtomicBool::new(false)),
            link_lost: Arc::new(AtomicBool::new(false)),
            workspace,
            waker: None,
        }
    }

    /// Holds every weights message and every action to `limits` from now on (the weights in use
    /// are forgotten: call before the first episode).
    pub fn set_policy_limits(&mut self, limits: PolicyLimits) {
        self.policy = PolicyMlp::with_limits(self.task.obs_dim(), self.primitive.o(), limits);
    }

    /// From now on, wake `waker`'s thread after a push that completes a batch or ends an
    /// episode (the link thread then sleeps between batches instead of polling). A batch larger
    /// than the queue counts as full at the queue's capacity.
    pub fn set_queue_waker(&mut self, mut waker: QueueWaker) {
        waker.batch = waker.batch.min(self.queue.capacity());
        self.waker = Some(waker);
    }

    /// Takes new weights if any wait (called between episodes only). Rejected weights are counted
    /// and returned; the previous policy stays.
    pub fn swap_weights(&mut self) -> Option<Result<u64, PolicyError>> {
        let (w, received_ns) = self.mailbox.take()?;
        Some(match self.policy.load(&w) {
            Ok(()) => {
                self.counters.weight_version.store(w.version, Ordering::Relaxed);
                self.counters.weights_received_ns.store(received_ns, Ordering::Relaxed);
                Ok(w.version)
            }
            Err(e) => {
                self.counters.rejected_weights.fetch_add(1, Ordering::Relaxed);
                Err(e)
            }
        })
    }

    fn policy_is_stale(&self) -> bool {
        let (Some(limit), accepted) =
            (self.config.weight_staleness, self.counters.weights_received_ns.load(Ordering::Relaxed))
        else {
            return false;
        };
        accepted != 0 && kgrl_protocol::now_ns().saturating_sub(accepted) > limit.as_nanos() as u64
    }

    /// Position of the loop's RNG in 32-bit words (`ChaCha8Rng::get_word_pos`): with
    /// [`LoopConfig::seed`] it fixes every random number the loop draws from here on.
    pub fn rng_word_pos(&self) -> u128 {
        self.rng.get_word_pos()
    }

    /// Moves the loop's RNG to `pos` (re-simulation of one episode from its logged position).
    pub fn set_rng_word_pos(&mut self, pos: u128) {
        self.rng.set_word_pos(pos);
    }

    /// Runs one episode; transitions go to the queue as they happen. The episode acts with ζ = 0
    /// when the policy is stale ([`LoopConfig::weight_staleness`]).
    pub fn run_episode(&mut self, episode_id: u64) -> Result<EpisodeRecord, AdapterFault> {
        let fallback = self.policy_is_stale();
        self.run_episode_with(episode_id, fallback)
    }

    /// [`ControlLoop::run_episode`] with the ζ = 0 fallback decided by the caller (`fallback`)
    /// instead of by the wall clock: what a re-simulation uses to replay a logged episode.
    pub fn run_episode_with(
        &mut self,
        episode_id: u64,
        fallback: bool,
    ) -> Result<EpisodeRecord, AdapterFault> {
        let (od, ad) = (self.task.obs_dim(), self.primitive.o());
        let rng_word_pos = self.rng.get_word_pos();
        self.counters.null_space_fallback.store(fallback, Ordering::Relaxed);
        self.primitive.reset();
        let targets = self.task.begin_episode(episode_id, &self.start[..ad])?;
        self.executed.clear();
        self.executed.push([self.start[0], self.start.get(1).copied().unwrap_or(0.0)]);
        let mut rec = EpisodeRecord {
            episode_id,
            targets,
            policy_version: self.policy.version(),
            null_space_fallback: fallback,
            rng_word_pos,
            ..Default::default()
        };
        self.task.observe(&mut self.obs[..od])?;
        check_finite("observation", &self.obs[..od])?;
        let horizon = self.task.horizon();
        let period = match self.config.rate {
            Rate::Fixed(hz) => Some(Duration::from_secs_f64(1.0 / hz)),
            Rate::AsFastAsPossible => None,
        };
        let mut next_deadline = Instant::now();
        for n in 1..=horizon {
            if self.estop.load(Ordering::Acquire) {
                rec.mark_estopped();
                break;
            }
            if self.interrupt.load(Ordering::Relaxed) {
                rec.truncated = true;
                break;
            }
            if self.link_lost.load(Ordering::Relaxed) {
                return Err(AdapterFault::LinkLost);
            }
            // Policy: ζ ∈ [−1, 1]^A (or 0 when the policy is stale), clamped here whatever the
            // weights compute: the agent owns its bounds.
            if fallback {
                self.action[..ad].fill(0.0);
            } else {
                self.policy.act(&self.obs[..od], self.config.mode, &mut self.rng, &mut self.action[..ad]);
            }
            let corrected = self.policy.rescale(&mut self.action[..ad], &mut self.zeta[..ad]);
            if corrected > 0 {
                self.counters.corrected_actions.fetch_add(corrected as u64, Ordering::Relaxed);
            }
            self.primitive
                .step(n, &self.zeta[..ad], &mut self.p_cmd[..ad])
                .map_err(|e| AdapterFault::Other(format!("primitive step {n}: {e}")))?;
            self.workspace.check(&self.p_cmd[..ad])?;
            // An e-stop that came while this step was computed: its target is not sent.
            if self.estop.load(Ordering::Acquire) {
                rec.mark_estopped();
                break;
            }
            self.task.note_action(&self.action[..ad]);
            self.task.command(&self.p_cmd[..ad])?;
            // Fixed rate: the robot moves for one period before the step is judged.
            if let Some(p) = period {
                next_deadline += p;
                let now = Instant::now();
                if now > next_deadline {
                    self.counters.deadline_misses.fetch_add(1, Ordering::Relaxed);
                    next_deadline = now;
                } else if self.wait_or_estop(next_deadline) {
                    // The e-stop came while the robot moved: this step is not judged, nothing
                    // more is commanded.
                    rec.mark_estopped();
                    break;
                }
            }
            let s = self.task.outcome()?;
            self.task.observe(&mut self.next_obs[..od])?;
            check_finite("observation", &self.next_obs[..od])?;
            let terms = [s.terms.action, s.terms.obstacle, s.terms.force, s.terms.terminal];
            check_finite("reward term", &terms)?;
            if self.executed.len() < self.executed.capacity() {
                self.executed.push([s.pose[0], s.pose[1]]);
            }
            let reward = s.terms.total();
            rec.episode_return += reward as f64;
            rec.action_cost += s.terms.action as f64;
            rec.obstacle_cost += s.terms.obstacle as f64;
            rec.force_cost += s.terms.force as f64;
            rec.terminal_reward += s.terms.terminal as f64;
            rec.restricted_zone_entries += s.in_zone as u32;
            rec.length = n as u32;
            let mut record = StepRecord {
                episode_id,
                step: n as u32,
                obs_dim: od as u8,
                act_dim: ad as u8,
                obs: self.obs,
                action: [0.0; MAX_ACT],
                next_obs: self.next_obs,
                reward,
                terms: s.terms,
                terminated: s.terminated,
                truncated: s.truncated,
                pose: s.pose,
                commanded: [0.0; 6],
                wrench: s.wrench,
            };
            record.action[..ad].copy_from_slice(&self.action[..ad]);
            record.commanded[..ad].copy_from_slice(&self.p_cmd[..ad]);
            self.push(record);
            self.counters.steps.fetch_add(1, Ordering::Relaxed);
            self.obs = self.next_obs;
            if s.terminated || s.truncated {
                rec.success = s.success;
                rec.truncated = s.truncated;
                break;
            }
        }
        self.counters.episodes.fetch_add(1, Ordering::Relaxed);
        Ok(rec)
    }

    /// Waits until `deadline`, or less when the e-stop is set meanwhile (`true`). The thread
    /// parks: whoever sets the e-stop unparks it ([`crate::link::OperatorFlags::apply`] does, for
    /// the thread registered with it), so an e-stop takes effect within the period, not after it.
    /// A spurious wake-up parks again. No allocation.
    fn wait_or_estop(&self, deadline: Instant) -> bool {
        loop {
            if self.estop.load(Ordering::Acquire) {
                return true;
            }
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            std::thread::park_timeout(deadline - now);
        }
    }

    fn push(&self, mut record: StepRecord) {
        let episode_end = record.terminated || record.truncated;
        let mut waits = 0u32;
        loop {
            match self.queue.push(record) {
                Ok(()) => {
                    if let Some(w) = &self.waker {
                        w.after_push(self.queue.len(), episode_end);
                    }
                    return;
                }
                Err(back) => match self.config.rate {
                    Rate::Fixed(_) => {
                        self.counters.dropped.fetch_add(1, Ordering::Relaxed);
                        return;
                    }
                    Rate::AsFastAsPossible => {
                        // The network side is behind: yield a few times, then sleep, so that a
                        // waiting simulator does not spin a core the network side (and, on a
                        // small machine, the learner) needs to catch up.
                        record = back;
                        if waits < QUEUE_FULL_YIELDS {
                            std::thread::yield_now();
                        } else {
                            std::thread::sleep(QUEUE_FULL_SLEEP);
                        }
                        waits += 1;
                    }
                },
            }
        }
    }
}
