#![no_main]
// See fuzz_common::harness::onnx_graph for what this target covers.
libfuzzer_sys::fuzz_target!(
    init: fuzz_common::seeds::maybe_write("onnx_graph"),
    |data: &[u8]| {
        fuzz_common::common::report(&fuzz_common::harness::onnx_graph(data));
    }
);
