//! ONNX graph preparation shared by every backend: decode the protobuf, find the action
//! hidden tensor Z, cut an ordinary export (one that ends in `action_out_proj` and
//! outputs `v_t`) at Z, lift `W_v`/`b_v` from its initializers, and prune what the cut
//! graph no longer needs. Backends receive the re-encoded bytes.

use prost::Message;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use tract_onnx::pb;

/// ONNX element types used here (TensorProto.DataType).
pub(crate) const ONNX_FLOAT: i32 = 1;

/// Why a graph could not be prepared.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The bytes are not an ONNX model.
    #[error("{path} is not a valid ONNX model: {reason}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        reason: String,
    },
    /// The manifest's `hidden_output` names no tensor of the step graph.
    #[error(
        "{path}: hidden_output `{name}` is neither an output nor an inner tensor of the step graph"
    )]
    MissingHidden {
        /// The step graph.
        path: PathBuf,
        /// The name.
        name: String,
    },
    /// No `d -> A` MatMul/Gemm with initializer weights was found.
    #[error("{path}: no final MatMul/Gemm from width {hidden_dim} to {action_dim} with initializer weights (action_out_proj); name the hidden tensor in `hidden_output` and give `action_proj`")]
    NoActionOutProj {
        /// The step graph.
        path: PathBuf,
        /// d.
        hidden_dim: usize,
        /// A.
        action_dim: usize,
    },
}

/// An input declared by a graph (initializers excluded).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GraphInput {
    /// Input name.
    pub name: String,
    /// ONNX element type.
    pub elem_type: i32,
    /// Declared dimensions (None where symbolic or absent).
    pub shape: Option<Vec<Option<usize>>>,
}

/// A graph ready for a backend.
#[derive(Clone, Debug)]
pub struct PreparedGraph {
    /// The source file.
    pub path: PathBuf,
    /// The (possibly cut) model, encoded.
    pub bytes: Vec<u8>,
    /// Declared inputs.
    pub inputs: Vec<GraphInput>,
    /// Output names, in order.
    pub outputs: Vec<String>,
    /// The files holding ONNX external data (`location` of the initializers stored outside
    /// the model, relative to its directory), each once; empty for a self-contained model.
    /// Models over protobuf's 2 GB limit are exported this way.
    pub external_data: Vec<String>,
    /// Whether `bytes` differ from the file in what they compute (the step graph was cut
    /// before `action_out_proj`): a backend may load an unchanged graph from `path`.
    pub cut: bool,
}

impl PreparedGraph {
    /// The directory external data locations are relative to.
    pub fn dir(&self) -> &Path {
        self.path.parent().unwrap_or(Path::new("."))
    }
}

/// `W_v` `[A, d]` and `b_v` `[A]` lifted from `action_out_proj`.
#[derive(Clone, Debug, PartialEq)]
pub struct LiftedProjection {
    /// Row-major `[A, d]`.
    pub weight: Vec<f32>,
    /// `[A]`.
    pub bias: Vec<f32>,
}

