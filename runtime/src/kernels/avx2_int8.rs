//! AVX2 int8 kernels for CPUs without AMX (and without AVX-512): the k-quad lanes are
//! sign-extended to i16 (4 columns x 4 inputs per register) and multiplied with the
//! row's 4 inputs broadcast by `vpmaddwd`, summing exactly in i32 (a pair of products
//! is at most 2 * 127^2). A tile is up to 2 rows x one panel (8 accumulators; 3 rows
//! spill registers and ran 20-80 % slower on our AVX2 host, an AMD EPYC); panels run
//! outer, so a panel (at most 16 KB on the paper shapes) stays in L1 over the row tiles.
//! A tile widens its rows to i16 first, once for gate and up (8 % faster SwiGLU than a
//! broadcast and a sign extension per row and step). The epilogue is the portable one
//! vectorised operation for operation ([`super::silu_exact`] on 8 lanes; 8 % faster
//! SwiGLU than the scalar one), so the results are bit-identical to the portable kernel.
#![cfg(target_arch = "x86_64")]

use super::int8::{
    int8_row_stride, quantize_portable, PackedInt8GateUp, PackedInt8Matrix, QuadLane,
};
use super::{EXP_LN2_HI, EXP_LN2_LO, EXP_POLY, PANEL};
use std::arch::x86_64::*;

/// Rows per tile: 2 x 4 accumulators, 2 broadcast rows, one weight register and one
/// product.
const MR: usize = 2;
/// Input quads of a row tile widened to i16 at a time (1024 inputs: 2 KiB per row).
const XC: usize = 256;

/// Rows of a tile widened to i16, one quad (4 inputs) per `i64`.
type Widened = [[i64; XC]; MR];

/// Adds the products of `R` widened rows (`xw`, quads `0..qn`) and quads
/// `q0..q0 + qn` of `panel` to `acc` (register `c` of a row: columns `4c..4c + 4`, two
/// halves of the quad each).
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn accumulate_chunk<const R: usize>(
    mut acc: [[__m256i; 4]; R],
    xw: &Widened,
    panel: &[QuadLane],
    (q0, qn): (usize, usize),
) -> [[__m256i; 4]; R] {
    // `q` indexes the widened rows and the panel alike.
    #[allow(clippy::needless_range_loop)]
    for q in 0..qn {
        let xb: [__m256i; R] = std::array::from_fn(|r| _mm256_set1_epi64x(xw[r][q]));
        let w = panel.as_ptr().add(q0 + q).cast::<__m128i>();
        // One weight register at a time, shared by the rows (indexing keeps that order).
        #[allow(clippy::needless_range_loop)]
        for c in 0..4 {
            // 16 i16: columns 4c..4c + 4, inputs 4q..4q + 4 each.
            let wc = _mm256_cvtepi8_epi16(_mm_load_si128(w.add(c)));
            for r in 0..R {
                acc[r][c] = _mm256_add_epi32(acc[r][c], _mm256_madd_epi16(xb[r], wc));
            }
        }
    }
    acc
}

/// The exact integer sums of `R` rows of `x` (byte stride `ldx`) against each of `NP`
/// panels (gate and up share one widening). The rows are widened to i16 a chunk at a
/// time (16 inputs per instruction), so a step broadcasts a quad with one load instead
/// of a broadcast and a sign extension per row.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn accumulate<const R: usize, const NP: usize>(
    x: *const i8,
    ldx: usize,
    panels: [&[QuadLane]; NP],
    xw: &mut Widened,
) -> [[[i32; PANEL]; R]; NP] {
    let mut acc = [[[_mm256_setzero_si256(); 4]; R]; NP];
    let quads = panels[0].len();
    let mut q0 = 0;
    while q0 < quads {
        // Whole tile steps of 16 quads: the padded input width is a multiple of them.
        let qn = (quads - q0).min(XC);
        for (r, dst) in xw.iter_mut().enumerate().take(R) {
            let (src, dst) = (x.add(r * ldx + 4 * q0), dst.as_mut_ptr().cast::<i16>());
            for i in (0..4 * qn).step_by(16) {
                let v = _mm256_cvtepi8_epi16(_mm_loadu_si128(src.add(i).cast()));
                _mm256_storeu_si256(dst.add(i).cast(), v);
            }
        }
        for (acc_j, panel) in acc.iter_mut().zip(panels) {
            *acc_j = accumulate_chunk::<R>(*acc_j, xw, panel, (q0, qn));
        }
        q0 += qn;
    }
    // Register c, element i: column 4c + i / 2, half i % 2 of its 4 inputs.
    acc.map(|acc_j| {
        std::array::from_fn(|r| {
            let parts: [[i32; 8]; 4] = std::mem::transmute(acc_j[r]);
            std::array::from_fn(|col| {
                let (c, i) = (col / 4, 2 * (col % 4));
                parts[c][i] + parts[c][i + 1]
            })
        })
    })
}

