//! Deterministic re-simulation: re-runs an agent's control code on the inputs its log recorded
//! and checks that it produces the logged outputs bit for bit.
//!
//! The agent logs (protocol version 5) everything its control code's outputs depend on:
//!
//! | input | message |
//! |---|---|
//! | method, act mode, loop seed, primitive parameters (λ, β, ℓ, h, GMM, t_s, C_mod, Σ_E), digests of the demonstrations and of the null trajectory | [`AgentRunConfig`], put once at start |
//! | the demonstrations (when not the committed ones) | [`PrimitiveSummary::demos`] |
//! | per episode: policy version, RNG position at the start, ζ = 0 fallback | [`EpisodeSummary`] |
//! | the weights of each version | [`PolicyWeights`] |
//! | per step: observation and next observation, reward, termination | [`Transition`] |
//!
//! and the outputs: the action (`Transition::action`, f32) of every step and the commanded pose
//! (`AgentState::commanded_pose`, f64) of every `state_every`-th step (every step by default).
//!
//! [`resimulate`] rebuilds the primitive exactly as the agent did ([`rebuild_primitive`]: the
//! same `sim2d::setup::build`, checked against the logged null-trajectory digest), and per
//! episode loads the logged weights of the version the episode used into a fresh
//! [`PolicyMlp`], moves the loop's RNG to the logged position and runs the real
//! [`ControlLoop::run_episode_with`] (policy `act` + `rescale` + `RecedingHorizon::step`) on a
//! [`LoggedTask`] that serves the logged observations. Each step record it emits is compared
//! with the log: observation (the loop's own copy of the previous step's next observation),
//! action and commanded pose by their bits; and at an episode's end the RNG position against
//! the next episode's logged start. Episodes are independent (each starts from its logged RNG
//! position and weights), so one can be re-simulated alone (`--episode K`).
//!
//! Pure Rust: the caller decodes the messages (the `robot-agent-tools resim` CLI reads an MCAP log with
//! `kgrl_log_tools`) and hands them to [`AgentLog::add`].

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::sync::Arc;

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::{
    ActionMode, AgentRunConfig, AgentState, Body, EpisodeSummary, PolicyWeights, PrimitiveParams,
    PrimitiveSummary, Transition,
};
use nalgebra::DMatrix;
use serde::Serialize;

use crate::control::{ControlLoop, LoopConfig, Rate, StepRecord, WeightMailbox};
use crate::policy::{ActMode, PolicyError, PolicyMlp};
use crate::primitives::demos::DemoSet;
use crate::primitives::{
    ExternalCovariance, Method, PrimitiveError, PrimitiveRecipe, RecedingHorizon, SigmaEError,
};
use crate::sim2d::setup::{build, committed_demos, reference, Sim2dPrimitiveParams};
use crate::sim2d::Sim2dGeometry;
use crate::task::{AdapterFault, EpisodeTargets, Task, TaskStep, MAX_ACT, MAX_OBS};

/// The adapters whose primitive [`rebuild_primitive`] knows how to rebuild (both use the 2-D
/// scene's `sim2d::setup::build`).
pub const SUPPORTED_ADAPTERS: [&str; 2] = ["sim2d", "external"];

