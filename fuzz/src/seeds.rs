//! The seed corpus (fuzz/corpus/<target>/), generated rather than hand-written: each
//! target binary writes its own seeds when started with `FAILPATCH_FUZZ_SEEDS=<dir>`
//! (scripts/fuzz.sh --seeds does this for every target), then exits. Every seed is a
//! small valid input (a few KB; none over 100 KB) or a near-valid variant of one.

use crate::common::{raw_policy, small_reb_options};
use failpatch::onnx_proto;
use failpatch::reb::WeightDtype;
use serde_json::{json, Value};
use std::path::Path;
use tract_onnx::pb;
use tract_onnx::pb::tensor_proto::DataType;

/// When `FAILPATCH_FUZZ_SEEDS` is set: writes `target`'s seeds there and exits.
pub fn maybe_write(target: &str) {
    let Some(dir) = std::env::var_os("FAILPATCH_FUZZ_SEEDS") else {
        return;
    };
    let dir = Path::new(&dir);
    std::fs::create_dir_all(dir).expect("create the seed dir");
    let seeds = seeds(target);
    for (name, bytes) in &seeds {
        assert!(
            bytes.len() <= 100 * 1024,
            "seed {target}/{name} is {} bytes",
            bytes.len()
        );
        std::fs::write(dir.join(name), bytes).expect("write a seed");
    }
    eprintln!(
        "wrote {} seeds for {target} to {}",
        seeds.len(),
        dir.display()
    );
    std::process::exit(0);
}

