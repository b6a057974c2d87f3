//! rmw_zenoh (`node.middleware = "zenoh"`): reach-ros as an rmw_zenoh_cpp
//! node sees it, on a Zenoh session ([`reach_ros::rmw_zenoh`] has the wire
//! format). Every endpoint announces itself with its liveliness token (so
//! `ros2 node list` and `ros2 topic info` show it) and stamps each sample,
//! query and reply with its attachment.
//!
//! - Twists and status: plain Zenoh publishers (VOLATILE needs nothing
//!   more), congestion control DROP as rmw_zenoh's KEEP_LAST publishers.
//! - `/tf`: a subscriber. `/tf_static` (TRANSIENT_LOCAL): a subscriber,
//!   and, for each TRANSIENT_LOCAL publisher that announces its cache
//!   (`<key>/@adv/pub/…` liveliness tokens, zenoh-ext's advanced publisher
//!   as rmw_zenoh declares it), one query of that cache, which replies on
//!   the topic's key: the late-joiner's history, as a DDS TRANSIENT_LOCAL
//!   reader gets it.
//! - `/reach/{arm,disarm,teach}`: complete queryables (rmw_zenoh's clients
//!   query ALL_COMPLETE); each reply carries the request's sequence number
//!   and the client's GID.
//! - Servo's services: queries with the request's sequence number; the
//!   reply whose attachment carries it is the answer.

use crate::{IDLE, Outlet, ServoCalls, TfInlet, TriggerServers};
use anyhow::anyhow;
use ipc_types::ControlKind;
use reach_ros::config::{Reliability, RosConfig};
use reach_ros::msg::{
    self, ServoCommandTypeRequest, ServoCommandTypeResponse, SetBoolRequest, SetBoolResponse,
    TfMessage, TriggerRequest, TriggerResponse, TwistStamped,
};
use reach_ros::rmw_zenoh::{self as wire, Attachment, EntityKind, Interface, NodeInfo, Qos};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::time::Duration;
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::{ConsolidationMode, Query, QueryTarget, Queryable, ReplyKeyExpr};
use zenoh::sample::{Sample, SampleKind};

/// How many TF messages wait for the TF thread (a full queue drops the
/// newest, counted as undecodable with the reason).
const TF_QUEUE: usize = 1024;

/// CLOCK_REALTIME now, ns (attachments' source time).
fn now_ns() -> i64 {
    crate::realtime_ns()
}

/// An endpoint's announcement and its GID.
struct Endpoint {
    _token: LivelinessToken,
    gid: [u8; 16],
}

/// The session, the node's announcement and every endpoint.
pub struct Zenoh {
    session: zenoh::Session,
    node_token: LivelinessToken,
    outlet: Option<ZenohOutlet>,
    tf: Option<ZenohTf>,
    servers: Option<ZenohServers>,
    servo: Option<ZenohServo>,
}

/// Declares what reach-ros's node has, numbering entities as rmw_zenoh
/// does (the node 0, its endpoints from 1).
struct Declarer<'a> {
    session: &'a zenoh::Session,
    node: NodeInfo,
    domain: u16,
    next_id: u32,
}

impl Declarer<'_> {
    fn endpoint(
        &mut self,
        kind: EntityKind,
        name: &str,
        interface: &Interface,
        qos: &Qos,
    ) -> anyhow::Result<Endpoint> {
        self.next_id += 1;
        let token = self
            .node
            .endpoint_token(self.next_id, kind, name, interface, qos);
        let gid = wire::gid(&token);
        let t = self
            .session
            .liveliness()
            .declare_token(token.clone())
            .wait()
            .map_err(|e| anyhow!("liveliness token {token}: {e}"))?;
        Ok(Endpoint { _token: t, gid })
    }

    fn key(&self, name: &str, interface: &Interface) -> String {
        wire::data_key(self.domain, name, interface)
    }
}

