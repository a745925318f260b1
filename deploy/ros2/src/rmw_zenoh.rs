//! What a ROS 2 Jazzy node running `rmw_zenoh_cpp` (0.2.4 and later) expects of a publisher on
//! the Zenoh network, so that our publications are ordinary ROS 2 topics to it:
//!
//! * **data key**: `<domain>/<topic without its leading slash>/<DDS type name>/<type hash>`, e.g.
//!   `0/kgrl/agent/a0/commanded_pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_10f3…`;
//! * **attachment** on every sample: the Zenoh serialization (zenoh-ext) of
//!   `(int64 sequence_number, int64 source_timestamp_ns, uint8[16] source_gid)`: two
//!   little-endian `i64`, then the array as a sequence (LEB128 length `0x10`, 16 bytes) — 33
//!   bytes. A sample without it is dropped by rmw_zenoh ("Unable to obtain attachment");
//! * **liveliness tokens** that make the node and its publishers part of the ROS graph
//!   (`ros2 node list`, `ros2 topic list`, `ros2 topic info`):
//!   `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP>/<enclave>/<namespace>/<node name>`
//!   and, for a publisher, `/<topic>/<DDS type name>/<type hash>/<qos>`, every `/` inside a name
//!   written `%`, the QoS as rmw_zenoh's `reliability:durability:history,depth:deadline:lifespan:liveliness`
//!   string with an empty field for each of rmw_zenoh's defaults;
//! * **gid**: XXH3-128 of the entity's liveliness key expression, low 64 bits then high 64 bits,
//!   each little endian.
//!
//! Type hashes are RIHS01 (REP 2011) of the Jazzy `geometry_msgs` definitions, checked against
//! the `rosbags` package's independent computation in the tests below.

use thiserror::Error;

/// A ROS 2 message type as rmw_zenoh names it on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RosType {
    /// `package/msg/Name`, as `ros2 topic info` shows it.
    pub ros_name: &'static str,
    /// The DDS-mangled name in keys and tokens.
    pub dds_name: &'static str,
    /// `RIHS01_<sha256 hex>` of the type description.
    pub hash: &'static str,
}

/// `geometry_msgs/msg/PoseStamped` (Jazzy).
pub const POSE_STAMPED: RosType = RosType {
    ros_name: "geometry_msgs/msg/PoseStamped",
    dds_name: "geometry_msgs::msg::dds_::PoseStamped_",
    hash: "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
};

/// `geometry_msgs/msg/PoseWithCovarianceStamped` (Jazzy).
pub const POSE_WITH_COVARIANCE_STAMPED: RosType = RosType {
    ros_name: "geometry_msgs/msg/PoseWithCovarianceStamped",
    dds_name: "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_",
    hash: "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
};

/// `geometry_msgs/msg/WrenchStamped` (Jazzy).
pub const WRENCH_STAMPED: RosType = RosType {
    ros_name: "geometry_msgs/msg/WrenchStamped",
    dds_name: "geometry_msgs::msg::dds_::WrenchStamped_",
    hash: "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77",
};

/// `sensor_msgs/msg/CameraInfo` (Jazzy).
pub const CAMERA_INFO: RosType = RosType {
    ros_name: "sensor_msgs/msg/CameraInfo",
    dds_name: "sensor_msgs::msg::dds_::CameraInfo_",
    hash: "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
};

/// Length of [`attachment`]'s output.
pub const ATTACHMENT_LEN: usize = 33;

/// A ROS name that the ROS 2 naming rules (REP 144 / `rcl_validate_topic_name`) refuse, or an
/// attachment that is not rmw_zenoh's.
#[derive(Debug, Error, PartialEq)]
pub enum RmwZenohError {
    #[error("ROS {what} `{name}` must start with `/` (fully qualified)")]
    NotAbsolute { what: &'static str, name: String },
    #[error(
        "ROS {what} `{name}`: each `/`-separated token must be letters, digits and `_`, not start with a digit, and not be empty"
    )]
    BadToken { what: &'static str, name: String },
    #[error("ROS node name `{0}` must be letters, digits and `_`, and not start with a digit")]
    BadNodeName(String),
    #[error("attachment has {0} bytes, rmw_zenoh's has 33")]
    AttachmentLength(usize),
    #[error("attachment's source_gid length prefix is {0:#04x}, rmw_zenoh's is 0x10")]
    AttachmentGidPrefix(u8),
}

