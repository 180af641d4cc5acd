//! `failpatch demo`: FailPatch on the embedded default, with no files and no network.
//!
//! The planted failure: the generated pi0.5-shaped test policy (H 50, A 32, d 1024, N 10)
//! sees a distractor in its camera image (a bright or a dark square) and produces another
//! chunk than for the same scene without it, which is the chunk it should produce. The
//! demo derives a REB for that failure from the frozen policy itself, in a few seconds:
//! - the router is a linear discriminant (LDA, shrunk covariance) of the pooled,
//!   layer-normed hidden states, exactly the features the REB's router sees, with one
//!   class per route: clean scenes -> Null, each distractor -> its own expert; the Null
//!   bias is then raised until held-out clean scenes stay on Null;
//! - each expert keeps random gate and up projections and fits its down projection by
//!   ridge regression to the hidden-state correction `Z_clean - Z_distracted`, collected
//!   along the clean flow trajectories of the training scenes.
//!
//! Then, on held-out scenes, each chunk runs unpatched and patched (the same noise), and
//! the demo prints its routes, how much the patch changed it, its error against the clean
//! scene's chunk and its deadline margin at 50 Hz.

use super::{synthetic_observation, Rng};
use failpatch::backend::BackendKind;
use failpatch::kernels::{Kernel, PackedGateUp, PackedMatrix};
use failpatch::policy::{Noise, Observation, Policy, TensorData};
use failpatch::reb::{reb_bytes, NamedTensor, WeightDtype};
use failpatch::{Patcher, Reb};
use failpatch_testkit::{write_test_policy, TestPolicyOptions};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What `failpatch demo` runs.
pub(crate) struct DemoOptions {
    /// Held-out scenes shown (each clean and with every distractor).
    pub scenes: usize,
    /// Scenes the REB is derived from.
    pub train_scenes: usize,
    /// Expert bottleneck width d_e.
    pub expert_dim: usize,
}

/// A square painted into every image of the observation: the planted failure.
struct Distractor {
    name: &'static str,
    value: f32,
    /// In the image's top-left corner (else its bottom-right one), `MARGIN` pixels in.
    top_left: bool,
}

const DISTRACTORS: [Distractor; 2] = [
    Distractor {
        name: "bright square",
        value: 1.0,
        top_left: true,
    },
    Distractor {
        name: "dark square",
        value: -1.0,
        top_left: false,
    },
];
/// Side of the distractor square, pixels.
const SQUARE: usize = 88;
/// Distance of the distractor from the image border, pixels.
const MARGIN: usize = 16;
/// Control period of the robot (50 Hz) and the lead a chunk has: it must be ready within
/// `LEAD_TICKS` periods of its observation, while the previous chunk is still executing.
const PERIOD: Duration = Duration::from_millis(20);
const LEAD_TICKS: u32 = 5;
/// Seeds of the held-out scenes start here (training scenes use 0..train_scenes).
const TEST_SEED: u64 = 1_000;
/// LayerNorm epsilon of the REB's router (contract 1 default).
const LN_EPS: f32 = 1e-5;

