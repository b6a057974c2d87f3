//! The cell through a real GenICam stack (issue 24): `reach-sim --camera
//! gige` serves its rendered frames as a GigE Vision device (Aravis's fake
//! GigE camera), `reach-cam --source gige:127.0.0.1` discovers it over
//! GVCP, configures it through its GenICam features and streams it over
//! GVSP, and the unchanged reachd servoes on the profiles, in real time.
//! Both GigE ends run inside one private network namespace that has only
//! loopback (`unshare -n`, entered with `nsenter`), since GigE Vision
//! discovery broadcasts; iceoryx2 (shared memory) crosses that boundary, so
//! reachd and the probes stay outside. Judged by the emulator's truth and
//! reach-cam's own counters; every process starts on READY=1, and no
//! wall-clock rate or deadline is asserted.
//!
//! Needs reach-cam and reach-sim built with `--features gige` (which
//! `reach_tests::binary` does when pkg-config finds Debian's libaravis-0.8,
//! installed by `.ci/setup`) and `unshare -n`; without either the tests say
//! so loudly and skip.

use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::frame::{CAM_STATUS_SERVICE, CamStatus};
use ipc_types::{StripeSample, service as leaf};
use reach_ipc::ipc::{monotonic_ns, node, service};
use reach_tests::{
    Child, Probe, converged_by_truth, scenario, start_workcell_daemon, unique_namespace,
};
use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A hang guard, never a schedule.
const GUARD: Duration = Duration::from_secs(120);

