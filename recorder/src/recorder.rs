//! The MCAP writer of reach-rec (architecture.md, reach-rec): one chunked,
//! zstd-compressed file, flushed at least once a second so a crash loses at
//! most the open chunk, finished with summary and indexes on stop. Log time
//! is the sample's (simulated) time, publish time its monotonic stamp.
//! Gaps in each stream's seq are counted and written to the file's metadata.

use crate::camera::{self, CapturedFrame, FrameTally};
use crate::encode::{self, JSON_CHANNELS, Projection};
use foxglove::Encode;
use foxglove::messages::{
    CameraCalibration, FrameTransform, ImageAnnotations, PointCloud, Quaternion, RawImage,
    SceneUpdate, Vector3,
};
use ipc_types::{ControlRecord, RobotState, ServoStatus, SimTruth, StripeSample, TwistCommand};
use mcap::records::MessageHeader;
use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Most points of the camera path the scene carries: the whole path, at a
/// density that halves as it grows, in bounded memory (a long recording
/// otherwise grows the recorder and every scene message without end).
pub const PATH_POINTS: usize = 2048;

/// Per-stream bookkeeping.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StreamStats {
    /// Messages recorded.
    pub count: u64,
    /// First seq seen.
    pub first_seq: u64,
    /// Last seq seen.
    pub last_seq: u64,
    /// Messages missing between first and last.
    pub gaps: u64,
}

impl StreamStats {
    /// Accounts one message; returns the gap before it (0 if none).
    pub fn see(&mut self, seq: u64) -> u64 {
        let gap = if self.count == 0 {
            self.first_seq = seq;
            0
        } else {
            seq.saturating_sub(self.last_seq + 1)
        };
        self.gaps += gap;
        self.count += 1;
        self.last_seq = seq;
        gap
    }
}

/// The streams, in the order of the services.
pub const STREAMS: [&str; 6] = [
    "stripe",
    "robot_state",
    "command",
    "status",
    "truth",
    "control_log",
];

/// Channel ids of one open file.
#[derive(Debug, Clone, Copy)]
struct Channels {
    json: [u16; JSON_CHANNELS.len()],
    control: u16,
    cloud: u16,
    tf: u16,
    scene: u16,
}

/// Channel ids of the camera's channels, once a frame has been recorded.
#[derive(Debug, Clone, Copy)]
struct CameraChannels {
    image: u16,
    peaks: u16,
    /// Only with a scenario (its nominal intrinsics).
    calibration: Option<u16>,
}

/// Recorded images waiting for reach-cam's stripe sample of the same frame
/// id, at most (a frame reach-cam rejected never gets one).
pub const AWAITING_PEAKS: usize = 64;

/// The camera's part of the recording: channels (added at the first
/// recorded frame, so a run without frames has none), the receive thread's
/// counts, and the images whose peaks are still to come.
#[derive(Debug, Default)]
struct CameraState {
    channels: Option<CameraChannels>,
    tally: Option<Arc<FrameTally>>,
    /// Frame ids of recorded images, oldest first, whose stripe sample has
    /// not been seen yet.
    awaiting: VecDeque<u64>,
    /// Images written.
    recorded: u64,
    /// Images annotated with their peaks.
    annotated: u64,
    /// Images whose frame id never came back as a stripe sample.
    unannotated: u64,
    /// The encoded image, reused.
    buffer: Vec<u8>,
}

/// What the recorder stores besides the streams.
#[derive(Debug, Clone, Default)]
pub struct RecordingInfo {
    /// The namespace recorded.
    pub namespace: String,
    /// The effective reachd config (TOML), for replay.
    pub reachd_config: Option<String>,
    /// reach-cam's config TOML (replay from frames).
    pub cam_config: Option<String>,
    /// The scenario (TOML), for the scene.
    pub scenario: Option<String>,
}

/// Uncompressed bytes per MCAP chunk at most.
pub const CHUNK_BYTES: u64 = 8 << 20;

