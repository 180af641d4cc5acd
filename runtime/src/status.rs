//! The status codes of the C ABI (contract 4) and of the shared-memory wire (contract 3),
//! and the one mapping of every library error to its code. Below `ffi` and `shm`, which
//! both report through it; `ffi` re-exports [`fp_status`] for the header.
#![allow(non_camel_case_types)]

use crate::policy::PolicyError;
use crate::reb::{LoadError, PatchError};
use crate::rt::RtError;

/// Result of every fallible call. Values are stable: they never change meaning, and
/// retired values stay reserved.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum fp_status {
    /// Success.
    FP_STATUS_OK = 0,
    /// A required pointer argument was NULL.
    FP_STATUS_NULL_POINTER = 1,
    /// An argument is out of range or inconsistent (sizes, options, UTF-8).
    FP_STATUS_INVALID_ARGUMENT = 2,
    /// A file could not be read.
    FP_STATUS_IO = 3,
    /// A file is malformed (safetensors, ONNX, policy.json, metadata, dtypes).
    FP_STATUS_INVALID_FORMAT = 4,
    /// Shapes disagree (a tensor, a buffer length, a width).
    FP_STATUS_SHAPE_MISMATCH = 5,
    /// NaN or Inf in weights or inputs.
    FP_STATUS_NON_FINITE = 6,
    /// The policy backend failed while loading or running a graph.
    FP_STATUS_BACKEND = 7,
    /// A deadline passed (shared-memory client); outputs are untouched.
    FP_STATUS_TIMEOUT = 8,
    /// A panic was caught at the boundary (a bug in failpatch).
    FP_STATUS_PANIC = 9,
    /// A required component is unavailable (e.g. the ONNX Runtime library).
    FP_STATUS_UNAVAILABLE = 10,
    /// The OS refused a real-time setting for lack of privilege (the message names the
    /// capability or limit, e.g. CAP_SYS_NICE for SCHED_FIFO).
    FP_STATUS_PERMISSION = 11,
    /// The handle is in use by another thread (a handle serves one thread at a time), or
    /// the shared-memory service is already served by another sidecar.
    FP_STATUS_BUSY = 12,
}

impl fp_status {
    /// Every status, in value order (a status added to the enum must be added here: the
    /// exhaustive `name` and the tests against this list and the C++/Python tables
    /// catch a miss).
    pub const ALL: [fp_status; 13] = {
        use fp_status::*;
        [
            FP_STATUS_OK,
            FP_STATUS_NULL_POINTER,
            FP_STATUS_INVALID_ARGUMENT,
            FP_STATUS_IO,
            FP_STATUS_INVALID_FORMAT,
            FP_STATUS_SHAPE_MISMATCH,
            FP_STATUS_NON_FINITE,
            FP_STATUS_BACKEND,
            FP_STATUS_TIMEOUT,
            FP_STATUS_PANIC,
            FP_STATUS_UNAVAILABLE,
            FP_STATUS_PERMISSION,
            FP_STATUS_BUSY,
        ]
    };

    /// The status with this numeric value (as carried in a `PatchResponse`); an unknown
    /// value reads as `FP_STATUS_INVALID_FORMAT` (a response this build cannot interpret).
    pub fn from_code(code: i32) -> fp_status {
        Self::ALL
            .into_iter()
            .find(|s| *s as i32 == code)
            .unwrap_or(fp_status::FP_STATUS_INVALID_FORMAT)
    }

    /// The status's name, e.g. `c"FP_STATUS_IO"` (`fp_status_name()` in C).
    pub fn name(self) -> &'static std::ffi::CStr {
        use fp_status::*;
        match self {
            FP_STATUS_OK => c"FP_STATUS_OK",
            FP_STATUS_NULL_POINTER => c"FP_STATUS_NULL_POINTER",
            FP_STATUS_INVALID_ARGUMENT => c"FP_STATUS_INVALID_ARGUMENT",
            FP_STATUS_IO => c"FP_STATUS_IO",
            FP_STATUS_INVALID_FORMAT => c"FP_STATUS_INVALID_FORMAT",
            FP_STATUS_SHAPE_MISMATCH => c"FP_STATUS_SHAPE_MISMATCH",
            FP_STATUS_NON_FINITE => c"FP_STATUS_NON_FINITE",
            FP_STATUS_BACKEND => c"FP_STATUS_BACKEND",
            FP_STATUS_TIMEOUT => c"FP_STATUS_TIMEOUT",
            FP_STATUS_PANIC => c"FP_STATUS_PANIC",
            FP_STATUS_UNAVAILABLE => c"FP_STATUS_UNAVAILABLE",
            FP_STATUS_PERMISSION => c"FP_STATUS_PERMISSION",
            FP_STATUS_BUSY => c"FP_STATUS_BUSY",
        }
    }
}

// Every mapping below is exhaustive (no wildcard arm over an error enum): a new error
// variant does not compile until it has been given a status.

