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
    /// An initializer's external data is unsafe or inconsistent: its `location` leaves the
    /// model's directory (absolute, `..`, a symlink out of it) or is not a regular file,
    /// or its `offset`/`length` do not fit the file or the tensor.
    #[error("{path}: initializer `{tensor}`: external data {reason}")]
    ExternalData {
        /// The model file.
        path: PathBuf,
        /// The initializer.
        tensor: String,
        /// What is wrong.
        reason: String,
    },
    /// A `ConstantOfShape` or `Range` with constant inputs would create more elements
    /// than [`crate::limits::MAX_CONSTANT_ELEMENTS`] (the engines fold it while loading).
    #[error("{path}: node `{node}` ({op}) would create {elements} elements, more than the limit of {cap}")]
    ConstantTooLarge {
        /// The model file.
        path: PathBuf,
        /// The node's name.
        node: String,
        /// Its op.
        op: String,
        /// The elements it would create (saturated at u64::MAX).
        elements: u64,
        /// The cap.
        cap: u64,
    },
    /// The `W_v` or `b_v` lifted from the step graph (or read from `action_proj`) holds
    /// NaN or Inf.
    #[error("{path}: {tensor} holds a non-finite value {value} at flat index {index}")]
    NonFiniteProjection {
        /// The step graph (or the projection file).
        path: PathBuf,
        /// `W_v` or `b_v`.
        tensor: &'static str,
        /// The first bad index.
        index: usize,
        /// Its value.
        value: f32,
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
    /// Integer graph inputs used as `Gather` indices into an initializer table (token ids
    /// into an embedding, directly or through Cast/Reshape/Squeeze/Unsqueeze/Flatten),
    /// with the table's size along the gathered axis: ids must lie in `0..size`.
    pub vocabularies: Vec<(String, usize)>,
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

impl LiftedProjection {
    /// NaN or Inf in `W_v` or `b_v` (a lifted or read projection) is an error: the flow
    /// loop would turn every action into NaN.
    pub fn check_finite(&self, path: &Path) -> Result<(), GraphError> {
        for (tensor, values) in [("W_v", &self.weight), ("b_v", &self.bias)] {
            if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(GraphError::NonFiniteProjection {
                    path: path.to_path_buf(),
                    tensor,
                    index,
                    value,
                });
            }
        }
        Ok(())
    }
}

