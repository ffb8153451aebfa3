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
from common.sequence import Sequence, Truth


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


# each reader, the kind it reads, and the error it raises
READERS = {"motion": (MotionModel.load, ValueError), "classifier": (GestureClassifier.load, ValueError),
           "tracks": (load_tracks, FormatError), "segmenter": (SkinSegmenter.load, FormatError),
           "truth": (Truth.from_npz, FormatError)}


@pytest.mark.parametrize("reader, given", [(r, g) for r in READERS for g in WHAT if g != r])
def test_a_reader_names_what_it_was_given(files, reader, given):
    load, error = READERS[reader]
    with pytest.raises(error, match=rf"{files[given]}: {WHAT[given]} .*, not {WHAT[reader]}"):
        load(files[given])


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
