//! reach-bridge (architecture.md, "Beyond one machine"): the cell's
//! iceoryx2 streams on Zenoh under `reach/{cell}/…`, as the same JSON
//! documents as the MCAP channels, each at its configured rate; and a
//! Zenoh queryable `reach/{cell}/control` that forwards Arm / Disarm /
//! Teach / GetStatus to `{ns}/control` (only when the config enables remote
//! control; status is always answered).
//!
//! It is a separate process with its own threads: the iceoryx2 side polls
//! the subscribers and hands each forwarded document to a bounded queue
//! that drops the oldest when Zenoh stalls, a second thread puts them on
//! Zenoh with congestion control `Drop`, a third serves the queryable. A
//! bridge that dies or a network that stalls costs the loop nothing: the
//! loop publishes the command to every subscriber without waiting, and the
//! status and control are reachd's relay thread's.

pub mod config;
pub mod rate;
