//! Generator of the pi0.5-shaped test policy (`tests/reference/TEST_POLICY.md`).
//!
//! Builds `prefix.onnx` / `step.onnx` as ONNX protobuf messages (opset 17, IR 8) with the
//! op patterns of a real pi0.5 export, plus `policy.json` (contract 2) and, for split
//! exports, `action_proj.safetensors`. Weights are seeded and deterministic: every variant
//! of one seed draws the same weights in the same order, so the split and ordinary exports
//! compute the same velocity.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use failpatch::onnx_proto::{
    self, attr_int, attr_ints, attr_tensor, fixed_value_info, model_bytes, tensor_f32, tensor_i64,
};
use safetensors::tensor::{Dtype, TensorView};
use serde_json::json;
use tract_onnx::pb::{tensor_proto::DataType, AttributeProto, GraphProto, TensorProto};

/// Shapes of the test policy (TEST_POLICY.md); `Default` = the table's defaults.
#[derive(Clone, Debug)]
pub struct TestPolicyOptions {
    /// Action horizon H.
    pub horizon: usize,
    /// Model action width A.
    pub action_dim: usize,
    /// Action-expert hidden width d (`action_hidden`).
    pub hidden_dim: usize,
    /// Denoising steps N (manifest `num_steps`).
    pub num_steps: usize,
    /// Prefix (VLM) width w.
    pub width: usize,
    /// Attention heads (= KV heads); `width` must be a multiple.
    pub heads: usize,
    /// Image side S (`image_0` is [1,3,S,S]).
    pub image: usize,
    /// Patch side P (S must be a multiple).
    pub patch: usize,
    /// Language tokens T.
    pub lang: usize,
    /// Vocabulary size V.
    pub vocab: usize,
    /// Action-expert MLP width.
    pub mlp: usize,
    /// Sin/cos time embedding width (even, at least 4).
    pub time: usize,
    /// Seed of the weights and of the normalisation quantiles.
    pub seed: u64,
    /// Which export layout to write.
    pub variant: TestPolicyVariant,
}

impl TestPolicyOptions {
    /// Small shapes for quick checks (H = 8, A = 6, d = 64, N = 4, 32x32 image).
    pub fn small() -> Self {
        Self {
            horizon: 8,
            action_dim: 6,
            hidden_dim: 64,
            num_steps: 4,
            width: 32,
            heads: 2,
            image: 32,
            patch: 8,
            lang: 5,
            vocab: 256,
            mlp: 32,
            time: 16,
            ..Self::default()
        }
    }
}

impl Default for TestPolicyOptions {
    fn default() -> Self {
        Self {
            horizon: 50,
            action_dim: 32,
            hidden_dim: 1024,
            num_steps: 10,
            width: 128,
            heads: 2,
            image: 224,
            patch: 16,
            lang: 48,
            vocab: 256,
            mlp: 256,
            time: 128,
            seed: 0,
            variant: TestPolicyVariant::Split,
        }
    }
}

/// Export layout of the test policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TestPolicyVariant {
    /// `prefix.onnx` + `step.onnx` ending in `action_hidden` + `action_proj.safetensors`.
    Split,
    /// The step graph ends in `Reshape -> Gemm(transB=1) -> Reshape` and outputs `v_t`.
    OrdinaryGemm,
    /// The step graph ends in `MatMul [d,A] -> Add b` and outputs `v_t`.
    OrdinaryMatMul,
    /// No `prefix.onnx`: the step graph takes the observation (split projection).
    NoPrefix,
}

/// Why the test policy could not be written.
#[derive(Debug, thiserror::Error)]
pub enum TestPolicyError {
    /// Creating the directory or writing a file failed.
    #[error("cannot write {}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The shapes are inconsistent (zero, not divisible, too large).
    #[error("invalid test policy options: {0}")]
    InvalidOptions(String),
}

/// Writes policy.json, step.onnx, prefix.onnx (unless NoPrefix), action_proj.safetensors
/// (Split/NoPrefix) into `dir` (created if missing).
pub fn write_test_policy(dir: &Path, options: &TestPolicyOptions) -> Result<(), TestPolicyError> {
    let dims = Dims::new(options)?;
    let weights = Weights::draw(&dims, options.seed);
    let io = |path: PathBuf| move |source| TestPolicyError::Io { path, source };
    std::fs::create_dir_all(dir).map_err(io(dir.to_path_buf()))?;

    let variant = options.variant;
    let has_prefix = variant != TestPolicyVariant::NoPrefix;
    let split = matches!(
        variant,
        TestPolicyVariant::Split | TestPolicyVariant::NoPrefix
    );

    if has_prefix {
        let path = dir.join("prefix.onnx");
        let bytes = model_bytes(build_prefix_graph(&dims, &weights));
        std::fs::write(&path, bytes).map_err(io(path.clone()))?;
    }
    let path = dir.join("step.onnx");
    let bytes = model_bytes(build_step_graph(&dims, &weights, variant));
    std::fs::write(&path, bytes).map_err(io(path.clone()))?;

    if split {
        let path = dir.join("action_proj.safetensors");
        write_action_proj(&path, &dims, &weights)?;
    }

    let path = dir.join("policy.json");
    let manifest = manifest(&dims, &weights, options, has_prefix, split);
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| TestPolicyError::InvalidOptions(format!("manifest: {e}")))?;
    std::fs::write(&path, text + "\n").map_err(io(path.clone()))?;
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Shapes and weights

/// Validated shapes, with the derived sizes.
struct Dims {
    h: usize,
    a: usize,
    d: usize,
    w: usize,
    heads: usize,
    head_dim: usize,
    s: usize,
    p: usize,
    /// Image patches, (S/P)^2.
    n_img: usize,
    t: usize,
    v: usize,
    mlp: usize,
    time: usize,
    /// Prefix tokens, n_img + T.
    tp: usize,
    num_steps: usize,
}

/// Largest number of f32 values in the whole policy (protobuf messages stay < 2 GiB).
const MAX_PARAMS: usize = 1 << 28;

