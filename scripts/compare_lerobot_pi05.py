#!/usr/bin/env python3
"""Check `failpatch-export lerobot` against LeRobot's own pi0.5 on a tiny random model.

Not for CI (needs torch, lerobot 0.4.x, transformers 4.53.2, onnx, onnxruntime, tokenizers,
safetensors, and openpi's transformers_replace files):

    python scripts/compare_lerobot_pi05.py --openpi-src OPENPI_CHECKOUT --work /tmp/cmp \
        [--failpatch target/ci/failpatch] [--arch tiny|full] [--seed 0]

1. Builds a random PI05Policy (tiny Gemma/SigLIP sizes via architecture_override, every
   weight redrawn so that no gate or adaRMS modulation is zero), saves it with
   save_pretrained, plus pre/post-processors with made-up quantile statistics and a small
   word-level tokenizer.json (wrapped in PreTrainedTokenizerFast for LeRobot's
   TokenizerProcessorStep).
2. Exports it with the real CLI (`python -m failpatch.export lerobot ...`).
3. Runs LeRobot's preprocessor on a raw observation (two cameras, one at another size,
   one camera missing, a state, a task), then PI05Pytorch.sample_actions(..., noise) and
   PI05Policy.predict_action_chunk + the postprocessor.
4. Runs prefix.onnx / step.onnx in onnxruntime with the contract-2 Euler loop on the same
   preprocessed tensors and noise, and (with --failpatch) `failpatch run --obs` on the
   export with --backend tract and ort, and `failpatch run --image --state --task` from the
   raw uint8 frames (PNG), the state in robot units and the task string, whose unnormalised
   actions are compared with LeRobot's postprocessor output.
5. Rebuilds the graph inputs from the raw observation with only policy.json's
   `preprocess` recipe (numpy + tokenizers) and checks they equal LeRobot's.
Prints max abs / max relative error (elementwise with |ref| floored at 1e-3, and max abs over
max |ref|) of the normalised chunk [H, A] (and of the
unnormalised robot actions) and exits non-zero above --tol.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO / "python"))

from failpatch.export import manifest as M  # noqa: E402
from failpatch.export.openpi_transformers import use_openpi_transformers  # noqa: E402

TINY = {
    "variants": {
        "gemma_2b": {"width": 64, "depth": 2, "mlp_dim": 128, "num_heads": 2,
                     "num_kv_heads": 1, "head_dim": 32},
        "gemma_300m": {"width": 48, "depth": 2, "mlp_dim": 96, "num_heads": 2,
                       "num_kv_heads": 1, "head_dim": 32},
    },
    "vision": {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1,
               "num_attention_heads": 2, "patch_size": 32},
    "vocab_size": 512,
}
CAMERAS = ["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
           "observation.images.right_wrist_0_rgb"]
STATE_DIM, ACTION_DIM = 8, 7
TASK = "pick up the red_cube\n"


def make_tokenizer(path):
    """A word-level tokenizer.json whose vocabulary covers the pi0.5 prompt, with a BOS
    post-processor as PaliGemma's."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    words = ["<pad>", "<bos>", "<eos>", "<unk>", "Task", "State", "Action", ":", ",", ";",
             "pick", "up", "the", "red", "cube", "place", "it"] + [str(i) for i in range(256)]
    vocab = {w: i for i, w in enumerate(words)}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A",
                                                       special_tokens=[("<bos>", 1)])
    tok.save(str(path))
    return len(words)


def randomize(model, seed):
    """Redraw every parameter: linear-ish weights ~ N(0, 1/fan_in), 1-D ~ 0.1 N(0,1)."""
    import torch
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.ndim >= 2:
                fan_in = int(np.prod(p.shape[1:]))
                p.copy_(torch.randn(p.shape, generator=g) / np.sqrt(fan_in))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))


