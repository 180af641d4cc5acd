#!/usr/bin/env python3
"""ONNX Runtime peer for the REB Top-1 patch (same math as tests/reference/reb_reference.py).

Builds opset-17 ONNX graphs of the patch for pi0.5 shapes (H=50, d=1024, d_e=704, K=8,
A=32, f32, random weights as initializers), checks them against the numpy reference, then
times them with onnxruntime on the CPU (sequential execution, graph optimisations ALL).

Variants:
  top1        router -> ArgMax -> Gather of the chosen expert's stacked weights
              ([K,1024,704] ...) -> one expert on every row -> residual -> W_v.
              (ORT's Gather copies the chosen expert, about 8.6 MB, on every run.)
  dense       router, all K experts batched ([K,50,704] ...), chosen dZ picked by Gather.
  null        router + W_v only (the cost of the Null route).
  expert-only one expert's weights as plain initializers, no router, no gather: the pure
              expert math + W_v that a Top-1 runtime executes -- the fair "same math" peer.

Route 0 (Null) is handled in top1/dense by multiplying dZ by (r > 0) and gathering expert
max(r-1, 0), so the graphs are exact for every route. For timing, the router bias is forced
so an expert route (3) wins, i.e. the patched path is what is measured.

Run: .venv/bin/python benches/ort_peer/reb_ort_bench.py [--iters 2000] [--json out.json]
"""
import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "reference"))
import reb_reference as R  # noqa: E402

H, D, DE, K, A = 50, 1024, 704, 8, 32
FLOAT = TensorProto.FLOAT
TIMED_ROUTE = 3


def _init(name, arr):
    return numpy_helper.from_array(np.array(arr, order="C"), name)  # (ascontiguousarray would make 0-d arrays 1-d)


