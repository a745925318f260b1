//! The learner crate's integration tests as one binary: a binary per file linked libtorch and
//! the whole crate once per file (issue 32 item 8).

#[path = "../common/mod.rs"]
mod common;

mod buffer;
mod checkpoint;
mod config;
mod export;
mod golden;
mod pendulum;
mod scheduler;
mod service_e2e;
mod tch_smoke;
mod update;
