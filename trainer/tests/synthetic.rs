//! Training on the synthetic benchmark (planted failure region and correction, see
//! `failpatch_trainer::synth`) must show the three effects FailPatch claims, measured on a
//! held-out split through the runtime's own loader and patcher:
//! (a) reliable states stay on the Null route, (b) failure-region states go to experts
//! and their action error falls toward the demonstrations, (c) patched representations
//! move toward the local success prototypes. Also: the trained file loads in the runtime
//! and agrees with the training model, and training is reproducible from its seed.

use candle_core::{Device, Tensor};
use failpatch::reb::{Patcher, Reb};
use failpatch_trainer::eval::{self, EvalReport};
use failpatch_trainer::model::{RebShape, TrainableReb};
use failpatch_trainer::prep;
use failpatch_trainer::synth::{SynthConfig, SynthWorld};
use failpatch_trainer::train::{self, Objective, TrainConfig, TrainData};
use std::path::Path;
use std::sync::Arc;

fn small_config(objective: Objective, steps: usize) -> TrainConfig {
    TrainConfig {
        experts: 4,
        expert_dim: 32,
        steps,
        demo_null_off_steps: steps / 6,
        lr_warmup_steps: steps / 30,
        batch: 32,
        lr: 3e-3,
        objective,
        checkpoint_every: 0,
        log_every: 25,
        ..TrainConfig::default()
    }
}

/// Trains `objective` on the training split and evaluates on the held-out split.
fn train_and_evaluate(objective: Objective, steps: usize, dir: &Path) -> EvalReport {
    let world = SynthWorld::new(SynthConfig::default());
    let (train_split, test_split) = (world.split(0), world.split(1));
    let config = small_config(objective, steps);
    let prepared = prep::prepare(&train_split.rollouts, &train_split.labels, config.knn).unwrap();
    train::train(
        &TrainData {
            demos: &train_split.demos,
            rollouts: &train_split.rollouts,
            prepared: &prepared,
            projection: &world.projection,
        },
        &config,
        &Device::Cpu,
        Some(dir),
    )
    .unwrap();
    let test_prepared =
        prep::prepare(&test_split.rollouts, &test_split.labels, config.knn).unwrap();
    eval::evaluate(
        &dir.join("reb.safetensors"),
        &world.projection,
        &test_split.demos,
        &test_split.rollouts,
        &test_prepared,
        Some(&test_split.demo_failure_region),
    )
    .unwrap()
}

#[test]
fn full_objective_shows_the_three_effects_on_held_out_data() {
    let dir = tempfile::tempdir().unwrap();
    let r = train_and_evaluate(Objective::Full, 900, dir.path());
    eprintln!("{r:#?}");
    let failure = r.demos_failure_region.unwrap();
    let nominal = r.demos_nominal.unwrap();
    // (a) reliable states keep the base behaviour.
    assert!(r.plus_chunks > 100, "{}", r.plus_chunks);
    assert!(
        r.plus_intervention_rate <= 0.05,
        "H+ intervention rate {}",
        r.plus_intervention_rate
    );
    assert!(
        nominal.expert_rate <= 0.05,
        "nominal demos patched: {}",
        nominal.expert_rate
    );
    // (b) failure-region states are routed to experts and their action error falls.
    assert!(r.minus_chunks > 50, "{}", r.minus_chunks);
    assert!(
        r.minus_expert_rate >= 0.9,
        "H- expert rate {}",
        r.minus_expert_rate
    );
    assert!(
        failure.expert_rate >= 0.9,
        "failure demos expert rate {}",
        failure.expert_rate
    );
    assert!(
        failure.error_patched < 0.1 * failure.error_base,
        "failure-region action error {} -> {}",
        failure.error_base,
        failure.error_patched
    );
    // ... without hurting the nominal demos (they stay on Null, so their error is the base's).
    assert!(nominal.error_patched <= nominal.error_base * 1.05 + 1e-6);
    // (c) patched representations move toward the success prototypes.
    assert!(
        r.minus_distance_patched < 0.5 * r.minus_distance_base,
        "prototype distance {} -> {}",
        r.minus_distance_base,
        r.minus_distance_patched
    );
    // Redirect is what moves them there: demonstrations alone fix the actions but leave
    // the representation farther from the prototypes.
    let demo_dir = tempfile::tempdir().unwrap();
    let demo_only = train_and_evaluate(Objective::DemoOnly, 900, demo_dir.path());
    eprintln!("demo-only: {demo_only:#?}");
    assert!(
        r.minus_distance_patched < 0.8 * demo_only.minus_distance_patched,
        "prototype distance after patching: full {} vs demo-only {}",
        r.minus_distance_patched,
        demo_only.minus_distance_patched
    );
    // The run wrote its artefacts.
    for file in ["reb.safetensors", "loss.csv", "loss.svg", "config.json"] {
        assert!(dir.path().join(file).is_file(), "{file}");
    }
    let csv = std::fs::read_to_string(dir.path().join("loss.csv")).unwrap();
    assert!(csv.starts_with("step,total,expert,router_demo,preserve,redirect,trust,"));
    assert!(csv.lines().count() > 10);
}

