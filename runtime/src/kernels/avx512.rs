//! AVX-512F micro-kernels: a tile of up to 10 rows x 2 panels (32 columns) lives in 20
//! zmm accumulators; each step loads two panel lanes and FMAs them with broadcast
//! elements of `x`. Loop order: panel pair outer, row tiles inner, so a panel pair
//! (in_dim x 128 bytes) is read from memory once and from L2 for the other row tiles.
//! While the tiles of a group run they prefetch the next group into L2, spread evenly
//! over their k steps (measured: ~5% faster under load than leaving it to the hardware
//! prefetcher, which stalls each group's first tile on L3).
#![cfg(target_arch = "x86_64")]

use super::{PackedGateUp, PackedMatrix, EXP_LN2_HI, EXP_LN2_LO, EXP_POLY, PANEL};
use std::arch::x86_64::*;

/// Rows per tile: 10 x 2 accumulators + 2 panel lanes + 1 broadcast fit in 32 zmm.
const MR: usize = 10;

/// Where a tile prefetches the next panel group into L2 while it computes: one
/// `prefetcht1` per k step at `base + kk * step` bytes.
#[derive(Clone, Copy)]
pub(super) struct Prefetch {
    pub(super) base: *const i8,
    pub(super) step: usize,
}

impl Prefetch {
    /// The share of tile `t` (of `tiles`) in prefetching `np` panels of `k` lanes from
    /// `next`: the tiles of a panel group split the next group's lines between them, so
    /// the weights stream from L3 evenly instead of stalling the group's first tile.
    /// Without a next group it touches one line of `here` (cached; a null address
    /// would cost a page walk per hint).
    pub(super) fn share(
        next: Option<*const f32>,
        here: *const f32,
        np: usize,
        k: usize,
        t: usize,
        tiles: usize,
    ) -> Self {
        match next {
            Some(next) => {
                let step = (np * size_of::<[f32; PANEL]>()).div_ceil(tiles);
                Self {
                    base: next.cast::<i8>().wrapping_add(t * k * step),
                    step,
                }
            }
            None => Self {
                base: here.cast(),
                step: 0,
            },
        }
    }
}

/// Accumulates `R` rows of `x` (row stride `ldx`) against `NP` panels over `k` steps.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn accumulate<const R: usize, const NP: usize>(
    x: *const f32,
    ldx: usize,
    k: usize,
    panels: [*const f32; NP],
    pf: Prefetch,
) -> [[__m512; NP]; R] {
    let mut acc = [[_mm512_setzero_ps(); NP]; R];
    for kk in 0..k {
        let mut lane = [_mm512_setzero_ps(); NP];
        for j in 0..NP {
            lane[j] = _mm512_load_ps(panels[j].add(kk * PANEL));
        }
        // A hint only: it never faults, so running past the next group is harmless.
        _mm_prefetch::<_MM_HINT_T1>(pf.base.wrapping_add(kk * pf.step));
        for (r, acc_r) in acc.iter_mut().enumerate() {
            let a = _mm512_set1_ps(*x.add(r * ldx + kk));
            for j in 0..NP {
                acc_r[j] = _mm512_fmadd_ps(a, lane[j], acc_r[j]);
            }
        }
    }
    acc
}

/// Lane mask for the columns of panel `p` below `out_dim`.
#[inline]
pub(super) fn column_mask(p: usize, out_dim: usize) -> __mmask16 {
    let valid = out_dim - p * PANEL;
    if valid >= PANEL {
        0xFFFF
    } else {
        ((1u32 << valid) - 1) as __mmask16
    }
}

/// One tile of `matmul`: rows `r0..r0+R`, panels `p..p+NP`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn matmul_tile<const R: usize, const NP: usize>(
    x: &[f32],
    r0: usize,
    w: &PackedMatrix,
    p: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    pf: Prefetch,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    let panels: [*const f32; NP] = std::array::from_fn(|j| w.panel(p + j).as_ptr().cast());
    let acc = accumulate::<R, NP>(x.as_ptr().add(r0 * k), k, k, panels, pf);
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

