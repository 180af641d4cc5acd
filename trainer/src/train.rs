//! The training loop: task-balanced batches from the three branches (demonstrations, H+,
//! H-) sharing one global batch ([`BatchSplit`]), the objective of [`crate::loss`], AdamW
//! with global grad-norm clipping and a learning-rate schedule ([`LrSchedule`]), the demo
//! temperature annealed linearly from `T_d` start to end over the run, the Null route left
//! out of the demo router target for the first `demo_null_off_steps` (warm-up; every other
//! term keeps its Null part from step 0), checkpoints and a CSV loss log.
//!
//! Defaults (docs/method.md, "Training"): 30k steps, warm-up 5k, global batch 32 split
//! 16 demo / 8 H+ / 8 H-, peak learning rate 2.5e-5 with 1k linear warm-up steps then a
//! cosine decay to 2.5e-6, weight decay 1e-10, grad-norm clip 1.0, seed 42.
//!
//! Output directory:
//! - `reb.safetensors`: the final REB (contract 1, with `action_proj`);
//! - `checkpoints/step_NNNNNN.safetensors` every `checkpoint_every` steps;
//! - `loss.csv`: `step,total,expert,router_demo,preserve,redirect,trust,demo_temperature,demo_null_target,grad_norm,lr`;
//! - `loss.svg`: the terms over the steps (see [`crate::plot`]);
//! - `config.json`: the configuration the run used.

use crate::data::{DemoSet, FrozenProjection, RolloutSet};
use crate::loss::{self, DemoBatch, LossValues, LossWeights, MinusBatch, StepSchedule};
use crate::model::{ModelError, RebShape, TrainableReb};
use crate::prep::Prepared;
use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use failpatch::reb::Rng;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Which terms of the objective are on (the paper's ablation ladder): the demo branch
/// (`L_expert + lambda_rd L_router_demo`) always, plus the named terms.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Objective {
    /// Demonstrations only.
    DemoOnly,
    /// Demo + Preserve.
    Preserve,
    /// Demo + Redirect.
    Redirect,
    /// Demo + Trust.
    Trust,
    /// Demo + Preserve + Redirect.
    PreserveRedirect,
    /// Demo + Preserve + Redirect + Trust (the full objective).
    Full,
}

impl Objective {
    /// Every objective, in ablation order.
    pub const ALL: [Objective; 6] = [
        Self::DemoOnly,
        Self::Preserve,
        Self::Redirect,
        Self::Trust,
        Self::PreserveRedirect,
        Self::Full,
    ];

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Self::DemoOnly => "demo-only",
            Self::Preserve => "preserve",
            Self::Redirect => "redirect",
            Self::Trust => "trust",
            Self::PreserveRedirect => "preserve-redirect",
            Self::Full => "full",
        }
    }

    /// The objective of a CLI name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|o| o.name() == name)
    }

    /// Whether Preserve, Redirect and Trust are on.
    pub fn terms(self) -> [bool; 3] {
        match self {
            Self::DemoOnly => [false, false, false],
            Self::Preserve => [true, false, false],
            Self::Redirect => [false, true, false],
            Self::Trust => [false, false, true],
            Self::PreserveRedirect => [true, true, false],
            Self::Full => [true, true, true],
        }
    }

    /// `weights` with the terms this objective leaves out set to 0.
    pub fn apply(self, mut weights: LossWeights) -> LossWeights {
        let [preserve, redirect, trust] = self.terms();
        if !preserve {
            weights.lambda_p = 0.0;
        }
        if !redirect {
            weights.lambda_r = 0.0;
        }
        if !trust {
            weights.lambda_t = 0.0;
        }
        weights
    }
}

/// The shape of the learning rate over the run (the paper states only the peak, 2.5e-5).
///
/// Both start with a linear warm-up of `lr_warmup_steps` from `lr / (W + 1)` to `lr`
/// (`lr * (step + 1) / (W + 1)` at step `step < W`); `Cosine` then decays to
/// `lr * lr_end_factor` along half a cosine over the remaining steps, `Constant` stays at
/// `lr`. With the defaults (W = 1000, factor 0.1, 30k steps) `Cosine` is the schedule of
/// openpi's pi0.5 fine-tuning recipe (`CosineDecaySchedule`: warm-up 1k, peak 2.5e-5,
/// decay to 2.5e-6 at 30k), whose other settings (weight decay 1e-10, clip 1.0, batch 32,
/// seed 42, 30k steps) are the paper's numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// Linear warm-up, then cosine decay to `lr * lr_end_factor` at the last step.
    Cosine,
    /// Linear warm-up, then `lr`.
    Constant,
}

