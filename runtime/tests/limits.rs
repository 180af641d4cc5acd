//! Absurd sizes, hostile paths and engine panics get typed errors (issue 30, items 7-9):
//! every size read from a file goes through a documented cap (`failpatch::limits`) before
//! anything is allocated, input files must be regular files, external data stays inside
//! the policy directory, tract's panics are caught, token ids are checked against the
//! vocabulary, and non-finite projections or actions are never returned as OK.

use failpatch::backend::{BackendError, BackendKind};
use failpatch::export::graph::GraphError;
use failpatch::limits::{self, LimitError};
use failpatch::onnx_proto::{
    attr_int, attr_ints, attr_tensor, fixed_value_info, model_bytes, node, tensor_f32, tensor_i64,
};
use failpatch::policy::{Manifest, ManifestError, Noise, Observation, Policy, PolicyError};
use failpatch::tensor_file::{self, TensorFileError};
use failpatch_testkit::{write_test_policy, TestPolicyOptions, TestPolicyVariant};
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;
use tract_onnx::pb::{self, tensor_proto::DataType};

/// Runs `f` on a thread and waits at most `secs` (a regression that blocks fails, not hangs).
fn within<T: Send + 'static>(secs: u64, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(Duration::from_secs(secs))
        .expect("the call blocked instead of refusing the file")
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
}

fn not_regular(e: &std::io::Error) -> bool {
    matches!(LimitError::of(e), Some(LimitError::NotRegularFile { .. }))
}

// ---------------------------------------------------------------------------------------
// Tensor files

#[test]
fn a_tensor_file_declaring_2_to_the_40_rows_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("hidden.safetensors");
    let view = TensorView::new(Dtype::F32, vec![1 << 40, 0], &[]).unwrap();
    safetensors::serialize_to_file([("action_hidden", view)], None, &path).unwrap();
    assert!(std::fs::metadata(&path).unwrap().len() < 128);
    let e = tensor_file::read_f32(&path, "action_hidden").unwrap_err();
    assert!(
        matches!(&e, TensorFileError::TooLarge { shape, .. } if shape[0] == 1 << 40),
        "{e}"
    );
    // Any empty tensor: its shape is backed by no bytes ([2^28, 0] would still size a
    // 2^28-row patcher).
    for shape in [vec![1 << 28, 0], vec![0, 16], vec![0]] {
        let view = TensorView::new(Dtype::F32, shape.clone(), &[]).unwrap();
        safetensors::serialize_to_file([("action_hidden", view)], None, &path).unwrap();
        assert!(
            matches!(
                tensor_file::read_f32(&path, "action_hidden"),
                Err(TensorFileError::TooLarge { .. })
            ),
            "{shape:?}"
        );
    }
    // A small tensor with its values still reads.
    let view = TensorView::new(Dtype::F32, vec![1, 1], &[0, 0, 128, 63]).unwrap();
    safetensors::serialize_to_file([("action_hidden", view)], None, &path).unwrap();
    assert_eq!(
        tensor_file::read_f32(&path, "action_hidden")
            .unwrap()
            .values,
        [1.0]
    );
}

#[test]
fn dev_zero_and_fifos_are_refused_as_input_files() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("fifo.safetensors");
    mkfifo(&fifo);
    for path in [PathBuf::from("/dev/zero"), fifo] {
        let p = path.clone();
        let e = within(10, move || tensor_file::read_f32(&p, "noise")).unwrap_err();
        assert!(
            matches!(&e, TensorFileError::Io { source, .. } if not_regular(source)),
            "{}: {e}",
            path.display()
        );
        assert!(e.to_string().contains("not a regular file"), "{e}");
        let p = path.clone();
        let e = within(10, move || Observation::load(&p, &[])).unwrap_err();
        assert!(e.to_string().contains("not a regular file"), "{e}");
        let p = path.clone();
        let e = within(10, move || failpatch::Reb::load(&p)).unwrap_err();
        assert!(e.to_string().contains("not a regular file"), "REB: {e}");
    }
}

