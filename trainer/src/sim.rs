//! A closed-loop synthetic benchmark: episodes in which the executed actions move the
//! state chunk by chunk, a failure starts when the state enters a region, and success is
//! decided at the end, so a trained REB is judged by the success rate it gives the frozen
//! policy (`failpatch synth-bench`), not only by per-chunk errors.
//!
//! The world, per task τ (all draws from `seed`):
//! - the state `x` lives in the action space (`A` values); the goal is `g_τ`, the nominal
//!   start `s_τ = g_τ + travel * e_τ` (`e_τ` a unit path direction); an episode starts at
//!   `s_τ + z * start_std * l_τ` with `z ~ N(0, 1)` and `l_τ` a unit direction across the
//!   path;
//! - the frozen policy sees, at the start of every chunk, hidden states with rows
//!   `Z_t = μ_τ + P x + o + row_std * ε_t + [committed] (α f_τ + β n_τ)`: a task centre
//!   `μ_τ` (norm `centre_norm`), the state through `P = -W_v^+` (pseudo-inverse of the
//!   frozen projection), a per-chunk offset `o ~ N(0, chunk_std^2 I)` and per-row noise;
//!   its action rows are `v_t = W_v Z_t + b_v`, and `g_τ = W_v μ_τ + b_v`, so the nominal
//!   policy's action is `g_τ - x` plus noise: the right one;
//! - executing a chunk runs its first `exec_steps` rows, `x <- x + (gain / exec_steps) v_t`
//!   per row (the nominal policy covers `gain` of the way to the goal per chunk);
//! - the failure region: states whose progress along the path `1 - (x - g).e / travel` is
//!   in `[0.4, 0.6]` and whose distance across it `|(x - g).l|` is below `region_radius`.
//!   Entering it commits the episode (a wrong commitment, e.g. a slipped grasp): from the
//!   next chunk on, every chunk's hidden states carry `α f_τ + β n_τ`, where `f_τ` lies in
//!   the row space of `W_v` (so the base action is off by `α W_v f_τ`, which drags the
//!   state away from the goal) and `n_τ` in its null space (a symptom the actions do not
//!   see, which makes the commitment visible). The right action stays `g_τ - x`:
//!   `W_v (Z_t - α f_τ - β n_τ) + b_v`, the base action with the shift removed;
//! - success: `||x - g_τ|| < tolerance` after `chunks` chunks.
//!
//! Data for training, from the same world:
//! - demonstrations: episodes of a correct demonstrator (the right action at every state);
//!   each chunk is one demo entry with the right action rows as target. A
//!   `demo_failure_fraction` of the episodes (default near 0) start on the path's axis so
//!   they pass through the failure region (their committed chunks show the correction),
//!   the others start at least `1.5 x` the region's reach off it;
//! - deployment rollouts of the frozen policy from the start distribution, with their
//!   outcome. Exact labels: the onset is the first committed chunk; a failure that never
//!   committed has no onset (undecided); a success that committed (late) is not reliable.
//!   Annotator labels ([`SimData::annotator_labels`]) move each onset by a uniform integer
//!   in `-onset_jitter..=onset_jitter` (clamped to the rollout), our stand-in for a VLM's
//!   error; the manual-onset ablation trains on the exact ones.
//!
//! [`evaluate_closed_loop`] runs seeded episodes with the base policy or a REB through the
//! runtime's loader and Top-1 patcher ([`crate::eval::Evaluator`]); the same seed gives the
//! same starts and noise to every policy.

use crate::data::{DemoSet, FrozenProjection, Labels, RolloutLabel, RolloutSet};
use crate::eval::{EvalError, Evaluator};
use failpatch::reb::Rng;
use nalgebra::DMatrix;

