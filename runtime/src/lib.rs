//! failpatch: FailPatch's Residual Expert Bank (REB) for frozen VLA policies, on CPU.
//!
//! Load a REB ([`Reb::load`], contract 1), create one [`Patcher`] per thread, and call
//! [`Patcher::patch`] on each denoising step's action hidden states: it routes the chunk
//! (Null or one of K experts, Top-1), applies the expert residual and the frozen `W_v`,
//! without allocating.

// Unit tests share helpers with the integration tests (tests/common/), which name the
// crate `failpatch`.
#[cfg(test)]
extern crate self as failpatch;

pub mod backend;
pub mod controller;
pub mod export;
pub mod ffi;
pub mod kernels;
pub mod limits;
pub mod onnx_proto;
pub mod policy;
pub mod preprocess;
pub mod reb;
pub mod rt;
pub mod shm;
pub mod signals;
pub mod status;
pub mod tensor_file;

pub use reb::{
    LoadError, PatchError, PatchInfo, Patcher, PatcherError, PatcherOptions, Precision, Reb,
    RebDims, RouteMode,
};

/// The crate version, as reported by `fp_version()` and `failpatch --version`.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