pub(crate) fn demo(options: &DemoOptions) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("failpatch-demo-{}", std::process::id()));
    let policy_options = TestPolicyOptions::default();
    write_test_policy(&dir, &policy_options).map_err(|e| e.to_string())?;
    let result = demo_in(&dir, options, policy_options.vocab as i64);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn demo_in(dir: &Path, options: &DemoOptions, vocab: i64) -> Result<(), String> {
    if options.scenes == 0 || options.train_scenes < 2 {
        return Err("demo: --scenes must be >= 1 and --train-scenes >= 2".into());
    }
    let mut policy = Policy::load(dir, BackendKind::Tract).map_err(|e| e.to_string())?;
    let m = policy.manifest().clone();
    println!(
        "failpatch {} demo: the pi0.5-shaped test policy (H = {}, A = {}, d = {}, N = {} denoising steps, tract)",
        failpatch::VERSION,
        m.horizon,
        m.action_dim,
        m.hidden_dim,
        m.num_steps
    );
    println!(
        "planted failure: a {}x{} {} or {} in the camera image changes the chunk the policy produces for a scene",
        SQUARE, SQUARE, DISTRACTORS[0].name, DISTRACTORS[1].name
    );

    let began = Instant::now();
    let data = collect(&mut policy, 0..options.train_scenes as u64, vocab)?;
    let collected = began.elapsed();
    let reb = derive_reb(&data, m.hidden_dim, options.expert_dim, &policy)?;
    let reb = Arc::new(Reb::from_bytes(&reb).map_err(|e| e.to_string())?);
    let dims = reb.dims();
    println!(
        "REB derived from {} training scenes in {:.1} s ({:.1} s of policy steps): K = {} experts (d_e = {}, {} expert parameters), kernel {}",
        options.train_scenes,
        began.elapsed().as_secs_f64(),
        collected.as_secs_f64(),
        dims.num_experts,
        dims.expert_dim,
        dims.expert_params(),
        reb.kernel().name()
    );
    let mut patcher = Patcher::new(reb, m.horizon).map_err(|e| e.to_string())?;

    let budget = PERIOD * LEAD_TICKS;
    println!(
        "\nheld-out scenes: routes per denoising step (0 = Null), how much the patch changed the chunk, and its error\nagainst the clean scene's chunk (RMS over normalised actions); deadline: {} ms (lead {LEAD_TICKS} ticks at 50 Hz)",
        budget.as_millis()
    );
    let mut tally = Tally::default();
    for scene in 0..options.scenes as u64 {
        let seed = TEST_SEED + scene;
        let clean = synthetic_observation(&policy, seed, vocab);
        let noise = noise(seed, m.horizon * m.action_dim);
        let reference = policy
            .infer(&clean, Noise::Given(&noise), None)
            .map_err(|e| e.to_string())?;
        let kinds =
            std::iter::once(("clean", None)).chain(DISTRACTORS.iter().map(|d| (d.name, Some(d))));
        for (kind, distractor) in kinds {
            let observation = match distractor {
                Some(d) => with_distractor(&clean, d),
                None => clean.clone(),
            };
            let base = policy
                .infer(&observation, Noise::Given(&noise), None)
                .map_err(|e| e.to_string())?;
            let patched = policy
                .infer(&observation, Noise::Given(&noise), Some(&mut patcher))
                .map_err(|e| e.to_string())?;
            let change = max_abs_diff(&patched.actions, &base.actions);
            let base_err = rms_diff(&base.actions_normalized, &reference.actions_normalized);
            let patched_err = rms_diff(&patched.actions_normalized, &reference.actions_normalized);
            let time = patched.timings.total;
            let margin = budget.as_secs_f64() - time.as_secs_f64();
            let routes: String = patched.routes.iter().map(|r| r.to_string()).collect();
            println!(
                "  scene {scene} {kind:<13} routes {routes}  changed by {change:.4}  error {base_err:.4} -> {patched_err:.4}  chunk {:.1} ms, margin {:+.1} ms",
                time.as_secs_f64() * 1e3,
                margin * 1e3
            );
            tally.add(distractor.is_some(), &patched.routes, base_err, patched_err);
            tally.worst_chunk = tally.worst_chunk.max(time);
        }
    }
    tally.print(budget);
    Ok(())
}

/// What the held-out chunks did, summed.
#[derive(Default)]
struct Tally {
    /// Steps on the Null route, and all steps, of clean chunks.
    clean_null: (usize, usize),
    /// Steps on an expert route, and all steps, of distracted chunks.
    distracted_expert: (usize, usize),
    /// Sums of the base and patched errors of distracted chunks, and their count.
    errors: (f64, f64),
    distracted_chunks: usize,
    worst_chunk: Duration,
}

impl Tally {
    fn add(&mut self, distracted: bool, routes: &[u32], base_err: f32, patched_err: f32) {
        if distracted {
            self.distracted_expert.0 += routes.iter().filter(|&&r| r != 0).count();
            self.distracted_expert.1 += routes.len();
            self.errors.0 += base_err as f64;
            self.errors.1 += patched_err as f64;
            self.distracted_chunks += 1;
        } else {
            self.clean_null.0 += routes.iter().filter(|&&r| r == 0).count();
            self.clean_null.1 += routes.len();
        }
    }

