//! The ONNX Runtime policy backend of failpatch built as a plugin (contract 5), so that an
//! application can run a policy on ort without linking ort into `libfailpatch`.
//!
//! The config string is the policy directory (contract 2). The instance loads the export
//! and wraps [`failpatch::backend::ort::OrtBackend`]; the ONNX Runtime library is found as
//! by the built-in backend (`ORT_DYLIB_PATH`, or a `.venv` with the `onnxruntime` wheel).
//! Every exported function catches panics, so none crosses the boundary.

use failpatch::backend::ort::OrtBackend;
use failpatch::backend::PolicyBackend;
use failpatch::policy::{InputTensor, Observation, PolicyExport, TensorData};
use failpatch_plugin_abi as abi;
use std::ffi::{c_char, c_void, CStr};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

/// One plugin instance: the backend and a reusable copy of the observation.
struct Instance {
    backend: OrtBackend,
    /// The last observation received, its buffers reused from call to call.
    observation: Observation,
    /// Whether the step graph takes the observation (the export has no prefix).
    step_takes_observation: bool,
    desc: (usize, usize, usize),
}

/// Runs `body`, turning an error or a panic into a status and a message in `err`.
fn guard(err: *mut c_char, err_len: usize, body: impl FnOnce() -> Result<(), String>) -> i32 {
    let outcome = catch_unwind(AssertUnwindSafe(body));
    let message = match outcome {
        Ok(Ok(())) => return abi::FP_PLUGIN_OK,
        Ok(Err(message)) => message,
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown payload".into());
            format!("panic in failpatch-ort-plugin (a bug): {what}")
        }
    };
    // SAFETY: the host passes an `err_len`-byte buffer (or NULL).
    unsafe { abi::write_message(err, err_len, &message) };
    abi::FP_PLUGIN_ERROR
}

/// Copies the host's descriptors into `observation`, reusing its buffers.
///
/// # Safety
/// `inputs` points to `n` valid descriptors (or `n` is 0).
unsafe fn fill(
    observation: &mut Observation,
    inputs: *const abi::fp_plugin_tensor,
    n: usize,
) -> Result<(), String> {
    if n == 0 {
        return Ok(());
    }
    if inputs.is_null() {
        return Err("inputs is NULL with num_inputs > 0".into());
    }
    // SAFETY: the caller guarantees n descriptors.
    let inputs = unsafe { std::slice::from_raw_parts(inputs, n) };
    for t in inputs {
        if t.name.is_null() || (t.rank > 0 && t.shape.is_null()) {
            return Err("a tensor descriptor has a NULL name or shape".into());
        }
        // SAFETY: names are NUL-terminated and shapes hold `rank` values (ABI).
        let name = unsafe { CStr::from_ptr(t.name) }
            .to_str()
            .map_err(|_| "a tensor name is not UTF-8".to_string())?;
        let shape: Vec<usize> = if t.rank == 0 {
            Vec::new()
        } else {
            unsafe { std::slice::from_raw_parts(t.shape, t.rank) }
                .iter()
                .map(|&d| usize::try_from(d).map_err(|_| format!("`{name}` has dimension {d}")))
                .collect::<Result<_, _>>()?
        };
        let count: usize = shape.iter().product();
        let elem = match t.dtype {
            abi::FP_PLUGIN_DTYPE_F32 | abi::FP_PLUGIN_DTYPE_I32 => 4,
            abi::FP_PLUGIN_DTYPE_F16 => 2,
            abi::FP_PLUGIN_DTYPE_I64 => 8,
            abi::FP_PLUGIN_DTYPE_BOOL => 1,
            other => return Err(format!("`{name}` has unknown dtype {other}")),
        };
        if t.byte_len != count * elem || (t.byte_len > 0 && t.data.is_null()) {
            return Err(format!(
                "`{name}`: byte_len {} disagrees with shape {shape:?} ({} bytes per element)",
                t.byte_len, elem
            ));
        }
        let bytes: &[u8] = if t.byte_len == 0 {
            &[]
        } else {
            // SAFETY: `data` holds `byte_len` bytes (ABI); read as bytes, so alignment
            // does not matter.
            unsafe { std::slice::from_raw_parts(t.data.cast::<u8>(), t.byte_len) }
        };
        let slot = match observation.tensors.iter().position(|x| x.name == name) {
            Some(i) => &mut observation.tensors[i],
            None => {
                observation.tensors.push(InputTensor {
                    name: name.to_string(),
                    shape: Vec::new(),
                    data: TensorData::F32(Vec::new()),
                });
                observation.tensors.last_mut().expect("just pushed")
            }
        };
        slot.shape.clear();
        slot.shape.extend_from_slice(&shape);
        fn refill<T>(
            data: &mut TensorData,
            make: fn(Vec<T>) -> TensorData,
            take: fn(&mut TensorData) -> Option<&mut Vec<T>>,
            values: impl Iterator<Item = T>,
        ) {
            if take(data).is_none() {
                *data = make(Vec::new());
            }
            let v = take(data).expect("just set to this dtype");
            v.clear();
            v.extend(values);
        }
        let data = &mut slot.data;
        match t.dtype {
            abi::FP_PLUGIN_DTYPE_F32 => refill(
                data,
                TensorData::F32,
                |d| match d {
                    TensorData::F32(v) => Some(v),
                    _ => None,
                },
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]])),
            ),
            abi::FP_PLUGIN_DTYPE_I32 => refill(
                data,
                TensorData::I32,
                |d| match d {
                    TensorData::I32(v) => Some(v),
                    _ => None,
                },
                bytes
                    .chunks_exact(4)
                    .map(|b| i32::from_ne_bytes([b[0], b[1], b[2], b[3]])),
            ),
            abi::FP_PLUGIN_DTYPE_F16 => refill(
                data,
                TensorData::F16,
                |d| match d {
                    TensorData::F16(v) => Some(v),
                    _ => None,
                },
                bytes
                    .chunks_exact(2)
                    .map(|b| u16::from_ne_bytes([b[0], b[1]])),
            ),
            abi::FP_PLUGIN_DTYPE_I64 => refill(
                data,
                TensorData::I64,
                |d| match d {
                    TensorData::I64(v) => Some(v),
                    _ => None,
                },
                bytes
                    .chunks_exact(8)
                    .map(|b| i64::from_ne_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])),
            ),
            _ => refill(
                data,
                TensorData::Bool,
                |d| match d {
                    TensorData::Bool(v) => Some(v),
                    _ => None,
                },
                bytes.iter().map(|&b| b != 0),
            ),
        }
    }
    Ok(())
}

