"""Scoring tracks: the seed's gesture classifier (Section 4.1) and keypoint metrics (Section 5.1).

- ``GestureClassifier``: RBF SVM, gamma = 1e-4, C = 10, one-versus-one, on raw
  27-value poses, trained on rock/paper/scissors frames ("transition" left out).
  Inconsistent one-versus-one votes go to the first class in the seed's order,
  rock (Section 4.1), not to scikit-learn's alphabetical first.
- Keypoint metrics: per-frame maximum keypoint distance (the seed's per-frame
  error), the share of frames under a threshold (2.5 world units), RMS errors.
- ``evaluate_tracks``: all of it as one JSON-serialisable report.
"""
from __future__ import annotations

import math
import os
import zipfile
from typing import Mapping, Sequence

import numpy as np

from common.file_kinds import describe_npz, wrong_kind
from common.pose import DOF_NAMES, NUM_DOF, NUM_KEYPOINTS, WRAP_MASK, wrap_degrees

__all__ = [
    "GESTURES",
    "TRANSITION",
    "CLASSIFIER_FORMAT_VERSION",
    "GestureClassifier",
    "gesture_accuracy",
    "confusion_counts",
    "max_keypoint_distance",
    "share_under",
    "rms_keypoint_error",
    "rms_joint_error",
    "evaluate_tracks",
]

# order matters: it breaks one-versus-one ties (the seed's "rock" default)
GESTURES: tuple[str, ...] = ("rock", "paper", "scissors")
TRANSITION = "transition"
CLASSIFIER_FORMAT_VERSION = 1
CLASSIFIER_KIND = describe_npz((), "phalanx.gesture_classifier")
_LABEL_DTYPE = "<U16"


