//! One function per fuzz target. Each feeds the input to a parser's public entry point
//! (the same one the CLI, the sidecar or the C ABI uses), then, where the parser accepted
//! it, uses the result the way the runtime does next (a patch, an allocation sized by
//! the parsed numbers, an inference) and checks finite-or-error.
//!
//! A panic, an abort, a timeout or an allocation over libFuzzer's `-malloc_limit_mb` is a
//! finding. Every function returns `Ok` with a short summary when the input was accepted
//! and `Err` with the typed error's message when it was refused: the regression test
//! asserts the latter.

use crate::common::{assert_finite, raw_policy, scratch_sub, small_reb, small_reb_path, Bytes};
use failpatch::backend::BackendKind;
use failpatch::export::graph;
use failpatch::export::{Manifest, Observation, PreprocessSpec, TensorData};
use failpatch::policy::{Chunk, Noise, Policy};
use failpatch::preprocess::{image, Frame, Preprocessor, RawObservation};
use failpatch::shm::wire::{validate_request, PatchRequest, WIRE_VERSION};
use failpatch::{Patcher, PatcherOptions, Precision, Reb, RouteMode};
use serde_json::Value;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};

/// What a harness says about one input: `Ok(summary)` accepted, `Err(message)` refused
/// with a typed error.
pub type Outcome = Result<String, String>;

/// A deterministic finite input: `rows * d` values in [-2, 2].
fn finite_hidden(rows: usize, d: usize, seed: u32) -> Vec<f32> {
    (0..rows * d)
        .map(|i| ((i as f32 + 1.0) * 0.618_034 + seed as f32 * 0.1).sin() * 2.0)
        .collect()
}

/// Patches `hidden` (finite) with `patcher`; an OK answer must be finite.
fn patch_checked(
    patcher: &mut Patcher,
    hidden: &[f32],
    rows: usize,
    d: usize,
    action_dim: usize,
    what: &str,
) -> Outcome {
    let mut v = vec![0f32; rows * action_dim];
    let mut z = vec![0f32; rows * d];
    let action = (action_dim > 0).then_some(&mut v[..]);
    match patcher.patch(hidden, rows, d, action, Some(&mut z[..])) {
        Ok(info) => {
            assert_finite(&format!("{what}: v"), &v);
            assert_finite(&format!("{what}: Z'"), &z);
            let probs = &info.probs[..info.num_routes as usize];
            assert_finite(&format!("{what}: probs"), probs);
            Ok(format!("route {}", info.route))
        }
        Err(e) => Err(e.to_string()),
    }
}

// ---------------------------------------------------------------------------------------
// REB safetensors (reb/load.rs): Reb::from_bytes, then a patch of a finite input on every
// route and precision.

/// REB loading from bytes (contract 1) and the patch of a finite input.
pub fn reb_load(data: &[u8]) -> Outcome {
    let reb = Reb::from_bytes(data).map_err(|e| e.to_string())?;
    let dims = reb.dims();
    let (d, k, a) = (dims.hidden_dim, dims.num_experts, dims.action_dim);
    let reb = Arc::new(reb);
    let rows = 2;
    let hidden = finite_hidden(rows, d, data.len() as u32);
    let mut routes = vec![(RouteMode::Top1, Precision::F32)];
    routes.extend((1..=k as u32).map(|e| (RouteMode::Expert(e), Precision::F32)));
    routes.push((RouteMode::Top1, Precision::Bf16));
    routes.push((RouteMode::Top1, Precision::Int8));
    let mut last = Err("no patch".to_string());
    for (route_mode, precision) in routes {
        let options = PatcherOptions {
            max_rows: rows,
            route_mode,
            precision,
            ..PatcherOptions::default()
        };
        let mut patcher = match Patcher::with_options(reb.clone(), options) {
            Ok(p) => p,
            Err(e) => {
                last = Err(e.to_string());
                continue;
            }
        };
        let what = format!("REB patch ({route_mode:?}, {precision:?})");
        // A typed error on a finite input (e.g. NonFinite output): refused.
        last = Ok(patch_checked(&mut patcher, &hidden, rows, d, a, &what)?);
    }
    last
}

// ---------------------------------------------------------------------------------------
// Policy manifest (export/manifest.rs): Manifest::from_json, then the buffers a policy
// allocates from it (Chunk::for_manifest, Observation::zeros: what Policy::infer and
// fp_policy_infer do before running anything).

/// `policy.json` parsing and the allocations sized by it.
pub fn manifest(data: &[u8]) -> Outcome {
    let json: Value = serde_json::from_slice(data).map_err(|e| format!("json: {e}"))?;
    let m = Manifest::from_json(&json).map_err(|e| e.to_string())?;
    let chunk = Chunk::for_manifest(&m);
    let observation = Observation::zeros(&m.observation);
    Ok(format!(
        "{} inputs, chunk capacity {}",
        observation.tensors.len(),
        chunk.actions.capacity()
    ))
}

// ---------------------------------------------------------------------------------------
// Preprocess spec (export/preprocess_spec.rs): the input's top-level keys replace those
// of the raw test policy's manifest (so `observation` and `preprocess` can change
// together), then Manifest::from_json -> PreprocessSpec::from_json, Preprocessor::new
// (reads the tokenizer named by the spec, relative to the policy directory) and one
// observation from valid-looking raw inputs shaped by the spec.

fn base_manifest_json() -> &'static Value {
    static BASE: OnceLock<Value> = OnceLock::new();
    BASE.get_or_init(|| {
        let text = std::fs::read(raw_policy().dir.join("policy.json")).expect("policy.json");
        serde_json::from_slice(&text).expect("base manifest")
    })
}