/// Opens the session and declares the node and its endpoints.
pub fn open(config: &RosConfig) -> anyhow::Result<Zenoh> {
    let session = config
        .zenoh
        .open()
        .map_err(|e| anyhow!("rmw_zenoh: {e} (is the Zenoh router up? [zenoh] connect)"))?;
    let node = NodeInfo {
        domain: config.node.domain_id,
        zid: session.zid().to_string(),
        node_id: 0,
        enclave: "/".into(),
        namespace: config.node.ros_namespace.clone(),
        name: config.node.name.clone(),
    };
    let node_token = session
        .liveliness()
        .declare_token(node.node_token())
        .wait()
        .map_err(|e| anyhow!("node liveliness token: {e}"))?;
    let mut d = Declarer {
        session: &session,
        node,
        domain: config.node.domain_id,
        next_id: 0,
    };
    let depth = config.qos.depth;
    let volatile = |depth| Qos {
        reliable: true,
        transient_local: false,
        depth,
    };
    let t = &config.topics;
    let publisher = |d: &mut Declarer, name: &str, i: &Interface, q: Qos| {
        let endpoint = d.endpoint(EntityKind::Publisher, name, i, &q)?;
        let key = d.key(name, i);
        let p = session
            .declare_publisher(key.clone())
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow!("publisher {key}: {e}"))?;
        anyhow::Ok(Stamped {
            publisher: p,
            gid: endpoint.gid,
            seq: AtomicI64::new(0),
            _endpoint: endpoint,
        })
    };
    let twist = publisher(&mut d, &t.twist, &wire::TWIST_STAMPED, volatile(depth))?;
    let status = if config.services.status {
        Some(publisher(
            &mut d,
            &t.status,
            &wire::DIAGNOSTIC_STATUS,
            volatile(1),
        )?)
    } else {
        None
    };
    let tf = ZenohTf::open(&mut d, config)?;
    let servers = ZenohServers::open(&mut d, config)?;
    let servo = if config.servo.integration {
        Some(ZenohServo::open(&mut d, config)?)
    } else {
        None
    };
    Ok(Zenoh {
        node_token,
        outlet: Some(ZenohOutlet { twist, status }),
        tf: Some(tf),
        servers: Some(servers),
        servo,
        session,
    })
}

impl Zenoh {
    pub fn outlet(&mut self) -> ZenohOutlet {
        self.outlet.take().expect("taken once")
    }

    pub fn tf(&mut self) -> ZenohTf {
        self.tf.take().expect("taken once")
    }

    pub fn servers(&mut self) -> ZenohServers {
        self.servers.take().expect("taken once")
    }

    pub fn servo(&mut self) -> Option<ZenohServo> {
        self.servo.take()
    }

    /// Withdraws every announcement and closes the session.
    pub fn close(self) {
        let Self {
            session,
            node_token,
            ..
        } = self;
        drop(node_token);
        if let Err(e) = session.close().wait() {
            tracing::warn!("closing the Zenoh session: {e}");
        }
    }
}

/// A publisher with its sequence numbers and GID.
struct Stamped {
    publisher: Publisher<'static>,
    gid: [u8; 16],
    seq: AtomicI64,
    _endpoint: Endpoint,
}

impl Stamped {
    fn put<T: serde::Serialize>(&self, m: &T) -> Result<(), String> {
        let payload = wire::encode(m)?;
        let attachment = Attachment {
            sequence: self.seq.fetch_add(1, Ordering::Relaxed) + 1,
            source_time_ns: now_ns(),
            gid: self.gid,
        };
        self.publisher
            .put(payload)
            .attachment(attachment.encode().to_vec())
            .wait()
            .map_err(|e| e.to_string())
    }
}

/// The twist and status publishers.
pub struct ZenohOutlet {
    twist: Stamped,
    status: Option<Stamped>,
}

impl Outlet for ZenohOutlet {
    fn twist(&self, m: TwistStamped) -> Result<(), String> {
        self.twist.put(&m)
    }

    fn status(&self, m: msg::DiagnosticStatus) -> Result<(), String> {
        self.status.as_ref().map_or(Ok(()), |s| s.put(&m))
    }

    fn has_status(&self) -> bool {
        self.status.is_some()
    }
}

