"""`RemoteEvaluator`: the `Evaluator` interface over a ZeroMQ ROUTER socket (docs/distributed.md).

The coordinator scatters each filter iteration's poses to the render workers
and gathers their distances into the (C, N) array the filter expects, so the
filter code is the same as in-process.

Assignment: workers in registration order take the cameras nobody serves
(``np.array_split`` of them, so one camera each when there are enough
workers, several each when there are fewer); a worker that finds every camera
served joins the camera with the fewest workers, and the workers of a camera
split its particles.  When a worker is lost, the live workers take over the
cameras nobody serves any more (the one with the fewest cameras first; each is
reconfigured and sent the current frame), so its open requests are re-sent at
once; a worker that registers later takes a camera back from the worker with
the most, if it has two or more, else shares the least-served camera.

Failure handling (Paranoid Pirate): every request is numbered and remembered
until answered; a RESULT that matches no open request is dropped.  A worker is
lost when its connection closes (the socket monitor's DISCONNECTED event names
the connection's file descriptor, which the worker's REGISTER came in on:
``ZMQ_SRCFD``), when a send to it fails, when it leaves the PINGs of an idle
period unanswered for ``heartbeat_timeout_s``, or when a request of its is
overdue (``_overdue``): a worker that beats while busy (PONGs of seq 0, its
REGISTER's ``beats`` capability) when it is late and silent, one that does
not when a request misses its deadline (``deadline_s``, then its adaptive
one).  Its open requests are
re-sent to another worker of the same camera; a camera nobody else serves is
returned as a row of NaN, which the filter leaves out of the weights and the
tracks file records in ``cameras_used``.

Colour frames: given a ``segmenter``, ``set_frame`` also takes (C, H, W, 3)
BGR colour frames; every worker gets the skin decision tables of its cameras
in CONFIGURE and the colour frames in FRAME, and segments them itself.  A
worker that does not say it can (no ``segmentation`` capability, e.g. an
older one) gets silhouettes segmented here, with the same tables.
"""
from __future__ import annotations

import math
import os
import secrets
import socket
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import zmq

from common.camera import Camera, rig_image_size
from common.errors import ServiceError
from common.hand import HandShape
from common.netpoll import check_spin, coordinator_auto_spin, poll, usable_cores
from common.trace import Trace
from common.pose import NUM_DOF
from common.protocol import (
    BEATS_CAPABILITY,
    SEGMENTATION_CAPABILITY,
    Bye,
    Configure,
    Error,
    Eval,
    Frame,
    Ping,
    Pong,
    ProtocolError,
    Register,
    Result,
    VersionMismatch,
    decode,
    encode,
    max_message_bytes,
    printable_problem,
    shown,
)
from common.render import ChamferSettings
from common.segmentation import SkinSegmenter, SkinTables, require_cameras