/// One tile of `swiglu`: rows `r0..r0+R`, gate and up panel `p`.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn swiglu_tile<const R: usize>(
    x: &[f32],
    r0: usize,
    w: &PackedGateUp,
    p: usize,
    out: &mut [f32],
    pf: Prefetch,
) {
    let (k, n) = (w.in_dim(), w.hidden_dim());
    let (gate, up) = w.panels(p);
    let panels = [gate.as_ptr().cast(), up.as_ptr().cast()];
    let acc = accumulate::<R, 2>(x.as_ptr().add(r0 * k), k, k, panels, pf);
    let mask = column_mask(p, n);
    for (r, acc_r) in acc.iter().enumerate() {
        let h = _mm512_mul_ps(silu(acc_r[0]), acc_r[1]);
        _mm512_mask_storeu_ps(out.as_mut_ptr().add((r0 + r) * n + p * PANEL), mask, h);
    }
}

/// Calls `$tile::<R, ...>` with `R` the const for the runtime row count `$rows` (1..=MR).
macro_rules! dispatch_rows {
    ($rows:expr, $tile:ident, [$($np:tt)*], $($arg:expr),*) => {
        match $rows {
            1 => $tile::<1 $(, $np)*>($($arg),*),
            2 => $tile::<2 $(, $np)*>($($arg),*),
            3 => $tile::<3 $(, $np)*>($($arg),*),
            4 => $tile::<4 $(, $np)*>($($arg),*),
            5 => $tile::<5 $(, $np)*>($($arg),*),
            6 => $tile::<6 $(, $np)*>($($arg),*),
            7 => $tile::<7 $(, $np)*>($($arg),*),
            8 => $tile::<8 $(, $np)*>($($arg),*),
            9 => $tile::<9 $(, $np)*>($($arg),*),
            _ => $tile::<MR $(, $np)*>($($arg),*),
        }
    };
}
pub(super) use dispatch_rows;

/// `out = x W^T (+ bias)`; see [`super::Kernel::matmul`].
///
/// # Safety
/// The CPU supports AVX-512F; `x` holds `rows * w.in_dim` and `out` `rows * w.out_dim`.
#[target_feature(enable = "avx512f")]
pub unsafe fn matmul(
    x: &[f32],
    rows: usize,
    w: &PackedMatrix,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (panels, k) = (w.panels(), w.in_dim);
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
            let pf = Prefetch::share(next_ptr, here, next_np, k, r0 / MR, tiles);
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

/// `out = SiLU(x G^T) * (x U^T)`; see [`super::Kernel::swiglu`].
///
/// # Safety
/// As for [`matmul`], with `out` holding `rows * w.hidden_dim()`.
#[target_feature(enable = "avx512f")]
pub unsafe fn swiglu(x: &[f32], rows: usize, w: &PackedGateUp, out: &mut [f32]) {
    let (panels, k) = (w.hidden_dim().div_ceil(PANEL), w.in_dim());
    let tiles = rows.div_ceil(MR);
    for p in 0..panels {
        // Gate and up panel `p + 1` are contiguous: one region of 2 panels.
        let next_ptr = (p + 1 < panels).then(|| w.panels(p + 1).0.as_ptr().cast::<f32>());
        let mut r0 = 0;
        while r0 < rows {
            let r = (rows - r0).min(MR);
            let here = w.panels(p).0.as_ptr().cast();
            let pf = Prefetch::share(next_ptr, here, 2, k, r0 / MR, tiles);
            dispatch_rows!(r, swiglu_tile, [], x, r0, w, p, out, pf);
            r0 += r;
        }
    }
}

/// `SiLU(g) = g / (1 + exp(-g))`, vectorised.
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn silu(g: __m512) -> __m512 {
    let e = exp(_mm512_sub_ps(_mm512_setzero_ps(), g));
    _mm512_div_ps(g, _mm512_add_ps(_mm512_set1_ps(1.0), e))
}

/// `exp(x)` to about 2 ulp: Cephes' range reduction and degree-6 polynomial, with
/// `scalef` for the power of two (overflow gives +inf, underflow 0).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn exp(x: __m512) -> __m512 {
    let x = _mm512_max_ps(
        _mm512_min_ps(x, _mm512_set1_ps(100.0)),
        _mm512_set1_ps(-100.0),
    );
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
    );
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(EXP_LN2_HI), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(EXP_LN2_LO), r);
    let mut p = _mm512_set1_ps(EXP_POLY[0]);
    for &c in &EXP_POLY[1..] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let r2 = _mm512_mul_ps(r, r);
    let y = _mm512_fmadd_ps(p, r2, _mm512_add_ps(r, _mm512_set1_ps(1.0)));
    _mm512_scalef_ps(y, n)
}
