//! The insertion task over any 6-D hardware adapter (method.md §14.2): the thesis's 19-D
//! observation, its reward, success and collision rules, and the estimated target frame.
//!
//! Frames: the world (robot base) `W`; the true target `T` (the port; known in simulation, taught
//! once on a real robot); the **estimated** target `T̃` (from the vision host, or the R1 schedule
//! of artificial estimates). The primitive lives in `T̃`: it outputs the plug-tip pose
//! `p = [x y z a_z a_y a_x]` in `T̃`, which the task sends to the adapter as `X_WT̃ · X(p)`.
//!
//! Observation `q_t ∈ ℝ¹⁹` (each block scaled to order one; the thesis does not give units):
//!
//! | entries | what | unit |
//! |---|---|---|
//! | 0 | time step `t / horizon` | – |
//! | 1..4 | tip position in `T̃` | cm (10 cm or log-scaled: [`ObservationScaling`]) |
//! | 4..7 | Euler angles `a_z a_y a_x` in `T̃` | 0.1 rad |
//! | 7..10 | measured force (tool frame) | 10 N (or log-scaled) |
//! | 10..13 | measured torque (tool frame) | 0.1 N·m |
//! | 13..19 | previous action `ζ̃_{t−1}` (`ζ̃_0 = 0`) | – |
//!
//! Reward `r_t = r_a + r_f + r_T`: `r_a = −0.01 ζ_tᵀζ_t`, `r_f = −0.01 f_tᵀf_t` (force in N),
//! `r_T = +60` on success (terminal), `−50` on a collision the adapter reports (terminal). Success:
//! the tip within `success_depth` of the true target along its `z` and `success_lateral`
//! laterally.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::pose::{isometry, pose6};
use crate::primitives::{ExternalCovariance, SigmaEError};
use crate::task::{
    AdapterFault, EpisodeTargets, EstimateOutOfRange, HardwareAdapter, RobotState, Task, TaskStep,
};
use kgrl_protocol::RewardTerms;

/// The R1 true target of the thesis (eq. 6.12 with Δx = 0): translation `(0.4428, 0.8496,
/// 0.3800)` m, rotation rows `(0,1,0), (0,0,1), (1,0,0)` — the port's `z` (insertion axis, out of
/// the port) is the world's `y`, its `y` the world's `x`.
pub fn thesis_target() -> Isometry3<f64> {
    let r = Rotation3::from_matrix_unchecked(Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0));
    Isometry3::from_parts(Translation3::new(0.4428, 0.8496, 0.38), UnitQuaternion::from_rotation_matrix(&r))
}

/// The port of `sim-arm`'s MuJoCo scene (the Franka Emika Panda at the world origin): in front
/// of the arm, right below the plug tip at the arm's ready pose (tip at `(0.307, 0, 0.4015)` m),
/// its face 10.45 cm below it, with the thesis's
/// convention of the R1 offsets (the world's `x` is the port's `y`) but facing up: the port's `z`
/// (out of the port) is the world's `z`, its `x` the world's `−y`.
pub fn panda_target() -> Isometry3<f64> {
    let r = Rotation3::from_matrix_unchecked(Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0));
    Isometry3::from_parts(Translation3::new(0.31, 0.0, 0.285), UnitQuaternion::from_rotation_matrix(&r))
}

/// The thesis's R1 covariance `Σ̃_g = diag(1e−3, 1e−4, 1e−4, 1e−6, 1e−6, 1e−6)`, world frame
/// (m², rad²).
pub fn thesis_sigma_world() -> ExternalCovariance<6> {
    ExternalCovariance::from_flag(&[1e-3, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6]).expect("a positive diagonal")
}

/// The R1 offset cycle (eq. 6.12): `Δx = 0, +1, −1, +2, −2` mm along the world's `x` for
/// training episode `k mod 5`.
pub const R1_OFFSETS_MM: [f64; 5] = [0.0, 1.0, -1.0, 2.0, -2.0];

