"""An overlay video of a track: every camera of a frame in a grid, the model drawn over the images.

One video frame a tracked frame: the cameras of the tracks file in rows of
ceil(sqrt(C)) (``overlay.grid``), each camera's image (the silhouette in grey,
or the colour frame of an rgb sequence) with the estimated hand drawn on top
(``overlay.overlay``), its name in the corner, and a bar above with the frame
number and the gesture label: the sequence's ``labels.csv`` where it has one,
else a classifier's prediction from the pose where one is given, else none.
The video plays at the sequence's rate over the tracks' frame step and is
written through ``common.sequence.write_video`` (the codec follows the
extension; the file appears only when complete).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import FormatError
from common.tracks import SEQUENCE_KEY, Tracks, sequence_mismatch

# tiles are at least this many pixels wide by default
MIN_TILE_WIDTH = 256


@dataclass
class VideoSummary:
    frames: int
    size: tuple[int, int]  # (W, H)
    fps: float
    labels: str  # where the labels came from
    out: str

    def line(self) -> str:
        return (f"wrote {self.frames} frames of {self.size[0]}x{self.size[1]} at {self.fps:g} fps "
                f"(labels: {self.labels}) -> {self.out}")


def check_same_take(tracks: Tracks, tracks_path: str | os.PathLike[str], seq) -> None:
    """FormatError where the take the tracks record (``sequence_json``) is not the
    opened sequence ``seq``: another take, or this one changed since (its
    calibration aside: a take calibrated again is still the take).  Tracks that
    record none pass."""
    mismatch = sequence_mismatch(tracks.sequence, seq.identity(), calibration=False)
    if mismatch:
        raise FormatError(tracks_path, SEQUENCE_KEY, f"{mismatch}: the tracks are of another sequence")


def check_tracks_match(tracks: Tracks, tracks_path: str | os.PathLike[str], seq) -> None:
    """FormatError naming the tracks' field that does not fit the sequence ``seq``."""
    check_same_take(tracks, tracks_path, seq)
    seq_file = seq.root / "sequence.toml"
    missing = [c for c in tracks.camera_names if c not in seq.info.cameras]
    if missing:
        raise FormatError(tracks_path, "camera_names",
                          f"camera(s) {missing} are not in {seq_file} (it has {list(seq.info.cameras)}): "
                          "the tracks are of another sequence")
    outside = ~np.isin(tracks.frames, seq.frames)
    if np.any(outside):
        first, n = seq.info.first_frame, seq.info.num_frames
        raise FormatError(tracks_path, "frames",
                          f"frame {int(tracks.frames[outside][0])} is outside {seq_file} (frames {first}.."
                          f"{first + n - 1}): the tracks are of another sequence")


def tracks_scene(tracks: Tracks, tracks_path: str | os.PathLike[str], seq, seq_dir, hand: str | None):
    """(cameras, hand shape, hand's name) to draw ``tracks`` over the opened
    sequence ``seq``: its cameras as the tracks name them, each the size of the
    sequence's images, and the hand the tracks were made with (``hand``, else
    the one they name or the sequence's).  FormatError naming the tracks' or
    the calibration's field that does not fit."""
    from common.camera import load_calibration, select_cameras

    from coordinator.evaluation.export import check_hand, resolve_hand

    check_tracks_match(tracks, tracks_path, seq)
    try:
        cameras = select_cameras(load_calibration(seq.calibration_path), list(tracks.camera_names))
    except ValueError as e:
        raise FormatError(seq.calibration_path, None, str(e)) from None
    for cam in cameras:
        if tuple(cam.size) != tuple(seq.info.image_size):
            raise FormatError(seq.calibration_path, f"{cam.name}.size",
                              f"{list(cam.size)}, the images of {seq.root} are {list(seq.info.image_size)}")
    shape, hand_name = resolve_hand(tracks, hand, str(seq_dir))
    check_hand(tracks, shape, tracks_path, hand_name)
    return cameras, shape, hand_name


def frame_labels(tracks: Tracks, seq, classifier: str | None) -> tuple[list[str], str]:
    """The label of each tracked frame ("" where none) and where they came from."""
    labels = seq.labels()
    if labels:
        return [labels.get(int(f), "") for f in tracks.frames], "labels.csv"
    if classifier:
        from coordinator.evaluation.metrics import GestureClassifier

        clf = GestureClassifier.load(classifier)
        predicted = clf.predict(tracks.poses) if len(tracks.frames) else []
        return [str(p) for p in predicted], f"classifier {classifier}"
    return ["" for _ in tracks.frames], "none"


def default_scale(width: int) -> int:
    """The smallest integer scale that makes a tile at least ``MIN_TILE_WIDTH`` wide."""
    return max(1, -(-MIN_TILE_WIDTH // int(width)))


def overlay_video(tracks_path: str | os.PathLike[str], seq_dir: str | os.PathLike[str],
                  out: str | os.PathLike[str], classifier: str | None = None, hand: str | None = None,
                  scale: int | None = None, progress: bool = False) -> VideoSummary:
    """Write the overlay video of ``tracks_path`` over the images of ``seq_dir`` to ``out``."""
    from common.sequence import VIDEO_EXTENSIONS, Sequence, write_video
    from common.tracks import load_tracks

    from coordinator.evaluation.export import frame_step
    from coordinator.evaluation.overlay import caption_bar, grid, overlay, put_text
    from coordinator.progress import progress as progress_of

    out = Path(out)
    if out.suffix.lower() not in VIDEO_EXTENSIONS:
        raise ValueError(f"{out}: video extension must be one of {', '.join(VIDEO_EXTENSIONS)}")
    tracks = load_tracks(tracks_path)
    if not len(tracks.frames):
        raise FormatError(tracks_path, "frames", "no tracked frames to draw")
    with Sequence.open(seq_dir) as seq:
        cameras, shape, hand_name = tracks_scene(tracks, tracks_path, seq, seq_dir, hand)
        labels, source = frame_labels(tracks, seq, classifier)
        s = scale or default_scale(seq.info.width)
        fps = float(seq.info.fps) / frame_step(tracks.frames)
        names = list(tracks.camera_names)

        def picture(i: int, frame: int) -> np.ndarray:
            if seq.info.kind == "silhouette":
                images = seq.read_silhouettes(frame, names)
            else:
                images = [seq.read_frame(c, frame) for c in names]
            tiles = [put_text(overlay(images[c], tracks.poses[i], shape, cam, s), cam.name, (4, 14))
                     for c, cam in enumerate(cameras)]
            body = grid(tiles)
            text = f"frame {frame}" + (f"   {labels[i]}" if labels[i] else "")
            img = np.vstack([caption_bar(body.shape[1], text), body])
            # codecs want even sizes
            return np.pad(img, ((0, img.shape[0] % 2), (0, img.shape[1] % 2), (0, 0)))

        size = []

        def pictures():
            for i, f in progress_of(enumerate(tracks.frames), len(tracks.frames), "video", enabled=progress):
                img = picture(i, int(f))
                size[:] = [img.shape[1], img.shape[0]]
                yield img

        out.parent.mkdir(parents=True, exist_ok=True)
        count = write_video(out, pictures(), fps)
    return VideoSummary(count, (size[0], size[1]), fps, source, str(out))