/// Why a log could not be re-simulated (a mismatch is not an error: see [`ResimReport`]).
#[derive(Debug, thiserror::Error)]
pub enum ResimError {
    #[error(
        "no AgentRunConfig of agent `{agent}` in the log{others} (logs written before protocol version 5, or by a recorder that started after the agent, lack it)"
    )]
    NoConfig { agent: String, others: String },
    #[error("agent `{agent}` has no EpisodeSummary in the log")]
    NoEpisodes { agent: String },
    #[error("agent `{agent}` has no episode {episode} in the log; logged episodes: {available}")]
    UnknownEpisode { agent: String, episode: u64, available: String },
    #[error(
        "episode {episode} acted with policy version {version}, which is not in the log (PolicyWeights versions logged: {available})"
    )]
    MissingWeights { episode: u64, version: u64, available: String },
    #[error("policy version {version} from the log does not load: {source}")]
    Weights {
        version: u64,
        #[source]
        source: PolicyError,
    },
    #[error(
        "episode {episode}: the log has {found} of its {length} transitions (first missing: step {missing})"
    )]
    MissingSteps { episode: u64, length: u32, found: usize, missing: u32 },
    #[error("episode {episode} step {step}: the log holds two different copies of its transition")]
    ConflictingCopies { episode: u64, step: u32 },
    #[error("adapter `{adapter}`: re-simulation knows the primitive of {supported:?} only")]
    UnsupportedAdapter { adapter: String, supported: [&'static str; 2] },
    #[error("demonstrations: {0}")]
    Demos(String),
    #[error("rebuilding the primitive: {0}")]
    Primitive(#[from] PrimitiveError),
    #[error("the logged Σ_E {0}")]
    SigmaE(#[from] SigmaEError),
    #[error(
        "the rebuilt primitive differs from the agent's: null-trajectory digest {rebuilt:#018x}, logged {logged:#018x} (another build of the agent, or parameters the config does not carry)"
    )]
    PrimitiveDiffers { logged: u64, rebuilt: u64 },
    #[error("the config's dimensions (obs {obs_dim}, act {act_dim}) exceed what the control loop carries or disagree with the primitive's output dimension {output_dim}")]
    Dimensions { obs_dim: u32, act_dim: u32, output_dim: usize },
    #[error("episode {episode}: the re-simulated loop stopped: {fault}")]
    Loop { episode: u64, fault: AdapterFault },
}

/// The messages of one agent, gathered from a log (in any order; duplicates such as resent
/// transitions or corrected episode summaries are folded).
#[derive(Debug, Clone, Default)]
pub struct AgentLog {
    pub agent_id: String,
    pub config: Option<AgentRunConfig>,
    pub primitive: Option<PrimitiveSummary>,
    /// The first summary of each episode.
    pub episodes: BTreeMap<u64, EpisodeSummary>,
    /// episode → step → transition.
    pub transitions: BTreeMap<u64, BTreeMap<u32, Transition>>,
    /// (episode, step) → state.
    pub states: BTreeMap<(u64, u32), AgentState>,
    /// version → weights (the first copy of each).
    pub weights: BTreeMap<u64, PolicyWeights>,
    /// Other agents whose messages went by, for error messages.
    pub other_agents: BTreeSet<String>,
    /// Two different copies of one (episode, step) transition.
    pub conflicts: Vec<(u64, u32)>,
}

impl AgentLog {
    pub fn new(agent_id: impl Into<String>) -> Self {
        Self { agent_id: agent_id.into(), ..Self::default() }
    }

    /// Takes one decoded message; returns whether it belongs to this agent's re-simulation.
    /// `PolicyWeights` carry no agent id: the caller passes those of the agent's learner only.
    pub fn add(&mut self, body: Body) -> bool {
        let mine = |log: &mut Self, id: &str| {
            if id != log.agent_id {
                log.other_agents.insert(id.to_owned());
            }
            id == log.agent_id
        };
        match body {
            Body::AgentRunConfig(c) if mine(self, &c.agent_id) => {
                self.config.get_or_insert(c);
            }
            Body::PrimitiveSummary(p) if mine(self, &p.agent_id) => {
                self.primitive.get_or_insert(p);
            }
            Body::EpisodeSummary(s) if mine(self, &s.agent_id) => {
                self.episodes.entry(s.episode_id).or_insert(s);
            }
            Body::AgentState(s) if mine(self, &s.agent_id) => {
                self.states.entry((s.episode_id, s.step)).or_insert(s);
            }
            Body::TransitionBatch(b) if mine(self, &b.agent_id) => {
                for t in b.transitions {
                    let steps = self.transitions.entry(t.episode_id).or_default();
                    match steps.get(&t.step) {
                        None => {
                            steps.insert(t.step, t);
                        }
                        // A resend carries the same transition (its seq included).
                        Some(old) if *old == t => {}
                        Some(_) => self.conflicts.push((t.episode_id, t.step)),
                    }
                }
            }
            Body::PolicyWeights(w) => {
                self.weights.entry(w.version).or_insert(w);
            }
            _ => return false,
        }
        true
    }
}

/// A value compared by its bits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Value {
    F32(f32),
    F64(f64),
    /// A step count or RNG word position.
    Count(u128),
}