def build_checkpoint(ckpt, tok_path, arch, seed, chunk, n_steps):
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from failpatch.export.lerobot_pi05 import architecture_override

    cfg = PI05Config(
        input_features={**{k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224))
                           for k in CAMERAS},
                        "observation.state": PolicyFeature(type=FeatureType.STATE,
                                                           shape=(STATE_DIM,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
        chunk_size=chunk, n_action_steps=min(5, chunk), num_inference_steps=n_steps,
        device="cpu", dtype="float32")
    with architecture_override(arch):
        policy = PI05Policy(cfg)
    randomize(policy, seed)
    policy.eval()
    policy.save_pretrained(str(ckpt))

    rng = np.random.default_rng(seed + 1)
    def q(dim, zero_at=None):
        q01 = -1.0 - rng.uniform(0, 1, dim)
        q99 = 1.0 + rng.uniform(0, 1, dim)
        if zero_at is not None:
            q99[zero_at] = q01[zero_at]  # exercises the d == 0 -> eps branch
        return q01.astype(np.float32), q99.astype(np.float32)
    sq01, sq99 = q(STATE_DIM)
    aq01, aq99 = q(ACTION_DIM, zero_at=ACTION_DIM - 1)
    stats = {"observation.state": {"q01": torch.tensor(sq01), "q99": torch.tensor(sq99)},
             "action": {"q01": torch.tensor(aq01), "q99": torch.tensor(aq99)}}
    pre, post = make_processors(cfg, stats, tok_path)
    pre.save_pretrained(str(ckpt))
    post.save_pretrained(str(ckpt))
    return policy, pre, post, cfg


def make_processors(cfg, stats, tok_path):
    """make_pi05_pre_post_processors with our tokenizer instead of the Hub's PaliGemma one."""
    from lerobot.policies.pi05 import processor_pi05
    from transformers import PreTrainedTokenizerFast
    from tokenizers import Tokenizer

    hf_tok = PreTrainedTokenizerFast(tokenizer_object=Tokenizer.from_file(str(tok_path)),
                                     pad_token="<pad>", bos_token="<bos>", unk_token="<unk>",
                                     eos_token="<eos>")
    orig = processor_pi05.TokenizerProcessorStep

    def tok_step(**kw):
        kw.pop("tokenizer_name", None)
        return orig(tokenizer=hf_tok, **kw)
    processor_pi05.TokenizerProcessorStep = tok_step
    try:
        return processor_pi05.make_pi05_pre_post_processors(cfg, dataset_stats=stats)
    finally:
        processor_pi05.TokenizerProcessorStep = orig


def raw_observation(seed, missing):
    """Cameras 0..2 (one at 180x256, resized with padding) less camera `missing` (LeRobot
    feeds a -1 image with a false mask for it), a state partly outside [q01, q99], a task.
    Frames are uint8 HWC as a camera gives them (returned in `frames`); the observation
    holds them as LeRobot's robot path does (prepare_observation_for_inference:
    float32 / 255, CHW)."""
    import torch
    g = torch.Generator().manual_seed(seed + 2)
    frames = {CAMERAS[0]: torch.randint(0, 256, (224, 224, 3), generator=g, dtype=torch.uint8),
              CAMERAS[1]: torch.randint(0, 256, (180, 256, 3), generator=g, dtype=torch.uint8),
              CAMERAS[2]: torch.randint(0, 256, (224, 224, 3), generator=g, dtype=torch.uint8)}
    raw = {k: (v.type(torch.float32) / 255).permute(2, 0, 1).contiguous() for k, v in frames.items()}
    raw["observation.state"] = torch.rand(STATE_DIM, generator=g) * 4 - 2
    raw["task"] = TASK
    if missing is not None and missing >= 0:
        del raw[CAMERAS[missing]]
        del frames[CAMERAS[missing]]
    return raw, frames


def err(a, b):
    """max |a - b|, max |a - b| / max(|b|, 1e-3) (elementwise), max |a - b| / max |b|."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    d = np.abs(a - b)
    return (float(d.max()), float((d / np.maximum(np.abs(b), 1e-3)).max()),
            float(d.max() / np.abs(b).max()))


def run_ort(out, inputs, noise, man, threads=1, session_options=None):
    import onnxruntime as ort
    so = session_options or ort.SessionOptions()
    so.intra_op_num_threads = threads
    pre = ort.InferenceSession(str(out / man["prefix"]), so, providers=["CPUExecutionProvider"])
    st = ort.InferenceSession(str(out / man["step"]), so, providers=["CPUExecutionProvider"])
    from safetensors.numpy import load_file
    W = load_file(str(out / man["action_proj"]))
    Wv, bv = W["action_proj.weight"], W["action_proj.bias"]
    t0 = time.perf_counter()
    pk, pv, pm = pre.run(["past_keys", "past_values", "prefix_mask"],
                         {k: inputs[k] for k in man["observation"]})
    N = man["num_steps"]
    x = noise.astype(np.float32).copy()
    for i in range(N):
        t = np.array([1.0 - i / N], np.float32)
        z, = st.run(["action_hidden"], {"past_keys": pk, "past_values": pv, "prefix_mask": pm,
                                        "x_t": x, "timestep": t})
        x = x + np.float32(-1.0 / N) * (z @ Wv.T + bv)
    return x[0], time.perf_counter() - t0, {"past_keys": pk, "prefix_mask": pm}


def preprocess_from_manifest(man, out, raw):
    """The graph inputs from a raw observation, using only policy.json's recipe."""
    import torch
    import torch.nn.functional as F
    from tokenizers import Tokenizer
    pp = man["preprocess"]
    res = {}
    for im in pp["images"]:
        h, w = im["height"], im["width"]
        if im["key"] not in raw:
            res[im["tensor"]] = -np.ones((1, 3, h, w), np.float32)
            res[im["mask"]] = np.zeros((1,), np.bool_)
            continue
        x = torch.as_tensor(raw[im["key"]], dtype=torch.float32)[None]  # [1,3,h0,w0] in [0,1]
        if tuple(x.shape[2:]) != (h, w):  # lerobot_pad: resize keeping aspect, pad with 0
            ratio = max(x.shape[3] / w, x.shape[2] / h)
            rh, rw = int(x.shape[2] / ratio), int(x.shape[3] / ratio)
            x = F.interpolate(x, size=(rh, rw), mode="bilinear", align_corners=False)
            x = x.clamp(-1.0, 1.0)
            ph, pw = h - rh, w - rw
            x = F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2), value=-1.0)
        res[im["tensor"]] = (x * 2.0 - 1.0).numpy().astype(np.float32)
        res[im["mask"]] = np.ones((1,), np.bool_)
    s = pp["state"]
    st = np.asarray(raw[s["key"]], np.float32)[: s["dim"]]
    q01, q99 = np.asarray(s["q01"], np.float32), np.asarray(s["q99"], np.float32)
    dd = q99 - q01
    dd = np.where(dd == 0, np.float32(1e-8), dd)
    st = 2.0 * (st - q01) / dd - 1.0
    st = np.concatenate([st, np.zeros(s["pad_to"] - s["dim"], np.float32)])
    bins = np.digitize(st, bins=np.linspace(-1, 1, s["bins"] + 1)[:-1]) - 1
    task = raw["task"].strip().replace("_", " ").replace("\n", " ")
    text = pp["prompt"]["template"].format(task=task, state=" ".join(map(str, bins)))
    tk = pp["tokenizer"]
    tok = Tokenizer.from_file(str(out / tk["file"]))
    ids = tok.encode(text).ids[: tk["max_length"]]
    n = len(ids)
    ids = ids + [tk["pad_id"]] * (tk["max_length"] - n)
    res[tk["tokens"]] = np.asarray([ids], np.int64)
    res[tk["mask"]] = np.asarray([[True] * n + [False] * (tk["max_length"] - n)])
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--openpi-src", required=True)
    ap.add_argument("--work", default="/tmp/failpatch-compare-pi05")
    ap.add_argument("--failpatch", help="failpatch CLI binary (runs tract and ort)")
    ap.add_argument("--arch", default="tiny", choices=["tiny", "full"])
    ap.add_argument("--chunk", type=int, default=10)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--missing-camera", type=int, default=2,
                    help="camera index left out of the observation (-1: none). LeRobot moves "
                         "missing cameras after the present ones; the manifest keeps config "
                         "order, so for 0 or 1 the graph inputs differ in order but the chunk "
                         "must not")
    a = ap.parse_args()
    use_openpi_transformers(a.openpi_src)
    import torch
    torch.set_num_threads(1)
    torch.set_grad_enabled(False)
    from failpatch.export.lerobot_pi05 import architecture_override

    work = Path(a.work)
    shutil.rmtree(work, ignore_errors=True)
    ckpt, out = work / "checkpoint", work / "export"
    ckpt.mkdir(parents=True)
    arch = TINY if a.arch == "tiny" else None
    tok_path = work / "tokenizer.json"
    make_tokenizer(tok_path)
    policy, pre, post, cfg = build_checkpoint(ckpt, tok_path, arch, a.seed, a.chunk, a.steps)
    arch_file = work / "arch.json"
    arch_file.write_text(json.dumps(arch or {}))

    cmd = [sys.executable, "-m", "failpatch.export", "lerobot", "--policy", str(ckpt),
           "--out", str(out), "--tokenizer", str(tok_path), "--openpi-src", a.openpi_src,
           "--arch", str(arch_file)]
    if a.missing_camera is not None and a.missing_camera >= 0:
        cmd += ["--optional-camera", CAMERAS[a.missing_camera]]
    print("$", " ".join(cmd))
    env = dict(os.environ, PYTHONPATH=str(REPO / "python"))
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env)
    print(f"export: {time.perf_counter() - t0:.1f} s")
    man = json.loads((out / "policy.json").read_text())

    # LeRobot reference ------------------------------------------------------------------
    raw, frames = raw_observation(a.seed, a.missing_camera)
    batch = pre(dict(raw))
    images, img_masks = policy._preprocess_images(batch)
    tokens = batch["observation.language.tokens"]
    lmask = batch["observation.language.attention_mask"]
    H, A = man["horizon"], man["action_dim"]
    noise = torch.randn(1, H, A, generator=torch.Generator().manual_seed(a.seed + 3))
    ref = policy.model.sample_actions(images, img_masks, tokens, lmask, noise=noise.clone())
    ref = ref[0].numpy()
    chunk = policy.predict_action_chunk(batch, noise=noise.clone())
    robot_ref = post(chunk)[0].numpy()  # LeRobot's unnormalised [H, ACTION_DIM]
    assert np.allclose(chunk[0].numpy(), ref[:, :ACTION_DIM], atol=1e-6)

    inputs = {}
    for i, (im, mk) in enumerate(zip(images, img_masks)):
        inputs[f"image_{i}"] = im.numpy().astype(np.float32)
        inputs[f"image_{i}_mask"] = mk.numpy().astype(np.bool_)
    inputs["lang_tokens"] = tokens.numpy().astype(np.int64)
    inputs["lang_mask"] = lmask.numpy().astype(np.bool_)
    for k, spec in man["observation"].items():
        assert list(inputs[k].shape) == spec["shape"], (k, inputs[k].shape, spec)

    # the manifest's preprocessing recipe reproduces LeRobot's graph inputs
    mine = preprocess_from_manifest(man, out, raw)
    reordered = a.missing_camera not in (-1, len(CAMERAS) - 1)
    for k in man["observation"]:
        e = np.abs(mine[k].astype(np.float64) - inputs[k].astype(np.float64)).max()
        print(f"preprocess recipe {k:14s} max abs diff to LeRobot's input {e:.3g}")
        assert e <= 1e-5 or (reordered and k.startswith("image_")), k
    if reordered:
        print("a middle camera is missing: the graphs get the recipe's (config-order) inputs")
        inputs = mine

    results = {}
    x_ort, secs, _ = run_ort(out, inputs, noise.numpy(), man)
    results["onnxruntime (python)"] = (x_ort, secs)

    if a.failpatch:
        from safetensors.numpy import load_file, save_file
        if "ORT_DYLIB_PATH" not in os.environ:  # the runtime's ort backend loads it at run time
            import glob
            import onnxruntime
            libs = sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi",
                                                 "libonnxruntime.so*")))
            if libs:
                os.environ["ORT_DYLIB_PATH"] = libs[-1]
        save_file(inputs, str(work / "obs.safetensors"))
        save_file({"noise": noise.numpy()}, str(work / "noise.safetensors"))
        for backend in ("tract", "ort"):
            res = work / f"run_{backend}.safetensors"
            cmd = [a.failpatch, "run", "--policy", str(out), "--obs", str(work / "obs.safetensors"),
                   "--noise", str(work / "noise.safetensors"), "--backend", backend,
                   "--out", str(res)]
            print("$", " ".join(cmd))
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            secs = time.perf_counter() - t0
            if p.returncode != 0:
                msg = p.stderr.strip().split("  Stack backtrace:")[0]
                print(f"failpatch run --backend {backend} failed: {msg[:600]}")
                results[f"failpatch run {backend}"] = (None, secs)
                continue
            results[f"failpatch run {backend}"] = (load_file(str(res))["actions_normalized"], secs)

        # From raw inputs on the version-2 export itself: PNG frames, the state in robot
        # units, the task; the runtime's preprocessing and unnormalisation, against
        # LeRobot's whole path (its processors, predict_action_chunk, its postprocessor).
        from PIL import Image
        image_args = []
        for cam, fr in frames.items():
            png = work / f"{cam}.png"
            Image.fromarray(fr.numpy(), "RGB").save(png)
            image_args += ["--image", f"{cam}={png}"]
        state = ",".join(repr(float(v)) for v in raw["observation.state"].numpy().astype(np.float32))
        for backend in ("tract", "ort"):
            res = work / f"raw_{backend}.safetensors"
            cmd = [a.failpatch, "run", "--policy", str(out), *image_args, "--state", state,
                   "--task", raw["task"], "--noise", str(work / "noise.safetensors"),
                   "--backend", backend, "--out", str(res)]
            print("$", " ".join(cmd).replace("\n", "\\n"))
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            secs = time.perf_counter() - t0
            name = f"failpatch run {backend}, raw inputs"
            if p.returncode != 0:
                print(f"{name} failed: {p.stderr.strip()[:600]}")
                results[name] = (None, secs)
                continue
            got = load_file(str(res))
            results[name] = (got["actions_normalized"], secs)
            ra, rr, rn = err(got["actions"], robot_ref)
            print(f"{name}: robot actions (the runtime's unnormalisation) vs LeRobot's "
                  f"postprocessor: max abs {ra:.2e}, max rel {rr:.2e}, abs/max|ref| {rn:.2e}")
            raw_robot_ok = ra <= a.tol * max(1.0, float(np.abs(robot_ref).max()))
            if not raw_robot_ok:
                results[name] = (None, secs)

    print(f"\nchunk [H={H}, A={A}], {man['num_steps']} steps; reference: "
          "PI05Pytorch.sample_actions (LeRobot, torch f32)")
    ok = True
    for name, (x, secs) in results.items():
        if x is None:
            ok = False
            print(f"{name:24s} FAILED")
            continue
        ea, er, en = err(x, ref)
        robot = np.asarray(M.unnormalize_lerobot(x[:, :ACTION_DIM], man["norm"]["q01"],
                                                 man["norm"]["q99"]))
        ra, rr, rn = err(robot, robot_ref)
        print(f"{name:22s} normalised [H,A]: max abs {ea:.2e}, max rel {er:.2e}, "
              f"abs/max|ref| {en:.2e} | robot [H,{ACTION_DIM}] (v2 'lerobot' unnormalisation vs "
              f"LeRobot's postprocessor): max abs {ra:.2e}, max rel {rr:.2e} | {secs:.2f} s")
        ok &= ea <= a.tol
    print("PASS" if ok else "FAIL", f"(tol {a.tol:g} on the normalised chunk)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
