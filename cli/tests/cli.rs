//! The CLI (contract 0): `inspect`, `init-reb`, `patch` and `demo`; success prints what
//! was done, failure is one line on stderr and a non-zero exit status.

use std::path::Path;
use std::process::{Command, Output};

fn failpatch(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_failpatch"))
        .args(args)
        .output()
        .expect("run failpatch")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Asserts failure with exactly one `failpatch: error:` line on stderr containing `needle`.
fn assert_fails_with(o: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success(),
        "expected failure, got success: {}",
        stdout(o)
    );
    assert_eq!(err.lines().count(), 1, "one line on stderr: {err:?}");
    assert!(err.starts_with("failpatch: error: "), "{err:?}");
    assert!(
        err.contains(needle),
        "stderr {err:?} should mention {needle:?}"
    );
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn init_reb_then_inspect_shows_the_paper_parameter_counts() {
    let dir = tempfile::tempdir().unwrap();
    let reb = dir.path().join("reb.safetensors");
    let o = failpatch(&[
        "init-reb",
        "--out",
        path(&reb),
        "--zero-down",
        "--dtype",
        "bf16",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = failpatch(&["inspect", path(&reb)]);
    assert!(o.status.success());
    let text = stdout(&o);
    assert!(text.contains("experts 17301504, router 11273"), "{text}");
    assert!(
        text.contains("hidden_dim d = 1024, expert_dim d_e = 704, experts K = 8"),
        "{text}"
    );
    assert!(
        text.contains("experts.8.down.weight") && text.contains("BF16"),
        "{text}"
    );
}

#[test]
fn zero_down_reb_patch_returns_the_input_states() {
    let dir = tempfile::tempdir().unwrap();
    let (reb, hidden, out) = (
        dir.path().join("r"),
        dir.path().join("h"),
        dir.path().join("o"),
    );
    let o = failpatch(&[
        "init-reb",
        "--out",
        path(&reb),
        "--hidden-dim",
        "32",
        "--expert-dim",
        "16",
        "--experts",
        "2",
        "--action-dim",
        "6",
        "--zero-down",
    ]);
    assert!(o.status.success());
    let z: Vec<f32> = (0..4 * 32).map(|i| (i as f32 * 0.1).cos()).collect();
    failpatch::tensor_file::write(
        &hidden,
        &[failpatch::tensor_file::OutTensor::f32(
            "action_hidden",
            vec![1, 4, 32],
            &z,
        )],
    )
    .unwrap();
    let o = failpatch(&[
        "patch",
        "--reb",
        path(&reb),
        "--hidden",
        path(&hidden),
        "--out",
        path(&out),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let patched = failpatch::tensor_file::read_f32(&out, "patched_hidden").unwrap();
    assert_eq!(patched.shape, vec![4, 32]);
    assert_eq!(patched.values, z);
    assert_eq!(
        failpatch::tensor_file::read_f32(&out, "action")
            .unwrap()
            .shape,
        vec![4, 6]
    );
}

#[test]
fn patch_precisions_bf16_and_int8_are_close_to_f32_and_unknown_precisions_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let reb = dir.path().join("r");
    let hidden = dir.path().join("h");
    // A REB whose router picks an expert (seeded, non-zero down) at a width the bf16
    // kernels handle (d, d_e multiples of 32).
    let o = failpatch(&[
        "init-reb",
        "--out",
        path(&reb),
        "--hidden-dim",
        "64",
        "--expert-dim",
        "64",
        "--experts",
        "2",
        "--action-dim",
        "8",
        "--seed",
        "5",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run = |precision: &str, z: &[f32]| {
        failpatch::tensor_file::write(
            &hidden,
            &[failpatch::tensor_file::OutTensor::f32(
                "action_hidden",
                vec![8, 64],
                z,
            )],
        )
        .unwrap();
        let out = dir.path().join(precision);
        let o = failpatch(&[
            "patch",
            "--reb",
            path(&reb),
            "--hidden",
            path(&hidden),
            "--out",
            path(&out),
            "--precision",
            precision,
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let read = |name| failpatch::tensor_file::read_f32(&out, name).unwrap().values;
        (read("probs"), read("patched_hidden"), read("action"))
    };
    // The first input pattern the router sends to an expert (the seeded REB favours Null).
    let z = (1..=60)
        .map(|k| {
            (0..8 * 64)
                .map(|i| (i as f32 * 0.037 * k as f32).sin() + 0.1 * k as f32)
                .collect::<Vec<f32>>()
        })
        .find(|z| run("f32", z).1 != *z)
        .expect("some input takes an expert route");
    let (p32, z32, v32) = run("f32", &z);
    let (p16, z16, v16) = run("bf16", &z);
    assert_eq!(p32, p16, "the router is f32 in both precisions");
    let rel = |a: &[f32], b: &[f32]| {
        let num: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
        (num / a.iter().map(|x| x * x).sum::<f32>()).sqrt()
    };
    // Against the patch itself, dZ = Z' - Z (a few % of Z'): bf16 (8-bit mantissa
    // operands, f32 accumulation) is ~3e-3 off; a tolerance on Z' would let a 20 % error
    // of dZ through.
    let dz = |zp: &[f32]| zp.iter().zip(&z).map(|(p, z)| p - z).collect::<Vec<f32>>();
    let (dz32, dz16) = (dz(&z32), dz(&z16));
    assert!(
        rel(&dz32, &dz16) < 1e-2,
        "dZ bf16 vs f32: {}",
        rel(&dz32, &dz16)
    );
    assert!(rel(&v32, &v16) < 1e-2, "v bf16 vs f32: {}", rel(&v32, &v16));
    // int8 (per-channel weights, per-row activations): a few % of dZ.
    let (p8, z8, v8) = run("int8", &z);
    assert_eq!(p32, p8, "the router is f32 in every precision");
    let dz8 = dz(&z8);
    assert!(
        rel(&dz32, &dz8) < 5e-2,
        "dZ int8 vs f32: {}",
        rel(&dz32, &dz8)
    );
    assert!(rel(&v32, &v8) < 1e-2, "v int8 vs f32: {}", rel(&v32, &v8));
    let o = failpatch(&[
        "patch",
        "--reb",
        path(&reb),
        "--hidden",
        path(&hidden),
        "--out",
        path(&reb),
        "--precision",
        "f64",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("f64"));
}

#[test]
fn errors_are_one_line_with_a_non_zero_status() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"definitely not safetensors").unwrap();
    assert_fails_with(&failpatch(&["inspect", path(&junk)]), "header claims");
    assert_fails_with(
        &failpatch(&["inspect", "/nonexistent/x.safetensors"]),
        "/nonexistent/x.safetensors",
    );
    assert_fails_with(
        &failpatch(&[
            "init-reb",
            "--out",
            path(&dir.path().join("r")),
            "--experts",
            "16",
        ]),
        "experts must be in 1..=15",
    );

    let reb = dir.path().join("reb");
    assert!(failpatch(&[
        "init-reb",
        "--out",
        path(&reb),
        "--hidden-dim",
        "16",
        "--expert-dim",
        "8",
        "--experts",
        "1"
    ])
    .status
    .success());
    let out = dir.path().join("out");
    // The REB itself is not a hidden-state file.
    assert_fails_with(
        &failpatch(&[
            "patch",
            "--reb",
            path(&reb),
            "--hidden",
            path(&reb),
            "--out",
            path(&out),
        ]),
        "action_hidden",
    );
    let hidden = dir.path().join("h");
    let write = |shape: Vec<usize>, v: &[f32]| {
        failpatch::tensor_file::write(
            &hidden,
            &[failpatch::tensor_file::OutTensor::f32(
                "action_hidden",
                shape,
                v,
            )],
        )
        .unwrap()
    };
    write(vec![2, 8], &[0.0; 16]);
    assert_fails_with(
        &failpatch(&[
            "patch",
            "--reb",
            path(&reb),
            "--hidden",
            path(&hidden),
            "--out",
            path(&out),
        ]),
        "hidden_dim 16",
    );
    let mut z = vec![0.0; 32];
    z[20] = f32::NAN;
    write(vec![2, 16], &z);
    assert_fails_with(
        &failpatch(&[
            "patch",
            "--reb",
            path(&reb),
            "--hidden",
            path(&hidden),
            "--out",
            path(&out),
        ]),
        "row 1, column 4",
    );
    write(vec![2, 2, 8], &[0.0; 32]);
    assert_fails_with(
        &failpatch(&[
            "patch",
            "--reb",
            path(&reb),
            "--hidden",
            path(&hidden),
            "--out",
            path(&out),
        ]),
        "[H, d] or [1, H, d]",
    );
    assert!(!out.exists(), "no output on failure");
}

#[test]
fn demo_shows_null_on_clean_chunks_and_experts_correcting_the_planted_failure() {
    let o = failpatch(&["demo", "--scenes", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = stdout(&o);
    // One line per held-out chunk: routes, change, error base -> patched, deadline margin.
    let chunks: Vec<&str> = text.lines().filter(|l| l.starts_with("  scene ")).collect();
    assert_eq!(chunks.len(), 2 * 3, "{text}");
    for line in &chunks {
        assert!(line.contains(" ms, margin "), "{line}");
    }
    // Where a clean chunk stays on the Null route, the patch leaves it exactly unchanged.
    let clean: Vec<&&str> = chunks.iter().filter(|l| l.contains(" clean ")).collect();
    assert_eq!(clean.len(), 2, "{text}");
    for line in clean.iter().filter(|l| l.contains("routes 0000000000")) {
        assert!(line.contains("changed by 0.0000"), "{line}");
    }
    // The summary: Null on clean chunks, experts on failing ones, and the error falls.
    let percent = |after: &str| -> f64 {
        let rest = &text[text
            .find(after)
            .unwrap_or_else(|| panic!("{after:?} in {text}"))
            + after.len()..];
        rest.trim_start()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    assert!(percent("kept the Null route on") >= 90.0, "{text}");
    assert!(percent("took an expert on") >= 90.0, "{text}");
    let fell = &text[text.find("fell from ").expect("error summary") + "fell from ".len()..];
    let numbers: Vec<f64> = fell
        .split(' ')
        .filter_map(|w| w.parse().ok())
        .take(2)
        .collect();
    assert!(
        numbers[1] < 0.8 * numbers[0],
        "the patch should cut the error: {text}"
    );
}

#[test]
fn bench_runs_a_comma_separated_list_of_scenarios_in_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let o = failpatch(&[
        "bench",
        "--scenario",
        "patch-null,patch-expert",
        "--iters",
        "5",
        "--warmup",
        "1",
        "--load",
        "1",
        "--rt",
        "--json",
        path(&json),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    if !o.status.success() && stderr.contains("--rt") {
        // Without CAP_SYS_NICE / CAP_IPC_LOCK the refusal must say what is missing.
        assert!(stderr.contains("CAP_"), "{stderr}");
        panic!("this test needs root for --rt (SCHED_FIFO, mlockall): {stderr}");
    }
    assert!(o.status.success(), "{stderr}");
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(doc["complete"], true, "{doc}");
    assert_eq!(doc["settings"]["scenario"], "patch-null,patch-expert");
    assert_eq!(doc["settings"]["load"], 1, "{doc}");
    assert_eq!(doc["settings"]["rt"], true, "{doc}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("interference: 1 busy processes"),
        "{stdout}"
    );
    for row in doc["results"].as_array().unwrap() {
        let ratio = row["p999_over_p50"].as_f64().unwrap_or(0.0);
        assert!(ratio >= 1.0, "p99.9/p50 of {row}");
    }
    let scenarios: Vec<_> = doc["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["scenario"].as_str().unwrap())
        .collect();
    assert_eq!(scenarios, ["patch-null", "patch-expert"], "{doc}");
}

#[test]
fn bench_shm_roundtrip_writes_json_with_both_transports() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let o = failpatch(&[
        "bench",
        "--scenario",
        "shm-roundtrip",
        "--iters",
        "20",
        "--warmup",
        "2",
        "--json",
        path(&json),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(doc["complete"], true, "{doc}");
    assert!(
        doc["machine"]["logical_cores"].as_u64().unwrap() >= 1,
        "{doc}"
    );
    assert!(doc["machine"]["patch_kernel"].is_string(), "{doc}");
    // The FMA peak is measured for the vector kernels and absent (null) for the portable.
    let peak = &doc["machine"]["fma_peak_gflops"];
    match doc["machine"]["patch_kernel"].as_str() {
        Some("portable") => assert!(peak.is_null(), "{doc}"),
        _ => assert!(peak.as_f64().is_some_and(|g| g > 1.0), "{doc}"),
    }
    let rows = doc["results"].as_array().unwrap();
    for transport in ["shm", "uds"] {
        for metric in ["round_trip", "compute", "transport"] {
            let row = rows
                .iter()
                .find(|r| r["transport"] == transport && r["metric"] == metric)
                .unwrap_or_else(|| panic!("{transport} {metric} in {doc}"));
            assert_eq!(row["scenario"], "shm-roundtrip");
            for key in ["n", "p50_us", "p99_us", "p999_us", "max_us"] {
                assert!(row[key].is_number(), "{key} in {row}");
            }
        }
    }
    // The idle-gap rows (with and without arm) and the deadline accuracy against a
    // stopped sidecar: every call timed out and none wrote its outputs.
    for (mode, gap) in [("shm", 1000), ("shm+arm", 20000), ("uds", 20000)] {
        assert!(
            rows.iter()
                .any(|r| r["transport"] == mode && r["gap_us"] == gap && r["n"].as_u64() > Some(0)),
            "{mode} at a {gap} us gap in {doc}"
        );
    }
    for deadline in [200, 1000, 4000] {
        let row = rows
            .iter()
            .find(|r| r["metric"] == "deadline_overshoot" && r["call_deadline_us"] == deadline)
            .unwrap_or_else(|| panic!("deadline {deadline} us in {doc}"));
        assert_eq!(row["outputs_touched"], 0, "{row}");
        assert!(row["n"].as_u64() > Some(0), "{row}");
    }
}

/// `run --image --state --task` on a version-2 policy equals `run --obs` on the tensors
/// LeRobot 0.4.4's own processors made from the same frame, state and task
/// (runtime/tests/data/lerobot_pi05, written by tests/reference/lerobot_preprocess.py).
#[test]
fn run_from_raw_inputs_equals_run_on_lerobots_preprocessed_tensors() {
    use failpatch_testkit::lerobot_fixture::write_raw_test_policy;
    use safetensors::tensor::TensorView;
    let dir = tempfile::tempdir().unwrap();
    let policy = dir.path().join("policy");
    let v1_dir = dir.path().join("v1");
    failpatch_testkit::write_test_policy(&v1_dir, &failpatch_testkit::TestPolicyOptions::small())
        .unwrap();
    let case = write_raw_test_policy(&policy, 0).unwrap();
    let camera = case.camera.clone();
    let png_path = dir.path().join("front.png");
    let mut enc = png::Encoder::new(
        std::fs::File::create(&png_path).unwrap(),
        case.width as u32,
        case.height as u32,
    );
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .unwrap()
        .write_image_data(&case.frame)
        .unwrap();
    let state: Vec<String> = case.state.iter().map(|v| v.to_string()).collect();
    let task = case.task.as_str();
    let obs_path = dir.path().join("obs.safetensors");
    let views = case.lerobot.iter().map(|(name, dtype, shape, data)| {
        (
            name.as_str(),
            TensorView::new(*dtype, shape.clone(), data).unwrap(),
        )
    });
    safetensors::serialize_to_file(views, None, &obs_path).unwrap();

    let o = failpatch(&["inspect", path(&policy)]);
    let shown = stdout(&o);
    assert!(
        shown.contains("failpatch-policy v2")
            && shown.contains(&format!("camera {camera}"))
            && shown.contains("256 bins"),
        "{shown}"
    );
    let image_arg = format!("{camera}={}", path(&png_path));
    let state_arg = state.join(",");
    let run_raw = |task: &str, out: &Path| {
        let o = failpatch(&[
            "run",
            "--policy",
            path(&policy),
            "--image",
            &image_arg,
            "--state",
            &state_arg,
            "--task",
            task,
            "--seed",
            "3",
            "--out",
            path(out),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let actions = |p: &Path| {
        failpatch::tensor_file::read_f32(p, "actions")
            .unwrap()
            .values
    };
    let (raw_out, lr_out, other_out) = (
        dir.path().join("raw.st"),
        dir.path().join("lr.st"),
        dir.path().join("other.st"),
    );
    run_raw(task, &raw_out);
    let o = failpatch(&[
        "run",
        "--policy",
        path(&policy),
        "--obs",
        path(&obs_path),
        "--seed",
        "3",
        "--out",
        path(&lr_out),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    run_raw("open the drawer", &other_out);
    let (ours, lerobot, other) = (actions(&raw_out), actions(&lr_out), actions(&other_out));
    let max_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let d = max_diff(&ours, &lerobot);
    let task_effect = max_diff(&other, &lerobot);
    println!("raw path vs LeRobot tensors: max |d actions| = {d:e}; another task: {task_effect:e}");
    assert!(
        d <= 1e-4,
        "raw path vs LeRobot's tensors: max |d actions| = {d}"
    );
    assert!(
        task_effect > 100.0 * 1e-4,
        "another task moves the actions by only {task_effect}"
    );

    // Bad raw inputs: one line naming the input.
    let rgba = dir.path().join("rgba.png");
    let mut enc = png::Encoder::new(std::fs::File::create(&rgba).unwrap(), 4, 4);
    enc.set_color(png::ColorType::Rgba);
    enc.write_header()
        .unwrap()
        .write_image_data(&[9u8; 64])
        .unwrap();
    let rgba_arg = format!("{camera}={}", path(&rgba));
    let run_bad = |policy: &Path, image: Option<&str>, state: &str| {
        let mut args = vec!["run", "--policy", path(policy)];
        if let Some(image) = image {
            args.extend(["--image", image]);
        }
        args.extend(["--state", state, "--task", task, "--out", path(&raw_out)]);
        failpatch(&args)
    };
    assert_fails_with(&run_bad(&policy, Some(&rgba_arg), &state_arg), "4 channels");
    assert_fails_with(
        &run_bad(&policy, None, &state_arg),
        &format!("camera `{camera}` is missing"),
    );
    assert_fails_with(
        &run_bad(&policy, Some(&image_arg), "1,2"),
        "2 values, the policy expects 6",
    );
    let o = run_bad(&v1_dir, Some(&image_arg), &state_arg);
    assert_fails_with(&o, "declares no `preprocess` stage");
}

/// Runs failpatch, killing it after `secs` (a regression that blocks on an input file
/// fails the test instead of hanging it).
fn failpatch_within(args: &[&str], secs: u64) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_failpatch"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run failpatch");
    let started = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > std::time::Duration::from_secs(secs) {
            child.kill().unwrap();
            let o = child.wait_with_output().unwrap();
            panic!(
                "failpatch {args:?} still running after {secs} s: {}",
                String::from_utf8_lossy(&o.stderr)
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(path(p)).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
}

/// Contract 0: a usage error is one line on stderr and status 2; --help still prints.
#[test]
fn usage_errors_are_one_line_with_status_2() {
    for args in [
        &["patch", "--no-such-flag"][..],
        &["init-reb", "--out", "x", "--experts", "many"],
        &["patch", "--reb", "r"],
        &["no-such-command-at-all", "--x"],
        &[],
    ] {
        let o = failpatch(args);
        let err = String::from_utf8_lossy(&o.stderr);
        if args.first() == Some(&"no-such-command-at-all") {
            // An external (trainer) command: its own one-line error, status 1.
            assert_eq!(err.lines().count(), 1, "{args:?}: {err:?}");
            continue;
        }
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(
            err.lines().count(),
            1,
            "{args:?}: one line on stderr: {err:?}"
        );
        assert!(err.starts_with("failpatch: error: "), "{args:?}: {err:?}");
    }
    let err = String::from_utf8_lossy(&failpatch(&["patch", "--no-such-flag"]).stderr).into_owned();
    assert!(err.contains("--no-such-flag"), "{err}");
    let err = String::from_utf8_lossy(
        &failpatch(&["init-reb", "--out", "x", "--experts", "many"]).stderr,
    )
    .into_owned();
    assert!(err.contains("many") && err.contains("--experts"), "{err}");
    let err = String::from_utf8_lossy(&failpatch(&["patch", "--reb", "r"]).stderr).into_owned();
    assert!(err.contains("--hidden") && err.contains("--out"), "{err}");
    let o = failpatch(&["--help"]);
    assert!(o.status.success() && stdout(&o).contains("Usage"));
    let o = failpatch(&["--version"]);
    assert!(o.status.success() && stdout(&o).contains(env!("CARGO_PKG_VERSION")));
}

/// Input files that never end (/dev/zero, a FIFO) and absurd shapes are refused in one
/// line, quickly.
#[test]
fn endless_input_files_and_absurd_shapes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let reb = dir.path().join("reb");
    assert!(failpatch(&[
        "init-reb",
        "--out",
        path(&reb),
        "--hidden-dim",
        "16",
        "--expert-dim",
        "8",
        "--experts",
        "1"
    ])
    .status
    .success());
    let out = dir.path().join("out");
    let fifo = dir.path().join("fifo");
    mkfifo(&fifo);
    for hidden in ["/dev/zero", path(&fifo)] {
        let o = failpatch_within(
            &[
                "patch",
                "--reb",
                path(&reb),
                "--hidden",
                hidden,
                "--out",
                path(&out),
            ],
            20,
        );
        assert_fails_with(&o, "not a regular file");
    }
    // 96 bytes declaring [2^40, 0]: refused before any buffer is sized from it.
    let hidden = dir.path().join("h");
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1 << 40, 0], &[])
        .unwrap();
    safetensors::serialize_to_file([("action_hidden", view)], None, &hidden).unwrap();
    let o = failpatch_within(
        &[
            "patch",
            "--reb",
            path(&reb),
            "--hidden",
            path(&hidden),
            "--out",
            path(&out),
        ],
        20,
    );
    assert_fails_with(&o, "1099511627776");
    assert!(!out.exists());
}

/// A PNG whose header declares 20000 x 19500 pixels (1.17 GB decompressed) is refused from
/// the header, and a FIFO as a frame does not block.
#[test]
fn png_frames_over_the_pixel_cap_or_not_regular_files_are_refused() {
    use failpatch_testkit::lerobot_fixture::write_raw_test_policy;
    let dir = tempfile::tempdir().unwrap();
    let policy = dir.path().join("policy");
    let case = write_raw_test_policy(&policy, 0).unwrap();
    let big = dir.path().join("big.png");
    {
        let mut enc = png::Encoder::new(std::fs::File::create(&big).unwrap(), 20_000, 19_500);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        // A little compressed data: the decoder must not get that far.
        w.write_chunk(
            png::chunk::IDAT,
            &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
        )
        .unwrap();
    }
    let fifo = dir.path().join("frame.png");
    mkfifo(&fifo);
    let state: Vec<String> = case.state.iter().map(|v| v.to_string()).collect();
    let state = state.join(",");
    let out = dir.path().join("out");
    for (frame, needle) in [
        (
            &big,
            "20000x19500 is more than the limit of 67108864 pixels",
        ),
        (&fifo, "not a regular file"),
    ] {
        let image = format!("{}={}", case.camera, path(frame));
        let o = failpatch_within(
            &[
                "run",
                "--policy",
                path(&policy),
                "--image",
                &image,
                "--state",
                &state,
                "--task",
                &case.task,
                "--out",
                path(&out),
            ],
            60,
        );
        assert_fails_with(&o, needle);
    }
}
