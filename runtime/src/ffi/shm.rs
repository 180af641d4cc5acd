//! Shared memory (contract 3): `fp_shm_client_*` (a sidecar's patch service) and
//! `fp_shm_chunk_subscriber_*` (an action-chunk service).

use super::reb::patch_info;
use super::{
    c_str, checked, fail, fail_static, fp_patch_info, fp_status, free_handle, give, need, need_mut,
    Exclusive,
};
use crate::shm::{ActionChunk, ChunkSubscriber, ShmClient, ShmError};
use std::ffi::c_char;
use std::time::Duration;

/// Header of one published action chunk: contract 3's `failpatch::ActionChunk`, field
/// for field (the actions themselves are `rows * action_dim` floats, row-major).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct fp_action_chunk {
    /// Wire version (1).
    pub version: u32,
    /// Reserved, 0.
    pub flags: u32,
    /// Publisher's sequence number (one per chunk, from 0).
    pub seq: u64,
    /// Episode id.
    pub episode: u64,
    /// Chunk index within the episode.
    pub chunk: u32,
    /// Rows (H).
    pub rows: u32,
    /// Robot action dims per row.
    pub action_dim: u32,
    /// Rows the controller executes before replanning.
    pub n_exec: u32,
    /// Route per denoising step (first N valid; 255 past N).
    pub routes: [u8; 16],
    /// CLOCK_MONOTONIC ns when the observation was taken.
    pub t_obs_ns: u64,
    /// CLOCK_MONOTONIC ns when the chunk was ready.
    pub t_ready_ns: u64,
}

impl From<ActionChunk> for fp_action_chunk {
    fn from(h: ActionChunk) -> Self {
        fp_action_chunk {
            version: h.version,
            flags: h.flags,
            seq: h.seq,
            episode: h.episode,
            chunk: h.chunk,
            rows: h.rows,
            action_dim: h.action_dim,
            n_exec: h.n_exec,
            routes: h.routes,
            t_obs_ns: h.t_obs_ns,
            t_ready_ns: h.t_ready_ns,
        }
    }
}

// fp_action_chunk is the wire header's exact layout (a C reader may memcpy one into it).
const _: () = {
    use std::mem::{align_of, offset_of, size_of};
    assert!(size_of::<fp_action_chunk>() == size_of::<ActionChunk>());
    assert!(align_of::<fp_action_chunk>() == align_of::<ActionChunk>());
    assert!(offset_of!(fp_action_chunk, seq) == offset_of!(ActionChunk, seq));
    assert!(offset_of!(fp_action_chunk, episode) == offset_of!(ActionChunk, episode));
    assert!(offset_of!(fp_action_chunk, chunk) == offset_of!(ActionChunk, chunk));
    assert!(offset_of!(fp_action_chunk, n_exec) == offset_of!(ActionChunk, n_exec));
    assert!(offset_of!(fp_action_chunk, routes) == offset_of!(ActionChunk, routes));
    assert!(offset_of!(fp_action_chunk, t_obs_ns) == offset_of!(ActionChunk, t_obs_ns));
    assert!(offset_of!(fp_action_chunk, t_ready_ns) == offset_of!(ActionChunk, t_ready_ns));
};

/// A client of a patch sidecar's service (contract 3; one thread at a time: a call made
/// while another thread is inside it returns `FP_STATUS_BUSY`).
pub struct fp_shm_client {
    state: Exclusive<ClientState>,
}

/// What an `fp_shm_client` holds.
struct ClientState {
    client: ShmClient,
    max_rows: usize,
    /// Rows of the request `fp_shm_client_loan` handed out (0: none).
    loaned_rows: usize,
}

/// A subscriber of an action-chunk service (contract 3; one thread at a time).
pub struct fp_shm_chunk_subscriber {
    subscriber: Exclusive<ChunkSubscriber>,
}

/// The status of a shared-memory failure, with its message for `fp_last_error()`. A
/// missed deadline sets a static message: a timeout allocates nothing.
fn shm_fail(e: &ShmError) -> fp_status {
    match e {
        ShmError::Timeout(_) => fail_static(
            fp_status::FP_STATUS_TIMEOUT,
            c"no response from the sidecar within the deadline: keep the unpatched result",
        ),
        e => fail(e.status(), e),
    }
}

