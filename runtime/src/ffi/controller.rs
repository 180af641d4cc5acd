//! Controllers: `fp_controller_*`.

use super::observation::fp_raw_observation;
use super::policy::{load_policy, read_inputs};
use super::reb::patcher_options;
use super::Exclusive;
use super::{
    c_str, checked, fail, fp_backend, fp_patcher_options, fp_reb, fp_status, fp_tensor,
    free_handle, give, need, need_mut, opt_c_str, read_sized, versioned, write_sized,
};
use crate::controller::{
    Controller, ControllerError, ControllerOptions, ControllerStats, Lead, ObservationPusher,
    PushError, TickStatus,
};
use crate::rt::ThreadPlacement;
use crate::status::policy_status;
use std::ffi::c_char;
use std::mem::{offset_of, size_of};
use std::sync::{Mutex, PoisonError};

/// `fp_controller_options::lead`: let the controller choose the lead from the measured
/// inference p99.9 and tick period (`fp_controller_stats::lead` and `margin_ns` report it).
pub const FP_LEAD_AUTO: usize = 0;

/// Options of `fp_controller_new`; start from `fp_controller_options_default()` (which
/// sets `struct_size`). A struct from a program compiled before the fields after
/// `chunk_service` existed (`struct_size` = offsetof(patcher)) is accepted: those fields
/// take their defaults.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_controller_options {
    /// `sizeof(fp_controller_options)` as the caller was compiled (set by the default).
    pub struct_size: usize,
    /// Steps executed per chunk (0 = the manifest's n_exec, 25 for pi0.5).
    pub n_exec: usize,
    /// Ticks before the boundary at which the next inference starts (below n_exec);
    /// `FP_LEAD_AUTO` = chosen by the controller.
    pub lead: usize,
    /// Average overlapping actions at chunk boundaries (0 = off, the default).
    pub blend: bool,
    /// Seed of the noise (chunk k uses seed + k).
    pub seed: u64,
    /// The engine: an `fp_backend` value (an integer field, checked on use).
    pub backend: u32,
    /// For `FP_BACKEND_PLUGIN`: the shared library, "PATH[?config]" (NUL-terminated).
    pub plugin: *const c_char,
    /// Action-chunk service (contract 3, e.g. "failpatch/actions") on which the inference
    /// thread publishes every chunk it produces (NUL-terminated); NULL = don't publish.
    pub chunk_service: *const c_char,
    /// The patcher of the REB given to `fp_controller_new` (precision, routing, norm
    /// clamp; `max_rows` is raised to the horizon); NULL = `fp_patcher_options_default()`.
    pub patcher: *const fp_patcher_options,
    /// Pin the inference thread to this CPU; -1 = any (the default).
    pub worker_cpu: i32,
    /// Run the inference thread SCHED_FIFO at this priority (1..=99); 0 = the default
    /// scheduling. Refused without CAP_SYS_NICE or RLIMIT_RTPRIO (`FP_STATUS_PERMISSION`).
    pub worker_priority: i32,
    /// mlockall(MCL_CURRENT | MCL_FUTURE) and prefault the inference thread's stack.
    /// Refused without CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK.
    pub lock_memory: bool,
    /// Hold /dev/cpu_dma_latency at 0 while the controller lives (idle CPUs poll instead
    /// of halting: faster wake-ups of the control and inference threads, more power).
    /// Refused without write access to it (root).
    pub hold_cpu_dma_latency: bool,
}
versioned!(fp_controller_options);

/// The first versioned `fp_controller_options`: the fields up to `chunk_service`.
const CONTROLLER_OPTIONS_MIN: usize = offset_of!(fp_controller_options, patcher);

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

/// Controller counters. Set `struct_size` to `sizeof(fp_controller_stats)` before
/// `fp_controller_stats()`; a smaller (older) size gets the fields it covers.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_controller_stats {
    /// `sizeof(fp_controller_stats)` as the caller was compiled (set by the caller).
    pub struct_size: usize,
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
    /// Inference p99.9 so far in nanoseconds (rounded up by at most 1/16).
    pub inference_p999_ns: u64,
    /// The lead in use, in ticks.
    pub lead: usize,
    /// The measured tick period in nanoseconds (0 before the second tick).
    pub tick_period_ns: u64,
    /// lead * tick period - inference p99.9, in nanoseconds (negative: misses expected).
    pub margin_ns: i64,
    /// The status of the last failed inference (`FP_STATUS_OK` before any failure);
    /// `fp_controller_take_inference_error` gives its message.
    pub last_error: fp_status,
}
versioned!(fp_controller_stats);