/// The seeds of one target, as (file name, bytes).
pub fn seeds(target: &str) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = Vec::new();
    let mut add = |name: &str, bytes: Vec<u8>| out.push((name.to_string(), bytes));
    match target {
        "reb_load" => {
            for (name, dtype) in [
                ("f32", WeightDtype::F32),
                ("bf16", WeightDtype::BF16),
                ("f16", WeightDtype::F16),
            ] {
                let o = failpatch::reb::InitOptions {
                    dtype,
                    ..small_reb_options()
                };
                add(&format!("small-{name}.reb"), o.to_bytes().expect("reb"));
            }
            let o = failpatch::reb::InitOptions {
                hidden_dim: 8,
                expert_dim: 8,
                num_experts: 1,
                action_dim: 0,
                ..small_reb_options()
            };
            add("tiny-k1-noproj.reb", o.to_bytes().expect("reb"));
            let o = failpatch::reb::InitOptions {
                zero_down: true,
                num_experts: 15,
                hidden_dim: 4,
                expert_dim: 4,
                action_dim: 2,
                ..small_reb_options()
            };
            add("k15-zero-down.reb", o.to_bytes().expect("reb"));
        }
        "manifest" => {
            let text = std::fs::read(raw_policy().dir.join("policy.json")).expect("policy.json");
            add("raw-policy-v2.json", text.clone());
            let mut v: Value = serde_json::from_slice(&text).expect("json");
            v["version"] = json!(1);
            v.as_object_mut().expect("object").remove("preprocess");
            if let Some(n) = v["norm"].as_object_mut() {
                n.remove("formula");
                n.remove("eps");
            }
            add(
                "raw-policy-v1.json",
                serde_json::to_vec_pretty(&v).expect("json"),
            );
            add(
                "minimal-v1.json",
                serde_json::to_vec(&minimal_manifest()).expect("json"),
            );
            let mut m = minimal_manifest();
            m["version"] = json!(2);
            m["norm"]["formula"] = json!("lerobot");
            m["norm"]["eps"] = json!(1e-6);
            add(
                "minimal-v2-lerobot.json",
                serde_json::to_vec(&m).expect("json"),
            );
        }
        "preprocess_spec" => {
            let text = std::fs::read(raw_policy().dir.join("policy.json")).expect("policy.json");
            let v: Value = serde_json::from_slice(&text).expect("json");
            add(
                "raw-preprocess.json",
                serde_json::to_vec_pretty(&json!({ "preprocess": v["preprocess"] })).expect("j"),
            );
            add(
                "raw-preprocess-and-observation.json",
                serde_json::to_vec_pretty(&json!({
                    "preprocess": v["preprocess"],
                    "observation": v["observation"],
                }))
                .expect("json"),
            );
            let mut p = v["preprocess"].clone();
            p["state"]["tensor"] = json!("state");
            p["tokenizer"]["padding_side"] = json!("left");
            p["prompt"]["template"] = json!("{task}|{state}");
            let mut obs = v["observation"].clone();
            let pad = p["state"]["pad_to"].as_u64().unwrap_or(32);
            obs["state"] = json!({ "shape": [1, pad], "dtype": "f32" });
            add(
                "state-tensor-left-pad.json",
                serde_json::to_vec_pretty(&json!({ "preprocess": p, "observation": obs }))
                    .expect("json"),
            );
        }
        "onnx_graph" => {
            let head = |d: u8, a: u8, flags: u8, node: u8, model: Vec<u8>| {
                let mut v = vec![d - 1, a - 1, flags, node];
                v.extend(256u64.to_le_bytes()); // the override number
                v.push(0); // the override location
                v.extend(model);
                v
            };
            add("matmul-add.bin", head(16, 4, 1, 0, tiny_step(false, false)));
            add(
                "matmul-add-hidden-named.bin",
                head(16, 4, 3, 0, tiny_step(false, false)),
            );
            add(
                "external-weight.bin",
                head(16, 4, 1, 0, tiny_step(true, false)),
            );
            add(
                "external-overrides.bin",
                head(16, 4, 1 | 4 | 8 | 16, 0, tiny_step(true, false)),
            );
            add("cast-cumsum.bin", head(16, 4, 0, 1, tiny_step(false, true)));
            add("reb-export.bin", head(16, 4, 0, 0, reb_onnx()));
        }
        "tensor_files" => {
            let f32s = |n: usize| -> Vec<u8> {
                (0..n)
                    .flat_map(|i| (i as f32 * 0.25 - 1.0).to_le_bytes())
                    .collect()
            };
            let hidden = f32s(32);
            let noise = f32s(8);
            let x = f32s(6);
            let m = vec![1u8];
            let t = |dtype, shape: Vec<usize>, data: &'static [u8]| {
                safetensors::tensor::TensorView::new(dtype, shape, data).expect("view")
            };
            let hidden: &'static [u8] = Box::leak(hidden.into_boxed_slice());
            let noise: &'static [u8] = Box::leak(noise.into_boxed_slice());
            let x: &'static [u8] = Box::leak(x.into_boxed_slice());
            let m: &'static [u8] = Box::leak(m.into_boxed_slice());
            use safetensors::Dtype;
            add(
                "hidden-noise-x-m.safetensors",
                safetensors::serialize(
                    vec![
                        ("action_hidden", t(Dtype::F32, vec![2, 16], hidden)),
                        ("noise", t(Dtype::F32, vec![1, 2, 4], noise)),
                        ("x", t(Dtype::F32, vec![2, 3], x)),
                        ("m", t(Dtype::BOOL, vec![1], m)),
                    ],
                    None,
                )
                .expect("serialize"),
            );
            add(
                "x-only.safetensors",
                safetensors::serialize(vec![("x", t(Dtype::F32, vec![2, 3], x))], None)
                    .expect("serialize"),
            );
            let case = &raw_policy().case;
            let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = case
                .lerobot
                .iter()
                .map(|(name, dtype, shape, data)| {
                    (
                        name.clone(),
                        safetensors::tensor::TensorView::new(*dtype, shape.clone(), data)
                            .expect("view"),
                    )
                })
                .collect();
            add(
                "raw-observation.safetensors",
                safetensors::serialize(views, None).expect("serialize"),
            );
        }
        "png_camera" => {
            let case = &raw_policy().case;
            let mut v = vec![0u8];
            v.extend(png_bytes(
                case.width as u32,
                case.height as u32,
                png::ColorType::Rgb,
                png::BitDepth::Eight,
                &case.frame,
            ));
            add("fixture-frame.png.bin", v);
            let small: Vec<u8> = (0..8 * 6 * 3).map(|i| (i * 7) as u8).collect();
            let mut v = vec![0u8];
            v.extend(png_bytes(
                8,
                6,
                png::ColorType::Rgb,
                png::BitDepth::Eight,
                &small,
            ));
            add("rgb-8x6.png.bin", v);
            let rgba: Vec<u8> = (0..5 * 5 * 4).map(|i| (i * 3) as u8).collect();
            let mut v = vec![0u8];
            v.extend(png_bytes(
                5,
                5,
                png::ColorType::Rgba,
                png::BitDepth::Eight,
                &rgba,
            ));
            add("rgba-5x5.png.bin", v);
            let gray16: Vec<u8> = (0..4 * 4 * 2).map(|i| (i * 11) as u8).collect();
            let mut v = vec![0u8];
            v.extend(png_bytes(
                4,
                4,
                png::ColorType::Grayscale,
                png::BitDepth::Sixteen,
                &gray16,
            ));
            add("gray16-4x4.png.bin", v);
            let rgb16: Vec<u8> = (0..3 * 2 * 6).map(|i| (i * 13) as u8).collect();
            let mut v = vec![0u8];
            v.extend(png_bytes(
                3,
                2,
                png::ColorType::Rgb,
                png::BitDepth::Sixteen,
                &rgb16,
            ));
            add("rgb16-3x2.png.bin", v);
            // Raw frames for frame_to_model: mode 1, h, w, out_h (u16), out_w (u16).
            let mut v = vec![1u8, 30, 50, 40, 0, 40, 0];
            v.extend((0..30 * 50 * 3).map(|i| (i % 251) as u8));
            add("raw-30x50-to-40x40.bin", v);
            add(
                "raw-1x200-to-7x9.bin",
                vec![1u8, 1, 200, 7, 0, 9, 0, 255, 0, 128],
            );
        }
        "tokenizer_task" => {
            let case = &raw_policy().case;
            let state: Vec<u8> = case.state.iter().flat_map(|x| x.to_le_bytes()).collect();
            for (name, mode) in [("preprocess", 0u8), ("infer", 1u8)] {
                let mut v = vec![mode, 0];
                v.extend(&state);
                v.extend(case.task.as_bytes());
                add(&format!("{name}-fixture-task.bin"), v);
            }
            let mut v = vec![0u8, 0];
            v.extend(&state);
            v.extend("Pick_up the\nred cube  , then place it ÄÖ 日本 ☃ {task} {state}".as_bytes());
            add("unicode-task.bin", v);
            let mut v = vec![2u8, 0];
            v.extend(&state);
            v.extend(std::fs::read(raw_policy().dir.join("tokenizer.json")).expect("tokenizer"));
            add("tokenizer-json.bin", v);
        }
        "wire_request" => {
            // sel 0: version 1, flags byte, seq, episode, chunk, step, rows byte, dim 16,
            // max_rows byte, fuzz_len byte, payload.
            let mut v = vec![0u8, 1];
            v.extend(7u64.to_le_bytes());
            v.extend(0u64.to_le_bytes());
            v.extend(0u32.to_le_bytes());
            v.extend(0u32.to_le_bytes());
            v.push(2);
            v.push(9);
            v.push(0);
            v.extend((0..32).flat_map(|i| (i as f32 * 0.1 - 1.0).to_le_bytes()));
            add("two-rows-return-hidden.bin", v);
            let mut v = vec![0x3fu8];
            v.extend(1u32.to_le_bytes());
            v.extend(0u32.to_le_bytes());
            v.extend([0u8; 24]);
            v.extend(3u32.to_le_bytes());
            v.extend(16u32.to_le_bytes());
            v.extend(8u64.to_le_bytes());
            v.push(0);
            v.extend((0..48).flat_map(|i| (i as f32).to_le_bytes()));
            add("all-fields-explicit.bin", v);
        }
        "ffi_structs" => {
            let defaults = failpatch::ffi::fp_patcher_options_default();
            let bytes = unsafe {
                std::slice::from_raw_parts(
                    (&defaults as *const failpatch::ffi::fp_patcher_options).cast::<u8>(),
                    std::mem::size_of::<failpatch::ffi::fp_patcher_options>(),
                )
            }
            .to_vec();
            let size = bytes.len() as u8;
            let mut v = vec![0u8, size];
            v.extend(&bytes);
            v.resize(2 + 128, 0xAA);
            v.extend([2u8, 0, 0, 0]);
            add("patcher-options-default.bin", v);
            add(
                "patcher-new.bin",
                vec![1u8, 8, 0, 0, 0, 0, 0, 0, 0, 0, 3, 0, 0, 0],
            );
            add("reb-info.bin", vec![2u8, 64, 0]);
            let mut v = vec![3u8, 0];
            v.extend(crate::common::small_reb_bytes());
            add("reb-file.bin", v);
            add("raw-observation.bin", vec![4u8, 0]);
            add("raw-observation-infer.bin", vec![4u8, 128]);
            add(
                "raw-observation-fuzzed.bin",
                vec![
                    4u8, 0x0f, 3, b'c', b'a', b'm', 2, 2, 3, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12,
                    2, 0, 0, 128, 63, 0, 0, 0, 64, 4, b't', b'a', b's', b'k', 0, 1,
                ],
            );
            add("policy-infer.bin", vec![5u8, 4, 0, 0, 0, 0]);
        }
        "plugin_entry" => {
            add("valid.bin", vec![0u8; 56]);
            let mut v = vec![0u8; 56];
            v.extend((0..64).flat_map(|i| (i as f32 * 0.01).to_le_bytes()));
            add("valid-values.bin", v);
            let mut v = vec![0u8; 56];
            v[3] = 1;
            add("no-prefix.bin", v);
            let mut v = vec![0u8; 56];
            v[3] = 0x80 | 0x40;
            v[8..16].copy_from_slice(&8u64.to_le_bytes());
            v[16..24].copy_from_slice(&6u64.to_le_bytes());
            v[24..32].copy_from_slice(&64u64.to_le_bytes());
            add("describe-explicit.bin", v);
        }
        other => panic!("no seeds for target {other}"),
    }
    out
}