// ---------------------------------------------------------------------------------------
// Manifest and preprocess caps

fn small_policy(variant: TestPolicyVariant) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let policy = dir.path().join("policy");
    let options = TestPolicyOptions {
        variant,
        ..TestPolicyOptions::small()
    };
    write_test_policy(&policy, &options).unwrap();
    (dir, policy)
}

fn manifest_json(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("policy.json")).unwrap()).unwrap()
}

fn invalid_key(e: &ManifestError) -> &str {
    match e {
        ManifestError::InvalidKey { key, .. } => key,
        other => panic!("expected InvalidKey, got {other}"),
    }
}

#[test]
fn manifest_counts_are_capped() {
    let (_t, dir) = small_policy(TestPolicyVariant::Split);
    let good = manifest_json(&dir);
    assert!(Manifest::from_json(&good).is_ok());
    let cases: [(&str, Value, &str); 7] = [
        ("num_steps", json!(1_000_000_000u64), "num_steps"),
        ("horizon", json!(10_001), "horizon"),
        ("hidden_dim", json!(65_537), "hidden_dim"),
        ("action_dim", json!(1u64 << 40), "action_dim"),
        ("n_exec", json!(u64::MAX), "n_exec"),
        // horizon 8 x hidden 65_536 is fine, 10_000 x 65_536 is not.
        ("horizon+hidden", json!(null), "hidden_dim"),
        ("observation", json!(null), "observation.image_0.shape"),
    ];
    for (what, value, key) in cases {
        let mut m = good.clone();
        match what {
            "horizon+hidden" => {
                m["horizon"] = json!(10_000);
                m["hidden_dim"] = json!(65_536);
            }
            "observation" => {
                m["observation"]["image_0"]["shape"] = json!([1, 3, 1u64 << 20, 1u64 << 20]);
            }
            _ => m[what] = value,
        }
        let e = Manifest::from_json(&m).unwrap_err();
        assert_eq!(invalid_key(&e), key, "{what}: {e}");
        assert!(e.to_string().contains("limit"), "{what}: {e}");
    }
    // The largest accepted values still parse.
    let mut m = good.clone();
    m["num_steps"] = json!(limits::MAX_NUM_STEPS);
    assert_eq!(
        Manifest::from_json(&m).unwrap().num_steps,
        limits::MAX_NUM_STEPS
    );
}

/// An edit of a manifest's JSON.
type Edit = dyn Fn(&mut Value);

#[test]
fn preprocess_sizes_are_capped() {
    let dir = tempfile::tempdir().unwrap();
    failpatch_testkit::lerobot_fixture::write_raw_test_policy(dir.path(), 0).unwrap();
    let good = manifest_json(dir.path());
    assert!(Manifest::from_json(&good).is_ok());
    let edits: [(&str, &Edit); 5] = [
        ("preprocess.state.pad_to", &|m| {
            m["preprocess"]["state"]["pad_to"] = json!(1_000_000_000u64)
        }),
        ("preprocess.state.bins", &|m| {
            m["preprocess"]["state"]["bins"] = json!(1_000_000_000_000u64)
        }),
        ("preprocess.state.dim", &|m| {
            m["preprocess"]["state"]["dim"] = json!(1u64 << 33)
        }),
        ("preprocess.tokenizer.max_length", &|m| {
            m["preprocess"]["tokenizer"]["max_length"] = json!(1u64 << 32)
        }),
        ("preprocess.images[0].height", &|m| {
            m["preprocess"]["images"][0]["height"] = json!(1u64 << 30)
        }),
    ];
    for (key, edit) in edits {
        let mut m = good.clone();
        edit(&mut m);
        let e = Manifest::from_json(&m).unwrap_err();
        assert_eq!(invalid_key(&e), key, "{e}");
        assert!(e.to_string().contains("limit"), "{e}");
    }
}

