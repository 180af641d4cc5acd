//! The C ABI (contract 4, `include/failpatch.h`): every `extern "C"` item of
//! libfailpatch, and nothing else. This module only translates: it checks pointers and
//! sizes, calls the Rust API, maps errors to stable status codes, stores the message for
//! `fp_last_error()`, and catches every panic at the boundary.
//!
//! Conventions (rustls-ffi, ONNX Runtime): opaque handles with `_load`/`_new` and
//! `_free` (`_free(NULL)` is a no-op); every fallible function returns `fp_status` and
//! writes its outputs only on success. Thread safety: `fp_reb` is immutable and may be
//! shared between threads; `fp_patcher`, `fp_policy` and `fp_controller` hold scratch
//! buffers and belong to one thread at a time, and so do the shared-memory handles
//! `fp_shm_client` and `fp_shm_chunk_subscriber` (iceoryx2 ports).
#![allow(non_camel_case_types)]
#![allow(clippy::missing_safety_doc)]

pub use crate::status::fp_status;
use crate::status::{load_status, patch_status, policy_status};

use crate::backend::BackendKind;
use crate::controller::{Controller, ControllerError, ControllerOptions, TickStatus};
use crate::policy::{ElemType, Noise, Observation, Policy, PolicyError, TensorData};
use crate::reb::{
    PatchError, Patcher, PatcherError, PatcherOptions, Precision, Reb, RouteMode, MAX_ROUTES,
};
use crate::shm::{ActionChunk, ChunkSubscriber, ShmClient, ShmError};
use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::Duration;

/// Dimensions of a REB.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct fp_reb_dims {
    /// d: action hidden width.
    pub hidden_dim: usize,
    /// d_e: expert bottleneck width.
    pub expert_dim: usize,
    /// K: number of experts (routes 0..=K, 0 is Null).
    pub num_experts: usize,
    /// A: width of the REB's action_proj; 0 when it has none.
    pub action_dim: usize,
}

/// What one patch did.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_patch_info {
    /// The route applied: 0 = Null, r >= 1 = expert r.
    pub route: u32,
    /// Valid entries in `probs` (K + 1).
    pub num_routes: u32,
    /// Router probabilities p_0..p_K.
    pub probs: [f32; 16],
}

/// Element type of an input tensor.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum fp_dtype {
    /// float.
    FP_DTYPE_F32 = 0,
    /// IEEE half (bits in uint16_t).
    FP_DTYPE_F16 = 1,
    /// int64_t.
    FP_DTYPE_I64 = 2,
    /// int32_t.
    FP_DTYPE_I32 = 3,
    /// bool / uint8_t (0 or 1).
    FP_DTYPE_BOOL = 4,
}

/// A borrowed input tensor (the caller owns the buffers).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_tensor {
    /// Input name, NUL-terminated (as in the policy's manifest).
    pub name: *const c_char,
    /// Element type.
    pub dtype: fp_dtype,
    /// Dimensions (`rank` values).
    pub shape: *const i64,
    /// Number of dimensions.
    pub rank: usize,
    /// Row-major data.
    pub data: *const std::ffi::c_void,
    /// Size of `data` in bytes.
    pub byte_len: usize,
}

/// Engine for the policy graphs.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum fp_backend {
    /// tract (pure Rust, the default).
    FP_BACKEND_TRACT = 0,
    /// ONNX Runtime (library from ORT_DYLIB_PATH or a venv's onnxruntime wheel).
    FP_BACKEND_ORT = 1,
    /// A policy-backend plugin (contract 5): set `plugin` to "PATH[?config]".
    FP_BACKEND_PLUGIN = 2,
}

/// Options of `fp_policy_load`; start from `fp_policy_options_default()`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_policy_options {
    /// The engine.
    pub backend: fp_backend,
    /// For `FP_BACKEND_PLUGIN`: the shared library, "PATH[?config]" (NUL-terminated).
    pub plugin: *const c_char,
}

/// Dimensions of a policy.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct fp_policy_dims {
    /// H: steps per chunk.
    pub horizon: usize,
    /// A: model action width.
    pub action_dim: usize,
    /// d: action hidden width.
    pub hidden_dim: usize,
    /// N: denoising steps.
    pub num_steps: usize,
    /// Steps executed before replanning.
    pub n_exec: usize,
    /// Values per robot action (len(robot_action_dims)).
    pub robot_dims: usize,
    /// Number of observation inputs.
    pub num_inputs: usize,
}

/// Options of `fp_controller_new`; start from `fp_controller_options_default()`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_controller_options {
    /// Steps executed per chunk (0 = the manifest's n_exec, 25 for pi0.5).
    pub n_exec: usize,
    /// Ticks before the boundary at which the next inference starts.
    pub lead: usize,
    /// Average overlapping actions at chunk boundaries (0 = off, the default).
    pub blend: bool,
    /// Seed of the noise (chunk k uses seed + k).
    pub seed: u64,
    /// The engine.
    pub backend: fp_backend,
    /// For `FP_BACKEND_PLUGIN`: the shared library, "PATH[?config]" (NUL-terminated).
    pub plugin: *const c_char,
    /// Action-chunk service (contract 3, e.g. "failpatch/actions") on which the inference
    /// thread publishes every chunk it produces (NUL-terminated); NULL = don't publish.
    pub chunk_service: *const c_char,
}

