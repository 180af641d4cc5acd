//! AVX2+FMA micro-kernels over the packed panels, for CPUs without AVX-512 (AMD Zen 2-4
//! desktop and server parts, Intel client cores): a panel's 16 columns are two ymm
//! registers. `matmul` tiles are up to 6 rows x 1 panel (12 accumulators; per k step 2
//! panel loads, 6 broadcasts, 12 FMAs: the BLIS/MLAS shape for 16 ymm registers);
//! `swiglu` runs the same tile over the gate panel, then the up panel.
//!
//! Blocking: a panel (group) is cut into k-blocks small enough to stay in L1 (16 KiB of
//! weights) while every row tile runs over it, so the weights are read from memory once
//! per call and from L2 never again (without the blocking every row tile re-read the
//! whole panel from L2, which bounded the kernels by L2 bandwidth at half of ONNX
//! Runtime's speed). Partial sums live in the output (`matmul`) or a stack buffer
//! (`swiglu`, whose epilogue needs both sums). The first row tile of a block prefetches
//! the next block into L2.
#![cfg(target_arch = "x86_64")]

use super::{PackedGateUp, PackedMatrix, EXP_LN2_HI, EXP_LN2_LO, EXP_POLY, PANEL};
use std::arch::x86_64::*;

/// Rows per `matmul` tile (2 x 6 accumulators + 2 lanes + 1 broadcast <= 16 ymm).
const MR: usize = 6;
/// Rows per `swiglu` tile (gate, then up, each as a `matmul` tile).
const MR_SWIGLU: usize = MR;
/// ymm registers per panel.
const HALVES: usize = PANEL / 8;
/// k steps per block of `matmul` (256 lanes of 64 bytes = 16 KiB of weights).
const KC: usize = 256;
/// k steps per block of `swiglu` (gate and up: 2 x 128 lanes = 16 KiB).
const KC_SWIGLU: usize = 128;
/// Rows whose `swiglu` partial sums one stack buffer holds (8 KiB; a chunk of H = 50 is
/// one pass over the weights).
const SB: usize = 64;

