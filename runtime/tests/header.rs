//! `include/failpatch.h` is what cbindgen generates from `runtime/src/ffi/`: changing
//! a public C signature without regenerating the checked-in header fails this test.
//! Regenerate with `FAILPATCH_BLESS=1 cargo test -p failpatch --test header`.

use std::path::Path;

#[test]
fn the_checked_in_header_matches_a_fresh_generation() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config =
        cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let bindings = cbindgen::Builder::new()
        .with_config(config)
        .with_src(crate_dir.join("src/ffi/mod.rs"))
        // cbindgen follows mod.rs into reb.rs, policy.rs, controller.rs and shm.rs.
        .with_src(crate_dir.join("src/status.rs"))
        .generate()
        .expect("cbindgen generates the header");
    let mut fresh = Vec::new();
    bindings.write(&mut fresh);
    let header = crate_dir.join("../include/failpatch.h");
    if std::env::var_os("FAILPATCH_BLESS").is_some() {
        std::fs::write(&header, &fresh).expect("write include/failpatch.h");
    }
    let checked_in = std::fs::read(&header).unwrap_or_default();
    assert!(
        checked_in == fresh,
        "include/failpatch.h is stale: run `FAILPATCH_BLESS=1 cargo test -p failpatch --test header` and commit it"
    );
    let text = String::from_utf8(fresh).unwrap();
    for symbol in [
        "fp_version",
        "fp_abi_version",
        "fp_last_error",
        "fp_reb_info",
        "fp_reb_load",
        "fp_reb_free",
        "fp_reb_dims",
        "fp_patcher_new",
        "fp_patcher_free",
        "fp_patcher_patch",
    ] {
        assert!(
            text.contains(&format!("{symbol}(")),
            "the minimum surface has {symbol}"
        );
    }
}

/// The status tables that are not generated: the Python client's (it does not load
/// libfailpatch) must name every `fp_status` value as the library does.
#[test]
fn the_python_status_table_matches_the_library() {
    use failpatch::status::fp_status;
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let py = std::fs::read_to_string(crate_dir.join("../python/failpatch/shm.py")).unwrap();
    let start = py.find("STATUS_NAMES = {").expect("STATUS_NAMES in shm.py");
    let table = &py[start..start + py[start..].find('}').unwrap()];
    let entries: Vec<(i32, String)> = table
        .lines()
        .filter_map(|l| {
            let (code, name) = l.trim().trim_end_matches(',').split_once(": ")?;
            Some((code.parse().ok()?, name.trim_matches('"').to_string()))
        })
        .collect();
    let want: Vec<(i32, String)> = fp_status::ALL
        .iter()
        .map(|s| (*s as i32, s.name().to_str().unwrap().to_string()))
        .collect();
    assert_eq!(entries, want, "python/failpatch/shm.py STATUS_NAMES");
    // The C++ wrapper's names come from the library itself.
    let hpp = std::fs::read_to_string(crate_dir.join("../include/failpatch.hpp")).unwrap();
    assert!(hpp.contains("return fp_status_name(static_cast<int32_t>(code));"));
}
