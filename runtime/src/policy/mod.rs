//! The frozen policy (contract 2): loading an ONNX export and the flow-matching loop
//! with in-loop REB patching.
//!
//! Per chunk: the prefix graph once, then for `i in 0..N`: `t = 1 - i/N`,
//! `Z = step(prefix outputs or observation, x, t)`, `Z' = patch(Z)` (Top-1, when a REB is
//! given), `v = Z' W_v^T + b_v`, `x = x + dt * v` with `dt = -1/N`. The final `x` is
//! unnormalised per dimension `j < len(q01)` as `(x + 1) / 2 * (q99 - q01 + 1e-6) + q01`
//! and the `robot_action_dims` columns are kept in order.

// The export format lives below this module and the backends (crate::export); its
// modules and types stay reachable here, where users of the policy look for them.
pub use crate::export::{graph, manifest, observation};
pub use crate::export::{ElemType, InputSpec, InputTensor, Manifest, ManifestError};
pub use crate::export::{Observation, ObservationError, TensorData};

use crate::backend::{self, BackendError, BackendKind, BackendSpec, PolicyBackend, TIMESTEP, X_T};
use crate::kernels::{Kernel, PackedMatrix};
use crate::preprocess::{PreprocessError, Preprocessor};
use crate::reb::{PatchError, PatchInfo, Patcher, PatcherError, PatcherOptions, Reb, MAX_ROUTES};
use graph::{GraphError, LiftedProjection};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Why a policy could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// `policy.json` is missing, malformed, or lacks a key.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// An ONNX file is unreadable or corrupt, or the hidden tensor cannot be found.
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// A graph input that nothing feeds.
    #[error("{graph}: input `{input}` is not fed by the manifest (observation), the prefix outputs, `x_t` or `timestep`")]
    UnfedInput {
        /// The graph file.
        graph: PathBuf,
        /// The input name.
        input: String,
    },
    /// A graph input whose declared shape disagrees with the manifest.
    #[error("{graph}: input `{input}` is declared as {declared}, the manifest implies {expected}")]
    InputShape {
        /// The graph file.
        graph: PathBuf,
        /// The input name.
        input: String,
        /// The graph's declaration.
        declared: String,
        /// What the manifest implies.
        expected: String,
    },
    /// The frozen projection file is missing or malformed.
    #[error("action_proj {path}: {reason}")]
    ActionProj {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The REB does not fit the policy.
    #[error("the REB has hidden_dim {reb}, the policy's hidden_dim is {policy}")]
    RebMismatch {
        /// The REB's d.
        reb: usize,
        /// The policy's d.
        policy: usize,
    },
    /// The patcher cannot hold H rows.
    #[error("the patcher holds at most {max_rows} rows, the policy's horizon is {horizon}")]
    PatcherTooSmall {
        /// The patcher's limit.
        max_rows: usize,
        /// H.
        horizon: usize,
    },
    /// The patcher options are invalid for the REB.
    #[error(transparent)]
    Patcher(#[from] PatcherError),
    /// The observation does not match the manifest.
    #[error(transparent)]
    Observation(#[from] ObservationError),
    /// A caller's output buffer for `Z` has the wrong length.
    #[error("the hidden-state buffer holds {found} values, H * d = {expected}")]
    HiddenBuffer {
        /// `H * d`.
        expected: usize,
        /// The buffer's length.
        found: usize,
    },
    /// The caller's noise has the wrong size or holds NaN/Inf.
    #[error("noise must hold H * A = {expected} finite values, got {found} values{}", if *.non_finite { " with NaN/Inf" } else { "" })]
    Noise {
        /// H * A.
        expected: usize,
        /// What was given.
        found: usize,
        /// Whether it held NaN/Inf.
        non_finite: bool,
    },
    /// An integer observation tensor that indexes an embedding table (token ids) holds
    /// an id outside the table: the graph would index out of range.
    #[error("observation tensor `{input}`: token id {id} at position {position} is outside the vocabulary of {vocab}")]
    TokenOutOfVocabulary {
        /// The observation tensor.
        input: String,
        /// The id.
        id: i64,
        /// Its flat index.
        position: usize,
        /// The table's size: ids must lie in `0..vocab`.
        vocab: usize,
    },
    /// The chunk's final actions hold NaN or Inf (a graph that outputs NaN, or finite but
    /// huge hidden states or weights that overflow): nothing is returned as OK.
    #[error("the chunk's actions hold a non-finite value {value} at flat index {index} (the policy graph or its weights overflow)")]
    NonFiniteOutput {
        /// The first bad index of the normalised `x` `[H, A]`.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// The backend failed.
    #[error(transparent)]
    Backend(#[from] BackendError),
    /// The patch rejected the step's hidden states (e.g. NaN from the graph).
    #[error("patch at denoising step {step}: {source}")]
    Patch {
        /// The step index.
        step: usize,
        /// The patch error.
        source: PatchError,
    },
}

/// What one chunk did: actions, routes, probabilities and timings.
#[derive(Clone, Debug, PartialEq)]
pub struct Chunk {
    /// Unnormalised actions `[H, robot dims]`, row-major.
    pub actions: Vec<f32>,
    /// Number of robot dims per row.
    pub robot_dims: usize,
    /// The final normalised `x` `[H, A]`.
    pub actions_normalized: Vec<f32>,
    /// The route of every denoising step (0 = Null; all 0 without a REB).
    pub routes: Vec<u32>,
    /// Router probabilities per step (`K + 1` valid entries; empty without a REB).
    pub probs: Vec<[f32; MAX_ROUTES]>,
    /// Number of routes (`K + 1`, 0 without a REB).
    pub num_routes: usize,
    /// Timings.
    pub timings: ChunkTimings,
}

impl Chunk {
    /// An empty chunk with room for one chunk of `manifest`'s policy, for
    /// [`Policy::infer_into`] to fill without allocating.
    pub fn for_manifest(manifest: &Manifest) -> Self {
        let (h, n) = (manifest.horizon, manifest.num_steps);
        Self {
            actions: Vec::with_capacity(h * manifest.robot_action_dims.len()),
            robot_dims: manifest.robot_action_dims.len(),
            actions_normalized: Vec::with_capacity(h * manifest.action_dim),
            routes: Vec::with_capacity(n),
            probs: Vec::with_capacity(n),
            num_routes: 0,
            timings: ChunkTimings {
                steps: Vec::with_capacity(n),
                patches: Vec::with_capacity(n),
                ..ChunkTimings::default()
            },
        }
    }
}

/// Where a chunk's time went.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ChunkTimings {
    /// The prefix graph.
    pub prefix: Duration,
    /// Each step graph.
    pub steps: Vec<Duration>,
    /// Each patch (REB + `W_v`).
    pub patches: Vec<Duration>,
    /// The whole chunk.
    pub total: Duration,
}

/// Where the initial noise comes from.
#[derive(Clone, Copy, Debug)]
pub enum Noise<'a> {
    /// `H * A` values from the caller (`noise` [1, H, A]).
    Given(&'a [f32]),
    /// `N(0, I)` from a seed.
    Seed(u64),
}

/// A loaded frozen policy with its backend and the flow loop's buffers.
pub struct Policy {
    manifest: Manifest,
    dir: PathBuf,
    backend: Box<dyn PolicyBackend>,
    /// `W_v` packed `[A, d]`, and `b_v`.
    w_v: PackedMatrix,
    b_v: Vec<f32>,
    kernel: Kernel,
    x: Vec<f32>,
    hidden: Vec<f32>,
    patched: Vec<f32>,
    velocity: Vec<f32>,
    /// Token-id tensors and their vocabulary sizes.
    vocabularies: Vec<(String, usize)>,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("dir", &self.dir)
            .field("backend", &self.backend.name())
            .field("manifest", &self.manifest)
            .finish_non_exhaustive()
    }
}

/// The graphs of a policy directory, prepared for any backend.
#[derive(Clone, Debug)]
pub struct PolicyExport {
    /// The manifest.
    pub manifest: Manifest,
    /// The directory.
    pub dir: PathBuf,
    /// What a backend needs.
    pub spec: BackendSpec,
    /// `W_v` `[A, d]` and `b_v` `[A]`.
    pub projection: LiftedProjection,
    /// Observation tensors of token ids and their vocabulary sizes (from the graphs'
    /// `Gather`s on embedding tables): checked before every inference.
    pub vocabularies: Vec<(String, usize)>,
}

impl PolicyExport {
    /// Reads the manifest, the graphs and the frozen projection, and checks that every
    /// graph input is fed.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let manifest = Manifest::load(dir)?;
        let (h, a, d) = (manifest.horizon, manifest.action_dim, manifest.hidden_dim);
        let prefix = match &manifest.prefix {
            Some(file) => {
                let path = dir.join(file);
                Some(graph::prepare(&path, graph::read_model(&path)?))
            }
            None => None,
        };
        let step_path = dir.join(&manifest.step);
        let step_model = graph::read_model(&step_path)?;
        let (step, hidden, lifted) = graph::prepare_step(
            &step_path,
            step_model,
            manifest.hidden_output.as_deref(),
            d,
            a,
            manifest.action_proj.is_none(),
        )?;
        let projection = match (&manifest.action_proj, lifted) {
            (Some(file), _) => read_action_proj(&dir.join(file), a, d)?,
            (None, Some(lifted)) => lifted,
            (None, None) => unreachable!("prepare_step lifts W_v when there is no action_proj"),
        };

        // Every input must be fed, with shapes consistent with the manifest.
        let mut prefix_feeds = Vec::new();
        if let Some(prefix) = &prefix {
            for input in &prefix.inputs {
                let Some(spec) = manifest.observation.iter().find(|o| o.name == input.name) else {
                    return Err(PolicyError::UnfedInput {
                        graph: prefix.path.clone(),
                        input: input.name.clone(),
                    });
                };
                check_declared(&prefix.path, input, &spec.shape)?;
            }
        }
        for input in &step.inputs {
            let name = input.name.as_str();
            let from_prefix = prefix
                .as_ref()
                .is_some_and(|p| p.outputs.iter().any(|o| o == name));
            if name == X_T {
                check_declared(&step.path, input, &[1, h, a])?;
            } else if name == TIMESTEP {
                check_declared(&step.path, input, &[1])?;
            } else if from_prefix {
                prefix_feeds.push(name.to_string());
            } else if let Some(spec) = manifest
                .observation
                .iter()
                .find(|o| o.name == name)
                .filter(|_| prefix.is_none())
            {
                check_declared(&step.path, input, &spec.shape)?;
            } else {
                return Err(PolicyError::UnfedInput {
                    graph: step.path.clone(),
                    input: name.to_string(),
                });
            }
        }
        // Token ids index embedding tables: the observation inputs the graph that takes
        // the observation gathers with (the prefix, or the step without one).
        let mut vocabularies: Vec<(String, usize)> = Vec::new();
        let observed = prefix.as_ref().unwrap_or(&step);
        for (name, size) in &observed.vocabularies {
            let integer = manifest
                .observation
                .iter()
                .any(|o| &o.name == name && matches!(o.dtype, ElemType::I64 | ElemType::I32));
            if integer {
                vocabularies.push((name.clone(), *size));
            }
        }
        let spec = BackendSpec {
            prefix,
            step,
            hidden,
            observation: manifest.observation.clone(),
            prefix_feeds,
            horizon: h,
            action_dim: a,
            hidden_dim: d,
        };
        Ok(Self {
            manifest,
            dir: dir.to_path_buf(),
            spec,
            projection,
            vocabularies,
        })
    }
}

/// Every token id must index its embedding table: `0 <= id < vocab`.
fn check_tokens(
    vocabularies: &[(String, usize)],
    observation: &Observation,
) -> Result<(), PolicyError> {
    for (name, vocab) in vocabularies {
        let Some(t) = observation.get(name) else {
            continue;
        };
        let bad = |id: i64| id < 0 || id as u64 >= *vocab as u64;
        let found = match &t.data {
            TensorData::I64(v) => v.iter().position(|&id| bad(id)).map(|i| (i, v[i])),
            TensorData::I32(v) => v
                .iter()
                .position(|&id| bad(id as i64))
                .map(|i| (i, v[i] as i64)),
            _ => None,
        };
        if let Some((position, id)) = found {
            return Err(PolicyError::TokenOutOfVocabulary {
                input: name.clone(),
                id,
                position,
                vocab: *vocab,
            });
        }
    }
    Ok(())
}

/// A declared static shape must equal the expected one (symbolic dims pass).
fn check_declared(
    graph: &Path,
    input: &graph::GraphInput,
    expected: &[usize],
) -> Result<(), PolicyError> {
    let Some(shape) = &input.shape else {
        return Ok(());
    };
    let matches = shape.len() == expected.len()
        && shape
            .iter()
            .zip(expected)
            .all(|(d, e)| d.is_none_or(|d| d == *e));
    if matches {
        return Ok(());
    }
    let show: Vec<String> = shape
        .iter()
        .map(|d| d.map_or("?".to_string(), |d| d.to_string()))
        .collect();
    Err(PolicyError::InputShape {
        graph: graph.to_path_buf(),
        input: input.name.clone(),
        declared: format!("[{}]", show.join(", ")),
        expected: format!("{expected:?}"),
    })
}

/// Reads `action_proj.weight` [A, d] and `action_proj.bias` [A] (F32/BF16/F16).
fn read_action_proj(path: &Path, a: usize, d: usize) -> Result<LiftedProjection, PolicyError> {
    let err = |reason: String| PolicyError::ActionProj {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = crate::limits::read_file(path, crate::limits::MAX_TENSOR_FILE_BYTES)
        .map_err(|e| err(e.to_string()))?;
    let file = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| err(format!("not valid safetensors: {e}")))?;
    let take = |name: &str, shape: &[usize]| -> Result<Vec<f32>, PolicyError> {
        let view = file
            .tensor(name)
            .map_err(|_| err(format!("tensor `{name}` is missing")))?;
        if view.shape() != shape {
            return Err(err(format!(
                "tensor `{name}` has shape {:?}, expected {shape:?}",
                view.shape()
            )));
        }
        crate::reb::decode_weights(name, view.dtype(), view.data()).map_err(|e| match e {
            crate::reb::LoadError::NonFinite { index, value, .. } => {
                PolicyError::Graph(GraphError::NonFiniteProjection {
                    path: path.to_path_buf(),
                    tensor: if name.ends_with("weight") {
                        "W_v"
                    } else {
                        "b_v"
                    },
                    index,
                    value,
                })
            }
            e => err(e.to_string()),
        })
    };
    Ok(LiftedProjection {
        weight: take("action_proj.weight", &[a, d])?,
        bias: take("action_proj.bias", &[a])?,
    })
}

impl Policy {
    /// Loads a policy directory and creates the backend of `kind`.
    pub fn load(dir: &Path, kind: BackendKind) -> Result<Self, PolicyError> {
        let export = PolicyExport::load(dir)?;
        let backend = backend::create(kind, &export.spec)?;
        Ok(Self::with_backend(export, backend))
    }

    /// Loads a policy directory on the plugin backend at `location`, `PATH[?config]`
    /// (contract 5; the config is passed to the plugin as it is).
    pub fn load_plugin(dir: &Path, location: &str) -> Result<Self, PolicyError> {
        let export = PolicyExport::load(dir)?;
        let (path, config) = backend::plugin::split_location(location);
        let backend = backend::plugin::load(&export.spec, &path, &config)?;
        Ok(Self::with_backend(export, Box::new(backend)))
    }

    /// A policy over an already created backend (e.g. a plugin).
    pub fn with_backend(export: PolicyExport, backend: Box<dyn PolicyBackend>) -> Self {
        let m = &export.manifest;
        let (h, a, d) = (m.horizon, m.action_dim, m.hidden_dim);
        Self {
            w_v: PackedMatrix::pack(&export.projection.weight, a, d),
            b_v: export.projection.bias,
            kernel: Kernel::detect(),
            x: vec![0.0; h * a],
            hidden: vec![0.0; h * d],
            patched: vec![0.0; h * d],
            velocity: vec![0.0; h * a],
            vocabularies: export.vocabularies,
            manifest: export.manifest,
            dir: export.dir,
            backend,
        }
    }

    /// A patcher of `reb` for this policy: `options` with room for the horizon's rows
    /// (`max_rows` is raised to H), checked against the policy's hidden width.
    pub fn patcher(&self, reb: Arc<Reb>, options: PatcherOptions) -> Result<Patcher, PolicyError> {
        let (h, d) = (self.manifest.horizon, self.manifest.hidden_dim);
        if reb.dims().hidden_dim != d {
            return Err(PolicyError::RebMismatch {
                reb: reb.dims().hidden_dim,
                policy: d,
            });
        }
        let options = PatcherOptions {
            max_rows: options.max_rows.max(h),
            ..options
        };
        Ok(Patcher::with_options(reb, options)?)
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The policy directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The raw-input stage the manifest declares (version 2 `preprocess`): camera frames,
    /// state and task to this policy's observation tensors.
    pub fn preprocessor(&self) -> Result<Preprocessor, PreprocessError> {
        Preprocessor::new(&self.dir, &self.manifest)
    }

    /// The backend's name.
    pub fn backend_name(&self) -> &str {
        self.backend.name()
    }

    /// Produces one chunk. With `patcher` the REB patches every step (Top-1); without it
    /// the base policy runs, so both can be compared on the same noise. Allocates the
    /// chunk; [`Policy::infer_into`] reuses one.
    pub fn infer(
        &mut self,
        observation: &Observation,
        noise: Noise<'_>,
        patcher: Option<&mut Patcher>,
    ) -> Result<Chunk, PolicyError> {
        let mut chunk = Chunk::for_manifest(&self.manifest);
        self.infer_into(observation, noise, patcher, &mut chunk)?;
        Ok(chunk)
    }

    /// [`Policy::infer`] into `chunk`, whose buffers are reused: with a chunk from
    /// [`Chunk::for_manifest`] (or one this policy filled before) the flow loop, the
    /// patches, the unnormalisation and the timings allocate nothing (the backend's own
    /// graph calls may: tract and ONNX Runtime allocate tensors, a plugin need not). On
    /// an error the chunk's contents are unspecified.
    pub fn infer_into(
        &mut self,
        observation: &Observation,
        noise: Noise<'_>,
        mut patcher: Option<&mut Patcher>,
        chunk: &mut Chunk,
    ) -> Result<(), PolicyError> {
        let started = Instant::now();
        let m = &self.manifest;
        let (h, a, d, n) = (m.horizon, m.action_dim, m.hidden_dim, m.num_steps);
        observation.check(&m.observation)?;
        check_tokens(&self.vocabularies, observation)?;
        if let Some(p) = patcher.as_deref() {
            let dims = p.reb().dims();
            if dims.hidden_dim != d {
                return Err(PolicyError::RebMismatch {
                    reb: dims.hidden_dim,
                    policy: d,
                });
            }
            if p.options().max_rows < h {
                return Err(PolicyError::PatcherTooSmall {
                    max_rows: p.options().max_rows,
                    horizon: h,
                });
            }
        }
        match noise {
            Noise::Given(values) => {
                if values.len() != h * a || values.iter().any(|v| !v.is_finite()) {
                    return Err(PolicyError::Noise {
                        expected: h * a,
                        found: values.len(),
                        non_finite: values.iter().any(|v| !v.is_finite()),
                    });
                }
                self.x.copy_from_slice(values);
            }
            Noise::Seed(seed) => {
                let mut rng = crate::reb::Rng::new(seed);
                self.x.iter_mut().for_each(|x| *x = rng.normal());
            }
        }

        chunk.routes.clear();
        chunk.probs.clear();
        chunk.num_routes = 0;
        let timings = &mut chunk.timings;
        timings.steps.clear();
        timings.patches.clear();
        let began = Instant::now();
        self.backend.run_prefix(observation)?;
        timings.prefix = began.elapsed();

        let dt = -1.0 / n as f32;
        for i in 0..n {
            let t = 1.0 - i as f32 / n as f32;
            let began = Instant::now();
            self.backend
                .run_step(observation, &self.x, t, &mut self.hidden)?;
            timings.steps.push(began.elapsed());

            let began = Instant::now();
            let z: &[f32] = match patcher.as_deref_mut() {
                Some(p) => {
                    let info: PatchInfo = p
                        .patch(&self.hidden, h, d, None, Some(&mut self.patched))
                        .map_err(|source| PolicyError::Patch { step: i, source })?;
                    chunk.routes.push(info.route);
                    chunk.probs.push(info.probs);
                    chunk.num_routes = info.num_routes as usize;
                    &self.patched
                }
                None => {
                    chunk.routes.push(0);
                    &self.hidden
                }
            };
            self.kernel
                .matmul(z, h, &self.w_v, Some(&self.b_v), &mut self.velocity);
            for (x, v) in self.x.iter_mut().zip(&self.velocity) {
                *x += dt * v;
            }
            timings.patches.push(began.elapsed());
        }

        // One pass over the final x: a NaN/Inf from the graph or an overflow in the loop
        // is an error, never OK.
        if let Some((index, &value)) = self.x.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(PolicyError::NonFiniteOutput { index, value });
        }
        let robot = &m.robot_action_dims;
        chunk.robot_dims = robot.len();
        chunk.actions.clear();
        for row in self.x.chunks_exact(a) {
            for &j in robot {
                let x = row[j];
                chunk.actions.push(match (m.q01.get(j), m.q99.get(j)) {
                    (Some(&lo), Some(&hi)) => m.norm_formula.apply(x, lo, hi),
                    _ => x,
                });
            }
        }
        // And over the robot actions: the unnormalisation of a huge finite x can
        // overflow (x * (q99 - q01)).
        if let Some((index, &value)) = chunk
            .actions
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return Err(PolicyError::NonFiniteOutput { index, value });
        }
        chunk.actions_normalized.clear();
        chunk.actions_normalized.extend_from_slice(&self.x);
        chunk.timings.total = started.elapsed();
        Ok(())
    }

    /// The frozen projection `v = Z W_v^T + b_v` of `z` `[H, d]` into `out` `[H, A]`.
    pub fn project(&self, z: &[f32], out: &mut [f32]) -> Result<(), PolicyError> {
        let m = &self.manifest;
        let (h, a, d) = (m.horizon, m.action_dim, m.hidden_dim);
        if z.len() != h * d || out.len() != h * a {
            return Err(PolicyError::HiddenBuffer {
                expected: h * d,
                found: z.len(),
            });
        }
        self.kernel.matmul(z, h, &self.w_v, Some(&self.b_v), out);
        Ok(())
    }

    /// The action hidden states `Z` `[H, d]` the step graph produces for `observation` at
    /// flow time `t` and state `x_t` `[H, A]` (the prefix runs first), written to
    /// `hidden_out`: what a REB sees at that point of the flow. Training data are cached
    /// with it (e.g. `x_t = t * noise + (1 - t) * actions`, pi0.5's interpolation).
    pub fn hidden_states(
        &mut self,
        observation: &Observation,
        x_t: &[f32],
        t: f32,
        hidden_out: &mut [f32],
    ) -> Result<(), PolicyError> {
        self.run_prefix(observation)?;
        self.step_hidden_states(observation, x_t, t, hidden_out)
    }

    /// Runs the prefix graph for `observation` (once per observation; the step graph
    /// reuses its outputs).
    pub fn run_prefix(&mut self, observation: &Observation) -> Result<(), PolicyError> {
        observation.check(&self.manifest.observation)?;
        check_tokens(&self.vocabularies, observation)?;
        self.backend.run_prefix(observation)?;
        Ok(())
    }

    /// Like [`Policy::hidden_states`] without running the prefix again: the step graph on
    /// the outputs of the last [`Policy::run_prefix`] for the same `observation`.
    pub fn step_hidden_states(
        &mut self,
        observation: &Observation,
        x_t: &[f32],
        t: f32,
        hidden_out: &mut [f32],
    ) -> Result<(), PolicyError> {
        let m = &self.manifest;
        let (h, a, d) = (m.horizon, m.action_dim, m.hidden_dim);
        if x_t.len() != h * a || x_t.iter().any(|v| !v.is_finite()) {
            return Err(PolicyError::Noise {
                expected: h * a,
                found: x_t.len(),
                non_finite: x_t.iter().any(|v| !v.is_finite()),
            });
        }
        if hidden_out.len() != h * d {
            return Err(PolicyError::HiddenBuffer {
                expected: h * d,
                found: hidden_out.len(),
            });
        }
        if self.manifest.prefix.is_none() {
            // The step graph takes the observation itself.
            check_tokens(&self.vocabularies, observation)?;
        }
        self.backend.run_step(observation, x_t, t, hidden_out)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::status::{fp_status, policy_status};

    #[test]
    fn the_new_errors_map_to_their_statuses() {
        let token = PolicyError::TokenOutOfVocabulary {
            input: "lang_tokens".into(),
            id: 300,
            position: 2,
            vocab: 256,
        };
        assert_eq!(policy_status(&token), fp_status::FP_STATUS_INVALID_ARGUMENT);
        assert_eq!(
            token.to_string(),
            "observation tensor `lang_tokens`: token id 300 at position 2 is outside the vocabulary of 256"
        );
        let nan = PolicyError::NonFiniteOutput {
            index: 0,
            value: f32::NAN,
        };
        assert_eq!(policy_status(&nan), fp_status::FP_STATUS_NON_FINITE);
        let w_v = PolicyError::Graph(GraphError::NonFiniteProjection {
            path: "step.onnx".into(),
            tensor: "W_v",
            index: 3,
            value: f32::INFINITY,
        });
        assert_eq!(policy_status(&w_v), fp_status::FP_STATUS_NON_FINITE);
        let panic = PolicyError::Backend(BackendError::Panic {
            backend: "tract",
            stage: "running",
            graph: "step.onnx".into(),
            message: "index out of bounds".into(),
        });
        assert_eq!(policy_status(&panic), fp_status::FP_STATUS_BACKEND);
        let external = PolicyError::Graph(GraphError::ExternalData {
            path: "step.onnx".into(),
            tensor: "w".into(),
            reason: "location `../x` must be relative".into(),
        });
        assert_eq!(
            policy_status(&external),
            fp_status::FP_STATUS_INVALID_FORMAT
        );
    }

    #[test]
    fn check_tokens_names_the_first_bad_id() {
        let obs = Observation {
            tensors: vec![InputTensor {
                name: "ids".into(),
                shape: vec![1, 3],
                data: TensorData::I32(vec![0, 9, 10]),
            }],
        };
        let vocab = [("ids".to_string(), 10)];
        let e = check_tokens(&vocab, &obs).unwrap_err();
        assert!(
            matches!(
                e,
                PolicyError::TokenOutOfVocabulary {
                    id: 10,
                    position: 2,
                    vocab: 10,
                    ..
                }
            ),
            "{e}"
        );
        assert!(check_tokens(&[("ids".to_string(), 11)], &obs).is_ok());
    }
}
