"""A second synthetic renderer whose hand is not phalanx's model.

Takes drawn by ``synth.synthesize`` score the tracker on the very capsules it
fits.  This module draws the same motions (``synth.make_truth``: the 27 pose
values and their gesture labels) with a hand of its own, so that a tracker
tested on its takes meets the kinds of mismatch a real hand brings:

- **Kinematics.**  The 27 values drive a chain that is not phalanx's: each
  finger's DIP follows its PIP (``DIP_COUPLING`` times the PIP flexion; the
  pose's DIP value is ignored, as in a real hand whose DIP cannot move
  alone); the finger MCPs sit on a transverse metacarpal arch that deepens
  with the palm fold and with the fingers' MCP flexion, and each finger's
  abduction axis follows the arch's normal; flexion axes are oblique, so
  flexed fingers converge; the thumb's CMC has axes, a rest direction and an
  opposition roll of its own.  Segment lengths, joint centres and wrist
  points are this module's constants (adult hand anthropometry, joint centre
  to joint centre), not Buchholz's ratios.
- **Surface.**  A triangle mesh built per frame: every digit a generalised
  cylinder of elliptical cross-sections (flatter dorsopalmar than across,
  the palmar pad fuller than the dorsum, narrower mid-shaft than at the
  joints, closed by a fingertip dome beyond the tip keypoint), dorsal skin
  bulging at flexed joints (the knuckles of a fist), a lofted palm of real
  thickness with thenar and hypothenar bulges whose distal edge follows the
  knuckle arc, membranes between the proximal phalanges and in the first
  web space, and a forearm stub that widens away from the wrist and ends at
  an oblique sleeve edge.  Optionally a held object (a ball in the palm or a
  pen between index and middle finger) hides the hand where it is nearer.
- **Images.**  Every vertex is projected with the camera's full model
  (``Camera.project``: perspective and distortion); triangles are filled
  with a pixel-centre rule (a pixel is inside when its centre is inside a
  projected triangle, as a ray through it would hit the triangle) and a
  z-buffer decides between hand and object; the silhouette's contour is then
  displaced by a smooth random field of ``contour_noise`` pixels, as a real
  segmentation's boundary wanders.
- **Labels.**  2D keypoints are weighted 1 where the ray from the camera to
  the keypoint meets no other part of this surface first, 0.1 where it does
  (``synth.keypoint_labels``'s weights), with the same label noise.

``truth.npz`` holds the driving 27 values as ``poses`` (they are the
driver's, not a phalanx pose of this hand: phalanx's forward kinematics of
them does not give these keypoints) and this hand's keypoints as
``keypoints3d``.  No ``hand.toml`` is written: the hand has no phalanx shape,
the pipeline calibrates one.  ``ForeignHand.dimensions`` gives the true
widths and thicknesses for tests of a calibrated shape.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.camera import Camera, save_calibration
from common.hand import axis_angle_matrices, euler_to_matrices
from common.pose import check_poses
from common.rig import default_rig

from coordinator.progress import progress as progress_of
from coordinator.synthesis.synth import (AMBIENT, OCCLUDED_WEIGHT, PEN_BGR, SENSOR_NOISE, SKIN_BGR, VISIBLE_WEIGHT,
                                         SynthSettings, add_faults, camera_looks, make_truth, relit)

# --- anatomy -------------------------------------------------------------------
# Hand frame as phalanx's (x radial for a right hand, y towards the fingers, z
# palmar; origin near the middle of the wrist points), units cm.  Values are
# rounded adult male anthropometry of a sturdy hand: length about 19.5 cm from
# the wrist crease to the middle fingertip, breadth at the metacarpals about
# 7.7 cm, palm about 2.9 cm thick, index finger about 2.2 cm broad at its PIP.

DIGITS = ("thumb", "index", "middle", "ring", "little")
DIP_COUPLING = 2.0 / 3.0  # DIP flexion = DIP_COUPLING x PIP flexion (fingers)

# joint centre to joint centre, the distal one to the tip keypoint (the end of
# the distal phalanx's axis; the skin closes TIP_CAP beyond it)
SEGMENT_LENGTHS = np.array([
    [4.40, 3.15, 2.70],  # thumb: metacarpal (CMC-MCP), proximal, distal
    [4.60, 2.65, 1.95],
    [5.00, 3.05, 2.10],
    [4.70, 2.95, 2.05],
    [3.75, 2.15, 1.85],
])
TIP_CAP = np.array([0.50, 0.45, 0.45, 0.45, 0.40])

# full breadth (across) and thickness (dorsopalmar) at the base joint, the two
# joints and the tip keypoint of each digit; the thumb's base is its CMC, where
# the thenar muscles make its metacarpal a thick tube
BREADTH = np.array([
    [3.40, 2.35, 2.25, 2.00],
    [2.30, 2.15, 1.88, 1.70],
    [2.35, 2.20, 1.92, 1.75],
    [2.20, 2.05, 1.80, 1.62],
    [1.95, 1.80, 1.60, 1.45],
])
THICKNESS = np.array([
    [2.80, 1.95, 1.70, 1.40],
    [2.00, 1.80, 1.50, 1.30],
    [2.05, 1.85, 1.55, 1.35],
    [1.90, 1.72, 1.45, 1.25],
    [1.65, 1.52, 1.30, 1.12],
])
PALMAR_SHARE = 0.53  # share of a finger's thickness on the palmar side of its axis
SHAFT_NARROWING = 0.07  # mid-shaft breadth and thickness this much under the joints'
KNUCKLE_BULGE = 0.22  # dorsal thickness gain at a joint flexed 180 degrees (x sin(angle / 2))
JOINT_WIDENING = 0.06
PALMAR_CREASE = 0.12  # palmar thickness loss at a flexed joint

FINGER_MCP = np.array([  # index, middle, ring, little; before the arch
    [2.85, 8.90, 0.15],
    [0.95, 9.10, 0.15],
    [-0.95, 8.60, 0.15],
    [-2.75, 7.80, 0.15],
])
THUMB_CMC = np.array([2.30, 1.90, 1.50])
WRIST = np.array([[2.75, -0.10, 0.20], [-2.70, 0.25, -0.25]])  # radial, ulnar styloid
FINGER_REST_ABDUCTION = np.array([-4.0, 0.0, 5.0, 10.0])  # degrees, + ulnar
FLEX_OBLIQUITY = np.array([-2.0, 2.0, 5.0, 8.0])  # degrees the flexion axis turns about the palm normal
ARCH_HALF_SPAN = 3.9  # arch depth A at x = +-ARCH_HALF_SPAN
ARCH_REST, ARCH_PER_FOLD, ARCH_PER_FLEX, ARCH_MAX = 0.35, 0.045, 0.004, 2.0  # cm, cm/deg, cm/deg, cm
THUMB_REST = (-52.0, 20.0)  # degrees about z then x: the metacarpal's rest direction
THUMB_CMC_FLEX_AXIS = np.array([0.35, 0.0, 1.0])
THUMB_CMC_ABD_AXIS = np.array([1.0, 0.0, -0.2])
THUMB_FLEX_AXIS = np.array([0.45, 0.0, 1.0])  # MCP and IP
THUMB_OPPOSITION = 0.35  # degrees of roll about the metacarpal per degree of CMC flexion

# palm loft: stations from the wrist crease (t = 0) to the knuckle line (t = 1)
PALM_T = np.array([0.0, 0.3, 0.6, 1.0])
PALM_HALF_BREADTH = np.array([2.95, 3.55, 3.85, 3.85])
PALM_CENTRE_X = np.array([0.05, 0.10, 0.12, 0.12])
PALM_HALF_THICKNESS = np.array([1.75, 1.55, 1.42, 1.30])
PALM_CENTRE_Z = np.array([0.05, 0.20, 0.30, 0.30])
PALM_WRIST_Y = -0.30
PALM_KNUCKLE_OVERHANG = 0.35  # the palm's distal edge beyond the MCP centres
PALM_EXPONENT = 2.6  # superellipse: a boxier section than an ellipse
THENAR = (0.90, 0.40, 2.20, 1.40, 0.35, 0.28)  # palmar and radial height, x, x spread, t, t spread
HYPOTHENAR = (0.50, -2.70, 1.10, 0.40, 0.32)  # palmar height, x, x spread, t, t spread

# forearm stub: along FOREARM_AXIS from FOREARM_ORIGIN (the wrist slightly
# extended and ulnar-deviated), its sleeve edge oblique by FOREARM_SLANT
FOREARM_ORIGIN = np.array([0.0, 0.40, 0.10])
FOREARM_AXIS = np.array([0.10, -1.0, 0.21])
FOREARM_HALF_BREADTH = (2.70, 2.90, 3.30)  # inside the palm, at the wrist, at the sleeve
FOREARM_HALF_THICKNESS = (1.60, 1.70, 2.00)
FOREARM_SLANT = 0.70
FOREARM_EXPONENT = 2.2

WEB_REACH = 0.38  # the webs' free edge, as a share of the proximal phalanx
WEB_SAG = 0.45

RING_VERTICES = 12
PALM_RING_VERTICES = 24
FOREARM_RING_VERTICES = 16

OBJECTS = ("none", "ball", "pen")
BALL_RADIUS = 2.4
PEN_RADIUS, PEN_HALF_LENGTH = 0.40, 7.0

# mesh part ids: palm, forearm, webs, then digit segments (3 + 3 d + s), then the object
PART_PALM, PART_FOREARM, PART_WEB, PART_OBJECT = 0, 1, 2, 18
MIN_DEPTH = 1e-3


def segment_part(digit: int, segment: int) -> int:
    return 3 + 3 * digit + segment


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rot(axis, deg) -> np.ndarray:
    return axis_angle_matrices(np.asarray(axis, dtype=np.float64), np.atleast_1d(np.asarray(deg, dtype=np.float64)))


@dataclass(frozen=True)
class ForeignHand:
    """One foreign hand: this module's anatomy scaled by ``scale`` (every
    length) and ``girth`` (every cross-section: digits, palm breadth and
    thickness, forearm), with a forearm stub ``forearm_length`` cm long
    (0: none).  ``finger_flatness`` scales how much thinner than broad each
    digit is (1: this module's tables, fingers 15-20% broader than thick; 0:
    round, as thick as broad)."""

    scale: float = 1.0
    girth: float = 1.0
    forearm_length: float = 5.0
    finger_flatness: float = 1.0

    def __post_init__(self) -> None:
        for name in ("scale", "girth"):
            v = getattr(self, name)
            if not np.isfinite(v) or not 0.5 <= v <= 2.0:
                raise ValueError(f"{name}: expected a factor in [0.5, 2], got {v!r}")
        if not np.isfinite(self.forearm_length) or not 0.0 <= self.forearm_length <= 30.0:
            raise ValueError(f"forearm_length: expected 0 to 30 cm, got {self.forearm_length!r}")
        if not np.isfinite(self.finger_flatness) or not 0.0 <= self.finger_flatness <= 2.0:
            raise ValueError(f"finger_flatness: expected 0 to 2, got {self.finger_flatness!r}")

    @property
    def lengths(self) -> np.ndarray:
        return SEGMENT_LENGTHS * self.scale

    def station_dims(self) -> tuple[np.ndarray, np.ndarray]:
        """Full breadth and thickness (5, 4) at each digit's base, joints and tip."""
        k = self.scale * self.girth
        return BREADTH * k, (BREADTH - self.finger_flatness * (BREADTH - THICKNESS)) * k

    def dimensions(self) -> "ForeignDimensions":
        """The surface's true sizes at rest (no joint bulges)."""
        breadth, thick = self.station_dims()
        u = np.linspace(0.0, 1.0, 201)
        narrowing = 1.0 - SHAFT_NARROWING * np.sin(np.pi * u)
        seg_b = np.zeros((5, 3))
        seg_t = np.zeros((5, 3))
        seg_r = np.zeros((5, 3))
        phi = np.linspace(0.0, 2 * np.pi, 721)
        for d in range(5):
            for s in range(3):
                b = ((1 - u) * breadth[d, s] + u * breadth[d, s + 1]) * narrowing
                t = ((1 - u) * thick[d, s] + u * thick[d, s + 1]) * narrowing
                seg_b[d, s] = b.mean()
                seg_t[d, s] = t.mean()
                # mean caliper half-width (Cauchy: perimeter / 2 pi) of the section,
                # the radius a circular section would need to look as wide on average
                per = []
                for bb, tt in zip(b[::20], t[::20]):
                    x = 0.5 * bb * np.cos(phi)
                    z = np.where(np.sin(phi) > 0, PALMAR_SHARE, 1 - PALMAR_SHARE) * tt * np.sin(phi)
                    per.append(np.hypot(np.diff(x), np.diff(z)).sum())
                seg_r[d, s] = float(np.mean(per)) / (2 * np.pi)
        g, sc = self.girth * self.scale, self.scale
        knuckle_y = FINGER_MCP[:, 1] * sc + PALM_KNUCKLE_OVERHANG * sc
        return ForeignDimensions(
            lengths=self.lengths.copy(), segment_breadth=seg_b, segment_thickness=seg_t, segment_radius=seg_r,
            palm_breadth=float(2 * PALM_HALF_BREADTH[-1] * g),
            palm_thickness=float(2 * np.interp(0.5, PALM_T, PALM_HALF_THICKNESS) * g),
            palm_length=float(knuckle_y.mean() - PALM_WRIST_Y * sc),
            wrist_breadth=float(2 * FOREARM_HALF_BREADTH[1] * g),
            wrist_thickness=float(2 * FOREARM_HALF_THICKNESS[1] * g),
            knuckle_span=float(np.linalg.norm(FINGER_MCP[0] - FINGER_MCP[3]) * sc),
            forearm_length=float(self.forearm_length))


