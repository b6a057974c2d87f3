//! Every message type crosses a real iceoryx2 publisher/subscriber pair
//! unchanged: the layout survives shared memory.

use iceoryx2::prelude::*;
use ipc_types::{
    COMMAND_HALT, COMMAND_VALID, Counters, Header, LoopTiming, MAX_POINTS, Pose, RobotState,
    ServoStatus, SimTruth, StripePoint, StripeSample, Twist, TwistCommand,
};

fn round_trip<T: core::fmt::Debug + Copy + PartialEq + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    leaf: &str,
    value: T,
) {
    let name = format!("reach-test-{}-{leaf}", std::process::id());
    let service = node
        .service_builder(&name.as_str().try_into().expect("service name"))
        .publish_subscribe::<T>()
        .open_or_create()
        .expect("service");
    let publisher = service.publisher_builder().create().expect("publisher");
    let subscriber = service.subscriber_builder().create().expect("subscriber");
    publisher
        .loan_uninit()
        .expect("loan")
        .write_payload(value)
        .send()
        .expect("send");
    let sample = subscriber.receive().expect("receive").expect("a sample");
    assert_eq!(*sample.payload(), value, "{leaf} changed in transit");
}

#[test]
fn every_message_round_trips_through_shared_memory() {
    let node = NodeBuilder::new().create::<ipc::Service>().expect("node");
    let header = Header::new(42, 1_000_000_123, 7_000);

    let mut stripe = StripeSample {
        header,
        sheet_count: 2,
        ..StripeSample::default()
    };
    for (sheet, profile) in stripe.sheets.iter_mut().enumerate() {
        profile.sheet_id = sheet as u32;
        profile.point_count = MAX_POINTS as u32;
        for (i, p) in profile.points.iter_mut().enumerate() {
            *p = StripePoint {
                u: i as f32 * 0.5 + 0.25,
                v: sheet as f32 + 0.125,
                intensity: 0.5,
                flags: 0,
            };
        }
    }
    round_trip(&node, "stripe", stripe);

    let pose = Pose {
        orientation_wxyz: [0.5, 0.5, -0.5, 0.5],
        position_m: [0.1, -0.2, 0.3],
    };
    let twist = Twist {
        linear_m_s: [0.01, 0.02, -0.03],
        angular_rad_s: [-0.1, 0.2, 0.3],
    };
    round_trip(
        &node,
        "robot_state",
        RobotState {
            header,
            camera_in_world: pose,
            twist_in_camera: twist,
            applied_command_seq: 41,
        },
    );
    round_trip(
        &node,
        "command",
        TwistCommand {
            header,
            source_seq: 41,
            source_stamp_ns: 99,
            source_robot_seq: 40,
            twist_in_camera: twist,
            flags: COMMAND_VALID | COMMAND_HALT,
            state: 3,
        },
    );
    round_trip(
        &node,
        "status",
        ServoStatus {
            header,
            state: 3,
            sheet_count: 1,
            features: [0.3, 12.0, 0.0, 0.0],
            tau: 1.5,
            cond: 12.5,
            timing: LoopTiming {
                late_ns: -20,
                ..LoopTiming::default()
            },
            counters: Counters {
                ticks: 9,
                rejected_non_finite: 2,
                ..Counters::default()
            },
            ..ServoStatus::default()
        },
    );
    round_trip(
        &node,
        "truth",
        SimTruth {
            header,
            camera_in_world: pose,
            tau: 3.0,
            face_id: 2,
            ..SimTruth::default()
        },
    );
}
