//! reachd's loop (architecture.md, reachd and Time).
//!
//! [`run`] is the loop driver the binary runs, and the one the tests run
//! (bounded by a tick count): it registers its thread with the loop
//! allocator, waits for the next tick as the configured [`Trigger`] says
//! (an absolute deadline; a new sample or the deadline; or a busy poll), and
//! calls [`ControlLoop::tick`]: drain both subscribers keeping the newest
//! sample, call `Servo::step` once per new stripe sample, apply the safety
//! rules (stale input, deadline misses), publish one `TwistCommand` (and
//! notify `{ns}/command_ready`) and hand one `ServoStatus` to the relay
//! thread that publishes it (`relay`, which also brings it the control
//! requests). It allocates nothing, takes no lock and logs nothing: events
//! go to a bounded lock-free queue that a helper thread drains, liveness to
//! an atomic heartbeat.

use crate::ipc::{IpcError, event_service, monotonic_ns, service};
use crate::relay::Relay;
use crossbeam_queue::ArrayQueue;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use ipc_types::{
    COMMAND_HALT, COMMAND_SAFETY_OVERRIDE, COMMAND_VALID, Counters, Header, LAYOUT_VERSION,
    RobotState, ServoState, ServoStatus, StripeSample, Twist, TwistCommand, service as leaf,
};
use reach_core::servo::{Inputs, Output, Rejection, Servo};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};

/// Capacity of the loop → helper event queue.
pub const EVENT_QUEUE: usize = 1024;

/// Something the helper thread should log. Plain data: it crosses a lock-free queue.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// The state changed.
    State {
        /// From.
        from: ServoState,
        /// To.
        to: ServoState,
    },
    /// A sample was refused.
    Rejected(Rejection),
    /// Input went stale.
    Stale {
        /// Age of the newest sample, ns.
        age_ns: u64,
    },
    /// Too many deadline misses in a row.
    MissedDeadlines {
        /// Misses in a row.
        count: u32,
    },
    /// A publish failed.
    PublishFailed,
    /// Self-calibration gave up: the Cramér–Rao bound it reached, per
    /// intrinsic (α_u, α_v, u0, v0) as a fraction of the value.
    NotIdentifiable {
        /// The bound reached.
        bound: [f64; 4],
    },
    /// An operator's request on `{ns}/control` and its answer.
    Control {
        /// `ControlKind` as u32.
        kind: u32,
        /// `refusal` code (0: accepted).
        refusal: u32,
        /// Armed after it.
        armed: bool,
    },
}

/// Samples the loop loans each tick (the command); each loan allocates one
/// small `Rc` inside iceoryx2 (served by the loop allocator's pool).
pub const LOANS_PER_TICK: u64 = 1;

/// Control requests taken per tick at most: a storm of requests costs the
/// loop a bounded, small amount of work per tick, the rest wait their turn.
pub const MAX_CONTROL_REQUESTS_PER_TICK: usize = 2;

/// What wakes the loop (`trigger` in reachd.toml).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Trigger {
    /// A fixed-rate loop on absolute CLOCK_MONOTONIC deadlines.
    #[default]
    Timer,
    /// Wake on `{ns}/sample_ready` (with the next deadline as the timeout,
    /// so stale input still halts on time), step at once and publish.
    Sample,
    /// Busy-poll the stripe subscriber until a sample or the deadline: for a
    /// core isolated for the loop.
    Spin,
}

impl Trigger {
    /// The config spelling.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Timer => "timer",
            Self::Sample => "sample",
            Self::Spin => "spin",
        }
    }
}

impl core::str::FromStr for Trigger {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        [Self::Timer, Self::Sample, Self::Spin]
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("`{s}` is not one of: timer, sample, spin"))
    }
}

/// The loop's ports: those of its fixed peers, the sensor and the robot.
/// `{ns}/status` and `{ns}/control`, which observers and operators join at
/// any time, are the relay thread's (`relay`).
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

