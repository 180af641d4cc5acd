//! Raw robot inputs to observation tensors: the `preprocess` stage a version-2 manifest
//! declares (contract 2, "Raw observations"). Camera frames (uint8 HWC, any size), the
//! joint state and the task string go in; the tensors `observation` names come out,
//! exactly as LeRobot 0.4.4's processors and `PI05Policy._preprocess_images` make them.
//! Below [`crate::policy`] (which runs the graphs) and above [`crate::export`] (the spec).

pub mod image;
pub mod prompt;

use crate::export::{
    ImageSpec, InputSpec, InputTensor, Manifest, Observation, PaddingSide, PreprocessSpec,
    TensorData,
};
use std::path::{Path, PathBuf};

/// One camera frame: uint8, height x width x channels, row-major (HWC).
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    /// The camera's name (the manifest's `preprocess.images[].key`).
    pub camera: &'a str,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Channels (3: RGB).
    pub channels: usize,
    /// `height * width * channels` bytes.
    pub data: &'a [u8],
}

/// What a robot has at one control tick.
#[derive(Clone, Copy, Debug, Default)]
pub struct RawObservation<'a> {
    /// Camera frames, by camera name, in any order.
    pub frames: &'a [Frame<'a>],
    /// The joint state, in robot units (`preprocess.state.dim` values).
    pub state: Option<&'a [f32]>,
    /// The task instruction.
    pub task: &'a str,
}

/// Why raw inputs could not become an observation; each names the input.
#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    /// The manifest has no `preprocess` section (version 1, or tensors only).
    #[error("the policy's manifest declares no `preprocess` stage: it takes observation tensors")]
    NotDeclared,
    /// The tokenizer file is missing or malformed.
    #[error("tokenizer {path}: {reason}")]
    Tokenizer {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// A required camera was not given.
    #[error("camera `{camera}` is missing (the policy needs it)")]
    MissingCamera {
        /// The camera.
        camera: String,
    },
    /// A frame names a camera the policy does not have, or a camera twice.
    #[error("camera `{camera}`: {reason}")]
    UnknownCamera {
        /// The camera.
        camera: String,
        /// Unknown, or given twice.
        reason: &'static str,
    },
    /// A frame's size or channel count is wrong.
    #[error("camera `{camera}`: {reason}")]
    BadFrame {
        /// The camera.
        camera: String,
        /// What is wrong.
        reason: String,
    },
    /// The state is absent, of the wrong length, or not finite.
    #[error("state: {reason}")]
    BadState {
        /// What is wrong.
        reason: String,
    },
    /// A state value is NaN or infinite.
    #[error("state: `{key}`[{index}] is not finite")]
    NonFiniteState {
        /// The state's name.
        key: String,
        /// The first bad index.
        index: usize,
    },
    /// The task string is empty after cleaning.
    #[error("task: the instruction is empty")]
    EmptyTask,
    /// The prompt needs more tokens than the model takes (LeRobot would cut it silently).
    #[error("task: the prompt is {tokens} tokens, the policy takes at most {max_length}: shorten the instruction")]
    PromptTooLong {
        /// Tokens of the prompt.
        tokens: usize,
        /// `preprocess.tokenizer.max_length`.
        max_length: usize,
    },
    /// The buffer to fill is not shaped by this policy's manifest.
    #[error("observation buffer: tensor `{name}` is not shaped as the manifest says")]
    Buffer {
        /// The first tensor that differs.
        name: String,
    },
    /// The tokenizer failed on the prompt.
    #[error("task: the tokenizer failed: {reason}")]
    Tokenize {
        /// Its message.
        reason: String,
    },
}

/// The preprocessing stage of one policy: its spec and its loaded tokenizer.
pub struct Preprocessor {
    spec: PreprocessSpec,
    observation: Vec<InputSpec>,
    tokenizer: tokenizers::Tokenizer,
    /// Scratch: the normalised, padded state.
    state: Vec<f32>,
}

impl std::fmt::Debug for Preprocessor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Preprocessor")
            .field("spec", &self.spec)
            .finish()
    }
}

