//! Artefacts of other workspace packages for integration tests (cargo builds only the
//! tested package's own binaries): built with the profile and target directory of the
//! running test, once per test process. scripts/test.sh builds the whole workspace first,
//! so these builds are normally no-ops; cargo 1.95 does not hold its build lock while
//! tests run, so they do not wait on the outer `cargo test`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;

/// `target/<profile>` of the running test executable (`target/<profile>/deps/<test>`).
pub fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    let deps = exe.parent().expect("deps dir");
    assert_eq!(
        deps.file_name().and_then(|n| n.to_str()),
        Some("deps"),
        "unexpected test executable location {}",
        exe.display()
    );
    deps.parent().expect("profile dir").to_path_buf()
}

/// The cargo arguments selecting the profile whose output directory is `dir`.
pub fn profile_args(dir: &Path) -> Vec<String> {
    match dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") => vec![],
        Some("release") => vec!["--release".into()],
        Some(other) => vec!["--profile".into(), other.into()],
        None => panic!("profile dir {}", dir.display()),
    }
}

/// Runs `cargo build --locked -p PACKAGE WHAT...` for the profile of `dir` (a
/// `target/<profile>` directory) once per test process.
pub fn cargo_build_for(dir: &Path, package: &str, what: &[&str]) {
    static BUILT: Mutex<Vec<(PathBuf, String, Vec<String>)>> = Mutex::new(Vec::new());
    let key = (
        dir.to_path_buf(),
        package.to_string(),
        what.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
    );
    let mut built = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    if built.contains(&key) {
        return;
    }
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = Command::new(cargo)
        .args(["build", "--locked", "-p", package])
        .args(what)
        .args(profile_args(dir))
        .env("CARGO_TARGET_DIR", dir.parent().expect("target dir"))
        .stdin(Stdio::null())
        .output()
        .expect("run cargo build");
    assert!(
        out.status.success(),
        "cargo build -p {package} {what:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    built.push(key);
}

/// The binary `bin` of `package`, built for the running test's profile.
pub fn cargo_bin(package: &str, bin: &str) -> PathBuf {
    let dir = profile_dir();
    cargo_build_for(&dir, package, &["--bin", bin]);
    let path = dir.join(bin);
    assert!(path.is_file(), "{} is missing", path.display());
    path
}

/// The `failpatch` command line (package `failpatch-cli`).
pub fn failpatch_cli() -> PathBuf {
    cargo_bin("failpatch-cli", "failpatch")
}
