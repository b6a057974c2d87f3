//! What each reach stream looks like in the recording (architecture.md,
//! reach-rec channels): JSON with a jsonschema for the plotted streams
//! (reach-wire's documents, one definition for the document and its
//! schema), `foxglove.PointCloud` for the laser profile (binary, lossless,
//! shown in the 3D panel), `foxglove.FrameTransform` for `/tf`. The decoders
//! read back exactly what the encoders wrote, through the same documents;
//! replay depends on that.

use foxglove::Encode;
use foxglove::messages::{
    PackedElementField, PointCloud, Timestamp, packed_element_field::NumericType,
};
use ipc_types::{
    COMMAND_HALT, MAX_POINTS, MAX_SHEETS, RobotState, StripePoint, StripeSample, TwistCommand,
};
use reach_core::camera::Intrinsics;
use reach_core::sheet::LightSheet;
pub use reach_wire::channels::{
    COMMAND, CONTROL, JSON_CHANNELS, JsonChannel, ROBOT, STATUS, STRIPE_META, TRUTH, command_json,
    control_json, robot_json, seconds, status_json, stripe_meta_json, truth_json,
};

/// A foxglove timestamp.
#[must_use]
pub fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

/// Bytes per point in the `/sensor/stripe` point cloud.
pub const POINT_STRIDE: usize = 13;

/// `/sensor/stripe` as a `foxglove.PointCloud` in the camera frame, one
/// element per profile point: u, v (float32, pixels), intensity (float32),
/// the sheet index (uint8). Lossless, every point up to the capacity; the
/// stripe in 3D is drawn from it in `/scene`.
#[must_use]
pub fn stripe_cloud(s: &StripeSample) -> Vec<u8> {
    let mut data = Vec::with_capacity(POINT_STRIDE * 1200);
    for (sheet, profile) in s.sheets.iter().enumerate().take(MAX_SHEETS) {
        let n = (profile.point_count as usize).min(MAX_POINTS);
        for p in &profile.points[..n] {
            data.extend_from_slice(&p.u.to_le_bytes());
            data.extend_from_slice(&p.v.to_le_bytes());
            data.extend_from_slice(&p.intensity.to_le_bytes());
            data.push(sheet as u8);
        }
    }
    let field = |name: &str, offset: u32, ty: NumericType| PackedElementField {
        name: name.into(),
        offset,
        r#type: ty as i32,
    };
    let cloud = PointCloud {
        timestamp: Some(timestamp(s.header.sim_time_ns)),
        frame_id: "camera".into(),
        pose: Some(crate::scene::identity()),
        point_stride: POINT_STRIDE as u32,
        fields: vec![
            field("u", 0, NumericType::Float32),
            field("v", 4, NumericType::Float32),
            field("intensity", 8, NumericType::Float32),
            field("sheet", 12, NumericType::Uint8),
        ],
        data: data.into(),
    };
    let mut buf = Vec::with_capacity(cloud.encoded_len().unwrap_or(0));
    let _ = cloud.encode(&mut buf);
    buf
}

/// What reverse projection the 3D stripe in `/scene` uses.
#[derive(Debug, Clone)]
pub struct Projection {
    /// Intrinsics the daemon is told.
    pub intrinsics: Intrinsics,
    /// The head's sheets.
    pub sheets: Vec<LightSheet>,
}

/// Why a recorded message could not be decoded.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct DecodeError(pub String);

/// Rebuilds a `StripeSample` from its meta JSON and point cloud.
pub fn decode_stripe(meta: &[u8], cloud: &[u8]) -> Result<StripeSample, DecodeError> {
    use foxglove::Decode;
    let m: reach_wire::channels::StripeMeta =
        serde_json::from_slice(meta).map_err(|e| DecodeError(e.to_string()))?;
    let cloud = PointCloud::decode(cloud).map_err(|e| DecodeError(e.to_string()))?;
    let mut s = StripeSample::default();
    s.header.seq = m.seq;
    s.header.stamp_ns = m.stamp_ns;
    s.header.sim_time_ns = m.sim_time_ns;
    s.header.layout_version = m.layout_version;
    s.sheet_count = m.sheet_count;
    for (i, c) in m.point_counts.iter().enumerate().take(MAX_SHEETS) {
        s.sheets[i].sheet_id = i as u32;
        s.sheets[i].point_count = *c;
    }
    let mut filled = [0usize; MAX_SHEETS];
    for chunk in cloud.data.chunks_exact(POINT_STRIDE) {
        let sheet = chunk[12] as usize;
        if sheet >= MAX_SHEETS || filled[sheet] >= MAX_POINTS {
            return Err(DecodeError("point cloud does not match its meta".into()));
        }
        let f4 = |o: usize| f32::from_le_bytes(chunk[o..o + 4].try_into().unwrap_or([0; 4]));
        s.sheets[sheet].points[filled[sheet]] = StripePoint {
            u: f4(0),
            v: f4(4),
            intensity: f4(8),
            flags: 0,
        };
        filled[sheet] += 1;
    }
    Ok(s)
}

