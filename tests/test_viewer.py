"""`phalanx view`: recordings saved as .rrd and read back with rerun's reader."""
from __future__ import annotations

import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from common.camera import load_calibration, select_cameras
from common.hand import forward_kinematics
from common.sequence import Sequence
from common.tracks import load_tracks
from export_tools import CAMERAS, NAN_AT, make_take, no_leftovers, one_line_error, run
from rerun_tools import Recording, column_major

KEYPOINTS = "/world/hand/keypoints"


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    return make_take(tmp_path_factory.mktemp("viewer"))


def _cameras(take):
    return select_cameras(load_calibration(take["seq"] / "calibration.toml"), list(CAMERAS))


def _check_cameras(rec: Recording, cameras, keypoints: np.ndarray) -> None:
    """Every camera's pinhole and pose are there, and they project the logged
    keypoints where the calibration does."""
    for cam in cameras:
        pinhole = rec.static[f"/world/cameras/{cam.name}/image"]
        K = column_major(pinhole["Pinhole:image_from_camera"][0])
        np.testing.assert_allclose(K, cam.matrix, rtol=1e-6)
        assert pinhole["Pinhole:resolution"][0] == list(cam.size)
        pose = rec.static[f"/world/cameras/{cam.name}"]
        R_world_from_cam = column_major(pose["Transform3D:mat3x3"][0])
        t = np.asarray(pose["Transform3D:translation"][0])
        in_cam = (keypoints - t) @ R_world_from_cam  # R^T (X - t), row by row
        pixels = (in_cam @ K.T)[:, :2] / in_cam[:, 2:]
        np.testing.assert_allclose(pixels, cam.project(keypoints), atol=0.02)


# --------------------------------------------------------------------------- phalanx view

def test_view_saves_keypoints_model_cameras_and_images_of_every_frame(take, tmp_path):
    out = tmp_path / "view.rrd"
    r = run("view", take["tracks"], take["seq"], "--save", out)
    assert r.exit_code == 0, r.output
    assert f"logged {len(take['frames'])} frames, 3 cameras with their silhouettes -> {out}" in r.output
    assert [p.name for p in tmp_path.iterdir()] == ["view.rrd"]  # no partial file left
    tracks = load_tracks(take["tracks"])
    rec = Recording(out)
    frames = [int(f) for f in tracks.frames]
    assert rec.frames(KEYPOINTS) == frames
    skeleton = forward_kinematics(tracks.poses, take["shape"])
    cameras = _cameras(take)
    with Sequence.open(take["seq"]) as seq:
        for i, f in enumerate(frames):
            kp = rec.component(KEYPOINTS, "Points3D:positions", f)
            np.testing.assert_array_equal(kp, tracks.keypoints3d[i].astype(np.float32))
            assert rec.component(KEYPOINTS, "Points3D:keypoint_ids", f).tolist() == list(range(22))
            strips = rec.at["/world/hand/bones"][f]["LineStrips3D:strips"]
            assert np.allclose(strips[1], tracks.keypoints3d[i, 4:8], atol=1e-4)  # the index finger
            # each capsule runs from its segment's start along its rotated +z for its length
            model = rec.at["/world/hand/model"][f]
            for s, (q, start, length) in enumerate(zip(model["Capsules3D:quaternions"],
                                                       model["Capsules3D:translations"],
                                                       model["Capsules3D:lengths"])):
                x, y, z, w = q
                axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
                np.testing.assert_allclose(start + length * axis, skeleton.segments[i, s, 1], atol=1e-3)
            np.testing.assert_allclose(rec.component("/pose/angles", "Scalars:scalars", f), tracks.poses[i, :24])
            assert rec.component("/metrics/ess", "Scalars:scalars", f)[0] == tracks.ess[i]
            silhouettes = seq.read_silhouettes(f, CAMERAS)
            for c, name in enumerate(CAMERAS):
                image = rec.at[f"/world/cameras/{name}/image"][f]
                assert image["EncodedImage:media_type"] == ["image/png"]
                png = np.frombuffer(bytes(image["EncodedImage:blob"][0]), np.uint8)
                np.testing.assert_array_equal(cv2.imdecode(png, cv2.IMREAD_UNCHANGED) > 0, silhouettes[c])
        # a frame whose chamfer is not available has none logged
        assert rec.frames("/metrics/chamfer_total") == [f for i, f in enumerate(frames) if i != NAN_AT]
        _check_cameras(rec, cameras, tracks.keypoints3d[0])
    assert rec.static["/world"]["ViewCoordinates:xyz"]  # the rig's up


