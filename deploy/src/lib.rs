//! # kgrl-deploy
//!
//! The launcher of the EU-KGRL system and what every process shares to join it:
//!
//! * [`session`] — the Zenoh session flags and configuration of every binary;
//! * [`shared_memory`] — the learner's policy pushes through shared memory to same-host agents;
//! * [`acl`] — `kgrl config router`: the learner host's router config and access control for a fleet;
//! * [`run`] — one training run: learner + agents as OS processes over loopback Zenoh;
//! * [`study`] — the experiment runner (methods × seeds, `--jobs`), `summary.json`;
//! * [`insertion_study`] — the connector-insertion studies (R1, the estimate-error sweep);
//! * [`record`] — what the launcher records (episode CSV, trajectories) and reads back;
//! * [`mcap_log`] — MCAP logs of the Zenoh traffic (`--mcap FILE`, the launcher's `run.mcap`);
//! * [`log_tool`] — `kgrl log`: list, summary, filter and replay of those logs;
//! * [`plots`] — the study's PNG figures (plotters);
//! * [`stats`] — moving averages and confidence bands;
//! * [`operator`] — the human-in-the-loop terminal tool (`kgrl operator`);
//! * [`fleet_bench`] — `kgrl bench fleet`: N agents feeding one learner;
//! * [`estop_bench`] — `kgrl bench estop`: an agent's e-stop latency, quiet and under a flood;
//! * [`ros2`] — `kgrl ros2-bridge`: poses as ROS 2 topics for a ROS 2 Jazzy system on rmw_zenoh.

pub mod acl;
pub mod estop_bench;
pub mod fleet_bench;
pub mod insertion_study;
pub mod log_tool;
pub mod mcap_log;
pub mod operator;
pub mod plots;
pub mod record;
pub mod ros2;
pub mod run;
pub mod session;
pub mod shared_memory;
pub mod signals;
pub mod stack_bench;
pub mod stats;
pub mod study;

pub use mcap_log::{McapRecorder, RecorderStats};
pub use session::{ConnectArgs, SecurityArgs, SessionError};