    fn print(&self, budget: Duration) {
        let pct = |(a, b): (usize, usize)| 100.0 * a as f64 / b.max(1) as f64;
        println!(
            "\nclean chunks kept the Null route on {:.0} % of steps (unchanged: the base policy); chunks with a distractor took an expert on {:.0} % of steps",
            pct(self.clean_null),
            pct(self.distracted_expert)
        );
        println!(
            "with a distractor, the error against the clean chunk fell from {:.4} to {:.4} on average ({:.0} % less); worst chunk {:.1} ms of the {} ms deadline",
            self.errors.0 / self.distracted_chunks.max(1) as f64,
            self.errors.1 / self.distracted_chunks.max(1) as f64,
            100.0 * (1.0 - self.errors.1 / self.errors.0.max(f64::MIN_POSITIVE)),
            self.worst_chunk.as_secs_f64() * 1e3,
            budget.as_millis()
        );
    }
}

/// The noise of a scene's chunk, the same for every variant of the scene.
fn noise(seed: u64, len: usize) -> Vec<f32> {
    let mut rng = Rng(seed.wrapping_mul(0xD1B5_4A32_D192_ED03) | 1);
    (0..len).map(|_| rng.normal()).collect()
}

/// `observation` with the distractor painted into every image (`[1, C, S, S]`).
fn with_distractor(observation: &Observation, d: &Distractor) -> Observation {
    let mut observation = observation.clone();
    for t in &mut observation.tensors {
        let [_, c, s, w] = t.shape[..] else { continue };
        let side = SQUARE;
        if !t.name.starts_with("image") || s.min(w) < side + 2 * MARGIN {
            continue;
        }
        let (y0, x0) = match d.top_left {
            true => (MARGIN, MARGIN),
            false => (s - MARGIN - side, w - MARGIN - side),
        };
        let paint = |set: &mut dyn FnMut(usize)| {
            for ch in 0..c {
                for y in y0..y0 + side {
                    for x in x0..x0 + side {
                        set((ch * s + y) * w + x);
                    }
                }
            }
        };
        match &mut t.data {
            TensorData::F32(v) => paint(&mut |i| v[i] = d.value),
            TensorData::F16(v) => {
                let bits = half::f16::from_f32(d.value).to_bits();
                paint(&mut |i| v[i] = bits)
            }
            _ => {}
        }
    }
    observation
}

/// Training data for the REB: router features per route class, and per expert the
/// distracted hidden-state rows with their corrections.
struct FitData {
    /// `features[route]`: pooled, layer-normed hidden states (d each).
    features: Vec<Vec<Vec<f32>>>,
    /// `rows[expert - 1]`: (Z rows, target dZ rows), row-major `[n, d]`.
    rows: Vec<(Vec<f32>, Vec<f32>)>,
}

/// Runs the clean flow of each training scene, and the step graph of each distracted
/// variant at the clean trajectory's states, so the correction is what would bring the
/// distracted chunk back onto the clean one.
fn collect(
    policy: &mut Policy,
    seeds: std::ops::Range<u64>,
    vocab: i64,
) -> Result<FitData, String> {
    let m = policy.manifest().clone();
    let (h, a, d, n) = (m.horizon, m.action_dim, m.hidden_dim, m.num_steps);
    let mut data = FitData {
        features: vec![Vec::new(); DISTRACTORS.len() + 1],
        rows: vec![(Vec::new(), Vec::new()); DISTRACTORS.len()],
    };
    let (mut z, mut v) = (vec![0.0f32; h * d], vec![0.0f32; h * a]);
    let dt = -1.0 / n as f32;
    let e = |e: failpatch::policy::PolicyError| e.to_string();
    for seed in seeds {
        let clean = synthetic_observation(policy, seed, vocab);
        let mut x = noise(seed, h * a);
        let (mut states, mut clean_z) = (Vec::new(), Vec::new());
        policy.run_prefix(&clean).map_err(e)?;
        for i in 0..n {
            let t = 1.0 - i as f32 / n as f32;
            states.push(x.clone());
            policy
                .step_hidden_states(&clean, &x, t, &mut z)
                .map_err(e)?;
            policy.project(&z, &mut v).map_err(e)?;
            x.iter_mut().zip(&v).for_each(|(x, v)| *x += dt * v);
            data.features[0].push(router_features(&z, h, d));
            clean_z.push(z.clone());
        }
        for (k, distractor) in DISTRACTORS.iter().enumerate() {
            let observation = with_distractor(&clean, distractor);
            policy.run_prefix(&observation).map_err(e)?;
            for (i, state) in states.iter().enumerate() {
                let t = 1.0 - i as f32 / n as f32;
                policy
                    .step_hidden_states(&observation, state, t, &mut z)
                    .map_err(e)?;
                data.features[k + 1].push(router_features(&z, h, d));
                let (inputs, targets) = &mut data.rows[k];
                inputs.extend_from_slice(&z);
                targets.extend(clean_z[i].iter().zip(&z).map(|(c, z)| c - z));
            }
        }
    }
    Ok(data)
}

