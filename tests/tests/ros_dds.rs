//! reach-ros (issue 25) against independent ROS 2 middleware
//! implementations: Eclipse Cyclone DDS (PyPI `cyclonedds`,
//! `tests/py/ros_peer.py`) as MoveIt Servo (its twist input and its two
//! services), the robot's TF and an operator; eProsima Fast DDS (Debian's
//! libfastrtps 2.9, `tests/fastdds/`) for the twist, TF and Trigger wire as
//! ROS 2's default RMW speaks it; and rmw_zenoh's wire format
//! (`node.middleware = "zenoh"`) against Eclipse Zenoh's Python binding
//! with `rosbags` and `xxhash` (`tests/py/ros_zenoh_peer.py`: keys, type
//! hashes, liveliness tokens, attachments and GIDs computed there, the
//! router and a TRANSIENT_LOCAL cache from zenoh itself). Each test runs
//! reach-ros and the peer inside one private network namespace (`unshare
//! -n`, loopback up, multicast routed on it), so no DDS or Zenoh traffic
//! leaves the test; iceoryx2 works across that
//! boundary, so the test process feeds `{ns}/command` and reads
//! `{ns}/robot_state` from outside it. Everything starts on readiness
//! (READY=1, endpoints matched, first message); expectations are computed
//! by hand in the comments, never by reach-ros's code.

use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::{COMMAND_HALT, COMMAND_VALID, Header, RobotState, Twist, TwistCommand};
use reach_ipc::ipc::{event_service, monotonic_ns, service};
use reach_ipc::notify::ReadySocket;
use reach_tests::binary;
use serde_json::{Value, json};
use std::io::{BufRead, Write};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const CYCLONE_LO: &str = "<CycloneDDS><Domain><General><Interfaces>\
    <NetworkInterface name=\"lo\" multicast=\"true\"/></Interfaces></General></Domain></CycloneDDS>";

/// A hang guard, never a schedule.
const GUARD: Duration = Duration::from_secs(60);

const H: f64 = std::f64::consts::FRAC_1_SQRT_2;

