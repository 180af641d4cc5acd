#!/usr/bin/env python3
"""Independent reference for one action chunk of a contract-2 policy (`failpatch-policy` v1).

Written from docs/contracts/2-policy-export.md and tests/reference/TEST_POLICY.md only (no
Rust code was read). The graphs run in onnxruntime (CPU, no graph optimisation, one
thread); everything else is numpy in float64:

    prefix once (if any); x = noise (float64)
    for i in 0..N:  t = 1 - i/N
        Z  = step(prefix outputs by name | observation, x_t = f32(x), timestep = [f32(t)])
        Z' = reb_reference.reference_patch(REB, Z)        (Top-1; Z' = Z without a REB)
        v  = Z' W_v^T + b_v                               (W_v from action_proj, or lifted)
        x  = x + dt v,  dt = -1/N
    actions_normalized = x;  unnormalise j < len(q01): (x+1)/2 (q99-q01+1e-6) + q01
    actions = those columns in robot_action_dims order

Ordinary exports (step outputs `v_t`, no action_proj): the inner tensor (the manifest's
`hidden_output`, or else the input of the final d -> A MatMul/Gemm) is added as a graph
output, and W_v, b_v are lifted from that MatMul(+Add)/Gemm's constants.

CLI:
    python policy_reference.py chunk --policy DIR --obs OBS.safetensors --noise N.safetensors
        [--reb R.safetensors] --out OUT.safetensors
    python policy_reference.py make-inputs --policy DIR --seed S --out-obs OBS --out-noise N
    python policy_reference.py goldens --out DIR
OUT holds `actions` F64 [H, robot dims], `actions_normalized` F64 [H, A], `routes` I64 [N],
`probs` F64 [N, K+1] (with a REB) and `noise` F32 [1, H, A] (echoed).

`goldens` writes DIR/policies/<name>/ (generated policies), DIR/inputs/ (observations with
F32/I64/BOOL tensors, noise), DIR/rebs/, DIR/<case>.expected.safetensors and DIR/cases.json:
a list of {name, policy, obs, noise, reb (or null), expected, variant, horizon, action_dim,
hidden_dim, num_steps, robot_dims, routes, min_route_margin, input_seed}; every path is
relative to DIR. `min_route_margin` is the smallest top-2 router logit gap over the steps
(>= 0.05 for the tuned "mixed" REBs, so an f32 runtime takes the same routes).
"""
import argparse
import json
import os
import shutil
import struct
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

sys.dont_write_bytecode = True  # keep tests/reference free of __pycache__
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import reb_reference as R  # noqa: E402
import make_policy as MP  # noqa: E402

# ---------------------------------------------------------------------------------------
# safetensors with native dtypes (observations): wraps reb_reference's encoder
# ---------------------------------------------------------------------------------------
_NATIVE = {"F32": "<f4", "F16": "<f2", "F64": "<f8", "I64": "<i8", "I32": "<i4", "BOOL": "|u1",
           "U8": "|u1"}
MANIFEST_TO_ST = {"f32": "F32", "f16": "F16", "i64": "I64", "i32": "I32", "bool": "BOOL"}
ST_TO_NUMPY = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "I64": np.int64,
               "I32": np.int32, "BOOL": np.bool_, "U8": np.uint8}


def _encode_any(dtype, arr):
    if dtype in ("F32", "F16", "BF16", "I64", "F64"):
        return R.encode(dtype, arr)
    arr = np.asarray(arr)
    if dtype == "BOOL":
        return arr.astype(np.bool_).astype(np.uint8).tobytes()
    if dtype in _NATIVE:
        return arr.astype(_NATIVE[dtype]).tobytes()
    raise ValueError(f"unsupported dtype {dtype}")


