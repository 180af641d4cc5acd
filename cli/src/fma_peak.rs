//! The compute ceiling of one core for the f32 kernels: the f32 multiply-add rate of 12
//! independent FMA chains (enough to hide the FMA latency on current x86 cores), in the
//! vector width the chosen kernel uses. `failpatch bench` prints it and BENCHMARKS.md
//! sets each expert row's GFLOP/s against it: on a CPU where the expert's weights stream
//! faster than the FMAs can use them (AVX2-only cores), this, not memory, is the limit.

use failpatch::kernels::Kernel;
use std::time::Instant;

/// Chains of FMAs per timed loop.
const CHAINS: usize = 12;

/// The best of a few timed runs of `CHAINS` FMA chains, in GFLOP/s (2 flops per lane and
/// FMA) on the calling thread; `None` for the portable kernel (no FMA path to measure).
pub fn fma_peak_gflops(kernel: Kernel) -> Option<f64> {
    let lanes = match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => 16,
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => 8,
        _ => return None,
    };
    let steps = 10_000_000u64;
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let start = Instant::now();
        let sum = run(kernel, steps)?;
        let seconds = start.elapsed().as_secs_f64();
        std::hint::black_box(sum);
        best = best.min(seconds);
    }
    let flops = (steps * CHAINS as u64 * lanes * 2) as f64;
    Some(flops / best / 1e9)
}

/// Runs the chains `steps` times with the kernel's instruction set; the sum of the
/// chains keeps them live.
fn run(kernel: Kernel, steps: u64) -> Option<f32> {
    let steps = std::hint::black_box(steps);
    match kernel {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the kernel was chosen because the CPU supports AVX-512F.
        Kernel::Avx512 => Some(unsafe { chains_avx512(steps) }),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the kernel was chosen because the CPU supports AVX2 and FMA.
        Kernel::Avx2 => Some(unsafe { chains_avx2(steps) }),
        _ => None,
    }
}

/// Distinct starting values, so no two chains can be merged.
fn start(i: usize) -> f32 {
    std::hint::black_box(0.1 + 0.01 * i as f32)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chains_avx2(steps: u64) -> f32 {
    use std::arch::x86_64::*;
    let (b, c) = (_mm256_set1_ps(0.9999), _mm256_set1_ps(1e-4));
    let mut acc: [__m256; CHAINS] = std::array::from_fn(|i| _mm256_set1_ps(start(i)));
    for _ in 0..steps {
        for a in &mut acc {
            *a = _mm256_fmadd_ps(*a, b, c);
        }
    }
    let mut out = [0.0f32; 8];
    let sum = acc
        .iter()
        .fold(_mm256_setzero_ps(), |s, &a| _mm256_add_ps(s, a));
    _mm256_storeu_ps(out.as_mut_ptr(), sum);
    out[0]
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn chains_avx512(steps: u64) -> f32 {
    use std::arch::x86_64::*;
    let (b, c) = (_mm512_set1_ps(0.9999), _mm512_set1_ps(1e-4));
    let mut acc: [__m512; CHAINS] = std::array::from_fn(|i| _mm512_set1_ps(start(i)));
    for _ in 0..steps {
        for a in &mut acc {
            *a = _mm512_fmadd_ps(*a, b, c);
        }
    }
    let sum = acc
        .iter()
        .fold(_mm512_setzero_ps(), |s, &a| _mm512_add_ps(s, a));
    _mm512_reduce_add_ps(sum)
}