/// Where a tick's action came from.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum fp_tick_status {
    /// A fresh action of the current chunk.
    FP_TICK_OK = 0,
    /// No chunk yet: push an observation and keep ticking; the output is untouched.
    FP_TICK_NOT_READY = 1,
    /// The chunk ran out before the next arrived: the last action is repeated.
    FP_TICK_HELD = 2,
}

/// Controller counters.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct fp_controller_stats {
    /// Ticks served.
    pub ticks: u64,
    /// Chunks switched to.
    pub chunks: u64,
    /// Chunks not ready at their boundary.
    pub misses: u64,
    /// Ticks that held the last action.
    pub holds: u64,
    /// Failed inferences.
    pub errors: u64,
    /// Longest inference in nanoseconds.
    pub worst_inference_ns: u64,
    /// Denoising steps per route (0 = Null).
    pub routes: [u64; 16],
    /// Routes of the last chunk's denoising steps.
    pub last_routes: [u8; 16],
    /// Valid entries in `last_routes`.
    pub last_routes_len: usize,
}

/// A loaded REB (immutable; thread-safe).
pub struct fp_reb {
    reb: Arc<Reb>,
}

/// A patcher with scratch for `max_rows` rows (one thread at a time).
pub struct fp_patcher {
    patcher: Patcher,
}

/// A loaded frozen policy with its backend (one thread at a time).
pub struct fp_policy {
    policy: Policy,
}

/// A replanning controller (one thread ticks it).
pub struct fp_controller {
    controller: Controller,
}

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

/// A client of a patch sidecar's service (contract 3; one thread at a time).
pub struct fp_shm_client {
    client: ShmClient,
    max_rows: usize,
    /// Rows of the request `fp_shm_client_loan` handed out (0: none).
    loaned_rows: usize,
}

/// A subscriber of an action-chunk service (contract 3; one thread at a time).
pub struct fp_shm_chunk_subscriber {
    subscriber: ChunkSubscriber,
}

/// The last failure's message: a static text (set without allocating, for failures that
/// are part of normal real-time operation, such as a missed deadline) or a formatted one.
enum LastError {
    Static(&'static CStr),
    Owned(CString),
}

thread_local! {
    static LAST_ERROR: RefCell<LastError> = const { RefCell::new(LastError::Static(c"")) };
}

fn set_error(message: impl std::fmt::Display) {
    let text = message.to_string().replace('\0', " ");
    let c = CString::new(text).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = LastError::Owned(c));
}

fn fail(status: fp_status, message: impl std::fmt::Display) -> fp_status {
    set_error(message);
    status
}

/// Like [`fail`] with a static message: allocates nothing.
fn fail_static(status: fp_status, message: &'static CStr) -> fp_status {
    LAST_ERROR.with(|e| *e.borrow_mut() = LastError::Static(message));
    status
}

/// Runs an FFI body, turning a panic into `FP_STATUS_PANIC`.
macro_rules! ffi {
    ($body:block) => {
        match catch_unwind(AssertUnwindSafe(|| -> fp_status { $body })) {
            Ok(status) => status,
            Err(_) => fail(
                fp_status::FP_STATUS_PANIC,
                "a panic was caught inside failpatch (a bug: please report it)",
            ),
        }
    };
}

/// Dereferences a required pointer or returns `FP_STATUS_NULL_POINTER`.
macro_rules! need {
    ($ptr:expr, $name:literal) => {
        match unsafe { $ptr.as_ref() } {
            Some(v) => v,
            None => {
                return fail(
                    fp_status::FP_STATUS_NULL_POINTER,
                    concat!("`", $name, "` is NULL"),
                )
            }
        }
    };
}

macro_rules! need_mut {
    ($ptr:expr, $name:literal) => {
        match unsafe { $ptr.as_mut() } {
            Some(v) => v,
            None => {
                return fail(
                    fp_status::FP_STATUS_NULL_POINTER,
                    concat!("`", $name, "` is NULL"),
                )
            }
        }
    };
}

fn c_str<'a>(ptr: *const c_char, name: &str) -> Result<&'a str, fp_status> {
    if ptr.is_null() {
        return Err(fail(
            fp_status::FP_STATUS_NULL_POINTER,
            format!("`{name}` is NULL"),
        ));
    }
    // SAFETY: the caller passes a NUL-terminated string (checked non-NULL above).
    unsafe { CStr::from_ptr(ptr) }.to_str().map_err(|_| {
        fail(
            fp_status::FP_STATUS_INVALID_ARGUMENT,
            format!("`{name}` is not UTF-8"),
        )
    })
}

/// The library version, e.g. "0.1.0" (static storage).
#[no_mangle]
pub extern "C" fn fp_version() -> *const c_char {
    static VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), "\0");
    VERSION.as_ptr().cast()
}

