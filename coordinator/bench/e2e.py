"""End-to-end tracking speed: ``run_track`` frames per second, and where an iteration goes.

``TimedEvaluator`` wraps any ``Evaluator`` and times its calls.  The breakdown
is pluggable: an evaluator that offers ``phase_seconds() -> dict[str, float]``
(cumulative wall seconds inside ``evaluate`` by phase) gets those phases listed
as parts of ``evaluate``; whatever they leave is "call overhead".
``LocalEvaluator`` reports "kernel"; ``RemoteEvaluator`` reports the slowest
worker's own evaluation per call and names the rest (``overhead_label``)
"transport, coordination and waiting".

The filter's own arithmetic (propagate + weights + resample, and the
estimate) runs inside ``ParticleFilter.step``, out of reach of a wrapper; the
filter times it on the tracking thread in the same run
(``TrackSummary.filter_seconds``).
"""
from __future__ import annotations

import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np


class TimedEvaluator:
    """Times ``set_frame`` and ``evaluate`` of ``inner``; filter batches (``particles``
    poses) apart from the tracker's single-pose evaluation of each estimate."""

    def __init__(self, inner: Any, particles: int) -> None:
        self.inner = inner
        self.particles = int(particles)
        self.set_frame_seconds = 0.0
        self.evaluate_seconds = 0.0
        self.evaluate_calls = 0
        self.other_seconds = 0.0
        self.other_calls = 0
        self._phases_at_start = self._phases()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _phases(self) -> dict[str, float]:
        get = getattr(self.inner, "phase_seconds", None)
        return dict(get()) if callable(get) else {}

    def set_frame(self, frame: int, silhouettes: Any) -> None:
        t0 = time.perf_counter()
        self.inner.set_frame(frame, silhouettes)
        self.set_frame_seconds += time.perf_counter() - t0

    def evaluate(self, poses: np.ndarray) -> np.ndarray:
        before = self._phases() if len(poses) != self.particles else None
        t0 = time.perf_counter()
        out = self.inner.evaluate(poses)
        dt = time.perf_counter() - t0
        if before is None:
            self.evaluate_seconds += dt
            self.evaluate_calls += 1
        else:
            self.other_seconds += dt
            self.other_calls += 1
            # keep the estimate's phases out of the filter batches' breakdown
            for k, v in self._phases().items():
                self._phases_at_start[k] = self._phases_at_start.get(k, 0.0) + v - before.get(k, 0.0)
        return out

    def phase_totals(self) -> dict[str, float]:
        """Phase seconds spent in the filter batches since this wrapper was made."""
        start = self._phases_at_start
        return {k: v - start.get(k, 0.0) for k, v in self._phases().items()}


@dataclass
class EndToEndResult:
    frames: int
    seconds: float
    comparisons: int
    iterations: int
    cameras: int
    particles: int
    repeat: int
    size: int
    device: str
    workers: int
    # milliseconds per filter iteration, in print order; nested phases are "evaluate/<phase>"
    breakdown_ms: dict[str, float] = field(default_factory=dict)
    command: str = ""
    # the coordinator's spin window while results were due (through workers; "auto" resolved)
    spin_ms: float | None = None
    # per-frame latency after the first frame, ms (TrackSummary.latencies: the
    # tracker taking a frame's silhouettes -> its pose in the tracks file)
    latency_p50_ms: float = float("nan")
    latency_p99_ms: float = float("nan")

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds

    def to_dict(self) -> dict:
        d = asdict(self)
        d["frames_per_second"] = self.frames_per_second
        d["comparisons_per_second"] = self.comparisons / self.seconds
        return d


def make_sequence(root: Path, size: int, cameras: int, frames: int, seed: int = 0) -> Path:
    from coordinator.synthesis.synth import SynthSettings, synthesize

    out = root / f"bench_{size}px_{cameras}cam"
    synthesize(out, SynthSettings(variant="rps", num_cameras=cameras, image_size=size, frames=frames,
                                  seed=seed, name="bench"), progress=False)
    return out


def breakdown(timed: TimedEvaluator, total_seconds: float, frames: int, iterations: int,
              filter_seconds: float) -> dict[str, float]:
    """Milliseconds per iteration: evaluate (and its phases), filter step, set_frame
    and the estimate's evaluation (per frame, spread over its iterations), rest."""
    per = 1000.0 / max(iterations, 1)
    rows: dict[str, float] = {"evaluate": timed.evaluate_seconds * per}
    phases = timed.phase_totals()
    for name, seconds in phases.items():
        rows[f"evaluate/{name}"] = seconds * per
    if phases:
        label = getattr(timed.inner, "overhead_label", "call overhead")
        rows[f"evaluate/{label}"] = (timed.evaluate_seconds - sum(phases.values())) * per
    rows["filter step (propagate + weights + resample + estimate)"] = filter_seconds * per
    rows["set_frame (once a frame, spread over its iterations)"] = timed.set_frame_seconds * per
    rows["estimate's own evaluation (once a frame, spread)"] = timed.other_seconds * per
    accounted = timed.evaluate_seconds + filter_seconds + timed.set_frame_seconds + timed.other_seconds
    rows["rest: silhouette I/O, tracks file, FK of the estimate"] = (total_seconds - accounted) * per
    rows["total"] = total_seconds * per
    return rows