impl fmt::Display for Value {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Value::F32(x) => write!(f, "{x:e} (bits {:#010x})", x.to_bits()),
            Value::F64(x) => write!(f, "{x:e} (bits {:#018x})", x.to_bits()),
            Value::Count(n) => write!(f, "{n}"),
        }
    }
}

/// The first difference between the log and the re-simulation in one episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Mismatch {
    pub episode: u64,
    /// 1-based step (for `steps` and `rng_word_pos_at_end`: the episode's last logged step).
    pub step: u32,
    /// `action[i]`, `commanded_pose[i]`, `obs[i]`, `steps` or `rng_word_pos_at_end`.
    pub field: String,
    pub logged: Value,
    pub resimulated: Value,
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "episode {} step {}: {} logged {} re-simulated {}",
            self.episode, self.step, self.field, self.logged, self.resimulated
        )
    }
}

/// One re-simulated episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeCheck {
    pub episode: u64,
    pub policy_version: u64,
    /// Steps re-simulated (= the logged length when nothing differs).
    pub steps: u32,
    /// Steps whose commanded pose was in the log (`AgentState`) and compared.
    pub commanded_checked: u32,
    pub mismatch: Option<Mismatch>,
}

/// What [`resimulate`] found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResimReport {
    pub agent_id: String,
    pub episodes: Vec<EpisodeCheck>,
}

impl ResimReport {
    /// The first mismatch, in episode order.
    pub fn first_mismatch(&self) -> Option<&Mismatch> {
        self.episodes.iter().find_map(|e| e.mismatch.as_ref())
    }

    pub fn identical(&self) -> bool {
        self.first_mismatch().is_none()
    }

    /// Steps re-simulated over all episodes.
    pub fn steps(&self) -> u64 {
        self.episodes.iter().map(|e| e.steps as u64).sum()
    }

    pub fn commanded_checked(&self) -> u64 {
        self.episodes.iter().map(|e| e.commanded_checked as u64).sum()
    }
}

impl fmt::Display for ResimReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let differ: Vec<u64> =
            self.episodes.iter().filter(|e| e.mismatch.is_some()).map(|e| e.episode).collect();
        match self.first_mismatch() {
            None => write!(
                f,
                "{}: {} episode{}, {} steps identical (actions at every step, commanded poses at {} steps, bit for bit)",
                self.agent_id,
                self.episodes.len(),
                if self.episodes.len() == 1 { "" } else { "s" },
                self.steps(),
                self.commanded_checked()
            ),
            Some(m) => write!(
                f,
                "{}: MISMATCH at {m}\n{} of {} episodes differ: {differ:?}",
                self.agent_id,
                differ.len(),
                self.episodes.len()
            ),
        }
    }
}

/// FNV-1a, 64 bit, over `bytes` (continuing from `h`; start with [`FNV_OFFSET`]).
fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

fn digest_matrix(mut h: u64, m: &DMatrix<f64>) -> u64 {
    h = fnv1a(h, &(m.nrows() as u64).to_le_bytes());
    h = fnv1a(h, &(m.ncols() as u64).to_le_bytes());
    for i in 0..m.nrows() {
        for j in 0..m.ncols() {
            h = fnv1a(h, &m[(i, j)].to_le_bytes());
        }
    }
    h
}

