"""``phalanx export``, ``video`` and ``view``: tracks in the formats other tools read, overlay videos, rerun."""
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


@click.command()
@click.argument("tracks", type=click.Path(exists=True, dir_okay=False))
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False),
              help="Video to write: .mp4 (MPEG-4), .mkv or .avi (FFV1); it appears only when complete.")
@click.option("--classifier", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Gesture classifier from `phalanx train classifier`: labels the frames by the tracked pose "
                   "where SEQ has no labels.csv.")
@click.option("--hand", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Hand shape (hand.toml) the tracks were made with; default: SEQ's, else Buchholz's proportions.")
@click.option("--scale", type=click.IntRange(1), default=None,
              help="Pixels of a tile per image pixel (default: the smallest that makes a tile 256 pixels wide).")
@friendly
def video(tracks, seq, out, classifier, hand, scale):
    """Draw TRACKS over the images of SEQ: every camera in a grid, frame number and gesture label on top."""
    from coordinator.evaluation.video import overlay_video

    click.echo(overlay_video(tracks, seq, out, classifier=classifier, hand=hand, scale=scale,
                             progress=True).line())


@click.command()
@click.argument("tracks", type=click.Path(exists=True, dir_okay=False))
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--save", type=click.Path(dir_okay=False), default=None,
              help="Write the recording to this .rrd file (it appears only when complete; open it with `rerun FILE`).")
@click.option("--spawn", is_flag=True,
              help="Start a rerun viewer and stream to it (the default when neither --save nor --connect is given).")
@click.option("--connect", default=None,
              help="Stream to a rerun viewer already running at this gRPC URL, e.g. "
                   "rerun+http://127.0.0.1:9876/relay.")
@click.option("--hand", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Hand shape (hand.toml) the tracks were made with; default: SEQ's, else Buchholz's proportions.")
@friendly
def view(tracks, seq, save, spawn, connect, hand):
    """Show TRACKS in 3D in rerun with the cameras and images of SEQ (needs `pip install 'phalanx[viewer]'`)."""
    from coordinator.evaluation.viewer import view_tracks

    spawn = spawn or not (save or connect)
    click.echo(view_tracks(tracks, seq, save=save, spawn=spawn, connect=connect, hand=hand, progress=True).line())