/// A world-frame covariance of `[x y z | rotation vector]` expressed in the target frame `T` with
/// the pose layout `[x y z a_z a_y a_x]` (small angles: `a_z, a_y, a_x ≈ ω_z, ω_y, ω_x`).
/// The congruence keeps `Σ` symmetric positive definite; an error only where it overflows.
pub fn covariance_in_target(
    target: &Isometry3<f64>,
    sigma: &ExternalCovariance<6>,
) -> Result<ExternalCovariance<6>, SigmaEError> {
    let r = target.rotation.to_rotation_matrix().into_inner(); // T → W
    let s = sigma.matrix();
    let mut rot = nalgebra::SMatrix::<f64, 6, 6>::zeros();
    rot.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    rot.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    let local = rot.transpose() * s * rot; // [x y z ω_x ω_y ω_z] in T
                                           // Reorder the rotation block to [a_z a_y a_x].
    let perm = [0, 1, 2, 5, 4, 3];
    let out = nalgebra::SMatrix::<f64, 6, 6>::from_fn(|i, j| local[(perm[i], perm[j])]);
    // Rounding leaves `RᵀΣR` symmetric only to an ulp: average it with its transpose.
    ExternalCovariance::new((out + out.transpose()) * 0.5)
}

/// How the observation scales the tip's position and the measured force (the thesis does not
/// give units; the angles, torques, time and previous action are scaled the same either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ObservationScaling {
    /// Position in cm, force in 10 N (the module table): one scale from the approach (10 cm) to
    /// the seat, so a millimetre near the seat is 0.1.
    #[default]
    Linear,
    /// `sign(v) · ln(1 + |v| / v₀)` per entry with `v₀` = 1 mm and 1 N: a millimetre is 0.69 and
    /// 0.1 mm is 0.095 near the seat, while 10 cm is 4.6 far from it; 0.3 N of wall contact is
    /// 0.26 and the 40 N collision limit 3.7.
    Log,
    /// Position in 10 cm (a millimetre is 0.01), force in 10 N: the pose tells the phase of the
    /// motion, not where within a millimetre the plug is.
    Coarse,
}

impl ObservationScaling {
    /// The names `FromStr` takes (`robot-agent run --observation`).
    pub const NAMES: [&'static str; 3] = ["linear", "coarse", "log"];

    /// A position entry (m) in observation units.
    fn position(self, v: f64) -> f64 {
        match self {
            Self::Linear => v * 100.0,
            Self::Log => v.signum() * (v.abs() / 1e-3).ln_1p(),
            Self::Coarse => v * 10.0,
        }
    }

    /// A force entry (N) in observation units.
    fn force(self, v: f64) -> f64 {
        match self {
            Self::Linear | Self::Coarse => v / 10.0,
            Self::Log => v.signum() * v.abs().ln_1p(),
        }
    }
}

/// Why an insertion task or its settings are refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InsertionTaskError {
    #[error("observation scaling {0:?}: expected one of {names:?}", names = ObservationScaling::NAMES)]
    UnknownScaling(String),
    #[error(
        "the insertion task needs a 6-D adapter with a force-torque sensor (got output_dim {output_dim}, wrench {has_wrench})"
    )]
    Adapter { output_dim: usize, has_wrench: bool },
    #[error("the estimate cycle needs finite offsets, got {0:?}")]
    EstimateCycle(Vec<[f64; 3]>),
}

impl std::str::FromStr for ObservationScaling {
    type Err = InsertionTaskError;

    fn from_str(s: &str) -> Result<Self, InsertionTaskError> {
        match s {
            "linear" => Ok(Self::Linear),
            "coarse" => Ok(Self::Coarse),
            "log" => Ok(Self::Log),
            other => Err(InsertionTaskError::UnknownScaling(other.to_string())),
        }
    }
}

/// The task's constants (thesis values as defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct InsertionRules {
    /// Episode horizon (steps; the demonstrations' length).
    pub horizon: usize,
    pub action_weight: f64,
    pub force_weight: f64,
    pub success_reward: f64,
    pub collision_reward: f64,
    /// Success: `|z|` of the tip in the true target frame at most this (m)…
    pub success_depth: f64,
    /// … and `|x|, |y|` at most this (m).
    pub success_lateral: f64,
    /// The observation's scaling of position and force.
    pub observation: ObservationScaling,
}