#[test]
fn a_fifo_tokenizer_or_manifest_is_refused() {
    use failpatch::preprocess::{PreprocessError, Preprocessor};
    let dir = tempfile::tempdir().unwrap();
    failpatch_testkit::lerobot_fixture::write_raw_test_policy(dir.path(), 0).unwrap();
    let m = Manifest::load(dir.path()).unwrap();
    let tokenizer = dir
        .path()
        .join(&m.preprocess.as_ref().unwrap().tokenizer.file);
    std::fs::remove_file(&tokenizer).unwrap();
    mkfifo(&tokenizer);
    let d = dir.path().to_path_buf();
    let e = within(10, move || Preprocessor::new(&d, &m)).unwrap_err();
    assert!(
        matches!(&e, PreprocessError::Tokenizer { reason, .. } if reason.contains("not a regular file")),
        "{e}"
    );
    let manifest = dir.path().join("policy.json");
    std::fs::remove_file(&manifest).unwrap();
    mkfifo(&manifest);
    let d = dir.path().to_path_buf();
    let e = within(10, move || Manifest::load(&d)).unwrap_err();
    assert!(
        matches!(&e, ManifestError::Io { source, .. } if not_regular(source)),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------------
// ONNX external data

/// Moves the step graph's `action_out_proj` weight (dims `[A, d]` of an ordinary Gemm
/// export) into external data described by `entries`, writing `data` beside it.
fn externalise_projection(dir: &Path, entries: &[(&str, String)], data: Option<&[u8]>) {
    use prost::Message;
    let path = dir.join("step.onnx");
    let mut model = pb::ModelProto::decode(&std::fs::read(&path).unwrap()[..]).unwrap();
    let graph = model.graph.as_mut().unwrap();
    let t = graph
        .initializer
        .iter_mut()
        .find(|t| t.name == "action_out_proj.weight")
        .expect("the [A, d] projection weight");
    let bytes: Vec<u8> = t.float_data.iter().flat_map(|v| v.to_le_bytes()).collect();
    t.float_data.clear();
    t.raw_data.clear();
    t.data_location = Some(1);
    t.external_data = entries
        .iter()
        .map(|(k, v)| pb::StringStringEntryProto {
            key: k.to_string(),
            value: v.clone(),
        })
        .collect();
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    std::fs::write(dir.join("proj.data"), data.unwrap_or(&bytes)).unwrap();
}

fn external_err(dir: &Path) -> String {
    match failpatch::policy::PolicyExport::load(dir) {
        Err(PolicyError::Graph(e @ GraphError::ExternalData { .. })) => e.to_string(),
        Err(e) => panic!("expected an external-data error, got {e}"),
        Ok(_) => panic!("the policy loaded"),
    }
}

#[test]
fn external_data_is_checked_before_it_is_read() {
    let loc = |l: &str| ("location", l.to_string());
    // The intact externalised export loads (and the check passes it).
    let (_t, dir) = small_policy(TestPolicyVariant::OrdinaryGemm);
    externalise_projection(&dir, &[loc("proj.data")], None);
    failpatch::policy::PolicyExport::load(&dir).unwrap();

    // A length of 10^13 bytes is checked against the real file, not allocated.
    let (_t, dir) = small_policy(TestPolicyVariant::OrdinaryGemm);
    externalise_projection(
        &dir,
        &[loc("proj.data"), ("length", "10000000000000".into())],
        None,
    );
    let e = external_err(&dir);
    assert!(e.contains("length 10000000000000"), "{e}");
    // An offset past the end.
    let (_t, dir) = small_policy(TestPolicyVariant::OrdinaryGemm);
    externalise_projection(&dir, &[loc("proj.data"), ("offset", "8".into())], None);
    assert!(external_err(&dir).contains("past the end"));

    // Locations outside the policy directory.
    for location in ["../../../../../../etc/passwd", "/etc/passwd", "a/../../x"] {
        let (_t, dir) = small_policy(TestPolicyVariant::OrdinaryGemm);
        externalise_projection(&dir, &[loc(location)], None);
        let e = external_err(&dir);
        assert!(
            e.contains("inside the model's directory"),
            "{location}: {e}"
        );
    }
    // A symlink out of it.
    let (_t, dir) = small_policy(TestPolicyVariant::OrdinaryGemm);
    externalise_projection(&dir, &[loc("escape.data")], None);
    std::os::unix::fs::symlink("/etc/passwd", dir.join("escape.data")).unwrap();
    let e = external_err(&dir);
    assert!(e.contains("outside the model's directory"), "{e}");
    // A FIFO (or a device) inside it.
    let (_t, dir) = small_policy(TestPolicyVariant::OrdinaryGemm);
    externalise_projection(&dir, &[loc("fifo.data")], None);
    mkfifo(&dir.join("fifo.data"));
    let d = dir.clone();
    let e = within(10, move || external_err(&d));
    assert!(e.contains("not a regular file"), "{e}");
}

#[test]
fn a_non_finite_lifted_projection_is_refused() {
    use prost::Message;
    let (_t, dir) = small_policy(TestPolicyVariant::OrdinaryGemm);
    let path = dir.join("step.onnx");
    let mut model = pb::ModelProto::decode(&std::fs::read(&path).unwrap()[..]).unwrap();
    let t = model
        .graph
        .as_mut()
        .unwrap()
        .initializer
        .iter_mut()
        .find(|t| t.name == "action_out_proj.weight")
        .unwrap();
    t.float_data[70] = f32::INFINITY;
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    let e = Policy::load(&dir, BackendKind::Tract).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::Graph(GraphError::NonFiniteProjection { tensor: "W_v", .. })
        ),
        "{e}"
    );
    // A NaN in a split export's action_proj.safetensors gets the same error.
    let (_t, dir) = small_policy(TestPolicyVariant::Split);
    let file = dir.join("action_proj.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let bias = st.tensor("action_proj.bias").unwrap();
    let mut b = bias.data().to_vec();
    b[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    let w = st.tensor("action_proj.weight").unwrap();
    let views = [
        ("action_proj.weight", w),
        (
            "action_proj.bias",
            TensorView::new(Dtype::F32, bias.shape().to_vec(), &b).unwrap(),
        ),
    ];
    let out = safetensors::serialize(views, None).unwrap();
    std::fs::write(&file, out).unwrap();
    let e = Policy::load(&dir, BackendKind::Tract).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::Graph(GraphError::NonFiniteProjection {
                tensor: "b_v",
                index: 1,
                ..
            })
        ),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------------
// Token ids, tract panics, non-finite outputs

#[test]
fn a_token_id_outside_the_vocabulary_is_a_typed_error_and_the_policy_keeps_working() {
    for variant in [TestPolicyVariant::Split, TestPolicyVariant::NoPrefix] {
        let (_t, dir) = small_policy(variant);
        let mut policy = Policy::load(&dir, BackendKind::Tract).unwrap();
        let good = Observation::zeros(&policy.manifest().observation);
        policy.infer(&good, Noise::Seed(1), None).unwrap();
        for (id, position) in [(256i64, 3usize), (-1, 0), (i64::MAX, 4)] {
            let mut bad = good.clone();
            let t = bad
                .tensors
                .iter_mut()
                .find(|t| t.name == "lang_tokens")
                .unwrap();
            if let failpatch::policy::TensorData::I64(v) = &mut t.data {
                v[position] = id;
            }
            let e = policy.infer(&bad, Noise::Seed(1), None).unwrap_err();
            assert!(
                matches!(
                    &e,
                    PolicyError::TokenOutOfVocabulary { input, id: i, position: p, vocab: 256 }
                        if input == "lang_tokens" && *i == id && *p == position
                ),
                "{variant:?}: {e}"
            );
            assert!(
                e.to_string().contains(&format!(
                    "token id {id} at position {position} is outside the vocabulary of 256"
                )),
                "{e}"
            );
            let e = policy.run_prefix(&bad).unwrap_err();
            assert!(matches!(e, PolicyError::TokenOutOfVocabulary { .. }), "{e}");
        }
        let again = policy.infer(&good, Noise::Seed(1), None).unwrap();
        assert!(again.actions.iter().all(|v| v.is_finite()));
    }
}

/// What the tiny hand-built step graph computes besides `obs + x_t W`.
#[derive(Clone, Copy, PartialEq)]
enum Tiny {
    /// `+ mean(embed[ids])`: token ids checked against the vocabulary of 4.
    Plain,
    /// `+ mean(embed[ids + 1000])`: indices the runtime cannot check, so tract panics.
    ShiftedGather,
    /// `+ sqrt(-1)`: the graph outputs NaN.
    Nan,
    /// `+ mean(ConstantOfShape([10^6, 10^6]))`: 10^12 elements, refused before tract.
    HugeConstant,
    /// `+ mean(Range(0, 10^12, 1))`: refused before tract.
    HugeRange,
    /// `+ mean(Expand(1, [10^6, 10^6]))`: 4 TB that tract folds while loading and cannot
    /// allocate (it panics).
    HugeExpand,
}

const H: usize = 2;
const A: usize = 2;
const D: usize = 4;

/// A one-graph policy (no prefix): observation `obs` f32 [1,H,d] and `ids` i64 [1,2].
fn tiny_policy(kind: Tiny, w_v: f32) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().to_path_buf();
    let mut nodes = Vec::new();
    let mut inits = vec![
        tensor_f32("w_in", &[A, D], vec![0.5; A * D]),
        tensor_f32(
            "embed",
            &[4, D],
            (0..4 * D).map(|i| i as f32 / 10.0).collect(),
        ),
    ];
    let n = |name: &str, op: &str, i: &[&str], o: &[&str], a| node(name.into(), op, i, o, a);
    nodes.push(n("mm", "MatMul", &["x_t", "w_in"], &["xw"], vec![]));
    nodes.push(n("add0", "Add", &["obs", "xw"], &["base"], vec![]));
    let mut extra = "tok_mean";
    let ids = match kind {
        Tiny::ShiftedGather => {
            inits.push(tensor_i64("shift", &[], &[1000]));
            nodes.push(n(
                "shift",
                "Add",
                &["ids", "shift"],
                &["ids_shifted"],
                vec![],
            ));
            "ids_shifted"
        }
        _ => "ids",
    };
    nodes.push(n(
        "gather",
        "Gather",
        &["embed", ids],
        &["tok"],
        vec![attr_int("axis", 0)],
    ));
    nodes.push(n(
        "mean",
        "ReduceMean",
        &["tok"],
        &["tok_mean"],
        vec![attr_ints("axes", &[1]), attr_int("keepdims", 1)],
    ));
    match kind {
        Tiny::Nan => {
            inits.push(tensor_f32("minus_one", &[], vec![-1.0]));
            nodes.push(n("sqrt", "Sqrt", &["minus_one"], &["nan"], vec![]));
            nodes.push(n("addnan", "Add", &["tok_mean", "nan"], &["extra"], vec![]));
            extra = "extra";
        }
        Tiny::HugeRange => {
            inits.push(tensor_i64("start", &[], &[0]));
            inits.push(tensor_i64("limit", &[], &[1_000_000_000_000]));
            inits.push(tensor_i64("delta", &[], &[1]));
            nodes.push(n(
                "range",
                "Range",
                &["start", "limit", "delta"],
                &["r"],
                vec![],
            ));
            nodes.push(n("castr", "Cast", &["r"], &["rf"], vec![attr_int("to", 1)]));
            nodes.push(n(
                "rmean",
                "ReduceMean",
                &["rf"],
                &["rmean"],
                vec![attr_int("keepdims", 0)],
            ));
            nodes.push(n("addr", "Add", &["tok_mean", "rmean"], &["extra"], vec![]));
            extra = "extra";
        }
        Tiny::HugeExpand => {
            inits.push(tensor_i64("huge_shape", &[2], &[1_000_000, 1_000_000]));
            inits.push(tensor_f32("one", &[1], vec![1.0]));
            nodes.push(n(
                "expand",
                "Expand",
                &["one", "huge_shape"],
                &["ones"],
                vec![],
            ));
            nodes.push(n(
                "emean",
                "ReduceMean",
                &["ones"],
                &["emean"],
                vec![attr_int("keepdims", 0)],
            ));
            nodes.push(n("adde", "Add", &["tok_mean", "emean"], &["extra"], vec![]));
            extra = "extra";
        }
        Tiny::HugeConstant => {
            inits.push(tensor_i64("huge_shape", &[2], &[1_000_000, 1_000_000]));
            nodes.push(n(
                "cos",
                "ConstantOfShape",
                &["huge_shape"],
                &["zeros"],
                vec![attr_tensor("value", tensor_f32("", &[1], vec![1.0]))],
            ));
            nodes.push(n(
                "zmean",
                "ReduceMean",
                &["zeros"],
                &["zmean"],
                vec![attr_int("keepdims", 0)],
            ));
            nodes.push(n("addz", "Add", &["tok_mean", "zmean"], &["extra"], vec![]));
            extra = "extra";
        }
        _ => {}
    }
    nodes.push(n(
        "add1",
        "Add",
        &["base", extra],
        &["action_hidden"],
        vec![],
    ));
    let graph = pb::GraphProto {
        name: "tiny".into(),
        node: nodes,
        initializer: inits,
        input: vec![
            fixed_value_info("obs", DataType::Float, &[1, H, D]),
            fixed_value_info("ids", DataType::Int64, &[1, 2]),
            fixed_value_info("x_t", DataType::Float, &[1, H, A]),
            fixed_value_info("timestep", DataType::Float, &[1]),
        ],
        output: vec![fixed_value_info(
            "action_hidden",
            DataType::Float,
            &[1, H, D],
        )],
        ..Default::default()
    };
    std::fs::write(p.join("step.onnx"), model_bytes(graph)).unwrap();
    let w: Vec<u8> = std::iter::repeat_n(w_v, A * D)
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let b = [0u8; A * 4];
    let views = [
        (
            "action_proj.weight",
            TensorView::new(Dtype::F32, vec![A, D], &w).unwrap(),
        ),
        (
            "action_proj.bias",
            TensorView::new(Dtype::F32, vec![A], &b).unwrap(),
        ),
    ];
    safetensors::serialize_to_file(views, None, &p.join("action_proj.safetensors")).unwrap();
    let manifest = json!({
        "format": "failpatch-policy", "version": 1,
        "horizon": H, "action_dim": A, "hidden_dim": D, "num_steps": 2, "n_exec": 1,
        "prefix": null, "step": "step.onnx", "hidden_output": "action_hidden",
        "action_proj": "action_proj.safetensors",
        "observation": {"obs": {"shape": [1, H, D], "dtype": "f32"},
                        "ids": {"shape": [1, 2], "dtype": "i64"}},
        "norm": {"q01": [], "q99": []},
        "robot_action_dims": [0, 1],
    });
    std::fs::write(p.join("policy.json"), manifest.to_string()).unwrap();
    (dir, p)
}

fn tiny_obs(obs: f32, ids: [i64; 2]) -> Observation {
    use failpatch::policy::{InputTensor, TensorData};
    Observation {
        tensors: vec![
            InputTensor {
                name: "obs".into(),
                shape: vec![1, H, D],
                data: TensorData::F32(vec![obs; H * D]),
            },
            InputTensor {
                name: "ids".into(),
                shape: vec![1, 2],
                data: TensorData::I64(ids.to_vec()),
            },
        ],
    }
}

#[test]
fn the_vocabulary_is_found_from_the_gather_on_the_token_input() {
    let (_t, dir) = tiny_policy(Tiny::Plain, 0.1);
    let export = failpatch::policy::PolicyExport::load(&dir).unwrap();
    assert_eq!(export.vocabularies, [("ids".to_string(), 4)]);
    let mut policy = Policy::load(&dir, BackendKind::Tract).unwrap();
    policy
        .infer(&tiny_obs(0.0, [0, 3]), Noise::Seed(0), None)
        .unwrap();
    let e = policy
        .infer(&tiny_obs(0.0, [0, 4]), Noise::Seed(0), None)
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("token id 4 at position 1 is outside the vocabulary of 4"),
        "{e}"
    );
}