/// The `preprocess` section (and the observation it fills).
pub fn preprocess_spec(data: &[u8]) -> Outcome {
    let input: Value = serde_json::from_slice(data).map_err(|e| format!("json: {e}"))?;
    let mut json = base_manifest_json().clone();
    match (&mut json, input) {
        (Value::Object(base), Value::Object(over)) => {
            for (k, v) in over {
                base.insert(k, v);
            }
        }
        (Value::Object(base), other) => {
            base.insert("preprocess".into(), other);
        }
        _ => unreachable!(),
    }
    let m = Manifest::from_json(&json).map_err(|e| e.to_string())?;
    let Some(spec) = m.preprocess.clone() else {
        return Err("no preprocess section".into());
    };
    // The parse alone is PreprocessSpec::from_json; call it directly as well.
    let direct = PreprocessSpec::from_json(&json["preprocess"], &m.observation)
        .map_err(|e| e.to_string())?;
    assert_eq!(
        direct, spec,
        "PreprocessSpec::from_json disagrees with Manifest"
    );
    let dir = &raw_policy().dir;
    let mut pre = Preprocessor::new(dir, &m).map_err(no_oom)?;
    // Raw inputs as a robot would give them: one mid-grey frame per required camera at
    // the model size (capped), the state at its q01..q99 midpoint, a short task.
    let frames_data: Vec<(String, usize, usize, Vec<u8>)> = spec
        .images
        .iter()
        .filter(|c| !c.optional)
        .map(|c| {
            let (h, w) = (c.height.min(64), c.width.min(64));
            (c.key.clone(), h, w, vec![128u8; h * w * 3])
        })
        .collect();
    let frames: Vec<Frame<'_>> = frames_data
        .iter()
        .map(|(camera, h, w, data)| Frame {
            camera,
            height: *h,
            width: *w,
            channels: 3,
            data,
        })
        .collect();
    let state: Option<Vec<f32>> = spec.state.as_ref().map(|s| {
        s.q01
            .iter()
            .zip(&s.q99)
            .map(|(a, b)| a / 2.0 + b / 2.0)
            .collect()
    });
    let raw = RawObservation {
        frames: &frames,
        state: state.as_deref(),
        task: "pick up the cube",
    };
    let observation = pre.observation(&raw).map_err(|e| e.to_string())?;
    check_observation(&observation);
    Ok(format!("{} tensors", observation.tensors.len()))
}

/// A typed error, unless it says the reader ran out of memory: a file read without a
/// size cap (under the regression test's 4 GiB address-space cap, `/dev/zero` ends as
/// "out of memory" instead of exhausting the machine).
fn no_oom(e: impl std::fmt::Display) -> String {
    let e = e.to_string();
    if e.contains("out of memory") || e.contains("memory allocation") {
        panic!("unbounded read: {e}");
    }
    e
}

fn check_observation(observation: &Observation) {
    for t in &observation.tensors {
        if let TensorData::F32(v) = &t.data {
            assert_finite(&format!("observation `{}`", t.name), v);
        }
    }
}

// ---------------------------------------------------------------------------------------
// ONNX decode, graph cut and external data (export/graph.rs, the tract-onnx protobuf
// types): read_model of the bytes, prepare (the prefix), cumsum_in_int32, prepare_step
// (external data is read from a small `ext.bin` next to the model), and a lifted W_v
// must be finite.

/// The directory the ONNX target writes its model into, with `ext.bin` (1 KiB of finite
/// floats) for external-data locations to point at.
fn onnx_dir() -> &'static Path {
    static DIR: OnceLock<std::path::PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch_sub("onnx");
        let ext: Vec<u8> = (0..256)
            .flat_map(|i| (i as f32 * 0.01).to_le_bytes())
            .collect();
        std::fs::write(dir.join("ext.bin"), ext).expect("ext.bin");
        dir
    })
}

/// Where bit 4 of the flags points an external initializer (byte 12 picks one).
const EXTERNAL_LOCATIONS: [&str; 6] = [
    "ext.bin",
    "missing.bin",
    "../onnx/ext.bin",
    "/dev/zero",
    ".",
    "../../../../../../etc/hostname",
];

