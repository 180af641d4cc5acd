//! REBs and patchers: `fp_reb_*`, `fp_patcher_*`.

use super::{
    c_str, checked, fail, fp_dtype, fp_status, free_handle, give, need, need_mut, read_sized,
    versioned, write_sized, Exclusive,
};
use crate::kernels::{Bf16Kernel, Kernel};
use crate::reb::{
    PatchError, Patcher, PatcherError, PatcherOptions, PoolError, Precision, Reb, RouteMode,
    WeightDtype,
};
use crate::status::{load_status, patch_status};
use std::ffi::{c_char, CStr};
use std::sync::Arc;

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

/// What a loaded REB is and how it will run. Set `struct_size` to
/// `sizeof(fp_reb_info)` before `fp_reb_info()`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_reb_info {
    /// `sizeof(fp_reb_info)` as the caller was compiled (set by the caller).
    pub struct_size: usize,
    /// The dimensions.
    pub dims: fp_reb_dims,
    /// How the expert weights are stored in the file: `FP_DTYPE_F32`, `FP_DTYPE_F16` or
    /// `FP_DTYPE_BF16` (all are decoded to f32 at load).
    pub stored_dtype: fp_dtype,
    /// Whether the file carries the frozen projection W_v (`action_proj`), so patches
    /// can return v.
    pub has_action_proj: bool,
    /// The f32 kernel chosen for this CPU at load (static string, e.g. "avx512f").
    pub kernel: *const c_char,
    /// The kernel `FP_PRECISION_BF16` patchers use (static string, e.g. "amx-bf16").
    pub bf16_kernel: *const c_char,
}
versioned!(fp_reb_info);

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

/// A loaded REB (immutable; thread-safe).
pub struct fp_reb {
    pub(super) reb: Arc<Reb>,
}

/// A patcher with scratch for `max_rows` rows (one thread at a time).
pub struct fp_patcher {
    pub(super) patcher: Exclusive<Patcher>,
}

/// `fp_patcher_options::precision`: f32 expert GEMMs (the default).
pub const FP_PRECISION_F32: u32 = 0;
/// `fp_patcher_options::precision`: bf16 expert GEMMs (bf16 weights and activations,
/// f32 accumulation; AMX-BF16 or AVX512-BF16 where the CPU has it).
pub const FP_PRECISION_BF16: u32 = 1;
/// `fp_patcher_options::precision`: int8 expert GEMMs (weights per output channel and
/// activations per row quantized symmetrically, exact i32 sums; AMX-INT8 where the CPU
/// has it).
pub const FP_PRECISION_INT8: u32 = 2;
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
    /// `FP_PRECISION_F32`, `FP_PRECISION_BF16` or `FP_PRECISION_INT8`.
    pub precision: u32,
    /// `FP_ROUTE_TOP1`, `FP_ROUTE_NULL` or `FP_ROUTE_EXPERT`.
    pub route_mode: u32,
    /// The expert (1..=K) of `FP_ROUTE_EXPERT`; ignored otherwise.
    pub expert: u32,
    /// Clamp each row's `||dZ||` to this (finite, > 0); 0 = no clamp.
    pub max_patch_norm: f32,
    /// Threads that compute an expert route, the caller's included (default 1): the
    /// patcher spawns `threads - 1` workers, each computing `1/threads` of the expert.
    /// Fields from here on were added in 0.x (ABI 2); an older caller's struct ends here.
    pub threads: u32,
    /// Pin worker `i` (1..threads) to CPU `worker_cpu + i - 1`; -1 = not pinned.
    pub worker_cpu: i32,
    /// SCHED_FIFO priority of the workers (1..=99); 0 = the creating thread's policy.
    pub worker_fifo_priority: i32,
    /// How long an idle worker polls for the next call before it parks, in us (default
    /// 200); `fp_patcher_wake_workers` makes it poll again.
    pub worker_spin_us: u32,
}
versioned!(fp_patcher_options);

