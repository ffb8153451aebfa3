"""Track a sequence: the service loop around the pure particle filter.

Reads silhouettes frame by frame (segmenting colour sequences on the way), steps the filter through any `Evaluator`
(in-process here, ZeroMQ workers elsewhere), and appends each frame's estimate
and diagnostics to ``tracks.npz`` as it goes.  An evaluator that segments
colour frames itself (``segments_colour``: remote workers given the segmenter,
``segment_on = "worker"``) is handed the colour frames of an rgb sequence
instead.  Every segmented frame of an rgb sequence is checked for plausibility
(``segment_check``, common.segmentation.SegmentCheck): a camera's implausible
masks are logged at once, and drop the camera or end the run once they
persist, on the coordinator also when the workers segment; a mask's size is
judged also against the hand model's projected size at the last estimate.
"""
from __future__ import annotations

import json
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from common.camera import Camera, load_calibration, select_cameras
from common.errors import FormatError
from common.hand import HandShape, forward_kinematics, unfolded
from common.pose import PALM_FOLD
from common.render import ChamferSettings
from common.wrist import cut_beyond_wrist
from common.segmentation import (SegmentCheck, SkinSegmenter, check_segmentable, load_silhouettes,
                                 projected_fractions, segment_frame, with_projection)
from common.sequence import Sequence
from common.tracks import TracksWriter

from coordinator.filter.dynamics import PinnedDofs, make_dynamics
from coordinator.filter.refine import ROUNDS as REFINE_ROUNDS
from coordinator.filter.refine import SHARE as REFINE_SHARE
from coordinator.filter.refine import (gesture_prior, jump_prototypes, keypoint_term, refine, search_limits,
                                       summed_terms)
from coordinator.filter.sir import Evaluator, FilterSettings, ParticleFilter
from coordinator.progress import progress as progress_of

MODELS = ("simple", "constrained", "motion")
SEGMENT_ON = ("worker", "coordinator")
WORKING_VOLUME_HALF = 40.0  # world units around the initial position


@dataclass
class TrackSettings:
    model: str = "motion"
    particles: int = 256
    repeat: int = 5
    sigma: float | None = None  # None: the seed's default of the model
    gamma: float = 0.5
    resampling: str = "multinomial"
    cameras: list[str] | None = None  # subset by name; None = all
    stride: int = 1
    seed: int = 0
    metric: str = "chamfer"
    motion_model: str | None = None
    init: str = "auto"  # auto | truth | keypoints | path to a pose file
    hand: str | None = None  # hand.toml; None: the sequence's hand.toml or the default hand
    backend: str = "warp"
    device: str = "cpu"
    max_frames: int | None = None
    segmenter: str | None = None  # skin segmenter file, needed for kind "rgb" sequences
    # where colour frames are segmented when remote workers render: "worker" (colour
    # frames and the segmenter's tables travel) or "coordinator" (silhouettes travel);
    # in-process tracking segments in its own process either way
    segment_on: str = "worker"
    # rgb sequences: a camera whose masks are implausible on this many of its
    # last 2N frames is dropped, or ends the run (common.segmentation.SegmentCheck);
    # 0: no checks
    segment_check: int = 5
    # rgb sequences: refit the skin histograms online from the estimate's own
    # silhouette at this rate a frame (SkinSegmenter.adapt, gated on the fit); None: off
    adapt_segmenter: float | None = None
    # with adapt_segmenter: write the adapted segmenter here at the end of the run
    adapted_out: str | None = None
    # world units beyond the wrist where the silhouettes are cut (common/wrist.py:
    # the forearm no model part explains); None: the whole silhouette
    wrist_cut: float | None = None
    # world units proximal of each candidate's wrist where its own forearm starts
    # (ChamferSettings.forearm); None: no forearm
    forearm: float | None = None
    # fields of the kernel's KernelConfig (``--kernel NAME=VALUE``), on top of the
    # device's default for the rig's image size, in process and on local workers
    kernel: dict = field(default_factory=dict)
    # a tracks file (a live run's) whose frames to track, each with the cameras it
    # used; None: the sequence's frames, by stride and max_frames
    frames_of: str | None = None
    # frames the estimate may be lost (FrameTracker.lost) before the filter starts
    # again, from the frame's keypoints where the sequence has them, else spread
    # about the last good estimate; a lost frame with keypoints starts it at once;
    # None: never
    recover: int | None = None
    # rounds of the local search about each frame's estimate (coordinator/filter/refine.py;
    # phalanx's addition to Algorithm 3); 0: the seed's filter alone
    refine: int = REFINE_ROUNDS

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model: expected one of {MODELS}, got {self.model!r}")
        if self.stride < 1:
            raise ValueError(f"stride: expected a positive integer, got {self.stride}")
        if self.model == "motion" and not self.motion_model:
            raise ValueError("model 'motion' needs --motion-model FILE (make one with `phalanx train motion`)")
        if self.frames_of is not None and self.stride != 1:
            raise ValueError("frames_of: the frames are the tracks file's; leave stride at 1")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames: expected a positive integer, got {self.max_frames}")
        if isinstance(self.segment_check, bool) or not isinstance(self.segment_check, int) \
                or self.segment_check < 0:
            raise ValueError(f"segment_check: expected a number of frames >= 0, got {self.segment_check!r}")
        if self.adapt_segmenter is not None and (isinstance(self.adapt_segmenter, bool) or not (
                isinstance(self.adapt_segmenter, (int, float)) and 0.0 < float(self.adapt_segmenter) <= 1.0)):
            raise ValueError(f"adapt_segmenter: expected a rate in (0, 1], got {self.adapt_segmenter!r}")
        if self.adapted_out is not None and self.adapt_segmenter is None:
            raise ValueError("adapted_out: nothing adapts without adapt_segmenter (--adapt-segmenter RATE)")
        if self.segment_on not in SEGMENT_ON:
            raise ValueError(f"segment_on: expected one of {SEGMENT_ON}, got {self.segment_on!r}")
        if self.wrist_cut is not None and not (np.isfinite(self.wrist_cut) and self.wrist_cut >= 0):
            raise ValueError(f"wrist_cut: expected a non-negative number of world units, got {self.wrist_cut!r}")
        if self.recover is not None and (isinstance(self.recover, bool) or not isinstance(self.recover, int)
                                         or self.recover < 1):
            raise ValueError(f"recover: expected a number of frames >= 1, got {self.recover!r}")
        if isinstance(self.refine, bool) or not isinstance(self.refine, int) or self.refine < 0:
            raise ValueError(f"refine: expected a number of rounds >= 0, got {self.refine!r}")
        if self.forearm is not None:
            self.chamfer_settings()  # a bad value fails here, by name
        if self.kernel:
            if self.backend != "warp":
                raise ValueError(f"kernel: the {self.backend} backend runs no Warp kernel to configure")
            from worker.kernel_config import KernelConfig

            try:
                KernelConfig.from_dict(self.kernel, self.device)  # a bad field fails here, by name
            except ValueError as e:
                raise ValueError(f"kernel {e}") from None

    def to_dict(self) -> dict:
        return asdict(self)

    def chamfer_settings(self) -> ChamferSettings:
        """How the evaluators compare a candidate with the silhouettes."""
        return ChamferSettings(metric=self.metric, forearm=self.forearm)


