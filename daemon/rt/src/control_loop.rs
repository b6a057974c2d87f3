//! reachd's loop (architecture.md, reachd and Time).
//!
//! [`run`] is the loop driver the binary runs, and the one the tests run
//! (bounded by a tick count): it registers its thread with the loop
//! allocator, waits for the next tick as the configured [`Trigger`] says
//! (an absolute deadline; a new sample or the deadline; or a busy poll), and
//! calls [`ControlLoop::tick`], a pipeline of stages: count the deadline,
//! receive (drain both subscribers keeping the newest sample), serve the
//! control requests, judge the sample (repeated, foreign layout), step the
//! servo once per new stripe sample, apply the safety rules (stale input,
//! deadline misses), note the state change, publish one `TwistCommand` (and
//! notify `{ns}/command_ready`) and hand one `ServoStatus` to the relay
//! thread that publishes it (`relay`, which also brings it the control
//! requests and publishes their records). It allocates nothing, takes no
//! lock and logs nothing: events go to a bounded lock-free queue that a
//! helper thread drains, liveness to an atomic heartbeat.
//!
//! `tick` reads and writes through [`LoopPorts`], so the in-process
//! lockstep harness (`reach_launcher::lockstep`) runs this same tick.

mod control;
mod driver;
mod ports;
mod publish;
mod trigger;

pub use control::{apply_request, response};
pub use driver::{LoopOptions, run, sleep_until};
pub use ports::{LoopPorts, OpenError, Ports};
pub use trigger::{Trigger, UnknownTrigger};

use crate::ipc::monotonic_ns;
use crate::pairing::{PairingConfig, PairingMode, PoseRing, Unpaired};
use crate::relay::Relay;
use crossbeam_queue::ArrayQueue;
use ipc_types::{
    Counters, LAYOUT_VERSION, RobotState, ServoState, ServoStatus, StripeSample, Twist,
};
use reach_core::rig::HandEye;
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

/// What a tick publishes: the safety stage's verdict.
#[derive(Debug, Clone, Copy)]
struct Decision {
    twist: Twist,
    halt: bool,
    overridden: bool,
    state: ServoState,
}

/// How the transport rules judge the newest sample.
#[derive(Debug, Clone, Copy)]
struct Judged {
    /// Its seq or stamp does not advance: an old one republished.
    repeated: bool,
    /// Another layout in its header (or the robot state's).
    foreign: bool,
}

/// The loop's state: the servo plus the safety bookkeeping.
#[derive(Debug)]
pub struct ControlLoop {
    servo: Servo,
    stale_after_ns: u64,
    max_consecutive_misses: u32,
    robot: RobotState,
    have_robot: bool,
    /// `PairingMode::Interpolate`: the recent states, and the sample that
    /// waits for a state at or after its stamp (allocated once).
    pairing: PairingMode,
    ring: PoseRing,
    max_wait_ns: u64,
    /// Always `Some` but while it is stepped on (taken out and put back:
    /// no allocation).
    pending: Option<Box<StripeSample>>,
    have_pending: bool,
    /// The robot state the last step was paired with.
    paired: RobotState,
    /// The camera on the flange (`[rig] hand_eye`); `None`: the robot
    /// reports the camera itself.
    hand_eye: Option<HandEye>,
    last_arrival_ns: Option<u64>,
    last_sample: Option<(u64, u64)>,
    last_output: Option<Output>,
    source: (u64, u64, u64),
    counters: Counters,
    command_seq: u64,
    control_seq: u64,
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
            pairing: PairingMode::Latest,
            ring: PoseRing::new(PairingConfig::default().max_gap_s),
            max_wait_ns: 0,
            pending: Some(Box::default()),
            have_pending: false,
            paired: RobotState::default(),
            hand_eye: None,
            last_arrival_ns: None,
            last_sample: None,
            last_output: None,
            source: (0, 0, 0),
            counters: Counters::default(),
            command_seq: 0,
            control_seq: 0,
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

    /// A loop with its own helper queue and an [`Relay::in_process`] relay,
    /// for a harness that plays the relay's and helper's parts itself
    /// ([`Self::relay`], [`Self::take_event`]).
    #[must_use]
    pub fn in_process(servo: Servo, stale_after_s: f64, max_consecutive_misses: u32) -> Self {
        Self::new(
            servo,
            stale_after_s,
            max_consecutive_misses,
            Arc::new(Shared::default()),
            Arc::new(ArrayQueue::new(EVENT_QUEUE)),
            Relay::in_process(),
        )
    }

    /// The camera rides on the flange through `spec` (`[rig] hand_eye`):
    /// the robot's flange states are mapped to the camera's before the
    /// servo sees them, and the servo's camera twist to the flange's on
    /// the way out. The identity leaves both as they are.
    #[must_use]
    pub fn with_hand_eye(mut self, spec: &reach_config::HandEyeSpec) -> Self {
        self.hand_eye = (!spec.is_identity()).then(|| HandEye::from_spec(spec));
        self
    }

