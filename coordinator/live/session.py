"""``phalanx live``: track from a live source and publish each pose as it is computed.

Two threads.  The receiver reads camera-frames from the source and groups them
(``Grouper``: by frame number, or by capture time within a tolerance); a group
is handed on once every camera is in it, once a later group is complete, or
once it has waited ``wait_s`` for its missing cameras.  Handed-on groups go to
a two-place ``LatestSlot``: when the tracker is behind, a newer group replaces
the oldest waiting one, which is counted as dropped, so nothing queues without bound.
The tracker (this thread) steps the filter on each group with the cameras it
has (``FrameTracker``, shared with ``run_track``), publishes the pose on a PUB
socket (docs/live.md) and appends it to a tracks file that is valid after any
interruption (``TracksWriter``).
"""
from __future__ import annotations

import collections
import signal
import threading
import time
from contextlib import ExitStack, closing, contextmanager
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from common.pose import DOF_NAMES, KEYPOINT_NAMES
from coordinator.live.messages import END, POSE, CameraFrame, encode_pose

GROUP_BY = ("frame", "time")


@dataclass
class FrameGroup:
    """The camera-frames of one frame (or one instant, ``--group-by time``)."""

    frame: int
    frames: dict[str, CameraFrame]
    t_first: float  # perf_counter when its first camera-frame arrived
    t_ref: float  # capture time of its first camera-frame (epoch seconds)

    @property
    def t_capture(self) -> float:
        return min(cf.t_capture for cf in self.frames.values())


class Grouper:
    """Camera-frames into frame groups, handed on in frame order.

    ``by`` "frame": a group is one frame number; frame numbers are taken to count
    up by one, so a frame no camera sent is a gap (every camera missing).  "time":
    a camera-frame joins the open group without that camera whose first capture
    time is within ``tolerance_s`` of its own; groups are numbered 0, 1, ... in
    the order they open.  A camera-frame for a group already handed on is late
    and ignored.  At most ``max_open`` groups wait at once (the oldest goes on)."""

    def __init__(self, cameras: tuple[str, ...], by: str = "frame", tolerance_s: float = 0.010,
                 wait_s: float = 0.1, max_open: int = 64):
        if by not in GROUP_BY:
            raise ValueError(f"group_by: expected one of {GROUP_BY}, got {by!r}")
        if wait_s <= 0:
            raise ValueError(f"wait: expected a positive number of seconds, got {wait_s}")
        self.cameras = tuple(cameras)
        self.by, self.tolerance_s, self.wait_s, self.max_open = by, tolerance_s, wait_s, max_open
        self.open: dict[int, FrameGroup] = {}
        self.last: int | None = None  # the key of the last group handed on
        self._counter = 0
        self._last_t_ref = 0.0
        self.groups = 0
        self.incomplete = 0
        self.gaps = 0  # frames no camera sent
        self.late = 0
        self.duplicates = 0
        self.missing = dict.fromkeys(self.cameras, 0)  # camera-frames missing from groups and gaps

    def _key(self, cf: CameraFrame) -> int | None:
        if self.by == "frame":
            return cf.frame
        for key, g in self.open.items():
            if cf.camera not in g.frames and abs(cf.t_capture - g.t_ref) <= self.tolerance_s:
                return key
        if self.last is not None and cf.t_capture < self._last_t_ref - self.tolerance_s:
            return None  # before the last group handed on
        key = self._counter
        self._counter += 1
        return key

    def add(self, cf: CameraFrame, now: float) -> list[FrameGroup]:
        """Take ``cf``; the groups now ready, in order."""
        key = self._key(cf)
        if key is None or (self.last is not None and key <= self.last):
            self.late += 1
            return []
        g = self.open.get(key)
        if g is None:
            g = self.open[key] = FrameGroup(key, {}, now, cf.t_capture)
        if cf.camera in g.frames:
            self.duplicates += 1
            return []
        g.frames[cf.camera] = cf
        out = []
        if len(g.frames) == len(self.cameras):
            out = self._hand_on(key)
        if len(self.open) > self.max_open:
            out += self._hand_on(min(self.open))
        return out

    def due(self, now: float) -> list[FrameGroup]:
        """The groups whose wait for their missing cameras is over, with every earlier one."""
        late = [k for k, g in self.open.items() if now - g.t_first >= self.wait_s]
        return self._hand_on(max(late)) if late else []

    def flush(self) -> list[FrameGroup]:
        return self._hand_on(max(self.open)) if self.open else []

    def _hand_on(self, upto: int) -> list[FrameGroup]:
        out = []
        for key in sorted(k for k in self.open if k <= upto):
            g = self.open.pop(key)
            if self.by == "frame" and self.last is not None and key - self.last > 1:
                gap = key - self.last - 1
                self.gaps += gap
                for c in self.cameras:
                    self.missing[c] += gap
            for c in self.cameras:
                if c not in g.frames:
                    self.missing[c] += 1
            self.incomplete += len(g.frames) < len(self.cameras)
            self.groups += 1
            self.last = key
            self._last_t_ref = g.t_ref
            out.append(g)
        return out