@dataclass(frozen=True)
class ForeignDimensions:
    """True sizes of a foreign hand, cm.  Per digit (thumb..little) and segment
    (proximal..distal; the thumb's first is its metacarpal): length, mean full
    breadth, mean full thickness and mean caliper half-width (the radius of
    the circular section that is as wide on average over the views around
    the segment: what a capsule's radius fitted to silhouettes should find).
    Palm breadth at the knuckles, thickness mid-palm (without the thenar
    bulge), length from the wrist crease to the knuckle line; the knuckle
    span is the distance between the index and little MCP centres at rest
    (a palm polygon through them, rounded by r, looks knuckle_span + 2 r
    broad)."""

    lengths: np.ndarray
    segment_breadth: np.ndarray
    segment_thickness: np.ndarray
    segment_radius: np.ndarray
    palm_breadth: float
    palm_thickness: float
    palm_length: float
    wrist_breadth: float
    wrist_thickness: float
    knuckle_span: float
    forearm_length: float

    def to_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(self).items()}


# --- kinematics ------------------------------------------------------------------

@dataclass
class ForeignSkeleton:
    """Per-pose joints and frames in the hand frame, and the pose's world transform."""

    keypoints_local: np.ndarray  # (N, 22, 3), phalanx's keypoint order
    seg_frames: np.ndarray  # (N, 5, 3, 3, 3): digit, segment, rotation (columns across, along, palmar)
    joint_frames: np.ndarray  # (N, 5, 3, 3, 3): the bisecting frame at each segment's proximal joint
    joint_flex: np.ndarray  # (N, 5, 3) degrees at each segment's proximal joint
    arch: np.ndarray  # (N,) arch depth, cm
    R_hand: np.ndarray  # (N, 3, 3)
    position: np.ndarray  # (N, 3)

    def to_world(self, x: np.ndarray) -> np.ndarray:
        """Hand-frame points (N, ..., 3) to world."""
        n = x.shape[0]
        flat = x.reshape(n, -1, 3)
        w = np.einsum("nij,nkj->nki", self.R_hand, flat) + self.position[:, None, :]
        return w.reshape(x.shape)

    @property
    def keypoints(self) -> np.ndarray:
        return self.to_world(self.keypoints_local)