#[test]
fn a_tract_panic_while_running_is_caught_and_the_next_run_works() {
    let (_t, dir) = tiny_policy(Tiny::ShiftedGather, 0.1);
    let mut policy = Policy::load(&dir, BackendKind::Tract).unwrap();
    // ids + 1000 indexes past the 4-row table: tract panics inside Gather.
    let e = policy
        .infer(&tiny_obs(0.0, [0, 1]), Noise::Seed(0), None)
        .unwrap_err();
    assert!(
        matches!(
            &e,
            PolicyError::Backend(BackendError::Panic {
                stage: "running",
                ..
            })
        ),
        "{e}"
    );
    assert!(e.to_string().contains("panicked"), "{e}");
    // In range after the shift: the re-spawned state serves the next observation.
    policy
        .infer(&tiny_obs(0.0, [-1000, -997]), Noise::Seed(0), None)
        .unwrap();
}

#[test]
fn constant_of_shape_and_range_of_10_to_the_12_elements_are_refused_before_tract() {
    for kind in [Tiny::HugeConstant, Tiny::HugeRange] {
        let (_t, dir) = tiny_policy(kind, 0.1);
        let e = within(120, move || {
            Policy::load(&dir, BackendKind::Tract).map(|_| ())
        })
        .unwrap_err();
        assert!(
            matches!(
                &e,
                PolicyError::Graph(GraphError::ConstantTooLarge {
                    elements: 1_000_000_000_000,
                    ..
                })
            ),
            "{e}"
        );
    }
}

