//! The patch server behind `failpatch sidecar`: an iceoryx2 request-response server that
//! patches one denoising step's hidden states per request (contract 3).
//!
//! Requests are read in place from shared memory and responses are written straight into
//! loaned shared memory: the only copies are the ones the patch itself makes. Sizes are
//! static (`initial_max_slice_len` is `max_rows * (d + A)` for responses), so serving never
//! reallocates. The server notifies `<service>/response-ready` after every answer.
//!
//! Waiting ([`Sidecar::run`]): after each answer the server polls for the next request
//! for an adaptive window ([`PollWindow`], at most `SidecarOptions::poll_max`); only then
//! does it drain the `<service>/request-ready` wake-ups (never while polling, so a
//! client's notify stays one cheap syscall), look once more, and sleep on the event. A
//! wake-up without a request is a client's `arm()`: the server then polls for up to
//! `SidecarOptions::arm_window` for the request that follows.

use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;

use super::wait::{self, PollWindow};
use super::wire::{
    validate_request, PatchRequest, PatchResponse, FLAG_RETURN_HIDDEN, REQUEST_READY_SUFFIX,
    RESPONSE_READY_SUFFIX, WIRE_VERSION,
};
use super::{ipc_error, ShmError};
use crate::reb::{PatchError, Patcher, Reb};

/// The iceoryx2 node name of every sidecar (how a second one finds the first).
const SIDECAR_NODE: &str = "failpatch-sidecar";

/// How long one wait on the request-ready event lasts before the server checks for
/// SIGINT/SIGTERM (a request that arrives wakes it at once).
const WAKE_INTERVAL: Duration = Duration::from_millis(100);

/// Most requests [`Sidecar::serve_pending`] answers per call, so a client that sends
/// back-to-back cannot keep the server from noticing SIGINT/SIGTERM.
const MAX_BATCH: usize = 64;

/// Default `SidecarOptions::poll_max`: Linux haltpoll's default, and more than the gap
/// between back-to-back requests of one client.
pub const DEFAULT_POLL_MAX: Duration = Duration::from_micros(200);

/// Default `SidecarOptions::arm_window`: one pi0.5 action-expert step on a GPU, with room.
pub const DEFAULT_ARM_WINDOW: Duration = Duration::from_millis(20);

/// Settings of a [`Sidecar`].
#[derive(Clone, Debug)]
pub struct SidecarOptions {
    /// Name of the patch service; the event services append `/request-ready` and
    /// `/response-ready`.
    pub service: String,
    /// Largest `rows` a request may carry (the chunk length H).
    pub max_rows: usize,
    /// Install SIGINT/SIGTERM handlers so [`Sidecar::run`] returns on them (the CLI does;
    /// an embedding program that has its own handlers leaves this off).
    pub handle_signals: bool,
    /// Arithmetic of the expert GEMMs (f32 by default; bf16 is opt-in).
    pub precision: crate::reb::Precision,
    /// Upper bound of the adaptive poll window after an answer (`Duration::ZERO`: always
    /// sleep on the event).
    pub poll_max: Duration,
    /// How long a wake-up without a request (a client's `arm()`) keeps the server polling.
    pub arm_window: Duration,
    /// Threads that compute an expert route, the serving thread included (1 by default;
    /// [`crate::reb::PatcherOptions::threads`]). An `arm()` also wakes the workers.
    pub threads: usize,
    /// Pin patch worker `i` (1..threads) to CPU `worker_cpu + i - 1`.
    pub worker_cpu: Option<usize>,
}

impl Default for SidecarOptions {
    fn default() -> Self {
        SidecarOptions {
            service: super::wire::DEFAULT_PATCH_SERVICE.to_string(),
            max_rows: 50,
            handle_signals: false,
            precision: crate::reb::Precision::F32,
            poll_max: DEFAULT_POLL_MAX,
            arm_window: DEFAULT_ARM_WINDOW,
            threads: 1,
            worker_cpu: None,
        }
    }
}

/// Counters of a running sidecar.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SidecarStats {
    /// Requests answered with status 0.
    pub served: u64,
    /// Requests answered with an error status.
    pub rejected: u64,
    /// Responses that could not be delivered (the client was gone).
    pub undeliverable: u64,
    /// Requests skipped because their client had stopped waiting (deadline passed or
    /// process gone) before the sidecar got to them.
    pub abandoned: u64,
}

