//! AMX-BF16 kernels over the bf16 k-pair layout: a packed panel's 16 consecutive
//! [`PairLane`]s are exactly one B tile (16 pair-rows x 64 bytes) of `tdpbf16ps`, and 16
//! rows x 32 bf16 of the row-major activations are one A tile (row stride = the row
//! stride in bytes). A block is 2 row tiles (up to 32 rows) x 2 panels (32 columns) in
//! 4 accumulator tiles; the epilogue (bias, SiLU * up, bf16 rounding) runs on AVX-512
//! from the tiles stored to the stack.
//!
//! Schedule: the weights are the stream (4.3 MB per expert on the paper shapes, more
//! than a core's L2, so every call reads them from L3; 28 GB/s there on our host), the
//! activations (at most 135 KB) stay in L2. A group is 2 panels (gate and up panel `p`
//! for `swiglu`, panels `2g, 2g + 1` for `matmul`), contiguous in memory; groups run in
//! memory order, so each weight byte comes from L3 once per call, and while a group
//! computes it prefetches the head of each page of the next one into L2 (see [`PAGE`]). A group's row blocks (50 rows: 2 blocks
//! of 13 + 12 rows, one tile configuration, not 16 + 16 + 16 + 2) run in pairs over
//! chunks of [`CHUNK_BYTES`] of its weights: the first block runs a chunk's tile steps
//! forward, the second backward, reading the B tiles the first just left in L1, so a
//! weight byte is loaded from L2 once, not once per row block; the block that waits
//! keeps its accumulators in a 4 KiB spill on the stack. The AVX-512 epilogue of a
//! finished block is spread over the tile steps of the next run, so it executes while
//! the tile unit multiplies instead of after it (tile registers are not renamed: the
//! tile unit stalls on every wait for a load or a store of its registers).
//!
//! The tile instructions are written with `asm!` (the AMX intrinsics are not stable).
//! Linux gives a process AMX tile state only after `arch_prctl(ARCH_REQ_XCOMP_PERM,
//! XFEATURE_XTILEDATA)`; [`is_available`] requests it once per process (at kernel
//! selection, never in a patch call). Each kernel call loads its tile configuration
//! (`ldtilecfg`, per thread state) and releases the tiles when it returns.
#![cfg(all(target_arch = "x86_64", target_os = "linux"))]

use super::amx::{TileConfig, AMX_BF16, AMX_TILE};
use super::avx512::{column_mask, silu};
use super::bf16::{bf16_row_stride, PackedBf16GateUp, PackedBf16Matrix, PairLane};
use super::PANEL;
use half::bf16;
use std::arch::asm;
use std::arch::x86_64::*;
use std::cell::Cell;

/// Input pairs per tile step (an A tile row is 64 bytes = 16 pairs).
pub(super) const PAIRS_PER_STEP: usize = 16;

/// Rows per A / accumulator tile.
const TILE_ROWS: usize = 16;

/// Whether this CPU has AMX-TILE and AMX-BF16 and Linux granted this process the tile
/// state (requested on the first call, once per process).
pub(super) fn is_available() -> bool {
    super::amx::available(AMX_TILE | AMX_BF16)
}

/// Tiles: 0-3 accumulators (row tile i, panel j at 2i + j), 4-5 A (row tile 0, 1),
/// 6-7 B (panel 0, 1). Row tile 1 (tiles 2, 3, 5) is configured only when `rows1 > 0`.
fn config(rows0: usize, rows1: usize) -> TileConfig {
    TileConfig::new([
        (0, rows0),
        (1, rows0),
        (2, rows1),
        (3, rows1),
        (4, rows0),
        (5, rows1),
        (6, TILE_ROWS),
        (7, TILE_ROWS),
    ])
}

/// Accumulator tiles of one block, stored: `acc[2i + j]` = row tile `i`, panel `j`,
/// 16 rows x 16 f32.
#[repr(C, align(64))]
struct Stored([[f32; TILE_ROWS * PANEL]; 4]);

/// Weight bytes per chunk (see the module docs): with the chunk's A rows (13 rows x 64
/// bytes a step) it fits L1 (48 KiB) so the second block finds the B tiles there.
const CHUNK_BYTES: usize = 24 * 1024;

