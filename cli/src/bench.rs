//! `failpatch bench` (and its hidden `bench-uds-server` helper): the latency scenarios
//! (patch, ONNX Runtime peers, policy chunk, shared-memory round trip, controller), their
//! summary table, `--json` document and `--plots` histograms.

use super::{load_policy, synthetic_observation, Rng};
use crate::load::Load;
use clap::ValueEnum;
use failpatch::backend::BackendKind;
use failpatch::controller::{Controller, ControllerOptions, Lead, TickStatus};
use failpatch::policy::{Noise, Observation, Policy, TensorData};
#[cfg(feature = "ort")]
use failpatch::reb::{export_reb_onnx, onnx_export, RebWeights};
use failpatch::reb::{InitOptions, OnnxVariant};
use failpatch::rt::ThreadPlacement;
use failpatch::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use failpatch_cli::fma_peak::fma_peak_gflops;
use failpatch_cli::latency::LatencySummary;
use failpatch_cli::latency_plot::write_histogram_svg;
use failpatch_testkit::{write_test_policy, TestPolicyOptions};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Arguments of `failpatch bench`.
#[derive(clap::Args)]
pub(crate) struct BenchArgs {
    /// Which scenarios to time, comma-separated (`all` runs every one but
    /// `ort-top1-gather` and `controller`); they run in table order in one process.
    #[arg(long, value_enum, value_delimiter = ',', num_args = 1.., default_value = "all")]
    scenario: Vec<Scenario>,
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
    /// Write every scenario's results and the machine as one JSON document here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write a latency histogram (SVG) of every reported row into this directory.
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
    /// controller: ticks at 50 Hz (10000 = 200 s).
    #[arg(long, default_value_t = 10_000)]
    ticks: usize,
    /// controller: steps executed per chunk before replanning (0 = the manifest's n_exec).
    #[arg(long, default_value_t = 25)]
    n_exec: usize,
    /// controller: ticks before the boundary at which the next inference starts, or
    /// "auto" (the controller picks the smallest lead that covers its inference p99.9).
    #[arg(long, default_value = "5", value_parser = parse_lead)]
    lead: Lead,
    /// controller: policy backend, "tract", "ort" or "plugin:PATH[?config]".
    #[arg(long, default_value = "tract")]
    backend: String,
    /// shm-roundtrip: pin the client to CPU 0 and the servers (sidecar, UDS server) to
    /// CPU 1, as a deployment that gives the sidecar its own core would.
    #[arg(long)]
    pin: bool,
    /// Real-time placement: the measuring thread (the patch loop, the control loop) runs
    /// SCHED_FIFO 80 on CPU 0 with /dev/cpu_dma_latency held at 0; the controller's
    /// inference thread SCHED_FIFO 70 on the last CPU. Needs CAP_SYS_NICE and write access
    /// to /dev/cpu_dma_latency (root).
    #[arg(long)]
    rt: bool,
    /// With --rt: also mlockall(MCL_CURRENT | MCL_FUTURE). Measured here it hurts with an
    /// allocating backend: tract's per-op allocations are then faulted in and locked under
    /// the mm lock, inference got ~30 % slower and the control loop's wake-ups stalled up
    /// to 100 ms (10,000 ticks: 1 chunk miss vs none without it).
    #[arg(long, requires = "rt")]
    lock_memory: bool,
    /// Interference: N busy processes at normal priority for the whole bench, started and
    /// stopped by the bench itself.
    #[arg(long, default_value_t = 0, value_name = "N")]
    load: usize,
}

