"""Gesture classifier (seed Section 4.1) and keypoint/joint metrics (Section 5.1)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from common.pose import DOF_NAMES, NUM_DOF, NUM_KEYPOINTS
from coordinator.evaluation.metrics import (
    GestureClassifier,
    confusion_counts,
    evaluate_tracks,
    gesture_accuracy,
    max_keypoint_distance,
    rms_joint_error,
    rms_keypoint_error,
    share_under,
)

GESTURES = ("rock", "paper", "scissors")


def _centres() -> dict[str, np.ndarray]:
    c = {g: np.zeros(NUM_DOF) for g in GESTURES}
    c["rock"][:20] = 90.0  # fist: every joint flexed
    c["paper"][:20] = 0.0
    c["scissors"][:20] = 90.0
    c["scissors"][4:12] = 0.0  # index and middle extended
    for g in GESTURES:
        c[g][24:] = [0.0, 0.0, 50.0]
    return c


def _samples(rng, n_per, spread=6.0):
    X, y = [], []
    for g, c in _centres().items():
        X.append(c + rng.normal(0.0, spread, size=(n_per, NUM_DOF)))
        y += [g] * n_per
    return np.vstack(X), np.array(y)


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(0)
    X, y = _samples(rng, 60)
    return GestureClassifier().fit(X, y), rng


def test_classifier_predicts_held_out_points(trained):
    clf, _ = trained
    X, y = _samples(np.random.default_rng(1), 40)
    pred = clf.predict(X)
    assert pred.dtype.kind == "U"
    assert np.mean(pred == y) > 0.98
    assert set(clf.classes_.tolist()) == set(GESTURES)
    params = clf.svc_.get_params()
    assert params["gamma"] == 1e-4 and params["C"] == 10.0 and params["decision_function_shape"] == "ovo"


def test_predict_agrees_with_svc_off_ties(trained):
    clf, _ = trained
    X = np.random.default_rng(2).uniform(-20, 110, size=(500, NUM_DOF))
    np.testing.assert_array_equal(clf.predict(X), clf.svc_.predict(X).astype(str))


def test_transition_rows_are_ignored():
    rng = np.random.default_rng(3)
    X, y = _samples(rng, 30)
    # transition poses planted on top of the paper cluster would flip it if used
    Xt = np.vstack([X, _centres()["paper"] + rng.normal(0, 3, size=(200, NUM_DOF))])
    yt = np.concatenate([y, ["transition"] * 200])
    clf = GestureClassifier().fit(Xt, yt)
    assert "transition" not in clf.classes_
    assert clf.poses_.shape == (90, NUM_DOF)
    assert clf.predict(_centres()["paper"][None])[0] == "paper"


def test_classifier_rejects_unknown_labels():
    X, y = _samples(np.random.default_rng(4), 5)
    y = y.copy()
    y[0] = "lizard"
    with pytest.raises(ValueError, match="lizard"):
        GestureClassifier().fit(X, y)
    with pytest.raises(ValueError, match=r"\(T, 27\)"):
        GestureClassifier().fit(np.zeros((3, 20)), ["rock", "paper", "rock"])


def test_classifier_save_load_round_trip(tmp_path, trained):
    clf, _ = trained
    path = tmp_path / "clf.npz"
    clf.save(path)
    with np.load(path, allow_pickle=False) as z:
        assert z["labels"].dtype.kind == "U"
    loaded = GestureClassifier.load(path)
    X = np.random.default_rng(5).uniform(-40, 130, size=(300, NUM_DOF))
    np.testing.assert_array_equal(loaded.predict(X), clf.predict(X))
    assert loaded.gamma == clf.gamma and loaded.C == clf.C


@pytest.mark.parametrize("field,value", [
    ("labels", None),
    ("poses", np.zeros((5, 20))),
    ("labels", np.array(["rock"] * 3)),
    ("gamma", np.float64(-1.0)),
    ("dof_names", np.array(["a"] * NUM_DOF)),
    ("format_version", np.int64(7)),
])
def test_classifier_load_rejects_bad_fields(tmp_path, trained, field, value):
    clf, _ = trained
    good = tmp_path / "good.npz"
    clf.save(good)
    with np.load(good, allow_pickle=False) as z:
        fields = {k: z[k] for k in z.files}
    if value is None:
        del fields[field]
    else:
        fields[field] = value
    bad = tmp_path / "bad.npz"
    np.savez(bad, **fields)
    with pytest.raises(ValueError, match=rf"bad\.npz.*'{field}'"):
        GestureClassifier.load(bad)


# -- metrics --------------------------------------------------------------

def test_gesture_accuracy_and_confusion():
    true = ["rock", "paper", "transition", "scissors", "paper", ""]
    pred = ["rock", "rock", "paper", "scissors", "paper", "rock"]
    # 3 of the 4 labelled, non-transition frames are right
    assert gesture_accuracy(pred, true) == pytest.approx(0.75)
    conf = confusion_counts(pred, true)
    assert conf["paper"] == {"rock": 1, "paper": 1, "scissors": 0}
    assert conf["rock"]["rock"] == 1 and conf["scissors"]["scissors"] == 1
    assert sum(sum(r.values()) for r in conf.values()) == 4
    assert np.isnan(gesture_accuracy(["rock"], ["transition"]))
    with pytest.raises(ValueError, match="pred_labels"):
        gesture_accuracy(["rock"], ["rock", "paper"])


def _kp_pair():
    true = np.zeros((2, NUM_KEYPOINTS, 3))
    est = true.copy()
    est[0, 3] = [3.0, 4.0, 0.0]  # distance 5
    est[0, 7] = [0.0, 0.0, 1.0]  # distance 1
    est[1, :, 0] = 2.0  # every keypoint 2 away
    return est, true


def test_max_keypoint_distance_and_share():
    est, true = _kp_pair()
    np.testing.assert_allclose(max_keypoint_distance(est, true), [5.0, 2.0])
    assert share_under([5.0, 2.0], 2.5) == 0.5
    assert share_under([2.5, 2.4, np.nan]) == 0.5  # strictly below; NaN frames skipped
    assert np.isnan(share_under([np.nan]))
    with pytest.raises(ValueError, match=r"\(T, 22, 3\)"):
        max_keypoint_distance(np.zeros((2, 21, 3)), np.zeros((2, 21, 3)))


def test_unlabelled_truth_keypoints_are_skipped():
    est, true = _kp_pair()
    true[0, 3] = np.nan
    np.testing.assert_allclose(max_keypoint_distance(est, true), [1.0, 2.0])
    true[1] = np.nan
    out = max_keypoint_distance(est, true)
    assert out[0] == 1.0 and np.isnan(out[1])


def test_rms_keypoint_error():
    est, true = _kp_pair()
    # squared distances: 25 + 1 in frame 0, 22 * 4 in frame 1, over 44 keypoints
    assert rms_keypoint_error(est, true) == pytest.approx(np.sqrt((26.0 + 88.0) / 44.0))


def test_rms_joint_error_wraps_rotation():
    est = np.zeros((2, NUM_DOF))
    true = np.zeros((2, NUM_DOF))
    est[:, 0] = [3.0, -3.0]  # joint: rms 3
    est[:, 21] = [179.0, 179.0]
    true[:, 21] = [-179.0, -179.0]  # wrapped difference 358 -> -2: rms 2
    est[:, 25] = [4.0, 0.0]  # position: rms sqrt(8)
    per_dof, overall = rms_joint_error(est, true)
    assert per_dof.shape == (NUM_DOF,)
    assert per_dof[0] == pytest.approx(3.0)
    assert per_dof[21] == pytest.approx(2.0)
    assert per_dof[25] == pytest.approx(np.sqrt(8.0))
    assert per_dof[1] == 0.0
    assert overall == pytest.approx(np.sqrt((18.0 + 8.0 + 16.0) / (2 * NUM_DOF)))


# -- report ---------------------------------------------------------------

def test_evaluate_tracks_report(trained):
    clf, _ = trained
    c = _centres()
    frames = np.array([10, 11, 12, 13])
    poses = np.vstack([c["rock"], c["paper"], c["scissors"], c["paper"]])
    kp = np.zeros((4, NUM_KEYPOINTS, 3))
    kp[1, 0] = [0.0, 3.0, 0.0]
    labels = {10: "rock", 11: "paper", 12: "rock", 13: "transition", 99: "paper"}
    truth_kp = np.zeros((3, NUM_KEYPOINTS, 3))
    truth_poses = np.vstack([c["paper"], c["paper"], c["rock"]])  # frames 11, 12, 50
    truth = (np.array([11, 12, 50]), truth_poses, truth_kp)
    report = evaluate_tracks(frames, poses, kp, labels, truth, clf, threshold=2.5)
    text = json.dumps(report, allow_nan=False)
    assert json.loads(text) == report

    cls = report["classification"]
    assert cls["accuracy"] == pytest.approx(2 / 3)  # frame 12 is scissors, labelled rock
    assert cls["n_labelled"] == 3 and cls["n_transition"] == 1 and cls["n_labels_not_tracked"] == 1
    assert cls["confusion"]["rock"]["scissors"] == 1
    assert cls["predictions"] == {"10": "rock", "11": "paper", "12": "scissors", "13": "paper"}

    tr = report["truth"]
    assert tr["frames"] == [11, 12]
    assert tr["max_keypoint_distance"] == [pytest.approx(3.0), 0.0]
    assert tr["share_under_threshold"] == 0.5
    assert tr["rms_keypoint_error"] == pytest.approx(np.sqrt(9.0 / 44.0))
    assert set(tr["rms_joint_error_per_dof"]) == set(DOF_NAMES)
    # frame 11 matches; frame 12 is scissors vs paper
    expected = np.sqrt(np.mean((c["scissors"] - c["paper"]) ** 2) / 2)
    assert tr["rms_joint_error"] == pytest.approx(expected)


def test_evaluate_tracks_without_labels_or_truth():
    frames = np.arange(3)
    report = evaluate_tracks(frames, np.zeros((3, NUM_DOF)), None)
    assert report["classification"] is None and report["truth"] is None and report["n_frames"] == 3
    json.dumps(report, allow_nan=False)
    with pytest.raises(ValueError, match=r"poses: expected shape \(3, 27\)"):
        evaluate_tracks(frames, np.zeros((2, NUM_DOF)), None)


def test_labelled_poses_skips_transitions_and_frames_without_truth():
    from coordinator.evaluation.metrics import labelled_poses

    frames = np.array([10, 15, 20])
    poses = np.arange(3 * 27, dtype=float).reshape(3, 27)
    X, y = labelled_poses({20: "rock", 10: "paper", 15: "transition", 25: "scissors"}, frames, poses)
    assert y == ["paper", "rock"]
    np.testing.assert_array_equal(X, poses[[0, 2]])
    X, y = labelled_poses({15: "transition"}, frames, poses)
    assert X.shape == (0, 27) and y == []


# --------------------------------------------------------------------------- phalanx evaluate


def test_evaluate_refuses_tracks_of_another_take(tmp_path):
    """`phalanx evaluate` of tracks that record their take, on a twin take (the same
    sequence.toml and calibration, another first frame): one line naming the file;
    tracks that record none are scored as before."""
    import shutil

    from common.sequence import Sequence
    from export_tools import CAMERAS, make_take, one_line_error, run, write_tracks

    take = make_take(tmp_path)
    seq = take["seq"]
    recorded = write_tracks(tmp_path / "recorded.npz", take["frames"], take["poses"], take["shape"], CAMERAS,
                            sequence=Sequence.open(seq).identity())
    twin = tmp_path / "twin"
    shutil.copytree(seq, twin)
    (twin / "cam_0" / "000000.png").write_bytes((seq / "cam_0" / "000002.png").read_bytes())
    line = one_line_error(run("evaluate", recorded, twin))
    assert "recorded.npz" in line and "'sequence_json'" in line and "cam_0" in line and "another sequence" in line
    r = run("evaluate", recorded, seq)
    assert r.exit_code == 0 and f"frames tracked: {len(take['frames'])}" in r.output, r.output
    r = run("evaluate", take["tracks"], twin)  # no take recorded
    assert r.exit_code == 0 and f"frames tracked: {len(take['frames'])}" in r.output, r.output


def test_evaluate_says_its_units_and_what_it_did_not_score(tmp_path):
    """The keypoint error in the sequence's units; without a classifier or a
    truth.npz, a line each saying that score was left out."""
    from common.sequence import Sequence
    from export_tools import make_take, run

    take = make_take(tmp_path)
    seq = take["seq"]
    units = Sequence.open(seq).info.units
    assert units == "cm"
    r = run("evaluate", take["tracks"], seq)
    assert r.exit_code == 0, r.output
    assert "RMS keypoint error: " in r.output and r.output.split("RMS keypoint error: ")[1].split("\n")[0].endswith(
        " cm")
    assert "gesture accuracy: not scored (no --classifier)" in r.output
    assert "keypoint errors: not scored" not in r.output
    (seq / "truth.npz").unlink()
    r = run("evaluate", take["tracks"], seq)
    assert r.exit_code == 0, r.output
    assert f"keypoint errors: not scored ({seq} has no truth.npz)" in r.output
    assert "RMS keypoint error" not in r.output
