"""A local search about each frame's estimate: phalanx's addition to Algorithm 3.

The SIR filter (sir.py) moves its particles by the system model alone, so when
the hand moves faster than the model's noise carries them (a finger opening
out of a fist in a few frames), the cloud lags and its weighted mean sits in a
pose whose chamfer is many times the true pose's. On a take of phalanx's own
renderer (350 frames, 5 cameras, 128 px, 256 particles x 5, the true hand and
a motion model of the true training poses) the estimate's summed chamfer rose
from 0.8 to 4.9 over frames 190-216 while the true pose's stayed at 0.00: the
likelihood was right and the search was not.

``refine`` searches about the estimate for ``rounds`` rounds. A round
perturbs one group of the pose at a time (the thumb's four angles, each
finger's four, the global rotation, the position) by ``SAMPLES`` Gaussian steps
of ``STEP`` (halved each round), evaluates every candidate of the round in one
batch, keeps each group's best step where it lowers the summed chamfer, and
takes the groups' steps together where that beats the round's single best
candidate (the groups' pixels barely overlap, so their gains mostly add up).
Finger angles stay within the soft limits of Table 3.1; the palm fold is left
as the filter has it. The refined pose is the frame's estimate, and
``ParticleFilter.inject`` puts it in place of ``SHARE`` of the particles, so
that the next frame's cloud starts from it.

Steps of a few degrees cannot open a finger that the cloud left curled (90
degrees away), nor curl one it left open: on the foreign renderer's take the
estimate kept an index finger curled for 150 frames (seed 2) at a summed
chamfer four times the frame's before. So the first round also *jumps*: each
digit (the thumb, each finger) set to its angles in each of a few hands
(``jump_prototypes``: the seed's three gestures and the motion model's
cluster centres), and all five digits at once; a digit's jumps compete with its
steps. Seeds 0-3 of that take (350 frames, 256 x 5, three rounds): 80.3 / 76.6 /
50.6 / - % of frames under 2.5 without the jumps, 86.0 / 91.4 / 91.7 / 87.7 %
with them.

With a motion model the search also keeps the finger angles within the range
its training poses span (``search_limits``: the hull of the cluster centres
widened by two of the poses' standard deviations, within Table 3.1's soft
limits): the wrong poses the foreign take's estimates held longest curled the
ring finger 114-130 degrees at its MCP and abducted it 46-61 degrees over the
little finger, where the training poses stop at 102 and 41. And neighbouring
fingers jump together too (index-middle, middle-ring, ring-little): one finger
taken for its neighbour (a middle finger curled where the ring finger is, the
ring straight) is two wrong fingers, which no single digit's jump undoes.
Seeds 0-3, under 2.5 cm: jumps alone 86.0 / 91.4 / 91.7 / 87.7 %, with the box
90.0 / 95.4 / 79.4 / 90.0 %, with the box and the pairs 90.9 / 95.4 / 86.9 /
90.6 % (gestures 100% on all four).

What the silhouettes cannot see, they cannot decide: a fingertip curled
inside a fist, a finger behind its neighbour. With a motion model the search
adds a weak prior to the summed chamfer, ``GesturePrior``: ``PRIOR_WEIGHT``
times the finger angles' variance-weighted squared distance to the nearest
cluster centre (the training take's gestures), so that among poses the
chamfer scores alike it takes the one nearest a gesture. On the foreign take's
seeds 0 / 2 it took frames under 2.5 cm from 90.9 / 86.9 % to 99.4 / 99.4 %.

On the frame the tracker starts from labelled keypoints (the first, a restart
from keypoints) the objective also holds their reprojection error
(``KeypointTerm``, eq. 3.2, weighted as a likelihood beside eq. 2.11's), and
the search starts from their fit where that scores lower: on the foreign
renderer's first frame the silhouettes alone pulled the estimate 0.12-0.20 cm
from the truth where the fit is 0.117 (seeds 0-4); with the term it stays at
the fit on every seed.

One round costs ``len(GROUPS) * SAMPLES + 1`` evaluations (113), the first
``9 * K`` more for K prototypes (54 with a three-cluster motion model); three
rounds about a quarter of the filter's 256 x 5.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from common.pose import NUM_DOF, PALM_FOLD, SOFT_LOWER, SOFT_UPPER

# the pose's groups, each perturbed on its own (common/pose.py's DOF_NAMES)
GROUPS: tuple[tuple[int, ...], ...] = (
    (0, 1, 2, 3),  # thumb
    (4, 5, 6, 7),  # index
    (8, 9, 10, 11),  # middle
    (12, 13, 14, 15),  # ring
    (16, 17, 18, 19),  # little
    (21, 22, 23),  # global rotation
    (24, 25, 26),  # position
)
# the first round's step (standard deviation): degrees for the finger angles
# and the global rotation, world units for the position; each later round halves it
STEP = np.r_[np.full(21, 12.0), np.full(3, 4.0), np.full(3, 0.4)]
SAMPLES = 16  # candidates a group a round
# of the particles the refined pose replaces (every 8th): on the foreign renderer's take,
# seeds 0/1/2, a quarter gave 28.3/76.6/54.0% of frames under 2.5, an eighth 80.3/76.6/50.6%
SHARE = 0.125
ROUNDS = 3  # the default of TrackSettings.refine

_ANGLES = slice(0, 21)
_DIGITS = 5  # GROUPS[:5]: the thumb and the four fingers
_FINGERS = slice(0, 20)  # their angles (the palm fold, 20, is left as the filter has it)
# neighbouring fingers, which hide each other: index-middle, middle-ring, ring-little
_PAIRS = tuple(GROUPS[g] + GROUPS[g + 1] for g in (1, 2, 3))


# the prior's weight against the summed chamfer (see GesturePrior)
PRIOR_WEIGHT = 0.005


@dataclass
class Refined:
    pose: np.ndarray  # (27,) float64
    distances: np.ndarray  # (C,) the pose's distance to each camera's silhouette
    before: float  # the objective of the pose refined: its summed distance (over the cameras used) + prior
    after: float  # and of ``pose``


@dataclass
class GesturePrior:
    """A weak pull of the finger angles towards the nearest of a motion model's
    cluster centres: ``weight * min_k sum_j (x_j - c_kj)^2 / var_j`` over the 20
    digit angles, ``var`` the training poses' variances.  What the silhouettes
    cannot tell apart (a fingertip curled inside a fist, a finger behind its
    neighbour) then goes the way the training take's gestures hold it."""

    centres: np.ndarray  # (k, 20)
    inverse_variance: np.ndarray  # (20,)
    weight: float = PRIOR_WEIGHT

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        """(N,) the prior of each of ``poses`` (N, 27)."""
        dev = np.asarray(poses, dtype=np.float64)[:, None, _FINGERS] - self.centres[None]
        return self.weight * np.einsum("nkj,j->nk", dev * dev, self.inverse_variance).min(axis=1)


