"""Export a LeRobot pi0.5 checkpoint to a failpatch policy directory (contract 2, manifest v2).

Input: a folder as `PI05Policy.save_pretrained` and
`make_pi05_pre_post_processors(...)[i].save_pretrained` write it (config.json,
model.safetensors, policy_preprocessor*.json/.safetensors, policy_postprocessor*...).
Output (docs/export-lerobot.md):

- prefix.onnx: the preprocessed model inputs (image_i f32 [1,3,224,224] in [-1,1] and
  image_i_mask bool [1] per camera, lang_tokens i64 [1,T], lang_mask bool [1,T]) ->
  past_keys, past_values f32 [L,1,kv_heads,Tp,head_dim] (the PaliGemma KV cache after RoPE,
  layers stacked) and prefix_mask bool [1,Tp] (the prefix pad mask).
- step.onnx: past_keys, past_values, prefix_mask, x_t f32 [1,H,A], timestep f32 [1] ->
  action_hidden f32 [1,H,d]: `PI05Pytorch.denoise_step` without its last Linear (the action
  expert's final adaRMS-normed states, the input of action_out_proj).
- action_proj.safetensors: action_proj.weight [A,d], action_proj.bias [A] (action_out_proj).
- policy.json (version 2) and a copy of the tokenizer.json given.

The graphs call LeRobot's own modules (embed_prefix, embed_suffix, the Gemma decoder layers,
the final norm) with the checkpoint's weights, so they compute what LeRobot computes; only
the cache plumbing and the masks are written out here. Always f32 (a bf16 checkpoint is
upcast). Models over 2 GB keep their weights in ONNX external data (`prefix.onnx.data`).

Needs torch, lerobot (0.4.x), onnx, safetensors and openpi's patched transformers (see
failpatch.export.openpi_transformers); imported only when this module is.
"""
import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import manifest as M

OPSET = 17
# bytes of weights above which a graph keeps them in external data (env override for tests)
EXTERNAL_DATA_THRESHOLD = int(os.environ.get("FAILPATCH_EXPORT_EXTERNAL_BYTES", 1_800_000_000))


