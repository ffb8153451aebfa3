"""Reference 2D renderer and chamfer distances (seed Section 2.4.1, eq. 2.1-2.3).

The hand is drawn in each camera as 15 capsules (phalanges) and two rounded
polygons (the palm halves).  Everything is in pixel coordinates with the
OpenCV convention: pixel ``(u, v)`` (column, row) has its centre at
``x = u, y = v``.

Primitive arrays, for P candidates and C cameras:

- ``caps``  ``(P, C, 15, 5)``: ``[ax, ay, bx, by, r]`` per capsule.
- ``polys`` ``(P, C, 2, 4, 2)``: two polygons of 4 vertices in order; the
  triangle repeats its last vertex, which leaves a zero-length edge.
- ``poly_r`` ``(P, C, 2)``: rounding radius of each polygon.

This module is the slow, obviously-correct reference; the Warp kernels
(``worker.pose_chamfer``) must reproduce its numbers.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

NUM_CAPSULES = 15
NUM_POLYGONS = 2
POLYGON_VERTICES = 4
METRICS = ("chamfer", "half_rendered", "half_camera", "ssd")


def check_shape(name: str, array: np.ndarray, expected: tuple[int | None, ...]) -> None:
    """Raise ValueError naming expected and actual shapes; None matches any size."""
    actual = tuple(np.shape(array))
    ok = len(actual) == len(expected) and all(
        e is None or e == a for e, a in zip(expected, actual)
    )
    if not ok:
        shown = str(tuple("*" if e is None else e for e in expected)).replace("'*'", "*")
        raise ValueError(f"{name}: expected shape {shown}, got {actual}")


def empty_penalty(size: tuple[int, int]) -> float:
    """Default penalty for an empty rendering: the image diagonal, in pixels.

    No rendered pixel can be further than this from a silhouette pixel, so an
    empty rendering always scores worse than any non-empty one (eq. 2.1).
    """
    width, height = size
    return float(math.hypot(width, height))


@dataclass(frozen=True, slots=True)
class ChamferSettings:
    """How a rendering is compared with a camera silhouette (docs/architecture.md, "The model").

    metric: ``chamfer`` (w1 * d_half(rendered, camera) + w2 * d_half(camera,
    rendered)), ``half_rendered`` (first term only, Fig 2.5), ``half_camera``
    (second term only, Fig 2.6) or ``ssd`` (XOR pixel count).
    empty_penalty: first-term value for an empty rendering, and the camera
    distance everywhere when a silhouette is empty; None means the diagonal.
    forearm: None, or world units: each candidate's forearm from that far
    proximal of its wrist explains the silhouette pixels it covers in the
    camera half (``common.wrist.forearm_capsules``; chamfer and half_camera).
    """

    wire_name = "chamfer_settings"

    metric: str = "chamfer"
    w1: float = 1.0
    w2: float = 1.0
    empty_penalty: float | None = None
    forearm: float | None = None

    def __post_init__(self) -> None:
        if self.metric not in METRICS:
            raise ValueError(f"metric: expected one of {METRICS}, got {self.metric!r}")
        for name in ("w1", "w2"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
        penalty = self.empty_penalty
        if penalty is not None and (
            not isinstance(penalty, (int, float)) or not math.isfinite(penalty) or penalty <= 0
        ):
            raise ValueError(f"empty_penalty: expected None or a finite number > 0, got {penalty!r}")
        arm = self.forearm
        if arm is not None and (isinstance(arm, bool) or not isinstance(arm, (int, float))
                                or not math.isfinite(arm) or arm < 0):
            raise ValueError(f"forearm: expected None or a finite number of world units >= 0, got {arm!r}")

    @property
    def forearm_on(self) -> bool:
        """Whether candidates' forearms enter this metric (its camera half)."""
        return self.forearm is not None and self.metric in ("chamfer", "half_camera")

    def penalty_for(self, size: tuple[int, int]) -> float:
        return empty_penalty(size) if self.empty_penalty is None else float(self.empty_penalty)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ChamferSettings":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"ChamferSettings: unknown fields {unknown}")
        return cls(**data)


