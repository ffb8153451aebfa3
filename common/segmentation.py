"""Skin segmentation of colour frames by per-camera RGB histograms (seed Section 3.1).

The seed segments its colour frames with manually trained colour histograms in
RGB, 64 bins a channel, one pair of histograms per camera because every
camera sees the scene under different lighting.  :class:`SkinSegmenter` keeps,
for each camera, the counts of skin and of non-skin pixels per colour bin and
labels a pixel skin where the posterior

    P(skin | bin) = (skin[bin] + a * p) / (skin[bin] + other[bin] + a)

exceeds ``threshold`` (0.5 by default).  ``p`` is the camera's overall skin
fraction and ``a`` (``prior_strength``, a pseudo-count, 0.01 by default) the
weight of that prior: a colour never seen in training falls back to the prior,
which is below one half whenever the hand covers less than half of the training
pixels, so unseen colours stay background.  The weight is kept far below one
count because the smoothing below spreads a bin's count over its neighbours:
a prior of a whole count would outvote the fractional skin evidence there.

Two optional steps make a few training frames generalise:

- ``smoothing`` (1 bin by default): the counts are blurred by a Gaussian of
  this many bins in colour space before the ratio, because shading spreads skin
  over a continuum of colours and held-out frames hit bins between the trained
  ones (on 64-pixel synthetic frames, 4 training frames: IoU 0.83 unsmoothed,
  0.99 smoothed);
- ``median`` (off by default): a ``median x median`` median filter of the mask
  (0 or 1: none) removes isolated pixels that sensor noise pushes across the
  decision boundary, at the cost of structures about a pixel thin, which small
  images' fingertips are (3x3 costs 2 points of IoU on 64-pixel frames).

Background subtraction (``kind`` "background") suits static cameras, whose
background each camera sees unchanged: every camera keeps a background image,
the per-pixel median of its training frames over the pixels their masks call
background (over all pixels where a take has no masks: the hand moves, so each
pixel shows the background most of the time), and labels a pixel hand where a
colour channel differs from the background by more than
``background_threshold`` grey levels.  ``kind`` "both" labels hand only what
both the skin histogram and the background call hand (skin AND foreground),
which keeps a skin-coloured object that was in the background out of the
mask.  The background model knows nothing of colour, so it survives a change
of light that moves skin off its trained colours only if it is trained in that
light: train it on the take's own frames, or on another take of the same
session.

Self-checks (:meth:`SkinSegmenter.check`, :class:`SegmentCheck`): the file keeps
each camera's hand fraction in its training masks (the least, mean and most of
a frame's pixels that were hand), and a segmented frame is implausible when

- its hand fraction leaves ``[LOW_FACTOR * least, max(HIGH_FACTOR * most,
  most + HIGH_SLACK)]`` (the hand of a static rig moves, but does not fill a
  camera twice over: a mask of most of the image is a background taken for
  skin; a camera whose training frames never showed the hand, a background
  model trained on plates, allows ``[0, UNKNOWN_HIGH]``), or
- more than ``UNSUPPORTED_LIMIT`` of its pixels have a colour that the
  histograms have no count for within one bin (skin kinds only): the scene is
  not the one the histograms were trained on, whatever the masks say, or
- its hand fraction leaves ``[SIZE_LOW * p, SIZE_HIGH * p + SIZE_SLACK]``,
  where ``p`` is the share of the camera's pixels that the hand model covers
  at the tracker's last estimate (:func:`projected_fractions`): the hand's own
  size in that camera, however broad the training masks' range (a background
  model trained on plates knows none).  The model ends at the wrist, so the
  bound above allows for a forearm (on the foreign renderer's takes the true
  masks cover 1.05-1.4 times the model's pixels at the true pose); a model
  that covers no pixel of a camera says nothing of it.

Adaptation (off by default; ``phalanx track --adapt-segmenter RATE``):
:meth:`SkinSegmenter.adapt` refits a camera's histograms online from the
tracker's own estimate, as the light drifts during a session.  The pixels at
least ``ADAPT_INSIDE_PX`` inside the hand model's outline at the estimate
count as skin; those more than ``ADAPT_OUTSIDE`` of the image's size outside
it, and outside the image of the forearm beyond the wrist (which the model
lacks), as not (:func:`adaptation_regions`).  Each histogram becomes ``1 -
RATE`` of itself plus ``RATE`` of the frame's, scaled to its own total, so
the prior and the counts' scale stay those of training and old evidence
fades geometrically.  The risk is drift: an estimate off the hand teaches
the histograms background as skin, which makes the next masks worse and the
next estimate too, so a camera adapts only on frames where the estimate's own
chamfer distance to the camera's mask is at most ``ADAPT_CHAMFER_PX`` and the
frame's checks found its mask plausible; once tracking is lost, adaptation
stops until the estimate fits again.  Background models do not adapt.

Segmenter file (``.npz``, read without pickle), format version 2:

    format_version  ()           int, 2 (version 1 files, the skin fields alone,
                                 are read as kind "skin" without hand fractions)
    kind            ()           str, "skin", "background" or "both"
    bins            ()           int, 64
    cameras         (C,)         str, camera names
    median          ()           int, 0, 1 or an odd number >= 3
    hand_fraction   (C, 3)       float in [0, 1], per camera the least, mean and
                                 most share of a training frame's pixels that
                                 were hand (over frames that showed it; a row
                                 of NaN: none did)
  kinds "skin" and "both":
    skin            (C, 64, 64, 64) int, skin counts, indexed [r, g, b] >> 2
    other           (C, 64, 64, 64) int, non-skin counts
    threshold       ()           float in (0, 1)
    prior_strength  ()           float >= 0
    smoothing       ()           float >= 0, bins
  kinds "background" and "both":
    background      (C, H, W, 3) uint8, each camera's background image (BGR)
    background_threshold ()      float > 0, grey levels

A render worker that segments its cameras' colour frames itself gets the
segmenter's decision tables (:class:`SkinTables`, :meth:`SkinSegmenter.decision_tables`)
in CONFIGURE; both sides predict with :func:`apply_table`.  A background model
does not travel that way (CONFIGURE carries colour tables only): a segmenter of
kind "background" or "both" segments on the coordinator
(``--segment-on coordinator``).

Training masks of rgb sequences live beside the frames in
``masks/<camera>/NNNNNN.png`` (8-bit, nonzero = hand), the layout
``phalanx synth --kind rgb`` writes.
"""
from __future__ import annotations

