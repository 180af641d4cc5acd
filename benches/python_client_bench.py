#!/usr/bin/env python3
"""The Python client (failpatch.shm) against a real `failpatch sidecar`, and the same bytes
over a Unix socket from Python against `failpatch bench-uds-server` (issue 13, item 6).

    FAILPATCH_BIN=target/ci/failpatch .venv/bin/python benches/python_client_bench.py \\
        [--iters 2000] [--gap-calls 200] [--deadline-ms 4] [--json out.json]

Setup: a REB from `failpatch init-reb` at the paper's shapes (d 1024, d_e 704, K 8, A 32),
requests of H = 50 rows (200 KB of Z, 6.4 KB of v back), one hidden state the router sends
to the Null route and one it sends to an expert (searched among random draws), both
servers child processes of this one on the same REB.

What is timed, per call (time.perf_counter_ns around the call):
  * shm: `FailPatchClient.loan()` filled with Z untimed, then `send_loaned(1 s)`: notify, wait
    (the client's poll-then-sleep), v copied out of the response.
  * uds-block / uds-poll: a connected SOCK_STREAM socket; the 40-byte PatchRequest header
    and Z sent with one sendmsg (scatter-gather from the numpy array: no copy on our side),
    the 104-byte PatchResponse header and v received with recv_into into one preallocated
    buffer (v is then a numpy view of it); blocking recv, or recv(MSG_DONTWAIT) polled.
Scenarios: back-to-back calls (transports alternating in blocks of 100, so load changes hit
all alike), then 1 ms and 20 ms idle gaps (20 ms is the real pattern: the GPU computes
between denoising steps) with and without arm() 500 us before the request (when the
step's forward pass would start; the client spins those 500 us, as a GPU-waiting caller
would not, so both gap modes see the same lead). Reported: round trip and transport
(round trip - the server's compute_ns from the response header) p50/p99/p99.9/max, the
compute p50, and calls over the --deadline-ms budget (shm calls that timed out at 1 s are
counted separately).
Deadline accuracy: the sidecar is stopped (SIGSTOP); patch(z, D) for D = 200 us, 1 ms,
4 ms must return None; overshoot (elapsed - D) p50/p99/max.
"""

import argparse
import ctypes
import json
import os
import platform
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

import iceoryx2 as iox2

import failpatch.shm as fp

iox2.set_log_level_from_env_or(iox2.LogLevel.Error)

ROWS, D, D_E, K, A = 50, 1024, 704, 8, 32
CALL_DEADLINE_S = 1.0
ARM_LEAD_S = 500e-6
BLOCK = 100
REQ = struct.Struct("=IIQQIIII")  # PatchRequest, 40 bytes (contract 3)
assert REQ.size == 40


def percentiles(us):
    a = np.asarray(us, dtype=np.float64)
    if a.size == 0:
        return {"p50": None, "p99": None, "p99_9": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "p99_9": float(np.percentile(a, 99.9)), "max": float(a.max())}