impl Default for InsertionRules {
    fn default() -> Self {
        Self {
            horizon: 400,
            action_weight: 0.01,
            force_weight: 0.01,
            success_reward: 60.0,
            collision_reward: -50.0,
            success_depth: 0.5e-3,
            success_lateral: 1e-3,
            observation: ObservationScaling::Linear,
        }
    }
}

/// Where each episode's target estimate comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum EstimateSchedule {
    /// The latest [`Task::set_target_estimate`] (the vision host) plus the bias correction of
    /// [`InsertionTask::set_estimate_correction`]; the truth until one arrives.
    Live,
    /// The truth shifted by `offsets[k mod len]` (world frame, m) in episode `k`: R1's cycle, or
    /// an earlier run's logged estimates (R2's KGRL).
    Cycle(Vec<[f64; 3]>),
}

/// The insertion task over a 6-D adapter (the simulator, or a real arm through `external`).
pub struct InsertionTask<A: HardwareAdapter> {
    adapter: A,
    pub rules: InsertionRules,
    truth: Isometry3<f64>,
    estimate: Isometry3<f64>,
    live: Option<[f64; 3]>,
    correction: Vector3<f64>,
    schedule: EstimateSchedule,
    state: RobotState,
    step: usize,
    action: [f32; 6],
    prev_action: [f32; 6],
}

impl<A: HardwareAdapter> InsertionTask<A> {
    /// `truth`: the true target in the world (for success); the estimate's rotation is the
    /// truth's (the thesis estimates translation only).
    pub fn new(
        adapter: A,
        rules: InsertionRules,
        truth: Isometry3<f64>,
        schedule: EstimateSchedule,
    ) -> Result<Self, InsertionTaskError> {
        let caps = adapter.capabilities();
        if caps.output_dim != 6 || !caps.has_wrench {
            return Err(InsertionTaskError::Adapter {
                output_dim: caps.output_dim,
                has_wrench: caps.has_wrench,
            });
        }
        if let EstimateSchedule::Cycle(c) = &schedule {
            if c.is_empty() || !c.iter().flatten().all(|v| v.is_finite()) {
                return Err(InsertionTaskError::EstimateCycle(c.clone()));
            }
        }
        Ok(Self {
            adapter,
            rules,
            truth,
            estimate: truth,
            live: None,
            correction: Vector3::zeros(),
            schedule,
            state: RobotState::default(),
            step: 0,
            action: [0.0; 6],
            prev_action: [0.0; 6],
        })
    }

    pub fn adapter(&self) -> &A {
        &self.adapter
    }

    /// The thesis's R2 bias correction (world frame, m): added to every live estimate. It is
    /// `truth − mean` of the estimates collected before training, so that their mean is aligned
    /// to the true target.
    pub fn set_estimate_correction(&mut self, correction: [f64; 3]) {
        self.correction = Vector3::from(correction);
    }

    /// The estimated target frame of the current episode.
    pub fn estimate(&self) -> &Isometry3<f64> {
        &self.estimate
    }

    /// The tip's pose in the true target frame (from the last measured state).
    pub fn pose_in_truth(&self) -> [f64; 6] {
        pose6(&(self.truth.inverse() * isometry(&self.state.pose)))
    }

    fn pose_in_estimate(&self) -> [f64; 6] {
        pose6(&(self.estimate.inverse() * isometry(&self.state.pose)))
    }

    /// The sensor's wrench (tool frame) rotated into the estimated target frame, the frame of
    /// [`Self::pose_in_estimate`]; still about the tip.
    fn wrench_in_estimate(&self) -> [f64; 6] {
        let r = (self.estimate.inverse() * isometry(&self.state.pose)).rotation;
        let w = &self.state.wrench;
        let (f, t) = (r * Vector3::new(w[0], w[1], w[2]), r * Vector3::new(w[3], w[4], w[5]));
        [f.x, f.y, f.z, t.x, t.y, t.z]
    }
}

