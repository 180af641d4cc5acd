#!/usr/bin/env python3
"""End-to-end test of the failpatch Python package (failpatch.shm) against a real `failpatch sidecar`.

Run:  .venv/bin/python examples/python/test_client.py
      FAILPATCH_BIN=target/release/failpatch .venv/bin/python examples/python/test_client.py
Exit code 0 when every check passes. Needs numpy and iceoryx2==0.10.0.

What it checks, per REB (small dims d=64, d_e=32, K=4, A=8, and the default 1024 dims):
  * no sidecar yet -> FailPatchClient raises SidecarUnavailable;
  * v / route / probs (and Z' with return_hidden) equal `failpatch patch` on the same REB and
    hidden states (1e-5 relative to each tensor's scale);
  * malformed requests (wrong dim, rows disagreeing with the payload, rows out of range, NaN,
    Inf, version 2, unknown flag) get the right error status and the sidecar keeps serving;
  * SIGKILL of the sidecar: patch(..., deadline_s=0.2) returns None in < 0.5 s, no hang;
  * a restarted sidecar serves the *same* client object again;
  * SIGINT / SIGTERM: the sidecar exits 0 (also right after start: test_signal_at_start).
Plus: the round-trip time of 50x1024 requests (p50/p99 over FP_RTT_CALLS calls, default 500)
with the default REB and with a thin one (d_e=8, K=1: transport cost rather than compute), and
the action-chunk subscriber against a publisher process and `failpatch run --publish`.
Run a subset by name: test_client.py test_small test_action_chunks
"""

if not __debug__:
    raise SystemExit("these checks are asserts: run without -O / PYTHONOPTIMIZE")

import ctypes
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

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))

import iceoryx2 as iox2  # noqa: E402

import failpatch.shm as fp  # noqa: E402  (the installed package: pip install ./python)

iox2.set_log_level_from_env_or(iox2.LogLevel.Error)  # hides "No config file was loaded"

BIN = os.environ.get("FAILPATCH_BIN") or os.path.join(ROOT, "target", "debug", "failpatch")
TMP = tempfile.mkdtemp(prefix="failpatch_pyclient_")
PID = os.getpid()
SLOW = 60.0  # deadline for correctness calls (a debug build patches 50x1024 slowly)
CHILDREN = []  # every process we start, so a failing test never leaves one behind


# ------------------------------------------------------------------------------ helpers


def run_cli(*args, timeout=300):
    p = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise AssertionError(f"failpatch {' '.join(map(str, args))} failed ({p.returncode}):\n"
                             f"{p.stdout}\n{p.stderr}")
    return p.stdout


_ST_DTYPES = {"F32": ("<f4", 4), "I64": ("<i8", 8), "BOOL": ("|b1", 1)}


def write_safetensors(path, tensors):
    """tensors: {name: (dtype, array)} with dtype in F32, I64, BOOL."""
    header, blobs, off = {}, [], 0
    for name, (dt, arr) in tensors.items():
        raw = np.ascontiguousarray(arr, dtype=_ST_DTYPES[dt][0]).tobytes()
        header[name] = {"dtype": dt, "shape": list(np.shape(arr)), "data_offsets": [off, off + len(raw)]}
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
    out = {}
    for name, info in header.items():
        b, e = info["data_offsets"]
        out[name] = np.frombuffer(buf[8 + n + b:8 + n + e], _ST_DTYPES[info["dtype"]][0]).reshape(info["shape"])
    return out


def close(got, want, what):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    assert got.shape == want.shape, f"{what}: shape {got.shape} != {want.shape}"
    scale = max(1.0, float(np.max(np.abs(want)))) if want.size else 1.0
    err = float(np.max(np.abs(got - want))) if want.size else 0.0
    assert err <= 1e-5 * scale, f"{what}: max |diff| {err:.3g} > 1e-5 * {scale:.3g}"


def cli_patch(reb, z, tag):
    """`failpatch patch` on hidden states z [H, d] -> its output tensors."""
    hid = os.path.join(TMP, f"{tag}_hidden.safetensors")
    out = os.path.join(TMP, f"{tag}_out.safetensors")
    write_safetensors(hid, {"action_hidden": ("F32", z)})
    run_cli("patch", "--reb", reb, "--hidden", hid, "--out", out)
    return read_safetensors(out)