/// The dequantized outputs of rows `r0..r0 + rows` (1..=MR) against panels `ps` of `w`.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn dequantized<const NP: usize>(
    x: &[i8],
    x_scales: &[f32],
    (r0, rows): (usize, usize),
    w: &PackedInt8Matrix,
    ps: [usize; NP],
    xw: &mut Widened,
) -> [[[f32; PANEL]; MR]; NP] {
    let ldx = int8_row_stride(w.in_dim());
    let x0 = x.as_ptr().add(r0 * ldx);
    let panels = ps.map(|p| w.panel(p));
    let mut acc = [[[0; PANEL]; MR]; NP];
    if rows == 1 {
        for (a, one) in acc.iter_mut().zip(accumulate::<1, NP>(x0, ldx, panels, xw)) {
            a[0] = one[0];
        }
    } else {
        acc = accumulate::<MR, NP>(x0, ldx, panels, xw);
    }
    std::array::from_fn(|j| {
        let s_w = w.panel_scales(ps[j]);
        std::array::from_fn(|r| {
            let s_x = x_scales.get(r0 + r).copied().unwrap_or(0.0);
            std::array::from_fn(|c| acc[j][r][c] as f32 * (s_x * s_w[c]))
        })
    })
}

/// See [`super::Int8Kernel::matmul`].
///
/// # Safety
/// AVX2 holds; the slices are sized as `Int8Kernel::matmul` checks.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn matmul(
    x: &[i8],
    x_scales: &[f32],
    rows: usize,
    w: &PackedInt8Matrix,
    out: &mut [f32],
) {
    let n = w.out_dim();
    let mut xw = [[0i64; XC]; MR];
    for p in 0..w.panels() {
        let cols = (n - p * PANEL).min(PANEL);
        for r0 in (0..rows).step_by(MR) {
            let tile = (rows - r0).min(MR);
            let [y] = dequantized(x, x_scales, (r0, tile), w, [p], &mut xw);
            for (r, y_r) in y.iter().enumerate().take(tile) {
                out[(r0 + r) * n + p * PANEL..][..cols].copy_from_slice(&y_r[..cols]);
            }
        }
    }
}

/// See [`super::Int8Kernel::swiglu`].
///
/// # Safety
/// AVX2 and FMA hold; the slices are sized as `Int8Kernel::swiglu` checks.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn swiglu(
    x: &[i8],
    x_scales: &[f32],
    rows: usize,
    w: &PackedInt8GateUp,
    out: &mut [f32],
) {
    let n = w.hidden_dim();
    let m = w.interleaved();
    let mut xw = [[0i64; XC]; MR];
    for p in 0..n.div_ceil(PANEL) {
        let cols = (n - p * PANEL).min(PANEL);
        for r0 in (0..rows).step_by(MR) {
            let tile = (rows - r0).min(MR);
            let [g, u] = dequantized(x, x_scales, (r0, tile), m, [2 * p, 2 * p + 1], &mut xw);
            for r in 0..tile {
                let mut h = [0.0f32; PANEL];
                for half in 0..PANEL / 8 {
                    let gv = _mm256_loadu_ps(g[r].as_ptr().add(8 * half));
                    let uv = _mm256_loadu_ps(u[r].as_ptr().add(8 * half));
                    _mm256_storeu_ps(
                        h.as_mut_ptr().add(8 * half),
                        _mm256_mul_ps(silu_exact_avx2(gv), uv),
                    );
                }
                out[(r0 + r) * n + p * PANEL..][..cols].copy_from_slice(&h[..cols]);
            }
        }
    }
}

