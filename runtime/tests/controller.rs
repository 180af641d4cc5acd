//! The replanning controller on the small generated test policy: ticks never block,
//! chunks switch at `n_exec`, late chunks are counted as misses, an exhausted buffer
//! holds the last action, and the actions are the policy's.

use failpatch::backend::BackendKind;
use failpatch::controller::ControllerError;
use failpatch::controller::{Controller, ControllerOptions, Lead, TickStatus};
use failpatch::policy::{Noise, Policy, TensorData};
use failpatch::rt::{RtError, ThreadPlacement};
use std::time::{Duration, Instant};

#[path = "common/caps.rs"]
mod caps;
#[path = "common/small_policy.rs"]
mod small;

use small::{fill, small_policy};

#[test]
fn ticks_follow_the_chunks_and_replan_on_time() {
    let dir = tempfile::tempdir().unwrap();
    let policy = small_policy(dir.path());
    let mut reference = Policy::load(dir.path(), BackendKind::Tract).unwrap();
    let options = ControllerOptions {
        n_exec: 4,
        lead: Lead::Ticks(3),
        blend: false,
        seed: 10,
        ..ControllerOptions::default()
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

    // The first chunk (waited for, as a robot waits before it moves), then ticks that each
    // wait for the inference in flight: the schedule is the test's, not the machine's
    // speed, so no tick may hold and no chunk may miss.
    assert!(
        controller.wait_ready(Duration::from_secs(30)),
        "first chunk"
    );
    assert_eq!(controller.tick(&mut action), TickStatus::Ok);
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
        controller.wait_ready(Duration::from_secs(30));
        statuses.push(controller.tick(&mut action));
    }
    let stats = controller.stats();
    assert!(
        statuses.iter().all(|&s| s == TickStatus::Ok),
        "{statuses:?}"
    );
    // 121 ticks at 4 per chunk: the first chunk and 30 switches.
    assert_eq!(stats.chunks, 31, "one chunk per 4 ticks: {stats:?}");
    assert_eq!(stats.misses, 0, "{stats:?}");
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
        lead: Lead::Ticks(1),
        blend: true,
        seed: 0,
        ..ControllerOptions::default()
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
        lead: Lead::Ticks(4),
        ..ControllerOptions::default()
    };
    assert!(Controller::new(small_policy(dir.path()), None, bad).is_err());
    // An automatic lead needs room for at least one tick.
    let bad = ControllerOptions {
        n_exec: 1,
        lead: Lead::Auto,
        ..ControllerOptions::default()
    };
    assert!(Controller::new(small_policy(dir.path()), None, bad).is_err());
}

/// The scheduling policy and real-time priority of each of this process's threads named
/// `name` (fields 41 and 40 of /proc/self/task/TID/stat). Other tests of this binary run
/// controllers too, so there may be several.
fn thread_scheduling(name: &str) -> Vec<(i64, i64)> {
    let mut found = Vec::new();
    for task in std::fs::read_dir("/proc/self/task").unwrap().flatten() {
        let path = task.path();
        let Ok(comm) = std::fs::read_to_string(path.join("comm")) else {
            continue; // the thread ended meanwhile
        };
        let Ok(stat) = std::fs::read_to_string(path.join("stat")) else {
            continue;
        };
        if comm.trim_end() != name {
            continue;
        }
        // Fields after the parenthesised comm, which may hold spaces: rest[0] is field 3.
        let rest: Vec<&str> = stat
            .rsplit_once(')')
            .unwrap()
            .1
            .split_whitespace()
            .collect();
        found.push((rest[41 - 3].parse().unwrap(), rest[40 - 3].parse().unwrap()));
    }
    found
}

