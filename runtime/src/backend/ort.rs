//! The ONNX Runtime backend (`ort` with `load-dynamic`): the shared library is opened at
//! run time from `ORT_DYLIB_PATH` or found in a Python venv's `onnxruntime` wheel
//! (`onnxruntime/capi/libonnxruntime.so.*`); nothing is downloaded at build time.

use super::{BackendError, BackendSpec, PolicyBackend, TIMESTEP, X_T};
use crate::export::graph::PreparedGraph;
use crate::export::observation::TensorData;
use crate::export::Observation;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::{Session, SessionInputValue};
use ort::value::{DynValue, TensorRef};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const NAME: &str = "ort";

/// How to install the library, for error messages.
const INSTALL_HINT: &str = "install it with `pip install onnxruntime==1.31.*` and set ORT_DYLIB_PATH to \
     .../site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1 (or run from a directory with that wheel in .venv)";

/// Finds `libonnxruntime.so*`: `ORT_DYLIB_PATH`, else a `.venv` of the current directory
/// or of an ancestor of the executable.
pub fn find_library() -> Result<PathBuf, String> {
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH") {
        let path = PathBuf::from(path);
        return if path.is_file() {
            Ok(path)
        } else {
            Err(format!(
                "ORT_DYLIB_PATH={} does not exist; {INSTALL_HINT}",
                path.display()
            ))
        };
    }
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        roots.extend(cwd.ancestors().map(Path::to_path_buf));
    }
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    for root in roots {
        let lib = root.join(".venv/lib");
        let Ok(pythons) = std::fs::read_dir(&lib) else {
            continue;
        };
        for python in pythons.flatten() {
            let capi = python.path().join("site-packages/onnxruntime/capi");
            let Ok(files) = std::fs::read_dir(&capi) else {
                continue;
            };
            let mut found: Vec<PathBuf> = files
                .flatten()
                .map(|f| f.path())
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("libonnxruntime.so"))
                })
                .collect();
            found.sort();
            if let Some(path) = found.pop() {
                return Ok(path);
            }
        }
    }
    Err(format!(
        "the ONNX Runtime shared library was not found; {INSTALL_HINT}"
    ))
}

/// The process-wide ONNX Runtime environment (ort allows one per process).
fn environment() -> Result<&'static ort::environment::Environment, BackendError> {
    static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    ENV.get_or_init(|| {
        let path = find_library()?;
        let builder = ort::environment::init_from(&path)
            .map_err(|e| format!("cannot load {}: {e}; {INSTALL_HINT}", path.display()))?;
        builder
            .with_name("failpatch")
            .build()
            .map_err(|e| e.to_string())
    })
    .as_ref()
    .map_err(|reason| BackendError::Unavailable {
        backend: NAME,
        reason: reason.clone(),
    })
}

/// A session for ONNX model bytes (e.g. [`crate::reb::export_reb_onnx`]) in the
/// process-wide environment, with the backend's settings (all graph optimisations) and
/// `threads` intra-op threads (0 = ONNX Runtime's default).
pub fn session_from_memory(model: &[u8], threads: usize) -> Result<Session, BackendError> {
    fn err(e: impl std::fmt::Display) -> BackendError {
        BackendError::Load {
            backend: NAME,
            graph: PathBuf::from("<in-memory model>"),
            reason: e.to_string(),
        }
    }
    Session::builder(environment()?)
        .map_err(err)?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(err)?
        .with_intra_threads(threads)
        .map_err(err)?
        .commit_from_memory(model)
        .map_err(err)
}

enum Feed {
    Observation(String),
    Prefix(String),
    XT,
    Timestep,
}

struct Graph {
    path: PathBuf,
    session: Session,
    feeds: Vec<(String, Feed)>,
    outputs: Vec<String>,
}

fn load_err(graph: &PreparedGraph, e: impl std::fmt::Display) -> BackendError {
    BackendError::Load {
        backend: NAME,
        graph: graph.path.clone(),
        reason: e.to_string(),
    }
}

