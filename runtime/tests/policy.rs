//! The frozen policy and flow loop against the independent Python reference
//! (onnxruntime + numpy REB + Euler loop, tests/reference/policy_reference.py), for both
//! backends, on split, ordinary (Gemm and MatMul+Add, named and found hidden tensor),
//! no-prefix and other-shaped policies, with and without a REB, through the Rust API and
//! the C ABI (one body, common/surface.rs); and every malformed policy directory gets a
//! typed error.

#[path = "common/bins.rs"]
mod bins;

#[path = "../../tests/common/mod.rs"]
mod common;
#[path = "common/surface.rs"]
mod surface;

use common::{read, reference_script, rel_err};
use failpatch::backend::BackendKind;
use failpatch::policy::{Noise, Observation, Policy, PolicyError};
use failpatch::{Patcher, Reb};
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use surface::{CAbi, RustApi, Surface};

/// Actions within 1e-4 of the reference (contract: relative error on actions).
const TOLERANCE: f64 = 1e-4;

fn goldens() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        reference_script(
            "policy_reference.py",
            &["goldens", "--out", dir.path().to_str().unwrap()],
        );
        dir
    })
    .path()
}

fn backends() -> Vec<BackendKind> {
    if cfg!(feature = "ort") {
        vec![BackendKind::Tract, BackendKind::Ort]
    } else {
        vec![BackendKind::Tract]
    }
}

struct Case {
    name: String,
    policy: PathBuf,
    obs: PathBuf,
    noise: PathBuf,
    reb: Option<PathBuf>,
    expected: PathBuf,
}

fn cases() -> Vec<Case> {
    let dir = goldens();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let list = json.as_array().unwrap();
    assert!(list.len() >= 15, "expected the full golden set");
    list.iter()
        .map(|c| Case {
            name: c["name"].as_str().unwrap().to_string(),
            policy: dir.join(c["policy"].as_str().unwrap()),
            obs: dir.join(c["obs"].as_str().unwrap()),
            noise: dir.join(c["noise"].as_str().unwrap()),
            reb: c["reb"].as_str().map(|r| dir.join(r)),
            expected: dir.join(c["expected"].as_str().unwrap()),
        })
        .collect()
}

/// The reference cases through one surface on every backend (one body for the Rust API
/// and the C ABI).
fn reference_cases_through(surface: &dyn Surface) {
    for backend in backends() {
        for case in cases() {
            let what = format!("{} on {} ({})", backend.name(), case.name, surface.name());
            let manifest = failpatch::policy::Manifest::load(&case.policy).unwrap();
            let obs = Observation::load(&case.obs, &manifest.observation).unwrap();
            let noise = failpatch::tensor_file::read_f32(&case.noise, "noise").unwrap();
            let chunk = surface
                .infer(
                    &case.policy,
                    backend,
                    case.reb.as_deref(),
                    &obs,
                    &noise.values,
                )
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            let routes: Vec<f64> = chunk.routes.iter().map(|&r| r as f64).collect();
            assert_eq!(
                routes,
                read(&case.expected, "routes").data,
                "{what}: routes"
            );
            let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
            let want = read(&case.expected, "actions");
            let e = rel_err(&f64s(&chunk.actions), &want.data);
            assert!(e <= TOLERANCE, "{what}: actions relative error {e:e}");
        }
    }
}

#[test]
fn both_backends_reproduce_the_onnxruntime_reference() {
    // The external-data case keeps its large weights outside the graphs (the backends read
    // them: tract from the directory, ONNX Runtime from memory); only the projection's
    // tensors are read in for the cut.
    let ext = cases()
        .into_iter()
        .find(|c| c.name.contains("external"))
        .expect("external case");
    let export = failpatch::policy::PolicyExport::load(&ext.policy).unwrap();
    assert_eq!(export.spec.step.external_data, ["step.onnx.data"]);
    assert_eq!(
        export.spec.prefix.as_ref().unwrap().external_data,
        ["prefix.onnx.data"]
    );
    reference_cases_through(&RustApi {
        kernel: failpatch::kernels::Kernel::detect(),
    });
    // What only the Rust API shows: normalised actions, probabilities, timings.
    for backend in backends() {
        for case in cases() {
            let what = format!("{} on {}", backend.name(), case.name);
            let mut policy =
                Policy::load(&case.policy, backend).unwrap_or_else(|e| panic!("{what}: {e}"));
            let m = policy.manifest().clone();
            let obs = Observation::load(&case.obs, &m.observation).unwrap();
            let noise = failpatch::tensor_file::read_f32(&case.noise, "noise").unwrap();
            let mut patcher = case
                .reb
                .as_ref()
                .map(|r| Patcher::new(Arc::new(Reb::load(r).unwrap()), m.horizon).unwrap());
            let chunk = policy
                .infer(&obs, Noise::Given(&noise.values), patcher.as_mut())
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
            let want = read(&case.expected, "actions_normalized");
            let e = rel_err(&f64s(&chunk.actions_normalized), &want.data);
            assert!(
                e <= TOLERANCE,
                "{what}: actions_normalized relative error {e:e}"
            );
            assert_eq!(chunk.timings.steps.len(), m.num_steps);
            if case.reb.is_some() {
                assert_eq!(chunk.probs.len(), m.num_steps);
                let want = read(&case.expected, "probs").data;
                let got: Vec<f64> = chunk
                    .probs
                    .iter()
                    .flat_map(|p| p[..chunk.num_routes].iter().map(|&x| x as f64))
                    .collect();
                assert!(rel_err(&got, &want) <= TOLERANCE, "{what}: probs");
            }
        }
    }
}