# --------------------------------------------------------------------------------------
# Architecture override (for tiny test models: PI05Config only knows gemma_300m / gemma_2b)
# --------------------------------------------------------------------------------------
@contextlib.contextmanager
def architecture_override(spec):
    """Build PI05 models with other Gemma / SigLIP sizes while active.

    spec (a dict, e.g. from JSON):
      {"variants": {"gemma_2b": {"width":64,"depth":2,"mlp_dim":128,"num_heads":2,
                                  "num_kv_heads":1,"head_dim":32},
                    "gemma_300m": {...}},
       "vision": {"hidden_size":32,"intermediate_size":64,"num_hidden_layers":1,
                  "num_attention_heads":2,"patch_size":32},
       "vocab_size": 1024}
    Variants not named keep LeRobot's sizes; "vision" keys override PaliGemma's SigLIP
    config (its projection_dim follows the VLM width); "vocab_size" shrinks both embedding
    tables. The checkpoint dir must then be exported under the same override.
    """
    from lerobot.policies.pi05 import modeling_pi05 as mp

    spec = spec or {}
    variants = spec.get("variants", {})
    vision = spec.get("vision", {})
    vocab = spec.get("vocab_size")
    orig_get, orig_pali, orig_gemma = (mp.get_gemma_config,
                                       mp.PaliGemmaForConditionalGeneration,
                                       mp.GemmaForCausalLM)

    def get_gemma_config(variant):
        if variant in variants:
            return mp.GemmaConfig(**variants[variant])
        return orig_get(variant)

    def pali(config):
        for k, v in vision.items():
            setattr(config.vision_config, k, v)
        if vision:
            config.vision_config.projection_dim = config.text_config.hidden_size
        if vocab:
            config.text_config.vocab_size = vocab
            config._vocab_size = vocab
        return orig_pali(config=config)

    def gemma(config):
        if vocab:
            config.vocab_size = vocab
        return orig_gemma(config=config)

    mp.get_gemma_config = get_gemma_config
    mp.PaliGemmaForConditionalGeneration = pali
    mp.GemmaForCausalLM = gemma
    try:
        yield
    finally:
        mp.get_gemma_config = orig_get
        mp.PaliGemmaForConditionalGeneration = orig_pali
        mp.GemmaForCausalLM = orig_gemma


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------
def load_pi05(policy_dir):
    """PI05Policy from a save_pretrained folder, f32 on CPU, eval; strict about weights."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from safetensors import safe_open

    policy_dir = Path(policy_dir)
    cfg = PreTrainedConfig.from_pretrained(str(policy_dir))
    if getattr(cfg, "type", None) != "pi05":
        raise ValueError(f"{policy_dir}/config.json: type {getattr(cfg, 'type', None)!r}, "
                         "this exporter reads pi05 checkpoints")
    cfg.device = "cpu"
    cfg.dtype = "float32"
    cfg.compile_model = False
    cfg.gradient_checkpointing = False
    from transformers.modeling_utils import no_init_weights
    with no_init_weights():  # every weight comes from the checkpoint (checked below)
        policy = PI05Policy(cfg)
    # post_init ties PaliGemma's LM head to its token embedding only when it initialises;
    # checkpoints hold one of the two names (safetensors' save_model drops the other)
    policy.model.paligemma_with_expert.paligemma.tie_weights()
    policy.eval()
    # the expert's LM head is never used by pi0.5 (1 GB at full size): drop it
    policy.model.paligemma_with_expert.gemma_expert.lm_head = nn.Identity()
    params = policy.state_dict(keep_vars=True)  # every name, tied ones included
    weights = policy_dir / "model.safetensors"
    if not weights.exists():
        raise FileNotFoundError(f"{weights} is missing")
    loaded = set()
    with safe_open(str(weights), framework="pt") as f:
        keys = list(f.keys())
        fixed = policy._fix_pytorch_state_dict_keys({k: k for k in keys}, cfg)  # key renames
        for new_key, old_key in fixed.items():
            name = new_key if new_key.startswith("model.") else f"model.{new_key}"
            if name not in params and name.endswith("lm_head.weight"):
                continue  # unused LM heads
            if name not in params:
                raise KeyError(f"{weights}: tensor {old_key} has no place in the model ({name})")
            t = f.get_tensor(old_key)
            p = params[name]
            if tuple(t.shape) != tuple(p.shape):
                raise ValueError(f"{weights}: {old_key} has shape {tuple(t.shape)}, "
                                 f"the model expects {tuple(p.shape)}")
            with torch.no_grad():
                p.data.copy_(t.to(p.dtype))
            loaded.add(name)
            del t
    # tied / unused tensors the checkpoint may omit: the LM heads (never used by pi0.5)
    tied = {id(p): n for n, p in policy.named_parameters()}  # a tied weight's first name
    loaded_ids = {id(params[n]) for n in loaded}
    missing = [n for n, p in params.items() if n not in loaded and id(p) not in loaded_ids
               and n in tied.values() and not n.endswith("lm_head.weight")]
    if missing:
        raise KeyError(f"{weights}: {len(missing)} model parameters are missing, e.g. "
                       f"{missing[:3]}")
    return policy


def _load_safetensors_np(path):
    from safetensors.numpy import load_file
    return load_file(str(path))


def read_processor_stats(policy_dir):
    """{feature key: {stat: np.ndarray}} and eps from the saved normalizer steps.

    Reads policy_preprocessor.json (normalizer_processor) and policy_postprocessor.json
    (unnormalizer_processor); the postprocessor's action stats win (LeRobot unnormalises
    with them). Also returns each step's norm_map.
    """
    policy_dir = Path(policy_dir)
    stats, eps, norm_maps = {}, None, []
    for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
        p = policy_dir / name
        if not p.exists():
            continue
        pipe = json.loads(p.read_text())
        for step in pipe.get("steps", []):
            reg = step.get("registry_name", "")
            if reg not in ("normalizer_processor", "unnormalizer_processor"):
                continue
            conf = step.get("config", {})
            norm_maps.append(conf.get("norm_map", {}))
            if conf.get("eps") is not None:
                eps = float(conf["eps"])
            flat = {}
            if step.get("state_file"):
                flat = _load_safetensors_np(policy_dir / step["state_file"])
            for k, v in (conf.get("stats") or {}).items():  # inline stats, if any
                for s, arr in v.items():
                    flat.setdefault(f"{k}.{s}", np.asarray(arr, dtype=np.float32))
            for fk, arr in flat.items():
                key, stat = fk.rsplit(".", 1)
                if reg == "normalizer_processor" and key in stats and stat in stats[key]:
                    continue
                stats.setdefault(key, {})[stat] = np.asarray(arr, dtype=np.float32)
    if not norm_maps:
        raise FileNotFoundError(f"{policy_dir}: no policy_preprocessor.json / "
                                "policy_postprocessor.json with a (un)normalizer step")
    return stats, (1e-8 if eps is None else eps), norm_maps


# --------------------------------------------------------------------------------------
# The exported graphs
# --------------------------------------------------------------------------------------
class _CaptureCache:
    """Stands in for the HF cache in the prefix pass: records each layer's K, V (after RoPE)."""

    def __init__(self, n):
        self.k = [None] * n
        self.v = [None] * n

    def update(self, key_states, value_states, layer_idx, cache_kwargs=None):
        self.k[layer_idx] = key_states
        self.v[layer_idx] = value_states
        return key_states, value_states