import io
import os
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence as SequenceOf
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .atomic import atomic_write_bytes
from .errors import FormatError
from .file_kinds import SEGMENTER, describe_npz
from .sequence import FRAME_DIGITS, Sequence, check_array, load_npz, read_png

FORMAT_VERSION = 2
BINS = 64
_SHIFT = 2  # 256 levels / 64 bins
MASKS_DIR = "masks"
KINDS = ("skin", "background", "both")
_COMMON_KEYS = ("kind", "bins", "cameras", "median", "hand_fraction")
_SKIN_KEYS = ("skin", "other", "threshold", "prior_strength", "smoothing")
_BACKGROUND_KEYS = ("background", "background_threshold")
# the plausible hand fraction of a segmented frame, relative to the training masks'
LOW_FACTOR = 0.25
HIGH_FACTOR = 2.0
HIGH_SLACK = 0.05
# the largest plausible share of a frame's pixels whose colour the histograms never met
UNSUPPORTED_LIMIT = 0.25
# the most of a camera's image a hand of unknown size may plausibly cover
UNKNOWN_HIGH = 0.5
# the plausible hand fraction relative to the share p of the camera's pixels
# that the hand model covers at the last estimate: [SIZE_LOW p, SIZE_HIGH p + SIZE_SLACK]
SIZE_LOW = 0.4
SIZE_HIGH = 2.0
SIZE_SLACK = 0.01


def _bin_index(image: np.ndarray) -> np.ndarray:
    """Flat histogram index r * 64^2 + g * 64 + b of every pixel of a BGR image."""
    q = (image >> _SHIFT).astype(np.int64)
    return (q[..., 2] * BINS + q[..., 1]) * BINS + q[..., 0]


def _check_image(camera: str, image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"camera {camera!r}: expected an (H, W, 3) BGR uint8 image, "
                         f"got shape {a.shape} dtype {a.dtype}")
    return a


def _check_median(median: int) -> int:
    if isinstance(median, bool) or not isinstance(median, (int, np.integer)) or median < 0 \
            or (median > 1 and median % 2 == 0):
        raise ValueError(f"median: expected 0, 1 or an odd filter size >= 3, got {median!r}")
    return int(median)


def apply_table(table: np.ndarray, median: int, image: np.ndarray) -> np.ndarray:
    """Skin mask (H, W) bool of a checked BGR uint8 image from one camera's decision table.

    ``table`` holds P(skin | bin) > threshold for every bin (64^3 entries, any
    shape, indexed [r, g, b] >> 2); the one function behind every prediction,
    on the coordinator and on a render worker alike.
    """
    mask = table.reshape(-1)[_bin_index(image)]
    if median > 1:
        mask = cv2.medianBlur(mask.astype(np.uint8), median).astype(bool)
    return mask


@dataclass(frozen=True)
class SkinTables:
    """The decision side of a :class:`SkinSegmenter`: per camera, skin or not for every colour bin.

    This is what a render worker needs to segment colour frames itself (it
    travels in CONFIGURE, ``common.protocol``): the tables are the segmenter's
    own thresholded posteriors, so a worker's masks equal the coordinator's bit
    for bit, whatever its SciPy.  ``tables`` is (C, 64, 64, 64) bool indexed
    [r, g, b] >> 2, one table per name of ``cameras``.
    """

    cameras: tuple[str, ...]
    tables: np.ndarray
    median: int = 0

    def __post_init__(self) -> None:
        t = np.asarray(self.tables)
        expected = (len(self.cameras), BINS, BINS, BINS)
        if t.shape != expected:
            raise ValueError(f"tables: expected shape {expected}, got {t.shape}")
        if len(set(self.cameras)) != len(self.cameras) or not all(self.cameras):
            raise ValueError(f"cameras: expected unique non-empty camera names, got {list(self.cameras)}")
        object.__setattr__(self, "median", _check_median(self.median))
        object.__setattr__(self, "tables", t if t.dtype == bool else t != 0)

    def select(self, cameras: SequenceOf[str]) -> "SkinTables":
        """The tables of ``cameras`` only, in that order."""
        idx = [self._index(c) for c in cameras]
        return SkinTables(tuple(cameras), self.tables[idx], self.median)

    def decision_tables(self, cameras: SequenceOf[str] | None = None) -> "SkinTables":
        """As :meth:`SkinSegmenter.decision_tables`: these tables, of ``cameras`` (all by default)."""
        return self if cameras is None else self.select(cameras)

    def _index(self, camera: str) -> int:
        try:
            return self.cameras.index(camera)
        except ValueError:
            raise ValueError(f"skin tables have no camera {camera!r}; they hold {list(self.cameras)}") from None

    def predict(self, camera: str, image: np.ndarray) -> np.ndarray:
        """Skin mask (H, W) bool of one BGR uint8 frame of ``camera``, as :meth:`SkinSegmenter.predict`."""
        return apply_table(self.tables[self._index(camera)], self.median, _check_image(camera, image))


@dataclass(frozen=True)
class MaskScore:
    """Agreement of predicted and true masks over some frames of one camera."""

    pixels: int
    correct: int
    intersection: int
    union: int

    @property
    def accuracy(self) -> float:
        return self.correct / self.pixels if self.pixels else float("nan")

    @property
    def iou(self) -> float:
        # two empty masks agree perfectly
        return self.intersection / self.union if self.union else 1.0

    def __add__(self, other: "MaskScore") -> "MaskScore":
        return MaskScore(self.pixels + other.pixels, self.correct + other.correct,
                         self.intersection + other.intersection, self.union + other.union)

    @classmethod
    def of(cls, predicted: np.ndarray, truth: np.ndarray) -> "MaskScore":
        p, t = np.asarray(predicted, bool), np.asarray(truth, bool)
        if p.shape != t.shape:
            raise ValueError(f"mask shapes differ: {p.shape} vs {t.shape}")
        return cls(int(p.size), int(np.count_nonzero(p == t)), int(np.count_nonzero(p & t)),
                   int(np.count_nonzero(p | t)))


def _uses_skin(kind: str) -> bool:
    return kind in ("skin", "both")


def _uses_background(kind: str) -> bool:
    return kind in ("background", "both")


