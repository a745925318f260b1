//! `kgrl ros2-bridge`: the vision pose and the agents' commanded poses as ROS 2 topics.
//!
//! Two Zenoh sessions: one joins the fleet (the usual connection and security flags, so the
//! bridge is one more subscriber under the fleet's access control), one joins the ROS 2 side
//! (by default a client of `rmw_zenohd` on `tcp/127.0.0.1:7447`). On the ROS side the bridge is
//! the node `<namespace>/<node name>` (default `/kgrl/kgrl_bridge`) with one publisher per
//! source, declared when the source is first heard:
//!
//! | fleet key | message | ROS 2 topic | ROS 2 type |
//! |---|---|---|---|
//! | `<prefix>/vision/<camera>/target/<object>` | `PoseWithCovariance` | `<ns>/vision/<camera>/<object>/pose` | `geometry_msgs/msg/PoseWithCovarianceStamped` |
//! | `<prefix>/agent/<agent>/state` | `AgentState` | `<ns>/agent/<agent>/commanded_pose` | `geometry_msgs/msg/PoseStamped` |
//!
//! Ids become ROS name tokens with [`rmw_zenoh::ros_token`] (`cam-0` → `cam_0`). A commanded
//! pose of 2 entries (the 2-D simulation) is `(x, y, 0)` with the identity orientation; one of 6
//! (`[x y z a_z a_y a_x]`, intrinsic Z-Y-X Euler angles) gets the quaternion of
//! `R_z(a_z) R_y(a_y) R_x(a_x)`. Its header stamp is the agent's send time, its frame
//! `--agent-frame-id`. A message that fails the protocol's validation, or that no ROS message
//! can carry, is refused with the reason in the log and counted; the bridge goes on.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use kgrl_protocol::{decode, now_ns, AgentState, Body, KeySpace, PoseWithCovariance};
use thiserror::Error;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;
use zenoh::Session;

use super::cdr::{CdrError, PoseStamped, PoseWithCovarianceStamped, RosHeader, RosPose, Time};
use super::rmw_zenoh::{self, NodeIdentity, PublisherQos, RmwZenohError, RosType};

/// How the bridge appears on the ROS 2 side.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeOptions {
    /// ROS domain id (`ROS_DOMAIN_ID`).
    pub domain_id: u32,
    /// Fully qualified namespace of the bridge node and of its topics.
    pub namespace: String,
    pub node_name: String,
    /// `header.frame_id` of the commanded poses (the agents' task frame).
    pub agent_frame_id: String,
    pub qos: PublisherQos,
}

impl BridgeOptions {
    /// The namespace `/<prefix>` with every prefix chunk made a ROS token (`lab-1/sim` →
    /// `/lab_1/sim`).
    pub fn namespace_of(keys: &KeySpace) -> String {
        keys.prefix().split('/').map(|c| format!("/{}", rmw_zenoh::ros_token(c))).collect()
    }

    /// Checks the names against the ROS 2 naming rules.
    pub fn check(&self) -> Result<(), RmwZenohError> {
        rmw_zenoh::check_name("namespace", &self.namespace)?;
        rmw_zenoh::check_node_name(&self.node_name)
    }

    fn topic(&self, tail: &[&str]) -> String {
        let ns = self.namespace.trim_end_matches('/');
        let mut t = ns.to_string();
        for part in tail {
            t.push('/');
            t.push_str(part);
        }
        t
    }
}

