//! `failpatch cache`: runs the frozen policy (tract or ONNX Runtime, through the
//! runtime's [`Policy`]) once over raw episodes and stores the action hidden states in
//! the demonstration and rollout formats of [`crate::data`].
//!
//! **Raw episode** (one safetensors file per demonstration or rollout; header metadata
//! `task` = task id (a non-negative integer, or a name: names get ids in sorted order),
//! and for rollouts `success` = `"1"` or `"0"`):
//! | tensor | dtype, shape | meaning |
//! |---|---|---|
//! | `obs.<name>` | the manifest's dtype, `[C, *shape]` | the observation of each of the C chunks, for every input the policy's `observation` names |
//! | `actions` | F32 `[C, H, A]` | demonstrations only: the demonstrated chunk in the policy's normalised action space |
//! | `frames` | U8 `[C, h, w, 3]` | rollouts, optional here: one camera frame per chunk (for `failpatch annotate prepare`) |
//!
//! Demonstrations: every chunk is cached `--draws D` times (default [`DEFAULT_DRAWS`]);
//! each draw has its own flow time from pi0.5's training distribution,
//! `t = 0.999 * Beta(1.5, 1) + 0.001` ([`FlowTime::Beta`], as openpi's and LeRobot's
//! `sample_time`), and its own noise `ε ~ N(0, I)` (seeded), `x_t = t ε + (1 - t) a`; the
//! cached `Z` is the step graph's hidden state at `(x_t, t)` and the target is the
//! flow-matching velocity `u = ε - a`, so `W_v Z + b_v` of the base policy is its
//! velocity prediction and `L_expert` measures the patched one. The prefix runs once per
//! chunk, the step graph once per draw. The draws of a chunk share its `source_chunk`
//! index, and training draws one of them afresh at every step
//! ([`crate::data::DemoSet::source_chunk`]): the paper's live forward pass with a new
//! `(t, ε)` per step, approximated by D cached draws. pi0.5's image augmentation is not
//! reproduced (the observation is fed as recorded). [`FlowTime::Grid`] (the N inference
//! grid points `1 - i/N`, the old behaviour) stays available.
//! Rollouts: each chunk's `Z` at the first denoising step (`t = 1`, `x_t = ε`, seeded),
//! or at `--step i` (`t = 1 - i/N`, with `x_t` from the base flow's Euler steps).

