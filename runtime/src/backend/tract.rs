//! The tract backend (pure Rust, the default): each graph is loaded, its input shapes
//! fixed from the manifest, optimised, and kept as a runnable plan with one reusable
//! state, so tract reuses its buffers between steps.

use super::{BackendError, BackendSpec, PolicyBackend, TIMESTEP, X_T};
use crate::export::graph::PreparedGraph;
use crate::export::manifest::{ElemType, InputSpec};
use crate::export::observation::TensorData;
use crate::export::Observation;
use std::path::PathBuf;
use tract_onnx::prelude::*;

const NAME: &str = "tract";

/// Where a graph input's value comes from.
#[derive(Clone, Debug)]
enum Feed {
    Observation(String),
    Prefix(String),
    XT,
    Timestep,
}

struct Graph {
    path: PathBuf,
    plan: Arc<TypedRunnableModel>,
    state: TypedSimpleState,
    feeds: Vec<Feed>,
    output_facts: Vec<TypedFact>,
}

/// tract-onnx running the prefix and step graphs.
pub struct TractBackend {
    prefix: Option<Graph>,
    step: Graph,
    /// Prefix outputs by name, kept for the steps of the current chunk.
    prefix_values: Vec<(String, TValue)>,
    /// The prefix graph's output names, in output order.
    prefix_outputs: Vec<String>,
    horizon: usize,
    action_dim: usize,
    hidden_len: usize,
}

fn load_err(graph: &PreparedGraph, e: impl std::fmt::Display) -> BackendError {
    BackendError::Load {
        backend: NAME,
        graph: graph.path.clone(),
        reason: e.to_string(),
    }
}

fn datum(dtype: ElemType) -> DatumType {
    match dtype {
        ElemType::F32 => DatumType::F32,
        ElemType::F16 => DatumType::F16,
        ElemType::I64 => DatumType::I64,
        ElemType::I32 => DatumType::I32,
        ElemType::Bool => DatumType::Bool,
    }
}

