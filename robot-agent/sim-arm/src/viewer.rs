//! [`ViewerModel`]: what a viewer draws of the scene — the links (MuJoCo bodies) with their
//! visual geoms as a [`RobotModel`], and each tick's [`RobotLinkPoses`].
//!
//! The geoms drawn are those MuJoCo's own viewer shows by default, groups 0–2: the Panda's
//! visual meshes (Menagerie puts them in group 2 and its convex collision meshes in group 3), the
//! gripper, the plug and the port's boxes. Planes and height fields (the floor) are left out; a
//! viewer draws its own ground. Poses are in the world (the robot's base) frame, m, quaternions
//! `[x y z w]`.

use kgrl_protocol::{LinkVisual, RobotLink, RobotLinkPoses, RobotModel, VisualShape};
use mujoco_rs::prelude::*;

use crate::arm::PandaArm;

/// The highest geom group drawn (MuJoCo's viewer shows groups 0, 1, 2 by default).
pub const MAX_VISUAL_GROUP: i32 = 2;

/// The bodies a viewer draws, in the model's order, and their model.
#[derive(Debug, Clone)]
pub struct ViewerModel {
    bodies: Vec<usize>,
    /// MuJoCo's geom id of each visual, per link, in the model's order.
    pub geoms: Vec<Vec<usize>>,
    pub model: RobotModel,
    /// Geoms of the drawn groups left out (planes, height fields, signed-distance fields).
    pub skipped_geoms: usize,
}

/// A MuJoCo name as a key chunk: characters a Zenoh key or a Rerun path cannot hold become `_`.
fn link_name(name: Option<&str>, id: usize) -> String {
    match name.filter(|n| !n.is_empty()) {
        Some(n) => {
            n.chars().map(|c| if c.is_ascii_alphanumeric() || "_-.".contains(c) { c } else { '_' }).collect()
        }
        None => format!("body{id}"),
    }
}

/// MuJoCo's `[w x y z]` as `[x y z w]`.
fn xyzw(q: &[f64; 4]) -> [f64; 4] {
    [q[1], q[2], q[3], q[0]]
}

impl ViewerModel {
    /// The model of `arm`'s scene under `robot_id`.
    pub fn new(arm: &PandaArm, robot_id: &str) -> Self {
        let m = arm.model();
        let mut links: Vec<(usize, RobotLink, Vec<usize>)> = Vec::new();
        let mut skipped_geoms = 0;
        for g in 0..m.ffi().ngeom as usize {
            if m.geom_group()[g] > MAX_VISUAL_GROUP {
                continue;
            }
            let size = m.geom_size()[g];
            let shape = match m.geom_type()[g] {
                MjtGeomBase::mjGEOM_BOX => VisualShape::Box { half_extents: size },
                MjtGeomBase::mjGEOM_SPHERE => VisualShape::Ellipsoid { semi_axes: [size[0]; 3] },
                MjtGeomBase::mjGEOM_ELLIPSOID => VisualShape::Ellipsoid { semi_axes: size },
                MjtGeomBase::mjGEOM_CYLINDER => {
                    VisualShape::Cylinder { radius: size[0], half_length: size[1] }
                }
                MjtGeomBase::mjGEOM_CAPSULE => VisualShape::Capsule { radius: size[0], half_length: size[1] },
                MjtGeomBase::mjGEOM_MESH => {
                    let mesh = m.geom_dataid()[g] as usize;
                    let (v0, nv) = (m.mesh_vertadr()[mesh] as usize, m.mesh_vertnum()[mesh] as usize);
                    let (f0, nf) = (m.mesh_faceadr()[mesh] as usize, m.mesh_facenum()[mesh] as usize);
                    VisualShape::Mesh {
                        vertices: m.mesh_vert()[v0..v0 + nv].to_vec(),
                        // MuJoCo's face indices count from the mesh's first vertex.
                        triangles: m.mesh_face()[f0..f0 + nf].iter().map(|t| t.map(|i| i as u32)).collect(),
                    }
                }
                _ => {
                    skipped_geoms += 1;
                    continue;
                }
            };
            let mat = m.geom_matid()[g];
            let rgba = if mat >= 0 { m.mat_rgba()[mat as usize] } else { m.geom_rgba()[g] }
                .map(|c| c.clamp(0.0, 1.0));
            let [x, y, z] = m.geom_pos()[g];
            let [qx, qy, qz, qw] = xyzw(&m.geom_quat()[g]);
            let visual = LinkVisual { pose_in_link: [x, y, z, qx, qy, qz, qw], rgba, shape };
            let body = m.geom_bodyid()[g] as usize;
            match links.iter_mut().find(|(b, _, _)| *b == body) {
                Some((_, link, geoms)) => {
                    link.visuals.push(visual);
                    geoms.push(g);
                }
                None => {
                    let name = link_name(m.id_to_name(MjtObjBase::mjOBJ_BODY, body), body);
                    links.push((body, RobotLink { name, visuals: vec![visual] }, vec![g]));
                }
            }
        }
        links.sort_by_key(|(b, _, _)| *b);
        // Two MuJoCo names that sanitise alike get the body id appended.
        for i in 0..links.len() {
            if links[..i].iter().any(|(_, l, _)| l.name == links[i].1.name) {
                links[i].1.name = format!("{}_{}", links[i].1.name, links[i].0);
            }
        }
        let (mut bodies, mut model_links, mut geoms) = (Vec::new(), Vec::new(), Vec::new());
        for (b, l, g) in links {
            bodies.push(b);
            model_links.push(l);
            geoms.push(g);
        }
        let model = RobotModel { robot_id: robot_id.to_string(), links: model_links };
        Self { bodies, geoms, model, skipped_geoms }
    }

