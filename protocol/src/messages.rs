//! The message types. Every message travels inside an [`Envelope`] whose [`Header`] carries the
//! protocol version, the sender id, a per-sender sequence number and a timestamp.

use serde::{Deserialize, Serialize};

use crate::PROTOCOL_VERSION;

/// Header carried by every message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Protocol version of the sender; checked on decode against [`PROTOCOL_VERSION`].
    pub version: u16,
    /// Id of the sending process (agent id, `learner`, camera id, `operator`, …).
    pub sender: String,
    /// Per-sender, per-stream sequence number (monotone; gaps mean loss).
    pub seq: u64,
    /// Send time, nanoseconds since the UNIX epoch.
    pub stamp_ns: u64,
}

impl Header {
    /// A header with the current protocol version and the wall-clock time now.
    pub fn new(sender: impl Into<String>, seq: u64) -> Self {
        Self { version: PROTOCOL_VERSION, sender: sender.into(), seq, stamp_ns: now_ns() }
    }
}

/// Nanoseconds since the UNIX epoch (0 if the clock is before 1970).
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// A header plus one message body: the unit that [`crate::encode`] and [`crate::decode`] handle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Envelope {
    pub header: Header,
    pub body: Body,
}

impl Envelope {
    pub fn new(header: Header, body: Body) -> Self {
        Self { header, body }
    }
}

/// Every message of the system.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Body {
    TransitionBatch(TransitionBatch),
    TransitionAck(TransitionAck),
    TrainingProgress(TrainingProgress),
    EpisodeSummary(EpisodeSummary),
    PolicyWeights(PolicyWeights),
    PoseWithCovariance(PoseWithCovariance),
    AgentState(AgentState),
    AgentStatus(AgentStatus),
    Command(Command),
    LearnerMetrics(LearnerMetrics),
    PrimitiveSummary(PrimitiveSummary),
    RobotStateReport(RobotStateReport),
    TargetPose(TargetPose),
    VisionStatus(VisionStatus),
    EstimateRequest(EstimateRequest),
    AgentRunConfig(AgentRunConfig),
    RobotModel(RobotModel),
    RobotLinkPoses(RobotLinkPoses),
    CameraImage(CameraImage),
}

impl Body {
    /// Every kind's name ([`Body::kind`]) in the order of the enum's variants: the variant index
    /// postcard writes on the wire, so that [`crate::decode_body`] can tell a message's kind
    /// before it decodes the body.
    pub const KINDS: [&'static str; 19] = [
        "TransitionBatch",
        "TransitionAck",
        "TrainingProgress",
        "EpisodeSummary",
        "PolicyWeights",
        "PoseWithCovariance",
        "AgentState",
        "AgentStatus",
        "Command",
        "LearnerMetrics",
        "PrimitiveSummary",
        "RobotStateReport",
        "TargetPose",
        "VisionStatus",
        "EstimateRequest",
        "AgentRunConfig",
        "RobotModel",
        "RobotLinkPoses",
        "CameraImage",
    ];

    /// The message's type name, e.g. for logs and MCAP schema names.
    pub fn kind(&self) -> &'static str {
        match self {
            Body::TransitionBatch(_) => "TransitionBatch",
            Body::TransitionAck(_) => "TransitionAck",
            Body::TrainingProgress(_) => "TrainingProgress",
            Body::EpisodeSummary(_) => "EpisodeSummary",
            Body::PolicyWeights(_) => "PolicyWeights",
            Body::PoseWithCovariance(_) => "PoseWithCovariance",
            Body::AgentState(_) => "AgentState",
            Body::AgentStatus(_) => "AgentStatus",
            Body::Command(_) => "Command",
            Body::LearnerMetrics(_) => "LearnerMetrics",
            Body::PrimitiveSummary(_) => "PrimitiveSummary",
            Body::RobotStateReport(_) => "RobotStateReport",
            Body::TargetPose(_) => "TargetPose",
            Body::VisionStatus(_) => "VisionStatus",
            Body::EstimateRequest(_) => "EstimateRequest",
            Body::AgentRunConfig(_) => "AgentRunConfig",
            Body::RobotModel(_) => "RobotModel",
            Body::RobotLinkPoses(_) => "RobotLinkPoses",
            Body::CameraImage(_) => "CameraImage",
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Transitions
// ------------------------------------------------------------------------------------------------

/// The terms the reward is the sum of (method.md §14.1: `r = r_a + r_o + r_T`; §14.2 adds `r_f`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RewardTerms {
    /// Action cost term `r_a` (≤ 0).
    pub action: f32,
    /// Obstacle cost term `r_o` (≤ 0).
    pub obstacle: f32,
    /// Force cost term `r_f` (≤ 0; 0 in the 2-D simulation).
    pub force: f32,
    /// Terminal reward `r_T` (success bonus, collision penalty, or 0).
    pub terminal: f32,
}

impl RewardTerms {
    pub fn total(&self) -> f32 {
        self.action + self.obstacle + self.force + self.terminal
    }
}

/// One environment step as the learner stores it. `obs`/`next_obs` have the batch's `obs_dim`
/// entries, `action` its `act_dim` entries (the policy's squashed output ζ in `[-1, 1]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// Per-agent transition sequence number (0, 1, 2, … over the agent's lifetime).
    pub seq: u64,
    /// Episode this step belongs to.
    pub episode_id: u64,
    /// 1-based step index inside the episode.
    pub step: u32,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    /// The reward, equal to `terms.total()` up to rounding.
    pub reward: f32,
    pub terms: RewardTerms,
    pub next_obs: Vec<f32>,
    /// The episode ended for a reason of the task (success, failure): no bootstrapping.
    pub terminated: bool,
    /// The episode was cut by the time limit: the learner bootstraps from `next_obs`.
    pub truncated: bool,
}

