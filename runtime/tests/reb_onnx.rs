//! The ONNX exports of the REB (`failpatch::reb::onnx_export`), run by ONNX Runtime
//! through the ort backend's environment, agree with [`Patcher::patch`] on `v`, `Z'`,
//! the probabilities and the route, for Null-routed and expert-routed hidden states, in
//! every variant (Top-1 branches, Top-1 gather, dense), on small shapes (every route of
//! the Top-1 branch tree) and on the paper's shapes.
//!
//! Without the ONNX Runtime library (no `.venv` wheel, no `ORT_DYLIB_PATH`) the tests
//! print a skip note, unless `FAILPATCH_REQUIRE_TOOLS=1` makes that a failure.
#![cfg(feature = "ort")]

use failpatch::backend::ort::{find_library, session_from_memory};
use failpatch::reb::onnx_export::{OUTPUT_ACTION, OUTPUT_PATCHED, OUTPUT_PROBS, OUTPUT_ROUTE};
use failpatch::reb::{
    export_reb_onnx, onnx_export::INPUT_HIDDEN, InitOptions, OnnxVariant, RebWeights, Rng,
};
use failpatch::{Patcher, Reb};
use ort::session::{Session, SessionInputValue};
use ort::value::TensorRef;
use std::collections::BTreeSet;
use std::sync::Arc;

const ROWS: usize = 50;
const TOLERANCE: f64 = 1e-4;

/// True when ONNX Runtime can be loaded; otherwise a skip note, or a panic when
/// FAILPATCH_REQUIRE_TOOLS is set.
fn ort_available(test: &str) -> bool {
    match find_library() {
        Ok(_) => true,
        Err(reason) => {
            assert!(
                std::env::var_os("FAILPATCH_REQUIRE_TOOLS").is_none(),
                "{test}: ONNX Runtime is required (FAILPATCH_REQUIRE_TOOLS is set): {reason}"
            );
            eprintln!("{test}: SKIPPED: {reason}");
            false
        }
    }
}

/// What one engine computed for one chunk.
struct Outputs {
    action: Vec<f32>,
    patched: Vec<f32>,
    probs: Vec<f32>,
    route: u32,
}

fn run_ort(session: &mut Session, z: &[f32], d: usize) -> Outputs {
    let input: SessionInputValue<'_> = TensorRef::from_array_view((vec![ROWS, d], z))
        .expect("input tensor")
        .into();
    let outputs = session
        .run(vec![(INPUT_HIDDEN.to_string(), input)])
        .expect("ONNX Runtime runs the export");
    let f32s = |name: &str| -> Vec<f32> {
        outputs[name]
            .try_extract_tensor::<f32>()
            .unwrap_or_else(|e| panic!("output `{name}`: {e}"))
            .1
            .to_vec()
    };
    let (shape, route) = outputs[OUTPUT_ROUTE]
        .try_extract_tensor::<i64>()
        .expect("int64 route");
    assert_eq!(shape.iter().copied().collect::<Vec<_>>(), [1]);
    Outputs {
        action: f32s(OUTPUT_ACTION),
        patched: f32s(OUTPUT_PATCHED),
        probs: f32s(OUTPUT_PROBS),
        route: u32::try_from(route[0]).expect("route >= 0"),
    }
}

fn run_patcher(patcher: &mut Patcher, z: &[f32], d: usize, a: usize) -> Outputs {
    let mut action = vec![0.0; ROWS * a];
    let mut patched = vec![0.0; ROWS * d];
    let info = patcher
        .patch(z, ROWS, d, Some(&mut action), Some(&mut patched))
        .expect("patch");
    Outputs {
        action,
        patched,
        probs: info.probs[..info.num_routes as usize].to_vec(),
        route: info.route,
    }
}

/// `max |x - y| / max |y|`.
fn relative_error(x: &[f32], y: &[f32]) -> f64 {
    assert_eq!(x.len(), y.len());
    let diff = x
        .iter()
        .zip(y)
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .fold(0.0, f64::max);
    let scale = y.iter().map(|&b| (b as f64).abs()).fold(0.0, f64::max);
    diff / scale.max(1e-30)
}

fn hidden_states(seed: u64, rows: usize, d: usize) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..rows * d).map(|_| rng.normal()).collect()
}

/// A REB file's bytes with the given metadata scalars.
fn reb_bytes(options: &InitOptions, eps: &str, scale: &str) -> Vec<u8> {
    reb_bytes_with(options, eps, scale, |_| {})
}

