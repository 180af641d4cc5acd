"""failpatch.shm: the client of the failpatch sidecar (contract 3,
docs/contracts/3-shared-memory.md: iceoryx2 0.10).

    pip install ./python                               # the failpatch package (numpy, iceoryx2)
    failpatch sidecar --reb reb.safetensors            # in another process

    from failpatch.shm import FailPatchClient
    client = FailPatchClient()                        # service "failpatch/patch"
    res = client.patch(hidden, deadline_s=0.005)      # hidden: [rows, dim] (or [1, rows, dim])
    if res is None:                                   # deadline passed / no sidecar
        v = action_out_proj(hidden)                   # keep the unpatched result
    else:
        v, route, probs = res

Wire format (must match runtime/src/shm/wire.rs byte for byte):
  * request-response service `<service>`: request payload `[f32]` = Z (rows*dim, row-major)
    with request header `failpatch::PatchRequest`; response payload `[f32]` = v
    (rows*action_dim) followed by Z' (rows*dim) when flag bit 0 is set, with response header
    `failpatch::PatchResponse`.
  * event services `<service>/request-ready` (we notify after each request) and
    `<service>/response-ready` (the sidecar notifies after each answer; we block on it with a
    timeout instead of spinning).
  * publish-subscribe service `failpatch/actions`: payload `[f32]` (rows*action_dim) with
    header `failpatch::ActionChunk`.

All service settings are left at iceoryx2's defaults on purpose: the Rust side opens or
creates the same services with its defaults, and explicitly set values would have to agree.

iceoryx2 0.10.0 gotcha: `Slice.len()` of a payload returns its size in BYTES, not elements
(and `Slice.as_memory_view()` is therefore 4x too long for f32). This module never uses either:
element counts come from our own headers (rows*dim, rows*action_dim), are cross-checked against
`header.number_of_elements` (which is in elements), and the memory is viewed through
`payload_ptr` with exactly that many elements.
"""

from __future__ import annotations

import ctypes
import itertools
import os
import time
from typing import Optional, Tuple

import numpy as np

import iceoryx2 as iox2

__all__ = [
    "WIRE_VERSION",
    "FLAG_RETURN_HIDDEN",
    "MAX_ROUTES",
    "DEFAULT_PATCH_SERVICE",
    "DEFAULT_ACTIONS_SERVICE",
    "STATUS_NAMES",
    "PatchRequest",
    "PatchResponse",
    "ActionChunk",
    "FailPatchError",
    "SidecarUnavailable",
    "ServiceMismatch",
    "PatchRejected",
    "ProtocolError",
    "FailPatchClient",
    "ActionChunkSubscriber",
]

WIRE_VERSION = 1
FLAG_RETURN_HIDDEN = 1
MAX_ROUTES = 16
DEFAULT_PATCH_SERVICE = "failpatch/patch"
# Waiting (see ShmClient._await_response): poll at least SPIN_FLOOR_S and at most
# SPIN_CAP_S before sleeping; a sleep ends SLEEP_GUARD_S before the deadline; sleeps shorter
# than MIN_SLEEP_S are polled instead. The same values as the Rust client (runtime/src/shm).
SPIN_FLOOR_S = 150e-6
SPIN_CAP_S = 3e-3
YIELD_FLOOR_S = 200e-6  # within this of the deadline a poll spins without yielding
SLEEP_GUARD_S = 10e-3
MIN_SLEEP_S = 500e-6
DEFAULT_ACTIONS_SERVICE = "failpatch/actions"
REQUEST_READY_SUFFIX = "/request-ready"
RESPONSE_READY_SUFFIX = "/response-ready"

# fp_status codes of include/failpatch.h (contract 4); a response's `status` is one of them.
STATUS_NAMES = {
    0: "FP_STATUS_OK",
    1: "FP_STATUS_NULL_POINTER",
    2: "FP_STATUS_INVALID_ARGUMENT",
    3: "FP_STATUS_IO",
    4: "FP_STATUS_INVALID_FORMAT",
    5: "FP_STATUS_SHAPE_MISMATCH",
    6: "FP_STATUS_NON_FINITE",
    7: "FP_STATUS_BACKEND",
    8: "FP_STATUS_TIMEOUT",
    9: "FP_STATUS_PANIC",
    10: "FP_STATUS_UNAVAILABLE",
    11: "FP_STATUS_PERMISSION",
    12: "FP_STATUS_BUSY",
}