/// iceoryx2 logs to stderr by default (e.g. a warning that no config file was loaded, in
/// every process): a library must not write to its host's output unasked. Before the first
/// iceoryx2 port of a C host, its log level becomes `IOX2_LOG_LEVEL` when set, else fatal
/// errors only.
pub(super) fn quiet_iceoryx2_by_default() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Fatal)
    });
}

/// Opens the patch service `service` of a running `failpatch sidecar` (contract 3, e.g.
/// "failpatch/patch") for requests of up to `max_rows` rows of `dim` values (`dim` must
/// be the sidecar's REB hidden width). `FP_STATUS_UNAVAILABLE` when no sidecar has
/// created the service (retry later: the sidecar may still be starting). One thread at a
/// time; free with `fp_shm_client_free`.
#[no_mangle]
pub unsafe extern "C" fn fp_shm_client_open(
    service: *const c_char,
    max_rows: usize,
    dim: usize,
    out: *mut *mut fp_shm_client,
) -> fp_status {
    checked(|| {
        let out = unsafe { need_mut(out, "out") }?;
        let service = c_str(service, "service")?;
        quiet_iceoryx2_by_default();
        let client = ShmClient::open(service, max_rows, dim).map_err(|e| shm_fail(&e))?;
        give(
            out,
            fp_shm_client {
                state: Exclusive::new(ClientState {
                    client,
                    max_rows,
                    loaned_rows: 0,
                }),
            },
        );
        Ok(())
    })
}

/// Closes a patch-service client (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_shm_client_free(client: *mut fp_shm_client) {
    unsafe { free_handle(client) }
}

/// Wakes the sidecar ahead of the next `fp_shm_client_patch` (a notification without a
/// request), e.g. when the denoising step's forward pass starts, so that the sidecar's
/// wake-up hides behind the caller's compute and it is polling when the request comes.
/// Allocates nothing.
#[no_mangle]
pub unsafe extern "C" fn fp_shm_client_arm(client: *mut fp_shm_client) -> fp_status {
    checked(|| {
        let mut c = unsafe { need(client, "client") }?.state.enter()?;
        c.client.arm().map_err(|e| shm_fail(&e))
    })
}

/// Sends `rows` x `dim` hidden states (row-major; `dim` as opened) to the sidecar and
/// waits at most `deadline_ns` nanoseconds from the call for its answer. On success
/// writes v (`rows * A` floats, A = the sidecar's REB action width; `action_out` may be
/// NULL only with `action_len` 0, for a REB without action_proj) to `action_out`, Z'
/// (`rows * dim`) to `hidden_out` when it is not NULL (NULL/0 = not requested), and the
/// route to `info_out` (may be NULL). This layer allocates nothing on success or on a
/// timeout; iceoryx2 0.10 makes one small allocation per request (its loan).
///
/// `FP_STATUS_TIMEOUT`: no answer before the deadline (the sidecar is busy, gone or
/// restarting); keep the unpatched result. A request the sidecar rejects returns the
/// sidecar's status (e.g. `FP_STATUS_NON_FINITE` for NaN/Inf hidden states); an
/// `action_len` that is not `rows * A` is `FP_STATUS_INVALID_ARGUMENT` (known only once
/// the answer arrives). On every error nothing is written. A sidecar that restarts is
/// picked up again by the same client.
#[no_mangle]
pub unsafe extern "C" fn fp_shm_client_patch(
    client: *mut fp_shm_client,
    hidden: *const f32,
    rows: usize,
    dim: usize,
    deadline_ns: u64,
    action_out: *mut f32,
    action_len: usize,
    hidden_out: *mut f32,
    hidden_len: usize,
    info_out: *mut fp_patch_info,
) -> fp_status {
    checked(|| {
        let mut c = unsafe { need(client, "client") }?.state.enter()?;
        if hidden.is_null() {
            return Err(fail(fp_status::FP_STATUS_NULL_POINTER, "`hidden` is NULL"));
        }
        if dim != c.client.dim() {
            return Err(fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!(
                    "dim is {dim}, the client was opened for dim {}",
                    c.client.dim()
                ),
            ));
        }
        if rows == 0 || rows > c.max_rows {
            return Err(fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                format!(
                    "rows = {rows} is outside 1..={} (the client's max_rows)",
                    c.max_rows
                ),
            ));
        }
        // At most max_rows * dim, which the client's shared memory already holds.
        let n = rows * dim;
        // SAFETY: the caller guarantees the outputs hold their stated lengths.
        let (action, patched) =
            unsafe { patch_outputs(action_out, action_len, hidden_out, hidden_len, n) }?;
        // SAFETY: the caller guarantees `hidden` holds rows * dim floats.
        let hidden = unsafe { std::slice::from_raw_parts(hidden, n) };
        let deadline = Duration::from_nanos(deadline_ns);
        finish_patch(
            c.client.patch(hidden, rows, deadline, action, patched),
            info_out,
        )
    })
}

