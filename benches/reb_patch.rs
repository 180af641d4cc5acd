//! Benchmarks of the patch hot path at the paper's shapes (H = 50, d = 1024, d_e = 704,
//! A = 32), one thread.
//!
//! * `gemm`: the three GEMMs of a patched step for every kernel this CPU supports (f32
//!   bf16 and int8; the bf16 rows include rounding their f32 input to bf16, the int8 rows
//!   quantizing it, and int8's swiglu also quantizing its output), and nalgebra's
//!   `DMatrix::gemm` on the same shapes as the documented comparison.
//! * `gemm_cold`: the bf16 and int8 expert GEMMs with their weights cold in L2, as in a real
//!   denoising step (the policy runs between two patches): each call takes the next of
//!   8 weight copies (8 x 4.3 MB exceeds every L2), so its weights come from L3; beside
//!   them `stream_bound`, one plain read of the same bytes (the bandwidth bound). Each
//!   row reports bytes of weights per second (bytes moved / measured time).
//! * `expert_row`: one row `[1 x d]` through gate/up and down (the weights stream once
//!   for a single row: the memory-bound end of the expert), f32 and bf16.
//! * `patch`: the full `Patcher::patch` for the router alone (pool, LayerNorm, logits,
//!   softmax; no output), the Null route and an expert route in f32, bf16 and int8; the
//!   `_cold` rows cycle through the 8 experts (each call's weights come from L3).
//!
//! Run with `cargo bench --bench reb_patch` (about two minutes).

use criterion::measurement::WallTime;
use criterion::{
    criterion_group, criterion_main, BenchmarkGroup, BenchmarkId, Criterion, Throughput,
};
use failpatch::kernels::{
    bf16_row_stride, bf16_scratch_rows, int8_row_stride, int8_scratch_rows, Bf16Kernel, Int8Kernel,
    Kernel, PackedBf16GateUp, PackedBf16Matrix, PackedGateUp, PackedInt8GateUp, PackedInt8Matrix,
    PackedMatrix,
};
use failpatch::reb::InitOptions;
use failpatch::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use half::bf16;
use nalgebra::DMatrix;
use std::hint::black_box;
use std::sync::Arc;
use std::time::Duration;

const H: usize = 50;
const D: usize = 1024;
const DE: usize = 704;
const A: usize = 32;

/// Deterministic values in [-scale/2, scale/2).
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5) * scale
        })
        .collect()
}

/// A group sized to run quickly: 1 s warm-up, 3 s of measurement, 50 samples.
fn configure<'a>(c: &'a mut Criterion, name: &str) -> BenchmarkGroup<'a, WallTime> {
    let mut group = c.benchmark_group(name);
    group
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_secs(1))
        .sample_size(50);
    group
}