/// ONNX decode / cut / external data. Layout: byte 0 `d` (1..=256), byte 1 `A`
/// (1..=256), byte 2 flags (bit 0 need_projection, bit 1 name the hidden output: the
/// first output of node `byte 3`; bits 2-4: structure-aware overrides of every external
/// initializer's `length` (u64 at bytes 4..12, as the string protobuf carries),
/// `offset` (the same u64 modulo 2^20), `location` (byte 12 picks from
/// [`EXTERNAL_LOCATIONS`])), then the model bytes (from byte 13).
pub fn onnx_graph(data: &[u8]) -> Outcome {
    let mut b = Bytes::new(data);
    let d = b.u8() as usize + 1;
    let a = b.u8() as usize + 1;
    let flags = b.u8();
    let node = b.u8() as usize;
    let number = b.u64();
    let which = b.u8() as usize % EXTERNAL_LOCATIONS.len();
    let path = onnx_dir().join("step.onnx");
    std::fs::write(&path, b.rest()).map_err(|e| e.to_string())?;
    let mut model = graph::read_model(&path).map_err(|e| e.to_string())?;
    let mut escapes = false;
    if flags & 0x1c != 0 {
        if let Some(g) = model.graph.as_mut() {
            for t in &mut g.initializer {
                if t.data_location != Some(1) {
                    continue;
                }
                for e in &mut t.external_data {
                    match e.key.as_str() {
                        "length" if flags & 4 != 0 => e.value = number.to_string(),
                        "offset" if flags & 8 != 0 => e.value = (number % (1 << 20)).to_string(),
                        "location" if flags & 16 != 0 => {
                            e.value = EXTERNAL_LOCATIONS[which].to_string()
                        }
                        _ => {}
                    }
                }
            }
        }
    }
    // Contract 2: external data lives in the policy directory. A location that is
    // absolute or climbs out of it must be refused, not opened.
    if let Some(g) = model.graph.as_ref() {
        for t in g.initializer.iter().filter(|t| t.data_location == Some(1)) {
            for e in t.external_data.iter().filter(|e| e.key == "location") {
                let p = Path::new(&e.value);
                if p.is_absolute() || p.components().any(|c| c == std::path::Component::ParentDir) {
                    escapes = true;
                }
            }
        }
    }
    let whole = graph::prepare(&path, model.clone());
    let mut rewritten = model.clone();
    graph::cumsum_in_int32(&mut rewritten);
    let hidden_name = (flags & 2 != 0)
        .then(|| {
            let nodes = &model.graph.as_ref()?.node;
            nodes
                .get(node % nodes.len().max(1))?
                .output
                .first()
                .cloned()
        })
        .flatten();
    let result = graph::prepare_step(
        &path,
        rewritten,
        hidden_name.as_deref(),
        d,
        a,
        flags & 1 != 0,
    );
    if escapes {
        match &result {
            Ok((_, _, Some(_))) => {
                panic!("external data outside the policy directory was read into the step graph")
            }
            Err(graph::GraphError::Io { path, .. }) => {
                panic!(
                    "external data outside the policy directory was opened: {}",
                    path.display()
                )
            }
            _ => {}
        }
    }
    let (step, hidden, lifted) = result.map_err(|e| e.to_string())?;
    if let Some(p) = &lifted {
        if p.weight.len() != a * d || p.bias.len() != a {
            panic!(
                "lifted W_v has {} values and b_v {} for A = {a}, d = {d}",
                p.weight.len(),
                p.bias.len()
            );
        }
        assert_finite("lifted W_v", &p.weight);
        assert_finite("lifted b_v", &p.bias);
    }
    Ok(format!(
        "{} inputs, hidden `{hidden}`, cut {}, {} prefix bytes",
        step.inputs.len(),
        step.cut,
        whole.bytes.len()
    ))
}

// ---------------------------------------------------------------------------------------
// Observation and tensor files (tensor_file.rs, export/observation.rs): the bytes as a
// safetensors file, read as the CLI's `--hidden`/`--noise` (tensor_file::read_f32) and as
// an observation of the raw test policy and of a tiny spec list (Observation::load).

/// Observation and tensor files.
pub fn tensor_files(data: &[u8]) -> Outcome {
    let dir = scratch_sub("tensors");
    let path = dir.join("input.safetensors");
    std::fs::write(&path, data).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    let mut patched = false;
    for name in ["action_hidden", "noise", "x"] {
        match failpatch::tensor_file::read_f32(&path, name) {
            Ok(t) => {
                let n = t.shape.iter().try_fold(1usize, |n, &s| n.checked_mul(s));
                assert_eq!(
                    n,
                    Some(t.values.len()),
                    "read_f32(`{name}`): shape {:?} does not hold {} values",
                    t.shape,
                    t.values.len()
                );
                out.push(format!("{name} {:?}", t.shape));
                if name == "action_hidden" {
                    let r = cli_patch(&t);
                    patched |= r == "patched";
                    out.push(r);
                }
            }
            Err(e) => out.push(format!("{name}: {e}")),
        }
    }
    let tiny = vec![
        failpatch::export::InputSpec {
            name: "x".into(),
            shape: vec![2, 3],
            dtype: failpatch::export::ElemType::F32,
        },
        failpatch::export::InputSpec {
            name: "m".into(),
            shape: vec![1],
            dtype: failpatch::export::ElemType::Bool,
        },
    ];
    let raw_specs = raw_manifest().observation.clone();
    let mut accepted = false;
    for specs in [&tiny, &raw_specs] {
        match Observation::load(&path, specs) {
            Ok(o) => {
                o.check(specs)
                    .expect("a loaded observation passes its own check");
                check_observation(&o);
                accepted = true;
                out.push("observation ok".into());
            }
            Err(e) => out.push(e.to_string()),
        }
    }
    let summary = out.join("; ");
    // Accepted: an observation loaded, or the hidden file was patched.
    if accepted || patched {
        Ok(summary)
    } else {
        Err(summary)
    }
}

/// What `failpatch patch --hidden FILE` does with the tensor (cli/src/main.rs, `patch`):
/// rows and width from its shape, a patcher of that many rows, one patch, outputs sized
/// from the shape; an OK answer must be finite.
fn cli_patch(t: &failpatch::tensor_file::F32Tensor) -> String {
    let (rows, dim) = match t.shape[..] {
        [h, d] | [1, h, d] => (h, d),
        _ => return "shape not [H, d]".into(),
    };
    let reb = small_reb();
    let a = reb.dims().action_dim;
    let options = PatcherOptions {
        max_rows: rows.max(1),
        ..PatcherOptions::default()
    };
    let mut patcher = match Patcher::with_options(reb, options) {
        Ok(p) => p,
        Err(e) => return e.to_string(),
    };
    let mut patched = vec![0.0; rows * dim];
    let mut action = vec![0.0; rows * a];
    match patcher.patch(
        &t.values,
        rows,
        dim,
        Some(&mut action[..]),
        Some(&mut patched),
    ) {
        Ok(_) => {
            if t.values.iter().all(|x| x.is_finite()) {
                assert_finite("patch of the hidden file: v", &action);
                assert_finite("patch of the hidden file: Z'", &patched);
            }
            "patched".into()
        }
        Err(e) => e.to_string(),
    }
}

fn raw_manifest() -> &'static Manifest {
    static M: OnceLock<Manifest> = OnceLock::new();
    M.get_or_init(|| Manifest::load(&raw_policy().dir).expect("raw manifest"))
}

