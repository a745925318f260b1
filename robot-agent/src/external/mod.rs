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
//! A **collision reflex** is not a fault: a controller that stops on a contact force over its
//! threshold counts it in `reflexes` (with the force in `reflex_force_n`) and holds where it
//! stopped. The agent ends the episode as a collision ([`crate::task::AdapterFault::Collision`],
//! the insertion task's `−50`), resets as usual and acknowledges the reflex in every target
//! from then on (`TargetPose::reflexes_seen`); the controller follows targets again from the
//! first one that does. Reflexes from before the agent's first report are not its own.
//!
//! With [`ExternalConfig::wrench`] the adapter needs a wrench in every report and says it has a
//! force-torque sensor: the 6-D insertion task runs over it exactly as over the simulator in
//! this process.
//!
//! [`ros2`] is the same adapter over a ROS 2 robot's topics through rmw_zenoh
//! (`--adapter ros2 | ros2-insertion`): `PoseStamped`/`WrenchStamped` in, `PoseStamped` out, with
//! the same staleness and fault semantics.
//!
//! [`controller`] is the reference controller (`robot-agent point-mass`): a point mass under an
//! impedance law at 1 kHz. `sim-arm` (crate `kgrl-sim-arm`) is a Franka Emika Panda in MuJoCo
//! under a Cartesian impedance controller in joint torques, with a flange force-torque sensor
//! and a collision reflex.

pub mod adapter;
pub mod controller;
pub mod ros2;
pub mod slot;

pub use adapter::{ExternalConfig, ExternalRobot, CLOCK_CHECK_WINDOW, CLOCK_TOLERANCE};
pub use controller::{run_point_mass, PointMass, PointMassConfig, TargetInbox};
pub use ros2::Ros2Link;
pub use slot::LatestSlot;
