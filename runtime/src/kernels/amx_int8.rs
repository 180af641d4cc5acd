//! AMX-INT8 kernels over the int8 k-quad layout: 16 consecutive [`QuadLane`]s of a
//! panel are one B tile (16 quad-rows x 64 bytes) of `tdpbssd` (s8 x s8 -> i32), and
//! `m` rows x 64 bytes of the activations one A tile. A block is up to 4 row tiles of
//! `m` rows (equal tiles, 50 rows: 4 x 13) against one panel in 4 accumulator tiles,
//! so each weight tile is loaded once per call (for up to 64 rows): the weights are
//! the stream, the activations (at most 70 KB) stay in L1/L2.
//!
//! Per tile step the B tile alternates between two registers, so the next step's
//! weights load while the current step multiplies (tile registers are not renamed); the
//! A tiles alternate between two more. Panels run in memory order, and while one runs
//! it prefetches the head of each page of the next into L2 (the L2 streamer follows a
//! page once it sees its first lines, as in `amx_bf16`). The AVX-512 epilogue of a
//! finished block (dequantization, SiLU * up) is spread over the tile steps of the next
//! one, so it runs while the tile unit multiplies.
//!
//! Tiles need `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` once per process
//! ([`is_available`]); each call loads its tile configuration and releases the tiles.
#![cfg(all(target_arch = "x86_64", target_os = "linux"))]

use super::amx::{TileConfig, AMX_INT8, AMX_TILE};
use super::avx512::{column_mask, silu};
use super::int8::{
    int8_row_stride, row_scale, row_tiles, PackedInt8GateUp, PackedInt8Matrix, QuadLane, INT8_STEP,
};
use super::PANEL;
use std::arch::asm;
use std::arch::x86_64::*;
use std::mem::MaybeUninit;
use std::ops::Range;

/// Lanes (quad-rows) per B tile.
const QUADS_PER_STEP: usize = INT8_STEP / 4;

/// Row tiles per block (4 accumulators; the other 4 tile registers hold 2 B and 2 A).
const TILES_PER_BLOCK: usize = 4;

/// Rows per accumulator tile at most.
const TILE_ROWS: usize = 16;

/// See the module docs: the L2 prefetch covers the first [`PAGE_HEAD`] bytes of each page.
const PAGE: usize = 4096;

/// See [`PAGE`].
const PAGE_HEAD: usize = 1024;

/// Whether this CPU has AMX-TILE and AMX-INT8 and Linux granted this process the tile
/// state (requested on the first call, once per process).
pub(super) fn is_available() -> bool {
    super::amx::available(AMX_TILE | AMX_INT8)
}

/// Tiles 0-3: accumulators (row tile i), `m` rows; 4-5: B, 16 rows; 6-7: A, `m` rows.
fn config(m: usize) -> TileConfig {
    TileConfig::new((0..8).map(|tile| (tile, if tile == 4 || tile == 5 { TILE_ROWS } else { m })))
}

/// The accumulator tiles of one block, stored: tile `i`, 16 rows x 16 i32.
#[repr(C, align(64))]
struct Stored([[i32; TILE_ROWS * PANEL]; TILES_PER_BLOCK]);

/// One tile step: B tile `$bt` from `$b`, then per row tile its A tile and `tdpbssd`.
macro_rules! step {
    ($b:expr, $ldx:expr, $bt:literal; $($acc:literal $at:literal $a:ident = $ap:expr),+) => {
        asm!(
            concat!("tileloadd tmm", $bt, ", [{b} + {l} * 1]"),
            $(
                concat!("tileloadd tmm", $at, ", [{", stringify!($a), "} + {s} * 1]"),
                concat!("tdpbssd tmm", $acc, ", tmm", $at, ", tmm", $bt),
            )+
            b = in(reg) $b,
            l = in(reg) 64usize,
            s = in(reg) $ldx,
            $($a = in(reg) $ap,)+
            options(nostack, readonly),
        )
    };
}

