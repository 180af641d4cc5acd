"""Fixtures for the raw-observation stage, made by LeRobot 0.4.4's own code.

Runs LeRobot's robot path for pi0.5 on a few raw inputs and records what it feeds the
model, so that `runtime/tests/preprocess.rs` can require the Rust stage to give the same:
  frames uint8 HWC -> lerobot.policies.utils.prepare_observation_for_inference
  -> make_pi05_pre_post_processors(...)[0] (normaliser, state bins + prompt, tokenizer)
  -> PI05Policy._preprocess_images (resize_with_pad_torch, x * 2 - 1)
and the post-processor's unnormalisation of an action chunk.

It needs torch, transformers, tokenizers and lerobot==0.4.4 (not the test command's venv):
    python tests/reference/lerobot_preprocess.py --out runtime/tests/data/lerobot_pi05
The PaliGemma tokenizer cannot be downloaded here, so a small BPE tokenizer is trained on
prompts of the same form (Gemma-style: spaces as "\u2581", a <bos> prepended) and handed to
LeRobot's TokenizerProcessorStep in its place.
"""

import argparse
import json
import os
import types

import numpy as np
import torch
from safetensors.numpy import save_file
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors, trainers
from transformers import PreTrainedTokenizerFast

import lerobot.processor.tokenizer_processor as tokenizer_processor
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors
from lerobot.policies.utils import prepare_observation_for_inference

SIZE = 40  # model image size (pi0.5 uses 224; any square size exercises the same code)
MAX_LEN = 64
STATE_DIM = 6
ACTION_DIM = 6
CAMERAS = ["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
           "observation.images.right_wrist_0_rgb"]


