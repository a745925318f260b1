//! # kgrl-deploy
//!
//! The launcher of the EU-KGRL system and what every process shares to join it:
//!
//! * [`session`] — the Zenoh session flags and configuration of every binary;
//! * [`run`] — one training run: learner + agents as OS processes over loopback Zenoh;
//! * [`study`] — the experiment runner (methods × seeds, `--jobs`), `summary.json`;
//! * [`record`] — what the launcher records (episode CSV, trajectories) and reads back;
//! * [`plots`] — the study's PNG figures (plotters);
//! * [`stats`] — moving averages and confidence bands;
//! * [`operator`] — the human-in-the-loop terminal tool (`kgrl operator`).

pub mod operator;
pub mod plots;
pub mod record;
pub mod run;
pub mod session;
pub mod stats;
pub mod study;

pub use session::{ConnectArgs, SessionError};
