"""`phalanx export`: CSV, MediaPipe-21 JSON and BVH, on a synthetic take.

The files are read back with readers that are not phalanx's (the csv module,
json, bvhio) and compared with the tracks and with phalanx's forward
kinematics."""
import csv
import json
import shutil

import bvhio
import numpy as np
import pytest

from common.hand import HandShape, euler_to_matrices, forward_kinematics
from common.pose import DOF_NAMES, HARD_LOWER, HARD_UPPER, KEYPOINT_NAMES
from common.tracks import load_tracks
from coordinator.cli import main
from export_tools import NAN_AT, STEP, calibrated_hand, make_take, no_leftovers, one_line_error, run


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    return make_take(tmp_path_factory.mktemp("export"))


# --------------------------------------------------------------------------- CSV

def test_csv_reads_back_one_row_a_frame_with_named_columns(take, tmp_path):
    out = tmp_path / "tracks.csv"
    r = run("export", take["tracks"], "--format", "csv", "--out", out)
    assert r.exit_code == 0, r.output
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    tracks = load_tracks(take["tracks"])
    header = list(rows[0])
    expected = ["frame", *DOF_NAMES, *(f"{k}_{a}" for k in KEYPOINT_NAMES for a in "xyz"), "ess", "chamfer"]
    assert header == expected and len(header) == 1 + 27 + 66 + 2
    assert len(rows) == len(take["frames"])
    assert [int(row["frame"]) for row in rows] == take["frames"].tolist()
    poses = np.array([[float(row[n]) for n in DOF_NAMES] for row in rows])
    np.testing.assert_array_equal(poses, take["poses"])  # written to round-trip exactly
    kp = np.array([[[float(row[f"{k}_{a}"]) for a in "xyz"] for k in KEYPOINT_NAMES] for row in rows])
    np.testing.assert_array_equal(kp, tracks.keypoints3d)
    np.testing.assert_array_equal([float(row["ess"]) for row in rows], tracks.ess)
    assert rows[NAN_AT]["chamfer"] == ""  # not available
    ch = np.array([float(row["chamfer"] or "nan") for row in rows])
    np.testing.assert_array_equal(np.isnan(ch), np.isnan(tracks.chamfer))
    np.testing.assert_array_equal(ch[~np.isnan(ch)], tracks.chamfer[~np.isnan(tracks.chamfer)])


# --------------------------------------------------------------------------- MediaPipe

# MediaPipe's hand landmarker, spelt out here (not imported from phalanx)
MEDIAPIPE = ["WRIST", "THUMB_CMC", "THUMB_MCP", "THUMB_IP", "THUMB_TIP",
             "INDEX_FINGER_MCP", "INDEX_FINGER_PIP", "INDEX_FINGER_DIP", "INDEX_FINGER_TIP",
             "MIDDLE_FINGER_MCP", "MIDDLE_FINGER_PIP", "MIDDLE_FINGER_DIP", "MIDDLE_FINGER_TIP",
             "RING_FINGER_MCP", "RING_FINGER_PIP", "RING_FINGER_DIP", "RING_FINGER_TIP",
             "PINKY_MCP", "PINKY_PIP", "PINKY_DIP", "PINKY_TIP"]


def test_mediapipe_json_has_the_21_landmarks_in_order_in_world_coordinates(take, tmp_path):
    out = tmp_path / "hand.json"
    r = run("export", take["tracks"], "--format", "mediapipe", "--out", out)
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert doc["landmark_names"] == MEDIAPIPE
    assert [fr["frame"] for fr in doc["frames"]] == take["frames"].tolist()
    kp = forward_kinematics(take["poses"], take["shape"]).keypoints
    for i, fr in enumerate(doc["frames"]):
        lm = np.array([[p["x"], p["y"], p["z"]] for p in fr["world_landmarks"]])
        assert lm.shape == (21, 3)
        np.testing.assert_allclose(lm[0], (kp[i, 20] + kp[i, 21]) / 2, atol=1e-9)  # the wrist's midpoint
        for j, name in enumerate(MEDIAPIPE[1:], start=1):
            # THUMB_IP -> thumb_ip, INDEX_FINGER_PIP -> index_pip, PINKY_TIP -> little_tip
            phalanx = name.lower().replace("_finger", "").replace("pinky", "little")
            np.testing.assert_allclose(lm[j], kp[i, KEYPOINT_NAMES.index(phalanx)], atol=1e-9, err_msg=name)
    assert doc["frames"][NAN_AT]["chamfer"] is None
    assert doc["frames"][0]["chamfer"] == 1.0 and doc["frames"][0]["ess"] == 20.0
    assert set(doc["mapping"]) == set(MEDIAPIPE)


