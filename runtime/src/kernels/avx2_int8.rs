//! AVX2 int8 kernels for CPUs without AMX (and without AVX-512): the k-quad lanes are
//! sign-extended to i16 (4 columns x 4 inputs per register) and multiplied with the
//! row's 4 inputs broadcast by `vpmaddwd`, summing exactly in i32 (a pair of products
//! is at most 2 * 127^2). A tile is up to 2 rows x one panel (8 accumulators; 2 rows
//! measured 3% faster than 3 on our AVX2 host, an AMD EPYC); panels run outer, so a panel (at most 16 KB on the paper shapes) stays in L1 over the row
//! tiles. The epilogue is the portable one (scalar f32, [`super::silu_exact`]), so the
//! results are bit-identical to the portable kernel.
#![cfg(target_arch = "x86_64")]

use super::int8::{
    int8_row_stride, quantize_portable, silu_exact, PackedInt8GateUp, PackedInt8Matrix, QuadLane,
};
use super::PANEL;
use std::arch::x86_64::*;

/// Rows per tile: 2 x 4 accumulators, 2 broadcast rows and one weight register.
const MR: usize = 2;

/// The exact integer sums of `R` rows of `x` (byte stride `ldx`) against `panel`.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn accumulate<const R: usize>(
    x: *const i8,
    ldx: usize,
    panel: &[QuadLane],
) -> [[i32; PANEL]; R] {
    let mut acc = [[_mm256_setzero_si256(); 4]; R];
    for (q, lane) in panel.iter().enumerate() {
        let xb: [__m256i; R] = std::array::from_fn(|r| {
            let quad = x.add(r * ldx + 4 * q).cast::<i32>().read_unaligned();
            _mm256_cvtepi8_epi16(_mm_set1_epi32(quad))
        });
        let w = lane.0.as_ptr().cast::<__m128i>();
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
    // Register c, element i: column 4c + i / 2, half i % 2 of its 4 inputs.
    std::array::from_fn(|r| {
        let parts: [[i32; 8]; 4] = std::mem::transmute(acc[r]);
        std::array::from_fn(|col| {
            let (c, i) = (col / 4, 2 * (col % 4));
            parts[c][i] + parts[c][i + 1]
        })
    })
}

/// [`accumulate`] for `rows` (1..=2) rows.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn accumulate_rows(
    x: *const i8,
    ldx: usize,
    rows: usize,
    panel: &[QuadLane],
) -> [[i32; PANEL]; MR] {
    let mut out = [[0; PANEL]; MR];
    match rows {
        1 => out[..1].copy_from_slice(&accumulate::<1>(x, ldx, panel)),
        _ => out = accumulate::<MR>(x, ldx, panel),
    }
    out
}

/// The dequantized outputs of rows `r0..r0 + rows` against panel `p` of `w`.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn dequantized(
    x: &[i8],
    x_scales: &[f32],
    (r0, rows): (usize, usize),
    w: &PackedInt8Matrix,
    p: usize,
) -> [[f32; PANEL]; MR] {
    let ldx = int8_row_stride(w.in_dim());
    let acc = accumulate_rows(x.as_ptr().add(r0 * ldx), ldx, rows, w.panel(p));
    let s_w = w.panel_scales(p);
    std::array::from_fn(|r| {
        let s_x = x_scales.get(r0 + r).copied().unwrap_or(0.0);
        std::array::from_fn(|c| acc[r][c] as f32 * (s_x * s_w[c]))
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
    for p in 0..w.panels() {
        let cols = (n - p * PANEL).min(PANEL);
        for r0 in (0..rows).step_by(MR) {
            let tile = (rows - r0).min(MR);
            let y = dequantized(x, x_scales, (r0, tile), w, p);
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
    for p in 0..n.div_ceil(PANEL) {
        let cols = (n - p * PANEL).min(PANEL);
        for r0 in (0..rows).step_by(MR) {
            let tile = (rows - r0).min(MR);
            let g = dequantized(x, x_scales, (r0, tile), m, 2 * p);
            let u = dequantized(x, x_scales, (r0, tile), m, 2 * p + 1);
            for r in 0..tile {
                let dst = &mut out[(r0 + r) * n + p * PANEL..][..cols];
                for (c, o) in dst.iter_mut().enumerate() {
                    *o = silu_exact(g[r][c]) * u[r][c];
                }
            }
        }
    }
}

/// The portable quantization compiled for AVX2 (the same operations, vectorised).
///
/// # Safety
/// AVX2 and FMA hold; the slices are sized as `Int8Kernel::quantize` checks.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn quantize(x: &[f32], rows: usize, cols: usize, out: &mut [i8], scales: &mut [f32]) {
    quantize_portable(x, rows, cols, out, scales)
}
