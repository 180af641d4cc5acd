//! The Rust REB against the independent numpy reference (tests/reference), on golden
//! cases it generates: several shapes, F32/BF16/F16 weights, natural and forced routes,
//! ties, the norm guard, residual scale and eps. Every kernel is checked, and the same
//! body runs through the C ABI (common/surface.rs).

#[path = "common/bins.rs"]
mod bins;
#[path = "common/kernels.rs"]
mod kernels;

#[path = "../../tests/common/mod.rs"]
mod common;
#[path = "common/surface.rs"]
mod surface;

use common::{read, reference, rel_err};
use failpatch::tensor_file::read_f32;
use std::path::Path;
use std::process::Command;
use surface::{CAbi, RustApi, Surface};

/// f32 compute against float64 on the file's exact values.
const TOLERANCE: f64 = 1e-5;

struct Case {
    name: String,
    reb: String,
    hidden: String,
    expected: String,
    route: u32,
    max_patch_norm: Option<f32>,
    has_action: bool,
}

fn cases(dir: &Path) -> Vec<Case> {
    let text = std::fs::read_to_string(dir.join("cases.json")).expect("cases.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("cases.json parses");
    let list = json.as_array().expect("a list of cases");
    assert!(
        list.len() >= 20,
        "expected the full golden set, got {}",
        list.len()
    );
    list.iter()
        .map(|c| Case {
            name: c["name"].as_str().unwrap().to_string(),
            reb: c["reb"].as_str().unwrap().to_string(),
            hidden: c["hidden"].as_str().unwrap().to_string(),
            expected: c["expected"].as_str().unwrap().to_string(),
            route: c["route"].as_u64().unwrap() as u32,
            max_patch_norm: c["max_patch_norm"].as_f64().map(|v| v as f32),
            has_action: c["A"].as_u64().is_some(),
        })
        .collect()
}

fn check(
    case: &Case,
    dir: &Path,
    route: u32,
    probs: &[f64],
    patched: &[f64],
    action: Option<&[f64]>,
    what: &str,
) {
    let expected = dir.join(&case.expected);
    assert_eq!(
        route as f64,
        read(&expected, "route").data[0],
        "{what} {}: route",
        case.name
    );
    assert_eq!(
        route, case.route,
        "{what} {}: route vs cases.json",
        case.name
    );
    let e = rel_err(probs, &read(&expected, "probs").data);
    assert!(e <= TOLERANCE, "{what} {}: probs rel err {e:e}", case.name);
    let e = rel_err(patched, &read(&expected, "patched_hidden").data);
    assert!(
        e <= TOLERANCE,
        "{what} {}: patched_hidden rel err {e:e}",
        case.name
    );
    if let Some(action) = action {
        let e = rel_err(action, &read(&expected, "action").data);
        assert!(e <= TOLERANCE, "{what} {}: action rel err {e:e}", case.name);
    }
}

fn golden_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("temp dir");
    reference(&["goldens", "--out", dir.path().to_str().unwrap()]);
    dir
}

/// The golden cases through one surface (one body for the Rust API and the C ABI).
fn golden_cases_through(surface: &dyn Surface, dir: &Path) {
    let what = surface.name();
    for case in cases(dir) {
        let hidden = read_f32(&dir.join(&case.hidden), "action_hidden").unwrap();
        let d = *hidden.shape.last().unwrap();
        let rows = hidden.values.len() / d;
        let out = surface
            .patch(
                &dir.join(&case.reb),
                &hidden.values,
                rows,
                d,
                case.max_patch_norm,
            )
            .unwrap_or_else(|e| panic!("{what} {}: {e}", case.name));
        assert_eq!(
            !out.action.is_empty(),
            case.has_action,
            "{what} {}",
            case.name
        );
        if let (Some(_), Some(clamped)) = (case.max_patch_norm, out.clamped_rows) {
            if out.route != 0 {
                assert!(clamped > 0, "{what} {}: the guard should clamp", case.name);
            }
        }
        let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
        let action = f64s(&out.action);
        check(
            &case,
            dir,
            out.route,
            &f64s(&out.probs),
            &f64s(&out.patched),
            case.has_action.then_some(&action[..]),
            &what,
        );
    }
}