/// Digest of demonstrations ([`AgentRunConfig::demos_digest`]): per demonstration its rows and
/// columns (u64 LE) and its values row-major (f64 LE), FNV-1a 64.
pub fn demos_digest(demos: &DemoSet) -> u64 {
    demos.demos.iter().fold(FNV_OFFSET, digest_matrix)
}

/// Digest of a primitive's null trajectory (`N × O`, row-major f64 LE, FNV-1a 64).
pub fn null_trajectory_digest(primitive: &RecedingHorizon) -> u64 {
    digest_matrix(FNV_OFFSET, primitive.null_trajectory())
}

/// The primitive method of a protocol method.
pub fn primitive_method(m: kgrl_protocol::Method) -> Method {
    match m {
        kgrl_protocol::Method::Kgrl => Method::Kgrl,
        kgrl_protocol::Method::EuKgrl => Method::EuKgrl,
        kgrl_protocol::Method::EuKgrlCorrected => Method::EuKgrlCorrected,
        kgrl_protocol::Method::Residual => Method::Residual,
        kgrl_protocol::Method::ResidualConstrained => Method::ResidualConstrained,
    }
}

pub fn action_mode(m: ActMode) -> ActionMode {
    match m {
        ActMode::Stochastic => ActionMode::Stochastic,
        ActMode::Deterministic => ActionMode::Deterministic,
        ActMode::Zero => ActionMode::Zero,
    }
}

pub fn act_mode(m: ActionMode) -> ActMode {
    match m {
        ActionMode::Stochastic => ActMode::Stochastic,
        ActionMode::Deterministic => ActMode::Deterministic,
        ActionMode::Zero => ActMode::Zero,
    }
}

/// What the agent knows about its run besides its control loop (for [`run_config`]).
#[derive(Debug, Clone, Copy)]
pub struct RunFacts<'a> {
    pub agent_id: &'a str,
    pub method: kgrl_protocol::Method,
    /// The adapter's CLI name.
    pub adapter: &'a str,
    /// The parameters the primitive was built with (Σ_E as used).
    pub params: &'a Sim2dPrimitiveParams,
    /// Where the demonstrations came from.
    pub demos_source: &'a str,
    pub state_every: u32,
}

/// The [`AgentRunConfig`] of a control loop about to run (built with `facts.params`).
pub fn run_config<T: Task>(control: &ControlLoop<T>, facts: &RunFacts<'_>) -> AgentRunConfig {
    let p = facts.params;
    let demos = p.demo_set();
    let c = &control.config;
    AgentRunConfig {
        agent_id: facts.agent_id.to_owned(),
        method: facts.method,
        adapter: facts.adapter.to_owned(),
        act_mode: action_mode(c.mode),
        loop_seed: c.seed,
        obs_dim: control.task.obs_dim() as u32,
        act_dim: control.primitive.o() as u32,
        horizon: control.task.horizon() as u32,
        primitive: PrimitiveParams {
            lambda: p.recipe.lambda,
            beta: p.recipe.beta,
            length_scale: p.recipe.length_scale,
            h: p.recipe.h as u32,
            gmm_components: p.recipe.gmm_components as u32,
            gmm_seed: p.recipe.gmm_seed,
            t_s: p.recipe.t_s as u32,
            c_mod: p.recipe.c_mod,
            sigma_e: p.sigma_e.map(|s| {
                let v = s.row_major();
                [v[0], v[1], v[2], v[3]]
            }),
        },
        demos_source: facts.demos_source.to_owned(),
        demos_count: demos.demos.len() as u32,
        demos_digest: demos_digest(&demos),
        null_trajectory_digest: null_trajectory_digest(&control.primitive),
        state_every: facts.state_every,
        rate_hz: match c.rate {
            Rate::Fixed(hz) => Some(hz),
            Rate::AsFastAsPossible => None,
        },
        weight_staleness_s: c.weight_staleness.map(|d| d.as_secs_f64()),
    }
}