/// Sizes and knobs of the closed-loop world.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimConfig {
    /// Tasks.
    pub tasks: usize,
    /// d.
    pub hidden_dim: usize,
    /// H.
    pub horizon: usize,
    /// A (also the state's width).
    pub action_dim: usize,
    /// Rows of a chunk executed before replanning.
    pub exec_steps: usize,
    /// Chunks per episode.
    pub chunks: usize,
    /// Demonstration episodes per task.
    pub demo_episodes_per_task: usize,
    /// Fraction of demonstration episodes that pass through the failure region.
    pub demo_failure_fraction: f64,
    /// Deployment rollouts of the frozen policy per task.
    pub rollouts_per_task: usize,
    /// Distance from the nominal start to the goal.
    pub travel: f32,
    /// Spread of the starts across the path.
    pub start_std: f32,
    /// Share of the way to the goal the nominal policy covers per chunk.
    pub gain: f32,
    /// Half-width of the failure region across the path.
    pub region_radius: f32,
    /// α: size of the action-relevant failure shift.
    pub shift: f32,
    /// β: size of the visible symptom (null space of `W_v`).
    pub symptom: f32,
    /// Final distance to the goal below which an episode succeeds.
    pub tolerance: f32,
    /// Norm of the task centres.
    pub centre_norm: f32,
    /// Per-chunk offset standard deviation.
    pub chunk_std: f32,
    /// Per-row noise standard deviation.
    pub row_std: f32,
    /// Largest onset error of the annotator labels, in chunks.
    pub onset_jitter: usize,
    /// Seed of the world and the training data.
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            tasks: 2,
            hidden_dim: 16,
            horizon: 4,
            action_dim: 4,
            exec_steps: 2,
            chunks: 12,
            demo_episodes_per_task: 24,
            demo_failure_fraction: 0.05,
            rollouts_per_task: 32,
            travel: 3.0,
            start_std: 1.0,
            gain: 0.25,
            region_radius: 0.3,
            shift: 1.0,
            symptom: 1.0,
            tolerance: 0.35,
            centre_norm: 4.0,
            chunk_std: 0.1,
            row_std: 0.05,
            onset_jitter: 1,
            seed: 0,
        }
    }
}

/// The world's fixed parts.
#[derive(Clone, Debug, PartialEq)]
pub struct SimWorld {
    /// The configuration.
    pub config: SimConfig,
    /// `W_v`, `b_v`.
    pub projection: FrozenProjection,
    /// `P = -W_v^+`, `[d, A]` row-major.
    pub state_embedding: Vec<f32>,
    /// Per task: `μ_τ` (d), `f_τ` (d), `n_τ` (d), `g_τ` (A), `e_τ` (A), `l_τ` (A).
    pub tasks: Vec<TaskGeometry>,
}

/// The geometry of one task.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskGeometry {
    /// `μ_τ`.
    pub centre: Vec<f32>,
    /// `f_τ`, unit, in the row space of `W_v`.
    pub failure_direction: Vec<f32>,
    /// `n_τ`, unit, in the null space of `W_v`.
    pub symptom_direction: Vec<f32>,
    /// `g_τ`.
    pub goal: Vec<f32>,
    /// `e_τ`, unit: from the goal toward the nominal start.
    pub path: Vec<f32>,
    /// `l_τ`, unit, orthogonal to `e_τ`.
    pub across: Vec<f32>,
}

fn unit(mut v: Vec<f32>) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
    v
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// What happened in one episode.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Episode {
    /// Task.
    pub task: usize,
    /// Final `||x - g||` below the tolerance.
    pub success: bool,
    /// First chunk whose hidden states carry the failure shift (`None`: never committed).
    pub onset: Option<usize>,
    /// Route taken at each chunk (0 = Null; all 0 for the base policy).
    pub routes: Vec<u32>,
    /// Final distance to the goal.
    pub final_distance: f32,
    /// `Z` of every chunk, `[chunks, H, d]` (kept only when asked for).
    #[serde(skip)]
    pub hidden: Vec<f32>,
    /// The right action rows of every chunk, `[chunks, H, A]` (kept only when asked for).
    #[serde(skip)]
    pub right_actions: Vec<f32>,
}

/// Who acts in an episode.
pub enum Actor<'a> {
    /// The frozen policy: `W_v Z + b_v`.
    Base,
    /// The frozen policy patched by a REB through the runtime's patcher.
    Patched(&'a mut Evaluator),
    /// The right action at every state (demonstrations).
    Demonstrator,
}

