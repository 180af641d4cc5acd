#!/usr/bin/env python3
"""End-to-end test of failpatch.torch_hook (the forward hook on a policy's action_out_proj)
with real PyTorch against a real `failpatch sidecar`.

Run:  FAILPATCH_BIN=target/release/failpatch python examples/python/test_torch_hook.py
      (a Python with torch, numpy, iceoryx2==0.10.0 and the failpatch package)
Without torch it checks that failpatch.torch_hook imports (torch is imported lazily) and
prints "SKIPPED: torch not importable", exit 0; FP_REQUIRE_TORCH=1 makes that a failure.
Run a subset by name: test_torch_hook.py test_stopped_sidecar

What it checks, on a tiny nn.Module whose `action_out_proj` (nn.Linear(d, A)) has the REB's
action_proj weights, and whose `expert_in` (identity weights, so the hook sees exactly the Z
we feed) is the arm() point:
  * f32, small (d=64, A=8) and paper (d=1024, A=32, H=50) dims: the hooked output equals the
    sidecar's v for the same Z bit for bit (an independent FailPatchClient), and its patch
    (output - unpatched) equals `failpatch patch`'s v - v_base; a Null-route element is
    unchanged; arm() was sent; stats count it all; module(input=Z) (kwargs) works too;
  * a stopped sidecar (SIGSTOP): the module's own unpatched output, returned within the
    deadline (overshoot printed), counted as misses; after SIGCONT it patches again;
  * bf16 model: output dtype bf16, equal to the sidecar's v for Z.float() cast to bf16;
  * a NaN element is rejected (counted) while the other element of the batch is patched;
  * attach refuses a REB whose action_proj is not the module's weights, a width mismatch,
    and a REB without action_proj (unless use_hidden=True, which then matches Z' W^T + b);
  * remove() takes both hooks off and closes the client; torch.compile(backend="eager")
    runs the hook eagerly; CUDA when available.
"""

if not __debug__:
    raise SystemExit("these checks are asserts: run without -O / PYTHONOPTIMIZE")

import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np

import failpatch.torch_hook as fph  # must import without torch (lazy)

try:
    import torch
except ImportError as e:
    if os.environ.get("FP_REQUIRE_TORCH") == "1":
        raise SystemExit(f"FP_REQUIRE_TORCH=1 but torch is not importable: {e}")
    print(f"SKIPPED: torch not importable ({e}); failpatch.torch_hook imports without it")
    sys.exit(0)

import iceoryx2 as iox2  # noqa: E402
import failpatch.shm as fp  # noqa: E402

iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
torch.manual_seed(0)
# One intra-op thread: on a small machine torch's second matmul thread has to be scheduled
# next to the sidecar and our own polling, and a 50x64 Linear then takes milliseconds.
torch.set_num_threads(1)

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
BIN = os.environ.get("FAILPATCH_BIN") or os.path.join(ROOT, "target", "debug", "failpatch")
TMP = tempfile.mkdtemp(prefix="failpatch_torchhook_")
PID = os.getpid()
SLOW = 30.0  # deadline of correctness calls (a loaded 2-core machine, a debug build)
CHILDREN = []


# ------------------------------------------------------------------------------ helpers


def run_cli(*args):
    p = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, f"failpatch {' '.join(map(str, args))} failed:\n{p.stdout}\n{p.stderr}"
    return p.stdout


