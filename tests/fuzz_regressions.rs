//! The fuzz targets' findings (fuzz/, scripts/fuzz.sh; issue 30) as ordinary tests on
//! stable: every file under fuzz/regressions/<target>/ goes through exactly the harness
//! the fuzzer ran (fuzz/src/harness.rs, included here), which must refuse it with a typed
//! error: no panic, no abort, no hang, no unbounded allocation.
//!
//! Each input runs in a child process (this test binary, re-run on just that test) with
//! its address space capped at 4 GiB and a 60 s limit, so that an abort or a hang fails
//! that one test instead of the whole binary, and an allocation sized by a hostile
//! number fails fast instead of paging.

#[path = "../fuzz/src/common.rs"]
#[allow(dead_code)]
mod common;
#[path = "../fuzz/src/harness.rs"]
#[allow(dead_code)]
mod harness;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const CHILD: &str = "FAILPATCH_FUZZ_REGRESSION";

fn regressions() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions")
}

fn harness_of(target: &str) -> fn(&[u8]) -> harness::Outcome {
    match target {
        "reb_load" => harness::reb_load,
        "manifest" => harness::manifest,
        "preprocess_spec" => harness::preprocess_spec,
        "onnx_graph" => harness::onnx_graph,
        "tensor_files" => harness::tensor_files,
        "png_camera" => harness::png_camera,
        "tokenizer_task" => harness::tokenizer_task,
        "wire_request" => harness::wire_request,
        "ffi_structs" => harness::ffi_structs,
        "plugin_entry" => harness::plugin_entry,
        other => panic!("no fuzz target {other}"),
    }
}