type PatchServer = Server<ipc::Service, [f32], PatchRequest, [f32], PatchResponse>;

/// A patch server bound to its services; call [`Sidecar::run`] or [`Sidecar::serve_pending`].
pub struct Sidecar {
    // Field order is drop order: ports before the node that owns them.
    server: PatchServer,
    request_ready: Listener<ipc::Service>,
    response_ready: Notifier<ipc::Service>,
    patcher: Patcher,
    options: SidecarOptions,
    hidden_dim: usize,
    action_dim: usize,
    stats: SidecarStats,
    /// Keeps the services alive.
    _node: Node<ipc::Service>,
}

impl Sidecar {
    /// Creates the node (removing the resources of dead nodes first, so a sidecar killed
    /// with SIGKILL never blocks its successor), the patch service and both event services.
    pub fn new(reb: Arc<Reb>, options: SidecarOptions) -> Result<Self, ShmError> {
        if options.max_rows == 0 {
            return Err(ShmError::InvalidArgument(
                "max_rows must be at least 1".into(),
            ));
        }
        let dims = reb.dims();
        let hidden_dim = dims.hidden_dim;
        let action_dim = if reb.has_action_proj() {
            dims.action_dim
        } else {
            0
        };
        let patcher = Patcher::with_options(
            reb,
            crate::reb::PatcherOptions {
                max_rows: options.max_rows,
                precision: options.precision,
                threads: options.threads,
                worker_cpu: options.worker_cpu,
                // Poll as long as the server does after an arm: the request follows.
                worker_spin: options.arm_window.max(options.poll_max),
                ..crate::reb::PatcherOptions::default()
            },
        )
        .map_err(|e| ShmError::InvalidArgument(e.to_string()))?;

        // Our own SIGINT/SIGTERM flag (crate::signals), not iceoryx2's: installed before the
        // services exist, so a signal right after start-up is a clean shutdown.
        let node = super::create_node(SIDECAR_NODE)?;
        if options.handle_signals {
            crate::signals::install_termination_handlers().map_err(|e| {
                ShmError::InvalidArgument(format!("cannot install SIGINT/SIGTERM handlers: {e}"))
            })?;
            if crate::signals::termination_requested() {
                return Err(ShmError::Interrupted);
            }
        }
        let names = super::service_names(&options.service)?;
        let service = node
            .service_builder(&names.patch)
            .request_response::<[f32], [f32]>()
            .request_user_header::<PatchRequest>()
            .response_user_header::<PatchResponse>()
            // One server per service: iceoryx2 would otherwise let a second sidecar serve
            // the same requests, and clients would get answers from either REB.
            .max_servers(1)
            .open_or_create()
            .map_err(|e| ipc_error("open or create the patch service", &options.service, e))?;
        let slice_len = options
            .max_rows
            .checked_mul(hidden_dim + action_dim)
            .ok_or_else(|| {
                ShmError::InvalidArgument(format!(
                    "max_rows {} x {} values per row overflows",
                    options.max_rows,
                    hidden_dim + action_dim
                ))
            })?;
        let server = service
            .server_builder()
            .initial_max_slice_len(slice_len)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| match e {
                iceoryx2::service::port_factory::server::ServerCreateError::ExceedsMaxSupportedServers => {
                    ShmError::AlreadyServed {
                        service: options.service.clone(),
                        pids: running_sidecars(&service, node.id()),
                    }
                }
                e => ipc_error("create the patch server", &options.service, e),
            })?;
        let request_ready = node
            .service_builder(&names.request_ready)
            .event()
            .open_or_create()
            .map_err(|e| ipc_error("open the request-ready event", &options.service, e))?
            .listener_builder()
            .create()
            .map_err(|e| ipc_error("create the request-ready listener", &options.service, e))?;
        let response_ready = node
            .service_builder(&names.response_ready)
            .event()
            .open_or_create()
            .map_err(|e| ipc_error("open the response-ready event", &options.service, e))?
            .notifier_builder()
            .create()
            .map_err(|e| ipc_error("create the response-ready notifier", &options.service, e))?;
        Ok(Sidecar {
            server,
            request_ready,
            response_ready,
            patcher,
            options,
            hidden_dim,
            action_dim,
            stats: SidecarStats::default(),
            _node: node,
        })
    }

    /// The services this sidecar serves: patch, request-ready, response-ready.
    pub fn service_names(&self) -> [String; 3] {
        let s = &self.options.service;
        [
            s.clone(),
            format!("{s}{REQUEST_READY_SUFFIX}"),
            format!("{s}{RESPONSE_READY_SUFFIX}"),
        ]
    }

    /// Counters so far.
    pub fn stats(&self) -> SidecarStats {
        self.stats
    }

    /// Serves until SIGINT or SIGTERM (with `handle_signals`): answers, polls for the next
    /// request within the adaptive window, then sleeps on the request-ready event (see the
    /// module documentation).
    pub fn run(&mut self) -> Result<SidecarStats, ShmError> {
        let mut window = PollWindow::new(self.options.poll_max);
        loop {
            self.poll_and_serve(window.current())?;
            if self.options.handle_signals && crate::signals::termination_requested() {
                tracing::info!(
                    served = self.stats.served,
                    rejected = self.stats.rejected,
                    undeliverable = self.stats.undeliverable,
                    abandoned = self.stats.abandoned,
                    "termination requested; shutting down"
                );
                return Ok(self.stats);
            }
            // Drop the wake-ups of requests already answered, then look once more: a
            // request whose wake-up was just dropped must not wait for the next one.
            let _ = self.request_ready.try_wait(|_| {});
            if self.serve_pending()? > 0 {
                continue;
            }
            let slept_at = Instant::now();
            let woken = self.wait_for_requests(WAKE_INTERVAL);
            let pending = self.server.has_requests().unwrap_or(true);
            window.after_sleep(slept_at.elapsed(), woken && pending);
            if woken && !pending {
                // A client armed us: its request follows within the arm window.
                self.patcher.wake_workers();
                self.poll_for_request(self.options.arm_window)?;
            }
        }
    }

    /// Answers requests until none has arrived for `window` (a full batch returns early,
    /// so the caller checks for termination).
    fn poll_and_serve(&mut self, window: Duration) -> Result<(), ShmError> {
        let mut idle_since = Instant::now();
        loop {
            match self.serve_pending()? {
                MAX_BATCH => return Ok(()),
                0 if idle_since.elapsed() >= window => return Ok(()),
                0 => wait::poll_pause(),
                _ => idle_since = Instant::now(),
            }
        }
    }

    /// Polls for up to `limit` until a request arrives, and answers it.
    fn poll_for_request(&mut self, limit: Duration) -> Result<(), ShmError> {
        let until = Instant::now() + limit;
        while Instant::now() < until {
            if self.serve_pending()? > 0 {
                return Ok(());
            }
            wait::poll_pause();
        }
        Ok(())
    }

    /// Sleeps until a client notifies request-ready or `timeout` passes; true when a
    /// notification arrived.
    pub fn wait_for_requests(&self, timeout: Duration) -> bool {
        let mut woken = false;
        // An interrupted wait is not an error: the caller checks for termination next.
        if let Err(e) = self.request_ready.timed_wait(|_| woken = true, timeout) {
            tracing::debug!("request-ready wait ended early: {e:?}");
        }
        woken
    }

    /// Answers the requests waiting in the server's queue (at most 64 per call, so the
    /// caller gets to check for termination); returns how many were answered.
    pub fn serve_pending(&mut self) -> Result<usize, ShmError> {
        let mut answered = 0;
        while answered < MAX_BATCH {
            let request = match self.server.receive() {
                Ok(Some(r)) => r,
                Ok(None) => break,
                Err(e) => return Err(ipc_error("receive a request", &self.options.service, e)),
            };
            let start = Instant::now();
            let header = *request.user_header();
            if !request.is_connected() {
                // The client gave up (its deadline passed) or died: patching it would only
                // delay the requests behind it.
                self.stats.abandoned += 1;
                tracing::debug!(seq = header.seq, "skipped a request its client abandoned");
                continue;
            }
            let payload: &[f32] = request.payload();
            let outcome = self.answer(&request, &header, payload, start);
            match outcome {
                Ok(()) => self.stats.served += 1,
                Err(Answer::Rejected { status, reason }) => {
                    self.stats.rejected += 1;
                    tracing::warn!(seq = header.seq, status, "rejected request: {reason}");
                    let response = PatchResponse {
                        version: WIRE_VERSION,
                        status,
                        seq: header.seq,
                        compute_ns: elapsed_ns(start),
                        ..PatchResponse::default()
                    };
                    match request.loan_slice(0) {
                        Ok(mut r) => {
                            *r.user_header_mut() = response;
                            if let Err(e) = r.send() {
                                self.undeliverable(header.seq, &e);
                            }
                        }
                        Err(e) => self.undeliverable(header.seq, &e),
                    }
                }
                Err(Answer::Undeliverable(e)) => self.undeliverable(header.seq, &e),
            }
            answered += 1;
            if let Err(e) = self.response_ready.notify() {
                tracing::warn!("could not notify response-ready: {e:?}");
            }
        }
        Ok(answered)
    }

    fn undeliverable(&mut self, seq: u64, e: &dyn std::fmt::Debug) {
        self.stats.undeliverable += 1;
        tracing::warn!(seq, "response could not be delivered (client gone?): {e:?}");
    }

    /// Validates, patches straight into a loaned response and sends it.
    fn answer(
        &mut self,
        request: &iceoryx2::active_request::ActiveRequest<
            ipc::Service,
            [f32],
            PatchRequest,
            [f32],
            PatchResponse,
        >,
        header: &PatchRequest,
        payload: &[f32],
        start: Instant,
    ) -> Result<(), Answer> {
        let valid = validate_request(
            header,
            payload.len(),
            self.hidden_dim,
            self.options.max_rows,
        )
        .map_err(|e| Answer::Rejected {
            status: e.status(),
            reason: e.to_string(),
        })?;
        let rows = valid.rows;
        let v_len = rows * self.action_dim;
        let z_len = if valid.return_hidden {
            rows * self.hidden_dim
        } else {
            0
        };
        let mut response = request
            .loan_slice(v_len + z_len)
            .map_err(|e| Answer::Undeliverable(format!("{e:?}")))?;
        let (v, z) = response.payload_mut().split_at_mut(v_len);
        let info = self
            .patcher
            .patch(
                payload,
                rows,
                self.hidden_dim,
                (self.action_dim > 0).then_some(v),
                valid.return_hidden.then_some(z),
            )
            .map_err(|e| Answer::Rejected {
                status: patch_status(&e),
                reason: e.to_string(),
            })?;
        *response.user_header_mut() = PatchResponse {
            version: WIRE_VERSION,
            status: 0,
            seq: header.seq,
            route: info.route,
            num_routes: info.num_routes,
            probs: info.probs,
            rows: rows as u32,
            action_dim: self.action_dim as u32,
            flags: if valid.return_hidden {
                FLAG_RETURN_HIDDEN
            } else {
                0
            },
            compute_ns: elapsed_ns(start),
        };
        response
            .send()
            .map_err(|e| Answer::Undeliverable(format!("{e:?}")))
    }
}

/// The process ids of the other live sidecars on `service`.
fn running_sidecars(
    service: &iceoryx2::service::port_factory::request_response::PortFactory<
        ipc::Service,
        [f32],
        PatchRequest,
        [f32],
        PatchResponse,
    >,
    own: &iceoryx2::identifiers::UniqueNodeId,
) -> Vec<i32> {
    use iceoryx2::node::NodeView;
    use iceoryx2::service::port_factory::PortFactory as _;
    let mut pids = Vec::new();
    let _ = service.nodes(|state| {
        if let NodeState::Alive(view) = state {
            let sidecar = view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == SIDECAR_NODE);
            if sidecar && view.id() != own {
                if let Ok(pid) = view.id().pid::<ipc::Service>() {
                    pids.push(pid.value());
                }
            }
        }
        CallbackProgression::Continue
    });
    pids
}

/// How one request ended, when it did not end with a delivered answer.
enum Answer {
    Rejected { status: i32, reason: String },
    Undeliverable(String),
}

fn patch_status(e: &PatchError) -> i32 {
    crate::status::patch_status(e) as i32
}

fn elapsed_ns(start: Instant) -> u32 {
    u32::try_from(start.elapsed().as_nanos()).unwrap_or(u32::MAX)
}
