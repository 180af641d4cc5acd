//! The training data files: cached demonstrations, cached deployment rollouts, rollout
//! labels and the frozen action projection.
//!
//! All tensor files are safetensors, little-endian, row-major, with header metadata
//! `format` and `version` (`"1"`).
//!
//! **Demonstrations** (`format = "failpatch-demos"`), one entry per chunk:
//! | tensor | dtype, shape | meaning |
//! |---|---|---|
//! | `hidden` | F32 `[N, H, d]` | the policy's action hidden states `Z` of the chunk |
//! | `target` | F32 `[N, H, A]` | the action target `u` for `W_v Z' + b_v` (pi0.5: the flow-matching velocity target `noise - action`) |
//! | `task` | I64 `[N]` | task id (any non-negative integer) |
//! | `flow_time` | F32 `[N]`, optional | the flow time `t` of each entry's draw (written by `failpatch cache`) |
//! | `source_chunk` | I64 `[N]`, optional | the demonstration chunk the entry was drawn from: entries sharing it are cached `(t, noise)` draws of one chunk (`failpatch cache --draws`), and training draws one of them per step; absent = every entry is its own chunk |
//!
//! **Deployment rollouts** (`format = "failpatch-rollouts"`), chunks of all rollouts in
//! rollout order, then chunk order:
//! | tensor | dtype, shape | meaning |
//! |---|---|---|
//! | `hidden` | F32 `[M, H, d]` | `Z` of every chunk the frozen policy produced |
//! | `chunk_rollout` | I64 `[M]` | rollout index of each chunk (`0..R`, non-decreasing) |
//! | `chunk_index` | I64 `[M]` | index of the chunk in its rollout (`0, 1, 2, ...`) |
//! | `rollout_task` | I64 `[R]` | task id of each rollout |
//! | `rollout_success` | I64 `[R]` | terminal outcome `y`: 1 success, 0 failure |
//!
//! **Labels** (`labels.json`, written by `failpatch annotate ingest` or by hand): one
//! entry per rollout, see [`Labels`]; checked against the rollouts by [`Labels::validate`].
//!
//! **Frozen projection**: `action_proj.weight` F32 `[A, d]` and `action_proj.bias` F32
//! `[A]`, the file a policy directory names in `policy.json` (contract 2).

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Format name of a demonstration file.
pub const DEMOS_FORMAT: &str = "failpatch-demos";
/// Format name of a rollout file.
pub const ROLLOUTS_FORMAT: &str = "failpatch-rollouts";
/// Format name of a labels file.
pub const LABELS_FORMAT: &str = "failpatch-labels";

/// Why a data file could not be read, written or used.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not what its format says.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The labels disagree with the rollouts.
    #[error("labels: rollout {rollout}: {reason}")]
    Label {
        /// The rollout index.
        rollout: usize,
        /// What is wrong.
        reason: String,
    },
}

