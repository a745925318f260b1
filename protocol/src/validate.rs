//! Validation of received messages: finite numbers, consistent shapes, symmetric PSD covariances,
//! unit quaternions, weight checksums. [`crate::decode`] runs it on every body.

use thiserror::Error;

use crate::limits::{
    MAX_ACT_DIM, MAX_BATCH_TRANSITIONS, MAX_COVARIANCE_DIM, MAX_HIDDEN_LAYERS, MAX_HIDDEN_WIDTH,
    MAX_ID_BYTES, MAX_IMAGE_DETECTIONS, MAX_IMAGE_POINTS, MAX_IMAGE_SIDE, MAX_OBS_DIM, MAX_ROBOT_LINKS,
    MAX_TEXT_BYTES,
};
use crate::messages::*;

/// Symmetry and PSD tolerance for covariances, relative to `max(1, max |Σ_ij|)`:
/// `|Σ_ij − Σ_ji| ≤ tol·scale` and smallest eigenvalue `≥ −tol·scale`.
pub const COVARIANCE_TOLERANCE: f64 = 1e-9;
/// A quaternion is a unit quaternion when `| ‖q‖ − 1 | ≤` this.
pub const QUATERNION_TOLERANCE: f64 = 1e-6;

/// Why a message was refused. Each variant names the offending field.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ValidationError {
    #[error("{field}: non-finite value at index {index}")]
    NonFinite { field: String, index: usize },
    #[error("{field}: expected {expected} values, found {found}")]
    ShapeMismatch { field: String, expected: usize, found: usize },
    #[error("{field}: must not be empty")]
    Empty { field: String },
    #[error("{field}: covariance not symmetric (|C_ij - C_ji| = {asymmetry:e} > tolerance {tolerance:e})")]
    NotSymmetric { field: String, asymmetry: f64, tolerance: f64 },
    #[error("{field}: covariance not positive semi-definite (smallest eigenvalue {min_eigenvalue:e} < -{tolerance:e})")]
    NotPsd { field: String, min_eigenvalue: f64, tolerance: f64 },
    #[error("{field}: quaternion norm {norm} is not 1 (tolerance {tolerance:e})")]
    NotUnitQuaternion { field: String, norm: f64, tolerance: f64 },
    #[error("policy weights: checksum {found:#010x} does not match the tensors ({computed:#010x})")]
    ChecksumMismatch { found: u32, computed: u32 },
    #[error("policy weights: tensor {name}: {problem}")]
    BadTensor { name: String, problem: String },
    #[error("{field}: {problem}")]
    Invalid { field: String, problem: String },
}

/// Checks a message's contents beyond what the wire format guarantees.
pub trait Validate {
    fn validate(&self) -> Result<(), ValidationError>;
}

fn finite32(field: &str, v: &[f32]) -> Result<(), ValidationError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(ValidationError::NonFinite { field: field.into(), index }),
        None => Ok(()),
    }
}

fn finite64(field: &str, v: &[f64]) -> Result<(), ValidationError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(ValidationError::NonFinite { field: field.into(), index }),
        None => Ok(()),
    }
}

fn len(field: &str, found: usize, expected: usize) -> Result<(), ValidationError> {
    if found != expected {
        return Err(ValidationError::ShapeMismatch { field: field.into(), expected, found });
    }
    Ok(())
}

fn non_empty_id(field: &str, s: &str) -> Result<(), ValidationError> {
    if s.len() > MAX_ID_BYTES {
        return Err(ValidationError::Invalid {
            field: field.into(),
            problem: format!("{} bytes; an id has at most {MAX_ID_BYTES}", s.len()),
        });
    }
    crate::keys::check_id(s)
        .map_err(|e| ValidationError::Invalid { field: field.into(), problem: e.to_string() })
}

/// `n` is at most `max` (a dimension limit of [`crate::limits`]).
fn at_most(field: &str, n: usize, max: usize) -> Result<(), ValidationError> {
    if n > max {
        return Err(ValidationError::Invalid {
            field: field.into(),
            problem: format!("{n} is over the limit {max}"),
        });
    }
    Ok(())
}