impl Graph {
    fn load(
        graph: &PreparedGraph,
        observation: bool,
        spec: &BackendSpec,
        threads: usize,
    ) -> Result<Self, BackendError> {
        let env = environment()?;
        let mut builder = Session::builder(env)
            .map_err(|e| load_err(graph, e))?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| load_err(graph, e))?
            .with_intra_threads(threads)
            .map_err(|e| load_err(graph, e))?;
        // External data (exports over 2 GB): an uncut graph loads from its file, and ONNX
        // Runtime reads the data beside it itself; a cut one comes from memory, which has
        // no directory, so it is handed the data files.
        if !graph.external_data.is_empty() && !graph.cut {
            let session = builder
                .commit_from_file(&graph.path)
                .map_err(|e| load_err(graph, e))?;
            return Self::with_session(graph, session, observation, spec);
        }
        for location in &graph.external_data {
            let path = graph.dir().join(location);
            let bytes = std::fs::read(&path)
                .map_err(|e| load_err(graph, format!("external data {}: {e}", path.display())))?;
            builder = builder
                .with_external_initializer_file_in_memory(location, bytes.into())
                .map_err(|e| load_err(graph, e))?;
        }
        let session = builder
            .commit_from_memory(&graph.bytes)
            .map_err(|e| load_err(graph, e))?;
        Self::with_session(graph, session, observation, spec)
    }

    /// Matches the session's inputs to their feeds.
    fn with_session(
        graph: &PreparedGraph,
        session: Session,
        observation: bool,
        spec: &BackendSpec,
    ) -> Result<Self, BackendError> {
        let mut feeds = Vec::new();
        for input in session.inputs() {
            let name = input.name().to_string();
            let feed = if observation && spec.observation.iter().any(|o| o.name == name) {
                Feed::Observation(name.clone())
            } else if !observation && spec.prefix_feeds.contains(&name) {
                Feed::Prefix(name.clone())
            } else if name == X_T {
                Feed::XT
            } else if name == TIMESTEP {
                Feed::Timestep
            } else {
                return Err(load_err(graph, format!("graph input `{name}` is not fed (not an observation, prefix output, x_t or timestep)")));
            };
            feeds.push((name, feed));
        }
        let outputs = session
            .outputs()
            .iter()
            .map(|o| o.name().to_string())
            .collect();
        Ok(Self {
            path: graph.path.clone(),
            session,
            feeds,
            outputs,
        })
    }
}

/// ONNX Runtime running the prefix and step graphs.
pub struct OrtBackend {
    prefix: Option<Graph>,
    step: Graph,
    prefix_values: Vec<(String, DynValue)>,
    horizon: usize,
    action_dim: usize,
    hidden: String,
    hidden_len: usize,
}

impl OrtBackend {
    /// Loads the graphs of `spec` with one intra-op thread (the control-loop setting).
    pub fn new(spec: &BackendSpec) -> Result<Self, BackendError> {
        Self::with_threads(spec, 1)
    }

    /// Loads the graphs of `spec` with `threads` intra-op threads (0 = all cores).
    pub fn with_threads(spec: &BackendSpec, threads: usize) -> Result<Self, BackendError> {
        let prefix = spec
            .prefix
            .as_ref()
            .map(|p| Graph::load(p, true, spec, threads))
            .transpose()?;
        let step = Graph::load(&spec.step, prefix.is_none(), spec, threads)?;
        Ok(Self {
            prefix,
            step,
            prefix_values: Vec::new(),
            horizon: spec.horizon,
            action_dim: spec.action_dim,
            hidden: spec.hidden.clone(),
            hidden_len: spec.horizon * spec.hidden_dim,
        })
    }
}

fn run_err(path: &Path, e: impl std::fmt::Display) -> BackendError {
    BackendError::Run {
        backend: NAME,
        graph: path.to_path_buf(),
        reason: e.to_string(),
    }
}

