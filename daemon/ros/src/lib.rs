//! reach-ros (issue 25; architecture.md, "Processes beyond the emulated
//! cell"): reach on a ROS 2 cell, as a ROS 2 node that stock ROS 2 nodes
//! see as one of their own: over DDS (ros2-client on RustDDS), or over
//! rmw_zenoh's wire format on a Zenoh session ([`rmw_zenoh`]).
//!
//! - `{ns}/command` → `geometry_msgs/TwistStamped` on MoveIt Servo's input:
//!   the end-effector twist that moves the camera as reachd commanded,
//!   through the camera mount read from TF ([`geometry::ee_twist_for_camera`]),
//!   stamped in ROS time; a halt goes out as one zero twist, then nothing;
//!   an old or late command is never sent.
//! - `/tf` + `/tf_static` → [`tf::TfTree`] → `RobotState` on
//!   `{ns}/robot_state` (the camera in the base frame, stamps mapped to
//!   CLOCK_MONOTONIC); a missing, stale or malformed transform publishes
//!   nothing, so reachd halts on staleness as with any robot.
//! - `{ns}/status` → `/reach/status` (`diagnostic_msgs/DiagnosticStatus`);
//!   `/reach/{arm,disarm,teach}` (`std_srvs/Trigger`) → `{ns}/control`.
//!
//! It is a process of its own, never linked into reachd, and sits on the
//! far side of iceoryx2 services: it cannot stall the loop. It holds no
//! method code; it translates.

pub mod command;
pub mod config;
pub mod counters;
pub mod dds_endpoint;
pub mod geometry;
pub mod msg;
pub mod rmw_zenoh;
pub mod status;
pub mod tf;