class Sidecar:
    def __init__(self, reb, service, max_rows=50):
        self.args = [BIN, "sidecar", "--reb", reb, "--service", service, "--max-rows", str(max_rows)]
        self.log = open(os.path.join(TMP, service.replace("/", "_") + ".log"), "ab")
        self.proc = subprocess.Popen(self.args, stdout=self.log, stderr=subprocess.STDOUT)
        CHILDREN.append(self.proc)

    def alive(self):
        return self.proc.poll() is None

    def log_tail(self):
        self.log.flush()
        with open(self.log.name, "rb") as f:
            return f.read()[-3000:].decode(errors="replace")


def open_client(service, dim, sidecar, timeout=60.0):
    """Retries opening until the sidecar has created its service."""
    t_end = time.monotonic() + timeout
    while True:
        try:
            return fp.FailPatchClient(service, max_rows=50, dim=dim)
        except fp.SidecarUnavailable:
            assert sidecar.alive(), f"sidecar exited ({sidecar.proc.returncode}):\n{sidecar.log_tail()}"
            assert time.monotonic() < t_end, "sidecar did not create its service in time"
            time.sleep(0.05)


def wait_served(client, z, sidecar, timeout=60.0):
    """Retries a request until the (re)started sidecar answers it."""
    t_end = time.monotonic() + timeout
    while True:
        res = client.patch(z, 1.0)
        if res is not None:
            return res
        assert sidecar.alive(), f"sidecar exited ({sidecar.proc.returncode}):\n{sidecar.log_tail()}"
        assert time.monotonic() < t_end, "sidecar did not answer in time"
        time.sleep(0.05)


def check_against_cli(client, reb, z, tag, K):
    want = cli_patch(reb, z, tag)
    v, route, probs = client.patch(z, SLOW)
    v2, route2, probs2, zp = client.patch(z, SLOW, return_hidden=True)
    assert route == int(want["route"].reshape(-1)[0]) == route2, f"{tag}: route {route} vs {want['route']}"
    assert probs.shape == (K + 1,) and np.array_equal(probs, probs2), f"{tag}: probs shape/stability"
    close(probs, want["probs"], f"{tag} probs")
    assert all(p == 0.0 for p in client.last_response.probs[K + 1:]), "probs past K+1 must be 0"
    close(v, want["action"], f"{tag} v")
    assert np.array_equal(v, v2), f"{tag}: v differs with return_hidden"
    close(zp, want["patched_hidden"], f"{tag} Z'")
    # the patch itself, on its own scale (dZ is a few % of Z'): zero on the Null route
    z2 = np.asarray(z, dtype=np.float32).reshape(zp.shape)
    close(zp - z2, want["patched_hidden"].reshape(zp.shape) - z2, f"{tag} dZ")
    assert v.dtype == np.float32 and zp.dtype == np.float32
    return route


def status_of(client, payload, **hdr):
    res = client.request(payload, SLOW, **hdr)
    assert res is not None, f"no answer to malformed request {hdr}"
    header, data = res
    assert data.size == 0, f"error response carries {data.size} floats"
    return header.status


def measure_rtt(client, z, tag):
    """Round trip of patch(z) from Python: p50/p99/p99.9/max over FP_RTT_CALLS calls."""
    n_calls = int(os.environ.get("FP_RTT_CALLS", "500"))
    budget = float(os.environ.get("FP_RTT_BUDGET_S", "120"))
    for _ in range(5):
        client.patch(z, SLOW)
    rtt, comp = [], []
    t_stop = time.monotonic() + budget
    while len(rtt) < n_calls and time.monotonic() < t_stop:
        t0 = time.perf_counter_ns()
        res = client.patch(z, SLOW)
        rtt.append(time.perf_counter_ns() - t0)
        assert res is not None
        comp.append(client.last_response.compute_ns)
    rtt, comp = np.array(rtt) / 1e3, np.array(comp) / 1e3
    over = rtt - comp
    q = lambda a, p: float(np.percentile(a, p))
    print(f"[{tag}] round trip {z.shape[0]}x{z.shape[1]} from Python, {len(rtt)} calls, sidecar {BIN}: "
          f"p50 {q(rtt, 50):.0f} us, p99 {q(rtt, 99):.0f} us, p99.9 {q(rtt, 99.9):.0f} us, max {rtt.max():.0f} us")
    print(f"[{tag}]   sidecar compute_ns: p50 {q(comp, 50):.0f} us, p99 {q(comp, 99):.0f} us; "
          f"transport + Python client (rtt - compute): p50 {q(over, 50):.0f} us, p99 {q(over, 99):.0f} us")


