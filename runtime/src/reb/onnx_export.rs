//! ONNX exports of the REB patch (opset 17, f32), as the peer that ONNX Runtime runs in
//! `failpatch bench` and in the cross-engine tests.
//!
//! Every variant computes docs/method.md inference steps 1-5 exactly for every route,
//! including the Null route (route 0): the output of the Null route is `Z` itself.
//! - [`OnnxVariant::Top1`]: the graph a user would write for a Top-1 runtime. The router,
//!   then `If(route == 0)`: the then-branch is `Identity(Z)`; the else-branch is a balanced
//!   tree of nested `If(route < m)` over the experts `1..=K` (depth `ceil(log2 K)`, 3 for
//!   K = 8), whose leaf `e` is expert `e` alone. Each leaf holds that expert's weights,
//!   transposed once at export (`[d, d_e]`, `[d, d_e]`, `[d_e, d]`), as its own
//!   initializers, which its MatMuls use directly: one expert's MatMuls run per call,
//!   none on the Null route, and no weight is copied.
//! - [`OnnxVariant::Top1Gather`]: the router, then `If(route > 0)`: the then-branch
//!   gathers expert `route - 1` from weights stacked `[K, d, d_e]`, ... and applies it (the
//!   gather copies the chosen expert's weights, 8.6 MB at the paper's shapes, on every
//!   call); the else-branch is `Identity(Z)`. Kept for comparison (`failpatch bench
//!   --scenario ort-top1-gather`), not as a peer.
//! - [`OnnxVariant::Dense`]: what a PyTorch export gives by default: all K experts are
//!   evaluated (`[K, rows, d_e]`, ...), then the chosen one's `dZ` is gathered and
//!   `Where(route > 0, Z + s dZ, Z)` selects the result.
//!
//! The graph takes [`INPUT_HIDDEN`] `[rows, d]` (`rows` is symbolic) and outputs
//! [`OUTPUT_ACTION`] `[rows, A]` (only when the REB carries `action_proj`),
//! [`OUTPUT_PATCHED`] `[rows, d]`, [`OUTPUT_PROBS`] `[K+1]` and [`OUTPUT_ROUTE`] int64
//! `[1]` (ArgMax over the probabilities, ties to the lowest index, as the [`Patcher`]).
//! The residual scale `s` multiplies `dZ` (no node when `s = 1`).
//!
//! [`Patcher`]: super::Patcher

use super::{decode_weights, LoadError, Reb, RebConfig, RebDims};
use crate::onnx_proto::{
    attr_float, attr_graph, attr_int, attr_ints, model_bytes, tensor_f32, tensor_i64, value_info,
    Dim,
};
use safetensors::SafeTensors;
use tract_onnx::pb::{tensor_proto::DataType, AttributeProto, GraphProto};

/// The graph input: the action hidden states `Z`, f32 `[rows, d]`.
pub const INPUT_HIDDEN: &str = "action_hidden";
/// The graph output `v = Z' W_v^T + b_v`, f32 `[rows, A]` (present when `A > 0`).
pub const OUTPUT_ACTION: &str = "action";
/// The graph output `Z'`, f32 `[rows, d]`.
pub const OUTPUT_PATCHED: &str = "patched_hidden";
/// The graph output: router probabilities `p_0..p_K`, f32 `[K+1]`.
pub const OUTPUT_PROBS: &str = "probs";
/// The graph output: the Top-1 route, int64 `[1]` (0 = Null).
pub const OUTPUT_ROUTE: &str = "route";

/// The ONNX opset the exports use.
pub const ONNX_OPSET: i64 = crate::onnx_proto::ONNX_OPSET;

/// The symbolic name of the row dimension (`H`).
const ROWS: &str = "rows";

/// Which graph to export.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OnnxVariant {
    /// Router, then nested `If`s on the route running only the chosen expert, whose
    /// weights are its branch's own initializers (the ONNX Runtime peer).
    Top1,
    /// Router, then an `If` on the route running the chosen expert gathered from the
    /// stacked weights (a copy of its weights per call; for comparison only).
    Top1Gather,
    /// All K experts evaluated, the chosen one's residual selected afterwards.
    Dense,
}

