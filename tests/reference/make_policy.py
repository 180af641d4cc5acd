#!/usr/bin/env python3
"""Generator of the pi0.5-shaped test policy (contract 2, `failpatch-policy` version 1).

Written from tests/reference/TEST_POLICY.md and docs/contracts/2-policy-export.md only (no Rust code
was read). Builds the ONNX graphs with `onnx.helper` (opset 17, IR version 8) so that both
onnxruntime 1.31 and tract-onnx 0.23 load them. Depends on numpy and onnx.

Variants:
    split     prefix.onnx + step.onnx (output `action_hidden`) + action_proj.safetensors
    noprefix  step.onnx takes the observation itself ("prefix": null) + action_proj.safetensors
    gemm      ordinary export: step ends in Reshape -> Gemm(transB=1) -> Reshape, output `v_t`
    matmul    ordinary export: step ends in MatMul [d,A] -> Add b, output `v_t`
For gemm/matmul, --hidden-output-mode named writes "hidden_output": "action_hidden" (the
inner tensor); omitted leaves the key out. Ordinary exports have no action_proj file.

Weights are drawn from one numpy Generator in the same order for every variant (all of
them, used or not), so every variant of one seed and shape computes the same function.

CLI:
    python make_policy.py --out DIR [--variant split|gemm|matmul|noprefix] [--horizon 50]
        [--action-dim 32] [--hidden-dim 1024] [--steps 10] [--width 128] [--heads 2]
        [--image 224] [--patch 16] [--lang 48] [--vocab 256] [--mlp 256] [--time 128]
        [--seed S] [--hidden-output-mode named|omitted] [--norm-dims A] [--robot-dims 14]
"""
import argparse
import json
import math
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

sys.dont_write_bytecode = True  # keep tests/reference free of __pycache__
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import reb_reference as R  # noqa: E402

OPSET = 17
IR_VERSION = 8
MASK_VALUE = -2.3819763e38
VARIANTS = ("split", "gemm", "matmul", "noprefix")

DEFAULTS = dict(variant="split", horizon=50, action_dim=32, hidden_dim=1024, steps=10,
                width=128, heads=2, image=224, patch=16, lang=48, vocab=256, mlp=256,
                time=128, seed=0, hidden_output_mode="named", norm_dims=None, robot_dims=None,
                n_exec=25)


