//! How a reach process joins the Zenoh network (architecture.md, "Beyond
//! one machine"): the `[zenoh]` settings reach-bridge and `reach ctl
//! --remote` share, and the session they open.

use ::zenoh::Wait;
use serde_json::json;
use std::path::PathBuf;

/// Why a Zenoh session could not be configured or opened.
#[derive(Debug, thiserror::Error)]
pub enum ZenohError {
    /// The Zenoh JSON5 config file cannot be read.
    #[error("zenoh config {}: {detail}", path.display())]
    ConfigFile {
        /// The file.
        path: PathBuf,
        /// Zenoh's error.
        detail: String,
    },
    /// Zenoh refuses a key of the settings.
    #[error("zenoh config {key}: {detail}")]
    Key {
        /// The key.
        key: &'static str,
        /// Zenoh's error.
        detail: String,
    },
    /// The password file cannot be read.
    #[error("{}: {detail}", path.display())]
    PasswordFile {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        detail: String,
    },
    /// Zenoh cannot open the session.
    #[error("zenoh session: {0}")]
    Session(String),
}

/// How a process joins the Zenoh network (`[zenoh]` of bridge.toml).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSettings {
    /// `peer`, `client` or `router`.
    pub mode: String,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/10.0.0.2:7447`.
    pub connect: Vec<String>,
    /// Multicast scouting (finding peers on the LAN by themselves).
    pub multicast_scouting: bool,
    /// A full Zenoh JSON5 config read first (TLS certificates and anything
    /// else of Zenoh's); the keys here override it. Empty: none.
    pub config_file: PathBuf,
    /// Zenoh's user/password authentication.
    pub auth: AuthSettings,
}

impl Default for ZenohSettings {
    fn default() -> Self {
        Self {
            mode: "peer".into(),
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            config_file: PathBuf::new(),
            auth: AuthSettings::default(),
        }
    }
}

/// `[zenoh.auth]`: Zenoh's user/password authentication. Both ends of a
/// link must agree: a listener with a dictionary refuses peers that do not
/// present one of its pairs.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AuthSettings {
    /// The user this process presents. Empty: none.
    pub user: String,
    /// A file holding this process's password (one line; keep it 0600).
    pub password_file: PathBuf,
    /// `user:password` lines this process accepts from others. Empty: none.
    pub dictionary_file: PathBuf,
}

impl ZenohSettings {
    /// Checks the values; the error names the key under `prefix`.
    ///
    /// # Errors
    /// The first bad key, with its full name and why.
    pub fn validate(&self, prefix: &str) -> Result<(), reach_config::ConfigError> {
        use reach_config::ConfigError;
        if !matches!(self.mode.as_str(), "peer" | "client" | "router") {
            return Err(ConfigError::new(
                format!("{prefix}.mode"),
                format!("`{}` is not one of: peer, client, router", self.mode),
            ));
        }
        for (key, list) in [("listen", &self.listen), ("connect", &self.connect)] {
            for e in list {
                if e.parse::<::zenoh::config::EndPoint>().is_err() {
                    return Err(ConfigError::new(
                        format!("{prefix}.{key}"),
                        format!("`{e}` is not a Zenoh endpoint (e.g. tcp/127.0.0.1:7447)"),
                    ));
                }
            }
        }
        if self.mode == "client" && self.connect.is_empty() {
            return Err(ConfigError::new(
                format!("{prefix}.connect"),
                "a client must connect to at least one endpoint",
            ));
        }
        for (key, path) in [
            ("config_file", &self.config_file),
            ("auth.password_file", &self.auth.password_file),
            ("auth.dictionary_file", &self.auth.dictionary_file),
        ] {
            if !path.as_os_str().is_empty() && !path.is_file() {
                return Err(ConfigError::new(
                    format!("{prefix}.{key}"),
                    format!("`{}` is not a readable file", path.display()),
                ));
            }
        }
        if self.auth.user.is_empty() != self.auth.password_file.as_os_str().is_empty() {
            return Err(ConfigError::new(
                format!("{prefix}.auth.user"),
                "user and password_file go together: give both or neither",
            ));
        }
        Ok(())
    }

    /// The Zenoh config these settings describe.
    ///
    /// # Errors
    /// The config file or the password file cannot be read, or Zenoh
    /// refuses a key.
    pub fn zenoh_config(&self) -> Result<::zenoh::Config, ZenohError> {
        let mut c = if self.config_file.as_os_str().is_empty() {
            ::zenoh::Config::default()
        } else {
            ::zenoh::Config::from_file(&self.config_file).map_err(|e| ZenohError::ConfigFile {
                path: self.config_file.clone(),
                detail: e.to_string(),
            })?
        };
        let mut set = |key: &'static str, value: String| {
            c.insert_json5(key, &value).map_err(|e| ZenohError::Key {
                key,
                detail: e.to_string(),
            })
        };
        set("mode", json!(self.mode).to_string())?;
        set(
            "scouting/multicast/enabled",
            json!(self.multicast_scouting).to_string(),
        )?;
        // Without endpoints of its own a peer would listen on a random port
        // of every interface; reach never opens a port it was not told to.
        set("listen/endpoints", json!(self.listen).to_string())?;
        set("connect/endpoints", json!(self.connect).to_string())?;
        if !self.auth.user.is_empty() {
            let password = std::fs::read_to_string(&self.auth.password_file).map_err(|e| {
                ZenohError::PasswordFile {
                    path: self.auth.password_file.clone(),
                    detail: e.to_string(),
                }
            })?;
            set(
                "transport/auth/usrpwd/user",
                json!(self.auth.user).to_string(),
            )?;
            set(
                "transport/auth/usrpwd/password",
                json!(password.trim_end()).to_string(),
            )?;
        }
        if !self.auth.dictionary_file.as_os_str().is_empty() {
            set(
                "transport/auth/usrpwd/dictionary_file",
                json!(self.auth.dictionary_file).to_string(),
            )?;
        }
        Ok(c)
    }

    /// Opens a Zenoh session with these settings.
    ///
    /// # Errors
    /// As [`Self::zenoh_config`], or Zenoh cannot open the session.
    pub fn open(&self) -> Result<::zenoh::Session, ZenohError> {
        ::zenoh::open(self.zenoh_config()?)
            .wait()
            .map_err(|e| ZenohError::Session(e.to_string()))
    }
}
