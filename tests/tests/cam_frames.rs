//! reach-cam as a process, fed frames by the test itself over the real
//! `{ns}/frame` service: good frames give a stripe sample each (seq = frame
//! id, stamped at mid-exposure, points where the renderer drew the lines);
//! a frame of the wrong size, of the wrong format, saturated, without laser
//! or repeated gives none and is counted under its own cause in
//! `{ns}/cam_status`. And every bad config key exits 2 naming it. reach-cam
//! is started on READY=1; each frame's verdict is awaited by its frame id.

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use ipc_types::frame::{CAM_STATUS_SERVICE, CamStatus, FRAME_READY_SERVICE, Frame, PIXEL_MONO16};
use ipc_types::{Header, StripeSample, service as leaf};
use nalgebra::{UnitQuaternion, Vector3};
use reach_ipc::ipc::{
    event_service, frame_service, loan_zeroed_frame, monotonic_ns, node, service,
};
use reach_sim::Simulator;
use reach_sim::camera::FrameRenderer;
use reach_tests::{Child, scenario, temp_path, unique_namespace};
use std::time::{Duration, Instant};

fn cam_config() -> String {
    concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cam.toml").to_string()
}

struct Camera {
    sim: Simulator,
    renderer: FrameRenderer,
    frames: iceoryx2::port::publisher::Publisher<ipc::Service, Frame, ()>,
    ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
    status: iceoryx2::port::subscriber::Subscriber<ipc::Service, CamStatus, ()>,
    stripe: iceoryx2::port::subscriber::Subscriber<ipc::Service, StripeSample, ()>,
    /// Mid-exposure of the last frame sent.
    mid_ns: u64,
    _node: Node<ipc::Service>,
}

impl Camera {
    fn open(ns: &str) -> Self {
        let s = scenario("workcell");
        let node = node("test-camera").unwrap();
        Self {
            sim: Simulator::new(s.clone()).unwrap(),
            renderer: FrameRenderer::new(&s, 3).unwrap(),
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
            status: service::<CamStatus>(&node, ns, CAM_STATUS_SERVICE)
                .unwrap()
                .subscriber_builder()
                .buffer_size(16)
                .create()
                .unwrap(),
            stripe: service::<StripeSample>(&node, ns, leaf::STRIPE)
                .unwrap()
                .subscriber_builder()
                .buffer_size(16)
                .create()
                .unwrap(),
            mid_ns: 0,
            _node: node,
        }
    }

