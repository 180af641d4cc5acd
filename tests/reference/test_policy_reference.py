#!/usr/bin/env python3
"""Self-checks for make_policy.py and policy_reference.py.
Run: .venv/bin/python tests/reference/test_policy_reference.py"""
if not __debug__:
    raise SystemExit("these checks are asserts: run without -O / PYTHONOPTIMIZE")

import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np
import onnx
from onnx import numpy_helper

HERE = os.path.dirname(os.path.abspath(__file__))
sys.dont_write_bytecode = True  # keep tests/reference free of __pycache__
sys.path.insert(0, HERE)
import make_policy as MP  # noqa: E402
import policy_reference as PR  # noqa: E402
import reb_reference as R  # noqa: E402

TMP = tempfile.mkdtemp(prefix="policy_ref_test_")
SMALL1 = PR.SMALL1
SMALL2 = PR.SMALL2
_cache = {}


def policy(tag, **params):
    """Generate (once) a policy directory under TMP."""
    if tag not in _cache:
        d = os.path.join(TMP, tag)
        MP.make_policy(d, **params)
        _cache[tag] = d
    return _cache[tag]


def default(variant, mode="named"):
    return policy(f"default_{variant}_{mode}", variant=variant, seed=0, hidden_output_mode=mode)


def small(variant, shape=SMALL1, seed=11, mode="named", tag="s1"):
    return policy(f"{tag}_{variant}_{mode}_{seed}", **dict(shape, variant=variant, seed=seed,
                                                            hidden_output_mode=mode))


def load_manifest(d):
    with open(os.path.join(d, "policy.json")) as f:
        return json.load(f)


def inputs(d, seed=1):
    m = load_manifest(d)
    return MP.make_observation(m, seed), PR.make_noise(m["horizon"], m["action_dim"], seed)


def inits(path):
    return {i.name: numpy_helper.to_array(i) for i in onnx.load(path).graph.initializer}


# ---------------------------------------------------------------------------------------
# An independent numpy forward of TEST_POLICY.md, from the initializers (float64)
# ---------------------------------------------------------------------------------------
def rms(x, g=None):
    y = x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + 1e-6)
    return y if g is None else y * (1.0 + g)


def numpy_prefix(W, p, obs):
    S, P, w, heads = p["image"], p["patch"], p["width"], p["heads"]
    n, hd = S // P, w // heads
    img = obs["image_0"].astype(np.float64).reshape(1, 3, n, P, n, P).transpose(0, 2, 4, 1, 3, 5)
    img = img.reshape(1, n * n, 3 * P * P) @ W["prefix.patch_embed.weight"] + W["prefix.patch_embed.bias"]
    lang = W["prefix.embed_tokens.weight"][obs["lang_tokens"]] * math.sqrt(w)
    emb = np.concatenate([img, lang], axis=1)
    mask = np.concatenate([np.broadcast_to(obs["image_0_mask"].reshape(1, 1), (1, n * n)),
                           obs["lang_mask"]], axis=1)
    pos = np.maximum(np.cumsum(mask.astype(np.int64), axis=1) - 1, 0)
    emb = emb + W["prefix.pos_embed.weight"][pos]
    hn = rms(emb, W["prefix.norm.weight"])
    Tp = emb.shape[1]
    kv = [(hn @ W[k]).reshape(1, Tp, heads, hd).transpose(0, 2, 1, 3)
          for k in ("prefix.k_proj.weight", "prefix.v_proj.weight")]
    return kv[0], kv[1], mask


