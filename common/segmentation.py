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

Segmenter file (``.npz``, read without pickle), format version 1:

    format_version  ()           int, 1
    bins            ()           int, 64
    cameras         (C,)         str, camera names
    skin            (C, 64, 64, 64) int, skin counts, indexed [r, g, b] >> 2
    other           (C, 64, 64, 64) int, non-skin counts
    threshold       ()           float in (0, 1)
    prior_strength  ()           float >= 0
    smoothing       ()           float >= 0, bins
    median          ()           int, 0, 1 or an odd number >= 3

A render worker that segments its cameras' colour frames itself gets the
segmenter's decision tables (:class:`SkinTables`, :meth:`SkinSegmenter.decision_tables`)
in CONFIGURE; both sides predict with :func:`apply_table`.

Training masks of rgb sequences live beside the frames in
``masks/<camera>/NNNNNN.png`` (8-bit, nonzero = hand), the layout
``phalanx synth --kind rgb`` writes.
"""
from __future__ import annotations

import io
import os
from collections.abc import Iterable, Mapping, Sequence as SequenceOf
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from .atomic import atomic_write_bytes
from .errors import FormatError
from .sequence import FRAME_DIGITS, Sequence, check_array, load_npz, read_png

FORMAT_VERSION = 1
BINS = 64
_SHIFT = 2  # 256 levels / 64 bins
MASKS_DIR = "masks"
_KEYS = ("format_version", "bins", "cameras", "skin", "other", "threshold", "prior_strength",
         "smoothing", "median")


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


class SkinSegmenter:
    """Per-camera skin / non-skin RGB histograms with 64 bins a channel."""

    def __init__(self, threshold: float = 0.5, prior_strength: float = 0.01, smoothing: float = 1.0,
                 median: int = 0) -> None:
        if not (0.0 < float(threshold) < 1.0):
            raise ValueError(f"threshold: expected a probability in (0, 1), got {threshold!r}")
        if not (float(prior_strength) >= 0.0 and np.isfinite(prior_strength)):
            raise ValueError(f"prior_strength: expected a finite number >= 0, got {prior_strength!r}")
        if not (float(smoothing) >= 0.0 and np.isfinite(smoothing)):
            raise ValueError(f"smoothing: expected a finite number of bins >= 0, got {smoothing!r}")
        self.threshold = float(threshold)
        self.prior_strength = float(prior_strength)
        self.smoothing = float(smoothing)
        self.median = _check_median(median)
        self.skin: dict[str, np.ndarray] = {}
        self.other: dict[str, np.ndarray] = {}
        # decision tables are derived from the counts; rebuilt lazily after every change
        self._lut: dict[str, np.ndarray] = {}
        self.source: str | None = None  # the file it was loaded from, for error messages

    # ----------------------------------------------------------------- training

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.skin)

    def add(self, camera: str, image: np.ndarray, mask: np.ndarray) -> None:
        """Count one training frame: ``image`` (H, W, 3) BGR uint8, ``mask`` (H, W), True = skin."""
        img = _check_image(camera, image)
        m = np.asarray(mask)
        if m.shape != img.shape[:2]:
            raise ValueError(f"camera {camera!r}: mask shape {m.shape} does not match image {img.shape[:2]}")
        m = m.astype(bool)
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
        """Raise unless every camera has seen both skin and non-skin pixels."""
        if not self.cameras:
            raise ValueError("segmenter has no training frames for any camera")
        for camera in self.cameras:
            if self.skin[camera].sum() == 0 or self.other[camera].sum() == 0:
                which = "skin" if self.skin[camera].sum() == 0 else "non-skin"
                raise ValueError(f"camera {camera!r}: the training masks hold no {which} pixels, "
                                 f"so its histogram cannot separate the two")

    # ---------------------------------------------------------------- prediction

    def probability(self, camera: str) -> np.ndarray:
        """P(skin | bin) as a (64, 64, 64) float64 table indexed [r, g, b] >> 2."""
        skin, other = self._counts(camera)
        s = skin.reshape(BINS, BINS, BINS).astype(np.float64)
        o = other.reshape(BINS, BINS, BINS).astype(np.float64)
        total_s, total_o = s.sum(), o.sum()
        if self.smoothing > 0:
            s = ndimage.gaussian_filter(s, self.smoothing, mode="constant")
            o = ndimage.gaussian_filter(o, self.smoothing, mode="constant")
        prior = total_s / max(total_s + total_o, 1.0)
        denom = s + o + self.prior_strength
        with np.errstate(invalid="ignore", divide="ignore"):
            p = (s + self.prior_strength * prior) / denom
        # no counts and no prior weight: nothing says skin
        return np.where(denom > 0, p, 0.0)

    def _counts(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        if camera not in self.skin:
            where = f"{self.source}: " if self.source else ""
            raise ValueError(f"{where}segmenter has no histograms for camera {camera!r}; "
                             f"it was trained for {list(self.cameras)}")
        return self.skin[camera], self.other[camera]

    def _table(self, camera: str) -> np.ndarray:
        lut = self._lut.get(camera)
        if lut is None:
            lut = (self.probability(camera) > self.threshold).reshape(-1)
            self._lut[camera] = lut
        return lut

    def predict(self, camera: str, image: np.ndarray) -> np.ndarray:
        """Skin mask (H, W) bool of one BGR uint8 frame of ``camera``."""
        return apply_table(self._table(camera), self.median, _check_image(camera, image))

    def decision_tables(self, cameras: SequenceOf[str] | None = None) -> "SkinTables":
        """What :meth:`predict` needs of ``cameras`` (all by default), for a render worker."""
        cams = self.cameras if cameras is None else tuple(cameras)
        tables = np.stack([self._table(c).reshape(BINS, BINS, BINS) for c in cams]) if cams else \
            np.zeros((0, BINS, BINS, BINS), dtype=bool)
        return SkinTables(tuple(cams), tables, self.median)

    # ------------------------------------------------------------------- files

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the segmenter file (compressed: most of the 64^3 bins are empty)."""
        if not self.cameras:
            raise ValueError("segmenter has no cameras: train it before saving")
        cams = self.cameras
        arrays = {
            "format_version": np.int64(FORMAT_VERSION),
            "bins": np.int64(BINS),
            "cameras": np.array(cams, dtype=str),
            "skin": np.stack([self.skin[c] for c in cams]).reshape(len(cams), BINS, BINS, BINS),
            "other": np.stack([self.other[c] for c in cams]).reshape(len(cams), BINS, BINS, BINS),
            "threshold": np.float64(self.threshold),
            "prior_strength": np.float64(self.prior_strength),
            "smoothing": np.float64(self.smoothing),
            "median": np.int64(self.median),
        }
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "SkinSegmenter":
        """Read a segmenter file; every defect is a FormatError naming the file and field."""
        p = os.fspath(path)
        a = load_npz(p, _KEYS)
        version = check_array(a, "format_version", (), p, "int")
        if int(version) != FORMAT_VERSION:
            raise FormatError(p, "format_version", f"expected {FORMAT_VERSION}, got {int(version)}")
        bins = check_array(a, "bins", (), p, "int")
        if int(bins) != BINS:
            raise FormatError(p, "bins", f"expected {BINS} bins a channel, got {int(bins)}")
        cams = check_array(a, "cameras", (None,), p, "str")
        names = [str(c) for c in cams]
        if not names or len(set(names)) != len(names) or not all(names):
            raise FormatError(p, "cameras", f"expected unique non-empty camera names, got {names}")
        C = len(names)
        counts = {}
        for key in ("skin", "other"):
            arr = check_array(a, key, (C, BINS, BINS, BINS), p, "int")
            if np.any(arr < 0):
                raise FormatError(p, key, "counts must be non-negative")
            counts[key] = arr.astype(np.int64)
        scalars = {}
        for key in ("threshold", "prior_strength", "smoothing"):
            scalars[key] = float(check_array(a, key, (), p, "float", finite=True))
        median = int(check_array(a, "median", (), p, "int"))
        try:
            seg = cls(threshold=scalars["threshold"], prior_strength=scalars["prior_strength"],
                      smoothing=scalars["smoothing"], median=median)
        except ValueError as e:
            field = str(e).split(":", 1)[0]
            raise FormatError(p, field, str(e).split(": ", 1)[-1]) from None
        for i, cam in enumerate(names):
            seg.skin[cam] = counts["skin"][i].reshape(-1)
            seg.other[cam] = counts["other"][i].reshape(-1)
        seg.source = p
        return seg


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
    require_cameras(segmenter, cameras, f" of {seq.root}")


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