/// Loans a request of `rows` rows (`rows * dim` floats, `dim` as opened) in the client's
/// shared memory and writes its address to `z_out`: write Z there directly (e.g. one copy
/// from a GPU), then call `fp_shm_client_send_loaned`. The pointer is valid until that
/// call, the next loan or `fp_shm_client_free`; a new loan releases an unsent one.
/// Allocates nothing beyond iceoryx2's loan.
#[no_mangle]
pub unsafe extern "C" fn fp_shm_client_loan(
    client: *mut fp_shm_client,
    rows: usize,
    z_out: *mut *mut f32,
) -> fp_status {
    checked(|| {
        let mut c = unsafe { need(client, "client") }?.state.enter()?;
        let z_out = unsafe { need_mut(z_out, "z_out") }?;
        c.loaned_rows = 0;
        // ShmClient::loan checks rows (1..=max_rows: INVALID_ARGUMENT).
        let z = c.client.loan(rows).map_err(|e| shm_fail(&e))?;
        *z_out = z.as_mut_ptr().cast();
        c.loaned_rows = rows;
        Ok(())
    })
}

/// Sends the request of the last `fp_shm_client_loan`, whose `rows * dim` floats the
/// caller has all written, and waits at most `deadline_ns` from this call: outputs,
/// statuses and guarantees as `fp_shm_client_patch`. `FP_STATUS_INVALID_ARGUMENT` when
/// nothing is loaned (each loan is sent once).
#[no_mangle]
pub unsafe extern "C" fn fp_shm_client_send_loaned(
    client: *mut fp_shm_client,
    deadline_ns: u64,
    action_out: *mut f32,
    action_len: usize,
    hidden_out: *mut f32,
    hidden_len: usize,
    info_out: *mut fp_patch_info,
) -> fp_status {
    checked(|| {
        let mut c = unsafe { need(client, "client") }?.state.enter()?;
        let rows = c.loaned_rows;
        if rows == 0 {
            return Err(fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                "no loaned request to send: call fp_shm_client_loan first",
            ));
        }
        let n = rows * c.client.dim();
        // SAFETY: the caller guarantees the outputs hold their stated lengths.
        let (action, patched) =
            unsafe { patch_outputs(action_out, action_len, hidden_out, hidden_len, n) }?;
        c.loaned_rows = 0;
        let deadline = Duration::from_nanos(deadline_ns);
        // SAFETY: the caller wrote every float of the loan (this function's contract).
        finish_patch(
            unsafe { c.client.send_loaned(deadline, action, patched) },
            info_out,
        )
    })
}

