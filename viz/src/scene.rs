//! [`SceneLogger`]: the system's messages as Rerun entities.
//!
//! Positions are metres in the world frame; a 2-D pose is drawn in the plane `z = 0`, a 6-D pose
//! by its first three entries. Entity paths (also in ARCHITECTURE.md):
//!
//! | entity | archetype | from |
//! |---|---|---|
//! | `world/scene/walls`, `world/scene/zone_boundary` | `LineStrips3D` (static) | `--sim2d-scene` |
//! | `world/scene/obstacle` | `Ellipsoids3D` (cost radius, static) | `--sim2d-scene` |
//! | `world/scene/port/pocket`, `world/scene/port/face` | `LineStrips3D` (static): the pocket's edges (bottom, chamfer start, face opening) and the block's face, in the port frame | `--insertion-scene` |
//! | `world/scene/port/true` | `LineStrips3D` per episode: the true port's opening in the estimated frame (the estimate's error) | `--insertion-scene` + `EpisodeSummary` |
//! | `world/agents/<id>/wrench/force`, `…/wrench/torque` | `Arrows3D` at the measured pose: force × 1 mm/N, torque × 0.1 m/(N·m) | `AgentState.wrench` |
//! | `world/target/estimate`, `world/target/cov_1sigma`, `world/target/cov_2sigma` | `Points3D`, `Ellipsoids3D` (with `--insertion-scene`: in the port frame, relative to the estimate the newest episode ran with, or before one ends, to the first estimate) | `PoseWithCovariance`, else the scene's `μ_g, Σ_g` |
//! | `world/target/true_goals` | `Points3D` (the last 1000; with `--insertion-scene` the truth's offset from the estimate, in the port frame) | `EpisodeSummary.true_target` |
//! | `world/agents/<id>/demos` | `LineStrips3D`, one strip per demonstration | `PrimitiveSummary` |
//! | `world/agents/<id>/gmm_2sigma/<k>` | `Ellipsoids3D`, component `k`'s positional block | `PrimitiveSummary` |
//! | `world/agents/<id>/reference/mean`, `…/reference/band_2sigma` | `LineStrips3D`, `Ellipsoids3D` every 10th step | `PrimitiveSummary` |
//! | `world/agents/<id>/null_trajectory` | `LineStrips3D` | `PrimitiveSummary` |
//! | `world/agents/<id>/exploration_bound` | `Ellipsoids3D` every 25th step: `S_r · unit ball` (half-axes = singular values of `S_r`, axes its left singular vectors) | `PrimitiveSummary` |
//! | `world/agents/<id>/episode/before_ts`, `…/after_ts` | `LineStrips3D`, growing live | `AgentState` |
//! | `world/agents/<id>/recent/<k>` | `LineStrips3D`, the last 5 episodes, fading | `AgentState` |
//! | `curves/<id>/{return,success,success_ma,length}`, `curves/<id>/terms/{action,obstacle,force,terminal}` | `Scalars` on the `episode` timeline | `EpisodeSummary` |
//! | `learner/{updates_per_s,critic_loss,actor_loss,ent_coef,buffer_fill,policy_version}` | `Scalars` on `wall_time` | `LearnerMetrics` |
//! | `status/<id>/{loop_rate_hz,deadline_misses,weight_version,learner_link,corrected_actions}` | `Scalars` on `wall_time` | `AgentStatus` |
//! | `arm/<robot>/…` | a robot controller's links, tool and wrench: [`crate::arm`] | `RobotModel`, `RobotLinkPoses`, `RobotStateReport` |
//! | `camera/<camera>/…` | a camera's image, pinhole, detections: [`crate::camera`] | `CameraImage` |

use std::collections::{BTreeMap, VecDeque};

use kgrl_protocol::{
    AgentState, AgentStatus, Body, EpisodeSummary, LearnerMetrics, LinkState, PoseWithCovariance,
    PrimitiveSummary,
};
use rerun::RecordingStream;
use serde::Deserialize;

use crate::arm::ArmView;
use crate::ellipsoid::covariance_ellipsoid;

/// Episodes kept faded behind the current one.
pub const RECENT_EPISODES: usize = 5;
/// Window of the success moving average (episodes).
pub const SUCCESS_WINDOW: usize = 20;
/// Every this many reference steps a band / bound ellipse is drawn.
pub const BAND_STRIDE: usize = 10;
/// Every this many steps an exploration-bound ellipse is drawn.
pub const BOUND_STRIDE: usize = 25;
/// True goals drawn (the newest).
pub const TRUE_GOALS_KEPT: usize = 1000;
/// The growing trajectory is re-logged every this many states.
const LIVE_STRIDE: usize = 5;
/// Force arrows: metres per newton (40 N, the insertion's collision limit, is 4 cm).
pub const FORCE_SCALE_M_PER_N: f32 = 1e-3;
/// Torque arrows: metres per newton-metre.
pub const TORQUE_SCALE_M_PER_NM: f32 = 0.1;

