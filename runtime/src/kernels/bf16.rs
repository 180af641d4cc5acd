//! The opt-in bf16 compute path: weights stored as bf16, activations rounded to bf16 per
//! call, products accumulated in f32 (the `vdpbf16ps` contract).
//!
//! Layout: a weight `[out, in]` is packed into 16-column panels like [`PackedMatrix`],
//! but each 64-byte lane holds one *pair* of input positions for the 16 columns,
//! interleaved as `[W[c][2q], W[c][2q+1]]` per column `c` ([`PairLane`]), which is the
//! operand `_mm512_dpbf16_ps` multiplies with a broadcast pair `[x[2q], x[2q+1]]`.
//! Activations are row-major bf16 with the row width rounded up to even
//! ([`bf16_row_stride`]); the padding column is zero.
//!
//! The kernel is chosen once ([`Bf16Kernel::detect`]): AMX-BF16 tiles where the CPU and
//! the OS allow them, else AVX512-BF16, else AVX2+FMA (bf16 widened to f32 in registers),
//! otherwise a portable kernel. The last two compute with the same bf16-rounded weights
//! and activations in f32, in the same order as `vdpbf16ps` (per pair: odd product, then
//! even), so all three agree to the last bit of the accumulation on ordinary inputs.

use super::{silu, PackedGateUp, PackedMatrix, PANEL};
use half::bf16;

/// One 64-byte lane of a bf16 panel: input pair `q` of 16 output columns, element
/// `2c + j` holding `W[c][2q + j]`.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
pub struct PairLane(pub [bf16; 2 * PANEL]);

impl Default for PairLane {
    fn default() -> Self {
        Self([bf16::ZERO; 2 * PANEL])
    }
}

/// Row stride (in bf16 elements) of bf16 activations with `cols` columns: `cols`
/// rounded up to even, so every row is a whole number of input pairs, plus one cache
/// line (32 elements) when that stride is a multiple of 512 bytes: such a stride (d =
/// 1024 is 2048 bytes) maps the 16 rows of an AMX A tile to 2 of the 64 L1 sets, so
/// the rows evict each other; 2112 bytes spreads them over 16 sets. The padding
/// columns are zero and never read.
pub fn bf16_row_stride(cols: usize) -> usize {
    let even = cols.next_multiple_of(2);
    if even > 0 && (2 * even).is_multiple_of(512) {
        even + 32
    } else {
        even
    }
}

/// Rows to allocate for bf16 activation scratch that will hold up to `rows` rows:
/// `rows` (the AMX kernels configure their tiles to the rows they compute, so no kernel
/// reads past them; kept so callers size scratch in one place).
pub fn bf16_scratch_rows(rows: usize) -> usize {
    rows
}

/// A weight matrix `[out, in]` rounded to bf16 and packed in k-pair panels for
/// `Y = X W^T` with the bf16 kernels.
pub struct PackedBf16Matrix {
    out_dim: usize,
    in_dim: usize,
    /// `in_dim.div_ceil(2)`: lanes per panel.
    pairs: usize,
    /// `panels * pairs` lanes; lane `p * pairs + q` holds pair `q` of panel `p`.
    lanes: Vec<PairLane>,
}

impl PackedBf16Matrix {
    /// Packs a row-major `[out_dim, in_dim]` f32 matrix, rounding each weight to the
    /// nearest bf16 (ties to even).
    ///
    /// # Panics
    /// If `weights.len() != out_dim * in_dim` (callers validate shapes first).
    pub fn pack(weights: &[f32], out_dim: usize, in_dim: usize) -> Self {
        Self::from_packed(&PackedMatrix::pack(weights, out_dim, in_dim))
    }

    /// The bf16 copy of an f32 packed matrix (the REB keeps only packed weights).
    pub fn from_packed(w: &PackedMatrix) -> Self {
        let (in_dim, panels) = (w.in_dim(), w.panels());
        let pairs = in_dim.div_ceil(2);
        let mut lanes = vec![PairLane::default(); panels * pairs];
        for p in 0..panels {
            let src = w.panel(p);
            for (q, lane) in lanes[p * pairs..(p + 1) * pairs].iter_mut().enumerate() {
                for j in 0..2 {
                    let Some(column) = src.get(2 * q + j) else {
                        continue; // the padding position of an odd in_dim stays zero
                    };
                    for c in 0..PANEL {
                        lane.0[2 * c + j] = bf16::from_f32(column.0[c]);
                    }
                }
            }
        }
        Self {
            out_dim: w.out_dim(),
            in_dim,
            pairs,
            lanes,
        }
    }