/// Rebuilds a `RobotState` from its JSON.
pub fn decode_robot(bytes: &[u8]) -> Result<RobotState, DecodeError> {
    serde_json::from_slice::<reach_wire::channels::Robot>(bytes)
        .map(|r| r.to_state())
        .map_err(|e| DecodeError(e.to_string()))
}

/// The parts of a recorded command replay compares.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedCommand {
    /// The command's seq.
    pub seq: u64,
    /// The stripe sample it answered.
    pub source_seq: u64,
    /// The robot state paired with it.
    pub source_robot_seq: u64,
    /// v.
    pub v: [f64; 3],
    /// ω.
    pub w: [f64; 3],
    /// Halt flag.
    pub halt: bool,
    /// A safety rule replaced the servo's output.
    pub safety_override: bool,
    /// The daemon's `ServoState` after the tick (u32).
    pub state: u32,
}

/// Reads a recorded command.
pub fn decode_command(bytes: &[u8]) -> Result<RecordedCommand, DecodeError> {
    let c: reach_wire::channels::Command =
        serde_json::from_slice(bytes).map_err(|e| DecodeError(e.to_string()))?;
    Ok(RecordedCommand {
        seq: c.seq,
        source_seq: c.source_seq,
        source_robot_seq: c.source_robot_seq,
        v: c.v,
        w: c.w,
        halt: c.halt,
        safety_override: c.safety_override,
        state: c.state,
    })
}

/// Whether a command's flags say halt (for symmetry with the decoder).
#[must_use]
pub const fn halt_flag(c: &TwistCommand) -> bool {
    c.flags & COMMAND_HALT != 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stripe_sample_comes_back_from_its_meta_and_cloud() {
        let mut s = Box::<StripeSample>::default();
        s.header.seq = 41;
        s.header.stamp_ns = 5_000_000_123;
        s.header.sim_time_ns = 2_500_000_000;
        s.header.layout_version = ipc_types::LAYOUT_VERSION;
        s.sheet_count = 2;
        s.sheets[0].point_count = 3;
        s.sheets[1].point_count = 1;
        for (i, p) in s.sheets[0].points[..3].iter_mut().enumerate() {
            *p = StripePoint {
                u: 10.5 + i as f32,
                v: 200.25,
                intensity: 0.75,
                flags: 0,
            };
        }
        s.sheets[1].points[0] = StripePoint {
            u: 320.0,
            v: -1.5,
            intensity: 1.0,
            flags: 0,
        };
        s.sheets[1].sheet_id = 1;
        let back = decode_stripe(&stripe_meta_json(&s), &stripe_cloud(&s)).unwrap();
        assert_eq!(back.header, s.header);
        assert_eq!(back.sheet_count, 2);
        for k in 0..2 {
            let n = s.sheets[k].point_count as usize;
            assert_eq!(back.sheets[k].point_count as usize, n);
            assert_eq!(back.sheets[k].points[..n], s.sheets[k].points[..n]);
        }
    }

    #[test]
    fn a_command_comes_back_as_replay_compares_it() {
        let mut c = TwistCommand::default();
        c.header.seq = 9;
        c.source_seq = 8;
        c.source_robot_seq = 7;
        c.twist_in_camera.linear_m_s = [0.1, -0.2, 0.3];
        c.twist_in_camera.angular_rad_s = [0.0, 0.5, f64::NAN];
        c.flags = COMMAND_HALT | ipc_types::COMMAND_SAFETY_OVERRIDE;
        c.state = 5;
        let back = decode_command(&command_json(&c)).unwrap();
        assert_eq!(
            (back.seq, back.source_seq, back.source_robot_seq),
            (9, 8, 7)
        );
        assert_eq!(back.v, [0.1, -0.2, 0.3]);
        assert!(back.w[2].is_nan());
        assert!(back.halt && back.safety_override && halt_flag(&c));
        assert_eq!(back.state, 5);
    }

    #[test]
    fn an_old_command_without_the_newer_fields_still_reads() {
        let old = br#"{"seq":1,"source_seq":1,"source_robot_seq":1,"v":[0,0,0],"w":[0,0,0],"halt":false,"t":0,"stamp_ns":0,"source_stamp_ns":0}"#;
        let c = decode_command(old).unwrap();
        assert!(!c.safety_override);
        assert_eq!(c.state, 0);
    }
}
