"""What a phalanx file is, told from its content, so that a file given where
another kind is expected is refused naming what it is (``classifier.npz`` given
as a motion model says so, instead of naming a field the other kind lacks).

The .npz files carry a ``kind`` array (motion models, gesture classifiers,
segmenters) or are told by the arrays only they hold (tracks files:
``settings_json`` or the estimate's ``chamfer``, ``ess``, ``cameras_used``;
ground truth: ``poses``, ``frames``, ``keypoints3d`` without those).
"""
from __future__ import annotations

from typing import Iterable

__all__ = ["SEGMENTER", "TRACKS", "TRUTH", "describe_npz", "describe_bytes", "wrong_kind"]

TRACKS = "a tracks file (`phalanx track`)"
TRUTH = "a ground-truth file (truth.npz)"
SEGMENTER = "a segmenter (`phalanx train segmenter`)"
_BY_KIND = {
    "phalanx.motion_model": "a motion model (`phalanx train motion`)",
    "phalanx.gesture_classifier": "a gesture classifier (`phalanx train classifier`)",
    "skin": SEGMENTER,
    "background": SEGMENTER,
    "both": SEGMENTER,
}


def describe_npz(names: Iterable[str], kind: str | None = None) -> str | None:
    """What an .npz archive holding the arrays ``names`` (its ``kind`` array's
    value, when it has one) is, or None for no kind phalanx writes."""
    names = set(names)
    if kind is not None and kind in _BY_KIND:
        return _BY_KIND[kind]
    if "settings_json" in names or {"chamfer", "ess", "cameras_used"} <= names:
        return TRACKS
    if {"poses", "frames", "keypoints3d"} <= names:
        return TRUTH
    return None


def wrong_kind(fields, expected: str) -> str | None:
    """What the archive ``fields`` (name -> array: a dict, or an open ``np.load``
    archive) is when it is a known kind other than ``expected`` (a ``describe_npz``
    text); None when it is that kind or unknown."""
    try:
        value = fields["kind"] if "kind" in fields else None
        text = str(value[()]) if value is not None and value.shape == () and value.dtype.kind == "U" else None
    except Exception:  # an unreadable kind array tells nothing
        text = None
    found = describe_npz(fields, text)
    return found if found is not None and found != expected else None


def describe_bytes(head: bytes) -> str | None:
    """What a file that starts with ``head`` is, where that tells (an archive, an
    image), for a text file's reader to name; None otherwise."""
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (an .npz file?)"
    if head.startswith(b"\x93NUMPY"):
        return "a NumPy .npy array"
    if head.startswith(b"\x89PNG"):
        return "a PNG image"
    return None