/// Reads and decodes an ONNX file.
pub fn read_model(path: &Path) -> Result<pb::ModelProto, GraphError> {
    let bytes = std::fs::read(path).map_err(|source| GraphError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let model = pb::ModelProto::decode(&bytes[..]).map_err(|e| GraphError::Corrupt {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    if model.graph.as_ref().is_none_or(|g| g.node.is_empty()) {
        return Err(GraphError::Corrupt {
            path: path.to_path_buf(),
            reason: "the model has no graph nodes".to_string(),
        });
    }
    Ok(model)
}

/// Reads external data (ONNX `data_location` EXTERNAL: `location`, `offset`, `length`
/// relative to the model's directory) into `raw_data` for the initializers whose dims
/// `wanted` accepts; the others stay outside, for the backends to read.
fn inline_external_data(
    model: &mut pb::ModelProto,
    path: &Path,
    wanted: impl Fn(&[i64]) -> bool,
) -> Result<(), GraphError> {
    use std::io::{Read, Seek, SeekFrom};
    let dir = path.parent().unwrap_or(Path::new("."));
    let corrupt = |reason: String| GraphError::Corrupt {
        path: path.to_path_buf(),
        reason,
    };
    let Some(graph) = model.graph.as_mut() else {
        return Ok(());
    };
    for t in &mut graph.initializer {
        if t.data_location != Some(1) || !wanted(&t.dims) {
            continue;
        }
        let key = |k: &str| {
            t.external_data
                .iter()
                .find(|e| e.key == k)
                .map(|e| e.value.clone())
        };
        let location = key("location").ok_or_else(|| {
            corrupt(format!(
                "initializer `{}`: external data without a location",
                t.name
            ))
        })?;
        let number = |k: &str| -> Result<Option<u64>, GraphError> {
            key(k)
                .map(|v| {
                    v.parse::<u64>().map_err(|_| {
                        corrupt(format!(
                            "initializer `{}`: external {k} `{v}` is not a number",
                            t.name
                        ))
                    })
                })
                .transpose()
        };
        let offset = number("offset")?.unwrap_or(0);
        let elements: i64 = t.dims.iter().product();
        let length = number("length")?.unwrap_or(elements.max(0) as u64 * 4);
        let file_path = dir.join(&location);
        let io = |source| GraphError::Io {
            path: file_path.clone(),
            source,
        };
        let mut file = std::fs::File::open(&file_path).map_err(io)?;
        file.seek(SeekFrom::Start(offset)).map_err(io)?;
        let mut raw = vec![0u8; length as usize];
        file.read_exact(&mut raw).map_err(io)?;
        t.raw_data = raw;
        t.data_location = Some(0);
        t.external_data.clear();
    }
    Ok(())
}

/// A whole graph, unchanged (the prefix).
pub fn prepare(path: &Path, model: pb::ModelProto) -> PreparedGraph {
    finish(path, model, false)
}

/// The step graph, cut so its only output is Z; returns it, Z's name, and `W_v`/`b_v`
/// when they were lifted (ordinary exports).
pub fn prepare_step(
    path: &Path,
    mut model: pb::ModelProto,
    hidden_output: Option<&str>,
    hidden_dim: usize,
    action_dim: usize,
    need_projection: bool,
) -> Result<(PreparedGraph, String, Option<LiftedProjection>), GraphError> {
    // An export that stores its weights outside (over 2 GB): read the tensors shaped
    // like `action_out_proj`'s weight or bias, which the cut below must see.
    let (d, a) = (hidden_dim as i64, action_dim as i64);
    inline_external_data(&mut model, path, |dims| {
        matches!(dims, [x, y] if (*x == d && *y == a) || (*x == a && *y == d))
            || matches!(dims, [x] | [1, x] if *x == a)
    })?;
    let graph = model.graph.get_or_insert_with(Default::default);
    let no_proj = || GraphError::NoActionOutProj {
        path: path.to_path_buf(),
        hidden_dim,
        action_dim,
    };
    let hidden = match hidden_output {
        Some(name) => {
            let is_output = graph.output.iter().any(|o| o.name == name);
            let is_inner = graph
                .node
                .iter()
                .any(|n| n.output.iter().any(|o| o == name));
            if !is_output && !is_inner {
                return Err(GraphError::MissingHidden {
                    path: path.to_path_buf(),
                    name: name.to_string(),
                });
            }
            name.to_string()
        }
        None => find_action_out_proj(graph, hidden_dim, action_dim)
            .map(|(_, input)| input)
            .ok_or_else(no_proj)?,
    };
    let lifted = if need_projection {
        Some(lift_projection(graph, &hidden, hidden_dim, action_dim).ok_or_else(no_proj)?)
    } else {
        None
    };
    let cut = !graph.output.iter().any(|o| o.name == hidden) || graph.output.len() > 1;
    if cut {
        let info = graph
            .output
            .iter()
            .chain(&graph.value_info)
            .find(|v| v.name == hidden)
            .cloned()
            .unwrap_or_else(|| float_value_info(&hidden));
        graph.output = vec![info];
    }
    prune(graph);
    Ok((finish(path, model, cut), hidden, lifted))
}

fn finish(path: &Path, model: pb::ModelProto, cut: bool) -> PreparedGraph {
    let graph = model.graph.clone().unwrap_or_default();
    let initializers: HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs = graph
        .input
        .iter()
        .filter(|i| !initializers.contains(i.name.as_str()))
        .map(|i| {
            let tensor = match i.r#type.as_ref().and_then(|t| t.value.as_ref()) {
                Some(pb::type_proto::Value::TensorType(t)) => Some(t),
                _ => None,
            };
            GraphInput {
                name: i.name.clone(),
                elem_type: tensor.map_or(0, |t| t.elem_type),
                shape: tensor.and_then(|t| t.shape.as_ref()).map(|s| {
                    s.dim
                        .iter()
                        .map(|d| match d.value {
                            Some(pb::tensor_shape_proto::dimension::Value::DimValue(v))
                                if v >= 0 =>
                            {
                                Some(v as usize)
                            }
                            _ => None,
                        })
                        .collect()
                }),
            }
        })
        .collect();
    let mut external_data: Vec<String> = Vec::new();
    for t in &graph.initializer {
        // TensorProto.DataLocation: 1 = EXTERNAL.
        if t.data_location == Some(1) {
            if let Some(e) = t.external_data.iter().find(|e| e.key == "location") {
                if !external_data.contains(&e.value) {
                    external_data.push(e.value.clone());
                }
            }
        }
    }
    PreparedGraph {
        path: path.to_path_buf(),
        outputs: graph.output.iter().map(|o| o.name.clone()).collect(),
        inputs,
        bytes: model.encode_to_vec(),
        external_data,
        cut,
    }
}

fn float_value_info(name: &str) -> pb::ValueInfoProto {
    pb::ValueInfoProto {
        name: name.to_string(),
        r#type: Some(pb::TypeProto {
            denotation: String::new(),
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: ONNX_FLOAT,
                shape: None,
            })),
        }),
        doc_string: String::new(),
    }
}