/// The status of a REB load error.
pub(crate) fn load_status(e: &LoadError) -> fp_status {
    match e {
        LoadError::Io { .. } => fp_status::FP_STATUS_IO,
        LoadError::NonFinite { .. } => fp_status::FP_STATUS_NON_FINITE,
        LoadError::WrongShape { .. } | LoadError::ExpertCount { .. } => {
            fp_status::FP_STATUS_SHAPE_MISMATCH
        }
        LoadError::Truncated(_)
        | LoadError::HeaderLargerThanFile { .. }
        | LoadError::InvalidHeader(_)
        | LoadError::MissingMetadata { .. }
        | LoadError::WrongFormat { .. }
        | LoadError::WrongVersion { .. }
        | LoadError::InvalidMetadata { .. }
        | LoadError::MissingTensor { .. }
        | LoadError::UnexpectedTensor { .. }
        | LoadError::UnsupportedDtype { .. } => fp_status::FP_STATUS_INVALID_FORMAT,
    }
}

/// The status of a patch error.
pub fn patch_status(e: &PatchError) -> fp_status {
    match e {
        PatchError::NonFiniteHidden { .. }
        | PatchError::HiddenOverflow
        | PatchError::NonFiniteOutput { .. } => fp_status::FP_STATUS_NON_FINITE,
        PatchError::NoActionProjection | PatchError::RowsOutOfRange { .. } => {
            fp_status::FP_STATUS_INVALID_ARGUMENT
        }
        PatchError::WidthMismatch { .. }
        | PatchError::HiddenLength { .. }
        | PatchError::ActionLength { .. }
        | PatchError::HiddenOutLength { .. } => fp_status::FP_STATUS_SHAPE_MISMATCH,
    }
}

/// The status of a policy error.
pub fn policy_status(e: &PolicyError) -> fp_status {
    use crate::backend::BackendError;
    use crate::policy::graph::GraphError;
    use crate::policy::{ManifestError, ObservationError};
    match e {
        PolicyError::Manifest(ManifestError::Io { .. })
        | PolicyError::Graph(GraphError::Io { .. }) => fp_status::FP_STATUS_IO,
        PolicyError::Graph(GraphError::NonFiniteProjection { .. })
        | PolicyError::NonFiniteOutput { .. } => fp_status::FP_STATUS_NON_FINITE,
        PolicyError::TokenOutOfVocabulary { .. } => fp_status::FP_STATUS_INVALID_ARGUMENT,
        PolicyError::Manifest(_)
        | PolicyError::Graph(_)
        | PolicyError::ActionProj { .. }
        | PolicyError::UnfedInput { .. } => fp_status::FP_STATUS_INVALID_FORMAT,
        PolicyError::Backend(BackendError::Unavailable { .. }) => fp_status::FP_STATUS_UNAVAILABLE,
        PolicyError::Backend(_) => fp_status::FP_STATUS_BACKEND,
        PolicyError::Observation(ObservationError::NonFinite { .. }) => {
            fp_status::FP_STATUS_NON_FINITE
        }
        PolicyError::Observation(
            ObservationError::File { .. }
            | ObservationError::Missing { .. }
            | ObservationError::Mismatch { .. },
        ) => fp_status::FP_STATUS_SHAPE_MISMATCH,
        PolicyError::Noise {
            non_finite: true, ..
        } => fp_status::FP_STATUS_NON_FINITE,
        PolicyError::Noise {
            non_finite: false, ..
        }
        | PolicyError::InputShape { .. }
        | PolicyError::RebMismatch { .. }
        | PolicyError::PatcherTooSmall { .. }
        | PolicyError::HiddenBuffer { .. } => fp_status::FP_STATUS_SHAPE_MISMATCH,
        PolicyError::Patch { source, .. } => patch_status(source),
        PolicyError::Patcher(_) => fp_status::FP_STATUS_INVALID_ARGUMENT,
    }
}

pub(crate) fn preprocess_status(e: &crate::preprocess::PreprocessError) -> fp_status {
    use crate::preprocess::PreprocessError as E;
    match e {
        E::NotDeclared | E::Tokenizer { .. } => fp_status::FP_STATUS_INVALID_FORMAT,
        E::BadFrame { .. } | E::BadState { .. } | E::Buffer { .. } => {
            fp_status::FP_STATUS_SHAPE_MISMATCH
        }
        E::NonFiniteState { .. } => fp_status::FP_STATUS_NON_FINITE,
        E::MissingCamera { .. }
        | E::UnknownCamera { .. }
        | E::EmptyTask
        | E::PromptTooLong { .. }
        | E::Tokenize { .. } => fp_status::FP_STATUS_INVALID_ARGUMENT,
    }
}

pub(crate) fn rt_status(e: &RtError) -> fp_status {
    match e {
        RtError::NotPermitted { .. } => fp_status::FP_STATUS_PERMISSION,
        RtError::Invalid(_) => fp_status::FP_STATUS_INVALID_ARGUMENT,
        RtError::Os { .. } | RtError::Unsupported(_) => fp_status::FP_STATUS_UNAVAILABLE,
    }
}

#[cfg(test)]
mod tests {
    use super::fp_status;

    #[test]
    fn all_lists_every_value_once_in_order_with_its_name() {
        for (i, s) in fp_status::ALL.iter().enumerate() {
            assert_eq!(*s as i32, i as i32);
            assert_eq!(fp_status::from_code(i as i32), *s);
            assert_eq!(s.name().to_str().unwrap(), format!("{s:?}"));
        }
        assert_eq!(
            fp_status::from_code(fp_status::ALL.len() as i32),
            fp_status::FP_STATUS_INVALID_FORMAT
        );
    }
}