def _labels_array(labels: Sequence[str] | np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(labels)
    if a.ndim != 1:
        raise ValueError(f"{what}: expected shape (T,), got {a.shape}")
    if a.size and a.dtype.kind not in "UO":
        raise ValueError(f"{what}: expected strings, got dtype {a.dtype}")
    return a.astype(str)


def _poses_2d(poses: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != NUM_DOF:
        raise ValueError(f"{what}: expected shape (T, {NUM_DOF}), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what}: contains non-finite values")
    return p


def labelled_poses(labels: Mapping[int, str], frames: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """The rock/paper/scissors training set of 4.1: the poses of the labelled
    frames that have one, "transition" rows left out."""
    row = {int(f): i for i, f in enumerate(np.asarray(frames).tolist())}
    keep = [(row[int(f)], lab) for f, lab in sorted(labels.items()) if lab != "transition" and int(f) in row]
    X = np.asarray([poses[i] for i, _ in keep], dtype=np.float64).reshape(-1, NUM_DOF)
    return X, [lab for _, lab in keep]


class GestureClassifier:
    """Rock/paper/scissors RBF SVM of Section 4.1 (no normalisation of the poses)."""

    def __init__(self, gamma: float = 1e-4, C: float = 10.0):
        self.gamma = gamma
        self.C = C

    def fit(self, poses: np.ndarray, labels: Sequence[str] | np.ndarray) -> "GestureClassifier":
        X = _poses_2d(poses, "poses")
        y = _labels_array(labels, "labels")
        if y.shape[0] != X.shape[0]:
            raise ValueError(f"labels: expected shape ({X.shape[0]},) to match poses, got {y.shape}")
        keep = y != TRANSITION
        bad = sorted(set(y[keep].tolist()) - set(GESTURES))
        if bad:
            raise ValueError(f"labels: unknown label(s) {bad}; expected {list(GESTURES)} or {TRANSITION!r}")
        X, y = X[keep], y[keep]
        if len(set(y.tolist())) < 2:
            raise ValueError(f"labels: need at least two of {list(GESTURES)} to train, got {sorted(set(y.tolist()))}")
        for name in ("gamma", "C"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: expected a finite value > 0, got {getattr(self, name)!r}")
        from sklearn.svm import SVC  # here: scoring keypoints needs no scikit-learn (2-3 s to import)

        self.svc_ = SVC(
            kernel="rbf", gamma=float(self.gamma), C=float(self.C), decision_function_shape="ovo"
        ).fit(X, y)
        self.classes_ = self.svc_.classes_.astype(str)
        self.poses_ = X
        self.labels_ = y.astype(_LABEL_DTYPE)
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "svc_"):
            raise RuntimeError("GestureClassifier is not fitted: call fit() or GestureClassifier.load()")

    def predict(self, poses: np.ndarray) -> np.ndarray:
        """Labels (T,) as strings; one-versus-one votes, ties to the earliest of GESTURES."""
        self._check_fitted()
        X = _poses_2d(poses, "poses")
        if X.shape[0] == 0:
            return np.empty(0, dtype=_LABEL_DTYPE)
        classes = self.classes_
        k = len(classes)
        if k == 2:
            return self.svc_.predict(X).astype(_LABEL_DTYPE)
        dec = self.svc_.decision_function(X)  # (T, k(k-1)/2), pairs (i, j), i < j
        votes = np.zeros((X.shape[0], k), dtype=np.int64)
        pair = 0
        for i in range(k):
            for j in range(i + 1, k):
                # libsvm: a positive decision value is a vote for the pair's first class
                pos = dec[:, pair] > 0
                votes[:, i] += pos
                votes[:, j] += ~pos
                pair += 1
        priority = np.array([GESTURES.index(c) for c in classes])
        # most votes first, then the seed's class order
        best = _argmax_with_priority(votes, priority)
        return classes[best].astype(_LABEL_DTYPE)

    # -- persistence ------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Store the training set and hyper-parameters (no pickle); ``load`` refits."""
        self._check_fitted()
        with open(path, "wb") as fh:
            np.savez(
                fh,
                format_version=np.int64(CLASSIFIER_FORMAT_VERSION),
                kind=np.str_("phalanx.gesture_classifier"),
                gamma=np.float64(self.gamma),
                C=np.float64(self.C),
                poses=self.poses_,
                labels=self.labels_.astype(_LABEL_DTYPE),
                dof_names=np.array(DOF_NAMES, dtype="<U32"),
            )

    @classmethod
    def load(cls, path: str | os.PathLike) -> "GestureClassifier":
        """Read a file written by ``save`` and refit (SVC training is deterministic)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                fields = {name: z[name] for name in z.files}
        except FileNotFoundError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise ValueError(f"{os.fspath(path)}: not a readable .npz file ({exc})") from exc

        def fail(field: str, why: str):
            raise ValueError(f"{os.fspath(path)}: field {field!r}: {why}")

        other = wrong_kind(fields, CLASSIFIER_KIND)
        if other is not None:
            raise ValueError(f"{os.fspath(path)}: {other}, not {CLASSIFIER_KIND}")
        for name in ("format_version", "kind", "gamma", "C", "poses", "labels", "dof_names"):
            if name not in fields:
                fail(name, "missing")
        kind = fields["kind"]
        if kind.dtype.kind != "U" or kind.shape != () or str(kind) != "phalanx.gesture_classifier":
            fail("kind", f"expected 'phalanx.gesture_classifier', got {kind!r}")
        v = fields["format_version"]
        if v.shape != () or v.dtype.kind not in "iu" or int(v) != CLASSIFIER_FORMAT_VERSION:
            fail("format_version", f"expected {CLASSIFIER_FORMAT_VERSION}, got {v!r}")
        hyper = {}
        for name in ("gamma", "C"):
            a = fields[name]
            if a.shape != () or a.dtype.kind != "f" or not math.isfinite(float(a)) or float(a) <= 0:
                fail(name, f"expected a finite float scalar > 0, got {a!r}")
            hyper[name] = float(a)
        names = fields["dof_names"]
        if names.dtype.kind != "U" or tuple(names.tolist()) != DOF_NAMES:
            fail("dof_names", "do not match common.pose.DOF_NAMES (pose layout changed?)")
        poses = fields["poses"]
        if poses.ndim != 2 or poses.shape[1] != NUM_DOF or poses.dtype.kind != "f":
            fail("poses", f"expected float shape (T, {NUM_DOF}), got {poses.dtype} {poses.shape}")
        if not np.all(np.isfinite(poses)):
            fail("poses", "contains non-finite values")
        labels = fields["labels"]
        if labels.dtype.kind != "U" or labels.shape != (poses.shape[0],):
            fail("labels", f"expected unicode shape ({poses.shape[0]},), got {labels.dtype} {labels.shape}")
        bad = sorted(set(labels.tolist()) - set(GESTURES))
        if bad:
            fail("labels", f"unknown label(s) {bad}")
        try:
            return cls(**hyper).fit(poses, labels)
        except ValueError as exc:
            raise ValueError(f"{os.fspath(path)}: cannot refit the classifier: {exc}") from exc


def _argmax_with_priority(votes: np.ndarray, priority: np.ndarray) -> np.ndarray:
    # priority < k, so subtracting priority / (k + 1) orders equal vote counts
    # by priority without ever overtaking a larger count
    score = votes - priority[None, :] / (len(priority) + 1.0)
    return np.argmax(score, axis=1)


# -- metrics --------------------------------------------------------------

def _labelled_mask(true: np.ndarray) -> np.ndarray:
    return np.isin(true, GESTURES)


def gesture_accuracy(pred_labels: Sequence[str] | np.ndarray, true_labels: Sequence[str] | np.ndarray) -> float:
    """Share of frames labelled rock/paper/scissors (not transition) predicted right; NaN if none."""
    pred = _labels_array(pred_labels, "pred_labels")
    true = _labels_array(true_labels, "true_labels")
    if pred.shape != true.shape:
        raise ValueError(f"pred_labels: expected shape {true.shape} to match true_labels, got {pred.shape}")
    m = _labelled_mask(true)
    if not m.any():
        return float("nan")
    return float(np.mean(pred[m] == true[m]))


def confusion_counts(
    pred_labels: Sequence[str] | np.ndarray, true_labels: Sequence[str] | np.ndarray
) -> dict[str, dict[str, int]]:
    """counts[true][pred] over labelled, non-transition frames (all three classes listed)."""
    pred = _labels_array(pred_labels, "pred_labels")
    true = _labels_array(true_labels, "true_labels")
    if pred.shape != true.shape:
        raise ValueError(f"pred_labels: expected shape {true.shape} to match true_labels, got {pred.shape}")
    counts = {t: {p: 0 for p in GESTURES} for t in GESTURES}
    for t, p in zip(true.tolist(), pred.tolist()):
        if t in counts and p in counts[t]:
            counts[t][p] += 1
    return counts


def _check_keypoints(kp_est: np.ndarray, kp_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = np.asarray(kp_est, dtype=np.float64)
    t = np.asarray(kp_true, dtype=np.float64)
    if e.ndim != 3 or e.shape[1:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"kp_est: expected shape (T, {NUM_KEYPOINTS}, 3), got {e.shape}")
    if t.shape != e.shape:
        raise ValueError(f"kp_true: expected shape {e.shape}, got {t.shape}")
    return e, t


def _keypoint_distances(kp_est: np.ndarray, kp_true: np.ndarray) -> np.ndarray:
    e, t = _check_keypoints(kp_est, kp_true)
    # ||k_est - k_true||_2 per frame and keypoint; NaN where the truth has no label
    return np.linalg.norm(e - t, axis=2)


def max_keypoint_distance(kp_est: np.ndarray, kp_true: np.ndarray) -> np.ndarray:
    """Per-frame max over keypoints of the 3D distance (seed Section 5.1), (T,).

    Keypoints whose truth is non-finite (not labelled) are skipped; a frame
    with none labelled gives NaN.
    """
    d = _keypoint_distances(kp_est, kp_true)
    d = np.where(np.isfinite(d), d, -np.inf)
    out = d.max(axis=1) if d.shape[0] else np.empty(0)
    return np.where(np.isfinite(out), out, np.nan)


def share_under(values: Sequence[float] | np.ndarray, threshold: float = 2.5) -> float:
    """Share of finite values strictly below ``threshold`` (seed: 2.5); NaN if none is finite."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan")
    return float(np.mean(v < threshold))


def rms_keypoint_error(kp_est: np.ndarray, kp_true: np.ndarray) -> float:
    """sqrt(mean over frames and labelled keypoints of the squared 3D distance)."""
    d = _keypoint_distances(kp_est, kp_true)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean(d * d)))


