//! The Residual Expert Bank: weights, router, experts and the Top-1 patch.
//!
//! The math is docs/method.md, inference steps 1-5: mean-pool the chunk's action hidden
//! states, LayerNorm, router logits and softmax, Top-1 route (ties to the lowest index,
//! route 0 is the parameter-free Null route), the selected SwiGLU expert on every row
//! with residual scale `s`, then the frozen projection `W_v`.

mod init;
mod int8_expert;
mod load;
pub mod onnx_export;
mod patcher;
mod pool;
mod split;

pub use init::{encode, reb_bytes, InitError, InitOptions, NamedTensor, Rng, WeightDtype};
pub use load::{decode_weights, LoadError, MAX_EXPERTS, REB_FORMAT, REB_VERSION};
pub use onnx_export::{export_reb_onnx, ExportError, OnnxVariant, RebWeights};
pub use patcher::{
    ParsePrecisionError, PatchError, PatchInfo, Patcher, PatcherError, PatcherOptions, Precision,
    RouteMode, MAX_PATCH_ROWS, MAX_ROUTES,
};
pub use pool::{PoolError, MAX_THREADS};

use crate::kernels::{
    Bf16Kernel, Int8Kernel, Kernel, PackedBf16GateUp, PackedBf16Matrix, PackedGateUp, PackedMatrix,
};
use split::SplitExperts;
use std::sync::{Arc, Mutex, OnceLock};

/// The dimensions of a REB, derived from its tensor shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RebDims {
    /// `d`: width of the action hidden states.
    pub hidden_dim: usize,
    /// `d_e`: expert bottleneck width.
    pub expert_dim: usize,
    /// `K`: number of experts (routes are `0..=K`, route 0 is Null).
    pub num_experts: usize,
    /// `A`: output width of `action_proj` (`W_v`); 0 when the file has none.
    pub action_dim: usize,
}

impl RebDims {
    /// Number of routes, `K + 1`.
    pub fn num_routes(&self) -> usize {
        self.num_experts + 1
    }

    /// Parameters in the experts: `K * 3 * d * d_e`.
    pub fn expert_params(&self) -> usize {
        self.num_experts * 3 * self.hidden_dim * self.expert_dim
    }

    /// Parameters in the router: LayerNorm `2d` plus the `(K+1) x d` projection and bias.
    pub fn router_params(&self) -> usize {
        2 * self.hidden_dim + self.num_routes() * (self.hidden_dim + 1)
    }

    /// Parameters of the frozen projection copied into the file (`A * d + A`).
    pub fn action_proj_params(&self) -> usize {
        self.action_dim * (self.hidden_dim + 1)
    }
}

/// Scalars from the file's metadata.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RebConfig {
    /// LayerNorm epsilon (`layer_norm_eps`, default 1e-5).
    pub layer_norm_eps: f32,
    /// Residual scale `s` (`residual_scale`, default 1.0).
    pub residual_scale: f32,
}

/// Name, stored dtype and shape of one tensor of the file, for `inspect`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSummary {
    /// Tensor name.
    pub name: String,
    /// Dtype as stored in the file (F32, BF16, F16).
    pub dtype: String,
    /// Shape as stored.
    pub shape: Vec<usize>,
}

/// The router: LayerNorm on the pooled `h`, then `(K+1) x d` logits.
pub(crate) struct Router {
    pub(crate) norm_weight: Vec<f32>,
    pub(crate) norm_bias: Vec<f32>,
    /// Row-major `[K+1, d]`.
    pub(crate) proj_weight: Vec<f32>,
    pub(crate) proj_bias: Vec<f32>,
}

/// One SwiGLU expert, packed for the kernels.
pub(crate) struct Expert {
    pub(crate) gate_up: PackedGateUp,
    pub(crate) down: PackedMatrix,
}

/// One SwiGLU expert with bf16 weights (the f32 weights rounded), for [`Precision::Bf16`].
pub(crate) struct Bf16Expert {
    pub(crate) gate_up: PackedBf16GateUp,
    pub(crate) down: PackedBf16Matrix,
}