/// Relative shares of the global batch for the demo, H+ (Preserve) and H- (Redirect and
/// Trust, which share their chunks) branches.
///
/// Default 2:1:1, i.e. 16 / 8 / 8 of 32: the demo branch carries the two unit-weight terms
/// (`L_expert`, `L_router_demo`) and is the only action supervision, while Preserve and
/// Redirect are weighted 0.2 each; the H+ and H- branches get equal shares so the router
/// sees as many keep-Null chunks as redirect chunks. A branch that is off (its weights are
/// 0 in the objective, or it has no chunks) gives its share to the others, so a step always
/// draws `batch` chunks in all.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct BatchSplit {
    /// Demo share.
    pub demo: u32,
    /// H+ share.
    pub plus: u32,
    /// H- share.
    pub minus: u32,
}

impl Default for BatchSplit {
    fn default() -> Self {
        Self {
            demo: 2,
            plus: 1,
            minus: 1,
        }
    }
}

impl std::str::FromStr for BatchSplit {
    type Err = String;

    /// `DEMO:PLUS:MINUS`, e.g. `2:1:1`.
    fn from_str(text: &str) -> Result<Self, String> {
        let parts: Vec<&str> = text.split(':').collect();
        let bad = || format!("{text:?}: expected DEMO:PLUS:MINUS shares, e.g. 2:1:1");
        if parts.len() != 3 {
            return Err(bad());
        }
        let n = |i: usize| parts[i].trim().parse::<u32>().map_err(|_| bad());
        Ok(Self {
            demo: n(0)?,
            plus: n(1)?,
            minus: n(2)?,
        })
    }
}

impl std::fmt::Display for BatchSplit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}:{}", self.demo, self.plus, self.minus)
    }
}

impl BatchSplit {
    /// Chunks per step of the demo, H+ and H- branches for a global batch of `batch`, over
    /// the branches that are on (the demo branch always is): shares proportional to the
    /// split, rounded by largest remainder (ties to the earlier branch).
    pub fn sizes(&self, batch: usize, plus_on: bool, minus_on: bool) -> Result<[usize; 3], String> {
        let on = [true, plus_on, minus_on];
        let names = ["demo", "H+", "H-"];
        let shares = [self.demo, self.plus, self.minus];
        for i in 0..3 {
            if on[i] && shares[i] == 0 {
                return Err(format!(
                    "the {} branch is on but its batch share is 0 (--batch-split {self})",
                    names[i]
                ));
            }
        }
        let total: u64 = (0..3).filter(|&i| on[i]).map(|i| shares[i] as u64).sum();
        let mut sizes = [0usize; 3];
        let mut rest = Vec::new();
        for i in (0..3).filter(|&i| on[i]) {
            let exact = batch as u64 * shares[i] as u64;
            sizes[i] = (exact / total) as usize;
            rest.push((exact % total, i));
        }
        let missing = batch - sizes.iter().sum::<usize>();
        rest.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        for &(_, i) in rest.iter().take(missing) {
            sizes[i] += 1;
        }
        if let Some(i) = (0..3).find(|&i| on[i] && sizes[i] == 0) {
            return Err(format!(
                "a global batch of {batch} leaves the {} branch no chunk (--batch-split {self})",
                names[i]
            ));
        }
        Ok(sizes)
    }
}