impl Graph {
    /// Loads `graph`, fixing each input's fact from where it is fed. A panic of tract's
    /// parser or optimiser (constant folding of a huge ConstantOfShape, say) becomes
    /// [`BackendError::Panic`].
    fn load(
        graph: &PreparedGraph,
        observation: &[InputSpec],
        prefix_facts: &[(String, TypedFact)],
        spec: &BackendSpec,
    ) -> Result<Self, BackendError> {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            Self::load_unguarded(graph, observation, prefix_facts, spec)
        }))
        .unwrap_or_else(|payload| {
            Err(BackendError::Panic {
                backend: NAME,
                stage: "loading",
                graph: graph.path.clone(),
                message: super::panic_message(payload.as_ref()),
            })
        })
    }

    fn load_unguarded(
        graph: &PreparedGraph,
        observation: &[InputSpec],
        prefix_facts: &[(String, TypedFact)],
        spec: &BackendSpec,
    ) -> Result<Self, BackendError> {
        let onnx = tract_onnx::onnx();
        let mut proto = onnx
            .proto_model_for_read(&mut &graph.bytes[..])
            .map_err(|e| load_err(graph, e))?;
        crate::export::graph::cumsum_in_int32(&mut proto);
        // External data (large exports) is read relative to the graph's own directory.
        let dir = graph.dir().to_str();
        let mut model = onnx
            .parse(&proto, dir)
            .map(|parsed| parsed.model)
            .map_err(|e| load_err(graph, format!("{e:?}")))?;
        let mut feeds = Vec::new();
        let outlets = model
            .input_outlets()
            .map_err(|e| load_err(graph, e))?
            .to_vec();
        for (i, outlet) in outlets.iter().enumerate() {
            let name = model.node(outlet.node).name.clone();
            let (feed, fact) = if let Some(obs) = observation.iter().find(|o| o.name == name) {
                (
                    Feed::Observation(name.clone()),
                    InferenceFact::dt_shape(datum(obs.dtype), obs.shape.clone()),
                )
            } else if let Some((_, fact)) = prefix_facts.iter().find(|(n, _)| *n == name) {
                (
                    Feed::Prefix(name.clone()),
                    InferenceFact::from(fact.clone()),
                )
            } else if name == X_T {
                (
                    Feed::XT,
                    InferenceFact::dt_shape(DatumType::F32, vec![1, spec.horizon, spec.action_dim]),
                )
            } else if name == TIMESTEP {
                (
                    Feed::Timestep,
                    InferenceFact::dt_shape(DatumType::F32, vec![1usize]),
                )
            } else {
                return Err(load_err(graph, format!("graph input `{name}` is not fed (not an observation, prefix output, x_t or timestep)")));
            };
            model
                .set_input_fact(i, fact)
                .map_err(|e| load_err(graph, e))?;
            feeds.push(feed);
        }
        let optimized = model
            .into_optimized()
            .map_err(|e| load_err(graph, format!("{e:?}")))?;
        let output_facts = (0..optimized.outputs.len())
            .map(|i| optimized.output_fact(i).cloned())
            .collect::<TractResult<Vec<_>>>()
            .map_err(|e| load_err(graph, e))?;
        let plan = optimized.into_runnable().map_err(|e| load_err(graph, e))?;
        let state = plan.spawn().map_err(|e| load_err(graph, e))?;
        let plan: Arc<TypedRunnableModel> = plan;
        Ok(Self {
            path: graph.path.clone(),
            plan,
            state,
            feeds,
            output_facts,
        })
    }

    /// Runs the graph; a panic inside tract (an out-of-range Gather index, a tensor too
    /// large to allocate) becomes [`BackendError::Panic`] and the state is spawned afresh,
    /// so the next run starts clean.
    fn run(&mut self, inputs: TVec<TValue>) -> Result<TVec<TValue>, BackendError> {
        let state = &mut self.state;
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| state.run(inputs))) {
            Ok(result) => result.map_err(|e| BackendError::Run {
                backend: NAME,
                graph: self.path.clone(),
                reason: format!("{e:?}"),
            }),
            Err(payload) => {
                let message = super::panic_message(payload.as_ref());
                if let Ok(fresh) = self.plan.spawn() {
                    self.state = fresh;
                }
                Err(BackendError::Panic {
                    backend: NAME,
                    stage: "running",
                    graph: self.path.clone(),
                    message,
                })
            }
        }
    }
}

fn tensor(shape: &[usize], data: &TensorData) -> TractResult<Tensor> {
    Ok(match data {
        TensorData::F32(v) => Tensor::from_shape(shape, v)?,
        TensorData::F16(v) => {
            let halves: Vec<f16> = v.iter().map(|&b| f16::from_bits(b)).collect();
            Tensor::from_shape(shape, &halves)?
        }
        TensorData::I64(v) => Tensor::from_shape(shape, v)?,
        TensorData::I32(v) => Tensor::from_shape(shape, v)?,
        TensorData::Bool(v) => Tensor::from_shape(shape, v)?,
    })
}

impl TractBackend {
    /// Loads and optimises the graphs of `spec`.
    pub fn new(spec: &BackendSpec) -> Result<Self, BackendError> {
        let (prefix, prefix_facts) = match &spec.prefix {
            Some(graph) => {
                let g = Graph::load(graph, &spec.observation, &[], spec)?;
                let facts: Vec<(String, TypedFact)> = graph
                    .outputs
                    .iter()
                    .cloned()
                    .zip(g.output_facts.iter().cloned())
                    .collect();
                (Some(g), facts)
            }
            None => (None, Vec::new()),
        };
        let step_obs: &[InputSpec] = if spec.prefix.is_some() {
            &[]
        } else {
            &spec.observation
        };
        let step = Graph::load(&spec.step, step_obs, &prefix_facts, spec)?;
        let expected = spec.horizon * spec.hidden_dim;
        let fact = &step.output_facts[0];
        let count = fact
            .shape
            .as_concrete()
            .and_then(|s| s.iter().try_fold(1usize, |n, &d| n.checked_mul(d)));
        if fact.datum_type != DatumType::F32 || count != Some(expected) {
            return Err(BackendError::Output {
                backend: NAME,
                graph: spec.step.path.clone(),
                name: spec.hidden.clone(),
                expected: format!("f32 with H * d = {expected} values"),
                found: format!("{fact:?}"),
            });
        }
        Ok(Self {
            prefix,
            step,
            prefix_values: Vec::new(),
            prefix_outputs: spec
                .prefix
                .as_ref()
                .map_or_else(Vec::new, |p| p.outputs.clone()),
            horizon: spec.horizon,
            action_dim: spec.action_dim,
            hidden_len: expected,
        })
    }
}

