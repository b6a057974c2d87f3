//! reach-calib (issue 27): the rig's geometry from what the head sees of a
//! flat surface while the robot moves it. The measurement model, the
//! unknowns, the gauge and the bounds are written down in
//! `docs/calibration.md`; this crate is that document in code.
//!
//! - [`model`]: the unknowns ([`model::Rig`], [`model::Plane`]), one
//!   observation ([`model::Observation`]: a flange pose and a sheet's image
//!   segment), the predicted image line and the residuals, with their
//!   analytic Jacobian.
//! - [`design`]: the motion, flange poses chosen within the limits so
//!   that the information grows fastest, each stripe in the image.
//! - [`report`]: `calibration.toml` (the config's forms; never a value the
//!   data did not determine) and `report.json`.
//! - [`segment`]: a stripe's peaks as a line and the segment they span.
//! - [`solve`]: Levenberg–Marquardt from several starts, with Huber
//!   weights; the Fisher information at the solution, each parameter's
//!   Cramér–Rao bound, and which parameters the data did not determine.
//!
//! Offline code (it allocates); never linked into reachd's loop.

pub mod design;
pub mod model;
pub mod report;
pub mod segment;
pub mod solve;