/// The primitive the agent of `config` built: its parameters, the demonstrations (the committed
/// ones when the digest says so, else those of `summary`), `sim2d::setup::build` on the default
/// scene; the result's null trajectory must match the logged digest.
pub fn rebuild_primitive(
    config: &AgentRunConfig,
    summary: Option<&PrimitiveSummary>,
) -> Result<RecedingHorizon, ResimError> {
    if !SUPPORTED_ADAPTERS.contains(&config.adapter.as_str()) {
        return Err(ResimError::UnsupportedAdapter {
            adapter: config.adapter.clone(),
            supported: SUPPORTED_ADAPTERS,
        });
    }
    let p = &config.primitive;
    let mut params = Sim2dPrimitiveParams {
        recipe: PrimitiveRecipe {
            lambda: p.lambda,
            beta: p.beta,
            length_scale: p.length_scale,
            h: p.h as usize,
            gmm_components: p.gmm_components as usize,
            gmm_seed: p.gmm_seed,
            t_s: p.t_s as usize,
            c_mod: p.c_mod,
            ..Sim2dPrimitiveParams::default().recipe
        },
        sigma_e: p.sigma_e.map(|v| ExternalCovariance::from_row_major(&v)).transpose()?,
        demos: None,
    };
    if demos_digest(&committed_demos()) != config.demos_digest {
        let s = summary.ok_or_else(|| {
            ResimError::Demos(format!(
                "the agent fitted its primitive on demonstrations from {} (digest {:#018x}), not the committed ones, and the log has no PrimitiveSummary of it to take them from",
                config.demos_source, config.demos_digest
            ))
        })?;
        let arrays = s
            .demos
            .iter()
            .map(|m| DMatrix::from_row_slice(m.rows as usize, m.cols as usize, &m.data))
            .collect();
        let set = DemoSet::from_arrays(arrays, &config.demos_source)?;
        let found = demos_digest(&set);
        if found != config.demos_digest {
            return Err(ResimError::Demos(format!(
                "the PrimitiveSummary's {} demonstrations have digest {found:#018x}, the config says {} with {:#018x}",
                set.demos.len(),
                config.demos_count,
                config.demos_digest
            )));
        }
        params.demos = Some(set);
    }
    let primitive =
        build(primitive_method(config.method), &params, &Sim2dGeometry::default(), reference(&params)?)?;
    let rebuilt = null_trajectory_digest(&primitive);
    if rebuilt != config.null_trajectory_digest {
        return Err(ResimError::PrimitiveDiffers { logged: config.null_trajectory_digest, rebuilt });
    }
    Ok(primitive)
}

/// A [`Task`] that serves one logged episode: the observation before step 1, then after each
/// step that step's logged next observation, reward terms and termination. The last logged
/// step ends the episode (as truncated if the log says neither: an episode cut by an emergency
/// stop). Commands go nowhere; the executed pose is the logged one where an `AgentState` has it.
#[derive(Debug, Clone)]
pub struct LoggedTask {
    obs_dim: usize,
    output_dim: usize,
    horizon: usize,
    steps: Vec<Transition>,
    poses: Vec<Option<[f64; 6]>>,
    targets: EpisodeTargets,
    success: bool,
    /// Outcomes served in this episode.
    served: usize,
}

impl LoggedTask {
    pub fn new(obs_dim: usize, output_dim: usize, horizon: usize) -> Self {
        Self {
            obs_dim,
            output_dim,
            horizon,
            steps: Vec::new(),
            poses: Vec::new(),
            targets: EpisodeTargets::default(),
            success: false,
            served: 0,
        }
    }

