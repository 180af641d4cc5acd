//! The whole pipeline on the generated pi0.5-shaped test policy (small shapes, tract):
//! raw episodes -> `failpatch cache` (demos and rollouts) -> `failpatch train` -> the
//! runtime's `failpatch run --reb` patches with the trained REB; `failpatch trace` draws
//! the route traces of the rollouts.

#[path = "../../runtime/tests/common/bins.rs"]
mod bins;

use failpatch::backend::BackendKind;
use failpatch::policy::{ElemType, Observation, Policy, TensorData};
use failpatch::reb::Rng;
use failpatch_testkit::{write_test_policy, TestPolicyOptions};
use failpatch_trainer::data::{DemoSet, Labels, RolloutLabel, RolloutSet};
use safetensors::tensor::TensorView;
use safetensors::Dtype;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn ok(out: Output) -> String {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn trainer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_failpatch-trainer"))
}

/// Per-chunk observation bytes for every input: random values of the manifest's dtype.
fn random_observation(policy: &Policy, rng: &mut Rng) -> Observation {
    let mut obs = Observation::zeros(&policy.manifest().observation);
    for t in &mut obs.tensors {
        match &mut t.data {
            TensorData::F32(v) => v.iter_mut().for_each(|x| *x = rng.normal()),
            TensorData::I64(v) => v
                .iter_mut()
                .for_each(|x| *x = (rng.next_u64() % 100) as i64),
            TensorData::I32(v) => v
                .iter_mut()
                .for_each(|x| *x = (rng.next_u64() % 100) as i32),
            TensorData::Bool(v) => v.iter_mut().enumerate().for_each(|(i, x)| *x = i % 5 != 4),
            TensorData::F16(v) => v
                .iter_mut()
                .for_each(|x| *x = half::f16::from_f32(rng.normal()).to_bits()),
        }
    }
    obs
}

fn bytes(data: &TensorData) -> Vec<u8> {
    match data {
        TensorData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        TensorData::F16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        TensorData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        TensorData::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        TensorData::Bool(v) => v.iter().map(|&b| b as u8).collect(),
    }
}

fn dtype(e: ElemType) -> Dtype {
    match e {
        ElemType::F32 => Dtype::F32,
        ElemType::F16 => Dtype::F16,
        ElemType::I64 => Dtype::I64,
        ElemType::I32 => Dtype::I32,
        ElemType::Bool => Dtype::BOOL,
    }
}