fn invalid(path: &Path, reason: impl Into<String>) -> DataError {
    DataError::Invalid {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Cached demonstration chunks (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct DemoSet {
    /// H, rows per chunk.
    pub horizon: usize,
    /// d, hidden width.
    pub hidden_dim: usize,
    /// A, action width.
    pub action_dim: usize,
    /// `[N, H, d]` row-major.
    pub hidden: Vec<f32>,
    /// `[N, H, A]` row-major.
    pub target: Vec<f32>,
    /// Task id per entry.
    pub task: Vec<u32>,
    /// Per entry, the demonstration chunk it is a `(t, noise)` draw of (non-decreasing from
    /// 0; `0..N` when every entry is its own chunk).
    pub source_chunk: Vec<usize>,
    /// Per entry, the flow time `t` of its draw (empty when not recorded).
    pub flow_time: Vec<f32>,
}

impl DemoSet {
    /// Number of chunks.
    pub fn len(&self) -> usize {
        self.task.len()
    }

    /// Whether there are no chunks.
    pub fn is_empty(&self) -> bool {
        self.task.is_empty()
    }

    /// `Z` of chunk `i`, `[H, d]`.
    pub fn chunk(&self, i: usize) -> &[f32] {
        let n = self.horizon * self.hidden_dim;
        &self.hidden[i * n..(i + 1) * n]
    }

    /// `u` of chunk `i`, `[H, A]`.
    pub fn target_of(&self, i: usize) -> &[f32] {
        let n = self.horizon * self.action_dim;
        &self.target[i * n..(i + 1) * n]
    }

    /// Reads a demonstration file.
    pub fn load(path: &Path) -> Result<Self, DataError> {
        let bytes = read(path)?;
        let file = open(path, &bytes, DEMOS_FORMAT)?;
        let (hshape, hidden) = f32_tensor(path, &file, "hidden", 3)?;
        let (tshape, target) = f32_tensor(path, &file, "target", 3)?;
        let (kshape, task) = i64_tensor(path, &file, "task", 1)?;
        if tshape[..2] != hshape[..2] || kshape[0] != hshape[0] {
            return Err(invalid(
                path,
                format!(
                    "hidden {hshape:?}, target {tshape:?} and task {kshape:?} disagree on N or H"
                ),
            ));
        }
        let task = ids(path, "task", &task)?;
        let source_chunk: Vec<usize> = match file.tensor("source_chunk") {
            Err(_) => (0..task.len()).collect(),
            Ok(_) => {
                let (_, values) = i64_tensor(path, &file, "source_chunk", 1)?;
                ids(path, "source_chunk", &values)?
                    .into_iter()
                    .map(|v| v as usize)
                    .collect()
            }
        };
        let flow_time = match file.tensor("flow_time") {
            Err(_) => Vec::new(),
            Ok(_) => f32_tensor(path, &file, "flow_time", 1)?.1,
        };
        if !flow_time.is_empty() && flow_time.len() != task.len() {
            return Err(invalid(
                path,
                format!(
                    "flow_time has {} entries, task {}",
                    flow_time.len(),
                    task.len()
                ),
            ));
        }
        let set = Self {
            horizon: hshape[1],
            hidden_dim: hshape[2],
            action_dim: tshape[2],
            hidden,
            target,
            task,
            source_chunk,
            flow_time,
        };
        set.check_sources()
            .map_err(|reason| invalid(path, reason))?;
        Ok(set)
    }

    /// Checks `source_chunk`: one per entry, starting at 0, each step 0 or 1, and one task
    /// per source chunk.
    pub fn check_sources(&self) -> Result<(), String> {
        if self.source_chunk.len() != self.len() {
            return Err(format!(
                "source_chunk has {} entries, task {}",
                self.source_chunk.len(),
                self.len()
            ));
        }
        let mut previous: Option<usize> = None;
        for (i, &s) in self.source_chunk.iter().enumerate() {
            let ok = match previous {
                None => s == 0,
                Some(p) => s == p || s == p + 1,
            };
            if !ok {
                return Err(format!(
                    "entry {i} has source_chunk {s} after {previous:?}; draws of a chunk must be stored together, chunks numbered from 0"
                ));
            }
            if previous == Some(s) && self.task[i] != self.task[i - 1] {
                return Err(format!(
                    "entry {i}: the draws of source chunk {s} have different tasks"
                ));
            }
            previous = Some(s);
        }
        Ok(())
    }

    /// Number of source chunks (distinct `source_chunk` values).
    pub fn num_source_chunks(&self) -> usize {
        self.source_chunk.last().map_or(0, |&s| s + 1)
    }

    /// Writes a demonstration file.
    pub fn save(&self, path: &Path) -> Result<(), DataError> {
        write(path, DEMOS_FORMAT, &self.tensors())
    }

    /// Writes a demonstration file with one extra I64 `[N]` tensor (ignored by [`DemoSet::load`]).
    pub fn save_with_extra(
        &self,
        path: &Path,
        name: &str,
        values: &[i64],
    ) -> Result<(), DataError> {
        let mut tensors = self.tensors();
        tensors.push((name, Tensor::I64(vec![values.len()], values.to_vec())));
        write(path, DEMOS_FORMAT, &tensors)
    }

    fn tensors(&self) -> Vec<(&str, Tensor<'_>)> {
        let n = self.len();
        let mut tensors = vec![
            (
                "hidden",
                Tensor::F32(vec![n, self.horizon, self.hidden_dim], &self.hidden),
            ),
            (
                "target",
                Tensor::F32(vec![n, self.horizon, self.action_dim], &self.target),
            ),
            (
                "task",
                Tensor::I64(vec![n], self.task.iter().map(|&t| t as i64).collect()),
            ),
            (
                "source_chunk",
                Tensor::I64(
                    vec![n],
                    self.source_chunk.iter().map(|&s| s as i64).collect(),
                ),
            ),
        ];
        if !self.flow_time.is_empty() {
            tensors.push(("flow_time", Tensor::F32(vec![n], &self.flow_time)));
        }
        tensors
    }
}

/// Cached deployment rollouts (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutSet {
    /// H, rows per chunk.
    pub horizon: usize,
    /// d, hidden width.
    pub hidden_dim: usize,
    /// `[M, H, d]` row-major.
    pub hidden: Vec<f32>,
    /// Rollout index of each chunk.
    pub chunk_rollout: Vec<usize>,
    /// Index of each chunk within its rollout.
    pub chunk_index: Vec<usize>,
    /// Task id of each rollout.
    pub rollout_task: Vec<u32>,
    /// Terminal outcome of each rollout.
    pub rollout_success: Vec<bool>,
}

impl RolloutSet {
    /// Number of chunks (all rollouts).
    pub fn num_chunks(&self) -> usize {
        self.chunk_rollout.len()
    }

    /// Number of rollouts.
    pub fn num_rollouts(&self) -> usize {
        self.rollout_task.len()
    }

    /// `Z` of chunk `i`, `[H, d]`.
    pub fn chunk(&self, i: usize) -> &[f32] {
        let n = self.horizon * self.hidden_dim;
        &self.hidden[i * n..(i + 1) * n]
    }

    /// Number of chunks of each rollout.
    pub fn chunks_per_rollout(&self) -> Vec<usize> {
        let mut counts = vec![0; self.num_rollouts()];
        for &r in &self.chunk_rollout {
            counts[r] += 1;
        }
        counts
    }

    /// Reads a rollout file and checks its indices.
    pub fn load(path: &Path) -> Result<Self, DataError> {
        let bytes = read(path)?;
        let file = open(path, &bytes, ROLLOUTS_FORMAT)?;
        let (hshape, hidden) = f32_tensor(path, &file, "hidden", 3)?;
        let (_, chunk_rollout) = i64_tensor(path, &file, "chunk_rollout", 1)?;
        let (_, chunk_index) = i64_tensor(path, &file, "chunk_index", 1)?;
        let (_, rollout_task) = i64_tensor(path, &file, "rollout_task", 1)?;
        let (_, rollout_success) = i64_tensor(path, &file, "rollout_success", 1)?;
        let set = Self {
            horizon: hshape[1],
            hidden_dim: hshape[2],
            hidden,
            chunk_rollout: ids(path, "chunk_rollout", &chunk_rollout)?
                .into_iter()
                .map(|v| v as usize)
                .collect(),
            chunk_index: ids(path, "chunk_index", &chunk_index)?
                .into_iter()
                .map(|v| v as usize)
                .collect(),
            rollout_task: ids(path, "rollout_task", &rollout_task)?,
            rollout_success: rollout_success
                .iter()
                .map(|&y| match y {
                    0 => Ok(false),
                    1 => Ok(true),
                    other => Err(invalid(
                        path,
                        format!("rollout_success holds {other}, expected 0 or 1"),
                    )),
                })
                .collect::<Result<_, _>>()?,
        };
        set.check().map_err(|reason| invalid(path, reason))?;
        Ok(set)
    }

    /// Checks that the per-chunk and per-rollout tensors agree.
    pub fn check(&self) -> Result<(), String> {
        let m = self.num_chunks();
        if self.chunk_index.len() != m || self.hidden.len() != m * self.horizon * self.hidden_dim {
            return Err(format!(
                "hidden holds {} chunks, chunk_rollout {m}, chunk_index {}",
                self.hidden.len() / (self.horizon * self.hidden_dim).max(1),
                self.chunk_index.len()
            ));
        }
        if self.rollout_success.len() != self.num_rollouts() {
            return Err(format!(
                "rollout_task has {} rollouts, rollout_success {}",
                self.num_rollouts(),
                self.rollout_success.len()
            ));
        }
        let mut expected = (0usize, 0usize);
        for (i, (&r, &c)) in self.chunk_rollout.iter().zip(&self.chunk_index).enumerate() {
            if r >= self.num_rollouts() {
                return Err(format!(
                    "chunk {i} names rollout {r}, there are {}",
                    self.num_rollouts()
                ));
            }
            let next = if r == expected.0 { expected.1 } else { 0 };
            if (r != expected.0 && r < expected.0) || c != next {
                return Err(format!(
                    "chunk {i} is rollout {r} chunk {c}; chunks must be stored in rollout order, then chunk order from 0"
                ));
            }
            expected = (r, c + 1);
        }
        Ok(())
    }

    /// Writes a rollout file.
    pub fn save(&self, path: &Path) -> Result<(), DataError> {
        self.check().map_err(|reason| invalid(path, reason))?;
        let m = self.num_chunks();
        let r = self.num_rollouts();
        let as_i64 = |v: &[usize]| v.iter().map(|&x| x as i64).collect::<Vec<_>>();
        write(
            path,
            ROLLOUTS_FORMAT,
            &[
                (
                    "hidden",
                    Tensor::F32(vec![m, self.horizon, self.hidden_dim], &self.hidden),
                ),
                (
                    "chunk_rollout",
                    Tensor::I64(vec![m], as_i64(&self.chunk_rollout)),
                ),
                (
                    "chunk_index",
                    Tensor::I64(vec![m], as_i64(&self.chunk_index)),
                ),
                (
                    "rollout_task",
                    Tensor::I64(
                        vec![r],
                        self.rollout_task.iter().map(|&t| t as i64).collect(),
                    ),
                ),
                (
                    "rollout_success",
                    Tensor::I64(
                        vec![r],
                        self.rollout_success.iter().map(|&y| y as i64).collect(),
                    ),
                ),
            ],
        )
    }
}

/// The label of one rollout: its outcome and the VLM's (or a person's) judgement.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RolloutLabel {
    /// Rollout index in the rollout file.
    pub rollout: usize,
    /// Terminal outcome (must equal the rollout file's).
    pub success: bool,
    /// Successes: whether it went without a visible substantive deviation; only reliable
    /// successes feed H+ and the prototypes. `null` for a failure, and for a success the
    /// frames could not decide (then it counts as not reliable). Older files write `false`
    /// for failures, which reads the same.
    pub reliable_success: Option<bool>,
    /// Failures: the first chunk where a visible, actionable mistake begins; `null` for a
    /// success, and for a failure whose onset the frames could not decide (kept and
    /// counted, but in neither H+ nor H-).
    pub failure_onset_chunk: Option<usize>,
    /// The annotator's confidence in `[0, 1]`.
    pub confidence: f64,
    /// Free-form failure category (empty for successes and undecided failures).
    #[serde(default, deserialize_with = "null_as_empty")]
    pub failure_type: String,
    /// Free-form notes (the reason when a field is null).
    #[serde(default, deserialize_with = "null_as_empty")]
    pub notes: String,
}

fn null_as_empty<'de, D: serde::Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    Ok(<Option<String> as serde::Deserialize>::deserialize(d)?.unwrap_or_default())
}

