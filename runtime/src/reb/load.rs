//! Loading a REB from safetensors (contract 1, `failpatch-reb` version 1).
//!
//! # The format
//! Tensor names follow PyTorch `state_dict` layout (`nn.Linear.weight` is `[out, in]`),
//! so `safetensors.torch.save_file(module.state_dict(), path, metadata)` exports as is:
//!
//! | tensor | shape | meaning |
//! |---|---|---|
//! | `router.norm.weight`, `router.norm.bias` | `[d]` | LayerNorm on the pooled `h` |
//! | `router.proj.weight`, `router.proj.bias` | `[K+1, d]`, `[K+1]` | logits; row 0 is Null |
//! | `experts.{k}.gate.weight`, `experts.{k}.up.weight` | `[d_e, d]` | k = 1..=K |
//! | `experts.{k}.down.weight` | `[d, d_e]` | |
//! | `action_proj.weight`, `action_proj.bias` | `[A, d]`, `[A]` | optional frozen `W_v` |
//!
//! Metadata (all strings): `format = "failpatch-reb"`, `version = "1"`,
//! `layer_norm_eps` (default `"1e-5"`, > 0), `residual_scale` (default `"1.0"`).
//! K, d, d_e and A come from the shapes (`router.norm.weight`, `router.proj.weight`,
//! `experts.1.gate.weight`, `action_proj.weight`) and every other tensor is checked
//! against them; 1 <= K <= 15. Dtypes F32, BF16 and F16 are accepted. Any other dtype,
//! a missing or extra tensor, a wrong shape, NaN/Inf, a truncated file or a header that
//! claims more bytes than the file has is a [`LoadError`] naming the tensor.
//!
//! # Memory
//! The file is read once; each tensor is decoded to f32, checked for NaN/Inf, packed
//! into the kernel layout and its decoded copy dropped, so only the packed weights stay
//! in memory (the file bytes are released when loading returns).

use super::{Expert, Reb, RebConfig, RebDims, Router, TensorSummary};
use crate::kernels::{Bf16Kernel, Kernel, PackedGateUp, PackedMatrix};
use safetensors::{Dtype, SafeTensorError, SafeTensors};
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

/// The `format` metadata value of a REB file.
pub const REB_FORMAT: &str = "failpatch-reb";
/// The `version` metadata value this runtime reads.
pub const REB_VERSION: &str = "1";
/// Largest number of experts (K + 1 routes fit the 16-slot probability arrays).
pub const MAX_EXPERTS: usize = 15;