def numpy_step(W, p, K_p, V_p, mask, x, t):
    H, d, w, heads, tm = p["horizon"], p["hidden_dim"], p["width"], p["heads"], p["time"]
    hd = w // heads
    e = x.astype(np.float64) @ W["step.action_in_proj.weight"] + W["step.action_in_proj.bias"]
    half = tm // 2
    period = 4e-3 * (4.0 / 4e-3) ** (np.arange(half) / (half - 1))
    ang = t * (2 * np.pi / period)
    temb = np.concatenate([np.sin(ang), np.cos(ang)])[None]
    tt = temb @ W["step.time_mlp.weight"] + W["step.time_mlp.bias"]
    scale, shift = tt[:, :d], tt[:, d:]
    n = rms(e) * (1 + scale) + shift
    sp = lambda y: y.reshape(1, H, heads, hd).transpose(0, 2, 1, 3)
    q = sp(n @ W["step.q_proj.weight"])
    K = np.concatenate([K_p, sp(n @ W["step.k_proj.weight"])], axis=2)
    V = np.concatenate([V_p, sp(n @ W["step.v_proj.weight"])], axis=2)
    s = q @ K.transpose(0, 1, 3, 2) / math.sqrt(hd)
    m = np.concatenate([mask, np.ones((1, H), bool)], axis=1).reshape(1, 1, 1, -1)
    s = np.where(m, s, -np.inf)
    a = np.exp(s - s.max(-1, keepdims=True))
    a = a / a.sum(-1, keepdims=True)
    att = (a @ V).transpose(0, 2, 1, 3).reshape(1, H, w)
    h = e + att @ W["step.o_proj.weight"]
    y = rms(h, W["step.mlp_norm.weight"]) @ W["step.mlp_up.weight"]
    y = 0.5 * y * (1 + np.vectorize(math.erf)(y / math.sqrt(2)))
    h = h + y @ W["step.mlp_down.weight"]
    return rms(h, W["step.final_norm.weight"])


def check_numpy_forward(d, params):
    p = MP.resolve_params(**params)
    W = {**inits(os.path.join(d, "prefix.onnx")), **inits(os.path.join(d, "step.onnx"))}
    W = {k: v.astype(np.float64) for k, v in W.items()}
    obs, noise = inputs(d, 5)
    pol = PR.Policy(d)
    base = pol.step_feed(obs)
    K_p, V_p, mask = numpy_prefix(W, p, obs)
    assert np.array_equal(base["prefix_mask"], mask)
    assert np.allclose(base["past_keys"][0], K_p, atol=2e-5), np.abs(base["past_keys"][0] - K_p).max()
    assert np.allclose(base["past_values"][0], V_p, atol=2e-5)
    for t in (1.0, 0.7, 0.1):
        Z = pol.step.run([pol.inner], dict(base, x_t=noise, timestep=np.array([t], np.float32)))[0]
        Zn = numpy_step(W, p, K_p, V_p, mask, noise, t)
        err = np.abs(Z - Zn).max()
        assert err < 1e-4 * max(1.0, np.abs(Zn).max()), (t, err)


# ---------------------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------------------
def test_every_variant_loads_and_checks():
    dirs = [default(v) for v in MP.VARIANTS] + [default("gemm", "omitted"), default("matmul", "omitted")]
    dirs += [small(v) for v in MP.VARIANTS] + [small("split", SMALL2, 12, tag="s2")]
    for d in dirs:
        m = load_manifest(d)
        for f in ("prefix.onnx", "step.onnx"):
            path = os.path.join(d, f)
            if f == "prefix.onnx" and m["prefix"] is None:
                assert not os.path.exists(path)
                continue
            model = onnx.load(path)
            assert model.ir_version == 8
            assert [(o.domain, o.version) for o in model.opset_import] == [("", 17)]
            onnx.checker.check_model(model, full_check=True)
            PR.session(path)
        PR.Policy(d)


