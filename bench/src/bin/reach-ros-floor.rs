//! The middleware's own cost of reach-ros's traffic (`reach-bench ros`'s CPU
//! floor): a bare node, set up as reach-ros sets up its node (the same
//! topics, types and QoS), that publishes a TwistStamped on MoveIt Servo's
//! input every millisecond from its own timer and takes every `/tf` and
//! `/tf_static` sample, and does nothing else: no iceoryx2, no TF tree, no
//! robot state, no status. What reach-ros costs beyond this is reach-ros's
//! own work.
//!
//! `reach-ros-floor [--zenoh]`: a ros2-client node on RustDDS, or with
//! `--zenoh` an rmw_zenoh node (node `/reach`: its liveliness tokens, keys
//! and attachments as reach-ros declares them, on a Zenoh session that
//! connects to the router on 127.0.0.1:7447). Prints `READY` once its
//! endpoints exist, runs until its standard input closes, then prints the
//! twists it wrote and the TF samples it took as one JSON line.

use reach_ros::dds_endpoint::{qos, topic};
use reach_ros::msg::{self, TfMessage, TwistStamped};
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use ros2_client::qos::Durability;
use ros2_client::{Context, ContextOptions, NodeName, NodeOptions, Subscription};
use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

fn realtime_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

fn main() -> Result<(), String> {
    let stop = Arc::new(AtomicBool::new(false));
    let written = Arc::new(AtomicU64::new(0));
    let taken = if std::env::args().any(|a| a == "--zenoh") {
        zenoh_floor(&stop, &written)?
    } else {
        dds_floor(&stop, &written)?
    };
    println!(
        "{{\"twists_written\": {}, \"tf_taken\": {taken}}}",
        written.load(Ordering::Relaxed)
    );
    Ok(())
}

/// Prints READY, then returns once standard input closes (setting `stop`).
fn ready_until_stdin_closes(stop: &Arc<AtomicBool>) -> Result<(), String> {
    println!("READY");
    let _ = std::io::stdout().flush();
    let stop = Arc::clone(stop);
    std::thread::Builder::new()
        .name("floor-stdin".into())
        .spawn(move || {
            let _ = std::io::copy(&mut std::io::stdin(), &mut std::io::sink());
            stop.store(true, Ordering::Release);
        })
        .map(|_| ())
        .map_err(|err| err.to_string())
}

/// A TwistStamped as reach-ros sends one, stamped now in ROS time.
fn twist_now() -> TwistStamped {
    TwistStamped {
        header: msg::Header {
            stamp: msg::Time::from_ns(realtime_ns()),
            frame_id: "tool0".into(),
        },
        twist: msg::Twist {
            linear: [0.01, 0.0, 0.005].into(),
            angular: [0.0, 0.02, 0.0].into(),
        },
    }
}