def test_view_of_an_rgb_take_logs_its_colour_frames(tmp_path):
    from common.hand import HandShape
    from coordinator.synthesis.synth import SynthSettings, synthesize
    from export_tools import write_tracks

    seq = tmp_path / "rgb"
    synthesize(seq, SynthSettings(kind="rgb", transitions=6, frames=3, num_cameras=2, image_size=48, seed=2),
               progress=False)
    truth = Sequence.open(seq).truth()
    tracks = write_tracks(tmp_path / "tracks.npz", truth.frames, truth.poses, HandShape.load(seq / "hand.toml"),
                          ("cam_0", "cam_1"))
    out = tmp_path / "rgb.rrd"
    r = run("view", tracks, seq, "--save", out)
    assert r.exit_code == 0, r.output
    assert "2 cameras with their colour frames" in r.output
    rec = Recording(out)
    with Sequence.open(seq) as s:
        for f in truth.frames:
            for name in ("cam_0", "cam_1"):
                image = rec.at[f"/world/cameras/{name}/image"][int(f)]
                assert image["EncodedImage:media_type"] == ["image/jpeg"]
                jpeg = cv2.imdecode(np.frombuffer(bytes(image["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)
                frame = s.read_frame(name, int(f))
                assert jpeg.shape == frame.shape
                # the same BGR picture up to JPEG's loss, nearer than with its channels swapped
                off = np.abs(jpeg.astype(int) - frame).mean()
                assert off < 10 and off < np.abs(jpeg.astype(int) - frame[..., ::-1]).mean()


def test_the_world_up_follows_the_cameras():
    from common.camera import Camera
    from coordinator.evaluation.viewer import world_up

    def ring(up):
        eyes = [(30, 5, 0), (0, 5, 30), (-30, 5, 0)] if up[1] else [(30, 0, 5), (0, 30, 5), (-30, 0, 5)]
        return [Camera.look_at(f"c{i}", (48, 48), 50, eye, (0, 0, 0), up=up) for i, eye in enumerate(eyes)]

    assert world_up(ring((0, 1, 0))) == "RIGHT_HAND_Y_UP"
    assert world_up(ring((0, -1, 0))) == "RIGHT_HAND_Y_DOWN"
    assert world_up(ring((0, 0, 1))) == "RIGHT_HAND_Z_UP"


def test_view_that_fails_midway_leaves_no_recording(take, tmp_path):
    seq = tmp_path / "seq"
    shutil.copytree(take["seq"], seq)
    last = int(take["frames"][-1])
    (seq / "cam_2" / f"{last:06d}.png").unlink()
    out = tmp_path / "view.rrd"
    line = one_line_error(run("view", take["tracks"], seq, "--save", out))
    assert "cam_2" in line, line
    assert no_leftovers(tmp_path, "view.rrd")


def _blocked_rerun(*args) -> subprocess.CompletedProcess:
    """The command line in a fresh interpreter where `import rerun` fails, as without the extra."""
    code = ("import sys\nsys.modules['rerun'] = None\nfrom coordinator.cli import main\n"
            "main(sys.argv[1:], prog_name='phalanx')")
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, timeout=60)


def test_view_without_rerun_ends_in_one_line_naming_the_extra(take, tmp_path):
    out = tmp_path / "x.rrd"
    r = _blocked_rerun("view", take["tracks"], take["seq"], "--save", out)
    assert r.returncode == 1, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: the viewer needs rerun-sdk"), r.stderr
    assert "pip install 'phalanx[viewer]'" in lines[0]
    assert not out.exists()
