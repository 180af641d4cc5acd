#![no_main]
// See fuzz_common::harness::png_camera for what this target covers.
libfuzzer_sys::fuzz_target!(
    init: fuzz_common::seeds::maybe_write("png_camera"),
    |data: &[u8]| {
        fuzz_common::common::report(&fuzz_common::harness::png_camera(data));
    }
);
