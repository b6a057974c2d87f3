//! `bridge.toml` (config/bridge.toml is the documented example). Every key
//! is checked; a bad one is reported with its full key, and the binary exits
//! 2.

use reach_config::ConfigError;
use reach_wire::zenoh::ZenohSettings;
use std::path::{Path, PathBuf};

/// Where the installed config lives.
pub const SYSTEM_CONFIG: &str = "/etc/reach/bridge.toml";

/// A stream's forwarding rate: Hz, or `"full"` for every message.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum Rate {
    /// At most this many a second.
    Hz(f64),
    /// `"full"`: every message.
    Word(String),
}

impl Rate {
    /// `None` for every message, else Hz.
    #[must_use]
    pub fn hz(&self) -> Option<f64> {
        match self {
            Self::Hz(h) => Some(*h),
            Self::Word(_) => None,
        }
    }

    fn validate(&self, key: &str) -> Result<(), ConfigError> {
        match self {
            Self::Hz(h) => reach_config::in_range_open_low(key, *h, 0.0, 10_000.0),
            Self::Word(w) if w == "full" => Ok(()),
            Self::Word(w) => Err(ConfigError::new(
                key,
                format!("`{w}`: give a rate in Hz (0, 10000] or \"full\""),
            )),
        }
    }
}

fn fifty() -> Rate {
    Rate::Hz(50.0)
}

/// `[telemetry]`: what is forwarded, how often.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Telemetry {
    /// `reach/{cell}/status`.
    #[serde(default = "fifty")]
    pub status: Rate,
    /// `reach/{cell}/command`.
    #[serde(default = "fifty")]
    pub command: Rate,
    /// `reach/{cell}/robot_state`.
    #[serde(default = "fifty")]
    pub robot_state: Rate,
    /// `reach/{cell}/truth` (when a simulator publishes it).
    #[serde(default = "fifty")]
    pub truth: Rate,
    /// Documents waiting for Zenoh at most; beyond, the oldest is dropped.
    #[serde(default = "default_queue")]
    pub queue: usize,
}

const fn default_queue() -> usize {
    1024
}

impl Default for Telemetry {
    fn default() -> Self {
        Self {
            status: fifty(),
            command: fifty(),
            robot_state: fifty(),
            truth: fifty(),
            queue: default_queue(),
        }
    }
}

/// `[control]`: the remote control queryable.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Control {
    /// Forward Arm / Disarm / Teach from Zenoh. Off by default: only status
    /// is answered.
    pub remote: bool,
    /// How long to wait for reachd's answer, seconds.
    pub timeout_s: f64,
}

impl Default for Control {
    fn default() -> Self {
        Self {
            remote: false,
            timeout_s: 2.0,
        }
    }
}

/// The whole bridge config.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    /// The cell's name on Zenoh: keys are `reach/{cell}/…`.
    #[serde(default = "default_cell")]
    pub cell: String,
    /// The iceoryx2 namespace of the cell's daemon.
    #[serde(default = "default_namespace")]
    pub namespace: String,
    /// `[zenoh]`.
    #[serde(default)]
    pub zenoh: ZenohSettings,
    /// `[telemetry]`.
    #[serde(default)]
    pub telemetry: Telemetry,
    /// `[control]`.
    #[serde(default)]
    pub control: Control,
}

fn default_cell() -> String {
    "cell".into()
}

fn default_namespace() -> String {
    ipc_types::DEFAULT_NAMESPACE.into()
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            cell: default_cell(),
            namespace: default_namespace(),
            zenoh: ZenohSettings::default(),
            telemetry: Telemetry::default(),
            control: Control::default(),
        }
    }
}

/// Why the config could not be loaded.
#[derive(Debug)]
pub enum LoadError {
    /// The file could not be read.
    Read(PathBuf, std::io::Error),
    /// A key is bad.
    Invalid(ConfigError),
}

impl std::fmt::Display for LoadError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Read(p, e) => write!(f, "{}: {e}", p.display()),
            Self::Invalid(e) => e.fmt(f),
        }
    }
}