/// The message of the last failed call on this thread (NUL-terminated, valid until the
/// next failing call on this thread; "" when none failed).
#[no_mangle]
pub extern "C" fn fp_last_error() -> *const c_char {
    LAST_ERROR.with(|e| match &*e.borrow() {
        LastError::Static(s) => s.as_ptr(),
        LastError::Owned(s) => s.as_ptr(),
    })
}

/// Loads a REB (safetensors, contract 1). Thread-safe result; free with `fp_reb_free`.
#[no_mangle]
pub unsafe extern "C" fn fp_reb_load(path: *const c_char, out: *mut *mut fp_reb) -> fp_status {
    ffi!({
        let out = need_mut!(out, "out");
        let path = match c_str(path, "path") {
            Ok(p) => p,
            Err(s) => return s,
        };
        match Reb::load(path) {
            Ok(reb) => {
                *out = Box::into_raw(Box::new(fp_reb { reb: Arc::new(reb) }));
                fp_status::FP_STATUS_OK
            }
            Err(e) => fail(load_status(&e), e),
        }
    })
}

/// Frees a REB (NULL is a no-op). Patchers created from it keep their own reference.
#[no_mangle]
pub unsafe extern "C" fn fp_reb_free(reb: *mut fp_reb) {
    if !reb.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(reb) })));
    }
}

/// The REB's dimensions.
#[no_mangle]
pub unsafe extern "C" fn fp_reb_dims(reb: *const fp_reb, out: *mut fp_reb_dims) -> fp_status {
    ffi!({
        let reb = need!(reb, "reb");
        let out = need_mut!(out, "out");
        let d = reb.reb.dims();
        *out = fp_reb_dims {
            hidden_dim: d.hidden_dim,
            expert_dim: d.expert_dim,
            num_experts: d.num_experts,
            action_dim: d.action_dim,
        };
        fp_status::FP_STATUS_OK
    })
}

/// A patcher with scratch for up to `max_rows` rows. One thread at a time.
#[no_mangle]
pub unsafe extern "C" fn fp_patcher_new(
    reb: *const fp_reb,
    max_rows: usize,
    out: *mut *mut fp_patcher,
) -> fp_status {
    ffi!({
        let reb = need!(reb, "reb");
        let out = need_mut!(out, "out");
        match Patcher::new(reb.reb.clone(), max_rows) {
            Ok(patcher) => {
                *out = Box::into_raw(Box::new(fp_patcher { patcher }));
                fp_status::FP_STATUS_OK
            }
            Err(e @ PatcherError::ZeroRows) => fail(fp_status::FP_STATUS_INVALID_ARGUMENT, e),
            Err(e) => fail(fp_status::FP_STATUS_INVALID_ARGUMENT, e),
        }
    })
}

/// `fp_patcher_options::precision`: f32 expert GEMMs (the default).
pub const FP_PRECISION_F32: u32 = 0;
/// `fp_patcher_options::precision`: bf16 expert GEMMs (bf16 weights and activations,
/// f32 accumulation; AMX-BF16 or AVX512-BF16 where the CPU has it).
pub const FP_PRECISION_BF16: u32 = 1;
/// `fp_patcher_options::route_mode`: the router's Top-1 choice (FailPatch inference).
pub const FP_ROUTE_TOP1: u32 = 0;
/// `fp_patcher_options::route_mode`: always the Null route (the base policy).
pub const FP_ROUTE_NULL: u32 = 1;
/// `fp_patcher_options::route_mode`: always expert `expert` (benchmarks, ablations).
pub const FP_ROUTE_EXPERT: u32 = 2;

/// Options of `fp_patcher_new_with_options`. Start from `fp_patcher_options_default()`,
/// which fills `struct_size` with the size this header declares: a later library reads
/// only the fields that size covers, so a program built against this header keeps
/// working when fields are added at the end.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_patcher_options {
    /// `sizeof(fp_patcher_options)` as the caller was compiled (set by the default).
    pub struct_size: usize,
    /// Most rows one call may patch (the chunk length H); scratch is sized for it.
    pub max_rows: usize,
    /// `FP_PRECISION_F32` or `FP_PRECISION_BF16`.
    pub precision: u32,
    /// `FP_ROUTE_TOP1`, `FP_ROUTE_NULL` or `FP_ROUTE_EXPERT`.
    pub route_mode: u32,
    /// The expert (1..=K) of `FP_ROUTE_EXPERT`; ignored otherwise.
    pub expert: u32,
    /// Clamp each row's `||dZ||` to this (finite, > 0); 0 = no clamp.
    pub max_patch_norm: f32,
}

/// Default patcher options: 50 rows, f32, Top-1 routing, no norm clamp.
#[no_mangle]
pub extern "C" fn fp_patcher_options_default() -> fp_patcher_options {
    fp_patcher_options {
        struct_size: std::mem::size_of::<fp_patcher_options>(),
        max_rows: 50,
        precision: FP_PRECISION_F32,
        route_mode: FP_ROUTE_TOP1,
        expert: 0,
        max_patch_norm: 0.0,
    }
}