#[test]
fn a_tract_panic_while_loading_is_caught() {
    // Where `vm.overcommit_memory = 1` (grant every allocation) the 4 TB would be granted
    // and touched instead of refused: there is no panic to catch there.
    let always =
        std::fs::read_to_string("/proc/sys/vm/overcommit_memory").is_ok_and(|s| s.trim() == "1");
    if always {
        eprintln!("skipped: vm.overcommit_memory = 1 grants any allocation");
        return;
    }
    let (_t, dir) = tiny_policy(Tiny::HugeExpand, 0.1);
    // tract folds the constant while optimising and cannot allocate its 4 TB.
    let e = within(120, move || {
        Policy::load(&dir, BackendKind::Tract).map(|_| ())
    })
    .unwrap_err();
    assert!(
        matches!(
            &e,
            PolicyError::Backend(BackendError::Panic {
                stage: "loading",
                ..
            })
        ),
        "{e}"
    );
    assert!(e.to_string().contains("failed to allocate"), "{e}");
}

#[test]
fn a_graph_that_outputs_nan_or_overflows_is_an_error_not_ok() {
    let (_t, dir) = tiny_policy(Tiny::Nan, 0.1);
    let mut policy = Policy::load(&dir, BackendKind::Tract).unwrap();
    let e = policy
        .infer(&tiny_obs(0.0, [0, 1]), Noise::Seed(0), None)
        .unwrap_err();
    assert!(matches!(e, PolicyError::NonFiniteOutput { .. }), "{e}");
    // Finite but huge hidden states times huge weights: inf, then NaN.
    let (_t, dir) = tiny_policy(Tiny::Plain, 3e38);
    let mut policy = Policy::load(&dir, BackendKind::Tract).unwrap();
    let e = policy
        .infer(&tiny_obs(1e20, [0, 1]), Noise::Seed(0), None)
        .unwrap_err();
    assert!(matches!(e, PolicyError::NonFiniteOutput { .. }), "{e}");
    // The same policy on ordinary inputs is fine.
    let (_t, dir) = tiny_policy(Tiny::Plain, 0.1);
    let mut policy = Policy::load(&dir, BackendKind::Tract).unwrap();
    let chunk = policy
        .infer(&tiny_obs(0.5, [0, 1]), Noise::Seed(0), None)
        .unwrap();
    assert!(chunk.actions.iter().all(|v| v.is_finite()));
}
