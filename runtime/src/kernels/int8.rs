//! The opt-in int8 compute path: weights quantized once per output channel, activations
//! per row per call, products summed exactly in i32, dequantized in f32.
//!
//! Quantization is symmetric: for a weight row (an output channel) or an activation row
//! `v`, `s = max|v| / 127` and `q = round_half_even(v * (127 / max|v|))` in -127..=127
//! (an all-zero row has `s = 0`, `q = 0`). A GEMM output is
//! `(acc as f32) * (s_x[r] * s_w[c])` with `acc = sum_k q_x[r][k] * q_w[c][k]` (exact in
//! i32: at most 127 * 127 * in_dim).
//!
//! Layout: a weight is packed in 16-column panels of [`QuadLane`]s; lane `q` of a panel
//! holds inputs `4q..4q + 4` of its 16 columns, element `4c + j` = `q_w[c][4q + j]`: one
//! row of an AMX-INT8 B tile. The input width is padded with zeros to whole tile steps
//! (64 inputs), so every kernel takes every shape. Activations are row-major i8 with row
//! stride [`int8_row_stride`]; their padding columns are written as zero.
//!
//! The kernel is chosen once ([`Int8Kernel::detect`]): AMX-INT8 tiles where the CPU and
//! the OS allow them, else AVX2, else a portable kernel. All compute the same integer
//! sums and run the same f32 epilogue (the dequantization above, SiLU with the exp polynomial of the
//! AVX-512 kernels, [`silu_exact`]), so their results are bit-identical.

use super::{PackedGateUp, PackedMatrix, EXP_LN2_HI, EXP_LN2_LO, EXP_POLY, PANEL};

/// Inputs per tile step (an AMX A tile row is 64 bytes); the padded input width of a
/// packed int8 weight is a multiple of it.
pub const INT8_STEP: usize = 64;

/// One 64-byte lane of an int8 panel: inputs `4q..4q + 4` of 16 output columns, element
/// `4c + j` holding `q_w[c][4q + j]`.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
pub struct QuadLane(pub [i8; 4 * PANEL]);

impl Default for QuadLane {
    fn default() -> Self {
        Self([0; 4 * PANEL])
    }
}

/// Row stride (in bytes) of int8 activations with `cols` columns: `cols` rounded up to
/// whole tile steps, plus one cache line when that is a multiple of 512 bytes (16 tile
/// rows at such a stride share 2 of the 64 L1 sets, as for [`super::bf16_row_stride`]).
pub fn int8_row_stride(cols: usize) -> usize {
    let padded = cols.next_multiple_of(INT8_STEP);
    if padded > 0 && padded.is_multiple_of(512) {
        padded + 64
    } else {
        padded
    }
}

/// Rows to allocate for int8 activation scratch holding up to `rows` rows: the AMX
/// kernel splits the rows into equal row tiles of at most 16 and reads the last tile's
/// padding rows (their results are discarded).
pub fn int8_scratch_rows(rows: usize) -> usize {
    rows + rows.div_ceil(16)
}

/// The row tiles of an AMX call over `rows` rows: `(tiles, rows per tile)`, equal
/// tiles of at most 16 rows (50 rows: 4 x 13).
pub(super) fn row_tiles(rows: usize) -> (usize, usize) {
    let tiles = rows.div_ceil(16);
    (tiles, rows.div_ceil(tiles.max(1)))
}

/// The symmetric quantization of one row: `(q scale multiplier 127 / max, scale)`, both 0
/// for an all-zero row.
#[inline]
pub(super) fn row_scale(max_abs: f32) -> (f32, f32) {
    if max_abs > 0.0 {
        (127.0 / max_abs, max_abs / 127.0)
    } else {
        (0.0, 0.0)
    }
}

/// `round_half_even(v * inv)` clamped to -127..=127 (the clamp only guards rounding of
/// the largest value).
#[inline]
fn quantize_value(v: f32, inv: f32) -> i8 {
    ((v * inv).round_ties_even() as i32).clamp(-127, 127) as i8
}

/// A weight matrix `[out, in]` quantized per output channel and packed in k-quad panels
/// for `Y = X W^T` with the int8 kernels.
pub struct PackedInt8Matrix {
    out_dim: usize,
    in_dim: usize,
    /// Lanes per panel: `in_dim` rounded up to tile steps, divided by 4.
    quads: usize,
    /// `panels * quads` lanes; lane `p * quads + q` holds quad `q` of panel `p`.
    lanes: Vec<QuadLane>,
    /// `s_w` per output column, `panels * 16` (padding columns 0).
    scales: Vec<f32>,
}

