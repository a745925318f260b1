//! [`ServiceError`]: why the `learner` service could not start, run or stop cleanly.

use std::path::PathBuf;

use kgrl_log::McapLogError;
use kgrl_session::SessionError;

use super::config::SettingsError;
use crate::checkpoint::CheckpointError;
use crate::learner::LearnerError;

/// Why [`super::run`] (or the training thread it starts) failed. Each message names the step,
/// the file or the Zenoh entity involved.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// A SIGINT / SIGTERM handler could not be installed.
    #[error("installing the {signal} handler: {error}")]
    Signal { signal: &'static str, error: std::io::Error },
    /// The connection flags or their Zenoh config file are refused.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// The learner's settings are refused (`[env]` shapes or input limits).
    #[error(transparent)]
    Settings(#[from] SettingsError),
    /// A Zenoh call failed (`what`: opening the session, declaring the policy queryable, …).
    #[error("{what}: {message}")]
    Zenoh { what: &'static str, message: String },
    /// The `--mcap` recording could not start or be finished.
    #[error(transparent)]
    Recording(#[from] McapLogError),
    /// The TQC learner could not be built from the settings.
    #[error("building the learner: {0}")]
    Learner(#[from] LearnerError),
    /// A checkpoint could not be listed, restored or written.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// `--resume` found checkpoints, none of them usable.
    #[error(
        "--resume: no usable checkpoint in {} (every one is damaged or of another configuration)",
        dir.display()
    )]
    NoUsableCheckpoint { dir: PathBuf },
    /// The service state (ack table, counters) in or beside a checkpoint is not readable.
    #[error("the service state in {}: {error}", path.display())]
    ServiceState { path: PathBuf, error: serde_json::Error },
    /// Serialising the service state for a checkpoint failed.
    #[error("serialising the service state: {0}")]
    SerialiseState(serde_json::Error),
    /// A file beside the checkpoints could not be read or written (`what`: reading, writing, listing).
    #[error("{what} {}: {error}", path.display())]
    Io { what: &'static str, path: PathBuf, error: std::io::Error },
    /// The training thread could not be started.
    #[error("starting the training thread: {0}")]
    SpawnTrainer(std::io::Error),
    /// The training thread failed while building or restoring the learner (its message).
    #[error("learner start failed: {0}")]
    Start(String),
    /// The training thread ended without saying whether it started.
    #[error("the training thread ended before it was ready")]
    TrainerGone,
    /// The training thread panicked (its message is in the log).
    #[error("the training thread panicked")]
    TrainerPanicked,
    /// A gradient step gave a non-finite loss earlier: no final checkpoint was written.
    #[error("{0}: no final checkpoint of a non-finite state (the newest one on disk is the last good one)")]
    NonFinite(String),
    /// The final checkpoint could not be written.
    #[error("final checkpoint: {0}")]
    FinalCheckpoint(Box<ServiceError>),
}

/// Maps a Zenoh error to [`ServiceError::Zenoh`] naming `what` failed.
pub(crate) fn zenoh_error<E: std::fmt::Display>(what: &'static str) -> impl FnOnce(E) -> ServiceError {
    move |e| ServiceError::Zenoh { what, message: e.to_string() }
}
