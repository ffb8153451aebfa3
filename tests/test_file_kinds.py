"""A file given where another kind is expected is refused naming what it is:
each kind written by its real writer, then read by every other kind's reader."""
from __future__ import annotations

import numpy as np
import pytest

from common.atomic import read_toml
from common.errors import FormatError
from common.pose import NUM_DOF
from common.segmentation import SkinSegmenter, training_frames
from common.tracks import TracksWriter, load_tracks
from coordinator.evaluation.metrics import GestureClassifier, labelled_poses
from coordinator.filter.dynamics import MotionModel
from coordinator.synthesis.synth import SynthSettings, synthesize
from common.sequence import Sequence


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("kinds")
    synthesize(root / "take", SynthSettings(num_cameras=2, image_size=48, transitions=6, seed=3), progress=False)
    seq = Sequence.open(root / "take")
    truth = seq.truth()
    MotionModel(n_clusters=2, random_state=0).fit([truth.poses]).save(root / "motion.npz")
    X, y = labelled_poses(seq.labels(), truth.frames, truth.poses)
    GestureClassifier().fit(X, y).save(root / "classifier.npz")
    with TracksWriter(root / "tracks.npz", {"model": "simple"}, seed=0, camera_names=["cam_0", "cam_1"]) as w:
        w.append(frame=0, pose=np.zeros(NUM_DOF), keypoints3d=np.zeros((22, 3)), chamfer=1.0, ess=1.0,
                 cameras_used=np.ones(2, bool))
    synthesize(root / "rgb", SynthSettings(kind="rgb", num_cameras=2, image_size=48, frames=4, seed=5), progress=False)
    SkinSegmenter().fit(training_frames(Sequence.open(root / "rgb"))).save(root / "skin.npz")
    return {"motion": root / "motion.npz", "classifier": root / "classifier.npz", "tracks": root / "tracks.npz",
            "truth": root / "take" / "truth.npz", "hand": root / "take" / "hand.toml", "segmenter": root / "skin.npz"}


WHAT = {"motion": "a motion model", "classifier": "a gesture classifier", "tracks": "a tracks file",
        "truth": "a ground-truth file", "segmenter": "a segmenter"}


@pytest.mark.parametrize("given", ["classifier", "tracks", "truth", "segmenter"])
def test_a_motion_model_reader_names_what_it_was_given(files, given):
    with pytest.raises(ValueError, match=rf"{files[given]}: {WHAT[given]} .*, not a motion model"):
        MotionModel.load(files[given])


@pytest.mark.parametrize("given", ["motion", "tracks", "truth", "segmenter"])
def test_a_classifier_reader_names_what_it_was_given(files, given):
    with pytest.raises(ValueError, match=rf"{files[given]}: {WHAT[given]} .*, not a gesture classifier"):
        GestureClassifier.load(files[given])


@pytest.mark.parametrize("given", ["motion", "classifier", "truth", "segmenter"])
def test_a_tracks_reader_names_what_it_was_given(files, given):
    with pytest.raises(FormatError, match=rf"{files[given]}: {WHAT[given]} .*, not a tracks file"):
        load_tracks(files[given])


@pytest.mark.parametrize("given", ["motion", "classifier", "tracks", "truth"])
def test_a_segmenter_reader_names_what_it_was_given(files, given):
    with pytest.raises(FormatError, match=rf"{files[given]}: {WHAT[given]} .*, not a segmenter"):
        SkinSegmenter.load(files[given])


@pytest.mark.parametrize("given", ["motion", "classifier", "segmenter", "tracks"])
def test_a_truth_reader_names_what_it_was_given(files, given):
    from common.sequence import Truth

    with pytest.raises(FormatError, match=rf"{files[given]}: {WHAT[given]} .*, not a ground-truth file"):
        Truth.from_npz(files[given])


def test_each_reader_still_reads_its_own_kind(files):
    assert MotionModel.load(files["motion"]).centers_.shape == (2, NUM_DOF)
    assert GestureClassifier.load(files["classifier"]) is not None
    assert len(load_tracks(files["tracks"])) == 1 and SkinSegmenter.load(files["segmenter"]).kind == "skin"
    assert read_toml(files["hand"])


@pytest.mark.parametrize("given, what", [("truth", "a zip archive"), ("npy", "a NumPy .npy array"),
                                         ("latin1", "not UTF-8 text")])
def test_a_toml_reader_names_a_binary_file(files, tmp_path, given, what):
    path = files.get(given)
    if given == "npy":
        path = tmp_path / "pose.npy"
        np.save(path, np.zeros(NUM_DOF))
    elif given == "latin1":
        path = tmp_path / "hand.toml"
        path.write_bytes("name = 'caf\xe9'\n".encode("latin-1"))
    with pytest.raises(FormatError, match=f"not a TOML file: {what}") as e:
        read_toml(path)
    assert str(path) in str(e.value)
