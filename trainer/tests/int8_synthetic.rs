//! `Precision::Int8` on a trained REB: the synthetic benchmark's world (planted failure
//! region, `failpatch synth-bench` shapes: d = 16, H = 4, A = 4, K = 8, d_e = 32), trained
//! briefly with the full objective, then every held-out chunk (demos and rollouts)
//! patched Top-1 in f32 and in int8: the routes must agree (the router is f32 in every
//! precision), and dZ, Z' and v = Z' W_v^T + b_v stay within the measured int8 error.

use candle_core::Device;
use failpatch::reb::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use failpatch_trainer::data::FrozenProjection;
use failpatch_trainer::prep;
use failpatch_trainer::synth::{SynthConfig, SynthWorld};
use failpatch_trainer::train::{self, Objective, TrainConfig, TrainData};
use std::sync::Arc;

/// `v = Z' W_v^T + b_v` in f64.
fn actions(p: &FrozenProjection, z: &[f32], rows: usize) -> Vec<f64> {
    let (a, d) = (p.action_dim, p.hidden_dim);
    let mut v = vec![0.0; rows * a];
    for r in 0..rows {
        for o in 0..a {
            v[r * a + o] = p.bias[o] as f64
                + (0..d)
                    .map(|k| z[r * d + k] as f64 * p.weight[o * d + k] as f64)
                    .sum::<f64>();
        }
    }
    v
}

/// Sums of squared errors and of squared references, for relative Frobenius errors.
#[derive(Default)]
struct Tally {
    err: f64,
    norm: f64,
}

impl Tally {
    fn add(&mut self, got: impl Iterator<Item = f64>, want: impl Iterator<Item = f64>) {
        for (g, w) in got.zip(want) {
            self.err += (g - w).powi(2);
            self.norm += w * w;
        }
    }

    fn rel(&self) -> f64 {
        (self.err / self.norm).sqrt()
    }
}

#[test]
fn int8_keeps_the_routes_and_the_patch_of_a_trained_synthetic_reb() {
    let world = SynthWorld::new(SynthConfig::default());
    let (train_split, test_split) = (world.split(0), world.split(1));
    let steps = 900;
    let config = TrainConfig {
        experts: 8,
        expert_dim: 32,
        steps,
        demo_null_off_steps: steps / 6,
        lr_warmup_steps: steps / 30,
        batch: 32,
        lr: 3e-3,
        objective: Objective::Full,
        checkpoint_every: 0,
        log_every: 300,
        ..TrainConfig::default()
    };
    let prepared = prep::prepare(&train_split.rollouts, &train_split.labels, config.knn).unwrap();
    let dir = tempfile::tempdir().unwrap();
    train::train(
        &TrainData {
            demos: &train_split.demos,
            rollouts: &train_split.rollouts,
            prepared: &prepared,
            projection: &world.projection,
        },
        &config,
        &Device::Cpu,
        Some(dir.path()),
    )
    .unwrap();
    let reb = Arc::new(Reb::load(dir.path().join("reb.safetensors")).unwrap());
    let (h, d) = (test_split.demos.horizon, test_split.demos.hidden_dim);
    let patcher = |precision| {
        let options = PatcherOptions {
            max_rows: h,
            route_mode: RouteMode::Top1,
            precision,
            ..PatcherOptions::default()
        };
        Patcher::with_options(reb.clone(), options).unwrap()
    };
    let (mut f32_patcher, mut int8_patcher) = (patcher(Precision::F32), patcher(Precision::Int8));
    let [mut dz, mut zp, mut v, mut v_effect] = <[Tally; 4]>::default();
    let (mut chunks, mut agree, mut patched) = (0, 0, 0);
    let hidden = test_split.demos.hidden.chunks_exact(h * d);
    for z in hidden.chain(test_split.rollouts.hidden.chunks_exact(h * d)) {
        let (mut z32, mut z8) = (vec![0.0; h * d], vec![0.0; h * d]);
        let r32 = f32_patcher
            .patch(z, h, d, None, Some(&mut z32))
            .unwrap()
            .route;
        let r8 = int8_patcher
            .patch(z, h, d, None, Some(&mut z8))
            .unwrap()
            .route;
        chunks += 1;
        agree += usize::from(r32 == r8);
        if r32 == 0 || r32 != r8 {
            continue;
        }
        patched += 1;
        let delta = |zp: &[f32]| -> Vec<f64> {
            zp.iter()
                .zip(z)
                .map(|(&a, &b)| a as f64 - b as f64)
                .collect()
        };
        dz.add(delta(&z8).into_iter(), delta(&z32).into_iter());
        zp.add(z8.iter().map(|&x| x as f64), z32.iter().map(|&x| x as f64));
        let (v8, v32, v0) = (
            actions(&world.projection, &z8, h),
            actions(&world.projection, &z32, h),
            actions(&world.projection, z, h),
        );
        v.add(v8.iter().copied(), v32.iter().copied());
        // The v error against the patch's effect on v.
        v_effect.add(
            v8.iter().zip(&v0).map(|(a, b)| a - b),
            v32.iter().zip(&v0).map(|(a, b)| a - b),
        );
    }
    eprintln!(
        "trained synthetic REB (d {d}, d_e 32, K 8, H {h}), {chunks} held-out chunks, {patched} patched: routes agree {agree}/{chunks}; int8 vs f32 relative Frobenius dZ {:.2e}, Z' {:.2e}, v {:.2e}; v error / patch effect on v {:.2e}",
        dz.rel(),
        zp.rel(),
        v.rel(),
        v_effect.rel()
    );
    assert_eq!(agree, chunks, "the router is f32 in every precision");
    assert!(
        patched > 20,
        "only {patched} chunks were routed to an expert"
    );
    // Measured: dZ 9.0e-3, Z' 6.1e-3, v 8.6e-3, v error / effect 7.5e-3.
    assert!(dz.rel() < 1.5e-2, "dZ {}", dz.rel());
    assert!(
        zp.rel() < 1e-2 && v.rel() < 1.5e-2,
        "Z' {} v {}",
        zp.rel(),
        v.rel()
    );
    assert!(
        v_effect.rel() < 1.5e-2,
        "v vs the patch's effect {}",
        v_effect.rel()
    );
}