/// The Rust options of C options, checked.
fn patcher_options(o: &fp_patcher_options) -> Result<PatcherOptions, fp_status> {
    let invalid = |m: String| Err(fail(fp_status::FP_STATUS_INVALID_ARGUMENT, m));
    if o.struct_size < std::mem::size_of::<fp_patcher_options>() {
        return invalid(format!(
            "options.struct_size is {}, this library's fp_patcher_options has {} bytes: start from fp_patcher_options_default()",
            o.struct_size,
            std::mem::size_of::<fp_patcher_options>()
        ));
    }
    let precision = match o.precision {
        FP_PRECISION_F32 => Precision::F32,
        FP_PRECISION_BF16 => Precision::Bf16,
        p => {
            return invalid(format!(
                "options.precision {p} is neither FP_PRECISION_F32 nor FP_PRECISION_BF16"
            ))
        }
    };
    let route_mode = match o.route_mode {
        FP_ROUTE_TOP1 => RouteMode::Top1,
        FP_ROUTE_NULL => RouteMode::Null,
        FP_ROUTE_EXPERT => RouteMode::Expert(o.expert),
        m => return invalid(format!("options.route_mode {m} is not an FP_ROUTE_* value")),
    };
    let max_patch_norm = (o.max_patch_norm != 0.0).then_some(o.max_patch_norm);
    Ok(PatcherOptions {
        max_rows: o.max_rows,
        max_patch_norm,
        route_mode,
        precision,
    })
}

/// Creates a patcher for `reb` with `options` (NULL = the defaults). One thread at a
/// time; free with `fp_patcher_free`. `FP_STATUS_INVALID_ARGUMENT` for 0 rows, an
/// unknown precision or route mode, an expert outside 1..=K, a negative or non-finite
/// `max_patch_norm`, or a `struct_size` smaller than this library's.
#[no_mangle]
pub unsafe extern "C" fn fp_patcher_new_with_options(
    reb: *const fp_reb,
    options: *const fp_patcher_options,
    out: *mut *mut fp_patcher,
) -> fp_status {
    ffi!({
        let reb = need!(reb, "reb");
        let out = need_mut!(out, "out");
        // SAFETY: NULL or a valid fp_patcher_options (the caller's guarantee).
        let o = unsafe { options.as_ref() }
            .copied()
            .unwrap_or_else(|| fp_patcher_options_default());
        let options = match patcher_options(&o) {
            Ok(options) => options,
            Err(status) => return status,
        };
        match Patcher::with_options(reb.reb.clone(), options) {
            Ok(patcher) => {
                *out = Box::into_raw(Box::new(fp_patcher { patcher }));
                fp_status::FP_STATUS_OK
            }
            Err(e) => fail(fp_status::FP_STATUS_INVALID_ARGUMENT, e),
        }
    })
}

/// Frees a patcher (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_patcher_free(patcher: *mut fp_patcher) {
    if !patcher.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(patcher) })));
    }
}

/// Patches `rows` x `dim` hidden states (row-major). Writes `v` (`rows * A` floats) to
/// `action_out` and `Z'` (`rows * dim`) to `hidden_out` when they are not NULL (pass
/// NULL/0 to skip), and the route to `info_out` (may be NULL). Allocation-free; on any
/// error nothing is written.
#[no_mangle]
pub unsafe extern "C" fn fp_patcher_patch(
    patcher: *mut fp_patcher,
    hidden: *const f32,
    rows: usize,
    dim: usize,
    action_out: *mut f32,
    action_len: usize,
    hidden_out: *mut f32,
    hidden_len: usize,
    info_out: *mut fp_patch_info,
) -> fp_status {
    ffi!({
        let p = need_mut!(patcher, "patcher");
        if hidden.is_null() {
            return fail(fp_status::FP_STATUS_NULL_POINTER, "`hidden` is NULL");
        }
        let Some(n) = rows.checked_mul(dim) else {
            return fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                "rows * dim overflows",
            );
        };
        if rows > p.patcher.options().max_rows || dim != p.patcher.reb().dims().hidden_dim {
            let e = if dim != p.patcher.reb().dims().hidden_dim {
                PatchError::WidthMismatch {
                    expected: p.patcher.reb().dims().hidden_dim,
                    found: dim,
                }
            } else {
                PatchError::RowsOutOfRange {
                    rows,
                    max_rows: p.patcher.options().max_rows,
                }
            };
            return fail(patch_status(&e), e);
        }
        // SAFETY: the caller guarantees `hidden` holds rows * dim floats and the outputs
        // hold their stated lengths.
        let hidden = unsafe { std::slice::from_raw_parts(hidden, n) };
        let action = if action_out.is_null() {
            None
        } else {
            Some(unsafe { std::slice::from_raw_parts_mut(action_out, action_len) })
        };
        let patched = if hidden_out.is_null() {
            None
        } else {
            Some(unsafe { std::slice::from_raw_parts_mut(hidden_out, hidden_len) })
        };
        match p.patcher.patch(hidden, rows, dim, action, patched) {
            Ok(info) => {
                if let Some(out) = unsafe { info_out.as_mut() } {
                    *out = fp_patch_info {
                        route: info.route,
                        num_routes: info.num_routes,
                        probs: info.probs,
                    };
                }
                fp_status::FP_STATUS_OK
            }
            Err(e) => fail(patch_status(&e), e),
        }
    })
}

