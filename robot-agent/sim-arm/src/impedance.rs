//! [`CartesianImpedance`]: the torque law that makes the plug tip behave like a spring–damper
//! toward the commanded pose.
//!
//! With the tip pose `(p, R)`, target `(p_d, R_d)`, tip twist `[v; ω] = J q̇` (world) and the
//! stiffness `K` given per axis of the **target** frame (`K_w = R_d K R_dᵀ`):
//!
//! ```text
//! e_p = p_d − p                       e_r = log(R_d Rᵀ)          (rotation vector, world)
//! F   = K_w,t e_p − D_w,t v            M   = K_w,r e_r − D_w,r ω  (D = 2ζ √(K m): per axis)
//! τ   = Jᵀ [F; M] + c(q, q̇) + (I − Jᵀ J⁺ᵀ) (k_n (q_rest − q) − d_n q̇)
//! ```
//!
//! `c(q, q̇)` are MuJoCo's gravity, Coriolis and centrifugal torques (the model is exact here; on a
//! real arm they come from its dynamics model). `J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹` is the damped
//! pseudo-inverse, so the posture term (`q_rest`, the start configuration) only acts in the
//! null space of the tip's motion and keeps the 7th degree of freedom away from the joint limits.
//! The result is clamped to the actuators' limits (±87 N·m joints 1–4, ±12 N·m joints 5–7); how
//! often that happens is counted.

use nalgebra::{Isometry3, Matrix3, SMatrix, Vector3, Vector6};

use kgrl_robot_agent::insertion::pose::rotation_error;

use crate::arm::ArmState;

/// Gains of the law (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpedanceGains {
    /// Translational stiffness along the target frame's `x y z` (N/m).
    pub translational: [f64; 3],
    /// Rotational stiffness about the target frame's `x y z` (N·m/rad).
    pub rotational: [f64; 3],
    /// Damping ratio ζ of every axis.
    pub damping_ratio: f64,
    /// The apparent mass (kg) and rotational inertia (kg·m²) the damping is computed for.
    pub apparent_mass: f64,
    pub apparent_inertia: f64,
    /// Null-space posture stiffness (N·m/rad) and damping (N·m·s/rad).
    pub nullspace_stiffness: f64,
    pub nullspace_damping: f64,
    /// λ of the damped pseudo-inverse.
    pub pinv_damping: f64,
}

impl Default for ImpedanceGains {
    fn default() -> Self {
        // The insertion simulator's impedance (lateral 1500 N/m, 1000 N/m along the insertion
        // axis, 50 N·m/rad), damped for an apparent mass of 10 kg at the tip: the Panda's links
        // plus its motors' armature (0.1 kg·m² per joint in the model) reflected there. With
        // 2 kg, a 2 cm step overshot by 2 mm; with 5 kg by 1.3 mm
        // (`robot-agent/sim-arm/tests/arm.rs`).
        Self {
            translational: [1500.0, 1500.0, 1000.0],
            rotational: [50.0, 50.0, 50.0],
            damping_ratio: 1.0,
            apparent_mass: 10.0,
            apparent_inertia: 0.02,
            nullspace_stiffness: 10.0,
            nullspace_damping: 2.0,
            pinv_damping: 0.01,
        }
    }
}

