"""Forward kinematics and projection inside a Warp launch: a batch's records.

Ports ``common.hand.forward_kinematics`` and ``common.primitives.project_skeleton``
to ``@wp.func``s with the same conventions (Euler R = Rz Ry Rx in degrees; digit
chains ``R_hand R_rest Rot(abd) Rot(flex_0)``, then ``Rot(flex_1)``,
``Rot(flex_2)``; the palm fold turns the middle, ring and little digits about
``fold_axis`` through the thumb base; OpenCV projection with 5-coefficient
distortion; radius = r * focal / depth at the primitive centre, depths clamped
to ``MIN_DEPTH``).  Geometry is float64, as in numpy, and only the finished
pixel primitives are rounded to float32, so a kernel sees the same float32
primitives ``pose_primitives`` hands to the reference renderer.

``records_kernel`` writes them, once a (candidate, camera), into the batch's
records (``sdf.CompactPrims``) that the chamfer kernels read;
``prims_kernel`` returns them as ``common.primitives`` arrays (tests, overlays).
"""
from __future__ import annotations

import math

import numpy as np
import warp as wp

from common.camera import Camera
from common.hand import MITRE_FLOOR, HandShape, _rodrigues
from common.primitives import MIN_DEPTH

from .sdf import RECORDS, CompactPrims, HandPrims, vec8f, write_records

# forward-only kernels: no adjoint code to generate and compile; loops of at
# most 4 iterations unrolled, as in the chamfer kernels (the records' code stays small)
wp.set_module_options({"enable_backward": False, "max_unroll": 4})

DEG_TO_RAD = wp.constant(wp.float64(math.pi / 180.0))
DEPTH_FLOOR = wp.constant(wp.float64(MIN_DEPTH))
MITRE = wp.constant(wp.float64(MITRE_FLOOR))
vec5d = wp.types.vector(length=5, dtype=wp.float64)


@wp.struct
class HandModel:
    """A ``HandShape`` with the rest rotations already turned into matrices."""

    rest: wp.array(dtype=wp.mat33d)  # (5,) hand -> digit frame
    axes: wp.array2d(dtype=wp.vec3d)  # (5, 4): flex0, flex1, flex2, abd
    bases: wp.array(dtype=wp.vec3d)  # (5,)
    lengths: wp.array2d(dtype=wp.float64)  # (5, 3) capsule lengths: the distal ones less tip_inset
    wrist: wp.array(dtype=wp.vec3d)  # (2,) radial, ulnar
    radii: wp.array(dtype=wp.float64)  # (15,) digit-major
    palm_radius: wp.float64
    palm_inset: wp.float64  # the palm quad's edges inside its keypoints (common.hand.inset_quad)
    knuckle_inset: wp.float64
    triangle_radius: wp.float64
    palm_offset: wp.float64  # both palm polygons along the quad's normal (common.hand.HandShape)
    fold_axis: wp.vec3d


@wp.struct
class CameraRig:
    R_cam_from_world: wp.array(dtype=wp.mat33d)
    t: wp.array(dtype=wp.vec3d)
    K: wp.array(dtype=wp.mat33d)
    distortions: wp.array(dtype=vec5d)  # k1, k2, p1, p2, k3
    focal: wp.array(dtype=wp.float64)  # mean focal length, scales radii


def hand_model(shape: HandShape, device) -> HandModel:
    """Upload ``shape`` to ``device``; built once, read by every launch."""
    m = HandModel()
    rest = np.stack([_rodrigues(np.radians(shape.rest_rotation[d])) for d in range(5)])
    m.rest = wp.array(rest, dtype=wp.mat33d, device=device)
    m.axes = wp.array(shape.axes, dtype=wp.vec3d, device=device)
    m.bases = wp.array(shape.bases, dtype=wp.vec3d, device=device)
    # the chain ends with the distal capsules, so the kernels' distal lengths are
    # the capsules' (the tip keypoints, tip_inset farther, are not rendered)
    capsule_lengths = shape.lengths.copy()
    capsule_lengths[:, 2] -= shape.tip_inset
    m.lengths = wp.array(capsule_lengths, dtype=wp.float64, device=device)
    m.wrist = wp.array(shape.wrist, dtype=wp.vec3d, device=device)
    m.radii = wp.array(shape.radii.reshape(15), dtype=wp.float64, device=device)
    m.palm_radius = wp.float64(shape.palm_radius)
    m.palm_inset = wp.float64(shape.palm_inset)
    m.knuckle_inset = wp.float64(shape.knuckle_inset)
    m.triangle_radius = wp.float64(shape.triangle_radius)
    m.palm_offset = wp.float64(shape.palm_offset)
    m.fold_axis = wp.vec3d(*shape.fold_axis.tolist())
    return m


