#!/usr/bin/env python3
"""Where the failpatch client goes in a pi0.5 flow-matching `denoise_step`.

In openpi's pi0.5 (PyTorch), each of the 10 denoising steps runs the action expert on the
noisy actions x_t and projects the expert's last H hidden states to a velocity:

    suffix_out = action_expert(x_t, t, prefix_kv_cache)        # [B, S, 1024]
    hidden     = suffix_out[:, -H:]                             # Z: [B, H=50, d=1024]
    v_t        = self.action_out_proj(hidden)                   # [B, H, A=32]
    x_t        = x_t + dt * v_t

With failpatch, Z goes to `failpatch sidecar` over shared memory. The REB routes it (Top-1),
adds its expert's correction and applies its `action_proj` (= the policy's action_out_proj
weights, W_v), so the sidecar answers with the patched velocity directly. If the answer
does not arrive within the step's budget, the step keeps the unpatched v_t: the patch is
never worse than the base policy.

This file runs with numpy only (a toy "action expert" stands in for the transformer):

    python examples/python/pi05_denoise_step.py                      # no sidecar: base policy
    failpatch init-reb --out /tmp/reb.safetensors                    # d=1024, A=32
    failpatch sidecar --reb /tmp/reb.safetensors &
    python examples/python/pi05_denoise_step.py --service failpatch/patch
"""

import argparse
import sys

import numpy as np

from failpatch.shm import FailPatchClient, PatchRejected, SidecarUnavailable  # noqa: E402  (pip install ./python)

H, D, A, NUM_STEPS = 50, 1024, 32, 10


def denoise_step(x_t, t, action_expert, action_out_proj, client=None, deadline_s=0.004, step=0):
    """One Euler step's velocity. Returns (v_t [1, H, A], route); route -1 = not patched."""
    suffix_out = action_expert(x_t, t)  # torch: self.gemma_expert(...)[0]  -> [1, S, d]
    hidden = suffix_out[:, -H:]  # Z: [1, H, d]

    if client is not None:
        # torch: z = hidden[0].float().cpu().numpy()   (or .detach() first; one D2H copy)
        try:
            res = client.patch(hidden[0], deadline_s, step=step)
        except PatchRejected as e:  # malformed input (e.g. NaN in Z): log it, stay unpatched
            print(f"step {step}: patch rejected: {e}", file=sys.stderr)
            res = None
        if res is not None:
            v, route, probs = res  # v: [H, A] f32 = W_v (Z + dZ_route)
            # torch: v = torch.from_numpy(v).to(hidden.device, hidden.dtype)
            return v[None], route
        # deadline passed or no sidecar connected: fall through to the unpatched result

    # Base policy (the Null route). If your REB carries no action_proj (A = 0), ask for
    # Z' instead: v, route, probs, z_patched = client.patch(z, dl, return_hidden=True),
    # then v = action_out_proj(z_patched).
    return action_out_proj(hidden), -1


def sample_actions(action_expert, action_out_proj, client=None, deadline_s=0.004, seed=0):
    """pi0's flow loop: x_1 = noise, integrate from t = 1 to t = 0 in NUM_STEPS steps."""
    rng = np.random.default_rng(seed)
    x_t = rng.standard_normal((1, H, A)).astype(np.float32)
    dt = -1.0 / NUM_STEPS
    t = 1.0
    routes = []
    for step in range(NUM_STEPS):
        v_t, route = denoise_step(x_t, t, action_expert, action_out_proj, client, deadline_s, step)
        routes.append(route)
        x_t = x_t + dt * v_t
        t += dt
    return x_t, routes


def toy_policy(seed=0):
    """numpy stand-ins for the action expert and action_out_proj (nn.Linear(d, A))."""
    rng = np.random.default_rng(seed)
    w_in = rng.standard_normal((A, D)).astype(np.float32) / np.sqrt(A)
    w_out = rng.standard_normal((A, D)).astype(np.float32) / np.sqrt(D)
    b_out = np.zeros(A, dtype=np.float32)

    def action_expert(x_t, t):  # [1, H, A] -> [1, H, d]
        return np.tanh(x_t @ w_in + np.float32(t))

    def action_out_proj(hidden):  # [1, H, d] -> [1, H, A]
        return hidden @ w_out.T + b_out

    return action_expert, action_out_proj


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--service", help="patch service of a running `failpatch sidecar`")
    ap.add_argument("--deadline-ms", type=float, default=4.0, help="budget per step")
    args = ap.parse_args()

    action_expert, action_out_proj = toy_policy()
    client = None
    if args.service:
        try:
            client = FailPatchClient(args.service, max_rows=H, dim=D)
        except SidecarUnavailable as e:
            print(f"{e}\n-> running the base policy", file=sys.stderr)
    actions, routes = sample_actions(action_expert, action_out_proj, client, args.deadline_ms / 1e3)
    print("actions:", actions.shape, "routes per step:", routes)
    if client is not None:
        print("missed deadlines:", client.misses)


if __name__ == "__main__":
    main()
