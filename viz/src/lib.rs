//! # kgrl-viz
//!
//! Rerun logging for the EU-KGRL system (`rerun` crate 0.36.3, `sdk` feature only). This crate
//! opens recordings ([`sink`]) and draws covariances as ellipsoids ([`ellipsoid`]); the viewer
//! process that subscribes to the system's Zenoh topics builds on it.

pub mod ellipsoid;
pub mod sink;

pub use sink::{open_recording, Sink};
