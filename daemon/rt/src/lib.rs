//! reach-rt: what turns the method into a running daemon (architecture.md,
//! reachd): the daemon config (`config`), the loop driver (`control_loop`),
//! the helper thread that logs and talks to systemd (`helper`), real-time
//! settings (`realtime`) and the loop allocator (`pool_alloc`). The generic
//! iceoryx2 helpers (`ipc`, `cli`, `notify`) live in reach-ipc, which the
//! emulator links without linking the method; they are re-exported here so
//! the daemon's code names them as before. Every `unsafe` block says why it
//! is sound.

pub use reach_ipc::{cli, ipc, notify};

pub mod config;
pub mod control_loop;
pub mod helper;
pub mod pairing;
/// The loop allocator, in its own crate so other hot loops (reach-cam) use
/// it without the rest of reach-rt.
pub use reach_alloc as pool_alloc;
pub mod realtime;
pub mod relay;
