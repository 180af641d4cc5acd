//! Issue 30's promises at the Rust API: finite inputs give finite outputs or a typed error
//! (huge weights, huge hidden states, an overflowing norm clamp, an overflowing router),
//! absurd sizes are refused before anything is allocated, observations pushed from
//! another thread while one ticks, and a controller that survives a bad observation.

use failpatch::backend::BackendKind;
use failpatch::controller::{Controller, ControllerOptions, Lead, TickStatus};
use failpatch::policy::{Noise, Policy};
use failpatch::reb::{
    reb_bytes, InitOptions, PatchError, Patcher, PatcherError, PatcherOptions, Reb, RouteMode,
    WeightDtype,
};
use failpatch::status::fp_status;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[path = "common/small_policy.rs"]
mod small;

use small::{fill, fill_with_tokens, small_policy};

const D: usize = 64;
const ROWS: usize = 8;

/// A small random REB whose tensors `edit` may change (by name) before loading.
fn reb_with(edit: impl Fn(&str, &mut Vec<f32>)) -> Arc<Reb> {
    let options = InitOptions {
        hidden_dim: D,
        expert_dim: 32,
        num_experts: 2,
        action_dim: 4,
        seed: 3,
        ..InitOptions::default()
    };
    let mut tensors = options.tensors().unwrap();
    for t in &mut tensors {
        edit(&t.name, &mut t.values);
    }
    Arc::new(Reb::from_bytes(&reb_bytes(&tensors, WeightDtype::F32).unwrap()).unwrap())
}

fn patcher(reb: Arc<Reb>, route_mode: RouteMode, max_patch_norm: Option<f32>) -> Patcher {
    Patcher::with_options(
        reb,
        PatcherOptions {
            max_rows: ROWS,
            route_mode,
            max_patch_norm,
            ..PatcherOptions::default()
        },
    )
    .unwrap()
}

fn hidden(scale: f32) -> Vec<f32> {
    (0..ROWS * D)
        .map(|i| scale * (((i * 37) % 101) as f32 / 50.0 - 1.0))
        .collect()
}

/// `v` and `Z'` of a patch.
type Outputs = (Vec<f32>, Vec<f32>);

/// Patches with sentinel-filled outputs: the result, and whether the outputs stayed
/// untouched.
fn patch_checked(p: &mut Patcher, z: &[f32]) -> (Result<Outputs, PatchError>, bool) {
    let (mut v, mut z_out) = (vec![7.5f32; ROWS * 4], vec![7.5f32; ROWS * D]);
    match p.patch(z, ROWS, D, Some(&mut v), Some(&mut z_out)) {
        Ok(_) => (Ok((v, z_out)), false),
        Err(e) => {
            let untouched = v.iter().chain(&z_out).all(|&x| x == 7.5);
            (Err(e), untouched)
        }
    }
}

#[test]
fn huge_expert_weights_are_a_non_finite_error_with_nothing_written() {
    // 3e38 is finite (the loader takes it); the expert's arithmetic overflows.
    let reb = reb_with(|name, values| {
        if name == "experts.1.down.weight" || name == "experts.1.up.weight" {
            values.iter_mut().for_each(|v| *v = 3e38 * v.signum());
        }
    });
    let mut p = patcher(reb, RouteMode::Expert(1), None);
    let (result, untouched) = patch_checked(&mut p, &hidden(1.0));
    match result {
        Err(PatchError::NonFiniteOutput { .. }) => assert!(untouched, "outputs were written"),
        other => panic!("expected NonFiniteOutput, got {other:?}"),
    }
    assert_eq!(
        failpatch::status::fp_status::FP_STATUS_NON_FINITE as i32,
        6,
        "the status the C ABI and the wire report"
    );
}

#[test]
fn huge_hidden_states_give_finite_outputs_or_a_non_finite_error() {
    let reb = reb_with(|_, _| {});
    for route in [RouteMode::Null, RouteMode::Expert(1), RouteMode::Top1] {
        let mut p = patcher(reb.clone(), route, Some(10.0));
        for scale in [1e20f32, 1e30, 3e38] {
            let (result, untouched) = patch_checked(&mut p, &hidden(scale));
            match result {
                Ok((v, z)) => assert!(
                    v.iter().chain(&z).all(|x| x.is_finite()),
                    "{route:?} at {scale:e}: OK with non-finite outputs"
                ),
                Err(e) => {
                    assert!(untouched, "{route:?} at {scale:e}: {e} wrote outputs");
                    let status = failpatch::status::patch_status(&e);
                    assert_eq!(status, fp_status::FP_STATUS_NON_FINITE, "{e}");
                }
            }
        }
    }
}

