"""The silhouette cut beyond the wrist (common/wrist.py) against brute-force ray casting."""
import numpy as np
import pytest

from common.camera import Camera
from common.gestures import gesture_pose
from common.hand import HandShape, keypoints3d
from common.primitives import pose_primitives
from common.rig import default_rig
from common.render import render_sdf
from common.wrist import FOREARM_LENGTH, FOREARM_RADIUS, KEEP_PX, cut_beyond_wrist

SIZE = (64, 64)


def _rays_hit_cylinder(cam: Camera, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(H, W) bool: whether the ray through each pixel centre meets the solid
    cylinder from a to b, by sampling each ray densely (brute force)."""
    v, u = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    pix = np.stack([u.ravel(), v.ravel()], axis=1).astype(float)
    K = cam.matrix
    d_cam = np.stack([(pix[:, 0] - K[0, 2]) / K[0, 0], (pix[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(pix))], axis=1)
    R = cam.R_cam_from_world
    d_world = d_cam @ R  # R^T d
    centre = cam.center_world
    axis = (b - a) / np.linalg.norm(b - a)
    hit = np.zeros(len(pix), dtype=bool)
    for s in np.linspace(10.0, 130.0, 1200):
        x = centre + s * d_world
        t = (x - a) @ axis
        lateral = np.linalg.norm((x - a) - t[:, None] * axis, axis=1)
        hit |= (t >= 0) & (t <= np.linalg.norm(b - a)) & (lateral <= radius)
    return hit.reshape(SIZE[1], SIZE[0])


@pytest.mark.parametrize("gesture,rotation", [("paper", (0, 0, 0)), ("rock", (20, -15, 30))])
def test_the_cut_is_the_forearm_cylinders_image(gesture, rotation):
    shape = HandShape.default()
    pose = gesture_pose(gesture, rotation)
    cams = default_rig(3, SIZE)
    kp = keypoints3d(pose, shape)
    wrist = kp[[20, 21]].mean(axis=0)
    axis = kp[[4, 8, 12, 16]].mean(axis=0) - wrist
    axis /= np.linalg.norm(axis)
    radius = FOREARM_RADIUS * 0.5 * np.linalg.norm(kp[20] - kp[21])
    full = np.ones((len(cams), SIZE[1], SIZE[0]), dtype=bool)
    cut = cut_beyond_wrist(full, pose, shape, cams, margin=1.5)
    prims = pose_primitives(pose[None], shape, cams)
    for c, cam in enumerate(cams):
        truth = _rays_hit_cylinder(cam, wrist - 1.5 * axis, wrist - (1.5 + FOREARM_LENGTH) * axis, radius)
        field = render_sdf(prims.caps[0, c], prims.polys[0, c], prims.poly_r[0, c], SIZE)
        hand = field < 0
        # the removed pixels are those whose rays meet the cylinder, less the
        # estimate's own pixels (within KEEP_PX), up to the outline's pixels
        expected = truth & (field > KEEP_PX)
        removed = ~cut[c]
        assert (removed != expected).sum() <= 0.02 * expected.sum() + 4 * np.sqrt(expected.sum())
        assert expected.sum() > 50
        # the model's own hand is always kept
        assert np.all(cut[c][hand])


def test_a_forearm_behind_the_camera_cuts_nothing():
    shape = HandShape.default()
    pose = gesture_pose("paper")
    kp = keypoints3d(pose, shape)
    wrist = kp[[20, 21]].mean(axis=0)
    axis = kp[[4, 8, 12, 16]].mean(axis=0) - wrist
    # a camera in front of the fingers, looking back along the hand away from the forearm
    eye = wrist + 30 * axis / np.linalg.norm(axis)
    cam = Camera.look_at("ahead", SIZE, 28.0, eye=eye, target=eye + axis, up=kp[20] - kp[21])
    sils = np.ones((1, SIZE[1], SIZE[0]), dtype=bool)
    np.testing.assert_array_equal(cut_beyond_wrist(sils, pose, shape, [cam], 1.5), sils)


def test_bad_arguments_are_refused():
    shape = HandShape.default()
    cams = default_rig(2, SIZE)
    with pytest.raises(ValueError, match="silhouettes"):
        cut_beyond_wrist(np.zeros((3, 64, 64), bool), gesture_pose("paper"), shape, cams, 1.0)
    with pytest.raises(ValueError, match="margin"):
        cut_beyond_wrist(np.zeros((2, 64, 64), bool), gesture_pose("paper"), shape, cams, -1.0)


# --- each candidate's own forearm (ChamferSettings.forearm) ---------------------

def _capsule_pixels(capsule, size=SIZE):
    """(H, W) bool: pixels of a 2D capsule (ax, ay, bx, by, r), float64 brute force."""
    from common.render import _segment_distance

    v, u = np.mgrid[0:size[1], 0:size[0]].astype(float)
    return _segment_distance(u, v, np.array(capsule[0:2]), np.array(capsule[2:4])) < capsule[4]


@pytest.mark.parametrize("gesture,rotation", [("paper", (0, 0, 0)), ("rock", (20, -15, 30))])
def test_each_candidates_forearm_is_its_cylinders_image(gesture, rotation):
    """The 2D capsule of forearm_capsules covers what rays meeting the forearm
    cylinder (from the margin on, as long as the cut's) cover, up to the
    perspective its one radius leaves out."""
    from common.wrist import forearm_capsules

    shape = HandShape.default()
    pose = gesture_pose(gesture, rotation)
    other = gesture_pose("scissors", (-10, 25, 5), position=(2.0, -1.0, 0.5))
    cams = default_rig(3, SIZE)
    caps = forearm_capsules(np.stack([other, pose]), shape, cams, 1.5)
    assert caps.shape == (2, 3, 5)
    np.testing.assert_allclose(caps[1], forearm_capsules(pose, shape, cams, 1.5)[0])  # rows are independent
    kp = keypoints3d(pose, shape)
    wrist = kp[[20, 21]].mean(axis=0)
    axis = kp[[4, 8, 12, 16]].mean(axis=0) - wrist
    axis /= np.linalg.norm(axis)
    radius = FOREARM_RADIUS * 0.5 * np.linalg.norm(kp[20] - kp[21])
    for c, cam in enumerate(cams):
        np.testing.assert_allclose(caps[1, c, 0:2], cam.project(wrist - 1.5 * axis), atol=1e-9)
        truth = _rays_hit_cylinder(cam, wrist - 1.5 * axis, wrist - (1.5 + FOREARM_LENGTH) * axis, radius)
        mine = _capsule_pixels(caps[1, c])
        # the capsule's round near end reaches up to r beyond the cylinder's flat one
        near_end = _capsule_pixels((*caps[1, c, 0:2], *caps[1, c, 0:2], caps[1, c, 4]))
        inter, union = (truth & mine).sum(), (truth | (mine & ~near_end)).sum()
        assert truth.sum() > 50 and inter / union > 0.85, (c, inter / union)


def test_capsule_records_test_pixels_as_the_float64_distance_does():
    from common.render import _segment_distance, capsule_records, record_covers

    rng = np.random.default_rng(4)
    v, u = np.mgrid[0:40, 0:50].astype(float)
    for _ in range(20):
        a, b = rng.uniform(-10, 60, 2), rng.uniform(-10, 60, 2)
        if rng.random() < 0.2:
            b = a.copy()  # a point
        r = rng.uniform(0.5, 9.0)
        rec = capsule_records(np.r_[a, b, r])
        assert rec.shape == (8,) and rec.dtype == np.float32
        d = _segment_distance(u, v, a, b) - r
        away = np.abs(d) > 1e-3  # float32 may decide the pixels on the outline either way
        np.testing.assert_array_equal(record_covers(rec, u, v)[away], (d < 0)[away])
    assert not record_covers(capsule_records(np.array([5.0, 5.0, 30.0, 5.0, -1.0])), u, v).any()


def test_a_silhouette_of_hand_and_forearm_is_explained_only_with_the_forearm():
    """A candidate scored on its own rendering plus its forearm's pixels: 0
    with ChamferSettings.forearm (every silhouette pixel is its hand's or its
    forearm's), more without; the Warp CPU kernel gives the numpy reference's
    numbers for other candidates too; metrics without a camera half ignore it."""
    from common.render import ChamferSettings, capsule_records, forearm_covers
    from common.wrist import forearm_capsules
    from worker.evaluators import LocalEvaluator

    shape = HandShape.default()
    cams = default_rig(3, SIZE)
    pose = gesture_pose("paper", (10, -5, 15))
    prims = pose_primitives(pose[None], shape, cams)
    rec = capsule_records(forearm_capsules(pose, shape, cams, 1.5))[0]
    v, u = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    sils = np.stack([(render_sdf(prims.caps[0, c], prims.polys[0, c], prims.poly_r[0, c], SIZE) < 0)
                     | forearm_covers(rec[c], u, v) for c in range(len(cams))])
    rng = np.random.default_rng(8)
    poses = np.vstack([pose, pose + rng.normal(0, 3, (5, 27))]).astype(np.float32)
    out = {}
    for name, settings in (("off", ChamferSettings()), ("on", ChamferSettings(forearm=1.5)),
                           ("ssd", ChamferSettings(metric="ssd", forearm=1.5)), ("ssd off", ChamferSettings(metric="ssd"))):
        for backend in ("warp", "numpy"):
            ev = LocalEvaluator(shape, cams, settings, backend=backend)
            ev.set_frame(0, sils)
            out[name, backend] = ev.evaluate(poses)
    assert np.all(out["on", "numpy"][:, 0] == 0.0) and np.all(out["off", "numpy"][:, 0] > 0.5)
    assert np.all(out["on", "numpy"] <= out["off", "numpy"] + 1e-9)
    for name in ("off", "on", "ssd"):
        np.testing.assert_allclose(out[name, "warp"], out[name, "numpy"], rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(out["ssd", "warp"], out["ssd off", "warp"])


def test_the_forearm_ends_flat_where_it_starts():
    """A forearm explains no pixel before its start: not the round cap of a
    capsule, which would reach a forearm's radius back into the palm."""
    from common.render import capsule_records, forearm_covers, record_covers

    rec = capsule_records(np.array([20.0, 20.0, 60.0, 20.0, 8.0]))
    v, u = np.mgrid[0:40, 0:80]
    flat, round_ = forearm_covers(rec, u, v), record_covers(rec, u, v)
    assert not flat[:, :20].any() and flat[20, 20:61].all() and flat[13, 30] and not flat[11, 30]
    # beyond the start the two agree; before it only the capsule's cap covers
    np.testing.assert_array_equal(flat[:, 20:], round_[:, 20:])
    assert round_[20, 13:20].all()


def test_forearm_settings_are_checked_and_travel():
    from common.render import ChamferSettings
    from coordinator.track import TrackSettings

    for bad in (-1.0, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="forearm"):
            ChamferSettings(forearm=bad)
    s = ChamferSettings(forearm=1.5)
    assert ChamferSettings.from_dict(s.to_dict()) == s and s.forearm_on
    assert not ChamferSettings(metric="half_rendered", forearm=1.5).forearm_on
    assert TrackSettings(model="constrained", forearm=2.0).chamfer_settings() == ChamferSettings(forearm=2.0)
    # the CUDA kernels take forearms too
    assert TrackSettings(model="constrained", forearm=1.5, device="cuda").forearm == 1.5


def test_forearm_tracks_the_same_through_a_worker(tmp_path):
    """ChamferSettings.forearm travels to the render workers: one local worker
    tracks as the in-process evaluator does with it, and not as without it."""
    from common.tracks import load_tracks
    from coordinator.service.launch import run_distributed
    from coordinator.service.remote import RemoteSettings
    from coordinator.synthesis.synth import SynthSettings, synthesize
    from coordinator.track import TrackSettings, run_track

    seq = tmp_path / "seq"
    synthesize(seq, SynthSettings(transitions=6, frames_per_transition=6, num_cameras=2, image_size=48, seed=11),
               progress=False)
    quiet = dict(progress=False, log=lambda _m: None)
    track = dict(model="constrained", particles=24, repeat=2, init="truth", seed=3, max_frames=3)
    run_track(seq, tmp_path / "in.npz", TrackSettings(forearm=1.5, **track), **quiet)
    run_track(seq, tmp_path / "none.npz", TrackSettings(**track), **quiet)
    run_distributed(seq, tmp_path / "worker.npz", TrackSettings(forearm=1.5, **track), workers=1,
                    remote=RemoteSettings(heartbeat_s=0.2, heartbeat_timeout_s=5.0, deadline_s=20.0,
                                          wait_workers_s=60.0), **quiet)
    inproc, worker, none = (load_tracks(tmp_path / f"{n}.npz") for n in ("in", "worker", "none"))
    np.testing.assert_allclose(worker.poses, inproc.poses, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(worker.chamfer, inproc.chamfer, rtol=1e-6)
    assert not np.allclose(none.chamfer, inproc.chamfer)