// ---------------------------------------------------------------------------------------
// PNG / camera input: the CLI's `--image CAMERA=frame.png` decode (cli/src/main.rs
// `read_png`, in failpatch_cli::png_input), then the
// frame through the raw test policy's preprocessing (preprocess/mod.rs, image.rs). With
// byte 0 odd the input is instead a raw frame header (h, w, out_h, out_w) for
// image::frame_to_model, checked as the preprocessor checks frames.

/// The CLI's PNG decode on bytes (`failpatch_cli::png_input`, with its pixel cap).
fn read_png_bytes(bytes: &[u8]) -> Result<(usize, usize, usize, Vec<u8>), String> {
    failpatch_cli::png_input::decode_png(std::io::Cursor::new(bytes))
}

fn raw_preprocessor() -> &'static Mutex<Preprocessor> {
    static PRE: OnceLock<Mutex<Preprocessor>> = OnceLock::new();
    PRE.get_or_init(|| {
        Mutex::new(Preprocessor::new(&raw_policy().dir, raw_manifest()).expect("preprocessor"))
    })
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// PNG decode and camera frames.
pub fn png_camera(data: &[u8]) -> Outcome {
    let mut b = Bytes::new(data);
    let mode = b.u8();
    if mode & 1 == 1 {
        return raw_frame(&mut b);
    }
    let (h, w, c, pixels) = read_png_bytes(b.rest())?;
    let case = &raw_policy().case;
    let frame = Frame {
        camera: &case.camera,
        height: h,
        width: w,
        channels: c,
        data: &pixels,
    };
    let raw = RawObservation {
        frames: std::slice::from_ref(&frame),
        state: Some(&case.state),
        task: &case.task,
    };
    let observation = lock(raw_preprocessor())
        .observation(&raw)
        .map_err(|e| e.to_string())?;
    check_observation(&observation);
    Ok(format!("{h}x{w}x{c}"))
}

fn raw_frame(b: &mut Bytes<'_>) -> Outcome {
    let h = b.u8() as usize;
    let w = b.u8() as usize;
    let oh = b.u16() as usize % 512;
    let ow = b.u16() as usize % 512;
    let pixels = b.rest();
    // The preprocessor's checks (preprocess/mod.rs fill_image) before frame_to_model.
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        return Err("empty frame".into());
    }
    let mut frame = pixels.to_vec();
    frame.resize(h * w * 3, 77);
    let (rh, rw) = image::resized_size(h, w, oh, ow);
    if rh == 0 || rw == 0 {
        return Err("too thin to resize".into());
    }
    if rh > oh || rw > ow {
        panic!("resized_size({h}, {w}, {oh}, {ow}) = ({rh}, {rw}) exceeds the model size");
    }
    let mut out = vec![0f32; 3 * oh * ow];
    image::frame_to_model(&frame, h, w, oh, ow, &mut out);
    assert_finite("frame_to_model", &out);
    if let Some(x) = out.iter().find(|x| !(-3.0..=1.0).contains(*x)) {
        panic!("frame_to_model wrote {x}, outside [-3, 1]");
    }
    Ok(format!("{h}x{w} -> {oh}x{ow}"))
}

// ---------------------------------------------------------------------------------------
// Tokenizer + task (preprocess/prompt.rs and the tokenizers crate): the raw test policy's
// preprocessing with the fixture frame, a fuzzed state and task; with byte 0 bit 0 set
// the observation is also run through the policy (tract) to its chunk, which must be
// finite or an error. With bit 1 set, the input after the state is a tokenizer.json
// instead, loaded by Preprocessor::new from a policy directory of its own.

fn raw_policy_loaded() -> &'static Mutex<Policy> {
    static P: OnceLock<Mutex<Policy>> = OnceLock::new();
    P.get_or_init(|| {
        Mutex::new(Policy::load(&raw_policy().dir, BackendKind::Tract).expect("raw policy"))
    })
}

/// A policy directory whose tokenizer.json the target rewrites (policy.json and graphs
/// as the raw test policy's).
fn tokenizer_dir() -> &'static Path {
    static DIR: OnceLock<std::path::PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch_sub("tokenizer-policy");
        std::fs::copy(
            raw_policy().dir.join("policy.json"),
            dir.join("policy.json"),
        )
        .expect("copy policy.json");
        dir
    })
}

/// Tokenizer and task.
pub fn tokenizer_task(data: &[u8]) -> Outcome {
    let mut b = Bytes::new(data);
    let mode = b.u8();
    let case = &raw_policy().case;
    let state_len = match b.u8() {
        0..=239 => case.state.len(),
        n => (n - 240) as usize,
    };
    let mut state: Vec<f32> = Vec::with_capacity(state_len);
    for j in 0..state_len {
        let x = b.f32();
        // Mostly near the fixture's state, sometimes any bit pattern (NaN, huge).
        state.push(if x.to_bits() >> 30 == 0 {
            x
        } else {
            case.state.get(j).copied().unwrap_or(0.0) + (x.to_bits() & 0xffff) as f32 * 1e-4
        });
    }
    let frame = Frame {
        camera: &case.camera,
        height: case.height,
        width: case.width,
        channels: 3,
        data: &case.frame,
    };
    let observation = if mode & 2 != 0 {
        let dir = tokenizer_dir();
        std::fs::write(dir.join("tokenizer.json"), b.rest()).map_err(|e| e.to_string())?;
        let mut pre = Preprocessor::new(dir, raw_manifest()).map_err(no_oom)?;
        let raw = RawObservation {
            frames: std::slice::from_ref(&frame),
            state: Some(&state),
            task: &case.task,
        };
        pre.observation(&raw).map_err(|e| e.to_string())?
    } else {
        let task = String::from_utf8_lossy(b.rest());
        let raw = RawObservation {
            frames: std::slice::from_ref(&frame),
            state: Some(&state),
            task: &task,
        };
        lock(raw_preprocessor())
            .observation(&raw)
            .map_err(|e| e.to_string())?
    };
    check_observation(&observation);
    if mode & 1 != 0 {
        let mut policy = lock(raw_policy_loaded());
        let chunk = policy
            .infer(&observation, Noise::Seed(mode as u64), None)
            .map_err(|e| e.to_string())?;
        assert_finite("chunk actions", &chunk.actions);
    }
    Ok(format!("{} tensors", observation.tensors.len()))
}

