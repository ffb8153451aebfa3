"""`phalanx video`: the overlay video of a track, read back with OpenCV."""
import shutil

import cv2
import numpy as np
import pytest

from common.hand import HandShape
from common.sequence import Sequence
from coordinator.cli import main
from coordinator.synthesis.synth import SynthSettings, synthesize
from export_tools import STEP, make_take, no_leftovers, one_line_error, run, write_tracks


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    return make_take(tmp_path_factory.mktemp("video"))


# --------------------------------------------------------------------------- video

def read_video(path):
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    return frames


def coloured(img):
    # the images are grey; the model is drawn in colours
    return (img.max(axis=2).astype(int) - img.min(axis=2)) > 60


def test_video_has_a_frame_a_tracked_frame_and_every_camera_in_a_grid(take, tmp_path):
    out = tmp_path / "overlay.mp4"
    r = run("video", take["tracks"], take["seq"], "--out", out)
    assert r.exit_code == 0, r.output
    assert "labels: labels.csv" in r.output
    frames = read_video(out)
    assert len(frames) == len(take["frames"])
    # 3 cameras of 64 px in rows of 2 at 4x (256-pixel tiles), a 22-pixel caption bar above
    assert frames[0].shape == (22 + 2 * 256, 2 * 256, 3)
    cap = cv2.VideoCapture(str(out))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0 / STEP)
    cap.release()
    for img in frames[:3]:
        body = img[22:]
        tiles = [body[:256, :256], body[:256, 256:], body[256:, :256]]
        assert all(coloured(t).sum() > 200 for t in tiles)  # the model, drawn in each camera
        assert body[256:, 256:].max() < 40  # the cell without a camera stays black
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def _caption(out, i):
    """The caption bar of frame i of a lossless video."""
    return read_video(out)[i][:22]


def test_video_labels_from_labels_csv_else_the_classifier_else_none(take, tmp_path):
    from coordinator.evaluation.metrics import GestureClassifier
    from coordinator.evaluation.overlay import caption_bar

    seq = take["seq"]
    labels = Sequence.open(seq).labels()
    i = next(i for i, f in enumerate(take["frames"]) if labels.get(int(f)) in ("rock", "paper", "scissors"))
    frame = int(take["frames"][i])
    out = tmp_path / "a.avi"  # FFV1: lossless, so the caption compares pixel for pixel
    assert run("video", take["tracks"], seq, "--out", out, "--scale", 2).exit_code == 0
    w = 2 * 2 * 64  # two columns of 64-pixel images at 2x
    np.testing.assert_array_equal(_caption(out, i), caption_bar(w, f"frame {frame}   {labels[frame]}"))
    # without labels.csv: the classifier's label of the tracked pose, else none
    bare = tmp_path / "bare"
    shutil.copytree(seq, bare)
    (bare / "labels.csv").unlink()
    truth = Sequence.open(seq).truth()
    lab = [labels.get(int(f), "transition") for f in truth.frames]
    clf_path = tmp_path / "clf.npz"
    GestureClassifier().fit(truth.poses, lab).save(clf_path)
    predicted = GestureClassifier.load(clf_path).predict(take["poses"][i:i + 1])[0]
    r = run("video", take["tracks"], bare, "--out", out, "--scale", 2, "--classifier", clf_path)
    assert r.exit_code == 0 and "labels: classifier" in r.output, r.output
    np.testing.assert_array_equal(_caption(out, i), caption_bar(w, f"frame {frame}   {predicted}"))
    r = run("video", take["tracks"], bare, "--out", out, "--scale", 2)
    assert r.exit_code == 0 and "labels: none" in r.output, r.output
    np.testing.assert_array_equal(_caption(out, i), caption_bar(w, f"frame {frame}"))


# --------------------------------------------------------------------------- bad input

def test_video_of_tracks_of_another_sequence_names_the_field(take, tmp_path):
    other = tmp_path / "other"
    synthesize(other, SynthSettings(transitions=6, image_size=64, num_cameras=2, frames=4, seed=4), progress=False)
    out = tmp_path / "o.mp4"
    line = one_line_error(run("video", take["tracks"], other, "--out", out))
    assert "camera_names" in line and "cam_2" in line and "tracks.npz" in line
    # the cameras match, the frames do not
    two = write_tracks(tmp_path / "two.npz", [0, 2, 40], np.tile(take["poses"][:1], (3, 1)), take["shape"],
                       ("cam_0", "cam_1"))
    line = one_line_error(run("video", two, other, "--out", out))
    assert "'frames'" in line and "40" in line and "two.npz" in line
    # a hand that is not the one of the tracks
    hand = tmp_path / "default.toml"
    HandShape.default().save(hand)
    line = one_line_error(run("video", take["tracks"], take["seq"], "--out", out, "--hand", hand))
    assert "keypoints3d" in line
    line = one_line_error(run("video", take["tracks"], take["seq"], "--out", tmp_path / "o.gif"))
    assert "o.gif" in line and ".mp4" in line
    assert no_leftovers(tmp_path, "o.mp4") and no_leftovers(tmp_path, "o.gif")


def test_video_of_tracks_of_another_take_names_the_take(take, tmp_path):
    """Tracks that record their take: a twin take (the same sequence.toml,
    calibration and cameras, another first frame) is refused, the take moved is not."""
    seq = take["seq"]
    tracks = write_tracks(tmp_path / "of_take.npz", take["frames"], take["poses"], take["shape"],
                          ("cam_0", "cam_1", "cam_2"), sequence=Sequence.open(seq).identity())
    twin = tmp_path / "twin"
    shutil.copytree(seq, twin)
    (twin / "cam_2" / "000000.png").write_bytes((seq / "cam_2" / "000001.png").read_bytes())
    out = tmp_path / "o.mp4"
    line = one_line_error(run("video", tracks, twin, "--out", out))
    assert "of_take.npz" in line and "'sequence_json'" in line and "cam_2" in line and str(seq.resolve()) in line
    assert no_leftovers(tmp_path, "o.mp4")
    # calibrated again: still the take
    with open(twin / "calibration.toml", "a") as f:
        f.write("\n# calibrated again\n")
    (twin / "cam_2" / "000000.png").write_bytes((seq / "cam_2" / "000000.png").read_bytes())
    r = run("video", tracks, twin, "--out", out)
    assert r.exit_code == 0, r.output
    assert len(read_video(out)) == len(take["frames"])


def test_video_that_fails_half_way_leaves_the_old_file_and_no_temporary(take, tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(take["seq"], seq)
    late = int(take["frames"][-2])
    (seq / "cam_1" / f"{late:06d}.png").unlink()
    out = tmp_path / "overlay.mp4"
    out.write_bytes(b"the previous video")
    line = one_line_error(run("video", take["tracks"], seq, "--out", out))
    assert f"{late:06d}.png" in line and "cam_1" in line
    assert out.read_bytes() == b"the previous video"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".overlay.mp4")]


def test_video_options_have_help():
    ctx = main.make_context("phalanx", ["--help"], resilient_parsing=True)
    cmd = main.get_command(ctx, "video")
    assert cmd.help and all(p.help for p in cmd.params if p.param_type_name == "option")
