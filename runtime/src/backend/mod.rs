//! Policy backends: what runs the frozen ONNX graphs. One trait, several engines
//! (tract, ONNX Runtime, and later plugins); the flow loop and the REB stay in
//! [`crate::policy`].

use crate::export::graph::PreparedGraph;
use crate::export::manifest::InputSpec;
use crate::export::Observation;
use std::path::PathBuf;

#[cfg(feature = "ort")]
pub mod ort;
pub mod plugin;
pub mod tract;

/// Which engine runs the graphs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    /// tract-onnx, pure Rust (the default).
    Tract,
    /// ONNX Runtime through `ort`, loading the shared library at run time.
    Ort,
}

impl BackendKind {
    /// The CLI spelling.
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Tract => "tract",
            BackendKind::Ort => "ort",
        }
    }
}

/// Everything a backend needs to build its runnable graphs.
#[derive(Clone, Debug)]
pub struct BackendSpec {
    /// The prefix graph, if the export has one.
    pub prefix: Option<PreparedGraph>,
    /// The step graph, already cut so its only output is the hidden tensor.
    pub step: PreparedGraph,
    /// The step output holding Z.
    pub hidden: String,
    /// Observation inputs (fed to the prefix, or to the step when there is no prefix).
    pub observation: Vec<InputSpec>,
    /// Step inputs fed from prefix outputs of the same name.
    pub prefix_feeds: Vec<String>,
    /// H.
    pub horizon: usize,
    /// A.
    pub action_dim: usize,
    /// d.
    pub hidden_dim: usize,
}

/// The step input holding the noisy actions `x_t` [1, H, A].
pub const X_T: &str = "x_t";
/// The step input holding the flow time `t` [1].
pub const TIMESTEP: &str = "timestep";

/// Why a backend failed. Each variant names the backend and the graph.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    /// The engine could not load or optimise a graph.
    #[error("{backend}: cannot load {graph}: {reason}")]
    Load {
        /// The backend.
        backend: &'static str,
        /// The graph file.
        graph: PathBuf,
        /// The engine's message.
        reason: String,
    },
    /// The engine failed while running a graph.
    #[error("{backend}: running {graph} failed: {reason}")]
    Run {
        /// The backend.
        backend: &'static str,
        /// The graph file.
        graph: PathBuf,
        /// The engine's message.
        reason: String,
    },
    /// A graph produced an output of the wrong size or type.
    #[error("{backend}: output `{name}` of {graph} has {found}, expected {expected}")]
    Output {
        /// The backend.
        backend: &'static str,
        /// The graph file.
        graph: PathBuf,
        /// The output name.
        name: String,
        /// What was expected.
        expected: String,
        /// What came out.
        found: String,
    },
    /// The engine panicked while loading, optimising or running a graph (e.g. an
    /// out-of-range index or an allocation it cannot make); the panic was caught and the
    /// graph's state discarded.
    #[error("{backend}: {stage} {graph} panicked: {message}")]
    Panic {
        /// The backend.
        backend: &'static str,
        /// "loading" or "running".
        stage: &'static str,
        /// The graph file.
        graph: PathBuf,
        /// The panic payload.
        message: String,
    },
    /// The engine itself is unavailable (e.g. the ONNX Runtime library is missing).
    #[error("{backend}: {reason}")]
    Unavailable {
        /// The backend.
        backend: &'static str,
        /// What is missing and how to install it.
        reason: String,
    },
}

/// The message of a caught panic's payload (`&str` or `String`; otherwise a placeholder).
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

/// A runnable frozen policy: the prefix once per chunk, then the step N times.
///
/// A backend belongs to one thread at a time (it keeps the prefix outputs and its
/// engine's state between the calls of one chunk).
pub trait PolicyBackend: Send {
    /// A short name for logs and reports ("tract", "ort", a plugin's name).
    fn name(&self) -> &str;

    /// Runs the prefix graph on the observation and keeps the outputs the step needs
    /// (a no-op for exports without a prefix).
    fn run_prefix(&mut self, observation: &Observation) -> Result<(), BackendError>;

    /// Runs the step graph for `x_t` (`H * A` values) at flow time `timestep` and writes
    /// Z (`H * d` values) into `hidden`.
    fn run_step(
        &mut self,
        observation: &Observation,
        x_t: &[f32],
        timestep: f32,
        hidden: &mut [f32],
    ) -> Result<(), BackendError>;
}

/// Creates the backend of `kind` for `spec`.
pub fn create(
    kind: BackendKind,
    spec: &BackendSpec,
) -> Result<Box<dyn PolicyBackend>, BackendError> {
    match kind {
        BackendKind::Tract => Ok(Box::new(tract::TractBackend::new(spec)?)),
        #[cfg(feature = "ort")]
        BackendKind::Ort => Ok(Box::new(ort::OrtBackend::new(spec)?)),
        #[cfg(not(feature = "ort"))]
        BackendKind::Ort => Err(BackendError::Unavailable {
            backend: "ort",
            reason: "this build of failpatch has no ONNX Runtime backend (cargo feature `ort`)"
                .into(),
        }),
    }
}