#[test]
fn the_c_abi_reproduces_the_onnxruntime_reference() {
    reference_cases_through(&CAbi);
}

#[test]
fn the_base_policy_is_reproducible_and_a_seed_gives_fixed_noise() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "small1_base")
        .unwrap();
    let mut policy = Policy::load(&case.policy, BackendKind::Tract).unwrap();
    let obs = Observation::load(&case.obs, &policy.manifest().observation.clone()).unwrap();
    let a = policy.infer(&obs, Noise::Seed(5), None).unwrap();
    let b = policy.infer(&obs, Noise::Seed(5), None).unwrap();
    let c = policy.infer(&obs, Noise::Seed(6), None).unwrap();
    assert_eq!(a.actions, b.actions);
    assert_ne!(a.actions, c.actions);
    assert!(a.routes.iter().all(|&r| r == 0));
}

/// A copy of a golden policy directory to break.
fn broken_copy(variant: &str) -> (tempfile::TempDir, PathBuf) {
    let src = goldens().join("policies").join(variant);
    let dir = tempfile::tempdir().unwrap();
    let dst = dir.path().join(variant);
    std::fs::create_dir_all(&dst).unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dst.join(entry.file_name())).unwrap();
    }
    (dir, dst)
}

fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>)) {
    let path = dir.join("policy.json");
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(json.as_object_mut().unwrap());
    std::fs::write(path, serde_json::to_string_pretty(&json).unwrap()).unwrap();
}

/// An edit of policy.json's top-level object.
type ManifestEdit = dyn Fn(&mut serde_json::Map<String, serde_json::Value>);

fn load_err(dir: &Path) -> PolicyError {
    Policy::load(dir, BackendKind::Tract).expect_err("the policy must be rejected")
}