#[test]
fn trained_reb_loads_in_the_runtime_and_matches_the_training_model() {
    let world = SynthWorld::new(SynthConfig::default());
    let split = world.split(0);
    let prepared = prep::prepare(&split.rollouts, &split.labels, 20).unwrap();
    let config = small_config(Objective::Full, 120);
    let outcome = train::train(
        &TrainData {
            demos: &split.demos,
            rollouts: &split.rollouts,
            prepared: &prepared,
            projection: &world.projection,
        },
        &config,
        &Device::Cpu,
        None,
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("reb.safetensors");
    outcome.model.save(&path).unwrap();
    let reb = Arc::new(Reb::load(&path).unwrap());
    let dims = reb.dims();
    assert_eq!(
        (
            dims.hidden_dim,
            dims.expert_dim,
            dims.num_experts,
            dims.action_dim
        ),
        (16, 32, 4, 4)
    );
    let (h, d, a) = (
        split.demos.horizon,
        split.demos.hidden_dim,
        split.demos.action_dim,
    );
    let mut patcher = Patcher::new(reb, h).unwrap();
    let model = &outcome.model;
    let mut routes_seen = std::collections::BTreeSet::new();
    for i in (0..split.demos.len()).step_by(7) {
        let chunk = split.demos.chunk(i);
        let z = Tensor::from_vec(chunk.to_vec(), (1, h, d), &Device::Cpu).unwrap();
        let logits = model.router_logits(&z.mean(1).unwrap()).unwrap();
        let probs: Vec<f32> = candle_nn::ops::softmax_last_dim(&logits)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let route = probs
            .iter()
            .enumerate()
            .fold(
                (0, f32::NEG_INFINITY),
                |b, (k, &p)| if p > b.1 { (k, p) } else { b },
            )
            .0;
        let patched = if route == 0 {
            z.clone()
        } else {
            (&z + &model.residuals(&z).unwrap()[route - 1]).unwrap()
        };
        let v: Vec<f32> = model
            .project(&patched)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let mut out = vec![0f32; h * a];
        let info = patcher.patch(chunk, h, d, Some(&mut out), None).unwrap();
        assert_eq!(info.route as usize, route, "chunk {i}");
        routes_seen.insert(route);
        for (k, (&p, &q)) in probs.iter().zip(&info.probs).enumerate() {
            assert!((p - q).abs() < 1e-5, "chunk {i} route {k}: {p} vs {q}");
        }
        for (x, y) in v.iter().zip(&out) {
            assert!(
                (x - y).abs() <= 1e-4 * (1.0 + x.abs()),
                "chunk {i}: {x} vs {y}"
            );
        }
    }
    assert!(
        routes_seen.len() >= 2,
        "only routes {routes_seen:?} were exercised"
    );
}

#[test]
fn fresh_reb_is_the_identity_and_training_is_reproducible() {
    let world = SynthWorld::new(SynthConfig::default());
    let shape = RebShape {
        hidden_dim: 16,
        expert_dim: 32,
        experts: 4,
        action_dim: 4,
    };
    let fresh = TrainableReb::new(shape, &world.projection, 3, &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fresh.safetensors");
    fresh.save(&path).unwrap();
    let split = world.split(0);
    let mut patcher = Patcher::new(Arc::new(Reb::load(&path).unwrap()), 4).unwrap();
    let chunk = split.demos.chunk(0);
    let mut z_out = vec![0f32; chunk.len()];
    patcher.patch(chunk, 4, 16, None, Some(&mut z_out)).unwrap();
    assert_eq!(
        z_out, chunk,
        "zero-initialised down projections must leave Z unchanged"
    );

    let prepared = prep::prepare(&split.rollouts, &split.labels, 20).unwrap();
    let run = |seed: u64| {
        let config = TrainConfig {
            seed,
            ..small_config(Objective::Full, 40)
        };
        let out = train::train(
            &TrainData {
                demos: &split.demos,
                rollouts: &split.rollouts,
                prepared: &prepared,
                projection: &world.projection,
            },
            &config,
            &Device::Cpu,
            None,
        )
        .unwrap();
        let file = dir
            .path()
            .join(format!("seed{seed}-{}.safetensors", rand_suffix()));
        out.model.save(&file).unwrap();
        (tensors(&file), out.log)
    };
    let (a, log_a) = run(7);
    let (b, log_b) = run(7);
    let (c, _) = run(8);
    assert_eq!(a.len(), 4 + 3 * 4 + 2);
    // (Compared tensor by tensor: the header's metadata map has no fixed order.)
    assert!(a == b, "the same seed must give the same REB, bit for bit");
    assert_eq!(log_a, log_b);
    assert!(a != c, "another seed must give another REB");
}

/// Every tensor of a safetensors file: name -> (shape, bytes), sorted by name.
fn tensors(path: &Path) -> std::collections::BTreeMap<String, (Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    file.tensors()
        .into_iter()
        .map(|(name, view)| (name, (view.shape().to_vec(), view.data().to_vec())))
        .collect()
}

fn rand_suffix() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}