/// A batch of consecutive transitions of one agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    pub agent_id: String,
    /// The sending process's stream: the agent's start time (ns since the Unix epoch), fixed for
    /// the life of the process. Sequence numbers count within a stream, so a restarted agent
    /// (a new, larger stream) starts afresh at 0 and the learner accepts it; a batch of an
    /// earlier stream than the one the learner follows is stale and ignored.
    pub stream: u64,
    /// The oldest sequence number of this stream the agent still keeps for resending. A learner
    /// whose `next_expected` is older skips to it and counts the transitions between as lost (an
    /// agent whose resend buffer overflowed cannot send them again).
    pub oldest_kept: u64,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub transitions: Vec<Transition>,
}

/// The learner's acknowledgement of the transitions it has stored for one stream of one agent,
/// sent in answer to every transition batch.
///
/// * every sequence number `< next_expected` has been received (duplicates are ignored): the
///   agent resends from `next_expected` when acks stall, and at once when `next_expected` goes
///   *back* (a learner restarted from a checkpoint);
/// * every sequence number `< durable_through` (≤ `next_expected`) is in the learner's newest
///   checkpoint and survives a learner crash: the agent may forget those, and keeps the rest for
///   resending.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransitionAck {
    pub agent_id: String,
    /// The [`TransitionBatch::stream`] this ack is for.
    pub stream: u64,
    pub next_expected: u64,
    pub durable_through: u64,
}

/// How far training has caught up with one agent's transitions, put on the agent's ack key
/// whenever the learner owes no gradient steps for what it has stored: every step the
/// update-to-data schedule owes for the transitions `< trained_through` has run, and
/// `policy_version` is the newest policy published at that moment. An agent in lockstep with the
/// learner waits at an episode boundary until `trained_through` covers its transitions and it
/// holds weights of at least `policy_version` — the distributed equivalent of SB3's
/// collect-then-train loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingProgress {
    pub agent_id: String,
    /// The [`TransitionBatch::stream`] `trained_through` counts in.
    pub stream: u64,
    pub trained_through: u64,
    pub policy_version: u64,
}

// ------------------------------------------------------------------------------------------------
// Episodes
// ------------------------------------------------------------------------------------------------

/// The method an agent runs (method.md §9–§11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Method {
    Kgrl,
    EuKgrl,
    EuKgrlCorrected,
    Residual,
    ResidualConstrained,
}

impl Method {
    pub const ALL: [Method; 5] = [
        Method::Kgrl,
        Method::EuKgrl,
        Method::EuKgrlCorrected,
        Method::Residual,
        Method::ResidualConstrained,
    ];

    /// The CLI / file name of the method (`kgrl`, `eu-kgrl`, …).
    pub fn name(self) -> &'static str {
        match self {
            Method::Kgrl => "kgrl",
            Method::EuKgrl => "eu-kgrl",
            Method::EuKgrlCorrected => "eu-kgrl-corrected",
            Method::Residual => "residual",
            Method::ResidualConstrained => "residual-constrained",
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<_> = Method::ALL.iter().map(|m| m.name()).collect();
            format!("unknown method `{s}`; expected one of {}", names.join(", "))
        })
    }
}

/// How an episode's success was decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SuccessSource {
    /// The task's own success test (e.g. segment distance to the goal).
    Automatic,
    /// An operator's label ([`CommandKind::Label`]).
    Operator,
}