def arch_depth(poses: np.ndarray) -> np.ndarray:
    """Depth (N,) of the metacarpal arch: the index and little MCPs this much
    palmar of the middle's at x = +-ARCH_HALF_SPAN; it deepens as the palm
    folds and the fingers flex at their MCPs."""
    mcp_flex = poses[:, [4, 8, 12, 16]].mean(axis=1)
    return np.clip(ARCH_REST + ARCH_PER_FOLD * poses[:, 20] + ARCH_PER_FLEX * mcp_flex, 0.0, ARCH_MAX)


def foreign_skeleton(poses: np.ndarray, hand: ForeignHand) -> ForeignSkeleton:
    """This hand's joints for driving poses (N, 27) or (27,)."""
    p = np.atleast_2d(check_poses(poses)).astype(np.float64)
    n = len(p)
    sc = hand.scale
    L = hand.lengths
    kp = np.zeros((n, 22, 3))
    seg_frames = np.zeros((n, 5, 3, 3, 3))
    joint_frames = np.zeros((n, 5, 3, 3, 3))
    joint_flex = np.zeros((n, 5, 3))
    y = np.array([0.0, 1.0, 0.0])
    A = arch_depth(p) * sc
    h = ARCH_HALF_SPAN * sc
    # thumb
    q = p[:, 0:4]
    R_rest = _rot([0, 0, 1], [THUMB_REST[0]])[0] @ _rot([1, 0, 0], [THUMB_REST[1]])[0]
    R_abd = R_rest @ _rot(THUMB_CMC_ABD_AXIS, q[:, 3])
    R1 = R_abd @ _rot(THUMB_CMC_FLEX_AXIS, q[:, 0]) @ _rot(y, THUMB_OPPOSITION * q[:, 0])
    R2 = R1 @ _rot(THUMB_FLEX_AXIS, q[:, 1])
    R3 = R2 @ _rot(THUMB_FLEX_AXIS, q[:, 2])
    joint_frames[:, 0, 0] = R_abd @ _rot(THUMB_CMC_FLEX_AXIS, 0.5 * q[:, 0])
    joint_frames[:, 0, 1] = R1 @ _rot(THUMB_FLEX_AXIS, 0.5 * q[:, 1])
    joint_frames[:, 0, 2] = R2 @ _rot(THUMB_FLEX_AXIS, 0.5 * q[:, 2])
    joint_flex[:, 0] = q[:, 0:3]
    chain = [np.broadcast_to(THUMB_CMC * sc, (n, 3))]
    for s, R in enumerate((R1, R2, R3)):
        seg_frames[:, 0, s] = R
        chain.append(chain[-1] + (R @ y) * L[0, s])
    kp[:, 0:4] = np.stack(chain, axis=1)
    # fingers
    for i in range(4):
        d = i + 1
        q = p[:, 4 * d:4 * d + 4]
        x_d = FINGER_MCP[i, 0] * sc
        base = np.broadcast_to(FINGER_MCP[i] * sc, (n, 3)).copy()
        base[:, 2] += A * (x_d / h) ** 2
        tilt = -np.degrees(np.arctan(2 * A * x_d / h ** 2))  # the arch's normal at this MCP
        R0 = _rot(y, tilt) @ _rot([0, 0, 1], FINGER_REST_ABDUCTION[i] + q[:, 3])
        b = np.radians(FLEX_OBLIQUITY[i])
        f = np.array([np.cos(b), np.sin(b), 0.0])
        flex = np.stack([q[:, 0], q[:, 1], DIP_COUPLING * q[:, 1]], axis=1)
        R = R0
        chain = [base]
        for s in range(3):
            joint_frames[:, d, s] = R @ _rot(f, 0.5 * flex[:, s])
            R = R @ _rot(f, flex[:, s])
            seg_frames[:, d, s] = R
            chain.append(chain[-1] + (R @ y) * L[d, s])
        joint_flex[:, d] = flex
        kp[:, 4 * d:4 * d + 4] = np.stack(chain, axis=1)
    kp[:, 20:22] = WRIST * sc
    return ForeignSkeleton(kp, seg_frames, joint_frames, joint_flex, A, euler_to_matrices(p[:, 21:24]),
                           p[:, 24:27].copy())


def foreign_keypoints(poses: np.ndarray, hand: ForeignHand | None = None) -> np.ndarray:
    """World keypoints (N, 22, 3) of this hand, phalanx's order and meaning
    (joint centres, fingertips, the two wrist points)."""
    return foreign_skeleton(poses, hand or ForeignHand()).keypoints


