//! The Preserve-Redirect-Trust objective against the independent float64 numpy reference
//! (`tests/reference/trainer_loss_reference.py`, written from the paper's equations as
//! issue 16 and docs/method.md state them and the conventions of `loss.rs`'s module doc only).
//!
//! The reference writes a contract-1 REB (non-zero down projections, layer-norm eps 1e-3 and
//! residual scale 0.75 in the header), a batch of demo / H+ / H- chunks built so that every
//! branch of the objective is taken, and the expected terms of eight cases: default and
//! non-default weights after and during the warm-up (the demo router target with and
//! without Null), and four steps of the paper's 30k-step run (0, 4999, 5000, 29999) whose
//! T_d and warm-up the reference derives from the step itself, while the Rust side takes
//! them from `TrainConfig::default().schedule(step)`. Every term of `LossValues` must match
//! within a relative 1e-5, and the branch counts the reference reports must be the ones the
//! fixture was designed for.

#[path = "../../tests/common/mod.rs"]
mod common;

use candle_core::{DType, Device, Tensor};
use failpatch_trainer::data::FrozenProjection;
use failpatch_trainer::loss::{
    objective, DemoBatch, LossValues, LossWeights, MinusBatch, StepSchedule,
};
use failpatch_trainer::model::TrainableReb;
use failpatch_trainer::train::TrainConfig;
use serde_json::Value;
use std::path::Path;

/// Relative to the size of the value compared (every compared term is non-zero).
const REL_TOL: f64 = 1e-5;

const TERMS: [&str; 6] = [
    "expert",
    "router_demo",
    "preserve",
    "redirect",
    "trust",
    "total",
];

fn term(values: &LossValues, name: &str) -> f64 {
    match name {
        "expert" => values.expert,
        "router_demo" => values.router_demo,
        "preserve" => values.preserve,
        "redirect" => values.redirect,
        "trust" => values.trust,
        "total" => values.total,
        other => panic!("unknown term {other}"),
    }
}

/// Tensor `name` of a safetensors file (stored as F32) on the CPU.
fn tensor(path: &Path, name: &str) -> Tensor {
    let v = common::read(path, name);
    let data: Vec<f32> = v.data.iter().map(|&x| x as f32).collect();
    Tensor::from_vec(data, v.shape, &Device::Cpu).expect("tensor")
}

fn f(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("expected.json: {key} is not a number: {v}"))
}

fn weights_of(v: &Value) -> LossWeights {
    LossWeights {
        lambda_rd: f(v, "lambda_rd"),
        lambda_p: f(v, "lambda_p"),
        lambda_r: f(v, "lambda_r"),
        lambda_t: f(v, "lambda_t"),
        lambda_u: f(v, "lambda_u"),
        temperature: f(v, "temperature"),
        null_margin: f(v, "null_margin"),
        lambda_margin: f(v, "lambda_margin"),
        gain_margin: f(v, "gain_margin"),
        prob_floor: 1e-6,
    }
}

fn rel(got: f64, want: f64) -> f64 {
    (got - want).abs() / want.abs().max(1e-30)
}

fn close(got: f64, want: f64) -> bool {
    (got - want).abs() <= REL_TOL * want.abs()
}

/// The branch counts each case was designed for (see the fixture in the reference):
/// (case, demo Null targets, demo w targets, demo classes, H+ chunks with p_0 clamped,
/// H- chunks with q = Null, H- chunks with q = softmax). The warm-up only changes the demo
/// columns: Preserve's `-log p_0` (with its clamp) and Redirect's Null target stay on.
const DESIGN: [(&str, u64, u64, u64, u64, u64, u64); 8] = [
    ("default_after_warmup", 2, 4, 4, 1, 3, 3),
    ("default_warmup", 0, 6, 3, 1, 3, 3),
    ("custom_after_warmup", 2, 4, 4, 1, 2, 4),
    ("custom_warmup", 0, 6, 3, 1, 2, 4),
    ("paper_step_0", 0, 6, 3, 1, 3, 3),
    ("paper_step_4999", 0, 6, 3, 1, 3, 3),
    ("paper_step_5000", 2, 4, 4, 1, 3, 3),
    ("paper_step_29999", 2, 4, 4, 1, 3, 3),
];

fn count(branches: &Value, key: &str) -> u64 {
    branches[key]
        .as_u64()
        .unwrap_or_else(|| panic!("branches: {key} missing: {branches}"))
}

