"""``phalanx export``: tracks in the formats other tools read."""
from __future__ import annotations

import click

from coordinator.cli.base import friendly

# coordinator.evaluation.export.FORMATS, spelt out so that --help imports no numpy
FORMATS = ("csv", "mediapipe", "bvh")


@click.command()
@click.argument("tracks", type=click.Path(exists=True, dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(FORMATS), required=True,
              help="csv: one row a frame (frame, the 27 pose values, the 22 keypoints' x/y/z, ess, chamfer); "
                   "mediapipe: the 21 MediaPipe hand landmarks a frame as JSON, world coordinates; "
                   "bvh: the hand's joint hierarchy and one line of joint angles a frame.")
@click.option("--out", required=True, type=click.Path(dir_okay=False),
              help="File to write (replaced atomically: it appears only when complete).")
@click.option("--hand", type=click.Path(exists=True, dir_okay=False), default=None,
              help="bvh: the hand shape (hand.toml) the tracks were made with; default: --seq's hand.toml, "
                   "else the one the tracks' settings name, else Buchholz's proportions. A hand whose forward "
                   "kinematics does not give the tracks' keypoints is refused.")
@click.option("--seq", type=click.Path(exists=True, file_okay=False), default=None,
              help="bvh: the tracked sequence, for its hand.toml and its frame rate.")
@click.option("--fps", type=click.FloatRange(0, min_open=True), default=None,
              help="bvh: frames a second of the take (default: --seq's, else 30); the frame time is the "
                   "tracks' frame step over this.")
@friendly
def export(tracks, fmt, out, hand, seq, fps):
    """Write TRACKS (a tracks.npz) as CSV, MediaPipe-21 JSON or BVH (README.md, "Outputs")."""
    from coordinator.evaluation.export import export_tracks

    click.echo(export_tracks(tracks, fmt, out, hand=hand, seq=seq, fps=fps).line())