impl OnnxVariant {
    /// A short name for reports (`top1`, `top1-gather`, `dense`).
    pub fn name(self) -> &'static str {
        match self {
            OnnxVariant::Top1 => "top1",
            OnnxVariant::Top1Gather => "top1-gather",
            OnnxVariant::Dense => "dense",
        }
    }
}

/// Why REB weights could not be read for export.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The file is not a valid REB (contract 1).
    #[error("invalid REB: {0}")]
    Load(#[from] LoadError),
    /// A tensor the validated file names could not be read back from the container.
    #[error("cannot read tensor `{name}` of the REB: {reason}")]
    Tensor {
        /// The tensor name.
        name: String,
        /// The container's message.
        reason: String,
    },
}

/// One expert's weights, PyTorch layout (`[out, in]`, row-major).
struct ExpertWeights {
    /// `[d_e, d]`.
    gate: Vec<f32>,
    /// `[d_e, d]`.
    up: Vec<f32>,
    /// `[d, d_e]`.
    down: Vec<f32>,
}

/// The unpacked f32 weights of a validated REB, in contract 1 layout, for export.
///
/// [`Reb`] keeps only kernel-packed weights; this keeps the plain tensors.
pub struct RebWeights {
    dims: RebDims,
    config: RebConfig,
    norm_weight: Vec<f32>,
    norm_bias: Vec<f32>,
    /// `[K+1, d]`.
    proj_weight: Vec<f32>,
    proj_bias: Vec<f32>,
    experts: Vec<ExpertWeights>,
    /// `W_v` `[A, d]` and `b_v` `[A]`.
    action_proj: Option<(Vec<f32>, Vec<f32>)>,
}

impl RebWeights {
    /// Reads the weights from the bytes of a REB file, after validating the whole file
    /// with the loader ([`Reb::from_bytes`]); BF16/F16 weights are converted to f32.
    pub fn from_safetensors(bytes: &[u8]) -> Result<Self, ExportError> {
        let reb = Reb::from_bytes(bytes)?;
        let (dims, config) = (reb.dims(), reb.config());
        drop(reb);
        let file = SafeTensors::deserialize(bytes).map_err(|e| ExportError::Tensor {
            name: String::new(),
            reason: e.to_string(),
        })?;
        let take = |name: &str| -> Result<Vec<f32>, ExportError> {
            let view = file.tensor(name).map_err(|e| ExportError::Tensor {
                name: name.to_string(),
                reason: e.to_string(),
            })?;
            Ok(decode_weights(name, view.dtype(), view.data())?)
        };
        let experts = (1..=dims.num_experts)
            .map(|e| {
                Ok(ExpertWeights {
                    gate: take(&format!("experts.{e}.gate.weight"))?,
                    up: take(&format!("experts.{e}.up.weight"))?,
                    down: take(&format!("experts.{e}.down.weight"))?,
                })
            })
            .collect::<Result<Vec<_>, ExportError>>()?;
        let action_proj = match dims.action_dim {
            0 => None,
            _ => Some((take("action_proj.weight")?, take("action_proj.bias")?)),
        };
        Ok(Self {
            dims,
            config,
            norm_weight: take("router.norm.weight")?,
            norm_bias: take("router.norm.bias")?,
            proj_weight: take("router.proj.weight")?,
            proj_bias: take("router.proj.bias")?,
            experts,
            action_proj,
        })
    }

    /// The dimensions of the REB.
    pub fn dims(&self) -> RebDims {
        self.dims
    }

    /// The metadata scalars (LayerNorm eps, residual scale).
    pub fn config(&self) -> RebConfig {
        self.config
    }

    /// `router.norm.weight` and `router.norm.bias` `[d]`.
    pub fn router_norm(&self) -> (&[f32], &[f32]) {
        (&self.norm_weight, &self.norm_bias)
    }

    /// `router.proj.weight` `[K+1, d]` and `router.proj.bias` `[K+1]`.
    pub fn router_proj(&self) -> (&[f32], &[f32]) {
        (&self.proj_weight, &self.proj_bias)
    }