/// Summary of one finished episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub agent_id: String,
    pub episode_id: u64,
    pub method: Method,
    /// Sum of rewards over the episode.
    pub episode_return: f64,
    pub success: bool,
    pub success_source: SuccessSource,
    /// Sums of the reward terms over the episode (each ≤ 0 for the costs).
    pub action_cost: f64,
    pub obstacle_cost: f64,
    pub force_cost: f64,
    pub terminal_reward: f64,
    /// Number of steps taken.
    pub length: u32,
    /// Ended by the time limit rather than success/failure.
    pub truncated: bool,
    /// The target estimate the episode used (position, m; 2 or 3 entries).
    pub target_estimate: Vec<f64>,
    /// The true target, known in simulation only.
    pub true_target: Option<Vec<f64>>,
    /// Version of the policy weights that acted in this episode (0 = none yet: random actions).
    pub policy_version: u64,
    /// Executed steps that were inside a restricted zone (simulation; 0 elsewhere).
    pub restricted_zone_entries: u32,
    /// The policy was stale when the episode started and it ran with ζ = 0 (the primitive alone).
    pub null_space_fallback: bool,
    /// Position of the control loop's ChaCha8 RNG (`get_word_pos`, in 32-bit words) when the
    /// episode started: with [`AgentRunConfig::loop_seed`] it fixes the episode's exploration
    /// noise, so that the episode can be re-simulated on its own (`robot-agent-tools resim`).
    pub rng_word_pos: u128,
}

// ------------------------------------------------------------------------------------------------
// Policy weights
// ------------------------------------------------------------------------------------------------

/// Activation between hidden layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Activation {
    Relu,
    Tanh,
}

/// The architecture of a squashed-Gaussian MLP actor: `obs → hidden… → (mean, log_std)`, action
/// `tanh(mean)` in evaluation, rescaled from `[-1, 1]` to `[action_low, action_high]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyArchitecture {
    pub obs_dim: u32,
    pub act_dim: u32,
    /// Hidden layer widths, e.g. `[256, 256]`.
    pub hidden: Vec<u32>,
    pub activation: Activation,
    /// Per-dimension action bounds (`act_dim` entries each).
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
}

impl PolicyArchitecture {
    /// An MLP actor with `hidden` layers of `activation` and the action range `[−1, 1]` per
    /// dimension (the null-space action ζ).
    pub fn unit_range(obs_dim: u32, act_dim: u32, hidden: &[u32], activation: Activation) -> Self {
        Self {
            obs_dim,
            act_dim,
            hidden: hidden.to_vec(),
            activation,
            action_low: vec![-1.0; act_dim as usize],
            action_high: vec![1.0; act_dim as usize],
        }
    }

    /// The tensors (name, shape) an actor of this architecture must carry, in order:
    /// `trunk.{i}.weight` `[out, in]`, `trunk.{i}.bias` `[out]` per hidden layer, then
    /// `mean.weight`, `mean.bias`, `log_std.weight`, `log_std.bias`.
    pub fn expected_tensors(&self) -> Vec<(String, Vec<u32>)> {
        let mut out = Vec::new();
        let mut fan_in = self.obs_dim;
        for (i, &h) in self.hidden.iter().enumerate() {
            out.push((format!("trunk.{i}.weight"), vec![h, fan_in]));
            out.push((format!("trunk.{i}.bias"), vec![h]));
            fan_in = h;
        }
        for head in ["mean", "log_std"] {
            out.push((format!("{head}.weight"), vec![self.act_dim, fan_in]));
            out.push((format!("{head}.bias"), vec![self.act_dim]));
        }
        out
    }
}

/// A named, row-major f32 tensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<u32>,
    /// In binary formats (postcard, the wire) one byte string of the values as little-endian
    /// f32s, so that encoding and decoding a policy push are copies, not a walk over every value
    /// (protocol version 7); in human-readable ones (JSON) a list of numbers.
    #[serde(with = "f32_data")]
    pub data: Vec<f32>,
}

/// Serde for [`NamedTensor::data`]: a byte string of little-endian f32s where the format is
/// binary, a sequence of numbers where it is human-readable.
/// A `Vec<u8>` as one byte string (a length prefix, then the bytes), decoded by one copy instead
/// of byte by byte.
mod byte_data {
    use serde::de::{self, Deserializer, Visitor};
    use serde::{Deserialize, Serializer};
    use std::fmt;

    pub fn serialize<S: Serializer>(data: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(data)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        if d.is_human_readable() {
            Vec::<u8>::deserialize(d)
        } else {
            d.deserialize_bytes(Bytes)
        }
    }

    struct Bytes;

    impl<'de> Visitor<'de> for Bytes {
        type Value = Vec<u8>;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a byte string")
        }

        fn visit_bytes<E: de::Error>(self, bytes: &[u8]) -> Result<Vec<u8>, E> {
            Ok(bytes.to_vec())
        }

