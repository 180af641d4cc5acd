#![no_main]
// See fuzz_common::harness::preprocess_spec for what this target covers.
libfuzzer_sys::fuzz_target!(
    init: fuzz_common::seeds::maybe_write("preprocess_spec"),
    |data: &[u8]| {
        fuzz_common::common::report(&fuzz_common::harness::preprocess_spec(data));
    }
);
