//! The timing rules of reachd and of the simulated robot, judged in the
//! run's own stamps (reachd's status stamps its tick's wake-up and carries
//! how late that was against its deadline; the robot's state carries sim
//! time), never by the test's clock: a loaded machine changes when things
//! happen, not whether the rule held.

use ipc_types::{RobotState, ServoState, ServoStatus};

/// A halt for stale input, found in a run's statuses.
#[derive(Debug, Clone, Copy)]
pub struct StaleHalt {
    /// Index of the last status whose tick took a fresh sample.
    pub fresh: usize,
    /// Index of the first status after it that counts a stale tick.
    pub halt: usize,
    /// Wake-up of the halting tick minus that of the fresh one, ns.
    pub age_ns: u64,
    /// The halting tick's deadline minus the fresh tick's wake-up, ns.
    pub deadline_age_ns: i64,
}

/// Whether status `b` (the next one after `a`) took a new sample: its
/// sample's sim time or the used-sample count moved.
fn took_a_sample(a: &ServoStatus, b: &ServoStatus) -> bool {
    b.header.sim_time_ns != a.header.sim_time_ns
        || b.counters.samples_used != a.counters.samples_used
}

/// Finds the first stale halt in `statuses` at or after index `from` (the
/// fresh tick before it may be earlier), and
/// checks it against reachd's rule: a tick halts for stale input when its
/// wake-up is more than `stale_after_ns` after the tick that took the last
/// fresh sample; the first such tick halts (not a later one), and a
/// timer loop with `period_ns` has its deadline no later than
/// `stale_after_ns + period_ns` after that fresh tick, however late the
/// machine woke it. Errors say which part failed.
///
/// # Errors
/// No stale halt, statuses missing around it, or the rule broken.
pub fn check_stale_halt(
    statuses: &[ServoStatus],
    from: usize,
    stale_after_ns: u64,
    period_ns: u64,
) -> Result<StaleHalt, String> {
    let halt = (from.max(1)..statuses.len())
        .find(|&i| statuses[i].counters.stale_ticks > statuses[i - 1].counters.stale_ticks)
        .ok_or("no stale halt in the statuses")?;
    let fresh = (1..=halt)
        .rev()
        .find(|&i| took_a_sample(&statuses[i - 1], &statuses[i]))
        .ok_or("no fresh sample before the stale halt")?;
    let contiguous = statuses[fresh..=halt]
        .windows(2)
        .all(|w| w[1].header.seq == w[0].header.seq + 1);
    if !contiguous {
        return Err(format!(
            "the probe missed statuses between seq {} and {}: the rule cannot be judged",
            statuses[fresh].header.seq, statuses[halt].header.seq
        ));
    }
    let (f, h) = (&statuses[fresh], &statuses[halt]);
    let age_ns = h.header.stamp_ns.saturating_sub(f.header.stamp_ns);
    let deadline_ns = h.header.stamp_ns as i64 - h.timing.late_ns;
    let deadline_age_ns = deadline_ns - f.header.stamp_ns as i64;
    let found = StaleHalt {
        fresh,
        halt,
        age_ns,
        deadline_age_ns,
    };
    if ServoState::from_u32(h.state) != ServoState::Halted
        || h.twist_in_camera.linear_m_s != [0.0; 3]
        || h.twist_in_camera.angular_rad_s != [0.0; 3]
    {
        return Err(format!("the stale tick did not halt: {found:?}"));
    }
    if age_ns <= stale_after_ns {
        return Err(format!(
            "halted {age_ns} ns after the fresh tick, not more than stale_after {stale_after_ns} ns: {found:?}"
        ));
    }
    if halt > fresh + 1 {
        let before = &statuses[halt - 1];
        let before_age = before.header.stamp_ns.saturating_sub(f.header.stamp_ns);
        if before_age > stale_after_ns {
            return Err(format!(
                "the tick before the halt was already {before_age} ns past the fresh one \
                 (stale_after {stale_after_ns} ns) and did not halt: {found:?}"
            ));
        }
    }
    if deadline_age_ns > (stale_after_ns + period_ns) as i64 {
        return Err(format!(
            "the halting tick's deadline is {deadline_age_ns} ns after the fresh tick, \
             beyond stale_after + one period ({} ns): {found:?}",
            stale_after_ns + period_ns
        ));
    }
    Ok(found)
}

