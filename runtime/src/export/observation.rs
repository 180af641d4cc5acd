//! Observation tensors fed to the policy graphs, checked against the manifest.

use super::manifest::{ElemType, InputSpec};
use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};

/// The values of one input tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    /// f32 values.
    F32(Vec<f32>),
    /// f16 values as their bit patterns.
    F16(Vec<u16>),
    /// i64 values.
    I64(Vec<i64>),
    /// i32 values.
    I32(Vec<i32>),
    /// Booleans.
    Bool(Vec<bool>),
}

impl TensorData {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::F16(v) => v.len(),
            TensorData::I64(v) => v.len(),
            TensorData::I32(v) => v.len(),
            TensorData::Bool(v) => v.len(),
        }
    }

    /// Whether there are no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Decodes little-endian bytes (safetensors layout; `bool` as one byte each) of
    /// element type `dtype`; a trailing partial element is ignored.
    pub fn from_le_bytes(dtype: ElemType, raw: &[u8]) -> Self {
        match dtype {
            ElemType::F32 => TensorData::F32(
                raw.chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
            ElemType::F16 => TensorData::F16(
                raw.chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect(),
            ),
            ElemType::I64 => TensorData::I64(
                raw.chunks_exact(8)
                    .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
                    .collect(),
            ),
            ElemType::I32 => TensorData::I32(
                raw.chunks_exact(4)
                    .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
            ElemType::Bool => TensorData::Bool(raw.iter().map(|&b| b != 0).collect()),
        }
    }

    /// The element type.
    pub fn dtype(&self) -> ElemType {
        match self {
            TensorData::F32(_) => ElemType::F32,
            TensorData::F16(_) => ElemType::F16,
            TensorData::I64(_) => ElemType::I64,
            TensorData::I32(_) => ElemType::I32,
            TensorData::Bool(_) => ElemType::Bool,
        }
    }
}

/// A named input tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct InputTensor {
    /// Graph input name.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: TensorData,
}

/// One observation: the tensors the manifest's `observation` names, in its order.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Observation {
    /// The tensors.
    pub tensors: Vec<InputTensor>,
}

/// Why an observation was rejected.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ObservationError {
    /// The file could not be read or parsed.
    #[error("{path}: {reason}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// A tensor the manifest names is absent.
    #[error("observation tensor `{name}` is missing")]
    Missing {
        /// The name.
        name: String,
    },
    /// A tensor has the wrong shape or dtype.
    #[error("observation tensor `{name}` is {found}, the manifest says {expected}")]
    Mismatch {
        /// The name.
        name: String,
        /// What the manifest says.
        expected: String,
        /// What was given.
        found: String,
    },
    /// A float tensor holds NaN or Inf.
    #[error("observation tensor `{name}` holds a non-finite value at flat index {index}")]
    NonFinite {
        /// The name.
        name: String,
        /// The flat index.
        index: usize,
    },
}

impl Observation {
    /// An observation shaped like `specs`, filled with zeros (`false` for booleans).
    pub fn zeros(specs: &[InputSpec]) -> Self {
        let tensors = specs
            .iter()
            .map(|s| InputTensor {
                name: s.name.clone(),
                shape: s.shape.clone(),
                data: match s.dtype {
                    ElemType::F32 => TensorData::F32(vec![0.0; s.len()]),
                    ElemType::F16 => TensorData::F16(vec![0; s.len()]),
                    ElemType::I64 => TensorData::I64(vec![0; s.len()]),
                    ElemType::I32 => TensorData::I32(vec![0; s.len()]),
                    ElemType::Bool => TensorData::Bool(vec![false; s.len()]),
                },
            })
            .collect();
        Self { tensors }
    }

    /// Reads the tensors `specs` names from a safetensors file (dtypes must match:
    /// F32, F16, I64, I32, BOOL).
    pub fn load(path: &Path, specs: &[InputSpec]) -> Result<Self, ObservationError> {
        let file_err = |reason: String| ObservationError::File {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = crate::limits::read_file(path, crate::limits::MAX_TENSOR_FILE_BYTES)
            .map_err(|e| file_err(e.to_string()))?;
        let file = SafeTensors::deserialize(&bytes)
            .map_err(|e| file_err(format!("not valid safetensors: {e}")))?;
        let mut tensors = Vec::with_capacity(specs.len());
        for spec in specs {
            let view = file
                .tensor(&spec.name)
                .map_err(|_| ObservationError::Missing {
                    name: spec.name.clone(),
                })?;
            let raw = view.data();
            let data = match (spec.dtype, view.dtype()) {
                (ElemType::F32, Dtype::F32)
                | (ElemType::F16, Dtype::F16)
                | (ElemType::I64, Dtype::I64)
                | (ElemType::I32, Dtype::I32)
                | (ElemType::Bool, Dtype::BOOL) => TensorData::from_le_bytes(spec.dtype, raw),
                (want, found) => {
                    return Err(ObservationError::Mismatch {
                        name: spec.name.clone(),
                        expected: format!("{} {:?}", want.name(), spec.shape),
                        found: format!("{found:?} {:?}", view.shape()),
                    })
                }
            };
            tensors.push(InputTensor {
                name: spec.name.clone(),
                shape: view.shape().to_vec(),
                data,
            });
        }
        let observation = Self { tensors };
        observation.check(specs)?;
        Ok(observation)
    }

    /// The tensor called `name`.
    pub fn get(&self, name: &str) -> Option<&InputTensor> {
        self.tensors.iter().find(|t| t.name == name)
    }

    /// Checks names, shapes, dtypes and finiteness against the manifest.
    pub fn check(&self, specs: &[InputSpec]) -> Result<(), ObservationError> {
        for spec in specs {
            let t = self
                .get(&spec.name)
                .ok_or_else(|| ObservationError::Missing {
                    name: spec.name.clone(),
                })?;
            if t.shape != spec.shape || t.data.dtype() != spec.dtype || t.data.len() != spec.len() {
                return Err(ObservationError::Mismatch {
                    name: spec.name.clone(),
                    expected: format!("{} {:?}", spec.dtype.name(), spec.shape),
                    found: format!("{} {:?}", t.data.dtype().name(), t.shape),
                });
            }
            let bad = match &t.data {
                TensorData::F32(v) => v.iter().position(|x| !x.is_finite()),
                TensorData::F16(v) => v.iter().position(|&x| !half::f16::from_bits(x).is_finite()),
                _ => None,
            };
            if let Some(index) = bad {
                return Err(ObservationError::NonFinite {
                    name: spec.name.clone(),
                    index,
                });
            }
        }
        Ok(())
    }
}