impl<A: HardwareAdapter> Task for InsertionTask<A> {
    fn obs_dim(&self) -> usize {
        19
    }

    fn output_dim(&self) -> usize {
        6
    }

    fn horizon(&self) -> usize {
        self.rules.horizon
    }

    fn begin_episode(&mut self, episode: u64, start: &[f64]) -> Result<EpisodeTargets, AdapterFault> {
        let t = self.truth.translation.vector;
        let offset = match &self.schedule {
            EstimateSchedule::Cycle(c) => Vector3::from(c[(episode % c.len() as u64) as usize]),
            EstimateSchedule::Live => {
                self.live.map(|p| Vector3::from(p) + self.correction - t).unwrap_or_else(Vector3::zeros)
            }
        };
        self.estimate = Isometry3::from_parts(Translation3::from(t + offset), self.truth.rotation);
        let world = pose6(&(self.estimate * isometry(start)));
        self.adapter.reset(&world)?;
        let _ = self.adapter.fault(); // a fault before the episode is not this episode's
        self.state = self.adapter.read_state()?;
        self.step = 0;
        self.action = [0.0; 6];
        self.prev_action = [0.0; 6];
        let e = self.estimate.translation.vector;
        Ok(EpisodeTargets { estimate: [e.x, e.y, e.z], truth: Some([t.x, t.y, t.z]), dims: 3 })
    }

    fn observe(&mut self, obs: &mut [f32]) -> Result<(), AdapterFault> {
        let p = self.pose_in_estimate();
        let w = &self.state.wrench;
        obs[0] = (self.step as f64 / self.rules.horizon as f64) as f32;
        let scale = self.rules.observation;
        for i in 0..3 {
            obs[1 + i] = scale.position(p[i]) as f32;
            obs[4 + i] = (p[3 + i] * 10.0) as f32;
            obs[7 + i] = scale.force(w[i]) as f32;
            obs[10 + i] = (w[3 + i] * 10.0) as f32;
        }
        obs[13..19].copy_from_slice(&self.prev_action);
        Ok(())
    }

    fn note_action(&mut self, zeta: &[f32]) {
        self.action.copy_from_slice(&zeta[..6]);
    }

    fn command(&mut self, p_cmd: &[f64]) -> Result<(), AdapterFault> {
        let world = pose6(&(self.estimate * isometry(p_cmd)));
        self.adapter.command(&world)
    }

    fn outcome(&mut self) -> Result<TaskStep, AdapterFault> {
        self.step += 1;
        self.state = self.adapter.read_state()?;
        let collision = match self.adapter.fault() {
            None => false,
            Some(AdapterFault::Collision { .. }) => true,
            Some(other) => return Err(other),
        };
        let t = self.pose_in_truth();
        let success = !collision
            && t[2].abs() <= self.rules.success_depth
            && t[0].abs() <= self.rules.success_lateral
            && t[1].abs() <= self.rules.success_lateral;
        let zz: f64 = self.action.iter().map(|z| (*z as f64).powi(2)).sum();
        let ff: f64 = self.state.wrench[..3].iter().map(|f| f * f).sum();
        let terminal = if success {
            self.rules.success_reward
        } else if collision {
            self.rules.collision_reward
        } else {
            0.0
        };
        self.prev_action = self.action;
        let terminated = success || collision;
        Ok(TaskStep {
            terms: RewardTerms {
                action: (-self.rules.action_weight * zz) as f32,
                obstacle: 0.0,
                force: (-self.rules.force_weight * ff) as f32,
                terminal: terminal as f32,
            },
            success,
            terminated,
            truncated: !terminated && self.step >= self.rules.horizon,
            in_zone: false,
            pose: self.pose_in_estimate(),
            wrench: Some(self.wrench_in_estimate()),
        })
    }