/// Adds `R` rows of `x` (row stride `ldx`) times `NP` panels over `kn` steps to `acc`:
/// `acc[r][2j + h]` holds columns `8h..8h+8` of panel `j`. With `prefetch`, each step
/// also hints the lane one block (`ahead` lanes) further into L2.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn accumulate<const R: usize, const NP: usize, const NV: usize>(
    mut acc: [[__m256; NV]; R],
    x: *const f32,
    ldx: usize,
    kn: usize,
    panels: [*const f32; NP],
    prefetch: Option<usize>,
) -> [[__m256; NV]; R] {
    debug_assert_eq!(NV, NP * HALVES);
    for kk in 0..kn {
        let mut lane = [_mm256_setzero_ps(); NV];
        for j in 0..NP {
            for h in 0..HALVES {
                lane[j * HALVES + h] = _mm256_load_ps(panels[j].add(kk * PANEL + 8 * h));
            }
            if let Some(ahead) = prefetch {
                // A hint only: it never faults, so running past the panel is harmless.
                let at = panels[j].wrapping_add((kk + ahead) * PANEL);
                _mm_prefetch::<_MM_HINT_T1>(at.cast());
            }
        }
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
pub(super) unsafe fn store_partial(dst: *mut f32, v: __m256, valid: usize) {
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
pub(super) unsafe fn load_partial(src: *const f32, valid: usize) -> __m256 {
    if valid >= 8 {
        _mm256_loadu_ps(src)
    } else {
        let mut tmp = [0.0f32; 8];
        std::ptr::copy_nonoverlapping(src, tmp.as_mut_ptr(), valid);
        _mm256_loadu_ps(tmp.as_ptr())
    }
}

/// A row tile's sums: `R` rows x one panel, `tile[r][h]` holding columns `8h..8h+8`.
pub(super) type Tile<const R: usize> = [[__m256; HALVES]; R];

/// The first column and valid lanes of half `h` of the panel at column `col` in an
/// output `n` wide, or `None` past its edge.
fn half_at(col: usize, n: usize, h: usize) -> Option<(usize, usize)> {
    let c = col + 8 * h;
    (c < n).then(|| (c, (n - c).min(8)))
}

/// Loads a tile's partial sums from `out` (rows `r0..r0+R` of stride `n`, the panel at
/// column `col`); lanes past `n` are zero.
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn load_out<const R: usize>(
    out: &[f32],
    (r0, n, col): (usize, usize, usize),
) -> Tile<R> {
    let mut acc = [[_mm256_setzero_ps(); HALVES]; R];
    for (r, acc_r) in acc.iter_mut().enumerate() {
        for (h, a) in acc_r.iter_mut().enumerate() {
            if let Some((c, valid)) = half_at(col, n, h) {
                *a = load_partial(out.as_ptr().add((r0 + r) * n + c), valid);
            }
        }
    }
    acc
}

/// Stores a tile to `out` (as in [`load_out`]) plus `bias` per column (zero without
/// one); lanes past `n` are not written.
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn store_out<const R: usize>(
    acc: &Tile<R>,
    out: &mut [f32],
    (r0, n, col): (usize, usize, usize),
    bias: Option<&[f32]>,
) {
    for h in 0..HALVES {
        let Some((c, valid)) = half_at(col, n, h) else {
            break;
        };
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

/// Loads a tile of whole-panel partial sums whose row `r` starts at `row0 + r * stride`.
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn load_rows<const R: usize>(row0: *const f32, stride: usize) -> Tile<R> {
    std::array::from_fn(|r| std::array::from_fn(|h| _mm256_loadu_ps(row0.add(r * stride + 8 * h))))
}

/// Stores a tile as [`load_rows`] reads it.
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn store_rows<const R: usize>(acc: &Tile<R>, row0: *mut f32, stride: usize) {
    for (r, acc_r) in acc.iter().enumerate() {
        for (h, a) in acc_r.iter().enumerate() {
            _mm256_storeu_ps(row0.add(r * stride + 8 * h), *a);
        }
    }
}

/// Where a k-block sits and whether its tile prefetches the next one.
#[derive(Clone, Copy)]
pub(super) struct Block {
    /// First k step.
    pub(super) k0: usize,
    /// Steps in the block.
    pub(super) kn: usize,
    /// The first block of the panel (partial sums start at zero).
    pub(super) first: bool,
    /// The last block (the epilogue runs).
    pub(super) last: bool,
    /// Prefetch distance in lanes (the first row tile of a block only).
    pub(super) prefetch: Option<usize>,
}

/// One tile of `matmul` over one k-block: rows `r0..r0+R`, panel `p`; partial sums are
/// kept in `out`, the bias added after the last block.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn matmul_tile<const R: usize>(
    x: &[f32],
    r0: usize,
    w: &PackedMatrix,
    p: usize,
    block: Block,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (k, at) = (w.in_dim, (r0, w.out_dim, p * PANEL));
    let acc = match block.first {
        true => [[_mm256_setzero_ps(); HALVES]; R],
        false => load_out::<R>(out, at),
    };
    let panel = [w.panel(p).as_ptr().cast::<f32>().add(block.k0 * PANEL)];
    let x0 = x.as_ptr().add(r0 * k + block.k0);
    let acc = accumulate::<R, 1, HALVES>(acc, x0, k, block.kn, panel, block.prefetch);
    store_out(&acc, out, at, bias.filter(|_| block.last));
}

/// One tile of `swiglu` over one k-block: rows `r0..r0+R` of `x` against gate panel `p`,
/// then up panel `p` (one panel at a time keeps 12 accumulators and 2 lanes in the 16
/// ymm registers); partial sums in `partial` (row `r0 - s0 + r`: gate then up), the
/// epilogue after the last block.
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn swiglu_tile<const R: usize>(
    x: &[f32],
    r0: usize,
    s0: usize,
    w: &PackedGateUp,
    p: usize,
    block: Block,
    partial: &mut [[f32; 2 * PANEL]; SB],
    out: &mut [f32],
) {
    let (k, n) = (w.in_dim(), w.hidden_dim());
    let (gate, up) = w.panels(p);
    let x0 = x.as_ptr().add(r0 * k + block.k0);
    let mut sums = [[[_mm256_setzero_ps(); HALVES]; R]; 2];
    for (which, lanes) in [gate, up].into_iter().enumerate() {
        // Row `r0 - s0` of the partial sums, this panel's half (gate, then up).
        let row0 = partial
            .as_mut_ptr()
            .cast::<f32>()
            .add((r0 - s0) * 2 * PANEL + which * PANEL);
        let acc = match block.first {
            true => [[_mm256_setzero_ps(); HALVES]; R],
            false => load_rows::<R>(row0, 2 * PANEL),
        };
        let panel = [lanes.as_ptr().cast::<f32>().add(block.k0 * PANEL)];
        let acc = accumulate::<R, 1, HALVES>(acc, x0, k, block.kn, panel, block.prefetch);
        if block.last {
            sums[which] = acc;
        } else {
            store_rows(&acc, row0, 2 * PANEL);
        }
    }
    if !block.last {
        return;
    }
    let [gate_sums, up_sums] = sums;
    for (r, (g, u)) in gate_sums.iter().zip(&up_sums).enumerate() {
        for (h, (&g, &u)) in g.iter().zip(u).enumerate() {
            let c = p * PANEL + 8 * h;
            if c >= n {
                break;
            }
            let hidden = _mm256_mul_ps(silu(g), u);
            store_partial(
                out.as_mut_ptr().add((r0 + r) * n + c),
                hidden,
                (n - c).min(8),
            );
        }
    }
}

/// Row tiles of at most `mr` rows, as even as possible (50 rows, 6: five of 6, four of 5).
pub(super) fn tile_rows(rows: usize, mr: usize, t: usize) -> (usize, usize) {
    let tiles = rows.div_ceil(mr);
    let (base, extra) = (rows / tiles, rows % tiles);
    let r0 = t * base + t.min(extra);
    (r0, base + usize::from(t < extra))
}

/// The k-blocks of `k` steps, `kc` at a time.
pub(super) fn blocks(k: usize, kc: usize) -> impl Iterator<Item = Block> {
    let count = k.div_ceil(kc).max(1);
    (0..count).map(move |b| Block {
        k0: b * kc,
        kn: (k - b * kc).min(kc),
        first: b == 0,
        last: b + 1 == count,
        prefetch: None,
    })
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
    let tiles = rows.div_ceil(MR);
    for p in 0..w.panels() {
        for block in blocks(w.in_dim, KC) {
            for t in 0..tiles {
                let (r0, r) = tile_rows(rows, MR, t);
                let block = Block {
                    prefetch: (t == 0).then_some(KC),
                    ..block
                };
                match r {
                    1 => matmul_tile::<1>(x, r0, w, p, block, bias, out),
                    2 => matmul_tile::<2>(x, r0, w, p, block, bias, out),
                    3 => matmul_tile::<3>(x, r0, w, p, block, bias, out),
                    4 => matmul_tile::<4>(x, r0, w, p, block, bias, out),
                    5 => matmul_tile::<5>(x, r0, w, p, block, bias, out),
                    _ => matmul_tile::<MR>(x, r0, w, p, block, bias, out),
                }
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
    let panels = w.hidden_dim().div_ceil(PANEL);
    let mut partial = [[0.0f32; 2 * PANEL]; SB];
    for p in 0..panels {
        let mut s0 = 0;
        while s0 < rows {
            let sr = (rows - s0).min(SB);
            let tiles = sr.div_ceil(MR_SWIGLU);
            for block in blocks(w.in_dim(), KC_SWIGLU) {
                for t in 0..tiles {
                    let (r, n) = tile_rows(sr, MR_SWIGLU, t);
                    let block = Block {
                        prefetch: (t == 0 && s0 == 0).then_some(KC_SWIGLU),
                        ..block
                    };
                    let r0 = s0 + r;
                    match n {
                        1 => swiglu_tile::<1>(x, r0, s0, w, p, block, &mut partial, out),
                        2 => swiglu_tile::<2>(x, r0, s0, w, p, block, &mut partial, out),
                        3 => swiglu_tile::<3>(x, r0, s0, w, p, block, &mut partial, out),
                        4 => swiglu_tile::<4>(x, r0, s0, w, p, block, &mut partial, out),
                        5 => swiglu_tile::<5>(x, r0, s0, w, p, block, &mut partial, out),
                        _ => swiglu_tile::<MR_SWIGLU>(x, r0, s0, w, p, block, &mut partial, out),
                    }
                }
            }
            s0 += sr;
        }
    }
}

/// `SiLU(g) = g / (1 + exp(-g))`, vectorised.
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(super) unsafe fn silu(g: __m256) -> __m256 {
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
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_HI), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_LO), r);
    let mut p = _mm256_set1_ps(EXP_POLY[0]);
    for &c in &EXP_POLY[1..] {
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