/// The L2 prefetch of the next group covers the first [`PAGE_HEAD`] bytes of each 4 KiB
/// page: the L2 streamer stops at page boundaries and follows a page once it sees its
/// first lines; prefetching every line instead costs a fill buffer per line, which the
/// tile loads need (measured on the paper shapes, weights cold: expert 297-311 us with
/// page heads vs 348 us with every line, swiglu with L2-resident weights 131 vs 142 us).
const PAGE: usize = 4096;

/// See [`PAGE`].
const PAGE_HEAD: usize = 1024;

/// Rows of one row block: rows `r0..r0 + rows0` in row tile 0 and the next `rows1` in
/// row tile 1 (0: none).
#[derive(Clone, Copy, PartialEq, Eq)]
struct Rows {
    r0: usize,
    rows0: usize,
    rows1: usize,
}

impl Rows {
    /// Row `u` (0..rows0 + rows1) of the block as (row tile, row in the tile, row of x).
    fn row(self, u: usize) -> (usize, usize, usize) {
        match u < self.rows0 {
            true => (0, u, self.r0 + u),
            false => (1, u - self.rows0, self.r0 + u),
        }
    }

    fn count(self) -> usize {
        self.rows0 + self.rows1
    }
}

/// Row block `b` of `rows`: `rows.div_ceil(32)` blocks of near-equal size, each split
/// into two near-equal row tiles (50 rows: 13 + 12 and 13 + 12, where 16-row tiles
/// would compute 64).
fn row_block(rows: usize, b: usize) -> Rows {
    let blocks = rows.div_ceil(2 * TILE_ROWS);
    let (base, extra) = (rows / blocks, rows % blocks);
    let n = base + usize::from(b < extra);
    Rows {
        r0: b * base + b.min(extra),
        rows0: n.div_ceil(2),
        rows1: n / 2,
    }
}

/// How a run starts its accumulators.
#[derive(Clone, Copy)]
enum Start {
    /// At zero (the block's first run).
    Zero,
    /// As the previous run left them (the same block continues).
    Keep,
    /// From a spill.
    Load(*const Stored),
}

/// The weights of one group: B panels (`two`: the second one exists).
#[derive(Clone, Copy)]
struct Group {
    b: [*const PairLane; 2],
    two: bool,
}

/// Runs one block over tile steps `from..from + count` (backward when `reverse`):
/// rows of `x` (byte stride `ldx`) against the group's panels. After each step it calls
/// `between(i, count)`, where the caller runs a finished block's epilogue while the tile
/// unit works.
///
/// # Safety
/// AMX is available and the tile configuration for `rows` is loaded; `x` holds those
/// rows, `from + count` steps lie within them and within the panels.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn run(
    x: *const u8,
    ldx: usize,
    rows: Rows,
    w: Group,
    (from, count, reverse): (usize, usize, bool),
    start: Start,
    mut between: impl FnMut(usize, usize),
) {
    let x0 = x.add(rows.r0 * ldx);
    let x1 = x0.wrapping_add(rows.rows0 * ldx);
    let has1 = rows.rows1 > 0;
    match start {
        Start::Zero => {
            asm!("tilezero tmm0", "tilezero tmm1", options(nostack));
            if has1 {
                asm!("tilezero tmm2", "tilezero tmm3", options(nostack));
            }
        }
        Start::Keep => {}
        Start::Load(src) => accumulators(src.cast_mut(), w.two, has1, false),
    }
    for i in 0..count {
        let step = if reverse {
            from + count - 1 - i
        } else {
            from + i
        };
        let q = step * PAIRS_PER_STEP;
        // One A tile row = 16 pairs = 64 bytes of a row; one B tile = 16 lanes.
        let (a0, a1) = (x0.add(q * 4), x1.wrapping_add(q * 4));
        let (b0, b1) = (w.b[0].add(q), w.b[1].wrapping_add(q));
        asm!(
            "tileloadd tmm4, [{a} + {s} * 1]",
            "tileloadd tmm6, [{b} + {l} * 1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            a = in(reg) a0, b = in(reg) b0, s = in(reg) ldx, l = in(reg) 64usize,
            options(nostack, readonly),
        );
        if w.two {
            asm!(
                "tileloadd tmm7, [{b} + {l} * 1]",
                "tdpbf16ps tmm1, tmm4, tmm7",
                b = in(reg) b1, l = in(reg) 64usize,
                options(nostack, readonly),
            );
        }
        if has1 {
            asm!(
                "tileloadd tmm5, [{a} + {s} * 1]",
                "tdpbf16ps tmm2, tmm5, tmm6",
                a = in(reg) a1, s = in(reg) ldx,
                options(nostack, readonly),
            );
            if w.two {
                asm!("tdpbf16ps tmm3, tmm5, tmm7", options(nostack, nomem));
            }
        }
        between(i, count);
    }
}