/// Calls `publish` once a millisecond, on this thread's own timer, until
/// `stop`; counts the successes.
fn every_millisecond(stop: &AtomicBool, written: &AtomicU64, mut publish: impl FnMut() -> bool) {
    let mut next = Instant::now();
    while !stop.load(Ordering::Acquire) {
        if publish() {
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
}

fn dds_floor(stop: &Arc<AtomicBool>, written: &Arc<AtomicU64>) -> Result<u64, String> {
    let context = Context::with_options(ContextOptions::new().domain_id(0))
        .map_err(|err| format!("participant: {err:?}"))?;
    let mut node = context
        .new_node(
            NodeName::new("/", "reach_floor").map_err(|err| format!("{err:?}"))?,
            NodeOptions::new().enable_rosout(false),
        )
        .map_err(|err| format!("node: {err:?}"))?;
    // reach-ros's own topics and QoS (its DDS backend's depths).
    let topic = |name: &str, t: msg::TypeName, depth: usize, durability: Durability| {
        topic(&node, name, t, &qos(depth, durability)).map_err(|err| err.to_string())
    };
    let twist_topic = topic(
        "/servo_node/delta_twist_cmds",
        msg::TWIST_STAMPED,
        10,
        Durability::Volatile,
    )?;
    let tf_topic = topic("/tf", msg::TF_MESSAGE, 100, Durability::Volatile)?;
    let tf_static_topic = topic(
        "/tf_static",
        msg::TF_MESSAGE,
        100,
        Durability::TransientLocal,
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
    ready_until_stdin_closes(stop)?;

    // The twists: one a millisecond, on this node's own timer.
    let writer = {
        let (stop, written) = (Arc::clone(stop), Arc::clone(written));
        std::thread::Builder::new()
            .name("floor-twist".into())
            .spawn(move || {
                every_millisecond(&stop, &written, || twist.publish(twist_now()).is_ok());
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
    drop(node);
    Ok(taken)
}

fn zenoh_floor(stop: &Arc<AtomicBool>, written: &Arc<AtomicU64>) -> Result<u64, String> {
    use reach_ros::rmw_zenoh::{self as wire, Attachment, EntityKind, NodeInfo, Qos};
    use zenoh::Wait;
    let config = reach_ros::config::RosConfig::parse(
        "[node]\nmiddleware = \"zenoh\"\n[zenoh]\nconnect = [\"tcp/127.0.0.1:7447\"]\n\
         listen = [\"tcp/127.0.0.1:0\"]\n",
    )
    .map_err(|err| err.to_string())?;
    let session = config.zenoh.open().map_err(|err| err.to_string())?;
    let node = NodeInfo {
        domain: 0,
        zid: session.zid().to_string(),
        node_id: 0,
        enclave: "/".into(),
        namespace: "/".into(),
        name: "reach".into(),
    };
    let token = |t: String| {
        session
            .liveliness()
            .declare_token(t)
            .wait()
            .map_err(|err| err.to_string())
    };
    let _node_token = token(node.node_token())?;
    let qos = |depth, transient_local| Qos {
        reliable: true,
        transient_local,
        depth,
    };
    let twist_name = "/servo_node/delta_twist_cmds";
    let twist_token = node.endpoint_token(
        1,
        EntityKind::Publisher,
        twist_name,
        &wire::TWIST_STAMPED,
        &qos(10, false),
    );
    let gid = wire::gid(&twist_token);
    let _twist_token = token(twist_token)?;
    let publisher = session
        .declare_publisher(wire::data_key(0, twist_name, &wire::TWIST_STAMPED))
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .wait()
        .map_err(|err| err.to_string())?;
    let taken = Arc::new(AtomicU64::new(0));
    let mut subscribers = Vec::new();
    let mut tokens = Vec::new();
    for (id, name, transient_local) in [(2, "/tf", false), (3, "/tf_static", true)] {
        tokens.push(token(node.endpoint_token(
            id,
            EntityKind::Subscription,
            name,
            &wire::TF_MESSAGE,
            &qos(100, transient_local),
        ))?);
        let taken = Arc::clone(&taken);
        subscribers.push(
            session
                .declare_subscriber(wire::data_key(0, name, &wire::TF_MESSAGE))
                .callback(move |sample| {
                    // Taken as reach-ros takes it: the payload copied out.
                    let payload = sample.payload().to_bytes().into_owned();
                    if !payload.is_empty() {
                        taken.fetch_add(1, Ordering::Relaxed);
                    }
                })
                .wait()
                .map_err(|err| err.to_string())?,
        );
    }
    ready_until_stdin_closes(stop)?;
    let mut seq = 0i64;
    every_millisecond(stop, written, || {
        seq += 1;
        let Ok(payload) = wire::encode(&twist_now()) else {
            return false;
        };
        let attachment = Attachment {
            sequence: seq,
            source_time_ns: realtime_ns(),
            gid,
        };
        publisher
            .put(payload)
            .attachment(attachment.encode().to_vec())
            .wait()
            .is_ok()
    });
    drop(subscribers);
    Ok(taken.load(Ordering::Relaxed))
}