@dataclass
class TrackSummary:
    frames: int
    seconds: float
    comparisons: int
    out: str
    # the particle filter's own arithmetic on the tracking thread (propagate,
    # weights, resample, the estimate), for benchmarks
    filter_seconds: float = 0.0
    # the first frame alone: it carries the evaluator's first launches (kernel
    # loads, CUDA graph captures, a worker's first FRAME)
    first_frame_seconds: float = 0.0
    # each frame's latency in seconds, in frame order: from the tracker taking
    # its silhouettes (read, segmented, cut) to its pose appended to the tracks file
    latencies: list[float] = field(default_factory=list)
    # times the filter started again after losing the hand (TrackSettings.recover)
    recoveries: int = 0
    # camera-frames the segmenter adapted on (TrackSettings.adapt_segmenter), of those offered
    adapted: int = 0
    adaptable: int = 0
    # the frames of an ``out`` that was complete already (``resume``): nothing was tracked
    complete_before: int | None = None

    def latency_ms(self, q: float) -> float:
        """The q-th percentile of the frames' latencies after the first frame
        (which carries the first launches), in ms; nan without such frames."""
        rest = self.latencies[1:] if len(self.latencies) > 1 else []
        return float(np.percentile(rest, q) * 1e3) if rest else float("nan")

    @property
    def comparisons_per_second(self) -> float:
        return self.comparisons / self.seconds if self.seconds > 0 else float("nan")

    @property
    def steady_frames_per_second(self) -> float:
        """Frames a second after the first frame (nan for a one-frame run)."""
        rest = self.seconds - self.first_frame_seconds
        return (self.frames - 1) / rest if self.frames > 1 and rest > 0 else float("nan")

    def line(self) -> str:
        if self.complete_before is not None:
            return f"{self.out} is complete ({self.complete_before} frames); nothing to do"
        steady = ""
        if self.frames > 1:
            steady = (f"; {self.steady_frames_per_second:.2f} after the first frame, which took "
                      f"{self.first_frame_seconds:.2f} s")
        latency = ""
        if len(self.latencies) > 1:
            latency = f"; latency p50 {self.latency_ms(50):.1f} ms, p99 {self.latency_ms(99):.1f} ms"
        if self.recoveries:
            latency += f"; {self.recoveries} recoveries"
        if self.adaptable:
            latency += f"; segmenter adapted on {self.adapted} of {self.adaptable} camera-frames"
        return (f"tracked {self.frames} frames in {self.seconds:.1f} s "
                f"({self.frames / max(self.seconds, 1e-9):.2f} frames/s{steady}, "
                f"{self.comparisons_per_second:,.0f} comparisons/s{latency}) -> {self.out}")


