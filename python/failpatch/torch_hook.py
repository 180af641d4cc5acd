"""failpatch.torch_hook: patch a PyTorch pi0.5 policy with no change to its code.

A forward hook on the policy's `action_out_proj` (the `nn.Linear(d, A)` that projects the
action expert's hidden states Z [B, H, d] to the velocity v [B, H, A], as in openpi's
`PI0Pytorch` and LeRobot's pi0.5) sends each batch element's Z [H, d] to `failpatch sidecar`
and returns the sidecar's patched velocity instead of the module's own output:

    import failpatch.torch_hook as fph
    handle = fph.attach(policy, deadline_s=0.002, arm_on="action_in_proj")
    actions = policy.sample_actions(...)            # unchanged user code
    print(handle.stats)                             # patched / misses / rejected / errors
    handle.remove()                                 # the model is as it was

How one call goes (per batch element b):
  * Z_b is written straight into a loaned shared-memory request: one
    `torch.from_numpy(loan).copy_(z_b)` (device -> host and bf16/f16 -> f32 in one copy; for
    a CUDA tensor this waits for the GPU to produce Z);
  * the sidecar routes it (Top-1), adds its expert's correction and applies the REB's
    `action_proj`: v_b = (Z_b + dZ_b) W_v^T + b_v, returned as f32 and cast back to the
    module's output dtype and device;
  * if the answer does not come within the deadline (or the sidecar rejects the request, or
    anything else goes wrong), the element keeps the module's own, unpatched output.
    Nothing raises out of the hook; `handle.stats` counts what happened.

The deadline (`deadline_s`, per forward call of the module, shared by its batch elements)
starts once the first element's Z is in shared memory, i.e. after the GPU has computed it:
it is the budget of the sidecar's answer, not of the model's forward pass.

The REB's `action_proj` must be the policy's own `action_out_proj` weights (W_v, b_v; the
REB trainer copies them): the sidecar's v replaces the module's output, so a REB built for
another policy, or without `action_proj`, would be wrong, not just unpatched. `attach`
checks it (`verify=True`, the default) with one probe request that asks for Z' too: the
sidecar's action width must equal `out_features`, and its v must equal
`Z' W^T + b` computed with the module's own weights. A REB without `action_proj` is
refused unless `use_hidden=True`, which asks for Z' on every call and applies the module's
weights to it on the module's device (200 KB more per request at d=1024, H=50).

`arm_on` (a module, or the dotted name of a submodule of the model given to `attach`) gets a
forward pre-hook that calls `client.arm()`: the sidecar wakes while the GPU computes the
step, and is polling when Z arrives. Pick the first module each denoising step runs, e.g.
`"action_in_proj"` (openpi / LeRobot pi0.5) or the action expert's first layer.

For inference (under `torch.no_grad()` / `torch.inference_mode()`): the patched output
carries no gradient. The hooks run eagerly under `torch.compile` (they are excluded from
tracing, which costs a graph break; CUDA-graph capture of the hooked module cannot work).
One handle per thread, like `FailPatchClient`.

torch is imported lazily: `failpatch.shm` keeps working without it.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import List, Optional, Union

import numpy as np

from . import shm as _shm

__all__ = ["PatchStats", "PatchHookHandle", "attach", "find_action_out_proj"]

ACTION_OUT_PROJ = "action_out_proj"


def _torch():
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("failpatch.torch_hook needs PyTorch (pip install torch)") from e
    return torch


@dataclasses.dataclass
class PatchStats:
    """What the hook did. Counts are per batch element except `calls` and `arms`."""

    calls: int = 0  # forward calls of the hooked module while enabled
    requests: int = 0  # batch elements sent to the sidecar
    patched: int = 0  # elements whose output is the sidecar's v
    misses: int = 0  # unpatched: the deadline passed, or no sidecar is connected
    rejected: int = 0  # unpatched: the sidecar answered with an error status (e.g. NaN in Z)
    errors: int = 0  # unpatched: anything else (shape the sidecar cannot take, protocol error)
    arms: int = 0  # arm() notifications sent by the pre-hook
    last_routes: List[int] = dataclasses.field(default_factory=list)  # per element, -1 = unpatched
    last_error: Optional[str] = None  # the last rejection or error, as text

    @property
    def unpatched(self) -> int:
        return self.misses + self.rejected + self.errors

    def reset(self) -> None:
        self.__init__()


def find_action_out_proj(model, name: str = ACTION_OUT_PROJ):
    """The one submodule of `model` called `name` (or `model` itself if it is an nn.Linear)."""
    torch = _torch()
    if isinstance(model, torch.nn.Linear):
        return model
    found = [(n, m) for n, m in model.named_modules() if n == name or n.endswith("." + name)]
    if len(found) != 1:
        names = [n for n, _ in found]
        raise ValueError(
            f"expected exactly one submodule named {name!r} in {type(model).__name__}, found "
            f"{len(found)}{': ' + ', '.join(names) if names else ''}; pass the nn.Linear itself"
        )
    module = found[0][1]
    if not isinstance(module, torch.nn.Linear):
        raise ValueError(f"{found[0][0]} is a {type(module).__name__}, not an nn.Linear")
    return module


class PatchHookHandle:
    """The hooks of one `attach`. `remove()` (or leaving a `with` block) takes them off and
    closes the client it opened; `enabled = False` pauses patching; `deadline_s` may be
    changed at any time."""

    def __init__(self, module, client, deadline_s, use_hidden, own_client):
        self.module = module
        self.client = client
        self.deadline_s = float(deadline_s)
        self.use_hidden = bool(use_hidden)
        self.enabled = True
        self.stats = PatchStats()
        self.episode = 0  # copied into each request header (informational for the sidecar)
        self.chunk = 0
        self._own_client = own_client
        self._hooks = []
        self._warned = set()

    # ---------------------------------------------------------------- public

    def remove(self) -> None:
        for h in self._hooks:
            h.remove()
        self._hooks = []
        if self._own_client and self.client is not None:
            self.client.close()
        self.client = None

    @property
    def attached(self) -> bool:
        return bool(self._hooks)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.remove()

    def __repr__(self) -> str:
        return (f"PatchHookHandle({type(self.module).__name__}({self.module.in_features}, "
                f"{self.module.out_features}), service={getattr(self.client, 'service_name', None)!r}, "
                f"deadline_s={self.deadline_s}, attached={self.attached}, {self.stats})")

    # ---------------------------------------------------------------- hooks

    def _arm(self, module, args):
        if self.enabled and self.client is not None:
            self.client.arm()
            self.stats.arms += 1

    def _warn_once(self, key, msg):
        if key not in self._warned:
            self._warned.add(key)
            warnings.warn(f"failpatch.torch_hook: {msg} (further ones are only counted)", RuntimeWarning,
                          stacklevel=3)

    def _fail(self, kind: str, msg: str) -> None:
        setattr(self.stats, kind, getattr(self.stats, kind) + 1)
        self.stats.last_error = msg
        if kind == "errors":
            self._warn_once(msg.split(":")[0], msg)

    def _forward(self, module, args, kwargs, output):
        if not self.enabled or self.client is None:
            return None
        torch = _torch()
        st = self.stats
        st.calls += 1
        hidden = args[0] if args else kwargs.get("input")
        client = self.client
        if (not isinstance(hidden, torch.Tensor) or not isinstance(output, torch.Tensor)
                or hidden.dim() < 2 or output.shape[:-1] != hidden.shape[:-1]):
            self._fail("errors", f"unexpected input: {getattr(hidden, 'shape', None)}")
            st.last_routes = []
            return None
        rows, d = int(hidden.shape[-2]), int(hidden.shape[-1])
        z = hidden.detach().reshape(-1, rows, d)
        n = z.shape[0]
        routes = [-1] * n
        st.last_routes = routes
        if not 1 <= rows <= client.max_rows or d != client.dim:
            for _ in range(n):
                self._fail("errors", f"rows/dim: Z is [{rows}, {d}] per element, the client takes "
                                     f"up to [{client.max_rows}, {client.dim}]")
            return None
        a = module.out_features
        done = []  # (element, host f32 array [rows, A] or device tensor)
        t_end = None
        for b in range(n):
            if t_end is not None and time.monotonic() >= t_end:
                st.misses += 1
                continue
            try:
                view = client.loan(rows)
                torch.from_numpy(view).copy_(z[b])
                if t_end is None:
                    t_end = time.monotonic() + self.deadline_s
                st.requests += 1
                res = client.send_loaned(t_end - time.monotonic(), return_hidden=self.use_hidden,
                                         episode=self.episode, chunk=self.chunk,
                                         step=(st.calls - 1) & 0xFFFFFFFF)
            except _shm.PatchRejected as e:
                self._fail("rejected", str(e))
                continue
            except Exception as e:  # a hook must not take the policy down
                self._fail("errors", f"{type(e).__name__}: {e}")
                continue
            if res is None:
                st.misses += 1
                continue
            if self.use_hidden:
                zp = torch.from_numpy(res[3]).to(device=module.weight.device, dtype=module.weight.dtype)
                v = torch.nn.functional.linear(zp, module.weight, module.bias)
            else:
                v = res[0]
                if v.shape != (rows, a):
                    self._fail("errors", f"action width: the sidecar returned v of shape {v.shape}, "
                                         f"the module has out_features = {a} (another REB?)")
                    continue
            routes[b] = res[1]
            done.append((b, v))
        if not done:
            return None
        st.patched += len(done)
        if self.use_hidden:
            patched = torch.stack([v for _, v in done])
        else:
            patched = torch.from_numpy(np.stack([v for _, v in done]) if len(done) > 1 else done[0][1][None])
        patched = patched.to(device=output.device, dtype=output.dtype)
        if len(done) == n:
            return patched.reshape(output.shape)
        out = output.detach().clone()
        flat = out.view(-1, rows, a)
        flat[torch.tensor([b for b, _ in done], device=output.device)] = patched
        return out


def _verify(module, client, use_hidden: bool, timeout_s: float) -> None:
    """One probe request with Z' back: the REB's action_proj must be the module's weights."""
    torch = _torch()
    d = client.dim
    rows = min(client.max_rows, 8)
    z = (np.random.default_rng(20240613).standard_normal((rows, d)) * 0.5).astype(np.float32)
    try:
        res = client.patch(z, timeout_s, return_hidden=True)
    except _shm.PatchRejected as e:
        if e.status == 5:  # FP_STATUS_SHAPE_MISMATCH
            raise ValueError(
                f"the sidecar on '{client.service_name}' rejects d = {d} (in_features of the module): "
                f"its REB has another hidden width") from None
        raise
    if res is None:
        raise _shm.SidecarUnavailable(
            f"the sidecar on '{client.service_name}' did not answer the probe within {timeout_s} s "
            f"(attach(..., verify=False) skips the probe)")
    v, _, _, zp = res
    a = v.shape[1]
    if use_hidden:
        return
    if a == 0:
        raise ValueError(
            "the sidecar's REB has no action_proj, so it returns Z' only: give the REB the policy's "
            "action_out_proj weights (action_proj.weight/bias), or attach(..., use_hidden=True)")
    if a != module.out_features:
        raise ValueError(
            f"the sidecar's REB has action_proj of width A = {a}, the module has out_features = "
            f"{module.out_features}: the REB was built for another policy")
    with torch.no_grad():
        w = module.weight.detach().float().cpu()
        bias = module.bias.detach().float().cpu() if module.bias is not None else None
        ref = torch.nn.functional.linear(torch.from_numpy(zp), w, bias).numpy()
    scale = max(float(np.max(np.abs(ref))), 1e-6)
    err = float(np.max(np.abs(v - ref))) / scale
    tol = 1e-4 if module.weight.dtype in (torch.float32, torch.float64) else 3e-2
    if not err <= tol:
        raise ValueError(
            f"the sidecar's REB action_proj is not this module's weights: v differs from "
            f"Z' W^T + b (module weights) by {err:.3g} of its scale (tolerance {tol:g}); the REB's "
            f"action_proj must be the policy's action_out_proj")