/// Runs `fuzz/regressions/<target>/<name>` through the target's harness in a child and
/// asserts a typed error.
fn check(test: &str, target: &str, name: &str) {
    let file = regressions().join(target).join(name);
    let key = format!("{target}/{name}");
    if std::env::var(CHILD).as_deref() == Ok(key.as_str()) {
        let bytes = std::fs::read(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        let outcome = harness_of(target)(&bytes);
        eprintln!("{key}: {outcome:?}");
        assert!(outcome.is_err(), "{key} was accepted: {outcome:?}");
        return;
    }
    assert!(file.is_file(), "{} is missing", file.display());
    let exe = std::env::current_exe().expect("test binary");
    let mut child = Command::new("sh")
        .arg("-c")
        .arg("ulimit -v 4194304 2>/dev/null; exec \"$0\" \"$@\"")
        .arg(&exe)
        .args([test, "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD, &key)
        .env("RUST_BACKTRACE", "0")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn the child test");
    let start = Instant::now();
    let limit = Duration::from_secs(60);
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break Some(status);
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let output = child.wait_with_output().expect("child output");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    // The child's own messages: its panic (and the line after it), an allocation
    // failure, the outcome it printed.
    let tail: String = {
        let lines: Vec<&str> = text.lines().collect();
        let mut keep = Vec::new();
        for (i, l) in lines.iter().enumerate() {
            if l.contains("panicked at") {
                keep.push(*l);
                if let Some(next) = lines.get(i + 1) {
                    keep.push(next);
                }
            } else if l.contains("memory allocation") || l.starts_with(&format!("{key}:")) {
                keep.push(*l);
            }
        }
        keep.join("\n")
    };
    match status {
        None => panic!("{key}: no answer within {limit:?} (a hang)\n{tail}"),
        Some(s) if s.success() => {}
        Some(s) => panic!(
            "{key}: the harness failed ({s}): a panic, an abort or an error accepted as OK\n{tail}"
        ),
    }
}

macro_rules! regression {
    ($($(#[$meta:meta])* $test:ident: $target:literal / $name:literal;)*) => {
        $(
            $(#[$meta])*
            #[test]
            fn $test() {
                check(stringify!($test), $target, $name);
            }
        )*

        /// Every file under fuzz/regressions/ has its test above.
        #[test]
        fn every_regression_file_has_a_test() {
            let known: Vec<String> = vec![$(format!("{}/{}", $target, $name)),*];
            let mut missing = Vec::new();
            if let Ok(targets) = std::fs::read_dir(regressions()) {
                for t in targets.flatten() {
                    if !t.path().is_dir() {
                        continue;
                    }
                    for f in std::fs::read_dir(t.path()).expect("read a regression dir").flatten() {
                        let key = format!(
                            "{}/{}",
                            t.file_name().to_string_lossy(),
                            f.file_name().to_string_lossy()
                        );
                        if !known.contains(&key) {
                            missing.push(key);
                        }
                    }
                }
            }
            assert!(missing.is_empty(), "regression inputs without a test: {missing:?}");
        }
    };
}

regression! {
    // was: fp_patcher_new(reb, 1 << 62): `f32_rows * width` overflows in
    // Patcher::with_options (runtime/src/reb/patcher.rs:365), a panic caught as
    // FP_STATUS_PANIC (release builds without overflow checks wrap and succeed).
    ffi_patcher_new_max_rows_2p62: "ffi_structs" / "patcher-new-max-rows-2p62";
    // was: fp_patcher_new(reb, 1 << 40) allocates 128 TiB of scratch in
    // Patcher::with_options (runtime/src/reb/patcher.rs:365, then 376-380): the process
    // aborts.
    ffi_patcher_new_max_rows_2p40: "ffi_structs" / "patcher-new-max-rows-2p40";
    // was: manifest `num_steps` 10^9 is accepted; Chunk::for_manifest
    // (runtime/src/policy/mod.rs:137-151) reserves 10^9 routes/probs/timings (abort).
    manifest_num_steps_1e9: "manifest" / "num-steps-1e9.json";
    // was: `observation.x.shape` [2^32, 2^32]: InputSpec::len's product
    // overflows (runtime/src/export/manifest.rs:81), a panic (wraps in release).
    manifest_shape_product_overflow: "manifest" / "shape-product-overflow.json";
    // was: `observation.x.shape` [2^40] is accepted; Observation::zeros
    // (runtime/src/export/observation.rs:136-151) allocates 4 TiB (abort).
    manifest_shape_2p40: "manifest" / "shape-2p40.json";
    // was: `horizon` 2^40 is accepted; Chunk::for_manifest reserves
    // horizon * robot dims (runtime/src/policy/mod.rs:137-151, abort).
    manifest_horizon_2p40: "manifest" / "horizon-2p40.json";
    // was: a plugin's finite but huge hidden states (3e38) give +-inf
    // actions returned as OK (runtime/src/policy/mod.rs:526-530: W_v and the flow update
    // are never checked for finiteness).
    plugin_huge_hidden_3e38: "plugin_entry" / "huge-hidden-3e38";
    // was (found by the run after the fixes): a finite but huge normalised action
    // overflows in the unnormalisation (x * (q99 - q01)) to inf, returned as OK; the
    // final robot actions are now checked too (runtime/src/policy/mod.rs).
    plugin_unnormalise_overflow: "plugin_entry" / "unnormalise-overflow";
    // was: a 114-byte PNG declaring 3 x 16777215 16-bit pixels makes the
    // CLI's read_png allocate ~38 GB (cli/src/main.rs:480, no pixel cap). The harness
    // now decodes with failpatch_cli::png_input, the CLI's own decode and pixel cap.
    png_huge_dimensions: "png_camera" / "huge-dimensions-114b";
    // was: a REB whose router.proj.weight is 3e38 (finite) loads; the
    // router's logits overflow and the probabilities are NaN, returned as OK with a
    // silent Null route (runtime/src/reb/patcher.rs route(), no finiteness check on
    // the probabilities; runtime/src/reb/load.rs accepts any finite weight).
    reb_router_weights_3e38: "reb_load" / "router-weights-3e38.reb";
    // was: experts.1.down.weight 3e38: Expert(1)'s v is NaN, returned
    // as OK (runtime/src/reb/patcher.rs patch(): the final Z' and v are not checked).
    reb_expert_down_3e38: "reb_load" / "expert-down-3e38.reb";
    // was: action_proj.weight 3e38: v = +-inf, returned as OK (same).
    reb_action_proj_3e38: "reb_load" / "action-proj-3e38.reb";
    // was: preprocess.state.pad_to 10^9 is accepted; Preprocessor::new
    // allocates it (runtime/src/preprocess/mod.rs:161; no cap in
    // runtime/src/export/preprocess_spec.rs count()).
    preprocess_pad_to_1e9: "preprocess_spec" / "pad-to-1e9.json";
    // was: preprocess.state.bins 10^12 is accepted; every prompt loops
    // 10^12 times in prompt::discretize (runtime/src/preprocess/prompt.rs:27): a hang.
    preprocess_bins_1e12: "preprocess_spec" / "bins-1e12.json";
    // was: preprocess.tokenizer.file "/dev/zero" (absolute, outside the
    // policy directory) is read until memory runs out (runtime/src/preprocess/mod.rs:136-143,
    // Tokenizer::from_file on dir.join(file)).
    preprocess_tokenizer_dev_zero: "preprocess_spec" / "tokenizer-dev-zero.json";
    // was: a wire request of one row of finite 3e38 values is patched
    // and answered with NaN v and status 0 (runtime/src/reb/patcher.rs patch(): no
    // check of the final v/Z'; the sidecar, runtime/src/shm/sidecar.rs answer(),
    // sends it as OK).
    wire_huge_finite_payload: "wire_request" / "huge-finite-payload";
    // was: the 96-byte hidden file of shape [2^40, 0] of issue 30: `failpatch
    // patch` sizes its patcher from the shape (cli/src/main.rs:745-752 ->
    // Patcher::with_options, runtime/src/reb/patcher.rs:365): 2^40 rows of scratch, abort.
    tensor_hidden_2p40x0: "tensor_files" / "hidden-2p40x0.safetensors";
    // was: an external-data `length` of 10^13 is allocated before
    // anything is read (runtime/src/export/graph.rs:176, `vec![0u8; length as usize]`,
    // no cap and no check against the file's size): abort.
    onnx_external_length_1e13: "onnx_graph" / "external-length-1e13.bin";
    // was: an external-data `location` of ../../../../../../etc/hostname is
    // opened (runtime/src/export/graph.rs:169, `dir.join(&location)` unchecked): it must
    // be refused as outside the policy directory.
    onnx_external_location_escapes: "onnx_graph" / "external-location-escapes.bin";
}
