//! The raw-observation stage against LeRobot 0.4.4 itself: `tests/data/lerobot_pi05` was
//! written by `tests/reference/lerobot_preprocess.py` running LeRobot's robot path for
//! pi0.5 (prepare_observation_for_inference, its pre-processor, `_preprocess_images`, its
//! post-processor) on the raw frames, states and tasks stored beside the results.

use failpatch::export::{Manifest, ManifestError, NormFormula, TensorData};
use failpatch::preprocess::{Frame, PreprocessError, Preprocessor, RawObservation};
use safetensors::SafeTensors;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/lerobot_pi05")
}

fn meta() -> Value {
    serde_json::from_str(&std::fs::read_to_string(data_dir().join("lerobot.json")).unwrap())
        .unwrap()
}

/// A version-2 manifest around the fixture's `preprocess` section.
fn manifest_json(meta: &Value) -> Value {
    let p = &meta["preprocess"];
    let mut observation = serde_json::Map::new();
    for cam in p["images"].as_array().unwrap() {
        let (h, w) = (
            cam["height"].as_u64().unwrap(),
            cam["width"].as_u64().unwrap(),
        );
        observation.insert(
            cam["tensor"].as_str().unwrap().into(),
            json!({"shape": [1, 3, h, w], "dtype": "f32"}),
        );
        observation.insert(
            cam["mask"].as_str().unwrap().into(),
            json!({"shape": [1], "dtype": "bool"}),
        );
    }
    let n = p["tokenizer"]["max_length"].as_u64().unwrap();
    observation.insert(
        "lang_tokens".into(),
        json!({"shape": [1, n], "dtype": "i64"}),
    );
    observation.insert(
        "lang_mask".into(),
        json!({"shape": [1, n], "dtype": "bool"}),
    );
    json!({
        "format": "failpatch-policy", "version": 2,
        "horizon": 5, "action_dim": 32, "hidden_dim": 8, "num_steps": 2, "n_exec": 5,
        "prefix": null, "step": "step.onnx", "observation": observation,
        "norm": meta["norm"], "robot_action_dims": [0, 1, 2, 3, 4, 5],
        "preprocess": p,
    })
}

