//! What the control loop drives: a hardware adapter plus the task's observation, reward and
//! termination rules.
//!
//! [`HardwareAdapter`] is the robot side (reset, read state, command a target pose, faults);
//! [`Task`] is what the control loop talks to. The 2-D simulation implements both in one type
//! ([`Sim2dTask`]); a real robot pairs an adapter with a task's rules.

use kgrl_protocol::RewardTerms;

use crate::sim2d::{GoalSampler, Sim2d, Sim2dGeometry, Sim2dRules};

/// The largest observation / action the control loop carries without allocation.
pub const MAX_OBS: usize = 32;
pub const MAX_ACT: usize = 8;

/// What an adapter can do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capabilities {
    /// Dimension `O` of the commanded pose.
    pub output_dim: usize,
    /// The adapter measures a wrench.
    pub has_wrench: bool,
}

/// A measured robot state. Pose has `output_dim` entries (first `output_dim` of the array).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotState {
    pub pose: [f64; 6],
    pub wrench: [f64; 6],
    /// Seconds since the adapter started.
    pub time_s: f64,
}

/// Why the adapter stopped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdapterFault {
    #[error("collision detected (force {force_n:.1} N)")]
    Collision { force_n: f64 },
    #[error("robot state is stale ({age_s:.3} s old, limit {limit_s:.3} s)")]
    Stale { age_s: f64, limit_s: f64 },
    #[error("non-finite {what} at index {index}: refusing to act on it")]
    NonFinite { what: &'static str, index: usize },
    #[error("commanded pose axis {axis} = {value} is outside the workspace [{low}, {high}]: not commanded")]
    Workspace { axis: usize, value: f64, low: f64, high: f64 },
    #[error("the agent's network link has ended: stopped commanding")]
    LinkLost,
    #[error("adapter: {0}")]
    Other(String),
}

/// The box a commanded pose must lie in (the primitive's output space, first `O` entries; output
/// units), checked by the control loop before every command: a pose outside it is not sent and
/// the episode ends with [`AdapterFault::Workspace`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    pub low: [f64; MAX_ACT],
    pub high: [f64; MAX_ACT],
}

impl Workspace {
    /// The bounding box of `path` (rows: steps, `O` columns) widened by `margin[i]` on axis `i`.
    pub fn around(path: &nalgebra::DMatrix<f64>, margin: &[f64]) -> Self {
        let mut w = Workspace { low: [f64::NEG_INFINITY; MAX_ACT], high: [f64::INFINITY; MAX_ACT] };
        for i in 0..path.ncols().min(MAX_ACT) {
            let col = path.column(i);
            let m = margin.get(i).copied().unwrap_or(f64::INFINITY);
            w.low[i] = col.min() - m;
            w.high[i] = col.max() + m;
        }
        w
    }

    /// `Ok` when every entry of `p` lies in the box (a NaN lies nowhere).
    pub fn check(&self, p: &[f64]) -> Result<(), AdapterFault> {
        for (axis, &value) in p.iter().enumerate() {
            let (low, high) = (self.low[axis], self.high[axis]);
            if !(value >= low && value <= high) {
                return Err(AdapterFault::Workspace { axis, value, low, high });
            }
        }
        Ok(())
    }
}

/// A target estimate outside the region the scenario is built for.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("target estimate axis {axis} = {value} m is outside [{low}, {high}] m: refused")]
pub struct EstimateOutOfRange {
    pub axis: usize,
    pub value: f64,
    pub low: f64,
    pub high: f64,
}

/// The 2-D scenes' workspace margin: 1 m around the null trajectory's bounding box on both axes.
/// The largest offset ζ = ±1 reaches in the scene is 0.60 m; an attack's ±20 box reached 11.9 m.
pub const SIM2D_WORKSPACE_MARGIN_M: f64 = 1.0;