def test_manifest_contract_2():
    for v in MP.VARIANTS:
        for mode in ("named", "omitted"):
            d = default(v, mode) if v in ("gemm", "matmul") or mode == "named" else default(v)
            m = load_manifest(d)
            assert m["format"] == "failpatch-policy" and m["version"] == 1
            assert (m["horizon"], m["action_dim"], m["hidden_dim"], m["num_steps"], m["n_exec"]) == (50, 32, 1024, 10, 25)
            assert m["step"] == "step.onnx"
            assert m["prefix"] == (None if v == "noprefix" else "prefix.onnx")
            ordinary = v in ("gemm", "matmul")
            assert ("action_proj" in m) == (not ordinary)
            if ordinary and mode == "omitted":
                assert "hidden_output" not in m
            else:
                assert m["hidden_output"] == "action_hidden"
            assert m["observation"] == {"image_0": {"shape": [1, 3, 224, 224], "dtype": "f32"},
                                        "image_0_mask": {"shape": [1], "dtype": "bool"},
                                        "lang_tokens": {"shape": [1, 48], "dtype": "i64"},
                                        "lang_mask": {"shape": [1, 48], "dtype": "bool"}}
            q01, q99 = np.array(m["norm"]["q01"]), np.array(m["norm"]["q99"])
            assert len(q01) == len(q99) == 32 and np.all(q01 < q99)
            assert m["robot_action_dims"] == list(range(14))
    m = load_manifest(small("split"))
    assert m["robot_action_dims"] == list(range(6)) and len(m["norm"]["q01"]) == 6
    m = load_manifest(small("split", SMALL2, 12, tag="s2"))
    assert m["robot_action_dims"] == list(range(14)) and len(m["norm"]["q01"]) == 10


def test_graph_interfaces_and_op_patterns():
    d = default("split")
    pre, step = onnx.load(os.path.join(d, "prefix.onnx")), onnx.load(os.path.join(d, "step.onnx"))
    assert [i.name for i in pre.graph.input] == ["image_0", "image_0_mask", "lang_tokens", "lang_mask"]
    assert [o.name for o in pre.graph.output] == ["past_keys", "past_values", "prefix_mask"]
    assert [i.name for i in step.graph.input] == ["past_keys", "past_values", "prefix_mask", "x_t", "timestep"]
    assert [o.name for o in step.graph.output] == ["action_hidden"]
    s = PR.session(os.path.join(d, "prefix.onnx"))
    obs, _ = inputs(d)
    k, v, m = s.run(None, obs)
    assert k.shape == v.shape == (1, 1, 2, 244, 64) and m.shape == (1, 244) and m.dtype == np.bool_
    ops = {n.op_type for n in pre.graph.node}
    assert {"CumSum", "Cast", "Expand", "Gather", "Transpose", "Pow", "ReduceMean", "Sqrt", "Div",
            "Unsqueeze", "Max"} <= ops
    cs = [n for n in pre.graph.node if n.op_type == "CumSum"][0]
    consts = PR._constants(pre)
    assert consts[cs.input[1]].dtype == np.int32
    ops = {n.op_type for n in step.graph.node}
    assert {"Sin", "Cos", "Split", "Erf", "Where", "Equal", "Expand", "Softmax", "Squeeze"} <= ops
    consts = PR._constants(step)
    wh = [n for n in step.graph.node if n.op_type == "Where"][0]
    assert consts[wh.input[2]].dtype == np.float32 and float(consts[wh.input[2]]) == np.float32(-2.3819763e38)
    for n in list(pre.graph.node) + list(step.graph.node):
        if n.op_type == "ReduceMean":
            assert [a.name for a in n.attribute] == ["axes", "keepdims"]
        if n.op_type == "Split":
            assert len(n.input) == 2 and consts[n.input[1]].tolist() == [1024, 1024]
    size = os.path.getsize(os.path.join(d, "step.onnx"))
    assert 4e6 < size < 7e6, size