@dataclass(frozen=True)
class FrameCheck:
    """Whether one camera's segmented frame is plausible (:meth:`SkinSegmenter.check`)."""

    camera: str
    frame: int
    fraction: float  # share of the camera's pixels segmented as hand
    low: float  # the plausible range of ``fraction``
    high: float
    unsupported: float  # share of pixels of colours the histograms never met; nan without histograms
    # share of the camera's pixels the hand model covers at the last estimate
    # (projected_fractions); nan: not known, or the model covers none
    projected: float = float("nan")

    @property
    def fraction_plausible(self) -> bool:
        return self.low <= self.fraction <= self.high

    @property
    def size_range(self) -> tuple[float, float]:
        """The hand fraction the model's projected size allows; (0, 1) where it is not known."""
        if not self.projected > 0:  # nan or 0
            return 0.0, 1.0
        return SIZE_LOW * self.projected, min(1.0, SIZE_HIGH * self.projected + SIZE_SLACK)

    @property
    def size_plausible(self) -> bool:
        low, high = self.size_range
        return low <= self.fraction <= high

    @property
    def colours_plausible(self) -> bool:
        return not self.unsupported > UNSUPPORTED_LIMIT  # nan: nothing to say

    @property
    def plausible(self) -> bool:
        return self.fraction_plausible and self.colours_plausible and self.size_plausible

    def describe(self) -> str:
        """What is wrong, in one clause (or what was measured, when nothing is)."""
        parts = []
        if not self.fraction_plausible:
            parts.append(f"{100 * self.fraction:.1f}% of its pixels segmented as hand (plausible "
                         f"{100 * self.low:.1f}-{100 * self.high:.1f}% from the training masks)")
        if not self.colours_plausible:
            parts.append(f"{100 * self.unsupported:.1f}% of its pixels of colours the histograms never met "
                         f"(at most {100 * UNSUPPORTED_LIMIT:.0f}%)")
        if not self.size_plausible:
            low, high = self.size_range
            what = "" if parts and not self.fraction_plausible else \
                f"{100 * self.fraction:.1f}% of its pixels segmented as hand where "
            parts.append(f"{what}the hand model at the last estimate covers {100 * self.projected:.1f}% "
                         f"(plausible {100 * low:.1f}-{100 * high:.1f}% from the hand's projected size)")
        if not parts:
            parts.append(f"{100 * self.fraction:.1f}% hand pixels")
        return " and ".join(parts)


