//! A synthetic benchmark with a planted failure region and a planted correction, so the
//! effects of training can be checked against a known answer.
//!
//! The world, per task τ (all draws from one seed):
//! - a nominal centre `μ_τ` (norm `centre_norm`) and a failure direction `f_τ`, a unit
//!   vector in the row space of `W_v` (`f_τ ∝ W_v^T c_τ`: a shift the actions did not see
//!   could not make the policy fail), so the smallest correction of the actions is `-α f_τ`;
//! - a nominal chunk has rows `Z_t = μ_τ + g + σ ε_t`, with a per-chunk offset
//!   `g ~ N(0, chunk_std^2 I)` and per-row noise `ε_t ~ N(0, I)`, `σ = row_std`;
//! - a chunk in the failure region is a nominal chunk plus `α f_τ` on every row
//!   (`α = shift`); a "near-failure" chunk (in successes that are not reliable) gets
//!   `α/2`;
//! - the frozen policy's projection `W_v` `[A, d]` has `N(0, 1/d)` entries, `b_v` `N(0, 0.01)`.
//!
//! The planted correction: the right action at any state is the base action of the state
//! with the failure shift removed, `u_t = W_v (Z_t - α f_τ [in the failure region]) + b_v`.
//! Demonstrations show it at nominal states (where the Null route is already right) and,
//! for a `demo_failure_fraction` of them, at failure-region states (where an expert must
//! learn `dZ ≈ -α f_τ`). Rollouts of the frozen policy: a success stays nominal (a
//! `unreliable_fraction` of successes has one near-failure chunk and is labelled not
//! reliable); a failure is nominal before its onset chunk (uniform in
//! `1..chunks_per_rollout - 1`) and in the failure region from the onset on. Labels are
//! exact.
//!
//! `write` stores the training split in `DIR/train/`, a held-out split (other draws of
//! the same tasks) in `DIR/test/`, and `DIR/action_proj.safetensors`; each split holds
//! `demos.safetensors` (with an extra tensor `synth_failure_region` I64 `[N]`: 1 for
//! failure-region demos), `rollouts.safetensors` and `labels.json`.

use crate::data::{DataError, DemoSet, FrozenProjection, Labels, RolloutLabel, RolloutSet};
use failpatch::reb::Rng;
use std::path::Path;

/// Extra tensor of a synthetic demonstration file: 1 where the demo is in the failure region.
pub const FAILURE_REGION_TENSOR: &str = "synth_failure_region";

/// Sizes and knobs of the synthetic world.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SynthConfig {
    /// Number of tasks.
    pub tasks: usize,
    /// d.
    pub hidden_dim: usize,
    /// H.
    pub horizon: usize,
    /// A.
    pub action_dim: usize,
    /// Demonstration chunks per task.
    pub demos_per_task: usize,
    /// Fraction of demonstrations in the failure region.
    pub demo_failure_fraction: f64,
    /// Rollouts per task.
    pub rollouts_per_task: usize,
    /// Chunks per rollout.
    pub chunks_per_rollout: usize,
    /// Fraction of rollouts that fail.
    pub failure_rate: f64,
    /// Fraction of successes that are not reliable.
    pub unreliable_fraction: f64,
    /// Norm of the nominal centres.
    pub centre_norm: f32,
    /// α, the failure shift.
    pub shift: f32,
    /// Per-chunk offset standard deviation.
    pub chunk_std: f32,
    /// Per-row noise standard deviation.
    pub row_std: f32,
    /// Seed of every draw.
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            tasks: 2,
            hidden_dim: 16,
            horizon: 4,
            action_dim: 4,
            demos_per_task: 96,
            demo_failure_fraction: 0.5,
            rollouts_per_task: 24,
            chunks_per_rollout: 8,
            failure_rate: 0.5,
            unreliable_fraction: 0.25,
            centre_norm: 4.0,
            shift: 3.0,
            chunk_std: 0.2,
            row_std: 0.1,
            seed: 0,
        }
    }
}

/// The world's fixed parts: centres, failure directions and the frozen projection.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthWorld {
    /// The configuration.
    pub config: SynthConfig,
    /// `μ_τ`, `tasks * d`.
    pub centres: Vec<f32>,
    /// `f_τ`, `tasks * d`.
    pub directions: Vec<f32>,
    /// `W_v`, `b_v`.
    pub projection: FrozenProjection,
}