/// Runs tile step `s` of a block of `tiles` row tiles: A rows from `a` (byte stride
/// `ldx`, `tile_bytes` between row tiles), B from `b`.
///
/// # Safety
/// AMX is available and configured; the tiles lie within `a` and `b`.
#[inline(always)]
unsafe fn run_step(
    s: usize,
    tiles: usize,
    b: *const QuadLane,
    a: *const i8,
    ldx: usize,
    tile_bytes: usize,
) {
    let a1 = a.wrapping_add(tile_bytes);
    let a2 = a.wrapping_add(2 * tile_bytes);
    let a3 = a.wrapping_add(3 * tile_bytes);
    match (s % 2, tiles) {
        (0, 1) => step!(b, ldx, "4"; "0" "6" a0 = a),
        (0, 2) => step!(b, ldx, "4"; "0" "6" a0 = a, "1" "7" a1 = a1),
        (0, 3) => step!(b, ldx, "4"; "0" "6" a0 = a, "1" "7" a1 = a1, "2" "6" a2 = a2),
        (0, _) => step!(b, ldx, "4";
            "0" "6" a0 = a, "1" "7" a1 = a1, "2" "6" a2 = a2, "3" "7" a3 = a3),
        (_, 1) => step!(b, ldx, "5"; "0" "6" a0 = a),
        (_, 2) => step!(b, ldx, "5"; "0" "6" a0 = a, "1" "7" a1 = a1),
        (_, 3) => step!(b, ldx, "5"; "0" "6" a0 = a, "1" "7" a1 = a1, "2" "6" a2 = a2),
        (_, _) => step!(b, ldx, "5";
            "0" "6" a0 = a, "1" "7" a1 = a1, "2" "6" a2 = a2, "3" "7" a3 = a3),
    }
}

/// Zeroes the first `tiles` accumulators.
///
/// # Safety
/// AMX is available and configured.
#[inline(always)]
unsafe fn zero(tiles: usize) {
    asm!("tilezero tmm0", options(nostack, nomem));
    if tiles > 1 {
        asm!("tilezero tmm1", options(nostack, nomem));
    }
    if tiles > 2 {
        asm!("tilezero tmm2", options(nostack, nomem));
    }
    if tiles > 3 {
        asm!("tilezero tmm3", options(nostack, nomem));
    }
}

/// Stores the first `tiles` accumulators to `buf` (tile `i` at `buf.0[i]`).
///
/// # Safety
/// AMX is available and configured; `buf` is valid for writes.
#[inline(always)]
unsafe fn store(tiles: usize, buf: *mut Stored) {
    // No reference: a buffer is uninitialised until its first store.
    let p = std::ptr::addr_of_mut!((*buf).0).cast::<[i32; TILE_ROWS * PANEL]>();
    let l = 64usize;
    macro_rules! tile {
        ($t:literal, $i:expr) => {
            asm!(
                concat!("tilestored [{p} + {l} * 1], tmm", $t),
                p = in(reg) p.add($i), l = in(reg) l, options(nostack),
            )
        };
    }
    tile!("0", 0);
    if tiles > 1 {
        tile!("1", 1);
    }
    if tiles > 2 {
        tile!("2", 2);
    }
    if tiles > 3 {
        tile!("3", 3);
    }
}

/// A finished block whose epilogue is still to run.
#[derive(Clone, Copy)]
struct Pending {
    /// Its panel group.
    group: usize,
    /// Its first row and number of valid rows.
    r0: usize,
    rows: usize,
    /// Rows per tile.
    m: usize,
    /// Its stored accumulators, one per panel of the group.
    bufs: *const [Stored; 2],
}

impl Pending {
    /// Row `u` (0..rows) of the block's accumulators of panel `j` (16 i32).
    ///
    /// # Safety
    /// The block stored panel `j`.
    #[inline(always)]
    unsafe fn row(&self, j: usize, u: usize) -> __m512i {
        let tile = std::ptr::addr_of!((*self.bufs)[j].0[u / self.m]).cast::<i32>();
        _mm512_load_si512(tile.add((u % self.m) * PANEL).cast())
    }
}