fn text(field: &str, s: &str) -> Result<(), ValidationError> {
    if s.len() > MAX_TEXT_BYTES {
        return Err(ValidationError::Invalid {
            field: field.into(),
            problem: format!("{} bytes of text; at most {MAX_TEXT_BYTES}", s.len()),
        });
    }
    Ok(())
}

/// Checks that the row-major `n×n` matrix `c` is symmetric PSD within [`COVARIANCE_TOLERANCE`].
/// Also usable on its own for covariances from configs (`Σ_E`, `Σ_g`).
///
/// Cheap checks first: `n` against [`MAX_COVARIANCE_DIM`], the length, finiteness. The
/// eigenvalues are then computed on `c / max |c_ij|` (entries in `[−1, 1]`), so that no sum
/// overflows whatever the magnitudes, and a non-finite eigenvalue is refused, never skipped.
pub fn check_covariance(field: &str, c: &[f64], n: usize) -> Result<(), ValidationError> {
    at_most(&format!("{field} (rows)"), n, MAX_COVARIANCE_DIM)?;
    len(field, c.len(), n * n)?;
    finite64(field, c)?;
    let largest = c.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let scale = largest.max(1.0);
    let tol = COVARIANCE_TOLERANCE * scale;
    let mut asym = 0.0f64;
    for i in 0..n {
        for j in 0..i {
            // Halved before the difference: `c_ij − c_ji` of two entries near f64::MAX overflows.
            asym = asym.max((0.5 * c[i * n + j] - 0.5 * c[j * n + i]).abs() * 2.0);
        }
    }
    if asym > tol {
        return Err(ValidationError::NotSymmetric { field: field.into(), asymmetry: asym, tolerance: tol });
    }
    if largest == 0.0 {
        return Ok(());
    }
    let unit: Vec<f64> = c.iter().map(|x| x / largest).collect();
    let eig = symmetric_eigenvalues(&unit, n);
    if eig.iter().any(|e| !e.is_finite()) {
        return Err(ValidationError::Invalid {
            field: field.into(),
            problem: "the eigenvalues are not finite".into(),
        });
    }
    let min_unit = eig.iter().copied().fold(f64::INFINITY, f64::min);
    if min_unit < -tol / largest {
        return Err(ValidationError::NotPsd {
            field: field.into(),
            min_eigenvalue: min_unit * largest,
            tolerance: tol,
        });
    }
    Ok(())
}

/// Eigenvalues of the symmetric part of a row-major `n×n` matrix by cyclic Jacobi rotations
/// (exact to round-off for the small matrices of this protocol).
pub fn symmetric_eigenvalues(c: &[f64], n: usize) -> Vec<f64> {
    let mut a: Vec<f64> = (0..n * n)
        .map(|k| {
            let (i, j) = (k / n, k % n);
            0.5 * (c[i * n + j] + c[j * n + i])
        })
        .collect();
    for _sweep in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j] * a[i * n + j])
            .sum();
        let diag: f64 = (0..n).map(|i| a[i * n + i] * a[i * n + i]).sum();
        if off <= 1e-30 * diag.max(f64::MIN_POSITIVE) || off == 0.0 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq == 0.0 {
                    continue;
                }
                let theta = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let cs = 1.0 / (t * t + 1.0).sqrt();
                let sn = t * cs;
                for k in 0..n {
                    let akp = a[k * n + p];
                    let akq = a[k * n + q];
                    a[k * n + p] = cs * akp - sn * akq;
                    a[k * n + q] = sn * akp + cs * akq;
                }
                for k in 0..n {
                    let apk = a[p * n + k];
                    let aqk = a[q * n + k];
                    a[p * n + k] = cs * apk - sn * aqk;
                    a[q * n + k] = sn * apk + cs * aqk;
                }
            }
        }
    }
    (0..n).map(|i| a[i * n + i]).collect()
}

impl Validate for Header {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("header.sender", &self.sender)
    }
}