/// One split of synthetic data.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSplit {
    /// Demonstrations.
    pub demos: DemoSet,
    /// Whether each demonstration is in the failure region.
    pub demo_failure_region: Vec<bool>,
    /// Rollouts of the frozen policy.
    pub rollouts: RolloutSet,
    /// Exact labels.
    pub labels: Labels,
}

fn unit(mut v: Vec<f32>) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    v
}

impl SynthWorld {
    /// Draws the world from `config.seed`.
    pub fn new(config: SynthConfig) -> Self {
        let (d, a) = (config.hidden_dim, config.action_dim);
        let mut rng = Rng::new(config.seed);
        let std = 1.0 / (d as f32).sqrt();
        let projection = FrozenProjection {
            action_dim: a,
            hidden_dim: d,
            weight: (0..a * d).map(|_| std * rng.normal()).collect(),
            bias: (0..a).map(|_| 0.1 * rng.normal()).collect(),
        };
        let mut centres = Vec::new();
        let mut directions = Vec::new();
        for _ in 0..config.tasks {
            let mu: Vec<f32> = unit((0..d).map(|_| rng.normal()).collect())
                .into_iter()
                .map(|x| x * config.centre_norm)
                .collect();
            // The failure direction lies in the row space of W_v (a shift the actions do
            // not see could not make the policy fail): f = unit(W_v^T c).
            let c: Vec<f32> = (0..a).map(|_| rng.normal()).collect();
            let f = unit(
                (0..d)
                    .map(|j| (0..a).map(|i| projection.weight[i * d + j] * c[i]).sum())
                    .collect(),
            );
            centres.extend(mu);
            directions.extend(f);
        }
        Self {
            config,
            centres,
            directions,
            projection,
        }
    }

    /// A chunk `[H, d]` of task `task` with failure shift `shift_scale * α`.
    fn chunk(&self, rng: &mut Rng, task: usize, shift_scale: f32) -> Vec<f32> {
        let c = &self.config;
        let d = c.hidden_dim;
        let mu = &self.centres[task * d..(task + 1) * d];
        let f = &self.directions[task * d..(task + 1) * d];
        let offset: Vec<f32> = (0..d).map(|_| c.chunk_std * rng.normal()).collect();
        let mut z = Vec::with_capacity(c.horizon * d);
        for _ in 0..c.horizon {
            for j in 0..d {
                z.push(mu[j] + offset[j] + c.row_std * rng.normal() + shift_scale * c.shift * f[j]);
            }
        }
        z
    }

    /// The right action for chunk `z` of `task`: `W_v (Z_t - α f [failure]) + b_v` per row.
    pub fn correct_action(&self, z: &[f32], task: usize, in_failure: bool) -> Vec<f32> {
        let c = &self.config;
        let d = c.hidden_dim;
        let f = &self.directions[task * d..(task + 1) * d];
        let mut out = vec![0f32; c.horizon * c.action_dim];
        let mut row = vec![0f32; d];
        for (t, zt) in z.chunks_exact(d).enumerate() {
            for j in 0..d {
                row[j] = zt[j] - if in_failure { c.shift * f[j] } else { 0.0 };
            }
            self.projection
                .project(&row, &mut out[t * c.action_dim..(t + 1) * c.action_dim]);
        }
        out
    }