/// Computes `groups` groups of `per_group` (1 or 2) panels of `quads` lanes each
/// (`panel(g, j)`, contiguous in memory group after group) against `rows` rows of `x`
/// (byte stride `ldx`), calling `finish(block, rows)` for the epilogue of each block.
///
/// # Safety
/// AMX is available; `x` holds `int8_scratch_rows(rows)` rows of `ldx` bytes, each at
/// least `4 * quads`; `quads` is a multiple of 16.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn schedule(
    x: *const i8,
    ldx: usize,
    rows: usize,
    quads: usize,
    groups: usize,
    per_group: usize,
    panel: impl Fn(usize, usize) -> *const QuadLane,
    finish: impl Fn(&Pending, Range<usize>),
) {
    let (tiles_total, m) = row_tiles(rows);
    let cfg = config(m);
    asm!("ldtilecfg [{}]", in(reg) &cfg as *const TileConfig, options(nostack, readonly));
    let steps = quads / QUADS_PER_STEP;
    let blocks = tiles_total.div_ceil(TILES_PER_BLOCK);
    // Two sets of stored accumulators: the running block's and the pending one's. Each
    // is written (by `tilestored`) before it is read.
    let mut bufs = MaybeUninit::<[[Stored; 2]; 2]>::uninit();
    let bufs = bufs.as_mut_ptr().cast::<[Stored; 2]>();
    let mut pending: Option<Pending> = None;
    let mut n = 0;
    for g in 0..groups {
        // The L2 prefetch of the next group's page heads, spread over this group's steps.
        let (mut cur, end, per_step) = if g + 1 < groups {
            let start = panel(g + 1, 0).cast::<u8>();
            let bytes = per_group * quads * size_of::<QuadLane>();
            let lines = (bytes / PAGE + 1) * PAGE_HEAD / 64;
            (
                start,
                start.wrapping_add(bytes),
                lines.div_ceil(per_group * steps),
            )
        } else {
            (std::ptr::null(), std::ptr::null(), 0)
        };
        for b in 0..blocks {
            let tiles = (tiles_total - b * TILES_PER_BLOCK).min(TILES_PER_BLOCK);
            let r0 = b * TILES_PER_BLOCK * m;
            let valid = rows.saturating_sub(r0).min(tiles * m);
            let dst = bufs.add(n % 2);
            let a = x.add(r0 * ldx);
            for j in 0..per_group {
                let w = panel(g, j);
                zero(tiles);
                for s in 0..steps {
                    let a_s = a.add(s * INT8_STEP);
                    run_step(s, tiles, w.add(s * QUADS_PER_STEP), a_s, ldx, m * ldx);
                    if b == 0 {
                        for _ in 0..per_step {
                            if cur < end {
                                _mm_prefetch::<_MM_HINT_T1>(cur.cast());
                            }
                            cur = cur.wrapping_add(64);
                            if (cur as usize) % PAGE == PAGE_HEAD {
                                cur = cur.wrapping_add(PAGE - PAGE_HEAD);
                            }
                        }
                    }
                    if let Some(p) = &pending {
                        let (i, total) = (j * steps + s, per_group * steps);
                        finish(p, p.rows * i / total..p.rows * (i + 1) / total);
                    }
                }
                let buf = std::ptr::addr_of_mut!((*dst)[j]);
                store(tiles, buf);
            }
            pending = Some(Pending {
                group: g,
                r0,
                rows: valid,
                m,
                bufs: dst,
            });
            n += 1;
        }
    }
    if let Some(p) = &pending {
        finish(p, 0..p.rows);
    }
    asm!("tilerelease", options(nostack, nomem));
}

/// `out = dequantized(x W^T)` with AMX; see [`super::Int8Kernel::matmul`].
///
/// # Safety
/// [`is_available`] and AVX-512F/BW hold; `x` holds `int8_scratch_rows(rows)` rows of
/// stride `int8_row_stride(w.in_dim())`, `x_scales` `rows` values and `out`
/// `rows * w.out_dim()`.
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn matmul(
    x: &[i8],
    x_scales: &[f32],
    rows: usize,
    w: &PackedInt8Matrix,
    out: &mut [f32],
) {
    let n = w.out_dim();
    let out = out.as_mut_ptr();
    let finish = |p: &Pending, units: Range<usize>| {
        let mask = column_mask(p.group, n);
        let s_w = _mm512_loadu_ps(w.panel_scales(p.group).as_ptr());
        for u in units {
            let row = p.r0 + u;
            let s = _mm512_mul_ps(_mm512_set1_ps(*x_scales.get_unchecked(row)), s_w);
            let y = _mm512_mul_ps(_mm512_cvtepi32_ps(p.row(0, u)), s);
            _mm512_mask_storeu_ps(out.add(row * n + p.group * PANEL), mask, y);
        }
    };
    let ldx = int8_row_stride(w.in_dim());
    let panel = |g: usize, _| w.panel(g).as_ptr();
    schedule(
        x.as_ptr(),
        ldx,
        rows,
        w.quads(),
        w.panels(),
        1,
        panel,
        finish,
    );
}