    /// Expert `route` (1-based, as in the file): gate `[d_e, d]`, up `[d_e, d]`, down `[d, d_e]`;
    /// `None` outside `1..=K`.
    pub fn expert(&self, route: usize) -> Option<(&[f32], &[f32], &[f32])> {
        let e = self.experts.get(route.checked_sub(1)?)?;
        Some((&e.gate, &e.up, &e.down))
    }

    /// `action_proj.weight` `[A, d]` and `action_proj.bias` `[A]`, when the file has them.
    pub fn action_proj(&self) -> Option<(&[f32], &[f32])> {
        self.action_proj
            .as_ref()
            .map(|(w, b)| (w.as_slice(), b.as_slice()))
    }
}

/// The ONNX model (serialised `ModelProto`, IR 8, opset 17, f32) of the REB patch in
/// `variant`; see the module documentation for its inputs, outputs and graph.
pub fn export_reb_onnx(weights: &RebWeights, variant: OnnxVariant) -> Vec<u8> {
    let RebDims {
        hidden_dim: d,
        num_experts: k,
        action_dim: a,
        ..
    } = weights.dims;
    let routes = k + 1;
    let scale = weights.config.residual_scale;
    let mut g = Graph::new(&format!("failpatch_reb_{}", variant.name()));
    g.graph.input.push(value_info(
        INPUT_HIDDEN,
        DataType::Float,
        &[Dim::Param(ROWS), Dim::Fixed(d)],
    ));

    // Steps 1-3: pool, LayerNorm, logits, softmax, Top-1 (first maximum wins).
    g.init_f32("router.norm.weight", &[d], weights.norm_weight.clone());
    g.init_f32("router.norm.bias", &[d], weights.norm_bias.clone());
    g.init_f32(
        "router.proj.weight_t",
        &[d, routes],
        transpose(&weights.proj_weight, routes, d),
    );
    g.init_f32("router.proj.bias", &[routes], weights.proj_bias.clone());
    g.init_i64("shape_routes", &[1], &[routes as i64]);
    g.init_i64("shape_scalar", &[0], &[]);
    g.init_i64("zero_i64", &[], &[0]);
    g.node(
        "ReduceMean",
        &[INPUT_HIDDEN],
        &["pooled"],
        vec![attr_ints("axes", &[0]), attr_int("keepdims", 1)],
    );
    g.node(
        "LayerNormalization",
        &["pooled", "router.norm.weight", "router.norm.bias"],
        &["normed"],
        vec![
            attr_int("axis", -1),
            attr_float("epsilon", weights.config.layer_norm_eps),
        ],
    );
    g.node(
        "MatMul",
        &["normed", "router.proj.weight_t"],
        &["logits_raw"],
        vec![],
    );
    g.node(
        "Add",
        &["logits_raw", "router.proj.bias"],
        &["logits"],
        vec![],
    );
    g.node(
        "Softmax",
        &["logits"],
        &["probs_2d"],
        vec![attr_int("axis", -1)],
    );
    g.node(
        "Reshape",
        &["probs_2d", "shape_routes"],
        &[OUTPUT_PROBS],
        vec![],
    );
    g.node(
        "ArgMax",
        &[OUTPUT_PROBS],
        &[OUTPUT_ROUTE],
        vec![
            attr_int("axis", 0),
            attr_int("keepdims", 1),
            attr_int("select_last_index", 0),
        ],
    );
    g.node("Reshape", &[OUTPUT_ROUTE, "shape_scalar"], &["r"], vec![]);

    // Step 4: the chosen expert's residual (Z itself on the Null route).
    if scale != 1.0 {
        g.init_f32("residual_scale", &[], vec![scale]);
    }
    match variant {
        OnnxVariant::Top1 => {
            g.node("Equal", &["r", "zero_i64"], &["is_null"], vec![]);
            g.node(
                "If",
                &["is_null"],
                &[OUTPUT_PATCHED],
                vec![
                    attr_graph("then_branch", null_branch(d)),
                    attr_graph("else_branch", expert_tree(weights, 1, k)),
                ],
            );
        }
        OnnxVariant::Top1Gather => {
            stacked_experts(&mut g, weights);
            g.init_i64("one_i64", &[], &[1]);
            g.node("Greater", &["r", "zero_i64"], &["is_expert"], vec![]);
            g.node("Sub", &["r", "one_i64"], &["r_minus_1"], vec![]);
            let mut then = Graph::new("expert_branch");
            for (stacked, chosen) in [
                ("experts.gate_t", "expert.gate_t"),
                ("experts.up_t", "expert.up_t"),
                ("experts.down_t", "expert.down_t"),
            ] {
                then.node(
                    "Gather",
                    &[stacked, "r_minus_1"],
                    &[chosen],
                    vec![attr_int("axis", 0)],
                );
            }
            swiglu_residual(
                &mut then,
                ["expert.gate_t", "expert.up_t", "expert.down_t"],
                "expert.",
                scale,
                "expert.z_patched",
            );
            then.output_rows("expert.z_patched", d);
            g.node(
                "If",
                &["is_expert"],
                &[OUTPUT_PATCHED],
                vec![
                    attr_graph("then_branch", then.graph),
                    attr_graph("else_branch", null_branch(d)),
                ],
            );
        }
        OnnxVariant::Dense => {
            stacked_experts(&mut g, weights);
            g.init_i64("one_i64", &[], &[1]);
            g.node("Greater", &["r", "zero_i64"], &["is_expert"], vec![]);
            g.node("Sub", &["r", "one_i64"], &["r_minus_1"], vec![]);
            g.node("Max", &["r_minus_1", "zero_i64"], &["expert_index"], vec![]);
            swiglu_all_then_select(&mut g, scale);
            g.node(
                "Where",
                &["is_expert", "dense.z_patched", INPUT_HIDDEN],
                &[OUTPUT_PATCHED],
                vec![],
            );
        }
    }

    // Step 5: v = Z' W_v^T + b_v.
    if let Some((w_v, b_v)) = &weights.action_proj {
        g.init_f32("action_proj.weight_t", &[d, a], transpose(w_v, a, d));
        g.init_f32("action_proj.bias", &[a], b_v.clone());
        g.node(
            "MatMul",
            &[OUTPUT_PATCHED, "action_proj.weight_t"],
            &["action_raw"],
            vec![],
        );
        g.node(
            "Add",
            &["action_raw", "action_proj.bias"],
            &[OUTPUT_ACTION],
            vec![],
        );
        g.graph.output.push(value_info(
            OUTPUT_ACTION,
            DataType::Float,
            &[Dim::Param(ROWS), Dim::Fixed(a)],
        ));
    }
    g.graph.output.push(value_info(
        OUTPUT_PATCHED,
        DataType::Float,
        &[Dim::Param(ROWS), Dim::Fixed(d)],
    ));
    g.graph.output.push(value_info(
        OUTPUT_PROBS,
        DataType::Float,
        &[Dim::Fixed(routes)],
    ));
    g.graph
        .output
        .push(value_info(OUTPUT_ROUTE, DataType::Int64, &[Dim::Fixed(1)]));
    model_bytes(g.graph)
}

