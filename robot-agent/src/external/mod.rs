//! The `external` hardware adapter: a robot controller in its own process, over Zenoh.
//!
//! # The interface (protocol crate types, `<prefix>` = the agent's key prefix)
//!
//! | key | message | direction |
//! |---|---|---|
//! | `<prefix>/robot/<robot>/state` | [`kgrl_protocol::RobotStateReport`] | controller → agent, at the controller's rate |
//! | `<prefix>/robot/<robot>/target` | [`kgrl_protocol::TargetPose`] | agent → controller, once per control step |
//!
//! A controller must publish its measured pose (the agent's output space: `O` entries) and
//! velocity at a steady rate, apply the newest target it receives (ignoring any with a lower `seq`
//! than one it applied), and report faults in `fault` while it holds position. The agent
//! ([`ExternalRobot`]) treats a report older than its staleness limit as a fault: it stops
//! commanding, says `Fault` with the reason in its `AgentStatus`, and waits for the operator's
//! `Start` before it resets the robot and runs the next episode.
//!
//! [`controller`] is the reference controller (`robot-agent point-mass`): a point mass under an
//! impedance law at 1 kHz.

pub mod adapter;
pub mod controller;
pub mod slot;

pub use adapter::{ExternalConfig, ExternalRobot};
pub use controller::{run_point_mass, PointMass, PointMassConfig};
pub use slot::LatestSlot;