def train_tokenizer():
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.normalizer = normalizers.Replace(" ", "\u2581")
    tok.pre_tokenizer = pre_tokenizers.Split("\u2581", behavior="merged_with_next")
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=["<pad>", "<eos>", "<bos>", "<unk>"],
                                  initial_alphabet=list("0123456789-;:,.\n\u2581"))
    rng = np.random.default_rng(0)
    words = ["pick", "up", "the", "red", "cube", "place", "it", "in", "bowl", "open", "drawer"]
    corpus = []
    for _ in range(400):
        task = " ".join(rng.choice(words, size=rng.integers(2, 7)))
        state = " ".join(str(b) for b in rng.integers(-1, 256, size=32))
        corpus.append(f"Task: {task}, State: {state};\nAction: ")
    tok.train_from_iterator(corpus, trainer)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    return tok


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    tok = train_tokenizer()
    tok.save(os.path.join(args.out, "tokenizer.json"))
    hf_tok = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", bos_token="<bos>",
                                     eos_token="<eos>", unk_token="<unk>")
    # LeRobot's factory asks the Hub for google/paligemma-3b-pt-224: give it ours instead.
    tokenizer_processor.AutoTokenizer = types.SimpleNamespace(from_pretrained=lambda *a, **k: hf_tok)

    rng = np.random.default_rng(1)
    q01 = rng.uniform(-2, 0, STATE_DIM).astype(np.float32)
    q99 = (q01 + rng.uniform(0.5, 3, STATE_DIM)).astype(np.float32)
    q99[3] = q01[3]  # a constant joint: LeRobot divides by eps there
    a01 = rng.uniform(-1, 0, ACTION_DIM).astype(np.float32)
    a99 = (a01 + rng.uniform(0.5, 2, ACTION_DIM)).astype(np.float32)
    a99[1] = a01[1]
    stats = {"observation.state": {"q01": torch.from_numpy(q01), "q99": torch.from_numpy(q99)},
             "action": {"q01": torch.from_numpy(a01), "q99": torch.from_numpy(a99)}}
    features = {k: PolicyFeature(type=FeatureType.VISUAL, shape=(3, SIZE, SIZE)) for k in CAMERAS}
    features["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    config = PI05Config(input_features=features,
                        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
                        image_resolution=(SIZE, SIZE), tokenizer_max_length=MAX_LEN, device="cpu")
    pre, post = make_pi05_pre_post_processors(config, dataset_stats=stats)
    # PI05Policy._preprocess_images needs only the config and a parameter's device.
    model_stub = types.SimpleNamespace(config=config, parameters=lambda: iter([torch.zeros(1)]))

    # Frames: a wide and a tall one (resize + pad), one already at the size (no resize),
    # odd sizes in both directions; the right wrist camera is absent in case 1.
    frame_sizes = [[(30, 50), (64, 20), (SIZE, SIZE)], [(97, 131), (23, 17), (SIZE + 1, SIZE - 1)],
                   [(120, 160), (SIZE, SIZE), (12, 300)]]
    tasks = ["pick_up the red cube", "  place it in\nthe bowl \n", "open the drawer"]
    states = [q01 + rng.uniform(0, 1, STATE_DIM) * (q99 - q01), np.concatenate([q01[:3], q99[3:]]),
              rng.uniform(-5, 5, STATE_DIM)]
    tensors, cases = {}, []
    for i, (sizes, task, state) in enumerate(zip(frame_sizes, tasks, states)):
        state = state.astype(np.float32)
        given = CAMERAS if i != 1 else CAMERAS[:2]
        raw = {}
        for cam, (h, w) in zip(given, sizes):
            frame = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
            raw[cam] = frame
            tensors[f"case{i}.frame.{cam}"] = frame
        tensors[f"case{i}.state"] = state
        obs = prepare_observation_for_inference({**{k: v.copy() for k, v in raw.items()},
                                                 "observation.state": state.copy()},
                                                torch.device("cpu"), task)
        batch = pre(obs)
        images, masks = PI05Policy._preprocess_images(model_stub, batch)
        for cam, img, mask in zip(CAMERAS, images, masks):
            tensors[f"case{i}.image.{cam}"] = img.numpy().astype(np.float32)
            tensors[f"case{i}.mask.{cam}"] = mask.numpy().astype(bool)
        tensors[f"case{i}.tokens"] = batch["observation.language.tokens"].numpy().astype(np.int64)
        tensors[f"case{i}.lang_mask"] = batch["observation.language.attention_mask"].numpy().astype(bool)
        # The prompt LeRobot tokenised, rebuilt from the same step on its own.
        cases.append({"task": task, "cameras": list(raw)})

        chunk = rng.uniform(-1.2, 1.2, (1, 5, ACTION_DIM)).astype(np.float32)
        tensors[f"case{i}.actions_normalized"] = chunk
        tensors[f"case{i}.actions"] = post(torch.from_numpy(chunk)).numpy().astype(np.float32)

    # The prompts (Pi05PrepareStateTokenizerProcessorStep's output) for a direct check.
    prompt_step = next(s for s in pre.steps if type(s).__name__ == "Pi05PrepareStateTokenizerProcessorStep")
    norm_step = next(s for s in pre.steps if type(s).__name__ == "NormalizerProcessorStep")
    for i, c in enumerate(cases):
        from lerobot.processor.core import TransitionKey
        st = torch.from_numpy(tensors[f"case{i}.state"])[None]
        tr = {TransitionKey.OBSERVATION: {"observation.state": st},
              TransitionKey.COMPLEMENTARY_DATA: {"task": [c["task"]]}}
        tr = prompt_step(norm_step(tr))
        c["prompt"] = tr[TransitionKey.COMPLEMENTARY_DATA]["task"][0]

    save_file(tensors, os.path.join(args.out, "lerobot.safetensors"))
    f32 = lambda a: [float(x) for x in a]  # noqa: E731 - exact f32 values as JSON numbers
    manifest_preprocess = {
        "images": [{"key": k, "tensor": f"image_{j}", "mask": f"image_{j}_mask", "height": SIZE,
                    "width": SIZE, "resize": "lerobot_pad", "optional": j > 0} for j, k in enumerate(CAMERAS)],
        "state": {"key": "observation.state", "dim": STATE_DIM, "q01": f32(q01), "q99": f32(q99),
                  "pad_to": config.max_state_dim, "bins": 256},
        "prompt": {"template": "Task: {task}, State: {state};\nAction: "},
        "tokenizer": {"file": "tokenizer.json", "max_length": MAX_LEN, "pad_id": hf_tok.pad_token_id,
                      "padding_side": "right", "tokens": "lang_tokens", "mask": "lang_mask"},
    }
    meta = {"generator": "tests/reference/lerobot_preprocess.py", "lerobot": "0.4.4",
            "preprocess": manifest_preprocess, "norm": {"q01": f32(a01), "q99": f32(a99), "formula": "lerobot"},
            "cases": cases}
    with open(os.path.join(args.out, "lerobot.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(f"wrote {len(cases)} cases to {args.out}")


if __name__ == "__main__":
    main()