class LatestSlot:
    """A bounded queue that keeps the newest: ``put`` on a full one drops the
    oldest waiting item (counted in ``dropped``).  Two places, so that a frame
    handed on together with the later one that ended its wait is not dropped
    while the tracker is idle."""

    def __init__(self, capacity: int = 2):
        if capacity < 1:
            raise ValueError(f"capacity: expected at least 1, got {capacity}")
        self._cond = threading.Condition()
        self._items: collections.deque = collections.deque()
        self.capacity = capacity
        self._closed = False
        self.dropped = 0

    def put(self, item) -> None:
        with self._cond:
            if len(self._items) >= self.capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()

    def take(self, timeout_s: float):
        """The oldest waiting item, or None after ``timeout_s`` or once closed and empty."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout_s)
            return self._items.popleft() if self._items else None

    @property
    def done(self) -> bool:
        with self._cond:
            return self._closed and not self._items

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


@dataclass
class LiveOptions:
    publish: str  # bind address of the poses' PUB socket
    out: str | None = None  # tracks file
    group_by: str = "frame"
    tolerance_s: float = 0.010
    wait_s: float = 0.1  # how long a group waits for a missing camera
    max_frames: int | None = None
    idle_s: float | None = None  # stop after this long without a camera-frame (None: never)
    wait_subscribers: int = 0  # pose subscribers to wait for before tracking
    wait_subscribers_s: float = 30.0

    def __post_init__(self) -> None:
        if self.group_by not in GROUP_BY:
            raise ValueError(f"group_by: expected one of {GROUP_BY}, got {self.group_by!r}")
        if not self.wait_s > 0:
            raise ValueError(f"wait: expected a positive number of seconds, got {self.wait_s}")


@dataclass
class LiveSummary:
    processed: int = 0
    incomplete: int = 0  # processed with a camera missing
    dropped: int = 0  # frame groups replaced while the tracker was behind
    seconds: float = 0.0
    latencies: list[float] = field(default_factory=list)
    missing: dict = field(default_factory=dict)  # camera -> camera-frames missing
    gaps: int = 0
    late: int = 0
    bad: int = 0
    publishers: dict = field(default_factory=dict)  # camera -> {"sent", "dropped"} from end messages
    interrupted: bool = False
    out: str | None = None
    # the self-checks of colour frames (TrackSettings.segment_check): per camera the
    # frames judged implausible, the frame of its first warning, the first frame
    # without it once dropped; where they ended the run, if they did: the camera,
    # its last frame, and its implausible frames of the window
    implausible: dict = field(default_factory=dict)
    warned: dict = field(default_factory=dict)
    cameras_dropped: dict = field(default_factory=dict)
    segmentation_stopped: dict | None = None
    # camera-frames the segmenter adapted on (--adapt-segmenter), of those offered
    adapted: int = 0
    adaptable: int = 0

    def latency_ms(self, q: float) -> float:
        return float(np.percentile(self.latencies, q) * 1e3) if self.latencies else float("nan")

    def counts(self) -> dict:
        return {"frames_processed": self.processed, "frames_incomplete": self.incomplete,
                "groups_dropped": self.dropped, "missing_camera_frames": dict(self.missing),
                "frames_never_received": self.gaps, "late_camera_frames": self.late, "bad_messages": self.bad,
                "publishers": dict(self.publishers), "interrupted": self.interrupted,
                "segmentation": {"implausible_frames": dict(self.implausible), "warned": dict(self.warned),
                                 "cameras_dropped": dict(self.cameras_dropped),
                                 "stopped": self.segmentation_stopped, "adapted": self.adapted,
                                 "adaptable": self.adaptable}}

    def line(self) -> str:
        rate = self.processed / self.seconds if self.seconds > 0 else float("nan")
        missing = sum(self.missing.values())
        pub = ""
        if self.publishers:
            pub = (f"; the publishers sent {sum(p['sent'] for p in self.publishers.values())} and dropped "
                   f"{sum(p['dropped'] for p in self.publishers.values())} camera-frames")
        return (f"live: processed {self.processed} frames ({self.incomplete} with a camera missing) in "
                f"{self.seconds:.1f} s ({rate:.1f} frames/s; latency p50 {self.latency_ms(50):.1f} ms, "
                f"p99 {self.latency_ms(99):.1f} ms); dropped {self.dropped} frames while behind; "
                f"{missing} camera-frames missing {dict(self.missing)}, {self.gaps} frames never received, "
                f"{self.late} late, {self.bad} bad messages{pub}{self._segmentation()}"
                f"{'; interrupted' if self.interrupted else ''}" + (f" -> {self.out}" if self.out else ""))


    def _segmentation(self) -> str:
        out = f"; segmenter adapted on {self.adapted} of {self.adaptable} camera-frames" if self.adaptable else ""
        if not (self.warned or self.cameras_dropped or self.segmentation_stopped):
            return out
        out += f"; implausible segmentation {dict((c, n) for c, n in self.implausible.items() if n)} frames"
        if self.cameras_dropped:
            out += ", dropped " + ", ".join(f"camera {c} from frame {f}" for c, f in self.cameras_dropped.items())
        if self.segmentation_stopped:
            out += f", stopped at camera {self.segmentation_stopped['camera']}"
        return out


def bind_publisher(address: str, queue: int = 10000):
    """An XPUB socket bound to ``address`` (a ValueError naming ``--publish`` if it
    cannot be), queueing up to ``queue`` messages a subscriber, its last ones
    delivered within 2 s of its close."""
    import zmq

    sock = zmq.Context.instance().socket(zmq.XPUB)
    sock.setsockopt(zmq.LINGER, 2000)
    sock.setsockopt(zmq.SNDHWM, queue)
    try:
        sock.bind(address)
    except zmq.ZMQError as e:
        sock.close(0)
        raise ValueError(f"--publish {address}: {e}") from None
    return sock


def wait_for_subscribers(sock, n: int, timeout_s: float, address: str) -> None:
    """Block until ``n`` subscriptions reached the XPUB ``sock`` (ValueError after ``timeout_s``)."""
    seen = 0
    end = time.monotonic() + timeout_s
    while seen < n:
        left = end - time.monotonic()
        if left <= 0 or not sock.poll(int(left * 1e3)):
            raise ValueError(f"{address}: {seen} of {n} subscribers connected within {timeout_s:g} s")
        msg = sock.recv()
        seen += msg[:1] == b"\x01"


def drain_subscriptions(sock) -> None:
    import zmq

    while sock.poll(0):
        sock.recv(zmq.NOBLOCK)


def pose_message(g: FrameGroup, t, tracker, cameras: list[str], summary: LiveSummary,
                 keypoints: np.ndarray) -> dict:
    used = [c for c, u in zip(cameras, t.used) if u]
    now = time.time()
    return {
        "type": POSE, "frame": int(g.frame), "t_capture": float(g.t_capture), "t_publish": now,
        "latency_s": time.perf_counter() - g.t_first, "age_s": now - g.t_capture,
        "dof_names": list(DOF_NAMES), "pose": [float(x) for x in t.result.estimate],
        "keypoint_names": list(KEYPOINT_NAMES), "keypoints": keypoints.tolist(),
        "ess": float(t.result.ess),
        "chamfer": {c: (float(d) if u else None) for c, d, u in zip(cameras, t.d_est, t.used)},
        "cameras_used": used, "cameras_missing": [c for c in cameras if c not in g.frames],
        "frames_processed": summary.processed + 1, "groups_dropped": summary.dropped,
        "cameras_dropped": sorted(summary.cameras_dropped, key=cameras.index),
    }


def open_source(specs: list[str], settings, calibration: str | None = None, fps: float | None = None,
                video_kind: str = "rgb", log: Callable[[str], None] = print):
    """The FrameSource of ``--source`` values and its rig: (source, cameras, hand
    shape, initial pose).  A sequence directory brings its calibration, hand and
    initial pose (``settings.init`` as `phalanx track` reads it); ZeroMQ addresses
    and ``CAMERA=DEVICE|FILE|URL`` captures need ``calibration`` and ``--init FILE``."""
    from pathlib import Path

    from common.camera import load_calibration, select_cameras
    from common.hand import HandShape
    from common.sequence import Sequence

    from coordinator.live.sources import CaptureSource, SequenceSource, ZmqSource, is_zmq_address, parse_capture
    from coordinator.track import initial_pose, load_hand, load_pose_file

    if not specs:
        raise ValueError("--source: give a sequence directory, ZeroMQ addresses or CAMERA=DEVICE captures")
    dirs = [s for s in specs if Path(s).is_dir()]
    if dirs:
        if len(specs) > 1:
            raise ValueError(f"--source {dirs[0]}: a sequence directory is the only source of its run")
        seq = Sequence.open(dirs[0])
        cameras = select_cameras(load_calibration(calibration or seq.calibration_path),
                                 settings.cameras or list(seq.info.cameras))
        shape = load_hand(Path(dirs[0]), settings.hand)
        pose0 = initial_pose(seq, int(seq.frames[0]), settings.init, shape, cameras, log)
        return SequenceSource(dirs[0], [c.name for c in cameras], fps), cameras, shape, pose0
    if calibration is None:
        raise ValueError("--calibration FILE: a live source other than a sequence directory needs the rig's "
                         "calibration.toml")
    if settings.init in ("auto", "truth", "keypoints"):
        raise ValueError(f"--init {settings.init}: a live source other than a sequence directory needs --init FILE "
                         f"(27 pose values, .npy/.json/.txt)")
    everything = load_calibration(calibration)
    shape = HandShape.load(settings.hand) if settings.hand else HandShape.default()
    pose0 = load_pose_file(settings.init)
    addresses = [s for s in specs if is_zmq_address(s)]
    if addresses:
        if len(addresses) != len(specs):
            other = next(s for s in specs if not is_zmq_address(s))
            raise ValueError(f"--source {other}: ZeroMQ addresses and other sources do not mix")
        cameras = select_cameras(everything, settings.cameras or [c.name for c in everything])
        source = ZmqSource(addresses, [c.name for c in cameras], {c.name: tuple(c.size) for c in cameras}, log,
                           colour_ok=bool(settings.segmenter))
        return source, cameras, shape, pose0
    captures = dict(parse_capture(s) for s in specs)
    select_cameras(everything, list(captures))  # every capture names a camera of the calibration
    cameras = select_cameras(everything, settings.cameras or [c.name for c in everything if c.name in captures])
    lacking = [c.name for c in cameras if c.name not in captures]
    if lacking:
        raise ValueError(f"--cameras: no --source {lacking[0]}=DEVICE|FILE|URL for camera {lacking[0]}")
    return CaptureSource({c.name: captures[c.name] for c in cameras}, video_kind), cameras, shape, pose0


@contextmanager
def stop_on_signals(halt: threading.Event):
    """SIGINT and SIGTERM set ``halt``: the frame being tracked is finished,
    published and recorded, then the session stops; a second signal raises
    KeyboardInterrupt at once.  Off the main thread, signals are left as they are."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(_signum, _frame):
        if halt.is_set():
            raise KeyboardInterrupt
        halt.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def run_live(source, cameras, shape, pose0: np.ndarray, settings, options: LiveOptions, evaluator=None,
             log: Callable[[str], None] = print) -> LiveSummary:
    """Track the camera-frames of ``source`` (a FrameSource) on the rig ``cameras``
    from ``pose0`` with ``settings`` (TrackSettings), publishing every pose."""
    from common.camera import rig_image_size
    from common.segmentation import SegmentationImplausible, SegmentCheck, SkinSegmenter, projected_fractions
    from common.tracks import TracksWriter

    from coordinator.track import (FrameTracker, local_evaluator, make_filter, recorded_settings,
                                   tracking_dynamics, working_volume)

    names = [c.name for c in cameras]
    width, height = rig_image_size(cameras)
    segmenter = SkinSegmenter.load(settings.segmenter) if settings.segmenter else None
    summary = LiveSummary(missing=dict.fromkeys(names, 0), out=options.out)
    # colour frames are checked as `phalanx track` checks them (--segment-check)
    checker = SegmentCheck(names, settings.segment_check, log, settings.segmenter) \
        if segmenter is not None and settings.segment_check else None
    adapter = None
    if settings.adapt_segmenter is not None and segmenter is None:
        raise ValueError("--adapt-segmenter: adapts the skin histograms of --segmenter FILE; none is given")
    if segmenter is not None:
        segmenter.prepare(names, checker is not None)  # its tables before any frame is due
        if settings.adapt_segmenter is not None:
            from coordinator.track import SegmenterAdapter

            adapter = SegmenterAdapter(segmenter, settings.adapt_segmenter, shape, cameras)
    if checker is not None:
        summary.implausible = checker.implausible
        summary.warned, summary.cameras_dropped = checker.warned, checker.dropped
    rng = np.random.default_rng(settings.seed)
    with ExitStack() as stack:
        if evaluator is None:
            evaluator = local_evaluator(settings, shape, cameras)
            if hasattr(evaluator, "close"):
                stack.callback(evaluator.close)
        pf = make_filter(settings, tracking_dynamics(settings, working_volume(pose0), shape), evaluator, rng, pose0)
        stack.enter_context(closing(pf))
        tracker = FrameTracker(pf, evaluator, settings, shape, cameras, pose0)
        # the kernels' first launches before any frame is due
        evaluator.set_frame(-1, np.zeros((len(cameras), height, width), dtype=bool))
        evaluator.evaluate(np.tile(pose0, (settings.particles, 1)).astype(np.float32))
        pub = bind_publisher(options.publish)
        stack.callback(pub.close)
        if options.wait_subscribers:
            log(f"[live] waiting for {options.wait_subscribers} subscriber(s) on {options.publish}")
            wait_for_subscribers(pub, options.wait_subscribers, options.wait_subscribers_s, options.publish)
        writer = None
        if options.out:
            from coordinator.live.sources import SequenceSource

            # a sequence folder played live is named as `phalanx track` names it; cameras
            # and network sources have no folder to name
            identity = source.seq.identity() if isinstance(source, SequenceSource) else None
            writer = stack.enter_context(TracksWriter(options.out, recorded_settings(settings, evaluator),
                                                      settings.seed, names, sequence=identity))
        grouper = Grouper(tuple(names), options.group_by, options.tolerance_s, options.wait_s)
        slot = LatestSlot()
        stop = threading.Event()
        halt = threading.Event()  # Ctrl-C, SIGTERM
        stack.enter_context(stop_on_signals(halt))
        failure: list[BaseException] = []

        def receive() -> None:
            last_arrival = time.perf_counter()
            try:
                while not stop.is_set():
                    cf = source.read(0.01)
                    now = time.perf_counter()
                    ready = []
                    if cf is not None:
                        last_arrival = now
                        ready = grouper.add(cf, now)
                    ready += grouper.due(now)
                    for g in ready:
                        slot.put(g)
                    if cf is None and (source.finished or
                                       (options.idle_s is not None and now - last_arrival > options.idle_s)):
                        for g in grouper.flush():
                            slot.put(g)
                        break
            except BaseException as e:  # surfaces on the tracking thread
                failure.append(e)
            finally:
                slot.close()

        source.start()
        stack.callback(source.close)
        receiver = threading.Thread(target=receive, name="phalanx-live-receive", daemon=True)
        log(f"[live] tracking {len(names)} cameras {names}; poses on {options.publish}")
        t0 = None
        clean = False
        try:
            receiver.start()
            while not slot.done and not halt.is_set():
                g = slot.take(0.2)
                if g is None:
                    continue
                if t0 is None:
                    t0 = time.perf_counter()
                images = np.zeros((len(names), height, width), dtype=bool)
                mask = np.zeros(len(names), dtype=bool)
                checks = []
                colour = np.zeros((len(names), height, width, 3), dtype=np.uint8) if adapter is not None else None
                coloured = np.zeros(len(names), dtype=bool)
                for i, c in enumerate(names):
                    cf = g.frames.get(c)
                    if cf is None:
                        continue
                    if cf.image.shape[:2] != (height, width):
                        raise ValueError(f"camera {c}: frames of {cf.image.shape[1]}x{cf.image.shape[0]}, the "
                                         f"calibration's {width}x{height}")
                    if cf.colour:
                        if segmenter is None:
                            raise ValueError(f"camera {c} sends colour frames: give --segmenter FILE")
                        images[i] = segmenter.predict(c, cf.image)
                        coloured[i] = True
                        if colour is not None:
                            colour[i] = cf.image
                        if checker is not None:
                            checks.append(segmenter.check(c, cf.image, images[i], g.frame))
                    else:
                        images[i] = cf.silhouette()
                    mask[i] = True
                if checks:
                    # the masks' sizes against the hand model's at the last estimate; warns,
                    # drops a camera or ends the run (SegmentationImplausible) as `track` does
                    projected = projected_fractions(tracker.last, shape, cameras)
                    checks = [replace(chk, projected=float(projected[names.index(chk.camera)]))
                              for chk in checks]
                    try:
                        mask &= checker.observe(checks)
                    except SegmentationImplausible as e:
                        summary.segmentation_stopped = {"camera": e.camera, "frame": e.frame,
                                                        "implausible": e.implausible, "window": e.window}
                        raise
                elif checker is not None:
                    mask &= checker.active
                t = tracker.step(g.frame, images, mask)
                if adapter is not None and coloured.any():
                    plausible = None
                    if checks:
                        judged = {chk.camera: chk.plausible for chk in checks}
                        plausible = [judged.get(c, True) for c in names]
                    adapter.update(t, colour, plausible, coloured)
                kp = tracker.keypoints(t)
                summary.dropped = slot.dropped
                msg = pose_message(g, t, tracker, names, summary, kp)
                pub.send(encode_pose(msg))
                summary.latencies.append(msg["latency_s"])
                summary.processed += 1
                summary.incomplete += not mask.all()
                if writer is not None:
                    writer.append(int(g.frame), t.result.estimate, kp, t.chamfer, float(t.result.ess), t.used)
                drain_subscriptions(pub)
                if options.max_frames and summary.processed >= options.max_frames:
                    break
            if failure:
                raise failure[0]
            summary.interrupted = halt.is_set()
            clean = not summary.interrupted
        except KeyboardInterrupt:
            summary.interrupted = True
        finally:
            stop.set()
            if receiver.is_alive():
                receiver.join(5.0)
            summary.seconds = time.perf_counter() - t0 if t0 is not None else 0.0
            summary.dropped = slot.dropped
            summary.missing = dict(grouper.missing)
            summary.gaps, summary.late = grouper.gaps, grouper.late
            stats = source.stats()
            summary.bad = int(stats.get("bad", 0))
            summary.publishers = dict(stats.get("ends", {}))
            if adapter is not None:
                summary.adapted, summary.adaptable = adapter.adapted, adapter.offered
                if settings.adapted_out and (clean or summary.interrupted):
                    segmenter.save(settings.adapted_out)
                    log(f"adapted segmenter ({adapter.adapted} of {adapter.offered} camera-frames) -> "
                        f"{settings.adapted_out}")
            pub.send(encode_pose({"type": END, **summary.counts()}))
            if writer is not None:
                writer.close(complete=clean)
    return summary
