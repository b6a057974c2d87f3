//! What wakes the loop (`trigger` in reachd.toml).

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

/// A trigger name that is none of the known ones.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not one of: timer, sample, spin")]
pub struct UnknownTrigger(pub String);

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
    type Err = UnknownTrigger;

    fn from_str(s: &str) -> Result<Self, UnknownTrigger> {
        [Self::Timer, Self::Sample, Self::Spin]
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| UnknownTrigger(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_parses_back_and_others_are_refused_by_name() {
        for t in [Trigger::Timer, Trigger::Sample, Trigger::Spin] {
            assert_eq!(t.name().parse::<Trigger>(), Ok(t));
        }
        let err = "fast".parse::<Trigger>().unwrap_err();
        assert_eq!(err, UnknownTrigger("fast".into()));
        assert!(err.to_string().contains("`fast`"));
    }
}
