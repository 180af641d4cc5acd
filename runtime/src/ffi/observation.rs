//! Raw observations from C: a builder that holds a policy's preprocessing stage (its
//! tokenizer) and what the robot has — camera frames, the joint state, the task — and
//! turns them into the policy's observation tensors for `fp_policy_infer_raw` and
//! `fp_controller_push_raw_observation`.

use super::{c_str, checked, fail, fp_status, free_handle, give, need_mut};
use crate::export::{ElemType, Manifest, ManifestError, Observation};
use crate::preprocess::{Frame, Preprocessor, RawObservation};
use crate::status::preprocess_status;
use std::ffi::c_char;

/// One stored camera frame (HWC bytes, reused across frames of the same size).
struct StoredFrame {
    camera: String,
    height: usize,
    width: usize,
    channels: usize,
    data: Vec<u8>,
}

/// The raw inputs of one policy (opaque; one thread at a time).
pub struct fp_raw_observation {
    pre: Preprocessor,
    frames: Vec<StoredFrame>,
    state: Option<Vec<f32>>,
    task: String,
    /// Filled by `fp_policy_infer_raw`.
    pub(super) scratch: Observation,
}

impl fp_raw_observation {
    /// Runs the preprocessing stage into `out`; errors carry their status and message.
    pub(super) fn fill(&mut self, out: &mut Observation) -> Result<(), fp_status> {
        let frames: Vec<Frame<'_>> = self
            .frames
            .iter()
            .map(|f| Frame {
                camera: &f.camera,
                height: f.height,
                width: f.width,
                channels: f.channels,
                data: &f.data,
            })
            .collect();
        let raw = RawObservation {
            frames: &frames,
            state: self.state.as_deref(),
            task: &self.task,
        };
        self.pre
            .fill(&raw, out)
            .map_err(|e| fail(preprocess_status(&e), e))
    }

    /// Fills the builder's own observation.
    pub(super) fn fill_scratch(&mut self) -> Result<(), fp_status> {
        let mut scratch = std::mem::take(&mut self.scratch);
        let result = self.fill(&mut scratch);
        self.scratch = scratch;
        result
    }
}

/// A raw-observation builder for the policy in `policy_dir`, whose manifest (version 2)
/// declares a `preprocess` stage; reads its tokenizer. A policy without one is
/// `FP_STATUS_INVALID_FORMAT`.
#[no_mangle]
pub unsafe extern "C" fn fp_raw_observation_new(
    policy_dir: *const c_char,
    out: *mut *mut fp_raw_observation,
) -> fp_status {
    checked(|| {
        let out = unsafe { need_mut(out, "out") }?;
        let dir = std::path::Path::new(c_str(policy_dir, "policy_dir")?);
        let manifest = Manifest::load(dir).map_err(|e| {
            let status = match e {
                ManifestError::Io { .. } => fp_status::FP_STATUS_IO,
                _ => fp_status::FP_STATUS_INVALID_FORMAT,
            };
            fail(status, e)
        })?;
        let pre = Preprocessor::new(dir, &manifest).map_err(|e| fail(preprocess_status(&e), e))?;
        give(
            out,
            fp_raw_observation {
                pre,
                frames: Vec::new(),
                state: None,
                task: String::new(),
                scratch: Observation::zeros(&manifest.observation),
            },
        );
        Ok(())
    })
}

/// Frees a builder (NULL is a no-op).
#[no_mangle]
pub unsafe extern "C" fn fp_raw_observation_free(raw: *mut fp_raw_observation) {
    unsafe { free_handle(raw) }
}

/// Sets (copies) the frame of `camera` (a `preprocess.images[].key` of the manifest):
/// `height * width * channels` bytes, uint8, row-major HWC, RGB (`channels` 3), any size.
/// An unknown camera is `FP_STATUS_INVALID_ARGUMENT`, a wrong channel count or an empty
/// frame `FP_STATUS_SHAPE_MISMATCH`; the builder is then unchanged.
#[no_mangle]
pub unsafe extern "C" fn fp_raw_observation_set_image(
    raw: *mut fp_raw_observation,
    camera: *const c_char,
    data: *const u8,
    height: usize,
    width: usize,
    channels: usize,
) -> fp_status {
    checked(|| {
        let r = unsafe { need_mut(raw, "raw") }?;
        let camera = c_str(camera, "camera")?;
        if !r.pre.spec().images.iter().any(|c| c.key == camera) {
            let known: Vec<&str> = r.pre.spec().images.iter().map(|c| c.key.as_str()).collect();
            return Err(fail(
                fp_status::FP_STATUS_INVALID_ARGUMENT,
                format!("camera `{camera}`: the policy has no such camera (it has {known:?})"),
            ));
        }
        if channels != 3 || height == 0 || width == 0 {
            return Err(fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!("camera `{camera}`: a {height}x{width}x{channels} frame, expected H x W x 3 (RGB)"),
            ));
        }
        let len = height
            .checked_mul(width)
            .and_then(|n| n.checked_mul(channels))
            .ok_or_else(|| fail(fp_status::FP_STATUS_SHAPE_MISMATCH, "frame size overflows"))?;
        if data.is_null() {
            return Err(fail(fp_status::FP_STATUS_NULL_POINTER, "`data` is NULL"));
        }
        // SAFETY: the caller passes `height * width * channels` readable bytes.
        let bytes = unsafe { std::slice::from_raw_parts(data, len) };
        let slot = match r.frames.iter().position(|f| f.camera == camera) {
            Some(i) => &mut r.frames[i],
            None => {
                r.frames.push(StoredFrame {
                    camera: camera.to_string(),
                    height: 0,
                    width: 0,
                    channels: 0,
                    data: Vec::new(),
                });
                r.frames.last_mut().expect("just pushed")
            }
        };
        slot.data.clear();
        slot.data.extend_from_slice(bytes);
        (slot.height, slot.width, slot.channels) = (height, width, channels);
        Ok(())
    })
}