def test_weights_identical_across_variants():
    ref = {**inits(os.path.join(default("split"), "prefix.onnx")),
           **inits(os.path.join(default("split"), "step.onnx"))}
    for d in (default("gemm"), default("matmul"), default("noprefix"), default("gemm", "omitted")):
        got = inits(os.path.join(d, "step.onnx"))
        if os.path.exists(os.path.join(d, "prefix.onnx")):
            got.update(inits(os.path.join(d, "prefix.onnx")))
        for k, v in ref.items():
            assert np.array_equal(got[k], v), (d, k)
    w, _ = R.read_safetensors(os.path.join(default("split"), "action_proj.safetensors"))
    g = inits(os.path.join(default("gemm"), "step.onnx"))
    mm = inits(os.path.join(default("matmul"), "step.onnx"))
    assert np.array_equal(g["action_out_proj.weight"], w["action_proj.weight"])
    assert np.array_equal(mm["action_out_proj.weight_t"].T, w["action_proj.weight"])
    assert np.array_equal(g["action_out_proj.bias"], w["action_proj.bias"])
    # a different seed gives different weights
    o = inits(os.path.join(small("split", seed=99), "step.onnx"))
    s = inits(os.path.join(small("split"), "step.onnx"))
    assert not np.array_equal(o["step.q_proj.weight"], s["step.q_proj.weight"])


def test_split_step_matches_gemm_and_matmul_v_t():
    for mk in (lambda v: default(v), lambda v: small(v)):
        sd = mk("split")
        split = PR.Policy(sd)
        obs, noise = inputs(sd)
        base = split.step_feed(obs)
        for v in ("gemm", "matmul"):
            od = mk(v)
            ordinary = PR.session(os.path.join(od, "step.onnx"))
            for t in (1.0, 0.4):
                feed = dict(base, x_t=noise, timestep=np.array([t], np.float32))
                Z = split.step.run(["action_hidden"], feed)[0].astype(np.float64)[0]
                vz = Z @ split.W_v.T + split.b_v
                vt = ordinary.run(["v_t"], feed)[0][0]
                assert np.abs(vt - vz).max() < 1e-4 * max(1, np.abs(vz).max()), (v, np.abs(vt - vz).max())


def test_ordinary_export_lifting():
    split = PR.Policy(default("split"))
    for v in ("gemm", "matmul"):
        for mode in ("named", "omitted"):
            pol = PR.Policy(default(v, mode))
            assert pol.lifted
            assert np.array_equal(pol.W_v, split.W_v) and np.array_equal(pol.b_v, split.b_v)
            if mode == "named" or v == "matmul":
                assert pol.inner == "action_hidden", pol.inner
            else:
                assert pol.inner != "action_hidden"  # the Reshape [H,d] feeding the Gemm
    # Gemm alpha/beta/transB=0 are respected
    step = onnx.load(os.path.join(default("gemm"), "step.onnx"))
    gm = [n for n in step.graph.node if n.op_type == "Gemm"][0]
    consts = PR._constants(step)
    W = consts[gm.input[1]].astype(np.float64)
    for n in step.graph.initializer:
        if n.name == gm.input[1]:
            n.CopyFrom(numpy_helper.from_array(np.ascontiguousarray(W.T.astype(np.float32)), n.name))
    del gm.attribute[:]
    gm.attribute.extend([onnx.helper.make_attribute("transB", 0), onnx.helper.make_attribute("alpha", 2.0),
                         onnx.helper.make_attribute("beta", 0.5)])
    _, Wv, bv = PR.find_final_projection(step, 1024, 32)
    assert np.allclose(Wv, 2.0 * split.W_v) and np.allclose(bv, 0.5 * split.b_v)


def test_ordinary_exports_chunk_equals_split():
    obs, noise = inputs(default("split"))
    ref = PR.run_chunk(default("split"), obs, noise)
    for v in ("gemm", "matmul"):
        for mode in ("named", "omitted"):
            got = PR.run_chunk(default(v, mode), obs, noise)
            assert got["v_t_max_diff"] < 1e-4, got["v_t_max_diff"]
            assert np.allclose(got["actions"], ref["actions"], atol=1e-5), (v, mode)


def test_noprefix_equals_split():
    for sd, nd in ((default("split"), default("noprefix")), (small("split"), small("noprefix"))):
        obs, noise = inputs(sd)
        a = PR.run_chunk(sd, obs, noise)
        b = PR.run_chunk(nd, obs, noise)
        assert np.abs(a["actions_normalized"] - b["actions_normalized"]).max() < 1e-5
        assert np.array_equal(a["routes"], b["routes"])


