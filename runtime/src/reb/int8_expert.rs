//! [`Precision::Int8`](super::Precision::Int8): the expert step with int8 GEMMs
//! (`kernels::int8`). `Z` is quantized per row, gate and up run as one int8 GEMM with
//! the SwiGLU epilogue in f32, the hidden layer is quantized per row, and the down
//! projection gives `dZ` in f32. Weights are quantized per output channel once per REB.

use super::{Expert, Reb, RebDims};
use crate::kernels::{
    int8_row_stride, int8_scratch_rows, Int8Kernel, PackedInt8GateUp, PackedInt8Matrix,
};

/// One SwiGLU expert with int8 weights (per-output-channel scales).
pub(crate) struct Int8Expert {
    gate_up: PackedInt8GateUp,
    down: PackedInt8Matrix,
}

impl Int8Expert {
    fn quantize(expert: &Expert) -> Self {
        Self {
            gate_up: PackedInt8GateUp::from_packed(&expert.gate_up),
            down: PackedInt8Matrix::from_packed(&expert.down),
        }
    }
}

impl Reb {
    /// The int8 kernel chosen for this CPU at load (used by [`Precision::Int8`]
    /// patchers).
    ///
    /// [`Precision::Int8`]: super::Precision::Int8
    pub fn int8_kernel(&self) -> Int8Kernel {
        self.int8_kernel
    }

    /// Switches the int8 path to another kernel (e.g. the portable one, to compare).
    /// Returns false and keeps the current one when the CPU does not support `kernel`.
    pub fn set_int8_kernel(&mut self, kernel: Int8Kernel) -> bool {
        if kernel.is_supported() {
            self.int8_kernel = kernel;
        }
        self.int8_kernel == kernel
    }

    /// The experts in int8, quantized from the f32 weights on first use (about
    /// `K * 3 * d * d_e` bytes). Thread-safe; patcher creation calls it so that a patch
    /// never quantizes weights.
    pub(crate) fn int8_experts(&self) -> &[Int8Expert] {
        self.int8_experts
            .get_or_init(|| self.experts.iter().map(Int8Expert::quantize).collect())
    }
}

/// Quantizes the REB's int8 experts (once per REB) when an int8 patcher is created, so
/// `patch` never does; warns when only the portable int8 kernel runs here.
pub(crate) fn prepare(reb: &Reb) {
    if reb.int8_kernel == Int8Kernel::Portable {
        tracing::warn!(
            "int8 precision on a CPU without AMX-INT8 or AVX2 runs the portable int8 \
             kernel, many times slower than f32 here"
        );
    }
    reb.int8_experts();
}

/// The scratch of an int8 patcher, allocated when it is created (empty otherwise).
#[derive(Default)]
pub(crate) struct Int8Scratch {
    /// `Z` quantized (`int8_scratch_rows(max_rows) * int8_row_stride(d)`).
    hidden: Vec<i8>,
    /// Its per-row scales (`max_rows`).
    hidden_scales: Vec<f32>,
    /// The SwiGLU layer in f32 (`max_rows * d_e`).
    expert_hidden: Vec<f32>,
    /// The SwiGLU layer quantized (`int8_scratch_rows(max_rows) * int8_row_stride(d_e)`).
    expert_hidden_q: Vec<i8>,
    /// Its per-row scales (`max_rows`).
    expert_scales: Vec<f32>,
}

impl Int8Scratch {
    /// Scratch for up to `max_rows` rows of a REB with `dims`.
    pub(crate) fn new(dims: RebDims, max_rows: usize) -> Self {
        let (d, d_e) = (dims.hidden_dim, dims.expert_dim);
        let rows = int8_scratch_rows(max_rows);
        Self {
            hidden: vec![0; rows * int8_row_stride(d)],
            hidden_scales: vec![0.0; max_rows],
            expert_hidden: vec![0.0; max_rows * d_e],
            expert_hidden_q: vec![0; rows * int8_row_stride(d_e)],
            expert_scales: vec![0.0; max_rows],
        }
    }
}

/// `dZ` of expert `index` on `rows` rows of `hidden` into `delta` (row-major, `d`
/// wide). Allocation-free.
///
/// # Panics
/// If `rows` exceeds the scratch (the patcher validates rows first).
pub(crate) fn delta(
    reb: &Reb,
    index: usize,
    hidden: &[f32],
    rows: usize,
    scratch: &mut Int8Scratch,
    delta: &mut [f32],
) {
    let expert = &reb.int8_experts()[index];
    let kernel = reb.int8_kernel;
    let s = scratch;
    let dims = reb.dims();
    kernel.quantize(
        hidden,
        rows,
        dims.hidden_dim,
        &mut s.hidden,
        &mut s.hidden_scales,
    );
    kernel.swiglu(
        &s.hidden,
        &s.hidden_scales,
        rows,
        &expert.gate_up,
        &mut s.expert_hidden,
    );
    kernel.quantize(
        &s.expert_hidden,
        rows,
        dims.expert_dim,
        &mut s.expert_hidden_q,
        &mut s.expert_scales,
    );
    kernel.matmul(
        &s.expert_hidden_q,
        &s.expert_scales,
        rows,
        &expert.down,
        delta,
    );
}
