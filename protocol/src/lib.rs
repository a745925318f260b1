//! # kgrl-protocol
//!
//! Every message that crosses a process boundary in the EU-KGRL system, the key expressions they
//! travel on, and the rules a received message must satisfy.
//!
//! * **Wire format**: [`postcard`] of an [`Envelope`] (a [`Header`] plus one [`Body`]). The
//!   protocol version is the first field on the wire and is checked before anything else is
//!   decoded, so a peer speaking another version gets [`DecodeError::VersionMismatch`] naming
//!   both versions instead of a confusing field error.
//! * **One entry point each way**: [`encode`] and [`decode`]. `decode` rejects trailing bytes and
//!   unknown versions, and runs [`Validate::validate`] on the body (finite numbers, consistent
//!   shapes, symmetric PSD covariances, unit quaternions, weight checksums).
//! * **Key expressions**: built in one place, [`keys::KeySpace`], under a configurable prefix.
//! * **Re-simulation**: an agent's log is complete enough to re-run its control code bit for bit
//!   (`robot-agent-tools resim`): [`AgentRunConfig`] (put once at start: method, act mode, loop seed,
//!   primitive parameters incl. Σ_E / t_s / C_mod, digests of the demonstrations and of the null
//!   trajectory), per episode [`EpisodeSummary`]'s policy version, RNG position and ζ = 0
//!   fallback, per step [`TransitionBatch`] (observations, actions) and [`AgentState`]
//!   (commanded pose, every `state_every`-th step).
//!
//! Units: positions in metres, angles in radians, covariances in m² / rad², times in
//! nanoseconds since the UNIX epoch (`stamp_ns`) unless a field says otherwise.
//!
//! ```
//! use kgrl_protocol::{decode, encode, Body, Command, CommandKind, CommandTarget, Envelope, Header};
//! let msg = Envelope::new(
//!     Header::new("operator", 7),
//!     Body::Command(Command { target: CommandTarget::All, kind: CommandKind::EStop }),
//! );
//! let bytes = encode(&msg).unwrap();
//! assert_eq!(decode(&bytes).unwrap(), msg);
//! ```

pub mod keys;
pub mod limits;
pub mod messages;
pub mod validate;
mod wire;

pub use keys::{KeyError, KeySpace};
pub use messages::*;
pub use validate::{check_covariance, Validate, ValidationError, COVARIANCE_TOLERANCE, QUATERNION_TOLERANCE};
pub use wire::{
    decode, decode_body, encode, encode_unvalidated, peek, peek_kind, peek_prefix, DecodeError, EncodeError,
    Preamble, PREAMBLE_BYTES,
};

/// The protocol version this build speaks. Bump on any change of a message's wire layout.
///
/// Version 5: [`AgentRunConfig`] (`<prefix>/agent/<id>/config`) and
/// [`EpisodeSummary::null_space_fallback`] / [`EpisodeSummary::rng_word_pos`], what a
/// re-simulation of an agent from its log needs.
///
/// Version 6: [`TransitionBatch::stream`] (a restarted agent is a new stream, accepted from its
/// first sequence number), [`TransitionBatch::oldest_kept`] (a gap the agent can no longer
/// fill is skipped and counted as lost), [`TransitionAck::stream`] / [`TransitionAck::durable_through`] (what
/// the learner's newest checkpoint holds: the agent keeps the rest for resending after a learner
/// crash), [`TrainingProgress::stream`] and [`AgentStatus::rejected_messages`].
///
/// Version 7: [`NamedTensor::data`] is one byte string of little-endian f32s (a byte-count
/// prefix, then the same bytes as before), so that a policy push is encoded and decoded by
/// copying instead of value by value.
///
/// Version 8: [`AgentStatus::link_errors`] / [`AgentStatus::last_link_error`] (errors of the
/// agent's link thread, counted instead of ending it) and [`LearnerMetrics::fault`] (a training
/// step that went non-finite and was refused). Decoding reads the kind and checks the size limit
/// of each kind ([`limits`]) before it deserialises a body.
///
/// Version 9: [`RobotStateReport::reflexes`] / [`RobotStateReport::reflex_force_n`] and
/// [`TargetPose::reflexes_seen`]: a controller's collision reflex, told apart from its faults
/// (an episode's collision, not an operator's stop) and acknowledged by the agent.
///
/// Version 10: [`RobotModel`] (the queryable `<prefix>/robot/<id>/model`) and [`RobotLinkPoses`]
/// (`<prefix>/robot/<id>/links`): a controller's links, their shapes and their poses, for viewers;
/// [`AgentStatus::corrected_actions`]: the policy outputs the agent had to clamp.
///
/// Version 11: [`CameraImage`] (`<prefix>/vision/<camera>/image`): what a camera saw, its
/// detections and poses, for viewers.
pub const PROTOCOL_VERSION: u16 = 11;
