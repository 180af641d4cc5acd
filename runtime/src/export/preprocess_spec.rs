//! The `preprocess` section of a version-2 manifest: how raw robot inputs (camera frames,
//! joint state, a task string) become the observation tensors (contract 2, "Raw
//! observations"). Parsing only; [`crate::preprocess`] implements it.
//!
//! ```json
//! "preprocess": {
//!   "images": [ {"key": "observation.images.base_0_rgb", "tensor": "image_0",
//!                "mask": "image_0_mask", "height": 224, "width": 224, "resize": "lerobot_pad",
//!                "optional": false} ],
//!   "state": { "key": "observation.state", "dim": 14, "q01": [...], "q99": [...],
//!              "pad_to": 32, "bins": 256, "tensor": null },
//!   "prompt": { "template": "Task: {task}, State: {state};\nAction: " },
//!   "tokenizer": { "file": "tokenizer.json", "max_length": 200, "pad_id": 0,
//!                  "padding_side": "right", "tokens": "lang_tokens", "mask": "lang_mask" } }
//! ```

use super::manifest::{invalid, missing, ElemType, InputSpec, ManifestError};
use crate::limits::{MAX_DIM, MAX_IMAGE_PIXELS};
use serde_json::Value;

/// How a camera frame is brought to the model's size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResizeMode {
    /// LeRobot 0.4.4's pi0.5 path: `u8 / 255`, `resize_with_pad_torch` (bilinear,
    /// `align_corners=False`, no antialias, aspect kept, centred, padded with -1.0
    /// before scaling), then `x * 2 - 1`. Frames already at the size skip the resize.
    LerobotPad,
}

/// One camera.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageSpec {
    /// The camera's name as the robot (and LeRobot) calls it.
    pub key: String,
    /// The f32 `[1,3,height,width]` observation tensor it fills.
    pub tensor: String,
    /// The bool `[1]` observation tensor that says whether the camera was given.
    pub mask: Option<String>,
    /// Model image height.
    pub height: usize,
    /// Model image width.
    pub width: usize,
    /// The resize rule.
    pub resize: ResizeMode,
    /// A missing optional camera becomes an image of -1 with a false mask (LeRobot's
    /// rule for absent cameras); a missing required one is an error.
    pub optional: bool,
}

/// The robot state: quantile normalisation, padding, and where it goes.
#[derive(Clone, Debug, PartialEq)]
pub struct StateSpec {
    /// The state's name.
    pub key: String,
    /// Values the robot gives.
    pub dim: usize,
    /// Quantile q01 per state dimension (`dim` values).
    pub q01: Vec<f32>,
    /// Quantile q99 per state dimension.
    pub q99: Vec<f32>,
    /// Divisor used where q99 == q01 (LeRobot's `NormalizerProcessorStep` eps).
    pub eps: f32,
    /// Zero-padded to this many values after normalisation.
    pub pad_to: usize,
    /// Discretisation bins for the prompt (pi0.5: 256); None = not in the prompt.
    pub bins: Option<usize>,
    /// An f32 `[1,pad_to]` observation tensor for the normalised state (pi0, SmolVLA).
    pub tensor: Option<String>,
}

/// Padding side of the token sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PaddingSide {
    /// Tokens first, then padding (LeRobot's pi0.5).
    Right,
    /// Padding first.
    Left,
}

/// The tokenizer and the language tensors.
#[derive(Clone, Debug, PartialEq)]
pub struct TokenizerSpec {
    /// A Hugging Face `tokenizer.json` in the policy directory.
    pub file: String,
    /// Tokens per prompt after padding; a longer prompt is an error.
    pub max_length: usize,
    /// The padding token's id.
    pub pad_id: i64,
    /// Where padding goes.
    pub padding_side: PaddingSide,
    /// The i64 `[1,max_length]` token tensor.
    pub tokens: String,
    /// The bool `[1,max_length]` attention-mask tensor.
    pub mask: String,
}

/// The whole preprocessing stage.
#[derive(Clone, Debug, PartialEq)]
pub struct PreprocessSpec {
    /// Cameras, in the model's order.
    pub images: Vec<ImageSpec>,
    /// The robot state, if the model takes one.
    pub state: Option<StateSpec>,
    /// The prompt template: `{task}` is the cleaned task, `{state}` the state bins.
    pub prompt_template: String,
    /// The tokenizer.
    pub tokenizer: TokenizerSpec,
}

fn get<'a>(json: &'a Value, parent: &str, key: &str) -> Result<&'a Value, ManifestError> {
    json.get(key)
        .filter(|v| !v.is_null())
        .ok_or_else(|| missing(&format!("{parent}.{key}")))
}

fn string(json: &Value, parent: &str, key: &str) -> Result<String, ManifestError> {
    match get(json, parent, key)? {
        Value::String(s) if !s.is_empty() => Ok(s.clone()),
        other => Err(invalid(
            &format!("{parent}.{key}"),
            format!("expected a non-empty string, found {other}"),
        )),
    }
}