#[test]
fn malformed_policy_directories_get_typed_errors() {
    let small = "small1";
    // No manifest at all.
    let (_t, dir) = broken_copy(small);
    std::fs::remove_file(dir.join("policy.json")).unwrap();
    let e = load_err(&dir);
    assert!(e.to_string().contains("policy.json"), "{e}");

    // Each required key, removed.
    for key in [
        "format",
        "version",
        "horizon",
        "action_dim",
        "hidden_dim",
        "num_steps",
        "n_exec",
        "prefix",
        "step",
        "observation",
        "norm",
        "robot_action_dims",
    ] {
        let (_t, dir) = broken_copy(small);
        edit_manifest(&dir, |m| {
            m.remove(key);
        });
        let e = load_err(&dir);
        assert!(
            matches!(&e, PolicyError::Manifest(failpatch::policy::ManifestError::MissingKey { key: k }) if k == key),
            "{key}: {e}"
        );
    }
    let cases: Vec<(&str, Box<ManifestEdit>, &str)> = vec![
        (
            "format",
            Box::new(|m| {
                m.insert("format".into(), "onnx".into());
            }),
            "`format` is invalid",
        ),
        (
            "version",
            Box::new(|m| {
                m.insert("version".into(), 3.into());
            }),
            "versions 1 and 2",
        ),
        (
            "horizon",
            Box::new(|m| {
                m.insert("horizon".into(), (-3).into());
            }),
            "`horizon` is invalid",
        ),
        (
            "robot dims",
            Box::new(|m| {
                m.insert("robot_action_dims".into(), serde_json::json!([0, 99]));
            }),
            "column 99",
        ),
        (
            "norm",
            Box::new(|m| {
                m.insert(
                    "norm".into(),
                    serde_json::json!({"q01": [0.0], "q99": [1.0, 2.0]}),
                );
            }),
            "same length",
        ),
        (
            "dtype",
            Box::new(|m| {
                m["observation"]["lang_tokens"]["dtype"] = "u8".into();
            }),
            "observation.lang_tokens.dtype",
        ),
        (
            "hidden",
            Box::new(|m| {
                m.insert("hidden_output".into(), "no_such_tensor".into());
            }),
            "no_such_tensor",
        ),
        (
            "unfed",
            Box::new(|m| {
                let obs = m["observation"].as_object_mut().unwrap();
                let v = obs.remove("lang_mask").unwrap();
                obs.insert("language_mask".into(), v);
            }),
            "lang_mask",
        ),
        (
            "obs shape",
            Box::new(|m| {
                m["observation"]["lang_tokens"]["shape"] = serde_json::json!([1, 7]);
            }),
            "lang_tokens",
        ),
        (
            "horizon mismatch",
            Box::new(|m| {
                m.insert("horizon".into(), 9.into());
                m.insert("n_exec".into(), 4.into());
            }),
            "x_t",
        ),
        (
            "step file",
            Box::new(|m| {
                m.insert("step".into(), "missing.onnx".into());
            }),
            "missing.onnx",
        ),
    ];
    for (what, edit, needle) in cases {
        let (_t, dir) = broken_copy(small);
        edit_manifest(&dir, edit);
        let e = load_err(&dir);
        assert!(e.to_string().contains(needle), "{what}: {e}");
    }

    // Corrupt and truncated ONNX files, a broken action_proj.
    let (_t, dir) = broken_copy(small);
    std::fs::write(
        dir.join("step.onnx"),
        b"\x08\x01garbage that is not protobuf \xff\xff\xff",
    )
    .unwrap();
    let e = load_err(&dir);
    assert!(
        e.to_string().contains("step.onnx") && e.to_string().contains("not a valid ONNX model"),
        "{e}"
    );
    let (_t, dir) = broken_copy(small);
    let bytes = std::fs::read(dir.join("prefix.onnx")).unwrap();
    std::fs::write(dir.join("prefix.onnx"), &bytes[..bytes.len() / 2]).unwrap();
    let e = load_err(&dir);
    assert!(e.to_string().contains("prefix.onnx"), "{e}");
    let (_t, dir) = broken_copy(small);
    std::fs::write(dir.join("action_proj.safetensors"), b"nope").unwrap();
    let e = load_err(&dir);
    assert!(matches!(e, PolicyError::ActionProj { .. }), "{e}");

    // An ordinary export whose final projection cannot be found.
    let (_t, dir) = broken_copy("small2_gemm_omitted");
    edit_manifest(&dir, |m| {
        m.insert("hidden_dim".into(), 95.into());
    });
    let e = load_err(&dir);
    assert!(e.to_string().contains("no final MatMul/Gemm"), "{e}");
}

#[test]
fn bad_observations_noise_and_rebs_are_rejected() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "small1_base")
        .unwrap();
    let mut policy = Policy::load(&case.policy, BackendKind::Tract).unwrap();
    let m = policy.manifest().clone();
    let obs = Observation::load(&case.obs, &m.observation).unwrap();
    let mut nan = obs.clone();
    if let failpatch::policy::TensorData::F32(v) = &mut nan
        .tensors
        .iter_mut()
        .find(|t| t.name == "image_0")
        .unwrap()
        .data
    {
        v[3] = f32::NAN;
    }
    assert!(matches!(
        policy.infer(&nan, Noise::Seed(0), None),
        Err(PolicyError::Observation(_))
    ));
    let mut missing = obs.clone();
    missing.tensors.retain(|t| t.name != "lang_tokens");
    assert!(matches!(
        policy.infer(&missing, Noise::Seed(0), None),
        Err(PolicyError::Observation(_))
    ));
    assert!(matches!(
        policy.infer(&obs, Noise::Given(&[0.0; 3]), None),
        Err(PolicyError::Noise { .. })
    ));
    let wrong = failpatch::reb::InitOptions {
        hidden_dim: 32,
        expert_dim: 8,
        num_experts: 2,
        action_dim: 0,
        ..Default::default()
    };
    let mut patcher = Patcher::new(
        Arc::new(Reb::from_bytes(&wrong.to_bytes().unwrap()).unwrap()),
        50,
    )
    .unwrap();
    let e = policy
        .infer(&obs, Noise::Seed(0), Some(&mut patcher))
        .unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::RebMismatch {
                reb: 32,
                policy: 64
            }
        ),
        "{e}"
    );
    // The policy still works after every rejection.
    assert!(policy.infer(&obs, Noise::Seed(0), None).is_ok());
}

