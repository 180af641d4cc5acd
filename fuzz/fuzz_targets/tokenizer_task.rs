#![no_main]
// See fuzz_common::harness::tokenizer_task for what this target covers.
libfuzzer_sys::fuzz_target!(
    init: fuzz_common::seeds::maybe_write("tokenizer_task"),
    |data: &[u8]| {
        fuzz_common::common::report(&fuzz_common::harness::tokenizer_task(data));
    }
);