/// Default policy options (tract backend).
#[no_mangle]
pub extern "C" fn fp_policy_options_default() -> fp_policy_options {
    fp_policy_options {
        backend: fp_backend::FP_BACKEND_TRACT,
        plugin: std::ptr::null(),
    }
}

/// Loads a policy on the backend the options name.
fn load_policy(dir: &str, backend: fp_backend, plugin: *const c_char) -> Result<Policy, fp_status> {
    let dir = std::path::Path::new(dir);
    let kind = match backend {
        fp_backend::FP_BACKEND_TRACT => BackendKind::Tract,
        fp_backend::FP_BACKEND_ORT => BackendKind::Ort,
        fp_backend::FP_BACKEND_PLUGIN => {
            let location = c_str(plugin, "options.plugin")?;
            let (path, config) = crate::backend::plugin::split_location(location);
            let export =
                crate::policy::PolicyExport::load(dir).map_err(|e| fail(policy_status(&e), e))?;
            let backend = crate::backend::plugin::load(&export.spec, &path, &config)
                .map_err(|e| fail(fp_status::FP_STATUS_BACKEND, e))?;
            return Ok(Policy::with_backend(export, Box::new(backend)));
        }
    };
    Policy::load(dir, kind).map_err(|e| fail(policy_status(&e), e))
}

/// Loads a policy directory (contract 2). `options` may be NULL for the defaults.
#[no_mangle]
pub unsafe extern "C" fn fp_policy_load(
    dir: *const c_char,
    options: *const fp_policy_options,
    out: *mut *mut fp_policy,
) -> fp_status {
    ffi!({
        let out = need_mut!(out, "out");
        let dir = match c_str(dir, "dir") {
            Ok(d) => d,
            Err(s) => return s,
        };
        let options = unsafe { options.as_ref() }
            .copied()
            .unwrap_or_else(|| fp_policy_options_default());
        match load_policy(dir, options.backend, options.plugin) {
            Ok(policy) => {
                *out = Box::into_raw(Box::new(fp_policy { policy }));
                fp_status::FP_STATUS_OK
            }
            Err(status) => status,
        }
    })
}

/// Frees a policy (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_policy_free(policy: *mut fp_policy) {
    if !policy.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(policy) })));
    }
}

/// The policy's dimensions.
#[no_mangle]
pub unsafe extern "C" fn fp_policy_dims(
    policy: *const fp_policy,
    out: *mut fp_policy_dims,
) -> fp_status {
    ffi!({
        let p = need!(policy, "policy");
        let out = need_mut!(out, "out");
        let m = p.policy.manifest();
        *out = fp_policy_dims {
            horizon: m.horizon,
            action_dim: m.action_dim,
            hidden_dim: m.hidden_dim,
            num_steps: m.num_steps,
            n_exec: m.n_exec,
            robot_dims: m.robot_action_dims.len(),
            num_inputs: m.observation.len(),
        };
        fp_status::FP_STATUS_OK
    })
}

/// Copies C tensors into an observation shaped like `template` (same names, shapes and
/// dtypes, in any order); every manifest input must be given exactly once.
unsafe fn read_inputs(
    inputs: *const fp_tensor,
    count: usize,
    target: &mut Observation,
) -> Result<(), fp_status> {
    if inputs.is_null() && count > 0 {
        return Err(fail(fp_status::FP_STATUS_NULL_POINTER, "`inputs` is NULL"));
    }
    let given = if count == 0 {
        &[][..]
    } else {
        unsafe { std::slice::from_raw_parts(inputs, count) }
    };
    for t in &mut target.tensors {
        let mut found = None;
        for g in given {
            if c_str(g.name, "inputs[].name")? == t.name {
                found = Some(g);
            }
        }
        let g = found.ok_or_else(|| {
            fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                format!("input `{}` is missing", t.name),
            )
        })?;
        let mismatch = |what: String| {
            fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!("input `{}`: {what}", t.name),
            )
        };
        if g.rank != t.shape.len() || (g.rank > 0 && g.shape.is_null()) {
            return Err(mismatch(format!(
                "rank {} given, the manifest says {:?}",
                g.rank, t.shape
            )));
        }
        let shape = if g.rank == 0 {
            &[][..]
        } else {
            unsafe { std::slice::from_raw_parts(g.shape, g.rank) }
        };
        if shape
            .iter()
            .zip(&t.shape)
            .any(|(&a, &b)| a < 0 || a as usize != b)
        {
            return Err(mismatch(format!(
                "shape {shape:?} given, the manifest says {:?}",
                t.shape
            )));
        }
        let expected = match (&t.data, g.dtype) {
            (TensorData::F32(_), fp_dtype::FP_DTYPE_F32) => ElemType::F32,
            (TensorData::F16(_), fp_dtype::FP_DTYPE_F16) => ElemType::F16,
            (TensorData::I64(_), fp_dtype::FP_DTYPE_I64) => ElemType::I64,
            (TensorData::I32(_), fp_dtype::FP_DTYPE_I32) => ElemType::I32,
            (TensorData::Bool(_), fp_dtype::FP_DTYPE_BOOL) => ElemType::Bool,
            _ => {
                return Err(mismatch(format!(
                    "dtype {:?} given, the manifest says {}",
                    g.dtype,
                    t.data.dtype().name()
                )))
            }
        };
        let n = t.data.len();
        let size = match expected {
            ElemType::F32 | ElemType::I32 => 4,
            ElemType::F16 => 2,
            ElemType::I64 => 8,
            ElemType::Bool => 1,
        };
        if g.byte_len != n * size || (n > 0 && g.data.is_null()) {
            return Err(mismatch(format!(
                "{} bytes given, expected {}",
                g.byte_len,
                n * size
            )));
        }
        if n == 0 {
            continue;
        }
        // SAFETY: `data` holds `byte_len` bytes (checked against the manifest's size).
        unsafe {
            match &mut t.data {
                TensorData::F32(v) => {
                    v.copy_from_slice(std::slice::from_raw_parts(g.data.cast(), n))
                }
                TensorData::F16(v) => {
                    v.copy_from_slice(std::slice::from_raw_parts(g.data.cast(), n))
                }
                TensorData::I64(v) => {
                    v.copy_from_slice(std::slice::from_raw_parts(g.data.cast(), n))
                }
                TensorData::I32(v) => {
                    v.copy_from_slice(std::slice::from_raw_parts(g.data.cast(), n))
                }
                TensorData::Bool(v) => {
                    let bytes: &[u8] = std::slice::from_raw_parts(g.data.cast(), n);
                    v.iter_mut().zip(bytes).for_each(|(b, &x)| *b = x != 0);
                }
            }
        }
    }
    Ok(())
}