def write_safetensors_any(path, tensors, metadata=None):
    """Like reb_reference.write_safetensors (same layout, same bytes for its dtypes) but also
    accepts BOOL (1 byte per element, 0/1), I32 and U8."""
    if all(dt in R._ITEMSIZE for dt, _ in tensors.values()):
        return R.write_safetensors(path, tensors, metadata)
    header, blobs, offset = {}, [], 0
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    # widest dtypes first (stable), as the safetensors reference writer orders them, so
    # that every tensor's data starts at a multiple of its item size
    order = sorted(tensors.items(), key=lambda kv: -np.dtype(_NATIVE[kv[1][0]]).itemsize
                   if kv[1][0] in _NATIVE else -2)
    for name, (dtype, arr) in order:
        raw = _encode_any(dtype, arr)
        header[name] = {"dtype": dtype, "shape": list(np.shape(arr)),
                        "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    hjson = json.dumps(header, separators=(",", ":")).encode()
    hjson += b" " * (-len(hjson) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(hjson)))
        f.write(hjson)
        for raw in blobs:
            f.write(raw)


def read_safetensors_native(path):
    """-> {name: (dtype string, ndarray in its native numpy dtype)}, metadata."""
    with open(path, "rb") as f:
        buf = f.read()
    (n,) = struct.unpack("<Q", buf[:8])
    header = json.loads(buf[8:8 + n].decode())
    data = buf[8 + n:]
    meta = header.pop("__metadata__", None) or {}
    out = {}
    for name, info in header.items():
        b, e = info["data_offsets"]
        dt, shape = info["dtype"], tuple(info["shape"])
        if dt == "BF16":
            a = R.bf16_bits_to_f32(np.frombuffer(data[b:e], "<u2")).astype(np.float32)
        elif dt == "BOOL":
            raw = np.frombuffer(data[b:e], np.uint8)
            if np.any(raw > 1):
                raise ValueError(f"{path}: BOOL tensor {name} holds bytes other than 0/1")
            a = raw.astype(np.bool_)
        else:
            a = np.frombuffer(data[b:e], _NATIVE[dt]).astype(ST_TO_NUMPY[dt])
        if a.size != int(np.prod(shape, dtype=np.int64)):
            raise ValueError(f"{path}: tensor {name} size does not match shape")
        out[name] = (dt, a.reshape(shape))
    return out, meta


def write_observation(path, manifest, obs):
    t = {name: (MANIFEST_TO_ST[spec["dtype"]], obs[name])
         for name, spec in manifest["observation"].items()}
    write_safetensors_any(path, t)


def read_observation(path, manifest):
    t, _ = read_safetensors_native(path)
    obs = {}
    for name, spec in manifest["observation"].items():
        if name not in t:
            raise ValueError(f"{path}: missing observation tensor {name}")
        dt, a = t[name]
        want = MANIFEST_TO_ST[spec["dtype"]]
        if dt != want:
            raise ValueError(f"{path}: {name} has dtype {dt}, manifest says {want}")
        if list(a.shape) != list(spec["shape"]):
            raise ValueError(f"{path}: {name} has shape {list(a.shape)}, manifest {spec['shape']}")
        obs[name] = a
    return obs


# ---------------------------------------------------------------------------------------
# Policy loading
# ---------------------------------------------------------------------------------------
def session(model_or_path):
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    src = model_or_path if isinstance(model_or_path, str) else model_or_path.SerializeToString()
    return ort.InferenceSession(src, sess_options=so, providers=["CPUExecutionProvider"])


def _constants(model):
    c = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    for n in model.graph.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    c[n.output[0]] = numpy_helper.to_array(a.t)
    return c