fn ipc_err(what: &str, e: impl core::fmt::Debug) -> IpcError {
    IpcError::new(what, e)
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
                other => OpenError::Ipc(ipc_err("command publisher", other)),
            })?;
        let stripe = service::<StripeSample>(&node, namespace, leaf::STRIPE)?
            .subscriber_builder()
            .buffer_size(8)
            .create()
            .map_err(|e| ipc_err("stripe subscriber", e))?;
        let robot = service::<RobotState>(&node, namespace, leaf::ROBOT_STATE)?
            .subscriber_builder()
            .buffer_size(8)
            .create()
            .map_err(|e| ipc_err("robot_state subscriber", e))?;
        let sample_ready = event_service(&node, namespace, leaf::SAMPLE_READY)?
            .listener_builder()
            .create()
            .map_err(|e| ipc_err("sample_ready listener", e))?;
        let command_ready = event_service(&node, namespace, leaf::COMMAND_READY)?
            .notifier_builder()
            .create()
            .map_err(|e| ipc_err("command_ready notifier", e))?;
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

/// Values shared with the helper thread; atomics only.
#[derive(Debug, Default)]
pub struct Shared {
    /// +1 per tick.
    pub heartbeat: AtomicU64,
    /// Current `ServoState` as u32.
    pub state: AtomicU32,
    /// Events dropped because the queue was full.
    pub events_dropped: AtomicU64,
    /// Set by the signal handler: stop after this tick.
    pub stop: Arc<AtomicBool>,
}

/// Timing of one tick, from the loop driver.
#[derive(Debug, Clone, Copy)]
pub struct TickTiming {
    /// When the loop woke, monotonic ns.
    pub wake_ns: u64,
    /// The deadline it slept to.
    pub deadline_ns: u64,
    /// Period, ns.
    pub period_ns: u64,
    /// The deadline woke it (always in timer mode; in sample and spin mode
    /// when no sample came in time). Only such ticks can miss a deadline;
    /// a tick woken by a sample reports its lateness from the sample's
    /// publish stamp instead.
    pub by_deadline: bool,
}

/// The loop's state: the servo plus the safety bookkeeping.
#[derive(Debug)]
pub struct ControlLoop {
    servo: Servo,
    stale_after_ns: u64,
    max_consecutive_misses: u32,
    robot: RobotState,
    have_robot: bool,
    last_arrival_ns: Option<u64>,
    last_sample: Option<(u64, u64)>,
    last_output: Option<Output>,
    source: (u64, u64, u64),
    counters: Counters,
    command_seq: u64,
    status_seq: u64,
    consecutive_misses: u32,
    state: ServoState,
    last_step_ns: u64,
    last_work_ns: u64,
    last_work_cpu_ns: u64,
    max_work_cpu_ns: u64,
    max_connection_work_cpu_ns: u64,
    last_sim_time_ns: u64,
    last_status: ServoStatus,
    events: Arc<ArrayQueue<Event>>,
    shared: Arc<Shared>,
    relay: Arc<Relay>,
}

impl ControlLoop {
    /// Wraps a built servo.
    #[must_use]
    pub fn new(
        servo: Servo,
        stale_after_s: f64,
        max_consecutive_misses: u32,
        shared: Arc<Shared>,
        events: Arc<ArrayQueue<Event>>,
        relay: Arc<Relay>,
    ) -> Self {
        Self {
            servo,
            stale_after_ns: (stale_after_s * 1e9) as u64,
            max_consecutive_misses,
            robot: RobotState::default(),
            have_robot: false,
            last_arrival_ns: None,
            last_sample: None,
            last_output: None,
            source: (0, 0, 0),
            counters: Counters::default(),
            command_seq: 0,
            status_seq: 0,
            consecutive_misses: 0,
            state: ServoState::WaitingForSensor,
            last_step_ns: 0,
            last_work_ns: 0,
            last_work_cpu_ns: 0,
            max_work_cpu_ns: 0,
            max_connection_work_cpu_ns: 0,
            last_sim_time_ns: 0,
            last_status: ServoStatus::default(),
            events,
            shared,
            relay,
        }
    }