# --------------------------------------------------------------------------------------------
# Headers. Field order and widths are the contract; never reorder (bump WIRE_VERSION instead).
# ctypes.Structure uses the platform C layout, the same as Rust's #[repr(C)].
# --------------------------------------------------------------------------------------------


class _Header(ctypes.Structure):
    def as_dict(self) -> dict:
        out = {}
        for name, _ in self._fields_:
            value = getattr(self, name)
            if isinstance(value, ctypes.Array):
                value = list(value)
            out[name] = value
        return out

    def copy(self):
        return type(self).from_buffer_copy(self)

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v}" for k, v in self.as_dict().items())
        return f"{type(self).__name__}({fields})"


class PatchRequest(_Header):
    """Header of one patch request; the payload is Z (rows*dim f32, row-major)."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),  # bit 0: also return Z'
        ("seq", ctypes.c_uint64),  # echoed in the response
        ("episode", ctypes.c_uint64),
        ("chunk", ctypes.c_uint32),
        ("step", ctypes.c_uint32),
        ("rows", ctypes.c_uint32),
        ("dim", ctypes.c_uint32),
    ]

    @classmethod
    def type_name(cls) -> str:
        return "failpatch::PatchRequest"


class PatchResponse(_Header):
    """Header of one patch response; the payload is v (rows*action_dim), then Z' if flags&1."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("status", ctypes.c_int32),  # 0 = ok, else an fp_status code
        ("seq", ctypes.c_uint64),
        ("route", ctypes.c_uint32),  # 0 = Null, r >= 1 = expert r
        ("num_routes", ctypes.c_uint32),  # K + 1
        ("probs", ctypes.c_float * MAX_ROUTES),
        ("rows", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),  # bit 0: Z' follows v
        ("compute_ns", ctypes.c_uint32),
    ]

    @classmethod
    def type_name(cls) -> str:
        return "failpatch::PatchResponse"


