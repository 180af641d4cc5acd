//! Reading and writing the plain safetensors files of the CLI (contract 0): hidden
//! states in, routes, probabilities, patched states and actions out.

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};

/// Why a tensor file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum TensorFileError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not valid safetensors.
    #[error("{path}: not a valid safetensors file: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        reason: String,
    },
    /// A required tensor is absent.
    #[error("{path}: tensor `{name}` is missing")]
    Missing {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        name: String,
    },
    /// A tensor has the wrong dtype or shape.
    #[error("{path}: tensor `{name}` is {dtype:?} {shape:?}, expected {expected}")]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// Its dtype.
        dtype: Dtype,
        /// Its shape.
        shape: Vec<usize>,
        /// What was expected, in words.
        expected: String,
    },
    /// A tensor's shape has a dimension or an element count over the cap
    /// ([`crate::limits::MAX_TENSOR_ELEMENTS`]), or no elements at all.
    #[error("{path}: tensor `{name}` has shape {shape:?}: it must hold values, and each dimension and the element count must be at most {cap}")]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// Its shape.
        shape: Vec<usize>,
        /// The cap.
        cap: usize,
    },
    /// The output could not be serialised.
    #[error("{path}: cannot write: {reason}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// An f32 tensor read from a file: its shape and values.
#[derive(Clone, Debug, PartialEq)]
pub struct F32Tensor {
    /// Shape as stored.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub values: Vec<f32>,
}

/// Reads the F32 tensor `name` from a safetensors file.
pub fn read_f32(path: &Path, name: &str) -> Result<F32Tensor, TensorFileError> {
    let bytes =
        crate::limits::read_file(path, crate::limits::MAX_TENSOR_FILE_BYTES).map_err(|source| {
            TensorFileError::Io {
                path: path.to_path_buf(),
                source,
            }
        })?;
    let file = SafeTensors::deserialize(&bytes).map_err(|e| TensorFileError::Invalid {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let view = file.tensor(name).map_err(|_| TensorFileError::Missing {
        path: path.to_path_buf(),
        name: name.to_string(),
    })?;
    // Every dimension and the element count are capped (a `[2^40, 0]` tensor holds no
    // bytes, but whoever sizes buffers from its shape would allocate 2^40 rows).
    // An empty tensor's shape is backed by no bytes at all: refused too, so every size read
    // from a tensor file is bounded by the bytes the file really holds.
    let elements = crate::limits::elements(view.shape(), crate::limits::MAX_TENSOR_ELEMENTS);
    if elements.is_none_or(|n| n == 0) {
        return Err(TensorFileError::TooLarge {
            path: path.to_path_buf(),
            name: name.to_string(),
            shape: view.shape().to_vec(),
            cap: crate::limits::MAX_TENSOR_ELEMENTS,
        });
    }
    if view.dtype() != Dtype::F32 {
        return Err(TensorFileError::Mismatch {
            path: path.to_path_buf(),
            name: name.to_string(),
            dtype: view.dtype(),
            shape: view.shape().to_vec(),
            expected: "F32".to_string(),
        });
    }
    Ok(F32Tensor {
        shape: view.shape().to_vec(),
        values: view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
    })
}

/// A tensor to write: name, dtype, shape and little-endian bytes.
pub struct OutTensor {
    /// Tensor name.
    pub name: String,
    /// Stored dtype.
    pub dtype: Dtype,
    /// Shape.
    pub shape: Vec<usize>,
    /// Little-endian data.
    pub bytes: Vec<u8>,
}

impl OutTensor {
    /// An F32 tensor.
    pub fn f32(name: &str, shape: Vec<usize>, values: &[f32]) -> Self {
        Self {
            name: name.to_string(),
            dtype: Dtype::F32,
            shape,
            bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// An I64 tensor.
    pub fn i64(name: &str, shape: Vec<usize>, values: &[i64]) -> Self {
        Self {
            name: name.to_string(),
            dtype: Dtype::I64,
            shape,
            bytes: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }
}

/// Writes tensors to a safetensors file.
pub fn write(path: &Path, tensors: &[OutTensor]) -> Result<(), TensorFileError> {
    let err = |reason: String| TensorFileError::Write {
        path: path.to_path_buf(),
        reason,
    };
    let views = tensors
        .iter()
        .map(|t| {
            TensorView::new(t.dtype, t.shape.clone(), &t.bytes)
                .map(|v| (t.name.as_str(), v))
                .map_err(|e| err(e.to_string()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::serialize_to_file(views, None, path).map_err(|e| err(e.to_string()))
}