/// The insertion's port and plug, as `robot-agent-tools insertion geometry` prints it (port frame, m:
/// the pocket runs along +z from its bottom, the seated tip at the origin, to the face at
/// `seat_depth`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct InsertionScene {
    pub plug_half_x: f64,
    pub plug_half_y: f64,
    pub plug_length: f64,
    pub clearance: f64,
    pub chamfer: f64,
    pub seat_depth: f64,
    pub block_half: f64,
    /// The pocket's half-widths `(x, y)` at its bottom (and up to the chamfer) and at the face.
    pub pocket_half_bottom: [f64; 2],
    pub pocket_half_face: [f64; 2],
    pub collision_force_n: f64,
    pub success_depth: f64,
    pub success_lateral: f64,
    /// The port frame's orientation in the world, `[x, y, z, w]`.
    pub port_rotation_xyzw: [f64; 4],
}

/// A scene file (`--sim2d-scene`, `--insertion-scene`) that does not parse or holds a value out
/// of range; the message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct SceneError(pub String);

/// Returns `Err(SceneError(format!(…)))` unless `$cond` holds.
macro_rules! ensure {
    ($cond:expr, $($fmt:tt)+) => {
        let holds: bool = $cond;
        if !holds {
            return Err(SceneError(format!($($fmt)+)));
        }
    };
}

impl InsertionScene {
    /// Parses the JSON of `robot-agent-tools insertion geometry`; the error names the problem.
    pub fn from_json(text: &str) -> Result<Self, SceneError> {
        let s: Self =
            serde_json::from_str(text).map_err(|e| SceneError(format!("insertion scene JSON: {e}")))?;
        let lengths = [
            ("plug_half_x", s.plug_half_x),
            ("plug_half_y", s.plug_half_y),
            ("plug_length", s.plug_length),
            ("seat_depth", s.seat_depth),
            ("block_half", s.block_half),
        ];
        let widths = [
            ("pocket_half_bottom", s.pocket_half_bottom[0]),
            ("pocket_half_bottom", s.pocket_half_bottom[1]),
            ("pocket_half_face", s.pocket_half_face[0]),
            ("pocket_half_face", s.pocket_half_face[1]),
        ];
        for (name, v) in lengths.into_iter().chain(widths) {
            ensure!(v.is_finite() && v > 0.0, "insertion scene JSON: {name} must be positive, got {v}");
        }
        for (name, v) in [("clearance", s.clearance), ("chamfer", s.chamfer)] {
            ensure!(v.is_finite() && v >= 0.0, "insertion scene JSON: {name} must be ≥ 0, got {v}");
        }
        ensure!(
            s.chamfer < s.seat_depth,
            "insertion scene JSON: the chamfer ({}) must be shallower than the pocket ({})",
            s.chamfer,
            s.seat_depth
        );
        let q = s.port_rotation_xyzw;
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        ensure!(
            q.iter().all(|v| v.is_finite()) && (norm - 1.0).abs() < 1e-6,
            "insertion scene JSON: port_rotation_xyzw must be a unit quaternion, got {q:?} (norm {norm})"
        );
        Ok(s)
    }

    /// A world covariance (3×3, row-major, m²) in the port frame: `Rᵀ Σ R`.
    pub fn covariance_to_port(&self, cov: &[f64; 9]) -> [f64; 9] {
        // Row k of R is `Rᵀ e_k`, the world axis k in port coordinates.
        let r: [[f64; 3]; 3] = std::array::from_fn(|k| {
            let mut e = [0.0; 3];
            e[k] = 1.0;
            self.world_to_port(e)
        });
        let mut out = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                out[i * 3 + j] = (0..3)
                    .flat_map(|a| (0..3).map(move |b| (a, b)))
                    .map(|(a, b)| r[a][i] * cov[a * 3 + b] * r[b][j])
                    .sum();
            }
        }
        out
    }

    /// A vision estimate (world position, m, and its 3×3 position covariance, m²) in the port
    /// frame the insertion's poses use, whose origin is the world point `origin` (the estimate an
    /// episode was run with): `(Rᵀ (p − origin), Rᵀ Σ R)`.
    pub fn estimate_in_port_frame(
        &self,
        position: [f64; 3],
        cov: &[f64; 9],
        origin: [f64; 3],
    ) -> ([f64; 3], [f64; 9]) {
        let d = [position[0] - origin[0], position[1] - origin[1], position[2] - origin[2]];
        (self.world_to_port(d), self.covariance_to_port(cov))
    }

    /// `v` (world) in the port frame: `Rᵀ v`.
    pub fn world_to_port(&self, v: [f64; 3]) -> [f64; 3] {
        let [x, y, z, w] = self.port_rotation_xyzw;
        // Rotating by the conjugate quaternion: v' = v + 2 q_v × (q_v × v − w v) with q_v negated.
        let (qx, qy, qz) = (-x, -y, -z);
        let t = [2.0 * (qy * v[2] - qz * v[1]), 2.0 * (qz * v[0] - qx * v[2]), 2.0 * (qx * v[1] - qy * v[0])];
        [
            v[0] + w * t[0] + (qy * t[2] - qz * t[1]),
            v[1] + w * t[1] + (qz * t[0] - qx * t[2]),
            v[2] + w * t[2] + (qx * t[1] - qy * t[0]),
        ]
    }
}

/// A closed rectangle `|x| = hx, |y| = hy` in the plane `z`, shifted by `o`.
fn rectangle(hx: f64, hy: f64, z: f64, o: [f64; 3]) -> Vec<[f32; 3]> {
    [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0)]
        .iter()
        .map(|(sx, sy)| p3(&[o[0] + sx * hx, o[1] + sy * hy, o[2] + z]))
        .collect()
}