/// What the router sees: `LN(mean over rows of Z)` (unit affine).
fn router_features(z: &[f32], h: usize, d: usize) -> Vec<f32> {
    let mut pooled = vec![0.0f32; d];
    for row in z.chunks_exact(d).take(h) {
        pooled
            .iter_mut()
            .zip(row)
            .for_each(|(p, x)| *p += x / h as f32);
    }
    let mean = pooled.iter().sum::<f32>() / d as f32;
    let var = pooled.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / d as f32;
    let inv = 1.0 / (var + LN_EPS).sqrt();
    pooled.iter().map(|x| (x - mean) * inv).collect()
}

/// The REB file for `data`: LDA router, one ridge-fitted expert per distractor, and the
/// policy's frozen projection as `action_proj`.
fn derive_reb(data: &FitData, d: usize, d_e: usize, policy: &Policy) -> Result<Vec<u8>, String> {
    let k = data.rows.len();
    let (router_w, router_b) = calibrated_router(&data.features, d)?;
    let mut tensors = vec![
        NamedTensor::new("router.norm.weight", vec![d], vec![1.0; d]),
        NamedTensor::new("router.norm.bias", vec![d], vec![0.0; d]),
        NamedTensor::new("router.proj.weight", vec![k + 1, d], router_w),
        NamedTensor::new("router.proj.bias", vec![k + 1], router_b),
    ];
    let mut rng = failpatch::reb::Rng::new(0xFA11);
    for (e, (inputs, targets)) in data.rows.iter().enumerate() {
        let scale = 1.0 / (d as f32).sqrt();
        let gate: Vec<f32> = (0..d_e * d).map(|_| rng.normal() * scale).collect();
        let up: Vec<f32> = (0..d_e * d).map(|_| rng.normal() * scale).collect();
        let down = fit_down(inputs, targets, &gate, &up, d, d_e)?;
        let name = |part: &str| format!("experts.{}.{part}.weight", e + 1);
        tensors.push(NamedTensor::new(name("gate"), vec![d_e, d], gate));
        tensors.push(NamedTensor::new(name("up"), vec![d_e, d], up));
        tensors.push(NamedTensor::new(name("down"), vec![d, d_e], down));
    }
    let a = policy.manifest().action_dim;
    let (w_v, b_v) = projection(policy, d, a)?;
    tensors.push(NamedTensor::new("action_proj.weight", vec![a, d], w_v));
    tensors.push(NamedTensor::new("action_proj.bias", vec![a], b_v));
    reb_bytes(&tensors, WeightDtype::F32).map_err(|e| e.to_string())
}

/// `W_v` `[A, d]` and `b_v` `[A]` of the policy, read back through its projection.
fn projection(policy: &Policy, d: usize, a: usize) -> Result<(Vec<f32>, Vec<f32>), String> {
    let h = policy.manifest().horizon;
    let mut z = vec![0.0f32; h * d];
    let mut v = vec![0.0f32; h * a];
    policy.project(&z, &mut v).map_err(|e| e.to_string())?;
    let bias = v[..a].to_vec();
    let mut weight = vec![0.0f32; a * d];
    // Row r of Z is the unit vector e_j for j = r, r + h, ...: h columns per call.
    for start in (0..d).step_by(h) {
        z.iter_mut().for_each(|x| *x = 0.0);
        let cols = (d - start).min(h);
        for r in 0..cols {
            z[r * d + start + r] = 1.0;
        }
        policy.project(&z, &mut v).map_err(|e| e.to_string())?;
        for r in 0..cols {
            for o in 0..a {
                weight[o * d + start + r] = v[r * a + o] - bias[o];
            }
        }
    }
    Ok((weight, bias))
}