/// Loads a REB (safetensors, contract 1). Thread-safe result; free with `fp_reb_free`.
#[no_mangle]
pub unsafe extern "C" fn fp_reb_load(path: *const c_char, out: *mut *mut fp_reb) -> fp_status {
    checked(|| {
        let out = unsafe { need_mut(out, "out") }?;
        let path = c_str(path, "path")?;
        let reb = Reb::load(path).map_err(|e| fail(load_status(&e), e))?;
        give(out, fp_reb { reb: Arc::new(reb) });
        Ok(())
    })
}

/// Frees a REB (NULL is a no-op). Patchers created from it keep their own reference.
#[no_mangle]
pub unsafe extern "C" fn fp_reb_free(reb: *mut fp_reb) {
    unsafe { free_handle(reb) }
}

/// The REB's dimensions.
#[no_mangle]
pub unsafe extern "C" fn fp_reb_dims(reb: *const fp_reb, out: *mut fp_reb_dims) -> fp_status {
    checked(|| {
        let reb = unsafe { need(reb, "reb") }?;
        let out = unsafe { need_mut(out, "out") }?;
        *out = dims(&reb.reb);
        Ok(())
    })
}

fn dims(reb: &Reb) -> fp_reb_dims {
    let d = reb.dims();
    fp_reb_dims {
        hidden_dim: d.hidden_dim,
        expert_dim: d.expert_dim,
        num_experts: d.num_experts,
        action_dim: d.action_dim,
    }
}

/// The name of an f32 kernel as a C string (`Kernel::name`).
fn kernel_name(kernel: Kernel) -> &'static CStr {
    match kernel {
        Kernel::Avx512 => c"avx512f",
        Kernel::Avx2 => c"avx2-fma",
        Kernel::Portable => c"portable",
    }
}

/// The name of a bf16 kernel as a C string (`Bf16Kernel::name`).
fn bf16_kernel_name(kernel: Bf16Kernel) -> &'static CStr {
    match kernel {
        Bf16Kernel::Amx => c"amx-bf16",
        Bf16Kernel::Avx512Bf16 => c"avx512bf16",
        Bf16Kernel::Avx2 => c"avx2-bf16",
        Bf16Kernel::Portable => c"bf16-portable",
    }
}

/// What the REB is and how it runs: dimensions, stored dtype, whether it carries
/// action_proj, and the kernels chosen for this CPU. `out->struct_size` must be set
/// (`FP_STATUS_INVALID_ARGUMENT` when it is smaller than the first `fp_reb_info`).
#[no_mangle]
pub unsafe extern "C" fn fp_reb_info(reb: *const fp_reb, out: *mut fp_reb_info) -> fp_status {
    checked(|| {
        let reb = &unsafe { need(reb, "reb") }?.reb;
        let info = fp_reb_info {
            struct_size: std::mem::size_of::<fp_reb_info>(),
            dims: dims(reb),
            stored_dtype: match reb.stored_dtype() {
                WeightDtype::F32 => fp_dtype::FP_DTYPE_F32,
                WeightDtype::F16 => fp_dtype::FP_DTYPE_F16,
                WeightDtype::BF16 => fp_dtype::FP_DTYPE_BF16,
            },
            has_action_proj: reb.has_action_proj(),
            kernel: kernel_name(reb.kernel()).as_ptr(),
            bf16_kernel: bf16_kernel_name(reb.bf16_kernel()).as_ptr(),
        };
        let size = std::mem::size_of::<fp_reb_info>();
        unsafe { write_sized(out, info, size, "fp_reb_info") }
    })
}

