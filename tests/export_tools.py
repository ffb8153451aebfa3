"""What the tests of `phalanx export` and `phalanx video` share: a synthetic take
with a calibrated (not the default) hand, and a tracks file of it."""
from __future__ import annotations

import numpy as np
from click.testing import CliRunner

from common.hand import HandShape, forward_kinematics
from common.sequence import Sequence
from common.tracks import TracksWriter
from coordinator.cli import main
from coordinator.synthesis.synth import SynthSettings, synthesize

STEP = 2  # the tracks keep every second frame, as `phalanx track --stride 2` does
NAN_AT = 3  # a tracked frame whose chamfer is not available
CAMERAS = ("cam_0", "cam_1", "cam_2")


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def calibrated_hand() -> HandShape:
    """A hand that is not the default: other lengths per segment, bases moved."""
    shape = HandShape.default(hand_length=19.0)
    rng = np.random.default_rng(5)
    shape.lengths = shape.lengths * rng.uniform(0.85, 1.2, shape.lengths.shape)
    shape.bases = shape.bases + rng.uniform(-0.4, 0.4, shape.bases.shape)
    return shape


def write_tracks(path, frames, poses, shape, cameras, chamfer=None, sequence=None):
    """A tracks file of ``poses`` at ``frames``, its keypoints by ``shape``'s forward kinematics;
    ``sequence``: the take it records (``Sequence.identity``), None: none."""
    kp = forward_kinematics(poses, shape).keypoints
    with TracksWriter(path, {"model": "constrained"}, 0, cameras, sequence=sequence) as w:
        for i, f in enumerate(frames):
            ch = 1.0 + 0.25 * i if chamfer is None else chamfer[i]
            w.append(int(f), poses[i], kp[i], ch, 20.0 + i, np.ones(len(cameras), bool))
    return path


def make_take(d) -> dict:
    """A 3-camera 64-pixel take of 26 frames in ``d``/seq (with the calibrated hand as
    its hand.toml) and ``d``/tracks.npz: every second frame, the truth moved a little."""
    shape = calibrated_hand()
    seq = d / "seq"
    synthesize(seq, SynthSettings(transitions=6, image_size=64, num_cameras=len(CAMERAS), frames_per_transition=4,
                                  seed=3), shape=shape, progress=False)
    truth = Sequence.open(seq).truth()
    frames = truth.frames[::STEP]
    # tracked poses are never the truth
    poses = truth.poses[::STEP] + np.random.default_rng(1).normal(0, 0.5, (len(frames), 27))
    chamfer = 1.0 + 0.25 * np.arange(len(frames))
    chamfer[NAN_AT] = np.nan
    tracks = write_tracks(d / "tracks.npz", frames, poses, shape, CAMERAS, chamfer)
    return {"dir": d, "seq": seq, "tracks": tracks, "shape": shape, "frames": frames, "poses": poses}


def no_leftovers(folder, name) -> bool:
    """Neither the file nor a temporary of it is in ``folder``."""
    return not (folder / name).exists() and not [p for p in folder.iterdir() if p.name.startswith(f".{name}")]


def one_line_error(r, code=1) -> str:
    """The one error line of a failed command, checked to be one line and ``code``."""
    assert r.exit_code == code, r.output
    lines = [line for line in r.output.strip().splitlines() if line.strip()]
    assert len(lines) == 1 or code == 2, r.output  # click's usage errors have a usage line above
    assert lines and lines[-1].startswith("Error:"), r.output
    return lines[-1]


def interrupted_copy(whole, out, keep: int) -> None:
    """Write ``out``: the tracks file ``whole`` as a run interrupted after its first
    ``keep`` frames leaves it (those frames, ``complete`` false)."""
    with np.load(whole, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    for k in ("frames", "poses", "keypoints3d", "chamfer", "ess", "cameras_used"):
        a[k] = a[k][:keep]
    a["complete"] = np.array(False)
    with open(out, "wb") as f:
        np.savez(f, **a)
