"""``phalanx replay`` and ``phalanx live`` (docs/live.md) as real processes over real ZeroMQ sockets."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import zmq
from click.testing import CliRunner

from common.sequence import Sequence
from common.tracks import load_tracks
from coordinator.cli import main as cli
from coordinator.live.messages import (CameraFrame, MessageError, decode_message, decode_pose, encode_end,
                                       encode_frame)
from coordinator.live.session import Grouper, LatestSlot
from coordinator.live.sources import CaptureSource, SequenceSource, ZmqSource
from coordinator.synthesis.synth import SynthSettings, synthesize
from service_helpers import free_port, sigint_default

FILTER = ["--model", "constrained", "--particles", "64", "--repeat", "3", "--seed", "3"]


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    root = tmp_path_factory.mktemp("live")
    seq = root / "seq"
    synthesize(seq, SynthSettings(num_cameras=3, image_size=48, frames=40, seed=4), progress=False)
    long = root / "long"
    # 10 s at 30 fps: long enough that a replay is still playing when a test that was
    # kept from the cores for seconds sends it its SIGINT (a CI run: "sent 150 in 9.4 s")
    synthesize(long, SynthSettings(num_cameras=3, image_size=48, frames=300, seed=4), progress=False)
    pose0 = root / "pose0.npy"
    np.save(pose0, Sequence.open(seq).truth().poses[0])
    return seq, long, pose0


@pytest.fixture(scope="module")
def medium(tmp_path_factory):
    """6 s at 30 fps: test_a_camera_that_goes_away_and_comes_back's camera is back at
    frame 60, used again within 2 s (by frame 120), and then in at least 10 frames,
    of the 60 or more left (a loaded machine tracked 2 frames in 5 here)."""
    root = tmp_path_factory.mktemp("live-medium")
    seq = root / "seq"
    synthesize(seq, SynthSettings(num_cameras=3, image_size=48, frames=180, seed=4), progress=False)
    pose0 = root / "pose0.npy"
    np.save(pose0, Sequence.open(seq).truth().poses[0])
    return seq, pose0


def _phalanx(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "coordinator.cli", *map(str, args)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)


def _live(seq, pose0, sources, publish, *extra) -> subprocess.Popen:
    src = [a for s in sources for a in ("--source", s)]
    return _phalanx("live", *src, "--calibration", seq / "calibration.toml", "--hand", seq / "hand.toml",
                    "--init", pose0, "--publish", publish, "--wait-subscribers", "1", *FILTER, *extra)


def _ready(live: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Wait for live's line saying it takes frames (its kernels loaded, its subscriber there)."""
    import select

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if select.select([live.stderr], [], [], 0.2)[0]:
            line = live.stderr.readline()
            if "[live] tracking" in line:
                return
            assert line or live.poll() is None, "live ended before it was ready"
    raise AssertionError("live was not ready in time")


def _subscriber(address: str):
    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(address)
    return sock


def _collect(sock, procs, timeout_s: float = 90.0) -> tuple[list[dict], dict | None]:
    """Pose messages until live's end message (or every process gone and the socket quiet)."""
    poses, end = [], None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sock.poll(200):
            msg = decode_pose(sock.recv())
            if msg["type"] == "end":
                end = msg
                break
            poses.append(msg)
        elif all(p.poll() is not None for p in procs):
            break
    return poses, end


