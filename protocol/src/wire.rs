//! The one encode / decode entry point.
//!
//! Wire layout: `postcard(Envelope)`. The header's `version` is the first field, so it is the
//! first varint on the wire and is read and checked before the rest is decoded.

use thiserror::Error;

use crate::limits::max_message_bytes;
use crate::messages::{Body, Envelope, Header};
use crate::validate::{Validate, ValidationError};
use crate::PROTOCOL_VERSION;

/// Why bytes could not be turned into a message.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum DecodeError {
    #[error(
        "protocol version mismatch: this build speaks version {expected}, the message is version {found}"
    )]
    VersionMismatch { expected: u16, found: u16 },
    #[error("malformed message: {0}")]
    Malformed(String),
    #[error("{0} trailing bytes after the message")]
    TrailingBytes(usize),
    #[error("invalid message: {0}")]
    Invalid(#[from] ValidationError),
    #[error("{kind} message of {bytes} bytes is over its limit of {limit} bytes")]
    TooLarge { kind: &'static str, bytes: usize, limit: usize },
    #[error("expected a {expected} message, got {found}")]
    UnexpectedKind { expected: &'static str, found: &'static str },
}

/// Why a message could not be encoded.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EncodeError {
    #[error("refusing to send an invalid message: {0}")]
    Invalid(#[from] ValidationError),
    #[error("refusing to send version {found}; this build speaks version {expected}")]
    WrongVersion { expected: u16, found: u16 },
    #[error("serialisation failed: {0}")]
    Serialize(String),
}

/// Validates and serialises a message.
pub fn encode(msg: &Envelope) -> Result<Vec<u8>, EncodeError> {
    if msg.header.version != PROTOCOL_VERSION {
        return Err(EncodeError::WrongVersion { expected: PROTOCOL_VERSION, found: msg.header.version });
    }
    msg.validate()?;
    encode_unvalidated(msg)
}

/// Serialises without any check. For tests and fuzzing that need to produce bad messages;
/// production code uses [`encode`].
pub fn encode_unvalidated(msg: &Envelope) -> Result<Vec<u8>, EncodeError> {
    postcard::to_allocvec(msg).map_err(|e| EncodeError::Serialize(e.to_string()))
}

/// What the first bytes of a payload say: its protocol version, its header and its body's kind,
/// read without decoding the body (a few bytes whatever the payload's size).
#[derive(Debug, Clone, PartialEq)]
pub struct Preamble {
    pub header: Header,
    /// [`Body::kind`] of the body that follows.
    pub kind: &'static str,
}

/// Reads the version, the header and the body's kind, and checks the payload's length against
/// the kind's limit ([`crate::limits::max_message_bytes`]): everything [`decode`] checks before
/// it deserialises or validates the body.
pub fn peek(bytes: &[u8]) -> Result<Preamble, DecodeError> {
    // Only the first bytes: a header claiming a sender of megabytes fails here, unread.
    peek_prefix(&bytes[..bytes.len().min(PREAMBLE_BYTES)], bytes.len())
}

/// Bytes enough for any header and the kind after it ([`peek_prefix`]): the version, a sender
/// id of at most [`crate::limits::MAX_ID_BYTES`], two 64-bit varints, the kind's varint.
pub const PREAMBLE_BYTES: usize = 3 + 2 + crate::limits::MAX_ID_BYTES + 10 + 10 + 5;

/// [`peek`] on the first bytes of a payload of `total_len` bytes (at least [`PREAMBLE_BYTES`]
/// of them, or all): a receiver refuses a message of the wrong version, kind or size without
/// copying the rest of it out of its transport buffers.
pub fn peek_prefix(prefix: &[u8], total_len: usize) -> Result<Preamble, DecodeError> {
    let bytes = prefix;
    let (version, _) = postcard::take_from_bytes::<u16>(bytes)
        .map_err(|e| DecodeError::Malformed(format!("no version field: {e}")))?;
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::VersionMismatch { expected: PROTOCOL_VERSION, found: version });
    }
    let (header, rest) = postcard::take_from_bytes::<Header>(bytes)
        .map_err(|e| DecodeError::Malformed(format!("header: {e}")))?;
    let (variant, _) = postcard::take_from_bytes::<u32>(rest)
        .map_err(|e| DecodeError::Malformed(format!("no message kind: {e}")))?;
    let kind = *Body::KINDS
        .get(variant as usize)
        .ok_or_else(|| DecodeError::Malformed(format!("unknown message kind {variant}")))?;
    let limit = max_message_bytes(kind);
    if total_len > limit {
        return Err(DecodeError::TooLarge { kind, bytes: total_len, limit });
    }
    Ok(Preamble { header, kind })
}

/// Decodes, checks the version, the size limit of the message's kind, rejects trailing bytes,
/// and validates the message.
pub fn decode(bytes: &[u8]) -> Result<Envelope, DecodeError> {
    peek(bytes)?;
    decode_checked(bytes)
}

fn decode_checked(bytes: &[u8]) -> Result<Envelope, DecodeError> {
    let (msg, rest) =
        postcard::take_from_bytes::<Envelope>(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if !rest.is_empty() {
        return Err(DecodeError::TrailingBytes(rest.len()));
    }
    msg.validate()?;
    Ok(msg)
}

/// Decodes a message that must be of kind `expected` (see [`Body::kind`]). The kind and the size
/// limit are checked from the first bytes ([`peek`]), before the body is deserialised or
/// validated: a message of another kind costs the receiver nothing more.
pub fn decode_body(bytes: &[u8], expected: &'static str) -> Result<Envelope, DecodeError> {
    peek_kind(&bytes[..bytes.len().min(PREAMBLE_BYTES)], bytes.len(), expected)?;
    decode_checked(bytes)
}

/// [`peek_prefix`], and the body must be of kind `expected`: what [`decode_body`] checks before
/// it decodes, for a receiver that holds only the first bytes of a payload.
pub fn peek_kind(prefix: &[u8], total_len: usize, expected: &'static str) -> Result<Preamble, DecodeError> {
    let p = peek_prefix(prefix, total_len)?;
    if p.kind != expected {
        return Err(DecodeError::UnexpectedKind { expected, found: p.kind });
    }
    Ok(p)
}