/// The index of the first non-finite entry of `v`, as a fault naming `what`.
pub fn check_finite(what: &'static str, v: &[f32]) -> Result<(), AdapterFault> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(AdapterFault::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// The robot side: simulators now, real robots later.
pub trait HardwareAdapter: Send {
    fn capabilities(&self) -> Capabilities;
    /// Moves to `start` (first `output_dim` entries used) and waits there.
    fn reset(&mut self, start: &[f64]) -> Result<(), AdapterFault>;
    fn read_state(&mut self) -> Result<RobotState, AdapterFault>;
    /// Commands the target pose (first `output_dim` entries).
    fn command(&mut self, target: &[f64]) -> Result<(), AdapterFault>;
    /// A fault raised since the last call (collision, protective stop), if any.
    fn fault(&mut self) -> Option<AdapterFault>;
}

/// One step's outcome as the task judges it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TaskStep {
    pub terms: RewardTerms,
    pub success: bool,
    pub terminated: bool,
    pub truncated: bool,
    /// The executed pose was inside a restricted zone.
    pub in_zone: bool,
    /// Executed pose (first `output_dim` entries).
    pub pose: [f64; 6],
    /// The wrench measured after the step, `[fx fy fz tx ty tz]` (N, N·m) at the tool, expressed
    /// in the frame of `pose` (insertion: the estimated target frame); `None` without a sensor.
    pub wrench: Option<[f64; 6]>,
}

/// Per-episode facts the summary reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeTargets {
    /// The target estimate the episode's frame uses (position; 2 or 3 entries used).
    pub estimate: [f64; 3],
    /// The true target, in simulation.
    pub truth: Option<[f64; 3]>,
    pub dims: usize,
}

/// What the control loop talks to.
pub trait Task: Send {
    fn obs_dim(&self) -> usize;
    fn output_dim(&self) -> usize;
    /// Episode horizon (steps).
    fn horizon(&self) -> usize;
    /// Starts episode `episode` at `start` (the primitive's output at step 1).
    fn begin_episode(&mut self, episode: u64, start: &[f64]) -> Result<EpisodeTargets, AdapterFault>;
    /// The policy's observation of the current state into `obs` (`obs_dim` entries).
    fn observe(&mut self, obs: &mut [f32]) -> Result<(), AdapterFault>;
    /// The policy's action `ζ ∈ [−1, 1]^A` of the step about to be commanded (before
    /// [`Task::command`]); tasks whose reward or observation uses it (insertion: `r_a` and
    /// `ζ̃_{t−1}`) keep it. Default: ignored.
    fn note_action(&mut self, _zeta: &[f32]) {}
    /// Sends the step's target `p_cmd` (the primitive's output, `output_dim` entries).
    fn command(&mut self, p_cmd: &[f64]) -> Result<(), AdapterFault>;
    /// Judges the step commanded last: reads the robot and scores what it did. In fixed-rate mode
    /// the control loop calls this one period after [`Task::command`], so the motion the target
    /// caused is what gets scored.
    fn outcome(&mut self) -> Result<TaskStep, AdapterFault>;
    /// Commands `p_cmd` and judges the result at once (simulators; tests).
    fn apply(&mut self, p_cmd: &[f64]) -> Result<TaskStep, AdapterFault> {
        self.command(p_cmd)?;
        self.outcome()
    }
    /// How far (per output axis, output units) a commanded pose may lie outside the bounding box
    /// of the primitive's null trajectory ([`Workspace::around`]): the scenario's workspace
    /// limits, which no policy output and no weights message can move.
    fn workspace_margin(&self) -> [f64; MAX_ACT];
    /// Refuses a target estimate (m, world / robot-base frame) this scenario cannot act on, naming
    /// why. Default: any finite estimate. A task whose commands are expressed in the estimated
    /// frame (the insertion) holds it to the region its constraints are built for.
    fn check_target_estimate(&self, position: [f64; 3]) -> Result<(), EstimateOutOfRange> {
        match position.iter().position(|v| !v.is_finite()) {
            Some(axis) => {
                Err(EstimateOutOfRange { axis, value: position[axis], low: f64::MIN, high: f64::MAX })
            }
            None => Ok(()),
        }
    }
    /// A new estimate of the target's position (m; `output_dim` entries used), e.g. from the
    /// vision host: the frame of the observation `p − g̃` and the episode's reported estimate from
    /// the next [`Task::begin_episode`] on.
    fn set_target_estimate(&mut self, position: [f64; 3]);
}