class Uds:
    """A Python peer of `failpatch bench-uds-server`: the PatchRequest header + Z out, the
    PatchResponse header + v in, preallocated, no per-call allocation of buffers."""

    def __init__(self, path, rows, d, a):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.connect(path)
        self.rows, self.d, self.a = rows, d, a
        self.hdr = bytearray(REQ.size)
        self.resp = bytearray(ctypes.sizeof(fp.PatchResponse) + rows * a * 4)
        self.resp_mv = memoryview(self.resp)
        self.resp_hdr = fp.PatchResponse.from_buffer(self.resp)
        self.v = np.frombuffer(self.resp, dtype=np.float32, offset=ctypes.sizeof(fp.PatchResponse))
        self.seq = 0

    def patch(self, z, poll):
        rows = z.shape[0]
        self.seq += 1
        REQ.pack_into(self.hdr, 0, fp.WIRE_VERSION, 0, self.seq, 0, 0, 0, rows, self.d)
        zb = memoryview(z).cast("B")
        want = REQ.size + zb.nbytes
        sent = self.sock.sendmsg([self.hdr, zb])
        while sent < want:  # rare: the kernel took part of it
            if sent < REQ.size:
                sent += self.sock.send(memoryview(self.hdr)[sent:])
            else:
                sent += self.sock.send(zb[sent - REQ.size:])
        n = ctypes.sizeof(fp.PatchResponse) + rows * self.a * 4
        got = 0
        mv = self.resp_mv
        recv_into = self.sock.recv_into
        if poll:
            flags = socket.MSG_DONTWAIT
            while got < n:
                try:
                    got += recv_into(mv[got:n], n - got, flags)
                except BlockingIOError:
                    pass
        else:
            while got < n:
                k = recv_into(mv[got:n], n - got)
                if k == 0:
                    raise ConnectionError("the UDS server closed the connection")
                got += k
        h = self.resp_hdr
        if h.status != 0 or h.seq != self.seq:
            raise RuntimeError(f"UDS answer: status {h.status}, seq {h.seq} (sent {self.seq})")
        return h.compute_ns, h.route

    def close(self):
        self.resp_hdr = None
        self.sock.close()


