//! One test body, two surfaces (tract's pattern: one test module, run through the Rust
//! API and through its C proxy): the golden and policy checks are written once against
//! [`Surface`] and run through the Rust API ([`RustApi`]) and through the C ABI
//! ([`CAbi`]: the `extern "C"` functions of `failpatch::ffi`, called as a C host calls
//! them, with raw pointers, status codes, `struct_size` and `fp_last_error()`).
//! `#[path]`-included by `golden.rs` and `policy.rs`.

#![allow(dead_code)] // each includer uses half of it

use failpatch::backend::BackendKind;
use failpatch::ffi::*;
use failpatch::kernels::Kernel;
use failpatch::policy::{Observation, Policy, TensorData};
use failpatch::{Patcher, PatcherOptions, Reb, RouteMode};
use std::ffi::{CStr, CString};
use std::path::Path;
use std::sync::Arc;

/// What one patch returned.
pub struct PatchOut {
    pub route: u32,
    /// `p_0..p_K`.
    pub probs: Vec<f32>,
    /// `Z'`, `[rows, d]`.
    pub patched: Vec<f32>,
    /// `v`, `[rows, A]` (empty without action_proj).
    pub action: Vec<f32>,
    /// Rows whose `dZ` the norm guard clamped (the C ABI does not report it: `None`).
    pub clamped_rows: Option<usize>,
}

/// What one chunk returned.
pub struct ChunkOut {
    /// `[H, robot dims]`.
    pub actions: Vec<f32>,
    /// One route per denoising step.
    pub routes: Vec<u32>,
}

/// A way into libfailpatch; errors are messages (a status and `fp_last_error()` for C).
pub trait Surface {
    /// For assertion messages.
    fn name(&self) -> String;
    /// Loads `reb`, patches `rows` x `d` hidden states (Top-1) with an optional norm
    /// clamp, and returns everything the patch wrote.
    fn patch(
        &self,
        reb: &Path,
        hidden: &[f32],
        rows: usize,
        d: usize,
        max_patch_norm: Option<f32>,
    ) -> Result<PatchOut, String>;
    /// Loads the policy on `backend`, patched by `reb` when given, and infers one chunk
    /// from `observation` and `noise`.
    fn infer(
        &self,
        policy: &Path,
        backend: BackendKind,
        reb: Option<&Path>,
        observation: &Observation,
        noise: &[f32],
    ) -> Result<ChunkOut, String>;
}

/// The Rust API, with the f32 kernel `kernel`.
pub struct RustApi {
    pub kernel: Kernel,
}

impl Surface for RustApi {
    fn name(&self) -> String {
        format!("rust api ({})", self.kernel.name())
    }

    fn patch(
        &self,
        reb: &Path,
        hidden: &[f32],
        rows: usize,
        d: usize,
        max_patch_norm: Option<f32>,
    ) -> Result<PatchOut, String> {
        let mut reb = Reb::load(reb).map_err(|e| e.to_string())?;
        if !reb.set_kernel(self.kernel) {
            return Err(format!("this CPU lacks {}", self.kernel.name()));
        }
        let a = reb.dims().action_dim;
        let options = PatcherOptions {
            max_rows: rows,
            max_patch_norm,
            route_mode: RouteMode::Top1,
            ..PatcherOptions::default()
        };
        let mut patcher =
            Patcher::with_options(Arc::new(reb), options).map_err(|e| e.to_string())?;
        let mut patched = vec![f32::NAN; rows * d];
        let mut action = vec![f32::NAN; rows * a];
        let action_out = (a > 0).then_some(&mut action[..]);
        let info = patcher
            .patch(hidden, rows, d, action_out, Some(&mut patched))
            .map_err(|e| e.to_string())?;
        Ok(PatchOut {
            route: info.route,
            probs: info.probs[..info.num_routes as usize].to_vec(),
            patched,
            action,
            clamped_rows: Some(info.clamped_rows as usize),
        })
    }

