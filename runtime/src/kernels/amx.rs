//! What the AMX kernels (`amx_bf16`, `amx_int8`) share: Linux's per-process grant of the
//! tile state and the tile configuration of palette 1.
#![cfg(all(target_arch = "x86_64", target_os = "linux"))]

use std::arch::x86_64::__cpuid_count;
use std::sync::OnceLock;

/// CPUID.(EAX=7, ECX=0):EDX bit of AMX-BF16.
pub(super) const AMX_BF16: u32 = 1 << 22;
/// CPUID.(EAX=7, ECX=0):EDX bit of AMX-TILE.
pub(super) const AMX_TILE: u32 = 1 << 24;
/// CPUID.(EAX=7, ECX=0):EDX bit of AMX-INT8.
pub(super) const AMX_INT8: u32 = 1 << 25;

/// Whether the CPU has every AMX feature in `bits` (CPUID leaf 7 EDX) and Linux granted
/// this process the tile state (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`,
/// requested once per process, at kernel selection, never in a patch call).
pub(super) fn available(bits: u32) -> bool {
    static GRANTED: OnceLock<bool> = OnceLock::new();
    let leaf7 = __cpuid_count(7, 0);
    leaf7.edx & bits == bits
        && *GRANTED.get_or_init(|| {
            const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
            const XFEATURE_XTILEDATA: libc::c_long = 18;
            // SAFETY: arch_prctl with ARCH_REQ_XCOMP_PERM only changes this process's
            // permitted XSAVE features; it returns an error where AMX is unsupported.
            unsafe {
                libc::syscall(
                    libc::SYS_arch_prctl,
                    ARCH_REQ_XCOMP_PERM,
                    XFEATURE_XTILEDATA,
                ) == 0
            }
        })
}

/// The 64-byte tile configuration of palette 1.
#[repr(C, align(64))]
pub(super) struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    /// Tiles `(tile, rows)` of 64-byte rows; a tile with 0 rows stays unconfigured.
    pub(super) fn new(tiles: impl IntoIterator<Item = (usize, usize)>) -> Self {
        let mut c = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        for (tile, rows) in tiles {
            if rows > 0 {
                c.rows[tile] = rows as u8;
                c.colsb[tile] = 64;
            }
        }
        c
    }
}
