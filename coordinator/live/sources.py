"""Where live camera frames come from, behind one small interface (docs/live.md).

A ``FrameSource`` hands out ``CameraFrame``s one at a time, in the order they
arrive, across all of its cameras:

    start()                 open the cameras / connect (after the tracker is ready)
    read(timeout_s)         the next CameraFrame, or None if none came within timeout_s
    finished                True once no frame will ever come again
    close()
    stats()                 counters for the run's report

Three kinds: a sequence directory played at its frame rate (``SequenceSource``),
OpenCV ``VideoCapture`` per camera (``CaptureSource``: a device index, a file or
a stream URL, named by the calibration's camera names), and a ZeroMQ SUB socket
connected to publishers of docs/live.md's camera-frame messages (``ZmqSource``,
what ``phalanx replay`` sends).
"""
from __future__ import annotations

import queue
import threading
import time
from pathlib import Path
from typing import Protocol

import numpy as np

from coordinator.live.messages import END, CameraFrame, MessageError, decode_message, frame_of


class FrameSource(Protocol):
    cameras: tuple[str, ...]

    def start(self) -> None: ...

    def read(self, timeout_s: float) -> CameraFrame | None: ...

    @property
    def finished(self) -> bool: ...

    def stats(self) -> dict: ...

    def close(self) -> None: ...


def is_zmq_address(text: str) -> bool:
    return text.startswith(("tcp://", "ipc://", "inproc://"))


# --- a sequence directory ----------------------------------------------------------

def sequence_images(seq, frame: int, camera: str) -> np.ndarray:
    """The image of ``camera`` at ``frame`` as a live source sends it: a silhouette
    sequence's (H, W) bool mask, an rgb sequence's (H, W, 3) BGR colour frame."""
    if seq.info.kind == "silhouette":
        return seq.read_silhouettes(frame, [camera])[0]
    return seq.read_frame(camera, frame)


class SequenceSource:
    """A sequence directory's frames, camera after camera, frame ``i`` due at
    ``start + i / fps`` (``fps`` None: the sequence's; 0: as fast as read).

    ``drop`` (0..1) leaves out that share of camera-frames at random (``seed``),
    as a lossy link would; ``frames`` restricts the frames played; ``start_at``
    (seconds since the epoch) fixes when frame 0 of the sequence is due, so that
    several players share one clock: frames whose time has passed are skipped."""

    def __init__(self, seq_dir: str | Path, cameras: list[str] | None = None, fps: float | None = None,
                 drop: float = 0.0, seed: int = 0, frames: np.ndarray | None = None,
                 start_at: float | None = None):
        from common.sequence import Sequence

        self.seq = Sequence.open(seq_dir)
        self.cameras = tuple(cameras or self.seq.info.cameras)
        unknown = [c for c in self.cameras if c not in self.seq.info.cameras]
        if unknown:
            raise ValueError(f"{seq_dir}: no camera {unknown[0]!r}; it has {list(self.seq.info.cameras)}")
        self.fps = float(self.seq.info.fps if fps is None else fps)
        if self.fps < 0:
            raise ValueError(f"fps: expected a non-negative rate, got {fps}")
        if not 0 <= drop < 1:
            raise ValueError(f"drop: expected a share in [0, 1), got {drop}")
        self.drop = float(drop)
        self.rng = np.random.default_rng(seed)
        self.frames = self.seq.frames if frames is None else np.asarray(frames)
        self.start_at = start_at
        self.sent = dict.fromkeys(self.cameras, 0)
        self.dropped = dict.fromkeys(self.cameras, 0)
        self.skipped = 0  # camera-frames whose time had passed at start
        self._plan = None

    def start(self) -> None:
        t0 = time.time() if self.start_at is None else self.start_at
        first = int(self.seq.frames[0])
        self._plan = iter([(int(f), c, t0 + ((int(f) - first) / self.fps if self.fps else 0.0))
                           for f in self.frames for c in self.cameras])
        self._next = next(self._plan, None)

    def _due(self) -> tuple[int, str, float] | None:
        """The next camera-frame to send (drops and skips counted on the way)."""
        while self._next is not None:
            f, c, due = self._next
            if self.start_at is not None and self.fps and time.time() > due + 0.5 / self.fps:
                self.skipped += 1
                self._next = next(self._plan, None)
                continue
            # one draw for every camera-frame, sent or skipped: the drops of a
            # seed are the same whatever else happens
            if self.drop and self.rng.random() < self.drop:
                self.dropped[c] += 1
                self._next = next(self._plan, None)
                continue
            return self._next
        return None

    def read(self, timeout_s: float) -> CameraFrame | None:
        if self._plan is None:
            self.start()
        item = self._due()
        if item is None:
            return None
        f, c, due = item
        wait = due - time.time()
        if wait > timeout_s:
            time.sleep(max(timeout_s, 0.0))
            return None
        if wait > 0:
            time.sleep(wait)
        self._next = next(self._plan, None)
        self.sent[c] += 1
        return CameraFrame(c, f, time.time(), sequence_images(self.seq, f, c), time.perf_counter())

    @property
    def finished(self) -> bool:
        return self._plan is not None and self._due() is None

    def stats(self) -> dict:
        return {"sent": sum(self.sent.values()), "dropped": sum(self.dropped.values()), "skipped": self.skipped}

    def close(self) -> None:
        self.seq.close()


