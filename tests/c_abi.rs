//! The C ABI (contract 4) from C and C++, the way users link it: `tests/c/test_reb.c`
//! (C11) and `tests/c/test_policy.cpp` (C++17) compiled with gcc/g++ against
//! `include/failpatch.h`, linked with `libfailpatch.so` and once with `libfailpatch.a`,
//! run plainly, under AddressSanitizer + UndefinedBehaviorSanitizer + LeakSanitizer and
//! under valgrind; `tests/c/test_cpp.cpp` (C++17) against the header-only C++ wrapper
//! `include/failpatch.hpp`, linked shared, run plainly, under the sanitizers, under
//! valgrind and once built with `-fno-exceptions`; the pkg-config and CMake packages
//! (`pkgconfig/`, `cmake/`, `scripts/install-c-sdk.sh`); `examples/cpp_controller` on
//! the pi0.5-shaped test policy at 50 Hz with zero deadline misses; and `tests/c/test_shm.cpp` (C++17, plain
//! and under the sanitizers) against a real `failpatch sidecar` child process that this
//! harness kills with SIGKILL and restarts while the program runs, plus a check that
//! `fp_shm_client_patch` allocates nothing, served or timed out.
//!
//! The test builds what it needs itself (`cargo build -p failpatch --lib` and `-p
//! failpatch-cli --bin failpatch`; cargo releases its build lock before it runs the tests, so this nested
//! build does not wait on the outer one), into the same target directory and profile as
//! this test. `FAILPATCH_C_ABI_NO_BUILD=1` skips the build (then the artefacts must
//! exist). The deadline test links an optimised library (this test's own under an
//! optimised profile such as `ci`, else `cargo build --release -p failpatch --lib`):
//! the debug library's inference of the pi0.5-shaped policy with
//! expert routes takes about as long as the 200 ms lead. It runs with a lead of 20 ticks
//! (400 ms, ~8x the optimised inference) and demands zero misses and holds.
//!
//! Tools: gcc and g++ are required; valgrind, cmake and pkg-config are used when
//! installed (scripts/test.sh installs them) and their tests are skipped with a message
//! otherwise, unless `FAILPATCH_REQUIRE_TOOLS=1` (set by scripts/test.sh) makes a missing
//! tool a failure. `CC` and `CXX` override the compilers.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{mpsc, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

#[path = "../runtime/tests/common/bins.rs"]
mod bins;
#[path = "../runtime/tests/common/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::allocations;

/// The tests of this file run one at a time: they are CPU-heavy (2 cores are common in
/// CI) and one of them measures deadlines.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Paths and test data shared by the tests.
struct Env {
    root: PathBuf,
    target_dir: PathBuf,
    /// `target/<profile>` of this test: libfailpatch.so/.a and the CLI.
    lib_dir: PathBuf,
    cli: PathBuf,
    /// Scratch directory with the generated test data.
    data: PathBuf,
}

impl Env {
    fn path(&self, name: &str) -> PathBuf {
        self.data.join(name)
    }
}

/// Builds `package`'s `what` for the profile of `dir`, unless FAILPATCH_C_ABI_NO_BUILD is set.
fn cargo_build(dir: &Path, package: &str, what: &[&str]) {
    if std::env::var_os("FAILPATCH_C_ABI_NO_BUILD").is_none() {
        bins::cargo_build_for(dir, package, what);
    }
}

fn env() -> &'static Env {
    static ENV: OnceLock<Env> = OnceLock::new();
    ENV.get_or_init(|| {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        assert!(
            root.join("include/failpatch.h").is_file(),
            "workspace root {}",
            root.display()
        );
        let lib_dir = bins::profile_dir();
        let target_dir = lib_dir.parent().unwrap().to_path_buf();
        cargo_build(&lib_dir, "failpatch", &["--lib"]);
        cargo_build(&lib_dir, "failpatch-cli", &["--bin", "failpatch"]);
        let cli = lib_dir.join("failpatch");
        for f in [
            lib_dir.join("libfailpatch.so"),
            lib_dir.join("libfailpatch.a"),
            cli.clone(),
        ] {
            assert!(
                f.is_file(),
                "{} is missing: run `cargo build -p failpatch --lib -p failpatch-cli --bin failpatch`",
                f.display()
            );
        }
        let data = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("c_abi");
        let _ = std::fs::remove_dir_all(&data);
        std::fs::create_dir_all(&data).unwrap();
        let env = Env {
            root,
            target_dir,
            lib_dir,
            cli,
            data,
        };
        let small_reb = [
            "--hidden-dim",
            "64",
            "--expert-dim",
            "24",
            "--experts",
            "3",
            "--action-dim",
            "6",
        ];
        // Seed 2 routes test_reb's hidden states to expert 1; seed 1 routes some steps of
        // the small policy to experts (both checked by the C programs).
        cli_ok(
            &env,
            &["init-reb", "--seed", "2"],
            &small_reb,
            "reb.safetensors",
        );
        cli_ok(
            &env,
            &["init-reb", "--seed", "2", "--zero-down"],
            &small_reb,
            "zero.safetensors",
        );
        cli_ok(
            &env,
            &["init-reb", "--seed", "1"],
            &small_reb,
            "reb_policy.safetensors",
        );
        cli_ok(
            &env,
            &["init-reb", "--seed", "3", "--hidden-dim", "32"],
            &["--expert-dim", "8", "--experts", "2", "--action-dim", "6"],
            "reb32.safetensors",
        );
        cli_ok(&env, &["export-test-policy", "--small"], &[], "small");
        write_raw_inputs(&env);
        std::fs::write(
            env.path("garbage.bin"),
            b"this is not a safetensors file, but it is long enough to have a header",
        )
        .unwrap();
        env
    })
}

