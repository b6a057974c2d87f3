//! reach-launcher's library: what turns a scenario into the daemon's config
//! (the goal as a user teaches it, the gains and limits of the scenario),
//! and the plots' font. The `reach` binary, the tests and the benchmarks
//! all use it, so the daemon they start is configured one way.

pub mod control;
pub mod daemon_config;
pub mod fonts;
pub mod lockstep;
pub mod pairing_flight;
pub mod remote;