/// Why a fleet message was not forwarded.
#[derive(Debug, Error)]
pub enum BridgeError {
    #[error("not a valid protocol message: {0}")]
    Decode(#[from] kgrl_protocol::DecodeError),
    #[error("{found} where {expected} belongs")]
    WrongKind { expected: &'static str, found: &'static str },
    #[error("key `{0}` is not a vision target or an agent state key")]
    UnknownKey(String),
    #[error("the estimate's covariance has {0} entries; PoseWithCovarianceStamped needs 36 (6×6)")]
    CovarianceSize(usize),
    #[error("commanded pose has {0} entries; the bridge knows 2 (x y) and 6 (x y z a_z a_y a_x)")]
    PoseSize(usize),
    #[error("stamp {0} ns is past what builtin_interfaces/Time holds (2038-01-19)")]
    Stamp(u64),
    #[error("CDR: {0}")]
    Cdr(#[from] CdrError),
    #[error("ROS name: {0}")]
    Name(#[from] RmwZenohError),
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// `PoseWithCovariance` (ours) → `geometry_msgs/msg/PoseWithCovarianceStamped`.
pub fn pose_with_covariance_stamped(
    p: &PoseWithCovariance,
) -> Result<PoseWithCovarianceStamped, BridgeError> {
    let covariance: [f64; 36] =
        p.covariance.as_slice().try_into().map_err(|_| BridgeError::CovarianceSize(p.covariance.len()))?;
    Ok(PoseWithCovarianceStamped {
        header: RosHeader {
            stamp: Time::from_unix_ns(p.stamp_ns).ok_or(BridgeError::Stamp(p.stamp_ns))?,
            frame_id: p.frame_id.clone(),
        },
        pose: RosPose { position: p.position, orientation: p.orientation },
        covariance,
    })
}

/// The unit quaternion `[x, y, z, w]` of `R_z(a_z) R_y(a_y) R_x(a_x)` (rad).
pub fn quaternion_zyx(a_z: f64, a_y: f64, a_x: f64) -> [f64; 4] {
    let (sz, cz) = (a_z / 2.0).sin_cos();
    let (sy, cy) = (a_y / 2.0).sin_cos();
    let (sx, cx) = (a_x / 2.0).sin_cos();
    [
        sx * cy * cz - cx * sy * sz,
        cx * sy * cz + sx * cy * sz,
        cx * cy * sz - sx * sy * cz,
        cx * cy * cz + sx * sy * sz,
    ]
}

/// `AgentState.commanded_pose` → `geometry_msgs/msg/PoseStamped`, stamped `stamp_ns`.
pub fn commanded_pose_stamped(
    state: &AgentState,
    stamp_ns: u64,
    frame_id: &str,
) -> Result<PoseStamped, BridgeError> {
    let c = &state.commanded_pose;
    let pose = match c.len() {
        2 => RosPose { position: [c[0], c[1], 0.0], orientation: [0.0, 0.0, 0.0, 1.0] },
        6 => RosPose { position: [c[0], c[1], c[2]], orientation: quaternion_zyx(c[3], c[4], c[5]) },
        n => return Err(BridgeError::PoseSize(n)),
    };
    Ok(PoseStamped {
        header: RosHeader {
            stamp: Time::from_unix_ns(stamp_ns).ok_or(BridgeError::Stamp(stamp_ns))?,
            frame_id: frame_id.to_string(),
        },
        pose,
    })
}

/// One ROS 2 publisher of the bridge: its data key, liveliness token, gid and sequence number.
struct RosPublisher {
    publisher: Publisher<'static>,
    _token: LivelinessToken,
    gid: [u8; 16],
    /// Of the next sample; rmw_zenoh counts from 1.
    next_seq: i64,
}

/// What the bridge did, for its log and its tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BridgeStats {
    pub forwarded: u64,
    pub rejected: u64,
    pub topics: usize,
}

/// The ROS 2 side of the bridge: the node's token and one publisher per topic.
pub struct RosNode {
    session: Session,
    identity: NodeIdentity,
    options: BridgeOptions,
    _node_token: LivelinessToken,
    publishers: HashMap<String, RosPublisher>,
    next_entity_id: u32,
}

impl RosNode {
    /// Declares the node on `session` (the ROS side).
    pub async fn declare(session: Session, options: BridgeOptions) -> Result<Self, BridgeError> {
        options.check()?;
        let identity = NodeIdentity::new(&session, options.domain_id, &options.namespace, &options.node_name);
        let token = identity.node_token();
        let node_token = session
            .liveliness()
            .declare_token(token.clone())
            .await
            .map_err(|e| BridgeError::Zenoh(format!("declaring the node token `{token}`: {e}")))?;
        tracing::info!(node = %token, "ROS 2 node declared");
        Ok(Self {
            session,
            identity,
            options,
            _node_token: node_token,
            publishers: HashMap::new(),
            next_entity_id: 1,
        })
    }

    /// The node's identity (its tokens derive from it).
    pub fn identity(&self) -> &NodeIdentity {
        &self.identity
    }

    /// Publishes `cdr` on `topic` with type `ty`, declaring the publisher on first use.
    async fn publish(&mut self, topic: &str, ty: &RosType, cdr: Vec<u8>) -> Result<(), BridgeError> {
        if !self.publishers.contains_key(topic) {
            rmw_zenoh::check_name("topic", topic)?;
            let entity_id = self.next_entity_id;
            let token = self.identity.publisher_token(entity_id, topic, ty, &self.options.qos);
            let key = rmw_zenoh::topic_key(self.options.domain_id, topic, ty);
            let publisher = self
                .session
                .declare_publisher(key.clone())
                .await
                .map_err(|e| BridgeError::Zenoh(format!("declaring the publisher on `{key}`: {e}")))?;
            let declared =
                self.session.liveliness().declare_token(token.clone()).await.map_err(|e| {
                    BridgeError::Zenoh(format!("declaring the publisher token `{token}`: {e}"))
                })?;
            tracing::info!(topic, ros_type = ty.ros_name, key = %key, "ROS 2 publisher declared");
            self.next_entity_id += 1;
            self.publishers.insert(
                topic.to_string(),
                RosPublisher { publisher, _token: declared, gid: rmw_zenoh::gid(&token), next_seq: 1 },
            );
        }
        let p = self.publishers.get_mut(topic).expect("declared above");
        let attachment = rmw_zenoh::attachment(p.next_seq, now_ns() as i64, &p.gid);
        p.publisher
            .put(cdr)
            .attachment(attachment.to_vec())
            .await
            .map_err(|e| BridgeError::Zenoh(format!("publishing on `{topic}`: {e}")))?;
        p.next_seq += 1;
        Ok(())
    }

    /// Forwards one fleet sample (`key`, `payload`); returns the ROS topic it went to.
    pub async fn forward(
        &mut self,
        keys: &KeySpace,
        key: &str,
        payload: &[u8],
    ) -> Result<String, BridgeError> {
        let envelope = decode(payload)?;
        let rest = key.strip_prefix(keys.prefix()).and_then(|r| r.strip_prefix('/')).unwrap_or_default();
        let parts: Vec<&str> = rest.split('/').collect();
        match (parts.as_slice(), envelope.body) {
            (["vision", camera, "target", object], Body::PoseWithCovariance(p)) => {
                let topic = self.options.topic(&[
                    "vision",
                    &rmw_zenoh::ros_token(camera),
                    &rmw_zenoh::ros_token(object),
                    "pose",
                ]);
                let cdr = pose_with_covariance_stamped(&p)?.to_cdr()?;
                self.publish(&topic, &rmw_zenoh::POSE_WITH_COVARIANCE_STAMPED, cdr).await?;
                Ok(topic)
            }
            (["agent", agent, "state"], Body::AgentState(s)) => {
                let topic = self.options.topic(&["agent", &rmw_zenoh::ros_token(agent), "commanded_pose"]);
                let cdr = commanded_pose_stamped(&s, envelope.header.stamp_ns, &self.options.agent_frame_id)?
                    .to_cdr()?;
                self.publish(&topic, &rmw_zenoh::POSE_STAMPED, cdr).await?;
                Ok(topic)
            }
            (["vision", _, "target", _], other) => {
                Err(BridgeError::WrongKind { expected: "PoseWithCovariance", found: other.kind() })
            }
            (["agent", _, "state"], other) => {
                Err(BridgeError::WrongKind { expected: "AgentState", found: other.kind() })
            }
            _ => Err(BridgeError::UnknownKey(key.to_string())),
        }
    }

    pub fn topics(&self) -> usize {
        self.publishers.len()
    }
}

/// Runs the bridge until `stop`: subscribes on `fleet` to every vision target and agent state
/// under `keys`, forwards each to `node`. Logs the counts every 10 s and at the end.
pub async fn run(
    fleet: &Session,
    keys: &KeySpace,
    mut node: RosNode,
    stop: Arc<AtomicBool>,
) -> Result<BridgeStats, BridgeError> {
    let targets = format!("{}/vision/*/target/*", keys.prefix());
    let states = keys.all_agents("state");
    let zerr = |what: &str, e: zenoh::Error| BridgeError::Zenoh(format!("subscribing to `{what}`: {e}"));
    let target_sub = fleet.declare_subscriber(&targets).await.map_err(|e| zerr(&targets, e))?;
    let state_sub = fleet.declare_subscriber(&states).await.map_err(|e| zerr(&states, e))?;
    tracing::info!(%targets, %states, "ros2-bridge: forwarding");
    let mut stats = BridgeStats::default();
    let mut last_log = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    while !stop.load(Ordering::Relaxed) {
        let sample = tokio::select! {
            s = target_sub.recv_async() => s,
            s = state_sub.recv_async() => s,
            _ = tick.tick() => {
                if last_log.elapsed() >= Duration::from_secs(10) {
                    last_log = Instant::now();
                    tracing::info!(forwarded = stats.forwarded, rejected = stats.rejected, topics = node.topics(), "ros2-bridge");
                }
                continue;
            }
        };
        let Ok(sample) = sample else { break };
        let key = sample.key_expr().as_str().to_string();
        match node.forward(keys, &key, &sample.payload().to_bytes()).await {
            Ok(_) => stats.forwarded += 1,
            Err(e) => {
                stats.rejected += 1;
                tracing::warn!(key, rejected = stats.rejected, "ros2-bridge refused a message: {e}");
            }
        }
        stats.topics = node.topics();
    }
    tracing::info!(
        forwarded = stats.forwarded,
        rejected = stats.rejected,
        topics = stats.topics,
        "ros2-bridge stopped"
    );
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_protocol::Phase;

    fn state(commanded_pose: Vec<f64>) -> AgentState {
        AgentState {
            agent_id: "a0".into(),
            episode_id: 3,
            step: 7,
            pose: commanded_pose.clone(),
            commanded_pose,
            wrench: None,
            zeta: vec![0.0; 2],
            phase: Phase::Running,
        }
    }

    /// Hamilton product `a ⊗ b`, both `[x, y, z, w]`.
    fn mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
        let [ax, ay, az, aw] = a;
        let [bx, by, bz, bw] = b;
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    }

    fn axis(i: usize, angle: f64) -> [f64; 4] {
        let mut q = [0.0, 0.0, 0.0, (angle / 2.0).cos()];
        q[i] = (angle / 2.0).sin();
        q
    }

    #[test]
    fn zyx_euler_angles_compose_as_yaw_then_pitch_then_roll() {
        let (a_z, a_y, a_x) = (0.4, -0.3, 0.2);
        let expected = mul(mul(axis(2, a_z), axis(1, a_y)), axis(0, a_x));
        let q = quaternion_zyx(a_z, a_y, a_x);
        for i in 0..4 {
            assert!((q[i] - expected[i]).abs() < 1e-15, "{q:?} vs {expected:?}");
        }
        assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-15);
        assert_eq!(quaternion_zyx(0.0, 0.0, 0.0), [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn commanded_poses_of_2_and_6_entries_map_and_others_are_refused() {
        let p = commanded_pose_stamped(&state(vec![0.3, -0.1]), 2_000_000_003, "task").unwrap();
        assert_eq!(p.pose, RosPose { position: [0.3, -0.1, 0.0], orientation: [0.0, 0.0, 0.0, 1.0] });
        assert_eq!(p.header, RosHeader { stamp: Time { sec: 2, nanosec: 3 }, frame_id: "task".into() });
        let p6 = commanded_pose_stamped(&state(vec![0.1, 0.2, 0.3, 0.4, -0.3, 0.2]), 0, "base").unwrap();
        assert_eq!(p6.pose.position, [0.1, 0.2, 0.3]);
        assert_eq!(p6.pose.orientation, quaternion_zyx(0.4, -0.3, 0.2));
        assert!(matches!(
            commanded_pose_stamped(&state(vec![0.0; 3]), 0, "x"),
            Err(BridgeError::PoseSize(3))
        ));
        assert!(matches!(
            commanded_pose_stamped(&state(vec![0.0; 2]), u64::MAX, "x"),
            Err(BridgeError::Stamp(_))
        ));
    }

    #[test]
    fn an_estimate_keeps_its_covariance_row_major_and_its_frame() {
        let mut covariance = vec![0.0; 36];
        for i in 0..6 {
            covariance[i * 7] = (i + 1) as f64 * 1e-4;
        }
        covariance[1] = 1e-5;
        covariance[6] = 1e-5;
        let est = PoseWithCovariance {
            frame_id: "robot_base".into(),
            stamp_ns: 1_765_636_800_000_000_001,
            position: [0.5, 0.0, 0.1],
            orientation: [0.0, 0.0, 0.0, 1.0],
            covariance: covariance.clone(),
            frames_used: 10,
            camera_id: "cam0".into(),
            object_id: "rj45".into(),
        };
        let ros = pose_with_covariance_stamped(&est).unwrap();
        assert_eq!(ros.covariance.to_vec(), covariance);
        assert_eq!(ros.header.frame_id, "robot_base");
        assert_eq!(ros.header.stamp, Time { sec: 1_765_636_800, nanosec: 1 });
        let small = PoseWithCovariance { covariance: vec![0.0; 9], ..est };
        assert!(matches!(pose_with_covariance_stamped(&small), Err(BridgeError::CovarianceSize(9))));
    }

    #[test]
    fn the_namespace_comes_from_the_prefix_and_topics_hang_under_it() {
        let keys = KeySpace::new("lab-1/sim").unwrap();
        assert_eq!(BridgeOptions::namespace_of(&keys), "/lab_1/sim");
        let opts = BridgeOptions {
            domain_id: 0,
            namespace: "/".into(),
            node_name: "kgrl_bridge".into(),
            agent_frame_id: "world".into(),
            qos: PublisherQos::default(),
        };
        assert_eq!(opts.topic(&["agent", "a0", "commanded_pose"]), "/agent/a0/commanded_pose");
        assert!(opts.check().is_ok());
        let bad = BridgeOptions { namespace: "kgrl".into(), ..opts };
        assert!(bad.check().is_err());
    }
}