/// Everything a training run is configured by (defaults: docs/method.md's table; the
/// learning-rate schedule's shape is ours, see [`LrSchedule`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    /// K.
    pub experts: usize,
    /// d_e.
    pub expert_dim: usize,
    /// Total optimiser steps.
    pub steps: usize,
    /// Warm-up: steps at the start in which the demo router target leaves Null out.
    #[serde(alias = "null_off_steps")]
    pub demo_null_off_steps: usize,
    /// Global batch: chunks per step over all branches.
    pub batch: usize,
    /// How the global batch is shared by the demo, H+ and H- branches.
    pub batch_split: BatchSplit,
    /// Peak AdamW learning rate.
    pub lr: f64,
    /// Shape of the learning rate over the run.
    pub lr_schedule: LrSchedule,
    /// Steps of linear learning-rate warm-up.
    pub lr_warmup_steps: usize,
    /// Final learning rate of the cosine decay, as a fraction of `lr`.
    pub lr_end_factor: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Global grad-norm clip.
    pub grad_clip: f64,
    /// T_d at the first step.
    pub demo_temperature_start: f64,
    /// T_d at the last step.
    pub demo_temperature_end: f64,
    /// K_nn of the prototypes.
    pub knn: usize,
    /// The objective's weights and constants.
    pub weights: LossWeights,
    /// Which terms are on.
    pub objective: Objective,
    /// Whether the router has the Null route. Off (the no-Null ablation): the Null logit is
    /// masked in training (no Null target anywhere, no `-log p_0` in Preserve) and the saved
    /// REB's Null bias is [`crate::model::NO_NULL_BIAS`], so the runtime's Top-1 never
    /// picks it.
    #[serde(default = "default_true")]
    pub null_route: bool,
    /// Seed of the initial weights and the batch sampling.
    pub seed: u64,
    /// Checkpoint period in steps (0: none).
    pub checkpoint_every: usize,
    /// Loss-log period in steps.
    pub log_every: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            experts: 8,
            expert_dim: 704,
            steps: 30_000,
            demo_null_off_steps: 5_000,
            batch: 32,
            batch_split: BatchSplit::default(),
            lr: 2.5e-5,
            lr_schedule: LrSchedule::Cosine,
            lr_warmup_steps: 1_000,
            lr_end_factor: 0.1,
            weight_decay: 1e-10,
            grad_clip: 1.0,
            demo_temperature_start: 1.0,
            demo_temperature_end: 0.2,
            knn: crate::prep::DEFAULT_KNN,
            weights: LossWeights::default(),
            objective: Objective::Full,
            null_route: true,
            seed: 42,
            checkpoint_every: 5_000,
            log_every: 50,
        }
    }
}

impl TrainConfig {
    /// The schedule at `step` (0-based).
    pub fn schedule(&self, step: usize) -> StepSchedule {
        let frac = if self.steps > 1 {
            step as f64 / (self.steps - 1) as f64
        } else {
            1.0
        };
        StepSchedule {
            demo_temperature: self.demo_temperature_start
                + frac * (self.demo_temperature_end - self.demo_temperature_start),
            demo_null_target: step >= self.demo_null_off_steps,
        }
    }

    /// The learning rate at `step` (0-based), see [`LrSchedule`].
    pub fn lr_at(&self, step: usize) -> f64 {
        let warmup = self.lr_warmup_steps;
        if step < warmup {
            return self.lr * (step + 1) as f64 / (warmup + 1) as f64;
        }
        match self.lr_schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Cosine => {
                let span = self.steps.saturating_sub(warmup).max(1);
                let progress = ((step - warmup) as f64 / span as f64).min(1.0);
                let end = self.lr * self.lr_end_factor;
                end + (self.lr - end) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

fn default_true() -> bool {
    true
}

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The model or a candle operation failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A data file could not be used.
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
    /// The inputs disagree with each other.
    #[error("{0}")]
    Inputs(String),
    /// An output file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The loss became NaN or infinite.
    #[error("step {step}: the loss is not finite ({values:?}); lower the learning rate")]
    Diverged {
        /// The step.
        step: usize,
        /// The terms.
        values: LossValues,
    },
}

impl From<candle_core::Error> for TrainError {
    fn from(e: candle_core::Error) -> Self {
        Self::Model(ModelError::Candle(e))
    }
}

/// The inputs of a run.
pub struct TrainData<'a> {
    /// Demonstrations.
    pub demos: &'a DemoSet,
    /// Rollouts.
    pub rollouts: &'a RolloutSet,
    /// Their preparation.
    pub prepared: &'a Prepared,
    /// The frozen `W_v`.
    pub projection: &'a FrozenProjection,
}

/// One row of the loss log.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct LogRow {
    /// The step (0-based).
    pub step: usize,
    /// The terms.
    pub values: LossValues,
    /// T_d.
    pub demo_temperature: f64,
    /// Whether the demo router target could be Null (false during warm-up).
    pub demo_null_target: bool,
    /// The gradient norm before clipping.
    pub grad_norm: f64,
    /// The learning rate of the step.
    pub lr: f64,
}

/// What a run produced.
pub struct TrainOutcome {
    /// The trained model.
    pub model: TrainableReb,
    /// The loss log.
    pub log: Vec<LogRow>,
    /// Chunks per step of the demo, H+ and H- branches (0 for a branch that is off).
    pub branch_batch: [usize; 3],
}

/// Task-balanced sampler: a task uniformly among those present, then a member uniformly.
struct Sampler {
    by_task: Vec<Vec<usize>>,
}

impl Sampler {
    fn new(members: impl Iterator<Item = (usize, u32)>) -> Self {
        let mut map: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
        for (i, task) in members {
            map.entry(task).or_default().push(i);
        }
        Self {
            by_task: map.into_values().collect(),
        }
    }

    fn is_empty(&self) -> bool {
        self.by_task.is_empty()
    }