/// The output buffers of a patch: `action_out` may be NULL only with `action_len` 0;
/// `hidden_out`, when not NULL, must hold `n` (rows * dim) floats.
///
/// # Safety
/// Non-NULL pointers hold their stated lengths.
unsafe fn patch_outputs<'a>(
    action_out: *mut f32,
    action_len: usize,
    hidden_out: *mut f32,
    hidden_len: usize,
    n: usize,
) -> Result<(&'a mut [f32], Option<&'a mut [f32]>), fp_status> {
    if action_out.is_null() && action_len != 0 {
        return Err(fail(
            fp_status::FP_STATUS_NULL_POINTER,
            "`action_out` is NULL (pass NULL only with action_len 0)",
        ));
    }
    if !hidden_out.is_null() && hidden_len != n {
        return Err(fail(
            fp_status::FP_STATUS_SHAPE_MISMATCH,
            format!("hidden_len is {hidden_len}, expected rows * dim = {n}"),
        ));
    }
    let action: &mut [f32] = if action_out.is_null() {
        &mut []
    } else {
        // SAFETY: non-NULL, `action_len` floats (the caller's guarantee).
        unsafe { std::slice::from_raw_parts_mut(action_out, action_len) }
    };
    let patched = if hidden_out.is_null() {
        None
    } else {
        // SAFETY: non-NULL, `hidden_len` floats (the caller's guarantee).
        Some(unsafe { std::slice::from_raw_parts_mut(hidden_out, hidden_len) })
    };
    Ok((action, patched))
}

/// The status of a finished patch, with its route written to `info_out` (may be NULL)
/// on success.
fn finish_patch(
    result: Result<crate::shm::ShmPatch, ShmError>,
    info_out: *mut fp_patch_info,
) -> Result<(), fp_status> {
    let p = result.map_err(|e| shm_fail(&e))?;
    // SAFETY: NULL or a valid fp_patch_info (the caller's guarantee).
    if let Some(out) = unsafe { info_out.as_mut() } {
        *out = patch_info(p.route, p.num_routes, p.probs);
    }
    Ok(())
}

/// Subscribes to the action-chunk service `service` (contract 3, e.g.
/// "failpatch/actions"), creating it when no publisher has yet, so it may start first.
/// Chunks published before the subscriber exists are not delivered. One thread at a
/// time; free with `fp_shm_chunk_subscriber_free`.
#[no_mangle]
pub unsafe extern "C" fn fp_shm_chunk_subscriber_open(
    service: *const c_char,
    out: *mut *mut fp_shm_chunk_subscriber,
) -> fp_status {
    checked(|| {
        let out = unsafe { need_mut(out, "out") }?;
        let service = c_str(service, "service")?;
        quiet_iceoryx2_by_default();
        let subscriber = ChunkSubscriber::open(service).map_err(|e| shm_fail(&e))?;
        give(
            out,
            fp_shm_chunk_subscriber {
                subscriber: Exclusive::new(subscriber),
            },
        );
        Ok(())
    })
}

/// Closes a chunk subscriber (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_shm_chunk_subscriber_free(subscriber: *mut fp_shm_chunk_subscriber) {
    unsafe { free_handle(subscriber) }
}

/// Waits up to `timeout_ns` nanoseconds (0 = just look) for the next chunk. On success
/// writes its header to `header_out` and its `rows * action_dim` actions (row-major) to
/// the front of `actions_out`, which holds `actions_len` floats. `FP_STATUS_TIMEOUT` when
/// no chunk arrived; a chunk larger than `actions_len` gives `FP_STATUS_INVALID_ARGUMENT`
/// and is kept: the next call returns it. On every error nothing is written.
#[no_mangle]
pub unsafe extern "C" fn fp_shm_chunk_subscriber_receive(
    subscriber: *mut fp_shm_chunk_subscriber,
    timeout_ns: u64,
    actions_out: *mut f32,
    actions_len: usize,
    header_out: *mut fp_action_chunk,
) -> fp_status {
    checked(|| {
        let mut s = unsafe { need(subscriber, "subscriber") }?
            .subscriber
            .enter()?;
        let header_out = unsafe { need_mut(header_out, "header_out") }?;
        if actions_out.is_null() {
            return Err(fail(
                fp_status::FP_STATUS_NULL_POINTER,
                "`actions_out` is NULL",
            ));
        }
        // SAFETY: the caller guarantees `actions_out` holds `actions_len` floats.
        let out = unsafe { std::slice::from_raw_parts_mut(actions_out, actions_len) };
        match s.receive(Duration::from_nanos(timeout_ns), out) {
            Ok(Some(h)) => {
                *header_out = h.into();
                Ok(())
            }
            Ok(None) => Err(fail_static(
                fp_status::FP_STATUS_TIMEOUT,
                c"no action chunk arrived within the timeout",
            )),
            Err(e) => Err(shm_fail(&e)),
        }
    })
}