    /// The episode the next [`Task::begin_episode`] serves: its transitions in step order, the
    /// logged executed poses (per step, where known) and its summary.
    pub fn load(&mut self, steps: Vec<Transition>, poses: Vec<Option<[f64; 6]>>, summary: &EpisodeSummary) {
        let d = summary.target_estimate.len().min(3);
        let mut targets = EpisodeTargets { dims: d, ..Default::default() };
        targets.estimate[..d].copy_from_slice(&summary.target_estimate[..d]);
        targets.truth = summary.true_target.as_ref().map(|t| {
            let mut a = [0.0; 3];
            let n = t.len().min(3);
            a[..n].copy_from_slice(&t[..n]);
            a
        });
        self.steps = steps;
        self.poses = poses;
        self.targets = targets;
        self.success = summary.success;
        self.served = 0;
    }
}

impl Task for LoggedTask {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn output_dim(&self) -> usize {
        self.output_dim
    }

    fn horizon(&self) -> usize {
        self.horizon.max(self.steps.len())
    }

    fn begin_episode(&mut self, _episode: u64, _start: &[f64]) -> Result<EpisodeTargets, AdapterFault> {
        self.served = 0;
        Ok(self.targets)
    }

    fn observe(&mut self, obs: &mut [f32]) -> Result<(), AdapterFault> {
        let logged = match self.served {
            0 => self.steps.first().map(|t| &t.obs),
            k => self.steps.get(k - 1).map(|t| &t.next_obs),
        }
        .ok_or_else(|| {
            AdapterFault::Other(format!("the log has no observation after step {}", self.served))
        })?;
        if logged.len() != obs.len() {
            return Err(AdapterFault::Other(format!(
                "logged observation has {} entries, the config says {}",
                logged.len(),
                obs.len()
            )));
        }
        obs.copy_from_slice(logged);
        Ok(())
    }

    fn command(&mut self, _p_cmd: &[f64]) -> Result<(), AdapterFault> {
        Ok(())
    }

    fn outcome(&mut self) -> Result<TaskStep, AdapterFault> {
        let k = self.served;
        let t =
            self.steps.get(k).ok_or_else(|| AdapterFault::Other(format!("the log ends after step {k}")))?;
        self.served += 1;
        let last = self.served == self.steps.len();
        Ok(TaskStep {
            terms: t.terms,
            success: last && self.success,
            terminated: t.terminated,
            truncated: t.truncated || (last && !t.terminated),
            in_zone: false,
            pose: self.poses.get(k).copied().flatten().unwrap_or([0.0; 6]),
            wrench: None,
        })
    }

    /// A replay commands what the logged run commanded: no limits of its own.
    fn workspace_margin(&self) -> [f64; crate::task::MAX_ACT] {
        [f64::INFINITY; crate::task::MAX_ACT]
    }

    fn set_target_estimate(&mut self, _position: [f64; 3]) {}
}