# --------------------------------------------------------------------------- BVH

BVH_JOINTS = ["hand", "thumb_cmc", "thumb_mcp", "thumb_ip", "index_mcp", "index_pip", "index_dip",
              "palm_fold", "middle_mcp", "middle_pip", "middle_dip", "ring_mcp", "ring_pip", "ring_dip",
              "little_mcp", "little_pip", "little_dip"]
CHAINS = {0: "thumb_cmc thumb_mcp thumb_ip", 1: "index_mcp index_pip index_dip", 2: "middle_mcp middle_pip middle_dip",
          3: "ring_mcp ring_pip ring_dip", 4: "little_mcp little_pip little_dip"}


def bvh_keypoints(path, frames):
    """The 20 digit keypoints (thumb_cmc .. little_tip, in phalanx's order) and the root's
    position that bvhio computes for each BVH frame of ``frames``."""
    root = bvhio.readAsHierarchy(str(path))
    joints = {j.Name: j for j, _, _ in root.layout()}
    ends = {j.Name: j.EndSite for j, _, _ in bvhio.readAsBvh(str(path)).Root.layout()}
    out, roots = [], []
    for f in frames:
        root.loadPose(int(f))
        kp = []
        for d in range(5):
            names = CHAINS[d].split()
            kp += [np.array(joints[n].PositionWorld) for n in names]
            kp.append(np.array(joints[names[2]].pointToWorld(ends[names[2]])))  # the tip: the End Site
        out.append(kp)
        roots.append(np.array(joints["hand"].PositionWorld))
    return np.array(out), np.array(roots)


def test_bvh_reads_back_in_bvhio_with_the_hand_and_the_motion(take, tmp_path):
    out = tmp_path / "hand.bvh"
    r = run("export", take["tracks"], "--format", "bvh", "--out", out, "--seq", take["seq"])
    assert r.exit_code == 0, r.output
    shape, frames = take["shape"], take["frames"]
    bvh = bvhio.readAsBvh(str(out))
    assert bvh.FrameCount == len(frames)
    assert bvh.FrameTime == pytest.approx(STEP / 30.0)  # the take's 30 fps, every second frame
    layout = bvh.Root.layout()
    assert [j.Name for j, _, _ in layout] == BVH_JOINTS
    parents = {c.Name: j.Name for j, _, _ in layout for c in j.Children}
    assert parents["middle_mcp"] == parents["ring_mcp"] == parents["little_mcp"] == "palm_fold"
    assert parents["thumb_cmc"] == parents["index_mcp"] == parents["palm_fold"] == "hand"
    by_name = {j.Name: j for j, _, _ in layout}
    # the calibrated hand's segment lengths and joint positions, not the default's
    for d, chain in CHAINS.items():
        base, mid, last = (by_name[n] for n in chain.split())
        np.testing.assert_allclose([mid.Offset.y, last.Offset.y, last.EndSite.y], shape.lengths[d], rtol=1e-6)
        at = np.array(base.Offset) + (np.array(by_name["palm_fold"].Offset) if d >= 2 else 0)
        np.testing.assert_allclose(at, shape.bases[d], atol=1e-5)
    assert not np.allclose(shape.lengths, HandShape.default().lengths, rtol=0.02)
    # every frame's joints where phalanx's forward kinematics puts them (bvhio computes in float32)
    kp, roots = bvh_keypoints(out, range(len(frames)))
    fk = forward_kinematics(take["poses"], shape).keypoints
    np.testing.assert_allclose(kp, fk[:, :20], atol=2e-3)
    np.testing.assert_allclose(roots, take["poses"][:, 24:27], atol=2e-3)