impl BridgeConfig {
    /// Parses and checks `text`.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        let c: Self = reach_config::parse_toml(text)?;
        c.validate()?;
        Ok(c)
    }

    /// `--config FILE`, else `$REACH_BRIDGE_CONFIG`, else
    /// [`SYSTEM_CONFIG`], else the defaults.
    pub fn load(flag: Option<&Path>) -> Result<(Self, Option<PathBuf>), LoadError> {
        let path = reach_config::config_source(flag, "REACH_BRIDGE_CONFIG", SYSTEM_CONFIG);
        let Some(path) = path else {
            return Ok((Self::default(), None));
        };
        let text = std::fs::read_to_string(&path).map_err(|e| LoadError::Read(path.clone(), e))?;
        Ok((Self::parse(&text).map_err(LoadError::Invalid)?, Some(path)))
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let name_ok = |s: &str| {
            !s.is_empty()
                && s.len() <= 64
                && s.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        };
        if !name_ok(&self.cell) {
            return Err(ConfigError::new(
                "cell",
                format!(
                    "`{}`: 1–64 of A–Z, a–z, 0–9, - and _ (it is a Zenoh key segment)",
                    self.cell
                ),
            ));
        }
        if !name_ok(&self.namespace) {
            return Err(ConfigError::new(
                "namespace",
                format!("`{}`: 1–64 of A–Z, a–z, 0–9, - and _", self.namespace),
            ));
        }
        self.zenoh.validate("zenoh")?;
        let t = &self.telemetry;
        t.status.validate("telemetry.status")?;
        t.command.validate("telemetry.command")?;
        t.robot_state.validate("telemetry.robot_state")?;
        t.truth.validate("telemetry.truth")?;
        reach_config::count_in_range("telemetry.queue", t.queue, 16, 1 << 20)?;
        reach_config::in_range_open_low("control.timeout_s", self.control.timeout_s, 0.0, 60.0)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_example_parses() {
        let text = include_str!("../../../config/bridge.toml");
        let c = BridgeConfig::parse(text).unwrap();
        assert!(!c.control.remote, "remote control ships off");
    }

    #[test]
    fn every_bad_key_is_named() {
        for (text, key) in [
            ("cell = \"a/b\"", "cell"),
            ("namespace = \"\"", "namespace"),
            ("[zenoh]\nmode = \"satellite\"", "zenoh.mode"),
            ("[zenoh]\nlisten = [\"nonsense\"]", "zenoh.listen"),
            ("[zenoh]\nconnect = [\"nonsense\"]", "zenoh.connect"),
            ("[zenoh]\nmode = \"client\"", "zenoh.connect"),
            ("[zenoh]\nconfig_file = \"/no/such\"", "zenoh.config_file"),
            ("[zenoh.auth]\nuser = \"u\"", "zenoh.auth.user"),
            (
                "[zenoh.auth]\npassword_file = \"/no/such\"",
                "zenoh.auth.password_file",
            ),
            (
                "[zenoh.auth]\ndictionary_file = \"/no/such\"",
                "zenoh.auth.dictionary_file",
            ),
            ("[telemetry]\nstatus = 0", "telemetry.status"),
            ("[telemetry]\ncommand = \"fast\"", "telemetry.command"),
            ("[telemetry]\nrobot_state = -1", "telemetry.robot_state"),
            ("[telemetry]\ntruth = 1e9", "telemetry.truth"),
            ("[telemetry]\nqueue = 1", "telemetry.queue"),
            ("[control]\ntimeout_s = 0", "control.timeout_s"),
            ("[control]\nremote = 3", "control.remote"),
            ("colour = 1", "colour"),
            ("[zenoh]\nport = 1", "zenoh.port"),
            ("[control]\nremote_ok = true", "control.remote_ok"),
        ] {
            let e = BridgeConfig::parse(text).unwrap_err();
            assert_eq!(e.key, key, "{text}: {e}");
        }
    }
}