/// A loaded Residual Expert Bank. Immutable and thread-safe: share it (e.g. in an
/// `Arc`) between the per-thread [`Patcher`]s that hold the scratch buffers.
pub struct Reb {
    dims: RebDims,
    config: RebConfig,
    pub(crate) router: Router,
    pub(crate) experts: Vec<Expert>,
    /// `W_v` packed `[A, d]` and `b_v` `[A]`, when the file carries `action_proj`.
    pub(crate) action_proj: Option<(PackedMatrix, Vec<f32>)>,
    tensors: Vec<TensorSummary>,
    kernel: Kernel,
    /// The kernel of the bf16 path, chosen at load like `kernel`.
    bf16_kernel: Bf16Kernel,
    /// bf16 copies of the experts, packed when the first bf16 patcher is created.
    bf16_experts: OnceLock<Vec<Bf16Expert>>,
    /// The kernel of the int8 path, chosen at load like `kernel`.
    int8_kernel: Int8Kernel,
    /// int8 copies of the experts, quantized when the first int8 patcher is created.
    int8_experts: OnceLock<Vec<int8_expert::Int8Expert>>,
    /// The experts split for multi-thread patchers, one entry per thread count asked for.
    split_experts: Mutex<Vec<Arc<SplitExperts>>>,
}

impl Reb {
    /// The dimensions derived from the file.
    pub fn dims(&self) -> RebDims {
        self.dims
    }

    /// The metadata scalars (eps, residual scale).
    pub fn config(&self) -> RebConfig {
        self.config
    }

    /// The tensors of the file in load order, with their stored dtypes and shapes.
    pub fn tensors(&self) -> &[TensorSummary] {
        &self.tensors
    }

    /// The kernel chosen for this CPU at load.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Switches to another kernel (e.g. the portable one, to compare). Returns false and
    /// keeps the current one when the CPU does not support `kernel`.
    pub fn set_kernel(&mut self, kernel: Kernel) -> bool {
        if kernel.is_supported() {
            self.kernel = kernel;
        }
        self.kernel == kernel
    }

    /// The bf16 kernel chosen for this CPU at load (used by [`Precision::Bf16`]
    /// patchers).
    pub fn bf16_kernel(&self) -> Bf16Kernel {
        self.bf16_kernel
    }

    /// Switches the bf16 path to another kernel (e.g. the portable one, to compare).
    /// Returns false and keeps the current one when the CPU does not support `kernel`.
    pub fn set_bf16_kernel(&mut self, kernel: Bf16Kernel) -> bool {
        if kernel.is_supported() {
            self.bf16_kernel = kernel;
        }
        self.bf16_kernel == kernel
    }

    /// The experts in bf16, packed from the f32 weights on first use (about
    /// `K * 3 * d * d_e * 2` bytes; the f32 copies stay for f32 patchers). Thread-safe;
    /// [`Patcher::with_options`] calls it so that `patch` never packs.
    pub(crate) fn bf16_experts(&self) -> &[Bf16Expert] {
        self.bf16_experts.get_or_init(|| {
            self.experts
                .iter()
                .map(|e| Bf16Expert {
                    gate_up: PackedBf16GateUp::from_packed(&e.gate_up),
                    down: PackedBf16Matrix::from_packed(&e.down),
                })
                .collect()
        })
    }

    /// The experts split into `parts` column shards for a `parts`-thread patcher (built on
    /// first use for that count, then shared; see [`split`]).
    pub(crate) fn split_experts(&self, parts: usize) -> Arc<SplitExperts> {
        let mut cache = self
            .split_experts
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(found) = cache.iter().find(|s| s.parts() == parts) {
            return Arc::clone(found);
        }
        let split = Arc::new(SplitExperts::new(parts, self.dims.expert_dim));
        cache.push(Arc::clone(&split));
        split
    }

    /// The dtype the expert weights are stored in (that of the file's largest tensor;
    /// every tensor is decoded to f32 at load).
    pub fn stored_dtype(&self) -> WeightDtype {
        let largest = self
            .tensors
            .iter()
            .max_by_key(|t| t.shape.iter().product::<usize>());
        match largest.map(|t| t.dtype.as_str()) {
            Some("BF16") => WeightDtype::BF16,
            Some("F16") => WeightDtype::F16,
            _ => WeightDtype::F32,
        }
    }

    /// Whether the file carries the frozen projection `W_v` (`action_proj`).
    pub fn has_action_proj(&self) -> bool {
        self.action_proj.is_some()
    }
}

impl std::fmt::Debug for Reb {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Reb")
            .field("dims", &self.dims)
            .field("config", &self.config)
            .field("kernel", &self.kernel)
            .field("bf16_kernel", &self.bf16_kernel)
            .field("int8_kernel", &self.int8_kernel)
            .finish_non_exhaustive()
    }
}
