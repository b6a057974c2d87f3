//! reach-ipc: the generic iceoryx2 side of every reach process
//! (architecture.md, "Services"): the node, the services opened with one set
//! of limits, the namespace, the monotonic clock, the event wait, dead-node
//! cleanup and the deployment's iceoryx2 config (`ipc`), the operator's
//! client of `{ns}/control` (`control`), the lockstep protocol between the
//! emulator and the daemon (`lockstep`), argument parsing and logging
//! (`cli`) and the systemd notify protocol (`notify`).
//!
//! It holds no method: reach-sim links it (and ipc_types) without linking
//! reach-core, so the emulator stays an independent oracle of the daemon.
//! Its `unsafe` blocks (polling a listener's descriptor) say why they are
//! sound.

pub mod cli;
pub mod control;
pub mod ipc;
pub mod lockstep;
pub mod notify;