        fn visit_byte_buf<E: de::Error>(self, bytes: Vec<u8>) -> Result<Vec<u8>, E> {
            Ok(bytes)
        }
    }
}

mod f32_data {
    use serde::de::{self, Deserializer, Visitor};
    use serde::{Deserialize, Serialize, Serializer};
    use std::fmt;

    pub fn serialize<S: Serializer>(data: &[f32], s: S) -> Result<S::Ok, S::Error> {
        if s.is_human_readable() {
            return data.serialize(s);
        }
        if cfg!(target_endian = "little") {
            // SAFETY: an f32 is 4 bytes without padding, so the values' memory is
            // `4 · len` initialised bytes, laid out as little-endian floats on this target.
            let bytes = unsafe {
                std::slice::from_raw_parts(data.as_ptr().cast::<u8>(), std::mem::size_of_val(data))
            };
            s.serialize_bytes(bytes)
        } else {
            let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
            s.serialize_bytes(&bytes)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        if d.is_human_readable() {
            Vec::<f32>::deserialize(d)
        } else {
            d.deserialize_bytes(LittleEndianF32s)
        }
    }

    struct LittleEndianF32s;

    impl<'de> Visitor<'de> for LittleEndianF32s {
        type Value = Vec<f32>;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a byte string of little-endian f32 values (a multiple of 4 bytes)")
        }

        fn visit_bytes<E: de::Error>(self, bytes: &[u8]) -> Result<Vec<f32>, E> {
            if !bytes.len().is_multiple_of(4) {
                return Err(E::invalid_length(bytes.len(), &self));
            }
            Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
        }
    }
}

/// Policy weights as plain f32 tensors the agent evaluates without libtorch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyWeights {
    /// Monotone policy version (1 = first published weights).
    pub version: u64,
    /// Gradient updates the learner had done when it exported these weights.
    pub updates: u64,
    pub architecture: PolicyArchitecture,
    pub tensors: Vec<NamedTensor>,
    /// CRC-32 over every tensor's name, shape and data bytes ([`PolicyWeights::compute_checksum`]).
    pub checksum: u32,
}

impl PolicyWeights {
    /// Builds the message and fills in its checksum.
    pub fn new(
        version: u64,
        updates: u64,
        architecture: PolicyArchitecture,
        tensors: Vec<NamedTensor>,
    ) -> Self {
        let mut w = Self { version, updates, architecture, tensors, checksum: 0 };
        w.checksum = w.compute_checksum();
        w
    }

    /// Weights of `architecture` with every tensor filled by `value(tensor, element)` (the
    /// tensor's index in [`PolicyArchitecture::expected_tensors`] order and the row-major element
    /// index): for tests, examples and synthetic policies.
    pub fn from_fn(
        version: u64,
        updates: u64,
        architecture: PolicyArchitecture,
        mut value: impl FnMut(usize, usize) -> f32,
    ) -> Self {
        let tensors = architecture
            .expected_tensors()
            .into_iter()
            .enumerate()
            .map(|(t, (name, shape))| {
                let n = shape.iter().map(|&d| d as usize).product::<usize>();
                NamedTensor { name, shape, data: (0..n).map(|i| value(t, i)).collect() }
            })
            .collect();
        Self::new(version, updates, architecture, tensors)
    }

    /// CRC-32 (IEEE) over the tensors' names, shapes and little-endian data.
    ///
    /// The data go to the hasher through a 4 KiB buffer: the CRC of a byte stream does not depend
    /// on how it is cut, and crc32fast's carry-less-multiply path only runs on long slices (fed
    /// one 4-byte float at a time it took 266 µs for the 2-D actor's 67 k floats; see the
    /// `policy_weights` bench).
    pub fn compute_checksum(&self) -> u32 {
        const FLOATS_PER_CHUNK: usize = 1024;
        let mut h = crc32fast::Hasher::new();
        let mut buf = [0u8; 4 * FLOATS_PER_CHUNK];
        for t in &self.tensors {
            h.update(t.name.as_bytes());
            for d in &t.shape {
                h.update(&d.to_le_bytes());
            }
            for chunk in t.data.chunks(FLOATS_PER_CHUNK) {
                for (b, x) in buf.chunks_exact_mut(4).zip(chunk) {
                    b.copy_from_slice(&x.to_le_bytes());
                }
                h.update(&buf[..4 * chunk.len()]);
            }
        }
        h.finalize()
    }

    /// The tensor called `name`.
    pub fn tensor(&self, name: &str) -> Option<&NamedTensor> {
        self.tensors.iter().find(|t| t.name == name)
    }
}

// ------------------------------------------------------------------------------------------------
// Vision
// ------------------------------------------------------------------------------------------------

