"""``phalanx train segmenter``: skin histograms from rgb sequences with true masks (seed 3.1).

Registered under the ``train`` group by ``coordinator.cli``.
"""
from __future__ import annotations

import functools
from collections.abc import Callable, Sequence as SequenceOf
from pathlib import Path

import click

from common.errors import FormatError
from common.segmentation import MaskScore, SkinSegmenter, score, training_frames
from common.sequence import Sequence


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


def _friendly(fn: Callable) -> Callable:
    """User-fixable errors as one line and exit status 1, like the other commands."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (FormatError, ValueError, FileNotFoundError) as e:
            raise click.ClickException(str(e)) from None

    return wrapper


@click.command("segmenter")
@click.argument("seqs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Segmenter file to write (.npz).")
@click.option("--threshold", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=0.5,
              show_default=True, help="A pixel is skin where P(skin | colour) exceeds this.")
@click.option("--smoothing", type=click.FloatRange(0), default=1.0, show_default=True,
              help="Gaussian blur of the histograms, in bins (0: none).")
@click.option("--prior-strength", type=click.FloatRange(0), default=0.01, show_default=True,
              help="Pseudo-count of the skin-fraction prior in every bin.")
@click.option("--median", type=click.IntRange(0), default=0, show_default=True,
              help="Median filter size applied to each mask (0: none; odd, e.g. 3).")
@click.option("--every", type=click.IntRange(1), default=1, show_default=True,
              help="Train on every N-th frame only.")
@_friendly
def segmenter(seqs: tuple[str, ...], out: str, threshold: float, smoothing: float, prior_strength: float,
              median: int, every: int) -> None:
    """Train per-camera skin colour histograms from rgb sequences SEQ... (with masks/)."""
    seg = SkinSegmenter(threshold=threshold, prior_strength=prior_strength, smoothing=smoothing, median=median)
    scores = train_segmenter(seqs, out, seg, every=every)
    for cam in sorted(scores):
        s = scores[cam]
        click.echo(f"{cam}: pixel accuracy {100 * s.accuracy:.2f}%, IoU {s.iou:.3f} "
                   f"({s.pixels:,} training pixels)")
    click.echo(f"wrote {out} ({len(scores)} cameras)")
