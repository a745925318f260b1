//! The errors of the agent's network runtime ([`crate::link`], [`crate::target`],
//! [`crate::external`]): a Zenoh declaration, put, query or close that failed, named by what it
//! was for; a key that cannot be formed from an id; a message that does not encode or decode; a
//! thread that could not start or panicked; a vision host that did not answer as asked.

/// Why a network operation of the agent failed.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// Zenoh refused or failed `what` (its error is a boxed error; its text is kept).
    #[error("zenoh: {what}: {message}")]
    Zenoh { what: &'static str, message: String },
    #[error(transparent)]
    Key(#[from] kgrl_protocol::KeyError),
    #[error(transparent)]
    Encode(#[from] kgrl_protocol::EncodeError),
    #[error(transparent)]
    Decode(#[from] kgrl_protocol::DecodeError),
    #[error("starting a thread: {0}")]
    Thread(#[from] std::io::Error),
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
    /// A peer answered, or failed to answer, in a way the agent cannot use (the message says how).
    #[error("{0}")]
    Answer(String),
    /// A setting the operation cannot work with (the message names it).
    #[error("{0}")]
    Setting(String),
}

/// Turns a Zenoh error into [`NetError::Zenoh`] for `what` (`.map_err(zenoh_error("declaring …"))`).
pub fn zenoh_error(what: &'static str) -> impl FnOnce(zenoh::Error) -> NetError {
    move |e| NetError::Zenoh { what, message: e.to_string() }
}
