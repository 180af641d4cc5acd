#!/usr/bin/env python3
"""Export the full-size pi0.5 (gemma_2b + gemma_300m + SigLIP So400m, random weights) and
run one chunk in onnxruntime: export time, load time, chunk time, peak RSS, and the error
against LeRobot's own sample_actions on the same inputs.

Not for CI (torch, lerobot, openpi's transformers files; measured peaks: build 18.2 GB RSS,
export 18.4 GB, ort 10.8 GB; ~27 GB disk with --keep-checkpoint, 13 GB without):

    python scripts/scale_lerobot_pi05.py --openpi-src OPENPI_CHECKOUT --work /tmp/scale

Each stage runs in its own process under a watchdog that kills it when the machine's
MemAvailable falls under --min-free-gb (the default 1.5), and reports its peak RSS:
  build:  random PI05Policy (3 cameras, H=50), weights streamed to model.safetensors,
          processors + tokenizer, LeRobot's reference chunk (sample_actions with fixed noise)
  export: `python -m failpatch.export lerobot ...`
  ort:    prefix.onnx / step.onnx in onnxruntime (the contract-2 Euler loop)
"""
import argparse
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO / "python"))
sys.path.insert(0, str(HERE))


def mem_available_gb():
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 2**20
    return float("nan")