def find_final_projection(model, d, A):
    """-> (inner tensor name, W_v [A,d] f64, b_v [A] f64) from the last d -> A MatMul/Gemm."""
    consts = _constants(model)
    for idx in range(len(model.graph.node) - 1, -1, -1):
        n = model.graph.node[idx]
        if n.op_type == "Gemm" and n.input[1] in consts:
            at = {a.name: helper.get_attribute_value(a) for a in n.attribute}
            if at.get("transA", 0):
                continue
            B = consts[n.input[1]].astype(np.float64)
            Wv = B if at.get("transB", 0) else B.T
            if Wv.shape != (A, d):
                continue
            Wv = float(at.get("alpha", 1.0)) * Wv
            b = np.zeros(A)
            if len(n.input) > 2 and n.input[2]:
                b = float(at.get("beta", 1.0)) * np.broadcast_to(
                    consts[n.input[2]].astype(np.float64).reshape(-1), (A,))
            return n.input[0], Wv, b
        if n.op_type == "MatMul" and n.input[1] in consts:
            B = consts[n.input[1]].astype(np.float64)
            if B.shape != (d, A):
                continue
            b = np.zeros(A)
            for m in model.graph.node[idx + 1:]:
                if m.op_type == "Add" and n.output[0] in m.input:
                    other = [x for x in m.input if x != n.output[0]]
                    if other and other[0] in consts and consts[other[0]].size == A:
                        b = consts[other[0]].astype(np.float64).reshape(A)
                    break
            return n.input[0], B.T.copy(), b
    raise ValueError("no final d -> A MatMul/Gemm with constant weights in the step graph")


class Policy:
    def __init__(self, policy_dir):
        self.dir = policy_dir
        with open(os.path.join(policy_dir, "policy.json")) as f:
            m = json.load(f)
        for key in ("format", "version", "horizon", "action_dim", "hidden_dim", "num_steps",
                    "step", "observation", "norm", "robot_action_dims"):
            if key not in m:
                raise ValueError(f"policy.json: missing key {key}")
        if m["format"] != "failpatch-policy" or int(m["version"]) != 1:
            raise ValueError("policy.json: not failpatch-policy version 1")
        self.manifest = m
        self.H, self.A, self.d, self.N = m["horizon"], m["action_dim"], m["hidden_dim"], m["num_steps"]
        self.prefix = session(os.path.join(policy_dir, m["prefix"])) if m.get("prefix") else None
        step = onnx.load(os.path.join(policy_dir, m["step"]))
        outputs = [o.name for o in step.graph.output]
        hidden = m.get("hidden_output")
        if m.get("action_proj"):
            if not hidden:
                raise ValueError("policy.json: missing key hidden_output")
            w, _ = R.read_safetensors(os.path.join(policy_dir, m["action_proj"]))
            self.W_v, self.b_v = w["action_proj.weight"], w["action_proj.bias"]
            self.inner, self.lifted = hidden, False
        else:
            found, self.W_v, self.b_v = find_final_projection(step, self.d, self.A)
            self.inner, self.lifted = (hidden or found), True
        assert self.W_v.shape == (self.A, self.d) and self.b_v.shape == (self.A,)
        if self.inner not in outputs:
            step.graph.output.append(helper.make_tensor_value_info(self.inner, TensorProto.FLOAT, None))
        self.fetch = [self.inner] + (["v_t"] if "v_t" in outputs and self.lifted else [])
        self.step = session(step)
        self.step_inputs = [i.name for i in self.step.get_inputs()]

    def step_feed(self, obs):
        src = dict(obs)
        if self.prefix is not None:
            feed = {i.name: obs[i.name] for i in self.prefix.get_inputs()}
            outs = self.prefix.run(None, feed)
            src.update({o.name: v for o, v in zip(self.prefix.get_outputs(), outs)})
        base = {}
        for name in self.step_inputs:
            if name in ("x_t", "timestep"):
                continue
            if name not in src:
                raise ValueError(f"step input {name} is neither a prefix output nor an observation")
            base[name] = src[name]
        return base