    /// Number of links.
    pub fn links(&self) -> usize {
        self.bodies.len()
    }

    /// Writes the links' current poses (after `begin_tick`, `reset` or `forward`) into `out`,
    /// reusing its storage: `out.poses` holds one pose per link of the model, in its order.
    pub fn poses_into(&self, arm: &PandaArm, out: &mut RobotLinkPoses) {
        let d = arm.data();
        out.controller_time_s = d.ffi().time;
        out.poses.clear();
        out.poses.extend(self.bodies.iter().map(|&b| {
            let [x, y, z] = d.xpos()[b];
            let [qx, qy, qz, qw] = xyzw(&d.xquat()[b]);
            [x, y, z, qx, qy, qz, qw]
        }));
    }
}

#[cfg(test)]
mod tests {
    use kgrl_protocol::{RobotLinkPoses, Validate, VisualShape};
    use nalgebra::{Isometry3, Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion};

    use super::{link_name, ViewerModel};
    use crate::arm::{PandaArm, HOME};
    use crate::scene::{assets_dir, SceneParams, SceneXml};

    fn iso(p: &[f64; 7]) -> Isometry3<f64> {
        let q = UnitQuaternion::from_quaternion(Quaternion::new(p[6], p[3], p[4], p[5]));
        Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), q)
    }

    /// Every visual, placed by its link's pose and its offset in the link, lands where MuJoCo puts
    /// the geom (`geom_xpos`, `geom_xmat`), in a pose away from home; the model is a valid message
    /// with the Panda's meshes, the plug and the port.
    #[test]
    fn the_links_and_their_visuals_sit_where_mujoco_puts_the_geoms() {
        let scene =
            SceneXml::build(&assets_dir(None).expect("KGRL_PANDA_ASSETS"), &SceneParams::default()).unwrap();
        let mut arm = PandaArm::new(&scene, &HOME).unwrap();
        let q: [f64; 7] = std::array::from_fn(|i| HOME[i] + 0.1 * (i as f64 - 3.0));
        arm.reset(&q).unwrap();
        let view = ViewerModel::new(&arm, "panda");
        view.model.validate().expect("a valid RobotModel");
        let names: Vec<&str> = view.model.links.iter().map(|l| l.name.as_str()).collect();
        for n in ["link0", "link1", "link4", "link7", "plug", "port"] {
            assert!(names.contains(&n), "{n} missing from {names:?}");
        }
        let meshes: usize = view
            .model
            .links
            .iter()
            .flat_map(|l| &l.visuals)
            .filter(|v| matches!(v.shape, VisualShape::Mesh { .. }))
            .count();
        assert!(meshes >= 50, "the Panda's and the gripper's visual meshes: {meshes}");
        let plug = &view.model.links[names.iter().position(|n| *n == "plug").unwrap()];
        assert!(plug.visuals.iter().any(|v| matches!(v.shape, VisualShape::Box { .. })));

        let mut poses = RobotLinkPoses { robot_id: "panda".into(), controller_time_s: -1.0, poses: vec![] };
        view.poses_into(&arm, &mut poses);
        poses.validate().expect("valid link poses");
        assert_eq!(poses.poses.len(), view.links());
        let d = arm.data();
        let mut checked = 0;
        for (i, link) in view.model.links.iter().enumerate() {
            for (v, &g) in link.visuals.iter().zip(&view.geoms[i]) {
                let placed = iso(&poses.poses[i]) * iso(&v.pose_in_link);
                let p = d.geom_xpos()[g];
                let m = d.geom_xmat()[g];
                let r = Rotation3::from_matrix_unchecked(Matrix3::new(
                    m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8],
                ));
                let dp = (placed.translation.vector - nalgebra::Vector3::from(p)).norm();
                let dr = placed.rotation.angle_to(&UnitQuaternion::from_rotation_matrix(&r));
                // MuJoCo composes the frames in its own order of floating-point operations.
                assert!(dp < 1e-7 && dr < 1e-5, "{}: geom {g} off by {dp} m, {dr} rad", link.name);
                checked += 1;
            }
        }
        assert!(checked >= 60, "{checked} visuals checked");
    }

    #[test]
    fn mujoco_names_become_key_chunks() {
        assert_eq!(link_name(Some("link3"), 4), "link3");
        assert_eq!(link_name(Some("gripper/left pad"), 9), "gripper_left_pad");
        assert_eq!(link_name(None, 7), "body7");
        assert_eq!(link_name(Some(""), 2), "body2");
    }
}
