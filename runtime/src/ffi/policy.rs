//! Policies: `fp_policy_*`, and the input tensors the controller shares.

use super::observation::fp_raw_observation;
use super::{
    c_str, checked, fail, fp_patcher, fp_status, free_handle, give, need, need_mut, read_sized,
    versioned, Exclusive,
};
use crate::backend::BackendKind;
use crate::policy::{ElemType, Noise, Observation, Policy, TensorData};
use crate::status::policy_status;
use std::ffi::c_char;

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
    /// bfloat16 (bits in uint16_t): a REB's stored weights (`fp_reb_info`), not an input.
    FP_DTYPE_BF16 = 5,
}

/// A borrowed input tensor (the caller owns the buffers).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_tensor {
    /// Input name, NUL-terminated (as in the policy's manifest).
    pub name: *const c_char,
    /// Element type: an `fp_dtype` value (an integer field, so that any value a caller
    /// stores is checked, never trusted as a Rust enum).
    pub dtype: u32,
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

/// Options of `fp_policy_load`; start from `fp_policy_options_default()` (which sets
/// `struct_size`). The patch precision and routing belong to the `fp_patcher` passed to
/// `fp_policy_infer` (`fp_patcher_options`).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct fp_policy_options {
    /// `sizeof(fp_policy_options)` as the caller was compiled (set by the default).
    pub struct_size: usize,
    /// The engine: an `fp_backend` value (an integer field, checked on use).
    pub backend: u32,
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

/// A loaded frozen policy with its backend (one thread at a time: a call made while
/// another thread is inside it returns `FP_STATUS_BUSY`).
pub struct fp_policy {
    policy: Exclusive<Policy>,
}

versioned!(fp_policy_options);

/// Default policy options (tract backend).
#[no_mangle]
pub extern "C" fn fp_policy_options_default() -> fp_policy_options {
    fp_policy_options {
        struct_size: std::mem::size_of::<fp_policy_options>(),
        backend: fp_backend::FP_BACKEND_TRACT as u32,
        plugin: std::ptr::null(),
    }
}

/// Loads a policy on the backend the options name.
pub(super) fn load_policy(
    dir: &str,
    backend: u32,
    plugin: *const c_char,
) -> Result<Policy, fp_status> {
    let dir = std::path::Path::new(dir);
    const TRACT: u32 = fp_backend::FP_BACKEND_TRACT as u32;
    const ORT: u32 = fp_backend::FP_BACKEND_ORT as u32;
    const PLUGIN: u32 = fp_backend::FP_BACKEND_PLUGIN as u32;
    let policy = match backend {
        TRACT => Policy::load(dir, BackendKind::Tract),
        ORT => Policy::load(dir, BackendKind::Ort),
        PLUGIN => Policy::load_plugin(dir, c_str(plugin, "options.plugin")?),
        other => {
            return Err(fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                format!("options.backend {other} is not an FP_BACKEND_* value"),
            ))
        }
    };
    policy.map_err(|e| fail(policy_status(&e), e))
}

/// Loads a policy directory (contract 2). `options` may be NULL for the defaults.
#[no_mangle]
pub unsafe extern "C" fn fp_policy_load(
    dir: *const c_char,
    options: *const fp_policy_options,
    out: *mut *mut fp_policy,
) -> fp_status {
    checked(|| {
        let out = unsafe { need_mut(out, "out") }?;
        let dir = c_str(dir, "dir")?;
        let size = std::mem::size_of::<fp_policy_options>();
        let defaults = fp_policy_options_default();
        let o = unsafe { read_sized(options, defaults, size, "fp_policy_options") }?;
        let policy = load_policy(dir, o.backend, o.plugin)?;
        give(
            out,
            fp_policy {
                policy: Exclusive::new(policy),
            },
        );
        Ok(())
    })
}

/// Frees a policy (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_policy_free(policy: *mut fp_policy) {
    unsafe { free_handle(policy) }
}

/// The policy's dimensions.
#[no_mangle]
pub unsafe extern "C" fn fp_policy_dims(
    policy: *const fp_policy,
    out: *mut fp_policy_dims,
) -> fp_status {
    checked(|| {
        let p = unsafe { need(policy, "policy") }?.policy.enter()?;
        let out = unsafe { need_mut(out, "out") }?;
        let m = p.manifest();
        *out = fp_policy_dims {
            horizon: m.horizon,
            action_dim: m.action_dim,
            hidden_dim: m.hidden_dim,
            num_steps: m.num_steps,
            n_exec: m.n_exec,
            robot_dims: m.robot_action_dims.len(),
            num_inputs: m.observation.len(),
        };
        Ok(())
    })
}

