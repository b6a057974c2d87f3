//! The iceoryx2 services of reach (architecture.md, "Services"), opened the
//! same way by every process so their settings always agree.

use core::fmt::Debug;
use iceoryx2::config::Config;
use iceoryx2::node::NodeState;
#[allow(unused_imports)]
use iceoryx2::prelude::FileDescriptorBased;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

/// Largest subscriber buffer any process may ask for. The recorder uses it
/// all so a 128 ms stall of its receive thread loses nothing at 1 kHz.
pub const SUBSCRIBER_MAX_BUFFER: usize = 128;
/// Subscribers per service: daemon or simulator, recorder, a test probe, spare.
pub const MAX_SUBSCRIBERS: usize = 4;
/// Publishers per service: one. Every stream has exactly one producer, so a
/// second reachd (or reach-sim) on a namespace in use cannot publish next to
/// the first: one controller drives one robot.
pub const MAX_PUBLISHERS: usize = 1;
/// Notifiers and listeners per event service.
pub const MAX_EVENT_PORTS: usize = 4;
/// Nodes per service.
pub const MAX_NODES: usize = 8;

/// An iceoryx2 failure, with what was being done.
#[derive(Debug, thiserror::Error)]
#[error("iceoryx2: {what}: {detail}")]
pub struct IpcError {
    /// What failed.
    pub what: String,
    /// iceoryx2's message.
    pub detail: String,
}

impl IpcError {
    pub(crate) fn new(what: impl Into<String>, detail: impl Debug) -> Self {
        Self {
            what: what.into(),
            detail: format!("{detail:?}"),
        }
    }
}

/// Loads the iceoryx2 config named by `REACH_ICEORYX2_CONFIG` (the systemd
/// units set it to the installed `deploy/iceoryx2.toml`); else iceoryx2
/// searches its usual places. Must run before the first node is created.
pub fn setup_config() -> Result<(), IpcError> {
    let Some(path) = std::env::var_os("REACH_ICEORYX2_CONFIG") else {
        return Ok(());
    };
    let text = path.to_string_lossy().into_owned();
    let file = iceoryx2::prelude::FilePath::new(text.as_bytes())
        .map_err(|e| IpcError::new(format!("iceoryx2 config path `{text}`"), e))?;
    Config::setup_global_config_from_file(&file)
        .map(|_| ())
        .map_err(|e| IpcError::new(format!("iceoryx2 config `{text}`"), e))
}

/// Logging and the deployment's iceoryx2 config, once per process, before
/// anything reads iceoryx2's global config (which would fix the defaults).
fn ensure_setup() -> Result<(), IpcError> {
    static SETUP: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    SETUP
        .get_or_init(|| {
            // iceoryx2 logs to stdout on its own; keep it to errors unless
            // IOX2_LOG_LEVEL asks for more (reach logs through tracing).
            iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
            setup_config().map_err(|e| e.to_string())
        })
        .clone()
        .map_err(|detail| IpcError {
            what: "iceoryx2 config".into(),
            detail,
        })
}

/// A node named `name` for this process.
pub fn node(name: &str) -> Result<Node<ipc::Service>, IpcError> {
    ensure_setup()?;
    let node_name =
        NodeName::new(name).map_err(|e| IpcError::new(format!("node name `{name}`"), e))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .create::<ipc::Service>()
        .map_err(|e| {
            let mut err = IpcError::new("create node", e);
            if let Some(owner) = foreign_domain() {
                err.detail = format!(
                    "{}: permission denied: the iceoryx2 domain (root {}, prefix {}) belongs to \
                     uid {owner}; run as the cell's user",
                    err.detail,
                    Config::global_config().global.root_path(),
                    Config::global_config().global.prefix,
                );
            }
            err
        })?;
    close_global_segment();
    Ok(node)
}

/// The owner of the configured iceoryx2 domain when it is not this process's
/// user and this user cannot enter it.
fn foreign_domain() -> Option<u32> {
    use std::os::unix::fs::MetadataExt;
    let root = Config::global_config().global.root_path().to_string();
    let me = rustix::process::geteuid().as_raw();
    let meta = std::fs::metadata(&root).ok()?;
    let denied = std::fs::read_dir(&root)
        .err()
        .is_some_and(|e| e.kind() == std::io::ErrorKind::PermissionDenied);
    (meta.uid() != me && (denied || !others_may_enter(meta.mode()))).then_some(meta.uid())
}

/// Whether a mode gives other users any access.
const fn others_may_enter(mode: u32) -> bool {
    mode & 0o007 != 0
}

/// iceoryx2 creates its node-id counter (`…node….global_mgmt`, POSIX shared
/// memory) open to every user (0666) on purpose, so that users can share a
/// domain. A reach cell's own domain (deploy/iceoryx2.toml's prefix) shares
/// nothing with other users: its owner closes it to them (0600), as every
/// other file of the cell already is. The other processes of the cell run
/// as the same user and still open it.
fn close_global_segment() {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let global = &Config::global_config().global;
    let prefix = global.prefix.to_string();
    // Only a domain of reach's own (the deployment's prefix): iceoryx2's
    // default domain may be shared with other users' applications.
    if prefix
        == iceoryx2::config::Config::default()
            .global
            .prefix
            .to_string()
    {
        return;
    }
    let suffix = global.node.global_mgmt_suffix.to_string();
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    let me = rustix::process::geteuid().as_raw();
    for entry in entries.filter_map(Result::ok) {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if !(name.starts_with(&prefix) && name.ends_with(&suffix)) {
            continue;
        }
        if let Ok(meta) = entry.metadata()
            && meta.uid() == me
            && meta.mode() & 0o077 != 0
        {
            let _ = std::fs::set_permissions(entry.path(), std::fs::Permissions::from_mode(0o600));
        }
    }
}