impl PackedInt8Matrix {
    /// Quantizes and packs a row-major `[out_dim, in_dim]` f32 matrix.
    ///
    /// # Panics
    /// If `weights.len() != out_dim * in_dim` (callers validate shapes first).
    pub fn pack(weights: &[f32], out_dim: usize, in_dim: usize) -> Self {
        Self::from_packed(&PackedMatrix::pack(weights, out_dim, in_dim))
    }

    /// The int8 copy of an f32 packed matrix (the REB keeps only packed weights).
    pub fn from_packed(w: &PackedMatrix) -> Self {
        let (in_dim, panels) = (w.in_dim(), w.panels());
        let quads = in_dim.next_multiple_of(INT8_STEP) / 4;
        let mut lanes = vec![QuadLane::default(); panels * quads];
        let mut scales = vec![0.0f32; panels * PANEL];
        for p in 0..panels {
            let src = w.panel(p);
            let mut max = [0.0f32; PANEL];
            for lane in src {
                for (m, &v) in max.iter_mut().zip(&lane.0) {
                    *m = m.max(v.abs());
                }
            }
            let inv: [f32; PANEL] = std::array::from_fn(|c| {
                let (inv, scale) = row_scale(max[c]);
                scales[p * PANEL + c] = scale;
                inv
            });
            for (k, lane) in src.iter().enumerate() {
                let dst = &mut lanes[p * quads + k / 4];
                for (c, (&v, &inv)) in lane.0.iter().zip(&inv).enumerate() {
                    dst.0[4 * c + k % 4] = quantize_value(v, inv);
                }
            }
        }
        Self {
            out_dim: w.out_dim(),
            in_dim,
            quads,
            lanes,
            scales,
        }
    }

    /// Number of output columns.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Number of input columns (before padding).
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Lanes per panel (the padded input width / 4; a multiple of 16).
    pub fn quads(&self) -> usize {
        self.quads
    }

    /// Number of 16-column panels.
    pub fn panels(&self) -> usize {
        self.out_dim.div_ceil(PANEL)
    }

    /// Panel `p` as `quads` lanes.
    pub(super) fn panel(&self, p: usize) -> &[QuadLane] {
        &self.lanes[p * self.quads..(p + 1) * self.quads]
    }

    /// The per-column scales of panel `p` (16 values).
    pub(super) fn panel_scales(&self, p: usize) -> &[f32] {
        &self.scales[p * PANEL..(p + 1) * PANEL]
    }

    /// Quantized weight `q_w[o][k]` (for tests).
    pub fn get(&self, o: usize, k: usize) -> i8 {
        self.lanes[(o / PANEL) * self.quads + k / 4].0[4 * (o % PANEL) + k % 4]
    }

    /// The scale `s_w[o]` of output column `o`.
    pub fn scale(&self, o: usize) -> f32 {
        self.scales[o]
    }
}

/// Gate and up weights of a SwiGLU layer in int8, interleaved by panel as in
/// [`PackedGateUp`] (panel `2p` is gate panel `p`, `2p + 1` up panel `p`).
pub struct PackedInt8GateUp {
    hidden_dim: usize,
    interleaved: PackedInt8Matrix,
}

impl PackedInt8GateUp {
    /// Quantizes and packs row-major `gate` and `up`, both `[hidden_dim, in_dim]`.
    ///
    /// # Panics
    /// If a slice length is not `hidden_dim * in_dim` (callers validate shapes first).
    pub fn pack(gate: &[f32], up: &[f32], hidden_dim: usize, in_dim: usize) -> Self {
        Self::from_packed(&PackedGateUp::pack(gate, up, hidden_dim, in_dim))
    }