/// The Null route's branch: `Identity(Z)`.
fn null_branch(d: usize) -> GraphProto {
    let mut null = Graph::new("null_branch");
    null.node("Identity", &[INPUT_HIDDEN], &["null.z_patched"], vec![]);
    null.output_rows("null.z_patched", d);
    null.graph
}

/// The branch that runs expert `r` (the outer scope's route) for `r` in `lo..=hi`: expert
/// `lo` itself when `lo == hi`, else `If(r < m)` over the halves `lo..m` and `m..=hi`.
/// Each expert's leaf holds that expert's transposed weights as its own initializers:
/// ONNX Runtime 1.31 runs that at the speed of a graph of the expert alone, and the same
/// weights referenced from the outer scope about 1.3x slower (1 thread, paper shapes).
fn expert_tree(weights: &RebWeights, lo: usize, hi: usize) -> GraphProto {
    let d = weights.dims.hidden_dim;
    if lo == hi {
        let d_e = weights.dims.expert_dim;
        let e = &weights.experts[lo - 1];
        let prefix = format!("expert{lo}.");
        let name = |s: &str| format!("{prefix}{s}");
        let (gate, up, down, out) = (
            name("gate_t"),
            name("up_t"),
            name("down_t"),
            name("z_patched"),
        );
        let mut leaf = Graph::new(&format!("expert_{lo}"));
        leaf.init_f32(&gate, &[d, d_e], transpose(&e.gate, d_e, d));
        leaf.init_f32(&up, &[d, d_e], transpose(&e.up, d_e, d));
        leaf.init_f32(&down, &[d_e, d], transpose(&e.down, d, d_e));
        let scale = weights.config.residual_scale;
        swiglu_residual(&mut leaf, [&gate, &up, &down], &prefix, scale, &out);
        leaf.output_rows(&out, d);
        return leaf.graph;
    }
    let mid = lo + (hi + 1 - lo) / 2;
    let prefix = format!("experts{lo}_{hi}.");
    let (split, lower, out) = (
        format!("{prefix}split"),
        format!("{prefix}is_lower"),
        format!("{prefix}z_patched"),
    );
    let mut branch = Graph::new(&format!("experts_{lo}_{hi}"));
    branch.init_i64(&split, &[], &[mid as i64]);
    branch.node("Less", &["r", &split], &[&lower], vec![]);
    branch.node(
        "If",
        &[&lower],
        &[&out],
        vec![
            attr_graph("then_branch", expert_tree(weights, lo, mid - 1)),
            attr_graph("else_branch", expert_tree(weights, mid, hi)),
        ],
    );
    branch.output_rows(&out, d);
    branch.graph
}