#[test]
fn cli_run_writes_contract_0_outputs_and_explains_a_missing_ort_library() {
    let case = cases()
        .into_iter()
        .find(|c| c.name == "small2_reb_mixed")
        .unwrap();
    let out_dir = tempfile::tempdir().unwrap();
    for backend in backends() {
        let out = out_dir
            .path()
            .join(format!("{}.safetensors", backend.name()));
        let o = std::process::Command::new(bins::failpatch_cli())
            .args(["run", "--backend", backend.name(), "--policy"])
            .arg(&case.policy)
            .arg("--reb")
            .arg(case.reb.as_ref().unwrap())
            .arg("--obs")
            .arg(&case.obs)
            .arg("--noise")
            .arg(&case.noise)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let actions = read(&out, "actions");
        assert_eq!(actions.shape, vec![20, 14]);
        assert!(rel_err(&actions.data, &read(&case.expected, "actions").data) <= TOLERANCE);
        assert_eq!(read(&out, "actions_normalized").shape, vec![20, 14]);
        assert_eq!(
            read(&out, "routes").data,
            read(&case.expected, "routes").data
        );
    }
    if cfg!(feature = "ort") {
        let o = std::process::Command::new(bins::failpatch_cli())
            .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
            .args(["run", "--backend", "ort", "--policy"])
            .arg(&case.policy)
            .arg("--obs")
            .arg(&case.obs)
            .arg("--out")
            .arg(out_dir.path().join("x"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success());
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(
            err.contains("pip install onnxruntime==1.31.*") && err.contains("/nonexistent"),
            "{err}"
        );
    }
}

/// `failpatch export-test-policy` (the Rust generator used by the demo) in every variant,
/// run by both backends, against the onnxruntime reference on the same files.
#[test]
fn the_rust_generated_test_policy_matches_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let bin = bins::failpatch_cli();
    let run = |args: &[&str]| {
        let o = std::process::Command::new(&bin)
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    let reb = dir.path().join("reb.safetensors");
    run(&[
        "init-reb",
        "--out",
        reb.to_str().unwrap(),
        "--hidden-dim",
        "64",
        "--expert-dim",
        "24",
        "--experts",
        "3",
        "--action-dim",
        "0",
        "--seed",
        "9",
    ]);
    for (variant, small) in [
        ("split", true),
        ("gemm", true),
        ("matmul", true),
        ("noprefix", true),
        ("split", false),
    ] {
        let policy = dir.path().join(format!("{variant}-{small}"));
        let p = policy.to_str().unwrap();
        let mut args = vec![
            "export-test-policy",
            "--out",
            p,
            "--variant",
            variant,
            "--seed",
            "3",
        ];
        if small {
            args.push("--small");
        }
        run(&args);
        let (obs, noise, expected) = (
            policy.join("obs.st"),
            policy.join("noise.st"),
            policy.join("expected.st"),
        );
        reference_script(
            "policy_reference.py",
            &[
                "make-inputs",
                "--policy",
                p,
                "--seed",
                "4",
                "--out-obs",
                obs.to_str().unwrap(),
                "--out-noise",
                noise.to_str().unwrap(),
            ],
        );
        let mut chunk_args = vec![
            "chunk",
            "--policy",
            p,
            "--obs",
            obs.to_str().unwrap(),
            "--noise",
            noise.to_str().unwrap(),
            "--out",
            expected.to_str().unwrap(),
        ];
        if small {
            chunk_args.extend(["--reb", reb.to_str().unwrap()]);
        }
        reference_script("policy_reference.py", &chunk_args);
        for backend in backends() {
            let what = format!("{} on {variant} (small: {small})", backend.name());
            let mut policy =
                Policy::load(&policy, backend).unwrap_or_else(|e| panic!("{what}: {e}"));
            let m = policy.manifest().clone();
            let observation = Observation::load(&obs, &m.observation).unwrap();
            let noise = failpatch::tensor_file::read_f32(&noise, "noise").unwrap();
            let mut patcher =
                small.then(|| Patcher::new(Arc::new(Reb::load(&reb).unwrap()), m.horizon).unwrap());
            let chunk = policy
                .infer(&observation, Noise::Given(&noise.values), patcher.as_mut())
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            let got: Vec<f64> = chunk.actions.iter().map(|&x| x as f64).collect();
            let e = rel_err(&got, &read(&expected, "actions").data);
            assert!(e <= TOLERANCE, "{what}: actions relative error {e:e}");
            let routes: Vec<f64> = chunk.routes.iter().map(|&r| r as f64).collect();
            assert_eq!(routes, read(&expected, "routes").data, "{what}: routes");
        }
    }
}