class SkinSegmenter:
    """Per-camera skin / non-skin RGB histograms with 64 bins a channel, a
    per-camera background model, or both (``kind``; module docstring)."""

    def __init__(self, threshold: float = 0.5, prior_strength: float = 0.01, smoothing: float = 1.0,
                 median: int = 0, kind: str = "skin", background_threshold: float = 30.0) -> None:
        if kind not in KINDS:
            raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
        if not (0.0 < float(threshold) < 1.0):
            raise ValueError(f"threshold: expected a probability in (0, 1), got {threshold!r}")
        if not (float(prior_strength) >= 0.0 and np.isfinite(prior_strength)):
            raise ValueError(f"prior_strength: expected a finite number >= 0, got {prior_strength!r}")
        if not (float(smoothing) >= 0.0 and np.isfinite(smoothing)):
            raise ValueError(f"smoothing: expected a finite number of bins >= 0, got {smoothing!r}")
        if not (float(background_threshold) > 0.0 and np.isfinite(background_threshold)):
            raise ValueError(f"background_threshold: expected a positive number of grey levels, "
                             f"got {background_threshold!r}")
        self.kind = kind
        self.threshold = float(threshold)
        self.prior_strength = float(prior_strength)
        self.smoothing = float(smoothing)
        self.median = _check_median(median)
        self.background_threshold = float(background_threshold)
        self.skin: dict[str, np.ndarray] = {}
        self.other: dict[str, np.ndarray] = {}
        # each camera's background image (H, W, 3) uint8; built from _plates by check_trained
        self.background: dict[str, np.ndarray] = {}
        self._plates: dict[str, list[tuple[np.ndarray, np.ndarray | None]]] = {}
        # each camera's (least, mean, most) hand fraction of its training masks
        self.hand_fraction: dict[str, np.ndarray] = {}
        self._fractions: dict[str, list[float]] = {}
        self._cameras: list[str] = []
        # decision tables are derived from the counts; rebuilt lazily after every change
        self._lut: dict[str, np.ndarray] = {}
        self._support: dict[str, np.ndarray] = {}
        self.source: str | None = None  # the file it was loaded from, for error messages

    # ----------------------------------------------------------------- training

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self._cameras)

    def _where(self) -> str:
        return f"{self.source}: " if self.source else ""

    def _note_camera(self, camera: str) -> None:
        if camera not in self._cameras:
            self._cameras.append(camera)

    def add(self, camera: str, image: np.ndarray, mask: np.ndarray) -> None:
        """Count one training frame: ``image`` (H, W, 3) BGR uint8, ``mask`` (H, W), True = skin."""
        img = _check_image(camera, image)
        m = np.asarray(mask)
        if m.shape != img.shape[:2]:
            raise ValueError(f"camera {camera!r}: mask shape {m.shape} does not match image {img.shape[:2]}")
        m = m.astype(bool)
        self._note_camera(camera)
        if m.any():  # a frame without the hand (a plate) says nothing of its size
            self._fractions.setdefault(camera, []).append(float(m.mean()))
        if _uses_background(self.kind):
            self._add_plate(camera, img, m)
        if not _uses_skin(self.kind):
            return
        idx = _bin_index(img)
        n = BINS ** 3
        skin = np.bincount(idx[m], minlength=n)
        other = np.bincount(idx[~m], minlength=n)
        if camera not in self.skin:
            self.skin[camera] = np.zeros(n, dtype=np.int64)
            self.other[camera] = np.zeros(n, dtype=np.int64)
        self.skin[camera] += skin
        self.other[camera] += other
        self._lut.pop(camera, None)
        self._support.pop(camera, None)

    def add_frame(self, camera: str, image: np.ndarray) -> None:
        """A training frame without a mask, for the background model alone: the
        background is then the per-pixel median over such frames."""
        if _uses_skin(self.kind):
            raise ValueError(f"camera {camera!r}: a {self.kind!r} segmenter trains on frames with masks")
        img = _check_image(camera, image)
        self._note_camera(camera)
        self._add_plate(camera, img, None)

    def _add_plate(self, camera: str, img: np.ndarray, mask: np.ndarray | None) -> None:
        plates = self._plates.setdefault(camera, [])
        if plates and plates[0][0].shape != img.shape:
            raise ValueError(f"camera {camera!r}: frame size {img.shape[1]}x{img.shape[0]} differs from its "
                             f"first training frame's {plates[0][0].shape[1]}x{plates[0][0].shape[0]}")
        plates.append((img, mask))
        self.background.pop(camera, None)

    def fit(self, frames_by_camera: Mapping[str, Iterable[tuple[np.ndarray, np.ndarray]]]) -> "SkinSegmenter":
        """Count every (image BGR uint8, mask bool) pair of every camera; returns self."""
        for camera, pairs in frames_by_camera.items():
            count = 0
            for image, mask in pairs:
                self.add(camera, image, mask)
                count += 1
            if count == 0:
                raise ValueError(f"camera {camera!r}: no training frames")
        self.check_trained()
        return self

    def check_trained(self) -> None:
        """Raise unless every camera can be segmented; builds the background
        images and the hand fractions of what was added."""
        if not self.cameras:
            raise ValueError("segmenter has no training frames for any camera")
        for camera in self.cameras:
            if _uses_skin(self.kind):
                if camera not in self.skin:
                    raise ValueError(f"camera {camera!r}: no training frames with masks for its histograms")
                if self.skin[camera].sum() == 0 or self.other[camera].sum() == 0:
                    which = "skin" if self.skin[camera].sum() == 0 else "non-skin"
                    raise ValueError(f"camera {camera!r}: the training masks hold no {which} pixels, "
                                     f"so its histogram cannot separate the two")
            if _uses_background(self.kind) and camera not in self.background:
                self.background[camera] = _median_background(self._plates[camera])
        for camera, fractions in self._fractions.items():
            f = np.asarray(fractions)
            self.hand_fraction[camera] = np.array([f.min(), f.mean(), f.max()])

    # ---------------------------------------------------------------- prediction

    def probability(self, camera: str) -> np.ndarray:
        """P(skin | bin) as a (64, 64, 64) float64 table indexed [r, g, b] >> 2."""
        skin, other = self._counts(camera)
        s = skin.reshape(BINS, BINS, BINS).astype(np.float64)
        o = other.reshape(BINS, BINS, BINS).astype(np.float64)
        total_s, total_o = s.sum(), o.sum()
        if self.smoothing > 0:
            from scipy import ndimage

            s = ndimage.gaussian_filter(s, self.smoothing, mode="constant")
            o = ndimage.gaussian_filter(o, self.smoothing, mode="constant")
        prior = total_s / max(total_s + total_o, 1.0)
        denom = s + o + self.prior_strength
        with np.errstate(invalid="ignore", divide="ignore"):
            p = (s + self.prior_strength * prior) / denom
        # no counts and no prior weight: nothing says skin
        return np.where(denom > 0, p, 0.0)

    def _missing(self, camera: str) -> ValueError:
        return ValueError(f"{self._where()}segmenter has no histograms for camera {camera!r}; "
                          f"it was trained for {list(self.cameras)}")

    def _counts(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        if camera not in self.skin:
            if camera in self.cameras:
                raise ValueError(f"{self._where()}a {self.kind!r} segmenter has no colour histograms")
            raise self._missing(camera)
        return self.skin[camera], self.other[camera]

    def _table(self, camera: str) -> np.ndarray:
        lut = self._lut.get(camera)
        if lut is None:
            lut = (self.probability(camera) > self.threshold).reshape(-1)
            self._lut[camera] = lut
        return lut

    def _background_of(self, camera: str, image: np.ndarray) -> np.ndarray:
        bg = self.background.get(camera)
        if bg is None:
            if camera not in self.cameras:
                raise self._missing(camera)
            raise ValueError(f"camera {camera!r}: the background model is not built yet (check_trained)")
        if bg.shape != image.shape:
            raise ValueError(f"{self._where()}camera {camera!r}: the background model is "
                             f"{bg.shape[1]}x{bg.shape[0]} pixels, the frame {image.shape[1]}x{image.shape[0]}")
        return bg

    def foreground(self, camera: str, image: np.ndarray) -> np.ndarray:
        """(H, W) bool: where a colour channel of the frame differs from the camera's
        background by more than ``background_threshold`` grey levels."""
        img = _check_image(camera, image)
        bg = self._background_of(camera, img)
        diff = np.abs(img.astype(np.int16) - bg.astype(np.int16)).max(axis=2)
        return diff > self.background_threshold

    def predict(self, camera: str, image: np.ndarray) -> np.ndarray:
        """Hand mask (H, W) bool of one BGR uint8 frame of ``camera``."""
        img = _check_image(camera, image)
        if self.kind == "skin":
            return apply_table(self._table(camera), self.median, img)
        if camera not in self.cameras:
            raise self._missing(camera)
        mask = self.foreground(camera, img)
        if self.kind == "both":
            mask &= apply_table(self._table(camera), 0, img)
        if self.median > 1:
            mask = cv2.medianBlur(mask.astype(np.uint8), self.median).astype(bool)
        return mask

    def decision_tables(self, cameras: SequenceOf[str] | None = None) -> "SkinTables":
        """What :meth:`predict` needs of ``cameras`` (all by default), for a render worker."""
        if self.kind != "skin":
            raise ValueError(f"{self._where()}a {self.kind!r} segmenter cannot segment on the render workers "
                             f"(they are sent skin colour tables only, not a background model): track with "
                             f"--segment-on coordinator")
        cams = self.cameras if cameras is None else tuple(cameras)
        tables = np.stack([self._table(c).reshape(BINS, BINS, BINS) for c in cams]) if cams else \
            np.zeros((0, BINS, BINS, BINS), dtype=bool)
        return SkinTables(tuple(cams), tables, self.median)

    # ---------------------------------------------------------------- adaptation

    def adapt(self, camera: str, image: np.ndarray, skin: np.ndarray, other: np.ndarray, rate: float) -> bool:
        """Blend one frame's colours into ``camera``'s histograms (module docstring,
        "Adaptation"): the pixels of ``skin`` (H, W) bool as skin, those of ``other``
        as not, each histogram becoming ``(1 - rate)`` of itself plus ``rate`` of the
        frame's, scaled to the histogram's own total.  False (and nothing changed)
        where either set of pixels is empty."""
        img = _check_image(camera, image)
        if not (0.0 < float(rate) <= 1.0):
            raise ValueError(f"rate: expected a share in (0, 1], got {rate!r}")
        s_counts, o_counts = self._counts(camera)
        skin, other = np.asarray(skin, dtype=bool), np.asarray(other, dtype=bool)
        if skin.shape != img.shape[:2] or other.shape != img.shape[:2]:
            raise ValueError(f"camera {camera!r}: region shapes {skin.shape}, {other.shape} do not match "
                             f"the image {img.shape[:2]}")
        if not skin.any() or not other.any():
            return False
        idx = _bin_index(img)
        n = BINS ** 3
        for counts, region, store in ((s_counts, skin, self.skin), (o_counts, other, self.other)):
            seen = np.bincount(idx[region], minlength=n).astype(np.float64)
            total = float(counts.sum())
            store[camera] = (1.0 - rate) * counts + rate * total / seen.sum() * seen
        self._lut.pop(camera, None)
        self._support.pop(camera, None)
        return True

    def prepare(self, cameras: SequenceOf[str] | None = None, checks: bool = True) -> None:
        """Build the decision tables (and, with ``checks``, the colour supports) of
        ``cameras`` (all by default) now, so that a live source's first frame is not
        held up by them."""
        if not _uses_skin(self.kind):
            return
        for camera in (self.cameras if cameras is None else cameras):
            self._table(camera)
            if checks:
                self.support(camera)

    # ------------------------------------------------------------------ checks

    def support(self, camera: str) -> np.ndarray:
        """(64^3,) bool: colour bins within one bin of a bin the histograms counted."""
        sup = self._support.get(camera)
        if sup is None:
            skin, other = self._counts(camera)
            seen = ((skin + other) > 0).reshape(BINS, BINS, BINS)
            from scipy import ndimage

            sup = ndimage.maximum_filter(seen, size=3, mode="constant").reshape(-1)
            self._support[camera] = sup
        return sup

    def fraction_range(self, camera: str) -> tuple[float, float]:
        """The plausible range of a frame's hand fraction (module docstring);
        (0, ``UNKNOWN_HIGH``) for a camera whose training frames never showed
        the hand (plates, frames without masks, format 1 files)."""
        hf = self.hand_fraction.get(camera)
        if hf is None or not np.all(np.isfinite(hf)):
            return 0.0, UNKNOWN_HIGH
        least, _, most = (float(v) for v in hf)
        return LOW_FACTOR * least, min(1.0, max(HIGH_FACTOR * most, most + HIGH_SLACK))

    def check(self, camera: str, image: np.ndarray, mask: np.ndarray, frame: int = -1) -> FrameCheck:
        """How plausible ``mask``, this segmenter's mask of ``image``, is (module docstring)."""
        img = _check_image(camera, image)
        low, high = self.fraction_range(camera)
        unsupported = float("nan")
        if _uses_skin(self.kind):
            unsupported = 1.0 - float(self.support(camera)[_bin_index(img)].mean())
        return FrameCheck(camera, int(frame), float(np.asarray(mask).mean()), low, high, unsupported)

    # ------------------------------------------------------------------- files

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the segmenter file (compressed: most of the 64^3 bins are empty)."""
        if not self.cameras:
            raise ValueError("segmenter has no cameras: train it before saving")
        self.check_trained()
        cams = self.cameras
        arrays = {
            "format_version": np.int64(FORMAT_VERSION),
            "kind": np.array(self.kind),
            "bins": np.int64(BINS),
            "cameras": np.array(cams, dtype=str),
            "median": np.int64(self.median),
            "hand_fraction": np.stack([self.hand_fraction.get(c, np.full(3, np.nan)) for c in cams]),
        }
        if _uses_skin(self.kind):
            arrays.update({
                # adapted counts are fractional: the file keeps them to the nearest count
                "skin": _whole(np.stack([self.skin[c] for c in cams])).reshape(len(cams), BINS, BINS, BINS),
                "other": _whole(np.stack([self.other[c] for c in cams])).reshape(len(cams), BINS, BINS, BINS),
                "threshold": np.float64(self.threshold),
                "prior_strength": np.float64(self.prior_strength),
                "smoothing": np.float64(self.smoothing),
            })
        if _uses_background(self.kind):
            shapes = {self.background[c].shape for c in cams}
            if len(shapes) != 1:
                raise ValueError(f"background: the cameras' images differ in size ({sorted(shapes)}); "
                                 f"one file holds one rig's size")
            arrays["background"] = np.stack([self.background[c] for c in cams])
            arrays["background_threshold"] = np.float64(self.background_threshold)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "SkinSegmenter":
        """Read a segmenter file; every defect is a FormatError naming the file and field."""
        p = os.fspath(path)
        version = int(check_array(load_npz(p, ("format_version",), kind=SEGMENTER), "format_version", (), p, "int"))
        if version not in (1, FORMAT_VERSION):
            raise FormatError(p, "format_version", f"expected 1 or {FORMAT_VERSION}, got {version}")
        if version == 1:
            a = load_npz(p, ("bins", "cameras", "median") + _SKIN_KEYS, kind=SEGMENTER)
            kind = "skin"
        else:
            kind = str(check_array(load_npz(p, ("kind",), kind=SEGMENTER), "kind", (), p, "str"))
            if kind not in KINDS:
                other = describe_npz((), kind)
                if other is not None:
                    raise FormatError(p, None, f"{other}, not {SEGMENTER}")
                raise FormatError(p, "kind", f"expected one of {list(KINDS)}, got {kind!r}")
            a = load_npz(p, _COMMON_KEYS + (_SKIN_KEYS if _uses_skin(kind) else ())
                         + (_BACKGROUND_KEYS if _uses_background(kind) else ()), kind=SEGMENTER)
        bins = check_array(a, "bins", (), p, "int")
        if int(bins) != BINS:
            raise FormatError(p, "bins", f"expected {BINS} bins a channel, got {int(bins)}")
        cams = check_array(a, "cameras", (None,), p, "str")
        names = [str(c) for c in cams]
        if not names or len(set(names)) != len(names) or not all(names):
            raise FormatError(p, "cameras", f"expected unique non-empty camera names, got {names}")
        C = len(names)
        kw: dict = {"kind": kind, "median": int(check_array(a, "median", (), p, "int"))}
        counts = {}
        if _uses_skin(kind):
            for key in ("skin", "other"):
                arr = check_array(a, key, (C, BINS, BINS, BINS), p, "int")
                if np.any(arr < 0):
                    raise FormatError(p, key, "counts must be non-negative")
                counts[key] = arr.astype(np.int64)
            for key in ("threshold", "prior_strength", "smoothing"):
                kw[key] = float(check_array(a, key, (), p, "float", finite=True))
        background = None
        if _uses_background(kind):
            background = check_array(a, "background", (C, None, None, 3), p, "int")
            if background.dtype != np.uint8:
                raise FormatError(p, "background", f"expected uint8 grey levels, got dtype {background.dtype}")
            kw["background_threshold"] = float(check_array(a, "background_threshold", (), p, "float",
                                                           finite=True))
        fractions = None
        if version > 1:
            fractions = check_array(a, "hand_fraction", (C, 3), p, "float").astype(np.float64)
            known = np.isfinite(fractions).all(axis=1)
            if not np.all(known | np.isnan(fractions).all(axis=1)):
                raise FormatError(p, "hand_fraction", "expected a row of three numbers or of three NaN a camera")
            k = fractions[known]
            if np.any(k < 0) or np.any(k > 1) or np.any(np.diff(k, axis=1) < 0):
                raise FormatError(p, "hand_fraction", "expected least <= mean <= most, each in [0, 1]")
        try:
            seg = cls(**kw)
        except ValueError as e:
            field = str(e).split(":", 1)[0]
            raise FormatError(p, field, str(e).split(": ", 1)[-1]) from None
        for i, cam in enumerate(names):
            seg._cameras.append(cam)
            if counts:
                seg.skin[cam] = counts["skin"][i].reshape(-1)
                seg.other[cam] = counts["other"][i].reshape(-1)
            if background is not None:
                seg.background[cam] = np.ascontiguousarray(background[i])
            if fractions is not None and np.isfinite(fractions[i]).all():
                seg.hand_fraction[cam] = fractions[i]
        seg.source = p
        return seg


def _whole(counts: np.ndarray) -> np.ndarray:
    """Counts as int64, fractional ones (adapted histograms) to the nearest whole count."""
    return counts if counts.dtype.kind in "iu" else np.rint(counts).astype(np.int64)


def _median_background(plates: SequenceOf[tuple[np.ndarray, np.ndarray | None]]) -> np.ndarray:
    """Per-pixel median of the frames' background pixels (their masks' False);
    a pixel that is hand in every masked frame takes the median of all frames."""
    stack = np.stack([img for img, _ in plates]).astype(np.float32)
    plain = np.median(stack, axis=0)
    if all(m is None for _, m in plates):
        return np.clip(np.rint(plain), 0, 255).astype(np.uint8)
    hand = np.stack([np.zeros(img.shape[:2], bool) if m is None else m for img, m in plates])
    masked = np.where(hand[..., None], np.nan, stack)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels: handled below
        med = np.nanmedian(masked, axis=0)
    med = np.where(np.isnan(med), plain, med)
    return np.clip(np.rint(med), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ sequences


def mask_path(seq: Sequence, camera: str, frame: int) -> Path:
    """Where the true mask of ``camera`` at ``frame`` lives: ``masks/<camera>/NNNNNN.png``."""
    return seq.root / MASKS_DIR / camera / f"{int(frame):0{FRAME_DIGITS}d}.png"


def read_mask(seq: Sequence, camera: str, frame: int) -> np.ndarray:
    """The training mask (H, W) bool of ``camera`` at ``frame``, True = hand."""
    path = mask_path(seq, camera, frame)
    image = read_png(path, cv2.IMREAD_GRAYSCALE, "mask",
                     missing="missing mask (rgb training sequences need masks/<camera>/NNNNNN.png)")
    w, h = seq.info.image_size
    if image.shape != (h, w):
        raise FormatError(path, None, f"expected mask size {w}x{h} (WxH) from sequence.toml, "
                                      f"got {image.shape[1]}x{image.shape[0]}")
    return image != 0


def write_mask(root: str | os.PathLike[str], camera: str, frame: int, mask: np.ndarray,
               write=atomic_write_bytes) -> Path:
    """Write a training mask in the layout :func:`read_mask` reads (``write``:
    a staged ``SequenceWriter``'s ``write_bytes`` inside ``staged_sequence``)."""
    path = Path(root) / MASKS_DIR / camera / f"{int(frame):0{FRAME_DIGITS}d}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", np.where(np.asarray(mask) != 0, 255, 0).astype(np.uint8))
    if not ok:
        raise RuntimeError(f"OpenCV failed to encode the mask of frame {frame} of {camera!r} as PNG")
    write(path, buf.tobytes())
    return path