    /// The int8 copy of an f32 packed gate/up pair.
    pub fn from_packed(w: &PackedGateUp) -> Self {
        Self {
            hidden_dim: w.hidden_dim(),
            interleaved: PackedInt8Matrix::from_packed(&w.interleaved),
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

    /// Lanes per panel.
    pub fn quads(&self) -> usize {
        self.interleaved.quads
    }

    /// The interleaved matrix (panel `2p` gate, `2p + 1` up).
    pub(super) fn interleaved(&self) -> &PackedInt8Matrix {
        &self.interleaved
    }

    fn column(o: usize) -> (usize, usize) {
        (
            (2 * (o / PANEL)) * PANEL + o % PANEL,
            (2 * (o / PANEL) + 1) * PANEL + o % PANEL,
        )
    }

    /// Quantized gate weight `[o][k]` and its scale (for tests).
    pub fn gate(&self, o: usize, k: usize) -> (i8, f32) {
        let c = Self::column(o).0;
        (self.interleaved.get(c, k), self.interleaved.scale(c))
    }

    /// Quantized up weight `[o][k]` and its scale (for tests).
    pub fn up(&self, o: usize, k: usize) -> (i8, f32) {
        let c = Self::column(o).1;
        (self.interleaved.get(c, k), self.interleaved.scale(c))
    }
}

/// Which kernel family runs the int8 GEMMs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Int8Kernel {
    /// AMX-INT8 tiles (`tdpbssd`, up to 64 rows x 16 columns per block) with an AVX-512
    /// epilogue and quantization; Linux only. Not yet run on an AMX host: opt-in (see
    /// [`Int8Kernel::detect`]).
    Amx,
    /// AVX2 (`vpmaddwd` on sign-extended operands, up to 2 rows x 16 columns per tile)
    /// with the portable epilogue.
    Avx2,
    /// Portable loops: the same integer sums and f32 epilogue.
    Portable,
}

impl Int8Kernel {
    /// The fastest int8 kernel this CPU supports, except AMX-INT8: that kernel was written
    /// on a machine without AMX and has not run yet, so it is taken only with
    /// `FAILPATCH_INT8_AMX=1` (or `Reb::set_int8_kernel`; the tests run it wherever the CPU
    /// has it) until it has passed them on an AMX host. `FAILPATCH_KERNEL=portable` forces
    /// the portable one (read once, at load).
    pub fn detect() -> Self {
        if std::env::var("FAILPATCH_KERNEL").is_ok_and(|v| v == "portable") {
            return Int8Kernel::Portable;
        }
        let amx = std::env::var("FAILPATCH_INT8_AMX").is_ok_and(|v| v == "1");
        [Int8Kernel::Amx, Int8Kernel::Avx2]
            .into_iter()
            .filter(|&k| k != Int8Kernel::Amx || amx)
            .find(|k| k.is_supported())
            .unwrap_or(Int8Kernel::Portable)
    }

    /// Whether this CPU can run the kernel.
    pub fn is_supported(self) -> bool {
        match self {
            Int8Kernel::Portable => true,
            #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
            Int8Kernel::Amx => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && super::amx_int8::is_available()
            }
            #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
            Int8Kernel::Amx => false,
            #[cfg(target_arch = "x86_64")]
            Int8Kernel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Int8Kernel::Avx2 => false,
        }
    }