/// Keeps only the nodes the graph outputs depend on, and the inputs and initializers
/// those nodes read.
fn prune(graph: &mut pb::GraphProto) {
    let mut needed: HashSet<String> = graph.output.iter().map(|o| o.name.clone()).collect();
    let mut keep = vec![false; graph.node.len()];
    for (i, node) in graph.node.iter().enumerate().rev() {
        if node.output.iter().any(|o| needed.contains(o)) {
            keep[i] = true;
            needed.extend(node.input.iter().filter(|s| !s.is_empty()).cloned());
        }
    }
    let mut k = keep.iter();
    graph.node.retain(|_| *k.next().unwrap_or(&false));
    graph.initializer.retain(|t| needed.contains(&t.name));
    graph.input.retain(|i| needed.contains(&i.name));
}

/// ONNX `INT64` and `INT32` element types.
const ONNX_INT64: i64 = 7;
const ONNX_INT32: i64 = 6;

/// Rewrites `Cast(to = INT64) -> CumSum` as `Cast(to = INT32) -> CumSum -> Cast(to =
/// INT64)`, the pattern exporters emit for position ids over masks.
///
/// tract-onnx 0.23 turns a cast to int64 into its symbolic `TDim` type, and its CumSum
/// then fails at run time ("TDim is not a number"); the int32 detour computes the same
/// values for any mask shorter than 2^31 tokens. Other engines get the graph unchanged.
pub fn cumsum_in_int32(model: &mut pb::ModelProto) {
    let Some(graph) = model.graph.as_mut() else {
        return;
    };
    let mut rewritten = Vec::with_capacity(graph.node.len());
    let casts: Vec<String> = graph
        .node
        .iter()
        .filter(|n| n.op_type == "Cast" && int_attr(n, "to", 0) == ONNX_INT64)
        .filter_map(|n| n.output.first().cloned())
        .collect();
    for mut node in std::mem::take(&mut graph.node) {
        let feeds_cumsum = |name: &str| casts.iter().any(|c| c == name);
        if node.op_type == "CumSum" && node.input.first().is_some_and(|i| feeds_cumsum(i)) {
            // Cast the int64 input down, sum in int32, cast the result back up.
            let input = node.input[0].clone();
            let narrowed = format!("{input}__failpatch_i32");
            let summed = format!(
                "{}__failpatch_i32",
                node.output.first().cloned().unwrap_or_default()
            );
            rewritten.push(cast_node(&input, &narrowed, ONNX_INT32));
            let output = std::mem::replace(&mut node.output[0], summed.clone());
            node.input[0] = narrowed;
            rewritten.push(node);
            rewritten.push(cast_node(&summed, &output, ONNX_INT64));
        } else {
            rewritten.push(node);
        }
    }
    graph.node = rewritten;
}

fn cast_node(input: &str, output: &str, to: i64) -> pb::NodeProto {
    pb::NodeProto {
        input: vec![input.to_string()],
        output: vec![output.to_string()],
        name: format!("{output}__cast"),
        op_type: "Cast".to_string(),
        attribute: vec![pb::AttributeProto {
            name: "to".to_string(),
            i: to,
            r#type: pb::attribute_proto::AttributeType::Int as i32,
            ..Default::default()
        }],
        ..Default::default()
    }
}

/// The f32 values and dims of an initializer.
fn initializer(graph: &pb::GraphProto, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
    let t = graph.initializer.iter().find(|t| t.name == name)?;
    if t.data_type != ONNX_FLOAT {
        return None;
    }
    let dims: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).ok())
        .collect::<Option<_>>()?;
    let values: Vec<f32> = if !t.raw_data.is_empty() {
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    } else {
        t.float_data.clone()
    };
    (values.len() == dims.iter().product::<usize>()).then_some((dims, values))
}