def rss_gb(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return 0.0


def watched(cmd, min_free_gb, env=None):
    """Run cmd; kill it if MemAvailable < min_free_gb. -> (rc, seconds, peak RSS GB)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, start_new_session=True)
    peak, killed = 0.0, False
    while p.poll() is None:
        peak = max(peak, rss_gb(p.pid))
        if mem_available_gb() < min_free_gb:
            os.killpg(p.pid, signal.SIGKILL)
            killed = True
            p.wait()
            break
        time.sleep(0.5)
    secs = time.perf_counter() - t0
    if killed:
        print(f"!! killed {cmd[2:4]}: MemAvailable under {min_free_gb} GB "
              f"(peak RSS {peak:.1f} GB)")
        return -9, secs, peak
    return p.returncode, secs, peak


def save_streaming(path, tensors):
    """A safetensors file written tensor by tensor (no second copy of the weights)."""
    header, off = {}, 0
    names = sorted(tensors)
    for n in names:
        t = tensors[n]
        nb = t.numel() * t.element_size()
        header[n] = {"dtype": {"torch.float32": "F32", "torch.bfloat16": "BF16",
                               "torch.int64": "I64", "torch.bool": "BOOL"}[str(t.dtype)],
                     "shape": list(t.shape), "data_offsets": [off, off + nb]}
        off += nb
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((-len(h)) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for n in names:
            t = tensors[n].contiguous()
            f.write(t.reshape(-1).numpy().view(np.uint8))


def stage_build(a, work):
    import compare_lerobot_pi05 as C
    from failpatch.export.openpi_transformers import use_openpi_transformers
    use_openpi_transformers(a.openpi_src)
    import torch
    torch.set_grad_enabled(False)
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    ckpt = work / "checkpoint"
    ckpt.mkdir(parents=True, exist_ok=True)
    tok = work / "tokenizer.json"
    C.make_tokenizer(tok)
    cfg = PI05Config(
        input_features={**{k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224))
                           for k in C.CAMERAS},
                        "observation.state": PolicyFeature(type=FeatureType.STATE,
                                                           shape=(C.STATE_DIM,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION,
                                                 shape=(C.ACTION_DIM,))},
        chunk_size=a.chunk, n_action_steps=min(25, a.chunk), device="cpu", dtype="float32")
    t0 = time.perf_counter()
    policy = PI05Policy(cfg)
    n = sum(p.numel() for p in policy.parameters())
    print(f"build: PI05Policy {n / 1e9:.3f} B parameters in {time.perf_counter() - t0:.0f} s")
    C.randomize(policy, a.seed)
    policy.eval()
    cfg._save_pretrained(ckpt)
    sd = {k: v for k, v in policy.state_dict().items() if not k.endswith("lm_head.weight")}
    t0 = time.perf_counter()
    save_streaming(ckpt / "model.safetensors", sd)
    del sd
    print(f"build: model.safetensors {os.path.getsize(ckpt / 'model.safetensors') / 1e9:.1f} GB "
          f"in {time.perf_counter() - t0:.0f} s")
    rng = np.random.default_rng(a.seed + 1)
    stats = {k: {"q01": torch.tensor(-1 - rng.uniform(0, 1, d), dtype=torch.float32),
                 "q99": torch.tensor(1 + rng.uniform(0, 1, d), dtype=torch.float32)}
             for k, d in (("observation.state", C.STATE_DIM), ("action", C.ACTION_DIM))}
    pre, post = C.make_processors(cfg, stats, tok)
    pre.save_pretrained(str(ckpt))
    post.save_pretrained(str(ckpt))
    raw, frames = C.raw_observation(a.seed, 2)
    # The raw inputs as a robot gives them, for `failpatch run --image --state --task`.
    from PIL import Image
    for cam, fr in frames.items():
        Image.fromarray(fr.numpy(), "RGB").save(work / f"{cam}.png")
    (work / "raw.json").write_text(json.dumps({
        "cameras": list(frames), "task": raw["task"],
        "state": [float(v) for v in raw["observation.state"].numpy().astype(np.float32)]}))
    batch = pre(dict(raw))
    images, img_masks = policy._preprocess_images(batch)
    tokens = batch["observation.language.tokens"]
    lmask = batch["observation.language.attention_mask"]
    noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim,
                        generator=torch.Generator().manual_seed(a.seed + 3))
    torch.set_num_threads(os.cpu_count())
    t0 = time.perf_counter()
    ref = policy.model.sample_actions(images, img_masks, tokens, lmask, noise=noise.clone())
    print(f"build: LeRobot sample_actions (torch f32, {torch.get_num_threads()} threads) "
          f"{time.perf_counter() - t0:.1f} s")
    arrays = {"ref": ref[0].numpy(), "noise": noise.numpy(),
              "lang_tokens": tokens.numpy().astype(np.int64),
              "lang_mask": lmask.numpy().astype(np.bool_)}
    for i, (im, mk) in enumerate(zip(images, img_masks)):
        arrays[f"image_{i}"] = im.numpy()
        arrays[f"image_{i}_mask"] = mk.numpy().astype(np.bool_)
    np.savez(work / "reference.npz", **arrays)


def stage_ort(a, work):
    import onnxruntime as ort
    import compare_lerobot_pi05 as C
    out = work / "export"
    man = json.loads((out / "policy.json").read_text())
    ref = np.load(work / "reference.npz")
    inputs = {k: ref[k] for k in man["observation"]}
    so = ort.SessionOptions()
    so.intra_op_num_threads = os.cpu_count()
    if a.no_prepack:
        so.add_session_config_entry("session.disable_prepacking", "1")
    t0 = time.perf_counter()
    # run() loads both sessions, then one chunk
    _ = ort.InferenceSession(str(out / man["step"]), so, providers=["CPUExecutionProvider"])
    del _
    print(f"ort: step.onnx session {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    x, secs, _extra = C.run_ort(out, inputs, ref["noise"], man, threads=os.cpu_count(),
                                session_options=so)
    print(f"ort: sessions + chunk {time.perf_counter() - t0:.1f} s, chunk alone {secs:.1f} s")
    ea, er, en = C.err(x, ref["ref"])
    print(f"ort vs LeRobot (full size, normalised [H,A]): max abs {ea:.2e}, max rel {er:.2e}, "
          f"abs/max|ref| {en:.2e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--openpi-src", required=True)
    ap.add_argument("--work", default="/tmp/failpatch-scale-pi05")
    ap.add_argument("--chunk", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-free-gb", type=float, default=1.5)
    ap.add_argument("--no-prepack", action="store_true", help="ORT without weight prepacking")
    ap.add_argument("--keep-checkpoint", action="store_true",
                    help="keep checkpoint/model.safetensors (13.4 GB) after the export")
    ap.add_argument("--stage", choices=["all", "build", "export", "ort"], default="all")
    ap.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    if a.inner:
        {"build": stage_build, "ort": stage_ort}[a.stage](a, work)
        return 0
    stages = ["build", "export", "ort"] if a.stage == "all" else [a.stage]
    env = dict(os.environ, PYTHONPATH=str(REPO / "python"))
    print(f"MemAvailable {mem_available_gb():.1f} GB")
    for st in stages:
        if st == "export":
            cmd = [sys.executable, "-m", "failpatch.export", "lerobot", "--policy",
                   str(work / "checkpoint"), "--out", str(work / "export"), "--tokenizer",
                   str(work / "tokenizer.json"), "--openpi-src", a.openpi_src]
        else:
            cmd = [sys.executable, __file__, "--inner", "--stage", st, "--openpi-src",
                   a.openpi_src, "--work", str(work), "--chunk", str(a.chunk),
                   "--seed", str(a.seed)] + (["--no-prepack"] if a.no_prepack else [])
        rc, secs, peak = watched(cmd, a.min_free_gb, env)
        print(f"== stage {st}: rc {rc}, {secs:.0f} s, peak RSS {peak:.1f} GB")
        if rc != 0:
            return 1
        if st == "export":
            if not a.keep_checkpoint:  # the ort stage reads reference.npz, not the weights
                os.remove(work / "checkpoint" / "model.safetensors")
            for f in sorted(os.listdir(work / "export")):
                print(f"   {f}: {os.path.getsize(work / 'export' / f) / 1e9:.3f} GB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