/// The first versioned `fp_controller_stats`: the fields up to `last_routes_len`.
const CONTROLLER_STATS_MIN: usize = offset_of!(fp_controller_stats, inference_p999_ns);

/// A replanning controller: one thread ticks it (a second thread that ticks at the same
/// time gets `FP_STATUS_BUSY`), any thread may push observations meanwhile (e.g. the one
/// that reads the cameras) and read its stats.
pub struct fp_controller {
    /// The tick side.
    controller: Exclusive<Controller>,
    /// The push side: safe to use concurrently with ticks.
    pusher: ObservationPusher,
    /// The counters as of the last tick (or wait), for readers on any thread.
    stats: Mutex<ControllerStats>,
}

impl fp_controller {
    /// Publishes the tick side's counters for `fp_controller_stats`; never waits (a
    /// reader holding the lock makes this tick skip it; the next one publishes).
    fn publish_stats(&self, controller: &Controller) {
        if let Ok(mut stats) = self.stats.try_lock() {
            *stats = controller.stats();
        }
    }
}

/// Default controller options: the manifest's n_exec, lead 5 ticks, no blending, seed 0,
/// tract, no chunk publishing, the default patcher, no real-time placement.
#[no_mangle]
pub extern "C" fn fp_controller_options_default() -> fp_controller_options {
    let d = ControllerOptions::default();
    let Lead::Ticks(lead) = d.lead else {
        unreachable!("the default lead is a tick count")
    };
    fp_controller_options {
        struct_size: size_of::<fp_controller_options>(),
        n_exec: d.n_exec,
        lead,
        blend: d.blend,
        seed: d.seed,
        backend: fp_backend::FP_BACKEND_TRACT as u32,
        plugin: std::ptr::null(),
        chunk_service: std::ptr::null(),
        patcher: std::ptr::null(),
        worker_cpu: -1,
        worker_priority: 0,
        lock_memory: false,
        hold_cpu_dma_latency: false,
    }
}

/// The Rust options of C options.
fn controller_options(o: &fp_controller_options) -> Result<ControllerOptions, fp_status> {
    let invalid = |m: String| Err(fail(fp_status::FP_STATUS_INVALID_ARGUMENT, m));
    let cpu = match o.worker_cpu {
        -1 => None,
        cpu if cpu >= 0 => Some(cpu as usize),
        cpu => return invalid(format!("options.worker_cpu {cpu} is neither -1 nor a CPU")),
    };
    let fifo_priority = match o.worker_priority {
        0 => None,
        p => Some(p),
    };
    Ok(ControllerOptions {
        n_exec: o.n_exec,
        lead: match o.lead {
            FP_LEAD_AUTO => Lead::Auto,
            ticks => Lead::Ticks(ticks),
        },
        blend: o.blend,
        seed: o.seed,
        worker: ThreadPlacement {
            cpu,
            fifo_priority,
            lock_memory: o.lock_memory,
            hold_cpu_dma_latency: o.hold_cpu_dma_latency,
        },
    })
}

