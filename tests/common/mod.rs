//! Helpers shared by the integration tests: paths, the reference's Python, the CLI
//! binary, and reading tensors for comparison.
#![allow(dead_code)]

use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root (the test may belong to the root package or to `runtime/`).
pub fn root() -> PathBuf {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    manifest
        .ancestors()
        .find(|dir| dir.join("tests/reference").is_dir())
        .expect("workspace root with tests/reference")
        .to_path_buf()
}

/// The Python of the reference venv (`FAILPATCH_PYTHON` overrides it).
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("FAILPATCH_PYTHON") {
        return p.into();
    }
    let venv = root().join(".venv/bin/python");
    assert!(
        venv.exists(),
        "the reference venv is missing: run `bash scripts/test.sh` (it creates .venv)"
    );
    venv
}

/// Runs the numpy REB reference CLI with `args`, panicking with its stderr on failure.
pub fn reference(args: &[&str]) {
    reference_script("reb_reference.py", args)
}

/// Runs `tests/reference/SCRIPT` with `args`, panicking with its stderr on failure.
pub fn reference_script(script: &str, args: &[&str]) {
    let out = Command::new(python())
        .arg(root().join("tests/reference").join(script))
        .args(args)
        .output()
        .expect("run the numpy reference");
    assert!(
        out.status.success(),
        "reference {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The numpy reference's patch of `hidden` (a safetensors file holding `z` as
/// `action_hidden`) with `reb`, in `precision` on the forced `route`: `(dZ, v)` in f64.
/// Its output is written into `dir`.
pub fn reference_patch(
    dir: &Path,
    reb: &Path,
    hidden: &Path,
    z: &[f32],
    precision: &str,
    route: u32,
) -> (Vec<f64>, Vec<f64>) {
    let out = dir.join(format!("ref_{precision}_{route}.safetensors"));
    let path = |p: &Path| p.to_str().unwrap().to_string();
    reference(&[
        "patch",
        "--reb",
        &path(reb),
        "--hidden",
        &path(hidden),
        "--out",
        &path(&out),
        "--precision",
        precision,
        "--route",
        &route.to_string(),
    ]);
    let dz = read(&out, "patched_hidden")
        .data
        .iter()
        .zip(z)
        .map(|(p, &z)| p - z as f64)
        .collect();
    (dz, read(&out, "action").data)
}

/// A tensor read back as f64 values with its shape.
pub struct Values {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

/// Reads tensor `name` (F64, F32 or I64) from a safetensors file.
pub fn read(path: &Path, name: &str) -> Values {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let file = SafeTensors::deserialize(&bytes).expect("valid safetensors");
    let view = file
        .tensor(name)
        .unwrap_or_else(|_| panic!("{}: no tensor {name}", path.display()));
    let data = match view.dtype() {
        Dtype::F64 => view
            .data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
            .collect(),
        Dtype::F32 => view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64)
            .collect(),
        Dtype::I64 => view
            .data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f64)
            .collect(),
        other => panic!("{name}: unexpected dtype {other:?}"),
    };
    Values {
        shape: view.shape().to_vec(),
        data,
    }
}

/// Norm-wise relative error `||got - want|| / max(||want||, tiny)`.
pub fn rel_err(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "length mismatch");
    let diff: f64 = got.iter().zip(want).map(|(a, b)| (a - b).powi(2)).sum();
    let norm: f64 = want.iter().map(|b| b * b).sum();
    diff.sqrt() / norm.sqrt().max(1e-30)
}

/// Deterministic f32 values in [-scale, scale).
pub fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}