impl Dims {
    fn new(o: &TestPolicyOptions) -> Result<Self, TestPolicyError> {
        let bad = |m: String| Err(TestPolicyError::InvalidOptions(m));
        let named = [
            ("horizon", o.horizon),
            ("action_dim", o.action_dim),
            ("hidden_dim", o.hidden_dim),
            ("num_steps", o.num_steps),
            ("width", o.width),
            ("heads", o.heads),
            ("image", o.image),
            ("patch", o.patch),
            ("lang", o.lang),
            ("vocab", o.vocab),
            ("mlp", o.mlp),
            ("time", o.time),
        ];
        if let Some((name, _)) = named.iter().find(|(_, v)| *v == 0) {
            return bad(format!("{name} must be positive"));
        }
        if !o.width.is_multiple_of(o.heads) {
            return bad(format!(
                "width {} is not a multiple of heads {}",
                o.width, o.heads
            ));
        }
        if !o.image.is_multiple_of(o.patch) {
            return bad(format!(
                "image {} is not a multiple of patch {}",
                o.image, o.patch
            ));
        }
        if o.time < 4 || !o.time.is_multiple_of(2) {
            return bad(format!("time {} must be even and at least 4", o.time));
        }
        let side = o.image / o.patch;
        let params = (|| {
            let n_img = side.checked_mul(side)?;
            let tp = n_img.checked_add(o.lang)?;
            let pp = o.patch.checked_mul(o.patch)?.checked_mul(3)?;
            let terms = [
                pp.checked_mul(o.width)?,
                o.vocab.checked_mul(o.width)?,
                tp.checked_mul(o.width)?,
                o.width.checked_mul(o.width)?.checked_mul(2)?,
                o.action_dim.checked_mul(o.hidden_dim)?.checked_mul(2)?,
                o.time.checked_mul(o.hidden_dim)?.checked_mul(2)?,
                o.hidden_dim.checked_mul(o.width)?.checked_mul(4)?,
                o.hidden_dim.checked_mul(o.mlp)?.checked_mul(2)?,
                o.image.checked_mul(o.image)?.checked_mul(3)?,
                o.horizon
                    .checked_mul(tp.checked_add(o.horizon)?)?
                    .checked_mul(o.heads)?,
            ];
            terms.iter().try_fold(0usize, |acc, x| acc.checked_add(*x))
        })();
        match params {
            Some(n) if n <= MAX_PARAMS => {}
            _ => return bad(format!("shapes too large (more than {MAX_PARAMS} values)")),
        }
        let n_img = side * side;
        Ok(Self {
            h: o.horizon,
            a: o.action_dim,
            d: o.hidden_dim,
            w: o.width,
            heads: o.heads,
            head_dim: o.width / o.heads,
            s: o.image,
            p: o.patch,
            n_img,
            t: o.lang,
            v: o.vocab,
            mlp: o.mlp,
            time: o.time,
            tp: n_img + o.lang,
            num_steps: o.num_steps,
        })
    }
}

/// SplitMix64 with Box-Muller normals: small, seeded, reproducible.
struct Rng {
    state: u64,
    spare: Option<f64>,
}

impl Rng {
    fn new(seed: u64) -> Self {
        Self {
            state: seed,
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in the open interval (0, 1).
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let r = (-2.0 * self.uniform().ln()).sqrt();
        let theta = 2.0 * std::f64::consts::PI * self.uniform();
        self.spare = Some(r * theta.sin());
        r * theta.cos()
    }

    /// `n` values of N(0, std^2).
    fn normals(&mut self, n: usize, std: f64) -> Vec<f32> {
        (0..n).map(|_| (self.normal() * std) as f32).collect()
    }

    /// `n` values of N(0, 1/fan_in).
    fn dense(&mut self, n: usize, fan_in: usize) -> Vec<f32> {
        self.normals(n, 1.0 / (fan_in as f64).sqrt())
    }
}

/// All weights, row-major, in the layout of the graphs (MatMul weights are [in, out]).
struct Weights {
    patch_w: Vec<f32>,
    patch_b: Vec<f32>,
    embed: Vec<f32>,
    pos: Vec<f32>,
    prefix_norm: Vec<f32>,
    prefix_wk: Vec<f32>,
    prefix_wv: Vec<f32>,
    in_w: Vec<f32>,
    in_b: Vec<f32>,
    time_w: Vec<f32>,
    time_b: Vec<f32>,
    wq: Vec<f32>,
    wk: Vec<f32>,
    wv: Vec<f32>,
    wo: Vec<f32>,
    mlp_norm: Vec<f32>,
    w1: Vec<f32>,
    w2: Vec<f32>,
    final_norm: Vec<f32>,
    /// `action_proj.weight` [A,d].
    proj_w: Vec<f32>,
    /// `action_proj.bias` [A].
    proj_b: Vec<f32>,
    q01: Vec<f32>,
    q99: Vec<f32>,
}

impl Weights {
    /// Draws every tensor in one fixed order, whatever the variant.
    fn draw(k: &Dims, seed: u64) -> Self {
        let mut r = Rng::new(seed);
        let pp = 3 * k.p * k.p;
        let patch_w = r.dense(pp * k.w, pp);
        let patch_b = r.dense(k.w, pp);
        let embed = r.dense(k.v * k.w, k.w);
        let pos = r.dense(k.tp * k.w, k.w);
        let prefix_norm = r.normals(k.w, 0.1);
        let prefix_wk = r.dense(k.w * k.w, k.w);
        let prefix_wv = r.dense(k.w * k.w, k.w);
        let in_w = r.dense(k.a * k.d, k.a);
        let in_b = r.dense(k.d, k.a);
        let time_w = r.dense(k.time * 2 * k.d, k.time);
        let time_b = r.dense(2 * k.d, k.time);
        let wq = r.dense(k.d * k.w, k.d);
        let wk = r.dense(k.d * k.w, k.d);
        let wv = r.dense(k.d * k.w, k.d);
        let wo = r.dense(k.w * k.d, k.w);
        let mlp_norm = r.normals(k.d, 0.1);
        let w1 = r.dense(k.d * k.mlp, k.d);
        let w2 = r.dense(k.mlp * k.d, k.mlp);
        let final_norm = r.normals(k.d, 0.1);
        let proj_w = r.dense(k.a * k.d, k.d);
        let proj_b = r.dense(k.a, k.d);
        let mut q01 = Vec::with_capacity(k.a);
        let mut q99 = Vec::with_capacity(k.a);
        for _ in 0..k.a {
            let centre = 0.2 * r.normal();
            q01.push((centre - 0.1 - r.uniform()) as f32);
            q99.push((centre + 0.1 + r.uniform()) as f32);
        }
        Self {
            patch_w,
            patch_b,
            embed,
            pos,
            prefix_norm,
            prefix_wk,
            prefix_wv,
            in_w,
            in_b,
            time_w,
            time_b,
            wq,
            wk,
            wv,
            wo,
            mlp_norm,
            w1,
            w2,
            final_norm,
            proj_w,
            proj_b,
            q01,
            q99,
        }
    }