fn float_attr(node: &pb::NodeProto, name: &str, default: f32) -> f32 {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map_or(default, |a| a.f)
}

fn int_attr(node: &pb::NodeProto, name: &str, default: i64) -> i64 {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map_or(default, |a| a.i)
}

/// `W_v` as `[A, d]` if `node` is a `d -> A` MatMul/Gemm with an initializer weight.
fn projection_weight(
    graph: &pb::GraphProto,
    node: &pb::NodeProto,
    d: usize,
    a: usize,
) -> Option<Vec<f32>> {
    let (dims, w) = initializer(graph, node.input.get(1)?)?;
    let transposed = |w: &[f32]| -> Vec<f32> {
        let mut t = vec![0.0; a * d];
        for i in 0..d {
            for j in 0..a {
                t[j * d + i] = w[i * a + j];
            }
        }
        t
    };
    match node.op_type.as_str() {
        "MatMul" if dims == [d, a] => Some(transposed(&w)),
        "Gemm" => {
            let alpha = float_attr(node, "alpha", 1.0);
            if int_attr(node, "transA", 0) != 0 {
                return None;
            }
            let w = match (int_attr(node, "transB", 0) != 0, dims.as_slice()) {
                (true, [ra, rd]) if (*ra, *rd) == (a, d) => w,
                (false, [rd, ra]) if (*rd, *ra) == (d, a) => transposed(&w),
                _ => return None,
            };
            Some(w.into_iter().map(|v| v * alpha).collect())
        }
        _ => None,
    }
}

/// The last `d -> A` MatMul/Gemm in the graph: (node index, its data input).
fn find_action_out_proj(graph: &pb::GraphProto, d: usize, a: usize) -> Option<(usize, String)> {
    graph
        .node
        .iter()
        .enumerate()
        .rev()
        .find(|(_, n)| projection_weight(graph, n, d, a).is_some())
        .and_then(|(i, n)| Some((i, n.input.first()?.clone())))
        .map(|(i, input)| (i, through_reshape(graph, &input)))
}

/// If `name` is the output of a Reshape/Flatten, the tensor that was reshaped (the same
/// values in the same order), so the cut keeps the `[1, H, d]` tensor.
fn through_reshape(graph: &pb::GraphProto, name: &str) -> String {
    graph
        .node
        .iter()
        .find(|n| {
            matches!(n.op_type.as_str(), "Reshape" | "Flatten")
                && n.output.first().is_some_and(|o| o == name)
        })
        .and_then(|n| n.input.first().cloned())
        .unwrap_or_else(|| name.to_string())
}

/// `W_v`, `b_v` of the MatMul(+Add)/Gemm that consumes `hidden` (directly or through a
/// Reshape/Flatten).
fn lift_projection(
    graph: &pb::GraphProto,
    hidden: &str,
    d: usize,
    a: usize,
) -> Option<LiftedProjection> {
    let mut sources = vec![hidden.to_string()];
    for n in &graph.node {
        if matches!(n.op_type.as_str(), "Reshape" | "Flatten")
            && n.input.first().is_some_and(|i| i == hidden)
        {
            sources.extend(n.output.first().cloned());
        }
    }
    let node = graph.node.iter().find(|n| {
        n.input.first().is_some_and(|i| sources.contains(i))
            && projection_weight(graph, n, d, a).is_some()
    })?;
    let weight = projection_weight(graph, node, d, a)?;
    let bias_from = |name: &str, scale: f32| -> Option<Vec<f32>> {
        let (_, b) = initializer(graph, name)?;
        (b.len() == a).then(|| b.into_iter().map(|v| v * scale).collect())
    };
    let bias = if node.op_type == "Gemm" {
        match node.input.get(2).filter(|s| !s.is_empty()) {
            Some(c) => bias_from(c, float_attr(node, "beta", 1.0))?,
            None => vec![0.0; a],
        }
    } else {
        let out = node.output.first()?;
        graph
            .node
            .iter()
            .filter(|n| n.op_type == "Add" && n.input.iter().any(|i| i == out))
            .find_map(|n| {
                n.input
                    .iter()
                    .filter(|i| *i != out)
                    .find_map(|i| bias_from(i, 1.0))
            })
            .unwrap_or_else(|| vec![0.0; a])
    };
    Some(LiftedProjection { weight, bias })
}