    /// Renders the goal view as frame `id`, lets `edit` spoil it, sends it,
    /// and returns reach-cam's status for it.
    fn send(&mut self, id: u64, cam: &mut Child, edit: impl FnOnce(&mut Frame)) -> CamStatus {
        let _ = self.frames.update_connections();
        let mut frame = loan_zeroed_frame(&self.frames).unwrap();
        let f = frame.payload_mut();
        let bytes = self.renderer.data_bytes();
        self.renderer.render(
            self.sim.world(),
            &UnitQuaternion::identity(),
            &Vector3::zeros(),
            &mut f.pixels[..bytes],
        );
        self.renderer.describe(&mut f.info);
        let end = monotonic_ns();
        f.info.header = Header::new(id, end, id * 1_000_000);
        f.info.frame_id = id;
        f.info.exposure_end_ns = end;
        f.info.exposure_start_ns = end - 1_000_000;
        self.mid_ns = end - 500_000;
        edit(f);
        frame.send().unwrap();
        self.ready.notify().unwrap();
        let watchdog = Instant::now();
        loop {
            let _ = self.status.update_connections();
            if let Some(s) = self.status.receive().unwrap() {
                if s.frame_id == id && s.counters.frames >= 1 {
                    return *s;
                }
                continue;
            }
            assert!(
                watchdog.elapsed() < Duration::from_secs(30),
                "hang guard: no status for frame {id}: {}",
                cam.stderr()
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn stripes(&self) -> Vec<StripeSample> {
        let mut out = Vec::new();
        while let Some(s) = self.stripe.receive().unwrap() {
            out.push(*s);
        }
        out
    }
}

#[test]
fn bad_frames_are_rejected_each_under_its_own_cause() {
    let ns = unique_namespace("camframes");
    let mut cam = Child::start_ready(
        "reach-cam",
        &["--namespace", &ns, "--config", &cam_config()],
        &[],
    );
    let mut camera = Camera::open(&ns);
    let good = camera.send(1, &mut cam, |_| {});
    assert_eq!(good.counters.samples_published, 1, "{good:?}");
    let samples = camera.stripes();
    assert_eq!(samples.len(), 1);
    let sample = &samples[0];
    assert_eq!(sample.header.seq, 1);
    assert_eq!(
        sample.header.stamp_ns, camera.mid_ns,
        "stamped at mid-exposure"
    );
    assert_eq!(sample.header.sim_time_ns, 1_000_000);
    assert_eq!(sample.sheet_count, 2);
    // The points lie where the renderer drew the lines (goal view, 2 DN noise).
    let lines = camera.renderer.lines();
    for (s, truth) in lines.iter().enumerate() {
        let profile = &sample.sheets[s];
        let points = profile.points().unwrap();
        assert!(points.len() > 300, "sheet {s}: {} points", points.len());
        let mut errors: Vec<f64> = points
            .iter()
            .map(|p| {
                let (scan, along) = if truth.scans_rows == 1 {
                    (p.v, p.u)
                } else {
                    (p.u, p.v)
                };
                f64::from((along - truth.centre_px[scan as usize]).abs())
            })
            .collect();
        errors.sort_by(f64::total_cmp);
        let p95 = errors[errors.len() * 95 / 100];
        println!("sheet {s}: {} points, p95 error {p95:.4} px", points.len());
        assert!(p95 < 0.1, "sheet {s}: p95 {p95}");
    }

    let wrong_size = camera.send(2, &mut cam, |f| {
        f.info.width = 320;
        f.info.stride_bytes = 320;
    });
    assert_eq!(wrong_size.counters.rejected_size, 1, "{wrong_size:?}");
    let wrong_format = camera.send(3, &mut cam, |f| {
        f.info.pixel_format = PIXEL_MONO16;
        f.info.bit_depth = 16;
        f.info.stride_bytes = 1280;
    });
    assert_eq!(wrong_format.counters.rejected_format, 1, "{wrong_format:?}");
    let saturated = camera.send(4, &mut cam, |f| f.pixels[..640 * 480].fill(255));
    assert_eq!(saturated.counters.rejected_saturated, 1, "{saturated:?}");
    let empty = camera.send(5, &mut cam, |f| f.pixels[..640 * 480].fill(10));
    assert_eq!(empty.counters.rejected_empty, 1, "{empty:?}");
    let repeated = camera.send(5, &mut cam, |_| {});
    assert_eq!(repeated.counters.rejected_repeated, 1, "{repeated:?}");
    let foreign = camera.send(6, &mut cam, |f| f.info.header.layout_version += 1);
    assert_eq!(foreign.counters.rejected_layout, 1, "{foreign:?}");
    let again = camera.send(7, &mut cam, |_| {});
    let c = again.counters;
    println!("{c:?}");
    assert_eq!(c.frames, 8);
    assert_eq!(c.samples_published, 2, "only the good frames give samples");
    assert_eq!(
        c.rejected_size + c.rejected_format + c.rejected_saturated + c.rejected_empty,
        4
    );
    let samples = camera.stripes();
    assert_eq!(
        samples.iter().map(|s| s.header.seq).collect::<Vec<_>>(),
        [7]
    );
    assert!(cam.terminate_cleanly(), "{}", cam.stderr());
}

#[test]
fn every_bad_config_key_exits_2_naming_it() {
    for (text, key) in [
        (
            "[extraction]\nthreshold_dn = 0.0\n",
            "extraction.threshold_dn",
        ),
        (
            "[extraction]\nestimator = \"best\"\n",
            "extraction.estimator",
        ),
        ("[extraction]\nwindow = 3\n", "extraction.window"),
        ("[camera]\npixel_format = \"rgb8\"\n", "camera.pixel_format"),
        ("[camera]\nwidth = 4096\n", "camera.width"),
        ("[camera.roi]\nx = 700\n", "camera.roi.x"),
        ("source = \"usb:0\"\n", "source"),
        (
            "[[sheets]]\nid = 0\nscan = \"diagonal\"\n",
            "sheets[0].scan",
        ),
        (
            "[[sheets]]\nid = 0\nscan = \"rows\"\n[[sheets]]\nid = 0\nscan = \"columns\"\n",
            "sheets[1].id",
        ),
    ] {
        let path = temp_path("cam-bad", "toml");
        std::fs::write(&path, text).unwrap();
        let mut cam = Child::start("reach-cam", &["--config", path.to_str().unwrap()], &[]);
        let status = cam
            .wait_timeout(Duration::from_secs(30))
            .expect("reach-cam exits");
        let err = cam.stderr();
        assert_eq!(status.code(), Some(2), "{key}: {err}");
        assert!(err.contains(key), "{key} not named: {err}");
        let _ = std::fs::remove_file(path);
    }
    let mut cam = Child::start("reach-cam", &["--source", "gige-name"], &[]);
    let status = cam
        .wait_timeout(Duration::from_secs(30))
        .expect("reach-cam exits");
    assert_eq!(status.code(), Some(2), "{}", cam.stderr());
}