impl SimWorld {
    /// Draws the world from `config.seed`. Needs `action_dim <= hidden_dim` (a Gaussian
    /// `W_v` then has full row rank, so `P = -W_v^+` exists).
    pub fn new(config: SimConfig) -> Self {
        let (d, a) = (config.hidden_dim, config.action_dim);
        let mut rng = Rng::new(config.seed ^ 0xC105_ED10_0000_0001);
        let std = 1.0 / (d as f32).sqrt();
        let projection = FrozenProjection {
            action_dim: a,
            hidden_dim: d,
            weight: (0..a * d).map(|_| std * rng.normal()).collect(),
            bias: (0..a).map(|_| 0.1 * rng.normal()).collect(),
        };
        // W_v^+ = W_v^T (W_v W_v^T)^-1, [d, A].
        let w = DMatrix::from_fn(a, d, |i, j| projection.weight[i * d + j] as f64);
        let gram = (&w * w.transpose())
            .try_inverse()
            .expect("a Gaussian W_v [A, d] with A <= d has full row rank");
        let pinv = w.transpose() * gram;
        let state_embedding: Vec<f32> = (0..d * a).map(|k| -pinv[(k / a, k % a)] as f32).collect();
        let project_rows = |v: &[f32]| -> Vec<f32> {
            // W_v^+ W_v v: the component of v in the row space of W_v.
            let wv: Vec<f64> = (0..a)
                .map(|i| (0..d).map(|j| w[(i, j)] * v[j] as f64).sum())
                .collect();
            (0..d)
                .map(|j| (0..a).map(|i| pinv[(j, i)] * wv[i]).sum::<f64>() as f32)
                .collect()
        };
        let tasks = (0..config.tasks)
            .map(|_| {
                let centre: Vec<f32> = unit((0..d).map(|_| rng.normal()).collect())
                    .into_iter()
                    .map(|x| x * config.centre_norm)
                    .collect();
                let c: Vec<f32> = (0..a).map(|_| rng.normal()).collect();
                let failure_direction = unit(
                    (0..d)
                        .map(|j| (0..a).map(|i| projection.weight[i * d + j] * c[i]).sum())
                        .collect(),
                );
                let r: Vec<f32> = (0..d).map(|_| rng.normal()).collect();
                let row_part = project_rows(&r);
                let symptom_direction = unit(r.iter().zip(&row_part).map(|(x, p)| x - p).collect());
                let mut goal = vec![0f32; a];
                projection.project(&centre, &mut goal);
                let path = unit((0..a).map(|_| rng.normal()).collect());
                let raw: Vec<f32> = (0..a).map(|_| rng.normal()).collect();
                let along = dot(&raw, &path);
                let across = unit(raw.iter().zip(&path).map(|(x, p)| x - along * p).collect());
                TaskGeometry {
                    centre,
                    failure_direction,
                    symptom_direction,
                    goal,
                    path,
                    across,
                }
            })
            .collect();
        Self {
            config,
            projection,
            state_embedding,
            tasks,
        }
    }

    /// Whether `x` is in task `task`'s failure region.
    pub fn in_region(&self, task: usize, x: &[f32]) -> bool {
        let t = &self.tasks[task];
        let rel: Vec<f32> = x.iter().zip(&t.goal).map(|(x, g)| x - g).collect();
        let progress = 1.0 - dot(&rel, &t.path) / self.config.travel;
        (0.4..=0.6).contains(&progress) && dot(&rel, &t.across).abs() < self.config.region_radius
    }

    /// The start of an episode whose offset across the path is `across` (in units of state).
    pub fn start(&self, task: usize, across: f32) -> Vec<f32> {
        let t = &self.tasks[task];
        (0..self.config.action_dim)
            .map(|i| t.goal[i] + self.config.travel * t.path[i] + across * t.across[i])
            .collect()
    }

