//! Frames a person can see (issue 24): reach-rec records `{ns}/frame` as
//! `/camera/image` (foxglove.RawImage), reach-cam's peaks of each recorded
//! frame as `/camera/peaks` (foxglove.ImageAnnotations) and the scenario's
//! nominal intrinsics as `/camera/calibration`, every frame with
//! `--image-rate full`, 10 per second of sim time by default.
//!
//! Real processes (reachd, `reach-sim --camera shm`, `reach-cam --source
//! shm`, two recorders), each started on READY=1; the files are read back
//! with the mcap crate's readers. The pixels are judged against frames this
//! test renders itself with the emulator's renderer at the recorded truth
//! poses (same seed, every frame in order), the peaks against the recorded
//! stripe samples and the pixels under them; a peaks-mode run has no camera
//! channels; frames with inconsistent headers are counted, not recorded.

use foxglove::Decode;
use foxglove::messages::{CameraCalibration, ImageAnnotations, RawImage};
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::frame::{FRAME_READY_SERVICE, FrameInfo, PIXEL_MONO8};
use ipc_types::{Header, SimTruth};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use reach_core::control::ControllerKind;
use reach_ipc::ipc::{event_service, frame_service, loan_zeroed_frame, monotonic_ns, node};
use reach_sim::camera::FrameRenderer;
use reach_sim::scenario::Scenario;
use reach_tests::{Child, daemon_config_file, scenario, start_workcell_sim, unique_namespace};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A run's directory: the scenario and daemon config the recorders store.
struct Files {
    dir: PathBuf,
    scenario: PathBuf,
    daemon_config: PathBuf,
}

fn files(ns: &str) -> Files {
    let dir = std::env::temp_dir().join(format!("reach-camrec-{ns}"));
    std::fs::create_dir_all(&dir).unwrap();
    let scenario_path = dir.join("scenario.toml");
    std::fs::write(&scenario_path, Scenario::bundled("workcell").unwrap()).unwrap();
    let daemon_config = daemon_config_file(
        &scenario("workcell"),
        ControllerKind::Quaternion,
        1000.0,
        ns,
    );
    Files {
        dir,
        scenario: scenario_path,
        daemon_config,
    }
}