/// Starts a controller on the policy in `policy_dir`, patched by `reb` (may be NULL for
/// the base policy) with `options.patcher`. `options` may be NULL for the defaults. The
/// controller runs inference on its own thread; one thread ticks it. With
/// `options.chunk_service` set, that thread also publishes every chunk on the
/// action-chunk service (contract 3); a service that cannot be opened fails the call. A
/// real-time placement the OS refuses fails the call with `FP_STATUS_PERMISSION` (the
/// message names the missing capability).
#[no_mangle]
pub unsafe extern "C" fn fp_controller_new(
    policy_dir: *const c_char,
    reb: *const fp_reb,
    options: *const fp_controller_options,
    out: *mut *mut fp_controller,
) -> fp_status {
    checked(|| {
        let out = unsafe { need_mut(out, "out") }?;
        super::shm::quiet_iceoryx2_by_default();
        let dir = c_str(policy_dir, "policy_dir")?;
        let defaults = fp_controller_options_default();
        let name = "fp_controller_options";
        let o = unsafe { read_sized(options, defaults, CONTROLLER_OPTIONS_MIN, name) }?;
        let chunk_service = opt_c_str(o.chunk_service, "options.chunk_service")?;
        let patcher = unsafe { patcher_options(o.patcher) }?;
        let options = controller_options(&o)?;
        let policy = load_policy(dir, o.backend, o.plugin)?;
        let patcher = match unsafe { reb.as_ref() } {
            Some(r) => Some(
                policy
                    .patcher(r.reb.clone(), patcher)
                    .map_err(|e| fail(policy_status(&e), e))?,
            ),
            None => None,
        };
        let controller = Controller::with_chunk_service(policy, patcher, options, chunk_service)
            .map_err(|e| match &e {
                ControllerError::ChunkService(s) => fail(s.status(), e),
                ControllerError::Rt(r) => fail(crate::status::rt_status(r), e),
                ControllerError::Thread(_) => fail(fp_status::FP_STATUS_UNAVAILABLE, e),
                _ => fail(fp_status::FP_STATUS_INVALID_ARGUMENT, e),
            })?;
        let pusher = controller.pusher();
        let stats = Mutex::new(controller.stats());
        give(
            out,
            fp_controller {
                controller: Exclusive::new(controller),
                pusher,
                stats,
            },
        );
        Ok(())
    })
}

/// Stops the inference thread and frees the controller (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_controller_free(controller: *mut fp_controller) {
    unsafe { free_handle(controller) }
}

/// Pushes the latest observation (copied; the next tick sends it to the inference
/// thread). On any error nothing is pushed: the previous observation stays the one the
/// next inference uses. Safe to call from any thread while another ticks (pushes from
/// several threads at once are safe too: the last one to finish is the newest).
#[no_mangle]
pub unsafe extern "C" fn fp_controller_push_observation(
    controller: *mut fp_controller,
    inputs: *const fp_tensor,
    num_inputs: usize,
) -> fp_status {
    checked(|| {
        let c = unsafe { need(controller, "controller") }?;
        c.pusher
            .try_push_observation(|obs| unsafe { read_inputs(inputs, num_inputs, obs) })
            .map_err(|e| match e {
                PushError::Fill(status) => status,
                PushError::Observation(e) => fail(fp_status::FP_STATUS_SHAPE_MISMATCH, e),
            })
    })
}

/// Pushes the latest observation from raw inputs (the builder's frames, state and task
/// through the policy's preprocessing stage; tokenisation allocates). On any error
/// nothing is pushed and the previous observation stays the one the next inference uses.
/// Safe to call from any thread while another ticks (`raw` itself belongs to the calling
/// thread).
#[no_mangle]
pub unsafe extern "C" fn fp_controller_push_raw_observation(
    controller: *mut fp_controller,
    raw: *mut fp_raw_observation,
) -> fp_status {
    checked(|| {
        let c = unsafe { need(controller, "controller") }?;
        let r = unsafe { need_mut(raw, "raw") }?;
        let template = &c.pusher.observation_template().tensors;
        super::observation::fits(
            r,
            template
                .iter()
                .map(|t| (t.name.as_str(), t.shape.as_slice(), t.data.dtype())),
        )?;
        c.pusher
            .try_push_observation(|obs| r.fill(obs))
            .map_err(|e| match e {
                PushError::Fill(status) => status,
                PushError::Observation(e) => fail(fp_status::FP_STATUS_SHAPE_MISMATCH, e),
            })
    })
}