def camera_rig(cameras: list[Camera], device) -> CameraRig:
    """Upload the cameras' intrinsics, extrinsics and distortion to ``device``."""
    rig = CameraRig()
    rig.R_cam_from_world = wp.array(np.stack([c.R_cam_from_world for c in cameras]), dtype=wp.mat33d, device=device)
    rig.t = wp.array(np.stack([c.translation for c in cameras]), dtype=wp.vec3d, device=device)
    rig.K = wp.array(np.stack([c.matrix for c in cameras]), dtype=wp.mat33d, device=device)
    rig.distortions = wp.array(np.stack([c.distortions for c in cameras]), dtype=vec5d, device=device)
    rig.focal = wp.array(np.array([c.focal for c in cameras]), dtype=wp.float64, device=device)
    return rig


@wp.func
def axis_angle(axis: wp.vec3d, angle_deg: wp.float64) -> wp.mat33d:
    """Rodrigues: I + sin(a) [k]x + (1 - cos(a)) [k]x^2 about a unit axis."""
    a = angle_deg * DEG_TO_RAD
    s = wp.sin(a)
    co = wp.cos(a)
    zero = wp.float64(0.0)
    k = wp.mat33d(zero, -axis[2], axis[1], axis[2], zero, -axis[0], -axis[1], axis[0], zero)
    return wp.identity(n=3, dtype=wp.float64) + s * k + (wp.float64(1.0) - co) * (k @ k)


@wp.func
def euler_matrix(rx_deg: wp.float64, ry_deg: wp.float64, rz_deg: wp.float64) -> wp.mat33d:
    """R_world_from_hand = Rz Ry Rx."""
    cx = wp.cos(rx_deg * DEG_TO_RAD)
    sx = wp.sin(rx_deg * DEG_TO_RAD)
    cy = wp.cos(ry_deg * DEG_TO_RAD)
    sy = wp.sin(ry_deg * DEG_TO_RAD)
    cz = wp.cos(rz_deg * DEG_TO_RAD)
    sz = wp.sin(rz_deg * DEG_TO_RAD)
    return wp.mat33d(
        cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
        sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
        -sy, cy * sx, cy * cx,
    )


@wp.func
def to_camera(rig: CameraRig, c: int, R_hand: wp.mat33d, pos: wp.vec3d, x_hand: wp.vec3d) -> wp.vec3d:
    """Camera coordinates of a hand-frame point, depth clamped to MIN_DEPTH."""
    x_world = R_hand @ x_hand + pos
    x_cam = rig.R_cam_from_world[c] @ x_world + rig.t[c]
    return wp.vec3d(x_cam[0], x_cam[1], wp.max(x_cam[2], DEPTH_FLOOR))


@wp.func
def project_camera(rig: CameraRig, c: int, x_cam: wp.vec3d) -> wp.vec2:
    """Pixel of a camera-frame point (as ``Camera.project_camera``); zero
    coefficients leave x and y unchanged, so distortion is applied always."""
    x = x_cam[0] / x_cam[2]
    y = x_cam[1] / x_cam[2]
    d = rig.distortions[c]
    r2 = x * x + y * y
    radial = wp.float64(1.0) + d[0] * r2 + d[1] * r2 * r2 + d[4] * r2 * r2 * r2
    two = wp.float64(2.0)
    xd = x * radial + two * d[2] * x * y + d[3] * (r2 + two * x * x)
    yd = y * radial + d[2] * (r2 + two * y * y) + two * d[3] * x * y
    K = rig.K[c]
    return wp.vec2(wp.float32(K[0, 0] * xd + K[0, 1] * yd + K[0, 2]), wp.float32(K[1, 1] * yd + K[1, 2]))


@wp.func
def digit_frame(poses: wp.array2d(dtype=wp.float64), p: int, hand: HandModel, d: int, fold: wp.mat33d) -> wp.mat33d:
    """Digit d's frame at its base: R_rest Rot(abd) Rot(flex_0), turned by the
    palm fold (``fold``: Rot(fold_axis, pose[20])) for d >= 2."""
    R = hand.rest[d]
    if d >= 2:
        R = fold @ R
    return R @ axis_angle(hand.axes[d, 3], poses[p, 4 * d + 3]) @ axis_angle(hand.axes[d, 0], poses[p, 4 * d])


