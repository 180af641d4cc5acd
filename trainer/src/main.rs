//! `failpatch-trainer`: REB training and its analysis tools. `failpatch train ...`,
//! `failpatch synth ...` etc. run this binary (the runtime's CLI forwards them).

use candle_core::Device;
use clap::{Args, Parser, Subcommand, ValueEnum};
use failpatch_trainer::data::{DemoSet, FrozenProjection, Labels, RolloutSet};
use failpatch_trainer::eval::{self, EvalReport};
use failpatch_trainer::loss::LossWeights;
use failpatch_trainer::prep;
use failpatch_trainer::sim::SimConfig;
use failpatch_trainer::synth::{self, SynthConfig, SynthWorld};
use failpatch_trainer::train::{self, BatchSplit, LrSchedule, Objective, TrainConfig, TrainData};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "failpatch",
    about = "FailPatch REB training (failpatch-trainer)",
    version
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a REB from cached demonstrations, rollouts and labels.
    Train(TrainArgs),
    /// Measure a trained REB through the runtime's patcher.
    Evaluate(EvalArgs),
    /// Write the synthetic benchmark (planted failure region and correction).
    Synth(SynthArgs),
    /// Closed-loop synthetic benchmark: generate, train every ablation, success rate over seeded episodes (and held-out metrics).
    SynthBench(SynthBenchArgs),
    /// Run the frozen policy over raw episodes once and store the hidden states.
    Cache(CacheArgs),
    /// Training speed on random data at the given shapes (default: the paper's): steps/s and the projected time of a run.
    TrainSpeed(SpeedArgs),
    /// Route traces: per-chunk routing probabilities and prototype distances along episodes (SVG).
    Trace(TraceArgs),
    /// VLM annotation of rollouts: `prepare` contact sheets and prompts, `ingest` the answers into labels.json.
    Annotate {
        #[command(subcommand)]
        command: failpatch_trainer::annotate::AnnotateCommand,
    },
    /// Linear probe: do the frozen features separate H+ from H- chunks? (balanced accuracy, ROC-AUC, shuffled control).
    Probe(failpatch_trainer::probe::ProbeArgs),
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum LrScheduleArg {
    /// Linear warm-up, then half a cosine down to --lr x --lr-end-factor at the last step.
    Cosine,
    /// Linear warm-up, then --lr.
    Constant,
}