def _finish(proc: subprocess.Popen, timeout_s: float = 60.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def _kill_all(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def _replay_counts(out: str) -> tuple[int, int]:
    m = re.search(r"sent (\d+) camera-frames, dropped (\d+)", out)
    assert m, out
    return int(m.group(1)), int(m.group(2))


# --- messages, grouping, sources ----------------------------------------------------

def test_messages_round_trip_and_bad_ones_name_the_field():
    image = np.zeros((4, 5), dtype=bool)
    image[1, 2] = True
    obj = decode_message(encode_frame(CameraFrame("cam_0", 7, 12.5, image)))
    assert (obj["camera"], obj["frame"], obj["t_capture"]) == ("cam_0", 7, 12.5)
    np.testing.assert_array_equal(obj["image"], image)
    header, data = encode_frame(CameraFrame("cam_0", 7, 12.5, image))
    with pytest.raises(MessageError, match="bytes, shape"):
        decode_message([header, data[:-1]])
    with pytest.raises(MessageError, match="not msgpack"):
        decode_message([b"\xc1garbage"])
    import msgpack

    with pytest.raises(MessageError, match="schema version"):
        decode_message([msgpack.packb({"v": 2, "type": "frame"})])
    with pytest.raises(MessageError, match="'frame'"):
        decode_message([msgpack.packb({"v": 1, "type": "frame", "camera": "c", "t_capture": 1.0,
                                       "shape": [4, 5], "dtype": "bool"}), data])
    assert decode_message(encode_end("cam_1", 3, 1))["dropped"] == 1


def test_grouper_waits_for_missing_cameras_only_so_long_and_counts_gaps():
    g = Grouper(("a", "b", "c"), wait_s=0.1)
    f = lambda cam, n: CameraFrame(cam, n, float(n), np.zeros((2, 2), bool))  # noqa: E731
    assert g.add(f("a", 0), 0.0) == [] and g.add(f("b", 0), 0.0) == []
    assert [x.frame for x in g.add(f("c", 0), 0.01)] == [0]
    # frame 1 lacks c; frame 2 complete hands on both, in order
    g.add(f("a", 1), 0.02)
    g.add(f("b", 1), 0.02)
    for cam in "abc":
        out = g.add(f(cam, 2), 0.05)
    assert [(x.frame, sorted(x.frames)) for x in out] == [(1, ["a", "b"]), (2, ["a", "b", "c"])]
    # frame 4 (3 never sent) lacks b and c: handed on once its wait is over
    g.add(f("a", 4), 0.1)
    assert g.due(0.15) == []
    assert [x.frame for x in g.due(0.21)] == [4]
    assert g.gaps == 1 and g.missing == {"a": 1, "b": 2, "c": 3}
    assert g.add(f("b", 4), 0.3) == [] and g.late == 1
    # by capture time: within the tolerance is one group
    t = Grouper(("a", "b"), by="time", tolerance_s=0.01, wait_s=0.1)
    assert t.add(CameraFrame("a", 50, 100.000, None), 0.0) == []
    assert [sorted(x.frames) for x in t.add(CameraFrame("b", 9, 100.004, None), 0.0)] == [["a", "b"]]
    assert t.add(CameraFrame("b", 10, 100.030, None), 0.0) == []
    assert [x.frame for x in t.add(CameraFrame("a", 51, 100.033, None), 0.0)] == [1]


def test_latest_slot_keeps_the_newest_and_counts_the_rest():
    slot = LatestSlot(2)
    for i in range(5):
        slot.put(i)
    assert slot.dropped == 3 and slot.take(0) == 3 and slot.take(0) == 4 and slot.take(0.01) is None
    slot.close()
    assert slot.done


def test_zmq_source_counts_bad_messages_and_goes_on():
    pub = zmq.Context.instance().socket(zmq.PUB)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    src = ZmqSource([f"tcp://127.0.0.1:{port}"], ["cam_0"], {"cam_0": (5, 4)}, log=lambda _m: None)
    src.start()
    try:
        time.sleep(0.3)  # the subscription reaches the PUB
        good = encode_frame(CameraFrame("cam_0", 1, 2.0, np.ones((4, 5), bool)))
        for bad in ([b"not msgpack"], [good[0]], encode_frame(CameraFrame("cam_9", 1, 2.0, np.ones((4, 5), bool))),
                    encode_frame(CameraFrame("cam_0", 1, 2.0, np.ones((3, 5), bool))),
                    encode_frame(CameraFrame("cam_0", 1, 2.0, np.ones((4, 5, 3), np.uint8)))):
            pub.send_multipart(bad)
        pub.send_multipart(good)
        cf = None
        end = time.monotonic() + 5
        while cf is None and time.monotonic() < end:
            cf = src.read(0.2)
        assert cf is not None and cf.camera == "cam_0" and cf.image.all()
        assert src.bad == 5 and not src.finished
        pub.send_multipart(encode_end("cam_0", 1, 0))
        while not src.finished and time.monotonic() < end:
            src.read(0.1)
        assert src.finished and src.stats()["ends"] == {"cam_0": {"sent": 1, "dropped": 0}}
    finally:
        src.close()
        pub.close(0)


def test_capture_source_reads_silhouette_videos(take, tmp_path):
    seq_dir = take[0]
    seq = Sequence.open(seq_dir)
    masks = {c: [seq.read_silhouettes(int(f), [c])[0] for f in seq.frames[:10]] for c in seq.info.cameras[:2]}
    paths = {}
    for c, frames in masks.items():
        paths[c] = str(tmp_path / f"{c}.avi")
        w = cv2.VideoWriter(paths[c], cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (48, 48))
        for m in frames:
            w.write(cv2.cvtColor(m.astype(np.uint8) * 255, cv2.COLOR_GRAY2BGR))
        w.release()
    src = CaptureSource(paths, kind="silhouette", realtime=False)
    src.start()
    got: dict[str, list] = {c: [] for c in paths}
    end = time.monotonic() + 20
    while not src.finished and time.monotonic() < end:
        cf = src.read(0.1)
        if cf is not None:
            got[cf.camera].append(cf)
    src.close()
    for c in paths:
        assert [cf.frame for cf in got[c]] == list(range(10))
        for cf, m in zip(got[c], masks[c]):
            assert cf.image.dtype == bool and cf.image.shape == (48, 48)
            assert (cf.image & m).sum() / max((cf.image | m).sum(), 1) > 0.9
    with pytest.raises(ValueError, match="cannot open"):
        CaptureSource({"cam_0": str(tmp_path / "none.avi")}).start()


def test_sequence_source_drops_a_share_by_seed(take):
    def drops(seed):
        src = SequenceSource(take[0], fps=0, drop=0.2, seed=seed)
        src.start()
        sent = []
        while (cf := src.read(0.1)) is not None:
            sent.append((cf.camera, cf.frame))
        return sent, src.stats()

    a, sa = drops(1)
    b, _ = drops(1)
    assert a == b and sa["sent"] == len(a) and sa["sent"] + sa["dropped"] == 120 and 10 < sa["dropped"] < 40


def test_live_needs_a_calibration_and_an_initial_pose_for_network_sources(take, tmp_path):
    r = CliRunner().invoke(cli, ["live", "--source", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:2",
                                 *FILTER])
    assert r.exit_code != 0 and "--calibration" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(cli, ["live", "--source", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:2",
                                 "--calibration", str(take[0] / "calibration.toml"), *FILTER])
    assert r.exit_code != 0 and "--init FILE" in r.output
    r = CliRunner().invoke(cli, ["live", "--source", "cam_7=0", "--publish", "tcp://127.0.0.1:2",
                                 "--calibration", str(take[0] / "calibration.toml"), "--init", str(take[2]),
                                 *FILTER])
    assert r.exit_code != 0 and "cam_7" in r.output


# --- replay + live + a subscriber, end to end ------------------------------------------

def test_replay_live_and_subscriber_agree_with_track(take, tmp_path):
    seq, _, pose0 = take
    source, poses_at = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "live.npz"
    live = _live(seq, pose0, [source], poses_at, "--out", out)
    procs = [live]
    try:
        sub = _subscriber(poses_at)
        replay = _phalanx("replay", seq, "--fps", 30, "--publish", source, "--drop", 0.02, "--seed", 1)
        procs.append(replay)
        poses, end = _collect(sub, procs)
        rc, rout, rerr = _finish(replay)
        assert rc == 0, rerr
        lrc, lout, lerr = _finish(live)
        assert lrc == 0, lerr
    finally:
        _kill_all(procs)
    sent, dropped = _replay_counts(rout)
    assert sent + dropped == 120 and dropped >= 1  # this seed drops camera-frames
    tracks = load_tracks(out)
    assert tracks.complete and end is not None
    # every frame live processed reached the subscriber, with its pose
    assert f"processed {len(tracks)} frames" in lout
    assert end["frames_processed"] == len(tracks) == len(poses)
    np.testing.assert_array_equal([p["frame"] for p in poses], tracks.frames)
    np.testing.assert_array_equal([p["pose"] for p in poses], tracks.poses)
    np.testing.assert_array_equal([p["keypoints"] for p in poses], tracks.keypoints3d)
    used = np.array([[c in p["cameras_used"] for c in tracks.camera_names] for p in poses])
    np.testing.assert_array_equal(used, tracks.cameras_used)
    assert all(p["dof_names"][0] and len(p["pose"]) == 27 and len(p["keypoints"]) == 22 for p in poses)
    assert all((p["chamfer"][c] is None) == (c in p["cameras_missing"]) for p in poses for c in p["chamfer"])
    # the drops, counted on both sides: the publisher's own count, and live's
    # count of camera-frames missing from the frames it formed
    assert end["publishers"] == {c: end["publishers"][c] for c in tracks.camera_names}
    assert sum(p["dropped"] for p in end["publishers"].values()) == dropped
    assert sum(p["sent"] for p in end["publishers"].values()) == sent
    assert sum(end["missing_camera_frames"].values()) == dropped
    assert end["bad_messages"] == 0 and end["late_camera_frames"] == 0
    assert end["frames_processed"] + end["groups_dropped"] + end["frames_never_received"] == 40
    incomplete = int((~tracks.cameras_used).any(axis=1).sum())
    assert end["frames_incomplete"] == incomplete
    # the same frames, with the same cameras and seed, tracked offline: the same poses
    ref = tmp_path / "ref.npz"
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(ref), "--frames-of", str(out), "--init",
                                 str(pose0), *FILTER])
    assert r.exit_code == 0, r.output
    offline = load_tracks(ref)
    np.testing.assert_array_equal(offline.frames, tracks.frames)
    np.testing.assert_array_equal(offline.cameras_used, tracks.cameras_used)
    np.testing.assert_array_equal(offline.poses, tracks.poses)
    np.testing.assert_array_equal(offline.chamfer, tracks.chamfer)