fn valid_token(t: &str) -> bool {
    !t.is_empty()
        && !t.starts_with(|c: char| c.is_ascii_digit())
        && t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// Checks a fully qualified topic name (`/a/b_c`), or a namespace when `what` is `namespace`
/// (`/` alone allowed).
pub fn check_name(what: &'static str, name: &str) -> Result<(), RmwZenohError> {
    let Some(rest) = name.strip_prefix('/') else {
        return Err(RmwZenohError::NotAbsolute { what, name: name.to_string() });
    };
    if what == "namespace" && rest.is_empty() {
        return Ok(());
    }
    if rest.split('/').all(valid_token) {
        Ok(())
    } else {
        Err(RmwZenohError::BadToken { what, name: name.to_string() })
    }
}

/// Checks a node name (`kgrl_bridge`).
pub fn check_node_name(name: &str) -> Result<(), RmwZenohError> {
    if valid_token(name) {
        Ok(())
    } else {
        Err(RmwZenohError::BadNodeName(name.to_string()))
    }
}

/// One of our ids (`a0`, `cam-0`, `rj45`) as a ROS name token: every character other than
/// letters, digits and `_` becomes `_`, and a leading digit gets a `_` in front.
pub fn ros_token(id: &str) -> String {
    let mut t: String = id.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
    if t.is_empty() || t.starts_with(|c: char| c.is_ascii_digit()) {
        t.insert(0, '_');
    }
    t
}

fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// The data key of `topic` (fully qualified, checked with [`check_name`]) for type `ty`.
pub fn topic_key(domain_id: u32, topic: &str, ty: &RosType) -> String {
    format!("{domain_id}/{}/{}/{}", topic.trim_matches('/'), ty.dds_name, ty.hash)
}

/// A publisher's QoS, as far as the bridge offers choices. rmw_zenoh's defaults are reliable,
/// volatile, keep-last 42, infinite deadline / lifespan / lease, automatic liveliness.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PublisherQos {
    pub reliable: bool,
    pub transient_local: bool,
    /// Keep-last depth.
    pub depth: u32,
}

impl Default for PublisherQos {
    /// `rclcpp`'s default publisher profile: reliable, volatile, keep-last 10.
    fn default() -> Self {
        Self { reliable: true, transient_local: false, depth: 10 }
    }
}

impl PublisherQos {
    /// rmw_zenoh's QoS string: each field empty where it equals rmw_zenoh's default. The
    /// default profile gives `::,10:,:,:,,`.
    pub fn keyexpr(&self) -> String {
        // rmw enum values: reliability RELIABLE = 1, BEST_EFFORT = 2; durability
        // TRANSIENT_LOCAL = 1, VOLATILE = 2; history KEEP_LAST = 1 (the default, left empty).
        let reliability = if self.reliable { String::new() } else { "2".into() };
        let durability = if self.transient_local { "1".into() } else { String::new() };
        let depth = if self.depth == 42 { String::new() } else { self.depth.to_string() };
        format!("{reliability}:{durability}:,{depth}:,:,:,,")
    }
}

/// The node the bridge appears as in the ROS graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeIdentity {
    pub domain_id: u32,
    /// The Zenoh id of the session that declares the tokens (its `Display`, lowercase hex).
    pub zid: String,
    /// Unique per node within the session.
    pub node_id: u32,
    /// Fully qualified namespace (`/` or `/kgrl`).
    pub namespace: String,
    pub name: String,
    /// Security enclave; `/` when not using SROS 2.
    pub enclave: String,
}

impl NodeIdentity {
    /// The one node (`node_id` 0, no SROS 2 enclave) that `session` declares in ROS domain
    /// `domain_id` as `<namespace>/<name>`.
    pub fn new(session: &zenoh::Session, domain_id: u32, namespace: &str, name: &str) -> Self {
        Self {
            domain_id,
            zid: session.zid().to_string(),
            node_id: 0,
            namespace: namespace.to_string(),
            name: name.to_string(),
            enclave: "/".into(),
        }
    }

    fn prefix(&self, entity_id: u32, kind: &str) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{entity_id}/{kind}/{}/{}/{}",
            self.domain_id,
            self.zid,
            self.node_id,
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// The node's liveliness token (entity kind `NN`, entity id = node id).
    pub fn node_token(&self) -> String {
        self.prefix(self.node_id, "NN")
    }