def _rgb_sequence(seq: Sequence, purpose: str) -> None:
    if seq.info.kind != "rgb":
        raise ValueError(f"{seq.root}: kind is {seq.info.kind!r}; {purpose} needs colour (kind 'rgb') frames")


def has_masks(seq: Sequence) -> bool:
    """Whether the sequence has a ``masks/`` folder of true masks."""
    return (seq.root / MASKS_DIR).is_dir()


def training_frames(seq: Sequence, frames: SequenceOf[int] | None = None,
                    cameras: SequenceOf[str] | None = None) -> dict[str, Iterable[tuple[np.ndarray, np.ndarray]]]:
    """(image, mask) pairs of an rgb sequence for :meth:`SkinSegmenter.fit`, read lazily."""
    _rgb_sequence(seq, "training a segmenter")
    fs = [int(f) for f in (seq.frames if frames is None else frames)]
    cams = seq.info.cameras if cameras is None else tuple(cameras)

    def pairs(cam: str) -> Iterable[tuple[np.ndarray, np.ndarray]]:
        for f in fs:
            yield seq.read_frame(cam, f), read_mask(seq, cam, f)

    return {cam: pairs(cam) for cam in cams}


def score(segmenter: SkinSegmenter, seq: Sequence, frames: SequenceOf[int] | None = None,
          cameras: SequenceOf[str] | None = None) -> dict[str, MaskScore]:
    """Per-camera agreement of the segmenter with the sequence's true masks."""
    out: dict[str, MaskScore] = {}
    for cam, pairs in training_frames(seq, frames, cameras).items():
        total = MaskScore(0, 0, 0, 0)
        for image, mask in pairs:
            total = total + MaskScore.of(segmenter.predict(cam, image), mask)
        out[cam] = total
    return out