/// The 2-D simulation's scene, as `robot-agent-tools sim2d geometry` prints it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Sim2dScene {
    pub walls: Vec<Segment>,
    pub obstacle: [f64; 2],
    pub obstacle_cost_radius: f64,
    pub zone: Zone,
    pub mu_g: [f64; 2],
    pub sigma_g: [f64; 4],
    pub success_radius: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct Segment {
    pub a: [f64; 2],
    pub b: [f64; 2],
}

/// The restricted zone `gᵀp < c` (steps `first..=last`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct Zone {
    pub g: [f64; 2],
    pub c: f64,
    pub first: usize,
    pub last: usize,
}

impl Sim2dScene {
    /// Parses the JSON of `robot-agent-tools sim2d geometry`; the error names the problem.
    pub fn from_json(text: &str) -> Result<Self, SceneError> {
        let s: Self = serde_json::from_str(text).map_err(|e| SceneError(format!("sim2d scene JSON: {e}")))?;
        let nums = s.walls.iter().flat_map(|w| w.a.into_iter().chain(w.b)).chain(s.obstacle).chain(s.mu_g);
        ensure!(
            nums.chain(s.sigma_g)
                .chain([s.obstacle_cost_radius, s.success_radius, s.zone.c])
                .all(f64::is_finite),
            "sim2d scene JSON: non-finite number"
        );
        ensure!(s.zone.g[0] != 0.0 || s.zone.g[1] != 0.0, "sim2d scene JSON: zone normal g is zero");
        Ok(s)
    }
}

fn p3(p: &[f64]) -> [f32; 3] {
    [p[0] as f32, p.get(1).copied().unwrap_or(0.0) as f32, p.get(2).copied().unwrap_or(0.0) as f32]
}

/// The positional `3×3` block (padded with zeros for `O < 3`) of an `n×n` row-major covariance
/// whose positional entries start at index `offset`.
fn position_block(cov: &[f64], n: usize, offset: usize, o: usize) -> [f64; 9] {
    let mut b = [0.0; 9];
    for i in 0..o.min(3) {
        for j in 0..o.min(3) {
            b[i * 3 + j] = cov[(offset + i) * n + offset + j];
        }
    }
    b
}

fn ellipsoids(centers: Vec<[f32; 3]>, covs: &[[f64; 9]], k: f64, color: rerun::Color) -> rerun::Ellipsoids3D {
    let (halves, quats): (Vec<[f32; 3]>, Vec<rerun::Quaternion>) = covs
        .iter()
        .map(|c| {
            let (h, q) = covariance_ellipsoid(c, k);
            (h, rerun::Quaternion::from_xyzw(q))
        })
        .unzip();
    rerun::Ellipsoids3D::from_centers_and_half_sizes(centers, halves)
        .with_quaternions(quats)
        .with_colors([color])
        .with_fill_mode(rerun::FillMode::MajorWireframe)
}

#[derive(Debug, Default)]
struct AgentView {
    t_s: Option<u32>,
    episode: Option<u64>,
    before: Vec<[f32; 3]>,
    after: Vec<[f32; 3]>,
    since_logged: usize,
    recent: VecDeque<Vec<[f32; 3]>>,
    successes: VecDeque<bool>,
}

/// Counts of what was logged (tests and the progress line).
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Logged {
    pub primitives: u64,
    pub episodes: u64,
    pub states: u64,
    pub statuses: u64,
    pub metrics: u64,
    pub estimates: u64,
}

/// Turns messages into Rerun entities (see the module docs).
pub struct SceneLogger {
    rec: RecordingStream,
    agents: BTreeMap<String, AgentView>,
    true_goals: Vec<[f32; 3]>,
    have_estimate: bool,
    insertion: Option<InsertionScene>,
    /// With an insertion scene: the world point the port frame's origin stands for (the target
    /// estimate of the newest episode, or until one ends, the first vision estimate).
    port_origin: Option<[f64; 3]>,
    /// The robot controllers' links (`arm/…`).
    pub arms: ArmView,
    /// The vision host's cameras (`camera/…`).
    pub cameras: crate::camera::CameraView,
    pub logged: Logged,
}