def test_rtt_thin():
    """50x1024 round trip with a thin REB (d_e=8, K=1): measures transport, not the experts."""
    reb = os.path.join(TMP, "thin.safetensors")
    run_cli("init-reb", "--out", reb, "--hidden-dim", 1024, "--expert-dim", 8, "--experts", 1,
            "--action-dim", 32, "--seed", 4)
    service = f"failpatch-pytest/{PID}/thin"
    sc = Sidecar(reb, service)
    client = open_client(service, 1024, sc)
    z = (np.random.default_rng(1).standard_normal((50, 1024)) * 0.7).astype(np.float32)
    wait_served(client, z, sc)
    measure_rtt(client, z, "thin")
    sc.proc.send_signal(signal.SIGINT)
    assert sc.proc.wait(timeout=10) == 0
    client.close()


# ------------------------------------------------------------------------------ the runs


def run_reb(tag, d, d_e, K, A, timing=False):
    reb = os.path.join(TMP, f"{tag}.safetensors")
    init = ["init-reb", "--out", reb, "--seed", "3"]
    if d is not None:
        init += ["--hidden-dim", d, "--expert-dim", d_e, "--experts", K, "--action-dim", A]
    run_cli(*init)
    d, K, A = d or 1024, K or 8, A or 32
    service = f"failpatch-pytest/{PID}/{tag}"
    rng = np.random.default_rng(11)
    zs = {rows: (rng.standard_normal((rows, d)) * 0.7).astype(np.float32) for rows in (50, 1, 17)}
    z = zs[50]

    try:
        fp.FailPatchClient(service, max_rows=50, dim=d)
        raise AssertionError("opening a never-started service must raise SidecarUnavailable")
    except fp.SidecarUnavailable:
        pass

    sc = Sidecar(reb, service)
    client = open_client(service, d, sc)
    wait_served(client, z, sc)
    print(f"[{tag}] sidecar up (d={d}, K={K}, A={A})")

    # ---- the same answers as `failpatch patch`
    routes = set()
    for rows, zr in zs.items():
        routes.add(check_against_cli(client, reb, zr, f"{tag}_rows{rows}", K))
    # a [1, H, d] array is accepted too, and a float64 one is converted
    v3, _, _ = client.patch(z[None].astype(np.float64), SLOW)
    close(v3, client.patch(z, SLOW)[0], f"{tag} [1,H,d] input")
    # several routes: push Z along different directions until the router picks others;
    # the first Z of each new route is checked against `failpatch patch` too
    for s in range(12):
        zz = (z + rng.standard_normal((1, d)).astype(np.float32) * (s + 1)).astype(np.float32)
        route = client.patch(zz, SLOW)[1]
        if route not in routes:
            check_against_cli(client, reb, zz, f"{tag}_route{route}", K)
            routes.add(route)
    experts = sorted(r for r in routes if r > 0)
    if not experts:
        raise AssertionError(f"{tag}: no expert route was exercised (routes seen {sorted(routes)})")
    print(f"[{tag}] matches `failpatch patch` (rows 50/1/17, return_hidden, expert routes {experts}); routes seen {sorted(routes)}")

    # ---- malformed requests: an error status, and the sidecar keeps serving
    good = client.patch(z, SLOW)
    nan = z.copy()
    nan[7, 3] = np.nan
    inf = z.copy()
    inf[0, 0] = np.inf
    cases = [
        ("wrong dim", zs[17][:, : d - 1], dict(dim=d - 1), 5),
        ("rows > payload", z[:9], dict(rows=10), 5),
        ("rows < payload", z[:10], dict(rows=9), 5),
        ("rows 0", np.zeros((0, d), np.float32), dict(rows=0), 2),
        ("rows > max_rows", z, dict(rows=51), 2),
        ("NaN", nan, {}, 6),
        ("Inf", inf, {}, 6),
        ("version 2", z, dict(version=2), 4),
        ("version 0", z, dict(version=0), 4),
        ("unknown flag", z, dict(flags=2), 4),
    ]
    for name, payload, hdr, want in cases:
        st = status_of(client, payload, **hdr)
        assert st == want, f"{tag} {name}: status {st} ({fp.STATUS_NAMES.get(st)}), expected {want} ({fp.STATUS_NAMES[want]})"
        again = client.patch(z, SLOW)
        assert again is not None and np.array_equal(again[0], good[0]), f"{tag}: not serving after {name}"
    try:
        client.patch(nan, SLOW)
        raise AssertionError("patch() must raise PatchRejected on NaN")
    except fp.PatchRejected as e:
        assert e.status == 6 and e.status_name == "FP_STATUS_NON_FINITE", e
    assert sc.alive()
    print(f"[{tag}] malformed requests rejected with statuses {[c[3] for c in cases]}; still serving")

    # ---- arm(): wakes the sidecar ahead of the request; the answer is the same. A stopped
    # sidecar (SIGSTOP) misses short deadlines with None and, resumed, serves again.
    client.arm()
    armed = client.patch(z, SLOW)
    assert armed is not None and np.array_equal(armed[0], good[0]), f"{tag}: arm() changed the answer"
    # loan() + send_loaned(): Z written straight into shared memory, the same answer.
    view = client.loan(z.shape[0])
    assert view.shape == z.shape and view.dtype == np.float32 and view.flags.writeable
    view[:] = z
    loaned = client.send_loaned(SLOW)
    assert loaned is not None and np.array_equal(loaned[0], good[0]), f"{tag}: loaned request answered differently"
    # The sent loan's memory is iceoryx2's again (a later request may use it): the view
    # must not write into it any more.
    assert not view.flags.writeable, f"{tag}: a sent loan's view is still writable"
    try:
        view[0, 0] = 1.0
        raise AssertionError("writing through a sent loan's view must raise")
    except ValueError:
        pass
    stale = client.loan(z.shape[0])
    fresh = client.loan(z.shape[0])  # a new loan releases the unsent one: read-only view
    assert not stale.flags.writeable, f"{tag}: a released loan's view is still writable"
    fresh[:] = z
    again = client.send_loaned(SLOW)
    assert again is not None and np.array_equal(again[0], good[0]), f"{tag}: second loan"
    try:
        client.send_loaned(SLOW)
        raise AssertionError("send_loaned() without a loan must raise")
    except ValueError:
        pass
    sc.proc.send_signal(signal.SIGSTOP)
    for _ in range(12):
        assert client.patch(z, 0.001) is None, "a stopped sidecar cannot answer"
    sc.proc.send_signal(signal.SIGCONT)
    res = wait_served(client, z, sc)
    close(res[0], good[0], f"{tag} v after SIGCONT")
    print(f"[{tag}] arm() then patch, and loan() + send_loaned(): same answer; stopped sidecar: None at 1 ms deadlines, served after SIGCONT")

    if timing:
        measure_rtt(client, z, tag)

    # ---- SIGKILL: no hang, None at the deadline
    sc.proc.kill()
    sc.proc.wait()
    for i in range(6):  # more than max_active_requests_per_client (4) in flight to the dead server
        t0 = time.monotonic()
        res = client.patch(z, 0.2)
        dt = time.monotonic() - t0
        assert res is None, "a killed sidecar cannot answer"
        assert dt < 0.5, f"patch after SIGKILL took {dt:.3f} s"
    print(f"[{tag}] after SIGKILL: patch(deadline 0.2 s) -> None in < 0.5 s (misses={client.misses})")

    # ---- restart: the same client object is served again
    sc = Sidecar(reb, service)
    t0 = time.monotonic()
    res = wait_served(client, z, sc)
    close(res[0], good[0], f"{tag} v after restart")
    assert client.patch(z, SLOW) is not None
    print(f"[{tag}] restarted sidecar serves the same client object again ({time.monotonic() - t0:.2f} s)")

    # ---- SIGINT: clean exit 0
    sc.proc.send_signal(signal.SIGINT)
    try:
        rc = sc.proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        raise AssertionError("sidecar did not exit within 10 s of SIGINT")
    assert rc == 0, f"sidecar exited {rc} on SIGINT:\n{sc.log_tail()}"
    # gone for good: with no server left, patch returns None at once (no wait for the deadline)
    t0 = time.monotonic()
    assert client.patch(z, 0.2) is None and time.monotonic() - t0 < 0.5
    print(f"[{tag}] SIGINT -> exit 0; then patch() -> None at once (no server connected)")

    # ---- and after a clean exit, a new sidecar serves the same client again
    sc = Sidecar(reb, service)
    res = wait_served(client, z, sc)
    close(res[0], good[0], f"{tag} v after clean restart")
    # (a signal in the sidecar's first loop iteration is test_signal_at_start's subject, not this one's)
    time.sleep(0.3)
    sc.proc.send_signal(signal.SIGTERM)
    rc = sc.proc.wait(timeout=10)
    assert rc == 0, f"sidecar exited {rc} on SIGTERM:\n{sc.log_tail()}"
    client.close()
    print(f"[{tag}] restart after a clean exit serves the same client; SIGTERM -> exit 0")


