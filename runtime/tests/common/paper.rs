//! The paper's shapes (H = 50, d = 1024, d_e = 704, K = 8, A = 32) for the precision
//! tests: the REB, seeded hidden states, a patcher per route and precision, one patch.
#![allow(dead_code)]

use failpatch::reb::InitOptions;
use failpatch::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use std::sync::Arc;

pub const H: usize = 50;
pub const D: usize = 1024;
pub const A: usize = 32;

/// Standard-normal hidden states from a seed (the bench's "natural" inputs).
pub fn hidden_states(seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut uniform = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    (0..H * D)
        .map(|_| {
            let (u, v) = (uniform(), uniform());
            ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
        })
        .collect()
}

pub fn patcher(reb: &Arc<Reb>, route_mode: RouteMode, precision: Precision) -> Patcher {
    let options = PatcherOptions {
        max_rows: H,
        route_mode,
        precision,
        ..PatcherOptions::default()
    };
    Patcher::with_options(reb.clone(), options).expect("valid options")
}

/// `(v, Z', route)` of one patch.
pub fn run(p: &mut Patcher, z: &[f32]) -> (Vec<f32>, Vec<f32>, u32) {
    let (mut v, mut patched) = (vec![f32::NAN; H * A], vec![f32::NAN; H * D]);
    let info = p
        .patch(z, H, D, Some(&mut v), Some(&mut patched))
        .expect("valid input");
    (v, patched, info.route)
}

/// The default REB: the paper's shapes, seeded.
pub fn paper_reb() -> Reb {
    Reb::from_bytes(&InitOptions::default().to_bytes().unwrap()).unwrap()
}