def check_segmentable(seq: Sequence, cameras: Iterable[str], segmenter: SkinSegmenter | None) -> None:
    """Fail before any work when :func:`load_silhouettes` would fail on every frame."""
    if seq.info.kind != "rgb":
        return
    if segmenter is None:
        raise ValueError(f"{seq.root}: kind 'rgb' sequence '{seq.info.name}' needs a skin segmenter: "
                         f"pass --segmenter FILE (train one with `phalanx train segmenter SEQ --out FILE`)")
    cams = list(cameras)
    require_cameras(segmenter, cams, f" of {seq.root}")
    w, h = seq.info.image_size
    for cam in cams:
        bg = getattr(segmenter, "background", {}).get(cam)
        if bg is not None and bg.shape[:2] != (h, w):
            where = getattr(segmenter, "source", None) or "the segmenter"
            raise ValueError(f"{where}: the background model of camera {cam!r} is {bg.shape[1]}x{bg.shape[0]} "
                             f"pixels, the frames of {seq.root} {w}x{h}: train it on this rig's frames")


def require_cameras(segmenter: "SkinSegmenter | SkinTables", cameras: Iterable[str], of: str = "") -> None:
    """Raise ValueError naming the segmenter and the cameras it has no histograms for."""
    missing = [c for c in cameras if c not in segmenter.cameras]
    if missing:
        where = getattr(segmenter, "source", None) or "the segmenter"
        raise ValueError(f"{where}: no histograms for camera(s) {missing}{of}; "
                         f"it was trained for {list(segmenter.cameras)}")


