#!/usr/bin/env python3
"""The peer a user would reach for on the CPU in bf16: PyTorch (oneDNN, AMX where the CPU
has it) running one REB expert step at the paper's shapes (H 50, d 1024, d_e 704),
one thread, timed in the same run as `failpatch bench --scenario patch-expert-bf16`.

    python benches/torch_peer/torch_bf16_peer.py --failpatch target/release/failpatch [--iters 2000]

Optional: it needs torch (not part of the test command's venv; `pip install torch`). Both
rows are one expert route: SwiGLU (gate, up, down) in bf16 weights and activations with
f32 accumulation, plus the residual add; failpatch's row also includes its router and W_v
(the full patch), so the comparison favours torch slightly.
"""
import argparse
import json
import subprocess
import sys
import tempfile
import time

try:
    import torch
except ImportError:  # optional peer: say so loudly, never pretend
    print("SKIPPED: torch is not importable (pip install torch)")
    sys.exit(0)


def summary(samples_us):
    s = sorted(samples_us)
    at = lambda q: s[min(len(s), max(1, int(-(-len(s) * q // 1)))) - 1]
    return {"n": len(s), "p50_us": at(0.5), "p99_us": at(0.99), "p999_us": at(0.999), "max_us": s[-1]}


def torch_expert_step(iters, warmup, h=50, d=1024, d_e=704, seed=0):
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    gate = torch.nn.Linear(d, d_e, bias=False).to(torch.bfloat16)
    up = torch.nn.Linear(d, d_e, bias=False).to(torch.bfloat16)
    down = torch.nn.Linear(d_e, d, bias=False).to(torch.bfloat16)
    z = torch.randn(h, d)
    samples = []
    with torch.inference_mode():
        for i in range(warmup + iters):
            t0 = time.perf_counter_ns()
            zb = z.to(torch.bfloat16)
            dz = down(torch.nn.functional.silu(gate(zb)) * up(zb))
            out = z + dz.float()
            t1 = time.perf_counter_ns()
            if i >= warmup:
                samples.append((t1 - t0) / 1e3)
    assert out.shape == (h, d)
    return summary(samples)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--failpatch", required=True, help="the failpatch binary")
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--json", help="write both rows here")
    a = ap.parse_args()
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        subprocess.run([a.failpatch, "bench", "--scenario", "patch-expert-bf16", "--iters",
                        str(a.iters), "--warmup", str(a.warmup), "--json", f.name],
                       check=True, stdout=subprocess.DEVNULL)
        ours = json.load(open(f.name))
    mine = next(r for r in ours["results"] if r.get("scenario") == "patch-expert-bf16")
    peer = torch_expert_step(a.iters, a.warmup)
    rows = [("failpatch bf16 (patch-expert-bf16, full patch)", mine),
            (f"torch {torch.__version__} bf16 expert step, 1 thread", peer)]
    for name, r in rows:
        print(f"{name:<48} p50 {r['p50_us']:8.1f} us  p99 {r['p99_us']:8.1f} us  "
              f"p99.9 {r['p999_us']:8.1f} us  max {r['max_us']:8.1f} us  (n = {r['n']})")
    print(f"torch p50 / failpatch p50: {peer['p50_us'] / mine['p50_us']:.2f}x "
          f"(bf16 kernel {ours['machine'].get('patch_bf16_kernel')})")
    if a.json:
        json.dump({"failpatch": mine, "torch": dict(peer, version=torch.__version__)},
                  open(a.json, "w"), indent=2)


if __name__ == "__main__":
    main()
