#!/usr/bin/env python3
"""Independent numpy reference for the FailPatch Residual Expert Bank (REB) patch.

Written from docs/method.md and docs/contracts/1-reb-weights.md only (no Rust code was
read). Depends on numpy and the standard library.

Math (all in float64, from the values exactly as stored in the weight file):
    h      = mean_t Z_t                                   (Z is [H, d])
    LN(h)  = (h - mean(h)) / sqrt(var(h) + eps) * w + b   (biased variance)
    logits = W_r LN(h) + b_r,  p = softmax(logits)        (K+1 routes, route 0 = Null)
    r      = argmax p, ties -> lowest index
    r == 0: Z' = Z
    r >= 1: dZ_t = W_down,r [SiLU(W_gate,r Z_t) * (W_up,r Z_t)],  Z'_t = Z_t + s dZ_t
    action = Z' W_v^T + b_v                               (when action_proj is present)

CLI:
    python reb_reference.py goldens --out DIR
    python reb_reference.py patch --reb R.safetensors --hidden IN.safetensors --out OUT.safetensors
"""
import argparse
import json
import os
import struct
import sys

import numpy as np

# ---------------------------------------------------------------------------------------
# safetensors, by hand
# ---------------------------------------------------------------------------------------
_ITEMSIZE = {"F32": 4, "F16": 2, "BF16": 2, "I64": 8, "F64": 8}


def f32_to_bf16_bits(x):
    """Round float32 values to bfloat16 (round-to-nearest-even); returns uint16 bit patterns."""
    u = np.ascontiguousarray(x, dtype="<f4").view("<u4").astype(np.uint64)
    rounded = ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16)
    nan = np.isnan(np.asarray(x, dtype=np.float32))
    # keep NaN a (quiet) NaN instead of letting rounding carry it into Inf
    rounded[nan] = ((u[nan] >> 16) | 0x40).astype(np.uint16)
    return rounded


def bf16_bits_to_f32(bits):
    return (np.asarray(bits, dtype=np.uint32) << 16).astype("<u4").view("<f4")


def encode(dtype, arr):
    """numpy array -> little-endian bytes in safetensors dtype `dtype`."""
    arr = np.asarray(arr)
    if dtype == "F32":
        return arr.astype("<f4").tobytes()
    if dtype == "F16":
        return arr.astype("<f2").tobytes()
    if dtype == "BF16":
        return f32_to_bf16_bits(arr.astype(np.float32)).astype("<u2").tobytes()
    if dtype == "I64":
        return arr.astype("<i8").tobytes()
    if dtype == "F64":
        return arr.astype("<f8").tobytes()
    raise ValueError(f"unsupported dtype {dtype}")


def decode(dtype, raw, shape):
    """bytes -> numpy array: float64 for float dtypes, int64 for I64."""
    if dtype == "F32":
        a = np.frombuffer(raw, "<f4").astype(np.float64)
    elif dtype == "F16":
        a = np.frombuffer(raw, "<f2").astype(np.float64)
    elif dtype == "BF16":
        a = bf16_bits_to_f32(np.frombuffer(raw, "<u2")).astype(np.float64)
    elif dtype == "I64":
        a = np.frombuffer(raw, "<i8").astype(np.int64)
    elif dtype == "F64":
        a = np.frombuffer(raw, "<f8").astype(np.float64)
    else:
        raise ValueError(f"unsupported dtype {dtype}")
    return a.reshape(shape)


def stored_values(dtype, arr):
    """The float64 values an array takes after a round trip through `dtype`."""
    arr = np.asarray(arr)
    return decode(dtype, encode(dtype, arr), arr.shape)


def write_safetensors(path, tensors, metadata=None):
    """tensors: {name: (dtype_str, ndarray)}; metadata: {str: str}."""
    header, blobs, offset = {}, [], 0
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    for name, (dtype, arr) in tensors.items():
        raw = encode(dtype, arr)
        header[name] = {"dtype": dtype, "shape": list(np.shape(arr)),
                        "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    hjson = json.dumps(header, separators=(",", ":")).encode()
    hjson += b" " * (-len(hjson) % 8)  # pad to 8-byte alignment, as the reference writer does
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(hjson)))
        f.write(hjson)
        for raw in blobs:
            f.write(raw)