/// Writes a raw episode (see `failpatch_trainer::cache`).
fn write_episode(
    path: &Path,
    observations: &[Observation],
    actions: Option<&[f32]>,
    meta: &[(&str, &str)],
    h: usize,
    a: usize,
) {
    let c = observations.len();
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (i, t) in observations[0].tensors.iter().enumerate() {
        let mut shape = vec![c];
        shape.extend(&t.shape);
        let data: Vec<u8> = observations
            .iter()
            .flat_map(|o| bytes(&o.tensors[i].data))
            .collect();
        owned.push((
            format!("obs.{}", t.name),
            dtype(t.data.dtype()),
            shape,
            data,
        ));
    }
    if let Some(actions) = actions {
        owned.push((
            "actions".into(),
            Dtype::F32,
            vec![c, h, a],
            actions.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ));
    }
    owned.push((
        "frames".into(),
        Dtype::U8,
        vec![c, 8, 8, 3],
        vec![128u8; c * 8 * 8 * 3],
    ));
    let views: Vec<(&str, TensorView<'_>)> = owned
        .iter()
        .map(|(n, d, s, b)| (n.as_str(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let meta: HashMap<String, String> = meta
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    safetensors::serialize_to_file(views, Some(meta), path).unwrap();
}

fn failpatch() -> PathBuf {
    bins::failpatch_cli()
}

#[test]
fn cache_train_and_patch_on_the_test_policy() {
    let dir = tempfile::tempdir().unwrap();
    let policy_dir = dir.path().join("policy");
    write_test_policy(&policy_dir, &TestPolicyOptions::small()).unwrap();
    let mut policy = Policy::load(&policy_dir, BackendKind::Tract).unwrap();
    let m = policy.manifest().clone();
    let (h, a, d) = (m.horizon, m.action_dim, m.hidden_dim);
    let mut rng = Rng::new(11);

    // Two demonstrations (tasks "pick" and "place") of 3 chunks, four rollouts of 4 chunks.
    let mut demo_files = Vec::new();
    let mut demo_obs = Vec::new();
    let mut demo_actions = Vec::new();
    for (i, task) in ["pick", "place"].iter().enumerate() {
        let obs: Vec<Observation> = (0..3)
            .map(|_| random_observation(&policy, &mut rng))
            .collect();
        let actions: Vec<f32> = (0..3 * h * a).map(|_| 0.5 * rng.normal()).collect();
        let path = dir.path().join(format!("demo{i}.safetensors"));
        write_episode(&path, &obs, Some(&actions), &[("task", task)], h, a);
        demo_files.push(path);
        demo_obs.push(obs);
        demo_actions.push(actions);
    }
    let mut rollout_files = Vec::new();
    let mut rollout_obs = Vec::new();
    for (i, (task, success)) in [("pick", "1"), ("pick", "0"), ("place", "1"), ("place", "0")]
        .iter()
        .enumerate()
    {
        let obs: Vec<Observation> = (0..4)
            .map(|_| random_observation(&policy, &mut rng))
            .collect();
        let path = dir.path().join(format!("rollout{i}.safetensors"));
        write_episode(
            &path,
            &obs,
            None,
            &[("task", task), ("success", success)],
            h,
            a,
        );
        rollout_files.push(path);
        rollout_obs.push(obs);
    }

    let demos_path = dir.path().join("demos.safetensors");
    let out = trainer()
        .args(["cache", "--kind", "demos", "--draws", "2", "--policy"])
        .arg(&policy_dir)
        .arg("--out")
        .arg(&demos_path)
        .arg("--episodes")
        .args(&demo_files)
        .output()
        .unwrap();
    ok(out.clone());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("12/12 chunks"),
        "progress bar"
    );
    let demos = DemoSet::load(&demos_path).unwrap();
    assert_eq!(
        (
            demos.len(),
            demos.horizon,
            demos.hidden_dim,
            demos.action_dim
        ),
        (12, h, d, a)
    );
    assert_eq!(
        demos.task,
        vec![0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1],
        "names get ids in sorted order: pick 0, place 1"
    );
    assert_eq!(demos.source_chunk, vec![0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]);
    // Each cached entry is the step graph's output at its recorded flow time t (pi0.5's
    // training distribution, 0.999 Beta(1.5, 1) + 0.001) with x_t = t * eps + (1 - t) * a
    // and target eps - a: recover eps from the target and check the recorded t reproduces
    // the cached hidden states; the two draws of a chunk differ.
    assert_eq!(demos.flow_time.len(), 12);
    for (e, (obs, actions)) in demo_obs.iter().zip(&demo_actions).enumerate() {
        for c in 0..3 {
            let act = &actions[c * h * a..(c + 1) * h * a];
            let [i, j] = [(e * 3 + c) * 2, (e * 3 + c) * 2 + 1];
            assert!(demos.flow_time[i] != demos.flow_time[j]);
            assert!(demos.target_of(i) != demos.target_of(j));
            for i in [i, j] {
                let t = demos.flow_time[i];
                assert!((0.001..=1.0).contains(&t), "t = {t}");
                let x: Vec<f32> = demos
                    .target_of(i)
                    .iter()
                    .zip(act)
                    .map(|(u, a)| t * (u + a) + (1.0 - t) * a)
                    .collect();
                let mut z = vec![0f32; h * d];
                policy.hidden_states(&obs[c], &x, t, &mut z).unwrap();
                assert!(
                    z.iter()
                        .zip(demos.chunk(i))
                        .all(|(p, q)| (p - q).abs() <= 1e-4 * (1.0 + p.abs())),
                    "demo entry {i} is not the step graph's output at its flow time {t}"
                );
            }
        }
    }

    let rollouts_path = dir.path().join("rollouts.safetensors");
    ok(trainer()
        .args(["cache", "--kind", "rollouts", "--policy"])
        .arg(&policy_dir)
        .arg("--out")
        .arg(&rollouts_path)
        .arg("--episodes")
        .args(&rollout_files)
        .output()
        .unwrap());
    let rollouts = RolloutSet::load(&rollouts_path).unwrap();
    assert_eq!(rollouts.num_chunks(), 16);
    assert_eq!(rollouts.rollout_task, vec![0, 0, 1, 1]);
    assert_eq!(rollouts.rollout_success, vec![true, false, true, false]);
    assert_eq!(
        rollouts.chunk_index,
        vec![0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3]
    );
    // Step 0: t = 1 and x = the chunk's noise; the hidden states differ per chunk.
    assert_ne!(rollouts.chunk(0), rollouts.chunk(1));

    let labels = Labels::new(
        (0..4)
            .map(|r| RolloutLabel {
                rollout: r,
                success: r % 2 == 0,
                reliable_success: (r % 2 == 0).then_some(true),
                failure_onset_chunk: (r % 2 == 1).then_some(2),
                confidence: 0.9,
                failure_type: String::new(),
                notes: String::new(),
            })
            .collect(),
    );
    let labels_path = dir.path().join("labels.json");
    labels.save(&labels_path).unwrap();

    let run = dir.path().join("run");
    ok(trainer()
        .arg("train")
        .arg("--demos")
        .arg(&demos_path)
        .arg("--rollouts")
        .arg(&rollouts_path)
        .arg("--labels")
        .arg(&labels_path)
        .arg("--action-proj")
        .arg(policy_dir.join("action_proj.safetensors"))
        .arg("--out")
        .arg(&run)
        .args([
            "--experts",
            "2",
            "--expert-dim",
            "16",
            "--steps",
            "40",
            "--null-off-steps",
            "10",
            "--batch",
            "4",
            "--lr",
            "1e-3",
            "--log-every",
            "10",
        ])
        .output()
        .unwrap());
    let reb = run.join("reb.safetensors");

    // The runtime patches the policy with the trained REB.
    let obs_path = dir.path().join("obs.safetensors");
    {
        let obs = &rollout_obs[1][3];
        let owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = obs
            .tensors
            .iter()
            .map(|t| {
                (
                    t.name.clone(),
                    dtype(t.data.dtype()),
                    t.shape.clone(),
                    bytes(&t.data),
                )
            })
            .collect();
        let views: Vec<(&str, TensorView<'_>)> = owned
            .iter()
            .map(|(n, d, s, b)| (n.as_str(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        safetensors::serialize_to_file(views, None, &obs_path).unwrap();
    }
    let out_path = dir.path().join("out.safetensors");
    ok(Command::new(failpatch())
        .args(["run", "--policy"])
        .arg(&policy_dir)
        .arg("--reb")
        .arg(&reb)
        .arg("--obs")
        .arg(&obs_path)
        .arg("--out")
        .arg(&out_path)
        .args(["--seed", "3"])
        .output()
        .unwrap());
    let actions = failpatch::tensor_file::read_f32(&out_path, "actions").unwrap();
    assert_eq!(actions.shape[0], h);
    assert!(actions.values.iter().all(|v| v.is_finite()));
    // What the CLI wrote is the trained REB's patch: the same chunk and routes as the
    // library patching in process with that file, and the base policy's chunk exactly
    // when (and only when) every step took the Null route.
    let mut policy = Policy::load(&policy_dir, BackendKind::Tract).unwrap();
    let trained = std::sync::Arc::new(failpatch::Reb::load(&reb).unwrap());
    let mut patcher = policy
        .patcher(trained, failpatch::PatcherOptions::default())
        .unwrap();
    let obs = &rollout_obs[1][3];
    let patched = policy
        .infer(obs, failpatch::policy::Noise::Seed(3), Some(&mut patcher))
        .unwrap();
    let base = policy
        .infer(obs, failpatch::policy::Noise::Seed(3), None)
        .unwrap();
    assert_eq!(
        actions.values, patched.actions,
        "CLI vs in-process patched chunk"
    );
    let out_bytes = std::fs::read(&out_path).unwrap();
    let out_file = safetensors::SafeTensors::deserialize(&out_bytes).unwrap();
    let cli_routes: Vec<i64> = out_file
        .tensor("routes")
        .unwrap()
        .data()
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let routes: Vec<i64> = patched.routes.iter().map(|&r| r as i64).collect();
    assert_eq!(cli_routes, routes, "routes");
    eprintln!("policy_pipeline: routes of the patched chunk {routes:?}");
    if routes.iter().all(|&r| r == 0) {
        assert_eq!(
            patched.actions, base.actions,
            "all-Null steps must give the base chunk"
        );
    } else {
        assert_ne!(
            patched.actions, base.actions,
            "expert steps {routes:?} changed nothing"
        );
    }

    // Route traces of the rollouts.
    let traces = dir.path().join("traces");
    let stdout = ok(trainer()
        .args(["trace", "--reb"])
        .arg(&reb)
        .arg("--rollouts")
        .arg(&rollouts_path)
        .arg("--labels")
        .arg(&labels_path)
        .arg("--out")
        .arg(&traces)
        .output()
        .unwrap());
    // Default: the failed rollouts (1, 3) and the first reliable success (0).
    assert_eq!(stdout.lines().count(), 3, "{stdout}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(traces.join("trace.json")).unwrap()).unwrap();
    let first = &json[0];
    assert_eq!(first["rollout"], 1);
    assert_eq!(first["onset"], 2);
    assert_eq!(first["probs"].as_array().unwrap().len(), 4);
    assert_eq!(
        first["probs"][0].as_array().unwrap().len(),
        3,
        "K + 1 = 3 routes"
    );
    let svg = std::fs::read_to_string(traces.join("rollout_0001.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("failure onset") && svg.contains("Null"));
}