/// The experts' transposed weights stacked `[K, in, out]` for MatMul and Gather, as the
/// initializers `experts.gate_t`, `experts.up_t` and `experts.down_t`.
fn stacked_experts(g: &mut Graph, weights: &RebWeights) {
    let RebDims {
        hidden_dim: d,
        expert_dim: d_e,
        num_experts: k,
        ..
    } = weights.dims;
    let stack = |part: fn(&ExpertWeights) -> &Vec<f32>, rows: usize, cols: usize| {
        let mut out = Vec::with_capacity(k * rows * cols);
        for e in &weights.experts {
            out.extend(transpose(part(e), rows, cols));
        }
        out
    };
    g.init_f32("experts.gate_t", &[k, d, d_e], stack(|e| &e.gate, d_e, d));
    g.init_f32("experts.up_t", &[k, d, d_e], stack(|e| &e.up, d_e, d));
    g.init_f32("experts.down_t", &[k, d_e, d], stack(|e| &e.down, d, d_e));
}

/// `out = Z + s * W_down^T [SiLU(Z W_gate^T) * (Z W_up^T)]` for one expert whose
/// transposed weights are the tensors `w = [gate_t, up_t, down_t]`.
fn swiglu_residual(g: &mut Graph, w: [&str; 3], prefix: &str, scale: f32, out: &str) {
    let name = |s: &str| format!("{prefix}{s}");
    let (gate, up, sig, silu, act, delta) = (
        name("gate"),
        name("up"),
        name("gate_sigmoid"),
        name("gate_silu"),
        name("act"),
        name("delta"),
    );
    g.node("MatMul", &[INPUT_HIDDEN, w[0]], &[&gate], vec![]);
    g.node("MatMul", &[INPUT_HIDDEN, w[1]], &[&up], vec![]);
    g.node("Sigmoid", &[&gate], &[&sig], vec![]);
    g.node("Mul", &[&gate, &sig], &[&silu], vec![]);
    g.node("Mul", &[&silu, &up], &[&act], vec![]);
    g.node("MatMul", &[&act, w[2]], &[&delta], vec![]);
    let delta = scaled(g, &delta, prefix, scale);
    g.node("Add", &[INPUT_HIDDEN, &delta], &[out], vec![]);
}

