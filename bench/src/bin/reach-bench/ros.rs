//! `reach-bench ros` (issue 25): reach-ros against an independent DDS,
//! Eclipse Cyclone DDS (PyPI `cyclonedds`, `bench/py/ros_bench_peer.py`),
//! every DDS process inside one private network namespace with only
//! loopback (multicast routed on it); iceoryx2 crosses that boundary, so
//! reachd and this process stay outside. Three phases, one run:
//!
//! 1. The DDS floor: a Cyclone writer to a Cyclone reader, TwistStamped at
//!    1 kHz stamped at write (CLOCK_REALTIME), arrival stamped by the reader.
//! 2. reach-ros alone: this process publishes `TwistCommand`s on
//!    `{ns}/command` at 1 kHz (stamped CLOCK_MONOTONIC at publish; reach-ros
//!    stamps each TwistStamped with its command's time in ROS time), the
//!    same Cyclone reader stamps their arrival; the peer publishes
//!    base_link → tool0 on `/tf` at 500 Hz (stamped at write) and this
//!    process stamps each `RobotState` on `{ns}/robot_state` at arrival
//!    against its stamp (the TF stamp mapped to CLOCK_MONOTONIC); reach-ros's
//!    CPU (its /proc utime + stime over the wall time) meanwhile.
//! 3. Beside reachd: the workcell in real time (reachd on its 1 kHz timer),
//!    first with reach-sim's own robot (the baseline), then as a ROS cell:
//!    `reach-sim --robot external`, reach-ros and the arm on Cyclone DDS
//!    (`tests/py/ros_peer.py`: tool0 integrated from each TwistStamped, TF
//!    at 500 Hz), and reach-bridge forwarding every command to a Zenoh
//!    subscriber: the same commands to DDS and to Zenoh, and reachd's
//!    deadline misses and loop allocations in both windows.
//!
//! 4. The pose reachd pairs with each sample: reachd's own tick in lockstep
//!    (reach_launcher::pairing_flight) on the workcell, robot states at
//!    500 Hz out of step with 1 kHz samples that arrive 3 ms after their
//!    stamp, each step's pose against the emulator's exact pose at the
//!    sample's stamp.
//!
//! The DDS figures are CLOCK_REALTIME at arrival minus a CLOCK_REALTIME
//! stamp; the iceoryx2 and Zenoh figures CLOCK_MONOTONIC minus
//! CLOCK_MONOTONIC; one machine, so both are one clock's differences.

use crate::stats::{Series, TABLE_HEADER};
use ipc_types::{
    COMMAND_VALID, Header, RobotState, ServoStatus, Twist, TwistCommand, service as leaf,
};
use reach_bench::cell::{
    Launch, Netns, cpu_seconds, err, realtime_workcell, sibling, status_subscriber, stop,
};
use reach_launcher::remote::{ZenohSettings, telemetry_key};
use reach_rt::ipc::{event_service, monotonic_ns, node, service};
use std::fmt::Write as _;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Cyclone DDS on the namespace's loopback only.
const CYCLONE_LO: &str = "<CycloneDDS><Domain><General><Interfaces>\
    <NetworkInterface name=\"lo\" multicast=\"true\"/></Interfaces></General></Domain></CycloneDDS>";

/// The two peers: Cyclone DDS, and rmw_zenoh on Eclipse Zenoh.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    Dds,
    Zenoh,
}

impl Side {
    fn script(self) -> PathBuf {
        PathBuf::from(match self {
            Side::Dds => concat!(env!("CARGO_MANIFEST_DIR"), "/py/ros_bench_peer.py"),
            Side::Zenoh => concat!(env!("CARGO_MANIFEST_DIR"), "/py/ros_zenoh_bench_peer.py"),
        })
    }

    fn name(self) -> &'static str {
        match self {
            Side::Dds => "Cyclone DDS",
            Side::Zenoh => "rmw_zenoh (Eclipse Zenoh)",
        }
    }

    fn short(self) -> &'static str {
        match self {
            Side::Dds => "Cyclone",
            Side::Zenoh => "Zenoh",
        }
    }
}

/// A started process, stopped (SIGTERM, then SIGKILL) when dropped, so an
/// error part-way through a phase leaves nothing running.
struct Guard(Child);

impl Guard {
    fn id(&self) -> u32 {
        self.0.id()
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        stop(&mut self.0);
    }
}

/// A peer process (`ros_bench_peer.py ROLE ...` or
/// `ros_zenoh_bench_peer.py ROLE ...`) in the namespace.
struct Py {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
    name: String,
}

impl Py {
    fn start(net: &Netns, dir: &Path, name: &str, args: &[&str]) -> Result<Self, String> {
        Self::start_on(Side::Dds, net, dir, name, args)
    }

    fn start_on(
        side: Side,
        net: &Netns,
        dir: &Path,
        name: &str,
        args: &[&str],
    ) -> Result<Self, String> {
        let mut c = net.command(Path::new("python3"));
        c.arg(side.script())
            .args(args)
            .env("CYCLONEDDS_URI", CYCLONE_LO)
            .stdout(Stdio::piped())
            .stderr(
                std::fs::File::create(dir.join(format!("{name}.log")))
                    .map_or_else(|_| Stdio::null(), Stdio::from),
            );
        let mut child = c.spawn().map_err(|e| err(name, e))?;
        let out = child.stdout.take().ok_or("peer stdout")?;
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(Self {
            child,
            lines,
            name: name.into(),
        })
    }

