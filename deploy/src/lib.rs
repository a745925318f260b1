//! # kgrl-deploy
//!
//! The launcher of the EU-KGRL system and what every process shares to join it: the Zenoh
//! session flags and configuration ([`session`]).

pub mod session;

pub use session::{ConnectArgs, SessionError};
