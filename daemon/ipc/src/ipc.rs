//! The iceoryx2 services of reach (architecture.md, "Services"), opened the
//! same way by every process so their settings always agree.

use core::fmt::Debug;
use iceoryx2::config::Config;
use iceoryx2::node::NodeState;
#[allow(unused_imports)]
use iceoryx2::prelude::FileDescriptorBased;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventCreateError, EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::builder::request_response::{
    RequestResponseCreateError, RequestResponseOpenError, RequestResponseOpenOrCreateError,
};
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

/// An iceoryx2 failure: which one, and on what. The cases a reach process
/// acts on or explains (a foreign layout, a namespace or service in use, a
/// service that does not exist, a foreign domain) are their own variants,
/// matched from iceoryx2's error enums.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The iceoryx2 config file named by `REACH_ICEORYX2_CONFIG` could not be
    /// loaded.
    #[error("iceoryx2: iceoryx2 config `{path}`: {detail}")]
    Config {
        /// The file.
        path: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A node, service or path name iceoryx2 does not accept.
    #[error("iceoryx2: {kind} `{name}`: {detail}")]
    InvalidName {
        /// "node name", "service name" or "iceoryx2 config path".
        kind: &'static str,
        /// The name.
        name: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// The node could not be created because the iceoryx2 domain belongs to
    /// another user, who keeps it closed.
    #[error(
        "iceoryx2: create node: {detail}: permission denied: the iceoryx2 domain (root {root}, \
         prefix {prefix}) belongs to uid {owner}; run as the cell's user"
    )]
    ForeignDomain {
        /// iceoryx2's error.
        detail: String,
        /// The domain's root directory.
        root: String,
        /// The domain's prefix.
        prefix: String,
        /// The domain's owner.
        owner: u32,
    },
    /// The node could not be created for another reason.
    #[error("iceoryx2: create node: {detail}")]
    Node {
        /// iceoryx2's error.
        detail: String,
    },
    /// The service exists with another payload type: a reach build of
    /// another layout version uses the namespace (the type name carries the
    /// layout version, ipc_types).
    #[error(
        "iceoryx2: open service `{service}`: IncompatibleTypes: the service carries another \
         payload type, so a reach build of another layout version (this one is v{version}) is \
         using namespace `{namespace}`; run one build per namespace",
        version = ipc_types::LAYOUT_VERSION
    )]
    IncompatibleLayout {
        /// The full service name.
        service: String,
        /// Its namespace.
        namespace: String,
    },
    /// The service exists with other settings or another messaging pattern
    /// (a program other than reach, or a reach of other limits).
    #[error("iceoryx2: open service `{service}`: {detail}: the service exists with other settings")]
    IncompatibleService {
        /// The full service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// The service exists but has no room for this node (its nodes, or
    /// the ports it allows, are all taken).
    #[error("iceoryx2: open service `{service}`: {detail}: the service is in use to its limit")]
    InUse {
        /// The full service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A service only opened (never created) does not exist.
    #[error("iceoryx2: open service `{service}`: DoesNotExist: no process offers it")]
    DoesNotExist {
        /// The full service name.
        service: String,
    },
    /// This user may not open the service.
    #[error(
        "iceoryx2: open service `{service}`: InsufficientPermissions: it belongs to another user"
    )]
    PermissionDenied {
        /// The full service name.
        service: String,
    },
    /// The service could not be opened or created for another reason.
    #[error("iceoryx2: open service `{service}`: {detail}")]
    Service {
        /// The full service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A port (publisher, subscriber, notifier, listener, server, client)
    /// or a thread serving ports could not be created.
    #[error("iceoryx2: {what}: {detail}")]
    Port {
        /// What was being created.
        what: String,
        /// The underlying error.
        detail: String,
    },
}

impl IpcError {
    /// A failure to create `what` (a port, or a thread serving ports).
    // Takes the error by value, as `map_err` hands it over.
    #[allow(clippy::needless_pass_by_value)]
    pub fn new(what: impl Into<String>, detail: impl Debug) -> Self {
        Self::Port {
            what: what.into(),
            detail: format!("{detail:?}"),
        }
    }
}

/// How an open-or-create failure of a service reads, from iceoryx2's open
/// and create cases (one mapping for the three messaging patterns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum OpenFailure {
    DoesNotExist,
    IncompatibleTypes,
    Incompatible,
    InUse,
    PermissionDenied,
    Other,
}

impl OpenFailure {
    fn into_error(self, service: String, namespace: &str, detail: &impl Debug) -> IpcError {
        let detail = format!("{detail:?}");
        match self {
            Self::DoesNotExist => IpcError::DoesNotExist { service },
            Self::IncompatibleTypes => IpcError::IncompatibleLayout {
                service,
                namespace: namespace.to_string(),
            },
            Self::Incompatible => IpcError::IncompatibleService { service, detail },
            Self::InUse => IpcError::InUse { service, detail },
            Self::PermissionDenied => IpcError::PermissionDenied { service },
            Self::Other => IpcError::Service { service, detail },
        }
    }
}

