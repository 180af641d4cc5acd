//! Plugins (contract 5): one backend conformance suite run against tract, ort, the C
//! plugin (`examples/plugins/analytic_policy.c`, with and without a prefix) and the Rust
//! ort plugin (`plugins/ort-plugin`); and every bad plugin gets a clear error, never a
//! crash.
//!
//! The C plugin is compiled with gcc here. The Rust plugin is a cdylib that `cargo test`
//! does not build (and a nested `cargo build` would wait on the lock `cargo test` holds):
//! `scripts/test.sh` builds it first with `cargo build -p failpatch-ort-plugin`.

#[path = "common/bins.rs"]
mod bins;

use failpatch::backend::plugin::{self, PluginBackend, PluginLibrary};
use failpatch::backend::{BackendError, BackendKind, BackendSpec, PolicyBackend};
use failpatch::policy::{Chunk, Noise, Observation, Policy, PolicyError, PolicyExport, TensorData};
use failpatch_testkit::analytic::{self, analytic_config, write_analytic_policy, SplitMix, A};
use failpatch_testkit::{write_test_policy, TestPolicyOptions};
use safetensors::tensor::{Dtype, TensorView};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, OnceLock};

/// Agreement with the in-process (tract) result, absolute, on normalised actions and Z.
const TOLERANCE: f32 = 1e-4;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

// ---------------------------------------------------------------------------------------
// Building the plugins

/// Compiles `source` into a shared library with gcc.
fn gcc(source: &str, defines: &[&str], out: &Path) {
    analytic::gcc_plugin(&root(), source, defines, out)
}

/// The C plugins, compiled once per test process.
struct CPlugins {
    _dir: tempfile::TempDir,
    analytic: PathBuf,
    analytic_no_prefix: PathBuf,
    bad: PathBuf,
    no_entry: PathBuf,
    major: PathBuf,
    small: PathBuf,
    null_run_step: PathBuf,
    not_a_library: PathBuf,
}

fn c_plugins() -> &'static CPlugins {
    static PLUGINS: OnceLock<CPlugins> = OnceLock::new();
    PLUGINS.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let lib = |name: &str| dir.path().join(format!("lib{name}.so"));
        let analytic = "examples/plugins/analytic_policy.c";
        let bad = "examples/plugins/bad/bad_plugin.c";
        gcc(analytic, &[], &lib("analytic"));
        gcc(
            analytic,
            &["-DANALYTIC_NO_PREFIX"],
            &lib("analytic_no_prefix"),
        );
        gcc(bad, &[], &lib("bad"));
        gcc(bad, &["-DBAD_NO_ENTRY"], &lib("no_entry"));
        gcc(bad, &["-DBAD_MAJOR"], &lib("major"));
        gcc(bad, &["-DBAD_SMALL"], &lib("small"));
        gcc(bad, &["-DBAD_NULL_RUN_STEP"], &lib("null_run_step"));
        std::fs::write(lib("not_a_library"), "this is not an ELF file\n").unwrap();
        CPlugins {
            analytic: lib("analytic"),
            analytic_no_prefix: lib("analytic_no_prefix"),
            bad: lib("bad"),
            no_entry: lib("no_entry"),
            major: lib("major"),
            small: lib("small"),
            null_run_step: lib("null_run_step"),
            not_a_library: lib("not_a_library"),
            _dir: dir,
        }
    })
}

