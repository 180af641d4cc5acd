//! The closed-loop synthetic world (`failpatch_trainer::sim`): its planted facts hold
//! (the frozen policy is right until it commits in the failure region and then fails, the
//! demonstrator always succeeds, labels mark the first committed chunk), and a REB trained
//! without the Null route never takes it in the runtime.

use candle_core::Device;
use failpatch::reb::Rng;
use failpatch_trainer::eval::Evaluator;
use failpatch_trainer::prep;
use failpatch_trainer::sim::{evaluate_closed_loop, Actor, SimConfig, SimWorld};
use failpatch_trainer::train::{self, TrainConfig, TrainData};

#[test]
fn the_world_is_closed_loop_with_a_planted_failure_region() {
    let world = SimWorld::new(SimConfig::default());
    let c = world.config;
    let (h, d, a) = (c.horizon, c.hidden_dim, c.action_dim);
    let base = evaluate_closed_loop(&world, None, 60, 3).unwrap();
    // Some episodes commit, the others do not; the frozen policy fails exactly those.
    assert!(
        (15..=45).contains(&base.committed),
        "{} of 60 committed",
        base.committed
    );
    assert_eq!(base.committed_successes, 0, "{base:?}");
    assert_eq!(base.uncommitted_successes, base.uncommitted, "{base:?}");
    let mut rng = Rng::new(9);
    for i in 0..20 {
        let task = i % c.tasks;
        let start = world.start(task, c.start_std * rng.normal());
        // The demonstrator's right actions reach the goal, committed or not.
        let demo = world
            .run(task, &start, &mut Actor::Demonstrator, &mut rng, false)
            .unwrap();
        assert!(demo.success, "demonstration {i}: {demo:?}");
        // Before its onset the frozen policy's action is the right one.
        let run = world
            .run(task, &start, &mut Actor::Base, &mut rng, true)
            .unwrap();
        for chunk in 0..run.onset.unwrap_or(c.chunks) {
            let mut v = vec![0f32; a];
            for t in 0..h {
                let z = &run.hidden[(chunk * h + t) * d..(chunk * h + t + 1) * d];
                world.projection.project(z, &mut v);
                let right = &run.right_actions[(chunk * h + t) * a..(chunk * h + t + 1) * a];
                assert!(v.iter().zip(right).all(|(p, q)| (p - q).abs() < 1e-5));
            }
        }
    }
    // Labels: the onset is the first committed chunk; the annotator's is within the jitter.
    let data = world.data(0);
    let region: Vec<usize> = data
        .labels
        .rollouts
        .iter()
        .filter_map(|l| l.failure_onset_chunk)
        .collect();
    assert!(!region.is_empty());
    for (exact, annotated) in data
        .labels
        .rollouts
        .iter()
        .zip(&data.annotator_labels.rollouts)
    {
        if let (Some(e), Some(n)) = (exact.failure_onset_chunk, annotated.failure_onset_chunk) {
            assert!(e.abs_diff(n) <= c.onset_jitter);
        }
        assert_eq!(exact.success, annotated.success);
    }
    let failure_demos = data.demo_failure_region.iter().filter(|&&b| b).count();
    assert!(
        failure_demos > 0 && failure_demos * 10 < data.demos.len(),
        "{failure_demos} of {} demo chunks in the failure region",
        data.demos.len()
    );
}

#[test]
fn no_null_reb_never_takes_the_null_route() {
    let world = SimWorld::new(SimConfig {
        rollouts_per_task: 8,
        demo_episodes_per_task: 4,
        ..SimConfig::default()
    });
    let data = world.data(0);
    let prepared = prep::prepare(&data.rollouts, &data.annotator_labels, 20).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = TrainConfig {
        experts: 2,
        expert_dim: 8,
        steps: 20,
        demo_null_off_steps: 5,
        lr_warmup_steps: 2,
        lr: 3e-3,
        null_route: false,
        checkpoint_every: 0,
        ..TrainConfig::default()
    };
    train::train(
        &TrainData {
            demos: &data.demos,
            rollouts: &data.rollouts,
            prepared: &prepared,
            projection: &world.projection,
        },
        &config,
        &Device::Cpu,
        Some(dir.path()),
    )
    .unwrap();
    let reb = dir.path().join("reb.safetensors");
    let mut evaluator = Evaluator::new(&reb, world.config.horizon).unwrap();
    for i in 0..data.rollouts.num_chunks() {
        let p = evaluator.patch(data.rollouts.chunk(i)).unwrap();
        assert_ne!(p.route, 0, "chunk {i}: {:?}", p.probs);
        assert_eq!(p.probs[0], 0.0);
    }
    let closed = evaluate_closed_loop(&world, Some(&reb), 4, 0).unwrap();
    assert_eq!(closed.nominal_intervention_rate, 1.0);
}