    /// Runs one episode of `task` from `start`; `keep` stores every chunk's `Z` and right
    /// actions in the result.
    pub fn run(
        &self,
        task: usize,
        start: &[f32],
        actor: &mut Actor<'_>,
        rng: &mut Rng,
        keep: bool,
    ) -> Result<Episode, EvalError> {
        let c = &self.config;
        let (d, a, h) = (c.hidden_dim, c.action_dim, c.horizon);
        let geo = &self.tasks[task];
        let mut x = start.to_vec();
        let mut committed = false;
        let mut onset = None;
        let mut routes = Vec::with_capacity(c.chunks);
        let (mut hidden, mut right_actions) = (Vec::new(), Vec::new());
        let mut z = vec![0f32; h * d];
        let mut base_row = vec![0f32; d];
        let mut right = vec![0f32; h * a];
        let mut actions = vec![0f32; h * a];
        for chunk in 0..c.chunks {
            if committed && onset.is_none() {
                onset = Some(chunk);
            }
            let offset: Vec<f32> = (0..d).map(|_| c.chunk_std * rng.normal()).collect();
            for j in 0..d {
                let px: f32 = (0..a).map(|i| self.state_embedding[j * a + i] * x[i]).sum();
                base_row[j] = geo.centre[j] + px + offset[j];
            }
            for t in 0..h {
                for j in 0..d {
                    let shift = if committed {
                        c.shift * geo.failure_direction[j] + c.symptom * geo.symptom_direction[j]
                    } else {
                        0.0
                    };
                    z[t * d + j] = base_row[j] + c.row_std * rng.normal() + shift;
                }
            }
            // The right action rows: the base action of Z with the failure shift removed.
            let mut clean = vec![0f32; d];
            for t in 0..h {
                for j in 0..d {
                    let shift = if committed {
                        c.shift * geo.failure_direction[j] + c.symptom * geo.symptom_direction[j]
                    } else {
                        0.0
                    };
                    clean[j] = z[t * d + j] - shift;
                }
                self.projection
                    .project(&clean, &mut right[t * a..(t + 1) * a]);
            }
            let route = match actor {
                Actor::Demonstrator => {
                    actions.copy_from_slice(&right);
                    0
                }
                Actor::Base => {
                    for t in 0..h {
                        self.projection
                            .project(&z[t * d..(t + 1) * d], &mut actions[t * a..(t + 1) * a]);
                    }
                    0
                }
                Actor::Patched(evaluator) => {
                    let patched = evaluator.patch(&z)?;
                    actions.copy_from_slice(patched.actions);
                    patched.route
                }
            };
            routes.push(route);
            if keep {
                hidden.extend_from_slice(&z);
                right_actions.extend_from_slice(&right);
            }
            let step = c.gain / c.exec_steps as f32;
            for t in 0..c.exec_steps.min(h) {
                for i in 0..a {
                    x[i] += step * actions[t * a + i];
                }
                if !committed && self.in_region(task, &x) {
                    committed = true;
                }
            }
        }
        let final_distance = x
            .iter()
            .zip(&geo.goal)
            .map(|(x, g)| (x - g) * (x - g))
            .sum::<f32>()
            .sqrt();
        Ok(Episode {
            task,
            success: final_distance < c.tolerance,
            onset,
            routes,
            final_distance,
            hidden,
            right_actions,
        })
    }

    /// A start drawn from the deployment distribution.
    fn deployment_start(&self, task: usize, rng: &mut Rng) -> Vec<f32> {
        self.start(task, self.config.start_std * rng.normal())
    }