def test_zero_down_reb_is_identity():
    for d, (dd, de, K, A) in ((default("split"), (1024, 64, 8, 32)), (small("split"), (64, 16, 3, 6))):
        obs, noise = inputs(d)
        t, meta = R.make_reb(dd, de, K, A, 5, force_route=1, zero_down=True)
        path = os.path.join(TMP, f"zero_down_{dd}.safetensors")
        R.write_safetensors(path, t, meta)
        base = PR.run_chunk(d, obs, noise)
        got = PR.run_chunk(d, obs, noise, path)
        assert got["routes"].tolist() == [1] * len(got["routes"])
        assert np.array_equal(got["actions"], base["actions"])
        assert np.array_equal(got["actions_normalized"], base["actions_normalized"])
        assert got["probs"].shape == (len(got["routes"]), K + 1)
        assert np.allclose(got["probs"].sum(axis=1), 1.0)
        assert "probs" not in base and base["routes"].tolist() == [0] * len(base["routes"])


def test_forced_null_equals_base_and_expert_changes_it():
    d = small("split")
    obs, noise = inputs(d)
    base = PR.run_chunk(d, obs, noise)
    for r, same in ((0, True), (2, False)):
        t, meta = R.make_reb(64, 16, 3, 6, 7, force_route=r)
        path = os.path.join(TMP, f"forced_{r}.safetensors")
        R.write_safetensors(path, t, meta)
        got = PR.run_chunk(d, obs, noise, path)
        assert set(got["routes"].tolist()) == {r}
        assert np.array_equal(got["actions"], base["actions"]) == same


def test_numpy_forward_matches_onnx():
    check_numpy_forward(small("split"), dict(SMALL1, variant="split", seed=11))
    check_numpy_forward(small("split", SMALL2, 12, tag="s2"), dict(SMALL2, variant="split", seed=12))


def test_flow_loop_and_unnormalisation():
    d = small("split", SMALL2, 12, tag="s2")
    m = load_manifest(d)
    obs, noise = inputs(d)
    res = PR.run_chunk(d, obs, noise)
    # the loop by hand, with the ONNX step and numpy projection
    pol = PR.Policy(d)
    base = pol.step_feed(obs)
    x = noise.astype(np.float64)
    for i in range(m["num_steps"]):
        Z = pol.step.run(["action_hidden"], dict(base, x_t=x.astype(np.float32),
                                                 timestep=np.array([1 - i / m["num_steps"]], np.float32)))[0]
        x = x + (-1.0 / m["num_steps"]) * (Z[0].astype(np.float64) @ pol.W_v.T + pol.b_v)
    assert np.array_equal(res["actions_normalized"], x[0])
    q01, q99 = np.array(m["norm"]["q01"]), np.array(m["norm"]["q99"])
    k = len(q01)
    assert k == 10 < m["action_dim"]
    want = x[0].copy()
    want[:, :k] = (want[:, :k] + 1) / 2 * (q99 - q01 + 1e-6) + q01
    assert np.array_equal(res["actions"], want[:, m["robot_action_dims"]])
    assert np.array_equal(res["actions"][:, k:], res["actions_normalized"][:, k:14])


def test_masked_tokens_do_not_matter():
    d = small("split", SMALL2, 12, tag="s2")
    obs, noise = inputs(d)
    m = obs["lang_mask"][0]
    assert m[0] and not m[-1]
    obs2 = dict(obs, lang_tokens=obs["lang_tokens"].copy())
    obs2["lang_tokens"][0, ~m] = (obs2["lang_tokens"][0, ~m] + 17) % 100
    a, b = PR.run_chunk(d, obs, noise), PR.run_chunk(d, obs2, noise)
    assert np.abs(a["actions"] - b["actions"]).max() < 1e-6
    obs3 = dict(obs, lang_tokens=obs["lang_tokens"].copy())
    obs3["lang_tokens"][0, 0] = (obs3["lang_tokens"][0, 0] + 17) % 100
    assert np.abs(PR.run_chunk(d, obs3, noise)["actions"] - a["actions"]).max() > 1e-4
    obs4 = dict(obs, image_0_mask=np.zeros(1, bool))
    assert np.abs(PR.run_chunk(d, obs4, noise)["actions"] - a["actions"]).max() > 1e-4


