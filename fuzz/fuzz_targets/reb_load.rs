#![no_main]
// See fuzz_common::harness::reb_load for what this target covers.
libfuzzer_sys::fuzz_target!(
    init: fuzz_common::seeds::maybe_write("reb_load"),
    |data: &[u8]| {
        fuzz_common::common::report(&fuzz_common::harness::reb_load(data));
    }
);