    /// Training (`split` 0) or held-out (`split` 1, ...) data: demonstrations, frozen-policy
    /// rollouts, exact labels and annotator labels.
    pub fn data(&self, split: u64) -> SimData {
        let c = &self.config;
        let mut rng = Rng::new(c.seed.wrapping_mul(1_000_003).wrapping_add(split + 1));
        let (d, a, h) = (c.hidden_dim, c.action_dim, c.horizon);
        let mut demos = DemoSet {
            horizon: h,
            hidden_dim: d,
            action_dim: a,
            hidden: Vec::new(),
            target: Vec::new(),
            task: Vec::new(),
            source_chunk: Vec::new(),
            flow_time: Vec::new(),
        };
        let mut demo_failure_region = Vec::new();
        // The region is reached at about 0.42 of the start's offset (two to three chunks
        // in): starts beyond 1.5 x region_radius / 0.42 keep well clear of it.
        let clear = 1.5 * c.region_radius / 0.42;
        for task in 0..c.tasks {
            let through =
                (c.demo_episodes_per_task as f64 * c.demo_failure_fraction).round() as usize;
            for i in 0..c.demo_episodes_per_task {
                let across = if i < through {
                    0.1 * c.region_radius * rng.normal()
                } else {
                    let side = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
                    side * (clear + c.start_std * rng.normal().abs())
                };
                let start = self.start(task, across);
                let episode = self
                    .run(task, &start, &mut Actor::Demonstrator, &mut rng, true)
                    .expect("the demonstrator does not patch");
                for chunk in 0..c.chunks {
                    demos.source_chunk.push(demos.task.len());
                    demos.task.push(task as u32);
                    demos
                        .hidden
                        .extend_from_slice(&episode.hidden[chunk * h * d..(chunk + 1) * h * d]);
                    demos.target.extend_from_slice(
                        &episode.right_actions[chunk * h * a..(chunk + 1) * h * a],
                    );
                    demo_failure_region.push(episode.onset.is_some_and(|o| chunk >= o));
                }
            }
        }
        let mut rollouts = RolloutSet {
            horizon: h,
            hidden_dim: d,
            hidden: Vec::new(),
            chunk_rollout: Vec::new(),
            chunk_index: Vec::new(),
            rollout_task: Vec::new(),
            rollout_success: Vec::new(),
        };
        let (mut exact, mut annotated) = (Vec::new(), Vec::new());
        for i in 0..c.rollouts_per_task * c.tasks {
            let task = i % c.tasks;
            let start = self.deployment_start(task, &mut rng);
            let episode = self
                .run(task, &start, &mut Actor::Base, &mut rng, true)
                .expect("the base policy does not patch");
            let r = rollouts.rollout_task.len();
            rollouts.hidden.extend_from_slice(&episode.hidden);
            for chunk in 0..c.chunks {
                rollouts.chunk_rollout.push(r);
                rollouts.chunk_index.push(chunk);
            }
            rollouts.rollout_task.push(task as u32);
            rollouts.rollout_success.push(episode.success);
            let label = |onset: Option<usize>| RolloutLabel {
                rollout: r,
                success: episode.success,
                reliable_success: episode.success.then_some(episode.onset.is_none()),
                failure_onset_chunk: if episode.success { None } else { onset },
                confidence: 1.0,
                failure_type: if episode.success {
                    String::new()
                } else {
                    "committed in the failure region".into()
                },
                notes: match (episode.success, episode.onset) {
                    (false, None) => "failed without entering the failure region".into(),
                    (true, Some(_)) => "entered the failure region late".into(),
                    _ => "synthetic".into(),
                },
            };
            exact.push(label(episode.onset));
            let jitter = c.onset_jitter as i64;
            let moved = episode.onset.map(|o| {
                let delta = (rng.next_u64() % (2 * jitter as u64 + 1)) as i64 - jitter;
                (o as i64 + delta).clamp(0, c.chunks as i64 - 1) as usize
            });
            annotated.push(label(moved));
        }
        SimData {
            demos,
            demo_failure_region,
            rollouts,
            labels: Labels::new(exact),
            annotator_labels: Labels::new(annotated),
        }
    }
}

/// Data drawn from the closed-loop world.
#[derive(Clone, Debug, PartialEq)]
pub struct SimData {
    /// Demonstration chunks (right actions as targets).
    pub demos: DemoSet,
    /// Whether each demo chunk is committed (in the failure region).
    pub demo_failure_region: Vec<bool>,
    /// Rollouts of the frozen policy.
    pub rollouts: RolloutSet,
    /// Exact labels (the manual-onset ablation).
    pub labels: Labels,
    /// Labels with the annotator's onset error (the default).
    pub annotator_labels: Labels,
}

