#!/usr/bin/env python3
"""Independent float64 numpy reference for the FailPatch training objective
(Preserve - Redirect - Trust), used by trainer/tests/loss_reference.rs.

Written from the paper's equations as issue 16 and docs/method.md ("Training") state them,
docs/contracts/1-reb-weights.md and the conventions stated in the `//!` module doc of
trainer/src/loss.rs only (no function body of the trainer was read). Depends on numpy and
the standard library.

Model (float64, from the values exactly as stored in the f32 files):
    h        = mean_t Z_t                                       (Z is [H, d])
    LN(h)    = (h - mean h) / sqrt(var h + eps) * g + beta      (biased variance, eps from file)
    logits   = W_r LN(h) + b_r,  p = softmax(logits)            (K+1 routes, 0 = Null; never masked)
    dh_k,t   = s * W_down,k [SiLU(W_gate,k Z_t) * (W_up,k Z_t)]  (s = residual_scale), dh_0 = 0
    r2_k     = mean_t ||dh_k,t||^2
    c_k      = mean_t (Z_t + dh_k,t)                            (patched chunk representation)
    log p    = ln(max(p, 1e-6))

Terms (batch means over the chunks of each branch), the paper's equations:
    demo:     l_k = mean_t ||W_v (Z_t + dh_k,t) + b_v - u_t||^2, k = 0..K (l_0: frozen output)
              w_k = exp(-l_k/T_d) / sum_{j=1..K} exp(-l_j/T_d), k = 1..K (Null never enters w)
              L_expert = sum_{k=1..K} w_k l_k
              q_0 = 1[min_{k>=1} l_k >= l_0]  (forced to 0 during warm-up), q_k = (1 - q_0) w_k
              CE = -sum_{k=0..K} q_k log p_k; class = argmax q (ties -> lowest index)
              L_router_demo = (1/B) sum_b B/(C n_class(b)) CE_b
    preserve: -log p_0 + sum_{k>=1} p_k r2_k                    (at every step)
    redirect: d(x, s) = || x/||x|| - s ||;  gain_k = d(h,s) - d(c_k,s)
              a_k = gain_k - lambda_u r2_k (k >= 1)
              q = onehot(Null) if max_k a_k <= m else [0, softmax(a / T)]   (at every step)
              L_R = -sum_k q_k log p_k + lambda_r sum_{k>=1} q_k [m_r - gain_k]_+
    trust:    L_T = sum_{k>=1} q_k r2_k
    total:    L_expert + lambda_rd L_rd + lambda_P L_P + lambda_R L_R + lambda_T L_T

Schedule of the paper's run (for the cases given by a step): 30k steps, warm-up (no Null in
the demo target) for steps 0..4999, T_d linear from 1.0 at step 0 to 0.2 at the last step.

CLI:
    python trainer_loss_reference.py fixture --out DIR
        writes DIR/reb.safetensors (contract 1, with action_proj), DIR/batch.safetensors
        (demo_hidden, demo_target, plus_hidden, minus_hidden, minus_prototypes) and
        DIR/expected.json (the cases, their terms and their branch counts).
    python trainer_loss_reference.py losses --dir DIR [--demo-null-target 0|1]
        [--demo-temperature T | --step N] [--weights JSON]
        prints the terms and branches of one case, recomputed from the files.
"""
import argparse
import json
import os
import struct
import sys

import numpy as np

PROB_FLOOR = 1e-6

DEFAULT_WEIGHTS = {
    "lambda_rd": 1.0,
    "lambda_p": 0.2,
    "lambda_r": 0.2,
    "lambda_t": 0.05,
    "lambda_u": 0.01,
    "temperature": 0.2,
    "null_margin": 0.1,
    "lambda_margin": 0.01,
    "gain_margin": 0.1,
}

# Non-default weights: a larger gain margin (more active hinges), a stronger size penalty
# and a softer Redirect target.
CUSTOM_WEIGHTS = {
    "lambda_rd": 0.7,
    "lambda_p": 0.3,
    "lambda_r": 0.5,
    "lambda_t": 0.2,
    "lambda_u": 0.05,
    "temperature": 0.5,
    "null_margin": 0.05,
    "lambda_margin": 0.3,
    "gain_margin": 0.2,
}

