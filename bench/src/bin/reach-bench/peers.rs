//! The floors and the alternative of the latency benchmark, both ends.
//!
//! - iceoryx2 ping-pong: the same `StripeSample` and `TwistCommand` over
//!   the same services and events as reach-sim ↔ reachd (`{ns}/stripe` +
//!   `{ns}/sample_ready`, `{ns}/command` + `{ns}/command_ready`), with no
//!   work between receive and answer; the far end waits on the event (as
//!   `trigger = "sample"` does) or busy-polls (as `spin` does).
//! - Unix datagram sockets: the same bytes, sample one way and command back,
//!   blocking receive on both ends.
//! - The sleep floor: a loop sleeping to absolute deadlines at the loop
//!   rate, doing nothing, recording how late each wake-up is.
//!
//! In the answer the far end writes its receive time into
//! `header.stamp_ns` and its send time into `header.sim_time_ns`, so both
//! one-way times are measured on the one CLOCK_MONOTONIC of the host.

use crate::stats::Series;
use iceoryx2::port::update_connections::UpdateConnections;
use ipc_types::{Header, StripeSample, TwistCommand, service as leaf};
use reach_rt::control_loop::sleep_until;
use reach_rt::ipc::{event_service, monotonic_ns, service, wait_for_event};
use std::fmt::Write as _;
use std::io::{BufRead, Write};
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::time::Duration;

/// The sequence number that tells a peer to stop.
const STOP: u64 = u64::MAX;

fn err(what: &str, e: impl std::fmt::Debug) -> String {
    format!("{what}: {e:?}")
}

/// The far end of the iceoryx2 ping-pong: answers every sample at once.
pub fn ipc_peer(namespace: &str, spin: bool) -> Result<(), String> {
    let node = reach_rt::ipc::node("bench-peer").map_err(|e| e.to_string())?;
    let samples = service::<StripeSample>(&node, namespace, leaf::STRIPE)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(8)
        .create()
        .map_err(|e| err("subscriber", e))?;
    let answers = service::<TwistCommand>(&node, namespace, leaf::COMMAND)
        .map_err(|e| e.to_string())?
        .publisher_builder()
        .create()
        .map_err(|e| err("publisher", e))?;
    let sample_ready = event_service(&node, namespace, leaf::SAMPLE_READY)
        .map_err(|e| e.to_string())?
        .listener_builder()
        .create()
        .map_err(|e| err("listener", e))?;
    let command_ready = event_service(&node, namespace, leaf::COMMAND_READY)
        .map_err(|e| e.to_string())?
        .notifier_builder()
        .create()
        .map_err(|e| err("notifier", e))?;
    println!("ready");
    let _ = std::io::stdout().flush();
    loop {
        let Ok(Some(sample)) = samples.receive() else {
            if !spin {
                let _ = wait_for_event(&sample_ready, Duration::from_millis(100));
            }
            continue;
        };
        let received = monotonic_ns();
        let h = sample.header;
        drop(sample);
        if h.seq == STOP {
            return Ok(());
        }
        let _ = answers.update_connections();
        let loan = answers.loan_uninit().map_err(|e| err("loan", e))?;
        let answer = TwistCommand {
            header: Header::new(h.seq, received, monotonic_ns()),
            source_seq: h.seq,
            source_stamp_ns: h.stamp_ns,
            ..TwistCommand::default()
        };
        loan.write_payload(answer)
            .send()
            .map_err(|e| err("send", e))?;
        let _ = command_ready.notify();
    }
}

