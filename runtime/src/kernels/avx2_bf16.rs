//! AVX2+FMA kernels for the bf16 path on CPUs without AVX512-BF16 or AMX (AMD Zen 2/3,
//! Intel client cores): the bf16 weights are widened to f32 in registers and multiplied
//! with f32 FMAs. A bf16 value is the top half of an f32, so one k-pair lane (a u32 per
//! column holding `[W[c][2q], W[c][2q+1]]`) gives the odd weights with one AND and the
//! even ones with one shift. The product of two bf16 values is exact in f32, so an FMA
//! adds exactly what the portable kernel adds, in the same order (per pair: odd, then
//! even): the results are bit-identical to it.
//!
//! Tiles, k-blocks and partial sums are those of the f32 AVX2 kernels ([`super::avx2`]):
//! 6 rows x 1 panel, blocks of 16 KiB of weights kept in L1 while every row tile runs
//! over them. A row tile first widens its rows of `x` over the block into a stack buffer
//! (8 values per instruction), so the inner loop broadcasts f32 from L1 like the f32
//! kernel; one widening serves two panels (`matmul`) or two gate/up pairs (`swiglu`),
//! which halved its share of the time (~14 % -> ~8 % of the kernels in `perf`).
//! Broadcasting the bf16 pair and splitting it per row instead (no buffer) was 1.5x
//! slower: two more vector ops per row and step.
//!
//! On such CPUs bf16 is not faster than f32 (both run at the FMA peak); it halves the
//! weight memory and matches what an AMX host computes.
#![cfg(target_arch = "x86_64")]

use super::avx2::{
    blocks, load_out, load_partial, load_rows, silu, store_out, store_rows, tile_rows, Block,
};
use super::bf16::{bf16_row_stride, PackedBf16GateUp, PackedBf16Matrix, PairLane};
use super::PANEL;
use half::bf16;
use std::arch::x86_64::*;

/// Rows per tile (2 x 6 accumulators + 2 weights + 1 mask + 1 broadcast <= 16 ymm).
const MR: usize = 6;
/// ymm registers per panel.
const HALVES: usize = PANEL / 8;
/// Panels one widened tile of `matmul` runs over (each k-block: 2 x 128 lanes of 64
/// bytes = 16 KiB of weights).
const G: usize = 2;
/// Input pairs per block of `matmul`.
const KC: usize = 128;
/// Hidden panels one widened tile of `swiglu` runs over (gate and up each: 4 x 64 lanes
/// = 16 KiB).
const G_SWIGLU: usize = 2;
/// Input pairs per block of `swiglu`.
const KC_SWIGLU: usize = 64;
/// Rows whose `swiglu` partial sums one stack buffer holds (16 KiB).
const SB: usize = 64;

/// The rows of one tile over one block, widened to f32 (`2 * KC` values per row).
type Widened = [[f32; 2 * KC]; MR];
/// Partial gate and up sums of `SB` rows for `G_SWIGLU` hidden panels.
type Partial = [[f32; 2 * PANEL * G_SWIGLU]; SB];

/// Widens `rows` rows of `x` (bf16, row stride `ldx`), values `2 * q0 .. 2 * (q0 + kn)`,
/// into `xf`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn widen(x: *const bf16, ldx: usize, rows: usize, q0: usize, kn: usize, xf: &mut Widened) {
    let n = 2 * kn;
    for (r, dst) in xf.iter_mut().enumerate().take(rows) {
        let src = x.add(r * ldx + 2 * q0);
        let dst = dst.as_mut_ptr();
        let mut i = 0;
        while i + 8 <= n {
            let v = _mm256_cvtepu16_epi32(_mm_loadu_si128(src.add(i).cast()));
            _mm256_storeu_si256(dst.add(i).cast(), _mm256_slli_epi32::<16>(v));
            i += 8;
        }
        for j in i..n {
            *dst.add(j) = (*src.add(j)).to_f32();
        }
    }
}

