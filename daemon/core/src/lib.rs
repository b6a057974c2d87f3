//! reach-core: the method of method.md, pure and deterministic.
//!
//! Camera and lines (§2), light sheets and reverse projection (§2–3),
//! stripe profiles (§3), quaternion normal estimation (§3), Jacobians (§4),
//! the control laws (§5), the intrinsics estimators (§6) and the `Servo`
//! that runs them per sample. No I/O, no clocks, no threads: the daemon,
//! the replay and the benchmarks all call `servo::Servo::step` on the same
//! inputs and get the same bits. Allocation-free after construction.
#![forbid(unsafe_code)]

pub mod camera;
pub mod control;
pub mod face_motion;
pub mod face_spin;
pub mod geometry;
pub mod intrinsics;
pub mod jacobian;
pub mod linalg;
pub mod normal;
pub mod profile;
pub mod rig;
pub mod servo;
pub mod sheet;