def resumable(out: str | Path, settings: TrackSettings, names: list[str], frames: np.ndarray,
              sequence: dict | None = None):
    """The interrupted tracks file ``out`` to go on from (None if there is
    none): made from the take ``sequence`` (``Sequence.identity``; not checked
    where either the file or the caller has none), its settings must be
    ``settings`` and its frames the first of ``frames``; any difference is a
    ValueError naming it."""
    from common.tracks import load_tracks, sequence_mismatch

    if not Path(out).exists():
        return None
    previous = load_tracks(out)
    if sequence is not None:
        mismatch = sequence_mismatch(previous.sequence, sequence)
        if mismatch:
            raise ValueError(f"{out}: was {mismatch}; resume it on that sequence or track into another file")
    mine = json.loads(json.dumps(settings.to_dict(), default=str))
    theirs = {k: v for k, v in previous.settings.items() if k != "kernel_config"}
    differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if differ:
        k = differ[0]
        raise ValueError(f"{out}: was tracked with {k} = {theirs.get(k)!r}, this run has {mine.get(k)!r}; "
                         f"resume it with the same settings or track into another file")
    if tuple(previous.camera_names) != tuple(names):
        raise ValueError(f"{out}: cameras {list(previous.camera_names)}, this run's {names}")
    done = previous.frames.astype(np.int64)
    if len(done) > len(frames) or not np.array_equal(done, np.asarray(frames[:len(done)], dtype=np.int64)):
        raise ValueError(f"{out}: its frames are not the first {len(done)} of this run's")
    return previous


def load_hand(seq_dir: Path, hand: str | None) -> HandShape:
    if hand:
        return HandShape.load(hand)
    p = seq_dir / "hand.toml"
    return HandShape.load(p) if p.exists() else HandShape.default()


def load_pose_file(path: str) -> np.ndarray:
    """A pose from .npy (27,), .json (list of 27) or text (27 numbers)."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{path}: initial pose file not found")
    try:
        if p.suffix == ".npy":
            pose = np.load(p, allow_pickle=False)
        elif p.suffix == ".json":
            pose = np.asarray(json.loads(p.read_text()), dtype=np.float64)
        else:
            pose = np.loadtxt(p, dtype=np.float64)
    except (ValueError, OSError) as e:
        raise ValueError(f"{path}: cannot read an initial pose: {e}") from None
    pose = np.asarray(pose, dtype=np.float64).reshape(-1)
    if pose.shape != (27,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"{path}: expected 27 finite pose values, got shape {pose.shape}")
    return pose


def initial_pose(seq: Sequence, frame: int, how: str, shape: HandShape,
                 cameras: list[Camera], log: Callable[[str], None]) -> np.ndarray:
    if how not in ("auto", "truth", "keypoints"):
        log(f"initial pose from {how}")
        return load_pose_file(how)
    kp = seq.keypoints2d() if how in ("auto", "keypoints") else None
    if kp is not None and frame in kp.frames:
        from coordinator.calibration.keypoint_pose import fit_pose

        fit = fit_pose(cameras, kp.stack(frame, [c.name for c in cameras]), shape)
        log(f"initial pose from the keypoints of frame {frame} (eq. 3.2): "
            f"RMS reprojection {fit.rms_px:.2f} px")
        return fit.pose
    if how == "keypoints":
        raise ValueError(f"{seq.root}: no keypoints2d.json labels for the first tracked frame {frame}")
    truth = seq.truth()
    if truth is not None:
        idx = np.flatnonzero(truth.frames == frame)
        if idx.size:
            log(f"initial pose from truth.npz, frame {frame}")
            return truth.poses[idx[0]].copy()
    raise ValueError(f"{seq.root}: no initial pose for frame {frame}: give --init FILE, or label the "
                     f"frame in keypoints2d.json")


def start_labels(seq: Sequence, frame: int, how: str, names: list[str]) -> np.ndarray | None:
    """The labelled keypoints (C, 22, 3) that ``initial_pose`` fits the first frame to
    (``how`` auto or keypoints, the frame labelled), else None."""
    kp = seq.keypoints2d() if how in ("auto", "keypoints") else None
    return kp.stack(frame, names) if kp is not None and frame in kp.frames else None


def working_volume(pose0: np.ndarray) -> np.ndarray:
    """(3, 2) bounds of the hand's position: WORKING_VOLUME_HALF about the first pose's."""
    return np.stack([pose0[24:27] - WORKING_VOLUME_HALF, pose0[24:27] + WORKING_VOLUME_HALF], axis=1)


def tracking_dynamics(settings: TrackSettings, volume: np.ndarray, shape: HandShape | None = None):
    """The system model of ``settings``, bounded to ``volume`` (all but the simple model);
    for a hand without the palm-fold joint (``shape.fold`` false) the fold is held at 0."""
    dyn_kwargs = {}
    if settings.model != "simple":
        dyn_kwargs["position_bounds"] = volume
    model = make_dynamics(settings.model, sigma=settings.sigma, motion_model_path=settings.motion_model,
                          **dyn_kwargs)
    if shape is not None and not shape.fold:
        model = PinnedDofs(model, [PALM_FOLD])
    return model


def local_evaluator(settings: TrackSettings, shape: HandShape, cameras: list[Camera]) -> Evaluator:
    """The in-process evaluator of ``settings`` (backend, device, kernel, chamfer)."""
    from worker.evaluators import LocalEvaluator

    return LocalEvaluator(shape, cameras, settings.chamfer_settings(), backend=settings.backend,
                          device=settings.device, kernel=settings.kernel)


def make_filter(settings: TrackSettings, dynamics, evaluator: Evaluator, rng: np.random.Generator,
                pose0: np.ndarray) -> ParticleFilter:
    """The particle filter of ``settings``, initialised at ``pose0``."""
    pf = ParticleFilter(FilterSettings(particles=settings.particles, repeat=settings.repeat,
                                       gamma=settings.gamma, resampling=settings.resampling),
                        dynamics, evaluator, rng)
    pf.initialize(pose0)
    return pf


def recorded_settings(settings: TrackSettings, evaluator: Evaluator) -> dict:
    """The settings a tracks file records: ``settings`` and the kernel config this
    process's kernels ran with, so that the run can be reproduced (remote workers
    keep theirs: each applies its own --kernel)."""
    out = settings.to_dict()
    kernels = getattr(evaluator, "kernels", ())
    if kernels:
        out["kernel_config"] = kernels[0].config.to_dict()
    return out


@dataclass
class Tracked:
    """One frame's outcome: the filter's result, the estimate's own distance to each
    camera's silhouette, and the cameras whose distances entered the weights."""
    frame: int
    result: object  # FrameResult
    d_est: np.ndarray  # (C,)
    used: np.ndarray  # (C,) bool

    @property
    def chamfer(self) -> float:
        """The estimate's chamfer summed over the cameras used."""
        return float(np.nansum(self.d_est[self.used]))


