//! Validation helpers shared by every config of reach.
//!
//! A bad value is reported with its full key (`servo.goal.distance_m`) and
//! the allowed range, so an operator can fix the file without reading code.

use core::fmt;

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

/// Turns a TOML parse error into a `ConfigError` naming the offending key
/// where the parser knows it.
#[must_use]
pub fn from_toml_error(err: &toml::de::Error, source: &str) -> ConfigError {
    let message = err.message().to_string();
    // serde reports unknown and mistyped fields with the field name in backticks.
    let key = message
        .split('`')
        .nth(1)
        .map(str::to_string)
        .or_else(|| {
            err.span().map(|span| {
                let line = source[..span.start].rsplit('\n').next().unwrap_or("");
                line.split('=').next().unwrap_or("").trim().to_string()
            })
        })
        .unwrap_or_else(|| "<file>".to_string());
    ConfigError::new(key, message)
}
