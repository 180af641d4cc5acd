//! `Controller::tick` (and pushing an observation into the pooled buffers) performs no
//! heap allocation on the control thread, counted by a thread-local counting allocator;
//! the inference thread may allocate.

use failpatch::backend::BackendKind;
use failpatch::controller::{Controller, ControllerOptions, TickStatus};
use failpatch::policy::{Policy, TensorData};
use failpatch_testkit::{write_test_policy, TestPolicyOptions};
use std::time::{Duration, Instant};

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::allocations;

#[test]
fn ticks_and_pushes_allocate_nothing_on_the_control_thread() {
    let dir = tempfile::tempdir().unwrap();
    let options = TestPolicyOptions::small();
    write_test_policy(dir.path(), &options).unwrap();
    let policy = Policy::load(dir.path(), BackendKind::Tract).unwrap();
    let options = ControllerOptions {
        n_exec: 4,
        lead: 3,
        blend: true,
        seed: 1,
    };
    let mut controller = Controller::new(policy, None, options).unwrap();
    let fill = |obs: &mut failpatch::policy::Observation| {
        for t in &mut obs.tensors {
            if let TensorData::F32(v) = &mut t.data {
                v.iter_mut().for_each(|x| *x = 0.25);
            }
        }
    };
    let mut action = [0.0f32; 6];
    controller.push_observation(fill).unwrap();
    let started = Instant::now();
    while controller.stats().chunks < 3 {
        controller.push_observation(fill).unwrap();
        controller.tick(&mut action);
        std::thread::sleep(Duration::from_millis(2));
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "no chunks: {:?}",
            controller.stats()
        );
    }
    let before = allocations();
    let chunks = controller.stats().chunks;
    for _ in 0..200 {
        controller.push_observation(fill).unwrap();
        let status = controller.tick(&mut action);
        assert_ne!(status, TickStatus::NotReady);
        std::thread::sleep(Duration::from_millis(1));
    }
    let allocations = allocations() - before;
    assert!(
        controller.stats().chunks > chunks,
        "chunks kept switching while counting"
    );
    assert_eq!(
        allocations, 0,
        "ticks and pushes allocated {allocations} times"
    );
}
