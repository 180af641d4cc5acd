//! AVX512-BF16 micro-kernels: a tile of up to 10 rows x 2 panels (32 columns) lives in
//! 20 zmm f32 accumulators; each step loads two k-pair lanes (16 columns x 2 bf16) and
//! `vdpbf16ps`-multiplies them with a broadcast pair of `x`, so one instruction does
//! twice the multiply-adds of an f32 FMA and the weights stream at half the bytes. Loop
//! order and L2 prefetching are those of the f32 kernels ([`super::avx512`]).
#![cfg(target_arch = "x86_64")]

use super::avx512::{column_mask, dispatch_rows, silu, Prefetch};
use super::bf16::{bf16_row_stride, PackedBf16GateUp, PackedBf16Matrix, PairLane};
use super::PANEL;
use half::bf16;
use std::arch::x86_64::*;

/// Rows per tile: 10 x 2 accumulators + 2 panel lanes + 1 broadcast fit in 32 zmm.
const MR: usize = 10;

/// Accumulates `R` rows of `x` (bf16, row stride `ldx` elements) against `NP` panels
/// over `pairs` input pairs.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
#[inline]
unsafe fn accumulate<const R: usize, const NP: usize>(
    x: *const bf16,
    ldx: usize,
    pairs: usize,
    panels: [*const PairLane; NP],
    pf: Prefetch,
) -> [[__m512; NP]; R] {
    let mut acc = [[_mm512_setzero_ps(); NP]; R];
    for q in 0..pairs {
        let mut lane = [_mm512_setzero_si512(); NP];
        for j in 0..NP {
            lane[j] = _mm512_load_si512(panels[j].add(q).cast());
        }
        // A hint only: it never faults, so running past the next group is harmless.
        _mm_prefetch::<_MM_HINT_T1>(pf.base.wrapping_add(q * pf.step));
        for (r, acc_r) in acc.iter_mut().enumerate() {
            // The pair (x[2q], x[2q+1]) as one 32-bit value, in every lane.
            let pair = x.add(r * ldx + 2 * q).cast::<i32>().read_unaligned();
            let a: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
            for j in 0..NP {
                acc_r[j] = _mm512_dpbf16_ps(
                    acc_r[j],
                    std::mem::transmute::<__m512i, __m512bh>(lane[j]),
                    a,
                );
            }
        }
    }
    acc
}

/// One tile of `matmul`: rows `r0..r0+R`, panels `p..p+NP`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
#[inline]
unsafe fn matmul_tile<const R: usize, const NP: usize>(
    x: &[bf16],
    r0: usize,
    w: &PackedBf16Matrix,
    p: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    pf: Prefetch,
) {
    let (pairs, n) = (w.pairs(), w.out_dim());
    let ldx = bf16_row_stride(w.in_dim());
    let panels: [*const PairLane; NP] = std::array::from_fn(|j| w.panel(p + j).as_ptr());
    let acc = accumulate::<R, NP>(x.as_ptr().add(r0 * ldx), ldx, pairs, panels, pf);
    for j in 0..NP {
        let col = (p + j) * PANEL;
        let mask = column_mask(p + j, n);
        let b = match bias {
            Some(b) => _mm512_maskz_loadu_ps(mask, b.as_ptr().add(col)),
            None => _mm512_setzero_ps(),
        };
        for (r, acc_r) in acc.iter().enumerate() {
            let dst = out.as_mut_ptr().add((r0 + r) * n + col);
            _mm512_mask_storeu_ps(dst, mask, _mm512_add_ps(acc_r[j], b));
        }
    }
}

/// One tile of `swiglu`: rows `r0..r0+R`, gate and up panel `p`; stores bf16.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
#[inline]
unsafe fn swiglu_tile<const R: usize>(
    x: &[bf16],
    r0: usize,
    w: &PackedBf16GateUp,
    p: usize,
    out: &mut [bf16],
    pf: Prefetch,
) {
    let (pairs, n) = (w.pairs(), w.hidden_dim());
    let (ldx, ldo) = (bf16_row_stride(w.in_dim()), bf16_row_stride(n));
    let (gate, up) = w.panels(p);
    let panels = [gate.as_ptr(), up.as_ptr()];
    let acc = accumulate::<R, 2>(x.as_ptr().add(r0 * ldx), ldx, pairs, panels, pf);
    let mask = column_mask(p, n);
    for (r, acc_r) in acc.iter().enumerate() {
        let h = _mm512_mul_ps(silu(acc_r[0]), acc_r[1]);
        let h: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(h));
        let dst = out.as_mut_ptr().add((r0 + r) * ldo + p * PANEL);
        _mm256_mask_storeu_epi16(dst.cast(), mask, h);
    }
}

