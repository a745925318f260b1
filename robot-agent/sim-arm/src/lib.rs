//! `sim-arm`: a real arm model in a real physics engine behind the robot agent's `external`
//! interface — the Franka Emika Panda (MuJoCo Menagerie's model, from the `gym-hil` wheel) in
//! MuJoCo 3.17, holding a plug over a port, under a Cartesian impedance controller in joint
//! torques at 1 kHz, in its own process as a real arm's controller is.
//!
//! | module | what |
//! |---|---|
//! | [`scene`] | the MJCF: the Panda's file plus the plug, the F/T sensor and the port |
//! | [`arm`] | the compiled model: state, Jacobian, bias forces, the load-compensated F/T |
//! | [`impedance`] | the torque law `τ = Jᵀ(K e − D ẋ) + c(q, q̇) + null-space posture` |
//! | [`controller`] | targets, limits, the collision reflex, the state report |
//! | [`server`] | the Zenoh loop, paced to the wall clock or as fast as possible |
//! | [`viewer`] | the links and their shapes for viewers ([`kgrl_protocol::RobotModel`]) and their poses |
//!
//! Nothing of MuJoCo enters the `robot-agent` binary: the agent talks to this process through
//! `RobotStateReport` / `TargetPose` only (`kgrl_robot_agent::external`).

pub mod arm;
pub mod controller;
pub mod impedance;
pub mod scene;
pub mod server;
pub mod viewer;