/// `target/<profile>/libfailpatch_ort_plugin.so` next to this test's `deps/` directory,
/// brought up to date once per test process with `cargo build -p failpatch-ort-plugin`
/// for this test's profile (scripts/test.sh builds it first, so that is normally a no-op).
fn ort_plugin() -> PathBuf {
    let dir = bins::profile_dir();
    bins::cargo_build_for(&dir, "failpatch-ort-plugin", &["--lib"]);
    let path = dir.join(format!(
        "{}failpatch_ort_plugin{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    ));
    assert!(
        path.is_file(),
        "{} is missing: build it with `cargo build -p failpatch-ort-plugin` (the tests' profile)",
        path.display()
    );
    path
}

// ---------------------------------------------------------------------------------------
/// The small generated pi0.5-shaped test policy (the shapes of tests/controller.rs).
fn write_small_test_policy(dir: &Path) {
    let options = TestPolicyOptions::small();
    write_test_policy(dir, &options).unwrap();
}

struct Policies {
    _dir: tempfile::TempDir,
    analytic: PathBuf,
    small: PathBuf,
}

fn policies() -> &'static Policies {
    static POLICIES: OnceLock<Policies> = OnceLock::new();
    POLICIES.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let analytic = dir.path().join("analytic");
        let small = dir.path().join("small");
        write_analytic_policy(&analytic);
        write_small_test_policy(&small);
        Policies {
            analytic,
            small,
            _dir: dir,
        }
    })
}

/// A deterministic observation for the manifest's inputs.
fn observation(export: &PolicyExport) -> Observation {
    let tensors = export
        .manifest
        .observation
        .iter()
        .map(|spec| {
            let n = spec.len();
            let data = match spec.dtype {
                failpatch::policy::ElemType::F32 => TensorData::F32(
                    (0..n)
                        .map(|i| ((i * 7 % 17) as f32 - 8.0) / 8.0 + 0.05)
                        .collect(),
                ),
                failpatch::policy::ElemType::F16 => TensorData::F16(vec![0; n]),
                failpatch::policy::ElemType::I64 => {
                    TensorData::I64((0..n).map(|i| (i as i64 * 7) % 256).collect())
                }
                failpatch::policy::ElemType::I32 => {
                    TensorData::I32((0..n).map(|i| (i as i32 * 7) % 256).collect())
                }
                failpatch::policy::ElemType::Bool => {
                    TensorData::Bool((0..n).map(|i| i + 1 < n || n == 1).collect())
                }
            };
            failpatch::policy::InputTensor {
                name: spec.name.clone(),
                shape: spec.shape.clone(),
                data,
            }
        })
        .collect();
    Observation { tensors }
}