/// Success over seeded closed-loop episodes.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ClosedLoopReport {
    /// Episodes run.
    pub episodes: usize,
    /// Fraction that succeeded.
    pub success_rate: f64,
    /// Episodes that entered the failure region.
    pub committed: usize,
    /// Successes among them.
    pub committed_successes: usize,
    /// Episodes that never entered it.
    pub uncommitted: usize,
    /// Successes among them.
    pub uncommitted_successes: usize,
    /// Fraction of chunks before commitment routed to an expert.
    pub nominal_intervention_rate: f64,
    /// Fraction of committed chunks routed to an expert.
    pub committed_expert_rate: f64,
}

/// Runs `episodes` seeded episodes (task `i % tasks`, starts from the deployment
/// distribution) with the base policy (`reb` `None`) or the REB at `reb`.
pub fn evaluate_closed_loop(
    world: &SimWorld,
    reb: Option<&std::path::Path>,
    episodes: usize,
    seed: u64,
) -> Result<ClosedLoopReport, EvalError> {
    let mut evaluator = reb
        .map(|path| Evaluator::new(path, world.config.horizon))
        .transpose()?;
    let mut report = ClosedLoopReport {
        episodes,
        ..Default::default()
    };
    let (mut nominal, mut nominal_routed, mut committed, mut committed_routed) = (0, 0, 0, 0);
    let mut successes = 0;
    for i in 0..episodes {
        let mut rng = Rng::new(seed ^ (0xE915_0DE0_0000_0000 + i as u64));
        let task = i % world.config.tasks;
        let start = world.deployment_start(task, &mut rng);
        let mut actor = match evaluator.as_mut() {
            Some(e) => Actor::Patched(e),
            None => Actor::Base,
        };
        let episode = world.run(task, &start, &mut actor, &mut rng, false)?;
        successes += episode.success as usize;
        match episode.onset {
            Some(_) => {
                report.committed += 1;
                report.committed_successes += episode.success as usize;
            }
            None => {
                report.uncommitted += 1;
                report.uncommitted_successes += episode.success as usize;
            }
        }
        let onset = episode.onset.unwrap_or(usize::MAX);
        for (chunk, &route) in episode.routes.iter().enumerate() {
            if chunk < onset {
                nominal += 1;
                nominal_routed += (route != 0) as usize;
            } else {
                committed += 1;
                committed_routed += (route != 0) as usize;
            }
        }
    }
    report.success_rate = successes as f64 / episodes.max(1) as f64;
    report.nominal_intervention_rate = nominal_routed as f64 / (nominal as f64).max(1.0);
    report.committed_expert_rate = committed_routed as f64 / (committed as f64).max(1.0);
    Ok(report)
}

impl SimWorld {
    /// Writes `DIR/action_proj.safetensors`, `DIR/sim.json` and, for `train` (split 0) and
    /// `test` (split 1), `demos.safetensors` (with `synth_failure_region`),
    /// `rollouts.safetensors`, `labels.json` (annotator) and `labels_manual.json` (exact).
    pub fn write(&self, dir: &std::path::Path) -> Result<(), crate::data::DataError> {
        let io = |path: &std::path::Path, source| crate::data::DataError::Io {
            path: path.to_path_buf(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        self.projection.save(&dir.join("action_proj.safetensors"))?;
        for (name, split) in [("train", 0), ("test", 1)] {
            let sub = dir.join(name);
            let data = self.data(split);
            crate::synth::save_split(&sub, &data.demos, &data.demo_failure_region, &data.rollouts)?;
            data.annotator_labels.save(&sub.join("labels.json"))?;
            data.labels.save(&sub.join("labels_manual.json"))?;
        }
        let path = dir.join("sim.json");
        let text = serde_json::to_string_pretty(&self.config).unwrap_or_default();
        std::fs::write(&path, text).map_err(|e| io(&path, e))
    }
}
