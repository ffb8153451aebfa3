"""Hand shape (seed 2.1.2) and forward kinematics (2.1.1, 2.4.1).

Hand-local frame (the seed's footnote to 2.1.2): x along the width (towards the
thumb, i.e. radial, for the right hand modelled here), y along the length
(towards the fingers), z along the depth (towards the palm side).  The origin is
the midpoint of the two wrist keypoints.  World units are the seed's: the index
proximal phalanx is 5 units long (about 1 cm a unit).

Each digit is a chain of three segments.  Its rest orientation ``rest_rotation``
turns the hand frame into the digit frame, in which the segments point along +y.
The four pose values of a digit (common.pose) are applied as
``R = R_hand R_rest Rot(abd_axis, abd) Rot(axis_0, flex_0)``, then
``Rot(axis_1, flex_1)`` and ``Rot(axis_2, flex_2)`` at the next two joints.
The palm fold turns the middle, ring and little digits (their bases and their
chains) about ``fold_axis`` through the thumb base.  A hand with ``fold =
false`` lacks that joint (the seed's 4.6): its skeleton ignores the pose's
palm fold, as if it were 0, and the tracker keeps that value at 0.
"""
from __future__ import annotations

import math
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from .errors import FormatError
from .pose import DIGITS, NUM_DOF, PALM_FOLD, check_poses

# Buchholz et al., seed Table 1.1: segment length ratios (times hand length).
# Rows: digits I..V; columns: segments 1..4.
BUCHHOLZ_RATIOS = np.array([
    [0.118, 0.251, 0.196, 0.158],
    [0.463, 0.245, 0.143, 0.097],
    [0.446, 0.266, 0.170, 0.108],
    [0.421, 0.244, 0.165, 0.107],
    [0.414, 0.204, 0.117, 0.093],
])
# The seed fixes the scale by the index proximal phalanx: 5 units.
DEFAULT_HAND_LENGTH = 5.0 / BUCHHOLZ_RATIOS[1, 1]
DEFAULT_HAND_WIDTH = 0.45 * DEFAULT_HAND_LENGTH