impl SceneLogger {
    /// A logger on `rec`; the world frame is declared right-handed with y up, so that a 2-D scene
    /// (the `z = 0` plane) faces the default camera.
    pub fn new(rec: RecordingStream) -> Self {
        if let Err(e) = rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Y_UP()) {
            tracing::warn!("could not set the world's view coordinates: {e}");
        }
        Self {
            rec,
            agents: BTreeMap::new(),
            true_goals: Vec::new(),
            have_estimate: false,
            insertion: None,
            port_origin: None,
            arms: ArmView::default(),
            cameras: crate::camera::CameraView::default(),
            logged: Logged::default(),
        }
    }

    pub fn recording(&self) -> &RecordingStream {
        &self.rec
    }

    /// Whether a `PrimitiveSummary` of `agent` was logged.
    pub fn knows_primitive(&self, agent: &str) -> bool {
        self.agents.get(agent).is_some_and(|a| a.t_s.is_some())
    }

    /// Logs the static scene of the 2-D simulation, and its `μ_g, Σ_g` as the target until a
    /// vision estimate arrives.
    pub fn log_sim2d_scene(&mut self, s: &Sim2dScene) -> Result<(), rerun::RecordingStreamError> {
        let gray = rerun::Color::from_rgb(120, 120, 120);
        let walls: Vec<Vec<[f32; 3]>> = s.walls.iter().map(|w| vec![p3(&w.a), p3(&w.b)]).collect();
        self.rec.log_static(
            "world/scene/walls",
            &rerun::LineStrips3D::new(walls).with_colors([gray]).with_radii([0.004]),
        )?;
        self.rec.log_static(
            "world/scene/obstacle",
            &rerun::Ellipsoids3D::from_centers_and_half_sizes(
                [p3(&s.obstacle)],
                [[s.obstacle_cost_radius as f32, s.obstacle_cost_radius as f32, 0.0]],
            )
            .with_colors([rerun::Color::from_rgb(200, 60, 60)]),
        )?;
        // The zone's boundary gᵀp = c over the scene's x range.
        let (g, c) = (s.zone.g, s.zone.c);
        let (x0, x1) = (-0.3, 1.0);
        let line = if g[1].abs() > 1e-9 {
            vec![[x0, (c - g[0] * x0) / g[1]], [x1, (c - g[0] * x1) / g[1]]]
        } else {
            vec![[c / g[0], -0.2], [c / g[0], 1.0]]
        };
        self.rec.log_static(
            "world/scene/zone_boundary",
            &rerun::LineStrips3D::new([line.iter().map(|p| p3(p)).collect::<Vec<_>>()])
                .with_colors([rerun::Color::from_rgb(230, 140, 20)])
                .with_labels([format!(
                    "restricted zone g·p < {c:.3}, steps {}–{}",
                    s.zone.first, s.zone.last
                )]),
        )?;
        let cov = [s.sigma_g[0], s.sigma_g[1], 0.0, s.sigma_g[2], s.sigma_g[3], 0.0, 0.0, 0.0, 0.0];
        self.log_target([s.mu_g[0], s.mu_g[1], 0.0], &cov, true)
    }

    /// Logs the insertion's port in its own frame (the frame of the agents' insertion poses).
    /// Each episode then adds the true port's opening where it was relative to the estimate.
    pub fn log_insertion_scene(&mut self, s: &InsertionScene) -> Result<(), rerun::RecordingStreamError> {
        let gray = rerun::Color::from_rgb(120, 120, 120);
        let o = [0.0; 3];
        let (z_chamfer, z_face) = (s.seat_depth - s.chamfer, s.seat_depth);
        let [bx, by] = s.pocket_half_bottom;
        let [fx, fy] = s.pocket_half_face;
        let mut strips =
            vec![rectangle(bx, by, 0.0, o), rectangle(bx, by, z_chamfer, o), rectangle(fx, fy, z_face, o)];
        // The four corners' edges: bottom → chamfer start → face.
        for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            strips.push(vec![
                p3(&[sx * bx, sy * by, 0.0]),
                p3(&[sx * bx, sy * by, z_chamfer]),
                p3(&[sx * fx, sy * fy, z_face]),
            ]);
        }
        self.rec.log_static(
            "world/scene/port/pocket",
            &rerun::LineStrips3D::new(strips).with_colors([gray]).with_radii([0.0001]).with_labels([
                format!(
                    "pocket: clearance {:.2} mm, chamfer {:.1} mm, depth {:.0} mm",
                    s.clearance * 1e3,
                    s.chamfer * 1e3,
                    s.seat_depth * 1e3
                ),
            ]),
        )?;
        self.rec.log_static(
            "world/scene/port/face",
            &rerun::LineStrips3D::new([rectangle(s.block_half, s.block_half, z_face, o)])
                .with_colors([gray])
                .with_radii([0.0002]),
        )?;
        self.insertion = Some(s.clone());
        Ok(())
    }

    /// Radius of the target's points (m): the 2-D scene is metres wide, the insertion's pocket
    /// millimetres.
    fn target_radius(&self) -> f32 {
        if self.insertion.is_some() {
            2e-4
        } else {
            0.006
        }
    }

    fn log_target(
        &mut self,
        position: [f64; 3],
        cov: &[f64; 9],
        as_static: bool,
    ) -> Result<(), rerun::RecordingStreamError> {
        let c = [p3(&position)];
        let point = rerun::Points3D::new(c)
            .with_radii([self.target_radius()])
            .with_colors([rerun::Color::from_rgb(20, 160, 60)]);
        let one = ellipsoids(c.to_vec(), &[*cov], 1.0, rerun::Color::from_rgb(20, 160, 60));
        let two = ellipsoids(c.to_vec(), &[*cov], 2.0, rerun::Color::from_rgb(120, 200, 120));
        if as_static {
            self.rec.log_static("world/target/estimate", &point)?;
            self.rec.log_static("world/target/cov_1sigma", &one)?;
            self.rec.log_static("world/target/cov_2sigma", &two)?;
        } else {
            self.rec.log("world/target/estimate", &point)?;
            self.rec.log("world/target/cov_1sigma", &one)?;
            self.rec.log("world/target/cov_2sigma", &two)?;
        }
        Ok(())
    }

    /// Logs one decoded message that arrived on `key` (`agent` from the key where it names one).
    pub fn on_message(&mut self, body: &Body) -> Result<(), rerun::RecordingStreamError> {
        self.rec.reset_time();
        let now = kgrl_protocol::now_ns();
        self.rec.set_timestamp_nanos_since_epoch("wall_time", now as i64);
        let arm = match body {
            Body::RobotModel(m) => Some(self.arms.on_model(&self.rec, m)),
            Body::RobotLinkPoses(p) => Some(self.arms.on_link_poses(&self.rec, p)),
            Body::RobotStateReport(s) => Some(self.arms.on_state(&self.rec, s, now)),
            _ => None,
        };
        if let Body::CameraImage(m) = body {
            return self.cameras.on_image(&self.rec, m);
        }
        match arm {
            Some(Err(crate::arm::ArmViewError::Rerun(e))) => return Err(e),
            Some(Err(e)) => {
                tracing::warn!("{e}");
                return Ok(());
            }
            Some(Ok(())) => return Ok(()),
            None => {}
        }
        match body {
            Body::PrimitiveSummary(p) => self.on_primitive(p),
            Body::EpisodeSummary(e) => self.on_episode(e),
            Body::AgentState(s) => self.on_state(s),
            Body::AgentStatus(s) => self.on_status(s),
            Body::LearnerMetrics(m) => self.on_metrics(m),
            Body::PoseWithCovariance(p) => self.on_estimate(p),
            _ => Ok(()),
        }
    }

    fn on_primitive(&mut self, p: &PrimitiveSummary) -> Result<(), rerun::RecordingStreamError> {
        let o = p.output_dim as usize;
        let base = format!("world/agents/{}", p.agent_id);
        let rows = |m: &kgrl_protocol::Matrix, skip: usize| -> Vec<[f32; 3]> {
            (0..m.rows as usize)
                .map(|r| p3(&m.data[r * m.cols as usize + skip..(r + 1) * m.cols as usize]))
                .collect()
        };
        let demos: Vec<Vec<[f32; 3]>> = p.demos.iter().map(|d| rows(d, 1)).collect();
        self.rec.log_static(
            format!("{base}/demos"),
            &rerun::LineStrips3D::new(demos)
                .with_colors([rerun::Color::from_unmultiplied_rgba(90, 90, 200, 110)]),
        )?;
        // One entity per GMM component (each can be hidden on its own), labelled with its weight.
        for (k, c) in p.gmm.iter().enumerate() {
            let cov = position_block(&c.covariance.data, 1 + o, 1, o);
            self.rec.log_static(
                format!("{base}/gmm_2sigma/{k}"),
                &ellipsoids(vec![p3(&c.mean[1..])], &[cov], 2.0, rerun::Color::from_rgb(150, 80, 200))
                    .with_labels([format!("GMM {k}: weight {:.2}, t = {:.2}", c.weight, c.mean[0])]),
            )?;
        }
        let mean = rows(&p.reference_mean, 0);
        self.rec.log_static(
            format!("{base}/reference/mean"),
            &rerun::LineStrips3D::new([mean.clone()]).with_colors([rerun::Color::from_rgb(150, 80, 200)]),
        )?;
        let n = p.reference_mean.rows as usize;
        let picks: Vec<usize> = (0..n).step_by(BAND_STRIDE).collect();
        let band_covs: Vec<[f64; 9]> = picks
            .iter()
            .map(|&r| position_block(&p.reference_cov.data[r * o * o..(r + 1) * o * o], o, 0, o))
            .collect();
        self.rec.log_static(
            format!("{base}/reference/band_2sigma"),
            &ellipsoids(
                picks.iter().map(|&r| mean[r]).collect(),
                &band_covs,
                2.0,
                rerun::Color::from_unmultiplied_rgba(150, 80, 200, 90),
            ),
        )?;
        let null = rows(&p.null_trajectory, 0);
        self.rec.log_static(
            format!("{base}/null_trajectory"),
            &rerun::LineStrips3D::new([null.clone()]).with_colors([rerun::Color::from_rgb(0, 0, 0)]),
        )?;
        // The exploration bound: at every BOUND_STRIDE-th step the ellipsoid S_r · unit ball of
        // the offsets |ζ| ≤ 1 can reach (half-axes = singular values of S_r, axes = its left
        // singular vectors: the ellipsoid of the "covariance" S_r S_rᵀ with k = 1).
        let h = p.exploration_bound.rows as usize;
        let steps: Vec<usize> = (0..h.min(null.len())).step_by(BOUND_STRIDE).collect();
        let maps: Vec<[f64; 9]> = steps
            .iter()
            .map(|&r| {
                let s_r = &p.exploration_map.data[r * o * o..(r + 1) * o * o];
                let mut sst = vec![0.0; o * o];
                for i in 0..o {
                    for j in 0..o {
                        sst[i * o + j] = (0..o).map(|k| s_r[i * o + k] * s_r[j * o + k]).sum();
                    }
                }
                position_block(&sst, o, 0, o)
            })
            .collect();
        self.rec.log_static(
            format!("{base}/exploration_bound"),
            &ellipsoids(
                steps.iter().map(|&r| null[r]).collect(),
                &maps,
                1.0,
                rerun::Color::from_unmultiplied_rgba(230, 140, 20, 120),
            ),
        )?;
        self.agents.entry(p.agent_id.clone()).or_default().t_s = Some(p.t_s);
        self.logged.primitives += 1;
        Ok(())
    }

    fn on_state(&mut self, s: &AgentState) -> Result<(), rerun::RecordingStreamError> {
        let view = self.agents.entry(s.agent_id.clone()).or_default();
        if view.episode != Some(s.episode_id) {
            Self::finish_episode(&self.rec, &s.agent_id, view)?;
            view.episode = Some(s.episode_id);
        }
        let p = p3(&s.pose);
        match view.t_s {
            Some(t) if s.step > t => {
                if view.after.is_empty() {
                    if let Some(last) = view.before.last() {
                        view.after.push(*last);
                    }
                }
                view.after.push(p);
            }
            _ => view.before.push(p),
        }
        if let (Some(w), true) = (s.wrench, s.pose.len() >= 3) {
            let f = [w[0] as f32, w[1] as f32, w[2] as f32].map(|v| v * FORCE_SCALE_M_PER_N);
            let t = [w[3] as f32, w[4] as f32, w[5] as f32].map(|v| v * TORQUE_SCALE_M_PER_NM);
            let magnitude = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
            self.rec.set_time_sequence("episode", s.episode_id as i64);
            self.rec.log(
                format!("world/agents/{}/wrench/force", s.agent_id),
                &rerun::Arrows3D::from_vectors([f])
                    .with_origins([p])
                    .with_colors([rerun::Color::from_rgb(220, 30, 30)])
                    .with_labels([format!("{magnitude:.1} N")]),
            )?;
            self.rec.log(
                format!("world/agents/{}/wrench/torque", s.agent_id),
                &rerun::Arrows3D::from_vectors([t])
                    .with_origins([p])
                    .with_colors([rerun::Color::from_rgb(30, 160, 220)]),
            )?;
        }
        view.since_logged += 1;
        self.logged.states += 1;
        if view.since_logged >= LIVE_STRIDE {
            view.since_logged = 0;
            self.rec.set_time_sequence("episode", s.episode_id as i64);
            Self::log_current(&self.rec, &s.agent_id, view)?;
        }
        Ok(())
    }

    fn log_current(
        rec: &RecordingStream,
        agent: &str,
        view: &AgentView,
    ) -> Result<(), rerun::RecordingStreamError> {
        let base = format!("world/agents/{agent}/episode");
        rec.log(
            format!("{base}/before_ts"),
            &rerun::LineStrips3D::new([view.before.clone()])
                .with_colors([rerun::Color::from_rgb(30, 110, 230)]),
        )?;
        rec.log(
            format!("{base}/after_ts"),
            &rerun::LineStrips3D::new([view.after.clone()])
                .with_colors([rerun::Color::from_rgb(240, 120, 0)]),
        )?;
        Ok(())
    }

    /// Moves the current trajectory to the faded recent ones.
    fn finish_episode(
        rec: &RecordingStream,
        agent: &str,
        view: &mut AgentView,
    ) -> Result<(), rerun::RecordingStreamError> {
        if view.before.is_empty() {
            return Ok(());
        }
        Self::log_current(rec, agent, view)?;
        let mut whole = std::mem::take(&mut view.before);
        whole.extend(view.after.drain(..).skip(1));
        if view.recent.len() >= RECENT_EPISODES {
            view.recent.pop_back();
        }
        view.recent.push_front(whole);
        for (k, strip) in view.recent.iter().enumerate() {
            let alpha = (160.0 * (1.0 - k as f32 / RECENT_EPISODES as f32)) as u8 + 20;
            rec.log(
                format!("world/agents/{agent}/recent/{k}"),
                &rerun::LineStrips3D::new([strip.clone()])
                    .with_colors([rerun::Color::from_unmultiplied_rgba(60, 60, 60, alpha)]),
            )?;
        }
        view.since_logged = 0;
        Ok(())
    }

    fn on_episode(&mut self, e: &EpisodeSummary) -> Result<(), rerun::RecordingStreamError> {
        let view = self.agents.entry(e.agent_id.clone()).or_default();
        if view.episode == Some(e.episode_id) {
            Self::finish_episode(&self.rec, &e.agent_id, view)?;
        }
        view.successes.push_back(e.success);
        if view.successes.len() > SUCCESS_WINDOW {
            view.successes.pop_front();
        }
        let ma = view.successes.iter().filter(|&&s| s).count() as f64 / view.successes.len() as f64;
        self.rec.set_time_sequence("episode", e.episode_id as i64);
        let base = format!("curves/{}", e.agent_id);
        for (name, v) in [
            ("return", e.episode_return),
            ("success", e.success as u8 as f64),
            ("success_ma", ma),
            ("length", e.length as f64),
            ("terms/action", e.action_cost),
            ("terms/obstacle", e.obstacle_cost),
            ("terms/force", e.force_cost),
            ("terms/terminal", e.terminal_reward),
        ] {
            self.rec.log(format!("{base}/{name}"), &rerun::Scalars::single(v))?;
        }
        if let Some(t) = &e.true_target {
            if self.true_goals.len() >= TRUE_GOALS_KEPT {
                self.true_goals.remove(0);
            }
            match (&self.insertion, e.target_estimate.len() >= 3 && t.len() >= 3) {
                // The insertion draws in the estimated port frame: the truth's offset from the
                // estimate there, and the true port's opening around it.
                (Some(scene), true) => {
                    let d = [
                        t[0] - e.target_estimate[0],
                        t[1] - e.target_estimate[1],
                        t[2] - e.target_estimate[2],
                    ];
                    let offset = scene.world_to_port(d);
                    self.port_origin =
                        Some([e.target_estimate[0], e.target_estimate[1], e.target_estimate[2]]);
                    self.true_goals.push(p3(&offset));
                    let [fx, fy] = scene.pocket_half_face;
                    self.rec.log(
                        "world/scene/port/true",
                        &rerun::LineStrips3D::new([rectangle(fx, fy, scene.seat_depth, offset)])
                            .with_colors([rerun::Color::from_rgb(20, 160, 60)])
                            .with_labels([format!(
                                "true port, episode {}: {:+.2} / {:+.2} / {:+.2} mm",
                                e.episode_id,
                                offset[0] * 1e3,
                                offset[1] * 1e3,
                                offset[2] * 1e3
                            )]),
                    )?;
                }
                _ => self.true_goals.push(p3(t)),
            }
            self.rec.log(
                "world/target/true_goals",
                &rerun::Points3D::new(self.true_goals.clone())
                    .with_radii([self.target_radius() / 2.0])
                    .with_colors([rerun::Color::from_rgb(20, 120, 40)]),
            )?;
        }
        self.logged.episodes += 1;
        Ok(())
    }

    fn on_status(&mut self, s: &AgentStatus) -> Result<(), rerun::RecordingStreamError> {
        let base = format!("status/{}", s.agent_id);
        let link = matches!(s.learner_link, LinkState::Connected) as u8 as f64;
        for (name, v) in [
            ("loop_rate_hz", s.loop_rate_hz),
            ("deadline_misses", s.deadline_misses as f64),
            ("weight_version", s.weight_version as f64),
            ("learner_link", link),
            ("corrected_actions", s.corrected_actions as f64),
        ] {
            self.rec.log(format!("{base}/{name}"), &rerun::Scalars::single(v))?;
        }
        self.logged.statuses += 1;
        Ok(())
    }

    fn on_metrics(&mut self, m: &LearnerMetrics) -> Result<(), rerun::RecordingStreamError> {
        let fill = if m.buffer_capacity > 0 { m.buffer_len as f64 / m.buffer_capacity as f64 } else { 0.0 };
        for (name, v) in [
            ("updates_per_s", m.updates_per_s),
            ("critic_loss", m.critic_loss),
            ("actor_loss", m.actor_loss),
            ("ent_coef", m.ent_coef),
            ("buffer_fill", fill),
            ("policy_version", m.policy_version as f64),
        ] {
            self.rec.log(format!("learner/{name}"), &rerun::Scalars::single(v))?;
        }
        self.logged.metrics += 1;
        Ok(())
    }

    fn on_estimate(&mut self, p: &PoseWithCovariance) -> Result<(), rerun::RecordingStreamError> {
        let cov = position_block(&p.covariance, 6, 0, 3);
        if !self.have_estimate {
            tracing::info!("target estimates from camera `{}` replace the scene's μ_g, Σ_g", p.camera_id);
            self.have_estimate = true;
        }
        match &self.insertion {
            // The insertion's scene is drawn in the port frame: so is the estimate, relative to
            // the estimate the newest episode ran with (raw, before any bias correction the
            // agent applies, so an estimator's bias shows as an offset from the origin).
            Some(scene) => {
                let origin = *self.port_origin.get_or_insert(p.position);
                let (position, cov) = scene.estimate_in_port_frame(p.position, &cov, origin);
                self.log_target(position, &cov, false)?;
            }
            None => self.log_target(p.position, &cov, false)?,
        }
        self.logged.estimates += 1;
        Ok(())
    }
}