class FrameTracker:
    """The per-frame step shared by ``run_track`` and live tracking: the wrist cut
    about the last estimate, the filter's step over a subset of the cameras, and
    the estimate's own distances (the diagnostics)."""

    # lost: the estimate's mean distance over the cameras it used is above both
    # LOST_PX and LOST_FACTOR times the median of the last GOOD_WINDOW good frames'
    LOST_PX = 2.0
    LOST_FACTOR = 3.0
    GOOD_WINDOW = 30
    # the spread about the last good estimate of a restart without keypoints:
    # degrees for the 24 angles, world units for the position
    SEARCH_SPREAD = np.r_[np.full(21, 10.0), np.full(3, 15.0), np.full(3, 2.0)]

    def __init__(self, pf: ParticleFilter, evaluator: Evaluator, settings: TrackSettings, shape: HandShape,
                 cameras: list[Camera], pose0: np.ndarray,
                 keypoints_of: Callable[[int], np.ndarray | None] | None = None,
                 log: Callable[[str], None] = print, refine_rng: np.random.Generator | None = None,
                 start_labels: np.ndarray | None = None):
        self.pf, self.evaluator, self.settings = pf, evaluator, settings
        # the local search's own stream (settings.refine), apart from the filter's
        self.refine_rng = refine_rng if refine_rng is not None else np.random.default_rng([settings.seed, 1])
        self.prototypes = jump_prototypes(pf.dynamics)
        self.limits = search_limits(pf.dynamics)
        self.prior = gesture_prior(pf.dynamics)
        self.shape, self.cameras = shape, list(cameras)
        self.last = np.asarray(pose0, dtype=np.float64)
        # recovery (settings.recover): the frame's labelled keypoints (C, 22, 3), or None
        self.keypoints_of = keypoints_of
        # the first frame's labelled keypoints (C, 22, 3), where ``pose0`` is their
        # eq. 3.2 fit: on that frame the search adds their reprojection term
        self.start_labels = None if start_labels is None else np.asarray(start_labels, dtype=np.float64)
        self.log = log
        self.good: deque[float] = deque(maxlen=self.GOOD_WINDOW)
        self.good_pose = self.last.copy()
        self.lost_frames = 0  # consecutive
        self.recoveries: list[tuple[int, str]] = []  # (frame, from what)

    def lost(self, d_est: np.ndarray, used: np.ndarray) -> bool:
        """Whether an estimate whose distances are ``d_est`` (over ``used``) has lost the hand."""
        d = np.asarray(d_est, dtype=np.float64)[used]
        if not len(d) or not np.all(np.isfinite(d)):
            return True
        score = float(d.mean())
        floor = self.LOST_FACTOR * float(np.median(self.good)) if self.good else 0.0
        return score > max(self.LOST_PX, floor)

    def step(self, frame: int, images: np.ndarray, mask: np.ndarray | None = None,
             after_set_frame: Callable[[], None] | None = None) -> Tracked:
        """Track ``frame`` from ``images`` (one per camera); ``mask`` (C,) bool: the
        cameras whose distances enter the weights (None: all)."""
        if self.settings.wrist_cut is not None:
            # the forearm beyond the last estimate's wrist (common/wrist.py)
            images = cut_beyond_wrist(images, self.last, self.shape, self.cameras, self.settings.wrist_cut)
        res = self.pf.step(int(frame), images, cameras_mask=mask, after_set_frame=after_set_frame)
        d_est, used = self._estimate_distances(res)
        term = None  # eq. 3.2's term, on a frame started from its labels
        if self.start_labels is not None:
            term = self._labels_term(self.start_labels, self.last)
            self.start_labels = None
            if term is not None:
                self.log(f"frame {frame}: the search keeps its labelled keypoints (eq. 3.2's term, the labels' "
                         f"noise taken as {term.noise_px:.2f} px)")
        if self.settings.recover is not None:
            if not self.lost(d_est, used):
                self.good.append(float(np.asarray(d_est)[used].mean()))
                self.good_pose = res.estimate.copy()
                self.lost_frames = 0
            else:
                self.lost_frames += 1
                labels = self.keypoints_of(int(frame)) if self.keypoints_of is not None else None
                if labels is not None or self.lost_frames >= self.settings.recover:
                    res, start = self._restart(int(frame), images, mask, labels)
                    d_est, used = self._estimate_distances(res)
                    if labels is not None:
                        term = self._labels_term(labels, start)
        if self.settings.refine:
            # the local search about the estimate the lost test saw (refine.py): its
            # result is the frame's estimate, and a share of the next frame's particles
            objective = summed_terms(self.prior, term)
            start, d_start = res.estimate, d_est
            if term is not None:
                start, d_start = self._better_start(res.estimate, d_est, term.pose, used, objective)
            r = refine(self.evaluator.evaluate, start, used, self.refine_rng, self.settings.refine,
                       distances=d_start, prototypes=self.prototypes, limits=self.limits, prior=objective)
            if r.after < r.before or start is not res.estimate:
                res.estimate = r.pose
                self.pf.inject(r.pose, REFINE_SHARE)
                d_est = r.distances
        self.last = res.estimate
        return Tracked(int(frame), res, d_est, used)

    def _labels_term(self, labels: np.ndarray, fit: np.ndarray):
        """The search's reprojection term of ``labels`` about their fit ``fit`` (None
        without a search: the filter's weights are the silhouettes' alone)."""
        if not self.settings.refine:
            return None
        return keypoint_term(self.cameras, labels, self.shape, fit, self.settings.gamma)

    def _better_start(self, estimate: np.ndarray, d_est: np.ndarray, fit: np.ndarray, used: np.ndarray,
                      objective) -> tuple[np.ndarray, np.ndarray]:
        """(pose, its distances): the filter's estimate or the labels' fit, whichever
        the search's objective scores lower (on the labelled first frame of the
        foreign renderer's take the search from the estimate cannot reach the
        fit's basin: the reprojection term is narrow)."""
        d_fit = np.asarray(self.evaluator.evaluate(fit[None].astype(np.float32)), dtype=np.float64)[:, 0]
        poses = np.stack([estimate, fit])
        score = np.stack([d_est, d_fit], axis=1)[used].sum(axis=0) + objective(poses)
        return (fit, d_fit) if score[1] < score[0] else (estimate, d_est)

    def _estimate_distances(self, res) -> tuple[np.ndarray, np.ndarray]:
        """The filter's estimate's distance to each camera's silhouette (for the
        diagnostics and the lost test) and the cameras used."""
        d_est = np.asarray(self.evaluator.evaluate(res.estimate[None].astype(np.float32)))[:, 0]
        used = np.zeros(len(self.cameras), dtype=bool)
        used[list(res.cameras_used)] = True
        return d_est, used

    def _restart(self, frame: int, images: np.ndarray, mask, labels):
        """The filter started again on this frame: from its keypoints (eq. 3.2) where
        ``labels`` are given, else spread about the last good estimate."""
        if labels is not None:
            from coordinator.calibration.keypoint_pose import fit_pose

            start, spread, how = fit_pose(self.cameras, labels, self.shape).pose, None, "keypoints"
        else:
            start, spread, how = self.good_pose, self.SEARCH_SPREAD, "a search about the last good estimate"
        self.pf.initialize(start, spread=spread)
        self.lost_frames = 0
        self.recoveries.append((frame, "keypoints" if labels is not None else "search"))
        self.log(f"frame {frame}: the hand was lost; the filter starts again from {how} "
                 f"({len(self.recoveries)} so far)")
        return self.pf.step(frame, images, cameras_mask=mask), start

    def keypoints(self, tracked: Tracked) -> np.ndarray:
        """(22, 3) world keypoints of ``tracked``'s estimate."""
        return forward_kinematics(tracked.result.estimate, self.shape).keypoints[0]