# The paper's run: 30k steps, the first 5k without Null in the demo router target, T_d
# annealed 1.0 -> 0.2 (linearly, reaching 0.2 at the last step).
PAPER_STEPS = 30_000
PAPER_WARMUP = 5_000
PAPER_TD = (1.0, 0.2)


def paper_schedule(step):
    """-> (T_d, whether the demo router target may be Null) at 0-based `step`."""
    start, end = PAPER_TD
    td = start + (end - start) * step / (PAPER_STEPS - 1)
    return td, step >= PAPER_WARMUP


# (name, weights, demo temperature T_d, Null allowed in the demo target, step or None)
CASES = [
    ("default_after_warmup", DEFAULT_WEIGHTS, 1.0, True, None),
    ("default_warmup", DEFAULT_WEIGHTS, 1.0, False, None),
    ("custom_after_warmup", CUSTOM_WEIGHTS, 0.2, True, None),
    ("custom_warmup", CUSTOM_WEIGHTS, 0.5, False, None),
] + [(f"paper_step_{n}", DEFAULT_WEIGHTS, *paper_schedule(n), n)
     for n in (0, PAPER_WARMUP - 1, PAPER_WARMUP, PAPER_STEPS - 1)]

# Shapes of the fixture.
D, DE, K, A, H = 8, 6, 3, 3, 4
LN_EPS = 1e-3  # deliberately not the default, to check it is read from the file
RESIDUAL_SCALE = 0.75  # likewise
SEED = 20240611

# Robustness margins: a fixture whose branch decisions are closer than this to a threshold
# would be fragile against the f32 arithmetic of the Rust side, so it is rejected.
DECISION_GAP = 1e-3