impl Validate for Transition {
    fn validate(&self) -> Result<(), ValidationError> {
        finite32("transition.obs", &self.obs)?;
        finite32("transition.action", &self.action)?;
        finite32("transition.next_obs", &self.next_obs)?;
        let t = &self.terms;
        finite32("transition.reward", &[self.reward, t.action, t.obstacle, t.force, t.terminal])?;
        if self.step == 0 {
            return Err(ValidationError::Invalid {
                field: "transition.step".into(),
                problem: "steps are 1-based".into(),
            });
        }
        Ok(())
    }
}

impl Validate for TransitionBatch {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("transition_batch.agent_id", &self.agent_id)?;
        at_most("transition_batch.obs_dim", self.obs_dim as usize, MAX_OBS_DIM)?;
        at_most("transition_batch.act_dim", self.act_dim as usize, MAX_ACT_DIM)?;
        at_most("transition_batch.transitions", self.transitions.len(), MAX_BATCH_TRANSITIONS)?;
        if self.obs_dim == 0 || self.act_dim == 0 {
            return Err(ValidationError::Invalid {
                field: "transition_batch.obs_dim/act_dim".into(),
                problem: "dimensions must be positive".into(),
            });
        }
        if self.transitions.is_empty() {
            return Err(ValidationError::Empty { field: "transition_batch.transitions".into() });
        }
        if self.oldest_kept > self.transitions[0].seq {
            return Err(ValidationError::Invalid {
                field: "transition_batch.oldest_kept".into(),
                problem: format!(
                    "{} is past the batch's first sequence number {}",
                    self.oldest_kept, self.transitions[0].seq
                ),
            });
        }
        for (i, tr) in self.transitions.iter().enumerate() {
            len(&format!("transition_batch.transitions[{i}].obs"), tr.obs.len(), self.obs_dim as usize)?;
            len(
                &format!("transition_batch.transitions[{i}].next_obs"),
                tr.next_obs.len(),
                self.obs_dim as usize,
            )?;
            len(
                &format!("transition_batch.transitions[{i}].action"),
                tr.action.len(),
                self.act_dim as usize,
            )?;
            tr.validate()?;
            if i > 0 && tr.seq <= self.transitions[i - 1].seq {
                return Err(ValidationError::Invalid {
                    field: format!("transition_batch.transitions[{i}].seq"),
                    problem: "sequence numbers must increase within a batch".into(),
                });
            }
        }
        Ok(())
    }
}

impl Validate for TransitionAck {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("transition_ack.agent_id", &self.agent_id)?;
        if self.durable_through > self.next_expected {
            return Err(ValidationError::Invalid {
                field: "transition_ack.durable_through".into(),
                problem: format!(
                    "{} is past next_expected {}: nothing can be checkpointed before it is received",
                    self.durable_through, self.next_expected
                ),
            });
        }
        Ok(())
    }
}

impl Validate for TrainingProgress {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("training_progress.agent_id", &self.agent_id)
    }
}

impl Validate for EpisodeSummary {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("episode_summary.agent_id", &self.agent_id)?;
        finite64(
            "episode_summary.costs",
            &[
                self.episode_return,
                self.action_cost,
                self.obstacle_cost,
                self.force_cost,
                self.terminal_reward,
            ],
        )?;
        finite64("episode_summary.target_estimate", &self.target_estimate)?;
        if let Some(t) = &self.true_target {
            finite64("episode_summary.true_target", t)?;
            len("episode_summary.true_target", t.len(), self.target_estimate.len())?;
        }
        Ok(())
    }
}

