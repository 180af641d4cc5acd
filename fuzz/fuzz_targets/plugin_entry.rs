#![no_main]
// See fuzz_common::harness::plugin_entry for what this target covers.
libfuzzer_sys::fuzz_target!(
    init: fuzz_common::seeds::maybe_write("plugin_entry"),
    |data: &[u8]| {
        fuzz_common::common::report(&fuzz_common::harness::plugin_entry(data));
    }
);