impl RolloutLabel {
    /// A success labelled reliable.
    pub fn is_reliable(&self) -> bool {
        self.success && self.reliable_success == Some(true)
    }

    /// A failure whose onset is unknown.
    pub fn is_failure_without_onset(&self) -> bool {
        !self.success && self.failure_onset_chunk.is_none()
    }
}

/// `labels.json`: `{"format": "failpatch-labels", "version": 1, "rollouts": [RolloutLabel, ...]}`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Labels {
    /// Always [`LABELS_FORMAT`].
    pub format: String,
    /// Always 1.
    pub version: u32,
    /// One entry per rollout, in rollout order.
    pub rollouts: Vec<RolloutLabel>,
}

impl Labels {
    /// Labels from per-rollout entries.
    pub fn new(rollouts: Vec<RolloutLabel>) -> Self {
        Self {
            format: LABELS_FORMAT.to_string(),
            version: 1,
            rollouts,
        }
    }

    /// Reads `labels.json`.
    pub fn load(path: &Path) -> Result<Self, DataError> {
        let bytes = read(path)?;
        let labels: Self =
            serde_json::from_slice(&bytes).map_err(|e| invalid(path, e.to_string()))?;
        if labels.format != LABELS_FORMAT || labels.version != 1 {
            return Err(invalid(
                path,
                format!(
                    "format {:?} version {}, expected {LABELS_FORMAT:?} version 1",
                    labels.format, labels.version
                ),
            ));
        }
        Ok(labels)
    }