/// The placement `--rt` gives the measuring thread (`--lock-memory` adds mlockall).
fn rt_measuring(lock_memory: bool) -> ThreadPlacement {
    ThreadPlacement {
        cpu: Some(0),
        fifo_priority: Some(80),
        lock_memory,
        hold_cpu_dma_latency: true,
    }
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Scenario {
    /// The Null route: router plus W_v only.
    PatchNull,
    /// An expert forced (the route the router gives the expert-routed hidden states):
    /// router, one SwiGLU expert on every row, W_v.
    PatchExpert,
    /// `patch-expert` with the expert GEMMs in bf16 (`Precision::Bf16`: bf16 weights and
    /// activations, f32 accumulation; AMX-BF16 or AVX512-BF16 where the CPU has it).
    PatchExpertBf16,
    /// `patch-expert` with the expert GEMMs in int8 (`Precision::Int8`: per-channel int8
    /// weights, per-row int8 activations, exact i32 sums; AMX-INT8 where the CPU has it).
    PatchExpertInt8,
    /// ONNX Runtime on the Top-1 export (nested `If`s on the route run only the chosen
    /// expert, from its own weight initializers), on the Null-routed and expert-routed
    /// hidden states, 1 thread and all.
    OrtTop1,
    /// `ort-top1` on the gather export (the chosen expert's weights gathered from stacked
    /// weights, a copy per call), for comparison (not part of `all`).
    OrtTop1Gather,
    /// ONNX Runtime on the dense export (all K experts evaluated, the chosen one
    /// selected), on the expert-routed hidden states, 1 thread and all.
    OrtDense,
    /// One chunk of the test policy (prefix, 10 steps, 10 patches) per backend.
    PolicyChunk,
    /// One patch round trip to `failpatch sidecar` in a child process over iceoryx2
    /// shared memory (Z written into the loaned request, untimed), then the same bytes
    /// over a Unix domain socket: round trip, the server's compute, and transport (round
    /// trip - compute).
    ShmRoundtrip,
    /// The replanning controller on the test policy, ticked at 50 Hz for --ticks ticks
    /// (200 s at the default 10000; not part of `all`): tick latency, worst tick, loop
    /// overruns, chunk misses and holds.
    Controller,
    /// Every scenario above except `ort-top1-gather` and `controller` (which takes
    /// --ticks / 50 seconds).
    All,
}

pub(crate) fn bench(args: &BenchArgs) -> Result<(), String> {
    let (iters, warmup) = (args.iters, args.warmup);
    let deadline = Duration::from_micros(args.deadline_us);
    let bytes = match &args.reb {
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
        "patch bench: H = {rows}, d = {d}, d_e = {}, K = {}, A = {}, kernel {} (bf16: {}), {iters} iterations after {warmup} warm-up, deadline {} us, {all_threads} threads available",
        dims.expert_dim,
        dims.num_experts,
        dims.action_dim,
        reb.kernel().name(),
        reb.bf16_kernel().name(),
        deadline.as_micros()
    );
    // The compute ceiling the expert rows are set against (measured before any load).
    let fma_peak = fma_peak_gflops(reb.kernel());
    if let Some(peak) = fma_peak {
        println!(
            "f32 FMA peak of one core ({}, 12 chains): {peak:.1} GFLOP/s; an expert step is {:.1} MFLOP",
            reb.kernel().name(),
            expert_flops(rows, d, dims.expert_dim) / 1e6
        );
    }
    if let Some(dir) = &args.plots {
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("cannot create plot directory {}: {e}", dir.display()))?;
    }
    let mut results = Results {
        keep_samples: args.plots.is_some(),
        ..Results::default()
    };
    // The interference outlives every scenario: a bound well above any bench's length.
    let load = Load::start(args.load, Duration::from_secs(3600))?;
    let _placed = match args.rt {
        true => rt_measuring(args.lock_memory)
            .apply()
            .map_err(|e| format!("--rt: {e}"))?,
        false => Default::default(),
    };
    let throttled = rt_runtime_us().is_some_and(|us| us >= 0);
    PACED.store(args.rt && throttled, std::sync::atomic::Ordering::Relaxed);
    if args.rt && throttled {
        println!(
            "--rt: patch calls are paced at 50 % duty (RT throttling: sched_rt_runtime_us = {} would stop a flat-out SCHED_FIFO loop for the rest of each second)",
            rt_runtime_us().unwrap_or(0)
        );
    }
    println!(
        "interference: {} busy processes; real-time placement: {}",
        load.len(),
        if args.rt {
            if args.lock_memory {
                "SCHED_FIFO 80 on CPU 0, memory locked, /dev/cpu_dma_latency held at 0 (controller inference: SCHED_FIFO 70 on the last CPU)"
            } else {
                "SCHED_FIFO 80 on CPU 0, /dev/cpu_dma_latency held at 0 (controller inference: SCHED_FIFO 70 on the last CPU)"
            }
        } else {
            "none"
        }
    );
    let outcome = bench_scenarios(args, &bytes, &reb, &mut results);
    drop(load);
    let (plots, plot_errors) = match &args.plots {
        Some(dir) => results.write_plots(dir),
        None => (Vec::new(), Vec::new()),
    };
    if let Some(path) = &args.json {
        let scenario_names: Vec<_> = args.scenario.iter().map(|&s| scenario_name(s)).collect();
        let document = serde_json::json!({
            "failpatch": failpatch::VERSION,
            "machine": machine_json(reb.kernel().name(), reb.bf16_kernel().name(), fma_peak),
            "settings": {
                "scenario": scenario_names.join(","),
                "iters": iters,
                "warmup": warmup,
                "deadline_us": args.deadline_us,
                "reb": args.reb.as_ref().map(|p| p.display().to_string()),
                "rows": rows,
                "hidden_dim": d,
                "expert_dim": dims.expert_dim,
                "num_experts": dims.num_experts,
                "action_dim": dims.action_dim,
                "ticks": args.ticks,
                "n_exec": args.n_exec,
                "lead": lead_name(args.lead),
                "backend": args.backend,
                "rt": args.rt,
                "lock_memory": args.lock_memory,
                "load": args.load,
                "paced": PACED.load(std::sync::atomic::Ordering::Relaxed),
                "profile": if cfg!(debug_assertions) { "debug" } else { "release" },
            },
            "complete": outcome.is_ok(),
            "error": outcome.as_ref().err(),
            "results": results.rows,
            "plots": plots.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "plot_errors": plot_errors,
        });
        let text = serde_json::to_string_pretty(&document).map_err(|e| e.to_string())? + "\n";
        std::fs::write(path, text).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        println!("wrote {}", path.display());
    }
    if args.plots.is_some() {
        println!("wrote {} latency histograms:", plots.len());
        for path in &plots {
            println!("  {}", path.display());
        }
    }
    outcome?;
    match plot_errors.first() {
        None => Ok(()),
        Some(first) => Err(format!("{} plots failed: {first}", plot_errors.len())),
    }
}

