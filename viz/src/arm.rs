//! [`ArmView`]: a robot controller's links in Rerun, under `arm/<robot>/` (its own 3-D view, the
//! robot's base frame, `z` up).
//!
//! | entity | archetype | from |
//! |---|---|---|
//! | `arm/<robot>/links/<link>` | `Transform3D` (`world_T_link`) per message, `TransformAxes3D` (static, 3 cm) | `RobotLinkPoses` |
//! | `arm/<robot>/links/<link>/visual_<k>` | static `Transform3D` (the visual in its link) and `Mesh3D` (with vertex normals), `Boxes3D`, `Ellipsoids3D`, `Cylinders3D` or `Capsules3D` | `RobotModel` (queried once per robot) |
//! | `arm/<robot>/tool` | `Transform3D` of the reported 6-D pose (the plug's tip) | `RobotStateReport` |
//! | `arm/<robot>/tool/force`, `…/tool/torque` | `Arrows3D` in the tool frame: force × [`FORCE_SCALE_M_PER_N`], torque × [`TORQUE_SCALE_M_PER_NM`] | `RobotStateReport.wrench` |
//!
//! State reports come at the controller's rate (hundreds per second); at most one per
//! [`TOOL_LOG_PERIOD_NS`] of wall time is logged per robot.

use std::collections::BTreeMap;

use kgrl_protocol::{LinkVisual, RobotLinkPoses, RobotModel, RobotStateReport, VisualShape};
use rerun::RecordingStream;

use crate::scene::{FORCE_SCALE_M_PER_N, TORQUE_SCALE_M_PER_NM};

/// Each robot's tool pose and wrench are logged at most this often (ns of wall time: 30 Hz).
pub const TOOL_LOG_PERIOD_NS: u64 = 33_000_000;
/// Length of the link frames' axes (m).
pub const LINK_AXIS_LENGTH_M: f32 = 0.03;

/// What went wrong with one robot's message (logged as a warning; nothing else stops).
#[derive(Debug, thiserror::Error)]
pub enum ArmViewError {
    #[error("robot `{robot}`: {found} link poses for a model of {expected} links")]
    LinkCount { robot: String, expected: usize, found: usize },
    #[error(transparent)]
    Rerun(#[from] rerun::RecordingStreamError),
}

#[derive(Debug, Default)]
struct Robot {
    /// The model's link names, in its order (`None`: no model received yet).
    links: Option<Vec<String>>,
    last_tool_ns: Option<u64>,
}

/// Counts of what was logged.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct ArmLogged {
    pub models: u64,
    pub link_poses: u64,
    pub tool_poses: u64,
}

/// The robots' links in Rerun (see the module docs).
#[derive(Debug, Default)]
pub struct ArmView {
    robots: BTreeMap<String, Robot>,
    coordinates_logged: bool,
    pub logged: ArmLogged,
}

/// `[0, 1]` RGBA as 8-bit sRGB.
fn rgba8(c: [f32; 4]) -> rerun::datatypes::Rgba32 {
    let b = c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
    rerun::datatypes::Rgba32::from_unmultiplied_rgba(b[0], b[1], b[2], b[3])
}

/// The pose `[x y z qx qy qz qw]` as a Rerun transform.
fn transform(p: &[f64; 7]) -> rerun::Transform3D {
    rerun::Transform3D::from_translation([p[0] as f32, p[1] as f32, p[2] as f32])
        .with_quaternion(rerun::Quaternion::from_xyzw([p[3] as f32, p[4] as f32, p[5] as f32, p[6] as f32]))
}

/// Per-vertex normals: the area-weighted sum of the faces' normals around each vertex (a
/// vertex of no triangle, or of only degenerate ones, gets `+z`).
pub fn vertex_normals(vertices: &[[f32; 3]], triangles: &[[u32; 3]]) -> Vec<[f32; 3]> {
    let mut n = vec![[0.0f32; 3]; vertices.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| vertices[i as usize]);
        let (u, v) = ([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]]);
        // |u × v| is twice the triangle's area: the sum weighs each face by its area.
        let f = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        for &i in t {
            for (acc, fk) in n[i as usize].iter_mut().zip(f) {
                *acc += fk;
            }
        }
    }
    for v in &mut n {
        let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        *v = if len > 0.0 && len.is_finite() { v.map(|x| x / len) } else { [0.0, 0.0, 1.0] };
    }
    n
}

