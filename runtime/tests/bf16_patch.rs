//! `Precision::Bf16` on the paper's shapes (H = 50, d = 1024, d_e = 704, K = 8, A = 32):
//! against an independent numpy emulation of bf16 GEMMs (tests/reference/reb_reference.py
//! `--precision bf16`: bf16-rounded operands, exact sums) on the patch dZ itself; against
//! the f32 path (same routes, dZ and v within a bf16-derived tolerance); and the
//! AVX512-BF16 and AMX kernels against the portable bf16 fallback.

#[path = "common/kernels.rs"]
mod kernels;

#[path = "../../tests/common/mod.rs"]
mod common;
#[path = "common/paper.rs"]
mod paper;

use failpatch::kernels::Bf16Kernel;
use failpatch::reb::InitOptions;
use failpatch::{Precision, Reb, RouteMode};
use std::sync::Arc;

use paper::{hidden_states, paper_reb, patcher, run, D, H};

/// `||got - want||_F / ||want||_F` and `max |got - want|`.
fn errors(got: &[f32], want: &[f32]) -> (f64, f64) {
    let (mut err, mut norm, mut max) = (0.0f64, 0.0f64, 0.0f64);
    for (&g, &w) in got.iter().zip(want) {
        let e = (g as f64 - w as f64).abs();
        err += e * e;
        norm += (w as f64).powi(2);
        max = max.max(e);
    }
    ((err / norm).sqrt(), max)
}

#[test]
fn bf16_matches_f32_on_the_paper_shapes() {
    let reb = Arc::new(paper_reb());
    assert_eq!(reb.dims().num_experts, 8);
    let mut worst = [(0.0f64, 0.0f64); 3];
    for seed in 0..4 {
        let z = hidden_states(seed);
        // Top-1: the router is f32 in both precisions, so routes agree exactly.
        let (mut top1_f32, mut top1_bf16) = (
            patcher(&reb, RouteMode::Top1, Precision::F32),
            patcher(&reb, RouteMode::Top1, Precision::Bf16),
        );
        let (v32, z32, r32) = run(&mut top1_f32, &z);
        let (v16, z16, r16) = run(&mut top1_bf16, &z);
        assert_eq!(r32, r16, "seed {seed}");
        if r32 == 0 {
            assert_eq!(
                (v32, z32),
                (v16, z16),
                "seed {seed}: the Null route is exact"
            );
        }
        // Every expert, forced.
        for route in 1..=8 {
            let mode = RouteMode::Expert(route);
            let (v32, z32, _) = run(&mut patcher(&reb, mode, Precision::F32), &z);
            let (v16, z16, _) = run(&mut patcher(&reb, mode, Precision::Bf16), &z);
            let delta =
                |zp: &[f32]| -> Vec<f32> { zp.iter().zip(&z).map(|(a, b)| a - b).collect() };
            let measured = [
                errors(&delta(&z16), &delta(&z32)),
                errors(&z16, &z32),
                errors(&v16, &v32),
            ];
            for (w, m) in worst.iter_mut().zip(measured) {
                *w = (w.0.max(m.0), w.1.max(m.1));
            }
            let [dz, zp, v] = measured;
            assert!(
                dz.0 < 1e-2,
                "seed {seed} route {route}: dZ rel. error {}",
                dz.0
            );
            assert!(
                zp.0 < 1e-3,
                "seed {seed} route {route}: Z' rel. error {}",
                zp.0
            );
            assert!(
                v.0 < 1e-2,
                "seed {seed} route {route}: v rel. error {}",
                v.0
            );
        }
    }
    for (name, (rel, max)) in ["dZ", "Z'", "v"].iter().zip(worst) {
        eprintln!("bf16 vs f32, worst over 4 inputs x 8 experts: {name}: relative Frobenius {rel:.2e}, max abs {max:.2e}");
    }
}