impl Validate for PolicyWeights {
    fn validate(&self) -> Result<(), ValidationError> {
        let a = &self.architecture;
        at_most("policy_weights.architecture.obs_dim", a.obs_dim as usize, MAX_OBS_DIM)?;
        at_most("policy_weights.architecture.act_dim", a.act_dim as usize, MAX_ACT_DIM)?;
        at_most("policy_weights.architecture.hidden (layers)", a.hidden.len(), MAX_HIDDEN_LAYERS)?;
        if let Some(&w) = a.hidden.iter().find(|&&w| w as usize > MAX_HIDDEN_WIDTH) {
            at_most("policy_weights.architecture.hidden (width)", w as usize, MAX_HIDDEN_WIDTH)?;
        }
        if a.obs_dim == 0 || a.act_dim == 0 || a.hidden.contains(&0) {
            return Err(ValidationError::Invalid {
                field: "policy_weights.architecture".into(),
                problem: "dimensions must be positive".into(),
            });
        }
        len("policy_weights.architecture.action_low", a.action_low.len(), a.act_dim as usize)?;
        len("policy_weights.architecture.action_high", a.action_high.len(), a.act_dim as usize)?;
        finite32("policy_weights.architecture.action_low", &a.action_low)?;
        finite32("policy_weights.architecture.action_high", &a.action_high)?;
        if a.action_low.iter().zip(&a.action_high).any(|(l, h)| l >= h) {
            return Err(ValidationError::Invalid {
                field: "policy_weights.architecture.action_low/high".into(),
                problem: "every low bound must be below its high bound".into(),
            });
        }
        let expected = a.expected_tensors();
        len("policy_weights.tensors", self.tensors.len(), expected.len())?;
        for (t, (name, shape)) in self.tensors.iter().zip(&expected) {
            if &t.name != name || &t.shape != shape {
                return Err(ValidationError::BadTensor {
                    name: t.name.clone(),
                    problem: format!("expected `{name}` with shape {shape:?}, found shape {:?}", t.shape),
                });
            }
            let n: usize = t.shape.iter().map(|&d| d as usize).product();
            if t.data.len() != n {
                return Err(ValidationError::BadTensor {
                    name: t.name.clone(),
                    problem: format!("shape {:?} needs {n} values, found {}", t.shape, t.data.len()),
                });
            }
            finite32(&format!("policy_weights.tensors.{}", t.name), &t.data)?;
        }
        let computed = self.compute_checksum();
        if computed != self.checksum {
            return Err(ValidationError::ChecksumMismatch { found: self.checksum, computed });
        }
        Ok(())
    }
}

impl Validate for PoseWithCovariance {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("pose.camera_id", &self.camera_id)?;
        non_empty_id("pose.object_id", &self.object_id)?;
        if self.frame_id.is_empty() {
            return Err(ValidationError::Empty { field: "pose.frame_id".into() });
        }
        text("pose.frame_id", &self.frame_id)?;
        finite64("pose.position", &self.position)?;
        finite64("pose.orientation", &self.orientation)?;
        let norm = self.orientation.iter().map(|x| x * x).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > QUATERNION_TOLERANCE {
            return Err(ValidationError::NotUnitQuaternion {
                field: "pose.orientation".into(),
                norm,
                tolerance: QUATERNION_TOLERANCE,
            });
        }
        check_covariance("pose.covariance", &self.covariance, 6)?;
        if self.frames_used == 0 {
            return Err(ValidationError::Invalid {
                field: "pose.frames_used".into(),
                problem: "an estimate needs at least one frame".into(),
            });
        }
        Ok(())
    }
}

impl Validate for VisionStatus {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("vision_status.camera_id", &self.camera_id)?;
        non_empty_id("vision_status.object_id", &self.object_id)?;
        if self.frames_rejected > self.frames_total {
            return Err(ValidationError::Invalid {
                field: "vision_status.frames_rejected".into(),
                problem: format!("{} rejected of {} frames", self.frames_rejected, self.frames_total),
            });
        }
        if let VisionOutcome::NoEstimate { reason } = &self.outcome {
            if reason.is_empty() {
                return Err(ValidationError::Empty { field: "vision_status.outcome.reason".into() });
            }
            text("vision_status.outcome.reason", reason)?;
        }
        Ok(())
    }
}