    /// The liveliness token of publisher `entity_id` (unique within the session, not the node
    /// id) of `topic` with type `ty`.
    pub fn publisher_token(&self, entity_id: u32, topic: &str, ty: &RosType, qos: &PublisherQos) -> String {
        self.entity_token(entity_id, "MP", topic, ty, qos)
    }

    /// The liveliness token of subscription `entity_id` (entity kind `MS`), as
    /// [`NodeIdentity::publisher_token`] (a subscription's QoS string has the same fields).
    pub fn subscription_token(
        &self,
        entity_id: u32,
        topic: &str,
        ty: &RosType,
        qos: &PublisherQos,
    ) -> String {
        self.entity_token(entity_id, "MS", topic, ty, qos)
    }

    fn entity_token(
        &self,
        entity_id: u32,
        kind: &str,
        topic: &str,
        ty: &RosType,
        qos: &PublisherQos,
    ) -> String {
        format!(
            "{}/{}/{}/{}/{}",
            self.prefix(entity_id, kind),
            mangle(topic),
            mangle(ty.dds_name),
            mangle(ty.hash),
            qos.keyexpr()
        )
    }
}

/// The gid rmw_zenoh derives from a liveliness key expression.
pub fn gid(liveliness_keyexpr: &str) -> [u8; 16] {
    let h = xxhash_rust::xxh3::xxh3_128(liveliness_keyexpr.as_bytes());
    let mut out = [0u8; 16];
    out[..8].copy_from_slice(&(h as u64).to_le_bytes());
    out[8..].copy_from_slice(&((h >> 64) as u64).to_le_bytes());
    out
}

/// The attachment of one sample.
pub fn attachment(sequence_number: i64, source_timestamp_ns: i64, gid: &[u8; 16]) -> [u8; ATTACHMENT_LEN] {
    let mut out = [0u8; ATTACHMENT_LEN];
    out[..8].copy_from_slice(&sequence_number.to_le_bytes());
    out[8..16].copy_from_slice(&source_timestamp_ns.to_le_bytes());
    out[16] = 16; // LEB128 length of the gid sequence.
    out[17..].copy_from_slice(gid);
    out
}

