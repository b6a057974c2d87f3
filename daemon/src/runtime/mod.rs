//! reachd's runtime: config, the fixed-rate loop, the helper thread that
//! logs and talks to systemd, and the real-time options.

pub mod config;
pub mod control_loop;
pub mod helper;
pub mod pool_alloc;
pub mod realtime;