    /// `action_proj.weight` transposed to [d,A] (the ordinary MatMul layout).
    fn proj_w_t(&self, k: &Dims) -> Vec<f32> {
        let mut t = vec![0.0; k.a * k.d];
        for i in 0..k.a {
            for j in 0..k.d {
                t[j * k.a + i] = self.proj_w[i * k.d + j];
            }
        }
        t
    }
}

// ---------------------------------------------------------------------------------------
// ONNX protobuf building

/// Accumulates nodes, initializers and graph inputs/outputs; names intermediate tensors
/// `/{scope}/{Op}_{n}_output_0` as the PyTorch exporter does.
struct GraphBuilder {
    graph: GraphProto,
    scope: &'static str,
    counter: usize,
}

impl GraphBuilder {
    fn new(name: &str) -> Self {
        Self {
            graph: GraphProto {
                name: name.into(),
                ..Default::default()
            },
            scope: "",
            counter: 0,
        }
    }

    fn fresh(&mut self, op: &str) -> String {
        self.counter += 1;
        format!("/{}/{}_{}", self.scope, op, self.counter)
    }

    /// Adds a node with explicit output names.
    fn node(&mut self, op: &str, inputs: &[&str], outputs: &[&str], attrs: Vec<AttributeProto>) {
        let name = self.fresh(op);
        self.graph
            .node
            .push(onnx_proto::node(name, op, inputs, outputs, attrs));
    }

    /// Adds a one-output node and returns its (fresh) output name.
    fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        let out = format!("{}_output_0", self.fresh(op));
        self.node(op, inputs, &[&out], attrs);
        out
    }

    fn initializer_f32(&mut self, name: &str, dims: &[usize], values: Vec<f32>) -> String {
        debug_assert_eq!(dims.iter().product::<usize>(), values.len());
        self.graph.initializer.push(tensor_f32(name, dims, values));
        name.to_string()
    }

    /// A `Constant` node holding `t`; returns its output.
    fn constant(&mut self, t: TensorProto) -> String {
        self.op("Constant", &[], vec![attr_tensor("value", t)])
    }

    fn const_i64(&mut self, dims: &[usize], values: &[i64]) -> String {
        self.constant(tensor_i64("", dims, values))
    }

    fn const_f32(&mut self, dims: &[usize], values: Vec<f32>) -> String {
        self.constant(tensor_f32("", dims, values))
    }

    fn scalar_f32(&mut self, value: f32) -> String {
        self.const_f32(&[], vec![value])
    }

    fn input(&mut self, name: &str, elem: DataType, dims: &[usize]) -> String {
        self.graph.input.push(fixed_value_info(name, elem, dims));
        name.to_string()
    }

    fn output(&mut self, name: &str, elem: DataType, dims: &[usize]) {
        self.graph.output.push(fixed_value_info(name, elem, dims));
    }

    /// `Reshape(x, shape)` with the shape as a Constant.
    fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.const_i64(&[shape.len()], shape);
        self.op("Reshape", &[x, &s], vec![])
    }

    fn transpose(&mut self, x: &str, perm: &[i64]) -> String {
        self.op("Transpose", &[x], vec![attr_ints("perm", perm)])
    }

    /// `RMSNorm(x)` over the last axis, times `(1 + weight)` when a weight is given.
    fn rms_norm(&mut self, x: &str, weight: Option<&str>) -> String {
        self.rms_norm_to(x, weight, None)
    }

    /// [`Self::rms_norm`], its last node writing `out` when given.
    fn rms_norm_to(&mut self, x: &str, weight: Option<&str>, out: Option<&str>) -> String {
        let two = self.scalar_f32(2.0);
        let sq = self.op("Pow", &[x, &two], vec![]);
        let mean = self.op(
            "ReduceMean",
            &[&sq],
            vec![attr_ints("axes", &[-1]), attr_int("keepdims", 1)],
        );
        let eps = self.scalar_f32(1e-6);
        let var = self.op("Add", &[&mean, &eps], vec![]);
        let rms = self.op("Sqrt", &[&var], vec![]);
        let (op, a, b) = match weight {
            None => ("Div", x.to_string(), rms),
            Some(w) => {
                let normed = self.op("Div", &[x, &rms], vec![]);
                let one = self.scalar_f32(1.0);
                let gain = self.op("Add", &[&one, w], vec![]);
                ("Mul", normed, gain)
            }
        };
        match out {
            Some(out) => {
                self.node(op, &[&a, &b], &[out], vec![]);
                out.to_string()
            }
            None => self.op(op, &[&a, &b], vec![]),
        }
    }

    /// `MatMul(x, W)` (+ `b` when given).
    fn linear(&mut self, x: &str, w: &str, b: Option<&str>) -> String {
        let y = self.op("MatMul", &[x, w], vec![]);
        match b {
            None => y,
            Some(b) => self.op("Add", &[&y, b], vec![]),
        }
    }

    /// `[1,L,w] -> [1,heads,L,head_dim]`.
    fn split_heads(&mut self, x: &str, k: &Dims, len: usize) -> String {
        let r = self.reshape(x, &[1, len as i64, k.heads as i64, k.head_dim as i64]);
        self.transpose(&r, &[0, 2, 1, 3])
    }

    fn finish(self) -> GraphProto {
        self.graph
    }
}

