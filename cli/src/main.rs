//! The `failpatch` command line (contract 0, docs/contracts/0-cli.md).
//!
//! Exit status 0 on success; on failure one line `failpatch: error: ...` on stderr and
//! status 1 (2 for usage errors, from clap).

use clap::{Parser, Subcommand, ValueEnum};
use failpatch::backend::BackendKind;
use failpatch::policy::{InputTensor, Noise, Observation, Policy, PolicyExport, TensorData};
use failpatch::preprocess::{Frame, RawObservation};
use failpatch::reb::{InitOptions, WeightDtype};
use failpatch::rt::ThreadPlacement;
use failpatch::shm::{routes_field, ChunkPublisher, PublishedChunk, Sidecar, SidecarOptions};
use failpatch::tensor_file::{self, OutTensor};
use failpatch::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use failpatch_testkit::{write_test_policy, TestPolicyOptions, TestPolicyVariant};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

mod bench;
mod demo;
mod load;
use bench::{bench, bench_uds_server, BenchArgs};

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
    /// Training commands (`train`, `evaluate`, `synth`, `synth-bench`, `annotate`, `probe`,
    /// `trace`, `cache`) run the `failpatch-trainer` binary (crate `trainer/`), looked up next
    /// to this executable, then on PATH, so that libfailpatch stays free of the trainer.
    #[command(external_subcommand)]
    Trainer(Vec<OsString>),
    /// Run the main job on the embedded default (no files, no network): the generated
    /// pi0.5-shaped test policy with a planted failure (a distractor in its image), a REB
    /// derived for it in seconds, and held-out chunks patched and unpatched side by side.
    Demo {
        /// Held-out scenes (each shown clean and with every distractor).
        #[arg(long, default_value_t = 2)]
        scenes: usize,
        /// Scenes the REB is derived from.
        #[arg(long, default_value_t = 32)]
        train_scenes: usize,
        /// Expert bottleneck width d_e.
        #[arg(long, default_value_t = 256)]
        expert_dim: usize,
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
        /// Expert arithmetic: f32, bf16 (AMX-BF16 / AVX512-BF16 where available) or int8 (AMX-INT8).
        #[arg(long, default_value = "f32")]
        precision: Precision,
    },
    /// Time the patch on the paper's shapes: p50/p99/p99.9/max and deadline misses.
    Bench(BenchArgs),
    /// The Unix-socket patch server of `bench --scenario shm-roundtrip` (internal).
    #[command(hide = true)]
    BenchUdsServer {
        /// The REB (safetensors, failpatch-reb v1).
        #[arg(long)]
        reb: PathBuf,
        /// Socket path to bind.
        #[arg(long)]
        socket: PathBuf,
        /// Largest rows per request.
        #[arg(long, default_value_t = 50)]
        max_rows: usize,
    },
    /// A busy process of `bench --load N` (internal): spins for at most `seconds`.
    #[command(hide = true)]
    BenchBusy {
        /// Upper bound on the run time.
        #[arg(long, default_value_t = 600)]
        seconds: u64,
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
        /// Expert arithmetic: f32, bf16 (AMX-BF16 / AVX512-BF16 where available) or int8 (AMX-INT8).
        #[arg(long, default_value = "f32")]
        precision: Precision,
        /// Most microseconds to poll for the next request after an answer (adaptive
        /// window; 0 = always sleep on the event).
        #[arg(long, default_value_t = 200)]
        poll_us: u64,
        /// Milliseconds a client's arm() keeps the sidecar polling for its request.
        #[arg(long, default_value_t = 20)]
        arm_window_ms: u64,
        /// Pin the serving thread to this CPU.
        #[arg(long)]
        cpu: Option<usize>,
        /// Threads that compute an expert route, the serving thread included (each
        /// streams 1/N of the expert's weights; the workers inherit --rt-priority).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Pin patch worker i (1..threads) to CPU WORKER_CPU + i - 1.
        #[arg(long)]
        worker_cpu: Option<usize>,
        /// Serve under SCHED_FIFO at this priority (1-99; needs CAP_SYS_NICE).
        #[arg(long)]
        rt_priority: Option<i32>,
        /// Lock all memory in RAM (mlockall; needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK).
        #[arg(long)]
        lock_memory: bool,
        /// Hold /dev/cpu_dma_latency at 0 while serving (idle CPUs poll instead of
        /// halting: faster wake-ups, more power; needs root).
        #[arg(long)]
        hold_cpu_dma_latency: bool,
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
    /// Observation tensors by name (safetensors). Or raw inputs instead (a policy whose
    /// manifest declares `preprocess`): --image, --state, --task.
    #[arg(long, conflicts_with_all = ["image", "state", "task"], required_unless_present = "task")]
    obs: Option<PathBuf>,
    /// A camera frame, CAMERA=frame.png (8-bit RGB PNG, any size), e.g.
    /// observation.images.base_0_rgb=front.png; repeat per camera.
    #[arg(long, value_name = "CAMERA=PNG")]
    image: Vec<String>,
    /// The joint state in robot units, comma-separated.
    #[arg(long, allow_hyphen_values = true)]
    state: Option<String>,
    /// The task instruction.
    #[arg(long)]
    task: Option<String>,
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
            Policy::load_plugin(dir, location).map_err(|e| e.to_string())
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum DtypeArg {
    F32,
    Bf16,
    F16,
}

/// The subcommands the `failpatch-trainer` binary provides.
const TRAINER_COMMANDS: [&str; 9] = [
    "train",
    "evaluate",
    "synth",
    "synth-bench",
    "annotate",
    "probe",
    "trace",
    "cache",
    "train-speed",
];

/// Runs `failpatch-trainer ARGS...` in place of this process (Unix `exec`: same stdio,
/// signals and exit status).
fn trainer(args: &[OsString]) -> Result<(), String> {
    let name = args
        .first()
        .map(|a| a.to_string_lossy().into_owned())
        .unwrap_or_default();
    if !TRAINER_COMMANDS.contains(&name.as_str()) {
        return Err(format!(
            "unknown command `{name}`; see `failpatch --help` (training commands: {})",
            TRAINER_COMMANDS.join(", ")
        ));
    }
    const BINARY: &str = "failpatch-trainer";
    let beside = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(|dir| dir.join(BINARY)))
        .filter(|path| path.is_file());
    let on_path = || {
        std::env::var_os("PATH").and_then(|paths| {
            std::env::split_paths(&paths)
                .map(|dir| dir.join(BINARY))
                .find(|path| path.is_file())
        })
    };
    let Some(binary) = beside.or_else(on_path) else {
        return Err(format!(
            "`failpatch {name}` needs the trainer binary `{BINARY}`, which is neither next to this executable nor on PATH; build it with `cargo build --release -p failpatch-trainer`"
        ));
    };
    use std::os::unix::process::CommandExt;
    let error = std::process::Command::new(&binary).args(args).exec();
    Err(format!("{}: {error}", binary.display()))
}