/// Adds `R` widened rows (`xf`) times one bf16 panel over `kn` pairs to `acc`
/// (`acc[r][h]` holds columns `8h..8h+8`). With `prefetch`, each step also hints the
/// lane one block (`ahead` lanes) further into L2.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn accumulate<const R: usize>(
    mut acc: [[__m256; HALVES]; R],
    xf: &Widened,
    kn: usize,
    panel: *const PairLane,
    prefetch: Option<usize>,
) -> [[__m256; HALVES]; R] {
    let high = _mm256_set1_epi32(0xFFFF_0000_u32 as i32);
    for q in 0..kn {
        let lane = panel.add(q).cast::<__m256i>();
        if let Some(ahead) = prefetch {
            // A hint only: it never faults, so running past the panel is harmless.
            _mm_prefetch::<_MM_HINT_T1>(panel.wrapping_add(q + ahead).cast());
        }
        // Odd weights: the high halves, in place.
        let odd: [__m256; HALVES] = std::array::from_fn(|h| {
            _mm256_castsi256_ps(_mm256_and_si256(_mm256_load_si256(lane.add(h)), high))
        });
        for (r, acc_r) in acc.iter_mut().enumerate() {
            let a = _mm256_broadcast_ss(&xf[r][2 * q + 1]);
            for h in 0..HALVES {
                acc_r[h] = _mm256_fmadd_ps(a, odd[h], acc_r[h]);
            }
        }
        // Even weights: the low halves shifted up. The lane is read again (from L1)
        // rather than kept, which would take two more registers.
        let even: [__m256; HALVES] = std::array::from_fn(|h| {
            let raw = std::ptr::read_volatile(lane.add(h));
            _mm256_castsi256_ps(_mm256_slli_epi32::<16>(raw))
        });
        for (r, acc_r) in acc.iter_mut().enumerate() {
            let a = _mm256_broadcast_ss(&xf[r][2 * q]);
            for h in 0..HALVES {
                acc_r[h] = _mm256_fmadd_ps(a, even[h], acc_r[h]);
            }
        }
    }
    acc
}

/// One tile of `matmul` over one block: rows `r0..r0+R` (widened in `xf`), panel `p`;
/// partial sums are kept in `out`, the bias added after the last block.
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn matmul_tile<const R: usize>(
    r0: usize,
    w: &PackedBf16Matrix,
    p: usize,
    block: Block,
    bias: Option<&[f32]>,
    out: &mut [f32],
    xf: &Widened,
) {
    let at = (r0, w.out_dim(), p * PANEL);
    let acc = match block.first {
        true => [[_mm256_setzero_ps(); HALVES]; R],
        false => load_out::<R>(out, at),
    };
    let panel = w.panel(p).as_ptr().add(block.k0);
    let acc = accumulate::<R>(acc, xf, block.kn, panel, block.prefetch);
    store_out(&acc, out, at, bias.filter(|_| block.last));
}

