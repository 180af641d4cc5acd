//! `Controller::tick` (and pushing an observation into the pooled buffers) performs no
//! heap allocation on the control thread, and the chunk path (`Policy::infer_into`:
//! prefix, N steps, N patches, W_v, unnormalisation) none after its first chunk, counted
//! by a thread-local counting allocator. The chunk path runs on the analytic C plugin,
//! which allocates nothing per call (and C's malloc is not Rust's allocator anyway), so
//! every allocation counted is the runtime's; tract and ONNX Runtime allocate inside their
//! own graph calls.

use failpatch::backend::BackendKind;
use failpatch::controller::{Controller, ControllerOptions, Lead, TickStatus};
use failpatch::policy::{Chunk, Noise, Observation, Policy, TensorData};
use failpatch::reb::InitOptions;
use failpatch::{PatcherOptions, Precision, Reb};
use failpatch_testkit::analytic::{self, analytic_config, write_analytic_policy};
use failpatch_testkit::{write_test_policy, TestPolicyOptions};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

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
        lead: Lead::Ticks(3),
        blend: true,
        seed: 1,
        ..ControllerOptions::default()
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
    // Ticks that wait for the inference in flight (Controller::wait_ready): chunks switch
    // every n_exec ticks whatever the machine's speed.
    while controller.stats().chunks < 3 {
        controller.push_observation(fill).unwrap();
        assert!(
            controller.wait_ready(Duration::from_secs(30)),
            "{:?}",
            controller.stats()
        );
        controller.tick(&mut action);
    }
    let before = allocations();
    let chunks = controller.stats().chunks;
    for _ in 0..40 {
        controller.push_observation(fill).unwrap();
        controller.wait_ready(Duration::from_secs(30));
        let status = controller.tick(&mut action);
        assert_eq!(status, TickStatus::Ok);
    }
    let allocations = allocations() - before;
    assert_eq!(
        controller.stats().chunks,
        chunks + 10,
        "a chunk every 4 ticks while counting"
    );
    assert_eq!(
        allocations, 0,
        "ticks and pushes allocated {allocations} times"
    );
}

#[test]
fn the_chunk_path_allocates_nothing_after_its_first_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let policy_dir = dir.path().join("analytic");
    write_analytic_policy(&policy_dir);
    let library = dir.path().join("libanalytic.so");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    analytic::gcc_plugin(&root, "examples/plugins/analytic_policy.c", &[], &library);
    let location = format!("{}?{}", library.display(), analytic_config());
    let mut policy = Policy::load_plugin(&policy_dir, &location).unwrap();
    let init = InitOptions {
        hidden_dim: analytic::D,
        expert_dim: 16,
        num_experts: 3,
        action_dim: 0,
        seed: 4,
        null_bias: 0.0,
        ..InitOptions::default()
    };
    let reb = Arc::new(Reb::from_bytes(&init.to_bytes().unwrap()).unwrap());
    let mut observation = Observation::zeros(&policy.manifest().observation);
    for t in &mut observation.tensors {
        if let TensorData::F32(v) = &mut t.data {
            v.iter_mut()
                .enumerate()
                .for_each(|(i, x)| *x = (i % 7) as f32 * 0.1);
        }
    }
    for precision in [Precision::F32, Precision::Bf16, Precision::Int8] {
        let options = PatcherOptions {
            precision,
            ..PatcherOptions::default()
        };
        let mut patcher = policy.patcher(reb.clone(), options).unwrap();
        let mut chunk = Chunk::for_manifest(policy.manifest());
        policy
            .infer_into(&observation, Noise::Seed(1), Some(&mut patcher), &mut chunk)
            .unwrap();
        let before = allocations();
        let mut routes = [0usize; 4];
        for seed in 0..6 {
            policy
                .infer_into(
                    &observation,
                    Noise::Seed(seed),
                    Some(&mut patcher),
                    &mut chunk,
                )
                .unwrap();
            chunk.routes.iter().for_each(|&r| routes[r as usize] += 1);
        }
        let allocations = allocations() - before;
        assert_eq!(
            allocations, 0,
            "{precision:?}: six chunks allocated {allocations} times"
        );
        // The reused chunk is the chunk `infer` makes, and experts ran (not only Null).
        let fresh = policy
            .infer(&observation, Noise::Seed(5), Some(&mut patcher))
            .unwrap();
        assert_eq!(fresh.actions, chunk.actions, "{precision:?}");
        assert_eq!(fresh.routes, chunk.routes, "{precision:?}");
        assert_eq!(chunk.routes.len(), analytic::N);
        assert!(
            routes[1..].iter().sum::<usize>() > 0,
            "{precision:?}: only the Null route ran ({routes:?}): the expert path was not counted"
        );
    }
}
