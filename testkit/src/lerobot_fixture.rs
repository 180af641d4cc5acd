//! A raw-input test policy around the LeRobot fixture (`runtime/tests/data/lerobot_pi05`,
//! written by `tests/reference/lerobot_preprocess.py` with LeRobot 0.4.4's own
//! processors): the small test policy with a version-2 manifest whose `preprocess` stage
//! is the fixture's (its base camera only), its tokenizer, and one case's raw inputs
//! and LeRobot-made tensors.

use crate::test_policy::{write_test_policy, TestPolicyError, TestPolicyOptions};
use safetensors::SafeTensors;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Where the fixture lives in this repository.
pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../runtime/tests/data/lerobot_pi05")
}

/// One fixture case: the robot's raw inputs and what LeRobot made of them.
#[derive(Clone, Debug)]
pub struct RawCase {
    /// The camera the policy uses.
    pub camera: String,
    /// Frame rows.
    pub height: usize,
    /// Frame columns.
    pub width: usize,
    /// HWC RGB bytes.
    pub frame: Vec<u8>,
    /// Joint state in robot units.
    pub state: Vec<f32>,
    /// The task instruction.
    pub task: String,
    /// LeRobot's observation tensors for this case under the policy's input names
    /// (`image_0` f32, `image_0_mask` bool, `lang_tokens` i64, `lang_mask` bool) as
    /// (name, safetensors dtype, shape, little-endian bytes).
    pub lerobot: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>,
}

/// Writes the raw-input policy to `dir` and returns fixture case `case` (0..3).
pub fn write_raw_test_policy(dir: &Path, case: usize) -> Result<RawCase, TestPolicyError> {
    let data = fixture_dir();
    let read = |name: &str| {
        std::fs::read(data.join(name)).unwrap_or_else(|e| panic!("fixture {name}: {e}"))
    };
    let meta: Value = serde_json::from_slice(&read("lerobot.json")).expect("fixture json");
    let mut pre = meta["preprocess"].clone();
    let base = pre["images"][0].clone();
    let camera = base["key"].as_str().expect("camera key").to_string();
    pre["images"] = json!([base]);
    let size = |v: &Value| v.as_u64().expect("a size") as usize;
    let options = TestPolicyOptions {
        image: size(&base["height"]),
        patch: 8,
        lang: size(&pre["tokenizer"]["max_length"]),
        vocab: 400,
        ..TestPolicyOptions::small()
    };
    write_test_policy(dir, &options)?;
    std::fs::write(dir.join("tokenizer.json"), read("tokenizer.json"))
        .expect("write tokenizer.json");
    let path = dir.join("policy.json");
    let mut manifest: Value =
        serde_json::from_slice(&std::fs::read(&path).expect("policy.json")).expect("json");
    manifest["version"] = json!(2);
    manifest["preprocess"] = pre;
    manifest["norm"] = meta["norm"].clone();
    std::fs::write(&path, manifest.to_string()).expect("write policy.json");

    let bytes = read("lerobot.safetensors");
    let st = SafeTensors::deserialize(&bytes).expect("fixture safetensors");
    let t = |name: String| {
        st.tensor(&name)
            .unwrap_or_else(|_| panic!("fixture tensor {name}"))
    };
    let frame = t(format!("case{case}.frame.{camera}"));
    let state = t(format!("case{case}.state"))
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let lerobot = [
        ("image_0", format!("case{case}.image.{camera}")),
        ("image_0_mask", format!("case{case}.mask.{camera}")),
        ("lang_tokens", format!("case{case}.tokens")),
        ("lang_mask", format!("case{case}.lang_mask")),
    ]
    .into_iter()
    .map(|(ours, theirs)| {
        let v = t(theirs);
        (
            ours.to_string(),
            v.dtype(),
            v.shape().to_vec(),
            v.data().to_vec(),
        )
    })
    .collect();
    Ok(RawCase {
        camera,
        height: frame.shape()[0],
        width: frame.shape()[1],
        frame: frame.data().to_vec(),
        state,
        task: meta["cases"][case]["task"]
            .as_str()
            .expect("task")
            .to_string(),
        lerobot,
    })
}