// ---------------------------------------------------------------------------------------
// The graphs

const IMAGE: &str = "image_0";
const IMAGE_MASK: &str = "image_0_mask";
const LANG: &str = "lang_tokens";
const LANG_MASK: &str = "lang_mask";
const PAST_KEYS: &str = "past_keys";
const PAST_VALUES: &str = "past_values";
const PREFIX_MASK: &str = "prefix_mask";
const X_T: &str = "x_t";
const TIMESTEP: &str = "timestep";
const HIDDEN: &str = "action_hidden";
const V_T: &str = "v_t";
/// The masked-score fill of exported attention (a large negative f32, as exporters emit).
const MASK_FILL: f32 = -2.381_976_3e38;

fn observation_inputs(g: &mut GraphBuilder, k: &Dims) {
    g.input(IMAGE, DataType::Float, &[1, 3, k.s, k.s]);
    g.input(IMAGE_MASK, DataType::Bool, &[1]);
    g.input(LANG, DataType::Int64, &[1, k.t]);
    g.input(LANG_MASK, DataType::Bool, &[1, k.t]);
}

/// The prefix computation from the observation inputs to the named tensors
/// `past_keys`, `past_values`, `prefix_mask`.
fn prefix_body(g: &mut GraphBuilder, k: &Dims, wt: &Weights) {
    g.scope = "prefix";
    let (s, p, side) = (k.s as i64, k.p as i64, (k.s / k.p) as i64);
    let pp = 3 * k.p * k.p;

    // 1. Image patches.
    let r = g.reshape(IMAGE, &[1, 3, side, p, side, p]);
    let tr = g.transpose(&r, &[0, 2, 4, 1, 3, 5]);
    let patches = g.reshape(&tr, &[1, k.n_img as i64, pp as i64]);
    debug_assert_eq!(s, side * p);
    let pw = g.initializer_f32("prefix.patch_embed.weight", &[pp, k.w], wt.patch_w.clone());
    let pb = g.initializer_f32("prefix.patch_embed.bias", &[k.w], wt.patch_b.clone());
    let img = g.linear(&patches, &pw, Some(&pb));

    // 2. Language.
    let emb = g.initializer_f32("prefix.embed_tokens.weight", &[k.v, k.w], wt.embed.clone());
    let tok = g.op("Gather", &[&emb, LANG], vec![attr_int("axis", 0)]);
    let scale = g.scalar_f32((k.w as f32).sqrt());
    let lang = g.op("Mul", &[&tok, &scale], vec![]);

    // 3. Tokens.
    let x = g.op("Concat", &[&img, &lang], vec![attr_int("axis", 1)]);

    // 4. Pad mask.
    let m = g.reshape(IMAGE_MASK, &[1, 1]);
    let shape = g.const_i64(&[2], &[1, k.n_img as i64]);
    let img_mask = g.op("Expand", &[&m, &shape], vec![]);
    g.node(
        "Concat",
        &[&img_mask, LANG_MASK],
        &[PREFIX_MASK],
        vec![attr_int("axis", 1)],
    );

    // 5. Positions.
    let mask_i = g.op(
        "Cast",
        &[PREFIX_MASK],
        vec![attr_int("to", DataType::Int64 as i64)],
    );
    let axis = g.constant(TensorProto {
        data_type: DataType::Int32 as i32,
        int32_data: vec![1],
        ..Default::default()
    });
    let cum = g.op("CumSum", &[&mask_i, &axis], vec![]);
    let one = g.const_i64(&[], &[1]);
    let pos0 = g.op("Sub", &[&cum, &one], vec![]);
    let zero = g.const_i64(&[], &[0]);
    let positions = g.op("Max", &[&pos0, &zero], vec![]);
    let table = g.initializer_f32("prefix.position_embedding", &[k.tp, k.w], wt.pos.clone());
    let pos = g.op("Gather", &[&table, &positions], vec![attr_int("axis", 0)]);
    let x = g.op("Add", &[&x, &pos], vec![]);

    // 6. RMSNorm.
    let nw = g.initializer_f32("prefix.norm.weight", &[k.w], wt.prefix_norm.clone());
    let xn = g.rms_norm(&x, Some(&nw));

    // 7. K, V cache (L = 1 stacked layer).
    let axes = g.const_i64(&[1], &[0]);
    for (name, out, w) in [
        ("prefix.k_proj.weight", PAST_KEYS, &wt.prefix_wk),
        ("prefix.v_proj.weight", PAST_VALUES, &wt.prefix_wv),
    ] {
        let w = g.initializer_f32(name, &[k.w, k.w], w.clone());
        let y = g.linear(&xn, &w, None);
        let y = g.split_heads(&y, k, k.tp);
        g.node("Unsqueeze", &[&y, &axes], &[out], vec![]);
    }
}

fn build_prefix_graph(k: &Dims, wt: &Weights) -> GraphProto {
    let mut g = GraphBuilder::new("prefix");
    observation_inputs(&mut g, k);
    prefix_body(&mut g, k, wt);
    let kv = [1, 1, k.heads, k.tp, k.head_dim];
    g.output(PAST_KEYS, DataType::Float, &kv);
    g.output(PAST_VALUES, DataType::Float, &kv);
    g.output(PREFIX_MASK, DataType::Bool, &[1, k.tp]);
    g.finish()
}

/// pi0's sinusoidal time embedding factors `2 pi / period_i`, i < time/2.
fn time_freqs(time: usize) -> Vec<f32> {
    let half = time / 2;
    let (min_p, max_p) = (4e-3f64, 4.0f64);
    (0..half)
        .map(|i| {
            let frac = i as f64 / (half - 1) as f64;
            let period = min_p * (max_p / min_p).powf(frac);
            (2.0 * std::f64::consts::PI / period) as f32
        })
        .collect()
}