def test_observation_files_and_bool_safetensors():
    d = small("split")
    m = load_manifest(d)
    po, pn = os.path.join(TMP, "o.safetensors"), os.path.join(TMP, "n.safetensors")
    obs, noise = PR.make_inputs(d, 3, po, pn)
    assert obs["image_0"].dtype == np.float32 and -1 <= obs["image_0"].min() and obs["image_0"].max() <= 1
    assert obs["lang_tokens"].dtype == np.int64 and 0 <= obs["lang_tokens"].min() and obs["lang_tokens"].max() < 50
    assert obs["lang_mask"].tolist() == [[True, True, True, True, False]] and obs["image_0_mask"].tolist() == [True]
    assert R.read_dtypes(po) == {"image_0": "F32", "image_0_mask": "BOOL", "lang_tokens": "I64", "lang_mask": "BOOL"}
    back = PR.read_observation(po, m)
    for k in obs:
        assert back[k].dtype == obs[k].dtype and np.array_equal(back[k], obs[k])
    raw = open(po, "rb").read()
    n = int.from_bytes(raw[:8], "little")
    hdr = json.loads(raw[8:8 + n])
    assert n % 8 == 0
    assert hdr["lang_mask"]["data_offsets"][1] - hdr["lang_mask"]["data_offsets"][0] == 5
    for k, v in hdr.items():
        assert v["data_offsets"][0] % {"F32": 4, "I64": 8, "BOOL": 1}[v["dtype"]] == 0
    assert list(raw[8 + n + hdr["lang_mask"]["data_offsets"][0]:][:5]) == [1, 1, 1, 1, 0]
    assert R.read_safetensors(pn)[0]["noise"].shape == (1, 8, 6)
    # same dtypes as reb_reference's writer: byte-identical files
    t = {"a": ("F32", np.arange(3.0)), "b": ("I64", np.arange(2))}
    R.write_safetensors(os.path.join(TMP, "x1"), t)
    PR.write_safetensors_any(os.path.join(TMP, "x2"), t)
    assert open(os.path.join(TMP, "x1"), "rb").read() == open(os.path.join(TMP, "x2"), "rb").read()
    # dtype mismatch is refused
    bad = dict(obs, lang_mask=obs["lang_mask"].astype(np.int64))
    PR.write_safetensors_any(os.path.join(TMP, "bad"), {k: ({np.float32: "F32", np.int64: "I64", np.bool_: "BOOL"}[v.dtype.type], v) for k, v in bad.items()})
    try:
        PR.read_observation(os.path.join(TMP, "bad"), m)
        raise AssertionError("dtype mismatch accepted")
    except ValueError as e:
        assert "lang_mask" in str(e)