# the labels' noise is taken as at least this (pixels), so that labels a model
# reproduces exactly (a take of phalanx's own renderer without label noise) do
# not make the term's weight unbounded
MIN_LABEL_NOISE_PX = 0.1


@dataclass(frozen=True)
class KeypointTerm:
    """Eq. 3.2's reprojection term on a frame whose keypoints are labelled (the
    frame the tracker starts from, a restart from keypoints), in the objective's
    units: ``scale * sum_c,k w_ck |P_c(FK(x)_k) - u_ck|^2``.

    The summed chamfer s enters the filter's weights as exp(-gamma s) (eq. 2.11);
    labels with noise sigma (pixels, per keypoint) as exp(-sum w |r|^2 / (2 sigma^2)).
    Both together, divided by gamma: s + sum w |r|^2 / (2 sigma^2 gamma), so
    ``scale = 1 / (2 sigma^2 gamma)``, sigma the fit's own RMS residual
    (``keypoint_term``).  ``pose`` is that fit: the search may start there."""

    cameras: list
    labels: np.ndarray  # (C, 22, 3) rows [x, y, w]
    shape: object  # common.hand.HandShape
    pose: np.ndarray  # (27,) eq. 3.2's fit to ``labels``
    noise_px: float  # the labels' noise sigma
    gamma: float = 1.0  # eq. 2.11's, of the weights the term stands beside

    @property
    def scale(self) -> float:
        return 1.0 / (2.0 * self.noise_px * self.noise_px * self.gamma)

    def residual(self, poses: np.ndarray) -> np.ndarray:
        """(N,) sum_c,k w_ck |P_c(FK(x)_k) - u_ck|^2 (pixels^2) of each of ``poses`` (N, 27)."""
        from coordinator.calibration.keypoint_pose import reprojection_cost

        return reprojection_cost(poses, self.shape, self.cameras, self.labels)

    def __call__(self, poses: np.ndarray) -> np.ndarray:
        return self.scale * self.residual(poses)


