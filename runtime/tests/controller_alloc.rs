//! `Controller::tick` (and pushing an observation into the pooled buffers) performs no
//! heap allocation on the control thread, counted by a thread-local counting allocator;
//! the inference thread may allocate.

use failpatch::backend::BackendKind;
use failpatch::controller::{Controller, ControllerOptions, TickStatus};
use failpatch::policy::test_policy::{write_test_policy, TestPolicyOptions};
use failpatch::policy::{Policy, TensorData};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::{Duration, Instant};

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; only counts on the calling thread.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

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
    let before = ALLOCATIONS.with(Cell::get);
    let chunks = controller.stats().chunks;
    for _ in 0..200 {
        controller.push_observation(fill).unwrap();
        let status = controller.tick(&mut action);
        assert_ne!(status, TickStatus::NotReady);
        std::thread::sleep(Duration::from_millis(1));
    }
    let allocations = ALLOCATIONS.with(Cell::get) - before;
    assert!(
        controller.stats().chunks > chunks,
        "chunks kept switching while counting"
    );
    assert_eq!(
        allocations, 0,
        "ticks and pushes allocated {allocations} times"
    );
}