def build(variant, w, eps):
    """ONNX model for `variant` from f32 REB weights w (PyTorch [out,in] layout)."""
    f32 = lambda a: np.asarray(a, dtype=np.float32)
    nodes, inits = [], [
        _init("Wv_t", f32(w["action_proj.weight"]).T),
        _init("bv", f32(w["action_proj.bias"])),
    ]
    outputs = [helper.make_tensor_value_info("v", FLOAT, [H, A])]
    N = helper.make_node

    if variant != "expert-only":  # router
        inits += [_init("ln_w", f32(w["router.norm.weight"])), _init("ln_b", f32(w["router.norm.bias"])),
                  _init("Wr_t", f32(w["router.proj.weight"]).T), _init("br", f32(w["router.proj.bias"]))]
        nodes += [
            N("ReduceMean", ["Z"], ["h"], axes=[0], keepdims=1),                 # [1,d]
            N("LayerNormalization", ["h", "ln_w", "ln_b"], ["ln"], axis=-1, epsilon=eps),
            N("MatMul", ["ln", "Wr_t"], ["lg0"]), N("Add", ["lg0", "br"], ["logits"]),
            N("Softmax", ["logits"], ["probs2"], axis=-1),
            N("Reshape", ["probs2", "shape_kp1"], ["probs"]),                    # [K+1]
            N("ArgMax", ["probs"], ["r1"], axis=0, keepdims=1),                  # first max wins
            N("Reshape", ["r1", "shape_scalar"], ["r"]),                          # int64 scalar
        ]
        inits += [_init("shape_kp1", np.array([K + 1], np.int64)), _init("shape_scalar", np.array([], np.int64))]
        outputs += [helper.make_tensor_value_info("probs", FLOAT, [K + 1]),
                    helper.make_tensor_value_info("r", TensorProto.INT64, [])]
        if variant in ("top1", "dense"):
            # idx = max(r-1, 0); on = float(r > 0) * s: exact for the Null route too
            s = float(w.get("_residual_scale", 1.0))
            inits += [_init("one_i", np.array(1, np.int64)), _init("zero_i", np.array(0, np.int64)),
                      _init("s", np.array(s, np.float32))]
            nodes += [N("Sub", ["r", "one_i"], ["rm1"]), N("Max", ["rm1", "zero_i"], ["idx"]),
                      N("Greater", ["r", "zero_i"], ["isexp"]), N("Cast", ["isexp"], ["on0"], to=FLOAT),
                      N("Mul", ["on0", "s"], ["on"])]

    stack = lambda part: np.stack([f32(w[f"experts.{k}.{part}.weight"]).T for k in range(1, K + 1)])
    if variant == "top1":
        inits += [_init("Wg_s", stack("gate")), _init("Wu_s", stack("up")), _init("Wd_s", stack("down"))]
        nodes += [N("Gather", ["Wg_s", "idx"], ["Wg"], axis=0), N("Gather", ["Wu_s", "idx"], ["Wu"], axis=0),
                  N("Gather", ["Wd_s", "idx"], ["Wd"], axis=0)]
    elif variant == "expert-only":
        e = TIMED_ROUTE
        inits += [_init("Wg", f32(w[f"experts.{e}.gate.weight"]).T), _init("Wu", f32(w[f"experts.{e}.up.weight"]).T),
                  _init("Wd", f32(w[f"experts.{e}.down.weight"]).T)]
    if variant in ("top1", "expert-only"):
        nodes += [N("MatMul", ["Z", "Wg"], ["g"]), N("MatMul", ["Z", "Wu"], ["u"]),
                  N("Sigmoid", ["g"], ["sg"]), N("Mul", ["g", "sg"], ["silu"]), N("Mul", ["silu", "u"], ["a"]),
                  N("MatMul", ["a", "Wd"], ["dZ0"])]
        nodes += ([N("Mul", ["dZ0", "on"], ["dZ"])] if variant == "top1" else [N("Identity", ["dZ0"], ["dZ"])])
    elif variant == "dense":
        inits += [_init("Wg_s", stack("gate")), _init("Wu_s", stack("up")), _init("Wd_s", stack("down"))]
        nodes += [N("MatMul", ["Z", "Wg_s"], ["g"]), N("MatMul", ["Z", "Wu_s"], ["u"]),    # [K,H,d_e]
                  N("Sigmoid", ["g"], ["sg"]), N("Mul", ["g", "sg"], ["silu"]), N("Mul", ["silu", "u"], ["a"]),
                  N("MatMul", ["a", "Wd_s"], ["dZall"]),                                     # [K,H,d]
                  N("Gather", ["dZall", "idx"], ["dZ0"], axis=0), N("Mul", ["dZ0", "on"], ["dZ"])]
    if variant == "null":
        nodes += [N("Identity", ["Z"], ["Zp"])]
    else:
        nodes += [N("Add", ["Z", "dZ"], ["Zp"])]
    nodes += [N("MatMul", ["Zp", "Wv_t"], ["v0"]), N("Add", ["v0", "bv"], ["v"])]
    outputs += [helper.make_tensor_value_info("Zp", FLOAT, [H, D])]
    graph = helper.make_graph(nodes, f"reb_{variant}", [helper.make_tensor_value_info("Z", FLOAT, [H, D])],
                              outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="reb_ort_bench")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def session(model, threads):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def rel_err(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - b)) / max(np.max(np.abs(b)), 1e-30))


def check(variant, sess, wd, meta, Z):
    """Compare ORT outputs with the float64 numpy reference; returns max relative error."""
    ref = R.reference_patch(wd, meta, Z)
    if variant == "expert-only":  # no router: it always applies expert TIMED_ROUTE
        wd2 = dict(wd)
        wd2["router.proj.bias"] = np.zeros(K + 1)
        wd2["router.proj.bias"][TIMED_ROUTE] = 1e6
        ref = R.reference_patch(wd2, meta, Z)
    elif variant == "null":
        ref = dict(ref, patched_hidden=Z.astype(np.float64),
                   action=Z.astype(np.float64) @ wd["action_proj.weight"].T + wd["action_proj.bias"])
    out = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"Z": Z})))
    errs = {"v": rel_err(out["v"], ref["action"]), "Zp": rel_err(out["Zp"], ref["patched_hidden"])}
    if "probs" in out:
        errs["probs"] = rel_err(out["probs"], ref["probs"])
        assert int(out["r"]) == ref["route"], (variant, int(out["r"]), ref["route"])
    assert max(errs.values()) < 1e-4, (variant, errs)
    return ref["route"], errs