/// The router: LDA ([`fit_router`]) on the first three quarters of the scenes, then the
/// Null route's bias raised until every clean sample of the last quarter (held out from
/// the fit) stays on Null: a patch that fires on a nominal chunk costs more than one that
/// misses a step of a failing one (the base policy is the fallback).
fn calibrated_router(features: &[Vec<Vec<f32>>], d: usize) -> Result<(Vec<f32>, Vec<f32>), String> {
    let split = |class: &Vec<Vec<f32>>| class.len() * 3 / 4;
    let fit: Vec<Vec<Vec<f32>>> = features.iter().map(|c| c[..split(c)].to_vec()).collect();
    let (weight, mut bias) = fit_router(&fit, d)?;
    let logits = |f: &[f32], bias: &[f32]| -> Vec<f32> {
        weight
            .chunks_exact(d)
            .zip(bias)
            .map(|(w, b)| w.iter().zip(f).map(|(w, x)| w * x).sum::<f32>() + b)
            .collect()
    };
    // The largest lead of an expert over Null on held-out clean samples.
    let lead = features[0][split(&features[0])..]
        .iter()
        .map(|f| {
            let l = logits(f, &bias);
            l[1..].iter().fold(f32::MIN, |m, &x| m.max(x)) - l[0]
        })
        .fold(f32::MIN, f32::max);
    if lead > 0.0 {
        bias[0] += 1.1 * lead;
    }
    Ok((weight, bias))
}

/// Linear discriminant analysis with equal priors: `logit_c = f . S^-1 mu_c -
/// mu_c . S^-1 mu_c / 2`, with S the pooled within-class covariance shrunk towards its
/// mean variance (the features outnumber the samples).
fn fit_router(features: &[Vec<Vec<f32>>], d: usize) -> Result<(Vec<f32>, Vec<f32>), String> {
    let means: Vec<Vec<f64>> = features
        .iter()
        .map(|class| {
            let mut mu = vec![0.0f64; d];
            for f in class {
                mu.iter_mut().zip(f).for_each(|(m, x)| *m += *x as f64);
            }
            mu.iter_mut().for_each(|m| *m /= class.len() as f64);
            mu
        })
        .collect();
    let count: usize = features.iter().map(Vec::len).sum();
    let mut cov = vec![0.0f64; d * d];
    let mut centred = vec![0.0f64; d];
    for (class, mu) in features.iter().zip(&means) {
        for f in class {
            centred
                .iter_mut()
                .zip(f.iter().zip(mu))
                .for_each(|(c, (x, m))| *c = *x as f64 - m);
            for i in 0..d {
                let ci = centred[i];
                let row = &mut cov[i * d..i * d + i + 1];
                row.iter_mut()
                    .zip(&centred[..=i])
                    .for_each(|(s, cj)| *s += ci * cj);
            }
        }
    }
    let denom = (count - features.len()).max(1) as f64;
    let trace: f64 = (0..d).map(|i| cov[i * d + i]).sum::<f64>() / denom;
    let shrink = 0.2 * trace / d as f64 + 1e-6;
    for i in 0..d {
        for j in 0..=i {
            cov[i * d + j] /= denom;
        }
        cov[i * d + i] += shrink;
    }
    let chol = cholesky(&mut cov, d)?;
    let (mut weight, mut bias) = (Vec::new(), Vec::new());
    for mu in &means {
        let a = chol.solve(mu);
        weight.extend(a.iter().map(|&x| x as f32));
        bias.push((-0.5 * a.iter().zip(mu).map(|(a, m)| a * m).sum::<f64>()) as f32);
    }
    Ok((weight, bias))
}