def test_deadline_is_kept():
    """An answer taken after its deadline is a miss (None), never a late result: with
    budgets below and around the round trip, no result may come back after its deadline
    (beyond the return itself; a preemption right after the last look at the clock is
    allowed once per hundred calls)."""
    reb = os.path.join(TMP, "deadline.safetensors")
    run_cli("init-reb", "--out", reb, "--hidden-dim", 256, "--expert-dim", 64, "--experts", 2,
            "--action-dim", 8, "--seed", 5)
    service = f"failpatch-pytest/{PID}/deadline"
    sc = Sidecar(reb, service)
    client = open_client(service, 256, sc)
    z = (np.random.default_rng(2).standard_normal((50, 256)) * 0.7).astype(np.float32)
    wait_served(client, z, sc)
    slack = 200e-6  # the return after the clock's last look
    report = []
    for budget in (50e-6, 150e-6, 300e-6, 1e-3):
        calls, ok, late = 300, 0, []
        for _ in range(calls):
            t0 = time.monotonic()
            res = client.patch(z, budget)
            took = time.monotonic() - t0
            if res is not None:
                ok += 1
                if took > budget + slack:
                    late.append(took)
        assert len(late) <= calls // 100, (
            f"budget {budget * 1e6:.0f} us: {len(late)} of {ok} OK results came back late "
            f"(worst {max(late) * 1e6:.0f} us)")
        report.append(f"{budget * 1e6:.0f} us: {ok}/{calls} OK, {len(late)} late")
    assert client.patch(z, SLOW) is not None, "still served after the misses"
    sc.proc.send_signal(signal.SIGINT)
    assert sc.proc.wait(timeout=10) == 0
    client.close()
    print(f"[deadline] {'; '.join(report)}")