/// The arguments, or the exit of a usage error: contract 0's one line on stderr
/// (`failpatch: error: MESSAGE (see failpatch --help)`, the first paragraph of clap's
/// message joined into one line, or the error kind where clap gives none) and status 2;
/// `--help` and `--version` print as clap prints them and exit 0.
fn parse_args() -> Result<Cli, ExitCode> {
    Cli::try_parse().map_err(|e| {
        use clap::error::ErrorKind;
        if !e.use_stderr() {
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        let message = match e.kind() {
            ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand | ErrorKind::MissingSubcommand => {
                "a command is required".to_string()
            }
            kind => {
                let rendered = e.render().to_string();
                let paragraph: Vec<&str> = rendered
                    .lines()
                    .map(str::trim)
                    .skip_while(|l| l.is_empty())
                    .take_while(|l| !l.is_empty())
                    .collect();
                let joined = paragraph.join(" ");
                let joined = joined.trim_start_matches("error:").trim();
                if joined.is_empty() {
                    kind.to_string()
                } else {
                    joined.to_string()
                }
            }
        };
        eprintln!("failpatch: error: {message} (see failpatch --help)");
        ExitCode::from(2)
    })
}

fn main() -> ExitCode {
    let cli = match parse_args() {
        Ok(cli) => cli,
        Err(code) => return code,
    };
    let result = match cli.command {
        Command::Trainer(args) => trainer(&args),
        Command::Demo {
            scenes,
            train_scenes,
            expert_dim,
        } => demo::demo(&demo::DemoOptions {
            scenes,
            train_scenes,
            expert_dim,
        }),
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
            precision,
            poll_us,
            arm_window_ms,
            cpu,
            threads,
            worker_cpu,
            rt_priority,
            lock_memory,
            hold_cpu_dma_latency,
        } => sidecar(
            &reb,
            ThreadPlacement {
                cpu,
                fifo_priority: rt_priority,
                lock_memory,
                hold_cpu_dma_latency,
            },
            SidecarOptions {
                service,
                max_rows,
                handle_signals: true,
                precision,
                poll_max: Duration::from_micros(poll_us),
                arm_window: Duration::from_millis(arm_window_ms),
                threads,
                worker_cpu,
            },
        ),
        Command::Bench(args) => bench(&args),
        Command::BenchUdsServer {
            reb,
            socket,
            max_rows,
        } => bench_uds_server(&reb, &socket, max_rows),
        Command::BenchBusy { seconds } => load::busy(seconds),
        Command::Patch {
            reb,
            hidden,
            out,
            max_patch_norm,
            precision,
        } => patch(&reb, &hidden, &out, max_patch_norm, precision),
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
fn sidecar(
    reb_path: &Path,
    placement: ThreadPlacement,
    options: SidecarOptions,
) -> Result<(), String> {
    init_logging();
    let _placed = placement.apply().map_err(|e| e.to_string())?;
    let reb = Arc::new(Reb::load(reb_path).map_err(|e| format!("{}: {e}", reb_path.display()))?);
    let dims = reb.dims();
    let (max_rows, precision) = (options.max_rows, options.precision);
    let mut sidecar = Sidecar::new(reb, options).map_err(|e| e.to_string())?;
    let [patch, request_ready, response_ready] = sidecar.service_names();
    tracing::info!(
        reb = %reb_path.display(),
        hidden_dim = dims.hidden_dim,
        experts = dims.num_experts,
        action_dim = dims.action_dim,
        max_rows,
        precision = precision.name(),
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

/// The observation from --image/--state/--task through the manifest's `preprocess` stage.
fn raw_observation(policy: &Policy, args: &RunArgs) -> Result<Observation, String> {
    let mut pre = policy.preprocessor().map_err(|e| e.to_string())?;
    let mut frames = Vec::with_capacity(args.image.len());
    for spec in &args.image {
        let (camera, file) = spec
            .split_once('=')
            .ok_or_else(|| format!("--image {spec}: expected CAMERA=frame.png"))?;
        let (h, w, c, data) = failpatch_cli::png_input::read_png(Path::new(file))?;
        frames.push((camera.to_string(), h, w, c, data));
    }
    let frames: Vec<Frame<'_>> = frames
        .iter()
        .map(|(camera, height, width, channels, data)| Frame {
            camera,
            height: *height,
            width: *width,
            channels: *channels,
            data,
        })
        .collect();
    let state = match &args.state {
        Some(list) => Some(
            list.split(',')
                .map(|v| {
                    v.trim()
                        .parse::<f32>()
                        .map_err(|_| format!("--state: `{v}` is not a number"))
                })
                .collect::<Result<Vec<f32>, String>>()?,
        ),
        None => None,
    };
    let raw = RawObservation {
        frames: &frames,
        state: state.as_deref(),
        task: args.task.as_deref().unwrap_or(""),
    };
    pre.observation(&raw).map_err(|e| e.to_string())
}

fn run(args: &RunArgs) -> Result<(), String> {
    let (policy_dir, reb, noise, seed, backend, out, publish) = (
        args.policy.as_path(),
        args.reb.as_deref(),
        args.noise.as_deref(),
        args.seed,
        args.backend.as_str(),
        args.out.as_path(),
        args.publish.as_deref(),
    );
    let mut policy = load_policy(policy_dir, backend)?;
    let m = policy.manifest().clone();
    let observation = match &args.obs {
        Some(obs) => Observation::load(obs, &m.observation).map_err(|e| e.to_string())?,
        None => raw_observation(&policy, args)?,
    };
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
    println!("{}: failpatch-policy v{}", dir.display(), m.version);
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
        "  norm over {} dims ({:?}), robot dims {:?}",
        m.q01.len(),
        m.norm_formula,
        m.robot_action_dims
    );
    if let Some(p) = &m.preprocess {
        println!("  raw inputs (preprocess):");
        for c in &p.images {
            let need = if c.optional { "optional" } else { "required" };
            println!(
                "    camera {:<36} -> {} [{}x{}], {need}",
                c.key, c.tensor, c.height, c.width
            );
        }
        if let Some(s) = &p.state {
            println!(
                "    state {} ({} values, padded to {}{})",
                s.key,
                s.dim,
                s.pad_to,
                s.bins
                    .map_or(String::new(), |b| format!(", {b} bins in the prompt"))
            );
        }
        println!(
            "    prompt {:?}, tokenizer {} (max {} tokens)",
            p.prompt_template, p.tokenizer.file, p.tokenizer.max_length
        );
    }
    Ok(())
}

fn patch(
    reb_path: &Path,
    hidden_path: &Path,
    out: &Path,
    max_patch_norm: Option<f32>,
    precision: Precision,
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
        precision,
        ..PatcherOptions::default()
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