// ---------------------------------------------------------------------------------------
// Wire request (shm/wire.rs validate_request) and the sidecar's answer (shm/sidecar.rs
// Sidecar::answer: the payload patched into a response of the sizes the request
// implies). The response side (shm/client.rs read_response) is private: not fuzzed.

fn wire_patchers() -> &'static Mutex<Vec<Option<Patcher>>> {
    static P: OnceLock<Mutex<Vec<Option<Patcher>>>> = OnceLock::new();
    P.get_or_init(|| Mutex::new((0..=64).map(|_| None).collect()))
}

/// Wire request validation and the answer to a valid one.
pub fn wire_request(data: &[u8]) -> Outcome {
    let mut b = Bytes::new(data);
    let sel = b.u8();
    let header = PatchRequest {
        version: if sel & 1 == 0 { WIRE_VERSION } else { b.u32() },
        flags: if sel & 2 == 0 {
            (b.u8() & 1) as u32
        } else {
            b.u32()
        },
        seq: b.u64(),
        episode: b.u64(),
        chunk: b.u32(),
        step: b.u32(),
        rows: if sel & 4 == 0 { b.u8() as u32 } else { b.u32() },
        dim: if sel & 8 == 0 { 16 } else { b.u32() },
    };
    let max_rows = if sel & 16 == 0 {
        (b.u8() % 64) as usize + 1
    } else {
        b.u64() as usize
    };
    let reb = small_reb();
    let dims = reb.dims();
    let d = dims.hidden_dim;
    // The payload: given values (any bits when sel bit 5, else finite), its length the
    // header's rows * dim or off by the next byte.
    let fuzz_len = b.u8();
    let finite = sel & 32 == 0;
    let values: Vec<f32> = (0..b.len() / 4)
        .map(|_| if finite { b.finite_f32() } else { b.f32() })
        .collect();
    let want = (header.rows as usize).saturating_mul(header.dim as usize);
    let payload_len = if fuzz_len < 200 {
        want
    } else {
        want ^ fuzz_len as usize
    };
    let valid = validate_request(&header, payload_len, d, max_rows).map_err(|e| {
        let _ = e.status();
        e.to_string()
    })?;
    // Valid: the sizes agree with each other and the REB.
    assert!(valid.rows >= 1 && valid.rows <= max_rows);
    assert_eq!(valid.rows * d, payload_len);
    if valid.rows > 64 {
        return Ok(format!("{} rows (not patched here)", valid.rows));
    }
    let mut payload = values;
    payload.resize(payload_len, 0.25);
    let mut patchers = lock(wire_patchers());
    let slot = &mut patchers[valid.rows];
    if slot.is_none() {
        *slot = Some(Patcher::new(reb.clone(), valid.rows).expect("patcher"));
    }
    let patcher = slot.as_mut().expect("created");
    let a = dims.action_dim;
    let mut v = vec![0f32; valid.rows * a];
    let mut z = vec![
        0f32;
        if valid.return_hidden {
            valid.rows * d
        } else {
            0
        }
    ];
    match patcher.patch(
        &payload,
        valid.rows,
        d,
        (a > 0).then_some(&mut v[..]),
        valid.return_hidden.then_some(&mut z[..]),
    ) {
        Ok(info) => {
            if payload.iter().all(|x| x.is_finite()) {
                assert_finite("sidecar v", &v);
                assert_finite("sidecar Z'", &z);
            } else {
                panic!("a payload holding NaN/Inf was patched as OK");
            }
            assert!(info.num_routes as usize <= failpatch::reb::MAX_ROUTES);
            Ok(format!("route {}", info.route))
        }
        Err(e) => Err(e.to_string()),
    }
}

// ---------------------------------------------------------------------------------------
// The C ABI (ffi/): option structs and sizes from bytes. Every call is made within its
// documented contract (pointers valid for the lengths passed, `struct_size` bytes
// readable/writable); a status FP_STATUS_PANIC (a caught panic) is a finding, and an OK
// patch or chunk of finite input must be finite.

mod c {
    pub use failpatch::ffi::*;
    pub use failpatch::status::fp_status;
}

fn status_ok(what: &str, s: c::fp_status) -> Result<(), String> {
    if s == c::fp_status::FP_STATUS_PANIC {
        let msg = unsafe { std::ffi::CStr::from_ptr(c::fp_last_error()) };
        panic!("{what} returned FP_STATUS_PANIC: {}", msg.to_string_lossy());
    }
    if s == c::fp_status::FP_STATUS_OK {
        Ok(())
    } else {
        let msg = unsafe { std::ffi::CStr::from_ptr(c::fp_last_error()) };
        Err(format!("{what}: {s:?}: {}", msg.to_string_lossy()))
    }
}

struct Handle<T>(*mut T);
// SAFETY: used under a Mutex, one thread at a time.
unsafe impl<T> Send for Handle<T> {}

fn c_reb() -> *const c::fp_reb {
    static REB: OnceLock<Mutex<Handle<c::fp_reb>>> = OnceLock::new();
    lock(REB.get_or_init(|| {
        let path = std::ffi::CString::new(small_reb_path().to_str().expect("utf-8")).expect("path");
        let mut out = std::ptr::null_mut();
        let s = unsafe { c::fp_reb_load(path.as_ptr(), &mut out) };
        assert_eq!(
            s,
            c::fp_status::FP_STATUS_OK,
            "fp_reb_load of the small REB"
        );
        Mutex::new(Handle(out))
    }))
    .0
}