def test_small():
    run_reb("small", 64, 32, 4, 8)


def test_default_dims():
    run_reb("d1024", None, None, None, None, timing=True)


_PUBLISHER = r"""
import ctypes, sys
import numpy as np, iceoryx2 as iox2
import failpatch.shm as fp
iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
pub = (node.service_builder(iox2.ServiceName.new(sys.argv[2])).publish_subscribe(iox2.Slice[ctypes.c_float])
       .user_header(fp.ActionChunk).open_or_create().publisher_builder().initial_max_slice_len(50 * 7).create())
print("ready", flush=True)
for line in sys.stdin:  # one chunk per line: "seq rows"
    seq, rows = map(int, line.split())
    s = pub.loan_slice_uninit(rows * 7)
    h = fp.ActionChunk.from_address(s.user_header_ptr)
    h.version, h.seq, h.episode, h.chunk, h.rows, h.action_dim, h.n_exec = 1, seq, 42, seq, rows, 7, 25
    for i in range(16):
        h.routes[i] = i % 3 if i < 10 else 255
    h.t_obs_ns, h.t_ready_ns = 1000 + seq, 2000 + seq
    a = np.ctypeslib.as_array((ctypes.c_float * (rows * 7)).from_address(s.payload_ptr))
    a[:] = np.arange(rows * 7, dtype=np.float32) + seq
    s.assume_init().send()
    print("sent", seq, flush=True)
"""