/// Whether this host can run the peer: `unshare -n` and the `cyclonedds`
/// module. `.ci/setup` installs the module; without either, the tests say
/// so loudly and skip.
fn can_run() -> bool {
    let ok = |program: &str, args: &[&str]| {
        Command::new(program)
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    let unshare = ok("unshare", &["-n", "true"]);
    let cyclone = ok("python3", &["-c", "import cyclonedds.domain"]);
    if !(unshare && cyclone) {
        eprintln!(
            "\n\n*** SKIPPED: the ROS 2 DDS tests need `unshare -n` (root or CAP_SYS_ADMIN: {unshare}) \
             and Python's cyclonedds (`pip install cyclonedds`, in .ci/setup: {cyclone}) ***\n\n"
        );
    }
    unshare && cyclone
}

/// Whether this host can run the rmw_zenoh peer: `unshare -n` and the
/// `zenoh`, `rosbags` and `xxhash` modules (and `cyclonedds`, whose peer
/// shares its robot with it). `.ci/setup` installs them.
fn can_run_zenoh() -> bool {
    if !can_run() {
        return false;
    }
    let ok = Command::new("python3")
        .args(["-c", "import zenoh, zenoh.ext, rosbags, xxhash"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!(
            "\n\n*** SKIPPED: the rmw_zenoh tests need Python's eclipse-zenoh, rosbags and xxhash \
             (in .ci/setup) ***\n\n"
        );
    }
    ok
}

/// A DDS peer with reach-ros as its child, both in a fresh network
/// namespace: the Cyclone DDS one (JSON commands) or the Fast DDS one (text
/// commands); both answer in JSON events.
struct Peer {
    /// The Fast DDS peer (`tests/fastdds/ros_peer_fastdds.cpp`).
    fast: bool,
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    events: mpsc::Receiver<Value>,
    /// Every status event seen so far.
    statuses: Vec<Value>,
    /// Every `servo_call` event seen so far (MoveIt Servo's services).
    servo_calls: Vec<Value>,
    log: std::path::PathBuf,
}

impl Peer {
    fn start(namespace: &str) -> Self {
        Self::start_with(namespace, "", true)
    }

    /// The peer with reach-ros's config extended by `extra` (TOML tables);
    /// its MoveIt Servo answers from the start if `servo_answers`.
    fn start_with(namespace: &str, extra: &str, servo_answers: bool) -> Self {
        Self::start_flags(
            namespace,
            extra,
            if servo_answers { "" } else { "--servo-silent" },
        )
    }

    /// The Cyclone peer with its command-line `flags`.
    fn start_flags(namespace: &str, extra: &str, flags: &str) -> Self {
        // The peer speaks rmw_cyclonedds's service mapping.
        let extra = format!("[node]\nservice_mapping = \"cyclone\"\n{extra}");
        let peer = concat!(env!("CARGO_MANIFEST_DIR"), "/py/ros_peer.py");
        Self::launch(namespace, &extra, &format!("python3 {peer} {flags}"), false)
    }

    /// The Fast DDS peer, with reach-ros on its defaults (the `enhanced`
    /// service mapping of ROS 2's default RMW) but for the namespace and ages.
    fn start_fast(namespace: &str, program: &std::path::Path) -> Self {
        Self::launch(namespace, "", &program.display().to_string(), true)
    }

    /// The rmw_zenoh peer (it is also the Zenoh router, on 127.0.0.1:7447),
    /// with reach-ros on `node.middleware = "zenoh"` and its config
    /// extended by `extra`; `static_tf` ("P C x y z qx qy qz qw") is
    /// published on `/tf_static` before reach-ros starts.
    fn start_zenoh(
        namespace: &str,
        extra: &str,
        servo_answers: bool,
        static_tf: Option<&str>,
    ) -> Self {
        let extra = format!(
            "[node]\nmiddleware = \"zenoh\"\n[zenoh]\nconnect = [\"tcp/127.0.0.1:7447\"]\n\
             listen = [\"tcp/127.0.0.1:0\"]\n{extra}"
        );
        let peer = concat!(env!("CARGO_MANIFEST_DIR"), "/py/ros_zenoh_peer.py");
        let program = format!(
            "python3 {peer} {} {}",
            if servo_answers { "" } else { "--servo-silent" },
            static_tf.map_or(String::new(), |t| format!("--static {t}"))
        );
        Self::launch(namespace, &extra, &program, false)
    }

    fn launch(namespace: &str, extra: &str, program: &str, fast: bool) -> Self {
        let config = std::env::temp_dir().join(format!("ros-{namespace}.toml"));
        // Generous ages: the tests check what is refused with stamps far
        // beyond them.
        std::fs::write(
            &config,
            format!(
                "namespace = \"{namespace}\"\n\
                 [timing]\ntf_max_age_s = 2.0\ncommand_max_age_s = 1.0\nstatus_hz = 50.0\n{extra}"
            ),
        )
        .expect("write config");
        let sock = reach_tests::temp_path("reach-ros-ready", "sock");
        let ready = ReadySocket::bind(&sock).expect("notify socket");
        let log = reach_tests::temp_path("reach-ros-peer", "log");
        let script = format!(
            "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo \
             && exec {program} -- {} --config {}",
            binary("reach-ros").display(),
            config.display()
        );
        let mut child = Command::new("unshare")
            .args(["-n", "--", "sh", "-c", &script])
            .env("NOTIFY_SOCKET", &sock)
            .env("CYCLONEDDS_URI", CYCLONE_LO)
            .env("REACH_LOG", "info,rustdds=warn,ros2_client=warn,zenoh=warn")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).expect("log"))
            .spawn()
            .expect("spawn unshare");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, events) = mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if let Ok(v) = serde_json::from_str::<Value>(&line)
                    && tx.send(v).is_err()
                {
                    break;
                }
            }
        });
        if let Err(e) = ready.wait(&mut child, GUARD) {
            // The peer (and with it reach-ros, its child) must not outlive
            // the test: there is no Peer yet to drop.
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "reach-ros {e}: {}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        let stdin = child.stdin.take().expect("stdin");
        let mut peer = Self {
            fast,
            child,
            stdin,
            events,
            statuses: Vec::new(),
            servo_calls: Vec::new(),
            log,
        };
        peer.send_line(&if fast {
            "wait_matched".into()
        } else {
            json!({"op": "wait_matched"}).to_string()
        });
        peer.next("matched");
        peer
    }

    fn send(&mut self, cmd: &Value) {
        assert!(!self.fast, "JSON commands are the Cyclone peer's");
        self.send_line(&cmd.to_string());
    }

    fn send_line(&mut self, line: &str) {
        writeln!(self.stdin, "{line}").expect("write to the peer");
        self.stdin.flush().expect("flush");
    }

    /// A Trigger service call (`arm`, `disarm`, `teach`); the reply.
    fn call(&mut self, service: &str) -> Value {
        self.send_line(&if self.fast {
            format!("call {service}")
        } else {
            json!({"op": "call", "service": service}).to_string()
        });
        self.next("reply")
    }

    /// The next event of `kind` (status and servo_call events are kept aside).
    fn next(&mut self, kind: &str) -> Value {
        let give_up = Instant::now() + GUARD;
        loop {
            let left = give_up.saturating_duration_since(Instant::now());
            let Ok(v) = self.events.recv_timeout(left) else {
                panic!(
                    "hang guard: no `{kind}` event from the peer; its log:\n{}",
                    std::fs::read_to_string(&self.log).unwrap_or_default()
                );
            };
            assert_ne!(v["event"], "error", "{v}");
            if v["event"] == "status" {
                self.statuses.push(v.clone());
            }
            if v["event"] == "servo_call" {
                self.servo_calls.push(v.clone());
            }
            if v["event"] == kind {
                return v;
            }
        }
    }

    /// The next event of `kind` within `wait`, if one comes (status and
    /// servo_call events are kept aside).
    fn next_within(&mut self, kind: &str, wait: Duration) -> Option<Value> {
        let give_up = Instant::now() + wait;
        loop {
            let left = give_up.saturating_duration_since(Instant::now());
            let v = self.events.recv_timeout(left).ok()?;
            assert_ne!(v["event"], "error", "{v}");
            if v["event"] == "status" {
                self.statuses.push(v.clone());
            }
            if v["event"] == "servo_call" {
                self.servo_calls.push(v.clone());
            }
            if v["event"] == kind {
                return Some(v);
            }
        }
    }

    /// The first status whose `values[key]` parses to at least `at_least`.
    fn status_with(&mut self, key: &str, at_least: u64) -> Value {
        let hit = |s: &Value| {
            s["values"][key]
                .as_str()
                .and_then(|v| v.parse::<u64>().ok())
                .is_some_and(|n| n >= at_least)
        };
        if let Some(s) = self.statuses.iter().find(|s| hit(s)) {
            return s.clone();
        }
        loop {
            let s = self.next("status");
            if hit(&s) {
                return s;
            }
        }
    }

    fn tf(
        &mut self,
        is_static: bool,
        parent: &str,
        child: &str,
        t: [f64; 3],
        q_xyzw: [f64; 4],
        age_s: f64,
    ) -> i64 {
        self.send_line(&if self.fast {
            let n = |v: &[f64]| {
                v.iter()
                    .map(|x| format!("{x:e}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            };
            format!(
                "tf {} {parent} {child} {} {} {age_s:e}",
                u8::from(is_static),
                n(&t),
                n(&q_xyzw)
            )
        } else {
            json!({
                "op": "tf", "static": is_static, "parent": parent, "child": child,
                "t": t, "q": q_xyzw, "age_s": age_s
            })
            .to_string()
        });
        self.next("tf_sent")["stamp_ns"].as_i64().expect("stamp")
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        // The peer ends reach-ros (its child dies with it) and exits.
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_file(&self.log);
    }
}

/// The test's ends of reach-ros's iceoryx2 services: reachd's commands in,
/// robot states out.
struct Ports {
    _node: iceoryx2::node::Node<Ipc>,
    commands: iceoryx2::port::publisher::Publisher<Ipc, TwistCommand, ()>,
    command_ready: iceoryx2::port::notifier::Notifier<Ipc>,
    robot: iceoryx2::port::subscriber::Subscriber<Ipc, RobotState, ()>,
}

type Ipc = iceoryx2::service::ipc::Service;

impl Ports {
    fn open(ns: &str) -> Self {
        let node = reach_ipc::ipc::node("test-ros").expect("node");
        let commands = service::<TwistCommand>(&node, ns, ipc_types::service::COMMAND)
            .unwrap()
            .publisher_builder()
            .create()
            .unwrap();
        let command_ready = event_service(&node, ns, ipc_types::service::COMMAND_READY)
            .unwrap()
            .notifier_builder()
            .create()
            .unwrap();
        let robot = service::<RobotState>(&node, ns, ipc_types::service::ROBOT_STATE)
            .unwrap()
            .subscriber_builder()
            .buffer_size(128)
            .create()
            .unwrap();
        Self {
            _node: node,
            commands,
            command_ready,
            robot,
        }
    }

    /// The next robot state reach-ros publishes.
    fn next_robot(&self) -> RobotState {
        self.robot_within(GUARD)
            .expect("hang guard: no robot state")
    }

    /// The next robot state, if one comes within `wait`.
    fn robot_within(&self, wait: Duration) -> Option<RobotState> {
        let give_up = Instant::now() + wait;
        loop {
            let _ = self.robot.update_connections();
            if let Ok(Some(s)) = self.robot.receive() {
                return Some(*s.payload());
            }
            if Instant::now() >= give_up {
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// One command, as reachd publishes it (stamped now), and its wake-up.
    fn send(&self, seq: u64, flags: u32, v: [f64; 3], w: [f64; 3]) {
        let _ = self.commands.update_connections();
        self.commands
            .send_copy(TwistCommand {
                header: Header::new(seq, monotonic_ns(), 0),
                twist_in_camera: Twist {
                    linear_m_s: v,
                    angular_rad_s: w,
                },
                flags,
                ..TwistCommand::default()
            })
            .expect("send a command");
        self.command_ready.notify().expect("notify");
    }

    /// Zero twists with fresh seqs (1, 2, …), 20 ms apart, until one reaches
    /// the peer; the last seq sent. DDS discovery is not symmetric: the
    /// peer's reader can match reach-ros's writer before reach-ros's writer
    /// has matched the reader, and a VOLATILE sample written in between
    /// reaches no one; so, as a ROS node does before it relies on a
    /// subscription, this waits for one to arrive.
    fn warm_up(&self, peer: &mut Peer) -> u64 {
        let give_up = Instant::now() + GUARD;
        let mut seq = 0u64;
        loop {
            seq += 1;
            self.send(seq, COMMAND_VALID, [0.0; 3], [0.0; 3]);
            if peer
                .next_within("twist", Duration::from_millis(20))
                .is_some()
            {
                return seq;
            }
            assert!(
                Instant::now() < give_up,
                "hang guard: no twist reached the peer"
            );
        }
    }
}

/// The next twist with a nonzero linear part (the warm-up's zero twists
/// still in flight come first).
fn next_moving_twist(peer: &mut Peer) -> Value {
    loop {
        let t = peer.next("twist");
        if floats(&t["linear"]).iter().any(|v| *v != 0.0) {
            return t;
        }
    }
}

/// CLOCK_REALTIME − CLOCK_MONOTONIC now, ns, as this process reads them.
fn clock_offset_ns() -> i64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .expect("after 1970")
        .as_nanos() as i64;
    now - monotonic_ns() as i64
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("an array")
        .iter()
        .map(|x| x.as_f64().expect("a number"))
        .collect()
}

fn stamp_ns(v: &Value) -> i64 {
    v["stamp"][0].as_i64().unwrap() * 1_000_000_000 + v["stamp"][1].as_i64().unwrap()
}

#[test]
fn twists_reach_a_cyclone_servo_and_cyclone_tf_becomes_the_robot_state() {
    if !can_run() {
        return;
    }
    twists_and_tf_through(&reach_tests::unique_namespace("rosdds"), Peer::start);
}

/// The same wire checks with eProsima Fast DDS (Debian's libfastrtps 2.9,
/// the DDS under ROS 2's default RMW) on the other side: its reader matches
/// reach-ros's TwistStamped (type name, topic, RELIABLE) and decodes its
/// fields, its `/tf` and `/tf_static` become the robot state, and a Trigger
/// call made as rmw_fastrtps makes it (reach-ros on its default `enhanced`
/// service mapping) is answered, the reply naming the request.
#[test]
fn twists_reach_an_rmw_zenoh_servo_and_zenoh_tf_becomes_the_robot_state() {
    if !can_run_zenoh() {
        return;
    }
    twists_and_tf_through(&reach_tests::unique_namespace("roszenoh"), |ns| {
        Peer::start_zenoh(ns, "", true, None)
    });
}

/// TRANSIENT_LOCAL over rmw_zenoh: the mount, published on `/tf_static`
/// through zenoh-ext's advanced publisher with a cache (as rmw_zenoh
/// publishes it) before reach-ros exists, still reaches it: the first
/// dynamic transform after it composes into a robot state. The peer has
/// also checked reach-ros's liveliness tokens on the graph (`matched`): the
/// node, and each endpoint's kind, topic, type name, RIHS01 hash (rosbags)
/// and QoS.
#[test]
fn a_late_reach_ros_fetches_tf_static_from_an_rmw_zenoh_cache() {
    if !can_run_zenoh() {
        return;
    }
    let ns = reach_tests::unique_namespace("roszlate");
    let ports = Ports::open(&ns);
    // The mount of twists_and_tf_through: 5 cm along y, 10 cm along z,
    // 180° about x.
    let mut peer = Peer::start_zenoh(
        &ns,
        "",
        true,
        Some("tool0 camera_optical_frame 0 0.05 0.1 1 0 0 0"),
    );
    peer.tf(
        false,
        "base_link",
        "tool0",
        [0.4, 0.1, 0.5],
        [0.0, 0.0, H, H],
        0.0,
    );
    let state = ports.next_robot();
    // By hand, as in twists_and_tf_through: (0.4 − 0.05, 0.1, 0.5 + 0.1).
    assert!(
        close(&state.camera_in_world.position_m, &[0.35, 0.1, 0.6], 1e-12),
        "{state:?}"
    );
}

/// Bad input over rmw_zenoh: bytes on `/tf`'s key that are no TFMessage
/// are counted (`tf_undecodable`) and publish nothing; a query on a Trigger
/// service's key that is no ROS call (no attachment, or no request) is
/// answered with an error reply, never forwarded to reachd
/// (`control_requests` stays 0), and a real call after them is answered.
#[test]
fn rmw_zenoh_bad_input_is_refused_and_counted() {
    if !can_run_zenoh() {
        return;
    }
    let ns = reach_tests::unique_namespace("roszbad");
    let ports = Ports::open(&ns);
    let mut peer = Peer::start_zenoh(&ns, "", true, None);
    // A CDR header, then a sequence length of 2³¹: no TFMessage.
    peer.send(&json!({"op": "tf_raw", "hex": "0001000000000080"}));
    peer.next("tf_raw_sent");
    let s = peer.status_with("tf_undecodable", 1);
    assert_eq!(s["values"]["robot_states"], "0", "{s}");
    for (attachment, payload) in [(false, true), (true, false), (false, false)] {
        peer.send(&json!({
            "op": "call_raw", "service": "arm", "attachment": attachment, "payload": payload
        }));
        let r = peer.next("raw_reply");
        assert_eq!(r["ok"], 0, "{r}");
        assert!(
            r["errors"][0]
                .as_str()
                .is_some_and(|e| e.contains("not a std_srvs/Trigger request")),
            "{r}"
        );
    }
    let r = peer.call("arm");
    assert_eq!(r["success"], false, "no reachd: {r}");
    let s = peer.status_with("control_requests", 1);
    assert_eq!(s["values"]["control_requests"], "1", "{s}");
    assert!(ports.robot.receive().unwrap().is_none(), "a robot state");
}

/// A calibrated rig (reachd's `[rig.hand_eye]`): reach-ros's camera frame
/// set to the flange, so reachd applies the mount once. The robot state is
/// tool0's pose as TF has it, and a command (the flange's twist, from
/// reachd) goes out unchanged in tool0: no mount, no lever arm.
#[test]
fn with_the_camera_frame_on_the_flange_reach_ros_reports_and_drives_the_flange() {
    if !can_run() {
        return;
    }
    let ns = reach_tests::unique_namespace("rosflange");
    let ports = Ports::open(&ns);
    let mut peer = Peer::start_with(&ns, "[frames]\ncamera = \"tool0\"\n", true);
    peer.tf(
        false,
        "base_link",
        "tool0",
        [0.4, 0.1, 0.5],
        [0.0, 0.0, H, H],
        0.0,
    );
    let state = ports.next_robot();
    assert!(
        close(&state.camera_in_world.position_m, &[0.4, 0.1, 0.5], 1e-12),
        "{state:?}"
    );
    let q = state.camera_in_world.orientation_wxyz;
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    assert!(
        close(&q.map(|x| x * sign), &[H, 0.0, 0.0, H], 1e-12),
        "{q:?}"
    );
    let seq = ports.warm_up(&mut peer);
    ports.send(seq + 1, COMMAND_VALID, [0.01, 0.02, 0.03], [0.1, 0.0, 0.0]);
    let twist = next_moving_twist(&mut peer);
    assert_eq!(twist["frame_id"], "tool0", "{twist}");
    assert!(
        close(&floats(&twist["linear"]), &[0.01, 0.02, 0.03], 1e-12)
            && close(&floats(&twist["angular"]), &[0.1, 0.0, 0.0], 1e-12),
        "{twist}"
    );
}

/// With `qos.tf_reliability = "best_effort"` a robot whose TF publisher is
/// BEST_EFFORT drives the robot state (the default RELIABLE subscription
/// never matches such a writer: DDS matches a reader only with writers at
/// least as reliable as it asks), and the state follows each new pose.
#[test]
fn a_best_effort_tf_publisher_drives_the_robot_state_on_a_best_effort_subscription() {
    if !can_run() {
        return;
    }
    let ns = reach_tests::unique_namespace("rosbe");
    let ports = Ports::open(&ns);
    let mut peer = Peer::start_flags(
        &ns,
        "[frames]\ncamera = \"tool0\"\n[qos]\ntf_reliability = \"best_effort\"\n",
        "--tf-best-effort",
    );
    // As a robot does, each pose again every 20 ms until reach-ros has it: a
    // BEST_EFFORT sample that arrives before reach-ros has matched the
    // writer is dropped, and nothing sends it again.
    for p in [[0.4, 0.1, 0.5], [0.5, 0.2, 0.5]] {
        let give_up = Instant::now() + GUARD;
        loop {
            peer.tf(false, "base_link", "tool0", p, [0.0, 0.0, H, H], 0.0);
            if let Some(state) = ports.robot_within(Duration::from_millis(20))
                && close(&state.camera_in_world.position_m, &p, 1e-12)
            {
                break;
            }
            assert!(
                Instant::now() < give_up,
                "hang guard: no robot state at {p:?} from a BEST_EFFORT /tf"
            );
        }
    }
}

/// rmw_zenoh's services both ways: `/reach/{arm,disarm}` answered with
/// reachd's answer (the reply's attachment carries the request's sequence
/// number and the client's GID, which the peer checks), and Servo's
/// `switch_command_type` and `pause_servo` called with reach-ros's client
/// GID (XXH3-128 of its `SC` token).
#[test]
fn rmw_zenoh_services_answer_and_servo_is_called() {
    if !can_run_zenoh() {
        return;
    }
    let ns = reach_tests::unique_namespace("roszsrv");
    let mut daemon = reach_tests::start_disarmed_daemon(&ns);
    let mut peer = Peer::start_zenoh(&ns, "[servo]\nintegration = true\n", true, None);
    let no_sensor = format!(
        "refused: {}",
        ipc_types::refusal::text(ipc_types::refusal::NO_SENSOR)
    );
    let r = peer.call("arm");
    assert_eq!(r["success"], false, "{r}");
    assert!(
        r["message"].as_str().unwrap().starts_with(&no_sensor),
        "{r}"
    );
    let is_switch = |c: &Value| {
        c["service"] == "switch_command_type" && c["command_type"] == 1 && c["answered"] == true
    };
    while !peer.servo_calls.iter().any(is_switch) {
        peer.next("servo_call");
    }
    let r = peer.call("disarm");
    assert_eq!(r["success"], true, "{r}");
    let is_pause = |c: &Value| c["service"] == "pause_servo" && c["data"] == true;
    while !peer.servo_calls.iter().any(is_pause) {
        peer.next("servo_call");
    }
    let calls = peer.servo_calls.clone();
    assert!(
        calls.iter().all(|c| c["client_gid_ok"] == true),
        "a Servo request without reach-ros's client GID: {calls:?}"
    );
    let s = peer.status_with("servo_calls", 2);
    assert_eq!(s["values"]["control_requests"], "2", "{s}");
    drop(peer);
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

#[test]
fn twists_reach_a_fast_dds_servo_and_fast_dds_tf_becomes_the_robot_state() {
    if !can_run() {
        return;
    }
    let Some(program) = fast_dds_peer() else {
        return;
    };
    twists_and_tf_through(&reach_tests::unique_namespace("rosfast"), |ns| {
        Peer::start_fast(ns, &program)
    });
}

/// The Fast DDS peer, built once per test process from
/// `tests/fastdds/ros_peer_fastdds.cpp` with g++ against Debian's
/// libfastrtps-dev (which `.ci/setup` installs); `None`, said loudly,
/// without them.
fn fast_dds_peer() -> Option<std::path::PathBuf> {
    static BUILT: std::sync::OnceLock<Option<std::path::PathBuf>> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            let source = concat!(env!("CARGO_MANIFEST_DIR"), "/fastdds/ros_peer_fastdds.cpp");
            let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("ros_peer_fastdds");
            let have =
                std::path::Path::new("/usr/include/fastdds/dds/domain/DomainParticipant.hpp")
                    .exists();
            let built = have
                && Command::new("g++")
                    .args(["-std=c++17", "-O1", "-o"])
                    .arg(&out)
                    .arg(source)
                    .args(["-lfastrtps", "-lfastcdr"])
                    .status()
                    .is_ok_and(|s| s.success());
            if !built {
                eprintln!(
                    "\n\n*** SKIPPED: the Fast DDS peer needs g++ and Debian's libfastrtps-dev \
                     (in .ci/setup; headers present: {have}) ***\n\n"
                );
            }
            built.then_some(out)
        })
        .clone()
}

/// Twists out and TF in through reach-ros, against the peer `start` makes
/// (no reachd on `ns`: the test feeds `{ns}/command` and reads
/// `{ns}/robot_state` itself).
fn twists_and_tf_through(ns: &str, start: impl FnOnce(&str) -> Peer) {
    let ports = Ports::open(ns);
    let ns = ns.to_string();
    let mut peer = start(&ns);
    let next_robot = || ports.next_robot();
    let send = |seq, flags, v, w| ports.send(seq, flags, v, w);

    // The mount, static: camera 5 cm along tool0's y and 10 cm along its z,
    // turned 180° about x (q = (x 1, y 0, z 0, w 0)). The arm, dynamic:
    // tool0 at (0.4, 0.1, 0.5) in base_link, turned 90° about z.
    peer.tf(
        true,
        "tool0",
        "camera_optical_frame",
        [0.0, 0.05, 0.1],
        [1.0, 0.0, 0.0, 0.0],
        0.0,
    );
    let tf_stamp = peer.tf(
        false,
        "base_link",
        "tool0",
        [0.4, 0.1, 0.5],
        [0.0, 0.0, H, H],
        0.0,
    );
    let first = next_robot();
    // By hand: p = (0.4, 0.1, 0.5) + Rz(90°)(0, 0.05, 0.1) = (0.4 − 0.05, 0.1, 0.6);
    // q = (w H, z H) ⊗ (x 1) = (w 0, x H, y H, z 0).
    assert!(
        close(&first.camera_in_world.position_m, &[0.35, 0.1, 0.6], 1e-12),
        "{first:?}"
    );
    let q = first.camera_in_world.orientation_wxyz;
    let sign = if q[1] < 0.0 { -1.0 } else { 1.0 };
    assert!(
        close(&q.map(|x| x * sign), &[0.0, H, H, 0.0], 1e-12),
        "{q:?}"
    );
    // The TF stamp, mapped into CLOCK_MONOTONIC (by this process's own
    // reading of the two clocks' offset; 2 ms for reading them apart).
    let expected = tf_stamp - clock_offset_ns();
    let mapped = first.header.stamp_ns as i64;
    assert!(
        (mapped - expected).abs() < 2_000_000,
        "robot state stamped {mapped}, the TF stamp is {expected} in CLOCK_MONOTONIC"
    );

    // A camera twist v = (0.01, 0.02, 0.03), ω = (0.1, 0, 0). In tool0:
    // R = Rx(180°): R v = (0.01, −0.02, −0.03), R ω = (0.1, 0, 0); the lever
    // arm r = (0, 0.05, 0.1): ω × r = (0, −0.1·0.1, 0.1·0.05) = (0, −0.01, 0.005);
    // v_ee = R v − ω × r = (0.01, −0.01, −0.035).
    //
    // The twists below are checked after a warm-up of zero twists
    // (`Ports::warm_up`; one writer to one reader, RELIABLE: in order).
    let base = ports.warm_up(&mut peer);
    let before = monotonic_ns() as i64;
    send(base + 1, COMMAND_VALID, [0.01, 0.02, 0.03], [0.1, 0.0, 0.0]);
    let twist = next_moving_twist(&mut peer);
    assert_eq!(twist["frame_id"], "tool0", "{twist}");
    assert!(
        close(&floats(&twist["linear"]), &[0.01, -0.01, -0.035], 1e-12),
        "{twist}"
    );
    assert!(
        close(&floats(&twist["angular"]), &[0.1, 0.0, 0.0], 1e-12),
        "{twist}"
    );
    // Stamped in ROS time (CLOCK_REALTIME) with the command's own stamp:
    // within [the moment before it was sent, plus 2 ms of clock reading].
    let stamp = stamp_ns(&twist) - clock_offset_ns();
    assert!(
        stamp >= before - 2_000_000 && stamp <= monotonic_ns() as i64 + 2_000_000,
        "TwistStamped stamp {stamp} (monotonic) against the command's {before}"
    );

    // Two halts: one zero twist. Then a fresh command, the old seq base + 1 again
    // (never sent again), and another fresh one. R v for v = (0, 0, 0.02)
    // is (0, 0, −0.02); for v = (0.03, 0, 0) it is (0.03, 0, 0).
    send(base + 2, COMMAND_VALID | COMMAND_HALT, [0.0; 3], [0.0; 3]);
    send(base + 3, COMMAND_VALID | COMMAND_HALT, [0.0; 3], [0.0; 3]);
    send(base + 4, COMMAND_VALID, [0.0, 0.0, 0.02], [0.0; 3]);
    send(base + 1, COMMAND_VALID, [0.01, 0.02, 0.03], [0.1, 0.0, 0.0]);
    send(base + 5, COMMAND_VALID, [0.03, 0.0, 0.0], [0.0; 3]);
    let seen: Vec<(Vec<f64>, Vec<f64>)> = (0..3)
        .map(|_| {
            let t = peer.next("twist");
            (floats(&t["linear"]), floats(&t["angular"]))
        })
        .collect();
    let expected = [
        ([0.0; 3], [0.0; 3]),
        ([0.0, 0.0, -0.02], [0.0; 3]),
        ([0.03, 0.0, 0.0], [0.0; 3]),
    ];
    for (got, want) in seen.iter().zip(&expected) {
        assert!(
            close(&got.0, &want.0, 1e-12) && close(&got.1, &want.1, 1e-12),
            "twists in order {seen:?}, expected {expected:?}"
        );
    }
    if !peer.fast {
        // The counters, in `/reach/status` (which the Cyclone peer reads).
        let s = peer.status_with("commands_old", 1);
        assert_eq!(s["values"]["halts_sent"], "1", "{s}");
        // The warm-up's `base` zero twists, then base + 1, + 4 and + 5.
        assert_eq!(s["values"]["twists_sent"], (base + 3).to_string(), "{s}");
    }

    // A stale transform (10 s old) and a malformed one (a quaternion of
    // norm 2) publish nothing: the next robot state is the fresh pose after
    // them, with the next seq. By hand: (0.5, 0.2, 0.5) + (−0.05, 0, 0.1).
    peer.tf(
        false,
        "base_link",
        "tool0",
        [9.0, 9.0, 9.0],
        [0.0, 0.0, H, H],
        10.0,
    );
    peer.tf(
        false,
        "base_link",
        "tool0",
        [8.0, 8.0, 8.0],
        [0.0, 0.0, 0.0, 2.0],
        0.0,
    );
    peer.tf(
        false,
        "base_link",
        "tool0",
        [0.5, 0.2, 0.5],
        [0.0, 0.0, H, H],
        0.0,
    );
    let fresh = next_robot();
    assert_eq!(fresh.header.seq, first.header.seq + 1, "{fresh:?}");
    assert!(
        close(&fresh.camera_in_world.position_m, &[0.45, 0.2, 0.6], 1e-12),
        "{fresh:?}"
    );
    // The arm moved 0.1 m along base y in the time between the two TF
    // stamps: in the camera frame that is R_cam⁻¹ (0, 0.1, 0) / dt, nonzero.
    assert!(
        fresh
            .twist_in_camera
            .linear_m_s
            .iter()
            .any(|v| v.abs() > 0.0)
    );
    assert_eq!(fresh.applied_command_seq, base + 5, "the last command sent");
    // No reachd on this namespace: a service call says so, never hangs.
    let r = peer.call("arm");
    assert_eq!(r["success"], false, "{r}");
    assert!(
        r["message"]
            .as_str()
            .unwrap()
            .contains(&format!("no reachd on namespace `{ns}`")),
        "{r}"
    );
    if peer.fast {
        return;
    }
    let s = peer.status_with("tf_malformed", 1);
    assert_eq!(s["level"], 3, "no status from reachd is STALE: {s}");
    assert!(
        s["values"]["tf_stale"]
            .as_str()
            .unwrap()
            .parse::<u64>()
            .unwrap()
            >= 1,
        "{s}"
    );
}

#[test]
fn trigger_services_answer_with_reachds_answer() {
    if !can_run() {
        return;
    }
    let ns = reach_tests::unique_namespace("rossrv");
    let mut daemon = reach_tests::start_disarmed_daemon(&ns);
    let probe = reach_tests::status_probe(&ns);
    let mut peer = Peer::start(&ns);
    // reachd, disarmed and without a sensor, refuses arm and teach for the
    // want of a sensor (ipc_types' refusal NO_SENSOR) and accepts disarm.
    let no_sensor = format!(
        "refused: {}",
        ipc_types::refusal::text(ipc_types::refusal::NO_SENSOR)
    );
    for (service, success, starts) in [
        ("arm", false, no_sensor.as_str()),
        ("teach", false, no_sensor.as_str()),
        ("disarm", true, "accepted; armed: false"),
    ] {
        let r = peer.call(service);
        assert_eq!(r["service"], service);
        assert_eq!(r["success"], success, "{r}");
        assert!(
            r["message"].as_str().unwrap().starts_with(starts),
            "{service}: {r}"
        );
    }
    // The status a ROS user echoes: reachd's state as reachd itself
    // publishes it on `{ns}/status` (disarmed without a sensor: it waits
    // for one), the namespace.
    let s = peer.status_with("control_requests", 3);
    let own = reach_tests::next_status(&probe, &mut daemon);
    let state = ipc_types::ServoState::from_u32(own.state).name();
    assert_eq!(s["message"], state, "{s}");
    assert_eq!(s["values"]["state"], state, "{s}");
    assert_eq!(s["level"], 0, "{s}");
    assert_eq!(s["hardware_id"], ns.as_str(), "{s}");
    assert_eq!(s["name"], "/reach", "{s}");
    drop(peer);
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

/// `servo.integration`: a Servo that does not answer is asked again until it
/// does, each failed call counted in `/reach/status`; a reachd
/// that is disarmed when reach-ros starts leaves the Servo it found running
/// alone (no pause call).
#[test]
fn servo_integration_asks_until_servo_answers() {
    if !can_run() {
        return;
    }
    let ns = reach_tests::unique_namespace("rosservo");
    let mut daemon = reach_tests::start_disarmed_daemon(&ns);
    let mut peer = Peer::start_with(&ns, "[servo]\nintegration = true\n", false);
    let switch = |c: &Value, answered: bool| {
        c["service"] == "switch_command_type" && c["command_type"] == 1 && c["answered"] == answered
    };
    // Unanswered, the request is sent again (within a call, and by the
    // next call), and a whole call unanswered counts one failure. Then
    // Servo answers, and the next call succeeds.
    while peer.servo_calls.iter().filter(|c| switch(c, false)).count() < 2 {
        peer.next("servo_call");
    }
    let failed = peer.status_with("servo_call_failures", 1);
    assert_eq!(failed["values"]["servo_calls"], "0", "{failed}");
    peer.send(&json!({"op": "servo", "answer": true}));
    peer.next("servo_set");
    while !peer.servo_calls.iter().any(|c| switch(c, true)) {
        peer.next("servo_call");
    }
    let s = peer.status_with("servo_calls", 1);
    assert_eq!(s["values"]["servo_calls"], "1", "{s}");
    let calls = peer.servo_calls.clone();
    assert!(
        calls.iter().all(|c| c["service"] == "switch_command_type"),
        "a pause call for a reachd disarmed from the start: {calls:?}"
    );
    drop(peer);
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

#[test]
fn a_bad_config_key_exits_2_naming_it() {
    for (text, key) in [
        ("[frames]\ncamera = \"\"\n", "frames.camera"),
        ("[node]\ndomain_id = 300\n", "node.domain_id"),
        ("[timing]\ntf_max_age_s = -1\n", "timing.tf_max_age_s"),
        ("[topics]\ntwist = \"servo\"\n", "topics.twist"),
        ("[qos]\ndepth = 0\n", "qos.depth"),
        (
            "[qos]\ntf_reliability = \"sometimes\"\n",
            "qos.tf_reliability",
        ),
        ("[services]\narm = true\n", "services.arm"),
        ("[node]\nmiddleware = \"mqtt\"\n", "node.middleware"),
        ("[zenoh]\nconnect = [\"nowhere\"]\n", "zenoh.connect"),
        (
            "[node]\nmiddleware = \"zenoh\"\n[zenoh]\nconnect = []\nlisten = []\n",
            "zenoh.connect",
        ),
    ] {
        let path = reach_tests::temp_path("ros-bad", "toml");
        std::fs::write(&path, text).unwrap();
        let out = Command::new(binary("reach-ros"))
            .args(["--config", path.to_str().unwrap()])
            .output()
            .expect("run reach-ros");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{text}: {stderr}");
        assert!(stderr.contains(&format!("`{key}`")), "{text}: {stderr}");
        let _ = std::fs::remove_file(&path);
    }
    // The defaults, printed, are config/ros.toml's values.
    let out = Command::new(binary("reach-ros"))
        .args(["--print-config", "--namespace", "cellx"])
        .output()
        .expect("run reach-ros");
    let printed = reach_tests::printed_config(&out);
    assert_eq!(printed["namespace"].as_str(), Some("cellx"));
    assert_eq!(printed["frames"]["end_effector"].as_str(), Some("tool0"));
    assert_eq!(
        printed["topics"]["twist"].as_str(),
        Some("/servo_node/delta_twist_cmds")
    );
}

/// The whole cell with its robot on ROS 2: the peer is the arm under MoveIt
/// Servo (it integrates each TwistStamped on `/servo_node/delta_twist_cmds`
/// as the velocity of tool0's origin in the twist's frame, at 250 Hz of the
/// wall clock, and publishes base_link → tool0 on `/tf`; the mount tool0 →
/// camera_optical_frame on `/tf_static`); reach-ros turns TF into
/// `{ns}/robot_state` and reachd's camera twists into tool0 twists;
/// `reach-sim --robot external` renders the stripe at each pose reach-ros
/// reports; reachd interpolates the pose at each sample. Graded by
/// reach-sim's truth at those poses: converged, and the camera (not
/// tool0) on a straight line, which holds only if reach-ros took the
/// mount's lever arm out of the twist (v_ee = v_cam − ω × r: here r is
/// 16 cm, and the reach turns the camera by about 0.3 rad, so a twist sent
/// as is would bend the path by centimetres).
#[test]
fn the_cell_closes_through_moveit_servo_and_tf_on_cyclone_dds() {
    if !can_run() {
        return;
    }
    cell_closes_through("roscell", |ns| {
        Peer::start_with(ns, "[servo]\nintegration = true\n", true)
    });
}

/// The same cell with its robot on an rmw_zenoh ROS 2: the arm, Servo's
/// services and TF (the mount from a TRANSIENT_LOCAL cache) on Zenoh.
#[test]
fn the_cell_closes_through_moveit_servo_and_tf_on_rmw_zenoh() {
    if !can_run_zenoh() {
        return;
    }
    cell_closes_through("roszcell", |ns| {
        Peer::start_zenoh(ns, "[servo]\nintegration = true\n", true, None)
    });
}

fn cell_closes_through(prefix: &str, start: impl FnOnce(&str) -> Peer) {
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};
    use reach_core::control::ControllerKind;
    use reach_rt::pairing::PairingMode;
    let ns = reach_tests::unique_namespace(prefix);
    let s = reach_tests::scenario("workcell");
    let mut cfg = reach_rt::config::DaemonConfig::defaults();
    cfg.servo = reach_tests::servo_config(&s, ControllerKind::Quaternion);
    cfg.pairing.mode = PairingMode::Interpolate;
    let path = reach_tests::temp_path("roscell-reachd", "toml");
    std::fs::write(&path, reach_rt::config::to_toml(&cfg)).unwrap();
    let probe = reach_tests::Probe::new(&ns);
    let mut daemon = reach_tests::Child::start_ready(
        "reachd",
        &["--config", path.to_str().unwrap(), "--namespace", &ns],
        &[],
    );
    let mut sim = reach_tests::Child::start_ready(
        "reach-sim",
        &[
            "--robot",
            "external",
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
        ],
        &[],
    );
    // reach-ros selects TWIST in Servo and resumes it (reachd starts armed):
    // the peer's arm, as a stock Servo, moves for no twist before that.
    let mut peer = start(&ns);
    // The mount: the camera 4 cm along tool0's x and 15 cm along its z,
    // turned 0.4 rad about tool0's y.
    let mount_q = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.4, 0.0));
    let mount_t = Vector3::new(0.04, 0.0, 0.15);
    // tool0 where the scenario's camera starts: R_ee = R_cam R_m⁻¹,
    // p_ee = p_cam − R_ee t_m.
    let world = reach_sim::Simulator::new(s.clone()).unwrap();
    let (q_cam, p_cam) = world.world().start;
    let q_ee = q_cam * mount_q.inverse();
    let p_ee = p_cam - q_ee * mount_t;
    let xyzw = |q: &UnitQuaternion<f64>| {
        let q: &Quaternion<f64> = q.as_ref();
        [q.i, q.j, q.k, q.w]
    };
    peer.send(&json!({
        "op": "robot", "rate_hz": 250.0, "timeout_s": 0.1, "servo_strict": true,
        "base": "base_link", "ee": "tool0", "camera": "camera_optical_frame",
        "t": [p_ee.x, p_ee.y, p_ee.z], "q": xyzw(&q_ee),
        "mount_t": [mount_t.x, mount_t.y, mount_t.z], "mount_q": xyzw(&mount_q),
    }));
    peer.next("robot_started");
    // Until converged by truth and held 2 s (a hang guard of 60 s).
    let (truth, statuses, _) = probe.collect(GUARD, |t, _, _| {
        reach_tests::converged_by_truth(&s, t).is_some_and(|at| {
            t.last()
                .is_some_and(|l| l.header.sim_time_ns as f64 * 1e-9 > at + 2.0)
        })
    });
    peer.send(&json!({"op": "robot_stop"}));
    let arm = peer.next("robot_stopped");
    // Servo's calls so far: TWIST selected, then resumed for the armed
    // reachd (each perhaps more than once: a request sent before discovery
    // matched is lost and asked again).
    let calls = peer.servo_calls.clone();
    // Disarmed: reach-ros pauses Servo.
    let r = peer.call("disarm");
    assert_eq!(r["success"], true, "{r}");
    let is_pause = |c: &Value| c["service"] == "pause_servo" && c["data"] == true;
    while !peer.servo_calls.iter().any(is_pause) {
        peer.next("servo_call");
    }
    let pause = peer
        .servo_calls
        .iter()
        .find(|c| is_pause(c))
        .unwrap()
        .clone();
    let answered = |service: &str, key: &str, value: Value| {
        calls
            .iter()
            .any(|c| c["service"] == service && c[key] == value && c["answered"] == true)
    };
    assert!(
        answered("switch_command_type", "command_type", json!(1)),
        "TWIST was never selected: {calls:?}"
    );
    assert!(
        answered("pause_servo", "data", json!(false)),
        "Servo was never resumed for the armed reachd: {calls:?}"
    );
    assert!(
        !calls.iter().any(is_pause),
        "Servo paused while reachd was armed: {calls:?}"
    );
    assert_eq!(pause["answered"], true, "{pause}");
    assert!(sim.terminate_cleanly(), "reach-sim: {}", sim.stderr());
    assert!(daemon.terminate_cleanly(), "reachd: {}", daemon.stderr());
    let _ = std::fs::remove_file(&path);
    let converged = reach_tests::converged_by_truth(&s, &truth);
    let last = statuses.last().expect("statuses").counters;
    let servo_start = statuses
        .iter()
        .find(|st| {
            matches!(
                ipc_types::ServoState::from_u32(st.state),
                ipc_types::ServoState::Servoing
            )
        })
        .map_or(0, |st| st.header.sim_time_ns);
    let servoing: Vec<_> = truth
        .iter()
        .copied()
        .filter(|t| t.header.sim_time_ns >= servo_start)
        .collect();
    let path_metrics = reach_sim::metrics::path(&servoing);
    eprintln!(
        "servo calls: {calls:?}, then {pause}; arm: {arm}; {} truths; converged at {converged:?} s; camera path: segment {:.1} mm, \
         max deviation {:.3} mm, mean {:.3} mm; samples used {}, unpaired {}, rejected {}",
        truth.len(),
        path_metrics.segment_m * 1e3,
        path_metrics.max_deviation_m * 1e3,
        path_metrics.mean_deviation_m * 1e3,
        last.samples_used,
        last.unpaired_samples,
        last.rejected_samples()
    );
    assert!(converged.is_some(), "not converged by truth");
    assert_eq!(arm["unknown_frames"], 0, "{arm}");
    assert!(arm["twists"].as_u64().unwrap() > 1000, "{arm}");
    assert!(last.samples_used > 1000, "{last:?}");
    let end = truth.last().unwrap();
    assert!((end.tau - 1.0).abs() < 0.02, "τ at the end {}", end.tau);
    assert!(
        path_metrics.max_deviation_m < 0.005,
        "the camera left the straight line by {:.1} mm",
        path_metrics.max_deviation_m * 1e3
    );
}