def test_live_from_a_sequence_folder_records_it_and_track_frames_of_checks_it(take, tmp_path):
    """A live run whose source is a sequence folder records the take as `phalanx track`
    does; `phalanx track SEQ --frames-of` goes on with that take, and refuses a twin
    (the same sequence.toml and calibration, another first frame)."""
    import shutil

    seq, _, pose0 = take
    out = tmp_path / "live.npz"
    # as fast as read: live takes the latest frame, so some frames are left out
    live = _phalanx("live", "--source", seq, "--fps", 0, "--publish", f"tcp://127.0.0.1:{free_port()}",
                    "--out", out, "--init", pose0, *FILTER)
    rc, lout, lerr = _finish(live, 120)
    assert rc == 0, lerr
    tracks = load_tracks(out)
    assert tracks.complete and len(tracks) >= 1
    assert tracks.sequence == Sequence.open(seq).identity()
    ref = tmp_path / "ref.npz"
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(ref), "--frames-of", str(out), "--init",
                                 str(pose0), *FILTER])
    assert r.exit_code == 0, r.output
    np.testing.assert_array_equal(load_tracks(ref).frames, tracks.frames)
    twin = tmp_path / "twin"
    shutil.copytree(seq, twin)
    (twin / "cam_0" / "000000.png").write_bytes((seq / "cam_0" / "000003.png").read_bytes())
    other = tmp_path / "other.npz"
    r = CliRunner().invoke(cli, ["track", str(twin), "--out", str(other), "--frames-of", str(out), "--init",
                                 str(pose0), *FILTER])
    assert r.exit_code == 1 and "live.npz" in r.output and "cam_0" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and not other.exists()


