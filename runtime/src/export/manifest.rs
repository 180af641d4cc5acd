//! `policy.json`, the manifest of a frozen policy export (contract 2, `failpatch-policy`
//! versions 1 and 2; version 2 adds `norm.formula` and the raw-input `preprocess` section,
//! [`PreprocessSpec`]).
//!
//! ```json
//! { "format": "failpatch-policy", "version": 1,
//!   "horizon": 50, "action_dim": 32, "hidden_dim": 1024, "num_steps": 10, "n_exec": 25,
//!   "prefix": "prefix.onnx",            (or null: the step graph takes the observation)
//!   "step": "step.onnx",
//!   "hidden_output": "action_hidden",   (step output, or an inner tensor of an ordinary export)
//!   "action_proj": "action_proj.safetensors",   (action_proj.weight [A,d], action_proj.bias [A])
//!   "observation": { "image_0": {"shape": [1,3,224,224], "dtype": "f32"}, ... },
//!   "norm": { "q01": [...], "q99": [...] },
//!   "robot_action_dims": [0, 1, ...] }
//! ```
//! Unknown keys are ignored; a missing required key is an error naming it. `hidden_output`
//! may be omitted for an ordinary export (the runtime then finds the input of the final
//! `d -> A` MatMul/Gemm), and `action_proj` may be omitted when `W_v` is lifted from the
//! step graph. Observation dtypes: `f32`, `f16`, `i64`, `i32`, `bool`.

use super::preprocess_spec::PreprocessSpec;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The `format` value of a policy manifest.
pub const POLICY_FORMAT: &str = "failpatch-policy";

/// Element type of an observation tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ElemType {
    /// 32-bit float.
    F32,
    /// 16-bit float.
    F16,
    /// 64-bit signed integer.
    I64,
    /// 32-bit signed integer.
    I32,
    /// Boolean (one byte per element in safetensors, `BOOL`).
    Bool,
}

impl ElemType {
    /// The manifest spelling (`f32`, `f16`, `i64`, `i32`, `bool`).
    pub fn name(self) -> &'static str {
        match self {
            ElemType::F32 => "f32",
            ElemType::F16 => "f16",
            ElemType::I64 => "i64",
            ElemType::I32 => "i32",
            ElemType::Bool => "bool",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "f32" => ElemType::F32,
            "f16" => ElemType::F16,
            "i64" => ElemType::I64,
            "i32" => ElemType::I32,
            "bool" => ElemType::Bool,
            _ => return None,
        })
    }
}

/// One observation input: name, static shape and dtype.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InputSpec {
    /// Graph input name.
    pub name: String,
    /// Static shape.
    pub shape: Vec<usize>,
    /// Element type.
    pub dtype: ElemType,
}

impl InputSpec {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// How the final normalised `x` becomes robot units, per dimension `j < len(q01)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NormFormula {
    /// openpi's (version 1's): `(x + 1) / 2 * (q99 - q01 + 1e-6) + q01`.
    OpenPi,
    /// LeRobot's `UnnormalizerProcessorStep` (QUANTILES): `d = q99 - q01`, `d = eps`
    /// where `d == 0`, `(x + 1) * d / 2 + q01`.
    Lerobot {
        /// The divisor where `q99 == q01` (LeRobot's default 1e-8).
        eps: f32,
    },
}

impl NormFormula {
    /// Unnormalises one value.
    #[inline]
    pub fn apply(self, x: f32, q01: f32, q99: f32) -> f32 {
        match self {
            NormFormula::OpenPi => (x + 1.0) / 2.0 * (q99 - q01 + 1e-6) + q01,
            NormFormula::Lerobot { eps } => {
                let d = q99 - q01;
                let d = if d == 0.0 { eps } else { d };
                (x + 1.0) * d / 2.0 + q01
            }
        }
    }
}