    /// Number of output columns (`out` of the `[out, in]` weight).
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Number of input columns (`in` of the `[out, in]` weight).
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Input pairs per panel (`in_dim` rounded up, halved).
    pub fn pairs(&self) -> usize {
        self.pairs
    }

    /// Number of 16-column panels.
    pub fn panels(&self) -> usize {
        self.out_dim.div_ceil(PANEL)
    }

    /// Panel `p` as `pairs` lanes.
    pub(super) fn panel(&self, p: usize) -> &[PairLane] {
        &self.lanes[p * self.pairs..(p + 1) * self.pairs]
    }

    /// Element `W[o][k]` as stored (for tests and slow paths).
    pub fn get(&self, o: usize, k: usize) -> bf16 {
        self.lanes[(o / PANEL) * self.pairs + k / 2].0[2 * (o % PANEL) + k % 2]
    }
}

/// Gate and up weights of a SwiGLU layer in bf16, interleaved by panel as in
/// [`PackedGateUp`] (panel `2p` is gate panel `p`, `2p + 1` up panel `p`).
pub struct PackedBf16GateUp {
    hidden_dim: usize,
    interleaved: PackedBf16Matrix,
}

impl PackedBf16GateUp {
    /// Packs row-major `gate` and `up`, both `[hidden_dim, in_dim]`, rounded to bf16.
    ///
    /// # Panics
    /// If a slice length is not `hidden_dim * in_dim` (callers validate shapes first).
    pub fn pack(gate: &[f32], up: &[f32], hidden_dim: usize, in_dim: usize) -> Self {
        Self::from_packed(&PackedGateUp::pack(gate, up, hidden_dim, in_dim))
    }

    /// The bf16 copy of an f32 packed gate/up pair.
    pub fn from_packed(w: &PackedGateUp) -> Self {
        Self {
            hidden_dim: w.hidden_dim(),
            interleaved: PackedBf16Matrix::from_packed(&w.interleaved),
        }
    }

    /// Width of the hidden layer (`d_e`).
    pub fn hidden_dim(&self) -> usize {
        self.hidden_dim
    }

    /// Width of the input (`d`).
    pub fn in_dim(&self) -> usize {
        self.interleaved.in_dim
    }

    /// Input pairs per panel.
    pub fn pairs(&self) -> usize {
        self.interleaved.pairs
    }

    /// Gate weight `[o][k]` as stored (for tests).
    pub fn gate(&self, o: usize, k: usize) -> bf16 {
        self.interleaved
            .get((2 * (o / PANEL)) * PANEL + o % PANEL, k)
    }

    /// Up weight `[o][k]` as stored (for tests).
    pub fn up(&self, o: usize, k: usize) -> bf16 {
        self.interleaved
            .get((2 * (o / PANEL) + 1) * PANEL + o % PANEL, k)
    }

    /// Gate and up panel `p`.
    pub(super) fn panels(&self, p: usize) -> (&[PairLane], &[PairLane]) {
        (
            self.interleaved.panel(2 * p),
            self.interleaved.panel(2 * p + 1),
        )
    }
}

/// Which micro-kernel family runs the bf16 GEMMs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16Kernel {
    /// AMX-BF16 tiles (`tdpbf16ps`, 32 rows x 32 columns per block), with the AVX512-BF16
    /// epilogue; Linux only. Weights whose input width is not a multiple of 32 use the
    /// AVX512-BF16 kernel.
    Amx,
    /// AVX512-BF16 micro-kernels (10 rows x 32 columns per tile, `vdpbf16ps`).
    Avx512Bf16,
    /// AVX2+FMA micro-kernels: bf16 widened to f32, multiplied with FMAs (6 rows x 16
    /// columns per tile); bit-identical to the portable kernel, at the f32 kernels' speed.
    Avx2,
    /// Portable loops: the same bf16-rounded operands multiplied and summed in f32.
    Portable,
}

impl Bf16Kernel {
    /// The fastest bf16 kernel this CPU supports; `FAILPATCH_KERNEL=portable` forces the
    /// portable one (read once, at load).
    pub fn detect() -> Self {
        if std::env::var("FAILPATCH_KERNEL").is_ok_and(|v| v == "portable") {
            return Bf16Kernel::Portable;
        }
        [Bf16Kernel::Amx, Bf16Kernel::Avx512Bf16, Bf16Kernel::Avx2]
            .into_iter()
            .find(|k| k.is_supported())
            .unwrap_or(Bf16Kernel::Portable)
    }