/// reach-rec on `ns` into `out`, with `extra` flags, on its READY=1.
fn recorder(ns: &str, f: &Files, out: &Path, extra: &[&str]) -> Child {
    let mut args = vec![
        "--out",
        out.to_str().unwrap(),
        "--namespace",
        ns,
        "--scenario",
        f.scenario.to_str().unwrap(),
        "--daemon-config",
        f.daemon_config.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    Child::start_ready("reach-rec", &args, &[])
}

fn stop_recorder(rec: &mut Child) {
    rec.signal(libc::SIGTERM);
    let status = rec
        .wait_timeout(Duration::from_secs(30))
        .expect("reach-rec exits on SIGTERM");
    assert!(status.success(), "reach-rec: {}", rec.stderr());
}

/// One message as read back.
struct Msg {
    sequence: u32,
    log_time: u64,
    data: Vec<u8>,
}

/// Every message by topic (streaming reader), and the schema name of each topic.
fn read(bytes: &[u8]) -> (HashMap<String, Vec<Msg>>, BTreeMap<String, String>) {
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let mut out: HashMap<String, Vec<Msg>> = HashMap::new();
    let mut schemas = BTreeMap::new();
    for m in mcap::read::MessageStream::new_with_options(bytes, options).unwrap() {
        let Ok(m) = m else { break };
        if let Some(s) = &m.channel.schema {
            schemas.insert(m.channel.topic.clone(), s.name.clone());
        }
        out.entry(m.channel.topic.clone()).or_default().push(Msg {
            sequence: m.sequence,
            log_time: m.log_time,
            data: m.data.into_owned(),
        });
    }
    (out, schemas)
}

fn totals(bytes: &[u8]) -> BTreeMap<String, String> {
    let summary = mcap::Summary::read(bytes).unwrap().expect("summary");
    let index = summary
        .metadata_indexes
        .iter()
        .find(|i| i.name == "reach.totals")
        .expect("totals metadata");
    mcap::read::metadata(bytes, index).unwrap().metadata
}

fn count(t: &BTreeMap<String, String>, key: &str) -> u64 {
    t.get(key)
        .unwrap_or_else(|| panic!("{key} missing from the totals: {t:?}"))
        .parse()
        .unwrap()
}

/// Recorded images by frame id.
fn images(messages: &HashMap<String, Vec<Msg>>) -> BTreeMap<u64, (u64, RawImage)> {
    messages
        .get("/camera/image")
        .map(|v| {
            v.iter()
                .map(|m| {
                    let image = RawImage::decode(&m.data[..]).unwrap();
                    (u64::from(m.sequence), (m.log_time, image))
                })
                .collect()
        })
        .unwrap_or_default()
}

/// The recorded stripe samples by seq (reach-cam's, seq = frame id).
fn stripes(messages: &HashMap<String, Vec<Msg>>) -> HashMap<u64, ipc_types::StripeSample> {
    let metas: HashMap<u32, &Msg> = messages["/sensor/stripe_meta"]
        .iter()
        .map(|m| (m.sequence, m))
        .collect();
    messages["/sensor/stripe"]
        .iter()
        .map(|cloud| {
            let meta = metas[&cloud.sequence];
            let s = reach_rec::encode::decode_stripe(&meta.data, &cloud.data).unwrap();
            (s.header.seq, s)
        })
        .collect()
}

#[test]
fn frames_are_recorded_in_full_and_at_ten_hertz_with_their_peaks_and_calibration() {
    let ns = unique_namespace("camrec");
    let f = files(&ns);
    let full_path = f.dir.join("full.mcap");
    let default_path = f.dir.join("default.mcap");
    let mut full = recorder(&ns, &f, &full_path, &["--image-rate", "full"]);
    let mut default = recorder(&ns, &f, &default_path, &[]);
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cam.toml");
    // 3 s of sim time from a 100 Hz camera: 300 frames, 10 ms of sim time apart.
    run_camera_cell(&ns, &f, config, "3", "100");
    stop_recorder(&mut full);
    stop_recorder(&mut default);

    let full_bytes = std::fs::read(&full_path).unwrap();
    let default_bytes = std::fs::read(&default_path).unwrap();
    let (full_msgs, schemas) = read(&full_bytes);
    let (default_msgs, _) = read(&default_bytes);
    for (topic, schema) in [
        ("/camera/image", "foxglove.RawImage"),
        ("/camera/peaks", "foxglove.ImageAnnotations"),
        ("/camera/calibration", "foxglove.CameraCalibration"),
    ] {
        assert_eq!(
            schemas.get(topic).map(String::as_str),
            Some(schema),
            "{schemas:?}"
        );
    }

    // Every frame that reached the full recorder is in it: the frames are
    // reach-sim's truth seqs (one truth per frame), the recorder's own
    // counts say which of them it saw, and nothing seen is missing unless
    // it was counted as dropped.
    let truth: Vec<SimTruth> = full_msgs["/sim/truth"].iter().map(truth_of).collect();
    let t = totals(&full_bytes);
    // reach-sim numbers its realtime frames by simulation step (10 per
    // frame at 100 Hz): a truth for every frame is one every 10 seqs.
    let truth_ids: Vec<u64> = truth.iter().map(|x| x.header.seq).collect();
    assert!(
        truth_ids
            .windows(2)
            .all(|w| w[1] - w[0] == truth_ids[1] - truth_ids[0]),
        "a truth is missing: {truth_ids:?}"
    );
    let published = truth.len() as u64;
    let full_images = images(&full_msgs);
    let (seen, gaps, dropped) = (
        count(&t, "frame.seen"),
        count(&t, "frame.gaps"),
        count(&t, "frame.dropped_busy"),
    );
    println!(
        "full: {published} frames published, {seen} seen, {gaps} lost in the queue, {dropped} dropped busy, {} recorded",
        full_images.len()
    );
    assert!(published >= 250, "reach-sim published {published} frames");
    assert_eq!(seen + gaps, published, "{t:?}");
    assert_eq!(full_images.len() as u64, seen - dropped, "{t:?}");
    assert_eq!(count(&t, "frame.recorded"), full_images.len() as u64);
    for key in [
        "frame.skipped",
        "frame.rejected_layout",
        "frame.rejected_format",
        "frame.rejected_size",
    ] {
        assert_eq!(count(&t, key), 0, "{key}: {t:?}");
    }
    assert!(full_images.keys().all(|id| truth_ids.contains(id)));

    // The default recorder: 10 images per second of the frames' own time.
    let default_images = images(&default_msgs);
    let stamps: Vec<u64> = default_images.values().map(|(log, _)| *log).collect();
    let span_s = (stamps[stamps.len() - 1] - stamps[0]) as f64 * 1e-9;
    let rate_hz = (stamps.len() - 1) as f64 / span_s;
    let td = totals(&default_bytes);
    println!(
        "default: {} images over {span_s:.2} s of sim time: {rate_hz:.3} Hz; {} frames skipped, {} lost",
        stamps.len(),
        count(&td, "frame.skipped"),
        count(&td, "frame.gaps")
    );
    assert!(stamps.len() >= 25, "{} images", stamps.len());
    assert!((rate_hz - 10.0).abs() < 0.5, "{rate_hz} Hz");
    // Each interval is the 100 ms grid, or one camera period more where
    // the frame on the grid was lost before the recorder saw it.
    for w in stamps.windows(2) {
        let dt = w[1] - w[0];
        assert!(
            (100_000_000..=110_000_000).contains(&dt) || count(&td, "frame.gaps") > 0,
            "interval {dt} ns"
        );
    }

    // The pixels are exactly what reach-sim rendered: render every frame
    // again, in order, at its truth pose, with the emulator's seed.
    let s = scenario("workcell");
    let world = s.world().unwrap();
    let mut renderer = FrameRenderer::new(&s, s.seed).unwrap();
    let mut pixels = vec![0u8; renderer.data_bytes()];
    let (mut compared, mut differing) = (0, Vec::new());
    for x in &truth {
        let q = x.camera_in_world.orientation_wxyz;
        let orientation = UnitQuaternion::new_unchecked(Quaternion::new(q[0], q[1], q[2], q[3]));
        let position = Vector3::from(x.camera_in_world.position_m);
        renderer.render(&world, &orientation, &position, &mut pixels);
        for recorded in [&full_images, &default_images] {
            if let Some((log, image)) = recorded.get(&x.header.seq) {
                compared += 1;
                assert_eq!(
                    *log, x.header.sim_time_ns,
                    "stamped at the frame's sim time"
                );
                assert_eq!((image.width, image.height, image.step), (640, 480, 640));
                assert_eq!(image.encoding, "mono8");
                assert_eq!(image.frame_id, "camera");
                if image.data[..] != pixels[..] {
                    differing.push(x.header.seq);
                }
            }
        }
    }
    println!("{compared} recorded images compared with an independent render");
    assert_eq!(compared, full_images.len() + default_images.len());
    assert!(differing.is_empty(), "images differing: {differing:?}");

    // The peaks: each annotated image carries its own frame's sample's
    // points, and they lie on the line in the recorded pixels.
    for (msgs, recorded) in [(&full_msgs, &full_images), (&default_msgs, &default_images)] {
        check_peaks(msgs, recorded);
    }

    // The full recording suffices to extract again what reach-cam found:
    // reach-cam's extractor (with its tracking state) over every recorded
    // frame in order gives the recorded samples' points, bit for bit.
    if gaps == 0 && dropped == 0 {
        let matched = extract_again(&full_images, &stripes(&full_msgs), config);
        println!("{matched} frames extracted again from the recording: the same points");
        assert!(matched * 10 >= full_images.len() * 9, "{matched}");
    } else {
        println!("frames were lost: no extraction from the recording");
    }

    // The calibration: the scenario's nominal intrinsics.
    let k = s.camera.nominal_intrinsics;
    let calibrations = &full_msgs["/camera/calibration"];
    assert_eq!(calibrations.len(), full_images.len());
    let c = CameraCalibration::decode(&calibrations[0].data[..]).unwrap();
    assert_eq!((c.width, c.height), (640, 480));
    assert_eq!(c.k, vec![k[0], 0.0, k[2], 0.0, k[1], k[3], 0.0, 0.0, 1.0]);
    assert_eq!(c.r, vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    assert_eq!(
        c.p,
        vec![
            k[0], 0.0, k[2], 0.0, 0.0, k[1], k[3], 0.0, 0.0, 0.0, 1.0, 0.0
        ]
    );
    assert_eq!(c.frame_id, "camera");
    let _ = std::fs::remove_dir_all(&f.dir);
}

/// The pose and stamps of a recorded `/sim/truth` (its log time is its sim time).
fn truth_of(m: &Msg) -> SimTruth {
    let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
    let mut t = SimTruth::default();
    t.header.seq = v["seq"].as_u64().expect("truth seq");
    t.header.sim_time_ns = m.log_time;
    let arr = |key: &str| -> Vec<f64> {
        v[key]
            .as_array()
            .unwrap_or_else(|| panic!("truth {key}: {v}"))
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let (p, q) = (arr("position"), arr("orientation"));
    t.camera_in_world.position_m = [p[0], p[1], p[2]];
    t.camera_in_world.orientation_wxyz = [q[0], q[1], q[2], q[3]];
    t
}

/// Every image with a recorded stripe sample of its frame id is annotated
/// with exactly that sample's points (drawn at pixel centres: +½), and no
/// other image is; each point sits on the brightest pixel of its scan line
/// near it.
fn check_peaks(messages: &HashMap<String, Vec<Msg>>, recorded: &BTreeMap<u64, (u64, RawImage)>) {
    let samples = stripes(messages);
    let annotations: BTreeMap<u64, ImageAnnotations> = messages["/camera/peaks"]
        .iter()
        .map(|m| {
            (
                u64::from(m.sequence),
                ImageAnnotations::decode(&m.data[..]).unwrap(),
            )
        })
        .collect();
    let expected: Vec<u64> = recorded
        .keys()
        .copied()
        .filter(|id| samples.contains_key(id))
        .collect();
    assert_eq!(
        annotations.keys().copied().collect::<Vec<_>>(),
        expected,
        "annotated images"
    );
    assert!(
        expected.len() * 10 >= recorded.len() * 9,
        "{} of {}",
        expected.len(),
        recorded.len()
    );
    let (mut points, mut on_the_line) = (0usize, 0usize);
    for (id, a) in &annotations {
        let sample = &samples[id];
        let (log, image) = &recorded[id];
        assert_eq!(a.timestamp, Some(reach_rec::encode::timestamp(*log)));
        assert_eq!(a.points.len(), sample.sheet_count as usize);
        for (sheet, drawn) in a.points.iter().enumerate() {
            let found = sample.sheets[sheet].points().unwrap();
            assert_eq!(drawn.points.len(), found.len(), "frame {id} sheet {sheet}");
            for (d, p) in drawn.points.iter().zip(found) {
                assert_eq!((d.x, d.y), (f64::from(p.u) + 0.5, f64::from(p.v) + 0.5));
                points += 1;
                if brightest_near(image, p.u, p.v) {
                    on_the_line += 1;
                }
            }
        }
    }
    println!(
        "{} annotated images, {points} peaks, {on_the_line} on the brightest pixel of their scan line (±1 px)",
        annotations.len()
    );
    assert!(points > 1000, "{points} peaks");
    assert!(
        on_the_line * 100 >= points * 97,
        "{on_the_line} of {points}"
    );
}

/// Whether the peak (u, v) lies within 1 px of the brightest pixel within
/// ±4 px of it on its scan line (its integer coordinate is the scan line:
/// a column for a line across the image, a row for one down it).
fn brightest_near(image: &RawImage, u: f32, v: f32) -> bool {
    let (w, h) = (i64::from(image.width), i64::from(image.height));
    let at = |x: i64, y: i64| -> u8 {
        if (0..w).contains(&x) && (0..h).contains(&y) {
            image.data[(y * i64::from(image.step) + x) as usize]
        } else {
            0
        }
    };
    let (scan_is_column, centre) = if u.fract() == 0.0 {
        (true, f64::from(v))
    } else {
        (false, f64::from(u))
    };
    let c = centre.round() as i64;
    let best = (c - 4..=c + 4)
        .max_by_key(|&j| {
            if scan_is_column {
                at(u as i64, j)
            } else {
                at(j, v as i64)
            }
        })
        .unwrap();
    (best as f64 - centre).abs() <= 1.0
}

#[test]
fn a_run_without_frames_has_no_camera_channels() {
    let ns = unique_namespace("camrecpeaks");
    let f = files(&ns);
    let out = f.dir.join("peaks.mcap");
    let mut rec = recorder(&ns, &f, &out, &["--image-rate", "full"]);
    let mut daemon = Child::start_ready(
        "reachd",
        &[
            "--config",
            f.daemon_config.to_str().unwrap(),
            "--namespace",
            &ns,
        ],
        &[],
    );
    let mut sim = Child::start(
        "reach-sim",
        &[
            "--scenario",
            "workcell",
            "--namespace",
            &ns,
            "--duration",
            "0.5",
        ],
        &[],
    );
    assert!(
        sim.wait_timeout(Duration::from_secs(120))
            .is_some_and(|s| s.success()),
        "reach-sim: {}",
        sim.stderr()
    );
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
    stop_recorder(&mut rec);
    let bytes = std::fs::read(&out).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");
    let topics: Vec<&str> = summary
        .channels
        .values()
        .map(|c| c.topic.as_str())
        .collect();
    assert!(topics.contains(&"/sensor/stripe"), "{topics:?}");
    assert!(
        !topics.iter().any(|t| t.starts_with("/camera/")),
        "camera channels without a camera: {topics:?}"
    );
    let t = totals(&bytes);
    assert!(t.contains_key("stripe.count"), "{t:?}");
    assert!(
        !t.keys().any(|k| k.starts_with("frame.")),
        "frame totals without frames: {t:?}"
    );
    let _ = std::fs::remove_dir_all(&f.dir);
}

#[test]
fn a_bad_image_rate_exits_2_naming_the_flag() {
    for bad in ["0", "-1", "ten", "nan"] {
        let out = std::process::Command::new(reach_tests::binary("reach-rec"))
            .arg(format!("--image-rate={bad}"))
            .args(["--out", "/nonexistent/never.mcap"])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{bad}: {err}");
        assert!(err.contains("--image-rate"), "{bad}: {err}");
    }
}

/// A test camera on a namespace: renders the workcell's start view into
/// `{ns}/frame`, each header spoiled or not.
struct Camera {
    renderer: FrameRenderer,
    world: reach_sim::scenario::World,
    frames: iceoryx2::port::publisher::Publisher<
        iceoryx2::prelude::ipc::Service,
        ipc_types::frame::Frame,
        (),
    >,
    ready: iceoryx2::port::notifier::Notifier<iceoryx2::prelude::ipc::Service>,
    _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
}

impl Camera {
    fn open(ns: &str) -> Self {
        let s = scenario("workcell");
        let node = node("test-rec-camera").unwrap();
        Self {
            world: s.world().unwrap(),
            renderer: FrameRenderer::new(&s, 5).unwrap(),
            frames: frame_service(&node, ns)
                .unwrap()
                .publisher_builder()
                .create()
                .unwrap(),
            ready: event_service(&node, ns, FRAME_READY_SERVICE)
                .unwrap()
                .notifier_builder()
                .create()
                .unwrap(),
            _node: node,
        }
    }

    fn send(&mut self, id: u64, edit: impl FnOnce(&mut FrameInfo)) {
        let _ = self.frames.update_connections();
        let mut frame = loan_zeroed_frame(&self.frames).unwrap();
        let f = frame.payload_mut();
        let bytes = self.renderer.data_bytes();
        let (q, c) = self.world.start;
        self.renderer
            .render(&self.world, &q, &c, &mut f.pixels[..bytes]);
        self.renderer.describe(&mut f.info);
        let end = monotonic_ns();
        f.info.header = Header::new(id, end, id * 10_000_000);
        f.info.frame_id = id;
        f.info.exposure_end_ns = end;
        f.info.exposure_start_ns = end - 1_000_000;
        edit(&mut f.info);
        frame.send().unwrap();
        self.ready.notify().unwrap();
    }
}

/// Waits until the recording at `path` (flushed about once a second) holds
/// the image of frame `id`; 30 s is a watchdog.
fn wait_for_image(path: &Path, id: u64, rec: &mut Child) {
    let watchdog = Instant::now();
    loop {
        let bytes = std::fs::read(path).unwrap_or_default();
        let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
        if let Ok(stream) = mcap::read::MessageStream::new_with_options(&bytes, options) {
            let found = stream
                .map_while(Result::ok)
                .any(|m| m.channel.topic == "/camera/image" && u64::from(m.sequence) == id);
            if found {
                return;
            }
        }
        assert!(
            watchdog.elapsed() < Duration::from_secs(30),
            "hang guard: frame {id} not recorded: {}",
            rec.stderr()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn frames_with_inconsistent_headers_are_counted_under_their_cause_and_not_recorded() {
    let ns = unique_namespace("camrecbad");
    let f = files(&ns);
    let out = f.dir.join("bad.mcap");
    let mut rec = recorder(&ns, &f, &out, &["--image-rate", "full"]);
    let mut camera = Camera::open(&ns);
    // Each spoiled frame is followed by a good one, and the good one is
    // awaited in the file: never more than the subscriber's queue (2)
    // outstanding, so none is lost before the recorder looks at it.
    let spoil: [fn(&mut FrameInfo); 5] = [
        // Two of an unknown format or impossible bit depth, two of an
        // inconsistent size, one of another layout.
        |i| i.pixel_format = 0x0101_0101,
        |i| i.bit_depth = 12,
        |i| i.stride_bytes = i.width - 1,
        |i| i.height = 5000,
        |i| i.header.layout_version += 1,
    ];
    let mut id = 0;
    let mut good = Vec::new();
    for edit in &spoil {
        id += 1;
        camera.send(id, edit);
        id += 1;
        camera.send(id, |_| {});
        good.push(id);
        wait_for_image(&out, id, &mut rec);
    }
    stop_recorder(&mut rec);
    let bytes = std::fs::read(&out).unwrap();
    let (messages, _) = read(&bytes);
    let recorded: Vec<u64> = images(&messages).keys().copied().collect();
    assert_eq!(recorded, good, "only the good frames are recorded");
    let t = totals(&bytes);
    println!(
        "frame totals: {:?}",
        t.iter()
            .filter(|(k, _)| k.starts_with("frame."))
            .collect::<Vec<_>>()
    );
    assert_eq!(count(&t, "frame.seen"), id);
    assert_eq!(count(&t, "frame.rejected_format"), 2);
    assert_eq!(count(&t, "frame.rejected_size"), 2);
    assert_eq!(count(&t, "frame.rejected_layout"), 1);
    assert_eq!(count(&t, "frame.recorded"), good.len() as u64);
    // No reach-cam on this namespace: no peaks for any image.
    assert_eq!(count(&t, "frame.annotated"), 0);
    let image = RawImage::decode(&messages["/camera/image"][0].data[..]).unwrap();
    assert_eq!(image.encoding, "mono8");
    assert_eq!(
        ipc_types::frame::bytes_per_pixel(PIXEL_MONO8),
        Some(image.step / image.width)
    );
    let _ = std::fs::remove_dir_all(&f.dir);
}

#[test]
fn the_foxglove_layout_shows_the_camera_image_with_its_peaks_and_calibration() {
    let layout: serde_json::Value =
        serde_json::from_str(include_str!("../../deploy/foxglove/layout.json")).unwrap();
    let image = &layout["configById"]["Image!camera"]["imageMode"];
    assert_eq!(image["imageTopic"], "/camera/image");
    assert_eq!(image["calibrationTopic"], "/camera/calibration");
    assert_eq!(image["annotations"]["/camera/peaks"]["visible"], true);
    assert_eq!(layout["layout"]["first"]["second"], "Image!camera");
}

/// Runs reach-cam's extraction (the library the binary runs, with the
/// config it was given) over every recorded image in frame order, and
/// checks each frame it accepts against the recorded sample of that frame
/// id; returns the frames matched.
fn extract_again(
    images: &BTreeMap<u64, (u64, RawImage)>,
    samples: &HashMap<u64, ipc_types::StripeSample>,
    config: &str,
) -> usize {
    use reach_cam::extract::{Extractor, Image, Region, Scan};
    let cam =
        reach_cam::config::CamConfig::from_toml(&std::fs::read_to_string(config).unwrap()).unwrap();
    let full = ((1u32 << cam.camera.bit_depth) - 1) as f32;
    let scans: Vec<Scan> = cam.sheets.iter().map(|s| s.scan).collect();
    let mut extractor = Extractor::new(cam.extraction, &scans, full);
    let r = &cam.camera.roi;
    assert!(
        r.x == 0 && r.y == 0 && r.width == 0 && r.height == 0,
        "the shipped config searches the whole frame"
    );
    let mut matched = 0;
    for (id, (_, raw)) in images {
        let (w, h) = (raw.width as usize, raw.height as usize);
        let image = Image::new(&raw.data, w, h, raw.step as usize, raw.encoding == "mono16")
            .expect("a recorded image is consistent");
        let region = Region {
            x0: 0,
            x1: w,
            y0: 0,
            y1: h,
        };
        let counts = extractor.extract(&image, region);
        if reach_cam::check::peaks(&counts, &cam.extraction).is_err() {
            // As reach-cam: no sample, and the tracks start again.
            extractor.reset();
            assert!(
                !samples.contains_key(id),
                "frame {id}: reach-cam published a sample"
            );
            continue;
        }
        let sample = samples
            .get(id)
            .unwrap_or_else(|| panic!("frame {id}: usable, but no sample recorded"));
        for (k, scan) in scans.iter().enumerate() {
            let recorded = sample.sheets[k].points().unwrap();
            let again = extractor.peaks(k);
            assert_eq!(recorded.len(), again.len(), "frame {id} sheet {k}");
            for (p, q) in recorded.iter().zip(again) {
                let (u, v) = match scan {
                    Scan::Columns => (q.scan as f32, q.centre_px),
                    Scan::Rows => (q.centre_px, q.scan as f32),
                };
                assert_eq!((p.u, p.v), (u, v), "frame {id} sheet {k}");
            }
        }
        matched += 1;
    }
    matched
}

/// reachd, `reach-cam --source shm` with `cam_config`, and `reach-sim
/// --camera shm` at 100 frames/s in real time for `duration_s` of sim
/// time, each on its READY=1; returns once reach-sim has finished and the
/// other two have stopped cleanly.
fn run_camera_cell(ns: &str, f: &Files, cam_config: &str, duration_s: &str, rate_hz: &str) {
    let mut daemon = Child::start_ready(
        "reachd",
        &[
            "--config",
            f.daemon_config.to_str().unwrap(),
            "--namespace",
            ns,
        ],
        &[],
    );
    let mut cam = Child::start_ready(
        "reach-cam",
        &["--source", "shm", "--namespace", ns, "--config", cam_config],
        &[],
    );
    let mut sim = start_workcell_sim(ns, duration_s, &["--camera", "shm", "--rate", rate_hz]);
    let status = sim.wait_timeout(Duration::from_secs(120));
    assert!(
        status.is_some_and(|s| s.success()),
        "reach-sim: {}",
        sim.stderr()
    );
    assert!(cam.terminate_cleanly(), "{}", cam.stderr());
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}

/// `reach-rec replay FILE` (what `reach replay` runs): exit code and stdout.
fn replay(path: &Path) -> (Option<i32>, String) {
    let out = std::process::Command::new(reach_tests::binary("reach-rec"))
        .arg("replay")
        .arg(path)
        .output()
        .expect("reach-rec replay");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
    )
}

/// The first number after `prefix` in `text`.
fn number_after(text: &str, prefix: &str) -> u64 {
    let at = text
        .find(prefix)
        .unwrap_or_else(|| panic!("`{prefix}` not in: {text}"));
    text[at + prefix.len()..]
        .split(|c: char| !c.is_ascii_digit())
        .find(|s| !s.is_empty())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no number after `{prefix}` in: {text}"))
}

#[test]
fn a_recording_with_every_frame_replays_from_the_frames_bit_for_bit() {
    let ns = unique_namespace("camreplay");
    let f = files(&ns);
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cam.toml");
    // The same file reach-cam runs with, and one that extracts otherwise
    // (a higher threshold: other supports, other centres), which the
    // replay must notice.
    let other = f.dir.join("cam-other.toml");
    std::fs::write(
        &other,
        std::fs::read_to_string(shipped)
            .unwrap()
            .replace("threshold_dn = 30.0", "threshold_dn = 60.0"),
    )
    .unwrap();
    let paths = [
        f.dir.join("frames.mcap"),
        f.dir.join("other.mcap"),
        f.dir.join("decimated.mcap"),
    ];
    let mut recorders = [
        recorder(
            &ns,
            &f,
            &paths[0],
            &["--image-rate", "full", "--cam-config", shipped],
        ),
        recorder(
            &ns,
            &f,
            &paths[1],
            &[
                "--image-rate",
                "full",
                "--cam-config",
                other.to_str().unwrap(),
            ],
        ),
        recorder(&ns, &f, &paths[2], &["--cam-config", shipped]),
    ];
    // Three recorders on every frame at once: at 50 frames/s a recorder's
    // 8-frame buffer rides out a 160 ms stall of a loaded machine (the test
    // is of the replay, not of the recorder's speed).
    run_camera_cell(&ns, &f, shipped, "4", "50");
    for r in &mut recorders {
        stop_recorder(r);
    }

    // Every frame: extracted again as reach-cam did, the servo stepped on
    // those samples, every command the same bit for bit.
    let (code, out) = replay(&paths[0]);
    println!("{out}");
    assert_eq!(code, Some(0), "{out}");
    let frames = number_after(&out, "extracted ");
    assert!(frames >= 150, "frames extracted again: {out}");
    assert_eq!(number_after(&out, "frames again: "), 0, "{out}");
    assert!(number_after(&out, "replayed ") >= 100, "{out}");
    assert_eq!(number_after(&out, "ticks: "), 0, "{out}");

    // Another extraction than reach-cam's: the samples differ, and replay says so.
    let (code, out) = replay(&paths[1]);
    println!("{out}");
    assert_eq!(code, Some(1), "{out}");
    assert!(number_after(&out, "frames again: ") > 0, "{out}");

    // Not every frame: nothing to follow the tracking windows with; the
    // recorded samples are replayed as they are, and that is said.
    let (code, out) = replay(&paths[2]);
    println!("{out}");
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("lacks"), "{out}");
    assert!(!out.contains("extracted "), "{out}");
}
