//! The 2-D scene's rules judged on what a hardware adapter *measures*: the task an agent runs
//! when the robot is a separate controller (the `external` adapter and its reference point-mass
//! controller) rather than the built-in simulation.
//!
//! Per step, with `p` the pose the adapter reports one control period after the target was sent:
//!
//! ```text
//! r_n      = r_a(δp) + r_o(p) + (r_T if dist(g, segment[p_{n-1}, p_n]) < radius)   (Sim2dRules::score)
//! terminal = success;   truncated = (n == horizon) and not terminal
//! o_{n+1}  = p_n − g̃                                                                (g̃: target estimate)
//! ```
//!
//! Walls are the robot's business here (a real robot meets them physically), so the wall-reset
//! and 20-step blocking rules of [`super::Sim2d`] do not apply; the obstacle costs, the restricted
//! zone count, the goal test and the horizon do. The true goal `g` is drawn per episode from the
//! seeded [`GoalSampler`] exactly as in the simulation (a virtual target: the reference controller
//! is a simulation too); a controller or adapter fault ends the episode with an error.

use kgrl_protocol::RewardTerms;

use crate::task::{AdapterFault, EpisodeTargets, HardwareAdapter, Task, TaskStep};

use super::{GoalSampler, MoveScore, Sim2dGeometry, Sim2dRules};

/// The 2-D scene over any adapter with `output_dim == 2`.
pub struct Sim2dSceneTask<A: HardwareAdapter> {
    adapter: A,
    geometry: Sim2dGeometry,
    rules: Sim2dRules,
    goals: GoalSampler,
    goal: [f64; 2],
    estimate: [f64; 2],
    /// The last measured position (m).
    p: [f64; 2],
    n: usize,
}

impl<A: HardwareAdapter> Sim2dSceneTask<A> {
    /// `seed` fixes the sequence of true goals. Fails unless the adapter commands a 2-D pose.
    pub fn new(
        adapter: A,
        geometry: Sim2dGeometry,
        rules: Sim2dRules,
        seed: u64,
    ) -> Result<Self, AdapterFault> {
        let dims = adapter.capabilities().output_dim;
        if dims != 2 {
            return Err(AdapterFault::Other(format!(
                "the 2-D scene needs an adapter with output dimension 2, this one has {dims}"
            )));
        }
        let goals = GoalSampler::new(geometry.mu_g, geometry.sigma_g, seed);
        let estimate = geometry.mu_g;
        Ok(Self { adapter, geometry, rules, goals, goal: estimate, estimate, p: [0.0; 2], n: 0 })
    }

    pub fn adapter(&mut self) -> &mut A {
        &mut self.adapter
    }

    fn measure(&mut self) -> Result<[f64; 2], AdapterFault> {
        if let Some(f) = self.adapter.fault() {
            return Err(f);
        }
        let s = self.adapter.read_state()?;
        Ok([s.pose[0], s.pose[1]])
    }
}

impl<A: HardwareAdapter> Task for Sim2dSceneTask<A> {
    fn obs_dim(&self) -> usize {
        2
    }

    fn output_dim(&self) -> usize {
        2
    }

    fn horizon(&self) -> usize {
        self.rules.horizon
    }

    fn begin_episode(&mut self, _episode: u64, start: &[f64]) -> Result<EpisodeTargets, AdapterFault> {
        self.goal = self.goals.sample();
        self.adapter.reset(start)?;
        self.p = self.measure()?;
        self.n = 0;
        let (g, e) = (self.goal, self.estimate);
        Ok(EpisodeTargets { estimate: [e[0], e[1], 0.0], truth: Some([g[0], g[1], 0.0]), dims: 2 })
    }

    fn observe(&mut self, obs: &mut [f32]) -> Result<(), AdapterFault> {
        obs[0] = (self.p[0] - self.estimate[0]) as f32;
        obs[1] = (self.p[1] - self.estimate[1]) as f32;
        Ok(())
    }

    fn command(&mut self, p_cmd: &[f64]) -> Result<(), AdapterFault> {
        self.adapter.command(p_cmd)
    }

    fn outcome(&mut self) -> Result<TaskStep, AdapterFault> {
        let prev = self.p;
        self.p = self.measure()?;
        self.n += 1;
        let MoveScore { action_cost, obstacle_cost, terminal_reward, success } =
            self.rules.score(&self.geometry, prev, self.p, self.goal);
        Ok(TaskStep {
            terms: RewardTerms {
                action: action_cost as f32,
                obstacle: obstacle_cost as f32,
                force: 0.0,
                terminal: terminal_reward as f32,
            },
            success,
            terminated: success,
            truncated: !success && self.n >= self.rules.horizon,
            in_zone: self.geometry.zone.contains(self.n, self.p, 1e-6),
            pose: [self.p[0], self.p[1], 0.0, 0.0, 0.0, 0.0],
            wrench: None,
        })
    }

    fn workspace_margin(&self) -> [f64; crate::task::MAX_ACT] {
        [crate::task::SIM2D_WORKSPACE_MARGIN_M; crate::task::MAX_ACT]
    }

    fn set_target_estimate(&mut self, position: [f64; 3]) {
        self.estimate = [position[0], position[1]];
    }
}