/// [`silu_exact`] on 8 lanes, operation for operation (the same roundings, fused
/// multiply-adds and `scalef` cases), so the results are bit-identical to it.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn silu_exact_avx2(g: __m256) -> __m256 {
    let x = _mm256_xor_ps(g, _mm256_set1_ps(-0.0));
    let x = _mm256_min_ps(
        _mm256_max_ps(x, _mm256_set1_ps(-100.0)),
        _mm256_set1_ps(100.0),
    );
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_HI), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_LO), r);
    let mut poly = _mm256_set1_ps(EXP_POLY[0]);
    for &c in &EXP_POLY[1..] {
        poly = _mm256_fmadd_ps(poly, r, _mm256_set1_ps(c));
    }
    let y = _mm256_fmadd_ps(
        poly,
        _mm256_mul_ps(r, r),
        _mm256_add_ps(r, _mm256_set1_ps(1.0)),
    );
    // scalef(y, n): y * 2^n for -126 <= n <= 127, a subnormal power below, (y * 2) * 2^127
    // at n = 128, infinity above (|n| <= 145 after the clamp).
    let ni = _mm256_cvtps_epi32(n);
    let normal = _mm256_slli_epi32::<23>(_mm256_add_epi32(
        _mm256_max_epi32(
            _mm256_min_epi32(ni, _mm256_set1_epi32(127)),
            _mm256_set1_epi32(-126),
        ),
        _mm256_set1_epi32(127),
    ));
    let sub_shift = _mm256_max_epi32(
        _mm256_add_epi32(ni, _mm256_set1_epi32(149)),
        _mm256_setzero_si256(),
    );
    let subnormal = _mm256_sllv_epi32(_mm256_set1_epi32(1), sub_shift);
    let scaled_normal = _mm256_mul_ps(y, _mm256_castsi256_ps(normal));
    let scaled_sub = _mm256_mul_ps(y, _mm256_castsi256_ps(subnormal));
    let at_128 = _mm256_mul_ps(
        _mm256_mul_ps(y, _mm256_set1_ps(2.0)),
        _mm256_set1_ps(f32::from_bits(254 << 23)),
    );
    let above = _mm256_mul_ps(y, _mm256_set1_ps(f32::INFINITY));
    let is = |k: i32| _mm256_castsi256_ps(_mm256_cmpeq_epi32(ni, _mm256_set1_epi32(k)));
    let gt = |k: i32| _mm256_castsi256_ps(_mm256_cmpgt_epi32(ni, _mm256_set1_epi32(k)));
    let lt = |k: i32| _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32(k), ni));
    let mut e = scaled_normal;
    e = _mm256_blendv_ps(e, scaled_sub, lt(-126));
    e = _mm256_blendv_ps(e, at_128, is(128));
    e = _mm256_blendv_ps(e, above, gt(128));
    _mm256_div_ps(g, _mm256_add_ps(_mm256_set1_ps(1.0), e))
}

/// The portable quantization compiled for AVX2 (the same operations, vectorised).
///
/// # Safety
/// AVX2 and FMA hold; the slices are sized as `Int8Kernel::quantize` checks.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn quantize(x: &[f32], rows: usize, cols: usize, out: &mut [i8], scales: &mut [f32]) {
    quantize_portable(x, rows, cols, out, scales)
}

#[cfg(test)]
mod tests {
    use super::super::int8::silu_exact;
    use std::arch::x86_64::*;

    #[test]
    fn vector_silu_is_the_scalar_silu_to_the_bit() {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            eprintln!("vector_silu_is_the_scalar_silu_to_the_bit: not run, no AVX2+FMA here");
            return;
        }
        // A sweep over the polynomial's range and past the clamp, and the edge cases of
        // scalef: subnormal and overflowing powers, n = 128, signed zeros, huge inputs.
        let mut g: Vec<f32> = (-15_000..=15_000).map(|i| i as f32 * 0.01).collect();
        g.extend([
            0.0,
            -0.0,
            1e-30,
            -1e-30,
            87.3,
            -87.3,
            88.72,
            -88.72,
            -88.8,
            -89.0,
            -100.0,
            100.0,
            -103.28,
            103.28,
            -1e30,
            1e30,
            f32::MAX,
            f32::MIN,
        ]);
        while !g.len().is_multiple_of(8) {
            g.push(1.0);
        }
        for chunk in g.chunks(8) {
            let mut got = [0.0f32; 8];
            // SAFETY: AVX2 and FMA were detected above; the arrays hold 8 lanes.
            unsafe {
                let v = super::silu_exact_avx2(_mm256_loadu_ps(chunk.as_ptr()));
                _mm256_storeu_ps(got.as_mut_ptr(), v);
            }
            for (&x, &y) in chunk.iter().zip(&got) {
                let want = silu_exact(x);
                assert_eq!(y.to_bits(), want.to_bits(), "silu({x}): {y} vs {want}");
            }
        }
    }
}
