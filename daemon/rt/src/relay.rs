//! The relay thread: publishes `{ns}/status` and serves `{ns}/control` for
//! the loop.
//!
//! A peer that joins an iceoryx2 service makes the port on the other end set
//! up a connection (shared-memory open and map, names built on the heap) at
//! its next send or receive. Measured on the loop thread that was 0.1–0.4 ms
//! of CPU per peer and up to 2 ms for a recorder: a tick's budget. So the
//! loop owns only the ports of its fixed peers, the sensor (`stripe`,
//! `robot_state`, `sample_ready`) and the robot (`command`,
//! `command_ready`); everything observers and operators join goes through
//! this thread. The two sides meet in bounded lock-free queues: the loop
//! pushes each status (the oldest is dropped, and counted, if the relay fell
//! behind) and wakes the relay with `Thread::unpark` (an atomic and at most
//! one futex wake: no lock, no allocation); the relay hands each control
//! request to the loop with a slot number and sends the loop's answer back
//! from that slot. A request is applied by the loop in one tick or not at
//! all, and every request gets its answer. The loop also hands over a
//! `ControlRecord` of each request it applied (request, answer, tick, the
//! sensor judgement), which the relay publishes on `{ns}/control_log` for
//! reach-rec and replay; a record that finds the queue full is dropped and
//! counted, never waited for. After publishing, the relay notifies
//! `{ns}/status_ready`, so a forwarder (reach-bridge) wakes once a tick
//! instead of polling.
//!
//! [`Relay::in_process`] is the same meeting point without a thread, for
//! the in-process lockstep harness, which plays the relay's part itself.

