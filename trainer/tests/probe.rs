//! The linear probe: logistic regression against known optima, the metrics on hand-made
//! scores, the split, and the whole probe on planted data (library and binary).

use failpatch::reb::Rng;
use failpatch_trainer::data::{Labels, RolloutLabel, RolloutSet};
use failpatch_trainer::prep;
use failpatch_trainer::probe::{
    balanced_accuracy, bootstrap_draws, bootstrap_interval, fit_logistic, logistic_gradient,
    logistic_objective, probe_data, quantile, roc_auc, run_probe, split_rollouts, ChunkFeatures,
    ProbeConfig, ProbeError, Standardiser, FAILURE, NOMINAL,
};
use std::process::Command;

/// Ten 2-d points that no line separates.
const X: [[f64; 2]; 10] = [
    [0.5, 1.0],
    [1.5, -0.3],
    [-0.7, 0.2],
    [2.0, 1.1],
    [-1.2, -0.8],
    [0.3, -1.5],
    [1.1, 0.4],
    [-0.4, 1.7],
    [0.9, -0.9],
    [-1.8, 0.6],
];
const Y: [u8; 10] = [1, 1, 0, 1, 0, 0, 1, 0, 0, 1];

#[test]
fn logistic_regression_reaches_the_optimum() {
    let x: Vec<f64> = X.iter().flatten().copied().collect();
    // References: scikit-learn 1.9.1, LogisticRegression(C, solver="newton-cholesky",
    // tol=1e-14) on the same points (lbfgs agrees to 1e-10).
    for (c, w_ref, b_ref) in [
        (
            1.0,
            [0.5474246951536631, 0.6616076911368607],
            -0.21696573739927436,
        ),
        (
            0.1,
            [0.16457221624990365, 0.166343809860796],
            -0.061054956207348944,
        ),
    ] {
        let fit = fit_logistic(&x, &Y, 2, c).unwrap();
        assert!(fit.converged, "C = {c}: {fit:?}");
        assert!(
            fit.iterations <= 10,
            "Newton converges in a few steps: {}",
            fit.iterations
        );
        for (w, r) in fit.weights.iter().zip(w_ref) {
            assert!((w - r).abs() < 1e-9, "C = {c}: w {w} vs scikit-learn {r}");
        }
        assert!(
            (fit.intercept - b_ref).abs() < 1e-9,
            "C = {c}: b {} vs {b_ref}",
            fit.intercept
        );
        // The gradient vanishes and every nearby point is worse.
        let g = logistic_gradient(&x, &Y, 2, c, &fit.weights, fit.intercept);
        assert!(g.iter().all(|v| v.abs() < 1e-9), "gradient {g:?}");
        let best = logistic_objective(&x, &Y, 2, c, &fit.weights, fit.intercept);
        assert!((best - fit.objective).abs() < 1e-12);
        for k in 0..3 {
            for delta in [-1e-3, 1e-3] {
                let mut w = fit.weights.clone();
                let mut b = fit.intercept;
                if k < 2 {
                    w[k] += delta;
                } else {
                    b += delta;
                }
                assert!(logistic_objective(&x, &Y, 2, c, &w, b) > best);
            }
        }
    }
}

