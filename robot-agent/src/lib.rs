//! # kgrl-robot-agent
//!
//! The lean, embedded-style robot agent of the EU-KGRL system: it evaluates LC-NS-KMP plus the
//! current policy at a fixed control rate behind a hardware-adapter trait and streams transitions.
//! Pure Rust (nalgebra, clarabel): no libtorch, OpenCV or ONNX Runtime in this crate.
//!
//! [`resim`] re-runs the control code on a logged run's inputs and checks that it reproduces the
//! logged actions and commanded poses bit for bit (`robot-agent-tools resim`).

pub mod control;
pub mod episode_history;
pub mod event_count;
pub mod external;
pub mod insertion;
pub mod link;
pub mod net;
pub mod policy;
pub mod primitives;
pub mod record;
pub mod resim;
pub mod run_settings;
pub mod scenario;
pub mod sim2d;
pub mod summary;
pub mod target;
pub mod task;
