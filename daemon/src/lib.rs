//! reach: laser-stripe visual servoing with quaternion normal estimation.
//!
//! This library is the servo core (method.md §2–5): pure, deterministic and
//! allocation-free after construction. `servo::Servo::step` is the one
//! entry point that the daemon `reachd`, the replay and the benchmarks call.
//! The `runtime` module holds the daemon's real-time loop and its helpers.

pub mod camera;
pub mod cli;
pub mod config;
pub mod control;
pub mod geometry;
pub mod intrinsics;
pub mod ipc;
pub mod jacobian;
pub mod linalg;
pub mod normal;
pub mod notify;
pub mod profile;
pub mod runtime;
pub mod servo;
pub mod sheet;
