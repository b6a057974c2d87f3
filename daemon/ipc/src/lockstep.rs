//! The sensor side of the lockstep protocol between the emulator and the
//! daemon (architecture.md, reach-sim), written once: reach-sim runs it,
//! and so does the tests' feeder.
//!
//! One frame k: the robot state is sent, then the stripe sample k (restamped
//! as it leaves the sensor, so latency counts from there), then
//! `{ns}/sample_ready` is notified: a daemon woken by the notification finds
//! both. Then the robot side waits, woken by `{ns}/command_ready`, for the
//! command whose `source_seq` is k, applies it and advances.

use crate::ipc::{IpcError, event_service, monotonic_ns, node, service, wait_for_event};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use ipc_types::{RobotState, StripeSample, TwistCommand, service as leaf};
use std::time::{Duration, Instant};

/// How long one wait on `{ns}/command_ready` lasts at most: it only bounds
/// how late a stop (or a give-up) is seen; the notification wakes it.
const WAKE_BOUND: Duration = Duration::from_millis(20);

/// Commands the robot side can hold before reading them.
const COMMAND_BUFFER: usize = 64;

/// The emulator's ports of one namespace: the stripe and robot-state
/// publishers, the command subscriber, the `sample_ready` notifier and the
/// `command_ready` listener.
pub struct Lockstep {
    stripe: Publisher<ipc::Service, StripeSample, ()>,
    robot: Publisher<ipc::Service, RobotState, ()>,
    commands: Subscriber<ipc::Service, TwistCommand, ()>,
    sample_ready: Notifier<ipc::Service>,
    command_ready: Listener<ipc::Service>,
    // The ports must not outlive their node.
    node: Node<ipc::Service>,
}

impl std::fmt::Debug for Lockstep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lockstep").finish_non_exhaustive()
    }
}

impl Lockstep {
    /// Opens the ports on `namespace` with a node named `node_name`.
    ///
    /// # Errors
    /// The iceoryx2 failure (another emulator already publishes on the
    /// namespace: [`IpcError::Port`]; a foreign layout:
    /// [`IpcError::IncompatibleLayout`]).
    pub fn open(node_name: &str, namespace: &str) -> Result<Self, IpcError> {
        let node = node(node_name)?;
        let stripe = service::<StripeSample>(&node, namespace, leaf::STRIPE)?
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::new("stripe publisher", e))?;
        let robot = service::<RobotState>(&node, namespace, leaf::ROBOT_STATE)?
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::new("robot_state publisher", e))?;
        let commands = service::<TwistCommand>(&node, namespace, leaf::COMMAND)?
            .subscriber_builder()
            .buffer_size(COMMAND_BUFFER)
            .create()
            .map_err(|e| IpcError::new("command subscriber", e))?;
        let sample_ready = event_service(&node, namespace, leaf::SAMPLE_READY)?
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::new("sample_ready notifier", e))?;
        let command_ready = event_service(&node, namespace, leaf::COMMAND_READY)?
            .listener_builder()
            .create()
            .map_err(|e| IpcError::new("command_ready listener", e))?;
        Ok(Self {
            stripe,
            robot,
            commands,
            sample_ready,
            command_ready,
            node,
        })
    }

    /// The node, for the emulator's other ports (truth).
    #[must_use]
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// Publishes one frame: `render` writes the stripe sample and the robot
    /// state (into zeroed payloads); the robot state is sent, the sample is
    /// stamped now and sent, `{ns}/sample_ready` is notified. A copy of the
    /// sample as sent goes to `keep` when given. Returns the sample's seq:
    /// the `source_seq` of the command that answers it.
    ///
    /// # Errors
    /// When a payload cannot be loaned or sent.
    pub fn publish(
        &self,
        render: impl FnOnce(&mut StripeSample, &mut RobotState),
        keep: Option<&mut StripeSample>,
    ) -> Result<u64, IpcError> {
        let mut sample = self
            .stripe
            .loan()
            .map_err(|e| IpcError::new("loan a stripe sample", e))?;
        let mut robot = self
            .robot
            .loan()
            .map_err(|e| IpcError::new("loan a robot state", e))?;
        render(sample.payload_mut(), robot.payload_mut());
        robot
            .send()
            .map_err(|e| IpcError::new("send a robot state", e))?;
        // The stamp says when the sample left the sensor (after rendering):
        // latency is measured from here.
        sample.payload_mut().header.stamp_ns = monotonic_ns();
        let seq = sample.payload().header.seq;
        if let Some(k) = keep {
            *k = *sample.payload();
        }
        sample
            .send()
            .map_err(|e| IpcError::new("send a stripe sample", e))?;
        let _ = self.sample_ready.notify();
        Ok(seq)
    }

    /// Publishes `sample` again, byte for byte (a frozen sensor driver), and
    /// notifies `{ns}/sample_ready`.
    ///
    /// # Errors
    /// When the payload cannot be loaned or sent.
    pub fn republish(&self, sample: &StripeSample) -> Result<(), IpcError> {
        let slot = self
            .stripe
            .loan_uninit()
            .map_err(|e| IpcError::new("loan a stripe sample", e))?;
        slot.write_payload(*sample)
            .send()
            .map_err(|e| IpcError::new("send a stripe sample", e))?;
        let _ = self.sample_ready.notify();
        Ok(())
    }

    /// Connects publishers of `{ns}/command` that joined since the last call.
    pub fn update_connections(&self) {
        let _ = self.commands.update_connections();
    }

    /// The next command received, if any.
    ///
    /// # Errors
    /// When the subscriber fails.
    pub fn try_command(&self) -> Result<Option<TwistCommand>, IpcError> {
        self.commands
            .receive()
            .map(|c| c.map(|c| *c.payload()))
            .map_err(|e| IpcError::new("receive a command", e))
    }

    /// Waits up to `timeout` for `{ns}/command_ready`; true when notified.
    #[must_use]
    pub fn wait_command_ready(&self, timeout: Duration) -> bool {
        wait_for_event(&self.command_ready, timeout)
    }

    /// Waits for the command that answers sample `seq` (commands answering
    /// older samples are skipped). Before each look, `keep_waiting` is told
    /// how long the wait has lasted; when it returns false the wait ends
    /// with `None`.
    ///
    /// # Errors
    /// When the subscriber fails.
    pub fn await_answer(
        &self,
        seq: u64,
        mut keep_waiting: impl FnMut(Duration) -> bool,
    ) -> Result<Option<TwistCommand>, IpcError> {
        let asked = Instant::now();
        loop {
            if !keep_waiting(asked.elapsed()) {
                return Ok(None);
            }
            match self.try_command()? {
                Some(c) if c.source_seq == seq => return Ok(Some(c)),
                Some(_) => {}
                None => {
                    let _ = self.wait_command_ready(WAKE_BOUND);
                }
            }
        }
    }

    /// One lockstep frame: [`Self::publish`] then [`Self::await_answer`].
    ///
    /// # Errors
    /// As those.
    pub fn publish_and_wait(
        &self,
        render: impl FnOnce(&mut StripeSample, &mut RobotState),
        keep_waiting: impl FnMut(Duration) -> bool,
    ) -> Result<Option<TwistCommand>, IpcError> {
        let seq = self.publish(render, None)?;
        self.await_answer(seq, keep_waiting)
    }
}