/// A target pose with covariance, as the vision host publishes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    /// Frame the pose is expressed in (e.g. `robot_base`).
    pub frame_id: String,
    /// Capture time of the (last) frame used, nanoseconds since the UNIX epoch.
    pub stamp_ns: u64,
    /// Position, metres.
    pub position: [f64; 3],
    /// Unit quaternion `[x, y, z, w]`.
    pub orientation: [f64; 4],
    /// 6×6 covariance, row-major, ROS order `x, y, z, rot-x, rot-y, rot-z`; m², m·rad, rad².
    /// Must be symmetric positive semi-definite (see [`crate::COVARIANCE_TOLERANCE`]).
    pub covariance: Vec<f64>,
    /// Number of camera frames the estimate was computed from.
    pub frames_used: u32,
    pub camera_id: String,
    pub object_id: String,
}

/// What the vision host made of one frame for one object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum VisionOutcome {
    /// A pose was estimated and published on the object's `target` key.
    Estimated,
    /// No pose from this frame (empty frame, wrong size, no detection, …); nothing was published.
    NoEstimate { reason: String },
}

/// Per frame and object: the vision host's status, so a consumer can tell "no estimate" from
/// "no news" and see how old the last estimate is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionStatus {
    pub camera_id: String,
    pub object_id: String,
    /// Capture time of the frame, ns since the UNIX epoch.
    pub frame_stamp_ns: u64,
    /// Index of the frame in its source (0-based).
    pub frame_index: u64,
    pub outcome: VisionOutcome,
    /// Frames processed and frames that gave no estimate, since start.
    pub frames_total: u64,
    pub frames_rejected: u64,
    /// Capture time of the last published estimate (0: none yet).
    pub last_estimate_stamp_ns: u64,
    /// Processing time of this frame, µs.
    pub latency_us: u32,
}

/// The query of the thesis's pose service: "estimate now from the next `frames` frames". The
/// reply is a [`PoseWithCovariance`] with the mean pose and the empirical covariance
/// (`numpy.cov` semantics) of those frames, or an error naming why not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EstimateRequest {
    /// Number of fresh frames to average (≥ 2).
    pub frames: u32,
    /// Give up after this long, ms.
    pub timeout_ms: u32,
}

// ------------------------------------------------------------------------------------------------
// Agent state and status
// ------------------------------------------------------------------------------------------------

/// What the agent is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Phase {
    Idle,
    WaitingForTarget,
    Running,
    Paused,
    EStopped,
    Fault,
}

/// A (down-sampled) control-step snapshot for viewing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    pub agent_id: String,
    pub episode_id: u64,
    /// 1-based step inside the episode.
    pub step: u32,
    /// Measured pose (O entries: 2-D position, or `[x y z a_z a_y a_x]`).
    pub pose: Vec<f64>,
    /// Commanded pose (primitive output), same layout as `pose`.
    pub commanded_pose: Vec<f64>,
    /// Wrench `[fx fy fz tx ty tz]` (N, N·m) at the tool where the adapter measures one,
    /// expressed in the frame of `pose` (the insertion: the estimated target frame).
    pub wrench: Option<[f64; 6]>,
    /// The null-space action applied this step.
    pub zeta: Vec<f64>,
    pub phase: Phase,
}

/// Link state as seen through Zenoh liveliness.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LinkState {
    /// The learner's liveliness token is visible.
    Connected,
    /// No learner liveliness token (never seen, or lost).
    Disconnected,
}

/// Periodic health report of an agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentStatus {
    pub agent_id: String,
    pub phase: Phase,
    pub method: Method,
    /// Measured control-loop rate, Hz.
    pub loop_rate_hz: f64,
    pub deadline_misses: u64,
    /// Version of the weights in use (0 = none).
    pub weight_version: u64,
    /// Seconds since the weights in use were received (`None`: never).
    pub weight_age_s: Option<f64>,
    /// The policy is stale and the agent acts with ζ = 0 (the primitive alone).
    pub null_space_fallback: bool,
    pub learner_link: LinkState,
    pub episodes_done: u64,
    /// Transitions not yet acknowledged by the learner.
    pub unacked_transitions: u64,
    /// Transitions dropped because the resend buffer was full.
    pub dropped_transitions: u64,
    /// Weights the control loop refused to load (their shape does not fit this agent).
    pub rejected_weights: u64,
    /// Policy outputs the control loop clamped into `[−1, 1]` or zeroed (non-finite) before the
    /// primitive saw them, since the agent started: 0 for weights that behave; anything else
    /// means weights that command beyond the exploration bound `S_r · unit ball`, which the agent
    /// held to it.
    pub corrected_actions: u64,
    /// Messages the agent received on its weights, ack, command and target-estimate keys and
    /// refused before use (undecodable, another protocol version, the wrong kind, non-finite
    /// values, inconsistent shapes, a covariance that is not symmetric PSD), each logged with its
    /// reason.
    pub rejected_messages: u64,
    /// The adapter fault that stopped the agent (with [`Phase::Fault`]): a stale robot state, a
    /// collision, a controller's protective stop. Cleared by the operator's `Start`.
    pub fault: Option<String>,
    /// Errors of the agent's link thread (a message it refused to send, a put that failed): each
    /// is counted, its message dropped, and the link goes on.
    pub link_errors: u64,
    /// The latest of those errors, named.
    pub last_link_error: Option<String>,
}