def _pixel_grid(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    width, height = size
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    return x, y


def _squared_lengths(ab: np.ndarray) -> np.ndarray:
    """|ab|^2 of each row of ``ab`` (n, 2), each as one dot product (as ``_segment_distance`` takes it)."""
    return np.array([float(e @ e) for e in ab])


def _distance_to_segments(x, y, ax, ay, abx, aby, length2) -> np.ndarray:
    """Euclidean distance of points (x, y) to the segments from (ax, ay) along
    (abx, aby), ``length2`` = |ab|^2, every argument broadcast against the others."""
    with np.errstate(divide="ignore", invalid="ignore"):
        # t* = clamp(((p - a) . ab) / |ab|^2, 0, 1)
        t = np.clip(((x - ax) * abx + (y - ay) * aby) / length2, 0.0, 1.0)
    t = np.where(length2 > 0.0, t, 0.0)  # a point segment has t* = 0
    return np.hypot(x - (ax + t * abx), y - (ay + t * aby))


def _segment_distance(x: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of points (x, y) to the segment a-b (a == b allowed)."""
    ab = b - a
    return _distance_to_segments(x, y, a[0], a[1], ab[0], ab[1], float(ab @ ab))


def _polygon_signed_distance(x: np.ndarray, y: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Signed distance to a closed polygon, negative inside (even-odd rule): every
    edge at once, then a minimum and a parity, which no order changes."""
    v = np.asarray(vertices, dtype=np.float64)
    a, b = v, np.roll(v, -1, axis=0)
    ab = b - a
    shape = (len(v),) + (1,) * np.ndim(x)
    ax, ay, bx, by = (c.reshape(shape) for c in (a[:, 0], a[:, 1], b[:, 0], b[:, 1]))
    distance = _distance_to_segments(x, y, ax, ay, ab[:, 0].reshape(shape), ab[:, 1].reshape(shape),
                                     _squared_lengths(ab).reshape(shape)).min(axis=0)
    # a crossing of the ray to +x; the half-open test skips horizontal and
    # zero-length edges and counts a vertex on the ray once
    straddles = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = ax + (y - ay) * (bx - ax) / (by - ay)
    inside = np.logical_xor.reduce(straddles & (x < x_cross), axis=0)
    return np.where(inside, -distance, distance)


def primitive_sdfs(caps: np.ndarray, polys: np.ndarray, poly_r: np.ndarray, x: np.ndarray,
                   y: np.ndarray) -> np.ndarray:
    """Each primitive's implicit distance R_i (15 capsules, then the 2 polygons)
    at the points (x, y), float64, shape (17,) + x.shape: ``render_sdf``'s terms
    before their minimum (for the tile and patch bounds' tests and models)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    out = [_segment_distance(x, y, cap[0:2], cap[2:4]) - cap[4] for cap in np.asarray(caps, dtype=np.float64)]
    out += [_polygon_signed_distance(x, y, vertices) - r
            for vertices, r in zip(np.asarray(polys, dtype=np.float64), np.asarray(poly_r, dtype=np.float64))]
    return np.stack(out)


def render_sdf(
    caps: np.ndarray,
    polys: np.ndarray,
    poly_r: np.ndarray,
    size: tuple[int, int],
) -> np.ndarray:
    """Implicit rendering R (H, W) of one hand in one camera (eq. 2.3).

    R < 0 inside the hand; outside, R is the exact Euclidean distance to it.
    """
    check_shape("caps", caps, (NUM_CAPSULES, 5))
    check_shape("polys", polys, (NUM_POLYGONS, POLYGON_VERTICES, 2))
    check_shape("poly_r", poly_r, (NUM_POLYGONS,))
    caps = np.asarray(caps, dtype=np.float64)
    polys = np.asarray(polys, dtype=np.float64)
    poly_r = np.asarray(poly_r, dtype=np.float64)
    x, y = _pixel_grid(size)
    sdf = np.full(x.shape, np.inf)
    for ax, ay, bx, by, r in caps:
        d = _segment_distance(x, y, np.array([ax, ay]), np.array([bx, by])) - r
        sdf = np.minimum(sdf, d)
    for vertices, r in zip(polys, poly_r):
        sdf = np.minimum(sdf, _polygon_signed_distance(x, y, vertices) - r)
    return sdf


def camera_distance_transform(sil: np.ndarray, penalty: float | None = None) -> np.ndarray:
    """Distance (H, W) float32 of each pixel to the nearest silhouette pixel.

    An empty silhouette has no nearest pixel; every pixel then gets ``penalty``
    (default: the image diagonal) so the first chamfer term stays finite.
    scipy's exact Euclidean transform.  OpenCV's (``DIST_MASK_PRECISE``) is
    4-8 times faster at 128-384 px, but with several threads its last bits
    change from call to call, and a tracker run must repeat to the bit for the
    same seed (tests/test_tracking.py).
    """
    check_shape("sil", sil, (None, None))
    sil = np.asarray(sil, dtype=bool)
    height, width = sil.shape
    if not sil.any():
        value = empty_penalty((width, height)) if penalty is None else float(penalty)
        return np.full(sil.shape, value, dtype=np.float32)
    from scipy import ndimage  # here: the worker and the CLI start without scipy's half second

    return ndimage.distance_transform_edt(~sil).astype(np.float32)


def distance_from_sdf(
    sdf: np.ndarray,
    dist_camera: np.ndarray,
    sil: np.ndarray,
    settings: ChamferSettings,
    explained: np.ndarray | None = None,
) -> float:
    """Distance between one rendering (its R) and one camera silhouette;
    ``explained``: silhouette pixels the camera half leaves at 0 (a forearm's)."""
    check_shape("dist_camera", dist_camera, sdf.shape)
    check_shape("sil", sil, sdf.shape)
    height, width = sdf.shape
    rendered = sdf < 0
    sil = np.asarray(sil, dtype=bool)
    if settings.metric == "ssd":
        return float(np.count_nonzero(rendered != sil))
    # d_half(rendered, camera): mean camera distance over rendered pixels
    if rendered.any():
        term_rendered = float(np.mean(dist_camera[rendered], dtype=np.float64))
    else:
        term_rendered = settings.penalty_for((width, height))
    # d_half(camera, rendered): mean outside-distance of silhouette pixels
    outside = np.maximum(sdf, 0.0)
    if explained is not None:
        outside = np.where(explained, 0.0, outside)
    term_camera = float(np.mean(outside[sil])) if sil.any() else 0.0
    if settings.metric == "half_rendered":
        return settings.w1 * term_rendered
    if settings.metric == "half_camera":
        return settings.w2 * term_camera
    return settings.w1 * term_rendered + settings.w2 * term_camera


def capsule_records(capsules: np.ndarray) -> np.ndarray:
    """Capsules (..., 5) (ax, ay, bx, by, r) as the kernels' capsule records (..., 8) float32
    (``worker.sdf.capsule_record``: ax, ay, ex, ey, 1 / |e|^2, r, r^2, 0)."""
    q = np.asarray(capsules, dtype=np.float32)
    ax, ay, bx, by, r = (q[..., i] for i in range(5))
    ex, ey = bx - ax, by - ay
    length2 = ex * ex + ey * ey
    with np.errstate(divide="ignore"):
        inv = np.where(length2 > 0, np.float32(1.0) / np.where(length2 > 0, length2, 1), 0).astype(np.float32)
    zero = np.zeros_like(r)
    return np.stack([ax, ay, ex, ey, inv, r, r * r, zero], axis=-1).astype(np.float32)


def record_covers(record: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pixels (u, v) inside one capsule record, in float32 as the kernels test
    them (``worker.sdf.capsule_distance(record, u, v) < 0``)."""
    q = np.asarray(record, dtype=np.float32)
    dx = np.asarray(u, dtype=np.float32) - q[0]
    dy = np.asarray(v, dtype=np.float32) - q[1]
    t = np.clip((dx * q[2] + dy * q[3]) * q[4], np.float32(0), np.float32(1))
    fx = dx - t * q[2]
    fy = dy - t * q[3]
    return np.sqrt(fx * fx + fy * fy) - q[5] < 0


def forearm_covers(record: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pixels (u, v) inside one forearm record (a capsule record's layout) in
    float32 as the kernels test them (``worker.sdf.forearm_covers``): within r
    of the segment and not before its start, a flat end across the arm."""
    q = np.asarray(record, dtype=np.float32)
    dx = np.asarray(u, dtype=np.float32) - q[0]
    dy = np.asarray(v, dtype=np.float32) - q[1]
    s = (dx * q[2] + dy * q[3]) * q[4]
    t = np.minimum(s, np.float32(1))
    fx = dx - t * q[2]
    fy = dy - t * q[3]
    return (s >= 0) & (np.sqrt(fx * fx + fy * fy) - q[5] < 0)


def check_primitives(caps: np.ndarray, polys: np.ndarray, poly_r: np.ndarray) -> tuple[int, int]:
    """Validate batched primitive shapes; return (P, C)."""
    check_shape("caps", caps, (None, None, NUM_CAPSULES, 5))
    num_candidates, num_cameras = np.shape(caps)[:2]
    check_shape("polys", polys, (num_candidates, num_cameras, NUM_POLYGONS, POLYGON_VERTICES, 2))
    check_shape("poly_r", poly_r, (num_candidates, num_cameras, NUM_POLYGONS))
    return num_candidates, num_cameras


def reference_distances(
    caps: np.ndarray,
    polys: np.ndarray,
    poly_r: np.ndarray,
    sils: np.ndarray,
    settings: ChamferSettings | None = None,
    forearm: np.ndarray | None = None,
    rendered_to: np.ndarray | None = None,
) -> np.ndarray:
    """Distances (C, P) float64 of every candidate to every camera silhouette;
    ``forearm``: (P, C, 8) capsule records (``capsule_records``) of the
    candidates' forearms, used where ``settings.forearm_on``; ``rendered_to``:
    the silhouettes (C, H, W) the rendered half's distances are measured to,
    where they are not ``sils`` (the camera half's pixels)."""
    settings = ChamferSettings() if settings is None else settings
    num_candidates, num_cameras = check_primitives(caps, polys, poly_r)
    check_shape("sils", sils, (num_cameras, None, None))
    height, width = np.shape(sils)[1:]
    penalty = settings.penalty_for((width, height))
    out = np.empty((num_cameras, num_candidates), dtype=np.float64)
    if settings.forearm_on:
        if forearm is None:
            raise ValueError("forearm: settings.forearm is set; pass the candidates' forearm records")
        check_shape("forearm", forearm, (num_candidates, num_cameras, 8))
    if rendered_to is not None:
        check_shape("rendered_to", rendered_to, np.shape(sils))
    x, y = _pixel_grid((width, height))
    for c in range(num_cameras):
        sil = np.asarray(sils[c], dtype=bool)
        dist_camera = camera_distance_transform(sil if rendered_to is None else np.asarray(rendered_to[c], bool),
                                                penalty)
        for p in range(num_candidates):
            sdf = render_sdf(caps[p, c], polys[p, c], poly_r[p, c], (width, height))
            explained = forearm_covers(forearm[p, c], x, y) if settings.forearm_on else None
            out[c, p] = distance_from_sdf(sdf, dist_camera, sil, settings, explained)
    return out
