//! Portable kernels over the same packed layout: 4 rows x 1 panel per tile, written so
//! the compiler vectorises the 16-column lane loop for the baseline target.

use super::{silu, Lane, PackedGateUp, PackedMatrix, PANEL};

/// Rows per tile.
const MR: usize = 4;

/// Accumulates rows `r0..r0+MR` of `x` against panel `panel`; rows past `rows` repeat
/// the last row (their results are discarded).
#[inline(always)]
fn accumulate(x: &[f32], rows: usize, r0: usize, k: usize, panel: &[Lane]) -> [[f32; PANEL]; MR] {
    let row: [&[f32]; MR] = std::array::from_fn(|r| {
        let r = (r0 + r).min(rows - 1);
        &x[r * k..(r + 1) * k]
    });
    let mut acc = [[0.0f32; PANEL]; MR];
    for (kk, lane) in panel.iter().enumerate() {
        for (acc_r, row_r) in acc.iter_mut().zip(&row) {
            let a = row_r[kk];
            for (c, &w) in acc_r.iter_mut().zip(&lane.0) {
                *c += a * w;
            }
        }
    }
    acc
}

#[inline(always)]
fn matmul_body(x: &[f32], rows: usize, w: &PackedMatrix, bias: Option<&[f32]>, out: &mut [f32]) {
    let (k, n) = (w.in_dim, w.out_dim);
    for p in 0..w.panels() {
        let cols = (n - p * PANEL).min(PANEL);
        for r0 in (0..rows).step_by(MR) {
            let acc = accumulate(x, rows, r0, k, w.panel(p));
            for (r, acc_r) in acc.iter().enumerate().take(rows - r0) {
                let dst = &mut out[(r0 + r) * n + p * PANEL..][..cols];
                for (c, d) in dst.iter_mut().enumerate() {
                    *d = acc_r[c] + bias.map_or(0.0, |b| b[p * PANEL + c]);
                }
            }
        }
    }
}

#[inline(always)]
fn swiglu_body(x: &[f32], rows: usize, w: &PackedGateUp, out: &mut [f32]) {
    let (k, n) = (w.in_dim(), w.hidden_dim());
    for p in 0..n.div_ceil(PANEL) {
        let cols = (n - p * PANEL).min(PANEL);
        let (gate, up) = w.panels(p);
        for r0 in (0..rows).step_by(MR) {
            let g = accumulate(x, rows, r0, k, gate);
            let u = accumulate(x, rows, r0, k, up);
            for r in 0..(rows - r0).min(MR) {
                let dst = &mut out[(r0 + r) * n + p * PANEL..][..cols];
                for (c, d) in dst.iter_mut().enumerate() {
                    *d = silu(g[r][c]) * u[r][c];
                }
            }
        }
    }
}

/// `out = x W^T (+ bias)` for the baseline target.
pub fn matmul(x: &[f32], rows: usize, w: &PackedMatrix, bias: Option<&[f32]>, out: &mut [f32]) {
    matmul_body(x, rows, w, bias, out)
}

/// `out = SiLU(x G^T) * (x U^T)` for the baseline target.
pub fn swiglu(x: &[f32], rows: usize, w: &PackedGateUp, out: &mut [f32]) {
    swiglu_body(x, rows, w, out)
}