#[test]
fn bf16_matches_an_independent_numpy_emulation_on_the_patch() {
    let dir = tempfile::tempdir().unwrap();
    let reb_path = dir.path().join("paper.safetensors");
    std::fs::write(&reb_path, InitOptions::default().to_bytes().unwrap()).unwrap();
    let reb = Arc::new(Reb::load(&reb_path).unwrap());
    let z = hidden_states(3);
    let hidden_path = dir.path().join("hidden.safetensors");
    let tensor = failpatch::tensor_file::OutTensor::f32("action_hidden", vec![H, D], &z);
    failpatch::tensor_file::write(&hidden_path, &[tensor]).unwrap();
    let reference = |route: u32, precision: &str| {
        common::reference_patch(dir.path(), &reb_path, &hidden_path, &z, precision, route)
    };
    let rel = |got: &[f64], want: &[f64]| -> f64 {
        let err: f64 = got.iter().zip(want).map(|(g, w)| (g - w).powi(2)).sum();
        let norm: f64 = want.iter().map(|w| w * w).sum();
        (err / norm).sqrt()
    };
    for route in [1, 4, 8] {
        let (v, zp, _) = run(
            &mut patcher(&reb, RouteMode::Expert(route), Precision::Bf16),
            &z,
        );
        let dz: Vec<f64> = zp.iter().zip(&z).map(|(p, z)| (p - z) as f64).collect();
        let v: Vec<f64> = v.iter().map(|&x| x as f64).collect();
        let (dz_bf16, v_bf16) = reference(route, "bf16");
        let (dz_f32, _) = reference(route, "f32");
        let (to_bf16, to_f32) = (rel(&dz, &dz_bf16), rel(&dz, &dz_f32));
        eprintln!("route {route}: dZ rel. error vs the numpy bf16 emulation {to_bf16:.2e}, vs exact f32 math {to_f32:.2e}; v vs emulation {:.2e}", rel(&v, &v_bf16));
        // The emulation models what the kernel computes: only float32 summation order and
        // rare bf16 rounding ties of the SwiGLU layer remain, far below bf16's own error.
        assert!(
            to_bf16 < 5e-4,
            "route {route}: dZ vs the bf16 emulation {to_bf16:e}"
        );
        assert!(
            to_bf16 * 10.0 < to_f32,
            "route {route}: the bf16 path is not closer to the bf16 emulation ({to_bf16:e}) than to f32 ({to_f32:e})"
        );
        assert!(
            rel(&v, &v_bf16) < 1e-4,
            "route {route}: v vs the bf16 emulation"
        );
    }
}

#[test]
fn bf16_kernels_match_the_portable_bf16_fallback() {
    let mut portable = paper_reb();
    assert!(portable.set_bf16_kernel(Bf16Kernel::Portable));
    let portable = Arc::new(portable);
    let z = hidden_states(9);
    for kernel in kernels::bf16_kernels(
        "bf16_patch",
        &[Bf16Kernel::Amx, Bf16Kernel::Avx512Bf16, Bf16Kernel::Avx2],
    ) {
        let mut native = paper_reb();
        assert!(
            native.set_bf16_kernel(kernel),
            "{} is supported",
            kernel.name()
        );
        let native = Arc::new(native);
        for route in [1, 5, 8] {
            let mode = RouteMode::Expert(route);
            let (v_n, z_n, _) = run(&mut patcher(&native, mode, Precision::Bf16), &z);
            let (v_p, z_p, _) = run(&mut patcher(&portable, mode, Precision::Bf16), &z);
            let (z_rel, z_max) = errors(&z_n, &z_p);
            let (v_rel, v_max) = errors(&v_n, &v_p);
            eprintln!("{} vs portable bf16, route {route}: Z' rel {z_rel:.2e} max {z_max:.2e}; v rel {v_rel:.2e} max {v_max:.2e}", kernel.name());
            // AVX512-BF16 sums in the portable order (exact here); AMX in its own, and
            // SiLU's exp differs by ulps, which can move a bf16 rounding of the hidden
            // layer.
            assert!(
                z_rel < 1e-4 && v_rel < 1e-4,
                "{kernel:?} route {route}: {z_rel} {v_rel}"
            );
        }
    }
}