/// The dense experts: every expert on every row (`[K, rows, .]`), then the residual of
/// expert `expert_index` gathered into `dense.z_patched`.
fn swiglu_all_then_select(g: &mut Graph, scale: f32) {
    g.node(
        "MatMul",
        &[INPUT_HIDDEN, "experts.gate_t"],
        &["dense.gate"],
        vec![],
    );
    g.node(
        "MatMul",
        &[INPUT_HIDDEN, "experts.up_t"],
        &["dense.up"],
        vec![],
    );
    g.node("Sigmoid", &["dense.gate"], &["dense.gate_sigmoid"], vec![]);
    g.node(
        "Mul",
        &["dense.gate", "dense.gate_sigmoid"],
        &["dense.gate_silu"],
        vec![],
    );
    g.node(
        "Mul",
        &["dense.gate_silu", "dense.up"],
        &["dense.act"],
        vec![],
    );
    g.node(
        "MatMul",
        &["dense.act", "experts.down_t"],
        &["dense.delta_all"],
        vec![],
    );
    g.node(
        "Gather",
        &["dense.delta_all", "expert_index"],
        &["dense.delta"],
        vec![attr_int("axis", 0)],
    );
    let delta = scaled(g, "dense.delta", "dense.", scale);
    g.node("Add", &[INPUT_HIDDEN, &delta], &["dense.z_patched"], vec![]);
}

/// `s * delta` (no node when `s == 1`, so the sum stays bit-identical to `Z + dZ`).
fn scaled(g: &mut Graph, delta: &str, prefix: &str, scale: f32) -> String {
    if scale == 1.0 {
        return delta.to_string();
    }
    let out = format!("{prefix}delta_scaled");
    g.node("Mul", &[delta, "residual_scale"], &[&out], vec![]);
    out
}

/// Row-major `[rows, cols]` to row-major `[cols, rows]`.
fn transpose(values: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    debug_assert_eq!(values.len(), rows * cols);
    let mut out = vec![0.0; values.len()];
    for (r, row) in values.chunks_exact(cols).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            out[c * rows + r] = v;
        }
    }
    out
}

/// A graph under construction: nodes, initializers, inputs and outputs.
struct Graph {
    graph: GraphProto,
}

impl Graph {
    fn new(name: &str) -> Self {
        Self {
            graph: GraphProto {
                name: name.into(),
                ..Default::default()
            },
        }
    }

    fn node(
        &mut self,
        op: &str,
        inputs: &[&str],
        outputs: &[&str],
        attribute: Vec<AttributeProto>,
    ) {
        // Node names are unique across the model: each graph's name prefixes its nodes'.
        let name = format!("{}/{op}_{}", self.graph.name, self.graph.node.len());
        self.graph.node.push(crate::onnx_proto::node(
            name, op, inputs, outputs, attribute,
        ));
    }

    fn init_f32(&mut self, name: &str, dims: &[usize], values: Vec<f32>) {
        self.graph.initializer.push(tensor_f32(name, dims, values));
    }

    fn init_i64(&mut self, name: &str, dims: &[usize], values: &[i64]) {
        self.graph.initializer.push(tensor_i64(name, dims, values));
    }