def load_colour(seq: Sequence, frame: int, cameras: Iterable[str] | None = None) -> np.ndarray:
    """(C, H, W, 3) BGR uint8 colour frames of ``frame`` of an rgb sequence, for workers that segment."""
    _rgb_sequence(seq, "reading colour frames")
    cams = seq.info.cameras if cameras is None else tuple(cameras)
    w, h = seq.info.image_size
    out = np.empty((len(cams), h, w, 3), dtype=np.uint8)
    for i, cam in enumerate(cams):
        out[i] = _check_image(cam, seq.read_frame(cam, frame))
    return out


def load_silhouettes(seq: Sequence, frame: int, cameras: Iterable[str] | None = None,
                     segmenter: SkinSegmenter | None = None) -> np.ndarray:
    """(C, H, W) bool silhouettes of ``frame`` for either kind of sequence.

    Silhouette sequences are read as they are (a segmenter is not needed and
    is ignored); rgb sequences are segmented camera by camera.
    """
    cams = seq.info.cameras if cameras is None else tuple(cameras)
    if seq.info.kind == "silhouette":
        return seq.read_silhouettes(frame, cams)
    check_segmentable(seq, cams, segmenter)
    w, h = seq.info.image_size
    out = np.empty((len(cams), h, w), dtype=bool)
    for i, cam in enumerate(cams):
        out[i] = segmenter.predict(cam, seq.read_frame(cam, frame))
    return out


def segment_frame(seq: Sequence, frame: int, cameras: SequenceOf[str], segmenter: SkinSegmenter,
                  check: bool = True) -> tuple[np.ndarray, np.ndarray, list[FrameCheck] | None]:
    """Colour frames (C, H, W, 3), their masks (C, H, W) and, with ``check``,
    each camera's :class:`FrameCheck` of ``frame`` of an rgb sequence."""
    colour = load_colour(seq, frame, cameras)
    masks = np.stack([segmenter.predict(cam, colour[i]) for i, cam in enumerate(cameras)])
    checks = [segmenter.check(cam, colour[i], masks[i], frame) for i, cam in enumerate(cameras)] \
        if check else None
    return colour, masks, checks


def model_sdfs(pose: np.ndarray, shape, cameras: SequenceOf, reach: float = 1.0) -> np.ndarray:
    """(C, H, W) float64: the hand model's implicit rendering R (eq. 2.3; < 0
    inside) at ``pose`` (27,) in every camera of ``cameras`` (common.camera.Camera),
    computed within ``reach`` pixels of the model's outline and +inf further out
    (in the box about its primitives, so that small hands in large images cost little)."""
    from .primitives import pose_primitives
    from .render import render_sdf

    prims = pose_primitives(np.asarray(pose, dtype=np.float64)[None], shape, list(cameras))
    out = []
    for c, cam in enumerate(cameras):
        w, h = cam.size
        caps, polys, poly_r = (np.asarray(a[0, c], dtype=np.float64) for a in (prims.caps, prims.polys, prims.poly_r))
        pts = np.concatenate([caps[:, 0:2], caps[:, 2:4], polys.reshape(-1, 2)])
        pad = max(float(caps[:, 4].max()), float(poly_r.max())) + float(reach) + 1.0
        lo = np.clip(np.floor(pts.min(axis=0) - pad), 0, [w, h]).astype(int)
        hi = np.clip(np.ceil(pts.max(axis=0) + pad) + 1, 0, [w, h]).astype(int)
        sdf = np.full((h, w), np.inf)
        if np.all(hi > lo):
            off = lo.astype(np.float64)
            local = caps.copy()
            local[:, 0:2] -= off
            local[:, 2:4] -= off
            sdf[lo[1]:hi[1], lo[0]:hi[0]] = render_sdf(local, polys - off, poly_r, tuple(hi - lo))
        out.append(sdf)
    return np.stack(out)


def projected_fractions(pose: np.ndarray, shape, cameras: SequenceOf) -> np.ndarray:
    """(C,) the share of each camera's pixels that the hand model covers at ``pose``."""
    return (model_sdfs(pose, shape, cameras) < 0).mean(axis=(1, 2))


# adaptation (module docstring): skin at least this many pixels inside the model's
# outline; background beyond this share of the image's larger side outside it (at
# least ADAPT_OUTSIDE_MIN_PX); the most chamfer (px) an estimate may have to teach
ADAPT_INSIDE_PX = 1.0
ADAPT_OUTSIDE = 0.15
ADAPT_OUTSIDE_MIN_PX = 3.0
ADAPT_CHAMFER_PX = 1.5