/// `out = SiLU(g) * u` in f32 from the dequantized gate and up outputs, with AMX; see
/// [`super::Int8Kernel::swiglu`].
///
/// # Safety
/// As for [`matmul`], with `out` holding `rows * w.hidden_dim()`.
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn swiglu(
    x: &[i8],
    x_scales: &[f32],
    rows: usize,
    w: &PackedInt8GateUp,
    out: &mut [f32],
) {
    let n = w.hidden_dim();
    let m = w.interleaved();
    let out = out.as_mut_ptr();
    let finish = |p: &Pending, units: Range<usize>| {
        let mask = column_mask(p.group, n);
        let s_g = _mm512_loadu_ps(m.panel_scales(2 * p.group).as_ptr());
        let s_u = _mm512_loadu_ps(m.panel_scales(2 * p.group + 1).as_ptr());
        for u in units {
            let row = p.r0 + u;
            let s_x = _mm512_set1_ps(*x_scales.get_unchecked(row));
            let g = _mm512_mul_ps(_mm512_cvtepi32_ps(p.row(0, u)), _mm512_mul_ps(s_x, s_g));
            let up = _mm512_mul_ps(_mm512_cvtepi32_ps(p.row(1, u)), _mm512_mul_ps(s_x, s_u));
            let h = _mm512_mul_ps(silu(g), up);
            _mm512_mask_storeu_ps(out.add(row * n + p.group * PANEL), mask, h);
        }
    };
    let ldx = int8_row_stride(w.in_dim());
    let panel = |g: usize, j: usize| m.panel(2 * g + j).as_ptr();
    let groups = n.div_ceil(PANEL);
    schedule(x.as_ptr(), ldx, rows, w.quads(), groups, 2, panel, finish);
}

/// Per-row symmetric quantization with AVX-512; see [`super::Int8Kernel::quantize`].
///
/// # Safety
/// AVX-512F holds; the slices hold `rows` rows (checked by the caller).
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn quantize(x: &[f32], rows: usize, cols: usize, out: &mut [i8], scales: &mut [f32]) {
    let stride = int8_row_stride(cols);
    let mask_at = |c: usize| -> __mmask16 {
        match cols - c {
            16.. => 0xFFFF,
            left => ((1u32 << left) - 1) as __mmask16,
        }
    };
    for (r, scale_r) in scales.iter_mut().enumerate().take(rows) {
        let src = x.as_ptr().add(r * cols);
        let mut max = _mm512_setzero_ps();
        for c in (0..cols).step_by(PANEL) {
            let v = _mm512_maskz_loadu_ps(mask_at(c), src.add(c));
            max = _mm512_max_ps(max, _mm512_abs_ps(v));
        }
        let (inv, scale) = row_scale(_mm512_reduce_max_ps(max));
        *scale_r = scale;
        let (inv, lo, hi) = (
            _mm512_set1_ps(inv),
            _mm512_set1_epi32(-127),
            _mm512_set1_epi32(127),
        );
        let dst = out.as_mut_ptr().add(r * stride);
        for c in (0..cols).step_by(PANEL) {
            let mask = mask_at(c);
            let v = _mm512_maskz_loadu_ps(mask, src.add(c));
            // Round to nearest even (the default MXCSR mode), as `round_ties_even`.
            let q = _mm512_cvtps_epi32(_mm512_mul_ps(v, inv));
            let q = _mm512_min_epi32(_mm512_max_epi32(q, lo), hi);
            _mm512_mask_cvtepi32_storeu_epi8(dst.add(c), mask, q);
        }
        std::ptr::write_bytes(dst.add(cols), 0, stride - cols);
    }
}