def run_chunk(policy_dir, obs, noise, reb_path=None, policy=None):
    """One chunk. obs: {name: ndarray}; noise [1,H,A]. -> dict (see module docstring), plus
    `route_margins` (top-2 router logit gap per step) and `v_t_max_diff` (ordinary exports
    without a REB: |graph v_t - lifted projection|, a check of the lifting)."""
    pol = policy or Policy(policy_dir)
    H, A, d, N = pol.H, pol.A, pol.d, pol.N
    m = pol.manifest
    obs = {k: np.asarray(v) for k, v in obs.items()}
    base = pol.step_feed(obs)
    reb = None
    if reb_path is not None:
        w, meta = R.read_safetensors(reb_path)
        assert w["router.proj.weight"].shape[1] == d, "REB width does not match the policy"
        reb = (w, meta)
    x = np.asarray(noise, dtype=np.float64).reshape(1, H, A).copy()
    dt = -1.0 / N
    routes, probs, margins, vdiff = [], [], [], 0.0
    for i in range(N):
        t = 1.0 - i / N
        feed = dict(base)
        feed["x_t"] = x.astype(np.float32)
        feed["timestep"] = np.array([t], dtype=np.float32)
        outs = pol.step.run(pol.fetch, feed)
        Z = outs[0].astype(np.float64).reshape(H, d)
        if reb is not None:
            res = R.reference_patch(reb[0], reb[1], Z)
            Zp = res["patched_hidden"]
            routes.append(res["route"])
            probs.append(res["probs"])
            top2 = np.sort(res["logits"])[-2:]
            margins.append(float(top2[1] - top2[0]))
        else:
            Zp = Z
            routes.append(0)
        v = Zp @ pol.W_v.T + pol.b_v
        if len(outs) > 1 and reb is None:
            vdiff = max(vdiff, float(np.abs(outs[1].reshape(H, A) - v).max()))
        x = x + dt * v.reshape(1, H, A)
    xn = x.reshape(H, A)
    q01 = np.asarray(m["norm"]["q01"], dtype=np.float64)
    q99 = np.asarray(m["norm"]["q99"], dtype=np.float64)
    assert len(q01) == len(q99) <= A
    xu = xn.copy()
    k = len(q01)
    xu[:, :k] = (xn[:, :k] + 1.0) / 2.0 * (q99 - q01 + 1e-6) + q01
    out = {"actions": xu[:, list(m["robot_action_dims"])],
           "actions_normalized": xn,
           "routes": np.asarray(routes, dtype=np.int64),
           "noise": np.asarray(noise, dtype=np.float32).reshape(1, H, A),
           "route_margins": np.asarray(margins), "v_t_max_diff": vdiff}
    if reb is not None:
        out["probs"] = np.stack(probs)
    return out


def expected_tensors(res):
    t = {"actions": ("F64", res["actions"]),
         "actions_normalized": ("F64", res["actions_normalized"]),
         "routes": ("I64", res["routes"])}
    if "probs" in res:
        t["probs"] = ("F64", res["probs"])
    t["noise"] = ("F32", res["noise"])
    return t


def make_noise(H, A, seed):
    return np.random.default_rng([seed, 1]).standard_normal((1, H, A)).astype(np.float32)


def make_inputs(policy_dir, seed, out_obs, out_noise):
    with open(os.path.join(policy_dir, "policy.json")) as f:
        man = json.load(f)
    obs = MP.make_observation(man, seed)
    noise = make_noise(man["horizon"], man["action_dim"], seed)
    write_observation(out_obs, man, obs)
    R.write_safetensors(out_noise, {"noise": ("F32", noise)})
    return obs, noise


def chunk_files(policy_dir, obs_path, noise_path, reb_path, out_path):
    pol = Policy(policy_dir)
    obs = read_observation(obs_path, pol.manifest)
    nz, _ = read_safetensors_native(noise_path)
    if "noise" not in nz:
        raise ValueError(f"{noise_path}: missing tensor noise")
    res = run_chunk(policy_dir, obs, nz["noise"][1], reb_path, policy=pol)
    write_safetensors_any(out_path, expected_tensors(res),
                          {"source": "tests/reference/policy_reference.py"})
    return res