class SegmenterAdapter:
    """Online adaptation of a skin segmenter (TrackSettings.adapt_segmenter; the
    module docstring of common.segmentation, "Adaptation"): after each frame, every
    camera whose estimate fits its mask (chamfer at most ADAPT_CHAMFER_PX, the mask
    judged plausible, the camera used) blends the colours under the estimate's
    silhouette into its histograms; the next frame is segmented with them."""

    def __init__(self, segmenter: SkinSegmenter, rate: float, shape: HandShape, cameras: list[Camera]):
        from common.segmentation import _uses_skin

        if not _uses_skin(segmenter.kind):
            raise ValueError(f"{segmenter.source or 'the segmenter'}: a {segmenter.kind!r} segmenter has no "
                             f"colour histograms to adapt (--adapt-segmenter: kinds skin and both)")
        self.segmenter, self.rate, self.shape, self.cameras = segmenter, float(rate), shape, list(cameras)
        self.adapted = 0
        self.offered = 0

    def update(self, tracked: Tracked, colour: np.ndarray, plausible: list[bool] | None = None,
               present: np.ndarray | None = None) -> int:
        """Adapt on ``tracked``'s estimate and the frame's ``colour`` (C, H, W, 3);
        ``plausible``: each camera's check (None: not checked); ``present``: the cameras
        that sent a frame (None: all).  The number of cameras adapted."""
        from common.segmentation import ADAPT_CHAMFER_PX, adaptation_regions

        ok = np.asarray(tracked.used, dtype=bool) & (np.asarray(tracked.d_est) <= ADAPT_CHAMFER_PX)
        if plausible is not None:
            ok &= np.asarray(plausible, dtype=bool)
        if present is not None:
            ok &= present
        self.offered += int(len(self.cameras) if present is None else np.count_nonzero(present))
        if not ok.any():
            return 0
        skin, other = adaptation_regions(tracked.result.estimate, self.shape, self.cameras)
        done = 0
        for c in np.flatnonzero(ok):
            done += self.segmenter.adapt(self.cameras[c].name, colour[c], skin[c], other[c], self.rate)
        self.adapted += done
        return done


