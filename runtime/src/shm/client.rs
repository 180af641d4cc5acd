//! A patch-service client with a deadline (contract 3), behind `fp_shm_client_*`.
//!
//! One request at a time: Z is written into a loaned request, the client notifies
//! `<service>/request-ready`, then polls its pending response for about as long as the
//! last answer took (the route rarely changes from one step to the next), and after that
//! sleeps on `<service>/response-ready`, never past [`wait::SLEEP_GUARD`] before the
//! deadline, which is kept by polling CLOCK_MONOTONIC ([`super::wait`]): a call returns
//! within a poll of its deadline. On a miss nothing is written and the caller keeps its
//! own unpatched `action_out_proj` result. A sidecar that dies and comes back is picked up
//! again on the next request (iceoryx2 connects ports on every send). [`ShmClient::arm`]
//! wakes the sidecar ahead of a request.

use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::request_response::RequestResponseOpenError;

use super::wire::{PatchRequest, PatchResponse, FLAG_RETURN_HIDDEN, WIRE_VERSION};
use super::{ipc_error, wait, ShmError};
use crate::reb::MAX_ROUTES;

/// What the sidecar reported for one answered request.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShmPatch {
    /// The request's sequence number.
    pub seq: u64,
    /// The route applied: 0 = Null, r >= 1 = expert r.
    pub route: u32,
    /// Valid entries of `probs`.
    pub num_routes: u32,
    /// Router probabilities p_0..p_K.
    pub probs: [f32; MAX_ROUTES],
    /// Width of each row of v.
    pub action_dim: usize,
    /// The sidecar's compute time (validation + patch), ns.
    pub compute_ns: u32,
}

/// The least and the most `patch` polls its pending response before it may sleep on
/// response-ready (contract 3 allows a client to spin): 1.5x the last answer's round trip
/// within these bounds. Waking a sleeping client costs 20-60 us, more than a Null-route
/// answer takes; an expert route takes 0.5-1.7 ms.
const SPIN_FLOOR: Duration = Duration::from_micros(150);
const SPIN_CAP: Duration = Duration::from_millis(3);

type PatchClient = Client<ipc::Service, [f32], PatchRequest, [f32], PatchResponse>;
type LoanedRequest = iceoryx2::request_mut_uninit::RequestMutUninit<
    ipc::Service,
    [MaybeUninit<f32>],
    PatchRequest,
    [f32],
    PatchResponse,
>;
type Request =
    iceoryx2::request_mut::RequestMut<ipc::Service, [f32], PatchRequest, [f32], PatchResponse>;

/// A connection to one patch service; one thread at a time.
pub struct ShmClient {
    // Field order is drop order: ports before the node that owns them.
    client: PatchClient,
    request_ready: Notifier<ipc::Service>,
    response_ready: Listener<ipc::Service>,
    service: String,
    max_rows: usize,
    dim: usize,
    seq: u64,
    /// Round trip of the last answered request.
    last_round_trip: Duration,
    /// The request [`ShmClient::loan`] handed out, with its rows, until it is sent.
    loaned: Option<(LoanedRequest, usize)>,
    _node: Node<ipc::Service>,
}

impl ShmClient {
    /// Opens the patch service `service` for requests of up to `max_rows` rows of `dim`
    /// values. Fails with [`ShmError::Unavailable`] when no sidecar has created it.
    pub fn open(service: &str, max_rows: usize, dim: usize) -> Result<Self, ShmError> {
        if max_rows == 0 || dim == 0 {
            return Err(ShmError::InvalidArgument(format!(
                "max_rows ({max_rows}) and dim ({dim}) must be at least 1"
            )));
        }
        let node = super::create_node("failpatch-client")?;
        let names = super::service_names(service)?;
        let patch = node
            .service_builder(&names.patch)
            .request_response::<[f32], [f32]>()
            .request_user_header::<PatchRequest>()
            .response_user_header::<PatchResponse>()
            .open()
            .map_err(|e| match e {
                RequestResponseOpenError::DoesNotExist => {
                    ShmError::Unavailable(service.to_string())
                }
                e => ipc_error("open the patch service", service, e),
            })?;
        let client = patch
            .client_builder()
            .initial_max_slice_len(max_rows * dim)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(|e| ipc_error("create the patch client", service, e))?;
        let request_ready = node
            .service_builder(&names.request_ready)
            .event()
            .open_or_create()
            .map_err(|e| ipc_error("open the request-ready event", service, e))?
            .notifier_builder()
            .create()
            .map_err(|e| ipc_error("create the request-ready notifier", service, e))?;
        let response_ready = node
            .service_builder(&names.response_ready)
            .event()
            .open_or_create()
            .map_err(|e| ipc_error("open the response-ready event", service, e))?
            .listener_builder()
            .create()
            .map_err(|e| ipc_error("create the response-ready listener", service, e))?;
        Ok(ShmClient {
            client,
            request_ready,
            response_ready,
            service: service.to_string(),
            max_rows,
            dim,
            seq: 0,
            last_round_trip: SPIN_FLOOR,
            loaned: None,
            _node: node,
        })
    }