impl Validate for EstimateRequest {
    fn validate(&self) -> Result<(), ValidationError> {
        if self.frames < 2 {
            return Err(ValidationError::Invalid {
                field: "estimate_request.frames".into(),
                problem: format!("an empirical covariance needs ≥ 2 frames, got {}", self.frames),
            });
        }
        if self.timeout_ms == 0 {
            return Err(ValidationError::Invalid {
                field: "estimate_request.timeout_ms".into(),
                problem: "must be > 0".into(),
            });
        }
        Ok(())
    }
}

impl Validate for AgentState {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("agent_state.agent_id", &self.agent_id)?;
        if self.pose.is_empty() {
            return Err(ValidationError::Empty { field: "agent_state.pose".into() });
        }
        len("agent_state.commanded_pose", self.commanded_pose.len(), self.pose.len())?;
        finite64("agent_state.pose", &self.pose)?;
        finite64("agent_state.commanded_pose", &self.commanded_pose)?;
        finite64("agent_state.zeta", &self.zeta)?;
        if let Some(w) = &self.wrench {
            finite64("agent_state.wrench", w)?;
        }
        Ok(())
    }
}

impl Validate for AgentStatus {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("agent_status.agent_id", &self.agent_id)?;
        finite64("agent_status.loop_rate_hz", &[self.loop_rate_hz])?;
        if self.fault.is_some() && self.phase != Phase::Fault {
            return Err(ValidationError::Invalid {
                field: "agent_status.fault".into(),
                problem: format!("a fault is reported in phase {:?}; only in Fault", self.phase),
            });
        }
        if let Some(a) = self.weight_age_s {
            finite64("agent_status.weight_age_s", &[a])?;
        }
        if let Some(f) = &self.fault {
            text("agent_status.fault", f)?;
        }
        if let Some(e) = &self.last_link_error {
            text("agent_status.last_link_error", e)?;
        }
        Ok(())
    }
}

impl Validate for Command {
    fn validate(&self) -> Result<(), ValidationError> {
        if let CommandTarget::Agent(id) = &self.target {
            non_empty_id("command.target", id)?;
        }
        if let CommandKind::ManualReward { reward, .. } = self.kind {
            finite64("command.manual_reward", &[reward])?;
            // Stored as an f32 reward: a larger magnitude would become infinite there.
            if reward.abs() > f32::MAX as f64 {
                return Err(ValidationError::Invalid {
                    field: "command.manual_reward".into(),
                    problem: format!("{reward:e} is not representable as a finite f32 reward"),
                });
            }
        }
        Ok(())
    }
}

impl Validate for LearnerMetrics {
    fn validate(&self) -> Result<(), ValidationError> {
        // Losses may legitimately be NaN before the first update; they are sent as 0 then.
        finite64(
            "learner_metrics",
            &[
                self.critic_loss,
                self.actor_loss,
                self.ent_coef,
                self.ent_coef_loss,
                self.update_to_data,
                self.updates_per_s,
            ],
        )?;
        if let Some(f) = &self.fault {
            text("learner_metrics.fault", f)?;
        }
        Ok(())
    }
}

impl Validate for Matrix {
    fn validate(&self) -> Result<(), ValidationError> {
        len("matrix", self.data.len(), self.rows as usize * self.cols as usize)?;
        finite64("matrix", &self.data)
    }
}

impl Validate for PrimitiveSummary {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("primitive_summary.agent_id", &self.agent_id)?;
        let o = self.output_dim as usize;
        if o == 0 {
            return Err(ValidationError::Empty { field: "primitive_summary.output_dim".into() });
        }
        at_most("primitive_summary.output_dim", o, MAX_ACT_DIM)?;
        for (i, d) in self.demos.iter().enumerate() {
            d.validate()?;
            len(&format!("primitive_summary.demos[{i}].cols"), d.cols as usize, 1 + o)?;
        }
        for (i, c) in self.gmm.iter().enumerate() {
            len(&format!("primitive_summary.gmm[{i}].mean"), c.mean.len(), 1 + o)?;
            finite64(&format!("primitive_summary.gmm[{i}].mean"), &c.mean)?;
            check_covariance(&format!("primitive_summary.gmm[{i}].covariance"), &c.covariance.data, 1 + o)?;
        }
        for (name, m) in [
            ("reference_mean", &self.reference_mean),
            ("null_trajectory", &self.null_trajectory),
            ("exploration_bound", &self.exploration_bound),
        ] {
            m.validate()?;
            len(&format!("primitive_summary.{name}.cols"), m.cols as usize, o)?;
        }
        self.exploration_map.validate()?;
        len("primitive_summary.exploration_map.cols", self.exploration_map.cols as usize, o)?;
        len(
            "primitive_summary.exploration_map.rows",
            self.exploration_map.rows as usize,
            self.exploration_bound.rows as usize * o,
        )?;
        self.reference_cov.validate()?;
        len(
            "primitive_summary.reference_cov.rows",
            self.reference_cov.rows as usize,
            self.reference_mean.rows as usize * o,
        )?;
        Ok(())
    }
}