/// The default layout: the scene in 3-D on the left; episode curves, learner and agent health on
/// the right. With `insertion`, the scene's column has a second 3-D view under the first: a
/// close-up of the pocket (without the block face), the estimates with their ellipsoids and the
/// true ports; only those entities, so that the view's camera fits the millimetres around the
/// pocket, not the demonstrations' centimetres.
///
/// With `arm`, the column starts with a third 3-D view, `/arm`: the robot controllers' links in
/// the robot's base frame ([`crate::arm`]). With `cameras`, above all a 3-D view `/camera` (each
/// camera's image in its frustum, placed by `robot_T_camera`, its detections' axes and
/// covariances, [`crate::camera`]) beside a 2-D view of each camera named (its image with the
/// points and projected axes); `viz` sends the layout again when it hears a new camera.
pub fn blueprint(insertion: bool, arm: bool, cameras: Option<&[String]>) -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{Blueprint, Horizontal, Spatial2DView, Spatial3DView, TimeSeriesView, Vertical};
    let mut views: Vec<rerun::blueprint::ContainerLike> = Vec::new();
    if let Some(ids) = cameras {
        let mut row: Vec<rerun::blueprint::ContainerLike> =
            vec![Spatial3DView::new("cameras").with_origin("/camera").into()];
        for id in ids {
            row.push(
                Spatial2DView::new(format!("camera {id}")).with_origin(format!("/camera/{id}/image")).into(),
            );
        }
        views.push(Horizontal::new(row).into());
    }
    if arm {
        views.push(Spatial3DView::new("arm").with_origin("/arm").into());
    }
    views.push(Spatial3DView::new("scene").with_origin("/world").into());
    if insertion {
        let port = Spatial3DView::new("port: estimates, true ports").with_origin("/world").with_contents([
            "+ /world/scene/port/pocket",
            "+ /world/scene/port/true",
            "+ /world/target/**",
        ]);
        views.push(port.into());
    }
    let left: rerun::blueprint::ContainerLike = match views.len() {
        1 => views.pop().expect("one view"),
        _ => Vertical::new(views).into(),
    };
    Blueprint::new(Horizontal::new([
        left,
        Vertical::new([
            TimeSeriesView::new("episodes").with_origin("/curves").into(),
            TimeSeriesView::new("learner").with_origin("/learner").into(),
            TimeSeriesView::new("agent health").with_origin("/status").into(),
        ])
        .into(),
    ]))
}

