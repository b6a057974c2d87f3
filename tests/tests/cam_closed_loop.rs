//! The cell from images (issue 24): `reach-sim --camera shm` renders frames
//! on `{ns}/frame`, `reach-cam --source shm` extracts the profiles onto
//! `{ns}/stripe`, the unchanged reachd servoes on them, reach-sim moves the
//! robot. Judged by the emulator's truth: the run converges, the published
//! points lie on the lines the renderer drew (`{ns}/frame_truth`, matched
//! by seq = frame id), and reach-cam's loop thread never reached the heap while
//! its allocator saw that thread's loans (the proof reachd's shipped loop
//! gives, `shipped_loop.rs`). Every process is started on READY=1.

use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::frame::{CAM_STATUS_SERVICE, CamStatus, FRAME_TRUTH_SERVICE, FrameTruth};
use ipc_types::{SimTruth, StripeSample, service as leaf};
use reach_ipc::ipc::{node, service};
use reach_tests::{
    Child, Probe, converged_by_truth, scenario, start_workcell_daemon, start_workcell_sim,
    unique_namespace,
};
use std::time::Duration;

/// A sample's seq and its points (sheet, u, v), waiting for its frame's truth.
type Pending = (u64, Vec<(usize, f32, f32)>);

#[test]
fn the_workcell_converges_on_frames_through_reach_cam() {
    let ns = unique_namespace("camloop");
    let s = scenario("workcell");
    let probe = Probe::new(&ns);
    let listener = node("test-cam-probe").unwrap();
    let stripes = service::<StripeSample>(&listener, &ns, leaf::STRIPE)
        .unwrap()
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .unwrap();
    let frame_truth = service::<FrameTruth>(&listener, &ns, FRAME_TRUTH_SERVICE)
        .unwrap()
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .unwrap();
    let mut lines: std::collections::VecDeque<FrameTruth> = std::collections::VecDeque::new();
    let cam_status = service::<CamStatus>(&listener, &ns, CAM_STATUS_SERVICE)
        .unwrap()
        .subscriber_builder()
        .buffer_size(128)
        .create()
        .unwrap();
    let mut daemon = start_workcell_daemon(&ns);
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/cam.toml");
    let mut cam = Child::start_ready(
        "reach-cam",
        &["--source", "shm", "--namespace", &ns, "--config", config],
        &[],
    );
    let mut sim = start_workcell_sim(&ns, "15", &["--camera", "shm", "--rate", "100"]);

    let mut errors = Vec::new();
    let mut pending: Vec<Pending> = Vec::new();
    let mut last_status = None;
    let mut samples = 0u64;
    let (truth, _, _) = probe.collect(Duration::from_secs(120), |_: &[SimTruth], _, _| {
        let _ = stripes.update_connections();
        let _ = frame_truth.update_connections();
        while let Ok(Some(x)) = frame_truth.receive() {
            lines.push_back(*x);
            // The last second of frames is plenty to match the samples with.
            if lines.len() > 100 {
                lines.pop_front();
            }
        }
        let _ = cam_status.update_connections();
        while let Ok(Some(x)) = stripes.receive() {
            samples += 1;
            // Every fifth sample's points, to match with the truth of its frame.
            if samples.is_multiple_of(5) {
                let mut points = Vec::new();
                for (sheet, profile) in x.sheets.iter().enumerate().take(x.sheet_count as usize) {
                    for p in profile.points().unwrap_or(&[]) {
                        points.push((sheet, p.u, p.v));
                    }
                }
                pending.push((x.header.seq, points));
            }
        }
        while let Ok(Some(x)) = cam_status.receive() {
            last_status = Some(*x);
        }
        pending.retain(|(seq, points)| {
            let Some(drawn) = lines.iter().find(|t| t.header.seq == *seq) else {
                // Not yet received; or lost: dropped once older than the window.
                return lines.front().is_none_or(|t| t.header.seq < *seq);
            };
            for &(sheet, u, v) in points {
                let line = &drawn.lines[sheet];
                let (scan, along) = if line.scans_rows == 1 { (v, u) } else { (u, v) };
                errors.push(f64::from((along - line.centre_px[scan as usize]).abs()));
            }
            false
        });
        matches!(sim.0.try_wait(), Ok(Some(_)))
    });
    let status = sim.wait_timeout(Duration::from_secs(10));
    assert!(
        status.is_some_and(|s| s.success()),
        "reach-sim: {}",
        sim.stderr()
    );
    let converged = converged_by_truth(&s, &truth);
    let last = truth.last().expect("truth");
    println!(
        "{} frames, {samples} samples, converged at {converged:?} s (sim), final τ {:.4}",
        truth.len(),
        last.tau
    );
    errors.retain(|e| !e.is_nan());
    errors.sort_by(f64::total_cmp);
    let at = |q: f64| errors[((errors.len() - 1) as f64 * q) as usize];
    println!(
        "published points against the drawn lines: {} points, p50 {:.4} px, p95 {:.4} px, p99 {:.4} px",
        errors.len(),
        at(0.5),
        at(0.95),
        at(0.99)
    );
    let c = last_status.expect("reach-cam statuses").counters;
    println!("reach-cam: {c:?}");
    assert!(
        converged.is_some(),
        "the run from images did not converge by the truth: final τ {}",
        last.tau
    );
    assert!(
        errors.len() > 10_000,
        "too few points matched: {}",
        errors.len()
    );
    // From τ0 = 3 (a dim, far line) to the goal: within the accuracy the
    // in-process measurement shows at 2 DN, with room for the far start.
    assert!(at(0.95) < 0.15, "p95 {}", at(0.95));
    assert!(c.samples_published >= c.frames * 9 / 10, "{c:?}");
    assert_eq!(
        c.loop_heap_allocations, 0,
        "reach-cam's loop reached the heap: {c:?}"
    );
    assert!(
        c.loop_pool_allocations >= c.samples_published,
        "the allocator does not see the loop thread: {c:?}"
    );
    assert!(cam.terminate_cleanly(), "{}", cam.stderr());
    assert!(daemon.terminate_cleanly(), "{}", daemon.stderr());
}
