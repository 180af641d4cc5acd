//! `include/failpatch_plugin.h` is what cbindgen generates from `plugin-abi/src/lib.rs`:
//! changing an ABI type without regenerating the checked-in header fails this test.
//! Regenerate with `FAILPATCH_BLESS=1 cargo test -p failpatch-plugin-abi --test header`.

use std::path::Path;

#[test]
fn the_checked_in_plugin_header_matches_a_fresh_generation() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config =
        cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(crate_dir.join("src/lib.rs"))
        .generate()
        .expect("cbindgen generates the header");
    let mut fresh = Vec::new();
    bindings.write(&mut fresh);
    let header = crate_dir.join("../include/failpatch_plugin.h");
    if std::env::var_os("FAILPATCH_BLESS").is_some() {
        std::fs::write(&header, &fresh).expect("write include/failpatch_plugin.h");
    }
    let checked_in = std::fs::read(&header).unwrap_or_default();
    assert!(
        checked_in == fresh,
        "include/failpatch_plugin.h is stale: run `FAILPATCH_BLESS=1 cargo test -p failpatch-plugin-abi --test header` and commit it"
    );
    let text = String::from_utf8(fresh).unwrap();
    for item in [
        "FP_PLUGIN_ABI_MAJOR 1",
        "} fp_plugin_entry;",
        "} fp_plugin_tensor;",
        "} fp_plugin_desc;",
        "fp_plugin_run_step_fn run_step;",
        "fp_plugin_entry fp_plugin_entry_v1;",
    ] {
        assert!(text.contains(item), "the plugin header has `{item}`");
    }
}