def test_interrupting_live_leaves_a_valid_tracks_file(take, tmp_path):
    seq, long, pose0 = take
    source, poses_at = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "live.npz"
    live = _live(seq, pose0, [source], poses_at, "--out", out)
    procs = [live]
    try:
        sub = _subscriber(poses_at)
        procs.append(_phalanx("replay", long, "--fps", 30, "--publish", source))
        seen = []
        deadline = time.monotonic() + 60
        while len(seen) < 10 and time.monotonic() < deadline:
            if sub.poll(200):
                seen.append(decode_pose(sub.recv()))
        assert len(seen) == 10
        live.send_signal(signal.SIGINT)
        rest, end = _collect(sub, [live], 30)
        rc, lout, lerr = _finish(live)
    finally:
        _kill_all(procs)
    assert rc == 130, lerr
    assert "interrupted" in lout and end is not None and end["interrupted"]
    tracks = load_tracks(out)  # valid: every field checked
    assert not tracks.complete and len(tracks) == len(seen) + len(rest) >= 10
    np.testing.assert_array_equal(tracks.frames, [p["frame"] for p in seen + rest])


def test_a_camera_that_goes_away_and_comes_back(medium, tmp_path):
    seq, pose0 = medium
    a, b, poses_at = (f"tcp://127.0.0.1:{free_port()}" for _ in range(3))
    out = tmp_path / "live.npz"
    # the filter alone (--refine 0): the frames' latencies are timed below
    live = _live(seq, pose0, [a, b], poses_at, "--out", out, "--wait-ms", 100, "--refine", 0)
    procs = [live]
    try:
        sub = _subscriber(poses_at)
        _ready(live)
        # the replays' shared clock: five seconds for them to start (a replay that
        # starts after the take's 5 s skips every frame and ends before its SIGINT;
        # two seconds were too few on a loaded 2-core machine)
        start = time.time() + 5.0
        clock = ["--fps", 30, "--start-at", f"{start:.3f}"]
        procs.append(_phalanx("replay", seq, "--publish", a, "--cameras", "cam_0,cam_1", *clock))
        cam2 = _phalanx("replay", seq, "--publish", b, "--cameras", "cam_2", *clock)
        procs.append(cam2)
        poses: list[dict] = []

        def gather_until(t: float) -> None:
            while time.time() < t:
                if sub.poll(50):
                    msg = decode_pose(sub.recv())
                    assert msg["type"] == "pose"
                    poses.append(msg)

        gather_until(start + 1.0)  # frame 30
        cam2.send_signal(signal.SIGINT)
        gone = time.time()
        rc, cout, _err = _finish(cam2)
        assert rc == 130 and "interrupted" in cout, (rc, cout, _err)
        gather_until(start + 2.0)  # frame 60
        back = time.time()
        procs.append(_phalanx("replay", seq, "--publish", b, "--cameras", "cam_2", *clock))
        rest, end = _collect(sub, procs)
        poses += rest
        _finish(live)
    finally:
        _kill_all(procs)
    assert end is not None and not end["interrupted"]
    by_frame = {p["frame"]: p for p in poses}
    # gone: tracking goes on with the other two, each frame within a second of its capture
    without = [p for p in poses if "cam_2" in p["cameras_missing"]]
    assert len(without) >= 15
    # (on a loaded machine one of the others may miss the wait now and then too)
    assert all(p["cameras_used"] and set(p["cameras_used"]) <= {"cam_0", "cam_1"} for p in without)
    assert sum(p["cameras_used"] == ["cam_0", "cam_1"] for p in without) >= 0.8 * len(without)
    first_without = min(p["frame"] for p in without)
    assert by_frame[first_without]["t_publish"] - gone < 1.0
    assert max(p["latency_s"] for p in poses) < 1.0
    # no stall while it was gone: poses keep coming (a loaded machine may drop
    # frames it cannot keep up with, counted, but never stops publishing)
    published = sorted(p["t_publish"] for p in poses if first_without <= p["frame"] < 60)
    assert len(published) >= 5 and max(np.diff(published)) < 0.5
    # back: used again once its replay is up (a Python process's start, about a
    # second), and from then on in every frame
    returned = [p["frame"] for p in poses if p["frame"] > 60 and "cam_2" in p["cameras_used"]]
    assert len(returned) >= 10
    first_back = min(returned)
    assert by_frame[first_back]["t_capture"] - back < 2.0
    assert all("cam_2" in p["cameras_used"] for p in poses if p["frame"] >= first_back)
    assert load_tracks(out).complete