    /// Waits for the peer's `matched` line (a hang guard of 60 s).
    fn matched(&mut self) -> Result<(), String> {
        let give_up = Instant::now() + Duration::from_secs(60);
        loop {
            match self.lines.recv_timeout(Duration::from_millis(100)) {
                Ok(l) if l.trim() == "matched" => return Ok(()),
                Ok(_) => {}
                Err(_) => {
                    if let Ok(Some(s)) = self.child.try_wait() {
                        return Err(format!("{} exited with {s} before matching", self.name));
                    }
                    if Instant::now() > give_up {
                        return Err(format!("{}: no match in 60 s", self.name));
                    }
                }
            }
        }
    }

    fn wait(&mut self, guard: Duration) -> Result<(), String> {
        let give_up = Instant::now() + guard;
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return if s.success() {
                    Ok(())
                } else {
                    Err(format!("{} exited with {s}", self.name))
                };
            }
            if Instant::now() > give_up {
                let _ = self.child.kill();
                let _ = self.child.wait();
                return Err(format!("{}: no end in {guard:?}", self.name));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Py {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The reader's latencies file as a series.
fn latencies(path: &Path, name: &str) -> Result<(Series, serde_json::Value), String> {
    let text = std::fs::read_to_string(path).map_err(|e| err("reader output", e))?;
    let doc: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| err("reader output", e))?;
    let mut s = Series::new(name);
    for v in doc["latencies_ns"].as_array().ok_or("no latencies")? {
        s.push(v.as_i64().unwrap_or(0));
    }
    Ok((s, doc["frame_ids"].clone()))
}

fn reach_ros_config(dir: &Path, ns: &str, side: Side) -> Result<PathBuf, String> {
    let path = dir.join(format!("ros-{ns}.toml"));
    let middleware = match side {
        Side::Dds => "service_mapping = \"cyclone\"\n",
        Side::Zenoh => "middleware = \"zenoh\"\n",
    };
    let zenoh = match side {
        Side::Dds => "",
        Side::Zenoh => {
            "[zenoh]\nconnect = [\"tcp/127.0.0.1:7447\"]\nlisten = [\"tcp/127.0.0.1:0\"]\n"
        }
    };
    std::fs::write(
        &path,
        format!(
            "namespace = \"{ns}\"\n[node]\n{middleware}\
             [timing]\ntf_max_age_s = 0.5\ncommand_max_age_s = 0.5\n{zenoh}"
        ),
    )
    .map_err(|e| err("reach-ros config", e))?;
    Ok(path)
}

fn start_reach_ros(
    net: &Netns,
    dir: &Path,
    ns: &str,
    tag: &str,
    side: Side,
) -> Result<Child, String> {
    let config = reach_ros_config(dir, ns, side)?;
    let mut c = net.command(&sibling("reach-ros")?);
    c.args(["--config", config.to_str().unwrap_or_default()])
        .env("REACH_LOG", "info,rustdds=warn,ros2_client=warn,zenoh=warn");
    Launch { dir }.start_command(c, "reach-ros", tag)
}

/// One middleware's floor and reach-ros alone on it.
struct Alone {
    side: Side,
    floor: Series,
    floor_sent: usize,
    twist: Series,
    commands: u64,
    frames: serde_json::Value,
    tf_to_state: Series,
    ros_cpu_pct: f64,
    ros_seconds: f64,
    /// The middleware's own cost of the same traffic.
    cpu_floor: Option<CpuFloor>,
    /// (reach-ros, floor) CPU %, pairs measured back to back.
    cpu_pairs: Vec<(f64, f64)>,
}

struct Measured {
    dds: Alone,
    /// None when the rmw_zenoh peer's modules are missing.
    zenoh: Option<Alone>,
    beside: Option<Beside>,
    pairing: Option<Pairing>,
}

/// Part 4: the used pose's error at each step, against the exact pose.
struct Pairing {
    /// p50, p99, max: mm.
    mm: [f64; 3],
    /// p50, p99, max: degrees.
    deg: [f64; 3],
    steps: u64,
    samples_used: u64,
    unpaired: u64,
    converged_s: Option<f64>,
}

/// Flies the workcell through reachd's tick with 500 Hz states and late
/// samples (reach_launcher::pairing_flight) and grades the poses it paired.
fn pairing() -> Result<Pairing, String> {
    let s = reach_sim::scenario::Scenario::load("workcell", None).map_err(|e| format!("{e:?}"))?;
    let f = reach_launcher::pairing_flight::fly(&s, s.duration_s, f64::INFINITY, |tick| tick())?;
    let q = |mut v: Vec<f64>| -> [f64; 3] {
        v.sort_by(f64::total_cmp);
        let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        if v.is_empty() {
            [f64::NAN; 3]
        } else {
            [at(0.5), at(0.99), at(1.0)]
        }
    };
    let counters = f.control.last_status().counters;
    let limits = reach_launcher::lockstep::Limits::for_scenario(&s);
    let n_goal = nalgebra::Vector3::from(s.goal.normal_in_goal).normalize();
    let e = reach_sim::metrics::evaluate(
        &f.truth,
        f.servo_start_ns,
        None,
        &n_goal,
        &limits.criteria(&s),
    )
    .ok_or("the pairing flight has no truth to evaluate")?;
    Ok(Pairing {
        mm: q(f.errors.iter().map(|e| e.0).collect()),
        deg: q(f.errors.iter().map(|e| e.1).collect()),
        steps: f.steps,
        samples_used: counters.samples_used,
        unpaired: counters.unpaired_samples,
        converged_s: e.success.then_some(e.convergence_time_s).flatten(),
    })
}

struct Beside {
    quiet: (ServoStatus, ServoStatus),
    with: (ServoStatus, ServoStatus),
    dds: Series,
    at_arm: Series,
    zenoh: Series,
    ros_cpu_pct: f64,
    seconds: f64,
    /// reachd's state at the end of the ROS window was Converged.
    converged: bool,
}

/// The floor, then reach-ros alone, on one peer's middleware.
fn alone(net: &Netns, dir: &Path, seconds: f64, side: Side) -> Result<Alone, String> {
    let secs = format!("{seconds}");
    // 1. The floor: the peer's middleware to itself.
    eprintln!("ros: the {} floor…", side.name());
    // rmw_zenoh's sessions find each other through a router.
    let _router = match side {
        Side::Dds => None,
        Side::Zenoh => {
            let mut r = Py::start_on(side, net, dir, "zenoh-router", &["router"])?;
            r.matched()?;
            Some(r)
        }
    };
    let floor_writer = match side {
        Side::Dds => "",
        Side::Zenoh => "bench_floor",
    };
    let floor_out = dir.join("floor.json");
    let mut floor_args = vec![
        "sub",
        "--seconds",
        &secs,
        "--out",
        floor_out.to_str().unwrap_or_default(),
    ];
    if side == Side::Zenoh {
        floor_args.extend(["--writer", floor_writer]);
    }
    let mut reader = Py::start_on(side, net, dir, "floor-sub", &floor_args)?;
    let mut writer = Py::start_on(
        side,
        net,
        dir,
        "floor-pub",
        &["floor-pub", "--rate", "1000", "--seconds", &secs],
    )?;
    reader.matched()?;
    writer.wait(Duration::from_secs_f64(seconds + 60.0))?;
    reader.wait(Duration::from_secs(30))?;
    let (floor, _) = latencies(
        &floor_out,
        &format!(
            "TwistStamped {} → {} (floor), 1 kHz",
            side.short(),
            side.short()
        ),
    )?;

    // 2. reach-ros alone, then the middleware's floor of its CPU; then
    // more pairs of the two, shorter, since this machine's speed moves
    // from minute to minute (each pair is measured back to back).
    eprintln!(
        "ros: reach-ros on {}, 1 kHz commands and 500 Hz TF…",
        side.name()
    );
    let main = ros_window(net, dir, seconds, side, 0)?;
    let first_floor = cpu_floor(net, dir, seconds, side)?;
    let mut pairs = vec![(main.cpu_pct, first_floor.cpu_pct)];
    for round in 1..CPU_PAIRS {
        eprintln!("ros: CPU pair {} of {CPU_PAIRS}…", round + 1);
        let w = ros_window(net, dir, CPU_PAIR_S, side, round)?;
        let f = cpu_floor(net, dir, CPU_PAIR_S, side)?;
        pairs.push((w.cpu_pct, f.cpu_pct));
    }
    Ok(Alone {
        cpu_floor: Some(first_floor),
        cpu_pairs: pairs,
        side,
        floor_sent: floor.values_ns.len(),
        floor,
        twist: main.twist,
        commands: main.commands,
        frames: main.frames,
        tf_to_state: main.tf_to_state,
        ros_cpu_pct: main.cpu_pct,
        ros_seconds: main.seconds,
    })
}

/// Pairs of (reach-ros, floor) CPU windows per middleware: the first of
/// `seconds`, the others of [`CPU_PAIR_S`].
const CPU_PAIRS: usize = 3;
const CPU_PAIR_S: f64 = 5.0;

/// One window of reach-ros on a middleware: its CPU, and what the readers saw.
struct RosWindow {
    twist: Series,
    frames: serde_json::Value,
    commands: u64,
    tf_to_state: Series,
    cpu_pct: f64,
    seconds: f64,
}

/// reach-ros started fresh with its peers (TF at 500 Hz, a twist reader),
/// 1 kHz commands into `{ns}/command` for `seconds` + 1 s, its CPU over
/// that window.
fn ros_window(
    net: &Netns,
    dir: &Path,
    seconds: f64,
    side: Side,
    round: usize,
) -> Result<RosWindow, String> {
    let ns = format!(
        "bros{}{}r{round}",
        side.short().to_lowercase(),
        std::process::id()
    );

    let ros = start_reach_ros(
        net,
        dir,
        &ns,
        &format!("reach-ros-{}-{round}", side.short()),
        side,
    )?;
    let ros = Guard(ros);
    let twist_out = dir.join(format!("alone-{round}.json"));
    let (tf, mut reader) = tf_and_reader(
        net,
        dir,
        side,
        &format!("alone-{round}"),
        seconds,
        &twist_out,
    )?;
    let node = node("bench-ros").map_err(|e| e.to_string())?;
    let commands = service::<TwistCommand>(&node, &ns, leaf::COMMAND)
        .map_err(|e| e.to_string())?
        .publisher_builder()
        .create()
        .map_err(|e| err("command publisher", format!("{e:?}")))?;
    let ready = event_service(&node, &ns, leaf::COMMAND_READY)
        .map_err(|e| e.to_string())?
        .notifier_builder()
        .create()
        .map_err(|e| err("command_ready notifier", format!("{e:?}")))?;
    let states = service::<RobotState>(&node, &ns, leaf::ROBOT_STATE)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(reach_rt::ipc::SUBSCRIBER_MAX_BUFFER)
        .create()
        .map_err(|e| err("robot state subscriber", format!("{e:?}")))?;
    let mut tf_to_state = Series::new(&format!(
        "TF published ({}, 500 Hz) → RobotState on {{ns}}/robot_state",
        side.short()
    ));
    // Let reach-ros see the tree and the command publisher.
    std::thread::sleep(Duration::from_millis(500));
    while let Ok(Some(_)) = states.receive() {}
    let cpu0 = cpu_seconds(ros.id()).ok_or("reach-ros CPU")?;
    let t0 = Instant::now();
    let period = Duration::from_millis(1);
    let (mut next, mut seq) = (Instant::now(), 0u64);
    while t0.elapsed().as_secs_f64() < seconds + 1.0 {
        seq += 1;
        let t = (seq as f64) * 1e-3;
        commands
            .send_copy(TwistCommand {
                header: Header::new(seq, monotonic_ns(), 0),
                twist_in_camera: Twist {
                    linear_m_s: [0.01 * t.sin(), 0.0, 0.005],
                    angular_rad_s: [0.0, 0.02, 0.0],
                },
                flags: COMMAND_VALID,
                ..TwistCommand::default()
            })
            .map_err(|e| err("send", format!("{e:?}")))?;
        let _ = ready.notify();
        while let Ok(Some(s)) = states.receive() {
            let now = monotonic_ns();
            tf_to_state.push(now as i64 - s.payload().header.stamp_ns as i64);
        }
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu1 = cpu_seconds(ros.id()).ok_or("reach-ros CPU")?;
    reader.wait(Duration::from_secs(60))?;
    let (twist, frames) = latencies(
        &twist_out,
        &format!(
            "TwistCommand on {{ns}}/command → TwistStamped at a {} reader via reach-ros, 1 kHz",
            side.short()
        ),
    )?;
    drop(ros);
    drop(tf);
    Ok(RosWindow {
        twist,
        frames,
        commands: seq,
        tf_to_state,
        cpu_pct: 100.0 * (cpu1 - cpu0) / wall,
        seconds: wall,
    })
}

/// The middleware's floor of reach-ros's CPU, right after reach-ros's own
/// figure: `reach-ros-floor` (a bare node with reach-ros's topics, types and
/// QoS, a TwistStamped every millisecond from its own timer, every TF sample
/// taken, nothing else) against the same peers, over the same window.
fn cpu_floor(net: &Netns, dir: &Path, seconds: f64, side: Side) -> Result<CpuFloor, String> {
    eprintln!(
        "ros: the {} floor of reach-ros's CPU (a bare node)…",
        side.name()
    );
    let mut c = net.command(&sibling("reach-ros-floor")?);
    if side == Side::Zenoh {
        c.arg("--zenoh");
    }
    c.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(
        std::fs::File::create(dir.join("reach-ros-floor.log"))
            .map_or_else(|_| Stdio::null(), Stdio::from),
    );
    let mut node = Guard(c.spawn().map_err(|e| err("reach-ros-floor", e))?);
    let stdin = node.0.stdin.take();
    let mut stdout = std::io::BufReader::new(node.0.stdout.take().ok_or("floor stdout")?);
    let out = dir.join("cpu-floor.json");
    let (_tf, mut reader) = tf_and_reader(net, dir, side, "cpu-floor", seconds, &out)?;
    // As for reach-ros: half a second for discovery to settle.
    std::thread::sleep(Duration::from_millis(500));
    let cpu0 = cpu_seconds(node.id()).ok_or("reach-ros-floor CPU")?;
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(seconds + 1.0));
    let wall = t0.elapsed().as_secs_f64();
    let cpu1 = cpu_seconds(node.id()).ok_or("reach-ros-floor CPU")?;
    // Closing its input stops it; it then says what it wrote and took.
    drop(stdin);
    let mut said = String::new();
    for _ in 0..2 {
        said.clear();
        let _ = stdout.read_line(&mut said);
        if said.trim_start().starts_with('{') {
            break;
        }
    }
    let said: serde_json::Value =
        serde_json::from_str(said.trim()).map_err(|e| err("reach-ros-floor's counts", e))?;
    reader.wait(Duration::from_secs(60))?;
    let (twists, _) = latencies(&out, "floor twists")?;
    drop(node);
    Ok(CpuFloor {
        cpu_pct: 100.0 * (cpu1 - cpu0) / wall,
        seconds: wall,
        twists_received: twists.values_ns.len(),
        tf_taken: said["tf_taken"].as_u64().unwrap_or(0),
    })
}

/// The peers of a reach-ros window or a floor's: TF at 500 Hz (for
/// `seconds` + 10 s) and a twist reader that records `seconds` of arrivals
/// into `out`, each matched to the node under test before this returns.
fn tf_and_reader(
    net: &Netns,
    dir: &Path,
    side: Side,
    tag: &str,
    seconds: f64,
    out: &Path,
) -> Result<(Py, Py), String> {
    let tf_secs = format!("{}", seconds + 10.0);
    let mut tf = Py::start_on(
        side,
        net,
        dir,
        &format!("{tag}-tf-500"),
        &["tf", "--rate", "500", "--seconds", &tf_secs],
    )?;
    tf.matched()?;
    let mut reader = Py::start_on(
        side,
        net,
        dir,
        &format!("{tag}-sub"),
        &[
            "sub",
            "--seconds",
            &format!("{seconds}"),
            "--out",
            out.to_str().unwrap_or_default(),
        ],
    )?;
    reader.matched()?;
    Ok((tf, reader))
}

/// A bare node's CPU with reach-ros's traffic.
struct CpuFloor {
    cpu_pct: f64,
    seconds: f64,
    twists_received: usize,
    tf_taken: u64,
}

/// The median of `v` (NaN when empty).
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// Whether the rmw_zenoh peer can run.
fn zenoh_available() -> bool {
    std::process::Command::new("python3")
        .args([
            "-c",
            "import zenoh, zenoh.ext, rosbags, xxhash, cyclonedds.domain",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|st| st.success())
}

pub fn run(seconds: f64, out: &Path) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("reach-bench-ros-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| err("run dir", e))?;
    std::fs::create_dir_all(out).map_err(|e| err("out dir", e))?;
    let available = std::process::Command::new("python3")
        .args(["-c", "import cyclonedds.domain"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !available {
        return Err("Python's cyclonedds is missing (`pip install cyclonedds`, .ci/setup)".into());
    }
    let net = Netns::new(true)?;
    let dds = alone(&net, &dir, seconds, Side::Dds)?;
    let zenoh = if zenoh_available() {
        Some(alone(&net, &dir, seconds, Side::Zenoh)?)
    } else {
        eprintln!(
            "ros: Python's eclipse-zenoh, rosbags or xxhash is missing: no rmw_zenoh figures"
        );
        None
    };
    let mut m = Measured {
        dds,
        zenoh,
        beside: None,
        pairing: None,
    };

    // 3. Beside reachd.
    eprintln!("ros: beside reachd, alone then with reach-ros and reach-bridge…");
    m.beside = Some(beside(&net, &dir, seconds)?);
    drop(net);

    // 4. The pose used at each sample's time.
    eprintln!("ros: the pose paired with each sample, in lockstep…");
    m.pairing = Some(pairing()?);

    let md = markdown(&m, seconds);
    std::fs::write(out.join("ros.md"), &md).map_err(|e| err("ros.md", e))?;
    let alone_json = |a: &Alone| {
        serde_json::json!({
            "floor": a.floor.json(),
            "command_to_twist": a.twist.json(),
            "commands_sent": a.commands,
            "twist_frame_ids": a.frames,
            "tf_to_robot_state": a.tf_to_state.json(),
            "reach_ros_cpu_pct": a.ros_cpu_pct,
            "cpu_pairs_ros_floor_pct": a.cpu_pairs,
            "cpu_floor": a.cpu_floor.as_ref().map(|f| serde_json::json!({
                "what": "reach-ros-floor: a bare node, reach-ros's topics, types and QoS, \
                         TwistStamped at 1 kHz from its own timer, every /tf sample taken",
                "cpu_pct": f.cpu_pct,
                "seconds": f.seconds,
                "twists_received": f.twists_received,
                "tf_samples_taken": f.tf_taken,
            })),
        })
    };
    let json = serde_json::json!({
        "command": format!("reach-bench ros --seconds {seconds}"),
        "dds": alone_json(&m.dds),
        "rmw_zenoh": m.zenoh.as_ref().map(alone_json),
        "beside_reachd": m.beside.as_ref().map(|b| serde_json::json!({
            "dds": b.dds.json(), "zenoh": b.zenoh.json(), "at_arm": b.at_arm.json(), "reach_ros_cpu_pct": b.ros_cpu_pct,
            "quiet": counters(&b.quiet), "with_ros": counters(&b.with), "seconds": b.seconds,
            "converged": b.converged,
        })),
        "pairing": m.pairing.as_ref().map(|p| serde_json::json!({
            "scenario": "workcell", "state_rate_hz": 500, "sample_rate_hz": 1000,
            "sample_delay_ms": 3, "error_mm_p50_p99_max": p.mm, "error_deg_p50_p99_max": p.deg,
            "steps": p.steps, "samples_used": p.samples_used, "unpaired": p.unpaired,
            "converged_s": p.converged_s,
        })),
    });
    std::fs::write(
        out.join("ros.json"),
        serde_json::to_string_pretty(&json).unwrap_or_default(),
    )
    .map_err(|e| err("ros.json", e))?;
    print!("{md}");
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn counters(w: &(ServoStatus, ServoStatus)) -> serde_json::Value {
    let (a, b) = (&w.0.counters, &w.1.counters);
    serde_json::json!({
        "ticks": b.ticks - a.ticks,
        "deadline_misses": b.deadline_misses - a.deadline_misses,
        "overruns": b.overruns - a.overruns,
        "loop_heap_allocations": b.loop_heap_allocations - a.loop_heap_allocations,
    })
}

/// The stamp of a bridge command document (`stamp_ns` at its top or in its
/// header).
fn doc_stamp(d: &serde_json::Value) -> Option<u64> {
    d["stamp_ns"]
        .as_u64()
        .or_else(|| d["header"]["stamp_ns"].as_u64())
}

/// reachd's newest status after `wait` of draining.
fn latest_status(
    status: &reach_bench::cell::StatusSubscriber,
    wait: Duration,
) -> Result<ServoStatus, String> {
    let until = Instant::now() + wait;
    let mut last = None;
    loop {
        while let Ok(Some(s)) = status.receive() {
            last = Some(*s.payload());
        }
        if Instant::now() >= until {
            return last.ok_or_else(|| "no status from reachd".to_string());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The arm peer (`tests/py/ros_peer.py`) with reach-ros as its child, in
/// the namespace; one JSON command per line in, one event per line out.
struct Arm {
    child: Child,
    stdin: std::process::ChildStdin,
    events: std::sync::mpsc::Receiver<serde_json::Value>,
    ros_pid: u32,
}

impl Arm {
    fn start(net: &Netns, dir: &Path, ns: &str) -> Result<Self, String> {
        let config = reach_ros_config(dir, ns, Side::Dds)?;
        let script = PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../tests/py/ros_peer.py"
        ));
        let ready = reach_rt::notify::ReadySocket::bind(&dir.join("reach-ros-arm.sock"))
            .map_err(|e| err("notify socket", e))?;
        let mut c = net.command(Path::new("python3"));
        c.arg(script)
            .arg("--")
            .arg(sibling("reach-ros")?)
            .args(["--config", config.to_str().unwrap_or_default()])
            .env("NOTIFY_SOCKET", ready.path())
            .env("CYCLONEDDS_URI", CYCLONE_LO)
            .env("REACH_LOG", "info,rustdds=warn,ros2_client=warn")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(
                std::fs::File::create(dir.join("arm.log"))
                    .map_or_else(|_| Stdio::null(), Stdio::from),
            );
        let mut child = c.spawn().map_err(|e| err("the arm peer", e))?;
        let out = child.stdout.take().ok_or("peer stdout")?;
        let (tx, events) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line)
                    && tx.send(v).is_err()
                {
                    break;
                }
            }
        });
        ready
            .wait(&mut child, Duration::from_secs(60))
            .map_err(|e| format!("reach-ros under the arm peer: {e}"))?;
        let stdin = child.stdin.take().ok_or("peer stdin")?;
        let mut arm = Self {
            child,
            stdin,
            events,
            ros_pid: 0,
        };
        arm.ros_pid = arm.next("spawned")?["pid"].as_u64().unwrap_or(0) as u32;
        arm.send(&serde_json::json!({"op": "wait_matched"}))?;
        arm.next("matched")?;
        Ok(arm)
    }

    fn send(&mut self, cmd: &serde_json::Value) -> Result<(), String> {
        use std::io::Write as _;
        writeln!(self.stdin, "{cmd}").map_err(|e| err("the arm peer", e))?;
        self.stdin.flush().map_err(|e| err("the arm peer", e))
    }

    fn next(&mut self, kind: &str) -> Result<serde_json::Value, String> {
        let give_up = Instant::now() + Duration::from_secs(60);
        loop {
            let left = give_up.saturating_duration_since(Instant::now());
            let v = self
                .events
                .recv_timeout(left)
                .map_err(|_| format!("the arm peer sent no `{kind}` in 60 s"))?;
            if v["event"] == "error" {
                return Err(format!("the arm peer: {v}"));
            }
            if v["event"] == kind {
                return Ok(v);
            }
        }
    }
}

impl Drop for Arm {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn beside(net: &Netns, dir: &Path, seconds: f64) -> Result<Beside, String> {
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};
    let launch = Launch { dir };
    let node = node("bench-ros-beside").map_err(|e| e.to_string())?;
    // reachd alone: the workcell with reach-sim's own robot.
    let quiet = {
        let ns = format!("brosq{}", std::process::id());
        let config_path = crate::latency::workcell_config_file(dir, &ns)?;
        let status = status_subscriber(&node, &ns)?;
        let daemon = launch.start(
            "reachd",
            "reachd-alone",
            &["--config", config_path.to_str().unwrap_or_default()],
        )?;
        let daemon = Guard(daemon);
        let duration = format!("{}", seconds + 30.0);
        let sim = launch.start(
            "reach-sim",
            "reach-sim-alone",
            &realtime_workcell(&ns, &duration),
        )?;
        let sim = Guard(sim);
        let a = latest_status(&status, Duration::from_secs(1))?;
        let b = latest_status(&status, Duration::from_secs_f64(seconds))?;
        drop(sim);
        drop(daemon);
        (a, b)
    };
    // The ROS cell: reachd interpolating, reach-sim --robot external, the
    // arm on Cyclone with reach-ros, reach-bridge forwarding the commands.
    let ns = format!("brosc{}", std::process::id());
    let scenario =
        reach_sim::scenario::Scenario::load("workcell", None).map_err(|e| e.to_string())?;
    let mut config = reach_launcher::daemon_config::daemon_config(
        &scenario,
        reach_core::control::ControllerKind::Quaternion,
        reach_core::servo::IntrinsicsMode::Known,
        &ns,
    )
    .map_err(|e| e.to_string())?;
    config.pairing.mode = reach_rt::pairing::PairingMode::Interpolate;
    let config_path = dir.join("reachd-ros.toml");
    std::fs::write(&config_path, reach_rt::config::to_toml(&config))
        .map_err(|e| err("config", e))?;
    let status = status_subscriber(&node, &ns)?;
    let daemon = launch.start(
        "reachd",
        "reachd-ros",
        &[
            "--config",
            config_path.to_str().unwrap_or_default(),
            "--namespace",
            &ns,
        ],
    )?;
    let daemon = Guard(daemon);
    let sim = launch.start(
        "reach-sim",
        "reach-sim-external",
        &[
            "--robot",
            "external",
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
        ],
    )?;
    let sim = Guard(sim);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| err("free port", e))?
        .port();
    let cfg = dir.join("bridge.toml");
    std::fs::write(
        &cfg,
        format!(
            "cell = \"bench\"\nnamespace = \"{ns}\"\n[zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n\
             [telemetry]\nstatus = 50.0\ncommand = \"full\"\nrobot_state = 50.0\ntruth = 50.0\n"
        ),
    )
    .map_err(|e| err("bridge config", e))?;
    let bridge = launch.start(
        "reach-bridge",
        "reach-bridge",
        &["--config", cfg.to_str().unwrap_or_default()],
    )?;
    let bridge = Guard(bridge);
    let session = ZenohSettings {
        mode: "client".into(),
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..ZenohSettings::default()
    }
    .open()
    .map_err(|e| e.to_string())?;
    let arrivals: Arc<std::sync::Mutex<Vec<(u64, u64)>>> = Arc::default();
    let collecting = Arc::new(AtomicBool::new(false));
    let sub = {
        let (arrivals, collecting) = (Arc::clone(&arrivals), Arc::clone(&collecting));
        session
            .declare_subscriber(telemetry_key("bench", "command"))
            .callback(move |sample| {
                let now = monotonic_ns();
                if !collecting.load(Ordering::Acquire) {
                    return;
                }
                let stamp =
                    serde_json::from_slice::<serde_json::Value>(&sample.payload().to_bytes())
                        .ok()
                        .and_then(|d| doc_stamp(&d))
                        .unwrap_or(0);
                if let Ok(mut a) = arrivals.lock() {
                    a.push((now, stamp));
                }
            })
            .wait()
            .map_err(|e| err("zenoh subscriber", e))?
    };
    let mut arm = Arm::start(net, dir, &ns)?;
    // A second Cyclone reader on the twists, blocking on each (the arm
    // polls at its own rate): the DDS figure beside Zenoh's.
    let dds_out = dir.join("beside.json");
    let secs = format!("{seconds}");
    let mut reader = Py::start(
        net,
        dir,
        "beside-sub",
        &[
            "sub",
            "--seconds",
            &secs,
            "--out",
            dds_out.to_str().unwrap_or_default(),
        ],
    )?;
    reader.matched()?;
    // tool0 where the scenario's camera starts, through a mount of 4 cm
    // along x and 15 cm along z, turned 0.4 rad about y (as tests/ros_dds).
    let mount_q = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.4, 0.0));
    let mount_t = Vector3::new(0.04, 0.0, 0.15);
    let world = reach_sim::Simulator::new(scenario.clone()).map_err(|e| e.to_string())?;
    let (q_cam, p_cam) = world.world().start;
    let q_ee = q_cam * mount_q.inverse();
    let p_ee = p_cam - q_ee * mount_t;
    let xyzw = |q: &UnitQuaternion<f64>| {
        let q: &Quaternion<f64> = q.as_ref();
        [q.i, q.j, q.k, q.w]
    };
    collecting.store(true, Ordering::Release);
    arm.send(&serde_json::json!({
        "op": "robot", "rate_hz": 500.0, "timeout_s": 0.1,
        "base": "base_link", "ee": "tool0", "camera": "camera_optical_frame",
        "t": [p_ee.x, p_ee.y, p_ee.z], "q": xyzw(&q_ee),
        "mount_t": [mount_t.x, mount_t.y, mount_t.z], "mount_q": xyzw(&mount_q),
    }))?;
    arm.next("robot_started")?;
    let w0 = latest_status(&status, Duration::from_millis(1))?;
    let cpu0 = cpu_seconds(arm.ros_pid).ok_or("reach-ros CPU")?;
    let t0 = Instant::now();
    let w1 = latest_status(&status, Duration::from_secs_f64(seconds))?;
    let wall = t0.elapsed().as_secs_f64();
    let cpu1 = cpu_seconds(arm.ros_pid).ok_or("reach-ros CPU")?;
    collecting.store(false, Ordering::Release);
    arm.send(&serde_json::json!({"op": "robot_stop"}))?;
    let stopped = arm.next("robot_stopped")?;
    drop(sub);
    let _ = session.close().wait();
    let mut at_arm = Series::new(
        "reachd's command → TwistStamped taken by the arm (it polls at 500 Hz) via reach-ros",
    );
    for v in stopped["latencies_ns"]
        .as_array()
        .ok_or("no latencies from the arm")?
    {
        at_arm.push(v.as_i64().unwrap_or(0));
    }
    reader.wait(Duration::from_secs(60))?;
    let (dds, _) = latencies(
        &dds_out,
        "reachd's command → TwistStamped at a Cyclone reader via reach-ros",
    )?;
    let mut zenoh = Series::new("reachd's command → Zenoh subscriber via reach-bridge");
    for (now, stamp) in arrivals.lock().map_err(|_| "arrivals")?.iter() {
        if *stamp == 0 {
            return Err("a command document without a stamp".into());
        }
        zenoh.push(*now as i64 - *stamp as i64);
    }
    drop(arm);
    drop(bridge);
    drop(sim);
    drop(daemon);
    Ok(Beside {
        quiet,
        with: (w0, w1),
        dds,
        at_arm,
        zenoh,
        ros_cpu_pct: 100.0 * (cpu1 - cpu0) / wall,
        seconds: wall,
        converged: ipc_types::ServoState::from_u32(w1.state) == ipc_types::ServoState::Converged,
    })
}