fn opt_string(json: &Value, parent: &str, key: &str) -> Result<Option<String>, ManifestError> {
    match json.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(_) => string(json, parent, key).map(Some),
    }
}

/// A positive integer of at most `cap` (the documented limits of [`crate::limits`]).
fn count(json: &Value, parent: &str, key: &str, cap: usize) -> Result<usize, ManifestError> {
    let v = get(json, parent, key)?;
    let name = format!("{parent}.{key}");
    let n = v
        .as_u64()
        .filter(|&n| n > 0)
        .ok_or_else(|| invalid(&name, format!("expected a positive integer, found {v}")))?;
    usize::try_from(n)
        .ok()
        .filter(|&n| n <= cap)
        .ok_or_else(|| invalid(&name, format!("{n} is larger than the limit of {cap}")))
}

fn floats(json: &Value, parent: &str, key: &str, len: usize) -> Result<Vec<f32>, ManifestError> {
    let name = format!("{parent}.{key}");
    let list = get(json, parent, key)?
        .as_array()
        .ok_or_else(|| invalid(&name, "expected a list of numbers"))?;
    let values = list
        .iter()
        .map(|v| v.as_f64().map(|x| x as f32).filter(|x| x.is_finite()))
        .collect::<Option<Vec<f32>>>()
        .ok_or_else(|| invalid(&name, "expected finite numbers"))?;
    if values.len() != len {
        return Err(invalid(
            &name,
            format!("holds {} values, expected {len}", values.len()),
        ));
    }
    Ok(values)
}

/// Checks that the observation declares `name` with `shape` and `dtype`.
fn declared(
    observation: &[InputSpec],
    key: &str,
    name: &str,
    shape: &[usize],
    dtype: ElemType,
) -> Result<(), ManifestError> {
    match observation.iter().find(|s| s.name == name) {
        Some(s) if s.shape == shape && s.dtype == dtype => Ok(()),
        Some(s) => Err(invalid(
            key,
            format!(
                "`{name}` is {} {:?} in `observation`, preprocessing writes {} {shape:?}",
                s.dtype.name(),
                s.shape,
                dtype.name()
            ),
        )),
        None => Err(invalid(
            key,
            format!("`{name}` is not an `observation` tensor"),
        )),
    }
}