/// Why a REB file could not be loaded. Every variant names what was wrong and where.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be read.
    #[error("cannot read REB file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file ends before its 8-byte header length or before its tensor data ends.
    #[error("truncated safetensors file: {0}")]
    Truncated(String),
    /// The header length field claims more bytes than the file has.
    #[error("safetensors header claims {header_len} bytes but the file has only {file_len}")]
    HeaderLargerThanFile {
        /// The declared header length.
        header_len: u64,
        /// The file length.
        file_len: usize,
    },
    /// The header is not valid safetensors JSON, or its offsets are inconsistent.
    #[error("invalid safetensors header: {0}")]
    InvalidHeader(String),
    /// A metadata key is missing.
    #[error("metadata key `{key}` is missing (a failpatch REB needs format=\"failpatch-reb\", version=\"1\")")]
    MissingMetadata {
        /// The key.
        key: &'static str,
    },
    /// The `format` metadata is not `failpatch-reb`.
    #[error("metadata `format` is {found:?}, expected \"failpatch-reb\"")]
    WrongFormat {
        /// What the file says.
        found: String,
    },
    /// The `version` metadata is not a version this runtime reads.
    #[error("metadata `version` is {found:?}, this runtime reads version \"1\"")]
    WrongVersion {
        /// What the file says.
        found: String,
    },
    /// A metadata value does not parse or is out of range.
    #[error("metadata `{key}` = {value:?} is invalid: {reason}")]
    InvalidMetadata {
        /// The key.
        key: &'static str,
        /// The value found.
        value: String,
        /// What is expected.
        reason: &'static str,
    },
    /// A required tensor is absent.
    #[error("tensor `{name}` is missing")]
    MissingTensor {
        /// The tensor name.
        name: String,
    },
    /// A tensor that contract 1 does not define is present.
    #[error("unexpected tensor `{name}` (not part of failpatch-reb v1 with {experts} experts)")]
    UnexpectedTensor {
        /// The tensor name.
        name: String,
        /// The number of experts derived from the router.
        experts: usize,
    },
    /// A tensor has the wrong shape (rank or extent).
    #[error("tensor `{name}` has shape {found:?}, expected {expected}")]
    WrongShape {
        /// The tensor name.
        name: String,
        /// The expected shape, in words.
        expected: String,
        /// The shape found.
        found: Vec<usize>,
    },
    /// A tensor's dtype is not F32, BF16 or F16.
    #[error("tensor `{name}` has dtype {dtype}, expected F32, BF16 or F16")]
    UnsupportedDtype {
        /// The tensor name.
        name: String,
        /// The dtype found.
        dtype: String,
    },
    /// The router defines a number of experts outside `1..=15`.
    #[error("router.proj.weight defines {experts} experts, expected 1..=15 (plus the Null route)")]
    ExpertCount {
        /// The number of experts found.
        experts: usize,
    },
    /// A weight is NaN or infinite.
    #[error("tensor `{name}` holds a non-finite value ({value}) at flat index {index}")]
    NonFinite {
        /// The tensor name.
        name: String,
        /// The flat element index.
        index: usize,
        /// The value.
        value: f32,
    },
}

impl Reb {
    /// Loads a REB from a safetensors file (contract 1).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, LoadError> {
        let path = path.as_ref();
        // A regular file of at most MAX_REB_BYTES: `/dev/zero` or a FIFO is refused, not
        // read forever.
        let bytes =
            crate::limits::read_file(path, crate::limits::MAX_REB_BYTES).map_err(|source| {
                LoadError::Io {
                    path: path.to_path_buf(),
                    source,
                }
            })?;
        Self::from_bytes(&bytes)
    }

    /// Loads a REB from the bytes of a safetensors file (contract 1).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, LoadError> {
        let file = parse_safetensors(bytes)?;
        let config = read_metadata(&file.metadata)?;
        let dims = derive_dims(&file)?;
        check_tensor_names(&file, &dims)?;
        let kernel = Kernel::detect();

        let mut summary = Vec::new();
        let mut take = |name: &str, shape: &[usize]| -> Result<Vec<f32>, LoadError> {
            let view = file.tensor(name)?;
            check_shape(name, view.shape(), shape)?;
            summary.push(TensorSummary {
                name: name.to_string(),
                dtype: format!("{:?}", view.dtype()),
                shape: view.shape().to_vec(),
            });
            decode_weights(name, view.dtype(), view.data())
        };
        let (d, d_e, k) = (dims.hidden_dim, dims.expert_dim, dims.num_experts);
        let router = Router {
            norm_weight: take("router.norm.weight", &[d])?,
            norm_bias: take("router.norm.bias", &[d])?,
            proj_weight: take("router.proj.weight", &[k + 1, d])?,
            proj_bias: take("router.proj.bias", &[k + 1])?,
        };
        let mut experts = Vec::with_capacity(k);
        for e in 1..=k {
            let gate = take(&format!("experts.{e}.gate.weight"), &[d_e, d])?;
            let up = take(&format!("experts.{e}.up.weight"), &[d_e, d])?;
            let gate_up = PackedGateUp::pack(&gate, &up, d_e, d);
            drop((gate, up));
            let down = take(&format!("experts.{e}.down.weight"), &[d, d_e])?;
            experts.push(Expert {
                gate_up,
                down: PackedMatrix::pack(&down, d, d_e),
            });
        }
        let action_proj = match dims.action_dim {
            0 => None,
            a => {
                let weight = take("action_proj.weight", &[a, d])?;
                let bias = take("action_proj.bias", &[a])?;
                Some((PackedMatrix::pack(&weight, a, d), bias))
            }
        };
        Ok(Reb {
            dims,
            config,
            router,
            experts,
            action_proj,
            tensors: summary,
            kernel,
            bf16_kernel: Bf16Kernel::detect(),
            bf16_experts: std::sync::OnceLock::new(),
            split_experts: Default::default(),
            int8_kernel: crate::kernels::Int8Kernel::detect(),
            int8_experts: std::sync::OnceLock::new(),
        })
    }
}

