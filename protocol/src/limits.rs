//! Documented limits on what a received message may be, checked *before* any costly work.
//!
//! [`crate::decode`] reads the version, the header and the body's kind first (a few bytes), then
//! refuses a payload longer than its kind's [`max_message_bytes`] before deserialising it, and
//! validation checks every dimension against the limits below before it walks any data (the
//! O(n³) PSD check of a covariance runs only on a matrix of at most [`MAX_COVARIANCE_DIM`] rows).
//! So a flood of oversized or malformed messages costs a receiver a length comparison each, and a
//! small message behind a large one (an e-stop behind forged weights) is not held up by it.
//!
//! | kind | largest payload | why |
//! |---|---|---|
//! | `Command`, `TransitionAck`, `TrainingProgress`, `EstimateRequest`, `TargetPose` | 4 KiB | a few ids and numbers |
//! | `PoseWithCovariance`, `RobotStateReport`, `AgentState`, `AgentStatus`, `VisionStatus`, `EpisodeSummary`, `LearnerMetrics`, `AgentRunConfig` | 64 KiB | ids, a 6×6 covariance, fault strings |
//! | `TransitionBatch` | 16 MiB | [`MAX_BATCH_TRANSITIONS`] steps of [`MAX_OBS_DIM`] observations |
//! | `PolicyWeights` | 64 MiB | the thesis's 2×256 actor is 0.3 MiB; the size limit, not the layer limits, bounds the largest actor |
//! | `PrimitiveSummary` | 64 MiB | demonstrations, reference and per-step projectors |
//! | `RobotModel` | 64 MiB | link meshes (the Panda with its gripper, the plug and the port: 6.0 MiB encoded) |
//! | `RobotLinkPoses` | 64 KiB | a pose per link |
//! | `CameraImage` | 16 MiB | a grey image of at most [`MAX_IMAGE_SIDE`]² pixels (a downscaled 640×480 frame is 77 KiB) |
//!
//! | dimension | limit |
//! |---|---|
//! | observation (`obs_dim`) | [`MAX_OBS_DIM`] |
//! | action (`act_dim`), primitive output `O` | [`MAX_ACT_DIM`] |
//! | hidden layers / width of an actor | [`MAX_HIDDEN_LAYERS`] / [`MAX_HIDDEN_WIDTH`] |
//! | transitions in one batch | [`MAX_BATCH_TRANSITIONS`] |
//! | a covariance's rows | [`MAX_COVARIANCE_DIM`] |
//! | an id (agent, camera, object, sender) | [`MAX_ID_BYTES`] bytes |
//! | a fault or reason string | [`MAX_TEXT_BYTES`] bytes |
//! | links of a robot model (and link poses) | [`MAX_ROBOT_LINKS`] |
//! | a camera image's width and height; its objects; an object's image points | [`MAX_IMAGE_SIDE`]; [`MAX_IMAGE_DETECTIONS`]; [`MAX_IMAGE_POINTS`] |

/// Largest observation dimension of a transition or an actor.
pub const MAX_OBS_DIM: usize = 1024;
/// Largest action dimension (the null-space action ζ; the primitive's output `O`).
pub const MAX_ACT_DIM: usize = 64;
/// Most hidden layers of an actor.
pub const MAX_HIDDEN_LAYERS: usize = 8;
/// Widest hidden layer of an actor.
pub const MAX_HIDDEN_WIDTH: usize = 4096;
/// Most transitions in one [`crate::TransitionBatch`].
pub const MAX_BATCH_TRANSITIONS: usize = 65_536;
/// Most rows of a covariance the protocol checks for PSD (Σ of a pose is 6×6; a GMM component of
/// the primitive is `(1 + O)²`).
pub const MAX_COVARIANCE_DIM: usize = 1 + MAX_ACT_DIM;
/// Longest id (a Zenoh key chunk) in bytes.
pub const MAX_ID_BYTES: usize = 128;
/// Longest free-text field (a fault, a reason) in bytes.
pub const MAX_TEXT_BYTES: usize = 4096;
/// Most links of a [`crate::RobotModel`] (the Panda with its gripper and the plug has 24 bodies).
pub const MAX_ROBOT_LINKS: usize = 512;

/// Widest and tallest [`crate::CameraImage`] (px).
pub const MAX_IMAGE_SIDE: usize = 4096;
/// Most objects in one [`crate::CameraImage`].
pub const MAX_IMAGE_DETECTIONS: usize = 64;
/// Most image points of one object in a [`crate::CameraImage`].
pub const MAX_IMAGE_POINTS: usize = 4096;

const KIB: usize = 1024;
const MIB: usize = 1024 * KIB;

/// The largest encoded message of `kind` (see [`crate::Body::kind`]) a receiver accepts, bytes.
pub fn max_message_bytes(kind: &str) -> usize {
    match kind {
        "Command" | "TransitionAck" | "TrainingProgress" | "EstimateRequest" | "TargetPose" => 4 * KIB,
        "TransitionBatch" | "CameraImage" => 16 * MIB,
        "PolicyWeights" | "PrimitiveSummary" | "RobotModel" => 64 * MIB,
        _ => 64 * KIB,
    }
}