unsafe extern "C" fn create(
    config: *const c_char,
    out: *mut *mut c_void,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guard(err, err_len, || {
        if config.is_null() || out.is_null() {
            return Err("create: NULL config or out".into());
        }
        // SAFETY: the host passes a NUL-terminated config string.
        let dir = unsafe { CStr::from_ptr(config) }
            .to_str()
            .map_err(|_| "the config (a policy directory) is not UTF-8".to_string())?;
        if dir.is_empty() {
            return Err("the config must be the policy directory".into());
        }
        let export = PolicyExport::load(Path::new(dir)).map_err(|e| e.to_string())?;
        let backend = OrtBackend::new(&export.spec).map_err(|e| e.to_string())?;
        let spec = &export.spec;
        let instance = Box::new(Instance {
            backend,
            observation: Observation::default(),
            step_takes_observation: spec.prefix.is_none(),
            desc: (spec.horizon, spec.action_dim, spec.hidden_dim),
        });
        // SAFETY: `out` is valid for a write (checked non-NULL).
        unsafe { *out = Box::into_raw(instance).cast() };
        Ok(())
    })
}

unsafe extern "C" fn destroy(instance: *mut c_void) {
    if instance.is_null() {
        return;
    }
    let _ = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: `instance` came from `create` and is destroyed once (ABI).
        drop(unsafe { Box::from_raw(instance.cast::<Instance>()) })
    }));
}

unsafe extern "C" fn describe(
    instance: *mut c_void,
    out: *mut abi::fp_plugin_desc,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guard(err, err_len, || {
        if instance.is_null() || out.is_null() {
            return Err("describe: NULL instance or out".into());
        }
        // SAFETY: a live instance from `create`, used by one thread at a time (ABI).
        let instance = unsafe { &*instance.cast::<Instance>() };
        // SAFETY: `out` is a valid fp_plugin_desc whose struct_size the host set.
        let out = unsafe { &mut *out };
        if out.struct_size < std::mem::size_of::<abi::fp_plugin_desc>() {
            return Err("fp_plugin_desc is smaller than version 1.0's".into());
        }
        (out.horizon, out.action_dim, out.hidden_dim) = instance.desc;
        Ok(())
    })
}

unsafe extern "C" fn run_prefix(
    instance: *mut c_void,
    inputs: *const abi::fp_plugin_tensor,
    num_inputs: usize,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guard(err, err_len, || {
        if instance.is_null() {
            return Err("run_prefix: NULL instance".into());
        }
        // SAFETY: a live instance, one thread at a time (ABI).
        let instance = unsafe { &mut *instance.cast::<Instance>() };
        // SAFETY: the host passes `num_inputs` valid descriptors.
        unsafe { fill(&mut instance.observation, inputs, num_inputs) }?;
        instance
            .backend
            .run_prefix(&instance.observation)
            .map_err(|e| e.to_string())
    })
}

#[allow(clippy::too_many_arguments)]
unsafe extern "C" fn run_step(
    instance: *mut c_void,
    inputs: *const abi::fp_plugin_tensor,
    num_inputs: usize,
    x_t: *const f32,
    x_len: usize,
    timestep: f32,
    hidden_out: *mut f32,
    hidden_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> i32 {
    guard(err, err_len, || {
        if instance.is_null() || x_t.is_null() || hidden_out.is_null() {
            return Err("run_step: NULL instance, x_t or hidden_out".into());
        }
        // SAFETY: a live instance, one thread at a time (ABI).
        let instance = unsafe { &mut *instance.cast::<Instance>() };
        if instance.step_takes_observation {
            // SAFETY: the host passes `num_inputs` valid descriptors.
            unsafe { fill(&mut instance.observation, inputs, num_inputs) }?;
        }
        // SAFETY: the host passes buffers of exactly these lengths.
        let x_t = unsafe { std::slice::from_raw_parts(x_t, x_len) };
        let hidden = unsafe { std::slice::from_raw_parts_mut(hidden_out, hidden_len) };
        instance
            .backend
            .run_step(&instance.observation, x_t, timestep, hidden)
            .map_err(|e| e.to_string())
    })
}

/// The plugin's entry (contract 5).
#[allow(non_upper_case_globals)]
#[no_mangle]
pub static fp_plugin_entry_v1: abi::fp_plugin_entry = abi::fp_plugin_entry {
    abi_major: abi::FP_PLUGIN_ABI_MAJOR,
    abi_minor: abi::FP_PLUGIN_ABI_MINOR,
    struct_size: abi::FP_PLUGIN_ENTRY_V1_SIZE,
    name: c"failpatch-ort".as_ptr(),
    create: Some(create),
    destroy: Some(destroy),
    describe: Some(describe),
    run_prefix: Some(run_prefix),
    run_step: Some(run_step),
};