/// Produces one chunk. `noise` (`H * A` floats) may be NULL to draw N(0, I) from `seed`.
/// `patcher` may be NULL to run the base policy. Writes `H * robot_dims` actions to
/// `actions_out` and, when `routes_out` is not NULL, `N` routes.
#[no_mangle]
pub unsafe extern "C" fn fp_policy_infer(
    policy: *mut fp_policy,
    inputs: *const fp_tensor,
    num_inputs: usize,
    noise: *const f32,
    noise_len: usize,
    seed: u64,
    patcher: *mut fp_patcher,
    actions_out: *mut f32,
    actions_len: usize,
    routes_out: *mut u32,
    routes_len: usize,
) -> fp_status {
    ffi!({
        let p = need_mut!(policy, "policy");
        if actions_out.is_null() {
            return fail(fp_status::FP_STATUS_NULL_POINTER, "`actions_out` is NULL");
        }
        let m = p.policy.manifest();
        let (want_actions, steps) = (m.horizon * m.robot_action_dims.len(), m.num_steps);
        if actions_len != want_actions {
            return fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!("actions_len is {actions_len}, expected H * robot_dims = {want_actions}"),
            );
        }
        if !routes_out.is_null() && routes_len != steps {
            return fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!("routes_len is {routes_len}, expected N = {steps}"),
            );
        }
        let mut observation = Observation::zeros(&p.policy.manifest().observation);
        if let Err(s) = unsafe { read_inputs(inputs, num_inputs, &mut observation) } {
            return s;
        }
        let noise = if noise.is_null() {
            Noise::Seed(seed)
        } else {
            Noise::Given(unsafe { std::slice::from_raw_parts(noise, noise_len) })
        };
        let patcher = unsafe { patcher.as_mut() }.map(|p| &mut p.patcher);
        match p.policy.infer(&observation, noise, patcher) {
            Ok(chunk) => {
                unsafe { std::slice::from_raw_parts_mut(actions_out, actions_len) }
                    .copy_from_slice(&chunk.actions);
                if !routes_out.is_null() {
                    let routes = unsafe { std::slice::from_raw_parts_mut(routes_out, routes_len) };
                    routes.copy_from_slice(&chunk.routes);
                }
                fp_status::FP_STATUS_OK
            }
            Err(e) => fail(policy_status(&e), e),
        }
    })
}

/// Default controller options: the manifest's n_exec, lead 5 ticks, no blending, seed 0,
/// tract, no chunk publishing.
#[no_mangle]
pub extern "C" fn fp_controller_options_default() -> fp_controller_options {
    let d = ControllerOptions::default();
    fp_controller_options {
        n_exec: d.n_exec,
        lead: d.lead,
        blend: d.blend,
        seed: d.seed,
        backend: fp_backend::FP_BACKEND_TRACT,
        plugin: std::ptr::null(),
        chunk_service: std::ptr::null(),
    }
}