    /// Declares the output `name`, f32 `[rows, d]`.
    fn output_rows(&mut self, name: &str, d: usize) {
        self.graph.output.push(value_info(
            name,
            DataType::Float,
            &[Dim::Param(ROWS), Dim::Fixed(d)],
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reb::InitOptions;
    use prost::Message;
    use std::collections::BTreeSet;
    use tract_onnx::pb::ModelProto;

    fn small() -> RebWeights {
        let options = InitOptions {
            hidden_dim: 16,
            expert_dim: 8,
            num_experts: 3,
            action_dim: 4,
            ..InitOptions::default()
        };
        RebWeights::from_safetensors(&options.to_bytes().unwrap()).unwrap()
    }

    #[test]
    fn exports_decode_with_the_documented_interface() {
        let weights = small();
        for variant in [
            OnnxVariant::Top1,
            OnnxVariant::Top1Gather,
            OnnxVariant::Dense,
        ] {
            let model = ModelProto::decode(&export_reb_onnx(&weights, variant)[..]).unwrap();
            assert_eq!(model.opset_import[0].version, ONNX_OPSET);
            let graph = model.graph.unwrap();
            let inputs: Vec<_> = graph.input.iter().map(|i| i.name.as_str()).collect();
            assert_eq!(inputs, [INPUT_HIDDEN]);
            let outputs: Vec<_> = graph.output.iter().map(|o| o.name.as_str()).collect();
            assert_eq!(
                outputs,
                [OUTPUT_ACTION, OUTPUT_PATCHED, OUTPUT_PROBS, OUTPUT_ROUTE]
            );
            let ops: Vec<_> = graph.node.iter().map(|n| n.op_type.as_str()).collect();
            assert_eq!(ops.contains(&"If"), variant != OnnxVariant::Dense);
            assert_eq!(ops.contains(&"Where"), variant == OnnxVariant::Dense);
            // Every initializer feeds a node (ONNX Runtime warns about unused ones), and
            // node names are unique across the nested graphs.
            let mut all = Vec::new();
            graphs(&graph, 0, &mut all);
            let nodes = || all.iter().flat_map(|(_, g)| &g.node);
            let used: BTreeSet<&str> = nodes().flat_map(|n| &n.input).map(String::as_str).collect();
            for (_, g) in &all {
                for t in &g.initializer {
                    assert!(used.contains(t.name.as_str()), "{variant:?}: {}", t.name);
                }
            }
            let names: BTreeSet<&str> = nodes().map(|n| n.name.as_str()).collect();
            assert_eq!(names.len(), nodes().count(), "{variant:?}");
        }
    }

    /// Every graph of `graph` (itself, then its `If` branches, depth first), with its depth.
    fn graphs(graph: &GraphProto, depth: usize, out: &mut Vec<(usize, GraphProto)>) {
        out.push((depth, graph.clone()));
        for node in &graph.node {
            for attribute in &node.attribute {
                if let Some(g) = &attribute.g {
                    graphs(g, depth + 1, out);
                }
            }
        }
    }

    #[test]
    fn top1_runs_each_expert_from_its_own_branch_initializers() {
        let options = InitOptions {
            hidden_dim: 16,
            expert_dim: 8,
            num_experts: 8,
            action_dim: 4,
            ..InitOptions::default()
        };
        let weights = RebWeights::from_safetensors(&options.to_bytes().unwrap()).unwrap();
        let model = ModelProto::decode(&export_reb_onnx(&weights, OnnxVariant::Top1)[..]).unwrap();
        let mut all = Vec::new();
        graphs(&model.graph.unwrap(), 0, &mut all);
        let ops =
            |g: &GraphProto| -> Vec<String> { g.node.iter().map(|n| n.op_type.clone()).collect() };
        // No weight is gathered anywhere; the main graph holds the router and W_v only.
        assert!(all.iter().all(|(_, g)| !ops(g).contains(&"Gather".into())));
        let main: Vec<_> = all[0]
            .1
            .initializer
            .iter()
            .map(|t| t.name.clone())
            .collect();
        assert!(main.iter().all(|n| !n.starts_with("expert")), "{main:?}");
        // One leaf per expert, at depth 1 + ceil(log2 K), with its own three weights
        // ([d, d_e], [d, d_e], [d_e, d]) feeding its three MatMuls directly.
        let leaves: Vec<_> = all
            .iter()
            .filter(|(depth, g)| *depth > 0 && ops(g).contains(&"MatMul".into()))
            .collect();
        assert_eq!(leaves.len(), 8);
        for (e, (depth, leaf)) in (1..).zip(&leaves) {
            assert_eq!(*depth, 4, "expert {e}");
            let names: Vec<_> = leaf.initializer.iter().map(|t| t.name.as_str()).collect();
            let want = [
                format!("expert{e}.gate_t"),
                format!("expert{e}.up_t"),
                format!("expert{e}.down_t"),
            ];
            assert_eq!(names, want, "expert {e}");
            let dims: Vec<_> = leaf.initializer.iter().map(|t| t.dims.clone()).collect();
            assert_eq!(dims, [vec![16, 8], vec![16, 8], vec![8, 16]]);
            let matmul_weights: Vec<_> = leaf
                .node
                .iter()
                .filter(|n| n.op_type == "MatMul")
                .map(|n| n.input[1].as_str())
                .collect();
            assert_eq!(matmul_weights, want, "expert {e}");
        }
        // The Null route's branch is the first one: `Identity(Z)` right under the router.
        let null = &all[1];
        assert_eq!((null.0, ops(&null.1)), (1, vec!["Identity".to_string()]));
    }

    #[test]
    fn tract_runs_every_variant_as_the_patcher_on_every_route() {
        use crate::reb::{reb_bytes, Rng, WeightDtype};
        use crate::{Patcher, Reb};
        use std::sync::Arc;
        use tract_onnx::prelude::*;
        let (rows, d, a) = (6, 16, 4);
        let options = InitOptions {
            hidden_dim: d,
            expert_dim: 8,
            num_experts: 5,
            action_dim: a,
            ..InitOptions::default()
        };
        for route in 0..=options.num_experts {
            let mut tensors = options.tensors().unwrap();
            let bias = tensors
                .iter_mut()
                .find(|t| t.name == "router.proj.bias")
                .unwrap();
            bias.values.fill(0.0);
            bias.values[route] = 50.0;
            let bytes = reb_bytes(&tensors, WeightDtype::F32).unwrap();
            let mut rng = Rng::new(route as u64);
            let z: Vec<f32> = (0..rows * d).map(|_| rng.normal()).collect();
            let mut patcher =
                Patcher::new(Arc::new(Reb::from_bytes(&bytes).unwrap()), rows).unwrap();
            let (mut action, mut patched) = (vec![0.0; rows * a], vec![0.0; rows * d]);
            let info = patcher
                .patch(&z, rows, d, Some(&mut action), Some(&mut patched))
                .unwrap();
            assert_eq!(info.route as usize, route);
            let weights = RebWeights::from_safetensors(&bytes).unwrap();
            for variant in [
                OnnxVariant::Top1,
                OnnxVariant::Top1Gather,
                OnnxVariant::Dense,
            ] {
                let case = format!("{} route {route}", variant.name());
                let model = tract_onnx::onnx()
                    .model_for_read(&mut &export_reb_onnx(&weights, variant)[..])
                    .and_then(|m| m.with_input_fact(0, f32::fact([rows, d]).into()))
                    .and_then(|m| m.into_optimized())
                    .and_then(|m| m.into_runnable())
                    .unwrap_or_else(|e| panic!("{case}: tract loads the export: {e:?}"));
                let input = Tensor::from_shape(&[rows, d], &z).unwrap();
                let out = model.run(tvec!(input.into())).unwrap();
                let f32s = |i: usize| {
                    let view = out[i].try_as_plain_ram().unwrap();
                    view.as_slice::<f32>().unwrap().to_vec()
                };
                let close = |got: &[f32], want: &[f32]| {
                    got.len() == want.len()
                        && got
                            .iter()
                            .zip(want)
                            .all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + y.abs()))
                };
                assert!(close(&f32s(0), &action), "{case}: action");
                assert!(close(&f32s(1), &patched), "{case}: patched_hidden");
                assert!(
                    close(&f32s(2), &info.probs[..=options.num_experts]),
                    "{case}: probs"
                );
                let got_route = out[3]
                    .try_as_plain_ram()
                    .unwrap()
                    .as_slice::<i64>()
                    .unwrap()
                    .to_vec();
                assert_eq!(got_route, [route as i64], "{case}");
                if route == 0 {
                    assert_eq!(f32s(1), z, "{case}: the Null route keeps Z");
                }
            }
        }
    }

    #[test]
    fn transposes_row_major() {
        assert_eq!(
            transpose(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2, 3),
            [1.0, 4.0, 2.0, 5.0, 3.0, 6.0]
        );
    }

    #[test]
    fn invalid_files_are_typed_errors() {
        assert!(matches!(
            RebWeights::from_safetensors(b"not a file"),
            Err(ExportError::Load(_))
        ));
    }
}