/// Copies C tensors into an observation shaped like `template` (same names, shapes and
/// dtypes, in any order); every manifest input must be given exactly once.
pub(super) unsafe fn read_inputs(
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
        const F32: u32 = fp_dtype::FP_DTYPE_F32 as u32;
        const F16: u32 = fp_dtype::FP_DTYPE_F16 as u32;
        const I64: u32 = fp_dtype::FP_DTYPE_I64 as u32;
        const I32: u32 = fp_dtype::FP_DTYPE_I32 as u32;
        const BOOL: u32 = fp_dtype::FP_DTYPE_BOOL as u32;
        let expected = match (&t.data, g.dtype) {
            (TensorData::F32(_), F32) => ElemType::F32,
            (TensorData::F16(_), F16) => ElemType::F16,
            (TensorData::I64(_), I64) => ElemType::I64,
            (TensorData::I32(_), I32) => ElemType::I32,
            (TensorData::Bool(_), BOOL) => ElemType::Bool,
            _ => {
                return Err(mismatch(format!(
                    "dtype {} given (an fp_dtype value), the manifest says {}",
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
    checked(|| {
        let mut p = unsafe { need(policy, "policy") }?.policy.enter()?;
        let out = ChunkOut::check(&p, actions_out, actions_len, routes_out, routes_len)?;
        let mut observation = Observation::zeros(&p.manifest().observation);
        unsafe { read_inputs(inputs, num_inputs, &mut observation) }?;
        unsafe { run_chunk(&mut p, &observation, noise, noise_len, seed, patcher, out) }
    })
}

/// Like `fp_policy_infer` from raw inputs: the builder's frames, state and task go
/// through the policy's preprocessing stage first (its errors name the input; nothing is
/// written to the outputs then). `raw` must come from this policy's directory.
#[no_mangle]
pub unsafe extern "C" fn fp_policy_infer_raw(
    policy: *mut fp_policy,
    raw: *mut fp_raw_observation,
    noise: *const f32,
    noise_len: usize,
    seed: u64,
    patcher: *mut fp_patcher,
    actions_out: *mut f32,
    actions_len: usize,
    routes_out: *mut u32,
    routes_len: usize,
) -> fp_status {
    checked(|| {
        let mut p = unsafe { need(policy, "policy") }?.policy.enter()?;
        let r = unsafe { need_mut(raw, "raw") }?;
        let out = ChunkOut::check(&p, actions_out, actions_len, routes_out, routes_len)?;
        let specs = &p.manifest().observation;
        super::observation::fits(
            r,
            specs
                .iter()
                .map(|s| (s.name.as_str(), s.shape.as_slice(), s.dtype)),
        )?;
        r.fill_scratch()?;
        unsafe { run_chunk(&mut p, &r.scratch, noise, noise_len, seed, patcher, out) }
    })
}

/// A caller's chunk outputs, checked against the policy's dimensions.
struct ChunkOut {
    actions: *mut f32,
    actions_len: usize,
    routes: *mut u32,
    routes_len: usize,
}

impl ChunkOut {
    fn check(
        p: &Policy,
        actions: *mut f32,
        actions_len: usize,
        routes: *mut u32,
        routes_len: usize,
    ) -> Result<Self, fp_status> {
        if actions.is_null() {
            return Err(fail(
                fp_status::FP_STATUS_NULL_POINTER,
                "`actions_out` is NULL",
            ));
        }
        let m = p.manifest();
        let (want_actions, steps) = (m.horizon * m.robot_action_dims.len(), m.num_steps);
        if actions_len != want_actions {
            return Err(fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!("actions_len is {actions_len}, expected H * robot_dims = {want_actions}"),
            ));
        }
        if !routes.is_null() && routes_len != steps {
            return Err(fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!("routes_len is {routes_len}, expected N = {steps}"),
            ));
        }
        Ok(Self {
            actions,
            actions_len,
            routes,
            routes_len,
        })
    }
}

/// Runs one chunk on `observation` and writes the checked outputs (only on success).
unsafe fn run_chunk(
    p: &mut Policy,
    observation: &Observation,
    noise: *const f32,
    noise_len: usize,
    seed: u64,
    patcher: *mut fp_patcher,
    out: ChunkOut,
) -> Result<(), fp_status> {
    let noise = if noise.is_null() {
        Noise::Seed(seed)
    } else {
        Noise::Given(unsafe { std::slice::from_raw_parts(noise, noise_len) })
    };
    let mut patcher = match unsafe { patcher.as_ref() } {
        Some(handle) => Some(handle.patcher.enter()?),
        None => None,
    };
    let chunk = p
        .infer(observation, noise, patcher.as_deref_mut())
        .map_err(|e| fail(policy_status(&e), e))?;
    unsafe { std::slice::from_raw_parts_mut(out.actions, out.actions_len) }
        .copy_from_slice(&chunk.actions);
    if !out.routes.is_null() {
        unsafe { std::slice::from_raw_parts_mut(out.routes, out.routes_len) }
            .copy_from_slice(&chunk.routes);
    }
    Ok(())
}