# ---------------------------------------------------------------------------------------
# Golden cases
# ---------------------------------------------------------------------------------------
SMALL1 = dict(horizon=8, action_dim=6, hidden_dim=64, width=32, heads=2, image=32, patch=8,
              lang=5, vocab=50, mlp=48, time=16, steps=4)
SMALL2 = dict(horizon=20, action_dim=14, hidden_dim=96, width=64, heads=4, image=64, patch=16,
              lang=12, vocab=100, mlp=128, time=32, steps=6, norm_dims=10)
# policy name -> make_policy params
POLICIES = {
    "split": dict(variant="split", seed=0),
    "gemm_named": dict(variant="gemm", seed=0, hidden_output_mode="named"),
    "gemm_omitted": dict(variant="gemm", seed=0, hidden_output_mode="omitted"),
    "matmul_named": dict(variant="matmul", seed=0, hidden_output_mode="named"),
    "matmul_omitted": dict(variant="matmul", seed=0, hidden_output_mode="omitted"),
    "noprefix": dict(variant="noprefix", seed=0),
    "small1": dict(SMALL1, variant="split", seed=11),
    "small2": dict(SMALL2, variant="split", seed=12),
    "small2_gemm_omitted": dict(SMALL2, variant="gemm", seed=12, hidden_output_mode="omitted"),
    # ONNX external data (how exports over 2 GB are stored), on a graph the runtime cuts.
    "small2_gemm_external": dict(SMALL2, variant="gemm", seed=12, hidden_output_mode="omitted",
                                 external_data=True),
}
# REB name -> (d, d_e, K, A or None (no action_proj), seed, kind, policy whose W_v is copied)
# kind: "mixed" (router bias tuned so that Null and an expert both occur, with a margin),
# an int (forced route), or "zero_down" (expert 1 forced, down projections zero).
REBS = {
    "reb_mixed": (1024, 64, 8, 32, 101, "mixed", "split"),
    "reb_null": (1024, 64, 8, 32, 102, 0, "split"),
    "reb_route3": (1024, 64, 8, 32, 103, 3, "split"),
    "reb_mixed_noproj": (1024, 64, 8, None, 101, "mixed", "split"),
    "reb_small1": (64, 16, 3, 6, 111, "mixed", "small1"),
    "reb_small2": (96, 24, 5, None, 112, "mixed", "small2"),
}
# case name, policy, REB or None, input seed
CASES = [
    ("split_base", "split", None, 1),
    ("split_reb_mixed", "split", "reb_mixed", 1),
    ("split_reb_null", "split", "reb_null", 1),
    ("split_reb_route3", "split", "reb_route3", 1),
    ("gemm_named_base", "gemm_named", None, 1),
    ("gemm_omitted_base", "gemm_omitted", None, 2),
    ("matmul_named_base", "matmul_named", None, 2),
    ("matmul_omitted_base", "matmul_omitted", None, 1),
    ("gemm_named_reb_mixed", "gemm_named", "reb_mixed_noproj", 1),
    ("matmul_omitted_reb_mixed", "matmul_omitted", "reb_mixed_noproj", 1),
    ("noprefix_base", "noprefix", None, 1),
    ("noprefix_reb_mixed", "noprefix", "reb_mixed", 1),
    ("small1_base", "small1", None, 3),
    ("small1_reb_mixed", "small1", "reb_small1", 3),
    ("small2_base", "small2", None, 4),
    ("small2_reb_mixed", "small2", "reb_small2", 4),
    ("small2_gemm_omitted_reb_mixed", "small2_gemm_omitted", "reb_small2", 4),
    ("small2_gemm_external_reb_mixed", "small2_gemm_external", "reb_small2", 4),
]
MIN_MARGIN = 0.05  # smallest top-2 router logit gap of any step in a natural/mixed case


