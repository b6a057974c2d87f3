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
/// by its full dotted path (`servo.gains.translation_per_s`,
/// `servo.sheets[1].z0_m`) where the parser knows where it is.
#[must_use]
pub fn from_toml_error(err: &toml::de::Error, source: &str) -> ConfigError {
    let message = err.message().to_string();
    // serde names unknown and missing fields in backticks; a mistyped value
    // is in backticks too, so only these two forms name a field that way.
    let field = ["unknown field `", "missing field `"]
        .iter()
        .find_map(|p| message.strip_prefix(p))
        .and_then(|rest| rest.split('`').next())
        .map(str::to_string);
    let key = match err.span() {
        None => field.unwrap_or_else(|| "<file>".to_string()),
        Some(span) => {
            let before = &source[..span.start.min(source.len())];
            let table = table_path(before);
            let line = before.rsplit('\n').next().unwrap_or("");
            // The span is on the value or on the whole table: the key is the
            // line's own (`key = …`), else the named field, else the table.
            let own = line
                .split_once('=')
                .map(|(k, _)| k.trim().trim_matches('"').to_string())
                .filter(|k| !k.is_empty() && !k.starts_with('['));
            match own.or(field) {
                Some(k) if table.is_empty() => k,
                Some(k) => format!("{table}.{k}"),
                None if table.is_empty() => "<file>".to_string(),
                None => table,
            }
        }
    };
    ConfigError::new(key, message)
}

/// The dotted path of the table that `before` ends in: the last `[a.b]`
/// header, or `a.b[i]` for the i-th `[[a.b]]`.
fn table_path(before: &str) -> String {
    let mut path = String::new();
    let mut counts: Vec<(String, usize)> = Vec::new();
    for line in before.lines() {
        let t = line.trim();
        if let Some(name) = t.strip_prefix("[[").and_then(|r| r.split_once("]]")) {
            let name = name.0.trim().to_string();
            let i = if let Some((_, c)) = counts.iter_mut().find(|(n, _)| *n == name) {
                *c += 1;
                *c - 1
            } else {
                counts.push((name.clone(), 1));
                0
            };
            path = format!("{name}[{i}]");
        } else if let Some(name) = t.strip_prefix('[').and_then(|r| r.split_once(']')) {
            path = name.0.trim().to_string();
        }
    }
    path
}
