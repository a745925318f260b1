//! The `external` adapter over ROS 2 topics (`robot-agent run --adapter ros2 | ros2-insertion`):
//! a ROS 2 robot (ros2_control with a Cartesian impedance or motion controller, franka_ros2,
//! ur_robot_driver) reached through rmw_zenoh, the ROS 2 middleware that speaks Zenoh.
//!
//! | topic (default, under `--ros2-namespace`) | type | direction |
//! |---|---|---|
//! | `current_pose` | `geometry_msgs/PoseStamped`, the tool's pose in `--ros2-base-frame` | robot → agent |
//! | `ft_sensor_wrench` (`ros2-insertion`) | `geometry_msgs/WrenchStamped` in `--ros2-tool-frame` | robot → agent |
//! | `target_frame` | `geometry_msgs/PoseStamped` in `--ros2-base-frame` | agent → robot |
//!
//! `target_frame` and `ft_sensor_wrench` are the names the `cartesian_controllers` family
//! (`cartesian_motion_controller`, `cartesian_compliance_controller`) listens on; point the flags
//! at another controller's topics as they are. On the wire: rmw_zenoh's data keys
//! (`<domain>/<topic>/<DDS type>/<RIHS01 hash>`), CDR payloads, the 33-byte attachment (sequence
//! number, source timestamp, gid) on every target, and liveliness tokens for the node, its
//! publisher and its subscriptions, so `ros2 node list` / `ros2 topic info` on a ROS 2 host with
//! rmw_zenoh list them ([`kgrl_ros2::rmw_zenoh`]).
//!
//! **Units and frames** (REP-103/105): metres, radians, newtons, as the agent uses. A pose in
//! another frame than `--ros2-base-frame`, a wrench in another frame than `--ros2-tool-frame`
//! (the tool frame whose pose `current_pose` gives: the wrench about its origin, as the
//! insertion task wants it), non-finite numbers or a quaternion whose norm is off 1 by more
//! than 1e-3 are refused and counted (`rejected_reports`), never used. The agent's pose is
//! `[x, y]` (the 2-D scene: the tool moves in the base's xy-plane at the height and orientation
//! it had when the agent first heard it) or `[x, y, z, a_z, a_y, a_x]` (the insertion; Z-Y-X
//! angles of the tool in the base, as everywhere in the agent).
//!
//! **What ROS does not give** is derived: the velocity from the poses' own stamps (over at
//! least 10 ms; from their arrival times where a publisher leaves the stamps zero), the
//! controller's clock from the first stamp. ROS has no standard fault or
//! collision-reflex topic: a robot that stops publishing is a stale state, which ends the
//! episode and stops the commands exactly as with the `external` adapter.

use std::sync::{Arc, Mutex};

use kgrl_protocol::{RobotStateReport, TargetPose};
use kgrl_ros2::cdr::{PoseStamped, RosHeader, RosPose, Time, WrenchStamped};
use kgrl_ros2::rmw_zenoh::{self, NodeIdentity, PublisherQos, RosType};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use zenoh::Wait;

use super::adapter::{store_report, ExternalConfig, ExternalRobot, Shared, TargetSink};
use crate::net::{zenoh_error, NetError};

/// Where the robot's topics are and what they carry.
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Link {
    /// ROS domain id (`ROS_DOMAIN_ID`).
    pub domain_id: u32,
    /// Fully qualified namespace of the topics given relative (`/`, `/panda`).
    pub namespace: String,
    /// This agent's node name in the ROS graph.
    pub node_name: String,
    /// The tool's measured pose (`PoseStamped`).
    pub pose_topic: String,
    /// The tool's measured wrench (`WrenchStamped`), read when the adapter needs a wrench.
    pub wrench_topic: String,
    /// The controller's target (`PoseStamped`).
    pub target_topic: String,
    /// `frame_id` of the poses, both ways (the robot's base).
    pub base_frame: String,
    /// `frame_id` of the wrenches (the tool frame of `pose_topic`).
    pub tool_frame: String,
    /// QoS of the target publisher and of the subscriptions.
    pub qos: PublisherQos,
}