def run_end_to_end(*, size: int, cameras: int, particles: int, repeat: int, frames: int,
                   device: str = "cpu", workers: int = 0, seq: str | None = None, seed: int = 0,
                   spin_s: float | None = None, command: str = "", trace_dir: str | None = None,
                   kernel: dict | None = None, log: Callable[[str], None] = print) -> EndToEndResult:
    """Track ``frames`` frames of a synthetic rock-paper-scissors sequence (or ``seq``);
    ``trace_dir``: the coordinator and its ``workers`` write their per-request marks
    there (common/trace.py); ``kernel``: KernelConfig fields of the evaluator or
    of every worker (``--kernel``)."""
    from coordinator.track import TrackSettings, run_track

    # the seed's filter alone (refine 0): an iteration is Algorithm 3's, which the targets are stated for
    settings = TrackSettings(model="constrained", particles=particles, repeat=repeat, init="truth",
                             device=device, max_frames=frames, seed=seed, kernel=dict(kernel or {}), refine=0)
    with tempfile.TemporaryDirectory(prefix="phalanx-bench-") as tmp:
        root = Path(tmp)
        seq_dir = Path(seq) if seq else make_sequence(root, size, cameras, frames, seed)
        evaluator, cleanup = _evaluator(seq_dir, settings, workers, spin_s, log, trace_dir)
        try:
            _warm_up(evaluator, seq_dir, particles, log)
            timed = TimedEvaluator(evaluator, particles)
            quiet = lambda _msg: None  # noqa: E731 - run_track's per-run chatter is not the benchmark's
            summary = run_track(seq_dir, root / "tracks.npz", settings, evaluator=timed, progress=False,
                                log=quiet)
            spin = getattr(evaluator, "spin_s", None)
        finally:
            cleanup()
        num_cameras = evaluator.num_cameras
    iterations = summary.frames * repeat
    rows = breakdown(timed, summary.seconds, summary.frames, iterations, summary.filter_seconds)
    return EndToEndResult(summary.frames, summary.seconds, summary.comparisons, iterations, num_cameras,
                          particles, repeat, size, device, workers, rows, command,
                          None if spin is None else spin * 1e3, summary.latency_ms(50), summary.latency_ms(99))


def _warm_up(evaluator, seq_dir: Path, particles: int, log: Callable[[str], None]) -> None:
    """One filter batch and one estimate on the first frame, untimed: a fresh
    machine compiles the kernels (seconds to a minute) and captures the graphs
    on its first evaluations, which are not the tracker's speed."""
    from common.segmentation import load_silhouettes
    from common.sequence import Sequence

    with Sequence.open(seq_dir) as seq:
        frame = int(seq.frames[0])
        truth = seq.truth()
        sils = load_silhouettes(seq, frame, list(seq.info.cameras), None)
    pose = (truth.poses[0] if truth is not None else np.zeros(27)).astype(np.float32)
    t0 = time.perf_counter()
    evaluator.set_frame(frame, sils)
    evaluator.evaluate(np.tile(pose, (particles, 1)))
    evaluator.evaluate(pose[None])
    log(f"warmed up (compiles, graph captures) in {time.perf_counter() - t0:.1f} s, untimed")


def _evaluator(seq_dir: Path, settings, workers: int, spin_s: float | None, log: Callable[[str], None],
               trace_dir: str | None = None):
    """The in-process evaluator, or ``workers`` local worker processes behind a
    RemoteEvaluator (both sides spinning ``spin_s``, None: their "auto"); returns
    it with its cleanup."""
    from common.camera import load_calibration, select_cameras
    from common.render import ChamferSettings
    from common.sequence import Sequence

    from coordinator.track import load_hand

    with Sequence.open(seq_dir) as seq:
        cameras = select_cameras(load_calibration(seq.calibration_path), list(seq.info.cameras))
    shape = load_hand(seq_dir, None)
    chamfer = ChamferSettings(metric=settings.metric)
    if workers == 0:
        from worker.evaluators import LocalEvaluator

        ev = LocalEvaluator(shape, cameras, chamfer, device=settings.device, kernel=settings.kernel)
        return ev, ev.close
    from contextlib import ExitStack

    from coordinator.service.launch import LocalWorkers
    from coordinator.service.remote import RemoteEvaluator, RemoteSettings

    stack = ExitStack()
    try:
        ev = stack.enter_context(RemoteEvaluator("tcp://127.0.0.1:*", shape, cameras, chamfer,
                                                 RemoteSettings(spin_s=spin_s, trace_dir=trace_dir), None, log))
        local = ev.endpoint.replace("0.0.0.0", "127.0.0.1")
        stack.enter_context(LocalWorkers(workers, local, settings.device, None, log, spin_s=spin_s,
                                         trace_dir=trace_dir, kernel=settings.kernel))
        stack.callback(ev.say_goodbye)
        ev.wait_for_workers(workers)
    except BaseException:
        stack.close()
        raise
    return ev, stack.close