/// A parsed safetensors file with its metadata map.
struct File<'a> {
    tensors: SafeTensors<'a>,
    metadata: HashMap<String, String>,
}

impl<'a> File<'a> {
    fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.tensors.tensor(name).ok().map(|t| t.shape().to_vec())
    }

    fn tensor(&self, name: &str) -> Result<safetensors::tensor::TensorView<'a>, LoadError> {
        self.tensors
            .tensor(name)
            .map_err(|_| LoadError::MissingTensor {
                name: name.to_string(),
            })
    }
}

/// Parses the container, turning the library's errors into [`LoadError`]s that say which
/// structural rule the file broke.
fn parse_safetensors(bytes: &[u8]) -> Result<File<'_>, LoadError> {
    let Some(len_bytes) = bytes.get(..8) else {
        return Err(LoadError::Truncated(format!(
            "{} bytes, shorter than the 8-byte header length",
            bytes.len()
        )));
    };
    let mut len = [0u8; 8];
    len.copy_from_slice(len_bytes);
    let header_len = u64::from_le_bytes(len);
    if header_len.saturating_add(8) > bytes.len() as u64 {
        return Err(LoadError::HeaderLargerThanFile {
            header_len,
            file_len: bytes.len(),
        });
    }
    let tensors = SafeTensors::deserialize(bytes).map_err(|e| match e {
        SafeTensorError::MetadataIncompleteBuffer => {
            LoadError::Truncated("the tensor data does not end where the file ends".to_string())
        }
        other => LoadError::InvalidHeader(other.to_string()),
    })?;
    let (_, meta) =
        SafeTensors::read_metadata(bytes).map_err(|e| LoadError::InvalidHeader(e.to_string()))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    Ok(File { tensors, metadata })
}

fn read_metadata(meta: &HashMap<String, String>) -> Result<RebConfig, LoadError> {
    let format = meta
        .get("format")
        .ok_or(LoadError::MissingMetadata { key: "format" })?;
    if format != REB_FORMAT {
        return Err(LoadError::WrongFormat {
            found: format.clone(),
        });
    }
    let version = meta
        .get("version")
        .ok_or(LoadError::MissingMetadata { key: "version" })?;
    if version != REB_VERSION {
        return Err(LoadError::WrongVersion {
            found: version.clone(),
        });
    }
    let number = |key: &'static str, default: f32, positive: bool| -> Result<f32, LoadError> {
        let Some(value) = meta.get(key) else {
            return Ok(default);
        };
        let invalid = |reason| LoadError::InvalidMetadata {
            key,
            value: value.clone(),
            reason,
        };
        let x: f32 = value.trim().parse().map_err(|_| invalid("not a number"))?;
        if !x.is_finite() || (positive && x <= 0.0) {
            return Err(invalid(if positive {
                "expected a finite number > 0"
            } else {
                "expected a finite number"
            }));
        }
        Ok(x)
    };
    Ok(RebConfig {
        layer_norm_eps: number("layer_norm_eps", 1e-5, true)?,
        residual_scale: number("residual_scale", 1.0, false)?,
    })
}

