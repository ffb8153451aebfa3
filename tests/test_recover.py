"""Losing the hand and finding it again (TrackSettings.recover, `track --recover N`)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from common.sequence import Sequence
from common.tracks import load_tracks
from coordinator.filter.dynamics import MotionModel
from coordinator.synthesis.synth import SynthSettings, make_truth, synthesize
from coordinator.track import TrackSettings, run_track

GAP = range(40, 70)  # no hand in any camera, and no keypoints: it is out of view
# the frames tracked (of the take's 110): 20 after the gap; tracking is causal, so each of
# them is what it is in a track of the whole take
TRACKED = 90


@pytest.fixture(scope="module")
def gap_take(tmp_path_factory):
    root = tmp_path_factory.mktemp("recover")
    seq = root / "seq"
    synthesize(seq, SynthSettings(num_cameras=5, image_size=96, frames=110, seed=5), progress=False)
    # the motion model is trained on a take's truth alone: its poses, without drawing its images
    train = make_truth(SynthSettings(num_cameras=5, image_size=64, transitions=18, seed=6))[0]
    MotionModel(n_clusters=3, random_state=0).fit([train]).save(root / "motion.npz")
    for f in GAP:
        for cam in Sequence.open(seq).info.cameras:
            cv2.imwrite(str(seq / cam / f"{f:06d}.png"), np.zeros((96, 96), np.uint8))
    labels = json.loads((seq / "keypoints2d.json").read_text())
    labels["frames"] = {k: v for k, v in labels["frames"].items() if int(k) not in GAP}
    (seq / "keypoints2d.json").write_text(json.dumps(labels))
    return seq, root / "motion.npz"


def _track(seq, motion, out, recover):
    lines: list[str] = []
    # the filter alone (refine 0): here, after the gap, the local search fits the
    # silhouettes (0.4 px a camera) with a pose 4.7 cm off, which the lost test
    # (a chamfer test) takes for found, and no keypoint restart comes
    s = TrackSettings(model="motion", motion_model=str(motion), particles=128, repeat=3, gamma=6.0, init="truth",
                      seed=2, recover=recover, refine=0, max_frames=TRACKED)
    summary = run_track(seq, out, s, progress=False, log=lines.append)
    tracks = load_tracks(out)
    assert len(tracks.frames) == TRACKED
    err = np.linalg.norm(tracks.keypoints3d - Sequence.open(seq).truth().keypoints3d[:TRACKED], axis=-1).max(axis=1)
    return summary, lines, err


def test_a_hand_out_of_view_for_30_frames_is_found_again(gap_take, tmp_path):
    seq, motion = gap_take
    plain, _, err_plain = _track(seq, motion, tmp_path / "plain.npz", None)
    summary, lines, err = _track(seq, motion, tmp_path / "recover.npz", 3)
    assert plain.recoveries == 0 and summary.recoveries >= 2
    # lost in the gap (the empty silhouettes), searched for every 3 frames
    assert any("frame 42: the hand was lost" in line for line in lines)
    # the first keypoints after the gap (frame 75) start the filter again: the
    # hand is back under 2.5 cm on that frame, 5 frames after it came back
    assert any("frame 75: the hand was lost; the filter starts again from keypoints" in line for line in lines)
    assert err[75] < 2.5 and err_plain[75] > 2.5
    assert err[75:].mean() < err_plain[75:].mean()
    assert f"{summary.recoveries} recoveries" in summary.line()
    # before the gap nothing was lost: both runs are the same
    np.testing.assert_array_equal(err[:40], err_plain[:40])


def test_recover_is_checked():
    with pytest.raises(ValueError, match="recover"):
        TrackSettings(model="constrained", recover=0)
    with pytest.raises(ValueError, match="recover"):
        TrackSettings(model="constrained", recover=True)