impl From<LrScheduleArg> for LrSchedule {
    fn from(s: LrScheduleArg) -> Self {
        match s {
            LrScheduleArg::Cosine => LrSchedule::Cosine,
            LrScheduleArg::Constant => LrSchedule::Constant,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ObjectiveArg {
    /// L_expert + L_router_demo.
    DemoOnly,
    /// Demo + Preserve.
    Preserve,
    /// Demo + Redirect.
    Redirect,
    /// Demo + Trust.
    Trust,
    /// Demo + Preserve + Redirect.
    PreserveRedirect,
    /// Demo + Preserve + Redirect + Trust.
    Full,
}

impl From<ObjectiveArg> for Objective {
    fn from(o: ObjectiveArg) -> Self {
        match o {
            ObjectiveArg::DemoOnly => Objective::DemoOnly,
            ObjectiveArg::Preserve => Objective::Preserve,
            ObjectiveArg::Redirect => Objective::Redirect,
            ObjectiveArg::Trust => Objective::Trust,
            ObjectiveArg::PreserveRedirect => Objective::PreserveRedirect,
            ObjectiveArg::Full => Objective::Full,
        }
    }
}

/// Every hyperparameter of the defaults table (the paper's: 30k steps, 5k warm-up, global
/// batch 32, peak learning rate 2.5e-5, weight decay 1e-10, grad-norm clip 1.0, seed 42),
/// plus the learning-rate schedule's shape, which the paper does not give.
#[derive(Args, Clone)]
struct Hyper {
    /// K, residual experts.
    #[arg(long, default_value_t = 8)]
    experts: usize,
    /// d_e, expert bottleneck width.
    #[arg(long, default_value_t = 704)]
    expert_dim: usize,
    /// Optimiser steps (the paper: 30k).
    #[arg(long, default_value_t = 30_000)]
    steps: usize,
    /// Warm-up: steps at the start in which the demo router target leaves the Null route
    /// out (responsibility spread over the experts). Preserve (with -log p_0), Redirect (with
    /// its Null target) and Trust are on from step 0. The paper: the first 5k of 30k.
    #[arg(long, visible_alias = "null-off-steps", default_value_t = 5_000)]
    demo_null_off_steps: usize,
    /// Global batch: chunks per step over the three branches, shared as --batch-split says
    /// (default 16 demo + 8 H+ for Preserve + 8 H- for Redirect and Trust). The paper: 32.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Shares of the global batch, DEMO:PLUS:MINUS (H- chunks serve Redirect and Trust
    /// both). 2:1:1 because the demo branch carries the two unit-weight terms and the only
    /// action supervision, Preserve and Redirect weigh 0.2 each. A branch that is off (its
    /// weight 0, or no chunks) gives its share to the others.
    #[arg(long, default_value = "2:1:1")]
    batch_split: BatchSplit,
    /// Peak AdamW learning rate (the paper: 2.5e-5).
    #[arg(long, default_value = "2.5e-5")]
    lr: f64,
    /// Learning-rate shape (not in the paper): a linear warm-up of --lr-warmup-steps from
    /// lr/(W+1) to lr, then cosine decay (openpi's pi0.5 recipe) or constant.
    #[arg(long, value_enum, default_value = "cosine")]
    lr_schedule: LrScheduleArg,
    /// Steps of linear learning-rate warm-up (0: none).
    #[arg(long, default_value_t = 1_000)]
    lr_warmup_steps: usize,
    /// Final learning rate of the cosine schedule as a fraction of --lr (0.1: 2.5e-5 -> 2.5e-6).
    #[arg(long, default_value_t = 0.1)]
    lr_end_factor: f64,
    /// AdamW weight decay (the paper: 1e-10).
    #[arg(long, default_value = "1e-10")]
    weight_decay: f64,
    /// Global grad-norm clip, 0: off (the paper: 1.0).
    #[arg(long, default_value = "1.0")]
    grad_clip: f64,
    /// T_d at the first step.
    #[arg(long, default_value_t = 1.0)]
    td_start: f64,
    /// T_d at the last step.
    #[arg(long, default_value_t = 0.2)]
    td_end: f64,
    /// K_nn, neighbours of the success prototype.
    #[arg(long, default_value_t = 20)]
    knn: usize,
    /// lambda_rd.
    #[arg(long, default_value_t = 1.0)]
    lambda_rd: f64,
    /// lambda_P (Preserve).
    #[arg(long, default_value_t = 0.2)]
    lambda_p: f64,
    /// lambda_R (Redirect).
    #[arg(long, default_value_t = 0.2)]
    lambda_r: f64,
    /// lambda_T (Trust).
    #[arg(long, default_value_t = 0.05)]
    lambda_t: f64,
    /// lambda_u (residual size in the Redirect utility).
    #[arg(long, default_value_t = 0.01)]
    lambda_u: f64,
    /// T, temperature of the Redirect target.
    #[arg(long, default_value_t = 0.2)]
    temperature: f64,
    /// m, Null threshold of the Redirect utility.
    #[arg(long, default_value_t = 0.1)]
    null_margin: f64,
    /// lambda_r, weight of the Redirect margin term.
    #[arg(long, default_value_t = 0.01)]
    lambda_margin: f64,
    /// m_r, margin of the Redirect distance gain.
    #[arg(long, default_value_t = 0.1)]
    gain_margin: f64,
    /// Floor of the probabilities whose logs are taken.
    #[arg(long, default_value_t = 1e-6)]
    prob_floor: f64,
    /// Which terms are on (the ablation ladder). The other ablations are flags: a
    /// parameter-matched single expert is `--experts 1 --expert-dim 5632` (8 x 704),
    /// no-Null is `--no-null`, manual-onset labels are `--labels manual.json`.
    #[arg(long, value_enum, default_value = "full")]
    objective: ObjectiveArg,
    /// No Null route, in training and at inference (the saved Null bias is -1e4, so the
    /// runtime's Top-1 never picks it).
    #[arg(long)]
    no_null: bool,
    /// Seed of the initial weights and the sampling (the paper: 42).
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// Checkpoint period in steps (0: none).
    #[arg(long, default_value_t = 5_000)]
    checkpoint_every: usize,
    /// Loss-log period in steps.
    #[arg(long, default_value_t = 50)]
    log_every: usize,
}

impl Hyper {
    fn config(&self) -> TrainConfig {
        TrainConfig {
            experts: self.experts,
            expert_dim: self.expert_dim,
            steps: self.steps,
            demo_null_off_steps: self.demo_null_off_steps,
            batch: self.batch,
            batch_split: self.batch_split,
            lr: self.lr,
            lr_schedule: self.lr_schedule.into(),
            lr_warmup_steps: self.lr_warmup_steps,
            lr_end_factor: self.lr_end_factor,
            weight_decay: self.weight_decay,
            grad_clip: self.grad_clip,
            demo_temperature_start: self.td_start,
            demo_temperature_end: self.td_end,
            knn: self.knn,
            weights: LossWeights {
                lambda_rd: self.lambda_rd,
                lambda_p: self.lambda_p,
                lambda_r: self.lambda_r,
                lambda_t: self.lambda_t,
                lambda_u: self.lambda_u,
                temperature: self.temperature,
                null_margin: self.null_margin,
                lambda_margin: self.lambda_margin,
                gain_margin: self.gain_margin,
                prob_floor: self.prob_floor,
            },
            objective: self.objective.into(),
            null_route: !self.no_null,
            seed: self.seed,
            checkpoint_every: self.checkpoint_every,
            log_every: self.log_every,
        }
    }
}

/// The cached data files.
#[derive(Args, Clone)]
struct DataArgs {
    /// Cached demonstrations (failpatch-demos).
    #[arg(long)]
    demos: PathBuf,
    /// Cached rollouts (failpatch-rollouts).
    #[arg(long)]
    rollouts: PathBuf,
    /// labels.json (failpatch-labels).
    #[arg(long)]
    labels: PathBuf,
    /// The frozen projection (action_proj.weight / action_proj.bias), e.g. the policy's action_proj.safetensors.
    #[arg(long)]
    action_proj: PathBuf,
}

#[derive(Args)]
struct TrainArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Output directory (reb.safetensors, checkpoints/, loss.csv, loss.svg, config.json).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    hyper: Hyper,
    /// Train on the first CUDA GPU (needs the `cuda` build feature).
    #[arg(long)]
    cuda: bool,
}

#[derive(Args)]
struct EvalArgs {
    /// The trained REB.
    #[arg(long)]
    reb: PathBuf,
    #[command(flatten)]
    data: DataArgs,
    /// K_nn of the prototypes.
    #[arg(long, default_value_t = 20)]
    knn: usize,
    /// Also write the report as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Args, Clone)]
struct SynthArgs {
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Tasks.
    #[arg(long, default_value_t = 2)]
    tasks: usize,
    /// d.
    #[arg(long, default_value_t = 16)]
    hidden_dim: usize,
    /// H.
    #[arg(long, default_value_t = 4)]
    horizon: usize,
    /// A.
    #[arg(long, default_value_t = 4)]
    action_dim: usize,
    /// Demonstration chunks per task.
    #[arg(long, default_value_t = 96)]
    demos_per_task: usize,
    /// Rollouts per task.
    #[arg(long, default_value_t = 24)]
    rollouts_per_task: usize,
    /// Chunks per rollout.
    #[arg(long, default_value_t = 8)]
    chunks_per_rollout: usize,
    /// α, the planted failure shift.
    #[arg(long, default_value_t = 3.0)]
    shift: f32,
    /// Seed of the world.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl SynthArgs {
    fn config(&self) -> SynthConfig {
        SynthConfig {
            tasks: self.tasks,
            hidden_dim: self.hidden_dim,
            horizon: self.horizon,
            action_dim: self.action_dim,
            demos_per_task: self.demos_per_task,
            rollouts_per_task: self.rollouts_per_task,
            chunks_per_rollout: self.chunks_per_rollout,
            shift: self.shift,
            seed: self.seed,
            ..SynthConfig::default()
        }
    }
}

/// The closed-loop world of `synth-bench` (see `failpatch_trainer::sim`).
#[derive(Args, Clone)]
struct SimArgs {
    /// Output directory (the data, one run directory per ablation, synth_bench.json).
    #[arg(long)]
    out: PathBuf,
    /// Tasks.
    #[arg(long, default_value_t = 2)]
    tasks: usize,
    /// d.
    #[arg(long, default_value_t = 16)]
    hidden_dim: usize,
    /// H.
    #[arg(long, default_value_t = 4)]
    horizon: usize,
    /// A (also the width of the state).
    #[arg(long, default_value_t = 4)]
    action_dim: usize,
    /// Demonstration episodes per task.
    #[arg(long, default_value_t = 24)]
    demos_per_task: usize,
    /// Fraction of demonstration episodes that pass through the failure region (near 0:
    /// demonstrations rarely show the failure states).
    #[arg(long, default_value_t = 0.05)]
    demo_failure_fraction: f64,
    /// Deployment rollouts of the frozen policy per task (the H+ / H- data).
    #[arg(long, default_value_t = 32)]
    rollouts_per_task: usize,
    /// Chunks per episode.
    #[arg(long, default_value_t = 12)]
    chunks_per_rollout: usize,
    /// α, the action-relevant failure shift.
    #[arg(long, default_value_t = 1.0)]
    shift: f32,
    /// β, the visible symptom of a commitment (invisible to the actions).
    #[arg(long, default_value_t = 1.0)]
    symptom: f32,
    /// Largest onset error of the annotator labels, in chunks (manual-onset trains on exact onsets).
    #[arg(long, default_value_t = 1)]
    onset_jitter: usize,
    /// Seed of the world and its data.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl SimArgs {
    fn config(&self) -> SimConfig {
        SimConfig {
            tasks: self.tasks,
            hidden_dim: self.hidden_dim,
            horizon: self.horizon,
            action_dim: self.action_dim,
            demo_episodes_per_task: self.demos_per_task,
            demo_failure_fraction: self.demo_failure_fraction,
            rollouts_per_task: self.rollouts_per_task,
            chunks: self.chunks_per_rollout,
            shift: self.shift,
            symptom: self.symptom,
            onset_jitter: self.onset_jitter,
            seed: self.seed,
            ..SimConfig::default()
        }
    }
}

#[derive(Args)]
struct SynthBenchArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// Which ablation to train ("all": every one in turn): demo-only, preserve, redirect,
    /// trust, preserve-redirect, full, single-expert (one expert of K x d_e), no-null,
    /// manual-onset (exact onsets instead of the annotator's).
    #[arg(long, default_value = "all")]
    ablation: String,
    /// Closed-loop episodes per policy (the same seeded episodes for each).
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed of the closed-loop episodes.
    #[arg(long, default_value_t = 1)]
    episode_seed: u64,
    /// Optimiser steps per ablation.
    #[arg(long, default_value_t = 1500)]
    steps: usize,
    /// Warm-up steps with Null left out of the demo router target (1/6 of the run, as 5k of 30k).
    #[arg(long, visible_alias = "null-off-steps", default_value_t = 250)]
    demo_null_off_steps: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 3e-3)]
    lr: f64,
    /// Learning-rate shape (as `train --lr-schedule`).
    #[arg(long, value_enum, default_value = "cosine")]
    lr_schedule: LrScheduleArg,
    /// Learning-rate warm-up steps (1/30 of the run, as 1k of 30k).
    #[arg(long, default_value_t = 50)]
    lr_warmup_steps: usize,
    /// K.
    #[arg(long, default_value_t = 8)]
    experts: usize,
    /// d_e (single-expert uses K x d_e).
    #[arg(long, default_value_t = 32)]
    expert_dim: usize,
    /// Training seed.
    #[arg(long, default_value_t = 0)]
    train_seed: u64,
}