impl PreprocessSpec {
    /// Parses `preprocess` and checks every tensor it fills against `observation`; every
    /// observation tensor must be filled by it.
    pub fn from_json(json: &Value, observation: &[InputSpec]) -> Result<Self, ManifestError> {
        const P: &str = "preprocess";
        if !json.is_object() {
            return Err(invalid(P, "expected an object"));
        }
        let mut filled: Vec<&str> = Vec::new();

        let list = get(json, P, "images")?
            .as_array()
            .ok_or_else(|| invalid("preprocess.images", "expected a list of cameras"))?;
        let mut images = Vec::with_capacity(list.len());
        for (i, cam) in list.iter().enumerate() {
            let at = format!("preprocess.images[{i}]");
            let resize = match string(cam, &at, "resize")?.as_str() {
                "lerobot_pad" => ResizeMode::LerobotPad,
                other => {
                    return Err(invalid(
                        &format!("{at}.resize"),
                        format!("expected \"lerobot_pad\", found \"{other}\""),
                    ))
                }
            };
            let optional = match cam.get("optional") {
                None | Some(Value::Null) => false,
                Some(Value::Bool(b)) => *b,
                Some(other) => {
                    return Err(invalid(
                        &format!("{at}.optional"),
                        format!("expected true or false, found {other}"),
                    ))
                }
            };
            let image = ImageSpec {
                key: string(cam, &at, "key")?,
                tensor: string(cam, &at, "tensor")?,
                mask: opt_string(cam, &at, "mask")?,
                height: count(cam, &at, "height", MAX_IMAGE_PIXELS)?,
                width: count(cam, &at, "width", MAX_IMAGE_PIXELS)?,
                resize,
                optional,
            };
            if image
                .height
                .checked_mul(image.width)
                .is_none_or(|n| n > MAX_IMAGE_PIXELS)
            {
                return Err(invalid(
                    &format!("{at}.height"),
                    format!(
                        "{}x{} is more than the limit of {MAX_IMAGE_PIXELS} pixels",
                        image.height, image.width
                    ),
                ));
            }
            if images.iter().any(|c: &ImageSpec| c.key == image.key) {
                return Err(invalid(
                    &format!("{at}.key"),
                    format!("camera `{}` is listed twice", image.key),
                ));
            }
            declared(
                observation,
                &format!("{at}.tensor"),
                &image.tensor,
                &[1, 3, image.height, image.width],
                ElemType::F32,
            )?;
            if let Some(mask) = &image.mask {
                declared(
                    observation,
                    &format!("{at}.mask"),
                    mask,
                    &[1],
                    ElemType::Bool,
                )?;
            }
            images.push(image);
        }
        if images.is_empty() {
            return Err(invalid(
                "preprocess.images",
                "must list at least one camera",
            ));
        }
        if images.iter().all(|c| c.optional) {
            return Err(invalid(
                "preprocess.images",
                "at least one camera must be required (LeRobot refuses a batch without images)",
            ));
        }
        for c in &images {
            filled.push(&c.tensor);
            filled.extend(c.mask.as_deref());
        }

        let state = match json.get("state") {
            None | Some(Value::Null) => None,
            Some(s) => {
                let at = "preprocess.state";
                let dim = count(s, at, "dim", MAX_DIM)?;
                let pad_to = match s.get("pad_to") {
                    None | Some(Value::Null) => dim,
                    Some(_) => count(s, at, "pad_to", MAX_DIM)?,
                };
                if pad_to < dim {
                    return Err(invalid(
                        "preprocess.state.pad_to",
                        format!("{pad_to} is smaller than dim {dim}"),
                    ));
                }
                let bins = match s.get("bins") {
                    None | Some(Value::Null) => None,
                    Some(_) => Some(count(s, at, "bins", MAX_DIM)?),
                };
                let eps = match s.get("eps") {
                    None | Some(Value::Null) => 1e-8,
                    Some(v) => v
                        .as_f64()
                        .map(|x| x as f32)
                        .filter(|x| x.is_finite() && *x > 0.0)
                        .ok_or_else(|| {
                            invalid("preprocess.state.eps", "expected a positive number")
                        })?,
                };
                let tensor = opt_string(s, at, "tensor")?;
                if let Some(name) = &tensor {
                    declared(
                        observation,
                        "preprocess.state.tensor",
                        name,
                        &[1, pad_to],
                        ElemType::F32,
                    )?;
                }
                Some(StateSpec {
                    key: string(s, at, "key")?,
                    dim,
                    q01: floats(s, at, "q01", dim)?,
                    q99: floats(s, at, "q99", dim)?,
                    eps,
                    pad_to,
                    bins,
                    tensor,
                })
            }
        };
        if let Some(name) = state.as_ref().and_then(|s| s.tensor.as_deref()) {
            filled.push(name);
        }

        let prompt = get(json, P, "prompt")?;
        let prompt_template = string(prompt, "preprocess.prompt", "template")?;
        if !prompt_template.contains("{task}") {
            return Err(invalid("preprocess.prompt.template", "must contain {task}"));
        }
        let wants_state = prompt_template.contains("{state}");
        match &state {
            Some(s) if wants_state && s.bins.is_none() => {
                return Err(invalid(
                    "preprocess.state.bins",
                    "the prompt template has {state}, so the state needs `bins`",
                ))
            }
            None if wants_state => {
                return Err(invalid(
                    "preprocess.prompt.template",
                    "has {state} but there is no `preprocess.state`",
                ))
            }
            _ => {}
        }

        let t = get(json, P, "tokenizer")?;
        let at = "preprocess.tokenizer";
        let pad_id = get(t, at, "pad_id")?;
        let pad_id = pad_id
            .as_i64()
            .filter(|&p| p >= 0)
            .ok_or_else(|| invalid("preprocess.tokenizer.pad_id", "expected a token id"))?;
        let padding_side = match t.get("padding_side").and_then(Value::as_str) {
            None | Some("right") => PaddingSide::Right,
            Some("left") => PaddingSide::Left,
            Some(other) => {
                return Err(invalid(
                    "preprocess.tokenizer.padding_side",
                    format!("expected \"right\" or \"left\", found \"{other}\""),
                ))
            }
        };
        let tokenizer = TokenizerSpec {
            file: string(t, at, "file")?,
            max_length: count(t, at, "max_length", MAX_DIM)?,
            pad_id,
            padding_side,
            tokens: string(t, at, "tokens")?,
            mask: string(t, at, "mask")?,
        };
        let n = tokenizer.max_length;
        declared(
            observation,
            "preprocess.tokenizer.tokens",
            &tokenizer.tokens,
            &[1, n],
            ElemType::I64,
        )?;
        declared(
            observation,
            "preprocess.tokenizer.mask",
            &tokenizer.mask,
            &[1, n],
            ElemType::Bool,
        )?;
        filled.push(&tokenizer.tokens);
        filled.push(&tokenizer.mask);

        for spec in observation {
            let times = filled.iter().filter(|&&f| f == spec.name).count();
            if times != 1 {
                return Err(invalid(
                    P,
                    format!(
                        "observation tensor `{}` is filled {times} times by preprocessing, expected once",
                        spec.name
                    ),
                ));
            }
        }
        Ok(Self {
            images,
            state,
            prompt_template,
            tokenizer,
        })
    }
}