def keypoint_source(seq: Sequence, names: list[str]) -> Callable[[int], np.ndarray | None] | None:
    """A frame's labelled keypoints (C, 22, 3) for ``FrameTracker``'s recovery,
    None where the sequence has none; None for a sequence without labels."""
    labelled = seq.keypoints2d()
    if labelled is None:
        return None
    return lambda frame: labelled.stack(frame, names) if frame in labelled.frames else None


def frames_to_track(seq: Sequence, settings: TrackSettings, names: list[str]):
    """The frames of ``seq`` that ``settings`` track and each one's camera mask (None: all
    cameras): by stride, or a tracks file's frames with the cameras each used (``frames_of``)."""
    if settings.frames_of is None:
        frames = seq.frames[::settings.stride]
        masks = None
    else:
        from common.tracks import load_tracks, sequence_mismatch

        of = load_tracks(settings.frames_of)
        # a live run from a sequence folder names it; one from cameras or the network does not
        mismatch = sequence_mismatch(of.sequence, seq.identity(), calibration=False)
        if mismatch:
            raise ValueError(f"{settings.frames_of}: was {mismatch}; give the tracks file of a run on {seq.root}")
        if tuple(of.camera_names) != tuple(names):
            raise ValueError(f"{settings.frames_of}: cameras {list(of.camera_names)}, this run's {names}")
        missing = [int(f) for f in of.frames if not seq.info.has_frame(int(f))]
        if missing:
            raise ValueError(f"{settings.frames_of}: frame {missing[0]} is not in {seq.root}")
        if not len(of):
            raise ValueError(f"{settings.frames_of}: holds no frame")
        frames, masks = of.frames, of.cameras_used
    if settings.max_frames:
        frames = frames[:settings.max_frames]
        masks = None if masks is None else masks[:settings.max_frames]
    return frames, masks