def keypoint_term(cameras: list, labels: np.ndarray, shape, pose: np.ndarray, gamma: float) -> KeypointTerm:
    """The ``KeypointTerm`` of ``labels`` (C, 22, 3) about ``pose``, their eq. 3.2 fit:
    the labels' noise is the fit's weighted RMS residual (at least ``MIN_LABEL_NOISE_PX``)."""
    from coordinator.calibration.keypoint_pose import reprojection_cost

    labels = np.asarray(labels, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    weight = float(np.clip(labels[:, :, 2], 0.0, None).sum())
    sigma = float(np.sqrt(reprojection_cost(pose[None], shape, cameras, labels)[0] / weight)) if weight > 0 else 0.0
    return KeypointTerm(list(cameras), labels, shape, pose, max(sigma, MIN_LABEL_NOISE_PX), float(gamma))


def summed_terms(*terms):
    """One objective term (poses -> (N,)) that adds ``terms``, None among them left
    out; None when all are."""
    kept = [t for t in terms if t is not None]
    if len(kept) <= 1:
        return kept[0] if kept else None
    return lambda poses: sum(t(poses) for t in kept)


def _training_range(dynamics) -> tuple[np.ndarray, np.ndarray] | None:
    """(centres (k, 27), pose variances (27,)) of a fitted motion model; None for others."""
    centres = getattr(dynamics, "centers_", None)
    variance = getattr(dynamics, "pose_variance_", None)
    if centres is None or variance is None:
        return None
    return np.asarray(centres, dtype=np.float64), np.asarray(variance, dtype=np.float64)


def gesture_prior(dynamics=None) -> GesturePrior | None:
    """The ``GesturePrior`` of a fitted motion model; None for a model without centres."""
    fitted = _training_range(dynamics)
    if fitted is None:
        return None
    centres, variance = fitted
    return GesturePrior(centres[:, _FINGERS].copy(), 1.0 / variance[_FINGERS])


def _summed(d: np.ndarray, used: np.ndarray) -> np.ndarray:
    """Each candidate's distance summed over the ``used`` cameras; +inf where one is not finite."""
    s = d[used].sum(axis=0)
    s[~np.isfinite(s)] = np.inf
    return s


def jump_prototypes(dynamics=None) -> np.ndarray:
    """(K, 27) the hands the first round's digits jump to: the seed's three gestures
    (common/gestures.py) and, where ``dynamics`` is a fitted motion model, its
    cluster centres (eq. 4.8: the training take's own gestures, as its hand holds them)."""
    from common.gestures import GESTURES, gesture_pose

    poses = [gesture_pose(g) for g in GESTURES]
    centres = getattr(dynamics, "centers_", None)
    if centres is not None:
        poses.extend(np.asarray(centres, dtype=np.float64).reshape(-1, NUM_DOF))
    return np.stack(poses)


# the search's box about a motion model's training poses: the hull of its cluster
# centres widened by LIMIT_SPREAD of the poses' standard deviations, within the soft limits
LIMIT_SPREAD = 2.0


def search_limits(dynamics=None) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (21,) the finger angles' box of the search: Table 3.1's soft
    limits, narrowed where ``dynamics`` is a fitted motion model to the range its
    training poses span (``LIMIT_SPREAD``)."""
    lower, upper = SOFT_LOWER[_ANGLES].copy(), SOFT_UPPER[_ANGLES].copy()
    fitted = _training_range(dynamics)
    if fitted is not None:
        c, sd = fitted[0][:, _ANGLES], np.sqrt(fitted[1][_ANGLES])
        lower = np.clip(c.min(axis=0) - LIMIT_SPREAD * sd, lower, upper)
        upper = np.clip(c.max(axis=0) + LIMIT_SPREAD * sd, lower, upper)
    return lower, upper


def _with_jumps(x: np.ndarray, jumps: np.ndarray, cand: np.ndarray, group: np.ndarray):
    """``cand`` and ``group`` with the first round's jumps added: each digit of ``x``
    set to its angles in each of ``jumps`` (a candidate of that digit's group), each
    pair of neighbouring fingers together, and all five digits at once (these two
    of group -1)."""
    extra, extra_group = [], []
    for g, dofs in enumerate(GROUPS[:_DIGITS]):
        block = np.repeat(x[None], len(jumps), axis=0)
        block[:, dofs] = jumps[:, dofs]
        extra.append(block)
        extra_group.append(np.full(len(jumps), g))
    for dofs in _PAIRS + (_FINGERS,):  # whole-hand candidates: they compete as the round's single best
        block = np.repeat(x[None], len(jumps), axis=0)
        block[:, dofs] = jumps[:, dofs]
        extra.append(block)
        extra_group.append(np.full(len(jumps), -1))
    return np.concatenate([cand, *extra]), np.concatenate([group, *extra_group])


def refine(evaluate, pose: np.ndarray, used: np.ndarray, rng: np.random.Generator,
           rounds: int = ROUNDS, distances: np.ndarray | None = None,
           prototypes: np.ndarray | None = None,
           limits: tuple[np.ndarray, np.ndarray] | None = None,
           prior: Callable[[np.ndarray], np.ndarray] | None = None) -> Refined:
    """The local search of this module's docstring about ``pose`` (27,).

    ``evaluate``: (N, 27) float32 -> (C, N) distances for the frame the
    evaluator holds; ``used`` (C,) bool: the cameras whose distances count;
    ``distances`` (C,): the pose's own, where known (else evaluated with the
    first round's candidates); ``prototypes`` (K, 27): hand poses whose digits
    the first round also jumps to (``_with_jumps``; their global pose and palm
    fold are not used); ``limits``: the finger angles' box (default: the soft
    limits); ``prior``: poses (N, 27) -> (N,), added to the summed distance of
    every pose it compares (``GesturePrior``, ``KeypointTerm``, ``summed_terms``).
    """
    x = np.array(pose, dtype=np.float64)
    if x.shape != (NUM_DOF,):
        raise ValueError(f"pose: expected shape ({NUM_DOF},), got {x.shape}")
    used = np.asarray(used, dtype=bool)
    if distances is None:
        distances = np.asarray(evaluate(x[None].astype(np.float32)))[:, 0]
    d_x = np.array(distances, dtype=np.float64).reshape(-1)
    def objective(d, poses):
        s = _summed(d, used)
        return s if prior is None else s + prior(poses)

    before = s_x = float(objective(d_x[:, None], x[None])[0])
    if not np.isfinite(s_x):
        return Refined(x, d_x, before, s_x)  # no distance to search by (a camera did not answer)
    per = SAMPLES
    lower, upper = (SOFT_LOWER[_ANGLES], SOFT_UPPER[_ANGLES]) if limits is None else limits
    jumps = None if prototypes is None else np.asarray(prototypes, dtype=np.float64).reshape(-1, NUM_DOF)
    for r in range(rounds):
        step = STEP * 0.5 ** r
        cand = np.repeat(x[None], len(GROUPS) * per, axis=0)
        group = np.repeat(np.arange(len(GROUPS)), per)  # each candidate's group; -1: a whole hand
        for g, dofs in enumerate(GROUPS):
            block = cand[g * per:(g + 1) * per]
            block[:, dofs] += rng.standard_normal((per, len(dofs))) * step[list(dofs)]
        if r == 0 and jumps is not None and len(jumps):
            cand, group = _with_jumps(x, jumps, cand, group)
        np.clip(cand[:, _ANGLES], lower, upper, out=cand[:, _ANGLES])
        cand[:, PALM_FOLD] = x[PALM_FOLD]
        d = np.asarray(evaluate(cand.astype(np.float32)), dtype=np.float64)
        s = objective(d, cand)
        # each group's best step, where it gains
        combined = x.copy()
        gained = False
        for g, dofs in enumerate(GROUPS):
            mine = np.flatnonzero(group == g)
            j = int(mine[np.argmin(s[mine])])
            if s[j] < s_x:
                combined[list(dofs)] = cand[j, list(dofs)]
                gained = True
        if not gained:
            j = int(np.argmin(s))
            if s[j] < s_x:  # a whole hand's jump alone gains
                x, d_x, s_x = cand[j].copy(), d[:, j].copy(), float(s[j])
            continue
        d_c = np.asarray(evaluate(combined[None].astype(np.float32)), dtype=np.float64)
        s_c = float(objective(d_c, combined[None])[0])
        j = int(np.argmin(s))
        if s_c <= s[j]:  # the steps together, or the best one alone
            x, d_x, s_x = combined, d_c[:, 0].copy(), s_c
        else:
            x, d_x, s_x = cand[j].copy(), d[:, j].copy(), float(s[j])
    return Refined(x, d_x, before, s_x)