use crate::control_loop::OpenError;
use crate::ipc::{IpcError, service};
use crossbeam_queue::ArrayQueue;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use ipc_types::{ControlRecord, ControlRequest, ControlResponse, ServoStatus, service as leaf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::{JoinHandle, Thread};
use std::time::Duration;

/// Statuses the relay may fall behind by before the oldest is dropped.
pub const STATUS_QUEUE: usize = 256;

/// Control requests in flight at most: every client's every active request
/// (`MAX_CONTROL_CLIENTS` × 2), so a request taken is never refused for room.
pub const CONTROL_SLOTS: usize = crate::ipc::MAX_CONTROL_CLIENTS * 2;

/// Control records the relay may fall behind by; the loop applies two
/// requests a tick at most, and the relay drains them each wake-up.
pub const RECORD_QUEUE: usize = 64;

/// How long the relay sleeps when nothing wakes it: the control service's
/// polling period.
const IDLE: Duration = Duration::from_millis(1);

/// What the loop and the relay thread share. Lock-free queues and atomics.
#[derive(Debug)]
pub struct Relay {
    status: ArrayQueue<ServoStatus>,
    requests: ArrayQueue<(u32, ControlRequest)>,
    responses: ArrayQueue<(u32, ControlResponse)>,
    records: ArrayQueue<ControlRecord>,
    statuses_dropped: AtomicU64,
    records_dropped: AtomicU64,
    publish_failures: AtomicU64,
    stop: AtomicBool,
    thread: OnceLock<Thread>,
}

impl Relay {
    fn new() -> Self {
        Self {
            status: ArrayQueue::new(STATUS_QUEUE),
            requests: ArrayQueue::new(CONTROL_SLOTS),
            responses: ArrayQueue::new(CONTROL_SLOTS),
            records: ArrayQueue::new(RECORD_QUEUE),
            statuses_dropped: AtomicU64::new(0),
            records_dropped: AtomicU64::new(0),
            publish_failures: AtomicU64::new(0),
            stop: AtomicBool::new(false),
            thread: OnceLock::new(),
        }
    }

    /// The meeting point without a relay thread: whoever holds it submits
    /// requests ([`Self::submit`]) and takes answers, statuses and records
    /// itself (the in-process lockstep harness).
    #[must_use]
    pub fn in_process() -> Arc<Self> {
        Arc::new(Self::new())
    }

    /// Relay side: hands a request to the loop in `slot` (its answer comes
    /// back with that slot); false when the loop has as many in flight as
    /// there are slots.
    pub fn submit(&self, slot: u32, request: ControlRequest) -> bool {
        self.requests.push((slot, request)).is_ok()
    }

    /// Relay side: the next answer, with its slot.
    #[must_use]
    pub fn take_answer(&self) -> Option<(u32, ControlResponse)> {
        self.responses.pop()
    }

    /// Relay side: the next status to publish.
    #[must_use]
    pub fn take_status(&self) -> Option<ServoStatus> {
        self.status.pop()
    }

    /// Relay side: the next control record to publish.
    #[must_use]
    pub fn take_record(&self) -> Option<ControlRecord> {
        self.records.pop()
    }

    /// Loop side: queues the record of an applied request; a full queue
    /// drops it and counts it (the loop never waits).
    pub fn push_record(&self, record: ControlRecord) {
        if self.records.push(record).is_err() {
            self.records_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Loop side: queues a status for publishing and wakes the relay.
    pub fn push_status(&self, status: ServoStatus) {
        if self.status.force_push(status).is_some() {
            self.statuses_dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.wake();
    }

    /// Loop side: the next control request, with the slot its answer goes to.
    #[must_use]
    pub fn next_request(&self) -> Option<(u32, ControlRequest)> {
        self.requests.pop()
    }

    /// Loop side: the answer to the request taken from `slot`.
    pub fn answer(&self, slot: u32, response: ControlResponse) {
        // There are as many places as slots, and each slot holds one
        // request at a time, so this cannot be full.
        let _ = self.responses.push((slot, response));
        self.wake();
    }

    /// Statuses and control records dropped because the relay fell behind,
    /// and statuses, records or answers that iceoryx2 refused to publish.
    #[must_use]
    pub fn failures(&self) -> (u64, u64) {
        (
            self.statuses_dropped.load(Ordering::Relaxed)
                + self.records_dropped.load(Ordering::Relaxed),
            self.publish_failures.load(Ordering::Relaxed),
        )
    }

    fn wake(&self) {
        if let Some(t) = self.thread.get() {
            t.unpark();
        }
    }
}

/// The running relay thread.
#[derive(Debug)]
pub struct RelayThread {
    relay: Arc<Relay>,
    handle: Option<JoinHandle<()>>,
}

impl RelayThread {
    /// What the loop holds.
    #[must_use]
    pub fn relay(&self) -> Arc<Relay> {
        Arc::clone(&self.relay)
    }

    /// Publishes what is still queued (the final halt's status among it),
    /// answers what is in flight, and joins the thread.
    pub fn stop(mut self) {
        self.finish();
    }

    fn finish(&mut self) {
        self.relay.stop.store(true, Ordering::Release);
        self.relay.wake();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl Drop for RelayThread {
    fn drop(&mut self) {
        self.finish();
    }
}

type ControlServer =
    iceoryx2::port::server::Server<ipc::Service, ControlRequest, (), ControlResponse, ()>;
type Active =
    iceoryx2::active_request::ActiveRequest<ipc::Service, ControlRequest, (), ControlResponse, ()>;

struct Ports {
    _node: Node<ipc::Service>,
    status: iceoryx2::port::publisher::Publisher<ipc::Service, ServoStatus, ()>,
    status_ready: iceoryx2::port::notifier::Notifier<ipc::Service>,
    control: ControlServer,
    control_log: iceoryx2::port::publisher::Publisher<ipc::Service, ControlRecord, ()>,
}

fn open(namespace: &str) -> Result<Ports, IpcError> {
    let node = crate::ipc::node("reachd-relay")?;
    let status = service::<ServoStatus>(&node, namespace, leaf::STATUS)?
        .publisher_builder()
        .create()
        .map_err(|e| IpcError::new("status publisher", e))?;
    let status_ready = crate::ipc::event_service(&node, namespace, leaf::STATUS_READY)?
        .notifier_builder()
        .create()
        .map_err(|e| IpcError::new("status_ready notifier", e))?;
    let control = crate::ipc::control_service(&node, namespace, true)?
        .server_builder()
        .create()
        .map_err(|e| IpcError::new("control server", e))?;
    let control_log = service::<ControlRecord>(&node, namespace, leaf::CONTROL_LOG)?
        .publisher_builder()
        .create()
        .map_err(|e| IpcError::new("control_log publisher", e))?;
    let _ = status.update_connections();
    let _ = control_log.update_connections();
    Ok(Ports {
        _node: node,
        status,
        status_ready,
        control,
        control_log,
    })
}

/// Starts the relay thread for `namespace` and returns once its ports exist
/// (or with the reason they could not be opened).
pub fn start(namespace: &str) -> Result<RelayThread, OpenError> {
    let relay = Arc::new(Relay::new());
    let (tx, rx) = std::sync::mpsc::channel();
    let handle = {
        let relay = Arc::clone(&relay);
        let namespace = namespace.to_string();
        std::thread::Builder::new()
            .name("reachd-relay".into())
            .spawn(move || match open(&namespace) {
                Ok(ports) => {
                    let _ = tx.send(Ok(()));
                    serve(&relay, &ports);
                }
                Err(e) => {
                    let _ = tx.send(Err(e));
                }
            })
            .map_err(|e| IpcError::new("start the relay thread", e))?
    };
    let _ = relay.thread.set(handle.thread().clone());
    match rx.recv() {
        Ok(Ok(())) => Ok(RelayThread {
            relay,
            handle: Some(handle),
        }),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(e.into())
        }
        Err(e) => Err(IpcError::new("relay thread", e).into()),
    }
}

fn serve(relay: &Relay, ports: &Ports) {
    let mut slots: Vec<Option<Active>> = (0..CONTROL_SLOTS).map(|_| None).collect();
    let mut records_dropped = 0;
    loop {
        let stopping = relay.stop.load(Ordering::Acquire);
        publish_statuses(relay, ports);
        publish_records(relay, ports, &mut records_dropped);
        while let Some((slot, response)) = relay.responses.pop() {
            if let Some(active) = slots.get_mut(slot as usize).and_then(Option::take) {
                // A client that left is not the daemon's problem.
                let _ = active.send_copy(response);
            }
        }
        if stopping {
            break;
        }
        while let Some(free) = slots.iter().position(Option::is_none) {
            let Ok(Some(active)) = ports.control.receive() else {
                break;
            };
            let request = *active.payload();
            slots[free] = Some(active);
            let _ = relay.requests.push((free as u32, request));
        }
        std::thread::park_timeout(IDLE);
    }
}

/// Publishes every queued status, then notifies `{ns}/status_ready` once.
fn publish_statuses(relay: &Relay, ports: &Ports) {
    let mut published = false;
    while let Some(status) = relay.status.pop() {
        let sent = ports
            .status
            .loan_uninit()
            .map(|s| s.write_payload(status))
            .map(iceoryx2::sample_mut::SampleMut::send);
        if matches!(sent, Ok(Ok(_))) {
            published = true;
        } else {
            relay.publish_failures.fetch_add(1, Ordering::Relaxed);
        }
    }
    if published {
        // A listener that is gone or full is not the daemon's problem.
        let _ = ports.status_ready.notify();
    }
}

/// Publishes every queued control record; says so when records were lost.
fn publish_records(relay: &Relay, ports: &Ports, reported_drops: &mut u64) {
    while let Some(record) = relay.records.pop() {
        let sent = ports
            .control_log
            .loan_uninit()
            .map(|s| s.write_payload(record))
            .map(iceoryx2::sample_mut::SampleMut::send);
        if !matches!(sent, Ok(Ok(_))) {
            relay.publish_failures.fetch_add(1, Ordering::Relaxed);
        }
    }
    let dropped = relay.records_dropped.load(Ordering::Relaxed);
    if dropped != *reported_drops {
        tracing::warn!(
            dropped = dropped - *reported_drops,
            "control records dropped: the record queue was full; a recording of this run \
             will not replay"
        );
        *reported_drops = dropped;
    }
}
