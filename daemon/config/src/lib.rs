//! Validation helpers shared by every config of reach.
//!
//! A bad value is reported with its full key (`servo.goal.distance_m`) and
//! the allowed range, so an operator can fix the file without reading code.

use core::fmt;

pub mod rig;
pub mod sheet;
pub use rig::{HandEyeSpec, RigSpec};
pub use sheet::{SheetGeometry, SheetSpec};

/// A config value outside what reach accepts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    /// Dotted key, e.g. `servo.gains.translation_per_s`.
    pub key: String,
    /// What was wrong and what is allowed.
    pub reason: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "config key `{}`: {}", self.key, self.reason)
    }
}

impl std::error::Error for ConfigError {}

impl ConfigError {
    /// An error for `key`.
    #[must_use]
    pub fn new(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            reason: reason.into(),
        }
    }
}

/// The file a process takes its config from, in the order every reach
/// process documents: `--config FILE` (`flag`), else the file named by the
/// environment variable `env`, else `system` if it exists; `None`: the
/// compiled defaults.
#[must_use]
pub fn config_source(
    flag: Option<&std::path::Path>,
    env: &str,
    system: &str,
) -> Option<std::path::PathBuf> {
    flag.map(std::path::Path::to_path_buf)
        .or_else(|| std::env::var_os(env).map(std::path::PathBuf::from))
        .or_else(|| {
            let system = std::path::Path::new(system);
            system.exists().then(|| system.to_path_buf())
        })
}

/// `value` must be finite and within [lo, hi].
pub fn in_range(key: &str, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if value.is_finite() && (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(ConfigError::new(
            key,
            format!("{value} is outside the allowed range [{lo}, {hi}]"),
        ))
    }
}

/// `value` must be finite and within (lo, hi].
pub fn in_range_open_low(key: &str, value: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > lo && value <= hi {
        Ok(())
    } else {
        Err(ConfigError::new(
            key,
            format!("{value} is outside the allowed range ({lo}, {hi}]"),
        ))
    }
}

/// A limit that may be `inf` (no limit) but must be positive.
pub fn positive_or_inf(key: &str, value: f64) -> Result<(), ConfigError> {
    if value > 0.0 && !value.is_nan() {
        Ok(())
    } else {
        Err(ConfigError::new(
            key,
            format!("{value} must be > 0 (use inf for no limit)"),
        ))
    }
}

/// An integer within [lo, hi].
pub fn count_in_range(key: &str, value: usize, lo: usize, hi: usize) -> Result<(), ConfigError> {
    if (lo..=hi).contains(&value) {
        Ok(())
    } else {
        Err(ConfigError::new(
            key,
            format!("{value} is outside the allowed range [{lo}, {hi}]"),
        ))
    }
}

/// Parses a TOML config into `T`, naming the offending key by its full
/// dotted path (`servo.gains.translation_per_s`, `servo.sheets[1].z0_m`)
/// as serde tracked it while deserialising: a wrong type or value names the
/// key itself, an unknown key names itself inside its table, a missing one
/// names the table and the field. A file that is not TOML at all is
/// `<file>`, with the parser's line and column in the reason.
pub fn parse_toml<T: serde::de::DeserializeOwned>(source: &str) -> Result<T, ConfigError> {
    let deserializer = toml::Deserializer::parse(source)
        .map_err(|e| ConfigError::new("<file>", e.to_string().trim_end().to_string()))?;
    serde_path_to_error::deserialize(deserializer).map_err(|e| {
        let path = e.path().to_string();
        let message = e.inner().message().to_string();
        let table = if path == "." { String::new() } else { path };
        // A missing field is reported at its table; serde names the field.
        let missing = message
            .strip_prefix("missing field `")
            .and_then(|rest| rest.split('`').next());
        let key = match (missing, table.is_empty()) {
            (Some(field), true) => field.to_string(),
            (Some(field), false) => format!("{table}.{field}"),
            (None, true) => "<file>".to_string(),
            (None, false) => table,
        };
        ConfigError::new(key, message)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct File {
        servo: Servo,
    }

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Servo {
        rate_hz: f64,
        #[serde(default)]
        sheets: Vec<Sheet>,
    }

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Sheet {
        z0_m: f64,
    }

    fn key(source: &str) -> String {
        parse_toml::<File>(source).expect_err("bad config").key
    }

    #[test]
    fn each_kind_of_error_names_its_full_key() {
        assert_eq!(key("[servo]\nrate_hz = \"fast\"\n"), "servo.rate_hz");
        assert_eq!(key("[servo]\nrate_hz = 1\nbogus = 2\n"), "servo.bogus");
        assert_eq!(key("[servo]\n"), "servo.rate_hz");
        assert_eq!(key("[other]\n"), "other");
        assert_eq!(
            key(
                "[servo]\nrate_hz = 1\n[[servo.sheets]]\nz0_m = 1\n[[servo.sheets]]\nz0_m = \"x\"\n"
            ),
            "servo.sheets[1].z0_m"
        );
        assert_eq!(key("[servo\nrate_hz = 1\n"), "<file>");
        assert!(parse_toml::<File>("[servo]\nrate_hz = 1\n").is_ok());
    }

    #[test]
    fn ranges_are_closed_or_open_as_named() {
        assert!(in_range("k", 1.0, 0.0, 1.0).is_ok());
        assert!(in_range("k", f64::NAN, 0.0, 1.0).is_err());
        assert!(in_range_open_low("k", 0.0, 0.0, 1.0).is_err());
        assert!(in_range_open_low("k", 1e-9, 0.0, 1.0).is_ok());
        assert!(positive_or_inf("k", f64::INFINITY).is_ok());
        assert!(positive_or_inf("k", 0.0).is_err());
        let e = count_in_range("a.b", 9, 1, 8).expect_err("out of range");
        assert_eq!(e.key, "a.b");
        assert!(e.reason.contains("[1, 8]"), "{e}");
    }
}