/// Starts a controller on the policy in `policy_dir`, patched by `reb` (may be NULL for
/// the base policy). `options` may be NULL for the defaults. The controller runs
/// inference on its own thread; one thread ticks it. With `options.chunk_service` set,
/// that thread also publishes every chunk on the action-chunk service (contract 3); a
/// service that cannot be opened fails the call with `FP_STATUS_INVALID_ARGUMENT`.
#[no_mangle]
pub unsafe extern "C" fn fp_controller_new(
    policy_dir: *const c_char,
    reb: *const fp_reb,
    options: *const fp_controller_options,
    out: *mut *mut fp_controller,
) -> fp_status {
    ffi!({
        let out = need_mut!(out, "out");
        quiet_iceoryx2_by_default();
        let dir = match c_str(policy_dir, "policy_dir") {
            Ok(d) => d,
            Err(s) => return s,
        };
        let o = unsafe { options.as_ref() }
            .copied()
            .unwrap_or_else(|| fp_controller_options_default());
        let chunk_service = if o.chunk_service.is_null() {
            None
        } else {
            match c_str(o.chunk_service, "options.chunk_service") {
                Ok(s) => Some(s),
                Err(s) => return s,
            }
        };
        let policy = match load_policy(dir, o.backend, o.plugin) {
            Ok(p) => p,
            Err(status) => return status,
        };
        let patcher = match unsafe { reb.as_ref() } {
            Some(r) => match Patcher::new(r.reb.clone(), policy.manifest().horizon) {
                Ok(p) => Some(p),
                Err(e) => return fail(fp_status::FP_STATUS_INVALID_ARGUMENT, e),
            },
            None => None,
        };
        if let Some(p) = &patcher {
            if p.reb().dims().hidden_dim != policy.manifest().hidden_dim {
                let e = PolicyError::RebMismatch {
                    reb: p.reb().dims().hidden_dim,
                    policy: policy.manifest().hidden_dim,
                };
                return fail(fp_status::FP_STATUS_SHAPE_MISMATCH, e);
            }
        }
        let options = ControllerOptions {
            n_exec: o.n_exec,
            lead: o.lead,
            blend: o.blend,
            seed: o.seed,
        };
        match Controller::with_chunk_service(policy, patcher, options, chunk_service) {
            Ok(controller) => {
                *out = Box::into_raw(Box::new(fp_controller { controller }));
                fp_status::FP_STATUS_OK
            }
            Err(ControllerError::ChunkService(e)) => {
                fail(e.status(), format!("chunk service: {e}"))
            }
            Err(e) => fail(fp_status::FP_STATUS_INVALID_ARGUMENT, e),
        }
    })
}

/// Stops the inference thread and frees the controller (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_controller_free(controller: *mut fp_controller) {
    if !controller.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            drop(unsafe { Box::from_raw(controller) })
        }));
    }
}

/// Pushes the latest observation (copied; used by the next inference).
#[no_mangle]
pub unsafe extern "C" fn fp_controller_push_observation(
    controller: *mut fp_controller,
    inputs: *const fp_tensor,
    num_inputs: usize,
) -> fp_status {
    ffi!({
        let c = need_mut!(controller, "controller");
        let mut status = fp_status::FP_STATUS_OK;
        let result = c.controller.push_observation(|obs| {
            if let Err(s) = unsafe { read_inputs(inputs, num_inputs, obs) } {
                status = s;
            }
        });
        if status != fp_status::FP_STATUS_OK {
            return status;
        }
        match result {
            Ok(()) => fp_status::FP_STATUS_OK,
            Err(e) => fail(fp_status::FP_STATUS_SHAPE_MISMATCH, e),
        }
    })
}

/// The next action (`robot_dims` floats into `action_out`); never blocks on inference.
/// `status_out` says whether the action is fresh, held, or not ready (then
/// `action_out` is untouched).
#[no_mangle]
pub unsafe extern "C" fn fp_controller_tick(
    controller: *mut fp_controller,
    action_out: *mut f32,
    action_len: usize,
    status_out: *mut fp_tick_status,
) -> fp_status {
    ffi!({
        let c = need_mut!(controller, "controller");
        let status_out = need_mut!(status_out, "status_out");
        if action_out.is_null() {
            return fail(fp_status::FP_STATUS_NULL_POINTER, "`action_out` is NULL");
        }
        if action_len != c.controller.action_dim() {
            return fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!(
                    "action_len is {action_len}, expected robot_dims = {}",
                    c.controller.action_dim()
                ),
            );
        }
        let action = unsafe { std::slice::from_raw_parts_mut(action_out, action_len) };
        *status_out = match c.controller.tick(action) {
            TickStatus::Ok => fp_tick_status::FP_TICK_OK,
            TickStatus::NotReady => fp_tick_status::FP_TICK_NOT_READY,
            TickStatus::Held => fp_tick_status::FP_TICK_HELD,
        };
        fp_status::FP_STATUS_OK
    })
}

/// The controller's counters.
#[no_mangle]
pub unsafe extern "C" fn fp_controller_stats(
    controller: *const fp_controller,
    out: *mut fp_controller_stats,
) -> fp_status {
    ffi!({
        let c = need!(controller, "controller");
        let out = need_mut!(out, "out");
        let s = c.controller.stats();
        *out = fp_controller_stats {
            ticks: s.ticks,
            chunks: s.chunks,
            misses: s.misses,
            holds: s.holds,
            errors: s.errors,
            worst_inference_ns: s.worst_inference.as_nanos().min(u64::MAX as u128) as u64,
            routes: s.routes,
            last_routes: s.last_routes,
            last_routes_len: s.last_routes_len,
        };
        fp_status::FP_STATUS_OK
    })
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
fn quiet_iceoryx2_by_default() {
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
    ffi!({
        let out = need_mut!(out, "out");
        let service = match c_str(service, "service") {
            Ok(s) => s,
            Err(s) => return s,
        };
        quiet_iceoryx2_by_default();
        match ShmClient::open(service, max_rows, dim) {
            Ok(client) => {
                *out = Box::into_raw(Box::new(fp_shm_client {
                    client,
                    max_rows,
                    loaned_rows: 0,
                }));
                fp_status::FP_STATUS_OK
            }
            Err(e) => shm_fail(&e),
        }
    })
}

/// Closes a patch-service client (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_shm_client_free(client: *mut fp_shm_client) {
    if !client.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(client) })));
    }
}

