//! The operator's side of `{ns}/control` (architecture.md, "Services"):
//! the iceoryx2 client is reach-ipc's and the answer's document
//! reach-wire's; both are re-exported here, so `reach ctl`, `reach demo`
//! and the tests arm the daemon through one client.

pub use reach_ipc::control::{ControlClient, ControlError};
pub use reach_wire::control::response_json;
