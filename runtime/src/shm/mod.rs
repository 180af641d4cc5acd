//! Shared-memory transport (contract 3, iceoryx2 0.10): the patch sidecar, its client, and
//! the action-chunk publisher and subscriber.
//!
//! - [`wire`]: the headers and request validation every side agrees on.
//! - [`sidecar`]: the request-response server behind `failpatch sidecar`.
//! - [`client`]: a Rust client with a deadline (behind `fp_shm_client_*`).
//! - [`chunks`]: publish-subscribe of finished action chunks (`failpatch/actions`).
//! - [`uds`]: the same patch exchange over a Unix domain socket, for benchmarks.
//! - [`wait`]: deadline-exact waiting (polling CLOCK_MONOTONIC, guarded sleeps) and the
//!   sidecar's adaptive poll window.
//!
//! iceoryx2 keeps its resources per user in `/dev/shm` and `/tmp/iceoryx2`. Every node this
//! module creates first removes the resources of dead nodes, so a process killed with
//! SIGKILL never blocks the next start.

pub mod chunks;
pub mod client;
pub mod sidecar;
pub mod uds;
pub mod wait;
pub mod wire;

use iceoryx2::prelude::*;

pub use chunks::{routes_field, ChunkPublisher, ChunkSubscriber, PublishedChunk};
pub use client::{ShmClient, ShmPatch};
pub use sidecar::{Sidecar, SidecarOptions, SidecarStats};
pub use wire::{ActionChunk, PatchRequest, PatchResponse, RequestError};

/// What went wrong in the shared-memory transport.
#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    /// An argument was out of range (e.g. `max_rows = 0`, a buffer of the wrong length).
    #[error("{0}")]
    InvalidArgument(String),
    /// A service name iceoryx2 does not accept.
    #[error("invalid service name {name:?}: {reason}")]
    InvalidServiceName {
        /// The name given.
        name: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// An iceoryx2 operation failed.
    #[error("could not {what} for service {service:?}: {reason}")]
    Ipc {
        /// The operation.
        what: &'static str,
        /// The service involved.
        service: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// The patch service does not exist (no sidecar has run with this name).
    #[error("service {0:?} is not available: is `failpatch sidecar` running?")]
    Unavailable(String),
    /// Another sidecar already serves this patch service (one server per service).
    #[error("service {service:?} is already served by another sidecar (pid {})", pid_list(.pids))]
    AlreadyServed {
        /// The service name.
        service: String,
        /// The process ids of the live sidecars found on it (empty: not identified).
        pids: Vec<i32>,
    },
    /// No response arrived before the deadline; the caller keeps its unpatched result.
    #[error("no response within the deadline of {0:?}")]
    Timeout(std::time::Duration),
    /// The sidecar answered with an error status (an `fp_status` code).
    #[error("the sidecar rejected the request with status {0}")]
    Rejected(i32),
    /// SIGINT or SIGTERM arrived while starting up.
    #[error("interrupted by a termination signal")]
    Interrupted,
    /// A response that disagrees with its own header or the request.
    #[error("malformed response: {0}")]
    BadResponse(String),
}

impl ShmError {
    /// The `fp_status` code for this error.
    pub fn status(&self) -> crate::status::fp_status {
        use crate::status::fp_status::*;
        match self {
            ShmError::InvalidArgument(_) | ShmError::InvalidServiceName { .. } => {
                FP_STATUS_INVALID_ARGUMENT
            }
            ShmError::Ipc { .. } | ShmError::Unavailable(_) => FP_STATUS_UNAVAILABLE,
            ShmError::AlreadyServed { .. } => FP_STATUS_BUSY,
            ShmError::Timeout(_) => FP_STATUS_TIMEOUT,
            ShmError::Rejected(code) => crate::status::fp_status::from_code(*code),
            ShmError::BadResponse(_) => FP_STATUS_INVALID_FORMAT,
            ShmError::Interrupted => FP_STATUS_UNAVAILABLE,
        }
    }
}

fn pid_list(pids: &[i32]) -> String {
    match pids {
        [] => "unknown".to_string(),
        pids => pids
            .iter()
            .map(i32::to_string)
            .collect::<Vec<_>>()
            .join(", "),
    }
}

pub(crate) fn ipc_error(what: &'static str, service: &str, e: impl std::fmt::Debug) -> ShmError {
    ShmError::Ipc {
        what,
        service: service.to_string(),
        reason: format!("{e:?}"),
    }
}

/// The three iceoryx2 service names of one patch service.
pub(crate) struct ServiceNames {
    pub patch: ServiceName,
    pub request_ready: ServiceName,
    pub response_ready: ServiceName,
}

pub(crate) fn service_name(name: &str) -> Result<ServiceName, ShmError> {
    ServiceName::new(name).map_err(|e| ShmError::InvalidServiceName {
        name: name.to_string(),
        reason: format!("{e:?}"),
    })
}

pub(crate) fn service_names(base: &str) -> Result<ServiceNames, ShmError> {
    Ok(ServiceNames {
        patch: service_name(base)?,
        request_ready: service_name(&format!("{base}{}", wire::REQUEST_READY_SUFFIX))?,
        response_ready: service_name(&format!("{base}{}", wire::RESPONSE_READY_SUFFIX))?,
    })
}

/// Creates an IPC node named `name` and removes what dead nodes left behind.
///
/// With `handle_signals` the node installs SIGINT/SIGTERM handlers (`Node::wait` reports
/// them; the sidecar binary); library users keep their own signal handlers.
pub(crate) fn create_node(name: &str) -> Result<Node<ipc::Service>, ShmError> {
    let node_name = NodeName::new(name).map_err(|e| ipc_error("name the node", name, e))?;
    // Signals are never iceoryx2's: a process that wants SIGINT/SIGTERM handled uses
    // crate::signals (iceoryx2 0.10 can lose a termination request, see there).
    let node = NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| ipc_error("create an iceoryx2 node", name, e))?;
    let state = node.try_cleanup_dead_nodes();
    tracing::debug!("dead-node cleanup: {state:?}");
    Ok(node)
}

/// CLOCK_MONOTONIC now, in nanoseconds (the clock of `ActionChunk` timestamps).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec to a valid pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}
