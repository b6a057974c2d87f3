//! The DDS middleware (`node.middleware = "dds"`, the default): ros2-client
//! on RustDDS, which stock ROS 2 nodes on Fast DDS or Cyclone DDS (ROS 2's
//! default RMWs) match with no middleware change.

use crate::{IDLE, Outlet, ServoCalls, TfInlet, TriggerServers};
use anyhow::anyhow;
use ipc_types::ControlKind;
use reach_ros::config::{Reliability, RosConfig};
use reach_ros::dds_endpoint::{qos, ros_name, topic};
use reach_ros::msg::{
    self, ServoCommandTypeRequest, ServoCommandTypeResponse, SetBoolRequest, SetBoolResponse,
    TfMessage, TriggerRequest, TriggerResponse, TwistStamped,
};
use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};
use ros2_client::qos::Durability;
use ros2_client::{
    Client, Context, ContextOptions, Node, NodeName, NodeOptions, Publisher, Server,
    ServiceTypeName, Subscription,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The node and every endpoint, before they go to their threads.
pub struct Dds {
    /// Kept until reach-ros stops: the endpoints live in it.
    pub node: Node,
    pub outlet: DdsOutlet,
    pub tf: DdsTf,
    pub servers: DdsServers,
    pub servo: Option<DdsServo>,
}

/// Opens the DDS participant and the node's endpoints.
pub fn open(config: &RosConfig) -> anyhow::Result<Dds> {
    let context = Context::with_options(ContextOptions::new().domain_id(config.node.domain_id))
        .map_err(|e| anyhow!("DDS participant on domain {}: {e:?}", config.node.domain_id))?;
    let mut node = context
        .new_node(
            NodeName::new(&config.node.ros_namespace, &config.node.name)
                .map_err(|e| anyhow!("node name: {e:?}"))?,
            NodeOptions::new().enable_rosout(false),
        )
        .map_err(|e| anyhow!("ROS node: {e:?}"))?;
    let depth = config.qos.depth;
    let twist_topic = topic(
        &node,
        &config.topics.twist,
        msg::TWIST_STAMPED,
        &qos(depth, Durability::Volatile),
    )?;
    let twist = node
        .create_publisher(&twist_topic, None)
        .map_err(|e| anyhow!("publisher {}: {e:?}", config.topics.twist))?;
    let status = if config.services.status {
        let t = topic(
            &node,
            &config.topics.status,
            msg::DIAGNOSTIC_STATUS,
            &qos(1, Durability::Volatile),
        )?;
        Some(
            node.create_publisher::<msg::DiagnosticStatus>(&t, None)
                .map_err(|e| anyhow!("publisher {}: {e:?}", config.topics.status))?,
        )
    } else {
        None
    };
    let tf_qos = qos(depth.max(100), Durability::Volatile);
    let tf_qos = match config.qos.tf_reliability {
        Reliability::Reliable => tf_qos,
        Reliability::BestEffort => tf_qos.reliability_best_effort(),
    };
    let tf_topic = topic(&node, &config.topics.tf, msg::TF_MESSAGE, &tf_qos)?;
    let tf_sub: Subscription<TfMessage> = node
        .create_subscription(&tf_topic, None)
        .map_err(|e| anyhow!("subscription {}: {e:?}", config.topics.tf))?;
    let tf_static_topic = topic(
        &node,
        &config.topics.tf_static,
        msg::TF_MESSAGE,
        &qos(depth.max(100), Durability::TransientLocal),
    )?;
    let tf_static_sub: Subscription<TfMessage> =
        node.create_subscription(&tf_static_topic, None)
            .map_err(|e| anyhow!("subscription {}: {e:?}", config.topics.tf_static))?;
    let mut servers: Vec<(ControlKind, Trigger)> = Vec::new();
    if config.services.control {
        let service_qos = qos(10, Durability::Volatile);
        for (kind, leaf) in crate::CONTROL_SERVICES {
            let fq = format!(
                "{}/{}",
                node.fully_qualified_name().trim_end_matches('/'),
                leaf
            );
            let s = node
                .create_server::<TriggerRequest, TriggerResponse>(
                    config.service_mapping(),
                    &ros_name(&fq)?,
                    &ServiceTypeName::new(msg::TRIGGER.0, msg::TRIGGER.1),
                    service_qos.clone(),
                    service_qos.clone(),
                )
                .map_err(|e| anyhow!("service {fq}: {e:?}"))?;
            servers.push((kind, s));
        }
    }
    let servo = if config.servo.integration {
        Some(servo_clients(&mut node, config)?)
    } else {
        None
    };
    let servers = DdsServers::new(servers)?;
    let tf = DdsTf::new(tf_sub, tf_static_sub)?;
    Ok(Dds {
        node,
        outlet: DdsOutlet { twist, status },
        tf,
        servers,
        servo,
    })
}

/// The twist and status publishers.
pub struct DdsOutlet {
    twist: Publisher<TwistStamped>,
    status: Option<Publisher<msg::DiagnosticStatus>>,
}

impl Outlet for DdsOutlet {
    fn twist(&self, m: TwistStamped) -> Result<(), String> {
        self.twist.publish(m).map_err(|e| format!("{e:?}"))
    }

    fn status(&self, m: msg::DiagnosticStatus) -> Result<(), String> {
        match &self.status {
            Some(p) => p.publish(m).map_err(|e| format!("{e:?}")),
            None => Ok(()),
        }
    }

    fn has_status(&self) -> bool {
        self.status.is_some()
    }
}

/// `/tf` and `/tf_static`, woken by one poll.
pub struct DdsTf {
    tf: Subscription<TfMessage>,
    tf_static: Subscription<TfMessage>,
    poll: Poll,
    events: Events,
}

impl DdsTf {
    fn new(
        mut tf: Subscription<TfMessage>,
        mut tf_static: Subscription<TfMessage>,
    ) -> anyhow::Result<Self> {
        let poll = Poll::new()?;
        poll.registry()
            .register(&mut tf, Token(1), Interest::READABLE)?;
        poll.registry()
            .register(&mut tf_static, Token(2), Interest::READABLE)?;
        Ok(Self {
            tf,
            tf_static,
            poll,
            events: Events::with_capacity(8),
        })
    }
}

impl TfInlet for DdsTf {
    fn next(
        &mut self,
        timeout: Duration,
        each: &mut dyn FnMut(Result<TfMessage, String>, bool),
    ) -> std::io::Result<()> {
        if let Err(e) = self.poll.poll(&mut self.events, Some(timeout))
            && e.kind() != std::io::ErrorKind::Interrupted
        {
            return Err(e);
        }
        // Edge-triggered: take everything, from both.
        for (sub, is_static) in [(&self.tf_static, true), (&self.tf, false)] {
            loop {
                match sub.take() {
                    Ok(Some((m, _))) => each(Ok(m), is_static),
                    Ok(None) => break,
                    Err(e) => each(Err(format!("{e:?}")), is_static),
                }
            }
        }
        Ok(())
    }
}

type Trigger = Server<TriggerRequest, TriggerResponse>;

/// `/reach/{arm,disarm,teach}`.
pub struct DdsServers {
    servers: Vec<(ControlKind, Trigger)>,
    poll: Poll,
    events: Events,
}

impl DdsServers {
    fn new(mut servers: Vec<(ControlKind, Trigger)>) -> anyhow::Result<Self> {
        let poll = Poll::new()?;
        for (i, (_, s)) in servers.iter_mut().enumerate() {
            poll.registry().register(s, Token(i), Interest::READABLE)?;
        }
        Ok(Self {
            servers,
            poll,
            events: Events::with_capacity(8),
        })
    }

    fn pending(&self) -> Option<(ControlKind, usize, ros2_client::RmwRequestId)> {
        for (i, (kind, server)) in self.servers.iter().enumerate() {
            match server.receive_request() {
                Ok(Some((id, _))) => return Some((*kind, i, id)),
                Ok(None) => {}
                Err(e) => tracing::warn!("a {kind:?} request could not be read: {e:?}"),
            }
        }
        None
    }
}

impl TriggerServers for DdsServers {
    type Id = (usize, ros2_client::RmwRequestId);

    fn next(&mut self, timeout: Duration) -> Option<(ControlKind, Self::Id)> {
        if let Some((k, i, id)) = self.pending() {
            return Some((k, (i, id)));
        }
        let _ = self.poll.poll(&mut self.events, Some(timeout));
        self.pending().map(|(k, i, id)| (k, (i, id)))
    }

    fn respond(&mut self, (i, id): Self::Id, answer: TriggerResponse) -> Result<(), String> {
        self.servers[i]
            .1
            .send_response(id, answer)
            .map_err(|e| format!("{e:?}"))
    }
}

/// MoveIt Servo's two services, as `servo.integration` calls them.
pub struct DdsServo {
    switch_command_type: Client<ServoCommandTypeRequest, ServoCommandTypeResponse>,
    pause_servo: Client<SetBoolRequest, SetBoolResponse>,
    poll: Poll,
}

fn servo_clients(node: &mut Node, config: &RosConfig) -> anyhow::Result<DdsServo> {
    fn client<Req, Resp>(
        node: &mut Node,
        config: &RosConfig,
        leaf: &str,
        t: msg::TypeName,
    ) -> anyhow::Result<Client<Req, Resp>>
    where
        Req: ros2_client::Message + Clone + 'static,
        Resp: ros2_client::Message + 'static,
    {
        let q = qos(10, Durability::Volatile);
        let name = format!("{}/{leaf}", config.servo.node.trim_end_matches('/'));
        node.create_client(
            config.service_mapping(),
            &ros_name(&name)?,
            &ServiceTypeName::new(t.0, t.1),
            q.clone(),
            q,
        )
        .map_err(|e| anyhow!("service client {name}: {e:?}"))
    }
    let mut switch_command_type =
        client(node, config, "switch_command_type", msg::SERVO_COMMAND_TYPE)?;
    let mut pause_servo = client(node, config, "pause_servo", msg::SET_BOOL)?;
    let poll = Poll::new()?;
    poll.registry()
        .register(&mut switch_command_type, Token(0), Interest::READABLE)?;
    poll.registry()
        .register(&mut pause_servo, Token(1), Interest::READABLE)?;
    Ok(DdsServo {
        switch_command_type,
        pause_servo,
        poll,
    })
}

impl ServoCalls for DdsServo {
    fn switch_command_type(
        &mut self,
        request: ServoCommandTypeRequest,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> Result<ServoCommandTypeResponse, String> {
        call(
            &self.switch_command_type,
            &mut self.poll,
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
        call(&self.pause_servo, &mut self.poll, &request, timeout, stop)
    }
}

/// One service call: the request, sent again every [`crate::RESEND`] until
/// one of the copies is answered or `timeout` passes (an answer to any
/// other request is passed over). DDS discovery is not symmetric: a request
/// written before this client's writer has matched the server's reader is
/// lost, and the request and reply are VOLATILE. Servo's two calls are
/// idempotent (select TWIST; set paused), so a copy answered twice does no
/// harm.
fn call<Req, Resp>(
    client: &Client<Req, Resp>,
    poll: &mut Poll,
    request: &Req,
    timeout: Duration,
    stop: &AtomicBool,
) -> Result<Resp, String>
where
    Req: ros2_client::Message + Clone + 'static,
    Resp: ros2_client::Message + 'static,
{
    let start = std::time::Instant::now();
    let deadline = start + timeout;
    let mut sent = Vec::with_capacity(8);
    let mut next_send = start;
    let mut events = Events::with_capacity(4);
    loop {
        let now = std::time::Instant::now();
        if now >= next_send {
            sent.push(
                client
                    .send_request(request.clone())
                    .map_err(|e| format!("the request could not be sent: {e:?}"))?,
            );
            next_send = now + crate::RESEND;
        }
        match client.receive_response() {
            Ok(Some((rid, r))) if sent.contains(&rid) => return Ok(r),
            Ok(Some(_)) => continue,
            Ok(None) => {}
            Err(e) => return Err(format!("the answer could not be read: {e:?}")),
        }
        let now = std::time::Instant::now();
        if now >= deadline || stop.load(Ordering::Acquire) {
            break Err(format!(
                "no answer in {:.1} s to {} requests (is Servo running?)",
                timeout.as_secs_f64(),
                sent.len()
            ));
        }
        let wait = deadline.min(next_send).saturating_duration_since(now);
        let _ = poll.poll(&mut events, Some(wait.min(IDLE)));
    }
}