def check_images(seq: Sequence, names: list[str], frames: np.ndarray) -> None:
    """FormatError naming the first image of ``frames`` that a camera of ``names``
    lacks, and how many it lacks in all (``Sequence.missing_images``: a listing a
    camera, image folders only), before anything is tracked or written."""
    first, missing = seq.missing_images(frames, names)
    if first is not None:
        raise FormatError(first, None, f"missing image, the first of {missing} missing among the {len(frames)} "
                                       f"frames to track (cameras {', '.join(names)})")


def plan_run(seq: Sequence, out: str | Path, settings: TrackSettings, names: list[str], resume: bool):
    """What a run of ``settings`` on ``seq`` into ``out`` does, checked before it
    starts: (frames, camera masks, the take's identity, the file to go on from):
    ``frames_to_track``, ``Sequence.identity`` (recorded in the tracks file: which
    take it is of, wherever the folder moves), ``resumable`` where ``resume``
    (None: none), and ``check_images`` on the frames left to track."""
    frames, masks = frames_to_track(seq, settings, names)
    identity = seq.identity()
    previous = resumable(out, settings, names, frames, identity) if resume else None
    if previous is None or not previous.complete:
        check_images(seq, names, frames[0 if previous is None else len(previous):])
    return frames, masks, identity, previous