/// The next action (`robot_dims` floats into `action_out`); never blocks on inference.
/// `status_out` says whether the action is fresh, held, or not ready (then
/// `action_out` is untouched). One thread ticks: a tick while another thread is inside
/// `fp_controller_tick`, `_wait_ready` or `_take_inference_error` returns
/// `FP_STATUS_BUSY` and writes nothing. A failed inference does not fail the tick: the
/// controller keeps executing what it has, counts it in `fp_controller_stats::errors`
/// and `last_error`, and `fp_controller_take_inference_error` says what failed.
#[no_mangle]
pub unsafe extern "C" fn fp_controller_tick(
    controller: *mut fp_controller,
    action_out: *mut f32,
    action_len: usize,
    status_out: *mut fp_tick_status,
) -> fp_status {
    checked(|| {
        let handle = unsafe { need(controller, "controller") }?;
        let mut c = handle.controller.enter()?;
        let status_out = unsafe { need_mut(status_out, "status_out") }?;
        if action_out.is_null() {
            return Err(fail(
                fp_status::FP_STATUS_NULL_POINTER,
                "`action_out` is NULL",
            ));
        }
        if action_len != c.action_dim() {
            return Err(fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!(
                    "action_len is {action_len}, expected robot_dims = {}",
                    c.action_dim()
                ),
            ));
        }
        let action = unsafe { std::slice::from_raw_parts_mut(action_out, action_len) };
        *status_out = match c.tick(action) {
            TickStatus::Ok => fp_tick_status::FP_TICK_OK,
            TickStatus::NotReady => fp_tick_status::FP_TICK_NOT_READY,
            TickStatus::Held => fp_tick_status::FP_TICK_HELD,
        };
        handle.publish_stats(&c);
        Ok(())
    })
}

/// Waits up to `timeout_ns` for the inference in flight, so that the next tick can use its
/// chunk: for start-up (push an observation, wait, then start the control loop) and for
/// tests. `FP_STATUS_OK` when the next tick gives a fresh action (a chunk arrived, or with
/// nothing in flight the current chunk has actions left); `FP_STATUS_TIMEOUT` otherwise
/// (still running, the inference failed, or nothing requested and no actions left). The
/// control loop itself never needs it: `fp_controller_tick` does not wait.
#[no_mangle]
pub unsafe extern "C" fn fp_controller_wait_ready(
    controller: *mut fp_controller,
    timeout_ns: u64,
) -> fp_status {
    checked(|| {
        let handle = unsafe { need(controller, "controller") }?;
        let mut c = handle.controller.enter()?;
        let ready = c.wait_ready(std::time::Duration::from_nanos(timeout_ns));
        handle.publish_stats(&c);
        match ready {
            true => Ok(()),
            false => Err(super::fail_static(
                fp_status::FP_STATUS_TIMEOUT,
                c"no chunk is ready: nothing requested (push an observation), still inferring, or the inference failed",
            )),
        }
    })
}

/// The last inference failure since the previous call: `FP_STATUS_OK` when none failed;
/// otherwise that failure's status, with its message in `fp_last_error()` (e.g. a token
/// id outside the vocabulary). Call it from the ticking thread, e.g. when
/// `fp_controller_stats::errors` grew.
#[no_mangle]
pub unsafe extern "C" fn fp_controller_take_inference_error(
    controller: *mut fp_controller,
) -> fp_status {
    checked(|| {
        let handle = unsafe { need(controller, "controller") }?;
        let mut c = handle.controller.enter()?;
        match c.take_inference_error() {
            None => Ok(()),
            Some(e) => Err(fail(e.status, format!("inference failed: {}", e.message))),
        }
    })
}

/// The controller's counters as of the last tick (the fields `out->struct_size`
/// covers). Safe to call from any thread while another ticks.
#[no_mangle]
pub unsafe extern "C" fn fp_controller_stats(
    controller: *const fp_controller,
    out: *mut fp_controller_stats,
) -> fp_status {
    checked(|| {
        let c = unsafe { need(controller, "controller") }?;
        let s = *c.stats.lock().unwrap_or_else(PoisonError::into_inner);
        let ns = |d: std::time::Duration| d.as_nanos().min(u64::MAX as u128) as u64;
        let stats = fp_controller_stats {
            struct_size: size_of::<fp_controller_stats>(),
            ticks: s.ticks,
            chunks: s.chunks,
            misses: s.misses,
            holds: s.holds,
            errors: s.errors,
            worst_inference_ns: ns(s.worst_inference),
            routes: s.routes,
            last_routes: s.last_routes,
            last_routes_len: s.last_routes_len,
            inference_p999_ns: ns(s.inference_p999),
            lead: s.lead,
            tick_period_ns: ns(s.tick_period),
            margin_ns: s.margin_ns,
            last_error: s.last_error.unwrap_or(fp_status::FP_STATUS_OK),
        };
        unsafe { write_sized(out, stats, CONTROLLER_STATS_MIN, "fp_controller_stats") }
    })
}
