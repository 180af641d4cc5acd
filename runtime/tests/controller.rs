//! The replanning controller on the small generated test policy: ticks never block,
//! chunks switch at `n_exec`, late chunks are counted as misses, an exhausted buffer
//! holds the last action, and the actions are the policy's.

use failpatch::backend::BackendKind;
use failpatch::controller::{Controller, ControllerOptions, TickStatus};
use failpatch::policy::{Noise, Policy, TensorData};
use failpatch_testkit::{write_test_policy, TestPolicyOptions};
use std::time::{Duration, Instant};

fn small_policy(dir: &std::path::Path) -> Policy {
    let options = TestPolicyOptions::small();
    write_test_policy(dir, &options).unwrap();
    Policy::load(dir, BackendKind::Tract).unwrap()
}

fn fill(obs: &mut failpatch::policy::Observation) {
    for t in &mut obs.tensors {
        if let TensorData::F32(v) = &mut t.data {
            v.iter_mut()
                .enumerate()
                .for_each(|(i, x)| *x = ((i % 17) as f32 - 8.0) / 8.0);
        }
        if let TensorData::I64(v) = &mut t.data {
            v.iter_mut()
                .enumerate()
                .for_each(|(i, x)| *x = (i as i64 * 7) % 256);
        }
    }
}

#[test]
fn ticks_follow_the_chunks_and_replan_on_time() {
    let dir = tempfile::tempdir().unwrap();
    let policy = small_policy(dir.path());
    let mut reference = Policy::load(dir.path(), BackendKind::Tract).unwrap();
    let options = ControllerOptions {
        n_exec: 4,
        lead: 3,
        blend: false,
        seed: 10,
    };
    let mut controller = Controller::new(policy, None, options).unwrap();
    assert_eq!(controller.action_dim(), 6);
    let mut action = [f32::NAN; 6];
    assert_eq!(controller.tick(&mut action), TickStatus::NotReady);
    assert!(
        action.iter().all(|a| a.is_nan()),
        "output untouched before the first chunk"
    );
    controller.push_observation(fill).unwrap();

    // Wait (ticking) for the first chunk, then tick at 200 Hz: inference of this policy
    // takes a few milliseconds, far below the 3-tick lead (15 ms).
    let started = Instant::now();
    while controller.tick(&mut action) == TickStatus::NotReady {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "first chunk never came"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut observation = controller.observation_template().clone();
    fill(&mut observation);
    let first = reference
        .infer(&observation, Noise::Seed(10), None)
        .unwrap();
    let matches_a_row = |a: &[f32], chunk: &[f32]| chunk.chunks_exact(6).any(|row| row == a);
    assert!(matches_a_row(&action, &first.actions));
    assert_eq!(
        &action[..],
        &first.actions[..6],
        "a chunk is executed from its first step"
    );
    let mut statuses = Vec::new();
    for _ in 0..120 {
        controller.push_observation(fill).unwrap();
        std::thread::sleep(Duration::from_millis(5));
        statuses.push(controller.tick(&mut action));
    }
    let stats = controller.stats();
    assert!(
        statuses.iter().all(|&s| s == TickStatus::Ok),
        "{statuses:?}"
    );
    assert!(stats.chunks >= 25, "about one chunk per 4 ticks: {stats:?}");
    assert_eq!(stats.holds, 0);
    assert_eq!(stats.errors, 0);
    assert!(stats.worst_inference > Duration::ZERO);
    // Routes are counted when a chunk arrives; one may be waiting for its boundary.
    let null_steps = stats.routes[0];
    assert!(
        null_steps == stats.chunks * 4 || null_steps == (stats.chunks + 1) * 4,
        "no REB: every step is Null: {stats:?}"
    );
    assert_eq!(stats.routes[1..].iter().sum::<u64>(), 0);
    assert_eq!(stats.last_routes_len, 4);
}

#[test]
fn a_late_chunk_is_a_miss_and_an_empty_buffer_holds_the_last_action() {
    let dir = tempfile::tempdir().unwrap();
    let policy = small_policy(dir.path());
    // n_exec = H: the next chunk is only requested at the last steps, and ticks come
    // far faster than inference, so the buffer runs out.
    let options = ControllerOptions {
        n_exec: 8,
        lead: 1,
        blend: true,
        seed: 0,
    };
    let mut controller = Controller::new(policy, None, options).unwrap();
    controller.push_observation(fill).unwrap();
    let mut action = [0.0f32; 6];
    let started = Instant::now();
    while controller.tick(&mut action) == TickStatus::NotReady {
        assert!(started.elapsed() < Duration::from_secs(20));
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut held = None;
    for _ in 0..20 {
        if controller.tick(&mut action) == TickStatus::Held {
            held = Some(action);
            break;
        }
    }
    let held = held.expect("ticking without waiting must exhaust the 8-step buffer");
    let mut again = [0.0f32; 6];
    if controller.tick(&mut again) == TickStatus::Held {
        assert_eq!(again, held, "holding repeats the last action");
    }
    let stats = controller.stats();
    assert!(stats.misses >= 1 && stats.holds >= 1, "{stats:?}");
    // The controller recovers when the next chunk arrives.
    let started = Instant::now();
    loop {
        controller.push_observation(fill).unwrap();
        if controller.tick(&mut action) == TickStatus::Ok {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(20));
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn options_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let bad = ControllerOptions {
        n_exec: 9,
        ..ControllerOptions::default()
    };
    assert!(Controller::new(small_policy(dir.path()), None, bad).is_err());
    let bad = ControllerOptions {
        n_exec: 4,
        lead: 4,
        ..ControllerOptions::default()
    };
    assert!(Controller::new(small_policy(dir.path()), None, bad).is_err());
}
