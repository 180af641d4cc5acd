//! Matrix kernels for the patch hot path, separate from the code that chooses them.
//!
//! Every weight matrix `W` (`[out, in]`, PyTorch layout) is packed once at load into
//! [`PackedMatrix`]: panels of 16 output columns, each panel `[in][16]` contiguous and
//! 64-byte aligned, so a micro-kernel streams one panel with aligned vector loads and
//! computes `Y = X W^T` for a block of rows of `X` (`[rows, in]`, row-major).
//!
//! The kernel is chosen once ([`Kernel::detect`]), never per call: AVX-512F where the
//! CPU has it, else AVX2+FMA micro-kernels, otherwise portable loops for the baseline
//! target. No kernel allocates.
//!
//! The opt-in bf16 path ([`Bf16Kernel`], [`PackedBf16Matrix`], [`PackedBf16GateUp`])
//! keeps bf16 copies of the weights in a k-pair layout that is both the AVX512-BF16
//! `vdpbf16ps` operand and the AMX-BF16 B tile, with f32 accumulation; see the `bf16`
//! module docs. The opt-in int8 path ([`Int8Kernel`], [`PackedInt8Matrix`],
//! [`PackedInt8GateUp`]) quantizes weights per output channel and activations per row
//! and sums exactly in i32 (AMX-INT8 tiles, AVX2 or portable loops, bit-identical); see
//! the `int8` module docs.

mod amx;
mod amx_bf16;
mod amx_int8;
mod avx2;
mod avx2_bf16;
mod avx2_int8;
mod avx512;
mod avx512_bf16;
mod bf16;
mod int8;
mod portable;

pub use bf16::{
    bf16_row_stride, bf16_scratch_rows, Bf16Kernel, PackedBf16GateUp, PackedBf16Matrix, PairLane,
};
pub use int8::{
    int8_row_stride, int8_scratch_rows, silu_exact, Int8Kernel, PackedInt8GateUp, PackedInt8Matrix,
    QuadLane, INT8_STEP,
};

/// Output columns per packed panel (one AVX-512 register of f32).
pub const PANEL: usize = 16;

/// One 64-byte aligned lane of a packed panel.
#[derive(Clone, Copy, Default)]
#[repr(C, align(64))]
pub struct Lane(pub [f32; PANEL]);

/// A weight matrix `[out, in]` packed into 16-column panels for `Y = X W^T`.
pub struct PackedMatrix {
    out_dim: usize,
    in_dim: usize,
    /// `panels * in_dim` lanes; lane `p * in_dim + k` holds `W[p*16 .. p*16+16][k]`.
    lanes: Vec<Lane>,
}