// ------------------------------------------------------------------------------------------------
// Commands
// ------------------------------------------------------------------------------------------------

/// Who a command is for.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum CommandTarget {
    All,
    Agent(String),
}

/// Human-in-the-loop commands (thesis §4.3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum CommandKind {
    /// Start (or resume) running episodes.
    Start,
    /// Stop after the current episode.
    Stop,
    /// Pause (`true`) or resume (`false`) training; agents keep acting on the last weights.
    PauseTraining(bool),
    /// Label an episode as success or failure (overrides the automatic test).
    Label { episode_id: u64, success: bool },
    /// Add a manual reward to an episode's final transition.
    ManualReward { episode_id: u64, reward: f64 },
    /// Emergency stop: stop commanding at once.
    EStop,
    /// Demonstration recording (`robot-agent record`): throw away the demonstration being
    /// recorded (`Start` begins one, `Stop` ends and keeps it).
    Discard,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Command {
    pub target: CommandTarget,
    pub kind: CommandKind,
}

// ------------------------------------------------------------------------------------------------
// Learner metrics
// ------------------------------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerMetrics {
    /// Gradient steps done.
    pub updates: u64,
    /// Transitions received (accepted) over all agents.
    pub transitions: u64,
    /// Messages rejected (bad dims, non-finite, wrong version).
    pub rejected: u64,
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub ent_coef: f64,
    pub ent_coef_loss: f64,
    pub buffer_len: u64,
    pub buffer_capacity: u64,
    /// Gradient steps per accepted transition so far.
    pub update_to_data: f64,
    pub policy_version: u64,
    /// Gradient steps per second over the last reporting interval.
    pub updates_per_s: f64,
    /// Training refused to go on: an update gave a non-finite loss or non-finite weights. The
    /// update was not applied, the last good weights stay published, and training stopped; the
    /// losses above are the last finite ones.
    pub fault: Option<String>,
}

// ------------------------------------------------------------------------------------------------
// Primitive summaries
// ------------------------------------------------------------------------------------------------

/// A dense row-major f64 matrix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Matrix {
    pub rows: u32,
    pub cols: u32,
    pub data: Vec<f64>,
}

impl Matrix {
    pub fn new(rows: u32, cols: u32, data: Vec<f64>) -> Self {
        Self { rows, cols, data }
    }

    pub fn get(&self, r: usize, c: usize) -> f64 {
        self.data[r * self.cols as usize + c]
    }
}

/// One GMM component over `[s; η]` (dimension `1 + O`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GmmComponent {
    pub weight: f64,
    /// Mean, `1 + O` entries.
    pub mean: Vec<f64>,
    /// Covariance, `(1+O)×(1+O)`.
    pub covariance: Matrix,
}

/// What an agent's movement primitive looks like, for viewing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrimitiveSummary {
    pub agent_id: String,
    pub method: Method,
    /// Output dimension `O`.
    pub output_dim: u32,
    /// Demonstrations, each `N × (1 + O)` (time column first).
    pub demos: Vec<Matrix>,
    pub gmm: Vec<GmmComponent>,
    /// GMR mean `N × O`.
    pub reference_mean: Matrix,
    /// GMR covariances, `N` entries of `O × O` stacked: `(N·O) × O`.
    pub reference_cov: Matrix,
    /// Null trajectory (ζ ≡ 0), `H × O` for the episode horizon `H`.
    pub null_trajectory: Matrix,
    /// Largest offset the projector allows per step (`H × O`: the singular values of `S_r`).
    pub exploration_bound: Matrix,
    /// The soft projector `S_r` itself per step (`H` blocks of `O × O` stacked: `(H·O) × O`,
    /// row-major; the reachable offsets for `|ζ| ≤ 1` are the ellipsoid `S_r · unit ball`).
    pub exploration_map: Matrix,
    /// EU-KGRL switch index (1-based; `N` for KGRL).
    pub t_s: u32,
}

// ------------------------------------------------------------------------------------------------
// External robot controller (the `external` hardware adapter)
// ------------------------------------------------------------------------------------------------