# ---------------------------------------------------------------- safetensors (F32 only)
def write_safetensors(path, tensors, metadata=None):
    """tensors: {name: ndarray}, stored as little-endian F32; metadata: {str: str}."""
    header, blobs, offset = {}, [], 0
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    for name, arr in tensors.items():
        raw = np.ascontiguousarray(arr, dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(np.shape(arr)),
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


def read_safetensors(path):
    """-> ({name: float64 ndarray}, metadata). F32 only."""
    with open(path, "rb") as f:
        buf = f.read()
    (n,) = struct.unpack("<Q", buf[:8])
    header = json.loads(buf[8:8 + n].decode())
    data = buf[8 + n:]
    meta = header.pop("__metadata__", None) or {}
    out = {}
    for name, info in header.items():
        if info["dtype"] != "F32":
            raise ValueError(f"{path}: {name}: only F32 is supported here")
        b, e = info["data_offsets"]
        out[name] = np.frombuffer(data[b:e], dtype="<f4").astype(np.float64).reshape(info["shape"])
    return out, meta


def f32(x):
    """Round to the f32 values that will be stored (kept as float64)."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


# ---------------------------------------------------------------- the model
class Reb:
    def __init__(self, tensors, meta):
        self.ln_w = tensors["router.norm.weight"]
        self.ln_b = tensors["router.norm.bias"]
        self.w_r = tensors["router.proj.weight"]
        self.b_r = tensors["router.proj.bias"]
        self.k = self.w_r.shape[0] - 1
        self.gate = [tensors[f"experts.{k}.gate.weight"] for k in range(1, self.k + 1)]
        self.up = [tensors[f"experts.{k}.up.weight"] for k in range(1, self.k + 1)]
        self.down = [tensors[f"experts.{k}.down.weight"] for k in range(1, self.k + 1)]
        self.w_v = tensors["action_proj.weight"]
        self.b_v = tensors["action_proj.bias"]
        self.eps = float(meta.get("layer_norm_eps", "1e-5"))
        self.scale = float(meta.get("residual_scale", "1.0"))

    def probs(self, z):
        """z [B, H, d] -> p [B, K+1] (softmax over every route, Null included)."""
        h = z.mean(axis=1)
        mu = h.mean(axis=1, keepdims=True)
        var = ((h - mu) ** 2).mean(axis=1, keepdims=True)
        n = (h - mu) / np.sqrt(var + self.eps) * self.ln_w + self.ln_b
        logits = n @ self.w_r.T + self.b_r
        x = np.exp(logits - logits.max(axis=1, keepdims=True))
        return x / x.sum(axis=1, keepdims=True)

    def residuals(self, z):
        """z [B, H, d] -> dh [K+1, B, H, d] with dh[0] = 0."""
        out = [np.zeros_like(z)]
        for g, u, dn in zip(self.gate, self.up, self.down):
            a = z @ g.T
            silu = a / (1.0 + np.exp(-a))
            out.append(self.scale * ((silu * (z @ u.T)) @ dn.T))
        return np.stack(out)

    def project(self, x):
        return x @ self.w_v.T + self.b_v


def logp(p):
    return np.log(np.maximum(p, PROB_FLOOR))


def softmax(x):
    e = np.exp(x - x.max())
    return e / e.sum()


def first_argmax(v):
    best, arg = -np.inf, 0
    for i, x in enumerate(v):
        if x > best:
            best, arg = x, i
    return arg


def unit_dist(x, s):
    return float(np.linalg.norm(x / np.linalg.norm(x) - s))


# ---------------------------------------------------------------- the terms
def demo_terms(reb, z, u, td, demo_null_target):
    """The paper's demo branch: expert weights over k = 1..K, router target with q_0."""
    bsz = z.shape[0]
    p = reb.probs(z)
    dh = reb.residuals(z)                                      # [K+1, B, H, d], dh[0] = 0
    v = reb.project(z[None] + dh)                              # [K+1, B, H, A]
    l_all = np.mean(np.sum((v - u[None]) ** 2, axis=3), axis=2).T  # [B, K+1]
    l0, l = l_all[:, 0], l_all[:, 1:]                          # frozen output, experts
    e = np.exp(-(l - l.min(axis=1, keepdims=True)) / td)
    w = e / e.sum(axis=1, keepdims=True)                       # [B, K], sums to 1 over experts
    l_expert = np.sum(w * l, axis=1)
    q0 = (l.min(axis=1) >= l0).astype(np.float64)
    if not demo_null_target:
        q0[:] = 0.0
    q = np.concatenate([q0[:, None], (1.0 - q0)[:, None] * w], axis=1)  # [B, K+1]
    ce = -np.sum(q * logp(p), axis=1)
    classes = [first_argmax(row) for row in q]
    counts = {c: classes.count(c) for c in set(classes)}
    balance = np.array([bsz / (len(counts) * counts[c]) for c in classes])
    router = float(np.sum(balance * ce) / bsz)
    # Robustness of the decisions against the f32 arithmetic of the Rust side.
    for b in range(bsz):
        gap = float(l[b].min() - l0[b])
        assert abs(gap) > DECISION_GAP, f"demo chunk {b}: min l_k - l_0 = {gap} too close"
        srt = np.sort(q[b])[::-1]
        assert srt[0] - srt[1] > 1e-5, f"demo chunk {b}: target argmax tie {srt}"
    branches = {
        "demo_null_targets": int(q0.sum()),
        "demo_w_targets": int(bsz - q0.sum()),
        "demo_classes": len(counts),
        "demo_class_counts": {str(c): n for c, n in sorted(counts.items())},
    }
    return float(np.mean(l_expert)), router, branches


def preserve_term(reb, z):
    p = reb.probs(z)
    dh = reb.residuals(z)
    r2 = np.mean(np.sum(dh ** 2, axis=3), axis=2).T  # [B, K+1]
    per = np.sum(p[:, 1:] * r2[:, 1:], axis=1) - logp(p[:, 0])
    clamped = int(np.sum(p[:, 0] < PROB_FLOOR))
    return float(np.mean(per)), {"plus_p0_clamped": clamped}


def redirect_trust_terms(reb, z, protos, weights):
    bsz = z.shape[0]
    p = reb.probs(z)
    dh = reb.residuals(z)
    r2 = np.mean(np.sum(dh ** 2, axis=3), axis=2).T  # [B, K+1]
    m, t = weights["null_margin"], weights["temperature"]
    lam_u, lam_r, m_r = weights["lambda_u"], weights["lambda_margin"], weights["gain_margin"]
    redirect, trust = [], []
    q_null = q_soft = active = inactive = 0
    for b in range(bsz):
        h = z[b].mean(axis=0)
        s = protos[b]
        d_h = unit_dist(h, s)
        gain = np.array([d_h - unit_dist((z[b] + dh[k, b]).mean(axis=0), s)
                         for k in range(1, reb.k + 1)])
        a = gain - lam_u * r2[b, 1:]
        q = np.zeros(reb.k + 1)
        assert abs(a.max() - m) > DECISION_GAP, f"minus chunk {b}: max a = {a.max()} ~ m"
        if a.max() <= m:
            q[0] = 1.0
            q_null += 1
        else:
            q[1:] = softmax(a / t)
            q_soft += 1
            for k in range(reb.k):
                assert abs(m_r - gain[k]) > DECISION_GAP, f"minus chunk {b}: hinge {k + 1} ~ 0"
                if q[k + 1] > 1e-3:
                    if m_r - gain[k] > 0:
                        active += 1
                    else:
                        inactive += 1
        hinge = np.maximum(m_r - gain, 0.0)
        redirect.append(float(-np.sum(q * logp(p[b])) + lam_r * np.sum(q[1:] * hinge)))
        trust.append(float(np.sum(q[1:] * r2[b, 1:])))
    branches = {"minus_q_null": q_null, "minus_q_softmax": q_soft,
                "minus_hinge_active": active, "minus_hinge_inactive": inactive}
    return float(np.mean(redirect)), float(np.mean(trust)), branches


def all_terms(reb, batch, weights, td, demo_null_target):
    expert, router, b1 = demo_terms(reb, batch["demo_hidden"], batch["demo_target"], td,
                                    demo_null_target)
    preserve, b2 = preserve_term(reb, batch["plus_hidden"])
    redirect, trust, b3 = redirect_trust_terms(reb, batch["minus_hidden"],
                                               batch["minus_prototypes"], weights)
    total = (expert + weights["lambda_rd"] * router + weights["lambda_p"] * preserve
             + weights["lambda_r"] * redirect + weights["lambda_t"] * trust)
    terms = {"expert": expert, "router_demo": router, "preserve": preserve,
             "redirect": redirect, "trust": trust, "total": total}
    return terms, {**b1, **b2, **b3}


# ---------------------------------------------------------------- the fixture
def make_fixture(out):
    rng = np.random.default_rng(SEED)
    # A zero-mean unit direction that drives route 3 (used for the p_0 clamp chunk); every
    # other chunk is made orthogonal to it so its router logits stay moderate.
    dirn = rng.standard_normal(D)
    dirn -= dirn.mean()
    dirn /= np.linalg.norm(dirn)

    w_r = 0.4 * rng.standard_normal((K + 1, D))
    w_r[3] += 7.0 * dirn
    reb_t = {
        "router.norm.weight": f32(1.0 + 0.1 * rng.standard_normal(D)),
        "router.norm.bias": f32(0.1 * rng.standard_normal(D)),
        "router.proj.weight": f32(w_r),
        "router.proj.bias": f32(np.array([0.5, 0.0, -0.2, 0.1])),
    }
    for k in range(1, K + 1):
        reb_t[f"experts.{k}.gate.weight"] = f32(rng.standard_normal((DE, D)) / np.sqrt(D))
        reb_t[f"experts.{k}.up.weight"] = f32(rng.standard_normal((DE, D)) / np.sqrt(D))
        reb_t[f"experts.{k}.down.weight"] = f32(0.6 * rng.standard_normal((D, DE)) / np.sqrt(DE))
    reb_t["action_proj.weight"] = f32(rng.standard_normal((A, D)) / np.sqrt(D))
    reb_t["action_proj.bias"] = f32(0.1 * rng.standard_normal(A))
    meta = {"format": "failpatch-reb", "version": "1", "layer_norm_eps": repr(LN_EPS),
            "residual_scale": repr(RESIDUAL_SCALE)}
    reb = Reb(reb_t, meta)

    def chunk(n):
        z = rng.standard_normal((n, H, D))
        return z - np.einsum("bhd,d->bh", z, dirn)[..., None] * dirn

    # Demo: 2 chunks whose target is the frozen output (l_0 ~ 0 beats every expert: Null
    # target) and 4 whose target is the output patched by expert 1, 1, 2, 3 (w target,
    # classes 1, 1, 2, 3).
    demo_z = f32(1.5 * chunk(6))
    dh = reb.residuals(demo_z)
    demo_u = np.empty((6, H, A))
    for b, j in enumerate([0, 0, 1, 1, 2, 3]):
        demo_u[b] = reb.project(demo_z[b] + dh[j, b]) + 0.02 * rng.standard_normal((H, A))
    demo_u = f32(demo_u)

    # H+: 3 ordinary chunks and one aligned with `dirn`, where p_0 < 1e-6 (log clamp).
    plus_z = chunk(4)
    noise = rng.standard_normal((H, D))
    plus_z[3] = 3.0 * dirn + 0.5 * (noise - noise.mean(axis=0))
    plus_z = f32(plus_z)

    # H-: prototypes at the normalised h (d(h,s) = 0: every gain <= 0, q = Null), near it,
    # and at the normalised patched chunk of expert 1, 2, 3 or between two (q = softmax).
    minus_z = f32(chunk(6))
    dh = reb.residuals(minus_z)
    protos = np.empty((6, D))

    def unit(x):
        return x / np.linalg.norm(x)

    for b in range(6):
        h = minus_z[b].mean(axis=0)
        c = [unit((minus_z[b] + dh[k, b]).mean(axis=0)) for k in range(K + 1)]
        protos[b] = [unit(h), unit(h) + 0.03 * unit(rng.standard_normal(D)), c[1], c[2], c[3],
                     unit(unit(h) + 2.0 * (c[1] - unit(h)))][b]
    protos = f32(protos)

    os.makedirs(out, exist_ok=True)
    write_safetensors(os.path.join(out, "reb.safetensors"), reb_t, meta)
    write_safetensors(os.path.join(out, "batch.safetensors"), {
        "demo_hidden": demo_z, "demo_target": demo_u, "plus_hidden": plus_z,
        "minus_hidden": minus_z, "minus_prototypes": protos})
    cases = []
    for name, weights, td, demo_null_target, step in CASES:
        terms, branches = compute(out, weights, td, demo_null_target)
        case = {"name": name, "weights": weights, "demo_temperature": td,
                "demo_null_target": demo_null_target, "terms": terms, "branches": branches}
        if step is not None:
            case["step"] = step
        cases.append(case)
    with open(os.path.join(out, "expected.json"), "w") as f:
        json.dump({"cases": cases}, f, indent=1)
    return cases


def compute(directory, weights, td, demo_null_target):
    reb = Reb(*read_safetensors(os.path.join(directory, "reb.safetensors")))
    batch, _ = read_safetensors(os.path.join(directory, "batch.safetensors"))
    return all_terms(reb, batch, weights, td, demo_null_target)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    fx = sub.add_parser("fixture")
    fx.add_argument("--out", required=True)
    ls = sub.add_parser("losses")
    ls.add_argument("--dir", required=True)
    ls.add_argument("--demo-null-target", type=int, default=1)
    ls.add_argument("--demo-temperature", type=float, default=1.0)
    ls.add_argument("--step", type=int, default=None,
                    help="take T_d and the warm-up from the paper's schedule at this step")
    ls.add_argument("--weights", default=None, help="JSON object overriding the defaults")
    args = ap.parse_args(argv)
    if args.cmd == "fixture":
        cases = make_fixture(args.out)
        json.dump([{c["name"]: c["branches"]} for c in cases], sys.stdout, indent=1)
        print()
    else:
        weights = dict(DEFAULT_WEIGHTS)
        if args.weights:
            weights.update(json.loads(args.weights))
        td, demo_null_target = args.demo_temperature, bool(args.demo_null_target)
        if args.step is not None:
            td, demo_null_target = paper_schedule(args.step)
        terms, branches = compute(args.dir, weights, td, demo_null_target)
        json.dump({"terms": terms, "branches": branches}, sys.stdout, indent=1)
        print()


if __name__ == "__main__":
    main()