/// [`reb_bytes`] with `edit` applied to the tensors first.
fn reb_bytes_with(
    options: &InitOptions,
    eps: &str,
    scale: &str,
    edit: impl FnOnce(&mut [failpatch::reb::NamedTensor]),
) -> Vec<u8> {
    let mut tensors = options.tensors().expect("valid shapes");
    edit(&mut tensors);
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|t| t.values.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views: Vec<(&str, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .zip(&bytes)
        .map(|(t, b)| {
            (
                t.name.as_str(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, t.shape.clone(), b)
                    .expect("view"),
            )
        })
        .collect();
    let metadata = [
        ("format", "failpatch-reb"),
        ("version", "1"),
        ("layer_norm_eps", eps),
        ("residual_scale", scale),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect();
    safetensors::serialize(views, Some(metadata)).expect("serialize")
}

/// Runs both exports of `bytes` and the patcher on each hidden-state seed; returns the
/// routes the chunks took.
fn compare(label: &str, bytes: &[u8], seeds: &[u64]) -> BTreeSet<u32> {
    let reb = Arc::new(Reb::from_bytes(bytes).expect("valid REB"));
    let dims = reb.dims();
    let (d, a) = (dims.hidden_dim, dims.action_dim);
    let weights = RebWeights::from_safetensors(bytes).expect("weights");
    let mut patcher = Patcher::new(reb, ROWS).expect("patcher");
    let expected: Vec<(Vec<f32>, Outputs)> = seeds
        .iter()
        .map(|&seed| {
            let z = hidden_states(seed, ROWS, d);
            let out = run_patcher(&mut patcher, &z, d, a);
            (z, out)
        })
        .collect();
    for variant in [
        OnnxVariant::Top1,
        OnnxVariant::Top1Gather,
        OnnxVariant::Dense,
    ] {
        let model = export_reb_onnx(&weights, variant);
        let mut session = session_from_memory(&model, 1).expect("ONNX Runtime loads the export");
        for ((z, want), seed) in expected.iter().zip(seeds) {
            let got = run_ort(&mut session, z, d);
            let case = format!("{label} {} seed {seed}", variant.name());
            assert_eq!(
                got.route, want.route,
                "{case}: route (probs {:?})",
                want.probs
            );
            let errors = [
                ("action", relative_error(&got.action, &want.action)),
                (
                    "patched_hidden",
                    relative_error(&got.patched, &want.patched),
                ),
                ("probs", relative_error(&got.probs, &want.probs)),
            ];
            for (name, error) in errors {
                assert!(
                    error <= TOLERANCE,
                    "{case}: {name} relative error {error:e} > {TOLERANCE:e}"
                );
            }
            if want.route == 0 {
                assert_eq!(got.patched, *z, "{case}: the Null route keeps Z");
            }
        }
    }
    expected.iter().map(|(_, o)| o.route).collect()
}

fn small(null_bias: f32, seed: u64) -> InitOptions {
    InitOptions {
        hidden_dim: 64,
        expert_dim: 32,
        num_experts: 4,
        action_dim: 8,
        seed,
        null_bias,
        ..InitOptions::default()
    }
}

#[test]
fn small_exports_match_the_patcher_on_every_route() {
    if !ort_available("small_exports_match_the_patcher_on_every_route") {
        return;
    }
    let seeds: Vec<u64> = (0..24).collect();
    // Natural routing (no preference for Null) reaches the Null route and experts.
    let mut routes = compare("small natural", &small(0.0, 1).to_bytes().unwrap(), &seeds);
    // A strong Null bias forces Null; a strong negative one forces an expert.
    let null = compare(
        "small null",
        &small(50.0, 2).to_bytes().unwrap(),
        &seeds[..4],
    );
    assert_eq!(null, BTreeSet::from([0]));
    let experts = compare(
        "small expert",
        &small(-50.0, 3).to_bytes().unwrap(),
        &seeds[..8],
    );
    assert!(!experts.contains(&0));
    routes.extend(null);
    routes.extend(experts);
    assert!(routes.contains(&0), "routes seen: {routes:?}");
    assert!(routes.len() >= 3, "routes seen: {routes:?}");
}

#[test]
fn small_exports_run_the_chosen_expert_on_every_route() {
    if !ort_available("small_exports_run_the_chosen_expert_on_every_route") {
        return;
    }
    // K = 5: the Top-1 branch tree is unbalanced (1-2 | 3 | 4-5), so every depth is hit.
    let options = InitOptions {
        num_experts: 5,
        ..small(0.0, 5)
    };
    for route in 0..=options.num_experts {
        let bytes = reb_bytes_with(&options, "1e-5", "0.5", |tensors| {
            let bias = tensors
                .iter_mut()
                .find(|t| t.name == "router.proj.bias")
                .expect("router.proj.bias");
            bias.values.fill(0.0);
            bias.values[route] = 50.0;
        });
        let seen = compare(&format!("small route {route}"), &bytes, &[0, 1]);
        assert_eq!(seen, BTreeSet::from([route as u32]));
    }
}

#[test]
fn small_exports_honour_eps_and_residual_scale() {
    if !ort_available("small_exports_honour_eps_and_residual_scale") {
        return;
    }
    let bytes = reb_bytes(&small(0.0, 4), "1e-3", "0.5");
    let routes = compare("small eps/scale", &bytes, &(0..16).collect::<Vec<_>>());
    assert!(routes.iter().any(|&r| r > 0), "routes seen: {routes:?}");
}

#[test]
fn paper_shape_exports_match_the_patcher() {
    if !ort_available("paper_shape_exports_match_the_patcher") {
        return;
    }
    let null = InitOptions {
        null_bias: 50.0,
        ..InitOptions::default()
    };
    assert_eq!(
        compare("paper null", &null.to_bytes().unwrap(), &[0]),
        BTreeSet::from([0])
    );
    let expert = InitOptions {
        null_bias: -50.0,
        ..InitOptions::default()
    };
    let routes = compare("paper expert", &expert.to_bytes().unwrap(), &[0, 1]);
    assert!(!routes.contains(&0), "routes seen: {routes:?}");
}