impl Ros2Link {
    /// `cartesian_controllers`' topic names in the root namespace, base `base_link`, tool `tool0`.
    pub fn new(node_name: impl Into<String>) -> Self {
        Self {
            domain_id: 0,
            namespace: "/".into(),
            node_name: node_name.into(),
            pose_topic: "current_pose".into(),
            wrench_topic: "ft_sensor_wrench".into(),
            target_topic: "target_frame".into(),
            base_frame: "base_link".into(),
            tool_frame: "tool0".into(),
            qos: PublisherQos::default(),
        }
    }

    /// A topic name resolved against the namespace (an absolute name stays), checked against the
    /// ROS naming rules.
    pub fn resolve(&self, topic: &str) -> Result<String, NetError> {
        let full = if topic.starts_with('/') {
            topic.to_string()
        } else {
            format!("{}/{topic}", self.namespace.trim_end_matches('/'))
        };
        rmw_zenoh::check_name("topic", &full).map_err(|e| NetError::Setting(format!("--ros2 topic: {e}")))?;
        Ok(full)
    }
}

/// What the pose subscriber keeps between messages.
struct PoseTrack {
    /// The first stamp (s), the controller clock's zero.
    first_stamp: Option<f64>,
    /// The last pose used for the velocity and its stamp; the velocity is the difference to a
    /// pose at least [`VELOCITY_WINDOW_S`] older.
    anchor: Option<([f64; 6], f64)>,
    velocity: [f64; 6],
    /// The newest wrench `[fx fy fz tx ty tz]`.
    wrench: Option<[f64; 6]>,
}

/// Shortest interval the velocity is differenced over (s).
pub const VELOCITY_WINDOW_S: f64 = 0.01;

/// What the target publisher holds for the coordinates the task does not command.
#[derive(Debug, Clone, Copy)]
struct Held {
    z: f64,
    orientation: UnitQuaternion<f64>,
}

fn stamp_s(t: &Time) -> f64 {
    t.sec as f64 + t.nanosec as f64 * 1e-9
}

/// The time a pose was measured (s): its header stamp, or, where the publisher leaves the stamps
/// zero (some drivers do), when it arrived (`arrival_s`, on the adapter's own clock).
fn measured_at(stamp: &Time, arrival_s: f64) -> f64 {
    match stamp_s(stamp) {
        0.0 => arrival_s,
        t => t,
    }
}

/// A ROS pose as the agent's pose (`dims` 2, 3 or 6), or why it cannot be used.
fn agent_pose(
    msg: &PoseStamped,
    base_frame: &str,
    dims: usize,
) -> Result<([f64; 6], Isometry3<f64>), String> {
    if msg.header.frame_id != base_frame {
        return Err(format!("pose in frame `{}`, expected `{base_frame}`", msg.header.frame_id));
    }
    let (p, q) = (msg.pose.position, msg.pose.orientation);
    if p.iter().chain(&q).any(|v| !v.is_finite()) {
        return Err("pose has a non-finite value".into());
    }
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (n - 1.0).abs() > 1e-3 {
        return Err(format!("pose orientation is not a unit quaternion (norm {n:.6})"));
    }
    let iso = Isometry3::from_parts(
        Translation3::from(Vector3::from(p)),
        UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2])),
    );
    let mut pose = [0.0; 6];
    match dims {
        2 => pose[..2].copy_from_slice(&p[..2]),
        3 => pose[..3].copy_from_slice(&p),
        _ => pose = crate::insertion::pose::pose6(&iso),
    }
    Ok((pose, iso))
}

/// The agent's target as a ROS pose: `[x, y]` at the held height and orientation, `[x, y, z]` at
/// the held orientation, or the 6-D pose.
fn ros_pose(target: &[f64], held: Held) -> RosPose {
    let iso = match target.len() {
        2 => Isometry3::from_parts(Translation3::new(target[0], target[1], held.z), held.orientation),
        3 => Isometry3::from_parts(Translation3::new(target[0], target[1], target[2]), held.orientation),
        _ => crate::insertion::pose::isometry(target),
    };
    let (t, q) = (iso.translation.vector, iso.rotation);
    RosPose { position: [t.x, t.y, t.z], orientation: [q.i, q.j, q.k, q.w] }
}