    /// Writes `labels.json`.
    pub fn save(&self, path: &Path) -> Result<(), DataError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| invalid(path, e.to_string()))?;
        std::fs::write(path, text).map_err(|source| DataError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Checks the labels against the rollouts: one label per rollout in order, outcomes
    /// equal, a failure's onset (when known) inside the rollout, a success has none, only
    /// a success can be reliable, confidence in `[0, 1]`.
    pub fn validate(&self, rollouts: &RolloutSet) -> Result<(), DataError> {
        if self.rollouts.len() != rollouts.num_rollouts() {
            return Err(DataError::Label {
                rollout: self.rollouts.len().min(rollouts.num_rollouts()),
                reason: format!(
                    "{} labels for {} rollouts",
                    self.rollouts.len(),
                    rollouts.num_rollouts()
                ),
            });
        }
        let counts = rollouts.chunks_per_rollout();
        for (i, label) in self.rollouts.iter().enumerate() {
            let err = |reason: String| DataError::Label { rollout: i, reason };
            if label.rollout != i {
                return Err(err(format!("label {i} names rollout {}", label.rollout)));
            }
            if label.success != rollouts.rollout_success[i] {
                return Err(err(format!(
                    "labelled success = {}, the rollout file says {}",
                    label.success, rollouts.rollout_success[i]
                )));
            }
            if !(0.0..=1.0).contains(&label.confidence) {
                return Err(err(format!(
                    "confidence {} is outside [0, 1]",
                    label.confidence
                )));
            }
            match (label.success, label.failure_onset_chunk) {
                (true, Some(c)) => {
                    return Err(err(format!(
                        "a successful rollout has failure_onset_chunk {c}"
                    )))
                }
                (false, Some(c)) if c >= counts[i] => {
                    return Err(err(format!(
                        "failure_onset_chunk {c} is outside the rollout's {} chunks",
                        counts[i]
                    )))
                }
                _ => {}
            }
            if label.reliable_success == Some(true) && !label.success {
                return Err(err("a failed rollout cannot be a reliable success".into()));
            }
        }
        Ok(())
    }
}