/// The raw-input policy (`raw/`, a version-2 manifest with LeRobot's preprocessing) and
/// one robot's inputs for test_policy: `raw_frame.bin` (HWC bytes), `raw_shape.txt`
/// ("CAMERA H W"), `raw_state.bin` (f32), `raw_task.txt`, and `raw_cli.safetensors`, the
/// chunk `failpatch run --image --state --task --seed 11` gives for them.
fn write_raw_inputs(env: &Env) {
    let case = failpatch_testkit::lerobot_fixture::write_raw_test_policy(&env.path("raw"), 0)
        .expect("raw test policy");
    std::fs::write(env.path("raw_frame.bin"), &case.frame).unwrap();
    std::fs::write(
        env.path("raw_shape.txt"),
        format!("{} {} {}", case.camera, case.height, case.width),
    )
    .unwrap();
    let state: Vec<u8> = case.state.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(env.path("raw_state.bin"), state).unwrap();
    std::fs::write(env.path("raw_task.txt"), &case.task).unwrap();
    let png_path = env.path("raw_frame.png");
    let file = std::fs::File::create(&png_path).unwrap();
    let mut enc = png::Encoder::new(file, case.width as u32, case.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .unwrap()
        .write_image_data(&case.frame)
        .unwrap();
    let image = format!("{}={}", case.camera, png_path.display());
    let state: Vec<String> = case.state.iter().map(|v| v.to_string()).collect();
    let (policy, state) = (env.path("raw").display().to_string(), state.join(","));
    cli_ok(
        env,
        &[
            "run", "--policy", &policy, "--image", &image, "--state", &state,
        ],
        &["--task", &case.task, "--seed", "11"],
        "raw_cli.safetensors",
    );
}

/// Runs `failpatch ARGS... EXTRA... --out data/OUT`.
fn cli_ok(env: &Env, args: &[&str], extra: &[&str], out: &str) {
    let o = Command::new(&env.cli)
        .args(args)
        .args(extra)
        .arg("--out")
        .arg(env.path(out))
        .output()
        .expect("run failpatch");
    assert!(
        o.status.success(),
        "failpatch {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Whether `tool` runs (`tool --version`).
fn have(tool: &str) -> bool {
    Command::new(tool)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

/// Returns false (and says so) when an optional tool is missing; panics instead when
/// FAILPATCH_REQUIRE_TOOLS is set.
fn optional_tool(tool: &str) -> bool {
    if have(tool) {
        return true;
    }
    assert!(
        std::env::var_os("FAILPATCH_REQUIRE_TOOLS").is_none(),
        "{tool} is not installed (scripts/test.sh installs it with apt-get)"
    );
    eprintln!("c_abi: SKIPPED: {tool} is not installed (scripts/test.sh installs it)");
    false
}

#[derive(Clone, Copy, PartialEq)]
enum Lang {
    C,
    Cxx,
}

fn compiler(lang: Lang) -> String {
    let (var, default) = match lang {
        Lang::C => ("CC", "gcc"),
        Lang::Cxx => ("CXX", "g++"),
    };
    std::env::var(var).unwrap_or_else(|_| default.into())
}

fn std_flags(lang: Lang) -> Vec<String> {
    let std = match lang {
        Lang::C => "-std=c11",
        Lang::Cxx => "-std=c++17",
    };
    [std, "-Wall", "-Wextra", "-Werror", "-pedantic", "-g", "-O1"]
        .map(String::from)
        .to_vec()
}

/// The output of a finished child process.
struct Run {
    ok: bool,
    code: Option<i32>,
    stdout: String,
    stderr: String,
    secs: f64,
}

impl Run {
    fn text(&self) -> String {
        format!(
            "exit {:?} after {:.1} s\n--- stdout\n{}--- stderr\n{}",
            self.code, self.secs, self.stdout, self.stderr
        )
    }
}

/// Runs `cmd` to completion, killing it after `limit`.
fn run(cmd: &mut Command, limit: Duration) -> Run {
    let began = Instant::now();
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {cmd:?}: {e}"));
    let mut pipes = [
        child
            .stdout
            .take()
            .map(|p| Box::new(p) as Box<dyn Read + Send>),
        child
            .stderr
            .take()
            .map(|p| Box::new(p) as Box<dyn Read + Send>),
    ]
    .map(|p| {
        std::thread::spawn(move || {
            let mut text = String::new();
            if let Some(mut p) = p {
                let mut bytes = Vec::new();
                let _ = p.read_to_end(&mut bytes);
                text = String::from_utf8_lossy(&bytes).into_owned();
            }
            text
        })
    })
    .into_iter();
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        if began.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            let out = pipes.next().unwrap().join().unwrap();
            let err = pipes.next().unwrap().join().unwrap();
            panic!("{cmd:?} did not finish within {limit:?}\n--- stdout\n{out}--- stderr\n{err}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Run {
        ok: status.success(),
        code: status.code(),
        stdout: pipes.next().unwrap().join().unwrap(),
        stderr: pipes.next().unwrap().join().unwrap(),
        secs: began.elapsed().as_secs_f64(),
    }
}

fn run_ok(cmd: &mut Command, limit: Duration) -> Run {
    let what = format!("{cmd:?}");
    let r = run(cmd, limit);
    assert!(r.ok, "{what} failed: {}", r.text());
    r
}

/// Compiles a probe that only includes the header: (compiled?, compiler output).
fn header_compiles(env: &Env, lang: Lang) -> (bool, String) {
    let (name, body) = match lang {
        Lang::C => (
            "probe.c",
            "#include \"failpatch.h\"\nint main(void) { return 0; }\n",
        ),
        Lang::Cxx => (
            "probe.cpp",
            "#include \"failpatch.h\"\nint main() { return 0; }\n",
        ),
    };
    let src = env.path(name);
    std::fs::write(&src, body).unwrap();
    let r = run(
        Command::new(compiler(lang))
            .args(std_flags(lang))
            .arg("-fsyntax-only")
            .arg(format!("-I{}", env.root.join("include").display()))
            .arg(&src),
        Duration::from_secs(60),
    );
    (r.ok, r.stderr)
}

/// How a test program links libfailpatch.
#[derive(Clone, Copy, PartialEq)]
enum Link {
    Shared,
    Static,
    Sanitized,
}

/// Compiles `tests/c/SOURCE` into `data/OUT` and returns the executable.
fn build(env: &Env, source: &str, out: &str, link: Link) -> PathBuf {
    build_with(env, source, out, link, &[])
}

/// `build` with `extra` compiler flags (e.g. `-fno-exceptions`).
fn build_with(env: &Env, source: &str, out: &str, link: Link, extra: &[&str]) -> PathBuf {
    let lang = if source.ends_with(".c") {
        Lang::C
    } else {
        Lang::Cxx
    };
    let exe = env.path(out);
    let mut cmd = Command::new(compiler(lang));
    cmd.args(std_flags(lang))
        .args(extra)
        .arg(format!("-I{}", env.root.join("include").display()))
        .arg(format!("-I{}", env.root.join("tests/c").display()));
    if link == Link::Sanitized {
        cmd.args([
            "-fsanitize=address,undefined",
            "-fno-omit-frame-pointer",
            "-fno-sanitize-recover=undefined",
        ]);
    }
    cmd.arg(env.root.join("tests/c").join(source))
        .arg("-o")
        .arg(&exe);
    match link {
        Link::Shared | Link::Sanitized => {
            cmd.arg(format!("-L{}", env.lib_dir.display()))
                .arg(format!("-Wl,-rpath,{}", env.lib_dir.display()))
                .arg("-lfailpatch");
        }
        Link::Static => {
            // tract's assembly kernels have no .note.GNU-stack: keep the stack
            // non-executable explicitly (checked below).
            cmd.arg(env.lib_dir.join("libfailpatch.a"))
                .arg("-Wl,-z,noexecstack");
        }
    }
    cmd.args(["-lpthread", "-ldl", "-lm"]);
    let r = run_ok(&mut cmd, Duration::from_secs(300));
    eprintln!("c_abi: built {out} ({:.1} s)", r.secs);
    exe
}

fn reb_args(env: &Env) -> Vec<String> {
    vec![
        env.path("reb.safetensors").display().to_string(),
        env.path("zero.safetensors").display().to_string(),
        env.path("garbage.bin").display().to_string(),
        env.data.display().to_string(),
        env.cli.display().to_string(),
        env!("CARGO_PKG_VERSION").to_string(),
    ]
}

fn policy_args(env: &Env) -> Vec<String> {
    vec![
        env.path("small").display().to_string(),
        env.path("reb_policy.safetensors").display().to_string(),
        env.path("reb32.safetensors").display().to_string(),
        env.data.display().to_string(),
        env.cli.display().to_string(),
    ]
}

/// test_cpp's arguments: test_policy's first four (the policy, its REB, the REB of
/// another width, the scratch directory).
fn cpp_args(env: &Env) -> Vec<String> {
    policy_args(env)[..4].to_vec()
}

/// Runs a test program and checks that it reports no failed check.
fn run_test_program(cmd: &mut Command, name: &str, limit: Duration) -> Run {
    let r = run(cmd, limit);
    assert!(r.ok, "{name} failed: {}", r.text());
    assert!(
        r.stdout.contains(" checks, 0 failures"),
        "{name}: {}",
        r.text()
    );
    eprintln!("c_abi: {name}: ok in {:.1} s", r.secs);
    eprint!("{}", r.stdout);
    r
}

#[test]
fn header_compiles_as_c11_and_cxx17() {
    let _serial = serial();
    let env = env();
    for lang in [Lang::C, Lang::Cxx] {
        let (ok, errors) = header_compiles(env, lang);
        assert!(
            ok,
            "include/failpatch.h does not compile as {} on its own:\n{errors}",
            if lang == Lang::C { "C11" } else { "C++17" }
        );
    }
}

#[test]
fn c_reb_test_passes_linked_shared_and_static() {
    let _serial = serial();
    let env = env();
    let shared = build(env, "test_reb.c", "test_reb", Link::Shared);
    run_test_program(
        Command::new(&shared).args(reb_args(env)),
        "test_reb (shared)",
        Duration::from_secs(120),
    );
    let fixed = build(env, "test_reb.c", "test_reb_static", Link::Static);
    // The static executable must not need libfailpatch.so, nor get an executable stack.
    if optional_tool("readelf") {
        let dynamic = run_ok(
            Command::new("readelf").arg("-dW").arg(&fixed),
            Duration::from_secs(60),
        );
        assert!(
            !dynamic.stdout.contains("libfailpatch"),
            "{}",
            dynamic.stdout
        );
        let headers = run_ok(
            Command::new("readelf").arg("-lW").arg(&fixed),
            Duration::from_secs(60),
        );
        let stack = headers
            .stdout
            .lines()
            .find(|l| l.contains("GNU_STACK"))
            .expect("GNU_STACK header");
        assert!(!stack.contains("RWE"), "executable stack: {stack}");
    }
    run_test_program(
        Command::new(&fixed).args(reb_args(env)),
        "test_reb (static)",
        Duration::from_secs(120),
    );
    let _ = std::fs::remove_file(&fixed); // several hundred MB with the debug library
}

#[test]
fn cpp_policy_and_controller_test_passes() {
    let _serial = serial();
    let env = env();
    let exe = build(env, "test_policy.cpp", "test_policy", Link::Shared);
    run_test_program(
        Command::new(&exe).args(policy_args(env)),
        "test_policy",
        Duration::from_secs(300),
    );
}

#[test]
fn cpp_wrapper_test_passes_with_and_without_exceptions() {
    let _serial = serial();
    let env = env();
    let exe = build(env, "test_cpp.cpp", "test_cpp", Link::Shared);
    let r = run_test_program(
        Command::new(&exe).args(cpp_args(env)),
        "test_cpp",
        Duration::from_secs(300),
    );
    assert!(r.stdout.contains("C++ exceptions on"), "{}", r.text());
    // Robot stacks often build with -fno-exceptions: the header compiles cleanly without
    // them and its fp::nothrow form works (the throwing form compiles out).
    let exe = build_with(
        env,
        "test_cpp.cpp",
        "test_cpp_noexcept",
        Link::Shared,
        &["-fno-exceptions"],
    );
    let r = run_test_program(
        Command::new(&exe).args(cpp_args(env)),
        "test_cpp (-fno-exceptions)",
        Duration::from_secs(300),
    );
    assert!(r.stdout.contains("C++ exceptions off"), "{}", r.text());
}

fn sanitizer_env(cmd: &mut Command) -> &mut Command {
    cmd.env(
        "ASAN_OPTIONS",
        "detect_leaks=1:abort_on_error=0:halt_on_error=1:detect_stack_use_after_return=1",
    )
    .env("UBSAN_OPTIONS", "halt_on_error=1:print_stacktrace=1")
    .env("LSAN_OPTIONS", "report_objects=1")
}

#[test]
fn c_and_cpp_tests_are_clean_under_asan_ubsan_and_lsan() {
    let _serial = serial();
    let env = env();
    // The leak checker must see allocations made inside libfailpatch (Rust allocates
    // with malloc, which LeakSanitizer intercepts): a deliberate leak has to fail.
    let canary = build(env, "leak_canary.c", "leak_canary_asan", Link::Sanitized);
    let reb = env.path("reb.safetensors");
    run_test_program_plain(
        sanitizer_env(Command::new(&canary).arg(&reb)),
        "leak_canary",
    );
    let leaked = run(
        sanitizer_env(Command::new(&canary).arg(&reb).arg("leak")),
        Duration::from_secs(120),
    );
    assert!(
        !leaked.ok
            && leaked
                .stderr
                .contains("LeakSanitizer: detected memory leaks"),
        "LeakSanitizer did not catch a leaked fp_reb: {}",
        leaked.text()
    );

    let reb_exe = build(env, "test_reb.c", "test_reb_asan", Link::Sanitized);
    let r = run_test_program(
        sanitizer_env(Command::new(&reb_exe).args(reb_args(env))),
        "test_reb (ASan+UBSan+LSan)",
        Duration::from_secs(300),
    );
    assert!(!r.stderr.contains("Sanitizer"), "{}", r.text());
    let policy_exe = build(env, "test_policy.cpp", "test_policy_asan", Link::Sanitized);
    let r = run_test_program(
        sanitizer_env(Command::new(&policy_exe).args(policy_args(env))),
        "test_policy (ASan+UBSan+LSan)",
        Duration::from_secs(300),
    );
    assert!(!r.stderr.contains("Sanitizer"), "{}", r.text());
}

#[test]
fn cpp_wrapper_test_is_clean_under_asan_ubsan_and_lsan() {
    let _serial = serial();
    let env = env();
    let exe = build(env, "test_cpp.cpp", "test_cpp_asan", Link::Sanitized);
    let r = run_test_program(
        sanitizer_env(Command::new(&exe).args(cpp_args(env))),
        "test_cpp (ASan+UBSan+LSan)",
        Duration::from_secs(300),
    );
    assert!(!r.stderr.contains("Sanitizer"), "{}", r.text());
}

fn run_test_program_plain(cmd: &mut Command, name: &str) {
    let r = run(cmd, Duration::from_secs(120));
    assert!(r.ok, "{name} failed: {}", r.text());
}

fn valgrind(cmd_args: &[String], exe: &Path) -> Command {
    let mut cmd = Command::new("valgrind");
    cmd.args([
        "--error-exitcode=1",
        "--leak-check=full",
        "--errors-for-leak-kinds=definite,indirect",
        "--quiet",
    ])
    // Only Rust std's per-thread handle of the main thread, and one optimiser artefact in
    // tract (see the file).
    .arg(format!(
        "--suppressions={}",
        env().root.join("tests/c/valgrind.supp").display()
    ))
    .arg(exe)
    .args(cmd_args);
    cmd
}

#[test]
fn c_and_cpp_tests_are_clean_under_valgrind() {
    let _serial = serial();
    if !optional_tool("valgrind") {
        return;
    }
    let env = env();
    let canary = build(env, "leak_canary.c", "leak_canary", Link::Shared);
    let reb = env.path("reb.safetensors").display().to_string();
    let leaked = run(
        &mut valgrind(&[reb.clone(), "leak".into()], &canary),
        Duration::from_secs(300),
    );
    assert!(
        !leaked.ok && leaked.stderr.contains("definitely lost"),
        "valgrind did not catch a leaked fp_reb: {}",
        leaked.text()
    );
    let clean = run(&mut valgrind(&[reb], &canary), Duration::from_secs(300));
    assert!(clean.ok, "leak_canary under valgrind: {}", clean.text());

    let reb_exe = build(env, "test_reb.c", "test_reb", Link::Shared);
    let r = run_test_program(
        &mut valgrind(&reb_args(env), &reb_exe),
        "test_reb (valgrind)",
        Duration::from_secs(600),
    );
    assert!(!r.stderr.contains("=="), "valgrind reported: {}", r.text());
    let policy_exe = build(env, "test_policy.cpp", "test_policy", Link::Shared);
    let r = run_test_program(
        &mut valgrind(&policy_args(env), &policy_exe),
        "test_policy (valgrind)",
        Duration::from_secs(600),
    );
    assert!(!r.stderr.contains("=="), "valgrind reported: {}", r.text());
}

#[test]
fn cpp_wrapper_test_is_clean_under_valgrind() {
    let _serial = serial();
    if !optional_tool("valgrind") {
        return;
    }
    let env = env();
    let exe = build(env, "test_cpp.cpp", "test_cpp", Link::Shared);
    let r = run_test_program(
        &mut valgrind(&cpp_args(env), &exe),
        "test_cpp (valgrind)",
        Duration::from_secs(600),
    );
    assert!(!r.stderr.contains("=="), "valgrind reported: {}", r.text());
}

/// Splits pkg-config output into arguments.
fn words(s: &str) -> Vec<String> {
    s.split_whitespace().map(String::from).collect()
}

/// Installs the SDK (libraries as symlinks) into data/PREFIX; returns the prefix.
fn install_sdk(env: &Env, prefix: &str) -> PathBuf {
    let dir = env.path(prefix);
    let _ = std::fs::remove_dir_all(&dir);
    let profile = env
        .lib_dir
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    run_ok(
        Command::new("bash")
            .arg(env.root.join("scripts/install-c-sdk.sh"))
            .arg(&dir)
            .arg(&profile)
            .env("CARGO_TARGET_DIR", &env.target_dir)
            .env("FAILPATCH_INSTALL_SYMLINK", "1"),
        Duration::from_secs(120),
    );
    for f in [
        "include/failpatch.h",
        "include/failpatch.hpp",
        "lib/libfailpatch.so",
        "lib/libfailpatch.a",
        "lib/pkgconfig/failpatch.pc",
        "lib/cmake/failpatch/failpatchConfig.cmake",
        "lib/cmake/failpatch/failpatchConfigVersion.cmake",
    ] {
        assert!(dir.join(f).exists(), "install-c-sdk.sh did not install {f}");
    }
    dir
}

#[test]
fn pkg_config_files_give_working_flags() {
    let _serial = serial();
    if !optional_tool("pkg-config") {
        return;
    }
    let env = env();
    let pkg = |path: &Path, extra: &[String], what: &[&str]| -> String {
        run_ok(
            Command::new("pkg-config")
                .env("PKG_CONFIG_PATH", path)
                .args(extra)
                .args(what)
                .arg("failpatch"),
            Duration::from_secs(60),
        )
        .stdout
        .trim()
        .to_string()
    };
    let check_and_build = |name: &str, cflags: &str, libs: &str, rpath: Option<&Path>| {
        assert!(
            libs.split_whitespace().any(|w| w == "-lfailpatch"),
            "{libs}"
        );
        let include = cflags
            .split_whitespace()
            .find_map(|w| w.strip_prefix("-I"))
            .unwrap_or_else(|| panic!("no -I in {cflags:?}"));
        let header = Path::new(include).join("failpatch.h");
        assert_eq!(
            std::fs::read(&header).unwrap_or_default(),
            std::fs::read(env.root.join("include/failpatch.h")).unwrap(),
            "{} is not include/failpatch.h",
            header.display()
        );
        let exe = env.path(name);
        let mut cmd = Command::new(compiler(Lang::C));
        cmd.args(std_flags(Lang::C))
            .args(words(cflags))
            .arg(format!("-I{}", env.root.join("tests/c").display()));
        cmd.arg(env.root.join("tests/c/test_reb.c"))
            .arg("-o")
            .arg(&exe)
            .args(words(libs));
        if let Some(dir) = rpath {
            cmd.arg(format!("-Wl,-rpath,{}", dir.display()));
        }
        cmd.args(["-lpthread", "-lm"]);
        run_ok(&mut cmd, Duration::from_secs(300));
        run_test_program(
            Command::new(&exe).args(reb_args(env)),
            name,
            Duration::from_secs(120),
        );
    };

    // The in-tree file (relocatable through ${pcfiledir}), pointed at this profile.
    let tree = env.root.join("pkgconfig");
    let libdir = vec![format!(
        "--define-variable=libdir={}",
        env.lib_dir.display()
    )];
    assert_eq!(
        pkg(&tree, &[], &["--modversion"]),
        env!("CARGO_PKG_VERSION"),
        "pkgconfig/failpatch.pc has a stale Version"
    );
    let cflags = pkg(&tree, &libdir, &["--cflags"]);
    let libs = pkg(&tree, &libdir, &["--libs"]);
    assert!(
        libs.contains(&format!("-L{}", env.lib_dir.display())),
        "{libs}"
    );
    let all = pkg(&tree, &libdir, &["--cflags", "--libs"]);
    assert_eq!(words(&all).len(), words(&cflags).len() + words(&libs).len());
    check_and_build("test_reb_pkgconfig", &cflags, &libs, None);
    let private = pkg(&tree, &libdir, &["--static", "--libs"]);
    assert!(
        private.contains("-lpthread") && private.contains("-ldl"),
        "{private}"
    );

    // The installed file (scripts/install-c-sdk.sh).
    let prefix = install_sdk(env, "sdk-pkgconfig");
    let pc_dir = prefix.join("lib/pkgconfig");
    assert_eq!(
        pkg(&pc_dir, &[], &["--modversion"]),
        env!("CARGO_PKG_VERSION")
    );
    let cflags = pkg(&pc_dir, &[], &["--cflags"]);
    let libs = pkg(&pc_dir, &[], &["--libs"]);
    check_and_build(
        "test_reb_installed",
        &cflags,
        &libs,
        Some(&prefix.join("lib")),
    );
}

fn cmake_build(env: &Env, source: &Path, build: &str, defs: &[String]) -> PathBuf {
    let dir = env.path(build);
    let _ = std::fs::remove_dir_all(&dir);
    let mut configure = Command::new("cmake");
    configure
        .arg("-S")
        .arg(source)
        .arg("-B")
        .arg(&dir)
        .args(defs)
        .env_remove("FAILPATCH_ROOT")
        .env_remove("FAILPATCH_LIB_DIR");
    let r = run_ok(&mut configure, Duration::from_secs(300));
    assert!(
        r.stdout.contains("Found failpatch:"),
        "find_package(failpatch) did not report: {}",
        r.text()
    );
    let r = run_ok(
        Command::new("cmake")
            .arg("--build")
            .arg(&dir)
            .args(["--parallel", "2"]),
        Duration::from_secs(600),
    );
    eprintln!(
        "c_abi: cmake build of {} ({:.1} s)",
        source.display(),
        r.secs
    );
    dir
}

/// `deadline: misses=M holds=H errors=E` and `chunks N` of cpp_controller's report.
struct Report {
    misses: u64,
    holds: u64,
    errors: u64,
    chunks: u64,
    routes_lines: usize,
    worst_inference_ms: f64,
}

fn parse_report(out: &str) -> Report {
    let field = |line: &str, key: &str| -> u64 {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(key))
            .and_then(|v| v.trim_matches(',').parse().ok())
            .unwrap_or_else(|| panic!("no {key} in {line:?}"))
    };
    let deadline = out
        .lines()
        .find(|l| l.starts_with("deadline:"))
        .unwrap_or_else(|| panic!("no deadline line in:\n{out}"));
    let ticks = out
        .lines()
        .find(|l| l.starts_with("ticks "))
        .unwrap_or_else(|| panic!("no ticks line in:\n{out}"));
    let chunks = ticks
        .split(", ")
        .find_map(|p| p.strip_prefix("chunks "))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no chunks in {ticks:?}"));
    let worst_inference_ms = out
        .lines()
        .find_map(|l| l.strip_prefix("inference: worst "))
        .and_then(|l| l.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no worst inference in:\n{out}"));
    Report {
        worst_inference_ms,
        misses: field(deadline, "misses="),
        holds: field(deadline, "holds="),
        errors: field(deadline, "errors="),
        chunks,
        routes_lines: out.lines().filter(|l| l.contains(": routes [")).count(),
    }
}

#[test]
fn cmake_packages_build_the_example_and_the_c_tests() {
    let _serial = serial();
    if !optional_tool("cmake") {
        return;
    }
    let env = env();
    // The source tree: failpatch_DIR=cmake/, the library of this test's profile.
    let defs = vec![
        format!("-Dfailpatch_DIR={}", env.root.join("cmake").display()),
        format!("-DFAILPATCH_LIB_DIR={}", env.lib_dir.display()),
    ];
    let example = cmake_build(
        env,
        &env.root.join("examples/cpp_controller"),
        "cmake-example",
        &defs,
    );
    // The bf16 patch, and the REB's kernels printed from fp::Reb::info().
    let r = run_ok(
        Command::new(example.join("cpp_controller"))
            .arg(env.path("small"))
            .arg(env.path("reb_policy.safetensors"))
            .arg("1")
            .arg("--bf16"),
        Duration::from_secs(120),
    );
    let report = parse_report(&r.stdout);
    assert_eq!(report.errors, 0, "{}", r.text());
    assert!(
        report.chunks >= 2 && report.routes_lines >= 2,
        "{}",
        r.text()
    );
    assert!(
        r.stdout.lines().any(|l| l.starts_with("REB: ")
            && l.contains("kernels f32 ")
            && l.ends_with("patching in bf16")),
        "no REB/kernels line for --bf16: {}",
        r.text()
    );
    eprint!("{}", r.stdout);

    // The C tests through failpatch::failpatch and failpatch::failpatch_static.
    let tests = cmake_build(env, &env.root.join("tests/c"), "cmake-tests", &defs);
    for exe in ["test_reb", "test_reb_static"] {
        run_test_program(
            Command::new(tests.join(exe)).args(reb_args(env)),
            &format!("{exe} (CMake)"),
            Duration::from_secs(120),
        );
    }
    let _ = std::fs::remove_dir_all(&tests);

    // An install prefix found through CMAKE_PREFIX_PATH, with a version request.
    let prefix = install_sdk(env, "sdk-cmake");
    let example = cmake_build(
        env,
        &env.root.join("examples/cpp_controller"),
        "cmake-example-installed",
        &[format!("-DCMAKE_PREFIX_PATH={}", prefix.display())],
    );
    // --rt: the real-time placement, or a line saying why the OS refused it.
    let r = run_ok(
        Command::new(example.join("cpp_controller"))
            .arg(env.path("small"))
            .arg("-")
            .arg("0.5")
            .arg("--rt"),
        Duration::from_secs(120),
    );
    assert_eq!(parse_report(&r.stdout).errors, 0, "{}", r.text());
    assert!(
        r.stdout
            .lines()
            .any(|l| l.starts_with("rt: inference thread SCHED_FIFO")
                || l.starts_with("rt: refused")),
        "no rt line for --rt: {}",
        r.text()
    );
    // A wrong version is refused by failpatchConfigVersion.cmake.
    let probe = env.path("cmake-version-probe");
    std::fs::create_dir_all(&probe).unwrap();
    std::fs::write(
        probe.join("CMakeLists.txt"),
        "cmake_minimum_required(VERSION 3.16)\nproject(p LANGUAGES NONE)\n\
         find_package(failpatch 99.0 CONFIG REQUIRED)\n",
    )
    .unwrap();
    let refused = run(
        Command::new("cmake")
            .arg("-S")
            .arg(&probe)
            .arg("-B")
            .arg(probe.join("build"))
            .arg(format!(
                "-Dfailpatch_DIR={}",
                env.root.join("cmake").display()
            )),
        Duration::from_secs(120),
    );
    assert!(
        !refused.ok && refused.stderr.contains("99.0"),
        "find_package(failpatch 99.0) should fail: {}",
        refused.text()
    );
}

#[test]
fn cpp_controller_meets_its_deadlines_on_the_pi05_shaped_policy() {
    let _serial = serial();
    let env = env();
    // An optimised library: in the debug one, an inference of the pi0.5-shaped policy
    // whose steps take expert routes costs about the 200 ms lead (see the module doc).
    // Under an optimised profile (scripts/test.sh runs the `ci` profile) that is this
    // test's own; under `dev` it is the release library.
    let release = if env.lib_dir.file_name().is_some_and(|n| n == "debug") {
        let release = env.target_dir.join("release");
        cargo_build(&release, "failpatch", &["--lib"]);
        release
    } else {
        env.lib_dir.clone()
    };
    let lib = release.join("libfailpatch.so");
    assert!(
        lib.is_file(),
        "{} is missing: run `cargo build --release -p failpatch --lib`",
        lib.display()
    );
    cli_ok(env, &["export-test-policy"], &[], "pi05");
    cli_ok(
        env,
        &["init-reb", "--seed", "1"],
        &[],
        "reb1024.safetensors",
    );

    let exe = env.path("cpp_controller");
    let mut cmd = Command::new(compiler(Lang::Cxx));
    cmd.args([
        "-std=c++17",
        "-O2",
        "-Wall",
        "-Wextra",
        "-Werror",
        "-pedantic",
    ])
    .arg(format!("-I{}", env.root.join("include").display()));
    cmd.arg(env.root.join("examples/cpp_controller/main.cpp"))
        .arg("-o")
        .arg(&exe)
        .arg(format!("-L{}", release.display()))
        .arg(format!("-Wl,-rpath,{}", release.display()))
        .args(["-lfailpatch", "-lpthread"]);
    run_ok(&mut cmd, Duration::from_secs(300));

    // A lead of 20 ticks (400 ms) for an optimised inference of ~50 ms, while nothing else
    // of this test binary runs: a miss or a hold here is a controller bug, not load.
    // (Deadline behaviour under load is `failpatch bench --scenario controller`'s job.)
    let r = run_ok(
        Command::new(&exe)
            .arg(env.path("pi05"))
            .arg(env.path("reb1024.safetensors"))
            .arg("3")
            .arg("20"),
        Duration::from_secs(120),
    );
    eprint!("{}", r.stdout);
    let report = parse_report(&r.stdout);
    assert_eq!(report.errors, 0, "{}", r.text());
    assert!(report.chunks >= 3, "{}", r.text());
    assert_eq!(report.routes_lines as u64, report.chunks, "{}", r.text());
    assert_eq!(report.misses, 0, "deadline misses: {}", r.text());
    // The 50-step chunk is the buffer: the robot never has to hold an action.
    assert_eq!(report.holds, 0, "held actions: {}", r.text());
    eprintln!(
        "c_abi: cpp_controller: worst inference {:.1} ms of the 400 ms lead",
        report.worst_inference_ms
    );
    let _ = std::fs::remove_file(env.path("reb1024.safetensors"));
}

/// The CLI as a hard link (a copy where linking fails) in the data directory: a cargo
/// build elsewhere that replaces `target/<profile>/failpatch` while a test runs cannot
/// make a sidecar restart miss the binary or start a different build.
fn sidecar_binary(env: &Env) -> &'static Path {
    static BINARY: OnceLock<PathBuf> = OnceLock::new();
    BINARY.get_or_init(|| {
        let link = env.path("failpatch-sidecar");
        let _ = std::fs::remove_file(&link);
        if std::fs::hard_link(&env.cli, &link).is_err() {
            std::fs::copy(&env.cli, &link).expect("copy the failpatch CLI");
        }
        link
    })
}

/// A `failpatch sidecar` child process; killed (SIGKILL) when dropped.
struct SidecarProcess {
    child: Option<Child>,
}

impl SidecarProcess {
    /// Starts `failpatch sidecar --reb REB --service SERVICE --max-rows 50`, appending its
    /// stderr to `log`. Does not wait for it to serve (clients retry).
    fn start(env: &Env, service: &str, log: &Path) -> Self {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .expect("open the sidecar log");
        let child = Command::new(sidecar_binary(env))
            .arg("sidecar")
            .arg("--reb")
            .arg(env.path("reb.safetensors"))
            .args(["--service", service, "--max-rows", "50"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(log))
            .spawn()
            .expect("spawn failpatch sidecar");
        SidecarProcess { child: Some(child) }
    }

    /// SIGKILL, then reaps it.
    fn kill(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    /// SIGTERM (a clean shutdown that removes its iceoryx2 resources); SIGKILL after 20 s.
    fn stop(mut self) -> Option<ExitStatus> {
        let mut child = self.child.take()?;
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
        let began = Instant::now();
        while began.elapsed() < Duration::from_secs(20) {
            if let Ok(Some(status)) = child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        let _ = child.wait();
        None
    }
}

impl Drop for SidecarProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Service names unique to this run (pid) and `what`.
fn shm_services(what: &str) -> (String, String) {
    let base = format!("failpatch-c-abi-{}-{what}", std::process::id());
    (format!("{base}/patch"), format!("{base}/actions"))
}

/// Runs `tests/c/test_shm.cpp` built as `exe` against a sidecar this harness starts,
/// kills (SIGKILL) and restarts when the program asks ("fp-test: kill-sidecar" /
/// "fp-test: restart-sidecar" on its stdout, answered with "done" on its stdin).
fn run_shm_program(env: &Env, exe: &Path, name: &str, sanitized: bool, limit: Duration) -> Run {
    let tag = if sanitized { "asan" } else { "plain" };
    let (service, chunk_service) = shm_services(tag);
    let log = env.path(&format!("sidecar-{tag}.log"));
    let _ = std::fs::remove_file(&log);
    let mut sidecar = SidecarProcess::start(env, &service, &log);
    let mut cmd = Command::new(exe);
    cmd.arg(env.path("reb.safetensors"))
        .arg(&service)
        .arg(&chunk_service)
        .arg(env.path("small"))
        .arg(env.path("reb_policy.safetensors"))
        .arg(&env.data)
        .arg(sidecar_binary(env));
    if sanitized {
        sanitizer_env(&mut cmd);
    }
    let began = Instant::now();
    let mut child = cmd
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {cmd:?}: {e}"));
    let mut stdin = child.stdin.take().unwrap();
    let (lines_tx, lines) = mpsc::channel::<String>();
    let out = child.stdout.take().unwrap();
    let out_thread = std::thread::spawn(move || {
        for line in BufReader::new(out).lines() {
            let Ok(line) = line else { break };
            if lines_tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut err = child.stderr.take().unwrap();
    let err_thread = std::thread::spawn(move || {
        let mut bytes = Vec::new();
        let _ = err.read_to_end(&mut bytes);
        String::from_utf8_lossy(&bytes).into_owned()
    });
    let mut stdout = String::new();
    let mut requests = Vec::new();
    let mut timed_out = false;
    loop {
        let left = limit.saturating_sub(began.elapsed());
        let line = match lines.recv_timeout(left) {
            Ok(line) => line,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
            Err(mpsc::RecvTimeoutError::Timeout) => {
                timed_out = true;
                let _ = child.kill();
                break;
            }
        };
        stdout.push_str(&line);
        stdout.push('\n');
        let Some(request) = line.strip_prefix("fp-test: ") else {
            continue;
        };
        let t = Instant::now();
        match request {
            "kill-sidecar" => sidecar.kill(),
            "restart-sidecar" => sidecar = SidecarProcess::start(env, &service, &log),
            other => panic!("{name} asked for {other:?}"),
        }
        eprintln!(
            "c_abi: {name}: {request} after {:.1} s (took {:.0} ms)",
            began.elapsed().as_secs_f64(),
            t.elapsed().as_secs_f64() * 1e3
        );
        requests.push(request.to_string());
        // A program that died no longer reads: its exit status tells.
        let _ = stdin.write_all(b"done\n").and_then(|()| stdin.flush());
    }
    drop(stdin);
    let status = child.wait().expect("wait for the test program");
    let _ = out_thread.join();
    let run = Run {
        ok: status.success(),
        code: status.code(),
        stdout,
        stderr: err_thread.join().unwrap(),
        secs: began.elapsed().as_secs_f64(),
    };
    let stopped = sidecar.stop();
    let log_text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        !timed_out,
        "{name} did not finish within {limit:?}: {}\n--- sidecar log\n{log_text}",
        run.text()
    );
    assert!(
        run.ok && run.stdout.contains(" checks, 0 failures"),
        "{name} failed: {}\n--- sidecar log\n{log_text}",
        run.text()
    );
    assert_eq!(
        requests,
        ["kill-sidecar", "restart-sidecar"],
        "{name}: {}",
        run.text()
    );
    // A library writes nothing to its host's output unasked (iceoryx2 stays quiet).
    assert!(
        !run.stderr.contains("No config file was loaded"),
        "{name}: iceoryx2 wrote to the host's stderr: {}",
        run.text()
    );
    // The restarted sidecar shuts down cleanly on SIGTERM.
    assert!(
        stopped.is_some_and(|s| s.success()),
        "the restarted sidecar did not stop cleanly on SIGTERM ({stopped:?}):\n{log_text}"
    );
    eprintln!("c_abi: {name}: ok in {:.1} s", run.secs);
    eprint!("{}", run.stdout);
    run
}

#[test]
fn shm_cpp_test_passes_against_a_sidecar_that_is_killed_and_restarted() {
    let _serial = serial();
    let env = env();
    let exe = build(env, "test_shm.cpp", "test_shm", Link::Shared);
    run_shm_program(env, &exe, "test_shm", false, Duration::from_secs(300));
}

#[test]
fn shm_cpp_test_is_clean_under_asan_ubsan_and_lsan() {
    let _serial = serial();
    let env = env();
    let exe = build(env, "test_shm.cpp", "test_shm_asan", Link::Sanitized);
    let r = run_shm_program(
        env,
        &exe,
        "test_shm (ASan+UBSan+LSan)",
        true,
        Duration::from_secs(300),
    );
    assert!(!r.stderr.contains("Sanitizer"), "{}", r.text());
}

/// `fp_shm_client_patch` adds no heap allocation of its own, served or timed out (the
/// docs/contracts/real-time.md); called from Rust so that the counting allocator above
/// sees libfailpatch's allocations. iceoryx2 0.10 itself makes one per request: every
/// loan (`Client::loan_slice_uninit`) wraps the chunk's shared state in an `Rc`
/// (`ChunkMutSharedState::new`), so one allocation per call is the floor today.
#[test]
fn shm_client_patch_allocates_only_iceoryx2s_loan() {
    use failpatch::ffi::{
        fp_patch_info, fp_shm_client, fp_shm_client_free, fp_shm_client_open, fp_shm_client_patch,
        fp_status,
    };
    let _serial = serial();
    let env = env();
    let (service, _) = shm_services("alloc");
    let log = env.path("sidecar-alloc.log");
    let _ = std::fs::remove_file(&log);
    let mut sidecar = SidecarProcess::start(env, &service, &log);
    let name = std::ffi::CString::new(service.clone()).unwrap();
    let (rows, dim, a) = (8usize, 64usize, 6usize);
    let mut client: *mut fp_shm_client = std::ptr::null_mut();
    let began = Instant::now();
    loop {
        // SAFETY: valid NUL-terminated name and out pointer.
        let st = unsafe { fp_shm_client_open(name.as_ptr(), 50, dim, &mut client) };
        if st == fp_status::FP_STATUS_OK {
            break;
        }
        assert_eq!(st, fp_status::FP_STATUS_UNAVAILABLE);
        assert!(
            began.elapsed() < Duration::from_secs(60),
            "the sidecar did not come up: {}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let hidden: Vec<f32> = (0..rows * dim)
        .map(|i| ((i * 7) % 13) as f32 / 10.0 - 0.6)
        .collect();
    let mut action = vec![0.0f32; rows * a];
    let mut patched = vec![0.0f32; rows * dim];
    let mut info = fp_patch_info {
        route: 0,
        num_routes: 0,
        probs: [0.0; 16],
    };
    let mut patch = |deadline_ns: u64| -> fp_status {
        // SAFETY: every buffer holds the length passed with it.
        unsafe {
            fp_shm_client_patch(
                client,
                hidden.as_ptr(),
                rows,
                dim,
                deadline_ns,
                action.as_mut_ptr(),
                action.len(),
                patched.as_mut_ptr(),
                patched.len(),
                &mut info,
            )
        }
    };
    // Warm up (the sidecar may still be creating its server port).
    let mut served = 0;
    while served < 10 {
        match patch(200_000_000) {
            fp_status::FP_STATUS_OK => served += 1,
            fp_status::FP_STATUS_TIMEOUT => {}
            other => panic!("warm-up patch: {other:?}"),
        }
        assert!(began.elapsed() < Duration::from_secs(60), "never served");
    }
    let before = allocations();
    for _ in 0..200 {
        assert_eq!(patch(2_000_000_000), fp_status::FP_STATUS_OK);
    }
    let served_allocs = allocations() - before;

    sidecar.kill();
    assert_eq!(patch(50_000_000), fp_status::FP_STATUS_TIMEOUT);
    let before = allocations();
    for _ in 0..5 {
        assert_eq!(patch(50_000_000), fp_status::FP_STATUS_TIMEOUT);
    }
    let timeout_allocs = allocations() - before;
    // SAFETY: opened above, freed once.
    unsafe { fp_shm_client_free(client) };
    // A successor removes what the killed sidecar left in /dev/shm, then stops cleanly.
    let successor = SidecarProcess::start(env, &service, &log);
    std::thread::sleep(Duration::from_millis(500));
    let _ = successor.stop();
    eprintln!(
        "c_abi: fp_shm_client_patch: {served_allocs} allocations in 200 served calls, \
         {timeout_allocs} in 5 timeouts (iceoryx2's loan: 1 per call)"
    );
    // At most iceoryx2's one per request; a lower count (a newer iceoryx2) is welcome.
    assert!(
        served_allocs <= 200,
        "{served_allocs} allocations in 200 served calls: more than iceoryx2's loan"
    );
    assert!(
        timeout_allocs <= 5,
        "{timeout_allocs} allocations in 5 timed-out calls: more than iceoryx2's loan"
    );
}