    /// Positions 5 cm and angles 0.5 rad around the null trajectory, in the estimated target
    /// frame: the approach and the seat with room for every ζ in the unit box, nothing further.
    fn workspace_margin(&self) -> [f64; crate::task::MAX_ACT] {
        let mut m = [f64::INFINITY; crate::task::MAX_ACT];
        m[..6].copy_from_slice(&[0.05, 0.05, 0.05, 0.5, 0.5, 0.5]);
        m
    }

    /// A live estimate (after the bias correction) must lie within the ±20 mm constraint tube
    /// around the nominal target, as the offline `--offsets-mm` / `--estimates-from` ones do: the
    /// commands are expressed in the estimated frame.
    fn check_target_estimate(&self, position: [f64; 3]) -> Result<(), EstimateOutOfRange> {
        let t = self.truth.translation.vector;
        for axis in 0..3 {
            let (value, nominal) = (position[axis] + self.correction[axis], t[axis]);
            let (low, high) = (nominal - ESTIMATE_TUBE_M, nominal + ESTIMATE_TUBE_M);
            if !(value >= low && value <= high) {
                return Err(EstimateOutOfRange { axis, value, low, high });
            }
        }
        Ok(())
    }

    fn set_target_estimate(&mut self, position: [f64; 3]) {
        self.live = Some(position);
    }
}