/// Stores (`store`) or loads the configured accumulator tiles to / from `buf`.
///
/// # Safety
/// AMX is available, the tiles are configured, `buf` is valid.
#[inline(always)]
unsafe fn accumulators(buf: *mut Stored, two: bool, has1: bool, store: bool) {
    // No reference: a spill is uninitialised until its first store.
    let o = std::ptr::addr_of_mut!((*buf).0).cast::<[f32; TILE_ROWS * PANEL]>();
    tile(o, 0, store);
    if two {
        tile(o.add(1), 1, store);
    }
    if has1 {
        tile(o.add(2), 2, store);
        if two {
            tile(o.add(3), 3, store);
        }
    }
}

/// Stores (or loads) accumulator tile `t` (0..4) as 16 rows of 64 bytes at `p`.
///
/// # Safety
/// AMX is available, the tile is configured, `p` holds 1 KiB.
#[inline(always)]
unsafe fn tile(p: *mut [f32; TILE_ROWS * PANEL], t: usize, store: bool) {
    let l = 64usize;
    macro_rules! op {
        ($store:literal, $load:literal) => {
            if store {
                asm!($store, p = in(reg) p, l = in(reg) l, options(nostack))
            } else {
                asm!($load, p = in(reg) p, l = in(reg) l, options(nostack, readonly))
            }
        };
    }
    match t {
        0 => op!(
            "tilestored [{p} + {l} * 1], tmm0",
            "tileloadd tmm0, [{p} + {l} * 1]"
        ),
        1 => op!(
            "tilestored [{p} + {l} * 1], tmm1",
            "tileloadd tmm1, [{p} + {l} * 1]"
        ),
        2 => op!(
            "tilestored [{p} + {l} * 1], tmm2",
            "tileloadd tmm2, [{p} + {l} * 1]"
        ),
        _ => op!(
            "tilestored [{p} + {l} * 1], tmm3",
            "tileloadd tmm3, [{p} + {l} * 1]"
        ),
    }
}

/// A finished block whose epilogue is still to run: its rows, its group's first panel
/// and the buffer holding its accumulators.
#[derive(Clone, Copy)]
struct Pending {
    rows: Rows,
    panel: usize,
    two: bool,
    tiles: *const Stored,
}

impl Pending {
    /// Row `r` of stored accumulator tile `t` (16 f32).
    ///
    /// # Safety
    /// The block stored tile `t`.
    unsafe fn tile_row(&self, t: usize, r: usize) -> *const f32 {
        std::ptr::addr_of!((*self.tiles).0[t])
            .cast::<f32>()
            .add(r * PANEL)
    }
}

/// Loads the tile configuration of `rows` unless it is `loaded`.
///
/// # Safety
/// AMX is available.
#[inline]
unsafe fn configure(loaded: &mut (usize, usize), rows: Rows) {
    let shape = (rows.rows0, rows.rows1);
    if *loaded != shape {
        let cfg = config(shape.0, shape.1);
        asm!("ldtilecfg [{}]", in(reg) &cfg as *const TileConfig, options(nostack, readonly));
        *loaded = shape;
    }
}

/// Returns the tiles to their initial state (the next call configures them again).
///
/// # Safety
/// AMX is available.
#[inline]
unsafe fn release() {
    asm!("tilerelease", options(nostack, nomem));
}

