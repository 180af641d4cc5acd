//! The analytic policy: the ONNX twin of the C plugin `examples/plugins/analytic_policy.c`
//! (prefix `ctx = c + mean(image_0) * k`, step `Z = tanh(x_t W + t u + ctx)`, weights from
//! splitmix64), and the gcc build of the C plugins. The plugin tests compare every backend
//! on it; the allocation tests run the chunk path on it (the C plugin allocates nothing per
//! call, so every allocation counted is the runtime's).

use failpatch::onnx_proto;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;
use tract_onnx::pb::{tensor_proto::DataType, AttributeProto, GraphProto, NodeProto};

/// The plugin's weight seed.
pub const SEED: u64 = 3;
/// H.
pub const H: usize = 8;
/// A.
pub const A: usize = 6;
/// d.
pub const D: usize = 64;
/// N.
pub const N: usize = 4;
/// Side of `image_0` (`[1, 3, IMAGE, IMAGE]`).
pub const IMAGE: usize = 8;
/// Length of `lang_tokens`.
pub const LANG: usize = 5;

/// splitmix64, as in analytic_policy.c.
pub struct SplitMix(pub u64);

impl SplitMix {
    /// The next 64 bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-0.5, 0.5), exactly as the C plugin draws it.
    pub fn draw(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / 16_777_216.0 * 2.0 - 1.0) * 0.5
    }

    /// `n` draws.
    pub fn draws(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.draw()).collect()
    }
}

fn node(op: &str, inputs: &[&str], output: &str, attribute: Vec<AttributeProto>) -> NodeProto {
    onnx_proto::node(format!("{op}_{output}"), op, inputs, &[output], attribute)
}

/// Writes the analytic policy (prefix `ctx = c + mean(image_0) * k`, step
/// `Z = tanh(x_t W + t u + ctx)`) with the C plugin's weights for `SEED`.
pub fn write_analytic_policy(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let mut rng = SplitMix(SEED);
    let w = rng.draws(A * D);
    let u = rng.draws(D);
    let c = rng.draws(D);
    let k = rng.draws(D);
    let prefix = GraphProto {
        name: "analytic_prefix".into(),
        node: vec![
            node(
                "ReduceMean",
                &["image_0"],
                "mean",
                vec![onnx_proto::attr_int("keepdims", 0)],
            ),
            node("Mul", &["mean", "k"], "mk", vec![]),
            node("Add", &["mk", "c"], "ctx", vec![]),
        ],
        initializer: vec![
            onnx_proto::tensor_f32("k", &[D], k),
            onnx_proto::tensor_f32("c", &[D], c),
        ],
        input: vec![onnx_proto::fixed_value_info(
            "image_0",
            DataType::Float,
            &[1, 3, IMAGE, IMAGE],
        )],
        output: vec![onnx_proto::fixed_value_info("ctx", DataType::Float, &[D])],
        ..Default::default()
    };
    let step = GraphProto {
        name: "analytic_step".into(),
        node: vec![
            node("MatMul", &["x_t", "W"], "xw", vec![]),
            node("Mul", &["timestep", "u"], "tu", vec![]),
            node("Add", &["xw", "tu"], "pre0", vec![]),
            node("Add", &["pre0", "ctx"], "pre", vec![]),
            node("Tanh", &["pre"], "action_hidden", vec![]),
        ],
        initializer: vec![
            onnx_proto::tensor_f32("W", &[A, D], w),
            onnx_proto::tensor_f32("u", &[D], u),
        ],
        input: vec![
            onnx_proto::fixed_value_info("ctx", DataType::Float, &[D]),
            onnx_proto::fixed_value_info("x_t", DataType::Float, &[1, H, A]),
            onnx_proto::fixed_value_info("timestep", DataType::Float, &[1]),
        ],
        output: vec![onnx_proto::fixed_value_info(
            "action_hidden",
            DataType::Float,
            &[1, H, D],
        )],
        ..Default::default()
    };
    std::fs::write(dir.join("prefix.onnx"), onnx_proto::model_bytes(prefix)).unwrap();
    std::fs::write(dir.join("step.onnx"), onnx_proto::model_bytes(step)).unwrap();

    let mut rng = SplitMix(SEED + 100);
    let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let (wv, bv) = (bytes(&rng.draws(A * D)), bytes(&rng.draws(A)));
    let tensors = vec![
        (
            "action_proj.weight",
            TensorView::new(Dtype::F32, vec![A, D], &wv).unwrap(),
        ),
        (
            "action_proj.bias",
            TensorView::new(Dtype::F32, vec![A], &bv).unwrap(),
        ),
    ];
    safetensors::serialize_to_file(
        tensors,
        None::<HashMap<String, String>>,
        &dir.join("action_proj.safetensors"),
    )
    .unwrap();
    let manifest = serde_json::json!({
        "format": "failpatch-policy", "version": 1,
        "horizon": H, "action_dim": A, "hidden_dim": D, "num_steps": N, "n_exec": 4,
        "prefix": "prefix.onnx", "step": "step.onnx", "hidden_output": "action_hidden",
        "action_proj": "action_proj.safetensors",
        "observation": {
            "image_0": {"shape": [1, 3, IMAGE, IMAGE], "dtype": "f32"},
            "lang_tokens": {"shape": [1, LANG], "dtype": "i64"},
        },
        "norm": {"q01": vec![-1.0; 4], "q99": vec![1.5; 4]},
        "robot_action_dims": [0, 1, 2, 3, 4],
    });
    std::fs::write(dir.join("policy.json"), manifest.to_string()).unwrap();
}

/// The C plugin's config for this policy.
pub fn analytic_config() -> String {
    format!("seed={SEED};horizon={H};action_dim={A};hidden_dim={D}")
}

/// Compiles the C plugin `source` (relative to the repository root `root`) into the
/// shared library `out` with gcc; panics with gcc's output on failure.
pub fn gcc_plugin(root: &Path, source: &str, defines: &[&str], out: &Path) {
    let output = Command::new("gcc")
        .args([
            "-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC",
        ])
        .args(defines)
        .arg("-I")
        .arg(root.join("include"))
        .arg(root.join(source))
        .arg("-o")
        .arg(out)
        .arg("-lm")
        .output()
        .expect("gcc runs (scripts/test.sh installs it)");
    assert!(
        output.status.success(),
        "gcc {source} {defines:?}:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
}
