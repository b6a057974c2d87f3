//! The loop's ports: those of its fixed peers, the sensor and the robot.
//! `{ns}/status`, `{ns}/control` and `{ns}/control_log`, which observers and
//! operators join at any time, are the relay thread's (`relay`).
//!
//! [`ControlLoop::tick`](super::ControlLoop::tick) reads and writes them
//! through [`LoopPorts`]: reachd's iceoryx2 [`Ports`], or the in-process
//! lockstep harness's memory (`reach_launcher::lockstep`), so both run the
//! one tick.

use crate::ipc::{IpcError, event_service, service};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use ipc_types::{RobotState, StripeSample, TwistCommand, service as leaf};

/// What one tick reads and writes.
pub trait LoopPorts {
    /// A received stripe sample (borrowed from shared memory or the harness).
    type Stripe<'a>: core::ops::Deref<Target = StripeSample>
    where
        Self: 'a;
    /// Takes every stripe sample waiting and returns the newest.
    fn newest_stripe(&self) -> Option<Self::Stripe<'_>>;
    /// The next robot state waiting, oldest first.
    fn next_robot(&self) -> Option<RobotState>;
    /// Publishes the tick's command (and tells the robot side it exists);
    /// false when it could not be published.
    fn send_command(&self, command: TwistCommand) -> bool;
}

/// reachd's iceoryx2 ports.
#[derive(Debug)]
pub struct Ports {
    /// The iceoryx2 node (kept alive with the ports).
    pub node: Node<ipc::Service>,
    /// `{ns}/stripe`.
    pub stripe: Subscriber<ipc::Service, StripeSample, ()>,
    /// `{ns}/robot_state`.
    pub robot: Subscriber<ipc::Service, RobotState, ()>,
    /// `{ns}/command`.
    pub command: Publisher<ipc::Service, TwistCommand, ()>,
    /// `{ns}/sample_ready`: woken by reach-sim after each stripe publish.
    pub sample_ready: Listener<ipc::Service>,
    /// `{ns}/command_ready`: notified after each command publish.
    pub command_ready: Notifier<ipc::Service>,
}

impl LoopPorts for Ports {
    type Stripe<'a> = iceoryx2::sample::Sample<ipc::Service, StripeSample, ()>;

    fn newest_stripe(&self) -> Option<Self::Stripe<'_>> {
        let mut newest = None;
        while let Ok(Some(sample)) = self.stripe.receive() {
            newest = Some(sample);
        }
        newest
    }

    fn next_robot(&self) -> Option<RobotState> {
        match self.robot.receive() {
            Ok(Some(sample)) => Some(*sample.payload()),
            _ => None,
        }
    }

    fn send_command(&self, command: TwistCommand) -> bool {
        let sent = self
            .command
            .loan_uninit()
            .map(|s| s.write_payload(command))
            .map(iceoryx2::sample_mut::SampleMut::send);
        let ok = matches!(sent, Ok(Ok(_)));
        if ok {
            // A listener that is gone or full is not the loop's problem.
            let _ = self.command_ready.notify();
        }
        ok
    }
}

/// Why reachd's ports could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// Another controller already publishes `{ns}/command`: one controller
    /// drives one robot, so this daemon must not start.
    #[error(
        "namespace `{0}` already has a controller: another reachd publishes `{0}/command` \
         (one controller per namespace); stop it, or start this one with another --namespace"
    )]
    NamespaceInUse(String),
    /// Any other iceoryx2 failure.
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

impl Ports {
    /// Creates the node and every port of reachd under `namespace`. The
    /// command publisher comes first: on a namespace that already has a
    /// controller nothing else is opened.
    pub fn open(namespace: &str) -> Result<Self, OpenError> {
        let node = crate::ipc::node("reachd")?;
        let command = service::<TwistCommand>(&node, namespace, leaf::COMMAND)?
            .publisher_builder()
            .create()
            .map_err(|e| match e {
                iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                    OpenError::NamespaceInUse(namespace.to_string())
                }
                other => OpenError::Ipc(IpcError::new("command publisher", other)),
            })?;
        let stripe = service::<StripeSample>(&node, namespace, leaf::STRIPE)?
            .subscriber_builder()
            .buffer_size(8)
            .create()
            .map_err(|e| IpcError::new("stripe subscriber", e))?;
        let robot = service::<RobotState>(&node, namespace, leaf::ROBOT_STATE)?
            .subscriber_builder()
            .buffer_size(8)
            .create()
            .map_err(|e| IpcError::new("robot_state subscriber", e))?;
        let sample_ready = event_service(&node, namespace, leaf::SAMPLE_READY)?
            .listener_builder()
            .create()
            .map_err(|e| IpcError::new("sample_ready listener", e))?;
        let command_ready = event_service(&node, namespace, leaf::COMMAND_READY)?
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::new("command_ready notifier", e))?;
        let _ = command.update_connections();
        let _ = command_ready.update_connections();
        Ok(Self {
            node,
            stripe,
            robot,
            command,
            sample_ready,
            command_ready,
        })
    }
}