/// The scenarios `args` selects, in table order; each adds its rows to `results`.
fn bench_scenarios(
    args: &BenchArgs,
    bytes: &[u8],
    reb: &Arc<Reb>,
    results: &mut Results,
) -> Result<(), String> {
    let (iters, warmup) = (args.iters, args.warmup);
    let deadline = Duration::from_micros(args.deadline_us);
    let dims = reb.dims();
    let (rows, d) = (50, dims.hidden_dim);
    let all_threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let wants = |s: Scenario| {
        args.scenario.contains(&s)
            || (args.scenario.contains(&Scenario::All)
                && !matches!(s, Scenario::Controller | Scenario::OrtTop1Gather))
    };
    if wants(Scenario::PolicyChunk) {
        bench_policy_chunk(reb.clone(), iters.clamp(1, 50), warmup.clamp(1, 5), results)?;
    }
    let patch_scenarios = [
        Scenario::PatchNull,
        Scenario::PatchExpert,
        Scenario::PatchExpertBf16,
        Scenario::PatchExpertInt8,
        Scenario::OrtTop1,
        Scenario::OrtTop1Gather,
        Scenario::OrtDense,
        Scenario::ShmRoundtrip,
    ];
    if patch_scenarios.iter().any(|&s| wants(s)) {
        // Every engine is timed on the same hidden states: the first draws the router
        // sends to the Null route and to an expert (the patcher's forced modes time those
        // routes regardless; ONNX Runtime and the sidecar can only follow the router).
        let (null, expert) = routed_hidden_states(reb, rows)?;
        let expert_route = if expert.route == 0 { 1 } else { expert.route };
        let mut peers = Vec::new();
        for (name, variant) in [
            (Scenario::OrtTop1, OnnxVariant::Top1),
            (Scenario::OrtTop1Gather, OnnxVariant::Top1Gather),
            (Scenario::OrtDense, OnnxVariant::Dense),
        ] {
            if wants(name) {
                match ort_peers(bytes, variant, [1, all_threads]) {
                    Ok(found) => peers.extend(found),
                    Err(e) => println!("ort-{}: skipped: {e}", variant.name()),
                }
            }
        }
        let mut action = vec![0.0f32; rows * dims.action_dim];
        let mut time_patch = |results: &mut Results,
                              mode: RouteMode,
                              precision: Precision,
                              threads: usize,
                              z: &[f32]|
         -> Result<(), String> {
            let options = PatcherOptions {
                max_rows: rows,
                max_patch_norm: None,
                route_mode: mode,
                precision,
                threads,
                ..PatcherOptions::default()
            };
            let mut patcher =
                Patcher::with_options(reb.clone(), options).map_err(|e| e.to_string())?;
            let (label, route) = match (mode, precision) {
                (RouteMode::Expert(r), Precision::F32) => ("patch-expert", r),
                (RouteMode::Expert(r), Precision::Bf16) => ("patch-expert-bf16", r),
                (RouteMode::Expert(r), Precision::Int8) => ("patch-expert-int8", r),
                _ => ("patch-null", 0),
            };
            let mut samples = time_calls(iters, warmup, || {
                let action_out = (dims.action_dim > 0).then_some(&mut action[..]);
                patcher
                    .patch(z, rows, d, action_out, None)
                    .map(drop)
                    .map_err(|e| e.to_string())
            })?;
            results.report(label, "failpatch", threads, route, &mut samples, deadline);
            Ok(())
        };
        if wants(Scenario::PatchNull) {
            time_patch(results, RouteMode::Null, Precision::F32, 1, &null.z)?;
        }
        let peers = &mut peers;
        let mut ort = |results: &mut Results, variant, z: &[f32]| {
            time_ort_peers(peers, variant, z, rows, iters, warmup, deadline, results)
        };
        ort(results, OnnxVariant::Top1, &null.z)?;
        ort(results, OnnxVariant::Top1Gather, &null.z)?;
        // One thread, then every core (the expert split across the patcher's workers),
        // beside ONNX Runtime at the same thread counts.
        let mode = RouteMode::Expert(expert_route);
        for threads in [1, all_threads]
            .into_iter()
            .take(1 + usize::from(all_threads > 1))
        {
            if wants(Scenario::PatchExpert) {
                time_patch(results, mode, Precision::F32, threads, &expert.z)?;
            }
            if wants(Scenario::PatchExpertBf16) {
                time_patch(results, mode, Precision::Bf16, threads, &expert.z)?;
            }
            // int8 runs on one thread.
            if wants(Scenario::PatchExpertInt8) && threads == 1 {
                time_patch(results, mode, Precision::Int8, threads, &expert.z)?;
            }
        }
        ort(results, OnnxVariant::Top1, &expert.z)?;
        ort(results, OnnxVariant::Top1Gather, &expert.z)?;
        ort(results, OnnxVariant::Dense, &expert.z)?;
        if wants(Scenario::ShmRoundtrip) {
            bench_shm_roundtrip(bytes, reb, &[&null.z, &expert.z], args, deadline, results)?;
        }
    }
    if wants(Scenario::Controller) {
        bench_controller(reb.clone(), args, results)?;
    }
    Ok(())
}

/// `--lead`: a tick count or "auto".
fn parse_lead(s: &str) -> Result<Lead, String> {
    match s {
        "auto" => Ok(Lead::Auto),
        n => n
            .parse()
            .map(Lead::Ticks)
            .map_err(|_| format!("{n:?} is neither a tick count nor \"auto\"")),
    }
}

/// `--lead` as given.
fn lead_name(lead: Lead) -> String {
    match lead {
        Lead::Ticks(n) => n.to_string(),
        Lead::Auto => "auto".into(),
    }
}

/// The name clap gives `scenario` on the command line.
fn scenario_name(scenario: Scenario) -> String {
    scenario
        .to_possible_value()
        .map_or_else(String::new, |v| v.get_name().to_string())
}

/// Every summary a bench printed, as JSON rows (for `--json`), and each row's samples
/// when they are to be plotted (`--plots`).
#[derive(Default)]
struct Results {
    rows: Vec<serde_json::Value>,
    /// Keep each row's samples for [`Results::write_plots`] (only with `--plots`).
    keep_samples: bool,
    kept: Vec<KeptSamples>,
}

/// The samples of one row of [`Results`], kept for its histogram.
struct KeptSamples {
    /// Index of the row in `Results::rows`.
    row: usize,
    title: String,
    samples: Vec<Duration>,
    deadline: Option<Duration>,
}

impl Results {
    /// Keeps a row that is not a latency summary (e.g. an idle CPU share).
    fn note(&mut self, row: serde_json::Value) {
        self.rows.push(row);
    }

    /// Prints `label: summary  misses N` and keeps a row of `fields` (an object) with
    /// the summary in microseconds.
    fn add(
        &mut self,
        label: &str,
        fields: serde_json::Value,
        samples: &mut [Duration],
        deadline: Option<Duration>,
    ) -> Option<LatencySummary> {
        let s = LatencySummary::from_samples(samples, deadline)?;
        match deadline {
            Some(_) => println!("{label}: {}  misses {}", s.line(), s.misses),
            None => println!("{label}: {}", s.line()),
        }
        let us = |d: Duration| (d.as_secs_f64() * 1e7).round() / 10.0;
        let mut row = fields;
        if let Some(object) = row.as_object_mut() {
            object.insert("label".into(), label.trim().into());
            object.insert("n".into(), s.count.into());
            object.insert("p50_us".into(), us(s.p50).into());
            object.insert("p99_us".into(), us(s.p99).into());
            object.insert("p999_us".into(), us(s.p999).into());
            let ratio = s.p999.as_secs_f64() / s.p50.as_secs_f64().max(1e-12);
            object.insert(
                "p999_over_p50".into(),
                ((ratio * 100.0).round() / 100.0).into(),
            );
            object.insert("max_us".into(), us(s.max).into());
            object.insert("misses".into(), deadline.map(|_| s.misses).into());
            object.insert("deadline_us".into(), deadline.map(us).into());
        }
        if self.keep_samples {
            self.kept.push(KeptSamples {
                row: self.rows.len(),
                title: plot_title(&row, label),
                samples: samples.to_vec(),
                deadline,
            });
        }
        self.rows.push(row);
        Some(s)
    }