def test_cli_round_trip():
    d = small("split")
    py, ref = sys.executable, os.path.join(HERE, "policy_reference.py")
    po, pn, out = (os.path.join(TMP, f) for f in ("cli_o", "cli_n", "cli_out"))
    t, meta = R.make_reb(64, 16, 3, 6, 9, force_route=3)
    pr = os.path.join(TMP, "cli_reb")
    R.write_safetensors(pr, t, meta)
    subprocess.run([py, ref, "make-inputs", "--policy", d, "--seed", "4", "--out-obs", po, "--out-noise", pn], check=True, capture_output=True)
    subprocess.run([py, ref, "chunk", "--policy", d, "--obs", po, "--noise", pn, "--reb", pr, "--out", out], check=True, capture_output=True)
    got, meta = R.read_safetensors(out)
    assert R.read_dtypes(out) == {"actions": "F64", "actions_normalized": "F64", "routes": "I64",
                                  "probs": "F64", "noise": "F32"}
    obs, noise = inputs(d, 4)
    res = PR.run_chunk(d, obs, noise, pr)
    for k in ("actions", "actions_normalized", "routes", "probs"):
        assert np.array_equal(got[k], res[k]), k
    assert got["actions"].shape == (8, 6) and got["probs"].shape == (4, 4) and got["routes"].tolist() == [3] * 4
    mdir = os.path.join(TMP, "cli_policy")
    subprocess.run([py, os.path.join(HERE, "make_policy.py"), "--out", mdir, "--variant", "gemm",
                    "--hidden-output-mode", "omitted", "--horizon", "4", "--action-dim", "3", "--hidden-dim", "16",
                    "--width", "8", "--image", "16", "--patch", "8", "--lang", "3", "--mlp", "8", "--time", "8",
                    "--steps", "2", "--seed", "5"], check=True, capture_output=True)
    m = load_manifest(mdir)
    assert "hidden_output" not in m and "action_proj" not in m and m["num_steps"] == 2
    assert PR.Policy(mdir).lifted


def test_goldens():
    out = os.path.join(TMP, "goldens")
    idx, _ = PR.write_goldens(out)
    names = [c["name"] for c in idx]
    assert len(names) == len(set(names)) >= 12
    with open(os.path.join(out, "cases.json")) as f:
        assert json.load(f) == idx
    by = {c["name"]: c for c in idx}
    for c in idx:
        for k in ("policy", "obs", "noise", "expected"):
            assert os.path.exists(os.path.join(out, c[k])), (c["name"], k)
        assert c["reb"] is None or os.path.exists(os.path.join(out, c["reb"]))
    mixed = by["split_reb_mixed"]
    assert 0 in mixed["routes"] and any(r > 0 for r in mixed["routes"]) and mixed["min_route_margin"] >= 0.05
    assert set(by["split_reb_null"]["routes"]) == {0}
    exp = lambda n: R.read_safetensors(os.path.join(out, by[n]["expected"]))[0]
    assert np.array_equal(exp("split_reb_null")["actions"], exp("split_base")["actions"])
    assert np.abs(exp("split_reb_mixed")["actions"] - exp("split_base")["actions"]).max() > 1e-2
    for n in ("gemm_named_reb_mixed", "matmul_omitted_reb_mixed", "noprefix_reb_mixed"):
        assert by[n]["routes"] == mixed["routes"]
        assert np.allclose(exp(n)["actions"], exp("split_reb_mixed")["actions"], atol=1e-5), n
    # re-running one case through the CLI reproduces its expected file byte for byte
    c = by["small1_reb_mixed"]
    o = os.path.join(TMP, "golden_rerun")
    subprocess.run([sys.executable, os.path.join(HERE, "policy_reference.py"), "chunk",
                    "--policy", os.path.join(out, c["policy"]), "--obs", os.path.join(out, c["obs"]),
                    "--noise", os.path.join(out, c["noise"]), "--reb", os.path.join(out, c["reb"]),
                    "--out", o], check=True, capture_output=True)
    assert open(o, "rb").read() == open(os.path.join(out, c["expected"]), "rb").read()


def main():
    tests = [(k, v) for k, v in globals().items() if k.startswith("test_") and callable(v)]
    passed = failed = 0
    t0 = time.time()
    for name, fn in tests:
        t = time.time()
        try:
            fn()
            passed += 1
            print(f"ok   {name} ({time.time() - t:.1f} s)")
        except Exception:
            failed += 1
            print(f"FAIL {name}")
            traceback.print_exc()
    print(f"{passed} passed, {failed} failed ({time.time() - t0:.1f} s)")
    if not failed and not os.environ.get("KEEP_TMP"):
        shutil.rmtree(TMP, ignore_errors=True)
    else:
        print(f"generated files kept in {TMP}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