def _additive(mask4d):
    from lerobot.utils.constants import OPENPI_ATTENTION_MASK_VALUE
    return torch.where(mask4d, torch.tensor(0.0), torch.tensor(OPENPI_ATTENTION_MASK_VALUE))


class PrefixGraph(nn.Module):
    """Observation -> (past_keys, past_values, prefix_mask). As PI05Pytorch.sample_actions'
    prefix pass (embed_prefix, then the PaliGemma language model with use_cache=True)."""

    def __init__(self, model, n_images):
        super().__init__()
        self.model = model
        self.n_images = n_images

    def forward(self, *args):
        n = self.n_images
        images = [args[2 * i] for i in range(n)]
        img_masks = [args[2 * i + 1] for i in range(n)]
        tokens, lang_mask = args[2 * n], args[2 * n + 1]
        m = self.model
        embs, pad_masks, _att = m.embed_prefix(images, img_masks, tokens, lang_mask)
        # embed_prefix's att_masks are all 0 (bidirectional prefix), so make_att_2d_masks
        # reduces to the pad masks' outer product.
        att_2d = pad_masks[:, None, :] & pad_masks[:, :, None]
        position_ids = torch.cumsum(pad_masks.to(torch.int64), dim=1) - 1
        mask4d = _additive(att_2d[:, None, :, :])
        lm = m.paligemma_with_expert.paligemma.language_model
        hidden = embs
        pos_emb = lm.rotary_emb(hidden, position_ids)
        cache = _CaptureCache(len(lm.layers))
        for layer in lm.layers[: lm.config.num_hidden_layers]:
            hidden = layer(hidden, attention_mask=mask4d, position_ids=position_ids,
                           past_key_value=cache, use_cache=True,
                           position_embeddings=pos_emb)[0]
        return torch.stack(cache.k, 0), torch.stack(cache.v, 0), pad_masks