/// What the Zenoh callbacks hand the TF thread.
enum TfIn {
    /// A sample's payload; whether it came for `/tf_static`.
    Sample(Vec<u8>, bool),
    /// A TRANSIENT_LOCAL publisher of `/tf_static` announced its cache.
    Cache(String),
}

/// `/tf` and `/tf_static`.
pub struct ZenohTf {
    rx: Receiver<TfIn>,
    tx: SyncSender<TfIn>,
    session: zenoh::Session,
    depth: usize,
    dropped: Arc<AtomicU64>,
    reported_dropped: u64,
    _tf: (Subscriber<()>, Endpoint),
    _tf_static: (Subscriber<()>, Endpoint),
    _caches: Subscriber<()>,
}

/// Hands a sample to the TF thread; a full queue drops it, counted.
fn forward_sample(tx: &SyncSender<TfIn>, dropped: &AtomicU64, sample: &Sample, is_static: bool) {
    if sample.kind() != SampleKind::Put {
        return;
    }
    let m = TfIn::Sample(sample.payload().to_bytes().into_owned(), is_static);
    if let Err(TrySendError::Full(_)) = tx.try_send(m) {
        dropped.fetch_add(1, Ordering::Relaxed);
    }
}

impl ZenohTf {
    fn open(d: &mut Declarer, config: &RosConfig) -> anyhow::Result<Self> {
        let (tx, rx) = std::sync::mpsc::sync_channel(TF_QUEUE);
        let dropped = Arc::new(AtomicU64::new(0));
        let depth = config.qos.depth.max(100);
        let tf_reliable = config.qos.tf_reliability == Reliability::Reliable;
        let mut subscribe = |name: &str, transient_local: bool| {
            // rmw_zenoh advertises the reliability in the token; the
            // subscription itself takes whatever the publisher sends.
            let q = Qos {
                reliable: transient_local || tf_reliable,
                transient_local,
                depth,
            };
            let endpoint = d.endpoint(EntityKind::Subscription, name, &wire::TF_MESSAGE, &q)?;
            let key = d.key(name, &wire::TF_MESSAGE);
            let (tx, dropped) = (tx.clone(), Arc::clone(&dropped));
            let s = d
                .session
                .declare_subscriber(key.clone())
                .callback(move |sample| forward_sample(&tx, &dropped, &sample, transient_local))
                .wait()
                .map_err(|e| anyhow!("subscriber {key}: {e}"))?;
            anyhow::Ok((s, endpoint))
        };
        let tf = subscribe(&config.topics.tf, false)?;
        let tf_static = subscribe(&config.topics.tf_static, true)?;
        // The caches of /tf_static's TRANSIENT_LOCAL publishers: first every
        // cache up now at once (as rmw_zenoh's TRANSIENT_LOCAL subscriber
        // asks at start, which also reaches a cache that announces no
        // liveliness token), then each publisher that announces one, now
        // (history) and later. A transform heard twice is stored twice: the
        // tree keeps one.
        let static_key = d.key(&config.topics.tf_static, &wire::TF_MESSAGE);
        let caches_key = format!("{static_key}/@adv/pub/**");
        let cache_tx = tx.clone();
        let caches = d
            .session
            .liveliness()
            .declare_subscriber(caches_key.clone())
            .history(true)
            .callback(move |token| {
                if token.kind() == SampleKind::Put {
                    let _ = cache_tx.try_send(TfIn::Cache(token.key_expr().to_string()));
                }
            })
            .wait()
            .map_err(|e| anyhow!("liveliness subscriber {caches_key}: {e}"))?;
        let this = Self {
            rx,
            tx,
            session: d.session.clone(),
            depth,
            dropped,
            reported_dropped: 0,
            _tf: tf,
            _tf_static: tf_static,
            _caches: caches,
        };
        this.query_cache(&format!("{static_key}/@adv/**"));
        Ok(this)
    }