fn pubsub_failure(e: PublishSubscribeOpenOrCreateError) -> OpenFailure {
    use PublishSubscribeOpenError as O;
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(o) => match o {
            O::DoesNotExist => OpenFailure::DoesNotExist,
            O::IncompatibleTypes => OpenFailure::IncompatibleTypes,
            O::IncompatibleMessagingPattern
            | O::IncompatibleAttributes
            | O::IncompatibleOverflowBehavior
            | O::DoesNotSupportRequestedMinBufferSize
            | O::DoesNotSupportRequestedMinHistorySize
            | O::DoesNotSupportRequestedMinSubscriberBorrowedSamples
            | O::DoesNotSupportRequestedAmountOfPublishers
            | O::DoesNotSupportRequestedAmountOfSubscribers
            | O::DoesNotSupportRequestedAmountOfNodes => OpenFailure::Incompatible,
            O::ExceedsMaxNumberOfNodes => OpenFailure::InUse,
            O::InsufficientPermissions => OpenFailure::PermissionDenied,
            _ => OpenFailure::Other,
        },
        PublishSubscribeOpenOrCreateError::PublishSubscribeCreateError(
            PublishSubscribeCreateError::InsufficientPermissions,
        ) => OpenFailure::PermissionDenied,
        _ => OpenFailure::Other,
    }
}

fn event_failure(e: EventOpenOrCreateError) -> OpenFailure {
    use EventOpenError as O;
    match e {
        EventOpenOrCreateError::EventOpenError(o) => match o {
            O::DoesNotExist => OpenFailure::DoesNotExist,
            O::IncompatibleMessagingPattern
            | O::IncompatibleAttributes
            | O::IncompatibleDeadline
            | O::IncompatibleNotifierCreatedEvent
            | O::IncompatibleNotifierDroppedEvent
            | O::IncompatibleNotifierDeadEvent
            | O::DoesNotSupportRequestedAmountOfNotifiers
            | O::DoesNotSupportRequestedAmountOfListeners
            | O::DoesNotSupportRequestedMaxEventId
            | O::DoesNotSupportRequestedAmountOfNodes => OpenFailure::Incompatible,
            O::ExceedsMaxNumberOfNodes => OpenFailure::InUse,
            O::InsufficientPermissions => OpenFailure::PermissionDenied,
            _ => OpenFailure::Other,
        },
        EventOpenOrCreateError::EventCreateError(EventCreateError::InsufficientPermissions) => {
            OpenFailure::PermissionDenied
        }
        _ => OpenFailure::Other,
    }
}