/// The frozen action projection `W_v` `[A, d]` and `b_v` `[A]`.
#[derive(Clone, Debug, PartialEq)]
pub struct FrozenProjection {
    /// A.
    pub action_dim: usize,
    /// d.
    pub hidden_dim: usize,
    /// `[A, d]` row-major.
    pub weight: Vec<f32>,
    /// `[A]`.
    pub bias: Vec<f32>,
}

impl FrozenProjection {
    /// Reads `action_proj.weight` and `action_proj.bias` from a safetensors file.
    pub fn load(path: &Path) -> Result<Self, DataError> {
        let bytes = read(path)?;
        let file = SafeTensors::deserialize(&bytes).map_err(|e| invalid(path, e.to_string()))?;
        let (wshape, weight) = f32_tensor(path, &file, "action_proj.weight", 2)?;
        let (bshape, bias) = f32_tensor(path, &file, "action_proj.bias", 1)?;
        if bshape[0] != wshape[0] {
            return Err(invalid(
                path,
                format!("action_proj.bias {bshape:?} does not match action_proj.weight {wshape:?}"),
            ));
        }
        Ok(Self {
            action_dim: wshape[0],
            hidden_dim: wshape[1],
            weight,
            bias,
        })
    }

    /// Writes the projection as `action_proj.weight` / `action_proj.bias`.
    pub fn save(&self, path: &Path) -> Result<(), DataError> {
        write_with_format(
            path,
            None,
            &[
                (
                    "action_proj.weight",
                    Tensor::F32(vec![self.action_dim, self.hidden_dim], &self.weight),
                ),
                (
                    "action_proj.bias",
                    Tensor::F32(vec![self.action_dim], &self.bias),
                ),
            ],
        )
    }

    /// `W_v x + b_v` for one row `x` of width d into `out` (width A).
    pub fn project(&self, x: &[f32], out: &mut [f32]) {
        for (a, o) in out.iter_mut().enumerate() {
            let w = &self.weight[a * self.hidden_dim..(a + 1) * self.hidden_dim];
            *o = self.bias[a] + w.iter().zip(x).map(|(w, x)| w * x).sum::<f32>();
        }
    }
}

/// A tensor to write.
pub(crate) enum Tensor<'a> {
    /// F32 values.
    F32(Vec<usize>, &'a [f32]),
    /// I64 values.
    I64(Vec<usize>, Vec<i64>),
}