#[test]
fn rust_api_matches_the_numpy_reference_with_every_kernel() {
    let dir = golden_dir();
    for kernel in kernels::f32_kernels("golden") {
        golden_cases_through(&RustApi { kernel }, dir.path());
    }
}

#[test]
fn c_abi_matches_the_numpy_reference() {
    let dir = golden_dir();
    golden_cases_through(&CAbi, dir.path());
}

#[test]
fn cli_patch_matches_the_numpy_reference() {
    let dir = golden_dir();
    let dir = dir.path();
    for case in cases(dir).iter().filter(|c| c.max_patch_norm.is_none()) {
        let out = dir.join(format!("{}.cli.safetensors", case.name));
        let status = Command::new(bins::failpatch_cli())
            .args(["patch", "--reb"])
            .arg(dir.join(&case.reb))
            .arg("--hidden")
            .arg(dir.join(&case.hidden))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            status.status.success(),
            "{}: {}",
            case.name,
            String::from_utf8_lossy(&status.stderr)
        );
        let route = read(&out, "route");
        assert_eq!(route.shape, vec![1]);
        let action = case.has_action.then(|| read(&out, "action").data);
        check(
            case,
            dir,
            route.data[0] as u32,
            &read(&out, "probs").data,
            &read(&out, "patched_hidden").data,
            action.as_deref(),
            "cli",
        );
    }
}

/// `failpatch init-reb` files of arbitrary consistent shapes and dtypes, patched by the
/// CLI and by the reference: the same route, probabilities, states and actions.
#[test]
fn init_reb_files_of_any_shape_agree_with_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let shapes = [
        (8, 4, 1, 2, 1, "f32"),
        (40, 24, 5, 0, 7, "bf16"),
        (72, 56, 15, 9, 20, "f16"),
        (128, 96, 8, 32, 50, "f32"),
        (1024, 704, 8, 32, 50, "bf16"),
    ];
    for (i, &(d, d_e, k, a, h, dtype)) in shapes.iter().enumerate() {
        let reb = dir.join(format!("r{i}.safetensors"));
        let run = |args: &[&str]| {
            let out = Command::new(bins::failpatch_cli())
                .args(args)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "{args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        let (d_s, de_s, k_s, a_s, seed) = (
            d.to_string(),
            d_e.to_string(),
            k.to_string(),
            a.to_string(),
            (i + 3).to_string(),
        );
        run(&[
            "init-reb",
            "--out",
            reb.to_str().unwrap(),
            "--hidden-dim",
            &d_s,
            "--expert-dim",
            &de_s,
            "--experts",
            &k_s,
            "--action-dim",
            &a_s,
            "--seed",
            &seed,
            "--dtype",
            dtype,
        ]);
        let hidden = dir.join(format!("h{i}.safetensors"));
        let z = common::values(h * d, i as u64 + 1, 2.0);
        failpatch::tensor_file::write(
            &hidden,
            &[failpatch::tensor_file::OutTensor::f32(
                "action_hidden",
                vec![h, d],
                &z,
            )],
        )
        .unwrap();
        let (ours, theirs) = (
            dir.join(format!("o{i}.safetensors")),
            dir.join(format!("e{i}.safetensors")),
        );
        run(&[
            "patch",
            "--reb",
            reb.to_str().unwrap(),
            "--hidden",
            hidden.to_str().unwrap(),
            "--out",
            ours.to_str().unwrap(),
        ]);
        reference(&[
            "patch",
            "--reb",
            reb.to_str().unwrap(),
            "--hidden",
            hidden.to_str().unwrap(),
            "--out",
            theirs.to_str().unwrap(),
        ]);
        assert_eq!(
            read(&ours, "route").data,
            read(&theirs, "route").data,
            "shape {i}: route"
        );
        for name in ["probs", "patched_hidden"]
            .into_iter()
            .chain((a > 0).then_some("action"))
        {
            let e = rel_err(&read(&ours, name).data, &read(&theirs, name).data);
            assert!(
                e <= TOLERANCE,
                "shape {i} ({d},{d_e},{k},{a},{h},{dtype}): {name} rel err {e:e}"
            );
        }
    }
}