    /// Answers at most [`MAX_CONTROL_REQUESTS_PER_TICK`] requests of
    /// `{ns}/control` (handed over by the relay); never waits. `now_ns`
    /// judges whether the sensor is live.
    fn serve_control(&mut self, now_ns: u64) {
        use ipc_types::{ControlKind, ControlResponse, refusal};
        for _ in 0..MAX_CONTROL_REQUESTS_PER_TICK {
            let Some((slot, req)) = self.relay.next_request() else {
                break;
            };
            let sensor_ok = self.have_robot
                && self
                    .last_arrival_ns
                    .is_some_and(|t| now_ns.saturating_sub(t) <= self.stale_after_ns);
            let code = if req.layout_version == LAYOUT_VERSION {
                match ControlKind::from_u32(req.kind) {
                    Some(ControlKind::Arm) => {
                        let goal = (req.use_current_goal == 0).then_some(&req.goal);
                        self.servo
                            .arm(goal, sensor_ok)
                            .err()
                            .map_or(refusal::NONE, reach_core::servo::Refusal::code)
                    }
                    Some(ControlKind::Disarm) => {
                        self.servo.disarm();
                        // Halt at once, even before the next sample.
                        self.last_output = Some(self.servo.disarmed_output());
                        refusal::NONE
                    }
                    Some(ControlKind::Teach) => self
                        .servo
                        .teach(sensor_ok)
                        .err()
                        .map_or(refusal::NONE, reach_core::servo::Refusal::code),
                    Some(ControlKind::GetStatus) => refusal::NONE,
                    None => refusal::BAD_REQUEST,
                }
            } else {
                refusal::BAD_REQUEST
            };
            let armed = self.servo.armed();
            let response = ControlResponse {
                layout_version: LAYOUT_VERSION,
                accepted: u32::from(code == refusal::NONE),
                refusal: code,
                armed: u32::from(armed),
                goal: self.servo.goal(),
                status: self.last_status,
            };
            self.relay.answer(slot, response);
            self.event(Event::Control {
                kind: req.kind,
                refusal: code,
                armed,
            });
        }
    }

    /// Records the work of the tick that just ended (wake-up to its last
    /// publish), wall and loop-thread CPU time, for the next status: a tick
    /// whose CPU time exceeds `period_ns` is an overrun, the loop's own
    /// doing. `allocations` are the loop thread's in the tick: beyond the
    /// command's one loan they are iceoryx2 connection work.
    pub fn record_work(&mut self, wall_ns: u64, cpu_ns: u64, period_ns: u64, allocations: u64) {
        self.last_work_ns = wall_ns;
        self.last_work_cpu_ns = cpu_ns;
        self.max_work_cpu_ns = self.max_work_cpu_ns.max(cpu_ns);
        if cpu_ns > period_ns {
            self.counters.overruns += 1;
        }
        if allocations > LOANS_PER_TICK {
            self.counters.connection_ticks += 1;
            self.max_connection_work_cpu_ns = self.max_connection_work_cpu_ns.max(cpu_ns);
        }
    }

    /// The state after the last tick.
    #[must_use]
    pub const fn state(&self) -> ServoState {
        self.state
    }