def resolve_params(**params):
    unknown = set(params) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"unknown policy parameters: {sorted(unknown)}")
    p = dict(DEFAULTS)
    p.update({k: v for k, v in params.items() if v is not None})
    if p["variant"] not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}")
    if p["hidden_output_mode"] not in ("named", "omitted"):
        raise ValueError("hidden_output_mode must be named or omitted")
    if p["width"] % p["heads"]:
        raise ValueError("width must be a multiple of heads")
    if p["image"] % p["patch"]:
        raise ValueError("image must be a multiple of patch")
    if p["time"] % 2 or p["time"] < 4:
        raise ValueError("time must be even and >= 4")
    if p["norm_dims"] is None:
        p["norm_dims"] = p["action_dim"]
    if p["robot_dims"] is None:
        p["robot_dims"] = min(14, p["action_dim"])
    assert 0 <= p["norm_dims"] <= p["action_dim"] and 1 <= p["robot_dims"] <= p["action_dim"]
    S, P = p["image"], p["patch"]
    p["n_patches"] = (S // P) ** 2
    p["prefix_len"] = p["n_patches"] + p["lang"]
    p["head_dim"] = p["width"] // p["heads"]
    return p


# ---------------------------------------------------------------------------------------
# Weights (one draw order for all variants)
# ---------------------------------------------------------------------------------------
def draw_weights(p):
    rng = np.random.default_rng(p["seed"])
    H, A, d, w = p["horizon"], p["action_dim"], p["hidden_dim"], p["width"]
    P, V, Tp, mlp, tm = p["patch"], p["vocab"], p["prefix_len"], p["mlp"], p["time"]
    f32 = lambda a: np.asarray(a, dtype=np.float32)
    lin = lambda fan_in, *shape: f32(rng.standard_normal(shape) / math.sqrt(fan_in))
    small = lambda *shape: f32(0.1 * rng.standard_normal(shape))
    W = {}
    # prefix
    W["prefix.patch_embed.weight"] = lin(3 * P * P, 3 * P * P, w)
    W["prefix.patch_embed.bias"] = small(w)
    W["prefix.embed_tokens.weight"] = lin(w, V, w)
    W["prefix.pos_embed.weight"] = small(Tp, w)
    W["prefix.norm.weight"] = small(w)
    W["prefix.k_proj.weight"] = lin(w, w, w)
    W["prefix.v_proj.weight"] = lin(w, w, w)
    # step
    W["step.action_in_proj.weight"] = lin(A, A, d)
    W["step.action_in_proj.bias"] = small(d)
    W["step.time_mlp.weight"] = lin(tm, tm, 2 * d)
    W["step.time_mlp.bias"] = small(2 * d)
    W["step.q_proj.weight"] = lin(d, d, w)
    W["step.k_proj.weight"] = lin(d, d, w)
    W["step.v_proj.weight"] = lin(d, d, w)
    W["step.o_proj.weight"] = lin(w, w, d)
    W["step.mlp_norm.weight"] = small(d)
    W["step.mlp_up.weight"] = lin(d, d, mlp)
    W["step.mlp_down.weight"] = lin(mlp, mlp, d)
    W["step.final_norm.weight"] = small(d)
    # action_out_proj, PyTorch layout [A, d]
    W["action_out_proj.weight"] = lin(d, A, d)
    W["action_out_proj.bias"] = small(A)
    # norm statistics
    nd = p["norm_dims"]
    q01 = -1.0 - rng.uniform(0.0, 2.0, A)
    q99 = 1.0 + rng.uniform(0.0, 2.0, A)
    return W, [float(np.float32(v)) for v in q01[:nd]], [float(np.float32(v)) for v in q99[:nd]]


# ---------------------------------------------------------------------------------------
# Graph building helpers
# ---------------------------------------------------------------------------------------
class G:
    def __init__(self, W):
        self.W = W
        self.nodes, self.inits, self.used = [], [], set()
        self.count = 0

    def fresh(self, stem):
        self.count += 1
        return f"{stem}_{self.count}"

    def op(self, op_type, inputs, out=None, n_out=1, **attrs):
        outs = [out] if out is not None else [self.fresh(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs,
                                           name=self.fresh("n_" + op_type), **attrs))
        return outs[0] if n_out == 1 else outs

    def const(self, value, dtype):
        arr = np.asarray(value, dtype=dtype)
        name = self.fresh("const")
        self.nodes.append(helper.make_node("Constant", [], [name], name=self.fresh("n_Constant"),
                                           value=numpy_helper.from_array(arr, name)))
        return name

    def i64(self, value):
        return self.const(value, np.int64)

    def f32(self, value):
        return self.const(value, np.float32)

    def weight(self, name):
        if name not in self.used:
            self.used.add(name)
            self.inits.append(numpy_helper.from_array(self.W[name], name))
        return name

    # composite patterns -------------------------------------------------------------------
    def rmsnorm(self, x, weight=None, out=None):
        """x / Sqrt(ReduceMean(x^2, -1, keepdims) + 1e-6) [* (1 + weight)]."""
        sq = self.op("Pow", [x, self.f32(2.0)])
        ms = self.op("ReduceMean", [sq], axes=[-1], keepdims=1)
        den = self.op("Sqrt", [self.op("Add", [ms, self.f32(1e-6)])])
        if weight is None:
            return self.op("Div", [x, den], out=out)
        y = self.op("Div", [x, den])
        gain = self.op("Add", [self.f32(1.0), self.weight(weight)])
        return self.op("Mul", [y, gain], out=out)

    def heads_split(self, x, rows, p):
        """[1,rows,w] -> Reshape [1,rows,heads,hd] -> Transpose [0,2,1,3]."""
        r = self.op("Reshape", [x, self.i64([1, rows, p["heads"], p["head_dim"]])])
        return self.op("Transpose", [r], perm=[0, 2, 1, 3])


def build_prefix(g, p, outputs=("past_keys", "past_values", "prefix_mask")):
    """Observation tensors -> (past_keys, past_values, prefix_mask) tensor names."""
    S, P, w, T = p["image"], p["patch"], p["width"], p["lang"]
    n, Tp = S // P, p["prefix_len"]
    # 1. image patches
    x = g.op("Reshape", ["image_0", g.i64([1, 3, n, P, n, P])])
    x = g.op("Transpose", [x], perm=[0, 2, 4, 1, 3, 5])
    x = g.op("Reshape", [x, g.i64([1, n * n, 3 * P * P])])
    x = g.op("MatMul", [x, g.weight("prefix.patch_embed.weight")])
    img = g.op("Add", [x, g.weight("prefix.patch_embed.bias")])
    # 2. language
    lang = g.op("Gather", [g.weight("prefix.embed_tokens.weight"), "lang_tokens"], axis=0)
    lang = g.op("Mul", [lang, g.f32(math.sqrt(w))])
    # 3. concat
    emb = g.op("Concat", [img, lang], axis=1)
    # 4. pad mask
    im = g.op("Reshape", ["image_0_mask", g.i64([1, 1])])
    im = g.op("Expand", [im, g.i64([1, n * n])])
    mask = g.op("Concat", [im, "lang_mask"], axis=1, out=outputs[2])
    # 5. positions
    cs = g.op("CumSum", [g.op("Cast", [mask], to=TensorProto.INT64), g.const(1, np.int32)])
    pos = g.op("Max", [g.op("Sub", [cs, g.i64(1)]), g.i64(0)])
    pe = g.op("Gather", [g.weight("prefix.pos_embed.weight"), pos], axis=0)
    emb = g.op("Add", [emb, pe])
    # 6. RMSNorm
    hn = g.rmsnorm(emb, "prefix.norm.weight")
    # 7. K, V stacked [L=1, 1, heads, Tp, hd]
    res = []
    for wn, on in (("prefix.k_proj.weight", outputs[0]), ("prefix.v_proj.weight", outputs[1])):
        y = g.heads_split(g.op("MatMul", [hn, g.weight(wn)]), Tp, p)
        res.append(g.op("Unsqueeze", [y, g.i64([0])], out=on))
    return res[0], res[1], mask


def build_step_body(g, p, past_keys, past_values, prefix_mask):
    """Step computation up to the final RMSNorm; returns the `action_hidden` tensor name."""
    H, d, w, tm = p["horizon"], p["hidden_dim"], p["width"], p["time"]
    Tp = p["prefix_len"]
    # 1. action embedding
    e = g.op("Add", [g.op("MatMul", ["x_t", g.weight("step.action_in_proj.weight")]),
                     g.weight("step.action_in_proj.bias")])
    # 2. time embedding
    half = tm // 2
    frac = np.arange(half, dtype=np.float64) / (half - 1)
    period = 4e-3 * (4.0 / 4e-3) ** frac
    freq = g.f32(2.0 * math.pi / period)
    t = g.op("Reshape", ["timestep", g.i64([1, 1])])
    ang = g.op("Mul", [t, freq])
    temb = g.op("Concat", [g.op("Sin", [ang]), g.op("Cos", [ang])], axis=1)
    tt = g.op("Add", [g.op("MatMul", [temb, g.weight("step.time_mlp.weight")]),
                      g.weight("step.time_mlp.bias")])
    scale, shift = g.op("Split", [tt, g.i64([d, d])], n_out=2, axis=1)
    # 3. adaRMS
    nrm = g.rmsnorm(e)
    n = g.op("Add", [g.op("Mul", [nrm, g.op("Add", [g.f32(1.0), scale])]), shift])
    # 4. attention
    q = g.heads_split(g.op("MatMul", [n, g.weight("step.q_proj.weight")]), H, p)
    ka = g.heads_split(g.op("MatMul", [n, g.weight("step.k_proj.weight")]), H, p)
    va = g.heads_split(g.op("MatMul", [n, g.weight("step.v_proj.weight")]), H, p)
    k = g.op("Concat", [g.op("Squeeze", [past_keys, g.i64([0])]), ka], axis=2)
    v = g.op("Concat", [g.op("Squeeze", [past_values, g.i64([0])]), va], axis=2)
    kt = g.op("Transpose", [k], perm=[0, 1, 3, 2])
    scores = g.op("Mul", [g.op("MatMul", [q, kt]), g.f32(1.0 / math.sqrt(p["head_dim"]))])
    ones = g.op("Expand", [g.const([[True]], np.bool_), g.i64([1, H])])
    m = g.op("Concat", [prefix_mask, ones], axis=1)
    m = g.op("Equal", [g.op("Cast", [m], to=TensorProto.INT64), g.i64(1)])
    m = g.op("Reshape", [m, g.i64([1, 1, 1, Tp + H])])
    scores = g.op("Where", [m, scores, g.f32(MASK_VALUE)])
    att = g.op("MatMul", [g.op("Softmax", [scores], axis=-1), v])
    att = g.op("Reshape", [g.op("Transpose", [att], perm=[0, 2, 1, 3]), g.i64([1, H, w])])
    h = g.op("Add", [e, g.op("MatMul", [att, g.weight("step.o_proj.weight")])])
    # 5. MLP
    y = g.op("MatMul", [g.rmsnorm(h, "step.mlp_norm.weight"), g.weight("step.mlp_up.weight")])
    erf = g.op("Erf", [g.op("Div", [y, g.f32(math.sqrt(2.0))])])
    y = g.op("Mul", [g.op("Mul", [g.f32(0.5), y]), g.op("Add", [g.f32(1.0), erf])])
    h = g.op("Add", [h, g.op("MatMul", [y, g.weight("step.mlp_down.weight")])])
    # 6. final norm
    return g.rmsnorm(h, "step.final_norm.weight", out="action_hidden")


def obs_spec(p):
    S, T = p["image"], p["lang"]
    return {"image_0": {"shape": [1, 3, S, S], "dtype": "f32"},
            "image_0_mask": {"shape": [1], "dtype": "bool"},
            "lang_tokens": {"shape": [1, T], "dtype": "i64"},
            "lang_mask": {"shape": [1, T], "dtype": "bool"}}


_ELEM = {"f32": TensorProto.FLOAT, "i64": TensorProto.INT64, "bool": TensorProto.BOOL}


def obs_inputs(p):
    return [helper.make_tensor_value_info(k, _ELEM[v["dtype"]], v["shape"])
            for k, v in obs_spec(p).items()]


def kv_infos(p):
    shp = [1, 1, p["heads"], p["prefix_len"], p["head_dim"]]
    return [helper.make_tensor_value_info("past_keys", TensorProto.FLOAT, shp),
            helper.make_tensor_value_info("past_values", TensorProto.FLOAT, shp),
            helper.make_tensor_value_info("prefix_mask", TensorProto.BOOL, [1, p["prefix_len"]])]


def finish(g, name, inputs, outputs):
    graph = helper.make_graph(g.nodes, name, inputs, outputs, initializer=g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="failpatch-tests-make_policy")
    model.ir_version = IR_VERSION
    return model


def build_models(p, W):
    """-> (prefix ModelProto or None, step ModelProto)."""
    H, A, d = p["horizon"], p["action_dim"], p["hidden_dim"]
    variant = p["variant"]
    prefix = None
    if variant != "noprefix":
        g = G(W)
        build_prefix(g, p)
        prefix = finish(g, "prefix", obs_inputs(p), kv_infos(p))
    g = G(W)
    step_in = [helper.make_tensor_value_info("x_t", TensorProto.FLOAT, [1, H, A]),
               helper.make_tensor_value_info("timestep", TensorProto.FLOAT, [1])]
    if variant == "noprefix":
        pk, pv, pm = build_prefix(g, p, outputs=("past_keys", "past_values", "prefix_mask"))
        inputs = obs_inputs(p) + step_in
    else:
        pk, pv, pm = "past_keys", "past_values", "prefix_mask"
        inputs = kv_infos(p) + step_in
    z = build_step_body(g, p, pk, pv, pm)
    if variant in ("split", "noprefix"):
        outputs = [helper.make_tensor_value_info(z, TensorProto.FLOAT, [1, H, d])]
    else:
        if variant == "gemm":
            z2 = g.op("Reshape", [z, g.i64([H, d])])
            y = g.op("Gemm", [z2, g.weight("action_out_proj.weight"),
                              g.weight("action_out_proj.bias")], transB=1)
            g.op("Reshape", [y, g.i64([1, H, A])], out="v_t")
        else:
            wt = np.ascontiguousarray(W["action_out_proj.weight"].T)
            g.W["action_out_proj.weight_t"] = wt
            y = g.op("MatMul", [z, g.weight("action_out_proj.weight_t")])
            g.op("Add", [y, g.weight("action_out_proj.bias")], out="v_t")
        outputs = [helper.make_tensor_value_info("v_t", TensorProto.FLOAT, [1, H, A])]
    step = finish(g, "step", inputs, outputs)
    return prefix, step


def make_policy(out_dir, external_data=False, **params):
    """Write a contract-2 policy directory; returns the manifest dict. `external_data`
    stores every initializer outside the ONNX files (`<graph>.onnx.data`), as exports over
    protobuf's 2 GB limit must."""
    p = resolve_params(**params)
    W, q01, q99 = draw_weights(p)
    prefix, step = build_models(p, W)
    os.makedirs(out_dir, exist_ok=True)

    def save(model, name):
        if external_data:
            onnx.save_model(model, os.path.join(out_dir, name), save_as_external_data=True,
                            all_tensors_to_one_file=True, location=name + ".data", size_threshold=0)
        else:
            onnx.save_model(model, os.path.join(out_dir, name))

    save(step, "step.onnx")
    if prefix is not None:
        save(prefix, "prefix.onnx")
    ordinary = p["variant"] in ("gemm", "matmul")
    if not ordinary:
        R.write_safetensors(os.path.join(out_dir, "action_proj.safetensors"),
                            {"action_proj.weight": ("F32", W["action_out_proj.weight"]),
                             "action_proj.bias": ("F32", W["action_out_proj.bias"])})
    man = {"format": "failpatch-policy", "version": 1,
           "horizon": p["horizon"], "action_dim": p["action_dim"],
           "hidden_dim": p["hidden_dim"], "num_steps": p["steps"], "n_exec": min(p["n_exec"], p["horizon"]),
           "prefix": None if prefix is None else "prefix.onnx",
           "step": "step.onnx"}
    if not ordinary or p["hidden_output_mode"] == "named":
        man["hidden_output"] = "action_hidden"
    if not ordinary:
        man["action_proj"] = "action_proj.safetensors"
    man["observation"] = obs_spec(p)
    man["norm"] = {"q01": q01, "q99": q99}
    man["robot_action_dims"] = list(range(p["robot_dims"]))
    # not part of contract 2 (unknown keys are ignored): how this policy was generated
    man["test_policy"] = {k: p[k] for k in ("variant", "seed", "width", "heads", "image",
                                             "patch", "lang", "vocab", "mlp", "time",
                                             "hidden_output_mode")}
    with open(os.path.join(out_dir, "policy.json"), "w") as f:
        json.dump(man, f, indent=1)
    return man


def make_observation(manifest, seed):
    """Random observation for a manifest: images uniform in [-1,1], masks true except the
    last few language tokens, token ids uniform in [0, vocab)."""
    rng = np.random.default_rng(seed)
    vocab = int(manifest.get("test_policy", {}).get("vocab", 256))
    out = {}
    for name, spec in manifest["observation"].items():
        shape, dt = tuple(spec["shape"]), spec["dtype"]
        if dt in ("f32", "f16"):
            out[name] = rng.uniform(-1.0, 1.0, shape).astype(np.float32 if dt == "f32" else np.float16)
        elif dt in ("i64", "i32"):
            out[name] = rng.integers(0, vocab, shape).astype(np.int64 if dt == "i64" else np.int32)
        elif dt == "bool":
            m = np.ones(shape, dtype=np.bool_)
            if "lang" in name and m.ndim >= 1 and shape[-1] > 1:
                n_false = max(1, min(shape[-1] - 1, shape[-1] // 8))
                m[..., shape[-1] - n_false:] = False
            out[name] = m
        else:
            raise ValueError(f"unsupported observation dtype {dt}")
    return out


def op_types(model):
    return sorted({n.op_type for n in model.graph.node})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--variant", choices=VARIANTS, default="split")
    for k in ("horizon", "action_dim", "hidden_dim", "steps", "width", "heads", "image", "patch",
              "lang", "vocab", "mlp", "time", "seed", "norm_dims", "robot_dims", "n_exec"):
        ap.add_argument("--" + k.replace("_", "-"), type=int, default=None)
    ap.add_argument("--hidden-output-mode", choices=("named", "omitted"), default="named")
    a = vars(ap.parse_args(argv))
    out = a.pop("out")
    man = make_policy(out, **a)
    print(f"wrote {man['test_policy']['variant']} policy to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
