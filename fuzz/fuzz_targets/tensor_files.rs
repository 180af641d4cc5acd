#![no_main]
// See fuzz_common::harness::tensor_files for what this target covers.
libfuzzer_sys::fuzz_target!(
    init: fuzz_common::seeds::maybe_write("tensor_files"),
    |data: &[u8]| {
        fuzz_common::common::report(&fuzz_common::harness::tensor_files(data));
    }
);
