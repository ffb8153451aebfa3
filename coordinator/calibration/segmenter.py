"""Skin histograms from rgb sequences with true masks (seed 3.1)."""
from __future__ import annotations

from collections.abc import Callable, Sequence as SequenceOf
from pathlib import Path

from common.segmentation import MaskScore, SkinSegmenter, score, training_frames
from common.sequence import Sequence

__all__ = ["train_segmenter"]


def train_segmenter(seq_dirs: SequenceOf[str | Path], out: str | Path, segmenter: SkinSegmenter,
                    every: int = 1, log: Callable[[str], None] = print) -> dict[str, MaskScore]:
    """Count the masked frames of every sequence into ``segmenter``, save it to ``out``
    and return its per-camera score on those same frames.

    Cameras are matched by name across sequences, so takes of one rig pool
    their pixels, as the seed's per-camera lighting asks.
    """
    if every < 1:
        raise ValueError(f"every: expected a positive integer, got {every}")
    seqs = [Sequence.open(d) for d in seq_dirs]
    try:
        picks = [[int(f) for f in seq.frames[::every]] for seq in seqs]
        for seq, frames in zip(seqs, picks):
            for cam, pairs in training_frames(seq, frames).items():
                for image, mask in pairs:
                    segmenter.add(cam, image, mask)
        segmenter.check_trained()
        segmenter.save(out)
        totals: dict[str, MaskScore] = {}
        for seq, frames in zip(seqs, picks):
            for cam, s in score(segmenter, seq, frames).items():
                totals[cam] = totals[cam] + s if cam in totals else s
        return totals
    finally:
        for seq in seqs:
            seq.close()