    /// Whether this CPU can run the kernel.
    pub fn is_supported(self) -> bool {
        match self {
            Bf16Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Bf16Kernel::Avx512Bf16 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512bf16")
            }
            #[cfg(target_arch = "x86_64")]
            Bf16Kernel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
            Bf16Kernel::Amx => {
                Bf16Kernel::Avx512Bf16.is_supported() && super::amx_bf16::is_available()
            }
            #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
            Bf16Kernel::Amx => false,
            #[cfg(not(target_arch = "x86_64"))]
            Bf16Kernel::Avx512Bf16 | Bf16Kernel::Avx2 => false,
        }
    }

    /// A short name for logs and benchmark tables.
    pub fn name(self) -> &'static str {
        match self {
            Bf16Kernel::Amx => "amx-bf16",
            Bf16Kernel::Avx512Bf16 => "avx512bf16",
            Bf16Kernel::Avx2 => "avx2-bf16",
            Bf16Kernel::Portable => "bf16-portable",
        }
    }

    /// Rounds `rows` rows of `cols` f32 values (row-major, stride `cols`) to bf16 (to
    /// nearest, ties to even) into `out` with row stride [`bf16_row_stride`]`(cols)`;
    /// the padding column of an odd `cols` is written as zero.
    ///
    /// # Panics
    /// If a slice is shorter than `rows` rows (callers size scratch at load).
    pub fn convert(self, x: &[f32], rows: usize, cols: usize, out: &mut [bf16]) {
        let stride = bf16_row_stride(cols);
        assert!(x.len() >= rows * cols && out.len() >= rows * stride);
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx512Bf16` is only used after `is_supported` (see `detect` and
            // `Reb::set_bf16_kernel`), and the slice lengths are checked above.
            Bf16Kernel::Avx512Bf16 | Bf16Kernel::Amx => unsafe {
                super::avx512_bf16::convert(x, rows, cols, out)
            },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx2` is only used after `is_supported`; lengths checked above.
            Bf16Kernel::Avx2 => unsafe { super::avx2_bf16::convert(x, rows, cols, out) },
            _ => convert_portable(x, rows, cols, out),
        }
    }

    /// `out[r][o] = sum_k x[r][k] * W[o][k] (+ bias[o])` in f32 from bf16 operands.
    ///
    /// `x` has row stride [`bf16_row_stride`]`(w.in_dim())`, `out` row stride
    /// `w.out_dim()`.
    ///
    /// # Panics
    /// If a slice is shorter than `rows` rows (callers size scratch at load).
    pub fn matmul(
        self,
        x: &[bf16],
        rows: usize,
        w: &PackedBf16Matrix,
        bias: Option<&[f32]>,
        out: &mut [f32],
    ) {
        assert!(x.len() >= rows * bf16_row_stride(w.in_dim) && out.len() >= rows * w.out_dim);
        assert!(bias.is_none_or(|b| b.len() == w.out_dim));
        match self {
            #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
            // SAFETY: `Amx` is only used after `is_supported` (AMX granted, AVX512-BF16),
            // its input width is whole tile steps, and the slice lengths are checked.
            Bf16Kernel::Amx if amx_fits(w.pairs) => unsafe {
                super::amx_bf16::matmul(x, rows, w, bias, out)
            },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `convert` (`Amx` implies AVX512-BF16).
            Bf16Kernel::Avx512Bf16 | Bf16Kernel::Amx => unsafe {
                super::avx512_bf16::matmul(x, rows, w, bias, out)
            },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `convert`.
            Bf16Kernel::Avx2 => unsafe { super::avx2_bf16::matmul(x, rows, w, bias, out) },
            _ => matmul_portable(x, rows, w, bias, out),
        }
    }

    /// The fused SwiGLU hidden layer from bf16 operands, rounded to bf16 for the down
    /// projection: `out[r][j] = bf16(SiLU(x_r . gate_j) * (x_r . up_j))`.
    ///
    /// `x` has row stride [`bf16_row_stride`]`(w.in_dim())`; `out` has row stride
    /// [`bf16_row_stride`]`(w.hidden_dim())`, and its padding columns are not written
    /// (keep them zero).
    ///
    /// # Panics
    /// If a slice is too short.
    pub fn swiglu(self, x: &[bf16], rows: usize, w: &PackedBf16GateUp, out: &mut [bf16]) {
        let stride = bf16_row_stride(w.hidden_dim);
        assert!(x.len() >= rows * bf16_row_stride(w.in_dim()) && out.len() >= rows * stride);
        match self {
            #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
            // SAFETY: `Amx` is only used after `is_supported` (AMX granted, AVX512-BF16),
            // its input width is whole tile steps, and the slice lengths are checked.
            Bf16Kernel::Amx if amx_fits(w.pairs()) => unsafe {
                super::amx_bf16::swiglu(x, rows, w, out)
            },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `convert` (`Amx` implies AVX512-BF16).
            Bf16Kernel::Avx512Bf16 | Bf16Kernel::Amx => unsafe {
                super::avx512_bf16::swiglu(x, rows, w, out)
            },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `convert`.
            Bf16Kernel::Avx2 => unsafe { super::avx2_bf16::swiglu(x, rows, w, out) },
            _ => swiglu_portable(x, rows, w, out),
        }
    }
}