#[test]
fn the_norm_clamp_of_a_patch_whose_square_overflows_is_the_clamp() {
    // dZ entries ~1e22: finite, but ||dZ||^2 overflows f32. The clamp must bring each row
    // to the limit (it used to compute max / inf = 0 and drop the patch altogether).
    let reb = reb_with(|name, values| {
        if name == "experts.1.down.weight" {
            values.iter_mut().for_each(|v| *v *= 1e24);
        }
    });
    let limit = 2.0f32;
    let mut p = patcher(reb, RouteMode::Expert(1), Some(limit));
    let z = hidden(1.0);
    let mut z_out = vec![0.0f32; ROWS * D];
    let info = p.patch(&z, ROWS, D, None, Some(&mut z_out)).unwrap();
    assert_eq!(info.clamped_rows as usize, ROWS);
    assert!(info.max_delta_norm > 1e20, "{}", info.max_delta_norm);
    for (row_out, row_in) in z_out.chunks_exact(D).zip(z.chunks_exact(D)) {
        let norm: f64 = row_out
            .iter()
            .zip(row_in)
            .map(|(&a, &b)| ((a - b) as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(
            (norm - limit as f64).abs() < 1e-3,
            "patch norm {norm}, limit {limit}"
        );
    }
}

#[test]
fn a_router_that_overflows_is_an_error_never_a_silent_null_route() {
    let reb = reb_with(|name, values| {
        if name == "router.proj.weight" {
            values.iter_mut().for_each(|v| *v = 3e38 * v.signum());
        }
    });
    let mut p = patcher(reb, RouteMode::Top1, None);
    let (result, untouched) = patch_checked(&mut p, &hidden(1.0));
    match result {
        Err(PatchError::NonFiniteOutput { what }) => {
            assert!(what.contains("router"), "{what}");
            assert!(untouched);
        }
        other => panic!("expected a router NonFiniteOutput, got {other:?}"),
    }
}

#[test]
fn absurd_patcher_sizes_are_refused_before_allocating() {
    let reb = reb_with(|_, _| {});
    for rows in [1usize << 40, 1 << 62, usize::MAX] {
        assert!(
            matches!(
                Patcher::new(reb.clone(), rows),
                Err(PatcherError::TooManyRows(r)) if r == rows
            ),
            "max_rows {rows}"
        );
    }
    assert!(Patcher::new(reb, failpatch::reb::MAX_PATCH_ROWS).is_ok());
}

#[test]
fn observations_pushed_from_another_thread_while_one_ticks_are_served_intact() {
    let dir = tempfile::tempdir().unwrap();
    let policy = small_policy(dir.path());
    let mut reference = Policy::load(dir.path(), BackendKind::Tract).unwrap();
    let seed = 40;
    let options = ControllerOptions {
        n_exec: 4,
        lead: Lead::Ticks(2),
        seed,
        ..ControllerOptions::default()
    };
    let mut controller = Controller::new(policy, None, options).unwrap();
    let mut observation = controller.observation_template().clone();
    fill(&mut observation);
    // Every chunk this run can produce: one per seed.
    let chunks: Vec<Vec<f32>> = (0..64)
        .map(|k| {
            reference
                .infer(&observation, Noise::Seed(seed + k), None)
                .unwrap()
                .actions
        })
        .collect();

    let pusher = controller.pusher();
    let stop = Arc::new(AtomicBool::new(false));
    let camera = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut pushes = 0u64;
            while !stop.load(Ordering::Relaxed) {
                pusher
                    .try_push_observation(|o| {
                        fill(o);
                        Ok::<(), ()>(())
                    })
                    .unwrap();
                pushes += 1;
            }
            pushes
        })
    };
    let mut action = [0.0f32; 6];
    let mut fresh = 0;
    let give_up = std::time::Instant::now() + Duration::from_secs(120);
    while std::time::Instant::now() < give_up {
        // Wait for the inference in flight, so the schedule is the test's.
        controller.wait_ready(Duration::from_secs(30));
        // Held is possible here (the camera thread may not have pushed again by the next
        // request): what matters is that every action is one a chunk holds.
        let status = controller.tick(&mut action);
        if status != TickStatus::NotReady {
            fresh += u32::from(status == TickStatus::Ok);
            let known = chunks
                .iter()
                .any(|c| c.chunks_exact(6).any(|row| row == action));
            assert!(known, "{status:?}: an action no chunk holds: {action:?}");
        }
        if controller.stats().chunks >= 40 {
            break;
        }
    }
    stop.store(true, Ordering::Relaxed);
    let pushes = camera.join().unwrap();
    let stats = controller.stats();
    assert!(
        pushes > 0 && fresh > 0,
        "{pushes} pushes, {fresh} fresh ticks"
    );
    assert_eq!(stats.errors, 0, "{stats:?}");
    assert!(stats.chunks >= 40, "{stats:?}");
}

#[test]
fn a_bad_observation_fails_one_inference_and_the_next_good_one_is_served() {
    let dir = tempfile::tempdir().unwrap();
    let policy = small_policy(dir.path());
    let options = ControllerOptions {
        n_exec: 4,
        lead: Lead::Ticks(2),
        ..ControllerOptions::default()
    };
    let mut controller = Controller::new(policy, None, options).unwrap();
    // Token ids far beyond the vocabulary: tract's Gather used to panic on the worker
    // thread, which then died silently.
    controller
        .push_observation(|o| fill_with_tokens(o, 1 << 40))
        .unwrap();
    assert!(!controller.wait_ready(Duration::from_secs(30)));
    let stats = controller.stats();
    assert_eq!(stats.errors, 1, "{stats:?}");
    let error = controller
        .take_inference_error()
        .expect("the failure is reported");
    assert_eq!(stats.last_error, Some(error.status));
    assert_ne!(error.status, fp_status::FP_STATUS_OK);
    assert!(controller.take_inference_error().is_none(), "reported once");

    controller.push_observation(fill).unwrap();
    assert!(
        controller.wait_ready(Duration::from_secs(30)),
        "a good observation after a bad one is served"
    );
    let mut action = [f32::NAN; 6];
    assert_eq!(controller.tick(&mut action), TickStatus::Ok);
    assert!(action.iter().all(|a| a.is_finite()));
    assert_eq!(controller.stats().errors, 1);
}