/// Reads an attachment back: `(sequence_number, source_timestamp_ns, gid)`.
pub fn parse_attachment(bytes: &[u8]) -> Result<(i64, i64, [u8; 16]), RmwZenohError> {
    if bytes.len() != ATTACHMENT_LEN {
        return Err(RmwZenohError::AttachmentLength(bytes.len()));
    }
    if bytes[16] != 16 {
        return Err(RmwZenohError::AttachmentGidPrefix(bytes[16]));
    }
    let seq = i64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
    let stamp = i64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes"));
    Ok((seq, stamp, bytes[17..].try_into().expect("16 bytes")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node() -> NodeIdentity {
        NodeIdentity {
            domain_id: 0,
            zid: "1f2e3d4c5b6a79880123456789abcdef".into(),
            node_id: 0,
            namespace: "/kgrl".into(),
            name: "kgrl_bridge".into(),
            enclave: "/".into(),
        }
    }

    #[test]
    fn data_keys_follow_rmw_zenoh() {
        assert_eq!(
            topic_key(0, "/kgrl/agent/a0/commanded_pose", &POSE_STAMPED),
            "0/kgrl/agent/a0/commanded_pose/geometry_msgs::msg::dds_::PoseStamped_/\
             RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
        );
        assert_eq!(
            topic_key(42, "/pose", &POSE_WITH_COVARIANCE_STAMPED),
            "42/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/\
             RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"
        );
    }

    #[test]
    fn liveliness_tokens_have_every_part_rmw_zenoh_parses() {
        let n = node();
        assert_eq!(n.node_token(), "@ros2_lv/0/1f2e3d4c5b6a79880123456789abcdef/0/0/NN/%/%kgrl/kgrl_bridge");
        let token = n.publisher_token(
            3,
            "/kgrl/vision/cam0/rj45/pose",
            &POSE_WITH_COVARIANCE_STAMPED,
            &PublisherQos::default(),
        );
        assert_eq!(
            token,
            "@ros2_lv/0/1f2e3d4c5b6a79880123456789abcdef/0/3/MP/%/%kgrl/kgrl_bridge/%kgrl%vision%cam0%rj45%pose/\
             geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/\
             RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e/::,10:,:,:,,"
        );
        // A subscription's token differs only in its entity kind.
        let sub = n.subscription_token(4, "/target_frame", &WRENCH_STAMPED, &PublisherQos::default());
        assert_eq!(
            sub,
            "@ros2_lv/0/1f2e3d4c5b6a79880123456789abcdef/0/4/MS/%/%kgrl/kgrl_bridge/%target_frame/\
             geometry_msgs::msg::dds_::WrenchStamped_/\
             RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77/::,10:,:,:,,"
        );
        // rmw_zenoh's parser: 13 `/`-separated parts for a publisher, none empty.
        let parts: Vec<&str> = token.split('/').collect();
        assert_eq!(parts.len(), 13);
        assert!(parts.iter().all(|p| !p.is_empty()));
        // The QoS part splits into 6 `:` fields; history has 2 `,` fields, liveliness 3.
        let qos: Vec<&str> = parts[12].split(':').collect();
        assert_eq!(qos.len(), 6);
        assert_eq!(qos[2].split(',').collect::<Vec<_>>(), ["", "10"]);
        assert_eq!(qos[5].split(',').count(), 3);
        // The root namespace is `%`, like rmw_zenoh's mangling of `/`.
        let root = NodeIdentity { namespace: "/".into(), ..node() };
        assert!(root.node_token().ends_with("/NN/%/%/kgrl_bridge"));
    }

    #[test]
    fn qos_strings_leave_rmw_zenoh_defaults_empty() {
        assert_eq!(PublisherQos::default().keyexpr(), "::,10:,:,:,,");
        assert_eq!(
            PublisherQos { reliable: true, transient_local: false, depth: 42 }.keyexpr(),
            "::,:,:,:,,"
        );
        assert_eq!(
            PublisherQos { reliable: false, transient_local: true, depth: 1 }.keyexpr(),
            "2:1:,1:,:,:,,"
        );
    }

    #[test]
    fn the_attachment_is_the_zenoh_serialization_of_seq_stamp_and_gid() {
        let gid: [u8; 16] = core::array::from_fn(|i| i as u8 + 1);
        let a = attachment(5, 1_765_636_800_123_456_789, &gid);
        let mut expected = vec![5, 0, 0, 0, 0, 0, 0, 0];
        expected.extend_from_slice(&1_765_636_800_123_456_789i64.to_le_bytes());
        expected.push(0x10);
        expected.extend(1..=16u8);
        assert_eq!(a.to_vec(), expected);
        assert_eq!(parse_attachment(&a).unwrap(), (5, 1_765_636_800_123_456_789, gid));
        assert_eq!(parse_attachment(&a[..32]), Err(RmwZenohError::AttachmentLength(32)));
        let mut bad = a;
        bad[16] = 0x11;
        assert_eq!(parse_attachment(&bad), Err(RmwZenohError::AttachmentGidPrefix(0x11)));
    }

    #[test]
    fn the_gid_is_xxh3_128_low_half_first() {
        // Reference: the `xxhash` Python package (4.1.0, a binding of the C library xxHash 0.8.4, independent of
        // xxhash-rust): xxhash.xxh3_128_intdigest(b"@ros2_lv/0/abc/0/0/NN/%/%/n").to_bytes(16, "little").hex()
        let g = gid("@ros2_lv/0/abc/0/0/NN/%/%/n");
        assert_eq!(hex(&g), GID_OF_SAMPLE_TOKEN);
        assert_ne!(gid("@ros2_lv/0/abc/0/0/NN/%/%/m"), g);
    }

    const GID_OF_SAMPLE_TOKEN: &str = "d613a60d76c75003d7026a7813757105";

    fn hex(b: &[u8]) -> String {
        b.iter().map(|x| format!("{x:02x}")).collect()
    }

    #[test]
    fn ros_names_are_checked_and_our_ids_made_into_tokens() {
        assert_eq!(check_name("topic", "/kgrl/agent/a0/commanded_pose"), Ok(()));
        assert_eq!(check_name("namespace", "/"), Ok(()));
        assert!(matches!(check_name("topic", "kgrl/x"), Err(RmwZenohError::NotAbsolute { .. })));
        for bad in ["/", "/a//b", "/a/", "/0a", "/a-b"] {
            assert!(matches!(check_name("topic", bad), Err(RmwZenohError::BadToken { .. })), "{bad}");
        }
        assert_eq!(check_node_name("kgrl_bridge"), Ok(()));
        assert!(check_node_name("9lives").is_err());
        assert_eq!(ros_token("cam-0"), "cam_0");
        assert_eq!(ros_token("45deg"), "_45deg");
        assert_eq!(ros_token("a0"), "a0");
    }
}
