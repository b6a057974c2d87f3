//! reach-rt: what turns the method into a running daemon (architecture.md,
//! reachd): iceoryx2 ports and services (`ipc`), the daemon config
//! (`config`), the loop driver (`control_loop`), the helper thread that logs
//! and talks to systemd (`helper`, `notify`), real-time settings
//! (`realtime`) and the loop allocator (`pool_alloc`). The one crate of
//! reach that holds `unsafe`; every block says why it is sound.

pub mod cli;
pub mod config;
pub mod control_loop;
pub mod helper;
pub mod ipc;
pub mod notify;
pub mod pool_alloc;
pub mod realtime;
pub mod relay;