fn gemm(c: &mut Criterion) {
    let z = values(H * D, 1, 2.0);
    let (gate, up) = (values(DE * D, 2, 0.1), values(DE * D, 3, 0.1));
    let down = values(D * DE, 4, 0.1);
    let (w_v, b_v) = (values(A * D, 5, 0.1), values(A, 6, 0.1));
    let gate_up = PackedGateUp::pack(&gate, &up, DE, D);
    let down_p = PackedMatrix::pack(&down, D, DE);
    let w_v_p = PackedMatrix::pack(&w_v, A, D);
    let hidden = values(H * DE, 7, 1.0);

    let mut group = configure(c, "gemm");
    for kernel in [Kernel::Avx512, Kernel::Avx2, Kernel::Portable] {
        if !kernel.is_supported() {
            continue;
        }
        let mut h_out = vec![0.0f32; H * DE];
        group.bench_function(BenchmarkId::new("swiglu_50x1024x704", kernel.name()), |b| {
            b.iter(|| kernel.swiglu(black_box(&z), H, &gate_up, &mut h_out))
        });
        let mut d_out = vec![0.0f32; H * D];
        group.bench_function(BenchmarkId::new("down_50x704x1024", kernel.name()), |b| {
            b.iter(|| kernel.matmul(black_box(&hidden), H, &down_p, None, &mut d_out))
        });
        let mut v_out = vec![0.0f32; H * A];
        group.bench_function(BenchmarkId::new("w_v_50x1024x32", kernel.name()), |b| {
            b.iter(|| kernel.matmul(black_box(&z), H, &w_v_p, Some(&b_v), &mut v_out))
        });
    }

    let gate_up_bf16 = PackedBf16GateUp::pack(&gate, &up, DE, D);
    let down_bf16 = PackedBf16Matrix::pack(&down, D, DE);
    for kernel in [
        Bf16Kernel::Amx,
        Bf16Kernel::Avx512Bf16,
        Bf16Kernel::Avx2,
        Bf16Kernel::Portable,
    ] {
        if !kernel.is_supported() {
            continue;
        }
        // Scratch as the patcher sizes it (rows padded to whole AMX tile blocks).
        let mut z_bf16 = vec![bf16::ZERO; bf16_scratch_rows(H) * bf16_row_stride(D)];
        let mut h_bf16 = vec![bf16::ZERO; bf16_scratch_rows(H) * bf16_row_stride(DE)];
        group.bench_function(BenchmarkId::new("convert_50x1024", kernel.name()), |b| {
            b.iter(|| kernel.convert(black_box(&z), H, D, &mut z_bf16))
        });
        group.bench_function(BenchmarkId::new("swiglu_50x1024x704", kernel.name()), |b| {
            b.iter(|| {
                kernel.convert(black_box(&z), H, D, &mut z_bf16);
                kernel.swiglu(&z_bf16, H, &gate_up_bf16, &mut h_bf16)
            })
        });
        kernel.convert(&hidden, H, DE, &mut h_bf16);
        let mut d_out = vec![0.0f32; H * D];
        group.bench_function(BenchmarkId::new("down_50x704x1024", kernel.name()), |b| {
            b.iter(|| kernel.matmul(black_box(&h_bf16), H, &down_bf16, None, &mut d_out))
        });
    }

    let gate_up_int8 = PackedInt8GateUp::pack(&gate, &up, DE, D);
    let down_int8 = PackedInt8Matrix::pack(&down, D, DE);
    for kernel in [Int8Kernel::Amx, Int8Kernel::Avx2, Int8Kernel::Portable] {
        if !kernel.is_supported() {
            continue;
        }
        let mut z_q = vec![0i8; int8_scratch_rows(H) * int8_row_stride(D)];
        let mut h_q = vec![0i8; int8_scratch_rows(H) * int8_row_stride(DE)];
        let (mut s_z, mut s_h) = (vec![0.0f32; H], vec![0.0f32; H]);
        let mut h_out = vec![0.0f32; H * DE];
        group.bench_function(BenchmarkId::new("quantize_50x1024", kernel.name()), |b| {
            b.iter(|| kernel.quantize(black_box(&z), H, D, &mut z_q, &mut s_z))
        });
        group.bench_function(BenchmarkId::new("swiglu_50x1024x704", kernel.name()), |b| {
            b.iter(|| {
                kernel.quantize(black_box(&z), H, D, &mut z_q, &mut s_z);
                kernel.swiglu(&z_q, &s_z, H, &gate_up_int8, &mut h_out);
                kernel.quantize(&h_out, H, DE, &mut h_q, &mut s_h)
            })
        });
        kernel.quantize(&hidden, H, DE, &mut h_q, &mut s_h);
        let mut d_out = vec![0.0f32; H * D];
        group.bench_function(BenchmarkId::new("down_50x704x1024", kernel.name()), |b| {
            b.iter(|| kernel.matmul(black_box(&h_q), &s_h, H, &down_int8, &mut d_out))
        });
    }

    // nalgebra's f32 `gemm` calls `matrixmultiply::sgemm` for these sizes (single
    // threaded: its `threading` feature is off). Unlike our kernels it allocates its
    // packing buffers on every call (`make_packing_buffer` -> `Alloc::new`) and packs
    // both operands each time, since it cannot keep the weights packed between calls.
    // Matrices are column-major; the shapes are those of `Y = X W^T`.
    let za = DMatrix::from_row_slice(H, D, &z);
    let gate_t = DMatrix::from_row_slice(DE, D, &gate).transpose(); // [D, DE]
    let up_t = DMatrix::from_row_slice(DE, D, &up).transpose();
    let down_t = DMatrix::from_row_slice(D, DE, &down).transpose(); // [DE, D]
    let w_v_t = DMatrix::from_row_slice(A, D, &w_v).transpose(); // [D, A]
    let ha = DMatrix::from_row_slice(H, DE, &hidden);
    let (mut g_out, mut u_out) = (DMatrix::<f32>::zeros(H, DE), DMatrix::<f32>::zeros(H, DE));
    group.bench_function(BenchmarkId::new("swiglu_50x1024x704", "nalgebra"), |b| {
        b.iter(|| {
            // Two GEMMs and the SiLU(gate) * up epilogue in place.
            g_out.gemm(1.0, black_box(&za), &gate_t, 0.0);
            u_out.gemm(1.0, black_box(&za), &up_t, 0.0);
            g_out.zip_apply(&u_out, |g, u| *g = failpatch::kernels::silu(*g) * u);
        })
    });
    let mut d_out = DMatrix::<f32>::zeros(H, D);
    group.bench_function(BenchmarkId::new("down_50x704x1024", "nalgebra"), |b| {
        b.iter(|| d_out.gemm(1.0, black_box(&ha), &down_t, 0.0))
    });
    let mut v_out = DMatrix::<f32>::zeros(H, A);
    group.bench_function(BenchmarkId::new("w_v_50x1024x32", "nalgebra"), |b| {
        b.iter(|| v_out.gemm(1.0, black_box(&za), &w_v_t, 0.0))
    });
    group.finish();
}

