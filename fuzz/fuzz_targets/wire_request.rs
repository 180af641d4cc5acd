#![no_main]
// See fuzz_common::harness::wire_request for what this target covers.
libfuzzer_sys::fuzz_target!(
    init: fuzz_common::seeds::maybe_write("wire_request"),
    |data: &[u8]| {
        fuzz_common::common::report(&fuzz_common::harness::wire_request(data));
    }
);