/// A patcher with scratch for up to `max_rows` rows. One thread at a time.
#[no_mangle]
pub unsafe extern "C" fn fp_patcher_new(
    reb: *const fp_reb,
    max_rows: usize,
    out: *mut *mut fp_patcher,
) -> fp_status {
    checked(|| {
        let reb = unsafe { need(reb, "reb") }?;
        let out = unsafe { need_mut(out, "out") }?;
        let patcher = Patcher::new(reb.reb.clone(), max_rows)
            .map_err(|e| fail(fp_status::FP_STATUS_INVALID_ARGUMENT, e))?;
        give(
            out,
            fp_patcher {
                patcher: Exclusive::new(patcher),
            },
        );
        Ok(())
    })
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
        threads: 1,
        worker_cpu: -1,
        worker_fifo_priority: 0,
        worker_spin_us: 200,
    }
}

/// The Rust options of C options (NULL = the defaults), checked.
///
/// # Safety
/// `options` is NULL or valid for reads of its `struct_size` bytes.
pub(super) unsafe fn patcher_options(
    options: *const fp_patcher_options,
) -> Result<PatcherOptions, fp_status> {
    // The first published layout ended at `threads`.
    let first = std::mem::offset_of!(fp_patcher_options, threads);
    let defaults = fp_patcher_options_default();
    let o = unsafe { read_sized(options, defaults, first, "fp_patcher_options") }?;
    let invalid = |m: String| Err(fail(fp_status::FP_STATUS_INVALID_ARGUMENT, m));
    let precision = match o.precision {
        FP_PRECISION_F32 => Precision::F32,
        FP_PRECISION_BF16 => Precision::Bf16,
        FP_PRECISION_INT8 => Precision::Int8,
        p => {
            return invalid(format!(
                "options.precision {p} is not an FP_PRECISION_* value"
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
    let worker_cpu = match o.worker_cpu {
        -1 => None,
        cpu if cpu >= 0 => Some(cpu as usize),
        cpu => return invalid(format!("options.worker_cpu {cpu} is neither -1 nor a CPU")),
    };
    Ok(PatcherOptions {
        max_rows: o.max_rows,
        max_patch_norm,
        route_mode,
        precision,
        threads: o.threads as usize,
        worker_cpu,
        worker_fifo_priority: (o.worker_fifo_priority != 0).then_some(o.worker_fifo_priority),
        worker_spin: std::time::Duration::from_micros(o.worker_spin_us.into()),
    })
}

/// Creates a patcher for `reb` with `options` (NULL = the defaults). One thread at a
/// time; free with `fp_patcher_free`. `FP_STATUS_INVALID_ARGUMENT` for 0 rows, an
/// unknown precision or route mode, an expert outside 1..=K, a negative or non-finite
/// `max_patch_norm`, 0 or too many `threads` (at most 16 and d_e / 32), or a `struct_size`
/// that is not a published `fp_patcher_options` layout; `FP_STATUS_PERMISSION` when a
/// worker may not be pinned or run under SCHED_FIFO (nothing is created).
#[no_mangle]
pub unsafe extern "C" fn fp_patcher_new_with_options(
    reb: *const fp_reb,
    options: *const fp_patcher_options,
    out: *mut *mut fp_patcher,
) -> fp_status {
    checked(|| {
        let reb = unsafe { need(reb, "reb") }?;
        let out = unsafe { need_mut(out, "out") }?;
        let options = unsafe { patcher_options(options) }?;
        let patcher = Patcher::with_options(reb.reb.clone(), options).map_err(|e| {
            let status = match e {
                PatcherError::Pool(PoolError::Worker {
                    not_permitted: true,
                    ..
                }) => fp_status::FP_STATUS_PERMISSION,
                _ => fp_status::FP_STATUS_INVALID_ARGUMENT,
            };
            fail(status, e)
        })?;
        give(
            out,
            fp_patcher {
                patcher: Exclusive::new(patcher),
            },
        );
        Ok(())
    })
}

/// Makes a multi-thread patcher's parked workers poll again (for `worker_spin_us`),
/// e.g. when the step's forward pass starts, so their wake-up hides behind it. A no-op
/// with one thread; safe to call from the patcher's thread only, like `fp_patcher_patch`.
#[no_mangle]
pub unsafe extern "C" fn fp_patcher_wake_workers(patcher: *const fp_patcher) -> fp_status {
    checked(|| {
        unsafe { need(patcher, "patcher") }?
            .patcher
            .enter()?
            .wake_workers();
        Ok(())
    })
}

/// Frees a patcher (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_patcher_free(patcher: *mut fp_patcher) {
    unsafe { free_handle(patcher) }
}

/// The C route report of a patch.
pub(super) fn patch_info(route: u32, num_routes: u32, probs: [f32; 16]) -> fp_patch_info {
    fp_patch_info {
        route,
        num_routes,
        probs,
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
    checked(|| {
        let mut p = unsafe { need(patcher, "patcher") }?.patcher.enter()?;
        if hidden.is_null() {
            return Err(fail(fp_status::FP_STATUS_NULL_POINTER, "`hidden` is NULL"));
        }
        let Some(n) = rows.checked_mul(dim) else {
            return Err(fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                "rows * dim overflows",
            ));
        };
        let (width, max_rows) = (p.reb().dims().hidden_dim, p.options().max_rows);
        if dim != width {
            let e = PatchError::WidthMismatch {
                expected: width,
                found: dim,
            };
            return Err(fail(patch_status(&e), e));
        }
        if rows > max_rows {
            let e = PatchError::RowsOutOfRange { rows, max_rows };
            return Err(fail(patch_status(&e), e));
        }
        // SAFETY: the caller guarantees `hidden` holds rows * dim floats and the outputs
        // hold their stated lengths.
        let hidden = unsafe { std::slice::from_raw_parts(hidden, n) };
        let action = (!action_out.is_null())
            .then(|| unsafe { std::slice::from_raw_parts_mut(action_out, action_len) });
        let patched = (!hidden_out.is_null())
            .then(|| unsafe { std::slice::from_raw_parts_mut(hidden_out, hidden_len) });
        let info = p
            .patch(hidden, rows, dim, action, patched)
            .map_err(|e| fail(patch_status(&e), e))?;
        if let Some(out) = unsafe { info_out.as_mut() } {
            *out = patch_info(info.route, info.num_routes, info.probs);
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::super::boundary;
    use super::*;

    #[test]
    fn c_kernel_names_are_the_kernels_names() {
        for k in [Kernel::Avx512, Kernel::Avx2, Kernel::Portable] {
            assert_eq!(kernel_name(k).to_str().unwrap(), k.name());
        }
        for k in [
            Bf16Kernel::Amx,
            Bf16Kernel::Avx512Bf16,
            Bf16Kernel::Avx2,
            Bf16Kernel::Portable,
        ] {
            assert_eq!(bf16_kernel_name(k).to_str().unwrap(), k.name());
        }
    }

    #[test]
    fn every_precision_maps_and_others_are_refused() {
        for (c, want) in [
            (FP_PRECISION_F32, Precision::F32),
            (FP_PRECISION_BF16, Precision::Bf16),
            (FP_PRECISION_INT8, Precision::Int8),
        ] {
            let o = fp_patcher_options {
                precision: c,
                ..fp_patcher_options_default()
            };
            // SAFETY: `o` is a valid options struct of the declared size.
            let got = unsafe { patcher_options(&o) }.map(|o| o.precision);
            assert_eq!(got, Ok(want));
        }
        let o = fp_patcher_options {
            precision: 7,
            ..fp_patcher_options_default()
        };
        // SAFETY: as above.
        let got = unsafe { patcher_options(&o) }.map(|o| o.precision);
        assert_eq!(got, Err(fp_status::FP_STATUS_INVALID_ARGUMENT));
    }

    #[test]
    fn a_panic_becomes_a_status() {
        let status = boundary(|| -> fp_status { panic!("test") });
        assert_eq!(status, fp_status::FP_STATUS_PANIC);
    }
}
