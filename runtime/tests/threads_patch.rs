//! `PatcherOptions::threads > 1` on the paper shapes (H = 50, d = 1024, d_e = 704, K = 8):
//! the split expert route against the independent numpy reference
//! (tests/reference/reb_reference.py: exact f32 math, and its bf16 emulation) on the patch
//! dZ itself, and against one thread (same route; only the order in which the partial
//! dZ are added differs); workers that park and are woken between calls; refused options.

#[path = "../../tests/common/mod.rs"]
mod common;

use failpatch::reb::{InitOptions, PoolError};
use failpatch::{Patcher, PatcherError, PatcherOptions, Precision, Reb, RouteMode};
use std::sync::Arc;
use std::time::Duration;

const H: usize = 50;
const D: usize = 1024;
const A: usize = 32;

fn hidden_states(seed: u64) -> Vec<f32> {
    (0..H * D)
        .map(|i| ((i as u64 * 2654435761 + seed * 97) % 1999) as f32 / 999.5 - 1.0)
        .collect()
}

fn patcher(reb: &Arc<Reb>, options: PatcherOptions) -> Patcher {
    Patcher::with_options(
        reb.clone(),
        PatcherOptions {
            max_rows: H,
            ..options
        },
    )
    .expect("valid options")
}

fn options(route_mode: RouteMode, precision: Precision, threads: usize) -> PatcherOptions {
    PatcherOptions {
        route_mode,
        precision,
        threads,
        ..PatcherOptions::default()
    }
}

/// `(dZ, v, route)` of one patch, in f64.
fn run(p: &mut Patcher, z: &[f32]) -> (Vec<f64>, Vec<f64>, u32) {
    let (mut v, mut patched) = (vec![f32::NAN; H * A], vec![f32::NAN; H * D]);
    let info = p
        .patch(z, H, D, Some(&mut v), Some(&mut patched))
        .expect("valid input");
    let dz = patched.iter().zip(z).map(|(p, z)| (p - z) as f64).collect();
    (dz, v.iter().map(|&x| x as f64).collect(), info.route)
}

/// `||got - want||_F / ||want||_F`.
fn rel(got: &[f64], want: &[f64]) -> f64 {
    let err: f64 = got.iter().zip(want).map(|(g, w)| (g - w).powi(2)).sum();
    let norm: f64 = want.iter().map(|w| w * w).sum();
    (err / norm).sqrt()
}

#[test]
fn split_routes_match_the_numpy_reference_and_one_thread() {
    let dir = tempfile::tempdir().unwrap();
    let reb_path = dir.path().join("paper.safetensors");
    std::fs::write(&reb_path, InitOptions::default().to_bytes().unwrap()).unwrap();
    let reb = Arc::new(Reb::load(&reb_path).unwrap());
    let z = hidden_states(3);
    let hidden_path = dir.path().join("hidden.safetensors");
    let tensor = failpatch::tensor_file::OutTensor::f32("action_hidden", vec![H, D], &z);
    failpatch::tensor_file::write(&hidden_path, &[tensor]).unwrap();
    for (precision, name, bound) in [
        (Precision::F32, "f32", 1e-5),
        (Precision::Bf16, "bf16", 5e-4),
    ] {
        for route in [1u32, 8] {
            let (want, _) =
                common::reference_patch(dir.path(), &reb_path, &hidden_path, &z, name, route);
            let mode = RouteMode::Expert(route);
            let (one, one_v, _) = run(&mut patcher(&reb, options(mode, precision, 1)), &z);
            for threads in [2, 3] {
                let mut split = patcher(&reb, options(mode, precision, threads));
                let (dz, v, _) = run(&mut split, &z);
                let (to_ref, to_one) = (rel(&dz, &want), rel(&dz, &one));
                eprintln!("{name} route {route} threads {threads}: dZ rel. error vs numpy {to_ref:.2e}, vs one thread {to_one:.2e}");
                assert!(
                    to_ref < bound,
                    "{name} route {route} threads {threads}: dZ vs numpy {to_ref:e}"
                );
                // Only the summation order of the partial dZ differs from one thread.
                assert!(
                    to_one < 1e-5,
                    "{name} route {route} threads {threads}: dZ vs one thread {to_one:e}"
                );
                assert!(
                    rel(&v, &one_v) < 1e-5,
                    "{name} route {route} threads {threads}: v"
                );
            }
        }
        // Top-1: the router does not depend on the thread count.
        let (_, _, one) = run(
            &mut patcher(&reb, options(RouteMode::Top1, precision, 1)),
            &z,
        );
        let (_, _, two) = run(
            &mut patcher(&reb, options(RouteMode::Top1, precision, 2)),
            &z,
        );
        assert_eq!(one, two, "{name}: Top-1 route");
    }
}

#[test]
fn workers_that_park_and_wake_give_the_same_patch_every_call() {
    let reb = Arc::new(Reb::from_bytes(&InitOptions::default().to_bytes().unwrap()).unwrap());
    let z = hidden_states(5);
    for precision in [Precision::F32, Precision::Bf16] {
        let mut p = patcher(
            &reb,
            PatcherOptions {
                worker_cpu: Some(0),
                worker_spin: Duration::ZERO, // park after every call
                ..options(RouteMode::Expert(2), precision, 2)
            },
        );
        let first = run(&mut p, &z);
        for call in 0..12 {
            std::thread::sleep(Duration::from_millis(1));
            if call % 2 == 0 {
                p.wake_workers();
            }
            assert!(run(&mut p, &z) == first, "{precision:?} call {call}");
        }
    }
}

#[test]
fn thread_options_the_reb_or_machine_cannot_take_are_refused() {
    let small = InitOptions {
        hidden_dim: 64,
        expert_dim: 64,
        num_experts: 2,
        action_dim: 8,
        ..InitOptions::default()
    };
    let reb = Arc::new(Reb::from_bytes(&small.to_bytes().unwrap()).unwrap());
    let try_new = |o: PatcherOptions| Patcher::with_options(reb.clone(), o).unwrap_err();
    let base = options(RouteMode::Top1, Precision::F32, 1);
    assert_eq!(
        try_new(PatcherOptions { threads: 0, ..base }),
        PatcherError::Pool(PoolError::Threads(0))
    );
    assert_eq!(
        try_new(PatcherOptions {
            threads: 17,
            ..base
        }),
        PatcherError::Pool(PoolError::Threads(17))
    );
    // d_e = 64 splits into at most two shards of 32 columns.
    assert_eq!(
        try_new(PatcherOptions { threads: 3, ..base }),
        PatcherError::ThreadsExceedSplit {
            threads: 3,
            expert_dim: 64,
            max: 2
        }
    );
    let err = try_new(PatcherOptions {
        threads: 2,
        worker_cpu: Some(1 << 20),
        ..base
    });
    assert!(
        matches!(
            &err,
            PatcherError::Pool(PoolError::Worker { worker: 1, not_permitted: false, reason }) if reason.contains("out of range")
        ),
        "{err}"
    );
}