#[cfg(test)]
mod tests {
    use super::InsertionScene;

    fn scene_json(q: [f64; 4], chamfer: f64) -> String {
        format!(
            r#"{{"plug_half_x": 0.004, "plug_half_y": 0.00585, "plug_length": 0.02, "clearance": 0.0003,
                "chamfer": {chamfer}, "seat_depth": 0.012, "block_half": 0.03,
                "pocket_half_bottom": [0.00415, 0.006], "pocket_half_face": [0.00535, 0.0072],
                "collision_force_n": 40.0,
                "success_depth": 0.0005, "success_lateral": 0.001, "port_rotation_xyzw": {q:?}}}"#
        )
    }

    #[test]
    fn world_offsets_are_rotated_into_the_port_frame() {
        // The port turned +90° about the world z: its x is the world y, its y the world −x.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let s = InsertionScene::from_json(&scene_json([0.0, 0.0, h, h], 0.0012)).unwrap();
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(close(s.world_to_port([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0]));
        assert!(close(s.world_to_port([1.0, 0.0, 0.0]), [0.0, -1.0, 0.0]));
        assert!(close(s.world_to_port([0.0, 0.0, 2.0]), [0.0, 0.0, 2.0]));
        // The identity leaves every offset alone.
        let id = InsertionScene::from_json(&scene_json([0.0, 0.0, 0.0, 1.0], 0.0012)).unwrap();
        assert!(close(id.world_to_port([0.3, -0.2, 0.1]), [0.3, -0.2, 0.1]));
    }

    #[test]
    fn estimates_and_their_covariances_are_rotated_into_the_port_frame() {
        // The port turned +90° about the world z: its x is the world y, its y the world −x.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let s = InsertionScene::from_json(&scene_json([0.0, 0.0, h, h], 0.0012)).unwrap();
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        // σ² = 1, 4, 9 along the world x, y, z, and a world x–z correlation of 0.5.
        let world = [1.0, 0.0, 0.5, 0.0, 4.0, 0.0, 0.5, 0.0, 9.0];
        let (p, c) = s.estimate_in_port_frame([1.2, 2.001, 3.0], &world, [1.2, 2.0, 3.0]);
        assert!(close(&p, &[0.001, 0.0, 0.0]), "{p:?}");
        // Port x (world y): 4; port y (world −x): 1; port z: 9; port y–z: −0.5.
        assert!(close(&c, &[4.0, 0.0, 0.0, 0.0, 1.0, -0.5, 0.0, -0.5, 9.0]), "{c:?}");
        // Still symmetric, with the trace and determinant of the world covariance.
        let det = |m: &[f64; 9]| {
            m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6])
                + m[2] * (m[3] * m[7] - m[4] * m[6])
        };
        assert!((det(&c) - det(&world)).abs() < 1e-12 && (c[0] + c[4] + c[8] - 14.0).abs() < 1e-12);
        // The identity rotation only shifts the position.
        let id = InsertionScene::from_json(&scene_json([0.0, 0.0, 0.0, 1.0], 0.0012)).unwrap();
        let (p, c) = id.estimate_in_port_frame([0.5, 0.5, 0.5], &world, [0.4, 0.6, 0.5]);
        assert!(close(&p, &[0.1, -0.1, 0.0]) && close(&c, &world), "{p:?} {c:?}");
    }

    #[test]
    fn bad_insertion_scenes_are_named() {
        let err = |text: &str| InsertionScene::from_json(text).unwrap_err().to_string();
        assert!(err(&scene_json([0.0, 0.0, 0.5, 0.5], 0.0012)).contains("unit quaternion"));
        assert!(err(&scene_json([0.0, 0.0, 0.0, 1.0], 0.02)).contains("chamfer"));
        assert!(err(&scene_json([0.0, 0.0, 0.0, 1.0], -1.0)).contains("chamfer must be ≥ 0"));
        assert!(
            err(&scene_json([0.0, 0.0, 0.0, 1.0], 0.0012).replace("0.012", "-0.012")).contains("seat_depth")
        );
        let narrow =
            scene_json([0.0, 0.0, 0.0, 1.0], 0.0012).replace("[0.00415, 0.006]", "[0.00415, -0.006]");
        assert!(err(&narrow).contains("pocket_half_bottom"));
        assert!(err("{}").contains("insertion scene JSON"));
    }
}
