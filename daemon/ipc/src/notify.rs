//! The systemd notify protocol for reach-sim and reach-rec, whose main loops
//! are not real-time: READY=1 once their ports exist, WATCHDOG=1 from the
//! main loop at half the watchdog interval, STOPPING=1 on the way out.
//! (reachd does this from its helper thread, driven by the loop's heartbeat.)

use sd_notify::NotifyState;
use std::time::{Duration, Instant};

/// Watchdog pacing for a main loop.
#[derive(Debug)]
pub struct Notifier {
    interval: Option<Duration>,
    last: Instant,
}

impl Notifier {
    /// Reads `WATCHDOG_USEC` and sends READY=1 (a no-op outside systemd).
    #[must_use]
    pub fn ready(status: &str) -> Self {
        let _ = sd_notify::notify(&[NotifyState::Ready, NotifyState::Status(status)]);
        Self {
            interval: sd_notify::watchdog_enabled().map(|d| d / 2),
            last: Instant::now(),
        }
    }

    /// Sends WATCHDOG=1 if half the interval has passed; call every loop turn.
    pub fn tick(&mut self) {
        if let Some(i) = self.interval
            && self.last.elapsed() >= i
        {
            let _ = sd_notify::notify(&[NotifyState::Watchdog]);
            self.last = Instant::now();
        }
    }

    /// Sends STOPPING=1.
    pub fn stopping(&self) {
        let _ = sd_notify::notify(&[NotifyState::Stopping]);
    }
}

/// The supervisor's side of the protocol, for a launcher that starts reach's
/// processes itself (as systemd does): a datagram socket to pass in
/// `NOTIFY_SOCKET`, and a wait for the child's READY=1.
#[derive(Debug)]
pub struct ReadySocket {
    socket: std::os::unix::net::UnixDatagram,
    path: std::path::PathBuf,
}

impl ReadySocket {
    /// Binds a fresh socket at `path` (an old file there is replaced).
    ///
    /// # Errors
    /// When the socket cannot be bound.
    pub fn bind(path: &std::path::Path) -> std::io::Result<Self> {
        let _ = std::fs::remove_file(path);
        let socket = std::os::unix::net::UnixDatagram::bind(path)?;
        socket.set_read_timeout(Some(Duration::from_millis(50)))?;
        Ok(Self {
            socket,
            path: path.to_path_buf(),
        })
    }

    /// The value for the child's `NOTIFY_SOCKET`.
    #[must_use]
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// Lets every user send to the socket (for a child that drops privileges).
    ///
    /// # Errors
    /// When the mode cannot be set.
    pub fn open_to_all(&self) -> std::io::Result<()> {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&self.path, std::fs::Permissions::from_mode(0o777))
    }

    /// Waits until `child` sends READY=1. Fails with the reason if the child
    /// exits first or `timeout` passes (a watchdog, not a schedule).
    ///
    /// # Errors
    /// [`NotReady`] saying which.
    pub fn wait(&self, child: &mut std::process::Child, timeout: Duration) -> Result<(), NotReady> {
        let start = Instant::now();
        let mut buf = [0u8; 4096];
        loop {
            if let Ok(n) = self.socket.recv(&mut buf)
                && String::from_utf8_lossy(&buf[..n])
                    .lines()
                    .any(|l| l == "READY=1")
            {
                return Ok(());
            }
            if let Ok(Some(status)) = child.try_wait() {
                return Err(NotReady::Exited(status));
            }
            if start.elapsed() >= timeout {
                return Err(NotReady::Timeout(timeout));
            }
        }
    }
}

impl Drop for ReadySocket {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Why a child never said READY=1.
#[derive(Debug, thiserror::Error)]
pub enum NotReady {
    /// It exited first.
    #[error("exited ({0}) before READY=1")]
    Exited(std::process::ExitStatus),
    /// It said nothing in time.
    #[error("sent no READY=1 in {0:?}")]
    Timeout(Duration),
}
