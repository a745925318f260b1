//! The thesis's 2-D simulation (method.md §14.1): geometry, step rules, goal sampling and the
//! seeded demonstration generator.

pub mod demos;
pub mod geometry;
pub mod peer_case;
pub mod sim;

pub use geometry::{RestrictedZone, Sim2dGeometry, Wall};
pub use sim::{GoalSampler, MoveScore, Sim2d, Sim2dRules, Sim2dStep};
pub mod scene_task;
pub mod setup;

pub use scene_task::Sim2dSceneTask;