/// The near end of the iceoryx2 ping-pong: `n` samples at `rate_hz`.
/// Returns (sample one-way, answer one-way, round trip).
pub fn ipc_ping(
    n: usize,
    rate_hz: f64,
    spin: bool,
    sample: &StripeSample,
) -> Result<(Series, Series, Series), String> {
    let tag = if spin { "spin" } else { "event" };
    let namespace = format!("bench{}ipc{tag}", std::process::id());
    let node = reach_rt::ipc::node("bench-ping").map_err(|e| e.to_string())?;
    let samples = service::<StripeSample>(&node, &namespace, leaf::STRIPE)
        .map_err(|e| e.to_string())?
        .publisher_builder()
        .create()
        .map_err(|e| err("publisher", e))?;
    let answers = service::<TwistCommand>(&node, &namespace, leaf::COMMAND)
        .map_err(|e| e.to_string())?
        .subscriber_builder()
        .buffer_size(8)
        .create()
        .map_err(|e| err("subscriber", e))?;
    let sample_ready = event_service(&node, &namespace, leaf::SAMPLE_READY)
        .map_err(|e| e.to_string())?
        .notifier_builder()
        .create()
        .map_err(|e| err("notifier", e))?;
    let command_ready = event_service(&node, &namespace, leaf::COMMAND_READY)
        .map_err(|e| e.to_string())?
        .listener_builder()
        .create()
        .map_err(|e| err("listener", e))?;
    let mut args = vec!["peer-ipc", "--namespace", namespace.as_str()];
    if spin {
        args.push("--spin");
    }
    let mut peer = spawn_self(&args)?;
    wait_ready(&mut peer)?;
    let _ = samples.update_connections();
    let _ = sample_ready.update_connections();
    let send = |seq: u64| -> Result<u64, String> {
        let loan = samples.loan_uninit().map_err(|e| err("loan", e))?;
        let mut loan = loan.write_payload(*sample);
        let stamp = monotonic_ns();
        loan.payload_mut().header = Header::new(seq, stamp, 0);
        loan.send().map_err(|e| err("send", e))?;
        let _ = sample_ready.notify();
        Ok(stamp)
    };
    let (mut there, mut back, mut round) = (
        Series::new(&format!("iceoryx2 {tag}: sample one-way")),
        Series::new(&format!("iceoryx2 {tag}: command one-way")),
        Series::new(&format!("iceoryx2 {tag}: round trip")),
    );
    let period = (1e9 / rate_hz) as u64;
    let mut deadline = monotonic_ns() + period;
    for k in 1..=n as u64 {
        sleep_until(deadline);
        deadline += period;
        let stamp = send(k)?;
        let give_up = stamp + 100_000_000;
        let answer = loop {
            if let Ok(Some(a)) = answers.receive() {
                if a.header.seq == k {
                    break Some(*a.payload());
                }
                continue;
            }
            let now = monotonic_ns();
            if now > give_up {
                break None;
            }
            if !spin {
                let _ = wait_for_event(&command_ready, Duration::from_nanos(give_up - now));
            }
        };
        let now = monotonic_ns();
        if let Some(a) = answer {
            there.push(a.header.stamp_ns as i64 - stamp as i64);
            back.push(now as i64 - a.header.sim_time_ns as i64);
            round.push(now as i64 - stamp as i64);
        }
    }
    let _ = send(STOP);
    let _ = peer.wait();
    Ok((there, back, round))
}

/// Bytes of a plain-data message.
fn bytes<T: Copy>(value: &T) -> &[u8] {
    // SAFETY: T is one of ipc_types' #[repr(C)] plain-data messages (numbers
    // and arrays of numbers, padding made explicit), so every byte is
    // initialised and reading it as u8 is valid for size_of::<T>() bytes.
    #[allow(unsafe_code)]
    unsafe {
        core::slice::from_raw_parts(core::ptr::from_ref(value).cast::<u8>(), size_of::<T>())
    }
}

fn u64_at(buf: &[u8], offset: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&buf[offset..offset + 8]);
    u64::from_ne_bytes(b)
}

/// Offsets of the header fields in every message (`Header` is first).
const SEQ: usize = 0;
const STAMP: usize = 8;
const SIM_TIME: usize = 16;

/// The far end of the Unix datagram alternative.
pub fn uds_peer(socket: &Path, reply: &Path) -> Result<(), String> {
    let _ = std::fs::remove_file(socket);
    let rx = UnixDatagram::bind(socket).map_err(|e| err("bind", e))?;
    let tx = UnixDatagram::unbound().map_err(|e| err("socket", e))?;
    println!("ready");
    let _ = std::io::stdout().flush();
    let mut buf = vec![0u8; size_of::<StripeSample>()];
    loop {
        let n = rx.recv(&mut buf).map_err(|e| err("recv", e))?;
        let received = monotonic_ns();
        if n < 24 {
            continue;
        }
        let (seq, stamp) = (u64_at(&buf, SEQ), u64_at(&buf, STAMP));
        if seq == STOP {
            let _ = std::fs::remove_file(socket);
            return Ok(());
        }
        let mut answer = TwistCommand {
            header: Header::new(seq, received, 0),
            source_seq: seq,
            source_stamp_ns: stamp,
            ..TwistCommand::default()
        };
        answer.header.sim_time_ns = monotonic_ns();
        tx.send_to(bytes(&answer), reply)
            .map_err(|e| err("send", e))?;
    }
}