def test_action_chunks():
    """ActionChunkSubscriber against a publisher in another process, then `failpatch run --publish`."""
    service = f"failpatch-pytest/{PID}/actions"
    with fp.ActionChunkSubscriber(service) as sub:
        assert sub.receive(0.05) is None
        pub = subprocess.Popen([sys.executable, "-c", _PUBLISHER, HERE, service], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
        CHILDREN.append(pub)
        assert pub.stdout.readline().strip() == "ready"
        def publish(seq, rows):
            pub.stdin.write(f"{seq} {rows}\n")
            pub.stdin.flush()
            assert pub.stdout.readline().split() == ["sent", str(seq)]

        def expect(seq, rows):
            got = sub.receive(5.0)
            assert got is not None, f"chunk {seq} did not arrive"
            h, actions = got
            assert (h.version, h.seq, h.episode, h.chunk, h.rows, h.action_dim, h.n_exec) == (1, seq, 42, seq, rows, 7, 25), h
            assert list(h.routes) == [i % 3 for i in range(10)] + [255] * 6, list(h.routes)
            assert (h.t_obs_ns, h.t_ready_ns) == (1000 + seq, 2000 + seq)
            assert actions.shape == (rows, 7) and actions.dtype == np.float32
            assert np.array_equal(actions.reshape(-1), np.arange(rows * 7, dtype=np.float32) + seq)

        publish(0, 50)
        expect(0, 50)
        publish(1, 3)
        publish(2, 50)
        expect(1, 3)
        expect(2, 50)
        # iceoryx2's default subscriber buffer holds 2 samples and overflows safely: a reader
        # that falls behind gets the newest chunks, the oldest unread one is dropped.
        for seq in (3, 4, 5):
            publish(seq, 50)
        expect(4, 50)
        expect(5, 50)
        t0 = time.monotonic()
        assert sub.receive(0.1) is None and 0.09 < time.monotonic() - t0 < 0.3
        pub.stdin.close()
        assert pub.wait(timeout=10) == 0
    print("[actions] chunks from a publisher process received in order (header + [rows, 7] actions); "
          "a reader that falls behind gets the newest 2")

    # The Rust ChunkPublisher, via `failpatch run --publish` (one chunk, then the process exits).
    pol = os.path.join(TMP, "policy_small")
    run_cli("export-test-policy", "--small", "--out", pol)
    m = json.load(open(os.path.join(pol, "policy.json")))
    rng = np.random.default_rng(5)
    obs = {}
    for name, spec in m["observation"].items():
        shape = spec["shape"]
        if spec["dtype"] == "f32":
            obs[name] = ("F32", rng.standard_normal(shape).astype(np.float32))
        elif spec["dtype"] == "i64":
            obs[name] = ("I64", rng.integers(0, 4, shape))
        else:
            obs[name] = ("BOOL", np.ones(shape, bool))
    obs_path = os.path.join(TMP, "obs.safetensors")
    write_safetensors(obs_path, obs)
    service = f"failpatch-pytest/{PID}/actions-run"
    out = os.path.join(TMP, "run_out.safetensors")
    with fp.ActionChunkSubscriber(service) as sub:  # subscribe first: the CLI publishes once
        run = subprocess.Popen([BIN, "run", "--policy", pol, "--obs", obs_path, "--out", out,
                                "--publish", service], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        CHILDREN.append(run)
        got = None
        while got is None and run.poll() is None:
            got = sub.try_receive()
        assert run.wait(timeout=300) == 0, run.stderr.read().decode()
        got = got or sub.receive(0.5)
    # `failpatch run --publish` opens its publisher before inference and lingers after
    # publishing: a sample lives in the publisher's shared memory, so a publisher that exits
    # at once takes it away before another process can map it.
    assert got is not None, "the chunk of `failpatch run --publish` did not reach the subscriber"
    header, actions = got
    want = read_safetensors(out)
    n = m["num_steps"]
    assert header.version == 1 and header.seq == 0, header
    assert (header.rows, header.action_dim) == (m["horizon"], len(m["robot_action_dims"])), header
    assert list(header.routes[:n]) == [int(r) for r in want["routes"]], (list(header.routes), want["routes"])
    assert all(r == 255 for r in header.routes[n:]), list(header.routes)
    close(actions, want["actions"], "published actions")
    print("[actions] chunk from the Rust publisher (`failpatch run --publish`) received and matches")


def test_signal_at_start():
    """SIGINT/SIGTERM as soon as the sidecar's service exists (before any request): exit 0.

    A sidecar is "up" for a client once the service exists; from then on a signal must lead
    to a clean shutdown, not the default action (death by signal)."""
    reb = os.path.join(TMP, "sig.safetensors")
    run_cli("init-reb", "--out", reb, "--hidden-dim", 64, "--expert-dim", 8, "--experts", 2,
            "--action-dim", 4)
    results = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        service = f"failpatch-pytest/{PID}/sig{int(sig)}"
        sc = Sidecar(reb, service)
        open_client(service, 64, sc).close()
        sc.proc.send_signal(sig)
        results[sig.name] = sc.proc.wait(timeout=10)
    assert all(rc == 0 for rc in results.values()), (
        f"sidecar exit codes on a signal right after it created its service: {results} (expected 0; "
        f"a negative code is death by the default signal action: the handlers are installed only at "
        f"the first node.wait(), ~100 ms after start)")
    print(f"[signals] SIGINT/SIGTERM right after start -> {results}")


def test_layouts():
    assert ctypes.sizeof(fp.PatchRequest) == 40
    assert ctypes.sizeof(fp.PatchResponse) == 104
    assert ctypes.sizeof(fp.ActionChunk) == 72
    assert fp.PatchRequest.type_name() == "failpatch::PatchRequest"
    assert fp.PatchResponse.type_name() == "failpatch::PatchResponse"
    assert fp.ActionChunk.type_name() == "failpatch::ActionChunk"
    offs = {n: getattr(fp.PatchRequest, n).offset for n, _ in fp.PatchRequest._fields_}
    assert offs == {"version": 0, "flags": 4, "seq": 8, "episode": 16, "chunk": 24, "step": 28,
                    "rows": 32, "dim": 36}, offs
    offs = {n: getattr(fp.PatchResponse, n).offset for n, _ in fp.PatchResponse._fields_}
    assert offs == {"version": 0, "status": 4, "seq": 8, "route": 16, "num_routes": 20, "probs": 24,
                    "rows": 88, "action_dim": 92, "flags": 96, "compute_ns": 100}, offs
    offs = {n: getattr(fp.ActionChunk, n).offset for n, _ in fp.ActionChunk._fields_}
    assert offs == {"version": 0, "flags": 4, "seq": 8, "episode": 16, "chunk": 24, "rows": 28,
                    "action_dim": 32, "n_exec": 36, "routes": 40, "t_obs_ns": 56, "t_ready_ns": 64}, offs
    print("[layouts] PatchRequest 40 / PatchResponse 104 / ActionChunk 72 bytes, offsets as in wire.rs")


TESTS = [test_layouts, test_small, test_action_chunks, test_signal_at_start, test_default_dims,
         test_rtt_thin, test_deadline_is_kept]


def main():
    assert os.path.exists(BIN), f"{BIN} not found: build it (cargo build -p failpatch) or set FAILPATCH_BIN"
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
