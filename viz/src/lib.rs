//! # kgrl-viz
//!
//! Rerun logging for the EU-KGRL system (`rerun` crate 0.36.3, `sdk` feature only). This crate
//! opens recordings to a live viewer and/or a file ([`sink`]), draws covariances as ellipsoids
//! ([`ellipsoid`]) and turns the system's messages into entities with a default layout
//! ([`scene`]), with a robot controller's links in their own view ([`arm`]). The `viz` binary
//! subscribes to one key prefix over Zenoh and logs everything.

pub mod arm;
pub mod camera;
pub mod ellipsoid;
pub mod scene;
pub mod sink;

pub use sink::{open_recording, Output, Sink};