def test_live_through_two_local_workers_tracks_as_in_process(tmp_path):
    """`phalanx live --workers 2` on a 5-camera take replayed at 30 fps with 2%
    of frames dropped: the render service of `phalanx track --workers`, every
    processed frame's pose published, those of the same frames tracked in process."""
    seq = tmp_path / "seq5"
    synthesize(seq, SynthSettings(num_cameras=5, image_size=48, frames=40, seed=4), progress=False)
    pose0 = tmp_path / "pose0.npy"
    np.save(pose0, Sequence.open(seq).truth().poses[0])
    source, poses_at = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "live.npz"
    live = _live(seq, pose0, [source], poses_at, "--out", out, "--workers", 2, "--heartbeat", 0.2)
    procs = [live]
    try:
        sub = _subscriber(poses_at)
        replay = _phalanx("replay", seq, "--fps", 30, "--publish", source, "--drop", 0.02, "--seed", 1)
        procs.append(replay)
        poses, end = _collect(sub, procs, timeout_s=150)
        assert _finish(replay)[0] == 0
        lrc, lout, lerr = _finish(live)
        assert lrc == 0, lerr
    finally:
        _kill_all(procs)
    assert "serves cameras" in lerr  # two local workers registered
    tracks = load_tracks(out)
    assert tracks.complete and end is not None and end["frames_processed"] == len(tracks) == len(poses)
    ref = tmp_path / "ref.npz"
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(ref), "--frames-of", str(out), "--init",
                                 str(pose0), *FILTER])
    assert r.exit_code == 0, r.output
    offline = load_tracks(ref)
    np.testing.assert_array_equal(offline.frames, tracks.frames)
    np.testing.assert_array_equal(offline.cameras_used, tracks.cameras_used)
    np.testing.assert_allclose(offline.poses, tracks.poses, rtol=1e-6, atol=1e-6)
    assert len(tracks.camera_names) == 5
    # what the subscriber got is what was written, frame by frame
    assert [p["frame"] for p in poses] == [int(f) for f in tracks.frames]