def write_safetensors(path, tensors):
    header, blobs, off = {}, [], 0
    for name, arr in tensors.items():
        raw = np.ascontiguousarray(arr, dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(arr.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def read_safetensors(path):
    buf = open(path, "rb").read()
    (n,) = struct.unpack("<Q", buf[:8])
    header = json.loads(buf[8:8 + n])
    header.pop("__metadata__", None)
    dt = {"F32": "<f4", "I64": "<i8", "U32": "<u4", "I32": "<i4"}
    out = {}
    for name, info in header.items():
        b, e = info["data_offsets"]
        out[name] = np.frombuffer(buf[8 + n + b:8 + n + e], dt[info["dtype"]]).reshape(info["shape"])
    return out


def cli_v(reb, z, tag):
    """`failpatch patch` on z [H, d]: (v [H, A], route)."""
    hid, out = os.path.join(TMP, f"{tag}_z.safetensors"), os.path.join(TMP, f"{tag}_out.safetensors")
    write_safetensors(hid, {"action_hidden": z})
    run_cli("patch", "--reb", reb, "--hidden", hid, "--out", out)
    t = read_safetensors(out)
    return t["action"], int(t["route"].reshape(-1)[0])


class Sidecar:
    def __init__(self, reb, tag):
        self.service = f"failpatch-torchtest/{PID}/{tag}"
        self.log = open(os.path.join(TMP, f"{tag}.log"), "ab")
        self.proc = subprocess.Popen([BIN, "sidecar", "--reb", reb, "--service", self.service,
                                      "--max-rows", "50"], stdout=self.log, stderr=subprocess.STDOUT)
        CHILDREN.append(self.proc)
        t_end = time.monotonic() + 60
        while True:  # until the service exists and answers
            try:
                self.client = fp.FailPatchClient(self.service, max_rows=50, dim=D_OF[reb])
                break
            except fp.SidecarUnavailable:
                assert self.proc.poll() is None, f"sidecar exited: {open(self.log.name).read()[-2000:]}"
                assert time.monotonic() < t_end, "sidecar did not start"
                time.sleep(0.05)
        z = np.zeros((1, D_OF[reb]), np.float32)
        while self.client.patch(z, 1.0) is None:
            assert time.monotonic() < t_end, "sidecar did not answer"

    def stop(self):
        self.client.close()
        if self.proc.poll() is None:
            # SIGINT alone: iceoryx2 0.10 keeps only the last of its fetchable signals, so a
            # SIGCONT handled just after a SIGINT erases the termination request.
            self.proc.send_signal(signal.SIGINT)
            assert self.proc.wait(timeout=10) == 0


D_OF = {}
REBS = {}


def reb(tag, d, d_e, K, A, seed=3):
    if tag not in REBS:
        path = os.path.join(TMP, f"{tag}.safetensors")
        run_cli("init-reb", "--out", path, "--hidden-dim", d, "--expert-dim", d_e, "--experts", K,
                "--action-dim", A, "--seed", seed)
        REBS[tag] = path
        D_OF[path] = d
    return REBS[tag]


class TinyPolicy(torch.nn.Module):
    """Stands in for pi0.5: expert_in (identity) -> action_out_proj (the REB's W_v, b_v)."""

    def __init__(self, d, A, w=None, b=None):
        super().__init__()
        self.expert_in = torch.nn.Linear(d, d)
        self.action_out_proj = torch.nn.Linear(d, A)
        with torch.no_grad():
            self.expert_in.weight.copy_(torch.eye(d))
            self.expert_in.bias.zero_()
            if w is not None:
                self.action_out_proj.weight.copy_(torch.from_numpy(np.array(w)))
                self.action_out_proj.bias.copy_(torch.from_numpy(np.array(b)))

    def forward(self, z):
        return self.action_out_proj(self.expert_in(z))


def policy_for(path, dtype=torch.float32):
    t = read_safetensors(path)
    w, b = t["action_proj.weight"], t["action_proj.bias"]
    return TinyPolicy(w.shape[1], w.shape[0], w, b).to(dtype).eval()


def routed_inputs(client, d, rows, want_expert=True, want_null=True):
    """Random Z [rows, d] that the sidecar routes to an expert and to the Null route."""
    rng = np.random.default_rng(11)
    found = {}
    for i in range(400):
        z = (rng.standard_normal((rows, d)) * 0.7 + rng.standard_normal((1, d)) * (i % 7)).astype(np.float32)
        route = client.patch(z, SLOW)[1]
        key = "null" if route == 0 else "expert"
        found.setdefault(key, (z, route))
        if (not want_expert or "expert" in found) and (not want_null or "null" in found):
            return found
    raise AssertionError(f"no routes found: {list(found)}")


def unpatched(model, z):
    m = model.action_out_proj
    with torch.no_grad():
        return torch.nn.functional.linear(z.to(m.weight.dtype), m.weight, m.bias)


def assert_patch(got, base, want_v, want_base, what, tol=1e-3):
    """(got - base) ~ (want_v - want_base), relative to the patch's size (which must not be 0)."""
    p_got = np.asarray(got, np.float64) - np.asarray(base, np.float64)
    p_want = np.asarray(want_v, np.float64) - np.asarray(want_base, np.float64)
    scale = float(np.max(np.abs(p_want)))
    err = float(np.max(np.abs(p_got - p_want)))
    v_scale = float(np.max(np.abs(want_v)))
    assert scale > 1e-3 * v_scale, f"{what}: the patch is trivial ({scale:.3g} vs |v| {v_scale:.3g})"
    assert err <= tol * scale, f"{what}: patch differs by {err:.3g} > {tol} * {scale:.3g}"
    return err / scale


# ------------------------------------------------------------------------------ tests


def check_f32(tag, d, d_e, K, A, rows):
    path = reb(tag, d, d_e, K, A)
    sc = Sidecar(path, tag)
    try:
        model = policy_for(path)
        found = routed_inputs(sc.client, d, rows)
        (z_e, r_e), (z_n, _) = found["expert"], found["null"]
        z = torch.from_numpy(np.stack([z_e, z_n]))  # [2, H, d]: an expert element, a Null one
        with fph.attach(model, service=sc.service, deadline_s=SLOW, arm_on="expert_in") as h:
            assert h.attached and len(model.action_out_proj._forward_hooks) == 1
            with torch.no_grad():
                out = model(z)
            assert out.shape == (2, rows, A) and out.dtype == torch.float32
            # bit for bit the sidecar's v for the same Z (another client)
            v_e, route_e, _ = sc.client.patch(z_e, SLOW)
            v_n, route_n, _ = sc.client.patch(z_n, SLOW)
            assert route_e == r_e and route_n == 0
            assert np.array_equal(out[0].numpy(), v_e), f"{tag}: expert element differs from the sidecar's v"
            assert np.array_equal(out[1].numpy(), v_n), f"{tag}: Null element differs from the sidecar's v"
            # the patch against `failpatch patch` (v - v_base), and the Null element unchanged
            base = unpatched(model, z).numpy()
            cv_e, cr_e = cli_v(path, z_e, f"{tag}_e")
            assert cr_e == r_e
            rel = assert_patch(out[0].numpy(), base[0], cv_e, base[0], f"{tag} expert patch")
            cv_n, cr_n = cli_v(path, z_n, f"{tag}_n")
            assert cr_n == 0
            null_err = float(np.max(np.abs(out[1].numpy() - base[1])))
            assert null_err <= 1e-5 * max(1.0, float(np.max(np.abs(base[1])))), f"{tag}: Null route changed v by {null_err}"
            st = h.stats
            assert (st.calls, st.requests, st.patched, st.unpatched, st.arms) == (1, 2, 2, 0, 1), st
            assert st.last_routes == [r_e, 0], st.last_routes
            # [H, d] input (one element), and the kwargs form of the call
            with torch.no_grad():
                one = model.action_out_proj(input=z[0])
            assert one.shape == (rows, A) and np.array_equal(one.numpy(), v_e)
            assert h.stats.patched == 3
            # hook overhead at these dims, from Python (informational)
            times = []
            with torch.no_grad():
                for _ in range(30):
                    t0 = time.perf_counter()
                    model(z[:1])
                    times.append(time.perf_counter() - t0)
            print(f"[{tag}] d={d} A={A} H={rows}: hooked output == sidecar v bit for bit; patch vs "
                  f"`failpatch patch` rel err {rel:.2e}; Null element unchanged ({null_err:.1e}); "
                  f"hooked forward (1 element, route {r_e}) p50 {np.median(times) * 1e6:.0f} us")
        assert not model.action_out_proj._forward_hooks and not model.expert_in._forward_pre_hooks
    finally:
        sc.stop()


def test_f32_small():
    check_f32("small", 64, 32, 4, 8, rows=10)


def test_f32_paper_dims():
    check_f32("paper", 1024, 704, 8, 32, rows=50)


def test_stopped_sidecar():
    path = reb("small", 64, 32, 4, 8)
    sc = Sidecar(path, "stop")
    try:
        model = policy_for(path)
        z_e, r_e = routed_inputs(sc.client, 64, 50, want_null=False)["expert"]
        z = torch.from_numpy(z_e)[None]
        deadline = 0.002
        # The hook's own time: forward hooks run in registration order, after the Linear.
        marks = []
        first = model.action_out_proj.register_forward_hook(lambda *a: marks.append(time.monotonic()))
        h = fph.attach(model, service=sc.service, deadline_s=deadline, arm_on=model.expert_in)
        last = model.action_out_proj.register_forward_hook(lambda *a: marks.append(time.monotonic()))
        with torch.no_grad():
            patched = model(z)
        # (on a loaded machine the first call may miss 2 ms: retry a few times)
        for _ in range(50):
            if h.stats.patched:
                break
            with torch.no_grad():
                patched = model(z)
        assert h.stats.patched >= 1, h.stats
        base = unpatched(model, z)
        assert not torch.equal(patched, base)
        sc.proc.send_signal(signal.SIGSTOP)
        misses0 = h.stats.misses
        over = []
        for _ in range(30):
            marks.clear()
            with torch.no_grad():
                out = model(z)
            over.append(marks[1] - marks[0] - deadline)
            assert torch.equal(out, base), "a miss must return the module's own output"
            assert h.stats.last_routes == [-1]
        assert h.stats.misses - misses0 == 30, h.stats
        over_us = np.array(over) * 1e6
        # The deadline itself is polled (test_client.py and the benchmark time the client's
        # deadline; the hook adds the copy of Z and its bookkeeping). On a loaded 2-core
        # machine a preempted poller comes back a scheduler slice (~4 ms) late, so only an
        # overshoot no scheduler explains fails here: a sleep to a longer deadline.
        assert over_us.max() < 50e3, f"overshoot max {over_us.max():.0f} us"
        # One deadline per forward call, shared by the batch: 4 elements do not take 4x.
        h.deadline_s = 0.025
        zb = z.expand(4, -1, -1)
        m0 = h.stats.misses
        t0 = time.monotonic()
        with torch.no_grad():
            outb = model(zb)
        batch_s = time.monotonic() - t0
        assert torch.equal(outb, base.expand(4, -1, -1)) and h.stats.misses - m0 == 4, h.stats
        assert batch_s < 2 * h.deadline_s, f"a batch of 4 took {batch_s * 1e3:.1f} ms at a 25 ms deadline"
        h.deadline_s = deadline
        first.remove()
        last.remove()
        sc.proc.send_signal(signal.SIGCONT)
        t_end = time.monotonic() + 30
        p0 = h.stats.patched
        while h.stats.patched == p0:
            assert time.monotonic() < t_end, "no patch after SIGCONT"
            with torch.no_grad():
                out = model(z)
        assert torch.equal(out, patched)
        print(f"[stop] SIGSTOP: 30 forwards at a {deadline * 1e3:.0f} ms deadline gave the unpatched "
              f"output, misses counted; the hook's time - deadline: p50 {np.percentile(over_us, 50):.0f} us, "
              f"p99 {np.percentile(over_us, 99):.0f} us, max {over_us.max():.0f} us (load average "
              f"{os.getloadavg()[0]:.2f}); a batch of 4 at 25 ms: {batch_s * 1e3:.1f} ms, 4 misses; "
              f"after SIGCONT patched again; {h.stats}")
        h.remove()
    finally:
        sc.stop()


def test_bf16():
    path = reb("small", 64, 32, 4, 8)
    sc = Sidecar(path, "bf16")
    try:
        for dtype in (torch.bfloat16, torch.float16):
            model = policy_for(path, dtype)
            found = routed_inputs(sc.client, 64, 50)
            z = torch.from_numpy(np.stack([found["expert"][0], found["null"][0]])).to(dtype)
            with fph.attach(model, service=sc.service, deadline_s=SLOW) as h:  # verify at 16-bit tolerance
                with torch.no_grad():
                    out = model(z)
            assert out.dtype == dtype and out.shape == (2, 50, 8)
            assert h.stats.patched == 2, h.stats
            for b in range(2):
                v, _, _ = sc.client.patch(z[b].float().numpy(), SLOW)
                want = torch.from_numpy(v).to(dtype)
                assert torch.equal(out[b], want), f"{dtype} element {b}: not the sidecar's v cast to {dtype}"
            # the expert element's patch, on the f32 scale: vs `failpatch patch` of the same Z
            base = unpatched(model, z).float().numpy()
            cv, _ = cli_v(path, z[0].float().numpy(), f"bf16_{dtype}")
            v_scale = float(np.max(np.abs(cv)))
            err = float(np.max(np.abs(out[0].float().numpy() - cv)))
            eps = 2 ** -8 if dtype == torch.bfloat16 else 2 ** -11
            assert err <= eps * v_scale, f"{dtype}: |out - v| {err:.3g} > {eps:.3g} * {v_scale:.3g}"
            print(f"[bf16] {dtype}: output dtype kept, == sidecar v({dtype} Z as f32) cast back; "
                  f"|out - `failpatch patch` v| = {err:.2e} (v scale {v_scale:.2f})")
    finally:
        sc.stop()


def test_rejected():
    path = reb("small", 64, 32, 4, 8)
    sc = Sidecar(path, "rej")
    try:
        model = policy_for(path)
        z_e, r_e = routed_inputs(sc.client, 64, 20, want_null=False)["expert"]
        z = torch.from_numpy(np.stack([z_e, z_e]))
        z[1, 3, 5] = float("nan")
        with fph.attach(model, service=sc.service, deadline_s=SLOW) as h:
            with torch.inference_mode():  # the partial-batch path on inference tensors
                out = model(z)
        st = h.stats
        assert (st.requests, st.patched, st.rejected, st.misses, st.errors) == (2, 1, 1, 0, 0), st
        assert st.last_routes == [r_e, -1] and "FP_STATUS_NON_FINITE" in st.last_error, st
        assert np.array_equal(out[0].numpy(), sc.client.patch(z_e, SLOW)[0])
        base = unpatched(model, z)
        assert torch.equal(torch.isnan(out[1]), torch.isnan(base[1]))
        assert torch.equal(torch.nan_to_num(out[1]), torch.nan_to_num(base[1]))
        print(f"[rejected] NaN element kept unpatched and counted ({st.last_error}); the other patched")
    finally:
        sc.stop()


def test_verify():
    path = reb("small", 64, 32, 4, 8)
    sc = Sidecar(path, "verify")
    try:
        other = TinyPolicy(64, 8).eval()  # random action_out_proj weights
        try:
            fph.attach(other, service=sc.service)
            raise AssertionError("attach must refuse a REB whose action_proj is not the module's")
        except ValueError as e:
            assert "not this module's weights" in str(e), e
        t = read_safetensors(path)
        wide = TinyPolicy(64, 9, np.vstack([t["action_proj.weight"], t["action_proj.weight"][:1]]),
                          np.concatenate([t["action_proj.bias"], [0.0]]).astype(np.float32))
        try:
            fph.attach(wide, service=sc.service)
            raise AssertionError("attach must refuse A != out_features")
        except ValueError as e:
            assert "A = 8" in str(e), e
        try:
            fph.attach(TinyPolicy(32, 8), service=sc.service)
            raise AssertionError("attach must refuse another hidden width")
        except ValueError as e:
            assert "another hidden width" in str(e), e
        try:
            fph.attach(other.action_out_proj, service=sc.service, arm_on="expert_in")
            raise AssertionError("arm_on by name needs the model")
        except ValueError:
            pass
        # verify=False skips the probe: the hook then returns whatever the sidecar says
        h = fph.attach(other, service=sc.service, verify=False)
        h.remove()
    finally:
        sc.stop()
    # a REB without action_proj: refused, unless use_hidden=True
    bare = os.path.join(TMP, "bare.safetensors")
    run_cli("init-reb", "--out", bare, "--hidden-dim", 64, "--expert-dim", 32, "--experts", 4,
            "--action-dim", 0, "--seed", 3)
    D_OF[bare] = 64
    sc = Sidecar(bare, "bare")
    try:
        model = TinyPolicy(64, 8).eval()
        try:
            fph.attach(model, service=sc.service)
            raise AssertionError("attach must refuse a REB without action_proj")
        except ValueError as e:
            assert "no action_proj" in str(e), e
        z_e, r_e = routed_inputs(sc.client, 64, 50, want_null=False)["expert"]
        with fph.attach(model, service=sc.service, deadline_s=SLOW, use_hidden=True) as h:
            with torch.no_grad():
                out = model(torch.from_numpy(z_e)[None])
        assert h.stats.patched == 1 and h.stats.last_routes == [r_e], h.stats
        _, _, _, zp = sc.client.patch(z_e, SLOW, return_hidden=True)
        want = unpatched(model, torch.from_numpy(zp))
        assert torch.equal(out[0], want), "use_hidden: output must be action_out_proj(Z')"
        assert not torch.equal(out[0], unpatched(model, torch.from_numpy(z_e)))
        print("[verify] refused: foreign action_proj weights, A mismatch, d mismatch, no action_proj; "
              "use_hidden=True applies the module to Z'")
    finally:
        sc.stop()


def test_remove_and_compile():
    path = reb("small", 64, 32, 4, 8)
    sc = Sidecar(path, "remove")
    try:
        model = policy_for(path)
        z_e, _ = routed_inputs(sc.client, 64, 50, want_null=False)["expert"]
        z = torch.from_numpy(z_e)[None]
        base = unpatched(model, z)
        h = fph.attach(model, service=sc.service, deadline_s=SLOW, arm_on="expert_in")
        with torch.no_grad():
            patched = model(z)
        assert not torch.equal(patched, base)
        h.enabled = False
        with torch.no_grad():
            assert torch.equal(model(z), base)
        h.enabled = True
        # torch.compile: the hook is excluded from tracing and still patches
        compiled = torch.compile(model, backend="eager")
        with torch.no_grad():
            c = compiled(z)
        assert torch.equal(c, patched), "torch.compile(backend='eager'): not patched"
        client = h.client
        h.remove()
        assert not h.attached and h.client is None
        assert not model.action_out_proj._forward_hooks and not model.expert_in._forward_pre_hooks
        assert "_client" not in client.__dict__, "remove() must close the client it opened"
        with torch.no_grad():
            assert torch.equal(model(z), base)
        h.remove()  # twice is fine
        # a client of the caller's: used, not closed
        own = fp.FailPatchClient(sc.service, max_rows=50, dim=64)
        with fph.attach(model, client=own, deadline_s=SLOW):
            with torch.no_grad():
                assert torch.equal(model(z), patched)
        assert own.patch(z_e, SLOW) is not None
        own.close()
        print("[remove] enabled=False, remove() (hooks gone, client closed), a caller's client kept; "
              "torch.compile(backend='eager') patched")
    finally:
        sc.stop()


def test_cuda():
    if not torch.cuda.is_available():
        print("[cuda] not available here: skipped")
        return
    path = reb("paper", 1024, 704, 8, 32)
    sc = Sidecar(path, "cuda")
    try:
        for dtype in (torch.float32, torch.bfloat16):
            model = policy_for(path, dtype).cuda()
            z_e, r_e = routed_inputs(sc.client, 1024, 50, want_null=False)["expert"]
            z = torch.from_numpy(z_e)[None].cuda().to(dtype)
            with fph.attach(model, service=sc.service, deadline_s=SLOW, arm_on="expert_in") as h:
                with torch.no_grad():
                    out = model(z)
            assert out.device == z.device and out.dtype == dtype and h.stats.patched == 1
            v, _, _ = sc.client.patch(z[0].float().cpu().numpy(), SLOW)
            assert torch.equal(out[0].cpu(), torch.from_numpy(v).to(dtype))
        print(f"[cuda] {torch.cuda.get_device_name()}: f32 and bf16 on the GPU patched")
    finally:
        sc.stop()


TESTS = [test_f32_small, test_f32_paper_dims, test_stopped_sidecar, test_bf16, test_rejected,
         test_verify, test_remove_and_compile, test_cuda]


def main():
    assert os.path.exists(BIN), f"{BIN} not found: build it or set FAILPATCH_BIN"
    print(f"torch {torch.__version__}, failpatch.torch_hook from {fph.__file__}, sidecar {BIN}")
    failed = []
    try:
        only = sys.argv[1:]
        for t in TESTS:
            if only and t.__name__ not in only:
                continue
            try:
                t()
                print(f"PASS {t.__name__}")
            except Exception:
                traceback.print_exc()
                print(f"FAIL {t.__name__}")
                failed.append(t.__name__)
    finally:
        for p in CHILDREN:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()
        if not failed:
            shutil.rmtree(TMP, ignore_errors=True)
        else:
            print(f"(logs and files kept in {TMP})")
    print(f"{len(failed)} failed" if failed else "all passed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