fn noise(export: &PolicyExport) -> Vec<f32> {
    let mut rng = SplitMix(42);
    (0..export.spec.horizon * export.spec.action_dim)
        .map(|_| rng.draw() * 3.0)
        .collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

// ---------------------------------------------------------------------------------------
// The conformance suite

type Factory<'a> = &'a dyn Fn(&BackendSpec) -> Result<Box<dyn PolicyBackend>, BackendError>;

/// What the in-process tract backend gives on `dir`: the chunk and Z of one step.
struct Reference {
    chunk: Chunk,
    hidden: Vec<f32>,
}

const STEP_T: f32 = 0.75;

fn one_step(backend: &mut dyn PolicyBackend, export: &PolicyExport) -> Vec<f32> {
    let obs = observation(export);
    let x = noise(export);
    let mut hidden = vec![0.0; export.spec.horizon * export.spec.hidden_dim];
    backend.run_prefix(&obs).unwrap();
    backend.run_step(&obs, &x, STEP_T, &mut hidden).unwrap();
    hidden
}

fn reference(dir: &Path) -> Reference {
    let export = PolicyExport::load(dir).unwrap();
    let mut tract = failpatch::backend::tract::TractBackend::new(&export.spec).unwrap();
    let hidden = one_step(&mut tract, &export);
    let mut policy = Policy::load(dir, BackendKind::Tract).unwrap();
    let chunk = policy
        .infer(&observation(&export), Noise::Given(&noise(&export)), None)
        .unwrap();
    Reference { chunk, hidden }
}

/// Runs the suite on the backend `make` creates for the policy in `dir`.
fn conformance(label: &str, dir: &Path, make: Factory<'_>, reference: &Reference) {
    let export = PolicyExport::load(dir).unwrap();
    let m = export.manifest.clone();
    let (h, a, d) = (m.horizon, m.action_dim, m.hidden_dim);
    let obs = observation(&export);
    let x = noise(&export);

    // Shapes and values of one step, and determinism of the raw step.
    let mut backend = make(&export.spec).unwrap_or_else(|e| panic!("{label}: create: {e}"));
    assert!(!backend.name().is_empty(), "{label}: a name");
    let z = one_step(backend.as_mut(), &export);
    assert_eq!(z.len(), h * d, "{label}: Z is H * d");
    assert!(z.iter().all(|v| v.is_finite()), "{label}: finite Z");
    let again = one_step(backend.as_mut(), &export);
    assert_eq!(z, again, "{label}: the same step twice gives the same Z");
    let e = max_diff(&z, &reference.hidden);
    assert!(e <= TOLERANCE, "{label}: Z differs from tract by {e:e}");

    // A whole chunk through the flow loop: shapes, determinism, agreement.
    let mut policy = Policy::with_backend(export.clone(), backend);
    let chunk = policy
        .infer(&obs, Noise::Given(&x), None)
        .unwrap_or_else(|e| panic!("{label}: infer: {e}"));
    assert_eq!(chunk.actions_normalized.len(), h * a, "{label}: [H, A]");
    assert_eq!(chunk.robot_dims, m.robot_action_dims.len(), "{label}");
    assert_eq!(chunk.actions.len(), h * chunk.robot_dims, "{label}");
    assert_eq!(chunk.routes, vec![0; m.num_steps], "{label}: routes");
    assert_eq!(chunk.timings.steps.len(), m.num_steps, "{label}");
    let second = policy.infer(&obs, Noise::Given(&x), None).unwrap();
    assert_eq!(
        chunk.actions_normalized, second.actions_normalized,
        "{label}: same noise, same chunk"
    );
    let fresh = Policy::with_backend(export.clone(), make(&export.spec).unwrap())
        .infer(&obs, Noise::Given(&x), None)
        .unwrap();
    assert_eq!(
        chunk.actions_normalized, fresh.actions_normalized,
        "{label}: a fresh backend gives the same chunk"
    );
    for (name, got, want) in [
        (
            "actions_normalized",
            &chunk.actions_normalized,
            &reference.chunk.actions_normalized,
        ),
        ("actions", &chunk.actions, &reference.chunk.actions),
    ] {
        let e = max_diff(got, want);
        assert!(
            e <= TOLERANCE,
            "{label}: {name} differs from tract by {e:e}"
        );
    }

    // Error paths: a wrong observation and a wrong x_t are errors, not crashes.
    let mut backend = make(&export.spec).unwrap();
    let empty = Observation::default();
    let mut hidden = vec![0.0; h * d];
    let wrong = backend
        .run_prefix(&empty)
        .and_then(|()| backend.run_step(&empty, &x, 1.0, &mut hidden));
    let e = wrong.expect_err(&format!("{label}: an empty observation is an error"));
    assert!(e.to_string().contains("missing"), "{label}: {e}");
    backend.run_prefix(&obs).unwrap();
    let e = backend
        .run_step(&obs, &x[1..], 1.0, &mut hidden)
        .expect_err(&format!("{label}: a short x_t is an error"));
    assert!(e.to_string().contains("x_t"), "{label}: {e}");
    // The backend still works after the errors.
    backend.run_step(&obs, &x, STEP_T, &mut hidden).unwrap();
    assert!(max_diff(&hidden, &reference.hidden) <= TOLERANCE, "{label}");
}

fn tract(spec: &BackendSpec) -> Result<Box<dyn PolicyBackend>, BackendError> {
    failpatch::backend::create(BackendKind::Tract, spec)
}

fn ort(spec: &BackendSpec) -> Result<Box<dyn PolicyBackend>, BackendError> {
    failpatch::backend::create(BackendKind::Ort, spec)
}

fn boxed(b: Result<PluginBackend, BackendError>) -> Result<Box<dyn PolicyBackend>, BackendError> {
    b.map(|b| Box::new(b) as Box<dyn PolicyBackend>)
}

#[test]
fn every_backend_passes_the_suite_on_the_analytic_policy() {
    let dir = &policies().analytic;
    let reference = reference(dir);
    let c = c_plugins();
    conformance("tract", dir, &tract, &reference);
    if cfg!(feature = "ort") {
        conformance("ort", dir, &ort, &reference);
    }
    conformance(
        "C plugin",
        dir,
        &|spec| boxed(plugin::load(spec, &c.analytic, &analytic_config())),
        &reference,
    );
    conformance(
        "C plugin without prefix",
        dir,
        &|spec| {
            boxed(plugin::load(
                spec,
                &c.analytic_no_prefix,
                &analytic_config(),
            ))
        },
        &reference,
    );
    if cfg!(feature = "ort") {
        let path = ort_plugin();
        let config = dir.to_str().unwrap().to_string();
        conformance(
            "Rust ort plugin",
            dir,
            &|spec| boxed(plugin::load(spec, &path, &config)),
            &reference,
        );
    }
}

#[test]
fn every_backend_passes_the_suite_on_the_generated_test_policy() {
    let dir = &policies().small;
    let reference = reference(dir);
    conformance("tract", dir, &tract, &reference);
    if cfg!(feature = "ort") {
        conformance("ort", dir, &ort, &reference);
        let path = ort_plugin();
        let config = dir.to_str().unwrap().to_string();
        conformance(
            "Rust ort plugin",
            dir,
            &|spec| boxed(plugin::load(spec, &path, &config)),
            &reference,
        );
        // The plugin gives what the built-in ort backend gives, to the last bit.
        let export = PolicyExport::load(dir).unwrap();
        let (obs, x) = (observation(&export), noise(&export));
        let builtin = Policy::load(dir, BackendKind::Ort)
            .unwrap()
            .infer(&obs, Noise::Given(&x), None)
            .unwrap();
        let backend = plugin::load(&export.spec, &path, &config).unwrap();
        let plugged = Policy::with_backend(export, Box::new(backend))
            .infer(&obs, Noise::Given(&x), None)
            .unwrap();
        assert_eq!(plugged.actions, builtin.actions);
        assert_eq!(plugged.actions_normalized, builtin.actions_normalized);
    }
}

#[test]
fn the_rust_plugin_reports_the_policy_errors_of_its_config() {
    if !cfg!(feature = "ort") {
        return;
    }
    let export = PolicyExport::load(&policies().small).unwrap();
    let path = ort_plugin();
    let e = plugin::load(&export.spec, &path, "/nonexistent/policy").unwrap_err();
    let text = e.to_string();
    assert!(
        text.contains("create failed") && text.contains("/nonexistent/policy"),
        "{text}"
    );
}

// ---------------------------------------------------------------------------------------
// Bad plugins

fn analytic_spec() -> BackendSpec {
    PolicyExport::load(&policies().analytic).unwrap().spec
}

fn load_error(path: &Path, config: &str) -> String {
    match plugin::load(&analytic_spec(), path, config) {
        Ok(_) => panic!("{} ({config}) loaded", path.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_has(text: &str, parts: &[&str]) {
    for part in parts {
        assert!(text.contains(part), "`{part}` not in: {text}");
    }
}

#[test]
fn bad_libraries_are_refused_with_a_clear_error() {
    let c = c_plugins();
    let missing = c.analytic.with_file_name("libmissing.so");
    let small_size = format!(
        "struct_size is {} bytes",
        std::mem::size_of::<failpatch_plugin_abi::fp_plugin_entry_header>()
    );
    let v1_size = format!(
        "smaller than the {} bytes of a v1 entry",
        failpatch_plugin_abi::FP_PLUGIN_ENTRY_V1_SIZE
    );
    let cases: [(&Path, &[&str]); 6] = [
        (&missing, &["libmissing.so", "no such plugin file"]),
        (
            &c.not_a_library,
            &["libnot_a_library.so", "not a loadable shared library"],
        ),
        (
            &c.no_entry,
            &["libno_entry.so", "exports no `fp_plugin_entry_v1`"],
        ),
        (
            &c.major,
            &[
                "libmajor.so",
                "plugin ABI version 2.0",
                "this host implements 1.0",
            ],
        ),
        (&c.small, &["libsmall.so", &small_size, &v1_size]),
        (
            &c.null_run_step,
            &[
                "libnull_run_step.so",
                "required function `run_step` is NULL",
            ],
        ),
    ];
    for (path, parts) in cases {
        assert_has(&load_error(path, "ok"), parts);
    }
}

#[test]
fn a_failing_plugin_gets_its_message_propagated() {
    let c = c_plugins();
    assert_has(
        &load_error(&c.bad, "fail-create"),
        &[
            "`bad` create failed (status 3)",
            "deliberate create failure: config `fail-create`",
        ],
    );
    assert_has(
        &load_error(&c.bad, "dims"),
        &[
            "`bad` produces horizon 9, action_dim 6, hidden_dim 64",
            "manifest has 8, 6, 64",
        ],
    );
    assert_has(
        &load_error(&c.analytic, "seed=1;horizon=8"),
        &["`analytic-c` create failed", "config needs action_dim"],
    );
    assert_has(
        &load_error(&c.analytic, "seed=1;horizon=8;action_dim=6;hidden_dim=32"),
        &["hidden_dim 32", "manifest has 8, 6, 64"],
    );

    let export = PolicyExport::load(&policies().analytic).unwrap();
    let obs = observation(&export);
    let x = noise(&export);
    let run = |config: &str| -> PolicyError {
        let backend = plugin::load(&export.spec, &c.bad, config).unwrap();
        Policy::with_backend(export.clone(), Box::new(backend))
            .infer(&obs, Noise::Given(&x), None)
            .unwrap_err()
    };
    let e = run("fail-step");
    assert!(
        matches!(e, PolicyError::Backend(BackendError::Run { .. })),
        "{e:?}"
    );
    assert_has(
        &e.to_string(),
        &[
            "`bad` run_step failed (status 7)",
            "deliberate step failure at t=1.00",
        ],
    );
    // A message without a NUL that fills the buffer is cut at the buffer's end.
    let e = run("unterminated").to_string();
    let xs = e.len() - e.trim_end_matches('x').len();
    assert_eq!(xs, 1023, "{e}");
    // Success with half of hidden_out unwritten is caught.
    let e = run("short");
    assert!(
        matches!(e, PolicyError::Backend(BackendError::Output { .. })),
        "{e:?}"
    );
    assert_has(
        &e.to_string(),
        &[
            "hidden_out",
            "non-finite value at index 256 (unwritten or NaN)",
        ],
    );
    // The well-behaved mode of the same library works.
    let backend = plugin::load(&export.spec, &c.bad, "ok").unwrap();
    let chunk = Policy::with_backend(export.clone(), Box::new(backend))
        .infer(&obs, Noise::Given(&x), None)
        .unwrap();
    // Z = 0, so v = b_v at every step and the flow moves x by -b_v in all.
    let bias = &export.projection.bias;
    let expected: Vec<f32> = x.iter().enumerate().map(|(i, v)| v - bias[i % A]).collect();
    assert!(max_diff(&chunk.actions_normalized, &expected) <= 1e-5);
}

#[test]
fn the_library_lives_as_long_as_its_instances() {
    let c = c_plugins();
    let spec = analytic_spec();
    let library = PluginLibrary::open(&c.analytic).unwrap();
    assert_eq!(library.name(), "analytic-c");
    assert!(library.has_prefix());
    assert_eq!(library.abi_minor(), 0);
    let first = PluginBackend::new(Arc::clone(&library), &spec, &analytic_config()).unwrap();
    let second = PluginBackend::new(Arc::clone(&library), &spec, &analytic_config()).unwrap();
    assert_eq!(Arc::strong_count(&library), 3);
    drop(library);
    drop(first);
    // The library is still loaded for `second`, which runs on another thread.
    let export = PolicyExport::load(&policies().analytic).unwrap();
    let expected = {
        let mut tract = failpatch::backend::tract::TractBackend::new(&export.spec).unwrap();
        one_step(&mut tract, &export)
    };
    let got = std::thread::spawn(move || {
        let mut second = second;
        one_step(&mut second, &export)
    })
    .join()
    .unwrap();
    assert!(max_diff(&got, &expected) <= TOLERANCE);
    assert!(!PluginLibrary::open(&c.analytic_no_prefix)
        .unwrap()
        .has_prefix());
}

#[test]
fn plugin_locations_split_at_the_first_question_mark() {
    assert_eq!(
        plugin::split_location("/x/libp.so?seed=1;h=2"),
        (PathBuf::from("/x/libp.so"), "seed=1;h=2".to_string())
    );
    assert_eq!(
        plugin::split_location("libp.so"),
        (PathBuf::from("libp.so"), String::new())
    );
    assert_eq!(
        plugin::split_location("p.so?a?b"),
        (PathBuf::from("p.so"), "a?b".to_string())
    );
}

/// Writes an observation as safetensors (the `--obs` file of `failpatch run`).
fn write_observation(path: &Path, obs: &Observation) {
    let encoded: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = obs
        .tensors
        .iter()
        .map(|t| {
            let (dtype, bytes): (Dtype, Vec<u8>) = match &t.data {
                TensorData::F32(v) => {
                    (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                TensorData::F16(v) => {
                    (Dtype::F16, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                TensorData::I64(v) => {
                    (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                TensorData::I32(v) => {
                    (Dtype::I32, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                TensorData::Bool(v) => (Dtype::BOOL, v.iter().map(|&b| b as u8).collect()),
            };
            (t.name.clone(), dtype, t.shape.clone(), bytes)
        })
        .collect();
    let views: Vec<(&str, TensorView<'_>)> = encoded
        .iter()
        .map(|(n, d, s, b)| (n.as_str(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize_to_file(views, None, path).unwrap();
}

fn cli_actions(policy: &Path, obs: &Path, backend: &str, out: &Path) -> Vec<f32> {
    let o = Command::new(bins::failpatch_cli())
        .args(["run", "--seed", "7", "--backend", backend, "--policy"])
        .arg(policy)
        .arg("--obs")
        .arg(obs)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{backend}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    failpatch::tensor_file::read_f32(out, "actions")
        .unwrap()
        .values
}

/// `failpatch run --backend plugin:PATH?config` gives the built-in backends' chunk.
#[test]
fn cli_run_with_a_plugin_backend_matches_the_built_in_backends() {
    let dir = tempfile::tempdir().unwrap();
    let p = policies();
    for (policy, plugin, builtin) in [
        (
            &p.small,
            format!("plugin:{}?{}", ort_plugin().display(), p.small.display()),
            "ort",
        ),
        (
            &p.analytic,
            format!(
                "plugin:{}?{}",
                c_plugins().analytic.display(),
                analytic_config()
            ),
            "tract",
        ),
    ] {
        let export = PolicyExport::load(policy).unwrap();
        let obs = dir.path().join("obs.safetensors");
        write_observation(&obs, &observation(&export));
        let ours = cli_actions(
            policy,
            &obs,
            &plugin,
            &dir.path().join("plugin.safetensors"),
        );
        let theirs = cli_actions(
            policy,
            &obs,
            builtin,
            &dir.path().join("builtin.safetensors"),
        );
        assert_eq!(ours.len(), theirs.len());
        let diff = max_diff(&ours, &theirs);
        assert!(
            diff <= TOLERANCE,
            "{plugin} vs {builtin}: max difference {diff}"
        );
    }
    let o = Command::new(bins::failpatch_cli())
        .args([
            "run",
            "--backend",
            "plugin:/nonexistent/libnothing.so",
            "--policy",
        ])
        .arg(&p.small)
        .arg("--obs")
        .arg(dir.path().join("obs.safetensors"))
        .arg("--out")
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.lines().count() == 1
            && err.contains("/nonexistent/libnothing.so"),
        "{err}"
    );
}
