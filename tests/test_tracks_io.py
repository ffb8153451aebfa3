"""tracks.npz: incremental writing, crash safety, and validation on load."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.errors import FormatError
from common.pose import DOF_NAMES, KEYPOINT_NAMES
from common.tracks import TracksWriter, load_tracks

CAMERAS = ["cam_0", "cam_1", "cam_2"]
SETTINGS = {"particles": 256, "iterations": 4, "gamma": 0.5, "dynamics": "simple"}


def result(i: int) -> dict:
    rng = np.random.default_rng(i)
    return dict(
        frame=100 + i,
        pose=rng.normal(size=27),
        keypoints3d=rng.normal(size=(22, 3)),
        chamfer=float(1.5 + i),
        ess=float(100 - i),
        cameras_used=np.array([True, i % 2 == 0, True]),
    )


def files_in(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir())


def test_round_trip(tmp_path: Path):
    path = tmp_path / "tracks.npz"
    with TracksWriter(path, SETTINGS, seed=7, camera_names=CAMERAS) as w:
        for i in range(5):
            w.append(**result(i))
    t = load_tracks(path)
    assert t.complete and t.format_version == 1 and len(t) == 5
    np.testing.assert_array_equal(t.frames, np.arange(100, 105))
    assert t.frames.dtype == np.int64 and t.poses.dtype == np.float64
    for i in range(5):
        r = result(i)
        np.testing.assert_array_equal(t.poses[i], r["pose"])
        np.testing.assert_array_equal(t.keypoints3d[i], r["keypoints3d"])
        assert t.chamfer[i] == r["chamfer"] and t.ess[i] == r["ess"]
        np.testing.assert_array_equal(t.cameras_used[i], r["cameras_used"])
    assert t.cameras_used.dtype == bool and t.cameras_used.shape == (5, 3)
    assert t.camera_names == tuple(CAMERAS)
    assert t.seed == 7 and t.settings == {**SETTINGS, "seed": 7}
    assert t.dof_names == DOF_NAMES and t.keypoint_names == KEYPOINT_NAMES
    assert t.index_of(103) == 3
    assert files_in(tmp_path) == ["tracks.npz"]


def test_raw_contents_need_no_pickle(tmp_path: Path):
    path = tmp_path / "tracks.npz"
    with TracksWriter(path, SETTINGS, seed=None, camera_names=CAMERAS) as w:
        w.append(**result(0))
    with np.load(path, allow_pickle=False) as z:
        assert set(z.files) == {
            "frames", "poses", "keypoints3d", "dof_names", "keypoint_names", "chamfer", "ess",
            "cameras_used", "camera_names", "settings_json", "format_version", "complete",
        }
        assert json.loads(str(z["settings_json"]))["seed"] is None
        assert int(z["format_version"]) == 1 and bool(z["complete"])


def test_interrupted_run_keeps_appended_frames(tmp_path: Path):
    path = tmp_path / "tracks.npz"
    # a large interval proves the final write comes from __exit__, not the throttle
    with pytest.raises(RuntimeError, match="worker died"):
        with TracksWriter(path, SETTINGS, seed=3, camera_names=CAMERAS, min_interval_s=3600) as w:
            for i in range(3):
                w.append(**result(i))
            raise RuntimeError("worker died")
    t = load_tracks(path)
    assert not t.complete
    np.testing.assert_array_equal(t.frames, [100, 101, 102])
    np.testing.assert_array_equal(t.poses[2], result(2)["pose"])
    assert files_in(tmp_path) == ["tracks.npz"]


def test_file_is_valid_while_writing(tmp_path: Path):
    path = tmp_path / "tracks.npz"
    w = TracksWriter(path, SETTINGS, seed=1, camera_names=CAMERAS, min_interval_s=0.0)
    t = load_tracks(path)
    assert len(t) == 0 and not t.complete and t.poses.shape == (0, 27) and t.cameras_used.shape == (0, 3)
    for i in range(4):
        w.append(**result(i))
        on_disk = load_tracks(path)
        assert len(on_disk) == i + 1 and not on_disk.complete
    w.close()
    assert load_tracks(path).complete
    w.close()  # closing twice is harmless
    with pytest.raises(ValueError, match="after close"):
        w.append(**result(9))


def test_throttle_and_flush(tmp_path: Path):
    path = tmp_path / "tracks.npz"
    w = TracksWriter(path, SETTINGS, seed=1, camera_names=CAMERAS, min_interval_s=3600)
    w.append(**result(0))
    w.append(**result(1))
    assert len(load_tracks(path)) == 0  # throttled: not rewritten yet
    w.flush()
    assert len(load_tracks(path)) == 2
    w.append(**result(2))
    w.close()
    t = load_tracks(path)
    assert len(t) == 3 and t.complete
    assert files_in(tmp_path) == ["tracks.npz"]


def test_default_throttle_writes_first_append_after_interval(tmp_path: Path, monkeypatch):
    import common.tracks as tracks_mod

    now = [1000.0]
    monkeypatch.setattr(tracks_mod.time, "monotonic", lambda: now[0])
    path = tmp_path / "tracks.npz"
    w = TracksWriter(path, SETTINGS, seed=1, camera_names=CAMERAS)
    now[0] += 0.2
    w.append(**result(0))
    assert len(load_tracks(path)) == 0
    now[0] += 0.4  # 0.6 s since the last write
    w.append(**result(1))
    assert len(load_tracks(path)) == 2
    w.close()


def test_append_checks(tmp_path: Path):
    w = TracksWriter(tmp_path / "tracks.npz", SETTINGS, seed=1, camera_names=CAMERAS)
    good = result(0)
    cases = [
        (dict(pose=np.zeros(26)), r"pose: expected shape \(27,\), got \(26,\)"),
        (dict(pose=np.full(27, np.nan)), "non-finite"),
        (dict(keypoints3d=np.zeros((21, 3))), r"keypoints3d: expected shape \(22, 3\), got \(21, 3\)"),
        (dict(cameras_used=[True, False]), r"cameras_used: expected shape \(3,\), got \(2,\)"),
        (dict(cameras_used=[2, 0, 1]), "booleans"),
        (dict(frame=1.5), "integer"),
        (dict(ess=-1.0), "ess"),
        (dict(chamfer=np.inf), "chamfer"),
    ]
    for change, match in cases:
        with pytest.raises(ValueError, match=match):
            w.append(**{**good, **change})
    w.append(**good)
    with pytest.raises(ValueError, match="twice"):
        w.append(**good)
    w.append(**{**result(1), "cameras_used": [1, 0, 1], "chamfer": np.nan})
    w.close()
    t = load_tracks(tmp_path / "tracks.npz")
    assert len(t) == 2 and np.isnan(t.chamfer[1])


def test_settings_handling(tmp_path: Path):
    with pytest.raises(ValueError, match="disagrees"):
        TracksWriter(tmp_path / "a.npz", {"seed": 1}, seed=2, camera_names=CAMERAS)
    with pytest.raises(ValueError, match="unique"):
        TracksWriter(tmp_path / "a.npz", {}, seed=2, camera_names=["c", "c"])
    settings = {"particles": np.int64(64), "sigma": np.array([1.0, 2.0]), "out": tmp_path, "seed": 5}
    with TracksWriter(tmp_path / "b.npz", settings, seed=5, camera_names=CAMERAS):
        pass
    t = load_tracks(tmp_path / "b.npz")
    assert t.settings == {"particles": 64, "sigma": [1.0, 2.0], "out": str(tmp_path), "seed": 5}


IDENTITY = {"name": "take", "root": "/data/take", "sequence_toml": "ab" * 32, "calibration_toml": "cd" * 32,
            "first_images": {"cam_0": "png:" + "ef" * 32, "cam_1": None, "cam_2": "video:" + "01" * 32}}


def test_the_take_is_recorded_and_old_files_have_none(tmp_path: Path):
    path = tmp_path / "tracks.npz"
    with TracksWriter(path, SETTINGS, seed=7, camera_names=CAMERAS, sequence=IDENTITY) as w:
        w.append(**result(0))
    t = load_tracks(path)
    assert t.sequence == IDENTITY and t.complete and len(t) == 1
    with np.load(path, allow_pickle=False) as z:
        assert json.loads(str(z["sequence_json"])) == IDENTITY
    # resumed from such a file, the writer records the take it is given
    again = tmp_path / "again.npz"
    with TracksWriter(again, SETTINGS, seed=7, camera_names=CAMERAS, previous=t, sequence=IDENTITY) as w:
        w.append(**result(1))
    assert load_tracks(again).sequence == IDENTITY and len(load_tracks(again)) == 2
    # without one (a file of before, a live run's cameras): no key, and None on load
    bare = tmp_path / "bare.npz"
    with TracksWriter(bare, SETTINGS, seed=7, camera_names=CAMERAS):
        pass
    with np.load(bare, allow_pickle=False) as z:
        assert "sequence_json" not in z.files
    assert load_tracks(bare).sequence is None


def test_sequence_mismatch_says_what_differs():
    from common.tracks import sequence_mismatch

    assert sequence_mismatch(None, IDENTITY) is None
    assert sequence_mismatch(IDENTITY, {**IDENTITY, "root": "/moved/take"}) is None
    other = {**IDENTITY, "root": "/data/r128", "sequence_toml": "00" * 32,
             "first_images": {**IDENTITY["first_images"], "cam_0": "png:" + "11" * 32}}
    text = sequence_mismatch(IDENTITY, other)
    assert text == ("made from sequence 'take' at /data/take, not /data/r128 (they differ in sequence.toml, "
                    "the first frame's images of cam_0)")
    # the same folder, changed since
    assert "before it changed" in sequence_mismatch(IDENTITY, {**IDENTITY, "calibration_toml": "22" * 32})
    # a take calibrated again is still the take where the calibration is left out
    assert sequence_mismatch(IDENTITY, {**IDENTITY, "calibration_toml": "22" * 32}, calibration=False) is None
    # what either side could not read, and a folder against a video, are not compared
    unread = {**IDENTITY, "sequence_toml": None, "first_images": {"cam_0": None, "cam_1": "png:" + "33" * 32,
                                                                  "cam_2": "png:" + "44" * 32}}
    assert sequence_mismatch(IDENTITY, unread) is None


# --------------------------------------------------------------------------- malformed files


def _good_arrays(tmp_path: Path) -> dict[str, np.ndarray]:
    path = tmp_path / "good.npz"
    with TracksWriter(path, SETTINGS, seed=7, camera_names=CAMERAS) as w:
        for i in range(4):
            w.append(**result(i))
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _set(key, fn):
    def mutate(a):
        a[key] = fn(a[key])
    return mutate


def _poke(key, index, value):
    def mutate(a):
        a[key] = a[key].copy()
        a[key][index] = value
    return mutate


KEYS = [
    "frames", "poses", "keypoints3d", "dof_names", "keypoint_names", "chamfer", "ess",
    "cameras_used", "camera_names", "settings_json", "format_version", "complete",
]

BAD_TRACKS = [(f"missing_{k}", (lambda k: lambda a: a.pop(k))(k), k) for k in KEYS] + [
    ("frames_2d", _set("frames", lambda v: v[:, None]), "frames"),
    ("frames_float", _set("frames", lambda v: v.astype(float)), "frames"),
    ("frames_duplicate", _set("frames", lambda v: np.zeros_like(v)), "frames"),
    ("poses_26", _set("poses", lambda v: v[:, :26]), "poses"),
    ("poses_fewer_rows", _set("poses", lambda v: v[:3]), "poses"),
    ("poses_nan", _poke("poses", (1, 3), np.nan), "poses"),
    ("poses_inf", _poke("poses", (0, 26), -np.inf), "poses"),
    ("poses_strings", _set("poses", lambda v: v.astype(str)), "poses"),
    ("keypoints_shape", _set("keypoints3d", lambda v: v[:, :, :2]), "keypoints3d"),
    ("keypoints_nan", _poke("keypoints3d", (2, 5, 1), np.nan), "keypoints3d"),
    ("dof_names_reordered", _set("dof_names", lambda v: v[::-1]), "dof_names"),
    ("keypoint_names_renamed", _poke("keypoint_names", 0, "thumb_base"), "keypoint_names"),
    ("keypoint_names_object", _set("keypoint_names", lambda v: v.astype(object)), "keypoint_names"),
    ("chamfer_shape", _set("chamfer", lambda v: v[:2]), "chamfer"),
    ("chamfer_negative", _poke("chamfer", 0, -1.0), "chamfer"),
    ("ess_inf", _poke("ess", 0, np.inf), "ess"),
    ("cameras_used_int", _set("cameras_used", lambda v: v.astype(np.int8)), "cameras_used"),
    ("cameras_used_columns", _set("cameras_used", lambda v: v[:, :2]), "cameras_used"),
    ("camera_names_duplicate", _set("camera_names", lambda v: np.array(["a", "a", "b"])), "camera_names"),
    ("camera_names_empty", _set("camera_names", lambda v: v[:0]), "camera_names"),
    ("settings_not_json", _set("settings_json", lambda v: np.array("{particles: 3")), "settings_json"),
    ("settings_not_object", _set("settings_json", lambda v: np.array("[1, 2]")), "settings_json"),
    ("settings_bad_seed", _set("settings_json", lambda v: np.array('{"seed": "x"}')), "settings_json"),
    ("format_version_2", _set("format_version", lambda v: np.array(2)), "format_version"),
    ("format_version_str", _set("format_version", lambda v: np.array("1")), "format_version"),
    ("complete_int", _set("complete", lambda v: np.array(1)), "complete"),
    ("complete_vector", _set("complete", lambda v: np.array([True])), "complete"),
    ("sequence_not_json", lambda a: a.update(sequence_json=np.array("{name: x")), "sequence_json"),
    ("sequence_not_object", lambda a: a.update(sequence_json=np.array('["take"]')), "sequence_json"),
    ("sequence_not_str", lambda a: a.update(sequence_json=np.array(3)), "sequence_json"),
    ("sequence_images_list", lambda a: a.update(sequence_json=np.array('{"first_images": [1]}')),
     "sequence_json"),
]


@pytest.mark.parametrize("mutate,field", [(m, f) for _, m, f in BAD_TRACKS], ids=[i for i, _, _ in BAD_TRACKS])
def test_bad_tracks(tmp_path: Path, mutate, field: str):
    a = _good_arrays(tmp_path)
    mutate(a)
    path = tmp_path / "tracks.npz"
    with open(path, "wb") as f:
        np.savez(f, **a)
    with pytest.raises(FormatError) as err:
        load_tracks(path)
    msg = str(err.value)
    assert "tracks.npz" in msg and err.value.path == str(path)
    assert f"'{field}'" in msg and err.value.field == field


def test_not_an_npz(tmp_path: Path):
    path = tmp_path / "tracks.npz"
    path.write_bytes(b"definitely not a zip")
    with pytest.raises(FormatError, match="tracks.npz") as err:
        load_tracks(path)
    assert err.value.field is None
    with pytest.raises(FormatError, match="missing"):
        load_tracks(tmp_path / "absent.npz")
