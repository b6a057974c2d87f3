//! The operator's requests on `{ns}/control`, as the loop applies them, and
//! their record on `{ns}/control_log` (what `reach replay` applies again).

use super::{ControlLoop, Event, MAX_CONTROL_REQUESTS_PER_TICK};
use ipc_types::{
    ControlKind, ControlRecord, ControlRequest, ControlResponse, Header, LAYOUT_VERSION,
    ServoStatus, refusal,
};
use reach_core::servo::Servo;

/// Applies one request to `servo` as reachd's loop does, `sensor_live`
/// being the loop's judgement of the sensor at that moment; returns the
/// [`refusal`] code (`refusal::NONE`: accepted). The one implementation
/// reachd and `reach replay` share. An accepted Disarm also makes the loop
/// halt at once, before the next sample (the loop's part, not the servo's).
pub fn apply_request(servo: &mut Servo, request: &ControlRequest, sensor_live: bool) -> u32 {
    if request.layout_version != LAYOUT_VERSION {
        return refusal::BAD_REQUEST;
    }
    match ControlKind::from_u32(request.kind) {
        Some(ControlKind::Arm) => {
            let goal = (request.use_current_goal == 0).then_some(&request.goal);
            servo
                .arm(goal, sensor_live)
                .err()
                .map_or(refusal::NONE, reach_core::servo::Refusal::code)
        }
        Some(ControlKind::Disarm) => {
            servo.disarm();
            refusal::NONE
        }
        Some(ControlKind::Teach) => servo
            .teach(sensor_live)
            .err()
            .map_or(refusal::NONE, reach_core::servo::Refusal::code),
        Some(ControlKind::GetStatus) => refusal::NONE,
        Some(ControlKind::MoveTo) => match ipc_types::MoveTarget::of(request) {
            Some(target) => servo
                .move_to(&target, sensor_live)
                .err()
                .map_or(refusal::NONE, reach_core::servo::Refusal::code),
            None => refusal::BAD_REQUEST,
        },
        None => refusal::BAD_REQUEST,
    }
}

/// The answer to a request that got `code`, from the servo after it.
#[must_use]
pub fn response(servo: &Servo, code: u32, status: ServoStatus) -> ControlResponse {
    ControlResponse {
        layout_version: LAYOUT_VERSION,
        accepted: u32::from(code == refusal::NONE),
        refusal: code,
        armed: u32::from(servo.armed()),
        goal: servo.goal(),
        status,
    }
}

impl ControlLoop {
    /// Whether the sensor is live at `now_ns`: a robot state seen and a
    /// usable sample within `stale_after`.
    fn sensor_live(&self, now_ns: u64) -> bool {
        self.have_robot
            && self
                .last_arrival_ns
                .is_some_and(|t| now_ns.saturating_sub(t) <= self.stale_after_ns)
    }

    /// Answers at most [`MAX_CONTROL_REQUESTS_PER_TICK`] requests of
    /// `{ns}/control` (handed over by the relay) and hands each, with its
    /// answer and tick, to the relay for `{ns}/control_log`; never waits.
    /// `now_ns` judges whether the sensor is live.
    pub(super) fn serve_control(&mut self, now_ns: u64) {
        for _ in 0..MAX_CONTROL_REQUESTS_PER_TICK {
            let Some((slot, request)) = self.relay.next_request() else {
                break;
            };
            let sensor_live = self.sensor_live(now_ns);
            let code = apply_request(&mut self.servo, &request, sensor_live);
            if code == refusal::NONE && request.kind == ControlKind::Disarm as u32 {
                // Halt at once, even before the next sample.
                self.last_output = Some(self.servo.disarmed_output());
            }
            let answer = response(&self.servo, code, self.last_status);
            self.relay.answer(slot, answer);
            self.control_seq += 1;
            self.relay.push_record(ControlRecord {
                header: Header::new(self.control_seq, now_ns, self.last_sim_time_ns),
                tick: self.counters.ticks,
                sensor_live: u32::from(sensor_live),
                reserved: 0,
                request,
                response: answer,
            });
            self.event(Event::Control {
                kind: request.kind,
                refusal: code,
                armed: answer.armed != 0,
            });
        }
    }
}