def test_watch_counts_poses_latency_and_bad_messages():
    """`watch` against a PUB socket of the test's: three poses, a message that
    is no pose, the end; its counts and percentiles are those of what was sent."""
    import threading

    from coordinator.live.messages import encode_pose
    from coordinator.live.watch import watch

    address = f"tcp://127.0.0.1:{free_port()}"
    pub = zmq.Context.instance().socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind(address)
    lines: list[str] = []
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("s", watch(address, 0.2, echo=lines.append)))
    t.start()
    try:
        time.sleep(0.5)  # the subscription reaches the publisher
        for i, (lat, missing) in enumerate([(0.010, []), (0.030, ["cam_1"]), (0.020, [])]):
            pub.send(encode_pose({"v": 1, "type": "pose", "frame": i, "latency_s": lat, "cameras_missing": missing,
                                  "groups_dropped": i}))
        pub.send(b"\x00 not msgpack")
        pub.send(encode_pose({"v": 1, "type": "end", "frames_processed": 3, "groups_dropped": 2,
                              "frames_never_received": 0}))
        t.join(10)
    finally:
        pub.close(0)
    s = result["s"]
    assert not t.is_alive() and s.end is not None
    assert s.poses == 3 and s.bad_messages == 1 and s.incomplete == 1 and s.groups_dropped == 2
    assert "latency p50 20.0 ms" in s.line() and any(line.startswith("total: 3 poses") for line in lines)


def test_watch_follows_a_live_session_to_its_end(take, tmp_path):
    seq, _, pose0 = take
    source, poses_at = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "live.npz"
    live = _live(seq, pose0, [source], poses_at, "--out", out)  # waits for one subscriber: watch
    procs = [live]
    try:
        watcher = _phalanx("watch", poses_at, "--interval", 0.5)
        procs.append(watcher)
        replay = _phalanx("replay", seq, "--fps", 30, "--publish", source)
        procs.append(replay)
        assert _finish(replay)[0] == 0
        lrc, _, lerr = _finish(live)
        assert lrc == 0, lerr
        wrc, wout, werr = _finish(watcher)
        assert wrc == 0, werr
    finally:
        _kill_all(procs)
    n = len(load_tracks(out))
    assert f"total: {n} poses" in wout and f"the session ended: {n} frames processed" in wout
    assert "frames/s" in wout and "latency p50" in wout


def test_a_watch_lines_rate_is_its_windows_poses_over_its_length():
    from coordinator.live.watch import WatchStats

    s = WatchStats()
    assert s.line(0, 1.0).startswith("0 poses (0.0 frames/s)")  # nothing yet: no rate below zero
    s.poses, s.latencies, s.first_at, s.last_at = 5, [0.01] * 5, 10.0, 12.0
    assert s.line(0, 0.5).startswith("5 poses (10.0 frames/s)")  # the first window counts every pose
    assert s.line(3, 0.5).startswith("5 poses (4.0 frames/s)")
    assert s.line().startswith("5 poses (2.0 frames/s)")  # the whole watch: 4 intervals in 2 s
