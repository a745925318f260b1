//! # kgrl-ros2
//!
//! ROS 2 interop, apart from the processes and the launcher: the vision pose and the agents' commanded poses as ordinary ROS 2 topics to a
//! ROS 2 Jazzy system on `rmw_zenoh` (`kgrl ros2-bridge`).
//!
//! * [`cdr`] — `geometry_msgs/msg/PoseStamped` and `PoseWithCovarianceStamped` in CDR;
//! * [`rmw_zenoh`] — rmw_zenoh's key expressions, attachment, liveliness tokens and gids;
//! * [`bridge`] — the bridge: fleet messages in, ROS 2 samples out.

pub mod bridge;
pub mod cdr;
pub mod rmw_zenoh;

pub use bridge::{run, BridgeError, BridgeOptions, BridgeStats, RosNode};
