//! Starting a bench's cell: each process on its READY=1 (never on a
//! sleep), its stderr in the run folder, and the probe's status
//! subscriber; stopping them with SIGTERM.

use ipc_types::{ServoStatus, service as leaf};
use reach_rt::ipc::service;
use reach_rt::notify::ReadySocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[must_use]
pub fn err(what: &str, e: impl std::fmt::Display) -> String {
    format!("{what}: {e}")
}

/// A release binary next to this one (`target/release/`), or next to the
/// folder this one is in (a bench harness runs from `target/release/deps/`).
pub fn sibling(name: &str) -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| err("own path", e))?;
    let here = exe.with_file_name(name);
    let above = exe.parent().and_then(Path::parent).map(|d| d.join(name));
    [Some(here.clone()), above]
        .into_iter()
        .flatten()
        .find(|p| p.exists())
        .ok_or_else(|| {
            format!(
                "{} is missing: `cargo build --release --workspace` first",
                here.display()
            )
        })
}

/// A NOTIFY_SOCKET in `dir` for children, to start them on READY=1.
pub fn readiness(dir: &Path, tag: &str) -> Result<ReadySocket, String> {
    ReadySocket::bind(&dir.join(format!("notify-{tag}.sock"))).map_err(|e| err("notify socket", e))
}

/// Waits (60 s at most) for `child`'s READY=1 on `ready`.
pub fn wait_ready(ready: &ReadySocket, child: &mut Child, name: &str) -> Result<(), String> {
    ready
        .wait(child, Duration::from_secs(60))
        .map_err(|e| format!("{name} {e}"))
}

pub fn signal(child: &Child, sig: rustix::process::Signal) {
    if let Some(pid) = i32::try_from(child.id())
        .ok()
        .and_then(rustix::process::Pid::from_raw)
    {
        let _ = rustix::process::kill_process(pid, sig);
    }
}

/// SIGTERM, then up to 10 s for the child to exit (SIGKILL after).
pub fn stop(child: &mut Child) {
    signal(child, rustix::process::Signal::TERM);
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(10) {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// utime + stime of process `pid` so far, seconds (from /proc).
#[must_use]
pub fn cpu_seconds(pid: u32) -> Option<f64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which is in parentheses).
    let rest = text.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    let hz = f64::from(rustix::param::clock_ticks_per_second() as u32);
    Some(ticks / hz)
}

/// The run folder the cell's logs and readiness sockets live in.
#[derive(Debug)]
pub struct Launch<'a> {
    pub dir: &'a Path,
}

impl Launch<'_> {
    /// `dir/TAG.log` for a child's stderr (nothing if it cannot be made).
    pub fn log(&self, tag: &str) -> Stdio {
        std::fs::File::create(self.dir.join(format!("{tag}.log")))
            .map_or_else(|_| Stdio::null(), Stdio::from)
    }

    /// Starts the sibling binary `name` with `args` and waits for its READY=1.
    pub fn start(&self, name: &str, tag: &str, args: &[&str]) -> Result<Child, String> {
        let mut command = Command::new(sibling(name)?);
        command.args(args);
        self.start_command(command, name, tag)
    }

    /// Starts `command` (stderr into `tag`'s log) and waits for its READY=1.
    pub fn start_command(
        &self,
        mut command: Command,
        name: &str,
        tag: &str,
    ) -> Result<Child, String> {
        let ready = readiness(self.dir, tag)?;
        let mut child = command
            .env("NOTIFY_SOCKET", ready.path())
            .stderr(self.log(tag))
            .spawn()
            .map_err(|e| err(name, e))?;
        wait_ready(&ready, &mut child, name)?;
        Ok(child)
    }
}

/// reach-sim's arguments for the workcell in real time on `ns` for
/// `duration` seconds of sim time: the cell every bench runs.
#[must_use]
pub fn realtime_workcell<'a>(ns: &'a str, duration: &'a str) -> [&'a str; 7] {
    [
        "--scenario",
        "workcell",
        "--namespace",
        ns,
        "--realtime",
        "--duration",
        duration,
    ]
}

pub type StatusSubscriber =
    iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, ServoStatus, ()>;

/// A subscriber to reachd's status on `ns`, with the largest buffer.
pub fn status_subscriber(
    node: &iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
    ns: &str,
) -> Result<StatusSubscriber, String> {
    service::<ServoStatus>(node, ns, leaf::STATUS)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(reach_rt::ipc::SUBSCRIBER_MAX_BUFFER)
        .create()
        .map_err(|e| err("status subscriber", format!("{e:?}")))
}

/// A private network namespace with only loopback (multicast routed on it
/// when asked, as DDS discovery needs), held open by a sleeping process;
/// programs join it through `nsenter`. GigE Vision and DDS discover by
/// broadcast and multicast: their benches run inside one.
#[derive(Debug)]
pub struct Netns {
    holder: Child,
    net: String,
}

impl Netns {
    /// A new namespace; an error when `unshare -n` is not allowed here.
    pub fn new(multicast: bool) -> Result<Self, String> {
        let script = if multicast {
            "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo \
             && echo up && exec sleep 100000"
        } else {
            "ip link set lo up && echo up && exec sleep 100000"
        };
        let mut holder = Command::new("unshare")
            .args(["-n", "--", "sh", "-c", script])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| err("unshare -n", e))?;
        let mut line = String::new();
        if let Some(out) = holder.stdout.take() {
            let _ = std::io::BufRead::read_line(&mut std::io::BufReader::new(out), &mut line);
        }
        if line.trim() != "up" {
            let _ = holder.kill();
            let _ = holder.wait();
            return Err("`unshare -n` (root or CAP_SYS_ADMIN) did not bring up a loopback".into());
        }
        let net = format!("--net=/proc/{}/ns/net", holder.id());
        Ok(Self { holder, net })
    }

    /// `program` to be run inside the namespace.
    #[must_use]
    pub fn command(&self, program: &Path) -> Command {
        let mut c = Command::new("nsenter");
        c.arg(&self.net).arg("--").arg(program);
        c
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = self.holder.kill();
        let _ = self.holder.wait();
    }
}