    fn draw(&self, rng: &mut Rng, n: usize) -> Vec<usize> {
        (0..n)
            .map(|_| {
                let pool = &self.by_task[(rng.next_u64() % self.by_task.len() as u64) as usize];
                pool[(rng.next_u64() % pool.len() as u64) as usize]
            })
            .collect()
    }
}

fn gather(source: &[f32], width: usize, picks: &[usize]) -> Vec<f32> {
    picks
        .iter()
        .flat_map(|&i| source[i * width..(i + 1) * width].iter().copied())
        .collect()
}

/// Trains a REB. Writes checkpoints, the loss log and the final REB into `out` when given.
pub fn train(
    data: &TrainData<'_>,
    config: &TrainConfig,
    device: &Device,
    out: Option<&Path>,
) -> Result<TrainOutcome, TrainError> {
    let (demos, rollouts) = (data.demos, data.rollouts);
    let (h, d, a) = (demos.horizon, demos.hidden_dim, demos.action_dim);
    if rollouts.horizon != h || rollouts.hidden_dim != d {
        return Err(TrainError::Inputs(format!(
            "demos are [H={h}, d={d}], rollouts [H={}, d={}]",
            rollouts.horizon, rollouts.hidden_dim
        )));
    }
    if data.projection.hidden_dim != d || data.projection.action_dim != a {
        return Err(TrainError::Inputs(format!(
            "the frozen projection is [{}, {}], the demos need [A={a}, d={d}]",
            data.projection.action_dim, data.projection.hidden_dim
        )));
    }
    if demos.is_empty() {
        return Err(TrainError::Inputs(
            "there are no demonstration chunks".into(),
        ));
    }
    let weights = config.objective.apply(config.weights);
    let shape = RebShape {
        hidden_dim: d,
        expert_dim: config.expert_dim,
        experts: config.experts,
        action_dim: a,
    };
    let mut model = TrainableReb::new(shape, data.projection, config.seed, device)?;
    model.null_route = config.null_route;
    let mut opt = AdamW::new(
        model.vars(),
        ParamsAdamW {
            lr: config.lr,
            weight_decay: config.weight_decay,
            ..ParamsAdamW::default()
        },
    )?;
    demos.check_sources().map_err(TrainError::Inputs)?;
    // The demo sampler picks a source chunk (task-balanced), then one of its cached
    // (t, noise) draws uniformly: a fresh draw of the chunk at every step.
    let mut demo_draws: Vec<Vec<usize>> = vec![Vec::new(); demos.num_source_chunks()];
    for (i, &s) in demos.source_chunk.iter().enumerate() {
        demo_draws[s].push(i);
    }
    let demo_sampler = Sampler::new(
        demo_draws
            .iter()
            .enumerate()
            .map(|(s, draws)| (s, demos.task[draws[0]])),
    );
    let prep = data.prepared;
    let plus_sampler = Sampler::new(
        prep.plus
            .iter()
            .enumerate()
            .map(|(j, &i)| (j, prep.chunk_task[i])),
    );
    let minus_sampler = Sampler::new(
        prep.minus
            .iter()
            .enumerate()
            .map(|(j, &i)| (j, prep.chunk_task[i])),
    );
    let use_plus = weights.lambda_p != 0.0 && !plus_sampler.is_empty();
    let use_minus =
        (weights.lambda_r != 0.0 || weights.lambda_t != 0.0) && !minus_sampler.is_empty();
    let branch_batch = config
        .batch_split
        .sizes(config.batch, use_plus, use_minus)
        .map_err(TrainError::Inputs)?;
    let [demo_n, plus_n, minus_n] = branch_batch;

    if let Some(dir) = out {
        create_dir(&dir.join("checkpoints"))?;
        let text = serde_json::to_string_pretty(config).unwrap_or_default();
        write_file(&dir.join("config.json"), text.as_bytes())?;
    }
    let mut csv = match out {
        Some(dir) => Some(CsvLog::create(&dir.join("loss.csv"))?),
        None => None,
    };
    let mut rng = Rng::new(config.seed ^ 0x5EED_BA7C_0000_0001);
    let rows_z = h * d;
    let mut log = Vec::new();
    for step in 0..config.steps {
        let schedule = config.schedule(step);
        let lr = config.lr_at(step);
        opt.set_learning_rate(lr);
        let picks: Vec<usize> = demo_sampler
            .draw(&mut rng, demo_n)
            .into_iter()
            .map(|s| {
                let draws = &demo_draws[s];
                match draws.len() {
                    1 => draws[0],
                    n => draws[(rng.next_u64() % n as u64) as usize],
                }
            })
            .collect();
        let demo_batch = DemoBatch {
            hidden: Tensor::from_vec(
                gather(&demos.hidden, rows_z, &picks),
                (picks.len(), h, d),
                device,
            )?,
            target: Tensor::from_vec(
                gather(&demos.target, h * a, &picks),
                (picks.len(), h, a),
                device,
            )?,
        };
        let plus = if use_plus {
            let picks: Vec<usize> = plus_sampler
                .draw(&mut rng, plus_n)
                .into_iter()
                .map(|j| prep.plus[j])
                .collect();
            Some(Tensor::from_vec(
                gather(&rollouts.hidden, rows_z, &picks),
                (picks.len(), h, d),
                device,
            )?)
        } else {
            None
        };
        let minus = if use_minus {
            let js = minus_sampler.draw(&mut rng, minus_n);
            let picks: Vec<usize> = js.iter().map(|&j| prep.minus[j]).collect();
            Some(MinusBatch {
                hidden: Tensor::from_vec(
                    gather(&rollouts.hidden, rows_z, &picks),
                    (picks.len(), h, d),
                    device,
                )?,
                prototypes: Tensor::from_vec(
                    gather(&prep.prototypes, d, &js),
                    (js.len(), d),
                    device,
                )?,
            })
        } else {
            None
        };
        let loss = loss::objective(
            &model,
            Some(&demo_batch),
            plus.as_ref(),
            minus.as_ref(),
            &weights,
            schedule,
        )?;
        if !loss.values.total.is_finite() {
            return Err(TrainError::Diverged {
                step,
                values: loss.values,
            });
        }
        let mut grads = loss.total.backward()?;
        let grad_norm = clip_grad_norm(&model, &mut grads, config.grad_clip)?;
        opt.step(&grads)?;
        let row = LogRow {
            step,
            values: loss.values,
            demo_temperature: schedule.demo_temperature,
            demo_null_target: schedule.demo_null_target,
            grad_norm,
            lr,
        };
        if step % config.log_every.max(1) == 0 || step + 1 == config.steps {
            if let Some(csv) = csv.as_mut() {
                csv.write(&row)?;
            }
            log.push(row);
        }
        if let Some(dir) = out {
            if config.checkpoint_every > 0 && (step + 1) % config.checkpoint_every == 0 {
                model.save(&dir.join(format!("checkpoints/step_{:06}.safetensors", step + 1)))?;
            }
        }
    }
    if let Some(dir) = out {
        model.save(&dir.join("reb.safetensors"))?;
        crate::plot::loss_curves(&log, &dir.join("loss.svg"))
            .map_err(|e| TrainError::Inputs(format!("loss.svg: {e}")))?;
    }
    Ok(TrainOutcome {
        model,
        log,
        branch_batch,
    })
}