def test_bvh_joint_angles_hold_for_any_pose_and_at_gimbal_lock(tmp_path):
    from coordinator.evaluation.export import bvh_text, euler_zyx

    rng = np.random.default_rng(11)
    n = 24
    poses = np.zeros((n, 27))
    poses[:, :21] = rng.uniform(HARD_LOWER[:21], HARD_UPPER[:21], (n, 21))
    poses[:, 21:24] = rng.uniform(-180, 180, (n, 3))
    poses[:, 24:27] = rng.uniform(-30, 30, (n, 3))
    poses[0, 22], poses[1, 22] = 90.0, -90.0  # the global angles' gimbal lock
    shape = calibrated_hand()
    (tmp_path / "any.bvh").write_text(bvh_text(poses, shape, 0.04))
    kp, roots = bvh_keypoints(tmp_path / "any.bvh", range(n))
    np.testing.assert_allclose(kp, forward_kinematics(poses, shape).keypoints[:, :20], atol=2e-3)
    # the decomposition itself: R = Rz Ry Rx, also where y is +-90
    zyx = np.concatenate([rng.uniform(-180, 180, (50, 3)), [[30, 90, -40], [-70, -90, 25]]])
    R = euler_to_matrices(zyx[:, ::-1])  # euler_to_matrices takes (x, y, z)
    back = euler_zyx(R)
    np.testing.assert_allclose(euler_to_matrices(back[:, ::-1]), R, atol=1e-9)
    # exactly at the lock (R[2, 0] = -+1, the entries beside it exactly 0) only z - x or z + x is defined
    for s in (1.0, -1.0):
        Ry = np.array([[0.0, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, 0.0]])
        R = euler_to_matrices(np.array([[0.0, 0.0, 50.0]])) @ Ry @ euler_to_matrices(np.array([[-20.0, 0.0, 0.0]]))
        R[np.abs(R) < 1e-15] = 0.0
        np.testing.assert_allclose(euler_to_matrices(euler_zyx(R)[:, ::-1]), R, atol=1e-9)


def test_bvh_refuses_a_hand_the_tracks_were_not_made_with(take, tmp_path):
    out = tmp_path / "hand.bvh"
    r = run("export", take["tracks"], "--format", "bvh", "--out", out)  # no --seq: the default hand
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "keypoints3d" in lines[0] and str(take["tracks"]) in lines[0], r.output
    assert no_leftovers(tmp_path, "hand.bvh")
    default = tmp_path / "default.toml"
    HandShape.default().save(default)
    r = run("export", take["tracks"], "--format", "bvh", "--out", out, "--hand", default)
    assert r.exit_code == 1 and "default.toml" in r.output and no_leftovers(tmp_path, "hand.bvh")
    hand = tmp_path / "calibrated.toml"
    take["shape"].save(hand)
    r = run("export", take["tracks"], "--format", "bvh", "--out", out, "--hand", hand, "--fps", 60)
    assert r.exit_code == 0, r.output
    assert bvhio.readAsBvh(str(out)).FrameTime == pytest.approx(STEP / 60.0)


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("fmt", ["csv", "mediapipe", "bvh"])
def test_export_of_a_missing_or_broken_tracks_file_names_it(take, tmp_path, fmt):
    out = tmp_path / "out.txt"
    line = one_line_error(run("export", tmp_path / "nope.npz", "--format", fmt, "--out", out), code=2)
    assert "nope.npz" in line and "does not exist" in line
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not an archive")
    line = one_line_error(run("export", broken, "--format", fmt, "--out", out))
    assert "broken.npz" in line and "npz" in line
    # a tracks file with a field of the wrong shape
    good = dict(np.load(take["tracks"]))
    good["poses"] = good["poses"][:, :26]
    np.savez(tmp_path / "short.npz", **good)
    line = one_line_error(run("export", tmp_path / "short.npz", "--format", fmt, "--out", out))
    assert "short.npz" in line and "'poses'" in line
    assert no_leftovers(tmp_path, "out.txt")


def test_export_of_an_unknown_format_names_the_choices(take, tmp_path):
    r = run("export", take["tracks"], "--format", "xml", "--out", tmp_path / "x")
    assert r.exit_code == 2 and "'xml'" in r.output and "csv" in r.output and "bvh" in r.output, r.output
    assert no_leftovers(tmp_path, "x")


def test_export_never_overwrites_its_tracks_file(take, tmp_path):
    copy = tmp_path / "tracks.npz"
    shutil.copy(take["tracks"], copy)
    before = copy.read_bytes()
    line = one_line_error(run("export", copy, "--format", "csv", "--out", copy))
    assert "tracks.npz" in line and copy.read_bytes() == before


def test_export_options_have_help():
    ctx = main.make_context("phalanx", ["--help"], resilient_parsing=True)
    cmd = main.get_command(ctx, "export")
    assert cmd.help and all(p.help for p in cmd.params if p.param_type_name == "option")
    from coordinator.cli.export import FORMATS
    from coordinator.evaluation.export import FORMATS as MODULE_FORMATS

    assert FORMATS == MODULE_FORMATS