use crate::data::{DemoSet, RolloutSet};
use failpatch::backend::BackendKind;
use failpatch::policy::{ElemType, InputSpec, InputTensor, Observation, Policy, TensorData};
use failpatch::reb::Rng;
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Why caching failed.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// The policy could not be loaded or run.
    #[error(transparent)]
    Policy(#[from] failpatch::policy::PolicyError),
    /// An episode file is unreadable or malformed.
    #[error("{path}: {reason}")]
    Episode {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// An output file could not be written.
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
}

fn bad(path: &Path, reason: impl Into<String>) -> CacheError {
    CacheError::Episode {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// What kind of episodes are cached.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeKind {
    /// Demonstrations (with `actions`).
    Demos,
    /// Deployment rollouts (with `success`).
    Rollouts,
}

/// Default number of cached `(t, noise)` draws per demonstration chunk (about 200 KB
/// each at pi0.5's shapes, H 50 x d 1024 in f32).
pub const DEFAULT_DRAWS: usize = 8;

/// Where the flow times of demonstration draws come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FlowTime {
    /// pi0.5's training distribution: `t = 0.999 * Beta(1.5, 1) + 0.001`.
    Beta,
    /// One of the N inference grid points `1 - i/N`, uniformly.
    Grid,
}

/// `t = 0.999 * b + 0.001` with `b ~ Beta(1.5, 1)`; Beta(a, 1) has CDF `x^a`, so
/// `b = U^(1/a)` for `U` uniform in (0, 1).
pub fn sample_flow_time(rng: &mut Rng) -> f32 {
    (0.999 * rng.uniform().powf(1.0 / 1.5) + 0.001) as f32
}

/// Options of a caching run.
#[derive(Clone, Debug)]
pub struct CacheOptions {
    /// Demonstrations or rollouts.
    pub kind: EpisodeKind,
    /// Rollouts: the denoising step whose `Z` is cached.
    pub step: usize,
    /// Seed of the noise and flow times.
    pub seed: u64,
    /// Demonstrations: `(t, noise)` draws cached per chunk (at least 1).
    pub draws: usize,
    /// Demonstrations: the distribution of the flow times.
    pub flow_time: FlowTime,
    /// Print a progress bar to stderr.
    pub progress: bool,
}

/// One raw episode, decoded.
struct Episode {
    chunks: usize,
    task: String,
    success: Option<bool>,
    observations: Vec<Observation>,
    actions: Option<Vec<f32>>,
}

fn elem_size(dtype: ElemType) -> usize {
    match dtype {
        ElemType::F32 | ElemType::I32 => 4,
        ElemType::F16 => 2,
        ElemType::I64 => 8,
        ElemType::Bool => 1,
    }
}

fn safetensors_dtype(dtype: ElemType) -> Dtype {
    match dtype {
        ElemType::F32 => Dtype::F32,
        ElemType::F16 => Dtype::F16,
        ElemType::I64 => Dtype::I64,
        ElemType::I32 => Dtype::I32,
        ElemType::Bool => Dtype::BOOL,
    }
}

fn read_episode(
    path: &Path,
    specs: &[InputSpec],
    kind: EpisodeKind,
    h: usize,
    a: usize,
) -> Result<Episode, CacheError> {
    let bytes = std::fs::read(path).map_err(|e| bad(path, e.to_string()))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(path, e.to_string()))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    let task = meta
        .get("task")
        .cloned()
        .ok_or_else(|| bad(path, "header metadata `task` is missing"))?;
    let success = match (kind, meta.get("success").map(String::as_str)) {
        (EpisodeKind::Demos, _) => None,
        (EpisodeKind::Rollouts, Some("1")) => Some(true),
        (EpisodeKind::Rollouts, Some("0")) => Some(false),
        (EpisodeKind::Rollouts, other) => {
            return Err(bad(
                path,
                format!("header metadata `success` is {other:?}, expected \"1\" or \"0\""),
            ))
        }
    };
    let file = SafeTensors::deserialize(&bytes).map_err(|e| bad(path, e.to_string()))?;
    let mut chunks = None;
    let mut per_input = Vec::new();
    for spec in specs {
        let name = format!("obs.{}", spec.name);
        let view = file
            .tensor(&name)
            .map_err(|_| bad(path, format!("tensor `{name}` is missing")))?;
        let shape = view.shape();
        if view.dtype() != safetensors_dtype(spec.dtype)
            || shape.len() != spec.shape.len() + 1
            || shape[1..] != spec.shape[..]
        {
            return Err(bad(
                path,
                format!(
                    "tensor `{name}` is {:?} {shape:?}, expected {} [C, {}]",
                    view.dtype(),
                    spec.dtype.name(),
                    spec.shape
                        .iter()
                        .map(|d| d.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
        match chunks {
            None => chunks = Some(shape[0]),
            Some(c) if c != shape[0] => {
                return Err(bad(
                    path,
                    format!("tensor `{name}` has {} chunks, other inputs {c}", shape[0]),
                ))
            }
            _ => {}
        }
        per_input.push(view.data().to_vec());
    }
    let chunks = chunks.unwrap_or(0);
    if chunks == 0 {
        return Err(bad(path, "the episode has no chunks"));
    }
    let observations = (0..chunks)
        .map(|c| Observation {
            tensors: specs
                .iter()
                .zip(&per_input)
                .map(|(spec, raw)| {
                    let n = spec.len() * elem_size(spec.dtype);
                    InputTensor {
                        name: spec.name.clone(),
                        shape: spec.shape.clone(),
                        data: TensorData::from_le_bytes(spec.dtype, &raw[c * n..(c + 1) * n]),
                    }
                })
                .collect(),
        })
        .collect();
    let actions = match kind {
        EpisodeKind::Rollouts => None,
        EpisodeKind::Demos => {
            let (shape, values) = crate::data::f32_tensor(path, &file, "actions", 3)
                .map_err(|e| bad(path, e.to_string()))?;
            if shape != [chunks, h, a] {
                return Err(bad(
                    path,
                    format!("tensor `actions` is {shape:?}, expected [{chunks}, {h}, {a}]"),
                ));
            }
            Some(values)
        }
    };
    Ok(Episode {
        chunks,
        task,
        success,
        observations,
        actions,
    })
}

/// Maps task names to ids: integers stay, other names get ids after the largest integer
/// in sorted order.
pub fn task_ids(names: &[String]) -> BTreeMap<String, u32> {
    let mut ids = BTreeMap::new();
    let mut next = names
        .iter()
        .filter_map(|n| n.parse::<u32>().ok())
        .max()
        .map_or(0, |m| m + 1);
    let mut named: Vec<&String> = names.iter().filter(|n| n.parse::<u32>().is_err()).collect();
    named.sort();
    named.dedup();
    for n in names {
        if let Ok(id) = n.parse::<u32>() {
            ids.insert(n.clone(), id);
        }
    }
    for n in named {
        ids.insert(n.clone(), next);
        next += 1;
    }
    ids
}

struct Progress {
    total: usize,
    done: usize,
    enabled: bool,
    started: std::time::Instant,
}

impl Progress {
    fn tick(&mut self) {
        self.done += 1;
        if !self.enabled {
            return;
        }
        let width = 40;
        let filled = width * self.done / self.total.max(1);
        let secs = self.started.elapsed().as_secs_f64();
        let eta = secs / self.done as f64 * (self.total - self.done) as f64;
        let mut err = std::io::stderr();
        let _ = write!(
            err,
            "\r[{}{}] {}/{} chunks, {:.1} s, eta {:.1} s",
            "#".repeat(filled),
            " ".repeat(width - filled),
            self.done,
            self.total,
            secs,
            eta
        );
        if self.done == self.total {
            let _ = writeln!(err);
        }
    }
}

/// What [`cache`] produced.
pub enum Cached {
    /// Demonstrations.
    Demos(DemoSet),
    /// Rollouts.
    Rollouts(RolloutSet),
}

/// Runs the policy in `policy_dir` with `backend` over `episodes` (files, in the order
/// given; for rollouts this is the rollout index order) and returns the cached set.
pub fn cache(
    policy_dir: &Path,
    backend: BackendKind,
    episodes: &[PathBuf],
    options: &CacheOptions,
) -> Result<Cached, CacheError> {
    let mut policy = Policy::load(policy_dir, backend)?;
    let m = policy.manifest().clone();
    let (h, a, d, n) = (m.horizon, m.action_dim, m.hidden_dim, m.num_steps);
    let decoded = episodes
        .iter()
        .map(|p| read_episode(p, &m.observation, options.kind, h, a))
        .collect::<Result<Vec<_>, _>>()?;
    let names: Vec<String> = decoded.iter().map(|e| e.task.clone()).collect();
    let ids = task_ids(&names);
    let mut progress = Progress {
        total: decoded.iter().map(|e| e.chunks).sum(),
        done: 0,
        enabled: options.progress,
        started: std::time::Instant::now(),
    };
    let mut rng = Rng::new(options.seed);
    let mut z = vec![0f32; h * d];
    let mut x = vec![0f32; h * a];
    let mut hidden = Vec::new();
    match options.kind {
        EpisodeKind::Demos => {
            let (mut target, mut task) = (Vec::new(), Vec::new());
            let (mut source_chunk, mut flow_time) = (Vec::new(), Vec::new());
            let draws = options.draws.max(1);
            progress.total *= draws;
            let mut source = 0usize;
            for e in &decoded {
                let actions = e.actions.as_deref().unwrap_or_default();
                for (c, obs) in e.observations.iter().enumerate() {
                    let act = &actions[c * h * a..(c + 1) * h * a];
                    policy.run_prefix(obs)?;
                    for _ in 0..draws {
                        let t = match options.flow_time {
                            FlowTime::Beta => sample_flow_time(&mut rng),
                            FlowTime::Grid => 1.0 - (rng.next_u64() % n as u64) as f32 / n as f32,
                        };
                        for (xi, &ai) in x.iter_mut().zip(act) {
                            let eps = rng.normal();
                            *xi = t * eps + (1.0 - t) * ai;
                            target.push(eps - ai);
                        }
                        policy.step_hidden_states(obs, &x, t, &mut z)?;
                        hidden.extend_from_slice(&z);
                        task.push(ids[&e.task]);
                        source_chunk.push(source);
                        flow_time.push(t);
                        progress.tick();
                    }
                    source += 1;
                }
            }
            Ok(Cached::Demos(DemoSet {
                horizon: h,
                hidden_dim: d,
                action_dim: a,
                hidden,
                target,
                task,
                source_chunk,
                flow_time,
            }))
        }
        EpisodeKind::Rollouts => {
            if options.step >= n {
                return Err(bad(
                    policy_dir,
                    format!(
                        "--step {} is outside the policy's {n} denoising steps",
                        options.step
                    ),
                ));
            }
            let mut set = RolloutSet {
                horizon: h,
                hidden_dim: d,
                hidden: Vec::new(),
                chunk_rollout: Vec::new(),
                chunk_index: Vec::new(),
                rollout_task: Vec::new(),
                rollout_success: Vec::new(),
            };
            let dt = -1.0 / n as f32;
            let mut v = vec![0f32; h * a];
            for (r, e) in decoded.iter().enumerate() {
                for (c, obs) in e.observations.iter().enumerate() {
                    x.iter_mut().for_each(|xi| *xi = rng.normal());
                    policy.run_prefix(obs)?;
                    for i in 0..=options.step {
                        let t = 1.0 - i as f32 / n as f32;
                        policy.step_hidden_states(obs, &x, t, &mut z)?;
                        if i < options.step {
                            policy.project(&z, &mut v)?;
                            x.iter_mut().zip(&v).for_each(|(xi, vi)| *xi += dt * vi);
                        }
                    }
                    set.hidden.extend_from_slice(&z);
                    set.chunk_rollout.push(r);
                    set.chunk_index.push(c);
                    progress.tick();
                }
                set.rollout_task.push(ids[&e.task]);
                set.rollout_success.push(e.success.unwrap_or(false));
            }
            Ok(Cached::Rollouts(set))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flow_times_follow_pi05_training_distribution() {
        // t = 0.999 b + 0.001, b ~ Beta(1.5, 1): P(b <= x) = x^1.5, mean 0.6.
        let mut rng = Rng::new(7);
        let t: Vec<f64> = (0..20_000)
            .map(|_| sample_flow_time(&mut rng) as f64)
            .collect();
        assert!(t.iter().all(|&t| (0.001..=1.0).contains(&t)));
        let mean = t.iter().sum::<f64>() / t.len() as f64;
        assert!((mean - (0.999 * 0.6 + 0.001)).abs() < 0.01, "mean {mean}");
        for x in [0.25f64, 0.5, 0.75] {
            let below = t.iter().filter(|&&t| (t - 0.001) / 0.999 <= x).count();
            let p = below as f64 / t.len() as f64;
            assert!((p - x.powf(1.5)).abs() < 0.015, "P(b <= {x}) = {p}");
        }
    }
}