def _reb_tensors(spec, policy):
    d, d_e, K, A, seed, kind, _ = spec
    if kind == "zero_down":
        tensors, meta = R.make_reb(d, d_e, K, A, seed, force_route=1, zero_down=True)
    elif kind == "mixed":
        tensors, meta = R.make_reb(d, d_e, K, A, seed)
    else:
        tensors, meta = R.make_reb(d, d_e, K, A, seed, force_route=kind)
    if A is not None:  # a REB's action_proj is the frozen W_v copied from the policy
        tensors["action_proj.weight"] = ("F32", policy.W_v.astype(np.float32))
        tensors["action_proj.bias"] = ("F32", policy.b_v.astype(np.float32))
    return tensors, meta


def tune_mixed_router(tensors, meta, policy, obs, noise, path):
    """Shift the router bias so that the chunk takes both the Null route and an expert route,
    with every step's top-2 logit gap >= MIN_MARGIN. Writes the REB to `path`."""
    w = {k: R.stored_values(dt, v) for k, (dt, v) in tensors.items()}
    bias0 = tensors["router.proj.bias"][1].copy()
    # per-step router logits (without bias) along the unpatched trajectory
    logits = []
    x = np.asarray(noise, np.float64).reshape(1, policy.H, policy.A)
    feed0 = policy.step_feed(obs)
    for i in range(policy.N):
        feed = dict(feed0, x_t=x.astype(np.float32), timestep=np.array([1 - i / policy.N], np.float32))
        Z = policy.step.run([policy.inner], feed)[0].astype(np.float64).reshape(policy.H, policy.d)
        r = R.reference_patch(w, meta, Z)
        logits.append(r["logits"] - w["router.proj.bias"])
        x = x + (-1.0 / policy.N) * (Z @ policy.W_v.T + policy.b_v).reshape(x.shape)
    L = np.stack(logits)  # [N, K+1], without bias
    K1 = L.shape[1]
    # expert e whose logit, relative to Null, varies most over the steps; put the Null/e
    # boundary in the middle of that range, with every other route far below.
    rel = L[:, 1:] - L[:, :1]
    e = int(np.argmax(rel.max(axis=0) - rel.min(axis=0))) + 1
    order = np.sort(rel[:, e - 1])
    cands = [0.5 * (order[j] + order[j + 1]) for j in range(len(order) - 1)]
    best = None
    for c in cands:
        b = np.full(K1, -10.0)  # every other route far below
        b[0] = 0.0
        b[e] = -c
        tensors["router.proj.bias"] = ("F32", b.astype(np.float32))
        R.write_safetensors(path, tensors, meta)
        res = run_chunk(None, obs, noise, path, policy=policy)
        rs = set(res["routes"].tolist())
        if 0 in rs and len(rs) > 1 and (best is None or res["route_margins"].min() > best[0]):
            best = (res["route_margins"].min(), b)
    if best is not None and best[0] >= MIN_MARGIN:
        tensors["router.proj.bias"] = ("F32", best[1].astype(np.float32))
        R.write_safetensors(path, tensors, meta)
        return best[0]
    tensors["router.proj.bias"] = ("F32", bias0.astype(np.float32))
    raise RuntimeError("could not tune a mixed router with the required margin")


