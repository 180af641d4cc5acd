//! The trainer's CLI end to end: `synth` -> `train` -> `evaluate`, the runtime CLI
//! forwarding `failpatch synth-bench ...` to `failpatch-trainer`, and clear errors for
//! inconsistent inputs.

#[path = "../../runtime/tests/common/bins.rs"]
mod bins;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn trainer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_failpatch-trainer"))
}

/// The `failpatch` command line (another package's binary, so cargo does not build it
/// for this test): built for this test's profile.
fn failpatch() -> PathBuf {
    bins::failpatch_cli()
}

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

fn synth(dir: &Path) {
    ok(trainer()
        .args(["synth", "--out"])
        .arg(dir)
        .args(["--demos-per-task", "48", "--rollouts-per-task", "12"])
        .output()
        .unwrap());
}

fn data_args(cmd: &mut Command, dir: &Path) {
    let t = dir.join("train");
    cmd.arg("--demos")
        .arg(t.join("demos.safetensors"))
        .arg("--rollouts")
        .arg(t.join("rollouts.safetensors"))
        .arg("--labels")
        .arg(t.join("labels.json"))
        .arg("--action-proj")
        .arg(dir.join("action_proj.safetensors"));
}

/// `train --help` states the paper's optimisation defaults and the batch split.
#[test]
fn train_help_states_the_papers_defaults() {
    let help = ok(trainer().args(["train", "--help"]).output().unwrap());
    let flat = help.split_whitespace().collect::<Vec<_>>().join(" ");
    for want in [
        "--steps <STEPS> Optimiser steps (the paper: 30k) [default: 30000]",
        "[default: 5000]",
        "[default: 32]",
        "16 demo + 8 H+ for Preserve + 8 H- for Redirect and Trust",
        "--batch-split <BATCH_SPLIT>",
        "[default: 2:1:1]",
        "--lr <LR> Peak AdamW learning rate (the paper: 2.5e-5) [default: 2.5e-5]",
        "[default: cosine]",
        "--lr-warmup-steps <LR_WARMUP_STEPS>",
        "[default: 1000]",
        "--weight-decay <WEIGHT_DECAY> AdamW weight decay (the paper: 1e-10) [default: 1e-10]",
        "(the paper: 1.0) [default: 1.0]",
        "(the paper: 42) [default: 42]",
    ] {
        assert!(flat.contains(want), "train --help lacks {want:?}:\n{help}");
    }
}

#[test]
fn synth_train_evaluate() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path());
    let run = dir.path().join("run");
    let mut cmd = trainer();
    cmd.arg("train");
    data_args(&mut cmd, dir.path());
    cmd.arg("--out").arg(&run).args([
        "--experts",
        "3",
        "--expert-dim",
        "8",
        "--steps",
        "30",
        "--null-off-steps",
        "10",
        "--batch",
        "8",
        "--lr",
        "1e-3",
        "--checkpoint-every",
        "10",
        "--log-every",
        "5",
    ]);
    let stdout = ok(cmd.output().unwrap());
    assert!(stdout.trim().ends_with("reb.safetensors"), "{stdout}");
    for step in ["000010", "000020", "000030"] {
        assert!(run
            .join(format!("checkpoints/step_{step}.safetensors"))
            .is_file());
    }
    let csv = std::fs::read_to_string(run.join("loss.csv")).unwrap();
    // steps 0, 5, ..., 25 and the last step 29.
    assert_eq!(csv.lines().count(), 1 + 7, "{csv}");
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["experts"], 3);
    assert_eq!(config["weights"]["lambda_p"], 0.2);
    assert_eq!(config["objective"], "full");
    assert_eq!(config["batch"], 8);
    assert_eq!(config["lr_schedule"], "cosine");
    assert_eq!(config["seed"], 42);

    // The runtime reads the trained file unchanged.
    let inspect = ok(Command::new(failpatch())
        .arg("inspect")
        .arg(run.join("reb.safetensors"))
        .output()
        .unwrap());
    assert!(
        inspect.contains("3") && inspect.to_lowercase().contains("expert"),
        "{inspect}"
    );

    let json = dir.path().join("eval.json");
    let mut cmd = trainer();
    cmd.arg("evaluate")
        .arg("--reb")
        .arg(run.join("reb.safetensors"));
    data_args(&mut cmd, dir.path());
    cmd.arg("--json").arg(&json);
    let stdout = ok(cmd.output().unwrap());
    assert!(stdout.contains("H+ intervention"), "{stdout}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert!(report["plus_chunks"].as_u64().unwrap() > 0);
    assert!(report["demos_failure_region"]["chunks"].as_u64().unwrap() > 0);
}

#[test]
fn failpatch_forwards_training_commands_to_the_trainer() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(failpatch())
        .args([
            "synth-bench",
            "--ablation",
            "demo-only",
            "--steps",
            "20",
            "--null-off-steps",
            "5",
        ])
        .args([
            "--demos-per-task",
            "24",
            "--rollouts-per-task",
            "8",
            "--expert-dim",
            "8",
            "--episodes",
            "6",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = ok(out);
    assert!(stdout.contains("demo-only:"), "{stdout}");
    assert!(
        stdout.contains("closed loop, 6 seeded episodes"),
        "{stdout}"
    );
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("synth_bench.json")).unwrap())
            .unwrap();
    assert!(
        results["demo-only"]["minus_chunks"].as_u64().unwrap() > 0,
        "{results}"
    );
    assert!(results.get("full").is_none());
    assert_eq!(results["base"]["episodes"], 6);
    assert_eq!(results["demo-only"]["closed_loop"]["episodes"], 6);

    let out = Command::new(failpatch())
        .arg("no-such-command")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown command `no-such-command`"));
}

#[test]
fn inconsistent_labels_are_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    synth(dir.path());
    let labels_path = dir.path().join("train/labels.json");
    let mut labels: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&labels_path).unwrap()).unwrap();
    // Rollout 0 failed; without its onset it is kept, counted and left out of H+ and H-.
    assert_eq!(labels["rollouts"][0]["success"], false);
    labels["rollouts"][0]["failure_onset_chunk"] = serde_json::Value::Null;
    std::fs::write(&labels_path, labels.to_string()).unwrap();
    let mut cmd = trainer();
    cmd.arg("train");
    data_args(&mut cmd, dir.path());
    cmd.arg("--out")
        .arg(dir.path().join("run"))
        .args(["--steps", "2", "--expert-dim", "4"]);
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("1 failed rollouts without an onset (left out)"),
        "{stderr}"
    );
    // An onset outside the rollout is an error naming the rollout and field.
    labels["rollouts"][0]["failure_onset_chunk"] = serde_json::json!(99);
    std::fs::write(&labels_path, labels.to_string()).unwrap();
    let mut cmd = trainer();
    cmd.arg("train");
    data_args(&mut cmd, dir.path());
    cmd.arg("--out")
        .arg(dir.path().join("run"))
        .args(["--steps", "5"]);
    let out = cmd.output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("rollout 0") && stderr.contains("failure_onset_chunk"),
        "{stderr}"
    );

    // A demo file that is not one.
    let mut cmd = trainer();
    cmd.arg("train")
        .arg("--demos")
        .arg(dir.path().join("train/rollouts.safetensors"))
        .arg("--rollouts")
        .arg(dir.path().join("train/rollouts.safetensors"))
        .arg("--labels")
        .arg(&labels_path)
        .arg("--action-proj")
        .arg(dir.path().join("action_proj.safetensors"))
        .arg("--out")
        .arg(dir.path().join("run2"));
    let out = cmd.output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("failpatch-demos"), "{stderr}");
}