impl Preprocessor {
    /// The stage `manifest` declares, with the tokenizer read from the policy directory.
    pub fn new(dir: &Path, manifest: &Manifest) -> Result<Self, PreprocessError> {
        let spec = manifest
            .preprocess
            .clone()
            .ok_or(PreprocessError::NotDeclared)?;
        let path = dir.join(&spec.tokenizer.file);
        let tokenizer_err = |reason: String| PreprocessError::Tokenizer {
            path: path.clone(),
            reason,
        };
        // A regular file of at most MAX_TOKENIZER_BYTES (a FIFO or /dev/zero never ends).
        let bytes = crate::limits::read_file(&path, crate::limits::MAX_TOKENIZER_BYTES)
            .map_err(|e| tokenizer_err(e.to_string()))?;
        let mut tokenizer =
            tokenizers::Tokenizer::from_bytes(&bytes).map_err(|e| tokenizer_err(e.to_string()))?;
        drop(bytes);
        // Padding and truncation are ours (LeRobot pads with the tokenizer's pad id
        // itself): a tokenizer.json that carries its own would change the ids.
        tokenizer.with_padding(None);
        tokenizer
            .with_truncation(None)
            .map_err(|e| PreprocessError::Tokenizer {
                path,
                reason: e.to_string(),
            })?;
        let pad_to = spec.state.as_ref().map_or(0, |s| s.pad_to);
        Ok(Self {
            spec,
            observation: manifest.observation.clone(),
            tokenizer,
            state: vec![0.0; pad_to],
        })
    }

    /// The spec this stage follows.
    pub fn spec(&self) -> &PreprocessSpec {
        &self.spec
    }

    /// The prompt LeRobot would tokenise for this task and state (cleaned task, state
    /// bins); checks the state.
    pub fn prompt(&mut self, task: &str, state: Option<&[f32]>) -> Result<String, PreprocessError> {
        let task = prompt::clean_task(task);
        // Blank after cleaning ("", "\n", "_"): LeRobot would prompt with nothing.
        if task.trim().is_empty() {
            return Err(PreprocessError::EmptyTask);
        }
        let mut bins = Vec::new();
        if let Some(spec) = &self.spec.state {
            let state = state.ok_or_else(|| PreprocessError::BadState {
                reason: format!("`{}` is required ({} values)", spec.key, spec.dim),
            })?;
            if state.len() != spec.dim {
                return Err(PreprocessError::BadState {
                    reason: format!(
                        "`{}` has {} values, the policy expects {}",
                        spec.key,
                        state.len(),
                        spec.dim
                    ),
                });
            }
            if let Some(index) = state.iter().position(|x| !x.is_finite()) {
                return Err(PreprocessError::NonFiniteState {
                    key: spec.key.clone(),
                    index,
                });
            }
            prompt::normalize_state(spec, state, &mut self.state);
            if let Some(n) = spec.bins {
                bins = self
                    .state
                    .iter()
                    .map(|&x| prompt::discretize(x, n))
                    .collect();
            }
        } else if state.is_some() {
            return Err(PreprocessError::BadState {
                reason: "the policy takes no state".into(),
            });
        }
        Ok(prompt::render(&self.spec.prompt_template, &task, &bins))
    }

    /// Fills `out` (shaped by [`Observation::zeros`] of the manifest's observation) from
    /// raw inputs. On error `out` may be partly written: callers keep their last good
    /// observation elsewhere (the controller does).
    pub fn fill(
        &mut self,
        raw: &RawObservation<'_>,
        out: &mut Observation,
    ) -> Result<(), PreprocessError> {
        for spec in &self.observation {
            let ok = out.get(&spec.name).is_some_and(|t| {
                t.shape == spec.shape && t.data.dtype() == spec.dtype && t.data.len() == spec.len()
            });
            if !ok {
                return Err(PreprocessError::Buffer {
                    name: spec.name.clone(),
                });
            }
        }
        for f in raw.frames {
            let known = self.spec.images.iter().any(|c| c.key == f.camera);
            if !known {
                return Err(PreprocessError::UnknownCamera {
                    camera: f.camera.to_string(),
                    reason: "the policy has no such camera",
                });
            }
            if raw.frames.iter().filter(|g| g.camera == f.camera).count() > 1 {
                return Err(PreprocessError::UnknownCamera {
                    camera: f.camera.to_string(),
                    reason: "given twice",
                });
            }
        }
        let prompt = self.prompt(raw.task, raw.state)?;
        let spec = &self.spec;
        for cam in &spec.images {
            let frame = raw.frames.iter().find(|f| f.camera == cam.key);
            fill_image(cam, frame, out)?;
        }
        if let Some(s) = &spec.state {
            if let Some(name) = &s.tensor {
                tensor_f32(out, name).copy_from_slice(&self.state);
            }
        }

        let t = &spec.tokenizer;
        let encoding = self.tokenizer.encode(prompt.as_str(), true).map_err(|e| {
            PreprocessError::Tokenize {
                reason: e.to_string(),
            }
        })?;
        let ids = encoding.get_ids();
        if ids.len() > t.max_length {
            return Err(PreprocessError::PromptTooLong {
                tokens: ids.len(),
                max_length: t.max_length,
            });
        }
        let pad = t.max_length - ids.len();
        let start = match t.padding_side {
            PaddingSide::Right => 0,
            PaddingSide::Left => pad,
        };
        let tokens = tensor_i64(out, &t.tokens);
        tokens.fill(t.pad_id);
        for (slot, &id) in tokens[start..].iter_mut().zip(ids) {
            *slot = id as i64;
        }
        let mask = tensor_bool(out, &t.mask);
        mask.fill(false);
        mask[start..start + ids.len()].fill(true);
        Ok(())
    }

