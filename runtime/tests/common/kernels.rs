//! The kernels a test exercises on this CPU, said out loud: every test that loops over
//! kernels prints which it ran and which this CPU lacks, instead of dropping them
//! silently. `FAILPATCH_REQUIRE_KERNELS` (a comma-separated list of kernel names, or
//! `all`) turns a listed kernel the CPU lacks into a failure, for machines that must
//! cover them (the AMX and AVX-512 hosts we benchmark on).
#![allow(dead_code)]

use failpatch::kernels::{Bf16Kernel, Int8Kernel, Kernel};

/// Whether `FAILPATCH_REQUIRE_KERNELS` demands the kernel `name`.
fn required(name: &str) -> bool {
    std::env::var("FAILPATCH_REQUIRE_KERNELS")
        .map(|v| v.split(',').any(|k| k.trim() == name || k.trim() == "all"))
        .unwrap_or(false)
}

/// Keeps the supported kernels, printing what `test` runs and skips; panics on a
/// skipped kernel that `FAILPATCH_REQUIRE_KERNELS` demands.
fn announce<K: Copy>(
    test: &str,
    all: &[K],
    supported: impl Fn(K) -> bool,
    name: impl Fn(K) -> &'static str,
) -> Vec<K> {
    let (run, lacking): (Vec<K>, Vec<K>) = all.iter().partition(|&&k| supported(k));
    let names = |ks: &[K]| ks.iter().map(|&k| name(k)).collect::<Vec<_>>().join(", ");
    eprintln!(
        "{test}: kernels exercised: {}; not on this CPU: {}",
        names(&run),
        if lacking.is_empty() {
            "none".into()
        } else {
            names(&lacking)
        }
    );
    for &k in &lacking {
        assert!(
            !required(name(k)),
            "{test}: FAILPATCH_REQUIRE_KERNELS demands {}, which this CPU lacks",
            name(k)
        );
    }
    run
}

/// The f32 kernels this CPU runs (AVX-512F, AVX2+FMA, portable).
pub fn f32_kernels(test: &str) -> Vec<Kernel> {
    announce(
        test,
        &[Kernel::Avx512, Kernel::Avx2, Kernel::Portable],
        Kernel::is_supported,
        Kernel::name,
    )
}

/// The bf16 kernels among `all` this CPU runs.
pub fn bf16_kernels(test: &str, all: &[Bf16Kernel]) -> Vec<Bf16Kernel> {
    announce(test, all, Bf16Kernel::is_supported, Bf16Kernel::name)
}

/// The int8 kernels among `all` this CPU runs.
pub fn int8_kernels(test: &str, all: &[Int8Kernel]) -> Vec<Int8Kernel> {
    announce(test, all, Int8Kernel::is_supported, Int8Kernel::name)
}