# --- surface -----------------------------------------------------------------------

@dataclass
class Mesh:
    """Triangle meshes of N poses sharing one topology."""

    vertices: np.ndarray  # (N, V, 3) world
    faces: np.ndarray  # (F, 3) int
    parts: np.ndarray  # (F,) part id (PART_*, segment_part)

    @property
    def is_object(self) -> np.ndarray:
        return self.parts == PART_OBJECT

    def triangles(self, i: int) -> np.ndarray:
        """(F, 3, 3) world triangles of pose ``i``."""
        return self.vertices[i][self.faces]


class _Builder:
    def __init__(self, n: int) -> None:
        self.n = n
        self.blocks: list[np.ndarray] = []
        self.count = 0
        self.faces: list[np.ndarray] = []
        self.parts: list[np.ndarray] = []

    def add(self, v: np.ndarray) -> np.ndarray:
        """Add vertices (N, k, 3); return their indices (k,)."""
        k = v.shape[1]
        self.blocks.append(v)
        idx = np.arange(self.count, self.count + k)
        self.count += k
        return idx

    def tri(self, faces, part) -> None:
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self.faces.append(f)
        self.parts.append(np.broadcast_to(np.asarray(part, dtype=np.int64), (len(f),)))

    def tube(self, rings: np.ndarray, parts, start_apex=None, end_apex=None, end_part=None) -> None:
        """Rings (N, S, K, 3) joined into a tube (quads between rings j and j+1
        take ``parts[j]``), closed by fans to the apexes (N, 3) when given."""
        S, K = rings.shape[1], rings.shape[2]
        idx = self.add(rings.reshape(self.n, S * K, 3)).reshape(S, K)
        k = np.arange(K)
        k1 = (k + 1) % K
        for j in range(S - 1):
            a, b, c, d = idx[j, k], idx[j, k1], idx[j + 1, k1], idx[j + 1, k]
            self.tri(np.stack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]), parts[j])
        if start_apex is not None:
            o = self.add(start_apex[:, None])[0]
            self.tri(np.stack([np.full(K, o), idx[0, k1], idx[0, k]], 1), parts[0])
        if end_apex is not None:
            o = self.add(end_apex[:, None])[0]
            self.tri(np.stack([np.full(K, o), idx[-1, k], idx[-1, k1]], 1),
                     parts[-1] if end_part is None else end_part)

    def mesh(self, to_world) -> Mesh:
        v = np.concatenate(self.blocks, axis=1)
        return Mesh(to_world(v), np.concatenate(self.faces), np.concatenate(self.parts).copy())


def _signed_pow(c: np.ndarray, exponent: float) -> np.ndarray:
    return np.sign(c) * np.abs(c) ** (2.0 / exponent)


def _section(centre, ex, ez, half_breadth, dorsal, palmar, K) -> np.ndarray:
    """Ring points (N, S, K, 3) of elliptical sections: ``half_breadth`` along
    ``ex``, ``palmar`` along +``ez`` and ``dorsal`` along -``ez`` (all (N, S))."""
    phi = 2 * np.pi * np.arange(K) / K
    c, s = np.cos(phi), np.sin(phi)
    hz = np.where(s > 0, palmar[..., None], dorsal[..., None]) * s
    return (centre[:, :, None, :] + half_breadth[..., None, None] * c[:, None] * ex[:, :, None, :]
            + hz[..., None] * ez[:, :, None, :])


def _digit_rings(sk: ForeignSkeleton, hand: ForeignHand, d: int):
    """Ring stations of digit ``d``: centres, frames, half sizes and parts."""
    n = sk.keypoints_local.shape[0]
    breadth, thick = hand.station_dims()
    joints = sk.keypoints_local[:, 4 * d:4 * d + 4]
    L = hand.lengths[d]
    centres, frames, hb, dors, pal, parts = [], [], [], [], [], []

    def station(c, R, b, t, part, bend=None):
        gain = np.zeros(n) if bend is None else np.sin(np.radians(np.clip(bend, 0.0, 180.0)) / 2)
        centres.append(c)
        frames.append(R)
        hb.append(0.5 * b * (1 + JOINT_WIDENING * gain))
        dors.append((1 - PALMAR_SHARE) * t * (1 + KNUCKLE_BULGE * gain))
        pal.append(PALMAR_SHARE * t * (1 - PALMAR_CREASE * gain))
        parts.append(part)

    R_first = sk.seg_frames[:, d, 0]
    along0 = R_first[:, :, 1]
    back = (1.2 if d == 0 else 0.9) * hand.scale
    start_apex = joints[:, 0] - back * along0
    station(joints[:, 0] - 0.45 * back * along0, R_first, 0.9 * breadth[d, 0], 0.9 * thick[d, 0],
            segment_part(d, 0))
    for s in range(3):
        R = sk.seg_frames[:, d, s]
        station(joints[:, s], sk.joint_frames[:, d, s], breadth[d, s], thick[d, s], segment_part(d, s),
                sk.joint_flex[:, d, s])
        for u in (1 / 3, 2 / 3):
            nar = 1 - SHAFT_NARROWING * np.sin(np.pi * u)
            c = joints[:, s] + u * L[s] * R[:, :, 1]
            station(c, R, ((1 - u) * breadth[d, s] + u * breadth[d, s + 1]) * nar,
                    ((1 - u) * thick[d, s] + u * thick[d, s + 1]) * nar, segment_part(d, s))
    R = sk.seg_frames[:, d, 2]
    tip = joints[:, 3]
    cap = TIP_CAP[d] * hand.scale
    station(tip, R, breadth[d, 3], thick[d, 3], segment_part(d, 2))
    for u, k in ((0.5, np.sqrt(0.75)), (0.85, np.sqrt(1 - 0.85 ** 2))):
        station(tip + u * cap * R[:, :, 1], R, k * breadth[d, 3], k * thick[d, 3], segment_part(d, 2))
    end_apex = tip + cap * R[:, :, 1]
    st = lambda a: np.stack(a, axis=1)  # noqa: E731
    return st(centres), st(frames), st(hb), st(dors), st(pal), parts, start_apex, end_apex


def _side_point(sk, hand, d, u, side):
    """A point on the side (+1 radial, -1 ulnar) of digit ``d``'s first segment
    at ``u`` of its length, a little palmar of the widest line (N, 3)."""
    breadth, thick = hand.station_dims()
    R = sk.seg_frames[:, d, 0]
    j = sk.keypoints_local[:, 4 * d]
    half = 0.5 * ((1 - u) * breadth[d, 0] + u * breadth[d, 1]) * 0.95
    t = (1 - u) * thick[d, 0] + u * thick[d, 1]
    return j + u * hand.lengths[d, 0] * R[:, :, 1] + side * half * R[:, :, 0] + 0.15 * t * R[:, :, 2]


