//! `Precision::Int8` on the paper's shapes (H = 50, d = 1024, d_e = 704, K = 8, A = 32):
//! against an independent numpy emulation of int8 GEMMs (tests/reference/reb_reference.py
//! `--precision int8`: per-channel / per-row symmetric quantization, exact integer sums)
//! on the patch dZ itself; against the f32 path (same routes, dZ, Z' and v within the
//! measured int8 error); and the AMX-INT8 kernel against the portable int8 fallback
//! (bit-identical).

#[path = "common/kernels.rs"]
mod kernels;

#[path = "../../tests/common/mod.rs"]
mod common;
#[path = "common/paper.rs"]
mod paper;

use failpatch::kernels::Int8Kernel;
use failpatch::reb::InitOptions;
use failpatch::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use std::sync::Arc;

use paper::{hidden_states, paper_reb, patcher, run, D, H};

/// `||got - want||_F / ||want||_F`.
fn rel<T: Copy + Into<f64>>(got: &[T], want: &[T]) -> f64 {
    let (mut err, mut norm) = (0.0f64, 0.0f64);
    for (&g, &w) in got.iter().zip(want) {
        let (g, w) = (g.into(), w.into());
        err += (g - w).powi(2);
        norm += w * w;
    }
    (err / norm).sqrt()
}

fn norm(a: &[f32]) -> f64 {
    a.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()
}

#[test]
fn int8_matches_f32_on_the_paper_shapes() {
    let reb = Arc::new(paper_reb());
    assert_eq!(reb.dims().num_experts, 8);
    // Worst over inputs and experts: dZ, Z', v, and the v error relative to the
    // patch's effect on v (||v_int8 - v_f32|| / ||v_f32 - v_null||).
    let mut worst = [0.0f64; 4];
    let (mut routes, mut agree) = (0, 0);
    for seed in 0..4 {
        let z = hidden_states(seed);
        // Top-1: the router is f32 in every precision, so routes agree exactly.
        let (v32, z32, r32) = run(&mut patcher(&reb, RouteMode::Top1, Precision::F32), &z);
        let (v8, z8, r8) = run(&mut patcher(&reb, RouteMode::Top1, Precision::Int8), &z);
        routes += 1;
        agree += usize::from(r32 == r8);
        assert_eq!(r32, r8, "seed {seed}");
        if r32 == 0 {
            assert_eq!((v32, z32), (v8, z8), "seed {seed}: the Null route is exact");
        }
        let (v_null, _, _) = run(&mut patcher(&reb, RouteMode::Null, Precision::F32), &z);
        for route in 1..=8 {
            let mode = RouteMode::Expert(route);
            let (v32, z32, _) = run(&mut patcher(&reb, mode, Precision::F32), &z);
            let (v8, z8, _) = run(&mut patcher(&reb, mode, Precision::Int8), &z);
            let delta =
                |zp: &[f32]| -> Vec<f32> { zp.iter().zip(&z).map(|(a, b)| a - b).collect() };
            let effect: Vec<f32> = v32.iter().zip(&v_null).map(|(a, b)| a - b).collect();
            let v_err: Vec<f32> = v8.iter().zip(&v32).map(|(a, b)| a - b).collect();
            let measured = [
                rel(&delta(&z8), &delta(&z32)),
                rel(&z8, &z32),
                rel(&v8, &v32),
                norm(&v_err) / norm(&effect),
            ];
            for (w, m) in worst.iter_mut().zip(measured) {
                *w = w.max(m);
            }
            let [dz, zp, v, _] = measured;
            assert!(dz < 3.5e-2, "seed {seed} route {route}: dZ rel. error {dz}");
            assert!(zp < 2.5e-3, "seed {seed} route {route}: Z' rel. error {zp}");
            assert!(v < 2.5e-3, "seed {seed} route {route}: v rel. error {v}");
        }
    }
    eprintln!(
        "int8 vs f32, worst over 4 inputs x 8 experts: relative Frobenius dZ {:.2e}, Z' {:.2e}, v {:.2e}; v error / patch effect on v {:.2e}; Top-1 routes agree {agree}/{routes}",
        worst[0], worst[1], worst[2], worst[3]
    );
}

#[test]
fn int8_matches_an_independent_numpy_emulation_on_the_patch() {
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
    for route in [1, 4, 8] {
        let (v, zp, _) = run(
            &mut patcher(&reb, RouteMode::Expert(route), Precision::Int8),
            &z,
        );
        let dz: Vec<f64> = zp.iter().zip(&z).map(|(p, z)| (p - z) as f64).collect();
        let v: Vec<f64> = v.iter().map(|&x| x as f64).collect();
        let (dz_int8, v_int8) = reference(route, "int8");
        let (dz_f32, _) = reference(route, "f32");
        let (to_int8, to_f32) = (rel(&dz, &dz_int8), rel(&dz, &dz_f32));
        eprintln!("route {route}: dZ rel. error vs the numpy int8 emulation {to_int8:.2e}, vs exact f32 math {to_f32:.2e}; v vs emulation {:.2e}", rel(&v, &v_int8));
        // The emulation computes the same integers; only numpy's exp (vs the kernels'
        // polynomial) can move a rounding of the quantized SwiGLU layer, and the
        // residual add and W_v are f32 here, f64 there.
        assert!(
            to_int8 < 1e-5,
            "route {route}: dZ vs the int8 emulation {to_int8:e}"
        );
        assert!(
            to_int8 * 20.0 < to_f32,
            "route {route}: the int8 path is not closer to the int8 emulation ({to_int8:e}) than to f32 ({to_f32:e})"
        );
        assert!(
            rel(&v, &v_int8) < 1e-4,
            "route {route}: v vs the int8 emulation"
        );
    }
}

#[test]
fn int8_kernels_match_the_portable_int8_fallback() {
    let mut portable = paper_reb();
    assert!(portable.set_int8_kernel(Int8Kernel::Portable));
    let portable = Arc::new(portable);
    let z = hidden_states(9);
    for kernel in kernels::int8_kernels("int8_patch", &[Int8Kernel::Amx, Int8Kernel::Avx2]) {
        let mut native = paper_reb();
        assert!(
            native.set_int8_kernel(kernel),
            "{} is supported",
            kernel.name()
        );
        let native = Arc::new(native);
        for route in [1, 5, 8] {
            let mode = RouteMode::Expert(route);
            let (v_n, z_n, _) = run(&mut patcher(&native, mode, Precision::Int8), &z);
            let (v_p, z_p, _) = run(&mut patcher(&portable, mode, Precision::Int8), &z);
            // Same integer sums, same f32 epilogue (SiLU's exp polynomial included).
            assert_eq!(z_n, z_p, "{} route {route}: Z'", kernel.name());
            assert_eq!(v_n, v_p, "{} route {route}: v", kernel.name());
        }
    }
}

#[test]
fn int8_runs_on_one_thread() {
    let reb = Arc::new(paper_reb());
    let options = PatcherOptions {
        precision: Precision::Int8,
        threads: 2,
        ..PatcherOptions::default()
    };
    let err = Patcher::with_options(reb, options).unwrap_err();
    assert_eq!(err, failpatch::reb::PatcherError::Int8Threads(2));
}
