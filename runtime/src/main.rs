//! The `failpatch` command line (contract 0 in DESIGN.md).
//!
//! Exit status 0 on success; on failure one line `failpatch: error: ...` on stderr and
//! status 1 (2 for usage errors, from clap).

use clap::{Parser, Subcommand, ValueEnum};
use failpatch::backend::BackendKind;
use failpatch::latency::LatencySummary;
use failpatch::policy::{Noise, Observation, Policy, PolicyExport};
use failpatch::reb::{InitOptions, WeightDtype};
use failpatch::tensor_file::{self, OutTensor};
use failpatch::{Patcher, PatcherOptions, Reb, RouteMode};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(
    name = "failpatch",
    version,
    about = "FailPatch Residual Expert Bank runtime"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the main job on the embedded default (no files, no network).
    Demo {
        /// Number of chunks to simulate.
        #[arg(long, default_value_t = 20)]
        chunks: usize,
    },
    /// Show what a REB file holds: shapes, dtypes, parameter counts.
    Inspect {
        /// A REB safetensors file.
        file: PathBuf,
    },
    /// Patch one chunk's hidden states with a REB.
    Patch {
        /// The REB (safetensors, failpatch-reb v1).
        #[arg(long)]
        reb: PathBuf,
        /// Input safetensors holding `action_hidden` f32 [H,d] or [1,H,d].
        #[arg(long)]
        hidden: PathBuf,
        /// Output safetensors: `route`, `probs`, `patched_hidden`, `action`.
        #[arg(long)]
        out: PathBuf,
        /// Clamp each row's ||dZ_t|| to this value.
        #[arg(long)]
        max_patch_norm: Option<f32>,
    },
    /// Time the patch on the paper's shapes: p50/p99/p99.9/max and deadline misses.
    Bench {
        /// Which routes to time.
        #[arg(long, value_enum, default_value_t = Scenario::All)]
        scenario: Scenario,
        /// Timed iterations per scenario (after warm-up).
        #[arg(long, default_value_t = 2000)]
        iters: usize,
        /// Warm-up iterations per scenario.
        #[arg(long, default_value_t = 200)]
        warmup: usize,
        /// Deadline per call in microseconds; calls above it are counted as misses.
        #[arg(long, default_value_t = 2000)]
        deadline_us: u64,
        /// Use this REB instead of the embedded default (seeded paper shapes).
        #[arg(long)]
        reb: Option<PathBuf>,
    },
    /// Run the frozen policy for one chunk (optionally patched by a REB).
    Run {
        /// The policy directory (policy.json, step.onnx, ...).
        #[arg(long)]
        policy: PathBuf,
        /// A REB to patch every denoising step with (Top-1); without it the base policy runs.
        #[arg(long)]
        reb: Option<PathBuf>,
        /// Observation tensors by name (safetensors).
        #[arg(long)]
        obs: PathBuf,
        /// `noise` f32 [1,H,A] (safetensors); without it, N(0, I) from --seed.
        #[arg(long)]
        noise: Option<PathBuf>,
        /// Seed of the noise when --noise is not given.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The engine that runs the graphs.
        #[arg(long, value_enum, default_value_t = BackendArg::Tract)]
        backend: BackendArg,
        /// Output safetensors: `actions`, `actions_normalized`, `routes`.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a valid random REB.
    InitReb {
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        /// d: action hidden width.
        #[arg(long, default_value_t = 1024)]
        hidden_dim: usize,
        /// d_e: expert bottleneck width.
        #[arg(long, default_value_t = 704)]
        expert_dim: usize,
        /// K: number of experts (1..=15).
        #[arg(long, default_value_t = 8)]
        experts: usize,
        /// A: action width of action_proj (0 = no action_proj).
        #[arg(long, default_value_t = 32)]
        action_dim: usize,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Zero the down projections: the untrained identity REB.
        #[arg(long)]
        zero_down: bool,
        /// Stored dtype.
        #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
        dtype: DtypeArg,
    },
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Scenario {
    /// The Null route: router plus W_v only.
    PatchNull,
    /// Expert 1 forced: router, one SwiGLU expert on every row, W_v.
    PatchExpert,
    /// Both.
    All,
}

#[derive(Clone, Copy, ValueEnum)]
enum BackendArg {
    Tract,
    Ort,
}

impl BackendArg {
    fn kind(self) -> BackendKind {
        match self {
            BackendArg::Tract => BackendKind::Tract,
            BackendArg::Ort => BackendKind::Ort,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum DtypeArg {
    F32,
    Bf16,
    F16,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo { chunks } => demo(chunks),
        Command::Inspect { file } => inspect(&file),
        Command::Run {
            policy,
            reb,
            obs,
            noise,
            seed,
            backend,
            out,
        } => run(
            &policy,
            reb.as_deref(),
            &obs,
            noise.as_deref(),
            seed,
            backend.kind(),
            &out,
        ),
        Command::Bench {
            scenario,
            iters,
            warmup,
            deadline_us,
            reb,
        } => bench(
            scenario,
            iters,
            warmup,
            Duration::from_micros(deadline_us),
            reb.as_deref(),
        ),
        Command::Patch {
            reb,
            hidden,
            out,
            max_patch_norm,
        } => patch(&reb, &hidden, &out, max_patch_norm),
        Command::InitReb {
            out,
            hidden_dim,
            expert_dim,
            experts,
            action_dim,
            seed,
            zero_down,
            dtype,
        } => InitOptions {
            hidden_dim,
            expert_dim,
            num_experts: experts,
            action_dim,
            seed,
            zero_down,
            dtype: match dtype {
                DtypeArg::F32 => WeightDtype::F32,
                DtypeArg::Bf16 => WeightDtype::BF16,
                DtypeArg::F16 => WeightDtype::F16,
            },
        }
        .write(&out)
        .map_err(|e| e.to_string())
        .map(|()| println!("wrote {}", out.display())),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("failpatch: error: {}", message.replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}

fn run(
    policy_dir: &Path,
    reb: Option<&Path>,
    obs: &Path,
    noise: Option<&Path>,
    seed: u64,
    backend: BackendKind,
    out: &Path,
) -> Result<(), String> {
    let mut policy = Policy::load(policy_dir, backend).map_err(|e| e.to_string())?;
    let m = policy.manifest().clone();
    let observation = Observation::load(obs, &m.observation).map_err(|e| e.to_string())?;
    let noise_values = match noise {
        Some(path) => {
            let t = tensor_file::read_f32(path, "noise").map_err(|e| e.to_string())?;
            if t.shape != [1, m.horizon, m.action_dim] {
                return Err(format!(
                    "{}: noise has shape {:?}, expected [1, {}, {}]",
                    path.display(),
                    t.shape,
                    m.horizon,
                    m.action_dim
                ));
            }
            Some(t.values)
        }
        None => None,
    };
    let mut patcher = match reb {
        Some(path) => {
            let reb = Arc::new(Reb::load(path).map_err(|e| format!("{}: {e}", path.display()))?);
            Some(Patcher::new(reb, m.horizon).map_err(|e| e.to_string())?)
        }
        None => None,
    };
    let noise = match &noise_values {
        Some(values) => Noise::Given(values),
        None => Noise::Seed(seed),
    };
    let chunk = policy
        .infer(&observation, noise, patcher.as_mut())
        .map_err(|e| e.to_string())?;
    let routes: Vec<i64> = chunk.routes.iter().map(|&r| r as i64).collect();
    tensor_file::write(
        out,
        &[
            OutTensor::f32("actions", vec![m.horizon, chunk.robot_dims], &chunk.actions),
            OutTensor::f32(
                "actions_normalized",
                vec![m.horizon, m.action_dim],
                &chunk.actions_normalized,
            ),
            OutTensor::i64("routes", vec![routes.len()], &routes),
        ],
    )
    .map_err(|e| e.to_string())?;
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!(
        "{}: routes {:?}; prefix {:.2} ms, steps {:.2} ms, patch {:.3} ms, total {:.2} ms; wrote {}",
        policy.backend_name(),
        chunk.routes,
        ms(chunk.timings.prefix),
        ms(chunk.timings.steps.iter().sum()),
        ms(chunk.timings.patches.iter().sum()),
        ms(chunk.timings.total),
        out.display()
    );
    Ok(())
}

fn inspect(file: &Path) -> Result<(), String> {
    if file.is_dir() {
        return inspect_policy(file);
    }
    let reb = Reb::load(file).map_err(|e| e.to_string())?;
    let dims = reb.dims();
    let config = reb.config();
    println!("{}: failpatch-reb v1", file.display());
    println!(
        "  hidden_dim d = {}, expert_dim d_e = {}, experts K = {} (+ Null route), action_dim A = {}",
        dims.hidden_dim,
        dims.expert_dim,
        dims.num_experts,
        if dims.action_dim == 0 { "none".to_string() } else { dims.action_dim.to_string() }
    );
    println!(
        "  layer_norm_eps = {:e}, residual_scale = {}",
        config.layer_norm_eps, config.residual_scale
    );
    println!(
        "  parameters: experts {}, router {}, action_proj {} (frozen W_v copy)",
        dims.expert_params(),
        dims.router_params(),
        dims.action_proj_params()
    );
    println!("  kernel: {}", reb.kernel().name());
    for t in reb.tensors() {
        println!("  {:<28} {:<5} {:?}", t.name, t.dtype, t.shape);
    }
    Ok(())
}

fn inspect_policy(dir: &Path) -> Result<(), String> {
    let export = PolicyExport::load(dir).map_err(|e| e.to_string())?;
    let m = &export.manifest;
    println!("{}: failpatch-policy v1", dir.display());
    println!(
        "  horizon H = {}, action_dim A = {}, hidden_dim d = {}, steps N = {}, n_exec = {}",
        m.horizon, m.action_dim, m.hidden_dim, m.num_steps, m.n_exec
    );
    println!("  observation:");
    for o in &m.observation {
        println!("    {:<16} {:<4} {:?}", o.name, o.dtype.name(), o.shape);
    }
    if let Some(prefix) = &export.spec.prefix {
        println!(
            "  prefix {}: outputs {:?}",
            prefix.path.display(),
            prefix.outputs
        );
    }
    println!(
        "  step {}: hidden `{}`, fed from prefix {:?}",
        export.spec.step.path.display(),
        export.spec.hidden,
        export.spec.prefix_feeds
    );
    println!(
        "  W_v [{}, {}] from {}",
        m.action_dim,
        m.hidden_dim,
        m.action_proj
            .as_deref()
            .unwrap_or("the step graph's action_out_proj")
    );
    println!(
        "  norm over {} dims, robot dims {:?}",
        m.q01.len(),
        m.robot_action_dims
    );
    Ok(())
}

fn patch(
    reb_path: &Path,
    hidden_path: &Path,
    out: &Path,
    max_patch_norm: Option<f32>,
) -> Result<(), String> {
    let reb = Arc::new(Reb::load(reb_path).map_err(|e| e.to_string())?);
    let dims = reb.dims();
    let hidden = tensor_file::read_f32(hidden_path, "action_hidden").map_err(|e| e.to_string())?;
    let (rows, dim) = match hidden.shape[..] {
        [h, d] | [1, h, d] => (h, d),
        _ => {
            return Err(format!(
                "{}: action_hidden has shape {:?}, expected [H, d] or [1, H, d]",
                hidden_path.display(),
                hidden.shape
            ))
        }
    };
    let options = PatcherOptions {
        max_rows: rows.max(1),
        max_patch_norm,
        route_mode: RouteMode::Top1,
    };
    let mut patcher = Patcher::with_options(reb.clone(), options).map_err(|e| e.to_string())?;
    let mut patched = vec![0.0; rows * dim];
    let mut action = vec![0.0; rows * dims.action_dim];
    let action_out = (dims.action_dim > 0).then_some(&mut action[..]);
    let info = patcher
        .patch(&hidden.values, rows, dim, action_out, Some(&mut patched))
        .map_err(|e| format!("{}: {e}", hidden_path.display()))?;
    let routes = info.num_routes as usize;
    let mut tensors = vec![
        OutTensor::i64("route", vec![1], &[info.route as i64]),
        OutTensor::f32("probs", vec![routes], &info.probs[..routes]),
        OutTensor::f32("patched_hidden", vec![rows, dim], &patched),
    ];
    if dims.action_dim > 0 {
        tensors.push(OutTensor::f32(
            "action",
            vec![rows, dims.action_dim],
            &action,
        ));
    }
    tensor_file::write(out, &tensors).map_err(|e| e.to_string())?;
    println!(
        "route {} (p = {:.4}), {} rows clamped; wrote {}",
        info.route,
        info.probs[info.route as usize],
        info.clamped_rows,
        out.display()
    );
    Ok(())
}

/// The embedded default: the paper's REB shapes with seeded weights, patching a
/// simulated policy's denoising steps (N = 10 per chunk, H = 50 rows).
fn demo(chunks: usize) -> Result<(), String> {
    const STEPS: usize = 10;
    let options = InitOptions::default();
    let started = Instant::now();
    let reb = Reb::from_bytes(&options.to_bytes().map_err(|e| e.to_string())?)
        .map_err(|e| e.to_string())?;
    let reb = Arc::new(reb);
    let dims = reb.dims();
    println!(
        "failpatch {} demo: REB d = {}, d_e = {}, K = {}, A = {} ({} expert parameters), kernel {}, built in {:.2} s",
        failpatch::VERSION,
        dims.hidden_dim,
        dims.expert_dim,
        dims.num_experts,
        dims.action_dim,
        dims.expert_params(),
        reb.kernel().name(),
        started.elapsed().as_secs_f64()
    );
    let (rows, d, a) = (50, dims.hidden_dim, dims.action_dim);
    let mut patcher = Patcher::new(reb.clone(), rows).map_err(|e| e.to_string())?;
    let mut base = Patcher::with_options(
        reb,
        PatcherOptions {
            route_mode: RouteMode::Null,
            ..PatcherOptions::default()
        },
    )
    .map_err(|e| e.to_string())?;

    // Simulated action hidden states: a per-chunk context direction (the observation)
    // plus a per-step component that shrinks as the flow approaches t = 0.
    let mut rng = Rng(0x5EED);
    let mut hidden = vec![0.0f32; rows * d];
    let mut action = vec![0.0f32; rows * a];
    let mut base_action = vec![0.0f32; rows * a];
    let (mut null_times, mut expert_times) = (Vec::new(), Vec::new());
    let mut route_counts = vec![0usize; dims.num_routes()];
    for chunk in 0..chunks {
        let context: Vec<f32> = (0..d).map(|_| rng.normal()).collect();
        let mut routes = Vec::with_capacity(STEPS);
        let mut shift = 0.0f32;
        for step in 0..STEPS {
            let t = 1.0 - step as f32 / STEPS as f32;
            for (i, z) in hidden.iter_mut().enumerate() {
                *z = context[i % d] + t * rng.normal();
            }
            let began = Instant::now();
            let info = patcher
                .patch(&hidden, rows, d, Some(&mut action), None)
                .map_err(|e| e.to_string())?;
            let took = began.elapsed();
            base.patch(&hidden, rows, d, Some(&mut base_action), None)
                .map_err(|e| e.to_string())?;
            if info.route == 0 {
                null_times.push(took);
            } else {
                expert_times.push(took);
            }
            route_counts[info.route as usize] += 1;
            routes.push(info.route);
            let diff = action
                .iter()
                .zip(&base_action)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
                .sqrt();
            shift = shift.max(diff);
        }
        println!(
            "chunk {chunk:3}: routes {:?}  max ||v_patched - v_base|| = {shift:.3}",
            routes
        );
    }
    println!(
        "route use over {} steps: {:?}",
        chunks * STEPS,
        route_counts
    );
    for (label, times) in [
        ("null route  ", &mut null_times),
        ("expert route", &mut expert_times),
    ] {
        match LatencySummary::from_samples(times, Some(Duration::from_micros(2000))) {
            Some(s) => println!("{label}: {}  over 2 ms: {}", s.line(), s.misses),
            None => println!("{label}: not taken"),
        }
    }
    Ok(())
}

fn bench(
    scenario: Scenario,
    iters: usize,
    warmup: usize,
    deadline: Duration,
    reb: Option<&Path>,
) -> Result<(), String> {
    let reb = match reb {
        Some(path) => Reb::load(path).map_err(|e| e.to_string())?,
        None => Reb::from_bytes(
            &InitOptions::default()
                .to_bytes()
                .map_err(|e| e.to_string())?,
        )
        .map_err(|e| e.to_string())?,
    };
    let reb = Arc::new(reb);
    let dims = reb.dims();
    let (rows, d) = (50, dims.hidden_dim);
    println!(
        "patch bench: H = {rows}, d = {d}, d_e = {}, K = {}, A = {}, kernel {}, {iters} iterations after {warmup} warm-up, deadline {} us",
        dims.expert_dim,
        dims.num_experts,
        dims.action_dim,
        reb.kernel().name(),
        deadline.as_micros()
    );
    let mut rng = Rng(7);
    let z: Vec<f32> = (0..rows * d).map(|_| rng.normal()).collect();
    let mut action = vec![0.0f32; rows * dims.action_dim];
    let scenarios = [
        (Scenario::PatchNull, RouteMode::Null),
        (Scenario::PatchExpert, RouteMode::Expert(1)),
    ];
    for (name, mode) in scenarios {
        if scenario != Scenario::All && scenario != name {
            continue;
        }
        let options = PatcherOptions {
            max_rows: rows,
            max_patch_norm: None,
            route_mode: mode,
        };
        let mut patcher = Patcher::with_options(reb.clone(), options).map_err(|e| e.to_string())?;
        let mut samples = Vec::with_capacity(iters);
        for i in 0..warmup + iters {
            let action_out = (dims.action_dim > 0).then_some(&mut action[..]);
            let began = Instant::now();
            patcher
                .patch(&z, rows, d, action_out, None)
                .map_err(|e| e.to_string())?;
            let took = began.elapsed();
            if i >= warmup {
                samples.push(took);
            }
        }
        let label = if mode == RouteMode::Null {
            "patch-null  "
        } else {
            "patch-expert"
        };
        if let Some(s) = LatencySummary::from_samples(&mut samples, Some(deadline)) {
            println!("{label}: {}  misses {}", s.line(), s.misses);
        }
    }
    Ok(())
}

/// A small seeded generator for the demo's simulated hidden states.
struct Rng(u64);

impl Rng {
    fn normal(&mut self) -> f32 {
        let mut uniform = || {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (u, v) = (uniform(), uniform());
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    }
}
