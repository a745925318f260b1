//! Contact-rich connector insertion in simulation (method.md §14.2): an RJ45-like plug on a
//! Cartesian-impedance arm, a port with clearance and an entry chamfer, penalty contact with
//! stick–slip friction, a noisy force–torque sensor, the thesis's 19-D observation, force cost
//! and collision rule, and the seeded demonstrations.
//!
//! | module | what |
//! |---|---|
//! | [`pose`] | `[x y z a_z a_y a_x]` poses, frame changes, angle unwrapping |
//! | [`contact`] | plug and port geometry, the penalty contact model |
//! | [`sim`] | the impedance-controlled arm at 1 kHz; the `HardwareAdapter` |
//! | [`task`] | observation, reward, success, collision, estimated target frame |
//! | [`demos`] | the five seeded demonstrations |
//! | [`setup`] | the LC-NS-KMP primitive with the `±2 cm` constraints and `Σ_E` |
//! | [`overrides`] | the settings flags override (primitive hyperparameters, rules, Σ_E), checked once |
//!
//! A real arm uses the same [`task::InsertionTask`] through the `external` adapter: the task only
//! needs poses, a wrench and a collision report from its adapter.

pub mod contact;
pub mod demos;
pub mod overrides;
pub mod pose;
pub mod setup;
pub mod sim;
pub mod task;

pub use contact::{ContactParams, PlugContact, PortGeometry};
pub use sim::{ImpedanceParams, InsertionParams, InsertionSim};
pub use task::{EstimateSchedule, InsertionRules, InsertionTask, ObservationScaling};
