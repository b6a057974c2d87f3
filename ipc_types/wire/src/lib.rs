//! reach-wire: reach's JSON documents, each with its JSON Schema, next to
//! ipc_types' shared-memory types (architecture.md, reach-rec channels and
//! "Beyond one machine").
//!
//! - `channels`: the documents of the plotted streams, as reach-rec writes
//!   them to MCAP and reach-bridge puts them on Zenoh;
//! - `control`: the remote control wire format (request, answer, reply
//!   error, the cell's keys);
//! - `zenoh` (feature `zenoh`): the Zenoh session settings.
//!
//! Each document is one serde struct with a schemars derive: the JSON and
//! its schema come from the same definition. Nothing here links iceoryx2,
//! the method or the emulator.

pub mod channels;
pub mod control;
#[cfg(feature = "zenoh")]
pub mod zenoh;
