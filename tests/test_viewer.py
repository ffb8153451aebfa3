"""`phalanx view` and `phalanx watch --rerun`: recordings saved as .rrd and read back with rerun's reader."""
from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
import zmq

from common.camera import load_calibration, select_cameras
from common.hand import forward_kinematics
from common.sequence import Sequence
from common.tracks import load_tracks
from export_tools import CAMERAS, NAN_AT, make_take, no_leftovers, one_line_error, run
from rerun_tools import Recording, column_major
from service_helpers import free_port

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


def test_view_and_watch_without_rerun_end_in_one_line_naming_the_extra(take, tmp_path):
    out = tmp_path / "x.rrd"
    address = f"tcp://127.0.0.1:{free_port()}"
    for args in (["view", take["tracks"], take["seq"], "--save", out], ["watch", address, "--rerun", "--save", out]):
        r = _blocked_rerun(*args)
        assert r.returncode == 1, (r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("Error: the viewer needs rerun-sdk"), r.stderr
        assert "pip install 'phalanx[viewer]'" in lines[0]
        assert not out.exists() and "watching" not in r.stdout
    # the terminal display needs no extra
    r = _blocked_rerun("watch", address, "--timeout", 0.2)
    assert r.returncode == 0 and "nothing from" in r.stdout, r.stderr


def test_watch_options_of_rerun_need_rerun(tmp_path):
    line = one_line_error(run("watch", "tcp://127.0.0.1:1", "--save", tmp_path / "x.rrd"), code=2)
    assert "--save needs --rerun" in line


# --------------------------------------------------------------------------- phalanx watch --rerun

def test_watch_logs_the_poses_it_counts_and_skips_a_malformed_one(tmp_path):
    """In process, against a PUB socket of the test's: the recording holds the
    good poses' keypoints and metrics; one with bad keypoints is a bad message."""
    from coordinator.evaluation.viewer import LiveLogger, close_recording, open_recording
    from coordinator.live.messages import encode_pose
    from coordinator.live.watch import watch

    address = f"tcp://127.0.0.1:{free_port()}"
    pub = zmq.Context.instance().socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind(address)
    out = tmp_path / "live.rrd"
    rec = open_recording("test", out)
    result = {}
    t = threading.Thread(target=lambda: result.setdefault(
        "s", watch(address, 0.2, echo=lambda _: None, on_message=LiveLogger(rec))))
    t.start()
    rng = np.random.default_rng(0)
    sent = {}
    try:
        time.sleep(0.5)  # the subscription reaches the publisher
        for frame in range(4):
            kp = rng.normal(0, 10, (22, 3))
            msg = {"type": "pose", "frame": frame, "t_capture": 1.8e9 + frame, "t_publish": 1.8e9 + frame + 0.03,
                   "latency_s": 0.02 + frame / 1e3, "pose": rng.normal(0, 1, 27).tolist(), "keypoints": kp.tolist(),
                   "ess": 10.0 + frame, "chamfer": {"cam_0": 1.5, "cam_1": None}, "cameras_missing": ["cam_1"],
                   "groups_dropped": 0}
            if frame == 2:
                msg["keypoints"] = kp[:21].tolist()
            else:
                sent[frame] = kp
            pub.send(encode_pose(msg))
        pub.send(encode_pose({"type": "end", "frames_processed": 4}))
        t.join(10)
    finally:
        pub.close(0)
        close_recording(rec)
    s = result["s"]
    assert not t.is_alive() and s.poses == 3 and s.bad_messages == 1 and s.end is not None
    recording = Recording(out)
    assert recording.frames(KEYPOINTS) == [0, 1, 3]
    for frame, kp in sent.items():
        np.testing.assert_array_equal(recording.component(KEYPOINTS, "Points3D:positions", frame),
                                      kp.astype(np.float32))
        latency = recording.component("/metrics/latency_ms", "Scalars:scalars", frame)[0]
        assert latency == pytest.approx((0.02 + frame / 1e3) * 1e3)
        assert recording.at[KEYPOINTS][frame]["capture"] / 1e9 == pytest.approx(1.8e9 + frame)
    assert recording.frames("/metrics/chamfer/cam_0") == [0, 1, 3]
    assert not recording.frames("/metrics/chamfer/cam_1")  # null: the camera was not used
    texts = [row["TextLog:text"][0] for row in recording.rows["/log"]]
    assert "frame 0: without cam_1" in texts and any(t.startswith("the session ended") for t in texts)


def _phalanx(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "coordinator.cli", *map(str, args)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout_s: float = 60.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def test_watch_rerun_saves_a_live_sessions_poses_as_its_tracks_file_has_them(take, tmp_path):
    """`phalanx live` playing the take at 30 fps (poses also into live.npz),
    `phalanx watch --rerun --save` as its one subscriber: every tracked frame's
    keypoints are in the recording as in the tracks file, with the rig's cameras."""
    seq = take["seq"]
    pose0 = tmp_path / "pose0.npy"
    np.save(pose0, Sequence.open(seq).truth().poses[0])
    poses_at = f"tcp://127.0.0.1:{free_port()}"
    out, rrd = tmp_path / "live.npz", tmp_path / "live.rrd"
    live = _phalanx("live", "--source", seq, "--fps", 30, "--hand", seq / "hand.toml", "--init", pose0,
                    "--publish", poses_at, "--wait-subscribers", 1, "--out", out,
                    "--model", "constrained", "--particles", 32, "--repeat", 2, "--seed", 3)
    procs = [live]
    try:
        watcher = _phalanx("watch", poses_at, "--interval", 0.5, "--rerun", "--save", rrd,
                           "--calibration", seq / "calibration.toml")
        procs.append(watcher)
        lrc, _, lerr = _finish(live)
        assert lrc == 0, lerr
        wrc, wout, werr = _finish(watcher)
        assert wrc == 0, werr
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    tracks = load_tracks(out)
    n = len(tracks)
    assert n > 0 and f"total: {n} poses" in wout and f"recording -> {rrd}" in wout
    rec = Recording(rrd)
    assert rec.frames(KEYPOINTS) == [int(f) for f in tracks.frames]
    for i, f in enumerate(tracks.frames):
        np.testing.assert_array_equal(rec.component(KEYPOINTS, "Points3D:positions", int(f)),
                                      tracks.keypoints3d[i].astype(np.float32))
    assert rec.frames("/metrics/latency_ms") == rec.frames(KEYPOINTS)
    for name in CAMERAS:
        assert rec.frames(f"/metrics/chamfer/{name}")
    _check_cameras(rec, _cameras(take), tracks.keypoints3d[0])


def test_sigterm_ends_watch_rerun_with_a_complete_recording(tmp_path):
    """SIGTERM mid-session: `watch --rerun --save` prints its total and closes
    the .rrd with its footer (rerun's store() refuses a file without one)."""
    import signal

    from rerun.chunk import RrdReader

    from coordinator.live.messages import encode_pose

    address = f"tcp://127.0.0.1:{free_port()}"
    pub = zmq.Context.instance().socket(zmq.XPUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind(address)
    rrd = tmp_path / "live.rrd"
    watcher = _phalanx("watch", address, "--rerun", "--save", rrd)
    try:
        assert pub.poll(30_000), "watch did not subscribe"
        pub.recv()  # the subscription
        for frame in range(2):
            pub.send(encode_pose({"type": "pose", "frame": frame, "latency_s": 0.01,
                                  "keypoints": np.full((22, 3), float(frame)).tolist()}))
        time.sleep(0.5)
        watcher.send_signal(signal.SIGTERM)
        rc, out, err = _finish(watcher, 30)
    finally:
        pub.close(0)
        if watcher.poll() is None:
            watcher.kill()
            watcher.wait()
    assert rc == 0, err
    assert "total: 2 poses" in out and f"recording -> {rrd}" in out
    RrdReader(str(rrd)).store()  # raises for a file without its footer
    assert Recording(rrd).frames(KEYPOINTS) == [0, 1]