    fn infer(
        &self,
        policy: &Path,
        backend: BackendKind,
        reb: Option<&Path>,
        observation: &Observation,
        noise: &[f32],
    ) -> Result<ChunkOut, String> {
        let mut policy = Policy::load(policy, backend).map_err(|e| e.to_string())?;
        let mut patcher = match reb {
            Some(r) => {
                let reb = Arc::new(Reb::load(r).map_err(|e| e.to_string())?);
                Some(
                    policy
                        .patcher(reb, PatcherOptions::default())
                        .map_err(|e| e.to_string())?,
                )
            }
            None => None,
        };
        let noise = failpatch::policy::Noise::Given(noise);
        let chunk = policy
            .infer(observation, noise, patcher.as_mut())
            .map_err(|e| e.to_string())?;
        Ok(ChunkOut {
            actions: chunk.actions,
            routes: chunk.routes,
        })
    }
}

/// The C ABI, with the kernel the library picks for this CPU.
pub struct CAbi;

/// `Err` with the status and `fp_last_error()` unless `status` is OK.
fn ok(status: fp_status, call: &str) -> Result<(), String> {
    if status == fp_status::FP_STATUS_OK {
        return Ok(());
    }
    // SAFETY: fp_last_error returns a NUL-terminated string valid until the next failure.
    let message = unsafe { CStr::from_ptr(fp_last_error()) };
    Err(format!("{call}: {status:?}: {}", message.to_string_lossy()))
}

fn c_path(path: &Path) -> CString {
    CString::new(path.to_str().expect("UTF-8 test paths")).unwrap()
}

/// Frees a C handle when dropped.
struct Owned<T>(*mut T, unsafe extern "C" fn(*mut T));

impl<T> Drop for Owned<T> {
    fn drop(&mut self) {
        // SAFETY: the handle came from the matching _load/_new and is freed once.
        unsafe { (self.1)(self.0) }
    }
}

fn load_reb(path: &Path) -> Result<Owned<fp_reb>, String> {
    let mut reb = std::ptr::null_mut();
    // SAFETY: a NUL-terminated path and a valid out pointer.
    ok(
        unsafe { fp_reb_load(c_path(path).as_ptr(), &mut reb) },
        "fp_reb_load",
    )?;
    Ok(Owned(reb, fp_reb_free))
}

impl Surface for CAbi {
    fn name(&self) -> String {
        "c abi".into()
    }

    fn patch(
        &self,
        reb: &Path,
        hidden: &[f32],
        rows: usize,
        d: usize,
        max_patch_norm: Option<f32>,
    ) -> Result<PatchOut, String> {
        let reb = load_reb(reb)?;
        let mut info = fp_reb_info {
            struct_size: std::mem::size_of::<fp_reb_info>(),
            dims: fp_reb_dims::default(),
            stored_dtype: fp_dtype::FP_DTYPE_F32,
            has_action_proj: false,
            kernel: std::ptr::null(),
            bf16_kernel: std::ptr::null(),
        };
        // SAFETY: a live REB and a versioned struct of this header's size.
        ok(unsafe { fp_reb_info(reb.0, &mut info) }, "fp_reb_info")?;
        let a = info.dims.action_dim;
        let mut options = fp_patcher_options_default();
        options.max_rows = rows;
        options.max_patch_norm = max_patch_norm.unwrap_or(0.0);
        let mut patcher = std::ptr::null_mut();
        // SAFETY: live REB, options from the default, valid out pointer.
        ok(
            unsafe { fp_patcher_new_with_options(reb.0, &options, &mut patcher) },
            "fp_patcher_new_with_options",
        )?;
        let patcher = Owned(patcher, fp_patcher_free);
        let mut patched = vec![f32::NAN; rows * d];
        let mut action = vec![f32::NAN; rows * a];
        let mut out = fp_patch_info {
            route: u32::MAX,
            num_routes: 0,
            probs: [f32::NAN; 16],
        };
        let action_ptr = if a > 0 {
            action.as_mut_ptr()
        } else {
            std::ptr::null_mut()
        };
        // SAFETY: every buffer holds the length passed with it.
        ok(
            unsafe {
                fp_patcher_patch(
                    patcher.0,
                    hidden.as_ptr(),
                    rows,
                    d,
                    action_ptr,
                    action.len(),
                    patched.as_mut_ptr(),
                    patched.len(),
                    &mut out,
                )
            },
            "fp_patcher_patch",
        )?;
        Ok(PatchOut {
            route: out.route,
            probs: out.probs[..out.num_routes as usize].to_vec(),
            patched,
            action,
            clamped_rows: None,
        })
    }

