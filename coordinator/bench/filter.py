"""`phalanx bench --filter`: the particle filter's own arithmetic an iteration.

What the tracking thread computes between two evaluations (propagate, the
weights, the resample, the frame's estimate spread over its iterations), for
each system model, timed by ``ParticleFilter.arithmetic_seconds`` in the
filter's real loop.  The evaluator is a stand-in that answers every batch with
fixed distances after sleeping ``busy_ms`` (the wait on a GPU or a worker
releases the interpreter, so the filter's helper thread draws the next noise
block then, as it does in a run); the sleep is not in the figure.  The motion
model is fitted on a synthetic rock-paper-scissors sequence first (untimed).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from common.pose import NUM_DOF

MODELS = ("simple", "constrained", "motion")


@dataclass
class FilterResult:
    model: str
    particles: int
    repeat: int
    cameras: int
    frames: int
    trials: int
    busy_ms: float
    median_us: float  # the filter's arithmetic an iteration, median of the trials
    min_us: float
    max_us: float

    def to_dict(self) -> dict:
        return asdict(self)


class StandIn:
    """Answers every batch with the same (cameras, N) distances after ``busy_s``."""

    def __init__(self, cameras: int, particles: int, busy_s: float, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        # a spread like a tracked frame's chamfer sums: no weight underflows to 0
        self.distances = (20.0 + 5.0 * rng.random((cameras, particles))).astype(np.float32)
        self.busy_s = busy_s
        self.num_cameras = cameras
        self.batches = 0

    def set_frame(self, frame: int, silhouettes) -> None:
        pass

    def evaluate(self, poses: np.ndarray) -> np.ndarray:
        self.batches += 1
        if self.busy_s > 0:
            time.sleep(self.busy_s)
        return self.distances[:, : len(poses)]


def _model(name: str):
    from coordinator.filter.dynamics import ConstrainedModel, MotionModel, SimpleModel

    bounds = [[-200.0, 200.0]] * 3
    if name == "simple":
        return SimpleModel()
    if name == "constrained":
        return ConstrainedModel(position_bounds=bounds)
    from coordinator.synthesis.synth import SynthSettings, make_truth

    poses, _, _ = make_truth(SynthSettings(transitions=12, frames_per_transition=20, seed=3))
    return MotionModel(position_bounds=bounds).fit([poses])


def run_filter(particles: int, repeat: int, cameras: int, frames: int, trials: int, busy_ms: float,
               models: tuple[str, ...] = MODELS, log: Callable[[str], None] = print) -> list[FilterResult]:
    """One row a model: microseconds of filter arithmetic an iteration."""
    from coordinator.filter.sir import FilterSettings, ParticleFilter

    rows = []
    for name in models:
        if name not in MODELS:
            raise ValueError(f"model: expected one of {', '.join(MODELS)}, got {name!r}")
        dynamics = _model(name)
        per_iteration = []
        for trial in range(trials):
            evaluator = StandIn(cameras, particles, busy_ms * 1e-3, seed=trial)
            pf = ParticleFilter(FilterSettings(particles=particles, repeat=repeat), dynamics, evaluator,
                                np.random.default_rng(trial))
            pf.initialize(np.zeros(NUM_DOF))
            try:
                pf.step(0, None)  # untimed: the helper thread's start, first allocations
                pf.arithmetic_seconds = 0.0
                for f in range(1, frames + 1):
                    pf.step(f, None)
            finally:
                pf.close()
            per_iteration.append(pf.arithmetic_seconds / (frames * repeat) * 1e6)
        row = FilterResult(name, particles, repeat, cameras, frames, trials, busy_ms,
                           float(np.median(per_iteration)), float(min(per_iteration)), float(max(per_iteration)))
        log(f"  {name:12s} {row.median_us:8.1f} us an iteration (median of {trials}; "
            f"{row.min_us:.1f} - {row.max_us:.1f})")
        rows.append(row)
    return rows
