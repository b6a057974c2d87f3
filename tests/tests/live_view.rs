//! `reach-rec --live` (issue 14) with a real WebSocket client speaking the
//! Foxglove protocol: it is advertised every recorded channel with its
//! schema, subscribes to `/tf` and `/servo/status`, and decodes what
//! arrives with the advertised schemas (protobuf `foxglove.FrameTransform`,
//! JSON whose fields are the JSON schema's). A second viewer that
//! subscribes and never reads costs the recording nothing: no gaps.

use reach_tests::{Child, start_workcell_daemon, temp_path, unique_namespace};
use std::collections::HashMap;
use std::net::TcpStream;
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket, stream::MaybeTlsStream};

type Ws = WebSocket<MaybeTlsStream<TcpStream>>;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn connect(port: u16) -> Ws {
    let mut request = format!("ws://127.0.0.1:{port}")
        .into_client_request()
        .unwrap();
    request
        .headers_mut()
        .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
    let (ws, response) = tungstenite::connect(request).expect("connect to reach-rec --live");
    assert_eq!(
        response.headers()["sec-websocket-protocol"],
        "foxglove.sdk.v1"
    );
    if let MaybeTlsStream::Plain(s) = ws.get_ref() {
        s.set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
    }
    ws
}

/// Reads text messages until the advertisement of `topics` is complete:
/// topic → (channel id, advertised channel).
fn advertised(ws: &mut Ws, topics: &[&str]) -> HashMap<String, (u64, serde_json::Value)> {
    let mut channels = HashMap::new();
    let start = Instant::now();
    while !topics.iter().all(|t| channels.contains_key(*t)) {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "not advertised: {channels:?}"
        );
        let Ok(Message::Text(text)) = ws.read() else {
            continue;
        };
        let msg: serde_json::Value = serde_json::from_str(&text).unwrap();
        if msg["op"] == "advertise" {
            for c in msg["channels"].as_array().unwrap() {
                channels.insert(
                    c["topic"].as_str().unwrap().to_string(),
                    (c["id"].as_u64().unwrap(), c.clone()),
                );
            }
        }
    }
    channels
}

/// The next binary message, or `None` for anything else. The foxglove
/// server enqueues a channel's advertisement before it records the channel
/// as advertised to that client, so a client that subscribes at once can be
/// told "Unknown channel ID" for a channel it was just shown (more likely
/// on a loaded machine); as a real viewer would, it subscribes again (an
/// already made subscription is ignored with a warning).
fn read_data(ws: &mut Ws, subs: &[(u64, u64)]) -> Option<Vec<u8>> {
    match ws.read() {
        Ok(Message::Binary(data)) => Some(data.to_vec()),
        Ok(Message::Text(text)) => {
            if text.contains("Unknown channel ID") {
                subscribe(ws, subs);
            }
            None
        }
        _ => None,
    }
}

fn subscribe(ws: &mut Ws, subs: &[(u64, u64)]) {
    let subscriptions: Vec<serde_json::Value> = subs
        .iter()
        .map(|(id, channel)| serde_json::json!({ "id": id, "channelId": channel }))
        .collect();
    let msg = serde_json::json!({ "op": "subscribe", "subscriptions": subscriptions });
    ws.send(Message::Text(msg.to_string().into())).unwrap();
}

#[test]
fn a_foxglove_client_sees_the_cell_live_and_a_stalled_one_costs_nothing() {
    let ns = unique_namespace("live");
    let port = free_port();
    let out = temp_path("reach-live", "mcap");
    let addr = format!("127.0.0.1:{port}");
    let mut rec = Child::start_ready(
        "reach-rec",
        &[
            "--out",
            out.to_str().unwrap(),
            "--namespace",
            &ns,
            "--live",
            &addr,
        ],
        &[],
    );
    let mut viewer = connect(port);
    let mut stalled = connect(port);
    let mut daemon = start_workcell_daemon(&ns);
    let mut sim = reach_tests::start_workcell_sim(&ns, "30", &[]);
    let topics = [
        "/tf",
        "/servo/status",
        "/sensor/stripe",
        "/servo/command",
        "/sim/truth",
    ];
    let channels = advertised(&mut viewer, &topics);
    let (tf_id, tf) = channels["/tf"].clone();
    let (status_id, status) = channels["/servo/status"].clone();
    assert_eq!(tf["encoding"], "protobuf");
    assert_eq!(tf["schemaName"], "foxglove.FrameTransform");
    assert_eq!(status["encoding"], "json");
    let schema: serde_json::Value =
        serde_json::from_str(status["schema"].as_str().unwrap()).unwrap();
    let properties = schema["properties"].as_object().expect("a JSON schema");
    let subs = [(1, tf_id), (2, status_id)];
    subscribe(&mut viewer, &subs);
    // The stalled viewer subscribes to everything, then never reads again.
    let stalled_channels = advertised(&mut stalled, &topics);
    let all: Vec<(u64, u64)> = stalled_channels
        .values()
        .enumerate()
        .map(|(i, (id, _))| (i as u64 + 1, *id))
        .collect();
    subscribe(&mut stalled, &all);

    let (mut frames, mut statuses) = (0usize, 0usize);
    let start = Instant::now();
    while frames < 50 || statuses < 50 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "live: {frames} /tf, {statuses} /servo/status"
        );
        let Some(data) = read_data(&mut viewer, &subs) else {
            continue;
        };
        // Message data: opcode 1, subscription id (u32 LE), log time (u64 LE), payload.
        if data.first() != Some(&1) {
            continue;
        }
        let sub = u32::from_le_bytes(data[1..5].try_into().unwrap());
        let payload = &data[13..];
        match sub {
            1 => {
                let t = <foxglove::messages::FrameTransform as foxglove::Decode>::decode(payload)
                    .expect("/tf decodes as foxglove.FrameTransform");
                assert_eq!(t.parent_frame_id, "world");
                assert!(!t.child_frame_id.is_empty());
                let p = t.translation.expect("translation");
                assert!(p.x.is_finite() && p.y.is_finite() && p.z.is_finite());
                frames += 1;
            }
            2 => {
                let s: serde_json::Value = serde_json::from_slice(payload).expect("JSON");
                let fields = s.as_object().unwrap();
                for key in fields.keys() {
                    assert!(properties.contains_key(key), "`{key}` not in the schema");
                }
                assert!(fields.contains_key("state"));
                statuses += 1;
            }
            other => panic!("subscription {other} was never made"),
        }
    }
    println!("live: {frames} /tf and {statuses} /servo/status messages decoded");
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(Duration::from_secs(10));
    assert!(daemon.terminate_cleanly());
    assert!(rec.terminate_cleanly(), "reach-rec exits 0");
    let log = rec.stderr();
    let recorded: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("recorded stream"))
        .collect();
    // Every stream: stripe, robot state, command, status, truth, control log.
    assert_eq!(recorded.len(), 6, "{log}");
    assert!(
        recorded.iter().all(|l| l.contains("gaps=0")),
        "the stalled viewer cost the recording messages: {recorded:?}"
    );
    drop(stalled);
    let _ = std::fs::remove_file(&out);
}