/// One tile of `swiglu` over one block: rows `r0..r0+R` (widened in `xf`) against gate
/// panel `p`, then up panel `p`; partial sums in `partial` (row `r0 - s0 + r`, slot
/// `slot` of the group: gate then up), the bf16 epilogue after the last block.
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn swiglu_tile<const R: usize>(
    r0: usize,
    s0: usize,
    w: &PackedBf16GateUp,
    (p, slot): (usize, usize),
    block: Block,
    partial: &mut Partial,
    out: &mut [bf16],
    xf: &Widened,
) {
    let n = w.hidden_dim();
    let ldo = bf16_row_stride(n);
    let (gate, up) = w.panels(p);
    let mut sums = [[[_mm256_setzero_ps(); HALVES]; R]; 2];
    for (which, lanes) in [gate, up].into_iter().enumerate() {
        // Row `r0 - s0` of the partial sums, this slot's gate or up half.
        let stride = 2 * PANEL * G_SWIGLU;
        let row0 = partial
            .as_mut_ptr()
            .cast::<f32>()
            .add((r0 - s0) * stride + (2 * slot + which) * PANEL);
        let acc = match block.first {
            true => [[_mm256_setzero_ps(); HALVES]; R],
            false => load_rows::<R>(row0, stride),
        };
        let panel = lanes.as_ptr().add(block.k0);
        let acc = accumulate::<R>(acc, xf, block.kn, panel, block.prefetch);
        if block.last {
            sums[which] = acc;
        } else {
            store_rows(&acc, row0, stride);
        }
    }
    if !block.last {
        return;
    }
    let [gate_sums, up_sums] = sums;
    let valid = (n - p * PANEL).min(PANEL);
    for (r, (g, u)) in gate_sums.iter().zip(&up_sums).enumerate() {
        let hidden: [__m256; HALVES] = std::array::from_fn(|h| _mm256_mul_ps(silu(g[h]), u[h]));
        let dst = out.as_mut_ptr().add((r0 + r) * ldo + p * PANEL);
        store_bf16(dst, to_bf16(hidden[0], hidden[1]), valid);
    }
}

/// `lo` (values 0..8) and `hi` (8..16) rounded to bf16 as `half::bf16::from_f32` does
/// (to nearest, ties to even; a NaN stays a quiet NaN), in order.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn to_bf16(lo: __m256, hi: __m256) -> __m256i {
    let round = |v: __m256| {
        let bits = _mm256_castps_si256(v);
        let lsb = _mm256_and_si256(_mm256_srli_epi32::<16>(bits), _mm256_set1_epi32(1));
        let bias = _mm256_add_epi32(lsb, _mm256_set1_epi32(0x7FFF));
        let rounded = _mm256_srli_epi32::<16>(_mm256_add_epi32(bits, bias));
        let quiet = _mm256_or_si256(_mm256_srli_epi32::<16>(bits), _mm256_set1_epi32(0x40));
        let nan = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_UNORD_Q>(v, v));
        _mm256_blendv_epi8(rounded, quiet, nan)
    };
    // packus interleaves the 128-bit lanes: [lo 0-3, hi 0-3, lo 4-7, hi 4-7].
    let packed = _mm256_packus_epi32(round(lo), round(hi));
    _mm256_permute4x64_epi64::<0b11_01_10_00>(packed)
}

/// Stores the first `valid` (1..=16) bf16 values of `v` to `dst`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn store_bf16(dst: *mut bf16, v: __m256i, valid: usize) {
    if valid >= 16 {
        _mm256_storeu_si256(dst.cast(), v);
    } else {
        let mut tmp = [bf16::ZERO; 16];
        _mm256_storeu_si256(tmp.as_mut_ptr().cast(), v);
        std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, valid);
    }
}

/// See [`super::Bf16Kernel::convert`].
///
/// # Safety
/// The CPU supports AVX2 and FMA; `x` holds `rows * cols` values and `out`
/// `rows * bf16_row_stride(cols)`.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn convert(x: &[f32], rows: usize, cols: usize, out: &mut [bf16]) {
    let stride = bf16_row_stride(cols);
    for r in 0..rows {
        let (src, dst) = (x.as_ptr().add(r * cols), out.as_mut_ptr().add(r * stride));
        let mut c = 0;
        while c + 16 <= cols {
            let v = to_bf16(_mm256_loadu_ps(src.add(c)), _mm256_loadu_ps(src.add(c + 8)));
            _mm256_storeu_si256(dst.add(c).cast(), v);
            c += 16;
        }
        let rest = cols - c;
        if rest > 0 {
            let lo = load_partial(src.add(c), rest);
            let hi = match rest > 8 {
                true => load_partial(src.add(c + 8), rest - 8),
                false => _mm256_setzero_ps(),
            };
            store_bf16(dst.add(c), to_bf16(lo, hi), rest);
        }
        for i in cols..stride {
            *dst.add(i) = bf16::ZERO;
        }
    }
}