def spin_until(t):
    while time.perf_counter() < t:
        pass


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", default=os.environ.get("FAILPATCH_BIN", "target/ci/failpatch"))
    ap.add_argument("--iters", type=int, default=2000, help="back-to-back calls per route and transport")
    ap.add_argument("--gap-calls", type=int, default=200, help="calls per gap scenario")
    ap.add_argument("--deadline-ms", type=float, default=4.0, help="budget that a round trip counts against")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--sidecar-args", default="", help="extra sidecar flags, e.g. '--cpu 1 --arm-window-ms 5'")
    ap.add_argument("--client-cpu", type=int, help="pin this process (the client) to one CPU after starting the servers")
    args = ap.parse_args()
    assert os.path.exists(args.bin), f"{args.bin} not found (--bin or FAILPATCH_BIN)"

    load_before = os.getloadavg()
    tmp = tempfile.mkdtemp(prefix="failpatch_pybench_")
    reb = os.path.join(tmp, "reb.safetensors")
    subprocess.run([args.bin, "init-reb", "--out", reb, "--hidden-dim", str(D), "--expert-dim", str(D_E),
                    "--experts", str(K), "--action-dim", str(A), "--seed", "0"], check=True,
                   capture_output=True)
    service = f"failpatch-pybench/{os.getpid()}"
    sock_path = os.path.join(tmp, "uds.sock")
    children = []
    sidecar = subprocess.Popen([args.bin, "sidecar", "--reb", reb, "--service", service, "--max-rows",
                                str(ROWS), *args.sidecar_args.split()],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children.append(sidecar)
    uds_server = subprocess.Popen([args.bin, "bench-uds-server", "--reb", reb, "--socket", sock_path,
                                   "--max-rows", str(ROWS)], stdout=subprocess.PIPE,
                                  stderr=subprocess.DEVNULL, text=True)
    children.append(uds_server)
    if args.client_cpu is not None:
        os.sched_setaffinity(0, {args.client_cpu})
    try:
        line = uds_server.stdout.readline().strip()
        assert line == "ready", f"bench-uds-server said {line!r}"
        uds = Uds(sock_path, ROWS, D, A)
        t_end = time.monotonic() + 30
        while True:
            try:
                client = fp.FailPatchClient(service, max_rows=ROWS, dim=D)
                break
            except fp.SidecarUnavailable:
                assert sidecar.poll() is None and time.monotonic() < t_end, "the sidecar did not start"
                time.sleep(0.02)

        # Hidden states for the Null route and for an expert, found by the sidecar's router.
        rng = np.random.default_rng(7)
        inputs = {}
        for draw in range(256):
            z = rng.standard_normal((ROWS, D)).astype(np.float32)
            res = client.patch(z, 30.0)
            assert res is not None, "the sidecar did not answer"
            inputs.setdefault("null" if res[1] == 0 else "expert", (z, res[1], draw))
            if len(inputs) == 2:
                break
        for cls in ("null", "expert"):
            if cls not in inputs:
                print(f"no draw of 256 takes the {cls} route; skipping it")
        # The same v from both servers.
        for cls, (z, route, draw) in inputs.items():
            v, r, _ = client.patch(z, 30.0)
            uds.patch(z, poll=False)
            assert r == route == uds.resp_hdr.route and np.array_equal(v, uds.v.reshape(ROWS, A)), \
                f"{cls}: the sidecar and the UDS server disagree"

        deadline_us = args.deadline_ms * 1e3
        rows_out = []

        def call(transport, z, arm_gap):
            """One timed exchange: (round trip us, compute us) or None (shm timeout)."""
            if arm_gap is not None:
                gap, arm = arm_gap
                time.sleep(max(0.0, gap - ARM_LEAD_S))
                if arm:
                    client.arm()
                spin_until(time.perf_counter() + min(ARM_LEAD_S, gap))
            if transport == "shm":
                # Z written into the loaned request untimed, as the hook's GPU copy_ lands
                # there (the socket's payload is sent from the caller's array as is).
                client.loan(z.shape[0])[:] = z
                t0 = time.perf_counter_ns()
                res = client.send_loaned(CALL_DEADLINE_S)
                dt = time.perf_counter_ns() - t0
                if res is None:
                    return None
                return dt / 1e3, client.last_response.compute_ns / 1e3
            t0 = time.perf_counter_ns()
            comp, _ = uds.patch(z, poll=transport == "uds-poll")
            return (time.perf_counter_ns() - t0) / 1e3, comp / 1e3

        def record(cls, transport, gap_ms, arm, samples, timeouts):
            rtt = [s[0] for s in samples]
            comp = [s[1] for s in samples]
            trans = [max(0.0, s[0] - s[1]) for s in samples]
            rows_out.append({
                "route_class": cls, "route": inputs[cls][1], "transport": transport, "gap_ms": gap_ms,
                "arm": arm, "calls": len(samples), "round_trip_us": percentiles(rtt),
                "transport_us": percentiles(trans), "compute_us": percentiles(comp),
                "over_deadline": int(sum(r > deadline_us for r in rtt)), "timeouts": timeouts,
            })

        transports = ["shm", "uds-block", "uds-poll"]
        for cls in ("null", "expert"):
            if cls not in inputs:
                continue
            z = inputs[cls][0]
            for t in transports:
                for _ in range(args.warmup):
                    call(t, z, None)
            samples = {t: [] for t in transports}
            timeouts = {t: 0 for t in transports}
            done = 0
            while done < args.iters:
                n = min(BLOCK, args.iters - done)
                for t in transports:
                    for _ in range(n):
                        s = call(t, z, None)
                        if s is None:
                            timeouts[t] += 1
                        else:
                            samples[t].append(s)
                done += n
            for t in transports:
                record(cls, t, 0, False, samples[t], timeouts[t])
            modes = [("shm", False), ("shm", True), ("uds-block", False), ("uds-poll", False)]
            for gap in (1e-3, 20e-3):
                samples = {m: [] for m in modes}
                timeouts = {m: 0 for m in modes}
                done = 0
                block = 20
                while done < args.gap_calls:
                    n = min(block, args.gap_calls - done)
                    for m in modes:
                        for _ in range(n):
                            s = call(m[0], z, (gap, m[1]))
                            if s is None:
                                timeouts[m] += 1
                            else:
                                samples[m].append(s)
                    done += n
                for m in modes:
                    record(cls, m[0], gap * 1e3, m[1], samples[m], timeouts[m])

        # Deadline accuracy against a stopped sidecar.
        z = next(iter(inputs.values()))[0]
        deadline_rows = []
        sidecar.send_signal(signal.SIGSTOP)
        try:
            for budget_us, n in ((200, 200), (1000, 100), (4000, 50)):
                over = []
                answered = 0
                for _ in range(n):
                    t0 = time.perf_counter_ns()
                    res = client.patch(z, budget_us / 1e6)
                    over.append((time.perf_counter_ns() - t0) / 1e3 - budget_us)
                    answered += res is not None
                deadline_rows.append({"deadline_us": budget_us, "calls": n, "answered": answered,
                                      "overshoot_us": percentiles(over)})
        finally:
            sidecar.send_signal(signal.SIGCONT)
        load_after = os.getloadavg()
        client.close()
        uds.close()
    finally:
        for p in children:
            if p.poll() is None:
                # (no SIGCONT here: iceoryx2 0.10 keeps only the last signal, and a SIGCONT
                # handled after the SIGINT would erase the termination request)
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for f in (reb, sock_path):
            try:
                os.remove(f)
            except OSError:
                pass
        try:
            os.rmdir(tmp)
        except OSError:
            pass

    # ---- the table
    meta = {
        "bench": "python_client_bench", "rows": ROWS, "hidden_dim": D, "expert_dim": D_E, "experts": K,
        "action_dim": A, "iters": args.iters, "gap_calls": args.gap_calls, "arm_lead_us": ARM_LEAD_S * 1e6,
        "deadline_ms": args.deadline_ms, "call_deadline_s": CALL_DEADLINE_S,
        "loadavg_before": load_before, "loadavg_after": load_after, "cpus": os.cpu_count(),
        "python": platform.python_version(), "numpy": np.__version__, "binary": os.path.abspath(args.bin),
        "routes": {c: v[1] for c, v in inputs.items()},
    }
    f = lambda x: "-" if x is None else f"{x:.0f}"
    print(f"Python client, {ROWS}x{D} f32 request, {ROWS}x{A} f32 reply; REB d={D} d_e={D_E} K={K} A={A}; "
          f"routes {meta['routes']}; load average before {load_before[0]:.2f} after {load_after[0]:.2f} "
          f"({os.cpu_count()} CPUs); microseconds")
    hdr = (f"{'route':<6} {'transport':<10} {'gap':>5} {'arm':<3} {'calls':>5} | {'rtt p50':>7} {'p99':>6} "
           f"{'p99.9':>6} {'max':>6} | {'trans p50':>9} {'p99':>6} {'p99.9':>6} {'max':>6} | {'compute':>7} | "
           f"{'>' + format(args.deadline_ms, 'g') + 'ms':>6} {'t/o':>3}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows_out:
        rt, tr = r["round_trip_us"], r["transport_us"]
        gap = f"{r['gap_ms']:g}ms" if r["gap_ms"] else "b2b"
        print(f"{r['route_class']:<6} {r['transport']:<10} {gap:>5} {'yes' if r['arm'] else '':<3} {r['calls']:>5} | "
              f"{f(rt['p50']):>7} {f(rt['p99']):>6} {f(rt['p99_9']):>6} {f(rt['max']):>6} | "
              f"{f(tr['p50']):>9} {f(tr['p99']):>6} {f(tr['p99_9']):>6} {f(tr['max']):>6} | "
              f"{f(r['compute_us']['p50']):>7} | {r['over_deadline']:>6} {r['timeouts']:>3}")
    print("deadline accuracy (sidecar stopped with SIGSTOP; patch() must return None):")
    for r in deadline_rows:
        o = r["overshoot_us"]
        print(f"  deadline {r['deadline_us']:>5} us, {r['calls']:>3} calls: overshoot p50 {f(o['p50'])} us, "
              f"p99 {f(o['p99'])} us, max {f(o['max'])} us; answered {r['answered']}")
    if args.json:
        with open(args.json, "w") as out:
            json.dump({"meta": meta, "results": rows_out, "deadline_accuracy": deadline_rows}, out, indent=1)
        print(f"wrote {args.json}")
    return 0 if all(r["answered"] == 0 for r in deadline_rows) else 1


if __name__ == "__main__":
    sys.exit(main())
