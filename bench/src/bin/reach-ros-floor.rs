//! The middleware's own cost of reach-ros's traffic (`reach-bench ros`'s CPU
//! floor): a bare ros2-client node on RustDDS, set up as reach-ros sets up
//! its DDS node (the same topics, types and QoS), that publishes a
//! TwistStamped on MoveIt Servo's input every millisecond from its own
//! timer and takes every `/tf` and `/tf_static` sample, and does nothing
//! else: no iceoryx2, no TF tree, no robot state, no status. What reach-ros
//! costs beyond this is reach-ros's own work.
//!
//! `reach-ros-floor`: prints `READY` once its endpoints exist, runs until its
//! standard input closes, then prints the twists it wrote and the TF samples
//! it took as one JSON line.

use reach_ros::msg::{self, TfMessage, TwistStamped};
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, NodeName, NodeOptions, QosProfile, Subscription,
};
use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// reach-ros's QoS (backend_dds): RELIABLE, KEEP_LAST `depth`.
fn qos(depth: usize, durability: Durability) -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(5)))
        .durability(durability)
        .history(History::KeepLast { depth })
}

fn realtime_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

fn main() -> Result<(), String> {
    let context = Context::with_options(ContextOptions::new().domain_id(0))
        .map_err(|err| format!("participant: {err:?}"))?;
    let mut node = context
        .new_node(
            NodeName::new("/", "reach_floor").map_err(|err| format!("{err:?}"))?,
            NodeOptions::new().enable_rosout(false),
        )
        .map_err(|err| format!("node: {err:?}"))?;
    let topic = |name: &str, base: &str, t: msg::TypeName, q: &QosProfile| {
        node.create_topic(
            &Name::new(name, base).map_err(|err| format!("{err:?}"))?,
            MessageTypeName::new(t.0, t.1),
            q,
        )
        .map_err(|err| format!("topic {base}: {err:?}"))
    };
    let twist_topic = topic(
        "/servo_node",
        "delta_twist_cmds",
        msg::TWIST_STAMPED,
        &qos(10, Durability::Volatile),
    )?;
    let tf_topic = topic("/", "tf", msg::TF_MESSAGE, &qos(100, Durability::Volatile))?;
    let tf_static_topic = topic(
        "/",
        "tf_static",
        msg::TF_MESSAGE,
        &qos(100, Durability::TransientLocal),
    )?;
    let twist = node
        .create_publisher::<TwistStamped>(&twist_topic, None)
        .map_err(|err| format!("publisher: {err:?}"))?;
    let mut tf: Subscription<TfMessage> = node
        .create_subscription(&tf_topic, None)
        .map_err(|err| format!("subscription: {err:?}"))?;
    let mut tf_static: Subscription<TfMessage> = node
        .create_subscription(&tf_static_topic, None)
        .map_err(|err| format!("subscription: {err:?}"))?;
    let mut poll = Poll::new().map_err(|err| err.to_string())?;
    for (s, t) in [(&mut tf, 1), (&mut tf_static, 2)] {
        poll.registry()
            .register(s, Token(t), Interest::READABLE)
            .map_err(|err| err.to_string())?;
    }
    let stop = Arc::new(AtomicBool::new(false));
    let written = Arc::new(AtomicU64::new(0));
    println!("READY");
    let _ = std::io::stdout().flush();
    // Runs until standard input closes.
    {
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("floor-stdin".into())
            .spawn(move || {
                let _ = std::io::copy(&mut std::io::stdin(), &mut std::io::sink());
                stop.store(true, Ordering::Release);
            })
            .map_err(|err| err.to_string())?;
    }

    // The twists: one a millisecond, on this node's own timer.
    let writer = {
        let (stop, written) = (Arc::clone(&stop), Arc::clone(&written));
        std::thread::Builder::new()
            .name("floor-twist".into())
            .spawn(move || {
                let mut next = Instant::now();
                while !stop.load(Ordering::Acquire) {
                    let m = TwistStamped {
                        header: msg::Header {
                            stamp: msg::Time::from_ns(realtime_ns()),
                            frame_id: "tool0".into(),
                        },
                        twist: msg::Twist {
                            linear: [0.01, 0.0, 0.005].into(),
                            angular: [0.0, 0.02, 0.0].into(),
                        },
                    };
                    if twist.publish(m).is_ok() {
                        written.fetch_add(1, Ordering::Relaxed);
                    }
                    next += Duration::from_millis(1);
                    let now = Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    } else {
                        next = now;
                    }
                }
            })
            .map_err(|err| err.to_string())?
    };

    // The transforms: every sample taken, as reach-ros's TF thread takes them.
    let mut events = Events::with_capacity(8);
    let mut taken = 0u64;
    while !stop.load(Ordering::Acquire) {
        if let Err(err) = poll.poll(&mut events, Some(Duration::from_millis(20)))
            && err.kind() != std::io::ErrorKind::Interrupted
        {
            return Err(err.to_string());
        }
        for s in [&tf_static, &tf] {
            while let Ok(Some(_)) = s.take() {
                taken += 1;
            }
        }
    }
    let _ = writer.join();
    println!(
        "{{\"twists_written\": {}, \"tf_taken\": {taken}}}",
        written.load(Ordering::Relaxed)
    );
    drop(node);
    Ok(())
}