/// The rotation `R = R_z(a_z) R_y(a_y) R_x(a_x)` of a 6-D pose `[x y z a_z a_y a_x]` as a
/// quaternion `[x y z w]`.
pub fn zyx_quaternion(a_z: f64, a_y: f64, a_x: f64) -> [f64; 4] {
    let (sz, cz) = (0.5 * a_z).sin_cos();
    let (sy, cy) = (0.5 * a_y).sin_cos();
    let (sx, cx) = (0.5 * a_x).sin_cos();
    [
        sx * cy * cz - cx * sy * sz,
        cx * sy * cz + sx * cy * sz,
        cx * cy * sz - sx * sy * cz,
        cx * cy * cz + sx * sy * sz,
    ]
}

fn log_visual(rec: &RecordingStream, path: &str, v: &LinkVisual) -> Result<(), rerun::RecordingStreamError> {
    rec.log_static(path, &transform(&v.pose_in_link))?;
    let color = rgba8(v.rgba);
    let solid = rerun::FillMode::Solid;
    match &v.shape {
        VisualShape::Mesh { vertices, triangles } => rec.log_static(
            path,
            &rerun::Mesh3D::new(vertices.iter().copied())
                .with_triangle_indices(triangles.iter().copied())
                .with_vertex_normals(vertex_normals(vertices, triangles))
                .with_albedo_factor(color),
        ),
        VisualShape::Box { half_extents } => rec.log_static(
            path,
            &rerun::Boxes3D::from_half_sizes([half_extents.map(|h| h as f32)])
                .with_colors([color])
                .with_fill_mode(solid),
        ),
        VisualShape::Ellipsoid { semi_axes } => rec.log_static(
            path,
            &rerun::Ellipsoids3D::from_half_sizes([semi_axes.map(|h| h as f32)])
                .with_colors([color])
                .with_fill_mode(solid),
        ),
        VisualShape::Cylinder { radius, half_length } => rec.log_static(
            path,
            &rerun::Cylinders3D::from_lengths_and_radii([2.0 * *half_length as f32], [*radius as f32])
                .with_colors([color])
                .with_fill_mode(solid),
        ),
        // Rerun's capsule runs from its origin along +z; MuJoCo's is centred on it.
        VisualShape::Capsule { radius, half_length } => rec.log_static(
            path,
            &rerun::Capsules3D::from_lengths_and_radii([2.0 * *half_length as f32], [*radius as f32])
                .with_translations([[0.0, 0.0, -*half_length as f32]])
                .with_colors([color])
                .with_fill_mode(solid),
        ),
    }
}

impl ArmView {
    /// Whether `robot`'s model was logged.
    pub fn knows_model(&self, robot: &str) -> bool {
        self.robots.get(robot).is_some_and(|r| r.links.is_some())
    }