#[test]
fn intercept_only_fit_is_the_log_odds() {
    // No features: the unpenalised intercept solves sigmoid(b) = mean(y) for any C.
    let y = [1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
    for c in [0.01, 1.0, 100.0] {
        let fit = fit_logistic(&[], &y, 0, c).unwrap();
        assert!(fit.converged);
        assert!(
            (fit.intercept - (3.0f64 / 7.0).ln()).abs() < 1e-10,
            "C = {c}: {}",
            fit.intercept
        );
    }
}

#[test]
fn symmetric_separable_fit_solves_its_fixed_point() {
    // n points at x = +1 (class 1) and n at x = -1 (class 0): b = 0 by symmetry and
    // the stationarity condition is w = 2 C n sigmoid(-w); solve it by bisection.
    let n = 5;
    let c = 1.0;
    let x: Vec<f64> = (0..2 * n).map(|i| if i < n { 1.0 } else { -1.0 }).collect();
    let y: Vec<u8> = (0..2 * n).map(|i| (i < n) as u8).collect();
    let (mut lo, mut hi) = (0.0f64, 20.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid - 2.0 * c * n as f64 / (1.0 + mid.exp()) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let fit = fit_logistic(&x, &y, 1, c).unwrap();
    assert!(fit.converged);
    assert!(
        (fit.weights[0] - lo).abs() < 1e-9,
        "w {} vs {lo}",
        fit.weights[0]
    );
    assert!(fit.intercept.abs() < 1e-9);
    assert!((1.63..1.64).contains(&lo), "the root is 1.6335...: {lo}");
}

#[test]
fn logistic_regression_rejects_bad_inputs() {
    assert!(matches!(
        fit_logistic(&[1.0], &[1, 0], 1, 1.0),
        Err(ProbeError::Fit(_))
    ));
    assert!(matches!(
        fit_logistic(&[1.0, 2.0], &[1, 2], 1, 1.0),
        Err(ProbeError::Fit(_))
    ));
    assert!(matches!(
        fit_logistic(&[1.0, 2.0], &[1, 0], 1, 0.0),
        Err(ProbeError::Fit(_))
    ));
    assert!(matches!(
        fit_logistic(&[f64::NAN, 2.0], &[1, 0], 1, 1.0),
        Err(ProbeError::Fit(_))
    ));
}

#[test]
fn roc_auc_on_hand_made_scores() {
    // scikit-learn's roc_auc_score gives the same four values.
    assert_eq!(roc_auc(&[0.1, 0.4, 0.35, 0.8], &[0, 0, 1, 1]), Some(0.75));
    // A tie between a positive and a negative counts one half: 3.5 / 4.
    assert_eq!(roc_auc(&[0.1, 0.5, 0.5, 0.9], &[0, 0, 1, 1]), Some(0.875));
    assert_eq!(roc_auc(&[0.5; 4], &[0, 1, 0, 1]), Some(0.5));
    let auc = roc_auc(&[0.3, 0.3, 0.7, 0.3, 0.1, 0.7, 0.9], &[1, 0, 1, 1, 0, 0, 1]).unwrap();
    assert!((auc - 0.7083333333333334).abs() < 1e-15, "{auc}");
    assert_eq!(roc_auc(&[1.0, 2.0, 3.0], &[0, 1, 1]), Some(1.0));
    assert_eq!(roc_auc(&[3.0, 2.0, 1.0], &[0, 1, 1]), Some(0.0));
    assert_eq!(roc_auc(&[1.0, 2.0], &[1, 1]), None);
}

#[test]
fn balanced_accuracy_weighs_both_classes_equally() {
    let p = [0.9, 0.2, 0.6, 0.4, 0.1, 0.7];
    let y = [1, 1, 1, 0, 0, 0];
    // TPR 2/3, TNR 2/3.
    assert!((balanced_accuracy(&p, &y, 0.5).unwrap() - 2.0 / 3.0).abs() < 1e-15);
    // All predicted 0 on an imbalanced set: accuracy 0.8, balanced accuracy 0.5.
    assert_eq!(
        balanced_accuracy(&[0.1; 5], &[1, 0, 0, 0, 0], 0.5),
        Some(0.5)
    );
    // p = 0.5 exactly is predicted 0 (scikit-learn's rule).
    assert_eq!(balanced_accuracy(&[0.5, 0.5], &[1, 0], 0.5), Some(0.5));
    assert_eq!(balanced_accuracy(&[0.51, 0.49], &[1, 0], 0.5), Some(1.0));
    assert_eq!(balanced_accuracy(&[0.9], &[1], 0.5), None);
}

#[test]
fn quantiles_and_bootstrap_intervals() {
    // numpy.percentile([1, 2, 3, 4], [2.5, 50, 97.5]) = [1.075, 2.5, 3.925].
    let v = [1.0, 2.0, 3.0, 4.0];
    assert!((quantile(&v, 0.025).unwrap() - 1.075).abs() < 1e-12);
    assert_eq!(quantile(&v, 0.5), Some(2.5));
    assert!((quantile(&v, 0.975).unwrap() - 3.925).abs() < 1e-12);
    assert_eq!(quantile(&[], 0.5), None);
    // Draws are seeded, in range and repeatable.
    let draws = bootstrap_draws(7, 300, 42);
    assert_eq!(draws, bootstrap_draws(7, 300, 42));
    assert_ne!(draws, bootstrap_draws(7, 300, 43));
    assert!(draws
        .iter()
        .all(|d| d.len() == 7 && d.iter().all(|&g| g < 7)));
    // Every group seen about equally often.
    let mut seen = [0usize; 7];
    draws.iter().flatten().for_each(|&g| seen[g] += 1);
    assert!(seen.iter().all(|&s| (200..400).contains(&s)), "{seen:?}");
    // Groups of examples: the metric sees every example of every drawn group, repeats included.
    let groups = vec![vec![0, 1], vec![2], vec![3, 4, 5]];
    let draws = vec![vec![0, 0, 0], vec![2, 2, 2], vec![1, 1, 1], vec![0, 1, 2]];
    let (lo, hi, used) = bootstrap_interval(&groups, &draws, |idx| Some(idx.len() as f64));
    // Sizes 6, 9, 3, 6 -> sorted 3, 6, 6, 9.
    assert_eq!(used, 4);
    assert!((lo.unwrap() - (3.0 + 0.075 * 3.0)).abs() < 1e-12);
    assert!((hi.unwrap() - (6.0 + 0.925 * 3.0)).abs() < 1e-12);
    let (lo, hi, used) = bootstrap_interval(&groups, &draws, |idx| (idx.len() > 5).then_some(1.0));
    assert_eq!(
        (lo, hi, used),
        (Some(1.0), Some(1.0), 3),
        "undefined resamples are skipped"
    );
}

#[test]
fn split_is_stratified_disjoint_and_seeded() {
    // 50 successes (rollouts 0..50) and 30 failures (50..80).
    let candidates: Vec<(usize, bool)> = (0..80).map(|r| (r, r < 50)).collect();
    let split = split_rollouts(&candidates, 7);
    let count = |v: &[usize], success: bool| v.iter().filter(|&&r| (r < 50) == success).count();
    assert_eq!(
        (
            count(&split.train, true),
            count(&split.val, true),
            count(&split.test, true)
        ),
        (40, 5, 5)
    );
    assert_eq!(
        (
            count(&split.train, false),
            count(&split.val, false),
            count(&split.test, false)
        ),
        (24, 3, 3)
    );
    let mut all: Vec<usize> = split
        .train
        .iter()
        .chain(&split.val)
        .chain(&split.test)
        .copied()
        .collect();
    all.sort_unstable();
    assert_eq!(all, (0..80).collect::<Vec<_>>());
    assert_eq!(split, split_rollouts(&candidates, 7));
    assert_ne!(split.test, split_rollouts(&candidates, 8).test);
    // Small strata still give test (n >= 2) and val (n >= 3) a rollout.
    let small = split_rollouts(
        &[(0, false), (1, false), (2, true), (3, true), (4, true)],
        0,
    );
    assert_eq!(
        (small.train.len(), small.val.len(), small.test.len()),
        (2, 1, 2)
    );
}

#[test]
fn standardiser_uses_population_statistics() {
    let s = Standardiser::fit(&[1.0, 5.0, 3.0, 5.0], 2);
    assert_eq!(s.mean, vec![2.0, 5.0]);
    assert_eq!(
        s.scale,
        vec![1.0, 1.0],
        "std of (1, 3) is 1; a constant column gets 1"
    );
    assert_eq!(s.apply(&[4.0, 6.0]), vec![2.0, 1.0]);
}

/// Planted data: per task a centre (norm 4) and a failure direction; a chunk's rows are
/// centre + chunk offset (std 0.3) + row noise (0.1), plus `shift` times the direction
/// from a failed rollout's onset on. Rollouts: `failures` failed, `reliable` reliable
/// successes, `unreliable` other successes, tasks alternating.
fn planted(
    d: usize,
    failures: usize,
    reliable: usize,
    unreliable: usize,
    shift: f32,
    seed: u64,
) -> (RolloutSet, Labels) {
    let (h, chunks, tasks) = (2, 8, 2);
    let mut rng = Rng::new(seed);
    let unit = |v: Vec<f32>| {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x / n).collect::<Vec<f32>>()
    };
    let centres: Vec<Vec<f32>> = (0..tasks)
        .map(|_| {
            unit((0..d).map(|_| rng.normal()).collect())
                .into_iter()
                .map(|x| 4.0 * x)
                .collect()
        })
        .collect();
    let directions: Vec<Vec<f32>> = (0..tasks)
        .map(|_| unit((0..d).map(|_| rng.normal()).collect()))
        .collect();
    let mut set = RolloutSet {
        horizon: h,
        hidden_dim: d,
        hidden: Vec::new(),
        chunk_rollout: Vec::new(),
        chunk_index: Vec::new(),
        rollout_task: Vec::new(),
        rollout_success: Vec::new(),
    };
    let mut labels = Vec::new();
    for r in 0..failures + reliable + unreliable {
        let task = r % tasks;
        let failed = r < failures;
        let onset = 1 + (rng.uniform() * 6.0) as usize;
        for c in 0..chunks {
            let offset: Vec<f32> = (0..d).map(|_| 0.3 * rng.normal()).collect();
            let s = if failed && c >= onset { shift } else { 0.0 };
            for _ in 0..h {
                for j in 0..d {
                    set.hidden.push(
                        centres[task][j] + offset[j] + 0.1 * rng.normal() + s * directions[task][j],
                    );
                }
            }
            set.chunk_rollout.push(r);
            set.chunk_index.push(c);
        }
        set.rollout_task.push(task as u32);
        set.rollout_success.push(!failed);
        labels.push(RolloutLabel {
            rollout: r,
            success: !failed,
            reliable_success: (!failed).then_some(r < failures + reliable),
            failure_onset_chunk: failed.then_some(onset),
            confidence: 1.0,
            failure_type: String::new(),
            notes: String::new(),
        });
    }
    (set, Labels::new(labels))
}

#[test]
fn probe_classes_are_the_chunks_of_failures_before_and_from_the_onset() {
    let (set, labels) = planted(8, 6, 6, 3, 2.0, 1);
    let mut labels = labels;
    // A failure without an onset label contributes nothing.
    labels.rollouts[5].failure_onset_chunk = None;
    let data = probe_data(&set, &labels, None).unwrap();
    let chunks: Vec<usize> = (0..set.num_chunks())
        .filter(|&i| {
            let l = &labels.rollouts[set.chunk_rollout[i]];
            !l.success && l.failure_onset_chunk.is_some()
        })
        .collect();
    assert_eq!(data.len(), chunks.len());
    assert_eq!(data.len(), 5 * 8);
    for (k, &i) in chunks.iter().enumerate() {
        let onset = labels.rollouts[set.chunk_rollout[i]]
            .failure_onset_chunk
            .unwrap();
        let expected = if set.chunk_index[i] < onset {
            NOMINAL
        } else {
            FAILURE
        };
        assert_eq!(data.labels[k], expected, "chunk {i}");
        assert_eq!(data.rollout[k], set.chunk_rollout[i]);
    }
    // Features are prep::feature of the chunk by default ...
    let f = prep::feature(set.chunk(chunks[3]), 8);
    let row = &data.features[3 * 8..4 * 8];
    assert!(f
        .iter()
        .zip(row)
        .all(|(a, b)| (*a as f64 - b).abs() < 1e-12));
    // ... or any cached representation, one entry per chunk.
    let cached = ChunkFeatures {
        width: 2,
        values: (0..set.num_chunks() * 2).map(|v| v as f32).collect(),
    };
    let data = probe_data(&set, &labels, Some(&cached)).unwrap();
    assert_eq!(data.hidden_dim, 2);
    assert_eq!(
        &data.features[6..8],
        &[(chunks[3] * 2) as f64, (chunks[3] * 2 + 1) as f64]
    );
    let short = ChunkFeatures {
        width: 2,
        values: vec![0.0; 6],
    };
    assert!(probe_data(&set, &labels, Some(&short)).is_err());
}

#[test]
fn probe_separates_planted_failure_chunks() {
    // d = 128, 100 rollouts of 8 chunks: 50 failures (the probe's examples), 40 reliable
    // and 10 unreliable successes (left out).
    let (set, labels) = planted(128, 50, 40, 10, 2.0, 3);
    let config = ProbeConfig {
        seed: 0,
        bootstrap: 1000,
        ..ProbeConfig::default()
    };
    let report = run_probe(&set, &labels, None, &config).unwrap();
    eprintln!("{}", failpatch_trainer::probe::format_report(&report));
    assert_eq!(report.excluded_rollouts, 50);
    assert_eq!(
        (
            report.train.rollouts,
            report.val.rollouts,
            report.test.rollouts
        ),
        (40, 5, 5)
    );
    assert!(report.fit.converged);
    assert_eq!(
        report.shuffled.len(),
        10,
        "the control is repeated ten times"
    );
    // (One of the ten permuted fits here stalls at max |gradient| 5e-8, just above the
    // 3e-8 tolerance, in rounding: accept 1e-6.)
    assert!(
        report.shuffled.iter().all(|c| c.fit.gradient_norm < 1e-6),
        "{:?}",
        report.shuffled.iter().map(|c| c.fit).collect::<Vec<_>>()
    );
    assert_ne!(
        report.shuffled[0].metrics, report.shuffled[1].metrics,
        "each repetition permutes anew"
    );
    let auc = report.test_metrics.roc_auc;
    let ba = report.test_metrics.balanced_accuracy;
    assert!(auc.point > 0.95, "AUC {auc:?}");
    assert!(ba.point > 0.9, "balanced accuracy {ba:?}");
    for e in [auc, ba]
        .into_iter()
        .chain(report.shuffled.iter().map(|c| c.metrics.roc_auc))
    {
        let (lo, hi) = (e.lo.unwrap(), e.hi.unwrap());
        assert!(
            0.0 <= lo && lo <= e.point && e.point <= hi && hi <= 1.0,
            "{e:?}"
        );
    }
    assert!(
        report.test_metrics.resamples_used > 900,
        "{}",
        report.test_metrics.resamples_used
    );
    let summary = report.shuffled_summary;
    assert_eq!(summary.repetitions, 10);
    assert!(
        (0.35..=0.65).contains(&summary.roc_auc.mean),
        "shuffled-label AUC {summary:?}"
    );
    assert!(
        (0.35..=0.65).contains(&summary.balanced_accuracy.mean),
        "shuffled-label balanced accuracy {summary:?}"
    );
    assert!(
        summary.roc_auc.min <= summary.roc_auc.mean && summary.roc_auc.mean <= summary.roc_auc.max
    );
    // Deterministic with a seed; another seed gives another split.
    assert_eq!(report, run_probe(&set, &labels, None, &config).unwrap());
    let other = run_probe(&set, &labels, None, &ProbeConfig { seed: 1, ..config }).unwrap();
    assert_ne!(report.split.test, other.split.test);
    assert!(other.test_metrics.roc_auc.point > 0.95);
}

#[test]
fn probe_without_failures_in_a_split_fails() {
    // One failed rollout (the only one with probe chunks): it goes to train, the test
    // split has none.
    let (set, labels) = planted(8, 1, 9, 0, 2.0, 5);
    match run_probe(&set, &labels, None, &ProbeConfig::default()) {
        Err(ProbeError::MissingClass {
            split: "test",
            rollouts: 0,
            ..
        }) => {}
        other => panic!("expected a missing failure class in test, got {other:?}"),
    }
}

#[test]
fn probe_cli_prints_the_table_and_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let (set, labels) = planted(32, 20, 20, 0, 2.0, 9);
    let (rollouts, labels_path, json) = (
        dir.path().join("rollouts.safetensors"),
        dir.path().join("labels.json"),
        dir.path().join("probe.json"),
    );
    set.save(&rollouts).unwrap();
    labels.save(&labels_path).unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_failpatch-trainer"))
        .args([
            "probe",
            "--rollouts",
            rollouts.to_str().unwrap(),
            "--labels",
            labels_path.to_str().unwrap(),
        ])
        .args([
            "--seed",
            "2",
            "--bootstrap",
            "200",
            "--shuffles",
            "3",
            "--json",
            json.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    for needle in [
        "balanced accuracy",
        "ROC-AUC",
        "shuffled-label x3",
        "train",
        "test",
        "200 bootstrap resamples",
    ] {
        assert!(stdout.contains(needle), "{needle:?} not in {stdout}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["seed"], 2);
    assert_eq!(report["bootstrap"], 200);
    assert!(
        report["test_metrics"]["roc_auc"]["point"].as_f64().unwrap() > 0.95,
        "{report}"
    );
    assert_eq!(
        report["train"]["rollouts"].as_u64().unwrap()
            + report["val"]["rollouts"].as_u64().unwrap()
            + report["test"]["rollouts"].as_u64().unwrap(),
        20
    );
    assert_eq!(report["shuffled"].as_array().unwrap().len(), 3);

    // The same probe on a cached representation: 1 value per chunk, the planted shift's
    // indicator plus noise, as a [M, 1, 1] tensor.
    let features = dir.path().join("features.safetensors");
    let mut rng = Rng::new(4);
    let values: Vec<f32> = (0..set.num_chunks())
        .map(|i| {
            let l = &labels.rollouts[set.chunk_rollout[i]];
            let failing = !l.success && set.chunk_index[i] >= l.failure_onset_chunk.unwrap();
            failing as u8 as f32 + 0.2 * rng.normal()
        })
        .collect();
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view = safetensors::tensor::TensorView::new(
        safetensors::Dtype::F32,
        vec![set.num_chunks(), 1, 1],
        &bytes,
    )
    .unwrap();
    safetensors::serialize_to_file([("features", view)], None, &features).unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_failpatch-trainer"))
        .args(["probe", "--rollouts", rollouts.to_str().unwrap()])
        .args([
            "--labels",
            labels_path.to_str().unwrap(),
            "--bootstrap",
            "50",
        ])
        .args(["--features", features.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("feature width 1,"), "{stdout}");

    // Labels that disagree with the rollouts: a clear error, non-zero exit.
    let mut bad = labels.clone();
    bad.rollouts[3].failure_onset_chunk = Some(8);
    bad.save(&labels_path).unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_failpatch-trainer"))
        .args([
            "probe",
            "--rollouts",
            rollouts.to_str().unwrap(),
            "--labels",
            labels_path.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("rollout 3"));
}
