"""The foreign renderer: a hand that is not phalanx's, drawn exactly as cameras see it."""
import cv2
import numpy as np
import pytest

from common.camera import load_calibration
from common.gestures import gesture_pose
from common.hand import HandShape, forward_kinematics
from common.primitives import pose_primitives
from common.rig import default_rig
from common.sequence import Sequence
from coordinator.synthesis import foreign as F
from coordinator.synthesis.foreign import (DIP_COUPLING, ForeignHand, ForeignSettings, foreign_keypoints,
                                           foreign_mesh, occluded_keypoints, render_view, synthesize_foreign)
from coordinator.synthesis.synth import make_truth
from coordinator.synthesis.synth import rasterize as phalanx_rasterize

TIPS = [3, 7, 11, 15, 19]


def _distorted_rig(size):
    cams = default_rig(5, (size, size))
    for i, c in enumerate(cams):
        c.distortions = np.array([-0.25 + 0.1 * i, 0.08, 0.002 * i, -0.001, 0.01])
    return cams


def _ray_cast(triangles, parts, cam):
    """Brute force: for every pixel, the ray through its centre (undistorted
    with OpenCV) against every triangle; (hand, object) masks of the nearest hits."""
    W, H = cam.size
    yy, xx = np.mgrid[0:H, 0:W]
    px = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
    norm = cv2.undistortPoints(px[:, None, :], cam.matrix, cam.distortions).reshape(-1, 2)
    # only rays inside the vertices' bounds on the normalised plane can hit (exact for a pinhole)
    pc = cam.to_camera(triangles.reshape(-1, 3))
    q = pc[:, :2] / pc[:, 2:3]
    near = np.all((norm >= q.min(axis=0) - 1e-9) & (norm <= q.max(axis=0) + 1e-9), axis=1)
    rays = np.concatenate([norm[near], np.ones((near.sum(), 1))], axis=1) @ cam.R_cam_from_world
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    o = cam.center_world
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    tvec = o - v0
    qvec = np.cross(tvec, e1)
    nearest = np.full(len(rays), np.inf)
    which = np.full(len(rays), -1)
    for s in range(0, len(rays), 128):
        d = rays[s:s + 128]
        p = np.cross(d[:, None, :], e2[None])
        det = (p * e1[None]).sum(axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = (p * tvec[None]).sum(axis=2) * inv
            v = (d @ qvec.T) * inv
            t = (qvec * e2).sum(axis=1)[None] * inv
        t = np.where((np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0), t, np.inf)
        nearest[s:s + 128] = t.min(axis=1)
        which[s:s + 128] = t.argmin(axis=1)
    hit = np.isfinite(nearest)
    is_obj = np.zeros(len(rays), dtype=bool)
    is_obj[hit] = parts[which[hit]] == F.PART_OBJECT
    hand = np.zeros(W * H, dtype=bool)
    obj = np.zeros(W * H, dtype=bool)
    idx = np.nonzero(near)[0]
    hand[idx[hit & ~is_obj]] = True
    obj[idx[hit & is_obj]] = True
    return hand.reshape(H, W), obj.reshape(H, W)


def _boundary(mask):
    m = mask.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    return cv2.dilate(m, k) != cv2.erode(m, k)


@pytest.mark.parametrize("gesture, rotation, held, cameras", [
    ("rock", (15.0, -25.0, 8.0), "none", (0, 3)),
    ("scissors", (-10.0, 30.0, -5.0), "ball", (1, 2)),
])
def test_silhouettes_equal_brute_force_ray_casting_with_distortion(gesture, rotation, held, cameras):
    cams = _distorted_rig(48)
    pose = gesture_pose(gesture, rotation=rotation, position=(1.0, 0.5, -1.5))
    mesh, _ = foreign_mesh(pose[None], held_object=held)
    tris = mesh.triangles(0)
    for c in cameras:
        view = render_view(tris, mesh.parts, cams[c])
        hand, obj = _ray_cast(tris, mesh.parts, cams[c])
        assert hand.sum() > 150
        iou = (view.hand & hand).sum() / (view.hand | hand).sum()
        assert iou >= 0.99, (c, iou)
        assert not np.any((view.hand != hand) & ~_boundary(hand))
        if held != "none":
            assert obj.sum() > 20 and (view.object & obj).sum() / (view.object | obj).sum() >= 0.97


def test_rasterize_keeps_exactly_the_pixel_centres_inside():
    rng = np.random.default_rng(3)
    tri = rng.uniform(-5, 45, (300, 3, 2))
    pix, face, bary = F.rasterize(tri, (40, 30))
    yy, xx = np.mgrid[0:30, 0:40]
    for f in range(0, 300, 7):
        a, b, c = tri[f]

        def side(p, q):
            return (q[0] - p[0]) * (yy - p[1]) - (q[1] - p[1]) * (xx - p[0])

        s = np.stack([side(a, b), side(b, c), side(c, a)])
        inside = np.all(s >= 0, axis=0) | np.all(s <= 0, axis=0)
        got = np.zeros(30 * 40, dtype=bool)
        got[pix[face == f]] = True
        assert np.array_equal(got.reshape(30, 40), inside)
    # barycentric coordinates reproduce the pixel centre
    p = np.einsum("mk,mkd->md", bary, tri[face])
    assert np.allclose(p, np.stack([pix % 40, pix // 40], axis=1), atol=1e-6)


def test_kinematics_are_not_phalanx_and_the_dip_follows_the_pip():
    shape = HandShape.default()
    for g in ("rock", "paper", "scissors"):
        pose = gesture_pose(g, rotation=(5.0, 10.0, -5.0))
        kp = foreign_keypoints(pose[None])[0]
        ph = forward_kinematics(pose[None], shape).keypoints[0]
        assert np.linalg.norm(kp - ph, axis=1).mean() >= 0.3
        for d in range(1, 5):
            j = kp[4 * d:4 * d + 4]
            seg = np.diff(j, axis=0)
            seg /= np.linalg.norm(seg, axis=1, keepdims=True)
            # a rotation by theta about an axis at beta from the normal of the
            # segment turns it by alpha: cos alpha = sin^2 beta + cos^2 beta cos theta
            sb2 = np.sin(np.radians(F.FLEX_OBLIQUITY[d - 1])) ** 2

            def turned(u, v):
                return np.degrees(np.arccos(np.clip((u @ v - sb2) / (1 - sb2), -1, 1)))

            assert turned(seg[0], seg[1]) == pytest.approx(abs(pose[4 * d + 1]), abs=0.01)
            assert turned(seg[1], seg[2]) == pytest.approx(DIP_COUPLING * abs(pose[4 * d + 1]), abs=0.01)
        # the pose's DIP values do not move this hand
        other = pose.copy()
        other[[6, 10, 14, 18]] += 30.0
        assert np.allclose(foreign_keypoints(other[None])[0], kp)
    # the metacarpal arch deepens from an open hand to a fist: the index and
    # little MCPs go palmar of the middle and ring MCPs
    local = {g: foreign_keypoints(gesture_pose(g)[None])[0] for g in ("paper", "rock")}
    depth = {g: 0.5 * (k[4, 2] + k[16, 2]) - 0.5 * (k[8, 2] + k[12, 2]) for g, k in local.items()}
    assert depth["rock"] > depth["paper"] + 0.3 > 0.3


def test_surface_differs_from_phalanx_capsules():
    cams = default_rig(5, (96, 96))
    shape = HandShape.default()
    dims = ForeignHand().dimensions()
    # tapered, flatter than round, and not phalanx's radii
    assert np.all(dims.segment_thickness < dims.segment_breadth)
    assert np.all(np.diff(dims.segment_radius[1:], axis=1) < 0)
    off = np.abs(dims.segment_radius / shape.radii - 1)
    assert off.mean() > 0.15 and (off > 0.1).mean() >= 0.6
    assert 2.5 <= dims.palm_thickness <= 3.0 and dims.palm_thickness > 2 * shape.palm_radius * 1.2
    assert dims.wrist_breadth < 2 * F.FOREARM_HALF_BREADTH[2]  # the stub widens away from the wrist
    for g in ("rock", "paper"):
        pose = gesture_pose(g)
        mesh, _ = foreign_mesh(pose[None])
        prims = pose_primitives(pose[None], shape, cams)
        for c in (0, 2):
            ours = render_view(mesh.triangles(0), mesh.parts, cams[c]).hand
            theirs = phalanx_rasterize(prims.caps[0, c], prims.polys[0, c], prims.poly_r[0, c], (96, 96))
            assert (ours & theirs).sum() / (ours | theirs).sum() < 0.85


def test_dimensions_are_the_widths_the_cameras_see():
    """Seen from straight in front of the palm, a finger's middle phalanx is
    as broad in the image as ForeignHand.dimensions says (perspective at its depth)."""
    from common.camera import Camera

    cam = Camera.look_at("front", (512, 512), 28.0, (0.0, 12.0, 60.0), (0.0, 12.0, 0.0), up=(0, 1, 0))
    pose = gesture_pose("paper")
    mesh, sk = foreign_mesh(pose[None], ForeignHand(girth=1.1))
    sil = render_view(mesh.triangles(0), mesh.parts, cam).hand
    dims = ForeignHand(girth=1.1).dimensions()
    kp = sk.keypoints[0]
    for d in (1, 2, 3):
        axis = cam.project(kp[4 * d + 2]) - cam.project(kp[4 * d + 1])
        across = abs(axis[1]) / np.linalg.norm(axis)  # a row crosses the spread finger obliquely
        widths = []
        for u in np.linspace(0.15, 0.85, 8):  # rows along the phalanx, away from its joints
            p = (1 - u) * kp[4 * d + 1] + u * kp[4 * d + 2]
            x, y = np.round(cam.project(p)).astype(int)
            row = sil[y]
            left, right = x, x
            while row[left - 1]:
                left -= 1
            while row[right + 1]:
                right += 1
            widths.append((right - left + 1) * across * cam.to_camera(p)[2] / cam.focal)
        assert np.mean(widths) == pytest.approx(dims.segment_breadth[d, 1], rel=0.04), d


def test_round_digits_are_as_thick_as_broad():
    """finger_flatness 0: every digit section as thick as broad, its mean caliper
    half-width half that; the default's fingers are thinner than broad, the palm the same."""
    flat, round_ = ForeignHand().dimensions(), ForeignHand(finger_flatness=0.0).dimensions()
    np.testing.assert_allclose(round_.segment_thickness, round_.segment_breadth)
    # (the palmar side a little deeper than the dorsal: not quite a circle)
    np.testing.assert_allclose(round_.segment_radius, round_.segment_breadth / 2, rtol=1e-2)
    np.testing.assert_allclose(round_.segment_breadth, flat.segment_breadth)
    assert (flat.segment_thickness < 0.92 * flat.segment_breadth).all()
    assert (round_.palm_thickness, round_.palm_breadth) == (flat.palm_thickness, flat.palm_breadth)


def test_a_fist_hides_fingertips():
    cams = default_rig(5, (64, 64))
    hidden = {}
    for g in ("rock", "paper"):
        pose = gesture_pose(g)
        mesh, sk = foreign_mesh(pose[None])
        tris = mesh.triangles(0)
        hidden[g] = np.array([occluded_keypoints(sk.keypoints[0], tris, mesh.parts, c) for c in cams])
    assert hidden["rock"][:, TIPS[1:]].any(axis=0).sum() >= 2  # several fingertips hidden from some camera
    assert hidden["rock"].sum() > hidden["paper"].sum() + 10
    assert not hidden["paper"][2, TIPS[1:]].any()  # the open hand's fingertips face the middle camera


@pytest.fixture(scope="module")
def foreign_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("foreign") / "seq"
    s = ForeignSettings(transitions=6, frames_per_transition=4, num_cameras=3, image_size=56, seed=5,
                        keypoints_every=3)
    r = synthesize_foreign(out, s, progress=False)
    return out, s, r


def test_sequence_reads_back_without_a_hand_file(foreign_seq):
    out, s, r = foreign_seq
    assert not (out / "hand.toml").exists()
    seq = Sequence.open(out)
    assert seq.info.num_frames == s.total_frames() and len(seq.info.cameras) == 3 and seq.info.kind == "silhouette"
    truth = seq.truth()
    poses, labels, _ = make_truth(s)
    assert np.array_equal(truth.poses, poses)  # the driving values
    assert np.allclose(truth.keypoints3d, foreign_keypoints(poses, s.hand))
    assert seq.labels() == labels
    cams = load_calibration(seq.calibration_path)
    kp = seq.keypoints2d()
    assert sorted(kp.frames) == list(range(0, s.total_frames(), 3))
    weights = []
    for f in kp.frames:
        sils = seq.read_silhouettes(f)
        for c, cam in enumerate(cams):
            rows = kp.frames[f][cam.name]
            proj = cam.project(truth.keypoints3d[f])
            assert np.abs(rows[:, :2] - proj).max() < 3.0
            weights.append(rows[:, 2])
            # every true keypoint projects onto the silhouette (joint centres lie inside
            # the hand; the contour noise may take a pixel or two off a thin fingertip)
            grown = cv2.dilate(sils[c].astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            ij = np.round(proj).astype(int)
            assert grown[ij[:, 1], ij[:, 0]].all(), (f, cam.name)
    w = np.concatenate(weights)
    assert set(np.unique(w)) == {0.1, 1.0}
    assert r.frames_per_second > 0 and r.dimensions.palm_breadth > 7


def test_contour_noise_moves_only_the_boundary(foreign_seq):
    cams = default_rig(3, (56, 56))
    mesh, _ = foreign_mesh(gesture_pose("paper")[None])
    clean = render_view(mesh.triangles(0), mesh.parts, cams[1]).hand
    noisy = F.wander_contour(clean, 0.5, np.random.default_rng(0))
    changed = noisy != clean
    assert 5 < changed.sum() < 0.2 * clean.sum()
    near = cv2.dilate(_boundary(clean).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert not np.any(changed & ~near)
    seq = Sequence.open(foreign_seq[0])
    assert seq.read_silhouettes(0).any(axis=(1, 2)).all()


def test_rgb_take_and_settings_from_synth(tmp_path):
    from coordinator.synthesis.synth import SynthSettings

    s = ForeignSettings.from_synth(SynthSettings(variant="pen", kind="rgb", transitions=6, frames_per_transition=3,
                                                 num_cameras=2, image_size=40, seed=2), contour_noise=0.0)
    assert s.held_object == "pen" and s.name == "foreign" and s.num_cameras == 2
    synthesize_foreign(tmp_path / "rgb", s, progress=False)
    seq = Sequence.open(tmp_path / "rgb")
    from common.segmentation import read_mask

    frame = seq.read_frame("cam_1", 4)
    mask = read_mask(seq, "cam_1", 4)
    assert frame.shape == (40, 40, 3) and frame.dtype == np.uint8 and mask.any()
    # skin is redder than blue inside the mask (BGR), the backgrounds are not
    inside, outside = frame[mask].astype(float), frame[~mask].astype(float)
    assert np.mean(inside[:, 2] - inside[:, 0]) > 40 > np.mean(outside[:, 2] - outside[:, 0])


@pytest.mark.parametrize("field, value", [("held_object", "cup"), ("contour_noise", -1.0), ("scale", 0.1),
                                          ("girth", float("nan")), ("forearm_length", -2.0), ("lens_k1", 3.0),
                                          ("finger_flatness", -0.5),
                                          ("kind", "depth"), ("transitions", 5)])
def test_bad_settings_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ForeignSettings(**{field: value})


def test_nothing_half_written(foreign_seq, tmp_path, monkeypatch):
    out, s, _ = foreign_seq
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(FileExistsError):
        synthesize_foreign(out, s, progress=False)
    assert sorted(p.name for p in out.iterdir()) == before

    def fail(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(F, "foreign_keypoint_labels", fail)
    target = tmp_path / "take"
    with pytest.raises(RuntimeError, match="disk full"):
        synthesize_foreign(target, ForeignSettings(transitions=6, frames_per_transition=3, num_cameras=1,
                                                   image_size=32), progress=False)
    assert not target.exists() and not list(tmp_path.glob(".*partial"))