    /// A new observation from raw inputs.
    pub fn observation(
        &mut self,
        raw: &RawObservation<'_>,
    ) -> Result<Observation, PreprocessError> {
        let mut out = Observation::zeros(&self.observation);
        self.fill(raw, &mut out)?;
        Ok(out)
    }
}

fn fill_image(
    cam: &ImageSpec,
    frame: Option<&Frame<'_>>,
    out: &mut Observation,
) -> Result<(), PreprocessError> {
    let bad = |reason: String| PreprocessError::BadFrame {
        camera: cam.key.clone(),
        reason,
    };
    let present = match frame {
        None if !cam.optional => {
            return Err(PreprocessError::MissingCamera {
                camera: cam.key.clone(),
            })
        }
        None => {
            // LeRobot: `torch.ones_like(img) * -1` and a false mask.
            tensor_f32(out, &cam.tensor).fill(-1.0);
            false
        }
        Some(f) => {
            if f.channels != 3 {
                return Err(bad(format!("{} channels, expected 3 (RGB)", f.channels)));
            }
            if f.height == 0 || f.width == 0 {
                return Err(bad(format!("empty frame {}x{}", f.height, f.width)));
            }
            let pixels = f.height.checked_mul(f.width);
            if pixels.is_none_or(|p| p > crate::limits::MAX_IMAGE_PIXELS) {
                return Err(bad(format!(
                    "{}x{} is more than the limit of {} pixels",
                    f.height,
                    f.width,
                    crate::limits::MAX_IMAGE_PIXELS
                )));
            }
            // At most 3 * MAX_IMAGE_PIXELS: no overflow.
            let expected = f.height * f.width * f.channels;
            if f.data.len() != expected {
                return Err(bad(format!(
                    "{} bytes, a {}x{}x{} frame has {expected}",
                    f.data.len(),
                    f.height,
                    f.width,
                    f.channels
                )));
            }
            let (rh, rw) = image::resized_size(f.height, f.width, cam.height, cam.width);
            if rh == 0 || rw == 0 {
                return Err(bad(format!(
                    "{}x{} is too thin to resize to {}x{}",
                    f.height, f.width, cam.height, cam.width
                )));
            }
            image::frame_to_model(
                f.data,
                f.height,
                f.width,
                cam.height,
                cam.width,
                tensor_f32(out, &cam.tensor),
            );
            true
        }
    };
    if let Some(mask) = &cam.mask {
        tensor_bool(out, mask).fill(present);
    }
    Ok(())
}

fn tensor<'a>(out: &'a mut Observation, name: &str) -> &'a mut InputTensor {
    out.tensors
        .iter_mut()
        .find(|t| t.name == name)
        .expect("the observation is shaped by the manifest the spec was checked against")
}

fn tensor_f32<'a>(out: &'a mut Observation, name: &str) -> &'a mut [f32] {
    match &mut tensor(out, name).data {
        TensorData::F32(v) => v,
        _ => unreachable!("the spec checked `{name}` is f32"),
    }
}

fn tensor_i64<'a>(out: &'a mut Observation, name: &str) -> &'a mut [i64] {
    match &mut tensor(out, name).data {
        TensorData::I64(v) => v,
        _ => unreachable!("the spec checked `{name}` is i64"),
    }
}

fn tensor_bool<'a>(out: &'a mut Observation, name: &str) -> &'a mut [bool] {
    match &mut tensor(out, name).data {
        TensorData::Bool(v) => v,
        _ => unreachable!("the spec checked `{name}` is bool"),
    }
}
