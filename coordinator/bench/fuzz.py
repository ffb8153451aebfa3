"""`phalanx bench --fuzz N`: N fuzzed messages at a live coordinator and at a live worker.

Each message is a mutation of a valid encoded message of the protocol (every
op, shaped for the rig at hand), drawn with numpy's generator: a frame cut
short, bits flipped, a header or body field given a value of another type
(or removed, or one added), a payload frame cut or grown, frames dropped,
repeated or spliced from another message, or random frames altogether.

coordinator
    A child process runs a ``RemoteEvaluator`` with one local worker process
    and a tracking loop over a synthetic take (over and over); the bench sends
    the messages from a DEALER as a peer would.  Every ``probe_every``
    messages a second DEALER registers: a valid REGISTER must get its
    CONFIGURE within ``timeout_s``; it then leaves (BYE).  A fuzzed message
    that happens to be a valid REGISTER makes the sender a worker: it leaves
    at once when its CONFIGURE comes.
worker
    A ``phalanx worker`` process connects to a ROUTER of the bench's, which
    configures it (CONFIGURE, FRAME) and sends the messages; every
    ``probe_every`` messages it configures it again (a fuzzed message may
    have been a valid CONFIGURE or FRAME of its own) and a PING must get its
    PONG and an EVAL its RESULT, with the numbers of before the fuzz, within
    ``timeout_s``.  Mutations that decode to a message that ends a worker by
    design (BYE; ERROR ``version`` or ``refused``) are not sent, and counted.

Reported per target: crashes (the process died), hangs (a probe unanswered
within ``timeout_s``), wrong answers (a probe's RESULT not the expected one),
the resident memory (VmRSS from /proc) at the start, after a warm-up of a
tenth of the messages and at the end, and its growth over the last nine
tenths (a linear fit of the samples at the probes, MiB per 10,000 messages).
"""
from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import msgpack
import numpy as np
import zmq

from common.protocol import (Bye, Configure, Error, Eval, Frame, Ping, Pong, ProtocolError, Register, Result,
                             VersionMismatch, decode, encode)

SESSION = "f0220ddba11f0220"
# worker exits on these, by design: not sent to the worker
ENDS_A_WORKER = ("version", "refused")
MUTATIONS = ("truncate", "bit flips", "field", "payload", "frames", "splice", "random")
EDGE_INTS = (0, -1, 1, 2 ** 31, -2 ** 63, 2 ** 64 - 1, 2 ** 62, 64, 65536)
EDGE_FLOATS = (float("nan"), float("inf"), float("-inf"), -0.0, 1e308, 1e-308, 0.5)
WORDS = ("REGISTER", "CONFIGURE", "FRAME", "EVAL", "RESULT", "PING", "PONG", "ERROR", "BYE", "float32", "uint8",
         "bool", "float64", "object", SESSION, "")


# --- mutations -----------------------------------------------------------------------

def _wire(frames: list) -> list[bytes]:
    return [f if isinstance(f, bytes) else bytes(memoryview(f).cast("B")) for f in frames]