def attach(
    module,
    service: str = _shm.DEFAULT_PATCH_SERVICE,
    deadline_s: float = 0.002,
    arm_on: Union[None, str, "object"] = None,
    *,
    client: Optional[_shm.FailPatchClient] = None,
    max_rows: int = 50,
    verify: bool = True,
    use_hidden: bool = False,
    probe_timeout_s: float = 5.0,
) -> PatchHookHandle:
    """Hooks `failpatch sidecar` into a model's `action_out_proj`; returns the handle.

    module: the `nn.Linear(d, A)` itself, or a model holding exactly one submodule named
        `action_out_proj` (searched by name).
    service: the sidecar's patch service (ignored when `client` is given).
    deadline_s: budget of the sidecar's answer per forward call, from when Z is in shared
        memory; a missed element keeps the module's own output.
    arm_on: a module, or a dotted submodule name of `module` (e.g. "action_in_proj"), whose
        forward start calls `client.arm()`; None: no arm.
    client: an open FailPatchClient to use (the handle does not close it); by default one is
        opened with dim = in_features and `max_rows` (raises SidecarUnavailable if no sidecar
        has created the service).
    verify: probe the sidecar once (see the module docstring); raises ValueError when its REB
        does not match the module, SidecarUnavailable when it does not answer in
        `probe_timeout_s`.
    use_hidden: ask for Z' and apply the module's own weights to it (REBs without
        action_proj).
    """
    torch = _torch()
    root = module
    target = find_action_out_proj(module)
    arm_module = None
    if isinstance(arm_on, str):
        if root is target:
            raise ValueError("arm_on by name needs the model, not the Linear: attach(model, arm_on=...)")
        arm_module = root.get_submodule(arm_on)
    elif arm_on is not None:
        if not isinstance(arm_on, torch.nn.Module):
            raise TypeError(f"arm_on must be None, a submodule name or an nn.Module, not {type(arm_on).__name__}")
        arm_module = arm_on
    if deadline_s <= 0:
        raise ValueError("deadline_s must be > 0")
    own = client is None
    if own:
        client = _shm.FailPatchClient(service, max_rows=max_rows, dim=target.in_features)
    elif client.dim != target.in_features:
        raise ValueError(f"the client has dim = {client.dim}, the module in_features = {target.in_features}")
    try:
        if verify:
            _verify(target, client, use_hidden, probe_timeout_s)
        handle = PatchHookHandle(target, client, deadline_s, use_hidden, own)
        disable = getattr(getattr(torch, "compiler", None), "disable", None)
        fwd, arm = handle._forward, handle._arm
        if disable is not None:  # keep torch.compile from tracing numpy/shared memory calls
            fwd, arm = disable(fwd), disable(arm)
        handle._hooks.append(target.register_forward_hook(fwd, with_kwargs=True))
        if arm_module is not None:
            handle._hooks.append(arm_module.register_forward_pre_hook(arm))
    except BaseException:
        if own:
            client.close()
        raise
    return handle