/// The down projection `[d, d_e]` of one expert: ridge regression of the targets `dZ` on
/// the expert's hidden layer `phi = SiLU(Z G^T) * (Z U^T)`, computed by the same kernel the
/// patch uses.
fn fit_down(
    inputs: &[f32],
    targets: &[f32],
    gate: &[f32],
    up: &[f32],
    d: usize,
    d_e: usize,
) -> Result<Vec<f32>, String> {
    let rows = inputs.len() / d;
    let kernel = Kernel::detect();
    let mut phi = vec![0.0f32; rows * d_e];
    kernel.swiglu(
        inputs,
        rows,
        &PackedGateUp::pack(gate, up, d_e, d),
        &mut phi,
    );
    // phi^T [d_e, rows] and dZ^T [d, rows]: Gram matrices as x W^T products.
    let phi_t = transpose(&phi, rows, d_e);
    let targets_t = transpose(targets, rows, d);
    let mut gram = vec![0.0f32; d_e * d_e];
    kernel.matmul(
        &phi_t,
        d_e,
        &PackedMatrix::pack(&phi_t, d_e, rows),
        None,
        &mut gram,
    );
    let mut cross = vec![0.0f32; d_e * d];
    kernel.matmul(
        &phi_t,
        d_e,
        &PackedMatrix::pack(&targets_t, d, rows),
        None,
        &mut cross,
    );
    let mut a: Vec<f64> = gram.iter().map(|&x| x as f64).collect();
    let ridge = 1e-3 * (0..d_e).map(|i| a[i * d_e + i]).sum::<f64>() / d_e as f64 + 1e-9;
    (0..d_e).for_each(|i| a[i * d_e + i] += ridge);
    let chol = cholesky(&mut a, d_e)?;
    // W = A^-1 cross, [d_e, d]; down[r][j] = W[j][r].
    let mut down = vec![0.0f32; d * d_e];
    let mut column = vec![0.0f64; d_e];
    for r in 0..d {
        (0..d_e).for_each(|j| column[j] = cross[j * d + r] as f64);
        let w = chol.solve(&column);
        (0..d_e).for_each(|j| down[r * d_e + j] = w[j] as f32);
    }
    Ok(down)
}

fn transpose(x: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = x[r * cols + c];
        }
    }
    out
}

/// The lower-triangular Cholesky factor of a symmetric positive definite matrix.
struct Cholesky {
    l: Vec<f64>,
    n: usize,
}

/// Factors the lower triangle of `a` (`[n, n]`, row-major) in place.
fn cholesky(a: &mut [f64], n: usize) -> Result<Cholesky, String> {
    for j in 0..n {
        let (done, rest) = a.split_at_mut(j * n);
        let row_j = &mut rest[..n];
        for k in 0..j {
            let row_k = &done[k * n..k * n + k + 1];
            let dot: f64 = row_j[..k].iter().zip(&row_k[..k]).map(|(x, y)| x * y).sum();
            row_j[k] = (row_j[k] - dot) / row_k[k];
        }
        let diag = row_j[j] - row_j[..j].iter().map(|x| x * x).sum::<f64>();
        if diag <= 0.0 || !diag.is_finite() {
            return Err(format!("demo: matrix not positive definite at {j}"));
        }
        row_j[j] = diag.sqrt();
    }
    Ok(Cholesky { l: a.to_vec(), n })
}

impl Cholesky {
    /// `x` with `L L^T x = b`.
    fn solve(&self, b: &[f64]) -> Vec<f64> {
        let (l, n) = (&self.l, self.n);
        let mut y = b.to_vec();
        for i in 0..n {
            let dot: f64 = (0..i).map(|k| l[i * n + k] * y[k]).sum();
            y[i] = (y[i] - dot) / l[i * n + i];
        }
        for i in (0..n).rev() {
            let dot: f64 = (i + 1..n).map(|k| l[k * n + i] * y[k]).sum();
            y[i] = (y[i] - dot) / l[i * n + i];
        }
        y
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn rms_diff(a: &[f32], b: &[f32]) -> f32 {
    let sum: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
    (sum / a.len().max(1) as f64).sqrt() as f32
}