class ActionChunk(_Header):
    """Header of one published action chunk; the payload is rows*action_dim f32."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("episode", ctypes.c_uint64),
        ("chunk", ctypes.c_uint32),
        ("rows", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
        ("n_exec", ctypes.c_uint32),
        ("routes", ctypes.c_uint8 * 16),  # route per denoising step, 255 past N
        ("t_obs_ns", ctypes.c_uint64),  # CLOCK_MONOTONIC
        ("t_ready_ns", ctypes.c_uint64),
    ]

    @classmethod
    def type_name(cls) -> str:
        return "failpatch::ActionChunk"


# The Rust sizes and offsets (wire.rs, test header_layouts_are_the_contracts).
assert ctypes.sizeof(PatchRequest) == 40 and ctypes.alignment(PatchRequest) == 8
assert ctypes.sizeof(PatchResponse) == 104 and ctypes.alignment(PatchResponse) == 8
assert ctypes.sizeof(ActionChunk) == 72 and ctypes.alignment(ActionChunk) == 8
assert PatchResponse.probs.offset == 24 and PatchResponse.compute_ns.offset == 100
assert ActionChunk.routes.offset == 40 and ActionChunk.t_ready_ns.offset == 64

_F32 = ctypes.c_float
_F32_SLICE = iox2.Slice[ctypes.c_float]  # iceoryx2 type name "f32", size 4, align 4 == Rust [f32]


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


class FailPatchError(Exception):
    """Base class of every error this module raises."""


class SidecarUnavailable(FailPatchError):
    """The patch service does not exist: no `failpatch sidecar` has run for this name."""


class ServiceMismatch(FailPatchError):
    """The service exists but its types/settings disagree with this client (wire version?)."""


class ProtocolError(FailPatchError):
    """A response that violates contract 3 (sizes disagreeing with its header, ...)."""


class PatchRejected(FailPatchError):
    """The sidecar answered with a non-zero status; the request was not patched."""

    def __init__(self, status: int, seq: int, header: Optional[PatchResponse] = None):
        self.status = status
        self.status_name = STATUS_NAMES.get(status, f"unknown status {status}")
        self.seq = seq
        self.header = header
        super().__init__(f"sidecar rejected request seq={seq}: {self.status_name} ({status})")


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _duration(seconds: float) -> "iox2.Duration":
    return iox2.Duration.from_secs_f64(max(0.0, seconds))


def _f32_view(ptr: int, count: int) -> np.ndarray:
    """A numpy view of `count` f32 at `ptr` (shared memory; valid while its sample lives)."""
    if count == 0:
        return np.empty(0, dtype=np.float32)
    return np.ctypeslib.as_array((_F32 * count).from_address(ptr))


def _new_node(name: str) -> "iox2.Node":
    # SignalHandlingMode.Disabled: a library must not take SIGINT/SIGTERM from its host
    # process (we never call node.wait()).
    return (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(name))
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )


def _open_error(service: str, err: Exception) -> FailPatchError:
    what = str(err) or type(err).__name__
    if "DoesNotExist" in what:
        return SidecarUnavailable(
            f"service '{service}' does not exist: start `failpatch sidecar --service {service}` "
            f"first ({type(err).__name__}: {what})"
        )
    return ServiceMismatch(
        f"cannot open service '{service}': {type(err).__name__}: {what} (is the sidecar from a "
        f"build with the same wire version, and are all service settings at iceoryx2 defaults?)"
    )


# --------------------------------------------------------------------------------------------
# The patch client
# --------------------------------------------------------------------------------------------


class FailPatchClient:
    """Client of `failpatch sidecar`'s patch service.

    Not thread-safe: one client per thread (like a C-ABI patcher). Create it once, outside the
    control loop: construction opens shared memory (milliseconds); `patch` allocates nothing in
    iceoryx2 and copies Z once into the loaned request and v (and Z') once out of the response.

    Raises `SidecarUnavailable` when no sidecar has ever created the service (retry later).
    Once constructed, a sidecar that dies or restarts costs only the requests in flight: those
    return None at their deadline, and the next request reaches the restarted sidecar.
    """

    def __init__(
        self,
        service: str = DEFAULT_PATCH_SERVICE,
        max_rows: int = 50,
        dim: int = 1024,
        node_name: Optional[str] = None,
    ):
        if max_rows < 1 or dim < 1:
            raise ValueError("max_rows and dim must be >= 1")
        self.service_name = service
        self.max_rows = int(max_rows)
        self.dim = int(dim)
        self._seq = itertools.count(1)
        self.last_response: Optional[PatchResponse] = None  # header of the last answer
        self.misses = 0  # requests that returned None (deadline passed or no sidecar)
        self.stale_discarded = 0  # responses whose seq did not match (dropped)
        self._last_round_trip = SPIN_FLOOR_S
        self._loan = None  # (request, rows) of loan() until send_loaned()
        self.node = _new_node(node_name or f"failpatch-py-client-{os.getpid()}")
        try:
            self._service = (
                self.node.service_builder(iox2.ServiceName.new(service))
                .request_response(_F32_SLICE, _F32_SLICE)
                .request_header(PatchRequest)
                .response_header(PatchResponse)
                .open()
            )
        except iox2.RequestResponseOpenError as e:
            raise _open_error(service, e) from None
        # initial_max_slice_len is a port setting (not a service one): the client's request
        # chunks hold up to max_rows*dim floats; no reallocation ever (AllocationStrategy.Static).
        self._client = (
            self._service.client_builder().initial_max_slice_len(self.max_rows * self.dim).create()
        )
        self._notifier = (
            self.node.service_builder(iox2.ServiceName.new(service + REQUEST_READY_SUFFIX))
            .event()
            .open_or_create()
            .notifier_builder()
            .create()
        )
        self._listener = (
            self.node.service_builder(iox2.ServiceName.new(service + RESPONSE_READY_SUFFIX))
            .event()
            .open_or_create()
            .listener_builder()
            .create()
        )

    # ---------------------------------------------------------------- public API

    def patch(
        self,
        hidden,
        deadline_s: float,
        return_hidden: bool = False,
        *,
        episode: int = 0,
        chunk: int = 0,
        step: int = 0,
    ):
        """Patch one denoising step's action-expert hidden states Z.

        hidden: array-like [rows, dim] (or [1, rows, dim]), any float dtype (converted to f32).
        deadline_s: time budget in seconds from now.
        Returns (v [rows, A], route, probs [K+1]) -- plus Z' [rows, dim] when return_hidden --
        or None when the deadline passed (or no sidecar is connected): the caller then uses
        its own unpatched result. Raises PatchRejected on a non-zero response status.
        """
        z = np.asarray(hidden)
        if z.ndim == 3 and z.shape[0] == 1:
            z = z[0]
        if z.ndim != 2:
            raise ValueError(f"hidden must be [rows, dim] or [1, rows, dim], got shape {z.shape}")
        rows, dim = z.shape
        if not 1 <= rows <= self.max_rows:
            raise ValueError(f"rows = {rows} is outside 1..={self.max_rows} (max_rows)")
        if dim != self.dim:
            raise ValueError(f"dim = {dim} but this client was opened with dim = {self.dim}")
        flags = FLAG_RETURN_HIDDEN if return_hidden else 0
        res = self.request(
            z, deadline_s, flags=flags, rows=rows, dim=dim, episode=episode, chunk=chunk, step=step
        )
        return self._result(res, rows, dim, return_hidden)

    def loan(self, rows: int) -> np.ndarray:
        """Loans a request of `rows` rows in shared memory, as a writable float32 array
        [rows, dim] over it: write Z into it directly (from PyTorch: one
        `torch.from_numpy(view).copy_(z)` from the GPU, no host-side copy after that),
        then call send_loaned(). A new loan releases an unsent one.

        The array is valid until send_loaned() or the next loan(): then it becomes
        read-only (a write raises ValueError), since its memory is iceoryx2's and may
        already hold a later request. Views derived from it (e.g. torch.from_numpy) are
        not tracked: do not keep them past send_loaned()."""
        if not 1 <= rows <= self.max_rows:
            raise ValueError(f"rows = {rows} is outside 1..={self.max_rows} (max_rows)")
        self._drop_loan()
        req = self._client.loan_slice_uninit(rows * self.dim)
        self._loan = (req, int(rows))
        view = _f32_view(req.payload_ptr, rows * self.dim).reshape(rows, self.dim)
        self._loan_view = view
        return view

    def _invalidate_loan_view(self) -> None:
        """Makes the array the last loan() returned read-only (its memory is no longer
        this caller's to write)."""
        view = self.__dict__.pop("_loan_view", None)
        if view is not None:
            view.flags.writeable = False

    def send_loaned(
        self, deadline_s: float, return_hidden: bool = False, *, episode: int = 0, chunk: int = 0, step: int = 0
    ):
        """Sends the request of the last loan() (every value written) and returns what
        patch() returns, or None when the deadline passed."""
        if self._loan is None:
            raise ValueError("no loaned request to send: call loan() first")
        req, rows = self._loan
        self._loan = None
        self._invalidate_loan_view()
        t_end = time.monotonic() + deadline_s
        if deadline_s <= 0:
            req.delete()
            self.misses += 1
            return None
        flags = FLAG_RETURN_HIDDEN if return_hidden else 0
        res = self._send(req, t_end, WIRE_VERSION, flags, rows, self.dim, episode, chunk, step)
        return self._result(res, rows, self.dim, return_hidden)

    def _drop_loan(self) -> None:
        self._invalidate_loan_view()
        if self.__dict__.get("_loan") is not None:
            req, _ = self._loan
            self._loan = None
            try:
                req.delete()
            except Exception:
                pass

    def _result(self, res, rows: int, dim: int, return_hidden: bool):
        """patch()'s return value from a (header, payload) answer."""
        if res is None:
            return None
        header, payload = res
        if header.status != 0:
            raise PatchRejected(header.status, header.seq, header)
        if header.rows != rows:
            raise ProtocolError(f"response has rows = {header.rows}, request had {rows}")
        if return_hidden and not header.flags & FLAG_RETURN_HIDDEN:
            raise ProtocolError("Z' was requested but the response does not carry it")
        if not 1 <= header.num_routes <= MAX_ROUTES:
            raise ProtocolError(f"num_routes = {header.num_routes} is outside 1..={MAX_ROUTES}")
        n_v = rows * header.action_dim
        v = payload[:n_v].reshape(rows, header.action_dim)
        probs = np.array(header.probs[: header.num_routes], dtype=np.float32)
        if return_hidden:
            return v, int(header.route), probs, payload[n_v:].reshape(rows, dim)
        return v, int(header.route), probs

    def request(
        self,
        payload,
        deadline_s: float,
        *,
        version: int = WIRE_VERSION,
        flags: int = 0,
        rows: Optional[int] = None,
        dim: Optional[int] = None,
        episode: int = 0,
        chunk: int = 0,
        step: int = 0,
    ) -> Optional[Tuple[PatchResponse, np.ndarray]]:
        """Low-level: send `payload` (flattened to f32) with a header of your choice.

        Header fields default to the consistent values (rows from payload.shape[0], dim =
        self.dim); set them to anything to exercise the sidecar's validation. Returns
        (response header copy, payload copy as a flat f32 array) whatever the status, or
        None when the deadline passed / no sidecar is connected.
        """
        t_end = time.monotonic() + deadline_s
        if deadline_s <= 0:
            self.misses += 1
            return None  # no time left: do not load the sidecar with a request nobody awaits
        flat = np.asarray(payload, dtype=np.float32).reshape(-1)
        n = flat.size
        if n > self.max_rows * self.dim:
            raise ValueError(f"payload of {n} floats exceeds this client's max_rows*dim")
        if rows is None:
            rows = np.shape(payload)[0] if np.ndim(payload) >= 2 else 1
        if dim is None:
            dim = self.dim
        req = self._client.loan_slice_uninit(n)
        try:
            _f32_view(req.payload_ptr, n)[:] = flat
        except BaseException:
            req.delete()
            raise
        return self._send(req, t_end, version, flags, rows, dim, episode, chunk, step)

    def _send(self, req, t_end, version, flags, rows, dim, episode, chunk, step):
        """Writes the header of the loaned, filled `req`, sends it and awaits the answer."""
        seq = next(self._seq)
        # Old wake-ups (answers to requests we gave up on) must not cut this wait short.
        self._drain_events()
        try:
            hdr = PatchRequest.from_address(req.user_header_ptr)
            hdr.version = version
            hdr.flags = flags
            hdr.seq = seq
            hdr.episode = episode
            hdr.chunk = chunk
            hdr.step = step
            hdr.rows = rows
            hdr.dim = dim
            req = req.assume_init()
        except BaseException:
            req.delete()
            raise
        pending = req.send()
        try:
            try:
                self._notifier.notify()
            except iox2.NotifierNotifyError:
                pass  # a dead listener: the sidecar is gone; the deadline handles it
            return self._await_response(pending, seq, t_end)
        finally:
            # Tells the sidecar we are no longer interested; a late answer is discarded by
            # iceoryx2 (and would fail the seq check anyway).
            pending.delete()

    def close(self) -> None:
        """Release the ports and the node (also done by the garbage collector)."""
        self._drop_loan()
        for attr in ("_listener", "_notifier", "_client", "_service", "node"):
            obj = self.__dict__.pop(attr, None)
            if obj is not None and hasattr(obj, "delete"):
                try:
                    obj.delete()
                except Exception:
                    pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- internals

    def _drain_events(self) -> None:
        try:
            while self._listener.try_wait():
                pass
        except iox2.ListenerWaitError:
            pass

    def _await_response(self, pending, seq: int, t_end: float):
        # The deadline is kept by polling time.monotonic(): the listener's timed wait is a
        # socket timeout that the kernel rounds to its tick (asked for 100 us it waits
        # ~7 ms on a HZ=250 kernel), so a sleep is only asked to end SLEEP_GUARD_S before
        # the deadline and the rest is polled. Poll first for ~1.5x the last round trip.
        start = time.monotonic()
        spin_until = start + min(max(1.5 * self._last_round_trip, SPIN_FLOOR_S), SPIN_CAP_S)
        while True:
            resp = pending.receive()
            if resp is not None:
                out = self._take(resp, seq)
                if out is not None:
                    now = time.monotonic()
                    self._last_round_trip = now - start
                    if now > t_end:
                        # Taken after the deadline (this thread was slow or preempted): a
                        # miss, never a late answer.
                        self.misses += 1
                        return None
                    self.last_response = out[0]
                    return out
                continue  # stale: look again at once
            if not pending.is_connected:
                # No server received the request, or it dropped it without an answer: a
                # response can only have raced in just before that.
                resp = pending.receive()
                if resp is not None:
                    out = self._take(resp, seq)
                    if out is not None and time.monotonic() <= t_end:
                        self.last_response = out[0]
                        return out
                self.misses += 1
                return None
            now = time.monotonic()
            left = t_end - now
            if left <= 0:
                self.misses += 1
                return None
            if now < spin_until or left <= SLEEP_GUARD_S + MIN_SLEEP_S:
                # Poll, yielding the CPU between looks (as the Rust client does): the
                # sidecar may be waiting for this core. The last 200 us are spun.
                if left > YIELD_FLOOR_S:
                    os.sched_yield()
                continue
            # Drop old wake-ups, look again, then sleep at most until the guard.
            self._drain_events()
            if pending.has_response:
                continue
            try:
                self._listener.timed_wait(_duration(left - SLEEP_GUARD_S))
            except iox2.ListenerWaitError:
                # interrupted (signal): fall back to a short sleep, keep the deadline
                time.sleep(min(left - SLEEP_GUARD_S, 1e-4))

    def arm(self) -> None:
        """Wakes the sidecar ahead of the next request (a notification without a request),
        e.g. when the step's forward pass starts: its wake-up then hides behind the GPU's
        work, and it is polling when the request comes."""
        try:
            self._notifier.notify()
        except iox2.NotifierNotifyError:
            pass  # a dead listener: the sidecar is gone; the next request's deadline handles it

    def _take(self, resp, seq: int):
        """Copies header and payload out of `resp` and releases it; None when stale."""
        try:
            header = PatchResponse.from_address(resp.user_header_ptr).copy()
            if header.seq != seq:
                self.stale_discarded += 1
                return None
            if header.version != WIRE_VERSION:
                raise ProtocolError(f"response wire version {header.version} != {WIRE_VERSION}")
            n_elems = resp.header.number_of_elements  # elements (NOT payload().len(): bytes)
            if header.status != 0:
                expected = n_elems  # an error carries no (meaningful) payload
            else:
                expected = header.rows * header.action_dim
                if header.flags & FLAG_RETURN_HIDDEN:
                    expected += header.rows * self.dim
            if n_elems != expected:
                raise ProtocolError(
                    f"response payload holds {n_elems} f32, header says {expected} "
                    f"(rows={header.rows}, action_dim={header.action_dim}, flags={header.flags})"
                )
            payload = _f32_view(resp.payload_ptr, expected).copy()
            return header, payload
        finally:
            resp.delete()


# --------------------------------------------------------------------------------------------
# The action-chunk subscriber
# --------------------------------------------------------------------------------------------


class ActionChunkSubscriber:
    """Subscriber of the action-chunk service (`failpatch/actions`).

    Contract 3 defines no wake-up event for this service, so `receive(timeout_s)` polls with
    short sleeps (`poll_s`, default 200 us) until a chunk arrives or the timeout passes.

    Settings are iceoryx2's defaults: the subscriber buffers 2 chunks and overflows safely, so
    a reader that falls behind gets the newest chunks (the oldest unread one is dropped).
    A sample lives in its publisher's shared memory: a publisher process that exits right
    after publishing (e.g. one-shot `failpatch run --publish`) can be gone before this
    process maps that memory, and then its chunk is lost.
    """

    def __init__(
        self,
        service: str = DEFAULT_ACTIONS_SERVICE,
        node_name: Optional[str] = None,
        poll_s: float = 2e-4,
    ):
        self.service_name = service
        self.poll_s = poll_s
        self.node = _new_node(node_name or f"failpatch-py-actions-{os.getpid()}")
        try:
            self._service = (
                self.node.service_builder(iox2.ServiceName.new(service))
                .publish_subscribe(_F32_SLICE)
                .user_header(ActionChunk)
                .open_or_create()
            )
        except iox2.PublishSubscribeOpenOrCreateError as e:
            raise ServiceMismatch(f"cannot open service '{service}': {e!s}") from None
        self._subscriber = self._service.subscriber_builder().create()

    def try_receive(self) -> Optional[Tuple[ActionChunk, np.ndarray]]:
        """The oldest unread chunk as (header copy, actions [rows, action_dim]), or None."""
        sample = self._subscriber.receive()
        if sample is None:
            return None
        try:
            header = ActionChunk.from_address(sample.user_header_ptr).copy()
            n = header.rows * header.action_dim
            n_elems = sample.header.number_of_elements  # elements; payload().len() is bytes
            if n_elems != n:
                raise ProtocolError(
                    f"action chunk holds {n_elems} f32, header says rows*action_dim = {n}"
                )
            actions = _f32_view(sample.payload_ptr, n).copy().reshape(header.rows, header.action_dim)
            return header, actions
        finally:
            sample.delete()

    def receive(self, timeout_s: float) -> Optional[Tuple[ActionChunk, np.ndarray]]:
        """Waits up to timeout_s for the next chunk; None when none arrived."""
        t_end = time.monotonic() + timeout_s
        first_look = True
        while True:
            if not first_look and time.monotonic() > t_end:
                return None  # never take a chunk after the timeout: it stays queued
            first_look = False
            got = self.try_receive()
            if got is not None:
                return got
            left = t_end - time.monotonic()
            if left <= 0:
                return None
            time.sleep(min(self.poll_s, left))

    def close(self) -> None:
        for attr in ("_subscriber", "_service", "node"):
            obj = self.__dict__.pop(attr, None)
            if obj is not None and hasattr(obj, "delete"):
                try:
                    obj.delete()
                except Exception:
                    pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
