//! How reach-ros's DDS node names and sets up its endpoints (the `dds`
//! middleware), shared with `reach-bench`'s floor node so that both put the
//! same topics and QoS on the wire.

use crate::msg;
use anyhow::anyhow;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{MessageTypeName, Name, Node, QosProfile};
use std::time::Duration;

/// RELIABLE, KEEP_LAST `depth`, with `durability`: every endpoint's QoS.
#[must_use]
pub fn qos(depth: usize, durability: Durability) -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(5)))
        .durability(durability)
        .history(History::KeepLast { depth })
}

/// A fully qualified ROS name (`/servo_node/delta_twist_cmds`) as
/// ros2-client takes it.
///
/// # Errors
/// Not a valid ROS name.
pub fn ros_name(full: &str) -> anyhow::Result<Name> {
    let (ns, base) = full.rsplit_once('/').unwrap_or(("", full));
    let ns = if ns.is_empty() { "/" } else { ns };
    Name::new(ns, base).map_err(|e| anyhow!("ROS name `{full}`: {e:?}"))
}

/// The DDS topic for ROS topic `name` of type `t`.
///
/// # Errors
/// A bad name, or the participant refused the topic.
pub fn topic(
    node: &Node,
    name: &str,
    t: msg::TypeName,
    q: &QosProfile,
) -> anyhow::Result<ros2_client::dds::rustdds::Topic> {
    node.create_topic(&ros_name(name)?, MessageTypeName::new(t.0, t.1), q)
        .map_err(|e| anyhow!("DDS topic {name}: {e:?}"))
}
