//! [`ArmController`]: the arm's controller as the agent sees it over the `external` interface:
//! targets in, state reports out, with the limits a real arm's controller enforces.
//!
//! Per tick (1 ms): read the arm, check the limits, apply the impedance law toward the newest
//! accepted target (or the hold pose), integrate.
//!
//! * **Targets** ([`ArmController::offer`]): 6-D tip poses `[x y z a_z a_y a_x]` in the world (m,
//!   rad). A target with a lower `seq` than the last applied one is ignored. One of another
//!   dimension, outside the workspace box, or farther than `max_target_jump_m` / `_rad` from the
//!   tip is refused and raises a **fault** (a protective stop: the arm holds where it is and
//!   ignores targets until the process restarts; the agent stops and waits for the operator).
//! * **F/T**: the load-compensated contact wrench at the plug tip through a first-order low-pass
//!   (`ft_cutoff_hz`, 30 Hz), as a sensor driver filters it; the reflex and the reports use it.
//! * **Collision reflex**: a contact force at the F/T above `collision_force_n` makes the arm stop
//!   (its target becomes the tip's pose at that tick) and counts a reflex. Until a target
//!   acknowledges it (`TargetPose::reflexes_seen` ≥ the count) targets are ignored; the agent
//!   ends its episode as a collision and acknowledges it in the targets of its reset.
//! * **Joint limits**: a joint within `joint_margin_rad` of its range is a fault.
//! * **Torque limits**: the actuators' own (±87 / ±12 N·m), applied by the law.

use kgrl_protocol::{RobotStateReport, TargetPose};
use kgrl_robot_agent::insertion::pose::{isometry, nearest_branch, pose6, rotation_error};
use nalgebra::Isometry3;

use crate::arm::{ArmState, PandaArm};
use crate::impedance::CartesianImpedance;

/// The limits the controller enforces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyLimits {
    /// A contact force above this (N, at the F/T, after its low-pass) trips the collision reflex.
    pub collision_force_n: f64,
    /// Cutoff (Hz) of the first-order low-pass on the F/T reading (a sensor driver's filter): what
    /// the reflex judges and what the reports carry.
    pub ft_cutoff_hz: f64,
    /// A joint this close to its range (rad) is a fault.
    pub joint_margin_rad: f64,
    /// Targets must lie in this box (world, m).
    pub workspace_low: [f64; 3],
    pub workspace_high: [f64; 3],
    /// A target farther than this from the tip is refused (m, rad).
    pub max_target_jump_m: f64,
    pub max_target_jump_rad: f64,
}

impl Default for SafetyLimits {
    fn default() -> Self {
        Self {
            collision_force_n: 40.0,
            ft_cutoff_hz: 30.0,
            joint_margin_rad: 0.005,
            workspace_low: [0.2, -0.4, 0.0],
            workspace_high: [0.8, 0.4, 0.7],
            max_target_jump_m: 0.05,
            max_target_jump_rad: 0.5,
        }
    }
}

/// Why limits are refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitsError {
    #[error("{name} must be a positive number, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    #[error("the workspace box {low:?} .. {high:?} is empty or not finite")]
    Workspace { low: [f64; 3], high: [f64; 3] },
}

impl SafetyLimits {
    pub fn validate(&self) -> Result<(), LimitsError> {
        for (name, value) in [
            ("collision_force_n", self.collision_force_n),
            ("ft_cutoff_hz", self.ft_cutoff_hz),
            ("joint_margin_rad", self.joint_margin_rad),
            ("max_target_jump_m", self.max_target_jump_m),
            ("max_target_jump_rad", self.max_target_jump_rad),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(LimitsError::NotPositive { name, value });
            }
        }
        let (low, high) = (self.workspace_low, self.workspace_high);
        if !(0..3).all(|i| low[i].is_finite() && high[i].is_finite() && low[i] < high[i]) {
            return Err(LimitsError::Workspace { low, high });
        }
        Ok(())
    }
}

/// The controller (see the module docs).
pub struct ArmController {
    pub arm: PandaArm,
    pub law: CartesianImpedance,
    pub limits: SafetyLimits,
    target: Isometry3<f64>,
    last_target_seq: u64,
    reflexes: u64,
    /// The highest reflex count a target has acknowledged.
    reflexes_acknowledged: u64,
    reflex_force_n: f64,
    fault: Option<String>,
    wrench: [f64; 6],
    last: ArmState,
    pose: [f64; 6],
    pose_rate: [f64; 6],
}

impl ArmController {
    /// Holds the tip where `arm` has it.
    pub fn new(
        mut arm: PandaArm,
        law: CartesianImpedance,
        limits: SafetyLimits,
    ) -> Result<Self, LimitsError> {
        limits.validate()?;
        let last = arm.state();
        let pose = pose6(&last.tip);
        Ok(Self {
            arm,
            law,
            limits,
            target: last.tip,
            last_target_seq: 0,
            reflexes: 0,
            reflexes_acknowledged: 0,
            reflex_force_n: 0.0,
            fault: None,
            wrench: [0.0; 6],
            last,
            pose,
            pose_rate: [0.0; 6],
        })
    }