/// The robot brought to rest after its commands stopped, in sim time.
#[derive(Debug, Clone, Copy)]
pub struct RobotRest {
    /// Sim time of the first state that reports the last command applied, s.
    pub applied_s: f64,
    /// Sim time of the first state after it with zero twist, s.
    pub rest_s: f64,
    /// The largest linear and angular speed reported in between.
    pub peak: (f64, f64),
}

/// The last command the robot applied in `states` (by
/// `applied_command_seq`), when it first reported it, and when it first
/// reported zero twist after it; `None` when it never came to rest.
#[must_use]
pub fn robot_rest(states: &[RobotState]) -> Option<RobotRest> {
    let last_seq = states.iter().map(|r| r.applied_command_seq).max()?;
    let first = states
        .iter()
        .position(|r| r.applied_command_seq == last_seq)?;
    let norm = |x: &[f64; 3]| x.iter().map(|c| c * c).sum::<f64>().sqrt();
    let mut peak = (0.0f64, 0.0f64);
    for r in &states[first..] {
        let (v, w) = (
            norm(&r.twist_in_camera.linear_m_s),
            norm(&r.twist_in_camera.angular_rad_s),
        );
        if v == 0.0 && w == 0.0 {
            return Some(RobotRest {
                applied_s: states[first].header.sim_time_ns as f64 * 1e-9,
                rest_s: r.header.sim_time_ns as f64 * 1e-9,
                peak,
            });
        }
        peak = (peak.0.max(v), peak.1.max(w));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Statuses of a 1 ms timer loop: a fresh sample each tick until tick
    /// `last_fresh`, then stale ticks from `halt_at`; `late_ns` on every tick.
    fn run(last_fresh: u64, halt_at: u64, late_ns: i64) -> Vec<ServoStatus> {
        (1..=halt_at + 5)
            .map(|k| {
                let mut s = ServoStatus::default();
                s.header.seq = k;
                s.header.stamp_ns = k * 1_000_000 + late_ns as u64;
                s.timing.late_ns = late_ns;
                s.header.sim_time_ns = k.min(last_fresh) * 1_000_000;
                s.counters.samples_used = k.min(last_fresh);
                s.counters.stale_ticks = (k + 1).saturating_sub(halt_at);
                s.state = if k >= halt_at {
                    ServoState::Halted as u32
                } else {
                    s.twist_in_camera.linear_m_s = [0.01, 0.0, 0.0];
                    ServoState::Servoing as u32
                };
                s
            })
            .collect()
    }

    #[test]
    fn the_first_tick_past_stale_after_passes_and_others_fail() {
        // stale_after 50 ms: the fresh tick is 10, the first tick past it 61.
        let ok = check_stale_halt(&run(10, 61, 300_000), 0, 50_000_000, 1_000_000).unwrap();
        assert_eq!((ok.fresh, ok.halt), (9, 60));
        assert_eq!(ok.age_ns, 51_000_000);
        assert_eq!(ok.deadline_age_ns, 50_700_000);
        // A halt at tick 60 is at stale_after, too early.
        assert!(check_stale_halt(&run(10, 60, 0), 0, 50_000_000, 1_000_000).is_err());
        // A halt at 63: ticks 61 and 62 were stale and did not halt.
        assert!(check_stale_halt(&run(10, 63, 0), 0, 50_000_000, 1_000_000).is_err());
        // A missing status makes the rule unjudgeable, not passed.
        let mut gap = run(10, 61, 0);
        gap.remove(30);
        assert!(check_stale_halt(&gap, 0, 50_000_000, 1_000_000).is_err());
    }

    #[test]
    fn rest_is_the_first_zero_twist_after_the_last_applied_command() {
        let states: Vec<RobotState> = (0..10u64)
            .map(|k| {
                let mut r = RobotState::default();
                r.header.sim_time_ns = k * 1_000_000;
                r.applied_command_seq = k.min(3);
                r.twist_in_camera.linear_m_s = [if k < 7 { 0.1 } else { 0.0 }, 0.0, 0.0];
                r
            })
            .collect();
        let rest = robot_rest(&states).unwrap();
        assert!((rest.applied_s - 0.003).abs() < 1e-12);
        assert!((rest.rest_s - 0.007).abs() < 1e-12);
        assert!((rest.peak.0 - 0.1).abs() < 1e-12);
    }
}