@wp.func
def digit_base(hand: HandModel, d: int, fold: wp.mat33d) -> wp.vec3d:
    """Digit d's base in the hand frame, turned by the palm fold about the thumb's base for d >= 2."""
    base = hand.bases[d]
    if d >= 2:
        base = fold @ (base - hand.bases[0]) + hand.bases[0]
    return base


@wp.func
def segment_end(hand: HandModel, d: int, s: int, R: wp.mat33d, joint: wp.vec3d) -> wp.vec3d:
    """The end of digit d's segment s from its start ``joint`` in frame ``R`` (after its flexion)."""
    y_axis = wp.vec3d(wp.float64(0.0), wp.float64(1.0), wp.float64(0.0))
    return joint + (R @ y_axis) * hand.lengths[d, s]


@wp.func
def inset_corner(before: wp.vec3d, corner: wp.vec3d, after: wp.vec3d, normal: wp.vec3d,
                 inset_a: wp.float64, inset_b: wp.float64) -> wp.vec3d:
    """``common.hand.inset_quad`` for one corner between its neighbours: the
    edge from ``before`` moved ``inset_a`` inwards, the edge to ``after`` ``inset_b``."""
    n_a = wp.normalize(wp.cross(normal, corner - before))
    n_b = wp.normalize(wp.cross(normal, after - corner))
    c = wp.dot(n_a, n_b)
    det = wp.max(wp.float64(1.0) - c * c, MITRE)
    return corner + (n_a * (inset_a - c * inset_b) + n_b * (inset_b - c * inset_a)) / det


@wp.func
def with_palm(h: HandPrims, rig: CameraRig, c: int, R_hand: wp.mat33d, pos: wp.vec3d, hand: HandModel,
              focal: wp.float64, kp1: wp.vec3d, kp4: wp.vec3d, kp16: wp.vec3d) -> HandPrims:
    """``h`` with the palm polygons (2.4.1) in camera c: wrist points to index
    and little MCPs (kp4, kp16), its edges inset inside them (the knuckle line
    by ``knuckle_inset``, the others by ``palm_inset``); index MCP, thumb MCP
    (kp1), radial wrist point (repeated: a triangle), rounded by ``triangle_radius``;
    both ``palm_offset`` along the quad's normal."""
    q0 = hand.wrist[0]
    q1 = kp4
    q2 = kp16
    q3 = hand.wrist[1]
    side = hand.palm_inset
    knuckles = hand.knuckle_inset
    shift = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    if side > wp.float64(0.0) or knuckles > wp.float64(0.0) or hand.palm_offset != wp.float64(0.0):
        normal = wp.normalize(wp.cross(kp16 - hand.wrist[0], hand.wrist[1] - kp4))
        shift = normal * hand.palm_offset
        w0 = hand.wrist[0] + shift
        w1 = hand.wrist[1] + shift
        m4 = kp4 + shift
        m16 = kp16 + shift
        q0 = inset_corner(w1, w0, m4, normal, side, side)
        q1 = inset_corner(w0, m4, m16, normal, side, knuckles)
        q2 = inset_corner(m4, m16, w1, normal, knuckles, side)
        q3 = inset_corner(m16, w1, w0, normal, side, side)
    for k in range(2):
        depth_sum = wp.float64(0.0)
        for j in range(4):
            v = hand.wrist[0]
            if k == 0:
                v = q0
                if j == 1:
                    v = q1
                elif j == 2:
                    v = q2
                elif j == 3:
                    v = q3
            else:
                if j == 0:
                    v = kp4
                elif j == 1:
                    v = kp1
                v = v + shift
            v_cam = to_camera(rig, c, R_hand, pos, v)
            v_px = project_camera(rig, c, v_cam)
            h.px[4 * k + j] = v_px[0]
            h.py[4 * k + j] = v_px[1]
            depth_sum += v_cam[2]
        radius = hand.palm_radius
        if k == 1:
            radius = hand.triangle_radius
        h.pr[k] = wp.float32(radius * focal / (depth_sum / wp.float64(4.0)))
    return h