    fn infer(
        &self,
        policy: &Path,
        backend: BackendKind,
        reb: Option<&Path>,
        observation: &Observation,
        noise: &[f32],
    ) -> Result<ChunkOut, String> {
        let mut options = fp_policy_options_default();
        options.backend = match backend {
            BackendKind::Tract => fp_backend::FP_BACKEND_TRACT as u32,
            BackendKind::Ort => fp_backend::FP_BACKEND_ORT as u32,
        };
        let mut handle = std::ptr::null_mut();
        // SAFETY: a NUL-terminated path, default options, a valid out pointer.
        ok(
            unsafe { fp_policy_load(c_path(policy).as_ptr(), &options, &mut handle) },
            "fp_policy_load",
        )?;
        let handle = Owned(handle, fp_policy_free);
        let mut dims = fp_policy_dims::default();
        // SAFETY: a live policy and a valid out pointer.
        ok(
            unsafe { fp_policy_dims(handle.0, &mut dims) },
            "fp_policy_dims",
        )?;
        let patcher = match reb {
            Some(r) => {
                let reb = load_reb(r)?;
                let mut p = std::ptr::null_mut();
                // SAFETY: a live REB and a valid out pointer.
                ok(
                    unsafe { fp_patcher_new(reb.0, dims.horizon, &mut p) },
                    "fp_patcher_new",
                )?;
                Some(Owned(p, fp_patcher_free))
            }
            None => None,
        };
        // The observation as C tensors borrowing its buffers.
        let names: Vec<CString> = observation
            .tensors
            .iter()
            .map(|t| CString::new(t.name.as_str()).unwrap())
            .collect();
        let shapes: Vec<Vec<i64>> = observation
            .tensors
            .iter()
            .map(|t| t.shape.iter().map(|&s| s as i64).collect())
            .collect();
        let bools: Vec<Vec<u8>> = observation
            .tensors
            .iter()
            .map(|t| match &t.data {
                TensorData::Bool(v) => v.iter().map(|&b| b as u8).collect(),
                _ => Vec::new(),
            })
            .collect();
        let tensors: Vec<fp_tensor> = observation
            .tensors
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let (dtype, data, byte_len) = match &t.data {
                    TensorData::F32(v) => (fp_dtype::FP_DTYPE_F32, v.as_ptr().cast(), v.len() * 4),
                    TensorData::F16(v) => (fp_dtype::FP_DTYPE_F16, v.as_ptr().cast(), v.len() * 2),
                    TensorData::I64(v) => (fp_dtype::FP_DTYPE_I64, v.as_ptr().cast(), v.len() * 8),
                    TensorData::I32(v) => (fp_dtype::FP_DTYPE_I32, v.as_ptr().cast(), v.len() * 4),
                    TensorData::Bool(_) => (
                        fp_dtype::FP_DTYPE_BOOL,
                        bools[i].as_ptr().cast(),
                        bools[i].len(),
                    ),
                };
                fp_tensor {
                    name: names[i].as_ptr(),
                    dtype: dtype as u32,
                    shape: shapes[i].as_ptr(),
                    rank: shapes[i].len(),
                    data,
                    byte_len,
                }
            })
            .collect();
        let mut actions = vec![f32::NAN; dims.horizon * dims.robot_dims];
        let mut routes = vec![u32::MAX; dims.num_steps];
        let patcher_ptr = patcher.as_ref().map_or(std::ptr::null_mut(), |p| p.0);
        // SAFETY: the tensors borrow live buffers of their stated sizes; every output
        // holds the length passed with it.
        ok(
            unsafe {
                fp_policy_infer(
                    handle.0,
                    tensors.as_ptr(),
                    tensors.len(),
                    noise.as_ptr(),
                    noise.len(),
                    0,
                    patcher_ptr,
                    actions.as_mut_ptr(),
                    actions.len(),
                    routes.as_mut_ptr(),
                    routes.len(),
                )
            },
            "fp_policy_infer",
        )?;
        Ok(ChunkOut { actions, routes })
    }
}