/// The 2-D simulation as a task: a new true goal per episode from a seeded sampler.
#[derive(Debug, Clone)]
pub struct Sim2dTask {
    sim: Sim2d,
    goals: GoalSampler,
    /// The target estimate `g̃` (default `μ_g`): frame of the observation.
    estimate: [f64; 2],
    /// The target of the step in progress (set by `command`, executed by `outcome`).
    pending: [f64; 2],
}

impl Sim2dTask {
    /// `seed` fixes the sequence of goals (the same seed gives the same goals).
    pub fn new(geometry: Sim2dGeometry, rules: Sim2dRules, seed: u64) -> Self {
        let goals = GoalSampler::new(geometry.mu_g, geometry.sigma_g, seed);
        let estimate = geometry.mu_g;
        Self { sim: Sim2d::new(geometry, rules), goals, estimate, pending: [f64::NAN; 2] }
    }

    pub fn sim(&self) -> &Sim2d {
        &self.sim
    }
}

impl HardwareAdapter for Sim2d {
    fn capabilities(&self) -> Capabilities {
        Capabilities { output_dim: 2, has_wrench: false }
    }

    fn reset(&mut self, start: &[f64]) -> Result<(), AdapterFault> {
        let goal = self.goal();
        Sim2d::reset(self, [start[0], start[1]], goal);
        Ok(())
    }

    fn read_state(&mut self) -> Result<RobotState, AdapterFault> {
        let p = self.position();
        Ok(RobotState {
            pose: [p[0], p[1], 0.0, 0.0, 0.0, 0.0],
            wrench: [0.0; 6],
            time_s: self.steps() as f64,
        })
    }

    fn command(&mut self, target: &[f64]) -> Result<(), AdapterFault> {
        self.step([target[0], target[1]]);
        Ok(())
    }

    fn fault(&mut self) -> Option<AdapterFault> {
        None
    }
}

impl Task for Sim2dTask {
    fn obs_dim(&self) -> usize {
        2
    }

    fn output_dim(&self) -> usize {
        2
    }

    fn horizon(&self) -> usize {
        self.sim.rules.horizon
    }

    fn begin_episode(&mut self, _episode: u64, start: &[f64]) -> Result<EpisodeTargets, AdapterFault> {
        let goal = self.goals.sample();
        self.sim.reset([start[0], start[1]], goal);
        let g = self.estimate;
        Ok(EpisodeTargets { estimate: [g[0], g[1], 0.0], truth: Some([goal[0], goal[1], 0.0]), dims: 2 })
    }

    fn observe(&mut self, obs: &mut [f32]) -> Result<(), AdapterFault> {
        let p = self.sim.position();
        obs[0] = (p[0] - self.estimate[0]) as f32;
        obs[1] = (p[1] - self.estimate[1]) as f32;
        Ok(())
    }

    fn command(&mut self, p_cmd: &[f64]) -> Result<(), AdapterFault> {
        self.pending = [p_cmd[0], p_cmd[1]];
        Ok(())
    }

    fn outcome(&mut self) -> Result<TaskStep, AdapterFault> {
        // A non-finite pending target (no command since the last outcome) is refused by the wall
        // rule like any non-finite command.
        let s = self.sim.step(std::mem::replace(&mut self.pending, [f64::NAN; 2]));
        Ok(TaskStep {
            terms: RewardTerms {
                action: s.action_cost as f32,
                obstacle: s.obstacle_cost as f32,
                force: 0.0,
                terminal: s.terminal_reward as f32,
            },
            success: s.success,
            terminated: s.terminated,
            truncated: s.truncated,
            in_zone: s.in_zone,
            pose: [s.p[0], s.p[1], 0.0, 0.0, 0.0, 0.0],
            wrench: None,
        })
    }

    fn workspace_margin(&self) -> [f64; MAX_ACT] {
        [SIM2D_WORKSPACE_MARGIN_M; MAX_ACT]
    }

    fn set_target_estimate(&mut self, position: [f64; 3]) {
        self.estimate = [position[0], position[1]];
    }
}