    fn event(&self, e: Event) {
        if self.events.push(e).is_err() {
            self.shared.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// One loop iteration. Returns the state it published.
    pub fn tick(&mut self, ports: &Ports, timing: TickTiming) -> ServoState {
        self.counters.ticks += 1;
        let mut late_ns = timing.wake_ns as i64 - timing.deadline_ns as i64;
        if timing.by_deadline && late_ns > timing.period_ns as i64 {
            self.counters.deadline_misses += 1;
            self.consecutive_misses += 1;
        } else {
            self.consecutive_misses = 0;
        }

        // The stripe first, then the robot state: the robot side publishes
        // its state before the sample, so a sample seen here always has the
        // state that preceded it seen too (the other order could take a
        // sample whose state arrives a tick later, and drop it unanswered).
        let mut newest = None;
        while let Ok(Some(sample)) = ports.stripe.receive() {
            newest = Some(sample);
        }
        while let Ok(Some(sample)) = ports.robot.receive() {
            self.robot = *sample.payload();
            self.have_robot = true;
        }
        self.serve_control(timing.wake_ns);

        let mut twist = Twist::default();
        let mut halt = true;
        let mut overridden = false;
        let state;
        // A sample whose seq or stamp does not advance is an old one
        // republished (a frozen sensor): not fresh input, not stepped on.
        let repeated = newest.as_ref().is_some_and(|s| {
            self.last_sample
                .is_some_and(|(seq, stamp)| s.header.seq <= seq || s.header.stamp_ns <= stamp)
        });
        if repeated {
            self.counters.rejected_repeated += 1;
            if self.counters.rejected_repeated.is_power_of_two() {
                self.event(Event::Rejected(Rejection::Repeated));
            }
        }
        // Another layout cannot open the typed services at all; a header
        // that says otherwise is refused here, before the servo sees it.
        let foreign = newest.as_ref().is_some_and(|s| {
            s.header.layout_version != LAYOUT_VERSION
                || (self.have_robot && self.robot.header.layout_version != LAYOUT_VERSION)
        });
        if foreign && !repeated {
            Rejection::Layout.count(&mut self.counters);
            self.event(Event::Rejected(Rejection::Layout));
            self.last_arrival_ns = Some(timing.wake_ns);
            self.last_output = Some(Output::refused(Rejection::Layout, *self.servo.report()));
        }
        if let Some(sample) = newest
            .as_ref()
            .filter(|_| self.have_robot && !repeated && !foreign)
        {
            self.last_arrival_ns = Some(timing.wake_ns);
            self.last_sample = Some((sample.header.seq, sample.header.stamp_ns));
            if !timing.by_deadline {
                late_ns = timing.wake_ns as i64 - sample.header.stamp_ns as i64;
            }
            let start = monotonic_ns();
            let out = self.servo.step(&Inputs {
                sample: sample.payload(),
                robot: &self.robot,
            });
            self.last_step_ns = monotonic_ns().saturating_sub(start);
            self.source = (
                sample.header.seq,
                sample.header.stamp_ns,
                self.robot.header.seq,
            );
            self.last_sim_time_ns = sample.header.sim_time_ns;
            if let Some(why) = out.rejection {
                self.event(Event::Rejected(why));
            }
            self.last_output = Some(out);
        }
        drop(newest);
        let age = self
            .last_arrival_ns
            .map(|t| timing.wake_ns.saturating_sub(t));
        match (age, self.last_output) {
            (Some(a), _) if a > self.stale_after_ns => {
                self.counters.stale_ticks += 1;
                overridden = true;
                if self.state != ServoState::Halted {
                    self.event(Event::Stale { age_ns: a });
                }
                state = ServoState::Halted;
            }
            (Some(_), Some(out)) => {
                twist.linear_m_s = out.twist.v.into();
                twist.angular_rad_s = out.twist.w.into();
                halt = out.halt;
                state = out.state;
            }
            _ => state = ServoState::WaitingForSensor,
        }
        let state = if self.consecutive_misses >= self.max_consecutive_misses {
            if self.consecutive_misses == self.max_consecutive_misses {
                self.event(Event::MissedDeadlines {
                    count: self.consecutive_misses,
                });
            }
            twist = Twist::default();
            halt = true;
            overridden = true;
            ServoState::Halted
        } else {
            state
        };
        if state == ServoState::Halted && self.state != ServoState::Halted {
            self.counters.halts += 1;
        }
        if state != self.state {
            self.event(Event::State {
                from: self.state,
                to: state,
            });
            if state == ServoState::NotIdentifiable
                && let Some(out) = self.last_output
            {
                let (std, k) = (out.report.intrinsics_std, out.report.intrinsics);
                self.event(Event::NotIdentifiable {
                    bound: core::array::from_fn(|i| std[i] / k[i].abs().max(1e-12)),
                });
            }
            self.state = state;
            self.shared.state.store(state as u32, Ordering::Relaxed);
        }
        self.publish(
            ports,
            twist,
            halt,
            overridden,
            state,
            timing.wake_ns,
            late_ns,
        );
        self.shared.heartbeat.fetch_add(1, Ordering::Release);
        state
    }

    fn publish(
        &mut self,
        ports: &Ports,
        twist: Twist,
        halt: bool,
        overridden: bool,
        state: ServoState,
        now_ns: u64,
        late_ns: i64,
    ) {
        self.command_seq += 1;
        let command = TwistCommand {
            // Stamped as it leaves: the robot side measures transport from here.
            header: Header::new(self.command_seq, monotonic_ns(), self.last_sim_time_ns),
            source_seq: self.source.0,
            source_stamp_ns: self.source.1,
            source_robot_seq: self.source.2,
            twist_in_camera: if halt { Twist::default() } else { twist },
            flags: if halt { COMMAND_HALT } else { COMMAND_VALID }
                | if overridden {
                    COMMAND_SAFETY_OVERRIDE
                } else {
                    0
                },
            state: state as u32,
        };
        let sent = ports
            .command
            .loan_uninit()
            .map(|s| s.write_payload(command))
            .map(iceoryx2::sample_mut::SampleMut::send);
        if matches!(sent, Ok(Ok(_))) {
            // A listener that is gone or full is not the loop's problem.
            let _ = ports.command_ready.notify();
        } else {
            self.counters.publish_failures += 1;
            self.event(Event::PublishFailed);
        }
        self.status_seq += 1;
        let mut status = ServoStatus {
            header: Header::new(self.status_seq, now_ns, self.last_sim_time_ns),
            ..ServoStatus::default()
        };
        if let Some(out) = &self.last_output {
            out.write_status(&mut status);
        } else {
            let report = self.servo.report();
            status.sheet_count = report.sheets as u32;
            status
                .features_goal
                .copy_from_slice(report.features_goal.as_slice());
            status.tau_goal = report.tau_goal;
            status.intrinsics = report.intrinsics;
        }
        status.state = state as u32;
        status.twist_in_camera = command.twist_in_camera;
        status.step_ns = self.last_step_ns;
        status.late_ns = late_ns;
        status.work_ns = self.last_work_ns;
        status.work_cpu_ns = self.last_work_cpu_ns;
        status.max_work_cpu_ns = self.max_work_cpu_ns;
        status.max_connection_work_cpu_ns = self.max_connection_work_cpu_ns;
        // The servo counts what it judges; the loop what the transport
        // shows (layout, repeats) and its own timing.
        let (statuses_dropped, relay_failures) = self.relay.failures();
        let l = &self.counters;
        status.counters = Counters {
            ticks: l.ticks,
            stale_ticks: l.stale_ticks,
            deadline_misses: l.deadline_misses,
            halts: l.halts,
            overruns: l.overruns,
            connection_ticks: l.connection_ticks,
            publish_failures: l.publish_failures + statuses_dropped + relay_failures,
            rejected_layout: l.rejected_layout,
            rejected_repeated: l.rejected_repeated,
            loop_heap_allocations: crate::pool_alloc::heap_allocations_in_loop(),
            loop_pool_allocations: crate::pool_alloc::pool_allocations(),
            ..*self.servo.counters()
        };
        self.last_status = status;
        self.relay.push_status(status);
    }

    /// The stop path: one zero twist with the halt flag.
    pub fn publish_final_halt(&mut self, ports: &Ports) {
        let now = monotonic_ns();
        self.publish(
            ports,
            Twist::default(),
            true,
            true,
            ServoState::Halted,
            now,
            0,
        );
    }
}

/// Sleeps until `deadline_ns` on CLOCK_MONOTONIC (absolute, so it never drifts).
pub fn sleep_until(deadline_ns: u64) {
    let ts = rustix::time::Timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as i64,
        tv_nsec: (deadline_ns % 1_000_000_000) as i64,
    };
    while let Err(e) =
        rustix::thread::clock_nanosleep_absolute(rustix::thread::ClockId::Monotonic, &ts)
    {
        if e != rustix::io::Errno::INTR {
            break;
        }
    }
}

/// How [`run`] drives the loop.
#[derive(Debug, Clone, Copy)]
pub struct LoopOptions {
    /// The tick period (the deadline spacing in every trigger mode), ns.
    pub period_ns: u64,
    /// What wakes the loop.
    pub trigger: Trigger,
    /// Return after this many ticks (tests and benches); `None`: until stop.
    pub max_ticks: Option<u64>,
    /// Test hook: stall the loop (heartbeat stops) after this many ticks,
    /// still honouring stop.
    pub freeze_after_ticks: Option<u64>,
}

/// Waits for the next tick. Returns the wake time and whether the deadline
/// (rather than a sample) woke the loop.
fn wait(ports: &Ports, trigger: Trigger, deadline_ns: u64) -> (u64, bool) {
    match trigger {
        Trigger::Timer => {
            sleep_until(deadline_ns);
            (monotonic_ns(), true)
        }
        Trigger::Sample | Trigger::Spin => loop {
            // A notification may belong to a sample an earlier tick already
            // took; wake only for a sample that is really there.
            if ports.stripe.has_samples().unwrap_or(false) {
                return (monotonic_ns(), false);
            }
            let now = monotonic_ns();
            if now >= deadline_ns {
                return (now, true);
            }
            if trigger == Trigger::Sample {
                let timeout = core::time::Duration::from_nanos(deadline_ns - now);
                let _ = crate::ipc::wait_for_event(&ports.sample_ready, timeout);
            } else {
                core::hint::spin_loop();
            }
        },
    }
}

/// The loop driver the binary runs: until `shared.stop` (or `max_ticks`),
/// then the final halt. Its thread is the loop thread for the allocator's
/// accounting from the first wait on.
pub fn run(ports: &Ports, control: &mut ControlLoop, options: LoopOptions) {
    let shared = Arc::clone(&control.shared);
    let period_ns = options.period_ns;
    // Drain notifications that predate the loop, so the first wait is real.
    let _ = ports.sample_ready.try_wait(|_| {});
    let _ = ports.stripe.update_connections();
    let _ = ports.robot.update_connections();
    crate::pool_alloc::register_loop_thread();
    let mut deadline = monotonic_ns() + period_ns;
    let mut ticks = 0u64;
    loop {
        let (wake_ns, by_deadline) = wait(ports, options.trigger, deadline);
        let wake_cpu_ns = crate::ipc::thread_cpu_ns();
        let wake_allocations =
            crate::pool_alloc::pool_allocations() + crate::pool_alloc::heap_allocations_in_loop();
        if shared.stop.load(Ordering::Acquire) {
            break;
        }
        control.tick(
            ports,
            TickTiming {
                wake_ns,
                deadline_ns: deadline,
                period_ns,
                by_deadline,
            },
        );
        control.record_work(
            monotonic_ns().saturating_sub(wake_ns),
            crate::ipc::thread_cpu_ns().saturating_sub(wake_cpu_ns),
            period_ns,
            (crate::pool_alloc::pool_allocations() + crate::pool_alloc::heap_allocations_in_loop())
                .saturating_sub(wake_allocations),
        );
        ticks += 1;
        if options.max_ticks.is_some_and(|n| ticks >= n) {
            break;
        }
        if options.freeze_after_ticks.is_some_and(|n| ticks >= n) {
            while !shared.stop.load(Ordering::Acquire) {
                sleep_until(monotonic_ns() + 5_000_000);
            }
            break;
        }
        if by_deadline {
            deadline += period_ns;
            // After an overrun, skip the missed deadlines instead of bursting.
            while deadline <= wake_ns {
                deadline += period_ns;
            }
        } else {
            // A sample started this tick. The next deadline is one and a half
            // periods on, so a sensor at the loop rate with some jitter
            // wakes the loop itself, and the deadline only fires when
            // samples really stop (the stale-input halt keeps its timing).
            deadline = wake_ns + period_ns + period_ns / 2;
        }
    }
    control.publish_final_halt(ports);
    crate::pool_alloc::unregister_loop_thread();
}
