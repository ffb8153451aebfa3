"""Sequence directory: round trips, videos, and errors that name file and field."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from common.errors import FormatError
from common.pose import DOF_NAMES, KEYPOINT_NAMES
from common.sequence import (
    Keypoints2D,
    Sequence,
    SequenceInfo,
    SequenceWriter,
    Truth,
    atomic_path,
    staged_sequence,
    write_video,
)

W, H = 64, 48
FIRST, NUM = 120, 6
CAMERAS = ("cam_0", "cam_1")


def make_info(**overrides) -> SequenceInfo:
    d = dict(
        name="unit", fps=30.0, first_frame=FIRST, num_frames=NUM, image_size=(W, H),
        kind="silhouette", cameras=CAMERAS, units="seed",
    )
    d.update(overrides)
    return SequenceInfo(**d)


def make_mask(cam: int, frame: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    cx, cy = 15 + 3 * (frame - FIRST) + 10 * cam, 24
    disc = (xx - cx) ** 2 + (yy - cy) ** 2 <= 9**2
    bar = (xx >= 45) & (xx < 52) & (yy >= 5) & (yy < 40 - 2 * (frame - FIRST))
    return disc | bar


def make_keypoints() -> Keypoints2D:
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 40, size=(22, 3))
    kp[:, 2] = np.where(np.arange(22) % 2, 10.0, 1.0)
    return Keypoints2D({FIRST: {"cam_0": kp, "cam_1": kp + 1}, FIRST + 5: {"cam_1": kp * 0.5}})


def make_truth(frames=None) -> Truth:
    rng = np.random.default_rng(1)
    frames = np.arange(FIRST, FIRST + NUM) if frames is None else np.asarray(frames)
    t = len(frames)
    return Truth(frames=frames, poses=rng.normal(size=(t, 27)), keypoints3d=rng.normal(size=(t, 22, 3)))


LABELS = {FIRST: "rock", FIRST + 5: "paper"}


@pytest.fixture
def seq_dir(tmp_path: Path) -> Path:
    root = tmp_path / "seq"
    w = SequenceWriter(root, make_info())
    for c, cam in enumerate(CAMERAS):
        for f in range(FIRST, FIRST + NUM):
            w.write_frame(cam, f, make_mask(c, f))
    w.write_labels(LABELS)
    w.write_keypoints2d(make_keypoints())
    w.write_truth(make_truth())
    return root


def assert_names(err: pytest.ExceptionInfo[FormatError], filename: str, field: str | None) -> None:
    msg = str(err.value)
    assert filename in msg and filename in err.value.path
    if field is not None:
        assert field in msg
        assert err.value.field is not None and field in err.value.field


def no_temp_files(root: Path) -> bool:
    return not any(".tmp" in p.name for p in root.rglob("*"))


# --------------------------------------------------------------------------- errors


def test_format_error_message_and_attributes():
    e = FormatError("seq/sequence.toml", "num_frames", "expected a positive integer, got -3")
    assert str(e) == "seq/sequence.toml: field 'num_frames': expected a positive integer, got -3"
    assert (e.path, e.field, e.line) == ("seq/sequence.toml", "num_frames", None)
    assert isinstance(e, ValueError)
    e2 = FormatError("labels.csv", "label", "bad", line=4)
    assert str(e2) == "labels.csv: line 4: field 'label': bad"


# --------------------------------------------------------------------------- round trips


def test_info_round_trip(tmp_path: Path):
    info = make_info()
    assert SequenceInfo.from_dict(info.to_dict()) == info
    info.write(tmp_path / "sequence.toml")
    assert SequenceInfo.read(tmp_path / "sequence.toml") == info
    no_units = make_info(units=None)
    assert "units" not in no_units.to_dict()
    no_units.write(tmp_path / "sequence.toml")
    assert SequenceInfo.read(tmp_path / "sequence.toml").units is None


def test_sequence_round_trip(seq_dir: Path):
    with Sequence.open(seq_dir) as seq:
        assert seq.info == make_info()
        np.testing.assert_array_equal(seq.frames, np.arange(FIRST, FIRST + NUM))
        assert seq.calibration_path == seq_dir / "calibration.toml"
        assert (seq_dir / "cam_1" / "000123.png").is_file()
        for f in seq.frames:
            sil = seq.read_silhouettes(int(f))
            assert sil.shape == (2, H, W) and sil.dtype == bool
            for c in range(2):
                np.testing.assert_array_equal(sil[c], make_mask(c, int(f)))
        assert set(np.unique(seq.read_frame("cam_0", FIRST))) == {0, 255}
        only1 = seq.read_silhouettes(FIRST + 2, cameras=["cam_1"])
        np.testing.assert_array_equal(only1[0], make_mask(1, FIRST + 2))
        assert seq.labels() == LABELS
        kp = seq.keypoints2d()
        ref = make_keypoints()
        assert kp.frames.keys() == ref.frames.keys()
        for f in ref.frames:
            for cam in ref.frames[f]:
                np.testing.assert_array_equal(kp.frames[f][cam], ref.frames[f][cam])
        stacked = kp.stack(FIRST + 5, CAMERAS)
        assert stacked.shape == (2, 22, 3) and np.all(stacked[0] == 0)
        truth = seq.truth()
        ref_t = make_truth()
        np.testing.assert_array_equal(truth.frames, ref_t.frames)
        np.testing.assert_array_equal(truth.poses, ref_t.poses)
        np.testing.assert_array_equal(truth.keypoints3d, ref_t.keypoints3d)
        assert truth.dof_names == DOF_NAMES and truth.keypoint_names == KEYPOINT_NAMES
    assert no_temp_files(seq_dir)


def test_optional_files_absent(tmp_path: Path):
    SequenceWriter(tmp_path / "s", make_info())
    seq = Sequence.open(tmp_path / "s")
    assert seq.labels() == {}
    assert seq.keypoints2d() is None
    assert seq.truth() is None


def test_rgb_round_trip(tmp_path: Path):
    info = make_info(kind="rgb", cameras=("left",), num_frames=2)
    w = SequenceWriter(tmp_path / "rgb", info)
    rng = np.random.default_rng(2)
    images = {f: rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8) for f in info.frames}
    for f, im in images.items():
        w.write_frame("left", int(f), im)
    seq = Sequence.open(tmp_path / "rgb")
    for f, im in images.items():
        np.testing.assert_array_equal(seq.read_frame("left", int(f)), im)
    with pytest.raises(ValueError, match="segment"):
        seq.read_silhouettes(FIRST)


def test_writer_checks_inputs(tmp_path: Path):
    w = SequenceWriter(tmp_path / "s", make_info())
    with pytest.raises(ValueError, match=r"expected shape \(48, 64\), got \(48, 63\)"):
        w.write_frame("cam_0", FIRST, np.zeros((H, W - 1), bool))
    with pytest.raises(ValueError, match="unknown camera"):
        w.write_frame("cam_9", FIRST, np.zeros((H, W), bool))
    with pytest.raises(ValueError, match="outside"):
        w.write_frame("cam_0", FIRST + NUM, np.zeros((H, W), bool))
    with pytest.raises(FormatError, match="label"):
        w.write_labels({FIRST: "lizard"})
    with pytest.raises(FormatError, match="cam_7"):
        w.write_keypoints2d(Keypoints2D({FIRST: {"cam_7": np.zeros((22, 3))}}))
    with pytest.raises(ValueError, match="expected shape"):
        Truth(frames=np.arange(3), poses=np.zeros((3, 26)), keypoints3d=np.zeros((3, 22, 3)))
    assert not (tmp_path / "s" / "labels.csv").exists()
    assert not (tmp_path / "s" / "keypoints2d.json").exists()


def test_atomic_path_keeps_old_file_on_error(tmp_path: Path):
    target = tmp_path / "x.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash mid-write")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.txt"]


# --------------------------------------------------------------------------- sequence.toml


def _write_toml(root: Path, d: dict) -> None:
    root.mkdir(exist_ok=True)
    (root / "sequence.toml").write_text(tomli_w.dumps(d))


BAD_INFO = [
    ("name", None), ("name", ""), ("name", 3),
    ("fps", None), ("fps", 0), ("fps", -30.0), ("fps", "fast"), ("fps", True),
    ("first_frame", None), ("first_frame", -1), ("first_frame", 1.5),
    ("num_frames", None), ("num_frames", -3), ("num_frames", 0), ("num_frames", "6"),
    ("image_size", None), ("image_size", [64]), ("image_size", [64, 0]), ("image_size", [64.0, 48]),
    ("image_size", [64, 48, 3]),
    ("kind", None), ("kind", "depth"),
    ("cameras", None), ("cameras", []), ("cameras", ["cam_0", "cam_0"]), ("cameras", "cam_0"),
    ("cameras", ["a/b"]), ("cameras", [""]),
    ("units", 3), ("units", ""),
]


@pytest.mark.parametrize("key,value", BAD_INFO, ids=[f"{k}={v!r}" for k, v in BAD_INFO])
def test_bad_sequence_toml(tmp_path: Path, key: str, value):
    d = make_info().to_dict()
    if value is None:
        del d[key]
    else:
        d[key] = value
    _write_toml(tmp_path / "s", d)
    with pytest.raises(FormatError) as err:
        Sequence.open(tmp_path / "s")
    assert_names(err, "sequence.toml", key)


def test_num_frames_message(tmp_path: Path):
    d = make_info().to_dict()
    d["num_frames"] = -3
    _write_toml(tmp_path / "s", d)
    with pytest.raises(FormatError) as err:
        Sequence.open(tmp_path / "s")
    assert str(err.value).endswith("sequence.toml: field 'num_frames': expected a positive integer, got -3")


def test_missing_or_invalid_sequence_toml(tmp_path: Path):
    (tmp_path / "s").mkdir()
    with pytest.raises(FormatError) as err:
        Sequence.open(tmp_path / "s")
    assert_names(err, "sequence.toml", None)
    (tmp_path / "s" / "sequence.toml").write_text("name = \n")
    with pytest.raises(FormatError, match="invalid TOML") as err:
        Sequence.open(tmp_path / "s")
    assert_names(err, "sequence.toml", None)
    with pytest.raises(FormatError, match="not a sequence directory"):
        Sequence.open(tmp_path / "nowhere")


# --------------------------------------------------------------------------- images


def test_missing_image(seq_dir: Path):
    (seq_dir / "cam_1" / "000122.png").unlink()
    seq = Sequence.open(seq_dir)
    with pytest.raises(FormatError, match="missing image") as err:
        seq.read_silhouettes(122)
    assert_names(err, "000122.png", None)
    assert "cam_1" in err.value.path


def test_wrong_size_image(seq_dir: Path):
    import cv2

    cv2.imwrite(str(seq_dir / "cam_0" / "000121.png"), np.zeros((H, W + 2), np.uint8))
    with pytest.raises(FormatError, match=r"expected image size 64x48 \(WxH\) from sequence.toml, got 66x48") as err:
        Sequence.open(seq_dir).read_silhouettes(121)
    assert_names(err, "000121.png", None)


@pytest.mark.parametrize("content", [b"", b"not a png at all"])
def test_unreadable_image(seq_dir: Path, content: bytes):
    (seq_dir / "cam_0" / "000121.png").write_bytes(content)
    with pytest.raises(FormatError, match="unreadable image") as err:
        Sequence.open(seq_dir).read_frame("cam_0", 121)
    assert_names(err, "000121.png", None)


def test_camera_without_source(seq_dir: Path):
    shutil.rmtree(seq_dir / "cam_1")
    with pytest.raises(FormatError, match="neither an image folder nor a video") as err:
        Sequence.open(seq_dir).read_silhouettes(FIRST)
    assert "cam_1" in err.value.path


def test_bad_request(seq_dir: Path):
    seq = Sequence.open(seq_dir)
    with pytest.raises(ValueError, match="unknown camera"):
        seq.read_frame("cam_5", FIRST)
    with pytest.raises(ValueError, match="outside the sequence"):
        seq.read_frame("cam_0", FIRST - 1)


# --------------------------------------------------------------------------- video


@pytest.mark.parametrize("ext,max_wrong", [(".avi", 0), (".mkv", 0), (".mp4", 8)])
def test_png_sequence_as_video(seq_dir: Path, ext: str, max_wrong: int):
    png = Sequence.open(seq_dir)
    expected = np.stack([png.read_silhouettes(int(f)) for f in png.frames])  # (T, C, H, W)
    for c, cam in enumerate(CAMERAS):
        n = write_video(seq_dir / f"{cam}{ext}", (png.read_frame(cam, int(f)) for f in png.frames), fps=30)
        assert n == NUM
        shutil.rmtree(seq_dir / cam)
    assert no_temp_files(seq_dir)

    with Sequence.open(seq_dir) as seq:
        assert seq.video_path("cam_0") == seq_dir / f"cam_0{ext}"
        # in order, then out of order (forces seeks), then a repeat
        order = list(range(NUM)) + [4, 1, 5, 0, 0]
        for t in order:
            got = seq.read_silhouettes(FIRST + t)
            wrong = int(np.sum(got != expected[t]))
            assert wrong <= max_wrong, f"frame {FIRST + t}: {wrong} pixels differ"
        assert seq.read_frame("cam_0", FIRST).shape == (H, W)
        assert seq.labels() == LABELS


def test_identity_tells_takes_apart_wherever_they_are(seq_dir: Path, tmp_path: Path):
    from common.sequence import identity_differences

    me = Sequence.open(seq_dir).identity()
    assert me["name"] == "unit" and me["root"] == str(seq_dir.resolve())
    assert me["calibration_toml"] is None  # this take has none: not compared
    assert all(v.startswith("png:") for v in me["first_images"].values())
    copy = tmp_path / "elsewhere" / "seq"
    shutil.copytree(seq_dir, copy)
    moved = Sequence.open(copy).identity()
    assert moved["root"] != me["root"] and identity_differences(me, moved) == []
    # a camera's video in place of its folder: the video's first bytes
    png = Sequence.open(copy)
    write_video(copy / "cam_1.avi", (png.read_frame("cam_1", int(f)) for f in png.frames), fps=30)
    shutil.rmtree(copy / "cam_1")
    video = Sequence.open(copy).identity()
    assert video["first_images"]["cam_1"].startswith("video:")
    assert identity_differences(me, video) == []  # a folder and a video are not compared
    # another first frame on one camera
    (copy / "cam_0" / f"{FIRST:06d}.png").write_bytes((seq_dir / "cam_0" / f"{FIRST + 1:06d}.png").read_bytes())
    assert identity_differences(me, Sequence.open(copy).identity()) == ["the first frame's images of cam_0"]


def test_missing_images_are_listed_not_opened(seq_dir: Path):
    seq = Sequence.open(seq_dir)
    assert seq.missing_images(seq.frames, CAMERAS) == (None, 0)
    (seq_dir / "cam_1" / f"{FIRST + 2:06d}.png").unlink()
    (seq_dir / "cam_0" / f"{FIRST + 4:06d}.png").unlink()
    (seq_dir / "cam_0" / f"{FIRST + 5:06d}.png").write_bytes(b"")  # there: its contents are the reader's to judge
    assert seq.missing_images(seq.frames, CAMERAS) == (seq_dir / "cam_1" / f"{FIRST + 2:06d}.png", 2)
    assert seq.missing_images(seq.frames[3:], CAMERAS) == (seq_dir / "cam_0" / f"{FIRST + 4:06d}.png", 1)
    assert seq.missing_images(seq.frames[:2], CAMERAS) == (None, 0)
    # a camera's video is not listed
    write_video(seq_dir / "cam_1.avi", (make_mask(1, f) for f in range(FIRST, FIRST + NUM)), fps=30)
    shutil.rmtree(seq_dir / "cam_1")
    assert Sequence.open(seq_dir).missing_images(seq.frames, ["cam_1"]) == (None, 0)
    shutil.rmtree(seq_dir / "cam_0")
    with pytest.raises(FormatError, match="neither an image folder nor a video"):
        Sequence.open(seq_dir).missing_images(seq.frames, CAMERAS)


def test_video_too_short(seq_dir: Path):
    png = Sequence.open(seq_dir)
    write_video(seq_dir / "cam_0.avi", (png.read_frame("cam_0", f) for f in (FIRST, FIRST + 1)), fps=30)
    shutil.rmtree(seq_dir / "cam_0")
    seq = Sequence.open(seq_dir)
    seq.read_silhouettes(FIRST + 1)
    with pytest.raises(FormatError, match="frame index 2") as err:
        seq.read_silhouettes(FIRST + 2)
    assert_names(err, "cam_0.avi", None)


def test_unreadable_video(seq_dir: Path):
    shutil.rmtree(seq_dir / "cam_0")
    (seq_dir / "cam_0.avi").write_bytes(b"garbage" * 10)
    with pytest.raises(FormatError) as err:
        Sequence.open(seq_dir).read_frame("cam_0", FIRST)
    assert_names(err, "cam_0.avi", None)


def test_write_video_checks(tmp_path: Path):
    with pytest.raises(ValueError, match="extension"):
        write_video(tmp_path / "x.gif", [np.zeros((4, 4), np.uint8)], fps=30)
    with pytest.raises(ValueError, match="no frames"):
        write_video(tmp_path / "x.avi", [], fps=30)
    with pytest.raises(ValueError, match="expected size"):
        write_video(tmp_path / "x.avi", [np.zeros((8, 8), np.uint8), np.zeros((8, 10), np.uint8)], fps=30)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- labels.csv


BAD_LABELS = [
    ("frame,label\n120,lizard\n", "label", 2),
    ("frame,label\n120,rock\nabc,paper\n", "frame", 3),
    ("frame,label\n119,rock\n", "frame", 2),
    ("frame,label\n120,rock\n120,paper\n", "frame", 3),
    ("frame,label\n120\n", "row", 2),
    ("frame,label\n120,rock,extra\n", "row", 2),
    ("frame,pose\n120,rock\n", "header", 1),
    ("", "header", 1),
]


@pytest.mark.parametrize("text,field,line", BAD_LABELS)
def test_bad_labels(seq_dir: Path, text: str, field: str, line: int):
    (seq_dir / "labels.csv").write_text(text)
    with pytest.raises(FormatError) as err:
        Sequence.open(seq_dir).labels()
    assert_names(err, "labels.csv", field)
    assert err.value.line == line and f"line {line}" in str(err.value)


def test_labels_tolerate_blank_lines_and_spaces(seq_dir: Path):
    (seq_dir / "labels.csv").write_text("frame, label\n\n120, scissors\n125,transition\n\n")
    assert Sequence.open(seq_dir).labels() == {120: "scissors", 125: "transition"}


# --------------------------------------------------------------------------- keypoints2d.json


def _kp_names(d):
    d["keypoint_names"] = list(reversed(d["keypoint_names"]))


def _kp_short_names(d):
    d["keypoint_names"] = d["keypoint_names"][:21]


def _kp_21_rows(d):
    d["frames"]["120"]["cam_0"] = d["frames"]["120"]["cam_0"][:21]


def _kp_row_of_2(d):
    d["frames"]["120"]["cam_0"][3] = [1.0, 2.0]


def _kp_string_value(d):
    d["frames"]["120"]["cam_0"][3] = [1.0, "2", 1.0]


def _kp_nan(d):
    d["frames"]["120"]["cam_0"][4][0] = float("nan")


def _kp_inf(d):
    d["frames"]["120"]["cam_0"][4][1] = float("inf")


def _kp_negative_weight(d):
    d["frames"]["120"]["cam_1"][5][2] = -1.0


def _kp_unknown_camera(d):
    d["frames"]["120"]["cam_9"] = d["frames"]["120"]["cam_0"]


def _kp_bad_frame_key(d):
    d["frames"]["abc"] = {}


def _kp_frame_outside(d):
    d["frames"]["999"] = {}


def _kp_no_names(d):
    del d["keypoint_names"]


def _kp_no_frames(d):
    del d["frames"]


def _kp_frames_list(d):
    d["frames"] = []


BAD_KP = [
    (_kp_names, "keypoint_names"),
    (_kp_short_names, "keypoint_names"),
    (_kp_no_names, "keypoint_names"),
    (_kp_no_frames, "frames"),
    (_kp_frames_list, "frames"),
    (_kp_21_rows, "frames.120.cam_0"),
    (_kp_row_of_2, "frames.120.cam_0[3]"),
    (_kp_string_value, "frames.120.cam_0[3]"),
    (_kp_nan, None),  # NaN is not JSON: the whole file is rejected
    (_kp_inf, None),
    (_kp_negative_weight, "frames.120.cam_1[5]"),
    (_kp_unknown_camera, "frames.120.cam_9"),
    (_kp_bad_frame_key, "frames.abc"),
    (_kp_frame_outside, "frames.999"),
]


@pytest.mark.parametrize("mutate,field", BAD_KP, ids=[m.__name__ for m, _ in BAD_KP])
def test_bad_keypoints2d(seq_dir: Path, mutate, field):
    path = seq_dir / "keypoints2d.json"
    d = json.loads(path.read_text())
    mutate(d)
    path.write_text(json.dumps(d))  # json.dumps writes NaN/Infinity tokens for the non-finite cases
    with pytest.raises(FormatError) as err:
        Sequence.open(seq_dir).keypoints2d()
    assert_names(err, "keypoints2d.json", field)


def test_keypoints2d_invalid_json(seq_dir: Path):
    (seq_dir / "keypoints2d.json").write_text('{"keypoint_names": [\n')
    with pytest.raises(FormatError, match="invalid JSON") as err:
        Sequence.open(seq_dir).keypoints2d()
    assert_names(err, "keypoints2d.json", None)
    assert err.value.line == 2


# --------------------------------------------------------------------------- truth.npz


def _truth_arrays() -> dict[str, np.ndarray]:
    t = make_truth()
    return {
        "frames": t.frames, "poses": t.poses, "keypoints3d": t.keypoints3d,
        "dof_names": np.asarray(DOF_NAMES), "keypoint_names": np.asarray(KEYPOINT_NAMES),
    }


def _nan_pose(a):
    a["poses"] = a["poses"].copy()
    a["poses"][2, 5] = np.nan


def _inf_keypoint(a):
    a["keypoints3d"] = a["keypoints3d"].copy()
    a["keypoints3d"][1, 0, 0] = np.inf


BAD_TRUTH = [
    ("missing_frames", lambda a: a.pop("frames"), "frames"),
    ("missing_poses", lambda a: a.pop("poses"), "poses"),
    ("missing_keypoints3d", lambda a: a.pop("keypoints3d"), "keypoints3d"),
    ("missing_dof_names", lambda a: a.pop("dof_names"), "dof_names"),
    ("missing_keypoint_names", lambda a: a.pop("keypoint_names"), "keypoint_names"),
    ("frames_2d", lambda a: a.update(frames=a["frames"][:, None]), "frames"),
    ("frames_float", lambda a: a.update(frames=a["frames"].astype(float)), "frames"),
    ("frames_duplicate", lambda a: a.update(frames=np.full(NUM, FIRST)), "frames"),
    ("frames_outside", lambda a: a.update(frames=a["frames"] + 100), "frames"),
    ("poses_26", lambda a: a.update(poses=a["poses"][:, :26]), "poses"),
    ("poses_fewer_rows", lambda a: a.update(poses=a["poses"][:-1]), "poses"),
    ("poses_nan", _nan_pose, "poses"),
    ("keypoints_21", lambda a: a.update(keypoints3d=a["keypoints3d"][:, :21]), "keypoints3d"),
    ("keypoints_inf", _inf_keypoint, "keypoints3d"),
    ("dof_names_reordered", lambda a: a.update(dof_names=a["dof_names"][::-1]), "dof_names"),
    ("keypoint_names_short", lambda a: a.update(keypoint_names=a["keypoint_names"][:21]), "keypoint_names"),
    ("dof_names_object", lambda a: a.update(dof_names=np.asarray(DOF_NAMES, dtype=object)), "dof_names"),
]


@pytest.mark.parametrize("mutate,field", [(m, f) for _, m, f in BAD_TRUTH], ids=[i for i, _, _ in BAD_TRUTH])
def test_bad_truth(seq_dir: Path, mutate, field: str):
    a = _truth_arrays()
    mutate(a)
    with open(seq_dir / "truth.npz", "wb") as f:
        np.savez(f, **a)
    with pytest.raises(FormatError) as err:
        Sequence.open(seq_dir).truth()
    assert_names(err, "truth.npz", field)


def test_truth_not_npz(seq_dir: Path):
    (seq_dir / "truth.npz").write_bytes(b"PK\x03\x04 broken")
    with pytest.raises(FormatError, match="not a readable .npz") as err:
        Sequence.open(seq_dir).truth()
    assert_names(err, "truth.npz", None)


def test_staged_sequence_appears_whole_or_not_at_all(tmp_path: Path):
    """Frames written inside the block are invisible at ``out`` until it ends;
    an error inside it leaves neither ``out`` nor the partial folder; an
    occupied ``out`` is refused before anything is written."""
    sil = np.zeros((H, W), bool)
    sil[10:20, 5:30] = True
    out = tmp_path / "take"
    with pytest.raises(KeyboardInterrupt):
        with staged_sequence(out, make_info()) as w:
            w.write_frame("cam_0", FIRST, sil)
            assert (w.root / "cam_0").is_dir() and not out.exists()
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    out.mkdir()  # an empty folder may be the destination
    with staged_sequence(out, make_info()) as w:
        for f in range(FIRST, FIRST + NUM):
            for cam in CAMERAS:
                w.write_frame(cam, f, sil)
        w.write_labels({FIRST: "rock"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take"]
    seq = Sequence.open(out)
    np.testing.assert_array_equal(seq.read_silhouettes(FIRST + NUM - 1)[1], sil)
    assert seq.labels() == {FIRST: "rock"} and no_temp_files(out)
    with pytest.raises(FileExistsError, match="not an empty folder"):
        with staged_sequence(out, make_info()):
            raise AssertionError("the block must not run")