/// Largest pose dimension a robot message may carry (`[x y z a_z a_y a_x]`).
pub const MAX_POSE_DIM: usize = 6;

fn pose_vector(field: &str, pose: &[f64]) -> Result<(), ValidationError> {
    if pose.is_empty() {
        return Err(ValidationError::Empty { field: field.into() });
    }
    if pose.len() > MAX_POSE_DIM {
        return Err(ValidationError::Invalid {
            field: field.into(),
            problem: format!("{} entries; at most {MAX_POSE_DIM}", pose.len()),
        });
    }
    finite64(field, pose)
}

impl Validate for RobotStateReport {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("robot_state.robot_id", &self.robot_id)?;
        pose_vector("robot_state.pose", &self.pose)?;
        len("robot_state.velocity", self.velocity.len(), self.pose.len())?;
        finite64("robot_state.velocity", &self.velocity)?;
        if let Some(w) = &self.wrench {
            finite64("robot_state.wrench", w)?;
        }
        finite64("robot_state.controller_time_s", &[self.controller_time_s])?;
        finite64("robot_state.reflex_force_n", &[self.reflex_force_n])?;
        if self.reflex_force_n < 0.0 {
            return Err(ValidationError::Invalid {
                field: "robot_state.reflex_force_n".into(),
                problem: format!("{} N: a force magnitude is never negative", self.reflex_force_n),
            });
        }
        Ok(())
    }
}

impl Validate for TargetPose {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("target_pose.robot_id", &self.robot_id)?;
        pose_vector("target_pose.pose", &self.pose)
    }
}

/// `[x y z qx qy qz qw]`: finite, the quaternion of unit norm.
fn pose7(field: &str, p: &[f64; 7]) -> Result<(), ValidationError> {
    finite64(field, p)?;
    let norm = p[3..].iter().map(|x| x * x).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > QUATERNION_TOLERANCE {
        return Err(ValidationError::NotUnitQuaternion {
            field: field.into(),
            norm,
            tolerance: QUATERNION_TOLERANCE,
        });
    }
    Ok(())
}

/// Finite and positive lengths (m).
fn positive_lengths(field: &str, v: &[f64]) -> Result<(), ValidationError> {
    finite64(field, v)?;
    if let Some(x) = v.iter().find(|x| **x <= 0.0) {
        return Err(ValidationError::Invalid {
            field: field.into(),
            problem: format!("{x} m: a size must be positive"),
        });
    }
    Ok(())
}

