//! reachd's configuration file (architecture.md, reachd; style.md §12).
//!
//! Found in this order: `--config FILE`, then `$REACH_CONFIG`, then
//! `/etc/reach/reachd.toml`, then the compiled-in defaults (method.md's
//! `workcell`). Every key is validated at start; a bad one is named with
//! its allowed range and reachd exits with code 2.

use reach_config::{ConfigError, count_in_range, in_range, in_range_open_low};
use reach_core::servo::ServoConfig;
use std::path::{Path, PathBuf};

/// Real-time options; each refused one is a logged warning, not a failure.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    /// Lock all memory (mlockall) so the loop never page-faults.
    pub mlockall: bool,
    /// SCHED_FIFO priority of the loop thread, 1..=99; 0 leaves the default scheduler.
    pub fifo_priority: u32,
    /// CPUs the loop thread may run on; empty leaves the default.
    pub cpu_affinity: Vec<usize>,
}

/// The whole daemon config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonConfig {
    /// Service namespace (overridden by `--namespace` / `REACH_NAMESPACE`).
    #[serde(default = "default_namespace")]
    pub namespace: String,
    /// Loop rate, Hz.
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// No sample for this long (monotonic time) → zero twist with halt.
    #[serde(default = "default_stale")]
    pub stale_after_s: f64,
    /// This many deadline misses in a row → zero twist with halt.
    #[serde(default = "default_misses")]
    pub max_consecutive_misses: u32,
    /// What wakes the loop: `timer` (fixed rate), `sample` (each new
    /// sample, the deadline as a timeout) or `spin` (busy poll).
    #[serde(default)]
    pub trigger: crate::control_loop::Trigger,
    /// Real-time options.
    #[serde(default)]
    pub realtime: RealtimeConfig,
    /// How each sample is paired with the robot's pose
    /// ([`crate::pairing`]).
    #[serde(default)]
    pub pairing: crate::pairing::PairingConfig,
    /// The servo.
    pub servo: ServoConfig,
    /// `[rig]`: the camera's mount on the flange (`hand_eye`; the identity
    /// when absent: the robot reports the camera itself).
    #[serde(default, skip_serializing_if = "reach_config::RigSpec::is_default")]
    pub rig: reach_config::RigSpec,
}

fn default_namespace() -> String {
    ipc_types::DEFAULT_NAMESPACE.to_string()
}
const fn default_rate() -> f64 {
    1000.0
}
const fn default_stale() -> f64 {
    0.05
}
const fn default_misses() -> u32 {
    10
}

/// Where the default config file lives.
pub const SYSTEM_CONFIG: &str = "/etc/reach/reachd.toml";

impl DaemonConfig {
    /// The compiled-in defaults: method.md's `workcell` goal and gains.
    #[must_use]
    pub fn defaults() -> Self {
        // Goal features of the workcell scenario (pixel θ*, ρ* per sheet), as
        // `reach config --scenario workcell` derives them.
        let goal = vec![
            [-0.018_782_512_006_697_904, 298.973_652_414_109_44],
            [1.531_004_267_894_307_9, 235.105_357_165_470_74],
        ];
        Self {
            namespace: default_namespace(),
            rate_hz: default_rate(),
            stale_after_s: default_stale(),
            max_consecutive_misses: default_misses(),
            trigger: crate::control_loop::Trigger::Timer,
            realtime: RealtimeConfig::default(),
            pairing: crate::pairing::PairingConfig::default(),
            servo: ServoConfig::workcell(goal),
            rig: reach_config::RigSpec::default(),
        }
    }