fn list<T: fmt::Display>(items: impl IntoIterator<Item = T>) -> String {
    let v: Vec<String> = items.into_iter().map(|x| x.to_string()).collect();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

/// Re-simulates `only` (one episode) or every episode of `log` that has a summary, in order,
/// and compares with the log. `Err` when the log lacks something the re-simulation needs;
/// `Ok` with [`ResimReport::first_mismatch`] telling whether the outputs are identical.
pub fn resimulate(log: &AgentLog, only: Option<u64>) -> Result<ResimReport, ResimError> {
    let agent = log.agent_id.clone();
    let config = log.config.as_ref().ok_or_else(|| ResimError::NoConfig {
        agent: agent.clone(),
        others: if log.other_agents.is_empty() {
            String::new()
        } else {
            format!(" (agents seen: {})", list(&log.other_agents))
        },
    })?;
    if log.episodes.is_empty() {
        return Err(ResimError::NoEpisodes { agent });
    }
    let ids: Vec<u64> = match only {
        Some(k) if log.episodes.contains_key(&k) => vec![k],
        Some(k) => {
            return Err(ResimError::UnknownEpisode {
                agent,
                episode: k,
                available: episode_ranges(log.episodes.keys().copied()),
            })
        }
        None => log.episodes.keys().copied().collect(),
    };
    if let Some(&(episode, step)) = log.conflicts.iter().find(|(e, _)| ids.contains(e)) {
        return Err(ResimError::ConflictingCopies { episode, step });
    }
    let primitive = rebuild_primitive(config, log.primitive.as_ref())?;
    let (od, ad) = (config.obs_dim as usize, config.act_dim as usize);
    if od > MAX_OBS || ad > MAX_ACT || ad != primitive.o() {
        return Err(ResimError::Dimensions {
            obs_dim: config.obs_dim,
            act_dim: config.act_dim,
            output_dim: primitive.o(),
        });
    }
    let loop_cfg = LoopConfig {
        mode: act_mode(config.act_mode),
        rate: Rate::AsFastAsPossible,
        weight_staleness: None,
        seed: config.loop_seed,
    };
    let capacity = config.horizon as usize + 1;
    let queue = Arc::new(ArrayQueue::new(capacity.max(2)));
    let task = LoggedTask::new(od, ad, config.horizon as usize);
    let mut control = ControlLoop::new(task, primitive, loop_cfg, queue.clone(), WeightMailbox::default());
    let mut policies: BTreeMap<u64, PolicyMlp> = BTreeMap::new();
    let mut report = ResimReport { agent_id: agent.clone(), episodes: Vec::new() };
    for &e in &ids {
        let summary = &log.episodes[&e];
        let empty = BTreeMap::new();
        let logged = log.transitions.get(&e).unwrap_or(&empty);
        if let Some(missing) = (1..=summary.length).find(|s| !logged.contains_key(s)) {
            return Err(ResimError::MissingSteps {
                episode: e,
                length: summary.length,
                found: logged.range(1..=summary.length).count(),
                missing,
            });
        }
        let steps: Vec<Transition> = logged.range(1..=summary.length).map(|(_, t)| t.clone()).collect();
        let poses = (1..=summary.length)
            .map(|s| {
                log.states.get(&(e, s)).map(|st| {
                    let mut p = [0.0; 6];
                    let n = st.pose.len().min(6);
                    p[..n].copy_from_slice(&st.pose[..n]);
                    p
                })
            })
            .collect();
        // The weights of the episode's version, in a fresh policy (version 0: none, uniform).
        let v = summary.policy_version;
        let policy = match policies.entry(v) {
            std::collections::btree_map::Entry::Occupied(p) => p.into_mut(),
            std::collections::btree_map::Entry::Vacant(slot) => {
                let mut p = PolicyMlp::untrained(od, ad);
                if v > 0 {
                    let w = log.weights.get(&v).ok_or_else(|| ResimError::MissingWeights {
                        episode: e,
                        version: v,
                        available: list(log.weights.keys()),
                    })?;
                    p.load(w).map_err(|source| ResimError::Weights { version: v, source })?;
                }
                slot.insert(p)
            }
        };
        control.policy = policy.clone();
        control.set_rng_word_pos(summary.rng_word_pos);
        control.task.load(steps, poses, summary);
        let rec = control
            .run_episode_with(e, summary.null_space_fallback)
            .map_err(|fault| ResimError::Loop { episode: e, fault })?;
        let mut produced = Vec::with_capacity(rec.length as usize);
        while let Some(r) = queue.pop() {
            produced.push(r);
        }
        let mut check = compare(log, summary, logged, &produced, ad);
        // The RNG's position at the end must be where the next episode's log says it started.
        if check.mismatch.is_none() {
            if let Some(next) = log.episodes.get(&(e + 1)) {
                let end = control.rng_word_pos();
                if end != next.rng_word_pos {
                    check.mismatch = Some(Mismatch {
                        episode: e,
                        step: summary.length,
                        field: "rng_word_pos_at_end".into(),
                        logged: Value::Count(next.rng_word_pos),
                        resimulated: Value::Count(end),
                    });
                }
            }
        }
        tracing::debug!(
            episode = e,
            steps = check.steps,
            identical = check.mismatch.is_none(),
            "re-simulated"
        );
        report.episodes.push(check);
    }
    Ok(report)
}

/// Compares the step records a re-simulated episode produced with the logged ones.
fn compare(
    log: &AgentLog,
    summary: &EpisodeSummary,
    logged: &BTreeMap<u32, Transition>,
    produced: &[StepRecord],
    ad: usize,
) -> EpisodeCheck {
    let e = summary.episode_id;
    let mut check = EpisodeCheck {
        episode: e,
        policy_version: summary.policy_version,
        steps: produced.len() as u32,
        commanded_checked: 0,
        mismatch: None,
    };
    let mismatch = |step: u32, field: String, logged: Value, resimulated: Value| {
        Some(Mismatch { episode: e, step, field, logged, resimulated })
    };
    for r in produced {
        let t = &logged[&r.step];
        let od = t.obs.len();
        if let Some(i) = (0..od).find(|&i| t.obs[i].to_bits() != r.obs[i].to_bits()) {
            check.mismatch =
                mismatch(r.step, format!("obs[{i}]"), Value::F32(t.obs[i]), Value::F32(r.obs[i]));
            return check;
        }
        if t.action.len() != ad {
            check.mismatch = mismatch(
                r.step,
                "action length".into(),
                Value::Count(t.action.len() as u128),
                Value::Count(ad as u128),
            );
            return check;
        }
        if let Some(i) = (0..ad).find(|&i| t.action[i].to_bits() != r.action[i].to_bits()) {
            check.mismatch =
                mismatch(r.step, format!("action[{i}]"), Value::F32(t.action[i]), Value::F32(r.action[i]));
            return check;
        }
        if let Some(st) = log.states.get(&(e, r.step)) {
            let c = &st.commanded_pose;
            if let Some(i) =
                (0..ad).find(|&i| c.get(i).map(|x| x.to_bits()) != Some(r.commanded[i].to_bits()))
            {
                check.mismatch = mismatch(
                    r.step,
                    format!("commanded_pose[{i}]"),
                    Value::F64(c.get(i).copied().unwrap_or(f64::NAN)),
                    Value::F64(r.commanded[i]),
                );
                return check;
            }
            check.commanded_checked += 1;
        }
    }
    if produced.len() != summary.length as usize {
        check.mismatch = mismatch(
            summary.length,
            "steps".into(),
            Value::Count(summary.length as u128),
            Value::Count(produced.len() as u128),
        );
    }
    check
}

/// `0-3, 5, 7-9` from sorted ids.
fn episode_ranges(ids: impl Iterator<Item = u64>) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut run: Option<(u64, u64)> = None;
    for id in ids {
        run = match run {
            Some((a, b)) if id == b + 1 => Some((a, id)),
            Some((a, b)) => {
                out.push(if a == b { a.to_string() } else { format!("{a}-{b}") });
                Some((id, id))
            }
            None => Some((id, id)),
        };
    }
    if let Some((a, b)) = run {
        out.push(if a == b { a.to_string() } else { format!("{a}-{b}") });
    }
    out.join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_ranges_are_compact() {
        assert_eq!(episode_ranges([0, 1, 2, 3, 5, 7, 8, 9].into_iter()), "0-3, 5, 7-9");
        assert_eq!(episode_ranges(std::iter::empty()), "");
    }

    #[test]
    fn the_committed_demos_digest_is_stable_and_sensitive() {
        let d = committed_demos();
        assert_eq!(demos_digest(&d), demos_digest(&committed_demos()));
        let mut e = d.clone();
        e.demos[3][(10, 1)] = f64::from_bits(e.demos[3][(10, 1)].to_bits() + 1);
        assert_ne!(demos_digest(&d), demos_digest(&e));
    }
}