fn build_step_graph(k: &Dims, wt: &Weights, variant: TestPolicyVariant) -> GraphProto {
    let mut g = GraphBuilder::new("step");
    let kv = [1, 1, k.heads, k.tp, k.head_dim];
    if variant == TestPolicyVariant::NoPrefix {
        observation_inputs(&mut g, k);
        prefix_body(&mut g, k, wt);
    } else {
        g.input(PAST_KEYS, DataType::Float, &kv);
        g.input(PAST_VALUES, DataType::Float, &kv);
        g.input(PREFIX_MASK, DataType::Bool, &[1, k.tp]);
    }
    g.input(X_T, DataType::Float, &[1, k.h, k.a]);
    g.input(TIMESTEP, DataType::Float, &[1]);
    let (h, d) = (k.h, k.d);

    // 1. Action embedding.
    g.scope = "action_in_proj";
    let w = g.initializer_f32("action_in_proj.weight", &[k.a, d], wt.in_w.clone());
    let b = g.initializer_f32("action_in_proj.bias", &[d], wt.in_b.clone());
    let e = g.linear(X_T, &w, Some(&b));

    // 2. Time embedding -> scale, shift.
    g.scope = "time_mlp";
    let t = g.reshape(TIMESTEP, &[1, 1]);
    let freqs = g.const_f32(&[k.time / 2], time_freqs(k.time));
    let angle = g.op("Mul", &[&t, &freqs], vec![]);
    let sin = g.op("Sin", &[&angle], vec![]);
    let cos = g.op("Cos", &[&angle], vec![]);
    let temb = g.op("Concat", &[&sin, &cos], vec![attr_int("axis", -1)]);
    let w = g.initializer_f32("time_mlp.weight", &[k.time, 2 * d], wt.time_w.clone());
    let b = g.initializer_f32("time_mlp.bias", &[2 * d], wt.time_b.clone());
    let cond = g.linear(&temb, &w, Some(&b));
    let split = g.const_i64(&[2], &[d as i64, d as i64]);
    let (scale, shift) = (
        g.fresh("Split") + "_output_0",
        g.fresh("Split") + "_output_1",
    );
    g.node(
        "Split",
        &[&cond, &split],
        &[&scale, &shift],
        vec![attr_int("axis", -1)],
    );

    // 3. adaRMS.
    g.scope = "input_layernorm";
    let n = g.rms_norm(&e, None);
    let one = g.scalar_f32(1.0);
    let gain = g.op("Add", &[&one, &scale], vec![]);
    let n = g.op("Mul", &[&n, &gain], vec![]);
    let n = g.op("Add", &[&n, &shift], vec![]);

    // 4. Attention over prefix + action tokens.
    g.scope = "self_attn";
    let mut proj = Vec::new();
    for (name, w) in [
        ("self_attn.q_proj.weight", &wt.wq),
        ("self_attn.k_proj.weight", &wt.wk),
        ("self_attn.v_proj.weight", &wt.wv),
    ] {
        let w = g.initializer_f32(name, &[d, k.w], w.clone());
        let y = g.linear(&n, &w, None);
        proj.push(g.split_heads(&y, k, h));
    }
    let axes = g.const_i64(&[1], &[0]);
    let past_k = g.op("Squeeze", &[PAST_KEYS, &axes], vec![]);
    let key = g.op("Concat", &[&past_k, &proj[1]], vec![attr_int("axis", 2)]);
    let past_v = g.op("Squeeze", &[PAST_VALUES, &axes], vec![]);
    let value = g.op("Concat", &[&past_v, &proj[2]], vec![attr_int("axis", 2)]);
    let key_t = g.transpose(&key, &[0, 1, 3, 2]);
    let scores = g.op("MatMul", &[&proj[0], &key_t], vec![]);
    let inv = g.scalar_f32(1.0 / (k.head_dim as f32).sqrt());
    let scores = g.op("Mul", &[&scores, &inv], vec![]);

    let truth = g.constant(TensorProto {
        dims: vec![1, 1],
        data_type: DataType::Bool as i32,
        int32_data: vec![1],
        ..Default::default()
    });
    let shape = g.const_i64(&[2], &[1, h as i64]);
    let action_mask = g.op("Expand", &[&truth, &shape], vec![]);
    let mask = g.op(
        "Concat",
        &[PREFIX_MASK, &action_mask],
        vec![attr_int("axis", 1)],
    );
    let mask = g.op(
        "Cast",
        &[&mask],
        vec![attr_int("to", DataType::Int64 as i64)],
    );
    let one_i = g.const_i64(&[], &[1]);
    let mask = g.op("Equal", &[&mask, &one_i], vec![]);
    let mask = g.reshape(&mask, &[1, 1, 1, (k.tp + h) as i64]);
    let fill = g.scalar_f32(MASK_FILL);
    let scores = g.op("Where", &[&mask, &scores, &fill], vec![]);
    let probs = g.op("Softmax", &[&scores], vec![attr_int("axis", -1)]);
    let ctx = g.op("MatMul", &[&probs, &value], vec![]);
    let ctx = g.transpose(&ctx, &[0, 2, 1, 3]);
    let ctx = g.reshape(&ctx, &[1, h as i64, k.w as i64]);
    let wo = g.initializer_f32("self_attn.o_proj.weight", &[k.w, d], wt.wo.clone());
    let attn = g.linear(&ctx, &wo, None);
    let hs = g.op("Add", &[&e, &attn], vec![]);

    // 5. MLP with exact GELU.
    g.scope = "mlp";
    let nw = g.initializer_f32("post_attention_layernorm.weight", &[d], wt.mlp_norm.clone());
    let m = g.rms_norm(&hs, Some(&nw));
    let w1 = g.initializer_f32("mlp.up_proj.weight", &[d, k.mlp], wt.w1.clone());
    let up = g.linear(&m, &w1, None);
    let sqrt2 = g.scalar_f32(std::f32::consts::SQRT_2);
    let z = g.op("Div", &[&up, &sqrt2], vec![]);
    let erf = g.op("Erf", &[&z], vec![]);
    let one = g.scalar_f32(1.0);
    let erf1 = g.op("Add", &[&erf, &one], vec![]);
    let xe = g.op("Mul", &[&up, &erf1], vec![]);
    let half = g.scalar_f32(0.5);
    let gelu = g.op("Mul", &[&xe, &half], vec![]);
    let w2 = g.initializer_f32("mlp.down_proj.weight", &[k.mlp, d], wt.w2.clone());
    let down = g.linear(&gelu, &w2, None);
    let hs = g.op("Add", &[&hs, &down], vec![]);

    // 6. Final norm -> action_hidden.
    g.scope = "norm";
    let fw = g.initializer_f32("norm.weight", &[d], wt.final_norm.clone());
    g.rms_norm_to(&hs, Some(&fw), Some(HIDDEN));

    g.scope = "action_out_proj";
    match variant {
        TestPolicyVariant::Split | TestPolicyVariant::NoPrefix => {
            g.output(HIDDEN, DataType::Float, &[1, h, d]);
        }
        TestPolicyVariant::OrdinaryGemm => {
            let flat = g.reshape(HIDDEN, &[h as i64, d as i64]);
            let w = g.initializer_f32("action_out_proj.weight", &[k.a, d], wt.proj_w.clone());
            let b = g.initializer_f32("action_out_proj.bias", &[k.a], wt.proj_b.clone());
            let v = g.op("Gemm", &[&flat, &w, &b], vec![attr_int("transB", 1)]);
            let shape = g.const_i64(&[3], &[1, h as i64, k.a as i64]);
            g.node("Reshape", &[&v, &shape], &[V_T], vec![]);
            g.output(V_T, DataType::Float, &[1, h, k.a]);
        }
        TestPolicyVariant::OrdinaryMatMul => {
            let w = g.initializer_f32("action_out_proj.weight", &[d, k.a], wt.proj_w_t(k));
            let b = g.initializer_f32("action_out_proj.bias", &[k.a], wt.proj_b.clone());
            let v = g.op("MatMul", &[HIDDEN, &w], vec![]);
            g.node("Add", &[&v, &b], &[V_T], vec![]);
            g.output(V_T, DataType::Float, &[1, h, k.a]);
        }
    }
    g.finish()
}