fn c_policy() -> &'static Mutex<Handle<c::fp_policy>> {
    static POLICY: OnceLock<Mutex<Handle<c::fp_policy>>> = OnceLock::new();
    POLICY.get_or_init(|| {
        let dir = std::ffi::CString::new(raw_policy().dir.to_str().expect("utf-8")).expect("dir");
        let mut out = std::ptr::null_mut();
        let s = unsafe { c::fp_policy_load(dir.as_ptr(), std::ptr::null(), &mut out) };
        assert_eq!(
            s,
            c::fp_status::FP_STATUS_OK,
            "fp_policy_load of the raw policy"
        );
        Mutex::new(Handle(out))
    })
}

/// A C string of the bytes up to the first NUL (or all of them).
fn cstring(bytes: &[u8]) -> std::ffi::CString {
    let end = bytes.iter().position(|&c| c == 0).unwrap_or(bytes.len());
    std::ffi::CString::new(&bytes[..end]).expect("no NUL")
}

/// The C ABI's structs and sizes. Byte 0 picks the entry point.
pub fn ffi_structs(data: &[u8]) -> Outcome {
    let mut b = Bytes::new(data);
    match b.u8() % 6 {
        0 => ffi_patcher_options(&mut b),
        1 => ffi_patcher_new(&mut b),
        2 => ffi_reb_info(&mut b),
        3 => ffi_reb_file(&mut b),
        4 => ffi_raw_observation(&mut b),
        _ => ffi_policy_infer(&mut b),
    }
}

/// `fp_patcher_options` of any `struct_size` (<= 128 bytes, all readable) and contents,
/// then a patch with fuzzed rows, dim and output lengths (buffers of exactly those).
fn ffi_patcher_options(b: &mut Bytes<'_>) -> Outcome {
    let size = b.u8() as usize % 129;
    let mut raw = [0u64; 16];
    let given = b.take(128);
    let defaults = c::fp_patcher_options_default();
    // Start from the defaults so that the interesting fields are mostly sane, then let
    // the input overwrite a prefix of the struct.
    unsafe {
        std::ptr::copy_nonoverlapping(
            (&defaults as *const c::fp_patcher_options).cast::<u8>(),
            raw.as_mut_ptr().cast::<u8>(),
            std::mem::size_of::<c::fp_patcher_options>().min(128),
        );
        let bytes = std::slice::from_raw_parts_mut(raw.as_mut_ptr().cast::<u8>(), 128);
        let skip = 8.min(given.len());
        // `given[0..8]` is ignored: struct_size comes from `size`.
        for (i, &x) in given[skip..].iter().enumerate() {
            if x != 0xAA {
                bytes[8 + i] = x;
            }
        }
        // Keep max_rows and threads small unless the input insists (0xFF high byte).
        let opts = &mut *raw.as_mut_ptr().cast::<c::fp_patcher_options>();
        if opts.max_rows >> 56 != 0xFF {
            opts.max_rows %= 65;
        }
        if opts.threads > 64 {
            opts.threads %= 5;
        }
        opts.struct_size = size;
        if crate::common::skip_known() && opts.max_rows > 1 << 20 {
            return Err("skipped: known finding (max_rows unchecked)".into());
        }
    }
    let mut patcher = std::ptr::null_mut();
    let s = unsafe { c::fp_patcher_new_with_options(c_reb(), raw.as_ptr().cast(), &mut patcher) };
    status_ok("fp_patcher_new_with_options", s)?;
    let result = ffi_patch(patcher, b);
    unsafe { c::fp_patcher_free(patcher) };
    result
}

fn ffi_patch(patcher: *mut c::fp_patcher, b: &mut Bytes<'_>) -> Outcome {
    let rows = b.u8() as usize % 80;
    let dim = if b.u8() < 240 { 16 } else { b.u8() as usize };
    let action_len = match b.u8() {
        0..=199 => rows * 4,
        n => (n - 200) as usize * 3,
    };
    let hidden_len = match b.u8() {
        0..=99 => rows * dim,
        100..=199 => 0,
        n => (n - 200) as usize * 7,
    };
    let hidden = finite_hidden(rows, dim, rows as u32);
    let mut v = vec![0f32; action_len];
    let mut z = vec![0f32; hidden_len];
    let mut info = c::fp_patch_info {
        route: 0,
        num_routes: 0,
        probs: [0.0; 16],
    };
    let s = unsafe {
        c::fp_patcher_patch(
            patcher,
            hidden.as_ptr(),
            rows,
            dim,
            if action_len > 0 {
                v.as_mut_ptr()
            } else {
                std::ptr::null_mut()
            },
            action_len,
            if hidden_len > 0 {
                z.as_mut_ptr()
            } else {
                std::ptr::null_mut()
            },
            hidden_len,
            &mut info,
        )
    };
    status_ok("fp_patcher_patch", s)?;
    assert_finite("fp_patcher_patch v", &v);
    assert_finite("fp_patcher_patch Z'", &z);
    assert!(info.num_routes as usize <= 16 && info.route < info.num_routes.max(1));
    Ok(format!("route {}", info.route))
}

/// `fp_patcher_new(reb, max_rows)` with any `max_rows`.
fn ffi_patcher_new(b: &mut Bytes<'_>) -> Outcome {
    let raw = b.u64();
    let max_rows = match b.u8() {
        0..=239 => (raw % 1000) as usize,
        _ => raw as usize,
    };
    if crate::common::skip_known() && max_rows > 1 << 20 {
        return Err("skipped: known finding (fp_patcher_new max_rows unchecked)".into());
    }
    let mut patcher = std::ptr::null_mut();
    let s = unsafe { c::fp_patcher_new(c_reb(), max_rows, &mut patcher) };
    status_ok("fp_patcher_new", s)?;
    let result = ffi_patch(patcher, b);
    unsafe { c::fp_patcher_free(patcher) };
    result
}