/// A link's visual shape; `field` names the element (`robot_model.links.hand.visuals[2]`).
fn visual_shape(field: &str, shape: &VisualShape) -> Result<(), ValidationError> {
    let at = |what: &str| format!("{field}.{what}");
    match shape {
        VisualShape::Box { half_extents } => positive_lengths(&at("box.half_extents"), half_extents),
        VisualShape::Ellipsoid { semi_axes } => positive_lengths(&at("ellipsoid.semi_axes"), semi_axes),
        VisualShape::Cylinder { radius, half_length } => {
            positive_lengths(&at("cylinder"), &[*radius, *half_length])
        }
        VisualShape::Capsule { radius, half_length } => {
            // A sphere is a capsule of zero half-length.
            positive_lengths(&at("capsule.radius"), &[*radius])?;
            finite64(&at("capsule.half_length"), &[*half_length])?;
            if *half_length < 0.0 {
                return Err(ValidationError::Invalid {
                    field: at("capsule.half_length"),
                    problem: format!("{half_length} m is negative"),
                });
            }
            Ok(())
        }
        VisualShape::Mesh { vertices, triangles } => {
            if vertices.is_empty() || triangles.is_empty() {
                return Err(ValidationError::Empty { field: at("mesh") });
            }
            finite32(&at("mesh.vertices"), vertices.as_flattened())?;
            let n = vertices.len();
            if let Some(i) = triangles.iter().position(|t| t.iter().any(|&v| v as usize >= n)) {
                return Err(ValidationError::Invalid {
                    field: at("mesh.triangles"),
                    problem: format!("triangle {i} {:?} indexes past the {n} vertices", triangles[i]),
                });
            }
            Ok(())
        }
    }
}

impl Validate for RobotModel {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("robot_model.robot_id", &self.robot_id)?;
        if self.links.is_empty() {
            return Err(ValidationError::Empty { field: "robot_model.links".into() });
        }
        at_most("robot_model.links", self.links.len(), MAX_ROBOT_LINKS)?;
        let mut names = std::collections::BTreeSet::new();
        for link in &self.links {
            non_empty_id("robot_model.links.name", &link.name)?;
            if !names.insert(link.name.as_str()) {
                return Err(ValidationError::Invalid {
                    field: "robot_model.links.name".into(),
                    problem: format!("`{}` names two links", link.name),
                });
            }
            for (k, v) in link.visuals.iter().enumerate() {
                let field = format!("robot_model.links.{}.visuals[{k}]", link.name);
                pose7(&format!("{field}.pose_in_link"), &v.pose_in_link)?;
                finite32(&format!("{field}.rgba"), &v.rgba)?;
                if let Some(c) = v.rgba.iter().find(|c| !(0.0..=1.0).contains(*c)) {
                    return Err(ValidationError::Invalid {
                        field: format!("{field}.rgba"),
                        problem: format!("{c} is outside [0, 1]"),
                    });
                }
                visual_shape(&field, &v.shape)?;
            }
        }
        Ok(())
    }
}

impl Validate for RobotLinkPoses {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("robot_link_poses.robot_id", &self.robot_id)?;
        finite64("robot_link_poses.controller_time_s", &[self.controller_time_s])?;
        at_most("robot_link_poses.poses", self.poses.len(), MAX_ROBOT_LINKS)?;
        for (i, p) in self.poses.iter().enumerate() {
            pose7(&format!("robot_link_poses.poses[{i}]"), p)?;
        }
        Ok(())
    }
}

impl Validate for CameraImage {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("camera_image.camera_id", &self.camera_id)?;
        if self.frame_id.is_empty() {
            return Err(ValidationError::Empty { field: "camera_image.frame_id".into() });
        }
        text("camera_image.frame_id", &self.frame_id)?;
        at_most("camera_image.width", self.width as usize, MAX_IMAGE_SIDE)?;
        at_most("camera_image.height", self.height as usize, MAX_IMAGE_SIDE)?;
        let pixels = self.width as usize * self.height as usize;
        if self.mono8.len() != pixels {
            return Err(ValidationError::Invalid {
                field: "camera_image.mono8".into(),
                problem: format!("{} bytes for a {}×{} image", self.mono8.len(), self.width, self.height),
            });
        }
        finite64("camera_image.scale", &[self.scale])?;
        if !(self.scale > 0.0 && self.scale <= 1.0) {
            return Err(ValidationError::Invalid {
                field: "camera_image.scale".into(),
                problem: format!("{} is not in (0, 1]", self.scale),
            });
        }
        finite64("camera_image.k", &self.k)?;
        if !(self.k[0] > 0.0 && self.k[4] > 0.0 && self.k[8] == 1.0) {
            return Err(ValidationError::Invalid {
                field: "camera_image.k".into(),
                problem: "not a camera matrix (fx, fy > 0, last entry 1)".into(),
            });
        }
        pose7("camera_image.robot_t_camera", &self.robot_t_camera)?;
        at_most("camera_image.detections", self.detections.len(), MAX_IMAGE_DETECTIONS)?;
        for (i, d) in self.detections.iter().enumerate() {
            let field = format!("camera_image.detections[{i}]");
            non_empty_id(&format!("{field}.object_id"), &d.object_id)?;
            at_most(&format!("{field}.points"), d.points.len(), MAX_IMAGE_POINTS)?;
            for p in &d.points {
                finite32(&format!("{field}.points"), p)?;
            }
            pose7(&format!("{field}.camera_t_object"), &d.camera_t_object)?;
            check_covariance(&format!("{field}.covariance"), &d.covariance, 6)?;
        }
        Ok(())
    }
}