// ---------------------------------------------------------------------------------------
// Side files

fn write_action_proj(path: &Path, k: &Dims, wt: &Weights) -> Result<(), TestPolicyError> {
    let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let (w, b) = (bytes(&wt.proj_w), bytes(&wt.proj_b));
    let st = |e: safetensors::SafeTensorError| TestPolicyError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    };
    let tensors = vec![
        (
            "action_proj.weight",
            TensorView::new(Dtype::F32, vec![k.a, k.d], &w).map_err(st)?,
        ),
        (
            "action_proj.bias",
            TensorView::new(Dtype::F32, vec![k.a], &b).map_err(st)?,
        ),
    ];
    safetensors::serialize_to_file(tensors, None::<HashMap<String, String>>, path).map_err(st)
}

fn manifest(
    k: &Dims,
    wt: &Weights,
    o: &TestPolicyOptions,
    has_prefix: bool,
    split: bool,
) -> serde_json::Value {
    let mut m = json!({
        "format": "failpatch-policy",
        "version": 1,
        "horizon": k.h,
        "action_dim": k.a,
        "hidden_dim": k.d,
        "num_steps": k.num_steps,
        "n_exec": 25.min(k.h),
        "prefix": if has_prefix { json!("prefix.onnx") } else { serde_json::Value::Null },
        "step": "step.onnx",
        "hidden_output": HIDDEN,
        "observation": {
            IMAGE: {"shape": [1, 3, k.s, k.s], "dtype": "f32"},
            IMAGE_MASK: {"shape": [1], "dtype": "bool"},
            LANG: {"shape": [1, k.t], "dtype": "i64"},
            LANG_MASK: {"shape": [1, k.t], "dtype": "bool"},
        },
        "norm": {"q01": wt.q01, "q99": wt.q99},
        "robot_action_dims": (0..o.action_dim.min(14)).collect::<Vec<_>>(),
    });
    if split {
        m["action_proj"] = json!("action_proj.safetensors");
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;
    use tract_onnx::pb::{ModelProto, NodeProto};
    use tract_onnx::prelude::*;

    const ALL: [TestPolicyVariant; 4] = [
        TestPolicyVariant::Split,
        TestPolicyVariant::OrdinaryGemm,
        TestPolicyVariant::OrdinaryMatMul,
        TestPolicyVariant::NoPrefix,
    ];

    fn small(variant: TestPolicyVariant) -> TestPolicyOptions {
        TestPolicyOptions {
            horizon: 8,
            action_dim: 6,
            hidden_dim: 64,
            num_steps: 3,
            width: 32,
            heads: 2,
            image: 32,
            patch: 8,
            lang: 5,
            vocab: 16,
            mlp: 32,
            time: 16,
            seed: 7,
            variant,
        }
    }

    fn prefix_len(o: &TestPolicyOptions) -> usize {
        (o.image / o.patch).pow(2) + o.lang
    }

    fn runnable(proto: &ModelProto) -> TractResult<Arc<TypedRunnableModel>> {
        tract_onnx::onnx()
            .model_for_proto_model(proto)?
            .into_optimized()?
            .into_runnable()
    }

    fn read_proto(path: &Path) -> TractResult<ModelProto> {
        Ok(ModelProto::decode(std::fs::read(path)?.as_slice())?)
    }

    /// Workaround for tract 0.23.10, which types `Cast(to = INT64)` as TDim and then
    /// cannot evaluate `CumSum` on TDim ("TDim is not a number"): cast to INT32 before
    /// the CumSum and back to INT64 after it.
    fn cumsum_via_i32(proto: &mut ModelProto) {
        let Some(graph) = proto.graph.as_mut() else {
            return;
        };
        let cumsums: Vec<(String, String)> = graph
            .node
            .iter()
            .filter(|n| n.op_type == "CumSum")
            .map(|n| (n.input[0].clone(), n.output[0].clone()))
            .collect();
        for (input, output) in cumsums {
            for n in graph.node.iter_mut() {
                if n.op_type == "Cast" && n.output[0] == input {
                    n.attribute[0].i = DataType::Int32 as i64;
                }
                if n.op_type == "CumSum" && n.output[0] == output {
                    n.output[0] = format!("{output}_i32");
                }
            }
            let pos = graph
                .node
                .iter()
                .position(|n| n.output[0] == format!("{output}_i32"));
            let cast = NodeProto {
                name: format!("{output}_cast"),
                op_type: "Cast".into(),
                input: vec![format!("{output}_i32")],
                output: vec![output],
                attribute: vec![attr_int("to", DataType::Int64 as i64)],
                ..Default::default()
            };
            graph.node.insert(pos.map_or(0, |p| p + 1), cast);
        }
    }

    /// The observation tensors, `x_t` and `timestep` of one seeded call (the last
    /// language token is padding).
    fn inputs(o: &TestPolicyOptions) -> TractResult<(TVec<TValue>, TValue, TValue)> {
        let mut r = Rng::new(99);
        let image = r.normals(3 * o.image * o.image, 1.0);
        let tokens: Vec<i64> = (0..o.lang)
            .map(|i| ((i * 5 + 3) % o.vocab) as i64)
            .collect();
        let lang_mask: Vec<bool> = (0..o.lang).map(|i| i + 1 < o.lang).collect();
        let obs = tvec![
            Tensor::from_shape(&[1, 3, o.image, o.image], &image)?.into_tvalue(),
            Tensor::from_shape(&[1], &[true])?.into_tvalue(),
            Tensor::from_shape(&[1, o.lang], &tokens)?.into_tvalue(),
            Tensor::from_shape(&[1, o.lang], &lang_mask)?.into_tvalue(),
        ];
        let x = r.normals(o.horizon * o.action_dim, 1.0);
        let x = Tensor::from_shape(&[1, o.horizon, o.action_dim], &x)?.into_tvalue();
        let t = Tensor::from_shape(&[1], &[0.7f32])?.into_tvalue();
        Ok((obs, x, t))
    }

    /// Seeded stand-ins for the prefix outputs (two padded prefix tokens).
    fn synthetic_prefix(o: &TestPolicyOptions) -> TractResult<TVec<TValue>> {
        let tp = prefix_len(o);
        let kv = [1, 1, o.heads, tp, o.width / o.heads];
        let mut r = Rng::new(5);
        let n = kv.iter().product();
        let mask: Vec<bool> = (0..tp).map(|i| i + 2 < tp).collect();
        Ok(tvec![
            Tensor::from_shape(&kv, &r.normals(n, 1.0))?.into_tvalue(),
            Tensor::from_shape(&kv, &r.normals(n, 1.0))?.into_tvalue(),
            Tensor::from_shape(&[1, tp], &mask)?.into_tvalue(),
        ])
    }

    fn run_step(
        step: &ModelProto,
        mut feed: TVec<TValue>,
        o: &TestPolicyOptions,
    ) -> TractResult<Vec<f32>> {
        let (_, x, t) = inputs(o)?;
        feed.push(x);
        feed.push(t);
        let out = runnable(step)?.run(feed)?;
        assert_eq!(out.len(), 1);
        let split = matches!(
            o.variant,
            TestPolicyVariant::Split | TestPolicyVariant::NoPrefix
        );
        let width = if split { o.hidden_dim } else { o.action_dim };
        assert_eq!(out[0].shape(), &[1, o.horizon, width], "{:?}", o.variant);
        let values: Vec<f32> = out[0]
            .to_plain_array_view::<f32>()?
            .iter()
            .copied()
            .collect();
        assert!(values.iter().all(|v| v.is_finite()), "{:?}", o.variant);
        Ok(values)
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    /// `Z W^T + b` with W, b read from `action_proj.safetensors`.
    fn project(dir: &Path, o: &TestPolicyOptions, z: &[f32]) -> TractResult<Vec<f32>> {
        let bytes = std::fs::read(dir.join("action_proj.safetensors"))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)?;
        let f32s = |name: &str| -> TractResult<Vec<f32>> {
            let t = st.tensor(name)?;
            assert_eq!(t.dtype(), Dtype::F32);
            let le = |c: &[u8]| f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            Ok(t.data().chunks_exact(4).map(le).collect())
        };
        let (w, b) = (f32s("action_proj.weight")?, f32s("action_proj.bias")?);
        let (a, d) = (o.action_dim, o.hidden_dim);
        assert_eq!((w.len(), b.len()), (a * d, a));
        Ok((0..o.horizon * a)
            .map(|i| {
                let (row, col) = (i / a, i % a);
                b[col] + (0..d).map(|j| z[row * d + j] * w[col * d + j]).sum::<f32>()
            })
            .collect())
    }

    fn manifest_of(dir: &Path) -> TractResult<serde_json::Value> {
        Ok(serde_json::from_slice(&std::fs::read(
            dir.join("policy.json"),
        )?)?)
    }

    #[test]
    fn files_and_manifests_follow_contract_2() -> TractResult<()> {
        let tmp = tempfile::tempdir()?;
        for variant in ALL {
            let o = small(variant);
            let dir = tmp.path().join(format!("{variant:?}"));
            write_test_policy(&dir, &o)?;
            let has_prefix = variant != TestPolicyVariant::NoPrefix;
            let split = matches!(
                variant,
                TestPolicyVariant::Split | TestPolicyVariant::NoPrefix
            );
            assert_eq!(dir.join("prefix.onnx").exists(), has_prefix);
            assert_eq!(dir.join("action_proj.safetensors").exists(), split);
            let m = manifest_of(&dir)?;
            assert_eq!(m["format"], "failpatch-policy");
            assert_eq!(m["version"], 1);
            assert_eq!(m["horizon"], o.horizon);
            assert_eq!(m["step"], "step.onnx");
            assert_eq!(m["hidden_output"], "action_hidden");
            assert_eq!(
                m["prefix"],
                if has_prefix {
                    json!("prefix.onnx")
                } else {
                    json!(null)
                }
            );
            assert_eq!(m.get("action_proj").is_some(), split);
            assert_eq!(m["observation"]["image_0_mask"]["dtype"], "bool");
            assert_eq!(m["observation"]["lang_tokens"]["shape"], json!([1, o.lang]));
            let q = |k: &str| -> Vec<f64> {
                let v = m["norm"][k].as_array().cloned().unwrap_or_default();
                v.iter().filter_map(serde_json::Value::as_f64).collect()
            };
            let (q01, q99) = (q("q01"), q("q99"));
            assert_eq!((q01.len(), q99.len()), (o.action_dim, o.action_dim));
            assert!(q01.iter().zip(&q99).all(|(lo, hi)| lo < hi));
            assert_eq!(
                m["robot_action_dims"],
                json!((0..o.action_dim).collect::<Vec<_>>())
            );
            let step = read_proto(&dir.join("step.onnx"))?;
            assert_eq!(step.ir_version, 8);
            assert_eq!(step.opset_import[0].version, 17);
        }
        Ok(())
    }

    #[test]
    fn tract_runs_the_step_graphs_and_the_variants_agree() -> TractResult<()> {
        let tmp = tempfile::tempdir()?;
        let mut outs = Vec::new();
        for variant in &ALL[..3] {
            let o = small(*variant);
            let dir = tmp.path().join(format!("{variant:?}"));
            write_test_policy(&dir, &o)?;
            let step = read_proto(&dir.join("step.onnx"))?;
            outs.push(run_step(&step, synthetic_prefix(&o)?, &o)?);
        }
        let o = small(TestPolicyVariant::Split);
        let v = project(&tmp.path().join("Split"), &o, &outs[0])?;
        assert!(
            max_diff(&v, &outs[1]) < 1e-5,
            "gemm {}",
            max_diff(&v, &outs[1])
        );
        assert!(
            max_diff(&v, &outs[2]) < 1e-5,
            "matmul {}",
            max_diff(&v, &outs[2])
        );
        Ok(())
    }

    /// tract 0.23.10 cannot run the prefix positions (`Cast(mask, INT64) -> CumSum`):
    /// its ONNX Cast to INT64 yields TDim, and CumSum's eval rejects TDim. With the
    /// INT32 rewrite of [`cumsum_via_i32`] the prefix and no-prefix graphs run and agree.
    #[test]
    fn tract_prefix_needs_the_cumsum_rewrite() -> TractResult<()> {
        let tmp = tempfile::tempdir()?;
        let o = small(TestPolicyVariant::Split);
        let split = tmp.path().join("split");
        write_test_policy(&split, &o)?;
        let onp = small(TestPolicyVariant::NoPrefix);
        let noprefix = tmp.path().join("noprefix");
        write_test_policy(&noprefix, &onp)?;

        let mut prefix = read_proto(&split.join("prefix.onnx"))?;
        let (obs, _, _) = inputs(&o)?;
        match runnable(&prefix)?.run(obs.clone()) {
            Ok(_) => panic!("tract now runs CumSum over Cast(INT64): drop cumsum_via_i32"),
            Err(e) => assert!(format!("{e:?}").contains("TDim is not a number"), "{e:?}"),
        }
        cumsum_via_i32(&mut prefix);
        let pre = runnable(&prefix)?.run(obs.clone())?;
        let tp = prefix_len(&o);
        let kv = [1, 1, o.heads, tp, o.width / o.heads];
        assert_eq!(
            (pre[0].shape(), pre[1].shape(), pre[2].shape()),
            (&kv[..], &kv[..], &[1, tp][..])
        );
        let mask: Vec<bool> = pre[2]
            .to_plain_array_view::<bool>()?
            .iter()
            .copied()
            .collect();
        assert_eq!(mask.iter().filter(|m| !**m).count(), 1);

        let z = run_step(&read_proto(&split.join("step.onnx"))?, pre, &o)?;
        let mut step = read_proto(&noprefix.join("step.onnx"))?;
        cumsum_via_i32(&mut step);
        let z2 = run_step(&step, obs, &onp)?;
        assert!(max_diff(&z, &z2) < 1e-5, "no-prefix {}", max_diff(&z, &z2));
        Ok(())
    }

    #[test]
    fn same_seed_same_files_and_bad_options_rejected() -> TractResult<()> {
        let tmp = tempfile::tempdir()?;
        let o = small(TestPolicyVariant::OrdinaryGemm);
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        write_test_policy(&a, &o)?;
        write_test_policy(&b, &o)?;
        for f in ["step.onnx", "prefix.onnx", "policy.json"] {
            assert_eq!(std::fs::read(a.join(f))?, std::fs::read(b.join(f))?, "{f}");
        }
        let other = TestPolicyOptions {
            seed: 8,
            ..o.clone()
        };
        write_test_policy(&b, &other)?;
        assert_ne!(
            std::fs::read(a.join("step.onnx"))?,
            std::fs::read(b.join("step.onnx"))?
        );
        let base = small(TestPolicyVariant::Split);
        let bad = [
            TestPolicyOptions {
                heads: 3,
                ..base.clone()
            },
            TestPolicyOptions {
                patch: 5,
                ..base.clone()
            },
            TestPolicyOptions {
                time: 2,
                ..base.clone()
            },
            TestPolicyOptions {
                vocab: 0,
                ..base.clone()
            },
            TestPolicyOptions {
                hidden_dim: usize::MAX,
                ..base.clone()
            },
        ];
        for o in bad {
            let r = write_test_policy(&tmp.path().join("bad"), &o);
            assert!(
                matches!(r, Err(TestPolicyError::InvalidOptions(_))),
                "{o:?}"
            );
        }
        assert!(!tmp.path().join("bad").exists());
        Ok(())
    }
}