    /// Writes one histogram SVG per kept row into `dir` as `NN-title.svg`, adds its path
    /// to the row as `plot`, and frees the samples; returns the paths and the errors.
    fn write_plots(&mut self, dir: &Path) -> (Vec<PathBuf>, Vec<String>) {
        let (mut written, mut errors) = (Vec::new(), Vec::new());
        for kept in std::mem::take(&mut self.kept) {
            let path = dir.join(format!("{:02}-{}.svg", kept.row, file_slug(&kept.title)));
            match write_histogram_svg(&path, &kept.title, &kept.samples, kept.deadline) {
                Ok(()) => {
                    if let Some(object) = self.rows[kept.row].as_object_mut() {
                        object.insert("plot".into(), path.display().to_string().into());
                    }
                    written.push(path);
                }
                Err(e) => {
                    println!("plot: {e}");
                    errors.push(e.to_string());
                }
            }
        }
        (written, errors)
    }

    /// One engine's timed calls of one scenario, against the deadline.
    fn report(
        &mut self,
        scenario: &str,
        engine: &str,
        threads: usize,
        route: u32,
        samples: &mut [Duration],
        deadline: Duration,
    ) {
        let fields = serde_json::json!({
            "scenario": scenario,
            "engine": engine,
            "threads": threads,
            "route": route,
        });
        self.add(
            &bench_label(scenario, threads, route),
            fields,
            samples,
            Some(deadline),
        );
    }
}

/// A row's plot title: its scenario, its engine where the label does not name it, and
/// its label (without a repeated scenario), with runs of spaces collapsed.
fn plot_title(fields: &serde_json::Value, label: &str) -> String {
    let field = |name: &str| fields.get(name).and_then(|v| v.as_str()).unwrap_or("");
    let (scenario, engine) = (field("scenario"), field("engine"));
    let label = label.split_whitespace().collect::<Vec<_>>().join(" ");
    let rest = label.strip_prefix(scenario).unwrap_or(&label).trim();
    let mut parts = vec![scenario];
    if !engine.is_empty() && !rest.split(' ').any(|word| word == engine) {
        parts.push(engine);
    }
    parts.push(rest);
    parts.retain(|p| !p.is_empty());
    parts.join(" ")
}

/// `title` as a file name: lower-case letters, digits and dots, other runs as one `-`.
fn file_slug(title: &str) -> String {
    let mut slug = String::new();
    for c in title.chars() {
        if c.is_ascii_alphanumeric() || c == '.' {
            slug.push(c.to_ascii_lowercase());
        } else if !slug.ends_with('-') {
            slug.push('-');
        }
    }
    slug.trim_matches('-').to_string()
}

/// Multiply-add flops of one expert route on `rows` rows: gate, up (`d -> d_e`) and down
/// (`d_e -> d`), 2 flops per multiply-add.
fn expert_flops(rows: usize, d: usize, d_e: usize) -> f64 {
    (2 * rows * 3 * d * d_e) as f64
}

/// The machine a bench ran on: CPU model and the flags the kernels care about (from
/// /proc/cpuinfo), logical cores, OS kernel release, the patch kernels chosen (f32 and
/// bf16) and one core's measured f32 FMA peak.
fn machine_json(
    patch_kernel: &str,
    patch_bf16_kernel: &str,
    fma_peak_gflops: Option<f64>,
) -> serde_json::Value {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        cpuinfo.lines().find_map(|line| {
            let (key, value) = line.split_once(':')?;
            (key.trim() == name).then(|| value.trim().to_string())
        })
    };
    let flags = field("flags").unwrap_or_default();
    let flags: Vec<&str> = flags
        .split_whitespace()
        .filter(|f| {
            matches!(
                *f,
                "avx2"
                    | "fma"
                    | "f16c"
                    | "avx512f"
                    | "avx512bw"
                    | "avx512_bf16"
                    | "amx_bf16"
                    | "amx_tile"
            )
        })
        .collect();
    let processors = cpuinfo
        .lines()
        .filter(|l| {
            l.split_once(':')
                .is_some_and(|(k, _)| k.trim() == "processor")
        })
        .count();
    serde_json::json!({
        "cpu_model": field("model name"),
        "cpu_flags": flags,
        "logical_cores": processors,
        "available_parallelism": std::thread::available_parallelism().map_or(0, |n| n.get()),
        "os": std::env::consts::OS,
        "arch": std::env::consts::ARCH,
        "os_release": std::fs::read_to_string("/proc/sys/kernel/osrelease").ok().map(|s| s.trim().to_string()),
        "patch_kernel": patch_kernel,
        "patch_bf16_kernel": patch_bf16_kernel,
        "fma_peak_gflops": fma_peak_gflops,
    })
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
    let paced = PACED.load(std::sync::atomic::Ordering::Relaxed);
    let mut samples = Vec::with_capacity(iters);
    for i in 0..warmup + iters {
        let began = Instant::now();
        call()?;
        let took = began.elapsed();
        if i >= warmup {
            samples.push(took);
        }
        if paced {
            std::thread::sleep(took);
        }
    }
    Ok(samples)
}

/// Under `--rt`, [`time_calls`] idles as long as each call took (50 % duty): a SCHED_FIFO
/// thread that runs flat out is stopped by the kernel's RT throttling
/// (`sched_rt_runtime_us`, 950 ms of every second by default) for 50 ms each second,
/// which would show as a 50 ms tail that no real caller (a patch per denoising step
/// between GPU work) sees.
static PACED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// The kernel's RT throttling budget, `sched_rt_runtime_us` (-1 = none), when readable.
fn rt_runtime_us() -> Option<i64> {
    std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us")
        .ok()?
        .trim()
        .parse()
        .ok()
}

/// `name  N thread(s)  route r` in a fixed width, so the summary lines align.
fn bench_label(name: &str, threads: usize, route: u32) -> String {
    let threads = format!("{threads} thread{}", if threads == 1 { "" } else { "s" });
    format!("{name:<17} {threads:<10} route {route:<2}")
}