/// Reads and decodes an ONNX file.
pub fn read_model(path: &Path) -> Result<pb::ModelProto, GraphError> {
    let bytes =
        crate::limits::read_file(path, crate::limits::MAX_ONNX_BYTES).map_err(|source| {
            GraphError::Io {
                path: path.to_path_buf(),
                source,
            }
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
    if let Some(graph) = &model.graph {
        for t in &graph.initializer {
            if t.data_location == Some(1) {
                external_range(t, path)?;
            }
        }
        check_constant_sizes(graph, path)?;
    }
    Ok(model)
}

/// The values of a constant tensor (an initializer or a `Constant` node's `value`) as f64,
/// for the small integer and float tensors that size other tensors.
fn constant_values(graph: &pb::GraphProto, name: &str) -> Option<Vec<f64>> {
    let t = graph
        .initializer
        .iter()
        .find(|t| t.name == name)
        .or_else(|| {
            graph
                .node
                .iter()
                .find(|n| n.op_type == "Constant" && n.output.first().is_some_and(|o| o == name))
                .and_then(|n| n.attribute.iter().find(|a| a.name == "value"))
                .and_then(|a| a.t.as_ref())
        })?;
    if t.data_location == Some(1) || t.raw_data.len() > 64 * 8 {
        return None;
    }
    let raw = |size: usize| t.raw_data.chunks_exact(size);
    Some(match t.data_type {
        7 if !t.raw_data.is_empty() => raw(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f64)
            .collect(),
        7 => t.int64_data.iter().map(|&v| v as f64).collect(),
        6 if !t.raw_data.is_empty() => raw(4)
            .map(|b| i32::from_le_bytes(b.try_into().unwrap_or([0; 4])) as f64)
            .collect(),
        6 => t.int32_data.iter().map(|&v| v as f64).collect(),
        1 if !t.raw_data.is_empty() => raw(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap_or([0; 4])) as f64)
            .collect(),
        1 => t.float_data.iter().map(|&v| v as f64).collect(),
        _ => return None,
    })
}

/// Refuses a `ConstantOfShape` or `Range` of constant inputs that would create more than
/// [`crate::limits::MAX_CONSTANT_ELEMENTS`] elements: tract folds them while loading (and
/// panics, or the process runs out of memory, when they are huge).
fn check_constant_sizes(graph: &pb::GraphProto, path: &Path) -> Result<(), GraphError> {
    let cap = crate::limits::MAX_CONSTANT_ELEMENTS;
    for node in &graph.node {
        let input = |i: usize| {
            node.input
                .get(i)
                .filter(|s| !s.is_empty())
                .and_then(|s| constant_values(graph, s))
        };
        let elements = match node.op_type.as_str() {
            "ConstantOfShape" => input(0).map(|dims| {
                dims.iter()
                    .try_fold(1u64, |acc, &d| {
                        if d < 0.0 {
                            return None;
                        }
                        acc.checked_mul(d as u64)
                    })
                    .unwrap_or(u64::MAX)
            }),
            "Range" => match (input(0), input(1), input(2)) {
                (Some(start), Some(limit), Some(delta))
                    if start.len() == 1 && limit.len() == 1 && delta.len() == 1 =>
                {
                    let n = ((limit[0] - start[0]) / delta[0]).ceil();
                    Some(if n.is_nan() || n <= 0.0 {
                        0
                    } else if n >= u64::MAX as f64 {
                        u64::MAX
                    } else {
                        n as u64
                    })
                }
                _ => None,
            },
            _ => None,
        };
        if let Some(elements) = elements.filter(|&n| n > cap) {
            return Err(GraphError::ConstantTooLarge {
                path: path.to_path_buf(),
                node: node.name.clone(),
                op: node.op_type.clone(),
                elements,
                cap,
            });
        }
    }
    Ok(())
}

/// Bytes per element of an ONNX data type (None for strings and unknown types).
fn elem_size(data_type: i32) -> Option<u64> {
    Some(match data_type {
        2 | 3 | 9 => 1,        // UINT8, INT8, BOOL
        4 | 5 | 10 | 16 => 2,  // UINT16, INT16, FLOAT16, BFLOAT16
        1 | 6 | 12 => 4,       // FLOAT, INT32, UINT32
        7 | 11 | 13 | 14 => 8, // INT64, DOUBLE, UINT64, COMPLEX64
        15 => 16,              // COMPLEX128
        _ => return None,
    })
}

/// Where an initializer's external data lies: the file (inside the model's directory,
/// symlinks resolved), the offset and the length, checked against the file's real size and
/// the tensor's dims before anything is read or allocated.
fn external_range(t: &pb::TensorProto, path: &Path) -> Result<(PathBuf, u64, u64), GraphError> {
    use std::path::Component;
    let bad = |reason: String| GraphError::ExternalData {
        path: path.to_path_buf(),
        tensor: t.name.clone(),
        reason,
    };
    let key = |k: &str| {
        t.external_data
            .iter()
            .find(|e| e.key == k)
            .map(|e| &e.value)
    };
    let location = key("location").ok_or_else(|| bad("has no location".into()))?;
    let number = |k: &str| -> Result<Option<u64>, GraphError> {
        key(k)
            .map(|v| {
                v.parse::<u64>()
                    .map_err(|_| bad(format!("{k} `{v}` is not a number")))
            })
            .transpose()
    };
    let offset = number("offset")?.unwrap_or(0);
    let length = number("length")?;
    let rel = Path::new(location);
    if location.is_empty()
        || rel.is_absolute()
        || rel
            .components()
            .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(bad(format!(
            "location `{location}` must be a relative path inside the model's directory (no `..`, not absolute)"
        )));
    }
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| GraphError::Io { path: p, source }
    };
    let dir = dir.canonicalize().map_err(io(dir))?;
    let joined = dir.join(rel);
    let file = joined.canonicalize().map_err(io(&joined))?;
    if !file.starts_with(&dir) {
        return Err(bad(format!(
            "location `{location}` resolves to {}, outside the model's directory {}",
            file.display(),
            dir.display()
        )));
    }
    let meta = std::fs::metadata(&file).map_err(io(&file))?;
    if !meta.is_file() {
        return Err(bad(format!("location `{location}` is not a regular file")));
    }
    let expected = t
        .dims
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(u64::try_from(d).ok()?))
        .ok_or_else(|| bad(format!("dims {:?} are negative or too large", t.dims)))?;
    let expected = elem_size(t.data_type).and_then(|size| expected.checked_mul(size));
    let length = match (length, expected) {
        (Some(l), Some(e)) if l != e => {
            return Err(bad(format!(
                "length {l} is not the {e} bytes of dims {:?}",
                t.dims
            )))
        }
        (Some(l), _) => l,
        (None, Some(e)) => e,
        (None, None) => meta.len().saturating_sub(offset),
    };
    match offset.checked_add(length) {
        Some(end) if end <= meta.len() => Ok((file, offset, length)),
        _ => Err(bad(format!(
            "offset {offset} + length {length} is past the end of `{location}` ({} bytes)",
            meta.len()
        ))),
    }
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
    let Some(graph) = model.graph.as_mut() else {
        return Ok(());
    };
    for t in &mut graph.initializer {
        if t.data_location != Some(1) || !wanted(&t.dims) {
            continue;
        }
        // Checked against the file's real size: `length` never sizes an allocation alone.
        let (file_path, offset, length) = external_range(t, path)?;
        let io = |source| GraphError::Io {
            path: file_path.clone(),
            source,
        };
        let (mut file, _) = crate::limits::open_regular(&file_path, u64::MAX).map_err(io)?;
        file.seek(SeekFrom::Start(offset)).map_err(io)?;
        let len = usize::try_from(length).map_err(|_| GraphError::ExternalData {
            path: path.to_path_buf(),
            tensor: t.name.clone(),
            reason: format!("length {length} does not fit in memory"),
        })?;
        let mut raw = vec![0u8; len];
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
        let lifted = lift_projection(graph, &hidden, hidden_dim, action_dim).ok_or_else(no_proj)?;
        lifted.check_finite(path)?;
        Some(lifted)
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
    let vocabularies = gather_index_inputs(&graph, &initializers);
    PreparedGraph {
        vocabularies,
        path: path.to_path_buf(),
        outputs: graph.output.iter().map(|o| o.name.clone()).collect(),
        inputs,
        bytes: model.encode_to_vec(),
        external_data,
        cut,
    }
}