#[test]
fn the_inference_thread_runs_where_and_how_it_is_told_or_says_why_not() {
    let dir = tempfile::tempdir().unwrap();
    let placed = ControllerOptions {
        n_exec: 4,
        lead: Lead::Auto,
        worker: ThreadPlacement {
            cpu: Some(0),
            fifo_priority: Some(10),
            lock_memory: false,
            hold_cpu_dma_latency: false,
        },
        ..ControllerOptions::default()
    };
    // Refused without CAP_SYS_NICE (and RLIMIT_RTPRIO 0): a typed error naming it.
    let refused = std::thread::spawn({
        let policy = small_policy(&dir.path().join("a"));
        move || {
            caps::drop_effective_capability(23);
            caps::with_rtprio_limit_zero(|| Controller::new(policy, None, placed).err())
        }
    })
    .join()
    .unwrap();
    match refused {
        Some(ControllerError::Rt(e @ RtError::NotPermitted { .. })) => {
            assert!(e.to_string().contains("CAP_SYS_NICE"), "{e}")
        }
        other => panic!("expected a refusal naming CAP_SYS_NICE, got {other:?}"),
    }
    // With the capability (root here): the worker runs SCHED_FIFO at 10, and the auto
    // lead stays in 1..n_exec.
    let mut controller = match Controller::new(small_policy(&dir.path().join("b")), None, placed) {
        Ok(c) => c,
        Err(ControllerError::Rt(e @ RtError::NotPermitted { .. })) => {
            panic!("SCHED_FIFO needs CAP_SYS_NICE, which this test run lacks: {e}")
        }
        Err(e) => panic!("{e}"),
    };
    const SCHED_FIFO: i64 = 1;
    let threads = thread_scheduling("failpatch-infer");
    assert!(
        threads.contains(&(SCHED_FIFO, 10)),
        "no inference thread runs SCHED_FIFO at 10: (policy, priority) of each: {threads:?}"
    );
    let mut action = [0.0f32; 6];
    controller.push_observation(fill).unwrap();
    let started = Instant::now();
    while controller.stats().chunks < 4 {
        controller.push_observation(fill).unwrap();
        controller.tick(&mut action);
        std::thread::sleep(Duration::from_millis(1));
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "{:?}",
            controller.stats()
        );
    }
    let stats = controller.stats();
    assert!((1..4).contains(&stats.lead), "auto lead {}", stats.lead);
    assert!(!stats.inference_p999.is_zero() && !stats.tick_period.is_zero());
}

#[test]
fn a_failed_push_requests_nothing_and_keeps_the_previous_observation() {
    let dir = tempfile::tempdir().unwrap();
    let policy = small_policy(dir.path());
    let mut reference = Policy::load(dir.path(), BackendKind::Tract).unwrap();
    let options = ControllerOptions {
        n_exec: 4,
        lead: Lead::Ticks(3),
        seed: 3,
        ..ControllerOptions::default()
    };
    let mut controller = Controller::new(policy, None, options).unwrap();
    // A fill that writes half its data and fails: nothing is requested.
    let half_then_fail = |obs: &mut failpatch::policy::Observation| {
        if let TensorData::F32(v) = &mut obs.tensors[0].data {
            v.iter_mut().for_each(|x| *x = 9.0);
        }
        Err("the camera frame was short")
    };
    let refused = controller.try_push_observation(half_then_fail);
    assert!(matches!(
        refused,
        Err(failpatch::controller::PushError::Fill(_))
    ));
    assert!(
        !controller.wait_ready(Duration::from_millis(50)),
        "a failed push requested"
    );
    // A good push, then a failed one: the chunk is the good observation's.
    controller.push_observation(fill).unwrap();
    assert!(controller.try_push_observation(half_then_fail).is_err());
    assert!(controller.wait_ready(Duration::from_secs(30)));
    let mut action = [0.0f32; 6];
    assert_eq!(controller.tick(&mut action), TickStatus::Ok);
    let mut observation = controller.observation_template().clone();
    fill(&mut observation);
    let want = reference.infer(&observation, Noise::Seed(3), None).unwrap();
    assert_eq!(
        &action[..],
        &want.actions[..6],
        "the good observation's chunk"
    );
}