fn request_response_failure(e: RequestResponseOpenOrCreateError) -> OpenFailure {
    use RequestResponseOpenError as O;
    match e {
        RequestResponseOpenOrCreateError::RequestResponseOpenError(o) => match o {
            O::DoesNotExist => OpenFailure::DoesNotExist,
            O::IncompatibleRequestOrResponseType => OpenFailure::IncompatibleTypes,
            O::IncompatibleAttributes
            | O::IncompatibleMessagingPattern
            | O::IncompatibleOverflowBehaviorForRequests
            | O::IncompatibleOverflowBehaviorForResponses
            | O::IncompatibleBehaviorForFireAndForgetRequests
            | O::DoesNotSupportRequestedAmountOfClientRequestLoans
            | O::DoesNotSupportRequestedAmountOfActiveRequestsPerClient
            | O::DoesNotSupportRequestedResponseBufferSize
            | O::DoesNotSupportRequestedAmountOfServers
            | O::DoesNotSupportRequestedAmountOfClients
            | O::DoesNotSupportRequestedAmountOfNodes
            | O::DoesNotSupportRequestedAmountOfBorrowedResponsesPerPendingResponse => {
                OpenFailure::Incompatible
            }
            O::ExceedsMaxNumberOfNodes => OpenFailure::InUse,
            O::InsufficientPermissions => OpenFailure::PermissionDenied,
            _ => OpenFailure::Other,
        },
        RequestResponseOpenOrCreateError::RequestResponseCreateError(
            RequestResponseCreateError::InsufficientPermissions,
        ) => OpenFailure::PermissionDenied,
        _ => OpenFailure::Other,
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
    let file =
        iceoryx2::prelude::FilePath::new(text.as_bytes()).map_err(|e| IpcError::InvalidName {
            kind: "iceoryx2 config path",
            name: text.clone(),
            detail: format!("{e:?}"),
        })?;
    Config::setup_global_config_from_file(&file)
        .map(|_| ())
        .map_err(|e| IpcError::Config {
            path: text,
            detail: format!("{e:?}"),
        })
}

/// Logging and the deployment's iceoryx2 config, once per process, before
/// anything reads iceoryx2's global config (which would fix the defaults).
fn ensure_setup() -> Result<(), IpcError> {
    // The first outcome, kept: the global config cannot be set up twice.
    static SETUP: std::sync::OnceLock<Result<(), (String, String)>> = std::sync::OnceLock::new();
    SETUP
        .get_or_init(|| {
            // iceoryx2 logs to stdout on its own; keep it to errors unless
            // IOX2_LOG_LEVEL asks for more (reach logs through tracing).
            iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
            setup_config().map_err(|e| match e {
                IpcError::Config { path, detail } => (path, detail),
                other => (String::new(), other.to_string()),
            })
        })
        .clone()
        .map_err(|(path, detail)| IpcError::Config { path, detail })
}

/// A node named `name` for this process.
pub fn node(name: &str) -> Result<Node<ipc::Service>, IpcError> {
    ensure_setup()?;
    let node_name = NodeName::new(name).map_err(|e| IpcError::InvalidName {
        kind: "node name",
        name: name.to_string(),
        detail: format!("{e:?}"),
    })?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .create::<ipc::Service>()
        .map_err(|e| {
            let detail = format!("{e:?}");
            match foreign_domain() {
                Some(owner) => IpcError::ForeignDomain {
                    detail,
                    root: Config::global_config().global.root_path().to_string(),
                    prefix: Config::global_config().global.prefix.to_string(),
                    owner,
                },
                None => IpcError::Node { detail },
            }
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
        .map_err(|e| IpcError::InvalidName {
            kind: "service name",
            name: full.clone(),
            detail: format!("{e:?}"),
        })?;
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
        .map_err(|e| pubsub_failure(e).into_error(full, namespace, &e))
}

/// Frames an extractor's subscriber of `{ns}/frame` holds unread: one that
/// falls behind wants the newest, not a backlog.
pub const FRAME_BUFFER: usize = 2;

/// Frames a recorder's subscriber of `{ns}/frame` holds unread: a recorder
/// that keeps every frame (for replay) rides out a stall of 8 frame
/// periods (80 ms at 100 frames/s) on a busy machine. The most any
/// subscriber may ask for; the shared memory is sized by it (frames of
/// 2 MiB × 9 × [`FRAME_SUBSCRIBERS`]).
pub const FRAME_BUFFER_RECORDER: usize = 8;

/// Subscribers of `{ns}/frame` at once (reach-cam; reach-rec, every frame
/// for replay and a decimated one for viewing; a viewer). Each costs the
/// publisher's segment its buffer of 2 MiB frames.
pub const FRAME_SUBSCRIBERS: usize = 4;

/// Opens (or creates) `{namespace}/frame`: as [`service`], with the small
/// buffers a 2 MiB payload needs (the shared memory is sized by buffers ×
/// subscribers × payload). Publisher and subscribers open it with this one
/// function, so their settings always match.
pub fn frame_service(
    node: &Node<ipc::Service>,
    namespace: &str,
) -> Result<PortFactory<ipc::Service, ipc_types::frame::Frame, ()>, IpcError> {
    let (full, name) = service_name(namespace, ipc_types::frame::FRAME_SERVICE)?;
    node.service_builder(&name)
        .publish_subscribe::<ipc_types::frame::Frame>()
        .subscriber_max_buffer_size(FRAME_BUFFER_RECORDER)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .max_subscribers(FRAME_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| pubsub_failure(e).into_error(full, namespace, &e))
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
    result.map_err(|e| request_response_failure(e).into_error(full, namespace, &e))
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
        .map_err(|e| event_failure(e).into_error(full, namespace, &e))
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

/// Loans a frame on `{ns}/frame`, zeroed in place: a frame is 2 MiB and
/// must never be built on a stack (test threads have 2 MiB in all), and a
/// half-written frame must not expose uninitialised shared memory.
pub fn loan_zeroed_frame(
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, ipc_types::frame::Frame, ()>,
) -> Result<iceoryx2::sample_mut::SampleMut<ipc::Service, ipc_types::frame::Frame, ()>, IpcError> {
    let mut slot = publisher
        .loan_uninit()
        .map_err(|e| IpcError::new("loan a frame", e))?;
    ipc_types::frame::Frame::zeroed_in_place(slot.payload_mut());
    // SAFETY: `zeroed_in_place` has written every byte of the payload, and
    // all-zero bytes are a valid `Frame`.
    #[allow(unsafe_code)]
    let sample = unsafe { slot.assume_init() };
    Ok(sample)
}
