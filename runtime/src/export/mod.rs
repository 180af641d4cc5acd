//! The policy export format (contract 2, docs/contracts/2-policy-export.md): the manifest
//! (`policy.json`), the preparation of its ONNX graphs (the cut before `action_out_proj`,
//! the lifted projection) and observations. Below both [`crate::backend`], which runs the
//! graphs, and [`crate::policy`], which runs the flow loop over a backend.

pub mod graph;
pub mod manifest;
pub mod observation;
pub mod preprocess_spec;

pub use graph::{GraphError, LiftedProjection, PreparedGraph};
pub use manifest::{ElemType, InputSpec, Manifest, ManifestError, NormFormula};
pub use observation::{InputTensor, Observation, ObservationError, TensorData};
pub use preprocess_spec::{
    ImageSpec, PaddingSide, PreprocessSpec, ResizeMode, StateSpec, TokenizerSpec,
};
