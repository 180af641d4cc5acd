//! AVX2+FMA micro-kernels over the packed panels, for CPUs without AVX-512 (AMD Zen 2-4
//! desktop and server parts, Intel client cores): a panel's 16 columns are two ymm
//! registers. `matmul` tiles are up to 6 rows x 1 panel (12 accumulators; per k step 2
//! panel loads, 6 broadcasts, 12 FMAs: the BLIS/MLAS shape for 16 ymm registers);
//! `swiglu` tiles are up to 3 rows x the gate and up panels (12 accumulators). Loop order
//! as in the AVX-512 kernels: panel (pair) outer, row tiles inner, so the weights stream
//! from memory once per call and the other row tiles re-read them from L2, with the next
//! panel group prefetched into L2 while a group computes.
#![cfg(target_arch = "x86_64")]

use super::avx512::Prefetch;
use super::{PackedGateUp, PackedMatrix, PANEL};
use std::arch::x86_64::*;

/// Rows per `matmul` tile (2 x 6 accumulators + 2 lanes + 1 broadcast <= 16 ymm).
const MR: usize = 6;
/// Rows per `swiglu` tile (4 x 3 accumulators + a broadcast; the lanes are FMA operands).
const MR_SWIGLU: usize = 3;
/// ymm registers per panel.
const HALVES: usize = PANEL / 8;

/// Accumulates `R` rows of `x` (row stride `ldx`) against `NP` panels over `k` steps:
/// `acc[r][2j + h]` holds columns `8h..8h+8` of panel `j`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn accumulate<const R: usize, const NP: usize, const NV: usize>(
    x: *const f32,
    ldx: usize,
    k: usize,
    panels: [*const f32; NP],
    pf: Prefetch,
) -> [[__m256; NV]; R] {
    debug_assert_eq!(NV, NP * HALVES);
    let mut acc = [[_mm256_setzero_ps(); NV]; R];
    for kk in 0..k {
        let mut lane = [_mm256_setzero_ps(); NV];
        for j in 0..NP {
            for h in 0..HALVES {
                lane[j * HALVES + h] = _mm256_load_ps(panels[j].add(kk * PANEL + 8 * h));
            }
        }
        // A hint only: it never faults, so running past the next group is harmless.
        _mm_prefetch::<_MM_HINT_T1>(pf.base.wrapping_add(kk * pf.step));
        for (r, acc_r) in acc.iter_mut().enumerate() {
            let a = _mm256_broadcast_ss(&*x.add(r * ldx + kk));
            for v in 0..NV {
                acc_r[v] = _mm256_fmadd_ps(a, lane[v], acc_r[v]);
            }
        }
    }
    acc
}

/// Stores the first `valid` (1..=8) lanes of `v` to `dst`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn store_partial(dst: *mut f32, v: __m256, valid: usize) {
    if valid >= 8 {
        _mm256_storeu_ps(dst, v);
    } else {
        let mut tmp = [0.0f32; 8];
        _mm256_storeu_ps(tmp.as_mut_ptr(), v);
        std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, valid);
    }
}

/// Loads the first `valid` (1..=8) values of `src`, zeros after.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn load_partial(src: *const f32, valid: usize) -> __m256 {
    if valid >= 8 {
        _mm256_loadu_ps(src)
    } else {
        let mut tmp = [0.0f32; 8];
        std::ptr::copy_nonoverlapping(src, tmp.as_mut_ptr(), valid);
        _mm256_loadu_ps(tmp.as_ptr())
    }
}

/// One tile of `matmul`: rows `r0..r0+R`, panel `p`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn matmul_tile<const R: usize>(
    x: &[f32],
    r0: usize,
    w: &PackedMatrix,
    p: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
    pf: Prefetch,
) {
    let (k, n) = (w.in_dim, w.out_dim);
    let panel = [w.panel(p).as_ptr().cast::<f32>()];
    let acc = accumulate::<R, 1, HALVES>(x.as_ptr().add(r0 * k), k, k, panel, pf);
    let col = p * PANEL;
    for h in 0..HALVES {
        let c = col + 8 * h;
        if c >= n {
            break;
        }
        let valid = (n - c).min(8);
        let b = match bias {
            Some(b) => load_partial(b.as_ptr().add(c), valid),
            None => _mm256_setzero_ps(),
        };
        for (r, acc_r) in acc.iter().enumerate() {
            let dst = out.as_mut_ptr().add((r0 + r) * n + c);
            store_partial(dst, _mm256_add_ps(acc_r[h], b), valid);
        }
    }
}

/// One tile of `swiglu`: rows `r0..r0+R`, gate and up panel `p`.
#[target_feature(enable = "avx2,fma")]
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
    let acc = accumulate::<R, 2, { 2 * HALVES }>(x.as_ptr().add(r0 * k), k, k, panels, pf);
    for h in 0..HALVES {
        let c = p * PANEL + 8 * h;
        if c >= n {
            break;
        }
        let valid = (n - c).min(8);
        for (r, acc_r) in acc.iter().enumerate() {
            let hidden = _mm256_mul_ps(silu(acc_r[h]), acc_r[HALVES + h]);
            store_partial(out.as_mut_ptr().add((r0 + r) * n + c), hidden, valid);
        }
    }
}