/// Scales every gradient by `min(1, clip / ||g||)` (global l2 norm over all variables);
/// returns the norm before clipping.
pub fn clip_grad_norm(
    model: &TrainableReb,
    grads: &mut candle_core::backprop::GradStore,
    clip: f64,
) -> Result<f64, TrainError> {
    let vars = model.vars();
    let mut sq = 0f64;
    for v in &vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    let norm = sq.sqrt();
    if clip > 0.0 && norm > clip {
        let scale = clip / norm;
        for v in &vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let scaled = (g * scale)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

struct CsvLog {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl CsvLog {
    fn create(path: &Path) -> Result<Self, TrainError> {
        let file = std::fs::File::create(path).map_err(|source| TrainError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut log = Self {
            file: std::io::BufWriter::new(file),
            path: path.to_path_buf(),
        };
        log.line("step,total,expert,router_demo,preserve,redirect,trust,demo_temperature,demo_null_target,grad_norm,lr")?;
        Ok(log)
    }

    fn write(&mut self, r: &LogRow) -> Result<(), TrainError> {
        let v = r.values;
        self.line(&format!(
            "{},{},{},{},{},{},{},{},{},{},{}",
            r.step,
            v.total,
            v.expert,
            v.router_demo,
            v.preserve,
            v.redirect,
            v.trust,
            r.demo_temperature,
            r.demo_null_target as u8,
            r.grad_norm,
            r.lr
        ))
    }

    fn line(&mut self, text: &str) -> Result<(), TrainError> {
        writeln!(self.file, "{text}")
            .and_then(|_| self.file.flush())
            .map_err(|source| TrainError::Io {
                path: self.path.clone(),
                source,
            })
    }
}

fn create_dir(path: &Path) -> Result<(), TrainError> {
    std::fs::create_dir_all(path).map_err(|source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    std::fs::write(path, bytes).map_err(|source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    })
}