def _palm_rings(sk: ForeignSkeleton, hand: ForeignHand) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = sk.keypoints_local.shape[0]
    sc, g = hand.scale, hand.girth
    K = PALM_RING_VERTICES
    ts = np.array([0.0, 0.12, 0.25, 0.4, 0.55, 0.7, 0.85, 1.0])
    phi = 2 * np.pi * np.arange(K) / K
    cx_, sz_ = _signed_pow(np.cos(phi), PALM_EXPONENT), _signed_pow(np.sin(phi), PALM_EXPONENT)
    a = np.interp(ts, PALM_T, PALM_HALF_BREADTH) * sc * g
    cx = np.interp(ts, PALM_T, PALM_CENTRE_X) * sc
    b = np.interp(ts, PALM_T, PALM_HALF_THICKNESS) * sc * g
    cz = np.interp(ts, PALM_T, PALM_CENTRE_Z) * sc
    x = cx[:, None] + a[:, None] * cx_[None, :]  # (S, K)
    z0 = cz[:, None] + b[:, None] * sz_[None, :]
    mcp = sk.keypoints_local[:, [4, 8, 12, 16]]  # (N, 4, 3) index..little
    order = np.argsort(FINGER_MCP[:, 0])
    xs = FINGER_MCP[order, 0] * sc
    y0 = PALM_WRIST_Y * sc
    ring = np.zeros((n, len(ts), K, 3))
    ring[..., 0] = x
    for i in range(n):
        yk = np.interp(x, xs, mcp[i, order, 1]) + PALM_KNUCKLE_OVERHANG * sc
        ring[i, :, :, 1] = y0 + ts[:, None] * (yk - y0)
    h = ARCH_HALF_SPAN * sc
    ring[..., 2] = z0 + (ts[:, None] ** 1.5 * (x / h) ** 2)[None] * sk.arch[:, None, None]
    amp, side, tx, tsx, tt, tst = THENAR
    gt = np.exp(-((x - tx * sc) / (tsx * sc)) ** 2 - ((ts[:, None] - tt) / tst) ** 2)
    palmar = np.clip(sz_, 0, None)[None, :]
    ring[..., 2] += amp * sc * g * gt * palmar
    ring[..., 0] += side * sc * g * gt * np.clip(cx_, 0, None)[None, :]
    hamp, hx, hsx, ht, hst = HYPOTHENAR
    gh = np.exp(-((x - hx * sc) / (hsx * sc)) ** 2 - ((ts[:, None] - ht) / hst) ** 2)
    ring[..., 2] += hamp * sc * g * gh * palmar
    start = np.broadcast_to([cx[0], y0, cz[0]], (n, 3)).copy()
    end = ring[:, -1].mean(axis=1)
    return ring, start, end


def _forearm_rings(hand: ForeignHand, n: int) -> np.ndarray:
    sc, g, Lf = hand.scale, hand.girth, hand.forearm_length
    K = FOREARM_RING_VERTICES
    d = _unit(FOREARM_AXIS)
    ex = _unit(np.array([1.0, 0, 0]) - d[0] * d)
    ez = np.cross(d, ex)
    phi = 2 * np.pi * np.arange(K) / K
    c, s = _signed_pow(np.cos(phi), FOREARM_EXPONENT), _signed_pow(np.sin(phi), FOREARM_EXPONENT)
    stations = [(-1.0 * sc, 0), (0.6 * sc, 1), (0.55 * Lf + 0.3 * sc, None), (Lf, 2)]
    rings = []
    for dist, which in stations:
        if which is None:  # between the wrist and the sleeve
            u = 0.55
            ab = (1 - u) * FOREARM_HALF_BREADTH[1] + u * FOREARM_HALF_BREADTH[2]
            at = (1 - u) * FOREARM_HALF_THICKNESS[1] + u * FOREARM_HALF_THICKNESS[2]
        else:
            ab, at = FOREARM_HALF_BREADTH[which], FOREARM_HALF_THICKNESS[which]
        along = np.full(K, dist)
        if which == 2:
            along = along + FOREARM_SLANT * sc * np.cos(phi)  # the sleeve's oblique edge
        pts = (FOREARM_ORIGIN * sc + along[:, None] * d + ab * sc * g * c[:, None] * ex
               + at * sc * g * s[:, None] * ez)
        rings.append(pts)
    r = np.stack(rings)  # (S, K, 3)
    return np.broadcast_to(r, (n,) + r.shape).copy()


def _object_mesh(b: _Builder, sk: ForeignSkeleton, hand: ForeignHand, kind: str, frame_index: np.ndarray) -> None:
    n = b.n
    sc = hand.scale
    if kind == "ball":
        lat, lon = 9, 16
        th = np.pi * np.arange(1, lat) / lat
        ph = 2 * np.pi * np.arange(lon) / lon
        r = BALL_RADIUS * sc
        centre = np.array([0.3, 5.2, 1.75 + BALL_RADIUS]) * sc
        unit = np.stack([np.sin(th)[:, None] * np.cos(ph), np.cos(th)[:, None] + 0 * ph,
                         np.sin(th)[:, None] * np.sin(ph)], axis=-1)  # (lat-1, lon, 3)
        rings = np.broadcast_to(centre + r * unit, (n,) + unit.shape).copy()
        top = np.broadcast_to(centre + [0, r, 0], (n, 3))
        bottom = np.broadcast_to(centre - [0, r, 0], (n, 3))
        b.tube(rings, [PART_OBJECT] * (lat - 1), top, bottom)
        return
    # a pen held between the index and middle PIPs, turning 4 degrees a frame
    kp = sk.keypoints_local
    grip = 0.5 * (kp[:, 5] + kp[:, 9])
    across = _unit(kp[:, 4] - kp[:, 16])
    along = _unit(kp[:, 8] - 0.5 * (kp[:, 20] + kp[:, 21]))
    theta = np.radians(frame_index * 4.0)
    axis = _unit(np.cos(theta)[:, None] * across + np.sin(theta)[:, None] * along)
    ex = _unit(np.cross(axis, np.array([0.0, 0.0, 1.0])) + 1e-9)
    ez = np.cross(axis, ex)
    K = 12
    phi = 2 * np.pi * np.arange(K) / K
    half = PEN_HALF_LENGTH * sc
    rings = []
    for t in (-half, half):
        rings.append(grip[:, None] + t * axis[:, None] + PEN_RADIUS * sc * (
            np.cos(phi)[None, :, None] * ex[:, None] + np.sin(phi)[None, :, None] * ez[:, None]))
    b.tube(np.stack(rings, axis=1), [PART_OBJECT], grip - half * axis, grip + half * axis)