impl Validate for AgentRunConfig {
    fn validate(&self) -> Result<(), ValidationError> {
        non_empty_id("agent_run_config.agent_id", &self.agent_id)?;
        non_empty_id("agent_run_config.adapter", &self.adapter)?;
        let positive = |field: &str, n: u32| {
            if n == 0 {
                return Err(ValidationError::Invalid {
                    field: field.into(),
                    problem: "must be positive".into(),
                });
            }
            Ok(())
        };
        positive("agent_run_config.obs_dim", self.obs_dim)?;
        positive("agent_run_config.act_dim", self.act_dim)?;
        positive("agent_run_config.horizon", self.horizon)?;
        positive("agent_run_config.primitive.t_s", self.primitive.t_s)?;
        positive("agent_run_config.primitive.gmm_components", self.primitive.gmm_components)?;
        let p = &self.primitive;
        finite64("agent_run_config.primitive", &[p.lambda, p.beta, p.length_scale, p.c_mod])?;
        for (field, v) in [
            ("agent_run_config.primitive.lambda", p.lambda),
            ("agent_run_config.primitive.length_scale", p.length_scale),
            ("agent_run_config.primitive.c_mod", p.c_mod),
        ] {
            if v <= 0.0 {
                return Err(ValidationError::Invalid {
                    field: field.into(),
                    problem: format!("{v} is not positive"),
                });
            }
        }
        if let Some(s) = &p.sigma_e {
            check_covariance("agent_run_config.primitive.sigma_e", s, 2)?;
        }
        for (field, v) in [
            ("agent_run_config.rate_hz", self.rate_hz),
            ("agent_run_config.weight_staleness_s", self.weight_staleness_s),
        ] {
            if let Some(v) = v {
                if !v.is_finite() || v < 0.0 {
                    return Err(ValidationError::Invalid {
                        field: field.into(),
                        problem: format!("{v} is not a finite, non-negative number"),
                    });
                }
            }
        }
        Ok(())
    }
}

impl Validate for Body {
    fn validate(&self) -> Result<(), ValidationError> {
        match self {
            Body::TransitionBatch(m) => m.validate(),
            Body::TransitionAck(m) => m.validate(),
            Body::TrainingProgress(m) => m.validate(),
            Body::EpisodeSummary(m) => m.validate(),
            Body::PolicyWeights(m) => m.validate(),
            Body::PoseWithCovariance(m) => m.validate(),
            Body::AgentState(m) => m.validate(),
            Body::AgentStatus(m) => m.validate(),
            Body::Command(m) => m.validate(),
            Body::LearnerMetrics(m) => m.validate(),
            Body::PrimitiveSummary(m) => m.validate(),
            Body::RobotStateReport(m) => m.validate(),
            Body::TargetPose(m) => m.validate(),
            Body::VisionStatus(m) => m.validate(),
            Body::EstimateRequest(m) => m.validate(),
            Body::AgentRunConfig(m) => m.validate(),
            Body::RobotModel(m) => m.validate(),
            Body::RobotLinkPoses(m) => m.validate(),
            Body::CameraImage(m) => m.validate(),
        }
    }
}

impl Validate for Envelope {
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        self.body.validate()
    }
}