/// `fp_reb_info` with any `struct_size` (the buffer holds 256 bytes).
fn ffi_reb_info(b: &mut Bytes<'_>) -> Outcome {
    let size = b.u16() as usize % 257;
    let mut buf = [0u64; 32];
    unsafe { *buf.as_mut_ptr().cast::<usize>() = size };
    let s = unsafe { c::fp_reb_info(c_reb(), buf.as_mut_ptr().cast()) };
    status_ok("fp_reb_info", s)?;
    // Nothing past struct_size may be written.
    let bytes = unsafe { std::slice::from_raw_parts(buf.as_ptr().cast::<u8>(), 256) };
    if let Some(i) = bytes[size.max(8)..].iter().position(|&x| x != 0) {
        panic!(
            "fp_reb_info wrote byte {} past struct_size {size}",
            size.max(8) + i
        );
    }
    let mut dims = c::fp_reb_dims {
        hidden_dim: 0,
        expert_dim: 0,
        num_experts: 0,
        action_dim: 0,
    };
    status_ok("fp_reb_dims", unsafe { c::fp_reb_dims(c_reb(), &mut dims) })?;
    Ok(format!("struct_size {size}"))
}

/// `fp_reb_load` of the bytes as a file, then a patch.
fn ffi_reb_file(b: &mut Bytes<'_>) -> Outcome {
    let sel = b.u8();
    let path = scratch_sub("ffi").join("input.reb");
    std::fs::write(&path, b.rest()).map_err(|e| e.to_string())?;
    let cpath = std::ffi::CString::new(path.to_str().expect("utf-8")).expect("path");
    let mut reb = std::ptr::null_mut();
    status_ok("fp_reb_load", unsafe {
        c::fp_reb_load(cpath.as_ptr(), &mut reb)
    })?;
    let mut dims = c::fp_reb_dims {
        hidden_dim: 0,
        expert_dim: 0,
        num_experts: 0,
        action_dim: 0,
    };
    let r = status_ok("fp_reb_dims", unsafe { c::fp_reb_dims(reb, &mut dims) }).and_then(|()| {
        let mut patcher = std::ptr::null_mut();
        status_ok("fp_patcher_new", unsafe {
            c::fp_patcher_new(reb, 2, &mut patcher)
        })?;
        let hidden = finite_hidden(2, dims.hidden_dim, sel as u32);
        let mut v = vec![0f32; 2 * dims.action_dim];
        let s = unsafe {
            c::fp_patcher_patch(
                patcher,
                hidden.as_ptr(),
                2,
                dims.hidden_dim,
                if v.is_empty() {
                    std::ptr::null_mut()
                } else {
                    v.as_mut_ptr()
                },
                v.len(),
                std::ptr::null_mut(),
                0,
                std::ptr::null_mut(),
            )
        };
        unsafe { c::fp_patcher_free(patcher) };
        status_ok("fp_patcher_patch", s)?;
        assert_finite("fp_patcher_patch v (loaded REB)", &v);
        Ok("patched".to_string())
    });
    unsafe { c::fp_reb_free(reb) };
    r
}

/// The raw-observation builder: frames of fuzzed size (data of exactly that size), a
/// state of fuzzed length, a task of fuzzed bytes; prompt and check; with bit 7 of the
/// selector an inference through `fp_policy_infer_raw`.
fn ffi_raw_observation(b: &mut Bytes<'_>) -> Outcome {
    let sel = b.u8();
    let dir = std::ffi::CString::new(raw_policy().dir.to_str().expect("utf-8")).expect("dir");
    let mut raw = std::ptr::null_mut();
    status_ok("fp_raw_observation_new", unsafe {
        c::fp_raw_observation_new(dir.as_ptr(), &mut raw)
    })?;
    let result = (|| {
        let case = &raw_policy().case;
        let camera = if sel & 1 == 0 {
            std::ffi::CString::new(case.camera.as_str()).expect("camera")
        } else {
            {
                let n = b.u8() as usize % 32;
                cstring(b.take(n))
            }
        };
        let (h, w, ch) = if sel & 2 == 0 {
            (case.height, case.width, 3)
        } else {
            (b.u8() as usize, b.u8() as usize, b.u8() as usize % 6)
        };
        let frame: Vec<u8> = if sel & 2 == 0 {
            case.frame.clone()
        } else {
            let mut f = b.take(h * w * ch).to_vec();
            f.resize(h * w * ch, 9);
            f
        };
        let s = unsafe {
            c::fp_raw_observation_set_image(raw, camera.as_ptr(), frame.as_ptr(), h, w, ch)
        };
        let image = status_ok("fp_raw_observation_set_image", s);
        let state: Vec<f32> = if sel & 4 == 0 {
            case.state.clone()
        } else {
            (0..b.u8() as usize % 40).map(|_| b.f32()).collect()
        };
        status_ok("fp_raw_observation_set_state", unsafe {
            c::fp_raw_observation_set_state(raw, state.as_ptr(), state.len())
        })?;
        let task = if sel & 8 == 0 {
            std::ffi::CString::new(case.task.as_str()).expect("task")
        } else {
            {
                let n = b.u8() as usize;
                cstring(b.take(n))
            }
        };
        status_ok("fp_raw_observation_set_task", unsafe {
            c::fp_raw_observation_set_task(raw, task.as_ptr())
        })?;
        let capacity = b.u16() as usize % 2048;
        let mut text = vec![0u8; capacity.max(1)];
        let mut len = 0usize;
        let p = status_ok("fp_raw_observation_prompt", unsafe {
            c::fp_raw_observation_prompt(raw, text.as_mut_ptr().cast(), capacity, &mut len)
        });
        if p.is_ok() && capacity > 0 {
            assert!(
                len < capacity,
                "prompt length {len} does not fit capacity {capacity}"
            );
        }
        status_ok("fp_raw_observation_check", unsafe {
            c::fp_raw_observation_check(raw)
        })?;
        image?;
        if sel & 128 != 0 {
            let policy = lock(c_policy());
            let mut dims = std::mem::MaybeUninit::<c::fp_policy_dims>::zeroed();
            status_ok("fp_policy_dims", unsafe {
                c::fp_policy_dims(policy.0, dims.as_mut_ptr())
            })?;
            let dims = unsafe { dims.assume_init() };
            let mut actions = vec![0f32; dims.horizon * dims.robot_dims];
            status_ok("fp_policy_infer_raw", unsafe {
                c::fp_policy_infer_raw(
                    policy.0,
                    raw,
                    std::ptr::null(),
                    0,
                    sel as u64,
                    std::ptr::null_mut(),
                    actions.as_mut_ptr(),
                    actions.len(),
                    std::ptr::null_mut(),
                    0,
                )
            })?;
            assert_finite("fp_policy_infer_raw actions", &actions);
        }
        Ok(format!("prompt {len} bytes"))
    })();
    unsafe { c::fp_raw_observation_free(raw) };
    result
}