/// Writes one recording (possibly rotated into numbered files).
pub struct Recorder {
    base: PathBuf,
    index: u32,
    max_bytes: Option<u64>,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: Channels,
    info: RecordingInfo,
    /// Per stream stats, indexed like [`STREAMS`].
    pub stats: [StreamStats; 6],
    last_flush: Instant,
    projection: Option<Projection>,
    scenario: Option<(reach_sim::scenario::Scenario, reach_sim::scenario::World)>,
    /// The camera's path for the 3D panel: at most [`PATH_POINTS`], every
    /// `path_interval_ns` (10 ms, doubled each time the path fills).
    path: Vec<nalgebra::Vector3<f64>>,
    last_path_ns: u64,
    path_interval_ns: u64,
    last_scene_ns: Option<u64>,
    last_static_ns: Option<u64>,
    last_stripe: Option<Box<StripeSample>>,
    files: Vec<PathBuf>,
    /// `--live`: every channel also served to Foxglove viewers.
    live: Option<crate::live::Live>,
    camera: CameraState,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("base", &self.base)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

fn numbered(base: &Path, index: u32) -> PathBuf {
    if index == 0 {
        return base.to_path_buf();
    }
    let stem = base
        .file_stem()
        .map_or_else(|| "run".into(), |s| s.to_string_lossy().into_owned());
    base.with_file_name(format!("{stem}.{index}.mcap"))
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

impl Recorder {
    /// Creates the first file and writes the recording's metadata.
    pub fn create(
        base: &Path,
        max_bytes: Option<u64>,
        info: RecordingInfo,
        live: Option<crate::live::Live>,
    ) -> anyhow::Result<Self> {
        let scenario = info
            .scenario
            .as_deref()
            .map(reach_sim::scenario::Scenario::from_toml)
            .transpose()
            .map_err(err)?
            .map(|s| s.world().map(|w| (s, w)))
            .transpose()
            .map_err(err)?;
        let projection = scenario.as_ref().map(|(s, w)| Projection {
            intrinsics: reach_core::camera::Intrinsics::from_array(s.camera.nominal_intrinsics),
            sheets: w
                .sheets
                .iter()
                .map(|s| reach_core::sheet::LightSheet {
                    normal: s.normal,
                    z0: s.z0,
                })
                .collect(),
        });
        let mut r = Self {
            base: base.to_path_buf(),
            index: 0,
            max_bytes,
            writer: None,
            channels: Channels {
                json: [0; JSON_CHANNELS.len()],
                control: 0,
                cloud: 0,
                tf: 0,
                scene: 0,
            },
            info,
            stats: [StreamStats::default(); 6],
            last_flush: Instant::now(),
            projection,
            scenario,
            path: Vec::with_capacity(PATH_POINTS + 1),
            last_path_ns: 0,
            path_interval_ns: 10_000_000,
            last_scene_ns: None,
            last_static_ns: None,
            last_stripe: None,
            files: Vec::new(),
            live,
            camera: CameraState::default(),
        };
        r.open()?;
        Ok(r)
    }

    /// The files written so far.
    #[must_use]
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    fn open(&mut self) -> anyhow::Result<()> {
        let path = numbered(&self.base, self.index);
        let file = File::create(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(1)
            // Chunks end at this size or at the flush every second. The
            // writer keeps one index entry (~350 B) per chunk for the file's
            // summary: 1 MiB chunks at the workcell's ~10 MB/s made ~10 a
            // second, and the recorder grew 3.7 MiB in 10 minutes by that
            // index alone; at 8 MiB about two a second.
            .chunk_size(Some(CHUNK_BYTES))
            .profile("")
            .library(concat!("reach-rec ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(err)?;
        // Every channel as (id, topic, encoding, schema): the file's, and
        // the same ones live.
        let mut added: Vec<(u16, &str, &str, foxglove::Schema)> = Vec::new();
        let mut json = [0u16; JSON_CHANNELS.len()];
        for (slot, c) in json.iter_mut().zip(JSON_CHANNELS) {
            let schema = w
                .add_schema(c.schema, "jsonschema", c.jsonschema().as_bytes())
                .map_err(err)?;
            *slot = w
                .add_channel(schema, c.topic, "json", &BTreeMap::new())
                .map_err(err)?;
            added.push((
                *slot,
                c.topic,
                "json",
                foxglove::Schema::new(c.schema, "jsonschema", c.jsonschema().into_bytes()),
            ));
        }
        let control = json[5];
        let mut add_proto = |w: &mut mcap::Writer<BufWriter<File>>,
                             schema: Option<foxglove::Schema>,
                             topic: &'static str|
         -> anyhow::Result<u16> {
            let s = schema.ok_or_else(|| anyhow::anyhow!("foxglove schema missing"))?;
            let id = w.add_schema(&s.name, &s.encoding, &s.data).map_err(err)?;
            let channel = w
                .add_channel(id, topic, "protobuf", &BTreeMap::new())
                .map_err(err)?;
            added.push((channel, topic, "protobuf", s));
            Ok(channel)
        };
        let cloud = add_proto(&mut w, PointCloud::get_schema(), "/sensor/stripe")?;
        let tf = add_proto(&mut w, FrameTransform::get_schema(), "/tf")?;
        let scene = add_proto(&mut w, SceneUpdate::get_schema(), "/scene")?;
        if let Some(live) = self.live.as_mut() {
            for (id, topic, encoding, schema) in added {
                live.mirror(id, topic, encoding, schema)?;
            }
        }
        let mut meta = BTreeMap::new();
        meta.insert("namespace".to_string(), self.info.namespace.clone());
        meta.insert(
            "layout_version".to_string(),
            ipc_types::LAYOUT_VERSION.to_string(),
        );
        meta.insert("file_index".to_string(), self.index.to_string());
        w.write_metadata(&mcap::records::Metadata {
            name: "reach.recording".into(),
            metadata: meta,
        })
        .map_err(err)?;
        if let Some(cfg) = &self.info.reachd_config {
            let m = BTreeMap::from([("toml".to_string(), cfg.clone())]);
            w.write_metadata(&mcap::records::Metadata {
                name: "reach.reachd_config".into(),
                metadata: m,
            })
            .map_err(err)?;
        }
        if let Some(cfg) = &self.info.cam_config {
            let m = BTreeMap::from([("toml".to_string(), cfg.clone())]);
            w.write_metadata(&mcap::records::Metadata {
                name: "reach.cam_config".into(),
                metadata: m,
            })
            .map_err(err)?;
        }
        if let Some(s) = &self.info.scenario {
            let m = BTreeMap::from([("toml".to_string(), s.clone())]);
            w.write_metadata(&mcap::records::Metadata {
                name: "reach.scenario".into(),
                metadata: m,
            })
            .map_err(err)?;
        }
        self.writer = Some(w);
        self.channels = Channels {
            json,
            control,
            cloud,
            tf,
            scene,
        };
        self.files.push(path);
        self.last_static_ns = None;
        if self.camera.channels.is_some() {
            // A rotated file carries the camera's channels from its start.
            self.camera.channels = Some(self.add_camera_channels()?);
        }
        Ok(())
    }

    /// Adds `/camera/image`, `/camera/peaks` and (with a scenario)
    /// `/camera/calibration` to the open file, and live.
    fn add_camera_channels(&mut self) -> anyhow::Result<CameraChannels> {
        let image = self.add_proto_channel(RawImage::get_schema(), "/camera/image")?;
        let peaks = self.add_proto_channel(ImageAnnotations::get_schema(), "/camera/peaks")?;
        let calibration = if self.scenario.is_some() {
            Some(self.add_proto_channel(CameraCalibration::get_schema(), "/camera/calibration")?)
        } else {
            None
        };
        Ok(CameraChannels {
            image,
            peaks,
            calibration,
        })
    }

    fn add_proto_channel(
        &mut self,
        schema: Option<foxglove::Schema>,
        topic: &'static str,
    ) -> anyhow::Result<u16> {
        let s = schema.ok_or_else(|| anyhow::anyhow!("foxglove schema missing"))?;
        let Some(w) = self.writer.as_mut() else {
            anyhow::bail!("no open file for {topic}");
        };
        let id = w.add_schema(&s.name, &s.encoding, &s.data).map_err(err)?;
        let channel = w
            .add_channel(id, topic, "protobuf", &BTreeMap::new())
            .map_err(err)?;
        if let Some(live) = self.live.as_mut() {
            live.mirror(channel, topic, "protobuf", s)?;
        }
        Ok(channel)
    }

    /// The receive thread's counts of `{ns}/frame`, for the file's totals.
    pub fn set_frame_tally(&mut self, tally: Arc<FrameTally>) {
        self.camera.tally = Some(tally);
    }

    /// Records a camera frame as `/camera/image` (and `/camera/calibration`);
    /// its peaks follow when reach-cam's sample for it arrives. The frame's
    /// pixel buffer is lent to the encoder and handed back.
    pub fn image(&mut self, frame: &mut CapturedFrame) -> anyhow::Result<()> {
        let channels = if let Some(c) = self.camera.channels {
            c
        } else {
            let c = self.add_camera_channels()?;
            self.camera.channels = Some(c);
            c
        };
        let header = frame.info.header;
        let (log, publish) = (header.sim_time_ns, header.stamp_ns);
        let mut buf = std::mem::take(&mut self.camera.buffer);
        camera::raw_image(frame, &mut buf);
        let written = self.write(channels.image, frame.info.frame_id, log, publish, &buf);
        self.camera.buffer = buf;
        written?;
        if let (Some(id), Some((s, _))) = (channels.calibration, &self.scenario) {
            let calibration = camera::calibration(s.camera.nominal_intrinsics, &frame.info);
            self.write(id, frame.info.frame_id, log, publish, &calibration)?;
        }
        self.camera.recorded += 1;
        if self.camera.awaiting.len() >= AWAITING_PEAKS {
            self.camera.awaiting.pop_front();
            self.camera.unannotated += 1;
        }
        self.camera.awaiting.push_back(frame.info.frame_id);
        Ok(())
    }

    /// Writes `/camera/peaks` if `s` is the sample of a recorded image.
    /// Samples arrive in frame order, and after their frame (the receive
    /// thread takes the frames first), so an image older than `s` that is
    /// still waiting never gets its peaks.
    fn peaks(&mut self, s: &StripeSample) -> anyhow::Result<()> {
        let Some(channels) = self.camera.channels else {
            return Ok(());
        };
        let seq = s.header.seq;
        while self.camera.awaiting.front().is_some_and(|&id| id < seq) {
            self.camera.awaiting.pop_front();
            self.camera.unannotated += 1;
        }
        if self.camera.awaiting.front() == Some(&seq) {
            self.camera.awaiting.pop_front();
            let data = camera::peak_annotations(s);
            self.write(
                channels.peaks,
                seq,
                s.header.sim_time_ns,
                s.header.stamp_ns,
                &data,
            )?;
            self.camera.annotated += 1;
        }
        Ok(())
    }

    fn write(
        &mut self,
        channel: u16,
        seq: u64,
        log_ns: u64,
        publish_ns: u64,
        data: &[u8],
    ) -> anyhow::Result<()> {
        let Some(w) = self.writer.as_mut() else {
            return Ok(());
        };
        let header = MessageHeader {
            channel_id: channel,
            sequence: seq as u32,
            log_time: log_ns,
            publish_time: publish_ns,
        };
        if let Some(live) = &self.live {
            live.log(channel, data, log_ns);
        }
        w.write_to_known_channel(&header, data).map_err(err)
    }

    fn stream(&mut self, index: usize, seq: u64) {
        let gap = self.stats[index].see(seq);
        if gap > 0 {
            tracing::warn!(
                stream = STREAMS[index],
                missing = gap,
                before_seq = seq,
                "gap in stream"
            );
        }
    }

    /// Records a stripe sample.
    pub fn stripe(&mut self, s: &StripeSample) -> anyhow::Result<()> {
        self.stream(0, s.header.seq);
        let (log, publish) = (s.header.sim_time_ns, s.header.stamp_ns);
        self.write(
            self.channels.json[4],
            s.header.seq,
            log,
            publish,
            &encode::stripe_meta_json(s),
        )?;
        self.write(
            self.channels.cloud,
            s.header.seq,
            log,
            publish,
            &encode::stripe_cloud(s),
        )?;
        match &mut self.last_stripe {
            Some(b) => **b = *s,
            None => self.last_stripe = Some(Box::new(*s)),
        }
        self.peaks(s)
    }

    /// Records a robot state.
    pub fn robot(&mut self, r: &RobotState) -> anyhow::Result<()> {
        self.stream(1, r.header.seq);
        self.write(
            self.channels.json[3],
            r.header.seq,
            r.header.sim_time_ns,
            r.header.stamp_ns,
            &encode::robot_json(r),
        )
    }

    /// Records a command.
    pub fn command(&mut self, c: &TwistCommand) -> anyhow::Result<()> {
        self.stream(2, c.header.seq);
        self.write(
            self.channels.json[2],
            c.header.seq,
            c.header.sim_time_ns,
            c.header.stamp_ns,
            &encode::command_json(c),
        )
    }

    /// Records a status.
    pub fn status(&mut self, s: &ServoStatus) -> anyhow::Result<()> {
        self.stream(3, s.header.seq);
        self.write(
            self.channels.json[1],
            s.header.seq,
            s.header.sim_time_ns,
            s.header.stamp_ns,
            &encode::status_json(s),
        )
    }

    /// Records a control request reachd applied, as `/servo/control`.
    pub fn control(&mut self, r: &ControlRecord) -> anyhow::Result<()> {
        self.stream(5, r.header.seq);
        self.write(
            self.channels.control,
            r.header.seq,
            r.header.sim_time_ns,
            r.header.stamp_ns,
            &encode::control_json(r),
        )
    }

    /// Records ground truth, `/tf` and (decimated) `/scene`.
    pub fn truth(&mut self, t: &SimTruth) -> anyhow::Result<()> {
        self.stream(4, t.header.seq);
        let (log, publish) = (t.header.sim_time_ns, t.header.stamp_ns);
        self.write(
            self.channels.json[0],
            t.header.seq,
            log,
            publish,
            &encode::truth_json(t),
        )?;
        let tf = |child: &str, pose: &ipc_types::Pose| {
            let q = pose.orientation_wxyz;
            let p = pose.position_m;
            let msg = FrameTransform {
                timestamp: Some(encode::timestamp(log)),
                parent_frame_id: "world".into(),
                child_frame_id: child.into(),
                translation: Some(Vector3 {
                    x: p[0],
                    y: p[1],
                    z: p[2],
                }),
                rotation: Some(Quaternion {
                    x: q[1],
                    y: q[2],
                    z: q[3],
                    w: q[0],
                }),
            };
            let mut buf = Vec::with_capacity(128);
            let _ = msg.encode(&mut buf);
            buf
        };
        let camera = tf("camera", &t.camera_in_world);
        self.write(self.channels.tf, t.header.seq, log, publish, &camera)?;
        let position = nalgebra::Vector3::from(t.camera_in_world.position_m);
        if self.path.is_empty() || log.saturating_sub(self.last_path_ns) >= self.path_interval_ns {
            if self.path.len() >= PATH_POINTS {
                // Keep the whole path in bounded memory: halve its density.
                let mut i = 0;
                self.path.retain(|_| {
                    i += 1;
                    i % 2 == 1
                });
                self.path_interval_ns *= 2;
            }
            self.path.push(position);
            self.last_path_ns = log;
        }
        if self
            .last_static_ns
            .is_none_or(|s| log.saturating_sub(s) >= 5_000_000_000)
        {
            let goal = tf("camera_goal", &t.goal_in_world);
            self.write(self.channels.tf, t.header.seq, log, publish, &goal)?;
            if let Some((s, w)) = &self.scenario {
                let mut buf = Vec::new();
                let _ = crate::scene::static_scene(s, w, log).encode(&mut buf);
                self.write(self.channels.scene, t.header.seq, log, publish, &buf)?;
            }
            self.last_static_ns = Some(log);
        }
        if self
            .last_scene_ns
            .is_none_or(|s| log.saturating_sub(s) >= 100_000_000)
        {
            // The object (a moving part's faces are drawn in its frame) and
            // the goal fixed to it, at the scene's rate.
            let object = tf("object", &t.goal_in_world);
            self.write(self.channels.tf, t.header.seq, log, publish, &object)?;
            let goal = tf("camera_goal", &t.goal_in_world);
            self.write(self.channels.tf, t.header.seq, log, publish, &goal)?;
            let stripe = self.stripe_points();
            let mut buf = Vec::new();
            let _ = crate::scene::dynamic_scene(&stripe, &self.path, log).encode(&mut buf);
            self.write(self.channels.scene, t.header.seq, log, publish, &buf)?;
            self.last_scene_ns = Some(log);
        }
        Ok(())
    }

    fn stripe_points(&self) -> Vec<Vec<nalgebra::Vector3<f64>>> {
        let (Some(s), Some(p)) = (&self.last_stripe, &self.projection) else {
            return Vec::new();
        };
        s.sheets
            .iter()
            .take(s.sheet_count as usize)
            .enumerate()
            .map(|(i, profile)| {
                profile
                    .points()
                    .unwrap_or(&[])
                    .iter()
                    .filter_map(|pt| {
                        let m = p.intrinsics.pixel_to_normalised(nalgebra::Vector2::new(
                            f64::from(pt.u),
                            f64::from(pt.v),
                        ));
                        p.sheets.get(i)?.reverse_project(m.x, m.y, 1e3).ok()
                    })
                    .collect()
            })
            .collect()
    }

    /// Flushes (closing the open chunk) if a second has passed; rotates if the file is full.
    pub fn maintain(&mut self) -> anyhow::Result<()> {
        if self.last_flush.elapsed() >= Duration::from_secs(1) {
            if let Some(w) = self.writer.as_mut() {
                w.flush().map_err(err)?;
            }
            self.last_flush = Instant::now();
            if let (Some(max), Some(path)) = (self.max_bytes, self.files.last())
                && std::fs::metadata(path).map_or(0, |m| m.len()) >= max
            {
                self.finish_file()?;
                self.index += 1;
                self.open()?;
            }
        }
        Ok(())
    }

    fn totals(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        for (name, s) in STREAMS.iter().zip(&self.stats) {
            m.insert(format!("{name}.count"), s.count.to_string());
            m.insert(format!("{name}.first_seq"), s.first_seq.to_string());
            m.insert(format!("{name}.last_seq"), s.last_seq.to_string());
            m.insert(format!("{name}.gaps"), s.gaps.to_string());
        }
        // Only a namespace with frames has a camera's totals: a peaks run's
        // file is as it was before frames existed.
        if let Some(t) = self
            .camera
            .tally
            .as_ref()
            .filter(|t| t.seen.load(std::sync::atomic::Ordering::Relaxed) > 0)
        {
            for (name, n) in t.entries() {
                m.insert(format!("frame.{name}"), n.to_string());
            }
            let c = &self.camera;
            m.insert("frame.recorded".into(), c.recorded.to_string());
            m.insert("frame.annotated".into(), c.annotated.to_string());
            // Images still waiting at the end never got their peaks either.
            let unannotated = c.unannotated + c.awaiting.len() as u64;
            m.insert("frame.unannotated".into(), unannotated.to_string());
        }
        m
    }

    fn finish_file(&mut self) -> anyhow::Result<()> {
        let totals = self.totals();
        if let Some(mut w) = self.writer.take() {
            w.write_metadata(&mcap::records::Metadata {
                name: "reach.totals".into(),
                metadata: totals,
            })
            .map_err(err)?;
            w.finish().map_err(err)?;
        }
        Ok(())
    }

    /// Writes the totals and the summary; the file then reads with an indexed reader.
    pub fn finish(mut self) -> anyhow::Result<[StreamStats; 6]> {
        self.finish_file()?;
        Ok(self.stats)
    }
}