def adaptation_regions(pose: np.ndarray, shape, cameras: SequenceOf) -> tuple[np.ndarray, np.ndarray]:
    """(skin, other), each (C, H, W) bool: where the model at ``pose`` says skin
    and background for :meth:`SkinSegmenter.adapt` (module docstring)."""
    from .wrist import forearm_cylinder, forearm_outline

    margins = [max(ADAPT_OUTSIDE_MIN_PX, ADAPT_OUTSIDE * max(cam.size)) for cam in cameras]
    sdf = model_sdfs(pose, shape, cameras, reach=max(margins))
    skin = sdf < -ADAPT_INSIDE_PX
    other = np.empty_like(skin)
    cylinder = forearm_cylinder(pose, shape, 0.0)
    for c, cam in enumerate(cameras):
        w, h = cam.size
        other[c] = sdf[c] > margins[c]
        outline = forearm_outline(cylinder, cam)
        if outline is not None:
            arm = np.zeros((h, w), dtype=np.uint8)
            cv2.fillConvexPoly(arm, np.round(np.clip(outline, -1e4, 1e4) * 16).astype(np.int32), 1,
                               lineType=cv2.LINE_8, shift=4)
            other[c] &= arm == 0
    return skin, other


def with_projection(checks: SequenceOf[FrameCheck], projected: SequenceOf[float]) -> list[FrameCheck]:
    """``checks`` judged also against the model's projected size (one fraction a check)."""
    from dataclasses import replace

    if len(checks) != len(projected):
        raise ValueError(f"projected: expected {len(checks)} fractions, one a check, got {len(projected)}")
    return [replace(c, projected=float(p)) for c, p in zip(checks, projected)]


class SegmentationImplausible(ValueError):
    """The masks of a camera stayed implausible for too long and it could not be dropped:
    ``camera``, up to ``frame``, on ``implausible`` of the last ``window`` frames."""

    def __init__(self, message: str, camera: str = "", frame: int = -1, implausible: int = 0,
                 window: int = 0) -> None:
        super().__init__(message)
        self.camera, self.frame, self.implausible, self.window = camera, frame, implausible, window


class SegmentCheck:
    """Watches every camera's :class:`FrameCheck` over the last ``2 * limit`` frames.

    A camera's first implausible frame is logged at once, with the camera and
    the figure (again after a whole window of plausible frames).  Once
    ``limit`` frames of the window are implausible, the camera is dropped
    (left out of the weights from that frame on, logged) if enough others
    remain: at least two and at least half the rig, every one of them
    plausible on this frame; otherwise :class:`SegmentationImplausible` ends
    the run.  :meth:`observe` returns which cameras are still in use.
    """

    def __init__(self, cameras: SequenceOf[str], limit: int, log: Callable[[str], None] = print,
                 source: str | None = None) -> None:
        if limit < 1:
            raise ValueError(f"limit: expected a positive number of frames, got {limit}")
        self.cameras = list(cameras)
        self.limit = int(limit)
        self.window = 2 * self.limit
        self.log = log
        self.source = source or "the segmenter"
        self.history: dict[str, deque[bool]] = {c: deque(maxlen=self.window) for c in self.cameras}
        self.active = np.ones(len(self.cameras), dtype=bool)
        self.dropped: dict[str, int] = {}  # camera: the first frame without it
        self.warned: dict[str, int] = {}  # camera: the frame of its first warning
        self.implausible: dict[str, int] = dict.fromkeys(self.cameras, 0)  # frames judged implausible
        self._warned: set[str] = set()

    def observe(self, checks: SequenceOf[FrameCheck]) -> np.ndarray:
        """Record one frame's checks (at most one a camera, rig order: a live
        frame may lack cameras, whose history waits); the cameras still in use."""
        order = [self.cameras.index(c.camera) if c.camera in self.cameras else -1 for c in checks]
        if -1 in order or order != sorted(set(order)):
            raise ValueError(f"checks: expected cameras of {self.cameras}, each once in that order, "
                             f"got {[c.camera for c in checks]}")
        by_index = dict(zip(order, checks))
        failing = []
        for i, chk in by_index.items():
            if not self.active[i]:
                continue
            h = self.history[chk.camera]
            h.append(chk.plausible)
            if not chk.plausible:
                self.implausible[chk.camera] += 1
            if not chk.plausible and chk.camera not in self._warned:
                self._warned.add(chk.camera)
                self.warned.setdefault(chk.camera, chk.frame)
                self.log(f"warning: camera {chk.camera}, frame {chk.frame}: implausible segmentation, "
                         f"{chk.describe()}; {self.limit} such frames of {self.window} end the run "
                         f"or drop the camera (--segment-check)")
            elif chk.plausible and len(h) == self.window and all(h):
                self._warned.discard(chk.camera)
            if h.count(False) >= self.limit:
                failing.append(i)
        if not failing:
            return self.active.copy()
        rest = [i for i in np.flatnonzero(self.active) if i not in failing]
        enough = len(rest) >= max(2, -(-len(self.cameras) // 2))
        # a camera this frame lacks is as fine as its last frame was
        fine = [by_index[i].plausible if i in by_index else
                (not self.history[self.cameras[i]] or self.history[self.cameras[i]][-1]) for i in rest]
        if enough and all(fine):
            for i in failing:
                chk, h = by_index[i], self.history[by_index[i].camera]
                self.active[i] = False
                self.dropped[chk.camera] = chk.frame
                self.log(f"dropped camera {chk.camera} from frame {chk.frame} on: its segmentation was "
                         f"implausible on {h.count(False)} of its last {len(h)} frames ({chk.describe()}); "
                         f"tracking on with {[self.cameras[j] for j in rest]}")
            return self.active.copy()
        chk = by_index[failing[0]]
        h = self.history[chk.camera]
        raise SegmentationImplausible(
            f"{self.source}: camera {chk.camera}: implausible segmentation on {h.count(False)} of the last "
            f"{len(h)} frames, up to frame {chk.frame} ({chk.describe()}), and too few cameras are left to "
            f"drop it: the segmenter does not fit this take (other light or background?); train one on "
            f"this scene (`phalanx train segmenter`) or a background model (--kind background)",
            chk.camera, chk.frame, h.count(False), len(h))