fn f32s(t: &safetensors::tensor::TensorView<'_>) -> Vec<f32> {
    t.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

fn i64s(t: &safetensors::tensor::TensorView<'_>) -> Vec<i64> {
    t.data()
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

fn bools(t: &safetensors::tensor::TensorView<'_>) -> Vec<bool> {
    t.data().iter().map(|&b| b != 0).collect()
}

#[test]
fn preprocessing_equals_lerobot() {
    let meta = meta();
    let manifest = Manifest::from_json(&manifest_json(&meta)).unwrap();
    let mut pre = Preprocessor::new(&data_dir(), &manifest).unwrap();
    let bytes = std::fs::read(data_dir().join("lerobot.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let cameras: Vec<String> = meta["preprocess"]["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["key"].as_str().unwrap().to_string())
        .collect();
    let mut worst_image = 0f32;
    for (i, case) in meta["cases"].as_array().unwrap().iter().enumerate() {
        let given: Vec<&str> = case["cameras"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_str().unwrap())
            .collect();
        let frames_data: Vec<(String, Vec<usize>, Vec<u8>)> = given
            .iter()
            .map(|cam| {
                let t = st.tensor(&format!("case{i}.frame.{cam}")).unwrap();
                (cam.to_string(), t.shape().to_vec(), t.data().to_vec())
            })
            .collect();
        let frames: Vec<Frame<'_>> = frames_data
            .iter()
            .map(|(cam, shape, data)| Frame {
                camera: cam,
                height: shape[0],
                width: shape[1],
                channels: shape[2],
                data,
            })
            .collect();
        let state = f32s(&st.tensor(&format!("case{i}.state")).unwrap());
        let task = case["task"].as_str().unwrap();
        assert_eq!(
            pre.prompt(task, Some(&state)).unwrap(),
            case["prompt"].as_str().unwrap(),
            "case {i}: prompt"
        );
        let raw = RawObservation {
            frames: &frames,
            state: Some(&state),
            task,
        };
        let obs = pre.observation(&raw).unwrap();
        obs.check(&manifest.observation).unwrap();

        let tokens = match &obs.get("lang_tokens").unwrap().data {
            TensorData::I64(v) => v.clone(),
            _ => unreachable!(),
        };
        assert_eq!(
            tokens,
            i64s(&st.tensor(&format!("case{i}.tokens")).unwrap()),
            "case {i}: tokens"
        );
        let mask = match &obs.get("lang_mask").unwrap().data {
            TensorData::Bool(v) => v.clone(),
            _ => unreachable!(),
        };
        let want_mask = bools(&st.tensor(&format!("case{i}.lang_mask")).unwrap());
        assert_eq!(mask, want_mask, "case {i}: language mask");
        assert!(
            want_mask.iter().any(|&m| !m) && want_mask[0],
            "case {i}: the fixture pads"
        );

        for (j, cam) in cameras.iter().enumerate() {
            let ours = match &obs.get(&format!("image_{j}")).unwrap().data {
                TensorData::F32(v) => v.clone(),
                _ => unreachable!(),
            };
            let want = f32s(&st.tensor(&format!("case{i}.image.{cam}")).unwrap());
            assert_eq!(ours.len(), want.len());
            let diff = ours
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            // Values lie in [-3, 1]: 2.5e-7 is two ulps of 1.0 (PyTorch's summation order
            // of the bilinear weights is not reproduced bit for bit), where a wrong weight
            // or source pixel moves values by > 1e-3.
            assert!(
                diff <= 2.5e-7,
                "case {i} camera {cam}: max |ours - LeRobot| = {diff}"
            );
            worst_image = worst_image.max(diff);
            let mask = match &obs.get(&format!("image_{j}_mask")).unwrap().data {
                TensorData::Bool(v) => v.clone(),
                _ => unreachable!(),
            };
            assert_eq!(
                mask,
                bools(&st.tensor(&format!("case{i}.mask.{cam}")).unwrap()),
                "case {i} {cam}: mask"
            );
        }

        // The post-processor's unnormalisation.
        let x = f32s(&st.tensor(&format!("case{i}.actions_normalized")).unwrap());
        let want = f32s(&st.tensor(&format!("case{i}.actions")).unwrap());
        assert_eq!(manifest.norm_formula, NormFormula::Lerobot { eps: 1e-8 });
        for (k, (&x, &w)) in x.iter().zip(&want).enumerate() {
            let j = k % 6;
            let ours = manifest
                .norm_formula
                .apply(x, manifest.q01[j], manifest.q99[j]);
            assert!(
                (ours - w).abs() <= 1e-6 * w.abs().max(1.0),
                "case {i} action {k}: {ours} vs {w}"
            );
        }
    }
    println!("images: max |ours - LeRobot| = {worst_image:e}");
}

#[test]
fn bad_raw_inputs_are_named() {
    let meta = meta();
    let manifest = Manifest::from_json(&manifest_json(&meta)).unwrap();
    let mut pre = Preprocessor::new(&data_dir(), &manifest).unwrap();
    let base = "observation.images.base_0_rgb";
    let rgb = vec![7u8; 10 * 12 * 3];
    let state = [0.0f32; 6];
    let frame = |camera, channels, data: &'static [u8]| Frame {
        camera,
        height: 10,
        width: 12,
        channels,
        data,
    };
    let leaked: &'static [u8] = Box::leak(rgb.into_boxed_slice());
    let ok = [frame(base, 3, leaked)];
    let run = |pre: &mut Preprocessor, frames: &[Frame<'_>], state: Option<&[f32]>, task: &str| {
        pre.observation(&RawObservation {
            frames,
            state,
            task,
        })
        .map(|_| ())
    };
    run(&mut pre, &ok, Some(&state), "go").unwrap();

    let e = run(&mut pre, &[], Some(&state), "go").unwrap_err();
    assert!(
        matches!(&e, PreprocessError::MissingCamera { camera } if camera == base),
        "{e}"
    );
    let e = run(
        &mut pre,
        &[frame(base, 4, &leaked[..10 * 12 * 3])],
        Some(&state),
        "go",
    )
    .unwrap_err();
    assert!(e.to_string().contains("4 channels"), "{e}");
    let e = run(
        &mut pre,
        &[frame(base, 3, &leaked[..100])],
        Some(&state),
        "go",
    )
    .unwrap_err();
    assert!(
        matches!(e, PreprocessError::BadFrame { .. }) && e.to_string().contains("100 bytes"),
        "{e}"
    );
    let e = run(
        &mut pre,
        &[frame("observation.images.top", 3, leaked)],
        Some(&state),
        "go",
    )
    .unwrap_err();
    assert!(e.to_string().contains("observation.images.top"), "{e}");
    let e = run(&mut pre, &[ok[0], ok[0]], Some(&state), "go").unwrap_err();
    assert!(e.to_string().contains("given twice"), "{e}");
    let e = run(&mut pre, &ok, Some(&state[..5]), "go").unwrap_err();
    assert!(
        matches!(e, PreprocessError::BadState { .. }) && e.to_string().contains("5 values"),
        "{e}"
    );
    let e = run(&mut pre, &ok, None, "go").unwrap_err();
    assert!(e.to_string().contains("observation.state"), "{e}");
    let e = run(
        &mut pre,
        &ok,
        Some(&[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0]),
        "go",
    )
    .unwrap_err();
    assert!(e.to_string().contains("[2] is not finite"), "{e}");
    let e = run(&mut pre, &ok, Some(&state), " \n_ ").unwrap_err();
    assert!(matches!(e, PreprocessError::EmptyTask), "{e}");
    let e = run(&mut pre, &ok, Some(&state), "  \n ").unwrap_err();
    assert!(matches!(e, PreprocessError::EmptyTask), "{e}");
    let long = "pick up the red cube ".repeat(20);
    let e = run(&mut pre, &ok, Some(&state), &long).unwrap_err();
    assert!(
        matches!(e, PreprocessError::PromptTooLong { max_length: 64, .. }),
        "{e}"
    );
}

#[test]
fn manifest_v2_checks_its_preprocess_section() {
    let meta = meta();
    let good = manifest_json(&meta);
    let err = |edit: &dyn Fn(&mut Value)| -> ManifestError {
        let mut m = good.clone();
        edit(&mut m);
        Manifest::from_json(&m).unwrap_err()
    };
    let e = err(&|m| m["version"] = json!(1));
    assert!(e.to_string().contains("needs manifest version 2"), "{e}");
    let e = err(&|m| m["preprocess"]["images"][0]["resize"] = json!("stretch"));
    assert!(e.to_string().contains("preprocess.images[0].resize"), "{e}");
    let e = err(&|m| m["preprocess"]["state"]["q01"] = json!([0.0]));
    assert!(e.to_string().contains("preprocess.state.q01"), "{e}");
    let e = err(&|m| m["preprocess"]["tokenizer"]["max_length"] = json!(65));
    assert!(e.to_string().contains("lang_tokens"), "{e}");
    let e = err(&|m| m["observation"]["extra"] = json!({"shape": [1], "dtype": "f32"}));
    assert!(e.to_string().contains("`extra` is filled 0 times"), "{e}");
    let e = err(&|m| m["preprocess"]["prompt"]["template"] = json!("no task here"));
    assert!(e.to_string().contains("{task}"), "{e}");
    let e = err(&|m| m["norm"]["formula"] = json!("mean_std"));
    assert!(e.to_string().contains("norm.formula"), "{e}");
    let mut v1 = good.clone();
    v1["version"] = json!(1);
    v1.as_object_mut().unwrap().remove("preprocess");
    v1["norm"].as_object_mut().unwrap().remove("formula");
    let m = Manifest::from_json(&v1).unwrap();
    assert_eq!(
        (m.version, m.norm_formula, m.preprocess.is_none()),
        (1, NormFormula::OpenPi, true)
    );
    let e = Preprocessor::new(&data_dir(), &m).unwrap_err();
    assert!(matches!(e, PreprocessError::NotDeclared), "{e}");
}

/// The Rust controller takes raw inputs through the policy's preprocessing stage; a
/// refused push (empty task) requests nothing and keeps the previous observation.
#[test]
fn controller_takes_raw_observations() {
    use failpatch::backend::BackendKind;
    use failpatch::controller::{Controller, ControllerOptions, TickStatus};
    use failpatch::policy::Policy;
    let dir = tempfile::tempdir().unwrap();
    let case = failpatch_testkit::lerobot_fixture::write_raw_test_policy(dir.path(), 0).unwrap();
    let policy = Policy::load(dir.path(), BackendKind::Tract).unwrap();
    let mut pre = policy.preprocessor().unwrap();
    let dims = policy.manifest().robot_action_dims.len();
    let mut c = Controller::new(policy, None, ControllerOptions::default()).unwrap();
    let frames = [Frame {
        camera: &case.camera,
        height: case.height,
        width: case.width,
        channels: 3,
        data: &case.frame,
    }];
    let raw = RawObservation {
        frames: &frames,
        state: Some(&case.state),
        task: &case.task,
    };
    c.push_raw_observation(&mut pre, &raw).unwrap();
    assert!(c.wait_ready(std::time::Duration::from_secs(60)));
    let mut action = vec![f32::NAN; dims];
    assert_eq!(c.tick(&mut action), TickStatus::Ok);
    assert!(action.iter().all(|a| a.is_finite()));
    let empty = RawObservation { task: " ", ..raw };
    let e = c.push_raw_observation(&mut pre, &empty).unwrap_err();
    assert!(matches!(
        e,
        failpatch::controller::PushError::Fill(PreprocessError::EmptyTask)
    ));
    assert_eq!(c.stats().errors, 0);
}
