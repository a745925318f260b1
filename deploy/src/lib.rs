//! # kgrl-deploy
//!
//! The launcher of the EU-KGRL system, on top of the crate graph: nothing depends on it. What
//! every process shares lives below it, in `kgrl-session` (connection flags, sessions, shared
//! memory, signals) and `kgrl-log` (MCAP logs, run records); the ROS 2 bridge is `kgrl-ros2`.
//!
//! * [`acl`] — `kgrl config router`: the learner host's router config and access control for a fleet;
//! * [`run`] — one training run: learner + agents as OS processes over loopback Zenoh;
//! * [`study`] — the experiment runner (methods × seeds, `--jobs`), `summary.json`;
//! * [`insertion_study`] — the connector-insertion studies (R1, the estimate-error sweep);
//! * [`plots`] — the study's PNG figures (plotters);
//! * [`provenance`] — what each run was made with (binaries' sha256, commit, command, settings);
//! * [`stats`] — moving averages and confidence bands;
//! * [`operator`] — the human-in-the-loop terminal tool (`kgrl operator`);
//! * [`fleet_bench`] — `kgrl bench fleet`: N agents feeding one learner;
//! * [`estop_bench`] — `kgrl bench estop`: an agent's e-stop latency, quiet and under a flood;

pub mod acl;
pub mod estop_bench;
pub mod fleet_bench;
pub mod insertion_study;
pub mod operator;
pub mod plots;
pub mod provenance;
pub mod run;
pub mod stack_bench;
pub mod stats;
pub mod study;