/// What a robot controller reports, at its own rate (e.g. an impedance controller at 1 kHz), on
/// `<prefix>/robot/<robot_id>/state`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotStateReport {
    pub robot_id: String,
    /// Measured pose, `O` entries in the agent's output space (2-D position, m; or
    /// `[x y z a_z a_y a_x]`, m and rad).
    pub pose: Vec<f64>,
    /// Measured velocity, same layout as `pose` (m/s, rad/s).
    pub velocity: Vec<f64>,
    /// Wrench `[fx fy fz tx ty tz]` (N, N·m) where the controller measures one, in the tool
    /// frame that `pose` gives (about its origin).
    pub wrench: Option<[f64; 6]>,
    /// Controller clock, seconds since it started.
    pub controller_time_s: f64,
    /// `seq` of the last [`TargetPose`] the controller applied (0 = none yet).
    pub last_target_seq: u64,
    /// A fault the controller raised (protective stop, limit); it holds position and ignores
    /// targets while this is set.
    pub fault: Option<String>,
    /// Collision reflexes since the controller started: a contact force over its threshold made
    /// it stop and hold where it was. Each new one ends the agent's episode as a collision; the
    /// controller follows targets again from the first one that acknowledges it
    /// ([`TargetPose::reflexes_seen`] equal to this count). 0 for a controller without a reflex.
    pub reflexes: u64,
    /// The contact force (N) that tripped the newest reflex (0 before the first).
    pub reflex_force_n: f64,
}

/// A target pose for the robot controller, on `<prefix>/robot/<robot_id>/target`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetPose {
    pub robot_id: String,
    /// Monotone per agent (1, 2, …); a controller ignores a target older than one it applied.
    pub seq: u64,
    /// Target pose, same layout as [`RobotStateReport::pose`].
    pub pose: Vec<f64>,
    /// The [`RobotStateReport::reflexes`] count the agent has seen and ended its episode on: a
    /// controller holding after a reflex ignores targets that acknowledge fewer.
    pub reflexes_seen: u64,
}

// ------------------------------------------------------------------------------------------------
// Robot model and link poses (what a viewer draws of an arm)
// ------------------------------------------------------------------------------------------------

/// The shape of one visual element of a link, in the element's own frame (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum VisualShape {
    /// A box of half-extents `[x y z]`.
    Box { half_extents: [f64; 3] },
    /// An ellipsoid of semi-axes `[x y z]` (a sphere: all three equal).
    Ellipsoid { semi_axes: [f64; 3] },
    /// A cylinder along the element's `z`, `half_length` either side of its origin.
    Cylinder { radius: f64, half_length: f64 },
    /// A capsule along the element's `z`: a cylinder of `half_length` either side of the origin
    /// with hemispherical caps of `radius`.
    Capsule { radius: f64, half_length: f64 },
    /// A triangle mesh: vertices (m) and triangles as indices into them (counter-clockwise seen
    /// from outside).
    Mesh { vertices: Vec<[f32; 3]>, triangles: Vec<[u32; 3]> },
}

/// One visual element of a link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkVisual {
    /// The element's pose in its link's frame, `[x y z qx qy qz qw]` (m, unit quaternion).
    pub pose_in_link: [f64; 7],
    /// Colour and opacity, linear RGBA in `[0, 1]`.
    pub rgba: [f32; 4],
    pub shape: VisualShape,
}

/// A rigid link (a body of the robot's model) and what it looks like.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotLink {
    /// Unique within the model (`link3`, `hand`, `plug`, …).
    pub name: String,
    pub visuals: Vec<LinkVisual>,
}

/// A robot controller's model for viewers: its links and their shapes, answered on the
/// queryable `<prefix>/robot/<robot_id>/model` (meshes make it megabytes, so it is never put on
/// the stream). [`RobotLinkPoses`] then moves the links.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotModel {
    pub robot_id: String,
    pub links: Vec<RobotLink>,
}

/// Where each link of the [`RobotModel`] is, on `<prefix>/robot/<robot_id>/links` at the
/// controller's own viewer rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotLinkPoses {
    pub robot_id: String,
    /// Controller clock, seconds since it started (as [`RobotStateReport::controller_time_s`]).
    pub controller_time_s: f64,
    /// `world_T_link` of every link of the model, in its order: `[x y z qx qy qz qw]` (m, unit
    /// quaternion), the world being the robot's base frame.
    pub poses: Vec<[f64; 7]>,
}