/// `{namespace}/{leaf}` as text and as an iceoryx2 service name.
fn service_name(namespace: &str, leaf: &str) -> Result<(String, ServiceName), IpcError> {
    let full = format!("{namespace}/{leaf}");
    let name: ServiceName = full
        .as_str()
        .try_into()
        .map_err(|e| IpcError::new(format!("service name `{full}`"), e))?;
    Ok((full, name))
}

/// Opens (or creates) `{namespace}/{leaf}` with payload `T`. A payload of
/// another layout version has another type name, so this fails with a
/// type mismatch instead of misreading.
pub fn service<T: Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    namespace: &str,
    leaf: &str,
) -> Result<PortFactory<ipc::Service, T, ()>, IpcError> {
    let (full, name) = service_name(namespace, leaf)?;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .subscriber_max_buffer_size(SUBSCRIBER_MAX_BUFFER)
        .history_size(0)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| {
            let mut err = IpcError::new(format!("open service `{full}`"), e);
            if err.detail.contains("IncompatibleTypes") {
                // The type name carries the layout version (ipc_types).
                err.detail = format!(
                    "{}: the service carries another payload type, so a reach build of another \
                     layout version (this one is v{}) is using namespace `{namespace}`; \
                     run one build per namespace",
                    err.detail,
                    ipc_types::LAYOUT_VERSION
                );
            }
            err
        })
}

/// Clients of `{ns}/control` at once (operators' `reach ctl`, the demo, tests).
pub const MAX_CONTROL_CLIENTS: usize = 8;

/// The request-response service `{namespace}/control`. The daemon creates
/// it (`create`); clients only open it, so a namespace without a daemon says
/// so instead of waiting for an answer that never comes.
pub fn control_service(
    node: &Node<ipc::Service>,
    namespace: &str,
    create: bool,
) -> Result<
    iceoryx2::service::port_factory::request_response::PortFactory<
        ipc::Service,
        ipc_types::ControlRequest,
        (),
        ipc_types::ControlResponse,
        (),
    >,
    IpcError,
> {
    let (full, name) = service_name(namespace, ipc_types::service::CONTROL)?;
    let builder = node
        .service_builder(&name)
        .request_response::<ipc_types::ControlRequest, ipc_types::ControlResponse>()
        .max_servers(1)
        .max_clients(MAX_CONTROL_CLIENTS)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .max_nodes(MAX_NODES + MAX_CONTROL_CLIENTS);
    let result = if create {
        builder.open_or_create()
    } else {
        builder.open().map_err(|e| {
            iceoryx2::service::builder::request_response::RequestResponseOpenOrCreateError::RequestResponseOpenError(e)
        })
    };
    result.map_err(|e| IpcError::new(format!("open service `{full}`"), e))
}

/// Opens (or creates) the event service `{namespace}/{leaf}`.
pub fn event_service(
    node: &Node<ipc::Service>,
    namespace: &str,
    leaf: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, IpcError> {
    let (full, name) = service_name(namespace, leaf)?;
    node.service_builder(&name)
        .event()
        .max_notifiers(MAX_EVENT_PORTS)
        .max_listeners(MAX_EVENT_PORTS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| IpcError::new(format!("open event service `{full}`"), e))
}

/// Waits up to `timeout` for a notification on `listener` and drains what
/// arrived; true when something did. Allocation-free.
///
/// `Listener::timed_wait` rests on the socket's `SO_RCVTIMEO`, which Linux
/// rounds up to scheduler ticks (4–10 ms): useless for a 1 ms loop. This
/// waits on the listener's file descriptor with `ppoll`, which has
/// high-resolution timers, then takes the notifications without blocking.
pub fn wait_for_event(
    listener: &iceoryx2::port::listener::Listener<ipc::Service>,
    timeout: core::time::Duration,
) -> bool {
    // SAFETY: the descriptor is owned by `listener`, which outlives this call;
    // it is only polled here, never closed or read.
    #[allow(unsafe_code)]
    let fd = unsafe { listener.file_descriptor().native_handle() };
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask.
    #[allow(unsafe_code)]
    let ready = unsafe { libc::ppoll(&raw mut pfd, 1, &raw const ts, core::ptr::null()) };
    if ready <= 0 {
        return false;
    }
    listener.try_wait(|_| {}).is_ok_and(|n| n > 0)
}

/// Removes the shared-memory resources of nodes whose process died.
/// Returns how many dead nodes were cleaned.
#[must_use]
pub fn cleanup_dead_nodes() -> usize {
    // The deployment's root, not the default one.
    if ensure_setup().is_err() {
        return 0;
    }
    let mut cleaned = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// The namespace from `--namespace`, else `REACH_NAMESPACE`, else `reach`.
#[must_use]
pub fn namespace(flag: Option<&str>) -> String {
    resolve_namespace(flag, ipc_types::DEFAULT_NAMESPACE)
}

/// The namespace from `--namespace`, else `REACH_NAMESPACE`, else `fallback`
/// (reachd's is its config's `namespace`).
#[must_use]
pub fn resolve_namespace(flag: Option<&str>, fallback: &str) -> String {
    flag.map(str::to_string)
        .or_else(|| {
            std::env::var("REACH_NAMESPACE")
                .ok()
                .filter(|s| !s.is_empty())
        })
        .unwrap_or_else(|| fallback.to_string())
}

/// CLOCK_MONOTONIC now, ns (comparable across processes on the host).
#[must_use]
pub fn monotonic_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// CPU time the calling thread has used, ns: the loop's own work, without
/// the time the scheduler gave to others.
#[must_use]
pub fn thread_cpu_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::ThreadCPUTime);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}