    /// The width of each request row.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Wakes the sidecar ahead of the next request (notifies request-ready without
    /// sending), e.g. when the denoising step's forward pass starts: its wake-up then
    /// hides behind the caller's own compute, and it polls for the request that follows
    /// (`SidecarOptions::arm_window`). Cheap: one notification, no allocation.
    pub fn arm(&mut self) -> Result<(), ShmError> {
        self.request_ready
            .notify()
            .map(|_| ())
            .map_err(|e| ipc_error("notify request-ready", &self.service, e))
    }

    /// Sends `rows` x `dim` hidden states and waits up to `deadline` for the answer.
    ///
    /// `action_out` receives v (`rows * action_dim`, the sidecar's REB decides A) and
    /// `hidden_out`, when given, Z' (`rows * dim`). Both are written only on success; on
    /// [`ShmError::Timeout`] the caller uses its own unpatched result.
    pub fn patch(
        &mut self,
        hidden: &[f32],
        rows: usize,
        deadline: Duration,
        action_out: &mut [f32],
        hidden_out: Option<&mut [f32]>,
    ) -> Result<ShmPatch, ShmError> {
        let start = Instant::now();
        self.check_rows(rows)?;
        if hidden.len() != rows * self.dim {
            return Err(ShmError::InvalidArgument(format!(
                "hidden holds {} values, expected rows * dim = {}",
                hidden.len(),
                rows * self.dim
            )));
        }
        self.check_hidden_out(rows, &hidden_out)?;
        let request = self
            .client
            .loan_slice_uninit(rows * self.dim)
            .map_err(|e| ipc_error("loan a request", &self.service, e))?
            .write_from_slice(hidden);
        self.send_and_wait(start, request, rows, deadline, action_out, hidden_out)
    }

    /// Loans a request of `rows` rows straight from the client's shared memory, for the
    /// caller to write Z into (no copy on the caller's side: e.g. a GPU tensor copied
    /// once, into the loan); [`ShmClient::send_loaned`] sends it. A new loan releases
    /// the previous unsent one. Allocates nothing beyond iceoryx2's loan.
    pub fn loan(&mut self, rows: usize) -> Result<&mut [MaybeUninit<f32>], ShmError> {
        self.check_rows(rows)?;
        self.loaned = None;
        let request = self
            .client
            .loan_slice_uninit(rows * self.dim)
            .map_err(|e| ipc_error("loan a request", &self.service, e))?;
        let (request, _) = self.loaned.insert((request, rows));
        Ok(request.payload_mut())
    }

    /// Sends the request of the last [`ShmClient::loan`] and waits up to `deadline`
    /// (from this call) for its answer, as [`ShmClient::patch`] does.
    ///
    /// # Safety
    /// Every one of the loan's `rows * dim` values must have been written.
    pub unsafe fn send_loaned(
        &mut self,
        deadline: Duration,
        action_out: &mut [f32],
        hidden_out: Option<&mut [f32]>,
    ) -> Result<ShmPatch, ShmError> {
        let start = Instant::now();
        let Some((request, rows)) = self.loaned.take() else {
            return Err(ShmError::InvalidArgument(
                "no loaned request to send: call loan first".into(),
            ));
        };
        if let Err(e) = self.check_hidden_out(rows, &hidden_out) {
            self.loaned = Some((request, rows));
            return Err(e);
        }
        // SAFETY: the caller wrote every value of the loan.
        let request = unsafe { request.assume_init() };
        self.send_and_wait(start, request, rows, deadline, action_out, hidden_out)
    }

    fn check_rows(&self, rows: usize) -> Result<(), ShmError> {
        if rows == 0 || rows > self.max_rows {
            return Err(ShmError::InvalidArgument(format!(
                "rows = {rows} is outside 1..={}",
                self.max_rows
            )));
        }
        Ok(())
    }