/// What the vision host saw in one frame, for viewers, on `<prefix>/vision/<camera>/image` every
/// `image_every`-th frame: the undistorted grey frame (downscaled by `scale`), the camera matrix
/// of that image and where the camera is, and per object its measured image points and its pose
/// with covariance in the camera frame. A viewer lines the image up with its 3-D scene through
/// `k` and `robot_T_camera`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraImage {
    pub camera_id: String,
    /// Capture time of the frame, ns since the UNIX epoch.
    pub stamp_ns: u64,
    pub width: u32,
    pub height: u32,
    /// 8-bit grey pixels, row by row (`width × height` bytes).
    #[serde(with = "byte_data")]
    pub mono8: Vec<u8>,
    /// The image's size over the undistorted frame's (0 < scale ≤ 1).
    pub scale: f64,
    /// Camera matrix of this (downscaled, undistorted) image, row-major 3×3, px.
    pub k: [f64; 9],
    /// The frame the poses below are related to by `robot_T_camera` (`frame_id` of the camera's
    /// poses, e.g. `robot_base`).
    pub frame_id: String,
    /// `frame_id`'s transform of the camera: `[x y z qx qy qz qw]` (m, unit quaternion).
    pub robot_t_camera: [f64; 7],
    pub detections: Vec<ImageDetection>,
}

/// One object in a [`CameraImage`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageDetection {
    pub object_id: String,
    /// Measured image points in the [`CameraImage`]'s pixels.
    pub points: Vec<[f32; 2]>,
    /// `camera_T_object`: `[x y z qx qy qz qw]` (m, unit quaternion).
    pub camera_t_object: [f64; 7],
    /// 6×6 row-major covariance of that pose, camera frame, ROS order.
    pub covariance: Vec<f64>,
}

// ------------------------------------------------------------------------------------------------
// Agent run configuration (re-simulation)
// ------------------------------------------------------------------------------------------------

/// How the agent's policy picks its action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ActionMode {
    /// Sample from the squashed Gaussian (training).
    Stochastic,
    /// `tanh(mean)` (evaluation, `--eval`).
    Deterministic,
    /// ζ = 0 whatever the weights.
    Zero,
}

/// The hyperparameters an agent built its movement primitive with (method.md §5–§11).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrimitiveParams {
    /// KMP regularisation λ.
    pub lambda: f64,
    /// LC-KMP constraint weight β.
    pub beta: f64,
    /// RBF kernel length scale ℓ (in normalised time).
    pub length_scale: f64,
    /// Receding-horizon look-ahead h (reference steps).
    pub h: u32,
    pub gmm_components: u32,
    pub gmm_seed: u64,
    /// EU-KGRL switch index t_s (1-based).
    pub t_s: u32,
    /// EU-KGRL covariance modifier C_mod.
    pub c_mod: f64,
    /// External covariance Σ_E, row-major 2×2 in m² (from `--sigma-e` or the first target
    /// estimate); `None`: the simulation's Σ_g.
    pub sigma_e: Option<[f64; 4]>,
}

/// What an agent's control code is made of, put once at start on
/// `<prefix>/agent/<id>/config`: with the logged observations ([`TransitionBatch`]), weights
/// ([`PolicyWeights`]) and per-episode facts ([`EpisodeSummary::policy_version`],
/// [`EpisodeSummary::rng_word_pos`], [`EpisodeSummary::null_space_fallback`]) it is everything a
/// re-simulation of the agent needs (`robot-agent-tools resim`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentRunConfig {
    pub agent_id: String,
    pub method: Method,
    /// The hardware adapter's CLI name (`sim2d`, `external`, …).
    pub adapter: String,
    pub act_mode: ActionMode,
    /// Seed of the control loop's ChaCha8 RNG (`seed_from_u64`).
    pub loop_seed: u64,
    pub obs_dim: u32,
    /// Action dimension = the primitive's output dimension `O`.
    pub act_dim: u32,
    /// Episode horizon, steps.
    pub horizon: u32,
    pub primitive: PrimitiveParams,
    /// Where the demonstrations came from (`robot-agent/data/sim2d`, or the `--demos` paths).
    pub demos_source: String,
    /// Number of demonstrations and a 64-bit FNV-1a digest of them (per demonstration: rows and
    /// columns as u64 LE, then the values row-major as f64 LE bits); the demonstrations
    /// themselves are in the agent's [`PrimitiveSummary`].
    pub demos_count: u32,
    pub demos_digest: u64,
    /// FNV-1a digest of the primitive's null trajectory (ζ ≡ 0, `N × O`, row-major f64 LE bits):
    /// a rebuilt primitive must give the same one.
    pub null_trajectory_digest: u64,
    /// Every `state_every`-th step is published as an [`AgentState`] (with its commanded pose);
    /// 0 = none.
    pub state_every: u32,
    /// Fixed control rate, Hz (`None`: as fast as possible).
    pub rate_hz: Option<f64>,
    /// The agent acts with ζ = 0 after this long without fresh weights, s (`None`: never).
    pub weight_staleness_s: Option<f64>,
}