/// Why gains are refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GainsError {
    #[error("{name} must be a non-negative number per axis, got {values:?}")]
    PerAxis { name: &'static str, values: [f64; 3] },
    #[error("{name} must be a non-negative number, got {value}")]
    Negative { name: &'static str, value: f64 },
    #[error("{name} must be a positive number, got {value}")]
    NotPositive { name: &'static str, value: f64 },
}

impl ImpedanceGains {
    /// Checks the gains; the error names the bad one. Zero stiffness is allowed (pure gravity
    /// compensation with damping).
    pub fn validate(&self) -> Result<(), GainsError> {
        for (name, values) in
            [("translational stiffness", self.translational), ("rotational stiffness", self.rotational)]
        {
            if !values.iter().all(|v| v.is_finite() && *v >= 0.0) {
                return Err(GainsError::PerAxis { name, values });
            }
        }
        for (name, value) in [
            ("damping_ratio", self.damping_ratio),
            ("nullspace_stiffness", self.nullspace_stiffness),
            ("nullspace_damping", self.nullspace_damping),
            ("pinv_damping", self.pinv_damping),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(GainsError::Negative { name, value });
            }
        }
        for (name, value) in
            [("apparent_mass", self.apparent_mass), ("apparent_inertia", self.apparent_inertia)]
        {
            if !(value.is_finite() && value > 0.0) {
                return Err(GainsError::NotPositive { name, value });
            }
        }
        Ok(())
    }
}

/// The law with its gains and the posture it holds in the null space.
#[derive(Debug, Clone)]
pub struct CartesianImpedance {
    pub gains: ImpedanceGains,
    pub rest: [f64; 7],
    /// Ticks whose torque had to be clamped to an actuator's limit.
    pub saturated_ticks: u64,
}

impl CartesianImpedance {
    pub fn new(gains: ImpedanceGains, rest: [f64; 7]) -> Result<Self, GainsError> {
        gains.validate()?;
        Ok(Self { gains, rest, saturated_ticks: 0 })
    }

    /// Joint torques (N·m) for `state` toward `target`, within `limit` per joint.
    pub fn torques(&mut self, state: &ArmState, target: &Isometry3<f64>, limit: &[f64; 7]) -> [f64; 7] {
        let g = &self.gains;
        let r_d = target.rotation.to_rotation_matrix().into_inner();
        let diag = |k: [f64; 3]| Matrix3::from_diagonal(&Vector3::from(k));
        let damp = |k: [f64; 3], m: f64| k.map(|k| 2.0 * g.damping_ratio * (k * m).sqrt());
        let kt = r_d * diag(g.translational) * r_d.transpose();
        let kr = r_d * diag(g.rotational) * r_d.transpose();
        let dt = r_d * diag(damp(g.translational, g.apparent_mass)) * r_d.transpose();
        let dr = r_d * diag(damp(g.rotational, g.apparent_inertia)) * r_d.transpose();
        let e_p = target.translation.vector - state.tip.translation.vector;
        let e_r = rotation_error(&target.rotation, &state.tip.rotation);
        let v = state.tip_twist.fixed_rows::<3>(0).into_owned();
        let w = state.tip_twist.fixed_rows::<3>(3).into_owned();
        let f = kt * e_p - dt * v;
        let m = kr * e_r - dr * w;
        let wrench = Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z);
        let j = &state.jacobian;
        let task = j.transpose() * wrench;
        // Null space of the tip's motion: N = I − Jᵀ J⁺ᵀ, J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹.
        let jjt = j * j.transpose() + SMatrix::<f64, 6, 6>::identity() * g.pinv_damping.powi(2);
        let posture = nalgebra::SVector::<f64, 7>::from_fn(|i, _| {
            g.nullspace_stiffness * (self.rest[i] - state.q[i]) - g.nullspace_damping * state.qd[i]
        });
        let null = match jjt.cholesky() {
            Some(ch) => {
                let pinv = j.transpose() * ch.inverse(); // 7 × 6
                let n = SMatrix::<f64, 7, 7>::identity() - j.transpose() * pinv.transpose();
                n * posture
            }
            None => nalgebra::SVector::<f64, 7>::zeros(),
        };
        let mut saturated = false;
        let tau = std::array::from_fn(|i| {
            let t = task[i] + state.bias[i] + null[i];
            if t.abs() > limit[i] {
                saturated = true;
            }
            t.clamp(-limit[i], limit[i])
        });
        if saturated {
            self.saturated_ticks += 1;
        }
        tau
    }
}
