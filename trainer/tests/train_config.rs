//! The optimisation defaults of the paper (issue 16, item 3), the learning-rate schedule
//! (linear warm-up, then cosine or constant) and the split of the global batch over the
//! demo / H+ / H- branches.

use failpatch_trainer::train::{BatchSplit, LrSchedule, TrainConfig};

#[test]
fn defaults_are_the_papers() {
    let c = TrainConfig::default();
    assert_eq!(c.steps, 30_000);
    assert_eq!(c.demo_null_off_steps, 5_000);
    assert_eq!(c.batch, 32);
    assert_eq!(c.lr, 2.5e-5);
    assert_eq!(c.weight_decay, 1e-10);
    assert_eq!(c.grad_clip, 1.0);
    assert_eq!(c.seed, 42);
    assert_eq!(
        (c.demo_temperature_start, c.demo_temperature_end),
        (1.0, 0.2)
    );
    assert_eq!((c.experts, c.expert_dim, c.knn), (8, 704, 20));
    // Our choice where the paper is silent (openpi's pi0.5 recipe).
    assert_eq!(c.lr_schedule, LrSchedule::Cosine);
    assert_eq!(c.lr_warmup_steps, 1_000);
    assert_eq!(c.lr_end_factor, 0.1);
    assert_eq!(c.batch_split.sizes(32, true, true).unwrap(), [16, 8, 8]);
}

#[test]
fn warm_up_leaves_null_out_of_the_demo_target_for_5k_steps() {
    let c = TrainConfig::default();
    assert!(!c.schedule(0).demo_null_target);
    assert!(!c.schedule(4_999).demo_null_target);
    assert!(c.schedule(5_000).demo_null_target);
    assert!(c.schedule(29_999).demo_null_target);
    assert_eq!(c.schedule(0).demo_temperature, 1.0);
    assert!((c.schedule(29_999).demo_temperature - 0.2).abs() < 1e-12);
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * b.abs().max(1e-30)
}

#[test]
fn cosine_schedule_warms_up_linearly_then_decays_to_the_end_value() {
    let c = TrainConfig::default();
    let (peak, w) = (2.5e-5, 1_000);
    // Linear warm-up from peak / (W + 1) to the peak at step W.
    assert!(close(c.lr_at(0), peak / 1_001.0));
    assert!(close(c.lr_at(499), peak * 500.0 / 1_001.0));
    assert!(close(c.lr_at(w - 1), peak * 1_000.0 / 1_001.0));
    assert!(close(c.lr_at(w), peak));
    // Half-way through the decay: the mean of the peak and the end value.
    let mid = w + (30_000 - w) / 2;
    assert!(close(c.lr_at(mid), 0.5 * (peak + 2.5e-6)));
    // It reaches 2.5e-6 at the end of the run (and stays there past it).
    assert!((c.lr_at(29_999) - 2.5e-6).abs() < 1e-12);
    assert!(close(c.lr_at(30_000), 2.5e-6));
    assert!(close(c.lr_at(40_000), 2.5e-6));
    // Increasing during warm-up, non-increasing after.
    let lrs: Vec<f64> = (0..30_000).map(|s| c.lr_at(s)).collect();
    assert!(lrs[..=w].windows(2).all(|p| p[1] > p[0]));
    assert!(lrs[w..].windows(2).all(|p| p[1] <= p[0]));
}

#[test]
fn constant_schedule_and_no_warm_up() {
    let c = TrainConfig {
        lr: 1e-3,
        lr_schedule: LrSchedule::Constant,
        lr_warmup_steps: 10,
        steps: 100,
        ..TrainConfig::default()
    };
    assert!(close(c.lr_at(0), 1e-3 / 11.0));
    assert!(close(c.lr_at(10), 1e-3));
    assert!(close(c.lr_at(99), 1e-3));
    let flat = TrainConfig {
        lr_warmup_steps: 0,
        ..c.clone()
    };
    assert!((0..100).all(|s| flat.lr_at(s) == 1e-3));
    let cosine = TrainConfig {
        lr_schedule: LrSchedule::Cosine,
        lr_end_factor: 0.0,
        ..flat
    };
    assert_eq!(cosine.lr_at(0), 1e-3);
    assert!(cosine.lr_at(99) < 1e-6);
}

#[test]
fn global_batch_split_over_the_branches() {
    let split = BatchSplit::default();
    assert_eq!(split.to_string(), "2:1:1");
    assert_eq!("2:1:1".parse::<BatchSplit>().unwrap(), split);
    // Every step draws exactly the global batch.
    for batch in 3..100 {
        let s = split.sizes(batch, true, true).unwrap();
        assert_eq!(s.iter().sum::<usize>(), batch, "{batch}: {s:?}");
        assert!(s.iter().all(|&n| n >= 1), "{batch}: {s:?}");
    }
    assert_eq!(split.sizes(8, true, true).unwrap(), [4, 2, 2]);
    assert_eq!(split.sizes(4, true, true).unwrap(), [2, 1, 1]);
    // Largest remainder, ties to the earlier branch: 30 * (1/2, 1/4, 1/4) = 15, 7.5, 7.5.
    assert_eq!(split.sizes(30, true, true).unwrap(), [15, 8, 7]);
    // A branch that is off gives its share to the others.
    assert_eq!(split.sizes(32, false, false).unwrap(), [32, 0, 0]);
    assert_eq!(split.sizes(32, true, false).unwrap(), [21, 11, 0]);
    let thirds: BatchSplit = "1:1:1".parse().unwrap();
    assert_eq!(thirds.sizes(32, true, true).unwrap(), [11, 11, 10]);
    // Errors: too small a batch, a zero share for a branch that is on, bad text.
    assert!(split.sizes(2, true, true).unwrap_err().contains("no chunk"));
    let no_plus: BatchSplit = "1:0:1".parse().unwrap();
    assert!(no_plus.sizes(32, true, true).unwrap_err().contains("H+"));
    assert_eq!(no_plus.sizes(32, false, true).unwrap(), [16, 0, 16]);
    for bad in ["2:1", "2:1:1:1", "a:1:1", "-1:1:1", ""] {
        assert!(bad.parse::<BatchSplit>().is_err(), "{bad:?}");
    }
}

#[test]
fn the_ablation_ladder_turns_terms_off() {
    use failpatch_trainer::loss::LossWeights;
    use failpatch_trainer::train::Objective;
    let w = LossWeights::default();
    let on = |o: Objective| {
        let a = o.apply(w);
        [a.lambda_p != 0.0, a.lambda_r != 0.0, a.lambda_t != 0.0]
    };
    assert_eq!(on(Objective::DemoOnly), [false, false, false]);
    assert_eq!(on(Objective::Preserve), [true, false, false]);
    assert_eq!(on(Objective::Redirect), [false, true, false]);
    assert_eq!(on(Objective::Trust), [false, false, true]);
    assert_eq!(on(Objective::PreserveRedirect), [true, true, false]);
    assert_eq!(on(Objective::Full), [true, true, true]);
    for o in Objective::ALL {
        assert_eq!(Objective::from_name(o.name()), Some(o));
        assert_eq!(
            o.apply(w).lambda_rd,
            w.lambda_rd,
            "the demo branch is always on"
        );
    }
}