/// `fp_policy_infer` with fuzzed `fp_tensor` descriptors (names from the manifest or
/// the input, fuzzed dtype, rank, shape and byte length; data buffers of exactly
/// `byte_len` bytes, capped at 1 MiB).
fn ffi_policy_infer(b: &mut Bytes<'_>) -> Outcome {
    let m = raw_manifest();
    let count = b.u8() as usize % (m.observation.len() + 2);
    let mut names = Vec::new();
    let mut shapes: Vec<Vec<i64>> = Vec::new();
    let mut buffers: Vec<Vec<u8>> = Vec::new();
    let mut meta = Vec::new();
    for i in 0..count {
        let sel = b.u8();
        let spec = &m.observation[i % m.observation.len()];
        names.push(if sel & 1 == 0 {
            std::ffi::CString::new(spec.name.as_str()).expect("name")
        } else {
            cstring(b.take(8))
        });
        let shape: Vec<i64> = if sel & 2 == 0 {
            spec.shape.iter().map(|&s| s as i64).collect()
        } else {
            (0..b.u8() % 5).map(|_| b.u64() as i64).collect()
        };
        let size = match spec.dtype {
            failpatch::export::ElemType::F32 | failpatch::export::ElemType::I32 => 4,
            failpatch::export::ElemType::F16 => 2,
            failpatch::export::ElemType::I64 => 8,
            failpatch::export::ElemType::Bool => 1,
        };
        let dtype = if sel & 4 == 0 {
            match spec.dtype {
                failpatch::export::ElemType::F32 => 0,
                failpatch::export::ElemType::F16 => 1,
                failpatch::export::ElemType::I64 => 2,
                failpatch::export::ElemType::I32 => 3,
                failpatch::export::ElemType::Bool => 4,
            }
        } else {
            b.u8() as u32 % 8
        };
        let byte_len = if sel & 8 == 0 {
            spec.len() * size
        } else {
            (b.u32() as usize) % (1 << 20)
        };
        let mut data = b.take(byte_len.min(4096)).to_vec();
        data.resize(byte_len, 0);
        if spec.dtype == failpatch::export::ElemType::F32 && sel & 16 == 0 {
            // Finite values (the inference must then be finite or an error).
            for x in data.chunks_exact_mut(4) {
                let v = f32::from_le_bytes([x[0], x[1], x[2], x[3]]);
                let v = if v.is_finite() {
                    v.clamp(-1.0, 1.0)
                } else {
                    0.5
                };
                x.copy_from_slice(&v.to_le_bytes());
            }
        }
        if spec.dtype == failpatch::export::ElemType::I64 && sel & 32 == 0 {
            for x in data.chunks_exact_mut(8) {
                let v = i64::from_le_bytes(x.try_into().expect("8")).rem_euclid(400);
                x.copy_from_slice(&v.to_le_bytes());
            }
        }
        meta.push((dtype, byte_len));
        shapes.push(shape);
        buffers.push(data);
    }
    let tensors: Vec<c::fp_tensor> = (0..count)
        .map(|i| c::fp_tensor {
            name: names[i].as_ptr(),
            dtype: meta[i].0,
            shape: if shapes[i].is_empty() {
                std::ptr::null()
            } else {
                shapes[i].as_ptr()
            },
            rank: shapes[i].len(),
            data: if buffers[i].is_empty() {
                std::ptr::null()
            } else {
                buffers[i].as_ptr().cast()
            },
            byte_len: meta[i].1,
        })
        .collect();
    let policy = lock(c_policy());
    let mut actions = vec![0f32; m.horizon * m.robot_action_dims.len()];
    let mut routes = vec![0u32; m.num_steps];
    status_ok("fp_policy_infer", unsafe {
        c::fp_policy_infer(
            policy.0,
            tensors.as_ptr(),
            tensors.len(),
            std::ptr::null(),
            0,
            7,
            std::ptr::null_mut(),
            actions.as_mut_ptr(),
            actions.len(),
            routes.as_mut_ptr(),
            routes.len(),
        )
    })?;
    assert_finite("fp_policy_infer actions", &actions);
    Ok("inferred".into())
}

// ---------------------------------------------------------------------------------------
// Plugin entry (backend/plugin.rs): see plugin_entry below.

/// The plugin entry: a C plugin (fuzz/plugin/fuzz_plugin.c, compiled once per process
/// with the system C compiler) whose exported entry and answers come from the input.
pub fn plugin_entry(data: &[u8]) -> Outcome {
    crate::common::plugin_entry(data)
}