@dataclass
class RemoteSettings:
    heartbeat_s: float = 0.2  # PING period
    # an idle worker silent this long after a PING is lost (one that owes an
    # answer, to a request or to a CONFIGURE or FRAME, is judged by its deadline):
    # a worker that stops is lost within heartbeat_timeout_s + heartbeat_s (the
    # first PING it leaves unanswered goes out at most one period after its last
    # answer), 0.8 + 0.2 = 1 s by default
    heartbeat_timeout_s: float = 0.8
    deadline_s: float = 60.0  # a request unanswered this long: its worker is lost, the work re-sent
    # once a worker has answered ADAPTIVE_AFTER requests (its first WARM_UP, the
    # kernel compiles, left out), its deadline is this many times its slowest
    # recent round trip, at least adaptive_min_s and at most deadline_s: a
    # stopped or hung worker is found in about a second, not a minute
    adaptive_factor: float = 10.0
    adaptive_min_s: float = 1.0
    max_attempts: int = 3  # sends of one piece of work before its cameras count as missing
    wait_workers_s: float = 300.0  # how long to wait for workers to (re)appear
    # while results are due, poll without sleeping this long before blocking
    # (common.netpoll: saves the wake-ups of a sleeping thread; burns a core);
    # None: coordinator_auto_spin over the registered workers
    spin_s: float | None = None
    # per-request marks of the coordinator (common/trace.py) into this directory; None: off
    trace_dir: str | None = None
    # messages a second one peer may send beyond the answers it owes (one per
    # EVAL and per PING sent to it), in bursts of as many; what comes beyond is
    # dropped unread, and a peer that goes on (another burst dropped before its
    # budget refills) is cut off (PeerBudget); 0: no limit
    peer_rate: float = 50.0

    def __post_init__(self) -> None:
        for name in ("heartbeat_s", "heartbeat_timeout_s", "deadline_s", "wait_workers_s", "adaptive_factor",
                     "adaptive_min_s"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: expected a finite number of seconds > 0, got {v!r}")
        if not isinstance(self.peer_rate, (int, float)) or not math.isfinite(self.peer_rate) or self.peer_rate < 0:
            raise ValueError(f"peer_rate: expected a finite number of messages a second >= 0, got {self.peer_rate!r}")
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts: expected at least 1, got {self.max_attempts}")
        if self.spin_s is not None:
            self.spin_s = check_spin(self.spin_s, "spin_s")


@dataclass
class WorkerState:
    ident: bytes
    name: str
    device: str
    instance: str
    order: int
    cameras: tuple[int, ...] = ()
    pending: set[int] = field(default_factory=set)
    last_seen: float = 0.0
    last_ping: float = -math.inf
    ping_sent_at: float | None = None  # the oldest unanswered PING
    ping_seq: int = 0
    # a CONFIGURE or FRAME sent and not yet known to be handled: the PONG of a
    # PING with this seq or later (sent after it) says it was; None: nothing owed
    setup_seq: int | None = None
    fd: int | None = None  # the file descriptor of its connection (ZMQ_SRCFD of its REGISTER)
    served: int = 0
    segments: bool = False  # takes colour frames and segments them itself
    beats: bool = False  # beats while busy (REGISTER capability "beats"): its silence means it is hung
    host: str = ""  # its REGISTER's host name
    key: str = ""  # under CURVE: its connection's client key (ZAP User-Id, z85), which every message must carry
    answered: int = 0  # requests answered
    round_trips: deque = field(default_factory=lambda: deque(maxlen=ROUND_TRIPS_KEPT))  # after the warm-up, s
    deadline_s: float | None = None  # its own deadline (``answered``); None: RemoteSettings.deadline_s

    def label(self) -> str:
        return f"{self.name} ({self.device})"

    def answer(self, round_trip_s: float, s: "RemoteSettings") -> None:
        """Count one answered request and set the deadline its pace gives
        (RemoteSettings.adaptive_*), once per answer rather than per wait."""
        self.answered += 1
        if self.answered > WARM_UP:
            self.round_trips.append(round_trip_s)
        if self.answered >= ADAPTIVE_AFTER:
            self.deadline_s = min(s.deadline_s, max(s.adaptive_min_s, s.adaptive_factor * max(self.round_trips)))


@dataclass
class PeerBudget:
    """What one peer (routing id) may still send: ``owed`` answers (one per EVAL
    and PING sent to it, and a beat per PING to a worker that beats), then a
    token bucket of ``peer_rate`` messages a second and as many at once;
    ``dropped`` counts what came beyond since the bucket was last full."""

    tokens: float
    at: float
    owed: int = 0
    dropped: int = 0


MAX_BUDGETS = 4096  # peers remembered (the idle, unregistered ones are forgotten first)
MAX_CUT = 4096  # cut-off routing ids remembered, the oldest forgotten first
# messages read in one _pump at most: the rest wait for the next one, so a flood
# never keeps the iteration from seeing its results (the socket's fair queueing
# gives every connection its turn)
PUMP_MAX_MESSAGES = 1024
QUIET_S = 1.0  # a log line of a kind that peers can cause at will: at most one a second

WARM_UP = 2  # a worker's first answers (kernel compiles, graph captures) say nothing of its pace
ADAPTIVE_AFTER = 8
ROUND_TRIPS_KEPT = 32


@dataclass
class Part:
    """An open request: poses [offset, offset + count) for ``cameras`` on one worker."""

    req: int
    worker: bytes
    cameras: tuple[int, ...]
    offset: int
    count: int
    attempt: int
    sent_at: float
    late_logged: bool = False  # past its deadline while its worker beats: said once


_MONITOR_EVENTS = {
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "refused a connection: CURVE authentication failed (client key not "
                                     "allowed)",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "refused a connection: security handshake failed (wrong server "
                                         "key, or a peer without CURVE)",
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "refused a connection: handshake failed",
    zmq.EVENT_DISCONNECTED: "a connection closed (a worker left or died, or sent a frame over the "
                            "MAXMSGSIZE limit)",
}
# after a connection closed that names no worker (ZMQ_SRCFD unknown): PING the
# workers now and again this long after, since the socket drops a closed
# connection's routing id a moment after the monitor reports it (a send in
# between still succeeds), and a send to a dropped id fails (ROUTER_MANDATORY)
PROBE_AGAIN_S = (0.02, 0.2)


def is_loopback(endpoint: str) -> bool:
    """Whether a ZeroMQ bind address is reachable from this machine only: ``ipc://``,
    ``inproc://``, or TCP/WebSocket on a loopback address (127.0.0.0/8, ``::1``,
    ``localhost``).  Wildcards, interface names, host names and any other
    transport count as reachable from elsewhere."""
    import ipaddress

    scheme, sep, rest = endpoint.partition("://")
    if not sep:
        return False
    scheme = scheme.lower()
    if scheme in ("ipc", "inproc"):
        return True
    if scheme not in ("tcp", "ws", "wss"):
        return False
    host = rest.split("/", 1)[0].rpartition(":")[0]
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_listen(listen: str, auth_dir: str | Path | None, insecure: bool = False) -> None:
    """Refuse to accept unauthenticated workers on an address other machines can reach:
    ``listen`` must be loopback, or come with CURVE keys (``auth_dir``), or be
    accepted as open on purpose (``insecure``)."""
    if auth_dir is None and not insecure and not is_loopback(listen):
        raise ServiceError(f"--listen {listen}: refusing to accept render workers on an address other machines "
                           f"can reach without authentication: give --auth-dir DIR (keys from `phalanx keys "
                           f"DIR`), bind 127.0.0.1, or pass --insecure to let anyone who reaches it join")


def connect_address(endpoint: str) -> str:
    """What a worker on another host connects to when the coordinator bound ``endpoint``."""
    for wildcard in ("0.0.0.0", "[::]", "*"):
        if f"//{wildcard}:" in endpoint:
            return endpoint.replace(wildcard, socket.gethostname(), 1)
    return endpoint


class RemoteEvaluator:
    """Render workers behind one ROUTER socket, as an `Evaluator` (``set_frame``/``evaluate``)."""

    def __init__(self, listen: str, shape: HandShape, cameras: list[Camera],
                 chamfer: ChamferSettings | None = None, settings: RemoteSettings | None = None,
                 auth_dir: str | Path | None = None, log: Callable[[str], None] = print,
                 segmenter: SkinSegmenter | SkinTables | None = None, insecure: bool = False):
        # before anything is set up: without keys only this machine may connect,
        # unless the caller accepts anyone on purpose (``insecure``)
        check_listen(listen, auth_dir, insecure)
        self.image_size: tuple[int, int] = rig_image_size(cameras)
        self.shape = shape
        self.cameras = list(cameras)
        self.chamfer = chamfer or ChamferSettings()
        self.settings = settings or RemoteSettings()
        self._log = log
        self.session = secrets.token_hex(8)
        self.comparisons = 0
        self.eval_seconds = 0.0
        # the slowest worker's own evaluation seconds per evaluate() call, summed
        # (RESULT.seconds: the time between a worker's EVAL and its RESULT)
        self.worker_seconds = 0.0
        self._call_worker_seconds: dict[bytes, float] = {}
        self.stale_replies = 0
        self.flood_dropped = 0  # messages dropped unread: over their peer's budget, or from a cut-off peer
        self.peers_cut = 0
        self._budgets: dict[bytes, PeerBudget] = {}
        self._cut: dict[bytes, int] = {}  # cut-off routing id -> messages dropped since
        self._closed_fds: set[int] = set()  # connections the monitor saw close during this _pump
        self._quiet: dict[str, tuple[float, int]] = {}  # kind of log line -> (last logged, suppressed since)
        self.resent = 0
        self.last_cameras_answered: np.ndarray | None = None
        self._workers: dict[bytes, WorkerState] = {}
        self._gone: dict[bytes, str] = {}
        self._order = 0
        self._req = 0
        self._pending: dict[int, Part] = {}
        self._plan_cache: tuple | None = None  # (workers key, {batch size: plan}) of _plan
        self._auto_spin: tuple | None = None  # (key, seconds) of spin_s
        self.trace = Trace("coordinator", self.settings.trace_dir)
        self._started = False
        self._frame: int | None = None
        self._sils: np.ndarray | None = None
        self._colour: np.ndarray | None = None
        self._segmented: dict[int, np.ndarray] = {}
        # the decision tables of every camera, in rig order; None: silhouettes only
        self.segmenter: SkinTables | None = None
        if segmenter is not None:
            names = [c.name for c in cameras]
            require_cameras(segmenter, names)
            self.segmenter = segmenter.decision_tables(names)
        self._poses: np.ndarray | None = None
        self._out: np.ndarray | None = None
        self._missing: set[int] = set()
        self._missing_logged: int | None = None
        self._probes: list[float] = []  # when to PING the workers again (PROBE_AGAIN_S)
        self._beat_due = math.inf  # when _heartbeat next has a PING to send or a silence to judge
        self._received_on = None  # the routing id frame of the message being handled
        self._closed = False

        self._ctx = zmq.Context()
        self._auth = None
        self._key_names: dict[str, str] = {}  # CURVE User-Id -> clients/NAME.key
        self._sock = self._ctx.socket(zmq.ROUTER)
        # MANDATORY: a send to a vanished worker raises instead of vanishing.
        # No HANDOVER: a routing id belongs to the connection that has it, so a
        # peer announcing another's id is ignored by libzmq instead of taking
        # that worker's connection over; workers let the socket choose their ids
        self._sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
        self._sock.setsockopt(zmq.ROUTER_HANDOVER, 0)
        self._sock.setsockopt(zmq.LINGER, 0)
        self.max_frame_bytes = max_message_bytes(self.image_size, len(cameras), colour=self.segmenter is not None)
        self._sock.setsockopt(zmq.MAXMSGSIZE, self.max_frame_bytes)
        try:
            if auth_dir is not None:
                from common.curve import client_names, secure_server

                self._auth = secure_server(self._sock, auth_dir, self.log)
                self._key_names = client_names(auth_dir)
            self._monitor = self._sock.get_monitor_socket(sum(_MONITOR_EVENTS))
            self._sock.bind(listen)
        except BaseException:
            self.close()
            raise
        self.endpoint: str = self._sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self._poller = zmq.Poller()
        self._poller.register(self._sock, zmq.POLLIN)
        self._poller.register(self._monitor, zmq.POLLIN)
        self.log(f"listening on {self.endpoint} (session {self.session}, {len(cameras)} cameras, "
                 f"{'CURVE' if auth_dir else 'no authentication'}, frames up to {self.max_frame_bytes} bytes"
                 f"{', colour frames segmented on the workers' if self.segmenter is not None else ''})")
        if auth_dir is None and not is_loopback(listen):
            self.log(f"--insecure: any peer that reaches {self.endpoint} may join as a render worker")

    # --- public -------------------------------------------------------------------

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    @property
    def segments_colour(self) -> bool:
        """Whether ``set_frame`` takes colour frames (the workers segment them)."""
        return self.segmenter is not None

    @property
    def connect_address(self) -> str:
        return connect_address(self.endpoint)

    @property
    def workers(self) -> list[WorkerState]:
        return sorted(self._workers.values(), key=lambda w: w.order)

    @property
    def comparisons_per_second(self) -> float:
        return self.comparisons / self.eval_seconds if self.eval_seconds > 0 else float("nan")

    def log(self, text: str) -> None:
        self._log(f"[coordinator] {text}")

    def wait_for_workers(self, n: int, timeout_s: float | None = None) -> None:
        """Block until ``n`` workers have registered (answering their heartbeats meanwhile)."""
        timeout_s = self.settings.wait_workers_s if timeout_s is None else timeout_s
        end = time.monotonic() + timeout_s
        while len(self._workers) < n:
            left = end - time.monotonic()
            if left <= 0:
                raise ServiceError(f"{len(self._workers)} of {n} expected workers registered at "
                                   f"{self.connect_address} within {timeout_s:.0f} s")
            self._pump(min(left, self.settings.heartbeat_s))
        self.log(f"{len(self._workers)} workers registered")

    def set_frame(self, frame: int, silhouettes: np.ndarray) -> None:
        """Send ``frame`` to the workers: silhouettes (C, H, W), or with a segmenter
        colour frames (C, H, W, 3) BGR uint8 that the workers segment."""
        images = np.asarray(silhouettes)
        W, H = self.image_size
        if images.ndim == 4:
            if self.segmenter is None:
                raise ValueError(f"frame {frame}: colour frames need a segmenter (RemoteEvaluator(segmenter=...))")
            if images.shape != (self.num_cameras, H, W, 3) or images.dtype != np.uint8:
                raise ValueError(f"frame {frame}: colour: expected shape ({self.num_cameras}, {H}, {W}, 3) "
                                 f"uint8, got {images.shape} {images.dtype}")
            colour, sils = np.ascontiguousarray(images), None
        else:
            sils = images.astype(bool, copy=False)
            if sils.shape != (self.num_cameras, H, W):
                raise ValueError(f"frame {frame}: silhouettes: expected shape ({self.num_cameras}, {H}, {W}), "
                                 f"got {sils.shape}")
            colour = None
        self._started = True
        self._frame = int(frame)
        self._sils = sils
        self._colour = colour
        self._segmented = {}
        self._pump(0)
        self._ensure_workers()
        self._assign()
        for w in self.workers:
            self._send_frame(w)

    def evaluate(self, poses: np.ndarray) -> np.ndarray:
        """poses (N, 27) float32 -> distances (C, N) float32; a camera no worker answered is NaN."""
        if self._frame is None:
            raise RuntimeError("RemoteEvaluator: set_frame() must come before evaluate()")
        poses = np.ascontiguousarray(poses, dtype=np.float32)
        if poses.ndim != 2 or poses.shape[1] != NUM_DOF or not 1 <= poses.shape[0] <= 1 << 16:
            raise ValueError(f"poses: expected shape (N, {NUM_DOF}) with 1 <= N <= 65536, got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("poses: contains non-finite values")
        t0 = time.perf_counter()
        first_req = self._req + 1  # the trace names a call by its first request
        self.trace.mark("c_call", first_req, t0)
        self._call_worker_seconds = {}
        give_up = None  # when the wait for an answer (RemoteSettings.wait_workers_s) ends
        tries = 0
        while True:
            out = self._iterate(poses)
            tries += 1
            answered = ~np.any(np.isnan(out), axis=1)
            if answered.any():
                break
            wait = self.settings.wait_workers_s
            now = time.monotonic()
            if give_up is None:
                give_up = now + wait
                # every worker was lost or failed within this iteration: wait for one, then do it again
                self.log(f"frame {self._frame}: no camera answered; waiting up to {wait:g} s (--wait-workers) "
                         f"for a worker that does")
            if now >= give_up:
                raise ServiceError(f"frame {self._frame}: no camera answered within {wait:g} s (--wait-workers; "
                                   f"{tries} tries, {len(self._workers)} workers registered at "
                                   f"{self.connect_address})")
            if self._workers:
                # live workers that all failed: give them (or newcomers) a heartbeat before trying again
                self._pump(min(self.settings.heartbeat_s, give_up - now))
            self._ensure_workers(give_up, f"frame {self._frame}: no camera answered")
            for w in self.workers:
                self._send_frame(w)
        self.last_cameras_answered = answered
        self.comparisons += poses.shape[0] * int(answered.sum())
        self.eval_seconds += time.perf_counter() - t0
        self.worker_seconds += max(self._call_worker_seconds.values(), default=0.0)
        self.trace.mark("c_return", first_req, last=self._req)
        return out

    # what bench_e2e calls the part of evaluate() that phase_seconds() leaves
    overhead_label = "transport, coordination and waiting"

    def phase_seconds(self) -> dict[str, float]:
        """Cumulative seconds inside ``evaluate`` by phase, for benchmarks
        (``coordinator.bench.e2e``): the slowest worker's own evaluation (its
        kernels, as the worker timed them between EVAL and RESULT) per call."""
        return {"workers' evaluation (slowest worker)": self.worker_seconds}

    def stats_line(self) -> str:
        flood = f"; {self.flood_dropped} messages of {self.peers_cut} flooding peers dropped" \
            if self.flood_dropped or self.peers_cut else ""
        return (f"{self.comparisons:,} comparisons in {self.eval_seconds:.1f} s of evaluation "
                f"({self.comparisons_per_second:,.0f} comparisons/s over {len(self._workers)} workers; "
                f"{self.resent} requests re-sent, {self.stale_replies} stale replies dropped{flood})")

    def say_goodbye(self, reason: str = "session over", wait_s: float = 3.0) -> None:
        """Tell every worker the session is over (they exit); idempotent.

        A worker closes its connection when it leaves, so the BYEs are repeated
        until as many connections have closed as workers were told (or ``wait_s``
        passes): on a loaded machine a BYE was seen not to reach its worker, which
        then waited out its own timeout.  A repeated BYE reaches nobody twice: a
        worker that left is unroutable, and the send fails quietly."""
        # a worker given up for lost (a late PONG on a loaded machine) may still be
        # alive and waiting: tell it too
        targets = [w.ident for w in self.workers] + [i for i in self._gone if i not in self._workers]
        self._workers.clear()
        if not targets or getattr(self, "_sock", None) is None or self._sock.closed:
            return
        from zmq.utils.monitor import recv_monitor_message

        monitor = getattr(self, "_monitor", None)
        left, end, last_send = 0, time.monotonic() + wait_s, -np.inf
        while left < len(targets) and time.monotonic() < end:
            if time.monotonic() - last_send >= 0.5:
                for ident in targets:
                    self._reply(ident, Bye(reason))
                last_send = time.monotonic()
            if monitor is None:
                time.sleep(0.1)
            elif monitor.poll(100) and recv_monitor_message(monitor)["event"] == zmq.EVENT_DISCONNECTED:
                left += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if getattr(self, "_sock", None) is not None and not self._sock.closed:
                self.say_goodbye()
                # let the BYEs leave before the socket goes: linger only waits while
                # messages are queued, and a loaded machine can need seconds
                self._sock.close(linger=5000)
            if getattr(self, "_monitor", None) is not None:
                self._monitor.close(0)
        finally:
            if getattr(self, "trace", None) is not None:
                self.trace.close()
            if self._auth is not None:
                self._auth.stop()
            self._ctx.term()

    def __enter__(self) -> "RemoteEvaluator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- one iteration ------------------------------------------------------------

    def _iterate(self, poses: np.ndarray) -> np.ndarray:
        self._pump(0)
        self._assign()
        n = poses.shape[0]
        self._poses = poses
        self._out = np.full((self.num_cameras, n), np.nan, dtype=np.float32)
        groups, missing = self._plan(n)
        self._missing = set(missing)
        for (ident, lo, count), cams in groups.items():
            w = self._workers.get(ident)
            if w is None:  # lost while earlier parts were sent; its cameras are re-planned
                self._replan(tuple(cams), lo, count, 0, None)
            else:
                self._send_part(w, tuple(cams), lo, count, 0)
        self._gather()
        for c in self._missing:
            self._out[c] = np.nan
        if self._missing and self._frame != self._missing_logged:
            # once per frame: a camera lost for good would otherwise log every iteration
            self._missing_logged = self._frame
            names = [self.cameras[c].name for c in sorted(self._missing)]
            self.log(f"frame {self._frame}: completing without cameras {names} (no live worker serves them)")
        return self._out

    def _plan(self, n: int) -> tuple[dict[tuple[bytes, int, int], tuple[int, ...]], tuple[int, ...]]:
        """Which worker gets which slice of which cameras for a batch of ``n``, and the
        cameras nobody serves; the same until the workers or their cameras change."""
        workers = self.workers
        # one plan per batch size (the filter's batch and the estimate's single
        # pose alternate), all dropped when the workers or their cameras change
        key = tuple((w.ident, w.cameras) for w in workers)
        if self._plan_cache is None or self._plan_cache[0] != key:
            self._plan_cache = (key, {})
        plans = self._plan_cache[1]
        if n in plans:
            return plans[n]
        # each camera's particles split over its workers; pieces of one worker
        # that cover the same slice travel as one request
        groups: dict[tuple[bytes, int, int], list[int]] = {}
        missing = []
        for c in range(self.num_cameras):
            serving = [w for w in workers if c in w.cameras]
            if not serving:
                missing.append(c)
                continue
            bounds = np.linspace(0, n, len(serving) + 1).round().astype(int)
            for w, lo, hi in zip(serving, bounds[:-1], bounds[1:]):
                if hi > lo:
                    groups.setdefault((w.ident, int(lo), int(hi - lo)), []).append(c)
        plan = plans[n] = ({k: tuple(v) for k, v in groups.items()}, tuple(missing))
        return plan

    @property
    def spin_s(self) -> float:
        """The spin window while results are due, seconds: ``RemoteSettings.spin_s``,
        or its "auto" over the workers registered now (logged when it changes)."""
        if self.settings.spin_s is not None:
            return self.settings.spin_s
        workers = self.workers
        # a worker that registers again on its connection may name another device or host
        key = tuple((w.ident, w.device, w.host) for w in workers)
        if self._auto_spin is None or self._auto_spin[0] != key:
            here = socket.gethostname()
            spin = coordinator_auto_spin([w.device for w in workers], sum(w.host == here for w in workers),
                                         usable_cores())
            before = 0.0 if self._auto_spin is None else self._auto_spin[1]
            if spin != before:
                self.log(f"spinning {spin * 1e3:g} ms while results are due (every worker renders on CUDA; "
                         f"--spin-ms 0 turns it off)" if spin else
                         "no longer spinning while results are due (not every worker renders on CUDA)")
            self._auto_spin = (key, spin)
        return self._auto_spin[1]

    def _gather(self) -> None:
        s = self.settings
        spin = self.spin_s
        while self._pending:
            now = time.monotonic()
            # the next deadline still ahead (a request past its own is judged with
            # its worker's beats, whose silence _heartbeat's wake-ups cover)
            first_deadline = min((t for t in (p.sent_at + self._deadline_of(p) for p in self._pending.values())
                                  if t > now), default=math.inf)
            self._pump(max(0.0, min(first_deadline - now, s.heartbeat_s)), spin)
            now = time.monotonic()
            for p in list(self._pending.values()):
                w = self._workers.get(p.worker)
                if p.req in self._pending and w is not None:
                    why = self._overdue(w, p, now)
                    if why is not None:
                        self._lose(w, f"request {p.req} (frame {self._frame}, cameras {list(p.cameras)}) {why}")

    def _deadline_of(self, p: "Part") -> float:
        w = self._workers.get(p.worker)
        return self.settings.deadline_s if w is None else self._deadline_s(w)

    def _deadline_s(self, w: WorkerState) -> float:
        """``w``'s deadline: during its warm-up ``deadline_s``, or none (0) for a
        worker that beats (its beats alone judge it), then its adaptive one."""
        if w.deadline_s is None:
            return 0.0 if w.beats else self.settings.deadline_s
        return w.deadline_s

    def _overdue(self, w: WorkerState, p: "Part", now: float) -> str | None:
        """Why open request ``p`` loses its worker ``w`` now (the end of a log
        line), or None.  A worker that does not beat: past its deadline.  One that
        beats is busy, not hung, while its beats come: it is lost when it is
        silent (nothing came from it for ``heartbeat_timeout_s`` since the
        request went out or since its last message, whichever is later) and
        late: in its warm-up (no pace to judge by: a first request's compiles
        take what they take) or past its adaptive deadline; silent for twice
        that, it is lost however early (a stopped worker is found within
        2 heartbeat_timeout_s, 1.6 s by default, whatever its pace); and past
        its warm-up, a request that outlasts ``deadline_s`` loses it however
        it beats."""
        s = self.settings
        limit = self._deadline_s(w)
        late = now > p.sent_at + limit
        if not w.beats:
            return f"missed its {limit:.3g} s deadline" if late else None
        waited = now - p.sent_at
        silent = now - max(w.last_seen, p.sent_at)
        if silent > s.heartbeat_timeout_s and (late or silent > 2 * s.heartbeat_timeout_s):
            late_for = f"unanswered for {waited:.3g} s in its warm-up" if w.deadline_s is None else \
                f"missed its {limit:.3g} s deadline" if late else f"unanswered for {waited:.3g} s"
            return f"{late_for} and nothing came from it for {silent:.3g} s: hung"
        if w.deadline_s is not None and waited > s.deadline_s:
            return f"missed the {s.deadline_s:g} s --deadline, although it beats"
        if late and w.deadline_s is not None and not p.late_logged:
            p.late_logged = True
            self.log(f"request {p.req} (frame {self._frame}) of {w.label()} is past its {limit:.3g} s deadline, "
                     f"but the worker beats: busy, not hung; waiting")
        return None

    def _send_part(self, w: WorkerState, cams: tuple[int, ...], offset: int, count: int, attempt: int) -> None:
        self._req += 1
        part = Part(self._req, w.ident, cams, offset, count, attempt, time.monotonic())
        self._pending[part.req] = part
        w.pending.add(part.req)
        msg = Eval(part.req, self._frame, cams, offset, self._poses[offset:offset + count], attempt)
        self.trace.mark("c_send", part.req)
        self._owe(w.ident)
        self._send(w, msg)  # a failure loses w, which re-plans this part

    def _replan(self, cams: tuple[int, ...], offset: int, count: int, attempt: int,
                exclude: WorkerState | None) -> None:
        """Send [offset, offset + count) of ``cams`` to other workers of those cameras."""
        by_worker: dict[bytes, list[int]] = {}
        for c in cams:
            others = [w for w in self.workers if c in w.cameras and w is not exclude]
            if not others or attempt >= self.settings.max_attempts:
                if c not in self._missing:
                    why = "no other worker serves it" if not others else f"{attempt} attempts failed"
                    self.log(f"frame {self._frame}: camera {self.cameras[c].name}: {why}")
                self._missing.add(c)
                continue
            best = min(others, key=lambda w: (len(w.pending), w.order))
            by_worker.setdefault(best.ident, []).append(c)
        for ident, cs in by_worker.items():
            w = self._workers.get(ident)
            if w is not None:
                self.resent += 1
                self.log(f"frame {self._frame}: re-sending poses {offset}-{offset + count - 1} of cameras "
                         f"{[self.cameras[c].name for c in cs]} to {w.label()} (attempt {attempt + 1})")
                self._send_part(w, tuple(cs), offset, count, attempt)

    # --- workers ------------------------------------------------------------------

    def _assign(self) -> None:
        if not self._started:
            return
        fresh = [w for w in self.workers if not w.cameras]
        if not fresh:
            return
        served = {c for w in self._workers.values() for c in w.cameras}
        orphans = [c for c in range(self.num_cameras) if c not in served]
        groups = np.array_split(np.asarray(orphans, dtype=int), min(len(fresh), len(orphans))) if orphans else []
        for w, g in zip(fresh, groups):
            w.cameras = tuple(int(c) for c in g)
        donors = []
        for w in fresh[len(groups):]:
            donor = max((v for v in self._workers.values() if v.cameras),
                        key=lambda v: (len(v.cameras), -v.order), default=None)
            if donor is not None and len(donor.cameras) >= 2:
                # rebalance: a worker that took over others' cameras gives one back
                w.cameras, donor.cameras = donor.cameras[-1:], donor.cameras[:-1]
                donors.append(donor)
                continue
            load = [sum(c in v.cameras for v in self._workers.values()) for c in range(self.num_cameras)]
            w.cameras = (int(np.argmin(load)),)
        for w in {v.ident: v for v in [*donors, *fresh]}.values():
            if w.ident in self._workers:
                self._configure(w)
                self._send_frame(w)

    def _adopt_orphans(self) -> None:
        """Give the cameras no live worker serves to the live workers, the one with
        the fewest cameras first, each reconfigured and sent the current frame:
        a lost worker's cameras are served again within the iteration it was lost in."""
        if not self._started:
            return
        adopters = [w for w in self.workers if w.cameras]
        served = {c for w in adopters for c in w.cameras}
        orphans = [c for c in range(self.num_cameras) if c not in served]
        if not orphans or not adopters:
            return
        changed: dict[bytes, WorkerState] = {}
        for c in orphans:
            w = min(adopters, key=lambda v: (len(v.cameras), v.order))
            w.cameras = tuple(sorted((*w.cameras, c)))
            changed[w.ident] = w
        for w in changed.values():
            self.log(f"worker {w.label()} takes over cameras "
                     f"{[self.cameras[c].name for c in w.cameras if c in orphans]}")
            self._configure(w)
            self._send_frame(w)

    def _configure(self, w: WorkerState) -> None:
        c0 = w.cameras[0]
        sharing = [v for v in self.workers if c0 in v.cameras]
        names = [self.cameras[c].name for c in w.cameras]
        tables = self.segmenter.select(names) if self.segmenter is not None and w.segments else None
        msg = Configure(self.session, w.ident.hex(), self.shape, [c.name for c in self.cameras], w.cameras,
                        [self.cameras[c] for c in w.cameras], self.image_size, self.chamfer,
                        (sharing.index(w), len(sharing)), self.settings.heartbeat_s, tables, w.beats)
        if self._send(w, msg):
            self._sent_setup(w)
            how = ""
            if self.segmenter is not None:
                how = ", segmenting its colour frames" if w.segments else \
                    " (it cannot segment colour frames: its silhouettes are segmented here)"
            self.log(f"worker {w.label()} serves cameras {names}{how}")

    def _send_frame(self, w: WorkerState) -> None:
        if self._frame is None or not w.cameras or w.ident not in self._workers:
            return
        cams = list(w.cameras)
        if self._colour is None:
            msg = Frame(self._frame, w.cameras, self._sils[cams])
        elif w.segments:
            msg = Frame(self._frame, w.cameras, colour=self._colour[cams])
        else:
            msg = Frame(self._frame, w.cameras, np.stack([self._segment_here(c) for c in cams]))
        if self._send(w, msg):
            self._sent_setup(w)

    def _segment_here(self, c: int) -> np.ndarray:
        """Camera ``c``'s silhouette of the current colour frame, segmented once per frame."""
        sil = self._segmented.get(c)
        if sil is None:
            sil = self._segmented[c] = self.segmenter.predict(self.cameras[c].name, self._colour[c])
        return sil

    def _ensure_workers(self, end: float | None = None, why: str = "") -> None:
        """Wait until some worker can serve a camera: until ``end`` (monotonic
        seconds; default ``wait_workers_s`` from now), then ServiceError."""
        wait = self.settings.wait_workers_s
        end = time.monotonic() + wait if end is None else end
        while not self._workers:
            left = end - time.monotonic()
            if left <= 0:
                raise ServiceError(f"{why + ': ' if why else ''}no render worker connected to "
                                   f"{self.connect_address} within {wait:g} s (--wait-workers)")
            self._pump(min(left, self.settings.heartbeat_s))
        self._assign()

    def _lose(self, w: WorkerState, reason: str) -> None:
        if self._workers.pop(w.ident, None) is None:
            return
        self._gone[w.ident] = w.name
        self.log(f"lost worker {w.label()}: {reason}")
        self._adopt_orphans()
        for req in sorted(w.pending):
            part = self._pending.pop(req, None)
            if part is not None:
                self._replan(part.cameras, part.offset, part.count, part.attempt + 1, w)
        w.pending.clear()

    # --- I/O ----------------------------------------------------------------------

    def _send(self, w: WorkerState, msg) -> bool:
        try:
            self._sock.send_multipart([w.ident, *encode(msg, self.session)], copy=False, flags=zmq.NOBLOCK)
            return True
        except zmq.ZMQError as e:
            # EHOSTUNREACH: its connection is gone; EAGAIN: it stopped reading
            self._lose(w, f"cannot send {msg.wire_name}: {e.strerror}")
            return False

    def _reply(self, ident: bytes, msg) -> None:
        """Answer a peer that may not be a worker (yet); failures do not matter."""
        try:
            self._sock.send_multipart([ident, *encode(msg, self.session)], copy=False, flags=zmq.NOBLOCK)
        except zmq.ZMQError:
            pass

    def _pump(self, timeout_s: float, spin_s: float = 0.0) -> None:
        """Wait up to ``timeout_s`` (the first ``spin_s`` of it awake) for traffic, handle
        all of it, then keep the heartbeats going."""
        if self._probes:
            timeout_s = max(0.0, min(timeout_s, self._probes[0] - time.monotonic()))
        if timeout_s > 0.0:
            # wake for the next PING or heartbeat judgement (_heartbeat), not later
            timeout_s = max(0.0, min(timeout_s, self._beat_due - time.monotonic()))
        events = dict(poll(self._poller, timeout_s, spin_s))
        if self._monitor in events:
            self._read_monitor()
        self._closed_fds.clear()
        if self._sock in events:
            limited = bool(self.settings.peer_rate)
            for _ in range(PUMP_MAX_MESSAGES):
                try:
                    frames = self._sock.recv_multipart(copy=False, flags=zmq.NOBLOCK)
                except zmq.Again:
                    break
                if limited and not self._admit(frames[0]):
                    continue
                # under CURVE every message carries its connection's client key
                self._received_on = frames[0]
                try:
                    self._on_message(frames[0].bytes, frames[1:], self._user_id(frames[0]))
                finally:
                    self._received_on = None
        self._heartbeat()

    def _read_monitor(self) -> None:
        """Handle the socket monitor's events: a closed connection loses the worker
        it carried at once, not at its next PING."""
        from zmq.utils.monitor import recv_monitor_message

        while self._monitor.poll(0):
            ev = recv_monitor_message(self._monitor)
            what, where = _MONITOR_EVENTS.get(ev["event"], ev["event"]), ev["endpoint"].decode()
            if ev["event"] != zmq.EVENT_DISCONNECTED:
                self.log(f"{what} on {where}")
                continue
            # the event's value is the closed connection's file descriptor
            fd = int(ev["value"])
            self._closed_fds.add(fd)
            w = next((v for v in self._workers.values() if v.fd == fd), None)
            if w is not None:
                self._lose(w, "its connection closed (the process died or left, or it sent a frame over the "
                              "MAXMSGSIZE limit)")
                continue
            self.log(f"{what} on {where}")
            unknown = [v for v in self.workers if v.fd is None]
            if unknown:
                # no known worker's connection: it may have been one whose descriptor is unknown
                now = time.monotonic()
                for v in unknown:
                    self._ping(v, now)
                self._probes = [now + d for d in PROBE_AGAIN_S]

    def _source_fd(self, frame) -> int | None:
        """The file descriptor of the connection a message came in on (None: unknown, e.g. inproc)."""
        try:
            fd = int(frame.get(zmq.SRCFD))
        except (zmq.ZMQError, AttributeError, TypeError, ValueError):
            return None
        return fd if fd >= 0 else None

    def _user_id(self, frame) -> str:
        """The ZAP User-Id of a received message (CURVE: its client's public key, z85); "" without CURVE."""
        if self._auth is None:
            return ""
        try:
            return frame.get("User-Id")
        except zmq.ZMQError:
            return ""

    def _key_label(self, user_id: str) -> str:
        """A client key for logs: its file in the allow-list, else its z85 text."""
        if not user_id:
            return "no key"
        name = self._key_names.get(user_id)
        return f"key {name}" if name else f"key {user_id}"

    def _heartbeat(self) -> None:
        now = time.monotonic()
        s = self.settings
        probe = bool(self._probes) and now >= self._probes[0]
        if probe:
            self._probes.pop(0)
        due = math.inf
        for w in self.workers:
            if w.ping_sent_at is not None and not w.pending:
                # an idle worker answers a PING at once; one still handling a CONFIGURE
                # or FRAME (the first one's kernel compiles) beats meanwhile, or, if it
                # does not, has its deadline's time
                limit = s.heartbeat_timeout_s if w.setup_seq is None or w.beats else \
                    max(s.heartbeat_timeout_s, self._deadline_s(w))
                if now - w.ping_sent_at > limit:
                    busy = "" if w.setup_seq is None else ", busy with a CONFIGURE or FRAME and no beat"
                    self._lose(w, f"no heartbeat reply for {now - w.ping_sent_at:.1f} s{busy}")
                    continue
                due = min(due, w.ping_sent_at + limit)
            elif w.pending and w.beats:
                # _gather judges its silence at one and at two heartbeat timeouts (_overdue)
                since = max(w.last_seen, min((self._pending[r].sent_at for r in w.pending if r in self._pending),
                                             default=now))
                t1, t2 = since + s.heartbeat_timeout_s, since + 2 * s.heartbeat_timeout_s
                due = min(due, t1 if t1 > now else t2 if t2 > now else now + s.heartbeat_s)
            if now - w.last_ping >= s.heartbeat_s or (probe and w.fd is None):
                # a ping to a busy worker is answered late, but a dead one fails
                # the send at once (ROUTER_MANDATORY), which is news worth having
                self._ping(w, now)
            due = min(due, w.last_ping + s.heartbeat_s)
        # a hair late, so that the judgement's "more than the limit" holds when it wakes
        self._beat_due = due + 1e-3

    def _ping(self, w: WorkerState, now: float) -> None:
        w.ping_seq += 1
        w.last_ping = now
        # its PONG, and a worker that beats may beat once a period while busy
        self._owe(w.ident, 2 if w.beats else 1)
        if self._send(w, Ping(w.ping_seq)) and w.ping_sent_at is None:
            w.ping_sent_at = now

    # --- per-peer budgets (RemoteSettings.peer_rate) --------------------------------

    def _owe(self, ident: bytes, n: int = 1) -> None:
        """``ident`` is sent a message that it answers (EVAL, PING): ``n`` more it may send."""
        b = self._budgets.get(ident)
        if b is not None:
            b.owed += n
        elif self.settings.peer_rate:
            self._budgets[ident] = PeerBudget(self.settings.peer_rate, time.monotonic(), owed=n)

    def _admit(self, frame) -> bool:
        """Whether the message whose routing id frame is ``frame`` is within its
        peer's budget; one that is not is dropped unread and counted, and a peer
        that keeps flooding is cut off."""
        ident = frame.bytes
        if ident in self._cut:
            self._cut[ident] += 1
            self.flood_dropped += 1
            return False
        b = self._budgets.get(ident)
        if b is not None and b.owed > 0:
            b.owed -= 1
            return True
        rate = self.settings.peer_rate
        now = time.monotonic()
        if b is None:
            if len(self._budgets) >= MAX_BUDGETS:
                self._forget_budgets(now)
            b = self._budgets[ident] = PeerBudget(rate, now)
        else:
            b.tokens = min(rate, b.tokens + (now - b.at) * rate)
            b.at = now
            if b.tokens >= rate:
                b.dropped = 0  # its budget filled up again: it had stopped
        if b.tokens >= 1.0:
            b.tokens -= 1.0
            return True
        b.dropped += 1
        self.flood_dropped += 1
        if b.dropped >= rate:
            self._cut_off(ident, frame, b.dropped)
        return False

    def _forget_budgets(self, now: float) -> None:
        """Forget the budgets of peers that are not workers, owe nothing and were quiet for 10 s."""
        for ident in [i for i, b in self._budgets.items()
                      if i not in self._workers and not b.owed and now - b.at > 10.0]:
            del self._budgets[ident]

    def _cut_off(self, ident: bytes, frame, dropped: int) -> None:
        """Stop reading ``ident``: its later messages are dropped unread, its
        connection is closed (ZMQ_SRCFD), and if it was a worker it is lost."""
        self._budgets.pop(ident, None)
        self._cut[ident] = 0
        while len(self._cut) > MAX_CUT:
            del self._cut[next(iter(self._cut))]
        self.peers_cut += 1
        closed = self._close_connection(frame)
        w = self._workers.get(ident)
        who = w.label() if w is not None else self._gone.get(ident, f"peer {ident.hex()[:12]}")
        key = f" ({self._key_label(self._user_id(frame))})" if self._auth is not None else ""
        self._log_quietly("cut", f"cut off {who}{key}: {dropped} messages beyond its budget of "
                                 f"{self.settings.peer_rate:g} a second over its answers (--peer-rate) dropped; "
                                 f"what it sends is dropped unread"
                                 f"{', its connection closed' if closed else ''}")
        if w is not None:
            self._lose(w, "it flooded the coordinator (--peer-rate)")

    def _close_connection(self, frame) -> bool:
        """Shut down the TCP or IPC connection a message came in on; libzmq sees it
        close and closes its descriptor (a peer that connects again is a new routing id)."""
        fd = self._source_fd(frame)
        if fd is None:
            return False
        self._read_monitor()
        if fd in self._closed_fds:
            return False  # closed since: the descriptor may be another connection's now
        try:
            conn = socket.socket(fileno=os.dup(fd))
        except OSError:
            return False
        try:
            conn.shutdown(socket.SHUT_RDWR)
            return True
        except OSError:
            return False
        finally:
            conn.close()  # the duplicate only

    def _log_quietly(self, kind: str, text: str) -> None:
        """Log a line that peers can cause at will at most once a second per ``kind``,
        saying how many were left out since."""
        now = time.monotonic()
        last, left_out = self._quiet.get(kind, (-math.inf, 0))
        if now - last < QUIET_S:
            self._quiet[kind] = (last, left_out + 1)
            return
        self._quiet[kind] = (now, 0)
        self.log(text + (f" ({left_out} such lines left out in the last {now - last:.1f} s)" if left_out else ""))

    def _sent_setup(self, w: WorkerState) -> None:
        """``w`` was sent a CONFIGURE or FRAME: until the PONG of a later PING it may be busy with it."""
        w.setup_seq = w.ping_seq + 1

    def _on_message(self, ident: bytes, frames: list, user_id: str = "") -> None:
        received_at = time.perf_counter()
        w = self._workers.get(ident)
        who = w.label() if w else self._gone.get(ident, f"peer {ident.hex()[:12]}")
        if w is not None and user_id != w.key:
            # a worker is its connection's key: another key never speaks for it
            self.log(f"message for worker {who} refused: it comes with {self._key_label(user_id)}, the worker "
                     f"registered with {self._key_label(w.key)}")
            return
        try:
            session, msg = decode(frames)
        except VersionMismatch as e:
            self.log(f"refused {who}: {e}")
            self._reply(ident, Error("version", str(e)))
            if w is not None:
                self._lose(w, "switched protocol version")
            return
        except ProtocolError as e:
            self.log(f"refused a malformed {shown(e.op or 'message', 64)} from {who} ({e.code}): {shown(e)}")
            self._reply(ident, Error(e.code, str(e), e.req))
            if w is not None and e.op == Result.wire_name:
                # distances that cannot be used (non-finite, negative, mis-shaped):
                # this worker's numbers are not to be trusted, its work goes elsewhere
                self._lose(w, f"it sent a bad RESULT {e.req} ({e.code}: {shown(e.reason)})")
            return
        if isinstance(msg, Register):
            source = self._received_on  # the routing id frame, which knows its connection
            self._on_register(ident, msg, user_id, None if source is None else self._source_fd(source))
            return
        if w is None:
            if isinstance(msg, Result):
                self.stale_replies += 1
            self._log_quietly("ignored", f"{msg.wire_name} from {who} ignored: not a registered worker")
            self._reply(ident, Error("not_registered", "register first (REGISTER)", getattr(msg, "req", 0)))
            return
        w.last_seen = time.monotonic()
        w.ping_sent_at = None  # any message proves it is alive
        # before its CONFIGURE a worker has no session to quote
        if session != self.session and not (session == "" and isinstance(msg, (Pong, Error, Bye))):
            self.log(f"{msg.wire_name} from {who} refused: session {session!r} is not {self.session!r}")
            self._reply(ident, Error("session", f"session {session!r} is not {self.session!r}"))
            return
        if isinstance(msg, Result):
            self.trace.mark("c_recv", msg.req, received_at)
            self._on_result(w, msg)
            self.trace.mark("c_done", msg.req)
        elif isinstance(msg, Pong):
            if w.setup_seq is not None and msg.seq >= w.setup_seq:
                w.setup_seq = None  # it has handled what came before that PING
        elif isinstance(msg, Error):
            part = self._pending.get(msg.req)
            if part is not None and part.worker != ident:
                # only the worker a request was sent to may give it up
                owner = self._workers.get(part.worker)
                self.log(f"ERROR for request {msg.req} from {who} refused: that request was sent to "
                         f"{owner.label() if owner else 'another worker'}")
                return
            self.log(f"worker {who} reported ({shown(msg.code, 64)}): {shown(msg.reason)}")
            if part is not None:
                del self._pending[msg.req]
                w.pending.discard(part.req)
                # it cannot do this piece; someone else of the camera may
                self._replan(part.cameras, part.offset, part.count, part.attempt + 1, w)
        elif isinstance(msg, Bye):
            self._lose(w, f"it left ({shown(msg.reason) or 'no reason'})")
        else:
            self.log(f"{msg.wire_name} from {who} refused: not a worker's message")
            self._reply(ident, Error("unexpected", f"a coordinator does not accept {msg.wire_name}"))

    def _on_register(self, ident: bytes, reg: Register, user_id: str = "", fd: int | None = None) -> None:
        # whatever a worker calls itself ends up in log lines: printable text only
        for what, value in [("name", reg.name), ("device", reg.device),
                            *((f"capabilities.{k}", v) for k, v in reg.capabilities.items() if isinstance(v, str))]:
            problem = printable_problem(value) if value or what != "name" else "it is empty"
            if problem is not None:
                reason = f"REGISTER: {what} {value[:64]!r}: {problem}"
                who = self._gone.get(ident, f"peer {ident.hex()[:12]}")
                self.log(f"refused {who}: {reason}")
                self._reply(ident, Error("refused", reason))
                old = self._workers.get(ident)
                if old is not None:
                    self._lose(old, f"it registered again with a bad {what}")
                return
        instance = str(reg.capabilities.get("instance", ""))
        if fd is not None:
            # a closed connection's descriptor may be this one's now: its event,
            # queued before this REGISTER came, must be handled before ``fd`` names a worker
            self._read_monitor()
        old = self._workers.get(ident)
        if old is not None and old.instance == instance:
            # a repeated REGISTER (it had not heard back yet): repeat the answer
            if old.cameras:
                self._configure(old)
                self._send_frame(old)
            return
        if old is not None:
            self._lose(old, "it registered again (restarted)")
        self._order += 1
        w = WorkerState(ident, reg.name, reg.device, instance, self._order, last_seen=time.monotonic(),
                        segments=reg.capabilities.get("segmentation") == SEGMENTATION_CAPABILITY,
                        beats=reg.capabilities.get("beats") == BEATS_CAPABILITY,
                        host=str(reg.capabilities.get("host", "")), key=user_id, fd=fd)
        self._workers[ident] = w
        host = reg.capabilities.get("host", "?")
        key = f", {self._key_label(user_id)}" if self._auth is not None else ""
        self.log(f"worker {w.label()} registered from host {host} (protocol {reg.protocol}{key})")
        self._assign()

    def _on_result(self, w: WorkerState, msg: Result) -> None:
        part = self._pending.get(msg.req)
        if part is None:
            # a request answered already, re-sent, or of an earlier frame
            self.stale_replies += 1
            self.log(f"dropped a stale RESULT {msg.req} (frame {msg.frame}) from {w.label()}")
            return
        if part.worker != w.ident:
            # only the worker a request was sent to may answer it
            self.stale_replies += 1
            owner = self._workers.get(part.worker)
            self.log(f"RESULT {msg.req} from {w.label()} refused: that request was sent to "
                     f"{owner.label() if owner else 'another worker'}")
            return
        expected = (self._frame, part.attempt, part.cameras, part.offset, (len(part.cameras), part.count))
        got = (msg.frame, msg.attempt, msg.camera_indices, msg.offset, msg.distances.shape)
        if got != expected:
            # its own request answered with something else: its numbers are not to be trusted
            fields = ("frame", "attempt", "cameras", "offset", "shape")
            wrong = ", ".join(f"{f} {g} (expected {e})" for f, g, e in zip(fields, got, expected) if g != e)
            self._lose(w, f"its RESULT {msg.req} does not answer the request: {wrong}")
            return
        del self._pending[msg.req]
        w.pending.discard(msg.req)
        w.served += 1
        w.answer(time.monotonic() - part.sent_at, self.settings)
        self._call_worker_seconds[w.ident] = self._call_worker_seconds.get(w.ident, 0.0) + msg.seconds
        self._out[list(part.cameras), part.offset:part.offset + part.count] = msg.distances