    /// The state at the last tick.
    pub fn state(&self) -> &ArmState {
        &self.last
    }

    pub fn target(&self) -> &Isometry3<f64> {
        &self.target
    }

    pub fn fault(&self) -> Option<&str> {
        self.fault.as_deref()
    }

    pub fn reflexes(&self) -> u64 {
        self.reflexes
    }

    /// Holding after a reflex that no target has acknowledged yet.
    pub fn holding(&self) -> bool {
        self.reflexes > 0 && self.reflexes_acknowledged < self.reflexes
    }

    fn raise(&mut self, why: String) {
        if self.fault.is_none() {
            tracing::error!("protective stop: {why}");
            self.fault = Some(why);
            self.target = self.last.tip;
        }
    }

    /// Offers a target: applied, ignored (older, during a fault, unacknowledged reflex) or
    /// refused with a fault (see the module docs).
    pub fn offer(&mut self, t: &TargetPose) {
        if t.seq <= self.last_target_seq || self.fault.is_some() {
            return;
        }
        self.reflexes_acknowledged = self.reflexes_acknowledged.max(t.reflexes_seen.min(self.reflexes));
        if self.holding() {
            return;
        }
        if t.pose.len() != 6 {
            return self.raise(format!(
                "target {} has {} entries; this arm takes 6-D poses",
                t.seq,
                t.pose.len()
            ));
        }
        let goal = isometry(&t.pose);
        let p = goal.translation.vector;
        let (lo, hi) = (self.limits.workspace_low, self.limits.workspace_high);
        if let Some(i) = (0..3).find(|&i| !(p[i] >= lo[i] && p[i] <= hi[i])) {
            return self.raise(format!(
                "target {} axis {i} = {:.4} m is outside the workspace [{}, {}]",
                t.seq, p[i], lo[i], hi[i]
            ));
        }
        let jump = (p - self.last.tip.translation.vector).norm();
        let turn = rotation_error(&goal.rotation, &self.last.tip.rotation).norm();
        if jump > self.limits.max_target_jump_m || turn > self.limits.max_target_jump_rad {
            return self.raise(format!(
                "target {} is {:.4} m / {:.3} rad from the tip (limits {} m / {} rad)",
                t.seq, jump, turn, self.limits.max_target_jump_m, self.limits.max_target_jump_rad
            ));
        }
        self.target = goal;
        self.last_target_seq = t.seq;
    }

    /// One control tick of the model's timestep; returns the (filtered) contact wrench at the
    /// tip, tip frame (N, N·m).
    pub fn tick(&mut self) -> [f64; 6] {
        let state = self.arm.begin_tick();
        let dt = self.arm.timestep();
        // First-order low-pass: w ← w + α (raw − w), α = dt / (τ + dt), τ = 1 / (2π f_c).
        let raw = self.arm.contact_wrench();
        let alpha = dt / (1.0 / (std::f64::consts::TAU * self.limits.ft_cutoff_hz) + dt);
        let mut wrench = self.wrench;
        for (w, r) in wrench.iter_mut().zip(raw) {
            *w += alpha * (r - *w);
        }
        let force = (wrench[0].powi(2) + wrench[1].powi(2) + wrench[2].powi(2)).sqrt();
        if force > self.limits.collision_force_n && !self.holding() && self.fault.is_none() {
            self.reflexes += 1;
            self.reflex_force_n = force;
            self.target = state.tip;
            tracing::warn!(force_n = force, reflexes = self.reflexes, "collision reflex: stopped, holding");
        }
        if self.fault.is_none() {
            let margin = self.limits.joint_margin_rad;
            if let Some(i) = (0..7).find(|&i| {
                let [lo, hi] = self.arm.joint_range[i];
                state.q[i] < lo + margin || state.q[i] > hi - margin
            }) {
                let [lo, hi] = self.arm.joint_range[i];
                self.last = state;
                self.raise(format!("joint {} at {:.4} rad is at its limit [{lo}, {hi}]", i + 1, state.q[i]));
            }
        }
        let tau = self.law.torques(&state, &self.target, &self.arm.torque_limit);
        self.arm.finish_tick(&tau);
        // Pose rates in the pose layout (angles unwrapped against the previous tick's).
        let mut pose = pose6(&state.tip);
        for (angle, previous) in pose.iter_mut().zip(&self.pose).skip(3) {
            *angle = nearest_branch(*angle, *previous);
        }
        for ((rate, now), previous) in self.pose_rate.iter_mut().zip(&pose).zip(&self.pose) {
            *rate = (now - previous) / dt;
        }
        self.pose = pose;
        self.last = state;
        self.wrench = wrench;
        wrench
    }

    /// The state report of the last tick.
    pub fn report(&self, robot_id: &str) -> RobotStateReport {
        RobotStateReport {
            robot_id: robot_id.to_owned(),
            pose: pose6(&self.last.tip).to_vec(),
            velocity: self.pose_rate.to_vec(),
            wrench: Some(self.wrench),
            controller_time_s: self.last.time_s,
            last_target_seq: self.last_target_seq,
            fault: self.fault.clone(),
            reflexes: self.reflexes,
            reflex_force_n: self.reflex_force_n,
        }
    }
}