/// Times every peer of `variant` on `z`, printing the route ONNX Runtime took.
#[allow(clippy::too_many_arguments)]
fn time_ort_peers(
    peers: &mut [OrtPeer],
    variant: OnnxVariant,
    z: &[f32],
    rows: usize,
    iters: usize,
    warmup: usize,
    deadline: Duration,
    results: &mut Results,
) -> Result<(), String> {
    for peer in peers.iter_mut().filter(|p| p.variant == variant) {
        let route = peer.route(z, rows)?;
        let mut samples = time_calls(iters, warmup, || peer.run(z, rows))?;
        let scenario = format!("ort-{}", variant.name());
        results.report(
            &scenario,
            "ort",
            peer.threads,
            route,
            &mut samples,
            deadline,
        );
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
fn bench_policy_chunk(
    reb: Arc<Reb>,
    chunks: usize,
    warmup: usize,
    results: &mut Results,
) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("failpatch-bench-{}", std::process::id()));
    let options = TestPolicyOptions::default();
    write_test_policy(&dir, &options).map_err(|e| e.to_string())?;
    let mut run = || -> Result<(), String> {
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
                let fields = serde_json::json!({
                    "scenario": "policy-chunk",
                    "engine": backend.name(),
                    "metric": label.trim(),
                    "patch_share": patch_share,
                });
                results.add(&format!("  {label}"), fields, samples, None);
            }
        }
        Ok(())
    };
    let result = run();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// Copies `src`'s values into `dst` (the same manifest), without allocating.
fn copy_observation(dst: &mut Observation, src: &Observation) {
    for (d, s) in dst.tensors.iter_mut().zip(&src.tensors) {
        match (&mut d.data, &s.data) {
            (TensorData::F32(d), TensorData::F32(s)) => d.copy_from_slice(s),
            (TensorData::F16(d), TensorData::F16(s)) => d.copy_from_slice(s),
            (TensorData::I64(d), TensorData::I64(s)) => d.copy_from_slice(s),
            (TensorData::I32(d), TensorData::I32(s)) => d.copy_from_slice(s),
            (TensorData::Bool(d), TensorData::Bool(s)) => d.copy_from_slice(s),
            _ => {}
        }
    }
}