/// With a camera on the namespace, `--live` advertises the camera's
/// channels once the first frame arrives and serves them decimated as the
/// file is (the default 10 Hz of a 100 Hz camera: images 100 ms of sim time
/// apart), with the calibration of the scenario's nominal intrinsics.
#[test]
fn a_foxglove_client_sees_the_camera_live_decimated_as_recorded() {
    use foxglove::Decode;
    let ns = unique_namespace("livecam");
    let port = free_port();
    let out = temp_path("reach-live-cam", "mcap");
    let scenario = temp_path("reach-live-cam", "toml");
    std::fs::write(
        &scenario,
        reach_sim::scenario::Scenario::bundled("workcell").unwrap(),
    )
    .unwrap();
    let addr = format!("127.0.0.1:{port}");
    let mut rec = Child::start_ready(
        "reach-rec",
        &[
            "--out",
            out.to_str().unwrap(),
            "--namespace",
            &ns,
            "--scenario",
            scenario.to_str().unwrap(),
            "--live",
            &addr,
        ],
        &[],
    );
    let mut viewer = connect(port);
    let mut sim = reach_tests::start_workcell_sim(&ns, "30", &["--camera", "shm", "--rate", "100"]);
    let topics = ["/camera/image", "/camera/peaks", "/camera/calibration"];
    let channels = advertised(&mut viewer, &topics);
    for (topic, schema) in topics.iter().zip([
        "foxglove.RawImage",
        "foxglove.ImageAnnotations",
        "foxglove.CameraCalibration",
    ]) {
        assert_eq!(channels[*topic].1["schemaName"], schema, "{topic}");
        assert_eq!(channels[*topic].1["encoding"], "protobuf", "{topic}");
    }
    let subs = [
        (1, channels["/camera/image"].0),
        (2, channels["/camera/calibration"].0),
    ];
    subscribe(&mut viewer, &subs);
    let (mut images, mut calibrations) = (Vec::new(), 0usize);
    let start = Instant::now();
    while images.len() < 5 || calibrations < 1 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "live: {} images, {calibrations} calibrations",
            images.len()
        );
        let Some(data) = read_data(&mut viewer, &subs) else {
            continue;
        };
        if data.first() != Some(&1) {
            continue;
        }
        let sub = u32::from_le_bytes(data[1..5].try_into().unwrap());
        let log_ns = u64::from_le_bytes(data[5..13].try_into().unwrap());
        let payload = &data[13..];
        match sub {
            1 => {
                let image = foxglove::messages::RawImage::decode(payload).unwrap();
                assert_eq!((image.width, image.height, image.step), (640, 480, 640));
                assert_eq!(image.encoding, "mono8");
                assert_eq!(image.data.len(), 640 * 480);
                assert!(image.data.iter().any(|&p| p > 100), "a laser line");
                images.push(log_ns);
            }
            2 => {
                let c = foxglove::messages::CameraCalibration::decode(payload).unwrap();
                assert_eq!(
                    c.k,
                    vec![600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0]
                );
                calibrations += 1;
            }
            other => panic!("subscription {other} was never made"),
        }
    }
    println!("live: images at sim times {images:?} ns");
    // A slow viewer may lose messages of its own; consecutive ones it got
    // are whole multiples of the 100 ms grid apart.
    for w in images.windows(2) {
        let dt = w[1] - w[0];
        assert!(
            dt > 0 && dt.is_multiple_of(100_000_000),
            "live images {dt} ns apart"
        );
    }
    sim.signal(libc::SIGTERM);
    let _ = sim.wait_timeout(Duration::from_secs(10));
    assert!(rec.terminate_cleanly(), "reach-rec exits 0");
    let _ = std::fs::remove_file(&out);
    let _ = std::fs::remove_file(&scenario);
}
