"""Train a segmenter (skin histograms, seed 3.1; a background model; or both) from rgb
sequences, and score it on frames it did not train on."""
from __future__ import annotations

from collections.abc import Callable, Sequence as SequenceOf
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.segmentation import MaskScore, SkinSegmenter, has_masks, read_mask, score, training_frames
from common.sequence import Sequence

__all__ = ["CameraReport", "train_segmenter"]


@dataclass(frozen=True)
class CameraReport:
    """One camera's scores: on the training frames, and on the held-out frames
    (None without held-out frames with masks)."""

    training: MaskScore | None
    held_out: MaskScore | None
    held_out_frames: int
    # the most implausible held-out frame's share of colours the histograms never met (nan: no histograms)
    unsupported: float = float("nan")
    implausible_frames: int = 0  # held-out frames the self-checks call implausible


def _split(frames: np.ndarray, every: int, holdout: int) -> tuple[list[int], list[int]]:
    """Training frames (every ``every``-th, none held out) and held-out frames
    (every ``holdout``-th, the last of each group of ``holdout``; none for 0)."""
    fs = [int(f) for f in frames]
    held = [f for i, f in enumerate(fs) if holdout and i % holdout == holdout - 1]
    held_set = set(held)
    train = [f for f in fs[::every] if f not in held_set]
    if not train:
        train = [f for f in fs if f not in held_set][:1] or fs[:1]
    return train, held


def train_segmenter(seq_dirs: SequenceOf[str | Path], out: str | Path, segmenter: SkinSegmenter,
                    every: int = 1, holdout: int = 4,
                    log: Callable[[str], None] = print) -> dict[str, CameraReport]:
    """Train ``segmenter`` on the frames of every sequence, save it to ``out`` and
    return its per-camera scores on the frames it trained on and on those it did not.

    Every ``holdout``-th frame of a sequence (0: none) is held out of training
    and scored, so the report says how the segmenter does on frames it has not
    seen.  Cameras are matched by name across sequences, so takes of one rig
    pool their pixels, as the seed's per-camera lighting asks.  A background
    segmenter trains on a sequence without ``masks/`` too (the per-pixel median
    over its frames); it then has no scores.
    """
    if every < 1:
        raise ValueError(f"every: expected a positive integer, got {every}")
    if holdout < 0 or holdout == 1:
        raise ValueError(f"holdout: expected 0 (none) or an integer >= 2, got {holdout}")
    seqs = [Sequence.open(d) for d in seq_dirs]
    try:
        plans = []
        for seq in seqs:
            if seq.info.kind != "rgb":
                raise ValueError(f"{seq.root}: kind is {seq.info.kind!r}; training a segmenter needs colour "
                                 f"(kind 'rgb') frames")
            masked = has_masks(seq)
            if not masked and segmenter.kind != "background":
                read_mask(seq, seq.info.cameras[0], int(seq.frames[0]))  # the missing-mask error, by path
            plans.append((seq, masked) + _split(seq.frames, every, holdout))
        for seq, masked, train, _ in plans:
            if masked:
                for cam, pairs in training_frames(seq, train).items():
                    for image, mask in pairs:
                        segmenter.add(cam, image, mask)
            else:
                for cam in seq.info.cameras:
                    for f in train:
                        segmenter.add_frame(cam, seq.read_frame(cam, f))
        segmenter.check_trained()
        segmenter.save(out)
        reports: dict[str, CameraReport] = {}
        for cam in segmenter.cameras:
            trained_s = held_s = None
            n_held, unsupported, implausible = 0, float("nan"), 0
            for seq, masked, train, held in plans:
                if not masked or cam not in seq.info.cameras:
                    continue
                s = score(segmenter, seq, train, [cam])[cam]
                trained_s = s if trained_s is None else trained_s + s
                for f in held:
                    image, mask = seq.read_frame(cam, f), read_mask(seq, cam, f)
                    predicted = segmenter.predict(cam, image)
                    s = MaskScore.of(predicted, mask)
                    held_s = s if held_s is None else held_s + s
                    chk = segmenter.check(cam, image, predicted, f)
                    implausible += not chk.plausible
                    if not np.isnan(chk.unsupported):
                        unsupported = chk.unsupported if np.isnan(unsupported) else max(unsupported,
                                                                                        chk.unsupported)
                    n_held += 1
            reports[cam] = CameraReport(trained_s, held_s, n_held, unsupported, implausible)
        return reports
    finally:
        for seq in seqs:
            seq.close()


def report_line(camera: str, r: CameraReport) -> str:
    """One camera's scores, held-out first, as `phalanx train segmenter` prints them."""
    if r.held_out is not None and r.held_out.union == 0:
        held = f"held-out masks show no hand ({r.held_out_frames} frames, a plate?): nothing to score"
    elif r.held_out is not None:
        held = (f"held-out pixel accuracy {100 * r.held_out.accuracy:.2f}%, IoU {r.held_out.iou:.3f} "
                f"({r.held_out_frames} frames not trained on")
        if r.implausible_frames:
            held += f", {r.implausible_frames} of them implausible to the self-checks"
        held += ")"
    else:
        held = "no held-out frames with masks (--holdout)"
    train = "" if r.training is None else \
        f"; training IoU {r.training.iou:.3f} ({r.training.pixels:,} pixels)"
    return f"{camera}: {held}{train}"