/// The ablations of `synth-bench`, in order.
const ABLATIONS: [&str; 9] = [
    "demo-only",
    "preserve",
    "redirect",
    "trust",
    "preserve-redirect",
    "full",
    "single-expert",
    "no-null",
    "manual-onset",
];

#[derive(Args)]
struct SpeedArgs {
    /// d.
    #[arg(long, default_value_t = 1024)]
    hidden_dim: usize,
    /// d_e.
    #[arg(long, default_value_t = 704)]
    expert_dim: usize,
    /// K.
    #[arg(long, default_value_t = 8)]
    experts: usize,
    /// H.
    #[arg(long, default_value_t = 50)]
    horizon: usize,
    /// A.
    #[arg(long, default_value_t = 32)]
    action_dim: usize,
    /// Global batch (split 2:1:1).
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Timed steps (after one untimed step).
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Steps of the run to project (the paper: 30k).
    #[arg(long, default_value_t = 30_000)]
    run_steps: usize,
    /// Train on the first CUDA GPU (needs the `cuda` build feature).
    #[arg(long)]
    cuda: bool,
}

fn train_speed(args: &SpeedArgs) -> CliResult {
    use failpatch::reb::Rng;
    let device = if args.cuda {
        Device::new_cuda(0)?
    } else {
        Device::Cpu
    };
    let (h, d, a) = (args.horizon, args.hidden_dim, args.action_dim);
    let mut rng = Rng::new(5);
    let mut normals = |n: usize, std: f32| (0..n).map(|_| std * rng.normal()).collect::<Vec<f32>>();
    let demos_n = 64;
    let demos = DemoSet {
        horizon: h,
        hidden_dim: d,
        action_dim: a,
        hidden: normals(demos_n * h * d, 1.0),
        target: normals(demos_n * h * a, 1.0),
        task: vec![0; demos_n],
        source_chunk: (0..demos_n).collect(),
        flow_time: Vec::new(),
    };
    let (rollouts_n, chunks) = (16, 4);
    let rollouts = RolloutSet {
        horizon: h,
        hidden_dim: d,
        hidden: normals(rollouts_n * chunks * h * d, 1.0),
        chunk_rollout: (0..rollouts_n * chunks).map(|i| i / chunks).collect(),
        chunk_index: (0..rollouts_n * chunks).map(|i| i % chunks).collect(),
        rollout_task: vec![0; rollouts_n],
        rollout_success: (0..rollouts_n).map(|r| r % 2 == 0).collect(),
    };
    let labels = Labels::new(
        (0..rollouts_n)
            .map(|r| failpatch_trainer::data::RolloutLabel {
                rollout: r,
                success: r % 2 == 0,
                reliable_success: (r % 2 == 0).then_some(true),
                failure_onset_chunk: (r % 2 == 1).then_some(1),
                confidence: 1.0,
                failure_type: String::new(),
                notes: String::new(),
            })
            .collect(),
    );
    let projection = FrozenProjection {
        action_dim: a,
        hidden_dim: d,
        weight: normals(a * d, 1.0 / (d as f32).sqrt()),
        bias: vec![0.0; a],
    };
    let prepared = prep::prepare(&rollouts, &labels, 20)?;
    let data = TrainData {
        demos: &demos,
        rollouts: &rollouts,
        prepared: &prepared,
        projection: &projection,
    };
    let config = |steps: usize| TrainConfig {
        experts: args.experts,
        expert_dim: args.expert_dim,
        steps,
        batch: args.batch,
        demo_null_off_steps: 0,
        checkpoint_every: 0,
        log_every: 1_000_000,
        ..TrainConfig::default()
    };
    // One untimed step (allocation, kernel selection), then the timed ones.
    train::train(&data, &config(1), &device, None)?;
    let started = std::time::Instant::now();
    train::train(&data, &config(args.steps + 1), &device, None)?;
    let total = started.elapsed().as_secs_f64();
    // The second run includes one step's worth of set-up again: subtract the first.
    let started = std::time::Instant::now();
    train::train(&data, &config(1), &device, None)?;
    let one = started.elapsed().as_secs_f64();
    let per_step = ((total - one) / args.steps as f64).max(1e-9);
    println!(
        "train speed: d {d}, d_e {}, K {}, H {h}, A {a}, batch {} on {}: {:.3} s/step, {:.3} steps/s; {} steps: {:.1} h",
        args.expert_dim,
        args.experts,
        args.batch,
        if args.cuda { "cuda:0" } else { "CPU" },
        per_step,
        1.0 / per_step,
        args.run_steps,
        per_step * args.run_steps as f64 / 3600.0
    );
    Ok(())
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum EpisodeKindArg {
    Demos,
    Rollouts,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum BackendArg {
    Tract,
    Ort,
}

#[derive(Args)]
struct CacheArgs {
    /// The policy directory (contract 2).
    #[arg(long)]
    policy: PathBuf,
    /// What the episodes are.
    #[arg(long, value_enum)]
    kind: EpisodeKindArg,
    /// Raw episode files (see `failpatch_trainer::cache`), in rollout order.
    #[arg(long, num_args = 1.., required = true)]
    episodes: Vec<PathBuf>,
    /// Output file (failpatch-demos or failpatch-rollouts).
    #[arg(long)]
    out: PathBuf,
    /// Rollouts: the denoising step whose hidden states are cached.
    #[arg(long, default_value_t = 0)]
    step: usize,
    /// Engine.
    #[arg(long, value_enum, default_value = "tract")]
    backend: BackendArg,
    /// Seed of the noise and flow times.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Demonstrations: (t, noise) draws cached per chunk; training draws one of them afresh
    /// at every step (about 200 KB per draw at H 50, d 1024).
    #[arg(long, default_value_t = failpatch_trainer::cache::DEFAULT_DRAWS)]
    draws: usize,
    /// Demonstrations: flow times from pi0.5's training distribution
    /// (0.999 Beta(1.5, 1) + 0.001) or from the N inference grid points.
    #[arg(long, value_enum, default_value = "beta")]
    flow_time: FlowTimeArg,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum FlowTimeArg {
    /// t = 0.999 Beta(1.5, 1) + 0.001 (openpi / LeRobot pi0.5 training).
    Beta,
    /// t = 1 - i/N, i uniform in 0..N.
    Grid,
}

#[derive(Args)]
struct TraceArgs {
    /// The trained REB.
    #[arg(long)]
    reb: PathBuf,
    /// Cached rollouts.
    #[arg(long)]
    rollouts: PathBuf,
    /// labels.json.
    #[arg(long)]
    labels: PathBuf,
    /// Output directory (one SVG per rollout, plus trace.json).
    #[arg(long)]
    out: PathBuf,
    /// Rollouts to trace (default: every failed rollout and the first reliable success).
    #[arg(long, num_args = 1..)]
    rollout: Vec<usize>,
    /// K_nn of the prototypes.
    #[arg(long, default_value_t = 20)]
    knn: usize,
}

fn cache(args: &CacheArgs) -> CliResult {
    use failpatch_trainer::cache::{self, CacheOptions, Cached, EpisodeKind};
    let options = CacheOptions {
        kind: match args.kind {
            EpisodeKindArg::Demos => EpisodeKind::Demos,
            EpisodeKindArg::Rollouts => EpisodeKind::Rollouts,
        },
        step: args.step,
        seed: args.seed,
        draws: args.draws,
        flow_time: match args.flow_time {
            FlowTimeArg::Beta => cache::FlowTime::Beta,
            FlowTimeArg::Grid => cache::FlowTime::Grid,
        },
        progress: true,
    };
    let backend = match args.backend {
        BackendArg::Tract => failpatch::backend::BackendKind::Tract,
        BackendArg::Ort => failpatch::backend::BackendKind::Ort,
    };
    match cache::cache(&args.policy, backend, &args.episodes, &options)? {
        Cached::Demos(set) => set.save(&args.out)?,
        Cached::Rollouts(set) => set.save(&args.out)?,
    }
    println!("{}", args.out.display());
    Ok(())
}

fn trace(args: &TraceArgs) -> CliResult {
    use failpatch_trainer::plot::{self, RouteTrace};
    let rollouts = RolloutSet::load(&args.rollouts)?;
    let labels = Labels::load(&args.labels)?;
    let prepared = prep::prepare(&rollouts, &labels, args.knn)?;
    let d = rollouts.hidden_dim;
    let mut evaluator = eval::Evaluator::new(&args.reb, rollouts.horizon)?;
    let chosen: Vec<usize> = if args.rollout.is_empty() {
        let failed = labels
            .rollouts
            .iter()
            .filter(|l| !l.success)
            .map(|l| l.rollout);
        let reliable = labels
            .rollouts
            .iter()
            .find(|l| l.is_reliable())
            .map(|l| l.rollout);
        failed.chain(reliable).collect()
    } else {
        args.rollout.clone()
    };
    std::fs::create_dir_all(&args.out)?;
    let mut summary = Vec::new();
    for r in chosen {
        let label = labels.rollouts.get(r).ok_or_else(|| {
            format!(
                "--rollout {r}: there are {} rollouts",
                labels.rollouts.len()
            )
        })?;
        let task = rollouts.rollout_task[r];
        let pool = prepared.pools.get(&task).map_or(&[][..], Vec::as_slice);
        let (mut probs, mut before, mut after, mut routes) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for i in (0..rollouts.num_chunks()).filter(|&i| rollouts.chunk_rollout[i] == r) {
            let chunk = rollouts.chunk(i);
            let feature = prep::feature(chunk, d);
            let proto = prep::prototype(&feature, pool, d, args.knn);
            let p = evaluator.patch(chunk)?;
            let patched = prep::feature(p.hidden, d);
            before.push(
                proto
                    .as_ref()
                    .map_or(f32::NAN, |s| prep::distance(&feature, s)),
            );
            after.push(
                proto
                    .as_ref()
                    .map_or(f32::NAN, |s| prep::distance(&patched, s)),
            );
            routes.push(p.route);
            probs.push(p.probs.clone());
        }
        let title = format!(
            "rollout {r}, task {task}, {}",
            match label.failure_onset_chunk {
                Some(c) => format!("failed, onset chunk {c}"),
                None if label.is_reliable() => "reliable success".to_string(),
                None if !label.success => "failed, onset not labelled".to_string(),
                None => "success (not reliable)".to_string(),
            }
        );
        let path = args.out.join(format!("rollout_{r:04}.svg"));
        plot::route_trace(
            &RouteTrace {
                title,
                probs: &probs,
                distance_before: &before,
                distance_after: &after,
                onset: label.failure_onset_chunk,
            },
            &path,
        )?;
        summary.push(serde_json::json!({
            "rollout": r, "task": task, "onset": label.failure_onset_chunk, "routes": routes,
            "probs": probs, "distance_before": before, "distance_after": after,
            "svg": path.display().to_string(),
        }));
        println!("{}", path.display());
    }
    write_json(
        &args.out.join("trace.json"),
        &serde_json::Value::Array(summary),
    )
}

fn main() -> ExitCode {
    match run(Cli::parse().command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

type CliResult = Result<(), Box<dyn std::error::Error>>;

struct Loaded {
    demos: DemoSet,
    rollouts: RolloutSet,
    labels: Labels,
    projection: FrozenProjection,
}

fn load(data: &DataArgs) -> Result<Loaded, Box<dyn std::error::Error>> {
    Ok(Loaded {
        demos: DemoSet::load(&data.demos)?,
        rollouts: RolloutSet::load(&data.rollouts)?,
        labels: Labels::load(&data.labels)?,
        projection: FrozenProjection::load(&data.action_proj)?,
    })
}

fn run(command: Command) -> CliResult {
    match command {
        Command::Train(args) => {
            let device = if args.cuda {
                Device::new_cuda(0)?
            } else {
                Device::Cpu
            };
            let config = args.hyper.config();
            if config.lr_warmup_steps >= config.steps {
                eprintln!(
                    "warning: the learning-rate warm-up ({} steps) does not end within --steps {}; the peak --lr {} is never reached",
                    config.lr_warmup_steps, config.steps, config.lr
                );
            }
            let data = load(&args.data)?;
            let prepared = prep::prepare(&data.rollouts, &data.labels, config.knn)?;
            eprintln!(
                "prepared: {} H+ chunks, {} H- chunks ({} without a prototype), {} unreliable, {} failed rollouts without an onset (left out)",
                prepared.plus.len(),
                prepared.minus.len(),
                prepared.minus_without_prototype,
                prepared.unreliable,
                prepared.failures_without_onset
            );
            let outcome = train::train(
                &TrainData {
                    demos: &data.demos,
                    rollouts: &data.rollouts,
                    prepared: &prepared,
                    projection: &data.projection,
                },
                &config,
                &device,
                Some(&args.out),
            )?;
            let [demo_n, plus_n, minus_n] = outcome.branch_batch;
            eprintln!(
                "batch per step: {demo_n} demo + {plus_n} H+ + {minus_n} H- chunks (global {})",
                config.batch
            );
            if let Some(last) = outcome.log.last() {
                eprintln!("step {}: {:?}", last.step, last.values);
            }
            println!("{}", args.out.join("reb.safetensors").display());
            Ok(())
        }
        Command::Evaluate(args) => {
            let data = load(&args.data)?;
            let prepared = prep::prepare(&data.rollouts, &data.labels, args.knn)?;
            let groups = synth::load_failure_region(&args.data.demos).ok();
            let report = eval::evaluate(
                &args.reb,
                &data.projection,
                &data.demos,
                &data.rollouts,
                &prepared,
                groups.as_deref(),
            )?;
            print_report("evaluate", &report);
            if let Some(path) = args.json {
                write_json(&path, &serde_json::to_value(&report)?)?;
            }
            Ok(())
        }
        Command::Synth(args) => {
            SynthWorld::new(args.config()).write(&args.out)?;
            println!("{}", args.out.display());
            Ok(())
        }
        Command::SynthBench(args) => synth_bench(&args),
        Command::Cache(args) => cache(&args),
        Command::TrainSpeed(args) => train_speed(&args),
        Command::Trace(args) => trace(&args),
        Command::Annotate { command } => failpatch_trainer::annotate::run(command),
        Command::Probe(args) => failpatch_trainer::probe::run(&args),
    }
}

fn print_report(name: &str, r: &EvalReport) {
    println!(
        "{name}: H+ intervention {:.3} ({} chunks) | H- expert rate {:.3} ({} chunks), prototype distance {:.4} -> {:.4} | demo action error {:.4} -> {:.4}",
        r.plus_intervention_rate,
        r.plus_chunks,
        r.minus_expert_rate,
        r.minus_chunks,
        r.minus_distance_base,
        r.minus_distance_patched,
        r.demos.error_base,
        r.demos.error_patched
    );
    if let (Some(f), Some(n)) = (r.demos_failure_region, r.demos_nominal) {
        println!(
            "{name}: failure-region demos: expert rate {:.3}, action error {:.4} -> {:.4} | nominal demos: expert rate {:.3}, action error {:.4} -> {:.4}",
            f.expert_rate, f.error_base, f.error_patched, n.expert_rate, n.error_base, n.error_patched
        );
    }
}

fn write_json(path: &Path, value: &serde_json::Value) -> CliResult {
    std::fs::write(path, serde_json::to_string_pretty(value)?)
        .map_err(|e| format!("{}: {e}", path.display()).into())
}

fn synth_bench(args: &SynthBenchArgs) -> CliResult {
    use failpatch_trainer::sim::{self, ClosedLoopReport};
    let chosen: Vec<&str> = match args.ablation.as_str() {
        "all" => ABLATIONS.to_vec(),
        name => vec![*ABLATIONS.iter().find(|a| **a == name).ok_or_else(|| {
            format!(
                "--ablation {name}: expected one of {} or all",
                ABLATIONS.join(", ")
            )
        })?],
    };
    let sim_config = args.sim.config();
    if sim_config.action_dim > sim_config.hidden_dim || sim_config.chunks < 2 {
        return Err(format!(
            "the closed-loop world needs --action-dim <= --hidden-dim (the state enters the hidden states through W_v's pseudo-inverse) and at least 2 chunks; got A = {}, d = {}, {} chunks",
            sim_config.action_dim, sim_config.hidden_dim, sim_config.chunks
        )
        .into());
    }
    let world = sim::SimWorld::new(sim_config);
    world.write(&args.sim.out)?;
    let (train_split, test_split) = (world.data(0), world.data(1));
    let base_config = TrainConfig {
        experts: args.experts,
        expert_dim: args.expert_dim,
        steps: args.steps,
        demo_null_off_steps: args.demo_null_off_steps,
        lr: args.lr,
        lr_schedule: args.lr_schedule.into(),
        lr_warmup_steps: args.lr_warmup_steps,
        seed: args.train_seed,
        checkpoint_every: 0,
        log_every: 10,
        ..TrainConfig::default()
    };
    let knn = base_config.knn;
    let annotated = prep::prepare(&train_split.rollouts, &train_split.annotator_labels, knn)?;
    let manual = prep::prepare(&train_split.rollouts, &train_split.labels, knn)?;
    let test_prepared = prep::prepare(&test_split.rollouts, &test_split.labels, knn)?;
    let region_demos = train_split
        .demo_failure_region
        .iter()
        .filter(|&&b| b)
        .count();
    eprintln!(
        "training data: {} demo chunks ({region_demos} in the failure region), {} rollouts ({} failed), {} H+ / {} H- chunks (annotator labels)",
        train_split.demos.len(),
        train_split.rollouts.num_rollouts(),
        train_split.rollouts.rollout_success.iter().filter(|&&s| !s).count(),
        annotated.plus.len(),
        annotated.minus.len()
    );
    let base = sim::evaluate_closed_loop(&world, None, args.episodes, args.episode_seed)?;
    let mut results = serde_json::Map::new();
    results.insert("base".into(), serde_json::to_value(&base)?);
    let mut table: Vec<(String, ClosedLoopReport)> = vec![("base".into(), base)];
    for name in chosen {
        let dir = args.sim.out.join(format!("run-{name}"));
        let mut config = base_config.clone();
        let mut prepared = &annotated;
        match name {
            "single-expert" => {
                config.experts = 1;
                config.expert_dim = args.experts * args.expert_dim;
            }
            "no-null" => config.null_route = false,
            "manual-onset" => prepared = &manual,
            objective => {
                config.objective =
                    Objective::from_name(objective).expect("ABLATIONS names an objective here")
            }
        }
        train::train(
            &TrainData {
                demos: &train_split.demos,
                rollouts: &train_split.rollouts,
                prepared,
                projection: &world.projection,
            },
            &config,
            &Device::Cpu,
            Some(&dir),
        )?;
        let reb = dir.join("reb.safetensors");
        let report = eval::evaluate(
            &reb,
            &world.projection,
            &test_split.demos,
            &test_split.rollouts,
            &test_prepared,
            Some(&test_split.demo_failure_region),
        )?;
        print_report(name, &report);
        let closed =
            sim::evaluate_closed_loop(&world, Some(&reb), args.episodes, args.episode_seed)?;
        let mut value = serde_json::to_value(&report)?;
        value["closed_loop"] = serde_json::to_value(&closed)?;
        results.insert(name.to_string(), value);
        table.push((name.to_string(), closed));
    }
    println!(
        "closed loop, {} seeded episodes per policy (same starts and noise for each):",
        args.episodes
    );
    println!(
        "{:<18} {:>8} {:>16} {:>16} {:>14} {:>16}",
        "policy", "success", "committed: ok", "clear: ok", "nominal patch", "committed patch"
    );
    for (name, r) in &table {
        println!(
            "{name:<18} {:>8.2} {:>16} {:>16} {:>14.3} {:>16.3}",
            r.success_rate,
            format!("{}/{}", r.committed_successes, r.committed),
            format!("{}/{}", r.uncommitted_successes, r.uncommitted),
            r.nominal_intervention_rate,
            r.committed_expert_rate
        );
    }
    let path = args.sim.out.join("synth_bench.json");
    write_json(&path, &serde_json::Value::Object(results))?;
    println!("{}", path.display());
    Ok(())
}