impl ExternalRobot {
    /// The adapter over ROS 2 topics through rmw_zenoh on `session` (see the module docs):
    /// declares the node's, the subscriptions' and the publisher's liveliness tokens, subscribes
    /// the pose (and, with [`ExternalConfig::wrench`], the wrench) and publishes the targets.
    /// `cfg.output_dim` must be 2, 3 or 6.
    pub fn connect_ros2(
        session: &zenoh::Session,
        link: &Ros2Link,
        cfg: ExternalConfig,
    ) -> Result<Self, NetError> {
        if ![2, 3, 6].contains(&cfg.output_dim) {
            return Err(NetError::Setting(format!(
                "ros2 adapter: output dimension {} is not 2, 3 or 6",
                cfg.output_dim
            )));
        }
        let bad = |e: rmw_zenoh::RmwZenohError| NetError::Setting(format!("ros2 adapter: {e}"));
        rmw_zenoh::check_name("namespace", &link.namespace).map_err(bad)?;
        rmw_zenoh::check_node_name(&link.node_name).map_err(bad)?;
        let (pose_topic, wrench_topic, target_topic) = (
            link.resolve(&link.pose_topic)?,
            link.resolve(&link.wrench_topic)?,
            link.resolve(&link.target_topic)?,
        );
        let identity = NodeIdentity::new(session, link.domain_id, &link.namespace, &link.node_name);
        let mut network: Vec<Box<dyn std::any::Any + Send>> = Vec::new();
        let token = |key: String| -> Result<Box<dyn std::any::Any + Send>, NetError> {
            let t = session
                .liveliness()
                .declare_token(key)
                .wait()
                .map_err(zenoh_error("declaring a ROS 2 liveliness token"))?;
            Ok(Box::new(t))
        };
        network.push(token(identity.node_token())?);
        let subscription =
            |id: u32, topic: &str, ty: &RosType| identity.subscription_token(id, topic, ty, &link.qos);
        network.push(token(subscription(1, &pose_topic, &rmw_zenoh::POSE_STAMPED))?);
        if cfg.wrench {
            network.push(token(subscription(2, &wrench_topic, &rmw_zenoh::WRENCH_STAMPED))?);
        }
        let publisher_token = identity.publisher_token(3, &target_topic, &rmw_zenoh::POSE_STAMPED, &link.qos);
        let gid = rmw_zenoh::gid(&publisher_token);
        network.push(token(publisher_token)?);

        let shared = Arc::new(Shared::new());
        let track = Arc::new(Mutex::new(PoseTrack {
            first_stamp: None,
            anchor: None,
            velocity: [0.0; 6],
            wrench: None,
        }));
        let held: Arc<Mutex<Option<Held>>> = Arc::new(Mutex::new(None));
        if cfg.wrench {
            let (sh, tr, tool) = (shared.clone(), track.clone(), link.tool_frame.clone());
            let sub = session
                .declare_subscriber(rmw_zenoh::topic_key(
                    link.domain_id,
                    &wrench_topic,
                    &rmw_zenoh::WRENCH_STAMPED,
                ))
                .callback(move |s| {
                    let why = match WrenchStamped::from_cdr(&s.payload().to_bytes()) {
                        Ok(w) if w.header.frame_id != tool => {
                            format!("wrench in frame `{}`, expected `{tool}`", w.header.frame_id)
                        }
                        Ok(w) if w.force.iter().chain(&w.torque).any(|v| !v.is_finite()) => {
                            "wrench has a non-finite value".into()
                        }
                        Ok(w) => {
                            let mut t = tr.lock().unwrap_or_else(|p| p.into_inner());
                            t.wrench = Some([
                                w.force[0],
                                w.force[1],
                                w.force[2],
                                w.torque[0],
                                w.torque[1],
                                w.torque[2],
                            ]);
                            return;
                        }
                        Err(e) => format!("WrenchStamped does not decode: {e}"),
                    };
                    sh.reject();
                    tracing::warn!("ros2 adapter: refused a message on {}: {why}", "the wrench topic");
                })
                .wait()
                .map_err(zenoh_error("subscribing the ROS 2 wrench topic"))?;
            network.push(Box::new(sub));
        }
        let (sh, tr, hd, epoch) = (shared.clone(), track.clone(), held.clone(), std::time::Instant::now());
        let (robot, dims, needs_wrench, base) =
            (cfg.robot_id.clone(), cfg.output_dim, cfg.wrench, link.base_frame.clone());
        let sub = session
            .declare_subscriber(rmw_zenoh::topic_key(link.domain_id, &pose_topic, &rmw_zenoh::POSE_STAMPED))
            .callback(move |s| {
                let msg = match PoseStamped::from_cdr(&s.payload().to_bytes()) {
                    Ok(m) => m,
                    Err(e) => {
                        sh.reject();
                        tracing::warn!("ros2 adapter: refused a message on the pose topic: PoseStamped does not decode: {e}");
                        return;
                    }
                };
                let (pose, iso) = match agent_pose(&msg, &base, dims) {
                    Ok(p) => p,
                    Err(why) => {
                        sh.reject();
                        tracing::warn!("ros2 adapter: refused a message on the pose topic: {why}");
                        return;
                    }
                };
                {
                    let mut h = hd.lock().unwrap_or_else(|p| p.into_inner());
                    if h.is_none() {
                        *h = Some(Held { z: iso.translation.z, orientation: iso.rotation });
                    }
                }
                let t = measured_at(&msg.header.stamp, epoch.elapsed().as_secs_f64());
                let report = {
                    let mut tr = tr.lock().unwrap_or_else(|p| p.into_inner());
                    let t0 = *tr.first_stamp.get_or_insert(t);
                    match tr.anchor {
                        Some((_, ta)) if t < ta => {
                            drop(tr);
                            sh.reject();
                            tracing::warn!("ros2 adapter: refused a pose stamped {:.3} s before the previous one", ta - t);
                            return;
                        }
                        Some((pa, ta)) if t - ta >= VELOCITY_WINDOW_S => {
                            let dt = t - ta;
                            for i in 0..dims {
                                let d = pose[i] - pa[i];
                                let d = if dims == 6 && i >= 3 { crate::insertion::pose::nearest_branch(d, 0.0) } else { d };
                                tr.velocity[i] = d / dt;
                            }
                            tr.anchor = Some((pose, t));
                        }
                        Some(_) => {}
                        None => tr.anchor = Some((pose, t)),
                    }
                    RobotStateReport {
                        robot_id: robot.clone(),
                        pose: pose[..dims].to_vec(),
                        velocity: tr.velocity[..dims].to_vec(),
                        wrench: if needs_wrench { tr.wrench } else { None },
                        controller_time_s: t - t0,
                        last_target_seq: 0,
                        fault: None,
                        reflexes: 0,
                        reflex_force_n: 0.0,
                    }
                };
                store_report(&sh, &robot, dims, needs_wrench, report);
            })
            .wait()
            .map_err(zenoh_error("subscribing the ROS 2 pose topic"))?;
        network.push(Box::new(sub));

        let publisher = session
            .declare_publisher(rmw_zenoh::topic_key(link.domain_id, &target_topic, &rmw_zenoh::POSE_STAMPED))
            .wait()
            .map_err(zenoh_error("declaring the ROS 2 target publisher"))?;
        let base = link.base_frame.clone();
        let mut sequence = 0i64;
        let sink: TargetSink = Box::new(move |target: &TargetPose| {
            // Nothing is commanded before the robot was heard: the held coordinates come from it.
            let held = (*held.lock().unwrap_or_else(|p| p.into_inner()))
                .ok_or_else(|| "ros2 adapter: no target before the robot's first pose".to_string())?;
            let now_ns = kgrl_protocol::now_ns();
            let msg = PoseStamped {
                header: RosHeader {
                    stamp: Time::from_unix_ns(now_ns)
                        .ok_or_else(|| "ros2 adapter: the clock is past 2038".to_string())?,
                    frame_id: base.clone(),
                },
                pose: ros_pose(&target.pose, held),
            };
            let bytes = msg.to_cdr().map_err(|e| format!("ros2 adapter: target refused: {e}"))?;
            sequence += 1;
            let attachment = rmw_zenoh::attachment(sequence, now_ns as i64, &gid);
            publisher
                .put(bytes)
                .attachment(attachment.to_vec())
                .wait()
                .map_err(|e| format!("ros2 adapter: target not sent: {e}"))
        });
        tracing::info!(
            "ros2 adapter: node {}/{} in domain {}, pose {pose_topic}{}, target {target_topic}, base `{}`",
            link.namespace.trim_end_matches('/'),
            link.node_name,
            link.domain_id,
            if cfg.wrench {
                format!(", wrench {wrench_topic} in `{}`", link.tool_frame)
            } else {
                String::new()
            },
            link.base_frame
        );
        Self::start(cfg, shared, network, sink)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(frame: &str, p: [f64; 3], q: [f64; 4]) -> PoseStamped {
        PoseStamped {
            header: RosHeader { stamp: Time { sec: 1, nanosec: 0 }, frame_id: frame.into() },
            pose: RosPose { position: p, orientation: q },
        }
    }

    #[test]
    fn poses_convert_both_ways_and_bad_ones_are_named() {
        // 6-D: Z-Y-X angles of the tool, and back.
        let target = [0.4, -0.1, 0.3, 0.3, -0.2, 3.0];
        let held = Held { z: 0.0, orientation: UnitQuaternion::identity() };
        let ros = ros_pose(&target, held);
        let (back, _) = agent_pose(&msg("base_link", ros.position, ros.orientation), "base_link", 6).unwrap();
        for i in 0..6 {
            assert!((back[i] - target[i]).abs() < 1e-12, "{back:?} vs {target:?}");
        }
        // 2-D: the held height and orientation.
        let q = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.4);
        let ros = ros_pose(&[0.5, 0.2], Held { z: 0.25, orientation: q });
        assert_eq!(ros.position, [0.5, 0.2, 0.25]);
        assert!((ros.orientation[3] - q.w).abs() < 1e-15);
        let (p2, _) =
            agent_pose(&msg("base_link", [0.5, 0.2, 0.25], [1.0, 0.0, 0.0, 0.0]), "base_link", 2).unwrap();
        assert_eq!(&p2[..2], &[0.5, 0.2]);
        let e = agent_pose(&msg("world", [0.0; 3], [0.0, 0.0, 0.0, 1.0]), "base_link", 2).unwrap_err();
        assert!(e.contains("frame `world`, expected `base_link`"), "{e}");
        let e = agent_pose(&msg("base_link", [f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]), "base_link", 2)
            .unwrap_err();
        assert!(e.contains("non-finite"), "{e}");
        let e = agent_pose(&msg("base_link", [0.0; 3], [0.0, 0.0, 0.0, 2.0]), "base_link", 6).unwrap_err();
        assert!(e.contains("not a unit quaternion"), "{e}");
    }

    #[test]
    fn a_zero_stamp_falls_back_to_the_arrival_time() {
        assert_eq!(measured_at(&Time { sec: 5, nanosec: 500_000_000 }, 9.0), 5.5);
        assert_eq!(measured_at(&Time { sec: 0, nanosec: 0 }, 9.0), 9.0);
    }

    #[test]
    fn topics_resolve_against_the_namespace_and_bad_names_are_refused() {
        let mut link = Ros2Link::new("kgrl_agent");
        assert_eq!(link.resolve("current_pose").unwrap(), "/current_pose");
        link.namespace = "/panda".into();
        assert_eq!(link.resolve("target_frame").unwrap(), "/panda/target_frame");
        assert_eq!(link.resolve("/abs/pose").unwrap(), "/abs/pose");
        assert!(link.resolve("bad topic").unwrap_err().to_string().contains("bad topic"));
    }
}