def foreign_mesh(poses: np.ndarray, hand: ForeignHand | None = None, held_object: str = "none",
                 frame_index: np.ndarray | None = None) -> tuple[Mesh, ForeignSkeleton]:
    """The surface (world) of driving poses (N, 27) and their skeleton.

    ``frame_index`` (N,) turns a held pen (its angle follows the frame)."""
    hand = hand or ForeignHand()
    if held_object not in OBJECTS:
        raise ValueError(f"held_object: expected one of {OBJECTS}, got {held_object!r}")
    sk = foreign_skeleton(poses, hand)
    n = sk.keypoints_local.shape[0]
    b = _Builder(n)
    for d in range(5):
        c, R, hb, dors, pal, parts, a0, a1 = _digit_rings(sk, hand, d)
        rings = _section(c, R[..., :, 0], R[..., :, 2], hb, dors, pal, RING_VERTICES)
        b.tube(rings, parts, a0, a1)
    ring, start, end = _palm_rings(sk, hand)
    b.tube(ring, [PART_PALM] * len(ring[0]), start, end)
    if hand.forearm_length > 0:
        fr = _forearm_rings(hand, n)
        d = _unit(FOREARM_AXIS)
        b.tube(fr, [PART_FOREARM] * fr.shape[1], fr[:, 0].mean(axis=1) - 0.3 * hand.scale * d,
               fr[:, -1].mean(axis=1))
    # webs between neighbouring fingers' proximal phalanges
    for d in (1, 2, 3):
        A0, A1 = _side_point(sk, hand, d, 0.0, -1), _side_point(sk, hand, d, WEB_REACH, -1)
        B0, B1 = _side_point(sk, hand, d + 1, 0.0, 1), _side_point(sk, hand, d + 1, WEB_REACH, 1)
        M = (1 - WEB_SAG) * 0.5 * (A1 + B1) + WEB_SAG * 0.5 * (A0 + B0)
        i = b.add(np.stack([A0, A1, B0, B1, M], axis=1))
        b.tri([[i[0], i[1], i[4]], [i[0], i[4], i[2]], [i[2], i[4], i[3]]], PART_WEB)
    # the first web space, thumb to index
    kp = sk.keypoints_local
    R = sk.seg_frames[:, 0]
    bt, tt = hand.station_dims()

    def thumb_side(s, u):
        half = 0.5 * ((1 - u) * bt[0, s] + u * bt[0, s + 1]) * 0.9
        return kp[:, s] + u * hand.lengths[0, s] * R[:, s, :, 1] - half * R[:, s, :, 0]

    T0, T1, T2 = thumb_side(0, 0.45), thumb_side(0, 1.0), thumb_side(1, 0.35)
    I0, I1 = _side_point(sk, hand, 1, 0.0, 1), _side_point(sk, hand, 1, 0.2, 1)
    M = 0.5 * 0.5 * (T2 + I1) + 0.5 * 0.5 * (T1 + I0)
    P = 0.5 * (kp[:, 0] + kp[:, 4])
    i = b.add(np.stack([T0, T1, T2, I0, I1, M, P], axis=1))
    b.tri([[i[0], i[1], i[3]], [i[1], i[2], i[5]], [i[1], i[5], i[3]], [i[3], i[5], i[4]], [i[0], i[3], i[6]]],
          PART_WEB)
    if held_object != "none":
        fi = np.arange(n) if frame_index is None else np.asarray(frame_index, dtype=np.float64)
        _object_mesh(b, sk, hand, held_object, fi)
    return b.mesh(sk.to_world), sk


# --- images ------------------------------------------------------------------------

_BUCKETS = (2, 3, 4, 5, 6, 8, 11, 16, 23, 32, 45, 64, 91, 128, 181, 256, 362, 512, 1024, 2048, 4096, 8192)
_CHUNK = 1 << 20  # samples per vectorised step
_EDGE_EPS = 1e-6  # barycentric slack: a centre on an edge shared by two triangles is in both


def rasterize(tri: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels whose centres lie inside projected triangles (F, 3, 2).

    Returns ``(pixel, face, bary)``: flat pixel indices y W + x, the triangle
    of each, and its screen barycentric coordinates (M, 3).  A centre on an
    edge counts as inside.  Triangles are visited in buckets of similar
    bounding-box size so that each is tested only on the pixels of its box;
    the barycentric coordinates are affine in the pixel offset from the box's
    corner, three multiply-adds a pixel each."""
    W, H = size
    tri = np.asarray(tri, dtype=np.float64)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
    x0 = np.clip(np.ceil(lo[:, 0]), 0, W).astype(np.int64)
    y0 = np.clip(np.ceil(lo[:, 1]), 0, H).astype(np.int64)
    x1 = np.clip(np.floor(hi[:, 0]), -1, W - 1).astype(np.int64)
    y1 = np.clip(np.floor(hi[:, 1]), -1, H - 1).astype(np.int64)
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ok = np.isfinite(area) & (np.abs(area) > 1e-12) & (x1 >= x0) & (y1 >= y0)
    ext = np.maximum(x1 - x0, y1 - y0) + 1
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(ok, 1.0 / area, 0.0)
    # lambda_i(p) = k0 + kx (px - x0) + ky (py - y0), for the vertex opposite each edge
    coef = []
    for p, q in ((b, c), (c, a)):
        kx = (p[:, 1] - q[:, 1]) * inv
        ky = (q[:, 0] - p[:, 0]) * inv
        k0 = (p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]) * inv + kx * x0 + ky * y0
        coef.append((k0, kx, ky))
    pix, face, bary = [], [], []
    below = 0
    for B in _BUCKETS:
        sel = np.nonzero(ok & (ext > below) & (ext <= B))[0]
        below = B
        if not len(sel):
            continue
        o = np.arange(B, dtype=np.float64)
        ox, oy = o[None, :, None], o[:, None, None]  # samples (B, B, n): triangles innermost
        step = max(1, _CHUNK // (B * B))
        for k in range(0, len(sel), step):
            s = sel[k:k + step]
            la, lb = (k0[s] + kx[s] * ox + ky[s] * oy for k0, kx, ky in coef)
            lc = 1.0 - la - lb
            inside = (la >= -_EDGE_EPS) & (lb >= -_EDGE_EPS) & (lc >= -_EDGE_EPS)
            inside &= ox <= (x1[s] - x0[s])
            inside &= oy <= (y1[s] - y0[s])
            yy, xx, fi = np.nonzero(inside)
            f = s[fi]
            pix.append((y0[f] + yy) * W + x0[f] + xx)
            face.append(f)
            bary.append(np.stack([la[yy, xx, fi], lb[yy, xx, fi], lc[yy, xx, fi]], axis=1))
    if not pix:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(pix), np.concatenate(face), np.concatenate(bary)


@dataclass
class View:
    """One camera's picture of one pose."""

    hand: np.ndarray  # (H, W) bool: pixels whose nearest surface is the hand
    object: np.ndarray  # (H, W) bool: pixels whose nearest surface is the held object
    face: np.ndarray | None = None  # (H, W) int: nearest face, -1 for none (with depth)


def render_view(triangles: np.ndarray, parts: np.ndarray, cam: Camera, depth: bool = False) -> View:
    """Render world triangles (F, 3, 3) in ``cam``: a z-buffer (perspective-correct
    depth) decides between hand and object where both cover a pixel; without an
    object and without ``depth`` the silhouette is the union of the triangles."""
    W, H = cam.size
    pc = cam.to_camera(triangles.reshape(-1, 3))
    z = pc[:, 2].reshape(-1, 3)
    uv = cam.project_camera(pc).reshape(-1, 3, 2)
    front = np.all(z > MIN_DEPTH, axis=1)
    idx = np.nonzero(front)[0]
    pix, face, bary = rasterize(np.clip(uv[idx], -1e6, 1e6), (W, H))
    face = idx[face]
    is_obj = parts == PART_OBJECT
    hand = np.zeros(W * H, dtype=bool)
    obj = np.zeros(W * H, dtype=bool)
    nearest = None
    if depth or is_obj.any():
        inv_z = (bary / z[face]).sum(axis=1)
        order = np.lexsort((-inv_z, pix))
        pix_s = pix[order]
        first = np.ones(len(pix_s), dtype=bool)
        first[1:] = pix_s[1:] != pix_s[:-1]
        win_pix, win_face = pix_s[first], face[order][first]
        o = is_obj[win_face]
        hand[win_pix[~o]] = True
        obj[win_pix[o]] = True
        if depth:
            nearest = np.full(W * H, -1, dtype=np.int64)
            nearest[win_pix] = win_face
            nearest = nearest.reshape(H, W)
    else:
        hand[pix] = True
    return View(hand.reshape(H, W), obj.reshape(H, W), nearest)


def wander_contour(mask: np.ndarray, amplitude: float, rng: np.random.Generator, scale: float = 1.5) -> np.ndarray:
    """The mask's boundary displaced by a smooth random field (``amplitude``
    pixels standard deviation, correlated over ``scale`` pixels)."""
    import cv2

    if amplitude <= 0 or not mask.any():
        return mask.copy()
    m = mask.astype(np.uint8)
    d_in = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
    sdf = np.where(mask, d_in - 0.5, 0.5 - d_out)
    noise = rng.normal(0.0, 1.0, mask.shape).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), scale)
    noise *= amplitude / max(float(noise.std()), 1e-6)
    np.clip(noise, -2.5 * amplitude, 2.5 * amplitude, out=noise)  # no thin finger cut through
    return (sdf + noise) > 0