def write_goldens(out):
    t0 = time.time()
    os.makedirs(out, exist_ok=True)
    pol_dir = os.path.join(out, "policies")
    manifests, policies = {}, {}
    for name, params in POLICIES.items():
        pd = os.path.join(pol_dir, name)
        if os.path.isdir(pd):
            shutil.rmtree(pd)
        manifests[name] = MP.make_policy(pd, **params)
        policies[name] = Policy(pd)
    # inputs per (policy, seed)
    inputs = {}
    for cname, pname, rname, seed in CASES:
        if (pname, seed) in inputs:
            continue
        obs_f, noise_f = f"inputs/{pname}.seed{seed}.obs.safetensors", f"inputs/{pname}.seed{seed}.noise.safetensors"
        os.makedirs(os.path.join(out, "inputs"), exist_ok=True)
        obs, noise = make_inputs(os.path.join(pol_dir, pname), seed,
                                 os.path.join(out, obs_f), os.path.join(out, noise_f))
        inputs[(pname, seed)] = (obs_f, noise_f, obs, noise)
    # REBs: mixed ones are tuned on the first case that uses them
    rebs = {}
    index = []
    os.makedirs(os.path.join(out, "rebs"), exist_ok=True)
    for cname, pname, rname, seed in CASES:
        pol = policies[pname]
        obs_f, noise_f, obs, noise = inputs[(pname, seed)]
        reb_f = None
        if rname is not None:
            reb_f = f"rebs/{rname}.safetensors"
            if rname not in rebs:
                spec = REBS[rname]
                tensors, meta = _reb_tensors(spec, policies[spec[6]])
                if spec[5] == "mixed" and spec[6] == pname:
                    tune_mixed_router(tensors, meta, pol, obs, noise, os.path.join(out, reb_f))
                elif spec[5] == "mixed":
                    # same bias as the REB of the same seed that was tuned already
                    twin = [k for k, v in REBS.items() if k in rebs and v[4] == spec[4] and v[5] == "mixed"]
                    if twin:
                        tw, _ = rebs[twin[0]]
                        tensors["router.proj.bias"] = ("F32", tw["router.proj.bias"][1])
                R.write_safetensors(os.path.join(out, reb_f), tensors, meta)
                rebs[rname] = (tensors, meta)
        res = run_chunk(None, obs, noise, None if reb_f is None else os.path.join(out, reb_f), policy=pol)
        exp_f = f"{cname}.expected.safetensors"
        write_safetensors_any(os.path.join(out, exp_f), expected_tensors(res),
                              {"source": "tests/reference/policy_reference.py"})
        kind = None if rname is None else REBS[rname][5]
        if kind == "mixed":
            rs = set(res["routes"].tolist())
            assert res["route_margins"].min() >= MIN_MARGIN, (cname, res["route_margins"])
            assert 0 in rs and len(rs) > 1, (cname, res["routes"])
        elif isinstance(kind, int):
            assert set(res["routes"].tolist()) == {kind}, (cname, res["routes"])
        assert res["v_t_max_diff"] < 1e-3, (cname, res["v_t_max_diff"])
        man = manifests[pname]
        index.append({"name": cname, "policy": f"policies/{pname}", "obs": obs_f, "noise": noise_f,
                      "reb": reb_f, "expected": exp_f, "variant": POLICIES[pname]["variant"],
                      "horizon": man["horizon"], "action_dim": man["action_dim"],
                      "hidden_dim": man["hidden_dim"], "num_steps": man["num_steps"],
                      "robot_dims": len(man["robot_action_dims"]),
                      "routes": res["routes"].tolist(),
                      "min_route_margin": (float(res["route_margins"].min())
                                           if len(res["route_margins"]) else None),
                      "input_seed": seed})
    with open(os.path.join(out, "cases.json"), "w") as f:
        json.dump(index, f, indent=1)
    return index, time.time() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("chunk", help="reference chunk of arbitrary files (F64 outputs)")
    c.add_argument("--policy", required=True)
    c.add_argument("--obs", required=True)
    c.add_argument("--noise", required=True)
    c.add_argument("--reb", default=None)
    c.add_argument("--out", required=True)
    m = sub.add_parser("make-inputs", help="seeded observation and noise for a policy")
    m.add_argument("--policy", required=True)
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--out-obs", required=True)
    m.add_argument("--out-noise", required=True)
    g = sub.add_parser("goldens", help="write the golden case set")
    g.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if a.cmd == "chunk":
        res = chunk_files(a.policy, a.obs, a.noise, a.reb, a.out)
        print("routes " + " ".join(str(r) for r in res["routes"]))
    elif a.cmd == "make-inputs":
        make_inputs(a.policy, a.seed, a.out_obs, a.out_noise)
        print(f"wrote {a.out_obs} and {a.out_noise}")
    else:
        idx, secs = write_goldens(a.out)
        print(f"wrote {len(idx)} cases to {a.out} in {secs:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