NUM_SEGMENTS = 15
# the distal capsule keeps at least a tenth of its phalanx
MAX_TIP_INSET = 0.9
# the least 1 - cos^2 of the turn between a palm corner's edges in its mitre
MITRE_FLOOR = 0.25
NUM_POLYGONS = 2


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def _joint_rotations(axes: np.ndarray, angles_deg: np.ndarray) -> np.ndarray:
    """Rotations (N, A, 3, 3) about the axes (A, 3) (normalised here) by
    ``angles_deg`` (N, A): Rodrigues' formula I + sin(a) K + (1 - cos(a)) K^2,
    every axis at once (forward kinematics turns all 20 joints in one call)."""
    u = np.asarray(axes, dtype=np.float64)
    u = u / np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1] + u[:, 2] * u[:, 2])[:, None]
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    K = np.zeros((len(u), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -z, y, z
    K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -x, -y, x
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    s = np.sin(a)[..., None, None]
    c = np.cos(a)[..., None, None]
    return _EYE3 + s * K + (1 - c) * (K @ K)


def axis_angle_matrices(axis: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) about a fixed ``axis`` (3,) by angles (N,) in degrees."""
    angles = np.asarray(angle_deg, dtype=np.float64).reshape(-1, 1)
    return _joint_rotations(np.asarray(axis, dtype=np.float64).reshape(1, 3), angles)[:, 0]


def euler_to_matrices(rot_deg: np.ndarray) -> np.ndarray:
    """R_world_from_hand (N, 3, 3) of Euler angles (N, 3) in degrees: R = Rz Ry Rx.

    The hand's rest orientation keeps rot_y, the middle angle, near zero on
    ordinary rigs, far from the gimbal lock at rot_y = +-90."""
    r = np.radians(np.asarray(rot_deg, dtype=np.float64))
    cx, sx = np.cos(r[:, 0]), np.sin(r[:, 0])
    cy, sy = np.cos(r[:, 1]), np.sin(r[:, 1])
    cz, sz = np.cos(r[:, 2]), np.sin(r[:, 2])
    R = np.empty((len(r), 3, 3))
    R[:, 0, 0] = cz * cy
    R[:, 0, 1] = cz * sy * sx - sz * cx
    R[:, 0, 2] = cz * sy * cx + sz * sx
    R[:, 1, 0] = sz * cy
    R[:, 1, 1] = sz * sy * sx + cz * cx
    R[:, 1, 2] = sz * sy * cx - cz * sx
    R[:, 2, 0] = -sy
    R[:, 2, 1] = cy * sx
    R[:, 2, 2] = cy * cx
    return R


def matrix_to_euler(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_matrices` for one matrix (3, 3) -> degrees (3,)."""
    sy = -R[2, 0]
    ry = math.asin(max(-1.0, min(1.0, sy)))
    rx = math.atan2(R[2, 1], R[2, 2])
    rz = math.atan2(R[1, 0], R[0, 0])
    return np.degrees([rx, ry, rz])


def _rodrigues(rvec) -> np.ndarray:
    rvec = np.asarray(rvec, dtype=np.float64)
    theta = float(np.linalg.norm(rvec))
    if theta < 1e-12:
        return np.eye(3)
    return axis_angle_matrices(rvec / theta, np.array([math.degrees(theta)]))[0]


@dataclass
class HandShape:
    """The fixed parameters of one hand (seed 2.1.2)."""

    lengths: np.ndarray  # (5, 3) segment lengths per digit
    bases: np.ndarray  # (5, 3) thumb CMC and finger MCP positions, hand frame
    wrist: np.ndarray  # (2, 3) wrist_radial, wrist_ulnar
    rest_rotation: np.ndarray  # (5, 3) Rodrigues vectors in degrees, hand -> digit frame
    axes: np.ndarray  # (5, 4, 3) joint axes in the digit frame: flex0, flex1, flex2, abd
    radii: np.ndarray  # (5, 3) capsule radii
    palm_radius: float = 0.8
    fold_axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    hand_length: float = DEFAULT_HAND_LENGTH
    hand_width: float = DEFAULT_HAND_WIDTH
    fold: bool = True  # False: the hand has no palm-fold joint (pose value 20 is ignored)
    # (5,) how far each distal capsule's axis stops short of the tip keypoint:
    # the capsule's cap then closes r - tip_inset past the keypoint, where the
    # skin does (a keypoint at the distal phalanx's end sits inside the
    # fingertip); 0 keeps the seed's capsule, whose cap reaches r past it
    tip_inset: np.ndarray = field(default_factory=lambda: np.zeros(5))
    # how far the palm quad's edges sit inside the keypoints' quad (wrist points,
    # index and little MCPs): the radial, ulnar and wrist edges by palm_inset,
    # the knuckle line (index to little MCP) by knuckle_inset; the rounded
    # outline then reaches palm_radius less the inset past them across the
    # palm, while edge-on the palm stays 2 palm_radius thick; 0 keeps the seed's
    palm_inset: float = 0.0
    knuckle_inset: float = 0.0
    # the rounding radius of the palm's triangle (index MCP, thumb MCP, radial
    # wrist point: the thenar and the web to the thumb); None: palm_radius
    triangle_radius: float | None = None
    # how far both palm polygons sit palmar (+) or dorsal (-) of their
    # keypoints, along the quad's normal ((little MCP - radial wrist) x (ulnar
    # wrist - index MCP), the hand frame's +z: palmar): a hand's joint centres
    # lie dorsal of the middle of its palm, whose palmar pads are thicker than
    # its back; at most palm_radius either way; 0 keeps the seed's palm
    palm_offset: float = 0.0

    _SHAPES = {"lengths": (5, 3), "bases": (5, 3), "wrist": (2, 3), "rest_rotation": (5, 3),
               "axes": (5, 4, 3), "radii": (5, 3), "fold_axis": (3,), "tip_inset": (5,)}

    def __post_init__(self) -> None:
        for name, shape in self._SHAPES.items():
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"HandShape.{name}: expected shape {shape}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"HandShape.{name}: contains non-finite values")
            setattr(self, name, a)
        if np.any(self.lengths <= 0):
            raise ValueError("HandShape.lengths: every segment length must be positive")
        if np.any(self.radii <= 0) or self.palm_radius <= 0:
            raise ValueError("HandShape.radii: radii must be positive")
        if np.any(self.tip_inset < 0) or np.any(self.tip_inset > MAX_TIP_INSET * self.lengths[:, 2]):
            raise ValueError(f"HandShape.tip_inset: each must lie in [0, {MAX_TIP_INSET} x the distal "
                             f"length], got {self.tip_inset.tolist()}")
        self.axes = _unit(self.axes)
        self.fold_axis = _unit(self.fold_axis)
        self.palm_radius = float(self.palm_radius)
        if self.triangle_radius is None:
            self.triangle_radius = self.palm_radius
        self.triangle_radius = float(self.triangle_radius)
        if not self.triangle_radius > 0:
            raise ValueError(f"HandShape.triangle_radius: must be positive, got {self.triangle_radius!r}")
        for name in ("palm_inset", "knuckle_inset"):
            v = float(getattr(self, name))
            if not (0.0 <= v <= self.palm_radius):
                raise ValueError(f"HandShape.{name}: must lie in [0, palm_radius {self.palm_radius:g}], got {v!r}")
            setattr(self, name, v)
        self.palm_offset = float(self.palm_offset)
        if not abs(self.palm_offset) <= self.palm_radius:
            raise ValueError(f"HandShape.palm_offset: must lie in [-palm_radius, palm_radius] "
                             f"({self.palm_radius:g}), got {self.palm_offset!r}")
        if not isinstance(self.fold, (bool, np.bool_)):
            raise ValueError(f"HandShape.fold: expected true or false, got {self.fold!r}")
        self.fold = bool(self.fold)

    def scaled(self, s: float) -> "HandShape":
        """This hand ``s`` times as large: every length, position, radius, inset and
        offset times ``s``; the joint axes, rest rotations and fold as they are."""
        return dataclasses.replace(self, lengths=self.lengths * s, bases=self.bases * s, wrist=self.wrist * s,
                                   radii=self.radii * s, palm_radius=self.palm_radius * s,
                                   hand_length=self.hand_length * s, hand_width=self.hand_width * s,
                                   tip_inset=self.tip_inset * s, palm_inset=self.palm_inset * s,
                                   knuckle_inset=self.knuckle_inset * s, triangle_radius=self.triangle_radius * s,
                                   palm_offset=self.palm_offset * s)

    @property
    def quad_insets(self) -> np.ndarray:
        """The palm quad's edge insets (4,), edge j from corner j to j + 1 of
        (radial wrist, index MCP, little MCP, ulnar wrist)."""
        return np.array([self.palm_inset, self.knuckle_inset, self.palm_inset, self.palm_inset])

    # --- defaults -----------------------------------------------------------
    @classmethod
    def default(cls, hand_length: float = DEFAULT_HAND_LENGTH,
                hand_width: float | None = None) -> "HandShape":
        """Buchholz's proportions (Table 1.1) for a hand of the given length and width.

        The seed's Table 1.2 (joint positions relative to the wrist) is not legible in
        the text, so finger bases sit at the metacarpal length along y (segment 1 of
        Table 1.1) and are spread over 70% of the hand width."""
        L = float(hand_length)
        W = float(hand_width if hand_width is not None else 0.45 * L)
        lengths = BUCHHOLZ_RATIOS[:, 1:] * L
        bases = np.zeros((5, 3))
        bases[0] = [0.26 * W, 0.10 * L, 0.10 * W]  # thumb CMC, a little palmar
        bases[1:, 0] = np.array([0.36, 0.12, -0.12, -0.34]) * W
        bases[1:, 1] = BUCHHOLZ_RATIOS[1:, 0] * L
        wrist = np.array([[0.32 * W, 0.0, 0.0], [-0.32 * W, 0.0, 0.0]])
        rest = np.zeros((5, 3))
        # thumb metacarpal points about 50 degrees radially and 25 degrees palmar
        R_thumb = _rodrigues(np.radians([0, 0, -50.0])) @ _rodrigues(np.radians([25.0, 0, 0]))
        from .camera import matrix_to_rodrigues

        rest[0] = np.degrees(matrix_to_rodrigues(R_thumb))
        # the outer fingers splay a little at rest
        rest[1] = [0, 0, -4.0]
        rest[4] = [0, 0, 6.0]
        axes = np.zeros((5, 4, 3))
        axes[1:, 0:3] = [1.0, 0.0, 0.0]  # flexion curls +y towards +z (palm side)
        axes[1:, 3] = [0.0, 0.0, 1.0]  # abduction turns the finger towards -x (ulnar)
        # thumb: flexion brings it across the palm (ulnar and palmar), abduction
        # lifts it away from the palm; the two base axes are perpendicular
        axes[0, 0:3] = _unit([0.5, 0.0, 1.0])
        axes[0, 3] = _unit([1.0, 0.0, -0.5])
        s = L / DEFAULT_HAND_LENGTH
        radii = np.array([[1.00, 0.90, 0.80],
                          [0.85, 0.75, 0.65],
                          [0.88, 0.78, 0.66],
                          [0.82, 0.72, 0.62],
                          [0.72, 0.62, 0.55]]) * s
        fold_axis = _unit(bases[1] - bases[0])
        return cls(lengths, bases, wrist, rest, axes, radii, 0.8 * s, fold_axis, L, W)

    # --- TOML ---------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {"hand_length": self.hand_length, "hand_width": self.hand_width,
             "palm_radius": self.palm_radius, "fold_axis": self.fold_axis.tolist(),
             "wrist_radial": self.wrist[0].tolist(), "wrist_ulnar": self.wrist[1].tolist()}
        d["palm_inset"] = self.palm_inset
        d["knuckle_inset"] = self.knuckle_inset
        d["triangle_radius"] = self.triangle_radius
        d["palm_offset"] = self.palm_offset
        if not self.fold:  # written only when off: every other hand file stays as it was
            d["fold"] = False
        for i, name in enumerate(DIGITS):
            d[name] = {"lengths": self.lengths[i].tolist(), "base": self.bases[i].tolist(),
                       "rest_rotation_deg": self.rest_rotation[i].tolist(),
                       "axes": self.axes[i].tolist(), "radii": self.radii[i].tolist(),
                       "tip_inset": float(self.tip_inset[i])}
        return d

    @classmethod
    def from_dict(cls, d: dict, path: str = "<hand>") -> "HandShape":
        def arr(table: dict, key: str, shape: tuple, where: str) -> np.ndarray:
            if key not in table:
                raise FormatError(path, where + key, "missing")
            try:
                a = np.asarray(table[key], dtype=np.float64)
            except (TypeError, ValueError):
                raise FormatError(path, where + key, f"expected numbers of shape {shape}") from None
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise FormatError(path, where + key, f"expected finite numbers of shape {shape}, got {table[key]!r}")
            return a

        per = {k: [] for k in ("lengths", "base", "rest_rotation_deg", "axes", "radii")}
        shapes = {"lengths": (3,), "base": (3,), "rest_rotation_deg": (3,), "axes": (4, 3), "radii": (3,)}
        for name in DIGITS:
            t = d.get(name)
            if not isinstance(t, dict):
                raise FormatError(path, name, "missing digit table")
            for k in per:
                per[k].append(arr(t, k, shapes[k], f"{name}."))
        # a hand file from before the fingertips' insets: the seed's capsules
        inset = np.array([float(arr(d[name], "tip_inset", (), f"{name}.")) if "tip_inset" in d[name] else 0.0
                          for name in DIGITS])
        wrist = np.stack([arr(d, "wrist_radial", (3,), ""), arr(d, "wrist_ulnar", (3,), "")])
        try:
            shape = cls(np.stack(per["lengths"]), np.stack(per["base"]), wrist,
                        np.stack(per["rest_rotation_deg"]), np.stack(per["axes"]), np.stack(per["radii"]),
                        float(arr(d, "palm_radius", (), "")), arr(d, "fold_axis", (3,), ""),
                        float(d.get("hand_length", DEFAULT_HAND_LENGTH)),
                        float(d.get("hand_width", DEFAULT_HAND_WIDTH)), d.get("fold", True), inset,
                        *(float(arr(d, k, (), "")) if k in d else default
                          for k, default in (("palm_inset", 0.0), ("knuckle_inset", 0.0),
                                             ("triangle_radius", None), ("palm_offset", 0.0))))
        except ValueError as e:
            field_name = str(e).split(":")[0].replace("HandShape.", "")
            raise FormatError(path, field_name, str(e)) from None
        return shape

    def save(self, path: str | Path) -> None:
        from .atomic import atomic_write_bytes

        atomic_write_bytes(Path(path), tomli_w.dumps(self.to_dict()).encode())

    @classmethod
    def load(cls, path: str | Path) -> "HandShape":
        from .atomic import read_toml

        return cls.from_dict(read_toml(path), str(path))


@dataclass
class Skeleton:
    """3D skeleton of a batch of poses, world coordinates."""

    keypoints: np.ndarray  # (N, 22, 3)
    segments: np.ndarray  # (N, 15, 2, 3): capsule axis start, end per phalanx (digit-major; a
    # distal one ends tip_inset short of its tip keypoint)
    polygons: np.ndarray  # (N, 2, 4, 3): palm quad (its edges inset inside its keypoints), palm
    # triangle (last vertex repeated)
    radii: np.ndarray  # (15,)
    palm_radii: np.ndarray  # (2,): the quad's and the triangle's


def forward_kinematics(poses: np.ndarray, shape: HandShape) -> Skeleton:
    """Skeleton of poses (N, 27) or (27,) for ``shape`` (batched numpy): the five
    digits' chains side by side, (N, 5) stacks of 3 x 3 rotations."""
    p = check_poses(poses)
    p = np.atleast_2d(p).astype(np.float64)
    n = len(p)
    R_hand = euler_to_matrices(p[:, 21:24])  # (N,3,3)
    pos = p[:, 24:27]
    # about an axis through the thumb base; a hand without the joint stays unfolded
    fold = axis_angle_matrices(shape.fold_axis, p[:, PALM_FOLD] if shape.fold else np.zeros(n))
    # every joint's rotation in its digit's frame: [d, j] turns about axes[d, j] by pose value 4 d + j
    A = _joint_rotations(shape.axes.reshape(20, 3), p[:, :20]).reshape(n, 5, 4, 3, 3)
    rest = np.stack([_rodrigues(np.radians(r)) for r in shape.rest_rotation])
    base = np.broadcast_to(shape.bases, (n, 5, 3)).copy()
    R = np.broadcast_to(rest, (n, 5, 3, 3)).copy()
    # palm fold (digits 2-4): R_fold (x - c) + c, and the digit frame turns with it
    c = shape.bases[0]
    base[:, 2:] = np.einsum("nij,ndj->ndi", fold, base[:, 2:] - c) + c
    R[:, 2:] = fold[:, None] @ R[:, 2:]
    # abduction, then the first flexion; each phalanx runs along its frame's y
    R = R @ A[:, :, 3] @ A[:, :, 0]
    kp_local = np.zeros((n, 22, 3))
    seg_local = np.zeros((n, 15, 2, 3))
    kp_digits = kp_local[:, :20].reshape(n, 5, 4, 3)
    seg_digits = seg_local.reshape(n, 5, 3, 2, 3)
    kp_digits[:, :, 0] = base
    joint = base
    for s in range(3):
        if s > 0:
            R = R @ A[:, :, s]
        nxt = joint + R[..., 1] * shape.lengths[None, :, s, None]
        seg_digits[:, :, s, 0] = joint
        seg_digits[:, :, s, 1] = nxt
        if s == 2 and np.any(shape.tip_inset):
            seg_digits[:, :, s, 1] = nxt - R[..., 1] * shape.tip_inset[None, :, None]
        kp_digits[:, :, s + 1] = nxt
        joint = nxt
    kp_local[:, 20] = shape.wrist[0]
    kp_local[:, 21] = shape.wrist[1]
    # palm polygons (2.4.1): wrist points to index and little MCPs; index MCP,
    # thumb MCP, radial wrist point
    poly_local = np.stack([
        np.stack([kp_local[:, 20], kp_local[:, 4], kp_local[:, 16], kp_local[:, 21]], axis=1),
        np.stack([kp_local[:, 4], kp_local[:, 1], kp_local[:, 20], kp_local[:, 20]], axis=1),
    ], axis=1)
    if shape.palm_offset:
        # both polygons along the quad's normal (inset_quad's), taken before the insets
        poly_local += shape.palm_offset * quad_normals(poly_local[:, 0])[:, None, None, :]
    if shape.palm_inset or shape.knuckle_inset:
        poly_local[:, 0] = inset_quad(poly_local[:, 0], shape.quad_insets)

    def to_world(x: np.ndarray) -> np.ndarray:
        flat = x.reshape(n, -1, 3)
        w = np.einsum("nij,nkj->nki", R_hand, flat) + pos[:, None, :]
        return w.reshape(x.shape)

    return Skeleton(to_world(kp_local), to_world(seg_local), to_world(poly_local),
                    shape.radii.reshape(15).copy(), np.array([shape.palm_radius, shape.triangle_radius]))


def quad_normals(q: np.ndarray) -> np.ndarray:
    """Unit normals (N, 3) of quads (N, 4, 3): their diagonals' cross product,
    about which the corners turn anticlockwise (palmar for the palm quad)."""
    normal = np.cross(q[:, 2] - q[:, 0], q[:, 3] - q[:, 1])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return normal


def inset_quad(q: np.ndarray, insets: np.ndarray) -> np.ndarray:
    """Quads (N, 4, 3) with edge j (corner j to j + 1) moved ``insets[j]``
    inwards in the quad's plane (normal to its diagonals' cross product, about
    which the corners turn anticlockwise).  A corner moves by x = a n_a + b n_b,
    n_a and n_b the inward unit normals of the edges that end and start there,
    solving x . n_a = inset_a, x . n_b = inset_b: each edge stays parallel to
    its own (1 - (n_a . n_b)^2 is held at MITRE_FLOOR or more, so a corner
    sharper than 30 degrees or flatter than 150 cannot fly off)."""
    normal = quad_normals(q)
    edge = np.roll(q, -1, axis=1) - q
    inward = np.cross(normal[:, None], edge)  # in the plane of a planar quad (a folded one is not quite)
    inward /= np.linalg.norm(inward, axis=-1, keepdims=True)
    d_b = np.broadcast_to(np.asarray(insets, dtype=np.float64), (4,))
    d_a = np.roll(d_b, 1)  # the edge that ends at corner j
    n_a = np.roll(inward, 1, axis=1)
    c = np.sum(n_a * inward, axis=-1, keepdims=True)
    det = np.maximum(1.0 - c * c, MITRE_FLOOR)
    return q + ((d_a[:, None] - c * d_b[:, None]) * n_a + (d_b[:, None] - c * d_a[:, None]) * inward) / det


def unfolded(poses: np.ndarray, shape: HandShape) -> np.ndarray:
    """``poses`` (27,) or (N, 27) as ``shape`` moves: for a hand without the palm-fold
    joint (``shape.fold`` false) a copy with the fold at 0, else ``poses`` itself."""
    if shape.fold:
        return poses
    out = np.array(poses, copy=True)
    out[..., PALM_FOLD] = 0
    return out


def keypoints3d(poses: np.ndarray, shape: HandShape) -> np.ndarray:
    """The 22 keypoints (N, 22, 3) (or (22, 3) for one pose)."""
    kp = forward_kinematics(poses, shape).keypoints
    return kp[0] if np.ndim(poses) == 1 else kp


__all__ = ["HandShape", "Skeleton", "forward_kinematics", "keypoints3d", "unfolded", "euler_to_matrices",
           "matrix_to_euler", "axis_angle_matrices", "BUCHHOLZ_RATIOS", "NUM_DOF"]