/// How far (per world axis, m) a target estimate may lie from the nominal target: the
/// constraint tube the insertion's primitive is built for.
pub const ESTIMATE_TUBE_M: f64 = 0.02;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::insertion::sim::{InsertionParams, InsertionSim};

    /// The arm's port takes the world x to its y as the simulator's does, so the thesis's Σ̃_g
    /// (large along the world x) is the same matrix in both target frames.
    #[test]
    fn the_thesis_sigma_is_the_same_in_the_arms_and_the_simulators_target_frame() {
        let world = thesis_sigma_world();
        let sim = *covariance_in_target(&thesis_target(), &world).unwrap().matrix();
        let arm = *covariance_in_target(&panda_target(), &world).unwrap().matrix();
        assert!((sim - arm).abs().max() < 1e-18, "{sim} vs {arm}");
        assert!((arm[(1, 1)] - 1e-3).abs() < 1e-15, "the port's y takes the world x's variance: {arm}");
    }

    #[test]
    fn the_thesis_target_maps_port_axes_onto_world_axes() {
        let t = thesis_target();
        let r = t.rotation;
        assert!((r * Vector3::z() - Vector3::y()).norm() < 1e-12, "insertion axis = world y");
        assert!((r * Vector3::y() - Vector3::x()).norm() < 1e-12, "port y = world x (the R1 offset)");
        assert!((r * Vector3::x() - Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn the_world_covariance_rotates_into_the_target_frame() {
        let s = covariance_in_target(&thesis_target(), &thesis_sigma_world()).unwrap().row_major();
        let diag: Vec<f64> = (0..6).map(|i| s[i * 6 + i]).collect();
        // World x (1e-3) is the port's y.
        assert_eq!(diag, vec![1e-4, 1e-3, 1e-4, 1e-6, 1e-6, 1e-6]);
        for i in 0..6 {
            for j in 0..6 {
                assert_eq!(s[i * 6 + j], s[j * 6 + i], "symmetric");
            }
        }
    }

    fn task(cycle: Vec<[f64; 3]>) -> InsertionTask<InsertionSim> {
        let params = InsertionParams { port: thesis_target(), ..Default::default() };
        let sim = InsertionSim::new(params, 0).unwrap();
        InsertionTask::new(sim, InsertionRules::default(), thesis_target(), EstimateSchedule::Cycle(cycle))
            .unwrap()
    }

    #[test]
    fn the_observation_is_the_pose_in_the_estimated_frame_plus_wrench_and_last_action() {
        let mut t = task(vec![[0.002, 0.0, 0.0]]);
        let start = [0.0, 0.0, 0.05, 0.0, 0.0, 0.0];
        let targets = t.begin_episode(0, &start).unwrap();
        assert!((targets.estimate[0] - 0.4448).abs() < 1e-12 && targets.truth.unwrap()[0] == 0.4428);
        let mut obs = [0f32; 19];
        t.observe(&mut obs).unwrap();
        assert_eq!(obs[0], 0.0);
        assert!((obs[3] - 5.0).abs() < 1e-5, "z = 5 cm in the estimated frame: {obs:?}");
        assert!(obs[1].abs() < 1e-5 && obs[2].abs() < 1e-5);
        // In the true frame the plug is 2 mm off along the port's y (world x).
        let truth = t.pose_in_truth();
        assert!((truth[1] - 0.002).abs() < 1e-12, "{truth:?}");
        t.note_action(&[0.5, 0.0, 0.0, 0.0, 0.0, -0.5]);
        t.command(&start).unwrap();
        let s = t.outcome().unwrap();
        assert!((s.terms.action + 0.005).abs() < 1e-7, "r_a = −0.01·0.5 = {}", s.terms.action);
        t.observe(&mut obs).unwrap();
        assert!((obs[0] - 1.0 / 400.0).abs() < 1e-7);
        assert_eq!(&obs[13..19], &[0.5, 0.0, 0.0, 0.0, 0.0, -0.5]);
    }

    #[test]
    fn the_observation_scalings_resolve_the_seat_finely_log_or_coarsely_and_keep_the_rest() {
        let log = ObservationScaling::Log;
        assert!((log.position(1e-3) - 2f64.ln()).abs() < 1e-12);
        assert!((log.position(-1e-3) + 2f64.ln()).abs() < 1e-12, "odd in the position");
        assert_eq!(log.position(0.0), 0.0);
        assert!((log.position(0.1) - 101f64.ln()).abs() < 1e-12, "10 cm away: {}", log.position(0.1));
        assert!((log.force(-40.0) + 41f64.ln()).abs() < 1e-12);
        // Monotone; near the seat steeper than the linear scaling (cm).
        let mut last = f64::NEG_INFINITY;
        for k in -200..=200 {
            let v = k as f64 * 0.5e-3;
            assert!(log.position(v) > last);
            last = log.position(v);
        }
        let (lin, coarse) = (ObservationScaling::Linear, ObservationScaling::Coarse);
        assert_eq!((lin.position(0.05), lin.force(20.0)), (5.0, 2.0));
        assert_eq!((coarse.position(0.05), coarse.force(20.0)), (0.5, 2.0), "a tenth of linear, same force");
        assert!(log.position(1e-4) > 9.0 * lin.position(1e-4));

        // Through the task: the 5 cm of the test above are ln(51), the angles unchanged.
        let mut t = task(vec![[0.002, 0.0, 0.0]]);
        t.rules.observation = log;
        let start = [0.0, 0.0, 0.05, 0.0, 0.0, 0.1];
        t.begin_episode(0, &start).unwrap();
        let mut obs = [0f32; 19];
        t.observe(&mut obs).unwrap();
        assert!((obs[3] as f64 - 51f64.ln()).abs() < 1e-4, "{obs:?}");
        assert!((obs[6] - 1.0).abs() < 1e-4, "a_x = 0.1 rad stays 1.0: {obs:?}");

        for name in ObservationScaling::NAMES {
            assert!(name.parse::<ObservationScaling>().is_ok());
        }
        let err = "cm".parse::<ObservationScaling>().unwrap_err().to_string();
        assert!(err.contains("\"cm\"") && err.contains("coarse"), "{err}");
    }

    #[test]
    fn a_seated_plug_succeeds_and_a_collision_ends_the_episode_with_minus_50() {
        let mut t = task(vec![[0.0; 3]]);
        t.begin_episode(0, &[0.0, 0.0, 0.02, 0.0, 0.0, 0.0]).unwrap();
        let mut last = TaskStep::default();
        for k in 1..=80 {
            let z = (0.02 - 0.0005 * k as f64).max(0.0);
            t.command(&[0.0, 0.0, z, 0.0, 0.0, 0.0]).unwrap();
            last = t.outcome().unwrap();
            if last.terminated {
                break;
            }
        }
        assert!(last.success && last.terminated && last.terms.terminal == 60.0, "{last:?}");

        let mut t = task(vec![[0.003, 0.0, 0.0]]); // 3 mm off: lands on the rim
        t.begin_episode(0, &[0.0, 0.0, 0.014, 0.0, 0.0, 0.0]).unwrap();
        let mut last = TaskStep::default();
        for _ in 0..40 {
            t.command(&[0.0, 0.0, -0.06, 0.0, 0.0, 0.0]).unwrap(); // shove 6 cm through the rim
            last = t.outcome().unwrap();
            if last.terminated {
                break;
            }
        }
        assert!(!last.success && last.terminated && last.terms.terminal == -50.0, "{last:?}");
    }

    #[test]
    fn the_reported_wrench_is_the_sensors_in_the_estimated_frame() {
        // 3 mm off along the port's y: pressed onto the rim, the port pushes back along +z.
        let mut t = task(vec![[0.003, 0.0, 0.0]]);
        t.begin_episode(0, &[0.0, 0.0, 0.014, 0.0, 0.0, 0.0]).unwrap();
        let mut pressed = None;
        for k in 0..30 {
            let z = 0.014 - 0.0002 * k as f64; // down to 8 mm: 4 mm into the rim
            t.command(&[0.0, 0.0, z, 0.0, 0.0, 0.0]).unwrap();
            let s = t.outcome().unwrap();
            let w = s.wrench.expect("the insertion measures a wrench");
            // A rotation: the same force and torque magnitudes as the sensor's reading.
            let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
            assert!((norm(&w[..3]) - norm(&t.state.wrench[..3])).abs() < 1e-9);
            assert!((norm(&w[3..]) - norm(&t.state.wrench[3..])).abs() < 1e-9);
            if norm(&w[..3]) > 2.0 {
                pressed = Some(w);
            }
            assert!(!s.terminated, "step {k}: {s:?}");
        }
        let w = pressed.expect("the plug never pressed on the rim");
        assert!(w[2] > 2.0 && w[2] > 3.0 * w[0].hypot(w[1]), "a mainly axial push out of the port: {w:?}");
    }

    #[test]
    fn live_estimates_are_bias_corrected_and_reported_as_used() {
        let params = InsertionParams { port: thesis_target(), ..Default::default() };
        let sim = InsertionSim::new(params, 0).unwrap();
        let mut t =
            InsertionTask::new(sim, InsertionRules::default(), thesis_target(), EstimateSchedule::Live)
                .unwrap();
        let start = [0.0, 0.0, 0.05, 0.0, 0.0, 0.0];
        // No estimate yet: the truth.
        let e = t.begin_episode(0, &start).unwrap().estimate;
        assert_eq!(e, [0.4428, 0.8496, 0.38]);
        // An estimate biased by (+3, −2, +1) mm and the correction that aligns it.
        t.set_target_estimate([0.4458, 0.8476, 0.381]);
        t.set_estimate_correction([-0.003, 0.002, -0.001]);
        let e = t.begin_episode(1, &start).unwrap().estimate;
        for (got, want) in e.iter().zip([0.4428, 0.8496, 0.38]) {
            assert!((got - want).abs() < 1e-12, "{e:?}");
        }
        // The next frame's scatter stays in the estimate the episode uses.
        t.set_target_estimate([0.4463, 0.8476, 0.381]);
        let e = t.begin_episode(2, &start).unwrap().estimate;
        assert!((e[0] - 0.4433).abs() < 1e-12, "{e:?}");
        assert!((t.estimate().translation.x - 0.4433).abs() < 1e-12);
    }

    #[test]
    fn a_planar_adapter_is_refused_with_a_reason() {
        let sim2d = crate::sim2d::Sim2d::new(Default::default(), Default::default());
        let err =
            InsertionTask::new(sim2d, InsertionRules::default(), thesis_target(), EstimateSchedule::Live)
                .err()
                .unwrap()
                .to_string();
        assert!(err.contains("6-D adapter"), "{err}");
    }
}