/// Whether the AMX kernels take a weight with `pairs` input pairs (whole tile steps).
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn amx_fits(pairs: usize) -> bool {
    pairs.is_multiple_of(super::amx_bf16::PAIRS_PER_STEP)
}

/// Rows per tile of the portable kernels.
const MR: usize = 4;

fn convert_portable(x: &[f32], rows: usize, cols: usize, out: &mut [bf16]) {
    let stride = bf16_row_stride(cols);
    for r in 0..rows {
        let dst = &mut out[r * stride..(r + 1) * stride];
        for (o, &v) in dst.iter_mut().zip(&x[r * cols..(r + 1) * cols]) {
            *o = bf16::from_f32(v);
        }
        dst[cols..].fill(bf16::ZERO);
    }
}

/// Accumulates rows `r0..r0+MR` of `x` (stride `ldx`) against `panel`;
/// rows past `rows` repeat the last row (their results are discarded). Per pair the
/// odd product is added before the even one, as `vdpbf16ps` does.
#[inline(always)]
fn accumulate(
    x: &[bf16],
    ldx: usize,
    rows: usize,
    r0: usize,
    panel: &[PairLane],
) -> [[f32; PANEL]; MR] {
    let row: [&[bf16]; MR] = std::array::from_fn(|r| {
        let r = (r0 + r).min(rows - 1);
        &x[r * ldx..][..2 * panel.len()]
    });
    let mut acc = [[0.0f32; PANEL]; MR];
    for (q, lane) in panel.iter().enumerate() {
        let even: [f32; PANEL] = std::array::from_fn(|c| lane.0[2 * c].to_f32());
        let odd: [f32; PANEL] = std::array::from_fn(|c| lane.0[2 * c + 1].to_f32());
        for (acc_r, row_r) in acc.iter_mut().zip(&row) {
            let (a0, a1) = (row_r[2 * q].to_f32(), row_r[2 * q + 1].to_f32());
            for c in 0..PANEL {
                acc_r[c] = (acc_r[c] + a1 * odd[c]) + a0 * even[c];
            }
        }
    }
    acc
}

fn matmul_portable(
    x: &[bf16],
    rows: usize,
    w: &PackedBf16Matrix,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (n, ldx) = (w.out_dim, bf16_row_stride(w.in_dim));
    for p in 0..w.panels() {
        let cols = (n - p * PANEL).min(PANEL);
        for r0 in (0..rows).step_by(MR) {
            let acc = accumulate(x, ldx, rows, r0, w.panel(p));
            for (r, acc_r) in acc.iter().enumerate().take(rows - r0) {
                let dst = &mut out[(r0 + r) * n + p * PANEL..][..cols];
                for (c, d) in dst.iter_mut().enumerate() {
                    *d = acc_r[c] + bias.map_or(0.0, |b| b[p * PANEL + c]);
                }
            }
        }
    }
}

fn swiglu_portable(x: &[bf16], rows: usize, w: &PackedBf16GateUp, out: &mut [bf16]) {
    let n = w.hidden_dim;
    let (stride, ldx) = (bf16_row_stride(n), bf16_row_stride(w.in_dim()));
    for p in 0..n.div_ceil(PANEL) {
        let cols = (n - p * PANEL).min(PANEL);
        let (gate, up) = w.panels(p);
        for r0 in (0..rows).step_by(MR) {
            let g = accumulate(x, ldx, rows, r0, gate);
            let u = accumulate(x, ldx, rows, r0, up);
            for r in 0..(rows - r0).min(MR) {
                let dst = &mut out[(r0 + r) * stride + p * PANEL..][..cols];
                for (c, d) in dst.iter_mut().enumerate() {
                    *d = bf16::from_f32(silu(g[r][c]) * u[r][c]);
                }
            }
        }
    }
}