    /// Pairs samples with robot states as `config` says (the default is
    /// `latest`, the emulator's exact pairing; see [`crate::pairing`]).
    #[must_use]
    pub fn with_pairing(mut self, config: &PairingConfig) -> Self {
        self.pairing = config.mode;
        self.ring = PoseRing::new(config.max_gap_s);
        self.max_wait_ns = (config.max_wait_s * 1e9) as u64;
        self
    }

    /// The relay the loop meets (for an in-process harness: submit requests,
    /// take answers, statuses and records).
    #[must_use]
    pub const fn relay(&self) -> &Arc<Relay> {
        &self.relay
    }

    /// The next event for the helper thread, oldest first.
    #[must_use]
    pub fn take_event(&self) -> Option<Event> {
        self.events.pop()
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

    /// The servo (read-only: its report and diagnostics).
    #[must_use]
    pub const fn servo(&self) -> &Servo {
        &self.servo
    }

    /// What the servo last returned (a step, a refusal by the loop's layout
    /// rule, or the halt of a Disarm); `None` before the first sample.
    #[must_use]
    pub const fn last_output(&self) -> Option<&Output> {
        self.last_output.as_ref()
    }

    /// The robot state the last step used: the newest state (`latest`) or
    /// the pose interpolated at the sample's stamp (`interpolate`).
    #[must_use]
    pub const fn paired_robot(&self) -> &RobotState {
        &self.paired
    }

    /// The status of the last tick, as handed to the relay.
    #[must_use]
    pub const fn last_status(&self) -> &ServoStatus {
        &self.last_status
    }

    fn event(&self, e: Event) {
        if self.events.push(e).is_err() {
            self.shared.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// One loop iteration. Returns the state it published.
    pub fn tick<P: LoopPorts>(&mut self, ports: &P, timing: TickTiming) -> ServoState {
        let mut late_ns = self.count_deadline(timing);
        // The stripe first, then the robot state: the robot side publishes
        // its state before the sample, so a sample seen here always has the
        // state that preceded it seen too (the other order could take a
        // sample whose state arrives a tick later, and drop it unanswered).
        let newest = ports.newest_stripe();
        while let Some(robot) = ports.next_robot() {
            self.robot = robot;
            self.have_robot = true;
            if self.pairing == PairingMode::Interpolate {
                self.ring.push(&robot);
            }
        }
        self.serve_control(timing.wake_ns);
        let fresh = newest.as_deref().filter(|sample| {
            let judged = self.judge(sample, timing.wake_ns);
            !judged.repeated && !judged.foreign
        });
        match (self.pairing, fresh) {
            (PairingMode::Latest, Some(sample)) if self.have_robot => {
                let robot = self.robot;
                self.step_on(sample, &robot, timing, &mut late_ns);
            }
            (PairingMode::Latest, _) => {}
            (PairingMode::Interpolate, fresh) => self.pair_and_step(fresh, timing, &mut late_ns),
        }
        drop(newest);
        let decision = self.safety(timing.wake_ns);
        self.note_state(decision.state);
        self.publish(ports, &decision, timing.wake_ns, late_ns);
        self.shared.heartbeat.fetch_add(1, Ordering::Release);
        decision.state
    }

    /// Counts the tick and its deadline miss; returns its lateness.
    fn count_deadline(&mut self, timing: TickTiming) -> i64 {
        self.counters.ticks += 1;
        let late_ns = timing.wake_ns as i64 - timing.deadline_ns as i64;
        if timing.by_deadline && late_ns > timing.period_ns as i64 {
            self.counters.deadline_misses += 1;
            self.consecutive_misses += 1;
        } else {
            self.consecutive_misses = 0;
        }
        late_ns
    }

    /// The transport rules: a repeated sample is counted and not stepped on;
    /// a foreign layout is refused here, before the servo sees it, and counts
    /// as arrived input (so it does not read as a stale sensor).
    fn judge(&mut self, sample: &StripeSample, now_ns: u64) -> Judged {
        // A sample whose seq or stamp does not advance is an old one
        // republished (a frozen sensor): not fresh input, not stepped on.
        let repeated = self.last_sample.is_some_and(|(seq, stamp)| {
            sample.header.seq <= seq || sample.header.stamp_ns <= stamp
        });
        if repeated {
            self.counters.rejected_repeated += 1;
            if self.counters.rejected_repeated.is_power_of_two() {
                self.event(Event::Rejected(Rejection::Repeated));
            }
        }
        // Another layout cannot open the typed services at all; a header
        // that says otherwise is refused here.
        let foreign = sample.header.layout_version != LAYOUT_VERSION
            || (self.have_robot && self.robot.header.layout_version != LAYOUT_VERSION);
        if foreign && !repeated {
            Rejection::Layout.count(&mut self.counters);
            self.event(Event::Rejected(Rejection::Layout));
            self.last_arrival_ns = Some(now_ns);
            self.last_output = Some(Output::refused(Rejection::Layout, *self.servo.report()));
        }
        Judged { repeated, foreign }
    }

    /// `PairingMode::Interpolate`: steps on the fresh sample with the pose
    /// at its stamp, or on the waiting one once a state at or after its
    /// stamp has come; a fresh sample that cannot be paired yet waits in
    /// its place (the older one, if it still cannot be paired, is passed
    /// over and counted unpaired). One step per tick at most.
    fn pair_and_step(&mut self, fresh: Option<&StripeSample>, timing: TickTiming, late: &mut i64) {
        if let Some(sample) = fresh {
            match self.ring.at_stamp(sample.header.stamp_ns) {
                Ok(robot) => {
                    self.have_pending = false;
                    self.step_on(sample, &robot, timing, late);
                    return;
                }
                Err(Unpaired::NotYet) => {
                    // The waiting sample may have been paired since; it is
                    // stepped on first, the fresh one waits.
                    if self.have_pending && !self.step_on_pending(timing, late) {
                        // Passed over for the fresh one, never paired.
                        self.counters.unpaired_samples += 1;
                    }
                    if let Some(p) = self.pending.as_deref_mut() {
                        *p = *sample;
                        self.have_pending = true;
                    }
                    return;
                }
                Err(Unpaired::Never) => self.counters.unpaired_samples += 1,
            }
        }
        if self.have_pending && !self.step_on_pending(timing, late) {
            let stamp = self.pending.as_ref().map_or(0, |p| p.header.stamp_ns);
            let waited = timing.wake_ns.saturating_sub(stamp);
            if waited > self.max_wait_ns || self.ring.at_stamp(stamp) == Err(Unpaired::Never) {
                self.have_pending = false;
                self.counters.unpaired_samples += 1;
            }
        }
    }

    /// Steps on the waiting sample if it pairs now; whether it did.
    fn step_on_pending(&mut self, timing: TickTiming, late: &mut i64) -> bool {
        let Some(pending) = self.pending.take() else {
            return false;
        };
        let paired = self.ring.at_stamp(pending.header.stamp_ns);
        if let Ok(robot) = paired {
            self.have_pending = false;
            self.step_on(&pending, &robot, timing, late);
        }
        self.pending = Some(pending);
        paired.is_ok()
    }

    /// `Servo::step` on a fresh sample and the robot state paired with it.
    fn step_on(
        &mut self,
        sample: &StripeSample,
        robot: &RobotState,
        timing: TickTiming,
        late_ns: &mut i64,
    ) {
        self.last_arrival_ns = Some(timing.wake_ns);
        self.last_sample = Some((sample.header.seq, sample.header.stamp_ns));
        if !timing.by_deadline {
            *late_ns = timing.wake_ns as i64 - sample.header.stamp_ns as i64;
        }
        let start = monotonic_ns();
        let mapped;
        let robot = match &self.hand_eye {
            Some(x) => {
                mapped = x.camera_state(robot);
                &mapped
            }
            None => robot,
        };
        let out = self.servo.step(&Inputs { sample, robot });
        self.paired = *robot;
        self.last_step_ns = monotonic_ns().saturating_sub(start);
        self.source = (sample.header.seq, sample.header.stamp_ns, robot.header.seq);
        self.last_sim_time_ns = sample.header.sim_time_ns;
        if let Some(why) = out.rejection {
            self.event(Event::Rejected(why));
        }
        self.last_output = Some(out);
    }

    /// The safety rules over the servo's last output: stale input halts,
    /// so do too many deadline misses in a row.
    fn safety(&mut self, now_ns: u64) -> Decision {
        let mut d = Decision {
            twist: Twist::default(),
            halt: true,
            overridden: false,
            state: ServoState::WaitingForSensor,
        };
        let age = self.last_arrival_ns.map(|t| now_ns.saturating_sub(t));
        match (age, self.last_output) {
            (Some(a), _) if a > self.stale_after_ns => {
                self.counters.stale_ticks += 1;
                d.overridden = true;
                if self.state != ServoState::Halted {
                    self.event(Event::Stale { age_ns: a });
                }
                d.state = ServoState::Halted;
            }
            (Some(_), Some(out)) => {
                d.twist.linear_m_s = out.twist.v.into();
                d.twist.angular_rad_s = out.twist.w.into();
                d.halt = out.halt;
                d.state = out.state;
            }
            _ => {}
        }
        if self.consecutive_misses >= self.max_consecutive_misses {
            if self.consecutive_misses == self.max_consecutive_misses {
                self.event(Event::MissedDeadlines {
                    count: self.consecutive_misses,
                });
            }
            d = Decision {
                twist: Twist::default(),
                halt: true,
                overridden: true,
                state: ServoState::Halted,
            };
        }
        d
    }

    /// Counts halts and reports a change of state.
    fn note_state(&mut self, state: ServoState) {
        if state == ServoState::Halted && self.state != ServoState::Halted {
            self.counters.halts += 1;
        }
        if state == self.state {
            return;
        }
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
}