fn check_branches(name: &str, branches: &Value) {
    let &(_, null_t, w_t, classes, clamped, q_null, q_soft) = DESIGN
        .iter()
        .find(|d| d.0 == name)
        .unwrap_or_else(|| panic!("case {name} is not in DESIGN"));
    let got = (
        count(branches, "demo_null_targets"),
        count(branches, "demo_w_targets"),
        count(branches, "demo_classes"),
        count(branches, "plus_p0_clamped"),
        count(branches, "minus_q_null"),
        count(branches, "minus_q_softmax"),
    );
    assert_eq!(
        got,
        (null_t, w_t, classes, clamped, q_null, q_soft),
        "{name}: branch coverage differs from the design: {branches}"
    );
    assert!(
        count(branches, "minus_hinge_active") >= 1,
        "{name}: no active hinge: {branches}"
    );
    assert!(
        count(branches, "minus_hinge_inactive") >= 1,
        "{name}: no inactive hinge: {branches}"
    );
}

struct Fixture {
    _dir: tempfile::TempDir,
    model: TrainableReb,
    demo: DemoBatch,
    plus: Tensor,
    minus: MinusBatch,
    cases: Vec<Value>,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().to_str().expect("utf-8 temp path").to_string();
    common::reference_script("trainer_loss_reference.py", &["fixture", "--out", &out]);
    let reb = dir.path().join("reb.safetensors");
    let batch = dir.path().join("batch.safetensors");
    let projection = FrozenProjection::load(&reb).expect("action_proj of the fixture");
    let model = TrainableReb::from_file(&reb, &projection, &Device::Cpu).expect("load the REB");
    // The runtime keeps the header values as f32.
    assert!(
        (model.layer_norm_eps - 1e-3).abs() < 1e-9,
        "layer_norm_eps is read from the file"
    );
    assert!(
        (model.residual_scale - 0.75).abs() < 1e-9,
        "residual_scale is read from the file"
    );
    let expected: Value = serde_json::from_slice(
        &std::fs::read(dir.path().join("expected.json")).expect("expected.json"),
    )
    .expect("valid expected.json");
    Fixture {
        demo: DemoBatch {
            hidden: tensor(&batch, "demo_hidden"),
            target: tensor(&batch, "demo_target"),
        },
        plus: tensor(&batch, "plus_hidden"),
        minus: MinusBatch {
            hidden: tensor(&batch, "minus_hidden"),
            prototypes: tensor(&batch, "minus_prototypes"),
        },
        cases: expected["cases"].as_array().expect("cases").clone(),
        model,
        _dir: dir,
    }
}

/// The case's schedule; for a step of the paper's run, the trainer's default schedule at
/// that step, which must agree with the one the reference derived.
fn schedule_of(case: &Value) -> StepSchedule {
    let given = StepSchedule {
        demo_temperature: f(case, "demo_temperature"),
        demo_null_target: case["demo_null_target"]
            .as_bool()
            .expect("demo_null_target"),
    };
    let Some(step) = case.get("step").and_then(Value::as_u64) else {
        return given;
    };
    let ours = TrainConfig::default().schedule(step as usize);
    assert_eq!(
        ours.demo_null_target, given.demo_null_target,
        "step {step}: warm-up (Null excluded from the demo target) differs from the paper's"
    );
    assert!(
        (ours.demo_temperature - given.demo_temperature).abs() <= 1e-12,
        "step {step}: T_d {} vs the reference's {}",
        ours.demo_temperature,
        given.demo_temperature
    );
    ours
}

#[test]
fn every_term_matches_the_float64_reference() {
    let fx = fixture();
    assert_eq!(fx.cases.len(), DESIGN.len());
    let mut worst = [0.0f64; TERMS.len()];
    let mut failures = Vec::new();
    for case in &fx.cases {
        let name = case["name"].as_str().expect("name");
        check_branches(name, &case["branches"]);
        let weights = weights_of(&case["weights"]);
        if name.starts_with("default") || name.starts_with("paper") {
            assert_eq!(weights, LossWeights::default(), "the paper's defaults");
        }
        let loss = objective(
            &fx.model,
            Some(&fx.demo),
            Some(&fx.plus),
            Some(&fx.minus),
            &weights,
            schedule_of(case),
        )
        .unwrap_or_else(|e| panic!("{name}: objective: {e}"));
        let total_tensor = loss
            .total
            .to_dtype(DType::F64)
            .and_then(|t| t.to_scalar::<f64>())
            .expect("scalar total");
        assert!(
            close(total_tensor, loss.values.total),
            "{name}: total tensor {total_tensor} != values.total {}",
            loss.values.total
        );
        for (i, t) in TERMS.iter().enumerate() {
            let want = f(&case["terms"], t);
            let got = term(&loss.values, t);
            worst[i] = worst[i].max(rel(got, want));
            println!(
                "{name:>18} {t:>12}: rust {got:.9e} reference {want:.9e} rel {:.2e}",
                rel(got, want)
            );
            if !close(got, want) {
                failures.push(format!("{name}: {t}: rust {got} vs reference {want}"));
            }
        }
    }
    for (t, w) in TERMS.iter().zip(worst) {
        println!("max relative error {t:>12}: {w:.3e}");
    }
    assert!(
        failures.is_empty(),
        "terms differ from the reference:\n{}",
        failures.join("\n")
    );
}