/// The graph inputs whose values index a `Gather` on an initializer table (directly or
/// through value-preserving ops), with the table's size along the gathered axis; the
/// smallest when an input indexes several tables.
fn gather_index_inputs(
    graph: &pb::GraphProto,
    initializers: &HashSet<&str>,
) -> Vec<(String, usize)> {
    let inputs: HashSet<&str> = graph
        .input
        .iter()
        .map(|i| i.name.as_str())
        .filter(|n| !initializers.contains(n))
        .collect();
    // The node writing each tensor.
    let writer: std::collections::HashMap<&str, &pb::NodeProto> = graph
        .node
        .iter()
        .flat_map(|n| n.output.iter().map(move |o| (o.as_str(), n)))
        .collect();
    let mut found: Vec<(String, usize)> = Vec::new();
    for node in graph.node.iter().filter(|n| n.op_type == "Gather") {
        let (Some(table), Some(indices)) = (node.input.first(), node.input.get(1)) else {
            continue;
        };
        let Some(t) = graph.initializer.iter().find(|t| &t.name == table) else {
            continue;
        };
        let rank = t.dims.len() as i64;
        let axis = int_attr(node, "axis", 0);
        let axis = if axis < 0 { axis + rank } else { axis };
        let Some(size) = usize::try_from(axis)
            .ok()
            .and_then(|a| t.dims.get(a))
            .and_then(|&d| usize::try_from(d).ok())
        else {
            continue;
        };
        // Walk back through ops that keep the values (at most a few hops).
        let mut name = indices.as_str();
        for _ in 0..8 {
            match writer.get(name) {
                Some(n)
                    if matches!(
                        n.op_type.as_str(),
                        "Cast" | "Reshape" | "Squeeze" | "Unsqueeze" | "Flatten" | "Identity"
                    ) =>
                {
                    match n.input.first() {
                        Some(i) => name = i,
                        None => break,
                    }
                }
                _ => break,
            }
        }
        if !inputs.contains(name) {
            continue;
        }
        match found.iter_mut().find(|(n, _)| n == name) {
            Some(entry) => entry.1 = entry.1.min(size),
            None => found.push((name.to_string(), size)),
        }
    }
    found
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
    (Some(values.len()) == crate::limits::elements(&dims, usize::MAX)).then_some((dims, values))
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
