//! # kgrl-session
//!
//! What every process of the EU-KGRL system shares to join it, below the processes and the
//! launcher (nothing here depends on a binary's crate):
//!
//! * [`connect`] — the connection flags every binary flattens ([`ConnectArgs`], `--mode` as a
//!   [`Mode`]), the Zenoh config they build and one blocking ([`ConnectArgs::open_blocking`]) and
//!   one async ([`ConnectArgs::open`]) way to open a session;
//! * [`shared_memory`] — the learner's policy pushes through shared memory to same-host agents;
//! * [`signals`] — SIGINT / SIGTERM as a stop flag, and logging set-up;
//! * [`machine`] — the machine description benches and studies record.

pub mod connect;
pub mod machine;
pub mod shared_memory;
pub mod signals;

pub use connect::{free_loopback_port, ConnectArgs, Mode, SecurityArgs, SessionError};
pub use machine::machine;
