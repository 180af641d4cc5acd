"""`policy.json` version 2 as the LeRobot exporter writes it, and its version-1 form.

Version 2 keeps every version-1 key as it was and adds `norm.formula` and `preprocess`
(how raw robot observations become the graph inputs). docs/export-lerobot.md describes
each field. Pure Python (no numpy, no torch).
"""
import json
import os

FORMAT = "failpatch-policy"
PROMPT_TEMPLATE = "Task: {task}, State: {state};\nAction: "


def build_manifest(*, horizon, action_dim, hidden_dim, num_steps, n_exec, observation,
                   action_q01, action_q99, images, state_key, state_q01, state_q99,
                   state_pad_to, tokenizer_file, max_length, pad_id, state_bins=256,
                   prefix="prefix.onnx", step="step.onnx", hidden_output="action_hidden",
                   action_proj="action_proj.safetensors"):
    """The version-2 manifest dict.

    observation: ordered {name: {"shape": [...], "dtype": "f32"|"bool"|"i64"}};
    images: ordered list of {"key", "tensor", "mask", "height", "width"} (one per camera of
    the policy config, in its order); action_q01/q99 and state_q01/q99: the real (unpadded)
    dimensions' quantiles.
    """
    if len(action_q01) != len(action_q99) or len(state_q01) != len(state_q99):
        raise ValueError("q01 and q99 must have the same length")
    if len(action_q01) > action_dim:
        raise ValueError(f"{len(action_q01)} action quantiles for action_dim {action_dim}")
    if len(state_q01) > state_pad_to:
        raise ValueError(f"state has {len(state_q01)} dims, more than pad_to {state_pad_to}")
    n_real = len(action_q01)
    return {
        "format": FORMAT, "version": 2,
        "horizon": int(horizon), "action_dim": int(action_dim), "hidden_dim": int(hidden_dim),
        "num_steps": int(num_steps), "n_exec": int(min(n_exec, horizon)),
        "prefix": prefix, "step": step, "hidden_output": hidden_output,
        "action_proj": action_proj,
        "observation": observation,
        "norm": {"q01": [float(v) for v in action_q01], "q99": [float(v) for v in action_q99],
                 "formula": "lerobot"},
        "robot_action_dims": list(range(n_real)),
        "preprocess": {
            "images": [dict(im, resize="lerobot_pad") for im in images],
            "state": {"key": state_key, "dim": len(state_q01),
                      "q01": [float(v) for v in state_q01],
                      "q99": [float(v) for v in state_q99],
                      "pad_to": int(state_pad_to), "bins": int(state_bins)},
            "prompt": {"template": PROMPT_TEMPLATE},
            "tokenizer": {"file": tokenizer_file, "max_length": int(max_length),
                          "pad_id": None if pad_id is None else int(pad_id),
                          "padding_side": "right", "tokens": "lang_tokens",
                          "mask": "lang_mask"},
        },
    }


def to_version1(manifest):
    """The version-1 form of a version-2 manifest (for a runtime that reads only version 1).

    Drops `preprocess` and `norm.formula`. The unnormalisation differs: version 1 computes
    (x + 1) / 2 * (q99 - q01 + 1e-6) + q01, LeRobot (version 2, "lerobot") uses
    d = q99 - q01 (eps where d == 0) and (x + 1) * d / 2 + q01; the normalised chunk is the
    same in both.
    """
    m = json.loads(json.dumps(manifest))
    m["version"] = 1
    m.pop("preprocess", None)
    m["norm"].pop("formula", None)
    return m


def unnormalize_lerobot(x, q01, q99, eps=1e-8):
    """LeRobot's QUANTILES inverse on the first len(q01) columns of rows x (lists or numpy)."""
    out = []
    for row in x:
        r = list(row)
        for j, (a, b) in enumerate(zip(q01, q99)):
            d = b - a
            if d == 0:
                d = eps
            r[j] = (r[j] + 1.0) * d / 2.0 + a
        out.append(r)
    return out


def write_manifest(out_dir, manifest, name="policy.json"):
    path = os.path.join(out_dir, name)
    with open(path, "w") as f:
        json.dump(manifest, f, indent=1)
        f.write("\n")
    return path
