//! The tick's last stage: one `TwistCommand` on the loop's port and one
//! `ServoStatus` handed to the relay thread.

use super::{ControlLoop, Decision, Event, LoopPorts};
use crate::ipc::monotonic_ns;
use ipc_types::{
    COMMAND_HALT, COMMAND_SAFETY_OVERRIDE, COMMAND_VALID, Counters, Header, ServoState,
    ServoStatus, Twist, TwistCommand,
};

impl ControlLoop {
    /// Publishes the command of `decision` and queues its status.
    pub(super) fn publish<P: LoopPorts>(
        &mut self,
        ports: &P,
        decision: &Decision,
        now_ns: u64,
        late_ns: i64,
    ) {
        let command = self.command(decision);
        if !ports.send_command(command) {
            self.counters.publish_failures += 1;
            self.event(Event::PublishFailed);
        }
        let status = self.status(&command, decision.state, now_ns, late_ns);
        self.last_status = status;
        self.relay.push_status(status);
    }

    fn command(&mut self, d: &Decision) -> TwistCommand {
        self.command_seq += 1;
        TwistCommand {
            // Stamped as it leaves: the robot side measures transport from here.
            header: Header::new(self.command_seq, monotonic_ns(), self.last_sim_time_ns),
            source_seq: self.source.0,
            source_stamp_ns: self.source.1,
            source_robot_seq: self.source.2,
            // The robot takes its flange's twist (`[rig] hand_eye`).
            twist_in_camera: match (d.halt, &self.hand_eye) {
                (true, _) => Twist::default(),
                (false, None) => d.twist,
                (false, Some(x)) => x.flange_twist(&d.twist),
            },
            flags: if d.halt { COMMAND_HALT } else { COMMAND_VALID }
                | if d.overridden {
                    COMMAND_SAFETY_OVERRIDE
                } else {
                    0
                },
            state: d.state as u32,
        }
    }

    fn status(
        &self,
        command: &TwistCommand,
        state: ServoState,
        now_ns: u64,
        late_ns: i64,
    ) -> ServoStatus {
        let mut status = ServoStatus {
            header: Header::new(command.header.seq, now_ns, self.last_sim_time_ns),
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
        // The status speaks of the camera, whatever frame the robot takes.
        status.twist_in_camera = match &self.hand_eye {
            None => command.twist_in_camera,
            Some(x) => x.camera_twist(&command.twist_in_camera),
        };
        status.timing.step_ns = self.last_step_ns;
        status.timing.late_ns = late_ns;
        status.timing.work_ns = self.last_work_ns;
        status.timing.work_cpu_ns = self.last_work_cpu_ns;
        status.timing.max_work_cpu_ns = self.max_work_cpu_ns;
        status.timing.max_connection_work_cpu_ns = self.max_connection_work_cpu_ns;
        status.counters = self.counters_now();
        status
    }

    /// The servo counts what it judges; the loop what the transport shows
    /// (layout, repeats) and its own timing.
    fn counters_now(&self) -> Counters {
        let (dropped, relay_failures) = self.relay.failures();
        let l = &self.counters;
        Counters {
            ticks: l.ticks,
            stale_ticks: l.stale_ticks,
            deadline_misses: l.deadline_misses,
            halts: l.halts,
            overruns: l.overruns,
            connection_ticks: l.connection_ticks,
            unpaired_samples: l.unpaired_samples,
            publish_failures: l.publish_failures + dropped + relay_failures,
            rejected_layout: l.rejected_layout,
            rejected_repeated: l.rejected_repeated,
            loop_heap_allocations: crate::pool_alloc::heap_allocations_in_loop(),
            loop_pool_allocations: crate::pool_alloc::pool_allocations(),
            ..*self.servo.counters()
        }
    }

    /// The stop path: one zero twist with the halt flag.
    pub fn publish_final_halt<P: LoopPorts>(&mut self, ports: &P) {
        let decision = Decision {
            twist: Twist::default(),
            halt: true,
            overridden: true,
            state: ServoState::Halted,
        };
        self.publish(ports, &decision, monotonic_ns(), 0);
    }
}