/// A branch given as `None` contributes 0, and the others are unchanged.
#[test]
fn missing_branches_contribute_zero() {
    let fx = fixture();
    let case = fx
        .cases
        .iter()
        .find(|c| c["name"] == "default_after_warmup")
        .expect("default_after_warmup");
    let want = &case["terms"];
    let weights = weights_of(&case["weights"]);
    let schedule = schedule_of(case);
    let run = |demo: Option<&DemoBatch>, plus: Option<&Tensor>, minus: Option<&MinusBatch>| {
        objective(&fx.model, demo, plus, minus, &weights, schedule)
            .expect("objective")
            .values
    };
    let check = |label: &str, got: LossValues, present: &[&str]| {
        let mut total = 0.0;
        for t in &TERMS[..5] {
            let g = term(&got, t);
            if present.contains(t) {
                let w = f(want, t);
                assert!(close(g, w), "{label}: {t}: rust {g} vs reference {w}");
                total += g * match *t {
                    "expert" => 1.0,
                    "router_demo" => weights.lambda_rd,
                    "preserve" => weights.lambda_p,
                    "redirect" => weights.lambda_r,
                    _ => weights.lambda_t,
                };
            } else {
                assert_eq!(g, 0.0, "{label}: {t} must be 0 without its branch");
            }
        }
        assert!(
            close(got.total, total),
            "{label}: total {} vs {total}",
            got.total
        );
    };
    check(
        "demos only",
        run(Some(&fx.demo), None, None),
        &["expert", "router_demo"],
    );
    check("H+ only", run(None, Some(&fx.plus), None), &["preserve"]);
    check(
        "H- only",
        run(None, None, Some(&fx.minus)),
        &["redirect", "trust"],
    );
    check("nothing", run(None, None, None), &[]);
}

/// Warm-up changes the demo router target and nothing else: every other term is the same,
/// bit for bit, with and without Null in the demo target (Preserve keeps `-log p_0`,
/// Redirect its Null target, from step 0).
#[test]
fn warm_up_changes_only_the_demo_router_target() {
    let fx = fixture();
    let weights = LossWeights::default();
    let run = |demo_null_target: bool| {
        objective(
            &fx.model,
            Some(&fx.demo),
            Some(&fx.plus),
            Some(&fx.minus),
            &weights,
            StepSchedule {
                demo_temperature: 0.6,
                demo_null_target,
            },
        )
        .expect("objective")
        .values
    };
    let (warm, after) = (run(false), run(true));
    assert_eq!(warm.expert, after.expert, "L_expert never sees Null");
    assert_eq!(warm.preserve, after.preserve);
    assert_eq!(warm.redirect, after.redirect);
    assert_eq!(warm.trust, after.trust);
    assert!(
        (warm.router_demo - after.router_demo).abs() > 1e-3,
        "the fixture has demos whose target is Null after warm-up: {} vs {}",
        warm.router_demo,
        after.router_demo
    );
}

/// The class of a target is its argmax with ties to the lowest index, and each chunk weighs
/// `B / (C * n_c)` (the fixture has no exact ties, so the tie rule is checked here).
#[test]
fn balanced_weights_break_ties_to_the_lowest_index() {
    let targets = vec![
        vec![0.4, 0.4, 0.2], // tie 0/1 -> class 0
        vec![0.0, 0.5, 0.5], // tie 1/2 -> class 1
        vec![0.0, 0.0, 1.0], // class 2
        vec![0.1, 0.2, 0.7], // class 2
    ];
    // B = 4, C = 3, n = (1, 1, 2).
    let want = [4.0 / 3.0, 4.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0];
    let got = failpatch_trainer::loss::balanced_weights(&targets);
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(want) {
        assert!(
            (g - w).abs() < 1e-12,
            "balanced weights {got:?} != {want:?}"
        );
    }
}