def rms_joint_error(poses_est: np.ndarray, poses_true: np.ndarray) -> tuple[np.ndarray, float]:
    """RMS error in pose space: (per-DoF (27,), overall over all entries).

    Differences of the wrapping rotations are wrapped to [-180, 180) first.
    The overall value mixes degrees and world units, as the seed notes
    (Section 5.1); the per-DoF values keep them apart.
    """
    e = _poses_2d(poses_est, "poses_est")
    t = np.asarray(poses_true, dtype=np.float64)
    if t.shape != e.shape:
        raise ValueError(f"poses_true: expected shape {e.shape}, got {t.shape}")
    if e.shape[0] == 0:
        return np.full(NUM_DOF, np.nan), float("nan")
    diff = e - t
    diff[:, WRAP_MASK] = wrap_degrees(diff[:, WRAP_MASK])
    per_dof = np.sqrt(np.mean(diff * diff, axis=0))
    return per_dof, float(np.sqrt(np.mean(diff * diff)))


# -- report ---------------------------------------------------------------

def _json_float(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def evaluate_tracks(
    frames: Sequence[int] | np.ndarray,
    poses: np.ndarray,
    keypoints3d: np.ndarray | None,
    labels: Mapping[int, str] | None = None,
    truth: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None,
    classifier: GestureClassifier | None = None,
    threshold: float = 2.5,
) -> dict:
    """One JSON-serialisable report for a tracked sequence.

    ``labels`` (frame -> rock/paper/scissors/transition) with a ``classifier``
    give the seed's classification score (Section 4.1); ``truth`` =
    (frames, poses, keypoints3d) gives the keypoint and joint metrics of
    Section 5.1 on the frames both hold.  Non-finite numbers appear as null.
    """
    fr = np.asarray(frames)
    if fr.ndim != 1 or (fr.size and fr.dtype.kind not in "iu"):
        raise ValueError(f"frames: expected integer shape (T,), got {fr.dtype} {fr.shape}")
    if np.unique(fr).size != fr.size:
        raise ValueError("frames: contains duplicates")
    p = _poses_2d(poses, "poses")
    if p.shape[0] != fr.shape[0]:
        raise ValueError(f"poses: expected shape ({fr.shape[0]}, {NUM_DOF}), got {p.shape}")
    kp = None
    if keypoints3d is not None:
        kp = np.asarray(keypoints3d, dtype=np.float64)
        if kp.shape != (fr.shape[0], NUM_KEYPOINTS, 3):
            raise ValueError(f"keypoints3d: expected shape ({fr.shape[0]}, {NUM_KEYPOINTS}, 3), got {kp.shape}")
    row_of = {int(f): i for i, f in enumerate(fr.tolist())}

    report: dict = {
        "n_frames": int(fr.shape[0]),
        "threshold": float(threshold),
        "classification": None,
        "truth": None,
    }

    if labels is not None and classifier is not None:
        # keys may arrive as strings (JSON) or numpy integers
        labels = {int(f): str(l) for f, l in labels.items()}
        lab_frames = sorted(labels)
        tracked = [f for f in lab_frames if f in row_of]
        true = np.array([labels[f] for f in tracked], dtype=_LABEL_DTYPE)
        bad = sorted(set(true.tolist()) - set(GESTURES) - {TRANSITION})
        if bad:
            raise ValueError(f"labels: unknown label(s) {bad}; expected {list(GESTURES)} or {TRANSITION!r}")
        rows = [row_of[f] for f in tracked]
        pred = classifier.predict(p[rows]) if rows else np.empty(0, dtype=_LABEL_DTYPE)
        scored = _labelled_mask(true)
        report["classification"] = {
            "accuracy": _json_float(gesture_accuracy(pred, true)),
            "n_labelled": int(scored.sum()),
            "n_transition": int(np.sum(true == TRANSITION)),
            "n_labels_not_tracked": len(lab_frames) - len(tracked),
            "confusion": confusion_counts(pred, true),
            "predictions": {str(f): str(l) for f, l in zip(tracked, pred.tolist())},
        }

    if truth is not None:
        t_frames, t_poses, t_kp = truth
        tf = np.asarray(t_frames)
        if tf.ndim != 1:
            raise ValueError(f"truth frames: expected shape (T,), got {tf.shape}")
        tp = np.asarray(t_poses, dtype=np.float64)
        if tp.shape != (tf.shape[0], NUM_DOF):
            raise ValueError(f"truth poses: expected shape ({tf.shape[0]}, {NUM_DOF}), got {tp.shape}")
        common = [int(f) for f in tf.tolist() if int(f) in row_of]
        t_row = {int(f): i for i, f in enumerate(tf.tolist())}
        est_rows = [row_of[f] for f in common]
        tru_rows = [t_row[f] for f in common]
        per_dof, overall = rms_joint_error(p[est_rows], tp[tru_rows]) if common else (np.full(NUM_DOF, np.nan), float("nan"))
        tr: dict = {
            "n_frames": len(common),
            "frames": common,
            "rms_joint_error": _json_float(overall),
            "rms_joint_error_per_dof": {n: _json_float(v) for n, v in zip(DOF_NAMES, per_dof)},
            "max_keypoint_distance": None,
            "share_under_threshold": None,
            "rms_keypoint_error": None,
        }
        if kp is not None and t_kp is not None:
            tk = np.asarray(t_kp, dtype=np.float64)
            if tk.shape != (tf.shape[0], NUM_KEYPOINTS, 3):
                raise ValueError(
                    f"truth keypoints3d: expected shape ({tf.shape[0]}, {NUM_KEYPOINTS}, 3), got {tk.shape}"
                )
            est_kp, tru_kp = kp[est_rows], tk[tru_rows]
            per_frame = max_keypoint_distance(est_kp, tru_kp)
            tr["max_keypoint_distance"] = [_json_float(v) for v in per_frame]
            tr["share_under_threshold"] = _json_float(share_under(per_frame, threshold))
            tr["rms_keypoint_error"] = _json_float(rms_keypoint_error(est_kp, tru_kp))
        report["truth"] = tr
    return report