/// The schedule of the module docs for one GEMM: `groups` groups of panels
/// (`group(g)` gives its weights and first panel) over `pairs` input pairs of `x`
/// (`rows` rows, row stride `stride` elements); `finish(block, units)` runs epilogue
/// units `units` of a finished block, `units_per_row` of them per row.
///
/// # Safety
/// As for [`matmul`]; `group` returns panels of `pairs` lanes.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn schedule(
    x: &[bf16],
    rows: usize,
    stride: usize,
    pairs: usize,
    groups: usize,
    group: impl Fn(usize) -> (Group, usize),
    units_per_row: usize,
    finish: impl Fn(&Pending, std::ops::Range<usize>),
) {
    let (x, ldx) = (x.as_ptr().cast::<u8>(), 2 * stride);
    let steps = pairs / PAIRS_PER_STEP;
    // Epilogue buffers 0 and 1, then the spills of the two blocks of a pair: each is
    // written (by `tilestored`) before it is read, so they need no initialisation.
    let mut bufs = std::mem::MaybeUninit::<[Stored; 4]>::uninit();
    let done = bufs.as_mut_ptr().cast::<Stored>();
    let spill = done.add(2);
    let mut next_done = 0;
    let mut pending: Option<Pending> = None;
    let mut loaded = (0, 0);
    // The L2 prefetch of the head of every page of the next group's weights: cursor,
    // end, lines per tile step.
    let stream = Cell::new((std::ptr::null::<u8>(), std::ptr::null::<u8>(), 0usize));
    // Runs a block over a range of steps; meanwhile it prefetches and finishes the
    // epilogue of the block before.
    let mut go = |prev: Option<Pending>, rows: Rows, w: Group, range, start| {
        configure(&mut loaded, rows);
        run(x, ldx, rows, w, range, start, |i, count| {
            let (mut cur, end, per_step) = stream.get();
            for _ in 0..per_step {
                if cur < end {
                    _mm_prefetch::<_MM_HINT_T1>(cur.cast());
                }
                cur = cur.wrapping_add(64);
                if (cur as usize) % PAGE == PAGE_HEAD {
                    cur = cur.wrapping_add(PAGE - PAGE_HEAD);
                }
            }
            stream.set((cur, end, per_step));
            if let Some(p) = &prev {
                let units = p.rows.count() * units_per_row;
                finish(p, units * i / count..units * (i + 1) / count);
            }
        });
    };
    // Stores the running block's accumulators as finished, for the next run's epilogue.
    let mut retire = |rows: Rows, w: Group, panel: usize| {
        let tiles = done.add(next_done);
        accumulators(tiles, w.two, rows.rows1 > 0, true);
        next_done ^= 1;
        Pending {
            rows,
            panel,
            two: w.two,
            tiles,
        }
    };
    let blocks = rows.div_ceil(2 * TILE_ROWS);
    for g in 0..groups {
        let (w, panel) = group(g);
        if g + 1 < groups {
            let (next, _) = group(g + 1);
            let bytes = (1 + usize::from(next.two)) * pairs * 64;
            let start = next.b[0].cast::<u8>();
            let lines = (bytes / PAGE + 1) * PAGE_HEAD / 64;
            let per_step = lines.div_ceil(blocks * steps);
            stream.set((start, start.wrapping_add(bytes), per_step));
        } else {
            stream.set((std::ptr::null(), std::ptr::null(), 0));
        }
        let step_bytes = (1 + usize::from(w.two)) * PAIRS_PER_STEP * size_of::<PairLane>();
        let chunks = steps.div_ceil((CHUNK_BYTES / step_bytes).max(1));
        let chunk = steps.div_ceil(chunks);
        let mut b = 0;
        while b < blocks {
            if !(b + 1 < blocks && chunks > 1) {
                let rows = row_block(rows, b);
                go(pending.take(), rows, w, (0, steps, false), Start::Zero);
                pending = Some(retire(rows, w, panel));
                b += 1;
                continue;
            }
            // Chunk c runs (lead, follow): the lead forward, then the follow backward over
            // the B tiles the lead just loaded; the follow leads chunk c + 1, keeping its
            // accumulators, while the other block waits in its spill.
            let pair = [row_block(rows, b), row_block(rows, b + 1)];
            for c in 0..chunks {
                let (from, count) = (c * chunk, chunk.min(steps - c * chunk));
                let (lead, follow) = (c % 2, 1 - c % 2);
                let start = if c == 0 { Start::Zero } else { Start::Keep };
                go(pending.take(), pair[lead], w, (from, count, false), start);
                if c + 1 == chunks {
                    pending = Some(retire(pair[lead], w, panel));
                } else {
                    accumulators(spill.add(lead), w.two, pair[lead].rows1 > 0, true);
                }
                let start = if c == 0 {
                    Start::Zero
                } else {
                    Start::Load(spill.add(follow))
                };
                go(pending.take(), pair[follow], w, (from, count, true), start);
                if c + 1 == chunks {
                    pending = Some(retire(pair[follow], w, panel));
                }
            }
            b += 2;
        }
    }
    if let Some(p) = &pending {
        finish(p, 0..p.rows.count() * units_per_row);
    }
    release();
}