/// `out = x W^T (+ bias)`; see [`super::Bf16Kernel::matmul`].
///
/// # Safety
/// The CPU supports AVX2 and FMA; `x` holds `rows` rows of stride
/// `bf16_row_stride(w.in_dim())` and `out` `rows * w.out_dim()` values.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn matmul(
    x: &[bf16],
    rows: usize,
    w: &PackedBf16Matrix,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (tiles, panels, ldx) = (rows.div_ceil(MR), w.panels(), bf16_row_stride(w.in_dim()));
    let mut xf = [[0.0f32; 2 * KC]; MR];
    for p0 in (0..panels).step_by(G) {
        for block in blocks(w.pairs(), KC) {
            for t in 0..tiles {
                let (r0, r) = tile_rows(rows, MR, t);
                widen(
                    x.as_ptr().add(r0 * ldx),
                    ldx,
                    r,
                    block.k0,
                    block.kn,
                    &mut xf,
                );
                let block = Block {
                    prefetch: (t == 0).then_some(KC),
                    ..block
                };
                for p in p0..(p0 + G).min(panels) {
                    let xf = &xf;
                    match r {
                        1 => matmul_tile::<1>(r0, w, p, block, bias, out, xf),
                        2 => matmul_tile::<2>(r0, w, p, block, bias, out, xf),
                        3 => matmul_tile::<3>(r0, w, p, block, bias, out, xf),
                        4 => matmul_tile::<4>(r0, w, p, block, bias, out, xf),
                        5 => matmul_tile::<5>(r0, w, p, block, bias, out, xf),
                        _ => matmul_tile::<MR>(r0, w, p, block, bias, out, xf),
                    }
                }
            }
        }
    }
}

/// `out = bf16(SiLU(x G^T) * (x U^T))`; see [`super::Bf16Kernel::swiglu`].
///
/// # Safety
/// As for [`matmul`], with `out` holding `rows * bf16_row_stride(w.hidden_dim())`.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn swiglu(x: &[bf16], rows: usize, w: &PackedBf16GateUp, out: &mut [bf16]) {
    let (panels, ldx) = (w.hidden_dim().div_ceil(PANEL), bf16_row_stride(w.in_dim()));
    let mut partial = [[0.0f32; 2 * PANEL * G_SWIGLU]; SB];
    let mut xf = [[0.0f32; 2 * KC]; MR];
    for p0 in (0..panels).step_by(G_SWIGLU) {
        let mut s0 = 0;
        while s0 < rows {
            let sr = (rows - s0).min(SB);
            let tiles = sr.div_ceil(MR);
            for block in blocks(w.pairs(), KC_SWIGLU) {
                for t in 0..tiles {
                    let (r, n) = tile_rows(sr, MR, t);
                    let r0 = s0 + r;
                    widen(
                        x.as_ptr().add(r0 * ldx),
                        ldx,
                        n,
                        block.k0,
                        block.kn,
                        &mut xf,
                    );
                    let block = Block {
                        prefetch: (t == 0 && s0 == 0).then_some(KC_SWIGLU),
                        ..block
                    };
                    for p in p0..(p0 + G_SWIGLU).min(panels) {
                        let (at, part, xf) = ((p, p - p0), &mut partial, &xf);
                        match n {
                            1 => swiglu_tile::<1>(r0, s0, w, at, block, part, out, xf),
                            2 => swiglu_tile::<2>(r0, s0, w, at, block, part, out, xf),
                            3 => swiglu_tile::<3>(r0, s0, w, at, block, part, out, xf),
                            4 => swiglu_tile::<4>(r0, s0, w, at, block, part, out, xf),
                            5 => swiglu_tile::<5>(r0, s0, w, at, block, part, out, xf),
                            _ => swiglu_tile::<MR>(r0, s0, w, at, block, part, out, xf),
                        }
                    }
                }
            }
            s0 += sr;
        }
    }
}