    /// A short name for logs and benchmark tables.
    pub fn name(self) -> &'static str {
        match self {
            Int8Kernel::Amx => "amx-int8",
            Int8Kernel::Avx2 => "int8-avx2",
            Int8Kernel::Portable => "int8-portable",
        }
    }

    /// Quantizes `rows` rows of `cols` f32 values (row-major, stride `cols`) per row into
    /// `out` (row stride [`int8_row_stride`]`(cols)`, padding written as zero) and their
    /// scales into `scales[..rows]`.
    ///
    /// # Panics
    /// If a slice is shorter than `rows` rows (callers size scratch at load).
    pub fn quantize(self, x: &[f32], rows: usize, cols: usize, out: &mut [i8], scales: &mut [f32]) {
        let stride = int8_row_stride(cols);
        assert!(x.len() >= rows * cols && out.len() >= rows * stride && scales.len() >= rows);
        match self {
            #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
            // SAFETY: `Amx` is only used after `is_supported` (AVX-512F/BW), and the slice
            // lengths are checked above.
            Int8Kernel::Amx => unsafe { super::amx_int8::quantize(x, rows, cols, out, scales) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx2` is only used after `is_supported`; the lengths are checked.
            Int8Kernel::Avx2 => unsafe { super::avx2_int8::quantize(x, rows, cols, out, scales) },
            _ => quantize_portable(x, rows, cols, out, scales),
        }
    }

    /// `out[r][o] = (sum_k q_x[r][k] * q_w[o][k]) * (s_x[r] * s_w[o])`.
    ///
    /// `x` has row stride [`int8_row_stride`]`(w.in_dim())` and
    /// [`int8_scratch_rows`]`(rows)` rows; `out` has row stride `w.out_dim()`.
    ///
    /// # Panics
    /// If a slice is too short (callers size scratch at load).
    pub fn matmul(
        self,
        x: &[i8],
        x_scales: &[f32],
        rows: usize,
        w: &PackedInt8Matrix,
        out: &mut [f32],
    ) {
        let ldx = int8_row_stride(w.in_dim);
        assert!(x.len() >= int8_scratch_rows(rows) * ldx && x_scales.len() >= rows);
        assert!(out.len() >= rows * w.out_dim);
        match self {
            #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
            // SAFETY: `Amx` is only used after `is_supported`; the lengths are checked.
            Int8Kernel::Amx => unsafe { super::amx_int8::matmul(x, x_scales, rows, w, out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `quantize`.
            Int8Kernel::Avx2 => unsafe { super::avx2_int8::matmul(x, x_scales, rows, w, out) },
            _ => matmul_portable(x, x_scales, rows, w, out),
        }
    }

    /// The SwiGLU hidden layer in f32, `out[r][j] = SiLU(g) * u` with `g`, `u` the
    /// dequantized gate and up outputs; `out` has row stride `w.hidden_dim()`.
    ///
    /// # Panics
    /// As for [`Int8Kernel::matmul`].
    pub fn swiglu(
        self,
        x: &[i8],
        x_scales: &[f32],
        rows: usize,
        w: &PackedInt8GateUp,
        out: &mut [f32],
    ) {
        let ldx = int8_row_stride(w.in_dim());
        assert!(x.len() >= int8_scratch_rows(rows) * ldx && x_scales.len() >= rows);
        assert!(out.len() >= rows * w.hidden_dim);
        match self {
            #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
            // SAFETY: as in `matmul`.
            Int8Kernel::Amx => unsafe { super::amx_int8::swiglu(x, x_scales, rows, w, out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `quantize`.
            Int8Kernel::Avx2 => unsafe { super::avx2_int8::swiglu(x, x_scales, rows, w, out) },
            _ => swiglu_portable(x, x_scales, rows, w, out),
        }
    }
}

/// `SiLU(g) = g / (1 + exp(-g))` with the exp polynomial of the AVX-512 kernels
/// (Cephes, degree 6, argument clamped to +-100), step for step in scalar f32, so the
/// portable and the AMX epilogues agree to the bit.
#[inline]
pub fn silu_exact(g: f32) -> f32 {
    g / (1.0 + exp_poly(-g))
}

/// The scalar twin of `avx512::exp` (same constants, fused multiply-adds, rounding).
#[inline]
fn exp_poly(x: f32) -> f32 {
    let x = x.clamp(-100.0, 100.0);
    let n = (x * std::f32::consts::LOG2_E).round_ties_even();
    let r = (-n).mul_add(EXP_LN2_HI, x);
    let r = (-n).mul_add(EXP_LN2_LO, r);
    let mut p = EXP_POLY[0];
    for &c in &EXP_POLY[1..] {
        p = p.mul_add(r, c);
    }
    let y = p.mul_add(r * r, r + 1.0);
    scalef(y, n as i32)
}

/// `y * 2^n` rounded once, as `vscalefps` (|n| <= 145 here, `y` in [0.5, 2]).
#[inline]
fn scalef(y: f32, n: i32) -> f32 {
    let pow2 = |n: i32| -> f32 {
        if n >= -126 {
            f32::from_bits(((n + 127) as u32) << 23)
        } else {
            f32::from_bits(1u32 << (n + 149).max(0))
        }
    };
    match n {
        // 2^128 is not an f32: y * 2 is exact, then one rounding.
        128 => (y * 2.0) * pow2(127),
        // y >= 0.5, so y * 2^n overflows.
        129.. => y * f32::INFINITY,
        _ => y * pow2(n),
    }
}

#[inline(always)]
pub(super) fn quantize_portable(
    x: &[f32],
    rows: usize,
    cols: usize,
    out: &mut [i8],
    scales: &mut [f32],
) {
    let stride = int8_row_stride(cols);
    for r in 0..rows {
        let src = &x[r * cols..(r + 1) * cols];
        let max = src.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let (inv, scale) = row_scale(max);
        scales[r] = scale;
        let dst = &mut out[r * stride..(r + 1) * stride];
        for (o, &v) in dst.iter_mut().zip(src) {
            *o = quantize_value(v, inv);
        }
        dst[cols..].fill(0);
    }
}

/// The exact integer sums of row `x_row` (padded width) against `panel`.
#[inline]
fn accumulate(x_row: &[i8], panel: &[QuadLane]) -> [i32; PANEL] {
    let mut acc = [0i32; PANEL];
    for (q, lane) in panel.iter().enumerate() {
        let a: [i16; 4] = std::array::from_fn(|j| x_row[4 * q + j] as i16);
        for (c, acc_c) in acc.iter_mut().enumerate() {
            let w = &lane.0[4 * c..4 * c + 4];
            // Products of two i8 fit i16; pairs of them fit i32 (the `pmaddwd` shape).
            let pair = |j: usize| (a[j] * w[j] as i16) as i32 + (a[j + 1] * w[j + 1] as i16) as i32;
            *acc_c += pair(0) + pair(2);
        }
    }
    acc
}

/// The dequantized outputs of one row against panel `p` of `w` (16 values).
#[inline]
fn dequantized(x_row: &[i8], s_x: f32, w: &PackedInt8Matrix, p: usize) -> [f32; PANEL] {
    let acc = accumulate(x_row, w.panel(p));
    let s_w = w.panel_scales(p);
    std::array::from_fn(|c| acc[c] as f32 * (s_x * s_w[c]))
}

fn matmul_portable(x: &[i8], x_scales: &[f32], rows: usize, w: &PackedInt8Matrix, out: &mut [f32]) {
    let (n, ldx) = (w.out_dim, int8_row_stride(w.in_dim));
    // Panels outer: a panel stays in L1 over the rows.
    for p in 0..w.panels() {
        let cols = (n - p * PANEL).min(PANEL);
        for r in 0..rows {
            let x_row = &x[r * ldx..][..4 * w.quads];
            let y = dequantized(x_row, x_scales[r], w, p);
            out[r * n + p * PANEL..][..cols].copy_from_slice(&y[..cols]);
        }
    }
}

fn swiglu_portable(x: &[i8], x_scales: &[f32], rows: usize, w: &PackedInt8GateUp, out: &mut [f32]) {
    let (n, ldx) = (w.hidden_dim, int8_row_stride(w.in_dim()));
    let m = &w.interleaved;
    for p in 0..n.div_ceil(PANEL) {
        let cols = (n - p * PANEL).min(PANEL);
        for r in 0..rows {
            let x_row = &x[r * ldx..][..4 * m.quads];
            let g = dequantized(x_row, x_scales[r], m, 2 * p);
            let u = dequantized(x_row, x_scales[r], m, 2 * p + 1);
            for (c, o) in out[r * n + p * PANEL..][..cols].iter_mut().enumerate() {
                *o = silu_exact(g[c]) * u[c];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    }

    /// The int8 kernels this CPU runs, announced (FAILPATCH_REQUIRE_KERNELS applies).
    fn kernels() -> Vec<Int8Kernel> {
        let all = [Int8Kernel::Amx, Int8Kernel::Avx2, Int8Kernel::Portable];
        super::super::test_kernels::int8_kernels("int8 unit tests", &all)
    }

    /// The definition, from scratch: per-row max, scale, rounded quotients.
    fn quantize_reference(v: &[f32]) -> (Vec<i8>, f32) {
        let max = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        if max == 0.0 {
            return (vec![0; v.len()], 0.0);
        }
        let inv = 127.0 / max;
        let q = v
            .iter()
            .map(|&x| (x * inv).round_ties_even() as i8)
            .collect();
        (q, max / 127.0)
    }

    #[test]
    fn packing_quantizes_each_output_channel_and_pads_with_zeros() {
        let mut seed = 3;
        let (out_dim, in_dim) = (21, 70);
        let mut w: Vec<f32> = (0..out_dim * in_dim).map(|_| lcg(&mut seed)).collect();
        w[5 * in_dim..6 * in_dim].fill(0.0); // an all-zero channel
        let packed = PackedInt8Matrix::pack(&w, out_dim, in_dim);
        assert_eq!((packed.quads(), packed.panels()), (32, 2));
        for o in 0..out_dim {
            let (q, scale) = quantize_reference(&w[o * in_dim..(o + 1) * in_dim]);
            assert_eq!(packed.scale(o), scale, "row {o}");
            for (k, &q) in q.iter().enumerate() {
                assert_eq!(packed.get(o, k), q, "({o}, {k})");
            }
            assert!((in_dim..128).all(|k| packed.get(o, k) == 0));
            // The largest weight maps to +-127.
            assert!(o == 5 || (0..in_dim).any(|k| packed.get(o, k).unsigned_abs() == 127));
        }
        let up: Vec<f32> = w.iter().map(|v| -2.0 * v).collect();
        let gate_up = PackedInt8GateUp::pack(&w, &up, out_dim, in_dim);
        let (q, s) = gate_up.gate(20, 6);
        assert_eq!((q, s), (packed.get(20, 6), packed.scale(20)));
        let (q, s) = gate_up.up(20, 6);
        assert_eq!((q, s), (-packed.get(20, 6), 2.0 * packed.scale(20)));
    }

    #[test]
    fn quantize_matches_the_definition_on_every_kernel() {
        let mut seed = 5;
        for &(rows, cols) in &[(1, 1), (3, 33), (2, 64), (5, 1023), (4, 704)] {
            let mut x: Vec<f32> = (0..rows * cols).map(|_| 8.0 * lcg(&mut seed)).collect();
            x[..cols].fill(0.0); // row 0: all zero
            if rows > 1 && cols > 2 {
                // Ties: with max 127, v * inv is exactly 2.5 and -3.5.
                x[cols] = 127.0;
                x[cols + 1] = 2.5;
                x[cols + 2] = -3.5;
            }
            let stride = int8_row_stride(cols);
            for kernel in kernels() {
                let mut out = vec![99i8; rows * stride];
                let mut scales = vec![f32::NAN; rows];
                kernel.quantize(&x, rows, cols, &mut out, &mut scales);
                for r in 0..rows {
                    let (q, s) = quantize_reference(&x[r * cols..(r + 1) * cols]);
                    assert_eq!(scales[r].to_bits(), s.to_bits(), "{kernel:?} row {r}");
                    assert_eq!(&out[r * stride..r * stride + cols], &q[..], "{kernel:?}");
                    assert!(out[r * stride + cols..(r + 1) * stride]
                        .iter()
                        .all(|&v| v == 0));
                }
                if rows > 1 && cols > 2 {
                    assert_eq!(&out[stride..stride + 3], &[127, 2, -4]);
                }
            }
        }
    }

    /// The exact integer GEMM, dequantized as the kernels define it.
    fn reference(x: &[i8], s_x: &[f32], rows: usize, w: &PackedInt8Matrix) -> Vec<f32> {
        let (n, ldx) = (w.out_dim(), int8_row_stride(w.in_dim()));
        let mut y = vec![0.0; rows * n];
        for r in 0..rows {
            for o in 0..n {
                let acc: i64 = (0..w.in_dim())
                    .map(|k| x[r * ldx + k] as i64 * w.get(o, k) as i64)
                    .sum();
                y[r * n + o] = acc as i32 as f32 * (s_x[r] * w.scale(o));
            }
        }
        y
    }

    fn quantized_input(rows: usize, cols: usize, seed: &mut u64) -> (Vec<i8>, Vec<f32>) {
        let x: Vec<f32> = (0..rows * cols).map(|_| 6.0 * lcg(seed)).collect();
        let mut q = vec![0i8; int8_scratch_rows(rows) * int8_row_stride(cols)];
        let mut s = vec![0.0; rows];
        Int8Kernel::Portable.quantize(&x, rows, cols, &mut q, &mut s);
        (q, s)
    }

    #[test]
    fn matmul_is_exact_on_every_kernel_and_ragged_shape() {
        let mut seed = 7;
        for &(rows, out_dim, in_dim) in &[
            (1, 1, 1),
            (3, 17, 5),
            (16, 32, 64),
            (13, 47, 130),
            (50, 80, 704),
            (50, 48, 1024),
            (70, 33, 96),
            (130, 20, 64),
            // More inputs than the AVX2 kernel widens at once (1024): two chunks.
            (7, 24, 1500),
        ] {
            let (x, s_x) = quantized_input(rows, in_dim, &mut seed);
            let w: Vec<f32> = (0..out_dim * in_dim).map(|_| lcg(&mut seed)).collect();
            let packed = PackedInt8Matrix::pack(&w, out_dim, in_dim);
            let want = reference(&x, &s_x, rows, &packed);
            for kernel in kernels() {
                let mut out = vec![f32::NAN; rows * out_dim];
                kernel.matmul(&x, &s_x, rows, &packed, &mut out);
                for (i, (g, w)) in out.iter().zip(&want).enumerate() {
                    assert_eq!(
                        g.to_bits(),
                        w.to_bits(),
                        "{kernel:?} {rows}x{out_dim}x{in_dim} at {i}: {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn swiglu_is_exact_on_every_kernel() {
        let mut seed = 11;
        for &(rows, hidden, in_dim) in &[
            (1, 3, 4),
            (10, 16, 16),
            (12, 40, 24),
            (50, 70, 1024),
            (5, 20, 1100),
        ] {
            let (x, s_x) = quantized_input(rows, in_dim, &mut seed);
            let g: Vec<f32> = (0..hidden * in_dim).map(|_| 4.0 * lcg(&mut seed)).collect();
            let u: Vec<f32> = (0..hidden * in_dim).map(|_| lcg(&mut seed)).collect();
            let packed = PackedInt8GateUp::pack(&g, &u, hidden, in_dim);
            let (gq, uq) = (
                PackedInt8Matrix::pack(&g, hidden, in_dim),
                PackedInt8Matrix::pack(&u, hidden, in_dim),
            );
            let (gw, uw) = (
                reference(&x, &s_x, rows, &gq),
                reference(&x, &s_x, rows, &uq),
            );
            for kernel in kernels() {
                let mut out = vec![f32::NAN; rows * hidden];
                kernel.swiglu(&x, &s_x, rows, &packed, &mut out);
                for i in 0..rows * hidden {
                    let want = silu_exact(gw[i]) * uw[i];
                    assert_eq!(out[i].to_bits(), want.to_bits(), "{kernel:?} at {i}");
                }
            }
        }
    }

    #[test]
    fn silu_exact_is_silu() {
        for i in -2000..=2000 {
            let g = i as f32 * 0.05 + 0.001;
            let want = g as f64 / (1.0 + (-g as f64).exp());
            let got = silu_exact(g) as f64;
            assert!(
                (got - want).abs() <= 1e-6 * (1.0 + want.abs()),
                "{g}: {got} vs {want}"
            );
        }
        for g in [
            -1e4f32, -200.0, -99.0, -89.5, -88.8, -88.5, -87.0, 88.8, 200.0,
        ] {
            let want = (g as f64 / (1.0 + (-g as f64).exp())) as f32;
            assert!(
                (silu_exact(g) - want).abs() <= 1e-6 * (1.0 + want.abs()),
                "{g}"
            );
        }
    }

    #[test]
    fn dequantized_matmul_is_close_to_f32() {
        let mut seed = 13;
        let (rows, out_dim, in_dim) = (50, 64, 1024);
        let x: Vec<f32> = (0..rows * in_dim).map(|_| lcg(&mut seed)).collect();
        let w: Vec<f32> = (0..out_dim * in_dim).map(|_| lcg(&mut seed)).collect();
        let mut q = vec![0i8; int8_scratch_rows(rows) * int8_row_stride(in_dim)];
        let mut s = vec![0.0; rows];
        Int8Kernel::Portable.quantize(&x, rows, in_dim, &mut q, &mut s);
        let mut out = vec![0.0; rows * out_dim];
        let packed = PackedInt8Matrix::pack(&w, out_dim, in_dim);
        Int8Kernel::Portable.matmul(&q, &s, rows, &packed, &mut out);
        let (mut err, mut norm) = (0.0f64, 0.0f64);
        for r in 0..rows {
            for o in 0..out_dim {
                let want: f64 = (0..in_dim)
                    .map(|k| x[r * in_dim + k] as f64 * w[o * in_dim + k] as f64)
                    .sum();
                err += (out[r * out_dim + o] as f64 - want).powi(2);
                norm += want * want;
            }
        }
        let rel = (err / norm).sqrt();
        assert!(rel < 1.5e-2, "relative error {rel}");
    }
}
