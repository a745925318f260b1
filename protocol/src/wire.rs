//! The one encode / decode entry point.
//!
//! Wire layout: `postcard(Envelope)`. The header's `version` is the first field, so it is the
//! first varint on the wire and is read and checked before the rest is decoded.

use thiserror::Error;

use crate::messages::Envelope;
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

/// Decodes, checks the version, rejects trailing bytes, and validates the message.
pub fn decode(bytes: &[u8]) -> Result<Envelope, DecodeError> {
    let (version, _) = postcard::take_from_bytes::<u16>(bytes)
        .map_err(|e| DecodeError::Malformed(format!("no version field: {e}")))?;
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::VersionMismatch { expected: PROTOCOL_VERSION, found: version });
    }
    let (msg, rest) =
        postcard::take_from_bytes::<Envelope>(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if !rest.is_empty() {
        return Err(DecodeError::TrailingBytes(rest.len()));
    }
    msg.validate()?;
    Ok(msg)
}

/// Decodes and checks that the body is of the expected kind (see [`Body::kind`]).
pub fn decode_body(bytes: &[u8], expected: &'static str) -> Result<Envelope, DecodeError> {
    let msg = decode(bytes)?;
    let found = msg.body.kind();
    if found != expected {
        return Err(DecodeError::UnexpectedKind { expected, found });
    }
    Ok(msg)
}