fn can_run() -> bool {
    let ok = |program: &str, args: &[&str]| {
        Command::new(program)
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    let unshare = ok("unshare", &["-n", "true"]) && ok("nsenter", &["--version"]);
    let gige = reach_tests::gige_built();
    if !(unshare && gige) {
        eprintln!(
            "\n\n*** SKIPPED: the GigE Vision tests need `unshare -n`/`nsenter` (root or CAP_SYS_ADMIN: {unshare}) \
             and reach-cam/reach-sim built with the `gige` feature (Debian's libaravis-dev, in .ci/setup: {gige}) ***\n\n"
        );
    }
    unshare && gige
}

/// A private network namespace with only loopback, held open by a sleeping
/// process; programs join it through `nsenter`.
struct Netns {
    holder: std::process::Child,
    net: String,
}

impl Netns {
    fn new() -> Self {
        let mut holder = Command::new("unshare")
            .args([
                "-n",
                "--",
                "sh",
                "-c",
                "ip link set lo up && echo up && exec sleep 100000",
            ])
            .stdout(Stdio::piped())
            .spawn()
            .expect("unshare");
        let mut line = String::new();
        std::io::BufReader::new(holder.stdout.take().expect("stdout"))
            .read_line(&mut line)
            .expect("the namespace's loopback");
        assert_eq!(line.trim(), "up", "loopback did not come up");
        let net = format!("--net=/proc/{}/ns/net", holder.id());
        Self { holder, net }
    }

    fn wrapper(&self) -> [&str; 3] {
        ["nsenter", &self.net, "--"]
    }

    /// Starts `name` inside the namespace, on its READY=1.
    fn start_ready(&self, name: &str, args: &[&str]) -> Child {
        Child::start_ready_wrapped(&self.wrapper(), name, args, &[])
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = self.holder.kill();
        let _ = self.holder.wait();
    }
}

fn cam_config(tag: &str, extra: &str) -> std::path::PathBuf {
    let shipped =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cam.toml"))
            .expect("config/cam.toml");
    let text = shipped.replace("source = \"shm\"", "source = \"gige:127.0.0.1\"") + extra;
    let path = reach_tests::temp_path(&format!("cam-gige-{tag}"), "toml");
    std::fs::write(&path, text).expect("write config");
    path
}

fn sim_args<'a>(ns: &'a str, duration: &'a str) -> Vec<&'a str> {
    vec![
        "--scenario",
        "workcell",
        "--namespace",
        ns,
        "--camera",
        "gige",
        "--gige-address",
        "127.0.0.1",
        "--duration",
        duration,
    ]
}

struct CamProbe {
    status: iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, CamStatus, ()>,
    stripe:
        iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, StripeSample, ()>,
    _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
}

impl CamProbe {
    fn new(ns: &str) -> Self {
        let n = node("test-gige-probe").unwrap();
        Self {
            status: service::<CamStatus>(&n, ns, CAM_STATUS_SERVICE)
                .unwrap()
                .subscriber_builder()
                .buffer_size(128)
                .create()
                .unwrap(),
            stripe: service::<StripeSample>(&n, ns, leaf::STRIPE)
                .unwrap()
                .subscriber_builder()
                .buffer_size(128)
                .create()
                .unwrap(),
            _node: n,
        }
    }

    /// Drains both; the newest status, and (stamp, receive time) per sample.
    fn drain(&self, last: &mut Option<CamStatus>, samples: &mut Vec<(u64, u64, u64)>) {
        let _ = self.status.update_connections();
        let _ = self.stripe.update_connections();
        while let Ok(Some(s)) = self.status.receive() {
            *last = Some(*s.payload());
        }
        while let Ok(Some(s)) = self.stripe.receive() {
            let h = s.payload().header;
            samples.push((h.seq, h.stamp_ns, monotonic_ns()));
        }
    }

    /// Drains until `until` holds for the newest status (hang guard only).
    fn wait_for(&self, what: &str, mut until: impl FnMut(&CamStatus) -> bool) -> CamStatus {
        let give_up = Instant::now() + GUARD;
        let mut last = None;
        let mut samples = Vec::new();
        loop {
            self.drain(&mut last, &mut samples);
            if let Some(s) = last.filter(|s| until(s)) {
                return s;
            }
            assert!(
                Instant::now() < give_up,
                "hang guard: {what}; last status {last:?}"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

#[test]
fn the_workcell_converges_on_gige_vision_frames_in_real_time() {
    if !can_run() {
        return;
    }
    let ns = unique_namespace("gige");
    let net = Netns::new();
    let probe = Probe::new(&ns);
    let cam_probe = CamProbe::new(&ns);
    let mut daemon = start_workcell_daemon(&ns);
    let mut sim = net.start_ready("reach-sim", &sim_args(&ns, "12"));
    let config = cam_config("loop", "");
    let mut cam = net.start_ready(
        "reach-cam",
        &["--namespace", &ns, "--config", config.to_str().unwrap()],
    );
    let mut last = None;
    let mut samples = Vec::new();
    let (truth, _, _) = probe.collect(GUARD, |_, _, _| {
        cam_probe.drain(&mut last, &mut samples);
        matches!(sim.0.try_wait(), Ok(Some(_)))
    });
    assert!(sim.0.wait().unwrap().success(), "{}", sim.stderr());
    cam_probe.drain(&mut last, &mut samples);
    let status = last.expect("reach-cam's status");
    let c = status.counters;
    let converged = converged_by_truth(&scenario("workcell"), &truth);
    println!(
        "gige: {} frames, {} samples, {} incomplete, {} dropped; converged by truth at {converged:?} s; \
         loop heap allocations {}, pool {}",
        c.frames,
        c.samples_published,
        c.incomplete_frames,
        c.dropped_frames,
        c.loop_heap_allocations,
        c.loop_pool_allocations
    );
    assert!(
        converged.is_some(),
        "the reach through GigE Vision frames did not converge by truth: {}",
        cam.stderr()
    );
    // Most frames are usable (a loaded machine may lose a few on loopback;
    // each such frame is counted, none is used).
    assert!(c.samples_published * 10 >= c.frames * 9, "{c:?}");
    assert_eq!(
        c.frames,
        c.samples_published
            + c.incomplete_frames
            + c.rejected_size
            + c.rejected_format
            + c.rejected_layout
            + c.rejected_saturated
            + c.rejected_empty
            + c.rejected_repeated,
        "every frame published or counted under its cause: {c:?}"
    );
    assert_eq!(c.feature_refused, 0, "{}", cam.stderr());
    // The extraction loop never reached the heap, while the allocator saw
    // its iceoryx2 loans (so the counter watches that thread).
    assert_eq!(c.loop_heap_allocations, 0, "{c:?}");
    assert!(c.loop_pool_allocations > 0, "{c:?}");
    // Frame ids advance; each sample is stamped at mid-exposure, before it
    // reached this probe, and later than the sample before.
    for w in samples.windows(2) {
        assert!(w[1].0 > w[0].0, "frame ids advance: {w:?}");
        assert!(w[1].1 > w[0].1, "stamps advance: {w:?}");
    }
    for &(_, stamp, received) in &samples {
        assert!(
            stamp < received,
            "stamped after it arrived: {stamp} ≥ {received}"
        );
    }
    cam.signal(libc::SIGTERM);
    let exit = cam.wait_timeout(Duration::from_secs(10));
    assert!(
        exit.is_some_and(|e| e.success()),
        "{exit:?}: {}",
        cam.stderr()
    );
    assert!(daemon.terminate_cleanly());
}

#[test]
fn a_camera_that_goes_away_is_counted_and_reach_cam_takes_it_back() {
    if !can_run() {
        return;
    }
    let ns = unique_namespace("gigelost");
    let net = Netns::new();
    let cam_probe = CamProbe::new(&ns);
    let mut sim = net.start_ready("reach-sim", &sim_args(&ns, "600"));
    // An exposure the device cannot give (at least 10 µs): refused, counted,
    // and the camera streams with its own all the same.
    let config = cam_config("lost", "");
    // By its device name this time: found by GVCP discovery (on the
    // namespace's loopback), and found again the same way when it returns.
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("gige:127.0.0.1", "gige-name:Aravis-reach-sim")
        .replace("exposure_us = 1000.0", "exposure_us = 5.0")
        .replace("frame_timeout_ms = 1000", "frame_timeout_ms = 300")
        .replace("reconnect_interval_ms = 500", "reconnect_interval_ms = 100");
    std::fs::write(&config, text).unwrap();
    let mut cam = net.start_ready(
        "reach-cam",
        &["--namespace", &ns, "--config", config.to_str().unwrap()],
    );
    let before = cam_probe.wait_for("frames before the camera goes", |s| {
        s.counters.samples_published >= 20
    });
    assert!(before.counters.feature_refused >= 1, "{before:?}");
    assert_eq!(before.counters.camera_lost, 0);
    // The camera goes away without a word.
    sim.signal(libc::SIGKILL);
    let _ = sim.0.wait();
    let gone = cam_probe.wait_for("the loss counted", |s| s.counters.camera_lost >= 1);
    let published_when_gone = gone.counters.samples_published;
    let mut sim = net.start_ready("reach-sim", &sim_args(&ns, "600"));
    let back = cam_probe.wait_for("frames from the camera that returned", |s| {
        s.counters.reconnects >= 1 && s.counters.samples_published >= published_when_gone + 20
    });
    println!(
        "camera lost {} time(s), reconnected {} time(s); {} samples before the loss, {} after; {} feature(s) refused",
        back.counters.camera_lost,
        back.counters.reconnects,
        published_when_gone,
        back.counters.samples_published - published_when_gone,
        back.counters.feature_refused
    );
    assert_eq!(
        back.counters.loop_heap_allocations, 0,
        "{:?}",
        back.counters
    );
    // The returned camera restarts its own frame ids; reach-cam numbers on,
    // so none of its frames is refused as a repeat.
    assert_eq!(back.counters.rejected_repeated, 0, "{:?}", back.counters);
    assert!(
        cam.stderr().contains("ExposureTime"),
        "the refused feature is named: {}",
        cam.stderr()
    );
    assert!(cam.terminate_cleanly(), "{}", cam.stderr());
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(Duration::from_secs(10));
}

#[test]
fn a_camera_no_one_answers_for_is_a_clear_error() {
    if !can_run() {
        return;
    }
    let net = Netns::new();
    let ns = unique_namespace("gigenone");
    let mut cam = Child::start_wrapped(
        &net.wrapper(),
        "reach-cam",
        &["--namespace", &ns, "--source", "gige-name:Nobody-000"],
        &[],
    );
    let exit = cam.wait_timeout(GUARD).expect("reach-cam exits");
    assert_eq!(exit.code(), Some(3), "{}", cam.stderr());
    assert!(cam.stderr().contains("Nobody-000"), "{}", cam.stderr());
}