class Mutator:
    """Mutations of valid encoded messages, from one numpy generator."""

    def __init__(self, valid: list[list], seed: int = 0):
        self.valid = [_wire(v) for v in valid]
        self.rng = np.random.default_rng(seed)
        self.kinds: Counter = Counter()

    def _pick(self, values: tuple):
        # by index: numpy's choice would turn a list of Python ints into floats
        return values[int(self.rng.integers(len(values)))]

    def value(self, depth: int = 0):
        """A value msgpack carries, of a type drawn at random: what a hostile peer can put in a field."""
        r = self.rng
        kind = int(r.integers(10 if depth < 2 else 8))
        if kind == 0:
            return None
        if kind == 1:
            return bool(r.integers(2))
        if kind == 2:
            return self._pick(EDGE_INTS)
        if kind == 3:
            return int(r.integers(-1000, 1000))
        if kind == 4:
            return self._pick(EDGE_FLOATS)
        if kind == 5:
            return "".join(chr(int(c)) for c in r.integers(0, 0x250, int(r.integers(0, 20))))
        if kind == 6:
            return r.bytes(int(r.integers(0, 20)))
        if kind == 7:
            return self._pick(WORDS)
        if kind == 8:
            return [self.value(depth + 1) for _ in range(int(r.integers(0, 5)))]
        return {str(self.value(depth + 1))[:8]: self.value(depth + 1) for _ in range(int(r.integers(0, 4)))}

    def _field(self, frames: list[bytes]) -> list[bytes]:
        header = msgpack.unpackb(frames[0], raw=False)
        r = self.rng
        # a header field, a body field, or one nested a level further (a camera, the shape)
        target = header
        if header.get("body") and r.random() < 0.6:
            target = header["body"]
            nested = [k for k, v in target.items() if isinstance(v, (dict, list)) and v]
            if nested and r.random() < 0.4:
                inner = target[nested[int(r.integers(len(nested)))]]
                target = inner if isinstance(inner, dict) else inner[int(r.integers(len(inner)))]
                if not isinstance(target, dict):
                    target = header["body"]
        what = r.random()
        if what < 0.15 or not target:
            target[str(self.value(1))[:12]] = self.value()
        else:
            key = sorted(target, key=str)[int(r.integers(len(target)))]
            if what < 0.3:
                del target[key]
            else:
                target[key] = self.value()
        return [msgpack.packb(header, use_bin_type=True), *frames[1:]]

    def __call__(self) -> tuple[str, list[bytes]]:
        """(kind, frames) of one fuzzed message."""
        r = self.rng
        frames = list(self.valid[int(r.integers(len(self.valid)))])
        kind = MUTATIONS[int(r.integers(len(MUTATIONS)))]
        if kind == "truncate":
            i = int(r.integers(len(frames)))
            frames[i] = frames[i][:int(r.integers(len(frames[i]) + 1))]
        elif kind == "bit flips":
            i = int(r.integers(len(frames)))
            if frames[i]:
                b = bytearray(frames[i])
                for pos in r.integers(0, 8 * len(b), int(r.integers(1, 9))):
                    b[pos // 8] ^= 1 << int(pos % 8)
                frames[i] = bytes(b)
        elif kind == "field":
            frames = self._field(frames)
        elif kind == "payload":
            if len(frames) > 1:
                i = int(r.integers(1, len(frames)))
                cut = int(r.integers(len(frames[i]) + 1))
                frames[i] = frames[i][:cut] + r.bytes(int(r.integers(0, 17)))
            else:
                frames.append(r.bytes(int(r.integers(0, 65))))
        elif kind == "frames":
            i = int(r.integers(len(frames)))
            if r.random() < 0.5 and len(frames) > 1:
                del frames[i]
            else:
                frames.insert(i, frames[i])
        elif kind == "splice":
            other = self.valid[int(r.integers(len(self.valid)))]
            frames = [frames[0], *other[1:]] if r.random() < 0.5 else [other[0], *frames[1:]]
        else:
            frames = [r.bytes(int(r.integers(0, 301))) for _ in range(int(r.integers(0, 5)))]
            if frames and r.random() < 0.5:
                # a map's first byte, so that msgpack gets further in
                frames[0] = bytes([0x80 | int(r.integers(16))]) + frames[0]
        self.kinds[kind] += 1
        # a ZeroMQ message has at least one frame
        return kind, frames or [b""]


def worker_ending(frames: list[bytes]) -> bool:
    """Whether ``frames`` decode to a message after which a worker leaves by design."""
    try:
        _, msg = decode(frames)
    except VersionMismatch as e:
        return e.op == "ERROR" and isinstance(e.body, dict) and e.body.get("code") in ENDS_A_WORKER
    except ProtocolError:
        return False
    return isinstance(msg, Bye) or (isinstance(msg, Error) and msg.code in ENDS_A_WORKER)


# --- the rig and its valid messages ---------------------------------------------------

def take(folder: Path) -> Path:
    """A small synthetic take (2 cameras, 48 px) for both targets."""
    from coordinator.synthesis.synth import SynthSettings, synthesize

    seq = folder / "seq"
    synthesize(seq, SynthSettings(num_cameras=2, image_size=48, frames=120, seed=1), progress=False)
    return seq


def _frame0(seq: Path, seed: int):
    """The take's rig, hand, first frame's silhouettes and 16 poses near its truth."""
    from common.camera import load_calibration
    from common.sequence import Sequence
    from coordinator.track import load_hand

    with Sequence.open(seq) as sq:
        cams = load_calibration(sq.calibration_path)
        sils = sq.read_silhouettes(0)
        pose = sq.truth().poses[0]
    poses = (pose + np.random.default_rng(seed).normal(0, 2, (16, len(pose)))).astype(np.float32)
    return load_hand(seq, None), cams, sils, poses


def _valid_messages(shape, cams, sils, poses, distances, session: str = SESSION) -> list[list]:
    from common.render import ChamferSettings

    idx = tuple(range(len(cams)))
    configure = Configure(session, "fuzz", shape, [c.name for c in cams], idx, cams, cams[0].size,
                          ChamferSettings(), (0, 1), 0.25)
    msgs = [
        Register("fuzzer", "cpu", {"instance": "0" * 16, "host": "fuzz", "segmentation": "skin64"}),
        configure, Frame(0, idx, sils), Eval(1, 0, idx, 0, poses), Result(1, 0, idx, 0, distances),
        Ping(1), Pong(1), Error("state", "a reason", 1), Bye("a reason"),
    ]
    # a CONFIGURE names its session in its body too: the bench's, whatever the others carry
    return [encode(m, SESSION if isinstance(m, Configure) else session) for m in msgs]


# --- measurement ----------------------------------------------------------------------

def rss_mib(pid: int) -> float | None:
    """VmRSS of ``pid`` in MiB (None: gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


@dataclass
class FuzzResult:
    target: str
    messages: int
    sent: int = 0
    skipped_session_enders: int = 0
    seconds: float = 0.0
    crashes: int = 0
    hangs: int = 0
    wrong_answers: int = 0
    probes: int = 0
    probe_p50_ms: float | None = None
    probe_max_ms: float | None = None
    rss_start_mib: float | None = None
    rss_warm_mib: float | None = None
    rss_end_mib: float | None = None
    rss_growth_mib_per_10k: float | None = None
    replies: dict = field(default_factory=dict)  # ERROR codes (and other ops) the target sent back
    mutations: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    samples: list = field(default_factory=list)  # (messages sent, RSS MiB) at each probe

    def to_dict(self) -> dict:
        d = asdict(self)
        d["flat_memory"] = self.flat_memory
        d["ok"] = self.ok
        return d

    @property
    def flat_memory(self) -> bool:
        # allocator noise is a few MiB; a leak of a few hundred bytes a message is tens per 100,000
        return self.rss_growth_mib_per_10k is not None and abs(self.rss_growth_mib_per_10k) < 0.5

    @property
    def ok(self) -> bool:
        return self.crashes == 0 and self.hangs == 0 and self.wrong_answers == 0 and self.sent > 0

    def finish(self, t0: float, probe_ms: list[float], warm_at: int) -> None:
        self.seconds = time.monotonic() - t0
        self.probes = len(probe_ms)
        if probe_ms:
            self.probe_p50_ms = float(np.median(probe_ms))
            self.probe_max_ms = float(np.max(probe_ms))
        warm = [(n, m) for n, m in self.samples if n >= warm_at and m is not None]
        if warm:
            self.rss_warm_mib = warm[0][1]
        if len(warm) >= 3:
            n, m = np.asarray(warm, dtype=float).T
            if n[-1] > n[0]:
                self.rss_growth_mib_per_10k = float(np.polyfit(n, m, 1)[0] * 1e4)


def _count_reply(result: FuzzResult, frames) -> object | None:
    try:
        _, msg = decode(frames)
    except ProtocolError:
        result.replies["(undecodable)"] = result.replies.get("(undecodable)", 0) + 1
        return None
    key = f"ERROR {msg.code}" if isinstance(msg, Error) else msg.wire_name
    result.replies[key] = result.replies.get(key, 0) + 1
    return msg


# --- the worker target ----------------------------------------------------------------

def _send_all(result: FuzzResult, n: int, proc: subprocess.Popen, who: str, timeout_s: float,
              next_frames: Callable[[], list | None], send: Callable[[list], None], drain: Callable[[], None],
              probe: Callable[[int], bool], probes_before: int, probe_every: int,
              progress: Callable[[], str], log: Callable[[str], None]) -> None:
    """Send ``n`` fuzzed messages to ``who`` (``next_frames``: the next one's frames,
    None to skip one), ``drain`` after each, and ``probe`` every ``probe_every``
    with the RSS sampled; stops at a send that times out, an exit or a failed probe."""
    k = probes_before
    while result.sent < n:
        frames = next_frames()
        if frames is None:
            continue
        try:
            send(frames)
        except zmq.Again:
            result.hangs += 1
            result.notes.append(f"message {result.sent}: the {who} stopped reading for {timeout_s:g} s")
            return
        result.sent += 1
        drain()
        if result.sent % probe_every == 0 or result.sent == n:
            if proc.poll() is not None:
                return
            k += 1
            if not probe(k):
                return
            result.samples.append((result.sent, rss_mib(proc.pid)))
            if result.sent % (probe_every * 20) == 0:
                log(progress())


def fuzz_worker(seq: Path, logs: Path, n: int, probe_every: int = 500, timeout_s: float = 10.0, seed: int = 0,
                log=print) -> FuzzResult:
    from common.render import ChamferSettings
    from coordinator.service.launch import worker_command
    from worker.evaluators import LocalEvaluator

    shape, cams, sils, poses = _frame0(seq, seed)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(0, sils)
    expected = ref.evaluate(poses)
    ref.close()
    idx = tuple(range(len(cams)))
    configure = Configure(SESSION, "fuzz", shape, [c.name for c in cams], idx, cams, cams[0].size,
                          ChamferSettings(), (0, 1), 0.25)
    mutate = Mutator(_valid_messages(shape, cams, sils, poses, expected), seed)
    result = FuzzResult("worker", n)
    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    router.setsockopt(zmq.ROUTER_MANDATORY, 1)  # a full pipe blocks the send instead of dropping it
    router.setsockopt(zmq.SNDTIMEO, int(timeout_s * 1000))
    port = router.bind_to_random_port("tcp://127.0.0.1")
    err = open(logs / "worker.log", "w+")
    proc = subprocess.Popen(worker_command(f"tcp://127.0.0.1:{port}", "cpu", "fuzzed", timeout_s=120, threads=1),
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
    probe_ms: list[float] = []
    try:
        if not router.poll(120_000):
            raise RuntimeError("the worker did not register within 120 s")
        ident = router.recv_multipart()[0]

        def send(frames) -> None:
            router.send_multipart([ident, *frames], copy=False)

        def drain() -> list:
            out = []
            while router.poll(0):
                out.append(_count_reply(result, router.recv_multipart(copy=False)[1:]))
            return out

        def probe(req: int) -> bool:
            """Configure it again, then PING -> PONG and EVAL -> the expected RESULT."""
            t0 = time.monotonic()
            send(encode(configure, SESSION))
            send(encode(Frame(0, idx, sils), SESSION))
            send(encode(Ping(req), SESSION))
            send(encode(Eval(req, 0, idx, 0, poses), SESSION))
            pong = res = None
            end = t0 + timeout_s
            while pong is None or res is None:
                left = end - time.monotonic()
                if left <= 0 or not router.poll(int(left * 1000)):
                    result.hangs += 1
                    result.notes.append(f"probe {req}: {'no PONG' if pong is None else 'no RESULT'} within "
                                        f"{timeout_s:g} s")
                    return False
                msg = _count_reply(result, router.recv_multipart(copy=False)[1:])
                if isinstance(msg, Pong) and msg.seq == req:
                    pong = msg
                elif isinstance(msg, Result) and msg.req == req:
                    res = msg
            probe_ms.append((time.monotonic() - t0) * 1e3)
            if res.distances.shape != expected.shape or not np.array_equal(res.distances, expected):
                result.wrong_answers += 1
                result.notes.append(f"probe {req}: the RESULT differs from before the fuzz")
            return True

        if not probe(1):
            raise RuntimeError("the worker did not answer before any fuzzing")
        result.rss_start_mib = rss_mib(proc.pid)
        result.samples.append((0, result.rss_start_mib))
        def next_frames() -> list | None:
            _, frames = mutate()
            if worker_ending(frames):
                result.skipped_session_enders += 1
                return None
            return frames

        t0 = time.monotonic()
        _send_all(result, n, proc, "worker", timeout_s, next_frames, send, drain, probe, 1, probe_every,
                  lambda: f"  worker: {result.sent:,} messages, RSS {result.samples[-1][1]:.1f} MiB", log)
        result.rss_end_mib = rss_mib(proc.pid)
        if proc.poll() is not None:
            result.crashes += 1
            result.notes.append(f"the worker exited with status {proc.returncode} after {result.sent} messages")
        result.finish(t0, probe_ms, n // 10)
        send(encode(Bye("fuzz over"), SESSION))
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            result.notes.append("the worker did not leave on BYE within 30 s")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        router.close(0)
        ctx.term()
        err.seek(0)
        text = err.read()
        err.close()
        # what the worker caught from its own code (ERROR internal): a bug a message found
        failed = [line for line in text.splitlines() if "] " in line and " failed: " in line]
        if failed:
            result.notes.append(f"{len(failed)} requests failed inside the worker (ERROR internal), e.g. "
                                f"{failed[:3]}")
        if not result.ok:
            result.notes.append(f"worker log tail: {text[-2000:]}")
    result.mutations = dict(mutate.kinds)
    return result


# --- the coordinator target -----------------------------------------------------------

def serve_coordinator(seq: str, status: str) -> int:
    """The coordinator of the bench: a RemoteEvaluator on a free loopback port with
    one local worker, tracking ``seq`` over and over until SIGTERM; ``status``
    gets {"endpoint", "pid", "frames"} (frames set so far), rewritten each second."""
    from common.atomic import atomic_write_bytes
    from common.camera import load_calibration
    from common.sequence import Sequence
    from coordinator.service.launch import LocalWorkers
    from coordinator.service.remote import RemoteEvaluator, RemoteSettings
    from coordinator.track import TrackSettings, load_hand, run_track

    def stop(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    with Sequence.open(seq) as sq:
        cams = load_calibration(sq.calibration_path)
    shape = load_hand(Path(seq), None)
    settings = TrackSettings(model="constrained", particles=16, repeat=1, init="truth", seed=0)
    log = (lambda m: print(m, file=sys.stderr, flush=True))

    class Counted(RemoteEvaluator):
        frames = 0
        written = 0.0

        def set_frame(self, frame, images):
            super().set_frame(frame, images)
            Counted.frames += 1
            if time.monotonic() - Counted.written >= 1.0:
                Counted.written = time.monotonic()
                atomic_write_bytes(Path(status), json.dumps(
                    {"endpoint": self.endpoint, "pid": os.getpid(), "frames": Counted.frames}).encode())

    with tempfile.TemporaryDirectory(prefix="phalanx-fuzz-") as tmp, \
            Counted("tcp://127.0.0.1:*", shape, cams, settings.chamfer_settings(),
                    RemoteSettings(peer_rate=0), log=log) as ev:  # every fuzzed message read: no per-peer limit
        with LocalWorkers(1, ev.endpoint, "cpu", log=log, grace_s=3):
            try:
                ev.wait_for_workers(1)
                while True:
                    run_track(seq, Path(tmp) / "tracks.npz", settings, evaluator=ev, progress=False, log=log)
            finally:
                ev.say_goodbye()
    return 0


def _status(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def fuzz_coordinator(seq: Path, logs: Path, n: int, probe_every: int = 500, timeout_s: float = 10.0,
                     seed: int = 0, log=print) -> FuzzResult:
    result = FuzzResult("coordinator", n)
    with tempfile.TemporaryDirectory(prefix="phalanx-fuzz-") as tmp:
        shape, cams, sils, poses = _frame0(seq, seed)
        distances = np.random.default_rng(seed).random((len(cams), len(poses))).astype(np.float32)
        mutate = Mutator(_valid_messages(shape, cams, sils, poses, distances, ""), seed)
        status = Path(tmp) / "status.json"
        err = open(logs / "coordinator.log", "w+")
        proc = subprocess.Popen([sys.executable, "-m", "coordinator.bench.fuzz", "serve-coordinator", str(seq),
                                 str(status)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        ctx = zmq.Context()
        socks = []
        probe_ms: list[float] = []
        frames_at_start = 0
        try:
            end = time.monotonic() + 180
            while _status(status).get("frames", 0) < 2:
                if proc.poll() is not None or time.monotonic() > end:
                    raise RuntimeError("the coordinator did not start tracking within 180 s")
                time.sleep(0.1)
            endpoint = _status(status)["endpoint"]

            def dealer() -> zmq.Socket:
                s = ctx.socket(zmq.DEALER)
                s.setsockopt(zmq.LINGER, 0)
                s.setsockopt(zmq.SNDTIMEO, int(timeout_s * 1000))
                s.connect(endpoint)
                socks.append(s)
                return s

            fuzzer, prober = dealer(), dealer()

            def answer(sock: zmq.Socket) -> None:
                """Read what came back; registered by a fuzzed REGISTER, leave at once."""
                while sock.poll(0):
                    msg = _count_reply(result, sock.recv_multipart(copy=False))
                    if isinstance(msg, Configure):
                        sock.send_multipart(encode(Bye("a fuzzer, not a worker")), copy=False)

            def probe(k: int) -> bool:
                answer(prober)
                t0 = time.monotonic()
                prober.send_multipart(encode(Register("probe", "cpu", {"instance": secrets.token_hex(8),
                                                                        "host": "fuzz"})), copy=False)
                end = t0 + timeout_s
                while True:
                    left = end - time.monotonic()
                    if left <= 0 or not prober.poll(int(left * 1000)):
                        result.hangs += 1
                        result.notes.append(f"probe {k}: no CONFIGURE within {timeout_s:g} s of a REGISTER")
                        return False
                    msg = _count_reply(result, prober.recv_multipart(copy=False))
                    if isinstance(msg, Configure):
                        break
                probe_ms.append((time.monotonic() - t0) * 1e3)
                prober.send_multipart(encode(Bye("probe over")), copy=False)
                return True

            if not probe(0):
                raise RuntimeError("the coordinator did not configure a worker before any fuzzing")
            frames_at_start = _status(status).get("frames", 0)
            result.rss_start_mib = rss_mib(proc.pid)
            result.samples.append((0, result.rss_start_mib))
            t0 = time.monotonic()
            _send_all(result, n, proc, "coordinator", timeout_s, lambda: mutate()[1],
                      lambda frames: fuzzer.send_multipart(frames, copy=False), lambda: answer(fuzzer), probe, 0,
                      probe_every, lambda: f"  coordinator: {result.sent:,} messages, RSS "
                                           f"{result.samples[-1][1]:.1f} MiB, "
                                           f"{_status(status).get('frames', 0):,} frames tracked", log)
            result.rss_end_mib = rss_mib(proc.pid)
            time.sleep(1.1)  # one more status write
            tracked = _status(status).get("frames", 0) - frames_at_start
            result.notes.append(f"{tracked} frames tracked while fuzzed")
            if tracked <= 0:
                result.hangs += 1
                result.notes.append("the tracking loop made no progress")
            if proc.poll() is not None:
                result.crashes += 1
                result.notes.append(f"the coordinator exited with status {proc.returncode} after "
                                    f"{result.sent} messages")
            result.finish(t0, probe_ms, n // 10)
        finally:
            for s in socks:
                s.close(0)
            ctx.term()
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    result.notes.append("the coordinator did not end within 30 s of SIGTERM")
                    proc.kill()
                    proc.wait()
            err.seek(0)
            tail = err.read()[-2000:]
            err.close()
            if not result.ok:
                result.notes.append(f"coordinator log tail: {tail}")
    result.mutations = dict(mutate.kinds)
    return result


def run_fuzz(n: int, targets: tuple[str, ...] = ("coordinator", "worker"), probe_every: int = 500,
             timeout_s: float = 10.0, seed: int = 0, log=print, log_dir: str | Path | None = None) -> list[FuzzResult]:
    """Fuzz each of ``targets`` with ``n`` messages; the processes' logs go to
    ``log_dir`` (kept), else to a temporary folder."""
    out = []
    with tempfile.TemporaryDirectory(prefix="phalanx-fuzz-take-") as tmp:
        seq = take(Path(tmp))
        logs = Path(log_dir) if log_dir else Path(tmp)
        logs.mkdir(parents=True, exist_ok=True)
        for target in targets:
            out.append(_one(target, seq, logs, n, probe_every, timeout_s, seed, log))
    return out


def _one(target: str, seq: Path, logs: Path, n: int, probe_every: int, timeout_s: float, seed: int,
         log) -> FuzzResult:
    fn = {"coordinator": fuzz_coordinator, "worker": fuzz_worker}[target]
    log(f"fuzzing the {target}: {n:,} messages, a probe every {probe_every}, {timeout_s:g} s to answer")
    r = fn(seq, logs, n, probe_every, timeout_s, seed, log)
    log(f"{target}: {r.sent:,} messages in {r.seconds:.1f} s ({r.skipped_session_enders} session enders not "
        f"sent), {r.crashes} crashes, {r.hangs} hangs, {r.wrong_answers} wrong answers over {r.probes} "
        f"probes (p50 {r.probe_p50_ms or float('nan'):.1f} ms, max {r.probe_max_ms or float('nan'):.1f} ms); "
        f"RSS {r.rss_start_mib or float('nan'):.1f} -> {r.rss_warm_mib or float('nan'):.1f} (warm) -> "
        f"{r.rss_end_mib or float('nan'):.1f} MiB, "
        f"{r.rss_growth_mib_per_10k if r.rss_growth_mib_per_10k is not None else float('nan'):+.3f} MiB per "
        f"10,000 after the warm-up ({'flat' if r.flat_memory else 'NOT flat'})")
    for note in r.notes:
        log(f"  {note}")
    return r


if __name__ == "__main__":
    if sys.argv[1:2] == ["serve-coordinator"]:
        sys.exit(serve_coordinator(sys.argv[2], sys.argv[3]))
    sys.exit("usage: python -m coordinator.bench.fuzz serve-coordinator SEQ STATUS (phalanx bench --fuzz N runs it)")