/// `out = x W^T (+ bias)` with AMX; see [`super::Bf16Kernel::matmul`].
///
/// # Safety
/// [`is_available`] and AVX-512F/BW/VL/BF16 hold; `w.pairs()` is a multiple of 16; `x`
/// holds `rows` rows of stride `bf16_row_stride(w.in_dim())` and `out`
/// `rows * w.out_dim()` values.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
pub unsafe fn matmul(
    x: &[bf16],
    rows: usize,
    w: &PackedBf16Matrix,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (panels, n) = (w.panels(), w.out_dim());
    let out = out.as_mut_ptr();
    let group = |g: usize| {
        let (p, two) = (2 * g, 2 * g + 1 < panels);
        let b = [w.panel(p).as_ptr(), w.panel(p + usize::from(two)).as_ptr()];
        (Group { b, two }, p)
    };
    // Unit u: row u / 2, panel u % 2 of the block (a one-panel group uses even units).
    let finish = |p: &Pending, units: std::ops::Range<usize>| {
        for u in units {
            let (row, j) = (u / 2, u % 2);
            if j == 1 && !p.two {
                continue;
            }
            let (t, r, out_row) = p.rows.row(row);
            let col = (p.panel + j) * PANEL;
            let mask = column_mask(p.panel + j, n);
            let bv = match bias {
                Some(b) => _mm512_maskz_loadu_ps(mask, b.as_ptr().add(col)),
                None => _mm512_setzero_ps(),
            };
            let acc = _mm512_load_ps(p.tile_row(2 * t + j, r));
            _mm512_mask_storeu_ps(out.add(out_row * n + col), mask, _mm512_add_ps(acc, bv));
        }
    };
    let stride = bf16_row_stride(w.in_dim());
    schedule(
        x,
        rows,
        stride,
        w.pairs(),
        panels.div_ceil(2),
        group,
        2,
        finish,
    );
}

/// `out = bf16(SiLU(x G^T) * (x U^T))` with AMX; see [`super::Bf16Kernel::swiglu`].
///
/// # Safety
/// As for [`matmul`], with `out` holding `rows * bf16_row_stride(w.hidden_dim())`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
pub unsafe fn swiglu(x: &[bf16], rows: usize, w: &PackedBf16GateUp, out: &mut [bf16]) {
    let (panels, n) = (w.hidden_dim().div_ceil(PANEL), w.hidden_dim());
    let ldo = bf16_row_stride(n);
    let out = out.as_mut_ptr();
    let group = |p: usize| {
        let (gate, up) = w.panels(p);
        (
            Group {
                b: [gate.as_ptr(), up.as_ptr()],
                two: true,
            },
            p,
        )
    };
    let finish = |p: &Pending, units: std::ops::Range<usize>| {
        let mask = column_mask(p.panel, n);
        for u in units {
            let (t, r, out_row) = p.rows.row(u);
            let g = _mm512_load_ps(p.tile_row(2 * t, r));
            let u = _mm512_load_ps(p.tile_row(2 * t + 1, r));
            let h = _mm512_cvtneps_pbh(_mm512_mul_ps(silu(g), u));
            let h: __m256i = std::mem::transmute(h);
            let dst = out.add(out_row * ldo + p.panel * PANEL);
            _mm256_mask_storeu_epi16(dst.cast(), mask, h);
        }
    };
    let stride = bf16_row_stride(w.in_dim());
    schedule(x, rows, stride, w.pairs(), panels, group, 1, finish);
}