/// The parsed manifest.
#[derive(Clone, Debug, PartialEq)]
pub struct Manifest {
    /// The manifest version (1 or 2).
    pub version: u32,
    /// H: action steps per chunk.
    pub horizon: usize,
    /// A: model action width.
    pub action_dim: usize,
    /// d: action hidden width.
    pub hidden_dim: usize,
    /// N: denoising steps per chunk.
    pub num_steps: usize,
    /// Steps executed before replanning.
    pub n_exec: usize,
    /// The prefix graph file, if any.
    pub prefix: Option<String>,
    /// The step graph file.
    pub step: String,
    /// The step output (or inner tensor) holding Z; None = find it.
    pub hidden_output: Option<String>,
    /// The frozen projection file; None = lift it from the step graph.
    pub action_proj: Option<String>,
    /// Observation inputs, in the manifest's order.
    pub observation: Vec<InputSpec>,
    /// Quantile `q01` per normalised dimension.
    pub q01: Vec<f32>,
    /// Quantile `q99` per normalised dimension.
    pub q99: Vec<f32>,
    /// The unnormalisation of the actions.
    pub norm_formula: NormFormula,
    /// The action columns the robot receives, in order.
    pub robot_action_dims: Vec<usize>,
    /// How raw robot inputs become the observation (version 2; None = tensors only).
    pub preprocess: Option<PreprocessSpec>,
}

/// Why a manifest could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The manifest path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not JSON.
    #[error("{path} is not valid JSON: {reason}")]
    Json {
        /// The manifest path.
        path: PathBuf,
        /// The parser's message.
        reason: String,
    },
    /// A required key is absent.
    #[error("policy.json: required key `{key}` is missing")]
    MissingKey {
        /// The key (dotted for nested keys).
        key: String,
    },
    /// A key has a value of the wrong type or out of range.
    #[error("policy.json: `{key}` is invalid: {reason}")]
    InvalidKey {
        /// The key (dotted for nested keys).
        key: String,
        /// What is expected.
        reason: String,
    },
}

/// A missing-key error.
pub(super) fn missing(key: &str) -> ManifestError {
    ManifestError::MissingKey {
        key: key.to_string(),
    }
}

/// An invalid-key error.
pub(super) fn invalid(key: &str, reason: impl Into<String>) -> ManifestError {
    ManifestError::InvalidKey {
        key: key.to_string(),
        reason: reason.into(),
    }
}

/// A positive integer of at most `cap` (the documented limits of [`crate::limits`]).
fn positive(json: &Value, key: &str, cap: usize) -> Result<usize, ManifestError> {
    let v = json.get(key).ok_or_else(|| missing(key))?;
    match v.as_u64() {
        Some(n) if n > 0 => usize::try_from(n)
            .ok()
            .filter(|&n| n <= cap)
            .ok_or_else(|| invalid(key, format!("{n} is larger than the limit of {cap}"))),
        _ => Err(invalid(
            key,
            format!("expected a positive integer, found {v}"),
        )),
    }
}

/// `a * b` if it is at most `cap`.
fn product(key: &str, what: &str, a: usize, b: usize, cap: usize) -> Result<usize, ManifestError> {
    a.checked_mul(b).filter(|&n| n <= cap).ok_or_else(|| {
        invalid(
            key,
            format!("{what} = {a} * {b} is larger than the limit of {cap}"),
        )
    })
}

fn file_name(json: &Value, key: &str, required: bool) -> Result<Option<String>, ManifestError> {
    match json.get(key) {
        None if required => Err(missing(key)),
        None | Some(Value::Null) if !required => Ok(None),
        Some(Value::String(s)) if !s.is_empty() => Ok(Some(s.clone())),
        Some(other) => Err(invalid(key, format!("expected a file name, found {other}"))),
        None => Err(missing(key)),
    }
}

fn numbers(json: &Value, key: &str) -> Result<Vec<f32>, ManifestError> {
    let list = json
        .as_array()
        .ok_or_else(|| invalid(key, "expected a list of numbers"))?;
    list.iter()
        .map(|v| {
            v.as_f64()
                .map(|x| x as f32)
                .filter(|x| x.is_finite())
                .ok_or_else(|| invalid(key, format!("expected finite numbers, found {v}")))
        })
        .collect()
}

