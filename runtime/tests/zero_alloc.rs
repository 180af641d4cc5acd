//! `Patcher::patch` performs zero heap allocations on every kernel and precision (f32,
//! bf16, int8): counted by a global allocator that tallies every allocation made on the
//! calling thread.

use failpatch::kernels::{Bf16Kernel, Int8Kernel};
use failpatch::reb::InitOptions;
use failpatch::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use std::sync::Arc;

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
#[path = "common/kernels.rs"]
mod kernels;
use counting_alloc::allocations;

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
            for max_patch_norm in [None, Some(0.01)] {
                let opts = PatcherOptions {
                    max_rows: 50,
                    max_patch_norm,
                    route_mode,
                    precision,
                };
                let mut patcher = Patcher::with_options(reb.clone(), opts).unwrap();
                let before = allocations();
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
                let during = allocations() - before;
                assert_eq!(
                    during, 0,
                    "{kernel} {route_mode:?} {max_patch_norm:?}: {during} allocations"
                );
                std::hint::black_box(routes);
            }
        }
    }
    // The counter works: a Vec allocates.
    let before = allocations();
    std::hint::black_box(vec![1u8; 16]);
    assert_eq!(allocations() - before, 1);
    drop(reb);
}