    /// Parses and validates TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: Self = reach_config::parse_toml(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.namespace.is_empty() || self.namespace.len() > 64 || self.namespace.contains('/') {
            return Err(ConfigError::new(
                "namespace",
                "must be 1 to 64 characters without '/'",
            ));
        }
        in_range("rate_hz", self.rate_hz, 1.0, 20_000.0)?;
        in_range_open_low("stale_after_s", self.stale_after_s, 0.0, 60.0)?;
        count_in_range(
            "max_consecutive_misses",
            self.max_consecutive_misses as usize,
            1,
            1_000_000,
        )?;
        count_in_range(
            "realtime.fifo_priority",
            self.realtime.fifo_priority as usize,
            0,
            99,
        )?;
        let cpus = std::thread::available_parallelism().map_or(1024, std::num::NonZero::get);
        for (i, c) in self.realtime.cpu_affinity.iter().enumerate() {
            count_in_range(
                &format!("realtime.cpu_affinity[{i}]"),
                *c,
                0,
                cpus.max(1024) - 1,
            )?;
        }
        self.pairing.validate("pairing")?;
        self.rig.validate("rig")?;
        self.servo.validate("servo")
    }

    /// Loads the config by the documented search order. Returns it and the
    /// file it came from (None: compiled defaults).
    pub fn load(flag: Option<&Path>) -> Result<(Self, Option<PathBuf>), LoadError> {
        let candidate = reach_config::config_source(flag, "REACH_CONFIG", SYSTEM_CONFIG);
        let Some(path) = candidate else {
            return Ok((Self::defaults(), None));
        };
        let text = std::fs::read_to_string(&path)
            .map_err(|e| LoadError::Read(path.clone(), e.to_string()))?;
        let cfg = Self::from_toml(&text).map_err(|e| LoadError::Invalid(path.clone(), e))?;
        Ok((cfg, Some(path)))
    }
}

/// `calibration.toml` (what `reach calibrate` writes): the rig's
/// geometry, in the config's own forms, laid over a config by
/// [`DaemonConfig::apply_calibration`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// `[servo]`: the intrinsics and the sheets.
    pub servo: CalibratedServo,
    /// `[rig]`: the hand–eye.
    pub rig: reach_config::RigSpec,
}

/// `calibration.toml`'s `[servo]`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibratedServo {
    /// (α_u, α_v, u0, v0), pixels.
    pub intrinsics: [f64; 4],
    /// One entry per sheet, in the config's order.
    pub sheets: Vec<reach_config::SheetSpec>,
}

impl Calibration {
    /// Parses a `calibration.toml`; an error names the key at fault.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let c: Self = reach_config::parse_toml(text)?;
        c.rig.validate("rig")?;
        for (i, s) in c.servo.sheets.iter().enumerate() {
            s.geometry(&format!("servo.sheets[{i}]"))?;
        }
        Ok(c)
    }
}

impl DaemonConfig {
    /// Lays a calibration over this config: its intrinsics, sheets and
    /// hand–eye replace the config's, and the whole is checked again (a
    /// sheet count that differs from the goal's is an error naming
    /// `servo.sheets`).
    pub fn apply_calibration(&mut self, c: &Calibration) -> Result<(), ConfigError> {
        if c.servo.sheets.len() != self.servo.sheets.len() {
            return Err(ConfigError::new(
                "servo.sheets",
                format!(
                    "the calibration has {} sheets, the config {}",
                    c.servo.sheets.len(),
                    self.servo.sheets.len()
                ),
            ));
        }
        self.servo.intrinsics = c.servo.intrinsics;
        self.servo.sheets.clone_from(&c.servo.sheets);
        self.rig = c.rig;
        self.validate()
    }
}

/// Why the config could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file is unreadable.
    #[error("cannot read config {0}: {1}")]
    Read(PathBuf, String),
    /// A key is invalid.
    #[error("invalid config {0}: {1}")]
    Invalid(PathBuf, ConfigError),
}

/// The config as TOML (what `--print-config` prints).
#[must_use]
pub fn to_toml(config: &DaemonConfig) -> String {
    toml::to_string(config).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_round_trip_through_toml() {
        let d = DaemonConfig::defaults();
        d.validate().unwrap();
        let text = toml::to_string(&d).unwrap();
        assert_eq!(DaemonConfig::from_toml(&text).unwrap(), d);
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut d = DaemonConfig::defaults();
        d.servo.gains.rotation_per_s = -1.0;
        let text = toml::to_string(&d).unwrap();
        let err = DaemonConfig::from_toml(&text).unwrap_err();
        assert_eq!(err.key, "servo.gains.rotation_per_s");
        assert!(err.reason.contains("(0, 1000]"));
        let err = DaemonConfig::from_toml("rate_hz = \"fast\"\n[servo]\n").unwrap_err();
        assert!(err.key.contains("rate_hz"), "{err}");
    }
}
