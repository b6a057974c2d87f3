//! reach-cam's library: its config, the checks a frame must pass, and the
//! sub-pixel stripe extraction (issue 24; architecture.md, "Processes beyond
//! the emulated cell"). The binary acquires frames and publishes what this
//! finds; tests and benchmarks call it directly.

pub mod check;
pub mod config;
pub mod extract;
pub mod frames;
#[cfg(feature = "gige")]
pub mod gige;
