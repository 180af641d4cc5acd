//! `Patcher::patch` performs zero heap allocations on every kernel and precision (f32,
//! bf16, int8): counted by a global allocator that tallies every allocation made in the
//! process (the calling thread and, with `threads > 1`, the patcher's workers). This
//! file holds one test, so nothing else allocates while it counts.

use failpatch::kernels::{Bf16Kernel, Int8Kernel};
use failpatch::reb::InitOptions;
use failpatch::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use std::sync::Arc;

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
#[path = "common/kernels.rs"]
mod kernels;
use counting_alloc::{allocations, process_allocations};

#[test]
fn patch_allocates_nothing_on_any_route_kernel_or_precision() {
    let options = InitOptions {
        hidden_dim: 256,
        expert_dim: 176,
        num_experts: 4,
        action_dim: 32,
        ..InitOptions::default()
    };
    let reb = Reb::from_bytes(&options.to_bytes().unwrap()).unwrap();
    let d = 256;
    let z: Vec<f32> = (0..50 * d)
        .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
        .collect();
    let mut nan = z.clone();
    nan[3 * d + 5] = f32::NAN;
    let mut action = vec![0.0; 50 * 32];
    let mut patched = vec![0.0; 50 * d];
    // Every f32 kernel, then every bf16 kernel (bf16 weights, activations rounded per
    // call into the patcher's scratch), then every int8 kernel (activations quantized
    // per call into the patcher's scratch).
    let f32_kernels = kernels::f32_kernels("zero_alloc").into_iter().map(|k| {
        (
            format!("f32 {}", k.name()),
            Precision::F32,
            Some(k),
            None,
            None,
        )
    });
    let bf16_kernels = kernels::bf16_kernels(
        "zero_alloc",
        &[
            Bf16Kernel::Amx,
            Bf16Kernel::Avx512Bf16,
            Bf16Kernel::Avx2,
            Bf16Kernel::Portable,
        ],
    )
    .into_iter()
    .map(|k| {
        (
            format!("bf16 {}", k.name()),
            Precision::Bf16,
            None,
            Some(k),
            None,
        )
    });
    let int8_kernels = kernels::int8_kernels(
        "zero_alloc",
        &[Int8Kernel::Amx, Int8Kernel::Avx2, Int8Kernel::Portable],
    )
    .into_iter()
    .map(|k| {
        (
            format!("int8 {}", k.name()),
            Precision::Int8,
            None,
            None,
            Some(k),
        )
    });
    for (kernel, precision, f32_kernel, bf16_kernel, int8_kernel) in f32_kernels
        .into_iter()
        .chain(bf16_kernels)
        .chain(int8_kernels)
    {
        let mut reb = Reb::from_bytes(&options.to_bytes().unwrap()).unwrap();
        if f32_kernel.is_some_and(|k| !reb.set_kernel(k))
            || bf16_kernel.is_some_and(|k| !reb.set_bf16_kernel(k))
            || int8_kernel.is_some_and(|k| !reb.set_int8_kernel(k))
        {
            continue;
        }
        let reb = Arc::new(reb);
        for route_mode in [
            RouteMode::Top1,
            RouteMode::Null,
            RouteMode::Expert(1),
            RouteMode::Expert(4),
        ] {
            // Two threads split d_e = 176 into 96 + 80 columns (the 80-column shard's
            // down projection takes the non-AMX path); three into 64 + 64 + 48.
            for (max_patch_norm, threads) in [(None, 1), (Some(0.01), 1), (None, 2), (None, 3)] {
                if precision == Precision::Int8 && threads > 1 {
                    continue; // int8 runs on one thread (PatcherError::Int8Threads)
                }
                let opts = PatcherOptions {
                    max_rows: 50,
                    max_patch_norm,
                    route_mode,
                    precision,
                    threads,
                    ..PatcherOptions::default()
                };
                let mut patcher = Patcher::with_options(reb.clone(), opts).unwrap();
                let before = process_allocations();
                let mut routes = 0;
                for rows in [50, 1, 25, 50] {
                    let info = patcher
                        .patch(
                            &z[..rows * d],
                            rows,
                            d,
                            Some(&mut action[..rows * 32]),
                            Some(&mut patched[..rows * d]),
                        )
                        .unwrap();
                    routes += info.route;
                    patcher.patch(&z[..rows * d], rows, d, None, None).unwrap();
                    patcher
                        .patch(
                            &z[..rows * d],
                            rows,
                            d,
                            Some(&mut action[..rows * 32]),
                            None,
                        )
                        .unwrap();
                }
                // The error paths allocate nothing either.
                assert!(patcher.patch(&nan, 50, d, Some(&mut action), None).is_err());
                assert!(patcher.patch(&z, 51, d, None, None).is_err());
                let during = process_allocations() - before;
                assert_eq!(
                    during, 0,
                    "{kernel} {route_mode:?} {max_patch_norm:?} threads {threads}: {during} allocations"
                );
                std::hint::black_box(routes);
            }
        }
    }
    // The counters work: a Vec allocates, here and on another thread.
    let before = (allocations(), process_allocations());
    std::hint::black_box(vec![1u8; 16]);
    assert_eq!(allocations() - before.0, 1);
    assert_eq!(process_allocations() - before.1, 1);
    let on_another_thread = std::thread::spawn(|| {
        let before = process_allocations();
        std::hint::black_box(vec![1u8; 16]);
        process_allocations() - before
    });
    assert_eq!(on_another_thread.join().unwrap(), 1);
    drop(reb);
}