def read_safetensors(path):
    """-> ({name: ndarray (float64 or int64)}, metadata dict), plus dtypes in `.dtypes`."""
    with open(path, "rb") as f:
        buf = f.read()
    if len(buf) < 8:
        raise ValueError(f"{path}: truncated (no header length)")
    (n,) = struct.unpack("<Q", buf[:8])
    if 8 + n > len(buf):
        raise ValueError(f"{path}: header length {n} exceeds file size")
    header = json.loads(buf[8:8 + n].decode())
    data = buf[8 + n:]
    meta = header.pop("__metadata__", None) or {}
    out = {}
    for name, info in header.items():
        b, e = info["data_offsets"]
        shape = tuple(info["shape"])
        if not (0 <= b <= e <= len(data)):
            raise ValueError(f"{path}: tensor {name} out of bounds")
        if e - b != int(np.prod(shape, dtype=np.int64)) * _ITEMSIZE[info["dtype"]]:
            raise ValueError(f"{path}: tensor {name} size does not match shape")
        out[name] = decode(info["dtype"], data[b:e], shape)
    return out, meta


def read_dtypes(path):
    """{name: dtype string} from a safetensors header."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n).decode())
    header.pop("__metadata__", None)
    return {k: v["dtype"] for k, v in header.items()}


# ---------------------------------------------------------------------------------------
# REB construction and the reference patch
# ---------------------------------------------------------------------------------------
def make_reb(d, d_e, K, A, seed, dtype="F32", force_route=None, zero_down=False,
             eps=1e-5, residual_scale=1.0):
    """Random REB in contract-1 layout. Returns ({name: (dtype, ndarray)}, metadata).

    force_route: None (natural routing), an int r (bias[r] += 30 so route r wins),
    "tie" (router weight 0, all biases equal -> route 0 wins) or "tie_experts"
    (weight 0, bias 0 except bias[2] = bias[3] = 5 -> route 2 wins).
    """
    rng = np.random.default_rng(seed)
    n = lambda *shape: rng.standard_normal(shape)
    t = {
        "router.norm.weight": 1.0 + 0.1 * n(d),
        "router.norm.bias": 0.1 * n(d),
        "router.proj.weight": n(K + 1, d) / np.sqrt(d),
        "router.proj.bias": 0.1 * n(K + 1),
    }
    for k in range(1, K + 1):
        t[f"experts.{k}.gate.weight"] = n(d_e, d) / np.sqrt(d)
        t[f"experts.{k}.up.weight"] = n(d_e, d) / np.sqrt(d)
        t[f"experts.{k}.down.weight"] = np.zeros((d, d_e)) if zero_down else n(d, d_e) / np.sqrt(d_e)
    if A is not None:
        t["action_proj.weight"] = n(A, d) / np.sqrt(d)
        t["action_proj.bias"] = 0.1 * n(A)
    if force_route == "tie":
        t["router.proj.weight"] = np.zeros((K + 1, d))
        t["router.proj.bias"] = np.full(K + 1, 0.25)
    elif force_route == "tie_experts":
        assert K >= 3
        t["router.proj.weight"] = np.zeros((K + 1, d))
        t["router.proj.bias"] = np.zeros(K + 1)
        t["router.proj.bias"][[2, 3]] = 5.0
    elif force_route is not None:
        assert 0 <= force_route <= K
        t["router.proj.bias"][force_route] += 30.0
    meta = {"format": "failpatch-reb", "version": "1",
            "layer_norm_eps": repr(float(eps)), "residual_scale": repr(float(residual_scale))}
    return {k: (dtype, v.astype(np.float32)) for k, v in t.items()}, meta


def silu(x):
    return x / (1.0 + np.exp(-x))


def bf16_round(x):
    """float32 -> the nearest bfloat16 (round to nearest even), as float64."""
    return bf16_bits_to_f32(f32_to_bf16_bits(np.asarray(x, dtype=np.float32))).astype(np.float64)


def quantize_rows_int8(x):
    """Symmetric int8 quantization of each row of float32 `x`: s = max|row| / 127,
    q = round_half_even(v * (127 / max|row|)) clipped to [-127, 127], all in float32 (an
    all-zero row has s = 0, q = 0). Returns (q as int64, s as float32)."""
    x = np.asarray(x, dtype=np.float32)
    mx = np.abs(x).max(axis=1)
    nonzero = mx > 0
    safe = np.where(nonzero, mx, np.float32(1.0)).astype(np.float32)
    inv = np.where(nonzero, np.float32(127.0) / safe, np.float32(0.0)).astype(np.float32)
    scale = np.where(nonzero, safe / np.float32(127.0), np.float32(0.0)).astype(np.float32)
    q = np.clip(np.rint(x * inv[:, None]), -127, 127).astype(np.int64)
    return q, scale


def int8_linear(xq, sx, wq, sw):
    """Exact integer sums (int64) of int8 operands, dequantized in float32 as
    acc * (s_x[row] * s_w[col])."""
    acc = xq @ wq.T
    return acc.astype(np.float32) * (sx[:, None] * sw[None, :])


def silu32(x):
    x = np.asarray(x, dtype=np.float32)
    return x / (np.float32(1.0) + np.exp(-x))


def reference_patch(w, meta, Z, max_patch_norm=None, precision="f32", force_route=None):
    """Reference patch in float64. w: decoded tensors {name: ndarray}; Z: [H,d] or [1,H,d].

    precision "bf16" emulates bf16 expert GEMMs as a bf16 kernel computes them: Z, the
    expert weights and the SwiGLU layer are rounded to bfloat16 (from their float32
    values) and the products summed exactly (float64 here, float32 in a kernel); the
    router, the residual add and action_proj stay full precision. force_route picks the
    route instead of the router's Top-1 (probs are still the router's).

    precision "int8" emulates int8 expert GEMMs from their definition: each weight row
    (output channel) and each row of Z quantized symmetrically to int8
    (`quantize_rows_int8`), exact integer sums, dequantized with s_x[row] * s_w[col] in
    float32; the SwiGLU layer SiLU(g) * u in float32, quantized per row the same way for
    the down projection, whose dequantized float32 output is dZ."""
    Z = np.asarray(Z, dtype=np.float64)
    Z = Z.reshape(Z.shape[-2], Z.shape[-1])
    eps = float(meta.get("layer_norm_eps", "1e-5"))
    s = float(meta.get("residual_scale", "1.0"))
    h = Z.mean(axis=0)
    mu = h.mean()
    var = ((h - mu) ** 2).mean()
    ln = (h - mu) / np.sqrt(var + eps) * w["router.norm.weight"] + w["router.norm.bias"]
    logits = w["router.proj.weight"] @ ln + w["router.proj.bias"]
    e = np.exp(logits - logits.max())
    probs = e / e.sum()
    route = int(np.argmax(probs))  # np.argmax returns the first (lowest) index on ties
    if force_route is not None:
        route = int(force_route)
    Zp = Z.copy()
    if route >= 1:
        gate = w[f"experts.{route}.gate.weight"]
        up = w[f"experts.{route}.up.weight"]
        down = w[f"experts.{route}.down.weight"]
        if precision == "int8":
            zq, sz = quantize_rows_int8(Z)
            gq, sg = quantize_rows_int8(gate)
            uq, su = quantize_rows_int8(up)
            dq, sd = quantize_rows_int8(down)
            g = int8_linear(zq, sz, gq, sg)
            u = int8_linear(zq, sz, uq, su)
            hq, sh = quantize_rows_int8(silu32(g) * u)
            dZ = int8_linear(hq, sh, dq, sd).astype(np.float64)
        elif precision == "bf16":
            Zb = bf16_round(Z)
            g = Zb @ bf16_round(gate).T
            u = Zb @ bf16_round(up).T
            # the kernel forms the SwiGLU layer in float32, then rounds it to bf16
            hidden = bf16_round((silu(g) * u).astype(np.float32))
            dZ = hidden @ bf16_round(down).T
        else:
            g = Z @ gate.T
            u = Z @ up.T
            dZ = (silu(g) * u) @ down.T
        if max_patch_norm is not None:
            norms = np.linalg.norm(dZ, axis=1, keepdims=True)
            scale = np.minimum(1.0, max_patch_norm / np.maximum(norms, 1e-300))
            dZ = dZ * scale
        Zp = Z + s * dZ
    action = None
    if "action_proj.weight" in w:
        action = Zp @ w["action_proj.weight"].T + w["action_proj.bias"]
    return {"route": route, "probs": probs, "logits": logits,
            "patched_hidden": Zp, "action": action}


def expected_tensors(res):
    out = {"route": ("I64", np.array([res["route"]], dtype=np.int64)),
           "probs": ("F64", res["probs"]),
           "patched_hidden": ("F64", res["patched_hidden"])}
    if res["action"] is not None:
        out["action"] = ("F64", res["action"])
    return out


# ---------------------------------------------------------------------------------------
# Golden cases
# ---------------------------------------------------------------------------------------
# name, (d, d_e, K, A, H), dtype, options
SHAPES = {"s16": (16, 8, 1, 4, 3), "s64": (64, 48, 8, 32, 50), "s96": (96, 40, 15, 7, 5),
          "s32": (32, 24, 3, None, 1), "t32": (32, 24, 3, 4, 4)}
CASES = [
    ("s16_f32_natural", "s16", "F32", {}),
    ("s16_bf16_natural", "s16", "BF16", {}),
    ("s16_f16_natural", "s16", "F16", {}),
    ("s16_f32_route1", "s16", "F32", {"force_route": 1}),
    ("s16_f32_hidden3d", "s16", "F32", {"force_route": 1, "hidden3d": True}),
    ("s64_f32_natural", "s64", "F32", {}),
    ("s16_f32_null", "s16", "F32", {"force_route": 0}),
    ("s64_bf16_route5", "s64", "BF16", {"force_route": 5}),
    ("s64_f16_route8", "s64", "F16", {"force_route": 8}),
    ("s64_bf16_null", "s64", "BF16", {"force_route": 0}),
    ("s64_f32_route3_maxnorm", "s64", "F32", {"force_route": 3, "max_patch_norm": "clamp"}),
    ("s96_f32_route15", "s96", "F32", {"force_route": 15}),
    ("s96_bf16_natural", "s96", "BF16", {}),
    ("s32_f32_natural_noaction", "s32", "F32", {}),
    ("s32_f16_route2_noaction", "s32", "F16", {"force_route": 2}),
    ("s32_bf16_route3_noaction", "s32", "BF16", {"force_route": 3}),
    ("t32_f32_tie_null", "t32", "F32", {"force_route": "tie"}),
    ("t32_bf16_tie_experts", "t32", "BF16", {"force_route": "tie_experts"}),
    ("t32_f32_route1_scale05", "t32", "F32", {"force_route": 1, "residual_scale": 0.5}),
    ("t32_f32_route2_eps1e-3", "t32", "F32", {"force_route": 2, "eps": 1e-3}),
    ("t32_f32_natural_eps1e-3", "t32", "F32", {"eps": 1e-3}),
    ("t32_f32_route3_zero_down", "t32", "F32", {"force_route": 3, "zero_down": True}),
    ("t32_f16_hidden3d_route3", "t32", "F16", {"force_route": 3, "hidden3d": True}),
    ("t32_f32_route2_maxnorm_scale05", "t32", "F32",
     {"force_route": 2, "max_patch_norm": "clamp", "residual_scale": 0.5}),
]
MIN_MARGIN = 0.05  # natural cases: top-2 logit gap, so f32 runtimes agree on the route


def make_case(name, shape, dtype, opts, seed):
    d, d_e, K, A, H = SHAPES[shape]
    opts = dict(opts)
    hidden3d = opts.pop("hidden3d", False)
    mpn = opts.pop("max_patch_norm", None)
    rng = np.random.default_rng(seed + 1_000_003)
    Z = rng.standard_normal((H, d)).astype(np.float32)  # f32-representable inputs
    tensors, meta = make_reb(d, d_e, K, A, seed, dtype, **opts)
    w = {k: stored_values(dt, v) for k, (dt, v) in tensors.items()}
    if mpn == "clamp":
        free = reference_patch(w, meta, Z)
        norms = np.linalg.norm((free["patched_hidden"] - Z) / float(meta["residual_scale"]), axis=1)
        mpn = float(np.float32(0.5 * np.median(norms)))  # clamps about half the rows or more
    res = reference_patch(w, meta, Z, max_patch_norm=mpn)
    top2 = np.sort(res["logits"])[-2:]
    return tensors, meta, Z, res, mpn, (d, d_e, K, A, H), hidden3d, top2[1] - top2[0]


def write_goldens(out):
    os.makedirs(out, exist_ok=True)
    index = []
    for i, (name, shape, dtype, opts) in enumerate(CASES):
        seed = 1000 * i + 7
        while True:
            tensors, meta, Z, res, mpn, (d, d_e, K, A, H), hidden3d, margin = \
                make_case(name, shape, dtype, opts, seed)
            if "force_route" in opts or margin > MIN_MARGIN:
                break
            seed += 1
        fr = opts.get("force_route")
        want = {None: None, "tie": 0, "tie_experts": 2}.get(fr, fr) if not isinstance(fr, int) else fr
        assert want is None or res["route"] == want, (name, res["route"], want)
        files = {k: f"{name}.{k}.safetensors" for k in ("reb", "hidden", "expected")}
        write_safetensors(os.path.join(out, files["reb"]), tensors, meta)
        zin = Z.reshape(1, H, d) if hidden3d else Z
        write_safetensors(os.path.join(out, files["hidden"]), {"action_hidden": ("F32", zin)})
        write_safetensors(os.path.join(out, files["expected"]), expected_tensors(res),
                          {"source": "tests/reference/reb_reference.py"})
        index.append({"name": name, "reb": files["reb"], "hidden": files["hidden"],
                      "expected": files["expected"], "dtype": dtype, "H": H, "d": d,
                      "d_e": d_e, "K": K, "A": A, "route": res["route"],
                      "max_patch_norm": mpn, "hidden_shape": list(zin.shape),
                      "layer_norm_eps": float(meta["layer_norm_eps"]),
                      "residual_scale": float(meta["residual_scale"]),
                      "seed": seed})
    with open(os.path.join(out, "cases.json"), "w") as f:
        json.dump(index, f, indent=1)
    return index


def patch_files(reb, hidden, out, max_patch_norm=None, precision="f32", force_route=None):
    w, meta = read_safetensors(reb)
    hz, _ = read_safetensors(hidden)
    res = reference_patch(w, meta, hz["action_hidden"], max_patch_norm=max_patch_norm,
                          precision=precision, force_route=force_route)
    write_safetensors(out, expected_tensors(res), {"source": "tests/reference/reb_reference.py"})
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("goldens", help="write the golden case set")
    g.add_argument("--out", required=True)
    p = sub.add_parser("patch", help="reference patch of arbitrary files (F64 outputs)")
    p.add_argument("--reb", required=True)
    p.add_argument("--hidden", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--max-patch-norm", type=float, default=None)
    p.add_argument("--precision", choices=["f32", "bf16", "int8"], default="f32",
                   help="bf16: emulate bf16 expert GEMMs (bf16 operands, exact sums); "
                        "int8: int8 GEMMs (per-channel / per-row scales, exact integer sums)")
    p.add_argument("--route", type=int, default=None, help="force this route")
    a = ap.parse_args(argv)
    if a.cmd == "goldens":
        idx = write_goldens(a.out)
        print(f"wrote {len(idx)} cases to {a.out}")
    else:
        res = patch_files(a.reb, a.hidden, a.out, a.max_patch_norm, a.precision, a.route)
        print(f"route {res['route']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