/// Forgets the frame of `camera` (an optional camera then reads as absent, as LeRobot
/// treats a missing one). Unknown or unset cameras are a no-op.
#[no_mangle]
pub unsafe extern "C" fn fp_raw_observation_clear_image(
    raw: *mut fp_raw_observation,
    camera: *const c_char,
) -> fp_status {
    checked(|| {
        let r = unsafe { need_mut(raw, "raw") }?;
        let camera = c_str(camera, "camera")?;
        r.frames.retain(|f| f.camera != camera);
        Ok(())
    })
}

/// Sets (copies) the joint state, in robot units; checked against the policy when used.
#[no_mangle]
pub unsafe extern "C" fn fp_raw_observation_set_state(
    raw: *mut fp_raw_observation,
    state: *const f32,
    len: usize,
) -> fp_status {
    checked(|| {
        let r = unsafe { need_mut(raw, "raw") }?;
        if state.is_null() && len > 0 {
            return Err(fail(fp_status::FP_STATUS_NULL_POINTER, "`state` is NULL"));
        }
        let values = if len == 0 {
            &[][..]
        } else {
            // SAFETY: the caller passes `len` readable floats.
            unsafe { std::slice::from_raw_parts(state, len) }
        };
        let stored = r.state.get_or_insert_with(Vec::new);
        stored.clear();
        stored.extend_from_slice(values);
        Ok(())
    })
}

/// Sets (copies) the task instruction (UTF-8).
#[no_mangle]
pub unsafe extern "C" fn fp_raw_observation_set_task(
    raw: *mut fp_raw_observation,
    task: *const c_char,
) -> fp_status {
    checked(|| {
        let r = unsafe { need_mut(raw, "raw") }?;
        let task = c_str(task, "task")?;
        r.task.clear();
        r.task.push_str(task);
        Ok(())
    })
}

/// The prompt the policy would tokenise for the current task and state (pi0.5: the
/// cleaned task and the state's 256 bins), NUL-terminated into `out` of `capacity`
/// bytes; `len_out` (may be NULL) gets its length without the NUL. Too small a buffer is
/// `FP_STATUS_SHAPE_MISMATCH` with `len_out` still set and `out` untouched.
#[no_mangle]
pub unsafe extern "C" fn fp_raw_observation_prompt(
    raw: *mut fp_raw_observation,
    out: *mut c_char,
    capacity: usize,
    len_out: *mut usize,
) -> fp_status {
    checked(|| {
        let r = unsafe { need_mut(raw, "raw") }?;
        let prompt = r
            .pre
            .prompt(&r.task, r.state.as_deref())
            .map_err(|e| fail(preprocess_status(&e), e))?;
        if let Some(len) = unsafe { len_out.as_mut() } {
            *len = prompt.len();
        }
        if out.is_null() {
            return Err(fail(fp_status::FP_STATUS_NULL_POINTER, "`out` is NULL"));
        }
        if prompt.len() >= capacity {
            return Err(fail(
                fp_status::FP_STATUS_SHAPE_MISMATCH,
                format!(
                    "the prompt needs {} bytes, capacity is {capacity}",
                    prompt.len() + 1
                ),
            ));
        }
        // SAFETY: `out` holds `capacity` > prompt.len() bytes.
        unsafe {
            std::ptr::copy_nonoverlapping(prompt.as_ptr(), out.cast(), prompt.len());
            *out.add(prompt.len()) = 0;
        }
        Ok(())
    })
}

/// Checks the raw inputs without running anything: `FP_STATUS_OK` when the policy would
/// accept them, else the status and message `fp_policy_infer_raw` would give.
#[no_mangle]
pub unsafe extern "C" fn fp_raw_observation_check(raw: *mut fp_raw_observation) -> fp_status {
    checked(|| unsafe { need_mut(raw, "raw") }?.fill_scratch())
}

/// One observation tensor's name, shape and dtype.
pub(super) type TensorSig<'a> = (&'a str, &'a [usize], ElemType);

/// Whether `raw` may be used with a policy whose observation tensors are `expected`
/// (compared in place: nothing is allocated).
pub(super) fn fits<'a>(
    raw: &fp_raw_observation,
    expected: impl ExactSizeIterator<Item = TensorSig<'a>>,
) -> Result<(), fp_status> {
    let ours = &raw.scratch.tensors;
    let same = ours.len() == expected.len()
        && ours.iter().zip(expected).all(|(a, (name, shape, dtype))| {
            a.name == name && a.shape == shape && a.data.dtype() == dtype
        });
    if same {
        Ok(())
    } else {
        Err(fail(
            fp_status::FP_STATUS_INVALID_ARGUMENT,
            "the raw observation was made for another policy (its observation differs)",
        ))
    }
}
