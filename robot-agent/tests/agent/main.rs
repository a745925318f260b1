//! The agent crate's integration tests as one binary: a binary per file linked the whole crate
//! once per file (issue 32 item 8). The allocation-counting tests (`alloc_free.rs`,
//! `*_alloc_free.rs`) stay separate binaries: each installs its own global allocator.

#[path = "../common/mod.rs"]
mod common;

mod case;
mod constraints_hold;
mod demos;
mod external_clock;
mod external_reflex;
mod link_e2e;
mod properties;
mod queue_waker;
mod receding;
mod resim;
mod run_cli;
mod sim2d;
mod target_estimates;