impl Manifest {
    /// Reads `policy.json` from a policy directory.
    pub fn load(dir: &Path) -> Result<Self, ManifestError> {
        let path = dir.join("policy.json");
        let text = crate::limits::read_text(&path, crate::limits::MAX_MANIFEST_BYTES).map_err(
            |source| ManifestError::Io {
                path: path.clone(),
                source,
            },
        )?;
        let json: Value = serde_json::from_str(&text).map_err(|e| ManifestError::Json {
            path,
            reason: e.to_string(),
        })?;
        Self::from_json(&json)
    }

    /// Parses and checks a manifest.
    pub fn from_json(json: &Value) -> Result<Self, ManifestError> {
        if !json.is_object() {
            return Err(invalid("(root)", "expected a JSON object"));
        }
        match json.get("format") {
            None => return Err(missing("format")),
            Some(Value::String(s)) if s == POLICY_FORMAT => {}
            Some(other) => {
                return Err(invalid(
                    "format",
                    format!("expected \"{POLICY_FORMAT}\", found {other}"),
                ))
            }
        }
        let version = match json.get("version") {
            None => return Err(missing("version")),
            Some(v) if v.as_u64() == Some(1) || v.as_str() == Some("1") => 1,
            Some(v) if v.as_u64() == Some(2) || v.as_str() == Some("2") => 2,
            Some(other) => {
                return Err(invalid(
                    "version",
                    format!("this runtime reads versions 1 and 2, found {other}"),
                ))
            }
        };
        use crate::limits::{MAX_CHUNK_VALUES, MAX_DIM, MAX_HORIZON, MAX_NUM_STEPS};
        let horizon = positive(json, "horizon", MAX_HORIZON)?;
        let action_dim = positive(json, "action_dim", MAX_DIM)?;
        let hidden_dim = positive(json, "hidden_dim", MAX_DIM)?;
        let num_steps = positive(json, "num_steps", MAX_NUM_STEPS)?;
        let n_exec = positive(json, "n_exec", MAX_HORIZON)?;
        product(
            "hidden_dim",
            "horizon * hidden_dim",
            horizon,
            hidden_dim,
            MAX_CHUNK_VALUES,
        )?;
        product(
            "action_dim",
            "horizon * action_dim",
            horizon,
            action_dim,
            MAX_CHUNK_VALUES,
        )?;
        if n_exec > horizon {
            return Err(invalid(
                "n_exec",
                format!("{n_exec} is larger than horizon {horizon}"),
            ));
        }
        if !json.as_object().is_some_and(|o| o.contains_key("prefix")) {
            return Err(missing("prefix"));
        }
        let prefix = file_name(json, "prefix", false)?;
        let step = file_name(json, "step", true)?.ok_or_else(|| missing("step"))?;
        let hidden_output = file_name(json, "hidden_output", false)?;
        let action_proj = file_name(json, "action_proj", false)?;

        let obs = json
            .get("observation")
            .ok_or_else(|| missing("observation"))?;
        let obs = obs.as_object().ok_or_else(|| {
            invalid(
                "observation",
                "expected an object of name -> {shape, dtype}",
            )
        })?;
        let mut observation = Vec::with_capacity(obs.len());
        let mut total_elements = 0usize;
        for (name, spec) in obs {
            let key = format!("observation.{name}");
            let shape = spec
                .get("shape")
                .ok_or_else(|| missing(&format!("{key}.shape")))?
                .as_array()
                .and_then(|dims| {
                    dims.iter()
                        .map(|d| d.as_u64().map(|d| d as usize))
                        .collect::<Option<Vec<_>>>()
                })
                .ok_or_else(|| {
                    invalid(
                        &format!("{key}.shape"),
                        "expected a list of non-negative integers",
                    )
                })?;
            if shape.len() > crate::limits::MAX_RANK {
                return Err(invalid(
                    &format!("{key}.shape"),
                    format!(
                        "{} dimensions, more than the limit of {}",
                        shape.len(),
                        crate::limits::MAX_RANK
                    ),
                ));
            }
            let cap = crate::limits::MAX_OBSERVATION_ELEMENTS;
            let elements = crate::limits::elements(&shape, cap)
                .and_then(|n| total_elements.checked_add(n))
                .filter(|&n| n <= cap)
                .ok_or_else(|| {
                    invalid(
                        &format!("{key}.shape"),
                        format!("{shape:?}: the observation would hold more than the limit of {cap} elements"),
                    )
                })?;
            total_elements = elements;
            let dtype = spec
                .get("dtype")
                .ok_or_else(|| missing(&format!("{key}.dtype")))?;
            let dtype = dtype.as_str().and_then(ElemType::parse).ok_or_else(|| {
                invalid(
                    &format!("{key}.dtype"),
                    format!("expected f32, f16, i64, i32 or bool, found {dtype}"),
                )
            })?;
            observation.push(InputSpec {
                name: name.clone(),
                shape,
                dtype,
            });
        }

        let norm = json.get("norm").ok_or_else(|| missing("norm"))?;
        let q01 = numbers(
            norm.get("q01").ok_or_else(|| missing("norm.q01"))?,
            "norm.q01",
        )?;
        let q99 = numbers(
            norm.get("q99").ok_or_else(|| missing("norm.q99"))?,
            "norm.q99",
        )?;
        if q01.len() != q99.len() || q01.len() > action_dim {
            return Err(invalid(
                "norm",
                format!("q01 ({}) and q99 ({}) must have the same length, at most action_dim = {action_dim}", q01.len(), q99.len()),
            ));
        }
        let norm_formula = match norm.get("formula") {
            None | Some(Value::Null) => NormFormula::OpenPi,
            Some(_) if version == 1 => {
                return Err(invalid("norm.formula", "needs manifest version 2"))
            }
            Some(Value::String(s)) if s == "openpi" => NormFormula::OpenPi,
            Some(Value::String(s)) if s == "lerobot" => {
                let eps = match norm.get("eps") {
                    None | Some(Value::Null) => 1e-8,
                    Some(v) => v
                        .as_f64()
                        .map(|x| x as f32)
                        .filter(|x| x.is_finite() && *x > 0.0)
                        .ok_or_else(|| invalid("norm.eps", "expected a positive number"))?,
                };
                NormFormula::Lerobot { eps }
            }
            Some(other) => {
                return Err(invalid(
                    "norm.formula",
                    format!("expected \"openpi\" or \"lerobot\", found {other}"),
                ))
            }
        };
        let dims = json
            .get("robot_action_dims")
            .ok_or_else(|| missing("robot_action_dims"))?;
        let robot_action_dims = dims
            .as_array()
            .and_then(|l| {
                l.iter()
                    .map(|d| d.as_u64().map(|d| d as usize))
                    .collect::<Option<Vec<_>>>()
            })
            .ok_or_else(|| invalid("robot_action_dims", "expected a list of column indices"))?;
        if robot_action_dims.len() > crate::limits::MAX_DIM {
            return Err(invalid(
                "robot_action_dims",
                format!("more than the limit of {} columns", crate::limits::MAX_DIM),
            ));
        }
        product(
            "robot_action_dims",
            "horizon * robot dims",
            horizon,
            robot_action_dims.len(),
            MAX_CHUNK_VALUES,
        )?;
        if robot_action_dims.is_empty() {
            return Err(invalid(
                "robot_action_dims",
                "must name at least one column",
            ));
        }
        if let Some(&bad) = robot_action_dims.iter().find(|&&d| d >= action_dim) {
            return Err(invalid(
                "robot_action_dims",
                format!("column {bad} is outside 0..{action_dim}"),
            ));
        }
        let preprocess = match json.get("preprocess") {
            None | Some(Value::Null) => None,
            Some(_) if version == 1 => {
                return Err(invalid("preprocess", "needs manifest version 2"))
            }
            Some(p) => Some(PreprocessSpec::from_json(p, &observation)?),
        };
        Ok(Self {
            version,
            horizon,
            action_dim,
            hidden_dim,
            num_steps,
            n_exec,
            prefix,
            step,
            hidden_output,
            action_proj,
            observation,
            q01,
            q99,
            norm_formula,
            robot_action_dims,
            preprocess,
        })
    }
}