@wp.func
def pose_prims(
    poses: wp.array2d(dtype=wp.float64), p: int, hand: HandModel, rig: CameraRig, c: int
) -> HandPrims:
    """The pixel primitives of pose p in camera c (``pose_primitives(poses)[p, c]``),
    each joint projected where the chain reaches it."""
    R_hand = euler_matrix(poses[p, 21], poses[p, 22], poses[p, 23])
    pos = wp.vec3d(poses[p, 24], poses[p, 25], poses[p, 26])
    fold = axis_angle(hand.fold_axis, poses[p, 20])
    focal = rig.focal[c]
    h = HandPrims()
    # palm keypoints (hand frame): thumb MCP, index MCP, little MCP
    kp1 = wp.vec3d()
    kp4 = wp.vec3d()
    kp16 = wp.vec3d()
    for d in range(5):
        R = digit_frame(poses, p, hand, d, fold)
        joint = digit_base(hand, d, fold)
        if d == 1:
            kp4 = joint
        if d == 4:
            kp16 = joint
        for s in range(3):
            if s > 0:
                R = R @ axis_angle(hand.axes[d, s], poses[p, 4 * d + s])
            nxt = segment_end(hand, d, s, R, joint)
            if d == 0 and s == 0:
                kp1 = nxt
            i = 3 * d + s
            # inline: through a helper taking and returning the struct, its
            # copies took 21 more registers and spilled (ptxas, sm_90)
            a_cam = to_camera(rig, c, R_hand, pos, joint)
            b_cam = to_camera(rig, c, R_hand, pos, nxt)
            a_px = project_camera(rig, c, a_cam)
            b_px = project_camera(rig, c, b_cam)
            depth = (a_cam[2] + b_cam[2]) / wp.float64(2.0)
            h.ax[i] = a_px[0]
            h.ay[i] = a_px[1]
            h.bx[i] = b_px[0]
            h.by[i] = b_px[1]
            h.r[i] = wp.float32(hand.radii[i] * focal / depth)
            joint = nxt
    return with_palm(h, rig, c, R_hand, pos, hand, focal, kp1, kp4, kp16)



@wp.kernel
def records_kernel(poses: wp.array2d(dtype=wp.float64), hand: HandModel, rig: CameraRig, prims: CompactPrims):
    """The records of every (candidate, camera) of a batch, a thread each."""
    p, c = wp.tid()
    write_records(prims.recs, (p * prims.num_cameras + c) * RECORDS, pose_prims(poses, p, hand, rig, c))


# a module of its own (Warp's default unroll, as before the records had their
# kernel): only tests and overlays call it, so a tracker never compiles it
@wp.kernel(module="unique", module_options={"enable_backward": False})
def prims_kernel(
    poses: wp.array2d(dtype=wp.float64),
    hand: HandModel,
    rig: CameraRig,
    caps: wp.array4d(dtype=wp.float32),
    polys: wp.array4d(dtype=wp.float32),
    poly_r: wp.array3d(dtype=wp.float32),
):
    """The primitives of every (candidate, camera) in ``common.primitives``' arrays."""
    p, c = wp.tid()
    h = pose_prims(poses, p, hand, rig, c)
    for i in range(15):
        caps[p, c, i, 0] = h.ax[i]
        caps[p, c, i, 1] = h.ay[i]
        caps[p, c, i, 2] = h.bx[i]
        caps[p, c, i, 3] = h.by[i]
        caps[p, c, i, 4] = h.r[i]
    for j in range(8):
        polys[p, c, j, 0] = h.px[j]
        polys[p, c, j, 1] = h.py[j]
    poly_r[p, c, 0] = h.pr[0]
    poly_r[p, c, 1] = h.pr[1]


def record_buffers(num_poses: int, num_cameras: int, device, scratch_words: int, row_words: int = 0,
                   forearm: bool = False) -> CompactPrims:
    """The records of a batch and ``scratch_words`` zeroed words a (candidate,
    camera) for the bitmask bands of the rendered half (``raster``); with
    ``forearm``, a forearm record a (candidate, camera), filled by the caller."""
    prims = CompactPrims()
    prims.recs = wp.zeros(num_poses * num_cameras * int(RECORDS), dtype=vec8f, device=device)
    prims.num_cameras = num_cameras
    prims.num_caps = 15
    prims.num_polys = 2
    prims.scratch = wp.zeros(max(num_poses * num_cameras * scratch_words, 1), dtype=wp.uint32, device=device)
    prims.scratch_words = scratch_words
    prims.row_words = row_words
    prims.forearm = wp.zeros(num_poses * num_cameras if forearm else 1, dtype=vec8f, device=device)
    prims.forearm_on = int(forearm)
    return prims