fn feed_inputs(
    feeds: &[Feed],
    observation: &Observation,
    prefix_values: &[(String, TValue)],
    x_t: Option<(&[f32], usize, usize)>,
    timestep: f32,
    path: &std::path::Path,
) -> Result<TVec<TValue>, BackendError> {
    let run_err = |reason: String| BackendError::Run {
        backend: NAME,
        graph: path.to_path_buf(),
        reason,
    };
    feeds
        .iter()
        .map(|feed| match feed {
            Feed::Observation(name) => {
                let t = observation
                    .get(name)
                    .ok_or_else(|| run_err(format!("observation `{name}` missing")))?;
                tensor(&t.shape, &t.data)
                    .map(TValue::from)
                    .map_err(|e| run_err(e.to_string()))
            }
            Feed::Prefix(name) => prefix_values
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, v)| v.clone())
                .ok_or_else(|| {
                    run_err(format!(
                        "prefix output `{name}` missing: run the prefix first"
                    ))
                }),
            Feed::XT => {
                let (x, h, a) = x_t.ok_or_else(|| run_err("x_t fed to the prefix".into()))?;
                Tensor::from_shape(&[1, h, a], x)
                    .map(TValue::from)
                    .map_err(|e| run_err(e.to_string()))
            }
            Feed::Timestep => Ok(TValue::from(tensor1(&[timestep]))),
        })
        .collect()
}

impl PolicyBackend for TractBackend {
    fn name(&self) -> &str {
        NAME
    }

    fn run_prefix(&mut self, observation: &Observation) -> Result<(), BackendError> {
        let Some(prefix) = self.prefix.as_mut() else {
            return Ok(());
        };
        let inputs = feed_inputs(&prefix.feeds, observation, &[], None, 0.0, &prefix.path)?;
        let outputs = prefix.run(inputs)?;
        let names: Vec<String> = self
            .step
            .feeds
            .iter()
            .filter_map(|f| match f {
                Feed::Prefix(n) => Some(n.clone()),
                _ => None,
            })
            .collect();
        self.prefix_values.clear();
        for (name, value) in self.prefix_outputs.iter().zip(outputs) {
            if names.contains(name) {
                self.prefix_values.push((name.clone(), value));
            }
        }
        Ok(())
    }

    fn run_step(
        &mut self,
        observation: &Observation,
        x_t: &[f32],
        timestep: f32,
        hidden: &mut [f32],
    ) -> Result<(), BackendError> {
        let (h, a) = (self.horizon, self.action_dim);
        if x_t.len() != h * a {
            return Err(BackendError::Run {
                backend: NAME,
                graph: self.step.path.clone(),
                reason: format!("x_t holds {} values, expected H * A = {}", x_t.len(), h * a),
            });
        }
        let inputs = feed_inputs(
            &self.step.feeds,
            observation,
            &self.prefix_values,
            Some((x_t, h, a)),
            timestep,
            &self.step.path,
        )?;
        let outputs = self.step.run(inputs)?;
        let view = outputs[0]
            .try_as_plain_ram()
            .map_err(|e| BackendError::Run {
                backend: NAME,
                graph: self.step.path.clone(),
                reason: e.to_string(),
            })?;
        let out = view.as_slice::<f32>().map_err(|e| BackendError::Run {
            backend: NAME,
            graph: self.step.path.clone(),
            reason: e.to_string(),
        })?;
        if out.len() != self.hidden_len || hidden.len() != self.hidden_len {
            return Err(BackendError::Output {
                backend: NAME,
                graph: self.step.path.clone(),
                name: "hidden".into(),
                expected: format!("{} values", self.hidden_len),
                found: format!("{} values", out.len()),
            });
        }
        hidden.copy_from_slice(out);
        Ok(())
    }
}