/// The smallest v1 manifest this runtime accepts.
fn minimal_manifest() -> Value {
    json!({
        "format": "failpatch-policy",
        "version": 1,
        "horizon": 4,
        "action_dim": 3,
        "hidden_dim": 8,
        "num_steps": 2,
        "n_exec": 2,
        "prefix": null,
        "step": "step.onnx",
        "hidden_output": null,
        "action_proj": null,
        "observation": { "x": { "shape": [1, 2], "dtype": "f32" },
                         "m": { "shape": [1], "dtype": "bool" } },
        "norm": { "q01": [-1.0, -1.0], "q99": [1.0, 1.0] },
        "robot_action_dims": [0, 2]
    })
}

/// A step graph `v_t = z W + b` (z [8, 16], W [16, 4], b [4]); with `external` W is
/// stored in `ext.bin` (ONNX external data); with `cumsum` a Cast(int64) -> CumSum
/// pattern is added on a side input.
fn tiny_step(external: bool, cumsum: bool) -> Vec<u8> {
    let w: Vec<f32> = (0..64).map(|i| (i as f32 * 0.37).sin() * 0.1).collect();
    let mut wt = onnx_proto::tensor_f32("w", &[16, 4], w);
    if external {
        wt.float_data.clear();
        wt.raw_data.clear();
        wt.data_location = Some(1);
        wt.external_data = vec![
            pb::StringStringEntryProto {
                key: "location".into(),
                value: "ext.bin".into(),
            },
            pb::StringStringEntryProto {
                key: "offset".into(),
                value: "0".into(),
            },
            pb::StringStringEntryProto {
                key: "length".into(),
                value: "256".into(),
            },
        ];
    }
    let b = onnx_proto::tensor_f32("b", &[4], vec![0.1, -0.2, 0.3, 0.0]);
    let mut nodes = vec![
        onnx_proto::node("mm".into(), "MatMul", &["z", "w"], &["zw"], vec![]),
        onnx_proto::node("add".into(), "Add", &["zw", "b"], &["v_t"], vec![]),
    ];
    let mut inputs = vec![onnx_proto::fixed_value_info("z", DataType::Float, &[8, 16])];
    let mut outputs = vec![onnx_proto::fixed_value_info(
        "v_t",
        DataType::Float,
        &[8, 4],
    )];
    if cumsum {
        nodes.push(onnx_proto::node(
            "cast".into(),
            "Cast",
            &["mask"],
            &["mask64"],
            vec![onnx_proto::attr_int("to", 7)],
        ));
        nodes.push(onnx_proto::node(
            "cs".into(),
            "CumSum",
            &["mask64", "axis"],
            &["pos"],
            vec![],
        ));
        inputs.push(onnx_proto::fixed_value_info(
            "mask",
            DataType::Bool,
            &[1, 8],
        ));
        outputs.push(onnx_proto::fixed_value_info(
            "pos",
            DataType::Int64,
            &[1, 8],
        ));
    }
    let mut initializer = vec![wt, b];
    if cumsum {
        initializer.push(onnx_proto::tensor_i64("axis", &[], &[1]));
    }
    onnx_proto::model_bytes(pb::GraphProto {
        name: "tiny".into(),
        node: nodes,
        initializer,
        input: inputs,
        output: outputs,
        ..Default::default()
    })
}

/// The small REB exported as ONNX (a real, bigger graph of many node kinds).
fn reb_onnx() -> Vec<u8> {
    let o = failpatch::reb::InitOptions {
        hidden_dim: 4,
        expert_dim: 4,
        num_experts: 2,
        action_dim: 2,
        ..small_reb_options()
    };
    let weights =
        failpatch::reb::RebWeights::from_safetensors(&o.to_bytes().expect("reb")).expect("w");
    failpatch::reb::export_reb_onnx(&weights, failpatch::reb::OnnxVariant::Top1)
}

fn png_bytes(w: u32, h: u32, color: png::ColorType, depth: png::BitDepth, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(color);
        enc.set_depth(depth);
        let mut writer = enc.write_header().expect("png header");
        writer.write_image_data(data).expect("png data");
    }
    out
}