def time_it(sess, Z, warmup, iters):
    feed = {"Z": Z}
    for _ in range(warmup):
        sess.run(["v"], feed)
    t = np.empty(iters)
    for i in range(iters):
        t0 = time.perf_counter_ns()
        sess.run(["v"], feed)
        t[i] = time.perf_counter_ns() - t0
    t /= 1000.0
    return {"p50_us": float(np.percentile(t, 50)), "p99_us": float(np.percentile(t, 99)),
            "p99.9_us": float(np.percentile(t, 99.9)), "max_us": float(t.max()),
            "mean_us": float(t.mean()), "iters": iters, "warmup": warmup}


def main():
    ap = argparse.ArgumentParser(description="ONNX Runtime peer benchmark of the REB Top-1 patch")
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--threads", default="1,0", help="intra_op_num_threads values (0 = all cores)")
    ap.add_argument("--variants", default="top1,dense,null,expert-only")
    ap.add_argument("--json", default=None)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    eps = 1e-5
    tensors, meta = R.make_reb(D, DE, K, A, a.seed, "F32", force_route=TIMED_ROUTE, eps=eps)
    w = {k: v for k, (_, v) in tensors.items()}
    wd = {k: R.stored_values(dt, v) for k, (dt, v) in tensors.items()}
    Z = np.random.default_rng(a.seed + 1).standard_normal((H, D)).astype(np.float32)
    # also verify the gathered graphs on other routes (Null included) with other weights
    others = []
    for fr in (None, 0):  # natural routing, and the Null route forced
        t, m = R.make_reb(D, DE, K, A, a.seed + 7, "F32", force_route=fr, eps=eps)
        others.append(({k: v for k, (_, v) in t.items()}, {k: R.stored_values(dt, v) for k, (dt, v) in t.items()}, m))

    variants = a.variants.split(",")
    results = {"shape": {"H": H, "d": D, "d_e": DE, "K": K, "A": A}, "onnxruntime": ort.__version__,
               "numpy": np.__version__, "cpu": platform.processor() or platform.machine(),
               "cpu_count": os.cpu_count(), "timed_route": TIMED_ROUTE, "variants": {}}
    rows = []
    for v in variants:
        model = build(v, w, eps)
        s1 = session(model, 1)
        route, errs = check(v, s1, wd, meta, Z)
        entry = {"check_route": route, "check_rel_err": errs}
        if v in ("top1", "dense"):
            for ow, owd, om in others:
                s_nat = session(build(v, ow, eps), 1)
                for zs in range(3):
                    Zn = np.random.default_rng(100 + zs).standard_normal((H, D)).astype(np.float32)
                    rn, _ = check(v, s_nat, owd, om, Zn)
                    entry.setdefault("natural_routes_checked", []).append(rn)
                del s_nat
        print(f"[check] {v:12s} route={route} rel_err={errs}"
              + (f" other routes checked {entry['natural_routes_checked']}" if "natural_routes_checked" in entry else ""), flush=True)
        for th in [int(x) for x in a.threads.split(",")]:
            sess = s1 if th == 1 else session(model, th)
            r = time_it(sess, Z, a.warmup, a.iters)
            entry[f"threads={th}"] = r
            rows.append((v, th, r))
            print(f"[time]  {v:12s} threads={th}: p50 {r['p50_us']:.1f} us  p99 {r['p99_us']:.1f}  "
                  f"p99.9 {r['p99.9_us']:.1f}  max {r['max_us']:.1f}", flush=True)
        results["variants"][v] = entry

    print(f"\nORT {ort.__version__} CPU, H={H} d={D} d_e={DE} K={K} A={A}, f32, "
          f"{a.iters} iters after {a.warmup} warm-up, {os.cpu_count()} logical CPUs")
    print(f"{'variant':12s} {'threads':>7s} {'p50 us':>10s} {'p99 us':>10s} {'p99.9 us':>10s} {'max us':>10s}")
    for v, th, r in rows:
        print(f"{v:12s} {('all' if th == 0 else th):>7} {r['p50_us']:10.1f} {r['p99_us']:10.1f} "
              f"{r['p99.9_us']:10.1f} {r['max_us']:10.1f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