fn markdown(m: &Measured, seconds: f64) -> String {
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# reach-ros against Cyclone DDS and rmw_zenoh (issue 25): `reach-bench ros --seconds {seconds}`\n\n\
         One run on this 2-core machine; every figure below is from it. The DDS side is Eclipse \
         Cyclone DDS (PyPI `cyclonedds`, `bench/py/ros_bench_peer.py`); the rmw_zenoh side is \
         Eclipse Zenoh's Python binding with a Zenoh router (`bench/py/ros_zenoh_bench_peer.py`, \
         reach-ros on `node.middleware = \"zenoh\"`); each role its own process, \
         all inside one private network namespace with only loopback; the readers stamp each \
         TwistStamped's arrival on CLOCK_REALTIME against the header stamp (the floor's writer \
         stamps at write; reach-ros stamps with its command's own time in ROS time), so the \
         Python reader's own wake-up is in every figure alike.\n\n{TABLE_HEADER}"
    );
    for a in std::iter::once(&m.dds).chain(&m.zenoh) {
        let _ = writeln!(md, "{}", a.floor.row());
        let _ = writeln!(md, "{}", a.twist.row());
        let _ = writeln!(md, "{}", a.tf_to_state.row());
    }
    if let Some(b) = &m.beside {
        let _ = writeln!(md, "{}", b.dds.row());
        let _ = writeln!(md, "{}", b.zenoh.row());
        let _ = writeln!(md, "{}", b.at_arm.row());
    }
    let _ = writeln!(md);
    for a in std::iter::once(&m.dds).chain(&m.zenoh) {
        let _ = writeln!(
            md,
            "- reach-ros alone on {}, {} commands at 1 kHz and TF at 500 Hz for {:.1} s: **{:.1} % \
             of one core** (target ≤ 10 %); twists received by frame: {}; floor: {} messages.",
            a.side.name(),
            a.commands,
            a.ros_seconds,
            a.ros_cpu_pct,
            a.frames,
            a.floor_sent
        );
        if let Some(f) = &a.cpu_floor {
            let _ = writeln!(
                md,
                "  - the middleware's own cost of that traffic, the same peers right after: \
                 `reach-ros-floor` (a bare node with reach-ros's topics, types and QoS, a \
                 TwistStamped every millisecond from its own timer, every `/tf` sample taken, \
                 nothing else) **{:.1} % of one core** over {:.1} s ({} twists received, {} TF \
                 samples taken); reach-ros's own work is the {:.1} points above it.",
                f.cpu_pct,
                f.seconds,
                f.twists_received,
                f.tf_taken,
                a.ros_cpu_pct - f.cpu_pct
            );
        }
        if a.cpu_pairs.len() > 1 {
            let list = |v: Vec<String>| v.join(", ");
            let mut over: Vec<f64> = a.cpu_pairs.iter().map(|(r, f)| r - f).collect();
            let mut ros: Vec<f64> = a.cpu_pairs.iter().map(|(r, _)| *r).collect();
            let _ = writeln!(
                md,
                "  - {} pairs back to back (the first above, then {CPU_PAIR_S:.0} s each), reach-ros / \
                 floor in % of one core: {}; reach-ros above its floor by {} points (median {:.1}); \
                 reach-ros's median {:.1} %.",
                a.cpu_pairs.len(),
                list(
                    a.cpu_pairs
                        .iter()
                        .map(|(r, f)| format!("{r:.1} / {f:.1}"))
                        .collect()
                ),
                list(over.iter().map(|d| format!("{d:.1}")).collect()),
                median(&mut over),
                median(&mut ros)
            );
        }
    }
    if let Some(b) = &m.beside {
        let row = |w: &(ServoStatus, ServoStatus)| {
            let (a, z) = (&w.0.counters, &w.1.counters);
            format!(
                "{} ticks, {} deadline misses, {} overruns, {} loop heap allocations",
                z.ticks - a.ticks,
                z.deadline_misses - a.deadline_misses,
                z.overruns - a.overruns,
                z.loop_heap_allocations - a.loop_heap_allocations
            )
        };
        let _ = writeln!(
            md,
            "- beside reachd (the workcell in real time, reachd's 1 kHz timer), {:.1} s windows. \
             Baseline, reachd with reach-sim's own robot: {}. The ROS cell, reachd (interpolating) \
             with `reach-sim --robot external`, reach-ros and the arm on Cyclone DDS \
             (`tests/py/ros_peer.py`, TF at 500 Hz, tool0 integrated from each TwistStamped) and \
             reach-bridge forwarding every command over Zenoh: {}; reach-ros {:.1} % of one \
             core; reachd converged at the window's end: {}.\n",
            b.seconds,
            row(&b.quiet),
            row(&b.with),
            b.ros_cpu_pct,
            b.converged
        );
    }
    if let Some(p) = &m.pairing {
        let _ = writeln!(
            md,
            "- The pose reachd pairs with each sample (reachd's tick in lockstep on the workcell, \
             robot states at 500 Hz out of step with 1 kHz samples that arrive 3 ms after their \
             stamp; each step's interpolated pose against the emulator's exact pose at the \
             sample's stamp): p50 {:.5} mm / {:.6}°, **p99 {:.5} mm / {:.6}°** (target 0.05 mm / \
             0.01°), max {:.4} mm / {:.5}° (where the emulated robot takes a new velocity at \
             once); {} steps, {} samples used, {} unpaired; converged by truth at {}.\n",
            p.mm[0],
            p.deg[0],
            p.mm[1],
            p.deg[1],
            p.mm[2],
            p.deg[2],
            p.steps,
            p.samples_used,
            p.unpaired,
            p.converged_s
                .map_or_else(|| "— (not converged)".to_string(), |t| format!("{t:.2} s"))
        );
    }
    md
}