/// Weight copies the cold benches cycle through (8 x 4.3 MB: more than any L2).
const COLD_COPIES: usize = 8;

/// Reads `words` once (the bandwidth bound of a kernel streaming the same bytes).
fn read_all(words: &[u64]) -> u64 {
    let mut acc = [0u64; 8];
    for chunk in words.chunks_exact(8) {
        for (a, &w) in acc.iter_mut().zip(chunk) {
            *a ^= w;
        }
    }
    acc.iter().fold(0, |x, &y| x ^ y)
}

fn gemm_cold(c: &mut Criterion) {
    let z = values(H * D, 1, 2.0);
    let hidden = values(H * DE, 7, 1.0);
    let experts: Vec<(PackedBf16GateUp, PackedBf16Matrix)> = (0..COLD_COPIES as u64)
        .map(|e| {
            let (gate, up) = (
                values(DE * D, 10 * e + 2, 0.1),
                values(DE * D, 10 * e + 3, 0.1),
            );
            let down = values(D * DE, 10 * e + 4, 0.1);
            (
                PackedBf16GateUp::pack(&gate, &up, DE, D),
                PackedBf16Matrix::pack(&down, D, DE),
            )
        })
        .collect();
    let (gate_up_bytes, down_bytes) = (2 * DE * D * 2, D * DE * 2);
    let mut group = configure(c, "gemm_cold");
    for (name, bytes) in [
        ("swiglu_50x1024x704", gate_up_bytes),
        ("down_50x704x1024", down_bytes),
        ("expert_50x1024x704x1024", gate_up_bytes + down_bytes),
    ] {
        let copies: Vec<Vec<u64>> = (0..COLD_COPIES)
            .map(|i| vec![i as u64; bytes / 8])
            .collect();
        let mut next = 0;
        group.throughput(Throughput::Bytes(bytes as u64));
        group.bench_function(BenchmarkId::new(name, "stream_bound"), |b| {
            b.iter(|| {
                next = (next + 1) % COLD_COPIES;
                read_all(black_box(&copies[next]))
            })
        });
    }
    for kernel in [Bf16Kernel::Amx, Bf16Kernel::Avx512Bf16] {
        if !kernel.is_supported() {
            continue;
        }
        let mut z_bf16 = vec![bf16::ZERO; bf16_scratch_rows(H) * bf16_row_stride(D)];
        let mut h_bf16 = vec![bf16::ZERO; bf16_scratch_rows(H) * bf16_row_stride(DE)];
        let mut d_out = vec![0.0f32; H * D];
        let mut next = 0;
        kernel.convert(&z, H, D, &mut z_bf16);
        group.throughput(Throughput::Bytes(gate_up_bytes as u64));
        group.bench_function(BenchmarkId::new("swiglu_50x1024x704", kernel.name()), |b| {
            b.iter(|| {
                next = (next + 1) % COLD_COPIES;
                kernel.swiglu(black_box(&z_bf16), H, &experts[next].0, &mut h_bf16)
            })
        });
        kernel.convert(&hidden, H, DE, &mut h_bf16);
        group.throughput(Throughput::Bytes(down_bytes as u64));
        group.bench_function(BenchmarkId::new("down_50x704x1024", kernel.name()), |b| {
            b.iter(|| {
                next = (next + 1) % COLD_COPIES;
                kernel.matmul(black_box(&h_bf16), H, &experts[next].1, None, &mut d_out)
            })
        });
        group.throughput(Throughput::Bytes((gate_up_bytes + down_bytes) as u64));
        group.bench_function(
            BenchmarkId::new("expert_50x1024x704x1024", kernel.name()),
            |b| {
                b.iter(|| {
                    next = (next + 1) % COLD_COPIES;
                    let (gate_up, down) = &experts[next];
                    kernel.convert(black_box(&z), H, D, &mut z_bf16);
                    kernel.swiglu(&z_bf16, H, gate_up, &mut h_bf16);
                    kernel.matmul(&h_bf16, H, down, None, &mut d_out)
                })
            },
        );
    }
    // int8: the same weights quantized, half the bytes of bf16 (`stream_bound` above is
    // for the bf16 byte counts).
    let int8_experts: Vec<(PackedInt8GateUp, PackedInt8Matrix)> = (0..COLD_COPIES as u64)
        .map(|e| {
            let (gate, up) = (
                values(DE * D, 10 * e + 2, 0.1),
                values(DE * D, 10 * e + 3, 0.1),
            );
            let down = values(D * DE, 10 * e + 4, 0.1);
            (
                PackedInt8GateUp::pack(&gate, &up, DE, D),
                PackedInt8Matrix::pack(&down, D, DE),
            )
        })
        .collect();
    let int8_bytes = (gate_up_bytes + down_bytes) / 2;
    for kernel in [Int8Kernel::Amx, Int8Kernel::Avx2, Int8Kernel::Portable] {
        if !kernel.is_supported() {
            continue;
        }
        let mut z_q = vec![0i8; int8_scratch_rows(H) * int8_row_stride(D)];
        let mut h_q = vec![0i8; int8_scratch_rows(H) * int8_row_stride(DE)];
        let (mut s_z, mut s_h) = (vec![0.0f32; H], vec![0.0f32; H]);
        let (mut h_out, mut d_out) = (vec![0.0f32; H * DE], vec![0.0f32; H * D]);
        let mut next = 0;
        group.throughput(Throughput::Bytes(int8_bytes as u64));
        group.bench_function(
            BenchmarkId::new("expert_50x1024x704x1024", kernel.name()),
            |b| {
                b.iter(|| {
                    next = (next + 1) % COLD_COPIES;
                    let (gate_up, down) = &int8_experts[next];
                    kernel.quantize(black_box(&z), H, D, &mut z_q, &mut s_z);
                    kernel.swiglu(&z_q, &s_z, H, gate_up, &mut h_out);
                    kernel.quantize(&h_out, H, DE, &mut h_q, &mut s_h);
                    kernel.matmul(&h_q, &s_h, H, down, &mut d_out)
                })
            },
        );
    }
    group.finish();
}