/// See [`super::Bf16Kernel::convert`].
///
/// # Safety
/// The CPU supports AVX-512F/BW/VL and AVX512-BF16; `x` holds `rows * cols` values and
/// `out` `rows * bf16_row_stride(cols)`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
pub unsafe fn convert(x: &[f32], rows: usize, cols: usize, out: &mut [bf16]) {
    let stride = bf16_row_stride(cols);
    for r in 0..rows {
        let (src, dst) = (x.as_ptr().add(r * cols), out.as_mut_ptr().add(r * stride));
        // Addresses past a row's end are only used under a zero load mask (no access).
        let mut c = 0;
        while c < stride {
            // Masked loads read only columns below `cols` (the rest are zero), masked
            // stores write only up to the padded stride.
            let lane_mask = |start: usize, end: usize| -> __mmask16 {
                let valid = end.saturating_sub(start).min(PANEL);
                ((1u32 << valid) - 1) as __mmask16
            };
            let lo = _mm512_maskz_loadu_ps(lane_mask(c, cols), src.wrapping_add(c));
            let hi = _mm512_maskz_loadu_ps(lane_mask(c + PANEL, cols), src.wrapping_add(c + PANEL));
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            let valid = (stride - c).min(2 * PANEL);
            let store: __mmask32 = if valid == 2 * PANEL {
                u32::MAX
            } else {
                (1u32 << valid) - 1
            };
            _mm512_mask_storeu_epi16(dst.add(c).cast(), store, v);
            c += 2 * PANEL;
        }
    }
}

/// `out = x W^T (+ bias)`; see [`super::Bf16Kernel::matmul`].
///
/// # Safety
/// The CPU supports AVX-512F/BW/VL and AVX512-BF16; `x` holds `rows` rows of stride
/// `bf16_row_stride(w.in_dim())` and `out` `rows * w.out_dim()` values.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
pub unsafe fn matmul(
    x: &[bf16],
    rows: usize,
    w: &PackedBf16Matrix,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (panels, pairs) = (w.panels(), w.pairs());
    let tiles = rows.div_ceil(MR);
    let mut p = 0;
    while p < panels {
        let pair = p + 1 < panels;
        let next = p + if pair { 2 } else { 1 };
        let next_np = panels.saturating_sub(next).min(2);
        let next_ptr = (next_np > 0).then(|| w.panel(next).as_ptr().cast::<f32>());
        let mut r0 = 0;
        while r0 < rows {
            let r = (rows - r0).min(MR);
            let here = w.panel(p).as_ptr().cast();
            let pf = Prefetch::share(next_ptr, here, next_np, pairs, r0 / MR, tiles);
            if pair {
                dispatch_rows!(r, matmul_tile, [2], x, r0, w, p, bias, out, pf);
            } else {
                dispatch_rows!(r, matmul_tile, [1], x, r0, w, p, bias, out, pf);
            }
            r0 += r;
        }
        p += if pair { 2 } else { 1 };
    }
}

/// `out = bf16(SiLU(x G^T) * (x U^T))`; see [`super::Bf16Kernel::swiglu`].
///
/// # Safety
/// As for [`matmul`], with `out` holding `rows * bf16_row_stride(w.hidden_dim())`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
pub unsafe fn swiglu(x: &[bf16], rows: usize, w: &PackedBf16GateUp, out: &mut [bf16]) {
    let (panels, pairs) = (w.hidden_dim().div_ceil(PANEL), w.pairs());
    let tiles = rows.div_ceil(MR);
    for p in 0..panels {
        // Gate and up panel `p + 1` are contiguous: one region of 2 panels.
        let next_ptr = (p + 1 < panels).then(|| w.panels(p + 1).0.as_ptr().cast::<f32>());
        let mut r0 = 0;
        while r0 < rows {
            let r = (rows - r0).min(MR);
            let here = w.panels(p).0.as_ptr().cast();
            let pf = Prefetch::share(next_ptr, here, 2, pairs, r0 / MR, tiles);
            dispatch_rows!(r, swiglu_tile, [], x, r0, w, p, out, pf);
            r0 += r;
        }
    }
}