pub(crate) fn read(path: &Path) -> Result<Vec<u8>, DataError> {
    std::fs::read(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn open<'a>(path: &Path, bytes: &'a [u8], format: &str) -> Result<SafeTensors<'a>, DataError> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| invalid(path, e.to_string()))?;
    let found = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("format"))
        .cloned();
    let version = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("version"))
        .cloned();
    if found.as_deref() != Some(format) || version.as_deref() != Some("1") {
        return Err(invalid(
            path,
            format!("header metadata format {found:?} version {version:?}, expected {format:?} version \"1\""),
        ));
    }
    SafeTensors::deserialize(bytes).map_err(|e| invalid(path, e.to_string()))
}

fn view<'a>(
    path: &Path,
    file: &'a SafeTensors<'a>,
    name: &str,
    dtype: Dtype,
    rank: usize,
) -> Result<TensorView<'a>, DataError> {
    let view = file
        .tensor(name)
        .map_err(|_| invalid(path, format!("tensor `{name}` is missing")))?;
    if view.dtype() != dtype || view.shape().len() != rank {
        return Err(invalid(
            path,
            format!(
                "tensor `{name}` is {:?} {:?}, expected {dtype:?} of rank {rank}",
                view.dtype(),
                view.shape()
            ),
        ));
    }
    Ok(view)
}

pub(crate) fn f32_tensor(
    path: &Path,
    file: &SafeTensors<'_>,
    name: &str,
    rank: usize,
) -> Result<(Vec<usize>, Vec<f32>), DataError> {
    let view = view(path, file, name, Dtype::F32, rank)?;
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(invalid(
            path,
            format!("tensor `{name}` holds a non-finite value at index {i}"),
        ));
    }
    Ok((view.shape().to_vec(), values))
}

fn i64_tensor(
    path: &Path,
    file: &SafeTensors<'_>,
    name: &str,
    rank: usize,
) -> Result<(Vec<usize>, Vec<i64>), DataError> {
    let view = view(path, file, name, Dtype::I64, rank)?;
    let values = view
        .data()
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
        .collect();
    Ok((view.shape().to_vec(), values))
}

fn ids(path: &Path, name: &str, values: &[i64]) -> Result<Vec<u32>, DataError> {
    values
        .iter()
        .map(|&v| {
            u32::try_from(v)
                .map_err(|_| invalid(path, format!("tensor `{name}` holds {v}, expected 0..2^32")))
        })
        .collect()
}

/// Reads one I64 tensor of any rank from a safetensors file.
pub fn read_i64(path: &Path, name: &str) -> Result<Vec<i64>, DataError> {
    let bytes = read(path)?;
    let file = SafeTensors::deserialize(&bytes).map_err(|e| invalid(path, e.to_string()))?;
    let rank = file
        .tensor(name)
        .map_err(|_| invalid(path, format!("tensor `{name}` is missing")))?
        .shape()
        .len();
    Ok(i64_tensor(path, &file, name, rank)?.1)
}

fn write(path: &Path, format: &str, tensors: &[(&str, Tensor<'_>)]) -> Result<(), DataError> {
    write_with_format(path, Some(format), tensors)
}

pub(crate) fn write_with_format(
    path: &Path,
    format: Option<&str>,
    tensors: &[(&str, Tensor<'_>)],
) -> Result<(), DataError> {
    let metadata = format
        .map(|f| {
            HashMap::from([
                ("format".to_string(), f.to_string()),
                ("version".to_string(), "1".to_string()),
            ])
        })
        .unwrap_or_default();
    write_with_metadata(path, metadata, tensors)
}

/// Writes tensors with the given header metadata (none when empty).
pub(crate) fn write_with_metadata(
    path: &Path,
    metadata: HashMap<String, String>,
    tensors: &[(&str, Tensor<'_>)],
) -> Result<(), DataError> {
    let encoded: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, t)| match t {
            Tensor::F32(shape, v) => (
                name.to_string(),
                Dtype::F32,
                shape.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
            Tensor::I64(shape, v) => (
                name.to_string(),
                Dtype::I64,
                shape.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
        })
        .collect();
    let views = encoded
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes)
                .map(|v| (name.as_str(), v))
                .map_err(|e| invalid(path, e.to_string()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let metadata = (!metadata.is_empty()).then_some(metadata);
    safetensors::serialize_to_file(views, metadata, path).map_err(|e| invalid(path, e.to_string()))
}
