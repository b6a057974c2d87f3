//! `reach-sim --robot external`: the head without the robot. The robot is
//! elsewhere (an arm on ROS 2 whose poses reach-ros publishes on
//! `{ns}/robot_state`); each robot state that arrives places the camera
//! there, and the stripe seen from that pose is published on `{ns}/stripe`
//! (then `{ns}/sample_ready`) with the state's own stamp, with the truth at
//! that pose on `{ns}/truth`. reach-sim neither publishes robot states nor
//! reads commands: the loop closes through the external robot.
//!
//! A state that is not finite, not a unit rotation, or whose stamp does not
//! advance is skipped and counted (logged at exit). Stops on SIGTERM/SIGINT
//! or after the scenario's duration of robot time.

use anyhow::Context;
use ipc_types::{RobotState, SimTruth, StripeSample, service as leaf};
use reach_ipc::ipc::{event_service, node, service};
use reach_sim::Simulator;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// How often the robot state subscriber is polled when nothing came.
const POLL: Duration = Duration::from_micros(200);

/// States kept between polls (TF at 1 kHz polled every 200 µs needs 1).
const ROBOT_BUFFER: usize = 16;

fn usable(state: &RobotState) -> bool {
    let p = &state.camera_in_world;
    let norm: f64 = p.orientation_wxyz.iter().map(|x| x * x).sum::<f64>().sqrt();
    p.orientation_wxyz
        .iter()
        .chain(&p.position_m)
        .chain(&state.twist_in_camera.linear_m_s)
        .chain(&state.twist_in_camera.angular_rad_s)
        .all(|x| x.is_finite())
        && (norm - 1.0).abs() < 1e-6
}

pub fn main(namespace: Option<&str>, sim: Simulator) -> ExitCode {
    match run(namespace, sim) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("reach-sim: {e:#}");
            ExitCode::from(3)
        }
    }
}

fn run(namespace: Option<&str>, mut sim: Simulator) -> anyhow::Result<()> {
    let namespace = reach_ipc::ipc::namespace(namespace);
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&stop))?;
    let _ = reach_ipc::ipc::cleanup_dead_nodes();
    let node = node("reach-sim")?;
    let stripe = service::<StripeSample>(&node, &namespace, leaf::STRIPE)?
        .publisher_builder()
        .create()
        .context("stripe publisher (another sensor on this namespace?)")?;
    let truth = service::<SimTruth>(&node, &namespace, leaf::TRUTH)?
        .publisher_builder()
        .create()
        .context("truth publisher")?;
    let robot = service::<RobotState>(&node, &namespace, leaf::ROBOT_STATE)?
        .subscriber_builder()
        .buffer_size(ROBOT_BUFFER)
        .create()
        .context("robot_state subscriber")?;
    let sample_ready = event_service(&node, &namespace, leaf::SAMPLE_READY)?
        .notifier_builder()
        .create()
        .context("sample_ready notifier")?;
    let duration_ns = (sim.scenario().duration_s * 1e9) as u64;
    tracing::info!(
        scenario = %sim.scenario().name,
        namespace = %namespace,
        "reach-sim running: the robot is external ({namespace}/robot_state)"
    );
    let mut notifier =
        reach_ipc::notify::Notifier::ready("rendering at the external robot's poses");
    let (mut first_ns, mut last_stamp, mut rendered, mut skipped) = (None, 0u64, 0u64, 0u64);
    while !stop.load(Ordering::Acquire) {
        notifier.tick();
        let mut newest = None;
        while let Some(s) = robot.receive().context("receive a robot state")? {
            newest = Some(*s.payload());
        }
        let Some(state) = newest else {
            std::thread::sleep(POLL);
            continue;
        };
        let stamp = state.header.stamp_ns;
        if !usable(&state) || stamp <= last_stamp {
            skipped += 1;
            continue;
        }
        last_stamp = stamp;
        let since = stamp - *first_ns.get_or_insert(stamp);
        if since > duration_ns {
            break;
        }
        sim.place(&state, since);
        let mut sample = stripe.loan().context("loan a stripe sample")?;
        sim.sample(stamp, sample.payload_mut());
        let mut t = truth.loan().context("loan truth")?;
        sim.truth(stamp, t.payload_mut());
        t.send().context("send truth")?;
        sample.send().context("send a stripe sample")?;
        sample_ready.notify().context("notify sample_ready")?;
        rendered += 1;
    }
    notifier.stopping();
    tracing::info!(rendered, skipped, "reach-sim done");
    Ok(())
}