    /// Asks the TRANSIENT_LOCAL publisher caches under `cache` (one
    /// publisher's, or every one on the topic) for their history; the
    /// replies (on the topic's key) arrive as `/tf_static` samples.
    fn query_cache(&self, cache: &str) {
        let (tx, dropped) = (self.tx.clone(), Arc::clone(&self.dropped));
        let selector = format!("{cache}?_max={}", self.depth);
        let r = self
            .session
            .get(selector.as_str())
            .accept_replies(ReplyKeyExpr::Any)
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(10))
            .callback(move |reply| {
                if let Ok(sample) = reply.result() {
                    forward_sample(&tx, &dropped, sample, true);
                }
            })
            .wait();
        if let Err(e) = r {
            tracing::warn!("querying the /tf_static cache {cache}: {e}");
        }
    }
}

impl TfInlet for ZenohTf {
    fn next(
        &mut self,
        timeout: Duration,
        each: &mut dyn FnMut(Result<TfMessage, String>, bool),
    ) -> std::io::Result<()> {
        let mut handle = |m: TfIn, this: &Self| match m {
            TfIn::Sample(payload, is_static) => each(wire::decode(&payload), is_static),
            TfIn::Cache(key) => this.query_cache(&key),
        };
        match self.rx.recv_timeout(timeout) {
            Ok(m) => handle(m, self),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                return Err(std::io::Error::other("the Zenoh session closed"));
            }
        }
        while let Ok(m) = self.rx.try_recv() {
            handle(m, self);
        }
        let dropped = self.dropped.load(Ordering::Relaxed);
        for _ in self.reported_dropped..dropped {
            each(
                Err(format!(
                    "{TF_QUEUE} TF messages were waiting: one was dropped"
                )),
                false,
            );
        }
        self.reported_dropped = dropped;
        Ok(())
    }
}

/// `/reach/{arm,disarm,teach}` as complete queryables.
pub struct ZenohServers {
    rx: Receiver<(ControlKind, Query)>,
    _servers: Vec<(Queryable<()>, Endpoint)>,
}

impl ZenohServers {
    fn open(d: &mut Declarer, config: &RosConfig) -> anyhow::Result<Self> {
        let (tx, rx) = std::sync::mpsc::sync_channel(16);
        let mut servers = Vec::new();
        if config.services.control {
            let node = crate::node_name(config);
            for (kind, leaf) in crate::CONTROL_SERVICES {
                let name = format!("{}/{leaf}", node.trim_end_matches('/'));
                let q = Qos {
                    reliable: true,
                    transient_local: false,
                    depth: 10,
                };
                let endpoint = d.endpoint(EntityKind::Service, &name, &wire::TRIGGER, &q)?;
                let key = d.key(&name, &wire::TRIGGER);
                let tx = tx.clone();
                let s = d
                    .session
                    .declare_queryable(key.clone())
                    .complete(true)
                    .callback(move |query| {
                        if tx.try_send((kind, query)).is_err() {
                            tracing::warn!("a {kind:?} request came while 16 waited: not taken");
                        }
                    })
                    .wait()
                    .map_err(|e| anyhow!("queryable {key}: {e}"))?;
                servers.push((s, endpoint));
            }
        }
        Ok(Self {
            rx,
            _servers: servers,
        })
    }
}

impl TriggerServers for ZenohServers {
    type Id = (Query, Attachment);

    fn next(&mut self, timeout: Duration) -> Option<(ControlKind, Self::Id)> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let wait = deadline.saturating_duration_since(std::time::Instant::now());
            let (kind, query) = self.rx.recv_timeout(wait).ok()?;
            // rmw_zenoh's clients attach their sequence number and GID, and
            // send the request's CDR: a query without either is no ROS call.
            let attachment = query
                .attachment()
                .ok_or_else(|| "no attachment".to_string())
                .and_then(|a| Attachment::decode(&a.to_bytes()));
            let request = query
                .payload()
                .ok_or_else(|| "no payload".to_string())
                .and_then(|p| wire::decode::<TriggerRequest>(&p.to_bytes()));
            match (attachment, request) {
                (Ok(a), Ok(_)) => return Some((kind, (query, a))),
                (Err(e), _) | (_, Err(e)) => {
                    tracing::warn!("a {kind:?} request refused: {e}");
                    let _ = query
                        .reply_err(format!("not a std_srvs/Trigger request: {e}"))
                        .wait();
                }
            }
        }
    }

    fn respond(
        &mut self,
        (query, request): Self::Id,
        answer: TriggerResponse,
    ) -> Result<(), String> {
        let payload = wire::encode(&answer)?;
        let attachment = Attachment {
            sequence: request.sequence,
            source_time_ns: now_ns(),
            gid: request.gid,
        };
        query
            .reply(query.key_expr().clone(), payload)
            .attachment(attachment.encode().to_vec())
            .wait()
            .map_err(|e| e.to_string())
    }
}