/// The near end of the Unix datagram alternative.
pub fn uds_ping(
    n: usize,
    rate_hz: f64,
    sample: &StripeSample,
) -> Result<(Series, Series, Series), String> {
    let dir = std::env::temp_dir();
    let socket = dir.join(format!("reach-bench-{}-uds.sock", std::process::id()));
    let reply = dir.join(format!("reach-bench-{}-uds-reply.sock", std::process::id()));
    let _ = std::fs::remove_file(&reply);
    let rx = UnixDatagram::bind(&reply).map_err(|e| err("bind", e))?;
    rx.set_read_timeout(Some(Duration::from_millis(100)))
        .map_err(|e| err("timeout", e))?;
    let tx = UnixDatagram::unbound().map_err(|e| err("socket", e))?;
    let mut peer = spawn_self(&[
        "peer-uds",
        "--socket",
        socket.to_str().unwrap_or_default(),
        "--reply",
        reply.to_str().unwrap_or_default(),
    ])?;
    wait_ready(&mut peer)?;
    let mut message = *sample;
    let (mut there, mut back, mut round) = (
        Series::new("unix datagram: sample one-way"),
        Series::new("unix datagram: command one-way"),
        Series::new("unix datagram: round trip"),
    );
    let mut buf = vec![0u8; size_of::<TwistCommand>()];
    let period = (1e9 / rate_hz) as u64;
    let mut deadline = monotonic_ns() + period;
    for k in 1..=n as u64 {
        sleep_until(deadline);
        deadline += period;
        let stamp = monotonic_ns();
        message.header = Header::new(k, stamp, 0);
        tx.send_to(bytes(&message), &socket)
            .map_err(|e| err("send", e))?;
        loop {
            match rx.recv(&mut buf) {
                Ok(got) if got >= 24 && u64_at(&buf, SEQ) == k => {
                    let now = monotonic_ns();
                    there.push(u64_at(&buf, STAMP) as i64 - stamp as i64);
                    back.push(now as i64 - u64_at(&buf, SIM_TIME) as i64);
                    round.push(now as i64 - stamp as i64);
                    break;
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    message.header.seq = STOP;
    let _ = tx.send_to(bytes(&message), &socket);
    let _ = peer.wait();
    let _ = std::fs::remove_file(&reply);
    Ok((there, back, round))
}

/// The sleep floor: lateness of each absolute-deadline wake-up, written as
/// one number (ns) per line.
pub fn sleep_floor(rate_hz: f64, seconds: f64, out: &Path) -> Result<(), String> {
    let period = (1e9 / rate_hz) as u64;
    let n = (seconds * rate_hz) as usize;
    let mut late = Vec::with_capacity(n);
    let mut deadline = monotonic_ns() + period;
    for _ in 0..n {
        sleep_until(deadline);
        late.push(monotonic_ns().saturating_sub(deadline));
        deadline += period;
    }
    let mut text = String::with_capacity(late.len() * 8);
    for l in &late {
        let _ = writeln!(text, "{l}");
    }
    std::fs::write(out, text).map_err(|e| err("write", e))
}

/// Starts this executable with `args`, stdout piped for its "ready" line.
pub fn spawn_self(args: &[&str]) -> Result<std::process::Child, String> {
    let exe = std::env::current_exe().map_err(|e| err("own path", e))?;
    std::process::Command::new(exe)
        .args(args)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| err("spawn", e))
}

/// Waits for the child's "ready" line (readiness, never a sleep).
fn wait_ready(child: &mut std::process::Child) -> Result<(), String> {
    let out = child.stdout.take().ok_or("no stdout")?;
    let mut line = String::new();
    std::io::BufReader::new(out)
        .read_line(&mut line)
        .map_err(|e| err("read", e))?;
    if line.trim() == "ready" {
        Ok(())
    } else {
        Err(format!("peer did not start: `{}`", line.trim()))
    }
}