/// One row through the expert: `[1 x d]` -> SwiGLU `[1 x d_e]` -> down `[1 x d]`.
fn expert_row(c: &mut Criterion) {
    let z = values(D, 1, 2.0);
    let (gate, up) = (values(DE * D, 2, 0.1), values(DE * D, 3, 0.1));
    let down = values(D * DE, 4, 0.1);
    let mut group = configure(c, "expert_row");

    let (gate_up, down_p) = (
        PackedGateUp::pack(&gate, &up, DE, D),
        PackedMatrix::pack(&down, D, DE),
    );
    let (mut h, mut dz) = (vec![0.0f32; DE], vec![0.0f32; D]);
    for kernel in [Kernel::Avx512, Kernel::Avx2, Kernel::Portable] {
        if !kernel.is_supported() {
            continue;
        }
        group.bench_function(BenchmarkId::new("1x1024x704x1024", kernel.name()), |b| {
            b.iter(|| {
                kernel.swiglu(black_box(&z), 1, &gate_up, &mut h);
                kernel.matmul(&h, 1, &down_p, None, &mut dz)
            })
        });
    }

    let (gate_up, down_p) = (
        PackedBf16GateUp::pack(&gate, &up, DE, D),
        PackedBf16Matrix::pack(&down, D, DE),
    );
    let mut z_bf16 = vec![bf16::ZERO; bf16_row_stride(D)];
    let mut h_bf16 = vec![bf16::ZERO; bf16_row_stride(DE)];
    for kernel in [
        Bf16Kernel::Amx,
        Bf16Kernel::Avx512Bf16,
        Bf16Kernel::Avx2,
        Bf16Kernel::Portable,
    ] {
        if !kernel.is_supported() {
            continue;
        }
        group.bench_function(BenchmarkId::new("1x1024x704x1024", kernel.name()), |b| {
            b.iter(|| {
                kernel.convert(black_box(&z), 1, D, &mut z_bf16);
                kernel.swiglu(&z_bf16, 1, &gate_up, &mut h_bf16);
                kernel.matmul(&h_bf16, 1, &down_p, None, &mut dz)
            })
        });
    }
    group.finish();
}