# --- keypoint labels ------------------------------------------------------------------

def _own_parts() -> list[set[int]]:
    """The parts whose skin surrounds each keypoint: a ray to the keypoint
    through them is the keypoint's own skin, not something covering it."""
    own: list[set[int]] = []
    for d in range(5):
        own.append({PART_PALM, PART_WEB, segment_part(d, 0)})  # CMC / MCP
        own.append({segment_part(d, 0), segment_part(d, 1)} | ({PART_WEB} if d == 0 else set()))
        own.append({segment_part(d, 1), segment_part(d, 2)})
        own.append({segment_part(d, 2)})
    own += [{PART_PALM, PART_FOREARM, PART_WEB}, {PART_PALM, PART_FOREARM}]
    return own


OWN_PARTS = _own_parts()


def ray_hits(origin: np.ndarray, dirs: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Möller-Trumbore: distance (R, F) along each unit ray (R, 3) from
    ``origin`` (3,) to each triangle (F, 3, 3); inf where it misses."""
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    pvec = np.cross(dirs[:, None, :], e2[None])
    det = np.einsum("rfk,fk->rf", pvec, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tvec = origin - v0
        u = np.einsum("rfk,fk->rf", pvec, tvec) * inv
        qvec = np.cross(tvec, e1)  # (F, 3)
        v = (dirs @ qvec.T) * inv
        t = (qvec * e2).sum(axis=1)[None] * inv
    hit = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.where(hit, t, np.inf)


def occluded_keypoints(keypoints: np.ndarray, triangles: np.ndarray, parts: np.ndarray, cam: Camera,
                       margin: float = 0.05) -> np.ndarray:
    """(22,) bool: the ray from the camera to the keypoint meets a part of the
    surface other than the keypoint's own skin (``OWN_PARTS``) before it."""
    o = cam.center_world
    rel = keypoints - o
    dist = np.linalg.norm(rel, axis=1)
    t = ray_hits(o, rel / dist[:, None], triangles)
    out = np.zeros(len(keypoints), dtype=bool)
    for k in range(len(keypoints)):
        other = ~np.isin(parts, list(OWN_PARTS[k]))
        out[k] = bool(np.any(t[k, other] < dist[k] - margin))
    return out


def foreign_keypoint_labels(keypoints: np.ndarray, triangles: np.ndarray, parts: np.ndarray, cam: Camera,
                            rng: np.random.Generator, noise_px: float) -> np.ndarray:
    """(22, 3) rows [x, y, w] as ``synth.keypoint_labels`` makes them, the
    occlusion from this surface."""
    uv = cam.project(keypoints)
    occ = occluded_keypoints(keypoints, triangles, parts, cam)
    rows = np.zeros((len(keypoints), 3))
    for k in range(len(keypoints)):
        rows[k, :2] = uv[k] + rng.normal(0, noise_px, 2) if noise_px > 0 else uv[k]
        rows[k, 2] = OCCLUDED_WEIGHT if occ[k] else VISIBLE_WEIGHT
    return rows


# --- colour ----------------------------------------------------------------------------

def shade_view(view: View, triangles: np.ndarray, cam: Camera, look, rng: np.random.Generator) -> np.ndarray:
    """A BGR uint8 frame: flat Lambert shading of the nearest face (light from
    the camera, with ``AMBIENT``), skin for the hand, the pen's colour for an
    object, on the camera's background, with its gain, cast and sensor noise."""
    H, W = view.hand.shape
    pc = cam.to_camera(triangles.reshape(-1, 3)).reshape(-1, 3, 3)
    n = np.cross(pc[:, 1] - pc[:, 0], pc[:, 2] - pc[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    view_dir = pc.mean(axis=1)
    view_dir /= np.linalg.norm(view_dir, axis=1, keepdims=True)
    facing = np.abs((n * view_dir).sum(axis=1))
    image = look.background.copy()
    covered = view.face >= 0
    f = view.face[covered]
    shade = (AMBIENT + (1 - AMBIENT) * facing[f])[:, None]
    colour = np.where(view.object[covered][:, None], PEN_BGR[None, :], SKIN_BGR[None, :])
    image[covered] = colour * shade * (1.0 + 0.03 * rng.normal(0.0, 1.0, (len(f), 1)))
    image = image * look.gain * look.cast[None, None, :] + rng.normal(0.0, SENSOR_NOISE, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


# --- sequences ---------------------------------------------------------------------------

@dataclass
class ForeignSettings(SynthSettings):
    """``SynthSettings`` (motion, rig, labels) plus the foreign hand's own."""

    name: str = "foreign"
    held_object: str | None = None  # none | ball | pen; None: the variant's (pen for 'pen')
    contour_noise: float = 0.5  # pixels, the silhouette boundary's random displacement
    scale: float = 1.0
    girth: float = 1.0
    forearm_length: float = 5.0  # cm beyond the wrist, 0 for none
    finger_flatness: float = 1.0  # 0: round digits (ForeignHand)
    lens_k1: float = 0.0  # radial distortion given to every camera of the rig
    chunk: int = 32  # frames meshed at once
    hand: ForeignHand = field(init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.held_object is None:
            self.held_object = "pen" if self.variant == "pen" else "none"
        if self.held_object not in OBJECTS:
            raise ValueError(f"held_object: expected one of {OBJECTS}, got {self.held_object!r}")
        if not np.isfinite(self.contour_noise) or not 0.0 <= self.contour_noise <= 5.0:
            raise ValueError(f"contour_noise: expected 0 to 5 pixels, got {self.contour_noise!r}")
        if not np.isfinite(self.lens_k1) or abs(self.lens_k1) > 0.5:
            raise ValueError(f"lens_k1: expected a radial distortion in [-0.5, 0.5], got {self.lens_k1!r}")
        if self.chunk < 1:
            raise ValueError(f"chunk: expected at least 1, got {self.chunk}")
        if self.plate:
            raise ValueError("plate: draw a background plate with the phalanx renderer (the scene's "
                             "backgrounds and light are the same; it draws no hand)")
        if not np.isfinite(self.keypoint_noise) or self.keypoint_noise < 0:
            raise ValueError(f"keypoint_noise: expected a non-negative number of pixels, got {self.keypoint_noise!r}")
        if self.label_every < 1 or self.keypoints_every < 1:
            raise ValueError("label_every, keypoints_every: expected at least 1")
        self.hand = ForeignHand(self.scale, self.girth, self.forearm_length, self.finger_flatness)  # checks its fields


    @classmethod
    def from_synth(cls, s: SynthSettings, **foreign) -> "ForeignSettings":
        """The foreign take of ``s``'s motion, rig and labels (what ``phalanx
        synth --renderer foreign`` builds from its options), plus this
        renderer's own fields (``held_object``, ``contour_noise``, ...)."""
        from dataclasses import fields

        base = {f.name: getattr(s, f.name) for f in fields(SynthSettings)}
        if base["name"] == SynthSettings.name:
            base["name"] = cls.name
        return cls(**base, **foreign)


def foreign_rig(s: ForeignSettings) -> list[Camera]:
    cams = default_rig(s.num_cameras, (s.image_size, s.image_size))
    if s.lens_k1:
        for c in cams:
            c.distortions = np.array([s.lens_k1, 0.1 * s.lens_k1, 0.0, 0.0, 0.0])
    return cams


@dataclass
class ForeignResult:
    poses: np.ndarray  # the driving values (T, 27)
    keypoints3d: np.ndarray  # (T, 22, 3) this hand's
    labels: dict[int, str]
    frames: np.ndarray
    cameras: list[Camera]
    dimensions: ForeignDimensions
    frames_per_second: float  # rendering speed, frames (all cameras) a second


def synthesize_foreign(out: str | Path, s: ForeignSettings | None = None, progress: bool = True) -> ForeignResult:
    """Write a sequence directory (as ``synth.synthesize`` does, without
    ``hand.toml``) of the foreign hand performing ``make_truth(s)``'s motion."""
    import time

    from common.segmentation import write_mask
    from common.sequence import Keypoints2D, SequenceInfo, Truth, staged_sequence

    s = s or ForeignSettings()
    if not isinstance(s, ForeignSettings):
        raise TypeError(f"settings: expected ForeignSettings, got {type(s).__name__}")
    poses, labels, rng = make_truth(s)
    T = len(poses)
    size = (s.image_size, s.image_size)
    cams = foreign_rig(s)
    frames = s.first_frame + np.arange(T)
    info = SequenceInfo(name=s.name, fps=s.fps, first_frame=s.first_frame, num_frames=T, image_size=size,
                        kind=s.kind, cameras=tuple(c.name for c in cams), units="cm")
    noise_rng = np.random.default_rng((s.seed, 2))
    look_rng = np.random.default_rng((s.seed, 1))
    looks = relit(camera_looks(len(cams), size, look_rng, s.scene), s.light_shift) if s.kind == "rgb" else []
    kp3d = np.zeros((T, 22, 3))
    kp2d: dict[int, dict[str, np.ndarray]] = {}
    t0 = time.perf_counter()
    with staged_sequence(out, info) as writer:
        tmp = writer.root
        mesh = sk = kp_world = None
        for f in progress_of(range(T), T, f"synth foreign {s.variant}", enabled=progress):
            i = f % s.chunk
            if i == 0:  # mesh the next chunk of frames at once
                stop = min(f + s.chunk, T)
                mesh, sk = foreign_mesh(poses[f:stop], s.hand, s.held_object, frames[f:stop])
                kp_world = sk.keypoints
                kp3d[f:stop] = kp_world
            tris = mesh.triangles(i)
            for c, cam in enumerate(cams):
                view = render_view(tris, mesh.parts, cam, depth=s.kind == "rgb")
                m = wander_contour(view.hand, s.contour_noise, noise_rng)
                if s.faults:
                    m = add_faults(m, rng)
                if s.kind == "rgb":
                    writer.write_frame(cam.name, int(frames[f]), shade_view(view, tris, cam, looks[c], look_rng))
                    write_mask(tmp, cam.name, int(frames[f]), m, writer.write_bytes)
                else:
                    writer.write_frame(cam.name, int(frames[f]), m)
            if f % s.keypoints_every == 0:
                kp2d[int(frames[f])] = {cam.name: foreign_keypoint_labels(kp_world[i], tris, mesh.parts, cam,
                                                                          rng, s.keypoint_noise)
                                        for cam in cams}
        elapsed = time.perf_counter() - t0
        writer.write_labels(labels)
        writer.write_keypoints2d(Keypoints2D(kp2d))
        writer.write_truth(Truth(frames=frames, poses=poses, keypoints3d=kp3d))
        save_calibration(tmp / "calibration.toml", cams)
    return ForeignResult(poses, kp3d, labels, frames, cams, s.hand.dimensions(), T / max(elapsed, 1e-9))


__all__ = ["ForeignHand", "ForeignDimensions", "ForeignSettings", "ForeignSkeleton", "ForeignResult", "Mesh", "View",
           "DIP_COUPLING", "OBJECTS", "foreign_skeleton", "foreign_keypoints", "foreign_mesh", "foreign_rig",
           "rasterize", "render_view", "wander_contour", "ray_hits", "occluded_keypoints",
           "foreign_keypoint_labels", "synthesize_foreign", "arch_depth"]
