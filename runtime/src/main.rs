//! The `failpatch` command line (contract 0 in DESIGN.md).
//!
//! Exit status 0 on success; on failure one line `failpatch: error: ...` on stderr and
//! status 1 (2 for usage errors, from clap).

use clap::{Parser, Subcommand, ValueEnum};
use failpatch::backend::BackendKind;
use failpatch::latency::LatencySummary;
use failpatch::policy::test_policy::{write_test_policy, TestPolicyOptions, TestPolicyVariant};
use failpatch::policy::{InputTensor, Noise, Observation, Policy, PolicyExport, TensorData};
#[cfg(feature = "ort")]
use failpatch::reb::{export_reb_onnx, onnx_export, RebWeights};
use failpatch::reb::{InitOptions, OnnxVariant, WeightDtype};
use failpatch::shm::{routes_field, ChunkPublisher, PublishedChunk, Sidecar, SidecarOptions};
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
    /// Run the main job on the embedded default (no files, no network): the generated
    /// pi0.5-shaped test policy with a seeded REB, on every available backend.
    Demo {
        /// Number of chunks per backend.
        #[arg(long, default_value_t = 4)]
        chunks: usize,
    },
    /// Write the pi0.5-shaped test policy (contract 2) into a directory.
    ExportTestPolicy {
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Export variant.
        #[arg(long, value_enum, default_value_t = VariantArg::Split)]
        variant: VariantArg,
        /// Weight seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Use small shapes (H=8, A=6, d=64, ...) instead of pi0.5's.
        #[arg(long)]
        small: bool,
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
    Run(RunArgs),
    /// Serve Top-1 patches over iceoryx2 shared memory (contract 3) until SIGINT/SIGTERM.
    Sidecar {
        /// The REB (safetensors, failpatch-reb v1).
        #[arg(long)]
        reb: PathBuf,
        /// Patch service name; the event services append /request-ready, /response-ready.
        #[arg(long, default_value = failpatch::shm::wire::DEFAULT_PATCH_SERVICE)]
        service: String,
        /// Largest rows per request (the chunk length H).
        #[arg(long, default_value_t = 50)]
        max_rows: usize,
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

/// Arguments of `failpatch run`.
#[derive(clap::Args)]
struct RunArgs {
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
    /// The engine that runs the graphs: tract, ort, or plugin:PATH[?config] (a
    /// policy-backend shared library, contract 5).
    #[arg(long, default_value = "tract")]
    backend: String,
    /// Output safetensors: `actions`, `actions_normalized`, `routes`.
    #[arg(long)]
    out: PathBuf,
    /// Also publish the chunk on this action-chunk service (contract 3), e.g.
    /// failpatch/actions.
    #[arg(long)]
    publish: Option<String>,
    /// With --publish: how long to stay alive after publishing so subscribers can read.
    #[arg(long, default_value_t = 500)]
    publish_linger_ms: u64,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Scenario {
    /// The Null route: router plus W_v only.
    PatchNull,
    /// An expert forced (the route the router gives the expert-routed hidden states):
    /// router, one SwiGLU expert on every row, W_v.
    PatchExpert,
    /// ONNX Runtime on the Top-1 export (an `If` on the route runs the gathered chosen
    /// expert), on the Null-routed and expert-routed hidden states, 1 thread and all.
    OrtTop1,
    /// ONNX Runtime on the dense export (all K experts evaluated, the chosen one
    /// selected), on the expert-routed hidden states, 1 thread and all.
    OrtDense,
    /// One chunk of the test policy (prefix, 10 steps, 10 patches) per backend.
    PolicyChunk,
    /// All of the above.
    All,
}

#[derive(Clone, Copy, ValueEnum)]
enum VariantArg {
    /// prefix.onnx + step.onnx ending at action_hidden, W_v in action_proj.safetensors.
    Split,
    /// An ordinary export: step ends in a Gemm action_out_proj and outputs v_t.
    Gemm,
    /// An ordinary export with MatMul + Add as action_out_proj.
    Matmul,
    /// No prefix graph: the step takes the observation.
    Noprefix,
}

/// Loads a policy on `backend`: "tract", "ort" or "plugin:PATH[?config]".
fn load_policy(dir: &Path, backend: &str) -> Result<Policy, String> {
    match backend {
        "tract" => Policy::load(dir, BackendKind::Tract).map_err(|e| e.to_string()),
        "ort" => Policy::load(dir, BackendKind::Ort).map_err(|e| e.to_string()),
        other => {
            let Some(location) = other.strip_prefix("plugin:") else {
                return Err(format!(
                    "unknown backend {other:?}: use tract, ort or plugin:PATH[?config]"
                ));
            };
            let (path, config) = failpatch::backend::plugin::split_location(location);
            let export = PolicyExport::load(dir).map_err(|e| e.to_string())?;
            let backend = failpatch::backend::plugin::load(&export.spec, &path, &config)
                .map_err(|e| e.to_string())?;
            Ok(Policy::with_backend(export, Box::new(backend)))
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
        Command::ExportTestPolicy {
            out,
            variant,
            seed,
            small,
        } => export_test_policy(&out, variant, seed, small),
        Command::Inspect { file } => inspect(&file),
        Command::Run(args) => run(&args),
        Command::Sidecar {
            reb,
            service,
            max_rows,
        } => sidecar(&reb, &service, max_rows),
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
            null_bias: 2.0,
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

/// `failpatch sidecar`: serves patches until SIGINT/SIGTERM.
fn sidecar(reb_path: &Path, service: &str, max_rows: usize) -> Result<(), String> {
    init_logging();
    let reb = Arc::new(Reb::load(reb_path).map_err(|e| format!("{}: {e}", reb_path.display()))?);
    let dims = reb.dims();
    let mut sidecar = Sidecar::new(
        reb,
        SidecarOptions {
            service: service.to_string(),
            max_rows,
            handle_signals: true,
        },
    )
    .map_err(|e| e.to_string())?;
    let [patch, request_ready, response_ready] = sidecar.service_names();
    tracing::info!(
        reb = %reb_path.display(),
        hidden_dim = dims.hidden_dim,
        experts = dims.num_experts,
        action_dim = dims.action_dim,
        max_rows,
        "sidecar ready: patch service {patch:?}, events {request_ready:?} and {response_ready:?}"
    );
    let stats = sidecar.run().map_err(|e| e.to_string())?;
    tracing::info!(
        served = stats.served,
        rejected = stats.rejected,
        undeliverable = stats.undeliverable,
        abandoned = stats.abandoned,
        "sidecar stopped"
    );
    Ok(())
}

/// Logs to stderr; RUST_LOG overrides the default `info`. iceoryx2's own log is kept to
/// warnings of real faults (IOX2_LOG_LEVEL overrides).
fn init_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

fn run(args: &RunArgs) -> Result<(), String> {
    let (policy_dir, reb, obs, noise, seed, backend, out, publish) = (
        args.policy.as_path(),
        args.reb.as_deref(),
        args.obs.as_path(),
        args.noise.as_deref(),
        args.seed,
        args.backend.as_str(),
        args.out.as_path(),
        args.publish.as_deref(),
    );
    let mut policy = load_policy(policy_dir, backend)?;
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
    // Opened before inference, so subscribers that are already waiting connect meanwhile.
    let mut publisher = match publish {
        Some(service) => Some(
            ChunkPublisher::open(service, m.horizon, m.robot_action_dims.len())
                .map_err(|e| e.to_string())?,
        ),
        None => None,
    };
    let t_obs_ns = failpatch::shm::monotonic_ns();
    let chunk = policy
        .infer(&observation, noise, patcher.as_mut())
        .map_err(|e| e.to_string())?;
    if let (Some(publisher), Some(service)) = (publisher.as_mut(), publish) {
        let meta = PublishedChunk {
            n_exec: m.n_exec as u32,
            routes: routes_field(&chunk.routes),
            t_obs_ns,
            t_ready_ns: failpatch::shm::monotonic_ns(),
            ..PublishedChunk::default()
        };
        let seq = publisher
            .publish(&meta, &chunk.actions)
            .map_err(|e| e.to_string())?;
        println!("published chunk seq {seq} on {service}");
        // The sample lives in this process's shared memory: give subscribers time to
        // take it before the process (and the memory) goes away.
        std::thread::sleep(Duration::from_millis(args.publish_linger_ms));
    }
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

fn export_test_policy(
    out: &Path,
    variant: VariantArg,
    seed: u64,
    small: bool,
) -> Result<(), String> {
    let mut options = if small {
        TestPolicyOptions::small()
    } else {
        TestPolicyOptions::default()
    };
    options.seed = seed;
    options.variant = match variant {
        VariantArg::Split => TestPolicyVariant::Split,
        VariantArg::Gemm => TestPolicyVariant::OrdinaryGemm,
        VariantArg::Matmul => TestPolicyVariant::OrdinaryMatMul,
        VariantArg::Noprefix => TestPolicyVariant::NoPrefix,
    };
    write_test_policy(out, &options).map_err(|e| e.to_string())?;
    println!("wrote {}", out.display());
    Ok(())
}

/// A seeded observation that follows the manifest: images in [-1, 1], all masks true
/// but the last language tokens, token ids in 0..vocab.
fn synthetic_observation(policy: &Policy, seed: u64, vocab: i64) -> Observation {
    let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let tensors = policy
        .manifest()
        .observation
        .iter()
        .map(|spec| {
            let n = spec.len();
            let data = match spec.dtype {
                failpatch::policy::ElemType::F32 => {
                    TensorData::F32((0..n).map(|_| rng.normal().clamp(-1.0, 1.0)).collect())
                }
                failpatch::policy::ElemType::F16 => TensorData::F16(
                    (0..n)
                        .map(|_| half::f16::from_f32(rng.normal().clamp(-1.0, 1.0)).to_bits())
                        .collect(),
                ),
                failpatch::policy::ElemType::I64 => TensorData::I64(
                    (0..n)
                        .map(|_| (rng.normal().abs() * 1e4) as i64 % vocab)
                        .collect(),
                ),
                failpatch::policy::ElemType::I32 => TensorData::I32(
                    (0..n)
                        .map(|_| ((rng.normal().abs() * 1e4) as i64 % vocab) as i32)
                        .collect(),
                ),
                failpatch::policy::ElemType::Bool => {
                    TensorData::Bool((0..n).map(|i| n < 4 || i + 2 < n).collect())
                }
            };
            InputTensor {
                name: spec.name.clone(),
                shape: spec.shape.clone(),
                data,
            }
        })
        .collect();
    Observation { tensors }
}

/// The embedded default: the generated pi0.5-shaped test policy (H = 50, A = 32,
/// d = 1024, N = 10) patched by a seeded REB with the paper's shapes, on each backend.
fn demo(chunks: usize) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("failpatch-demo-{}", std::process::id()));
    let options = TestPolicyOptions::default();
    write_test_policy(&dir, &options).map_err(|e| e.to_string())?;
    let result = demo_in(&dir, chunks, options.vocab as i64);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn demo_in(dir: &Path, chunks: usize, vocab: i64) -> Result<(), String> {
    let reb = Reb::from_bytes(
        &InitOptions::default()
            .to_bytes()
            .map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())?;
    let reb = Arc::new(reb);
    let dims = reb.dims();
    println!(
        "failpatch {} demo: test policy (H = 50, A = 32, d = 1024, N = 10) + REB (d_e = {}, K = {}, {} expert parameters, kernel {})",
        failpatch::VERSION,
        dims.expert_dim,
        dims.num_experts,
        dims.expert_params(),
        reb.kernel().name()
    );
    for backend in [BackendKind::Tract, BackendKind::Ort] {
        let mut policy = match Policy::load(dir, backend) {
            Ok(p) => p,
            Err(e) if backend == BackendKind::Ort => {
                println!("\n[{}] skipped: {e}", backend.name());
                continue;
            }
            Err(e) => return Err(e.to_string()),
        };
        let mut patcher =
            Patcher::new(reb.clone(), policy.manifest().horizon).map_err(|e| e.to_string())?;
        println!(
            "\n[{}] routes per denoising step (0 = Null), and the patch's effect on the chunk",
            backend.name()
        );
        let (mut prefix, mut steps, mut patches, mut totals) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for chunk in 0..chunks {
            let observation = synthetic_observation(&policy, chunk as u64, vocab);
            let patched = policy
                .infer(&observation, Noise::Seed(chunk as u64), Some(&mut patcher))
                .map_err(|e| e.to_string())?;
            let base = policy
                .infer(&observation, Noise::Seed(chunk as u64), None)
                .map_err(|e| e.to_string())?;
            let shift = patched
                .actions
                .iter()
                .zip(&base.actions)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            println!(
                "  chunk {chunk}: routes {:?}  max |action patched - base| = {shift:.4}",
                patched.routes
            );
            prefix.push(patched.timings.prefix);
            steps.extend(patched.timings.steps.iter().copied());
            patches.extend(patched.timings.patches.iter().copied());
            totals.push(patched.timings.total);
        }
        for (label, samples) in [
            ("prefix", &mut prefix),
            ("step  ", &mut steps),
            ("patch ", &mut patches),
            ("chunk ", &mut totals),
        ] {
            if let Some(s) = LatencySummary::from_samples(samples, None) {
                println!("  {label}: {}", s.line());
            }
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
    let bytes = match reb {
        Some(path) => std::fs::read(path)
            .map_err(|e| format!("cannot read REB file {}: {e}", path.display()))?,
        None => InitOptions::default()
            .to_bytes()
            .map_err(|e| e.to_string())?,
    };
    let reb = Arc::new(Reb::from_bytes(&bytes).map_err(|e| e.to_string())?);
    let dims = reb.dims();
    let (rows, d) = (50, dims.hidden_dim);
    let all_threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!(
        "patch bench: H = {rows}, d = {d}, d_e = {}, K = {}, A = {}, kernel {}, {iters} iterations after {warmup} warm-up, deadline {} us, {all_threads} threads available",
        dims.expert_dim,
        dims.num_experts,
        dims.action_dim,
        reb.kernel().name(),
        deadline.as_micros()
    );
    let wants = |s: Scenario| scenario == Scenario::All || scenario == s;
    if wants(Scenario::PolicyChunk) {
        bench_policy_chunk(reb.clone(), iters.clamp(1, 50), warmup.clamp(1, 5))?;
        if scenario == Scenario::PolicyChunk {
            return Ok(());
        }
    }

    // Every engine is timed on the same hidden states: the first draws the router sends
    // to the Null route and to an expert (the patcher's forced modes time those routes
    // regardless; ONNX Runtime can only follow its router).
    let (null, expert) = routed_hidden_states(&reb, rows)?;
    let expert_route = if expert.route == 0 { 1 } else { expert.route };
    let mut peers = Vec::new();
    for (name, variant) in [
        (Scenario::OrtTop1, OnnxVariant::Top1),
        (Scenario::OrtDense, OnnxVariant::Dense),
    ] {
        if wants(name) {
            match ort_peers(&bytes, variant, [1, all_threads]) {
                Ok(found) => peers.extend(found),
                Err(e) => println!("ort-{}: skipped: {e}", variant.name()),
            }
        }
    }
    let mut action = vec![0.0f32; rows * dims.action_dim];
    let mut time_patch = |mode: RouteMode, z: &[f32]| -> Result<(), String> {
        let options = PatcherOptions {
            max_rows: rows,
            max_patch_norm: None,
            route_mode: mode,
        };
        let mut patcher = Patcher::with_options(reb.clone(), options).map_err(|e| e.to_string())?;
        let (label, route) = match mode {
            RouteMode::Expert(r) => ("patch-expert", r),
            _ => ("patch-null", 0),
        };
        let mut samples = time_calls(iters, warmup, || {
            let action_out = (dims.action_dim > 0).then_some(&mut action[..]);
            patcher
                .patch(z, rows, d, action_out, None)
                .map(drop)
                .map_err(|e| e.to_string())
        })?;
        report(&bench_label(label, 1, route), &mut samples, deadline);
        Ok(())
    };
    if wants(Scenario::PatchNull) {
        time_patch(RouteMode::Null, &null.z)?;
    }
    time_ort_peers(
        &mut peers,
        OnnxVariant::Top1,
        &null.z,
        rows,
        iters,
        warmup,
        deadline,
    )?;
    if wants(Scenario::PatchExpert) {
        time_patch(RouteMode::Expert(expert_route), &expert.z)?;
    }
    time_ort_peers(
        &mut peers,
        OnnxVariant::Top1,
        &expert.z,
        rows,
        iters,
        warmup,
        deadline,
    )?;
    time_ort_peers(
        &mut peers,
        OnnxVariant::Dense,
        &expert.z,
        rows,
        iters,
        warmup,
        deadline,
    )?;
    Ok(())
}

/// Hidden states `[H, d]` and the route the REB's router gives them.
struct RoutedHidden {
    z: Vec<f32>,
    route: u32,
}

/// The first seeded draws whose Top-1 route is Null and an expert (up to 256 draws; when
/// no draw takes one of them, the first draw stands in and a note says so).
fn routed_hidden_states(
    reb: &Arc<Reb>,
    rows: usize,
) -> Result<(RoutedHidden, RoutedHidden), String> {
    const DRAWS: usize = 256;
    let d = reb.dims().hidden_dim;
    let mut patcher = Patcher::new(reb.clone(), rows).map_err(|e| e.to_string())?;
    let mut rng = Rng(7);
    let (mut first, mut null, mut expert) = (None, None, None);
    for draw in 0..DRAWS {
        let z: Vec<f32> = (0..rows * d).map(|_| rng.normal()).collect();
        let route = patcher
            .patch(&z, rows, d, None, None)
            .map_err(|e| e.to_string())?
            .route;
        let slot = if route == 0 { &mut null } else { &mut expert };
        if slot.is_none() {
            println!("hidden states: draw {draw} takes route {route}");
            *slot = Some(RoutedHidden {
                z: z.clone(),
                route,
            });
        }
        if first.is_none() {
            first = Some(RoutedHidden { z, route });
        }
        if null.is_some() && expert.is_some() {
            break;
        }
    }
    let mut fallback = |which: &str| {
        let f = first.take().expect("DRAWS > 0 sets the first draw");
        println!(
            "hidden states: no draw of {DRAWS} takes {which}; using draw 0 (route {})",
            f.route
        );
        f
    };
    let null = null.unwrap_or_else(|| fallback("the Null route"));
    let expert = expert.unwrap_or_else(|| fallback("an expert route"));
    Ok((null, expert))
}

/// `warmup + iters` calls of `call`; the durations of the last `iters`.
fn time_calls(
    iters: usize,
    warmup: usize,
    mut call: impl FnMut() -> Result<(), String>,
) -> Result<Vec<Duration>, String> {
    let mut samples = Vec::with_capacity(iters);
    for i in 0..warmup + iters {
        let began = Instant::now();
        call()?;
        let took = began.elapsed();
        if i >= warmup {
            samples.push(took);
        }
    }
    Ok(samples)
}

/// `name  N thread(s)  route r` in a fixed width, so the summary lines align.
fn bench_label(name: &str, threads: usize, route: u32) -> String {
    let threads = format!("{threads} thread{}", if threads == 1 { "" } else { "s" });
    format!("{name:<12} {threads:<10} route {route:<2}")
}

fn report(label: &str, samples: &mut [Duration], deadline: Duration) {
    if let Some(s) = LatencySummary::from_samples(samples, Some(deadline)) {
        println!("{label}: {}  misses {}", s.line(), s.misses);
    }
}

/// Times every peer of `variant` on `z`, printing the route ONNX Runtime took.
fn time_ort_peers(
    peers: &mut [OrtPeer],
    variant: OnnxVariant,
    z: &[f32],
    rows: usize,
    iters: usize,
    warmup: usize,
    deadline: Duration,
) -> Result<(), String> {
    for peer in peers.iter_mut().filter(|p| p.variant == variant) {
        let route = peer.route(z, rows)?;
        let mut samples = time_calls(iters, warmup, || peer.run(z, rows))?;
        let label = bench_label(&format!("ort-{}", variant.name()), peer.threads, route);
        report(&label, &mut samples, deadline);
    }
    Ok(())
}

/// One ONNX Runtime session of a REB export, with the intra-op thread count it uses.
#[cfg(feature = "ort")]
struct OrtPeer {
    variant: OnnxVariant,
    threads: usize,
    session: ort::session::Session,
    /// Fetches only the timed output (`action`, or `patched_hidden` without `W_v`).
    timed: ort::session::RunOptions<ort::session::HasSelectedOutputs>,
    /// Where the timed output is copied, as the patcher writes its output buffer.
    out: Vec<f32>,
}

#[cfg(feature = "ort")]
impl OrtPeer {
    fn input<'a>(
        z: &'a [f32],
        rows: usize,
    ) -> Result<Vec<(String, ort::session::SessionInputValue<'a>)>, String> {
        let d = z.len() / rows;
        let value = ort::value::TensorRef::from_array_view((vec![rows, d], z))
            .map_err(|e| e.to_string())?;
        Ok(vec![(onnx_export::INPUT_HIDDEN.to_string(), value.into())])
    }

    /// The route the export takes for `z` (one untimed run fetching every output).
    fn route(&mut self, z: &[f32], rows: usize) -> Result<u32, String> {
        let outputs = self
            .session
            .run(Self::input(z, rows)?)
            .map_err(|e| e.to_string())?;
        let (_, route) = outputs[onnx_export::OUTPUT_ROUTE]
            .try_extract_tensor::<i64>()
            .map_err(|e| e.to_string())?;
        route
            .first()
            .and_then(|&r| u32::try_from(r).ok())
            .ok_or_else(|| format!("the export's route output is {route:?}"))
    }

    /// One timed call: run, then copy the output into the peer's buffer.
    fn run(&mut self, z: &[f32], rows: usize) -> Result<(), String> {
        let outputs = self
            .session
            .run_with_options(Self::input(z, rows)?, &self.timed)
            .map_err(|e| e.to_string())?;
        let (_, values) = outputs[0]
            .try_extract_tensor::<f32>()
            .map_err(|e| e.to_string())?;
        self.out.clear();
        self.out.extend_from_slice(values);
        Ok(())
    }
}

/// Sessions of `variant` exported from the REB file `bytes`, one per thread count.
#[cfg(feature = "ort")]
fn ort_peers(
    bytes: &[u8],
    variant: OnnxVariant,
    threads: [usize; 2],
) -> Result<Vec<OrtPeer>, String> {
    failpatch::backend::ort::find_library()?;
    let weights = RebWeights::from_safetensors(bytes).map_err(|e| e.to_string())?;
    let timed_output = if weights.dims().action_dim > 0 {
        onnx_export::OUTPUT_ACTION
    } else {
        onnx_export::OUTPUT_PATCHED
    };
    let model = export_reb_onnx(&weights, variant);
    drop(weights);
    let mut counts = threads.to_vec();
    counts.dedup();
    counts
        .into_iter()
        .map(|threads| {
            let session = failpatch::backend::ort::session_from_memory(&model, threads)
                .map_err(|e| e.to_string())?;
            let timed = ort::session::RunOptions::new()
                .map_err(|e| e.to_string())?
                .with_outputs(ort::session::OutputSelector::no_default().with(timed_output));
            Ok(OrtPeer {
                variant,
                threads,
                session,
                timed,
                out: Vec::new(),
            })
        })
        .collect()
}

/// Without the `ort` feature there is no ONNX Runtime peer.
#[cfg(not(feature = "ort"))]
struct OrtPeer {
    variant: OnnxVariant,
    threads: usize,
}

#[cfg(not(feature = "ort"))]
impl OrtPeer {
    fn route(&mut self, _z: &[f32], _rows: usize) -> Result<u32, String> {
        unreachable!("no OrtPeer exists without the ort feature")
    }

    fn run(&mut self, _z: &[f32], _rows: usize) -> Result<(), String> {
        unreachable!("no OrtPeer exists without the ort feature")
    }
}

#[cfg(not(feature = "ort"))]
fn ort_peers(
    _bytes: &[u8],
    _variant: OnnxVariant,
    _threads: [usize; 2],
) -> Result<Vec<OrtPeer>, String> {
    Err("this build has no ONNX Runtime backend (the `ort` feature is off)".to_string())
}

/// Chunks of the test policy on each backend: prefix, per-step graph and per-step patch
/// (REB + W_v + Euler) times.
fn bench_policy_chunk(reb: Arc<Reb>, chunks: usize, warmup: usize) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("failpatch-bench-{}", std::process::id()));
    let options = TestPolicyOptions::default();
    write_test_policy(&dir, &options).map_err(|e| e.to_string())?;
    let run = || -> Result<(), String> {
        for backend in [BackendKind::Tract, BackendKind::Ort] {
            let mut policy = match Policy::load(&dir, backend) {
                Ok(p) => p,
                Err(e) => {
                    println!("policy-chunk [{}]: skipped: {e}", backend.name());
                    continue;
                }
            };
            let mut patcher =
                Patcher::new(reb.clone(), policy.manifest().horizon).map_err(|e| e.to_string())?;
            let observation = synthetic_observation(&policy, 1, options.vocab as i64);
            let (mut prefix, mut steps, mut patches, mut totals) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for i in 0..warmup + chunks {
                let chunk = policy
                    .infer(&observation, Noise::Seed(i as u64), Some(&mut patcher))
                    .map_err(|e| e.to_string())?;
                if i >= warmup {
                    prefix.push(chunk.timings.prefix);
                    steps.extend(chunk.timings.steps);
                    patches.extend(chunk.timings.patches);
                    totals.push(chunk.timings.total);
                }
            }
            let patch_share = patches.iter().sum::<Duration>().as_secs_f64()
                / totals.iter().sum::<Duration>().as_secs_f64();
            println!(
                "policy-chunk [{}]: {chunks} chunks, patch share of the chunk {:.1} %",
                backend.name(),
                100.0 * patch_share
            );
            for (label, samples) in [
                ("prefix", &mut prefix),
                ("step  ", &mut steps),
                ("patch ", &mut patches),
                ("chunk ", &mut totals),
            ] {
                if let Some(s) = LatencySummary::from_samples(samples, None) {
                    println!("  {label}: {}", s.line());
                }
            }
        }
        Ok(())
    };
    let result = run();
    let _ = std::fs::remove_dir_all(&dir);
    result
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