    fn coordinates(&mut self, rec: &RecordingStream) -> Result<(), rerun::RecordingStreamError> {
        if !self.coordinates_logged {
            rec.log_static("arm", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
            self.coordinates_logged = true;
        }
        Ok(())
    }

    /// Logs a robot's links and their shapes (static). A second model of the same robot (a
    /// restarted controller) replaces the link list the poses are matched against.
    pub fn on_model(&mut self, rec: &RecordingStream, m: &RobotModel) -> Result<(), ArmViewError> {
        self.coordinates(rec)?;
        for link in &m.links {
            let base = format!("arm/{}/links/{}", m.robot_id, link.name);
            rec.log_static(base.as_str(), &rerun::TransformAxes3D::new(LINK_AXIS_LENGTH_M))?;
            for (k, v) in link.visuals.iter().enumerate() {
                log_visual(rec, &format!("{base}/visual_{k}"), v)?;
            }
        }
        self.robots.entry(m.robot_id.clone()).or_default().links =
            Some(m.links.iter().map(|l| l.name.clone()).collect());
        self.logged.models += 1;
        Ok(())
    }

    /// Moves a robot's links; poses of a robot whose model has not arrived are dropped.
    pub fn on_link_poses(&mut self, rec: &RecordingStream, p: &RobotLinkPoses) -> Result<(), ArmViewError> {
        let Some(links) = self.robots.get(&p.robot_id).and_then(|r| r.links.as_ref()) else {
            return Ok(());
        };
        if links.len() != p.poses.len() {
            return Err(ArmViewError::LinkCount {
                robot: p.robot_id.clone(),
                expected: links.len(),
                found: p.poses.len(),
            });
        }
        for (name, pose) in links.iter().zip(&p.poses) {
            rec.log(format!("arm/{}/links/{name}", p.robot_id), &transform(pose))?;
        }
        self.logged.link_poses += 1;
        Ok(())
    }

    /// Logs the tool's pose and the measured wrench (in the tool frame), at most once per
    /// [`TOOL_LOG_PERIOD_NS`] per robot; `now_ns` is the wall clock.
    pub fn on_state(
        &mut self,
        rec: &RecordingStream,
        s: &RobotStateReport,
        now_ns: u64,
    ) -> Result<(), ArmViewError> {
        // Hundreds of reports a second: the robot's id is copied only the first time.
        if !self.robots.contains_key(&s.robot_id) {
            self.robots.insert(s.robot_id.clone(), Robot::default());
        }
        let robot = self.robots.get_mut(&s.robot_id).expect("inserted above");
        if robot.last_tool_ns.is_some_and(|t| now_ns.saturating_sub(t) < TOOL_LOG_PERIOD_NS) {
            return Ok(());
        }
        robot.last_tool_ns = Some(now_ns);
        self.coordinates(rec)?;
        let p = &s.pose;
        let q = match p.len() {
            6 => zyx_quaternion(p[3], p[4], p[5]),
            _ => [0.0, 0.0, 0.0, 1.0],
        };
        let xyz = [0, 1, 2].map(|i| p.get(i).copied().unwrap_or(0.0));
        let base = format!("arm/{}/tool", s.robot_id);
        rec.log(base.as_str(), &transform(&[xyz[0], xyz[1], xyz[2], q[0], q[1], q[2], q[3]]))?;
        if let Some(w) = s.wrench {
            let magnitude = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
            rec.log(
                format!("{base}/force"),
                &rerun::Arrows3D::from_vectors([[w[0], w[1], w[2]].map(|v| v as f32 * FORCE_SCALE_M_PER_N)])
                    .with_colors([rerun::Color::from_rgb(220, 30, 30)])
                    .with_labels([format!("{magnitude:.1} N")]),
            )?;
            rec.log(
                format!("{base}/torque"),
                &rerun::Arrows3D::from_vectors(
                    [[w[3], w[4], w[5]].map(|v| v as f32 * TORQUE_SCALE_M_PER_NM)],
                )
                .with_colors([rerun::Color::from_rgb(30, 160, 220)]),
            )?;
        }
        self.logged.tool_poses += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::{vertex_normals, zyx_quaternion};

    /// `q v q*` for a unit quaternion `[x y z w]`.
    fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
        let (u, w) = ([q[0], q[1], q[2]], q[3]);
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
        };
        let t = cross(u, v).map(|x| 2.0 * x);
        let c = cross(u, t);
        [0, 1, 2].map(|i| v[i] + w * t[i] + c[i])
    }

    #[test]
    fn a_six_d_pose_rotates_as_r_z_r_y_r_x() {
        let (az, ay, ax) = (0.3f64, -0.4f64, 1.1f64);
        let rz = [[az.cos(), -az.sin(), 0.0], [az.sin(), az.cos(), 0.0], [0.0, 0.0, 1.0]];
        let ry = [[ay.cos(), 0.0, ay.sin()], [0.0, 1.0, 0.0], [-ay.sin(), 0.0, ay.cos()]];
        let rx = [[1.0, 0.0, 0.0], [0.0, ax.cos(), -ax.sin()], [0.0, ax.sin(), ax.cos()]];
        let mul = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| -> [[f64; 3]; 3] {
            std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
        };
        let r = mul(mul(rz, ry), rx);
        let q = zyx_quaternion(az, ay, ax);
        assert!((q.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-12);
        for (j, e) in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]].into_iter().enumerate() {
            let got = rotate(q, e);
            assert!(
                got.iter().zip(&r).all(|(g, row)| (g - row[j]).abs() < 1e-12),
                "column {j}: {got:?} vs R {r:?}"
            );
        }
        // A quarter turn about z takes x to y.
        let y = rotate(zyx_quaternion(std::f64::consts::FRAC_PI_2, 0.0, 0.0), [1.0, 0.0, 0.0]);
        assert!((y[0]).abs() < 1e-12 && (y[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn vertex_normals_of_a_tetrahedron_corner_point_out_and_are_unit() {
        // The corner at the origin of the unit tetrahedron, faces wound outward.
        let v = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [5.0, 5.0, 5.0]];
        let t = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
        let n = vertex_normals(&v, &t);
        let s = -1.0 / 3f32.sqrt();
        assert!(n[0].iter().all(|c| (c - s).abs() < 1e-6), "{:?}", n[0]);
        for m in &n {
            assert!(((m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt() - 1.0).abs() < 1e-6);
        }
        // A vertex of no triangle gets +z rather than NaN.
        assert_eq!(n[4], [0.0, 0.0, 1.0]);
    }
}
