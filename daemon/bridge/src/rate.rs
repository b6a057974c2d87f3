//! Forwarding at a configured rate.

/// Forwards a stream at most `hz` times a second (`None`: every message).
#[derive(Debug, Clone, Copy)]
pub struct Limiter {
    period_ns: Option<u64>,
    next_ns: u64,
}

impl Limiter {
    /// A limiter for `hz` (`None`: full rate).
    #[must_use]
    pub fn new(hz: Option<f64>) -> Self {
        Self {
            period_ns: hz.map(|h| (1e9 / h).round() as u64),
            next_ns: 0,
        }
    }

    /// Full rate: every message goes.
    #[must_use]
    pub const fn full(&self) -> bool {
        self.period_ns.is_none()
    }

    /// When the next message may go (`None`: at full rate, always).
    #[must_use]
    pub const fn next_due_ns(&self) -> Option<u64> {
        match self.period_ns {
            Some(_) => Some(self.next_ns),
            None => None,
        }
    }

    /// Whether a message arriving at `now_ns` is forwarded. The schedule
    /// advances by whole periods, so the average rate is the configured
    /// one even when messages arrive with jitter.
    pub fn admit(&mut self, now_ns: u64) -> bool {
        let Some(p) = self.period_ns else {
            return true;
        };
        if now_ns < self.next_ns {
            return false;
        }
        self.next_ns = if now_ns - self.next_ns > p {
            now_ns + p
        } else {
            self.next_ns + p
        };
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fifty_hertz_of_a_kilohertz_stream_is_one_in_twenty() {
        let mut l = Limiter::new(Some(50.0));
        let admitted = (0..10_000u64)
            .filter(|i| l.admit(i * 1_000_000 + (i % 7) * 50_000))
            .count();
        assert!((499..=501).contains(&admitted), "{admitted}");
    }

    #[test]
    fn full_rate_forwards_everything() {
        let mut l = Limiter::new(None);
        assert!((0..1000).all(|i| l.admit(i)));
    }
}