class StepGraph(nn.Module):
    """(past_keys, past_values, prefix_mask, x_t, timestep) -> action_hidden.
    As PI05Pytorch.denoise_step up to (not including) action_out_proj."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, past_keys, past_values, prefix_mask, x_t, timestep):
        m = self.model
        suffix_embs, suffix_pad, _suffix_att, adarms_cond = m.embed_suffix(x_t, timestep)
        bsize, suffix_len = suffix_pad.shape
        prefix_len = prefix_mask.shape[1]
        # suffix att_masks [1, 0, ...] make the suffix block fully visible to itself.
        prefix_2d = prefix_mask[:, None, :].expand(bsize, suffix_len, prefix_len)
        suffix_2d = suffix_pad[:, None, :] & suffix_pad[:, :, None]
        mask4d = _additive(torch.cat([prefix_2d, suffix_2d], dim=2)[:, None, :, :])
        prefix_offsets = torch.sum(prefix_mask.to(torch.int64), dim=-1)[:, None]
        position_ids = prefix_offsets + torch.cumsum(suffix_pad.to(torch.int64), dim=1) - 1
        expert = m.paligemma_with_expert.gemma_expert.model
        hidden = suffix_embs
        pos_emb = expert.rotary_emb(hidden, position_ids)
        cache = [(past_keys[i], past_values[i]) for i in range(past_keys.shape[0])]
        for layer in expert.layers[: expert.config.num_hidden_layers]:
            hidden = layer(hidden, attention_mask=mask4d, position_ids=position_ids,
                           past_key_value=cache, use_cache=False,
                           position_embeddings=pos_emb, adarms_cond=adarms_cond)[0]
        hidden, _ = expert.norm(hidden, adarms_cond)
        return hidden[:, -m.config.chunk_size:].to(torch.float32)


def _linear_t_forward(self, x):
    y = torch.matmul(x, self.weight_t)
    return y if self.bias is None else y + self.bias


def pretranspose_linears(model):
    """Store every used nn.Linear's weight as W^T [in, out] and compute x @ W^T (+ b).

    torch's exporter writes nn.Linear on 3-D inputs as MatMul(x, Transpose(W)); constant
    folding then stores a transposed copy of every weight while the original is alive,
    which doubles the memory of the export (the 3.35 B model would need ~27 GB). With W^T
    stored once, the graph has MatMul(x, W^T) on the initializer directly. `weight` stays
    readable (a transposed view) for LeRobot's dtype checks. The LM heads (unused by pi0.5;
    PaliGemma's is tied to the embedding table) are left alone.
    """
    import types
    for name, mod in model.named_modules():
        if not isinstance(mod, nn.Linear) or name.endswith("lm_head"):
            continue
        wt = nn.Parameter(mod.weight.detach().t().contiguous(), requires_grad=False)
        del mod.weight
        mod.register_parameter("weight_t", wt)
        mod.weight = wt.t()
        mod.forward = types.MethodType(_linear_t_forward, mod)


def _set_eager(model):
    pwe = model.paligemma_with_expert
    for cfg in (pwe.paligemma.language_model.config, pwe.gemma_expert.model.config,
                pwe.paligemma.config.vision_config, pwe.paligemma.config.text_config,
                pwe.paligemma.config):
        cfg._attn_implementation = "eager"
    for mod in pwe.modules():
        c = getattr(mod, "config", None)
        if c is not None and hasattr(c, "_attn_implementation"):
            c._attn_implementation = "eager"


# --------------------------------------------------------------------------------------
# ONNX writing
# --------------------------------------------------------------------------------------
def _weights_bytes(module):
    return sum(p.numel() * p.element_size() for p in module.parameters())


def _onnx_export(module, args, path, input_names, output_names):
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, tuple(args), str(path), input_names=input_names,
                          output_names=output_names, opset_version=OPSET,
                          do_constant_folding=True, dynamo=False)


def _consolidate_external(src, dst, data_name, remove_src=False):
    """Rewrite an ONNX model whose tensors sit in many external files (torch's layout for
    > 2 GB) as dst + one data file, streaming tensor by tensor (remove_src: delete each
    source file once copied, so the disk holds the weights about once)."""
    import onnx
    from onnx.external_data_helper import ExternalDataInfo

    src, dst = Path(src), Path(dst)
    model = onnx.load(str(src), load_external_data=False)
    data_path = dst.parent / data_name
    offset = 0
    with open(data_path, "wb") as out:
        def tensors(g):  # (tensor, is an initializer)
            for t in g.initializer:
                yield t, True
            for n in g.node:
                for a in n.attribute:
                    if a.HasField("t"):
                        yield a.t, False
                    for sg in list(a.graphs) + ([a.g] if a.HasField("g") else []):
                        yield from tensors(sg)
        for t, is_init in tensors(model.graph):
            if t.data_location != onnx.TensorProto.EXTERNAL:
                # inline initializers move out too; Constant attributes stay inline
                if not is_init or len(t.raw_data) < 1024:
                    continue
                raw = t.raw_data
            else:
                info = ExternalDataInfo(t)
                with open(src.parent / info.location, "rb") as f:
                    if info.offset:
                        f.seek(info.offset)
                    raw = f.read(info.length) if info.length else f.read()
                if remove_src and not info.offset:
                    os.remove(src.parent / info.location)
            pad = (-offset) % 64
            out.write(b"\0" * pad)
            offset += pad
            out.write(raw)
            del t.external_data[:]
            for k, v in (("location", data_name), ("offset", str(offset)),
                         ("length", str(len(raw)))):
                e = t.external_data.add()
                e.key, e.value = k, v
            t.data_location = onnx.TensorProto.EXTERNAL
            t.ClearField("raw_data")
            offset += len(raw)
            del raw
    onnx.save_model(model, str(dst))


def export_graph(module, args, out_dir, name, input_names, output_names):
    """Write out_dir/name (+ name.data when the weights exceed ~1.8 GB)."""
    out_dir = Path(out_dir)
    if _weights_bytes(module) < EXTERNAL_DATA_THRESHOLD:
        _onnx_export(module, args, out_dir / name, input_names, output_names)
        return [name]
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=f".{name}.") as tmp:
        _onnx_export(module, args, Path(tmp) / name, input_names, output_names)
        _consolidate_external(Path(tmp) / name, out_dir / name, name + ".data",
                              remove_src=True)
    return [name, name + ".data"]


# --------------------------------------------------------------------------------------
# The exporter
# --------------------------------------------------------------------------------------
def _feature_shape(feat):
    return tuple(feat.shape)


def _check_quantiles(norm_maps, config):
    for nm in [dict((str(k), str(v)) for k, v in config.normalization_mapping.items())] + \
            [dict((str(k), str(v)) for k, v in m.items()) for m in norm_maps]:
        for ft in ("STATE", "ACTION"):
            for k, v in nm.items():
                if k.endswith(ft) and not v.upper().endswith("QUANTILES"):
                    raise ValueError(f"normalization of {ft} is {v}; the exporter handles "
                                     "QUANTILES (pi0.5's default) only")


def pad_id_of(tokenizer_path, pad_token=None):
    """The pad token id of a tokenizer.json (the explicit token, its padding section, or
    `<pad>`)."""
    from tokenizers import Tokenizer
    tok = Tokenizer.from_file(str(tokenizer_path))
    if pad_token is not None:
        i = tok.token_to_id(pad_token)
        if i is None:
            raise ValueError(f"{tokenizer_path}: no token {pad_token!r}")
        return i
    if tok.padding is not None and tok.padding.get("pad_id") is not None:
        return int(tok.padding["pad_id"])
    i = tok.token_to_id("<pad>")
    if i is None:
        raise ValueError(f"{tokenizer_path}: no <pad> token; give --pad-token")
    return i


def export_lerobot_pi05(policy_dir, out_dir, tokenizer=None, pad_token=None, log=print):
    """Export; returns the manifest dict written to out_dir/policy.json."""
    from lerobot.utils.constants import ACTION, OBS_STATE

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_grad_enabled(False)
    log(f"loading {policy_dir}")
    policy = load_pi05(policy_dir)
    cfg = policy.config
    stats, eps, norm_maps = read_processor_stats(policy_dir)
    _check_quantiles(norm_maps, cfg)
    model = policy.model
    _set_eager(model)
    W = model.action_out_proj.weight.detach().to(torch.float32).numpy().copy()
    b = model.action_out_proj.bias.detach().to(torch.float32).numpy().copy()
    pretranspose_linears(model)

    image_keys = list(cfg.image_features)
    if not image_keys:
        raise ValueError("the policy config has no image features")
    res = tuple(cfg.image_resolution)
    T = int(cfg.tokenizer_max_length)
    H, A = int(cfg.chunk_size), int(cfg.max_action_dim)
    d = int(model.action_out_proj.in_features)
    lm_cfg = model.paligemma_with_expert.paligemma.language_model.config
    L, kvh, hd = lm_cfg.num_hidden_layers, lm_cfg.num_key_value_heads, lm_cfg.head_dim

    # example inputs (shapes are static)
    g = torch.Generator().manual_seed(0)
    obs, observation, in_names, images = [], {}, [], []
    for i, key in enumerate(image_keys):
        obs += [torch.rand(1, 3, *res, generator=g) * 2 - 1, torch.ones(1, dtype=torch.bool)]
        observation[f"image_{i}"] = {"shape": [1, 3, res[0], res[1]], "dtype": "f32"}
        observation[f"image_{i}_mask"] = {"shape": [1], "dtype": "bool"}
        in_names += [f"image_{i}", f"image_{i}_mask"]
        images.append({"key": key, "tensor": f"image_{i}", "mask": f"image_{i}_mask",
                       "height": res[0], "width": res[1]})
    vocab = model.paligemma_with_expert.paligemma.language_model.embed_tokens.num_embeddings
    tokens = torch.randint(0, vocab, (1, T), generator=g)
    lmask = torch.ones(1, T, dtype=torch.bool)
    lmask[:, T // 2:] = False
    obs += [tokens, lmask]
    observation["lang_tokens"] = {"shape": [1, T], "dtype": "i64"}
    observation["lang_mask"] = {"shape": [1, T], "dtype": "bool"}
    in_names += ["lang_tokens", "lang_mask"]

    prefix = PrefixGraph(model, len(image_keys)).eval()
    pk, pv, pm = prefix(*obs)
    Tp = pm.shape[1]
    log(f"prefix: {len(image_keys)} camera(s), T={T}, Tp={Tp}, KV [{L},1,{kvh},{Tp},{hd}]")
    files = export_graph(prefix, obs, out_dir, "prefix.onnx", in_names,
                         ["past_keys", "past_values", "prefix_mask"])
    step = StepGraph(model).eval()
    x_t = torch.randn(1, H, A, generator=g)
    t = torch.tensor([0.7])
    log(f"step: H={H}, A={A}, d={d}")
    files += export_graph(step, (pk, pv, pm, x_t, t), out_dir, "step.onnx",
                          ["past_keys", "past_values", "prefix_mask", "x_t", "timestep"],
                          ["action_hidden"])

    from safetensors.numpy import save_file
    save_file({"action_proj.weight": np.ascontiguousarray(W),
               "action_proj.bias": np.ascontiguousarray(b)},
              str(out_dir / "action_proj.safetensors"))

    # statistics and preprocessing recipe
    a_dim = _feature_shape(cfg.output_features[ACTION])[0]
    s_dim = _feature_shape(cfg.input_features[OBS_STATE])[0]
    for key, dim in ((ACTION, a_dim), (OBS_STATE, s_dim)):
        if key not in stats or "q01" not in stats[key] or "q99" not in stats[key]:
            raise KeyError(f"no q01/q99 statistics for {key} in the saved processors")
        if stats[key]["q01"].shape[-1] < dim:
            raise ValueError(f"{key}: {stats[key]['q01'].shape[-1]} quantiles for {dim} dims")
    tok_file = None
    pad_id = None
    if tokenizer is not None:
        shutil.copyfile(tokenizer, out_dir / "tokenizer.json")
        tok_file = "tokenizer.json"
        pad_id = pad_id_of(tokenizer, pad_token)
    else:
        log("warning: no --tokenizer; preprocess.tokenizer.file is null (the runtime needs "
            "PaliGemma's tokenizer.json to tokenise prompts)")
    man = M.build_manifest(
        horizon=H, action_dim=A, hidden_dim=d, num_steps=int(cfg.num_inference_steps),
        n_exec=int(cfg.n_action_steps), observation=observation,
        action_q01=stats[ACTION]["q01"].reshape(-1)[:a_dim].tolist(),
        action_q99=stats[ACTION]["q99"].reshape(-1)[:a_dim].tolist(),
        images=images, state_key=OBS_STATE,
        state_q01=stats[OBS_STATE]["q01"].reshape(-1)[:s_dim].tolist(),
        state_q99=stats[OBS_STATE]["q99"].reshape(-1)[:s_dim].tolist(),
        state_pad_to=int(cfg.max_state_dim), tokenizer_file=tok_file, max_length=T,
        pad_id=pad_id)
    man["exporter"] = {  # provenance, not part of the schema (unknown keys are ignored)
        "source": "lerobot.policies.pi05", "checkpoint": str(Path(policy_dir).resolve()),
        "kv_layout": "[layers, batch, kv_heads, prefix_len, head_dim]",
        "layers": L, "kv_heads": kvh, "head_dim": hd, "prefix_len": int(Tp),
        "normalizer_eps": eps, "files": files}
    M.write_manifest(out_dir, man)
    log(f"wrote {out_dir}: {', '.join(files)}, action_proj.safetensors, policy.json")
    return man