fn patch(c: &mut Criterion) {
    let bytes = InitOptions::default()
        .to_bytes()
        .expect("the default REB shapes are valid");
    let reb = Arc::new(Reb::from_bytes(&bytes).expect("a freshly written REB loads"));
    let z = values(H * D, 8, 2.0);
    let mut action = vec![0.0f32; H * A];

    let mut group = configure(c, "patch");
    // The router alone: pooling, LayerNorm, logits and softmax (Null route, no output
    // requested, so neither W_v nor a copy runs).
    let mut router = Patcher::with_options(
        Arc::clone(&reb),
        PatcherOptions {
            max_rows: H,
            route_mode: RouteMode::Null,
            ..PatcherOptions::default()
        },
    )
    .expect("valid options");
    group.bench_function(BenchmarkId::new("router", "f32"), |b| {
        b.iter(|| {
            router
                .patch(black_box(&z), H, D, None, None)
                .expect("valid input")
        })
    });
    // `_t2`: the expert split across the caller and one pre-spawned worker.
    for (name, route_mode, precision, threads) in [
        ("null", RouteMode::Null, Precision::F32, 1),
        ("expert1", RouteMode::Expert(1), Precision::F32, 1),
        ("expert1_bf16", RouteMode::Expert(1), Precision::Bf16, 1),
        ("expert1_int8", RouteMode::Expert(1), Precision::Int8, 1),
        ("expert1_t2", RouteMode::Expert(1), Precision::F32, 2),
        ("expert1_bf16_t2", RouteMode::Expert(1), Precision::Bf16, 2),
    ] {
        let options = PatcherOptions {
            max_rows: H,
            max_patch_norm: None,
            route_mode,
            precision,
            threads,
            ..PatcherOptions::default()
        };
        let mut patcher = Patcher::with_options(Arc::clone(&reb), options).expect("valid options");
        let kernel = match precision {
            Precision::F32 => reb.kernel().name(),
            Precision::Bf16 => reb.bf16_kernel().name(),
            Precision::Int8 => reb.int8_kernel().name(),
        };
        group.bench_function(BenchmarkId::new(name, kernel), |b| {
            b.iter(|| {
                patcher
                    .patch(black_box(&z), H, D, Some(&mut action), None)
                    .expect("valid input")
            })
        });
        if route_mode == RouteMode::Null {
            continue;
        }
        // Every expert in turn: each call's weights come from L3, as in a real step.
        let mut patchers: Vec<Patcher> = (1..=reb.dims().num_experts as u32)
            .map(|route| {
                let options = PatcherOptions {
                    route_mode: RouteMode::Expert(route),
                    ..options
                };
                Patcher::with_options(Arc::clone(&reb), options).expect("valid options")
            })
            .collect();
        let mut next = 0;
        group.bench_function(BenchmarkId::new(format!("{name}_cold"), kernel), |b| {
            b.iter(|| {
                next = (next + 1) % patchers.len();
                patchers[next]
                    .patch(black_box(&z), H, D, Some(&mut action), None)
                    .expect("valid input")
            })
        });
    }
    group.finish();
}

criterion_group!(benches, gemm, gemm_cold, expert_row, patch);
criterion_main!(benches);