/// The replanning controller on the test policy at 50 Hz: an absolute-deadline loop of
/// `ticks` ticks, each pushing a fresh observation and taking the next action.
fn bench_controller(reb: Arc<Reb>, args: &BenchArgs, results: &mut Results) -> Result<(), String> {
    const PERIOD: Duration = Duration::from_millis(20);
    const FIRST_CHUNK_LIMIT: Duration = Duration::from_secs(120);
    let dir = std::env::temp_dir().join(format!("failpatch-bench-ctl-{}", std::process::id()));
    let options = TestPolicyOptions::default();
    write_test_policy(&dir, &options).map_err(|e| e.to_string())?;
    let run = || -> Result<(), String> {
        let policy = load_policy(&dir, &args.backend)?;
        let horizon = policy.manifest().horizon;
        // A few distinct observations, copied into the controller's pooled buffer each
        // tick (so a tick does not allocate and every tick's observation is new data).
        let observations: Vec<Observation> = (0..4)
            .map(|i| synthetic_observation(&policy, 10 + i, options.vocab as i64))
            .collect();
        let patcher = Patcher::new(reb, horizon).map_err(|e| e.to_string())?;
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let worker = ThreadPlacement {
            cpu: Some(cpus - 1),
            fifo_priority: Some(70),
            lock_memory: false,
            hold_cpu_dma_latency: false,
        };
        let controller_options = ControllerOptions {
            n_exec: args.n_exec,
            lead: args.lead,
            worker: if args.rt {
                worker
            } else {
                ThreadPlacement::default()
            },
            ..ControllerOptions::default()
        };
        let mut controller = Controller::new(policy, Some(patcher), controller_options)
            .map_err(|e| e.to_string())?;
        let mut action = vec![0.0f32; controller.action_dim()];
        // Untimed: tick until the first chunk is there.
        let began = Instant::now();
        loop {
            controller
                .push_observation(|o| copy_observation(o, &observations[0]))
                .map_err(|e| e.to_string())?;
            if controller.tick(&mut action) != TickStatus::NotReady {
                break;
            }
            if began.elapsed() > FIRST_CHUNK_LIMIT {
                return Err(format!("controller: no chunk within {FIRST_CHUNK_LIMIT:?}"));
            }
            std::thread::sleep(PERIOD);
        }
        let first_chunk = began.elapsed();
        let before = controller.stats();
        println!(
            "controller [{}]: first chunk after {:.1} ms; {} ticks at 50 Hz ({:.0} s), n_exec {}, lead {}",
            args.backend,
            first_chunk.as_secs_f64() * 1e3,
            args.ticks,
            args.ticks as f64 * PERIOD.as_secs_f64(),
            args.n_exec,
            lead_name(args.lead)
        );
        let mut samples = Vec::with_capacity(args.ticks);
        let mut lateness = Vec::with_capacity(args.ticks);
        let (mut overruns, mut not_ready, mut worst) = (0usize, 0usize, (0usize, Duration::ZERO));
        let start = Instant::now();
        for k in 0..args.ticks {
            let due = start + PERIOD * k as u32;
            let now = Instant::now();
            if now < due {
                std::thread::sleep(due - now);
            }
            let tick_start = Instant::now();
            let late = tick_start.saturating_duration_since(due);
            // Started a whole period late: the loop missed this tick's slot.
            if late >= PERIOD {
                overruns += 1;
            }
            let observation = &observations[k % observations.len()];
            controller
                .push_observation(|o| copy_observation(o, observation))
                .map_err(|e| e.to_string())?;
            if controller.tick(&mut action) == TickStatus::NotReady {
                not_ready += 1;
            }
            let took = tick_start.elapsed();
            if took > worst.1 {
                worst = (k, took);
            }
            samples.push(took);
            lateness.push(late);
        }
        let stats = controller.stats();
        drop(controller);
        let (chunks, misses, holds, errors) = (
            stats.chunks - before.chunks,
            stats.misses - before.misses,
            stats.holds - before.holds,
            stats.errors - before.errors,
        );
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let fields = serde_json::json!({
            "scenario": "controller",
            "engine": args.backend,
            "metric": "tick",
            "rt": args.rt,
            "load": args.load,
            "ticks": args.ticks,
            "period_us": PERIOD.as_micros() as u64,
            "n_exec": args.n_exec,
            "lead": lead_name(args.lead),
            "lead_used": stats.lead,
            "inference_p999_us": stats.inference_p999.as_secs_f64() * 1e6,
            "margin_us": stats.margin_ns as f64 / 1e3,
            "worst_tick": worst.0,
            "worst_tick_us": worst.1.as_secs_f64() * 1e6,
            "overruns": overruns,
            "not_ready_ticks": not_ready,
            "chunks": chunks,
            "chunk_misses": misses,
            "holds": holds,
            "inference_errors": errors,
            "worst_inference_us": stats.worst_inference.as_secs_f64() * 1e6,
            "first_chunk_us": first_chunk.as_secs_f64() * 1e6,
        });
        let placement = if args.rt { "rt" } else { "" };
        let label = format!("controller   {:<10} {placement:<3} tick    ", args.backend);
        results.add(&label, fields, &mut samples, Some(PERIOD));
        let fields = serde_json::json!({
            "scenario": "controller",
            "engine": args.backend,
            "metric": "wake_lateness",
        });
        let label = format!("controller   {:<10} {placement:<3} wake-up ", args.backend);
        results.add(&label, fields, &mut lateness, None);
        println!(
            "controller: worst tick #{} ({:.1} us), {overruns} loop overruns, {chunks} chunks, {misses} chunk misses, {holds} holds, {errors} errors, worst inference {:.1} ms, inference p99.9 {:.1} ms, lead {} ticks, margin {:.1} ms",
            worst.0,
            worst.1.as_secs_f64() * 1e6,
            ms(stats.worst_inference),
            ms(stats.inference_p999),
            stats.lead,
            stats.margin_ns as f64 / 1e6
        );
        Ok(())
    };
    let result = run();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// A child process of this binary; dropping it stops it (SIGTERM, SIGKILL after 3 s) and
/// removes the files it was given.
struct ChildGuard {
    child: std::process::Child,
    remove: Vec<PathBuf>,
}

impl ChildGuard {
    /// Starts `failpatch ARGS` with warnings-only logging. On Linux the child also gets
    /// SIGTERM when this process dies without dropping the guard.
    fn spawn(args: &[&std::ffi::OsStr], stdout: bool, cpu: Option<usize>) -> Result<Self, String> {
        use std::process::Stdio;
        let exe = std::env::current_exe().map_err(|e| format!("cannot find this binary: {e}"))?;
        let mut command = std::process::Command::new(exe);
        command
            .args(args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(if stdout {
                Stdio::piped()
            } else {
                Stdio::null()
            })
            .stderr(Stdio::inherit());
        #[cfg(target_os = "linux")]
        {
            use std::os::unix::process::CommandExt;
            // SAFETY: prctl is async-signal-safe and touches only the child's own state.
            unsafe {
                command.pre_exec(move || {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                    if let Some(cpu) = cpu {
                        // The child and what it execs run on `cpu` only.
                        let mut set: libc::cpu_set_t = std::mem::zeroed();
                        libc::CPU_SET(cpu, &mut set);
                        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
                    }
                    Ok(())
                });
            }
        }
        let child = command
            .spawn()
            .map_err(|e| format!("cannot start a child failpatch: {e}"))?;
        Ok(Self {
            child,
            remove: Vec::new(),
        })
    }

    /// Fails when the child has already exited.
    fn check_running(&mut self, what: &str) -> Result<(), String> {
        match self.child.try_wait() {
            Ok(Some(status)) => Err(format!("{what} exited early ({status})")),
            _ => Ok(()),
        }
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // SAFETY: kill(2) on our own child's pid (not yet reaped, so not reused).
            unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
            let give_up = Instant::now() + Duration::from_secs(3);
            loop {
                match self.child.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < give_up => {
                        std::thread::sleep(Duration::from_millis(10))
                    }
                    _ => {
                        let _ = self.child.kill();
                        let _ = self.child.wait();
                        break;
                    }
                }
            }
        }
        for path in &self.remove {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// `failpatch bench-uds-server`: binds `socket`, says `ready` on stdout, serves one
/// client until it disconnects.
pub(crate) fn bench_uds_server(
    reb_path: &Path,
    socket: &Path,
    max_rows: usize,
) -> Result<(), String> {
    use std::io::Write;
    let reb = Arc::new(Reb::load(reb_path).map_err(|e| format!("{}: {e}", reb_path.display()))?);
    let mut server =
        failpatch::shm::uds::UdsServer::new(reb, max_rows).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_file(socket);
    let listener = std::os::unix::net::UnixListener::bind(socket)
        .map_err(|e| format!("cannot bind {}: {e}", socket.display()))?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "ready").map_err(|e| e.to_string())?;
    out.flush().map_err(|e| e.to_string())?;
    drop(out);
    let (mut stream, _) = listener.accept().map_err(|e| e.to_string())?;
    let result = server.serve(&mut stream).map_err(|e| e.to_string());
    let _ = std::fs::remove_file(socket);
    result
}

/// One timed patch exchange: round trip, and the server's compute.
struct Exchange {
    round_trip: Duration,
    compute: Duration,
    route: u32,
}

/// `failpatch sidecar` and the Unix-socket server as child processes, each sent the same
/// requests (`inputs`, cycled; written untimed where each transport reads them, as the
/// policy has just written Z: into the loaned shared-memory request, `ShmClient::loan`,
/// or into the buffer the socket sends) in alternating blocks of 100, so load changes
/// hit both alike. The deadline runs use `ShmClient::patch` (a copy into the loan).
fn bench_shm_roundtrip(
    bytes: &[u8],
    reb: &Arc<Reb>,
    inputs: &[&[f32]],
    args: &BenchArgs,
    deadline: Duration,
    results: &mut Results,
) -> Result<(), String> {
    use failpatch::shm::uds::UdsClient;
    let (iters, warmup) = (args.iters, args.warmup);
    let (client_cpu, server_cpu) = if args.pin {
        (Some(0), Some(1))
    } else {
        (None, None)
    };
    if let Some(cpu) = client_cpu {
        failpatch::rt::pin_to_cpu(cpu).map_err(|e| format!("--pin: {e}"))?;
    }
    use failpatch::shm::{ShmClient, ShmError};
    use std::io::BufRead;
    const CALL_DEADLINE: Duration = Duration::from_secs(1);
    const START_LIMIT: Duration = Duration::from_secs(30);
    const BLOCK: usize = 100;
    // The client's own compute between arm() and its request (a GPU forward pass).
    const ARM_LEAD: Duration = Duration::from_micros(500);
    const IDLE_MEASURE: Duration = Duration::from_secs(5);
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let dims = reb.dims();
    let (rows, d, a) = (50usize, dims.hidden_dim, dims.action_dim);
    if !reb.has_action_proj() {
        println!("shm-roundtrip: skipped: the REB has no action_proj (the sidecar returns v)");
        return Ok(());
    }
    let pid = std::process::id();
    let reb_path = std::env::temp_dir().join(format!("failpatch-bench-{pid}.reb.safetensors"));
    let socket = std::env::temp_dir().join(format!("failpatch-bench-{pid}.sock"));
    let service = format!("failpatch-bench/{pid}");
    std::fs::write(&reb_path, bytes)
        .map_err(|e| format!("cannot write {}: {e}", reb_path.display()))?;
    let max_rows = rows.to_string();
    let mut sidecar = ChildGuard::spawn(
        &[
            "sidecar".as_ref(),
            "--reb".as_ref(),
            reb_path.as_os_str(),
            "--service".as_ref(),
            service.as_ref(),
            "--max-rows".as_ref(),
            max_rows.as_ref(),
        ],
        false,
        server_cpu,
    )?;
    sidecar.remove.push(reb_path.clone());
    let mut uds_server = ChildGuard::spawn(
        &[
            "bench-uds-server".as_ref(),
            "--reb".as_ref(),
            reb_path.as_os_str(),
            "--socket".as_ref(),
            socket.as_os_str(),
            "--max-rows".as_ref(),
            max_rows.as_ref(),
        ],
        true,
        server_cpu,
    )?;
    uds_server.remove.push(socket.clone());
    // The UDS server has bound its socket once it says so.
    let mut line = String::new();
    let stdout = uds_server
        .child
        .stdout
        .take()
        .ok_or("the UDS server has no stdout")?;
    std::io::BufReader::new(stdout)
        .read_line(&mut line)
        .map_err(|e| e.to_string())?;
    if line.trim() != "ready" {
        uds_server.check_running("the UDS server")?;
        return Err(format!("the UDS server did not start (it said {line:?})"));
    }
    let mut uds = UdsClient::connect(&socket, rows, d, a).map_err(|e| e.to_string())?;
    // The sidecar creates its service after loading the REB: retry until it is there.
    let began = Instant::now();
    let mut shm = loop {
        match ShmClient::open(&service, rows, d) {
            Ok(client) => break client,
            Err(ShmError::Unavailable(_)) if began.elapsed() < START_LIMIT => {
                sidecar.check_running("the sidecar")?;
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => return Err(format!("cannot connect to the sidecar: {e}")),
        }
    };
    let mut staging = vec![0.0f32; rows * d];
    let mut action = [vec![0.0f32; rows * a], vec![0.0f32; rows * a]];
    let mut timeouts = 0usize;
    // `gap`: (idle time before the request, whether to arm() ARM_LEAD before it).
    let mut exchange = |transport: usize,
                        i: usize,
                        timeouts: &mut usize,
                        gap: Option<(Duration, bool)>|
     -> Result<Option<Exchange>, String> {
        let z = inputs[i % inputs.len()];
        if let Some((gap, arm)) = gap {
            std::thread::sleep(gap.saturating_sub(ARM_LEAD));
            if arm {
                shm.arm().map_err(|e| format!("arm: {e}"))?;
            }
            let lead_end = Instant::now() + ARM_LEAD.min(gap);
            while Instant::now() < lead_end {
                std::hint::spin_loop();
            }
        }
        // Z is written where each transport takes it from, untimed (a real caller's copy
        // out of the GPU lands there): into the loaned request (zero-copy), or into the
        // buffer the socket then copies into the kernel.
        if transport == 0 {
            let loan = shm.loan(rows).map_err(|e| format!("loan: {e}"))?;
            for (slot, &v) in loan.iter_mut().zip(z) {
                slot.write(v);
            }
        } else {
            staging.copy_from_slice(z);
        }
        let start = Instant::now();
        let (route, compute) = if transport == 0 {
            // SAFETY: every value of the loan was written just above.
            match unsafe { shm.send_loaned(CALL_DEADLINE, &mut action[0], None) } {
                Ok(p) => (p.route, Duration::from_nanos(p.compute_ns.into())),
                Err(ShmError::Timeout(_)) => {
                    *timeouts += 1;
                    return Ok(None);
                }
                Err(e) => return Err(format!("shm round trip: {e}")),
            }
        } else {
            let p = uds
                .patch(&staging, rows, &mut action[1])
                .map_err(|e| format!("UDS round trip: {e}"))?;
            (p.route, p.compute())
        };
        Ok(Some(Exchange {
            round_trip: start.elapsed(),
            compute,
            route,
        }))
    };
    for transport in 0..2 {
        for i in 0..warmup {
            exchange(transport, i, &mut timeouts, None)?;
        }
    }
    timeouts = 0;
    let mut calls: [Vec<Exchange>; 2] = [Vec::with_capacity(iters), Vec::with_capacity(iters)];
    let mut done = 0;
    while done < iters {
        let n = BLOCK.min(iters - done);
        for (transport, calls) in calls.iter_mut().enumerate() {
            for i in done..done + n {
                if let Some(e) = exchange(transport, i, &mut timeouts, None)? {
                    calls.push(e);
                }
            }
        }
        done += n;
    }
    // The real pattern: one request per denoising step, separated by the GPU's work.
    // Gaps of 1 ms and 20 ms, the socket and shm as they are, and shm with arm() called
    // ARM_LEAD before the request (when the step's forward pass would start).
    let gap_calls = (iters / 10).clamp(20, 200);
    for gap in [Duration::from_millis(1), Duration::from_millis(20)] {
        for (mode, transport, arm) in [("shm", 0, false), ("shm+arm", 0, true), ("uds", 1, false)] {
            let mut transport_only = Vec::with_capacity(gap_calls);
            for i in 0..gap_calls {
                if let Some(e) = exchange(transport, i, &mut timeouts, Some((gap, arm)))? {
                    transport_only.push(e.round_trip.saturating_sub(e.compute));
                }
            }
            let fields = serde_json::json!({
                "scenario": "shm-roundtrip",
                "engine": if transport == 0 { "iceoryx2" } else { "uds" },
                "transport": mode,
                "metric": "transport",
                "gap_us": gap.as_micros() as u64,
                "arm": arm,
                "arm_lead_us": ARM_LEAD.as_micros() as u64,
            });
            let label = format!(
                "shm-roundtrip {mode:<7} gap {:>2} ms transport",
                gap.as_millis()
            );
            results.add(&label, fields, &mut transport_only, None);
        }
    }
    // Both servers computed v from the same REB and the same last input.
    if iters > 0 && timeouts == 0 && action[0] != action[1] {
        return Err("shm-roundtrip: the sidecar and the UDS server returned different v".into());
    }
    // Deadline accuracy: the sidecar is stopped (SIGSTOP), so every call must time out,
    // return within its deadline and leave its outputs untouched.
    // SAFETY: kill(2) on our own child's pid (not yet reaped).
    unsafe { libc::kill(sidecar.child.id() as libc::pid_t, libc::SIGSTOP) };
    let sentinel = -12345.0f32;
    for (budget, calls) in [(200u64, 200usize), (1_000, 100), (4_000, 50)] {
        let budget = Duration::from_micros(budget);
        let mut overshoot = Vec::with_capacity(calls);
        let mut touched = 0usize;
        for i in 0..calls {
            staging.copy_from_slice(inputs[i % inputs.len()]);
            action[0].fill(sentinel);
            let start = Instant::now();
            let r = shm.patch(&staging, rows, budget, &mut action[0], None);
            overshoot.push(start.elapsed().saturating_sub(budget));
            if !matches!(r, Err(ShmError::Timeout(_))) {
                return Err(format!("shm-roundtrip: a stopped sidecar answered: {r:?}"));
            }
            touched += action[0].iter().filter(|&&x| x != sentinel).count().min(1);
        }
        let fields = serde_json::json!({
            "scenario": "shm-roundtrip",
            "engine": "iceoryx2",
            "metric": "deadline_overshoot",
            "call_deadline_us": budget.as_micros() as u64,
            "outputs_touched": touched,
        });
        let label = format!("shm-deadline {:>4} us overshoot", budget.as_micros());
        results.add(&label, fields, &mut overshoot, None);
        if touched > 0 {
            return Err(format!(
                "shm-roundtrip: {touched} timed-out calls wrote their outputs"
            ));
        }
    }
    // SAFETY: as above.
    unsafe { libc::kill(sidecar.child.id() as libc::pid_t, libc::SIGCONT) };
    drop((shm, uds));
    // An idle sidecar must not burn its core: its CPU time over IDLE_MEASURE, from 1 s
    // after the last request.
    let cpu = |pid: u32| -> Option<Duration> {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
        let ticks: u64 =
            fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
        Some(Duration::from_micros(ticks * 1_000_000 / hz))
    };
    let pid = sidecar.child.id();
    if iters < 500 {
        println!("shm-roundtrip: idle CPU not measured (it takes 6 s; needs --iters >= 500)");
    } else if let Some(before) = {
        std::thread::sleep(Duration::from_secs(1));
        cpu(pid)
    } {
        std::thread::sleep(IDLE_MEASURE);
        if let Some(after) = cpu(pid) {
            let percent = 100.0 * (after - before).as_secs_f64() / IDLE_MEASURE.as_secs_f64();
            println!(
                "shm-roundtrip: idle sidecar used {percent:.2} % of a core over {} s (1 s after its last request)",
                IDLE_MEASURE.as_secs()
            );
            results.note(serde_json::json!({
                "scenario": "shm-roundtrip",
                "metric": "idle_cpu_percent",
                "value": percent,
                "window_s": IDLE_MEASURE.as_secs(),
            }));
        }
    }
    let mut routes = [[0u64; failpatch::reb::MAX_ROUTES]; 2];
    for (counts, calls) in routes.iter_mut().zip(&calls) {
        for c in calls {
            if let Some(n) = counts.get_mut(c.route as usize) {
                *n += 1;
            }
        }
    }
    // Null and expert calls differ ~50x in compute: a mixed distribution's percentiles
    // say little, so each route class is summarised on its own.
    type Class = (&'static str, fn(u32) -> bool);
    let classes: [Class; 2] = [("null", |r| r == 0), ("expert", |r| r != 0)];
    for (class, keep) in classes {
        for (transport, calls) in calls.iter().enumerate() {
            let (engine, name) = [("iceoryx2", "shm"), ("uds", "uds")][transport];
            let calls: Vec<&Exchange> = calls.iter().filter(|c| keep(c.route)).collect();
            let mut round_trip: Vec<Duration> = calls.iter().map(|c| c.round_trip).collect();
            let mut compute: Vec<Duration> = calls.iter().map(|c| c.compute).collect();
            let mut transport_only: Vec<Duration> = calls
                .iter()
                .map(|c| c.round_trip.saturating_sub(c.compute))
                .collect();
            let route_counts: serde_json::Map<String, serde_json::Value> = routes[transport]
                .iter()
                .enumerate()
                .filter(|&(r, &n)| n > 0 && keep(r as u32))
                .map(|(r, &n)| (r.to_string(), n.into()))
                .collect();
            for (metric, samples, deadline) in [
                ("round_trip", &mut round_trip, Some(deadline)),
                ("compute", &mut compute, None),
                ("transport", &mut transport_only, None),
            ] {
                let fields = serde_json::json!({
                    "scenario": "shm-roundtrip",
                    "engine": engine,
                    "transport": name,
                    "route_class": class,
                    "metric": metric,
                    "rows": rows,
                    "hidden_dim": d,
                    "action_dim": a,
                    "routes": route_counts,
                    "timeouts": if transport == 0 { Some(timeouts) } else { None },
                    "call_deadline_us": CALL_DEADLINE.as_micros() as u64,
                });
                let label = format!(
                    "shm-roundtrip {name} {class:<6} {:<10}",
                    metric.replace('_', " ")
                );
                results.add(&label, fields, samples, deadline);
            }
        }
    }
    println!(
        "shm-roundtrip: {rows}x{d} f32 request, {rows}x{a} f32 reply; shm timeouts (> {CALL_DEADLINE:?}): {timeouts}; routes taken (route:calls) shm {:?}, uds {:?}",
        routes[0].iter().enumerate().filter(|(_, &n)| n > 0).collect::<Vec<_>>(),
        routes[1].iter().enumerate().filter(|(_, &n)| n > 0).collect::<Vec<_>>()
    );
    drop((sidecar, uds_server));
    Ok(())
}
