//! # kgrl-log
//!
//! What the EU-KGRL processes record of their traffic, below the processes and the launcher,
//! without heavy dependencies (the robot agent links it):
//!
//! * [`mcap_writer`] — a small MCAP writer from the specification (chunks, indexes, summary);
//! * [`recorder`] — MCAP logs of the Zenoh traffic (`--mcap FILE` on every binary, the launcher's
//!   `run.mcap`): [`McapRecorder`], [`McapLogWriter`];
//! * [`records`] — the launcher's run records (episode CSV, trajectories) and their readers.
//!
//! Reading the logs (`kgrl log`, `resim`) is `kgrl-log-tools`.

pub mod mcap_writer;
pub mod recorder;
pub mod records;

pub use recorder::{McapLogError, McapLogWriter, McapRecorder, RecorderStats};