/// Row tiles of at most `mr` rows, as even as possible (50 rows, 6: five of 6, four of 5).
fn tile_rows(rows: usize, mr: usize, t: usize) -> (usize, usize) {
    let tiles = rows.div_ceil(mr);
    let (base, extra) = (rows / tiles, rows % tiles);
    let r0 = t * base + t.min(extra);
    (r0, base + usize::from(t < extra))
}

/// `out = x W^T (+ bias)`; see [`super::Kernel::matmul`].
///
/// # Safety
/// The CPU supports AVX2 and FMA; `x` holds `rows * w.in_dim` and `out`
/// `rows * w.out_dim`.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn matmul(
    x: &[f32],
    rows: usize,
    w: &PackedMatrix,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (panels, k) = (w.panels(), w.in_dim);
    let tiles = rows.div_ceil(MR);
    for p in 0..panels {
        let next_ptr = (p + 1 < panels).then(|| w.panel(p + 1).as_ptr().cast::<f32>());
        let here = w.panel(p).as_ptr().cast();
        for t in 0..tiles {
            let (r0, r) = tile_rows(rows, MR, t);
            let pf = Prefetch::share(next_ptr, here, 1, k, t, tiles);
            match r {
                1 => matmul_tile::<1>(x, r0, w, p, bias, out, pf),
                2 => matmul_tile::<2>(x, r0, w, p, bias, out, pf),
                3 => matmul_tile::<3>(x, r0, w, p, bias, out, pf),
                4 => matmul_tile::<4>(x, r0, w, p, bias, out, pf),
                5 => matmul_tile::<5>(x, r0, w, p, bias, out, pf),
                _ => matmul_tile::<MR>(x, r0, w, p, bias, out, pf),
            }
        }
    }
}

/// `out = SiLU(x G^T) * (x U^T)`; see [`super::Kernel::swiglu`].
///
/// # Safety
/// As for [`matmul`], with `out` holding `rows * w.hidden_dim()`.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn swiglu(x: &[f32], rows: usize, w: &PackedGateUp, out: &mut [f32]) {
    let (panels, k) = (w.hidden_dim().div_ceil(PANEL), w.in_dim());
    let tiles = rows.div_ceil(MR_SWIGLU);
    for p in 0..panels {
        // Gate and up panel `p + 1` are contiguous: one region of 2 panels.
        let next_ptr = (p + 1 < panels).then(|| w.panels(p + 1).0.as_ptr().cast::<f32>());
        let here = w.panels(p).0.as_ptr().cast();
        for t in 0..tiles {
            let (r0, r) = tile_rows(rows, MR_SWIGLU, t);
            let pf = Prefetch::share(next_ptr, here, 2, k, t, tiles);
            match r {
                1 => swiglu_tile::<1>(x, r0, w, p, out, pf),
                2 => swiglu_tile::<2>(x, r0, w, p, out, pf),
                _ => swiglu_tile::<MR_SWIGLU>(x, r0, w, p, out, pf),
            }
        }
    }
}

/// `SiLU(g) = g / (1 + exp(-g))`, vectorised.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn silu(g: __m256) -> __m256 {
    let e = exp(_mm256_sub_ps(_mm256_setzero_ps(), g));
    _mm256_div_ps(g, _mm256_add_ps(_mm256_set1_ps(1.0), e))
}

/// `exp(x)` to about 2 ulp: the AVX-512 kernel's Cephes reduction and polynomial, with
/// the power of two built in the exponent bits (inputs clamped to [-87, 88], where
/// `2^n` stays a normal float; beyond, SiLU's result is 0 or `g` to f32 precision).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn exp(x: __m256) -> __m256 {
    let x = _mm256_max_ps(
        _mm256_min_ps(x, _mm256_set1_ps(88.0)),
        _mm256_set1_ps(-87.0),
    );
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
    let mut p = _mm256_set1_ps(1.987_569_1e-4);
    for c in [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let r2 = _mm256_mul_ps(r, r);
    let y = _mm256_fmadd_ps(p, r2, _mm256_add_ps(r, _mm256_set1_ps(1.0)));
    let two_n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
        _mm256_cvtps_epi32(n),
        _mm256_set1_epi32(127),
    )));
    _mm256_mul_ps(y, two_n)
}

#[cfg(test)]
mod tests {
    use super::tile_rows;

    #[test]
    fn row_tiles_are_even_and_cover_every_row() {
        for rows in 1..=60usize {
            for mr in [3, 6] {
                let tiles = rows.div_ceil(mr);
                let mut next = 0;
                for t in 0..tiles {
                    let (r0, r) = tile_rows(rows, mr, t);
                    assert_eq!(r0, next);
                    assert!((1..=mr).contains(&r), "rows {rows} mr {mr}: tile of {r}");
                    next += r;
                }
                assert_eq!(next, rows);
            }
        }
    }
}