/// Wakes the sidecar ahead of the next `fp_shm_client_patch` (a notification without a
/// request), e.g. when the denoising step's forward pass starts, so that the sidecar's
/// wake-up hides behind the caller's compute and it is polling when the request comes.
/// Allocates nothing.
#[no_mangle]
pub unsafe extern "C" fn fp_shm_client_arm(client: *mut fp_shm_client) -> fp_status {
    ffi!({
        let c = need_mut!(client, "client");
        match c.client.arm() {
            Ok(()) => fp_status::FP_STATUS_OK,
            Err(e) => shm_fail(&e),
        }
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
    ffi!({
        let c = need_mut!(client, "client");
        if hidden.is_null() {
            return fail(fp_status::FP_STATUS_NULL_POINTER, "`hidden` is NULL");
        }
        if dim != c.client.dim() {
            return fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!(
                    "dim is {dim}, the client was opened for dim {}",
                    c.client.dim()
                ),
            );
        }
        if rows == 0 || rows > c.max_rows {
            return fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                format!(
                    "rows = {rows} is outside 1..={} (the client's max_rows)",
                    c.max_rows
                ),
            );
        }
        // At most max_rows * dim, which the client's shared memory already holds.
        let n = rows * dim;
        // SAFETY: the caller guarantees the outputs hold their stated lengths.
        let (action, patched) =
            match unsafe { patch_outputs(action_out, action_len, hidden_out, hidden_len, n) } {
                Ok(outputs) => outputs,
                Err(status) => return status,
            };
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
    ffi!({
        let c = need_mut!(client, "client");
        let z_out = need_mut!(z_out, "z_out");
        c.loaned_rows = 0;
        // ShmClient::loan checks rows (1..=max_rows: INVALID_ARGUMENT).
        match c.client.loan(rows) {
            Ok(z) => {
                *z_out = z.as_mut_ptr().cast();
                c.loaned_rows = rows;
                fp_status::FP_STATUS_OK
            }
            Err(e) => shm_fail(&e),
        }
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
    ffi!({
        let c = need_mut!(client, "client");
        let rows = c.loaned_rows;
        if rows == 0 {
            return fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                "no loaned request to send: call fp_shm_client_loan first",
            );
        }
        let n = rows * c.client.dim();
        // SAFETY: the caller guarantees the outputs hold their stated lengths.
        let (action, patched) =
            match unsafe { patch_outputs(action_out, action_len, hidden_out, hidden_len, n) } {
                Ok(outputs) => outputs,
                Err(status) => return status,
            };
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
) -> fp_status {
    match result {
        Ok(p) => {
            // SAFETY: NULL or a valid fp_patch_info (the caller's guarantee).
            if let Some(out) = unsafe { info_out.as_mut() } {
                *out = fp_patch_info {
                    route: p.route,
                    num_routes: p.num_routes,
                    probs: p.probs,
                };
            }
            fp_status::FP_STATUS_OK
        }
        Err(e) => shm_fail(&e),
    }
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
    ffi!({
        let out = need_mut!(out, "out");
        let service = match c_str(service, "service") {
            Ok(s) => s,
            Err(s) => return s,
        };
        quiet_iceoryx2_by_default();
        match ChunkSubscriber::open(service) {
            Ok(subscriber) => {
                *out = Box::into_raw(Box::new(fp_shm_chunk_subscriber { subscriber }));
                fp_status::FP_STATUS_OK
            }
            Err(e) => shm_fail(&e),
        }
    })
}

/// Closes a chunk subscriber (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_shm_chunk_subscriber_free(subscriber: *mut fp_shm_chunk_subscriber) {
    if !subscriber.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| {
            drop(unsafe { Box::from_raw(subscriber) })
        }));
    }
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
    ffi!({
        let s = need_mut!(subscriber, "subscriber");
        let header_out = need_mut!(header_out, "header_out");
        if actions_out.is_null() {
            return fail(fp_status::FP_STATUS_NULL_POINTER, "`actions_out` is NULL");
        }
        // SAFETY: the caller guarantees `actions_out` holds `actions_len` floats.
        let out = unsafe { std::slice::from_raw_parts_mut(actions_out, actions_len) };
        match s.subscriber.receive(Duration::from_nanos(timeout_ns), out) {
            Ok(Some(h)) => {
                *header_out = h.into();
                fp_status::FP_STATUS_OK
            }
            Ok(None) => fail_static(
                fp_status::FP_STATUS_TIMEOUT,
                c"no action chunk arrived within the timeout",
            ),
            Err(e) => shm_fail(&e),
        }
    })
}

const _: () = assert!(MAX_ROUTES == 16, "the C structs use 16-slot route arrays");