def run_track(seq_dir: str | Path, out: str | Path, settings: TrackSettings,
              evaluator: Evaluator | None = None, progress: bool = True,
              log: Callable[[str], None] = print, resume: bool = False) -> TrackSummary:
    """Track ``seq_dir`` with ``settings`` into ``out`` (tracks.npz).

    ``resume``: where ``out`` holds an interrupted run of the same settings,
    go on after its last frame (``resumable``): the filter restarts at that
    frame's estimate, its particles drawn afresh there from a generator seeded
    with (seed, frames done), so the frames after it follow the same model as
    an uninterrupted run's but not the same random draws.  A complete ``out``
    is left as it is."""
    seq_dir = Path(seq_dir)
    seq = Sequence.open(seq_dir)
    cams_all = load_calibration(seq.calibration_path)
    cameras = select_cameras(cams_all, settings.cameras or list(seq.info.cameras))
    names = [c.name for c in cameras]
    for c in cameras:
        if tuple(c.size) != tuple(seq.info.image_size):
            raise ValueError(f"{seq.calibration_path}: camera {c.name} has size {c.size}, the sequence "
                             f"{tuple(seq.info.image_size)}")
    # the workers segment: they get the colour frames (their tables came in CONFIGURE)
    rgb = seq.info.kind == "rgb"
    colour = rgb and bool(getattr(evaluator, "segments_colour", False))
    segmenter = SkinSegmenter.load(settings.segmenter) if settings.segmenter and rgb else None
    if colour:
        if settings.wrist_cut is not None:
            raise ValueError("wrist_cut: the silhouettes are cut where they are made; with colour frames "
                             "segmented on the workers, use --segment-on coordinator")
        log("colour frames are segmented by the render workers" +
            (" (and here, for the self-checks)" if settings.segment_check and segmenter else ""))
    # an rgb sequence without a usable segmenter fails here, not after the set-up
    check_segmentable(seq, names, segmenter)
    checker = SegmentCheck(names, settings.segment_check, log, settings.segmenter) \
        if rgb and segmenter is not None and settings.segment_check else None
    shape = load_hand(seq_dir, settings.hand)
    adapter = None
    if settings.adapt_segmenter is not None:
        if not rgb:
            raise ValueError(f"adapt_segmenter: {seq.root} is a silhouette sequence; only colour frames "
                             f"are segmented, and adapted to")
        if colour:
            raise ValueError("adapt_segmenter: the segmenter adapts where the frames are segmented; with "
                             "colour frames segmented on the workers, use --segment-on coordinator")
        adapter = SegmenterAdapter(segmenter, settings.adapt_segmenter, shape, cameras)
    frames, masks, identity, previous = plan_run(seq, out, settings, names, resume)
    if previous is not None and previous.complete:
        return TrackSummary(0, 0.0, 0, str(out), complete_before=len(previous))
    pose0 = unfolded(initial_pose(seq, int(frames[0]), settings.init, shape, cameras, log), shape)
    # the working volume is the run's, from its first frame, resumed or not
    volume = working_volume(pose0)
    rng = np.random.default_rng(settings.seed)
    refine_rng = np.random.default_rng([settings.seed, 1])
    if previous is not None and len(previous):
        pose0 = previous.poses[-1]
        rng = np.random.default_rng([settings.seed, len(previous)])
        refine_rng = np.random.default_rng([settings.seed, len(previous), 1])
        frames = frames[len(previous):]
        masks = None if masks is None else masks[len(previous):]
        log(f"{out}: resuming after frame {int(previous.frames[-1])} ({len(previous)} frames done, "
            f"{len(frames)} to go)")
    dynamics = tracking_dynamics(settings, volume, shape)
    if evaluator is None:
        evaluator = local_evaluator(settings, shape, cameras)
    pf = make_filter(settings, dynamics, evaluator, rng, pose0)
    keypoints_of = keypoint_source(seq, names) if settings.recover is not None else None
    labels0 = start_labels(seq, int(frames[0]), settings.init, names) if previous is None or not len(previous) \
        else None
    tracker = FrameTracker(pf, evaluator, settings, shape, cameras, pose0, keypoints_of, log, refine_rng, labels0)
    comparisons = 0
    first_frame = 0.0
    t0 = time.perf_counter()

    def read(frame: int) -> tuple[np.ndarray, list | None]:
        """The frame's images for the evaluator, and its cameras' self-checks (rgb)."""
        if not rgb:
            return load_silhouettes(seq, frame, names), None
        if (colour and checker is None) or adapter is not None:
            # adapting: segmented on this thread, after the last frame's adaptation
            from common.segmentation import load_colour

            return load_colour(seq, frame, names), None
        images, masks, checks = segment_frame(seq, frame, names, segmenter, checker is not None)
        return (images if colour else masks), checks

    taken: list[float] = []  # when the tracker took each frame's silhouettes
    latencies: list[float] = []

    def record(t: Tracked) -> None:
        writer.append(t.frame, t.result.estimate, tracker.keypoints(t), t.chamfer, float(t.result.ess), t.used)
        latencies.append(time.perf_counter() - taken[len(latencies)])

    # One I/O thread reads the next frame and records the last one while this
    # thread runs the filter (whose kernel waits release the GIL); a single
    # thread keeps reads and appends in order, and each error surfaces at the
    # frame it belongs to.  Both start once a frame is set (``after_set_frame``),
    # so that they overlap the filter's waits, not the frame upload's own work.
    record_settings = recorded_settings(settings, evaluator)
    if previous is not None and previous.settings.get("kernel_config", record_settings.get("kernel_config")) \
            != record_settings.get("kernel_config"):
        raise ValueError(f"{out}: was tracked with kernel config {previous.settings.get('kernel_config')}, "
                         f"this run's is {record_settings.get('kernel_config')}; resume it with the same kernel")
    with TracksWriter(out, record_settings, settings.seed, names, previous=previous, sequence=identity) as writer, \
            closing(pf), ThreadPoolExecutor(1, thread_name_prefix="phalanx-io") as io:
        upcoming = io.submit(read, int(frames[0])) if len(frames) else None
        recorded = None
        to_record = None  # the last frame's Tracked, recorded after the next set_frame

        def start_io(i: int) -> None:
            nonlocal upcoming, recorded, to_record
            if to_record is not None:
                previous, recorded = recorded, None
                if previous is not None:
                    previous.result()  # its error surfaces here, once
                recorded, to_record = io.submit(record, to_record), None
            if i + 1 < len(frames):
                upcoming = io.submit(read, int(frames[i + 1]))

        try:
            in_use = None  # every camera
            for i, f in enumerate(progress_of(frames, len(frames), "tracking", enabled=progress)):
                images, checks = upcoming.result()
                colour_frames = None
                if adapter is not None:
                    colour_frames = images
                    images = np.stack([segmenter.predict(cam, colour_frames[k]) for k, cam in enumerate(names)])
                    if checker is not None:
                        checks = [segmenter.check(cam, colour_frames[k], images[k], int(f))
                                  for k, cam in enumerate(names)]
                if checks is not None:
                    # the masks' sizes against the hand model's at the last estimate, then
                    # warns, drops a camera, or ends the run on implausible masks
                    checks = with_projection(checks, projected_fractions(tracker.last, shape, cameras))
                    active = checker.observe(checks)
                    in_use = None if active.all() else active
                taken.append(time.perf_counter())
                mask = None if masks is None else masks[i]
                if in_use is not None:
                    mask = in_use if mask is None else mask & in_use
                t = tracker.step(int(f), images, mask, after_set_frame=lambda i=i: start_io(i))
                if adapter is not None:
                    adapter.update(t, colour_frames, None if checks is None else [c.plausible for c in checks])
                comparisons += t.result.comparisons
                to_record = t
                if i == 0:
                    first_frame = time.perf_counter() - t0
        finally:
            # every frame tracked is recorded, also when a later one failed or
            # the run was interrupted
            if recorded is not None:
                recorded.result()
            if to_record is not None:
                record(to_record)
    seconds = time.perf_counter() - t0
    adapted = adaptable = 0
    if adapter is not None:
        adapted, adaptable = adapter.adapted, adapter.offered
        if settings.adapted_out:
            segmenter.save(settings.adapted_out)
            log(f"adapted segmenter ({adapted} of {adaptable} camera-frames) -> {settings.adapted_out}")
    return TrackSummary(len(frames), seconds, comparisons, str(out), pf.arithmetic_seconds, first_frame,
                        latencies, len(tracker.recoveries), adapted, adaptable)