    /// Draws one split; `split` (0 train, 1 test, ...) selects independent draws.
    pub fn split(&self, split: u64) -> SynthSplit {
        let c = &self.config;
        let mut rng = Rng::new(c.seed.wrapping_mul(1_000_003).wrapping_add(split + 1));
        let mut demos = DemoSet {
            horizon: c.horizon,
            hidden_dim: c.hidden_dim,
            action_dim: c.action_dim,
            hidden: Vec::new(),
            target: Vec::new(),
            task: Vec::new(),
            source_chunk: Vec::new(),
            flow_time: Vec::new(),
        };
        let mut region = Vec::new();
        for task in 0..c.tasks {
            let failing = (c.demos_per_task as f64 * c.demo_failure_fraction).round() as usize;
            for i in 0..c.demos_per_task {
                let in_failure = i < failing;
                let z = self.chunk(&mut rng, task, if in_failure { 1.0 } else { 0.0 });
                demos
                    .target
                    .extend(self.correct_action(&z, task, in_failure));
                demos.hidden.extend(z);
                demos.source_chunk.push(demos.task.len());
                demos.task.push(task as u32);
                region.push(in_failure);
            }
        }
        let mut rollouts = RolloutSet {
            horizon: c.horizon,
            hidden_dim: c.hidden_dim,
            hidden: Vec::new(),
            chunk_rollout: Vec::new(),
            chunk_index: Vec::new(),
            rollout_task: Vec::new(),
            rollout_success: Vec::new(),
        };
        let mut labels = Vec::new();
        let n = c.chunks_per_rollout.max(2);
        for task in 0..c.tasks {
            let failures = (c.rollouts_per_task as f64 * c.failure_rate).round() as usize;
            let successes = c.rollouts_per_task - failures;
            let unreliable = (successes as f64 * c.unreliable_fraction).round() as usize;
            for i in 0..c.rollouts_per_task {
                let r = rollouts.rollout_task.len();
                let failed = i < failures;
                let reliable = !failed && i >= failures + unreliable;
                let onset = 1 + ((rng.uniform() * (n - 1) as f64) as usize).min(n - 2);
                let near = ((rng.uniform() * n as f64) as usize).min(n - 1);
                for chunk in 0..n {
                    let scale = match (failed, reliable) {
                        (true, _) if chunk >= onset => 1.0,
                        (false, false) if chunk == near => 0.5,
                        _ => 0.0,
                    };
                    rollouts.hidden.extend(self.chunk(&mut rng, task, scale));
                    rollouts.chunk_rollout.push(r);
                    rollouts.chunk_index.push(chunk);
                }
                rollouts.rollout_task.push(task as u32);
                rollouts.rollout_success.push(!failed);
                labels.push(RolloutLabel {
                    rollout: r,
                    success: !failed,
                    reliable_success: (!failed).then_some(reliable),
                    failure_onset_chunk: failed.then_some(onset),
                    confidence: 1.0,
                    failure_type: if failed {
                        "planted shift".into()
                    } else {
                        String::new()
                    },
                    notes: "synthetic".into(),
                });
            }
        }
        SynthSplit {
            demos,
            demo_failure_region: region,
            rollouts,
            labels: Labels::new(labels),
        }
    }

    /// Writes `DIR/action_proj.safetensors`, `DIR/train/` and `DIR/test/` (see the module docs).
    pub fn write(&self, dir: &Path) -> Result<(), DataError> {
        let io = |path: &Path, source| DataError::Io {
            path: path.to_path_buf(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        self.projection.save(&dir.join("action_proj.safetensors"))?;
        for (name, split) in [("train", 0), ("test", 1)] {
            let sub = dir.join(name);
            let data = self.split(split);
            save_split(&sub, &data.demos, &data.demo_failure_region, &data.rollouts)?;
            data.labels.save(&sub.join("labels.json"))?;
        }
        let config = serde_json::to_string_pretty(&self.config).unwrap_or_default();
        let path = dir.join("synth.json");
        std::fs::write(&path, config).map_err(|e| io(&path, e))
    }
}

/// Writes one split's `demos.safetensors` (with `synth_failure_region`) and
/// `rollouts.safetensors` into `sub` (created); shared with the closed-loop world.
pub(crate) fn save_split(
    sub: &Path,
    demos: &DemoSet,
    failure_region: &[bool],
    rollouts: &RolloutSet,
) -> Result<(), DataError> {
    std::fs::create_dir_all(sub).map_err(|source| DataError::Io {
        path: sub.to_path_buf(),
        source,
    })?;
    let region: Vec<i64> = failure_region.iter().map(|&b| b as i64).collect();
    demos.save_with_extra(
        &sub.join("demos.safetensors"),
        FAILURE_REGION_TENSOR,
        &region,
    )?;
    rollouts.save(&sub.join("rollouts.safetensors"))
}

/// Reads `synth_failure_region` from a synthetic demonstration file.
pub fn load_failure_region(path: &Path) -> Result<Vec<bool>, DataError> {
    let values = crate::data::read_i64(path, FAILURE_REGION_TENSOR)?;
    Ok(values.into_iter().map(|v| v != 0).collect())
}