/// Reads K, d, d_e, A from the shapes of the router, expert 1 and `action_proj`.
fn derive_dims(file: &File<'_>) -> Result<RebDims, LoadError> {
    let wrong = |name: &str, expected: &str, found: Vec<usize>| LoadError::WrongShape {
        name: name.to_string(),
        expected: expected.to_string(),
        found,
    };
    let missing = |name: &str| LoadError::MissingTensor {
        name: name.to_string(),
    };
    let norm = file
        .shape("router.norm.weight")
        .ok_or_else(|| missing("router.norm.weight"))?;
    let [d] = norm[..] else {
        return Err(wrong("router.norm.weight", "[hidden_dim]", norm));
    };
    if d == 0 {
        return Err(wrong(
            "router.norm.weight",
            "[hidden_dim] with hidden_dim > 0",
            norm,
        ));
    }
    let proj = file
        .shape("router.proj.weight")
        .ok_or_else(|| missing("router.proj.weight"))?;
    let [routes, _] = proj[..] else {
        return Err(wrong(
            "router.proj.weight",
            "[experts + 1, hidden_dim]",
            proj,
        ));
    };
    let experts = routes.saturating_sub(1);
    if !(1..=MAX_EXPERTS).contains(&experts) {
        return Err(LoadError::ExpertCount { experts });
    }
    let gate = file
        .shape("experts.1.gate.weight")
        .ok_or_else(|| missing("experts.1.gate.weight"))?;
    let [d_e, _] = gate[..] else {
        return Err(wrong(
            "experts.1.gate.weight",
            "[expert_dim, hidden_dim]",
            gate,
        ));
    };
    if d_e == 0 {
        return Err(wrong(
            "experts.1.gate.weight",
            "[expert_dim, hidden_dim] with expert_dim > 0",
            gate,
        ));
    }
    let action_dim = match file.shape("action_proj.weight") {
        None => 0,
        Some(shape) => match shape[..] {
            [a, _] if a > 0 => a,
            _ => {
                return Err(wrong(
                    "action_proj.weight",
                    "[action_dim, hidden_dim] with action_dim > 0",
                    shape,
                ))
            }
        },
    };
    Ok(RebDims {
        hidden_dim: d,
        expert_dim: d_e,
        num_experts: experts,
        action_dim,
    })
}

/// Every tensor in the file must be one contract 1 defines for these dimensions.
fn check_tensor_names(file: &File<'_>, dims: &RebDims) -> Result<(), LoadError> {
    let mut expected: BTreeSet<String> = [
        "router.norm.weight",
        "router.norm.bias",
        "router.proj.weight",
        "router.proj.bias",
    ]
    .into_iter()
    .map(String::from)
    .collect();
    for e in 1..=dims.num_experts {
        for part in ["gate", "up", "down"] {
            expected.insert(format!("experts.{e}.{part}.weight"));
        }
    }
    if dims.action_dim > 0 {
        expected.insert("action_proj.weight".into());
        expected.insert("action_proj.bias".into());
    }
    let mut names: Vec<&str> = file.tensors.names();
    names.sort_unstable();
    if let Some(extra) = names.iter().find(|n| !expected.contains(**n)) {
        return Err(LoadError::UnexpectedTensor {
            name: extra.to_string(),
            experts: dims.num_experts,
        });
    }
    if let Some(missing) = expected.iter().find(|n| !names.contains(&n.as_str())) {
        return Err(LoadError::MissingTensor {
            name: missing.clone(),
        });
    }
    Ok(())
}

fn check_shape(name: &str, found: &[usize], expected: &[usize]) -> Result<(), LoadError> {
    if found == expected {
        return Ok(());
    }
    Err(LoadError::WrongShape {
        name: name.to_string(),
        expected: format!("{expected:?}"),
        found: found.to_vec(),
    })
}

/// Decodes little-endian F32/BF16/F16 data to f32 and rejects NaN/Inf.
pub fn decode_weights(name: &str, dtype: Dtype, data: &[u8]) -> Result<Vec<f32>, LoadError> {
    let values: Vec<f32> = match dtype {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        Dtype::BF16 => data
            .chunks_exact(2)
            .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::F16 => data
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        other => {
            return Err(LoadError::UnsupportedDtype {
                name: name.to_string(),
                dtype: format!("{other:?}"),
            })
        }
    };
    if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(LoadError::NonFinite {
            name: name.to_string(),
            index,
            value,
        });
    }
    Ok(values)
}