impl PackedMatrix {
    /// Packs a row-major `[out_dim, in_dim]` matrix; columns past `out_dim` are zero.
    ///
    /// # Panics
    /// If `weights.len() != out_dim * in_dim` (callers validate shapes first).
    pub fn pack(weights: &[f32], out_dim: usize, in_dim: usize) -> Self {
        assert_eq!(
            weights.len(),
            out_dim * in_dim,
            "pack: caller checks the shape"
        );
        let panels = out_dim.div_ceil(PANEL);
        let mut lanes = vec![Lane::default(); panels * in_dim];
        for (o, row) in weights
            .chunks_exact(in_dim.max(1))
            .enumerate()
            .take(out_dim)
        {
            let (p, c) = (o / PANEL, o % PANEL);
            for (k, &w) in row.iter().enumerate() {
                lanes[p * in_dim + k].0[c] = w;
            }
        }
        Self {
            out_dim,
            in_dim,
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

    /// Number of 16-column panels.
    pub fn panels(&self) -> usize {
        self.out_dim.div_ceil(PANEL)
    }

    /// Panel `p` as `in_dim` lanes.
    fn panel(&self, p: usize) -> &[Lane] {
        &self.lanes[p * self.in_dim..(p + 1) * self.in_dim]
    }

    /// Element `W[o][k]` (for tests and slow paths).
    pub fn get(&self, o: usize, k: usize) -> f32 {
        self.lanes[(o / PANEL) * self.in_dim + k].0[o % PANEL]
    }
}

/// The gate and up weights of a SwiGLU layer (`[hidden, in]` each) packed as one stream:
/// panel `2p` is gate panel `p` and panel `2p + 1` is up panel `p`, so a tile that needs
/// both reads one contiguous region.
pub struct PackedGateUp {
    hidden_dim: usize,
    interleaved: PackedMatrix,
}

impl PackedGateUp {
    /// Packs row-major `gate` and `up`, both `[hidden_dim, in_dim]`.
    ///
    /// # Panics
    /// If a slice length is not `hidden_dim * in_dim` (callers validate shapes first).
    pub fn pack(gate: &[f32], up: &[f32], hidden_dim: usize, in_dim: usize) -> Self {
        assert!(gate.len() == hidden_dim * in_dim && up.len() == gate.len());
        let panels = hidden_dim.div_ceil(PANEL);
        let mut rows = vec![0.0f32; 2 * panels * PANEL * in_dim];
        for o in 0..hidden_dim {
            let (p, c) = (o / PANEL, o % PANEL);
            let src = o * in_dim..(o + 1) * in_dim;
            let g = (2 * p * PANEL + c) * in_dim;
            let u = ((2 * p + 1) * PANEL + c) * in_dim;
            rows[g..g + in_dim].copy_from_slice(&gate[src.clone()]);
            rows[u..u + in_dim].copy_from_slice(&up[src]);
        }
        Self {
            hidden_dim,
            interleaved: PackedMatrix::pack(&rows, 2 * panels * PANEL, in_dim),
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

    /// Gate weight `[o][k]` (for tests and slow paths).
    pub fn gate(&self, o: usize, k: usize) -> f32 {
        self.interleaved
            .get((2 * (o / PANEL)) * PANEL + o % PANEL, k)
    }

    /// Up weight `[o][k]` (for tests and slow paths).
    pub fn up(&self, o: usize, k: usize) -> f32 {
        self.interleaved
            .get((2 * (o / PANEL) + 1) * PANEL + o % PANEL, k)
    }

    /// Gate and up panel `p`.
    fn panels(&self, p: usize) -> (&[Lane], &[Lane]) {
        (
            self.interleaved.panel(2 * p),
            self.interleaved.panel(2 * p + 1),
        )
    }
}

/// Which micro-kernel family runs the GEMMs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// AVX-512F micro-kernels (10 rows x 32 columns per tile), FMA with broadcast loads.
    Avx512,
    /// AVX2+FMA micro-kernels (6 rows x 16 columns per tile; SwiGLU runs the tile over
    /// the gate panel, then the up panel).
    Avx2,
    /// Portable Rust loops the compiler vectorises for the baseline target.
    Portable,
}

impl Kernel {
    /// The fastest kernel this CPU supports; `FAILPATCH_KERNEL=portable` forces the
    /// portable one (read once, at load).
    pub fn detect() -> Self {
        if std::env::var("FAILPATCH_KERNEL").is_ok_and(|v| v == "portable") {
            return Kernel::Portable;
        }
        [Kernel::Avx512, Kernel::Avx2]
            .into_iter()
            .find(|k| k.is_supported())
            .unwrap_or(Kernel::Portable)
    }

    /// Whether this CPU can run the kernel.
    pub fn is_supported(self) -> bool {
        match self {
            Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx512 | Kernel::Avx2 => false,
        }
    }

    /// A short name for logs and benchmark tables.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512f",
            Kernel::Avx2 => "avx2-fma",
            Kernel::Portable => "portable",
        }
    }

    /// `out[r][o] = sum_k x[r][k] * W[o][k] (+ bias[o])` for `rows` rows.
    ///
    /// `x` has row stride `w.in_dim()`, `out` row stride `w.out_dim()`.
    ///
    /// # Panics
    /// If a slice is shorter than `rows` rows (callers size scratch at load).
    pub fn matmul(
        self,
        x: &[f32],
        rows: usize,
        w: &PackedMatrix,
        bias: Option<&[f32]>,
        out: &mut [f32],
    ) {
        assert!(x.len() >= rows * w.in_dim && out.len() >= rows * w.out_dim);
        assert!(bias.is_none_or(|b| b.len() == w.out_dim));
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Avx512` is only used after `is_supported` (see `detect`/`Reb::load`),
            // and the slice lengths are checked above.
            Kernel::Avx512 => unsafe { avx512::matmul(x, rows, w, bias, out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, for AVX2 and FMA.
            Kernel::Avx2 => unsafe { avx2::matmul(x, rows, w, bias, out) },
            _ => portable::matmul(x, rows, w, bias, out),
        }
    }

    /// The fused SwiGLU hidden layer: `out[r][j] = SiLU(x_r . gate_j) * (x_r . up_j)`.
    ///
    /// `x` has row stride `w.in_dim()`; `out` has row stride `w.hidden_dim()`.
    ///
    /// # Panics
    /// If a slice is too short.
    pub fn swiglu(self, x: &[f32], rows: usize, w: &PackedGateUp, out: &mut [f32]) {
        assert!(x.len() >= rows * w.in_dim() && out.len() >= rows * w.hidden_dim);
        match self {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `matmul`.
            Kernel::Avx512 => unsafe { avx512::swiglu(x, rows, w, out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as in `matmul`.
            Kernel::Avx2 => unsafe { avx2::swiglu(x, rows, w, out) },
            _ => portable::swiglu(x, rows, w, out),
        }
    }
}

/// Cephes' `exp` for the vector kernels (and the scalar twin of the int8 epilogue):
/// `x - n ln2` in two parts (`EXP_LN2_HI`, `EXP_LN2_LO`), then a degree-6 polynomial
/// whose coefficients, highest first, are `EXP_POLY` (about 2 ulp).
pub(crate) const EXP_LN2_HI: f32 = 0.693_359_4;
/// See [`EXP_LN2_HI`].
pub(crate) const EXP_LN2_LO: f32 = -2.121_944_4e-4;
/// See [`EXP_LN2_HI`].
pub(crate) const EXP_POLY: [f32; 6] = [
    1.987_569_1e-4,
    1.398_199_9e-3,
    8.333_452e-3,
    4.166_579_6e-2,
    0.166_666_65,
    0.5,
];

/// `SiLU(g) = g * sigmoid(g)`, the scalar definition every kernel must match.
#[inline]
pub fn silu(g: f32) -> f32 {
    g / (1.0 + (-g).exp())
}

#[cfg(test)]
#[path = "../../tests/common/kernels.rs"]
mod test_kernels;

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    }

    fn naive(x: &[f32], rows: usize, w: &[f32], out_dim: usize, in_dim: usize) -> Vec<f64> {
        let mut y = vec![0.0; rows * out_dim];
        for r in 0..rows {
            for o in 0..out_dim {
                y[r * out_dim + o] = (0..in_dim)
                    .map(|k| x[r * in_dim + k] as f64 * w[o * in_dim + k] as f64)
                    .sum();
            }
        }
        y
    }

    /// The f32 kernels this CPU runs, announced (FAILPATCH_REQUIRE_KERNELS applies).
    fn kernels() -> Vec<Kernel> {
        super::test_kernels::f32_kernels("kernels unit tests")
    }

    #[test]
    fn matmul_matches_naive_on_ragged_shapes() {
        let mut seed = 7;
        for &(rows, out_dim, in_dim) in &[
            (1, 1, 1),
            (3, 17, 5),
            (10, 32, 64),
            (13, 47, 33),
            (50, 80, 96),
            (7, 33, 600), // 3 k-blocks of the AVX2 kernel, the last ragged
        ] {
            let x: Vec<f32> = (0..rows * in_dim).map(|_| lcg(&mut seed)).collect();
            let w: Vec<f32> = (0..out_dim * in_dim).map(|_| lcg(&mut seed)).collect();
            let bias: Vec<f32> = (0..out_dim).map(|_| lcg(&mut seed)).collect();
            let packed = PackedMatrix::pack(&w, out_dim, in_dim);
            let want = naive(&x, rows, &w, out_dim, in_dim);
            for kernel in kernels() {
                let mut out = vec![f32::NAN; rows * out_dim];
                kernel.matmul(&x, rows, &packed, Some(&bias), &mut out);
                for (i, (&got, &want)) in out.iter().zip(&want).enumerate() {
                    let want = want + bias[i % out_dim] as f64;
                    assert!(
                        (got as f64 - want).abs() < 1e-5,
                        "{kernel:?} {rows}x{out_dim}x{in_dim} at {i}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn swiglu_matches_scalar_definition() {
        let mut seed = 11;
        // The last two: k-blocks of the AVX2 kernel (3, the last ragged) and more rows
        // than its partial-sum buffer holds (64).
        for &(rows, hidden, in_dim) in &[
            (1, 3, 4),
            (10, 16, 16),
            (12, 40, 24),
            (50, 70, 64),
            (9, 40, 300),
            (70, 24, 140),
        ] {
            let x: Vec<f32> = (0..rows * in_dim).map(|_| 4.0 * lcg(&mut seed)).collect();
            let g: Vec<f32> = (0..hidden * in_dim).map(|_| 4.0 * lcg(&mut seed)).collect();
            let u: Vec<f32> = (0..hidden * in_dim).map(|_| lcg(&mut seed)).collect();
            let packed = PackedGateUp::pack(&g, &u, hidden, in_dim);
            assert_eq!(packed.gate(hidden - 1, 2), g[(hidden - 1) * in_dim + 2]);
            assert_eq!(packed.up(hidden - 1, 1), u[(hidden - 1) * in_dim + 1]);
            let (gw, uw) = (
                naive(&x, rows, &g, hidden, in_dim),
                naive(&x, rows, &u, hidden, in_dim),
            );
            // f32 sums of `in_dim` terms are off by up to a few ulps of the sum of their
            // magnitudes, which the long rows make larger than the result itself.
            let abs = |v: &[f32]| v.iter().map(|a| a.abs()).collect::<Vec<f32>>();
            let (ga, ua) = (
                naive(&abs(&x), rows, &abs(&g), hidden, in_dim),
                naive(&abs(&x), rows, &abs(&u), hidden, in_dim),
            );
            for kernel in kernels() {
                let mut out = vec![f32::NAN; rows * hidden];
                kernel.swiglu(&x, rows, &packed, &mut out);
                for i in 0..rows * hidden {
                    let silu = gw[i] / (1.0 + (-gw[i]).exp());
                    let want = silu * uw[i];
                    let sums = 1.1 * ga[i] * uw[i].abs() + ua[i] * silu.abs();
                    let tol = 1e-5 * (1.0 + want.abs()) + 4.0 * f32::EPSILON as f64 * sums;
                    let got = out[i] as f64;
                    assert!(
                        (got - want).abs() <= tol,
                        "{kernel:?} at {i}: {got} vs {want}"
                    );
                }
            }
        }
    }

    /// The bf16 kernels this CPU runs, announced (FAILPATCH_REQUIRE_KERNELS applies).
    fn bf16_kernels() -> Vec<Bf16Kernel> {
        let all = [
            Bf16Kernel::Amx,
            Bf16Kernel::Avx512Bf16,
            Bf16Kernel::Avx2,
            Bf16Kernel::Portable,
        ];
        super::test_kernels::bf16_kernels("kernels unit tests", &all)
    }

    fn round_bf16(v: &[f32]) -> Vec<f32> {
        v.iter()
            .map(|&x| half::bf16::from_f32(x).to_f32())
            .collect()
    }

    /// `||got - want||_F / ||want||_F`.
    fn relative_frobenius(got: &[f32], want: &[f64]) -> f64 {
        let err: f64 = got
            .iter()
            .zip(want)
            .map(|(&g, &w)| (g as f64 - w).powi(2))
            .sum();
        let norm: f64 = want.iter().map(|w| w * w).sum();
        (err / norm).sqrt()
    }

    #[test]
    fn bf16_packing_rounds_and_interleaves_pairs() {
        let mut seed = 3;
        let (out_dim, in_dim) = (21, 7);
        let w: Vec<f32> = (0..out_dim * in_dim).map(|_| lcg(&mut seed)).collect();
        let packed = PackedBf16Matrix::pack(&w, out_dim, in_dim);
        assert_eq!((packed.pairs(), packed.panels()), (4, 2));
        for o in 0..out_dim {
            for k in 0..in_dim {
                assert_eq!(packed.get(o, k), half::bf16::from_f32(w[o * in_dim + k]));
            }
            // The padding position of the odd in_dim is zero.
            assert_eq!(packed.get(o, in_dim), half::bf16::ZERO);
        }
        let up: Vec<f32> = w.iter().map(|v| -v).collect();
        let gate_up = PackedBf16GateUp::pack(&w, &up, out_dim, in_dim);
        assert_eq!(
            gate_up.gate(20, 6),
            half::bf16::from_f32(w[20 * in_dim + 6])
        );
        assert_eq!(gate_up.up(20, 6), half::bf16::from_f32(-w[20 * in_dim + 6]));
    }

    #[test]
    fn bf16_convert_rounds_to_nearest_even_on_every_kernel() {
        let mut seed = 5;
        for &(rows, cols) in &[(1, 1), (3, 33), (2, 64), (5, 1023)] {
            let mut x: Vec<f32> = (0..rows * cols).map(|_| 8.0 * lcg(&mut seed)).collect();
            // A tie that rounds to even (down), and one that rounds up.
            x[0] = f32::from_bits(0x3F80_8000);
            if x.len() > 1 {
                x[1] = f32::from_bits(0x3F81_8000);
            }
            let stride = bf16_row_stride(cols);
            for kernel in bf16_kernels() {
                let mut out = vec![half::bf16::from_f32(9.0); rows * stride];
                kernel.convert(&x, rows, cols, &mut out);
                for r in 0..rows {
                    for c in 0..stride {
                        let want = match c < cols {
                            true => half::bf16::from_f32(x[r * cols + c]),
                            false => half::bf16::ZERO,
                        };
                        assert_eq!(
                            out[r * stride + c],
                            want,
                            "{kernel:?} {rows}x{cols} [{r}][{c}]"
                        );
                    }
                }
                assert_eq!(out[0].to_bits(), 0x3F80);
                if x.len() > 1 {
                    assert_eq!(out[1].to_bits(), 0x3F82);
                }
            }
        }
    }

    #[test]
    fn bf16_matmul_kernels_agree_and_match_the_rounded_product() {
        let mut seed = 17;
        for &(rows, out_dim, in_dim) in &[
            (1, 1, 1),
            (3, 17, 5),
            (10, 32, 64),
            (13, 47, 33),
            (50, 80, 96),
            (50, 1024, 704),
            // AMX schedules: one tile step, 2 blocks of 17 rows (9 + 8), 3 blocks of
            // unequal shapes (a pair and a single), a one-panel last group.
            (33, 48, 32),
            (34, 40, 64),
            (70, 80, 416),
            (51, 16, 800),
        ] {
            let x: Vec<f32> = (0..rows * in_dim).map(|_| lcg(&mut seed)).collect();
            let w: Vec<f32> = (0..out_dim * in_dim).map(|_| lcg(&mut seed)).collect();
            let bias: Vec<f32> = (0..out_dim).map(|_| lcg(&mut seed)).collect();
            let packed = PackedBf16Matrix::pack(&w, out_dim, in_dim);
            // The exact product of the bf16-rounded operands (what the kernels compute,
            // up to f32 accumulation).
            let want = naive(&round_bf16(&x), rows, &round_bf16(&w), out_dim, in_dim);
            let exact = naive(&x, rows, &w, out_dim, in_dim);
            let stride = bf16_row_stride(in_dim);
            let mut results = Vec::new();
            for kernel in bf16_kernels() {
                let mut xb = vec![half::bf16::ZERO; rows * stride];
                kernel.convert(&x, rows, in_dim, &mut xb);
                let mut out = vec![f32::NAN; rows * out_dim];
                kernel.matmul(&xb, rows, &packed, Some(&bias), &mut out);
                for (i, &got) in out.iter().enumerate() {
                    let want = want[i] + bias[i % out_dim] as f64;
                    assert!(
                        (got as f64 - want).abs() < 1e-5 * (1.0 + (in_dim as f64).sqrt()),
                        "{kernel:?} {rows}x{out_dim}x{in_dim} at {i}: {got} vs {want}"
                    );
                }
                let no_bias: Vec<f32> = out
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| v - bias[i % out_dim])
                    .collect();
                let error = relative_frobenius(&no_bias, &exact);
                assert!(
                    error < 1e-2,
                    "{kernel:?} {rows}x{out_dim}x{in_dim}: bf16 vs f32 {error}"
                );
                if rows * out_dim * in_dim > 1 << 20 {
                    eprintln!("{kernel:?} {rows}x{in_dim}x{out_dim}: bf16 vs f32 relative Frobenius error {error:.2e}");
                }
                // AMX sums in its own order (checked against the reference above only).
                if kernel != Bf16Kernel::Amx {
                    results.push((kernel, out));
                }
            }
            // The AVX2 kernel's FMAs add the same exact bf16 products as the portable
            // kernel, in the same order and blocks: bit-identical.
            let by = |k| results.iter().find(|(kernel, _)| *kernel == k);
            if let (Some((_, a)), Some((_, b))) = (by(Bf16Kernel::Avx2), by(Bf16Kernel::Portable)) {
                let same = a.iter().zip(b).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(
                    same,
                    "{rows}x{out_dim}x{in_dim}: avx2-bf16 differs from bf16-portable"
                );
            }
            let results: Vec<Vec<f32>> = results.into_iter().map(|(_, out)| out).collect();
            // The AVX512-BF16 kernel and the portable fallback sum the same products in
            // the same order: they agree to the last bit (or nearly, should the hardware
            // round the pair's two products differently).
            for pair in results.windows(2) {
                for (i, (&a, &b)) in pair[0].iter().zip(&pair[1]).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-6 * (1.0 + a.abs()),
                        "{rows}x{out_dim}x{in_dim} at {i}: {a} vs {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn bf16_swiglu_kernels_agree_and_stay_close_to_f32() {
        let mut seed = 23;
        for &(rows, hidden, in_dim) in &[
            (1, 3, 4),
            (10, 16, 16),
            (12, 40, 25),
            (50, 704, 1024),
            (1, 20, 32),
            (33, 40, 64),
            (70, 48, 416),
        ] {
            let x: Vec<f32> = (0..rows * in_dim).map(|_| 4.0 * lcg(&mut seed)).collect();
            let scale = 4.0 / (in_dim as f32).sqrt();
            let g: Vec<f32> = (0..hidden * in_dim)
                .map(|_| scale * lcg(&mut seed))
                .collect();
            let u: Vec<f32> = (0..hidden * in_dim)
                .map(|_| scale * lcg(&mut seed))
                .collect();
            let packed = PackedBf16GateUp::pack(&g, &u, hidden, in_dim);
            let (gw, uw) = (
                naive(&x, rows, &g, hidden, in_dim),
                naive(&x, rows, &u, hidden, in_dim),
            );
            let exact: Vec<f64> = gw
                .iter()
                .zip(&uw)
                .map(|(g, u)| g / (1.0 + (-g).exp()) * u)
                .collect();
            let (stride_in, stride_out) = (bf16_row_stride(in_dim), bf16_row_stride(hidden));
            let mut results = Vec::new();
            for kernel in bf16_kernels() {
                let mut xb = vec![half::bf16::ZERO; rows * stride_in];
                kernel.convert(&x, rows, in_dim, &mut xb);
                let mut out = vec![half::bf16::ZERO; rows * stride_out];
                kernel.swiglu(&xb, rows, &packed, &mut out);
                let dense: Vec<f32> = (0..rows * hidden)
                    .map(|i| out[(i / hidden) * stride_out + i % hidden].to_f32())
                    .collect();
                let error = relative_frobenius(&dense, &exact);
                assert!(
                    error < 1e-2,
                    "{kernel:?} {rows}x{hidden}x{in_dim}: bf16 vs f32 {error}"
                );
                if rows * hidden * in_dim > 1 << 20 {
                    eprintln!("{kernel:?} swiglu {rows}x{in_dim}x{hidden}: bf16 vs f32 relative Frobenius error {error:.2e}");
                }
                if hidden % 2 == 1 {
                    assert!((0..rows).all(|r| out[r * stride_out + hidden] == half::bf16::ZERO));
                }
                results.push(dense);
            }
            // Same products (AMX: in another order); SiLU's exp and the summation order
            // differ by a few f32 ulp, which can move a value across a bf16 rounding
            // boundary: at most 1 bf16 ulp.
            for pair in results.windows(2) {
                for (i, (&a, &b)) in pair[0].iter().zip(&pair[1]).enumerate() {
                    assert!(
                        (a - b).abs() <= a.abs().max(b.abs()) / 128.0 + 1e-30,
                        "{rows}x{hidden}x{in_dim} at {i}: {a} vs {b}"
                    );
                }
            }
        }
    }
}