/// MoveIt Servo's two services, as queries.
pub struct ZenohServo {
    session: zenoh::Session,
    switch_command_type: (String, Endpoint),
    pause_servo: (String, Endpoint),
    seq: i64,
}

impl ZenohServo {
    fn open(d: &mut Declarer, config: &RosConfig) -> anyhow::Result<Self> {
        let mut client = |leaf: &str, i: &Interface| {
            let name = format!("{}/{leaf}", config.servo.node.trim_end_matches('/'));
            let q = Qos {
                reliable: true,
                transient_local: false,
                depth: 10,
            };
            let endpoint = d.endpoint(EntityKind::Client, &name, i, &q)?;
            anyhow::Ok((d.key(&name, i), endpoint))
        };
        Ok(Self {
            switch_command_type: client("switch_command_type", &wire::SERVO_COMMAND_TYPE)?,
            pause_servo: client("pause_servo", &wire::SET_BOOL)?,
            session: d.session.clone(),
            seq: 0,
        })
    }

    /// One call: the request, asked again every [`crate::RESEND`] (a server
    /// not yet up answers nothing) until a reply carries one of the
    /// requests' sequence numbers, or `timeout`.
    fn call<Req: serde::Serialize, Resp: serde::de::DeserializeOwned>(
        session: &zenoh::Session,
        seq: &mut i64,
        (key, endpoint): &(String, Endpoint),
        request: &Req,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> Result<Resp, String> {
        let payload = wire::encode(request)?;
        let deadline = std::time::Instant::now() + timeout;
        let mut asked = 0;
        loop {
            *seq += 1;
            asked += 1;
            let attachment = Attachment {
                sequence: *seq,
                source_time_ns: now_ns(),
                gid: endpoint.gid,
            };
            let replies = session
                .get(key.as_str())
                .payload(payload.clone())
                .attachment(attachment.encode().to_vec())
                .target(QueryTarget::AllComplete)
                .consolidation(ConsolidationMode::None)
                .timeout(crate::RESEND)
                .wait()
                .map_err(|e| format!("the request could not be sent: {e}"))?;
            while let Ok(reply) = replies.recv_timeout(IDLE * 20).map_err(|_| ()) {
                let Some(reply) = reply else { break };
                let sample = match reply.result() {
                    Ok(s) => s,
                    Err(e) => return Err(format!("Servo answered an error: {e:?}")),
                };
                let ours = sample
                    .attachment()
                    .and_then(|a| Attachment::decode(&a.to_bytes()).ok())
                    .is_some_and(|a| a.sequence == *seq && a.gid == endpoint.gid);
                if ours {
                    return wire::decode(&sample.payload().to_bytes())
                        .map_err(|e| format!("the answer could not be read: {e}"));
                }
            }
            if std::time::Instant::now() >= deadline || stop.load(Ordering::Acquire) {
                return Err(format!(
                    "no answer in {:.1} s to {asked} requests (is Servo running?)",
                    timeout.as_secs_f64()
                ));
            }
        }
    }
}

impl ServoCalls for ZenohServo {
    fn switch_command_type(
        &mut self,
        request: ServoCommandTypeRequest,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> Result<ServoCommandTypeResponse, String> {
        Self::call(
            &self.session,
            &mut self.seq,
            &self.switch_command_type,
            &request,
            timeout,
            stop,
        )
    }

    fn pause_servo(
        &mut self,
        request: SetBoolRequest,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> Result<SetBoolResponse, String> {
        Self::call(
            &self.session,
            &mut self.seq,
            &self.pause_servo,
            &request,
            timeout,
            stop,
        )
    }
}
