#!/usr/bin/env python3
"""Self-checks for reb_reference.py. Run: python tests/reference/test_reference.py"""
if not __debug__:
    raise SystemExit("these checks are asserts: run without -O / PYTHONOPTIMIZE")

import contextlib
import io
import json
import os
import struct
import sys
import tempfile
import traceback

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import reb_reference as R  # noqa: E402

TMP = tempfile.mkdtemp(prefix="reb_ref_test_")


def decoded(tensors):
    return {k: R.stored_values(dt, v) for k, (dt, v) in tensors.items()}


def test_safetensors_round_trip_all_dtypes():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((3, 5)).astype(np.float32)
    t = {"f32": ("F32", x), "f16": ("F16", x), "bf16": ("BF16", x), "f64": ("F64", x.astype(np.float64) / 3),
         "i64": ("I64", np.array([-3, 0, 2**40], dtype=np.int64)), "scalar_row": ("F32", np.zeros((1,)))}
    p = os.path.join(TMP, "rt.safetensors")
    R.write_safetensors(p, t, {"format": "failpatch-reb", "version": "1"})
    got, meta = R.read_safetensors(p)
    assert meta == {"format": "failpatch-reb", "version": "1"}
    assert np.array_equal(got["f32"], x.astype(np.float64))
    assert np.array_equal(got["f16"], x.astype(np.float16).astype(np.float64))
    assert np.all(np.abs(got["bf16"] - x) <= np.abs(x) * 2.0**-8)
    assert np.array_equal(got["f64"], x.astype(np.float64) / 3)
    assert got["i64"].dtype == np.int64 and list(got["i64"]) == [-3, 0, 2**40]
    assert R.read_dtypes(p)["bf16"] == "BF16"
    # layout: u64 LE header length, header padded to 8 bytes, data after it
    raw = open(p, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    assert n % 8 == 0 and json.loads(raw[8:8 + n])["f32"]["shape"] == [3, 5]
    assert len(raw) == 8 + n + sum(R.encode(dt, a).__len__() for dt, a in t.values())


def test_bf16_rounding():
    bits = lambda v: int(R.f32_to_bf16_bits(np.array([v], dtype=np.float32))[0])
    f32bits = lambda u: np.array([u], dtype="<u4").view("<f4")[0]
    assert bits(1.0) == 0x3F80
    assert bits(-2.0) == 0xC000
    assert bits(f32bits(0x3F808000)) == 0x3F80  # exact half, even below -> stays
    assert bits(f32bits(0x3F818000)) == 0x3F82  # exact half, odd below -> rounds up to even
    assert bits(f32bits(0x3F808001)) == 0x3F81  # just above half -> up
    assert bits(f32bits(0x3F807FFF)) == 0x3F80  # just below half -> down
    assert bits(f32bits(0x7F7FFFFF)) == 0x7F80  # f32 max rounds to +Inf
    assert bits(np.inf) == 0x7F80 and bits(-np.inf) == 0xFF80
    assert np.isnan(R.bf16_bits_to_f32(np.array([bits(np.nan)], dtype=np.uint16))[0])
    assert R.bf16_bits_to_f32(np.array([0x3F80], dtype=np.uint16))[0] == 1.0


def test_int8_quantization():
    x = np.array([[0, 0, 0], [127, 2.5, -3.5], [1, -0.5, 0.25]], dtype=np.float32)
    q, s = R.quantize_rows_int8(x)
    assert q.tolist() == [[0, 0, 0], [127, 2, -4], [127, -64, 32]]  # ties to even
    assert s.tolist() == [0.0, 1.0, np.float32(1 / 127)]
    # int8 patch: closer to f32 than 5 %, and the emulation differs from f32 math.
    tensors, meta = R.make_reb(64, 48, 2, 8, seed=3, force_route=1)
    w = decoded(tensors)
    Z = np.random.default_rng(2).standard_normal((50, 64)).astype(np.float32)
    f32 = R.reference_patch(w, meta, Z)
    i8 = R.reference_patch(w, meta, Z, precision="int8")
    dz = f32["patched_hidden"] - Z
    err = np.linalg.norm(i8["patched_hidden"] - f32["patched_hidden"]) / np.linalg.norm(dz)
    assert 1e-4 < err < 5e-2, err


def test_forced_routes_win():
    Z = np.random.default_rng(1).standard_normal((6, 32)).astype(np.float32)
    for dtype in ("F32", "BF16", "F16"):
        for r in range(0, 6):
            t, meta = R.make_reb(32, 16, 5, 4, seed=r, dtype=dtype, force_route=r)
            res = R.reference_patch(decoded(t), meta, Z)
            assert res["route"] == r, (dtype, r, res["route"])
            assert abs(res["probs"].sum() - 1) < 1e-12 and res["probs"][r] > 0.99


def test_tie_rules():
    Z = np.random.default_rng(2).standard_normal((4, 32)).astype(np.float32)
    t, meta = R.make_reb(32, 16, 4, 4, seed=3, force_route="tie")
    res = R.reference_patch(decoded(t), meta, Z)
    assert res["route"] == 0 and np.all(res["probs"] == res["probs"][0])
    assert np.array_equal(res["patched_hidden"], Z.astype(np.float64))
    t, meta = R.make_reb(32, 16, 4, 4, seed=3, dtype="BF16", force_route="tie_experts")
    res = R.reference_patch(decoded(t), meta, Z)
    assert res["route"] == 2 and res["probs"][2] == res["probs"][3]


def test_zero_down_identity():
    Z = np.random.default_rng(4).standard_normal((5, 24)).astype(np.float32)
    t, meta = R.make_reb(24, 12, 3, 6, seed=5, force_route=2, zero_down=True)
    w = decoded(t)
    res = R.reference_patch(w, meta, Z)
    assert res["route"] == 2
    assert np.array_equal(res["patched_hidden"], Z.astype(np.float64))
    assert np.allclose(res["action"], Z @ w["action_proj.weight"].T + w["action_proj.bias"])


def test_expert_math_by_hand():
    Z = np.random.default_rng(6).standard_normal((3, 8)).astype(np.float32)
    t, meta = R.make_reb(8, 4, 2, None, seed=7, force_route=1, residual_scale=0.5)
    w = decoded(t)
    res = R.reference_patch(w, meta, Z)
    assert res["action"] is None
    for i in range(3):
        z = Z[i].astype(np.float64)
        g, u = w["experts.1.gate.weight"] @ z, w["experts.1.up.weight"] @ z
        dz = w["experts.1.down.weight"] @ (g / (1 + np.exp(-g)) * u)
        assert np.allclose(res["patched_hidden"][i], z + 0.5 * dz, rtol=1e-13, atol=1e-13)
    # [1,H,d] input gives the same result
    res3 = R.reference_patch(w, meta, Z.reshape(1, 3, 8))
    assert np.array_equal(res3["patched_hidden"], res["patched_hidden"])


def test_max_patch_norm_clamps():
    Z = np.random.default_rng(8).standard_normal((10, 32)).astype(np.float32)
    t, meta = R.make_reb(32, 24, 3, 4, seed=9, force_route=3)
    w = decoded(t)
    free = R.reference_patch(w, meta, Z)
    n_free = np.linalg.norm(free["patched_hidden"] - Z, axis=1)
    limit = float(np.median(n_free))
    res = R.reference_patch(w, meta, Z, max_patch_norm=limit)
    n = np.linalg.norm(res["patched_hidden"] - Z, axis=1)
    assert np.all(n <= limit * (1 + 1e-9))
    clamped = n_free > limit
    assert clamped.any() and (~clamped).any()
    assert np.allclose(n[clamped], limit)
    assert np.array_equal(res["patched_hidden"][~clamped], free["patched_hidden"][~clamped])
    # direction is preserved
    d0, d1 = free["patched_hidden"] - Z, res["patched_hidden"] - Z
    assert np.allclose(d1[clamped], d0[clamped] * (limit / n_free[clamped])[:, None])


def test_goldens_and_patch_cli():
    out = os.path.join(TMP, "gold")
    idx = R.write_goldens(out)
    total = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out))
    assert total < 3_000_000, total
    assert {c["dtype"] for c in idx} == {"F32", "BF16", "F16"}
    routes = {c["route"] for c in idx}
    assert 0 in routes and len(routes) >= 6
    for c in idx:
        o = os.path.join(TMP, c["name"] + ".out.safetensors")
        with contextlib.redirect_stdout(io.StringIO()):
            R.main(["patch", "--reb", os.path.join(out, c["reb"]), "--hidden", os.path.join(out, c["hidden"]),
                    "--out", o] + ([] if c["max_patch_norm"] is None else ["--max-patch-norm", str(c["max_patch_norm"])]))
        got, _ = R.read_safetensors(o)
        exp, _ = R.read_safetensors(os.path.join(out, c["expected"]))
        assert set(got) == set(exp) and int(exp["route"][0]) == c["route"]
        for k in exp:
            assert np.array_equal(got[k], exp[k]), (c["name"], k)
        assert set(R.read_dtypes(os.path.join(out, c["reb"])).values()) == {c["dtype"]}
        assert exp["patched_hidden"].shape == (c["H"], c["d"])
        if c["A"] is not None:
            assert exp["action"].shape == (c["H"], c["A"])


def main():
    tests = [(k, v) for k, v in globals().items() if k.startswith("test_") and callable(v)]
    passed = failed = 0
    for name, fn in tests:
        try:
            fn()
            passed += 1
            print(f"ok   {name}")
        except Exception:
            failed += 1
            print(f"FAIL {name}")
            traceback.print_exc()
    print(f"{passed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