# --- OpenCV VideoCapture ------------------------------------------------------------

def parse_capture(spec: str) -> tuple[str, int | str]:
    """``NAME=SPEC`` of ``--source``: a camera name of the calibration and a
    device index, a file or a stream URL."""
    name, sep, target = spec.partition("=")
    if not sep or not name.strip() or not target.strip():
        raise ValueError(f"--source {spec}: expected CAMERA=DEVICE|FILE|URL, e.g. cam0=0 or cam1=rtsp://host/1")
    target = target.strip()
    return name.strip(), int(target) if target.isdigit() else target


class CaptureSource:
    """One OpenCV ``VideoCapture`` per camera, each read on a thread of its own.

    A frame's number is its capture's own count from 0 and its timestamp the
    time it was read (frames of several captures are grouped by time:
    ``--group-by time``).  ``kind`` "silhouette": a grey level above 127 is the
    hand; "rgb": colour frames, segmented by the tracker's skin segmenter.
    ``realtime``: a file is read at its own frame rate, as a camera would deliver it."""

    def __init__(self, captures: dict[str, int | str], kind: str = "rgb", realtime: bool = True,
                 max_queue: int = 64):
        if kind not in ("rgb", "silhouette"):
            raise ValueError(f"capture kind: expected rgb or silhouette, got {kind!r}")
        self.captures = dict(captures)
        self.cameras = tuple(self.captures)
        self.kind = kind
        self.realtime = realtime
        self._queue: queue.Queue = queue.Queue(max_queue)
        self._threads: list[threading.Thread] = []
        self._alive = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.read_counts = dict.fromkeys(self.cameras, 0)
        self.overflow = 0

    def start(self) -> None:
        import cv2

        caps = {}
        try:
            for name, target in self.captures.items():
                cap = cv2.VideoCapture(target)
                if not cap.isOpened():
                    raise ValueError(f"camera {name}: OpenCV cannot open {target!r}")
                caps[name] = cap
        except BaseException:
            for cap in caps.values():
                cap.release()
            raise
        self._alive = len(caps)
        for name, cap in caps.items():
            t = threading.Thread(target=self._run, args=(name, cap), name=f"phalanx-capture-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def _run(self, name: str, cap) -> None:
        import cv2

        try:
            fps = cap.get(cv2.CAP_PROP_FPS) if self.realtime else 0.0
            is_file = isinstance(self.captures[name], str) and Path(self.captures[name]).exists()
            period = 1.0 / fps if is_file and fps and fps > 0 else 0.0
            t0 = time.monotonic()
            n = 0
            while not self._stop.is_set():
                if period:
                    wait = t0 + n * period - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                ok, image = cap.read()
                if not ok:
                    break
                t = time.time()
                if self.kind == "silhouette":
                    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                    image = grey > 127
                try:
                    self._queue.put_nowait(CameraFrame(name, n, t, image, time.perf_counter()))
                except queue.Full:
                    self.overflow += 1  # the tracker's reader is behind: the oldest waits, this one goes
                self.read_counts[name] += 1
                n += 1
        finally:
            cap.release()
            with self._lock:
                self._alive -= 1

    def read(self, timeout_s: float) -> CameraFrame | None:
        try:
            return self._queue.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    @property
    def finished(self) -> bool:
        with self._lock:
            return bool(self._threads) and self._alive == 0 and self._queue.empty()

    def stats(self) -> dict:
        return {"read": dict(self.read_counts), "overflow": self.overflow}

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(5.0)


# --- ZeroMQ -------------------------------------------------------------------------

class ZmqSource:
    """A SUB socket connected to every address in ``addresses`` (publishers of
    docs/live.md's camera-frame messages, e.g. ``phalanx replay``).

    A message that is not one of docs/live.md's, or names a camera not in
    ``cameras``, or has an image of another size than ``sizes[camera]`` ((W, H)),
    is counted (``bad``) and ignored, as is a colour frame without
    ``colour_ok`` (no segmenter); the first few are logged.  The source is
    finished once every camera has sent its end message."""

    def __init__(self, addresses: list[str], cameras: list[str], sizes: dict[str, tuple[int, int]] | None = None,
                 log=print, hwm: int = 1000, colour_ok: bool = False):
        import zmq

        self.addresses = list(addresses)
        self.cameras = tuple(cameras)
        self.sizes = dict(sizes or {})
        self.log = log
        self.colour_ok = colour_ok  # colour frames are segmented here (a segmenter is given)
        self._ctx = zmq.Context.instance()
        self._sock = None
        self._hwm = hwm
        self.bad = 0
        self.received = dict.fromkeys(self.cameras, 0)
        self.ends: dict[str, dict] = {}

    def start(self) -> None:
        import zmq

        sock = self._ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, self._hwm)
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        try:
            for a in self.addresses:
                sock.connect(a)
        except zmq.ZMQError as e:
            sock.close()
            raise ValueError(f"--source {a}: {e}") from None
        self._sock = sock

    def _bad(self, why: str) -> None:
        self.bad += 1
        if self.bad <= 5:
            self.log(f"[live] ignored a bad message ({self.bad}): {why}")
        elif self.bad == 6:
            self.log("[live] ignoring further bad messages; the count is in the summary")

    def read(self, timeout_s: float) -> CameraFrame | None:
        import zmq

        end = time.perf_counter() + max(timeout_s, 0.0)
        while True:
            left = end - time.perf_counter()
            if not self._sock.poll(max(0, int(left * 1e3))):
                return None
            parts = self._sock.recv_multipart(zmq.NOBLOCK, copy=True)
            try:
                obj = decode_message(parts)
                camera = obj.get("camera")
                if camera not in self.cameras:
                    raise MessageError(f"{obj['type']} message: camera {camera!r:.40} is not one of "
                                       f"{list(self.cameras)}")
                if obj["type"] == END:
                    self.ends[camera] = {"sent": obj["sent"], "dropped": obj["dropped"]}
                elif obj["type"] == "frame":
                    size = self.sizes.get(camera)
                    shape = obj["image"].shape
                    if size is not None and (shape[1], shape[0]) != tuple(size):
                        raise MessageError(f"frame message of camera {camera!r}: image {shape[1]}x{shape[0]}, "
                                           f"the calibration's {size[0]}x{size[1]}")
                    if len(shape) == 3 and not self.colour_ok:
                        raise MessageError(f"frame message of camera {camera!r}: a colour frame, and no "
                                           f"--segmenter was given to segment it")
                    self.ends.pop(camera, None)  # a publisher back after its end
                    self.received[camera] += 1
                    return frame_of(obj)
                else:
                    raise MessageError(f"message: type {obj['type']!r} is not a camera's")
            except MessageError as e:
                self._bad(str(e))
            if time.perf_counter() >= end:
                return None

    @property
    def finished(self) -> bool:
        return set(self.ends) >= set(self.cameras)

    def stats(self) -> dict:
        return {"received": dict(self.received), "bad": self.bad, "ends": dict(self.ends)}

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None