    fn check_hidden_out(
        &self,
        rows: usize,
        hidden_out: &Option<&mut [f32]>,
    ) -> Result<(), ShmError> {
        if let Some(z) = hidden_out {
            if z.len() != rows * self.dim {
                return Err(ShmError::InvalidArgument(format!(
                    "hidden_out holds {} values, expected rows * dim = {}",
                    z.len(),
                    rows * self.dim
                )));
            }
        }
        Ok(())
    }

    /// Writes the header, sends, notifies request-ready and waits (see the module doc).
    fn send_and_wait(
        &mut self,
        start: Instant,
        mut request: Request,
        rows: usize,
        deadline: Duration,
        action_out: &mut [f32],
        hidden_out: Option<&mut [f32]>,
    ) -> Result<ShmPatch, ShmError> {
        self.seq += 1;
        let seq = self.seq;
        *request.user_header_mut() = PatchRequest {
            version: WIRE_VERSION,
            flags: if hidden_out.is_some() {
                FLAG_RETURN_HIDDEN
            } else {
                0
            },
            seq,
            episode: 0,
            chunk: 0,
            step: 0,
            rows: rows as u32,
            dim: self.dim as u32,
        };
        let pending = request
            .send()
            .map_err(|e| ipc_error("send a request", &self.service, e))?;
        if let Err(e) = self.request_ready.notify() {
            return Err(ipc_error("notify request-ready", &self.service, e));
        }
        let deadline_at = start + deadline;
        let spin_until = start + (self.last_round_trip * 3 / 2).clamp(SPIN_FLOOR, SPIN_CAP);
        let (listener, service) = (&self.response_ready, &self.service);
        let answer = wait::wait_until(
            deadline_at,
            spin_until,
            || {
                pending
                    .receive()
                    .map_err(|e| ipc_error("receive a response", service, e))
            },
            |max| {
                // Drop the wake-ups of answers already seen, then look again, so that a
                // response whose wake-up was just dropped is not slept through.
                let _ = listener.try_wait(|_| {});
                if !pending.has_response() {
                    let _ = listener.timed_wait(|_| {}, max);
                }
            },
        )?;
        let Some(response) = answer else {
            return Err(ShmError::Timeout(deadline));
        };
        self.last_round_trip = start.elapsed();
        let h = *response.user_header();
        let payload = response.payload();
        let patch = check_response(
            &h,
            payload,
            seq,
            rows,
            self.dim,
            action_out.len(),
            &hidden_out,
        )?;
        // The last look at the clock: past it nothing is written. What remains after it
        // is the copy of v (and Z'), a few microseconds.
        if Instant::now() > deadline_at {
            return Err(ShmError::Timeout(deadline));
        }
        let (v, z) = payload.split_at(action_out.len());
        action_out.copy_from_slice(v);
        if let Some(out) = hidden_out {
            out.copy_from_slice(z);
        }
        Ok(patch)
    }
}

/// Checks a response against the request and the caller's output buffers.
fn check_response(
    h: &PatchResponse,
    payload: &[f32],
    seq: u64,
    rows: usize,
    dim: usize,
    action_len: usize,
    hidden_out: &Option<&mut [f32]>,
) -> Result<ShmPatch, ShmError> {
    if h.version != WIRE_VERSION {
        return Err(ShmError::BadResponse(format!("wire version {}", h.version)));
    }
    if h.seq != seq {
        return Err(ShmError::BadResponse(format!(
            "seq {} answers request {seq}",
            h.seq
        )));
    }
    if h.status != 0 {
        return Err(ShmError::Rejected(h.status));
    }
    let a = h.action_dim as usize;
    let with_hidden = h.flags & FLAG_RETURN_HIDDEN != 0;
    let expected = rows * a + if with_hidden { rows * dim } else { 0 };
    if h.rows as usize != rows
        || payload.len() != expected
        || with_hidden != hidden_out.is_some()
        || h.num_routes as usize > MAX_ROUTES
    {
        return Err(ShmError::BadResponse(format!(
            "header (rows {}, action_dim {a}, flags {:#x}, {} routes) and payload of {} values \
             do not answer a request of {rows} rows",
            h.rows,
            h.flags,
            h.num_routes,
            payload.len()
        )));
    }
    if action_len != rows * a {
        return Err(ShmError::InvalidArgument(format!(
            "action_out holds {action_len} values, the sidecar answers rows * action_dim = {}",
            rows * a
        )));
    }
    Ok(ShmPatch {
        seq,
        route: h.route,
        num_routes: h.num_routes,
        probs: h.probs,
        action_dim: a,
        compute_ns: h.compute_ns,
    })
}