fn observation_value<'a>(
    observation: &'a Observation,
    name: &str,
    path: &Path,
) -> Result<SessionInputValue<'a>, BackendError> {
    let t = observation
        .get(name)
        .ok_or_else(|| run_err(path, format!("observation `{name}` missing")))?;
    let shape = t.shape.clone();
    let value: SessionInputValue<'a> = match &t.data {
        TensorData::F32(v) => TensorRef::from_array_view((shape, &v[..])).map(Into::into),
        TensorData::F16(v) => {
            let halves: Vec<half::f16> = v.iter().map(|&b| half::f16::from_bits(b)).collect();
            ort::value::Tensor::from_array((shape, halves)).map(Into::into)
        }
        TensorData::I64(v) => TensorRef::from_array_view((shape, &v[..])).map(Into::into),
        TensorData::I32(v) => TensorRef::from_array_view((shape, &v[..])).map(Into::into),
        TensorData::Bool(v) => TensorRef::from_array_view((shape, &v[..])).map(Into::into),
    }
    .map_err(|e| run_err(path, e))?;
    Ok(value)
}

impl PolicyBackend for OrtBackend {
    fn name(&self) -> &str {
        NAME
    }

    fn run_prefix(&mut self, observation: &Observation) -> Result<(), BackendError> {
        let Some(prefix) = self.prefix.as_mut() else {
            return Ok(());
        };
        let mut inputs: Vec<(String, SessionInputValue<'_>)> =
            Vec::with_capacity(prefix.feeds.len());
        for (name, feed) in &prefix.feeds {
            match feed {
                Feed::Observation(o) => inputs.push((
                    name.clone(),
                    observation_value(observation, o, &prefix.path)?,
                )),
                _ => {
                    return Err(run_err(
                        &prefix.path,
                        format!("prefix input `{name}` must be an observation"),
                    ))
                }
            }
        }
        let path = prefix.path.clone();
        let mut outputs = prefix.session.run(inputs).map_err(|e| run_err(&path, e))?;
        self.prefix_values.clear();
        for name in &prefix.outputs {
            if self
                .step
                .feeds
                .iter()
                .any(|(n, f)| n == name && matches!(f, Feed::Prefix(_)))
            {
                let value = outputs
                    .remove(name)
                    .ok_or_else(|| run_err(&path, format!("no output `{name}`")))?;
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
        let path = self.step.path.clone();
        if x_t.len() != self.horizon * self.action_dim {
            return Err(run_err(
                &path,
                format!("x_t holds {} values, expected H * A", x_t.len()),
            ));
        }
        let t = [timestep];
        let mut inputs: Vec<(String, SessionInputValue<'_>)> =
            Vec::with_capacity(self.step.feeds.len());
        for (name, feed) in &self.step.feeds {
            let value: SessionInputValue<'_> = match feed {
                Feed::Observation(o) => observation_value(observation, o, &path)?,
                Feed::Prefix(p) => {
                    let v = self
                        .prefix_values
                        .iter()
                        .find(|(n, _)| n == p)
                        .ok_or_else(|| {
                            run_err(
                                &path,
                                format!("prefix output `{p}` missing: run the prefix first"),
                            )
                        })?;
                    SessionInputValue::from(&v.1)
                }
                Feed::XT => {
                    TensorRef::from_array_view((vec![1usize, self.horizon, self.action_dim], x_t))
                        .map_err(|e| run_err(&path, e))?
                        .into()
                }
                Feed::Timestep => TensorRef::from_array_view((vec![1usize], &t[..]))
                    .map_err(|e| run_err(&path, e))?
                    .into(),
            };
            inputs.push((name.clone(), value));
        }
        let outputs = self
            .step
            .session
            .run(inputs)
            .map_err(|e| run_err(&path, e))?;
        let value = outputs
            .get(&self.hidden)
            .ok_or_else(|| run_err(&path, format!("no output `{}`", self.hidden)))?;
        let (_, data) = value
            .try_extract_tensor::<f32>()
            .map_err(|e| run_err(&path, e))?;
        if data.len() != self.hidden_len || hidden.len() != self.hidden_len {
            return Err(BackendError::Output {
                backend: NAME,
                graph: path,
                name: self.hidden.clone(),
                expected: format!("f32 with H * d = {} values", self.hidden_len),
                found: format!("{} values", data.len()),
            });
        }
        hidden.copy_from_slice(data);
        Ok(())
    }
}
